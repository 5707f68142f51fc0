"""Where a staged, paired run stands: the tables of its exported folder and its stopping rule.

A staged run (the paper-scale headline, ``experiments/methods_paper.toml``) is exported sitting by
sitting to one folder. This command prints, as Markdown, the block `hbrl.results.staged.status` writes of
that folder: the seeds each method has, the final reward per seed, the paired comparisons against
the baseline (equal total episodes, equal SAC episodes, episodes to the baseline's final level),
the pre-registered stopping rule per comparison, wall times and what is still to run, and the
machines that ran each method's seeds.

``--write DOC`` puts that block between the lines ``<!-- staged-status:begin -->`` and
``<!-- staged-status:end -->`` of ``DOC`` (atomically) instead of printing it; the prose around the
markers is the author's.

    python3 experiments/staged_status.py docs/results/raw/methods-paper --baseline sac
    python3 experiments/staged_status.py docs/results/raw/methods-paper --baseline sac \\
        --write docs/results.md

Bad input: one line naming the problem, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from hbrl.results.runs import ReportError
from hbrl.results.staged import PRIMARY, status, write_between


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", type=Path, help="exported results folder (docs/results/raw/<name>)")
    p.add_argument("--baseline", default="sac", help="the method compared against (sac)")
    p.add_argument("--look", type=int, default=20, help="pairs at the rule's first look (20)")
    p.add_argument("--workers", type=int, default=2, help="workers for the time estimate (2)")
    p.add_argument("--metric", default="final_reward", choices=sorted(PRIMARY),
                   help="the primary metric (final_reward)")
    p.add_argument("--sign-guard", action="store_true",
                   help="an effect also needs the sign test at p < 0.05")
    p.add_argument("--write", type=Path, metavar="DOC",
                   help="write the block between the markers of DOC instead of printing it")
    args = p.parse_args(argv)
    if args.look < 2 or args.workers < 1:
        print("error: --look must be >= 2 and --workers >= 1", file=sys.stderr)
        return 2
    try:
        block = status(args.folder, args.baseline, args.look, args.workers,
                       metric=args.metric, sign_guard=args.sign_guard)
        if args.write is None:
            print(block)
        else:
            write_between(args.write, block)
    except ReportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
