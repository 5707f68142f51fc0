"""Frames of one environment state: ground truth, belief mean, variance, agents and subregions.

Used by ``MultiUAVEnv.render`` (``render_mode="rgb_array"``), the report's figures and animations.
Anything with the attributes of `Drawable` can be drawn: a live `hbrl.envs.env.MultiUAVEnv`, or a
`Snapshot` of one taken at the end of an episode.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["PANELS", "Drawable", "Snapshot", "draw_state", "render_frame"]

AGENT_COLOURS = ("#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00", "#a65628")

#: The panels `draw_state` can draw: ground truth ρ̄, belief mean exp(u), posterior variance σ².
Panel = Literal["truth", "mean", "var"]
PANELS: tuple[Panel, ...] = ("truth", "mean", "var")


class BeliefView(Protocol):
    """What is drawn of a belief: ``u`` and ``var``, each ``(Gy, Gx)``."""

    @property
    def u(self) -> NDArray[np.float64]: ...

    @property
    def var(self) -> NDArray[np.float64]: ...


class Drawable(Protocol):
    """What `draw_state` reads: the env config ``cfg`` (``r_c``, ``sigma2_min``,
    ``sigma2_max``, ``T``), the ``grid`` (``gx``, ``gy``, ``delta``, ``mask``, ``subregions``),
    the step ``t``, the ground truth ``rho_bar`` ``(Gy, Gx)``, the ``belief`` and the agents'
    ``positions`` ``(N, 2)`` in metres."""

    @property
    def cfg(self) -> Any: ...

    @property
    def grid(self) -> Any: ...

    @property
    def t(self) -> int: ...

    @property
    def rho_bar(self) -> NDArray[np.float64]: ...

    @property
    def belief(self) -> BeliefView: ...

    @property
    def positions(self) -> NDArray[np.float64]: ...


@dataclass(frozen=True)
class BeliefSnapshot:
    u: NDArray[np.float64]
    var: NDArray[np.float64]


@dataclass(frozen=True)
class Snapshot:
    """A copy of a `Drawable` state, with the episode's ``trajectory`` ``(steps, N, 2)`` (or
    None): what the report draws after the env has moved on."""

    cfg: Any
    grid: Any
    t: int
    rho_bar: NDArray[np.float64]
    belief: BeliefSnapshot
    positions: NDArray[np.float64]
    trajectory: NDArray[np.float64] | None = None

    @classmethod
    def of(cls, env: Drawable, trajectory: NDArray[np.float64] | None = None) -> Snapshot:
        return cls(env.cfg, env.grid, env.t, np.array(env.rho_bar),
                   BeliefSnapshot(np.array(env.belief.u), np.array(env.belief.var)),
                   np.array(env.positions), trajectory)


def _panel(env: Drawable, name: Panel) -> tuple[str, NDArray[np.float64], str, tuple[float, float]]:
    """Title, field, colour map and colour range of one panel."""
    if name == "truth":
        return "ground truth ρ̄", env.rho_bar, "viridis", (0.0, 1.0)
    if name == "mean":
        lam = np.exp(env.belief.u)
        return ("belief mean exp(u)", lam, "viridis",
                (float(lam.min()), float(max(lam.max(), 1e-9))))
    if name == "var":
        return ("posterior variance σ²", env.belief.var, "magma",
                (env.cfg.sigma2_min, env.cfg.sigma2_max))
    raise ValueError(f"panel: expected one of {PANELS}, got {name!r}")


def draw_state(axes: Sequence[Any], env: Drawable,
               trails: list[NDArray[np.float64]] | None = None,
               panels: Sequence[Panel] = PANELS) -> None:
    """Draw the ``panels`` of `env` (by default ``rho_bar``, ``exp(u)`` and ``var``) on as many
    matplotlib axes, with the agents, their footprint circles, their subregions and optional
    trails ``(steps, 2)`` per agent."""
    from matplotlib.patches import Circle, Rectangle

    cfg, grid = env.cfg, env.grid
    extent = (0.0, grid.gx * grid.delta, 0.0, grid.gy * grid.delta)
    outside = ~grid.mask
    if len(axes) != len(panels):
        raise ValueError(f"draw_state: {len(axes)} axes for {len(panels)} panels")
    for ax, name in zip(axes, panels, strict=True):
        title, field, cmap, (vmin, vmax) = _panel(env, name)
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


def render_frame(env: Drawable, trails: list[NDArray[np.float64]] | None = None,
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
    buf = np.asarray(fig.canvas.buffer_rgba())  # type: ignore[attr-defined]  # Agg canvases have buffer_rgba; matplotlib types the base canvas
    return np.ascontiguousarray(buf[:, :, :3])
