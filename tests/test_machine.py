"""`hbrl.runtime.machine`: the record of the machine a run ran on, in ``run.json``, across a resume on
another machine, through a sweep's export and import, and in ``hbrl info``."""

from __future__ import annotations

import importlib.metadata
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import pytest

import hbrl.training.run
from conftest import Stop, tuned
from hbrl import _core
from hbrl.config import Config
from hbrl.runtime.machine import cpu_model, machine_info
from hbrl.training.run import TrainInterrupted, train


def test_cpu_model_reads_the_first_model_name(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n\n"
                    "processor\t: 1\nmodel name\t: other\n")
    assert cpu_model(info) == "AMD EPYC 7B13"
    info.write_text("processor\t: 0\nmodel name\t:   \n")  # empty: the platform's name instead
    assert cpu_model(info) not in ("", "other")
    assert cpu_model(tmp_path / "missing") != ""


def _cpu_flags() -> set[str]:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def _machine_in_a_process(**env: str) -> dict[str, str]:
    code = "import json; from hbrl.runtime.machine import machine_info; print(json.dumps(machine_info()))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900,
                       env={**os.environ, **env})
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.slow
def test_machine_info_names_both_instruction_sets() -> None:
    """The record says what the CPU and the environment decide: the core's level is the widest
    of its build's levels that the CPU's flags allow (``/proc/cpuinfo``), and both levels follow
    the variables that force them (``HBRL_SIMD`` for the core, ``ATEN_CPU_CAPABILITY`` for
    torch's kernels)."""
    m = machine_info()
    assert set(m) == {"cpu", "core_isa", "torch", "torch_cpu"}
    assert json.loads(json.dumps(m)) == m  # fit for run.json
    flags = _cpu_flags()
    if flags:
        # the CPU's widest level among those the core was built with (this build's list)
        has = {"sse2": "sse2" in flags, "avx2": "avx2" in flags, "avx512": "avx512f" in flags}
        widest = [lv for lv in ("sse2", "avx2", "avx512")
                  if has[lv] and lv in _core.simd_levels()][-1]
        assert m["core_isa"] == widest, (m, sorted(f for f in flags if f.startswith("avx")))
        names = [line.split(":", 1)[1].strip() for line in
                 Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("model name")]
        assert not names or m["cpu"] == names[0]
    forced = _machine_in_a_process(HBRL_SIMD="sse2", ATEN_CPU_CAPABILITY="default")
    assert (forced["core_isa"], forced["torch_cpu"]) == ("sse2", "DEFAULT"), forced
    if "avx2" in flags:
        forced = _machine_in_a_process(ATEN_CPU_CAPABILITY="avx2")
        assert forced["torch_cpu"] == "AVX2", forced
    # the installed distribution's version (its metadata), without the build tag torch adds
    assert m["torch"].split("+")[0] == importlib.metadata.version("torch").split("+")[0]


@pytest.mark.slow
def test_hbrl_info_prints_the_machine() -> None:
    r = subprocess.run([sys.executable, "-m", "hbrl.cli", "info"], capture_output=True, text=True,
                       timeout=900, env={**os.environ, "COLUMNS": "200"})
    assert r.returncode == 0, r.stderr
    m = machine_info()
    lines = r.stdout.splitlines()
    assert f"cpu: {m['cpu']}" in lines
    assert any(x.startswith(f"core: Rust core, instruction set {m['core_isa']} ") for x in lines)
    assert any(x.startswith(f"torch: {m['torch']}, CPU kernels {m['torch_cpu']} ") for x in lines)


