"""The takeover study's goals, per seed, from an exported results folder with evaluation rows.

Reads ``<method>-seed<k>.csv`` files and their ``.eval.csv`` (`hbrl.sweeps.sweep.export`) of the
warm-started learner (default ``hbrl_plus``), the same learner trained cold (``sac_plus``), pure
SAC (``sac``) and the planner alone (``lgcp`` flying the demonstrator), and checks the goals of
`hbrl.results.takeover_goals` (fixed in docs/results.md before the runs) on the shared seeds.

    python3 experiments/takeover_goals.py docs/results/raw/takeover-T100-K40-Kw10
    python3 experiments/takeover_goals.py DIR --csv DIR/goals.csv

Prints Markdown; ``--csv`` writes the per-seed rows. Bad input: one line, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hbrl.results.runs import ReportError, load_folder
from hbrl.results.takeover_goals import scorecard, summarise
from hbrl.results.warmstart_goals import write_card


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--method", default="hbrl_plus")
    ap.add_argument("--cold", default="sac_plus")
    ap.add_argument("--sac", default="sac")
    ap.add_argument("--planner", default="lgcp", help="the planner-alone method's name")
    ap.add_argument("--csv", type=Path)
    a = ap.parse_args(argv)
    try:
        runs = load_folder(a.folder)
    except ReportError as e:  # not a folder, no run in it, a bad file name or metrics file
        print(f"error: {e}", file=sys.stderr)
        return 2
    card = scorecard(runs, a.method, a.cold, a.sac, a.planner)
    if not card:
        print(f"error: {a.folder}: no seed has both {a.method}-seed<k> and {a.planner}-seed<k> "
              "with evaluation rows (.eval.csv)", file=sys.stderr)
        return 2
    print(f"`{a.method}` on {len(card)} seeds ({a.folder.name})\n")
    print("| goal | measured | target | verdict |\n| --- | --- | --- | --- |")
    print("\n".join(summarise(card)))
    print("| compute (paper-scale run vs `sac`) | benchmarks/bench_train.py --budget | "
          "<= 1.5x | - |")
    if a.csv:
        write_card(a.csv, card)
    return 0


if __name__ == "__main__":
    sys.exit(main())
