"""`hbrl.results.metrics` on hand-computed numbers (ratio statistics, sign test, alignment, rliable
aggregates), the sweep's paired statistics on hand-made run folders, the normalised score with a
stand-in for the reference planners, older metrics files, and console tables at 80 columns."""

from __future__ import annotations

import importlib.machinery
import io
import json
import math
import re
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rich.console import Console

from hbrl.results.metrics import (
    align_rows,
    fmt_num,
    fmt_stat,
    normalized_score,
    paired_stats,
    ratio_stats,
    score_aggregates,
    sign_test_p,
)
from hbrl.results.tables import fit_table, fmt_compact, paired_table, summary_table
from hbrl.storage.io import read_metrics, write_eval, write_metrics
from hbrl.sweeps.sweep import aggregate, load_experiment, paired

T975_2 = 4.302652729749464  # Student t, 97.5 % quantile, 2 degrees of freedom


# -- ratio statistics and the sign test ---------------------------------------------------------

def test_ratio_stats_hand_values() -> None:
    # log ratios ln 2, -ln 2, ln 2: mean ln2 / 3, sample sd 2 ln2 / sqrt(3)
    r = ratio_stats([2.0, 1.0, 4.0], [1.0, 2.0, 2.0])
    ln2 = math.log(2.0)
    half = T975_2 * (2 * ln2 / math.sqrt(3)) / math.sqrt(3)
    assert r["ratio_pct"] == pytest.approx(100 * (2 ** (1 / 3) - 1))
    assert r["ratio_ci_low_pct"] == pytest.approx(100 * math.expm1(ln2 / 3 - half))
    assert r["ratio_ci_high_pct"] == pytest.approx(100 * math.expm1(ln2 / 3 + half))
    assert (r["n_ratio"], r["n_nonpositive"], r["wins"]) == (3, 0, 2)
    assert r["sign_p"] == pytest.approx(1.0)  # 2 of 3: 2 * P(W <= 1) = 2 * 4/8


def test_ratio_stats_leaves_out_non_positive_pairs_and_counts_them() -> None:
    # (-1, 2) and (4, 0) have no log ratio; the ratios of (2, 1) and (3, 1.5) are both 2
    r = ratio_stats([2.0, -1.0, 4.0, 3.0], [1.0, 2.0, 0.0, 1.5])
    assert (r["n_ratio"], r["n_nonpositive"]) == (2, 2)
    assert r["ratio_pct"] == pytest.approx(100.0)
    assert r["ratio_ci_low_pct"] == pytest.approx(100.0)  # both ratios equal: zero width
    assert r["wins"] == 3  # the sign test uses every pair: 3 of 4
    assert r["sign_p"] == pytest.approx(2 * (1 + 4) / 16)
    one = ratio_stats([5.0, -1.0], [1.0, 1.0])  # one ratio: no interval
    assert one["ratio_pct"] == pytest.approx(400.0) and math.isnan(one["ratio_ci_low_pct"])
    none = ratio_stats([-1.0], [1.0])
    assert none["n_ratio"] == 0 and math.isnan(none["ratio_pct"])
    with pytest.raises(ValueError, match="baseline values"):
        ratio_stats([1.0], [1.0, 2.0])


def test_sign_test_exact_values() -> None:
    assert sign_test_p(8, 8) == pytest.approx(2 / 256)  # 8 of 8 seeds: p = 0.0078
    assert sign_test_p(0, 8) == pytest.approx(2 / 256)
    assert sign_test_p(4, 8) == 1.0
    assert sign_test_p(7, 10) == pytest.approx(2 * (1 + 10 + 45 + 120) / 1024)
    assert sign_test_p(0, 0) == 1.0
    ties = ratio_stats([1.0, 2.0, 3.0], [1.0, 1.0, 1.0])  # a tie is left out of the test
    assert ties["wins"] == 2 and ties["sign_p"] == pytest.approx(2 * 1 / 4)


def test_paired_stats_hand_values() -> None:
    p = paired_stats([1.0, 2.0, 3.0], [10.0, 10.0, 10.0])
    half = T975_2 * 1.0 / math.sqrt(3)
    assert (p["n"], p["baseline_mean"], p["diff"]) == (3, 10.0, 2.0)
    assert p["diff_ci95"] == pytest.approx(half)
    assert p["rel_pct"] == pytest.approx(20.0) and p["rel_ci95_pct"] == pytest.approx(10 * half)


