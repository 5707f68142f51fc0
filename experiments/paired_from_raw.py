"""Paired comparisons from an exported results folder, without the sweep's run folders.

A folder ``docs/results/raw/<name>/`` holds one metrics CSV per run, named
``<method>[-<field>=<value>...]-seed<k>.csv`` (`hbrl.sweep.export`). This script pairs those runs
the way ``hbrl sweep --baseline`` does (same seed; against a method at the same grid point, or
against a grid value for the same method and the same other values), computes each run's metric
with `hbrl.metrics.run_metrics`, and the statistics with `hbrl.metrics.ratio_stats` (per-seed log
ratio: geometric-mean change in % with its 95% interval, wins, sign test) and
`hbrl.metrics.paired_stats` (difference in % of the baseline mean, its interval and MDE).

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
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hbrl.io import parse_exported_name, read_metrics
from hbrl.metrics import (
    ALIGNMENTS,
    align_rows,
    mean_ci,
    paired_stats,
    ratio_stats,
    run_final_reward,
    run_metrics,
    sac_target,
)

METRICS = ("final_reward", "final_service", "final_overlap", "convergence_episode",
           "episodes_to_sac_final", "mean_var", "belief_corr_final", "wall_s_per_episode")


class InputError(Exception):
    """Bad input: the message is the one line printed."""


@dataclass(frozen=True)
class Run:
    """One run of the folder: method, grid point ``((field, value), ...)`` sorted, seed, rows."""

    method: str
    point: tuple[tuple[str, str], ...]
    seed: int
    rows: list[dict[str, Any]]


def parse_name(name: str) -> tuple[str, tuple[tuple[str, str], ...], int] | None:
    """``(method, point, seed)`` of an exported file name (`hbrl.io.parse_exported_name`, the
    point as sorted ``(field, value)`` pairs), None if it is not one."""
    parsed = parse_exported_name(name)
    if parsed is None:
        return None
    method, fields, seed = parsed
    return method, tuple(sorted(fields.items())), seed


def load_runs(folder: Path) -> list[Run]:
    """Every run CSV of ``folder`` (files with other names, such as summary.csv, are skipped)."""
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    runs = []
    for path in sorted(folder.glob("*.csv")):
        parsed = parse_name(path.name)
        if parsed is not None:
            try:
                runs.append(Run(*parsed, read_metrics(path)))
            except (OSError, ValueError) as exc:
                raise InputError(str(exc)) from None
    if not runs:
        raise InputError(f"{folder}: no run CSV named <method>[-<field>=<value>]-seed<k>.csv")
    return runs


def _same(a: str, b: str) -> bool:
    """Grid values as equal strings or equal numbers (``1`` and ``1.0``)."""
    if a == b:
        return True
    try:
        return float(a) == float(b)
    except ValueError:
        return False


def parse_baseline(baseline: str, runs: Sequence[Run]) -> tuple[str | None, str]:
    """``(None, method)`` or ``(field, value)``; ``explore.planner=x`` may name ``planner=x``."""
    if "=" not in baseline:
        if baseline not in {r.method for r in runs}:
            raise InputError(f"--baseline {baseline}: no run of that method in the folder")
        return None, baseline
    field, value = baseline.split("=", 1)
    field = field.split(".", 1)[-1]
    values = {v for r in runs for f, v in r.point if f == field}
    if not values:
        raise InputError(f"--baseline {baseline}: {field} is not a grid field of the folder")
    if not any(_same(v, value) for v in values):
        raise InputError(f"--baseline {baseline}: {value!r} is not a value of {field} "
                         f"(values: {sorted(values)})")
    return field, next(v for v in sorted(values) if _same(v, value))


def _metric(run: Run, rows: list[dict[str, Any]], sac: Run | None, align: str,
            sac_finals: dict[int, float], metric: str) -> float | None:
    """``metric`` of ``rows`` (``run`` cut for its pair); the pure-SAC target is the SAC run of
    the same point and seed cut the same way, else SAC's mean at that point (as the sweep)."""
    if sac is not None:
        srows = align_rows(rows, sac.rows, align)[1]  # type: ignore[arg-type]  # rows of read_metrics
        target = run_final_reward(srows)
    else:
        target = sac_target(sac_finals, run.seed)[0]
    v = run_metrics(rows, target).get(metric)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def _sac_finals(runs: Sequence[Run], point: tuple[tuple[str, str], ...]) -> dict[int, float]:
    out = {}
    for r in runs:
        if r.method == "sac" and r.point == point:
            out[r.seed] = run_final_reward(r.rows)
    return out


