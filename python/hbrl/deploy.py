"""A trained policy for a vehicle's computer: its deterministic actor as an ONNX or TorchScript file.

`export` (``hbrl export RUN --format onnx|torchscript --out FILE``) writes the run's actor as one
self-contained file that maps an observation batch to an action batch, the action that
`hbrl.training.run.load_policy` computes: ``tanh`` of the actor's mean, in ``[-1, 1]``. Running it
needs onnxruntime (or libtorch), not hbrl, Stable-Baselines3 or Python. Each agent then moves
``action * d_max`` metres along x and y per step (clipped to its subregion), agent ``i`` taking
``action[2 i]`` and ``action[2 i + 1]``.

The file carries what a user needs to build the observation and scale the action
(`metadata`): the hbrl version, the method, the observation mode and layout, the action layout
and ``d_max``, and the run's env config, in ONNX ``metadata_props`` or TorchScript
``_extra_files`` (``hbrl.json``); `read_metadata` reads either back.

Observations: ``"state"`` and ``"patch"`` (one float32 input ``obs`` of shape ``(B, D)``) and
``"map"`` (two inputs ``maps`` ``(B, 3, H, W)`` and ``state`` ``(B, 3N + 4)``, the keys of the
Dict). Runs of a planner-only method (``lgcp``) have no actor, and unfinished runs no final model:
both are refused with a message naming the run.

Requires the ``deploy`` extra (``pip install "hbrl[deploy]"``: onnx, onnxruntime and onnxscript,
the exporter of ``torch.onnx.export(dynamo=True)``) for ONNX; TorchScript needs torch only.
"""

from __future__ import annotations

import io
import json
import logging
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from hbrl.config import Config, EnvConfig
from hbrl.errors import ConfigError
from hbrl.resolve import resolve
from hbrl.storage.rundir import RunDir

__all__ = ["FORMATS", "METADATA_FILE", "LoadedActor", "actions", "export", "load_actor",
           "load_torchscript", "metadata", "observation_layout", "read_metadata"]

FORMATS = ("onnx", "torchscript")
#: The TorchScript extra file that holds the metadata (JSON).
METADATA_FILE = "hbrl.json"
ONNX_OPSET = 18
#: The pieces of the ``3N + 4`` state vector (eq. state_space), in order: (name, size in N, size
#: beyond N, description).
_STATE = (
    ("positions", 2, 0, "agent positions 2 p / [Lx, Ly] - 1 in [-1, 1], x then y of uav_0, uav_1, ..."),
    ("belief_summary", 0, 3, "mean over G of exp(u), of the posterior variance and of the counts n"),
    ("coverage", 1, 0, "share of each agent's own cells G_i visited so far, uav_0 first"),
    ("time", 0, 1, "t / T"),
)


@dataclass
class LoadedActor:
    """A run's config and its deterministic actor (`torch.nn.Module`, evaluation mode)."""

    run: Path
    config: Config
    method: str
    module: th.nn.Module
    input_names: tuple[str, ...]


class _DeterministicActor(th.nn.Module):
    """SB3's SAC actor, deterministic: ``tanh(mu(latent_pi(features(obs))))`` (what
    ``policy.predict(obs, deterministic=True)`` returns on a ``[-1, 1]`` action space)."""

    def __init__(self, actor: Any) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, obs: th.Tensor) -> th.Tensor:
        mean, _log_std, _ = self.actor.get_action_dist_params(obs)
        return th.tanh(mean)


class _DeterministicMapActor(_DeterministicActor):
    """The same for a ``"map"`` Dict observation, its two keys as two inputs."""

    def forward(self, maps: th.Tensor, state: th.Tensor) -> th.Tensor:  # type: ignore[override]
        mean, _log_std, _ = self.actor.get_action_dist_params({"maps": maps, "state": state})
        return th.tanh(mean)


