"""``hbrl export``: the deterministic actor as ONNX (run by onnxruntime) and TorchScript gives the
actions of `hbrl.training.run.load_policy`, with the observation layout and the action scaling in the
file; planner-only and unfinished runs are refused."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import BACKEND
from hbrl import __version__
from hbrl.cli import app
from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.training.run import load_policy, train

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

import onnx
import onnxruntime as ort

pytestmark = pytest.mark.slow  # every test here trains or starts a process

runner = CliRunner()
DOCS = Path(__file__).resolve().parents[1] / "docs" / "deploy.md"


def tiny_run(folder: Path, method: str = "sac", **env: Any) -> Path:
    """A finished run of ``method`` on a 10-step small preset (a few seconds)."""
    cfg = Config.preset("small").override({
        "env": {"T": 10, "backend": BACKEND, **env}, "explore": {"K_w": 1},
        "train": {"method": method, "K": 2, "learning_starts": 5, "hidden": [16, 16],
                  "batch_size": 16, "eval_every": 0}})
    train(cfg, folder, seed=3)
    return folder


def observations(cfg: Any, n: int = 1000) -> Any:
    """``n`` observations: real ones from random-action episodes, the rest uniform over the
    observation box with its unbounded summaries capped (the actor must not be saturated)."""
    env = MultiUAVEnv(cfg)
    rng = np.random.default_rng(0)
    real: list[Any] = []
    while len(real) < n // 5:
        obs, _ = env.reset(seed=len(real))
        done = False
        while not done and len(real) < n // 5:
            real.append(obs)
            obs, _r, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
            done = term or trunc
    space = env.observation_space
    if cfg.observation == "map":
        stack = {k: np.stack([o[k] for o in real]) for k in ("maps", "state")}
        for k in stack:
            box = space[k]
            extra = rng.uniform(box.low, np.minimum(box.high, 2.0), (n - len(real), *box.shape))
            stack[k] = np.concatenate([stack[k], extra.astype(np.float32)])
        return stack
    extra = rng.uniform(space.low, np.minimum(space.high, 2.0), (n - len(real), *space.shape))
    return np.concatenate([np.stack(real), extra.astype(np.float32)])


def reference(run: Path, obs: Any) -> np.ndarray:
    """`load_policy`'s actions, one observation at a time (as evaluation flies it)."""
    cfg, policy = load_policy(run)
    assert policy is not None
    env = MultiUAVEnv(cfg.env)
    if isinstance(obs, dict):
        n = len(obs["state"])
        return np.stack([policy(env, {k: v[i] for k, v in obs.items()}) for i in range(n)])
    return np.stack([policy(env, o) for o in obs])


def torchscript_actions(path: Path, obs: Any) -> np.ndarray:
    import torch as th

    from hbrl.deploy import load_torchscript

    module = load_torchscript(path)
    with th.no_grad():
        if isinstance(obs, dict):
            return module(th.as_tensor(obs["maps"]), th.as_tensor(obs["state"])).numpy()
        return module(th.as_tensor(obs)).numpy()


