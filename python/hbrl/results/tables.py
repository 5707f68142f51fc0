"""Tables of results: an evaluation summary's paired comparisons (ratio first), rliable
aggregates, training and evaluation tables, as rows of strings for Markdown and HTML
(`hbrl.results.report`) and as rich tables that fit the terminal (`fit_table`: every number whole at any
width); the sweep's summary and paired tables for the console; and the Markdown tables of
comparisons that the scripts under ``experiments/`` print (`paired_markdown`,
`per_seed_markdown`, `summary_markdown`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from hbrl.config import Config
from hbrl.methods import PLANNER_LABEL
from hbrl.results.metric_registry import METRICS, SUMMARY
from hbrl.results.stats import fmt_num, fmt_stat

if TYPE_CHECKING:
    from rich.console import Console
    from rich.table import Table

    from hbrl.results.comparison import Comparison

__all__ = ["EVAL_COLUMNS", "TRAIN_COLUMNS", "fit_table", "fmt_compact", "lead_tables",
           "paired_cells", "paired_markdown", "paired_table", "pct_text", "per_seed_markdown",
           "print_tables", "ratio_text", "seed_range", "summary_markdown", "summary_table",
           "tables"]


#: (key, heading, formatter) of the training and the evaluation tables, the metrics of
#: `hbrl.results.metric_registry` with that ``table``; a formatter of None is the reward formatter,
#: `fmt_num` (or a compact one in a narrow terminal).
Columns = tuple[tuple[str, str, Callable[[float], str] | None], ...]


def _columns(table: str) -> Columns:
    return tuple((m.name, m.heading, None if m.fmt == "reward" else m.formatter())
                 for m in METRICS.values() if m.table == table)


TRAIN_COLUMNS: Columns = _columns("training")
EVAL_COLUMNS: Columns = _columns("evaluation")

def seed_range(summary: dict[str, Any]) -> str:
    s = summary["eval_seeds"]
    if not s:
        return "none"
    return f"{s[0]}–{s[-1]}" if len(s) > 1 else str(s[0])


# -- rows ----------------------------------------------------------------------------------------

def fmt_compact(x: float) -> str:
    """A reward in at most 6 characters: ``6.41e4``, ``-812``, ``0.641``."""
    a = abs(x)
    if a >= 1000:
        mant, exp = f"{x:.2e}".split("e")
        return f"{mant}e{int(exp)}"
    return fmt_num(x)


def _cell(stat: dict[str, Any] | None, fmt: Callable[[float], str], sep: str = " ") -> str:
    if stat is None:
        return "–"
    txt = fmt_stat(stat.get("mean"), stat.get("ci95"), fmt, sep)
    if "reached" in stat and stat.get("mean") is not None:
        txt += f" [{stat['reached']}]"
    return txt


def tables(summary: dict[str, Any], sep: str = " ", short: bool = False,
            reward_fmt: Callable[[float], str] = fmt_num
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
                         *[_cell(g["metrics"].get(k), f or reward_fmt, sep) for k, _, f in present]])
        if base and title == "Evaluation":
            rows.append(["pathmi" if short else PLANNER_LABEL[0],
                         str(base["eval_reward"]["n"]),
                         *[_cell(base.get(k), f or reward_fmt, sep) for k, _, f in present]])
        out.append((title, head, rows))
    return out


def paired_cells(r: dict[str, Any], reward_fmt: Callable[[float], str] = fmt_num,
                 sep: str = " ") -> dict[str, str]:
    """The cells of one paired comparison, the ratio first: ``ratio``
    (``-34.0% [-48.0, -17.0]``), ``wins`` (``0/8``), ``sign p``, ``difference``, ``% of
    baseline``, ``MDE %``."""
    def pct(x: float) -> str:
        return f"{x:+.1f}"

    ok = lambda x: x is not None and math.isfinite(float(x))  # noqa: E731
    ratio = "–"
    if ok(r.get("ratio_pct")):
        ratio = pct(r["ratio_pct"]) + "%"
        if ok(r.get("ratio_ci_low_pct")):
            ratio += f"{sep}[{pct(r['ratio_ci_low_pct'])}, {pct(r['ratio_ci_high_pct'])}]"
    left = r.get("n_nonpositive", 0)
    diff = "–" if not ok(r.get("diff")) else (
        ("+" if r["diff"] >= 0 else "") + reward_fmt(r["diff"])
        + ("" if not ok(r.get("diff_ci95")) else f"{sep}± {reward_fmt(r['diff_ci95'])}"))
    rel = "–" if not ok(r.get("rel_pct")) else pct(r["rel_pct"]) + "%" + (
        "" if not ok(r.get("rel_ci95_pct")) else f"{sep}± {r['rel_ci95_pct']:.1f}%")
    return {"ratio": ratio + (f" ({left} left out)" if left else ""),
            "wins": f"{r['wins']}/{r['n']}", "sign p": f"{r['sign_p']:.3g}",
            "difference": diff, "% of baseline": rel,
            "MDE %": f"{r['mde_pct']:.0f}" if ok(r.get("mde_pct")) else "–"}


def lead_tables(summary: dict[str, Any], sep: str = " ", short: bool = False,
                 reward_fmt: Callable[[float], str] = fmt_num
                 ) -> list[tuple[str, list[str], list[list[str]]]]:
    """The tables the report leads with: the paired comparisons with the baseline (ratio first)
    and the rliable aggregates of the normalised scores."""
    out = []
    names = {g["label"]: g["label"] if short else g["name"] for g in summary["groups"]}
    base = summary.get("baseline")
    if summary.get("paired"):
        cols = ["ratio", "wins", "sign p", "difference", "% of baseline", "MDE %"]
        rows = [[names[r["label"]], str(r["n"]),
                 *(paired_cells(r, reward_fmt, sep)[c] for c in cols)] for r in summary["paired"]]
        align = {"total": "at equal total episodes", "sac": "at equal SAC episodes"}
        out.append((f"Final reward vs {names.get(base, base)}, paired by seed "
                    f"({align[summary['align']]})", ["method", "n", *cols], rows))
    agg = summary.get("aggregates") or {}
    if agg:
        def ival(a: dict[str, Any], k: str) -> str:
            return f"{a[k]:.3f}{sep}[{a[k + '_low']:.3f}, {a[k + '_high']:.3f}]" if k in a else "–"

        head = ["method", "n", "IQM", "mean"] + (
            [f"P(improvement over {names.get(base, base)})"] if base in agg else [])
        rows = [[names.get(lab, lab), str(a["n"]), ival(a, "iqm"), ival(a, "mean"),
                 *([ival(a, "poi")] if base in agg else [])] for lab, a in agg.items()]
        out.append(("Normalised final reward (0: random planner, 1: oracle): rliable aggregates",
                    head, rows))
    return out


# -- console -------------------------------------------------------------------------------------

def fit_table(title: str, build: Callable[[Callable[[float], str]], tuple[list[str], list[list[str]]]],
              width: int, *, keep: int = 2, rest: str = "summary.json") -> Table:
    """A rich table that fits ``width`` columns with every cell whole: ``build(reward_fmt)``
    gives the heading and rows; tried with `fmt_num`, then with wrapped headings, then with
    `fmt_compact` (``6.41e4``), then with the last columns left out one by one (never the first
    ``keep``; the title says how many and where they are: ``rest``)."""
    import io

    from rich.console import Console
    from rich.measure import Measurement

    con = Console(width=10_000, file=io.StringIO())  # measures natural widths, uncapped
    table = None
    for fmt, wrap in ((fmt_num, False), (fmt_num, True), (fmt_compact, True)):
        head, rows = build(fmt)
        for n in range(len(head), min(keep, len(head)) - 1, -1):
            more = "" if n == len(head) else f" ({len(head) - n} more columns in {rest})"
            table = _rich_table(title + more, head[:n], [r[:n] for r in rows], wrap)
            if n == len(head) and fmt is not fmt_compact and \
                    Measurement.get(con, con.options, table).maximum > width:
                break  # try the next format before leaving columns out
            if Measurement.get(con, con.options, table).maximum <= width:
                return table
    assert table is not None
    return table


def _rich_table(title: str, head: list[str], rows: list[list[str]], wrap: bool) -> Table:
    from rich import box
    from rich.table import Table
    from rich.text import Text

    table = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD)
    for i, h in enumerate(head):
        table.add_column("\n".join(h.split()) if wrap and i else h,
                         justify="left" if i == 0 else "right", no_wrap=i == 0)
    for row in rows:  # Text: labels such as "hbrl [K_w=20]" are not rich markup
        table.add_row(*(Text(c) for c in row))
    return table


def print_tables(summary: dict[str, Any], console: Console | None) -> None:
    """Print the summary's tables to ``console`` (default: a new one), each fitted to its width."""
    from rich.console import Console

    con = console if console is not None else Console()
    n = summary["eval_episodes"]

    def all_tables(fmt: Callable[[float], str] = fmt_num
                   ) -> list[tuple[str, list[str], list[list[str]]]]:
        return (lead_tables(summary, "\n", True, fmt) + tables(summary, "\n", True, fmt))

    for i, (title, _head, _rows) in enumerate(all_tables()):
        if title == "Evaluation":
            title += f" ({n} episodes per run, seeds {seed_range(summary)}, paired)"
        if title.startswith(("Training", "Evaluation")):
            title += ": mean ± 95% CI over seeds"

        def build(fmt: Callable[[float], str], i: int = i) -> tuple[list[str], list[list[str]]]:
            _title, head, rows = all_tables(fmt)[i]
            return head, rows

        con.print(fit_table(title, build, con.width))
    if any(g["metrics"].get("final_reward", {}).get("n") == 1 for g in summary["groups"]):
        con.print("(n=1): one seed, the confidence interval is undefined")
    for note in summary["notes"]:
        con.print(f"note: {note}", markup=False)


