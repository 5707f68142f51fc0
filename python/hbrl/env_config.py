"""The system model's configuration: `EnvConfig` (the paper's Table, SPEC sections 1 to 4) and
the belief's parameters `BeliefParams` (SPEC section 2) nested in it.

Importable from `hbrl.config` too; imports nothing from hbrl but `hbrl.errors`, the grid's
geometry and `hbrl.config_fields`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Literal

from hbrl.config_fields import (
    MAX_LENGTH,
    MAX_PARAM,
    MIN_LENGTH,
    MIN_PARAM,
    _check,
    _choice,
    _closest,
    _coerce,
    _nonnegative,
    _one_of,
    _positive,
    _positive_int,
    _Section,
    _short,
)
from hbrl.errors import ConfigError
from hbrl.model.grid import OVERLAP_LEVELS, empty_subregion, strip_subregions

__all__ = ["BELIEF_FIELDS", "U_BOUND", "Backend", "BeliefParams", "EnvConfig", "Likelihood",
           "Solver"]

#: Bound on the log-intensity: exponent arguments and ``u`` itself are clamped to
#: ``[-U_BOUND, U_BOUND]`` so that ``exp(u)`` stays finite for any count (documented deviation; it
#: never binds for counts below ~1e13). The core and the NumPy reference share it.
U_BOUND = 30.0


Likelihood = Literal["cumulative", "instant"]
Solver = Literal["pcg", "pcg_tol", "cholesky"]
Backend = Literal["rust", "numpy"]


@dataclass(frozen=True)
class BeliefParams:
    """The belief's 12 parameters (SPEC section 2; defaults are the paper's Table), validated once
    here on construction (and once more in the core, ``BeliefParams::validate``).

    Every invalid value raises ``ValueError`` whose message starts with the field's name.
    It is the ``belief`` field of `EnvConfig` (whose TOML keeps these fields flat in ``[env]``,
    the paper's symbols); `hbrl.model.belief.LGCPBelief` and ``NumpyBelief`` take one (the core's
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
    # what the policy observes (hbrl.envs.observation; docs/model.md "Observations")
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

    def _coerce_field(self, f: dataclasses.Field[Any], value: Any) -> Any:
        if f.name == "belief":  # from_dict builds it; a direct value must be one
            if not isinstance(value, BeliefParams):
                raise ConfigError(f"env.belief: expected the belief's parameters, got "
                                  f"{_short(value)}")
            return value
        return super()._coerce_field(f, value)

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
