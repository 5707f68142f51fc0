"""A sweep continued on another machine (``--import DIR``): a fresh checkout has no ``OUT/runs``, so
the runs an export (`hbrl.sweeps.export`) lists as finished are recreated from their CSVs (metrics
only: no model or belief) and not run again (`import_exported`), and the unfinished runs it
carries are recreated from their checkpoints, every file checked first, so that the sweep resumes
them (`import_checkpoints`). Runs are matched by name, so by config, method and seed.
`hbrl.sweeps.sweep` re-exports the public names.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hbrl.config import Config, ConfigError
from hbrl.runtime.machine import machine_list
from hbrl.storage.io import (
    OutputError,
    atomic_write,
    exported_config_name,
    exported_eval_name,
    json_loads,
    read_eval,
    read_metrics,
)
from hbrl.storage.rundir import RunDir
from hbrl.sweeps.experiment import Experiment, RunSpec
from hbrl.sweeps.export import MANIFEST, _check_carried, _check_runs, _read_body
from hbrl.sweeps.run import _spec_record

__all__ = ["check_resume", "import_checkpoints", "import_exported", "imported_config"]


def imported_config(spec: RunSpec) -> Config:
    """The config an imported run is given: the one its training wrote (`hbrl.training.run` without
    a warm-start file): the method's values of the ``"auto"`` fields and, for scenario seed -1,
    the run's seed. So the report groups imported and trained runs of one method together."""
    cfg = spec.config.resolved()
    if cfg.env.scenario_seed == -1:
        cfg = cfg.override({"env": {"scenario_seed": spec.seed}})
    return cfg


def import_exported(exp: Experiment, out: Path, src: Path) -> int:
    """Recreate in ``out/runs`` the finished runs of ``exp`` that the export ``src`` holds, matched
    by run name (so by config, method and seed: an export of another hbrl version whose configs
    differ matches nothing, which is an error: the sweep would run them all again). Each gets
    its config, its metrics CSV and a ``run.json`` saying ``complete`` and ``imported_from``; runs
    already complete here are left alone. Returns how many were imported. A listed CSV that is
    missing or unreadable, or an exported config that is not the run's, is an error naming it.
    The unfinished runs an export carries are `import_checkpoints`'s."""
    body = _read_body(Path(src))
    manifest = _check_runs(Path(src), body["runs"])
    carried = _check_carried(Path(src), body.get("checkpoints", {}))
    by_run = {e["run"]: csv for csv, e in manifest.items()}
    specs = exp.runs()
    names = {s.name for s in specs}
    if (manifest or carried) and not (by_run.keys() | {e["run"] for e in carried.values()}) \
            & names:
        listed = len(manifest) + len(carried)
        raise OutputError(
            f"{Path(src) / MANIFEST}: none of its {listed} runs is a run of this "
            f"experiment as configured now (other configs: another preset, --set, --episodes or "
            f"hbrl version); nothing to import. Continue with the options and version that "
            f"made it, or drop --import to run everything")
    n = 0
    for s in specs:
        rd = RunDir(out / "runs" / s.name)
        if s.name not in by_run or rd.status() == "complete":
            continue
        csv = Path(src) / by_run[s.name]
        evals = csv.with_name(exported_eval_name(csv.name))
        eval_data = None
        for path, check in ((csv, read_metrics), (evals, read_eval)):
            if path is evals and not evals.is_file():
                continue  # a run exported without evaluation rows
            try:
                check(path)  # checks the files before anything is written
                data_of = path.read_bytes()
            except (OSError, ValueError) as exc:
                raise OutputError(f"{path}: cannot import "
                                  f"({getattr(exc, 'strerror', None) or exc})") from None
            if path is csv:
                data = data_of
            else:
                eval_data = data_of
        ran = csv.with_name(exported_config_name(csv.name))  # the config it ran with, if exported
        config = _run_config(ran, s).to_toml() if ran.is_file() else imported_config(s).to_toml()
        rd.path.mkdir(parents=True, exist_ok=True)
        atomic_write(rd.config_path, config)
        atomic_write(rd.metrics_path, data)  # the exported bytes, unchanged
        if eval_data is not None:
            atomic_write(rd.eval_path, eval_data)
        rd.write_spec(_spec_record(exp, s))
        info: dict[str, Any] = {"method": s.method, "seed": s.seed, "imported_from": str(csv)}
        machines = machine_list(manifest[by_run[s.name]].get("machines"))
        rd.write_info({**info, "machines": machines} if machines else info, "complete")
        n += 1
    return n


