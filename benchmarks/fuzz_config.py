"""Fuzz the configuration surface: every command line ends with exit 0 or 2, quickly and quietly.

Hypothesis generates TOML configs (known and unknown fields, values of every type, extreme
numbers, NaN and infinity, tables nested wrongly, sections that are not tables, text that is not
TOML) and command lines for ``explore``, ``train``, ``evaluate`` and ``sweep`` on the ``small``
preset. Each case runs in this process through `hbrl.cli.main` with a time budget; it fails if
it exits with anything but 0 or 2, prints a traceback, shows a warning (other than the commands'
deliberate ones), writes more than one error line, or runs out of its budget. Fields that make a
valid run long (``T``, ``K``, episodes, network widths ...) are drawn small, or large enough to
be refused before anything runs; the memory limit is set to 2 GiB (``HBRL_MEMORY_LIMIT``) so that
no case can take the machine's memory.

    python benchmarks/fuzz_config.py --cases 2000 --out /tmp/fuzz   # figures; failures saved

The test suite runs a fast subset (tests/test_reliability.py).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import shutil
import signal
import statistics
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

#: The commands' deliberate warnings (training.py), shown as one "warning:" line: not failures.
DELIBERATE = ("uses no warm start; ignoring", "differs from the config's", "skipping checkpoint",
              "ignoring ")
BUDGET_S = 120.0  #: time budget of one case
MEMORY_LIMIT = "2G"

def mostly(valid: st.SearchStrategy[Any], *odd: st.SearchStrategy[Any], weight: int = 6
           ) -> st.SearchStrategy[Any]:
    """``valid`` ``weight`` times as often as each of the ``odd`` strategies. (The branch comes
    from a wide integer modulo the weights: hypothesis draws small choices far more often than
    a uniform pick would, which ``st.one_of`` would follow.)"""

    @st.composite
    def pick(draw: Any) -> Any:
        return draw(valid if (k := _roll(draw, weight + len(odd))) < weight else odd[k - weight])

    return pick()


def _roll(draw: Any, n: int) -> int:
    """A near-uniform integer in ``[0, n)``; 0 when hypothesis draws its simplest example or the
    top of the range (both of which it favours)."""
    return draw(st.integers(0, n * 2**20)) % n


# -- values --------------------------------------------------------------------------------------

EXTREME_FLOATS = [0.0, -0.0, 1e-300, 5e-324, 1e-12, 1e-6, 0.5, 1.0, 2.0, 1e6, 1e12, 1e13, 1e38,
                  1e300, 1.7e308, -1.0, -1e300, float("nan"), float("inf"), float("-inf")]
EXTREME_INTS = [0, 1, 2, -1, -(2**63), 2**31, 2**53, 2**63 - 1, 10**9, 10**12, 2**64, 10**30]
garbage = st.one_of(
    st.text(max_size=12), st.booleans(), st.lists(st.integers(-5, 5), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(0, 3), max_size=2),
    st.just([[1, 2], "x"]), st.just({"nested": {"deep": 1}}),
)
any_number = st.one_of(st.sampled_from(EXTREME_FLOATS), st.sampled_from(EXTREME_INTS),
                       st.floats(allow_nan=True, allow_infinity=True),
                       st.integers(-(2**70), 2**70))

#: Fields whose valid values make a run long: drawn small (valid) or huge (refused at once).
SMALL_WORK = {
    "env.T": (1, 40), "env.N": (1, 6), "env.n_newton": (1, 6), "env.n_pcg": (1, 20),
    "env.L": (1, 6), "env.J_max": (1, 8), "env.J_min": (1, 8), "env.k_sub": (1, 6),
    "env.patch_size": (1, 7), "explore.K_w": (1, 3), "train.K": (1, 4),
    "train.batch_size": (1, 64), "train.bc_epochs": (1, 3), "train.offline_updates": (0, 30),
    "train.roll_in_steps": (0, 30), "train.roll_in_decay_episodes": (0, 3),
    "train.demo_decay_episodes": (0, 3), "train.torch_threads": (0, 2),
    "train.n_critics": (1, 3), "train.bc_batch_size": (1, 64), "train.checkpoint_every": (1, 3),
    "train.buffer_size": (1, 20_000),  # 10^7 rows run minutes: every checkpoint writes 1.1 GB
}
REFUSED_HUGE = [10**9, 10**12, 2**62, 2**63 - 1]
#: Real-valued sizes: valid values are drawn so that the grid stays at most 100 x 100 cells.
LENGTH_RANGE = {"env.Lx": (20.0, 2000.0), "env.Ly": (20.0, 2000.0), "env.delta": (20.0, 400.0)}


def _field_values(section: str, f: dataclasses.Field[Any]) -> st.SearchStrategy[Any]:
    key = f"{section}.{f.name}"
    kind = str(f.type)
    default = f.default if f.default is not dataclasses.MISSING else None
    if key in SMALL_WORK:
        lo, hi = SMALL_WORK[key]
        valid = st.integers(lo, hi)
        return mostly(valid, st.sampled_from(REFUSED_HUGE), st.integers(-3, 0),
                      st.floats(0.5, 9.5), garbage)
    if key in LENGTH_RANGE:
        lo, hi = LENGTH_RANGE[key]
        return mostly(st.floats(lo, hi), st.sampled_from([1e9, 1e12, 1e13]), any_number, garbage)
    if key == "train.hidden":
        return mostly(st.lists(st.integers(1, 64), min_size=1, max_size=3), st.just([]),
                      st.just([10**9]), st.lists(any_number, max_size=2), garbage)
    if key == "env.subregions":
        rect = st.lists(st.one_of(st.floats(0, 400), any_number), min_size=0, max_size=5)
        return st.one_of(st.lists(rect, max_size=4), garbage)
    if kind == "str":
        choices = _choices(section, f.name)
        return mostly(st.sampled_from(choices), st.text(max_size=10), any_number, garbage) \
            if choices else st.one_of(st.text(max_size=20), garbage)
    if kind == "bool":
        return mostly(st.booleans(), garbage, any_number)
    if kind in ("float", "int") and isinstance(default, (int, float)):
        scaled = st.sampled_from([0.0, 1e-9, 0.1, 0.5, 1.0, 2.0, 10.0, 1e3]).map(
            lambda m: type(default)(default * m) if kind == "int" else default * m)
        return mostly(st.one_of(st.just(default), scaled), any_number, garbage)
    return st.one_of(any_number, garbage)


def _choices(section: str, name: str) -> list[str]:
    known = {
        "env.layout": ["strips", "rects"], "env.overlap": ["none", "partial", "high"],
        "env.init": ["center", "random"], "env.demand": ["gaussian", "raster", "points"],
        "env.likelihood": ["cumulative", "instant"], "env.solver": ["pcg", "pcg_tol", "cholesky"],
        "env.backend": ["rust", "numpy"], "env.overlap_penalty": ["variance", "fixed", "none"],
        "env.observation": ["state", "patch", "map"],
        "explore.planner": ["pathmi", "ucb", "lawnmower", "random", "pathmi_service", "oracle"],
        "train.method": ["hbrl", "sac", "lgcp", "bc", "buffer_only", "belief_only", "hbrl_plus"],
        "train.planner_in_loop": ["off", "q_select", "roll_in"],
        "train.ent_coef_init": ["auto", "auto_0.1", "0.2", "auto_-1", "0"],
        "env.demand_file": ["", "points.csv", "raster.npy", "empty.csv", "header.csv", "nope.csv"],
    }
    return known.get(f"{section}.{name}", [])


def _section(section: str, cls: type) -> st.SearchStrategy[dict[str, Any]]:
    fs = [f for f in dataclasses.fields(cls) if not f.name.startswith("_")]
    picks = st.lists(st.sampled_from(fs), max_size=4, unique_by=lambda f: f.name)
    unknown = st.dictionaries(st.sampled_from(["radius", "gama_v", "NN", "k", "Kw", "x.y"]),
                              any_number, max_size=1)

    @st.composite
    def build(draw: Any) -> dict[str, Any]:
        out = {f.name: draw(_field_values(section, f)) for f in draw(picks)}
        if _roll(draw, 10) == 9:
            out.update(draw(unknown))
        return out

    return build()


def config_docs() -> st.SearchStrategy[dict[str, Any]]:
    """A TOML document: sections of fields, sometimes nested or shaped wrongly."""
    from hbrl.config import EnvConfig, ExploreConfig, TrainConfig

    sections = st.fixed_dictionaries({}, optional={
        "env": _section("env", EnvConfig), "explore": _section("explore", ExploreConfig),
        "train": _section("train", TrainConfig),
    })
    wrong = st.one_of(
        st.fixed_dictionaries({"env": st.one_of(any_number, st.text(max_size=5), st.lists(
            st.integers(0, 3), max_size=2))}),
        st.fixed_dictionaries({"envs": st.just({"N": 2})}),
        st.fixed_dictionaries({"N": st.integers(0, 5)}),
        st.fixed_dictionaries({"env": st.fixed_dictionaries({"N": st.just({"value": 2})})}),
        st.fixed_dictionaries({"preset": st.one_of(st.sampled_from(["small", "paper", "huge"]),
                                                   any_number)}),
    )
    return mostly(sections, wrong, weight=12)


def toml_texts(cap_T: bool = False) -> st.SearchStrategy[str]:
    """TOML text of `config_docs`, sometimes not TOML at all. ``cap_T``: a document whose
    ``[env]`` has no ``T`` gets ``T = 25`` (short SAC runs; above learning_starts = 20)."""
    def dump(doc: dict[str, Any]) -> str:
        if cap_T and isinstance(doc.get("env", {}), dict):
            doc = {**doc, "env": {"T": 25, **doc.get("env", {})}}
        try:
            return tomli_w.dumps(doc)
        except (TypeError, ValueError):  # a value TOML cannot hold
            return "[env]\nN = \"unwritable\"\n"

    not_toml = st.sampled_from(["N == 2 [[\n", "[env\nT = 1\n", "\x00\x01", "[env]\nN = \n",
                                "[env]\nT = 1_000_000_000\n", "[[env]]\nN = 2\n"])
    return mostly(config_docs().map(dump), not_toml, weight=12)


# -- command lines -------------------------------------------------------------------------------

def _opt(name: str, values: st.SearchStrategy[Any]) -> st.SearchStrategy[list[str]]:
    return st.one_of(st.just([]), values.map(lambda v: [name, str(v)]))


small_int = mostly(st.integers(1, 3), st.sampled_from([0, -1, 10**12, "x"]), weight=10)
seed = mostly(st.integers(0, 5), st.sampled_from([-1, 2**32 - 1, 2**32, 10**20, "s"]), weight=10)


@dataclass
class Case:
    command: str
    toml: str
    args: list[str]
    extra: dict[str, Any] = field(default_factory=dict)


@st.composite
def cases(draw: Any, command: str | None = None) -> Case:
    """A case: 5 explore, 3 train, 2 evaluate, 2 sweep in 12, or only ``command``."""
    if command is None:
        weights = ["explore"] * 5 + ["train"] * 3 + ["evaluate"] * 2 + ["sweep"] * 2
        command = weights[_roll(draw, len(weights))]
    text = draw(toml_texts(cap_T=command != "explore"))
    use_config = _roll(draw, 10) < 9
    args: list[str] = ["--preset", draw(st.sampled_from(["small"] * 8 + ["paper", "x"]))] \
        if command != "evaluate" and command != "sweep" else []
    if command == "explore":
        args += (["--config", "{config}"] if use_config else [])
        args += draw(_opt("--episodes", small_int)) + draw(_opt("--seed", seed))
        args += draw(_opt("--planner", st.sampled_from(["pathmi", "ucb", "lawnmower", "random",
                                                        "oracle", "magic"])))
        args += ["--out", draw(st.sampled_from(["{tmp}/b.npz", "{tmp}", "{tmp}/no/such/b.npz"]))]
    elif command == "train":  # K capped: at most 5 episodes (SAC updates are the slow part)
        args += (["--config", "{config}"] if use_config else [])
        episodes = mostly(st.integers(1, 5), st.sampled_from([0, -1, "x"]), weight=10)
        args += ["--episodes", str(draw(episodes)), *draw(_opt("--seed", seed))]
        args += draw(_opt("--method", st.sampled_from(["sac", "lgcp", "hbrl", "bc", "ppo"])))
        args += draw(_opt("--p-loss", st.sampled_from([0.0] * 4 + [0.5] * 4 + [1.0, -0.1, "x"])))
        args += draw(_opt("--warm-start", st.sampled_from(["{buffer}", "{tmp}/none.npz",
                                                           "{config}"])))
        args += draw(st.sampled_from([[], ["--bc"], ["--no-belief-transfer"], ["--resume"]]))
        args += ["--out", "{tmp}/run"]
    elif command == "evaluate":
        args += draw(st.lists(st.sampled_from(["{run_lgcp}", "{run_sac}", "{tmp}/none", "{tmp}"]),
                              min_size=1, max_size=2))
        args += ["--episodes", str(draw(mostly(st.just(0), st.just(1), st.just(-1), weight=4)))]
        args += [*draw(_opt("--seed", seed)), "--out", "{tmp}/ev"]
        args += draw(mostly(st.just([]), st.just(["--report"]), weight=9))
    else:
        args += ["{experiment}", "--out", "{tmp}/sw", "--no-report"]
        args += draw(mostly(st.just(["--dry-run"]), st.just(["--no-run"]), st.just([]), weight=3))
        args += draw(_opt("--seeds", st.sampled_from([1, 1, 0, 10**6])))
        args += draw(_opt("--episodes", st.sampled_from([1, 2, 0])))
        args += draw(_opt("--methods", st.sampled_from(["lgcp", "sac", "lgcp,sac", "magic", ","])))
        args += draw(_opt("--set", st.sampled_from(["env.T=10", "env.N=50", "env.T=[1]", "x=1",
                                                    "env.gamma_v=1e308", "train.batch_size=10**9"])))
    extra: dict[str, Any] = {}
    if command == "evaluate":
        extra["replace_config"] = draw(st.booleans())
    if command == "sweep":
        extra["experiment"] = draw(st.sampled_from(["lgcp", "sac", "bad"]))
    if _roll(draw, 20) == 19:
        args.insert(0 if draw(st.booleans()) else len(args), draw(st.sampled_from(
            ["--bogus", "--episodes", "--out"])))
    return Case(command, text, [command, *args], extra)


# -- running -------------------------------------------------------------------------------------

class Budget(BaseException):
    """A case ran out of its time budget (a BaseException: the CLI's handlers let it through)."""


@dataclass
class Outcome:
    code: int | str
    seconds: float
    stderr: str
    stdout: str
    problem: str | None


def prepare(root: Path) -> dict[str, str]:
    """Files the cases refer to: a buffer, two finished runs, demand files, experiments."""
    from hbrl.cli import main

    root.mkdir(parents=True, exist_ok=True)
    paths = {"buffer": str(root / "buffer.npz"), "run_lgcp": str(root / "lgcp"),
             "run_sac": str(root / "sac")}
    if not Path(paths["buffer"]).is_file():
        _quiet(main, ["explore", "--preset", "small", "--episodes", "2", "--out", paths["buffer"]])
    for method in ("lgcp", "sac"):
        if not (Path(paths[f"run_{method}"]) / "run.json").is_file():
            shutil.rmtree(paths[f"run_{method}"], ignore_errors=True)
            _quiet(main, ["train", "--preset", "small", "--method", method, "--episodes", "2",
                          "--out", paths[f"run_{method}"]])
    import numpy as np

    (root / "points.csv").write_text("x,y\n100,100\n300,250\n")
    (root / "header.csv").write_text("x,y\n")
    (root / "empty.csv").write_text("")
    np.save(root / "raster.npy", np.ones((20, 20)))
    return paths


def _quiet(fn: Any, argv: list[str]) -> None:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        try:
            fn(argv)
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise RuntimeError(f"setup failed: hbrl {' '.join(argv)} -> {exc.code}") from None


def _experiment(kind: str, base: str) -> str:
    methods = {"lgcp": '["lgcp"]', "sac": '["sac"]', "bad": '["x"]'}[kind]
    return (f'name = "fz"\npreset = "small"\nmethods = {methods}\nseeds = 1\nepisodes = 1\n'
            f"{base}")


def run_case(case: Case, files: dict[str, str], budget: float = BUDGET_S) -> Outcome:
    """Run one case in a fresh folder; classify its outcome (``problem`` is None when fine)."""
    from hbrl.cli import main

    tmp = Path(tempfile.mkdtemp(prefix="hbrl-fuzz-"))
    try:
        cfg = tmp / "config.toml"
        body = case.toml.replace('"points.csv"', f'"{Path(files["buffer"]).parent}/points.csv"')
        for name in ("raster.npy", "empty.csv", "header.csv"):
            body = body.replace(f'"{name}"', f'"{Path(files["buffer"]).parent}/{name}"')
        cfg.write_text(body, encoding="utf-8", errors="surrogateescape")
        subs = {**files, "tmp": str(tmp), "config": str(cfg)}
        if case.command == "evaluate" and case.extra.get("replace_config"):
            for key in ("run_lgcp", "run_sac"):
                dst = tmp / key
                shutil.copytree(files[key], dst)
                (dst / "config.toml").write_text(body, encoding="utf-8", errors="surrogateescape")
                subs[key] = str(dst)
        if case.command == "sweep":
            exp = tmp / "exp.toml"
            base = "" if body.startswith("\x00") else "\n".join(
                ("[base." + line[1:] if line.startswith("[") and not line.startswith("[[")
                 else line) for line in body.splitlines())
            exp.write_text(_experiment(case.extra.get("experiment", "lgcp"), base),
                           encoding="utf-8", errors="surrogateescape")
            subs["experiment"] = str(exp)
        argv = [a.format(**subs) if "{" in a else a for a in case.args]
        return _run(main, argv, budget)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_main(main: Any, argv: list[str], budget: float, cpu_budget: float | None = None
             ) -> tuple[int | str, float, float, str, str]:
    """``main(argv)`` in this process, its output captured, stopped after ``budget`` wall seconds
    (and ``cpu_budget`` CPU seconds of this process, if given): ``(exit code, or "timeout", or
    "escaped ..." for an exception that left main; wall s; CPU s; stderr; stdout)``. Both fuzz
    benchmarks run their cases through it."""
    def over(signum: int, frame: Any) -> None:
        raise Budget

    out, err = io.StringIO(), io.StringIO()
    old = signal.signal(signal.SIGALRM, over), signal.signal(signal.SIGPROF, over)
    signal.setitimer(signal.ITIMER_REAL, budget)
    if cpu_budget is not None:
        signal.setitimer(signal.ITIMER_PROF, cpu_budget)
    t0, c0 = time.perf_counter(), time.process_time()
    code: int | str
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main(argv)
                code = 0
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except Budget:
        code = "timeout"
    except BaseException as exc:  # an escape from main is a failure to report
        code = f"escaped {type(exc).__name__}: {exc}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.setitimer(signal.ITIMER_PROF, 0)
        signal.signal(signal.SIGALRM, old[0])
        signal.signal(signal.SIGPROF, old[1])
    return code, time.perf_counter() - t0, time.process_time() - c0, err.getvalue(), \
        out.getvalue()


def _run(main: Any, argv: list[str], budget: float) -> Outcome:
    code, seconds, _, stderr, stdout = run_main(main, argv, budget)
    return Outcome(code, seconds, stderr, stdout, _problem(code, stderr, stdout))


def problem(code: int | str, stderr: str, stdout: str, deliberate: tuple[str, ...]) -> str | None:
    """Why a case failed, or None: an exit code other than 0 or 2, a traceback, a warning other
    than the ``deliberate`` ones, or an exit 2 without exactly one error line."""
    if code not in (0, 2):
        return f"exit {code}"
    if "Traceback" in stderr or "Traceback" in stdout:
        return "traceback"
    lines = [line for line in stderr.splitlines() if line.strip()]
    for line in lines:
        if line.startswith("warning:") and not any(d in line for d in deliberate):
            return "warning"
        if "Warning:" in line or "Warning)" in line:
            return "python warning"
    errors = [line for line in lines if line.startswith("error:")]
    if code == 2 and (len(errors) != 1 or len(lines) - len(errors) > 1):
        return "not one error line"
    return None


def _problem(code: int | str, stderr: str, stdout: str) -> str | None:
    return problem(code, stderr, stdout, DELIBERATE)


# -- the benchmark ---------------------------------------------------------------------------------

def fuzz(n: int, files: dict[str, str], budget: float = BUDGET_S, on_case: Any = None,
         shard: tuple[int, int] = (0, 1), command: str | None = None
         ) -> list[tuple[Case, Outcome]]:
    """Run ``n`` generated cases (the same ones every time: derandomised); return them all.
    ``shard = (k, W)`` runs only the cases ``i`` with ``i % W == k`` (all are generated);
    ``command`` draws cases of that command only."""
    os.environ.setdefault("HBRL_MEMORY_LIMIT", MEMORY_LIMIT)
    results: list[tuple[Case, Outcome]] = []

    index = [0]

    @settings(max_examples=n, deadline=None, database=None, derandomize=True,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=cases(command))
    def one(case: Case) -> None:
        index[0] += 1
        if (index[0] - 1) % shard[1] != shard[0]:
            return
        res = run_case(case, files, budget)
        results.append((case, res))
        if on_case is not None:
            on_case(len(results), case, res)

    one()
    return results


def summary(results: list[tuple[Case, Outcome]]) -> dict[str, Any]:
    times = [r.seconds for _, r in results]
    by_cmd: dict[str, Counter[str]] = {}
    for case, r in results:
        by_cmd.setdefault(case.command, Counter())[str(r.code)] += 1
    return {
        "cases": len(results), "exit_codes": dict(Counter(str(r.code) for _, r in results)),
        "by_command": {k: dict(v) for k, v in sorted(by_cmd.items())},
        "median_s": statistics.median(times) if times else 0.0,
        "max_s": max(times) if times else 0.0, "total_s": sum(times),
        "failures": [{"problem": r.problem, "argv": c.args, "toml": c.toml,
                      "stderr": r.stderr[-2000:], "extra": c.extra}
                     for c, r in results if r.problem],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=Path("/tmp/hbrl-fuzz"))
    ap.add_argument("--budget", type=float, default=BUDGET_S, help="seconds per case")
    ap.add_argument("--workers", type=int, default=1, help="processes, each a share of the cases")
    ap.add_argument("--shard", type=int, default=-1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    files = prepare(args.out / "fixtures")
    if args.workers > 1 and args.shard < 0:
        _parallel(args)
        return
    t0 = time.perf_counter()

    def progress(i: int, case: Case, r: Outcome) -> None:
        if r.problem or i % 50 == 0 or r.seconds > 30:
            print(f"[{i}] {time.perf_counter() - t0:.0f} s, {case.command}: exit {r.code} in "
                  f"{r.seconds:.0f} s" + (f" PROBLEM {r.problem}: {r.stderr.strip()[-300:]!r} "
                                          f"argv {case.args} toml {case.toml[:300]!r}"
                                          if r.problem else ""), flush=True)

    shard = (max(args.shard, 0), args.workers if args.shard >= 0 else 1)
    results = fuzz(args.cases, files, budget=args.budget, on_case=progress, shard=shard)
    s = summary(results)
    name = f"shard{args.shard}.json" if args.shard >= 0 else "summary.json"
    (args.out / name).write_text(json.dumps({**s, "times": [r.seconds for _, r in results],
                                             "codes": [str(r.code) for _, r in results],
                                             "commands": [c.command for c, _ in results]},
                                            indent=2, default=str) + "\n")
    if args.shard >= 0:
        return
    print(json.dumps({k: v for k, v in s.items() if k != "failures"}, indent=2))
    print(f"{len(s['failures'])} failures; details in {args.out / 'summary.json'}")
    sys.exit(1 if s["failures"] else 0)


def _parallel(args: argparse.Namespace) -> None:
    """Run ``--workers`` shards as child processes and merge their figures."""
    import subprocess

    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, __file__, "--cases", str(args.cases), "--out",
                               str(args.out), "--budget", str(args.budget), "--workers",
                               str(args.workers), "--shard", str(k)]) for k in range(args.workers)]
    for p in procs:
        p.wait()
    parts = [json.loads((args.out / f"shard{k}.json").read_text()) for k in range(args.workers)]
    times = [t for p in parts for t in p["times"]]
    by_cmd: dict[str, Counter[str]] = {}
    for p in parts:
        for cmd, code in zip(p["commands"], p["codes"], strict=True):
            by_cmd.setdefault(cmd, Counter())[code] += 1
    s = {"cases": len(times), "workers": args.workers,
         "exit_codes": dict(Counter(c for p in parts for c in p["codes"])),
         "by_command": {k: dict(v) for k, v in sorted(by_cmd.items())},
         "median_s": statistics.median(times), "max_s": max(times), "total_s": sum(times),
         "wall_s": time.perf_counter() - t0, "failures": [f for p in parts for f in p["failures"]]}
    (args.out / "summary.json").write_text(json.dumps(s, indent=2, default=str) + "\n")
    print(json.dumps({k: v for k, v in s.items() if k != "failures"}, indent=2))
    print(f"{len(s['failures'])} failures; details in {args.out / 'summary.json'}")
    sys.exit(1 if s["failures"] else 0)


if __name__ == "__main__":
    main()
