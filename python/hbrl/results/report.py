"""`hbrl evaluate RUN... [--report]`: the summary over seeds, and the Markdown and HTML report.

`evaluate` loads runs (`hbrl.results.evaluation`), computes each run's metrics and the statistics over seeds
(`hbrl.results.metrics`), evaluates every trained policy deterministically on the same fresh episode seeds
as the pure LGCP planner (PathMI) on the same scenario, compares every group with a baseline on
the same seeds (paired difference and per-seed log ratio), aggregates normalised scores with
rliable, prints the tables and returns (and writes) a summary. With ``report=True`` it also writes
``report.md``, a self-contained ``report.html`` and the figures (`hbrl.results.figures`). See
docs/report.md for each definition, each figure and the output layout.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hbrl.errors import ReportError
from hbrl.results.comparison import RunIndex, group_rows, run_values
from hbrl.results.evaluation import Evaluations, evaluate_policies, reference_rewards, with_overrides
from hbrl.results.figures import DPI, display_name, figures
from hbrl.results.metric_registry import METRICS, sac_final
from hbrl.results.metrics import (
    ALIGNMENTS,
    CONFIDENCE,
    CONVERGENCE_FRACTION,
    FINAL_WINDOW,
    Stat,
    convergence_episode,
    curve_stats,
    episodes_to_reach,
    final_reward,
    fmt_num,
    learning_rows,
    mean_ci,
    performance_profiles,
    reach_threshold,
    run_metrics,
    score_aggregates,
)
from hbrl.results.runs import Run, assign_labels, load_run, load_runs, method_rank
from hbrl.results.tables import fit_table, lead_tables, print_tables, seed_range, tables
from hbrl.storage.io import atomic_write

if TYPE_CHECKING:
    from rich.console import Console

__all__ = [
    "DPI", "FINAL_WINDOW", "ReportError", "Stat", "convergence_episode", "curve_stats",
    "episodes_to_reach", "evaluate", "final_reward", "fit_table", "learning_rows", "load_run",
    "mean_ci", "reach_threshold", "run_metrics",
]

def profile_taus(scores: dict[str, list[Any]], n: int = 81) -> tuple[float, ...]:
    """Thresholds of the performance profile: from below the lowest score (and 0) to above the
    highest one (and 1), ``n`` of them."""
    vals = [float(v) for vs in scores.values() for v in vs if v is not None and math.isfinite(v)]
    lo, hi = min([0.0, *vals]) - 0.05, max([1.0, *vals]) + 0.05
    return tuple(float(t) for t in np.round(np.linspace(lo, hi, n), 4))


def evaluate(runs: Sequence[str | Path], *, out: Path | None = None, episodes: int = 5,
             seed: int = 10_000, report: bool = False, console: Console | None = None,
             map_episodes: Sequence[int] = (0,), baseline: str | None = None,
             align: str = "total", reference_episodes: int = FINAL_WINDOW,
             references: Path | None = None,
             overrides: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Evaluate runs and summarise them (see the module docstring and docs/report.md).

    Args:
        runs: run directories (``hbrl train --out``) or exported results folders (one metrics CSV
            per run, training metrics only); grouped by method label and seed.
        out: folder for ``summary.json`` (and, with ``report``, the report and figures); the
            report names runs relative to it.
        episodes: evaluation episodes per run, seeds ``seed .. seed + episodes - 1`` (the same for
            every run and the PathMI baseline, so comparisons are paired); 0 skips evaluation.
        report: also write ``report.md``, ``report.html`` and the figures to ``out``.
        console: where the tables are printed (default: a new rich Console; its width chooses
            the columns and number formats).
        map_episodes: indices of the evaluation episodes whose final belief maps are drawn.
        baseline: the group label every other group is compared with on the same seeds (default:
            ``sac`` when given, else no paired comparison).
        align: ``total`` (compare at equal total episodes) or ``sac`` (at equal SAC episodes).
        reference_episodes: episodes of the random and the oracle planner per seed and scenario
            for ``normalized_final_reward`` (0: no normalised score).
        references: JSON file caching those references across calls (default: none).
        overrides: env and explore fields changed in every run's config for its evaluation
            and references (``hbrl evaluate --set``; `hbrl.results.evaluation.with_overrides`), kept
            in the summary as ``overrides``.

    Returns the summary dict (also ``out/summary.json``). Raises `ReportError` for a missing,
    empty or foreign run directory, or a bad option.
    """
    _check_options(runs, out, episodes, seed, report, align, reference_episodes)
    t_start = time.perf_counter()
    loaded = load_runs(runs)
    for r in loaded:
        r.name = _relative(r.path, out)
    with_overrides(loaded, overrides or {})
    assign_labels(loaded)
    groups = _groups(loaded)
    labels = list(groups)
    if baseline is not None and baseline not in groups:
        raise ReportError(f"baseline: {baseline!r} is not a group (groups: {labels})")
    if baseline is None and "sac" in groups:
        baseline = "sac"
    notes = [f"{r.name}: status {r.status!r} (metrics up to episode {r.rows[-1]['episode']} of "
             f"K = {r.K})" for r in loaded if r.status != "complete"]
    if overrides:
        notes.append("evaluated with " + ", ".join(
            f"{sec}.{k} = {v!r}" for sec, sub in overrides.items() for k, v in sub.items())
            + " (--set); the training metrics are the runs' own")
    eval_seeds = list(range(seed, seed + episodes))
    snap_at = [i for i in map_episodes if 0 <= i < episodes]
    gif_label = next((lab for lab in labels if groups[lab][0].method == "hbrl"), labels[0])
    ev = Evaluations()
    if episodes:
        ev = evaluate_policies(groups, eval_seeds, snap_at=snap_at,
                               gif_label=gif_label if report else None, notes=notes)
        _add_rollouts(loaded, ev)
    if reference_episodes:
        _add_references(loaded, reference_rewards(loaded, references, reference_episodes), notes)
    per_run = _run_metrics(groups, baseline)
    summary = _summary(loaded, groups, per_run, ev, eval_seeds, notes)
    summary["baseline"], summary["align"] = baseline, align
    summary["overrides"] = {k: dict(v) for k, v in (overrides or {}).items()}
    summary["paired"] = group_rows(groups, baseline, "final_reward", align) if baseline else []
    scores = {lab: [per_run[r.path].get("normalized_final_reward") for r in rs]
              for lab, rs in groups.items()}
    have_scores = any(v is not None for vs in scores.values() for v in vs)
    summary["aggregates"] = score_aggregates(scores, baseline) if have_scores else {}
    files: dict[str, bytes] = {}
    if report:
        taus = profile_taus(scores)
        profiles = performance_profiles(scores, taus) if have_scores else None
        figs = figures(summary, groups, ev, gif_label, snap_at, eval_seeds, profiles, taus)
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
    print_tables(summary, console)
    return json.loads(text)  # the summary this function just wrote


