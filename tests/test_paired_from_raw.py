"""Comparisons of an exported results folder (`hbrl.results.runs.load_folder`, `hbrl.results.comparison`) and
experiments/paired_from_raw.py over them: file names, pairing by seed and grid point, the
statistics taken from `hbrl.results.metrics`, agreement with the sweep's committed paired.csv, and bad
input."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hbrl.results.comparison import (
    check_against,
    compare,
    paired_rows,
    parse_baseline,
    summary_rows,
)
from hbrl.results.runs import ReportError, Run, load_folder
from hbrl.results.tables import per_seed_markdown
from hbrl.storage.io import write_metrics
from hbrl.sweeps.sweep import write_rows

ROOT = Path(__file__).resolve().parents[1]
RAW = ROOT / "docs" / "results" / "raw"
SCRIPT = ROOT / "experiments" / "paired_from_raw.py"


def _paired(runs: list[Run], baseline: str, metric: str = "final_reward",
            align: str = "total") -> list[dict[str, Any]]:
    return paired_rows(runs, parse_baseline(baseline, runs), metric, align)


def _script(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=300)


def _rows(rewards: list[float], phase: str = "train") -> list[dict[str, Any]]:
    return [{"episode": i + 1, "phase": phase, "reward": r, "reward_mean": r / 100,
             "service": r / 5, "explore": 1.0, "overlap": 0.0, "travel": 1.0, "mean_var": 0.5,
             "belief_corr": 0.8, "coverage": 0.5, "wall_s": 0.1, "ent_coef": math.nan,
             "actor_loss": math.nan, "critic_loss": math.nan} for i, r in enumerate(rewards)]


def _folder(tmp_path: Path, runs: dict[str, list[float]]) -> Path:
    for name, rewards in runs.items():
        write_metrics(tmp_path / name, _rows(rewards))
    (tmp_path / "summary.csv").write_text("method\nx\n")
    return tmp_path


def test_file_names_give_method_grid_point_and_seed(tmp_path: Path) -> None:
    folder = _folder(tmp_path, {"hbrl-seed3.csv": [1.0], "hbrl_plus-demo_ratio=0.25-seed1000.csv":
                                [1.0], "lgcp-w2=-0.5-planner=ucb-seed0.csv": [1.0]})
    (folder / "paired.csv").write_text("method\nx\n")
    got = [(r.method, r.point, r.seed) for r in load_folder(folder)]
    # file-name order; several fields are sorted; a value may hold a minus sign
    assert got == [("hbrl", {}, 3), ("hbrl_plus", {"demo_ratio": "0.25"}, 1000),
                   ("lgcp", {"planner": "ucb", "w2": "-0.5"}, 0)]
    assert list(got[2][1]) == ["planner", "w2"]


def test_method_baseline_pairs_by_seed(tmp_path: Path) -> None:
    # seed 2 of hbrl has no baseline run: it is left out; pairs have equal lengths (K)
    runs = {"hbrl-seed0.csv": [1.0] * 5 + [30.0] * 20, "hbrl-seed1.csv": [56.0] * 30,
            "hbrl-seed2.csv": [9.0] * 20, "sac-seed0.csv": [20.0] * 25,
            "sac-seed1.csv": [10.0] * 10 + [40.0] * 20}
    rows = _paired(load_folder(_folder(tmp_path, runs)), "sac")
    assert len(rows) == 1 and rows[0]["method"] == "hbrl" and rows[0]["n"] == 2
    # by hand: final rewards (the last 20 episodes) 30 and 56 against 20 and 40, so differences
    # 10 and 16 and ratios 1.5 and 1.4; the intervals from SciPy's t distribution
    from scipy import stats

    diffs, t975, t80 = np.array([10.0, 16.0]), stats.t.ppf(0.975, 1), stats.t.ppf(0.8, 1)
    se = diffs.std(ddof=1) / np.sqrt(2)  # 3
    logs = np.log([1.5, 1.4])
    lo, hi = stats.t.interval(0.95, 1, loc=logs.mean(), scale=stats.sem(logs))
    want = {"n": 2, "baseline_mean": 30.0, "diff": 13.0, "diff_ci95": t975 * se,
            "rel_pct": 100 * 13 / 30, "rel_ci95_pct": 100 * t975 * se / 30,
            "mde_pct": 100 * (t975 + t80) * se / 30,
            "ratio_pct": 100 * (np.sqrt(1.5 * 1.4) - 1), "ratio_ci_low_pct": 100 * np.expm1(lo),
            "ratio_ci_high_pct": 100 * np.expm1(hi), "n_ratio": 2, "n_nonpositive": 0,
            "wins": 2, "sign_p": stats.binomtest(2, 2).pvalue}
    assert se == pytest.approx(3.0) and want["sign_p"] == pytest.approx(0.5)
    for k, v in want.items():
        assert rows[0][k] == pytest.approx(v, rel=1e-9), k


def test_per_seed_table_lists_each_pair(tmp_path: Path) -> None:
    """--per-seed: one row per seed with the baseline's value, each method's and its ratio; a
    seed a method lacks is left blank, a non-positive side has no ratio."""
    runs = {"hbrl-seed0.csv": [30.0] * 20, "hbrl-seed1.csv": [50.0] * 20,
            "bc-seed0.csv": [-5.0] * 20, "sac-seed0.csv": [20.0] * 20, "sac-seed1.csv": [40.0] * 20}
    loaded = load_folder(_folder(tmp_path, runs))
    pairs = compare(loaded, parse_baseline("sac", loaded))
    # file-name order: bc before hbrl
    assert [(c.method, c.pairs) for c in pairs] == [("bc", [(0, -5.0, 20.0)]),
                                                     ("hbrl", [(0, 30.0, 20.0), (1, 50.0, 40.0)])]
    lines = per_seed_markdown(pairs, "sac").splitlines()
    assert lines[0] == "| seed | sac | bc | ratio | hbrl | ratio |"
    assert lines[2] == "| 0 | 20.0 | -5.000 | – | 30.0 | 1.50x |"
    assert lines[3] == "| 1 | 40.0 |  |  | 50.0 | 1.25x |"
    assert len(lines) == 4


def test_grid_baseline_same_method_and_other_fields(tmp_path: Path) -> None:
    runs = {}
    for seed in range(3):
        for pen in ("none", "fixed"):
            for ov in ("none", "high"):
                base = 100.0 + 10 * seed + (5 if ov == "high" else 0)
                runs[f"hbrl-overlap={ov}-overlap_penalty={pen}-seed{seed}.csv"] = \
                    [base * (0.5 if pen == "fixed" and ov == "high" else 1.0)] * 20
    rows = _paired(load_folder(_folder(tmp_path, runs)), "env.overlap_penalty=none")
    got = {r["overlap"]: r for r in rows}
    assert set(got) == {"none", "high"} and all(r["overlap_penalty"] == "fixed" for r in rows)
    assert got["high"]["ratio_pct"] == pytest.approx(-50.0)
    assert got["high"]["wins"] == 0 and got["high"]["sign_p"] == pytest.approx(0.25)
    assert got["none"]["ratio_pct"] == pytest.approx(0.0) and got["none"]["sign_p"] == 1.0


def test_pairs_cut_to_equal_total_episodes(tmp_path: Path) -> None:
    # a run of 20 episodes against one of 30: both keep their first 20 (align total)
    runs = {"hbrl-seed0.csv": [30.0] * 20, "sac-seed0.csv": [10.0] * 10 + [40.0] * 20}
    rows = _paired(load_folder(_folder(tmp_path, runs)), "sac")
    # the SAC run's first 20 episodes: 10 of 10 and 10 of 40, mean 25 (its 30 would give 32.5)
    assert rows[0]["baseline_mean"] == pytest.approx(25.0)


def test_numeric_grid_values_match(tmp_path: Path) -> None:
    runs = {f"hbrl-N={n}-seed{s}.csv": [float(n * (s + 1))] * 20 for n in (2, 4) for s in (0, 1)}
    rows = _paired(load_folder(_folder(tmp_path, runs)), "env.N=2.0")
    assert len(rows) == 1 and rows[0]["ratio_pct"] == pytest.approx(100.0)


@pytest.mark.parametrize("baseline", ["train.bc_pretrain=true", "bc_pretrain=True",
                                      'train.bc_pretrain="True"'])
def test_boolean_and_quoted_grid_values_match(tmp_path: Path, baseline: str) -> None:
    """A TOML value (``true``, a quoted string) names the value a file name spells in Python
    (``True``): the form of the sweep's own ``--baseline``."""
    runs = {f"hbrl_plus-bc_pretrain={v}-seed{s}.csv": [float(10 * (s + 1) * (2 if v == "False"
                                                                              else 1))] * 20
            for v in ("True", "False") for s in (0, 1)}
    rows = _paired(load_folder(_folder(tmp_path, runs)), baseline)
    assert [(r["bc_pretrain"], r["baseline"]) for r in rows] == [("False", baseline)]
    assert rows[0]["ratio_pct"] == pytest.approx(100.0) and rows[0]["wins"] == 2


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
    runs = load_folder(path)
    rows = [r for m in sorted(metrics) for r in _paired(runs, baseline, m)]
    compared, problems = check_against(rows, path / "paired.csv")
    assert problems == [] and compared >= 2


