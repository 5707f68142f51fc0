"""Phase 2 (paper Algorithm 2): warm-started SAC training, its ablations and baselines.

This module holds the runners (`train`, with Phase 1 inline, the SAC runner and the planner-only
``lgcp`` runner) and `load_policy`. Its neighbours, as SB3 keeps ``sac.py`` apart from
``buffers.py``, ``policies.py``, ``callbacks.py`` and ``save_util.py``: `hbrl.sac` (the SAC
subclass `HbrlSAC` and its update rules), `hbrl.policies` (critics, feature extractors),
`hbrl.wrappers` (the training env `TrainEnv`, wrappers of one job each), `hbrl.replay` (replay
seeding, p_loss, the demo buffer), `hbrl.bc` (behaviour cloning), `hbrl.planner_loop` (the planner
in the loop, built once here), `hbrl.schedules`, `hbrl.train_eval` (evaluation during training),
`hbrl.checkpoint`, `hbrl.callbacks` (metrics, watchdog); the methods are the records of
`hbrl.methods`, and every run file is named by `hbrl.rundir.RunDir`. Stable-Baselines3's SAC does
the learning; this code only feeds it. See docs/training.md for the choices made here.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import DummyVecEnv

from hbrl import buffer as buffer_io
from hbrl.bc import actor_nll, bc_pretrain
from hbrl.buffer import WarmStartBuffer
from hbrl.callbacks import EpisodeMetrics, Watchdog
from hbrl.checkpoint import (
    check_progress,
    kept_message,
    latest_checkpoint,
    load_model_blob,
    load_planner_checkpoint,
    restore_checkpoint,
    save_checkpoint,
    save_model,
)
from hbrl.config import Config
from hbrl.env import MultiUAVEnv
from hbrl.errors import ConfigError, OutputError, TrainDiverged, TrainInterrupted
from hbrl.explore import explore, planner_policy, run_episode
from hbrl.io import METRIC_COLUMNS, atomic_write, read_metrics, write_metrics
from hbrl.machine import machine_info, machine_list
from hbrl.methods import Method, resolve_method
from hbrl.planner_loop import PlannerInLoop
from hbrl.planners import make_planner
from hbrl.policies import policy_class, policy_spec
from hbrl.replay import ThinnedReplayBuffer, seed_replay_buffer
from hbrl.resolve import Resolved, resolve
from hbrl.resolve import planner as resolved_planner
from hbrl.rundir import RunDir, sidecar
from hbrl.sac import HbrlSAC, make_model, stage
from hbrl.schedules import demo_ratio_schedule, roll_in_schedule
from hbrl.threads import set_torch_threads, torch_threads_for
from hbrl.train_eval import Evaluator, eval_points
from hbrl.wrappers import TrainEnv

__all__ = [
    "HbrlSAC", "ThinnedReplayBuffer", "TrainDiverged", "TrainEnv", "TrainInterrupted",
    "TrainResult", "actor_nll", "bc_pretrain", "load_policy", "make_model", "planner_loop",
    "resolve_method", "seed_replay_buffer", "train",
]

Policy = Callable[[MultiUAVEnv, NDArray[np.float32]], NDArray[np.float32]]
OnEpisode = Callable[[dict[str, Any]], None] | None


# -- the run --------------------------------------------------------------------------------------

@dataclass
class TrainResult:
    """A finished run: its folder, resolved config, metrics rows (explore then train) and model."""

    out: Path
    method: str
    config: Config
    metrics: list[dict[str, Any]]
    model: HbrlSAC | None = None
    status: str = "complete"
    #: seconds: ``phase1_s``, ``bc_s``, ``env_s`` (env + belief steps of Phase 2), ``update_s``
    #: (SAC updates, offline ones included), ``total_s``; counts ``n_updates``, ``seeded``
    #: (demonstrations), ``kept`` and ``offered`` (SAC transitions through the p_loss thinning),
    #: ``planner_steps`` (steps the planner flew); ``warmup``: the warm-up stages in order
    stats: dict[str, Any] = field(default_factory=dict)
    bc_nll: list[float] = field(default_factory=list)


def _phase_seed(seed: int, phase: int) -> int:
    """Distinct, reproducible env seed for a phase (Phase 1 uses ``seed`` itself)."""
    return int(np.random.SeedSequence([seed, phase]).generate_state(1)[0])


def _complete(row: dict[str, Any]) -> dict[str, Any]:
    """The row with every metrics column (NaN where it has none)."""
    return {**dict.fromkeys(METRIC_COLUMNS, math.nan), **row}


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
    as training goes (`hbrl.train_eval`, ``eval.csv``). Ctrl-C writes a checkpoint and raises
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
    # the CPU (hbrl.machine)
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
    # every core; a sweep with W workers sets cores // W (docs/training.md, hbrl.threads)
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


def planner_loop(config: Config, m: Method, seed: int) -> PlannerInLoop:
    """The run's planner in the loop, built once (`hbrl.planner_loop`): hbrl_plus's
    ``train.planner_in_loop`` with its planner (`hbrl.resolve.planner`), roll-in schedule,
    critic-first warm-up and Q-filtered BC's proposals; off for every other method."""
    t = config.train
    if not m.plus:
        return PlannerInLoop.off()
    mode = t.planner_in_loop
    if mode == "off" and t.actor_freeze_episodes == 0:
        return PlannerInLoop.off()
    planner = make_planner(resolved_planner(config), config=config.explore, seed=seed)
    return PlannerInLoop(mode, planner, config.env.T, roll_in_schedule(t), t.actor_freeze_episodes,
                         store_proposals=mode == "q_select" and t.qfilter_bc > 0)