def test_normalized_score_and_formatting() -> None:
    assert normalized_score(150.0, 100.0, 300.0) == pytest.approx(0.25)
    assert normalized_score(50.0, 100.0, 300.0) == pytest.approx(-0.25)
    assert normalized_score(None, 0.0, 1.0) is None and normalized_score(5.0, 2.0, 2.0) is None
    assert fmt_stat(64052.3, 1234.5) == "64,052 ± 1,234"
    assert fmt_stat(0.5, None) == "0.500 (n=1)" and fmt_stat(None, None) == "–"
    assert fmt_stat(float("nan"), 1.0) == "–"
    assert fmt_compact(64052.3) == "6.41e4" and fmt_compact(-1276000.0) == "-1.28e6"
    assert fmt_compact(12.34) == fmt_num(12.34) == "12.3"


def _rows(phases: str, rewards: list[float]) -> list[dict[str, Any]]:
    return [{"episode": i + 1, "phase": {"e": "explore", "t": "train"}[p], "reward": r}
            for i, (p, r) in enumerate(zip(phases, rewards, strict=True))]


def test_align_rows_total_and_sac() -> None:
    hbrl = _rows("eettt", [9, 9, 1, 2, 3])  # K = 5, K_w = 2: 3 SAC episodes
    sac = _rows("ttttt", [1, 2, 3, 4, 5])
    a, b = align_rows(hbrl, sac, "total")
    assert (len(a), len(b)) == (5, 5)
    a, b = align_rows(hbrl, sac, "sac")  # pure SAC's first 3 episodes meet HBRL's 3
    assert [r["reward"] for r in a] == [9, 9, 1, 2, 3] and [r["reward"] for r in b] == [1, 2, 3]
    a, b = align_rows(hbrl, sac[:4], "total")
    assert (len(a), len(b)) == (4, 4)
    with pytest.raises(ValueError, match="align"):
        align_rows(hbrl, sac, "episodes")  # type: ignore[arg-type]


# -- metrics of the evaluation during training (eval.csv) ------------------------------------------

def _eval(points: dict[int, dict[str, list[float]]]) -> list[dict[str, Any]]:
    """Evaluation rows: ``{episode: {policy: [reward of scenario 0, 1, ...]}}``."""
    return [{"episode": ep, "policy": policy, "scenario": j, "reward": r}
            for ep, by in points.items() for policy, rewards in by.items()
            for j, r in enumerate(rewards)]


def test_final_eval_and_actor_returns_by_hand() -> None:
    from hbrl.results.metrics import (
        eval_episodes_to_reach,
        eval_returns,
        final_actor_return,
        final_eval_return,
    )

    rows = _eval({10: {"planner": [100.0, 200.0]},
                  20: {"actor": [50.0, 70.0], "actor+planner": [80.0, 100.0]}})
    assert final_eval_return(rows) == pytest.approx(90.0)  # actor+planner at the last point
    assert final_actor_return(rows) == pytest.approx(60.0)  # the actor alone there
    assert final_eval_return([r for r in rows if r["policy"] != "actor+planner"]) == 60.0
    planner_only = _eval({10: {"planner": [100.0, 200.0]}, 20: {"planner": [300.0, 500.0]}})
    assert final_eval_return(planner_only) == final_actor_return(planner_only) == 400.0
    assert final_eval_return([]) is None and final_actor_return([]) is None
    # the curve: the preferred policy at each point
    assert eval_returns(rows) == [(10, 150.0), (20, 90.0)]
    assert eval_episodes_to_reach(rows, 100.0) == 10  # 150 >= 95 already at episode 10
    assert eval_episodes_to_reach(rows, 94.0) == 10
    assert eval_episodes_to_reach(rows, 200.0) is None  # 190 is never reached
    assert eval_episodes_to_reach(rows, 160.0) is None  # 152 neither (150 at 10, 90 at 20)
    # a negative target: 95% of it lies 5% of |target| below it
    neg = _eval({5: {"actor": [-120.0]}, 10: {"actor": [-104.0]}})
    assert eval_episodes_to_reach(neg, -100.0) == 10  # -104 >= -105; -120 is not


