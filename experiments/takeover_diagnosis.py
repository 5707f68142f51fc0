"""The diagnosis of the hand-back: what hbrl_plus's learner does as training goes, from the runs
of experiments/takeover_diagnosis.toml (an exported folder, or the sweep's run folders).

Per bin of episodes, the median over seeds and episodes of the training rows (the temperature
``ent_coef``, SAC's entropy estimate ``entropy`` against its target, the tanh-Jacobian part
``entropy_tanh``, ``saturation``, the planner's share of the executed steps and ``q_gap``, the
planner's minus the actor's value at the Q-selection steps) and, per evaluation point, the mean
over seeds and scenarios of the deterministic policies' returns (actor alone, actor with its
planner, the planner alone) with the critics' value of the executed actions against the
discounted return that followed (``q_mean`` and ``mc_mean``, the learner's reward scale)::

    python3 experiments/takeover_diagnosis.py docs/results/raw/takeover-diagnosis-paper
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from hbrl.results.evaluation import load_runs

BINS = ((31, 40), (41, 60), (61, 100), (101, 150), (151, 200))
TRAIN = ("ent_coef", "entropy", "entropy_tanh", "saturation", "planner_share", "q_gap", "reward")


def median(values: list[float]) -> float:
    finite = [v for v in values if isinstance(v, float) and math.isfinite(v)]
    return float(np.median(finite)) if finite else math.nan


def mean(values: list[float]) -> float:
    finite = [v for v in values if isinstance(v, float) and math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def train_table(runs: list[Any], method: str) -> str:
    rows = [r for run in runs if run.method == method for r in run.rows if r["phase"] == "train"]
    lines = [f"**{method}**, training rows (median over seeds and episodes):", "",
             "| episodes | " + " | ".join(TRAIN) + " |", "| --- |" + " ---: |" * len(TRAIN)]
    for lo, hi in BINS:
        cells = [median([float(r[k]) for r in rows if lo <= r["episode"] <= hi]) for k in TRAIN]
        lines.append(f"| {lo}-{hi} | " + " | ".join(
            f"{c:,.0f}" if k == "reward" else f"{c:.3g}" for k, c in zip(TRAIN, cells, strict=True))
            + " |")
    return "\n".join(lines)


def eval_table(runs: list[Any], method: str) -> str:
    by: dict[tuple[int, str], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        if run.method == method:
            for r in run.eval_rows:
                by[(int(r["episode"]), r["policy"])].append(r)
    points = sorted({e for e, _ in by})
    lines = [f"**{method}**, evaluation (mean over seeds and scenarios):", "",
             "| episode | actor | actor+planner | planner | planner share (a+p) | q_mean / mc_mean "
             "(actor) | entropy (actor) | saturation (actor) |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for e in points:
        def ret(policy: str, e: int = e) -> str:
            rows = by.get((e, policy), [])
            return f"{mean([float(r['reward']) for r in rows]):,.0f}" if rows else "–"
        actor = by.get((e, "actor"), [])
        both = by.get((e, "actor+planner"), [])
        q = mean([float(r["q_mean"]) for r in actor])
        mc = mean([float(r["mc_mean"]) for r in actor])
        lines.append(f"| {e} | {ret('actor')} | {ret('actor+planner')} | {ret('planner')} | "
                     f"{mean([float(r['planner_share']) for r in both]):.2f} | "
                     f"{q:.0f} / {mc:.0f} | {mean([float(r['entropy']) for r in actor]):.2f} | "
                     f"{mean([float(r['saturation']) for r in actor]):.3f} |")
    return "\n".join(lines)


def correlations(runs: list[Any], method: str) -> str:
    """Across the training episodes of each seed, Pearson's r of the temperature with the
    planner's share and with the entropy estimate (the median over seeds)."""
    out = defaultdict(list)
    for run in runs:
        if run.method != method:
            continue
        rows = [r for r in run.rows if r["phase"] == "train"]
        a = np.array([float(r["ent_coef"]) for r in rows])
        for k in ("planner_share", "entropy", "entropy_tanh", "saturation"):
            b = np.array([float(r[k]) for r in rows])
            ok = np.isfinite(a) & np.isfinite(b)
            if ok.sum() > 2 and b[ok].std() > 0:
                out[k].append(float(np.corrcoef(a[ok], b[ok])[0, 1]))
    return "Pearson's r with ent_coef over the training episodes (median over seeds): " + ", ".join(
        f"{k} {np.median(v):+.2f}" for k, v in out.items())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("paths", nargs="+", type=Path, help="an exported folder or run folders")
    args = p.parse_args(argv)
    runs = load_runs(args.paths)
    methods = sorted({r.method for r in runs})
    for m in methods:
        print(train_table(runs, m), end="\n\n")
        print(eval_table(runs, m), end="\n\n")
        if m.startswith("hbrl_plus"):
            print(correlations(runs, m), end="\n\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
