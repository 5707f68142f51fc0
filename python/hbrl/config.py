"""Configuration: the paper's Table "Simulation and Algorithm Parameters" as validated dataclasses.

Field names are the paper's symbols (``N, T, Lx, Ly, delta, r_c, d_max, tau, beta, gamma_v, w1, w2,
w3, ...``). `EnvConfig` is the system model (used by the environment and Phase 1), `ExploreConfig`
Phase 1, `TrainConfig` Phase 2 (SAC). `Config` bundles the three and is what TOML files and run
directories hold::

    [env]           # any EnvConfig field
    N = 3
    [explore]
    K_w = 30
    [train]
    K = 200

Presets: ``"paper"`` (the Table) and ``"small"`` (a 400 x 400 m map, 20 x 20 cells, T = 50: every
command in seconds; used by tests, CI and the README). Every invalid value raises `ConfigError`
(a ``ValueError``) whose message starts with the field name.

Every field of the paper's Table is declared, documented and range-checked in one place per
section: `EnvConfig` and `BeliefParams` in `hbrl.env_config`, `ExploreConfig`, `TrainConfig` and
`Config` here, their coercion and checks in `hbrl.config_fields`; every name is importable from
here. The config imports nothing above `hbrl.errors` and the grid's geometry: the checks against
the method and planner registries and the ``"auto"`` fields are `hbrl.resolve`.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from hbrl.config_fields import (
    MAX_LENGTH,
    MAX_PARAM,
    MAX_SCALED_REWARD,
    MIN_LENGTH,
    MIN_PARAM,
    _check,
    _choice,
    _ent_coef_ok,
    _Section,
    _short,
)
from hbrl.env_config import (
    BELIEF_FIELDS,
    U_BOUND,
    Backend,
    BeliefParams,
    EnvConfig,
    Likelihood,
    Solver,
)
from hbrl.errors import ConfigError
from hbrl.model.grid import CNN_MIN, pooled_shape

__all__ = ["BELIEF_FIELDS", "MAX_LENGTH", "MAX_PARAM", "MAX_SCALED_REWARD", "MIN_LENGTH",
           "MIN_PARAM", "PRESETS", "U_BOUND", "Backend", "BeliefParams", "Config", "ConfigError", "EnvConfig",
           "ExploreConfig", "Likelihood", "Solver", "TrainConfig"]


@dataclass(frozen=True)
class ExploreConfig(_Section):
    """Phase 1 (Algorithm 1): the planner and the number of warm-start episodes K_w."""

    _section: ClassVar[str] = "explore"

    K_w: int = 30  #: warm-start episodes
    #: a name of `hbrl.planners.planner_names` ("pathmi", "ucb", ...), or "auto": the method's
    #: own demonstrator (its ``explore.planner`` in `hbrl.methods.Method.defaults`: PathMI,
    #: pathmi_service for hbrl_plus; resolved by `hbrl.resolve`)
    planner: str = "auto"
    kappa: float = 2.0  #: UCB exploration constant (Appendix A)
    #: pathmi_service: weight of the expected service along a candidate path (docs/model.md)
    service_weight: float = 1.0
    hover: bool = True  #: pathmi_service: add the ninth candidate, hovering in place

    _presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {}, "small": {"K_w": 3}}

    def validate(self) -> None:
        _check("explore", "K_w", self.K_w >= 1, "must be >= 1")
        _check("explore", "kappa", self.kappa >= 0, "must be >= 0")
        _check("explore", "service_weight", self.service_weight >= 0, "must be >= 0")


@dataclass(frozen=True)
class TrainConfig(_Section):
    """Phase 2 (Algorithm 2): SAC hyperparameters of the paper's Table, transfer channels, p_loss."""

    _section: ClassVar[str] = "train"

    K: int = 200  #: total episodes, including the K_w warm-start episodes
    method: str = "hbrl"  #: a name of `hbrl.methods.METHODS`
    learning_rate: float = 3e-4
    buffer_size: int = 10_000
    batch_size: int = 256
    gamma: float = 0.99
    tau_soft: float = 0.005
    hidden: tuple[int, ...] = (256, 256)
    learning_starts: int = 100  #: random steps before learning (pure SAC); see docs/training.md
    reward_scale: float = 0.01  #: reward multiplier seen by the learner only
    p_loss: float = 0.0  #: probability that one of SAC's own transitions is dropped
    bc_epochs: int = 50  #: behaviour-cloning epochs over the buffer
    bc_batch_size: int = 256
    bc_learning_rate: float = 1e-3
    checkpoint_every: int = 10  #: episodes between checkpoints
    torch_threads: int = 0  #: torch intra-op threads; 0: all cores (env steps and updates alternate)
    # SAC options of every SAC method (docs/training.md "hbrl_plus"); defaults: SB3's SAC as above
    ent_coef_init: str = "auto"  #: SB3's ent_coef: "auto" (init 1.0), "auto_<init>" or a number
    #: LayerNorm after each hidden layer of the critics (RLPD); "auto": the method's default
    #: (`hbrl.methods.Method.defaults`: on for hbrl_plus, as its ablation chose; off otherwise)
    critic_layer_norm: bool | str = "auto"
    #: critics (Q networks), the target the min over them; "auto": the method's default (10 for
    #: hbrl_plus, as its ablation chose; SB3's 2 otherwise)
    n_critics: int | str = "auto"
    #: Dropout rate of the critics' hidden layers, before each LayerNorm (DroQ: 0.01); needs
    #: LayerNorm critics; 0: none
    critic_dropout: float = 0.0
    #: how the policy reads the "map" channels: "cnn" (SB3's NatureCNN, shared by the critics),
    #: "flatten" (SB3's default for float maps: into the MLP, one wide first layer per critic) or
    #: "auto": "cnn" when the pooled maps are at least 36 x 36 (NatureCNN's minimum), else "flatten"
    map_extractor: str = "auto"
    # hbrl_plus only (docs/training.md "hbrl_plus"); the defaults are its documented base
    demo_ratio: float = 0.5  #: share of each minibatch from the never-evicted demo buffer (RLPD)
    demo_decay_episodes: int = 0  #: SAC episodes over which demo_ratio decays to 0; 0: constant
    #: behaviour-cloning pre-training of the actor before SAC (off: the ablation's choice)
    bc_pretrain: bool = False
    offline_updates: int = 1000  #: SAC updates on the demonstrations before the first env step
    planner_in_loop: str = "q_select"  #: "off", "q_select" (IBRL) or "roll_in" (Jump-Start RL)
    roll_in_steps: int = 50  #: roll_in: steps the planner flies at the start of each episode
    roll_in_decay_episodes: int = 20  #: roll_in: SAC episodes over which h shrinks to 0; 0: fixed
    # evaluation during training (hbrl.training.train_eval; SPEC section 9): the deterministic policy
    eval_every: int = 10  #: episodes (Phase 1 counted) between evaluations, and at the end; 0: none
    eval_episodes: int = 5  #: deterministic episodes per evaluation, on the evaluation scenarios
    #: SAC's target entropy is -target_entropy_scale * dim(A) (the paper: 1, SB3's "auto"; RLPD
    #: 0.5); "auto": the method's (`hbrl.methods.Method.defaults`), for every SAC method
    target_entropy_scale: float | str = "auto"
    # the plus learner only (hbrl_plus, sac_plus; docs/training.md "The plus learner"): the update
    # rule's options, each a named level of the warm-start study (docs/results.md)
    bootstrap_entropy: bool = True  #: the critic target keeps SAC's -alpha log pi(a'|s') term
    target_critics: int = 0  #: critics the target's min runs over, a random subset (RLPD: 2); 0: all
    actor_q: str = "min"  #: the actor's value of its action: "min" over the critics, or "mean" (RLPD)
    #: which critics compare the actor's and the planner's proposals: "online" or "target" (IBRL)
    select_critics: str = "online"
    #: how they compare: "max" (the larger min-over-critics value), "lcb" (the larger mean - kappa
    #: sd over the critics) or "soft" (sampled with probability softmax(beta Q), while training)
    select_rule: str = "max"
    select_kappa: float = 1.0  #: "lcb": standard deviations below the critics' mean
    select_beta: float = 1.0  #: "soft": inverse temperature of the selection (1 / Q units)
    ent_reset: bool = False  #: reset the temperature to its initial value when the actor takes over
    #: critic-first warm-up: SAC episodes in which the planner flies and only the critics learn
    actor_freeze_episodes: int = 0
    actor_warmup_updates: int = 0  #: after the freeze: updates over which the actor's lr ramps up
    #: Q-filtered behaviour cloning: weight of the pull of the actor toward the planner's action
    #: where the critics rate that action higher (scaled by the batch's mean |Q|, as TD3+BC)
    qfilter_bc: float = 0.0

    _presets: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "small": {"K": 8, "batch_size": 64, "hidden": (64, 64), "bc_epochs": 5,
                  "checkpoint_every": 2, "learning_starts": 20, "offline_updates": 100,
                  "eval_every": 4, "eval_episodes": 2},
    }

    def validate(self) -> None:
        s = "train"
        for name in ("K", "buffer_size", "batch_size", "bc_epochs", "bc_batch_size",
                     "checkpoint_every"):
            _check(s, name, getattr(self, name) >= 1, "must be >= 1")
        _check(s, "torch_threads", self.torch_threads >= 0, "must be >= 0 (0: all cores)")
        _check(s, "learning_starts", self.learning_starts >= 0, "must be >= 0")
        for name in ("learning_rate", "bc_learning_rate", "reward_scale"):
            _check(s, name, getattr(self, name) > 0, "must be > 0")
        _check(s, "gamma", 0 < self.gamma < 1, "must be in (0, 1)")
        _check(s, "tau_soft", 0 < self.tau_soft <= 1, "must be in (0, 1]")
        _check(s, "p_loss", 0 <= self.p_loss < 1, "must be in [0, 1)")
        _check(s, "hidden", len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
               "must be a non-empty list of positive layer widths")
        _check(s, "batch_size", self.batch_size <= self.buffer_size,
               f"{self.batch_size} exceeds train.buffer_size = {self.buffer_size} (a batch is drawn "
               "from the replay buffer)")
        for name in ("learning_rate", "bc_learning_rate", "reward_scale"):
            _check(s, name, getattr(self, name) <= MAX_PARAM, f"must be <= {MAX_PARAM:g}")
        _check(s, "ent_coef_init", _ent_coef_ok(self.ent_coef_init),
               f"must be 'auto', 'auto_<value>' or a number, the value > 0, "
               f"got {self.ent_coef_init!r}")
        _check(s, "n_critics", self.n_critics == "auto" or int(self.n_critics) >= 1,
               'must be >= 1 (or "auto")')
        _check(s, "demo_ratio", 0 <= self.demo_ratio <= 1, "must be in [0, 1]")
        for name in ("demo_decay_episodes", "offline_updates", "roll_in_steps",
                     "roll_in_decay_episodes"):
            _check(s, name, getattr(self, name) >= 0, "must be >= 0")
        _choice(s, "planner_in_loop", self.planner_in_loop, ("off", "q_select", "roll_in"))
        for name in ("eval_every", "target_critics", "actor_freeze_episodes",
                     "actor_warmup_updates"):
            _check(s, name, getattr(self, name) >= 0, "must be >= 0")
        _check(s, "eval_episodes", self.eval_episodes >= 1, "must be >= 1")
        _check(s, "target_entropy_scale", self.target_entropy_scale == "auto"
               or 0 <= float(self.target_entropy_scale) <= MAX_PARAM,
               f'must be in [0, {MAX_PARAM:g}] (or "auto")')
        _choice(s, "actor_q", self.actor_q, ("min", "mean"))
        _choice(s, "select_critics", self.select_critics, ("online", "target"))
        _choice(s, "select_rule", self.select_rule, ("max", "lcb", "soft"))
        for name in ("select_kappa", "qfilter_bc"):
            _check(s, name, 0 <= getattr(self, name) <= MAX_PARAM, f"must be in [0, {MAX_PARAM:g}]")
        _check(s, "select_beta", 0 < self.select_beta <= MAX_PARAM, f"must be in (0, {MAX_PARAM:g}]")
        _check(s, "critic_dropout", 0 <= self.critic_dropout < 1, "must be in [0, 1)")
        _check(s, "critic_dropout", self.critic_dropout == 0 or self.critic_layer_norm is not False,
               "needs LayerNorm critics (train.critic_layer_norm = true or \"auto\"), as DroQ")
        n = self.n_critics
        _check(s, "target_critics", n == "auto" or self.target_critics <= int(n),
               f"{self.target_critics} exceeds train.n_critics = {n}")
        _choice(s, "map_extractor", self.map_extractor, ("auto", "cnn", "flatten"))


