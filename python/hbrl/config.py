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

The module is longer than the others (about 570 lines): every field of the paper's Table is
declared, documented and range-checked here, in one place.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np

from hbrl.errors import ConfigError
from hbrl.grid import CNN_MIN, OVERLAP_LEVELS, empty_subregion, pooled_shape, strip_subregions

__all__ = ["PRESETS", "Config", "ConfigError", "EnvConfig", "ExploreConfig", "TrainConfig"]


#: Accepted ranges (docs/model.md, "Accepted ranges"): lengths in metres, other real parameters.
MIN_LENGTH, MAX_LENGTH = 1e-6, 1e12
MIN_PARAM, MAX_PARAM = 1e-12, 1e12
MAX_SCALED_REWARD = 1e38  #: bound on a learner's scaled reward (float32 replay buffer: 3.4e38)

T = TypeVar("T", bound="_Section")

Likelihood = Literal["cumulative", "instant"]
Solver = Literal["pcg", "pcg_tol", "cholesky"]
Backend = Literal["rust", "numpy"]


@dataclass(frozen=True)
class BeliefParams:
    """The belief's 12 parameters (SPEC section 2; defaults are the paper's Table), validated once
    here on construction (and once more in the core, ``BeliefParams::validate``).

    Every invalid value raises ``ValueError`` whose message starts with the field's name.
    It is the ``belief`` field of `EnvConfig` (whose TOML keeps these fields flat in ``[env]``,
    the paper's symbols); `hbrl.belief.LGCPBelief` and ``NumpyBelief`` take one (the core's
    ``Belief`` reads its attributes by name).
    """

    tau: float = 1.0  #: prior precision per cell, > 0
    beta: float = 0.2  #: spatial smoothness (Laplacian weight), >= 0
    n_newton: int = 3  #: Newton iterations per step, >= 1
    n_pcg: int = 8  #: Jacobi-PCG iterations per Newton iteration (solver "pcg"), >= 1
    gamma_v: float = 0.002  #: variance growth per step, >= 0 (0: temporal decay off)
    sigma2_min: float = 0.01  #: variance floor, 0 < sigma2_min <= sigma2_max
    sigma2_max: float = 1.0  #: variance ceiling and prior variance
    likelihood: Likelihood = "cumulative"  #: "cumulative" (default) or "instant"
    solver: Solver = "pcg"  #: "pcg" (paper), "pcg_tol" or "cholesky"
    pcg_tol: float = 1e-10  #: relative residual tolerance of "pcg_tol", > 0
    pcg_max_iter: int = 1000  #: iteration cap of "pcg_tol", >= 1
    backend: Backend = "rust"  #: "rust" (the compiled core) or "numpy" (the reference)

    def __post_init__(self) -> None:
        for name in ("tau", "sigma2_min", "sigma2_max", "pcg_tol"):
            _positive(name, getattr(self, name))
        for name in ("beta", "gamma_v"):
            _nonnegative(name, getattr(self, name))
        for name in ("n_newton", "n_pcg", "pcg_max_iter"):
            _positive_int(name, getattr(self, name))
        if self.sigma2_min > self.sigma2_max:
            raise ValueError(f"sigma2_min: must be <= sigma2_max ({self.sigma2_min} > "
                             f"{self.sigma2_max})")
        _one_of("likelihood", self.likelihood, ("cumulative", "instant"))
        _one_of("solver", self.solver, ("pcg", "pcg_tol", "cholesky"))
        _one_of("backend", self.backend, ("rust", "numpy"))
        for f in dataclasses.fields(self):  # plain Python numbers from here on
            v = getattr(self, f.name)
            if not isinstance(v, str):
                object.__setattr__(self, f.name, int(v) if f.type == "int" else float(v))

    def replace(self, **changes: Any) -> BeliefParams:
        """A copy with ``changes`` (validated again)."""
        return dataclasses.replace(self, **changes)


#: The belief's fields: `EnvConfig` holds them as one `BeliefParams`, its TOML and keywords flat.
BELIEF_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(BeliefParams))




