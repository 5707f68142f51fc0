"""Files: atomic writes and the per-episode metrics CSV (SPEC section 7).

Every file hbrl writes goes through `atomic_write`: the bytes go to a temporary file in the target's
folder, are flushed to disk, and the temporary file is renamed over the target, so a crash or a
concurrent writer never leaves a truncated file (the last rename wins).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import re
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from hbrl.errors import FileCheckError, OutputError

__all__ = [
    "EVAL_COLUMNS",
    "EVAL_POLICIES",
    "EVAL_SUFFIX",
    "METRIC_COLUMNS",
    "OPTIONAL_COLUMNS",
    "OutputError",
    "atomic_write",
    "exported_config_name",
    "exported_eval_name",
    "exported_name",
    "is_exported_run",
    "json_loads",
    "parse_exported_name",
    "read_eval",
    "read_metrics",
    "write_eval",
    "write_metrics",
]

#: Columns of every metrics CSV, in this order. The last four are SAC's per episode: its entropy
#: coefficient (temperature) at the episode's end, the mean actor and critic losses of the
#: episode's updates (NaN for planner episodes and episodes without an update), and with the
#: planner in the loop (hbrl_plus) the share of the episode's steps that flew the planner's
#: action, in [0, 1] (NaN otherwise).
METRIC_COLUMNS = (
    "episode", "phase", "reward", "reward_mean", "service", "explore", "overlap", "travel",
    "mean_var", "belief_corr", "coverage", "wall_s", "ent_coef", "actor_loss", "critic_loss",
    "planner_share", "entropy", "entropy_tanh", "saturation", "q_gap",
)
#: Columns that older metrics files lack: read as NaN when absent or empty. The last four are
#: the plus learner's diagnostics per episode (`hbrl.training.sac.HbrlSAC.episode_losses`; NaN for the
#: paper's methods): SAC's entropy estimate at the sampled states and its tanh-Jacobian part, the
#: share of saturated action components, and the planner's minus the actor's value at the
#: Q-selection steps.
OPTIONAL_COLUMNS = frozenset({"ent_coef", "actor_loss", "critic_loss", "planner_share",
                              "entropy", "entropy_tanh", "saturation", "q_gap"})
#: Columns of ``eval.csv``, the evaluation during training (`hbrl.training.train_eval`; SPEC section 9:
#: ``episode`` the episodes completed, Phase 1 counted, when the evaluation ran; ``policy``
#: ``actor``, ``actor+planner`` or ``planner``; ``scenario`` 0 to eval_episodes - 1; ``reward``
#: the episode's return), then the episode's terms and the learner's diagnostics.
EVAL_COLUMNS = (
    "episode", "policy", "scenario", "reward", "service", "explore", "overlap", "travel",
    "mean_var", "belief_corr", "coverage", "planner_share", "entropy", "entropy_tanh",
    "saturation", "q_mean", "mc_mean", "wall_s",
)
EVAL_REQUIRED = ("episode", "policy", "scenario", "reward")
EVAL_POLICIES = ("actor+planner", "actor", "planner")


#: ``<method>[-<field>=<value>...]-seed<k>.csv``: a field name starts with a letter or ``_``; a
#: value may hold a minus sign (``w2=-0.5``).
_EXPORTED = re.compile(r"^(?P<method>[^-=]+)(?P<fields>(?:-[A-Za-z_]\w*=.*?)*)-seed(?P<seed>\d+)"
                       r"\.csv$")
_FIELD_SPLIT = re.compile(r"-(?=[A-Za-z_]\w*=)")


def json_loads(text: str | bytes) -> Any:
    """``json.loads`` for files read back: a document nested too deeply for Python's decoder
    (``RecursionError``) is a ``ValueError`` like any other broken JSON, so the callers' one
    ``except ValueError`` turns it into a one-line error naming the file."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("nested too deeply") from None


def exported_name(method: str, fields: dict[str, Any], seed: int) -> str:
    """The file name of one run's metrics CSV in an exported results folder:
    ``<method>[-<field>=<value>...]-seed<k>.csv``, fields sorted, each without its section
    (``env.L`` -> ``L``). `parse_exported_name` reads it back."""
    parts = [f"{k.split('.', 1)[-1]}={v}" for k, v in sorted(fields.items())]
    return "-".join([method, *parts, f"seed{seed}"]) + ".csv"


#: The evaluation rows of an exported run sit beside its metrics CSV: ``<stem>.eval.csv``.
EVAL_SUFFIX = ".eval.csv"


def exported_eval_name(csv_name: str) -> str:
    """``hbrl_plus-seed3.csv`` -> ``hbrl_plus-seed3.eval.csv`` (SPEC section 9)."""
    return csv_name[: -len(".csv")] + EVAL_SUFFIX


def exported_config_name(csv_name: str) -> str:
    """``hbrl_plus-seed3.csv`` -> ``hbrl_plus-seed3.config.toml``: the run's resolved config."""
    return csv_name[: -len(".csv")] + ".config.toml"


def is_exported_run(name: str) -> bool:
    """True for an exported run's metrics CSV (not its ``.eval.csv``, not ``summary.csv``)."""
    return not name.endswith(EVAL_SUFFIX) and parse_exported_name(name) is not None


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
                raise FileCheckError(f"{p}: not an hbrl metrics file (missing columns {missing})")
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
                        raise FileCheckError(f"{p}: line {line}: column {k!r} is not a "
                                             f"number ({v!r})") from None
                rows.append(row)
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: metrics file not found") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise FileCheckError(f"{p}: not a readable CSV file ({exc})") from None
    return rows


def write_eval(path: str | Path, rows: Iterable[dict[str, Any]]) -> Path:
    """Write an ``eval.csv`` (all `EVAL_COLUMNS`, extra keys dropped) atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=EVAL_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: _fmt(row.get(k, "")) for k in EVAL_COLUMNS})
    return atomic_write(path, buf.getvalue())


def read_eval(path: str | Path) -> list[dict[str, Any]]:
    """Read an ``eval.csv`` back: ``episode`` and ``scenario`` as int, ``policy`` as str (one of
    `EVAL_POLICIES`), the rest as float (NaN where empty or absent). Only the columns of SPEC
    section 9 (``episode``, ``policy``, ``scenario``, ``reward``) are required; a file that lacks
    one, or whose values are not numbers or policies, is a ValueError naming the file and line."""
    p = Path(path)
    try:
        with p.open(encoding="utf-8", newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in EVAL_REQUIRED if c not in (reader.fieldnames or [])]
            if missing:
                raise FileCheckError(f"{p}: not an hbrl evaluation file (missing columns {missing})")
            rows = []
            for line, raw in enumerate(reader, start=2):
                row: dict[str, Any] = {}
                for k in EVAL_COLUMNS:
                    v = raw.get(k) or ""
                    if k == "policy":
                        if v not in EVAL_POLICIES:
                            raise FileCheckError(f"{p}: line {line}: policy {v!r} is not "
                                                 f"one of {', '.join(EVAL_POLICIES)}")
                        row[k] = v
                        continue
                    if not v and k not in EVAL_REQUIRED:
                        row[k] = math.nan
                        continue
                    try:
                        row[k] = int(v) if k in ("episode", "scenario") else float(v)
                    except (TypeError, ValueError):
                        raise FileCheckError(f"{p}: line {line}: column {k!r} is not a "
                                             f"number ({v!r})") from None
                rows.append(row)
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: evaluation file not found") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise FileCheckError(f"{p}: not a readable CSV file ({exc})") from None
    return rows