def _run_config(path: Path, spec: RunSpec) -> Config:
    """The config an exported run ran with, read from ``path`` and checked to be the run's
    (`imported_config`; its torch threads, which a sweep sets for its workers, may differ)."""
    try:
        cfg = Config.from_toml(path.read_text(encoding="utf-8"), str(path))
    except (OSError, UnicodeDecodeError) as exc:
        raise OutputError(f"{path}: cannot import ({getattr(exc, 'strerror', None) or exc})") \
            from None
    except ConfigError as exc:
        raise OutputError(f"{path}: cannot import ({exc})") from None
    got, want = cfg.to_dict(), imported_config(spec).to_dict()
    for d in (got, want):
        d["train"].pop("torch_threads", None)
    if got != want:
        diff = sorted(f"{sec}.{k}" for sec in want if isinstance(want[sec], dict)
                      for k in set(want[sec]) | set(got.get(sec, {}))
                      if want[sec].get(k) != got.get(sec, {}).get(k))
        raise OutputError(f"{path}: not the config of run {spec.name} (differs in "
                          f"{', '.join(diff[:5]) or 'its preset'}); cannot import")
    return cfg


def import_checkpoints(exp: Experiment, out: Path, src: Path) -> int:
    """Recreate in ``out/runs`` the unfinished runs of ``exp`` whose last complete checkpoint the
    export ``src`` carries (``--export-checkpoints``, `EXPORTED_CHECKPOINTS`), so that the sweep
    resumes them instead of starting them again. A run is imported where it is not complete here
    and does not already hold a checkpoint at least as far along (its checkpoints are replaced
    then). Every file is checked first, the checkpoint resumed into the run's own model once
    (`check_resume`), so that a damaged or foreign one is an error naming it (nothing written),
    not a run that fails later. Its ``run.json`` keeps the machines the run ran on, so the
    resume here adds this one and says that it continues on another machine. Returns how many
    were imported."""
    from hbrl.runtime.executor import claim_run

    body = _read_body(Path(src))
    carried = _check_carried(Path(src), body.get("checkpoints", {}))
    specs = {s.name: s for s in exp.runs()}
    n = 0
    for folder, entry in sorted(carried.items()):
        s = specs.get(entry["run"])
        if s is None:
            continue
        rd = RunDir(out / "runs" / s.name)
        if rd.status() in ("complete", "failed"):
            continue
        here = _kept_here(rd, s) if rd.status() == "partial" else None
        if here is not None and here >= entry["episodes"]:
            continue
        files = _checked_resume_files(Path(src) / folder, s, entry)
        claim = claim_run(rd.path)
        if claim is None:  # another sweep process runs it here
            continue
        with claim:
            shutil.rmtree(rd.checkpoints_dir, ignore_errors=True)
            for stale in (rd.eval_path, rd.error_path, rd.model_path):
                stale.unlink(missing_ok=True)
            for rel, data in files.items():
                if rel != RunDir.INFO:
                    atomic_write(rd.path / rel, data)
            rd.write_spec(_spec_record(exp, s))
            atomic_write(rd.info_path, files[RunDir.INFO])  # last: the run is whole now
        n += 1
    return n


def _kept_here(rd: RunDir, spec: RunSpec) -> int | None:
    """The episodes the newest complete checkpoint of an unfinished run here keeps."""
    from hbrl.methods import get_method
    from hbrl.storage.checkpoint import episodes_covered

    done = episodes_covered(rd.checkpoints_dir)
    if done is None:
        return None
    m = get_method(spec.method)
    return done + (spec.config.resolved().explore.K_w if m.needs_buffer and m.learns else 0)


