"""Paired comparisons and aggregates of run records: the one engine behind ``hbrl sweep
--baseline``, ``hbrl evaluate``'s paired table and the scripts under ``experiments/``.

- **Pairing.** Two runs are a pair when they have the same seed (so the same scenario, hotspot
  draws and sensing noise). A comparison is against a method at the same grid point
  (``Baseline.method``: every other method there), or against a grid value
  (``Baseline.axis``/``value``: every other value of that axis, for the same method and the same
  values of the other axes). Grid values match as equal strings, equal numbers (``2`` and
  ``2.0``) or equal booleans (TOML's ``true`` and Python's ``True``).
- **Alignment.** Before a metric is computed, both runs of a pair are cut to a common length
  (`hbrl.results.metrics.align_rows`: ``total`` or ``sac`` episodes); their evaluation rows are cut to
  the episodes kept (`hbrl.results.metrics.eval_rows_within`).
- **Targets.** ``episodes_to_sac_final`` is measured against the pure-SAC final reward of the
  run's own grid point and seed, that SAC run cut the same way as the run (else SAC's mean final
  reward at that point, uncut); ``eval_episodes_to_baseline_final`` against the final evaluation
  return of the pair's baseline run, cut the same way (`hbrl.results.metric_registry.Targets`).
- **Statistics.** Per comparison, the per-seed log ratios (`hbrl.results.metrics.ratio_stats`: the
  geometric-mean change, its interval, wins, sign test), the paired differences with their MDE
  (`hbrl.results.metrics.paired_stats`) and, for ``normalized_final_reward``, rliable's probability of
  improvement.
- **Aggregates.** Per method and grid point, mean and 95% CI over seeds of every metric, with
  rliable's IQM of the normalised scores (`aggregate_rows`, the sweep's ``summary.csv``), and
  mean, CI and median of one metric (`summary_rows`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hbrl.errors import ReportError
from hbrl.results.metric_registry import (
    METRICS,
    SUMMARY,
    Metric,
    Targets,
    finite,
    get_metric,
    sac_final,
)
from hbrl.results.metrics import (
    align_rows,
    eval_rows_within,
    final_eval_return,
    mean_ci,
    paired_stats,
    ratio_stats,
    run_final_reward,
    score_aggregates,
)
from hbrl.results.runs import Run

__all__ = ["STAT_KEYS", "Baseline", "Comparison", "RunIndex", "aggregate_rows", "canonical",
           "check_against", "compare", "comparison_rows", "cut", "group_rows", "pair_stats",
           "pair_values", "paired_rows", "parse_baseline", "point_key", "run_values", "same_value",
           "summary_rows"]

#: The statistics of a row of ``paired.csv`` (besides its method, baseline, metric, align and
#: grid fields, and the probability of improvement of normalised scores).
STAT_KEYS = ("n", "baseline_mean", "diff", "diff_ci95", "rel_pct", "rel_ci95_pct", "mde_pct",
             "ratio_pct", "ratio_ci_low_pct", "ratio_ci_high_pct", "n_ratio", "n_nonpositive",
             "wins", "sign_p")
_META_KEYS = frozenset({"method", "baseline", "metric", "align"})
PointKey = tuple[tuple[str, str], ...]


# -- grid points -----------------------------------------------------------------------------------

def canonical(value: Any) -> str:
    """A grid value as a string that equal values share: numbers by their float (``2``, ``2.0``
    -> ``2.0``), booleans in TOML's spelling (``True`` -> ``true``), strings without TOML's
    quotes (``"auto"`` -> ``auto``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(float(value))
    text = str(value)
    if len(text) >= 2 and text[0] == text[-1] == '"':
        text = text[1:-1]
    if text in ("true", "True", "false", "False"):
        return text.lower()
    try:
        return repr(float(text))
    except ValueError:
        return text


def same_value(a: Any, b: Any) -> bool:
    """Whether two grid values are the same value (`canonical`)."""
    return canonical(a) == canonical(b)


def point_key(point: Mapping[str, Any]) -> PointKey:
    """A grid point as a hashable key: its ``(field, value)`` pairs sorted, values `canonical`."""
    return tuple(sorted((k, canonical(v)) for k, v in point.items()))


def _bare(field: str) -> str:
    return field.split(".", 1)[-1]


# -- baselines -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Baseline:
    """What the other runs are compared with: a method (``method``) or a grid value (``axis``,
    the key of the runs' points, and ``value``). ``text`` is the option as given: it is the
    ``baseline`` column of the rows."""

    text: str
    method: str | None = None
    axis: str | None = None
    value: Any = None


def parse_baseline(text: str, runs: Sequence[Run]) -> Baseline:
    """A ``--baseline`` against the runs at hand: a method they have (``sac``), or a grid value
    ``field=value`` of theirs (the field with or without its section: ``env.N=2`` or ``N=2``).
    A `ReportError` names what is not there."""
    if "=" not in text:
        if text not in {r.method for r in runs}:
            raise ReportError(f"--baseline {text}: no run of that method in the folder")
        return Baseline(text, method=text)
    field, value = text.split("=", 1)
    keys = {k for r in runs for k in r.point}
    axis = field if field in keys else next((k for k in sorted(keys) if _bare(k) == _bare(field)),
                                            None)
    bare = _bare(field)
    if axis is None:
        raise ReportError(f"--baseline {text}: {bare} is not a grid field of the folder")
    values = sorted({str(r.point[axis]) for r in runs if axis in r.point})
    match = next((v for v in values if same_value(v, value)), None)
    if match is None:
        raise ReportError(f"--baseline {text}: {value!r} is not a value of {bare} "
                          f"(values: {values})")
    return Baseline(text, axis=axis, value=match)


# -- the runs by method, grid point and seed, and their pure-SAC targets ----------------------------

class RunIndex:
    """The runs by ``(method, grid point, seed)`` (the first of the given order where one is
    given twice: a report's runs come in group order), and the pure-SAC targets of each run."""

    def __init__(self, runs: Iterable[Run]) -> None:
        self._by: dict[tuple[str, PointKey, int], Run] = {}
        for r in runs:
            self._by.setdefault((r.method, point_key(r.point), r.seed), r)
        self._sac_finals: dict[PointKey, dict[int, float]] = {}

    def get(self, method: str, point: PointKey, seed: int) -> Run | None:
        return self._by.get((method, point, seed))

    def sac_run(self, run: Run) -> Run | None:
        """The pure-SAC run of ``run``'s grid point and seed (``run`` itself for a SAC run)."""
        return self.get("sac", point_key(run.point), run.seed)

    def sac_finals(self, point: PointKey) -> dict[int, float]:
        """Pure SAC's final reward per seed at ``point``."""
        if point not in self._sac_finals:
            self._sac_finals[point] = {
                seed: sac_final(r) for (m, p, seed), r in self._by.items()
                if m == "sac" and p == point}
        return self._sac_finals[point]

    def sac_target(self, run: Run) -> tuple[float | None, str]:
        """The target of ``episodes_to_sac_final`` for ``run`` alone: the final reward of the SAC
        run of its grid point and seed (``"paired"``), else the mean over SAC's seeds at that
        point (``"mean"``), else ``(None, "")``."""
        finals = self.sac_finals(point_key(run.point))
        if run.seed in finals:
            return finals[run.seed], "paired"
        if finals:
            return float(np.mean(list(finals.values()))), "mean"
        return None, ""

    def pair_target(self, run: Run, rows: list[dict[str, Any]], align: str) -> float | None:
        """The same for ``run`` cut to ``rows`` in a pair: that SAC run cut the same way
        (`align_rows` of ``rows`` and SAC's), else SAC's mean at the point."""
        sac = self.sac_run(run)
        if sac is None:
            return self.sac_target(run)[0]
        return run_final_reward(align_rows(rows, sac.rows, align)[1])  # type: ignore[arg-type]  # metrics rows: dicts of numbers and the phase


def cut(run: Run, rows: list[dict[str, Any]]) -> Run:
    """``run`` with its metrics rows replaced by ``rows`` (a cut of them) and its evaluation rows
    cut to the episodes kept."""
    return dataclasses.replace(run, rows=rows, eval_rows=eval_rows_within(run.eval_rows, rows))


def run_values(run: Run, index: RunIndex, baseline: Run | None = None,
               metrics: Iterable[Metric] | None = None) -> dict[str, Any]:
    """The metrics of one run alone, uncut (each one it has, `Metric.available`): the pure-SAC
    target is the final reward of the SAC run of its grid point and seed (`RunIndex.sac_target`),
    the baseline's final evaluation return that of ``baseline`` when given."""
    targets = Targets(sac_final=index.sac_target(run)[0],
                      baseline_eval=None if baseline is None
                      else final_eval_return(baseline.eval_rows))
    return {m.name: m.compute(run, targets)
            for m in (METRICS.values() if metrics is None else metrics)
            if m.available(run, targets)}


def pair_values(a: Run, b: Run, metric: Metric, align: str, index: RunIndex
                ) -> tuple[float | None, float | None]:
    """``metric`` of a run ``a`` and its baseline run ``b`` (same seed), both cut to a common
    length first (`align_rows`), each against its own targets (see the module docstring);
    None for a value that is missing or not finite."""
    ra, rb = align_rows(a.rows, b.rows, align)  # type: ignore[arg-type]  # metrics rows: dicts of numbers and the phase
    ca, cb = cut(a, ra), cut(b, rb)
    base_eval = final_eval_return(cb.eval_rows) if metric.needs == "baseline_eval" else None
    out = []
    for run, view in ((a, ca), (b, cb)):
        sac = index.pair_target(run, view.rows, align) if metric.needs == "sac" else None
        out.append(finite(metric.value(view, Targets(sac_final=sac, baseline_eval=base_eval))))
    return out[0], out[1]


def pair_stats(a: Sequence[float], b: Sequence[float], metric: str) -> dict[str, Any]:
    """The statistics of paired values (a method's ``a``, its baseline's ``b``, one per seed):
    `paired_stats` of the differences, `ratio_stats`, and for ``normalized_final_reward``
    rliable's probability of improvement over the baseline (``poi``, ``poi_low``, ``poi_high``)."""
    row = {**paired_stats([x - y for x, y in zip(a, b, strict=True)], b), **ratio_stats(a, b)}
    if metric == "normalized_final_reward":
        agg = score_aggregates({"method": a, "baseline": b}, "baseline")["method"]
        row.update({k: agg[k] for k in ("poi", "poi_low", "poi_high") if k in agg})
    return row


# -- comparisons between groups of runs ------------------------------------------------------------

@dataclass
class Comparison:
    """A method at a grid point against its baseline side, with the paired values: ``pairs`` is
    ``[(seed, value, baseline value), ...]`` over the seeds both sides have a value for."""

    method: str
    point: dict[str, Any]
    baseline_method: str
    baseline_point: dict[str, Any]
    pairs: list[tuple[int, float, float]]


def compare(runs: Sequence[Run], baseline: Baseline, metric: str = "final_reward",
            align: str = "total", seeds: Sequence[int] | None = None) -> list[Comparison]:
    """Every comparison of ``runs`` against ``baseline`` (see the module docstring), in the
    order of the runs' (method, grid point) groups, with its paired values over ``seeds`` (in
    that order; default: the runs' seeds, sorted). A comparison whose baseline side has no run
    is left out."""
    m = get_metric(metric)
    index = RunIndex(runs)
    groups: dict[tuple[str, PointKey], dict[str, Any]] = {}
    for r in runs:
        groups.setdefault((r.method, point_key(r.point)), r.point)
    order = sorted({r.seed for r in runs}) if seeds is None else list(seeds)
    out = []
    for (method, key), point in groups.items():
        if baseline.method is not None:
            if method == baseline.method:
                continue
            partner = (baseline.method, key)
        else:
            assert baseline.axis is not None
            if baseline.axis not in point or same_value(point[baseline.axis], baseline.value):
                continue
            partner = (method, point_key({**point, baseline.axis: baseline.value}))
        if partner not in groups:
            continue
        pairs = []
        for seed in order:
            ra, rb = index.get(method, key, seed), index.get(*partner, seed)
            if ra is None or rb is None:
                continue
            va, vb = pair_values(ra, rb, m, align, index)
            if va is not None and vb is not None:
                pairs.append((seed, va, vb))
        out.append(Comparison(method, point, partner[0], groups[partner], pairs))
    return out


def paired_rows(runs: Sequence[Run], baseline: Baseline, metric: str = "final_reward",
                align: str = "total", seeds: Sequence[int] | None = None
                ) -> list[dict[str, Any]]:
    """The rows of ``paired.csv``: `comparison_rows` of `compare`."""
    return comparison_rows(compare(runs, baseline, metric, align, seeds), baseline, metric, align)


def comparison_rows(comparisons: Sequence[Comparison], baseline: Baseline, metric: str,
                    align: str) -> list[dict[str, Any]]:
    """Per comparison with at least one pair: its method, baseline, metric, align, the grid
    fields of its point, then `pair_stats` (the rows of ``paired.csv``)."""
    rows = []
    for c in comparisons:
        if c.pairs:
            a, b = [x for _, x, _ in c.pairs], [y for _, _, y in c.pairs]
            rows.append({"method": c.method, "baseline": baseline.text, "metric": metric,
                         "align": align, **c.point, **pair_stats(a, b, metric)})
    return rows


def group_rows(groups: Mapping[str, Sequence[Run]], baseline: str, metric: str = "final_reward",
               align: str = "total") -> list[dict[str, Any]]:
    """`hbrl evaluate`'s comparisons: every other group (label -> runs) against the ``baseline``
    group on the seeds both have, as `paired_rows` computes them (per-pair targets from all the
    groups' runs)."""
    m = get_metric(metric)
    index = RunIndex(r for rs in groups.values() for r in rs)
    base = {r.seed: r for r in groups[baseline]}
    rows = []
    for label, rs in groups.items():
        if label == baseline:
            continue
        a, b = [], []
        for r in rs:
            if r.seed not in base:
                continue
            va, vb = pair_values(r, base[r.seed], m, align, index)
            if va is not None and vb is not None:
                a.append(va)
                b.append(vb)
        if a:
            rows.append({"label": label, "baseline": baseline, "metric": metric, "align": align,
                         **pair_stats(a, b, metric)})
    return rows


# -- aggregates over seeds -------------------------------------------------------------------------

def aggregate_rows(runs: Sequence[Run], methods: Sequence[str]) -> list[dict[str, Any]]:
    """Per grid point (in the runs' order) and method (in ``methods``' order): ``seeds`` and the
    mean and 95% CI half width (``<metric>_ci95``) over seeds of every metric of a run alone
    (`hbrl.results.metric_registry.SUMMARY`; those of the evaluation rows only when a run has some),
    each run against the pure-SAC final reward of its grid point and seed; with normalised
    scores, rliable's IQM and its stratified-bootstrap interval
    (``normalized_final_reward_iqm``, ``..._iqm_low``, ``..._iqm_high``)."""
    index = RunIndex(runs)
    with_eval = any(r.eval_rows for r in runs)
    names = [n for n in SUMMARY if with_eval or METRICS[n].source != "eval"]
    wanted = [METRICS[n] for n in names]
    points: dict[PointKey, dict[str, Any]] = {}
    for r in runs:
        points.setdefault(point_key(r.point), r.point)
    table = []
    for key, point in points.items():
        per_method: dict[str, list[dict[str, Any]]] = {}
        for r in runs:
            if point_key(r.point) == key:
                per_method.setdefault(r.method, []).append(run_values(r, index, metrics=wanted))
        scores = {m: [p.get("normalized_final_reward") for p in per]
                  for m, per in per_method.items()}
        iqm = score_aggregates(scores) if any(v is not None for vs in scores.values()
                                              for v in vs) else {}
        for method in methods:
            per = per_method.get(method)
            if not per:
                continue
            row: dict[str, Any] = {"method": method, **point, "seeds": len(per)}
            for name in names:
                stat = mean_ci([p.get(name) for p in per])
                row[name] = stat.mean
                row[f"{name}_ci95"] = stat.ci
            if method in iqm:
                row.update({f"normalized_final_reward_{k}": iqm[method][k]
                            for k in ("iqm", "iqm_low", "iqm_high")})
            table.append(row)
    return table


def summary_rows(runs: Sequence[Run], metric: str) -> list[dict[str, Any]]:
    """Per method and grid point (in the runs' order): ``n``, ``mean``, ``ci95`` (`mean_ci`)
    and ``median`` over seeds of ``metric`` (each run alone, as in `aggregate_rows`)."""
    m = get_metric(metric)
    index = RunIndex(runs)
    groups: dict[tuple[str, PointKey], list[Run]] = {}
    for r in runs:
        groups.setdefault((r.method, point_key(r.point)), []).append(r)
    out = []
    for rs in groups.values():
        vals = [run_values(r, index, metrics=[m]).get(metric) for r in rs]
        stat = mean_ci(vals)
        kept = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
        out.append({"method": rs[0].method, **rs[0].point, "metric": metric, "n": stat.n,
                    "mean": stat.mean, "ci95": stat.ci,
                    "median": float(np.median(kept)) if kept else None})
    return out


# -- agreement with a paired.csv -------------------------------------------------------------------

def _norm(baseline: str) -> str:
    """A baseline without the section of its field and with its value `canonical`:
    ``explore.planner="x"`` -> ``planner=x``, ``train.bc_pretrain=True`` -> ``bc_pretrain=true``."""
    if "=" not in baseline:
        return baseline
    field, value = baseline.split("=", 1)
    return f"{_bare(field)}={canonical(value)}"


def check_against(rows: Sequence[dict[str, Any]], path: Path, rel_tol: float = 1e-9
                  ) -> tuple[int, list[str]]:
    """Compare ``rows`` with a sweep's ``paired.csv``: every row of the file whose method,
    baseline, metric and grid values match one of ``rows`` (grid fields ``section.field`` in a
    sweep's file, ``field`` in one ``--csv`` wrote; ``align`` only where the file has it), on
    every statistic both have. Returns the number of rows compared and one line per
    disagreement (or unmatched row)."""
    with path.open(encoding="utf-8", newline="") as fh:
        table = list(csv.DictReader(fh))
    stats = frozenset(STAT_KEYS)
    compared, problems = 0, []
    for ref in table:
        grid = {_bare(k): v for k, v in ref.items()
                if k not in _META_KEYS and k not in stats and v not in ("", None)
                and not k.startswith("poi")}
        if not any(_norm(r["baseline"]) == _norm(ref["baseline"]) for r in rows):
            continue
        if not any(r["metric"] == ref["metric"] for r in rows):
            continue
        match = [r for r in rows if r["method"] == ref["method"] and r["metric"] == ref["metric"]
                 and _norm(r["baseline"]) == _norm(ref["baseline"])
                 and ref.get("align", r["align"]) == r["align"]
                 and all(same_value(_grid_value(r, f), v) for f, v in grid.items())]
        label = f"{path}: {ref['method']} {grid} vs {ref['baseline']} ({ref['metric']})"
        if len(match) != 1:
            problems.append(f"{label}: {len(match)} matching rows")
            continue
        compared += 1
        for k in (k for k in STAT_KEYS if k in ref):
            want = float(ref[k]) if ref[k] != "" else math.nan
            got = float(match[0][k])
            if not (math.isclose(got, want, rel_tol=rel_tol, abs_tol=1e-12)
                    or (math.isnan(got) and math.isnan(want))):
                problems.append(f"{label}: {k} {got!r} here, {want!r} in the file")
    return compared, problems


def _grid_value(row: dict[str, Any], field: str) -> str:
    """A row's value of the grid field ``field`` (its key with or without a section)."""
    key = next((k for k in row if _bare(k) == field and k not in _META_KEYS), None)
    return "" if key is None else str(row[key])
