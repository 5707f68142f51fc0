"""The report's figures: learning curves, posterior variance, the transfer-channel ablation, belief
maps, trajectories, the episode animation and the performance profile of normalised scores.

Each function returns the encoded file (PNG or GIF bytes) built in memory with matplotlib's Agg
canvas (no pyplot state), at fixed sizes (docs/report.md lists them).
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hbrl.methods import METHODS, PLANNER_LABEL
from hbrl.results.metrics import FINAL_WINDOW, curve_stats

if TYPE_CHECKING:
    from hbrl.envs.render import Snapshot
    from hbrl.results.evaluation import Evaluations, Run

__all__ = ["DPI", "display_name", "figures", "profile_figure"]

DPI = 150
#: Figure sizes in inches (x DPI = pixels): fixed, so the PNGs have known pixel sizes.
CURVE_SIZE = (7.0, 4.0)
ABLATION_SIZE = (8.0, 3.6)
PROFILE_SIZE = (6.0, 4.0)
MAP_COL_W, MAP_ROW_H, MAP_HEAD_H = 2.8, 2.4, 0.5
TRAJ_W, TRAJ_H, TRAJ_HEAD_H = 3.2, 3.0, 0.2
EXTRA_COLOURS = ("#8c564b", "#e377c2", "#17becf", "#bcbd22", "#393b79", "#637939", "#843c39")
#: The transfer-channel ablation's methods, from no transfer to both channels.
ABLATION_METHODS = tuple(reversed([m for m, rec in METHODS.items() if rec.ablation]))


def display_name(label: str) -> str:
    """A group label with the method's report name: ``hbrl [K_w=20]`` -> ``HBRL [K_w=20]``."""
    m, _, rest = label.partition(" ")
    name = METHODS[m].label if m in METHODS else (PLANNER_LABEL[0] if m == "pathmi" else m)
    parts = rest.strip("[]").split(", ") if rest else []
    planner = [x.split("=", 1)[1] for x in parts if x.startswith("planner=")]
    if m in METHODS and not METHODS[m].learns and planner:  # "lgcp [planner=ucb]": Pure LGCP (ucb)
        name = f"{name.split(' (')[0]} ({planner[0]})"
        parts = [x for x in parts if not x.startswith("planner=")]
        rest = f"[{', '.join(parts)}]" if parts else ""
    return name + (f" {rest}" if rest else "")


# -- figures ------------------------------------------------------------------------------------

def _new_figure(size: tuple[float, float]) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _colours(labels: Sequence[str]) -> dict[str, str]:
    """One colour per label: the method's colour; further variants of one method take extra ones."""
    out: dict[str, str] = {}
    used_methods: set[str] = set()
    extra = iter(EXTRA_COLOURS * 4)
    for lab in labels:
        m = lab.split(" ", 1)[0]
        if m in used_methods or m not in METHODS:
            out[lab] = next(extra)
        else:
            out[lab] = METHODS[m].colour
            used_methods.add(m)
    return out


def _style(ax: Any) -> None:
    ax.grid(True, color="#dddddd", linewidth=0.6)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.tick_params(labelsize=8)


