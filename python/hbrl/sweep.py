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
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import itertools
import json
import math
import multiprocessing as mp
import os
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from hbrl.config import Config, ConfigError
from hbrl.io import atomic_write

__all__ = ["Experiment", "RunSpec", "aggregate", "export", "load_experiment", "paired", "run_sweep"]

METHOD_NAMES = ("hbrl", "buffer_only", "belief_only", "sac", "bc", "lgcp")


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: a resolved config, a method and a seed."""

    name: str
    method: str
    seed: int
    overrides: dict[str, Any]  #: the grid point, e.g. {"env.L": 5}
    config_toml: str

    @property
    def config(self) -> Config:
        return Config.from_toml(self.config_toml)


@dataclass
class Experiment:
    """A parsed experiment file."""

    name: str
    base: Config
    methods: list[str]
    seeds: list[int]
    grid: dict[str, list[Any]] = field(default_factory=dict)
    episodes: int | None = None
    eval_episodes: int = 5
    path: Path | None = None

    def runs(self) -> list[RunSpec]:
        """Every (grid point, method, seed), in a stable order."""
        keys = list(self.grid)
        points = [dict(zip(keys, vals, strict=True))
                  for vals in itertools.product(*(self.grid[k] for k in keys))] or [{}]
        specs = []
        for point in points:
            nested: dict[str, dict[str, Any]] = {}
            for dotted, value in point.items():
                section, fname = dotted.split(".", 1)
                nested.setdefault(section, {})[fname] = value
            for method in self.methods:
                for seed in self.seeds:
                    values = {k: dict(v) for k, v in nested.items()}
                    values.setdefault("train", {})["method"] = method
                    if self.episodes is not None:
                        values["train"]["K"] = self.episodes
                    cfg = self.base.override(values, f" in {self.path or 'experiment'} grid")
                    if cfg.env.scenario_seed < 0:  # paired seeds: one scenario per seed
                        cfg = cfg.override({"env": {"scenario_seed": seed}})
                    text = cfg.to_toml()
                    digest = hashlib.sha256(f"{text}\nmethod={method}\nseed={seed}".encode())
                    specs.append(RunSpec(f"{method}-{digest.hexdigest()[:10]}", method, seed,
                                         point, text))
        return specs


def parse_override(text: str, option: str = "--set") -> tuple[str, str, Any]:
    """``"env.T=100"`` -> ``("env", "T", 100)``; the value is read as TOML (strings may be bare)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"{option} {text}: expected section.field=value, e.g. env.T=100")
    key, raw = text.split("=", 1)
    section, name = key.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, name, value


