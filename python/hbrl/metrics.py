"""Metrics: per-run metrics of a metrics CSV, statistics over seeds and paired comparisons.

Pure functions on numbers, shared by `hbrl.report`, `hbrl.sweep` and the CLI. The definitions are
those of docs/report.md (per run) and docs/sweep.md (paired comparisons):

- `run_metrics`: final reward, convergence episode, episodes to the pure-SAC final reward, ...,
  one function per metric over a run's metrics rows (`run_final_reward`, `final_service`, ...);
  `hbrl.metric_registry` names them.
- `final_eval_return`, `final_actor_return`, `eval_returns`, `eval_episodes_to_reach`: over a
  run's evaluation rows (the evaluation during training, `hbrl.train_eval`).
- `mean_ci`: mean and Student-t interval over seeds (`Stat`); `fmt_stat` formats any mean ± CI.
- `paired_stats`: the paired difference, its interval and MDE, in % of the baseline mean.
- `ratio_stats`: the per-seed log ratio ``log(a / b)``: its back-transformed mean and t-interval in
  %, the wins and the exact two-sided sign test.
- `normalized_score`: ``(R - R_random) / (R_oracle - R_random)``.
- `align_rows`: cut two runs' episodes to equal total or equal SAC (Phase-2) episodes
  (`eval_rows_within`: their evaluation rows to the episodes kept).
- `switch_dip`: the worst of the first SAC episodes after the switch, over the Phase-1 mean.
- `warmstart_scorecard`: per seed, a warm start against pure SAC and its demonstrator alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ALIGNMENTS",
    "CONFIDENCE",
    "CONVERGENCE_FRACTION",
    "FINAL_WINDOW",
    "Stat",
    "align_rows",
    "belief_corr_final",
    "convergence_episode",
    "curve_stats",
    "episodes_to_reach",
    "eval_episodes_to_reach",
    "eval_returns",
    "eval_rows_within",
    "final_actor_return",
    "final_eval_return",
    "final_overlap",
    "final_reward",
    "final_service",
    "fmt_num",
    "fmt_stat",
    "learning_rows",
    "mean_ci",
    "normalized_score",
    "paired_stats",
    "performance_profiles",
    "ratio_stats",
    "reach_threshold",
    "run_convergence_episode",
    "run_episodes_to_reach",
    "run_final_reward",
    "run_mean_var",
    "run_metrics",
    "sac_target",
    "score_aggregates",
    "sign_test_p",
    "switch_dip",
    "t_quantile",
    "wall_s_per_episode",
    "warmstart_scorecard",
]

#: Episodes averaged for the final reward (the paper: "the last 20 episodes").
FINAL_WINDOW = 20
#: Fraction of a run's own final reward that defines convergence (the paper: 95 %).
CONVERGENCE_FRACTION = 0.95
CONFIDENCE = 0.95
#: ``total``: compare runs at equal total episodes (Phase 1 counts towards K, as in the paper);
#: ``sac``: at equal Phase-2 (SAC) episodes.
ALIGNMENTS = ("total", "sac")
#: SAC episodes right after the switch that `switch_dip` looks at.
SWITCH_EPISODES = 5
Alignment = Literal["total", "sac"]


# -- formatting -----------------------------------------------------------------------------------

def fmt_num(x: float) -> str:
    """A number for tables: ``64,052``, ``64.1``, ``0.641`` or ``6.41e-03`` by magnitude."""
    a = abs(x)
    if a >= 1000:
        return f"{x:,.0f}"
    if a >= 10:
        return f"{x:.1f}"
    if a >= 0.01 or a == 0:
        return f"{x:.3f}"
    return f"{x:.2e}"


def fmt_stat(mean: float | None, ci: float | None, fmt: Callable[[float], str] | None = None,
             sep: str = " ") -> str:
    """The one mean ± CI formatter: ``"mean ± ci"``, ``"mean (n=1)"`` without an interval, ``–``
    without a mean (None or NaN). ``sep`` goes between the mean and the rest (a newline in narrow
    console tables)."""
    f = fmt or fmt_num
    if mean is None or not math.isfinite(float(mean)):
        return "–"
    if ci is None or not math.isfinite(float(ci)):
        return f"{f(mean)}{sep}(n=1)"
    return f"{f(mean)}{sep}± {f(ci)}"


# -- over seeds -----------------------------------------------------------------------------------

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
        return fmt_stat(self.mean, self.ci, fmt)


def t_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of Student's t with ``dof`` degrees of freedom."""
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
    half = t_quantile(0.5 + confidence / 2, n - 1) * s / math.sqrt(n)
    return Stat(mean, half, n, xs)


