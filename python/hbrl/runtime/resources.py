"""Memory estimate of a command before anything large is allocated, refused when it cannot fit.

`check_resources(config, command)` adds up what ``explore``, ``train``, ``evaluate`` and ``sweep``
hold in memory at their peak and raises `ConfigError` (exit 2 on the command line) with one line
naming the config fields behind the largest parts, the estimate and the limit, when the estimate
exceeds the memory available. The parts (bytes; ``C = Gx * Gy`` cells, ``o`` floats per
observation, ``N`` agents):

* ``grid``: the environment and the belief, ``C * (360 + 8 k_sub^2 + 3 N)``: the belief's arrays
  and solver vectors, the env's per-cell state and the ``(k Gy, k Gx)`` sub-sample field of the
  demand's normaliser (measured peak: 360 B per cell at ``k_sub = 4``, ``N = 2``);
* ``demand profiles``: ``4 J_max (Gx + Gy) k_sub`` float64 of the hotspots' sub-samples;
* ``episode record``: one recorded episode, ``T * (8 o + 8 N + 9)`` plus the trajectory;
* ``Phase-1 buffer``: ``K_w * T`` rows of ``8 o + 8 N + 9`` bytes, twice (the episodes and their
  concatenation) (explore, and train with a method that uses Phase-1 data);
* ``replay buffer``: SAC's ``buffer_size`` rows of ``8 o + 8 N + 12`` bytes, allocated in full,
  twice (a checkpoint writes a copy: measured 1.85 GB peak for 10^7 rows of 108 B);
* ``networks``: actor and ``n_critics`` critics with their targets, float32, with gradients and Adam's
  two moments, plus the activations of one batch;
* ``evaluation frames``: the animation frames a report keeps (``GIF_FRAMES + 1`` RGB frames of
  756 x 259 pixels per run) and the rendering of the maps (``120 C``).

The limit is ``MemAvailable`` of ``/proc/meminfo`` (the memory a new allocation can get without
swapping), or the environment variable ``HBRL_MEMORY_LIMIT`` set on purpose: a size such as
``64G``, ``512M`` or a number of bytes, or ``none`` to switch the check off. A sweep multiplies the
largest run's estimate by the runs that execute at once (``--workers``).
"""

from __future__ import annotations

import itertools
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from hbrl.config import Config
from hbrl.errors import ConfigError
from hbrl.methods import method_default
from hbrl.storage.rundir import RunDir

__all__ = ["COMMANDS", "ENV_VAR", "Estimate", "check_resources", "check_run_dirs", "check_sweep",
           "estimate", "format_bytes", "memory_limit"]

ENV_VAR = "HBRL_MEMORY_LIMIT"
COMMANDS = ("explore", "train", "evaluate", "sweep")

_FRAME_BYTES = 756 * 259 * 3  #: one RGB animation frame (render.py: 10.5 x 3.6 in at 72 dpi)
_GIF_FRAMES = 11  #: report.GIF_FRAMES frames plus the final state


@dataclass(frozen=True)
class Part:
    """One item of an estimate: its size (bytes) and the config fields it grows with."""

    name: str
    nbytes: int
    fields: tuple[str, ...]


@dataclass(frozen=True)
class Estimate:
    """Peak memory of one command (bytes), as the sum of its parts."""

    parts: tuple[Part, ...] = field(default_factory=tuple)

    @property
    def total(self) -> int:
        return sum(p.nbytes for p in self.parts)

    def fields(self) -> list[str]:
        """The fields of the parts holding at least a quarter of the total, largest first."""
        out: list[str] = []
        for p in sorted(self.parts, key=lambda p: -p.nbytes):
            if p.nbytes * 4 >= self.total or not out:
                out += [f for f in p.fields if f not in out]
        return out

    def describe(self) -> str:
        big = sorted((p for p in self.parts if p.nbytes * 4 >= self.total), key=lambda p: -p.nbytes)
        return ", ".join(f"{p.name} {format_bytes(p.nbytes)}" for p in big)


