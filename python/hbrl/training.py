"""Phase 2 (paper Algorithm 2): warm-started SAC training, its ablations and baselines.

Read top to bottom: the methods, the training environment (channel 1 and the reward scale), the
replay buffer (channel 2 and experience loss ``p_loss``), the SAC model, behaviour cloning, the
per-episode metrics, checkpoints, and finally `train` and `load_policy`. Stable-Baselines3's SAC
does the learning; this module only feeds it. See docs/training.md for the choices made here.

Methods (the paper's section "Experimental Setup"):

============ ======================= ======================= ===================================
method       channel 1 (belief B*)   channel 2 (demos)       episodes
============ ======================= ======================= ===================================
hbrl         first SAC episode       seed the replay buffer  K_w Phase-1 + (K - K_w) SAC
buffer_only  no                      seed the replay buffer  K_w Phase-1 + (K - K_w) SAC
belief_only  first SAC episode       no                      K_w Phase-1 + (K - K_w) SAC
bc           first SAC episode       actor pre-trained (NLL) K_w Phase-1 + (K - K_w) SAC, empty
                                                             replay buffer
sac          no                      no                      K SAC episodes (cold start)
lgcp         --                      --                      K planner episodes, no learning
============ ======================= ======================= ===================================
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from numpy.typing import NDArray
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.sac.policies import SACPolicy

from hbrl import buffer as buffer_io
from hbrl.buffer import WarmStartBuffer
from hbrl.config import Config, ConfigError
from hbrl.env import INFO_TERMS, MultiUAVEnv
from hbrl.explore import explore, planner_policy, run_episode
from hbrl.io import METRIC_COLUMNS, atomic_write, read_metrics, write_metrics
from hbrl.planners import make_planner

__all__ = [
    "METHODS", "ThinnedReplayBuffer", "TrainEnv", "TrainInterrupted", "TrainResult",
    "bc_pretrain", "load_policy", "make_model", "resolve_method", "seed_replay_buffer", "train",
]

METHODS = ("hbrl", "buffer_only", "belief_only", "sac", "bc", "lgcp")
NEEDS_BUFFER = ("hbrl", "buffer_only", "belief_only", "bc")  #: methods that use Phase-1 data
SEEDS_REPLAY = ("hbrl", "buffer_only")  #: channel 2: demonstrations in the replay buffer
TRANSFERS_BELIEF = ("hbrl", "belief_only", "bc")  #: channel 1: B* for the first SAC episode
BC_CLIP = 1.0 - 1e-6  #: demonstration actions are clipped inside (-1, 1) for the tanh NLL
CHECKPOINT_FORMAT = "hbrl-checkpoint-1"
MODEL_FORMAT = "hbrl-model-1"
KEEP_CHECKPOINTS = 2  #: complete SAC checkpoints kept in checkpoints/ (the newest ones)

Policy = Callable[[MultiUAVEnv, NDArray[np.float32]], NDArray[np.float32]]


class TrainInterrupted(Exception):
    """Training stopped by Ctrl-C after writing a checkpoint; the message says how to resume."""


def resolve_method(
    *, warm_start: bool, belief_transfer: bool = True, buffer_seeding: bool = True,
    bc: bool = False, method: str | None = None,
) -> str:
    """The method for the CLI flags: ``--method`` wins, then ``--bc``; with a warm-start buffer
    both channels give "hbrl", ``--no-belief-transfer`` "buffer_only", ``--no-buffer-seeding``
    "belief_only" (both off is an error); without a buffer "sac" (``--method hbrl`` runs
    Phase 1 inline)."""
    if method is not None:
        if method not in METHODS:
            raise ConfigError(f"train.method: must be one of {', '.join(METHODS)}, got {method!r}")
        return method
    if bc:
        return "bc"
    if not warm_start:
        return "sac"
    if not belief_transfer and not buffer_seeding:
        raise ConfigError("train.method: --no-belief-transfer and --no-buffer-seeding together "
                          "switch both channels off; use --method sac for a cold start")
    if not belief_transfer:
        return "buffer_only"
    if not buffer_seeding:
        return "belief_only"
    return "hbrl"


# -- the training environment: channel 1 and the learner's reward scale ---------------------------

class TrainEnv(gym.Wrapper):
    """`MultiUAVEnv` as SAC sees it.

    * Channel 1: the FIRST reset passes ``options={"belief": B*}``, later resets none (the prior).
    * The reward SAC learns from is ``reward_scale * r``; ``info["reward_unscaled"]`` keeps ``r``.
    * Bookkeeping for checkpoints: the env's RNG state just before each reset, and the belief
      summary phi right after it (``reset_phis``); ``env_s`` is the time spent in ``env.step``.
    """

    def __init__(self, env: MultiUAVEnv, *, belief: dict[str, Any] | None = None,
                 reward_scale: float = 1.0) -> None:
        super().__init__(env)
        self.belief = belief
        self.reward_scale = float(reward_scale)
        self.rng_before_reset: dict[str, Any] | None = None
        self._restore_rng: dict[str, Any] | None = None
        self.reset_phis: list[tuple[float, float, float]] = []
        self.env_s = 0.0

    def restore(self, rng_state: dict[str, Any]) -> None:
        """Make the next reset start from this env RNG state (and ignore its seed): resume."""
        self._restore_rng = rng_state

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        base: MultiUAVEnv = self.env.unwrapped  # type: ignore[assignment]
        if self._restore_rng is not None:
            if base.demand is None:  # build the (fixed) scenario before the state goes back
                base.reset(seed=0)
            base.np_random.bit_generator.state = self._restore_rng
            self._restore_rng, seed = None, None
        # the env RNG state this reset starts from: a checkpoint taken before the next step
        # restores it, so that the resumed run makes exactly this reset again
        self.rng_before_reset = (gym.utils.seeding.np_random(seed)[0].bit_generator.state
                                 if seed is not None else base.np_random.bit_generator.state)
        opts = {"belief": self.belief} if self.belief is not None else None
        self.belief = None  # used once: Algorithm 2 resets to the prior B0 afterwards
        obs, info = self.env.reset(seed=seed, options=opts)
        self.reset_phis.append(base.belief.summary())
        return obs, info

    def step(self, action):
        t0 = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.env_s += time.perf_counter() - t0
        info["reward_unscaled"] = reward
        return obs, reward * self.reward_scale, terminated, truncated, info


# -- the replay buffer: channel 2 and experience loss -----------------------------------------------

class ThinnedReplayBuffer(ReplayBuffer):
    """SB3's replay buffer with Bernoulli thinning of SAC's own transitions: each `add` is dropped
    with probability ``p_loss`` (its own generator, seeded), the paper's "Robustness to Experience
    Loss". Demonstrations enter through `seed_demonstrations`, unthinned."""

    def __init__(self, *args: Any, p_loss: float = 0.0, seed: int = 0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.p_loss = float(p_loss)
        self.rng = np.random.default_rng([seed, 0x7415])
        self.offered = 0  #: SAC transitions offered to `add`
        self.kept = 0  #: of those, stored
        self.demonstrations = 0  #: transitions inserted by `seed_demonstrations`

    def add(self, obs, next_obs, action, reward, done, infos) -> None:
        self.offered += 1
        if self.p_loss > 0.0 and self.rng.random() < self.p_loss:
            return
        self.kept += 1
        super().add(obs, next_obs, action, reward, done, infos)

    def seed_demonstrations(self, obs: NDArray[Any], actions: NDArray[Any], rewards: NDArray[Any],
                            next_obs: NDArray[Any], dones: NDArray[Any]) -> None:
        """Insert transitions as successive `add` calls would (FIFO beyond ``buffer_size``), with
        ``done`` the terminal flag and no time-limit truncation (time is in the state)."""
        M, bs = len(rewards), self.buffer_size
        j = np.arange(max(0, M - bs), M)
        idx = (self.pos + j) % bs
        self.observations[idx, 0] = obs[j]
        self.next_observations[idx, 0] = next_obs[j]
        self.actions[idx, 0] = actions[j]
        self.rewards[idx, 0] = rewards[j]
        self.dones[idx, 0] = dones[j]
        self.timeouts[idx, 0] = 0.0
        self.full = self.full or self.pos + M >= bs
        self.pos = (self.pos + M) % bs
        self.demonstrations += M

    # checkpoint support: plain arrays, never pickled
    ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        out = {k: getattr(self, k) for k in self.ARRAYS}
        out["counters"] = np.array([self.pos, int(self.full), self.offered, self.kept,
                                    self.demonstrations], dtype=np.int64)
        return out

    def load_arrays(self, arrays: dict[str, NDArray[Any]], where: str) -> None:
        for k in self.ARRAYS:
            a, mine = arrays[k], getattr(self, k)
            if a.shape != mine.shape or a.dtype != mine.dtype:
                raise ValueError(f"{where}: replay array {k} has shape {a.shape} {a.dtype}, "
                                 f"expected {mine.shape} {mine.dtype}")
            mine[...] = a
        pos, full, self.offered, self.kept, self.demonstrations = map(int, arrays["counters"])
        self.pos, self.full = pos, bool(full)


def seed_replay_buffer(rb: ThinnedReplayBuffer, buf: WarmStartBuffer, reward_scale: float) -> int:
    """Channel 2, eq. (buffer_seeding): D_SAC <- D_LGCP, rewards scaled as the learner's."""
    rb.seed_demonstrations(buf.obs, buf.actions, buf.rewards * reward_scale, buf.next_obs,
                           buf.dones.astype(np.float32))
    return len(buf)


# -- the SAC model ---------------------------------------------------------------------------------

class HbrlSAC(SAC):
    """SB3 SAC with two small changes: ``random_warmup=False`` acts with the policy from the first
    step while updates still wait for ``learning_starts`` (behaviour cloning), and no update is
    attempted on an empty replay buffer (possible with a large ``p_loss``). Times its updates."""

    random_warmup: bool = True
    update_s: float = 0.0

    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1):
        return super()._sample_action(learning_starts if self.random_warmup else 0,
                                      action_noise, n_envs)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        if self.replay_buffer is None or self.replay_buffer.size() == 0:
            return
        t0 = time.perf_counter()
        super().train(gradient_steps, batch_size)
        self.update_s += time.perf_counter() - t0


