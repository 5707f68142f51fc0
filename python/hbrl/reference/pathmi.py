"""NumPy transcriptions of PathMI (eqs. candidate_path to xi_definition, and the service-aware
variant): the readable references the Rust core (`hbrl.planners.pathmi`) is tested against, and the
``backend="numpy"`` path. Slow; not used in production runs."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from hbrl.model.grid import cell_centres
from hbrl.planners.pathmi import DIRECTIONS, HOVER

__all__ = ["pathmi_scores_reference", "pathmi_service_scores_reference"]


def _waypoints(pos: NDArray[np.float64], bound: NDArray[np.float64], d_max: float, L: int,
               dirs: NDArray[np.float64] = DIRECTIONS) -> NDArray[np.float64]:
    """``(K, L, 2)`` waypoints ``clip(p + l d_max d, A_i)`` of the K directions ``dirs``, eq.
    (candidate_path)."""
    steps = np.arange(1, L + 1, dtype=np.float64)[None, :, None] * d_max * dirs[:, None, :]
    w = pos[None, None, :] + steps
    w[..., 0] = np.clip(w[..., 0], bound[0], bound[1])
    w[..., 1] = np.clip(w[..., 1], bound[2], bound[3])
    return w


def _union_scores(var, visits, staleness, mask, positions, bounds, dirs, *, delta, r_c, d_max, L,
                  omega_s, s_max) -> NDArray[np.float64]:
    """Eq. (pathmi_score) of the paths along ``dirs``: ``(N, len(dirs))``."""
    gy, gx = mask.shape
    cx, cy = cell_centres(gx, gy, delta)
    # per-cell weight (xi_c + omega_s min(s_c / s_max, 1)) sigma_c^2
    weight = (1.0 / (1.0 + visits) + omega_s * np.minimum(staleness / s_max, 1.0)) * var
    out = np.zeros((positions.shape[0], len(dirs)))
    for i, (pos, bound) in enumerate(zip(positions, bounds, strict=True)):
        for k, path in enumerate(_waypoints(pos, bound, d_max, L, dirs)):
            seen = np.zeros((gy, gx), dtype=bool)  # eq. (path_coverage): union, each cell once
            for wx, wy in path:
                dx, dy = cx[None, :] - wx, cy[:, None] - wy
                seen |= dx * dx + dy * dy <= r_c * r_c
            out[i, k] = weight[seen & mask].sum()
    return out


def pathmi_scores_reference(
    var: NDArray[np.float64], visits: NDArray[np.float64], staleness: NDArray[np.float64],
    mask: NDArray[np.bool_], positions: NDArray[np.float64], bounds: NDArray[np.float64], *,
    delta: float, r_c: float, d_max: float, L: int, omega_s: float, s_max: float,
) -> NDArray[np.float64]:
    """NumPy transcription of eqs. (candidate_path)-(xi_definition); same result as the core."""
    return _union_scores(var, visits, staleness, mask, positions, bounds, DIRECTIONS, delta=delta,
                         r_c=r_c, d_max=d_max, L=L, omega_s=omega_s, s_max=s_max)


def pathmi_service_scores_reference(
    var: NDArray[np.float64], visits: NDArray[np.float64], staleness: NDArray[np.float64],
    u: NDArray[np.float64], mask: NDArray[np.bool_], positions: NDArray[np.float64],
    bounds: NDArray[np.float64], *, delta: float, r_c: float, d_max: float, L: int,
    omega_s: float, s_max: float, service_weight: float, w1: float, n_s: float, pi_req: float,
    hover: bool = True,
) -> NDArray[np.float64]:
    """NumPy transcription of `pathmi_service_scores`; same result as the core (to 1e-10)."""
    from hbrl.model.belief import U_BOUND

    kw = dict(delta=delta, r_c=r_c, d_max=d_max, L=L, omega_s=omega_s, s_max=s_max)
    dirs = np.vstack([DIRECTIONS, HOVER]) if hover else DIRECTIONS
    pm = _union_scores(var, visits, staleness, mask, positions, bounds, dirs, **kw)
    if service_weight == 0:
        return pm
    gy, gx = mask.shape
    cx, cy = cell_centres(gx, gy, delta)
    erho = np.where(mask, np.exp(np.clip(u + var / 2.0, -U_BOUND, U_BOUND)), 0.0)
    coef = service_weight * w1 * n_s * pi_req
    out = pm.copy()
    for i, (pos, bound) in enumerate(zip(positions, bounds, strict=True)):
        for k, path in enumerate(_waypoints(pos, bound, d_max, L, dirs)):
            total = 0.0
            for wx, wy in path:  # per waypoint: the reward is earned at every step
                dx, dy = cx[None, :] - wx, cy[:, None] - wy
                total += float(erho[(dx * dx + dy * dy <= r_c * r_c) & mask].sum())
            out[i, k] = pm[i, k] + coef * total
    return out


