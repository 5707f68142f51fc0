"""Where a staged, paired run stands: the Markdown block of its exported folder and its stopping
rule.

A staged run (the paper-scale headline, ``experiments/methods_paper.toml``) is exported sitting by
sitting to one folder. `status` reads that folder and writes, as Markdown:

- which seeds each method has (and any seed left out of ``0, 1, 2, ...``);
- the primary metric per seed (`PRIMARY`: the final reward, or the final evaluation return of
  the deployed policy) and its ratio to the baseline;
- the paired comparisons against the baseline at equal total episodes, at equal SAC episodes,
  and in episodes to reach the baseline's final level (`hbrl.results.comparison`);
- the pre-registered stopping rule per comparison (`hbrl.results.metrics.stopping_decision`): ``wait``
  before the look, then ``effect``, ``no effect`` or ``extend`` with the pairs for 80% power;
- each method's wall time per run (the sum of its episodes' ``wall_s``) and the seeds and machine
  time still needed for the look, and after it, when the rule says ``extend``, the seeds and
  time to reach its pairs for 80% power (fixed at the look: later pairs count toward them and
  are not looked at again, `stopping_decision`);
- the machines that ran each method's seeds, from the export's ``runs.json`` (`hbrl.runtime.machine`:
  SAC's bits follow the CPU), where the runs recorded them.

`write_between` puts that block between the lines ``<!-- staged-status:begin -->`` and
``<!-- staged-status:end -->`` of a document (atomically); the prose around the markers is the
author's. ``experiments/staged_status.py`` is the command line.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from pathlib import Path

from hbrl.errors import ReportError
from hbrl.results.comparison import Baseline, compare, comparison_rows
from hbrl.results.runs import Run, load_folder
from hbrl.results.stats import stopping_decision
from hbrl.results.tables import paired_markdown, pct_text, per_seed_markdown
from hbrl.storage.io import atomic_write, json_loads
from hbrl.sweeps.sweep import run_wall_s

__all__ = ["BEGIN", "END", "PRIMARY", "extend_line", "machines_line", "run_minutes", "seed_text", "status",
           "write_between"]

BEGIN = "<!-- staged-status:begin -->"
END = "<!-- staged-status:end -->"


def seed_text(seeds: Sequence[int]) -> str:
    """``0-4`` for a run of seeds, ``0-3, 5`` with gaps."""
    spans: list[list[int]] = []
    for s in sorted(seeds):
        if spans and spans[-1][1] == s - 1:
            spans[-1][1] = s
        else:
            spans.append([s, s])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in spans)


def run_minutes(run: Run) -> float:
    """The run's wall time in minutes (`hbrl.sweeps.sweep.run_wall_s`: the sum of its episodes'
    ``wall_s``)."""
    return run_wall_s(run.rows) / 60.0


def _machine_text(machines: Sequence[dict[str, str]]) -> str:
    """``cpu (core <isa>, torch <isa>)`` per machine, ``then`` between those of a resumed run."""
    return " then ".join(f"{m.get('cpu', '?')} (core {m.get('core_isa', '?')}, torch "
                         f"{m.get('torch_cpu', '?')})" for m in machines)


def machines_line(folder: Path, methods: Sequence[str]) -> str:
    """Which machines ran which seeds of each method, from ``folder/runs.json`` (an export's
    manifest); "" when the folder has none. Runs made before the record was kept are listed as
    "not recorded"."""
    path = folder / "runs.json"
    if not path.is_file():
        return ""
    try:
        runs = json_loads(path.read_text(encoding="utf-8"))["runs"]
        entries = [(str(e["method"]), int(e["seed"]), e.get("machines") or [])
                   for e in runs.values()]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ReportError(f"{path}: not a sweep manifest ({exc})") from None
    by_label: dict[str, dict[str, list[int]]] = {}
    for method, seed, machines in entries:
        label = _machine_text(machines) if machines else "not recorded"
        by_label.setdefault(label, {}).setdefault(method, []).append(seed)
    order = sorted(by_label, key=lambda x: (x == "not recorded", x))
    return "Machines (`runs.json`): " + "; ".join(
        f"{label}: " + ", ".join(f"`{m}` {seed_text(by_label[label][m])}"
                                 for m in methods if m in by_label[label])
        for label in order) + "."


#: The primary metrics a staged run may be judged on: their per-seed table's title and the
#: secondary comparisons after the primary one (title, metric, alignment).
PRIMARY: dict[str, tuple[str, tuple[tuple[str, str, str], ...]]] = {
    "final_reward": ("Final reward (mean of the last 20 episodes) per seed:", (
        ("At equal SAC episodes (`--align sac`, the last 20 of the SAC episodes both runs "
         "have):", "final_reward", "sac"),
        ("Episodes to reach `{b}`'s final level on the same seed, counted from Phase 1's "
         "first episode (lower is faster, so here \"wins\" counts the seeds on which the "
         "method needed more episodes; a pair in which either run never reaches that level "
         "is left out):", "episodes_to_sac_final", "total"))),
    "final_eval_return": ("Final evaluation return (the deterministic policy as deployed, mean "
                          "over the evaluation scenarios at the last evaluation) per seed:", (
        ("The actor alone's final evaluation return:", "final_actor_return", "total"),
        ("Episodes to reach `{b}`'s final evaluation return, at the evaluation points, "
         "counted from Phase 1's first episode (lower is faster; \"wins\" counts the seeds on "
         "which the method needed more):", "eval_episodes_to_baseline_final", "total"))),
}


def status(folder: Path, baseline: str, look: int, workers: int,
           margin_pct: float = 10.0, metric: str = "final_reward",
           sign_guard: bool = False) -> str:
    """The Markdown block (see the module's docstring), on the primary ``metric`` (a key of
    `PRIMARY`). With ``sign_guard`` an ``effect`` also needs the exact sign test of the pairs
    at p < 0.05 (so that one outlying seed cannot make it); without it the rule reads
    ``extend``. A `ReportError` for a folder that is not an export, holds runs with grid values
    or lacks the baseline, or an unknown metric."""
    if metric not in PRIMARY:
        raise ReportError(f"metric: {metric!r} is not a staged run's primary metric "
                          f"({', '.join(PRIMARY)})")
    title0, secondary = PRIMARY[metric]
    runs = load_folder(folder)
    if any(r.point for r in runs):
        raise ReportError(f"{folder}: runs with grid values; a staged run compares methods")
    methods = list(dict.fromkeys(r.method for r in runs))
    if baseline not in methods:
        raise ReportError(f"{folder}: no run of the baseline {baseline!r}")
    base = Baseline(baseline, method=baseline)
    methods = [baseline, *(m for m in methods if m != baseline)]
    seeds = {m: sorted(r.seed for r in runs if r.method == m) for m in methods}
    lines = ["Exported: " + "; ".join(
        f"`{m}` on {len(seeds[m])} seed(s) ({seed_text(seeds[m])})" for m in methods) + "."]
    gaps = {m: sorted(set(range(max(s) + 1)) - set(s)) for m, s in seeds.items() if s}
    if any(gaps.values()):
        lines.append("Seeds left out so far: " + "; ".join(
            f"`{m}` {seed_text(g)}" for m, g in gaps.items() if g) + ".")
    pairs = compare(runs, base, metric, "total")
    lines += ["", title0, "", per_seed_markdown(pairs, baseline)]
    named = "" if metric == "final_reward" else f", {metric}"
    primary = (f"Against `{{b}}`, paired by seed, at equal total episodes (the primary "
               f"metric{named}):", metric, "total")
    for title, name, align in (primary, *secondary):
        rows = comparison_rows(compare(runs, base, name, align), base, name, align)
        lines += ["", title.format(b=baseline), "", paired_markdown(rows) if rows else "(no pair)"]
    lines += ["", f"The stopping rule (first look at {look} pairs; a change within "
              f"±{margin_pct:g}% counts as no effect):", "",
              "| comparison | pairs | ratio [95% CI] | decision | pairs for 80% power "
              "at this spread |", "| --- | ---: | --- | --- | ---: |"]
    extend: dict[str, int] = {}
    for c in pairs:
        a, b = [x for _, x, _ in c.pairs], [y for _, _, y in c.pairs]
        d = stopping_decision(a, b, look=look, margin_pct=margin_pct)
        decision = d["decision"]
        if sign_guard and decision == "effect" and not d["sign_p"] < 0.05:
            decision = f"extend (sign test p = {d['sign_p']:.2g})"
        if decision == "extend" and d["n_needed"] is not None:
            extend[c.method] = int(d["n_needed"])
            if d["n_pairs"] > look:
                decision = f"extend ({d['n_pairs']} of {d['n_needed']})"
        ci = (f"{pct_text(d['ratio_pct'])}% [{pct_text(d['ratio_ci_low_pct'])}, "
              f"{pct_text(d['ratio_ci_high_pct'])}]")
        lines.append(f"| {c.method} vs {baseline} | {d['n_pairs']} | {ci} | {decision} | "
                     f"{'–' if d['n_needed'] is None else d['n_needed']} |")
    minutes = {m: [run_minutes(r) for r in runs if r.method == m] for m in methods}
    lines += ["", "Wall time per run (the sum of its episodes' `wall_s`, minutes): " + "; ".join(
        f"`{m}` {min(v):.0f} to {max(v):.0f} (median {statistics.median(v):.0f})"
        for m, v in minutes.items()) + "."]
    missing = {m: max(0, look - len(seeds[m])) for m in methods}
    hours = sum(missing[m] * statistics.median(minutes[m]) for m in methods) / 60.0
    if any(missing.values()):
        lines.append(f"Still to run for the first look ({look} pairs): " + ", ".join(
            f"{missing[m]} seed(s) of `{m}`" for m in methods) +
            f"; at the median times above, about {hours:.1f} hours of one worker, "
            f"{hours / workers:.1f} hours with {workers} workers.")
    else:
        lines.append(f"Every method has the {look} seeds of the first look.")
    if extend:
        lines.append(extend_line(extend, baseline, seeds, minutes, workers))
    machines = machines_line(folder, methods)
    return "\n".join([*lines, machines] if machines else lines)


def extend_line(extend: dict[str, int], baseline: str, seeds: dict[str, list[int]],
                minutes: dict[str, list[float]], workers: int) -> str:
    """What the rule's "extend" asks for: each extended method to its pairs for 80% power, and
    the baseline to the largest of them (every pair needs its baseline seed), in seeds still to
    run and hours at the median run times."""
    target = {baseline: max(extend.values()), **extend}
    more = {m: max(0, n - len(seeds[m])) for m, n in target.items()}
    hours = sum(more[m] * statistics.median(minutes[m]) for m in more) / 60.0
    return ("To extend to the rule's pairs (" + ", ".join(
        f"`{m}` {n}" for m, n in extend.items()) + "): " + ", ".join(
        f"{k} more seed(s) of `{m}`" for m, k in more.items()) +
        f"; at the median times above, about {hours:.1f} hours of one worker, "
        f"{hours / workers:.1f} hours with {workers} workers.")


def write_between(doc: Path, block: str) -> None:
    """Replace the text between the markers of ``doc`` with ``block`` (temp file, rename); a
    `ReportError` when ``doc`` cannot be read or lacks the markers."""
    try:
        text = doc.read_text()
    except OSError as exc:
        raise ReportError(f"{doc}: cannot read ({exc.strerror})") from exc
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ReportError(f"{doc}: needs one {BEGIN} line and, after it, one {END} line")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    atomic_write(doc, f"{head}{BEGIN}\n{block}\n{END}{tail}")