def _curve_figure(groups: dict[str, list[Run]], labels: Sequence[str], colours: dict[str, str],
                  column: str, ylabel: str, title: str,
                  hlines: Sequence[tuple[float, str, str]] = ()) -> bytes:
    fig = _new_figure(CURVE_SIZE)
    ax = fig.subplots()
    boundaries: set[int] = set()
    for lab in labels:
        curves = [[float(row[column]) for row in r.rows] for r in groups[lab]]
        mean, low, high = curve_stats(curves)
        x = np.arange(1, mean.size + 1)
        n = len(curves)
        ax.plot(x, mean, color=colours[lab], linewidth=1.4, label=f"{display_name(lab)} (n={n})",
                marker="o" if mean.size <= 30 else None, markersize=3)
        if np.isfinite(low).any():
            ax.fill_between(x, low, high, color=colours[lab], alpha=0.18, linewidth=0)
        for r in groups[lab]:
            ph = [row["phase"] for row in r.rows]
            if "train" in ph and "explore" in ph:
                boundaries.add(ph.index("train"))  # episodes before the first SAC episode
    for y, name, colour in hlines:
        ax.axhline(y, color=colour, linestyle=":", linewidth=1.2, label=name)
    for b in sorted(boundaries):
        ax.axvline(b + 0.5, color="#444444", linestyle="--", linewidth=1.0)
        ax.annotate(f"K_w = {b}\nPhase 1 | Phase 2", (b + 0.5, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -3), textcoords="offset points", va="top", ha="left", fontsize=7,
                    color="#444444")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("episode", fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.set_title(title, fontsize=10)
    _style(ax)
    ax.legend(fontsize=7, frameon=False, loc="best")
    return _png(fig)


def _ablation_figure(summary: dict[str, Any], colours: dict[str, str]) -> bytes | None:
    gs = {g["method"]: g for g in summary["groups"] if g["label"] == g["method"]}
    present = [m for m in ABLATION_METHODS if m in gs]
    if len(present) < 2:
        return None
    fig = _new_figure(ABLATION_SIZE)
    ax1, ax2 = fig.subplots(1, 2)
    x = np.arange(len(present))
    names = [METHODS[m].ablation for m in present]

    def bars(ax: Any, key: str, offset: float, width: float, hatch: str | None) -> None:
        means, errs = [], []
        for m in present:
            s = gs[m]["metrics"].get(key) or {}
            means.append(np.nan if s.get("mean") is None else s["mean"])
            errs.append(0.0 if s.get("ci95") is None else s["ci95"])
        ax.bar(x + offset, means, width, yerr=errs, capsize=3, hatch=hatch,
               color=[colours[m] for m in present], edgecolor="black", linewidth=0.6,
               error_kw={"linewidth": 0.8})

    bars(ax1, "final_reward", 0.0, 0.6, None)
    ax1.set_ylabel(f"final reward (mean of last {FINAL_WINDOW} episodes)", fontsize=8)
    ax1.set_title("final reward", fontsize=10)
    two = any("episodes_to_sac_final" in gs[m]["metrics"] for m in present)
    w = 0.38 if two else 0.6
    bars(ax2, "convergence_episode", -w / 2 if two else 0.0, w, None)
    if two:
        from matplotlib.patches import Patch

        bars(ax2, "episodes_to_sac_final", w / 2, w, "///")
        handles = [Patch(facecolor="white", edgecolor="black", label="convergence (95% of own "
                         "final reward)"),
                   Patch(facecolor="white", edgecolor="black", hatch="///",
                         label="reach pure-SAC final reward")]
        ax2.legend(handles=handles, fontsize=7, frameon=True, framealpha=0.95, loc="upper left")
        ax2.set_ylim(0, ax2.get_ylim()[1] * 1.3)
    ax2.set_ylabel("episode", fontsize=8)
    ax2.set_ylim(bottom=0)
    ax2.set_title("episodes to convergence", fontsize=10)
    for ax in (ax1, ax2):
        ax.set_xticks(x, names, fontsize=7)
        _style(ax)
    fig.suptitle("Transfer-channel ablation (mean ± 95% CI over seeds)", fontsize=10)
    return _png(fig)


def _map_figure(rows: list[tuple[str, Snapshot]], seed: int) -> bytes:
    nrow = len(rows)
    fig = _new_figure((3 * MAP_COL_W, MAP_HEAD_H + MAP_ROW_H * nrow))
    axes = np.atleast_2d(fig.subplots(nrow, 3, squeeze=False))
    lam_max = max(float(np.exp(s.belief.u[s.grid.mask]).max()) for _, s in rows)
    lam_min = min(float(np.exp(s.belief.u[s.grid.mask]).min()) for _, s in rows)
    for i, (name, s) in enumerate(rows):
        grid, cfg = s.grid, s.cfg
        extent = (0.0, grid.gx * grid.delta, 0.0, grid.gy * grid.delta)
        out = ~grid.mask
        panels = (("ground truth ρ̄", s.rho_bar, "viridis", 0.0, 1.0),
                  ("belief mean exp(u)", np.exp(s.belief.u), "viridis", lam_min, lam_max),
                  ("posterior variance σ²", s.belief.var, "magma", cfg.sigma2_min,
                   cfg.sigma2_max))
        for j, (title, fld, cmap, lo, hi) in enumerate(panels):
            ax = axes[i, j]
            im = ax.imshow(np.ma.masked_array(fld, out), origin="lower", extent=extent, cmap=cmap,
                           vmin=lo, vmax=hi, interpolation="nearest")
            ax.set_title(f"{name}: {title}" if j == 0 else title, fontsize=8)
            ax.tick_params(labelsize=6)
            if i == nrow - 1:
                ax.set_xlabel("x (m)", fontsize=7)
            if j == 0:
                ax.set_ylabel("y (m)", fontsize=7)
            cb = fig.colorbar(im, ax=ax, shrink=0.85, pad=0.02)
            cb.ax.tick_params(labelsize=6)
    fig.suptitle(f"Belief at the end of evaluation episode seed {seed} (t = T)", fontsize=9)
    return _png(fig)


def _trajectory_figure(rows: list[tuple[str, Snapshot]], seed: int) -> bytes:
    from hbrl.envs.render import draw_state

    n = len(rows)
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fig = _new_figure((TRAJ_W * ncol, TRAJ_HEAD_H + TRAJ_H * nrow))
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    for ax, (name, s) in zip(axes, rows, strict=False):
        traj = s.trajectory
        trails = [traj[:, j, :] for j in range(traj.shape[1])] if traj is not None else None
        draw_state([ax], s, trails, panels=("truth",))
        if traj is not None:
            ax.plot(traj[0, :, 0], traj[0, :, 1], linestyle="none", marker="s", markersize=4,
                    markerfacecolor="white", markeredgecolor="black", label="start")
        ax.set_title(f"{name}\nover the ground-truth density ρ̄", fontsize=8)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(f"Agent trajectories, evaluation episode seed {seed}: □ start, ● end with its "
                 "footprint (radius r_c), dashed: subregions A_i",
                 fontsize=9)
    return _png(fig)


def _gif(frames: list[NDArray[np.uint8]]) -> bytes:
    from PIL import Image

    imgs = [Image.fromarray(f).quantize(colors=96, method=Image.Quantize.MEDIANCUT,
                                        dither=Image.Dither.NONE) for f in frames]
    buf = io.BytesIO()
    durations = [250] * (len(imgs) - 1) + [1500]
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:], duration=durations,
                 loop=0, optimize=True)
    return buf.getvalue()


