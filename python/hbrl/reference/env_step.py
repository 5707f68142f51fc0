"""The NumPy reference of the environment's step (SPEC sections 2 to 4): what
``hbrl._core.EnvStep.step`` computes (`rust/core/src/step.rs`), in NumPy, on a `MultiUAVEnv`'s
state. The env runs it with ``backend = "numpy"``; the tests hold the core's step to it bit for
bit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from hbrl.model.grid import footprint_cells

if TYPE_CHECKING:
    from hbrl.envs.env import MultiUAVEnv

__all__ = ["step_python"]


def step_python(env: MultiUAVEnv, a: NDArray[np.float64]) -> tuple[float, float, float, float, int]:
    """Steps 1 to 5 of ``env``'s step and its coverage bookkeeping in NumPy (the reference path,
    `hbrl.envs.env.MultiUAVEnv._step_python`; ``backend = "numpy"``), with the same equations and
    summation order as the core's step. Returns the reward terms and the overlap cell count."""
    cfg, grid = env.cfg, env.grid
    a = np.clip(a, -1.0, 1.0)
    if not np.isfinite(a).all():
        raise ValueError("action: must be finite")
    # 1. eqs. (action_mapping), (position_update): clip to the agent's subregion A_i
    old = env.positions
    env.positions = np.clip(old + a * cfg.d_max, env._lo, env._hi)
    # 2. footprints C_i(t), eq. (coverage_footprint), and overlap counts m_c
    fps = footprint_cells(grid.mask, env.positions, cfg.delta, cfg.r_c, cfg.backend)
    env._footprints = fps
    allc = np.concatenate(fps) if fps else np.zeros(0, np.int64)
    m = np.bincount(allc, minlength=env._ncell)
    covered = np.flatnonzero(m)
    exposure = np.zeros(env._ncell, dtype=bool)
    exposure[covered] = True
    # 3. eq. (observation_model): one binomial count per covered cell
    y = np.zeros(env._ncell)
    y[covered] = env._draw_counts(covered)
    # 4. belief step (variance predict, Laplace/Newton, variance update)
    var_pred, var_post = env.belief.step(y.reshape(grid.shape), exposure.reshape(grid.shape))
    vp, vq = var_pred.ravel(), var_post.ravel()
    # 5. reward terms
    service = float(y[covered].sum())  # eqs. (total_requests), (service_reward)
    explore = float((vp[covered] - vq[covered]).sum())  # eq. (explore_reward)
    multi = np.flatnonzero(m >= 2)
    if cfg.overlap_penalty == "variance":  # eq. (overlap_penalty)
        overlap = float((1.0 - vp[multi] / cfg.sigma2_max).sum())
    elif cfg.overlap_penalty == "fixed":
        overlap = float(multi.size)
    else:
        overlap = 0.0
    travel = cfg.delta_t * float(np.linalg.norm(env.positions - old, axis=1).sum())
    # for agent_reward_terms: the fields at the covered cells
    env._last_step = (old, covered, y[covered], vp[covered], vq[covered], m[covered])
    # coverage progress, eq. (coverage_progress): cells of G_i seen by agent i
    for i, fp in enumerate(fps):
        own = fp[env._region_flat[i, fp]]
        fresh = own[~env._visited[i, own]]
        env._visited[i, fresh] = True
        env._visited_count[i] += fresh.size
    fresh_any = covered[~env._seen[covered]]
    env._seen[fresh_any] = True
    env._seen_count += fresh_any.size
    return service, explore, overlap, travel, int(multi.size)