def load_actor(run_dir: str | Path) -> LoadedActor:
    """The deterministic actor of a finished training run, rebuilt from its config and final
    model (weights only, as `hbrl.training.run.load_policy`). A missing folder, config or model is a
    `FileNotFoundError`, a planner-only run or an unreadable model a `ConfigError`, each naming the
    file."""
    from hbrl.envs.env import MultiUAVEnv
    from hbrl.storage.checkpoint import load_model_blob
    from hbrl.training.policies import policy_class, policy_spec

    rd = RunDir(run_dir)
    if not rd.path.is_dir():
        raise FileNotFoundError(f"{rd.path}: run directory not found")
    if not rd.config_path.is_file():
        raise FileNotFoundError(f"{rd.config_path}: not an hbrl run directory (config missing)")
    config = rd.read_config()
    method = resolve(config).method
    if not method.learns:
        raise ConfigError(f"{rd.path}: method {method.name!r} flies a planner only, there is no "
                          f"trained policy (`hbrl rollout {rd.path}` flies its planner)")
    if not rd.model_path.is_file():
        raise FileNotFoundError(f"{rd.model_path}: no final model, the run is unfinished (finish it "
                                f"with `hbrl train --resume --out {rd.path}`)")
    try:
        blob = load_model_blob(rd.model_path)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    env = MultiUAVEnv(config.env)
    space = env.observation_space
    name, kwargs = policy_spec(config.train, space)
    policy = policy_class(name)(space, env.action_space,  # type: ignore[arg-type]  # a Box
                                lambda _: config.train.learning_rate, **kwargs)
    try:
        policy.load_state_dict(blob["policy"])
    except (RuntimeError, KeyError) as exc:
        raise ConfigError(f"{rd.model_path}: weights do not fit the run's config ({exc})") from None
    policy.set_training_mode(False)
    is_map = config.env.observation == "map"
    module = (_DeterministicMapActor if is_map else _DeterministicActor)(policy.actor).eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return LoadedActor(rd.path, config, method.name, module, ("maps", "state") if is_map else ("obs",))


def observation_layout(cfg: EnvConfig) -> list[dict[str, Any]]:
    """The observation's pieces in order: ``name``, ``input``, ``start``, ``size`` (in values of
    that input), ``description``."""
    N = cfg.N
    rows: list[dict[str, Any]] = []
    start = 0
    for name, per_agent, extra, text in _STATE:
        size = per_agent * N + extra
        rows.append({"name": name, "input": "state" if cfg.observation == "map" else "obs",
                     "start": start, "size": size, "description": text})
        start += size
    if cfg.observation == "patch":
        k = cfg.patch_size
        for i in range(N):
            rows.append({"name": f"patch_uav_{i}", "input": "obs", "start": start, "size": 3 * k * k,
                         "description": f"uav_{i}'s {k} x {k} window of the belief channels (mean "
                         "exp(u) / (n_s pi_req), var / sigma2_max, min(staleness / s_max, 1)), "
                         "order channel, row (y up), column (x); 0 beyond the grid"})
            start += 3 * k * k
    elif cfg.observation == "map":
        from hbrl.envs.observation import map_shape

        c, h, w = map_shape(cfg)
        rows.insert(0, {"name": "maps", "input": "maps", "start": 0, "size": c * h * w,
                        "shape": [c, h, w], "description": "the belief channels over the grid "
                        "(mean exp(u) / (n_s pi_req), var / sigma2_max, min(staleness / s_max, 1)), "
                        "average-pooled, channel first; 0 outside G"})
    return rows


def metadata(actor: LoadedActor) -> dict[str, str]:
    """What the exported file carries (every value a string; lists and tables as JSON)."""
    from hbrl import __version__
    from hbrl.envs.env import MultiUAVEnv

    cfg = actor.config.env
    env = MultiUAVEnv(cfg)
    space = env.observation_space
    shapes = ({k: [int(d) for d in space[k].shape] for k in actor.input_names}  # type: ignore[index]
              if cfg.observation == "map" else {"obs": [int(d) for d in space.shape]})  # type: ignore[union-attr]
    N = cfg.N
    return {
        "hbrl_version": __version__,
        "method": actor.method,
        "run": actor.run.name,
        "observation": cfg.observation,
        "inputs": json.dumps(shapes),
        "observation_layout": json.dumps(observation_layout(cfg)),
        "output": "action",
        "action_dim": str(2 * N),
        "action_layout": json.dumps([f"uav_{i}.{ax}" for i in range(N) for ax in ("x", "y")]),
        "action_range": "[-1, 1]",
        "d_max": repr(float(cfg.d_max)),
        "action_scaling": f"each agent moves action * d_max = action * {cfg.d_max:g} m per step "
                          "along x and y, clipped to its subregion",
        "env_config": json.dumps(cfg.to_dict(), sort_keys=True),
    }


def _examples(actor: LoadedActor, batch: int = 2) -> tuple[th.Tensor, ...]:
    from hbrl.envs.env import MultiUAVEnv

    space = MultiUAVEnv(actor.config.env).observation_space
    if actor.config.env.observation == "map":
        return tuple(th.zeros(batch, *space[k].shape) for k in actor.input_names)  # type: ignore[index]
    return (th.zeros(batch, *space.shape),)  # type: ignore[misc]