def figures(summary: dict[str, Any], groups: dict[str, list[Run]], ev: Evaluations,
            gif_label: str, snap_at: Sequence[int], eval_seeds: Sequence[int],
            profiles: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None,
            taus: Sequence[float] = ()) -> list[tuple[str, str, bytes]]:
    """Every figure of the report as ``(file name, caption, bytes)``: the training figures, the
    performance profile of normalised scores (with ``profiles``, see
    `hbrl.results.metrics.performance_profiles`) and, with evaluations, the belief maps, trajectories and
    the animation of the group ``gif_label``."""
    labels = list(groups)
    colours = _colours(labels)
    figs: list[tuple[str, str, bytes]] = []
    hl = []
    b = summary.get("pathmi_baseline")
    if b and b["eval_reward"]["mean"] is not None:
        hl.append((b["eval_reward"]["mean"], "PathMI planner (evaluation mean)",
                   PLANNER_LABEL[1]))
    figs.append(("learning_curves.png",
                 "Learning curves: episode return per training episode, mean and 95% CI band over "
                 "seeds; the dashed line marks the Phase 1 / Phase 2 boundary (K_w).",
                 _curve_figure(groups, labels, colours, "reward", "episode return (unscaled reward)",
                               "Reward per episode", hl)))
    figs.append(("posterior_variance.png",
                 "Mean posterior variance σ² over the grid per training episode (mean over the "
                 "episode's steps), mean and 95% CI band over seeds. Lower: more confident.",
                 _curve_figure(groups, labels, colours, "mean_var",
                               "mean posterior variance σ²\n(of log-intensity u, dimensionless)",
                               "Posterior variance per episode")))
    abl = _ablation_figure(summary, colours)
    if abl is not None:
        figs.append(("ablation.png",
                     "Transfer-channel ablation: final reward and episodes to convergence / to "
                     "reach the pure-SAC final reward (mean ± 95% CI over seeds).", abl))
    if profiles:
        figs.append(("performance_profile.png",
                     "Performance profile: fraction of seeds whose normalised final reward "
                     "(0 = random planner, 1 = oracle, same seed and scenario) exceeds τ, with "
                     "95% stratified-bootstrap bands (rliable).",
                     profile_figure(profiles, taus, colours)))
    if ev.runs:
        figs += _eval_figures(summary, groups, ev, gif_label, snap_at, eval_seeds)
    return figs


