"""experiments/warmstart_goals.py on a hand-made exported folder: the three goals' lines, the
per-seed CSV, and bad input (one line, exit 2)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from conftest import load_script
from hbrl.io import write_metrics

goals = load_script("warmstart_goals")


def _write(path: Path, explore: list[float], train: list[float]) -> None:
    phases = ["explore"] * len(explore) + ["train"] * len(train)
    rows = [{"episode": i + 1, "phase": p, "reward": r, "reward_mean": r / 100, "service": r / 5,
             "explore": 1.0, "overlap": 0.0, "travel": 1.0, "mean_var": 0.5, "belief_corr": 0.8,
             "coverage": 0.5, "wall_s": 0.1, "ent_coef": math.nan, "actor_loss": math.nan,
             "critic_loss": math.nan}
            for i, (p, r) in enumerate(zip(phases, explore + train, strict=True))]
    write_metrics(path, rows)


def test_goals_of_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for seed, (sac_final, warm) in enumerate([(100.0, 150.0), (100.0, 120.0), (200.0, 100.0)]):
        _write(tmp_path / f"sac-seed{seed}.csv", [], [sac_final / 2] * 2 + [sac_final] * 20)
        # Phase-1 mean 100; first SAC episode 95 (no dip below 0.9) except on seed 2 (50)
        first = 95.0 if seed < 2 else 50.0
        _write(tmp_path / f"hbrl_plus-seed{seed}.csv", [100.0, 100.0], [first] + [warm] * 20)
        _write(tmp_path / f"lgcp-seed{seed}.csv", [110.0] * 20, [])
    out = tmp_path / "goals.csv"
    assert goals.main([str(tmp_path), "--csv", str(out)]) == 0
    text = capsys.readouterr().out
    assert "on 3 paired seeds" in text and "2/3 above" in text
    # seeds 0 and 1 hold (no dip, final >= 110); seed 2 dips to 0.5 and ends below 110
    assert "| 2/3 (no dip 2/3" in text and "above demonstrator 2/3" in text
    rows = list(csv.DictReader(out.open()))
    assert [r["no_collapse"] for r in rows] == ["True", "True", "False"]
    # SAC reaches its final at episode 3; the warm start at episode 4 (Phase 1 counted)
    assert rows[0]["sac_needs"] == "3" and rows[0]["warm_needs"] == "4"
    assert rows[2]["warm_needs"] == ""  # never reaches SAC's 200
    # the demonstrator alone flies 110 in every episode: no dip of its own
    assert [float(r["demo_dip"]) for r in rows] == [1.0, 1.0, 1.0]
    assert "no dip on 3/3, median dip 1.00" in text


def test_bad_input_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert goals.main([str(tmp_path / "missing")]) == 2
    assert goals.main([str(tmp_path)]) == 2  # no paired seed
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error: ") for line in err)