@pytest.mark.slow
def test_a_check_that_compares_nothing_fails(tmp_path: Path) -> None:
    runs = {f"{m}-seed{s}.csv": [float(10 + s + (m == "hbrl"))] * 20 for m in ("hbrl", "sac")
            for s in range(3)}
    folder = _folder(tmp_path, runs)
    write_rows(folder / "paired.csv", _paired(load_folder(folder), "sac"))
    ok = _script(str(folder), "--baseline", "sac", "--check")
    assert ok.returncode == 0 and "check: 1 rows of" in ok.stdout, ok.stderr
    assert "| hbrl | sac |" in ok.stdout
    none = _script(str(folder), "--baseline", "hbrl", "--check")  # no row vs hbrl in the file
    assert none.returncode == 1 and "nothing checked" in none.stdout


def test_check_reports_a_disagreement(tmp_path: Path) -> None:
    runs = {f"{m}-seed{s}.csv": [float(10 + s + (m == "hbrl"))] * 20 for m in ("hbrl", "sac")
            for s in range(3)}
    folder = _folder(tmp_path, runs)
    rows = _paired(load_folder(folder), "sac")
    bad = [{**rows[0], "ratio_pct": rows[0]["ratio_pct"] + 1.0, "wins": 0}]
    write_rows(folder / "paired.csv", bad)
    compared, problems = check_against(rows, folder / "paired.csv")
    assert compared == 1 and len(problems) == 2
    assert "ratio_pct" in problems[0] and "wins 3.0 here, 0.0 in the file" in problems[1]
    write_rows(folder / "paired.csv", rows)
    assert check_against(rows, folder / "paired.csv") == (1, [])


