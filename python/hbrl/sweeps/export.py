"""A sweep's export (``--export DIR``): every finished run's metrics under a readable name, the
sweep's tables and figures, and ``DIR/runs.json``, the manifest saying which run (config, method
and seed) each CSV is and the machines it ran on (`hbrl.runtime.machine`); with ``--export-checkpoints``
also the unfinished runs' newest complete checkpoints, which `hbrl.sweeps.imports` resumes on
another machine. An export replaces its folder in one change (`_replace_folder`). `hbrl.sweeps.sweep`
re-exports the public names.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from hbrl.config import ConfigError
from hbrl.runtime.machine import machine_list
from hbrl.storage.io import (
    OutputError,
    atomic_write,
    exported_config_name,
    exported_eval_name,
    exported_name,
    json_loads,
)
from hbrl.storage.rundir import RunDir
from hbrl.sweeps.experiment import Experiment, RunSpec

__all__ = ["EXPORTED_CHECKPOINTS", "MANIFEST", "export"]


def export(exp: Experiment, out: Path, dest: Path, *, paired: bool = False,
           report: bool = False, checkpoints: bool = False) -> list[Path]:
    """Copy every finished run's per-episode ``metrics.csv`` to ``dest`` under a readable name,
    ``<method>[-<field>=<value>...]-seed<k>.csv`` (grid fields without their section), plus
    ``out/summary.csv``; with ``paired``, ``out/paired.csv``; with ``report``, the report's
    ``report.md`` and figures. With ``checkpoints``, also every unfinished run's last complete
    checkpoint, with what a resume needs (`EXPORTED_CHECKPOINTS`), so that `import_checkpoints`
    continues it on another machine. Returns the files written."""
    root = out / "runs"
    copies: list[tuple[Path | bytes, str]] = []
    drop: list[str] = []
    body = _read_body(Path(dest)) if (Path(dest) / MANIFEST).is_file() else {}
    manifest = _check_runs(Path(dest), body["runs"]) if body else {}
    carried = _check_carried(Path(dest), body.get("checkpoints", {})) if body else {}
    for s in exp.runs():
        rd = RunDir(root / s.name)
        csv = exported_name(s.method, s.overrides, s.seed)
        folder = f"{EXPORTED_CHECKPOINTS}/{csv[:-len('.csv')]}"
        status = rd.status()
        if status != "complete":
            if checkpoints and status == "partial":
                found = _resume_files(rd, s)
                prev = carried.get(folder, {})
                if found is not None and (prev.get("run") != s.name
                                          or prev.get("episodes", -1) < found[1]):
                    files, kept, machines = found
                    drop.append(folder)
                    copies += [(src, f"{folder}/{rel}") for src, rel in files]
                    carried[folder] = {"run": s.name, "method": s.method, "seed": s.seed,
                                       "overrides": s.overrides, "episodes": kept,
                                       **({"machines": machines} if machines else {})}
            continue
        if folder in carried:  # finished since: its checkpoint has done its job
            drop.append(folder)
            del carried[folder]
        copies.append((rd.metrics_path, csv))
        if rd.eval_path.is_file():  # the evaluation during training, beside it (SPEC section 9)
            copies.append((rd.eval_path, exported_eval_name(csv)))
        if rd.config_path.is_file():  # the config the run ran with, resolved
            copies.append((rd.config_path, exported_config_name(csv)))
        entry = {"run": s.name, "method": s.method, "seed": s.seed, "overrides": s.overrides}
        machines = _machines(rd, manifest.get(csv, {}))
        manifest[csv] = {**entry, "machines": machines} if machines else entry
    extra = ["summary.csv"] + (["paired.csv"] if paired else [])
    if report and (out / "report" / "report.md").is_file():
        extra += ["report/report.md",
                  *(str(f.relative_to(out)) for f in sorted((out / "report" / "figures").glob("*.png")))]
    copies += [(out / rel, rel) for rel in extra if (out / rel).is_file()]
    new_body: dict[str, Any] = {"experiment": exp.name, "runs": dict(sorted(manifest.items()))}
    if carried:
        new_body["checkpoints"] = dict(sorted(carried.items()))
    copies.append(((json.dumps(new_body, indent=1, sort_keys=True) + "\n").encode(), MANIFEST))
    return _replace_folder(dest, copies, drop)


#: The folder of an export that holds the unfinished runs it carries (``--export-checkpoints``):
#: one folder per run, named as its CSV will be (``checkpoints/<method>[-...]-seed<k>/``),
#: holding ``config.toml``, ``run.json``, ``metrics.csv`` (``eval.csv``), the Phase-1 buffer of
#: a method that uses one, and the run's newest complete checkpoint (``checkpoints/step*.pt``
#: and its ``.replay.npz``, or ``lgcp.json``), each as the run has it. The manifest lists them
#: under ``checkpoints`` (not ``runs``: they are not results), each with the episodes a resume
#: keeps.
EXPORTED_CHECKPOINTS = "checkpoints"


def _resume_files(rd: RunDir, spec: RunSpec
                  ) -> tuple[list[tuple[Path | bytes, str]], int, list[dict[str, Any]]] | None:
    """What a resume of the unfinished run ``rd`` needs, as ``(files, episodes kept, machines)``
    (files as ``(source, name in the run folder)``); ``None`` when it has no complete checkpoint
    (a run stopped in Phase 1 or before its first checkpoint: nothing worth carrying)."""
    from hbrl.methods import get_method
    from hbrl.storage.checkpoint import REPLAY_SUFFIX, episodes_covered, newest_complete

    if not (rd.config_path.is_file() and rd.metrics_path.is_file()):
        return None
    try:
        info = rd.read_info()
        m = get_method(str(info.get("method")))
    except (OSError, ValueError, ConfigError):
        return None
    ck = RunDir.CHECKPOINTS
    files: list[tuple[Path | bytes, str]] = [(rd.config_path, RunDir.CONFIG),
                                             (rd.metrics_path, RunDir.METRICS)]
    if rd.eval_path.is_file():
        files.append((rd.eval_path, RunDir.EVAL))
    if not m.learns:
        done = episodes_covered(rd.checkpoints_dir)
        if done is None:
            return None
        files.append((rd.checkpoints_dir / "lgcp.json", f"{ck}/lgcp.json"))
        kept = done
    else:
        found = newest_complete(rd.checkpoints_dir)
        if found is None:
            return None
        pt, state = found
        files += [(pt, f"{ck}/{pt.name}"),
                  (pt.parent / f"{pt.stem}{REPLAY_SUFFIX}", f"{ck}/{pt.stem}{REPLAY_SUFFIX}")]
        if m.needs_buffer:  # its Phase-1 buffer: the run's own, or the warm start it was given
            src = Path(info["warm_start"]) if info.get("warm_start") else rd.buffer_path
            if not src.is_file():
                return None
            files.append((src, RunDir.BUFFER))
            sidecar_csv = src.with_name(src.stem + ".metrics.csv")
            if sidecar_csv.is_file():
                files.append((sidecar_csv, rd.buffer_metrics_path.name))
        kept = int(info.get("K_w") or 0) + int(state["episodes_done"])
    machines = machine_list(info.get("machines"))
    record = {k: info.get(k) for k in ("method", "seed", "K", "K_w")}
    record.update(warm_start=None, machines=machines, status="interrupted",
                  hbrl_version=info.get("hbrl_version"))
    files.append(((json.dumps(record, indent=2) + "\n").encode(), RunDir.INFO))
    return files, kept, machines


#: The export's manifest: which run (name = digest of config, method and seed) each CSV is.
MANIFEST = "runs.json"


def _read_body(folder: Path) -> dict[str, Any]:
    """An export's manifest as JSON: an object with ``runs`` (errors name the file)."""
    path = folder / MANIFEST
    try:
        body = json_loads(path.read_text(encoding="utf-8"))
        if not isinstance(body, dict) or "runs" not in body:
            raise ValueError("expected an object with runs")
    except FileNotFoundError:
        raise OutputError(f"{path}: not found (an export from `hbrl sweep --export` writes "
                          f"it; older exports have none)") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise OutputError(f"{path}: not a sweep manifest ({exc})") from None
    return body


