"""`hbrl sweep`: expansion, stable names, the local pool and Ray, resume, aggregation."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hbrl.config import ConfigError
from hbrl.runtime.machine import machine_info
from hbrl.storage.io import OutputError, read_metrics
from hbrl.sweeps.sweep import aggregate, load_experiment, paired, run_status, run_sweep

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "tiny.toml"


def test_expansion_is_stable_and_paired(tmp_path: Path) -> None:
    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["lgcp", "sac"]\nseeds = [3, 4]\n'
                 '[grid]\n"env.L" = [1, 3]\n')
    exp = load_experiment(f)
    runs = exp.runs()
    assert len(runs) == 2 * 2 * 2
    assert len({r.name for r in runs}) == len(runs)
    assert [r.name for r in runs] == [r.name for r in load_experiment(f).runs()]  # stable
    for r in runs:
        cfg = r.config
        assert cfg.env.L == r.overrides["env.L"] and cfg.train.method == r.method
        assert cfg.env.scenario_seed == r.seed  # methods share the scenario of each seed
    other = load_experiment(f, overrides=["env.T=20"]).runs()
    assert {r.name for r in other}.isdisjoint({r.name for r in runs})


def test_grid_and_methods_options_cut_the_grid_with_the_same_run_names(tmp_path: Path) -> None:
    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["lgcp", "sac"]\nseeds = 2\n'
                 '[grid]\n"env.L" = [1, 3, 5]\n"env.overlap" = ["none", "high"]\n')
    full = {r.name: r for r in load_experiment(f).runs()}
    cut = load_experiment(f, grid=["env.L=[1, 5]", "env.overlap=high"], methods=["sac"]).runs()
    assert len(cut) == 2 * 1 * 1 * 2
    assert {r.name for r in cut} <= set(full)  # a subset runs reuse the full grid's folders
    assert {(r.overrides["env.L"], r.overrides["env.overlap"], r.method) for r in cut} == {
        (1, "high", "sac"), (5, "high", "sac")}
    added = load_experiment(f, grid=["explore.K_w=[2, 4]"]).runs()
    assert len(added) == 2 * 3 * 2 * 2 * 2 and all(r.config.explore.K_w in (2, 4) for r in added)
    with pytest.raises(ConfigError, match="--grid"):
        load_experiment(f, grid=["L=[1]"])
    with pytest.raises(ConfigError, match="unknown method"):
        load_experiment(f, methods=["magic"])


@pytest.mark.parametrize(("text", "needle"), [
    ('methods = ["magic"]', "unknown method"),
    ('seeds = "many"', "seeds"),
    ('[grid]\n"L" = [1]', "section.field"),
    ('[grid]\n"env.L" = [0]', "env.L"),
    ("colour = 1", "unknown experiment field"),
])
def test_bad_experiment_files_name_the_problem(tmp_path: Path, text: str, needle: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('preset = "small"\n' + text + "\n")
    with pytest.raises(ConfigError, match=needle):
        load_experiment(f)


@pytest.mark.slow
def test_local_pool_runs_resumes_and_aggregates(tmp_path: Path) -> None:
    exp = load_experiment(TINY)
    out = tmp_path / "sweep"
    counts = run_sweep(exp, out, workers=2)
    assert counts["complete"] == 4 and counts["failed"] == 0
    runs = exp.runs()
    for r in runs:
        d = out / "runs" / r.name
        assert run_status(d) == "complete"
        rows = read_metrics(d / "metrics.csv")
        assert [x["episode"] for x in rows] == [1, 2, 3]
        assert json.loads((d / "spec.json").read_text())["seed"] == r.seed
    before = {r.name: (out / "runs" / r.name / "metrics.csv").stat().st_mtime_ns for r in runs}
    again = run_sweep(exp, out, workers=2)
    assert again["skipped"] == 4 and again["complete"] == 0
    assert before == {r.name: (out / "runs" / r.name / "metrics.csv").stat().st_mtime_ns
                      for r in runs}
    table = aggregate(exp, out)
    assert {row["method"] for row in table} == {"lgcp", "sac"}
    assert all(row["seeds"] == 2 and row["final_reward_ci95"] is not None for row in table)
    assert (out / "summary.csv").is_file()
    from hbrl.results.report import run_metrics

    pair = paired(exp, out, "sac")
    assert len(pair) == 1 and pair[0]["method"] == "lgcp" and pair[0]["n"] == 2
    final = {(r.method, r.seed): run_metrics(read_metrics(out / "runs" / r.name / "metrics.csv"))[
        "final_reward"] for r in runs}
    diffs = [final[("lgcp", s)] - final[("sac", s)] for s in (0, 1)]
    assert pair[0]["diff"] == pytest.approx(sum(diffs) / 2)
    assert pair[0]["rel_pct"] == pytest.approx(100 * sum(diffs) / abs(final[("sac", 0)]
                                                                      + final[("sac", 1)]))


@pytest.mark.slow
def test_runs_are_queued_seed_by_seed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A sweep stopped part-way leaves whole pairs: every method of a seed runs before the next
    seed, in the file's method order."""
    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["sac", "lgcp", "hbrl"]\nseeds = 3\n')
    exp = load_experiment(f)
    queued: list[tuple[int, str]] = []
    monkeypatch.setattr("hbrl.sweeps.run._local", lambda todo, root, workers, done, *rest: queued.extend(
        (s.seed, s.method) for s in todo))
    run_sweep(exp, tmp_path / "s")
    assert queued == [(k, m) for k in range(3) for m in ("sac", "lgcp", "hbrl")]
    assert [s.method for s in exp.runs()][:3] == ["sac"] * 3  # the expansion itself is method-major


