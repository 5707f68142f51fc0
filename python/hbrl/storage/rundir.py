"""The run folder: one class that knows its layout (SPEC section 7).

A run folder is the contract between training, the report, the sweep and the CLI. Its files:

| file | written by | what it holds |
| --- | --- | --- |
| ``config.toml`` | training | the resolved config of the run |
| ``run.json`` | training | method, seed, K, K_w, warm-start path, ``status``, hbrl version |
| ``metrics.csv`` | training | one row per episode (`hbrl.storage.io.METRIC_COLUMNS`) |
| ``eval.csv`` | training | the evaluation during training (`hbrl.storage.io.EVAL_COLUMNS`) |
| ``model.pt`` | training | the trained SAC weights (plain tensors) |
| ``buffer.npz`` / ``buffer.metrics.csv`` | training | Phase 1 run inline (no ``--warm-start``) |
| ``checkpoints/`` | training | ``step*.pt`` and their replay ``.npz`` files |
| ``tb/`` | SB3 | TensorBoard logs |
| ``error.txt`` | sweep | the traceback of a failed run |
| ``spec.json`` | sweep | which grid point and seed the run is |

No module but this one spells a run file's name. A buffer written by ``hbrl explore`` has
*sidecars* beside it, named after its stem: ``buffer.npz`` -> ``buffer.metrics.csv``,
``buffer.config.toml`` (`sidecar`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from hbrl.errors import FileCheckError
from hbrl.storage.io import atomic_write, json_loads, read_eval, read_metrics, write_eval, write_metrics

__all__ = ["RunDir", "RunStatus", "sidecar"]

#: ``complete`` (finished), ``failed`` (a sweep recorded ``error.txt``), ``partial`` (has a
#: config: resumable) or ``new`` (nothing written yet).
RunStatus = Literal["complete", "failed", "partial", "new"]


def sidecar(buffer_path: Path, suffix: str) -> Path:
    """The file beside a buffer named after its stem: ``sidecar(Path("b.npz"), ".metrics.csv")``
    is ``b.metrics.csv``."""
    buffer_path = Path(buffer_path)
    return buffer_path.with_name(buffer_path.stem + suffix)


class RunDir:
    """A run folder on disk. Paths are properties; reading and writing go through methods, every
    write atomic (`hbrl.storage.io.atomic_write`)."""

    CONFIG = "config.toml"
    INFO = "run.json"
    METRICS = "metrics.csv"
    EVAL = "eval.csv"
    MODEL = "model.pt"
    BUFFER = "buffer.npz"
    CHECKPOINTS = "checkpoints"
    TENSORBOARD = "tb"
    ERROR = "error.txt"
    SPEC = "spec.json"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    def __fspath__(self) -> str:
        return str(self.path)

    # -- paths ----------------------------------------------------------------------------------
    @property
    def config_path(self) -> Path:
        return self.path / self.CONFIG

    @property
    def info_path(self) -> Path:
        return self.path / self.INFO

    @property
    def metrics_path(self) -> Path:
        return self.path / self.METRICS

    @property
    def eval_path(self) -> Path:
        return self.path / self.EVAL

    @property
    def model_path(self) -> Path:
        return self.path / self.MODEL

    @property
    def buffer_path(self) -> Path:
        """Where a Phase 1 run inline keeps its buffer (its metrics are `buffer_metrics_path`)."""
        return self.path / self.BUFFER

    @property
    def buffer_metrics_path(self) -> Path:
        return sidecar(self.buffer_path, ".metrics.csv")

    @property
    def checkpoints_dir(self) -> Path:
        return self.path / self.CHECKPOINTS

    @property
    def tensorboard_dir(self) -> Path:
        return self.path / self.TENSORBOARD

    @property
    def error_path(self) -> Path:
        return self.path / self.ERROR

    @property
    def spec_path(self) -> Path:
        return self.path / self.SPEC

    # -- state ----------------------------------------------------------------------------------
    def holds_run(self) -> bool:
        """True when training has started here (``run.json`` exists)."""
        return self.info_path.is_file()

    def resumable(self) -> bool:
        """True when a started run can be continued with ``resume`` (config and run.json)."""
        return self.config_path.is_file() and self.info_path.is_file()

    def status(self) -> RunStatus:
        """``complete``, ``failed``, ``partial`` (has a config: resumable) or ``new``."""
        if self.info_path.is_file():
            try:
                if self.read_info().get("status") == "complete":
                    return "complete"
            except (OSError, ValueError):
                pass
        if self.error_path.is_file():
            return "failed"
        return "partial" if self.config_path.is_file() else "new"

    # -- run.json -------------------------------------------------------------------------------
    def read_info(self) -> dict[str, Any]:
        """The parsed ``run.json`` (``FileNotFoundError`` if absent, `FileCheckError`, a
        ``ValueError``, if damaged)."""
        try:
            info = json_loads(self.info_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise FileCheckError(f"{self.info_path}: not valid JSON ({exc.msg})") from None
        except (UnicodeDecodeError, ValueError) as exc:
            raise FileCheckError(f"{self.info_path}: not valid JSON ({exc})") from None
        if not isinstance(info, dict):
            raise FileCheckError(f"{self.info_path}: not a JSON object")
        return info

    def check_record(self, info: dict[str, Any], config: Any) -> None:
        """The fields of ``run.json`` a resume reads, each of its type, and the same method,
        ``K`` and ``K_w`` as the run's ``config`` (a ``config.toml`` edited since the run began,
        or another run's, cannot resume it). `FileCheckError` naming the file otherwise."""
        from hbrl.methods import METHODS

        def bad(msg: str) -> FileCheckError:
            return FileCheckError(f"{self.info_path}: {msg}")

        method = info.get("method")
        if not isinstance(method, str) or method not in METHODS:
            raise bad(f"method {method!r} is not a method")
        for key, hi in (("seed", 2**32 - 1), ("K", None), ("K_w", None)):
            v = info.get(key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0 or (hi and v > hi):
                raise bad(f"{key} must be an integer >= 0, got {v!r}")
        if info.get("warm_start") is not None and not isinstance(info["warm_start"], str):
            raise bad(f"warm_start must be a path or null, got {info['warm_start']!r}")
        m = METHODS[method]
        want = {"method": config.train.method, "K": config.train.K,
                "K_w": config.explore.K_w if m.needs_buffer else 0}
        for key, value in want.items():
            if info[key] != value:
                raise bad(f"{key} = {info[key]!r}, but {self.config_path.name} says {value!r} "
                          f"(a config changed since the run began cannot resume it)")

    def write_info(self, info: dict[str, Any], status: str, **extra: Any) -> None:
        """Write ``run.json``: ``info`` and ``extra`` with the ``status`` and hbrl's version."""
        from hbrl import __version__

        atomic_write(self.info_path,
                     json.dumps({**info, **extra, "status": status, "hbrl_version": __version__},
                                indent=2) + "\n")

    # -- config ---------------------------------------------------------------------------------
    def read_config(self) -> Any:
        """The run's `hbrl.config.Config`, checked against the registries (`hbrl.resolve.check`;
        ``ConfigError`` naming the file or field if it is bad)."""
        from hbrl.config import Config
        from hbrl.resolve import check

        config = Config.from_toml(self.config_path.read_text(encoding="utf-8"),
                                  str(self.config_path))
        check(config)
        return config

    def write_config(self, config: Any) -> None:
        atomic_write(self.config_path, config.to_toml())

    # -- metrics --------------------------------------------------------------------------------
    def read_metrics(self) -> list[dict[str, Any]]:
        return read_metrics(self.metrics_path)

    def write_metrics(self, rows: list[dict[str, Any]]) -> None:
        write_metrics(self.metrics_path, rows)

    def read_eval(self) -> list[dict[str, Any]]:
        """The evaluation rows (none when the run keeps no ``eval.csv``)."""
        return read_eval(self.eval_path) if self.eval_path.is_file() else []

    def write_eval(self, rows: list[dict[str, Any]]) -> None:
        write_eval(self.eval_path, rows)

    # -- sweep bookkeeping ----------------------------------------------------------------------
    def write_error(self, text: str) -> None:
        atomic_write(self.error_path, text)

    def write_spec(self, spec: dict[str, Any]) -> None:
        atomic_write(self.spec_path, json.dumps(spec, indent=1, sort_keys=True))

    def clear_failure(self) -> None:
        """Forget a failed attempt (``error.txt``, run files, checkpoints) so it runs anew."""
        import shutil

        for p in (self.error_path, self.info_path, self.config_path, self.metrics_path,
                  self.eval_path):
            p.unlink(missing_ok=True)
        shutil.rmtree(self.checkpoints_dir, ignore_errors=True)
