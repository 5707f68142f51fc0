"""SB3's SAC as hbrl uses it: `HbrlSAC`, with its two update rules as methods, and `make_model`.

* The paper's methods (``hbrl``, ``sac``, ``buffer_only``, ``belief_only``, ``bc``) learn with
  SB3's own ``SAC.train``: the paper's Algorithm 2, eqs. (q_loss) to (target_update).
* The plus learner (``hbrl_plus`` and its cold twin ``sac_plus``) learns with `plus_update`, the
  same four steps written out once, top to bottom, with the options of docs/training.md ("The
  plus learner"): the critics' aggregation in the target and in the actor's loss (RLPD), the
  entropy term of the target, IBRL's bootstrap from the planner's next proposal, a frozen actor
  while the critics warm up, and Q-filtered behaviour cloning. With its base options it is SB3's
  update (planner off) or IBRL's (``q_select``) to the bit (tested).

Acting (`HbrlSAC._sample_action`): the actor's sample, or the planner's proposal where the planner
flies (roll-in, the critic-first warm-up) or where Q-selection prefers it (`select`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import SAC
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import DummyVecEnv

from hbrl.config import Config, TrainConfig
from hbrl.methods import Method, get_method
from hbrl.resolve import Resolved, resolve
from hbrl.training.callbacks import Watchdog
from hbrl.training.planner_loop import PlannerInLoop, choose
from hbrl.training.policies import ent_coef, policy_spec, target_entropy
from hbrl.training.replay import replay_buffer_class
from hbrl.training.schedules import Schedule, actor_lr_schedule
from hbrl.training.wrappers import TrainEnv

__all__ = ["HbrlSAC", "PlusOptions", "Selection", "aggregate", "learning_start", "make_model",
           "skip_critic_weight_grads", "stage"]

#: A sampled action component beyond this magnitude counts as saturated (the ``saturation``
#: diagnostic: the tanh's Jacobian then dominates SAC's entropy estimate).
SATURATED = 0.99
TANH_EPS = 1e-6  #: SB3's epsilon in ``log(1 - tanh(u)^2 + eps)``
DIAGNOSTICS = ("entropy", "entropy_tanh", "saturation", "q_gap")


def aggregate(q: th.Tensor, rule: str, kappa: float = 1.0) -> th.Tensor:
    """One value per row from the critics' values ``q`` (B, n): their minimum (``"min"``, the
    clipped double-Q of SAC), mean (``"mean"``) or lower confidence bound mean - kappa sd
    (``"lcb"``, the population sd over the critics: for two critics and kappa 1 it is their
    minimum). Returns (B, 1)."""
    if rule == "min":
        return th.min(q, dim=1, keepdim=True)[0]
    if rule == "mean":
        return q.mean(dim=1, keepdim=True)
    if rule == "lcb":
        return q.mean(dim=1, keepdim=True) - kappa * q.std(dim=1, correction=0, keepdim=True)
    raise ValueError(f"aggregate: unknown rule {rule!r}")


@dataclass(frozen=True)
class PlusOptions:
    """The plus learner's options (``train.*``; docs/training.md "The plus learner")."""

    target_critics: int = 0  #: critics of the target's min, a random subset; 0: all
    actor_q: str = "min"  #: "min" or "mean" over the critics in the actor's loss
    bootstrap_entropy: bool = True  #: the target keeps -alpha log pi(a'|s')
    select_critics: str = "online"  #: "online" or "target" critics compare the proposals
    select_rule: str = "max"  #: "max", "lcb" or "soft"
    select_kappa: float = 1.0
    select_beta: float = 1.0
    ent_reset: bool = False  #: the temperature restarts from its initial value at the takeover
    freeze_episodes: int = 0  #: SAC episodes with the actor and temperature frozen
    qfilter_bc: float = 0.0  #: weight of the Q-filtered pull toward the planner's action

    @classmethod
    def from_config(cls, t: TrainConfig) -> PlusOptions:
        return cls(t.target_critics, t.actor_q, t.bootstrap_entropy, t.select_critics,
                   t.select_rule, t.select_kappa, t.select_beta, t.ent_reset,
                   t.actor_freeze_episodes, t.qfilter_bc)

    @property
    def selection_aggregate(self) -> str:
        """How the critics' values are pooled to compare two proposals."""
        return "lcb" if self.select_rule == "lcb" else "min"