def format_bytes(n: int) -> str:
    """``n`` bytes in binary units, e.g. ``7.45 GiB``; huge values in powers of ten of EiB."""
    units = ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB")
    value = float(min(n, 10**300))
    for unit in units:
        if value < 1024 or unit == units[-1]:
            return f"{value:.3g} {unit}" if unit != "B" else f"{int(value)} B"
        value /= 1024
    raise AssertionError("unreachable")  # pragma: no cover


def _obs_floats(config: Config) -> int:
    """Floats per observation (docs/model.md "Observations"): the paper's state ``3N + 4``;
    ``"patch"`` adds ``3 N k^2`` (``k = env.patch_size``); ``"map"`` adds 3 channels of at most
    64 x 64 pooled cells."""
    env = config.env
    state = 3 * env.N + 4
    mode = getattr(env, "observation", "state")
    if mode == "patch":
        return state + 3 * env.N * int(getattr(env, "patch_size", 1)) ** 2
    if mode == "map":
        return state + 3 * min(env.Gx, 64) * min(env.Gy, 64)
    return state


def _obs_fields(config: Config) -> tuple[str, ...]:
    if getattr(config.env, "observation", "state") == "patch":
        return ("env.N", "env.patch_size")
    return ("env.N",)


def _grid_part(config: Config) -> Part:
    env = config.env
    cells = env.Gx * env.Gy
    return Part(f"grid {env.Gx} x {env.Gy} cells", cells * (360 + 8 * env.k_sub**2 + 3 * env.N),
                ("env.Lx", "env.Ly", "env.delta"))


def _row_bytes(config: Config) -> int:
    """A transition: obs and next obs (float32), the action (float32 2N), reward, done."""
    return 8 * _obs_floats(config) + 8 * config.env.N + 9


def _demand_part(config: Config) -> Part:
    """The hotspots' sub-sample profiles, ``(J, Gx, k)`` and ``(J, Gy, k)`` float64, a few
    times over (exponent, mean, products)."""
    env = config.env
    nbytes = 4 * env.J_max * (env.Gx + env.Gy) * env.k_sub * 8
    return Part(f"demand profiles of J_max = {env.J_max} hotspots", nbytes,
                ("env.J_max", "env.k_sub"))


def _record_part(config: Config) -> Part:
    env = config.env
    nbytes = env.T * _row_bytes(config) + (env.T + 1) * env.N * 16
    return Part("episode record", nbytes, ("env.T", *_obs_fields(config)))


def _phase1_part(config: Config) -> Part:
    rows = config.explore.K_w * config.env.T
    return Part(f"Phase-1 buffer {rows} rows", 2 * rows * _row_bytes(config),
                ("explore.K_w", "env.T", *_obs_fields(config)))


def _replay_part(config: Config) -> Part:
    rows = config.train.buffer_size
    return Part(f"replay buffer {rows} rows", 2 * rows * (_row_bytes(config) + 3),
                ("train.buffer_size", *_obs_fields(config)))


def _network_part(config: Config) -> Part:
    t, o, a = config.train, _obs_floats(config), 2 * config.env.N
    widths = list(t.hidden)

    def mlp(inputs: int, outputs: int) -> int:
        dims = [inputs, *widths, outputs]
        return sum((i + 1) * j for i, j in itertools.pairwise(dims))

    actor = mlp(o, 2 * a)  # mean and log-std
    critics = int(method_default(t.method, "train.n_critics", t.n_critics)) * mlp(o + a, 1)
    params = actor + 2 * critics  # the critics and their targets
    activations = 6 * t.batch_size * (o + a + sum(widths)) * 4
    return Part("networks", 16 * params + activations,
                ("train.hidden", "train.batch_size", "train.n_critics", *_obs_fields(config)[1:]))


def _frames_part(config: Config) -> Part:
    cells = config.env.Gx * config.env.Gy
    return Part("evaluation frames", _GIF_FRAMES * _FRAME_BYTES + 120 * cells,
                ("env.Lx", "env.Ly", "env.delta"))