class _Section:
    """Shared behaviour of the config dataclasses: typed coercion, presets, overrides."""

    _presets: ClassVar[dict[str, dict[str, Any]]] = {}
    _section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]  # mixin: self is a dataclass instance at run time, unknown to the mixin's type
            object.__setattr__(self, f.name, _coerce(self._section, f, getattr(self, f.name)))
        self.validate()

    def validate(self) -> None:  # pragma: no cover - overridden
        pass

    @classmethod
    def preset(cls: type[T], name: str = "paper", **overrides: Any) -> T:
        """The named preset (``"paper"`` or ``"small"``) with keyword overrides."""
        if name not in cls._presets:
            raise ConfigError(f"preset: unknown preset {name!r} (choose from {sorted(cls._presets)})")
        return cls.from_dict({**cls._presets[name], **overrides})

    @classmethod
    def from_dict(cls: type[T], values: dict[str, Any], where: str = "") -> T:
        names = {f.name for f in fields(cls)}  # type: ignore[arg-type]  # mixin: cls is a dataclass at run time, unknown to the mixin's type
        for key in values:
            if key not in names:
                hint = _closest(key, names)
                raise ConfigError(
                    f"{_dotted(cls._section, key)}: unknown field{where}"
                    + (f" (did you mean {hint!r}?)" if hint else "")
                )
        return cls(**values)

    def replace(self: T, **changes: Any) -> T:
        return type(self).from_dict({**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):  # type: ignore[arg-type]  # mixin: self is a dataclass instance at run time, unknown to the mixin's type
            v = getattr(self, f.name)
            out[f.name] = list(map(list, v)) if f.name == "subregions" else (
                list(v) if isinstance(v, tuple) else v
            )
        return out


@dataclass(frozen=True)
class EnvConfig(_Section):
    """The system model (paper section "System Model"; SPEC sections 1 to 4).

    Units: metres, steps. Defaults are the paper's Table.
    """

    _section: ClassVar[str] = "env"

    # area, grid and fleet
    Lx: float = 2000.0  #: service area width (m)
    Ly: float = 2000.0  #: service area height (m)
    delta: float = 20.0  #: grid resolution Delta (m)
    N: int = 2  #: number of agents (UAVs)
    T: int = 200  #: episode length (steps)
    r_c: float = 100.0  #: sensing / coverage radius (m)
    d_max: float = 15.0  #: maximum displacement per step and axis (m)
    # subregions A_i
    layout: str = "strips"  #: "strips" (N vertical strips) or "rects" (explicit `subregions`)
    overlap: str = "partial"  #: strip overlap level: "none" 0, "partial" 0.25, "high" 0.5
    subregions: tuple[tuple[float, float, float, float], ...] = ()  #: rects xmin,xmax,ymin,ymax
    init: str = "center"  #: initial positions: "center" of each subregion or "random"
    # demand
    demand: str = "gaussian"  #: "gaussian" hotspots, "raster" file or "points" file
    demand_file: str = ""  #: .npy / .csv raster (Gy, Gx), or CSV of event points x,y (m)
    kde_bandwidth: float = 60.0  #: Gaussian kernel bandwidth for "points" demand (m)
    J_min: int = 3  #: fewest hotspots
    J_max: int = 5  #: most hotspots
    sigma_j_min: float = 80.0  #: smallest hotspot spread (m)
    sigma_j_max: float = 200.0  #: largest hotspot spread (m)
    sigma_h: float = 1.0  #: hotspot diffusion rate (m/step), eq. (hotspot_drift)
    r_b: float = 75.0  #: hotspot displacement bound (m)
    k_sub: int = 4  #: k x k sub-samples per cell for rho_bar, eq. (cell_density)
    scenario_seed: int = -1  #: seed of the base hotspots; -1: the run's seed
    # sensing, eq. (observation_model)
    n_s: int = 100  #: sampling trials per cell and step
    pi_req: float = 0.05  #: request probability
    # the belief (SPEC section 2): one BeliefParams; keywords and TOML give its fields flat
    # (tau, beta, n_newton, n_pcg, gamma_v, sigma2_min, sigma2_max, likelihood, solver, pcg_tol,
    # pcg_max_iter, backend), in this place of [env]
    belief: BeliefParams = field(default_factory=BeliefParams)
    # PathMI planner (section "PathMI Information Score Planning")
    L: int = 5  #: planning horizon (waypoints)
    omega_s: float = 0.1  #: staleness weight
    s_max: float = 0.0  #: staleness normaliser; 0 means T
    # reward, eqs. (reward)-(overlap_penalty)
    w1: float = 5.0  #: service weight
    w2: float = 0.5  #: exploration weight
    w3: float = 1.0  #: coordination weight
    delta_t: float = 0.01  #: travel cost per metre, eq. (travel_cost)
    overlap_penalty: str = "variance"  #: "variance" (paper), "fixed" (1 per cell) or "none"
    # what the policy observes (hbrl.observation; docs/model.md "Observations")
    observation: str = "state"  #: "state" (paper, 3N+4), "patch" (+ k x k belief windows) or "map"
    patch_size: int = 5  #: k, the odd side of each agent's belief window for observation = "patch"

    _presets: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "small": {"Lx": 400.0, "Ly": 400.0, "T": 50, "r_c": 60.0, "d_max": 20.0, "L": 3},
    }

    @property
    def Gx(self) -> int:
        return math.floor(self.Lx / self.delta)

    @property
    def Gy(self) -> int:
        return math.floor(self.Ly / self.delta)

    @property
    def obs_dim(self) -> int:
        """State width 3N + 4, eq. (state_space)."""
        return 3 * self.N + 4

    @property
    def staleness_max(self) -> float:
        return float(self.T) if self.s_max == 0 else self.s_max

    def belief_params(self) -> BeliefParams:
        """The belief's parameters (the ``belief`` field)."""
        return self.belief

    # the belief's fields by their paper symbols (read-only; set them as keywords or in TOML)
    tau = property(lambda self: self.belief.tau, doc="prior precision")
    beta = property(lambda self: self.belief.beta, doc="spatial smoothness")
    n_newton = property(lambda self: self.belief.n_newton, doc="Newton iterations per step")
    n_pcg = property(lambda self: self.belief.n_pcg, doc="PCG iterations per Newton step")
    gamma_v = property(lambda self: self.belief.gamma_v, doc="variance growth rate")
    sigma2_min = property(lambda self: self.belief.sigma2_min, doc="minimum variance")
    sigma2_max = property(lambda self: self.belief.sigma2_max, doc="maximum variance")
    likelihood = property(lambda self: self.belief.likelihood, doc="cumulative or instant")
    solver = property(lambda self: self.belief.solver, doc="pcg, pcg_tol or cholesky")
    pcg_tol = property(lambda self: self.belief.pcg_tol, doc="pcg_tol's relative residual")
    pcg_max_iter = property(lambda self: self.belief.pcg_max_iter, doc="pcg_tol's iteration cap")
    backend = property(lambda self: self.belief.backend, doc="the belief backend: rust or numpy")

    @classmethod
    def from_dict(cls, values: dict[str, Any], where: str = "") -> EnvConfig:
        """As `_Section.from_dict`, with the belief's fields given flat (``tau = 2.0``) or as a
        ``belief`` table; they build the one `BeliefParams`, whose errors name ``env.<field>``."""
        values = dict(values)
        given = values.pop("belief", None)
        belief: dict[str, Any] = {}
        if isinstance(given, BeliefParams):
            belief = dataclasses.asdict(given)
        elif isinstance(given, dict):
            belief = dict(given)
        elif given is not None:
            raise ConfigError(f"env.belief: expected a table of the belief's fields{where}")
        for key in BELIEF_FIELDS:
            if key in values:
                if given is not None and key in belief:
                    raise ConfigError(f"env.{key}: given both flat and in the belief table{where}")
                belief[key] = values.pop(key)
        for key in belief:
            if key not in BELIEF_FIELDS:
                hint = _closest(key, set(BELIEF_FIELDS))
                raise ConfigError(f"env.{key}: unknown field{where}"
                                  + (f" (did you mean {hint!r}?)" if hint else ""))
        coerced = {f.name: _coerce("env", f, belief[f.name]) for f in fields(BeliefParams)
                   if f.name in belief}
        try:
            params = BeliefParams(**coerced)
        except ValueError as exc:  # the message starts with the field's name
            raise ConfigError(f"env.{exc}") from None
        names = {f.name for f in fields(cls)} | set(BELIEF_FIELDS)
        for key in values:
            if key not in names:
                hint = _closest(key, names)
                raise ConfigError(f"env.{key}: unknown field{where}"
                                  + (f" (did you mean {hint!r}?)" if hint else ""))
        return cls(**values, belief=params)

    def to_dict(self) -> dict[str, Any]:
        """The fields, the belief's flat in its place (after ``pi_req``), as TOML holds them."""
        out: dict[str, Any] = {}
        for key, value in super().to_dict().items():
            if key == "belief":
                out.update(dataclasses.asdict(self.belief))
            else:
                out[key] = value
        return out

    def validate(self) -> None:
        s = "env"
        for name in ("Lx", "Ly", "delta", "r_c", "kde_bandwidth", "sigma_j_min", "sigma_j_max"):
            _check(s, name, getattr(self, name) > 0, "must be > 0")
        for name in ("d_max", "sigma_h", "r_b", "omega_s", "w1", "w2", "w3", "delta_t", "s_max"):
            _check(s, name, getattr(self, name) >= 0, "must be >= 0")
        for name in ("N", "T", "n_s", "L", "k_sub", "J_min"):
            _check(s, name, getattr(self, name) >= 1, "must be >= 1")
        _check(s, "J_max", self.J_max >= self.J_min, f"must be >= J_min ({self.J_min})")
        _check(s, "sigma_j_max", self.sigma_j_max >= self.sigma_j_min, "must be >= sigma_j_min")
        _check(s, "delta", self.delta <= min(self.Lx, self.Ly), "must not exceed Lx and Ly")
        _check(s, "r_c", self.r_c >= self.delta, f"must be >= delta ({self.delta})")
        _check(s, "pi_req", 0 < self.pi_req <= 1, "must be in (0, 1]")
        _choice(s, "layout", self.layout, ("strips", "rects"))
        _choice(s, "overlap", self.overlap, ("none", "partial", "high"))
        _choice(s, "init", self.init, ("center", "random"))
        _choice(s, "demand", self.demand, ("gaussian", "raster", "points"))
        _choice(s, "overlap_penalty", self.overlap_penalty, ("variance", "fixed", "none"))
        _choice(s, "observation", self.observation, ("state", "patch", "map"))
        _check(s, "patch_size", self.patch_size >= 1 and self.patch_size % 2 == 1,
               f"must be an odd integer >= 1 (the window is centred on the agent), got {self.patch_size}")
        if self.demand != "gaussian":
            _check(s, "demand_file", bool(self.demand_file), f"is required for demand = {self.demand!r}")
        if self.layout == "rects":
            _check(s, "subregions", len(self.subregions) == self.N,
                   f"needs N = {self.N} rectangles for layout = 'rects', got {len(self.subregions)}")
        for i, r in enumerate(self.subregions):
            _check(s, "subregions", len(r) == 4, f"rectangle {i} needs 4 values xmin,xmax,ymin,ymax")
            x0, x1, y0, y1 = r
            ok = 0 <= x0 < x1 <= self.Lx and 0 <= y0 < y1 <= self.Ly
            _check(s, "subregions", ok, f"rectangle {i} {list(r)} is not inside the area "
                   f"[0, {self.Lx}] x [0, {self.Ly}] with xmin < xmax, ymin < ymax")
        self._validate_ranges()
        self._validate_subregion_cells()

    def _validate_ranges(self) -> None:
        """The ranges the maths needs (docs/model.md, "Accepted ranges")."""
        s = "env"
        for name in ("Lx", "Ly", "delta", "r_c", "d_max", "sigma_h", "r_b", "kde_bandwidth",
                     "sigma_j_min", "sigma_j_max"):
            _check(s, name, getattr(self, name) <= MAX_LENGTH, f"must be <= {MAX_LENGTH:g} m")
        for name in ("delta", "kde_bandwidth", "sigma_j_min"):  # squared spreads stay normal
            _check(s, name, getattr(self, name) >= MIN_LENGTH, f"must be >= {MIN_LENGTH:g} m")
        # gamma_v: eq. (variance predict) clamps at sigma2_max every step, so the growth
        # (1 + gamma_v)^t saturates instead of overflowing, whatever T
        for name in ("tau", "beta", "gamma_v", "sigma2_max", "omega_s", "w1", "w2", "w3",
                     "delta_t"):
            _check(s, name, getattr(self, name) <= MAX_PARAM, f"must be <= {MAX_PARAM:g}")
        for name in ("tau", "sigma2_min"):
            _check(s, name, getattr(self, name) >= MIN_PARAM, f"must be >= {MIN_PARAM:g}")
        _check(s, "scenario_seed", self.scenario_seed >= -1, "must be >= 0, or -1 (the run's seed)")
        # eq. (observation_model): the counts of a cell over an episode and a transferred belief
        _check(s, "n_s", 2 * self.T * self.n_s < 2**53, f"counts up to n_s * 2T = "
               f"{2 * self.T * self.n_s:.3g} per cell are not exact in float64 (must be < 2^53)")

    def step_reward_bound(self) -> float:
        """Upper bound of ``|r|`` of one step, eqs. (reward)-(overlap_penalty): every cell covered,
        ``w1 n_s C + w2 sigma2_max C + w3 (C + delta_t N min(sqrt(2) d_max, diagonal))``."""
        cells = float(self.Gx) * float(self.Gy)
        move = min(math.sqrt(2.0) * self.d_max, math.hypot(self.Lx, self.Ly))
        return (self.w1 * self.n_s * cells + self.w2 * self.sigma2_max * cells
                + self.w3 * (cells + self.delta_t * self.N * move))

    def _validate_subregion_cells(self) -> None:
        """Every subregion holds at least one cell centre (its G_i is not empty)."""
        if self.layout == "rects":
            i = empty_subregion(self.Lx, self.Ly, self.delta, self.N, None, self.subregions)
            _check("env", "subregions", i is None, f"rectangle {i} holds no cell centre of the "
                   f"{self.delta:g} m grid")
            return
        i = empty_subregion(self.Lx, self.Ly, self.delta, self.N, OVERLAP_LEVELS[self.overlap])
        which = "some strips hold" if i == -1 else f"strip {i} holds"
        _check("env", "N", i is None, f"{self.N} strips of width Lx / N = {self.Lx / self.N:.3g} m "
               f"(overlap {self.overlap!r}): {which} no cell centre of the {self.delta:g} m grid; "
               f"lower env.N or env.delta")

    def subregion_rects(self) -> list[tuple[float, float, float, float]]:
        """The agents' subregions A_i (SPEC section 3)."""
        if self.layout == "rects":
            return [tuple(r) for r in self.subregions]  # type: ignore[misc]  # rows were validated to hold four numbers
        return strip_subregions(self.Lx, self.Ly, self.N, OVERLAP_LEVELS[self.overlap])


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
    # evaluation during training (hbrl.train_eval; SPEC section 9): the deterministic policy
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
        `hbrl.experiment.run_name` digests."""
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


# -- helpers ------------------------------------------------------------------------------------

def _dotted(section: str, name: str) -> str:
    return f"{section}.{name}" if section else name


def _check(section: str, name: str, ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError(f"{_dotted(section, name)}: {msg}")


def _choice(section: str, name: str, value: str, allowed: tuple[str, ...]) -> None:
    _check(section, name, value in allowed,
           f"must be one of {', '.join(map(repr, allowed))}, got {value!r}")


def _closest(key: str, names: set[str]) -> str | None:
    import difflib

    m = difflib.get_close_matches(key, sorted(names), n=1, cutoff=0.6)
    return m[0] if m else None


def _ent_coef_ok(value: str) -> bool:
    """SB3's ``ent_coef`` forms: "auto", "auto_<init>" or a fixed number (init, number > 0)."""
    number = value[len("auto_"):] if value.startswith("auto_") else value
    if value == "auto":
        return True
    try:
        x = float(number)
    except ValueError:
        return False
    return math.isfinite(x) and x > 0


