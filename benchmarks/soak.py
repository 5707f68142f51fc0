"""Soak run: 10^5 environment steps at paper scale; RSS and step time per block of steps.

    python benchmarks/soak.py [--steps 100000] [--block 10000] [--preset paper]

Prints, for each block, the resident set size (MiB) and the median step time, so a leak or a
slowdown over time shows as a trend. Random actions; the episode resets every T steps.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np

from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv


def rss_mib() -> float:
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--block", type=int, default=10_000)
    ap.add_argument("--preset", default="paper")
    args = ap.parse_args()
    env = MultiUAVEnv(EnvConfig.preset(args.preset))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    print(f"{'steps':>8s} {'RSS MiB':>9s} {'median step':>12s}")
    times: list[float] = []
    for i in range(1, args.steps + 1):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        t0 = time.perf_counter()
        _, _, term, _, _ = env.step(a)
        times.append(time.perf_counter() - t0)
        if term:
            env.reset()
        if i % args.block == 0:
            print(f"{i:8d} {rss_mib():9.1f} {statistics.median(times) * 1e6:9.1f} us", flush=True)
            times.clear()


if __name__ == "__main__":
    main()
