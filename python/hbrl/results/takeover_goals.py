"""The takeover study's goals, per seed, from an exported results folder with evaluation rows.

A warm-started learner (``hbrl_plus``), the same learner trained cold (``sac_plus``), pure SAC
(``sac``) and the planner alone (``lgcp`` flying the warm start's demonstrator) on shared seeds,
each with its evaluation during training (``<stem>.eval.csv``). `scorecard` gives one row per
seed, `summarise` the Markdown lines of the goals that docs/results.md ("The learner takes over:
the design") fixed before the runs:

1. **learns past its teacher**: the final evaluation return (`hbrl.results.metrics.final_eval_return`:
   the deterministic actor with its planner where the planner is in the loop) against the planner
   alone's on the same scenarios, per-seed log ratio: geometric mean at least +20%, its 95%
   interval above +10% (the actor alone is reported beside it);
2. **beats the cold learners**: the same against ``sac_plus`` and against ``sac``: the interval
   above 0 for both;
3. **no dip**: the mean training return of the first ``first`` (10) SAC episodes against the
   planner alone's mean over the same episodes (its episodes K_w + 1 to K_w + ``first``), per-seed
   ratio: geometric mean at least 0.95, the interval's lower end at least 0.85;
4. **faster**: the first evaluation (Phase 1 counted) whose return reaches 95% of ``sac_plus``'s
   final one, over the episodes ``sac_plus`` needs to reach 95% of its own: median over the seeds
   at most 0.60 (a seed that never reaches it counts as infinitely slow, so the median is defined
   while fewer than half never do);
5. **the learner flies, to the end**: the actor alone's final evaluation return over the actor's
   with its planner: median at least 0.90.

`late_check` scores the late check of the same design (paper scale, tuning seeds): the planner's
share of each run's last ``last`` (50) training episodes, median over the seeds below 0.5, and its
final temperature, median at most 1.0 (its initial value).

The compute goal (a paper-scale run's wall time against ``sac``'s, at most 1.5x) is measured by
``benchmarks/bench_train.py --budget`` on an idle machine, not from runs that shared a machine.
``experiments/takeover_goals.py`` is the command line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from hbrl.results.metrics import (
    eval_episodes_to_reach,
    final_actor_return,
    final_eval_return,
    mean_ci,
    ratio_stats,
)
from hbrl.results.runs import Run

__all__ = ["GOALS", "LATE_LAST", "Goal", "late_check", "scorecard", "summarise"]

DIP_EPISODES = 10  #: the SAC episodes right after the switch that the dip goal averages
REACH = 0.95  #: goal 4: the fraction of ``sac_plus``'s final evaluation return to reach
LATE_LAST = 50  #: the late check: the last training episodes whose planner's share counts
LATE_SHARE_MAX = 0.5  #: the late check: the median planner's share must stay below it
LATE_ENT_MAX = 1.0  #: the late check: the median final temperature must not exceed it


@dataclass(frozen=True)
class Goal:
    """One goal: its name in the tables and the target's text."""

    name: str
    target: str


GOALS = (
    Goal("learns past its teacher (vs the planner alone)", "+20%, interval above +10%"),
    Goal("beats the cold learner (vs `sac_plus`)", "interval above 0"),
    Goal("beats pure SAC (vs `sac`)", "interval above 0"),
    Goal("no dip (first 10 SAC episodes vs the planner alone)",
         "geometric mean >= 0.95, lower end >= 0.85"),
    Goal("faster (episodes to 95% of `sac_plus`'s final, over its own)", "median <= 0.60"),
    Goal("the learner flies (actor alone / actor with planner)", "median >= 0.90"),
)


def _by_seed(runs: Sequence[Run], method: str) -> dict[int, Run]:
    """``seed -> run`` of ``method``'s runs at no grid point."""
    return {r.seed: r for r in runs if r.method == method and not r.point}


def _train_mean(run: Run, start: int, n: int) -> float | None:
    """The mean training return of the run's episodes ``start + 1`` to ``start + n`` (1-based,
    Phase 1 counted); None if it has fewer."""
    rewards = [float(r["reward"]) for r in run.rows]
    if len(rewards) < start + n:
        return None
    return sum(rewards[start:start + n]) / n


