"""The warm start's goals, per seed, from an exported results folder.

A warm-started method (``hbrl_plus``), pure SAC (``sac``) and the demonstrator flying alone
(``lgcp`` with the same planner) on shared seeds: `hbrl.results.metrics.warmstart_scorecard` gives each
seed's row, `demo_dips` adds the demonstrator's own dip as a yardstick, and `summarise` the
Markdown lines of the three goals:

1. the final reward against pure SAC: the per-seed log ratio's geometric mean with its 95%
   t-interval (`hbrl.results.metrics.ratio_stats`), wins out of n and the sign test;
2. no collapse after the switch: none of the first 5 SAC episodes below ``dip_floor`` (0.9)
   times the run's own mean Phase-1 episode, and the final reward not below the demonstrator's;
   as a yardstick the same dip on the demonstrator flying alone: its episodes K_w + 1 to
   K_w + 5 against its first K_w (``demo_dip``): the episodes' own spread;
3. speed: the first episode (Phase 1 counted, as in the paper) that reaches pure SAC's final
   reward, over the episodes pure SAC itself needs; the geometric mean of the per-seed ratios
   with its interval, over the seeds where the warm start reaches it (the others are counted).

``experiments/warmstart_goals.py`` is the command line.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

from hbrl.results.metrics import SWITCH_EPISODES, mean_ci, ratio_stats, switch_dip
from hbrl.results.runs import Run
from hbrl.storage.io import atomic_write

__all__ = ["demo_dips", "runs_of", "summarise", "write_card"]


def runs_of(runs: list[Run], method: str) -> dict[int, list[dict[str, Any]]]:
    """``seed -> metrics rows`` of the runs of ``method`` that are at no grid point (the
    ``<method>-seed<k>.csv`` files of a folder, `hbrl.results.runs.load_folder`)."""
    return {r.seed: r.rows for r in runs if r.method == method and not r.point}


def demo_dips(card: list[dict[str, Any]], warm: dict[int, list[dict[str, Any]]],
              demo: dict[int, list[dict[str, Any]]], first: int = SWITCH_EPISODES) -> None:
    """Add ``demo_dip`` to each row: `switch_dip` of the demonstrator-alone run with its first
    K_w episodes taken as Phase 1 and the rest as Phase 2, K_w the warm run's Phase 1."""
    for c in card:
        rows = demo.get(c["seed"])
        k_w = sum(r["phase"] == "explore" for r in warm[c["seed"]])
        c["demo_dip"] = None if rows is None or not k_w or len(rows) < k_w + first else \
            switch_dip([{**r, "phase": "explore" if i < k_w else "train"}
                        for i, r in enumerate(rows)], first)


def summarise(card: list[dict[str, Any]], dip_floor: float) -> list[str]:
    """The Markdown lines of the three goals over the scorecard's seeds."""
    n = len(card)
    r = ratio_stats([c["final"] for c in card], [c["sac_final"] for c in card])
    ok = sum(c["no_collapse"] for c in card)
    no_dip = sum(c["no_dip"] for c in card)
    above = sum(c["above_demo"] for c in card)
    dips = sorted(c["switch_dip"] for c in card if c["switch_dip"] is not None)
    speed = [math.log(c["speed_ratio"]) for c in card if c["speed_ratio"] is not None]
    s = mean_ci(speed)
    never = sum(c["warm_needs"] is None for c in card)
    speed_txt = "-"
    if s.mean is not None:
        ci = (f" [{math.exp(s.mean - s.ci):.2f}, {math.exp(s.mean + s.ci):.2f}]"
              if s.ci is not None else "")
        speed_txt = f"{math.exp(s.mean):.2f}x{ci} over {s.n} seeds; {never} never reach it"
    median_dip = f"{dips[len(dips) // 2]:.2f}" if dips else "-"
    ddips = sorted(c["demo_dip"] for c in card if c.get("demo_dip") is not None)
    demo_line = [] if not ddips else [
        f"| yardstick: the demonstrator alone, same dip | no dip on "
        f"{sum(d >= dip_floor for d in ddips)}/{len(ddips)}, median dip "
        f"{ddips[len(ddips) // 2]:.2f} | - |"]
    return [
        f"| final reward vs `sac` (geometric mean) | {r['ratio_pct']:+.1f}% "
        f"[{r['ratio_ci_low_pct']:+.1f}, {r['ratio_ci_high_pct']:+.1f}], {r['wins']}/{n} above, "
        f"sign p = {r['sign_p']:.3g} | interval above 0 |",
        f"| no collapse (dip >= {dip_floor:g} and final >= demonstrator's) | {ok}/{n} "
        f"(no dip {no_dip}/{n}, median dip {median_dip}; above demonstrator {above}/{n}) | "
        f">= {math.ceil(0.9 * n)}/{n} |",
        *demo_line,
        f"| episodes to `sac`'s final / `sac`'s own | {speed_txt} | <= 0.60x |",
    ]


def write_card(path: Path, card: list[dict[str, Any]]) -> None:
    """The scorecard's rows as CSV (one per seed, the columns of the first), atomically."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(card[0]))
    w.writeheader()
    w.writerows(card)
    atomic_write(path, buf.getvalue())