def test_registry_lists_each_metric_once_with_its_source() -> None:
    from hbrl.config import ConfigError
    from hbrl.results.metric_registry import COMPARABLE, METRICS, SUMMARY, Targets, check_metric
    from hbrl.results.runs import Run

    assert list(METRICS)[:10] == ["final_reward", "normalized_final_reward", "final_service",
                                  "final_overlap", "convergence_episode", "episodes_to_sac_final",
                                  "mean_var", "belief_corr_final", "wall_s_per_episode",
                                  "switch_dip"]
    assert "eval_episodes_to_baseline_final" in COMPARABLE  # paired only ...
    assert "eval_episodes_to_baseline_final" not in SUMMARY  # ... not a run alone
    assert "eval_reward" in METRICS and "eval_reward" not in COMPARABLE  # hbrl evaluate's own
    with pytest.raises(ConfigError, match=r"--metric reward: unknown metric \(choose from "
                                          r"final_reward, normalized_final_reward, "):
        check_metric("reward")
    rows = [{"episode": k + 1, "phase": "train", "reward": float(r), "service": 1.0,
             "overlap": 0.0, "mean_var": 0.5, "belief_corr": 0.5, "wall_s": 0.1}
            for k, r in enumerate([10, 20, 30])]
    run = Run(Path("r"), "sac", 0, "complete", 3, 0, None, rows)
    m = METRICS["final_eval_return"]
    assert not m.available(run) and m.value(run) is None  # no evaluation rows: no value
    run.eval_rows = _eval({3: {"actor": [40.0, 60.0]}})
    assert m.value(run) == 50.0 and METRICS["final_actor_return"].value(run) == 50.0
    to_sac = METRICS["episodes_to_sac_final"]
    assert to_sac.value(run) is None and to_sac.value(run, Targets(sac_final=19.0)) == 2
    base = METRICS["eval_episodes_to_baseline_final"]
    assert base.value(run, Targets(baseline_eval=60.0)) is None  # 50 < 57
    assert base.value(run, Targets(baseline_eval=52.0)) == 3  # 50 >= 49.4


def test_canonical_grid_values() -> None:
    from hbrl.results.comparison import canonical, point_key, same_value

    assert canonical(2) == canonical("2") == canonical("2.0") == canonical(2.0) == "2.0"
    assert canonical(True) == canonical("True") == canonical("true") == "true"
    assert canonical('"auto"') == canonical("auto") == "auto"
    assert not same_value("0.4", "0.8") and same_value("-0.5", -0.5)
    assert point_key({"env.N": 2, "env.L": "1"}) == (("env.L", "1.0"), ("env.N", "2.0"))


# -- rliable aggregates ---------------------------------------------------------------------------

def test_score_aggregates_iqm_poi_and_reproducible() -> None:
    a = [0.1, 0.9, 0.3, 0.5, 0.2, 0.8, 0.4, 0.6]
    b = [0.0, 0.2, 0.1, 0.3, 0.25, 0.15, 0.05, 0.35]
    agg = score_aggregates({"m": a, "base": b}, "base", reps=300)
    assert agg["m"]["iqm"] == pytest.approx(np.mean(sorted(a)[2:6]))  # middle 50 % of 8 seeds
    assert agg["m"]["mean"] == pytest.approx(np.mean(a))
    wins = sum((x > y) + 0.5 * (x == y) for x in a for y in b) / (len(a) * len(b))
    assert agg["m"]["poi"] == pytest.approx(wins)  # P(X > Y) over all pairs of seeds
    assert "poi" not in agg["base"]
    for k in ("iqm", "mean", "poi"):
        assert agg["m"][f"{k}_low"] <= agg["m"][k] <= agg["m"][f"{k}_high"]
    state = np.random.get_state()[1].copy()  # noqa: NPY002
    assert score_aggregates({"m": a, "base": b}, "base", reps=300) == agg  # seeded draws
    assert (np.random.get_state()[1] == state).all()  # noqa: NPY002 (global RNG restored)


# -- the sweep's paired statistics on hand-made run folders --------------------------------------

