"""Files: atomic writes and the per-episode metrics CSV (SPEC section 7).

Every file hbrl writes goes through `atomic_write`: the bytes go to a temporary file in the target's
folder, are flushed to disk, and the temporary file is renamed over the target, so a crash or a
concurrent writer never leaves a truncated file (the last rename wins).
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import re
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["METRIC_COLUMNS", "OPTIONAL_COLUMNS", "OutputError", "atomic_write", "exported_name",
           "parse_exported_name", "read_metrics", "write_metrics"]

#: Columns of every metrics CSV, in this order. The last four are SAC's per episode: its entropy
#: coefficient (temperature) at the episode's end, the mean actor and critic losses of the
#: episode's updates (NaN for planner episodes and episodes without an update), and with the
#: planner in the loop (hbrl_plus) the share of the episode's steps that flew the planner's
#: action, in [0, 1] (NaN otherwise).
METRIC_COLUMNS = (
    "episode", "phase", "reward", "reward_mean", "service", "explore", "overlap", "travel",
    "mean_var", "belief_corr", "coverage", "wall_s", "ent_coef", "actor_loss", "critic_loss",
    "planner_share",
)
#: Columns that older metrics files lack: read as NaN when absent or empty.
OPTIONAL_COLUMNS = frozenset({"ent_coef", "actor_loss", "critic_loss", "planner_share"})


#: ``<method>[-<field>=<value>...]-seed<k>.csv``: a field name starts with a letter or ``_``; a
#: value may hold a minus sign (``w2=-0.5``).
_EXPORTED = re.compile(r"^(?P<method>[^-=]+)(?P<fields>(?:-[A-Za-z_]\w*=.*?)*)-seed(?P<seed>\d+)"
                       r"\.csv$")
_FIELD_SPLIT = re.compile(r"-(?=[A-Za-z_]\w*=)")


def exported_name(method: str, fields: dict[str, Any], seed: int) -> str:
    """The file name of one run's metrics CSV in an exported results folder:
    ``<method>[-<field>=<value>...]-seed<k>.csv``, fields sorted, each without its section
    (``env.L`` -> ``L``). `parse_exported_name` reads it back."""
    parts = [f"{k.split('.', 1)[-1]}={v}" for k, v in sorted(fields.items())]
    return "-".join([method, *parts, f"seed{seed}"]) + ".csv"


def parse_exported_name(name: str) -> tuple[str, dict[str, str], int] | None:
    """``(method, {field: value}, seed)`` of an exported CSV's file name (`exported_name`), or
    None when the name is not one (``summary.csv``, ``paired.csv``)."""
    m = _EXPORTED.match(name)
    if m is None:
        return None
    fields = dict(part.split("=", 1) for part in _FIELD_SPLIT.split(m["fields"]) if part)
    return m["method"], fields, int(m["seed"])


_UMASK = os.umask(0)
os.umask(_UMASK)


class OutputError(OSError):
    """An output file or folder cannot be written; the message names it."""


@contextlib.contextmanager
def _atomic(path: Path, mode: str) -> Iterator[IO[Any]]:
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual permissions
    except OSError as exc:
        raise OutputError(f"{path}: cannot write here ({exc.strerror or exc})") from None
    ok = False
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        ok = True
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None
    finally:
        if not ok:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def atomic_write(path: str | Path, data: bytes | str | Callable[[IO[bytes]], None]) -> Path:
    """Write ``data`` (bytes, text, or a function that writes to a binary file) to ``path``
    atomically. Returns the path."""
    p = Path(path)
    with _atomic(p, "wb") as fh:
        if callable(data):
            data(fh)
        elif isinstance(data, str):
            fh.write(data.encode("utf-8"))
        else:
            fh.write(data)
    return p


def write_metrics(path: str | Path, rows: Iterable[dict[str, Any]]) -> Path:
    """Write the metrics CSV (all `METRIC_COLUMNS`, extra keys dropped) atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: _fmt(row.get(k, "")) for k in METRIC_COLUMNS})
    return atomic_write(path, buf.getvalue())


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return repr(v)  # shortest exact representation: files are bit-reproducible
    return v


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Read a metrics CSV back (numbers as int/float, ``phase`` as str). A file written before the
    `OPTIONAL_COLUMNS` existed reads with NaN in them; so does an empty entry of one."""
    p = Path(path)
    try:
        with p.open(encoding="utf-8", newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in METRIC_COLUMNS if c not in (reader.fieldnames or [])
                       and c not in OPTIONAL_COLUMNS]
            if missing:
                raise ValueError(f"{p}: not an hbrl metrics file (missing columns {missing})")
            rows = []
            for line, raw in enumerate(reader, start=2):
                row: dict[str, Any] = {}
                for k in METRIC_COLUMNS:
                    v = raw.get(k) or ""
                    if k == "phase":
                        row[k] = v
                        continue
                    if k in OPTIONAL_COLUMNS and not v:
                        row[k] = math.nan
                        continue
                    try:
                        row[k] = int(v) if k == "episode" else float(v)
                    except (TypeError, ValueError):
                        raise ValueError(f"{p}: line {line}: column {k!r} is not a number "
                                         f"({v!r})") from None
                rows.append(row)
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: metrics file not found") from None
    return rows