def learning_start(config: Config, method: str) -> tuple[int, bool]:
    """``(learning_starts, random_warmup)`` for a method (docs/training.md, "Learning starts"):
    a seeded buffer trains from the first step; otherwise the Table's 100 steps, random for
    cold starts, with the pre-trained actor for BC."""
    if method in SEEDS_REPLAY:
        return 0, False
    return config.train.learning_starts, method != "bc"


def make_model(config: Config, vec_env: DummyVecEnv, *, method: str, seed: int,
               tensorboard_log: str | None = None) -> HbrlSAC:
    """SAC with the paper's Table: MLP ``hidden`` (256, 256) ReLU, lr 3e-4, buffer 10^4, batch 256,
    gamma 0.99, tau 0.005, automatic temperature with target entropy -dim(A), one update per
    step, on the CPU."""
    t = config.train
    learning_starts, warmup = learning_start(config, method)
    model = HbrlSAC(
        "MlpPolicy", vec_env, learning_rate=t.learning_rate, buffer_size=t.buffer_size,
        learning_starts=learning_starts, batch_size=t.batch_size, tau=t.tau_soft, gamma=t.gamma,
        train_freq=1, gradient_steps=1, ent_coef="auto", target_entropy="auto",
        replay_buffer_class=ThinnedReplayBuffer,
        replay_buffer_kwargs={"p_loss": t.p_loss, "seed": seed},
        policy_kwargs={"net_arch": list(t.hidden)}, tensorboard_log=tensorboard_log,
        seed=seed, device="cpu", verbose=0,
    )
    model.random_warmup = warmup
    return model