@pytest.mark.slow
def test_failed_runs_are_reported_and_retried(tmp_path: Path) -> None:
    f = tmp_path / "fail.toml"
    f.write_text('name = "fail"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 1\nepisodes = 2\n'
                 '[base]\nenv = { demand = "raster", demand_file = "/nonexistent.npy" }\n')
    exp = load_experiment(f)
    out = tmp_path / "s"
    ran: list[str] = []
    assert run_sweep(exp, out, on_done=lambda r: ran.append(r["status"]))["failed"] == 1
    assert ran == ["failed"]
    d = out / "runs" / exp.runs()[0].name
    assert "demand file not found" in (d / "error.txt").read_text()
    (d / "error.txt").write_text("the first attempt\n")  # what a retry would replace
    ran.clear()
    assert run_sweep(exp, out, on_done=lambda r: ran.append(r["status"]))["failed"] == 1
    assert ran == [] and (d / "error.txt").read_text() == "the first attempt\n"  # not retried
    counts = run_sweep(exp, out, retry_failed=True, on_done=lambda r: ran.append(r["status"]))
    assert counts["failed"] == 1 and ran == ["failed"]  # retried: it ran once, and failed again
    assert "demand file not found" in (d / "error.txt").read_text()


@pytest.mark.slow
def test_ray_local_mode(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="ray is installed by the dev extra")
    f = tmp_path / "ray.toml"
    f.write_text('name = "ray"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 2\nepisodes = 2\n')
    exp = load_experiment(f)
    out = tmp_path / "ray"
    counts = run_sweep(exp, out, workers=2, use_ray=True)
    assert counts["complete"] == 2
    for r in exp.runs():
        rows = read_metrics(out / "runs" / r.name / "metrics.csv")
        assert len(rows) == 2  # files came back to the driver's folder


