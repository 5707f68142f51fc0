"""``hbrl rollout``: a run's actor, its actor with the planner in the loop, or a planner, flown on
chosen episodes; on the run's evaluation scenarios the returns of its ``eval.csv``."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from conftest import BACKEND
from hbrl import rollout as ro
from hbrl.cli import app
from hbrl.config import Config
from hbrl.results.metrics import fmt_num
from hbrl.storage.io import read_eval
from hbrl.training.run import train

runner = CliRunner()
WIDE = {"COLUMNS": "250"}  # every column of the table


def tiny_config(method: str, **train_fields: Any) -> Config:
    return Config.preset("small").override({
        "env": {"T": 10, "backend": BACKEND}, "explore": {"K_w": 1},
        "train": {"method": method, "K": 3, "learning_starts": 5, "hidden": [16, 16],
                  "batch_size": 16, "offline_updates": 10, "n_critics": 2, "eval_every": 3,
                  "eval_episodes": 2, **train_fields}})


@pytest.fixture(scope="module")
def plus_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """hbrl_plus with the planner in the loop (q_select), evaluated at its end."""
    run = tmp_path_factory.mktemp("rollout") / "plus"
    train(tiny_config("hbrl_plus"), run, seed=1)
    return run


@pytest.fixture(scope="module")
def lgcp_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("rollout") / "lgcp"
    train(tiny_config("lgcp", K=2, eval_every=2), run, seed=2)
    return run


def final_eval(run: Path, policy: str) -> list[dict[str, Any]]:
    rows = read_eval(run / "eval.csv")
    last = max(r["episode"] for r in rows)
    return sorted((r for r in rows if r["episode"] == last and r["policy"] == policy),
                  key=lambda r: r["scenario"])


@pytest.mark.slow
@pytest.mark.parametrize(("actor_only", "policy"), [(False, "actor+planner"), (True, "actor")])
def test_rollout_on_the_evaluation_scenarios_gives_eval_csv(plus_run: Path, actor_only: bool,
                                                             policy: str) -> None:
    want = final_eval(plus_run, policy)
    assert len(want) == 2
    pilot = ro.run_pilot(plus_run, actor_only=actor_only)
    assert pilot.label == policy
    got = ro.rollout(pilot, ro.default_seeds(pilot.config, 2)).rows
    for g, w in zip(got, want, strict=True):
        for k in ("reward", "service", "explore", "overlap", "travel", "mean_var", "belief_corr",
                  "coverage"):
            assert g[k] == pytest.approx(w[k], rel=1e-9, abs=1e-12), k
    if policy == "actor+planner":  # the selection rule picked the planner on some steps only
        shares = [g["planner_share"] for g in got]
        assert shares == pytest.approx([w["planner_share"] for w in want])
        assert any(0 < s < 1 for s in shares)
    else:
        assert all("planner_share" not in g for g in got)
    # actor and actor+planner differ: the planner in the loop changes the episodes
    other = final_eval(plus_run, "actor" if policy == "actor+planner" else "actor+planner")
    assert [g["reward"] for g in got] != pytest.approx([o["reward"] for o in other])


@pytest.mark.slow
def test_planner_only_run_flies_its_planner(lgcp_run: Path) -> None:
    pilot = ro.run_pilot(lgcp_run)
    assert pilot.label == "planner pathmi"
    got = ro.rollout(pilot, ro.default_seeds(pilot.config, 2)).rows
    want = final_eval(lgcp_run, "planner")
    assert [g["reward"] for g in got] == pytest.approx([w["reward"] for w in want], rel=1e-12)


@pytest.mark.slow
def test_cli_prints_the_rollout_metrics_and_writes_gif_and_csv(
        plus_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ro, "FRAMES_PER_EPISODE", 2)  # a frame every 5 steps: a faster test
    gif, table = tmp_path / "ep.gif", tmp_path / "ep.csv"
    r = runner.invoke(app, ["rollout", str(plus_run), "--seeds", "5,7", "--gif", str(gif),
                            "--csv", str(table)], env=WIDE)
    assert r.exit_code == 0, r.output
    result = ro.rollout(ro.run_pilot(plus_run), [5, 7])
    head, rows = ro.table_cells(result, fmt_num)
    assert head[:4] == ["ep", "seed", "return", "service"] and head[-1] == "planner"
    printed = [line.split() for line in r.output.splitlines()]
    for row in rows:  # each episode's line and the mean line, as the library computes them
        assert [c for c in row if c] in printed, (row, r.output)
    assert rows[0][1] == "5" and rows[1][1] == "7" and rows[2][0] == "mean"
    assert rows[2][2] == fmt_num(np.mean([x["reward"] for x in result.rows]))
    with table.open() as fh:
        saved = list(csv.DictReader(fh))
    assert [int(s["seed"]) for s in saved] == [5, 7]
    assert [float(s["reward"]) for s in saved] == [x["reward"] for x in result.rows]
    assert {s["policy"] for s in saved} == {"actor+planner"}
    with Image.open(gif) as im:  # steps 0 and 5 of both episodes, and their ends
        assert im.n_frames == 2 * (2 + 1)
        assert im.size[0] > 300


@pytest.mark.slow
def test_cli_planner_with_config_and_render_human(lgcp_run: Path, tmp_path: Path) -> None:
    """``--planner`` on a config; ``--render human`` (Agg: drawn, not shown) flies the same."""
    out = tmp_path / "p.csv"
    r = runner.invoke(app, ["rollout", "--planner", "pathmi", "--config",
                            str(lgcp_run / "config.toml"), "--set", "env.T=10", "--episodes", "1",
                            "--render", "human", "--csv", str(out)], env={**WIDE, "MPLBACKEND": "Agg"})
    assert r.exit_code == 0, r.output
    assert "planner pathmi, 1 episode " in r.output
    with out.open() as fh:
        rewards = [float(s["reward"]) for s in csv.DictReader(fh)]
    want = ro.rollout(ro.run_pilot(lgcp_run), ro.default_seeds(Config.load(
        lgcp_run / "config.toml"), 1)).rows
    assert len(rewards) == 1 and rewards == pytest.approx([w["reward"] for w in want], rel=1e-12)


def test_planner_seeds_and_presets(tmp_path: Path) -> None:
    cfg = Config.preset("small").override({"env": {"T": 8, "backend": BACKEND}})
    a = ro.rollout(ro.planner_pilot(cfg, "random"), [3, 4]).rows
    b = ro.rollout(ro.planner_pilot(cfg, "random"), [4]).rows
    assert a[1]["reward"] == b[0]["reward"] and a[0]["reward"] != a[1]["reward"]
    assert ro.parse_seeds("0-2,7") == [0, 1, 2, 7]
    assert ro.parse_seeds("4") == [4]


@pytest.mark.slow
@pytest.mark.parametrize(("args", "message"), [
    (["{missing}"], "run directory not found"),
    (["{tmp}"], "config.toml: not an hbrl run directory"),
    (["{plus}", "--planner", "pathmi"], "give a run directory or --planner"),
    ([], "give a run directory or --planner"),
    (["{plus}", "--set", "env.T=5"], "only with --planner"),
    (["{plus}", "--seeds", "3-x"], "--seeds 3-x"),
    (["{plus}", "--seeds", "1", "--episodes", "2"], "--seeds and --episodes"),
    (["{plus}", "--render", "window"], "--render window"),
    (["--planner", "nope", "--preset", "small"], "--planner nope: unknown planner"),
    (["--planner", "pathmi", "--actor-only"], "--actor-only"),
    (["{unfinished}"], "model.pt: no final model"),
])
def test_bad_input_is_one_line_and_exit_2(args: list[str], message: str, plus_run: Path,
                                          tmp_path: Path) -> None:
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "config.toml").write_text((plus_run / "config.toml").read_text())
    names = {"missing": tmp_path / "nope", "tmp": tmp_path, "plus": plus_run,
             "unfinished": unfinished}
    argv = ["rollout", *(a.format(**names) for a in args), "--gif", str(tmp_path / "x.gif")]
    r = runner.invoke(app, argv)
    assert r.exit_code == 2, r.output
    assert message in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "x.gif").exists()


@pytest.mark.slow
def test_the_docs_python_snippet_runs(plus_run: Path, tmp_path: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/deploy.md's rollout from Python, on a run at runs/demo."""
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "deploy.md").read_text()
    found = re.search(r"```python\n(from hbrl import rollout as ro\n.*?)```", text, re.S)
    assert found is not None, "docs/deploy.md: the rollout snippet is missing"
    monkeypatch.setattr(ro, "FRAMES_PER_EPISODE", 2)  # a frame every 5 steps: a faster test
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "demo").symlink_to(plus_run)
    monkeypatch.chdir(tmp_path)
    scope: dict[str, Any] = {}
    exec(compile(found.group(1), "docs/deploy.md", "exec"), scope)
    rewards = [r["reward"] for r in scope["result"].rows]
    assert rewards[:2] == pytest.approx([w["reward"] for w in final_eval(plus_run, "actor+planner")])
    with Image.open(tmp_path / "demo.gif") as im:
        assert im.n_frames == 3 * (2 + 1)
