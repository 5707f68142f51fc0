"""`hbrl.machine`: the record of the machine a run ran on, in ``run.json``, across a resume on
another machine, through a sweep's export and import, and in ``hbrl info``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

import hbrl.training
from conftest import Stop, tuned
from hbrl import _core
from hbrl.config import Config
from hbrl.machine import cpu_model, machine_info
from hbrl.training import TrainInterrupted, train


def test_cpu_model_reads_the_first_model_name(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n\n"
                    "processor\t: 1\nmodel name\t: other\n")
    assert cpu_model(info) == "AMD EPYC 7B13"
    info.write_text("processor\t: 0\nmodel name\t:   \n")  # empty: the platform's name instead
    assert cpu_model(info) not in ("", "other")
    assert cpu_model(tmp_path / "missing") != ""


def test_machine_info_names_both_instruction_sets() -> None:
    m = machine_info()
    assert set(m) == {"cpu", "core_isa", "torch", "torch_cpu"}
    assert m["core_isa"] == _core.simd_level() and m["core_isa"] in _core.simd_levels()
    assert m["torch"] == torch.__version__
    assert m["torch_cpu"] == torch.backends.cpu.get_cpu_capability()
    assert json.loads(json.dumps(m)) == m  # fit for run.json


def test_hbrl_info_prints_the_machine() -> None:
    r = subprocess.run([sys.executable, "-m", "hbrl.cli", "info"], capture_output=True, text=True,
                       timeout=120, env={**os.environ, "COLUMNS": "200"})
    assert r.returncode == 0, r.stderr
    m = machine_info()
    lines = r.stdout.splitlines()
    assert f"cpu: {m['cpu']}" in lines
    assert any(x.startswith(f"core: Rust core, instruction set {m['core_isa']} ") for x in lines)
    assert any(x.startswith(f"torch: {m['torch']}, CPU kernels {m['torch_cpu']} ") for x in lines)


def test_run_json_lists_each_machine_a_run_ran_on(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = Config.preset("small").override({"train": {"K": 3, "checkpoint_every": 1}})
    out = tmp_path / "run"
    with pytest.raises(TrainInterrupted):
        train(tuned(cfg, method="lgcp"), out, seed=2, on_episode=Stop(2))
    here = machine_info()
    assert json.loads((out / "run.json").read_text())["machines"] == [here]
    other = {**here, "cpu": "AMD EPYC 7B13", "core_isa": "avx2", "torch_cpu": "AVX2"}
    monkeypatch.setattr(hbrl.training, "machine_info", lambda: other)
    train(tuned(cfg, method="lgcp"), out, resume=True)  # resumed elsewhere: the second machine is added
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "complete" and info["machines"] == [here, other]
    train(tuned(cfg, method="lgcp"), out, resume=True)  # nothing left to run: the record is unchanged
    assert json.loads((out / "run.json").read_text())["machines"] == [here, other]
    monkeypatch.setattr(hbrl.training, "machine_info", lambda: here)
    with pytest.raises(TrainInterrupted):
        train(tuned(cfg, method="lgcp"), tmp_path / "r2", seed=2, on_episode=Stop(2))
    train(tuned(cfg, method="lgcp"), tmp_path / "r2", resume=True)  # the same machine is listed once
    assert json.loads((tmp_path / "r2" / "run.json").read_text())["machines"] == [here]


def test_a_sac_run_resumed_on_another_machine_says_so(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = Config.preset("small").override({"train": {"K": 3, "checkpoint_every": 1}})
    for name, other in (("same", False), ("moved", True)):
        out = tmp_path / name
        with pytest.raises(TrainInterrupted):
            train(tuned(cfg, method="sac"), out, seed=1, on_episode=Stop(2))
        here = machine_info()
        elsewhere = {**here, "cpu": "AMD EPYC 7B13", "torch_cpu": "AVX2"}
        monkeypatch.setattr(hbrl.training, "machine_info", lambda e=elsewhere if other else here: e)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            train(tuned(cfg, method="sac"), out, resume=True)
        said = [str(w.message) for w in seen if "resumed on another machine" in str(w.message)]
        assert said == ([f"{out}: resumed on another machine (AMD EPYC 7B13, torch AVX2) than it "
                         f"last ran on ({here['cpu']}, torch {here['torch_cpu']}): it continues "
                         f"correctly, not bit-identically (docs/training.md, "
                         f"\"Reproducibility\")"] if other else [])
        monkeypatch.undo()


def test_an_export_made_before_the_record_imports_and_exports_without_it(
        tmp_path: Path) -> None:
    from hbrl.sweep import export, import_exported, load_experiment, run_sweep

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
