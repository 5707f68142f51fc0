"""Running a sweep's runs on this machine: one process per run, claims, and faults.

`run_local` keeps up to ``workers`` runs going, each in a fresh interpreter (``spawn``: no
inherited torch or rayon thread state). It is built for faults:

* **A worker killed** (SIGKILL, or the kernel's out-of-memory killer) takes only its own run down:
  that run is marked failed (``error.txt`` says which signal) and the others go on. A process pool
  would break as a whole here, which is why each run has its own process.
* **Two sweeps on one folder** never run a run twice: before a run starts, its sweep process takes
  an exclusive claim of the run folder (`claim_run`: an ``flock`` on ``<run>/.claim``). A run
  claimed by another process is skipped with the status ``claimed``, and one that another process
  finished after this one listed it is skipped with the status ``skipped``. The kernel drops the lock when
  its holder exits, however it exits, so a claim never outlives a dead sweep.
* **Ctrl-C** reaches the workers too (same process group); each checkpoints its run and reports
  ``interrupted``; `run_local` waits for them, then raises `KeyboardInterrupt`. A worker takes
  SIGINT only while its run runs (`_child`): one that arrives while the worker's interpreter
  starts is held until the run begins (and interrupts it there), one that arrives after the run
  has reported is ignored, so no Ctrl-C prints a traceback from a worker's start or exit.
* **SIGTERM** (``kill <pid>``, a batch scheduler's time limit) to the sweep process is sent on to
  the running workers, which stop as after Ctrl-C; a worker takes the first of either signal
  and ignores later ones, so a signal sent twice (to the group and by the parent) cannot break
  the checkpoint the first one started (`hbrl.runtime.interrupts`).
* **A deadline** (``deadline``, a `time.time` value, with ``estimate(spec)``, the seconds a run
  is expected to take, or None when unknown): a run whose estimate would end after the deadline
  is not started (the next one in the queue that fits is), and is reported ``deferred``; at the
  deadline the running workers get SIGINT, checkpoint and report ``interrupted`` (a worker that
  was still starting up and dies of it counts as interrupted too: nothing of its run is lost),
  and `run_local` returns normally. This holds for a sweep started in the background, whose shell
  made it ignore SIGINT: the workers take SIGINT all the same.
"""

from __future__ import annotations

import contextlib
import fcntl
import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from hbrl.runtime import interrupts
from hbrl.storage.rundir import RunDir

__all__ = ["Claim", "claim_run", "relay_warnings", "run_local"]

CLAIM_FILE = ".claim"
INTERRUPT_GRACE_S = 120.0  #: how long Ctrl-C waits for workers to checkpoint


