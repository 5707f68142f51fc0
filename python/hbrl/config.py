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
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import tomllib

__all__ = ["PRESETS", "Config", "ConfigError", "EnvConfig", "ExploreConfig", "TrainConfig"]


class ConfigError(ValueError):
    """An invalid configuration value or file; the message names the field or file."""


T = TypeVar("T", bound="_Section")


class _Section:
    """Shared behaviour of the config dataclasses: typed coercion, presets, overrides."""

    _presets: ClassVar[dict[str, dict[str, Any]]] = {}
    _section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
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
        names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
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
        for f in fields(self):  # type: ignore[arg-type]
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
    # belief (SPEC section 2)
    tau: float = 1.0  #: prior precision
    beta: float = 0.2  #: spatial smoothness
    n_newton: int = 3  #: Newton iterations per step
    n_pcg: int = 8  #: PCG iterations per Newton step
    gamma_v: float = 0.002  #: variance growth rate (0: temporal decay off)
    sigma2_max: float = 1.0  #: maximum variance
    sigma2_min: float = 0.01  #: minimum variance
    likelihood: str = "cumulative"  #: "cumulative" (default) or "instant" (eq. log_posterior)
    solver: str = "pcg"  #: "pcg" (paper), "pcg_tol" or "cholesky"
    backend: str = "rust"  #: belief backend: "rust" or "numpy" (reference)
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

    def validate(self) -> None:
        s = "env"
        for name in ("Lx", "Ly", "delta", "r_c", "tau", "sigma2_max", "sigma2_min", "kde_bandwidth",
                     "sigma_j_min", "sigma_j_max"):
            _check(s, name, getattr(self, name) > 0, "must be > 0")
        for name in ("d_max", "sigma_h", "r_b", "beta", "gamma_v", "omega_s", "w1", "w2", "w3",
                     "delta_t", "s_max"):
            _check(s, name, getattr(self, name) >= 0, "must be >= 0")
        for name in ("N", "T", "n_s", "n_newton", "n_pcg", "L", "k_sub", "J_min"):
            _check(s, name, getattr(self, name) >= 1, "must be >= 1")
        _check(s, "J_max", self.J_max >= self.J_min, f"must be >= J_min ({self.J_min})")
        _check(s, "sigma_j_max", self.sigma_j_max >= self.sigma_j_min, "must be >= sigma_j_min")
        _check(s, "delta", self.delta <= min(self.Lx, self.Ly), "must not exceed Lx and Ly")
        _check(s, "r_c", self.r_c >= self.delta, f"must be >= delta ({self.delta})")
        _check(s, "pi_req", 0 < self.pi_req <= 1, "must be in (0, 1]")
        _check(s, "sigma2_min", self.sigma2_min <= self.sigma2_max, "must be <= sigma2_max")
        _choice(s, "layout", self.layout, ("strips", "rects"))
        _choice(s, "overlap", self.overlap, ("none", "partial", "high"))
        _choice(s, "init", self.init, ("center", "random"))
        _choice(s, "demand", self.demand, ("gaussian", "raster", "points"))
        _choice(s, "likelihood", self.likelihood, ("cumulative", "instant"))
        _choice(s, "solver", self.solver, ("pcg", "pcg_tol", "cholesky"))
        _choice(s, "backend", self.backend, ("rust", "numpy"))
        _choice(s, "overlap_penalty", self.overlap_penalty, ("variance", "fixed", "none"))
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

    def subregion_rects(self) -> list[tuple[float, float, float, float]]:
        """The agents' subregions A_i (SPEC section 3)."""
        from hbrl.grid import OVERLAP_LEVELS, strip_subregions

        if self.layout == "rects":
            return [tuple(r) for r in self.subregions]  # type: ignore[misc]
        return strip_subregions(self.Lx, self.Ly, self.N, OVERLAP_LEVELS[self.overlap])


@dataclass(frozen=True)
class ExploreConfig(_Section):
    """Phase 1 (Algorithm 1): the planner and the number of warm-start episodes K_w."""

    _section: ClassVar[str] = "explore"

    K_w: int = 30  #: warm-start episodes
    planner: str = "pathmi"  #: "pathmi", "ucb", "lawnmower" or "random"
    kappa: float = 2.0  #: UCB exploration constant (Appendix A)

    _presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {}, "small": {"K_w": 3}}

    def validate(self) -> None:
        _check("explore", "K_w", self.K_w >= 1, "must be >= 1")
        _check("explore", "kappa", self.kappa >= 0, "must be >= 0")
        _choice("explore", "planner", self.planner, ("pathmi", "ucb", "lawnmower", "random"))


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

    _presets: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {},
        "small": {"K": 8, "batch_size": 64, "hidden": (64, 64), "bc_epochs": 5,
                  "checkpoint_every": 2, "learning_starts": 20},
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
        from hbrl.methods import method_names  # the one method registry

        _choice(s, "method", self.method, method_names())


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

    @classmethod
    def preset(cls, name: str = "paper") -> Config:
        if name not in PRESETS:
            raise ConfigError(f"preset: unknown preset {name!r} (choose from {list(PRESETS)})")
        return cls(EnvConfig.preset(name), ExploreConfig.preset(name), TrainConfig.preset(name), name)

    def override(self, values: dict[str, Any], where: str = "") -> Config:
        """Field-by-field override from a nested dict ``{"env": {...}, "train": {...}}``."""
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


def _coerce(section: str, f: dataclasses.Field[Any], value: Any) -> Any:
    """Coerce TOML/keyword values to the field's declared type, or raise ConfigError."""
    name = _dotted(section, f.name)
    kind = str(f.type)
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{name}: must be finite, got {value!r}")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return int(value)
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    if f.name == "subregions":
        try:
            return tuple(tuple(float(x) for x in r) for r in value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected a list of [xmin, xmax, ymin, ymax]") from None
    if f.name == "hidden":
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(h, int) and not isinstance(h, bool) for h in value
        ):
            raise ConfigError(f"{name}: expected a list of integers, got {value!r}")
        return tuple(value)
    return value