def estimate(config: Config, command: str, method: str | None = None) -> Estimate:
    """Peak memory of ``command`` (one of `COMMANDS`) on ``config``: see the module docstring.
    ``sweep`` is one of its runs (``train``, then its evaluation); ``method`` (default
    ``train.method``) is the training method."""
    if command not in COMMANDS:
        raise ValueError(f"command: expected one of {COMMANDS}, got {command!r}")
    parts = [_grid_part(config), _demand_part(config), _record_part(config)]
    if command == "explore":
        parts.append(_phase1_part(config))
    if command in ("train", "sweep"):
        from hbrl.methods import METHODS

        name = method or config.train.method
        record = METHODS.get(name)
        if record is None or record.needs_buffer:
            parts.append(_phase1_part(config))
        if name != "lgcp":
            parts += [_replay_part(config), _network_part(config)]
    if command == "evaluate":
        parts += [_network_part(config), _frames_part(config)]
    return Estimate(tuple(parts))


_SIZE = re.compile(r"^\s*(\d+(?:\.\d*)?)\s*([kmgtp]?)i?b?\s*$", re.IGNORECASE)


def memory_limit() -> tuple[int | None, str]:
    """``(bytes, source)``: the limit of `check_resources` and where it comes from; ``None``
    when ``HBRL_MEMORY_LIMIT=none`` or the system does not say."""
    text = os.environ.get(ENV_VAR, "").strip()
    if text:
        if text.lower() in ("none", "off", "0"):
            return None, f"{ENV_VAR}={text}"
        m = _SIZE.match(text)
        if m is None:
            raise ConfigError(f"{ENV_VAR}: expected a size such as 64G, 512M or a number of bytes, "
                              f"or 'none', got {text!r}")
        scale = 1024 ** "bkmgtp".index((m.group(2) or "b").lower())
        return int(float(m.group(1)) * scale), f"{ENV_VAR}={text}"
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "MemAvailable"
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "available memory"
    except (ValueError, OSError, AttributeError):
        return None, "unknown"


def check_resources(config: Config, command: str, *, method: str | None = None) -> Estimate:
    """Raise `ConfigError` naming the fields when ``command`` on ``config`` (with the training
    ``method``, default ``train.method``) would need more memory than `memory_limit`; return the
    estimate."""
    est = estimate(config, command, method)
    _refuse(est, 1, command)
    return est


def _refuse(est: Estimate, workers: int, command: str) -> None:
    limit, source = memory_limit()
    need = est.total * workers
    if limit is None or need <= limit:
        return
    times = f"{workers} runs at once x " if workers > 1 else ""
    raise ConfigError(
        f"{', '.join(est.fields())}: {command} needs about {format_bytes(need)} of memory "
        f"({times}{est.describe()}) but {format_bytes(limit)} is available ({source}); lower "
        f"these fields, or set {ENV_VAR} (e.g. {ENV_VAR}=64G, or none) to raise the limit")


def check_sweep(runs: Iterable[tuple[Config, str]], workers: int) -> None:
    """`check_resources` for a sweep: its largest run (``(config, method)`` pairs) times the runs
    that execute at once, ``min(workers, runs)``."""
    ests = [estimate(c, "sweep", m) for c, m in runs]
    if ests:
        _refuse(max(ests, key=lambda e: e.total), min(workers, len(ests)), "sweep")


def check_run_dirs(runs: Iterable[Path]) -> None:
    """`check_resources` for ``evaluate`` on each run folder's ``config.toml``; a folder without a
    readable config is left to the evaluation, which names what is wrong with it."""
    for run in runs:
        cfg_file = RunDir(run).config_path
        try:
            cfg = Config.from_toml(cfg_file.read_text(encoding="utf-8"), str(cfg_file))
        except (OSError, UnicodeDecodeError, ConfigError, ValueError):
            continue
        check_resources(cfg, "evaluate")

