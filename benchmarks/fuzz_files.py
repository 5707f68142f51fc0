"""Fuzz the files hbrl reads back: every mutated file ends in exit 0 or 2, quickly and quietly.

The configuration fuzz (`fuzz_config.py`) covers what a user types; this one covers what hbrl
reads back from disk, files it wrote itself and may find damaged, truncated, edited or mixed up:
warm-start buffers, training checkpoints (``step*.pt`` and their ``.replay.npz``), ``lgcp.json``,
final models, ``metrics.csv``, ``eval.csv``, ``run.json``, a run's ``config.toml``, demand
rasters, exported results folders (``runs.json``, the CSVs, carried checkpoints) and a sweep's run
folders. Real files are made once (`prepare`: an explore buffer, unfinished and finished runs of
``sac``, ``hbrl``, ``hbrl_plus`` and ``lgcp``, a sweep and its export with checkpoints); each case
copies what it needs into a fresh folder, mutates one or two files, and runs one command in this
process through `hbrl.cli.main`:

* ``hbrl train --warm-start B`` (a mutated buffer or its metrics sidecar),
* ``hbrl train --resume`` (a mutated checkpoint, replay archive, metrics, eval, run.json, config),
* ``hbrl evaluate RUN`` (a mutated model, metrics, eval, run.json, config),
* ``hbrl sweep E --import DIR`` (a mutated export: manifest, CSVs, configs, carried checkpoints),
* ``hbrl sweep E --export DIR`` (a mutated earlier export it merges with, or mutated run files),
* ``hbrl explore`` with a mutated demand raster.

The mutations: truncation, flipped and zeroed bytes, junk appended, empty and random files,
another file in its place; for arrays, members removed, added or renamed, other dtypes (object
arrays too: pickles), other shapes, NaN, infinities and huge values, headers that lie about the
shape, zip directories that lie about the sizes, a zip bomb; for torch files, tensors and
optimizer states of other shapes, NaN and huge weights, broken RNG states and counters, a replay
archive rewritten with its hash updated (so only the deep checks can refuse it); for CSVs,
columns removed, added, renamed or reordered, rows dropped or repeated, cells that are not
numbers, NaN and huge values, bytes that are not UTF-8, NUL bytes; for JSON and TOML, keys
removed or retyped, paths out of the folder, invalid text, and files of another run's config
(mixed configs). A case fails on an exit code other than 0 or 2, a traceback, a warning other
than the commands' deliberate ones, more than one error line, or its time budget.

    python benchmarks/fuzz_files.py --cases 2000 --workers 2 --out /tmp/hbrl-fuzz-files

The cases are the same every run (case ``i`` draws from ``random.Random(i)``). The test suite runs
a fast subset (tests/test_fuzz_files.py).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import random
import shutil
import statistics
import struct
import sys
import tempfile
import time
import zipfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fuzz_config  # its quiet runner of the fixtures' commands

#: The commands' deliberate warnings, each one "warning:" line: not failures.
DELIBERATE = ("skipping checkpoint", "resumed on another machine", "uses no warm start; ignoring",
              "differs from the config's", "ignoring ")
BUDGET_S = 120.0  #: CPU seconds of one case (this process's threads: a loaded machine's wait
                  #: does not count); its wall time is bounded by `WALL_FACTOR` times that
WALL_FACTOR = 10.0
MEMORY_LIMIT = "2G"

#: The runs of the fixtures: short, so that a case whose files pass every check finishes fast
#: (one SAC episode left to train, of 25 steps, small networks).
FIXTURE_TOML = """preset = "small"
[env]
T = 25
[explore]
K_w = 2
[train]
K = 4
checkpoint_every = 1
hidden = [32, 32]
batch_size = 16
learning_starts = 10
n_critics = 2
offline_updates = 5
bc_epochs = 1
eval_every = 2
eval_episodes = 1
"""
#: Another config, for mixed-up files (another fleet, other networks).
OTHER_TOML = FIXTURE_TOML.replace("[env]\nT = 25", "[env]\nT = 25\nN = 3").replace(
    "hidden = [32, 32]", "hidden = [16]")
METHODS = ("sac", "hbrl", "hbrl_plus", "lgcp")


# -- fixtures -------------------------------------------------------------------------------------

def _quiet(argv: list[str]) -> None:
    fuzz_config._quiet(__import__("hbrl.cli", fromlist=["main"]).main, argv)


def prepare(root: Path) -> dict[str, Path]:
    """The real files the cases mutate (made once; reused when ``root`` holds them)."""
    import warnings

    from hbrl.config import Config
    from hbrl.storage.rundir import RunDir
    from hbrl.sweeps.run import _spec_record
    from hbrl.sweeps.sweep import export, load_experiment
    from hbrl.training import run as training

    root.mkdir(parents=True, exist_ok=True)
    done = root / "ready"
    paths = {name: root / name for name in (
        "config.toml", "other.toml", "buffer.npz", "other_buffer.npz", "unfinished",
        "finished", "experiment.toml", "sweep", "export", "raster.npy", "raster.toml",
        "bomb.npz")}
    if done.is_file():
        return paths
    paths["config.toml"].write_text(FIXTURE_TOML, encoding="utf-8")
    paths["other.toml"].write_text(OTHER_TOML, encoding="utf-8")
    cfg = Config.from_toml(FIXTURE_TOML)
    _quiet(["explore", "--config", str(paths["config.toml"]), "--out", str(paths["buffer.npz"])])
    _quiet(["explore", "--config", str(paths["other.toml"]), "--out",
            str(paths["other_buffer.npz"])])

    def stop_at(k: int) -> Callable[[dict[str, Any]], None]:
        def stop(row: dict[str, Any]) -> None:
            if row["episode"] == k:
                raise KeyboardInterrupt
        return stop

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for method in METHODS:
            c = cfg.override({"train": {"method": method}})
            with contextlib.suppress(training.TrainInterrupted):
                training.train(c, paths["unfinished"] / method, seed=1, on_episode=stop_at(3))
            training.train(c, paths["finished"] / method, seed=1)
        exp_text = ('name = "fz"\npreset = "small"\nmethods = ["lgcp", "sac", "hbrl", "hbrl_plus"]'
                    '\nseeds = 2\nepisodes = 4\n[base]\n'
                    + "\n".join(line if not line.startswith("[") else "[base." + line[1:]
                                for line in FIXTURE_TOML.splitlines()[1:]
                                if not line.startswith("K = ")) + "\n")
        paths["experiment.toml"].write_text(exp_text, encoding="utf-8")
        exp = load_experiment(paths["experiment.toml"])
        for s in exp.runs():  # seed 0 finished, seed 1 interrupted after its third episode
            rd = RunDir(paths["sweep"] / "runs" / s.name)
            rd.path.mkdir(parents=True, exist_ok=True)
            rd.write_spec(_spec_record(exp, s))
            c = s.config.override({"train": {"torch_threads": 1}})
            with contextlib.suppress(training.TrainInterrupted):
                training.train(c, rd.path, seed=s.seed,
                               on_episode=stop_at(3) if s.seed == 1 else None)
        export(exp, paths["sweep"], paths["export"], checkpoints=True)
    np.save(paths["raster.npy"], np.random.default_rng(0).random((20, 20)))
    paths["raster.toml"].write_text(FIXTURE_TOML.replace(
        "[env]\n", f'[env]\ndemand = "raster"\ndemand_file = "{paths["raster.npy"]}"\n'),
        encoding="utf-8")
    _bomb(paths["bomb.npz"])
    done.write_text("1\n")
    return paths


def _bomb(path: Path, nbytes: int = 300 * 2**20) -> None:
    """An archive whose one member (``observations.npy``, a valid header, then zeros) inflates to
    ``nbytes`` from about a thousandth of it: written as a stream, never held."""
    from numpy.lib import format as fmt

    rows = nbytes // 40
    header = io.BytesIO()
    fmt.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (rows, 10)})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf, \
            zf.open("observations.npy", "w", force_zip64=True) as fh:
        fh.write(header.getvalue())
        chunk = bytes(1 << 22)
        left = rows * 40
        while left > 0:
            fh.write(chunk[:min(left, len(chunk))])
            left -= len(chunk)


# -- mutations ------------------------------------------------------------------------------------

HUGE = [1e30, -1e30, 3.4e38, 1e300, 1e12, -7e15]
JUNK: list[Any] = [None, -1, 0, 2**70, -(2**63), 1.5, float("nan"), "x", "../../../etc/passwd",
                   "/tmp", [], [1, "a"], {}, {"a": {"b": []}}, True, "", "0" * 300]


def _binary(rng: random.Random, data: bytes, others: list[bytes]) -> tuple[str, bytes]:
    """A byte-level mutation of any file."""
    n = len(data)
    kind = rng.choice(["truncate", "truncate", "flip", "flip", "flip", "zero", "append",
                       "empty", "random", "other", "prefix"])
    if kind == "truncate" and n:
        return kind, data[:rng.randrange(n)]
    if kind == "flip" and n:
        b = bytearray(data)
        for _ in range(rng.choice([1, 1, 2, 8, 64])):
            b[rng.randrange(n)] ^= 1 << rng.randrange(8)
        return kind, bytes(b)
    if kind == "zero" and n:
        i = rng.randrange(n)
        j = min(n, i + rng.choice([1, 16, 4096, n]))
        return kind, data[:i] + bytes(j - i) + data[j:]
    if kind == "append":
        return kind, data + rng.randbytes(rng.choice([1, 100, 10_000]))
    if kind == "empty":
        return kind, b""
    if kind == "other" and others:
        return kind, rng.choice(others)
    if kind == "prefix":
        return kind, rng.randbytes(rng.choice([1, 30, 1000])) + data
    return "random", rng.randbytes(rng.choice([10, 1000, 100_000]))


def _arrays(data: bytes) -> dict[str, np.ndarray]:
    """The arrays of a (trusted: the fixtures') archive; none when it is no longer one."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError):
        return {}


def _savez(arrays: dict[str, Any], rng: random.Random) -> bytes:
    out = io.BytesIO()
    (np.savez_compressed if rng.random() < 0.5 else np.savez)(out, **arrays)
    return out.getvalue()


def _value_change(rng: random.Random, a: np.ndarray) -> tuple[str, np.ndarray]:
    """Other dtypes, shapes and values of one array."""
    kind = rng.choice(["dtype", "dtype", "shape", "shape", "nan", "inf", "huge", "huge", "zeros",
                       "empty", "scalar", "object", "negative"])
    a = np.array(a)
    if kind == "dtype":
        dt = rng.choice([np.float64, np.float32, np.float16, np.int64, np.int8, np.uint8, np.bool_,
                         np.complex64, "U5", "S3", ">f4", ">f8"])
        with np.errstate(all="ignore"):
            try:
                return f"dtype {np.dtype(dt)}", a.astype(dt)
            except (ValueError, TypeError, OverflowError):
                return "dtype str", a.astype(str)
    if kind == "shape":
        choice = rng.randrange(5)
        if choice == 0 and a.ndim and a.shape[0] > 1:
            return "shape -1 row", a[:-1]
        if choice == 1:
            return "shape +axis", a[..., None]
        if choice == 2 and a.ndim >= 2:
            return "shape transposed", np.ascontiguousarray(a.T)
        if choice == 3 and a.ndim:
            return "shape +row", np.concatenate([a, a[:1]]) if a.shape[0] else a[None]
        return "shape flat", a.reshape(-1)
    if kind in ("nan", "inf", "huge", "negative") and a.size and a.dtype.kind in "fiub":
        b = a.astype(np.float64) if a.dtype.kind in "iub" and kind != "negative" else a.copy()
        flat = b.reshape(-1)
        idx = [rng.randrange(flat.size) for _ in range(rng.choice([1, 3, flat.size]))]
        with np.errstate(all="ignore"):
            if kind == "nan":
                flat[idx] = np.nan
            elif kind == "inf":
                flat[idx] = rng.choice([np.inf, -np.inf])
            elif kind == "huge":
                flat[idx] = rng.choice(HUGE)
            else:
                flat[idx] = -np.abs(flat[idx]) - 1
        return kind, b.astype(a.dtype) if kind == "negative" or a.dtype.kind == "f" else b
    if kind == "zeros":
        return kind, np.zeros_like(a)
    if kind == "empty":
        return kind, a[:0] if a.ndim else np.zeros(0)
    if kind == "scalar":
        return kind, np.array(rng.choice([0, 1.0, np.nan, 1e30]))
    if kind == "object":
        return kind, np.array([None, "x", 1], dtype=object)
    return "zeros", np.zeros_like(a)


def _npz(rng: random.Random, data: bytes, others: list[bytes], bomb: bytes) -> tuple[str, bytes]:
    """A mutation of an ``.npz`` archive: its bytes, its members, or its zip and npy headers."""
    roll = rng.random()
    if roll < 0.3:
        kind, out = _binary(rng, data, others)
        return f"bytes {kind}", out
    if roll < 0.33:
        return "zip bomb", bomb
    arrays = _arrays(data)
    if not arrays:
        return "bytes random", rng.randbytes(100)
    if roll < 0.43:
        return _lying_header(rng, data)
    if roll < 0.5:
        return _lying_directory(rng, data)
    key = rng.choice(sorted(arrays))
    op = rng.random()
    allow = False
    if op < 0.12:
        del arrays[key]
        what = f"member {key} removed"
    elif op < 0.2:
        arrays[rng.choice(["extra", "demo_actions", "observations.x", key + "2"])] = \
            np.zeros((3, 2), np.float32)
        what = "member added"
    elif op < 0.25:
        arrays[key + "_renamed"] = arrays.pop(key)
        what = f"member {key} renamed"
    else:
        what, arrays[key] = _value_change(rng, arrays[key])
        what = f"{key}: {what}"
        allow = arrays[key].dtype.kind == "O"
    out = io.BytesIO()
    if allow:
        np.savez(out, **arrays)  # object arrays: NumPy pickles them
        return what, out.getvalue()
    return what, _savez(arrays, rng)


def _members(data: bytes) -> list[tuple[zipfile.ZipInfo, bytes]]:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return [(i, zf.read(i)) for i in zf.infolist()]


def _rezip(members: list[tuple[str, bytes]], compress: int) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compress) as zf:
        for name, body in members:
            zf.writestr(name, body)
    return out.getvalue()


