"""Bad input, interruptions, concurrent writers and long runs: every failure is clear and harmless."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import rewrite_npz
from hbrl.model.belief import U_BOUND, LGCPBelief
from hbrl.storage import buffer
from hbrl.storage.io import OutputError, atomic_write

PROBES = str(Path(__file__).resolve().parent / "probes.py")  #: hbrl with event hooks (probes.py)
TIMEOUT_S = 900.0  #: how long a test waits for an event before it fails, saying which


def hbrl(*args: str, cwd: Path | None = None, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hbrl.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


def read_line(proc: subprocess.Popen[str], what: str) -> str:
    """The next line of the command's stdout, or a failure naming ``what`` (and what the command
    said) when it ends or says nothing for `TIMEOUT_S`."""
    import selectors

    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if not sel.select(timeout=TIMEOUT_S):
        proc.kill()
        pytest.fail(f"no line for {what} within {TIMEOUT_S:.0f} s")
    line = proc.stdout.readline()
    if not line:
        _, err = proc.communicate()
        pytest.fail(f"the command ended (exit {proc.returncode}) before {what}: {err}")
    return line.strip()


def wait_for(what: str, ready: Callable[[], bool], proc: subprocess.Popen[str]) -> None:
    """Wait until ``ready()``; fail naming ``what`` if the command ends first or `TIMEOUT_S`
    passes (a poll that gives up silently would let the test go on as if it had happened)."""
    end = time.monotonic() + TIMEOUT_S
    while not ready():
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"the command ended (exit {proc.returncode}) before {what}: {err}")
        if time.monotonic() > end:
            proc.kill()
            pytest.fail(f"no {what} within {TIMEOUT_S:.0f} s")
        time.sleep(0.2)


@pytest.fixture(scope="module")
def good_buffer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("buf") / "buffer.npz"
    r = hbrl("explore", "--preset", "small", "--episodes", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def _bad_inputs(tmp: Path, buf: Path) -> list[tuple[str, list[str], str]]:
    """(case, command line, what the one-line error must name)."""
    with np.load(buf, allow_pickle=False) as npz:
        obs, rewards, u = npz["obs"], npz["rewards"], npz["belief_u"]
    files = {}

    def write(name: str, text: str | bytes) -> str:
        p = tmp / name
        p.write_bytes(text.encode() if isinstance(text, str) else text)
        files[name] = p
        return str(p)

    random_bytes = write("random.npz", os.urandom(3000))
    truncated = write("truncated.npz", buf.read_bytes()[: buf.stat().st_size // 2])
    empty = tmp / "empty.npz"
    with zipfile.ZipFile(empty, "w"):
        pass
    pickled = rewrite_npz(buf, tmp / "pickled.npz", obs=np.array([object()] * 4, dtype=object))
    missing = rewrite_npz(buf, tmp / "missing.npz", belief_u=None)
    shape = rewrite_npz(buf, tmp / "shape.npz", obs=obs[:, :-1])
    dtype = rewrite_npz(buf, tmp / "dtype.npz", obs=obs.astype(np.int64))
    nan = rewrite_npz(buf, tmp / "nan.npz", rewards=np.full_like(rewards, np.nan))
    inf = rewrite_npz(buf, tmp / "inf.npz", belief_u=np.full_like(u, np.inf))
    huge_var = rewrite_npz(buf, tmp / "hugevar.npz", belief_var=np.full_like(u, 1e30))
    huge_reward = rewrite_npz(buf, tmp / "hugerew.npz", rewards=np.full_like(rewards, 1e30))
    raster = tmp / "raster.npy"
    np.save(raster, np.ones((3, 4)))
    negative = tmp / "negative.npy"
    np.save(negative, -np.ones((20, 20)))
    points = write("points.csv", "x,y\n1,2\nnot,numbers\n")
    header_only = write("header.csv", "x,y\n")
    cfg = lambda name, body: write(name, body)  # noqa: E731
    train_out = str(tmp / "run")
    cases = [
        ("zero episodes", ["explore", "--episodes", "0"], "--episodes"),
        ("negative episodes", ["train", "--episodes", "-3"], "--episodes"),
        ("unknown preset", ["explore", "--preset", "large"], "preset"),
        ("unknown key", ["explore", "--config", cfg("k.toml", "[env]\nradius = 3\n")], "env.radius"),
        ("misspelt key", ["explore", "--config", cfg("m.toml", "[env]\ngama_v = 0\n")], "gamma_v"),
        ("unknown section", ["explore", "--config", cfg("s.toml", "[envs]\nN = 2\n")], "envs"),
        ("not toml", ["explore", "--config", cfg("n.toml", "N == 2 [[\n")], "n.toml"),
        ("missing config", ["explore", "--config", str(tmp / "nope.toml")], "nope.toml"),
        ("config is a folder", ["explore", "--config", str(tmp)], str(tmp)),
        ("r_c < delta", ["explore", "--config", cfg("r.toml", "[env]\nr_c = 5.0\n")], "env.r_c"),
        ("probability", ["explore", "--config", cfg("p.toml", "[env]\npi_req = 1.5\n")], "pi_req"),
        ("negative rate", ["explore", "--config", cfg("g.toml", "[env]\ngamma_v = -1\n")], "gamma_v"),
        ("zero agents", ["explore", "--config", cfg("z.toml", "[env]\nN = 0\n")], "env.N"),
        ("wrong type", ["explore", "--config", cfg("t.toml", "[env]\nT = \"long\"\n")], "env.T"),
        ("p_loss = 1", ["train", "--p-loss", "1.0", "--preset", "small"], "p_loss"),
        ("p_loss < 0", ["train", "--p-loss", "-0.1", "--preset", "small"], "p_loss"),
        ("unknown method", ["train", "--method", "ppo", "--preset", "small"], "method"),
        ("missing buffer", ["train", "--warm-start", str(tmp / "none.npz")], "none.npz"),
        ("random bytes", ["train", "--warm-start", random_bytes], "random.npz"),
        ("truncated", ["train", "--warm-start", truncated], "truncated.npz"),
        ("empty archive", ["train", "--warm-start", str(empty)], "empty.npz"),
        ("pickled arrays", ["train", "--warm-start", str(pickled)], "pickled"),
        ("missing key", ["train", "--warm-start", str(missing)], "belief_u"),
        ("wrong shape", ["train", "--warm-start", str(shape)], "obs"),
        ("wrong dtype", ["train", "--warm-start", str(dtype)], "obs"),
        ("NaN values", ["train", "--warm-start", str(nan)], "rewards"),
        ("inf values", ["train", "--warm-start", str(inf)], "belief_u"),
        ("variance above sigma2_max", ["train", "--warm-start", str(huge_var), "--preset",
                                       "small"], "belief_var"),
        ("reward beyond a step's bound", ["train", "--warm-start", str(huge_reward), "--preset",
                                          "small"], "rewards"),
        ("other fleet", ["train", "--warm-start", str(buf), "--preset", "small",
                         "--config", cfg("n3.toml", "[env]\nN = 3\n")], "N"),
        ("other grid", ["train", "--warm-start", str(buf), "--preset", "small",
                        "--config", cfg("gr.toml", "[env]\nLx = 600.0\n")], "grid"),
        ("raster shape", ["explore", "--config", cfg("rs.toml", f'preset = "small"\n[env]\n'
                          f'demand = "raster"\ndemand_file = "{raster}"\n')], "raster.npy"),
        ("raster negative", ["explore", "--config", cfg("rn.toml", f'preset = "small"\n[env]\n'
                             f'demand = "raster"\ndemand_file = "{negative}"\n')], "negative"),
        ("points file", ["explore", "--config", cfg("pt.toml", f'preset = "small"\n[env]\n'
                         f'demand = "points"\ndemand_file = "{points}"\n')], "points.csv"),
        ("missing run", ["evaluate", str(tmp / "norun")], "norun"),
        ("foreign run", ["evaluate", str(tmp)], str(tmp)),
        ("missing experiment", ["sweep", str(tmp / "exp.toml")], "exp.toml"),
        ("bad experiment", ["sweep", cfg("e.toml", 'preset = "small"\nmethods = ["x"]\n')], "method"),
        ("bad grid option (brackets printed as typed)",
         ["sweep", str(tmp / "e.toml"), "--grid", "L=[abc]"], "--grid L=[abc]"),
        ("bad methods option", ["sweep", str(tmp / "e.toml"), "--methods", "hbrl,magic"], "magic"),
        ("seed above 32 bits", ["train", "--preset", "small", "--seed", "4294967296"], "--seed"),
        ("evaluate not a table", ["sweep", cfg("ev.toml", 'preset = "small"\nmethods = ["lgcp"]\n'
                                  "evaluate = 5\n")], "evaluate"),
        ("evaluate episodes not a number", ["sweep", cfg(
            "ev2.toml", 'preset = "small"\nmethods = ["lgcp"]\n[evaluate]\nepisodes = "x"\n')],
         "evaluate.episodes"),
        ("huge map", ["explore", "--config", cfg("hm.toml", "[env]\nLx = 1e9\nLy = 1e9\n")],
         "env.Lx, env.Ly"),
        ("huge T", ["explore", "--config", cfg("ht.toml", "[env]\nT = 1_000_000_000\n")], "env.T"),
        ("strips without a cell", ["explore", "--config", cfg("s50.toml", 'preset = "small"\n'
                                   "[env]\nN = 50\n")], "env.N"),
        ("batch above buffer", ["train", "--preset", "small", "--config", cfg(
            "bb.toml", "[train]\nbatch_size = 100000\nbuffer_size = 10\n")], "train.batch_size"),
        ("points header only", ["explore", "--config", cfg("ph.toml", f'preset = "small"\n[env]\n'
                                f'demand = "points"\ndemand_file = "{header_only}"\n')],
         "header.csv"),
        ("extreme rate", ["explore", "--config", cfg("gv.toml", "[env]\ngamma_v = 1e308\n")],
         "env.gamma_v"),
        ("counts beyond float64", ["explore", "--config", cfg("ns.toml", "[env]\nn_s = 1e15\n")],
         "env.n_s"),
        ("integer beyond 64 bits", ["explore", "--config", cfg(
            "bi.toml", "[env]\nN = 100000000000000000000000\n")], "env.N"),
    ]
    return [(name, [*args, *(["--out", train_out] if args[0] in ("train",) else [])], needle)
            for name, args, needle in cases]


@pytest.mark.slow
def test_every_bad_input_exits_2_with_one_line_naming_it(tmp_path: Path, good_buffer: Path) -> None:
    from concurrent.futures import ThreadPoolExecutor

    def check(case: tuple[str, list[str], str]) -> str | None:
        name, args, needle = case
        if args[0] == "explore":
            args = [*args, "--out", str(tmp_path / "out.npz")]
        r = hbrl(*args, cwd=tmp_path)
        lines = r.stderr.strip().splitlines()
        ok = r.returncode == 2 and len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
        return None if ok else f"{name}: rc={r.returncode} stderr={r.stderr.strip()[:300]!r}"

    with ThreadPoolExecutor(max_workers=2) as pool:  # the commands are independent
        failures = [f for f in pool.map(check, _bad_inputs(tmp_path, good_buffer)) if f]
    assert not failures, "\n".join(failures)
    assert not (tmp_path / "out.npz").exists() and not (tmp_path / "run" / "model.pt").exists()


@pytest.mark.slow
def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    r = hbrl("--debug", "explore", "--preset", "large")
    assert r.returncode != 0 and "Traceback" in r.stderr


def _like_a_terminal() -> None:
    """Start the command as a terminal's foreground job starts it: with SIGINT's default action.
    A test run launched as a background job inherits SIGINT ignored, and Python then leaves it
    ignored in the command, as it should for a background job."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_stop_signal_in_explore_keeps_finished_episodes(tmp_path: Path, sig: int,
                                                          code: int) -> None:
    """Ctrl-C and SIGTERM both stop explore after its last finished episode, which is saved;
    the exit code is 128 + the signal."""
    out = tmp_path / "b.npz"
    proc = subprocess.Popen([sys.executable, PROBES, "--print-episodes", "--", "explore",
                             "--preset", "small", "--episodes", "2000", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_like_a_terminal)
    first = read_line(proc, "the first finished episode")
    assert first == "episode 1", first
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == code, stderr
    assert "interrupted after" in stderr and "Traceback" not in stderr
    buf = buffer.load(out)
    k = len(buf.episode_rewards)
    assert 1 <= k < 2000 and len(buf) == k * 50
    assert buf.config.explore.K_w == k


@pytest.mark.slow
def test_read_only_folder_gives_a_clear_error(tmp_path: Path) -> None:
    if os.geteuid() == 0:
        # root ignores permission bits; a path under a regular file is unwritable for anyone
        target = tmp_path / "file"
        target.write_text("x")
        with pytest.raises(OutputError, match="file"):
            atomic_write(target / "out.npz", b"data")
        r = hbrl("explore", "--preset", "small", "--episodes", "1", "--out", str(target / "b.npz"))
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(OutputError, match="ro"):
            atomic_write(ro / "out.npz", b"data")
        r = hbrl("explore", "--preset", "small", "--episodes", "1", "--out", str(ro / "b.npz"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_full_disk_leaves_no_partial_file(tmp_path: Path) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    target = tmp_path / "x.bin"

    def fill(fh) -> None:
        with open("/dev/full", "wb") as full:
            full.write(b"x" * 10)
            full.flush()

    with pytest.raises(OutputError):
        atomic_write(target, fill)
    assert not target.exists() and not list(tmp_path.iterdir())


@pytest.mark.slow
def test_concurrent_writers_never_leave_a_corrupt_file(tmp_path: Path) -> None:
    out = tmp_path / "same.npz"
    cmd = [sys.executable, "-m", "hbrl.cli", "explore", "--preset", "small", "--episodes", "3",
           "--out", str(out)]
    procs = [subprocess.Popen([*cmd, "--seed", str(s)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE) for s in (1, 2)]
    for p in procs:
        p.wait(timeout=900)
        assert p.returncode == 0
    buf = buffer.load(out)  # one complete file, from one of the two writers
    assert buf.config.env.scenario_seed in (1, 2) and len(buf) == 150
    assert not [f for f in tmp_path.iterdir() if f.name.endswith(".tmp")]


# -- numerics: the core through its Python API ------------------------------------------------

shapes = st.tuples(st.integers(1, 9), st.integers(1, 9))


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shape=shapes, seed=st.integers(0, 2**32 - 1),
       density=st.sampled_from([0.05, 0.3, 0.7, 1.0]),
       scale=st.sampled_from([0.0, 1.0, 1e3, 1e6, 1e9]),
       tau=st.sampled_from([1e-8, 1e-3, 1.0, 1e4, 1e8]),
       beta=st.sampled_from([0.0, 1e-8, 0.2, 1e4]),
       gamma_v=st.sampled_from([0.0, 0.002, 1.0]),
       smin=st.sampled_from([1e-6, 0.01, 0.5]),
       likelihood=st.sampled_from(["cumulative", "instant"]),
       solver=st.sampled_from(["pcg", "pcg", "pcg_tol", "cholesky"]))
def test_fuzz_core_no_panic_finite_bounded(shape, seed, density, scale, tau, beta, gamma_v, smin,
                                          likelihood, solver) -> None:
    """Odd masks (single cells, disconnected parts), counts 0..1e9, parameters at their bounds;
    400 steps each over 250 examples: 10^5 random steps in all."""
    rng = np.random.default_rng(seed)
    mask = rng.random(shape) < density
    mask.flat[rng.integers(mask.size)] = True
    b = LGCPBelief(mask, tau=tau, beta=beta, n_newton=2, n_pcg=4, gamma_v=gamma_v, sigma2_min=smin,
                   sigma2_max=1.0, likelihood=likelihood, solver=solver)
    for _ in range(400):
        e = rng.random(shape) < rng.random()
        y = np.floor(rng.random(shape) * scale) * e
        pred, post = b.step(y, e)
        if not (np.isfinite(post).all() and np.isfinite(b.u).all()):
            raise AssertionError("non-finite belief")
        if post[mask].min() < smin or post[mask].max() > 1.0 or pred[mask].max() > 1.0:
            raise AssertionError("variance out of bounds")
        if np.abs(b.u).max() > U_BOUND:
            raise AssertionError("u out of bounds")


@pytest.mark.slow
def test_kill_9_during_train_then_resume(tmp_path: Path) -> None:
    """SIGKILL in the middle of training: --resume continues from the last complete checkpoint,
    every file is readable, and the metrics have each episode exactly once."""
    from hbrl.storage.io import read_metrics

    run = tmp_path / "run"
    cfg = tmp_path / "c.toml"
    cfg.write_text('preset = "small"\n[train]\nK = 14\ncheckpoint_every = 2\n')
    proc = subprocess.Popen([sys.executable, "-m", "hbrl.cli", "train", "--config", str(cfg),
                             "--out", str(run)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    wait_for("two checkpoints", lambda: len(list((run / "checkpoints").glob("*.pt"))) >= 2, proc)
    proc.kill()  # SIGKILL: no handler runs
    proc.wait(timeout=900)
    assert proc.returncode == -signal.SIGKILL
    assert not (run / "model.pt").exists()
    for f in run.rglob("*"):  # nothing truncated: every file of the run parses
        if f.suffix == ".npz":
            with np.load(f, allow_pickle=False) as z:
                [z[k] for k in z.files]
        elif f.name == "metrics.csv":
            read_metrics(f)
    r = hbrl("train", "--resume", "--out", str(run))
    assert r.returncode == 0, r.stderr
    rows = read_metrics(run / "metrics.csv")
    assert [row["episode"] for row in rows] == list(range(1, 15))
    assert (run / "model.pt").is_file()


@pytest.mark.slow
def test_sigterm_during_train_checkpoints_then_resumes(tmp_path: Path) -> None:
    """SIGTERM (a scheduler's time limit, ``kill``) stops training as Ctrl-C does: a checkpoint
    of the last finished episode, the resume command on stderr, exit 143; --resume finishes
    with every episode exactly once."""
    from hbrl.storage.io import read_metrics

    run = tmp_path / "run"
    cfg = tmp_path / "c.toml"
    cfg.write_text('preset = "small"\n[train]\nK = 14\ncheckpoint_every = 50\n')
    proc = subprocess.Popen([sys.executable, "-m", "hbrl.cli", "train", "--config", str(cfg),
                             "--out", str(run)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)

    def three_episodes() -> bool:
        try:
            return len(read_metrics(run / "metrics.csv")) >= 3
        except (OSError, ValueError):
            return False

    wait_for("three finished episodes", three_episodes, proc)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 143, stderr
    assert "training interrupted" in stderr and "--resume" in stderr, stderr
    assert "Traceback" not in stderr
    assert json.loads((run / "run.json").read_text())["status"] == "interrupted"
    done = len(read_metrics(run / "metrics.csv"))
    assert 3 <= done < 14  # checkpoint_every = 50: only the interrupt wrote this checkpoint
    r = hbrl("train", "--resume", "--out", str(run))
    assert r.returncode == 0, r.stderr
    assert [row["episode"] for row in read_metrics(run / "metrics.csv")] == list(range(1, 15))


def test_long_run_memory_stays_flat() -> None:
    """3 x 10^4 env steps: the resident set does not grow (the soak benchmark runs 10^5 at paper
    scale and reports time per block; timing is never asserted in tests)."""
    from hbrl.config import EnvConfig
    from hbrl.envs.env import MultiUAVEnv

    def rss_kib() -> int:
        with open("/proc/self/status", encoding="ascii") as fh:
            return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))

    env = MultiUAVEnv(EnvConfig.preset("small"))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (1000, 4)).astype(np.float32)
    samples = []
    for i in range(30_000):
        if env.step(actions[i % 1000])[2]:
            env.reset()
        if i % 5000 == 4999:
            samples.append(rss_kib())
    assert samples[-1] - samples[1] < 8 * 1024, samples  # < 8 MiB growth after warm-up


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "group", "code"),
                         [(signal.SIGINT, True, 130), (signal.SIGTERM, False, 143)])
def test_a_stop_signal_in_sweep_keeps_finished_runs_and_resumes(tmp_path: Path, sig: int,
                                                                group: bool, code: int) -> None:
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) or SIGTERM (to the
    sweep process alone, as ``kill`` sends it) stops the sweep; finished runs stay complete,
    interrupted ones are not marked failed, and the next call finishes."""
    from hbrl.sweeps.sweep import load_experiment, run_status

    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 2\nepisodes = 6\n'
                 "[base]\ntrain = { checkpoint_every = 1 }\n")
    out = tmp_path / "o"
    exp = load_experiment(f)
    first, second = exp.runs()  # seed 0 runs first and finishes; seed 1 holds after episode 3
    proc = subprocess.Popen([sys.executable, PROBES, "--hold-runs-after", "3", "--", "sweep",
                             str(f), "--out", str(out), "--no-report", "--reference-episodes",
                             "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_like_a_terminal)
    wait_for("the first run finished and the second one in its work",
             lambda: run_status(out / "runs" / first.name) == "complete"
             and (out / "runs" / second.name / "held").is_file(), proc)
    if group:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == code, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert run_status(out / "runs" / first.name) == "complete"
    assert run_status(out / "runs" / second.name) == "partial"  # checkpointed, not failed
    assert json.loads((out / "runs" / second.name / "run.json").read_text())["status"] == \
        "interrupted"
    r = hbrl("sweep", str(f), "--out", str(out), "--no-report", "--reference-episodes", "0")
    assert r.returncode == 0, r.stderr
    assert all(run_status(out / "runs" / x.name) == "complete" for x in exp.runs())
    from hbrl.storage.io import read_metrics

    assert [row["episode"] for row in read_metrics(out / "runs" / second.name / "metrics.csv")] \
        == [1, 2, 3, 4, 5, 6]


# -- checkpoints read back: damaged, edited or mixed up, and a full disk ---------------------------

QUICK = ('preset = "small"\n[env]\nT = 25\n[train]\nK = 5\ncheckpoint_every = 1\n'
         "learning_starts = 10\nhidden = [32, 32]\nbatch_size = 32\n")


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A SAC run stopped after 3 of its 5 episodes: checkpoints after episodes 2 and 3."""
    from conftest import Stop
    from hbrl.config import Config
    from hbrl.training.run import TrainInterrupted, train

    out = tmp_path_factory.mktemp("stopped") / "run"
    with pytest.raises(TrainInterrupted):
        train(Config.from_toml(QUICK).override({"train": {"method": "sac"}}), out, seed=2,
              on_episode=Stop(3))
    return out