def _check_options(runs: Sequence[str | Path], out: Path | None, episodes: int, seed: int,
                   report: bool, align: str, reference_episodes: int) -> None:
    if not runs:
        raise ReportError("runs: give at least one run directory")
    for name, v in (("episodes", episodes), ("seed", seed),
                    ("reference_episodes", reference_episodes)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ReportError(f"{name}: must be an integer >= 0, got {v!r}")
    if align not in ALIGNMENTS:
        raise ReportError(f"align: must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
    if report and out is None:
        raise ReportError("out: --report needs an output folder")
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise ReportError(f"{out}: exists and is not a directory")


def _relative(path: Path, out: Path | None) -> str:
    """How the report names a run: relative to the report's folder (as given without one)."""
    if out is None:
        return str(path)
    return Path(os.path.relpath(Path(path).resolve(), Path(out).resolve())).as_posix()


def _groups(loaded: list[Run]) -> dict[str, list[Run]]:
    """Runs by label (in `method_rank` order), each group by seed; a seed twice is an error."""
    pairs: dict[tuple[str, int], Run] = {}
    for r in loaded:
        other = pairs.get((r.label, r.seed))
        if other is not None:
            raise ReportError(f"{r.path}: same method and seed as {other.path} "
                              f"({r.label}, seed {r.seed}); give each seed once")
        pairs[(r.label, r.seed)] = r
    labels = sorted({r.label for r in loaded}, key=method_rank)
    return {lab: sorted((r for r in loaded if r.label == lab), key=lambda r: r.seed)
            for lab in labels}


def _run_metrics(groups: dict[str, list[Run]], baseline: str | None
                 ) -> dict[Path, dict[str, Any]]:
    """Every run's metrics alone (`hbrl.results.comparison.run_values`: each run against the pure-SAC
    final reward of its grid point and seed, and the final evaluation return of the baseline
    group's run of its seed), with its pure-SAC target and its references."""
    index = RunIndex(r for rs in groups.values() for r in rs)
    base = {r.seed: r for r in groups[baseline]} if baseline is not None else {}
    per_run: dict[Path, dict[str, Any]] = {}
    for rs in groups.values():
        for r in rs:
            m = run_values(r, index, base.get(r.seed))
            target, kind = index.sac_target(r)
            if target is not None:
                m["sac_target"], m["sac_target_kind"] = target, kind
            if r.reference is not None:
                m["reference_random"], m["reference_oracle"] = (r.reference["random"],
                                                                r.reference["oracle"])
            per_run[r.path] = m
    return per_run


def _add_rollouts(loaded: list[Run], ev: Evaluations) -> None:
    """Each evaluated run's rollout means (`Run.rollout`), with PathMI's on the same episodes."""
    for r in loaded:
        if r.path not in ev.runs:
            continue
        m = ev.runs[r.path].summary()
        base = ev.baseline[ev.baseline_of[r.path]].summary()
        r.rollout = {**m, "pathmi_eval_reward": base["eval_reward"],
                     "eval_reward_vs_pathmi": m["eval_reward"] - base["eval_reward"]}


def _add_references(loaded: list[Run], refs: dict[Path, dict[str, float]],
                    notes: list[str]) -> None:
    """Each run's random and oracle references (`Run.reference`); a note for runs without."""
    for r in loaded:
        r.reference = refs.get(r.path)
    missing = [r for r in loaded if r.path not in refs]
    if missing:
        why = ("an exported metrics file has no config" if all(r.config is None for r in missing)
               else "the oracle planner hbrl.planners.oracle is not available")
        notes.append(f"no normalised score for {len(missing)} of {len(loaded)} runs ({why})")


def _sac_final_reward(groups: dict[str, list[Run]]) -> float | None:
    """The mean final reward of the first pure-SAC group (None without one)."""
    sac = next((rs for rs in groups.values() if rs[0].method == "sac"), None)
    return None if sac is None else float(np.mean([sac_final(r) for r in sac]))


def _summary(loaded: list[Run], groups: dict[str, list[Run]], per_run: dict[Path, dict[str, Any]],
             ev: Evaluations, eval_seeds: list[int], notes: list[str]) -> dict[str, Any]:
    summary_groups = []
    for lab, rs in groups.items():
        stats = {k: mean_ci([per_run[r.path].get(k) for r in rs]).to_dict() for k in METRICS
                 if any(k in per_run[r.path] for r in rs)}
        for k in stats:
            if METRICS[k].reached:
                reached = sum(per_run[r.path].get(k) is not None for r in rs)
                stats[k]["reached"] = f"{reached}/{len(rs)}"
        summary_groups.append({
            "label": lab, "method": rs[0].method, "name": display_name(lab),
            "seeds": [r.seed for r in rs], "runs": [r.name for r in rs],
            "K": rs[0].K, "K_w": rs[0].K_w, "metrics": stats,
        })
    pathmi_row = None
    if ev.baseline and not any(g["method"] == "lgcp" for g in summary_groups):
        vals = [b.summary() for b in ev.baseline.values()]
        pathmi_row = {k: mean_ci([v[k] for v in vals]).to_dict() for k in vals[0]}
    return {
        "hbrl_version": _version(),
        "eval_episodes": len(eval_seeds), "eval_seeds": eval_seeds, "confidence": CONFIDENCE,
        "final_window": FINAL_WINDOW, "convergence_fraction": CONVERGENCE_FRACTION,
        "sac_final_reward": _sac_final_reward(groups),
        "groups": summary_groups,
        "pathmi_baseline": pathmi_row,
        "runs": [{"path": r.name, "label": r.label, "method": r.method, "seed": r.seed,
                  "status": r.status, "episodes": len(r.rows), "K": r.K, "K_w": r.K_w,
                  "scenario_seed": r.scenario_seed, "metrics": per_run[r.path]} for r in loaded],
        "notes": notes,
        "figures": [],
    }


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


# -- Markdown and HTML -----------------------------------------------------------------------------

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
    ("norm. score", "normalised final reward (R − R_random) / (R_oracle − R_random): the random "
     "and the oracle planner's mean return on the run's seed and scenario give 0 and 1"),
    ("ratio", "geometric mean over seeds of method / baseline − 1 (the back-transformed mean "
     "per-seed log ratio) with its 95% t-interval; a pair with a value ≤ 0 is left out"),
    ("wins", "seeds on which the method's value exceeds the baseline's, of the paired seeds; "
     "sign p: the exact two-sided sign test of those (ties left out)"),
    ("IQM", "interquartile mean of the normalised scores over seeds, with the 95% stratified "
     "bootstrap interval (rliable); P(improvement): probability that the method's score on a "
     "seed exceeds the baseline's on a seed"),
)
#: Definitions of the metrics of the evaluation during training (``eval.csv``): listed when a
#: group has them.
_EVAL_DEFINITIONS = (
    ("final_eval_return", "final eval", "mean return over the evaluation scenarios at the run's "
     "last evaluation during training, with the policy it deploys: actor+planner where that was "
     "evaluated, else the actor, else the planner"),
    ("final_actor_return", "final actor", "the same with the actor alone (the planner for a "
     "planner-only run)"),
    ("eval_episodes_to_baseline_final", "eval ep. to base", "first evaluation point (episodes "
     "completed, Phase 1 counted) at which the run's evaluation return, chosen as for final "
     "eval, reaches 95% of the baseline run's final eval of the same seed; [k/n]: seeds that "
     "reach it"),
)


def _definitions(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """The report's definitions: the tables' columns and statistics, and the metrics of the
    evaluation during training that a group has."""
    have = {k for g in summary["groups"] for k in g["metrics"]}
    return [*_DEFINITIONS, *((head, text) for key, head, text in _EVAL_DEFINITIONS if key in have)]


def _markdown(summary: dict[str, Any]) -> str:
    lines = ["# hbrl evaluation report", "", _intro(summary), ""]
    for title, head, rows in lead_tables(summary) + tables(summary):
        lines += [f"## {title}", "", "| " + " | ".join(head) + " |",
                  "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        lines.append("")
    lines += ["## Definitions", ""]
    lines += [f"- **{k}**: {v}." for k, v in _definitions(summary)]
    lines += ["", "## Runs", "", "| run | method | seed | status | episodes | final reward |",
              "|---|---|---:|---|---:|---:|"]
    for r in summary["runs"]:
        lines.append(f"| `{r['path']}` | {r['label']} | {r['seed']} | {r['status']} | "
                     f"{r['episodes']} | {fmt_num(r['metrics']['final_reward'])} |")
    if summary["notes"]:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in summary["notes"]]
    lines += ["", "## Figures", ""]
    for f in summary["figures"]:
        lines += [f"![{f['caption']}]({f['file']})", "", f"*{f['caption']}*", ""]
    return "\n".join(lines) + "\n"


def _intro(summary: dict[str, Any]) -> str:
    return (f"{len(summary['runs'])} runs in {len(summary['groups'])} method groups; "
            f"{summary['eval_episodes']} deterministic evaluation episodes per run (seeds "
            f"{seed_range(summary)}, the same for every run and for the PathMI planner on the "
            "run's scenario). Values: mean ± half width of the 95% Student-t confidence interval "
            "over seeds; (n=1): one seed, interval undefined.")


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
    for title, head, rows in lead_tables(summary) + tables(summary):
        parts.append(f"<h2>{esc(title)}</h2><table><thead><tr>"
                     + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr></thead><tbody>")
        for r in rows:
            parts.append("<tr>" + f"<td>{esc(r[0])}</td>"
                         + "".join(f"<td class='n'>{esc(c)}</td>" for c in r[1:]) + "</tr>")
        parts.append("</tbody></table>")
    parts.append("<h2>Definitions</h2><ul class='defs'>")
    parts += [f"<li><b>{esc(k)}</b>: {esc(v)}.</li>" for k, v in _definitions(summary)]
    parts.append("</ul><h2>Runs</h2><table><thead><tr><th>run</th><th>method</th><th>seed</th>"
                 "<th>status</th><th>episodes</th><th>final reward</th></tr></thead><tbody>")
    for r in summary["runs"]:
        parts.append(f"<tr><td><code>{esc(r['path'])}</code></td><td>{esc(r['label'])}</td>"
                     f"<td class='n'>{r['seed']}</td><td>{esc(r['status'])}</td>"
                     f"<td class='n'>{r['episodes']}</td>"
                     f"<td class='n'>{esc(fmt_num(r['metrics']['final_reward']))}</td></tr>")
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