@contextmanager
def _quiet_exporter() -> Iterator[None]:
    """torch.onnx's exporter logs and warns about things that do not concern an MLP (optional
    operator libraries, the deprecated TorchScript route): kept off the command's output."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        log.setLevel(level)


def _onnx_bytes(actor: LoadedActor, meta: dict[str, str]) -> bytes:
    try:
        import onnx
    except ImportError as exc:
        raise ConfigError(f"--format onnx: needs the deploy extra (pip install \"hbrl[deploy]\"): "
                          f"{exc}") from None
    batch = th.export.Dim("batch")
    with _quiet_exporter():
        try:
            program = th.onnx.export(
                actor.module, _examples(actor), dynamo=True, input_names=list(actor.input_names),
                output_names=["action"], opset_version=ONNX_OPSET, verbose=False,
                dynamic_shapes=tuple({0: batch} for _ in actor.input_names))
        except ImportError as exc:  # onnxscript, the exporter's own dependency
            raise ConfigError(f"--format onnx: needs the deploy extra (pip install "
                              f"\"hbrl[deploy]\"): {exc}") from None
    assert program is not None
    proto = program.model_proto
    onnx.helper.set_model_props(proto, meta)
    onnx.checker.check_model(proto)
    return bytes(proto.SerializeToString())


def _jit(name: str) -> Any:
    """``torch.jit.trace``, ``save`` or ``load``: torch 2.16 keeps TorchScript (deprecated since
    2.5) only in its submodules ``torch.jit._trace`` and ``torch.jit._serialization``."""
    found = getattr(th.jit, name, None)
    if found is None:
        import importlib

        module = importlib.import_module("torch.jit._trace" if name == "trace"
                                         else "torch.jit._serialization")
        found = getattr(module, name)
    return found


def load_torchscript(path: str | Path, extra: dict[str, Any] | None = None) -> Any:
    """An exported TorchScript file as a module (``extra``: names of extra files to read, their
    contents filled in), on the CPU."""
    with _quiet_exporter():
        return _jit("load")(str(path), map_location="cpu", _extra_files=extra)


def _torchscript_bytes(actor: LoadedActor, meta: dict[str, str]) -> bytes:
    buf = io.BytesIO()
    with _quiet_exporter():
        traced = _jit("trace")(actor.module, _examples(actor))
        _jit("save")(traced, buf, _extra_files={METADATA_FILE: json.dumps(meta, indent=1)})
    return buf.getvalue()


def export(run_dir: str | Path, out: str | Path, fmt: str = "onnx") -> dict[str, str]:
    """Write the deterministic actor of ``run_dir`` to ``out`` (atomically) in ``fmt``
    (``"onnx"`` or ``"torchscript"``); returns the metadata it carries."""
    from hbrl.storage.io import atomic_write

    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
    out = Path(out)
    if out.is_dir():
        raise IsADirectoryError(f"{out}: --out must be a file path, not a folder")
    actor = load_actor(run_dir)
    meta = {**metadata(actor), "format": fmt}
    data = _onnx_bytes(actor, meta) if fmt == "onnx" else _torchscript_bytes(actor, meta)
    atomic_write(out, data)
    return meta


def read_metadata(path: str | Path) -> dict[str, str]:
    """The metadata of an exported file, ONNX (``metadata_props``) or TorchScript (``hbrl.json``)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: not found")
    with p.open("rb") as fh:
        zipped = fh.read(4) == b"PK\x03\x04"  # a TorchScript file is a zip archive
    if zipped:
        extra: dict[str, Any] = {METADATA_FILE: ""}
        load_torchscript(p, extra)
        return dict(json.loads(extra[METADATA_FILE]))
    import onnx

    model = onnx.load(str(p))
    return {prop.key: prop.value for prop in model.metadata_props}


def actions(path: str | Path, obs: np.ndarray) -> np.ndarray:
    """Run an exported ``"state"``/``"patch"`` file on ``obs`` ``(B, D)``: onnxruntime for ONNX,
    torch for TorchScript (a check of the file; a deployment needs neither hbrl nor this)."""
    p = Path(path)
    x = np.asarray(obs, dtype=np.float32)
    with p.open("rb") as fh:
        zipped = fh.read(4) == b"PK\x03\x04"
    if zipped:
        module = load_torchscript(p)
        with th.no_grad():
            return np.asarray(module(th.as_tensor(x)).numpy())
    import onnxruntime as ort

    sess = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
    return np.asarray(sess.run(["action"], {"obs": x})[0])