#: final rewards: SAC 35, 100, 5; HBRL (4 SAC episodes after K_w = 2) 36.5, 77.5, 3.0
REWARDS = {
    ("sac", 0): [10, 20, 30, 40, 50, 60], ("sac", 1): [100] * 6, ("sac", 2): [5] * 6,
    ("hbrl", 0): [90, 90, 20, 36, 40, 50], ("hbrl", 1): [0, 0, 50, 99, 101, 60],
    ("hbrl", 2): [0, 0, 1, 2, 6, 3],
}


#: The evaluation during training of seed 0 (the other seeds have none): SAC at episodes 3 and 6;
#: HBRL's planner during Phase 1 (episode 2), then actor and actor+planner (episodes 4 and 6)
EVALS = {
    ("sac", 0): {3: {"actor": [40.0, 60.0]}, 6: {"actor": [90.0, 110.0]}},
    ("hbrl", 0): {2: {"planner": [70.0, 90.0]},
                  4: {"actor": [50.0, 50.0], "actor+planner": [94.0, 96.0]},
                  6: {"actor": [100.0, 100.0], "actor+planner": [120.0, 120.0]}},
}


@pytest.fixture
def sweep_dir(tmp_path: Path) -> tuple[Any, Path]:
    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["hbrl", "sac"]\nseeds = 3\n'
                 'episodes = 6\n[base]\nexplore = { K_w = 2 }\n')
    exp = load_experiment(f)
    out = tmp_path / "sweep"
    for s in exp.runs():
        d = out / "runs" / s.name
        d.mkdir(parents=True)
        (d / "config.toml").write_text(s.config_toml)
        (d / "run.json").write_text(json.dumps({"method": s.method, "seed": s.seed,
                                                "status": "complete"}))
        rewards = REWARDS[(s.method, s.seed)]
        write_metrics(d / "metrics.csv", [
            {"episode": k + 1, "phase": "explore" if s.method == "hbrl" and k < 2 else "train",
             "reward": float(r), "reward_mean": 0.0, "service": 1.0, "explore": 0.0,
             "overlap": 0.0, "travel": 0.0, "mean_var": 0.5, "belief_corr": 0.5,
             "coverage": 0.5, "wall_s": 0.1} for k, r in enumerate(rewards)])
        if (s.method, s.seed) in EVALS:
            write_eval(d / "eval.csv", _eval(EVALS[(s.method, s.seed)]))
    return exp, out


def test_aggregate_pairs_episodes_to_sac_final_per_seed(sweep_dir: tuple[Any, Path]) -> None:
    exp, out = sweep_dir
    rows = {r["method"]: r for r in aggregate(exp, out)}
    # HBRL reaches its own seed's SAC final (35, 100, 5) at episodes 4, 5 and 5; against the
    # unpaired SAC mean 46.7 it would be episodes 6, 3 and never
    assert rows["hbrl"]["episodes_to_sac_final"] == pytest.approx((4 + 5 + 5) / 3)
    assert rows["sac"]["episodes_to_sac_final"] == pytest.approx((4 + 1 + 1) / 3)
    assert rows["hbrl"]["final_reward"] == pytest.approx((36.5 + 77.5 + 3.0) / 3)
    pe = paired(exp, out, "sac", "episodes_to_sac_final")
    assert pe[0]["diff"] == pytest.approx(((4 - 4) + (5 - 1) + (5 - 1)) / 3)


def test_summary_has_the_evaluation_metrics_of_the_runs_that_have_them(
        sweep_dir: tuple[Any, Path]) -> None:
    exp, out = sweep_dir
    rows = {r["method"]: r for r in aggregate(exp, out)}
    # seed 0 only: HBRL's actor+planner at episode 6 (120) and its actor alone (100)
    assert rows["hbrl"]["final_eval_return"] == 120.0 and rows["hbrl"]["final_eval_return_ci95"] is None
    assert rows["hbrl"]["final_actor_return"] == 100.0 and rows["sac"]["final_eval_return"] == 100.0
    assert "eval_episodes_to_baseline_final" not in rows["hbrl"]  # a paired metric only
    for f in (out / "runs").glob("*/eval.csv"):
        f.unlink()
    assert "final_eval_return" not in aggregate(exp, out)[0]  # no run has evaluation rows


