"""The per-run metrics by name: one record per metric, the one list of their names.

A `Metric` computes one number of one run record (`hbrl.results.runs.Run`), given what it is measured
against (`Targets`: the pure-SAC final reward of the run's grid point and seed, the final
evaluation return of the pair's baseline run), and says how tables head and format it. `METRICS`
holds every metric in the order of ``summary.csv``; `hbrl sweep --metric`, the sweep's summary,
`hbrl evaluate`'s tables and the scripts under ``experiments/`` all read it. Each metric comes
from one of three places (`Metric.source`):

- ``metrics``: the run's metrics rows (`hbrl.results.metrics`);
- ``eval``: its evaluation rows, the evaluation during training (``eval.csv``,
  `hbrl.training.train_eval`); a run without them has none of these;
- ``rollout``: the deterministic evaluation episodes `hbrl evaluate` flies (`Run.rollout`).

Adding a metric is adding its record here (and, for a new kind of input, its function in
`hbrl.results.metrics`); docs/report.md defines each.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from hbrl.errors import ConfigError
from hbrl.results.metrics import (
    belief_corr_final,
    eval_episodes_to_reach,
    final_actor_return,
    final_eval_return,
    final_overlap,
    final_service,
    fmt_num,
    normalized_score,
    run_convergence_episode,
    run_episodes_to_reach,
    run_final_reward,
    run_mean_var,
    switch_dip,
    wall_s_per_episode,
)

if TYPE_CHECKING:
    from hbrl.results.runs import Run

__all__ = ["COMPARABLE", "METRICS", "SUMMARY", "Metric", "Targets", "check_metric", "finite",
           "get_metric", "sac_final"]

Value = float | int | None
Source = Literal["metrics", "eval", "rollout"]
#: What a metric is measured against: nothing, the pure-SAC target (`Targets.sac_final`), the
#: pair baseline's final evaluation return (`Targets.baseline_eval`) or the run's references.
Needs = Literal["", "sac", "baseline_eval", "reference"]


@dataclass(frozen=True)
class Targets:
    """What a run's metrics are measured against. ``sac_final``: the pure-SAC final reward of the
    run's grid point and seed (`hbrl.results.comparison` finds it). ``baseline_eval``: the final
    evaluation return of the run's pair baseline (the baseline run of the same seed and grid
    point), in a paired comparison only."""

    sac_final: float | None = None
    baseline_eval: float | None = None


@dataclass(frozen=True)
class Metric:
    """One per-run metric: ``compute(run, targets)``, its table ``heading`` and number format
    ``fmt`` (``reward``: the reward formatter of the table, `hbrl.results.metrics.fmt_num` or a compact
    one; ``1`` and ``3``: that many decimals), where it comes from (``source``), what it needs
    (``needs``), the `hbrl evaluate` table it is a column of (``table``, "" for none) and whether
    it counts episodes to a level that a run may never reach (``reached``: tables add how many
    seeds do)."""

    name: str
    compute: Callable[[Run, Targets], Value]
    heading: str
    fmt: Literal["reward", "1", "3"]
    source: Source = "metrics"
    needs: Needs = ""
    table: Literal["training", "evaluation", ""] = ""
    reached: bool = False

    def available(self, run: Run, targets: Targets = Targets()) -> bool:
        """Whether the run has this metric: its evaluation rows, its rollouts, its references
        or its target are there."""
        if self.source == "eval" and not run.eval_rows:
            return False
        if self.source == "rollout" and self.name not in run.rollout:
            return False
        return {"": True, "sac": targets.sac_final is not None,
                "baseline_eval": targets.baseline_eval is not None,
                "reference": run.reference is not None}[self.needs]

    def value(self, run: Run, targets: Targets = Targets()) -> Value:
        """The metric of ``run`` (None where it is not `available`)."""
        return self.compute(run, targets) if self.available(run, targets) else None

    def formatter(self, reward_fmt: Callable[[float], str] = fmt_num) -> Callable[[float], str]:
        """How a table writes this metric's numbers."""
        if self.fmt == "reward":
            return reward_fmt
        digits = int(self.fmt)
        return lambda x: f"{x:.{digits}f}"


def sac_final(run: Run) -> float:
    """The run's final reward, as a pure-SAC target: `hbrl.results.metrics.run_final_reward`."""
    return run_final_reward(run.rows)


def _normalized(run: Run, _t: Targets) -> Value:
    assert run.reference is not None
    return normalized_score(run_final_reward(run.rows), run.reference["random"],
                            run.reference["oracle"])