def load_experiment(path: str | Path, *, seeds: int | None = None, episodes: int | None = None,
                    overrides: list[str] | None = None, grid: list[str] | None = None,
                    methods: list[str] | None = None) -> Experiment:
    """Read and check an experiment TOML file (errors name the file and field). ``seeds``,
    ``episodes`` and ``overrides`` (``section.field=value``) replace the file's for a run at
    another scale; the runs' hashes change with them, so scales never mix. ``grid``
    (``section.field=[v1, v2]``) replaces or adds one axis of the grid and ``methods`` replaces
    the file's methods: a subset of a grid gives the same run names as the full grid, so its
    runs are reused when the full grid runs later into the same folder."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: experiment file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    known = {"name", "preset", "config", "methods", "seeds", "episodes", "base", "grid",
             "evaluate", "description"}
    for key in data:
        if key not in known:
            raise ConfigError(f"{p}: {key}: unknown experiment field (fields: {sorted(known)})")
    base_file = data.get("config")
    base = Config.load(p.parent / base_file if base_file else None, data.get("preset"))
    base = base.override(data.get("base", {}), f" in {p} [base]")
    extra: dict[str, dict[str, Any]] = {}
    for text in overrides or []:
        section, name, value = parse_override(text)
        extra.setdefault(section, {})[name] = value
    base = base.override(extra, " (--set)")
    for text in grid or []:
        section, name, value = parse_override(text, "--grid")
        data.setdefault("grid", {})[f"{section}.{name}"] = value if isinstance(value, list) \
            else [value]
    if methods:
        data["methods"] = list(methods)
    if seeds is not None:
        data["seeds"] = seeds
    if episodes is not None:
        data["episodes"] = episodes
    methods = data.get("methods", ["hbrl"])
    if not isinstance(methods, list) or not methods:
        raise ConfigError(f"{p}: methods: expected a non-empty list")
    for m in methods:
        if m not in METHOD_NAMES:
            raise ConfigError(f"{p}: methods: unknown method {m!r} (choose from {METHOD_NAMES})")
    seeds = data.get("seeds", [0])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = list(range(seeds))
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and s >= 0 for s in seeds):
        raise ConfigError(f"{p}: seeds: expected a count or a list of integers >= 0")
    grid = data.get("grid", {})
    for key, values in grid.items():
        if "." not in key or key.split(".", 1)[0] not in Config.SECTIONS:
            raise ConfigError(f"{p}: grid.{key}: expected 'section.field' (env, explore, train)")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{p}: grid.{key}: expected a non-empty list of values")
    episodes = data.get("episodes")
    if episodes is not None and (not isinstance(episodes, int) or episodes < 1):
        raise ConfigError(f"{p}: episodes: expected an integer >= 1")
    ev = data.get("evaluate", {})
    exp = Experiment(data.get("name", p.stem), base, list(methods), list(seeds), dict(grid),
                     episodes, int(ev.get("episodes", 5)), p)
    exp.runs()  # validate every grid point now, before anything runs
    return exp


# -- one run ------------------------------------------------------------------------------------

def run_status(run_dir: Path) -> str:
    """``complete``, ``failed``, ``partial`` (has a config: resumable) or ``new``."""
    info = run_dir / "run.json"
    if info.is_file():
        try:
            if json.loads(info.read_text(encoding="utf-8")).get("status") == "complete":
                return "complete"
        except (OSError, json.JSONDecodeError):
            pass
    if (run_dir / "error.txt").is_file():
        return "failed"
    return "partial" if (run_dir / "config.toml").is_file() else "new"


def _set_threads(rust_threads: int, torch_threads: int) -> None:
    os.environ["HBRL_NUM_THREADS"] = str(rust_threads)
    from hbrl import _core

    _core.set_num_threads(rust_threads)
    import torch

    torch.set_num_threads(torch_threads)


def execute_run(spec: RunSpec, run_dir: str, rust_threads: int = 1, pack: bool = False
                ) -> dict[str, Any]:
    """Run one spec into ``run_dir`` (resuming it when it holds an unfinished run). With ``pack``
    (Ray on other machines) the run happens in a temporary folder and its files come back as
    bytes. Returns ``{"name", "status", "error", "files"}``."""
    from hbrl import training

    _set_threads(rust_threads, rust_threads)
    target = Path(tempfile.mkdtemp(prefix="hbrl-run-")) if pack else Path(run_dir)
    result: dict[str, Any] = {"name": spec.name, "status": "complete", "error": "", "files": {}}
    try:
        cfg = spec.config.override({"train": {"torch_threads": rust_threads}})
        resume = (target / "config.toml").is_file() and (target / "run.json").is_file()
        training.train(cfg, target, method=spec.method, seed=spec.seed, resume=resume)
    except (KeyboardInterrupt, training.TrainInterrupted):  # Ctrl-C: checkpointed, resumable
        result["status"] = "interrupted"
    except Exception as exc:  # a failed run is reported, the sweep goes on
        result["status"] = "failed"
        result["error"] = f"{type(exc).__name__}: {exc}"
        atomic_write(target / "error.txt", traceback.format_exc())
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

def _local(specs: list[RunSpec], root: Path, workers: int, on_done: Callable[[dict[str, Any]], None]
           ) -> None:
    cores = os.cpu_count() or 1
    rust_threads = max(1, cores // workers)
    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited torch/rayon thread state
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = {pool.submit(execute_run, s, str(root / s.name), rust_threads): s for s in specs}
        try:
            for fut in cf.as_completed(futures):
                on_done(fut.result())
        except KeyboardInterrupt:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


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


def run_sweep(
    exp: Experiment,
    out: Path,
    *,
    workers: int = 1,
    use_ray: bool = False,
    ray_address: str | None = None,
    retry_failed: bool = False,
    on_done: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run every unfinished run of ``exp`` into ``out/runs``; returns counts by status."""
    root = out / "runs"
    root.mkdir(parents=True, exist_ok=True)
    specs = exp.runs()
    todo, counts = [], {"skipped": 0, "complete": 0, "failed": 0, "interrupted": 0}
    for s in specs:
        d = root / s.name
        status = run_status(d)
        atomic_write(d / "spec.json", json.dumps(
            {"name": s.name, "method": s.method, "seed": s.seed, "overrides": s.overrides,
             "experiment": exp.name}, indent=1, sort_keys=True))
        if status == "complete":
            counts["skipped"] += 1
            continue
        if status == "failed":
            if not retry_failed:
                counts["failed"] += 1
                continue
            (d / "error.txt").unlink()
            for f in ("run.json", "config.toml", "metrics.csv"):
                (d / f).unlink(missing_ok=True)
            shutil.rmtree(d / "checkpoints", ignore_errors=True)
        todo.append(s)

    def done(result: dict[str, Any]) -> None:
        counts[result["status"]] = counts.get(result["status"], 0) + 1
        if on_done is not None:
            on_done(result)

    if todo:
        if use_ray or ray_address:
            _ray(todo, root, workers, ray_address, done)
        else:
            _local(todo, root, workers, done)
    counts["total"] = len(specs)
    return counts