def export(run: Path, fmt: str, out: Path) -> str:
    r = runner.invoke(app, ["export", str(run), "--format", fmt, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.is_file()
    return r.output


@pytest.fixture(scope="module")
def state_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_run(tmp_path_factory.mktemp("deploy") / "sac")


@pytest.mark.parametrize("observation", ["state", "patch", "map"])
def test_exported_actor_gives_the_policy_actions(observation: str, state_run: Path,
                                                 tmp_path: Path) -> None:
    run = state_run if observation == "state" else tiny_run(
        tmp_path / observation, "hbrl", observation=observation, patch_size=3)
    cfg = Config.load(run / "config.toml").env
    obs = observations(cfg)
    want = reference(run, obs)
    assert want.shape == (1000, 2 * cfg.N)
    # a test that can fail: most components away from the tanh's saturation
    assert np.mean(np.abs(want) < 0.95) > 0.5 and want.std() > 0.05

    export(run, "onnx", tmp_path / "policy.onnx")
    sess = ort.InferenceSession(str(tmp_path / "policy.onnx"), providers=["CPUExecutionProvider"])
    feed = obs if isinstance(obs, dict) else {"obs": obs}
    got = sess.run(["action"], feed)[0]
    assert got.shape == want.shape and np.max(np.abs(got - want)) <= 1e-5

    export(run, "torchscript", tmp_path / "policy.pt")
    ts = torchscript_actions(tmp_path / "policy.pt", obs)
    assert ts.shape == want.shape and np.max(np.abs(ts - want)) <= 1e-5


def test_metadata_names_the_layout_and_the_scaling(state_run: Path, tmp_path: Path) -> None:
    from hbrl.deploy import read_metadata

    cfg = Config.load(state_run / "config.toml")
    printed = export(state_run, "onnx", tmp_path / "p.onnx")
    assert "d_max = 20 m" in printed and "sac" in printed
    export(state_run, "torchscript", tmp_path / "p.pt")
    model = onnx.load(str(tmp_path / "p.onnx"))
    props = {p.key: p.value for p in model.metadata_props}
    assert props == {**read_metadata(tmp_path / "p.pt"), "format": "onnx"}
    assert props == read_metadata(tmp_path / "p.onnx")
    assert (props["method"], props["hbrl_version"], props["observation"]) == (
        "sac", __version__, "state")
    assert float(props["d_max"]) == cfg.env.d_max == 20.0
    assert "action * d_max" in props["action_scaling"]
    N = cfg.env.N
    assert int(props["action_dim"]) == 2 * N
    assert json.loads(props["action_layout"])[:2] == ["uav_0.x", "uav_0.y"]
    layout = json.loads(props["observation_layout"])
    assert [p["name"] for p in layout] == ["positions", "belief_summary", "coverage", "time"]
    assert [p["size"] for p in layout] == [2 * N, 3, N, 1]
    assert sum(p["size"] for p in layout) == json.loads(props["inputs"])["obs"][0] == 3 * N + 4
    assert all(layout[i + 1]["start"] == p["start"] + p["size"] for i, p in enumerate(layout[:-1]))
    assert json.loads(props["env_config"]) == json.loads(json.dumps(cfg.env.to_dict()))
    assert [i.name for i in model.graph.input] == ["obs"]
    assert [o.name for o in model.graph.output] == ["action"]


def test_the_docs_numpy_onnxruntime_snippet_runs(state_run: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """The snippet of docs/deploy.md, with numpy and onnxruntime alone, on a real export."""
    text = DOCS.read_text(encoding="utf-8")
    snippet = re.search(r"```python\n(# deploy: numpy and onnxruntime alone.*?)```", text, re.S)
    assert snippet is not None, "docs/deploy.md: the snippet is missing"
    export(state_run, "onnx", tmp_path / "policy.onnx")
    monkeypatch.chdir(tmp_path)
    scope: dict[str, Any] = {}
    exec(compile(snippet.group(1), "docs/deploy.md", "exec"), scope)
    cfg = Config.load(state_run / "config.toml").env
    env = MultiUAVEnv(cfg)
    obs, _ = env.reset(seed=0)
    move = scope["act"](obs)  # metres per step and axis
    assert move.shape == (cfg.N, 2)
    np.testing.assert_allclose(move, reference(state_run, obs[None])[0].reshape(-1, 2) * cfg.d_max,
                               atol=1e-4)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_planner_only_and_unfinished_runs_are_refused(fmt: str, state_run: Path,
                                                      tmp_path: Path) -> None:
    cfg = Config.preset("small").override({"env": {"T": 10, "backend": BACKEND},
                                           "train": {"method": "lgcp", "K": 1}})
    lgcp = tmp_path / "lgcp"
    train(cfg, lgcp, seed=0)
    out = tmp_path / "x.bin"
    r = runner.invoke(app, ["export", str(lgcp), "--format", fmt, "--out", str(out)])
    assert r.exit_code == 2 and "'lgcp' flies a planner only" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and not out.exists()

    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    shutil.copy(state_run / "config.toml", unfinished)
    r = runner.invoke(app, ["export", str(unfinished), "--format", fmt, "--out", str(out)])
    assert r.exit_code == 2 and "model.pt: no final model" in r.output, r.output
    assert not out.exists()

    r = runner.invoke(app, ["export", str(tmp_path / "nope"), "--format", fmt, "--out", str(out)])
    assert r.exit_code == 2 and "run directory not found" in r.output


def test_unknown_format_is_refused(state_run: Path, tmp_path: Path) -> None:
    r = runner.invoke(app, ["export", str(state_run), "--format", "tflite",
                            "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--format tflite" in r.output and not (tmp_path / "x").exists()
