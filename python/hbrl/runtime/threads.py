"""Threads: the one place that sets the Rust pool's and torch's thread counts.

Two pools share the machine's cores. The Rust core has a crate-local rayon pool (never the global
one), sized by ``HBRL_NUM_THREADS`` (default: all cores) or `set_rust_threads`; its results do not
depend on the count. Torch's intra-op pool runs the SAC updates; training sets it from
``train.torch_threads`` (0, the default, means all cores: env steps and updates alternate in one
process, so they do not compete). A sweep with W workers gives each run ``cores // W`` of both
(`split_for_workers`).
"""

from __future__ import annotations

import contextlib
import os

__all__ = ["cpu_count", "rust_threads", "set_rust_threads", "set_torch_threads",
           "split_for_workers", "torch_threads_for"]

ENV_VAR = "HBRL_NUM_THREADS"


def cpu_count() -> int:
    """Cores this process may use (the affinity mask where the OS has one)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def set_rust_threads(n: int) -> None:
    """Size the Rust core's pool (and tell child processes through ``HBRL_NUM_THREADS``)."""
    if n < 1:
        raise ValueError(f"threads: must be >= 1, got {n}")
    os.environ[ENV_VAR] = str(n)
    with contextlib.suppress(ImportError):  # the NumPy backend has no pool
        from hbrl import _core

        _core.set_num_threads(n)


def rust_threads() -> int:
    """The Rust pool's size as it is set now (``HBRL_NUM_THREADS`` or all cores)."""
    with contextlib.suppress(ImportError, AttributeError):
        from hbrl import _core

        return int(_core.num_threads())
    try:
        return max(int(os.environ.get(ENV_VAR, "")), 1)
    except ValueError:
        return cpu_count()


def torch_threads_for(setting: int) -> int:
    """Torch threads for ``train.torch_threads`` (0: all cores)."""
    return setting if setting > 0 else cpu_count()


def set_torch_threads(n: int) -> None:
    """Set torch's intra-op thread count (imports torch)."""
    import torch

    torch.set_num_threads(max(int(n), 1))


def split_for_workers(workers: int) -> int:
    """Threads per run when ``workers`` runs share the machine: ``cores // workers``, at least 1."""
    return max(cpu_count() // max(workers, 1), 1)