def _lying_header(rng: random.Random, data: bytes) -> tuple[str, bytes]:
    """One member's ``.npy`` header says another shape or dtype than its data has."""
    from numpy.lib import format as fmt

    members = _members(data)
    k = rng.randrange(len(members))
    info, body = members[k]
    f = io.BytesIO(body)
    try:
        version = fmt.read_magic(f)
        shape, fortran, dtype = (fmt.read_array_header_1_0(f) if version == (1, 0)
                                 else fmt.read_array_header_2_0(f))
    except ValueError:
        return "bytes flip", data
    payload = body[f.tell():]
    lie = rng.randrange(4)
    if lie == 0:
        shape = (rng.choice([10**9, 10**15, 2**40]), *shape[1:])
    elif lie == 1:
        shape = tuple(s * 2 for s in shape) or (2,)
    elif lie == 2:
        dtype = np.dtype(rng.choice(["<f8", "<U100", "<i2", "|b1"]))
    else:
        shape = ()
    head = io.BytesIO()
    fmt.write_array_header_1_0(head, {"descr": fmt.dtype_to_descr(np.dtype(dtype)),
                                      "fortran_order": fortran, "shape": shape})
    parts = [(i.filename, b) for i, b in members]
    parts[k] = (info.filename, head.getvalue() + payload)
    return f"{info.filename}: header lies (shape {shape}, {dtype})", _rezip(parts, info.compress_type)


