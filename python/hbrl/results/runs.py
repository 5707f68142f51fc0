"""Run records: one type for a finished (or stopped) run, whatever folder it was read from, and
the one loader of run folders.

A run comes from one of three places, and `load_runs` reads all of them:

- a **run directory** written by `hbrl.training.run.train` (``hbrl train --out``; read through
  `hbrl.storage.rundir.RunDir`): config, metrics rows, ``run.json`` and, where training evaluated, the
  evaluation rows of ``eval.csv``;
- a **sweep's run directory** (``OUT/runs/<name>`` of ``hbrl sweep``): the same, plus
  ``spec.json``, which says which grid point of the experiment the run is (`Run.point`);
- one CSV of an **exported results folder** (``<method>[-<field>=<value>...]-seed<k>.csv``, as
  `hbrl.sweeps.sweep.export` writes them): method, grid point and seed from the name, K its episodes and
  K_w its Phase-1 ones; the evaluation rows from ``<stem>.eval.csv`` and the config from
  ``<stem>.config.toml`` when they are beside it. An exported run has no model: it is never
  evaluated by `hbrl evaluate` (`Run.has_policy`).

The grid point is what pairs runs (`hbrl.results.comparison`): a sweep's runs carry the experiment's
overrides (``{"env.L": 3}``), an exported run the fields of its name (``{"L": "3"}``), a run
directory from ``hbrl train`` none.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hbrl.config import Config
from hbrl.errors import ConfigError, ReportError
from hbrl.methods import METHOD_ORDER, METHODS
from hbrl.resolve import check
from hbrl.storage.io import (
    exported_config_name,
    exported_eval_name,
    is_exported_run,
    json_loads,
    parse_exported_name,
    read_eval,
    read_metrics,
)
from hbrl.storage.rundir import RunDir

__all__ = ["ReportError", "Run", "RunSource", "assign_labels", "load_exported", "load_folder",
           "load_run", "load_runs", "method_rank"]

#: Config fields that never make two runs of one method different variants.
_NOT_VARIANT = {"env.scenario_seed", "env.backend", "env.solver", "train.method",
                "train.torch_threads", "train.checkpoint_every", "preset"}
#: ``run``: a run directory (``hbrl train`` or a sweep's); ``exported``: a CSV of an export.
RunSource = Literal["run", "exported"]
_EXPORTED_PATTERN = "<method>[-<field>=<value>]-seed<k>.csv"


@dataclass
class Run:
    """One run, from a run directory or an exported CSV.

    ``rows`` are its metrics rows (one per episode), ``eval_rows`` its evaluation rows (the
    evaluation during training: ``eval.csv`` or the export's ``<stem>.eval.csv``; empty when it
    kept none), ``config`` its config when known (None for an exported CSV without
    ``<stem>.config.toml``), ``point`` its grid point (see the module docstring), ``fields`` what
    may make it a variant of its method (config fields of a run directory, the name's fields of an
    exported run; `assign_labels`), ``label`` its group label and ``name`` how reports name it.
    ``reference`` holds the random and oracle planners' mean returns for the normalised score
    and ``rollout`` the means of `hbrl evaluate`'s evaluation episodes, once they are computed."""

    path: Path
    method: str
    seed: int
    status: str
    K: int
    K_w: int
    config: Config | None
    rows: list[dict[str, Any]]
    label: str = ""
    info: dict[str, Any] = field(default_factory=dict)
    fields: dict[str, str] = field(default_factory=dict)
    name: str = ""
    eval_rows: list[dict[str, Any]] = field(default_factory=list)
    point: dict[str, Any] = field(default_factory=dict)
    source: RunSource = "run"
    reference: dict[str, float] | None = None  #: ``{"random", "oracle"}`` mean returns
    rollout: dict[str, float] = field(default_factory=dict)  #: ``eval_reward``, ... (the report)

    @property
    def scenario_seed(self) -> int:
        """The scenario the run trained on: ``env.scenario_seed``, or the run's seed if that is -1
        (training seeds its first reset with the run's seed) or unknown."""
        s = -1 if self.config is None else self.config.env.scenario_seed
        return s if s >= 0 else self.seed

    @property
    def has_policy(self) -> bool:
        """Whether a trained policy may be loaded from it (a run directory; an export has none)."""
        return self.source == "run" and self.config is not None


