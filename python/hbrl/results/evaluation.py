"""Rollouts for `hbrl evaluate`: every run's policy and the reference planners on fresh episodes.

The runs are `hbrl.results.runs.Run` records (loaded by `hbrl.results.runs.load_runs`; their names are
re-exported here). Every trained policy runs deterministically on the same fresh episode seeds as
the pure LGCP planner (PathMI) on the same scenario (`evaluate_policies`; a planner-only run flies
its own planner; an exported run has no policy and is not evaluated), and the random and oracle
planners give each seed's references for the normalised score (`reference_rewards`), cached in a
JSON file.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hbrl import resolve
from hbrl.envs.render import Snapshot
from hbrl.errors import ConfigError, ReportError
from hbrl.methods import METHODS
from hbrl.results.metrics import FINAL_WINDOW
from hbrl.results.runs import Run, assign_labels, load_exported, load_run, load_runs, method_rank
from hbrl.storage.io import atomic_write, json_loads

__all__ = ["EvalResult", "ReportError", "Run", "assign_labels", "evaluate_policies",
           "load_exported", "load_run", "load_runs", "method_rank", "reference_rewards",
           "with_overrides"]

GIF_DPI = 72
GIF_FRAMES = 10  #: about this many frames per animation (plus the last state), whatever T is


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
    from hbrl.envs.env import MultiUAVEnv
    from hbrl.envs.render import render_frame
    from hbrl.training.explore import run_episode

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
        from hbrl.training.run import load_policy
    except ImportError as exc:
        raise ReportError(f"{run.name or run.path}: cannot load the trained policy "
                          f"(hbrl.training.run is not available: {exc})") from exc
    try:
        _cfg, policy = load_policy(run.path)
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        raise ReportError(f"{run.name or run.path}: cannot load the trained policy ({exc})") \
            from exc
    return policy


def with_overrides(runs: Sequence[Run], overrides: Mapping[str, Mapping[str, Any]]) -> None:
    """Change the env and explore fields ``overrides`` (``hbrl evaluate --set``) in each run's
    config, in place, for its evaluation only (the run's files are not touched). A change of what
    a policy observes or does (the agents, the observation mode or its width) is a `ReportError`
    naming the field."""
    from hbrl.envs.observation import flat_width, map_shape

    if not overrides:
        return

    def shape(cfg: Any) -> tuple[Any, ...]:
        env = cfg.env
        return (env.N, env.observation,
                map_shape(env) if env.observation == "map" else flat_width(env))

    fields = ", ".join(f"{s}.{k}" for s, sub in overrides.items() for k in sub)
    for r in runs:
        if r.config is None:
            continue
        try:
            new = r.config.override({k: dict(v) for k, v in overrides.items()}, " (--set)")
            resolve.check(new)
        except ConfigError as exc:
            raise ReportError(str(exc)) from None
        if shape(new) != shape(r.config):
            raise ReportError(f"--set {fields}: changes what {r.name or r.path}'s policy observes "
                              "or does (its agents, observation mode or width)")
        r.config = new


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
            if r.config is None or not r.has_policy:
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
                planner = resolve.planner(r.config)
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
    (`hbrl.planners.oracle.reference_rewards`), run once per (env config, seed) and kept in the JSON file
    ``cache`` (read first, written atomically when it gained entries). Runs without a config get
    none; so does every run when `hbrl.planners.oracle` is not importable (an empty dict)."""
    try:
        from hbrl.planners.oracle import reference_rewards as planner_references
    except ImportError:
        return {}
    known: dict[str, dict[str, float]] = {}
    if cache is not None and cache.is_file():
        try:
            known = json_loads(cache.read_text(encoding="utf-8"))
        except (OSError, ValueError):  # broken JSON, bytes that are not UTF-8, nested too deep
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