class Claim:
    """An exclusive claim of a run folder by this process; `release` (or exit) gives it up."""

    def __init__(self, fd: int, path: Path) -> None:
        self._fd: int | None = fd
        self.path = path

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def claim_run(run_dir: Path) -> Claim | None:
    """Claim ``run_dir`` for this process, or ``None`` when another process holds it."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / CLAIM_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return Claim(fd, path)


RunFn = Callable[[Any, str, int], dict[str, Any]]


_STOP = {signal.SIGINT, signal.SIGTERM}  #: what stops a run: Ctrl-C, the deadline, SIGTERM


def _child(conn: Connection, fn: RunFn, spec: Any, run_dir: str, threads: int) -> None:
    """Worker body: run one spec and send its result dict back.

    The process starts with SIGINT and SIGTERM blocked (`_start`), so a Ctrl-C while the
    interpreter starts up stays pending; it is delivered when the run begins, inside the
    ``try``, and the run is reported ``interrupted`` instead of the start-up printing a
    traceback. Once the run is over both are blocked again: there is nothing left to stop, and
    the exit must not break.

    The worker raises `KeyboardInterrupt` on the first of them whatever it inherited: a sweep
    started as a background job (``nohup hbrl sweep ... &``) starts with SIGINT ignored, and its
    workers with it, yet the deadline's SIGINT must still make them checkpoint."""
    name = getattr(spec, "name", run_dir)
    interrupts.take_once_in_worker()  # both still blocked: nothing arrives yet
    try:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP)
        result = fn(spec, run_dir, threads)
    except KeyboardInterrupt:
        result = {"name": name, "status": "interrupted", "error": ""}
    except Exception as exc:  # everything else is reported to the parent and kept on disk
        with contextlib.suppress(OSError):
            RunDir(run_dir).write_error(traceback.format_exc())
        result = {"name": name, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
    signal.pthread_sigmask(signal.SIG_BLOCK, _STOP)
    with contextlib.suppress(OSError, BrokenPipeError):
        conn.send(result)
    conn.close()


def _start(proc: Any) -> None:
    """``proc.start()`` with SIGINT and SIGTERM blocked in this thread, so the new process
    inherits them blocked (the mask survives fork and exec) and `_child` decides when they
    arrive.

    multiprocessing's resource tracker is started first: starting it inside ``proc.start()``
    would unblock SIGINT in this thread (it blocks and unblocks SIGINT around its own start)
    before the worker is spawned."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP)
    try:
        proc.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def relay_warnings(result: dict[str, Any]) -> None:
    """Show here the warnings a run gave in its worker (``result["warnings"]``: a resume on
    another machine, a skipped checkpoint), each as a `UserWarning` whatever the filters here
    would make of it: they are the run's report, not this process's."""
    import warnings

    for text in result.pop("warnings", None) or []:
        with warnings.catch_warnings():
            warnings.simplefilter("always", UserWarning)
            warnings.warn(text, UserWarning, stacklevel=2)


def _killed(name: str, exitcode: int | None, run_dir: Path) -> dict[str, Any]:
    """The result of a worker that died without reporting (a signal or a hard exit)."""
    if exitcode is not None and exitcode < 0:
        sig = signal.Signals(-exitcode).name
        why = f"worker killed by {sig}" + (" (out of memory?)" if sig == "SIGKILL" else "")
    else:
        why = f"worker exited with code {exitcode} without a result"
    RunDir(run_dir).write_error(why + "\n")
    return {"name": name, "status": "failed", "error": why}


@contextlib.contextmanager
def _claims() -> Iterator[dict[str, Claim]]:
    held: dict[str, Claim] = {}
    try:
        yield held
    finally:
        for c in held.values():
            c.release()


def run_local(specs: Sequence[Any], root: Path, workers: int, threads: int, fn: RunFn,
              on_done: Callable[[dict[str, Any]], None], *, deadline: float | None = None,
              estimate: Callable[[Any], float | None] | None = None) -> None:
    """Run ``fn(spec, str(root / spec.name), threads)`` for every spec, ``workers`` at a time,
    each in its own process; ``on_done(result)`` for each, also for runs skipped as ``claimed``,
    for workers that died (``failed``) and, with a ``deadline``, for runs not started
    (``deferred``)."""
    ctx = mp.get_context("spawn")
    queue = list(specs)
    running: dict[Any, tuple[Any, Any, Connection, Path]] = {}  # sentinel -> (spec, proc, conn, dir)
    stopped: set[str] = set()  # runs whose worker got SIGINT (the deadline's or Ctrl-C)

    def fits(spec: Any) -> bool:
        if deadline is None:
            return True
        now = time.time()
        est = estimate(spec) if estimate is not None else None
        return now < deadline and (est is None or now + est <= deadline)

    with _claims() as held, interrupts.forward_sigterm(
            lambda: [proc.pid for _, proc, _, _ in running.values() if proc.pid]):
        try:
            while queue or running:
                while queue and len(running) < max(workers, 1):
                    spec = next((s for s in queue if fits(s)), None)
                    if spec is None:
                        break
                    queue.remove(spec)
                    run_dir = Path(root) / spec.name
                    claim = claim_run(run_dir)
                    if claim is None:
                        on_done({"name": spec.name, "status": "claimed",
                                 "error": "another sweep process is running it"})
                        continue
                    if RunDir(run_dir).status() == "complete":  # finished by another sweep
                        claim.release()                         # since this one listed it
                        on_done({"name": spec.name, "status": "skipped", "error": ""})
                        continue
                    held[spec.name] = claim
                    parent, child = ctx.Pipe(duplex=False)
                    proc = ctx.Process(target=_child, args=(child, fn, spec, str(run_dir), threads))
                    _start(proc)
                    child.close()
                    running[proc.sentinel] = (spec, proc, parent, run_dir)
                if not running:
                    break  # what is left does not fit before the deadline
                if deadline is None:
                    _collect(running, held, on_done, block=True)
                    continue
                left = deadline - time.time()
                if left > 0:
                    _collect(running, held, on_done, block=True, timeout=left)
                else:
                    for spec, proc, _, _ in running.values():
                        stopped.add(spec.name)
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(proc.pid, signal.SIGINT)
                    _drain(running, held, on_done, stopped)
                    break
        except KeyboardInterrupt:  # the workers got Ctrl-C too (same group), or the SIGTERM sent on
            stopped.update(spec.name for spec, _, _, _ in running.values())
            _drain(running, held, on_done, stopped)
            raise
    for spec in queue:
        on_done({"name": spec.name, "status": "deferred",
                 "error": "would not finish before the deadline"})


def _collect(running: dict[Any, tuple[Any, Any, Connection, Path]], held: dict[str, Claim],
             on_done: Callable[[dict[str, Any]], None], block: bool, timeout: float | None = None,
             stopped: frozenset[str] | set[str] = frozenset()) -> None:
    """Reap the workers that have finished (waiting for one if ``block``, at most ``timeout``
    seconds). A worker in ``stopped`` (sent SIGINT) that dies without a result was interrupted,
    not failed."""
    if not running:
        return
    ready = wait(list(running), timeout=None if block and timeout is None else (timeout or 0))
    for sentinel in ready:
        spec, proc, conn, run_dir = running.pop(sentinel)
        result: dict[str, Any] | None = None
        with contextlib.suppress(EOFError, OSError):
            if conn.poll():
                result = conn.recv()
        conn.close()
        proc.join()
        if result is None and spec.name in stopped:
            result = {"name": spec.name, "status": "interrupted", "error": ""}
        elif result is None:
            result = _killed(spec.name, proc.exitcode, run_dir)
        claim = held.pop(spec.name, None)
        if claim is not None:
            claim.release()
        relay_warnings(result)
        on_done(result)


def _drain(running: dict[Any, tuple[Any, Any, Connection, Path]], held: dict[str, Claim],
           on_done: Callable[[dict[str, Any]], None], stopped: set[str]) -> None:
    """After Ctrl-C or the deadline's SIGINT: let the workers checkpoint and report, then stop
    the ones that hang."""
    grace_end = time.monotonic() + INTERRUPT_GRACE_S
    while running and time.monotonic() < grace_end:
        with contextlib.suppress(KeyboardInterrupt):
            _collect(running, held, on_done, block=True, timeout=1.0, stopped=stopped)
    for spec, proc, conn, _ in list(running.values()):
        proc.kill()
        proc.join()
        conn.close()
        on_done({"name": spec.name, "status": "interrupted", "error": ""})
    running.clear()