def curve_stats(curves: Sequence[Sequence[float]], confidence: float = CONFIDENCE
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per-episode mean and CI band ``(mean, low, high)`` of curves of possibly unequal lengths
    (episode i uses the curves that have it; the band is NaN where fewer than two do)."""
    n = max((len(c) for c in curves), default=0)
    mean, low, high = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    for i in range(n):
        s = mean_ci([c[i] for c in curves if len(c) > i], confidence)
        mean[i] = np.nan if s.mean is None else s.mean
        if s.mean is not None and s.ci is not None:
            low[i], high[i] = s.mean - s.ci, s.mean + s.ci
    return mean, low, high


# -- paired comparisons ---------------------------------------------------------------------------

def paired_stats(diffs: Sequence[float], base: Sequence[float]) -> dict[str, Any]:
    """`mean_ci` of the paired differences ``diffs`` (method - baseline, one per seed), the
    80%-power minimum detectable effect ``(t_0.975 + t_0.8) * sd / sqrt(n)``, and all three in %
    of the mean of the baseline values ``base``. Keys: ``n``, ``baseline_mean``, ``diff``,
    ``diff_ci95``, ``rel_pct``, ``rel_ci95_pct``, ``mde_pct`` (NaN where undefined)."""
    stat = mean_ci(diffs)
    n = stat.n
    ci = math.nan if stat.ci is None else stat.ci
    mde = ci * (1.0 + t_quantile(0.8, n - 1) / t_quantile(0.975, n - 1)) if n > 1 else math.nan
    bmean = sum(base) / n
    pct = (lambda x: 100.0 * x / abs(bmean)) if bmean else (lambda x: math.nan)
    return {"n": n, "baseline_mean": bmean, "diff": stat.mean, "diff_ci95": ci,
            "rel_pct": pct(stat.mean), "rel_ci95_pct": pct(ci), "mde_pct": pct(mde)}


def sign_test_p(wins: int, n: int) -> float:
    """Exact two-sided sign test: ``P(|W - n/2| >= |wins - n/2|)`` for ``W ~ Binomial(n, 1/2)``,
    i.e. ``min(1, 2 * P(W <= min(wins, n - wins)))``; 1 for ``n = 0``."""
    if n <= 0:
        return 1.0
    k = min(wins, n - wins)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def ratio_stats(a: Sequence[float], b: Sequence[float], confidence: float = CONFIDENCE
                ) -> dict[str, Any]:
    """Paired per-seed log ratios ``log(a_i / b_i)`` of a method ``a`` and its baseline ``b``.

    ``ratio_pct`` is ``100 (exp(mean) - 1)``, the geometric-mean change in %, and
    ``ratio_ci_low_pct``/``ratio_ci_high_pct`` back-transform the Student-t interval of the mean
    log ratio the same way (NaN with fewer than two ratios). A pair where either value is not
    positive has no log ratio: it is left out of these and counted in ``n_nonpositive``;
    ``n_ratio`` is the number of ratios. ``wins`` counts the pairs with ``a > b`` among all pairs
    with ``a != b`` (ties are left out of the sign test, as usual), and ``sign_p`` is the exact
    two-sided sign test of those (`sign_test_p`)."""
    if len(a) != len(b):
        raise ValueError(f"ratio_stats: {len(a)} method values but {len(b)} baseline values")
    logs = [math.log(x / y) for x, y in zip(a, b, strict=True) if x > 0 and y > 0]
    stat = mean_ci(logs, confidence)
    pct = (lambda v: 100.0 * math.expm1(v)) if stat.mean is not None else (lambda v: math.nan)
    mean = math.nan if stat.mean is None else stat.mean
    lo = hi = math.nan
    if stat.mean is not None and stat.ci is not None:
        lo, hi = pct(stat.mean - stat.ci), pct(stat.mean + stat.ci)
    wins = sum(x > y for x, y in zip(a, b, strict=True))
    untied = sum(x != y for x, y in zip(a, b, strict=True))
    return {"ratio_pct": pct(mean) if stat.mean is not None else math.nan,
            "ratio_ci_low_pct": lo, "ratio_ci_high_pct": hi, "n_ratio": stat.n,
            "n_nonpositive": len(a) - stat.n, "wins": wins, "sign_p": sign_test_p(wins, untied)}


def pairs_for_power(sd: float, effect: float = math.log(1.1), power: float = 0.8,
                    confidence: float = CONFIDENCE, n_min: int = 2, n_max: int = 100_000) -> int:
    """Pairs a paired t-test needs for ``power`` against a true mean ``effect`` of the per-pair
    values whose standard deviation is ``sd``: the smallest ``n >= n_min`` with
    ``n >= ((t_{(1+c)/2, n-1} + t_{power, n-1}) sd / effect)^2`` (the usual formula with the
    t quantiles at the planned ``n``'s own degrees of freedom). Capped at ``n_max``."""
    if not (sd >= 0.0 and effect > 0.0 and math.isfinite(sd)):
        raise ValueError(f"pairs_for_power: sd must be finite and >= 0, effect > 0 "
                         f"(got sd={sd}, effect={effect})")
    from scipy.stats import norm

    # the normal quantiles give a lower bound (t > z), so the scan starts there
    z = float(norm.ppf(0.5 + confidence / 2) + norm.ppf(power))
    n = max(n_min, math.ceil((z * sd / effect) ** 2))
    while n < n_max:
        need = ((t_quantile(0.5 + confidence / 2, n - 1) + t_quantile(power, n - 1))
                * sd / effect) ** 2
        if n >= need:
            return n
        n += 1
    return n_max


def stopping_decision(a: Sequence[float], b: Sequence[float], *, look: int = 20,
                      margin_pct: float = 10.0, confidence: float = CONFIDENCE
                      ) -> dict[str, Any]:
    """The staged headline's pre-registered rule on paired values (method ``a``, baseline ``b``),
    in seed order.

    Before ``look`` pairs: ``decision = "wait"``. The look is taken once, on the first ``look``
    pairs, with the per-seed log ratios' 95% interval back-transformed to % (`ratio_stats`):
    ``"effect"`` if it excludes 0, ``"no effect"`` if it lies within ``±margin_pct``, else
    ``"extend"`` with ``n_needed``, the pairs for 80% power against a ``margin_pct`` change at
    the look's spread (`pairs_for_power` with ``sd`` of the log ratios and
    ``effect = log(1 + margin_pct / 100)``). Past the look the rule does not look again: a stop
    keeps the look's decision, and an extension keeps its ``n_needed`` as the target, reads
    ``"extend"`` until the target is reached, and then gives the verdict on all pairs
    (``"effect"``, ``"no effect"`` or, where neither, ``"inconclusive"``). Before the look
    ``n_needed`` is that of all pairs (given with at least 2 NaN-free ratios). The other keys
    hold `ratio_stats` on all pairs, ``n_pairs`` and ``look``."""
    stats = ratio_stats(a, b, confidence)
    out: dict[str, Any] = {**stats, "n_pairs": len(a), "look": look}
    if len(a) < look:
        return {**out, "decision": "wait", "n_needed": _pairs_needed(a, b, margin_pct,
                                                                     confidence)}
    at_look = stats if len(a) == look else ratio_stats(a[:look], b[:look], confidence)
    decision = _verdict(at_look, margin_pct)
    n_needed = _pairs_needed(a[:look], b[:look], margin_pct, confidence)
    if decision == "extend" and n_needed is not None and len(a) >= max(n_needed, look + 1):
        final = _verdict(stats, margin_pct)
        decision = "inconclusive" if final == "extend" else final
    return {**out, "decision": decision, "n_needed": n_needed}


def _verdict(stats: dict[str, Any], margin_pct: float) -> str:
    """``effect`` / ``no effect`` / ``extend`` from a `ratio_stats` interval (``wait`` while
    it is not finite)."""
    lo, hi = stats["ratio_ci_low_pct"], stats["ratio_ci_high_pct"]
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "wait"
    if lo > 0.0 or hi < 0.0:
        return "effect"
    if -margin_pct < lo and hi < margin_pct:
        return "no effect"
    return "extend"


def _pairs_needed(a: Sequence[float], b: Sequence[float], margin_pct: float,
                  confidence: float) -> int | None:
    """`pairs_for_power` at the spread of the log ratios of ``a`` / ``b`` (None with < 2)."""
    logs = [math.log(x / y) for x, y in zip(a, b, strict=True) if x > 0 and y > 0]
    if len(logs) < 2:
        return None
    return pairs_for_power(float(np.std(logs, ddof=1)), math.log1p(margin_pct / 100.0),
                           confidence=confidence)


def normalized_score(reward: float | None, random: float, oracle: float) -> float | None:
    """``(R - R_random) / (R_oracle - R_random)``: 0 at the random planner, 1 at the oracle, on
    the same seed and scenario. None when ``reward`` is None or the two references coincide."""
    if reward is None or oracle == random:
        return None
    return (float(reward) - random) / (oracle - random)


# -- per run ----------------------------------------------------------------------------------------

def learning_rows(phases: Sequence[str]) -> NDArray[np.bool_]:
    """Which episodes count for the final reward and convergence: the Phase-2 ("train") episodes
    when the run has any, else all episodes (a planner-only run such as ``lgcp``)."""
    ph = np.asarray(phases, dtype=object)
    train = ph == "train"
    return train if train.any() else np.ones(len(ph), dtype=bool)


def final_reward(rewards: Sequence[float] | NDArray[Any], window: int = FINAL_WINDOW) -> float:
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


def episodes_to_reach(episodes: Sequence[int] | NDArray[Any],
                      rewards: Sequence[float] | NDArray[Any], target: float,
                      phases: Sequence[str] | None = None, *, fraction: float = 1.0) -> int | None:
    """The first learning episode (see `learning_rows`) whose reward is at least
    ``reach_threshold(target, fraction)`` (``target`` itself by default); None if none does."""
    ep = np.asarray(episodes)
    r = np.asarray(rewards, dtype=np.float64)
    use = learning_rows(phases if phases is not None else ["train"] * len(r))
    hits = np.flatnonzero(use & (r >= reach_threshold(target, fraction)))
    return int(ep[hits[0]]) if hits.size else None


def _learning(rows: Sequence[dict[str, Any]], column: str) -> NDArray[np.float64]:
    """``column`` of the learning episodes (`learning_rows`) as floats."""
    use = learning_rows([str(r["phase"]) for r in rows])
    return np.asarray([r[column] for r in rows], dtype=np.float64)[use]


def final_service(rows: Sequence[dict[str, Any]], window: int = FINAL_WINDOW) -> float | None:
    """Mean ``service`` (the reward's service term ``N_req``) of the last ``window`` learning
    episodes: comparable across reward weights and overlap modes, where the reward is not."""
    return _nanmean(_learning(rows, "service")[-window:])


def final_overlap(rows: Sequence[dict[str, Any]], window: int = FINAL_WINDOW) -> float | None:
    """Mean ``overlap`` (the episode's ``P_overlap``) of the last ``window`` learning episodes."""
    return _nanmean(_learning(rows, "overlap")[-window:])


def run_convergence_episode(rows: Sequence[dict[str, Any]], window: int = FINAL_WINDOW) -> int:
    """`convergence_episode` of a run's metrics rows."""
    return convergence_episode([int(r["episode"]) for r in rows], [float(r["reward"]) for r in rows],
                               [str(r["phase"]) for r in rows], window=window)


def run_episodes_to_reach(rows: Sequence[dict[str, Any]], target: float) -> int | None:
    """`episodes_to_reach` of a run's metrics rows: the first learning episode (its number,
    Phase 1 counted) whose reward is at least ``target``; None if none is."""
    return episodes_to_reach([int(r["episode"]) for r in rows], [float(r["reward"]) for r in rows],
                             target, [str(r["phase"]) for r in rows])


def run_mean_var(rows: Sequence[dict[str, Any]]) -> float | None:
    """Mean ``mean_var`` over all episodes of a run (both phases)."""
    return _nanmean([r["mean_var"] for r in rows])


def belief_corr_final(rows: Sequence[dict[str, Any]], window: int = FINAL_WINDOW) -> float | None:
    """Mean ``belief_corr`` over the same final window of learning episodes as the reward."""
    return _nanmean(_learning(rows, "belief_corr")[-window:])


def wall_s_per_episode(rows: Sequence[dict[str, Any]]) -> float | None:
    """Mean ``wall_s`` over all episodes of a run."""
    return _nanmean([r["wall_s"] for r in rows])


def run_metrics(rows: Sequence[dict[str, Any]], sac_target: float | None = None,
                window: int = FINAL_WINDOW) -> dict[str, float | int | None]:
    """The per-run training metrics of one metrics CSV (rows of `hbrl.io.read_metrics`):
    ``final_reward`` (`run_final_reward`), `final_service` and `final_overlap` (the episode
    sums of the reward's service and overlap terms, same window), ``convergence_episode``,
    ``episodes_to_sac_final`` (when ``sac_target`` is given), ``mean_var``, `belief_corr_final`,
    `wall_s_per_episode` and `switch_dip`. NaN entries (not recorded) are left out of these
    means; None if all are NaN. `hbrl.metric_registry` names the same functions, one per
    metric."""
    out: dict[str, float | int | None] = {
        "final_reward": run_final_reward(rows, window),
        "final_service": final_service(rows, window),
        "final_overlap": final_overlap(rows, window),
        "convergence_episode": run_convergence_episode(rows, window),
        "mean_var": run_mean_var(rows),
        "belief_corr_final": belief_corr_final(rows, window),
        "wall_s_per_episode": wall_s_per_episode(rows),
        "switch_dip": switch_dip(rows),
    }
    if sac_target is not None:
        out["episodes_to_sac_final"] = run_episodes_to_reach(rows, sac_target)
    return out


# -- per run, from its evaluation rows (the evaluation during training, `hbrl.train_eval`) ----------

def final_eval_return(eval_rows: Sequence[dict[str, Any]]) -> float | None:
    """A run's final evaluation return: `hbrl.train_eval.final_eval_return` (the mean ``reward``
    of the rows with the largest ``episode``, policy ``actor+planner`` where present, else
    ``actor``, else ``planner``); None without rows."""
    if not eval_rows:
        return None
    from hbrl.train_eval import final_eval_return as final

    return final(eval_rows)


def final_actor_return(eval_rows: Sequence[dict[str, Any]]) -> float | None:
    """The same for the actor alone: `final_eval_return` of the ``actor`` rows, or of the
    ``planner`` rows of a run that has no actor (a planner-only run); None without rows."""
    actor = [r for r in eval_rows if r["policy"] == "actor"]
    return final_eval_return(actor or [r for r in eval_rows if r["policy"] == "planner"])


def eval_returns(eval_rows: Sequence[dict[str, Any]]) -> list[tuple[int, float]]:
    """``(episode, return)`` of every evaluation point in episode order, the return chosen as
    `final_eval_return` chooses it (``actor+planner`` where present, else ``actor``, else
    ``planner``)."""
    at: dict[int, list[dict[str, Any]]] = {}
    for r in eval_rows:
        at.setdefault(int(r["episode"]), []).append(r)
    out = []
    for episode in sorted(at):
        value = final_eval_return(at[episode])
        if value is not None:
            out.append((episode, value))
    return out


def eval_episodes_to_reach(eval_rows: Sequence[dict[str, Any]], target: float,
                           fraction: float = CONVERGENCE_FRACTION) -> int | None:
    """The first evaluation point (its ``episode``: the episodes completed, Phase 1 counted) whose
    return (`eval_returns`) is at least ``reach_threshold(target, fraction)``; None if none is."""
    threshold = reach_threshold(target, fraction)
    return next((ep for ep, value in eval_returns(eval_rows) if value >= threshold), None)


def switch_dip(rows: Sequence[dict[str, Any]], first: int = SWITCH_EPISODES) -> float | None:
    """The lowest return among the first ``first`` Phase-2 (``train``) episodes divided by the
    mean return of the run's Phase-1 (``explore``) episodes: 1 means no dip at the switch from
    the planner to the learner, 0.88 the paper's dip of about 12%. None for a run without both
    phases or with a Phase-1 mean that is not positive."""
    ph = [str(r["phase"]) for r in rows]
    explore = [float(r["reward"]) for r, p in zip(rows, ph, strict=True) if p == "explore"]
    train = [float(r["reward"]) for r, p in zip(rows, ph, strict=True) if p == "train"]
    base = _nanmean(explore)
    if base is None or base <= 0 or not train:
        return None
    return min(train[:first]) / base


def warmstart_scorecard(warm: Mapping[int, Sequence[dict[str, Any]]],
                        sac: Mapping[int, Sequence[dict[str, Any]]],
                        demonstrator: Mapping[int, Sequence[dict[str, Any]]] | None = None, *,
                        dip_floor: float = 0.9, first: int = SWITCH_EPISODES
                        ) -> list[dict[str, Any]]:
    """One row per seed that ``warm`` and ``sac`` share (metrics rows per seed) with what a warm
    start must show on it:

    - ``final``, ``sac_final``, ``log_ratio``: the final rewards and ``log(final / sac_final)``
      (None unless both are positive);
    - ``switch_dip`` (`switch_dip`) and ``no_dip``: ``switch_dip >= dip_floor``;
    - ``demo_final`` (the demonstrator alone, e.g. ``lgcp`` with the same planner, same seed) and
      ``above_demo``: ``final >= demo_final``; ``no_collapse`` = ``no_dip`` and ``above_demo``;
    - ``sac_needs``: the first episode where pure SAC reaches its own final reward;
      ``warm_needs``: the first episode (Phase 1 counted, as in the paper) where the warm start
      reaches it (None if never); ``speed_ratio`` = ``warm_needs / sac_needs``.
    """
    out = []
    for seed in sorted(set(warm) & set(sac)):
        w, s = warm[seed], sac[seed]
        fw, fs = run_final_reward(w), run_final_reward(s)
        ep_s = [int(r["episode"]) for r in s]
        rew_s = [float(r["reward"]) for r in s]
        sac_needs = episodes_to_reach(ep_s, rew_s, fs, [str(r["phase"]) for r in s])
        warm_needs = episodes_to_reach([int(r["episode"]) for r in w],
                                       [float(r["reward"]) for r in w], fs,
                                       [str(r["phase"]) for r in w])
        dip = switch_dip(w, first)
        demo = (run_final_reward(demonstrator[seed]) if demonstrator and seed in demonstrator
                else None)
        no_dip = dip is not None and dip >= dip_floor
        above = demo is None or fw >= demo
        out.append({
            "seed": seed, "final": fw, "sac_final": fs,
            "log_ratio": math.log(fw / fs) if fw > 0 and fs > 0 else None,
            "switch_dip": dip, "no_dip": no_dip, "demo_final": demo, "above_demo": above,
            "no_collapse": no_dip and above, "sac_needs": sac_needs, "warm_needs": warm_needs,
            "speed_ratio": (warm_needs / sac_needs if warm_needs is not None and sac_needs
                            else None),
        })
    return out


def run_final_reward(rows: Sequence[dict[str, Any]], window: int = FINAL_WINDOW) -> float:
    """A run's final reward from its metrics rows: `final_reward` of its learning episodes
    (`learning_rows`: the Phase-2 ones, or all of a planner-only run)."""
    use = learning_rows([str(r["phase"]) for r in rows])
    return final_reward(np.asarray([float(r["reward"]) for r in rows])[use], window)


def _nanmean(values: Any) -> float | None:
    """Mean of the finite values (a Phase-1 row read from a warm-start buffer has NaN where the
    buffer keeps no per-episode value); None when there is none."""
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def sac_target(sac_finals: dict[int, float], seed: int) -> tuple[float | None, str]:
    """The target of ``episodes_to_sac_final`` for a run with ``seed``: the pure-SAC final reward
    of the same seed (``"paired"``), else the mean over the SAC seeds (``"mean"``), else
    ``(None, "")``. ``sac_finals`` maps seed -> SAC final reward."""
    if seed in sac_finals:
        return sac_finals[seed], "paired"
    if sac_finals:
        return float(np.mean(list(sac_finals.values()))), "mean"
    return None, ""


def n_sac_episodes(rows: Sequence[dict[str, Any]]) -> int:
    """Phase-2 (``train``) episodes of a run; all episodes of a planner-only run."""
    return int(learning_rows([str(r["phase"]) for r in rows]).sum())


def align_rows(a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]],
               align: Alignment = "total") -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Cut two runs' metrics rows to a common length before comparing them.

    ``total``: both keep their first ``min(len(a), len(b))`` episodes (Phase 1 counts towards K:
    runs of one sweep have equal K, so nothing is cut). ``sac``: both keep their Phase-1 rows and
    their first ``m`` learning episodes (`learning_rows`), ``m`` the smaller number of learning
    episodes of the two; with K = 40 and K_w = 10 a warm-started run's 30 SAC episodes meet pure
    SAC's first 30."""
    if align not in ALIGNMENTS:
        raise ValueError(f"align: must be one of {ALIGNMENTS}, got {align!r}")
    if align == "total":
        n = min(len(a), len(b))
        return list(a[:n]), list(b[:n])
    m = min(n_sac_episodes(a), n_sac_episodes(b))
    return _first_learning(a, m), _first_learning(b, m)