def scorecard(runs: Sequence[Run], method: str = "hbrl_plus", cold: str = "sac_plus",
              sac: str = "sac", planner: str = "lgcp", first: int = DIP_EPISODES
              ) -> list[dict[str, Any]]:
    """One row per seed on which ``method`` and ``planner`` both ran with evaluation rows: the
    final evaluation returns (``final`` of the method as deployed, ``actor_final`` of its actor
    alone, ``planner_final``, ``cold_final``, ``sac_final``; None where the run is missing), the
    dip ratio ``dip`` (goal 3), the episodes to ``sac_plus``'s level ``to_cold`` and ``cold_needs``
    and their ratio ``speed`` (goal 4; ``inf`` when the method never reaches it) and
    ``actor_share`` (goal 5)."""
    warm, plan = _by_seed(runs, method), _by_seed(runs, planner)
    colds, sacs = _by_seed(runs, cold), _by_seed(runs, sac)
    card = []
    for seed in sorted(set(warm) & set(plan)):
        w, p = warm[seed], plan[seed]
        if not w.eval_rows or not p.eval_rows:
            continue
        final, actor = final_eval_return(w.eval_rows), final_actor_return(w.eval_rows)
        c, s = colds.get(seed), sacs.get(seed)
        cold_final = final_eval_return(c.eval_rows) if c is not None else None
        k_w = sum(str(r["phase"]) == "explore" for r in w.rows)
        warm_dip, plan_dip = _train_mean(w, k_w, first), _train_mean(p, k_w, first)
        to_cold = cold_needs = None
        speed: float | None = None
        if c is not None and cold_final is not None:
            to_cold = eval_episodes_to_reach(w.eval_rows, cold_final, REACH)
            cold_needs = eval_episodes_to_reach(c.eval_rows, cold_final, REACH)
            if cold_needs:
                speed = math.inf if to_cold is None else to_cold / cold_needs
        card.append({
            "seed": seed, "final": final, "actor_final": actor,
            "planner_final": final_eval_return(p.eval_rows), "cold_final": cold_final,
            "sac_final": final_eval_return(s.eval_rows) if s is not None and s.eval_rows else None,
            "dip": (warm_dip / plan_dip if warm_dip is not None and plan_dip else None),
            "to_cold": to_cold, "cold_needs": cold_needs, "speed": speed,
            "actor_share": (actor / final if actor is not None and final else None),
        })
    return card


def _pairs(card: Sequence[dict[str, Any]], a: str, b: str) -> tuple[list[float], list[float]]:
    rows = [c for c in card if c[a] is not None and c[b] is not None]
    return [float(c[a]) for c in rows], [float(c[b]) for c in rows]


def _median(xs: Sequence[float]) -> float | None:
    """The median (the mean of the two middle values for an even count); None for no value."""
    s = sorted(xs)
    if not s:
        return None
    m = len(s) // 2
    return s[m] if len(s) % 2 else (s[m - 1] + s[m]) / 2


def _ratio_line(card: Sequence[dict[str, Any]], a: str, b: str) -> tuple[str, dict[str, Any]]:
    xa, xb = _pairs(card, a, b)
    if not xa:
        return "no pair", {}
    r = ratio_stats(xa, xb)
    return (f"{r['ratio_pct']:+.1f}% [{r['ratio_ci_low_pct']:+.1f}, "
            f"{r['ratio_ci_high_pct']:+.1f}], {r['wins']}/{len(xa)} above"), r


def _verdict(ok: bool | None) -> str:
    return "-" if ok is None else ("met" if ok else "missed")


