"""Test helpers that wait for events, never for times.

A test that must stop a command in the middle of its work (a signal, a sweep's deadline) needs
the command to be in that work when it acts. Waiting a few seconds and hoping fails on a loaded
machine; these helpers make the moment an event instead:

* `EventClock` stands in for the ``time`` module of `hbrl.runtime.executor`: real time until an event
  (a file appears), then a time past any deadline, so ``--deadline`` fires exactly then;
* ``python tests/probes.py [--deadline-when GLOB] [--print-episodes] [--hold-runs-after K]
  -- ARGS`` runs ``hbrl ARGS`` with them: the sweep's deadline reached once a file matching
  ``GLOB`` holds a data row; a line ``episode <k>`` on stdout after each finished explore
  episode; sweep runs with a seed >= 1 that hold still after their episode ``K``, having written
  ``<run>/held`` (a signal then finds them there).
"""

from __future__ import annotations

import glob
import sys
import time
from collections.abc import Callable
from multiprocessing.connection import wait as _wait
from pathlib import Path
from typing import Any

HOLD_S = 3600.0  #: how long a held run waits for the signal that the test sends it


class EventClock:
    """``time.time`` as `hbrl.runtime.executor` reads it: the real time until ``ready()``, then a time
    past any deadline; everything else is the real ``time`` module."""

    def __init__(self, ready: Callable[[], bool]) -> None:
        self.ready = ready
        self.fired = False

    def time(self) -> float:
        self.fired = self.fired or self.ready()
        return time.time() + (1e9 if self.fired else 0.0)

    def __getattr__(self, name: str) -> Any:
        return getattr(time, name)


def short_waits(objects: Any, timeout: float | None = None) -> Any:
    """`multiprocessing.connection.wait` that returns at least every 0.2 s, so the executor
    looks at the clock again."""
    return _wait(objects, timeout=0.2 if timeout is None else min(timeout, 0.2))


def install_deadline_event(ready: Callable[[], bool]) -> EventClock:
    """Make `hbrl.runtime.executor`'s deadline fire when ``ready()`` first holds."""
    import hbrl.runtime.executor as ex

    clock = EventClock(ready)
    ex.time = clock  # type: ignore[assignment]
    ex.wait = short_waits  # type: ignore[assignment]
    return clock


def has_row(pattern: str) -> Callable[[], bool]:
    """True once a file matching ``pattern`` holds a header and a data row."""
    def ready() -> bool:
        for f in glob.glob(pattern):
            try:
                if len(Path(f).read_text(encoding="utf-8").splitlines()) >= 2:
                    return True
            except OSError:
                continue
        return False
    return ready


def print_episodes() -> None:
    """Wrap `hbrl.training.explore.explore` so that each finished episode prints ``episode <k>``."""
    import hbrl.training.explore as explore_mod

    real = explore_mod.explore

    def explore(*args: Any, on_episode: Any = None, **kwargs: Any) -> Any:
        def tick(row: dict[str, Any]) -> None:
            print(f"episode {row['episode']}", flush=True)
            if on_episode is not None:
                on_episode(row)
        return real(*args, on_episode=tick, **kwargs)

    explore_mod.explore = explore  # type: ignore[assignment]


_HOLD_AFTER = {"k": 0}


def held_execute_run(spec: Any, run_dir: str, *args: Any, **kwargs: Any) -> dict[str, Any]:
    """`hbrl.sweeps.run.execute_run` in a worker, where a run with a seed >= 1 holds still after its
    episode ``k`` (a planner-only run: `hbrl.training.run.run_episode`), ``<run>/held`` written."""
    import hbrl.training.run as training
    from hbrl.sweeps.sweep import execute_run

    real = training.run_episode
    after = int(kwargs.pop("hold_after", 0) or _HOLD_AFTER["k"])

    def run_episode(*a: Any, episode: int, **kw: Any) -> Any:
        res = real(*a, episode=episode, **kw)
        if spec.seed >= 1 and episode == after:
            (Path(run_dir) / "held").write_text("held\n")
            time.sleep(HOLD_S)  # a signal ends it: KeyboardInterrupt, the run checkpoints
        return res

    training.run_episode = run_episode  # type: ignore[assignment]
    return execute_run(spec, run_dir, *args, **kwargs)


def _hold_runs_after(k: int) -> None:
    import functools

    import hbrl.sweeps.run as sweep

    sweep.execute_run = functools.partial(held_execute_run, hold_after=k)  # type: ignore[assignment]


def main(argv: list[str]) -> None:
    from hbrl.cli import main as hbrl

    split = argv.index("--")
    opts, args = argv[:split], argv[split + 1:]
    if "--deadline-when" in opts:
        install_deadline_event(has_row(opts[opts.index("--deadline-when") + 1]))
    if "--print-episodes" in opts:
        print_episodes()
    if "--hold-runs-after" in opts:
        _hold_runs_after(int(opts[opts.index("--hold-runs-after") + 1]))
    hbrl(args)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import probes  # the workers unpickle `probes.held_execute_run` from this module

    probes.main(sys.argv[1:])
