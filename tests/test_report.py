"""`hbrl evaluate --report` (`hbrl.results.report`): the metric definitions on hand-made numbers, run
directory errors, the report files and figures on small-preset runs, an HTML rendering check in
headless Chromium and a real (small) SAC run."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from conftest import BACKEND
from hbrl.config import Config
from hbrl.results.report import (
    DPI,
    ReportError,
    convergence_episode,
    curve_stats,
    episodes_to_reach,
    evaluate,
    final_reward,
    load_run,
    mean_ci,
    reach_threshold,
    run_metrics,
)
from hbrl.storage.io import write_metrics

T975_3 = 3.182446305284263  # Student t, 97.5 % quantile, 3 degrees of freedom
T975_1 = 12.706204736174698  # ... 1 degree of freedom


def small(method: str, K: int = 8, K_w: int = 3) -> Config:
    return Config.preset("small").override(
        {"env": {"backend": BACKEND}, "explore": {"K_w": K_w}, "train": {"method": method, "K": K}})


def make_run(folder: Path, method: str, seed: int, rewards: list[float] | None = None,
             phases: list[str] | None = None, K_w: int = 3, status: str = "complete",
             **columns: list[float]) -> Path:
    """A run directory as `hbrl.training.run.train` writes it (without model and logs)."""
    if rewards is None:
        rng = np.random.default_rng(seed)
        base = {"hbrl": 30_000.0, "sac": 26_000.0}.get(method, 31_000.0)
        rewards = [base * (1 - math.exp(-k / 3)) + rng.normal(0, 500) for k in range(1, 9)]
    n = len(rewards)
    if phases is None:
        phases = ["explore" if method == "lgcp" or (method != "sac" and k < K_w) else "train"
                  for k in range(n)]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.toml").write_text(small(method, K=n, K_w=K_w).to_toml(), encoding="utf-8")
    rows = []
    for k in range(n):
        row = {"episode": k + 1, "phase": phases[k], "reward": rewards[k],
               "reward_mean": rewards[k] / 50, "service": 1.0, "explore": 1.0, "overlap": 0.0,
               "travel": 1.0, "mean_var": 0.7 - 0.02 * k, "belief_corr": 0.3 + 0.05 * k,
               "coverage": 0.5, "wall_s": 0.25}
        row.update({c: float(v[k]) for c, v in columns.items()})
        rows.append(row)
    write_metrics(folder / "metrics.csv", rows)
    (folder / "run.json").write_text(json.dumps(
        {"method": method, "seed": seed, "K": n, "K_w": K_w, "status": status}), encoding="utf-8")
    return folder


# -- metrics on hand-made numbers ----------------------------------------------------------------

EPISODES = [1, 2, 3, 4, 5, 6, 7]
PHASES = ["explore", "explore", "train", "train", "train", "train", "train"]
REWARDS = [70.0, 75.0, 10.0, 40.0, 80.0, 100.0, 90.0]  # train rows: mean 64


def test_final_reward_window() -> None:
    assert final_reward([1.0, 2.0, 3.0, 4.0], window=2) == 3.5
    assert final_reward([1.0, 2.0, 3.0]) == 2.0  # fewer than 20: all of them
    assert final_reward(list(range(1, 41))) == pytest.approx(np.mean(range(21, 41)))
    with pytest.raises(ValueError):
        final_reward([])


def test_convergence_episode_counts_phase_two_only() -> None:
    # final F = mean(10, 40, 80, 100, 90) = 64; 95 % of it is 60.8; the Phase-1 episodes (70, 75)
    # would reach it but are the planner's, not the policy's: the first SAC episode >= 60.8 is 5
    assert convergence_episode(EPISODES, REWARDS, PHASES) == 5
    assert convergence_episode(EPISODES, REWARDS, PHASES, window=2) == 6  # F = 95, 90.25
    # a planner-only run (no "train" rows) uses every episode
    assert convergence_episode([1, 2, 3], [50.0, 100.0, 96.0], ["explore"] * 3) == 2


def test_convergence_episode_negative_rewards() -> None:
    # F = -124: "95 % of F" is F - 0.05 |F| = -130.2 (below F, never above it)
    assert reach_threshold(-124.0) == pytest.approx(-130.2)
    assert reach_threshold(200.0) == pytest.approx(190.0)
    rewards = [-200.0, -120.0, -90.0, -100.0, -110.0]
    assert convergence_episode([1, 2, 3, 4, 5], rewards) == 2
    assert convergence_episode([1, 2], [-300.0, -131.0]) == 2  # F = -215.5, threshold -226.3


def test_episodes_to_reach() -> None:
    assert episodes_to_reach(EPISODES, REWARDS, 85.0, PHASES) == 6
    assert episodes_to_reach(EPISODES, REWARDS, 72.0, PHASES) == 5  # not the Phase-1 episode 2
    assert episodes_to_reach(EPISODES, REWARDS, 101.0, PHASES) is None


def test_mean_ci_hand_values() -> None:
    s = mean_ci([1.0, 2.0, 3.0, 4.0])
    assert s.mean == 2.5 and s.n == 4
    assert s.ci == pytest.approx(T975_3 * math.sqrt(5 / 3) / 2)
    assert s.low == pytest.approx(2.5 - s.ci) and s.high == pytest.approx(2.5 + s.ci)
    s2 = mean_ci([10.0, 14.0, None, float("nan")])  # missing values are left out
    assert s2.n == 2 and s2.mean == 12.0
    assert s2.ci == pytest.approx(T975_1 * math.sqrt(8.0) / math.sqrt(2))


def test_mean_ci_one_seed_is_undefined() -> None:
    s = mean_ci([3.0])
    assert (s.mean, s.ci, s.n, s.low) == (3.0, None, 1, None)
    assert "undefined" in s.note
    assert s.to_dict()["ci95"] is None
    assert mean_ci([]).mean is None


def test_curve_stats_unequal_lengths() -> None:
    mean, low, high = curve_stats([[1.0, 2.0, 3.0], [3.0, 4.0]])
    assert mean.tolist() == [2.0, 3.0, 3.0]
    assert low[0] == pytest.approx(2.0 - T975_1 * math.sqrt(2.0) / math.sqrt(2))
    assert math.isnan(low[2]) and math.isnan(high[2])  # one curve left: no band


@pytest.mark.slow
def test_run_metrics_on_a_hand_made_csv(tmp_path: Path) -> None:
    nan = float("nan")
    run = load_run(make_run(tmp_path / "r", "hbrl", 0, REWARDS, PHASES, K_w=2,
                            mean_var=[nan, nan, 0.5, 0.4, 0.3, 0.2, 0.1],
                            belief_corr=[0.9, 0.9, 0.1, 0.2, 0.3, 0.4, 0.5],
                            wall_s=[1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 4.0],
                            service=[9.0, 9.0, 1.0, 2.0, 3.0, 4.0, 5.0],
                            overlap=[7.0, 7.0, 0.0, 0.0, 1.0, 0.0, 4.0]))
    assert (run.method, run.seed, run.K, run.K_w, run.status) == ("hbrl", 0, 7, 2, "complete")
    m = run_metrics(run.rows, sac_target=85.0)
    assert m["final_reward"] == pytest.approx(64.0)
    assert m["convergence_episode"] == 5
    assert m["episodes_to_sac_final"] == 6
    assert m["mean_var"] == pytest.approx(0.3)  # NaN (not recorded) rows left out
    assert m["belief_corr_final"] == pytest.approx(0.3)  # over the train rows
    assert m["wall_s_per_episode"] == pytest.approx(2.0)
    assert m["final_service"] == pytest.approx(3.0)  # the reward's terms over the train rows
    assert m["final_overlap"] == pytest.approx(1.0)


# -- run directory errors -----------------------------------------------------------------------

def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match="nope: run directory not found"):
        evaluate([tmp_path / "nope"], episodes=0, reference_episodes=0)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("method", {}, "unknown method {}"),
    ("K", {"a": {"b": []}}, "K must be an integer >= 0"),
    ("K_w", "", "K_w must be an integer >= 0"),
    ("K", True, "K must be an integer >= 0"),
    ("K_w", -1, "K_w must be an integer >= 0"),
])
def test_run_json_fields_of_the_wrong_type_name_the_file(tmp_path: Path, field: str, value: Any,
                                                         message: str) -> None:
    run = make_run(tmp_path / "run", "lgcp", 0)
    info = json.loads((run / "run.json").read_text(encoding="utf-8"))
    (run / "run.json").write_text(json.dumps({**info, field: value}), encoding="utf-8")
    with pytest.raises(ReportError, match=r"run\.json: " + re.escape(message)):
        load_run(run)


def test_spec_json_nested_too_deeply_names_the_file(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", "lgcp", 0)
    (run / "spec.json").write_text("[" * 100_000 + "]" * 100_000, encoding="utf-8")
    with pytest.raises(ReportError, match=r"spec\.json: not valid JSON \(nested too deeply\)"):
        load_run(run)


@pytest.mark.slow
def test_foreign_and_incomplete_directories(tmp_path: Path) -> None:
    foreign = tmp_path / "holiday_photos"
    foreign.mkdir()
    (foreign / "img.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(ReportError, match="holiday_photos: not an hbrl run directory"):
        evaluate([foreign], episodes=0, reference_episodes=0)
    half = make_run(tmp_path / "half", "lgcp", 0)
    (half / "metrics.csv").unlink()
    with pytest.raises(ReportError, match=r"half: incomplete run directory \(metrics.csv"):
        load_run(half)
    empty = make_run(tmp_path / "empty", "lgcp", 0)
    (empty / "metrics.csv").write_text("episode,phase\n", encoding="utf-8")
    with pytest.raises(ReportError, match=r"empty.*metrics\.csv"):
        load_run(empty)
    blank = make_run(tmp_path / "blank", "lgcp", 0)
    text = (blank / "metrics.csv").read_text(encoding="utf-8").splitlines()[0] + "\n"
    (blank / "metrics.csv").write_text(text, encoding="utf-8")
    with pytest.raises(ReportError, match="no episodes"):
        load_run(blank)
    a_file = tmp_path / "file.txt"
    a_file.write_text("x", encoding="utf-8")
    with pytest.raises(ReportError, match=r"file\.txt: not a directory"):
        load_run(a_file)


@pytest.mark.slow
def test_bad_options_and_duplicate_seeds(tmp_path: Path) -> None:
    a = make_run(tmp_path / "a", "lgcp", 0)
    b = make_run(tmp_path / "b", "lgcp", 0)
    with pytest.raises(ReportError, match="same method and seed"):
        evaluate([a, b], episodes=0, reference_episodes=0)
    with pytest.raises(ReportError, match="out"):
        evaluate([a], episodes=0, report=True)
    with pytest.raises(ReportError, match="episodes"):
        evaluate([a], episodes=-1)


@pytest.mark.slow
def test_no_evaluation_writes_summary_only(tmp_path: Path) -> None:
    a = make_run(tmp_path / "a", "lgcp", 0)
    out = tmp_path / "out"
    s = evaluate([a, a], out=out, episodes=0, reference_episodes=0)  # the same folder counts once
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert json.loads((out / "summary.json").read_text(encoding="utf-8")) == s
    assert len(s["runs"]) == 1 and s["groups"][0]["metrics"]["final_reward"]["ci95"] is None


@pytest.mark.slow
def test_variant_labels_are_printed_verbatim(tmp_path: Path) -> None:
    """Runs of one method that differ in gamma_v get labels ``hbrl [gamma_v=...]``; the console
    table prints the brackets (a lower-case ``[name=...]`` is not read as rich markup)."""
    from rich.console import Console

    runs = []
    for g in (0.0, 0.002):
        r = make_run(tmp_path / f"g{g}", "hbrl", 0)
        cfg = Config.from_toml((r / "config.toml").read_text(encoding="utf-8"))
        (r / "config.toml").write_text(cfg.override({"env": {"gamma_v": g}}).to_toml(),
                                       encoding="utf-8")
        runs.append(r)
    console = Console(record=True, width=200)
    s = evaluate(runs, episodes=0, console=console, reference_episodes=0)
    assert {g["label"] for g in s["groups"]} == {"hbrl [gamma_v=0.0]", "hbrl [gamma_v=0.002]"}
    text = console.export_text()
    assert "hbrl [gamma_v=0.0]" in text and "hbrl [gamma_v=0.002]" in text


@pytest.mark.slow
def test_interrupted_run_without_model_is_listed_not_evaluated(tmp_path: Path) -> None:
    mod = types.ModuleType("hbrl.training.run")

    def load_policy(run_dir: Path) -> Any:
        raise FileNotFoundError(f"{run_dir}/model.pt: no final model")

    mod.load_policy = load_policy  # type: ignore[attr-defined]
    cut = make_run(tmp_path / "cut", "sac", 0, [1.0, 2.0], status="interrupted")
    done = make_run(tmp_path / "done", "sac", 1, [1.0, 3.0])
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "hbrl.training.run", mod)
        with pytest.raises(ReportError, match="done: cannot load the trained policy"):
            evaluate([done], episodes=1, reference_episodes=0)
        s = evaluate([cut], episodes=1, reference_episodes=0)
    assert "eval_reward" not in s["runs"][0]["metrics"]
    assert any("cut" in n and "not evaluated" in n for n in s["notes"])
    assert any("interrupted" in n for n in s["notes"])


# -- the report on small-preset runs -------------------------------------------------------------

def _fake_training() -> types.ModuleType:
    """Stands in for `hbrl.training.run.load_policy`: a deterministic circling policy."""
    mod = types.ModuleType("hbrl.training.run")

    def load_policy(run_dir: Path) -> tuple[Config, Any]:
        def policy(env: Any, _obs: Any) -> np.ndarray:
            ang = 0.25 * env.t + 2.0 * np.arange(env.cfg.N)
            return np.stack([np.cos(ang), np.sin(ang)], 1).ravel().astype(np.float32)

        return Config.preset("small"), policy

    mod.load_policy = load_policy  # type: ignore[attr-defined]
    return mod


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    root = tmp_path_factory.mktemp("runs")
    runs = [make_run(root / f"{m}_{s}", m, s) for m in ("lgcp", "hbrl", "sac") for s in (0, 1)]
    out = tmp_path_factory.mktemp("report")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "hbrl.training.run", _fake_training())
        summary = evaluate(runs, out=out, episodes=2, seed=500, report=True, reference_episodes=2)
    return out, summary


def _png_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as im:
        assert im.format == "PNG"
        im.load()
        return im.size


@pytest.mark.slow
def test_report_files_and_figure_sizes(report: tuple[Path, dict[str, Any]]) -> None:
    out, summary = report
    for name in ("report.md", "report.html", "summary.json"):
        assert (out / name).is_file(), name
    px = lambda inches: round(inches * DPI)  # noqa: E731
    expected = {
        "learning_curves.png": (px(7.0), px(4.0)),
        "posterior_variance.png": (px(7.0), px(4.0)),
        "ablation.png": (px(8.0), px(3.6)),  # hbrl and sac present
        "belief_maps.png": (px(3 * 2.8), px(0.5 + 2.4 * 3)),  # 3 methods, 3 panels each
        "trajectories.png": (px(3 * 3.2), px(0.2 + 3.0)),  # 3 methods in one row
        "performance_profile.png": (px(6.0), px(4.0)),  # normalised scores of every run
    }
    files = {Path(f["file"]).name for f in summary["figures"]}
    assert files == {*expected, "episode.gif"}
    for name, size in expected.items():
        assert _png_size(out / "figures" / name) == size, name
    with Image.open(out / "figures" / "episode.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames >= 5
        assert gif.size[0] >= 400
    assert (out / "figures" / "episode.gif").stat().st_size < 1_000_000  # kept small
    md = (out / "report.md").read_text(encoding="utf-8")
    for f in summary["figures"]:
        assert f"]({f['file']})" in md
    page = (out / "report.html").read_text(encoding="utf-8")
    assert page.count("src='data:image/png;base64,") == len(expected)
    assert "src='data:image/gif;base64," in page
    assert "src='figures/" not in page and "<table>" in page  # self-contained, with tables
    assert not list(out.rglob("*.tmp"))


@pytest.mark.slow
def test_summary_values(report: tuple[Path, dict[str, Any]]) -> None:
    out, summary = report
    assert json.loads((out / "summary.json").read_text(encoding="utf-8")) == summary
    assert summary["eval_seeds"] == [500, 501]
    groups = {g["method"]: g for g in summary["groups"]}
    assert [g["method"] for g in summary["groups"]] == ["hbrl", "sac", "lgcp"]
    runs = {(r["method"], r["seed"]): r for r in summary["runs"]}
    finals = [runs[("hbrl", s)]["metrics"]["final_reward"] for s in (0, 1)]
    stat = groups["hbrl"]["metrics"]["final_reward"]
    assert stat["mean"] == pytest.approx(np.mean(finals))
    assert stat["ci95"] == pytest.approx(T975_1 * np.std(finals, ddof=1) / math.sqrt(2))
    for s in (0, 1):  # the target is the SAC run of the same seed (same scenario)
        m = runs[("hbrl", s)]["metrics"]
        assert m["sac_target"] == runs[("sac", s)]["metrics"]["final_reward"]
        assert m["sac_target_kind"] == "paired"
        assert runs[("hbrl", s)]["scenario_seed"] == s
    # the lgcp runs are PathMI: their evaluation is the paired baseline itself
    assert groups["lgcp"]["metrics"]["eval_reward_vs_pathmi"]["mean"] == 0.0
    assert summary["pathmi_baseline"] is None
    hb = runs[("hbrl", 0)]["metrics"]
    assert hb["pathmi_eval_reward"] == runs[("lgcp", 0)]["metrics"]["eval_reward"]
    assert hb["eval_reward_vs_pathmi"] == pytest.approx(hb["eval_reward"] - hb["pathmi_eval_reward"])
    assert 0.0 <= hb["eval_coverage"] <= 1.0 and -1.0 <= hb["eval_belief_corr"] <= 1.0


@pytest.mark.slow
def test_html_renders_in_headless_chromium(report: tuple[Path, dict[str, Any]],
                                           tmp_path: Path) -> None:
    browser = next((b for b in ("chromium", "chromium-browser", "google-chrome")
                    if shutil.which(b)), None)
    if browser is None:
        pytest.skip("headless Chromium not installed (Debian: apt-get install chromium)")
    out, _ = report
    shot = tmp_path / "shot.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                    "--window-size=1280,2000", (out / "report.html").resolve().as_uri()],
                   check=True, capture_output=True, timeout=900)
    with Image.open(shot) as im:
        assert im.size == (1280, 2000)
        a = np.asarray(im.convert("RGB")).astype(np.int16)
    assert (a.min(axis=2) < 200).mean() > 0.02  # text, tables and figures: not a blank page
    packed = (a[..., 0].astype(np.int32) << 16) | (a[..., 1] << 8) | a[..., 2]
    assert np.unique(packed).size > 100  # the figures' colours
    chroma = a.max(axis=2) - a.min(axis=2)
    assert (chroma > 60).mean() > 0.001  # coloured curves are visible


@pytest.mark.slow
def test_real_small_sac_run(tmp_path: Path) -> None:
    training = pytest.importorskip("hbrl.training.run")
    cfg = Config.preset("small").override(
        {"env": {"backend": BACKEND}, "explore": {"K_w": 2}, "train": {"K": 3, "method": "hbrl"}})
    run = tmp_path / "hbrl_1"
    training.train(cfg, run, seed=1)
    kw = {"episodes": 1, "seed": 7, "reference_episodes": 0}
    a = evaluate([run], out=tmp_path / "out", **kw)
    b = evaluate([run], **kw)
    r = a["runs"][0]
    assert (r["method"], r["seed"], r["status"], r["episodes"]) == ("hbrl", 1, "complete", 3)
    assert r["metrics"]["convergence_episode"] == 3  # the only SAC episode
    assert a["pathmi_baseline"]["eval_reward"]["n"] == 1
    assert a["runs"][0]["metrics"]["eval_reward"] == b["runs"][0]["metrics"]["eval_reward"]
    assert (tmp_path / "out" / "summary.json").is_file()


@pytest.mark.slow
def test_report_names_runs_relative_to_its_folder(report: tuple[Path, dict[str, Any]]) -> None:
    out, summary = report
    md = (out / "report.md").read_text(encoding="utf-8")
    page = (out / "report.html").read_text(encoding="utf-8")
    for r in summary["runs"]:
        assert not Path(r["path"]).is_absolute() and r["path"].startswith("../")
        assert (out / r["path"] / "metrics.csv").is_file()  # it names the run from the report
        assert f"`{r['path']}`" in md
    assert str(out.parent) not in md and str(out.parent) not in page


@pytest.mark.slow
def test_exported_results_folder_is_read_as_runs(tmp_path: Path) -> None:
    """An exported folder (``<method>[-<field>=<value>...]-seed<k>.csv`` per run, as `hbrl sweep
    --export` writes) gives the same training metrics as the run directories it came from."""
    dirs, folder = [], tmp_path / "export"
    folder.mkdir()
    for g in (0.0, 0.002):
        for s in (0, 1):
            d = make_run(tmp_path / "runs" / f"g{g}-{s}", "hbrl", s)
            cfg = Config.from_toml((d / "config.toml").read_text(encoding="utf-8"))
            (d / "config.toml").write_text(cfg.override({"env": {"gamma_v": g}}).to_toml(),
                                           encoding="utf-8")
            dirs.append(d)
            shutil.copy(d / "metrics.csv", folder / f"hbrl-gamma_v={g}-seed{s}.csv")
    shutil.copy(dirs[0] / "metrics.csv", folder / "summary.csv")  # not a run: left alone
    a = evaluate(dirs, episodes=0, reference_episodes=0)
    out = folder / "report"
    b = evaluate([folder], out=out, episodes=0, reference_episodes=2, report=True)
    assert [g["label"] for g in b["groups"]] == [g["label"] for g in a["groups"]]
    assert {g["label"] for g in b["groups"]} == {"hbrl [gamma_v=0.0]", "hbrl [gamma_v=0.002]"}
    for ga, gb in zip(a["groups"], b["groups"], strict=True):
        assert ga["metrics"] == gb["metrics"]
    assert sorted(r["path"] for r in b["runs"]) == [
        f"../hbrl-gamma_v={g}-seed{s}.csv" for g in (0.0, 0.002) for s in (0, 1)]
    assert any("no normalised score for 4 of 4 runs" in n for n in b["notes"])
    md = (out / "report.md").read_text(encoding="utf-8")
    assert str(tmp_path) not in md and "hbrl [gamma_v=0.002]" in md
    with pytest.raises(ReportError, match="not an exported run"):
        (folder / "hbrl-seedX.csv").write_text("x", encoding="utf-8")
        from hbrl.results.evaluation import load_exported

        load_exported(folder / "hbrl-seedX.csv")


@pytest.mark.slow
def test_paired_comparison_leads_the_report(report: tuple[Path, dict[str, Any]]) -> None:
    out, summary = report
    assert summary["baseline"] == "sac" and summary["align"] == "total"
    rows = {r["label"]: r for r in summary["paired"]}
    assert set(rows) == {"hbrl", "lgcp"}
    runs = {(r["method"], r["seed"]): r["metrics"]["final_reward"] for r in summary["runs"]}
    logs = [math.log(runs[("hbrl", s)] / runs[("sac", s)]) for s in (0, 1)]
    assert rows["hbrl"]["ratio_pct"] == pytest.approx(100 * math.expm1(np.mean(logs)))
    assert rows["hbrl"]["wins"] == sum(x > 0 for x in logs)
    md = (out / "report.md").read_text(encoding="utf-8")
    assert md.index("paired by seed (at equal total episodes)") < md.index("## Training")
    agg = summary["aggregates"]
    assert set(agg) == {"hbrl", "sac", "lgcp"} and "poi" in agg["hbrl"]
    for r in summary["runs"]:
        m = r["metrics"]
        assert m["normalized_final_reward"] == pytest.approx(
            (m["final_reward"] - m["reference_random"])
            / (m["reference_oracle"] - m["reference_random"]))


def test_planner_only_runs_are_labelled_with_their_planner() -> None:
    from hbrl.results.evaluation import Run, assign_labels
    from hbrl.results.figures import display_name

    def run(method: str, seed: int, planner: str) -> Run:
        return Run(Path(f"/x/{method}-{planner}-{seed}"), method, seed, "complete", 4, 2, None, [],
                   fields={"explore.planner": planner})

    runs = [run("lgcp", 0, "pathmi_service"), run("lgcp", 1, "pathmi_service"),
            run("hbrl", 0, "pathmi")]
    assign_labels(runs)
    assert [r.label for r in runs] == ["lgcp [planner=pathmi_service]"] * 2 + ["hbrl"]
    assert display_name(runs[0].label) == "Pure LGCP (pathmi_service)"
    plain = [run("lgcp", 0, "pathmi")]
    assign_labels(plain)
    assert plain[0].label == "lgcp" and display_name("lgcp") == "Pure LGCP (PathMI)"
    grid = [run("lgcp", 0, "ucb"), run("lgcp", 0, "random")]  # a planner grid: one label each
    assign_labels(grid)
    assert [display_name(r.label) for r in grid] == ["Pure LGCP (ucb)", "Pure LGCP (random)"]
    assert display_name("lgcp [planner=ucb, T=100]") == "Pure LGCP (ucb) [T=100]"


def _export(folder: Path, name: str, rewards: list[float], explore: int = 0) -> None:
    rows = [{"episode": k + 1, "phase": "explore" if k < explore else "train", "reward": r,
             "reward_mean": r / 50, "service": 1.0, "explore": 1.0, "overlap": 0.0,
             "travel": 1.0, "mean_var": 0.5, "belief_corr": 0.5, "coverage": 0.5, "wall_s": 0.25}
            for k, r in enumerate(rewards)]
    write_metrics(folder / name, rows)


def test_report_targets_each_run_at_its_grid_point(tmp_path: Path) -> None:
    """``episodes_to_sac_final`` of each run is measured against the pure-SAC run of its own
    grid point and seed (``p_loss=0.4`` against SAC at ``p_loss=0.4``), as the sweep does."""
    folder = tmp_path / "export"
    folder.mkdir()
    for s in (0, 1):
        _export(folder, f"sac-p_loss=0.0-seed{s}.csv", [10.0, 20.0, 30.0, 40.0])  # final 25
        _export(folder, f"sac-p_loss=0.4-seed{s}.csv", [5.0, 5.0, 5.0, 5.0])  # final 5
        _export(folder, f"hbrl-p_loss=0.0-seed{s}.csv", [0.0, 6.0, 26.0, 10.0], explore=1)
        _export(folder, f"hbrl-p_loss=0.4-seed{s}.csv", [0.0, 6.0, 26.0, 10.0], explore=1)
    summary = evaluate([folder], episodes=0, reference_episodes=0)
    runs = {(r["label"], r["seed"]): r["metrics"] for r in summary["runs"]}
    for s in (0, 1):
        assert runs[("hbrl [p_loss=0.0]", s)]["sac_target"] == 25.0
        assert runs[("hbrl [p_loss=0.0]", s)]["episodes_to_sac_final"] == 3  # 26 >= 25
        assert runs[("hbrl [p_loss=0.4]", s)]["sac_target"] == 5.0
        assert runs[("hbrl [p_loss=0.4]", s)]["episodes_to_sac_final"] == 2  # 6 >= 5
        assert runs[("sac [p_loss=0.4]", s)]["episodes_to_sac_final"] == 1
    groups = {g["label"]: g["metrics"] for g in summary["groups"]}
    assert groups["hbrl [p_loss=0.4]"]["episodes_to_sac_final"]["mean"] == 2.0
    assert groups["hbrl [p_loss=0.4]"]["episodes_to_sac_final"]["reached"] == "2/2"
    assert "final_eval_return" not in groups["hbrl [p_loss=0.4]"]  # no evaluation rows


def test_report_pairs_with_the_per_pair_sac_target(tmp_path: Path) -> None:
    """The report's paired comparison is the sweep's: each run of a pair against the SAC run of
    its seed cut as the pair is (at equal SAC episodes SAC's first 2 episodes, final 15)."""
    from hbrl.results.comparison import group_rows
    from hbrl.results.runs import assign_labels, load_runs

    folder = tmp_path / "export"
    folder.mkdir()
    _export(folder, "sac-seed0.csv", [10.0, 20.0, 30.0, 40.0])
    _export(folder, "hbrl-seed0.csv", [0.0, 0.0, 16.0, 26.0], explore=2)
    runs = load_runs([folder])
    assign_labels(runs)
    groups = {"hbrl": [r for r in runs if r.method == "hbrl"],
              "sac": [r for r in runs if r.method == "sac"]}
    (total,) = group_rows(groups, "sac", "episodes_to_sac_final", "total")
    (sac,) = group_rows(groups, "sac", "episodes_to_sac_final", "sac")
    # total: SAC's final 25 is reached by HBRL at episode 4 and by SAC at 3
    assert (total["diff"], total["baseline_mean"]) == (1.0, 3.0)
    # sac: SAC keeps 10, 20 (final 15): HBRL reaches it at episode 3, SAC at 2
    assert (sac["diff"], sac["baseline_mean"]) == (1.0, 2.0)
    summary = evaluate([folder], episodes=0, reference_episodes=0, align="sac")
    assert summary["paired"][0]["baseline_mean"] == pytest.approx(15.0)  # final reward, cut


def test_report_shows_the_evaluation_during_training(tmp_path: Path) -> None:
    """Runs with evaluation rows get ``final_eval_return`` and ``final_actor_return`` in the
    Training table, and ``eval_episodes_to_baseline_final`` against the baseline group's run of
    the same seed; the definitions say what they are."""
    from hbrl.storage.io import write_eval

    folder = tmp_path / "export"
    folder.mkdir()
    for s, top in ((0, 100.0), (1, 200.0)):
        _export(folder, f"sac-seed{s}.csv", [10.0, 20.0, 30.0, 40.0])
        _export(folder, f"hbrl-seed{s}.csv", [0.0, 0.0, 16.0, 26.0], explore=2)
        write_eval(folder / f"sac-seed{s}.eval.csv", [
            {"episode": ep, "policy": "actor", "scenario": 0, "reward": r}
            for ep, r in ((2, top / 2), (4, top))])
        write_eval(folder / f"hbrl-seed{s}.eval.csv", [
            {"episode": ep, "policy": pol, "scenario": 0, "reward": r}
            for ep, pol, r in ((2, "planner", 0.96 * top), (4, "actor", top / 4),
                               (4, "actor+planner", 1.5 * top))])
    out = tmp_path / "report"
    summary = evaluate([folder], out=out, episodes=0, reference_episodes=0, report=True)
    runs = {(r["method"], r["seed"]): r["metrics"] for r in summary["runs"]}
    assert runs[("hbrl", 1)]["final_eval_return"] == 300.0  # actor+planner at episode 4
    assert runs[("hbrl", 1)]["final_actor_return"] == 50.0
    # the planner's 96% of SAC's final (episode 2) already reaches 95% of it
    assert runs[("hbrl", 0)]["eval_episodes_to_baseline_final"] == 2
    assert runs[("sac", 0)]["eval_episodes_to_baseline_final"] == 4  # SAC's own: 50 then 100
    md = (out / "report.md").read_text(encoding="utf-8")
    assert "| final eval | final actor | eval ep. to base |" in md
    assert "- **eval ep. to base**: first evaluation point" in md
    hbrl_row = next(line for line in md.splitlines() if line.startswith("| HBRL | 2 | 21.0"))
    # final eval (150 + 300) / 2, final actor (25 + 50) / 2, both seeds reach SAC's level at 2
    assert hbrl_row.endswith("| 225.0 ± 953.0 | 37.5 ± 158.8 | 2.0 ± 0.0 [2/2] |")
