"""What cannot run is refused before it allocates; bounds of the maths; no warning reaches the user."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import BACKEND
from hbrl.config import MAX_LENGTH, MAX_PARAM, Config, ConfigError, EnvConfig
from hbrl.model.grid import OVERLAP_LEVELS, Grid, centre_counts, empty_subregion, strip_subregions
from hbrl.resolve import resolve
from hbrl.runtime.resources import ENV_VAR, check_resources, estimate, format_bytes, memory_limit

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import fuzz_config


def cli(*argv: str) -> tuple[int, list[str]]:
    """Run the command line in this process: exit code and the non-blank stderr lines."""
    from hbrl.cli import main

    res = fuzz_config._run(main, list(argv), 600.0)
    assert "Traceback" not in res.stderr and "Warning" not in res.stderr, res.stderr
    return res.code, [line for line in res.stderr.splitlines() if line.strip()]  # type: ignore[return-value]


def toml(tmp: Path, body: str, name: str = "c.toml") -> str:
    p = tmp / name
    p.write_text('preset = "small"\n' + body, encoding="utf-8")
    return str(p)


def refused(code: int, lines: list[str], *needles: str) -> None:
    assert code == 2 and len(lines) == 1, lines
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


# -- the cases a new user ran into ---------------------------------------------------------------

def test_huge_map_is_refused_before_allocating(tmp_path: Path) -> None:
    cfg = toml(tmp_path, "[env]\nLx = 1e9\nLy = 1e9\n")
    for command in (["explore"], ["train", "--method", "sac"]):
        code, lines = cli(*command, "--config", cfg, "--out", str(tmp_path / "o"))
        refused(code, lines, "env.Lx", "env.Ly", "50000000 x 50000000 cells", "EiB", "available")
    assert not (tmp_path / "o").exists()


def test_huge_T_is_refused_before_allocating(tmp_path: Path) -> None:
    cfg = toml(tmp_path, "[env]\nT = 1_000_000_000\n")
    code, lines = cli("explore", "--config", cfg, "--out", str(tmp_path / "b.npz"))
    refused(code, lines, "env.T", "explore.K_w", "3000000000 rows", "GiB")
    code, lines = cli("train", "--config", cfg, "--out", str(tmp_path / "run"))
    refused(code, lines, "env.T", "GiB")


def test_the_limit_can_be_raised_on_purpose(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = Config.preset("small")
    need = estimate(cfg, "explore").total
    monkeypatch.setenv(ENV_VAR, str(need - 1))
    with pytest.raises(ConfigError, match=rf"^env\.Lx, env\.Ly, env\.delta: explore needs .*{ENV_VAR}"):
        check_resources(cfg, "explore")
    monkeypatch.setenv(ENV_VAR, str(need))
    assert check_resources(cfg, "explore").total == need
    huge = cfg.override({"env": {"Lx": 1e9, "Ly": 1e9}})
    monkeypatch.setenv(ENV_VAR, "none")
    assert check_resources(huge, "explore").total > 2**60  # estimated, not run
    monkeypatch.setenv(ENV_VAR, "64G")
    assert memory_limit() == (64 * 2**30, f"{ENV_VAR}=64G")
    monkeypatch.setenv(ENV_VAR, "lots")
    with pytest.raises(ConfigError, match=rf"^{ENV_VAR}: expected a size"):
        memory_limit()
    monkeypatch.delenv(ENV_VAR)
    limit, source = memory_limit()
    assert source == "MemAvailable" and 0 < limit < 2**50  # type: ignore[operator]


@pytest.mark.slow
def test_the_grid_estimate_bounds_the_measured_peak() -> None:
    """The per-cell figure of the estimate against a fresh process's peak resident set while it
    builds and steps a 300 x 300 env: at least the measured growth, at most 3 times it."""
    code = (
        "import numpy as np\n"
        "from hbrl.config import EnvConfig\nfrom hbrl.envs.env import MultiUAVEnv\n"
        "def hwm():\n"
        "    with open('/proc/self/status') as fh:\n"
        "        return next(int(l.split()[1]) for l in fh if l.startswith('VmHWM:')) * 1024\n"
        f"cfg = EnvConfig.preset('paper', Lx=6000.0, Ly=6000.0, T=3, backend={BACKEND!r})\n"
        "before = hwm()\nenv = MultiUAVEnv(cfg)\nenv.reset(seed=0)\n"
        "for _ in range(3):\n    env.step(np.zeros(4, np.float32))\n"
        "print(hwm() - before)\n")
    grown = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               check=True, timeout=900).stdout)
    cfg = Config.preset("paper").override({"env": {"Lx": 6000.0, "Ly": 6000.0, "T": 3}})
    parts = {p.name.split(" ")[0]: p.nbytes for p in estimate(cfg, "explore").parts}
    assert grown <= parts["grid"] + parts["demand"] <= 3 * grown, (grown, parts)


def test_too_many_agents_for_the_strips(tmp_path: Path) -> None:
    code, lines = cli("explore", "--config", toml(tmp_path, "[env]\nN = 50\n"), "--out",
                      str(tmp_path / "b.npz"))
    refused(code, lines, "env.N", "width Lx / N = 8 m", "no cell centre")
    with pytest.raises(ConfigError, match=r"^env\.N: 50 strips"):
        EnvConfig.preset("small", N=50)
    cfg = EnvConfig.preset("small", N=20)  # strips one cell wide: every subregion holds cells
    grid = Grid.build(cfg.Lx, cfg.Ly, cfg.delta, cfg.subregion_rects())
    assert grid.region_masks.reshape(20, -1).sum(axis=1).min() >= 1
    with pytest.raises(ConfigError, match=r"^env\.subregions: rectangle 1 holds no cell"):
        EnvConfig.preset("small", N=2, layout="rects", subregions=[[0, 400, 0, 400],
                                                                   [101, 109, 0, 400]])


def test_batch_larger_than_the_replay_buffer(tmp_path: Path) -> None:
    cfg = toml(tmp_path, "[train]\nbatch_size = 100000\nbuffer_size = 10\n")
    code, lines = cli("train", "--config", cfg, "--out", str(tmp_path / "run"))
    refused(code, lines, "train.batch_size", "100000", "train.buffer_size = 10")
    assert not (tmp_path / "run").exists()


def test_learning_starts_within_the_run() -> None:
    small = Config.preset("small").override({"train": {"method": "sac"}})  # K = 8, T = 50
    assert resolve(small.override({"train": {"learning_starts": 399}})).config.train.learning_starts == 399
    late = small.override({"train": {"learning_starts": 400}})  # checked against the method
    with pytest.raises(ConfigError, match=r"^train\.learning_starts: 400 is not within .* 400 steps"):
        resolve(late)
    for method in ("hbrl", "lgcp"):  # seeded replay learns from step 0; the planner never learns
        cfg = small.override({"train": {"method": method, "learning_starts": 10**6}})
        assert resolve(cfg).config.train.learning_starts == 10**6


def test_header_only_points_file_gives_one_line(tmp_path: Path) -> None:
    for name, text in (("header.csv", "x,y\n"), ("blank.csv", "x,y\n\n  \n"),
                       ("comments.csv", "# events\n# none yet\n")):
        (tmp_path / name).write_text(text)
        cfg = toml(tmp_path, f'[env]\ndemand = "points"\ndemand_file = "{name}"\n')
        code, lines = cli("explore", "--config", cfg, "--out", str(tmp_path / "b.npz"))
        refused(code, lines, name, "no data rows")
    (tmp_path / "r.csv").write_text("\n")
    cfg = toml(tmp_path, '[env]\ndemand = "raster"\ndemand_file = "r.csv"\n')
    refused(*cli("explore", "--config", cfg, "--out", str(tmp_path / "b.npz")), "r.csv")


def test_points_kernel_too_narrow_for_the_grid(tmp_path: Path) -> None:
    (tmp_path / "p.csv").write_text("x,y\n101,101\n")
    cfg = toml(tmp_path, '[env]\ndemand = "points"\ndemand_file = "p.csv"\nkde_bandwidth = 0.001\n')
    refused(*cli("explore", "--config", cfg, "--out", str(tmp_path / "b.npz")), "env.kde_bandwidth")


@pytest.mark.parametrize(("field", "value", "needle"), [
    ("gamma_v", 1e308, "env.gamma_v: must be <= 1e+12"),
    ("n_s", 10**15, "env.n_s: counts up to n_s * 2T"),
    ("tau", 1e300, "env.tau: must be <= 1e+12"),
    ("sigma_j_max", 1e200, "env.sigma_j_max: must be <= 1e+12 m"),
    ("kde_bandwidth", 1e-300, "env.kde_bandwidth: must be >= 1e-06 m"),
    ("scenario_seed", -5, "env.scenario_seed: must be >= 0, or -1"),
    ("N", 2**64, "env.N: 18446744073709551616 is beyond the 64-bit"),
    ("Lx", 10**400, "env.Lx: must be finite"),
])
def test_extreme_values_name_the_field(field: str, value: object, needle: str) -> None:
    with pytest.raises(ConfigError, match="^" + needle.replace("+", r"\+").replace("*", r"\*")):
        Config.preset("small").override({"env": {field: value}})


def test_scaled_rewards_must_fit_the_float32_replay_buffer() -> None:
    cfg = Config.preset("small").override({"env": {"w1": 1e12, "n_s": 10**12}})
    assert cfg.train.reward_scale * cfg.env.step_reward_bound() <= 1e38
    with pytest.raises(ConfigError, match=r"^train\.reward_scale: scaled step rewards"):
        cfg.override({"train": {"reward_scale": 1e12}})


def _run_episode(cfg: EnvConfig) -> tuple[list[float], object]:
    from hbrl.envs.env import MultiUAVEnv

    env = MultiUAVEnv(cfg)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    rewards = []
    for _ in range(cfg.T):
        rewards.append(env.step(rng.uniform(-1, 1, 2 * cfg.N).astype(np.float32))[1])
    return rewards, env


def test_extreme_but_accepted_values_run_finite_and_quietly() -> None:
    """The edges of the documented ranges run an episode with finite numbers (warnings are
    errors in this suite): n_s = 10^12 counts stay exact integers; gamma_v = 10^12 saturates at
    sigma2_max (the paper's clamp); a 10^300 raster is normalised to [0, 1]."""
    base = EnvConfig.preset("small", T=20, backend=BACKEND)
    rewards, env = _run_episode(base.replace(n_s=10**12))
    counts = env.belief.get_state()["counts"]  # type: ignore[attr-defined]
    assert np.isfinite(rewards).all() and counts.max() > 1e9
    assert np.array_equal(counts, np.round(counts))
    rewards, env = _run_episode(base.replace(gamma_v=1e12))
    var = env.belief.var[env.grid.mask]  # type: ignore[attr-defined]
    assert np.isfinite(rewards).all() and var.max() == base.sigma2_max and var.min() >= base.sigma2_min


def test_huge_raster_values_are_normalised(tmp_path: Path) -> None:
    raster = np.full((20, 20), 1e300)
    raster[3, 4] = 1.7e308
    np.save(tmp_path / "r.npy", raster)
    cfg = EnvConfig.preset("small", T=5, demand="raster", demand_file=str(tmp_path / "r.npy"),
                           backend=BACKEND)
    rewards, env = _run_episode(cfg)
    rho = env.rho_bar  # type: ignore[attr-defined]
    assert rho.max() == 1.0 and rho[3, 4] == 1.0 and 0 < rho.min() < 1e-8
    assert np.isfinite(rewards).all()


def test_toml_big_integers_and_bad_rectangles(tmp_path: Path) -> None:
    cfg = toml(tmp_path, "[env]\nT = 100000000000000000000000000000\n")
    refused(*cli("explore", "--config", cfg, "--out", str(tmp_path / "b.npz")), "env.T", "64-bit")
    for rects in ('["0400"]', '[[0, 200, 0, "x"]]', "[[0, 200, 0, nan]]", "5"):
        cfg = toml(tmp_path, f'[env]\nlayout = "rects"\nN = 1\nsubregions = {rects}\n')
        refused(*cli("explore", "--config", cfg, "--out", str(tmp_path / "b.npz")), "env.subregions")


# -- the subregion cell count: exact, against the grid itself ------------------------------------

@settings(max_examples=300, deadline=None)
@given(L=st.floats(1.0, 5000.0), delta=st.floats(0.5, 400.0), N=st.integers(1, 400),
       overlap=st.sampled_from(sorted(OVERLAP_LEVELS)))
def test_empty_subregion_agrees_with_the_grid_masks(L: float, delta: float, N: int,
                                                    overlap: str) -> None:
    if delta > L or math.floor(L / delta) > 400:
        return
    rects = strip_subregions(L, L, N, OVERLAP_LEVELS[overlap])
    masks = Grid.build(L, L, delta, rects).region_masks.reshape(N, -1)
    empty = np.flatnonzero(~masks.any(axis=1))
    found = empty_subregion(L, L, delta, N, OVERLAP_LEVELS[overlap])
    if found == -1:  # more strips than 3 Gx: some must be empty
        assert empty.size > 0
    else:
        assert found == (int(empty[0]) if empty.size else None)
    assert empty_subregion(L, L, delta, N, None, rects) == (int(empty[0]) if empty.size else None)


@settings(max_examples=300, deadline=None)
@given(lo=st.floats(-10.0, 1e4), width=st.floats(0.0, 1e3), n=st.integers(1, 500),
       delta=st.floats(1e-3, 100.0))
def test_centre_counts_is_the_brute_force_count(lo: float, width: float, n: int,
                                                delta: float) -> None:
    centres = (np.arange(n) + 0.5) * delta
    hi = lo + width
    want = int(((centres >= lo) & (centres <= hi)).sum())
    assert centre_counts(np.array([lo]), np.array([hi]), n, delta)[0] == want


def test_ranges_are_documented() -> None:
    text = (Path(__file__).resolve().parents[1] / "docs" / "model.md").read_text()
    assert "Accepted ranges" in text and f"{MAX_LENGTH:g}" in text and f"{MAX_PARAM:g}" in text
    assert ENV_VAR in text
    assert format_bytes(8 * 2**30) == "8 GiB"


# -- the fuzz benchmark's fast subset -------------------------------------------------------------

@pytest.mark.slow
def test_fuzz_subset_every_case_exits_0_or_2_quietly(tmp_path_factory: pytest.TempPathFactory,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """13 cases of each command from benchmarks/fuzz_config.py (the same every run): exit 0 or
    2, no traceback, no warning, one error line."""
    monkeypatch.setenv(ENV_VAR, fuzz_config.MEMORY_LIMIT)
    files = fuzz_config.prepare(tmp_path_factory.mktemp("fuzz"))
    results = []
    for command in ("explore", "train", "evaluate", "sweep"):  # budget: a safety net, not asserted
        results += fuzz_config.fuzz(13, files, budget=3600.0, command=command)
    summary = fuzz_config.summary(results)
    assert summary["cases"] == 52
    assert not summary["failures"], json.dumps(summary["failures"][:3], indent=1, default=str)
    assert summary["exit_codes"].get("0", 0) >= 5  # some cases run, not only refusals