def _lying_directory(rng: random.Random, data: bytes) -> tuple[str, bytes]:
    """The central directory says another (un)compressed size than the member has."""
    b = bytearray(data)
    at = b.rfind(b"PK\x01\x02")
    if at < 0:
        return "bytes flip", data
    field_at = at + rng.choice([20, 24])  # compressed size, uncompressed size
    value = rng.choice([0, 1, 2**31, 2**32 - 2, struct.unpack_from("<I", b, field_at)[0] * 3])
    struct.pack_into("<I", b, field_at, value % 2**32)
    return f"zip directory size lies ({value})", bytes(b)


def _csv(rng: random.Random, data: bytes) -> tuple[str, bytes]:
    """A mutation of a CSV: columns, rows, cells, bytes."""
    if rng.random() < 0.2:
        kind, out = _binary(rng, data, [])
        return f"bytes {kind}", out
    text = data.decode("utf-8", errors="replace")
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return "empty", b""
    head, body = rows[0], rows[1:]
    kind = rng.choice(["drop column", "add column", "rename column", "swap columns", "drop rows",
                       "repeat row", "shuffle rows", "cell text", "cell nan", "cell huge",
                       "cell empty", "header only", "not utf-8", "nul", "bom", "crlf",
                       "ragged", "episode jump", "episode float"])
    if kind == "drop column" and head:
        j = rng.randrange(len(head))
        rows = [r[:j] + r[j + 1:] for r in rows]
    elif kind == "add column":
        rows = [[*r, "extra" if i == 0 else str(rng.random())] for i, r in enumerate(rows)]
    elif kind == "rename column" and head:
        head[rng.randrange(len(head))] = rng.choice(["", "Reward", "episode ", "x"])
    elif kind == "swap columns" and len(head) > 1:
        i, j = rng.sample(range(len(head)), 2)
        rows = [[*r] for r in rows]
        for r in rows:
            if len(r) > max(i, j):
                r[i], r[j] = r[j], r[i]
    elif kind == "drop rows" and body:
        keep = sorted(rng.sample(range(len(body)), rng.randrange(len(body))))
        rows = [head, *(body[i] for i in keep)]
    elif kind == "repeat row" and body:
        i = rng.randrange(len(body))
        rows = [head, *body[:i + 1], body[i], *body[i + 1:]]
    elif kind == "shuffle rows" and body:
        rng.shuffle(body)
        rows = [head, *body]
    elif kind.startswith("cell") and body:
        r = rng.choice(body)
        if r:
            j = rng.randrange(len(r))
            r[j] = {"cell text": rng.choice(["abc", "1,2", "--", "\x00", "actor"]),
                    "cell nan": rng.choice(["nan", "NaN", "inf", "-inf"]),
                    "cell huge": rng.choice(["1e308", "1e400", "-1e30", str(2**80)]),
                    "cell empty": ""}[kind]
    elif kind == "header only":
        rows = [head]
    elif kind == "episode jump" and body and head and head[0] == "episode":
        body[-1][0] = str(10**6)
    elif kind == "episode float" and body and head and head[0] == "episode":
        body[0][0] = "1.5"
    elif kind == "ragged" and body:
        body[rng.randrange(len(body))].append("9")
    out = io.StringIO()
    csv.writer(out, lineterminator="\r\n" if kind == "crlf" else "\n").writerows(rows)
    raw = out.getvalue().encode("utf-8")
    if kind == "not utf-8":
        raw = raw[:len(raw) // 2] + b"\xff\xfe\xc3" + raw[len(raw) // 2:]
    elif kind == "nul":
        raw = raw.replace(b",", b",\x00", 1)
    elif kind == "bom":
        raw = b"\xef\xbb\xbf" + raw
    return kind, raw


def _json_change(rng: random.Random, value: Any, depth: int = 0) -> tuple[str, Any]:
    if isinstance(value, dict) and value and (depth < 3 or rng.random() < 0.5):
        key = rng.choice(sorted(value))
        op = rng.random()
        if op < 0.25:
            del value[key]
            return f"key {key} removed", value
        if op < 0.6 or not isinstance(value[key], (dict, list)):
            value[key] = rng.choice(JUNK)
            return f"key {key} = {value[key]!r}"[:80], value
        what, value[key] = _json_change(rng, value[key], depth + 1)
        return f"{key}.{what}", value
    if isinstance(value, list) and value:
        i = rng.randrange(len(value))
        if rng.random() < 0.3:
            del value[i]
            return f"[{i}] removed", value
        value[i] = rng.choice(JUNK)
        return f"[{i}] = {value[i]!r}"[:80], value
    return "replaced", rng.choice(JUNK)


def _json(rng: random.Random, data: bytes) -> tuple[str, bytes]:
    roll = rng.random()
    if roll < 0.15:
        kind, out = _binary(rng, data, [])
        return f"bytes {kind}", out
    if roll < 0.2:
        return "deep", ("[" * 100_000 + "]" * 100_000).encode()
    try:
        value = json.loads(data)
    except ValueError:
        return "bytes random", rng.randbytes(50)
    what, value = _json_change(rng, value)
    return what, json.dumps(value).encode()


def _toml(rng: random.Random, data: bytes, other: bytes) -> tuple[str, bytes]:
    roll = rng.random()
    if roll < 0.35:
        return "another run's config (mixed)", other
    if roll < 0.5:
        kind, out = _binary(rng, data, [])
        return f"bytes {kind}", out
    text = data.decode("utf-8", errors="replace")
    line = rng.choice(["hidden = [8]", "N = 3", 'method = "sac"', "K = 1000000", "T = 0",
                       "n_critics = 9", "buffer_size = 7", "oops = 1", 'observation = "map"'])
    key = line.split(" = ")[0]
    lines = [x for x in text.splitlines() if not x.startswith(f"{key} = ")]
    section = {"hidden": "[train]", "method": "[train]", "K": "[train]", "n_critics": "[train]",
               "buffer_size": "[train]", "N": "[env]", "T": "[env]", "observation": "[env]",
               "oops": "[env]"}[key]
    if section in lines:
        lines.insert(lines.index(section) + 1, line)
    return f"config {line}", ("\n".join(lines) + "\n").encode()


# -- torch files ------------------------------------------------------------------------------------

def _pt(rng: random.Random, data: bytes, others: list[bytes]) -> tuple[str, bytes]:
    """A mutation of a torch file (a checkpoint's ``.pt`` or a model): bytes, or its tensors,
    optimizer states and counters, saved again as a consistent file."""
    import torch as th

    if rng.random() < 0.35:
        kind, out = _binary(rng, data, others)
        return f"bytes {kind}", out
    try:
        blob = th.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception:  # another mutation of this case broke it already
        kind, out = _binary(rng, data, others)
        return f"bytes {kind} (already mutated)", out
    what = _blob_change(rng, blob)
    out = io.BytesIO()
    th.save(blob, out)
    return what, out.getvalue()


def _tensor_change(rng: random.Random, t: Any) -> tuple[str, Any]:
    import torch as th

    if not isinstance(t, th.Tensor):
        return "replaced", rng.choice(JUNK[:8])
    kind = rng.choice(["nan", "inf", "huge", "shape", "shape", "dtype", "scalar"])
    t = t.clone()
    if kind in ("nan", "inf", "huge") and t.is_floating_point() and t.numel():
        flat = t.reshape(-1)
        flat[rng.randrange(flat.numel())] = {"nan": math.nan, "inf": math.inf,
                                             "huge": rng.choice(HUGE[:3])}[kind]
        return kind, t
    if kind == "shape" and t.dim():
        return "shape", th.cat([t, t[:1]]) if t.shape[0] else t[None]
    if kind == "dtype":
        return "dtype", t.to(rng.choice([th.float64, th.int64, th.float16]))
    return "scalar", th.tensor(rng.choice([0.0, 1.0, -1.0]))


def _blob_change(rng: random.Random, blob: dict[str, Any]) -> str:
    keys = sorted(blob)
    key = rng.choice(keys)
    roll = rng.random()
    if roll < 0.1:
        del blob[key]
        return f"{key} removed"
    if key == "state_json" and isinstance(blob[key], str):
        state = json.loads(blob[key])
        what, state = _json_change(rng, state)
        blob[key] = json.dumps(state)
        return f"state_json {what}"
    if key == "format":
        blob[key] = rng.choice(["hbrl-checkpoint-0", "hbrl-model-1", "", 5])
        return f"format {blob[key]!r}"
    value = blob[key]
    if isinstance(value, dict):  # a state_dict or an optimizer's
        if "state" in value and "param_groups" in value:
            if rng.random() < 0.5 and value["param_groups"]:
                g = value["param_groups"][0]
                k = rng.choice(["lr", "betas", "eps", "weight_decay", "params"])
                g[k] = rng.choice([math.nan, -1.0, (2.0, 0.9), [], 1e30, [0, 1, 2, 99]])
                return f"{key}.param_groups.{k} = {g[k]!r}"
            if value["state"]:
                sk = rng.choice(sorted(value["state"]))
                inner = value["state"][sk]
                if isinstance(inner, dict) and inner:
                    ik = rng.choice(sorted(inner))
                    what, inner[ik] = _tensor_change(rng, inner[ik])
                    return f"{key}.state[{sk}].{ik}: {what}"
            value["state"] = {}
            return f"{key}.state emptied"
        if value:
            k = rng.choice(sorted(value))
            if rng.random() < 0.15:
                value[k + ".extra" if rng.random() < 0.5 else k.replace(".", "_")] = value.pop(k)
                return f"{key}.{k} renamed"
            what, value[k] = _tensor_change(rng, value[k])
            return f"{key}.{k}: {what}"
    what, blob[key] = _tensor_change(rng, value)
    return f"{key}: {what}"


def _consistent_replay(rng: random.Random, pt: Path, bomb: bytes) -> str:
    """Mutate a checkpoint's replay arrays and update the hash its ``.pt`` keeps, so the archive
    passes the hash check and only the checks of its contents can refuse it."""
    import hashlib

    import torch as th

    try:  # another mutation of this case may have broken the checkpoint already
        blob = th.load(pt, map_location="cpu", weights_only=True)
        state = json.loads(blob["state_json"])
    except Exception as exc:  # the harness reads a file the case broke
        return f"replay+hash: not applied, {pt.name} already mutated ({type(exc).__name__})"
    npz = pt.parent / state["replay_file"]
    what, data = _npz(rng, npz.read_bytes(), [], bomb)
    npz.write_bytes(data)
    state["replay_sha256"] = hashlib.sha256(data).hexdigest()
    blob["state_json"] = json.dumps(state)
    out = io.BytesIO()
    th.save(blob, out)
    pt.write_bytes(out.getvalue())
    return f"replay rewritten with its hash: {what}"


# -- cases ------------------------------------------------------------------------------------------

@dataclass
class Case:
    index: int
    target: str
    argv: list[str] = field(default_factory=list)
    mutations: list[str] = field(default_factory=list)


def _mutate_file(rng: random.Random, path: Path, fx: dict[str, Path], others: list[Path]) -> str:
    """Mutate ``path`` in place by its kind; returns what was done."""
    data = path.read_bytes() if path.is_file() else b""
    other_bytes = [p.read_bytes() for p in others if p.is_file() and p != path][:3]
    bomb = fx["bomb.npz"].read_bytes() if rng.random() < 0.2 else b""
    name = path.name
    if name.endswith(".npz") or name.endswith(".npy"):
        if name.endswith(".npy"):
            what, out = _npy(rng, data, other_bytes)
        else:
            what, out = _npz(rng, data, other_bytes, bomb or fx["bomb.npz"].read_bytes())
    elif name.endswith(".pt"):
        what, out = _pt(rng, data, other_bytes)
    elif name.endswith(".csv"):
        what, out = _csv(rng, data)
    elif name.endswith(".json"):
        what, out = _json(rng, data)
    elif name.endswith(".toml"):
        what, out = _toml(rng, data, fx["other.toml"].read_bytes())
    else:
        what, out = _binary(rng, data, other_bytes)
    if rng.random() < 0.03:
        path.unlink(missing_ok=True)
        return f"{path.name}: removed"
    path.write_bytes(out)
    return f"{path.name}: {what}"


def _npy(rng: random.Random, data: bytes, others: list[bytes]) -> tuple[str, bytes]:
    if rng.random() < 0.4:
        kind, out = _binary(rng, data, others)
        return f"bytes {kind}", out
    a = np.load(io.BytesIO(data), allow_pickle=False)
    what, a = _value_change(rng, a)
    out = io.BytesIO()
    np.save(out, a, allow_pickle=a.dtype.kind == "O")
    return what, out.getvalue()


#: What the cases feed, with how often: ``hbrl train --warm-start``, ``--resume``, ``hbrl
#: evaluate``, ``hbrl sweep --import``, ``--export``, ``hbrl explore`` with a raster.
TARGETS = {"warm_start": 4, "resume": 10, "evaluate": 4, "import": 5, "export": 3, "raster": 1}


def target_of(i: int) -> str:
    """The target of case ``i`` (its first draw)."""
    return random.Random(i).choices(list(TARGETS), weights=list(TARGETS.values()))[0]


def build_case(i: int, fx: dict[str, Path], tmp: Path) -> Case:
    """Case ``i``: its files copied into ``tmp`` and mutated, and its command line."""
    rng = random.Random(i)
    target = rng.choices(list(TARGETS), weights=list(TARGETS.values()))[0]
    case = Case(i, target)
    if target == "warm_start":
        for f in fx["buffer.npz"].parent.glob("buffer.*"):
            shutil.copy(f, tmp / f.name)
        buf = tmp / "buffer.npz"
        if rng.random() < 0.15:
            shutil.copy(fx["other_buffer.npz"], buf)
            case.mutations.append("buffer.npz: another config's buffer (mixed)")
        elif rng.random() < 0.2:
            case.mutations.append(_mutate_file(rng, tmp / "buffer.metrics.csv", fx, []))
        else:
            case.mutations.append(_mutate_file(rng, buf, fx, [fx["other_buffer.npz"]]))
        method = rng.choice(["hbrl", "hbrl", "buffer_only", "belief_only", "bc", "hbrl_plus"])
        case.argv = ["train", "--config", str(fx["config.toml"]), "--warm-start", str(buf),
                     "--method", method, "--episodes", "3", "--out", str(tmp / "run")]
    elif target == "resume":
        method = rng.choice(METHODS)
        run = tmp / "run"
        shutil.copytree(fx["unfinished"] / method, run)
        files = _resume_targets(run, method)
        for _ in range(1 if rng.random() < 0.85 else 2):
            what = rng.choice(files)
            if what == "replay+hash":
                pts = sorted((run / "checkpoints").glob("step*.pt"))
                case.mutations.append(_consistent_replay(rng, pts[-1], fx["bomb.npz"].read_bytes()))
            elif what == "mixed checkpoint":
                other = rng.choice([m for m in METHODS if m not in (method, "lgcp")])
                shutil.rmtree(run / "checkpoints")
                shutil.copytree(fx["unfinished"] / other / "checkpoints", run / "checkpoints")
                case.mutations.append(f"checkpoints of a {other} run (mixed)")
            elif what == "all checkpoints":
                for p in sorted((run / "checkpoints").iterdir()):
                    case.mutations.append(_mutate_file(rng, p, fx, []))
            else:
                case.mutations.append(_mutate_file(rng, run / what, fx, []))
        case.argv = ["train", "--resume", "--out", str(run)]
    elif target == "evaluate":
        method = rng.choice(METHODS)
        run = tmp / "run"
        shutil.copytree(fx["finished"] / method, run)
        files = ["metrics.csv", "eval.csv", "run.json", "config.toml"] + (
            ["model.pt"] * 4 if method != "lgcp" else [])
        case.mutations.append(_mutate_file(rng, run / rng.choice(files), fx,
                                           [fx["finished"] / m / "model.pt" for m in METHODS]))
        case.argv = ["evaluate", str(run), "--episodes", rng.choice(["0", "1"]),
                     "--reference-episodes", "0", "--out", str(tmp / "ev")]
    elif target in ("import", "export"):
        export = tmp / "export"
        shutil.copytree(fx["export"], export)
        sweep = tmp / "sw"
        if target == "export":
            shutil.copytree(fx["sweep"], sweep)
        pool = [p for p in export.rglob("*") if p.is_file()]
        if target == "export" and rng.random() < 0.4:
            pool = [p for p in sweep.rglob("*") if p.is_file() and p.name != ".claim"]
        manifest = export / "runs.json"
        for _ in range(1 if rng.random() < 0.8 else 2):
            p = manifest if rng.random() < 0.3 and manifest.is_file() else rng.choice(pool)
            case.mutations.append(str(p.relative_to(tmp)) + " -> " + _mutate_file(rng, p, fx, [])
                                  .split(": ", 1)[-1])
        case.argv = ["sweep", str(fx["experiment.toml"]), "--out", str(sweep), "--no-report",
                     "--reference-episodes", "0", "--eval-episodes", "0"]
        if target == "import":
            case.argv += ["--import", str(export)]
            if rng.random() < 0.5:
                case.argv += ["--export", str(tmp / "again")] + (
                    ["--export-checkpoints"] if rng.random() < 0.5 else [])
        else:
            case.argv += ["--export", str(export)] + (
                ["--export-checkpoints"] if rng.random() < 0.5 else [])
        if rng.random() < 0.93:  # most cases only import and export; some run what is left
            case.argv.append("--no-run")
    else:
        raster = tmp / "raster.npy"
        shutil.copy(fx["raster.npy"], raster)
        case.mutations.append(_mutate_file(rng, raster, fx, []))
        toml = tmp / "raster.toml"
        toml.write_text(fx["raster.toml"].read_text().replace(str(fx["raster.npy"]), str(raster)))
        case.argv = ["explore", "--config", str(toml), "--episodes", "1", "--out",
                     str(tmp / "b.npz")]
    return case


def _resume_targets(run: Path, method: str) -> list[str]:
    """What of an unfinished run a case mutates (names relative to the run folder, or one of
    the composite mutations)."""
    ck = sorted(str(p.relative_to(run)) for p in (run / "checkpoints").iterdir())
    out = ["metrics.csv", "eval.csv", "run.json", "config.toml"]
    if method == "lgcp":
        return out + ck * 3
    newest = [c for c in ck if c.startswith(f"checkpoints/{Path(ck[-1]).name.split('.')[0]}")]
    out += newest * 3 + ["replay+hash"] * 4 + ["mixed checkpoint", "all checkpoints"]
    if (run / "buffer.npz").is_file():
        out += ["buffer.npz", "buffer.metrics.csv"]
    return out


# -- running ------------------------------------------------------------------------------------------

@dataclass
class Outcome:
    code: int | str
    seconds: float  #: wall time
    cpu_s: float  #: CPU time of this process (every thread)
    problem: str | None
    stderr: str


Budget = fuzz_config.Budget


def _run(main: Callable[[list[str]], None], argv: list[str], budget: float
         ) -> tuple[int | str, float, float, str, str]:
    """``main(argv)`` in this process with ``budget`` CPU seconds (and `WALL_FACTOR` times as
    many wall seconds): ``(exit code or "timeout", wall s, CPU s, stderr, stdout)``."""
    return fuzz_config.run_main(main, argv, budget * WALL_FACTOR, cpu_budget=budget)


def _problem(code: int | str, stderr: str, stdout: str) -> str | None:
    return fuzz_config.problem(code, stderr, stdout, DELIBERATE)


def run_case(i: int, fx: dict[str, Path], budget: float = BUDGET_S) -> tuple[Case, Outcome]:
    from hbrl.cli import main

    tmp = Path(tempfile.mkdtemp(prefix="hbrl-fuzzf-"))
    try:
        try:
            case = build_case(i, fx, tmp)
        except Exception as exc:  # a harness bug: reported, not a crash
            case = Case(i, target_of(i), [], [])
            return case, Outcome(-1, 0.0, 0.0, f"harness: {type(exc).__name__}: {exc}"[:300], "")
        code, wall, cpu, stderr, stdout = _run(main, case.argv, budget)
        return case, Outcome(code, wall, cpu, _problem(code, stderr, stdout), stderr[-3000:])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _warm_imports() -> None:
    """Import what the commands import lazily, once: a case stopped by its budget in the middle
    of an import would leave a module half made for the cases after it."""
    import torch._dynamo  # noqa: F401  # torch imports it on first use of some functions

    import hbrl.results.evaluation
    import hbrl.results.report
    import hbrl.sweeps.sweep
    import hbrl.training.run  # noqa: F401


def fuzz(cases: range | list[int], fx: dict[str, Path], budget: float = BUDGET_S,
         on_case: Callable[[Case, Outcome], None] | None = None) -> list[tuple[Case, Outcome]]:
    os.environ.setdefault("HBRL_MEMORY_LIMIT", MEMORY_LIMIT)
    _warm_imports()
    out = []
    for i in cases:
        case, res = run_case(i, fx, budget)
        out.append((case, res))
        if on_case is not None:
            on_case(case, res)
    return out


def summary(results: list[tuple[Case, Outcome]]) -> dict[str, Any]:
    times = [r.seconds for _, r in results]
    cpu = [r.cpu_s for _, r in results]
    by: dict[str, Counter[str]] = {}
    for c, r in results:
        by.setdefault(c.target, Counter())[str(r.code)] += 1
    return {"cases": len(results), "exit_codes": dict(Counter(str(r.code) for _, r in results)),
            "by_target": {k: dict(v) for k, v in sorted(by.items())},
            "median_s": statistics.median(times) if times else 0.0,
            "max_s": max(times) if times else 0.0, "total_s": sum(times),
            "cpu_median_s": statistics.median(cpu) if cpu else 0.0,
            "cpu_max_s": max(cpu) if cpu else 0.0, "cpu_total_s": sum(cpu),
            "times": times, "cpu": cpu, "targets": [c.target for c, _ in results],
            "codes": [str(r.code) for _, r in results],
            "failures": [{"case": c.index, "problem": r.problem, "target": c.target,
                          "argv": c.argv, "mutations": c.mutations, "stderr": r.stderr}
                         for c, r in results if r.problem]}


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--cases", type=int, default=2000)
    ap.add_argument("--first", type=int, default=0, help="index of the first case")
    ap.add_argument("--out", type=Path, default=Path("/tmp/hbrl-fuzz-files"))
    ap.add_argument("--budget", type=float, default=BUDGET_S, help="seconds per case")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--shard", type=int, default=-1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    fx = prepare(args.out / "fixtures")
    if args.workers > 1 and args.shard < 0:
        _parallel(args)
        return
    shard = max(args.shard, 0)
    step = args.workers if args.shard >= 0 else 1
    t0 = time.perf_counter()

    def progress(case: Case, r: Outcome) -> None:
        if r.problem or case.index % 50 == 0 or r.seconds > 30:
            print(f"[{case.index}] {time.perf_counter() - t0:.0f} s {case.target}: exit {r.code} "
                  f"in {r.seconds:.1f} s" + (f" PROBLEM {r.problem}: {case.mutations} "
                                            f"{r.stderr.strip()[-400:]!r}" if r.problem else ""),
                  flush=True)

    results = fuzz(range(args.first + shard, args.first + args.cases, step), fx, args.budget,
                   progress)
    s = summary(results)
    name = f"shard{args.shard}.json" if args.shard >= 0 else "summary.json"
    (args.out / name).write_text(json.dumps(s, indent=1, default=str) + "\n")
    if args.shard < 0:
        _report(s, args.out)


def _report(s: dict[str, Any], out: Path) -> None:
    print(json.dumps({k: v for k, v in s.items() if k not in ("failures", "times", "cpu",
                                                              "targets", "codes")}, indent=1))
    print(f"{len(s['failures'])} failures; details in {out / 'summary.json'}")
    sys.exit(1 if s["failures"] else 0)


def _parallel(args: argparse.Namespace) -> None:
    import subprocess

    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, __file__, "--cases", str(args.cases), "--first",
                               str(args.first), "--out", str(args.out), "--budget",
                               str(args.budget), "--workers", str(args.workers), "--shard",
                               str(k)]) for k in range(args.workers)]
    for p in procs:
        p.wait()
    parts = [json.loads((args.out / f"shard{k}.json").read_text()) for k in range(args.workers)]
    times = [t for p in parts for t in p["times"]]
    cpu = [t for p in parts for t in p["cpu"]]
    by: dict[str, Counter[str]] = {}
    for p in parts:
        for target, code in zip(p["targets"], p["codes"], strict=True):
            by.setdefault(target, Counter())[code] += 1
    s = {"cases": len(times), "workers": args.workers,
         "exit_codes": dict(Counter(c for p in parts for c in p["codes"])),
         "by_target": {k: dict(v) for k, v in sorted(by.items())},
         "median_s": statistics.median(times), "max_s": max(times), "total_s": sum(times),
         "cpu_median_s": statistics.median(cpu), "cpu_max_s": max(cpu), "cpu_total_s": sum(cpu),
         "wall_s": time.perf_counter() - t0, "times": times, "cpu": cpu,
         "targets": [t for p in parts for t in p["targets"]],
         "codes": [c for p in parts for c in p["codes"]],
         "failures": [f for p in parts for f in p["failures"]]}
    (args.out / "summary.json").write_text(json.dumps(s, indent=1, default=str) + "\n")
    _report(s, args.out)


if __name__ == "__main__":
    main()