def load_run(path: str | Path, point: Mapping[str, Any] | None = None) -> Run:
    """Load and check one run directory (``config.toml``, ``metrics.csv``, optional ``run.json``,
    ``eval.csv`` and ``spec.json``); raise `ReportError` naming it if it is missing, foreign or
    empty. ``point`` is its grid point when the caller knows it (a sweep: its experiment's
    overrides), else that of ``spec.json``, else none."""
    rd = RunDir(path)
    p = rd.path
    if not p.exists():
        raise ReportError(f"{p}: run directory not found")
    if not p.is_dir():
        raise ReportError(f"{p}: not a directory (expected an hbrl run directory)")
    missing = [f.name for f in (rd.config_path, rd.metrics_path) if not f.is_file()]
    if len(missing) == 2:
        raise ReportError(f"{p}: not an hbrl run directory (no {rd.CONFIG}, no {rd.METRICS})")
    if missing:
        raise ReportError(f"{p}: incomplete run directory ({missing[0]} is missing)")
    try:
        cfg = rd.read_config()
    except (ConfigError, OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{rd.config_path}: {exc}") from None
    rows = _read_rows(rd.metrics_path)
    info: dict[str, Any] = {}
    if rd.info_path.is_file():
        try:
            info = rd.read_info()
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ReportError(str(exc) if str(rd.info_path) in str(exc)
                              else f"{rd.info_path}: not valid JSON ({exc})") from None
    method = info.get("method", cfg.train.method)
    if not isinstance(method, str) or method not in METHODS:
        raise ReportError(f"{rd.info_path}: unknown method {method!r}")
    seed = info.get("seed", cfg.env.scenario_seed if cfg.env.scenario_seed >= 0 else 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ReportError(f"{rd.info_path}: seed must be an integer, got {seed!r}")
    counts = {"K": info.get("K", cfg.train.K), "K_w": info.get("K_w", cfg.explore.K_w)}
    for key, v in counts.items():
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ReportError(f"{rd.info_path}: {key} must be an integer >= 0, got {v!r}")
    if point is None:
        point = _spec_point(rd) if rd.spec_path.is_file() else {}
    status = str(info.get("status", "unknown"))
    return Run(p, method, seed, status, counts["K"], counts["K_w"], cfg, rows, info=info,
               fields=_flat_config(cfg), eval_rows=_read_eval(rd.eval_path), point=dict(point))


def _spec_point(rd: RunDir) -> dict[str, Any]:
    """The grid point a sweep's ``spec.json`` records (``overrides``)."""
    try:
        spec = json_loads(rd.spec_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ReportError(f"{rd.spec_path}: not valid JSON ({exc})") from None
    overrides = spec.get("overrides", {}) if isinstance(spec, dict) else None
    if not isinstance(overrides, dict):
        raise ReportError(f"{rd.spec_path}: overrides must be a table of grid values")
    return overrides


def _read_rows(path: Path) -> list[dict[str, Any]]:
    try:
        rows = read_metrics(path)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ReportError(str(exc) if str(path) in str(exc) else f"{path}: {exc}") from None
    if not rows:
        raise ReportError(f"{path}: no episodes (empty run)")
    return rows


def _read_eval(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    try:
        return read_eval(path)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ReportError(str(exc) if str(path) in str(exc) else f"{path}: {exc}") from None


def load_exported(path: Path) -> Run:
    """One CSV of an exported results folder (see the module docstring) as a `Run`: method, grid
    fields (its point) and seed from its name; K its episodes, K_w its Phase-1 ones; the
    evaluation rows and the config from the files beside it, when there are."""
    parsed = parse_exported_name(path.name)
    if parsed is None or parsed[0] not in METHODS:
        raise ReportError(f"{path}: not an exported run (expected <method>[-<field>=<value>...]"
                          "-seed<k>.csv)")
    method, fields, seed = parsed
    rows = _read_rows(path)
    n_explore = sum(r["phase"] == "explore" for r in rows)
    cfg_path = path.with_name(exported_config_name(path.name))
    cfg = None
    if cfg_path.is_file():
        try:
            cfg = Config.from_toml(cfg_path.read_text(encoding="utf-8"), str(cfg_path))
            check(cfg)
        except (ConfigError, OSError, UnicodeDecodeError) as exc:
            raise ReportError(str(exc) if str(cfg_path) in str(exc)
                              else f"{cfg_path}: {exc}") from None
    return Run(path, method, seed, "complete", len(rows), n_explore, cfg, rows, fields=fields,
               eval_rows=_read_eval(path.with_name(exported_eval_name(path.name))),
               point=dict(sorted(fields.items())), source="exported")


def _exported_files(folder: Path) -> list[Path]:
    return sorted(f for f in folder.glob("*-seed*.csv") if is_exported_run(f.name))


def load_folder(folder: Path) -> list[Run]:
    """Every run of an exported results folder, in file-name order (other files, such as
    ``summary.csv`` and ``paired.csv``, are left alone); `ReportError` for a folder that is not
    one or holds no run."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ReportError(f"{folder}: not a folder")
    runs = [load_exported(f) for f in _exported_files(folder)]
    if not runs:
        raise ReportError(f"{folder}: no run CSV named {_EXPORTED_PATTERN}")
    return runs


def load_runs(paths: Sequence[str | Path]) -> list[Run]:
    """Every run of ``paths``: run directories (a sweep's among them), and exported results folders
    (a folder without a run's config and metrics whose ``*-seed<k>.csv`` files are runs). The same
    run twice counts once."""
    loaded: list[Run] = []
    seen: set[Path] = set()
    for p in map(Path, paths):
        rd = RunDir(p)
        exported = _exported_files(p) if p.is_dir() and not rd.config_path.exists() \
            and not rd.metrics_path.exists() else []
        for r in [load_exported(f) for f in exported] if exported else [load_run(p)]:
            key = r.path.resolve()
            if key not in seen:
                seen.add(key)
                loaded.append(r)
    return loaded


def _flat_config(cfg: Config) -> dict[str, str]:
    out = {}
    for sec, values in cfg.to_dict().items():
        if isinstance(values, dict):
            for k, v in values.items():
                if f"{sec}.{k}" not in _NOT_VARIANT:
                    out[f"{sec}.{k}"] = json.dumps(v).strip('"')
    return out


def assign_labels(runs: list[Run]) -> None:
    """Label = method, plus the fields in which runs of that method differ (variants of an
    ablation, e.g. ``hbrl [K_w=20]``): config fields of run directories, the name's grid fields
    of exported runs."""
    for method in {r.method for r in runs}:
        group = [r for r in runs if r.method == method]
        keys = sorted({k for r in group for k in r.fields})
        varying = [k for k in keys if len({r.fields.get(k) for r in group}) > 1]
        planner_only = method in METHODS and not METHODS[method].learns
        for r in group:
            parts = [f"{k.split('.', 1)[-1]}={r.fields.get(k, '?')}" for k in varying]
            planner = r.fields.get("explore.planner")
            if planner_only and "explore.planner" not in varying and planner not in (
                    None, "pathmi", "auto"):  # a planner-only run names a planner not PathMI
                parts.append(f"planner={planner}")
            r.label = method + (f" [{', '.join(parts)}]" if parts else "")


def method_rank(label: str) -> tuple[int, str]:
    """Sort key of a label: the method's place in `hbrl.methods.METHOD_ORDER`, then the label."""
    m = label.split(" ", 1)[0]
    return (METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER), label)