def test_eval_episodes_to_baseline_final_pairs_the_baselines_curve(
        sweep_dir: tuple[Any, Path]) -> None:
    exp, out = sweep_dir
    # SAC's final eval return is 100 (episode 6): HBRL's curve 80, 95, 120 at episodes 2, 4 and 6
    # first reaches 95 at episode 4; SAC's own 50, 100 at 3 and 6 reaches it at 6
    (row,) = paired(exp, out, "sac", "eval_episodes_to_baseline_final")
    assert (row["n"], row["diff"], row["baseline_mean"]) == (1, -2.0, 6.0)
    assert row["ratio_pct"] == pytest.approx(100 * (4 / 6 - 1))
    # at equal SAC episodes SAC keeps its first 4 episodes, so its evaluation at episode 3 (50):
    # 95% of it, 47.5, HBRL reaches at episode 2 (its planner), SAC at 3
    (row,) = paired(exp, out, "sac", "eval_episodes_to_baseline_final", align="sac")
    assert (row["n"], row["diff"], row["baseline_mean"]) == (1, -1.0, 3.0)
    (row,) = paired(exp, out, "sac", "final_eval_return", align="sac")
    assert (row["diff"], row["baseline_mean"]) == (120.0 - 50.0, 50.0)


def test_paired_ratio_columns_and_alignment(sweep_dir: tuple[Any, Path]) -> None:
    exp, out = sweep_dir
    (row,) = paired(exp, out, "sac")
    logs = [math.log(36.5 / 35), math.log(77.5 / 100), math.log(3.0 / 5)]
    assert row["align"] == "total" and row["n"] == 3
    assert row["ratio_pct"] == pytest.approx(100 * math.expm1(np.mean(logs)))
    half = T975_2 * np.std(logs, ddof=1) / math.sqrt(3)
    assert row["ratio_ci_low_pct"] == pytest.approx(100 * math.expm1(np.mean(logs) - half))
    assert row["ratio_ci_high_pct"] == pytest.approx(100 * math.expm1(np.mean(logs) + half))
    assert (row["n_ratio"], row["wins"], row["sign_p"]) == (3, 1, 1.0)
    assert row["diff"] == pytest.approx((1.5 - 22.5 - 2.0) / 3)  # today's columns stay
    (sac_row,) = paired(exp, out, "sac", align="sac")  # SAC's first 4 episodes: 25, 100, 5
    assert sac_row["align"] == "sac"
    assert sac_row["diff"] == pytest.approx((11.5 - 22.5 - 2.0) / 3)
    assert sac_row["baseline_mean"] == pytest.approx((25 + 100 + 5) / 3)


