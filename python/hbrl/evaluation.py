"""Runs for `hbrl evaluate`: loading them, labelling them, and their policy and planner rollouts.

A run is a run directory written by `hbrl.training.train` (read through `hbrl.rundir.RunDir`) or
one metrics CSV of an exported results folder (``<method>[-<field>=<value>...]-seed<k>.csv``, as
`hbrl.sweep.export` writes them): its training metrics only, it cannot be evaluated. Every trained
policy runs deterministically on the same fresh episode seeds as the pure LGCP planner (PathMI) on
the same scenario (`evaluate_policies`; a planner-only run flies its own planner), and the random and oracle planners give each seed's
references for the normalised score (`reference_rewards`), cached in a JSON file.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hbrl.config import Config, ConfigError
from hbrl.io import (
    atomic_write,
    exported_eval_name,
    is_exported_run,
    parse_exported_name,
    read_eval,
    read_metrics,
)
from hbrl.methods import METHOD_ORDER, METHODS
from hbrl.metrics import FINAL_WINDOW
from hbrl.render import Snapshot
from hbrl.rundir import RunDir

__all__ = ["EvalResult", "ReportError", "Run", "assign_labels", "evaluate_policies", "load_run",
           "load_runs", "method_rank", "reference_rewards"]

GIF_DPI = 72
GIF_FRAMES = 10  #: about this many frames per animation (plus the last state), whatever T is
#: Config fields that never make two runs of one method different variants.
_NOT_VARIANT = {"env.scenario_seed", "env.backend", "env.solver", "train.method",
                "train.torch_threads", "train.checkpoint_every", "preset"}
#: An exported run's file name: ``<method>[-<field>=<value>...]-seed<k>.csv``.


class ReportError(ValueError):
    """A missing, empty or foreign run directory, or an unusable option; the message names it."""


@dataclass
class Run:
    """One loaded run: a run directory, or one CSV of an exported results folder (``config`` is
    None: its variant fields come from its file name and it is not evaluated)."""

    path: Path
    method: str
    seed: int
    status: str
    K: int
    K_w: int
    config: Config | None
    rows: list[dict[str, Any]]
    label: str = ""
    info: dict[str, Any] = field(default_factory=dict)
    fields: dict[str, str] = field(default_factory=dict)  #: what may make it a variant
    name: str = ""  #: how reports name it (relative to the report's folder)
    #: the evaluation during training (``eval.csv``, or the export's ``<stem>.eval.csv``): the
    #: deterministic policy's returns as training went; empty when the run kept none
    eval_rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def scenario_seed(self) -> int:
        """The scenario the run trained on: ``env.scenario_seed``, or the run's seed if that is -1
        (training seeds its first reset with the run's seed) or unknown."""
        s = -1 if self.config is None else self.config.env.scenario_seed
        return s if s >= 0 else self.seed


def load_run(path: str | Path) -> Run:
    """Load and check one run directory (``config.toml``, ``metrics.csv``, optional ``run.json``);
    raise `ReportError` naming it if it is missing, foreign or empty."""
    rd = RunDir(path)
    p = rd.path
    if not p.exists():
        raise ReportError(f"{p}: run directory not found")
    if not p.is_dir():
        raise ReportError(f"{p}: not a directory (expected an hbrl run directory)")
    missing = [f.name for f in (rd.config_path, rd.metrics_path) if not f.is_file()]
    if len(missing) == 2:
        raise ReportError(f"{p}: not an hbrl run directory (no {rd.CONFIG}, no {rd.METRICS})")
    if missing:
        raise ReportError(f"{p}: incomplete run directory ({missing[0]} is missing)")
    try:
        cfg = rd.read_config()
    except (ConfigError, OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{rd.config_path}: {exc}") from None
    rows = _read_rows(rd.metrics_path)
    info: dict[str, Any] = {}
    if rd.info_path.is_file():
        try:
            info = rd.read_info()
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ReportError(str(exc) if str(rd.info_path) in str(exc)
                              else f"{rd.info_path}: not valid JSON ({exc})") from None
    method = info.get("method", cfg.train.method)
    if method not in METHODS:
        raise ReportError(f"{rd.info_path}: unknown method {method!r}")
    seed = info.get("seed", cfg.env.scenario_seed if cfg.env.scenario_seed >= 0 else 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ReportError(f"{rd.info_path}: seed must be an integer, got {seed!r}")
    status = str(info.get("status", "unknown"))
    return Run(p, method, seed, status, int(info.get("K", cfg.train.K)),
               int(info.get("K_w", cfg.explore.K_w)), cfg, rows, info=info,
               fields=_flat_config(cfg), eval_rows=_read_eval(rd.eval_path))


def _read_rows(path: Path) -> list[dict[str, Any]]:
    try:
        rows = read_metrics(path)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ReportError(str(exc) if str(path) in str(exc) else f"{path}: {exc}") from None
    if not rows:
        raise ReportError(f"{path}: no episodes (empty run)")
    return rows


def _read_eval(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    try:
        return read_eval(path)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ReportError(str(exc) if str(path) in str(exc) else f"{path}: {exc}") from None


def load_exported(path: Path) -> Run:
    """One CSV of an exported results folder (see the module docstring) as a `Run` without a
    config: method, grid fields and seed from its name; K its episodes, K_w its Phase-1 ones."""
    parsed = parse_exported_name(path.name)
    if parsed is None or parsed[0] not in METHODS:
        raise ReportError(f"{path}: not an exported run (expected <method>[-<field>=<value>...]"
                          "-seed<k>.csv)")
    method, fields, seed = parsed
    rows = _read_rows(path)
    n_explore = sum(r["phase"] == "explore" for r in rows)
    return Run(path, method, seed, "complete", len(rows), n_explore, None, rows, fields=fields,
               eval_rows=_read_eval(path.with_name(exported_eval_name(path.name))))


def load_runs(paths: Sequence[str | Path]) -> list[Run]:
    """Every run of ``paths``: run directories, and exported results folders (a folder without
    a run's config whose ``*-seed<k>.csv`` files are runs). The same run twice counts once."""
    loaded: list[Run] = []
    seen: set[Path] = set()
    for p in map(Path, paths):
        rd = RunDir(p)
        exported = sorted(f for f in p.glob("*-seed*.csv") if is_exported_run(f.name)) \
            if p.is_dir() and not rd.config_path.exists() and not rd.metrics_path.exists() else []
        for r in [load_exported(f) for f in exported] if exported else [load_run(p)]:
            key = r.path.resolve()
            if key not in seen:
                seen.add(key)
                loaded.append(r)
    return loaded


def _flat_config(cfg: Config) -> dict[str, str]:
    out = {}
    for sec, values in cfg.to_dict().items():
        if isinstance(values, dict):
            for k, v in values.items():
                if f"{sec}.{k}" not in _NOT_VARIANT:
                    out[f"{sec}.{k}"] = json.dumps(v).strip('"')
    return out


def assign_labels(runs: list[Run]) -> None:
    """Label = method, plus the fields in which runs of that method differ (variants of an
    ablation, e.g. ``hbrl [K_w=20]``): config fields of run directories, the name's grid fields
    of exported runs."""
    for method in {r.method for r in runs}:
        group = [r for r in runs if r.method == method]
        keys = sorted({k for r in group for k in r.fields})
        varying = [k for k in keys if len({r.fields.get(k) for r in group}) > 1]
        planner_only = method in METHODS and not METHODS[method].learns
        for r in group:
            parts = [f"{k.split('.', 1)[-1]}={r.fields.get(k, '?')}" for k in varying]
            planner = r.fields.get("explore.planner")
            if planner_only and "explore.planner" not in varying and planner not in (
                    None, "pathmi", "auto"):  # a planner-only run names a planner not PathMI
                parts.append(f"planner={planner}")
            r.label = method + (f" [{', '.join(parts)}]" if parts else "")


def method_rank(label: str) -> tuple[int, str]:
    """Sort key of a label: the method's place in `hbrl.methods.METHOD_ORDER`, then the label."""
    m = label.split(" ", 1)[0]
    return (METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER), label)


# -- rollouts ---------------------------------------------------------------------------------------

@dataclass
class EvalResult:
    """The evaluation episodes of one policy: metrics rows, end-of-episode snapshots by episode
    index, and the frames of the first episode's animation (when asked for)."""

    rows: list[dict[str, Any]]
    snapshots: dict[int, Snapshot] = field(default_factory=dict)
    frames: list[NDArray[np.uint8]] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        """Means over the episodes: ``eval_reward``, ``eval_belief_corr``, ``eval_mean_var``,
        ``eval_coverage``, ``eval_wall_s``."""
        keys = ("reward", "belief_corr", "mean_var", "coverage", "wall_s")
        return {f"eval_{k}": float(np.mean([r[k] for r in self.rows])) for k in keys}


def _rust_ok() -> bool:
    try:
        from hbrl import _core  # noqa: F401
    except ImportError:
        return False
    return True


def eval_env_config(run: Run, notes: list[str]) -> Any:
    """The run's env config on its own scenario (NumPy belief, with a note, without the core)."""
    assert run.config is not None
    env = run.config.env.replace(scenario_seed=run.scenario_seed)
    if env.backend == "rust" and not _rust_ok():
        msg = "the Rust core hbrl._core is not importable: evaluating with backend = 'numpy'"
        if msg not in notes:
            notes.append(msg)
        env = env.replace(backend="numpy")
    return env


def rollouts(env_cfg: Any, policy: Callable[..., Any], on_reset: Callable[..., Any] | None,
             seeds: Sequence[int], snap_at: Sequence[int], gif: bool) -> EvalResult:
    """One episode per seed of ``policy(env, obs)`` (``on_reset`` after each reset); snapshots at
    the episode indices ``snap_at``; with ``gif``, frames of the first episode about every
    ``T / GIF_FRAMES`` steps (their drawing time is not part of the episode's ``wall_s``)."""
    from hbrl.env import MultiUAVEnv
    from hbrl.explore import run_episode
    from hbrl.render import render_frame

    env = MultiUAVEnv(env_cfg)
    out = EvalResult([])
    every = max(1, env_cfg.T // GIF_FRAMES)
    for i, s in enumerate(seeds):
        act = policy
        trail: list[NDArray[np.float64]] = []
        drawing = [0.0]  # seconds spent drawing frames
        if gif and i == 0:
            def act(e: Any, obs: Any, _trail: list = trail, _d: list = drawing) -> Any:
                _trail.append(np.array(e.positions))
                if e.t % every == 0:
                    t0 = time.perf_counter()
                    out.frames.append(render_frame(e, _trails(_trail), dpi=GIF_DPI))
                    _d[0] += time.perf_counter() - t0
                return policy(e, obs)

        res = run_episode(env, act, episode=i + 1, phase="eval", seed=s, record=True,
                          on_reset=on_reset)
        res.metrics["wall_s"] -= drawing[0]
        out.rows.append(res.metrics)
        if gif and i == 0:
            assert res.positions is not None  # record=True keeps them
            out.frames.append(render_frame(env, _trails(list(res.positions)), dpi=GIF_DPI))
        if i in snap_at:
            out.snapshots[i] = Snapshot.of(env, res.positions)
    return out


def _trails(history: list[NDArray[np.float64]]) -> list[NDArray[np.float64]]:
    h = np.asarray(history)  # (steps, N, 2)
    return [h[:, j, :] for j in range(h.shape[1])]


def _planner(name: str = "pathmi", run: Run | None = None
             ) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """``(policy, on_reset)`` of a planner: PathMI (the report's baseline), or a run's own."""
    from hbrl.planners import make_planner

    if run is not None and run.config is not None:
        plan = make_planner(name, config=run.config.explore, seed=run.seed)
    else:
        plan = make_planner(name)
    return (lambda env, _obs: plan.act(env)), plan.reset


def _load_policy(run: Run) -> Callable[..., Any] | None:
    if not METHODS[run.method].learns:
        return None
    try:
        from hbrl.training import load_policy
    except ImportError as exc:
        raise ReportError(f"{run.name or run.path}: cannot load the trained policy "
                          f"(hbrl.training is not available: {exc})") from exc
    try:
        _cfg, policy = load_policy(run.path)
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        raise ReportError(f"{run.name or run.path}: cannot load the trained policy ({exc})") \
            from exc
    return policy


@dataclass
class Evaluations:
    """Every run's evaluation (by path) and the PathMI baseline of each scenario config."""

    runs: dict[Path, EvalResult] = field(default_factory=dict)
    baseline: dict[str, EvalResult] = field(default_factory=dict)  #: by env config (JSON)
    baseline_of: dict[Path, str] = field(default_factory=dict)  #: run path -> its baseline key


def evaluate_policies(groups: dict[str, list[Run]], eval_seeds: Sequence[int], *,
                      snap_at: Sequence[int], gif_label: str | None,
                      notes: list[str]) -> Evaluations:
    """Each run's policy (a planner-only run: its own planner) and PathMI on the same ``eval_seeds``
    and scenario. Runs without a config
    (exported CSVs) and unfinished runs whose policy cannot be loaded are listed in ``notes``;
    a complete run whose policy cannot be loaded is a `ReportError`. ``gif_label``: the group
    whose first run records the animation (None: none)."""
    ev = Evaluations()
    for lab, runs in groups.items():
        for j, r in enumerate(runs):
            if r.config is None:
                notes.append(f"{r.name}: not evaluated (an exported metrics file has no model)")
                continue
            env_cfg = eval_env_config(r, notes)
            key = json.dumps(env_cfg.to_dict(), sort_keys=True)
            ev.baseline_of[r.path] = key
            want_gif = lab == gif_label and j == 0
            try:
                policy = _load_policy(r)
            except ReportError as exc:
                if r.status == "complete":
                    raise
                notes.append(f"{r.name}: not evaluated ({exc})")
                continue
            if policy is None:  # a planner-only run: its policy is its own planner
                planner = r.config.planner
                if planner == "pathmi":  # the report's baseline: flown once per scenario
                    if key not in ev.baseline or (want_gif and not ev.baseline[key].frames):
                        act, reset = _planner()
                        ev.baseline[key] = rollouts(env_cfg, act, reset, eval_seeds, snap_at,
                                                    want_gif)
                    ev.runs[r.path] = ev.baseline[key]
                else:
                    act, reset = _planner(planner, r)
                    ev.runs[r.path] = rollouts(env_cfg, act, reset, eval_seeds,
                                               snap_at if j == 0 else [], want_gif)
                continue
            ev.runs[r.path] = rollouts(env_cfg, policy, None, eval_seeds,
                                       snap_at if j == 0 else [], want_gif)
            if key not in ev.baseline:
                act, reset = _planner()
                ev.baseline[key] = rollouts(env_cfg, act, reset, eval_seeds, snap_at, False)
    return ev


# -- references of the normalised score ------------------------------------------------------------

def _reference_key(env_cfg: Any, seed: int, episodes: int) -> str:
    text = f"{json.dumps(env_cfg.to_dict(), sort_keys=True)}\nseed={seed}\nepisodes={episodes}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def reference_rewards(runs: Sequence[Run], cache: Path | None = None,
                      episodes: int = FINAL_WINDOW) -> dict[Path, dict[str, float]]:
    """``{"random": R_random, "oracle": R_oracle}`` per run path: the mean episode return of the
    random and the oracle planner over ``episodes`` episodes on the run's seed and scenario
    (`hbrl.oracle.reference_rewards`), run once per (env config, seed) and kept in the JSON file
    ``cache`` (read first, written atomically when it gained entries). Runs without a config get
    none; so does every run when `hbrl.oracle` is not importable (an empty dict)."""
    try:
        from hbrl.oracle import reference_rewards as planner_references
    except ImportError:
        return {}
    known: dict[str, dict[str, float]] = {}
    if cache is not None and cache.is_file():
        try:
            known = json.loads(cache.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            known = {}  # a damaged cache is rebuilt
    n_known = len(known)
    out: dict[Path, dict[str, float]] = {}
    for r in runs:
        if r.config is None:
            continue
        env_cfg = r.config.env.replace(scenario_seed=r.scenario_seed)
        key = _reference_key(env_cfg, r.seed, episodes)
        if key not in known:
            known[key] = planner_references(env_cfg, r.seed, episodes)
        out[r.path] = known[key]
    if cache is not None and len(known) > n_known:
        atomic_write(cache, json.dumps(known, indent=1, sort_keys=True) + "\n")
    return out