@pytest.mark.slow
def test_bad_input_one_line_exit_2(tmp_path: Path) -> None:
    gone = _script(str(tmp_path / "missing"), "--baseline", "sac")
    assert gone.returncode == 2 and gone.stderr.count("\n") == 1 and "not a folder" in gone.stderr
    folder = _folder(tmp_path, {"hbrl-seed0.csv": [1.0] * 20, "sac-seed0.csv": [2.0] * 20})
    runs = load_folder(folder)
    with pytest.raises(ReportError, match="--baseline bc: no run of that method in the folder"):
        parse_baseline("bc", runs)
    with pytest.raises(ReportError, match=r"--baseline env\.N=2: N is not a grid field"):
        parse_baseline("env.N=2", runs)
    for args, needle in ((["--baseline", "bc"], "bc"), (["--baseline", "env.N=2"], "N"),
                         (["--baseline", "sac", "--check"], "paired.csv")):
        r = _script(str(folder), *args)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and needle in r.stderr, args
        assert r.stderr.startswith("error: ") and "Traceback" not in r.stderr


def test_summary_median_and_mean(tmp_path: Path) -> None:
    runs = {f"lgcp-planner=x-seed{s}.csv": [float(v)] * 5 for s, v in enumerate((1, 2, 9))}
    rows = summary_rows(load_folder(_folder(tmp_path, runs)), "final_reward")
    assert rows[0]["median"] == 2.0 and rows[0]["mean"] == pytest.approx(4.0)
    assert rows[0]["n"] == 3 and rows[0]["planner"] == "x"


def test_summary_of_episodes_to_sac_final_pairs_each_run_with_its_seed(tmp_path: Path) -> None:
    # SAC's finals 40 (seed 0) and 10 (seed 1); hbrl reaches 40 at episode 3, 10 at episode 1
    runs = {"sac-seed0.csv": [0.0] * 5 + [40.0] * 20, "sac-seed1.csv": [10.0] * 25,
            "hbrl-seed0.csv": [0.0, 0.0, 41.0] + [5.0] * 22, "hbrl-seed1.csv": [12.0] * 25}
    rows = {r["method"]: r for r in summary_rows(load_folder(_folder(tmp_path, runs)),
                                                 "episodes_to_sac_final")}
    assert rows["hbrl"]["n"] == 2 and rows["hbrl"]["mean"] == pytest.approx(2.0)
    assert rows["sac"]["mean"] == pytest.approx((6 + 1) / 2)  # SAC reaches its own final
