"""The checks of a checkpoint read back, before training touches it: its JSON counters, its torch
file (every zip record's CRC before ``torch.load``), and that every tensor, optimizer state, RNG
state and replay array fits the run being resumed (shapes, dtypes, finite values, actions in
[-1, 1], rewards within the config's bound, observations within the observation space). Each
failure is a `hbrl.errors.FileCheckError` naming the file and what is wrong.

`hbrl.storage.checkpoint` reads, writes and restores checkpoints through these.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray
from stable_baselines3 import SAC

from hbrl.errors import FileCheckError
from hbrl.storage.filecheck import check_zip

__all__ = ["MAX_PARAMETER", "REPLAY_SUFFIX"]

#: The largest magnitude a network parameter of a checkpoint or model may have: no trained
#: network comes near it, and products of such weights overflow float32 within a few layers.
MAX_PARAMETER = 1e6
REPLAY_SUFFIX = ".replay.npz"


def _bad(path: Path | str, msg: str) -> FileCheckError:
    return FileCheckError(f"{path}: {msg}")


_STATE_INTS = ("episodes_done", "num_timesteps", "n_updates", "episode_num")
_STATE_DICTS = ("action_space_rng", "env_rng", "thin_rng")


def _check_state(path: Path, state: Any) -> dict[str, Any]:
    """The checkpoint's JSON counters, each of the type it must have."""
    if not isinstance(state, dict):
        raise _bad(path, "state_json: not a JSON object")
    for key in _STATE_INTS:
        v = state.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise _bad(path, f"state_json: {key} must be an integer >= 0, got {v!r}")
    for key in _STATE_DICTS:
        if not isinstance(state.get(key), dict):
            raise _bad(path, f"state_json: {key} must be a generator state (a JSON object)")
    if not isinstance(state.get("boundary"), bool):
        raise _bad(path, "state_json: boundary must be true or false")
    rng = state.get("np_global_rng")
    if not isinstance(rng, list) or len(rng) != 5:
        raise _bad(path, "state_json: np_global_rng must be NumPy's state as a list of 5")
    if state.get("planner_rng") is not None and not isinstance(state["planner_rng"], dict):
        raise _bad(path, "state_json: planner_rng must be a generator state or null")
    if not isinstance(state.get("learner", {}), dict):
        raise _bad(path, "state_json: learner must be a JSON object")
    if state.get("replay_file") != f"{path.stem}{REPLAY_SUFFIX}":
        raise _bad(path, f"state_json: replay_file must be {path.stem}{REPLAY_SUFFIX}, got "
                         f"{state.get('replay_file')!r}")
    if not isinstance(state.get("replay_sha256"), str):
        raise _bad(path, "state_json: replay_sha256 missing")
    return state


def _torch_file(path: Path, kind: str) -> dict[str, Any]:
    """A torch file's dict, read with ``weights_only=True`` after `check_zip` (every record's
    CRC: torch itself reads damaged bytes as numbers)."""
    try:
        check_zip(path)
    except FileCheckError as exc:
        raise _bad(path, f"not a readable {kind} ({str(exc).removeprefix(f'{path}: ')})") \
            from None
    try:
        blob = th.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged file
        why = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
        raise _bad(path, f"not a readable {kind} ({why})") from None
    if not isinstance(blob, dict):
        raise _bad(path, f"not an hbrl {kind}")
    return blob


def _finite_tensors(path: Path, what: str, value: Any, bound: float | None = None) -> None:
    """Every floating tensor in ``value`` (nested dicts and lists) is finite (and within
    ``bound`` in magnitude)."""
    stack: list[tuple[str, Any]] = [(what, value)]
    while stack:
        name, v = stack.pop()
        if isinstance(v, dict):
            stack += [(f"{name}.{k}", x) for k, x in v.items()]
        elif isinstance(v, (list, tuple)):
            stack += [(f"{name}[{i}]", x) for i, x in enumerate(v)]
        elif isinstance(v, th.Tensor) and v.is_floating_point() and v.numel():
            if not bool(th.isfinite(v).all()):
                raise _bad(path, f"{name} holds NaN or infinite values")
            if bound is not None and float(v.abs().max()) > bound:
                raise _bad(path, f"{name} holds values beyond {bound:g} in magnitude")
        elif isinstance(v, float) and not math.isfinite(v):
            raise _bad(path, f"{name} is not finite")


