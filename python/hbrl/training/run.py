"""Phase 2 (paper Algorithm 2): warm-started SAC training, its ablations and baselines.

This module starts, resumes and finishes a run (`train`, with Phase 1 inline) and holds
`load_policy`; the planner-only ``lgcp`` runner is here, the SAC runner of the other methods in
`hbrl.training.runners`. Its neighbours in `hbrl.training`, as SB3 keeps ``sac.py`` apart from
``buffers.py``, ``policies.py``, ``callbacks.py`` and ``save_util.py``: `sac` (the SAC subclass
`HbrlSAC` and its update rules), `policies` (critics, feature extractors), `wrappers` (the
training env `TrainEnv`, wrappers of one job each), `replay` (replay seeding, p_loss, the demo
buffer), `bc` (behaviour cloning), `planner_loop` (the planner in the loop, built once per run),
`schedules`, `train_eval` (evaluation during training) and `callbacks` (metrics, watchdog);
checkpoints are `hbrl.storage.checkpoint`, the methods the records of `hbrl.methods`, and every
run file is named by `hbrl.storage.rundir.RunDir`. Stable-Baselines3's SAC does the learning;
this code only feeds it. See docs/training.md for the choices made here.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.errors import ConfigError, OutputError, TrainDiverged, TrainInterrupted
from hbrl.methods import Method, resolve_method
from hbrl.planners import make_planner
from hbrl.resolve import Resolved, resolve
from hbrl.runtime.machine import machine_info, machine_list
from hbrl.runtime.threads import set_torch_threads, torch_threads_for
from hbrl.storage import buffer as buffer_io
from hbrl.storage.buffer import WarmStartBuffer
from hbrl.storage.checkpoint import (
    check_progress,
    kept_message,
    load_model_blob,
    load_planner_checkpoint,
)
from hbrl.storage.io import atomic_write, read_metrics, write_metrics
from hbrl.storage.rundir import RunDir, sidecar
from hbrl.training.bc import actor_nll, bc_pretrain
from hbrl.training.explore import explore, planner_policy, run_episode
from hbrl.training.policies import policy_class, policy_spec
from hbrl.training.replay import ThinnedReplayBuffer, seed_replay_buffer
from hbrl.training.runners import (
    OnEpisode,
    TrainResult,
    _build,  # noqa: F401 - for callers that build a run's model and env as a run does
    _complete,
    _Evaluations,
    _run_sac,
    _warm_up,  # noqa: F401 - as _build
    planner_loop,
)
from hbrl.training.sac import HbrlSAC, make_model
from hbrl.training.wrappers import TrainEnv

__all__ = [
    "HbrlSAC", "ThinnedReplayBuffer", "TrainDiverged", "TrainEnv", "TrainInterrupted",
    "TrainResult", "actor_nll", "bc_pretrain", "load_policy", "make_model", "planner_loop",
    "resolve_method", "seed_replay_buffer", "train",
]

Policy = Callable[[MultiUAVEnv, NDArray[np.float32]], NDArray[np.float32]]


# -- the run --------------------------------------------------------------------------------------

def _explore_rows(buf: WarmStartBuffer, path: Path | None) -> list[dict[str, Any]]:
    """Phase-1 rows: from the buffer's ``<stem>.metrics.csv`` sidecar if it matches, else
    built from ``episode_rewards`` (other columns NaN)."""
    K_w = len(buf.episode_rewards)
    if path is not None:
        csv_path = sidecar(path, ".metrics.csv")
        if csv_path.is_file():
            try:
                rows = [r for r in read_metrics(csv_path) if r["phase"] == "explore"]
            except ValueError as exc:
                warnings.warn(f"ignoring {csv_path}: {exc}", stacklevel=3)
                rows = []
            if len(rows) == K_w:
                return [{**r, "episode": k + 1, "phase": "explore"} for k, r in enumerate(rows)]
    T = buf.config.env.T
    return [_complete({"episode": k + 1, "phase": "explore", "reward": float(r),
                       "reward_mean": float(r) / T}) for k, r in enumerate(buf.episode_rewards)]


def _resolve(config: Config, seed: int, warm_start: Path | None
             ) -> tuple[Config, Method, WarmStartBuffer | None]:
    """The run's resolved config (K_w, scenario seed), its method's record and its warm-start
    buffer; all input checks happen here, before anything is written."""
    run = resolve(config)  # the method's values of the "auto" fields, written with the run
    config, m = run.config, run.method
    buf = None
    if warm_start is not None and not m.needs_buffer:
        warnings.warn(f"method {m.name!r} uses no warm start; ignoring {warm_start}", stacklevel=3)
    elif warm_start is not None:
        buf = buffer_io.load(warm_start, config)
        config = config.override({"explore": {"K_w": len(buf.episode_rewards)}})
    scenario = config.env.scenario_seed
    if scenario == -1:
        file_scenario = buf.config.env.scenario_seed if buf is not None else -1
        scenario = file_scenario if file_scenario >= 0 else seed
        config = config.override({"env": {"scenario_seed": scenario}})
    elif buf is not None and buf.config.env.scenario_seed not in (-1, scenario):
        warnings.warn(f"{warm_start}: buffer scenario_seed {buf.config.env.scenario_seed} differs "
                      f"from the config's {scenario}", stacklevel=3)
    if m.needs_buffer and config.train.K <= config.explore.K_w:
        raise ConfigError(f"train.K: {config.train.K} total episodes leave no SAC episode after "
                          f"K_w = {config.explore.K_w} warm-start episodes (K includes K_w)")
    return config, m, buf


def train(
    config: Config,
    out: Path,
    *,
    warm_start: Path | None = None,
    seed: int = 0,
    resume: bool = False,
    on_episode: OnEpisode = None,
) -> TrainResult:
    """Run Phase 2 (and Phase 1 inline when a buffer method has no ``warm_start``) into ``out``.

    The method, the total episodes K (including the K_w warm-start episodes), p_loss and every
    other knob are fields of ``config`` (``config.train.method``, ``.K``, ``.p_loss``, ...): the
    config is the one route. ``resume=True`` continues ``out`` from its newest complete checkpoint
    with the run's own ``config.toml`` (``config`` is then ignored). ``on_episode(row)`` is called
    after each episode that runs. With ``train.eval_every`` the deterministic policy is evaluated
    as training goes (`hbrl.training.train_eval`, ``eval.csv``). Ctrl-C writes a checkpoint and raises
    `TrainInterrupted`; a non-finite loss, parameter or belief raises `TrainDiverged` and keeps
    the last good checkpoint.
    """
    rd = RunDir(out)
    if resume:
        return _resume(rd, on_episode)
    if rd.holds_run():
        raise FileExistsError(f"{rd.info_path}: already holds a run; pass resume=True to "
                              "continue it, or choose another output folder")
    config, m, buf = _resolve(config, seed,
                              Path(warm_start) if warm_start is not None else None)
    rd.path.mkdir(parents=True, exist_ok=True)
    rd.write_config(config)
    used = str(Path(warm_start).resolve()) if warm_start is not None and buf is not None else None
    info = {"method": m.name, "seed": seed, "K": config.train.K,
            "K_w": config.explore.K_w if m.needs_buffer else 0, "warm_start": used,
            "machines": [machine_info()]}
    rd.write_info(info, "running")
    return _run(rd, config, m, info, buf, None, on_episode)


def _resume(rd: RunDir, on_episode: OnEpisode) -> TrainResult:
    try:
        config = rd.read_config()
        info = rd.read_info()
    except FileNotFoundError:
        raise FileNotFoundError(f"{rd.path}: no run to resume ({RunDir.CONFIG} or "
                                f"{RunDir.INFO} missing)") from None
    rd.check_record(info, config)
    status = info.get("status")
    # the machines the run has run on, in order, this one added if it moved: SAC's bits follow
    # the CPU (hbrl.runtime.machine)
    here = machine_info()
    machines = machine_list(info.get("machines"))
    moved = bool(machines) and here != machines[-1]
    info = {k: info[k] for k in ("method", "seed", "K", "K_w", "warm_start")}
    info["machines"] = machines + ([here] if moved or not machines else [])
    run = resolve(config)  # its method is run.json's (check_record); its "auto" fields resolved
    config, m = run.config, run.method
    if status == "complete" and (not m.learns or rd.model_path.is_file()):
        return TrainResult(rd.path, m.name, config, rd.read_metrics(), None,
                           "complete")  # nothing left to do
    if m.learns and moved:
        warnings.warn(f"{rd.path}: resumed on another machine ({here['cpu']}, torch "
                      f"{here['torch_cpu']}) than it last ran on ({machines[-1].get('cpu')}, "
                      f"torch {machines[-1].get('torch_cpu')}): it continues correctly, not "
                      f"bit-identically (docs/training.md, \"Reproducibility\")", stacklevel=3)
    buf = None
    if m.needs_buffer:
        src = Path(info["warm_start"]) if info["warm_start"] else rd.buffer_path
        if src.is_file():
            buf = buffer_io.load(src, config)
        elif info["warm_start"]:
            raise FileNotFoundError(f"{src}: the run's warm-start buffer is gone")
    rows = rd.read_metrics() if rd.metrics_path.is_file() else []
    rd.write_info(info, "running")
    return _run(rd, config, m, info, buf, rows, on_episode)


def _run(rd: RunDir, config: Config, m: Method, info: dict[str, Any],
         buf: WarmStartBuffer | None, old_rows: list[dict[str, Any]] | None,
         on_episode: OnEpisode) -> TrainResult:
    """The resolved run (``config`` and its method's record ``m``) from Phase 1 to its end."""
    # deliberate: env steps (Rust pool) and SAC updates alternate in this process, so torch may use
    # every core; a sweep with W workers sets cores // W (docs/training.md, hbrl.runtime.threads)
    set_torch_threads(torch_threads_for(config.train.torch_threads))
    t0 = time.perf_counter()
    stats: dict[str, Any] = {"phase1_s": 0.0}
    try:
        if not m.learns:
            result = _run_lgcp(rd, config, m, info, old_rows or [], on_episode)
        else:
            rows: list[dict[str, Any]] = []
            if m.needs_buffer:
                buf, rows = _phase1(rd, Resolved(config, m), info, buf, on_episode, stats)
            result = _run_sac(rd, config, m, info, buf, rows, old_rows, on_episode, stats)
    except KeyboardInterrupt:
        rd.write_info(info, "interrupted")
        raise TrainInterrupted(
            f"training interrupted; progress is saved in {rd.path}. Resume with: "
            f"hbrl train --out {rd.path} --resume") from None
    except TrainInterrupted:
        rd.write_info(info, "interrupted")
        raise
    except TrainDiverged:
        rd.write_info(info, "diverged")
        raise
    except OutputError as exc:  # a full disk: what was complete before the write stays
        raise OutputError(f"{exc}; {kept_message(rd.path)}") from None
    result.stats["total_s"] = time.perf_counter() - t0
    rd.write_info(info, "complete")
    return result


def _phase1(rd: RunDir, run: Resolved, info: dict[str, Any], buf: WarmStartBuffer | None,
            on_episode: OnEpisode, stats: dict[str, Any]
            ) -> tuple[WarmStartBuffer, list[dict[str, Any]]]:
    """Phase 1 (Algorithm 1) inline, saved in the run, or the given buffer; its metrics rows."""
    if buf is None:
        t1 = time.perf_counter()
        res = explore(run, seed=info["seed"], on_episode=on_episode)
        buf = res.buffer
        buffer_io.save(rd.buffer_path, buf)
        write_metrics(rd.buffer_metrics_path, res.metrics)
        stats["phase1_s"] = time.perf_counter() - t1
        rows = [_complete(r) for r in res.metrics]
    else:
        rows = _explore_rows(buf, Path(info["warm_start"]) if info["warm_start"]
                             else rd.buffer_path)
    if rd.metrics_path.is_file() and not stats.get("phase1_s"):
        return buf, rows  # resuming: the rows on disk stay until the checkpoint is read
    rd.write_metrics(rows)
    return buf, rows


def _run_lgcp(rd: RunDir, config: Config, m: Method, info: dict[str, Any],
              old_rows: list[dict[str, Any]], on_episode: OnEpisode) -> TrainResult:
    """The pure LGCP-PathMI baseline: K planner episodes (``explore.planner``), no learning. The
    episode loop is Phase 1's, so its first K_w episodes equal Phase 1 of a run with the same seed.
    Checkpoint: the env's (and planner's) RNG state at an episode boundary, as JSON."""
    import json

    seed, K = info["seed"], config.train.K
    env = MultiUAVEnv(config.env)
    plan = make_planner(config.explore.planner, config=config.explore, seed=seed)
    policy = planner_policy(plan)
    evals = _Evaluations(rd, config, m, 0)
    ck = rd.checkpoints_dir / "lgcp.json"
    rows: list[dict[str, Any]] = []
    start = 0
    if old_rows and ck.is_file():
        state = load_planner_checkpoint(ck)
        start = state["episodes_done"]
        check_progress(rd.metrics_path, old_rows, 0, start, K, ck)
        rows = old_rows[:start]
        evals.resume(start)
        env.reset(seed=seed)
        env.np_random.bit_generator.state = state["env_rng"]
        if state.get("planner_rng") is not None:
            plan.rng.bit_generator.state = state["planner_rng"]  # type: ignore[attr-defined]  # the random planner has an rng attribute; the Planner base does not
    rd.write_metrics(rows)

    def boundary(done: int) -> str:
        rng = getattr(plan, "rng", None)
        return json.dumps({"episodes_done": done, "env_rng": env.np_random.bit_generator.state,
                           "planner_rng": rng.bit_generator.state if rng is not None else None})

    last = boundary(start)
    try:
        for k in range(start, K):
            res = run_episode(env, policy, episode=k + 1, phase="explore",
                              seed=seed if k == 0 else None, on_reset=plan.reset)
            rows.append(_complete(res.metrics))
            rd.write_metrics(rows)
            evals.after(k + 1, None)
            last = boundary(k + 1)
            if (k + 1) % config.train.checkpoint_every == 0 or k + 1 == K:
                atomic_write(ck, last)
            if on_episode is not None:
                on_episode(res.metrics)
    except KeyboardInterrupt:
        atomic_write(ck, last)
        raise TrainInterrupted(
            f"interrupted after {json.loads(last)['episodes_done']} of {K} episodes; resume with: "
            f"hbrl train --out {rd.path} --resume") from None
    return TrainResult(rd.path, "lgcp", config, rows, None, "complete", {"eval_s": evals.seconds})


# -- using a trained run --------------------------------------------------------------------------

def load_policy(run_dir: Path) -> tuple[Config, Policy | None]:
    """The run's config and its deterministic actor ``policy(env, obs) -> action``, rebuilt from
    our own config and the final model (weights only); ``None`` for planner-only runs."""
    rd = RunDir(run_dir)
    try:
        config = rd.read_config()
    except FileNotFoundError:
        raise FileNotFoundError(f"{rd.config_path}: not a training run (missing)") from None
    if not resolve(config).method.learns:
        return config, None
    path = rd.model_path
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no final model (the run is unfinished; resume it)")
    blob = load_model_blob(path)
    env = MultiUAVEnv(config.env)
    name, kwargs = policy_spec(config.train, env.observation_space)
    policy = policy_class(name)(env.observation_space,  # Box or Dict
                                env.action_space,  # type: ignore[arg-type]  # a Box
                                lambda _: config.train.learning_rate, **kwargs)
    try:
        policy.load_state_dict(blob["policy"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not fit the run's config ({exc})") from None
    policy.set_training_mode(False)

    def act(_env: MultiUAVEnv, obs: Any) -> NDArray[np.float32]:
        action, _ = policy.predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float32)

    return config, act