def _copy(run: Path, tmp_path: Path) -> Path:
    import shutil

    shutil.copytree(run, tmp_path / "run")
    return tmp_path / "run"


def _episodes(run: Path) -> list[int]:
    from hbrl.storage.io import read_metrics

    return [r["episode"] for r in read_metrics(run / "metrics.csv")]


@pytest.mark.slow
def test_a_damaged_newest_checkpoint_is_skipped_with_a_warning(stopped_run: Path,
                                                               tmp_path: Path) -> None:
    """A byte flipped in a weight of the newest ``.pt`` (which ``torch.load`` would read as a
    number): the resume names it, goes on from the checkpoint before, and the metrics hold
    every episode once."""
    from hbrl.training.run import train

    run = _copy(stopped_run, tmp_path)
    newest = run / "checkpoints" / "step000000075.pt"
    raw = bytearray(newest.read_bytes())
    raw[len(raw) // 2] ^= 0x20  # inside the tensors' records
    newest.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match=r"skipping checkpoint: .*step000000075\.pt: not a "
                                         r"readable checkpoint \(.*damaged"):
        train(None, run, resume=True)  # type: ignore[arg-type]
    assert _episodes(run) == [1, 2, 3, 4, 5]


@pytest.mark.slow
def test_a_checkpoint_that_cannot_be_used_stops_the_resume_and_changes_nothing(
        stopped_run: Path, tmp_path: Path) -> None:
    """Every checkpoint damaged, a replay archive rewritten with its hash updated but actions
    outside [-1, 1], another method's checkpoint, metrics that lack episodes the checkpoint
    covers: each is a `FileCheckError` naming the file and what is wrong, raised before the
    run's files are touched, so a resume after the fix continues as if nothing happened."""
    import hashlib
    import shutil

    import torch as th

    from hbrl.config import Config
    from hbrl.storage.filecheck import FileCheckError
    from hbrl.training.run import train

    def resume_fails(run: Path, match: str) -> None:
        before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
        with pytest.raises(FileCheckError, match=match):
            train(None, run, resume=True)  # type: ignore[arg-type]
        after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
        assert {k: v for k, v in after.items() if k != "run.json"} == {
            k: v for k, v in before.items() if k != "run.json"}

    run = _copy(stopped_run, tmp_path / "a")
    for p in (run / "checkpoints").glob("*.replay.npz"):
        p.write_bytes(p.read_bytes()[:100])
    resume_fails(run, r"step000000075\.replay\.npz: does not match its checkpoint \(and the 1 "
                      r"older one\(s\) cannot be read either\); delete .*checkpoints")

    run = _copy(stopped_run, tmp_path / "b")
    pt = run / "checkpoints" / "step000000075.pt"
    blob = th.load(pt, weights_only=True)
    state = json.loads(blob["state_json"])
    npz = pt.with_name(state["replay_file"])
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["actions"][0, 0, 0] = 3.0  # a row the ring holds
    np.savez(npz, **arrays)
    state["replay_sha256"] = hashlib.sha256(npz.read_bytes()).hexdigest()
    blob["state_json"] = json.dumps(state)
    th.save(blob, pt)
    resume_fails(run, r"step000000075\.replay\.npz: actions holds actions outside \[-1, 1\]")

    run = _copy(stopped_run, tmp_path / "c")  # the checkpoints of another config's run
    other = tmp_path / "other"
    from conftest import Stop
    from hbrl.training.run import TrainInterrupted

    with pytest.raises(TrainInterrupted):
        train(Config.from_toml(QUICK.replace("[32, 32]", "[16]")).override(
            {"train": {"method": "sac"}}), other, seed=2, on_episode=Stop(3))
    shutil.rmtree(run / "checkpoints")
    shutil.copytree(other / "checkpoints", run / "checkpoints")
    resume_fails(run, r"step000000075\.replay\.npz|step000000075\.pt: policy: does not fit")

    run = _copy(stopped_run, tmp_path / "d")
    lines = (run / "metrics.csv").read_text().splitlines()
    (run / "metrics.csv").write_text("\n".join(lines[:3]) + "\n")  # episodes 1 and 2 only
    resume_fails(run, r"metrics\.csv: holds episodes up to 2, where the checkpoint in .* needs "
                      r"episodes 1 to 3")
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    train(None, run, resume=True)  # type: ignore[arg-type]
    assert _episodes(run) == [1, 2, 3, 4, 5]