def _to_sac(run: Run, t: Targets) -> Value:
    assert t.sac_final is not None
    return run_episodes_to_reach(run.rows, t.sac_final)


def _eval_to_baseline(run: Run, t: Targets) -> Value:
    assert t.baseline_eval is not None
    return eval_episodes_to_reach(run.eval_rows, t.baseline_eval)


def _rollout(name: str) -> Callable[[Run, Targets], Value]:
    return lambda run, _t: run.rollout.get(name)


_ALL = (
    Metric("final_reward", lambda r, _t: run_final_reward(r.rows), "final reward", "reward",
           table="training"),
    Metric("normalized_final_reward", _normalized, "norm. score", "3", needs="reference",
           table="training"),
    Metric("final_service", lambda r, _t: final_service(r.rows), "final service", "reward"),
    Metric("final_overlap", lambda r, _t: final_overlap(r.rows), "final overlap", "reward"),
    Metric("convergence_episode", lambda r, _t: run_convergence_episode(r.rows), "conv. ep.",
           "1", table="training"),
    Metric("episodes_to_sac_final", _to_sac, "ep. to SAC", "1", needs="sac", table="training",
           reached=True),
    Metric("mean_var", lambda r, _t: run_mean_var(r.rows), "mean σ²", "3", table="training"),
    Metric("belief_corr_final", lambda r, _t: belief_corr_final(r.rows), "corr (final)", "3",
           table="training"),
    Metric("wall_s_per_episode", lambda r, _t: wall_s_per_episode(r.rows), "s / episode", "3",
           table="training"),
    Metric("switch_dip", lambda r, _t: switch_dip(r.rows), "switch dip", "3"),
    Metric("final_eval_return", lambda r, _t: final_eval_return(r.eval_rows), "final eval",
           "reward", source="eval", table="training"),
    Metric("final_actor_return", lambda r, _t: final_actor_return(r.eval_rows), "final actor",
           "reward", source="eval", table="training"),
    Metric("eval_episodes_to_baseline_final", _eval_to_baseline, "eval ep. to base", "1",
           source="eval", needs="baseline_eval", table="training", reached=True),
    Metric("eval_reward", _rollout("eval_reward"), "eval reward", "reward", source="rollout",
           table="evaluation"),
    Metric("eval_reward_vs_pathmi", _rollout("eval_reward_vs_pathmi"), "Δ vs PathMI", "reward",
           source="rollout", table="evaluation"),
    Metric("eval_belief_corr", _rollout("eval_belief_corr"), "corr (eval)", "3",
           source="rollout", table="evaluation"),
    Metric("eval_mean_var", _rollout("eval_mean_var"), "mean σ² (eval)", "3", source="rollout",
           table="evaluation"),
    Metric("eval_coverage", _rollout("eval_coverage"), "coverage", "3", source="rollout",
           table="evaluation"),
    Metric("eval_wall_s", _rollout("eval_wall_s"), "s / episode", "3", source="rollout",
           table="evaluation"),
    Metric("pathmi_eval_reward", _rollout("pathmi_eval_reward"), "PathMI eval reward", "reward",
           source="rollout"),
)
#: Every metric by name, in the order of ``summary.csv`` and the tables.
METRICS: dict[str, Metric] = {m.name: m for m in _ALL}
#: The metrics a paired comparison can compute from run records (`hbrl sweep --metric`,
#: ``experiments/paired_from_raw.py --metric``): all but `hbrl evaluate`'s rollouts.
COMPARABLE: tuple[str, ...] = tuple(m.name for m in _ALL if m.source != "rollout")
#: The metrics of the sweep's summary over seeds: those of one run alone (no pair baseline).
SUMMARY: tuple[str, ...] = tuple(m.name for m in _ALL
                                 if m.source != "rollout" and m.needs != "baseline_eval")


def get_metric(name: str) -> Metric:
    """The metric called ``name`` (`check_metric` says why there is none)."""
    check_metric(name)
    return METRICS[name]


def check_metric(name: str) -> None:
    """A `ConfigError` naming the option unless ``name`` is a metric a comparison can compute."""
    if name not in COMPARABLE:
        raise ConfigError(f"--metric {name}: unknown metric (choose from "
                          f"{', '.join(COMPARABLE)})")


def finite(value: Value) -> float | None:
    """``value`` as a float, None when it is None or not finite (what a comparison pairs)."""
    return None if value is None or not math.isfinite(float(value)) else float(value)
