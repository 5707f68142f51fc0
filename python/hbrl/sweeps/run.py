"""Running a sweep's runs: each run in a worker process of its own (`hbrl.runtime.executor`) or a Ray
task, resumed where it holds an unfinished run, claimed so that two sweep processes on one folder
never run it twice; and the deadline, by which a run starts only if it is expected to end
(`parse_deadline`, `run_estimates`).

A sweep with a deadline (``--deadline 17:30``) starts a run only if it is expected to end before
then (the upper quartile of the wall times of the finished runs of the same method), starts a
shorter one instead where one fits, and at the deadline checkpoints the runs still going
(``interrupted``: the next sweep resumes them) and finishes normally, so its aggregation and
export still run (for batch jobs with a time limit, and sittings of a long sweep). `hbrl.sweeps.sweep`
re-exports the public names.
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

from hbrl.config import ConfigError
from hbrl.storage.io import atomic_write
from hbrl.storage.rundir import RunDir
from hbrl.sweeps.experiment import Experiment, RunSpec

__all__ = ["DEADLINE_QUANTILE", "execute_run", "pack_run", "parse_deadline", "run_estimates",
           "run_status", "run_sweep", "run_wall_s"]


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

    from hbrl.runtime import interrupts
    from hbrl.runtime.threads import set_rust_threads, set_torch_threads
    from hbrl.training import run as training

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
    """One process per run (`hbrl.runtime.executor`): a killed worker fails only its run, and a run
    claimed by another sweep process on the same folder is skipped."""
    from hbrl.runtime.executor import run_local
    from hbrl.runtime.threads import split_for_workers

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


def _key(point: dict[str, Any]) -> str:
    return json.dumps(point, sort_keys=True)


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
    from hbrl.runtime import interrupts
    from hbrl.runtime.executor import INTERRUPT_GRACE_S, claim_run, relay_warnings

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