# -- aggregation --------------------------------------------------------------------------------

AGG_METRICS = ("final_reward", "final_service", "final_overlap", "convergence_episode",
               "episodes_to_sac_final", "mean_var", "belief_corr_final", "wall_s_per_episode")


def aggregate(exp: Experiment, out: Path) -> list[dict[str, Any]]:
    """Per (method, grid point): mean and 95% CI over seeds of the paper's metrics, from the
    finished runs' metrics. Also writes ``out/summary.csv`` atomically."""
    from hbrl.io import read_metrics
    from hbrl.report import mean_ci, run_metrics

    root = out / "runs"
    groups: dict[tuple[str, str], list[list[dict[str, Any]]]] = {}
    points: dict[str, dict[str, Any]] = {}
    for s in exp.runs():
        d = root / s.name
        if run_status(d) != "complete":
            continue
        key = json.dumps(s.overrides, sort_keys=True)
        points[key] = s.overrides
        groups.setdefault((key, s.method), []).append(read_metrics(d / "metrics.csv"))
    table = []
    for key in points:
        sac_runs = groups.get((key, "sac"), [])
        sac_final = None
        if sac_runs:
            sac_final = mean_ci([run_metrics(r)["final_reward"] for r in sac_runs]).mean
        for method in exp.methods:
            runs = groups.get((key, method), [])
            if not runs:
                continue
            per = [run_metrics(r, sac_final) for r in runs]
            row: dict[str, Any] = {"method": method, **points[key], "seeds": len(runs)}
            for m in AGG_METRICS:
                stat = mean_ci([p.get(m) for p in per])  # type: ignore[misc]
                row[m] = stat.mean
                row[f"{m}_ci95"] = stat.ci
            table.append(row)
    if table:
        write_rows(out / "summary.csv", table)
    return table


def fmt_stat(mean: float | None, ci: float | None) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    if ci is None:
        return f"{mean:.4g} (n=1)"
    return f"{mean:.4g} ± {ci:.2g}"


def elapsed(t0: float) -> str:
    return f"{time.perf_counter() - t0:.0f} s"


def _paired_stats(diffs: list[float], base: list[float]) -> dict[str, Any]:
    """`report.mean_ci` of the paired differences, the 80%-power MDE
    ``(t_0.975 + t_0.8) * sd / sqrt(n)``, and all three in % of the baseline mean."""
    from hbrl.report import _t_quantile, mean_ci

    stat = mean_ci(diffs)
    n = stat.n
    ci = math.nan if stat.ci is None else stat.ci
    mde = ci * (1.0 + _t_quantile(0.8, n - 1) / _t_quantile(0.975, n - 1)) if n > 1 else math.nan
    bmean = sum(base) / n
    pct = (lambda x: 100.0 * x / abs(bmean)) if bmean else (lambda x: math.nan)
    return {"n": n, "baseline_mean": bmean, "diff": stat.mean, "diff_ci95": ci,
            "rel_pct": pct(stat.mean), "rel_ci95_pct": pct(ci), "mde_pct": pct(mde)}


