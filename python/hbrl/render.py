"""Frames of one environment state: ground truth, belief mean, variance, agents and subregions.

Used by ``MultiUAVEnv.render`` (``render_mode="rgb_array"``), the report's figures and animations.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from hbrl.env import MultiUAVEnv

__all__ = ["draw_state", "render_frame"]

AGENT_COLOURS = ("#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00", "#a65628")


def draw_state(axes, env: MultiUAVEnv, trails: list[NDArray[np.float64]] | None = None) -> None:
    """Draw ``rho_bar``, ``exp(u)`` and ``var`` of `env` on three matplotlib axes, with the
    agents, their footprint circles, their subregions and optional trails ``(steps, 2)``."""
    from matplotlib.patches import Circle, Rectangle

    cfg, grid = env.cfg, env.grid
    extent = (0.0, grid.gx * grid.delta, 0.0, grid.gy * grid.delta)
    outside = ~grid.mask
    lam = np.exp(env.belief.u)
    panels = (
        ("ground truth ρ̄", env.rho_bar, "viridis", (0.0, 1.0)),
        ("belief mean exp(u)", lam, "viridis", (float(lam.min()), float(max(lam.max(), 1e-9)))),
        ("posterior variance σ²", env.belief.var, "magma", (cfg.sigma2_min, cfg.sigma2_max)),
    )
    for ax, (title, field, cmap, (vmin, vmax)) in zip(axes, panels, strict=True):
        ax.clear()
        shown = np.ma.masked_array(field, outside)
        ax.imshow(shown, origin="lower", extent=extent, cmap=cmap, vmin=vmin, vmax=vmax,
                  interpolation="nearest")
        for i, r in enumerate(grid.subregions):
            colour = AGENT_COLOURS[i % len(AGENT_COLOURS)]
            ax.add_patch(Rectangle((r[0], r[2]), r[1] - r[0], r[3] - r[2], fill=False,
                                   edgecolor=colour, linestyle="--", linewidth=0.8))
        for i, (x, y) in enumerate(env.positions):
            colour = AGENT_COLOURS[i % len(AGENT_COLOURS)]
            if trails is not None and len(trails[i]) > 1:
                ax.plot(trails[i][:, 0], trails[i][:, 1], color=colour, linewidth=0.8)
            ax.add_patch(Circle((x, y), cfg.r_c, fill=False, edgecolor=colour, linewidth=1.0))
            ax.plot([x], [y], marker="o", color=colour, markersize=4)
        ax.set_title(title, fontsize=9)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.tick_params(labelsize=7)


def render_frame(env: MultiUAVEnv, trails: list[NDArray[np.float64]] | None = None,
                 dpi: int = 80) -> NDArray[np.uint8]:
    """An ``(H, W, 3)`` uint8 RGB frame of the current state (matplotlib, Agg backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10.5, 3.6), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    draw_state(axes, env, trails)
    fig.suptitle(f"t = {env.t} / {env.cfg.T}", fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    buf = np.asarray(fig.canvas.buffer_rgba())  # type: ignore[attr-defined]
    return np.ascontiguousarray(buf[:, :, :3])
