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
machines it ran on, `hbrl.machine`, which an import carries over). A sweep
continued on another machine (a fresh checkout has no ``OUT/runs``) first imports the exported runs
(``--import DIR``): every run whose name, so whose config, method and seed, is in the manifest is
recreated from its CSV as a finished run (metrics only: no model or belief) and is not run again.

A sweep with a deadline (``--deadline 17:30``, `parse_deadline`) starts a run only if it is
expected to end before then (`run_estimates`: the upper quartile of the wall times of the
finished runs of the same method), starts a shorter one instead where one fits, and at the
deadline checkpoints the runs still going (``interrupted``: the next sweep resumes them) and
finishes normally, so its aggregation and export still run (for batch jobs with a time limit,
and sittings of a long sweep).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import math
import os
import re
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hbrl.comparison import Baseline, aggregate_rows, paired_rows
from hbrl.config import Config, ConfigError
from hbrl.experiment import Experiment, RunSpec, check_baseline, load_experiment, parse_override
from hbrl.io import (
    OutputError,
    atomic_write,
    exported_config_name,
    exported_eval_name,
    exported_name,
    read_eval,
    read_metrics,
)
from hbrl.machine import machine_list
from hbrl.metric_registry import check_metric
from hbrl.metrics import ALIGNMENTS, fmt_stat
from hbrl.rundir import RunDir
from hbrl.runs import Run, load_run
from hbrl.tables import paired_table, summary_table

__all__ = ["MANIFEST", "Experiment", "RunSpec", "aggregate", "check_baseline", "check_comparisons",
           "check_resume", "export", "finished_runs", "fmt_stat", "import_checkpoints",
           "import_exported", "load_experiment", "pack_run", "paired",
           "paired_table",
           "parse_override", "run_sweep", "summary_table"]


# -- one run ------------------------------------------------------------------------------------

def run_status(run_dir: Path) -> str:
    """``RunDir(run_dir).status()``: ``complete``, ``failed``, ``partial`` or ``new``."""
    return RunDir(run_dir).status()


def execute_run(spec: RunSpec, run_dir: str, rust_threads: int = 1, pack: bool = False,
                files: dict[str, bytes] | None = None) -> dict[str, Any]:
    """Run one spec into ``run_dir`` (resuming it when it holds an unfinished run). With ``pack``
    (Ray, whose nodes share no folder) the run happens in a temporary folder, started from
    ``files`` (the driver's files of an unfinished run, `pack_run`), and its files come back as
    bytes. Ctrl-C, SIGTERM or Ray's cancellation (a `KeyboardInterrupt` in the task) checkpoint
    the run, which reports ``interrupted``. The warnings of the run (a resume on another machine,
    a skipped checkpoint) come back in ``"warnings"`` for the sweep to show. Returns ``{"name",
    "status", "error", "files", "warnings"}``."""
    import warnings

    from hbrl import interrupts, training
    from hbrl.threads import set_rust_threads, set_torch_threads

    set_rust_threads(rust_threads)
    set_torch_threads(rust_threads)
    if pack:  # named after the run and the process: a stray folder says whose it is
        target = Path(tempfile.mkdtemp(prefix=f"hbrl-{spec.name}-{os.getpid()}-"))
        for rel, data in (files or {}).items():
            atomic_write(target / rel, data)
    else:
        target = Path(run_dir)
    result: dict[str, Any] = {"name": spec.name, "status": "complete", "error": "", "files": {},
                              "warnings": []}
    # in a Ray task SIGTERM (a scheduler's, to every process of the job) checkpoints as Ctrl-C
    # and Ray's cancellation do; the worker's own handlers come back after the run
    with interrupts.stop_once() if pack else contextlib.nullcontext(), \
            warnings.catch_warnings(record=True) as seen:
        warnings.filterwarnings("default", category=UserWarning)
        warnings.filterwarnings("default", category=RuntimeWarning)
        try:
            cfg = spec.config.override({"train": {"torch_threads": rust_threads}})
            training.train(cfg, target, seed=spec.seed, resume=RunDir(target).resumable())
        except (KeyboardInterrupt, training.TrainInterrupted):  # checkpointed, resumable
            result["status"] = "interrupted"
        except Exception as exc:  # a failed run is reported, the sweep goes on
            result["status"] = "failed"
            result["error"] = f"{type(exc).__name__}: {exc}"
            with contextlib.suppress(OSError):  # a full disk cannot take error.txt either
                RunDir(target).write_error(traceback.format_exc())
    result["warnings"] = list(dict.fromkeys(
        str(w.message) if issubclass(w.category, UserWarning) else
        f"{w.category.__name__}: {w.message}" for w in seen))
    if pack:
        result["files"] = pack_run(target)
        shutil.rmtree(target, ignore_errors=True)
    return result


#: What of a run folder travels to and from a Ray task: everything but the sweep's own files.
_NOT_PACKED = {".claim", "spec.json"}


def pack_run(run_dir: Path) -> dict[str, bytes]:
    """The files of a run folder as ``{relative path: bytes}`` (none for a run not started)."""
    run_dir = Path(run_dir)
    if not RunDir(run_dir).resumable():
        return {}
    return {str(f.relative_to(run_dir)): f.read_bytes() for f in sorted(run_dir.rglob("*"))
            if f.is_file() and f.name not in _NOT_PACKED}


