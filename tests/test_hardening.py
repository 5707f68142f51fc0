"""Bad input, interruptions, concurrent writers and long runs: every failure is clear and harmless."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import rewrite_npz
from hbrl import buffer
from hbrl.belief import U_BOUND, LGCPBelief
from hbrl.io import OutputError, atomic_write


def hbrl(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hbrl.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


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


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    r = hbrl("--debug", "explore", "--preset", "large")
    assert r.returncode != 0 and "Traceback" in r.stderr


def _like_a_terminal() -> None:
    """Start the command as a terminal's foreground job starts it: with SIGINT's default action.
    A test run launched as a background job inherits SIGINT ignored, and Python then leaves it
    ignored in the command, as it should for a background job."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_stop_signal_in_explore_keeps_finished_episodes(tmp_path: Path, sig: int,
                                                          code: int) -> None:
    """Ctrl-C and SIGTERM both stop explore after its last finished episode, which is saved;
    the exit code is 128 + the signal."""
    out = tmp_path / "b.npz"
    proc = subprocess.Popen([sys.executable, "-m", "hbrl.cli", "explore", "--preset", "small",
                             "--episodes", "2000", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_like_a_terminal)
    time.sleep(6.0)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stderr
    assert "interrupted after" in stderr and "Traceback" not in stderr
    buf = buffer.load(out)
    k = len(buf.episode_rewards)
    assert 1 <= k < 2000 and len(buf) == k * 50
    assert buf.config.explore.K_w == k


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


def test_concurrent_writers_never_leave_a_corrupt_file(tmp_path: Path) -> None:
    out = tmp_path / "same.npz"
    cmd = [sys.executable, "-m", "hbrl.cli", "explore", "--preset", "small", "--episodes", "3",
           "--out", str(out)]
    procs = [subprocess.Popen([*cmd, "--seed", str(s)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE) for s in (1, 2)]
    for p in procs:
        p.wait(timeout=300)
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


def test_kill_9_during_train_then_resume(tmp_path: Path) -> None:
    """SIGKILL in the middle of training: --resume continues from the last complete checkpoint,
    every file is readable, and the metrics have each episode exactly once."""
    from hbrl.io import read_metrics

    run = tmp_path / "run"
    cfg = tmp_path / "c.toml"
    cfg.write_text('preset = "small"\n[train]\nK = 14\ncheckpoint_every = 2\n')
    proc = subprocess.Popen([sys.executable, "-m", "hbrl.cli", "train", "--config", str(cfg),
                             "--out", str(run)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and len(list((run / "checkpoints").glob("*.replay.npz"))) < 2:
        time.sleep(0.2)
    proc.kill()  # SIGKILL: no handler runs
    proc.wait(timeout=60)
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


def test_sigterm_during_train_checkpoints_then_resumes(tmp_path: Path) -> None:
    """SIGTERM (a scheduler's time limit, ``kill``) stops training as Ctrl-C does: a checkpoint
    of the last finished episode, the resume command on stderr, exit 143; --resume finishes
    with every episode exactly once."""
    from hbrl.io import read_metrics

    run = tmp_path / "run"
    cfg = tmp_path / "c.toml"
    cfg.write_text('preset = "small"\n[train]\nK = 14\ncheckpoint_every = 50\n')
    proc = subprocess.Popen([sys.executable, "-m", "hbrl.cli", "train", "--config", str(cfg),
                             "--out", str(run)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and not (
            (run / "metrics.csv").is_file() and len(read_metrics(run / "metrics.csv")) >= 3):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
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
    from hbrl.env import MultiUAVEnv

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


@pytest.mark.parametrize(("sig", "group", "code"),
                         [(signal.SIGINT, True, 130), (signal.SIGTERM, False, 143)])
def test_a_stop_signal_in_sweep_keeps_finished_runs_and_resumes(tmp_path: Path, sig: int,
                                                                group: bool, code: int) -> None:
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) or SIGTERM (to the
    sweep process alone, as ``kill`` sends it) stops the sweep; finished runs stay complete,
    interrupted ones are not marked failed, and the next call finishes."""
    from hbrl.sweep import load_experiment, run_status

    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["lgcp"]\nseeds = 6\nepisodes = 40\n')
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "hbrl.cli", "sweep", str(f), "--out", str(out),
                             "--no-report"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=_like_a_terminal)
    exp = load_experiment(f)
    deadline = time.time() + 180
    while time.time() < deadline and not any(
            run_status(out / "runs" / r.name) == "complete" for r in exp.runs()):
        time.sleep(0.2)
    if group:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=180)
    assert proc.returncode == code, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    statuses = [run_status(out / "runs" / r.name) for r in exp.runs()]
    assert "complete" in statuses and "failed" not in statuses
    r = hbrl("sweep", str(f), "--out", str(out), "--no-report")
    assert r.returncode == 0, r.stderr
    assert all(run_status(out / "runs" / x.name) == "complete" for x in exp.runs())