def _checked_resume_files(folder: Path, spec: RunSpec, entry: dict[str, Any]
                          ) -> dict[str, bytes]:
    """The files of an exported unfinished run (`_resume_files`), read and checked: its config
    is the run's, its metrics cover the checkpoint, its buffer fits, its checkpoint is complete
    and resumes into the run's model. ``{name in the run folder: bytes}``; `OutputError` or a
    `hbrl.storage.filecheck.FileCheckError` naming the file otherwise."""
    from hbrl.methods import get_method
    from hbrl.storage import buffer as buffer_io
    from hbrl.storage.checkpoint import REPLAY_SUFFIX, checkpoint_files
    from hbrl.storage.filecheck import FileCheckError

    def read(rel: str) -> bytes:
        try:
            return (folder / rel).read_bytes()
        except OSError as exc:
            raise OutputError(f"{folder / rel}: cannot import ({exc.strerror or exc})") from None

    files: dict[str, bytes] = {}
    cfg = _run_config(folder / RunDir.CONFIG, spec)
    files[RunDir.CONFIG] = read(RunDir.CONFIG)
    info_path = folder / RunDir.INFO
    try:
        info = json_loads(read(RunDir.INFO).decode("utf-8"))
        if not isinstance(info, dict) or info.get("method") != spec.method \
                or info.get("seed") != spec.seed:
            raise ValueError(f"not the record of run {spec.name} ({spec.method}, seed "
                             f"{spec.seed})")
    except (ValueError, RecursionError) as exc:
        raise OutputError(f"{info_path}: cannot import ({exc})") from None
    m = get_method(spec.method)
    K_w = cfg.explore.K_w if m.needs_buffer and m.learns else 0
    try:
        rows = read_metrics(folder / RunDir.METRICS)
        if (folder / RunDir.EVAL).is_file():
            read_eval(folder / RunDir.EVAL)
            files[RunDir.EVAL] = read(RunDir.EVAL)
    except (OSError, ValueError) as exc:
        raise OutputError(f"cannot import ({getattr(exc, 'strerror', None) or exc})") from None
    if len(rows) < entry["episodes"] or [r["episode"] for r in rows[:entry["episodes"]]] != \
            list(range(1, entry["episodes"] + 1)):
        raise OutputError(f"{folder / RunDir.METRICS}: does not hold the {entry['episodes']} "
                          f"episodes its checkpoint covers; cannot import")
    files[RunDir.METRICS] = read(RunDir.METRICS)
    ck = folder / RunDir.CHECKPOINTS
    if not m.learns:
        lgcp = ck / "lgcp.json"
        try:
            state = json_loads(read(f"{RunDir.CHECKPOINTS}/lgcp.json").decode("utf-8"))
            if not isinstance(state, dict) or state.get("episodes_done") != entry["episodes"] \
                    or not isinstance(state.get("env_rng"), dict):
                raise ValueError(f"not a checkpoint of {entry['episodes']} planner episodes")
            _generator_state_ok(state["env_rng"])
            if state.get("planner_rng") is not None:
                _generator_state_ok(state["planner_rng"])
        except (ValueError, RecursionError, TypeError, KeyError, OverflowError) as exc:
            raise OutputError(f"{lgcp}: cannot import ({exc})") from None
        files[f"{RunDir.CHECKPOINTS}/lgcp.json"] = read(f"{RunDir.CHECKPOINTS}/lgcp.json")
    else:
        pts = checkpoint_files(ck)
        if len(pts) != 1:
            raise OutputError(f"{ck}: cannot import (expected one checkpoint, found "
                              f"{len(pts)})")
        buf = None
        if m.needs_buffer:
            try:
                buf = buffer_io.load(folder / RunDir.BUFFER, cfg)
            except FileCheckError as exc:
                raise OutputError(f"cannot import ({exc})") from None
            files[RunDir.BUFFER] = read(RunDir.BUFFER)
            side = RunDir(folder).buffer_metrics_path
            if side.is_file():
                files[side.name] = read(side.name)
        done = check_resume(cfg, pts[0], buf, spec.seed)
        if K_w + done != entry["episodes"]:
            raise OutputError(f"{pts[0]}: holds {K_w + done} episodes, its manifest says "
                              f"{entry['episodes']}; cannot import")
        files[f"{RunDir.CHECKPOINTS}/{pts[0].name}"] = read(f"{RunDir.CHECKPOINTS}/{pts[0].name}")
        replay = f"{RunDir.CHECKPOINTS}/{pts[0].stem}{REPLAY_SUFFIX}"
        files[replay] = read(replay)
    record = {k: info.get(k) for k in ("method", "seed", "K", "K_w")}
    record.update(warm_start=None, machines=machine_list(info.get("machines")),
                  imported_from=str(folder), status="interrupted",
                  hbrl_version=info.get("hbrl_version"))
    files[RunDir.INFO] = (json.dumps(record, indent=2) + "\n").encode()
    return files


def _generator_state_ok(state: Any) -> None:
    np.random.PCG64().state = state


def check_resume(config: Config, pt: Path, buf: Any, seed: int) -> int:
    """Resume the checkpoint ``pt`` into a model and env built from the run's ``config`` (and its
    Phase-1 buffer ``buf``), as training would, without training: every check of
    `hbrl.storage.checkpoint.restore_checkpoint` runs. Returns the SAC episodes it holds;
    `hbrl.storage.filecheck.FileCheckError` naming the file otherwise."""
    from hbrl.methods import get_method
    from hbrl.storage.checkpoint import load_checkpoint, restore_checkpoint
    from hbrl.training import run as training

    checkpoint = load_checkpoint(pt)
    m = get_method(config.train.method)
    import torch as th

    with tempfile.TemporaryDirectory(prefix="hbrl-check-") as tmp:
        # restoring sets NumPy's global generator and torch's: this process's come back
        rng, torch_rng = np.random.get_state(), th.get_rng_state()  # noqa: NPY002
        try:
            env, model = training._build(RunDir(tmp), config, m, buf, seed)
            restore_checkpoint(model, env, checkpoint, str(pt.parent))
        finally:
            np.random.set_state(rng)  # noqa: NPY002
            th.set_rng_state(torch_rng)
    return int(checkpoint[1]["episodes_done"])