def _unpack(result: dict[str, Any], run_dir: Path) -> None:
    """Write a Ray task's files into the run folder; its checkpoint folder then holds what the
    task's did (the checkpoints it pruned are removed here too, after the new ones are in)."""
    files = result.get("files", {})
    for rel, data in files.items():
        atomic_write(run_dir / rel, data)
    ck = RunDir(run_dir).checkpoints_dir
    if any(rel.startswith(f"{RunDir.CHECKPOINTS}/") for rel in files) and ck.is_dir():
        for f in ck.iterdir():
            if f.is_file() and f"{RunDir.CHECKPOINTS}/{f.name}" not in files:
                f.unlink(missing_ok=True)


# -- executors ----------------------------------------------------------------------------------

def _local(specs: list[RunSpec], root: Path, workers: int, on_done: Callable[[dict[str, Any]], None],
           deadline: float | None = None, estimate: Callable[[Any], float | None] | None = None
           ) -> None:
    """One process per run (`hbrl.executor`): a killed worker fails only its run, and a run
    claimed by another sweep process on the same folder is skipped."""
    from hbrl.executor import run_local
    from hbrl.threads import split_for_workers

    run_local(specs, root, workers, split_for_workers(workers), execute_run, on_done,
              deadline=deadline, estimate=estimate)


#: The quantile of the finished runs' wall times that a run must fit before a sweep's deadline:
#: the upper quartile, so that most runs that start also finish (a run cut off at the deadline
#: is checkpointed, but its checkpoint stays on the machine that made it).
DEADLINE_QUANTILE = 0.75


def parse_deadline(text: str, now: dt.datetime | None = None) -> float:
    """A deadline as a `time.time` value, from ``HH:MM`` (today, local time), an ISO date and
    time (``2026-12-18T17:30``) or a duration from now (``+90m``, ``+2h``, ``+1h30m``, ``+45s``).
    A time that has passed is a `ConfigError`."""
    now = now or dt.datetime.now().astimezone()
    t = text.strip()
    when: dt.datetime | None = None
    m = re.fullmatch(r"\+(?:(\d+)h)?(?:(\d+)m)?(?:(\d+)s)?", t)
    if m and t != "+":
        h, mi, sec = (int(g) if g else 0 for g in m.groups())
        when = now + dt.timedelta(hours=h, minutes=mi, seconds=sec)
    elif re.fullmatch(r"\d{1,2}:\d{2}", t):
        hh, mm = (int(x) for x in t.split(":"))
        if hh > 23 or mm > 59:
            raise ConfigError(f"--deadline {text}: not a time of day (HH:MM)")
        when = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
    else:
        try:
            when = dt.datetime.fromisoformat(t)
        except ValueError:
            raise ConfigError(f"--deadline {text}: expected HH:MM, an ISO date and time "
                              f"(2026-12-18T17:30) or a duration such as +90m or +1h30m") from None
        if when.tzinfo is None:
            when = when.replace(tzinfo=now.tzinfo)
    if when <= now:
        raise ConfigError(f"--deadline {text}: that time has passed ({when:%Y-%m-%d %H:%M})")
    return when.timestamp()


def run_wall_s(rows: list[dict[str, Any]]) -> float:
    """A run's wall time in seconds: the sum of its episodes' ``wall_s`` (NaN rows left out)."""
    total = 0.0
    for r in rows:
        w = float(r.get("wall_s", math.nan))
        if math.isfinite(w):
            total += w
    return total


def run_estimates(specs: list[RunSpec], root: Path, quantile: float = 0.5
                  ) -> Callable[[RunSpec], float | None]:
    """``estimate(spec)``: the seconds the run is expected to take.

    The ``quantile`` (the median by default, for totals; a sweep's deadline uses
    `DEADLINE_QUANTILE`) of the wall times (`run_wall_s`) of the finished runs of ``specs``
    with the same method and grid point, else of the same method; ``None`` when there are none.
    A started run counts only the share of its ``train.K`` episodes that its metrics.csv does not
    hold yet. Each call looks again at which runs are finished, so the runs a sweep finishes
    refine its estimates (a finished run's wall time is read once)."""
    walls: dict[str, float] = {}  # run name -> wall time of a finished run

    def finished() -> list[tuple[RunSpec, float]]:
        out = []
        for s in specs:
            if s.name not in walls and RunDir(root / s.name).status() == "complete":
                try:
                    walls[s.name] = run_wall_s(RunDir(root / s.name).read_metrics())
                except (OSError, ValueError):
                    continue
            if s.name in walls:
                out.append((s, walls[s.name]))
        return out

    def estimate(spec: RunSpec) -> float | None:
        done_runs = finished()
        point = [w for s, w in done_runs
                 if s.method == spec.method and _key(s.overrides) == _key(spec.overrides)]
        same = point or [w for s, w in done_runs if s.method == spec.method]
        if not same:
            return None
        full = float(np.quantile(same, quantile))
        rd = RunDir(root / spec.name)
        done = 0
        if rd.metrics_path.is_file():
            try:
                done = len(rd.read_metrics())
            except (OSError, ValueError):
                done = 0
        k = spec.config.train.K
        return full * max(0.0, 1.0 - done / k) if k > 0 else full

    return estimate


