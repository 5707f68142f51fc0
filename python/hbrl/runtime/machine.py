"""The machine a run ran on, as far as its numbers depend on it.

Phase 1 does not depend on it: the Rust core gives the same bits on every instruction set it
dispatches to (tested by hashing explore buffers on AVX2 and AVX-512 machines). Phase 2 does:
PyTorch picks its CPU kernels (and MKL its GEMM code path) by the CPU at run time, so SAC's
floating point, bit-reproducible on one machine, differs between CPU models from the first
updates on and the runs drift apart (docs/training.md, "Reproducibility"). `machine_info` is the
record of what decides this; ``run.json`` keeps one per stretch of the run on one machine, in
order (``machines``), a sweep's export copies it into ``runs.json``, and ``hbrl info`` prints it.
"""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any

__all__ = ["cpu_model", "machine_info", "machine_list"]


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name (the first ``model name`` of ``cpuinfo``, else the platform's)."""
    try:
        for line in cpuinfo.read_text(encoding="utf-8", errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_info() -> dict[str, str]:
    """``{"cpu", "core_isa", "torch", "torch_cpu"}``: the CPU model, the Rust core's instruction
    set (``"numpy"`` without the core), torch's version and the CPU capability its kernels use
    (``torch.backends.cpu.get_cpu_capability()``, e.g. ``"AVX2"``, ``"AVX512"``). Imports torch."""
    import torch

    try:
        from hbrl import _core

        core_isa = str(_core.simd_level())
    except (ImportError, AttributeError):
        core_isa = "numpy"
    try:
        torch_cpu = str(torch.backends.cpu.get_cpu_capability())
    except (AttributeError, RuntimeError):  # pragma: no cover - torch older than 2.1
        torch_cpu = "unknown"
    return {"cpu": cpu_model(), "core_isa": core_isa, "torch": str(torch.__version__),
            "torch_cpu": torch_cpu}


def machine_list(value: Any) -> list[dict[str, Any]]:
    """The machine records of a ``machines`` value as read from JSON (``run.json``, an export's
    ``runs.json``); anything that is not a list of records gives none."""
    return [m for m in value if isinstance(m, dict)] if isinstance(value, list) else []
