"""The warm-start buffer file: Phase-1 transitions D_LGCP and the final belief B* (SPEC section 7).

A ``.npz`` archive read with ``allow_pickle=False`` (never unpickled), holding:

============== ============ ==========================================================
key            shape        meaning
============== ============ ==========================================================
obs            (M, S)       observations s_t (float32; S = 3N+4 for env.observation = "state")
actions        (M, 2N)      actions a_t (float32, in [-1, 1])
rewards        (M,)         paper rewards r_t, unscaled (float64)
next_obs       (M, S)       observations s_{t+1} (float32)
dones          (M,)         terminal flags d_t = 1(t = T-1) (bool)
belief_u       (Gy, Gx)     B*: posterior mode u (float64)
belief_var     (Gy, Gx)     B*: posterior variance (float64)
belief_counts  (Gy, Gx)     B*: count sums Y (cumulative likelihood; zeros for instant)
belief_exposure(Gy, Gx)     B*: exposure sums E (idem)
episode_rewards(K_w,)       return of each Phase-1 episode (float64)
config_json    ()           the full resolved config as a JSON string
schema_version ()           int, currently 1
hbrl_version   ()           str
============== ============ ==========================================================

The observation the transitions hold is ``env.observation`` of ``config_json`` (``"state"`` for
files written before the field existed): its width ``S`` is `hbrl.envs.observation.flat_width`
(``"patch"``: the state and the agents' belief windows; ``"map"``: the pooled maps flattened in C
order, then the state). Phase 1 records the observation of the config it runs with, which is the
one training will use.

`load` reads the archive through `hbrl.storage.filecheck.read_npz` (the zip directory and every array's
header checked against the stored sizes before anything is allocated), then checks keys, shapes,
dtypes, finiteness, ranges (actions in [-1, 1]; rewards within the step bound of eqs.
(reward)-(overlap_penalty), episode returns within T of them; B*'s variances within
[sigma2_min, sigma2_max] of the belief that takes them) and compatibility with a config (the
observation mode and its width included), and raises `BufferFileError` naming the file and what
is wrong.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hbrl.config import Config
from hbrl.envs.observation import flat_width
from hbrl.errors import BufferFileError, ConfigError, FileCheckError
from hbrl.resolve import check
from hbrl.storage.filecheck import read_npz
from hbrl.storage.io import atomic_write, json_loads

__all__ = ["KEYS", "SCHEMA_VERSION", "BufferFileError", "WarmStartBuffer", "load", "save"]

SCHEMA_VERSION = 1
KEYS = ("obs", "actions", "rewards", "next_obs", "dones", "belief_u", "belief_var",
        "belief_counts", "belief_exposure", "episode_rewards", "config_json", "schema_version",
        "hbrl_version")


@dataclass
class WarmStartBuffer:
    """Phase-1 output: demonstrations D_LGCP and the final belief B* (arrays as in the table)."""

    obs: NDArray[np.float32]
    actions: NDArray[np.float32]
    rewards: NDArray[np.float64]
    next_obs: NDArray[np.float32]
    dones: NDArray[np.bool_]
    belief: dict[str, NDArray[np.float64]]  #: u, var, counts, exposure (LGCPBelief state keys)
    episode_rewards: NDArray[np.float64]
    config: Config
    hbrl_version: str = ""

    def __len__(self) -> int:
        return int(self.rewards.shape[0])


def save(path: str | Path, buf: WarmStartBuffer) -> Path:
    """Write ``buf`` to ``path`` atomically (compressed ``.npz``)."""
    from hbrl import __version__

    arrays = {
        "obs": buf.obs.astype(np.float32), "actions": buf.actions.astype(np.float32),
        "rewards": buf.rewards.astype(np.float64), "next_obs": buf.next_obs.astype(np.float32),
        "dones": buf.dones.astype(bool),
        "belief_u": buf.belief["u"], "belief_var": buf.belief["var"],
        "belief_counts": buf.belief["counts"], "belief_exposure": buf.belief["exposure"],
        "episode_rewards": buf.episode_rewards.astype(np.float64),
        "config_json": np.array(json.dumps(buf.config.to_dict(), sort_keys=True)),
        "schema_version": np.array(SCHEMA_VERSION, dtype=np.int64),
        "hbrl_version": np.array(__version__),
    }
    data = io.BytesIO()
    np.savez_compressed(data, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as ArrayLike only; the values are arrays
    return atomic_write(path, data.getvalue())


def _fail(path: Path, msg: str) -> BufferFileError:
    return BufferFileError(f"{path}: {msg}")


def load(path: str | Path, config: Config | None = None) -> WarmStartBuffer:
    """Read and validate a buffer file; with ``config``, also check that it fits that config
    (fleet size, grid, state and action widths, subregions). Raises `BufferFileError`."""
    p = Path(path)
    if not p.is_file():
        raise _fail(p, "buffer file not found")
    try:
        with p.open("rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        raise _fail(p, f"cannot read ({exc.strerror or exc})") from None
    if magic != b"PK\x03\x04" and magic != b"PK\x05\x06":  # zip local header / empty zip
        raise _fail(p, "not a readable .npz archive (not a zip file)")
    try:  # the zip directory and every header checked before an array is read
        raw: dict[str, Any] = read_npz(p, keys=KEYS)
    except FileCheckError as exc:
        raise BufferFileError(str(exc)) from None
    missing = [k for k in KEYS if k not in raw]
    if missing:
        raise _fail(p, f"missing keys {missing} (not an hbrl buffer file?)")

    def scalar(key: str, kinds: str) -> Any:
        a = raw[key]
        if a.shape != () or a.dtype.kind not in kinds:
            raise _fail(p, f"{key}: expected a scalar of kind {kinds!r}, got {a.dtype} {a.shape}")
        return a.item()

    version = scalar("schema_version", "iu")
    if version != SCHEMA_VERSION:
        raise _fail(p, f"schema_version {version} is not supported (expected {SCHEMA_VERSION})")
    try:
        cfg_values = json_loads(scalar("config_json", "U"))
        file_cfg = Config.preset(cfg_values.get("preset", "paper")).override(
            cfg_values, f" in {p} (config_json)")
        check(file_cfg)
    except (json.JSONDecodeError, AttributeError) as exc:
        raise _fail(p, f"config_json: not a valid config ({exc})") from None
    except ConfigError as exc:
        raise _fail(p, f"config_json: {exc}") from None
    env = file_cfg.env
    M = raw["rewards"].shape[0] if raw["rewards"].ndim == 1 else -1
    S, A = flat_width(env), 2 * env.N
    expect = {
        "obs": ((M, S), "f"), "actions": ((M, A), "f"), "rewards": ((M,), "f"),
        "next_obs": ((M, S), "f"), "dones": ((M,), "b"),
        "belief_u": ((env.Gy, env.Gx), "f"), "belief_var": ((env.Gy, env.Gx), "f"),
        "belief_counts": ((env.Gy, env.Gx), "f"), "belief_exposure": ((env.Gy, env.Gx), "f"),
        "episode_rewards": ((raw["episode_rewards"].shape[0] if raw["episode_rewards"].ndim == 1
                             else -1,), "f"),
    }
    for key, (shape, kind) in expect.items():
        a = raw[key]
        if a.dtype.kind != kind:
            raise _fail(p, f"{key}: expected dtype kind {kind!r}, got {a.dtype}")
        if a.shape != shape or -1 in shape:
            raise _fail(p, f"{key}: expected shape {shape}, got {a.shape}")
        if kind == "f" and not np.isfinite(a).all():
            raise _fail(p, f"{key}: holds NaN or infinite values")
    if M == 0:
        raise _fail(p, "holds no transitions")
    if (np.abs(raw["actions"]) > 1.0 + 1e-6).any():
        raise _fail(p, "actions: values outside [-1, 1]")
    # no step can earn more than the bound of eqs. (reward)-(overlap_penalty), no episode more
    # than T of them: beyond it the file was not written by an episode of this config
    bound = env.step_reward_bound() * (1 + 1e-6)
    for key, most in (("rewards", bound), ("episode_rewards", bound * env.T)):
        if (np.abs(raw[key]) > most).any():
            raise _fail(p, f"{key}: values beyond {most:.6g} in magnitude, the most "
                           f"{'a step' if key == 'rewards' else 'an episode'} of this config can earn")
    var = raw["belief_var"]
    if (var < 0).any() or (raw["belief_counts"] < 0).any() or (raw["belief_exposure"] < 0).any():
        raise _fail(p, "belief: variances and counts must be >= 0")
    if config is not None:
        check_compatible(p, file_cfg, config)
    # B* becomes the first episode's belief (`LGCPBelief.set_state`): its variances must lie in
    # the bounds of the belief that takes it, the run's (the file's when no run is given)
    bounds = (config if config is not None else file_cfg).env.belief
    lo, hi = bounds.sigma2_min, bounds.sigma2_max
    if (var < lo).any() or (var > hi).any():
        raise _fail(p, f"belief_var: values must lie in [{lo}, {hi}] (sigma2_min, sigma2_max), "
                       f"got [{float(var.min()):.6g}, {float(var.max()):.6g}]")
    return WarmStartBuffer(
        obs=raw["obs"].astype(np.float32), actions=raw["actions"].astype(np.float32),
        rewards=raw["rewards"].astype(np.float64), next_obs=raw["next_obs"].astype(np.float32),
        dones=raw["dones"].astype(bool),
        belief={"u": raw["belief_u"].astype(np.float64), "var": var.astype(np.float64),
                "counts": raw["belief_counts"].astype(np.float64),
                "exposure": raw["belief_exposure"].astype(np.float64)},
        episode_rewards=raw["episode_rewards"].astype(np.float64), config=file_cfg,
        hbrl_version=str(scalar("hbrl_version", "U")),
    )


def check_compatible(path: Path, file_cfg: Config, config: Config) -> None:
    """Raise `BufferFileError` when the buffer's env does not match the run's env where it matters."""
    a, b = file_cfg.env, config.env
    if a.observation != b.observation:
        raise _fail(path, f"holds env.observation = {a.observation!r} observations, but the "
                          f"config trains on env.observation = {b.observation!r}")
    checks = (
        ("N (fleet size)", a.N, b.N),
        ("grid (Gy, Gx)", (a.Gy, a.Gx), (b.Gy, b.Gx)),
        ("state width 3N+4", a.obs_dim, b.obs_dim),
        ("env.patch_size", a.patch_size if a.observation == "patch" else None,
         b.patch_size if b.observation == "patch" else None),
        ("observation width", flat_width(a), flat_width(b)),
        ("delta", a.delta, b.delta),
        ("subregions", a.subregion_rects(), b.subregion_rects()),
        ("T", a.T, b.T),
    )
    for name, got, want in checks:
        if got != want:
            raise _fail(path, f"{name} {got} does not match the config's {want}")