def _plain_name(name: str) -> bool:
    """A file or folder name of the export itself (no folder, no way out of it)."""
    return bool(name) and "/" not in name and "\\" not in name and name not in (".", "..") \
        and name.isprintable()


def _check_runs(folder: Path, runs: Any) -> dict[str, dict[str, Any]]:
    """The manifest's ``runs``: ``{csv name: {"run", "method", "seed", "overrides", ...}}``."""
    if not isinstance(runs, dict) or not all(
            isinstance(k, str) and _plain_name(k) and k.endswith(".csv") and isinstance(v, dict)
            and isinstance(v.get("run"), str) for k, v in runs.items()):
        raise OutputError(f"{folder / MANIFEST}: not a sweep manifest (runs: expected "
                          f"{{csv: {{run: name, ...}}}})")
    return runs


def _check_carried(folder: Path, carried: Any) -> dict[str, dict[str, Any]]:
    """The manifest's ``checkpoints``: ``{"checkpoints/<name>": {"run", ..., "episodes"}}``."""
    prefix = f"{EXPORTED_CHECKPOINTS}/"
    if not isinstance(carried, dict) or not all(
            isinstance(k, str) and k.startswith(prefix) and _plain_name(k[len(prefix):])
            and isinstance(v, dict) and isinstance(v.get("run"), str)
            and isinstance(v.get("episodes"), int) and not isinstance(v["episodes"], bool)
            and v["episodes"] >= 0 for k, v in carried.items()):
        raise OutputError(f"{folder / MANIFEST}: not a sweep manifest (checkpoints: expected "
                          f"{{checkpoints/<name>: {{run: name, episodes: n, ...}}}})")
    return carried


