"""The local sweep executor under faults: killed workers, concurrent sweeps, failures."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from hbrl.runtime.executor import claim_run, run_local
from hbrl.storage.rundir import RunDir

HOLD_S = 3600.0  #: how long a run that waits for a signal waits: far beyond any test's end


class FrozenClock:
    """``time`` for `hbrl.runtime.executor` whose ``time()`` stands still: a deadline in the future is
    never reached, whatever the machine's load."""

    def __init__(self) -> None:
        self.now = time.time()

    def time(self) -> float:
        return self.now

    def __getattr__(self, name: str) -> Any:
        return getattr(time, name)


@dataclass(frozen=True)
class Spec:
    name: str
    action: str  # "ok", "kill", "raise", "exit"


def fake_run(spec: Spec, run_dir: str, threads: int) -> dict[str, Any]:
    """A stand-in for a training run: writes a marker, then behaves as ``spec.action`` says."""
    d = Path(run_dir)
    with open(d / "starts.log", "a", encoding="utf-8") as fh:  # one line per start of this run
        fh.write(f"{os.getpid()}\n")
    if spec.action == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if spec.action == "raise":
        raise RuntimeError("boom")
    if spec.action == "exit":
        os._exit(3)
    if spec.action == "slow":
        time.sleep(1.0)
    if spec.action == "sleep":  # until SIGINT: KeyboardInterrupt, reported as interrupted
        try:
            (d / "sleeping").write_text("in its run\n")  # inside the try: a signal from now on
            time.sleep(HOLD_S)                         # is the run's to take
        except KeyboardInterrupt:  # where a real run checkpoints
            (d / "stopped.txt").write_text("checkpointed\n")
            raise
    if spec.action == "die_on_int":  # SIGINT kills it before it can report
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        (d / "sleeping").write_text("in its run\n")
        time.sleep(HOLD_S)
    RunDir(d).write_info({"threads": threads}, "complete")
    return {"name": spec.name, "status": "complete", "error": ""}


def wait_for(what: str, ready: Any, proc: subprocess.Popen[str]) -> None:
    """Wait until ``ready()``; fail naming ``what`` if the process ends first or 900 s pass."""
    end = time.monotonic() + 900.0
    while not ready():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"ended (exit {proc.returncode}) before {what}: {out} {err}")
        if time.monotonic() > end:
            proc.kill()
            pytest.fail(f"no {what} within 900 s")
        time.sleep(0.1)


def _run(specs: list[Spec], root: Path, workers: int = 2, **kw: Any
         ) -> dict[str, dict[str, Any]]:
    results: dict[str, dict[str, Any]] = {}
    run_local(specs, root, workers, 1, fake_run, lambda r: results.setdefault(r["name"], r), **kw)
    return results


