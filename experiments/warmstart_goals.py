"""The warm start's goals, per seed, from an exported results folder.

Reads ``<method>-seed<k>.csv`` files (`hbrl.sweeps.sweep.export`) of a warm-started method (default
``hbrl_plus``), of pure SAC (``sac``) and of the demonstrator flying alone (default ``lgcp``, run
with the same planner), and checks the three goals of `hbrl.results.warmstart_goals` on each shared seed:
the final reward against pure SAC, no collapse after the switch (none of the first 5 SAC episodes
below ``--dip-floor`` times the run's mean Phase-1 episode, the final not below the
demonstrator's; the demonstrator's own dip as a yardstick), and the speed to pure SAC's final
reward over the episodes pure SAC needs.

    python3 experiments/warmstart_goals.py docs/results/raw/warmstart-T100-K40-Kw10
    python3 experiments/warmstart_goals.py DIR --method hbrl --csv DIR/goals-hbrl.csv

Prints Markdown; ``--csv`` writes the per-seed rows. Bad input: one line, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hbrl.results.metrics import warmstart_scorecard
from hbrl.results.runs import ReportError, load_folder
from hbrl.results.warmstart_goals import demo_dips, runs_of, summarise, write_card


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--method", default="hbrl_plus")
    ap.add_argument("--sac", default="sac")
    ap.add_argument("--demonstrator", default="lgcp")
    ap.add_argument("--dip-floor", type=float, default=0.9)
    ap.add_argument("--csv", type=Path)
    a = ap.parse_args(argv)
    try:
        runs = load_folder(a.folder)
    except ReportError as e:  # not a folder, no run in it, a bad file name or metrics file
        print(f"error: {e}", file=sys.stderr)
        return 2
    warm, sac, demo = (runs_of(runs, m) for m in (a.method, a.sac, a.demonstrator))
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
        write_card(a.csv, card)
    return 0


if __name__ == "__main__":
    sys.exit(main())
