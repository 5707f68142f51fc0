"""The learner of Phase 2: the training environment SAC sees and SB3's SAC as hbrl uses it.

`TrainEnv` wraps `MultiUAVEnv` for channel 1 (B* at the first reset), the learner's reward scale and
the planner's proposals (hbrl_plus's planner in the loop); `HbrlSAC` is SB3's SAC with the changes
docs/training.md lists; `make_model` builds it from the config. The runners are in
`hbrl.training`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from numpy.typing import NDArray
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv

from hbrl.callbacks import Watchdog
from hbrl.config import Config
from hbrl.env import MultiUAVEnv
from hbrl.methods import Method, get_method
from hbrl.planners import Planner
from hbrl.replay import replay_buffer_class
from hbrl.warmstart import ent_coef, ibrl_train, policy_spec, q_select

__all__ = ["HbrlSAC", "TrainEnv", "learning_start", "make_model", "stage"]


# -- the training environment: channel 1, the learner's reward scale, the planner's proposals ------

class TrainEnv(gym.Wrapper):
    """`MultiUAVEnv` as SAC sees it.

    * Channel 1: the FIRST reset passes ``options={"belief": B*}``, later resets none (the prior).
    * The reward SAC learns from is ``reward_scale * r``; ``info["reward_unscaled"]`` keeps ``r``.
    * The planner in the loop (hbrl_plus): ``proposal`` is the planner's action (2N,) for the
      current state, for every step ("q_select", also kept as ``info["planner_action"]``, the
      proposal at the next state, zeros after a terminal step) or for the first h steps of an
      episode ("roll_in", h = ``horizon(SAC episodes done)``); otherwise None.
    * Bookkeeping for checkpoints: the env's RNG state just before each reset, and the belief
      summary phi right after it (``reset_phis``); ``env_s`` is the time spent in ``env.step``.
    """

    def __init__(self, env: MultiUAVEnv, *, belief: dict[str, Any] | None = None,
                 reward_scale: float = 1.0, planner: Planner | None = None, mode: str = "off",
                 horizon: Callable[[int], int] | None = None) -> None:
        super().__init__(env)
        self.belief = belief
        self.reward_scale = float(reward_scale)
        self.planner, self.mode, self.horizon = planner, mode, horizon
        self.proposal: NDArray[np.float32] | None = None
        self.t, self.h, self.episodes_done = 0, 0, 0
        self.rng_before_reset: Any = None  #: a bit generator's state (a dict)
        self._restore_rng: dict[str, Any] | None = None
        self.reset_phis: list[tuple[float, float, float]] = []
        self.env_s = 0.0

    def restore(self, rng_state: dict[str, Any]) -> None:
        """Make the next reset start from this env RNG state (and ignore its seed): resume."""
        self._restore_rng = rng_state

    def _propose(self) -> None:
        wanted = self.mode == "q_select" or (self.mode == "roll_in" and self.t < self.h)
        self.proposal = (self.planner.act(self.env.unwrapped)  # type: ignore[arg-type]  # gymnasium types unwrapped as Env; it is the MultiUAVEnv built here
                         if wanted and self.planner is not None else None)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        base: MultiUAVEnv = self.env.unwrapped  # type: ignore[assignment]  # gymnasium types unwrapped as Env; it is the MultiUAVEnv built here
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
        if self.planner is not None:
            self.t, self.h = 0, self.horizon(self.episodes_done) if self.horizon else 0
            self.planner.reset(base)
            self._propose()
        return obs, info

    def step(self, action):
        t0 = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.env_s += time.perf_counter() - t0
        info["reward_unscaled"] = reward
        if self.planner is not None:
            self.t += 1
            if terminated or truncated:
                self.episodes_done += 1
                self.proposal = None
            else:
                self._propose()
            if self.mode == "q_select":
                info["planner_action"] = (self.proposal if self.proposal is not None
                                          else np.zeros(self.action_space.shape, np.float32))
        return obs, reward * self.reward_scale, terminated, truncated, info


# -- the SAC model ---------------------------------------------------------------------------------

class HbrlSAC(SAC):
    """SB3 SAC with small changes: ``random_warmup=False`` acts with the policy from the first
    step while updates still wait for ``learning_starts`` (behaviour cloning); no update on an
    empty replay buffer (possible with a large ``p_loss``); ``offline_pending`` updates before the
    first env step (hbrl_plus); the planner in the loop (``train_env.mode``); IBRL's bootstrap with
    ``ibrl``; the `Watchdog` after every update. Times its updates and sums their losses."""

    random_warmup: bool = True
    update_s: float = 0.0
    offline_pending: int = 0
    ibrl: bool = False
    train_env: TrainEnv | None = None
    watchdog: Watchdog | None = None

    def _init_extras(self) -> None:
        self.stages: list[dict[str, int | str]] = []  #: warm-up stages in the order they ran
        self.loss_sums = {"actor_loss": 0.0, "critic_loss": 0.0, "n": 0}
        self.planner_steps = 0  #: steps on which the planner's action was executed
        self.critic_hooks: list[Any] = []  #: `skip_critic_weight_grads`'s handles

    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1):
        action, buffer_action = super()._sample_action(
            learning_starts if self.random_warmup else 0, action_noise, n_envs)
        env = self.train_env
        if env is None or env.proposal is None:
            return action, buffer_action
        if env.mode == "roll_in":
            chosen, took = env.proposal.reshape(1, -1), True
        else:
            chosen, took = q_select(self, self._last_obs, buffer_action, env.proposal)
        self.planner_steps += int(took)
        return chosen.copy(), chosen.copy()

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        out = super()._setup_learn(*args, **kwargs)  # the logger exists from here on
        if self.offline_pending > 0:
            n, self.offline_pending = self.offline_pending, 0
            self.train(n, self.batch_size)
            self.stages.append(stage("offline", self))
        return out

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        rb: Any = self.replay_buffer
        if rb is None or (rb.size() == 0 and (rb.demo is None or rb.demo_ratio == 0)):
            return
        t0 = time.perf_counter()
        if self.ibrl:
            ibrl_train(self, gradient_steps, batch_size)
        else:
            super().train(gradient_steps, batch_size)
        self.update_s += time.perf_counter() - t0
        values = self.logger.name_to_value
        losses = {k: float(values[f"train/{k}"]) for k in ("actor_loss", "critic_loss")}
        for k, v in losses.items():
            self.loss_sums[k] += v
        self.loss_sums["n"] += 1
        if self.watchdog is not None:
            self.watchdog.check_losses({**losses, "ent_coef": self.ent_coef_value()})
            self.watchdog.check_parameters([("actor", self.actor.parameters()),
                                            ("critics", self.critic.parameters())])

    def ent_coef_value(self) -> float:
        """The current entropy coefficient alpha."""
        if self.log_ent_coef is not None:
            return float(th.exp(self.log_ent_coef.detach()).item())
        return float(self.ent_coef_tensor.item())

    def episode_losses(self) -> dict[str, float]:
        """Mean actor and critic loss over the updates since the last call (NaN without any)."""
        s, self.loss_sums = self.loss_sums, {"actor_loss": 0.0, "critic_loss": 0.0, "n": 0}
        n = s["n"]
        return {k: s[k] / n if n else math.nan for k in ("actor_loss", "critic_loss")}


def skip_critic_weight_grads(critic: th.nn.Module) -> list[Any]:
    """Let the actor's loss build no gradient for the critic's weights.

    SAC's actor loss runs the critics on the actor's actions; its backward pass needs the
    gradient with respect to those actions only, but the critics' weights require gradients, so
    autograd also computes theirs (one matmul per layer and critic), which nobody reads: the next
    critic update sets them to None first. Hooks on ``critic`` turn the weights'
    ``requires_grad`` off for the forward passes whose actions require a gradient while
    gradients are enabled (the actor's loss; the critic's own loss runs on replayed actions, the
    targets and the planner's Q-selection without gradients) and back on after, so those graphs
    carry no weight gradients. The values and the actor's gradients are the same operations, so
    training gives the same bits, about 1/7 less work per update (1/8 with IBRL's two target
    passes). Returns the hooks' handles (``handle.remove()`` undoes it)."""

    def freeze(module: th.nn.Module, args: tuple[Any, ...]) -> None:
        actions = args[1] if len(args) > 1 else None
        if th.is_grad_enabled() and isinstance(actions, th.Tensor) and actions.requires_grad:
            frozen = [p for p in module.parameters() if p.requires_grad]
            for p in frozen:
                p.requires_grad_(False)
            module._hbrl_frozen = frozen  # type: ignore[assignment]  # a plain attribute for the pair of hooks

    def thaw(module: th.nn.Module, args: tuple[Any, ...], output: Any) -> None:
        for p in getattr(module, "_hbrl_frozen", ()):
            p.requires_grad_(True)
        module._hbrl_frozen = ()  # type: ignore[assignment]  # as above

    return [critic.register_forward_pre_hook(freeze), critic.register_forward_hook(thaw)]


def stage(name: str, model: HbrlSAC) -> dict[str, int | str]:
    """A warm-up stage's record: updates so far, ring and demo-buffer sizes, env steps."""
    rb: Any = model.replay_buffer
    return {"stage": name, "n_updates": model._n_updates, "ring": rb.size(),
            "demo": len(rb.demo) if rb.demo is not None else 0, "env_steps": model.num_timesteps}


def learning_start(config: Config, method: Method) -> tuple[int, bool]:
    """``(learning_starts, random_warmup)`` for a method (docs/training.md, "Learning starts"):
    a seeded buffer trains from the first step; otherwise the Table's 100 steps, random for
    cold starts, with the pre-trained actor for BC."""
    if method.seeds_replay:
        return 0, False
    return config.train.learning_starts, not method.bc


def make_model(config: Config, vec_env: DummyVecEnv, *, seed: int, method: str | None = None,
               tensorboard_log: str | None = None) -> HbrlSAC:
    """SAC with the paper's Table: MLP ``hidden`` (256, 256) ReLU, lr 3e-4, buffer 10^4, batch 256,
    gamma 0.99, tau 0.005, automatic temperature (``ent_coef_init``) with target entropy -dim(A),
    one update per step, on the CPU; the method is ``method`` or ``config.train.method``."""
    m = get_method(method or config.train.method)
    if m.name != config.train.method:
        config = config.override({"train": {"method": m.name}})
    config = config.resolved()  # the method's values of the "auto" fields
    t = config.train
    learning_starts, warmup = learning_start(config, m)
    policy, policy_kwargs = policy_spec(t, vec_env.observation_space)
    ibrl = m.plus and t.planner_in_loop == "q_select"
    rb_kwargs: dict[str, Any] = {"p_loss": t.p_loss, "seed": seed}
    if ibrl:
        rb_kwargs["planner_actions"] = True
    model = HbrlSAC(
        policy, vec_env, learning_rate=t.learning_rate, buffer_size=t.buffer_size,
        learning_starts=learning_starts, batch_size=t.batch_size, tau=t.tau_soft, gamma=t.gamma,
        train_freq=1, gradient_steps=1, ent_coef=ent_coef(t), target_entropy="auto",
        replay_buffer_class=replay_buffer_class(vec_env.observation_space),
        replay_buffer_kwargs=rb_kwargs, policy_kwargs=policy_kwargs,
        tensorboard_log=tensorboard_log, seed=seed, device="cpu", verbose=0,
    )
    model._init_extras()
    model.random_warmup, model.ibrl = warmup, ibrl
    model.critic_hooks = skip_critic_weight_grads(model.critic)
    return model


