"""The warm start's goals (`hbrl.results.warmstart_goals`, the command experiments/warmstart_goals.py) on
a hand-made exported folder: the three goals' lines, the per-seed CSV, and bad input (one line,
exit 2)."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest

from hbrl.results.metrics import warmstart_scorecard
from hbrl.results.runs import load_folder
from hbrl.results.warmstart_goals import demo_dips, runs_of, summarise
from hbrl.storage.io import write_metrics

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "warmstart_goals.py"


def _script(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=300)


def _write(path: Path, explore: list[float], train: list[float]) -> None:
    phases = ["explore"] * len(explore) + ["train"] * len(train)
    rows = [{"episode": i + 1, "phase": p, "reward": r, "reward_mean": r / 100, "service": r / 5,
             "explore": 1.0, "overlap": 0.0, "travel": 1.0, "mean_var": 0.5, "belief_corr": 0.8,
             "coverage": 0.5, "wall_s": 0.1, "ent_coef": math.nan, "actor_loss": math.nan,
             "critic_loss": math.nan}
            for i, (p, r) in enumerate(zip(phases, explore + train, strict=True))]
    write_metrics(path, rows)


def _folder(tmp_path: Path) -> Path:
    for seed, (sac_final, warm) in enumerate([(100.0, 150.0), (100.0, 120.0), (200.0, 100.0)]):
        _write(tmp_path / f"sac-seed{seed}.csv", [], [sac_final / 2] * 2 + [sac_final] * 20)
        # Phase-1 mean 100; first SAC episode 95 (no dip below 0.9) except on seed 2 (50)
        first = 95.0 if seed < 2 else 50.0
        _write(tmp_path / f"hbrl_plus-seed{seed}.csv", [100.0, 100.0], [first] + [warm] * 20)
        _write(tmp_path / f"lgcp-seed{seed}.csv", [110.0] * 20, [])
    _write(tmp_path / "hbrl_plus-demo_ratio=0.5-seed0.csv", [1.0], [1.0])  # a grid point: not read
    return tmp_path


def test_goals_of_a_folder(tmp_path: Path) -> None:
    runs = load_folder(_folder(tmp_path))
    warm, sac, demo = (runs_of(runs, m) for m in ("hbrl_plus", "sac", "lgcp"))
    assert sorted(warm) == [0, 1, 2] and len(warm[0]) == 23  # not the demo_ratio=0.5 run
    card = warmstart_scorecard(warm, sac, demo)
    demo_dips(card, warm, demo)
    # seeds 0 and 1 hold (no dip, final >= 110); seed 2 dips to 0.5 and ends below 110
    assert [c["no_collapse"] for c in card] == [True, True, False]
    # the demonstrator alone flies 110 in every episode: no dip of its own
    assert [c["demo_dip"] for c in card] == [1.0, 1.0, 1.0]
    lines = summarise(card, 0.9)
    # final rewards (the last 20 SAC episodes) 150, 120 and 100 against 100, 100 and 200: the
    # mean log ratio is log(1.5 * 1.2 * 0.5) / 3 = log(0.9) / 3, -3.5%
    assert lines[0].startswith("| final reward vs `sac` (geometric mean) | -3.5% [")
    assert lines[0].endswith("], 2/3 above, sign p = 1 | interval above 0 |")
    assert lines[1].startswith("| no collapse (dip >= 0.9 and final >= demonstrator's) | 2/3 "
                               "(no dip 2/3, median dip 0.95; above demonstrator 2/3) | >= 3/3 |")
    assert lines[2] == "| yardstick: the demonstrator alone, same dip | no dip on 3/3, median dip 1.00 | - |"
    # SAC reaches its final at episode 3, the warm start at episode 4 (seeds 0, 1): 4/3 each
    assert lines[3] == ("| episodes to `sac`'s final / `sac`'s own | 1.33x [1.33, 1.33] over 2 "
                        "seeds; 1 never reach it | <= 0.60x |")


@pytest.mark.slow
def test_the_command_prints_the_goals_and_writes_the_csv(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    out = tmp_path / "goals.csv"
    r = _script(str(folder), "--csv", str(out))
    assert r.returncode == 0, r.stderr
    assert "on 3 paired seeds" in r.stdout and "2/3 above" in r.stdout
    assert "| 2/3 (no dip 2/3" in r.stdout and "above demonstrator 2/3" in r.stdout
    rows = list(csv.DictReader(out.open()))
    assert [r["no_collapse"] for r in rows] == ["True", "True", "False"]
    # SAC reaches its final at episode 3; the warm start at episode 4 (Phase 1 counted)
    assert rows[0]["sac_needs"] == "3" and rows[0]["warm_needs"] == "4"
    assert rows[2]["warm_needs"] == ""  # never reaches SAC's 200
    assert [float(r["demo_dip"]) for r in rows] == [1.0, 1.0, 1.0]
    assert "no dip on 3/3, median dip 1.00" in r.stdout
    assert out.read_bytes().count(b"\r\n") == 4  # csv's line ends, as the committed goals.csv


@pytest.mark.slow
def test_bad_input_one_line_exit_2(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    _write(tmp_path / "sac-seed0.csv", [], [1.0] * 5)
    for folder, needle in ((tmp_path / "missing", "not a folder"), (empty, "no run CSV"),
                           (tmp_path, "no seed has both hbrl_plus-seed<k>.csv")):
        r = _script(str(folder))
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert r.stderr.startswith("error: ") and needle in r.stderr
