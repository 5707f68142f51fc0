"""The training watchdog: a NaN injected into the reward, the belief or a network stops the run with
"diverged at episode k, step t", keeps the last good checkpoint, and resume goes on from it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from stable_baselines3 import SAC
from typer.testing import CliRunner

from conftest import BACKEND
from hbrl.config import Config
from hbrl.storage.io import METRIC_COLUMNS, read_metrics
from hbrl.training.run import TrainDiverged, TrainEnv, train

T = 50  # the small preset's episode length


def small(**train_over: Any) -> Config:
    return Config.preset("small").override(
        {"env": {"backend": BACKEND},
         "train": {"K": 3, "method": "sac", "checkpoint_every": 1, "torch_threads": 1,
                   **train_over}})


def without_wall(rows: list[dict[str, Any]]) -> str:
    return json.dumps([{k: v for k, v in r.items() if k in METRIC_COLUMNS and k != "wall_s"}
                       for r in rows])


def poison_step(monkeypatch: pytest.MonkeyPatch, at: int, key: str) -> None:
    """Make env step number ``at`` (1-based, over the run) return a NaN ``key``."""
    step = TrainEnv.step
    calls = {"n": 0}

    def poisoned(self: TrainEnv, action: Any) -> Any:
        obs, reward, terminated, truncated, info = step(self, action)
        calls["n"] += 1
        if calls["n"] == at:
            if key == "reward":
                reward, info["reward_unscaled"] = math.nan, math.nan
            else:
                info[key] = math.nan
        return obs, reward, terminated, truncated, info

    monkeypatch.setattr(TrainEnv, "step", poisoned)


@pytest.mark.slow
@pytest.mark.parametrize(("key", "what"), [("reward", "the reward is nan"),
                                           ("mean_var", "the belief's mean variance is nan")])
def test_non_finite_step_stops_keeps_the_checkpoint_and_resumes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, key: str, what: str) -> None:
    cfg = small()
    ref = train(cfg, tmp_path / "ref", seed=2)
    out = tmp_path / "run"
    poison_step(monkeypatch, 2 * T + 7, key)  # the 7th step of the third episode
    with pytest.raises(TrainDiverged, match=rf"diverged at episode 3, step 7: {what}"):
        train(cfg, out, seed=2)
    monkeypatch.undo()
    assert json.loads((out / "run.json").read_text())["status"] == "diverged"
    pts = sorted((out / "checkpoints").glob("step*.pt"))
    assert [p.stem for p in pts] == [f"step{T:09d}", f"step{2 * T:09d}"]  # last good ones only
    assert [r["episode"] for r in read_metrics(out / "metrics.csv")] == [1, 2]
    res = train(cfg, out, resume=True)
    assert res.status == "complete"
    assert without_wall(read_metrics(out / "metrics.csv")) == without_wall(ref.metrics)


@pytest.mark.slow
def test_non_finite_parameter_stops_the_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    update = SAC.train
    calls = {"n": 0}

    def poisoned(self: SAC, gradient_steps: int, batch_size: int = 64) -> None:
        update(self, gradient_steps, batch_size)
        calls["n"] += 1
        if calls["n"] == 40:  # learning starts after 20 steps: the 60th step of episode 1
            with __import__("torch").no_grad():
                next(self.critic.parameters()).view(-1)[0] = math.inf

    monkeypatch.setattr(SAC, "train", poisoned)
    with pytest.raises(TrainDiverged,
                       match=r"diverged at episode 2, step 10: a parameter of the critics"):
        train(small(), tmp_path / "run", seed=2)
    assert list((tmp_path / "run" / "checkpoints").glob("step*.pt")) == [
        tmp_path / "run" / "checkpoints" / f"step{T:09d}.pt"]


def test_cli_exit_1_with_the_message_then_resume(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from hbrl.cli import app

    out = tmp_path / "run"
    poison_step(monkeypatch, T + 5, "reward")
    cfg_file = tmp_path / "one-thread.toml"  # the CLI's torch default is every core
    cfg_file.write_text('preset = "small"\n[train]\ntorch_threads = 1\n')
    r = CliRunner().invoke(app, ["train", "--method", "sac", "--config", str(cfg_file),
                                 "--episodes", "3", "--seed", "1", "--out", str(out)])
    assert r.exit_code == 1 and "diverged at episode 2, step 5" in r.output, r.output
    monkeypatch.undo()
    r = CliRunner().invoke(app, ["train", "--out", str(out), "--resume"])
    assert r.exit_code == 0, r.output
    assert [row["episode"] for row in read_metrics(out / "metrics.csv")] == [1, 2, 3]