def _base_point(point: tuple[tuple[str, str], ...], field: str, value: str
                ) -> tuple[tuple[str, str], ...]:
    return tuple((f, value if f == field else v) for f, v in point)


def comparisons(runs: Sequence[Run], field: str | None, base: str
                ) -> list[tuple[str, tuple[tuple[str, str], ...], str, tuple[tuple[str, str], ...]]]:
    """``(method, point, baseline method, baseline point)`` of every comparison, in file order."""
    groups = list(dict.fromkeys((r.method, r.point) for r in runs))
    present = set(groups)
    out = []
    for method, point in groups:
        if field is None:
            pair = (base, point)
            if method == base:
                continue
        else:
            vals = dict(point)
            if field not in vals or _same(vals[field], base):
                continue
            pair = (method, _base_point(point, field, base))
        if pair in present:
            out.append((method, point, *pair))
    return out


def seed_pairs(runs: Sequence[Run], baseline: str, metric: str = "final_reward",
               align: str = "total") -> list[tuple[str, tuple[tuple[str, str], ...],
                                                   list[tuple[int, float, float]]]]:
    """For every comparison against ``baseline``: ``(method, point, [(seed, value, baseline
    value), ...])`` over the seeds both sides have (in seed order), each side cut for its pair
    (``align``)."""
    field, base = parse_baseline(baseline, runs)
    by = {(r.method, r.point, r.seed): r for r in runs}
    out = []
    for method, point, bmethod, bpoint in comparisons(runs, field, base):
        per: list[tuple[int, float, float]] = []
        for seed in sorted({r.seed for r in runs}):
            ra, rb = by.get((method, point, seed)), by.get((bmethod, bpoint, seed))
            if ra is None or rb is None:
                continue
            rows_a, rows_b = align_rows(ra.rows, rb.rows, align)  # type: ignore[arg-type]  # rows of read_metrics
            va = _metric(ra, rows_a, by.get(("sac", point, seed)), align,
                         _sac_finals(runs, point), metric)
            vb = _metric(rb, rows_b, by.get(("sac", bpoint, seed)), align,
                         _sac_finals(runs, bpoint), metric)
            if va is not None and vb is not None:
                per.append((seed, va, vb))
        out.append((method, point, per))
    return out


def paired_rows(runs: Sequence[Run], baseline: str, metric: str = "final_reward",
                align: str = "total") -> list[dict[str, Any]]:
    """The rows of the sweep's ``paired.csv`` for ``runs``: method, baseline, metric, align, the
    grid fields, then `paired_stats` and `ratio_stats` of the seeds both sides have."""
    rows = []
    for method, point, per in seed_pairs(runs, baseline, metric, align):
        if per:
            a, b = [va for _, va, _ in per], [vb for _, _, vb in per]
            rows.append({"method": method, "baseline": baseline, "metric": metric,
                         "align": align, **dict(point),
                         **paired_stats([x - y for x, y in zip(a, b, strict=True)], b),
                         **ratio_stats(a, b)})
    return rows


