"""Paired comparisons from an exported results folder, without the sweep's run folders.

A folder ``docs/results/raw/<name>/`` holds one metrics CSV per run, named
``<method>[-<field>=<value>...]-seed<k>.csv`` (`hbrl.sweeps.sweep.export`). This command reads them
(`hbrl.results.runs.load_folder`) and pairs them as ``hbrl sweep --baseline`` does, with the same engine
(`hbrl.results.comparison`: same seed; against a method at the same grid point, or against a grid value
for the same method and the same other values; per-seed log ratio with its 95% interval, wins and
sign test; difference in % of the baseline mean with its interval and MDE).

    python3 experiments/paired_from_raw.py docs/results/raw/methods-T100-K40-Kw10 --baseline sac
    python3 experiments/paired_from_raw.py docs/results/raw/planners-full \\
        --baseline planner=pathmi --metric belief_corr_final --summary

Prints a Markdown table per metric (the ratio first); ``--csv PATH`` also writes the rows with the
column names of the sweep's ``paired.csv``. ``--summary`` adds, per method and grid point, the
mean ± 95% CI and the median over seeds; ``--per-seed`` each seed's values and ratios. Bad
input: one line naming the problem, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from hbrl.results.comparison import check_against, compare, comparison_rows, parse_baseline, summary_rows
from hbrl.results.metric_registry import COMPARABLE
from hbrl.results.metrics import ALIGNMENTS
from hbrl.results.runs import ReportError, load_folder
from hbrl.results.tables import paired_markdown, per_seed_markdown, summary_markdown
from hbrl.sweeps.sweep import write_rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", type=Path, help="exported results folder (docs/results/raw/<name>)")
    p.add_argument("--baseline", action="append", required=True,
                   help="a method (sac) or a grid value (planner=pathmi); repeatable")
    p.add_argument("--metric", action="append", choices=COMPARABLE,
                   help="metric (repeatable; default final_reward)")
    p.add_argument("--align", default="total", choices=ALIGNMENTS)
    p.add_argument("--csv", type=Path, help="also write the rows here (paired.csv's columns)")
    p.add_argument("--summary", action="store_true", help="also mean ± CI and median per group")
    p.add_argument("--per-seed", action="store_true",
                   help="also a table per baseline: each seed's values and ratios")
    p.add_argument("--check", action="store_true",
                   help="compare with the folder's paired.csv; exit 1 if they disagree")
    args = p.parse_args(argv)
    metrics = args.metric or ["final_reward"]
    try:
        runs = load_folder(args.folder)
        all_rows = []
        for metric in metrics:
            if args.summary:
                print(f"\n{args.folder.name}: {metric} per run group\n")
                print(summary_markdown(summary_rows(runs, metric)))
            for text in args.baseline:
                baseline = parse_baseline(text, runs)
                comparisons = compare(runs, baseline, metric, args.align)
                rows = comparison_rows(comparisons, baseline, metric, args.align)
                print(f"\n{args.folder.name}: {metric} vs {text} (align {args.align})\n")
                print(paired_markdown(rows) if rows else "(no pair)")
                if args.per_seed and rows:
                    print(f"\n{args.folder.name}: {metric} per seed (align {args.align})\n")
                    print(per_seed_markdown(comparisons, text))
                all_rows += rows
    except ReportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.csv is not None:
        write_rows(args.csv, all_rows)
    if args.check:
        ref = args.folder / "paired.csv"
        if not ref.is_file():
            print(f"error: {ref}: no paired.csv to check against", file=sys.stderr)
            return 2
        compared, problems = check_against(all_rows, ref)
        if not compared and not problems:
            problems = [f"{ref}: no row matches these comparisons (nothing checked)"]
        print("\n".join(problems) if problems else
              f"\ncheck: {compared} rows of {ref} agree")
        return 1 if problems else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