@dataclass(frozen=True)
class Selection:
    """One Q-selection: the executed action (1, 2N), whether it is the planner's, and the two
    proposals' aggregated values."""

    action: np.ndarray
    planner: bool
    q_actor: float
    q_planner: float


class HbrlSAC(SAC):
    """SB3 SAC with hbrl's changes: ``random_warmup=False`` acts with the policy from the first
    step while updates still wait for ``learning_starts`` (behaviour cloning); no update on an
    empty replay buffer (possible with a large ``p_loss``); ``offline_pending`` updates before the
    first env step (hbrl_plus); the planner in the loop (``loop``, proposals from ``train_env``);
    the plus learner's update (``plus``); the `Watchdog` after every update. Times its updates,
    averages their losses and the plus learner's diagnostics per episode."""

    random_warmup: bool = True
    update_s: float = 0.0
    offline_pending: int = 0
    plus: bool = False
    opts: PlusOptions = PlusOptions()
    loop: PlannerInLoop = PlannerInLoop.off()
    train_env: TrainEnv | None = None
    watchdog: Watchdog | None = None

    def _init_extras(self, seed: int, ent_init: float, actor_lr: Schedule) -> None:
        self.stages: list[dict[str, int | str]] = []  #: warm-up stages in the order they ran
        self.loss_sums: dict[str, float] = {}
        self.diag_sums: dict[str, float] = {}
        self._clear_sums()
        self.planner_steps = 0  #: steps on which the planner's action was executed
        self.critic_hooks: list[Any] = []  #: `skip_critic_weight_grads`'s handles
        #: soft Q-selection draws from a stream of its own (kept by checkpoints)
        self.select_rng = np.random.default_rng([seed, 0x5E1])
        self.ent_init = ent_init
        self.actor_lr = actor_lr
        self.actor_updates = 0  #: the actor's own updates (its learning-rate warm-up counts them)
        self.actor_frozen = False

    def _clear_sums(self) -> None:
        self.loss_sums = {"actor_loss": 0.0, "critic_loss": 0.0, "n": 0, "n_actor": 0}
        self.diag_sums = {**dict.fromkeys(DIAGNOSTICS, 0.0), "n": 0, "n_select": 0}

    # -- acting -----------------------------------------------------------------------------------
    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1):
        action, buffer_action = super()._sample_action(
            learning_starts if self.random_warmup else 0, action_noise, n_envs)
        env = self.train_env
        if env is None or env.proposal is None:
            return action, buffer_action
        if env.planner_flies:  # roll-in, or the critic-first warm-up
            chosen, took = env.proposal.reshape(1, -1), True
        else:
            assert self._last_obs is not None  # SB3 sets it at the first reset
            obs_t, _ = self.policy.obs_to_tensor(self._last_obs)
            sel = self.select(obs_t, buffer_action, env.proposal, deterministic=False)
            chosen, took = sel.action, sel.planner
            self.diag_sums["q_gap"] += sel.q_planner - sel.q_actor
            self.diag_sums["n_select"] += 1
        self.planner_steps += int(took)
        return chosen.copy(), chosen.copy()

    def select(self, obs_t: Any, actor_action: np.ndarray, planner_action: np.ndarray, *,
               deterministic: bool) -> Selection:
        """IBRL's acting rule: of the actor's proposal (1, 2N) and the planner's (2N,), both in
        [-1, 1], the one the critics prefer (``train.select_critics`` and ``select_rule``:
        `hbrl.training.planner_loop.aggregate` and `choose`). ``deterministic`` (evaluation) is greedy."""
        o = self.opts
        critic = self.critic_target if o.select_critics == "target" else self.critic
        with th.no_grad():
            both = th.as_tensor(np.concatenate([actor_action, planner_action.reshape(1, -1)]),
                                dtype=th.float32)
            rep = ({k: v.repeat(2, *([1] * (v.dim() - 1))) for k, v in obs_t.items()}
                   if isinstance(obs_t, dict) else obs_t.repeat(2, 1))
            q = aggregate(th.cat(critic(rep, both), dim=1), o.selection_aggregate, o.select_kappa)
        qa, qp = float(q[0]), float(q[1])
        took = choose(qa, qp, o.select_rule, o.select_beta,
                      None if deterministic else self.select_rng)
        return Selection(both[1:].numpy() if took else actor_action, took, qa, qp)

    def q_value(self, obs_t: Any, action_t: th.Tensor) -> float:
        """The online critics' value of one action, pooled as the actor's loss pools them."""
        with th.no_grad():
            q = th.cat(self.critic(obs_t, action_t), dim=1)
            return float(aggregate(q, self.opts.actor_q if self.plus else "min"))

    # -- learning ---------------------------------------------------------------------------------
    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        out = super()._setup_learn(*args, **kwargs)  # the logger exists from here on
        if self.offline_pending > 0:
            n, self.offline_pending = self.offline_pending, 0
            self.train(n, self.batch_size)
            self.stages.append(stage("offline", self))
            if self.opts.ent_reset and not self.actor_frozen:
                self.reset_temperature()
        return out

    def reset_temperature(self) -> None:
        """The temperature back to its initial value and its optimizer to a fresh Adam (the
        ``ent_reset`` level: at the takeover, the offline updates' temperature is forgotten)."""
        if self.log_ent_coef is None or self.ent_coef_optimizer is None:
            return
        with th.no_grad():
            self.log_ent_coef.fill_(math.log(self.ent_init))
        self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1))
        self.stages.append(stage("ent_reset", self))

    def set_actor_frozen(self, frozen: bool) -> None:
        """Freeze or release the actor (and the temperature) of the critic-first warm-up; at the
        release the temperature restarts too with ``ent_reset``."""
        if self.actor_frozen and not frozen and self.opts.ent_reset:
            self.reset_temperature()
        self.actor_frozen = frozen

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        rb: Any = self.replay_buffer
        if rb is None or (rb.size() == 0 and (rb.demo is None or rb.demo_ratio == 0)):
            return
        t0 = time.perf_counter()
        if self.plus:
            losses = self.plus_update(gradient_steps, batch_size)
        else:
            super().train(gradient_steps, batch_size)
            values = self.logger.name_to_value
            losses = {k: float(values[f"train/{k}"]) for k in ("actor_loss", "critic_loss")}
        self.update_s += time.perf_counter() - t0
        self.loss_sums["critic_loss"] += losses["critic_loss"]
        self.loss_sums["n"] += 1
        if "actor_loss" in losses:
            self.loss_sums["actor_loss"] += losses["actor_loss"]
            self.loss_sums["n_actor"] += 1
        if self.watchdog is not None:
            self.watchdog.check_losses({**losses, "ent_coef": self.ent_coef_value()})
            self.watchdog.check_parameters([("actor", self.actor.parameters()),
                                            ("critics", self.critic.parameters())])

    def plus_update(self, gradient_steps: int, batch_size: int) -> dict[str, float]:
        """The plus learner's update, ``gradient_steps`` times (one per env step): the paper's
        eqs. (alpha_loss), (q_target) and (q_loss), (policy_loss), (target_update), in SB3's
        order, with the options of `PlusOptions`. Returns the mean losses (no ``actor_loss``
        while the actor is frozen)."""
        o, rb = self.opts, self.replay_buffer
        assert rb is not None
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        base_lr = self.actor.optimizer.param_groups[0]["lr"]
        frozen = self.actor_frozen
        logs: dict[str, list[float]] = {"ent_coef": [], "actor_loss": [], "critic_loss": []}
        for step in range(gradient_steps):
            data: Any = rb.sample(batch_size, env=self._vec_normalize_env)

            # the actor's action at the sampled states, and SAC's entropy estimate there
            actions_pi, log_prob = self.actor.action_log_prob(data.observations)
            log_prob = log_prob.reshape(-1, 1)
            self._diagnose(actions_pi, log_prob)

            # temperature, eq. (alpha_loss): frozen with the actor
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                alpha = th.exp(self.log_ent_coef.detach())
                if not frozen:
                    assert isinstance(self.target_entropy, float)
                    loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                    self.ent_coef_optimizer.zero_grad()
                    loss.backward()
                    self.ent_coef_optimizer.step()
            else:
                alpha = self.ent_coef_tensor
            logs["ent_coef"].append(alpha.item())

            # critics, eqs. (q_target) and (q_loss): the target aggregates the target critics
            # (a random subset with target_critics), keeps the entropy term unless told not
            # to, and with IBRL also bootstraps from the planner's next proposal
            with th.no_grad():
                keep = (th.randperm(len(self.critic.q_networks))[:o.target_critics]
                        if o.target_critics else None)
                rule = "lcb" if (self.loop.bootstrap and o.select_rule == "lcb") else "min"
                next_a, next_lp = self.actor.action_log_prob(data.next_observations)
                q_next = self._target_q(data.next_observations, next_a, keep, rule)
                if o.bootstrap_entropy:
                    q_next = q_next - alpha * next_lp.reshape(-1, 1)
                if self.loop.bootstrap:
                    q_mu = self._target_q(data.next_observations, data.next_planner_actions,
                                          keep, rule)
                    q_next = th.maximum(q_next, q_mu)
                target = data.rewards + (1 - data.dones) * self.gamma * q_next
            current = self.critic(data.observations, data.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target) for q in current)
            assert isinstance(critic_loss, th.Tensor)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            logs["critic_loss"].append(critic_loss.item())

            # actor, eq. (policy_loss): the critics pooled by actor_q; with qfilter_bc a pull
            # toward the planner's action where the critics rate it above the actor's
            if not frozen:
                q_pi = aggregate(th.cat(self.critic(data.observations, actions_pi), dim=1),
                                 o.actor_q)
                actor_loss = (alpha * log_prob - q_pi).mean()
                if o.qfilter_bc > 0:
                    actor_loss = actor_loss + self._qfilter_bc(data, actions_pi, q_pi)
                factor = self.actor_lr(self.actor_updates)
                if factor != 1.0:
                    for group in self.actor.optimizer.param_groups:
                        group["lr"] = base_lr * factor
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()
                self.actor_updates += 1
                logs["actor_loss"].append(actor_loss.item())

            # target critics, eq. (target_update)
            if step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        means = {k: float(np.mean(v)) for k, v in logs.items() if v}
        for key, value in means.items():
            self.logger.record(f"train/{key}", value)
        return {k: means[k] for k in ("actor_loss", "critic_loss") if k in means}

    def _target_q(self, obs: Any, actions: th.Tensor, keep: th.Tensor | None,
                  rule: str) -> th.Tensor:
        q = th.cat(self.critic_target(obs, actions), dim=1)
        if keep is not None:
            q = q[:, keep]
        return aggregate(q, rule, self.opts.select_kappa)

    def _qfilter_bc(self, data: Any, actions_pi: th.Tensor, q_pi: th.Tensor) -> th.Tensor:
        """Q-filtered behaviour cloning (Nair et al. 2018): the squared distance of the actor's
        action to the planner's at the sampled states where the critics (pooled as the actor's
        loss) rate the planner's higher, weighted by ``qfilter_bc`` times the batch's mean |Q|
        (TD3+BC's normalisation), so it switches itself off where the actor is better."""
        mu = data.planner_actions
        with th.no_grad():
            q_mu = aggregate(th.cat(self.critic(data.observations, mu), dim=1), self.opts.actor_q)
            better = (q_mu > q_pi.detach()).float()
            weight = self.opts.qfilter_bc * q_pi.detach().abs().mean()
        dist = ((actions_pi - mu) ** 2).sum(dim=1, keepdim=True)
        return weight * (better * dist).mean()

    def _diagnose(self, actions_pi: th.Tensor, log_prob: th.Tensor) -> None:
        with th.no_grad():
            tanh_term = th.log(1.0 - actions_pi ** 2 + TANH_EPS).sum(dim=1)
            d = self.diag_sums
            d["entropy"] += float(-log_prob.mean())
            d["entropy_tanh"] += float(tanh_term.mean())
            d["saturation"] += float((actions_pi.abs() > SATURATED).float().mean())
            d["n"] += 1

    # -- what a metrics row reads -----------------------------------------------------------------
    def ent_coef_value(self) -> float:
        """The current entropy coefficient alpha."""
        if self.log_ent_coef is not None:
            return float(th.exp(self.log_ent_coef.detach()).item())
        return float(self.ent_coef_tensor.item())

    def episode_losses(self) -> dict[str, float]:
        """Mean actor and critic loss and the plus learner's diagnostics over the updates since
        the last call (NaN without any): ``entropy`` (SAC's estimate -log pi at the sampled
        states), ``entropy_tanh`` (its tanh-Jacobian part), ``saturation`` (share of sampled
        action components beyond 0.99) and ``q_gap`` (the planner's minus the actor's value at
        the Q-selection steps)."""
        s, d = self.loss_sums, self.diag_sums
        out = {"actor_loss": s["actor_loss"] / s["n_actor"] if s["n_actor"] else math.nan,
               "critic_loss": s["critic_loss"] / s["n"] if s["n"] else math.nan}
        for k in ("entropy", "entropy_tanh", "saturation"):
            out[k] = d[k] / d["n"] if d["n"] else math.nan
        out["q_gap"] = d["q_gap"] / d["n_select"] if d["n_select"] else math.nan
        self._clear_sums()
        return out

    # -- checkpoints --------------------------------------------------------------------------------
    def extra_state(self) -> dict[str, Any]:
        """What a checkpoint keeps besides SB3's state: the selection stream, the actor's own
        update count and whether it is frozen."""
        return {"select_rng": self.select_rng.bit_generator.state,
                "actor_updates": self.actor_updates, "actor_frozen": self.actor_frozen}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        if "select_rng" in state:
            self.select_rng.bit_generator.state = state["select_rng"]
        self.actor_updates = int(state.get("actor_updates", 0))
        self.actor_frozen = bool(state.get("actor_frozen", False))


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


