"""Metrics: the per-run metrics of a run's metrics and evaluation rows.

Pure functions on numbers, shared by `hbrl.results.report`, `hbrl.sweeps.sweep` and the CLI. The
definitions are those of docs/report.md (per run); the statistics over seeds and the paired
comparisons are `hbrl.results.stats` (its names are importable from here too):

- `run_metrics`: final reward, convergence episode, episodes to the pure-SAC final reward, ...,
  one function per metric over a run's metrics rows (`run_final_reward`, `final_service`, ...);
  `hbrl.results.metric_registry` names them.
- `final_eval_return`, `final_actor_return`, `eval_returns`, `eval_episodes_to_reach`: over a
  run's evaluation rows (the evaluation during training, `hbrl.training.train_eval`).
- `align_rows`: cut two runs' episodes to equal total or equal SAC (Phase-2) episodes
  (`eval_rows_within`: their evaluation rows to the episodes kept).
- `switch_dip`: the worst of the first SAC episodes after the switch, over the Phase-1 mean.
- `warmstart_scorecard`: per seed, a warm start against pure SAC and its demonstrator alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from hbrl.results.stats import (
    BOOTSTRAP_REPS,
    BOOTSTRAP_SEED,
    CONFIDENCE,
    Stat,
    curve_stats,
    fmt_num,
    fmt_stat,
    mean_ci,
    normalized_score,
    paired_stats,
    pairs_for_power,
    performance_profiles,
    ratio_stats,
    score_aggregates,
    sign_test_p,
    stopping_decision,
    t_quantile,
)

__all__ = [
    "ALIGNMENTS",
    "BOOTSTRAP_REPS",
    "BOOTSTRAP_SEED",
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
    "pairs_for_power",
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
    "stopping_decision",
    "switch_dip",
    "t_quantile",
    "wall_s_per_episode",
    "warmstart_scorecard",
]

#: Episodes averaged for the final reward (the paper: "the last 20 episodes").
FINAL_WINDOW = 20
#: Fraction of a run's own final reward that defines convergence (the paper: 95 %).
CONVERGENCE_FRACTION = 0.95
#: ``total``: compare runs at equal total episodes (Phase 1 counts towards K, as in the paper);
#: ``sac``: at equal Phase-2 (SAC) episodes.
ALIGNMENTS = ("total", "sac")
#: SAC episodes right after the switch that `switch_dip` looks at.
SWITCH_EPISODES = 5
Alignment = Literal["total", "sac"]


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
    """The per-run training metrics of one metrics CSV (rows of `hbrl.storage.io.read_metrics`):
    ``final_reward`` (`run_final_reward`), `final_service` and `final_overlap` (the episode
    sums of the reward's service and overlap terms, same window), ``convergence_episode``,
    ``episodes_to_sac_final`` (when ``sac_target`` is given), ``mean_var``, `belief_corr_final`,
    `wall_s_per_episode` and `switch_dip`. NaN entries (not recorded) are left out of these
    means; None if all are NaN. `hbrl.results.metric_registry` names the same functions, one per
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


# -- per run, from its evaluation rows (the evaluation during training, `hbrl.training.train_eval`) ----------

def final_eval_return(eval_rows: Sequence[dict[str, Any]]) -> float | None:
    """A run's final evaluation return: `hbrl.training.train_eval.final_eval_return` (the mean ``reward``
    of the rows with the largest ``episode``, policy ``actor+planner`` where present, else
    ``actor``, else ``planner``); None without rows."""
    if not eval_rows:
        return None
    from hbrl.training.train_eval import final_eval_return as final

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
