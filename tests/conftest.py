"""Shared test helpers."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import settings

os.environ.setdefault("MPLBACKEND", "Agg")

# Hypothesis draws the same examples on every run (no random seed, no database of past
# failures), so a test passes or fails for its code, not its luck; a failure prints its example
settings.register_profile("hbrl", derandomize=True, database=None)
settings.load_profile("hbrl")

try:  # the belief backend the tests use: the Rust core when it is built, else the reference
    import hbrl._core  # noqa: F401

    BACKEND = "rust"
except ImportError:  # pragma: no cover - depends on the build
    BACKEND = "numpy"


def rewrite_npz(src: Path, dst: Path, **changes: object) -> Path:
    """Copy the archive ``src`` to ``dst`` with some arrays replaced (``None`` removes one)."""
    with np.load(src, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v  # type: ignore[assignment]
    np.savez(dst, **arrays)  # type: ignore[arg-type]
    return dst


class Stop:
    """An ``on_episode`` callback of `hbrl.training.run.train` that presses Ctrl-C (raises
    ``KeyboardInterrupt``) once episode ``at`` is recorded."""

    def __init__(self, at: int) -> None:
        self.at = at

    def __call__(self, row: dict[str, Any]) -> None:
        if row["episode"] == self.at:
            raise KeyboardInterrupt


def tuned(config: Any, **train: Any) -> Any:
    """``config`` with ``train`` fields set (``method``, ``K``, ``p_loss``, ...): the one route of
    every knob into `hbrl.training.run.train`."""
    return config.override({"train": train})