# -- console tables -----------------------------------------------------------------------------

def summary_table(name: str, rows: list[dict[str, Any]], width: int) -> Any:
    """The rich table of `aggregate`'s rows for a terminal ``width`` columns wide: mean ± 95% CI
    per metric, every number whole (`hbrl.results.tables.fit_table` chooses formats and columns)."""
    axes = [k for k in dict.fromkeys(k for r in rows for k in r)
            if "." in k and k.split(".", 1)[0] in Config.SECTIONS]
    metrics = [METRICS[k] for k in SUMMARY if any(r.get(k) is not None for r in rows)]

    def build(reward_fmt: Any) -> tuple[list[str], list[list[str]]]:
        head = ["method", *(a.split(".", 1)[1] for a in axes), "seeds", *(m.heading for m in metrics)]
        body = [[str(r["method"]), *(str(r.get(a, "")) for a in axes), str(r["seeds"]),
                 *(fmt_stat(r.get(m.name), r.get(f"{m.name}_ci95"), m.formatter(reward_fmt), "\n")
                   for m in metrics)]
                for r in rows]
        return head, body

    return fit_table(f"{name}: mean ± 95% CI over seeds", build, width, keep=2 + len(axes),
                     rest="summary.csv")


def paired_table(rows: list[dict[str, Any]], width: int) -> Any:
    """The rich table of `paired`'s rows (one metric), the per-seed ratio first, fitted to
    ``width`` like `summary_table`."""
    axes = [k for k in dict.fromkeys(k for r in rows for k in r)
            if "." in k and k.split(".", 1)[0] in Config.SECTIONS]
    cols = ["ratio", "wins", "sign p", "difference", "% of baseline", "MDE %"]

    def build(reward_fmt: Any) -> tuple[list[str], list[list[str]]]:
        head = ["method", "vs", *(a.split(".", 1)[1] for a in axes), "n", *cols]
        body = [[str(r["method"]), str(r["baseline"]), *(str(r.get(a, "")) for a in axes),
                 str(r["n"]), *(paired_cells(r, reward_fmt, "\n")[c] for c in cols)]
                for r in rows]
        return head, body

    align = {"total": "equal total episodes", "sac": "equal SAC episodes"}[rows[0]["align"]]
    return fit_table(f"paired {rows[0]['metric']} (same seeds, {align}): geometric-mean ratio "
                     "[95% CI], wins, sign test; difference ± 95% CI; MDE at 80% power", build,
                     width, keep=3 + len(axes), rest="paired.csv")