def per_seed_markdown(pairs: Sequence[tuple[str, tuple[tuple[str, str], ...],
                                            list[tuple[int, float, float]]]],
                      baseline: str) -> str:
    """A Markdown table of `seed_pairs`, one row per seed: the baseline's value, then each
    comparison's value and its ratio to the baseline (``x``; "–" when a side is not positive)."""
    from hbrl.metrics import fmt_num

    seeds = sorted({s for _, _, per in pairs for s, _, _ in per})
    cols = [(" ".join([m, *(f"{f}={v}" for f, v in pt)]), {s: (a, b) for s, a, b in per})
            for m, pt, per in pairs]
    head = "| seed | " + baseline + " | " + " | ".join(f"{c} | ratio" for c, _ in cols) + " |"
    lines = [head, "| ---: " * (2 + 2 * len(cols)) + "|"]
    for seed in seeds:
        base = next((v[1] for _, d in cols for k, v in d.items() if k == seed), math.nan)
        cells = [str(seed), fmt_num(base)]
        for _, d in cols:
            if seed in d:
                a, b = d[seed]
                cells += [fmt_num(a), f"{a / b:.2f}x" if a > 0 and b > 0 else "–"]
            else:
                cells += ["", ""]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _norm(baseline: str) -> str:
    """A baseline without the section of its field and the TOML quotes of its value:
    ``explore.planner="x"`` -> ``planner=x``."""
    if "=" not in baseline:
        return baseline
    field, value = baseline.split("=", 1)
    if len(value) >= 2 and value[0] == value[-1] == '"':
        value = value[1:-1]
    return f"{field.split('.', 1)[-1]}={value}"


def check_against(rows: Sequence[dict[str, Any]], path: Path, rel_tol: float = 1e-9
                  ) -> tuple[int, list[str]]:
    """Compare ``rows`` with a sweep's ``paired.csv``: every row of the file whose method,
    baseline, metric and grid values match one of ``rows`` (grid fields ``section.field`` in a
    sweep's file, ``field`` in one this script wrote, ``field`` here; ``align`` only where the
    file has it), on every statistic both have.
    Returns the number of rows compared and one line per disagreement (or unmatched row)."""
    import csv

    with path.open(encoding="utf-8", newline="") as fh:
        table = list(csv.DictReader(fh))
    compared, problems = 0, []
    for ref in table:
        grid = {k.split(".", 1)[-1]: v for k, v in ref.items()  # the sweep's env.N, or N (--csv)
                if k not in _META_KEYS and k not in _STAT_KEYS and v not in ("", None)}
        if not any(_norm(r["baseline"]) == _norm(ref["baseline"]) for r in rows):
            continue
        match = [r for r in rows if r["method"] == ref["method"] and r["metric"] == ref["metric"]
                 and _norm(r["baseline"]) == _norm(ref["baseline"])
                 and ref.get("align", r["align"]) == r["align"]
                 and all(_same(str(r.get(f, "")), v) for f, v in grid.items())]
        label = f"{path}: {ref['method']} {grid} vs {ref['baseline']} ({ref['metric']})"
        if not any(r["metric"] == ref["metric"] for r in rows):
            continue
        if len(match) != 1:
            problems.append(f"{label}: {len(match)} matching rows")
            continue
        compared += 1
        for k in _STAT_KEYS & ref.keys():
            want = float(ref[k]) if ref[k] != "" else math.nan
            got = float(match[0][k])
            if not (math.isclose(got, want, rel_tol=rel_tol, abs_tol=1e-12)
                    or (math.isnan(got) and math.isnan(want))):
                problems.append(f"{label}: {k} {got!r} here, {want!r} in the file")
    return compared, problems


def summary_rows(runs: Sequence[Run], metric: str) -> list[dict[str, Any]]:
    """Per method and grid point: n, mean, 95% CI half width (`mean_ci`) and median over seeds."""
    import numpy as np

    out = []
    for method, point in dict.fromkeys((r.method, r.point) for r in runs):
        vals = [run_metrics(r.rows).get(metric) for r in runs
                if (r.method, r.point) == (method, point)]
        stat = mean_ci(vals)
        finite = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
        out.append({"method": method, **dict(point), "metric": metric, "n": stat.n,
                    "mean": stat.mean, "ci95": stat.ci,
                    "median": float(np.median(finite)) if finite else None})
    return out