@pytest.mark.slow
def test_a_deadline_starts_only_the_runs_that_fit(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The queue's order is kept among the runs that fit; a run whose estimate ends after the
    deadline is deferred and never started; a run with no estimate starts. (The executor's
    clock stands still: the deadline is 120 s ahead however long the runs take here.)"""
    import hbrl.runtime.executor

    clock = FrozenClock()
    monkeypatch.setattr(hbrl.runtime.executor, "time", clock)
    est = {"long": 3600.0, "short1": 0.5, "short2": 0.5, "unknown": None, "later": 3600.0}
    specs = [Spec("long", "ok"), Spec("short1", "ok"), Spec("unknown", "ok"),
             Spec("later", "ok"), Spec("short2", "ok")]
    results = _run(specs, tmp_path, workers=1, deadline=clock.now + 120.0,
                   estimate=lambda s: est[s.name])
    assert {k: v["status"] for k, v in results.items()} == {
        "short1": "complete", "unknown": "complete", "short2": "complete",
        "long": "deferred", "later": "deferred"}
    assert not (tmp_path / "long").exists() and not (tmp_path / "later").exists()
    assert "before the deadline" in results["long"]["error"]


@pytest.mark.slow
def test_a_passed_deadline_starts_nothing(tmp_path: Path) -> None:
    results = _run([Spec("a", "ok"), Spec("b", "ok")], tmp_path, deadline=time.time() - 1.0)
    assert {k: v["status"] for k, v in results.items()} == {"a": "deferred", "b": "deferred"}
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_at_the_deadline_running_workers_are_interrupted(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGINT at the deadline: a run that catches it reports interrupted, one that dies of it
    counts as interrupted as well (no error.txt: it is resumable), and the call returns. The
    deadline falls once both runs are in their work (tests/probes.py), not at a time."""
    import hbrl.runtime.executor
    import probes

    clock = probes.EventClock(lambda: all((tmp_path / n / "sleeping").is_file() for n in "ab"))
    monkeypatch.setattr(hbrl.runtime.executor, "time", clock)
    monkeypatch.setattr(hbrl.runtime.executor, "wait", probes.short_waits)
    results = _run([Spec("a", "sleep"), Spec("b", "die_on_int"), Spec("c", "ok")], tmp_path,
                   workers=2, deadline=time.time() + HOLD_S / 2, estimate=lambda s: None)
    assert clock.fired
    assert {k: v["status"] for k, v in results.items()} == {
        "a": "interrupted", "b": "interrupted", "c": "deferred"}
    for name in "ab":
        assert (tmp_path / name / "starts.log").is_file()  # they did start
        assert not (tmp_path / name / "error.txt").exists()
        assert RunDir(tmp_path / name).status() != "failed"


@pytest.mark.slow
def test_the_deadline_stops_workers_of_a_sweep_started_in_the_background(tmp_path: Path) -> None:
    """A background job of a shell starts with SIGINT ignored (``nohup hbrl sweep ... &``). Its
    workers still take the deadline's SIGINT as KeyboardInterrupt and checkpoint: the run is
    stopped by its own handler within seconds, not killed after the grace period."""
    code = ("import sys, time; sys.path.insert(0, sys.argv[2]);"
            "from pathlib import Path; from test_executor import Spec, fake_run;"
            "import probes; from hbrl.runtime.executor import run_local;"
            "probes.install_deadline_event(lambda: Path(sys.argv[1], 'a', 'sleeping').exists());"
            "res = {};"
            "run_local([Spec('a', 'sleep')], Path(sys.argv[1]), 1, 1, fake_run,"
            " lambda r: res.setdefault(r['name'], r['status']), deadline=time.time() + 1800,"
            " estimate=lambda s: None);"
            "print(res)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path), str(Path(__file__).parent)],
                       capture_output=True, text=True, timeout=900,
                       preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert r.returncode == 0, r.stderr
    assert "'a': 'interrupted'" in r.stdout, r.stdout
    # the worker's own handler checkpointed (the grace period's kill would leave no such file)
    assert (tmp_path / "a" / "stopped.txt").read_text() == "checkpointed\n"
    assert "Traceback" not in r.stderr, r.stderr


@pytest.mark.slow
def test_sigterm_to_the_sweep_process_stops_its_workers(tmp_path: Path) -> None:
    """SIGTERM reaches only the process it is sent to; `run_local` sends it on to the running
    worker, which checkpoints and reports ``interrupted``, then raises KeyboardInterrupt."""
    code = ("import sys, time; sys.path.insert(0, sys.argv[2]);"
            "from pathlib import Path; from test_executor import Spec, fake_run;"
            "from hbrl.runtime.executor import run_local;"
            "res = {};\n"
            "try:\n"
            " run_local([Spec('a', 'sleep'), Spec('b', 'ok')], Path(sys.argv[1]), 1, 1, fake_run,"
            " lambda r: res.setdefault(r['name'], r['status']))\n"
            "except KeyboardInterrupt:\n"
            " print('stopped', res)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path),
                             str(Path(__file__).parent)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    wait_for("the worker in its run", (tmp_path / "a" / "sleeping").is_file, proc)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stderr
    assert "stopped {'a': 'interrupted'}" in stdout, stdout  # b never started
    assert (tmp_path / "a" / "stopped.txt").read_text() == "checkpointed\n"
    assert "Traceback" not in stderr, stderr


@pytest.mark.slow
def test_a_worker_takes_the_first_stop_signal_and_ignores_later_ones() -> None:
    """In a worker the first SIGINT or SIGTERM raises KeyboardInterrupt; later ones (the group's
    Ctrl-C and the parent's forwarded SIGTERM, or a second Ctrl-C) are ignored, so they cannot
    break the checkpoint the first one started."""
    code = ("import os, signal, time; from hbrl.runtime import interrupts;"
            "signal.signal(signal.SIGINT, signal.SIG_IGN);"  # as a background job inherits it
            "interrupts.take_once_in_worker();\n"
            "try:\n"
            " os.kill(os.getpid(), signal.SIGTERM); time.sleep(30)\n"
            "except KeyboardInterrupt:\n"
            " print('first', interrupts.exit_code())\n"
            "os.kill(os.getpid(), signal.SIGINT); os.kill(os.getpid(), signal.SIGTERM);"
            "time.sleep(0.2); print('still here')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["first 143", "still here"], r.stdout


@pytest.mark.slow
def test_a_killed_worker_fails_only_its_own_run(tmp_path: Path) -> None:
    specs = [Spec("a", "ok"), Spec("b", "kill"), Spec("c", "ok"), Spec("d", "exit"),
             Spec("e", "raise"), Spec("f", "ok")]
    results = _run(specs, tmp_path)
    assert {k: v["status"] for k, v in results.items()} == {
        "a": "complete", "b": "failed", "c": "complete", "d": "failed", "e": "failed",
        "f": "complete"}
    assert "SIGKILL" in results["b"]["error"]
    assert RunDir(tmp_path / "b").status() == "failed"
    assert "SIGKILL" in (tmp_path / "b" / "error.txt").read_text()
    assert "code 3" in results["d"]["error"]
    assert "boom" in results["e"]["error"]
    assert RunDir(tmp_path / "e").status() == "failed"
    for name in "acf":
        assert RunDir(tmp_path / name).status() == "complete"
        assert json.loads((tmp_path / name / "run.json").read_text())["threads"] == 1


@pytest.mark.slow
def test_sigint_while_a_worker_starts_or_exits_prints_no_traceback(tmp_path: Path) -> None:
    """A worker starts with SIGINT blocked and blocks it again once its run is over: a SIGINT in
    its start-up (the deadline's, here, a fraction of a second after the start) arrives when the
    run begins and is reported as interrupted; one at its exit (sent right after a short run has
    reported) does nothing. Neither prints a traceback."""
    # the deadline falls on the executor's second look at the clock: the first decides to
    # start the worker, the second comes right after its start, before its interpreter is up
    code = ("import sys, time; sys.path.insert(0, sys.argv[2]);"
            "from pathlib import Path; from test_executor import Spec, fake_run;"
            "import probes; from hbrl.runtime.executor import run_local;"
            "looks = [];"
            "probes.install_deadline_event(lambda: looks.append(1) or len(looks) >= 2);"
            "res = {};"
            "run_local([Spec('a', 'sleep')], Path(sys.argv[1]), 1, 1, fake_run,"
            " lambda r: res.setdefault(r['name'], r['status']), deadline=time.time() + 1800,"
            " estimate=lambda s: None);"
            "run_local([Spec('b', 'ok')], Path(sys.argv[1]), 1, 1, fake_run,"
            " lambda r: res.setdefault(r['name'], r['status']));"
            "print(res)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path), str(Path(__file__).parent)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert "'a': 'interrupted'" in r.stdout and "'b': 'complete'" in r.stdout
    assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr, r.stderr
    assert not (tmp_path / "a" / "starts.log").exists()  # interrupted before its run began


@pytest.mark.slow
def test_a_sigint_at_a_workers_exit_is_ignored(tmp_path: Path) -> None:
    """The race of a Ctrl-C just as a run ends: the worker, its result sent, blocks SIGINT, so a
    SIGINT in its exit path neither kills it nor prints a traceback."""
    import multiprocessing as mp

    from hbrl.runtime import executor

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=executor._child, args=(child, fake_run, Spec("x", "ok"),
                                                    str(tmp_path / "x"), 1))
    (tmp_path / "x").mkdir()
    executor._start(proc)
    child.close()
    assert parent.recv()["status"] == "complete"
    os.kill(proc.pid, signal.SIGINT)  # the run has reported: SIGINT is blocked by now
    proc.join(60)
    assert proc.exitcode == 0


@pytest.mark.slow
def test_a_claimed_run_is_skipped(tmp_path: Path) -> None:
    claim = claim_run(tmp_path / "a")
    assert claim is not None
    assert claim_run(tmp_path / "a") is None  # held: a second claim fails, even in-process
    results = _run([Spec("a", "ok"), Spec("b", "ok")], tmp_path)
    assert results["a"]["status"] == "claimed" and results["b"]["status"] == "complete"
    assert not (tmp_path / "a" / "starts.log").exists()
    claim.release()
    again = claim_run(tmp_path / "a")
    assert again is not None
    again.release()


@pytest.mark.slow
def test_two_sweep_processes_never_run_a_run_twice(tmp_path: Path) -> None:
    names = [f"r{k}" for k in range(6)]
    code = ("import sys; sys.path.insert(0, sys.argv[2]);"
            "from pathlib import Path; from test_executor import Spec, fake_run;"
            "from hbrl.runtime.executor import run_local;"
            "run_local([Spec(n, 'slow') for n in sys.argv[3:]], Path(sys.argv[1]), 2, 1,"
            " fake_run, lambda r: print(r['name'], r['status'], flush=True))")
    here = str(Path(__file__).parent)
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path), here, *names],
                              stdout=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    for n in names:  # each run started exactly once, and finished
        assert len((tmp_path / n / "starts.log").read_text().split()) == 1
        assert RunDir(tmp_path / n).status() == "complete"
    statuses = [line.split()[1] for out in outs for line in out.splitlines()]
    assert statuses.count("complete") == len(names)


@pytest.mark.slow
def test_a_dead_sweep_leaves_no_claim(tmp_path: Path) -> None:
    code = ("import sys, os, time; from pathlib import Path; from hbrl.runtime.executor import claim_run;"
            "c = claim_run(Path(sys.argv[1])); print('held', flush=True); time.sleep(3600)")
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "a")], stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "held"
    assert claim_run(tmp_path / "a") is None
    p.kill()
    p.wait(timeout=900)
    c = claim_run(tmp_path / "a")
    assert c is not None
    c.release()


