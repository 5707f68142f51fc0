"""The warm start's goals, per seed, from an exported results folder.

Reads ``<method>-seed<k>.csv`` files (`hbrl.sweep.export`) of a warm-started method (default
``hbrl_plus``), of pure SAC (``sac``) and of the demonstrator flying alone (default ``lgcp``, run
with the same planner), and checks, with `hbrl.metrics.warmstart_scorecard` on each shared seed:

1. the final reward against pure SAC: the per-seed log ratio's geometric mean with its 95%
   t-interval (`hbrl.metrics.ratio_stats`), wins out of n and the sign test;
2. no collapse after the switch: none of the first 5 SAC episodes below ``--dip-floor`` (0.9)
   times the run's own mean Phase-1 episode, and the final reward not below the demonstrator's;
   As a yardstick the same dip is measured on the demonstrator flying alone: its episodes
   K_w + 1 to K_w + 5 against its first K_w (``demo_dip``): the episodes' own spread;
3. speed: the first episode (Phase 1 counted, as in the paper) that reaches pure SAC's final
   reward, over the episodes pure SAC itself needs; the geometric mean of the per-seed ratios with
   its interval, over the seeds where the warm start reaches it (the others are counted).

    python3 experiments/warmstart_goals.py docs/results/raw/warmstart-T100-K40-Kw10
    python3 experiments/warmstart_goals.py DIR --method hbrl --csv DIR/goals-hbrl.csv

Prints Markdown; ``--csv`` writes the per-seed rows. Bad input: one line, exit code 2.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path
from typing import Any

from hbrl.evaluation import load_exported
from hbrl.metrics import SWITCH_EPISODES, mean_ci, ratio_stats, switch_dip, warmstart_scorecard


def runs_of(folder: Path, method: str) -> dict[int, list[dict[str, Any]]]:
    """``seed -> metrics rows`` of the ``<method>-seed<k>.csv`` runs in ``folder``
    (`hbrl.evaluation.load_exported`; runs of a grid point, with fields in the name, are not
    read)."""
    runs = (load_exported(p) for p in sorted(folder.glob(f"{method}-seed*.csv")))
    return {r.seed: r.rows for r in runs if r.method == method and not r.fields}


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

    def back(v: float) -> float:
        return math.exp(v)

    speed_txt = "-"
    if s.mean is not None:
        ci = (f" [{back(s.mean - s.ci):.2f}, {back(s.mean + s.ci):.2f}]" if s.ci is not None
              else "")
        speed_txt = f"{back(s.mean):.2f}x{ci} over {s.n} seeds; {never} never reach it"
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--method", default="hbrl_plus")
    ap.add_argument("--sac", default="sac")
    ap.add_argument("--demonstrator", default="lgcp")
    ap.add_argument("--dip-floor", type=float, default=0.9)
    ap.add_argument("--csv", type=Path)
    a = ap.parse_args(argv)
    if not a.folder.is_dir():
        print(f"error: {a.folder}: not a folder", file=sys.stderr)
        return 2
    try:
        warm, sac = runs_of(a.folder, a.method), runs_of(a.folder, a.sac)
        demo = runs_of(a.folder, a.demonstrator)
    except ValueError as e:  # a bad file name or metrics file (ReportError is one)
        print(f"error: {e}", file=sys.stderr)
        return 2
    card = warmstart_scorecard(warm, sac, demo or None, dip_floor=a.dip_floor)
    demo_dips(card, warm, demo)
    if not card:
        print(f"error: {a.folder}: no seed has both {a.method}-seed<k>.csv and "
              f"{a.sac}-seed<k>.csv", file=sys.stderr)
        return 2
    print(f"`{a.method}` on {len(card)} paired seeds ({a.folder.name}); demonstrator "
          f"`{a.demonstrator}` on {sum(c['seed'] in demo for c in card)} of them\n")
    print("| goal | measured | target |\n| --- | --- | --- |")
    print("\n".join(summarise(card, a.dip_floor)))
    if a.csv:
        tmp = a.csv.with_suffix(a.csv.suffix + ".tmp")
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=list(card[0]))
            w.writeheader()
            w.writerows(card)
        tmp.replace(a.csv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
