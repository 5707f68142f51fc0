"""Options every command shares: ``--set section.field=value`` and help texts that keep their
brackets."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import BACKEND
from hbrl.cli import app
from hbrl.config import Config
from hbrl.storage.io import read_metrics

runner = CliRunner()


def test_explore_set_overrides_fields_in_order(tmp_path: Path) -> None:
    out = tmp_path / "b.npz"
    r = runner.invoke(app, ["explore", "--preset", "small", "--episodes", "2", "--set", "env.T=12",
                            "--set", "explore.planner=ucb", "--set", f"env.backend={BACKEND}",
                            "--out", str(out)])
    assert r.exit_code == 0, r.output
    cfg = Config.load(tmp_path / "b.config.toml")
    assert (cfg.env.T, cfg.explore.planner, cfg.explore.K_w) == (12, "ucb", 2)  # --episodes last
    rows = read_metrics(tmp_path / "b.metrics.csv")
    assert len(rows) == 2 and all(r["reward_mean"] * 12 == pytest.approx(r["reward"]) for r in rows)


def test_train_set_overrides_and_refuses_with_resume(tmp_path: Path) -> None:
    run = tmp_path / "run"
    r = runner.invoke(app, ["train", "--preset", "small", "--method", "sac", "--episodes", "2",
                            "--set", "env.T=10", "--set", "train.learning_starts=5",
                            "--set", "train.eval_every=0", "--out", str(run)])
    assert r.exit_code == 0, r.output
    cfg = Config.load(run / "config.toml")
    assert (cfg.env.T, cfg.train.K, cfg.train.learning_starts) == (10, 2, 5)
    assert not (run / "eval.csv").exists()
    r = runner.invoke(app, ["train", "--out", str(run), "--resume", "--set", "env.T=20"])
    assert r.exit_code == 2 and "--set" in r.output


@pytest.mark.parametrize("bad", ["env.Tx=3", "T=3", "train.K=zero", "nosection.x=1"])
def test_bad_set_is_one_line_exit_2(bad: str, tmp_path: Path) -> None:
    r = runner.invoke(app, ["explore", "--preset", "small", "--set", bad,
                            "--out", str(tmp_path / "b.npz")])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert not (tmp_path / "b.npz").exists()


def test_help_texts_keep_their_brackets() -> None:
    r = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "240"})
    assert "[env] [explore] [train]" in r.output
    r = runner.invoke(app, ["sweep", "--help"], env={"COLUMNS": "240"})
    assert "env.L=[1, 5]" in r.output


@pytest.mark.slow
def test_evaluate_set_changes_the_evaluation_only(tmp_path: Path) -> None:
    import json

    run = tmp_path / "run"
    r = runner.invoke(app, ["train", "--preset", "small", "--method", "hbrl", "--episodes", "3",
                            "--set", "explore.K_w=2", "--set", f"env.backend={BACKEND}",
                            "--set", "train.eval_every=0", "--out", str(run)])
    assert r.exit_code == 0, r.output
    T = Config.load(run / "config.toml").env.T

    def evaluate(name: str, *sets: str) -> dict:
        args = ["evaluate", str(run), "--episodes", "2", "--reference-episodes", "0",
                "--out", str(tmp_path / name)]
        for s in sets:
            args += ["--set", s]
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
        return json.loads((tmp_path / name / "summary.json").read_text())

    plain, same, short = (evaluate("plain"), evaluate("same", f"env.T={T}"),
                          evaluate("short", f"env.T={T // 2}"))
    value = [s["runs"][0]["metrics"]["eval_reward"] for s in (plain, same, short)]
    assert value[0] == value[1]  # its own value: the same evaluation
    assert value[2] != value[0]  # half the steps: another return
    assert short["overrides"] == {"env": {"T": T // 2}}
    assert any("env.T" in n for n in short["notes"])
    assert Config.load(run / "config.toml").env.T == T  # the run's files are untouched
    for bad, field in (("env.N=3", "env.N"), ("train.K=5", "train.K")):
        res = runner.invoke(app, ["evaluate", str(run), "--episodes", "1", "--set", bad,
                                  "--out", str(tmp_path / "bad")])
        assert res.exit_code == 2 and field in res.output and "Traceback" not in res.output
        assert not (tmp_path / "bad").exists()
