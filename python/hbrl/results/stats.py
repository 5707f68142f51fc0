"""Statistics over seeds: means and intervals, paired comparisons, the staged stopping rule,
rliable's aggregates, and the one formatter of numbers and mean ± CI in tables.

Pure functions on numbers; `hbrl.results.metrics` computes the per-run numbers they take (and re-exports
these names), `hbrl.results.comparison` pairs runs and applies them. The definitions are those of
docs/sweep.md:

- `mean_ci`: mean and Student-t interval over seeds (`Stat`); `curve_stats` per episode;
  `fmt_stat` formats any mean ± CI, `fmt_num` any number.
- `paired_stats`: the paired difference, its interval and MDE, in % of the baseline mean.
- `ratio_stats`: the per-seed log ratio ``log(a / b)``: its back-transformed mean and t-interval in
  %, the wins and the exact two-sided sign test (`sign_test_p`).
- `pairs_for_power`, `stopping_decision`: the pairs a paired t-test needs; the staged headline's
  pre-registered rule.
- `normalized_score`: ``(R - R_random) / (R_oracle - R_random)``.
- `score_aggregates`, `performance_profiles`: rliable's IQM, mean and probability of improvement
  with stratified-bootstrap intervals; score-distribution profiles.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BOOTSTRAP_REPS",
    "BOOTSTRAP_SEED",
    "CONFIDENCE",
    "Stat",
    "curve_stats",
    "fmt_num",
    "fmt_stat",
    "mean_ci",
    "normalized_score",
    "paired_stats",
    "pairs_for_power",
    "performance_profiles",
    "ratio_stats",
    "score_aggregates",
    "sign_test_p",
    "stopping_decision",
    "t_quantile",
]

CONFIDENCE = 0.95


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