def _as_int(name: str, value: Any, alternative: str = "") -> int:
    """``value`` as a 64-bit integer (a whole float is accepted), or ConfigError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{name}: expected an integer{alternative}, got {value!r}")
    if not _is_int64(value):
        raise ConfigError(f"{name}: {_short(value)} is beyond the 64-bit integer range")
    return int(value)


def _coerce(section: str, f: dataclasses.Field[Any], value: Any) -> Any:
    """Coerce TOML/keyword values to the field's declared type, or raise ConfigError."""
    name = _dotted(section, f.name)
    kind = str(f.type)
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        if isinstance(value, int) and not _is_int64(value):
            raise ConfigError(f"{name}: must be finite, got {_short(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{name}: must be finite, got {value!r}")
        return float(value)
    if kind == "int":
        return _as_int(name, value)
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if kind == "int | str":  # a method-dependent count: an integer or "auto"
        return value if value == "auto" else _as_int(name, value, ' or "auto"')
    if kind == "float | str":  # a method-dependent number: a number or "auto"
        if value == "auto":
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                isinstance(value, float) and not math.isfinite(value)):
            raise ConfigError(f'{name}: expected a finite number or "auto", got {_short(value)}')
        return float(value)
    if kind == "bool | str":  # a method-dependent switch: true, false or "auto"
        if not (isinstance(value, bool) or value == "auto"):
            raise ConfigError(f'{name}: expected true, false or "auto", got {value!r}')
        return value
    if kind == "BeliefParams":  # EnvConfig.from_dict builds it; a direct value must be one
        if not isinstance(value, BeliefParams):
            raise ConfigError(f"{name}: expected the belief's parameters, got {_short(value)}")
        return value
    if kind in ("Likelihood", "Solver", "Backend"):  # choices, checked by BeliefParams
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    if f.name == "subregions":
        def number(x: Any) -> bool:
            return isinstance(x, (int, float)) and not isinstance(x, bool) and (
                _is_int64(x) if isinstance(x, int) else math.isfinite(x))

        if not isinstance(value, (list, tuple)) or not all(
            isinstance(r, (list, tuple)) and all(map(number, r)) for r in value
        ):
            raise ConfigError(f"{name}: expected a list of [xmin, xmax, ymin, ymax] (finite numbers)")
        return tuple(tuple(float(x) for x in r) for r in value)
    if f.name == "hidden":
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(h, int) and not isinstance(h, bool) and _is_int64(h) for h in value
        ):
            raise ConfigError(f"{name}: expected a list of integers, got {_short(value)}")
        return tuple(value)
    return value


def _is_int64(value: int) -> bool:
    return -(2**63) <= value < 2**63


def _short(value: Any) -> str:
    """``repr`` of a value cut to 60 characters (a huge integer or list stays one short line)."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _positive(name: str, v: float) -> None:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")


def _nonnegative(name: str, v: float) -> None:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v < 0:
        raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")


def _positive_int(name: str, v: int) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")


def _one_of(name: str, v: str, allowed: tuple[str, ...]) -> None:
    if v not in allowed:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, allowed))}, got {v!r}")