PRESETS = ("paper", "small")


@dataclass(frozen=True)
class Config:
    """The whole configuration of a run: ``env``, ``explore`` and ``train`` sections."""

    env: EnvConfig = field(default_factory=EnvConfig)
    explore: ExploreConfig = field(default_factory=ExploreConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    preset_name: str = "paper"

    SECTIONS: ClassVar[dict[str, type[_Section]]] = {
        "env": EnvConfig, "explore": ExploreConfig, "train": TrainConfig,
    }

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Checks across sections: "cnn" maps fit NatureCNN; scaled rewards fit float32 (the
        checks against the method and planner registries are `hbrl.resolve.check`)."""
        if self.env.observation == "map" and self.train.map_extractor == "cnn":
            h, w = pooled_shape(self.env.Gy, self.env.Gx)
            _check("train", "map_extractor", min(h, w) >= CNN_MIN,
                   f'"cnn" needs maps of at least {CNN_MIN} x {CNN_MIN} cells, this grid pools to '
                   f'{h} x {w} (use "flatten" or "auto")')
        scaled = self.train.reward_scale * self.env.step_reward_bound()
        _check("train", "reward_scale", scaled <= MAX_SCALED_REWARD,
               f"scaled step rewards may reach {scaled:.3g}, beyond the float32 replay buffer "
               f"(must stay <= {MAX_SCALED_REWARD:g}); lower it or env.w1, env.w2, env.w3")

    # The method and planner registries sit above this module: what needs them (the names of
    # train.method and explore.planner, learning_starts against the method, the "auto" fields)
    # is `hbrl.resolve`. These two delegate to it, for callers of the config's own API.

    @property
    def planner(self) -> str:
        """The Phase-1 planner that runs (`hbrl.resolve.planner`): ``explore.planner``, or with
        ``"auto"`` the method's (PathMI; pathmi_service for hbrl_plus)."""
        from hbrl import resolve

        return resolve.planner(self)

    def resolved(self) -> Config:
        """This config with every ``"auto"`` field replaced by the method's value
        (`hbrl.resolve.resolved`): what a run writes as its config and runs with."""
        from hbrl import resolve

        return resolve.resolved(self)

    @classmethod
    def preset(cls, name: str = "paper") -> Config:
        if name not in PRESETS:
            raise ConfigError(f"preset: unknown preset {name!r} (choose from {list(PRESETS)})")
        return cls(EnvConfig.preset(name), ExploreConfig.preset(name), TrainConfig.preset(name), name)

    def override(self, values: dict[str, Any], where: str = "") -> Config:
        """Field-by-field override from a nested dict ``{"env": {...}, "train": {...}}``."""
        if not isinstance(values, dict):
            raise ConfigError(f"config: expected a table of sections{where}, got {_short(values)}")
        parts: dict[str, Any] = {}
        for key, sub in values.items():
            if key == "preset":
                continue
            if key not in self.SECTIONS:
                raise ConfigError(
                    f"{key}: unknown section{where} (sections: {', '.join(self.SECTIONS)})"
                )
            if not isinstance(sub, dict):
                raise ConfigError(f"{key}: expected a table [{key}]{where}")
            current = getattr(self, key)
            parts[key] = type(current).from_dict({**current.to_dict(), **sub}, where)
        return dataclasses.replace(self, **parts)

    @classmethod
    def load(cls, path: str | Path | None = None, preset: str | None = None) -> Config:
        """Resolve a config: ``preset`` (or the file's ``preset`` key, or "paper"), then the
        TOML file's fields on top."""
        values: dict[str, Any] = {}
        if path is not None:
            p = Path(path)
            try:
                values = tomllib.loads(p.read_text(encoding="utf-8"))
            except FileNotFoundError:
                raise ConfigError(f"{p}: config file not found") from None
            except (OSError, UnicodeDecodeError) as exc:
                raise ConfigError(f"{p}: cannot read config file ({exc})") from None
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(f"{p}: not valid TOML ({exc})") from None
        name = preset or values.get("preset") or "paper"
        if not isinstance(name, str):
            raise ConfigError("preset: must be a string")
        where = f" in {path}" if path is not None else ""
        cfg = cls.preset(name).override(values, where)
        demand_file = cfg.env.demand_file
        if path is not None and demand_file and not Path(demand_file).is_absolute():
            # a relative demand file is relative to the config file that names it
            cfg = cfg.override({"env": {"demand_file": str((Path(path).parent / demand_file).resolve())}})
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return {"preset": self.preset_name, "env": self.env.to_dict(),
                "explore": self.explore.to_dict(), "train": self.train.to_dict()}

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    def changed_fields(self, reference: dict[str, dict[str, Any]] | None = None
                       ) -> dict[str, Any]:
        """The fields whose values differ from ``reference`` (``{section: {field: value}}``;
        default: the declared defaults), by section, with the preset's name: what
        `hbrl.sweeps.experiment.run_name` digests."""
        changed: dict[str, Any] = {"preset": self.preset_name}
        for name, section in (("env", self.env), ("explore", self.explore), ("train", self.train)):
            default = (reference or {}).get(name) or type(section)().to_dict()
            values = {k: v for k, v in section.to_dict().items() if v != default.get(k)}
            if values:
                changed[name] = values
        return changed

    @classmethod
    def from_toml(cls, text: str, where: str = "") -> Config:
        try:
            values = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{where or 'config'}: not valid TOML ({exc})") from None
        return cls.preset(values.get("preset", "paper")).override(values, where)