def _ent_init(value: str) -> float:
    """The temperature's initial value of SB3's ``ent_coef`` form (``"auto"``: 1.0)."""
    if value.startswith("auto_"):
        return float(value[len("auto_"):])
    return 1.0 if value == "auto" else float(value)


def make_model(config: Config | Resolved, vec_env: DummyVecEnv, *, seed: int,
               method: str | None = None,
               loop: PlannerInLoop | None = None, tensorboard_log: str | None = None) -> HbrlSAC:
    """SAC with the paper's Table: MLP ``hidden`` (256, 256) ReLU, lr 3e-4, buffer 10^4, batch 256,
    gamma 0.99, tau 0.005, automatic temperature (``ent_coef_init``) with target entropy
    -``target_entropy_scale`` dim(A), one update per step, on the CPU; the method is ``method`` or
    ``config.train.method``; ``loop`` the planner in the loop (default none). ``config`` may be
    the `hbrl.resolve.Resolved` record of the run (then ``method`` is its method's)."""
    if isinstance(config, Resolved):
        run = config
        if method is not None and method != run.method.name:
            raise ValueError(f"make_model: method {method!r} is not the resolved run's "
                             f"{run.method.name!r}")
    else:
        run = resolve(config, get_method(method).name if method is not None else None)
    config, m = run.config, run.method  # the method's values of the "auto" fields
    t = config.train
    loop = loop or PlannerInLoop.off()
    learning_starts, warmup = learning_start(config, m)
    policy, policy_kwargs = policy_spec(t, vec_env.observation_space)
    rb_kwargs: dict[str, Any] = {"p_loss": t.p_loss, "seed": seed}
    if loop.bootstrap:
        rb_kwargs["planner_actions"] = True
    if loop.store_proposals:
        rb_kwargs["proposals"] = True
    action_dim = int(np.prod(vec_env.action_space.shape))  # type: ignore[arg-type]  # a Box
    model = HbrlSAC(
        policy, vec_env, learning_rate=t.learning_rate, buffer_size=t.buffer_size,
        learning_starts=learning_starts, batch_size=t.batch_size, tau=t.tau_soft, gamma=t.gamma,
        train_freq=1, gradient_steps=1, ent_coef=ent_coef(t),
        target_entropy=target_entropy(t, action_dim),
        replay_buffer_class=replay_buffer_class(vec_env.observation_space),
        replay_buffer_kwargs=rb_kwargs, policy_kwargs=policy_kwargs,
        tensorboard_log=tensorboard_log, seed=seed, device="cpu", verbose=0,
    )
    model._init_extras(seed, _ent_init(t.ent_coef_init), actor_lr_schedule(t))
    model.random_warmup = warmup
    model.plus, model.loop = m.plus_learner, loop
    model.opts = PlusOptions.from_config(t) if m.plus_learner else PlusOptions()
    model.actor_frozen = m.plus_learner and t.actor_freeze_episodes > 0
    model.critic_hooks = skip_critic_weight_grads(model.critic)
    return model
