"""The ground-truth demand field rho and its cell averages rho_bar (paper "Spatial Demand Model").

Three sources, one interface (`Demand.reset`, `Demand.step`, `Demand.rho_bar`):

* `GaussianHotspots`: eq. (density_field) with the bounded random walk of eq. (hotspot_drift). The
  scenario (base centres, spreads, J) is drawn once from the scenario seed; each episode starts from
  the base centres plus a perturbation N(0, (r_b/5)^2) per coordinate clipped to +-r_b (SPEC 3).
* `RasterDemand`: a user's ``(Gy, Gx)`` density map (``.npy`` or CSV), static.
* `points_demand`: a Gaussian kernel density of event coordinates from a CSV, static.

All fields are normalised to [0, 1]. ``rho_bar`` (eq. cell_density) averages rho over a k x k
sub-grid of points in each cell. A Gaussian is separable, so for each hotspot the cell averages are
an outer product of a row profile and a column profile; the whole field is one ``(Gy, J) @ (J, Gx)``
product per step instead of ``J * Gy * Gx * k^2`` exponentials.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from hbrl.config import EnvConfig
from hbrl.errors import ConfigError
from hbrl.model.grid import Grid
from hbrl.storage.filecheck import read_npy

__all__ = ["Demand", "GaussianHotspots", "RasterDemand", "load_raster", "make_demand",
           "points_demand"]


class Demand:
    """Interface: a demand field over a grid, possibly drifting within an episode."""

    rho_bar: NDArray[np.float64]  #: (Gy, Gx) cell-averaged normalised density in [0, 1]

    def rho_bar_at(self, cells: NDArray[np.int64]) -> NDArray[np.float64]:
        """``rho_bar`` at some cells (flat indices): what sensing needs each step."""
        return self.rho_bar.ravel()[cells]

    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode (draws the per-episode perturbation from ``rng``)."""

    def step(self, rng: np.random.Generator) -> None:
        """Advance one step (hotspot drift)."""


def _subsample_offsets(k: int, delta: float) -> NDArray[np.float64]:
    return (np.arange(k) + 0.5) / k * delta


