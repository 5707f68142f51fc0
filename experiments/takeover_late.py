"""The late check of the takeover tuning, at the paper's scale on tuning seeds 1000-1004: the
learner the tuning chose (the levels adopted in ``decisions.json``) and the second release's
hbrl_plus (`takeover_late.toml`'s base), with the evaluation during training.

The check, fixed in docs/results.md before the runs: the chosen learner passes if the planner's
share of the last 50 training episodes stays below 0.5 (median over the seeds of each run's mean
share) and its temperature does not run away (median over the seeds of the final ``ent_coef`` at
most 1.0, its initial value). Beside it: the final evaluation return of both learners per seed,
their per-seed ratio (chosen / second release) and its geometric mean with a 95% interval.

The chosen learner runs first (the check needs only it), the second release's after it; the
script resumes where it stopped and prints what it has:

    python3 experiments/takeover_late.py --workers 2 --out /var/tmp/sweeps/takeover_late \\
        --export docs/results/raw/takeover-late-paper [--deadline +2h] [--chosen-only]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from hbrl.results.metrics import ratio_stats
from hbrl.results.runs import load_folder
from hbrl.results.takeover_goals import LATE_LAST, late_check

HERE = Path(__file__).resolve().parent
EXPERIMENT = HERE / "takeover_late.toml"
DECISIONS = HERE.parent / "docs" / "results" / "raw" / "takeover-tuning" / "decisions.json"
SEEDS = [1000, 1001, 1002, 1003, 1004]


def sets(fields: dict[str, Any]) -> list[str]:
    """The ``--set train.<field>=<TOML value>`` flags of a level (as the tuning spells them)."""
    return [a for k, v in sorted(fields.items())
            for a in ("--set", f"train.{k}={json.dumps(v) if not isinstance(v, bool) else str(v).lower()}")]


def label(fields: dict[str, Any]) -> str:
    """The level's folder name: its fields, sorted (as the tuning names its folders)."""
    return "base" if not fields else ",".join(f"{k}={v}" for k, v in sorted(fields.items()))


def chosen(decisions: Path) -> dict[str, Any]:
    """The levels the tuning adopted (or was forced to), in its order."""
    fields: dict[str, Any] = {}
    for d in json.loads(decisions.read_text(encoding="utf-8"))["stages"]:
        if d["adopt"] or d["forced"]:
            fields = {**fields, **d["fields"]}
    return fields


def run(fields: dict[str, Any], args: argparse.Namespace, folder: Path) -> None:
    cmd = [sys.executable, "-m", "hbrl.cli", "sweep", str(EXPERIMENT), "--workers",
           str(args.workers), "--no-report", "--reference-episodes", "0", "--out", str(args.out),
           "--export", str(folder), *sets(fields)]
    if args.deadline:
        cmd += ["--deadline", args.deadline]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=False)


def _runs(folder: Path) -> list[Any]:
    return load_folder(folder) if folder.is_dir() and any(folder.glob("*.csv")) else []


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, required=True, help="the sweep folder (outside the repo)")
    p.add_argument("--export", type=Path, required=True, help="folder of the exports")
    p.add_argument("--decisions", type=Path, default=DECISIONS, help="the tuning's decisions.json")
    p.add_argument("--deadline", default=None, help="passed to every hbrl sweep")
    p.add_argument("--chosen-only", action="store_true", help="run the chosen learner only")
    p.add_argument("--no-run", action="store_true", help="only report what is exported")
    args = p.parse_args(argv)
    fields = chosen(args.decisions)
    folders = {"chosen": args.export / label(fields), "second release": args.export / "base"}
    if not args.no_run:
        run(fields, args, folders["chosen"])
        if not args.chosen_only:
            run({}, args, folders["second release"])
    checks = {k: late_check(_runs(f), SEEDS) for k, f in folders.items()}
    report: dict[str, Any] = {"chosen_fields": fields, "check": (
        f"median planner's share of the last {LATE_LAST} training episodes < 0.5 and median "
        "final ent_coef <= 1.0 (the chosen learner)"), **checks}
    a, b = (checks[k]["per_seed"] for k in ("chosen", "second release"))
    both = sorted(s for s in a.keys() & b.keys()
                  if a[s]["final_eval"] is not None and b[s]["final_eval"] is not None)
    if len(both) >= 2:
        report["chosen_vs_second_release"] = {"seeds": both, **ratio_stats(
            [a[s]["final_eval"] for s in both], [b[s]["final_eval"] for s in both])}
    args.export.mkdir(parents=True, exist_ok=True)
    (args.export / "late_check.json").write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    done = len(a) == len(SEEDS) and (args.chosen_only or len(b) == len(SEEDS))
    return 0 if done else 3


if __name__ == "__main__":
    sys.exit(main())