def _ray(specs: list[RunSpec], root: Path, workers: int, address: str | None,
         on_done: Callable[[dict[str, Any]], None]) -> None:
    """Each run a Ray task (1 CPU, one thread) that runs in a temporary folder of its node,
    started from the driver's files of the run (an unfinished run resumes from its checkpoint),
    its files coming back to ``root``. As on the local pool: a run claimed by another sweep
    process is skipped; a task whose worker dies (killed, out of memory) fails its run only
    (Ray does not retry it: ``max_retries=0``); Ctrl-C or SIGTERM to the sweep cancel the tasks
    (a `KeyboardInterrupt` in each), which checkpoint and report ``interrupted``, their files
    come back, and `KeyboardInterrupt` is raised here."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray: the ray package is not installed (pip install 'hbrl[ray]')") \
            from None
    from hbrl import interrupts
    from hbrl.executor import INTERRUPT_GRACE_S, claim_run, relay_warnings

    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, ignore_reinit_error=True,
                     log_to_driver=False)
        started = True
    remote = ray.remote(num_cpus=1, max_retries=0)(execute_run)
    pending: dict[Any, RunSpec] = {}
    claims: dict[str, Any] = {}

    def finish(ref: Any, stopping: bool = False) -> None:
        spec = pending.pop(ref)
        try:
            result = ray.get(ref)
        except ray.exceptions.TaskCancelledError:  # cancelled before it started
            result = {"name": spec.name, "status": "interrupted", "error": ""}
        except ray.exceptions.RayError as exc:  # its worker died: this run only
            why = (str(exc).strip().splitlines() or [type(exc).__name__])[-1][:300]
            result = {"name": spec.name, "status": "interrupted" if stopping else "failed",
                      "error": f"Ray worker died ({type(exc).__name__}: {why})"}
            if not stopping:
                RunDir(root / spec.name).write_error(result["error"] + "\n")
        _unpack(result, root / spec.name)
        claim = claims.pop(spec.name, None)
        if claim is not None:
            claim.release()
        relay_warnings(result)
        on_done(result)

    try:
        with interrupts.forward_sigterm(list):  # SIGTERM: KeyboardInterrupt here, then cancel
            try:
                for s in specs:
                    claim = claim_run(root / s.name)
                    if claim is None:
                        on_done({"name": s.name, "status": "claimed",
                                 "error": "another sweep process is running it"})
                        continue
                    if RunDir(root / s.name).status() == "complete":
                        claim.release()
                        on_done({"name": s.name, "status": "skipped", "error": ""})
                        continue
                    claims[s.name] = claim
                    pending[remote.remote(s, str(root / s.name), 1, True,
                                          pack_run(root / s.name))] = s
                while pending:
                    done, _ = ray.wait(list(pending), num_returns=1)
                    for ref in done:
                        finish(ref)
            except KeyboardInterrupt:
                for ref in pending:
                    ray.cancel(ref)  # a KeyboardInterrupt in the task: it checkpoints
                grace_end = time.monotonic() + INTERRUPT_GRACE_S
                while pending and time.monotonic() < grace_end:
                    with contextlib.suppress(KeyboardInterrupt):  # a second signal waits too
                        done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                        for ref in done:
                            finish(ref, stopping=True)
                for ref, spec in list(pending.items()):
                    ray.cancel(ref, force=True)
                    pending.pop(ref)
                    on_done({"name": spec.name, "status": "interrupted", "error": ""})
                raise
    finally:
        for claim in claims.values():
            claim.release()
        if started:
            ray.shutdown()


def _spec_record(exp: Experiment, s: RunSpec) -> dict[str, Any]:
    """What ``spec.json`` says of a run: its name, method, seed, grid point and experiment."""
    return {"name": s.name, "method": s.method, "seed": s.seed, "overrides": s.overrides,
            "experiment": exp.name}


def run_sweep(
    exp: Experiment,
    out: Path,
    *,
    workers: int = 1,
    use_ray: bool = False,
    ray_address: str | None = None,
    retry_failed: bool = False,
    on_done: Callable[[dict[str, Any]], None] | None = None,
    deadline: float | None = None,
) -> dict[str, Any]:
    """Run every unfinished run of ``exp`` into ``out/runs``; returns counts by status. With a
    ``deadline`` (a `time.time` value, local executor only) runs that would end after it are
    ``deferred`` and the runs still going at it are checkpointed (``interrupted``)."""
    if deadline is not None and (use_ray or ray_address):
        raise ConfigError("--deadline: works with the local executor only (not with --ray)")
    root = out / "runs"
    root.mkdir(parents=True, exist_ok=True)
    specs = exp.runs()
    todo, counts = [], {"skipped": 0, "complete": 0, "failed": 0, "interrupted": 0,
                        "deferred": 0}
    for s in specs:
        rd = RunDir(root / s.name)
        status = rd.status()
        rd.write_spec(_spec_record(exp, s))
        if status == "complete":
            counts["skipped"] += 1
            continue
        if status == "failed":
            if not retry_failed:
                counts["failed"] += 1
                continue
            rd.clear_failure()
        todo.append(s)

    # Seed by seed: every method of seed k is queued before any run of seed k+1, so a sweep
    # stopped part-way leaves complete pairs (stable: the file's method order within a seed).
    todo.sort(key=lambda s: s.seed)

    def done(result: dict[str, Any]) -> None:
        counts[result["status"]] = counts.get(result["status"], 0) + 1
        if on_done is not None:
            on_done(result)

    if todo:
        if use_ray or ray_address:
            _ray(todo, root, workers, ray_address, done)
        else:
            _local(todo, root, workers, done, deadline,
                   run_estimates(specs, root, DEADLINE_QUANTILE) if deadline is not None
                   else None)
    counts["total"] = len(specs)
    return counts


# -- aggregation --------------------------------------------------------------------------------

#: The file in the sweep folder that caches the random and oracle planners' references.
REFERENCES = "references.json"


def _key(point: dict[str, Any]) -> str:
    return json.dumps(point, sort_keys=True)


def finished_runs(exp: Experiment, out: Path, reference_episodes: int = 0) -> list[Run]:
    """The complete runs of ``exp`` in ``out/runs`` as run records (`hbrl.runs.load_run`, each
    at its grid point of ``exp``), in the experiment's order; with ``reference_episodes`` also
    each run's random and oracle references for the normalised score
    (`hbrl.evaluation.reference_rewards`: once per env config and seed, cached in
    ``out/references.json``)."""
    root = out / "runs"
    done = [load_run(root / s.name, point=s.overrides) for s in exp.runs()
            if RunDir(root / s.name).status() == "complete"]
    if reference_episodes and done:
        from hbrl.evaluation import reference_rewards

        refs = reference_rewards(done, out / REFERENCES, reference_episodes)
        for r in done:
            r.reference = refs.get(r.path)
    return done


def aggregate(exp: Experiment, out: Path, *, reference_episodes: int = 0
              ) -> list[dict[str, Any]]:
    """Per (method, grid point): mean and 95% CI over seeds of the metrics of
    `hbrl.metric_registry.SUMMARY`, from the finished runs (`hbrl.comparison.aggregate_rows`).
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
    (`hbrl.comparison.paired_rows` over the finished runs, seed by seed in the experiment's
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
    metric of `hbrl.metric_registry.COMPARABLE`, ``align`` one of `hbrl.metrics.ALIGNMENTS`,
    each of ``baselines`` a method or a grid value of ``exp`` (`hbrl.experiment.check_baseline`,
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


def export(exp: Experiment, out: Path, dest: Path, *, paired: bool = False,
           report: bool = False, checkpoints: bool = False) -> list[Path]:
    """Copy every finished run's per-episode ``metrics.csv`` to ``dest`` under a readable name,
    ``<method>[-<field>=<value>...]-seed<k>.csv`` (grid fields without their section), plus
    ``out/summary.csv``; with ``paired``, ``out/paired.csv``; with ``report``, the report's
    ``report.md`` and figures. With ``checkpoints``, also every unfinished run's last complete
    checkpoint, with what a resume needs (`EXPORTED_CHECKPOINTS`), so that `import_checkpoints`
    continues it on another machine. Returns the files written."""
    root = out / "runs"
    copies: list[tuple[Path | bytes, str]] = []
    drop: list[str] = []
    body = _read_body(Path(dest)) if (Path(dest) / MANIFEST).is_file() else {}
    manifest = _check_runs(Path(dest), body["runs"]) if body else {}
    carried = _check_carried(Path(dest), body.get("checkpoints", {})) if body else {}
    for s in exp.runs():
        rd = RunDir(root / s.name)
        csv = exported_name(s.method, s.overrides, s.seed)
        folder = f"{EXPORTED_CHECKPOINTS}/{csv[:-len('.csv')]}"
        status = rd.status()
        if status != "complete":
            if checkpoints and status == "partial":
                found = _resume_files(rd, s)
                prev = carried.get(folder, {})
                if found is not None and (prev.get("run") != s.name
                                          or prev.get("episodes", -1) < found[1]):
                    files, kept, machines = found
                    drop.append(folder)
                    copies += [(src, f"{folder}/{rel}") for src, rel in files]
                    carried[folder] = {"run": s.name, "method": s.method, "seed": s.seed,
                                       "overrides": s.overrides, "episodes": kept,
                                       **({"machines": machines} if machines else {})}
            continue
        if folder in carried:  # finished since: its checkpoint has done its job
            drop.append(folder)
            del carried[folder]
        copies.append((rd.metrics_path, csv))
        if rd.eval_path.is_file():  # the evaluation during training, beside it (SPEC section 9)
            copies.append((rd.eval_path, exported_eval_name(csv)))
        if rd.config_path.is_file():  # the config the run ran with, resolved
            copies.append((rd.config_path, exported_config_name(csv)))
        entry = {"run": s.name, "method": s.method, "seed": s.seed, "overrides": s.overrides}
        machines = _machines(rd, manifest.get(csv, {}))
        manifest[csv] = {**entry, "machines": machines} if machines else entry
    extra = ["summary.csv"] + (["paired.csv"] if paired else [])
    if report and (out / "report" / "report.md").is_file():
        extra += ["report/report.md",
                  *(str(f.relative_to(out)) for f in sorted((out / "report" / "figures").glob("*.png")))]
    copies += [(out / rel, rel) for rel in extra if (out / rel).is_file()]
    new_body: dict[str, Any] = {"experiment": exp.name, "runs": dict(sorted(manifest.items()))}
    if carried:
        new_body["checkpoints"] = dict(sorted(carried.items()))
    copies.append(((json.dumps(new_body, indent=1, sort_keys=True) + "\n").encode(), MANIFEST))
    return _replace_folder(dest, copies, drop)


#: The folder of an export that holds the unfinished runs it carries (``--export-checkpoints``):
#: one folder per run, named as its CSV will be (``checkpoints/<method>[-...]-seed<k>/``),
#: holding ``config.toml``, ``run.json``, ``metrics.csv`` (``eval.csv``), the Phase-1 buffer of
#: a method that uses one, and the run's newest complete checkpoint (``checkpoints/step*.pt``
#: and its ``.replay.npz``, or ``lgcp.json``), each as the run has it. The manifest lists them
#: under ``checkpoints`` (not ``runs``: they are not results), each with the episodes a resume
#: keeps.
EXPORTED_CHECKPOINTS = "checkpoints"


def _resume_files(rd: RunDir, spec: RunSpec
                  ) -> tuple[list[tuple[Path | bytes, str]], int, list[dict[str, Any]]] | None:
    """What a resume of the unfinished run ``rd`` needs, as ``(files, episodes kept, machines)``
    (files as ``(source, name in the run folder)``); ``None`` when it has no complete checkpoint
    (a run stopped in Phase 1 or before its first checkpoint: nothing worth carrying)."""
    from hbrl.checkpoint import REPLAY_SUFFIX, episodes_covered, newest_complete
    from hbrl.methods import get_method

    if not (rd.config_path.is_file() and rd.metrics_path.is_file()):
        return None
    try:
        info = rd.read_info()
        m = get_method(str(info.get("method")))
    except (OSError, ValueError, ConfigError):
        return None
    ck = RunDir.CHECKPOINTS
    files: list[tuple[Path | bytes, str]] = [(rd.config_path, RunDir.CONFIG),
                                             (rd.metrics_path, RunDir.METRICS)]
    if rd.eval_path.is_file():
        files.append((rd.eval_path, RunDir.EVAL))
    if not m.learns:
        done = episodes_covered(rd.checkpoints_dir)
        if done is None:
            return None
        files.append((rd.checkpoints_dir / "lgcp.json", f"{ck}/lgcp.json"))
        kept = done
    else:
        found = newest_complete(rd.checkpoints_dir)
        if found is None:
            return None
        pt, state = found
        files += [(pt, f"{ck}/{pt.name}"),
                  (pt.parent / f"{pt.stem}{REPLAY_SUFFIX}", f"{ck}/{pt.stem}{REPLAY_SUFFIX}")]
        if m.needs_buffer:  # its Phase-1 buffer: the run's own, or the warm start it was given
            src = Path(info["warm_start"]) if info.get("warm_start") else rd.buffer_path
            if not src.is_file():
                return None
            files.append((src, RunDir.BUFFER))
            sidecar_csv = src.with_name(src.stem + ".metrics.csv")
            if sidecar_csv.is_file():
                files.append((sidecar_csv, rd.buffer_metrics_path.name))
        kept = int(info.get("K_w") or 0) + int(state["episodes_done"])
    machines = machine_list(info.get("machines"))
    record = {k: info.get(k) for k in ("method", "seed", "K", "K_w")}
    record.update(warm_start=None, machines=machines, status="interrupted",
                  hbrl_version=info.get("hbrl_version"))
    files.append(((json.dumps(record, indent=2) + "\n").encode(), RunDir.INFO))
    return files, kept, machines


#: The export's manifest: which run (name = digest of config, method and seed) each CSV is.
MANIFEST = "runs.json"


def _read_body(folder: Path) -> dict[str, Any]:
    """An export's manifest as JSON: an object with ``runs`` (errors name the file)."""
    path = folder / MANIFEST
    try:
        body = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(body, dict) or "runs" not in body:
            raise ValueError("expected an object with runs")
    except FileNotFoundError:
        raise OutputError(f"{path}: not found (an export from `hbrl sweep --export` writes "
                          f"it; older exports have none)") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise OutputError(f"{path}: not a sweep manifest ({exc})") from None
    return body


def _plain_name(name: str) -> bool:
    """A file or folder name of the export itself (no folder, no way out of it)."""
    return bool(name) and "/" not in name and "\\" not in name and name not in (".", "..") \
        and name.isprintable()


def _check_runs(folder: Path, runs: Any) -> dict[str, dict[str, Any]]:
    """The manifest's ``runs``: ``{csv name: {"run", "method", "seed", "overrides", ...}}``."""
    if not isinstance(runs, dict) or not all(
            isinstance(k, str) and _plain_name(k) and k.endswith(".csv") and isinstance(v, dict)
            and isinstance(v.get("run"), str) for k, v in runs.items()):
        raise OutputError(f"{folder / MANIFEST}: not a sweep manifest (runs: expected "
                          f"{{csv: {{run: name, ...}}}})")
    return runs


def _check_carried(folder: Path, carried: Any) -> dict[str, dict[str, Any]]:
    """The manifest's ``checkpoints``: ``{"checkpoints/<name>": {"run", ..., "episodes"}}``."""
    prefix = f"{EXPORTED_CHECKPOINTS}/"
    if not isinstance(carried, dict) or not all(
            isinstance(k, str) and k.startswith(prefix) and _plain_name(k[len(prefix):])
            and isinstance(v, dict) and isinstance(v.get("run"), str)
            and isinstance(v.get("episodes"), int) and not isinstance(v["episodes"], bool)
            and v["episodes"] >= 0 for k, v in carried.items()):
        raise OutputError(f"{folder / MANIFEST}: not a sweep manifest (checkpoints: expected "
                          f"{{checkpoints/<name>: {{run: name, episodes: n, ...}}}})")
    return carried


def _read_manifest(folder: Path) -> dict[str, dict[str, Any]]:
    """``{csv name: {"run", "method", "seed", "overrides"}}`` of an export (errors name the file)."""
    return _check_runs(folder, _read_body(folder)["runs"])


def imported_config(spec: RunSpec) -> Config:
    """The config an imported run is given: the one its training wrote (`hbrl.training` without
    a warm-start file): the method's values of the ``"auto"`` fields and, for scenario seed -1,
    the run's seed. So the report groups imported and trained runs of one method together."""
    cfg = spec.config.resolved()
    if cfg.env.scenario_seed == -1:
        cfg = cfg.override({"env": {"scenario_seed": spec.seed}})
    return cfg


def import_exported(exp: Experiment, out: Path, src: Path) -> int:
    """Recreate in ``out/runs`` the finished runs of ``exp`` that the export ``src`` holds, matched
    by run name (so by config, method and seed: an export of another hbrl version whose configs
    differ matches nothing, which is an error: the sweep would run them all again). Each gets
    its config, its metrics CSV and a ``run.json`` saying ``complete`` and ``imported_from``; runs
    already complete here are left alone. Returns how many were imported. A listed CSV that is
    missing or unreadable, or an exported config that is not the run's, is an error naming it.
    The unfinished runs an export carries are `import_checkpoints`'s."""
    body = _read_body(Path(src))
    manifest = _check_runs(Path(src), body["runs"])
    carried = _check_carried(Path(src), body.get("checkpoints", {}))
    by_run = {e["run"]: csv for csv, e in manifest.items()}
    specs = exp.runs()
    names = {s.name for s in specs}
    if (manifest or carried) and not (by_run.keys() | {e["run"] for e in carried.values()}) \
            & names:
        listed = len(manifest) + len(carried)
        raise OutputError(
            f"{Path(src) / MANIFEST}: none of its {listed} runs is a run of this "
            f"experiment as configured now (other configs: another preset, --set, --episodes or "
            f"hbrl version); nothing to import. Continue with the options and version that "
            f"made it, or drop --import to run everything")
    n = 0
    for s in specs:
        rd = RunDir(out / "runs" / s.name)
        if s.name not in by_run or rd.status() == "complete":
            continue
        csv = Path(src) / by_run[s.name]
        evals = csv.with_name(exported_eval_name(csv.name))
        eval_data = None
        for path, check in ((csv, read_metrics), (evals, read_eval)):
            if path is evals and not evals.is_file():
                continue  # a run exported without evaluation rows
            try:
                check(path)  # checks the files before anything is written
                data_of = path.read_bytes()
            except (OSError, ValueError) as exc:
                raise OutputError(f"{path}: cannot import "
                                  f"({getattr(exc, 'strerror', None) or exc})") from None
            if path is csv:
                data = data_of
            else:
                eval_data = data_of
        ran = csv.with_name(exported_config_name(csv.name))  # the config it ran with, if exported
        config = _run_config(ran, s).to_toml() if ran.is_file() else imported_config(s).to_toml()
        rd.path.mkdir(parents=True, exist_ok=True)
        atomic_write(rd.config_path, config)
        atomic_write(rd.metrics_path, data)  # the exported bytes, unchanged
        if eval_data is not None:
            atomic_write(rd.eval_path, eval_data)
        rd.write_spec(_spec_record(exp, s))
        info: dict[str, Any] = {"method": s.method, "seed": s.seed, "imported_from": str(csv)}
        machines = machine_list(manifest[by_run[s.name]].get("machines"))
        rd.write_info({**info, "machines": machines} if machines else info, "complete")
        n += 1
    return n


def _run_config(path: Path, spec: RunSpec) -> Config:
    """The config an exported run ran with, read from ``path`` and checked to be the run's
    (`imported_config`; its torch threads, which a sweep sets for its workers, may differ)."""
    try:
        cfg = Config.from_toml(path.read_text(encoding="utf-8"), str(path))
    except (OSError, UnicodeDecodeError) as exc:
        raise OutputError(f"{path}: cannot import ({getattr(exc, 'strerror', None) or exc})") \
            from None
    except ConfigError as exc:
        raise OutputError(f"{path}: cannot import ({exc})") from None
    got, want = cfg.to_dict(), imported_config(spec).to_dict()
    for d in (got, want):
        d["train"].pop("torch_threads", None)
    if got != want:
        diff = sorted(f"{sec}.{k}" for sec in want if isinstance(want[sec], dict)
                      for k in set(want[sec]) | set(got.get(sec, {}))
                      if want[sec].get(k) != got.get(sec, {}).get(k))
        raise OutputError(f"{path}: not the config of run {spec.name} (differs in "
                          f"{', '.join(diff[:5]) or 'its preset'}); cannot import")
    return cfg


def import_checkpoints(exp: Experiment, out: Path, src: Path) -> int:
    """Recreate in ``out/runs`` the unfinished runs of ``exp`` whose last complete checkpoint the
    export ``src`` carries (``--export-checkpoints``, `EXPORTED_CHECKPOINTS`), so that the sweep
    resumes them instead of starting them again. A run is imported where it is not complete here
    and does not already hold a checkpoint at least as far along (its checkpoints are replaced
    then). Every file is checked first, the checkpoint resumed into the run's own model once
    (`check_resume`), so that a damaged or foreign one is an error naming it (nothing written),
    not a run that fails later. Its ``run.json`` keeps the machines the run ran on, so the
    resume here adds this one and says that it continues on another machine. Returns how many
    were imported."""
    from hbrl.executor import claim_run

    body = _read_body(Path(src))
    carried = _check_carried(Path(src), body.get("checkpoints", {}))
    specs = {s.name: s for s in exp.runs()}
    n = 0
    for folder, entry in sorted(carried.items()):
        s = specs.get(entry["run"])
        if s is None:
            continue
        rd = RunDir(out / "runs" / s.name)
        if rd.status() in ("complete", "failed"):
            continue
        here = _kept_here(rd, s) if rd.status() == "partial" else None
        if here is not None and here >= entry["episodes"]:
            continue
        files = _checked_resume_files(Path(src) / folder, s, entry)
        claim = claim_run(rd.path)
        if claim is None:  # another sweep process runs it here
            continue
        with claim:
            shutil.rmtree(rd.checkpoints_dir, ignore_errors=True)
            for stale in (rd.eval_path, rd.error_path, rd.model_path):
                stale.unlink(missing_ok=True)
            for rel, data in files.items():
                if rel != RunDir.INFO:
                    atomic_write(rd.path / rel, data)
            rd.write_spec(_spec_record(exp, s))
            atomic_write(rd.info_path, files[RunDir.INFO])  # last: the run is whole now
        n += 1
    return n


def _kept_here(rd: RunDir, spec: RunSpec) -> int | None:
    """The episodes the newest complete checkpoint of an unfinished run here keeps."""
    from hbrl.checkpoint import episodes_covered
    from hbrl.methods import get_method

    done = episodes_covered(rd.checkpoints_dir)
    if done is None:
        return None
    m = get_method(spec.method)
    return done + (spec.config.resolved().explore.K_w if m.needs_buffer and m.learns else 0)


def _checked_resume_files(folder: Path, spec: RunSpec, entry: dict[str, Any]
                          ) -> dict[str, bytes]:
    """The files of an exported unfinished run (`_resume_files`), read and checked: its config
    is the run's, its metrics cover the checkpoint, its buffer fits, its checkpoint is complete
    and resumes into the run's model. ``{name in the run folder: bytes}``; `OutputError` or a
    `hbrl.filecheck.FileCheckError` naming the file otherwise."""
    from hbrl import buffer as buffer_io
    from hbrl.checkpoint import REPLAY_SUFFIX, checkpoint_files
    from hbrl.filecheck import FileCheckError
    from hbrl.methods import get_method

    def read(rel: str) -> bytes:
        try:
            return (folder / rel).read_bytes()
        except OSError as exc:
            raise OutputError(f"{folder / rel}: cannot import ({exc.strerror or exc})") from None

    files: dict[str, bytes] = {}
    cfg = _run_config(folder / RunDir.CONFIG, spec)
    files[RunDir.CONFIG] = read(RunDir.CONFIG)
    info_path = folder / RunDir.INFO
    try:
        info = json.loads(read(RunDir.INFO).decode("utf-8"))
        if not isinstance(info, dict) or info.get("method") != spec.method \
                or info.get("seed") != spec.seed:
            raise ValueError(f"not the record of run {spec.name} ({spec.method}, seed "
                             f"{spec.seed})")
    except (ValueError, RecursionError) as exc:
        raise OutputError(f"{info_path}: cannot import ({exc})") from None
    m = get_method(spec.method)
    K_w = cfg.explore.K_w if m.needs_buffer and m.learns else 0
    try:
        rows = read_metrics(folder / RunDir.METRICS)
        if (folder / RunDir.EVAL).is_file():
            read_eval(folder / RunDir.EVAL)
            files[RunDir.EVAL] = read(RunDir.EVAL)
    except (OSError, ValueError) as exc:
        raise OutputError(f"cannot import ({getattr(exc, 'strerror', None) or exc})") from None
    if len(rows) < entry["episodes"] or [r["episode"] for r in rows[:entry["episodes"]]] != \
            list(range(1, entry["episodes"] + 1)):
        raise OutputError(f"{folder / RunDir.METRICS}: does not hold the {entry['episodes']} "
                          f"episodes its checkpoint covers; cannot import")
    files[RunDir.METRICS] = read(RunDir.METRICS)
    ck = folder / RunDir.CHECKPOINTS
    if not m.learns:
        lgcp = ck / "lgcp.json"
        try:
            state = json.loads(read(f"{RunDir.CHECKPOINTS}/lgcp.json").decode("utf-8"))
            if not isinstance(state, dict) or state.get("episodes_done") != entry["episodes"] \
                    or not isinstance(state.get("env_rng"), dict):
                raise ValueError(f"not a checkpoint of {entry['episodes']} planner episodes")
            _generator_state_ok(state["env_rng"])
            if state.get("planner_rng") is not None:
                _generator_state_ok(state["planner_rng"])
        except (ValueError, RecursionError, TypeError, KeyError, OverflowError) as exc:
            raise OutputError(f"{lgcp}: cannot import ({exc})") from None
        files[f"{RunDir.CHECKPOINTS}/lgcp.json"] = read(f"{RunDir.CHECKPOINTS}/lgcp.json")
    else:
        pts = checkpoint_files(ck)
        if len(pts) != 1:
            raise OutputError(f"{ck}: cannot import (expected one checkpoint, found "
                              f"{len(pts)})")
        buf = None
        if m.needs_buffer:
            try:
                buf = buffer_io.load(folder / RunDir.BUFFER, cfg)
            except FileCheckError as exc:
                raise OutputError(f"cannot import ({exc})") from None
            files[RunDir.BUFFER] = read(RunDir.BUFFER)
            side = RunDir(folder).buffer_metrics_path
            if side.is_file():
                files[side.name] = read(side.name)
        done = check_resume(cfg, pts[0], buf, spec.seed)
        if K_w + done != entry["episodes"]:
            raise OutputError(f"{pts[0]}: holds {K_w + done} episodes, its manifest says "
                              f"{entry['episodes']}; cannot import")
        files[f"{RunDir.CHECKPOINTS}/{pts[0].name}"] = read(f"{RunDir.CHECKPOINTS}/{pts[0].name}")
        replay = f"{RunDir.CHECKPOINTS}/{pts[0].stem}{REPLAY_SUFFIX}"
        files[replay] = read(replay)
    record = {k: info.get(k) for k in ("method", "seed", "K", "K_w")}
    record.update(warm_start=None, machines=machine_list(info.get("machines")),
                  imported_from=str(folder), status="interrupted",
                  hbrl_version=info.get("hbrl_version"))
    files[RunDir.INFO] = (json.dumps(record, indent=2) + "\n").encode()
    return files


def _generator_state_ok(state: Any) -> None:
    np.random.PCG64().state = state


def check_resume(config: Config, pt: Path, buf: Any, seed: int) -> int:
    """Resume the checkpoint ``pt`` into a model and env built from the run's ``config`` (and its
    Phase-1 buffer ``buf``), as training would, without training: every check of
    `hbrl.checkpoint.restore_checkpoint` runs. Returns the SAC episodes it holds;
    `hbrl.filecheck.FileCheckError` naming the file otherwise."""
    from hbrl import training
    from hbrl.checkpoint import load_checkpoint, restore_checkpoint
    from hbrl.methods import get_method

    checkpoint = load_checkpoint(pt)
    m = get_method(config.train.method)
    import torch as th

    with tempfile.TemporaryDirectory(prefix="hbrl-check-") as tmp:
        # restoring sets NumPy's global generator and torch's: this process's come back
        rng, torch_rng = np.random.get_state(), th.get_rng_state()  # noqa: NPY002
        try:
            env, model = training._build(RunDir(tmp), config, m, buf, seed)
            restore_checkpoint(model, env, checkpoint, str(pt.parent))
        finally:
            np.random.set_state(rng)  # noqa: NPY002
            th.set_rng_state(torch_rng)
    return int(checkpoint[1]["episodes_done"])


def _machines(rd: RunDir, entry: dict[str, Any]) -> list[dict[str, Any]]:
    """The machines a run ran on (`hbrl.machine`): its ``run.json``'s, else those of its entry
    in an earlier export's manifest (runs made before the record was kept have none)."""
    try:
        machines = rd.read_info().get("machines")
    except (OSError, ValueError):
        machines = None
    return machine_list(machines) or machine_list(entry.get("machines"))


def _replace_folder(dest: Path, copies: list[tuple[Path | bytes, str]],
                    drop: list[str] | tuple[str, ...] = ()) -> list[Path]:
    """Write ``copies`` (source, relative name) into ``dest`` as one change: the new export is
    built beside ``dest`` (the previous files less those under ``drop``, then the new ones) and
    swapped in by renames, so a failure (a full disk, say) leaves the previous export whole and
    no partial folder behind."""
    dest = Path(dest)
    parent = dest.parent if str(dest.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        raise OutputError(f"{dest}: cannot write here ({exc.strerror or exc})") from None
    try:
        if dest.is_dir():
            shutil.copytree(dest, tmp, dirs_exist_ok=True)
        for rel in drop:  # a carried checkpoint replaced or no longer needed
            gone = tmp / rel
            if gone.is_dir():
                shutil.rmtree(gone)
            else:
                gone.unlink(missing_ok=True)
            if gone.parent != tmp and gone.parent.is_dir() and not any(gone.parent.iterdir()):
                gone.parent.rmdir()  # the last carried checkpoint gone: no empty folder left
        for src, rel in copies:
            atomic_write(tmp / rel, src if isinstance(src, bytes) else src.read_bytes())
        old = parent / f".{dest.name}.old-{os.getpid()}"
        had = dest.exists()
        if had:
            os.replace(dest, old)
        try:
            os.replace(tmp, dest)
        except OSError:
            if had:
                os.replace(old, dest)  # put the previous export back
            raise
        shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OutputError):
            raise
        raise OutputError(f"{dest}: cannot write the export ({exc.strerror or exc})") from None
    return [dest / rel for _, rel in copies]
