"""`hbrl sweep --ray` under faults: SIGTERM checkpoints the runs as on the local pool, and a
Ray worker that dies fails only its own run. Each test starts a local Ray instance of 1 or 2
CPUs in a sweep process of its own and waits for events (a run's files in its worker's
temporary folder), never for a time."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from hbrl.storage.io import read_metrics
from hbrl.sweeps.sweep import load_experiment, run_status

pytest.importorskip("ray", reason="ray is installed by the dev extra")
pytestmark = pytest.mark.slow

TIMEOUT_S = 900.0  #: how long a test waits for an event before it fails, saying which


def wait_for(what: str, ready: Callable[[], bool], proc: subprocess.Popen[str]) -> None:
    """Wait until ``ready()``; fail naming ``what`` (with the sweep's output) if the sweep ends
    first or ``TIMEOUT_S`` passes."""
    end = time.monotonic() + TIMEOUT_S
    while not ready():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the sweep ended (exit {proc.returncode}) before {what}:\n{out}\n{err}")
        if time.monotonic() > end:
            proc.kill()
            pytest.fail(f"no {what} within {TIMEOUT_S:.0f} s")
        time.sleep(0.2)


def worker_folders(name: str, before: set[Path] | frozenset[Path] = frozenset()) -> list[Path]:
    """The temporary folders of the Ray tasks running run ``name`` (`hbrl.sweeps.run.execute_run`
    names them ``hbrl-<run>-<pid>-*``), less those in ``before`` (a killed worker leaves its
    folder behind: an earlier session's must not be taken for this one's)."""
    return sorted(set(Path(tempfile.gettempdir()).glob(f"hbrl-{name}-*")) - set(before))


def rows_in_worker(name: str, before: set[Path]) -> int:
    for folder in worker_folders(name, before):
        try:
            return len(read_metrics(folder / "metrics.csv"))
        except (OSError, ValueError):
            continue
    return 0


@contextlib.contextmanager
def sweep(f: Path, out: Path, *extra: str) -> Iterator[subprocess.Popen[str]]:
    """The sweep as a process of its own; stopped (SIGTERM: Ray goes down with it) if the test
    ends before it does."""
    proc = subprocess.Popen([sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out", str(out),
                             "--no-report", "--eval-episodes", "0", "--reference-episodes", "0",
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.communicate(timeout=TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()


def _experiment(tmp_path: Path) -> Path:
    """A one-run sweep of a small SAC run with checkpoints, long enough to be stopped."""
    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["sac"]\nseeds = 1\nepisodes = 6\n'
                 "[base]\nenv = { T = 25 }\ntrain = { checkpoint_every = 100, learning_starts = "
                 "10, hidden = [32, 32], batch_size = 32 }\n")
    return f


def test_sigterm_to_a_ray_sweep_checkpoints_its_runs(tmp_path: Path) -> None:
    """SIGTERM to the sweep (a scheduler's time limit) cancels its Ray tasks: the run stops as
    on Ctrl-C, its checkpoint comes back to the sweep's folder, the sweep exits 143, and the
    same sweep run again finishes it with every episode once."""
    f = _experiment(tmp_path)
    (spec,) = load_experiment(f).runs()
    out = tmp_path / "o"
    before = set(worker_folders(spec.name))
    with sweep(f, out, "--ray", "--workers", "1") as proc:
        wait_for("two finished episodes in the Ray task",
                 lambda: rows_in_worker(spec.name, before) >= 2, proc)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 143, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr, stderr
    run = out / "runs" / spec.name
    assert json.loads((run / "run.json").read_text())["status"] == "interrupted"
    assert run_status(run) == "partial" and not (run / "error.txt").exists()
    done = len(read_metrics(run / "metrics.csv"))
    assert 2 <= done < 6
    assert list((run / "checkpoints").glob("step*.pt"))  # only the interrupt wrote one
    assert worker_folders(spec.name, before) == []  # the task's folder is gone with it
    with sweep(f, out, "--ray", "--workers", "1") as again:
        _, stderr = again.communicate(timeout=TIMEOUT_S)
    assert again.returncode == 0, stderr
    assert [r["episode"] for r in read_metrics(run / "metrics.csv")] == [1, 2, 3, 4, 5, 6]
    assert run_status(run) == "complete"


def test_a_killed_ray_worker_fails_only_its_run(tmp_path: Path) -> None:
    """SIGKILL to the worker process of one run (the out-of-memory killer, say): that run is
    failed, with error.txt saying so; the other run, on the other CPU, finishes; the sweep
    reports the failure and exits 1."""
    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 1\n'
                 '[base]\nenv = { T = 25 }\n[grid]\n"train.K" = [5000, 8]\n')
    long, short = sorted(load_experiment(f).runs(), key=lambda s: -s.config.train.K)
    out = tmp_path / "o"
    before = set(worker_folders(long.name))
    with sweep(f, out, "--ray", "--workers", "2") as proc:
        wait_for("the long run's first episodes", lambda: rows_in_worker(long.name, before) >= 1,
                 proc)
        (folder,) = worker_folders(long.name, before)
        pid = int(folder.name[len(f"hbrl-{long.name}-"):].split("-")[0])
        try:
            os.kill(pid, signal.SIGKILL)
            _, stderr = proc.communicate(timeout=TIMEOUT_S)
        finally:
            shutil.rmtree(folder, ignore_errors=True)  # the killed worker could not remove it
    assert proc.returncode == 1, stderr
    assert f"run {long.name} failed: Ray worker died" in stderr, stderr
    assert run_status(out / "runs" / long.name) == "failed"
    assert "Ray worker died" in (out / "runs" / long.name / "error.txt").read_text()
    assert run_status(out / "runs" / short.name) == "complete"
    assert len(read_metrics(out / "runs" / short.name / "metrics.csv")) == 8


def test_sigterm_to_a_ray_worker_checkpoints_its_run(tmp_path: Path) -> None:
    """SIGTERM to the Ray worker process itself (a scheduler that signals every process of the
    job): the task takes it as the local workers do, checkpoints and reports ``interrupted``,
    its files come back, the sweep ends without a failure, and the next sweep finishes the run
    with every episode once."""
    f = _experiment(tmp_path)
    (spec,) = load_experiment(f).runs()
    out = tmp_path / "o"
    before = set(worker_folders(spec.name))
    with sweep(f, out, "--ray", "--workers", "1") as proc:
        wait_for("two finished episodes in the Ray task",
                 lambda: rows_in_worker(spec.name, before) >= 2, proc)
        (folder,) = worker_folders(spec.name, before)
        os.kill(int(folder.name[len(f"hbrl-{spec.name}-"):].split("-")[0]), signal.SIGTERM)
        _, stderr = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr and "failed" not in stderr, stderr
    run = out / "runs" / spec.name
    assert json.loads((run / "run.json").read_text())["status"] == "interrupted"
    assert run_status(run) == "partial" and not (run / "error.txt").exists()
    assert 2 <= len(read_metrics(run / "metrics.csv")) < 6
    assert list((run / "checkpoints").glob("step*.pt"))  # only the signal wrote one
    assert not folder.exists()  # the task cleaned up after itself
    with sweep(f, out, "--ray", "--workers", "1") as again:
        _, stderr = again.communicate(timeout=TIMEOUT_S)
    assert again.returncode == 0, stderr
    assert [r["episode"] for r in read_metrics(run / "metrics.csv")] == [1, 2, 3, 4, 5, 6]
    assert run_status(run) == "complete"