class GaussianHotspots(Demand):
    """Mixture of J Gaussian hotspots with equal weights, eqs. (density_field), (hotspot_drift).

    Attributes: ``base`` ``(J, 2)`` base centres mu_j^(0) (m), ``sigma`` ``(J,)`` spreads (m),
    ``centres`` ``(J, 2)`` current centres (m), ``rho_max`` the episode's normaliser.
    """

    def __init__(self, cfg: EnvConfig, grid: Grid, scenario_rng: np.random.Generator) -> None:
        self.grid, self.k = grid, cfg.k_sub
        self.sigma_h, self.r_b = cfg.sigma_h, cfg.r_b
        J = int(scenario_rng.integers(cfg.J_min, cfg.J_max + 1))
        # centres uniform over G: uniform over the cells of G, then uniform inside the cell
        cells = np.flatnonzero(grid.mask.ravel())
        pick = scenario_rng.choice(cells, size=J, replace=True)
        iy, ix = np.divmod(pick, grid.gx)
        jitter = scenario_rng.uniform(0.0, 1.0, size=(J, 2))
        self.base = np.stack([(ix + jitter[:, 0]) * grid.delta, (iy + jitter[:, 1]) * grid.delta],
                             axis=1)
        self.sigma = scenario_rng.uniform(cfg.sigma_j_min, cfg.sigma_j_max, size=J)
        off = _subsample_offsets(self.k, grid.delta)
        # sub-sample coordinates: (Gx, k) and (Gy, k)
        self._xs = (np.arange(grid.gx) * grid.delta)[:, None] + off[None, :]
        self._ys = (np.arange(grid.gy) * grid.delta)[:, None] + off[None, :]
        self.centres = self.base.copy()
        self.rho_max = 1.0
        self._rho_bar: NDArray[np.float64] | None = None  # the full field, made when asked for
        self._axes: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None

    @property
    def J(self) -> int:
        return int(self.sigma.size)

    def _profiles(self, cols: NDArray[np.int64] | slice = slice(None),
                  rows: NDArray[np.int64] | slice = slice(None)
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Per-hotspot sub-sample profiles of some columns and rows: ``px`` (J, cols, k),
        ``py`` (J, rows, k)."""
        s2 = 2.0 * self.sigma[:, None, None] ** 2
        px = np.exp(-((self._xs[cols][None] - self.centres[:, 0, None, None]) ** 2) / s2)
        py = np.exp(-((self._ys[rows][None] - self.centres[:, 1, None, None]) ** 2) / s2)
        return px, py

    @property
    def rho_bar(self) -> NDArray[np.float64]:  # type: ignore[override]  # a cached property where the base declares a method
        """Eq. (cell_density) on the whole grid: the mean over the k x k sub-grid of a separable
        Gaussian is (mean over x) * (mean over y), so the field is ``(Gy, J) @ (J, Gx)``."""
        if self._rho_bar is None:
            px, py = self._profiles()
            ax, ay = px.mean(axis=2), py.mean(axis=2)  # (J, Gx), (J, Gy)
            self._rho_bar = np.minimum((ay.T @ ax) / self.rho_max, 1.0)
        return self._rho_bar

    def rho_bar_at(self, cells: NDArray[np.int64]) -> NDArray[np.float64]:
        """Eq. (cell_density) at some cells only: the separable factors (mean over the
        sub-samples of each column and each row, ``(J, Gx)`` and ``(J, Gy)``, cached until the
        hotspots move) multiplied at just those cells."""
        if self._rho_bar is not None or cells.size == 0:
            return self.rho_bar.ravel()[cells]
        if self._axes is None:
            px, py = self._profiles()
            self._axes = (px.mean(axis=2), py.mean(axis=2))
        ax, ay = self._axes
        iy, ix = np.divmod(cells, self.grid.gx)
        return np.minimum((ay[:, iy] * ax[:, ix]).sum(axis=0) / self.rho_max, 1.0)

    def reset(self, rng: np.random.Generator) -> None:
        pert = np.clip(rng.normal(0.0, self.r_b / 5.0, size=self.base.shape), -self.r_b, self.r_b)
        self.centres = self.base + pert
        px, py = self._profiles()
        # rho_max: maximum of the mixture over all sub-samples of the grid, held for the episode
        J = self.J
        full = py.reshape(J, -1).T @ px.reshape(J, -1)  # (Gy*k, Gx*k)
        self.rho_max = float(full.max()) if full.size else 1.0
        if self.rho_max <= 0.0:
            self.rho_max = 1.0
        self._rho_bar = None
        self._axes = None

    def step(self, rng: np.random.Generator) -> None:
        # eq. (hotspot_drift): bounded random walk, box clip to mu^(0) +- r_b
        eps = rng.normal(size=self.centres.shape)
        self.centres = np.clip(self.centres + self.sigma_h * eps, self.base - self.r_b,
                               self.base + self.r_b)
        self._rho_bar = None
        self._axes = None


class RasterDemand(Demand):
    """A static, user-supplied density map normalised by its maximum."""

    def __init__(self, rho_bar: NDArray[np.float64]) -> None:
        self.rho_bar = rho_bar


def load_raster(path: str | Path, shape: tuple[int, int]) -> NDArray[np.float64]:
    """Read a ``(Gy, Gx)`` density from ``.npy`` or CSV, check it and normalise it to [0, 1]."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: demand file not found")
    try:
        if p.suffix.lower() == ".npy":
            a = read_npy(p)  # its header's dtype and shape checked against its size first
        else:
            a = np.loadtxt(_data_lines(p, "demand raster", 0), delimiter=",", ndmin=2)
    except ConfigError:
        raise
    except (ValueError, OSError) as exc:
        raise ConfigError(f"{p}: cannot read demand raster ({exc})") from None
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        raise ConfigError(f"{p}: demand raster must be numeric, got dtype {a.dtype}")
    if a.shape != shape:
        raise ConfigError(f"{p}: demand raster must have the grid's shape {shape} (Gy, Gx), "
                          f"got {a.shape}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise ConfigError(f"{p}: demand raster holds non-finite values")
    if (a < 0).any():
        raise ConfigError(f"{p}: demand raster holds negative values")
    if a.max() <= 0:
        raise ConfigError(f"{p}: demand raster is zero everywhere")
    return a / a.max()


def points_demand(path: str | Path, grid: Grid, bandwidth: float, k: int) -> NDArray[np.float64]:
    """Gaussian kernel density of event points (CSV columns x, y in metres; a header line is
    allowed), averaged over the k x k sub-grid of each cell and normalised to [0, 1]."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: demand file not found")
    try:
        pts = np.loadtxt(_data_lines(p, "demand points", None), delimiter=",", ndmin=2)
    except ConfigError:
        raise
    except (ValueError, OSError) as exc:
        raise ConfigError(f"{p}: cannot read demand points ({exc})") from None
    if pts.ndim != 2 or pts.shape[1] < 2 or pts.shape[0] < 1:
        raise ConfigError(f"{p}: demand points need at least one row with columns x, y")
    pts = pts[:, :2]
    if not np.isfinite(pts).all():
        raise ConfigError(f"{p}: demand points hold non-finite values")
    if (pts < 0).any() or (pts[:, 0] > grid.Lx).any() or (pts[:, 1] > grid.Ly).any():
        raise ConfigError(f"{p}: demand points must lie inside the area [0, {grid.Lx}] x "
                          f"[0, {grid.Ly}] m")
    off = _subsample_offsets(k, grid.delta)
    xs = (np.arange(grid.gx) * grid.delta)[:, None] + off[None, :]
    ys = (np.arange(grid.gy) * grid.delta)[:, None] + off[None, :]
    s2 = 2.0 * bandwidth**2
    ax = np.exp(-((xs[None] - pts[:, 0, None, None]) ** 2) / s2).mean(axis=2)  # (P, Gx)
    ay = np.exp(-((ys[None] - pts[:, 1, None, None]) ** 2) / s2).mean(axis=2)  # (P, Gy)
    rho = ay.T @ ax
    if not rho.max() > 0:  # every kernel underflows at every sub-sample
        raise ConfigError(f"env.kde_bandwidth: {bandwidth:g} m is too small for the {grid.delta:g} m "
                          f"grid: the density of {p} is zero at every sub-sample")
    return rho / rho.max()


def _data_lines(p: Path, what: str, skip: int | None) -> list[str]:
    """The data lines (not blank, not only a ``#`` comment) of a CSV file after ``skip`` header
    lines (``None``: one header line if the first line is not numeric); `ConfigError` if no data
    line is left (so that NumPy is never asked to parse an empty table)."""
    lines = p.read_text(encoding="utf-8").splitlines()
    if skip is None:
        skip = 0 if lines and _is_numeric_row(lines[0]) else 1
    data = [line for line in lines[skip:] if line.split("#", 1)[0].strip()]  # no blank, no comment
    if not data:
        raise ConfigError(f"{p}: {what} file holds no data rows")
    return data


def _is_numeric_row(line: str) -> bool:
    try:
        [float(v) for v in line.strip().split(",")]
    except ValueError:
        return False
    return bool(line.strip())


def make_demand(cfg: EnvConfig, grid: Grid, scenario_rng: np.random.Generator) -> Demand:
    """Build the demand source that ``cfg.demand`` names."""
    if cfg.demand == "raster":
        return RasterDemand(load_raster(cfg.demand_file, grid.shape))
    if cfg.demand == "points":
        return RasterDemand(points_demand(cfg.demand_file, grid, cfg.kde_bandwidth, cfg.k_sub))
    return GaussianHotspots(cfg, grid, scenario_rng)