def _eval_figures(summary: dict[str, Any], groups: dict[str, list[Run]], ev: Evaluations,
                  gif_label: str, snap_at: Sequence[int], eval_seeds: Sequence[int]
                  ) -> list[tuple[str, str, bytes]]:
    labels = list(groups)
    figs: list[tuple[str, str, bytes]] = []
    for i in snap_at:
        rows = []
        for lab in labels:
            res = ev.runs.get(groups[lab][0].path)
            if res is not None and i in res.snapshots:
                rows.append((display_name(lab), res.snapshots[i]))
        if summary.get("pathmi_baseline"):
            base = ev.baseline.get(ev.baseline_of.get(groups[labels[0]][0].path, ""))
            if base is not None and i in base.snapshots:
                rows.append((PLANNER_LABEL[0], base.snapshots[i]))
        if not rows:
            continue
        s = eval_seeds[i]
        suffix = "" if i == snap_at[0] else f"_{s}"
        figs.append((f"belief_maps{suffix}.png",
                     f"Belief maps at the end of evaluation episode seed {s}: ground truth ρ̄, "
                     "belief mean exp(u) and posterior variance σ² per method (first seed's run).",
                     _map_figure(rows, s)))
        if i == snap_at[0]:
            figs.append(("trajectories.png",
                         f"Agent trajectories in evaluation episode seed {s} over the ground-truth "
                         "density, with final sensing footprints (circles, radius r_c) and "
                         "subregions (dashed).", _trajectory_figure(rows, s)))
    res = ev.runs.get(groups[gif_label][0].path)
    if res is not None and res.frames:
        figs.append(("episode.gif",
                     f"Animation of evaluation episode seed {eval_seeds[0]} for "
                     f"{display_name(gif_label)}: ground truth, belief mean and variance with the "
                     "agents' paths and footprints over time.", _gif(res.frames)))
    return figs


def profile_figure(profiles: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]],
                   taus: Sequence[float], colours: dict[str, str] | None = None) -> bytes:
    """The performance profile (Agarwal et al. 2021, Fig. 5 style): per label, the fraction of
    seeds with a normalised score above each τ (line) and its bootstrap band ``(2, len(taus))``."""
    colours = colours or _colours(list(profiles))
    fig = _new_figure(PROFILE_SIZE)
    ax = fig.subplots()
    tau = np.asarray(taus, dtype=np.float64)
    for lab, (curve, band) in profiles.items():
        ax.plot(tau, curve, color=colours.get(lab, "#333333"), linewidth=1.5,
                label=display_name(lab))
        ax.fill_between(tau, band[0], band[1], color=colours.get(lab, "#333333"), alpha=0.15,
                        linewidth=0)
    ax.axvline(0.0, color="#888888", linestyle=":", linewidth=1.0)
    ax.axvline(1.0, color="#888888", linestyle=":", linewidth=1.0)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("normalised final reward τ (0: random planner, 1: oracle)", fontsize=9)
    ax.set_ylabel("fraction of seeds with score > τ", fontsize=9)
    ax.set_title("Performance profile (95% stratified-bootstrap bands)", fontsize=10)
    _style(ax)
    ax.legend(fontsize=7, frameon=False, loc="best")
    return _png(fig)
