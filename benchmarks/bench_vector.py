"""Env steps per second of the native vector env against E separate envs, in one run.

    python benchmarks/bench_vector.py                    # small and paper presets, E = 1, 8, 32
    python benchmarks/bench_vector.py --preset paper --envs 1 8 --steps 100

Rows per preset and E: ``separate`` (E `MultiUAVEnv` stepped one after the other in a Python
loop, the baseline), ``vector`` (`MultiUAVVectorEnv`, one call per step, a plain loop inside),
``vector-threads`` (the same on 2 worker threads; the Rust belief step releases the GIL).
Figures: env steps per second (E x vector steps / wall time), median of ``--reps`` repetitions,
and the ratio to ``separate`` measured in the same run. Actions are fixed random draws; episodes
autoreset inside the timing as training would see them.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.envs.vector import MultiUAVVectorEnv

WARMUP = 3  #: untimed steps first (allocation, caches)


def separate(cfg: EnvConfig, E: int, steps: int, actions: np.ndarray) -> float:
    envs = [MultiUAVEnv(cfg) for _ in range(E)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
        for t in range(WARMUP):
            env.step(actions[t, i])
    t0 = time.perf_counter()
    for t in range(steps):
        for i, env in enumerate(envs):
            if env.step(actions[t, i])[2]:
                env.reset()
    return E * steps / (time.perf_counter() - t0)


def vector(cfg: EnvConfig, E: int, steps: int, actions: np.ndarray, threads: int) -> float:
    vec = MultiUAVVectorEnv(E, cfg, threads=threads)
    vec.reset(seed=0)
    for t in range(WARMUP):
        vec.step(actions[t])
    t0 = time.perf_counter()
    for t in range(steps):
        vec.step(actions[t])
    rate = E * steps / (time.perf_counter() - t0)
    vec.close()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", nargs="+", default=["small", "paper"])
    ap.add_argument("--envs", nargs="+", type=int, default=[1, 8, 32])
    ap.add_argument("--steps", type=int, default=0, help="vector steps per timing (0: by preset)")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    print(f"{'preset':7s} {'E':>3s} {'mode':15s} {'env steps/s':>12s} {'ratio':>6s}")
    for preset in args.preset:
        cfg = EnvConfig.preset(preset)
        steps = args.steps or (120 if preset == "small" else 40)
        for E in args.envs:
            acts = np.random.default_rng(0).uniform(-1, 1, (steps, E, 2 * cfg.N)).astype(np.float32)
            runs = {
                "separate": lambda: separate(cfg, E, steps, acts),  # noqa: B023
                "vector": lambda: vector(cfg, E, steps, acts, 1),  # noqa: B023
                "vector-threads": lambda: vector(cfg, E, steps, acts, 2),  # noqa: B023
            }
            rates = {name: statistics.median(fn() for _ in range(args.reps))
                     for name, fn in runs.items()}
            for name, rate in rates.items():
                print(f"{preset:7s} {E:3d} {name:15s} {rate:12.0f} {rate / rates['separate']:6.2f}",
                      flush=True)


if __name__ == "__main__":
    main()
