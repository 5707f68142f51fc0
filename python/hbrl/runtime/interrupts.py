"""Stopping a command cleanly: Ctrl-C (SIGINT) and SIGTERM.

Every long command stops the same way on either signal: the code that holds progress catches
`KeyboardInterrupt`, saves what is finished (explore's finished episodes, a training checkpoint,
a sweep's finished runs) and the command exits with ``128 + signal`` (130 after Ctrl-C, 143
after SIGTERM). SIGTERM matters where no terminal is: a sweep started in the background
(``nohup hbrl sweep ... &``, which starts with SIGINT ignored), a batch scheduler that sends
SIGTERM before it kills a job at its time limit, ``kill <pid>``.

`take_sigterm` makes SIGTERM raise `KeyboardInterrupt` in the main thread, as Python's own
handler does for SIGINT, and remembers it, so `exit_code` can tell the two apart. The sweep's
executor forwards a SIGTERM to its workers (`hbrl.runtime.executor`), which take both signals once; on
Ray the sweep cancels its tasks (a `KeyboardInterrupt` in each) and a task takes SIGTERM sent to
its worker directly once as well (`stop_once`).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType

__all__ = ["exit_code", "forward_sigterm", "stop_once", "take_once_in_worker", "take_sigterm"]

_last: dict[str, int] = {}  #: ``"signal"``: the last stop signal a handler here took


def _raise(signum: int, frame: FrameType | None) -> None:
    _last["signal"] = signum
    raise KeyboardInterrupt


def _sigterm_is_ours() -> bool:
    """Whether this code may set SIGTERM's handler: only the main thread can, and a SIGTERM
    ignored when the process started stays ignored, as Python does for SIGINT (whoever started
    the process asked for that)."""
    return (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN)


def take_sigterm() -> None:
    """Make SIGTERM raise `KeyboardInterrupt` (where `_sigterm_is_ours`; else nothing changes)."""
    if _sigterm_is_ours():
        signal.signal(signal.SIGTERM, _raise)


@contextlib.contextmanager
def forward_sigterm(pids: Callable[[], list[int]]) -> Iterator[None]:
    """While inside: a SIGTERM is first sent on to each of ``pids()`` (the running workers, which
    got nothing: a SIGTERM goes to one process, not to its group as Ctrl-C does), then raises
    `KeyboardInterrupt` here. Outside the main thread, or with SIGTERM ignored, nothing changes;
    the handler before is restored on the way out."""
    if not _sigterm_is_ours():
        yield
        return
    old = signal.getsignal(signal.SIGTERM)

    def on_term(signum: int, frame: FrameType | None) -> None:
        for pid in pids():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
        _raise(signum, frame)

    signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def take_once_in_worker() -> None:
    """A sweep worker's handlers: the first SIGINT or SIGTERM raises `KeyboardInterrupt` and
    later ones are ignored, so a second signal (Ctrl-C to the group and the parent's forwarded
    SIGTERM, or a second Ctrl-C) cannot break the checkpoint the first one started. Installed
    whatever the worker inherited: a background sweep's workers start with SIGINT ignored, yet
    the deadline's SIGINT must still reach their runs."""

    def once(signum: int, frame: FrameType | None) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _raise(signum, frame)

    signal.signal(signal.SIGINT, once)
    signal.signal(signal.SIGTERM, once)


@contextlib.contextmanager
def stop_once() -> Iterator[None]:
    """While inside: `take_once_in_worker`'s handlers (the first SIGINT or SIGTERM raises
    `KeyboardInterrupt`, later ones are ignored); the handlers before come back on the way out.
    For a run in a process that outlives it (a Ray worker). Outside the main thread nothing
    changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    take_once_in_worker()
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])


def exit_code() -> int:
    """The exit code of a command stopped by a signal: ``128 + signal``, 130 (SIGINT) when no
    SIGTERM was received."""
    return 128 + _last.get("signal", signal.SIGINT)