def summarise(card: Sequence[dict[str, Any]]) -> list[str]:
    """The Markdown rows (``| goal | measured | target | verdict |``) of the goals over the
    scorecard's seeds; a goal without data reads "no pair" and has no verdict."""
    lines = []
    text, r = _ratio_line(card, "final", "planner_final")
    ok = None if not r else (r["ratio_pct"] >= 20 and r["ratio_ci_low_pct"] > 10)
    actor_text, _ = _ratio_line(card, "actor_final", "planner_final")
    lines.append(f"| {GOALS[0].name} | {text} (actor alone: {actor_text}) | {GOALS[0].target} "
                 f"| {_verdict(ok)} |")
    for goal, other in ((GOALS[1], "cold_final"), (GOALS[2], "sac_final")):
        text, r = _ratio_line(card, "final", other)
        ok = None if not r else r["ratio_ci_low_pct"] > 0
        lines.append(f"| {goal.name} | {text} | {goal.target} | {_verdict(ok)} |")
    dips = [math.log(c["dip"]) for c in card if c["dip"] is not None and c["dip"] > 0]
    st = mean_ci(dips)
    if st.mean is None:
        lines.append(f"| {GOALS[3].name} | no pair | {GOALS[3].target} | - |")
    else:
        low = math.exp(st.mean - st.ci) if st.ci is not None else math.nan
        high = math.exp(st.mean + st.ci) if st.ci is not None else math.nan
        ok = math.exp(st.mean) >= 0.95 and low >= 0.85
        lines.append(f"| {GOALS[3].name} | {math.exp(st.mean):.2f} [{low:.2f}, {high:.2f}] over "
                     f"{st.n} seeds | {GOALS[3].target} | {_verdict(ok)} |")
    speeds = [float(c["speed"]) for c in card if c["speed"] is not None]
    med = _median(speeds)
    never = sum(math.isinf(s) for s in speeds)
    if med is None:
        lines.append(f"| {GOALS[4].name} | no pair | {GOALS[4].target} | - |")
    else:
        lines.append(f"| {GOALS[4].name} | median {med:.2f} over {len(speeds)} seeds "
                     f"({never} never reach it) | {GOALS[4].target} | {_verdict(med <= 0.60)} |")
    shares = [float(c["actor_share"]) for c in card if c["actor_share"] is not None]
    med = _median(shares)
    if med is None:
        lines.append(f"| {GOALS[5].name} | no pair | {GOALS[5].target} | - |")
    else:
        lo, hi = min(shares), max(shares)
        lines.append(f"| {GOALS[5].name} | median {med:.2f} (range {lo:.2f}-{hi:.2f}) over "
                     f"{len(shares)} seeds | {GOALS[5].target} | {_verdict(med >= 0.90)} |")
    return lines



def late_check(runs: Sequence[Run], seeds: Sequence[int], method: str = "hbrl_plus",
               last: int = LATE_LAST) -> dict[str, Any]:
    """The late check on ``method``'s runs of ``seeds``: per seed the final evaluation return,
    the mean planner's share of the last ``last`` training episodes and the final ``ent_coef``;
    the medians over the seeds; ``passes`` when every seed has finished, the median share is
    below `LATE_SHARE_MAX` and the median final temperature at most `LATE_ENT_MAX`."""
    per_seed: dict[int, dict[str, float | None]] = {}
    for seed, run in sorted(_by_seed(runs, method).items()):
        train = [r for r in run.rows if r.get("phase") == "train"]
        if seed not in seeds or not train:
            continue
        share = [float(r["planner_share"]) for r in train[-last:]
                 if r.get("planner_share") not in (None, "")]
        ent = train[-1].get("ent_coef")
        per_seed[seed] = {"final_eval": final_eval_return(run.eval_rows),
                          "planner_share": sum(share) / len(share) if share else None,
                          "ent_coef": None if ent in (None, "") else float(ent)}
    shares = [v["planner_share"] for v in per_seed.values() if v["planner_share"] is not None]
    ents = [v["ent_coef"] for v in per_seed.values() if v["ent_coef"] is not None]
    share_med, ent_med = _median(shares), _median(ents)
    complete = sorted(per_seed) == sorted(seeds) and len(shares) == len(ents) == len(seeds)
    return {"seeds": sorted(per_seed), "per_seed": per_seed,
            "median_planner_share": share_med, "median_final_ent_coef": ent_med,
            "passes": bool(complete and share_med is not None and ent_med is not None
                           and share_med < LATE_SHARE_MAX and ent_med <= LATE_ENT_MAX)}