def test_a_full_disk_during_export_leaves_the_previous_export_whole(
        tmp_path: Path, monkeypatch: Any) -> None:
    from hbrl.storage.io import OutputError
    from hbrl.sweeps import export as sweep

    dest = tmp_path / "export"
    src = tmp_path / "src"
    src.mkdir()
    for k in range(4):
        (src / f"m{k}.csv").write_text(f"episode\n{k}\n")
    first = sweep._replace_folder(dest, [(src / "m0.csv", "a-seed0.csv"),
                                         (src / "m1.csv", "a-seed1.csv")])
    assert [p.name for p in first] == ["a-seed0.csv", "a-seed1.csv"]
    before = {p.name: p.read_bytes() for p in dest.iterdir()}
    real = sweep.atomic_write
    calls = {"n": 0}

    def full_disk(path: Path, data: Any) -> Path:
        calls["n"] += 1
        if calls["n"] == 2:
            raise OutputError(f"{path}: cannot write (No space left on device)")
        return real(path, data)

    monkeypatch.setattr(sweep, "atomic_write", full_disk)
    import pytest

    with pytest.raises(OutputError, match="No space left"):
        sweep._replace_folder(dest, [(src / "m2.csv", "a-seed2.csv"),
                                     (src / "m3.csv", "a-seed0.csv")])
    assert {p.name: p.read_bytes() for p in dest.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export", "src"]  # no temp folder left
    monkeypatch.setattr(sweep, "atomic_write", real)
    sweep._replace_folder(dest, [(src / "m2.csv", "a-seed2.csv"), (src / "m3.csv", "a-seed0.csv")])
    assert sorted(p.name for p in dest.iterdir()) == ["a-seed0.csv", "a-seed1.csv", "a-seed2.csv"]
    assert (dest / "a-seed0.csv").read_text() == "episode\n3\n"  # the new export wins, merged
