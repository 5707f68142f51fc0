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

import datetime as dt
import json
import math
import os
import re
import shutil
import tempfile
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
           "export", "finished_runs", "fmt_stat", "import_exported", "load_experiment", "paired",
           "paired_table",
           "parse_override", "run_sweep", "summary_table"]


# -- one run ------------------------------------------------------------------------------------

def run_status(run_dir: Path) -> str:
    """``RunDir(run_dir).status()``: ``complete``, ``failed``, ``partial`` or ``new``."""
    return RunDir(run_dir).status()


def execute_run(spec: RunSpec, run_dir: str, rust_threads: int = 1, pack: bool = False
                ) -> dict[str, Any]:
    """Run one spec into ``run_dir`` (resuming it when it holds an unfinished run). With ``pack``
    (Ray on other machines) the run happens in a temporary folder and its files come back as
    bytes. Returns ``{"name", "status", "error", "files"}``."""
    from hbrl import training
    from hbrl.threads import set_rust_threads, set_torch_threads

    set_rust_threads(rust_threads)
    set_torch_threads(rust_threads)
    target = Path(tempfile.mkdtemp(prefix="hbrl-run-")) if pack else Path(run_dir)
    result: dict[str, Any] = {"name": spec.name, "status": "complete", "error": "", "files": {}}
    try:
        cfg = spec.config.override({"train": {"torch_threads": rust_threads}})
        training.train(cfg, target, seed=spec.seed, resume=RunDir(target).resumable())
    except (KeyboardInterrupt, training.TrainInterrupted):  # Ctrl-C: checkpointed, resumable
        result["status"] = "interrupted"
    except Exception as exc:  # a failed run is reported, the sweep goes on
        result["status"] = "failed"
        result["error"] = f"{type(exc).__name__}: {exc}"
        RunDir(target).write_error(traceback.format_exc())
    if pack:
        for f in sorted(target.rglob("*")):
            if f.is_file() and f.stat().st_size < 64 * 2**20:
                result["files"][str(f.relative_to(target))] = f.read_bytes()
        shutil.rmtree(target, ignore_errors=True)
    return result


def _unpack(result: dict[str, Any], run_dir: Path) -> None:
    for rel, data in result.get("files", {}).items():
        atomic_write(run_dir / rel, data)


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
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray: the ray package is not installed (pip install 'hbrl[ray]')") \
            from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, ignore_reinit_error=True,
                     log_to_driver=False)
        started = True
    remote = ray.remote(num_cpus=1)(execute_run)
    try:
        pending = {remote.remote(s, str(root / s.name), 1, True): s for s in specs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                spec = pending.pop(ref)
                result = ray.get(ref)
                _unpack(result, root / spec.name)
                on_done(result)
    finally:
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
           report: bool = False) -> list[Path]:
    """Copy every finished run's per-episode ``metrics.csv`` to ``dest`` under a readable name,
    ``<method>[-<field>=<value>...]-seed<k>.csv`` (grid fields without their section), plus
    ``out/summary.csv``; with ``paired``, ``out/paired.csv``; with ``report``, the report's
    ``report.md`` and figures. Returns the files written."""
    root = out / "runs"
    copies: list[tuple[Path | bytes, str]] = []
    manifest = _read_manifest(Path(dest)) if (Path(dest) / MANIFEST).is_file() else {}
    for s in exp.runs():
        rd = RunDir(root / s.name)
        if rd.status() != "complete":
            continue
        csv = exported_name(s.method, s.overrides, s.seed)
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
    body = {"experiment": exp.name, "runs": dict(sorted(manifest.items()))}
    copies.append(((json.dumps(body, indent=1, sort_keys=True) + "\n").encode(), MANIFEST))
    return _replace_folder(dest, copies)


#: The export's manifest: which run (name = digest of config, method and seed) each CSV is.
MANIFEST = "runs.json"


def _read_manifest(folder: Path) -> dict[str, dict[str, Any]]:
    """``{csv name: {"run", "method", "seed", "overrides"}}`` of an export (errors name the file)."""
    path = folder / MANIFEST
    try:
        runs = json.loads(path.read_text(encoding="utf-8"))["runs"]
        if not isinstance(runs, dict) or not all(
                isinstance(v, dict) and isinstance(v.get("run"), str) for v in runs.values()):
            raise ValueError("runs: expected {csv: {run: name, ...}}")
    except FileNotFoundError:
        raise OutputError(f"{path}: not found (an export from `hbrl sweep --export` writes "
                          f"it; older exports have none)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise OutputError(f"{path}: not a sweep manifest ({exc})") from None
    return runs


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
    missing or unreadable is an error naming it."""
    manifest = _read_manifest(Path(src))
    by_run = {e["run"]: csv for csv, e in manifest.items()}
    specs = exp.runs()
    if manifest and not by_run.keys() & {s.name for s in specs}:
        raise OutputError(
            f"{Path(src) / MANIFEST}: none of its {len(manifest)} runs is a run of this "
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
        rd.path.mkdir(parents=True, exist_ok=True)
        ran = csv.with_name(exported_config_name(csv.name))  # the config it ran with, if exported
        atomic_write(rd.config_path, ran.read_bytes() if ran.is_file()
                     else imported_config(s).to_toml())
        atomic_write(rd.metrics_path, data)  # the exported bytes, unchanged
        if eval_data is not None:
            atomic_write(rd.eval_path, eval_data)
        rd.write_spec(_spec_record(exp, s))
        info: dict[str, Any] = {"method": s.method, "seed": s.seed, "imported_from": str(csv)}
        machines = machine_list(manifest[by_run[s.name]].get("machines"))
        rd.write_info({**info, "machines": machines} if machines else info, "complete")
        n += 1
    return n


def _machines(rd: RunDir, entry: dict[str, Any]) -> list[dict[str, Any]]:
    """The machines a run ran on (`hbrl.machine`): its ``run.json``'s, else those of its entry
    in an earlier export's manifest (runs made before the record was kept have none)."""
    try:
        machines = rd.read_info().get("machines")
    except (OSError, ValueError):
        machines = None
    return machine_list(machines) or machine_list(entry.get("machines"))


def _replace_folder(dest: Path, copies: list[tuple[Path | bytes, str]]) -> list[Path]:
    """Write ``copies`` (source, relative name) into ``dest`` as one change: the new export is
    built beside ``dest`` (the previous files, then the new ones) and swapped in by renames, so
    a failure (a full disk, say) leaves the previous export whole and no partial folder behind."""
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
