"""The staged run's stopping rule (`hbrl.results.metrics.stopping_decision`, `pairs_for_power`) and its
status block (`hbrl.results.staged`, the command experiments/staged_status.py): its tables against the
sweep's committed paired.csv, the seeds it counts, the block it writes between markers, and bad
input."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hbrl.results.comparison import Baseline, check_against, compare, paired_rows
from hbrl.results.metrics import pairs_for_power, stopping_decision, t_quantile
from hbrl.results.runs import ReportError, load_folder
from hbrl.results.staged import BEGIN, END, machines_line, status, write_between
from hbrl.storage.io import write_metrics

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "docs" / "results" / "raw" / "methods-paper"
SCRIPT = ROOT / "experiments" / "staged_status.py"
SAC = Baseline("sac", method="sac")


def _script(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=300)


def _need(n: int, sd: float, effect: float) -> float:
    return ((t_quantile(0.975, n - 1) + t_quantile(0.8, n - 1)) * sd / effect) ** 2


@settings(max_examples=25, deadline=None)
@given(st.floats(0.01, 1.5), st.floats(0.02, 0.5))
def test_pairs_for_power_is_the_smallest_n_that_suffices(sd: float, effect: float) -> None:
    n = pairs_for_power(sd, effect)
    assert n >= _need(n, sd, effect)
    if n > 2:
        assert n - 1 < _need(n - 1, sd, effect)


def test_pairs_for_power_known_values() -> None:
    # sd 0.4 of the log ratios against log(1.1): the normal formula gives 138.3, t adds ~2
    assert pairs_for_power(0.4) == 141
    assert pairs_for_power(0.0) == 2
    assert pairs_for_power(0.4) < pairs_for_power(0.5)
    with pytest.raises(ValueError, match="sd must be finite"):
        pairs_for_power(math.nan)


def _pairs(ratios: list[float]) -> tuple[list[float], list[float]]:
    base = [100.0 + i for i in range(len(ratios))]
    return [r * b for r, b in zip(ratios, base, strict=True)], base


def test_stopping_decision_each_outcome() -> None:
    spread = [1.0 + 0.01 * ((i % 5) - 2) for i in range(20)]  # +-2%, mean 1
    a, b = _pairs([1.3 * s for s in spread])
    assert stopping_decision(a, b)["decision"] == "effect"
    a, b = _pairs(spread)
    d = stopping_decision(a, b)
    assert d["decision"] == "no effect"
    assert -10 < d["ratio_ci_low_pct"] < 0 < d["ratio_ci_high_pct"] < 10
    wide = [0.6, 1.6] * 10
    a, b = _pairs(wide)
    d = stopping_decision(a, b)
    assert d["decision"] == "extend"
    assert d["n_pairs"] == 20 and d["n_needed"] > 20
    assert stopping_decision(a[:19], b[:19])["decision"] == "wait"
    # the pairs needed come from the spread of the log ratios
    logs = [math.log(x) for x in wide]
    sd = (sum((v - sum(logs) / 20) ** 2 for v in logs) / 19) ** 0.5
    assert d["n_needed"] == pairs_for_power(sd, math.log(1.1))


def test_stopping_decision_takes_one_look() -> None:
    # an extension: the target is the look's and stays so while later pairs shrink the spread
    wide = [0.6, 1.6] * 10
    target = stopping_decision(*_pairs(wide))["n_needed"]
    a, b = _pairs([*wide, *([1.0] * 10)])
    d = stopping_decision(a, b)
    assert d["decision"] == "extend" and d["n_needed"] == target and d["n_pairs"] == 30
    # at the target: the verdict on all pairs
    a, b = _pairs([*wide, *([1.0] * (target - 20))])
    d = stopping_decision(a, b)
    assert d["n_pairs"] == target and d["decision"] in ("effect", "no effect", "inconclusive")
    assert d["decision"] == "no effect"  # 20 wide pairs among many ties: within +-10%
    # a stop keeps the look's decision whatever follows
    spread = [1.0 + 0.01 * ((i % 5) - 2) for i in range(20)]
    a, b = _pairs([*(1.3 * s for s in spread), *([0.6, 1.6] * 10)])
    assert stopping_decision(a, b)["decision"] == "effect"


def test_status_of_the_committed_staged_run_matches_its_paired_csv() -> None:
    block = status(PAPER, "sac", look=20, workers=2)
    runs = load_folder(PAPER)
    n_sac = sum(r.method == "sac" for r in runs)
    assert f"`sac` on {n_sac} seed(s) (0-{n_sac - 1})" in block
    # the per-seed table and the primary comparison, worked out here from the raw CSVs (the
    # csv module, NumPy and SciPy): each run's final reward is the mean of its last 20 episodes
    # (all 200-episode runs: the total alignment cuts nothing)
    from scipy import stats

    def final(method: str, seed: int) -> float:
        with (PAPER / f"{method}-seed{seed}.csv").open(newline="") as fh:
            rewards = [float(r["reward"]) for r in csv.DictReader(fh)]
        assert len(rewards) == 200, (method, seed)
        return float(np.mean(rewards[-20:]))

    seeds = range(n_sac)
    sac = np.array([final("sac", k) for k in seeds])
    lines = block.splitlines()
    for method in ("hbrl", "hbrl_plus"):
        a = np.array([final(method, k) for k in seeds])
        logs = np.log(a / sac)
        lo, hi = stats.t.interval(0.95, n_sac - 1, loc=logs.mean(), scale=stats.sem(logs))
        d = a - sac
        ci = stats.t.ppf(0.975, n_sac - 1) * stats.sem(d)
        wins = int((a > sac).sum())
        want = [100 * np.expm1(logs.mean()), 100 * np.expm1(lo), 100 * np.expm1(hi),
                wins, n_sac, stats.binomtest(wins, n_sac).pvalue,
                100 * d.mean() / sac.mean(), 100 * ci / sac.mean()]
        # the first table of comparisons is the primary one (final reward, equal totals)
        row = next(x for x in lines if x.startswith(f"| {method} | sac | "))
        got = [float(v) for v in re.findall(r"[-+]?\d+(?:\.\d+)?", row.split("|")[3])]
        got += [float(v) for v in re.findall(r"[-+]?\d+(?:\.\d+)?", row.split("|")[4])[:2]]
        assert got[:3] == pytest.approx(want[:3], abs=0.051), (method, row)
        assert got[3:5] == want[3:5], (method, row)
        assert got[5] == pytest.approx(want[5], rel=2e-3), (method, row)
        assert got[6:] == pytest.approx(want[6:], abs=0.051), (method, row)
        for k in seeds:  # the per-seed table: rounded rewards and ratios
            cells = next(x for x in lines if x.startswith(f"| {k} | ")).split("|")[1:-1]
            col = 2 if method == "hbrl" else 4
            assert int(cells[1].strip().replace(",", "")) == round(sac[k]), (k, cells)
            assert int(cells[col].strip().replace(",", "")) == round(a[k]), (method, k)
            assert float(cells[col + 1].strip().rstrip("x")) == pytest.approx(a[k] / sac[k],
                                                                             abs=0.0051)
    for metric in ("final_reward", "episodes_to_sac_final"):  # the sweep's committed numbers
        compared, problems = check_against(paired_rows(runs, SAC, metric, "total"),
                                           PAPER / "paired.csv")
        assert compared == 2 and not problems
    assert "| hbrl vs sac |" in block and "| hbrl_plus vs sac |" in block
    for c in compare(runs, SAC, "final_reward", "total"):
        method, per = c.method, c.pairs
        a, b = [x for _, x, _ in per], [y for _, _, y in per]
        d = stopping_decision(a, b, look=20)
        assert (d["decision"] == "wait") == (len(per) < 20)
        assert f"| {method} vs sac | {len(per)} |" in block
        assert f"| {d['decision']} | {d['n_needed']} |" in block
        assert (d["decision"] == "extend") == (f"`{method}` {d['n_needed']}" in block)


def _rows(rewards: list[float], wall: float = 60.0) -> list[dict[str, Any]]:
    return [{"episode": i + 1, "phase": "train", "reward": r, "reward_mean": r / 100,
             "service": r / 5, "explore": 1.0, "overlap": 0.0, "travel": 1.0, "mean_var": 0.5,
             "belief_corr": 0.8, "coverage": 0.5, "wall_s": wall, "ent_coef": math.nan,
             "actor_loss": math.nan, "critic_loss": math.nan} for i, r in enumerate(rewards)]


def test_gaps_minutes_and_what_is_left(tmp_path: Path) -> None:
    for seed in (0, 1, 3):
        write_metrics(tmp_path / f"sac-seed{seed}.csv", _rows([10.0 + seed] * 30, wall=20.0))
    for seed in (0, 1):
        write_metrics(tmp_path / f"hbrl-seed{seed}.csv", _rows([12.0] * 30, wall=40.0))
    block = status(tmp_path, "sac", look=4, workers=2)
    assert "`sac` on 3 seed(s) (0-1, 3)" in block
    assert "Seeds left out so far: `sac` 2; `hbrl` " not in block
    assert "`sac` 2" in block
    # 30 episodes of 20 s = 10 min; 30 of 40 s = 20 min
    assert "`sac` 10 to 10 (median 10)" in block and "`hbrl` 20 to 20 (median 20)" in block
    # 1 sac seed (10 min) and 2 hbrl seeds (40 min) are missing: 50 min, 25 with 2 workers
    assert "1 seed(s) of `sac`, 2 seed(s) of `hbrl`" in block
    assert "about 0.8 hours of one worker, 0.4 hours with 2 workers" in block


def test_extend_asks_each_method_for_its_pairs_and_the_baseline_for_the_most(
        tmp_path: Path) -> None:
    # 4 pairs, the look at 4: hbrl's ratios spread 0.6x to 1.6x (extend), hbrl_plus's are 1.5x on
    # every seed (an effect, nothing more asked)
    for seed, ratio in enumerate([0.6, 1.6, 0.6, 1.6]):
        write_metrics(tmp_path / f"sac-seed{seed}.csv", _rows([100.0] * 30, wall=20.0))
        write_metrics(tmp_path / f"hbrl-seed{seed}.csv", _rows([100.0 * ratio] * 30, wall=40.0))
        write_metrics(tmp_path / f"hbrl_plus-seed{seed}.csv", _rows([150.0] * 30, wall=60.0))
    block = status(tmp_path, "sac", look=4, workers=2)
    assert "Every method has the 4 seeds of the first look." in block
    d = stopping_decision([60.0, 160.0, 60.0, 160.0], [100.0] * 4, look=4)
    n = d["n_needed"]
    assert d["decision"] == "extend" and n > 4
    assert "| hbrl vs sac | 4 |" in block and "| extend |" in block and "| effect |" in block
    # sac and hbrl both go to n pairs: (n - 4) seeds of 10 and 20 min each; hbrl_plus to none
    hours = (n - 4) * 30 / 60
    assert (f"To extend to the rule's pairs (`hbrl` {n}): {n - 4} more seed(s) of `sac`, "
            f"{n - 4} more seed(s) of `hbrl`; at the median times above, about {hours:.1f} "
            f"hours of one worker, {hours / 2:.1f} hours with 2 workers.") in block


def _write_pairs(folder: Path, ratios: list[float]) -> None:
    for seed, ratio in enumerate(ratios):
        write_metrics(folder / f"sac-seed{seed}.csv", _rows([100.0] * 30))
        write_metrics(folder / f"hbrl-seed{seed}.csv", _rows([100.0 * ratio] * 30))


def test_the_extension_counts_toward_the_looks_target_without_a_new_look(tmp_path: Path) -> None:
    look_ratios = [0.6, 1.6, 0.6, 1.6]
    at_look = stopping_decision([100.0 * r for r in look_ratios], [100.0] * 4, look=4)
    target = at_look["n_needed"]
    assert at_look["decision"] == "extend" and target > 6
    # two more pairs at 1.0x shrink the spread: a look now would ask for fewer pairs, and the
    # rule keeps the look's
    ratios = [*look_ratios, 1.0, 1.0]
    now = stopping_decision([100.0 * r for r in ratios], [100.0] * 6, look=6)  # a look now
    assert now["n_needed"] < target
    _write_pairs(tmp_path, ratios)
    block = status(tmp_path, "sac", look=4, workers=2)
    assert "| hbrl vs sac | 6 |" in block and f"| extend (6 of {target}) | {target} |" in block
    assert f"(`hbrl` {target}): {target - 6} more seed(s) of `sac`" in block


@pytest.mark.parametrize(("tail", "expected"), [
    ([1.05, 0.975], "no effect"), ([1.3, 1.35], "effect"), ([0.6, 1.6], "inconclusive")])
def test_at_the_target_the_rule_gives_its_verdict_on_all_pairs(
        tmp_path: Path, tail: list[float], expected: str) -> None:
    look_ratios = [1.1, 0.9, 1.1, 0.9]
    at_look = stopping_decision([100.0 * r for r in look_ratios], [100.0] * 4, look=4)
    target = at_look["n_needed"]
    assert at_look["decision"] == "extend" and target == 14
    ratios = [*look_ratios, *(tail * target)][:target]
    _write_pairs(tmp_path, ratios)
    # the interval of all pairs, judged as a look at the target would judge it
    d = stopping_decision([100.0 * r for r in ratios], [100.0] * target, look=target)
    assert d["decision"] == (expected if expected != "inconclusive" else "extend")
    block = status(tmp_path, "sac", look=4, workers=2)
    assert f"| hbrl vs sac | {target} |" in block and f"| {expected} | {target} |" in block
    assert "To extend" not in block


def test_nothing_to_extend_before_the_look(tmp_path: Path) -> None:
    for seed, ratio in enumerate([0.6, 1.6, 0.6]):
        write_metrics(tmp_path / f"sac-seed{seed}.csv", _rows([100.0] * 30))
        write_metrics(tmp_path / f"hbrl-seed{seed}.csv", _rows([100.0 * ratio] * 30))
    block = status(tmp_path, "sac", look=4, workers=2)
    assert "| wait |" in block and "To extend" not in block


def test_machines_of_each_method_from_the_manifest(tmp_path: Path) -> None:
    amd = {"cpu": "AMD EPYC 7B13", "core_isa": "avx2", "torch": "2.15.0", "torch_cpu": "AVX2"}
    xeon = {"cpu": "Intel Xeon", "core_isa": "avx512", "torch": "2.15.0", "torch_cpu": "AVX512"}
    runs: dict[str, Any] = {}
    for method, seed, machines in (("sac", 0, [amd]), ("sac", 1, [amd]), ("sac", 2, [xeon]),
                                   ("hbrl", 0, [amd, xeon]), ("hbrl", 1, []), ("hbrl", 2, None)):
        name = f"{method}-seed{seed}.csv"
        write_metrics(tmp_path / name, _rows([10.0] * 30))
        runs[name] = {"run": f"{method}-x{seed}", "method": method, "seed": seed,
                      **({} if machines is None else {"machines": machines})}
    assert machines_line(tmp_path, ["sac", "hbrl"]) == ""  # no manifest: no line
    (tmp_path / "runs.json").write_text(json.dumps({"experiment": "e", "runs": runs}))
    line = status(tmp_path, "sac", look=4, workers=2).splitlines()[-1]
    assert line == (
        "Machines (`runs.json`): AMD EPYC 7B13 (core avx2, torch AVX2): `sac` 0-1; "
        "AMD EPYC 7B13 (core avx2, torch AVX2) then Intel Xeon (core avx512, torch AVX512): "
        "`hbrl` 0; Intel Xeon (core avx512, torch AVX512): `sac` 2; not recorded: `hbrl` 1-2.")
    (tmp_path / "runs.json").write_text(json.dumps({"runs": {"sac-seed0.csv": {"run": "x"}}}))
    with pytest.raises(ReportError, match=r"runs\.json: not a sweep manifest"):
        machines_line(tmp_path, ["sac"])


@pytest.mark.slow
def test_write_between_markers_keeps_the_prose(tmp_path: Path) -> None:
    for seed in (0, 1):
        write_metrics(tmp_path / f"sac-seed{seed}.csv", _rows([10.0] * 30))
        write_metrics(tmp_path / f"hbrl-seed{seed}.csv", _rows([12.0] * 30))
    doc = tmp_path / "doc.md"
    doc.write_text(f"intro\n{BEGIN}\nold block\n{END}\noutro\n")
    write_between(doc, status(tmp_path, "sac", look=2, workers=2))
    text = doc.read_text()
    assert text.startswith(f"intro\n{BEGIN}\nExported: ") and text.endswith(f"{END}\noutro\n")
    assert "old block" not in text
    assert "| hbrl vs sac | 2 | +20.0% [+20.0, +20.0] | effect |" in text
    # the command writes the same block, and twice gives the same file
    for _ in range(2):
        r = _script(str(tmp_path), "--write", str(doc), "--look", "2")
        assert r.returncode == 0 and r.stdout == "", r.stderr
        assert doc.read_text() == text


@pytest.mark.slow
def test_bad_input_one_line_exit_2(tmp_path: Path) -> None:
    write_metrics(tmp_path / "sac-seed0.csv", _rows([10.0] * 30))
    doc = tmp_path / "doc.md"
    doc.write_text("no markers here\n")
    with pytest.raises(ReportError, match=r"doc\.md: needs one <!-- staged-status:begin -->"):
        write_between(doc, "block")
    assert doc.read_text() == "no markers here\n"
    grid = tmp_path / "grid"
    grid.mkdir()
    write_metrics(grid / "sac-decay=0.9-seed0.csv", _rows([10.0] * 30))
    for args, needle in (([str(tmp_path), "--write", str(doc)], "doc.md: needs one <!-- "),
                         ([str(tmp_path), "--baseline", "lgcp"], "no run of the baseline 'lgcp'"),
                         ([str(tmp_path / "missing")], "not a folder"),
                         ([str(grid)], "grid values"), ([str(tmp_path), "--look", "1"], "--look")):
        r = _script(*args)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and needle in r.stderr, args
        assert r.stderr.startswith("error: ")
    assert doc.read_text() == "no markers here\n"


def _write_eval(path: Path, value: float) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["episode", "policy", "scenario", "reward"])
        w.writerows([[10, "actor", 0, value * 0.8], [30, "actor", 0, value - 1.0],
                     [30, "actor", 1, value + 1.0]])


def test_final_evaluation_return_as_the_primary_metric_and_the_sign_guard(
        tmp_path: Path) -> None:
    # 5 pairs, every one won (ratios 1.4 to 1.6): the interval excludes 0, but the exact sign
    # test of 5 wins out of 5 is 2 / 2^5 = 0.0625, so the guarded rule does not claim the effect
    ratios = [1.4, 1.5, 1.6, 1.45, 1.55]
    for seed, ratio in enumerate(ratios):
        for method, value in (("sac_plus", 100.0), ("hbrl_plus", 100.0 * ratio)):
            write_metrics(tmp_path / f"{method}-seed{seed}.csv", _rows([1.0] * 30))
            _write_eval(tmp_path / f"{method}-seed{seed}.eval.csv", value)
    plain = status(tmp_path, "sac_plus", look=5, workers=2, metric="final_eval_return")
    guarded = status(tmp_path, "sac_plus", look=5, workers=2, metric="final_eval_return",
                     sign_guard=True)
    # the per-seed table holds the last evaluation's mean (the training rewards are all 1.0)
    assert "| 0 | 100.0 | 140.0 | 1.40x |" in plain
    gm = math.exp(sum(math.log(r) for r in ratios) / 5)
    assert f"+{100 * (gm - 1):.1f}%" in plain and "| hbrl_plus vs sac_plus | 5 |" in plain
    assert "| effect |" in plain
    assert "| extend (sign test p = 0.062) |" in guarded and "| effect |" not in guarded
    with pytest.raises(ReportError, match="primary metric"):
        status(tmp_path, "sac_plus", look=5, workers=2, metric="switch_dip")
