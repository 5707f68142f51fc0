"""What ``hbrl sweep`` does, as one function: check the options, import, run, aggregate, compare,
report and export (docs/sweep.md).

`run` takes the parsed options (`SweepOptions`), a rich console for its tables and lines, and
a progress display for the runs; the command line only parses its options into `SweepOptions`,
shows the progress and turns the counts into an exit code. Every option is checked before
anything is written or run: the experiment and its overrides (`hbrl.sweeps.experiment`), the metrics,
the alignment and the baselines (`hbrl.sweeps.sweep.check_comparisons`), the deadline
(`hbrl.sweeps.sweep.parse_deadline`), the memory the runs need (`hbrl.runtime.resources.check_sweep`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hbrl.config import ConfigError
from hbrl.errors import SweepInterrupted

if TYPE_CHECKING:
    from rich.console import Console

    from hbrl.sweeps.experiment import RunSpec

__all__ = ["Progress", "SweepInterrupted", "SweepOptions", "dry_run", "run"]

#: ``progress(description, total, finished)``: a context whose value is called with each run's
#: result (``{"name", "status", "error", ...}``) as it ends.
Progress = Callable[[str, int, int], AbstractContextManager[Callable[[dict[str, Any]], None]]]


@dataclass(frozen=True)
class SweepOptions:
    """The options of ``hbrl sweep EXPERIMENT`` (``hbrl sweep --help``), parsed."""

    experiment: Path
    out: Path | None = None  #: default ``sweeps/<experiment name>``
    workers: int = 1
    ray: bool = False
    ray_address: str | None = None
    retry_failed: bool = False
    report: bool = True
    seeds: int | None = None
    episodes: int | None = None
    overrides: tuple[str, ...] = ()
    grid: tuple[str, ...] = ()
    methods: tuple[str, ...] | None = None
    baselines: tuple[str, ...] = ()
    metrics: tuple[str, ...] = ("final_reward",)
    eval_episodes: int | None = None
    no_run: bool = False
    dry_run: bool = False
    export: Path | None = None
    export_checkpoints: bool = False
    import_from: Path | None = None
    deadline: str | None = None
    align: str = "total"
    reference_episodes: int = 20


@contextlib.contextmanager
def _no_progress(_description: str, _total: int, _finished: int
                 ) -> Iterator[Callable[[dict[str, Any]], None]]:
    yield lambda _result: None


def run(opts: SweepOptions, console: Console, progress: Progress = _no_progress
        ) -> dict[str, int]:
    """Run the sweep of ``opts`` (see the module docstring): its runs, ``summary.csv``,
    ``paired.csv``, the report and the export, printing the tables and a line per outcome on
    ``console``. Returns the runs by status (``total``, ``complete`` (ran now), ``skipped``
    (finished before), ``failed``, ...; empty for ``dry_run``). Bad options are a `ConfigError`
    (or the error of the file concerned) before anything is written; Ctrl-C during the runs is
    `SweepInterrupted`."""
    from hbrl.sweeps import sweep as sw

    exp = sw.load_experiment(opts.experiment, seeds=opts.seeds, episodes=opts.episodes,
                             overrides=list(opts.overrides), grid=list(opts.grid),
                             methods=list(opts.methods) if opts.methods else None)
    folder = opts.out or Path("sweeps") / exp.name
    metrics, baselines = list(opts.metrics) or ["final_reward"], list(opts.baselines)
    sw.check_comparisons(exp, baselines, metrics, opts.align)
    stop_by = sw.parse_deadline(opts.deadline) if opts.deadline is not None else None
    if opts.export_checkpoints and opts.export is None:
        raise ConfigError("--export-checkpoints: goes with --export DIR")
    if stop_by is not None and (opts.ray or opts.ray_address):
        raise ConfigError("--deadline: works with the local executor only (not with --ray)")
    specs = exp.runs()
    if opts.dry_run:
        dry_run(console, exp.name, specs, folder, opts.workers)
        return {}
    if opts.import_from is not None:
        n = sw.import_exported(exp, folder, opts.import_from)
        k = sw.import_checkpoints(exp, folder, opts.import_from)
        console.print(f"imported {n} finished runs from {opts.import_from}"
                      + (f" and {k} unfinished runs (their checkpoints: they resume)" if k else ""))
    if not opts.no_run:
        from hbrl.runtime.resources import check_sweep

        check_sweep(((s.config, s.method) for s in specs), opts.workers)
    t0 = time.perf_counter()
    finished = sum(sw.run_status(folder / "runs" / s.name) == "complete" for s in specs)
    with progress(f"sweep {exp.name}", len(specs), finished) as tick:
        try:
            if opts.no_run:
                counts = {"total": len(specs), "complete": 0, "skipped": finished, "failed": 0,
                          "not_run": len(specs) - finished}
            else:
                counts = sw.run_sweep(exp, folder, workers=opts.workers, use_ray=opts.ray,
                                      ray_address=opts.ray_address,
                                      retry_failed=opts.retry_failed, on_done=tick,
                                      deadline=stop_by)
        except KeyboardInterrupt:
            raise SweepInterrupted(f"sweep interrupted; finished runs are kept in {folder}/runs. "
                                   f"Run the same command again to continue.") from None
    table = sw.aggregate(exp, folder, reference_episodes=opts.reference_episodes)
    console.print(sw.summary_table(exp.name, table, console.width) if table
                  else "no finished runs to aggregate")
    pairs = [row for m in metrics for b in baselines for row in sw.paired(
        exp, folder, b, m, align=opts.align, reference_episodes=opts.reference_episodes)]
    for m in metrics:
        if any(r["metric"] == m for r in pairs):
            console.print(sw.paired_table([r for r in pairs if r["metric"] == m], console.width))
    if pairs:
        sw.write_rows(folder / "paired.csv", pairs)
    for line in _outcome(counts, folder, time.perf_counter() - t0, stop_by is not None):
        console.print(line)
    if opts.report and table:
        from hbrl.results.report import evaluate

        dirs = [folder / "runs" / s.name for s in specs
                if sw.run_status(folder / "runs" / s.name) == "complete"]
        evaluate(dirs, out=folder / "report", episodes=exp.eval_episodes
                 if opts.eval_episodes is None else opts.eval_episodes, report=True,
                 console=console, align=opts.align, reference_episodes=opts.reference_episodes,
                 references=folder / sw.REFERENCES,
                 baseline=next((b for b in baselines if b in exp.methods and len(exp.grid) == 0),
                               None))
    if opts.export is not None:
        files = sw.export(exp, folder, opts.export, paired=bool(pairs), report=opts.report,
                          checkpoints=opts.export_checkpoints)
        console.print(f"exported {len(files)} files to {opts.export}")
    return counts


def _outcome(counts: dict[str, int], folder: Path, wall_s: float, deadline: bool) -> list[str]:
    """The lines that say what the sweep did with its runs."""
    lines = [f"{counts['total']} runs: {counts['complete']} ran, {counts['skipped']} already "
             f"finished, {counts['failed']} failed ({wall_s:.0f} s); summary in "
             f"{folder / 'summary.csv'}"]
    if counts.get("not_run"):
        lines.append(f"--no-run: {counts['not_run']} unfinished runs were left out")
    if counts.get("interrupted") and deadline:
        lines.append(f"--deadline: {counts['interrupted']} runs were checkpointed at the "
                     f"deadline; the same command resumes them")
    if counts.get("deferred"):
        lines.append(f"--deadline: {counts['deferred']} runs were not started (expected to end "
                     f"after the deadline); the same command runs them")
    if counts.get("claimed"):
        lines.append(f"{counts['claimed']} runs were skipped: another sweep process on "
                     f"{folder} is running them")
    if counts["failed"]:
        lines.append("failed runs keep error.txt in their folder; retry with --retry-failed")
    return lines


def dry_run(console: Console, name: str, specs: list[RunSpec], folder: Path, workers: int
            ) -> None:
    """``--dry-run``: every run with its status and, for the unfinished ones, the minutes it is
    expected to take (`hbrl.sweeps.sweep.run_estimates`), and their total; nothing runs."""
    from rich.markup import escape
    from rich.table import Table

    from hbrl.sweeps.sweep import run_estimates, run_status

    estimate = run_estimates(specs, folder / "runs")
    t = Table(title=f"{name}: {len(specs)} runs in {folder}")
    for col in ("run", "method", "seed", "grid point", "status", "min left"):
        t.add_column(col, justify="right" if col == "min left" else "left")
    counts: dict[str, int] = {}
    left, unknown = 0.0, 0
    for s in specs:
        status = run_status(folder / "runs" / s.name)
        counts[status] = counts.get(status, 0) + 1
        point = ", ".join(f"{k}={v}" for k, v in s.overrides.items())
        est = None if status in ("complete", "failed") else estimate(s)
        if est is not None:
            left += est
        elif status not in ("complete", "failed"):
            unknown += 1
        t.add_row(s.name, s.method, str(s.seed), escape(point), status,
                  "" if est is None else f"{est / 60:.0f}")
    console.print(t)
    console.print(", ".join(f"{n} {k}" for k, n in sorted(counts.items())) + " (nothing was run)")
    if left > 0:
        console.print(f"about {left / 3600:.1f} h of runs left, {left / 3600 / workers:.1f} h "
                      f"with {workers} worker(s) (from the median wall time of the finished runs "
                      f"of each method)", soft_wrap=True)
    if unknown:
        console.print(f"{unknown} run(s) not estimated: no finished run of their method yet",
                      soft_wrap=True)
