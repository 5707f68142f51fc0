"""Benchmarks of the belief core: medians over repetitions after warm-up, both backends, one run.

    python benchmarks/bench_core.py                 # the full table (takes a few minutes)
    python benchmarks/bench_core.py --quick         # 50^2 and 100^2 only
    python benchmarks/bench_core.py --markdown      # print the table as Markdown (docs/benchmarks.md)

Rows: one belief step (variance predict, 3 Newton x 8 PCG, variance update; 2 agents' footprints
covered) at 50^2 ... 1000^2 cells with the paper's parameters; PathMI scores for 2 agents at L = 5
(r_c = 5 cells); the full environment step at paper scale (demand drift, sensing, belief, reward,
state). The ratio column is NumPy median / Rust median, measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np

from hbrl import _core
from hbrl.belief import LGCPBelief
from hbrl.config import EnvConfig
from hbrl.env import MultiUAVEnv
from hbrl.grid import footprint_cells
from hbrl.planners import pathmi_scores

PAPER = dict(tau=1.0, beta=0.2, n_newton=3, n_pcg=8, gamma_v=0.002, sigma2_min=0.01,
             sigma2_max=1.0)


def median_time(fn: Callable[[], object], reps: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def belief_case(n: int, backend: str, reps: int) -> float:
    mask = np.ones((n, n), bool)
    b = LGCPBelief(mask, **PAPER, backend=backend)  # type: ignore[arg-type]
    delta = 20.0
    pos = np.array([[0.3 * n * delta, 0.5 * n * delta], [0.7 * n * delta, 0.5 * n * delta]])
    cells = np.concatenate(footprint_cells(mask, pos, delta, 5 * delta))
    e = np.zeros(n * n, bool)
    e[cells] = True
    e = e.reshape(n, n)
    rng = np.random.default_rng(0)
    y = np.where(e, rng.binomial(100, 0.02, (n, n)), 0).astype(float)
    return median_time(lambda: b.step(y, e), reps)


def pathmi_case(n: int, backend: str, reps: int) -> float:
    mask = np.ones((n, n), bool)
    rng = np.random.default_rng(1)
    var = rng.uniform(0.01, 1, (n, n))
    visits = rng.integers(0, 3, (n, n)).astype(float)
    stale = rng.integers(0, 200, (n, n)).astype(float)
    delta = 20.0
    pos = np.array([[0.3 * n * delta, 0.5 * n * delta], [0.7 * n * delta, 0.5 * n * delta]])
    bounds = np.array([[0, n * delta, 0, n * delta]] * 2, dtype=float)
    kw = dict(delta=delta, r_c=5 * delta, d_max=15.0, L=5, omega_s=0.1, s_max=200.0)
    if backend == "rust":  # the core function itself, without the Python-side validation
        return median_time(lambda: _core.pathmi_scores(var, visits, stale, mask, pos, bounds,
                                                       *kw.values()), reps)
    return median_time(lambda: pathmi_scores(var, visits, stale, mask, pos, bounds, **kw,
                                             backend="numpy"), reps)


def env_case(backend: str, reps: int) -> float:
    env = MultiUAVEnv(EnvConfig.preset("paper", backend=backend))
    env.reset(seed=0)
    rng = np.random.default_rng(2)
    actions = rng.uniform(-1, 1, (10_000, 4)).astype(np.float32)
    i = [0]

    def one() -> None:
        _, _, term, _, _ = env.step(actions[i[0] % len(actions)])
        i[0] += 1
        if term:
            env.reset()

    return median_time(one, reps, warmup=20)


def fmt(t: float) -> str:
    return f"{t * 1e6:.1f} us" if t < 1e-3 else f"{t * 1e3:.2f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    sizes = [50, 100] if args.quick else [50, 100, 200, 500, 1000]
    rows = []
    for n in sizes:
        reps_r = 200 if n <= 200 else 20 if n <= 500 else 7
        reps_n = 30 if n <= 200 else 5 if n <= 500 else 3
        r, p = belief_case(n, "rust", reps_r), belief_case(n, "numpy", reps_n)
        rows.append((f"belief step {n}^2", r, p))
    for n in sizes[:3]:
        r, p = pathmi_case(n, "rust", 500), pathmi_case(n, "numpy", 5)
        rows.append((f"PathMI N=2 L=5 {n}^2", r, p))
    rows.append(("env step, paper scale", env_case("rust", 2000), env_case("numpy", 300)))
    head = f"threads: {_core.num_threads()} (HBRL_NUM_THREADS={os.environ.get('HBRL_NUM_THREADS', '')})"
    if args.markdown:
        print(head, "\n")
        print("| case | Rust median | NumPy median | ratio |\n| --- | ---: | ---: | ---: |")
        for name, r, p in rows:
            print(f"| {name} | {fmt(r)} | {fmt(p)} | {p / r:.1f}x |")
    else:
        print(head)
        print(f"{'case':28s} {'rust':>12s} {'numpy':>12s} {'ratio':>8s}")
        for name, r, p in rows:
            print(f"{name:28s} {fmt(r):>12s} {fmt(p):>12s} {p / r:>7.1f}x")


if __name__ == "__main__":
    main()
