"""Every file of ``examples/`` runs (a short run on the small preset, or on the example's own
preset with short episodes): the scripts as a user starts them, the configs with ``hbrl explore``,
the data files through the configs that name them."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import BACKEND
from hbrl.cli import app
from hbrl.config import Config
from hbrl.storage.io import read_metrics

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
runner = CliRunner()

SCRIPTS = sorted(p.name for p in EXAMPLES.glob("*.py"))
CONFIGS = sorted(p.name for p in EXAMPLES.glob("*.toml"))


def run_script(name: str, *args: str, cwd: Path) -> str:
    r = subprocess.run([sys.executable, str(EXAMPLES / name), *args], cwd=cwd, text=True,
                       capture_output=True, timeout=600,
                       env={**os.environ, "MPLBACKEND": "Agg"})
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_every_example_file_is_run_here() -> None:
    """A new example needs its test: scripts by name below, configs and their data files."""
    assert set(SCRIPTS) == {"marl_shared_policy.py", "onnx_policy.py"}
    data = {p.name for p in EXAMPLES.iterdir() if p.suffix not in (".py", ".toml")}
    named = {tomllib.loads((EXAMPLES / c).read_text())["env"].get("demand_file") for c in CONFIGS}
    assert data <= named, f"example data that no config uses: {data - named}"


@pytest.mark.parametrize("name", CONFIGS)
def test_example_config_explores(name: str, tmp_path: Path) -> None:
    out = tmp_path / "b.npz"
    r = runner.invoke(app, ["explore", "--config", str(EXAMPLES / name), "--episodes", "1",
                            "--set", "env.T=10", "--set", f"env.backend={BACKEND}",
                            "--out", str(out)])
    assert r.exit_code == 0, r.output
    cfg = Config.load(tmp_path / "b.config.toml")
    want = tomllib.loads((EXAMPLES / name).read_text())
    for field, value in want["env"].items():  # the example's fields are the run's
        got = getattr(cfg.env, field)
        if field == "demand_file":
            assert Path(got) == (EXAMPLES / value).resolve()
        elif isinstance(value, list):
            assert [list(v) for v in got] == value
        else:
            assert got == value, field
    rows = read_metrics(tmp_path / "b.metrics.csv")
    assert len(rows) == 1 and rows[0]["reward"] > 0


@pytest.mark.slow
def test_marl_shared_policy(tmp_path: Path) -> None:
    printed = run_script("marl_shared_policy.py", "--episodes", "2", "--observation", "patch",
                         cwd=tmp_path)
    lines = re.findall(r"^episode +(\d+) +return +(-?[\d.]+)", printed, re.M)
    assert [int(n) for n, _ in lines] == [1, 2]
    assert all(float(r) != 0 for _, r in lines)


@pytest.mark.slow
def test_onnx_policy_flies_the_exported_actor(tmp_path: Path) -> None:
    """The example's returns (onnxruntime's actions) are `hbrl rollout --actor-only`'s."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from hbrl import rollout as ro
    from hbrl.training.run import train

    run = tmp_path / "run"
    cfg = Config.preset("small").override({
        "env": {"T": 10, "backend": BACKEND},
        "train": {"method": "sac", "K": 2, "learning_starts": 5, "hidden": [16, 16],
                  "batch_size": 16, "eval_every": 0}})
    train(cfg, run, seed=4)
    r = runner.invoke(app, ["export", str(run), "--out", str(tmp_path / "policy.onnx")])
    assert r.exit_code == 0, r.output
    printed = run_script("onnx_policy.py", "policy.onnx", "--seeds", "3", "8", cwd=tmp_path)
    got = [float(x) for x in re.findall(r"^seed \d+: return (\S+)", printed, re.M)]
    want = [row["reward"] for row in ro.rollout(ro.run_pilot(run), [3, 8]).rows]
    assert got == pytest.approx(want, rel=1e-6) and len(got) == 2
    assert "sac policy" in printed and "x 20 m per step" in printed