def _read_manifest(folder: Path) -> dict[str, dict[str, Any]]:
    """``{csv name: {"run", "method", "seed", "overrides"}}`` of an export (errors name the file)."""
    return _check_runs(folder, _read_body(folder)["runs"])


def _machines(rd: RunDir, entry: dict[str, Any]) -> list[dict[str, Any]]:
    """The machines a run ran on (`hbrl.runtime.machine`): its ``run.json``'s, else those of its entry
    in an earlier export's manifest (runs made before the record was kept have none)."""
    try:
        machines = rd.read_info().get("machines")
    except (OSError, ValueError):
        machines = None
    return machine_list(machines) or machine_list(entry.get("machines"))


def _replace_folder(dest: Path, copies: list[tuple[Path | bytes, str]],
                    drop: list[str] | tuple[str, ...] = ()) -> list[Path]:
    """Write ``copies`` (source, relative name) into ``dest`` as one change: the new export is
    built beside ``dest`` (the previous files less those under ``drop``, then the new ones) and
    swapped in by renames, so a failure (a full disk, say) leaves the previous export whole and
    no partial folder behind."""
    dest = Path(dest)
    parent = dest.parent if str(dest.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        raise OutputError(f"{dest}: cannot write here ({exc.strerror or exc})") from None
    try:
        if dest.is_dir():
            shutil.copytree(dest, tmp, dirs_exist_ok=True)
        for rel in drop:  # a carried checkpoint replaced or no longer needed
            gone = tmp / rel
            if gone.is_dir():
                shutil.rmtree(gone)
            else:
                gone.unlink(missing_ok=True)
            if gone.parent != tmp and gone.parent.is_dir() and not any(gone.parent.iterdir()):
                gone.parent.rmdir()  # the last carried checkpoint gone: no empty folder left
        for src, rel in copies:
            atomic_write(tmp / rel, src if isinstance(src, bytes) else src.read_bytes())
        old = parent / f".{dest.name}.old-{os.getpid()}"
        had = dest.exists()
        if had:
            os.replace(dest, old)
        try:
            os.replace(tmp, dest)
        except OSError:
            if had:
                os.replace(old, dest)  # put the previous export back
            raise
        shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OutputError):
            raise
        raise OutputError(f"{dest}: cannot write the export ({exc.strerror or exc})") from None
    return [dest / rel for _, rel in copies]