def _load_optimizer(path: Path, name: str, optimizer: th.optim.Optimizer, sd: Any) -> None:
    """``optimizer.load_state_dict(sd)`` after checking that ``sd`` is one for these parameters:
    its groups, settings and every state tensor's shape (torch checks only the counts)."""
    if not isinstance(sd, dict) or not isinstance(sd.get("param_groups"), list) \
            or not isinstance(sd.get("state"), dict):
        raise _bad(path, f"{name}: not an optimizer state")
    for group in sd["param_groups"]:
        if not isinstance(group, dict):
            raise _bad(path, f"{name}: not an optimizer state")
        for key, lo in (("lr", 0.0), ("eps", 0.0), ("weight_decay", 0.0)):
            v = group.get(key, 0.0)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo:
                raise _bad(path, f"{name}: {key} = {v!r} is not a finite number >= {lo:g}")
        betas = group.get("betas", (0.9, 0.999))
        if not (isinstance(betas, (list, tuple)) and len(betas) == 2
                and all(isinstance(b, (int, float)) and 0.0 <= b < 1.0 for b in betas)):
            raise _bad(path, f"{name}: betas = {betas!r} must be two numbers in [0, 1)")
    _finite_tensors(path, name, sd["state"])
    dtypes = {p.dtype for g in optimizer.param_groups for p in g["params"]}
    for key, state in sd["state"].items():
        for k, v in (state.items() if isinstance(state, dict) else ()):
            # torch casts a moment of another dtype to the parameter's (with a warning)
            if isinstance(v, th.Tensor) and k != "step" and v.dtype not in dtypes:
                raise _bad(path, f"{name}.state.{key}.{k}: dtype {v.dtype}, the run's parameters "
                                 f"are {', '.join(sorted(map(str, dtypes)))}")
    try:
        optimizer.load_state_dict(sd)
    except (ValueError, KeyError, TypeError, RuntimeError, IndexError) as exc:
        raise _bad(path, f"{name}: does not fit the run's networks ({exc})") from None
    for group in optimizer.param_groups:
        for p in group["params"]:
            for key, v in optimizer.state.get(p, {}).items():
                if not isinstance(v, th.Tensor):
                    continue
                if key in ("exp_avg", "exp_avg_sq") and v.shape != p.shape:
                    raise _bad(path, f"{name}: {key} of a parameter of shape {tuple(p.shape)} "
                                     f"has shape {tuple(v.shape)}")
                if key in ("exp_avg_sq", "step") and bool((v < 0).any()):
                    raise _bad(path, f"{name}: {key} holds negative values")
            _adam_moments(path, name, group, optimizer.state.get(p, {}))


def _adam_moments(path: Path, name: str, group: dict[str, Any], state: dict[str, Any]) -> None:
    """Adam's first moment is bounded by its second: with ``m = (1 - b1) sum b1^k g_k`` and
    ``v = (1 - b2) sum b2^k g_k^2``, Cauchy-Schwarz gives
    ``|m| <= (1 - b1) / sqrt((1 - b2) (1 - b1^2 / b2)) sqrt(v)`` (7.27 sqrt(v) for SB3's betas).
    A state beyond it was not made by Adam, and its first step can move a weight by far more
    than the learning rate."""
    m, v = state.get("exp_avg"), state.get("exp_avg_sq")
    if not (isinstance(m, th.Tensor) and isinstance(v, th.Tensor)) or m.shape != v.shape:
        return
    b1, b2 = (float(b) for b in group.get("betas", (0.9, 0.999)))
    if not 0.0 < b1 * b1 < b2 < 1.0:
        return
    ratio = (1.0 - b1) / math.sqrt((1.0 - b2) * (1.0 - b1 * b1 / b2))
    limit = ratio * v.double().clamp(min=0.0).sqrt() * (1.0 + 1e-3) + 1e-12
    if bool((m.double().abs() > limit).any()):
        raise _bad(path, f"{name}: exp_avg beyond what Adam's exp_avg_sq allows "
                         f"(|m| <= {ratio:.3g} sqrt(v)): not an Adam state of this run")


def _generator_state(path: Path, name: str, state: Any, template: Any) -> None:
    """``state`` can be given to a bit generator of ``template``'s kind (checked on a copy)."""
    try:
        type(template)().state = state
    except (TypeError, ValueError, KeyError, OverflowError, AttributeError) as exc:
        raise _bad(path, f"{name} is not a {type(template).__name__} state ({exc})") from None