def check_baseline(exp: Experiment, baseline: str) -> tuple[str | None, Any]:
    """Check a ``paired`` baseline: a method of ``exp`` -> ``(None, None)``; a grid value
    ``section.field=value`` -> ``("section.field", value)``. Errors name the option."""
    if "=" in baseline:
        section, fname, value = parse_override(baseline, "--baseline")
        axis = f"{section}.{fname}"
        if axis not in exp.grid:
            raise ConfigError(f"--baseline {baseline}: {axis} is not a grid axis of {exp.name} "
                              f"(axes: {sorted(exp.grid)})")
        if value not in exp.grid[axis]:
            raise ConfigError(f"--baseline {baseline}: {value!r} is not a value of {axis} "
                              f"(values: {exp.grid[axis]})")
        return axis, value
    if baseline not in exp.methods:
        raise ConfigError(f"--baseline {baseline}: not a method of {exp.name} "
                          f"(methods: {exp.methods}) nor section.field=value")
    return None, None


def paired(exp: Experiment, out: Path, baseline: str, metric: str = "final_reward"
           ) -> list[dict[str, Any]]:
    """Paired comparisons on ``metric`` (same seed = same scenario, hotspot draws and noise).

    ``baseline`` is either a method (``"sac"``): every other method against it at each grid
    point; or a grid value (``"env.overlap_penalty=none"``): every other value of that axis
    against it, for the same method and the same values of the other axes. Each row has the
    per-seed differences' mean, 95% CI, the difference in % of the baseline mean and the minimum
    detectable effect at 80% power, ``(t_0.975 + t_0.8) * sd / sqrt(n)``."""
    from hbrl.io import read_metrics
    from hbrl.report import run_metrics

    axis, axis_value = check_baseline(exp, baseline)
    root = out / "runs"
    values: dict[tuple[str, str, int], float] = {}
    points: dict[str, dict[str, Any]] = {}
    sac: dict[tuple[str, int], float] = {}
    specs = [s for s in exp.runs() if run_status(root / s.name) == "complete"]
    for s in specs:  # the SAC final reward per (point, seed), for episodes_to_sac_final
        if s.method == "sac":
            key = json.dumps(s.overrides, sort_keys=True)
            sac[(key, s.seed)] = run_metrics(read_metrics(root / s.name / "metrics.csv"))[
                "final_reward"]  # type: ignore[assignment]
    for s in specs:
        key = json.dumps(s.overrides, sort_keys=True)
        points[key] = s.overrides
        m = run_metrics(read_metrics(root / s.name / "metrics.csv"), sac.get((key, s.seed)))
        v = m.get(metric)
        if v is not None and math.isfinite(float(v)):
            values[(key, s.method, s.seed)] = float(v)
    rows = []
    for key, point in points.items():
        if axis is None:
            pairs = [(method, key, baseline) for method in exp.methods if method != baseline]
        elif point[axis] == axis_value:
            continue
        else:
            base_key = json.dumps({**point, axis: axis_value}, sort_keys=True)
            pairs = [(method, base_key, method) for method in exp.methods]
        for method, base_key, base_method in pairs:
            diffs, base = [], []
            for seed in exp.seeds:
                a = values.get((key, method, seed))
                b = values.get((base_key, base_method, seed))
                if a is not None and b is not None:
                    diffs.append(a - b)
                    base.append(b)
            if diffs:
                rows.append({"method": method, "baseline": baseline, "metric": metric, **point,
                             **_paired_stats(diffs, base)})
    return rows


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
    copies = []
    for s in exp.runs():
        if run_status(root / s.name) != "complete":
            continue
        parts = [f"{k.split('.', 1)[1]}={v}" for k, v in sorted(s.overrides.items())]
        copies.append((root / s.name / "metrics.csv",
                       "-".join([s.method, *parts, f"seed{s.seed}"]) + ".csv"))
    extra = ["summary.csv"] + (["paired.csv"] if paired else [])
    if report and (out / "report" / "report.md").is_file():
        extra += ["report/report.md",
                  *(str(f.relative_to(out)) for f in sorted((out / "report" / "figures").glob("*.png")))]
    copies += [(out / rel, rel) for rel in extra if (out / rel).is_file()]
    return [atomic_write(dest / rel, src.read_bytes()) for src, rel in copies]