# -- Markdown tables of comparisons (results folders, ``experiments/``) ---------------------------

#: Row keys that are not grid fields: what, against what, and the statistics.
_NOT_FIELDS = frozenset({"method", "baseline", "metric", "align", "n", "baseline_mean", "diff",
                         "diff_ci95", "rel_pct", "rel_ci95_pct", "mde_pct", "ratio_pct",
                         "ratio_ci_low_pct", "ratio_ci_high_pct", "n_ratio", "n_nonpositive",
                         "wins", "sign_p", "poi", "poi_low", "poi_high", "mean", "ci95", "median"})


def pct_text(x: float) -> str:
    """A signed percentage to one decimal (``+9.3``), ``–`` when it is not finite."""
    return "–" if not math.isfinite(x) else f"{x:+.1f}"


def ratio_text(row: dict[str, Any]) -> str:
    """``-34.4% [-48.2, -16.8], wins 0/8, sign p = 0.008`` (+ pairs left out, if any) of a
    paired row (`hbrl.results.comparison.paired_rows`)."""
    n = row["n_ratio"] + row["n_nonpositive"]
    text = (f"{pct_text(row['ratio_pct'])}% [{pct_text(row['ratio_ci_low_pct'])}, "
            f"{pct_text(row['ratio_ci_high_pct'])}], wins {row['wins']}/{n}, "
            f"sign p = {row['sign_p']:.3g}")
    if row["n_nonpositive"]:
        text += f" ({row['n_nonpositive']} non-positive pair(s) left out of the ratio)"
    return text


