"""The takeover study's goals (hbrl.results.takeover_goals, experiments/takeover_goals.py) on hand-made
runs whose every number is worked out by hand below."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from hbrl.results.runs import Run
from hbrl.results.takeover_goals import late_check, scorecard, summarise
from hbrl.storage.io import METRIC_COLUMNS

ROOT = Path(__file__).resolve().parents[1]


def _rows(rewards: list[float], k_w: int) -> list[dict[str, Any]]:
    return [{"episode": i + 1, "phase": "explore" if i < k_w else "train", "reward": r}
            for i, r in enumerate(rewards)]


def _evals(points: dict[int, dict[str, float]]) -> list[dict[str, Any]]:
    """Evaluation rows: two scenarios per point, whose mean is the given value."""
    out = []
    for ep, by_policy in points.items():
        for policy, value in by_policy.items():
            out += [{"episode": ep, "policy": policy, "scenario": 0, "reward": value - 1.0},
                    {"episode": ep, "policy": policy, "scenario": 1, "reward": value + 1.0}]
    return out


def _run(method: str, seed: int, rewards: list[float], k_w: int,
         evals: dict[int, dict[str, float]]) -> Run:
    return Run(path=Path(f"{method}-seed{seed}.csv"), method=method, seed=seed, status="complete",
               K=len(rewards), K_w=k_w, config=None, rows=_rows(rewards, k_w),
               eval_rows=_evals(evals), source="exported")


def _study(seed: int, warm_final: float, actor_final: float) -> list[Run]:
    """One seed: K = 4 episodes, K_w = 1; the dip goal over the first 2 SAC episodes."""
    return [
        # warm: SAC episodes 2-3 earn 90 and 110 (mean 100); reaches sac_plus's 95% at episode 2
        _run("hbrl_plus", seed, [50, 90, 110, 120], 1,
             {1: {"planner": 60}, 2: {"actor": 95, "actor+planner": 96},
              4: {"actor": actor_final, "actor+planner": warm_final}}),
        # the planner alone earns 80 and 120 in the same episodes (mean 100): dip ratio 1.0
        _run("lgcp", seed, [50, 80, 120, 100], 0, {2: {"planner": 80}, 4: {"planner": 100}}),
        # the cold learner needs episode 4 to reach 95% of its own final (100)
        _run("sac_plus", seed, [10, 20, 30, 40], 0, {2: {"actor": 50}, 4: {"actor": 100}}),
        _run("sac", seed, [10, 20, 30, 40], 0, {4: {"actor": 80}}),
    ]


def test_scorecard_by_hand() -> None:
    card = scorecard(_study(7, warm_final=150.0, actor_final=135.0), first=2)
    assert len(card) == 1
    c = card[0]
    assert c["seed"] == 7
    # the last evaluation point (episode 4): actor+planner 150, actor 135; means of 2 scenarios
    assert c["final"] == pytest.approx(150.0) and c["actor_final"] == pytest.approx(135.0)
    assert c["planner_final"] == pytest.approx(100.0)
    assert c["cold_final"] == pytest.approx(100.0) and c["sac_final"] == pytest.approx(80.0)
    assert c["dip"] == pytest.approx(1.0)  # (90 + 110) / 2 over (80 + 120) / 2
    # reaching 95 (95% of 100): the warm run at episode 2 (96), the cold one at episode 4 (100)
    assert (c["to_cold"], c["cold_needs"]) == (2, 4) and c["speed"] == pytest.approx(0.5)
    assert c["actor_share"] == pytest.approx(0.9)


def test_summarise_verdicts_by_hand() -> None:
    # three seeds: the warm learner at 1.5x, 1.2x and 1.35x the planner alone (100): log ratios
    # whose mean is log(1.35...); the interval and verdicts follow from them
    runs = [r for s, (w, a) in enumerate([(150, 135), (120, 120), (135, 100)])
            for r in _study(s, w, a)]
    card = scorecard(runs, first=2)
    lines = summarise(card)
    logs = [math.log(1.5), math.log(1.2), math.log(1.35)]
    gm = math.exp(sum(logs) / 3) - 1
    assert f"{100 * gm:+.1f}%" in lines[0] and "3/3 above" in lines[0]
    # the interval: t_{0.975, 2} = 4.303 times the standard error of the log ratios
    m = sum(logs) / 3
    sd = math.sqrt(sum((x - m) ** 2 for x in logs) / 2)
    low = 100 * (math.exp(m - 4.302652729911275 * sd / math.sqrt(3)) - 1)
    assert f"[{low:+.1f}," in lines[0]
    assert lines[0].endswith("| met |") == (100 * gm >= 20 and low > 10)
    assert lines[1].endswith("| met |")  # against sac_plus's 100: +35%, every seed above
    assert "median 0.50 over 3 seeds (0 never reach it)" in lines[4] and lines[4].endswith("met |")
    # actor shares 0.9, 1.0 and 100/135 = 0.74: median 0.90, met (at least 0.90)
    assert "median 0.90 (range 0.74-1.00)" in lines[5] and lines[5].endswith("| met |")


def test_never_reaching_counts_as_slow() -> None:
    runs = _study(1, 150, 135)
    warm = runs[0]
    warm.eval_rows = [r for r in warm.eval_rows if r["episode"] != 2]  # only the final point
    for r in warm.eval_rows:
        r["reward"] = 40.0  # below 95% of sac_plus's final at every point
    card = scorecard(runs, first=2)
    assert card[0]["to_cold"] is None and math.isinf(card[0]["speed"])
    assert "(1 never reach it)" in summarise(card)[4]


def _write_export(folder: Path, runs: list[Run]) -> None:
    for run in runs:
        with (folder / f"{run.method}-seed{run.seed}.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(METRIC_COLUMNS))
            w.writeheader()
            for r in run.rows:
                w.writerow({c: r.get(c, 0.0) for c in METRIC_COLUMNS})
        with (folder / f"{run.method}-seed{run.seed}.eval.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["episode", "policy", "scenario", "reward"])
            w.writeheader()
            w.writerows(run.eval_rows)


@pytest.mark.slow
def test_command_line(tmp_path: Path) -> None:
    _write_export(tmp_path, _study(3, 150, 135) + _study(4, 120, 120))
    script = str(ROOT / "experiments" / "takeover_goals.py")
    out = subprocess.run([sys.executable, script, str(tmp_path), "--csv",
                          str(tmp_path / "goals.csv")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "`hbrl_plus` on 2 seeds" in out.stdout and "| no dip" in out.stdout
    with (tmp_path / "goals.csv").open() as fh:
        assert [int(r["seed"]) for r in csv.DictReader(fh)] == [3, 4]
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = subprocess.run([sys.executable, script, str(empty)], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


def _late_run(seed: int, shares: list[float], ent: list[float], final: float) -> Run:
    """K_w = 1 Phase-1 episode, then one training row per share."""
    rows = [{"episode": 1, "phase": "explore", "reward": 1.0, "planner_share": "",
             "ent_coef": ""}]
    rows += [{"episode": i + 2, "phase": "train", "reward": 1.0, "planner_share": s,
              "ent_coef": e} for i, (s, e) in enumerate(zip(shares, ent, strict=True))]
    return Run(path=Path(f"hbrl_plus-seed{seed}.csv"), method="hbrl_plus", seed=seed,
               status="complete", K=len(rows), K_w=1, config=None, rows=rows,
               eval_rows=_evals({len(rows): {"actor+planner": final}}), source="exported")


def test_late_check_by_hand() -> None:
    # last 3 training episodes (last=3): seed 1 shares 0.9, 0.2, 0.2, 0.2 -> mean of the last 3
    # = 0.2; seed 2 0.4, 0.6, 0.5 -> 0.5; seed 3 0.1, 0.1, 0.4 -> 0.2. Median share 0.2 < 0.5.
    # Final temperatures 0.3, 2.0, 0.9: median 0.9 <= 1.0. Passes.
    runs = [_late_run(1, [0.9, 0.2, 0.2, 0.2], [1.0, 0.5, 0.4, 0.3], 120.0),
            _late_run(2, [0.4, 0.6, 0.5], [0.5, 1.0, 2.0], 80.0),
            _late_run(3, [0.1, 0.1, 0.4], [0.7, 0.8, 0.9], 100.0)]
    r = late_check(runs, [1, 2, 3], last=3)
    assert r["per_seed"][1]["planner_share"] == pytest.approx(0.2)
    assert r["per_seed"][2]["planner_share"] == pytest.approx(0.5)
    assert r["per_seed"][1]["final_eval"] == pytest.approx(120.0)
    assert r["median_planner_share"] == pytest.approx(0.2)
    assert r["median_final_ent_coef"] == pytest.approx(0.9)
    assert r["passes"] is True
    # the temperature runs away on a second seed: median final 2.0 fails the check
    runs[2] = _late_run(3, [0.1, 0.1, 0.4], [0.7, 0.8, 2.5], 100.0)
    r = late_check(runs, [1, 2, 3], last=3)
    assert r["median_final_ent_coef"] == pytest.approx(2.0) and r["passes"] is False
    # a seed not finished: reported, never a pass
    r = late_check(runs[:2], [1, 2, 3], last=3)
    assert r["seeds"] == [1, 2] and r["passes"] is False
    # the planner keeps the fleet: shares 0.6 on two of three seeds
    runs = [_late_run(s, [0.6, 0.6, 0.6], [0.3, 0.3, 0.3], 1.0) for s in (1, 2)]
    runs.append(_late_run(3, [0.1, 0.1, 0.1], [0.3, 0.3, 0.3], 1.0))
    assert late_check(runs, [1, 2, 3], last=3)["passes"] is False