def test_normalized_final_reward_with_reference_stand_in(sweep_dir: tuple[Any, Path],
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    exp, out = sweep_dir
    calls: list[tuple[int, int]] = []

    def reference_rewards(config: Any, seed: int, episodes: int = 20) -> dict[str, float]:
        calls.append((seed, episodes))
        return {"random": 10.0 * seed, "oracle": 200.0}

    try:  # the reference planners are slow: a stand-in with known values takes their place
        import hbrl.planners.oracle as oracle
    except ImportError:  # pragma: no cover - before the oracle planner existed
        oracle = types.ModuleType("hbrl.planners.oracle")
        oracle.__spec__ = importlib.machinery.ModuleSpec("hbrl.planners.oracle", None)
        monkeypatch.setitem(sys.modules, "hbrl.planners.oracle", oracle)
    monkeypatch.setattr(oracle, "reference_rewards", reference_rewards, raising=False)
    rows = {r["method"]: r for r in aggregate(exp, out, reference_episodes=3)}
    scores = [(36.5 - 0) / 200, (77.5 - 10) / 190, (3.0 - 20) / 180]
    assert rows["hbrl"]["normalized_final_reward"] == pytest.approx(np.mean(scores))
    assert rows["hbrl"]["normalized_final_reward_iqm"] is not None
    # the references depend on the env and seed only: one call per seed, then the cache
    assert sorted(calls) == [(0, 3), (1, 3), (2, 3)]
    assert len(json.loads((out / "references.json").read_text())) == 3
    (row,) = paired(exp, out, "sac", "normalized_final_reward", reference_episodes=3)
    assert len(calls) == 3  # cached in the sweep folder
    sac = [35 / 200, 90 / 190, -15 / 180]
    assert row["diff"] == pytest.approx(np.mean([a - b for a, b in zip(scores, sac, strict=True)]))
    assert row["n_ratio"] == 2 and row["n_nonpositive"] == 1  # seed 2: both scores negative
    assert 0.0 <= row["poi_low"] <= row["poi"] <= row["poi_high"] <= 1.0


# -- metrics files --------------------------------------------------------------------------------

def test_older_metrics_files_read_with_nan_losses(tmp_path: Path) -> None:
    old = tmp_path / "old.csv"
    old.write_text("episode,phase,reward,reward_mean,service,explore,overlap,travel,mean_var,"
                   "belief_corr,coverage,wall_s\n1,train,5.0,0.1,1,1,0,1,0.5,0.2,0.3,0.1\n")
    (row,) = read_metrics(old)
    assert row["reward"] == 5.0
    assert all(math.isnan(row[k]) for k in ("ent_coef", "actor_loss", "critic_loss"))
    new = tmp_path / "new.csv"
    write_metrics(new, [{**row, "ent_coef": 0.05, "actor_loss": -3.5, "critic_loss": 12.0}])
    (back,) = read_metrics(new)
    assert (back["ent_coef"], back["actor_loss"], back["critic_loss"]) == (0.05, -3.5, 12.0)


# -- console tables at 80 columns -----------------------------------------------------------------

def _render(table: Any, width: int = 80) -> str:
    con = Console(width=width, record=True, file=io.StringIO())
    con.print(table)
    return con.export_text()


def _numbers(text: str) -> set[str]:
    return set(re.findall(r"[-+]?\d[\d,]*(?:\.\d+)?(?:e-?\d+)?%?", text))


def test_sweep_tables_fit_80_columns_with_whole_numbers() -> None:
    rows = [{"method": m, "env.overlap_penalty": "variance", "seeds": 5,
             "final_reward": 64052.3 * k, "final_reward_ci95": 12760.4 * k,
             "normalized_final_reward": 0.41, "normalized_final_reward_ci95": 0.12,
             "final_service": 12774.0, "final_service_ci95": 2310.5, "final_overlap": 0.0,
             "final_overlap_ci95": 0.0, "convergence_episode": 31.2,
             "convergence_episode_ci95": 4.1, "episodes_to_sac_final": 22.0,
             "episodes_to_sac_final_ci95": 9.5, "mean_var": 0.9123, "mean_var_ci95": 0.0123,
             "belief_corr_final": 0.65, "belief_corr_final_ci95": 0.07,
             "wall_s_per_episode": 5.47, "wall_s_per_episode_ci95": 0.66}
            for k, m in ((1, "hbrl"), (20, "belief_only"))]
    wide = _render(summary_table("overlap", rows, 200), 200)
    text = _render(summary_table("overlap", rows, 80))
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= 80
    assert "belief_only" in text and "variance" in text  # the keys are never left out
    assert "64,052" in wide and ("64,052" in text or "6.41e4" in text)
    assert "1.28e6" in text or "1,281,046" in text
    assert "more columns in summary.csv" in text  # what did not fit is named
    title, body = text.split("\n", 1)  # the title counts the columns left out
    assert re.search(r"\((\d+) more columns in summary\.csv\)", title)
    for n in _numbers(body) - _numbers(wide):  # a number in the narrow table is a whole one
        assert re.fullmatch(r"[-+]?\d\.\d\de-?\d+", n), n  # ... or its compact form
    pair = {"method": "hbrl", "baseline": "sac", "metric": "final_reward", "align": "sac",
            "n": 8, "baseline_mean": 124_000.0, "diff": -38_558.2, "diff_ci95": 25_440.1,
            "rel_pct": -30.9, "rel_ci95_pct": 20.4, "mde_pct": 28.0, "ratio_pct": -34.4,
            "ratio_ci_low_pct": -48.2, "ratio_ci_high_pct": -16.8, "n_ratio": 8,
            "n_nonpositive": 0, "wins": 0, "sign_p": 0.0078125}
    text = _render(paired_table([pair], 80))
    assert "…" not in text and "-34.4%" in text and "[-48.2, -16.8]" in text
    assert "0/8" in text and "equal SAC episodes" in text


def test_fit_table_keeps_every_number_whole_down_to_narrow_widths() -> None:
    def build(fmt: Any) -> tuple[list[str], list[list[str]]]:
        return (["method", "n", "final reward", "service", "overlap"],
                [["hbrl [K_w=20]", "3", fmt_stat(640520.4, 127600.0, fmt, "\n"),
                  fmt_stat(12774.0, 2310.0, fmt, "\n"), "0.000"]])

    for width in (120, 80, 60, 40):
        text = _render(fit_table("t", build, width), width)
        assert "…" not in text, width
        assert "640,520" in text or "6.41e5" in text, width
        assert "hbrl [K_w=20]" in text


def test_evaluate_table_fits_80_columns(tmp_path: Path) -> None:
    from hbrl.results.report import evaluate
    from test_report import make_run

    runs = [make_run(tmp_path / f"{m}_{s}", m, s, [64052.3 + 1000 * s + 10 * k for k in range(8)])
            for m in ("hbrl", "sac") for s in (0, 1)]
    con = Console(width=80, record=True, file=io.StringIO())
    s = evaluate(runs, episodes=0, console=con, reference_episodes=0)
    text = con.export_text()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= 80
    final = s["groups"][0]["metrics"]["final_reward"]["mean"]
    assert fmt_num(final) in text or fmt_compact(final) in text
    assert "vs sac, paired by seed" in text and "2/2" in text  # the ratio table leads
    assert text.index("paired by seed") < text.index("Training")


# -- the warm start's scorecard ----------------------------------------------------------------

def _phase_rows(explore: list[float], train: list[float]) -> list[dict[str, object]]:
    phases = ["explore"] * len(explore) + ["train"] * len(train)
    return [{"episode": i + 1, "phase": p, "reward": r}
            for i, (p, r) in enumerate(zip(phases, explore + train, strict=True))]


def test_switch_dip_is_the_worst_early_sac_episode_over_the_phase1_mean() -> None:
    from hbrl.results.metrics import switch_dip

    rows = _phase_rows([100.0, 300.0], [250.0, 90.0, 400.0, 500.0, 600.0, 10.0])
    # Phase-1 mean 200; the first 5 SAC episodes' minimum is 90 (the 10 is episode 6)
    assert switch_dip(rows) == pytest.approx(90.0 / 200.0)
    assert switch_dip(rows, first=6) == pytest.approx(10.0 / 200.0)
    assert switch_dip(_phase_rows([], [1.0, 2.0])) is None          # pure SAC: no switch
    assert switch_dip(_phase_rows([5.0], [])) is None               # planner only
    assert switch_dip(_phase_rows([-5.0], [1.0])) is None           # no positive Phase-1 mean


def test_warmstart_scorecard_by_hand() -> None:
    from hbrl.results.metrics import warmstart_scorecard

    # seed 0: SAC climbs 10..40 (final = 40 over its last 20 episodes when all are 40 at the end)
    sac = {0: _phase_rows([], [10.0, 20.0] + [40.0] * 20), 1: _phase_rows([], [5.0] * 22)}
    warm = {0: _phase_rows([30.0, 30.0], [28.0, 50.0] + [60.0] * 18),
            1: _phase_rows([10.0, 10.0], [1.0] * 20)}
    demo = {0: _phase_rows([30.0] * 20, []), 1: _phase_rows([10.0] * 20, [])}
    card = warmstart_scorecard(warm, sac, demo)
    c0, c1 = card
    assert c0["seed"] == 0 and c0["final"] == pytest.approx((28.0 + 50.0 + 60.0 * 18) / 20)
    assert c0["sac_final"] == pytest.approx(40.0)
    assert c0["log_ratio"] == pytest.approx(math.log(c0["final"] / 40.0))
    assert c0["switch_dip"] == pytest.approx(28.0 / 30.0) and c0["no_dip"]
    assert c0["above_demo"] and c0["no_collapse"]
    # SAC first reaches its final 40 at episode 3; the warm start at episode 4 (Phase 1 counted)
    assert c0["sac_needs"] == 3 and c0["warm_needs"] == 4
    assert c0["speed_ratio"] == pytest.approx(4 / 3)
    # seed 1: collapse (1 < 0.9 * 10), below the demonstrator, never reaches SAC's 5
    assert c1["switch_dip"] == pytest.approx(0.1) and not c1["no_dip"]
    assert not c1["above_demo"] and not c1["no_collapse"]
    assert c1["sac_needs"] == 1 and c1["warm_needs"] is None and c1["speed_ratio"] is None