def _reward_bound(env: Any) -> float:
    """The largest ``|reward|`` the learner can store: the env's step bound times the reward
    scale of the training env's wrappers."""
    scale, e = 1.0, env
    while e is not None:
        if type(e).__name__ == "RewardScale":
            scale *= abs(float(e.scale))
        e = getattr(e, "env", None)
    return float(env.unwrapped.cfg.step_reward_bound()) * max(scale, 1e-300)


def _check_replay(path: Path, model: SAC, env: Any, arrays: dict[str, NDArray[Any]]) -> None:
    """The replay arrays fit the model's buffer and hold what a run can store."""
    rb: Any = model.replay_buffer
    fresh = rb.to_arrays()  # the ring's own arrays (no demo buffer yet), with their shapes
    ring = {k: v for k, v in fresh.items() if k != "counters"}
    demo = {k: v for k, v in arrays.items() if k.startswith("demo_")}
    unknown = sorted(set(arrays) - set(fresh) - set(demo))
    if unknown:
        raise _bad(path, f"arrays {unknown} are not part of a checkpoint of this run")
    c = arrays.get("counters")
    if c is None or c.shape != (5,) or c.dtype.kind not in "iu":
        raise _bad(path, "counters: expected 5 integers (pos, full, offered, kept, "
                         "demonstrations)")
    pos, full, offered, kept, demos = (int(x) for x in c)
    if not (0 <= pos < rb.buffer_size and full in (0, 1) and 0 <= kept <= offered
            and demos >= 0):
        raise _bad(path, f"counters: {c.tolist()} are not counters of a buffer of "
                         f"{rb.buffer_size} rows")
    rows = rb.buffer_size if full else pos
    for key, want in ring.items():
        a = arrays.get(key)
        if a is None or a.shape != want.shape or a.dtype != want.dtype:
            got = "missing" if a is None else f"{a.dtype} {a.shape}"
            raise _bad(path, f"replay array {key}: {got}, expected {want.dtype} {want.shape}")
        _check_values(path, key, a[:rows], model, env)
    if not demo:
        return
    m = {len(v) if v.ndim else -1 for v in demo.values()}
    if len(m) != 1 or -1 in m or 0 in m:
        raise _bad(path, "demo arrays: not one number of rows")
    (n,) = m
    for key, a in demo.items():
        base = key[len("demo_"):]
        like = base.split(".", 1)[0]
        ring_key = base if like in ("observations", "next_observations") else \
            {"next_planner_actions": "actions", "planner_actions": "actions"}.get(base, base)
        want = ring.get(ring_key)
        if want is None:
            raise _bad(path, f"{key}: not part of a demo buffer")
        shape = (n, *want.shape[2:])
        if a.shape != shape or a.dtype != np.float32:
            raise _bad(path, f"{key}: {a.dtype} {a.shape}, expected float32 {shape}")
        _check_values(path, ring_key, a, model, env, name=key)


def _check_values(path: Path, key: str, a: NDArray[Any], model: SAC, env: Any,
                  name: str | None = None) -> None:
    name = name or key
    if a.dtype.kind == "f" and a.size and not np.isfinite(a).all():
        raise _bad(path, f"{name} holds NaN or infinite values")
    if not a.size:
        return
    field = key.split(".", 1)
    if field[0] in ("observations", "next_observations"):
        space = model.observation_space
        if len(field) == 2:
            space = space[field[1]]  # type: ignore[index]  # a Dict space
        lo, hi = np.asarray(space.low), np.asarray(space.high)  # type: ignore[attr-defined]  # a Box
        tol_lo, tol_hi = 1e-5 * (1 + np.abs(lo)), 1e-5 * (1 + np.abs(hi))
        x = a.reshape(-1, *lo.shape)
        if (x < lo - tol_lo).any() or (x > hi + tol_hi).any():
            raise _bad(path, f"{name} holds values outside the observation space")
    elif key in ("actions", "next_planner_actions", "planner_actions"):
        if (np.abs(a) > 1.0 + 1e-5).any():
            raise _bad(path, f"{name} holds actions outside [-1, 1]")
    elif key == "rewards":
        bound = _reward_bound(env)
        if (np.abs(a) > bound * (1 + 1e-5) + 1e-30).any():
            raise _bad(path, f"{name} holds rewards beyond the run's bound {bound:.6g}")
    elif key in ("dones", "timeouts") and not np.isin(a, (0.0, 1.0)).all():
        raise _bad(path, f"{name} holds values other than 0 and 1")
