"""Checkpoints and the final model: torch weights-only files and ``.npz`` arrays, never pickles.

A checkpoint ``stepNNNNNNNNN`` (N = env steps of the run) is two files in the run's checkpoint
folder (`hbrl.storage.rundir.RunDir.checkpoints_dir`): ``.replay.npz`` (the replay arrays, the demo buffer
of ``hbrl_plus`` included, and counters) written first, then ``.pt``, a ``torch.save`` dict of
tensors and state_dicts (policy, optimizers, ``log_ent_coef``, torch's RNG) with a JSON string of
counters and RNG states (NumPy's global generator, which SB3 samples with, the action space, the
env, the thinning generator, the planner's) and the npz's SHA-256. A checkpoint is complete once its
``.pt`` loads and the npz matches; the newest `KEEP_CHECKPOINTS` are kept. Loading uses
``torch.load(weights_only=True)`` and ``np.load(allow_pickle=False)`` only.

Nothing read back is believed before it is checked (`hbrl.storage.filecheck`): the ``.pt`` file's zip
records pass their CRCs before ``torch.load`` reads them, the npz its hash and every array header
before an array is allocated; `restore_checkpoint` then checks (`hbrl.storage.checkpoint_checks`) that
every tensor, optimizer state, RNG state and replay array fits the run being resumed (shapes,
dtypes, finite values, actions in [-1, 1], rewards within the config's bound, observations within
the observation space) before training touches it. A checkpoint that fails is a
`hbrl.errors.FileCheckError` naming the file and what is wrong (exit code 2 on the command line),
never a crash in the middle of training.

A write that fails (a full disk) leaves the checkpoints that were complete before it: the new
checkpoint's replay file is removed again, and `kept_message` says which checkpoint a resume
continues from.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray
from stable_baselines3 import SAC

from hbrl.errors import FileCheckError, OutputError
from hbrl.storage.checkpoint_checks import (
    MAX_PARAMETER,
    REPLAY_SUFFIX,
    _bad,
    _check_replay,
    _check_state,
    _finite_tensors,
    _generator_state,
    _load_optimizer,
    _torch_file,
)
from hbrl.storage.filecheck import inspect_npz, read_npz, sha256_file
from hbrl.storage.io import atomic_write, json_loads

__all__ = [
    "CHECKPOINT_FORMAT", "KEEP_CHECKPOINTS", "MAX_PARAMETER", "MODEL_FORMAT", "REPLAY_SUFFIX",
    "Checkpoint", "check_progress",
    "checkpoint_files", "episodes_covered", "kept_message", "latest_checkpoint", "load_checkpoint",
    "load_model_blob", "load_planner_checkpoint", "newest_complete", "restore_checkpoint",
    "save_checkpoint", "save_model",
]

CHECKPOINT_FORMAT = "hbrl-checkpoint-1"
MODEL_FORMAT = "hbrl-model-1"
KEEP_CHECKPOINTS = 2  #: complete SAC checkpoints kept (the newest ones)

#: ``(blob, state, replay arrays)``: the ``.pt`` dict, its JSON counters, the npz arrays
Checkpoint = tuple[dict[str, Any], dict[str, Any], dict[str, NDArray[Any]]]


def _rng_json(state: tuple[Any, ...]) -> list[Any]:
    name, keys, pos, has_gauss, cached = state
    return [name, np.asarray(keys).tolist(), int(pos), int(has_gauss), float(cached)]


def _rng_tuple(state: list[Any]) -> tuple[Any, ...]:
    name, keys, pos, has_gauss, cached = state
    return name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached


def _planner_rng(env: Any) -> Any:
    rng = getattr(getattr(env, "planner", None), "rng", None)
    return rng.bit_generator.state if rng is not None else None


def save_checkpoint(folder: Path, model: SAC, env: Any, counters: dict[str, Any],
                    *, boundary: bool) -> Path:
    """Write ``stepNNNNNNNNN.replay.npz`` then ``stepNNNNNNNNN.pt`` into ``folder``, each
    atomically, and prune older checkpoints. ``env`` is the run's `hbrl.training.run.TrainEnv`;
    ``boundary`` says the next step starts a new episode (its env RNG state is then the one the
    next reset starts from, so a resume is bit-identical). A write that fails (`OutputError`, a
    full disk) removes this checkpoint's replay file again (unless a complete checkpoint of the
    same name uses it) and leaves the older checkpoints as they were."""
    rb: Any = model.replay_buffer
    name = f"step{model.num_timesteps:09d}"
    replay_path, pt_path = folder / f"{name}{REPLAY_SUFFIX}", folder / f"{name}.pt"
    data = io.BytesIO()
    np.savez(data, **rb.to_arrays())
    replay = data.getvalue()
    had_pt = pt_path.is_file()
    try:
        atomic_write(replay_path, replay)
        env_rng = env.rng_before_reset if boundary else None
        state = {
            **counters, "num_timesteps": model.num_timesteps, "n_updates": model._n_updates,
            "episode_num": model._episode_num, "boundary": boundary,
            # SB3 samples with NumPy's global generator; get_state() is the legacy tuple
            "np_global_rng": _rng_json(np.random.get_state()),  # type: ignore[arg-type]  # noqa: NPY002
            "action_space_rng": model.action_space.np_random.bit_generator.state,
            "env_rng": env_rng or env.unwrapped.np_random.bit_generator.state,
            "thin_rng": rb.rng.bit_generator.state, "planner_rng": _planner_rng(env),
            "replay_file": replay_path.name, "replay_sha256": hashlib.sha256(replay).hexdigest(),
            "learner": model.extra_state() if hasattr(model, "extra_state") else {},
        }
        blob: dict[str, Any] = {
            "format": CHECKPOINT_FORMAT, "state_json": json.dumps(state),
            "policy": model.policy.state_dict(),
            "actor_optimizer": model.actor.optimizer.state_dict(),
            "critic_optimizer": model.critic.optimizer.state_dict(),
            "torch_rng": th.get_rng_state(),
        }
        if model.ent_coef_optimizer is not None:  # automatic temperature (not a fixed ent_coef)
            assert model.log_ent_coef is not None  # SB3 makes both together
            blob["ent_coef_optimizer"] = model.ent_coef_optimizer.state_dict()
            blob["log_ent_coef"] = model.log_ent_coef.detach().clone()
        out = io.BytesIO()
        th.save(blob, out)
        path = atomic_write(pt_path, out.getvalue())
    except OutputError:
        if not had_pt:  # a replay file no complete checkpoint refers to
            replay_path.unlink(missing_ok=True)
        raise
    for old in sorted(folder.glob("step*.pt"))[:-KEEP_CHECKPOINTS]:
        old.unlink(missing_ok=True)
        (folder / f"{old.stem}{REPLAY_SUFFIX}").unlink(missing_ok=True)
    return path


def kept_message(run_dir: Path) -> str:
    """What a failed write leaves to resume from, and how: for the message of the error."""
    folder = Path(run_dir) / "checkpoints"
    newest = sorted(folder.glob("step*.pt"))[-1:] if folder.is_dir() else []
    lgcp = folder / "lgcp.json"
    if newest:
        what = f"the last complete checkpoint ({newest[0].name}) is kept"
    elif lgcp.is_file():
        what = f"the last complete checkpoint ({lgcp.name}) is kept"
    else:
        what = "no checkpoint was written yet (a resume starts Phase 2 again)"
    return f"{what}; once there is room again, resume with: hbrl train --out {run_dir} --resume"


# -- reading: every field checked before it is used ------------------------------------------------

def _blob_and_state(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """A checkpoint's ``.pt`` dict and its JSON counters, every field checked, and its replay
    file's hash (read in chunks: no array is read)."""
    blob = _torch_file(path, "checkpoint")
    if blob.get("format") != CHECKPOINT_FORMAT:
        raise _bad(path, "not an hbrl checkpoint")
    if not isinstance(blob.get("state_json"), str):
        raise _bad(path, "state_json missing")
    try:
        raw = json_loads(blob["state_json"])
    except ValueError as exc:
        raise _bad(path, f"state_json: not valid JSON ({exc})") from None
    state = _check_state(path, raw)
    for key in ("policy", "actor_optimizer", "critic_optimizer"):
        if not isinstance(blob.get(key), dict):
            raise _bad(path, f"{key} missing")
    if not isinstance(blob.get("torch_rng"), th.Tensor):
        raise _bad(path, "torch_rng missing")
    replay_path = path.parent / state["replay_file"]
    try:
        digest = sha256_file(replay_path)
    except OSError:
        raise _bad(replay_path, "missing replay arrays") from None
    if digest != state["replay_sha256"]:
        raise _bad(replay_path, "does not match its checkpoint")
    return blob, state


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint and check it is complete; ``(blob, state, replay arrays)`` or
    `FileCheckError` (a ``ValueError``) naming the file."""
    path = Path(path)
    blob, state = _blob_and_state(path)
    arrays = read_npz(path.parent / state["replay_file"])
    return blob, state, arrays


def checkpoint_files(folder: Path) -> list[Path]:
    """The ``.pt`` files of a checkpoint folder, newest first."""
    return sorted(Path(folder).glob("step*.pt"), reverse=True) if Path(folder).is_dir() else []


def latest_checkpoint(folder: Path) -> Checkpoint | None:
    """The newest complete checkpoint in ``folder``; ``None`` when there is none. A damaged
    newer one is skipped with a warning naming it (the run goes on from the one before it);
    when none of them can be read, the newest one's `FileCheckError` is raised: the run's
    progress is not thrown away unasked (delete the folder to start Phase 2 again)."""
    files = checkpoint_files(folder)
    errors: list[FileCheckError] = []
    for path in files:
        try:
            found = load_checkpoint(path)
        except FileCheckError as exc:
            errors.append(exc)
            continue
        for skipped in errors:
            warnings.warn(f"skipping checkpoint: {skipped}", stacklevel=2)
        return found
    if errors:
        more = (f" (and the {len(errors) - 1} older one(s) cannot be read either)"
                if len(errors) > 1 else "")
        raise FileCheckError(f"{errors[0]}{more}; delete {Path(folder)} to run Phase 2 again "
                             f"from its start")
    return None


def newest_complete(folder: Path) -> tuple[Path, dict[str, Any]] | None:
    """The newest complete checkpoint of ``folder`` (its ``.pt`` file and JSON counters), found
    without reading its arrays (the hash and the array headers are checked); ``None`` when
    there is none."""
    for path in checkpoint_files(folder):
        try:
            _, state = _blob_and_state(path)
            inspect_npz(path.parent / state["replay_file"])
        except FileCheckError:
            continue
        return path, state
    return None


def episodes_covered(folder: Path) -> int | None:
    """The episodes done that the newest complete checkpoint of ``folder`` holds (SAC episodes;
    for ``lgcp.json`` the planner's), read without loading its arrays; ``None`` when there is
    none that can be read."""
    lgcp = Path(folder) / "lgcp.json"
    if lgcp.is_file():
        try:
            done = json_loads(lgcp.read_text(encoding="utf-8")).get("episodes_done")
        except (OSError, ValueError, AttributeError):
            return None
        return done if isinstance(done, int) and not isinstance(done, bool) and done >= 0 \
            else None
    found = newest_complete(folder)
    return None if found is None else int(found[1]["episodes_done"])


def restore_checkpoint(model: SAC, env: Any, checkpoint: Checkpoint, where: str) -> None:
    """Put a checkpoint back into a freshly built model and `hbrl.training.run.TrainEnv`, after
    checking that every part of it fits them (`FileCheckError` naming the file otherwise)."""
    blob, state, arrays = checkpoint
    path = Path(where) / f"{state['replay_file'][:-len(REPLAY_SUFFIX)]}.pt"
    replay_path = Path(where) / state["replay_file"]
    _finite_tensors(path, "policy", blob["policy"], MAX_PARAMETER)
    _check_replay(replay_path, model, env, arrays)
    _generator_state(path, "state_json: env_rng", state["env_rng"],
                     env.unwrapped.np_random.bit_generator)
    _generator_state(path, "state_json: action_space_rng", state["action_space_rng"],
                     model.action_space.np_random.bit_generator)
    rb: Any = model.replay_buffer
    _generator_state(path, "state_json: thin_rng", state["thin_rng"], rb.rng.bit_generator)
    planner_rng = getattr(getattr(env, "planner", None), "rng", None)
    if planner_rng is not None and state.get("planner_rng") is not None:
        _generator_state(path, "state_json: planner_rng", state["planner_rng"],
                         planner_rng.bit_generator)
    select = getattr(model, "select_rng", None)
    learner = state.get("learner", {})
    if select is not None and "select_rng" in learner:
        _generator_state(path, "state_json: learner.select_rng", learner["select_rng"],
                         select.bit_generator)
    for key in ("actor_updates",):
        v = learner.get(key, 0)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise _bad(path, f"state_json: learner.{key} must be an integer >= 0, got {v!r}")
    torch_rng = blob["torch_rng"]
    if torch_rng.dtype != th.uint8 or torch_rng.shape != th.get_rng_state().shape:
        raise _bad(path, "torch_rng: not torch's CPU generator state")

    def apply(what: str, fn: Callable[[], Any]) -> None:
        try:
            fn()
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError,
                OverflowError) as exc:
            why = (str(exc).splitlines() or [type(exc).__name__])[0][:300]
            raise _bad(path, f"{what}: does not fit the run ({why})") from None

    apply("policy", lambda: model.policy.load_state_dict(blob["policy"]))
    _load_optimizer(path, "actor_optimizer", model.actor.optimizer, blob["actor_optimizer"])
    _load_optimizer(path, "critic_optimizer", model.critic.optimizer, blob["critic_optimizer"])
    if model.ent_coef_optimizer is not None:
        assert model.log_ent_coef is not None  # SB3 makes both together
        log_ent = blob.get("log_ent_coef")
        if not isinstance(log_ent, th.Tensor) or log_ent.shape != model.log_ent_coef.shape:
            raise _bad(path, "log_ent_coef: missing or of another shape (the run learns its "
                             "temperature)")
        _finite_tensors(path, "log_ent_coef", log_ent, 80.0)  # exp() stays a float32
        _load_optimizer(path, "ent_coef_optimizer", model.ent_coef_optimizer,
                        blob.get("ent_coef_optimizer"))
        with th.no_grad():
            model.log_ent_coef.copy_(log_ent)
    apply("replay arrays", lambda: rb.load_arrays(arrays, str(replay_path)))
    rb.rng.bit_generator.state = state["thin_rng"]
    model.num_timesteps = state["num_timesteps"]
    model._n_updates = state["n_updates"]
    model._episode_num = state["episode_num"]
    apply("np_global_rng", lambda: np.random.set_state(_rng_tuple(state["np_global_rng"])))  # noqa: NPY002
    model.action_space.np_random.bit_generator.state = state["action_space_rng"]
    apply("torch_rng", lambda: th.set_rng_state(torch_rng))
    if planner_rng is not None and state.get("planner_rng") is not None:
        planner_rng.bit_generator.state = state["planner_rng"]
    if hasattr(model, "load_extra_state"):
        apply("learner", lambda: model.load_extra_state(learner))
    env.restore(state["env_rng"])


def check_progress(metrics_path: Path, rows: list[dict[str, Any]], before: int, done: int,
                   total: int, where: Path | str) -> None:
    """A checkpoint's ``done`` episodes (after ``before`` Phase-1 ones) lie within the run's
    ``total`` and its metrics hold episodes 1 to ``before + done`` in order, which the resumed
    run keeps: otherwise its metrics would have a gap or a repeat. `FileCheckError` naming the
    file that does not fit."""
    if done > total:
        raise _bad(where, f"holds {done} episodes, more than the run's {total}")
    kept = before + done
    episodes = [r.get("episode") for r in rows[:kept]]
    if episodes != list(range(1, kept + 1)):
        have = f"episodes up to {episodes[-1]}" if episodes else "no episode"
        raise _bad(metrics_path, f"holds {have}, where the checkpoint in {where} needs "
                                 f"episodes 1 to {kept} in order; the run cannot resume from it")


def load_planner_checkpoint(path: Path) -> dict[str, Any]:
    """``lgcp.json`` (the planner-only run's checkpoint), every field checked: the episodes done
    and the env's and planner's generator states. `FileCheckError` naming the file otherwise."""
    try:
        state = json_loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise _bad(path, f"not a readable checkpoint ({exc})") from None
    if not isinstance(state, dict):
        raise _bad(path, "not a checkpoint (a JSON object)")
    done = state.get("episodes_done")
    if not isinstance(done, int) or isinstance(done, bool) or done < 0:
        raise _bad(path, f"episodes_done must be an integer >= 0, got {done!r}")
    _generator_state(path, "env_rng", state.get("env_rng"), np.random.PCG64())
    if state.get("planner_rng") is not None:
        _generator_state(path, "planner_rng", state["planner_rng"], np.random.PCG64())
    return state


def save_model(path: Path, model: SAC, method: str) -> Path:
    """Final weights: a dict of state_dicts (torch weights-only file)."""
    blob: dict[str, Any] = {"format": MODEL_FORMAT, "method": method,
                            "policy": model.policy.state_dict()}
    if model.log_ent_coef is not None:
        blob["log_ent_coef"] = model.log_ent_coef.detach().clone()
    out = io.BytesIO()
    th.save(blob, out)
    return atomic_write(path, out.getvalue())


def load_model_blob(path: Path) -> dict[str, Any]:
    """The final model's dict (weights only, every record's CRC checked, finite weights), or
    `FileCheckError` (a ``ValueError``) naming the file."""
    path = Path(path)
    blob = _torch_file(path, "model file")
    if blob.get("format") != MODEL_FORMAT or not isinstance(blob.get("policy"), dict):
        raise _bad(path, "not an hbrl model file")
    _finite_tensors(path, "policy", blob["policy"], MAX_PARAMETER)
    return blob
