"""`hbrl evaluate RUN... [--report]`: metrics over seeds, paired evaluation and the report.

`evaluate` loads run directories (written by `hbrl.training.train`), groups them by method label and
seed, evaluates every trained policy deterministically on the same fresh episode seeds as the pure
LGCP planner (PathMI) on the same scenario, prints a summary table and returns (and writes) a summary.
With ``report=True`` it also writes ``report.md``, a self-contained ``report.html`` and the figures
the paper's "Experimental Evaluation" and Appendix show. The metric definitions are the pure
functions below (`final_reward`, `convergence_episode`, `episodes_to_reach`, `mean_ci`); see
docs/report.md for each definition, each figure and the output layout.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hbrl.config import Config, ConfigError
from hbrl.io import atomic_write, read_metrics

if TYPE_CHECKING:
    from rich.console import Console

    from hbrl.env import MultiUAVEnv

__all__ = [
    "FINAL_WINDOW", "ReportError", "Stat", "convergence_episode", "curve_stats", "episodes_to_reach",
    "evaluate", "final_reward", "learning_rows", "load_run", "mean_ci", "run_metrics",
]

#: Episodes averaged for the final reward (the paper: "the last 20 episodes").
FINAL_WINDOW = 20
#: Fraction of a run's own final reward that defines convergence (the paper: 95 %).
CONVERGENCE_FRACTION = 0.95
CONFIDENCE = 0.95
DPI = 150
#: Figure sizes in inches (x DPI = pixels): fixed, so the PNGs have known pixel sizes.
CURVE_SIZE = (7.0, 4.0)
ABLATION_SIZE = (8.0, 3.6)
MAP_COL_W, MAP_ROW_H, MAP_HEAD_H = 2.8, 2.4, 0.5
TRAJ_W, TRAJ_H, TRAJ_HEAD_H = 3.2, 3.0, 0.2
GIF_DPI = 72
GIF_FRAMES = 10  #: about this many frames per animation (plus the last state), whatever T is

METHOD_ORDER = ("hbrl", "buffer_only", "belief_only", "bc", "sac", "lgcp")
METHOD_NAMES = {
    "hbrl": "HBRL", "buffer_only": "SAC + buffer seeding", "belief_only": "SAC + belief transfer",
    "bc": "BC + SAC", "sac": "Pure SAC", "lgcp": "Pure LGCP (PathMI)", "pathmi": "PathMI planner",
}
METHOD_COLOURS = {
    "hbrl": "#d62728", "buffer_only": "#2ca02c", "belief_only": "#9467bd", "bc": "#ff7f0e",
    "sac": "#1f77b4", "lgcp": "#7f7f7f", "pathmi": "#222222",
}
EXTRA_COLOURS = ("#8c564b", "#e377c2", "#17becf", "#bcbd22", "#393b79", "#637939", "#843c39")
ABLATION_METHODS = ("sac", "belief_only", "buffer_only", "hbrl")  # the transfer-channel ablation
_ABLATION_NAMES = {"sac": "Pure SAC\n(no transfer)", "belief_only": "belief\nonly",
                   "buffer_only": "buffer\nonly", "hbrl": "HBRL\n(both)"}
#: Config fields that never make two runs of one method different variants.
_NOT_VARIANT = {"env.scenario_seed", "env.backend", "env.solver", "train.method",
                "train.torch_threads", "train.checkpoint_every", "preset"}


class ReportError(ValueError):
    """A missing, empty or foreign run directory, or an unusable option; the message names it."""


# -- metrics: pure functions on numbers ----------------------------------------------------------

@dataclass(frozen=True)
class Stat:
    """Mean and Student-t confidence interval over seeds. ``ci`` is the half width (None when
    fewer than two values: the interval is undefined, see ``note``)."""

    mean: float | None
    ci: float | None
    n: int
    values: tuple[float, ...] = ()
    note: str = ""

    @property
    def low(self) -> float | None:
        return None if self.mean is None or self.ci is None else self.mean - self.ci

    @property
    def high(self) -> float | None:
        return None if self.mean is None or self.ci is None else self.mean + self.ci

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "ci95": self.ci, "low": self.low, "high": self.high,
                "n": self.n, "values": list(self.values), "note": self.note}

    def text(self, fmt: Callable[[float], str] | None = None) -> str:
        f = fmt or _num
        if self.mean is None:
            return "–"
        if self.ci is None:
            return f"{f(self.mean)} (n=1)"
        return f"{f(self.mean)} ± {f(self.ci)}"


def _t_quantile(p: float, dof: int) -> float:
    from scipy.stats import t

    return float(t.ppf(p, dof))


def mean_ci(values: Sequence[float | None], confidence: float = CONFIDENCE) -> Stat:
    """Mean of the finite ``values`` and the half width of its Student-t ``confidence`` interval,
    ``t_{(1+c)/2, n-1} * s / sqrt(n)`` with the sample standard deviation ``s`` (ddof 1).
    None and NaN values are left out; one value gives ``ci=None`` (undefined), none ``mean=None``."""
    xs = tuple(float(v) for v in values if v is not None and math.isfinite(float(v)))
    n = len(xs)
    if n == 0:
        return Stat(None, None, 0, (), "no value")
    mean = float(np.mean(xs))
    if n == 1:
        return Stat(mean, None, 1, xs, "CI undefined (1 seed)")
    s = float(np.std(xs, ddof=1))
    half = _t_quantile(0.5 + confidence / 2, n - 1) * s / math.sqrt(n)
    return Stat(mean, half, n, xs)


def learning_rows(phases: Sequence[str]) -> NDArray[np.bool_]:
    """Which episodes count for the final reward and convergence: the Phase-2 ("train") episodes
    when the run has any, else all episodes (a planner-only run such as ``lgcp``)."""
    ph = np.asarray(phases, dtype=object)
    train = ph == "train"
    return train if train.any() else np.ones(len(ph), dtype=bool)


def final_reward(rewards: Sequence[float], window: int = FINAL_WINDOW) -> float:
    """Mean of the last ``window`` rewards (all of them when there are fewer)."""
    r = np.asarray(rewards, dtype=np.float64)
    if r.size == 0:
        raise ValueError("final_reward: no episodes")
    return float(r[-window:].mean())


def reach_threshold(final: float, fraction: float = CONVERGENCE_FRACTION) -> float:
    """The reward that "reaches ``fraction`` of ``final``": ``final - (1 - fraction) |final|``.
    For a positive final reward this is ``fraction * final``; for a negative one it lies
    ``(1 - fraction) |final|`` below it (never above, which a plain ``fraction * final`` would)."""
    return final - (1.0 - fraction) * abs(final)


def convergence_episode(episodes: Sequence[int], rewards: Sequence[float],
                        phases: Sequence[str] | None = None, *,
                        fraction: float = CONVERGENCE_FRACTION,
                        window: int = FINAL_WINDOW) -> int:
    """The first episode (its number in the ``episode`` column) among the learning episodes (see
    `learning_rows`) whose reward is at least ``reach_threshold(F)``, ``F`` the mean of the last
    ``window`` learning episodes (the run's own final reward). Always defined: the best of the
    last ``window`` episodes reaches ``F`` itself."""
    ep = np.asarray(episodes)
    r = np.asarray(rewards, dtype=np.float64)
    use = learning_rows(phases if phases is not None else ["train"] * len(r))
    if not use.any():
        raise ValueError("convergence_episode: no episodes")
    target = reach_threshold(final_reward(r[use], window), fraction)
    hit = episodes_to_reach(ep[use], r[use], target, fraction=1.0)
    assert hit is not None
    return hit


def episodes_to_reach(episodes: Sequence[int], rewards: Sequence[float], target: float,
                      phases: Sequence[str] | None = None, *, fraction: float = 1.0) -> int | None:
    """The first learning episode (see `learning_rows`) whose reward is at least
    ``reach_threshold(target, fraction)`` (``target`` itself by default); None if none does."""
    ep = np.asarray(episodes)
    r = np.asarray(rewards, dtype=np.float64)
    use = learning_rows(phases if phases is not None else ["train"] * len(r))
    hits = np.flatnonzero(use & (r >= reach_threshold(target, fraction)))
    return int(ep[hits[0]]) if hits.size else None


def run_metrics(rows: Sequence[dict[str, Any]], sac_target: float | None = None,
                window: int = FINAL_WINDOW) -> dict[str, float | int | None]:
    """The per-run training metrics of one metrics CSV (rows of `hbrl.io.read_metrics`):
    ``final_reward``, ``final_service`` and ``final_overlap`` (the episode sums of the reward's
    service and overlap terms, same window), ``convergence_episode``, ``episodes_to_sac_final``
    (when ``sac_target`` is given), ``mean_var`` (mean of ``mean_var`` over all episodes),
    ``belief_corr_final`` (mean ``belief_corr`` over the same final window as the reward) and
    ``wall_s_per_episode`` (mean ``wall_s``). NaN entries (not recorded) are left out of these
    means; None if all are NaN."""
    ep = [int(r["episode"]) for r in rows]
    rew = [float(r["reward"]) for r in rows]
    ph = [str(r["phase"]) for r in rows]
    use = learning_rows(ph)
    learn_corr = np.asarray([r["belief_corr"] for r in rows], dtype=np.float64)[use]
    out: dict[str, float | int | None] = {
        "final_reward": final_reward(np.asarray(rew)[use], window),
        # the reward's terms over the same window: service N_req is comparable across reward
        # weights and overlap modes, where the reward itself is not
        "final_service": _nanmean(np.asarray([r["service"] for r in rows], float)[use][-window:]),
        "final_overlap": _nanmean(np.asarray([r["overlap"] for r in rows], float)[use][-window:]),
        "convergence_episode": convergence_episode(ep, rew, ph, window=window),
        "mean_var": _nanmean([r["mean_var"] for r in rows]),
        "belief_corr_final": _nanmean(learn_corr[-window:]),
        "wall_s_per_episode": _nanmean([r["wall_s"] for r in rows]),
    }
    if sac_target is not None:
        out["episodes_to_sac_final"] = episodes_to_reach(ep, rew, sac_target, ph)
    return out


def _nanmean(values: Any) -> float | None:
    """Mean of the finite values (a Phase-1 row read from a warm-start buffer has NaN where the
    buffer keeps no per-episode value); None when there is none."""
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def curve_stats(curves: Sequence[Sequence[float]], confidence: float = CONFIDENCE
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per-episode mean and CI band ``(mean, low, high)`` of curves of possibly unequal lengths
    (episode i uses the curves that have it; the band is NaN where fewer than two do)."""
    n = max((len(c) for c in curves), default=0)
    mean, low, high = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    for i in range(n):
        s = mean_ci([c[i] for c in curves if len(c) > i], confidence)
        mean[i] = np.nan if s.mean is None else s.mean
        if s.ci is not None:
            low[i], high[i] = s.mean - s.ci, s.mean + s.ci  # type: ignore[operator]
    return mean, low, high


# -- run directories --------------------------------------------------------------------------

@dataclass
class Run:
    """One loaded run directory."""

    path: Path
    method: str
    seed: int
    status: str
    K: int
    K_w: int
    config: Config
    rows: list[dict[str, Any]]
    label: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def scenario_seed(self) -> int:
        """The scenario the run trained on: ``env.scenario_seed``, or the run's seed if that is -1
        (training seeds its first reset with the run's seed)."""
        s = self.config.env.scenario_seed
        return s if s >= 0 else self.seed


def load_run(path: str | Path) -> Run:
    """Load and check one run directory (``config.toml``, ``metrics.csv``, optional ``run.json``);
    raise `ReportError` naming it if it is missing, foreign or empty."""
    p = Path(path)
    if not p.exists():
        raise ReportError(f"{p}: run directory not found")
    if not p.is_dir():
        raise ReportError(f"{p}: not a directory (expected an hbrl run directory)")
    cfg_file, met_file, info_file = p / "config.toml", p / "metrics.csv", p / "run.json"
    missing = [f.name for f in (cfg_file, met_file) if not f.is_file()]
    if len(missing) == 2:
        raise ReportError(f"{p}: not an hbrl run directory (no config.toml, no metrics.csv)")
    if missing:
        raise ReportError(f"{p}: incomplete run directory ({missing[0]} is missing)")
    try:
        cfg = Config.from_toml(cfg_file.read_text(encoding="utf-8"), str(cfg_file))
    except (ConfigError, OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{cfg_file}: {exc}") from None
    try:
        rows = read_metrics(met_file)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ReportError(str(exc) if str(met_file) in str(exc) else f"{met_file}: {exc}") from None
    if not rows:
        raise ReportError(f"{met_file}: no episodes (empty run)")
    info: dict[str, Any] = {}
    if info_file.is_file():
        try:
            info = json.loads(info_file.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ReportError(f"{info_file}: not valid JSON ({exc})") from None
        if not isinstance(info, dict):
            raise ReportError(f"{info_file}: expected a JSON object")
    method = info.get("method", cfg.train.method)
    if method not in METHOD_NAMES or method == "pathmi":
        raise ReportError(f"{info_file}: unknown method {method!r}")
    seed = info.get("seed", cfg.env.scenario_seed if cfg.env.scenario_seed >= 0 else 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ReportError(f"{info_file}: seed must be an integer, got {seed!r}")
    status = str(info.get("status", "unknown"))
    return Run(p, method, seed, status, int(info.get("K", cfg.train.K)),
               int(info.get("K_w", cfg.explore.K_w)), cfg, rows, info=info)


def _flat_config(cfg: Config) -> dict[str, Any]:
    out = {}
    for sec, values in cfg.to_dict().items():
        if isinstance(values, dict):
            for k, v in values.items():
                out[f"{sec}.{k}"] = json.dumps(v)
    return out


def _assign_labels(runs: list[Run]) -> None:
    """Label = method, plus the config fields in which runs of that method differ (variants of
    an ablation, e.g. ``hbrl [K_w=20]``)."""
    for method in {r.method for r in runs}:
        group = [r for r in runs if r.method == method]
        flats = [_flat_config(r.config) for r in group]
        keys = sorted({k for f in flats for k in f} - _NOT_VARIANT)
        varying = [k for k in keys if len({f.get(k) for f in flats}) > 1]
        for r, f in zip(group, flats, strict=True):
            parts = [f"{k.split('.', 1)[1]}={_short(f.get(k))}" for k in varying]
            r.label = method + (f" [{', '.join(parts)}]" if parts else "")


def _short(v: str | None) -> str:
    if v is None:
        return "?"
    return v.strip('"')


def _method_rank(label: str) -> tuple[int, str]:
    m = label.split(" ", 1)[0]
    return (METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER), label)


# -- evaluation rollouts ------------------------------------------------------------------------

def _rust_ok() -> bool:
    try:
        from hbrl import _core  # noqa: F401
    except ImportError:
        return False
    return True


def _eval_env_config(run: Run, notes: list[str]) -> Any:
    env = run.config.env.replace(scenario_seed=run.scenario_seed)
    if env.backend == "rust" and not _rust_ok():
        msg = "the Rust core hbrl._core is not importable: evaluating with backend = 'numpy'"
        if msg not in notes:
            notes.append(msg)
        env = env.replace(backend="numpy")
    return env


def _snapshot(env: MultiUAVEnv, trajectory: NDArray[np.float64] | None) -> SimpleNamespace:
    """A copy of what `hbrl.render.draw_state` reads from an env (duck-typed)."""
    return SimpleNamespace(
        cfg=env.cfg, grid=env.grid, t=env.t, rho_bar=np.array(env.rho_bar),
        belief=SimpleNamespace(u=np.array(env.belief.u), var=np.array(env.belief.var)),
        positions=np.array(env.positions), trajectory=trajectory,
    )


@dataclass
class EvalResult:
    rows: list[dict[str, Any]]
    snapshots: dict[int, SimpleNamespace] = field(default_factory=dict)  #: by episode index
    frames: list[NDArray[np.uint8]] = field(default_factory=list)


def _rollouts(env_cfg: Any, policy: Callable[..., Any], on_reset: Callable[..., Any] | None,
              seeds: Sequence[int], snap_at: Sequence[int], gif: bool) -> EvalResult:
    from hbrl.env import MultiUAVEnv
    from hbrl.explore import run_episode

    env = MultiUAVEnv(env_cfg)
    out = EvalResult([])
    every = max(1, env_cfg.T // GIF_FRAMES)
    for i, s in enumerate(seeds):
        act = policy
        trail: list[NDArray[np.float64]] = []
        drawing = [0.0]  # seconds spent drawing frames: not part of the episode's wall_s
        if gif and i == 0:
            from hbrl.render import render_frame

            def act(e: Any, obs: Any, _trail: list = trail, _d: list = drawing) -> Any:
                _trail.append(np.array(e.positions))
                if e.t % every == 0:
                    t0 = time.perf_counter()
                    out.frames.append(render_frame(e, _trails(_trail), dpi=GIF_DPI))
                    _d[0] += time.perf_counter() - t0
                return policy(e, obs)

        res = run_episode(env, act, episode=i + 1, phase="eval", seed=s, record=True,
                          on_reset=on_reset)
        res.metrics["wall_s"] -= drawing[0]
        out.rows.append(res.metrics)
        if gif and i == 0:
            from hbrl.render import render_frame

            out.frames.append(render_frame(env, _trails(list(res.positions)), dpi=GIF_DPI))
        if i in snap_at:
            out.snapshots[i] = _snapshot(env, res.positions)
    return out


def _trails(history: list[NDArray[np.float64]]) -> list[NDArray[np.float64]]:
    h = np.asarray(history)  # (steps, N, 2)
    return [h[:, j, :] for j in range(h.shape[1])]


def _pathmi() -> tuple[Callable[..., Any], Callable[..., Any]]:
    from hbrl.planners import make_planner

    plan = make_planner("pathmi")
    return (lambda env, _obs: plan.act(env)), plan.reset


def _load_policy(run: Run) -> Callable[..., Any] | None:
    if run.method == "lgcp":
        return None
    try:
        from hbrl.training import load_policy
    except ImportError as exc:
        raise ReportError(f"{run.path}: cannot load the trained policy (hbrl.training is not "
                          f"available: {exc})") from exc
    try:
        _cfg, policy = load_policy(run.path)
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        raise ReportError(f"{run.path}: cannot load the trained policy ({exc})") from exc
    return policy


def _eval_summary(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    keys = ("reward", "belief_corr", "mean_var", "coverage", "wall_s")
    return {f"eval_{k}": float(np.mean([r[k] for r in rows])) for k in keys}


# -- the summary --------------------------------------------------------------------------------

def _num(x: float) -> str:
    a = abs(x)
    if a >= 1000:
        return f"{x:,.0f}"
    if a >= 10:
        return f"{x:.1f}"
    if a >= 0.01 or a == 0:
        return f"{x:.3f}"
    return f"{x:.2e}"


def _fmt_ep(x: float) -> str:
    return f"{x:.1f}"


def _fmt_3(x: float) -> str:
    return f"{x:.3f}"


#: (key, heading, formatter) of the training and the evaluation tables.
TRAIN_COLUMNS: tuple[tuple[str, str, Callable[[float], str]], ...] = (
    ("final_reward", "final reward", _num),
    ("convergence_episode", "conv. ep.", _fmt_ep),
    ("episodes_to_sac_final", "ep. to SAC", _fmt_ep),
    ("mean_var", "mean σ²", _fmt_3),
    ("belief_corr_final", "corr (final)", _fmt_3),
    ("wall_s_per_episode", "s / episode", _fmt_3),
)
EVAL_COLUMNS: tuple[tuple[str, str, Callable[[float], str]], ...] = (
    ("eval_reward", "eval reward", _num),
    ("eval_reward_vs_pathmi", "Δ vs PathMI", _num),
    ("eval_belief_corr", "corr (eval)", _fmt_3),
    ("eval_mean_var", "mean σ² (eval)", _fmt_3),
    ("eval_coverage", "coverage", _fmt_3),
    ("eval_wall_s", "s / episode", _fmt_3),
)
_METRIC_KEYS = [k for k, _, _ in TRAIN_COLUMNS + EVAL_COLUMNS] + ["pathmi_eval_reward"]


def evaluate(runs: list[Path], *, out: Path | None = None, episodes: int = 5, seed: int = 10_000,
             report: bool = False, console: Console | None = None,
             map_episodes: Sequence[int] = (0,)) -> dict[str, Any]:
    """Evaluate run directories and summarise them (see the module docstring and docs/report.md).

    Args:
        runs: run directories (``hbrl train --out``); grouped by method label and seed.
        out: folder for ``summary.json`` (and, with ``report``, the report and figures).
        episodes: evaluation episodes per run, seeds ``seed .. seed + episodes - 1`` (the same for
            every run and the PathMI baseline, so comparisons are paired); 0 skips evaluation.
        report: also write ``report.md``, ``report.html`` and the figures to ``out``.
        console: where the summary table is printed (default: a new rich Console).
        map_episodes: indices of the evaluation episodes whose final belief maps are drawn.

    Returns the summary dict (also ``out/summary.json``). Raises `ReportError` for a missing,
    empty or foreign run directory, or a bad option.
    """
    if not runs:
        raise ReportError("runs: give at least one run directory")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 0:
        raise ReportError(f"episodes: must be an integer >= 0, got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ReportError(f"seed: must be an integer >= 0, got {seed!r}")
    if report and out is None:
        raise ReportError("out: --report needs an output folder")
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise ReportError(f"{out}: exists and is not a directory")
    t_start = time.perf_counter()

    loaded: list[Run] = []
    seen: dict[Path, Run] = {}
    for p in runs:
        r = load_run(p)
        key = r.path.resolve()
        if key in seen:
            continue  # the same directory twice
        seen[key] = r
        loaded.append(r)
    _assign_labels(loaded)
    pairs: dict[tuple[str, int], Run] = {}
    for r in loaded:
        other = pairs.get((r.label, r.seed))
        if other is not None:
            raise ReportError(f"{r.path}: same method and seed as {other.path} "
                              f"({r.label}, seed {r.seed}); give each seed once")
        pairs[(r.label, r.seed)] = r
    labels = sorted({r.label for r in loaded}, key=_method_rank)
    groups = {lab: sorted((r for r in loaded if r.label == lab), key=lambda r: r.seed)
              for lab in labels}

    # pure SAC final reward per seed: the target of "episodes to reach the pure SAC final reward"
    sac_label = next((lab for lab in labels if groups[lab][0].method == "sac"), None)
    sac_finals: dict[int, float] = {}
    if sac_label is not None:
        for r in groups[sac_label]:
            sac_finals[r.seed] = run_metrics(r.rows)["final_reward"]  # type: ignore[assignment]
    sac_mean = float(np.mean(list(sac_finals.values()))) if sac_finals else None

    per_run: dict[Path, dict[str, Any]] = {}
    for r in loaded:
        target, kind = (sac_finals[r.seed], "paired") if r.seed in sac_finals else (sac_mean, "mean")
        m: dict[str, Any] = dict(run_metrics(r.rows, target))
        if target is not None:
            m["sac_target"], m["sac_target_kind"] = target, kind
        per_run[r.path] = m

    # evaluation: each policy and PathMI on the same seeds and scenario
    eval_seeds = list(range(seed, seed + episodes))
    notes: list[str] = []
    interrupted = [r for r in loaded if r.status != "complete"]
    for r in interrupted:
        notes.append(f"{r.path}: status {r.status!r} (metrics up to episode "
                     f"{r.rows[-1]['episode']} of K = {r.K})")
    snap_at = [i for i in map_episodes if 0 <= i < episodes]
    gif_label = next((lab for lab in labels if groups[lab][0].method == "hbrl"), labels[0])
    baseline: dict[str, EvalResult] = {}
    baseline_of: dict[Path, str] = {}
    evals: dict[Path, EvalResult] = {}
    if episodes:
        for lab in labels:
            for j, r in enumerate(groups[lab]):
                env_cfg = _eval_env_config(r, notes)
                key = json.dumps(env_cfg.to_dict(), sort_keys=True)
                baseline_of[r.path] = key
                want_gif = report and lab == gif_label and j == 0
                want_snap = snap_at if j == 0 else []
                try:
                    policy = _load_policy(r)
                except ReportError as exc:
                    if r.status == "complete":
                        raise
                    notes.append(f"{r.path}: not evaluated ({exc})")
                    continue
                if policy is None:  # a planner-only run: its policy is PathMI
                    if key not in baseline or (want_gif and not baseline[key].frames):
                        act, reset = _pathmi()
                        baseline[key] = _rollouts(env_cfg, act, reset, eval_seeds, snap_at,
                                                  want_gif)
                    evals[r.path] = baseline[key]
                    continue
                evals[r.path] = _rollouts(env_cfg, policy, None, eval_seeds, want_snap, want_gif)
                if key not in baseline:
                    act, reset = _pathmi()
                    baseline[key] = _rollouts(env_cfg, act, reset, eval_seeds, snap_at, False)
        for r in loaded:
            if r.path not in evals:
                continue
            m = per_run[r.path]
            m.update(_eval_summary(evals[r.path].rows))
            base = _eval_summary(baseline[baseline_of[r.path]].rows)
            m["pathmi_eval_reward"] = base["eval_reward"]
            m["eval_reward_vs_pathmi"] = m["eval_reward"] - base["eval_reward"]

    summary_groups = []
    for lab in labels:
        rs = groups[lab]
        stats = {k: mean_ci([per_run[r.path].get(k) for r in rs]).to_dict() for k in _METRIC_KEYS
                 if any(k in per_run[r.path] for r in rs)}
        if "episodes_to_sac_final" in stats:
            reached = sum(per_run[r.path].get("episodes_to_sac_final") is not None for r in rs)
            stats["episodes_to_sac_final"]["reached"] = f"{reached}/{len(rs)}"
        summary_groups.append({
            "label": lab, "method": rs[0].method, "name": _display(lab),
            "seeds": [r.seed for r in rs], "runs": [str(r.path) for r in rs],
            "K": rs[0].K, "K_w": rs[0].K_w, "metrics": stats,
        })
    pathmi_row = None
    if baseline and not any(g["method"] == "lgcp" for g in summary_groups):
        vals = [_eval_summary(b.rows) for b in baseline.values()]
        pathmi_row = {k: mean_ci([v[k] for v in vals]).to_dict() for k in vals[0]}
    summary: dict[str, Any] = {
        "hbrl_version": _version(),
        "eval_episodes": episodes, "eval_seeds": eval_seeds, "confidence": CONFIDENCE,
        "final_window": FINAL_WINDOW, "convergence_fraction": CONVERGENCE_FRACTION,
        "sac_final_reward": sac_mean,
        "groups": summary_groups,
        "pathmi_baseline": pathmi_row,
        "runs": [{"path": str(r.path), "label": r.label, "method": r.method, "seed": r.seed,
                  "status": r.status, "episodes": len(r.rows), "K": r.K, "K_w": r.K_w,
                  "scenario_seed": r.scenario_seed, "metrics": per_run[r.path]} for r in loaded],
        "notes": notes,
        "figures": [],
    }
    files: dict[str, bytes] = {}
    if report:
        figs = _figures(summary, groups, evals, baseline, baseline_of, labels, gif_label, snap_at,
                        eval_seeds)
        for name, caption, data in figs:
            files[f"figures/{name}"] = data
            summary["figures"].append({"file": f"figures/{name}", "caption": caption})
    summary["wall_s"] = time.perf_counter() - t_start
    text = json.dumps(_clean(summary), indent=2, allow_nan=False) + "\n"
    if report:
        files["report.md"] = _markdown(summary).encode("utf-8")
        files["report.html"] = _html(summary, files).encode("utf-8")
    if out is not None:
        files["summary.json"] = text.encode("utf-8")
        for name, data in files.items():  # everything is built: now write
            atomic_write(Path(out) / name, data)
    _print_table(summary, console)
    return json.loads(text)


def _version() -> str:
    from hbrl import __version__

    return __version__


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _display(label: str) -> str:
    m, _, rest = label.partition(" ")
    return METHOD_NAMES.get(m, m) + (f" {rest}" if rest else "")


def _cell(stat: dict[str, Any] | None, fmt: Callable[[float], str], sep: str = " ") -> str:
    if stat is None or stat.get("mean") is None:
        return "–"
    txt = fmt(stat["mean"]) + sep + ("(n=1)" if stat["ci95"] is None else f"± {fmt(stat['ci95'])}")
    if "reached" in stat:
        txt += f" [{stat['reached']}]"
    return txt


def _tables(summary: dict[str, Any], sep: str = " ", short: bool = False
            ) -> list[tuple[str, list[str], list[list[str]]]]:
    """The training and evaluation tables: (title, heading, rows), columns with data only."""
    out = []
    base = summary.get("pathmi_baseline")
    for title, cols in (("Training", TRAIN_COLUMNS), ("Evaluation", EVAL_COLUMNS)):
        present = [c for c in cols if any(c[0] in g["metrics"] for g in summary["groups"])]
        if not present:
            continue
        head = ["method", "n", *[h for _, h, _ in present]]
        rows = []
        for g in summary["groups"]:
            rows.append([g["label"] if short else g["name"], str(len(g["seeds"])),
                         *[_cell(g["metrics"].get(k), f, sep) for k, _, f in present]])
        if base and title == "Evaluation":
            rows.append(["pathmi" if short else METHOD_NAMES["pathmi"],
                         str(base["eval_reward"]["n"]),
                         *[_cell(base.get(k), f, sep) for k, _, f in present]])
        out.append((title, head, rows))
    return out


def _print_table(summary: dict[str, Any], console: Console | None) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    con = console if console is not None else Console()
    n = summary["eval_episodes"]
    for title, head, rows in _tables(summary, sep="\n", short=True):
        if title == "Evaluation":
            title += f" ({n} episodes per run, seeds {_seed_range(summary)}, paired)"
        table = Table(title=f"{title}: mean ± 95% CI over seeds", title_justify="left",
                      box=box.SIMPLE_HEAD)
        for i, h in enumerate(head):
            table.add_column(h, justify="left" if i == 0 else "right", overflow="fold",
                             no_wrap=i == 0)
        for row in rows:  # Text: labels such as "hbrl [K_w=20]" are not rich markup
            table.add_row(*(Text(c) for c in row))
        con.print(table)
    if any(g["metrics"].get("final_reward", {}).get("n") == 1 for g in summary["groups"]):
        con.print("(n=1): one seed, the confidence interval is undefined")
    for note in summary["notes"]:
        con.print(f"note: {note}", markup=False)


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
        if m in used_methods or m not in METHOD_COLOURS:
            out[lab] = next(extra)
        else:
            out[lab] = METHOD_COLOURS[m]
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
        ax.plot(x, mean, color=colours[lab], linewidth=1.4, label=f"{_display(lab)} (n={n})",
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
    names = [_ABLATION_NAMES[m] for m in present]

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


def _map_figure(rows: list[tuple[str, SimpleNamespace]], seed: int) -> bytes:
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


def _trajectory_figure(rows: list[tuple[str, SimpleNamespace]], seed: int) -> bytes:
    from hbrl.render import draw_state

    n = len(rows)
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fig = _new_figure((TRAJ_W * ncol, TRAJ_HEAD_H + TRAJ_H * nrow))
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    scratch = _new_figure((3, 1)).subplots(1, 2)  # draw_state draws 3 panels; keep the first
    for ax, (name, s) in zip(axes, rows, strict=False):
        traj = s.trajectory
        trails = [traj[:, j, :] for j in range(traj.shape[1])] if traj is not None else None
        draw_state([ax, *scratch], s, trails)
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


def _figures(summary: dict[str, Any], groups: dict[str, list[Run]],
             evals: dict[Path, EvalResult], baseline: dict[str, EvalResult],
             baseline_of: dict[Path, str], labels: Sequence[str], gif_label: str,
             snap_at: Sequence[int], eval_seeds: Sequence[int]) -> list[tuple[str, str, bytes]]:
    colours = _colours(labels)
    figs: list[tuple[str, str, bytes]] = []
    hl = []
    b = summary.get("pathmi_baseline")
    if b and b["eval_reward"]["mean"] is not None:
        hl.append((b["eval_reward"]["mean"], "PathMI planner (evaluation mean)",
                   METHOD_COLOURS["pathmi"]))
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
    if not evals:
        return figs
    for i in snap_at:
        rows = []
        for lab in labels:
            ev = evals.get(groups[lab][0].path)
            if ev is not None and i in ev.snapshots:
                rows.append((_display(lab), ev.snapshots[i]))
        if summary.get("pathmi_baseline"):
            base = baseline.get(baseline_of.get(groups[labels[0]][0].path, ""))
            if base is not None and i in base.snapshots:
                rows.append((METHOD_NAMES["pathmi"], base.snapshots[i]))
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
    ev = evals.get(groups[gif_label][0].path)
    if ev is not None and ev.frames:
        figs.append(("episode.gif",
                     f"Animation of evaluation episode seed {eval_seeds[0]} for "
                     f"{_display(gif_label)}: ground truth, belief mean and variance with the "
                     "agents' paths and footprints over time.", _gif(ev.frames)))
    return figs


# -- Markdown and HTML ----------------------------------------------------------------------------

_DEFINITIONS = (
    ("final reward", f"mean episode return of the last {FINAL_WINDOW} Phase-2 episodes (all "
     "episodes of a planner-only run); fewer when the run has fewer"),
    ("conv. ep.", "first Phase-2 episode (counted from episode 1 of Phase 1) whose return "
     "reaches 95% of the run's own final reward F, i.e. return ≥ F − 0.05·|F|"),
    ("ep. to SAC", "first Phase-2 episode whose return reaches the pure-SAC final reward "
     "(the SAC run of the same seed, else the SAC mean); [k/n]: seeds that reach it"),
    ("mean σ² (train)", "mean over all training episodes of the per-episode mean posterior "
     "variance"),
    ("corr", "Pearson correlation of exp(u) and ρ̄ over the grid at episode end: final window "
     "(train) or evaluation episodes (eval)"),
    ("eval reward", "mean return of the deterministic policy over the evaluation episodes"),
    ("Δ vs PathMI", "eval reward minus the PathMI planner's on the same seeds and scenario"),
    ("s / episode", "mean wall-clock seconds per training episode"),
)


def _markdown(summary: dict[str, Any]) -> str:
    lines = ["# hbrl evaluation report", "", _intro(summary), ""]
    for title, head, rows in _tables(summary):
        lines += [f"## {title}", "", "| " + " | ".join(head) + " |",
                  "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        lines.append("")
    lines += ["## Definitions", ""]
    lines += [f"- **{k}**: {v}." for k, v in _DEFINITIONS]
    lines += ["", "## Runs", "", "| run | method | seed | status | episodes | final reward |",
              "|---|---|---:|---|---:|---:|"]
    for r in summary["runs"]:
        lines.append(f"| `{r['path']}` | {r['label']} | {r['seed']} | {r['status']} | "
                     f"{r['episodes']} | {_num(r['metrics']['final_reward'])} |")
    if summary["notes"]:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in summary["notes"]]
    lines += ["", "## Figures", ""]
    for f in summary["figures"]:
        lines += [f"![{f['caption']}]({f['file']})", "", f"*{f['caption']}*", ""]
    return "\n".join(lines) + "\n"


def _intro(summary: dict[str, Any]) -> str:
    return (f"{len(summary['runs'])} runs in {len(summary['groups'])} method groups; "
            f"{summary['eval_episodes']} deterministic evaluation episodes per run (seeds "
            f"{_seed_range(summary)}, the same for every run and for the PathMI planner on the "
            "run's scenario). Values: mean ± half width of the 95% Student-t confidence interval "
            "over seeds; (n=1): one seed, interval undefined.")


def _seed_range(summary: dict[str, Any]) -> str:
    s = summary["eval_seeds"]
    if not s:
        return "none"
    return f"{s[0]}–{s[-1]}" if len(s) > 1 else str(s[0])


_CSS = """
body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;margin:2em auto;
max-width:1180px;color:#222;line-height:1.45;padding:0 1em}
h1{font-size:1.6em;border-bottom:2px solid #d62728;padding-bottom:.2em}
h2{font-size:1.2em;margin-top:1.6em}
table{border-collapse:collapse;font-size:.86em;margin:.6em 0}
th,td{border:1px solid #ccc;padding:.3em .55em}
th{background:#f2f2f2;text-align:left}
td.n{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
tr:nth-child(even) td{background:#fafafa}
figure{margin:1.2em 0}
figure img{max-width:100%;border:1px solid #e5e5e5}
figcaption{font-size:.86em;color:#555}
code{font-size:.9em}
ul.defs li{font-size:.9em}
"""


def _html(summary: dict[str, Any], files: dict[str, bytes]) -> str:
    esc = html.escape
    parts = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
             "<title>hbrl evaluation report</title>", f"<style>{_CSS}</style></head><body>",
             "<h1>hbrl evaluation report</h1>", f"<p>{esc(_intro(summary))}</p>"]
    for title, head, rows in _tables(summary):
        parts.append(f"<h2>{esc(title)}</h2><table><thead><tr>"
                     + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr></thead><tbody>")
        for r in rows:
            parts.append("<tr>" + f"<td>{esc(r[0])}</td>"
                         + "".join(f"<td class='n'>{esc(c)}</td>" for c in r[1:]) + "</tr>")
        parts.append("</tbody></table>")
    parts.append("<h2>Definitions</h2><ul class='defs'>")
    parts += [f"<li><b>{esc(k)}</b>: {esc(v)}.</li>" for k, v in _DEFINITIONS]
    parts.append("</ul><h2>Runs</h2><table><thead><tr><th>run</th><th>method</th><th>seed</th>"
                 "<th>status</th><th>episodes</th><th>final reward</th></tr></thead><tbody>")
    for r in summary["runs"]:
        parts.append(f"<tr><td><code>{esc(r['path'])}</code></td><td>{esc(r['label'])}</td>"
                     f"<td class='n'>{r['seed']}</td><td>{esc(r['status'])}</td>"
                     f"<td class='n'>{r['episodes']}</td>"
                     f"<td class='n'>{esc(_num(r['metrics']['final_reward']))}</td></tr>")
    parts.append("</tbody></table>")
    if summary["notes"]:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{esc(n)}</li>" for n in summary["notes"])
                     + "</ul>")
    parts.append("<h2>Figures</h2>")
    for f in summary["figures"]:
        mime = "image/gif" if f["file"].endswith(".gif") else "image/png"
        data = base64.b64encode(files[f["file"]]).decode("ascii")
        parts.append(f"<figure><img alt='{esc(f['caption'], quote=True)}' "
                     f"src='data:{mime};base64,{data}'><figcaption>{esc(f['caption'])}"
                     "</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"