def _build(rd: RunDir, config: Config, m: Method, buf: WarmStartBuffer | None, seed: int
           ) -> tuple[TrainEnv, HbrlSAC]:
    """The env (channel 1 via the first reset; the planner in the loop) and the model."""
    belief = buf.belief if (buf is not None and m.transfers_belief) else None
    loop = planner_loop(config, m, seed)
    env = TrainEnv(MultiUAVEnv(config.env), belief=belief, reward_scale=config.train.reward_scale,
                   loop=loop)
    vec_env = DummyVecEnv([lambda: env])
    model = make_model(Resolved(config, m), vec_env, seed=seed, loop=loop,
                       tensorboard_log=str(rd.tensorboard_dir))
    vec_env.seed(_phase_seed(seed, 2))  # the first reset's seed (SB3 set it to the model seed)
    model.train_env = env if loop.planner is not None else None
    return env, model


def _warm_up(model: HbrlSAC, buf: WarmStartBuffer | None, config: Config, m: Method, seed: int,
             stats: dict[str, Any]) -> list[float]:
    """Before the first online step, in this order: BC pre-training of the actor (``bc``;
    hbrl_plus with ``train.bc_pretrain``), replay seeding (into the ring, or hbrl_plus's demo
    buffer when ``demo_ratio > 0``), then hbrl_plus's ``offline_updates`` (run by `HbrlSAC` as
    learning starts). Returns BC's NLL per epoch."""
    t, bc_nll = config.train, []
    if m.bc and (not m.plus or t.bc_pretrain):
        assert buf is not None
        t1 = time.perf_counter()
        bc_nll = bc_pretrain(model, buf, config, seed)
        stats["bc_s"] = time.perf_counter() - t1
        model.stages.append(stage("bc", model))
    if m.seeds_replay:
        assert buf is not None
        stats["seeded"] = seed_replay_buffer(model.replay_buffer, buf, t.reward_scale,  # type: ignore[arg-type]  # the model's replay buffer is the ThinnedReplayBuffer class it was built with
                                             demo_buffer=m.plus and t.demo_ratio > 0)
        model.stages.append(stage("seed", model))
    if m.plus:
        model.offline_pending = t.offline_updates
    return bc_nll


def _schedules(model: HbrlSAC, config: Config, m: Method, done: int) -> None:
    """What the SAC episodes done set for the next one: hbrl_plus's demo share (RLPD,
    `hbrl.schedules.demo_ratio_schedule`) and whether its actor is still frozen (the
    critic-first warm-up)."""
    if m.plus:
        model.replay_buffer.demo_ratio = demo_ratio_schedule(config.train)(done)  # type: ignore[union-attr]  # the model's replay buffer is the ThinnedReplayBuffer class it was built with
        model.set_actor_frozen(done < config.train.actor_freeze_episodes)


def _run_sac(rd: RunDir, config: Config, m: Method, info: dict[str, Any],
             buf: WarmStartBuffer | None, rows: list[dict[str, Any]],
             old_rows: list[dict[str, Any]] | None, on_episode: OnEpisode, stats: dict[str, Any]
             ) -> TrainResult:
    """Algorithm 2 with SB3 SAC: K - K_w episodes (K for "sac"), checkpoints, metrics."""
    seed, t = info["seed"], config.train
    K_w = config.explore.K_w if m.needs_buffer else 0
    n_sac = t.K - K_w
    ck_dir = rd.checkpoints_dir
    env, model = _build(rd, config, m, buf, seed)
    rb: Any = model.replay_buffer
    checkpoint = latest_checkpoint(ck_dir) if old_rows is not None else None
    bc_nll: list[float] = []
    done = 0
    evals = _Evaluations(rd, config, m, K_w)
    if checkpoint is not None:  # resume
        restore_checkpoint(model, env, checkpoint, str(ck_dir))
        done = checkpoint[1]["episodes_done"]
        check_progress(rd.metrics_path, old_rows or [], K_w, done, n_sac, ck_dir)
        if done > 0:
            env.belief = None  # the first SAC episode (the one with B*) is behind us
        env.episodes_done = done
        rows = (old_rows or [])[:K_w + done]
        evals.resume(K_w + done)
    else:
        bc_nll = _warm_up(model, buf, config, m, seed, stats)
        evals.phase1()
    _schedules(model, config, m, done)
    rd.write_metrics(rows)
    counters = {"episodes_done": done}
    model.watchdog = Watchdog(episode=K_w + done + 1)
    callback = EpisodeMetrics(_on_finished(rd, config, m, model, env, rows, counters, K_w, n_sac,
                                           on_episode, evals), model.watchdog)
    try:
        if n_sac - done > 0:
            model.learn(total_timesteps=(n_sac - done) * config.env.T, callback=callback,
                        log_interval=None, tb_log_name="SAC",  # type: ignore[arg-type]  # SB3 types log_interval as int; None switches its logging off
                        reset_num_timesteps=checkpoint is None)
    except KeyboardInterrupt:
        save_checkpoint(ck_dir, model, env, counters, boundary=callback.at_boundary)
        raise TrainInterrupted(
            f"training interrupted after {counters['episodes_done']} of {n_sac} SAC episodes; "
            f"checkpoint written to {ck_dir}. Resume with: hbrl train --out {rd.path} --resume"
        ) from None
    finally:
        if getattr(model, "_logger", None) is not None:
            model.logger.close()
    save_checkpoint(ck_dir, model, env, counters, boundary=True)
    save_model(rd.model_path, model, m.name)
    stats.update(env_s=env.env_s, update_s=model.update_s, n_updates=model._n_updates,
                 kept=rb.kept, offered=rb.offered, seeded=rb.demonstrations,
                 planner_steps=model.planner_steps, warmup=list(model.stages),
                 eval_s=evals.seconds)
    return TrainResult(rd.path, m.name, config, rows, model, "complete", stats, bc_nll)