@pytest.mark.slow
def test_cli_sweep_end_to_end(tmp_path: Path) -> None:
    f = tmp_path / "cli.toml"
    f.write_text('name = "cli"\npreset = "small"\nmethods = ["lgcp", "sac"]\nseeds = 2\n'
                 'episodes = 2\n[grid]\n"env.L" = [1, 3]\n')
    args = [sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out", str(tmp_path / "o"),
            "--no-report", "--methods", "lgcp", "--grid", "env.L=[3]"]
    dry = subprocess.run([*args, "--dry-run"], capture_output=True, text=True, timeout=600)
    assert dry.returncode == 0, dry.stderr
    assert "2 new (nothing was run)" in dry.stdout and not (tmp_path / "o").exists()
    assert "2 run(s) not estimated: no finished run of their method yet" in dry.stdout
    assert "h of runs left" not in dry.stdout
    r = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "2 runs" in r.stdout and (tmp_path / "o" / "summary.csv").is_file()
    dry = subprocess.run([*args, "--dry-run"], capture_output=True, text=True, timeout=600)
    assert "2 complete (nothing was run)" in dry.stdout and "h of runs left" not in dry.stdout
    # a third seed is estimated from the two finished runs of its method
    dry = subprocess.run([*args, "--dry-run", "--seeds", "3", "--workers", "2"],
                         capture_output=True, text=True, timeout=600)
    assert "2 complete, 1 new (nothing was run)" in dry.stdout
    assert "h of runs left" in dry.stdout and "with 2 worker(s)" in dry.stdout
    assert "not estimated" not in dry.stdout