def eval_rows_within(eval_rows: Sequence[dict[str, Any]], rows: Sequence[dict[str, Any]]
                     ) -> list[dict[str, Any]]:
    """The evaluation rows made within the episodes of ``rows`` (a run's metrics rows, possibly
    cut by `align_rows`): those whose ``episode`` is at most the last episode kept."""
    last = max((int(r["episode"]) for r in rows), default=0)
    return [r for r in eval_rows if int(r["episode"]) <= last]


def _first_learning(rows: Sequence[dict[str, Any]], m: int) -> list[dict[str, Any]]:
    use = learning_rows([str(r["phase"]) for r in rows])
    keep = np.cumsum(use) <= m
    return [r for r, k, u in zip(rows, keep, use, strict=True) if k or not u]


# -- aggregates over seeds with rliable (Agarwal et al., NeurIPS 2021) -----------------------------

#: Bootstrap replications of the rliable intervals, and the seed of their generator.
BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0


def score_aggregates(scores: Mapping[str, Sequence[float | None]], baseline: str | None = None, *,
                     reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED,
                     confidence: float = CONFIDENCE) -> dict[str, dict[str, Any]]:
    """rliable's aggregates of normalised scores per method (``scores``: method -> per-seed
    scores, one task): the interquartile mean (``iqm``) and the mean (``mean``), each with its
    stratified-bootstrap percentile interval (``*_low``, ``*_high``), and with ``baseline`` the
    probability of improvement ``P(X > Y)`` of each other method's score X over the baseline's Y
    (``poi``, ``poi_low``, ``poi_high``; ties count 1/2). ``reps`` replications drawn from a
    generator seeded with ``seed``: the same input gives the same intervals. NaN values are left
    out; a method with no score is left out."""
    from rliable import metrics as rm

    data = {k: _column(v) for k, v in scores.items()}
    data = {k: v for k, v in data.items() if v.size}
    out: dict[str, dict[str, Any]] = {}
    if not data:
        return out

    def agg(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array([rm.aggregate_iqm(x), rm.aggregate_mean(x)])

    point, ci = _interval_estimates(data, agg, reps=reps, confidence_interval_size=confidence,
                                           seed=seed)
    for k in data:
        out[k] = {"n": int(data[k].shape[0]),
                  "iqm": float(point[k][0]), "iqm_low": float(ci[k][0, 0]),
                  "iqm_high": float(ci[k][1, 0]), "mean": float(point[k][1]),
                  "mean_low": float(ci[k][0, 1]), "mean_high": float(ci[k][1, 1])}
    if baseline is not None and baseline in data:
        pairs = {k: (data[k], data[baseline]) for k in data if k != baseline}
        if pairs:
            p, pci = _interval_estimates(pairs, rm.probability_of_improvement, reps=reps,
                                                confidence_interval_size=confidence,
                                                seed=seed)
            for k in pairs:
                lo, hi = np.ravel(pci[k])[:2]
                out[k].update(poi=float(np.ravel(p[k])[0]), poi_low=float(lo), poi_high=float(hi))
    return out


def performance_profiles(scores: Mapping[str, Sequence[float | None]], taus: Sequence[float], *,
                         reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED,
                         confidence: float = CONFIDENCE
                         ) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """rliable's score-distribution performance profile per method: the fraction of seeds whose
    normalised score exceeds each ``tau``, ``(len(taus),)``, and its stratified-bootstrap interval
    ``(2, len(taus))`` (low row, high row)."""
    from rliable import library as rly

    data = {k: _column(v) for k, v in scores.items()}
    data = {k: v for k, v in data.items() if v.size}
    if not data:
        return {}
    tau = np.asarray(taus, dtype=np.float64)
    point, ci = _interval_estimates(data, lambda x: rly.score_distributions(x, tau),
                                           reps=reps, confidence_interval_size=confidence,
                                           seed=seed)
    return {k: (np.asarray(point[k], float), np.asarray(ci[k], float)) for k in data}


def _interval_estimates(data: dict[str, Any], func: Callable[..., Any], *, reps: int,
                        confidence_interval_size: float, seed: int) -> tuple[dict, dict]:
    """``rliable.library.get_interval_estimates`` (stratified bootstrap, percentile intervals)
    with reproducible draws: rliable draws its bootstrap indices from NumPy's global generator
    (``np.random.choice``), so that generator is seeded with ``seed`` for the call and its state
    restored afterwards."""
    import warnings

    from rliable import library as rly

    state = np.random.get_state()  # noqa: NPY002 (rliable draws from the global generator)
    np.random.seed(seed)  # noqa: NPY002
    try:
        with warnings.catch_warnings():  # arch's notice about rliable's random_state=None
            warnings.filterwarnings("ignore", category=FutureWarning)
            return rly.get_interval_estimates(data, func, reps=reps,
                                              confidence_interval_size=confidence_interval_size)
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _column(values: Sequence[float | None]) -> NDArray[np.float64]:
    """Finite values as an ``(n_seeds, 1)`` array: seeds are rliable's runs, one task."""
    a = np.asarray([float(v) for v in values if v is not None and math.isfinite(float(v))])
    return a.reshape(-1, 1)
