"""The tuning of hbrl_plus's learner: stages run in order, each level against the current one,
on the tuning seeds, decided by the rule fixed in docs/results.md before the first run.

Each stage is one factor: its level is the current configuration with the level's fields set.
Both configurations run as `hbrl sweep experiments/takeover_tuning.toml --set ...` into one
sweep folder (a run's name is a digest of what it runs, so the current configuration's runs are
those of the stage before and run once), each is exported to a folder of its own, and the rule
compares their final evaluation returns seed by seed:

  a level replaces the current one only if the median over the seeds of the per-seed ratio of
  final evaluation returns (level / current) is above 1 AND the level is higher on at least
  7 of the 10 seeds; otherwise the current one stays.

So one outlying seed can neither carry nor veto a level. The decisions, with each stage's
ratios, wins, the median and the geometric-mean ratio with its 95% interval, go to
``<export>/decisions.json`` and are printed as a Markdown table; a stage already decided is not
run again (the file is read back), so the script resumes where it stopped.

    python3 experiments/takeover_tuning.py --workers 2 --out /var/tmp/sweeps/takeover_tuning \\
        --export docs/results/raw/takeover-tuning [--deadline +2h] [--stages 3]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from hbrl.results.metrics import ratio_stats
from hbrl.storage.io import exported_eval_name, exported_name, read_eval
from hbrl.training.train_eval import final_eval_return

HERE = Path(__file__).resolve().parent
EXPERIMENT = HERE / "takeover_tuning.toml"
SEEDS = list(range(1000, 1010))
WINS_NEEDED = 7

#: The stages in their order (docs/results.md, "The learner takes over: the design"): a name and
#: the level's fields. The first is forced by the compute budget; it is run and reported, and
#: its level is adopted whatever the rule says (a level that breaks the budget cannot be chosen).
STAGES: list[tuple[str, dict[str, Any], bool]] = [
    ("n_critics=2", {"n_critics": 2}, True),
    # added after stage 1 ran (2 critics cost a median 0.81 of the 10-critic returns), before
    # its own run: DroQ's regularised pair of critics
    ("critic_dropout=0.01", {"critic_dropout": 0.01}, False),
    ("target_entropy_scale=0.5", {"target_entropy_scale": 0.5}, False),
    ("ent_reset", {"ent_reset": True}, False),
    ("bootstrap_entropy=false", {"bootstrap_entropy": False}, False),
    ("actor_q=mean", {"actor_q": "mean"}, False),
    ("select_critics=target", {"select_critics": "target"}, False),
    ("select_rule=soft", {"select_rule": "soft", "select_beta": 1.0}, False),
    ("critic_first", {"actor_freeze_episodes": 3, "actor_warmup_updates": 1000}, False),
    ("qfilter_bc=0.4", {"qfilter_bc": 0.4}, False),
]


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


def sets(fields: dict[str, Any]) -> list[str]:
    return [a for k, v in sorted(fields.items()) for a in ("--set", f"train.{k}={toml_value(v)}")]


def label(fields: dict[str, Any]) -> str:
    return "base" if not fields else ",".join(f"{k}={v}" for k, v in sorted(fields.items()))


def run(fields: dict[str, Any], args: argparse.Namespace, folder: Path) -> None:
    cmd = [sys.executable, "-m", "hbrl.cli", "sweep", str(EXPERIMENT), "--workers",
           str(args.workers), "--no-report", "--reference-episodes", "0", "--out", str(args.out),
           "--export", str(folder), *sets(fields)]
    if args.deadline:
        cmd += ["--deadline", args.deadline]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=False)


def finals(folder: Path) -> dict[int, float]:
    out = {}
    for seed in SEEDS:
        path = folder / exported_eval_name(exported_name("hbrl_plus", {}, seed))
        if path.is_file():
            value = final_eval_return(read_eval(path))
            if value is not None:
                out[seed] = value
    return out


def decide(current: dict[int, float], level: dict[int, float]) -> dict[str, Any]:
    seeds = sorted(current.keys() & level.keys())
    a = [level[s] for s in seeds]
    b = [current[s] for s in seeds]
    ratios = [x / y if y > 0 else math.nan for x, y in zip(a, b, strict=True)]
    wins = sum(x > y for x, y in zip(a, b, strict=True))
    median = float(np.median(ratios)) if ratios else math.nan
    stats = ratio_stats(a, b) if len(seeds) >= 2 else {}
    adopt = len(seeds) == len(SEEDS) and median > 1 and wins >= WINS_NEEDED
    return {"seeds": seeds, "current": b, "level": a, "ratios": ratios, "wins": wins,
            "median_ratio": median, "ratio_pct": stats.get("ratio_pct"),
            "ratio_ci_low_pct": stats.get("ratio_ci_low_pct"),
            "ratio_ci_high_pct": stats.get("ratio_ci_high_pct"), "adopt": adopt}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, required=True, help="the sweep folder (outside the repo)")
    p.add_argument("--export", type=Path, required=True, help="folder of the exports")
    p.add_argument("--deadline", default=None, help="passed to every hbrl sweep")
    p.add_argument("--stages", type=int, default=len(STAGES), help="run the first N stages")
    args = p.parse_args(argv)
    args.export.mkdir(parents=True, exist_ok=True)
    record = args.export / "decisions.json"
    decisions: list[dict[str, Any]] = (json.loads(record.read_text())["stages"]
                                       if record.is_file() else [])
    current: dict[str, Any] = {}
    for d in decisions:  # replay the decisions already taken
        if d["adopt"] or d["forced"]:
            current = {**current, **d["fields"]}
    for i, (name, fields, forced) in enumerate(STAGES[:args.stages]):
        if i < len(decisions):
            continue
        level = {**current, **fields}
        folders = {"current": args.export / label(current), "level": args.export / label(level)}
        for key, cfg in (("current", current), ("level", level)):
            run(cfg, args, folders[key])
        fc, fl = finals(folders["current"]), finals(folders["level"])
        if len(fc) < len(SEEDS) or len(fl) < len(SEEDS):
            print(f"stage {name}: {len(fc)} and {len(fl)} of {len(SEEDS)} seeds finished; "
                  "run again to continue", flush=True)
            return 3
        d = {"stage": name, "fields": fields, "forced": forced, "current_label": label(current),
             "level_label": label(level), **decide(fc, fl)}
        decisions.append(d)
        record.write_text(json.dumps({"rule": f"median ratio > 1 and >= {WINS_NEEDED} of "
                                              f"{len(SEEDS)} wins", "stages": decisions},
                                     indent=1) + "\n")
        if d["adopt"] or forced:
            current = level
        print(f"stage {name}: median {d['median_ratio']:.3f}, wins {d['wins']}/{len(d['seeds'])}"
              f" -> {'adopted' if d['adopt'] else 'forced' if forced else 'kept current'}",
              flush=True)
    print(table(decisions))
    return 0


def table(decisions: list[dict[str, Any]]) -> str:
    lines = ["| stage | level | median ratio | wins | geometric-mean ratio [95% CI] | decision |",
             "| --- | --- | ---: | ---: | --- | --- |"]
    for d in decisions:
        ci = (f"{d['ratio_pct']:+.1f}% [{d['ratio_ci_low_pct']:+.1f}, {d['ratio_ci_high_pct']:+.1f}]"
              if d.get("ratio_pct") is not None else "–")
        verdict = "adopted" if d["adopt"] else ("forced (budget)" if d["forced"] else "kept")
        lines.append(f"| {d['stage']} | `{label(d['fields'])}` | {d['median_ratio']:.3f} | "
                     f"{d['wins']}/{len(d['seeds'])} | {ci} | {verdict} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
