"""Benchmarks of the belief core: medians over repetitions after warm-up, both backends, one run.

    python benchmarks/bench_core.py                 # the full table (takes a few minutes)
    python benchmarks/bench_core.py --quick         # 50^2 and 100^2 only
    python benchmarks/bench_core.py --markdown      # print the table as Markdown (docs/benchmarks.md)
    python benchmarks/bench_core.py --clock thread  # CPU time of the calling thread (busy machine)
    python benchmarks/bench_core.py --levels        # the Rust rows once per instruction set
    python benchmarks/bench_core.py --env           # the env-step rows only (and both step paths)

Rows: one belief step (variance predict, 3 Newton x 8 PCG, variance update; 2 agents' footprints
covered) at 50^2 ... 1000^2 cells with the paper's parameters; PathMI scores for 2 agents at L = 5
(r_c = 5 cells); the full environment step at paper scale (demand drift, sensing, belief, reward,
state), alone and with PathMI's decision. The ratio column is NumPy median / Rust median,
measured in the same run. A second table times the two paths of the env step with the Rust
belief: the whole step in one core call (`hbrl._core.EnvStep`, the default) and the NumPy-path
step (`MultiUAVEnv._python_step`, the reference the first is tested against), interleaved in
rounds so that both see the same load; ratio = NumPy-path median / one-call median.
``--clock thread`` times with the calling thread's CPU time
(`time.thread_time`), which a busy machine's other processes do not inflate by preemption; use it
with one core thread (``HBRL_NUM_THREADS=1``), since other threads' time is not counted.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np

from hbrl import _core
from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.model.belief import LGCPBelief
from hbrl.model.grid import footprint_cells
from hbrl.planners import make_planner, pathmi_scores, pathmi_service_scores
from hbrl.planners.pathmi import PathMIParams, ServiceTerms

PAPER = dict(tau=1.0, beta=0.2, n_newton=3, n_pcg=8, gamma_v=0.002, sigma2_min=0.01,
             sigma2_max=1.0)


CLOCK: Callable[[], float] = time.perf_counter


def sample_times(fn: Callable[[], object], reps: int, warmup: int = 3) -> list[float]:
    """Seconds of each of ``reps`` calls of ``fn`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = CLOCK()
        fn()
        times.append(CLOCK() - t0)
    return times


def median_time(fn: Callable[[], object], reps: int, warmup: int = 3) -> float:
    """Median seconds per call of ``fn`` over ``reps`` calls after ``warmup`` calls."""
    return statistics.median(sample_times(fn, reps, warmup))


def cpu_name() -> str:
    """The CPU's model name (Linux), else the platform's processor string."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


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
        params = PathMIParams(**kw)  # type: ignore[arg-type]
        return median_time(lambda: _core.pathmi(var, visits, stale, mask, pos, bounds, params),
                           reps)
    return median_time(lambda: pathmi_scores(var, visits, stale, mask, pos, bounds, **kw,
                                             backend="numpy"), reps)


def service_case(n: int, backend: str, reps: int) -> float:
    """Service-aware PathMI with the hover candidate (9 candidates), 2 agents, L = 5."""
    mask = np.ones((n, n), bool)
    rng = np.random.default_rng(1)
    var = rng.uniform(0.01, 1, (n, n))
    visits = rng.integers(0, 3, (n, n)).astype(float)
    stale = rng.integers(0, 200, (n, n)).astype(float)
    u = rng.normal(-2.0, 1.0, (n, n))
    delta = 20.0
    pos = np.array([[0.3 * n * delta, 0.5 * n * delta], [0.7 * n * delta, 0.5 * n * delta]])
    bounds = np.array([[0, n * delta, 0, n * delta]] * 2, dtype=float)
    kw = dict(delta=delta, r_c=5 * delta, d_max=15.0, L=5, omega_s=0.1, s_max=200.0,
              service_weight=1.0, w1=5.0, n_s=100.0, pi_req=0.05, hover=True)
    if backend == "rust":
        terms = ServiceTerms(kw["service_weight"], kw["w1"], kw["n_s"], kw["pi_req"], kw["hover"])
        params = PathMIParams(delta, 5 * delta, 15.0, 5, 0.1, 200.0, terms)
        return median_time(lambda: _core.pathmi(var, visits, stale, mask, pos, bounds, params, u),
                           reps)
    return median_time(lambda: pathmi_service_scores(var, visits, stale, u, mask, pos, bounds,
                                                     **kw, backend="numpy"), reps)


def env_stepper(backend: str, decide: bool = False,
                python_step: bool = False) -> Callable[[], None]:
    """One env step at paper scale per call (random actions, or PathMI's decision before it);
    ``python_step`` forces the NumPy-path step (Rust backend only)."""
    env = MultiUAVEnv(EnvConfig.preset("paper", backend=backend))
    env._python_step = python_step
    env.reset(seed=0)
    rng = np.random.default_rng(2)
    actions = rng.uniform(-1, 1, (10_000, 4)).astype(np.float32)
    plan = make_planner("pathmi")
    i = [0]

    def one() -> None:
        a = plan.act(env) if decide else actions[i[0] % len(actions)]
        _, _, term, _, _ = env.step(a)
        i[0] += 1
        if term:
            env.reset()

    return one


def env_case(backend: str, reps: int, decide: bool = False) -> float:
    """Median of one env step at paper scale (see `env_stepper`)."""
    return median_time(env_stepper(backend, decide), reps, warmup=20)


def env_paths(reps: int, decide: bool, rounds: int = 5) -> tuple[float, float]:
    """Medians of the one-call step and the NumPy-path step (Rust belief), timed in alternating
    rounds of ``reps / rounds`` steps each (after 20 warm-up steps of each)."""
    one_call, python = env_stepper("rust", decide), env_stepper("rust", decide, python_step=True)
    t_one: list[float] = []
    t_py: list[float] = []
    for r in range(rounds):
        warm = 20 if r == 0 else 0
        t_one += sample_times(one_call, reps // rounds, warmup=warm)
        t_py += sample_times(python, reps // rounds, warmup=warm)
    return statistics.median(t_one), statistics.median(t_py)


def fmt(t: float) -> str:
    return f"{t * 1e6:.1f} us" if t < 1e-3 else f"{t * 1e3:.2f} ms"


def rust_rows(sizes: list[int], env_only: bool = False) -> list[tuple[str, float]]:
    """The Rust side of every row, in table order (``env_only``: the env-step rows alone)."""
    out = []
    for n in [] if env_only else sizes:
        out.append((f"belief step {n}^2", belief_case(n, "rust", 200 if n <= 200 else
                                                      20 if n <= 500 else 7)))
    for n in [] if env_only else sizes[:3]:
        out.append((f"PathMI N=2 L=5 {n}^2", pathmi_case(n, "rust", 500)))
    if not env_only:
        out.append(("PathMI service + hover, 100^2", service_case(100, "rust", 500)))
    out.append(("env step, paper scale", env_case("rust", 2000)))
    out.append(("env step + PathMI decision", env_case("rust", 1000, decide=True)))
    return out


def numpy_rows(sizes: list[int], env_only: bool = False) -> list[float]:
    out: list[float] = []
    if not env_only:
        out += [belief_case(n, "numpy", 30 if n <= 200 else 5 if n <= 500 else 3) for n in sizes]
        out += [pathmi_case(n, "numpy", 5) for n in sizes[:3]]
        out.append(service_case(100, "numpy", 5))
    out.append(env_case("numpy", 300))
    out.append(env_case("numpy", 100, decide=True))
    return out


def ns_per_cell_iteration(name: str, t: float) -> str:
    """A belief step's time per cell per CG iteration (3 Newton x 8 PCG = 24), in ns."""
    if not name.startswith("belief step "):
        return ""
    n = int(name.split()[2].split("^")[0])
    return f"{t * 1e9 / (n * n * 24):.2f}"


def main() -> None:
    global CLOCK
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--clock", choices=("wall", "thread"), default="wall")
    ap.add_argument("--levels", action="store_true", help="time the Rust rows on every level")
    ap.add_argument("--env", action="store_true", help="the env-step rows only")
    args = ap.parse_args()
    if args.clock == "thread":
        CLOCK = time.thread_time
    sizes = [50, 100] if args.quick else [50, 100, 200, 500, 1000]
    best = _core.simd_level()
    levels = _core.simd_levels() if args.levels else [best]
    timed = {}
    for level in levels:
        _core.set_simd_level(level)
        timed[level] = rust_rows(sizes, args.env)
    _core.set_simd_level(best)
    ref = numpy_rows(sizes, args.env)
    paths = [(name, *env_paths(reps, decide)) for name, reps, decide in (
        ("env step, paper scale", 2000, False), ("env step + PathMI decision", 1000, True))]
    names = [name for name, _ in timed[best]]
    head = (f"CPU: {cpu_name()}; core instruction set: {best} (levels {', '.join(levels)}); "
            f"threads: {_core.num_threads()} (HBRL_NUM_THREADS="
            f"{os.environ.get('HBRL_NUM_THREADS', '')}); clock: {args.clock}")
    cols = [f"Rust {lv}" for lv in levels]
    if args.markdown:
        print(head, "\n")
        print("| case | " + " | ".join(cols) + " | NumPy | ratio | ns/cell/CG it |")
        print("| --- | " + " | ".join("---:" for _ in cols) + " | ---: | ---: | ---: |")
        for k, name in enumerate(names):
            rs = [timed[lv][k][1] for lv in levels]
            r = timed[best][k][1]
            print(f"| {name} | " + " | ".join(fmt(x) for x in rs)
                  + f" | {fmt(ref[k])} | {ref[k] / r:.1f}x | {ns_per_cell_iteration(name, r)} |")
    else:
        print(head)
        print(f"{'case':32s} " + " ".join(f"{c:>12s}" for c in cols)
              + f" {'numpy':>12s} {'ratio':>8s} {'ns/cell/it':>10s}")
        for k, name in enumerate(names):
            rs = [timed[lv][k][1] for lv in levels]
            r = timed[best][k][1]
            print(f"{name:32s} " + " ".join(f"{fmt(x):>12s}" for x in rs)
                  + f" {fmt(ref[k]):>12s} {ref[k] / r:>7.1f}x"
                  + f" {ns_per_cell_iteration(name, r):>10s}")
    print_paths(paths, args.markdown)


def print_paths(paths: list[tuple[str, float, float]], markdown: bool) -> None:
    """The second table: one core call vs the NumPy-path step, both on the Rust belief."""
    print()
    if markdown:
        print("| case | one core call | NumPy-path step | ratio |")
        print("| --- | ---: | ---: | ---: |")
        for name, one, py in paths:
            print(f"| {name} | {fmt(one)} | {fmt(py)} | {py / one:.2f}x |")
        return
    print(f"{'case':32s} {'one call':>12s} {'NumPy path':>12s} {'ratio':>8s}")
    for name, one, py in paths:
        print(f"{name:32s} {fmt(one):>12s} {fmt(py):>12s} {py / one:>7.2f}x")


if __name__ == "__main__":
    main()