@pytest.mark.slow
def test_run_json_lists_each_machine_a_run_ran_on(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = Config.preset("small").override({"train": {"K": 3, "checkpoint_every": 1}})
    out = tmp_path / "run"
    with pytest.raises(TrainInterrupted):
        train(tuned(cfg, method="lgcp"), out, seed=2, on_episode=Stop(2))
    here = machine_info()
    assert json.loads((out / "run.json").read_text())["machines"] == [here]
    other = {**here, "cpu": "AMD EPYC 7B13", "core_isa": "avx2", "torch_cpu": "AVX2"}
    monkeypatch.setattr(hbrl.training.run, "machine_info", lambda: other)
    train(tuned(cfg, method="lgcp"), out, resume=True)  # resumed elsewhere: the second machine is added
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "complete" and info["machines"] == [here, other]
    train(tuned(cfg, method="lgcp"), out, resume=True)  # nothing left to run: the record is unchanged
    assert json.loads((out / "run.json").read_text())["machines"] == [here, other]
    monkeypatch.setattr(hbrl.training.run, "machine_info", lambda: here)
    with pytest.raises(TrainInterrupted):
        train(tuned(cfg, method="lgcp"), tmp_path / "r2", seed=2, on_episode=Stop(2))
    train(tuned(cfg, method="lgcp"), tmp_path / "r2", resume=True)  # the same machine is listed once
    assert json.loads((tmp_path / "r2" / "run.json").read_text())["machines"] == [here]


@pytest.mark.slow
def test_a_sac_run_resumed_on_another_machine_says_so(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = Config.preset("small").override({"train": {"K": 3, "checkpoint_every": 1}})
    for name, other in (("same", False), ("moved", True)):
        out = tmp_path / name
        with pytest.raises(TrainInterrupted):
            train(tuned(cfg, method="sac"), out, seed=1, on_episode=Stop(2))
        here = machine_info()
        elsewhere = {**here, "cpu": "AMD EPYC 7B13", "torch_cpu": "AVX2"}
        monkeypatch.setattr(hbrl.training.run, "machine_info", lambda e=elsewhere if other else here: e)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            train(tuned(cfg, method="sac"), out, resume=True)
        said = [str(w.message) for w in seen if "resumed on another machine" in str(w.message)]
        assert said == ([f"{out}: resumed on another machine (AMD EPYC 7B13, torch AVX2) than it "
                         f"last ran on ({here['cpu']}, torch {here['torch_cpu']}): it continues "
                         f"correctly, not bit-identically (docs/training.md, "
                         f"\"Reproducibility\")"] if other else [])
        monkeypatch.undo()


@pytest.mark.slow
def test_an_export_made_before_the_record_imports_and_exports_without_it(
        tmp_path: Path) -> None:
    from hbrl.sweeps.sweep import export, import_exported, load_experiment, run_sweep

    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 1\nepisodes = 2\n')
    exp = load_experiment(f)
    run_sweep(exp, tmp_path / "a")
    dest = tmp_path / "export"
    export(exp, tmp_path / "a", dest)
    body = json.loads((dest / "runs.json").read_text())
    del body["runs"]["lgcp-seed0.csv"]["machines"]  # as an older hbrl wrote it
    (dest / "runs.json").write_text(json.dumps(body))
    assert import_exported(exp, tmp_path / "b", dest) == 1
    run = tmp_path / "b" / "runs" / exp.runs()[0].name
    assert "machines" not in json.loads((run / "run.json").read_text())
    export(exp, tmp_path / "b", tmp_path / "again")
    entry = json.loads((tmp_path / "again" / "runs.json").read_text())["runs"]["lgcp-seed0.csv"]
    assert "machines" not in entry and entry["run"] == exp.runs()[0].name


# -- an unfinished run carried to another machine (--export-checkpoints, --import) ----------------

def _interrupt(exp: Any, out: Path, at: int) -> None:
    """Run every run of ``exp`` into ``out/runs`` as a sweep's worker would, and stop each after
    episode ``at`` (Ctrl-C, the deadline's SIGINT or SIGTERM: a checkpoint, ``interrupted``)."""
    from hbrl.storage.rundir import RunDir
    from hbrl.sweeps.run import _spec_record

    for s in exp.runs():
        rd = RunDir(out / "runs" / s.name)
        rd.path.mkdir(parents=True, exist_ok=True)
        rd.write_spec(_spec_record(exp, s))
        with pytest.raises(TrainInterrupted):
            train(s.config.override({"train": {"torch_threads": 1}}), rd.path, seed=s.seed,
                  on_episode=Stop(at))


@pytest.mark.slow
def test_an_interrupted_run_finishes_on_another_machine_from_an_export(tmp_path: Path) -> None:
    """A SAC run stopped after 3 of its 5 episodes on this machine is exported with its
    checkpoint, imported into a fresh folder as if on another machine (the export's record says
    the run ran on another CPU), resumed there by the sweep and finished: episodes 1 to 5 once
    each, the run's record lists both machines, and the sweep warns that the run continued on
    another machine. A later export carries the finished run, not its checkpoint."""
    from hbrl.storage.io import read_metrics
    from hbrl.sweeps.sweep import export, load_experiment

    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["sac"]\nseeds = 1\nepisodes = 5\n'
                 "[base]\nenv = { T = 25 }\ntrain = { checkpoint_every = 1, learning_starts = 10,"
                 " hidden = [32, 32], batch_size = 32 }\n")
    exp = load_experiment(f)
    (spec,) = exp.runs()
    _interrupt(exp, tmp_path / "a", 3)
    plain = export(exp, tmp_path / "a", tmp_path / "plain")
    assert [p.name for p in plain] == ["runs.json"]  # a plain export: metrics only, none yet
    assert "checkpoints" not in json.loads((tmp_path / "plain" / "runs.json").read_text())
    dest = tmp_path / "export"
    export(exp, tmp_path / "a", dest, checkpoints=True)
    body = json.loads((dest / "runs.json").read_text())
    here = machine_info()
    assert body["runs"] == {}
    assert body["checkpoints"] == {"checkpoints/sac-seed0": {
        "run": spec.name, "method": "sac", "seed": 0, "overrides": {}, "episodes": 3,
        "machines": [here]}}
    carried = dest / "checkpoints" / "sac-seed0"
    assert sorted(str(p.relative_to(carried)) for p in carried.rglob("*") if p.is_file()) == [
        "checkpoints/step000000075.pt", "checkpoints/step000000075.replay.npz", "config.toml",
        "eval.csv", "metrics.csv", "run.json"]
    before = read_metrics(carried / "metrics.csv")  # episodes 1 to 3, their wall times too
    assert [x["episode"] for x in before] == [1, 2, 3]
    elsewhere = {**here, "cpu": "AMD EPYC 7B13", "torch_cpu": "AVX2"}
    record = json.loads((carried / "run.json").read_text())
    (carried / "run.json").write_text(json.dumps({**record, "machines": [elsewhere]}))

    b = tmp_path / "b"  # a fresh checkout elsewhere: no runs
    r = subprocess.run([sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out", str(b),
                        "--import", str(dest), "--export", str(dest), "--no-report",
                        "--eval-episodes", "0", "--reference-episodes", "0"],
                       capture_output=True, text=True, timeout=900,
                       env={**os.environ, "COLUMNS": "200"})
    assert r.returncode == 0, r.stderr
    assert "imported 0 finished runs" in r.stdout and "1 unfinished runs" in r.stdout, r.stdout
    warned = [x for x in r.stderr.splitlines() if x.startswith("warning:")]
    assert len(warned) == 1 and "resumed on another machine" in warned[0], r.stderr
    run = b / "runs" / spec.name
    after = read_metrics(run / "metrics.csv")
    assert [x["episode"] for x in after] == [1, 2, 3, 4, 5]
    # continued from the checkpoint: the first three episodes were not run again (wall times)
    assert json.dumps(after[:3]) == json.dumps(before)
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "complete" and info["machines"] == [elsewhere, here]
    body = json.loads((dest / "runs.json").read_text())
    assert "checkpoints" not in body and not (dest / "checkpoints").exists()
    assert body["runs"]["sac-seed0.csv"]["machines"] == [elsewhere, here]
    assert (dest / "sac-seed0.csv").read_bytes() == (run / "metrics.csv").read_bytes()


@pytest.mark.slow
def test_carried_checkpoints_only_move_forward(tmp_path: Path) -> None:
    """An export keeps the furthest checkpoint of a run it carries, and an import replaces a
    run here only with a checkpoint further along; a checkpoint of another config under the
    run's name is refused, naming the file, before anything is written."""
    from hbrl.storage.io import read_metrics
    from hbrl.sweeps.sweep import export, import_checkpoints, load_experiment

    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 1\nepisodes = 6\n'
                 "[base]\nenv = { T = 20 }\ntrain = { checkpoint_every = 1 }\n")
    exp = load_experiment(f)
    (spec,) = exp.runs()
    _interrupt(exp, tmp_path / "far", 4)
    _interrupt(exp, tmp_path / "near", 2)
    dest = tmp_path / "export"
    export(exp, tmp_path / "far", dest, checkpoints=True)
    export(exp, tmp_path / "near", dest, checkpoints=True)  # behind: the export keeps 4
    entry = json.loads((dest / "runs.json").read_text())["checkpoints"]["checkpoints/lgcp-seed0"]
    assert entry["episodes"] == 4
    assert len(read_metrics(dest / "checkpoints" / "lgcp-seed0" / "metrics.csv")) == 4
    assert import_checkpoints(exp, tmp_path / "far", dest) == 0  # as far here: left alone
    assert import_checkpoints(exp, tmp_path / "near", dest) == 1  # behind here: replaced
    near = tmp_path / "near" / "runs" / spec.name
    assert json.loads((near / "checkpoints" / "lgcp.json").read_text())["episodes_done"] == 4
    assert json.loads((near / "run.json").read_text())["status"] == "interrupted"
    assert import_checkpoints(exp, tmp_path / "fresh", dest) == 1
    # the config of another run under this run's name: refused, nothing written
    cfg = dest / "checkpoints" / "lgcp-seed0" / "config.toml"
    cfg.write_text(cfg.read_text().replace("T = 20", "T = 30"))
    from hbrl.storage.io import OutputError

    with pytest.raises(OutputError, match=r"lgcp-seed0/config\.toml: not the config of run "
                                          rf"{spec.name} \(differs in env\.T\)"):
        import_checkpoints(exp, tmp_path / "other", dest)
    assert not (tmp_path / "other" / "runs" / spec.name / "run.json").exists()