@pytest.mark.slow
def test_cli_sweep_paired_on_a_grid_axis_and_export(tmp_path: Path) -> None:
    """--baseline env.L=1 pairs L = 3 with L = 1 seed by seed; --export copies the runs' metrics
    under readable names, with summary.csv, paired.csv and the report's figures."""
    from hbrl.results.report import run_metrics

    f = tmp_path / "grid.toml"
    f.write_text('name = "grid"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 2\n'
                 'episodes = 2\n[grid]\n"env.L" = [1, 3]\n')
    dest = tmp_path / "export"
    r = subprocess.run([sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out",
                        str(tmp_path / "o"), "--baseline", "env.L=1", "--eval-episodes", "0",
                        "--metric", "final_reward", "--metric", "mean_var",
                        "--metric", "normalized_final_reward", "--reference-episodes", "2",
                        "--align", "sac", "--export", str(dest)], capture_output=True, text=True,
                       timeout=600, env={**os.environ, "COLUMNS": "80"})
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in dest.glob("*.csv") if not p.name.endswith(".eval.csv"))
    assert names == ["lgcp-L=1-seed0.csv", "lgcp-L=1-seed1.csv", "lgcp-L=3-seed0.csv",
                     "lgcp-L=3-seed1.csv", "paired.csv", "summary.csv"]
    # beside each run's metrics: its evaluation rows (the evaluation during training)
    assert sorted(p.name for p in dest.glob("*.eval.csv")) == [
        n.replace(".csv", ".eval.csv") for n in names[:4]]
    assert (dest / "report" / "report.md").is_file()
    assert (dest / "report" / "figures" / "learning_curves.png").stat().st_size > 10_000
    assert (dest / "report" / "figures" / "performance_profile.png").stat().st_size > 10_000
    assert "…" not in r.stdout  # the tables fit 80 columns with every number whole
    assert (tmp_path / "o" / "references.json").is_file()
    final = {(L, s): run_metrics(read_metrics(dest / f"lgcp-L={L}-seed{s}.csv"))["final_reward"]
             for L in (1, 3) for s in (0, 1)}
    import csv

    with (dest / "paired.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["metric"] for r in rows] == ["final_reward", "mean_var", "normalized_final_reward"]
    assert all(r["align"] == "sac" for r in rows)  # lgcp: every episode counts, nothing is cut
    for col in ("ratio_pct", "ratio_ci_low_pct", "ratio_ci_high_pct", "n_ratio", "wins",
                "sign_p"):
        assert col in rows[0], col
    assert rows[2]["poi"] != ""  # rliable's probability of improvement
    logs = [math.log(final[(3, s)] / final[(1, s)]) for s in (0, 1)]
    assert float(rows[0]["ratio_pct"]) == pytest.approx(100 * math.expm1(sum(logs) / 2))
    assert int(rows[0]["wins"]) == sum(x > 0 for x in logs)
    rows = rows[:1]
    assert rows[0]["env.L"] == "3" and rows[0]["baseline"] == "env.L=1"
    assert int(rows[0]["n"]) == 2
    want = sum(final[(3, s)] - final[(1, s)] for s in (0, 1)) / 2
    assert float(rows[0]["diff"]) == pytest.approx(want)
    more = subprocess.run([sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out",
                           str(tmp_path / "o"), "--seeds", "3", "--no-run", "--no-report",
                           "--baseline", "env.L=1"], capture_output=True, text=True, timeout=600)
    assert more.returncode == 0, more.stderr
    assert "2 unfinished runs were left out" in more.stdout
    assert len(list((tmp_path / "o" / "runs").iterdir())) == 4  # nothing new was started
    bad = subprocess.run([sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out",
                          str(tmp_path / "o"), "--baseline", "env.L=7"], capture_output=True,
                         text=True, timeout=600)
    assert bad.returncode == 2 and "env.L=7" in bad.stderr and "values" in bad.stderr
    again = subprocess.run([sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out",
                            str(tmp_path / "fresh"), "--import", str(dest), "--no-report",
                            "--baseline", "env.L=1"], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "imported 4 finished runs" in again.stdout and "4 already finished" in again.stdout
    with (tmp_path / "fresh" / "paired.csv").open() as fh:
        assert float(next(csv.DictReader(fh))["diff"]) == pytest.approx(want)
    gone = subprocess.run([sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out",
                           str(tmp_path / "x"), "--import", str(tmp_path / "nowhere")],
                          capture_output=True, text=True, timeout=600)
    assert gone.returncode == 2 and "runs.json: not found" in gone.stderr, gone.stderr
    assert "Traceback" not in gone.stderr


@pytest.mark.slow
def test_export_then_import_continues_a_sweep_elsewhere(tmp_path: Path) -> None:
    """A sweep continued in a fresh folder (another machine) with --import DIR runs only what the
    export lacks; the imported runs aggregate to the same numbers, and the export merges."""
    import csv

    from hbrl.sweeps.sweep import export, import_exported

    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 1\nepisodes = 2\n')
    first = load_experiment(f)
    run_sweep(first, tmp_path / "a")
    dest = tmp_path / "export"
    export(first, tmp_path / "a", dest)
    manifest = json.loads((dest / "runs.json").read_text())
    assert manifest["runs"]["lgcp-seed0.csv"]["run"] == first.runs()[0].name
    here = [machine_info()]  # the machine the run ran on goes from run.json into the manifest
    assert manifest["runs"]["lgcp-seed0.csv"]["machines"] == here

    more = load_experiment(f, seeds=2)  # the next stage, elsewhere: seed 0 is already done
    assert import_exported(more, tmp_path / "b", dest) == 1
    assert import_exported(more, tmp_path / "b", dest) == 0  # already complete here
    d = tmp_path / "b" / "runs" / first.runs()[0].name
    imported = json.loads((d / "run.json").read_text())
    assert imported["status"] == "complete" and imported["machines"] == here  # carried over
    assert (d / "metrics.csv").read_bytes() == (dest / "lgcp-seed0.csv").read_bytes()
    # the imported run's config is the one its training wrote ("auto" fields resolved, the
    # scenario seed set), apart from the worker's torch threads
    def lines(path: Path) -> list[str]:
        return [x for x in path.read_text().splitlines() if not x.startswith("torch_threads")]

    trained = tmp_path / "a" / "runs" / first.runs()[0].name / "config.toml"
    assert lines(d / "config.toml") == lines(trained)
    assert 'planner = "auto"' not in (d / "config.toml").read_text()
    counts = run_sweep(more, tmp_path / "b")
    assert counts["skipped"] == 1 and counts["complete"] == 1  # only seed 1 ran
    # so the report puts the imported and the trained run of a method in one group
    from hbrl.results.report import evaluate

    summary = evaluate([tmp_path / "b" / "runs" / r.name for r in more.runs()],
                       out=tmp_path / "rep", episodes=0, baseline="lgcp")
    assert [g["label"] for g in summary["groups"]] == ["lgcp"]
    a = aggregate(first, tmp_path / "a")
    b = aggregate(load_experiment(f), tmp_path / "b")  # seed 0 only, from the imported run
    assert b[0]["seeds"] == 1 and b[0]["final_reward"] == a[0]["final_reward"]
    assert aggregate(more, tmp_path / "b")[0]["seeds"] == 2
    export(more, tmp_path / "b", dest)
    assert sorted(p.name for p in dest.glob("lgcp-*.csv")) == [
        "lgcp-seed0.csv", "lgcp-seed0.eval.csv", "lgcp-seed1.csv", "lgcp-seed1.eval.csv"]
    runs = json.loads((dest / "runs.json").read_text())["runs"]
    assert set(runs) == {"lgcp-seed0.csv", "lgcp-seed1.csv"}
    assert runs["lgcp-seed0.csv"]["machines"] == runs["lgcp-seed1.csv"]["machines"] == here
    with (dest / "summary.csv").open() as fh:
        assert [r["seeds"] for r in csv.DictReader(fh)] == ["2"]  # the summary covers both seeds

    other = load_experiment(f, seeds=2, overrides=["env.T=20"])  # another config: no match
    with pytest.raises(OutputError, match="none of its 2 runs is a run of this experiment"):
        import_exported(other, tmp_path / "c", dest)
    assert not (tmp_path / "c").exists()
    (dest / "lgcp-seed1.csv").write_text("not,a,metrics,file\n")
    with pytest.raises(OutputError, match=r"lgcp-seed1\.csv: cannot import"):
        import_exported(more, tmp_path / "d", dest)
    (dest / "runs.json").unlink()
    with pytest.raises(OutputError, match=r"runs\.json: not found"):
        import_exported(more, tmp_path / "e", dest)


@settings(deadline=None)  # no time limit per example: a loaded machine is no failure
@given(method=st.sampled_from(["hbrl", "hbrl_plus", "sac", "lgcp"]),
       fields=st.dictionaries(
           st.from_regex(r"(env|train|explore)\.[a-z_][a-z0-9_]{0,8}", fullmatch=True),
           st.one_of(st.integers(-5, 500), st.floats(-10, 10, allow_nan=False),
                     st.from_regex(r"[a-z_]{1,8}", fullmatch=True)), max_size=3),
       seed=st.integers(0, 2**32 - 1))
def test_exported_names_read_back(method: str, fields: dict[str, Any], seed: int) -> None:
    """An exported CSV's name gives back its method, grid fields (without their section) and
    seed, negative values included; other names are not runs."""
    from hbrl.storage.io import exported_name, parse_exported_name

    bare = {k.split(".", 1)[1]: v for k, v in fields.items()}
    if len(bare) < len(fields):  # two sections with the same field: not a grid of one sweep
        return
    name = exported_name(method, fields, seed)
    assert parse_exported_name(name) == (method, {k: str(v) for k, v in bare.items()}, seed)
    assert parse_exported_name("summary.csv") is None and parse_exported_name("runs.json") is None


def test_exported_run_with_a_negative_grid_value_loads(tmp_path: Path) -> None:
    from hbrl.results.evaluation import load_exported
    from hbrl.storage.io import METRIC_COLUMNS, write_metrics

    path = tmp_path / "lgcp-w2=-0.5-planner=ucb-seed3.csv"
    row = {c: 0.0 for c in METRIC_COLUMNS} | {"episode": 0, "phase": "explore"}
    write_metrics(path, [row])
    run = load_exported(path)
    assert (run.method, run.seed, run.fields) == ("lgcp", 3, {"w2": "-0.5", "planner": "ucb"})


def test_parse_deadline_forms_and_errors() -> None:
    import datetime as dt

    from hbrl.sweeps.sweep import parse_deadline

    now = dt.datetime(2026, 12, 18, 9, 15, 30, tzinfo=dt.UTC)
    assert parse_deadline("+90m", now) == (now + dt.timedelta(minutes=90)).timestamp()
    assert parse_deadline("+1h30m", now) == parse_deadline("+90m", now)
    assert parse_deadline("+45s", now) == now.timestamp() + 45
    assert parse_deadline("17:30", now) == dt.datetime(
        2026, 12, 18, 17, 30, tzinfo=dt.UTC).timestamp()
    assert parse_deadline("2026-12-19T08:00", now) == dt.datetime(
        2026, 12, 19, 8, 0, tzinfo=dt.UTC).timestamp()
    assert parse_deadline("2026-12-19T08:00+01:00", now) == dt.datetime(
        2026, 12, 19, 7, 0, tzinfo=dt.UTC).timestamp()
    for bad, needle in (("09:00", "has passed"), ("2026-12-18T09:15", "has passed"),
                        ("+0m", "has passed"), ("25:00", "not a time of day"),
                        ("soon", "expected HH:MM"), ("+", "expected HH:MM"),
                        ("+2d", "expected HH:MM")):
        with pytest.raises(ConfigError, match=needle):
            parse_deadline(bad, now)


def test_run_estimates_from_finished_runs(tmp_path: Path) -> None:
    """The median wall time of the finished runs of the method (grid point first), scaled by the
    episodes a started run still has to go; None for a method with no finished run."""
    from hbrl.storage.io import write_metrics
    from hbrl.storage.rundir import RunDir
    from hbrl.sweeps.sweep import DEADLINE_QUANTILE, run_estimates

    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["sac", "lgcp"]\nseeds = 4\n'
                 'episodes = 10\n')
    exp = load_experiment(f)
    root = tmp_path / "runs"
    sac = [s for s in exp.runs() if s.method == "sac"]
    lgcp = [s for s in exp.runs() if s.method == "lgcp"]

    def rows(n: int, wall: float) -> list[dict[str, Any]]:
        return [{"episode": i + 1, "phase": "train", "reward": 1.0, "reward_mean": 0.1,
                 "service": 1.0, "explore": 0.0, "overlap": 0.0, "travel": 0.0,
                 "mean_var": 0.5, "belief_corr": 0.5, "coverage": 0.5, "wall_s": wall}
                for i in range(n)]

    for s, wall in zip(sac[:3], (1.0, 2.0, 6.0), strict=True):  # 10, 20 and 60 s
        rd = RunDir(root / s.name)
        rd.path.mkdir(parents=True)
        write_metrics(rd.metrics_path, rows(10, wall))
        rd.write_info({}, "complete")
    started = RunDir(root / sac[3].name)
    started.path.mkdir(parents=True)
    write_metrics(started.metrics_path, rows(4, 2.0))  # 4 of 10 episodes done
    est = run_estimates(exp.runs(), root)
    assert est(sac[3]) == pytest.approx(20.0 * 0.6)
    assert est(lgcp[0]) is None
    # the deadline's upper quartile of 10, 20 and 60 s is 40 s
    assert run_estimates(exp.runs(), root, DEADLINE_QUANTILE)(sac[3]) == pytest.approx(40 * 0.6)
    # a run that finishes later counts at the next call
    rd = RunDir(root / lgcp[0].name)
    rd.path.mkdir(parents=True)
    write_metrics(rd.metrics_path, rows(10, 3.0))
    rd.write_info({}, "complete")
    assert est(lgcp[1]) == pytest.approx(30.0)


@pytest.mark.slow
def test_cli_sweep_deadline(tmp_path: Path) -> None:
    """A deadline that has passed is one line and exit 2; one reached while a run is going
    checkpoints it (resumable: the same command continues it) and the sweep ends normally."""
    f = tmp_path / "d.toml"
    f.write_text('name = "d"\npreset = "small"\nmethods = ["sac"]\nseeds = 1\n'
                 'episodes = 5000\n')  # far more than the deadline allows
    out = tmp_path / "o"
    args = [sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out", str(out), "--no-report"]
    bad = subprocess.run([*args, "--deadline", "2000-01-01T00:00"], capture_output=True,
                         text=True, timeout=600)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1
    assert "--deadline 2000-01-01T00:00: that time has passed" in bad.stderr
    assert not out.exists()
    # the deadline falls once the run has finished an episode (tests/probes.py), not at a time
    probes = str(Path(__file__).resolve().parent / "probes.py")
    metrics = str(out / "runs" / "*" / "metrics.csv")
    r = subprocess.run([sys.executable, probes, "--deadline-when", metrics, "--", *args[3:],
                        "--deadline", "+12h"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert "1 runs were checkpointed at the deadline" in r.stdout
    (name,) = [s.name for s in load_experiment(f).runs()]
    run = out / "runs" / name
    assert run_status(run) == "partial" and len(read_metrics(run / "metrics.csv")) >= 1
    assert json.loads((run / "run.json").read_text())["status"] == "interrupted"
    assert not (run / "error.txt").exists()


def test_the_pipeline_checks_every_option_before_it_writes(tmp_path: Path) -> None:
    """`hbrl.sweeps.pipeline.run` is the whole command: a bad metric, alignment, baseline or
    deadline is a `ConfigError` naming the option before any folder is made; a dry run writes
    nothing either."""
    import io

    from rich.console import Console

    from hbrl.sweeps.pipeline import SweepOptions, run

    f = tmp_path / "p.toml"
    f.write_text('name = "p"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 2\nepisodes = 2\n'
                 '[grid]\n"env.L" = [1, 3]\n')
    out = tmp_path / "o"
    con = Console(file=io.StringIO(), width=100)
    for bad, needle in ((dict(metrics=("reward",)), "--metric reward: unknown metric"),
                        (dict(align="half"), "--align half: expected one of total, sac"),
                        (dict(baselines=("env.L=7",)), "--baseline env.L=7"),
                        (dict(baselines=("sac",)), "--baseline sac: not a method of p"),
                        (dict(deadline="+1h", ray=True), "--deadline: works with the local")):
        with pytest.raises(ConfigError, match=needle):
            run(SweepOptions(f, out=out, **bad), con)  # type: ignore[arg-type]
        assert not out.exists()
    assert run(SweepOptions(f, out=out, dry_run=True), con) == {}
    assert not out.exists() and "4 new (nothing was run)" in con.file.getvalue()  # type: ignore[attr-defined]


def test_the_pipeline_runs_aggregates_pairs_and_exports(tmp_path: Path) -> None:
    import csv
    import io

    from rich.console import Console

    from hbrl.sweeps.pipeline import SweepOptions, run

    f = tmp_path / "p.toml"
    f.write_text('name = "p"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 2\nepisodes = 2\n'
                 '[grid]\n"env.L" = [1, 3]\n')
    out, dest = tmp_path / "o", tmp_path / "export"
    con = Console(file=io.StringIO(), width=200)
    opts = SweepOptions(f, out=out, workers=2, report=False, baselines=("env.L=1",),
                        metrics=("final_reward", "mean_var"), reference_episodes=0, export=dest)
    counts = run(opts, con)
    assert (counts["total"], counts["complete"], counts["failed"]) == (4, 4, 0)
    text = con.file.getvalue()  # type: ignore[attr-defined]
    assert "4 runs: 4 ran, 0 already finished, 0 failed" in text and "exported" in text
    with (out / "paired.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["metric"], r["env.L"], r["baseline"]) for r in rows] == [
        ("final_reward", "3", "env.L=1"), ("mean_var", "3", "env.L=1")]
    assert rows == paired_rows_of(load_experiment(f), out)
    assert (dest / "paired.csv").read_bytes() == (out / "paired.csv").read_bytes()
    again = run(opts, Console(file=io.StringIO(), width=200))  # all finished: nothing runs
    assert (again["complete"], again["skipped"]) == (0, 4)


def paired_rows_of(exp: Any, out: Path) -> list[dict[str, str]]:
    """`paired` of both metrics as the CSV's strings."""
    rows = [r for m in ("final_reward", "mean_var") for r in paired(exp, out, "env.L=1", m)]
    return [{k: "" if v is None else str(v) for k, v in r.items()} for r in rows]
