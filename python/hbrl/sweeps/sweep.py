"""Experiments at scale: `hbrl sweep EXPERIMENT.toml` expands methods x override grid x seeds into
runs, executes them on a local process pool (default) or Ray, skips finished runs, and aggregates.

An experiment file::

    name = "horizon"
    preset = "small"              # base preset (or `config = "base.toml"`, relative to this file)
    methods = ["hbrl", "sac"]     # hbrl, buffer_only, belief_only, sac, bc, lgcp
    seeds = [0, 1, 2]             # or a count: seeds = 5 -> 0..4
    episodes = 40                 # optional: train.K for every run

    [base]                        # optional: overrides for every run, by section
    env = { T = 100 }

    [grid]                        # optional: the cartesian product of these overrides
    "env.L" = [1, 3, 5, 7, 9]

Each run gets its own directory ``OUT/runs/<method>-<hash>`` where the hash is a stable digest of
its resolved config, method and seed; ``OUT/runs/<name>/spec.json`` says which grid point it is.
A run is finished when its ``run.json`` says ``complete``; a failed run leaves ``error.txt`` and
is retried only with ``--retry-failed``; an interrupted one is resumed from its last checkpoint.

An export (``--export DIR``) also writes ``DIR/runs.json``, the run name behind each CSV (and the
machines it ran on, `hbrl.runtime.machine`, which an import carries over). A sweep
continued on another machine (a fresh checkout has no ``OUT/runs``) first imports the exported runs
(``--import DIR``): every run whose name, so whose config, method and seed, is in the manifest is
recreated from its CSV as a finished run (metrics only: no model or belief) and is not run again.

A sweep with a deadline (``--deadline 17:30``, `parse_deadline`) starts a run only if it is
expected to end before then (`run_estimates`: the upper quartile of the wall times of the
finished runs of the same method), starts a shorter one instead where one fits, and at the
deadline checkpoints the runs still going (``interrupted``: the next sweep resumes them) and
finishes normally, so its aggregation and export still run (for batch jobs with a time limit,
and sittings of a long sweep).

The work is in four modules: this one (the experiment's runs as records, their aggregates and
paired comparisons), `hbrl.sweeps.run` (running the runs, claims, the deadline),
`hbrl.sweeps.export` (``--export``) and `hbrl.sweeps.imports` (``--import``); their public names are
importable from here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hbrl.config import ConfigError
from hbrl.results.comparison import Baseline, aggregate_rows, paired_rows
from hbrl.results.metric_registry import check_metric
from hbrl.results.metrics import ALIGNMENTS, fmt_stat
from hbrl.results.runs import Run, load_run
from hbrl.results.tables import paired_table, summary_table
from hbrl.storage.io import atomic_write
from hbrl.storage.rundir import RunDir
from hbrl.sweeps.experiment import Experiment, RunSpec, check_baseline, load_experiment, parse_override
from hbrl.sweeps.export import EXPORTED_CHECKPOINTS, MANIFEST, export
from hbrl.sweeps.imports import check_resume, import_checkpoints, import_exported, imported_config
from hbrl.sweeps.run import (
    DEADLINE_QUANTILE,
    execute_run,
    pack_run,
    parse_deadline,
    run_estimates,
    run_status,
    run_sweep,
    run_wall_s,
)

__all__ = ["DEADLINE_QUANTILE", "EXPORTED_CHECKPOINTS", "MANIFEST", "REFERENCES", "Experiment",
           "RunSpec", "aggregate", "check_baseline", "check_comparisons", "check_resume",
           "execute_run", "export", "finished_runs", "fmt_stat", "import_checkpoints",
           "import_exported", "imported_config", "load_experiment", "pack_run", "paired",
           "paired_table", "parse_deadline", "parse_override", "run_estimates", "run_status",
           "run_sweep", "run_wall_s", "summary_table", "write_rows"]


# -- aggregation --------------------------------------------------------------------------------

#: The file in the sweep folder that caches the random and oracle planners' references.
REFERENCES = "references.json"


def finished_runs(exp: Experiment, out: Path, reference_episodes: int = 0) -> list[Run]:
    """The complete runs of ``exp`` in ``out/runs`` as run records (`hbrl.results.runs.load_run`, each
    at its grid point of ``exp``), in the experiment's order; with ``reference_episodes`` also
    each run's random and oracle references for the normalised score
    (`hbrl.results.evaluation.reference_rewards`: once per env config and seed, cached in
    ``out/references.json``)."""
    root = out / "runs"
    done = [load_run(root / s.name, point=s.overrides) for s in exp.runs()
            if RunDir(root / s.name).status() == "complete"]
    if reference_episodes and done:
        from hbrl.results.evaluation import reference_rewards

        refs = reference_rewards(done, out / REFERENCES, reference_episodes)
        for r in done:
            r.reference = refs.get(r.path)
    return done


def aggregate(exp: Experiment, out: Path, *, reference_episodes: int = 0
              ) -> list[dict[str, Any]]:
    """Per (method, grid point): mean and 95% CI over seeds of the metrics of
    `hbrl.results.metric_registry.SUMMARY`, from the finished runs (`hbrl.results.comparison.aggregate_rows`).
    ``episodes_to_sac_final`` is paired: each run's target is the pure-SAC final reward of the
    same grid point and seed (the mean over SAC's seeds where that seed is missing). With
    ``reference_episodes``, ``normalized_final_reward`` too, with its rliable IQM and
    stratified-bootstrap interval. Also writes ``out/summary.csv`` atomically."""
    table = aggregate_rows(finished_runs(exp, out, reference_episodes), exp.methods)
    if table:
        write_rows(out / "summary.csv", table)
    return table


def paired(exp: Experiment, out: Path, baseline: str, metric: str = "final_reward", *,
           align: str = "total", reference_episodes: int = 0) -> list[dict[str, Any]]:
    """The rows of ``paired.csv`` for one ``baseline`` and ``metric``
    (`hbrl.results.comparison.paired_rows` over the finished runs, seed by seed in the experiment's
    order). ``baseline`` is a method (``"sac"``: every other method against it at each grid
    point) or a grid value (``"env.overlap_penalty=none"``: every other value of that axis
    against it, for the same method and the same values of the other axes); both runs of a pair
    are cut to equal total (``align="total"``) or equal SAC (``"sac"``) episodes first. The
    options are checked first (`check_comparisons`)."""
    axis, value = check_comparisons(exp, [baseline], [metric], align)[baseline]
    done = finished_runs(exp, out, reference_episodes if metric == "normalized_final_reward"
                         else 0)
    base = Baseline(baseline, method=baseline if axis is None else None, axis=axis, value=value)
    return paired_rows(done, base, metric, align, seeds=exp.seeds)


def check_comparisons(exp: Experiment, baselines: list[str], metrics: list[str], align: str
                      ) -> dict[str, tuple[str | None, Any]]:
    """The one check of the comparisons' options, before anything runs: each of ``metrics`` a
    metric of `hbrl.results.metric_registry.COMPARABLE`, ``align`` one of `hbrl.results.metrics.ALIGNMENTS`,
    each of ``baselines`` a method or a grid value of ``exp`` (`hbrl.sweeps.experiment.check_baseline`,
    whose result it returns per baseline). Each is a `ConfigError` naming the option."""
    for metric in metrics:
        check_metric(metric)
    if align not in ALIGNMENTS:
        raise ConfigError(f"--align {align}: expected one of {', '.join(ALIGNMENTS)}")
    return {b: check_baseline(exp, b) for b in baselines}


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rows of dicts as CSV (columns in first-seen order, None as empty), written atomically."""
    import csv
    import io

    buf = io.StringIO()
    cols = list(dict.fromkeys(k for r in rows for k in r))
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    atomic_write(path, buf.getvalue())
