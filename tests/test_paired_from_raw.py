"""experiments/paired_from_raw.py: file names, pairing by seed and grid point, the statistics it
takes from `hbrl.metrics`, its agreement with the sweep's committed paired.csv, and bad input."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import pytest

from conftest import load_script
from hbrl.io import write_metrics
from hbrl.metrics import final_reward, paired_stats, ratio_stats

ROOT = Path(__file__).resolve().parents[1]
RAW = ROOT / "docs" / "results" / "raw"


pfr = load_script("paired_from_raw")


def _rows(rewards: list[float], phase: str = "train") -> list[dict[str, Any]]:
    return [{"episode": i + 1, "phase": phase, "reward": r, "reward_mean": r / 100,
             "service": r / 5, "explore": 1.0, "overlap": 0.0, "travel": 1.0, "mean_var": 0.5,
             "belief_corr": 0.8, "coverage": 0.5, "wall_s": 0.1, "ent_coef": math.nan,
             "actor_loss": math.nan, "critic_loss": math.nan} for i, r in enumerate(rewards)]


def test_parse_name() -> None:
    assert pfr.parse_name("hbrl-seed3.csv") == ("hbrl", (), 3)
    assert pfr.parse_name("hbrl_plus-demo_ratio=0.25-seed1000.csv") == (
        "hbrl_plus", (("demo_ratio", "0.25"),), 1000)
    # several fields, sorted; a value may hold a minus sign
    assert pfr.parse_name("lgcp-w2=-0.5-planner=ucb-seed0.csv") == (
        "lgcp", (("planner", "ucb"), ("w2", "-0.5")), 0)
    assert pfr.parse_name("summary.csv") is None
    assert pfr.parse_name("paired.csv") is None


def _folder(tmp_path: Path, runs: dict[str, list[float]]) -> Path:
    for name, rewards in runs.items():
        write_metrics(tmp_path / name, _rows(rewards))
    (tmp_path / "summary.csv").write_text("method\nx\n")
    return tmp_path


def test_method_baseline_pairs_by_seed(tmp_path: Path) -> None:
    # seed 2 of "a" has no baseline run: it is left out; pairs have equal lengths (K)
    runs = {"a-seed0.csv": [1.0] * 5 + [30.0] * 20, "a-seed1.csv": [50.0] * 30,
            "a-seed2.csv": [9.0] * 20, "sac-seed0.csv": [20.0] * 25,
            "sac-seed1.csv": [10.0] * 10 + [40.0] * 20}
    rows = pfr.paired_rows(pfr.load_runs(_folder(tmp_path, runs)), "sac")
    assert len(rows) == 1 and rows[0]["method"] == "a" and rows[0]["n"] == 2
    a = [final_reward(runs["a-seed0.csv"]), final_reward(runs["a-seed1.csv"])]
    b = [final_reward(runs["sac-seed0.csv"]), final_reward(runs["sac-seed1.csv"])]
    assert a == [30.0, 50.0] and b == [20.0, 40.0]
    want = {**paired_stats([x - y for x, y in zip(a, b, strict=True)], b), **ratio_stats(a, b)}
    for k, v in want.items():
        assert rows[0][k] == pytest.approx(v, nan_ok=True), k
    assert rows[0]["wins"] == 2


def test_per_seed_table_lists_each_pair(tmp_path: Path) -> None:
    """--per-seed: one row per seed with the baseline's value, each method's and its ratio; a
    seed a method lacks is left blank, a non-positive side has no ratio."""
    runs = {"a-seed0.csv": [30.0] * 20, "a-seed1.csv": [50.0] * 20, "b-seed0.csv": [-5.0] * 20,
            "sac-seed0.csv": [20.0] * 20, "sac-seed1.csv": [40.0] * 20}
    loaded = pfr.load_runs(_folder(tmp_path, runs))
    pairs = pfr.seed_pairs(loaded, "sac")
    assert [(m, per) for m, _, per in pairs] == [("a", [(0, 30.0, 20.0), (1, 50.0, 40.0)]),
                                                  ("b", [(0, -5.0, 20.0)])]
    lines = pfr.per_seed_markdown(pairs, "sac").splitlines()
    assert lines[0] == "| seed | sac | a | ratio | b | ratio |"
    assert lines[2] == "| 0 | 20.0 | 30.0 | 1.50x | -5.000 | – |"
    assert lines[3] == "| 1 | 40.0 | 50.0 | 1.25x |  |  |"
    assert len(lines) == 4


def test_grid_baseline_same_method_and_other_fields(tmp_path: Path) -> None:
    runs = {}
    for seed in range(3):
        for pen in ("none", "fixed"):
            for ov in ("none", "high"):
                base = 100.0 + 10 * seed + (5 if ov == "high" else 0)
                runs[f"hbrl-overlap={ov}-overlap_penalty={pen}-seed{seed}.csv"] = \
                    [base * (0.5 if pen == "fixed" and ov == "high" else 1.0)] * 20
    rows = pfr.paired_rows(pfr.load_runs(_folder(tmp_path, runs)), "env.overlap_penalty=none")
    got = {r["overlap"]: r for r in rows}
    assert set(got) == {"none", "high"} and all(r["overlap_penalty"] == "fixed" for r in rows)
    assert got["high"]["ratio_pct"] == pytest.approx(-50.0)
    assert got["high"]["wins"] == 0 and got["high"]["sign_p"] == pytest.approx(0.25)
    assert got["none"]["ratio_pct"] == pytest.approx(0.0) and got["none"]["sign_p"] == 1.0


def test_pairs_cut_to_equal_total_episodes(tmp_path: Path) -> None:
    # a run of 20 episodes against one of 30: both keep their first 20 (align total)
    runs = {"a-seed0.csv": [30.0] * 20, "sac-seed0.csv": [10.0] * 10 + [40.0] * 20}
    rows = pfr.paired_rows(pfr.load_runs(_folder(tmp_path, runs)), "sac")
    assert rows[0]["baseline_mean"] == pytest.approx(final_reward([10.0] * 10 + [40.0] * 10))


def test_numeric_grid_values_match(tmp_path: Path) -> None:
    runs = {f"hbrl-N={n}-seed{s}.csv": [float(n * (s + 1))] * 20 for n in (2, 4) for s in (0, 1)}
    rows = pfr.paired_rows(pfr.load_runs(_folder(tmp_path, runs)), "env.N=2.0")
    assert len(rows) == 1 and rows[0]["ratio_pct"] == pytest.approx(100.0)


@pytest.mark.parametrize(("folder", "baseline"), [
    ("warmstart-ablation-tuning", "sac"),
    ("warmstart-ablation-tuning-demonstrator", "explore.planner=pathmi"),
    ("planners-full", "planner=lawnmower"),
    ("warmstart-ablation-tuning-observation", "observation=state"),  # a quoted string value
])
def test_agrees_with_the_sweeps_paired_csv(folder: str, baseline: str) -> None:
    path = RAW / folder
    if not (path / "paired.csv").is_file():
        pytest.skip(f"{path} not exported")
    metrics = {r["metric"] for r in csv.DictReader((path / "paired.csv").open())}
    runs = pfr.load_runs(path)
    rows = [r for m in sorted(metrics) for r in pfr.paired_rows(runs, baseline, m)]
    compared, problems = pfr.check_against(rows, path / "paired.csv")
    assert problems == [] and compared >= 2


def test_a_check_that_compares_nothing_fails(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    runs = {f"{m}-seed{s}.csv": [float(10 + s + (m == "a"))] * 20 for m in ("a", "sac")
            for s in range(3)}
    folder = _folder(tmp_path, runs)
    from hbrl.sweep import write_rows

    write_rows(folder / "paired.csv", pfr.paired_rows(pfr.load_runs(folder), "sac"))
    assert pfr.main([str(folder), "--baseline", "sac", "--check"]) == 0
    assert pfr.main([str(folder), "--baseline", "a", "--check"]) == 1  # no row vs "a" in the file
    assert "nothing checked" in capsys.readouterr().out


def test_check_reports_a_disagreement(tmp_path: Path) -> None:
    runs = {f"{m}-seed{s}.csv": [float(10 + s + (m == "a"))] * 20 for m in ("a", "sac")
            for s in range(3)}
    folder = _folder(tmp_path, runs)
    rows = pfr.paired_rows(pfr.load_runs(folder), "sac")
    from hbrl.sweep import write_rows

    bad = [{**rows[0], "ratio_pct": rows[0]["ratio_pct"] + 1.0}]
    write_rows(folder / "paired.csv", bad)
    compared, problems = pfr.check_against(rows, folder / "paired.csv")
    assert compared == 1 and len(problems) == 1 and "ratio_pct" in problems[0]
    write_rows(folder / "paired.csv", rows)
    assert pfr.check_against(rows, folder / "paired.csv") == (1, [])


def test_bad_input_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert pfr.main([str(tmp_path / "missing"), "--baseline", "sac"]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    folder = _folder(tmp_path, {"a-seed0.csv": [1.0] * 20, "sac-seed0.csv": [2.0] * 20})
    assert pfr.main([str(folder), "--baseline", "bc"]) == 2
    assert "bc" in capsys.readouterr().err
    assert pfr.main([str(folder), "--baseline", "env.N=2"]) == 2
    assert "N" in capsys.readouterr().err
    assert pfr.main([str(folder), "--baseline", "sac", "--check"]) == 2  # no paired.csv
    out = capsys.readouterr()
    assert "paired.csv" in out.err


def test_summary_median_and_mean(tmp_path: Path) -> None:
    runs = {f"lgcp-planner=x-seed{s}.csv": [float(v)] * 5 for s, v in enumerate((1, 2, 9))}
    rows = pfr.summary_rows(pfr.load_runs(_folder(tmp_path, runs)), "final_reward")
    assert rows[0]["median"] == 2.0 and rows[0]["mean"] == pytest.approx(4.0)
    assert rows[0]["n"] == 3