def _full_disk_at(monkeypatch: pytest.MonkeyPatch, module: object, name: str) -> None:
    """``atomic_write`` in ``module`` fails with ENOSPC when it writes a file named ``name``:
    half the bytes go to the temporary file, then the write raises, as a full disk does."""
    import errno

    from hbrl.storage import io as hio

    real = hio.atomic_write

    def write(path: Path | str, data: object) -> Path:
        if Path(path).name != name:
            return real(path, data)  # type: ignore[arg-type]

        def half(fh: object) -> None:
            body = data if isinstance(data, bytes) else str(data).encode()
            fh.write(body[: len(body) // 2])  # type: ignore[attr-defined]
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        return real(path, half)

    monkeypatch.setattr(module, "atomic_write", write)


@pytest.mark.slow
@pytest.mark.parametrize("fails", ["step000000075.pt", "step000000075.replay.npz", "model.pt"])
def test_a_full_disk_keeps_the_last_good_checkpoint_and_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fails: str) -> None:
    """The disk fills while a checkpoint (its replay archive or its weights) or the final model
    is written: the command exits 2 with one line naming the file, the error and the checkpoint
    kept; no partial or orphaned file is left; ``--resume`` once there is room finishes the run
    with every episode once."""
    import hbrl.storage.checkpoint

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import fuzz_config
    from hbrl.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text(QUICK)
    run = tmp_path / "run"
    _full_disk_at(monkeypatch, hbrl.storage.checkpoint, fails)
    res = fuzz_config._run(main, ["train", "--config", str(cfg), "--method", "sac", "--out",
                                  str(run)], 3600.0)
    lines = [x for x in res.stderr.splitlines() if x.strip()]
    kept = "step000000125.pt" if fails == "model.pt" else "step000000050.pt"
    assert res.code == 2 and len(lines) == 1, res.stderr
    assert f"{fails}: cannot write (No space left on device)" in lines[0], lines[0]
    assert f"the last complete checkpoint ({kept}) is kept" in lines[0], lines[0]
    assert f"hbrl train --out {run} --resume" in lines[0], lines[0]
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert not [n for n in names + [p.name for p in run.iterdir()] if n.endswith(".tmp")]
    if fails != "model.pt":  # no replay archive without its weights
        assert names == ["step000000025.pt", "step000000025.replay.npz", "step000000050.pt",
                         "step000000050.replay.npz"], names
    assert not (run / "model.pt").exists()
    monkeypatch.undo()  # room again
    res = fuzz_config._run(main, ["train", "--resume", "--out", str(run)], 3600.0)
    assert res.code == 0, res.stderr
    assert _episodes(run) == [1, 2, 3, 4, 5] and (run / "model.pt").is_file()