# -- behaviour cloning (the BC baseline) ----------------------------------------------------------

def actor_nll(model: SAC, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """Mean negative log-likelihood of ``actions`` under the squashed-Gaussian actor."""
    mean, log_std, _ = model.actor.get_action_dist_params(obs)
    dist = model.actor.action_dist.proba_distribution(mean, log_std)
    return -dist.log_prob(actions).mean()


def bc_pretrain(model: SAC, buf: WarmStartBuffer, config: Config, seed: int) -> list[float]:
    """Pre-train the actor on the buffer's state-action pairs by NLL (actions clipped to
    ``±(1 - 1e-6)``); returns the mean NLL of each epoch. The critics are untouched."""
    t = config.train
    obs = th.as_tensor(buf.obs, dtype=th.float32)
    act = th.as_tensor(np.clip(buf.actions, -BC_CLIP, BC_CLIP), dtype=th.float32)
    opt = th.optim.Adam(model.actor.parameters(), lr=t.bc_learning_rate)
    gen = th.Generator().manual_seed(seed)
    model.actor.train()
    history = []
    for _ in range(t.bc_epochs):
        perm, total = th.randperm(len(obs), generator=gen), 0.0
        for i in range(0, len(obs), t.bc_batch_size):
            b = perm[i:i + t.bc_batch_size]
            loss = actor_nll(model, obs[b], act[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(b)
        history.append(total / len(obs))
    model.actor.eval()
    return history


# -- per-episode metrics from SB3 -----------------------------------------------------------------

class EpisodeMetrics(BaseCallback):
    """Sums the env's unscaled reward terms over each episode (``self.locals["infos"]``). An
    episode's row is handed to ``on_done`` at the next rollout start (or at training end), that is
    after SB3 stored its last transition and made its last update: a clean episode boundary."""

    def __init__(self, on_done: Callable[[dict[str, Any]], None]) -> None:
        super().__init__()
        self.on_done = on_done
        self.pending: dict[str, Any] | None = None
        self._clear()

    def _clear(self) -> None:
        self.sums = dict.fromkeys(INFO_TERMS, 0.0)
        self.total, self.var_sum, self.steps = 0.0, 0.0, 0

    def _on_step(self) -> bool:
        info = self.locals["infos"][0]
        for k in INFO_TERMS:
            self.sums[k] += info[k]
        self.total += info["reward_unscaled"]
        self.var_sum += info["mean_var"]
        self.steps += 1
        if self.locals["dones"][0]:
            self.pending = {
                "reward": self.total, "reward_mean": self.total / self.steps, **self.sums,
                "mean_var": self.var_sum / self.steps,
                "belief_corr": float(info.get("belief_corr", math.nan)),
                "coverage": float(info["coverage"]),
            }
            self._clear()
        return True

    @property
    def at_boundary(self) -> bool:
        return self.steps == 0 and self.pending is None

    def flush(self) -> None:
        if self.pending is not None:
            row, self.pending = self.pending, None
            self.on_done(row)

    def _on_rollout_start(self) -> None:
        self.flush()

    def _on_training_end(self) -> None:
        self.flush()


# -- checkpoints: torch weights-only files and .npz arrays, never pickled objects -------------------

def _rng_json(state: tuple[Any, ...]) -> list[Any]:
    name, keys, pos, has_gauss, cached = state
    return [name, np.asarray(keys).tolist(), int(pos), int(has_gauss), float(cached)]


def _rng_tuple(state: list[Any]) -> tuple[Any, ...]:
    name, keys, pos, has_gauss, cached = state
    return name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached


def save_checkpoint(folder: Path, model: HbrlSAC, env: TrainEnv, counters: dict[str, Any],
                    *, boundary: bool) -> Path:
    """Write ``stepNNNNNNNNN.replay.npz`` (the replay arrays) then ``stepNNNNNNNNN.pt`` (weights,
    optimizer states, log_ent_coef, RNG states, counters and the npz's sha256), each atomically;
    a checkpoint is complete once its ``.pt`` exists and the npz matches. Older ones are pruned."""
    rb: ThinnedReplayBuffer = model.replay_buffer  # type: ignore[assignment]
    name = f"step{model.num_timesteps:09d}"
    data = io.BytesIO()
    np.savez(data, **rb.to_arrays())
    replay = data.getvalue()
    atomic_write(folder / f"{name}.replay.npz", replay)
    base: MultiUAVEnv = env.unwrapped  # type: ignore[assignment]
    env_rng = env.rng_before_reset if boundary else None
    state = {
        **counters, "num_timesteps": model.num_timesteps, "n_updates": model._n_updates,
        "episode_num": model._episode_num, "boundary": boundary,
        "np_global_rng": _rng_json(np.random.get_state()),  # noqa: NPY002 - SB3 samples with it
        "action_space_rng": model.action_space.np_random.bit_generator.state,
        "env_rng": env_rng or base.np_random.bit_generator.state,
        "thin_rng": rb.rng.bit_generator.state,
        "replay_file": f"{name}.replay.npz", "replay_sha256": hashlib.sha256(replay).hexdigest(),
    }
    blob = {
        "format": CHECKPOINT_FORMAT, "state_json": json.dumps(state),
        "policy": model.policy.state_dict(),
        "actor_optimizer": model.actor.optimizer.state_dict(),
        "critic_optimizer": model.critic.optimizer.state_dict(),
        "ent_coef_optimizer": model.ent_coef_optimizer.state_dict(),  # type: ignore[union-attr]
        "log_ent_coef": model.log_ent_coef.detach().clone(),  # type: ignore[union-attr]
        "torch_rng": th.get_rng_state(),
    }
    out = io.BytesIO()
    th.save(blob, out)
    path = atomic_write(folder / f"{name}.pt", out.getvalue())
    for old in sorted(folder.glob("step*.pt"))[:-KEEP_CHECKPOINTS]:
        old.unlink(missing_ok=True)
        (folder / f"{old.stem}.replay.npz").unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, NDArray[Any]]]:
    """Read a checkpoint (``torch.load(weights_only=True)``, ``np.load(allow_pickle=False)``) and
    check it is complete; returns ``(blob, state, replay arrays)`` or raises ValueError."""
    try:
        blob = th.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an hbrl checkpoint")
    state = json.loads(blob["state_json"])
    replay_path = path.parent / state["replay_file"]
    try:
        raw = replay_path.read_bytes()
    except OSError:
        raise ValueError(f"{replay_path}: missing replay arrays") from None
    if hashlib.sha256(raw).hexdigest() != state["replay_sha256"]:
        raise ValueError(f"{replay_path}: does not match its checkpoint")
    with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    return blob, state, arrays


def latest_checkpoint(folder: Path) -> tuple[dict[str, Any], dict[str, Any],
                                              dict[str, NDArray[Any]]] | None:
    """The newest complete checkpoint in ``folder`` (incomplete or damaged ones are skipped)."""
    for path in sorted(folder.glob("step*.pt"), reverse=True):
        try:
            return load_checkpoint(path)
        except ValueError as exc:
            warnings.warn(f"skipping checkpoint: {exc}", stacklevel=2)
    return None


def restore_checkpoint(model: HbrlSAC, env: TrainEnv, blob: dict[str, Any], state: dict[str, Any],
                       arrays: dict[str, NDArray[Any]], where: str) -> None:
    """Put a checkpoint back into a freshly built model and env."""
    model.policy.load_state_dict(blob["policy"])
    model.actor.optimizer.load_state_dict(blob["actor_optimizer"])
    model.critic.optimizer.load_state_dict(blob["critic_optimizer"])
    model.ent_coef_optimizer.load_state_dict(blob["ent_coef_optimizer"])  # type: ignore[union-attr]
    with th.no_grad():
        model.log_ent_coef.copy_(blob["log_ent_coef"])  # type: ignore[union-attr]
    rb: ThinnedReplayBuffer = model.replay_buffer  # type: ignore[assignment]
    rb.load_arrays(arrays, where)
    rb.rng.bit_generator.state = state["thin_rng"]
    model.num_timesteps = state["num_timesteps"]
    model._n_updates = state["n_updates"]
    model._episode_num = state["episode_num"]
    np.random.set_state(_rng_tuple(state["np_global_rng"]))  # noqa: NPY002
    model.action_space.np_random.bit_generator.state = state["action_space_rng"]
    th.set_rng_state(blob["torch_rng"])
    env.restore(state["env_rng"])


def save_model(path: Path, model: SAC, method: str) -> Path:
    """Final weights: a dict of state_dicts (torch weights-only file)."""
    blob = {"format": MODEL_FORMAT, "method": method, "policy": model.policy.state_dict(),
            "log_ent_coef": model.log_ent_coef.detach().clone()}  # type: ignore[union-attr]
    out = io.BytesIO()
    th.save(blob, out)
    return atomic_write(path, out.getvalue())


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
    #: (SAC updates), ``total_s``; counts ``n_updates``, ``seeded`` (demonstrations), ``kept`` and
    #: ``offered`` (SAC transitions through the p_loss thinning)
    stats: dict[str, Any] = field(default_factory=dict)
    bc_nll: list[float] = field(default_factory=list)


def _phase_seed(seed: int, phase: int) -> int:
    """Distinct, reproducible env seed for a phase (Phase 1 uses ``seed`` itself)."""
    return int(np.random.SeedSequence([seed, phase]).generate_state(1)[0])


def _explore_rows(buf: WarmStartBuffer, path: Path | None) -> list[dict[str, Any]]:
    """Phase-1 rows: from ``<buffer stem>.metrics.csv`` next to the buffer if it matches, else
    built from ``episode_rewards`` (other columns NaN)."""
    K_w = len(buf.episode_rewards)
    if path is not None:
        csv_path = path.with_name(f"{path.stem}.metrics.csv")
        if csv_path.is_file():
            try:
                rows = [r for r in read_metrics(csv_path) if r["phase"] == "explore"]
            except ValueError as exc:
                warnings.warn(f"ignoring {csv_path}: {exc}", stacklevel=3)
                rows = []
            if len(rows) == K_w:
                return [{**r, "episode": k + 1, "phase": "explore"} for k, r in enumerate(rows)]
    T = buf.config.env.T
    nan = dict.fromkeys(METRIC_COLUMNS, math.nan)
    return [{**nan, "episode": k + 1, "phase": "explore", "reward": float(r),
             "reward_mean": float(r) / T} for k, r in enumerate(buf.episode_rewards)]


def _write_run_json(out: Path, info: dict[str, Any], status: str, **extra: Any) -> None:
    from hbrl import __version__

    atomic_write(out / "run.json",
                 json.dumps({**info, **extra, "status": status, "hbrl_version": __version__},
                            indent=2) + "\n")


def _resolve(config: Config, method: str, seed: int, episodes: int | None, p_loss: float | None,
             warm_start: Path | None) -> tuple[Config, WarmStartBuffer | None]:
    """The run's resolved config (method, K, p_loss, K_w, scenario seed) and its warm-start buffer;
    all input checks happen here, before anything is written."""
    if method not in METHODS:
        raise ConfigError(f"train.method: must be one of {', '.join(METHODS)}, got {method!r}")
    train_over: dict[str, Any] = {"method": method}
    if episodes is not None:
        train_over["K"] = episodes
    if p_loss is not None:
        train_over["p_loss"] = p_loss
    config = config.override({"train": train_over}, " (train arguments)")
    buf = None
    if warm_start is not None and method not in NEEDS_BUFFER:
        warnings.warn(f"method {method!r} uses no warm start; ignoring {warm_start}", stacklevel=3)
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
    if method in NEEDS_BUFFER and config.train.K <= config.explore.K_w:
        raise ConfigError(f"train.K: {config.train.K} total episodes leave no SAC episode after "
                          f"K_w = {config.explore.K_w} warm-start episodes (K includes K_w)")
    return config, buf


def train(
    config: Config,
    out: Path,
    *,
    method: str,
    warm_start: Path | None = None,
    seed: int = 0,
    episodes: int | None = None,
    p_loss: float | None = None,
    resume: bool = False,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Run Phase 2 (and Phase 1 inline when a buffer method has no ``warm_start``) into ``out``.

    ``episodes`` overrides ``train.K`` (total, including the K_w warm-start episodes), ``p_loss``
    ``train.p_loss``. ``resume=True`` continues ``out`` from its newest complete checkpoint with
    the run's own ``config.toml`` (``config``, ``method`` and the other arguments are then taken
    from the run). ``on_episode(row)`` is called after each episode that runs. Ctrl-C writes a
    checkpoint and raises `TrainInterrupted`.
    """
    out = Path(out)
    if resume:
        return _resume(out, on_episode)
    if (out / "run.json").exists():
        raise FileExistsError(f"{out}: already holds a run (run.json); pass resume=True to "
                              "continue it, or choose another output folder")
    config, buf = _resolve(config, method, seed, episodes, p_loss,
                           Path(warm_start) if warm_start is not None else None)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "config.toml", config.to_toml())
    info = {"method": method, "seed": seed, "K": config.train.K,
            "K_w": config.explore.K_w if method in NEEDS_BUFFER else 0,
            "warm_start": str(Path(warm_start).resolve()) if buf is not None else None}
    _write_run_json(out, info, "running")
    return _run(out, config, info, buf, None, on_episode)


def _resume(out: Path, on_episode: Callable[[dict[str, Any]], None] | None) -> TrainResult:
    try:
        config = Config.from_toml((out / "config.toml").read_text(encoding="utf-8"),
                                  f"{out / 'config.toml'}")
        info = json.loads((out / "run.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{out}: no run to resume (config.toml or run.json missing)") \
            from None
    status = info.get("status")
    info = {k: info[k] for k in ("method", "seed", "K", "K_w", "warm_start")}
    method = info["method"]
    if status == "complete" and (method == "lgcp" or (out / "model.pt").is_file()):
        return TrainResult(out, method, config, read_metrics(out / "metrics.csv"), None,
                           "complete")  # nothing left to do
    buf = None
    if method in NEEDS_BUFFER:
        src = Path(info["warm_start"]) if info["warm_start"] else out / "buffer.npz"
        if src.is_file():
            buf = buffer_io.load(src, config)
        elif info["warm_start"]:
            raise FileNotFoundError(f"{src}: the run's warm-start buffer is gone")
    rows = read_metrics(out / "metrics.csv") if (out / "metrics.csv").is_file() else []
    _write_run_json(out, info, "running")
    return _run(out, config, info, buf, rows, on_episode)


def _run(out: Path, config: Config, info: dict[str, Any], buf: WarmStartBuffer | None,
         old_rows: list[dict[str, Any]] | None,
         on_episode: Callable[[dict[str, Any]], None] | None) -> TrainResult:
    method, seed = info["method"], info["seed"]
    # deliberate: env steps (Rust pool) and SAC updates alternate in this process, so torch may use
    # every core; a sweep with W workers sets cores // W (docs/training.md)
    th.set_num_threads(config.train.torch_threads or os.cpu_count() or 1)
    t0 = time.perf_counter()
    stats: dict[str, Any] = {"phase1_s": 0.0}
    try:
        if method == "lgcp":
            result = _run_lgcp(out, config, info, old_rows or [], on_episode)
        else:
            rows: list[dict[str, Any]] = []
            if method in NEEDS_BUFFER:
                if buf is None:  # Phase 1 inline (Algorithm 1), saved as buffer.npz
                    t1 = time.perf_counter()
                    res = explore(config, config.explore.K_w, seed=seed, on_episode=on_episode)
                    buf = res.buffer
                    buffer_io.save(out / "buffer.npz", buf)
                    write_metrics(out / "buffer.metrics.csv", res.metrics)
                    stats["phase1_s"] = time.perf_counter() - t1
                    rows = list(res.metrics)
                else:
                    src = Path(info["warm_start"]) if info["warm_start"] else out / "buffer.npz"
                    rows = _explore_rows(buf, src)
                write_metrics(out / "metrics.csv", rows)
            result = _run_sac(out, config, info, buf, rows, old_rows, on_episode, stats)
    except KeyboardInterrupt:
        _write_run_json(out, info, "interrupted")
        raise TrainInterrupted(
            f"training interrupted; progress is saved in {out}. Resume with: "
            f"hbrl train --out {out} --resume") from None
    except TrainInterrupted:
        _write_run_json(out, info, "interrupted")
        raise
    result.stats["total_s"] = time.perf_counter() - t0
    _write_run_json(out, info, "complete")
    return result


def _run_sac(out: Path, config: Config, info: dict[str, Any], buf: WarmStartBuffer | None,
             rows: list[dict[str, Any]], old_rows: list[dict[str, Any]] | None,
             on_episode: Callable[[dict[str, Any]], None] | None,
             stats: dict[str, Any]) -> TrainResult:
    """Algorithm 2 with SB3 SAC: K - K_w episodes (K for "sac"), checkpoints, metrics."""
    method, seed = info["method"], info["seed"]
    T = config.env.T
    K_w = config.explore.K_w if method in NEEDS_BUFFER else 0
    n_sac = config.train.K - K_w
    ck_dir = out / "checkpoints"
    # the environment (channel 1 via the first reset) and the model
    belief = buf.belief if (buf is not None and method in TRANSFERS_BELIEF) else None
    env = TrainEnv(MultiUAVEnv(config.env), belief=belief,
                   reward_scale=config.train.reward_scale)
    vec_env = DummyVecEnv([lambda: env])
    model = make_model(config, vec_env, method=method, seed=seed, tensorboard_log=str(out / "tb"))
    vec_env.seed(_phase_seed(seed, 2))  # the first reset's seed (SB3 set it to the model seed)
    rb: ThinnedReplayBuffer = model.replay_buffer  # type: ignore[assignment]
    checkpoint = latest_checkpoint(ck_dir) if old_rows is not None and ck_dir.is_dir() else None
    bc_nll: list[float] = []
    done = 0
    if checkpoint is not None:  # resume
        blob, state, arrays = checkpoint
        restore_checkpoint(model, env, blob, state, arrays, str(ck_dir))
        done = state["episodes_done"]
        if done > 0:
            env.belief = None  # the first SAC episode (the one with B*) is behind us
        rows = (old_rows or [])[:K_w + done]
    else:
        if method in SEEDS_REPLAY:
            assert buf is not None
            stats["seeded"] = seed_replay_buffer(rb, buf, config.train.reward_scale)
        if method == "bc":
            assert buf is not None
            t1 = time.perf_counter()
            bc_nll = bc_pretrain(model, buf, config, seed)
            stats["bc_s"] = time.perf_counter() - t1
    write_metrics(out / "metrics.csv", rows)
    clock = {"t": time.perf_counter()}
    counters = {"episodes_done": done}

    def finished(row: dict[str, Any]) -> None:
        counters["episodes_done"] += 1
        k = counters["episodes_done"]
        now = time.perf_counter()
        row = {"episode": K_w + k, "phase": "train", **row, "wall_s": now - clock["t"],
               "ent_coef": float(th.exp(model.log_ent_coef.detach()).item())}  # type: ignore[union-attr]
        clock["t"] = now
        rows.append(row)
        write_metrics(out / "metrics.csv", rows)
        for key in ("reward", "mean_var", "coverage", "belief_corr"):
            model.logger.record(f"episode/{key}", row[key])
        model.logger.dump(step=model.num_timesteps)
        if k % config.train.checkpoint_every == 0 and k < n_sac:
            save_checkpoint(ck_dir, model, env, counters, boundary=True)
        if on_episode is not None:
            on_episode(row)

    callback = EpisodeMetrics(finished)
    remaining = n_sac - done
    try:
        if remaining > 0:
            model.learn(total_timesteps=remaining * T, callback=callback, log_interval=None,  # type: ignore[arg-type]
                        tb_log_name="SAC", reset_num_timesteps=checkpoint is None)
    except KeyboardInterrupt:
        save_checkpoint(ck_dir, model, env, counters, boundary=callback.at_boundary)
        raise TrainInterrupted(
            f"training interrupted after {counters['episodes_done']} of {n_sac} SAC episodes; "
            f"checkpoint written to {ck_dir}. Resume with: hbrl train --out {out} --resume"
        ) from None
    finally:
        if getattr(model, "_logger", None) is not None:
            model.logger.close()
    save_checkpoint(ck_dir, model, env, counters, boundary=True)
    save_model(out / "model.pt", model, method)
    stats.update(env_s=env.env_s, update_s=model.update_s, n_updates=model._n_updates,
                 kept=rb.kept, offered=rb.offered, seeded=rb.demonstrations)
    return TrainResult(out, method, config, rows, model, "complete", stats, bc_nll)


def _run_lgcp(out: Path, config: Config, info: dict[str, Any], old_rows: list[dict[str, Any]],
              on_episode: Callable[[dict[str, Any]], None] | None) -> TrainResult:
    """The pure LGCP-PathMI baseline: K planner episodes (``explore.planner``), no learning. The
    episode loop is Phase 1's, so its first K_w episodes equal Phase 1 of a run with the same seed.
    Checkpoint: the env's (and planner's) RNG state at an episode boundary, as JSON."""
    seed, K = info["seed"], config.train.K
    env = MultiUAVEnv(config.env)
    plan = make_planner(config.explore.planner, kappa=config.explore.kappa, seed=seed)
    policy = planner_policy(plan)
    ck = out / "checkpoints" / "lgcp.json"
    rows: list[dict[str, Any]] = []
    start = 0
    if old_rows and ck.is_file():
        state = json.loads(ck.read_text(encoding="utf-8"))
        start = state["episodes_done"]
        rows = old_rows[:start]
        env.reset(seed=seed)
        env.np_random.bit_generator.state = state["env_rng"]
        if state.get("planner_rng") is not None:
            plan.rng.bit_generator.state = state["planner_rng"]  # type: ignore[attr-defined]
    write_metrics(out / "metrics.csv", rows)

    def boundary(done: int) -> str:
        rng = getattr(plan, "rng", None)
        return json.dumps({"episodes_done": done, "env_rng": env.np_random.bit_generator.state,
                           "planner_rng": rng.bit_generator.state if rng is not None else None})

    last = boundary(start)
    try:
        for k in range(start, K):
            res = run_episode(env, policy, episode=k + 1, phase="explore",
                              seed=seed if k == 0 else None, on_reset=plan.reset)
            rows.append(res.metrics)
            write_metrics(out / "metrics.csv", rows)
            last = boundary(k + 1)
            if (k + 1) % config.train.checkpoint_every == 0 or k + 1 == K:
                atomic_write(ck, last)
            if on_episode is not None:
                on_episode(res.metrics)
    except KeyboardInterrupt:
        atomic_write(ck, last)
        raise TrainInterrupted(
            f"interrupted after {json.loads(last)['episodes_done']} of {K} episodes; resume with: "
            f"hbrl train --out {out} --resume") from None
    return TrainResult(out, "lgcp", config, rows, None, "complete", {})


# -- using a trained run --------------------------------------------------------------------------

def load_policy(run_dir: Path) -> tuple[Config, Policy | None]:
    """The run's config and its deterministic actor ``policy(env, obs) -> action``, rebuilt from
    our own config and ``model.pt`` (weights only); ``None`` for "lgcp" runs (use the planner)."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.toml"
    try:
        config = Config.from_toml(cfg_path.read_text(encoding="utf-8"), str(cfg_path))
    except FileNotFoundError:
        raise FileNotFoundError(f"{cfg_path}: not a training run (config.toml missing)") from None
    if config.train.method == "lgcp":
        return config, None
    path = run_dir / "model.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no final model (the run is unfinished; resume it)")
    try:
        blob = th.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable model file ({exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != MODEL_FORMAT:
        raise ValueError(f"{path}: not an hbrl model file")
    env = MultiUAVEnv(config.env)
    policy = SACPolicy(env.observation_space, env.action_space,
                       lambda _: config.train.learning_rate, net_arch=list(config.train.hidden))
    try:
        policy.load_state_dict(blob["policy"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not fit the run's config ({exc})") from None
    policy.set_training_mode(False)

    def act(_env: MultiUAVEnv, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        action, _ = policy.predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float32)

    return config, act