class _Evaluations:
    """The run's evaluation during training (`hbrl.train_eval`): which episodes evaluate, what
    flies at each (the planner through Phase 1, the actor and with a planner in the loop the actor
    with its planner after), the rows so far in ``eval.csv``. Its time is not the episodes'."""

    def __init__(self, rd: RunDir, config: Config, m: Method, K_w: int) -> None:
        self.rd, self.m, self.K_w = rd, m, K_w
        self.points = set(eval_points(config.train.K, config.train.eval_every))
        planner = config.explore.planner if (m.needs_buffer or not m.learns or m.plus) else None
        self.evaluator = Evaluator(config, planner)
        self.with_planner = m.plus and config.train.planner_in_loop == "q_select"
        self.rows: list[dict[str, Any]] = []
        self.seconds = 0.0

    def resume(self, episodes_done: int) -> None:
        self.rows = [r for r in self.rd.read_eval() if r["episode"] <= episodes_done]
        self.rd.write_eval(self.rows) if self.points else None

    def phase1(self) -> None:
        """The planner's rows at the evaluation points within Phase 1 (it flies there)."""
        for k in sorted(p for p in self.points if p <= self.K_w):
            self._add(partial(self.evaluator.planner_rows, k))
        if self.points:
            self.rd.write_eval(self.rows)

    def after(self, episode: int, model: HbrlSAC | None) -> None:
        """Evaluate after run episode ``episode`` if it is an evaluation point."""
        if episode not in self.points:
            return
        if model is None:
            self._add(partial(self.evaluator.planner_rows, episode))
        else:
            self._add(partial(self.evaluator.learner_rows, model, episode, self.with_planner))
        self.rd.write_eval(self.rows)

    def _add(self, make: Callable[[], list[dict[str, Any]]]) -> None:
        t0 = time.perf_counter()
        self.rows.extend(make())
        self.seconds += time.perf_counter() - t0


def _on_finished(rd: RunDir, config: Config, m: Method, model: HbrlSAC, env: TrainEnv,
                 rows: list[dict[str, Any]], counters: dict[str, Any], K_w: int, n_sac: int,
                 on_episode: OnEpisode, evals: _Evaluations) -> Callable[[dict[str, Any]], None]:
    """What happens after each SAC episode: its metrics row (with the temperature, the mean
    losses of its updates and the plus learner's diagnostics), TensorBoard, the schedules, the
    evaluation at its points, periodic checkpoints."""
    clock = {"t": time.perf_counter(), "planner_steps": model.planner_steps}

    def finished(row: dict[str, Any]) -> None:
        counters["episodes_done"] += 1
        k = counters["episodes_done"]
        now = time.perf_counter()
        flew = model.planner_steps - clock["planner_steps"]
        row = {"episode": K_w + k, "phase": "train", **row, "wall_s": now - clock["t"],
               "ent_coef": model.ent_coef_value(), **model.episode_losses(),
               "planner_share": flew / config.env.T if env.planner is not None else math.nan}
        row = {k: row[k] for k in METRIC_COLUMNS}  # in the file's order
        rows.append(row)
        rd.write_metrics(rows)
        for key in ("reward", "mean_var", "coverage", "belief_corr"):
            model.logger.record(f"episode/{key}", row[key])
        model.logger.dump(step=model.num_timesteps)
        _schedules(model, config, m, k)
        spent = evals.seconds
        evals.after(K_w + k, model)
        # the next episode's clock starts now, less the evaluation (not the run's own work)
        clock["t"], clock["planner_steps"] = now + evals.seconds - spent, model.planner_steps
        if k % config.train.checkpoint_every == 0 and k < n_sac:
            save_checkpoint(rd.checkpoints_dir, model, env, counters, boundary=True)
        if on_episode is not None:
            on_episode(row)

    return finished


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