def _row_label(row: dict[str, Any], fields: Sequence[str]) -> str:
    parts = [f"{f}={row[f]}" for f in fields if f in row]
    return " ".join([row["method"], *parts])


def _fields(rows: Sequence[dict[str, Any]]) -> list[str]:
    return [k for k in dict.fromkeys(k for r in rows for k in r) if k not in _NOT_FIELDS]


def paired_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of paired rows: the ratio first, then the difference in % of the
    baseline's mean with its interval and MDE, and the pairs."""
    fields = _fields(rows)
    lines = ["| comparison | vs | geometric-mean ratio [95% CI], wins, sign p | "
             "difference, % of baseline mean ± CI (MDE) | n |",
             "| --- | --- | --- | --- | ---: |"]
    for r in rows:
        diff = (f"{pct_text(r['rel_pct'])}% ± {abs(r['rel_ci95_pct']):.1f}% "
                f"(MDE {r['mde_pct']:.0f}%)" if math.isfinite(r["rel_ci95_pct"])
                else f"{pct_text(r['rel_pct'])}%")
        lines.append(f"| {_row_label(r, fields)} | {r['baseline']} | {ratio_text(r)} | {diff} "
                     f"| {r['n']} |")
    return "\n".join(lines)


def per_seed_markdown(comparisons: Sequence[Comparison], baseline: str) -> str:
    """A Markdown table of comparisons (`hbrl.results.comparison.compare`), one row per seed: the
    baseline's value, then each comparison's value and its ratio to the baseline (``x``; "–"
    when a side is not positive)."""
    seeds = sorted({s for c in comparisons for s, _, _ in c.pairs})
    cols = [(" ".join([c.method, *(f"{f}={v}" for f, v in c.point.items())]),
             {s: (a, b) for s, a, b in c.pairs}) for c in comparisons]
    head = "| seed | " + baseline + " | " + " | ".join(f"{c} | ratio" for c, _ in cols) + " |"
    lines = [head, "| ---: " * (2 + 2 * len(cols)) + "|"]
    for seed in seeds:
        base = next((v[1] for _, d in cols for k, v in d.items() if k == seed), math.nan)
        cells = [str(seed), fmt_num(base)]
        for _, d in cols:
            if seed in d:
                a, b = d[seed]
                cells += [fmt_num(a), f"{a / b:.2f}x" if a > 0 and b > 0 else "–"]
            else:
                cells += ["", ""]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of `hbrl.results.comparison.summary_rows`: n, mean ± 95% CI and median per run
    group."""
    fields = _fields(rows)
    lines = ["| run group | n | mean ± 95% CI | median |", "| --- | ---: | ---: | ---: |"]
    for r in rows:
        med = "–" if r["median"] is None else fmt_num(r["median"])
        lines.append(f"| {_row_label(r, fields)} | {r['n']} | {fmt_stat(r['mean'], r['ci95'])} "
                     f"| {med} |")
    return "\n".join(lines)
