"""Checkpoints and the final model: torch weights-only files and ``.npz`` arrays, never pickles.

A checkpoint ``stepNNNNNNNNN`` (N = env steps of the run) is two files in the run's checkpoint
folder (`hbrl.rundir.RunDir.checkpoints_dir`): ``.replay.npz`` (the replay arrays, the demo buffer
of ``hbrl_plus`` included, and counters) written first, then ``.pt``, a ``torch.save`` dict of
tensors and state_dicts (policy, optimizers, ``log_ent_coef``, torch's RNG) with a JSON string of
counters and RNG states (NumPy's global generator, which SB3 samples with, the action space, the
env, the thinning generator, the planner's) and the npz's SHA-256. A checkpoint is complete once its
``.pt`` loads and the npz matches; the newest `KEEP_CHECKPOINTS` are kept. Loading uses
``torch.load(weights_only=True)`` and ``np.load(allow_pickle=False)`` only.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray
from stable_baselines3 import SAC

from hbrl.io import atomic_write

__all__ = [
    "CHECKPOINT_FORMAT", "KEEP_CHECKPOINTS", "MODEL_FORMAT", "Checkpoint", "latest_checkpoint",
    "load_checkpoint", "load_model_blob", "restore_checkpoint", "save_checkpoint", "save_model",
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
    atomically, and prune older checkpoints. ``env`` is the run's `hbrl.training.TrainEnv`;
    ``boundary`` says the next step starts a new episode (its env RNG state is then the one the
    next reset starts from, so a resume is bit-identical)."""
    rb: Any = model.replay_buffer
    name = f"step{model.num_timesteps:09d}"
    data = io.BytesIO()
    np.savez(data, **rb.to_arrays())
    replay = data.getvalue()
    atomic_write(folder / f"{name}.replay.npz", replay)
    env_rng = env.rng_before_reset if boundary else None
    state = {
        **counters, "num_timesteps": model.num_timesteps, "n_updates": model._n_updates,
        "episode_num": model._episode_num, "boundary": boundary,
        # SB3 samples with NumPy's global generator; get_state() is the legacy tuple
        "np_global_rng": _rng_json(np.random.get_state()),  # type: ignore[arg-type]  # noqa: NPY002
        "action_space_rng": model.action_space.np_random.bit_generator.state,
        "env_rng": env_rng or env.unwrapped.np_random.bit_generator.state,
        "thin_rng": rb.rng.bit_generator.state, "planner_rng": _planner_rng(env),
        "replay_file": f"{name}.replay.npz", "replay_sha256": hashlib.sha256(replay).hexdigest(),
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
    path = atomic_write(folder / f"{name}.pt", out.getvalue())
    for old in sorted(folder.glob("step*.pt"))[:-KEEP_CHECKPOINTS]:
        old.unlink(missing_ok=True)
        (folder / f"{old.stem}.replay.npz").unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint and check it is complete; ``(blob, state, replay arrays)`` or
    ValueError naming the file."""
    try:
        blob = th.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an hbrl checkpoint")
    state = json.loads(blob["state_json"])
    replay_path = path.parent / state["replay_file"]
    try:
        raw = replay_path.read_bytes()
    except OSError:
        raise ValueError(f"{replay_path}: missing replay arrays") from None
    if hashlib.sha256(raw).hexdigest() != state["replay_sha256"]:
        raise ValueError(f"{replay_path}: does not match its checkpoint")
    with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    return blob, state, arrays


def latest_checkpoint(folder: Path) -> Checkpoint | None:
    """The newest complete checkpoint in ``folder`` (incomplete or damaged ones are skipped)."""
    if not folder.is_dir():
        return None
    for path in sorted(folder.glob("step*.pt"), reverse=True):
        try:
            return load_checkpoint(path)
        except ValueError as exc:
            warnings.warn(f"skipping checkpoint: {exc}", stacklevel=2)
    return None


def restore_checkpoint(model: SAC, env: Any, checkpoint: Checkpoint, where: str) -> None:
    """Put a checkpoint back into a freshly built model and `hbrl.training.TrainEnv`."""
    blob, state, arrays = checkpoint
    model.policy.load_state_dict(blob["policy"])
    model.actor.optimizer.load_state_dict(blob["actor_optimizer"])
    model.critic.optimizer.load_state_dict(blob["critic_optimizer"])
    if model.ent_coef_optimizer is not None:
        model.ent_coef_optimizer.load_state_dict(blob["ent_coef_optimizer"])
        assert model.log_ent_coef is not None  # SB3 makes both together
        with th.no_grad():
            model.log_ent_coef.copy_(blob["log_ent_coef"])
    rb: Any = model.replay_buffer
    rb.load_arrays(arrays, where)
    rb.rng.bit_generator.state = state["thin_rng"]
    model.num_timesteps = state["num_timesteps"]
    model._n_updates = state["n_updates"]
    model._episode_num = state["episode_num"]
    np.random.set_state(_rng_tuple(state["np_global_rng"]))  # noqa: NPY002
    model.action_space.np_random.bit_generator.state = state["action_space_rng"]
    th.set_rng_state(blob["torch_rng"])
    planner_rng = getattr(getattr(env, "planner", None), "rng", None)
    if planner_rng is not None and state.get("planner_rng") is not None:
        planner_rng.bit_generator.state = state["planner_rng"]
    if hasattr(model, "load_extra_state"):
        model.load_extra_state(state.get("learner", {}))
    env.restore(state["env_rng"])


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
    """The final model's dict (weights only), or ValueError naming the file."""
    try:
        blob = th.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable model file ({exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != MODEL_FORMAT:
        raise ValueError(f"{path}: not an hbrl model file")
    return blob