# -- output -----------------------------------------------------------------------------------------

def _pct(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:+.1f}"


def ratio_text(row: dict[str, Any]) -> str:
    """``-34.4% [-48.2, -16.8], wins 0/8, sign p = 0.008`` (+ pairs left out, if any)."""
    n = row["n_ratio"] + row["n_nonpositive"]
    text = (f"{_pct(row['ratio_pct'])}% [{_pct(row['ratio_ci_low_pct'])}, "
            f"{_pct(row['ratio_ci_high_pct'])}], wins {row['wins']}/{n}, "
            f"sign p = {row['sign_p']:.3g}")
    if row["n_nonpositive"]:
        text += f" ({row['n_nonpositive']} non-positive pair(s) left out of the ratio)"
    return text


def _label(row: dict[str, Any], fields: Sequence[str]) -> str:
    parts = [f"{f}={row[f]}" for f in fields if f in row]
    return " ".join([row["method"], *parts])


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of `paired_rows`: the ratio first, then the difference in %."""
    skip = _META_KEYS
    fields = [k for k in dict.fromkeys(k for r in rows for k in r) if k not in skip
              and k not in _STAT_KEYS]
    lines = ["| comparison | vs | geometric-mean ratio [95% CI], wins, sign p | "
             "difference, % of baseline mean ± CI (MDE) | n |",
             "| --- | --- | --- | --- | ---: |"]
    for r in rows:
        diff = f"{_pct(r['rel_pct'])}% ± {abs(r['rel_ci95_pct']):.1f}% (MDE {r['mde_pct']:.0f}%)" \
            if math.isfinite(r["rel_ci95_pct"]) else f"{_pct(r['rel_pct'])}%"
        lines.append(f"| {_label(r, fields)} | {r['baseline']} | {ratio_text(r)} | {diff} "
                     f"| {r['n']} |")
    return "\n".join(lines)


_META_KEYS = frozenset({"method", "baseline", "metric", "align"})
_STAT_KEYS = frozenset({"n", "baseline_mean", "diff", "diff_ci95", "rel_pct", "rel_ci95_pct",
                        "mde_pct", "ratio_pct", "ratio_ci_low_pct", "ratio_ci_high_pct",
                        "n_ratio", "n_nonpositive", "wins", "sign_p"})


def summary_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of `summary_rows`."""
    from hbrl.metrics import fmt_num, fmt_stat

    fields = [k for k in dict.fromkeys(k for r in rows for k in r)
              if k not in {"method", "metric", "n", "mean", "ci95", "median"}]
    lines = ["| run group | n | mean ± 95% CI | median |", "| --- | ---: | ---: | ---: |"]
    for r in rows:
        med = "–" if r["median"] is None else fmt_num(r["median"])
        lines.append(f"| {_label(r, fields)} | {r['n']} | {fmt_stat(r['mean'], r['ci95'])} "
                     f"| {med} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", type=Path, help="exported results folder (docs/results/raw/<name>)")
    p.add_argument("--baseline", action="append", required=True,
                   help="a method (sac) or a grid value (planner=pathmi); repeatable")
    p.add_argument("--metric", action="append", choices=METRICS,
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
        runs = load_runs(args.folder)
        all_rows = []
        for metric in metrics:
            if args.summary:
                print(f"\n{args.folder.name}: {metric} per run group\n")
                print(summary_markdown(summary_rows(runs, metric)))
            for baseline in args.baseline:
                rows = paired_rows(runs, baseline, metric, args.align)
                print(f"\n{args.folder.name}: {metric} vs {baseline} (align {args.align})\n")
                print(markdown(rows) if rows else "(no pair)")
                if args.per_seed and rows:
                    print(f"\n{args.folder.name}: {metric} per seed (align {args.align})\n")
                    print(per_seed_markdown(seed_pairs(runs, baseline, metric, args.align),
                                            baseline))
                all_rows += rows
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.csv is not None:
        from hbrl.sweep import write_rows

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
