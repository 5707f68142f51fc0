"""The SAC runner of Phase 2's methods, once `hbrl.training.run.train` has resolved the run:
Algorithm 2 (`_run_sac`: the model and its training env built once, the warm-up, SB3's learning
loop, a metrics row, the schedules, the evaluation and the checkpoints after each episode),
handed the resolved config and the method's record; the run's evaluation during training
(`_Evaluations`), which the planner-only runner in `hbrl.training.run` shares. `hbrl.training.run`
starts, resumes and finishes a run around it and re-exports `TrainResult` and `planner_loop`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv

from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.errors import TrainInterrupted
from hbrl.methods import Method
from hbrl.planners import make_planner
from hbrl.resolve import Resolved
from hbrl.resolve import planner as resolved_planner
from hbrl.storage.buffer import WarmStartBuffer
from hbrl.storage.checkpoint import (
    check_progress,
    latest_checkpoint,
    restore_checkpoint,
    save_checkpoint,
    save_model,
)
from hbrl.storage.io import METRIC_COLUMNS
from hbrl.storage.rundir import RunDir
from hbrl.training.bc import bc_pretrain
from hbrl.training.callbacks import EpisodeMetrics, Watchdog
from hbrl.training.planner_loop import PlannerInLoop
from hbrl.training.replay import seed_replay_buffer
from hbrl.training.sac import HbrlSAC, make_model, stage
from hbrl.training.schedules import demo_ratio_schedule, roll_in_schedule
from hbrl.training.train_eval import Evaluator, eval_points
from hbrl.training.wrappers import TrainEnv

OnEpisode = Callable[[dict[str, Any]], None] | None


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


def planner_loop(config: Config, m: Method, seed: int) -> PlannerInLoop:
    """The run's planner in the loop, built once (`hbrl.training.planner_loop`): hbrl_plus's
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
    `hbrl.training.schedules.demo_ratio_schedule`) and whether its actor is still frozen (the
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
    """The run's evaluation during training (`hbrl.training.train_eval`): which episodes evaluate, what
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
