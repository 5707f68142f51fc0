"""The oracle planner: its footprint sums, targets, kinematics, determinism, advantage over every
other planner (Appendix A map and the small preset) and the reference rewards."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import BACKEND
from hbrl.config import Config, EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.model.grid import footprint_cells_reference
from hbrl.planners import RandomPlanner, make_planner
from hbrl.planners.oracle import OraclePlanner, _DiscSum, disc_kernel, planner_returns, reference_rewards
from hbrl.training.explore import explore, planner_policy, run_episode

ROOT = Path(__file__).resolve().parents[1]
OTHERS = ("pathmi", "ucb", "lawnmower", "random")


def appendix_a() -> tuple[EnvConfig, int]:
    """The Appendix A map of ``experiments/planners.toml`` (its preset and [base] env) and its
    seed count."""
    exp = tomllib.loads((ROOT / "experiments" / "planners.toml").read_text(encoding="utf-8"))
    return EnvConfig.preset(exp["preset"], **exp["base"]["env"]), int(exp["seeds"])


def brute_footprint_sums(field: np.ndarray, mask: np.ndarray, delta: float, r_c: float
                         ) -> np.ndarray:
    """Sum of ``field`` over the footprint (eq. coverage_footprint, the NumPy reference) of every
    cell centre, cell by cell."""
    gy, gx = mask.shape
    pts = np.array([((ix + 0.5) * delta, (iy + 0.5) * delta) for iy in range(gy)
                    for ix in range(gx)])
    fps = footprint_cells_reference(mask, pts, delta, r_c)
    return np.array([field.ravel()[fp].sum() for fp in fps]).reshape(gy, gx)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), r_cells=st.floats(1.0, 4.5), gy=st.integers(3, 14),
       gx=st.integers(3, 14))
def test_disc_sums_equal_the_footprint_sums(seed: int, r_cells: float, gy: int, gx: int) -> None:
    """The FFT disc convolution gives, at every cell centre, the sum over the env's footprint of
    that point (cells of G only), also at the grid's edge."""
    rng = np.random.default_rng(seed)
    delta = 10.0
    mask = rng.random((gy, gx)) < 0.8
    field = np.where(mask, rng.uniform(0.0, 3.0, (gy, gx)), 0.0)
    conv = _DiscSum((gy, gx), disc_kernel(delta, r_cells * delta))
    want = brute_footprint_sums(field, mask, delta, r_cells * delta)
    np.testing.assert_allclose(conv(field), want, rtol=1e-10, atol=1e-9)


def static_env(tmp_path: Path, rho: np.ndarray, **kw: object) -> MultiUAVEnv:
    np.save(tmp_path / "rho.npy", rho)
    cfg = EnvConfig.preset("small", demand="raster", demand_file=str(tmp_path / "rho.npy"),
                           backend=BACKEND, **kw)
    return MultiUAVEnv(cfg)


class GoTo(RandomPlanner):
    """Straight to a fixed point at full speed, then hover."""

    def __init__(self, target: np.ndarray) -> None:
        self.target = target

    def act(self, env: MultiUAVEnv) -> np.ndarray:
        dp = self.target - env.positions
        return (dp / np.maximum(np.abs(dp).max(axis=1, keepdims=True), env.cfg.d_max)
                ).astype(np.float32).ravel()


def expected_service(env: MultiUAVEnv, rho: np.ndarray, traj: np.ndarray) -> float:
    """Sum over the steps of rho_bar over the union of the footprints (brute force)."""
    cfg = env.cfg
    total = 0.0
    for pos in traj[1:]:
        fps = footprint_cells_reference(env.grid.mask, pos, cfg.delta, cfg.r_c)
        total += rho.ravel()[np.unique(np.concatenate(fps))].sum()
    return total


def test_single_agent_beats_flying_to_any_top_cell_and_hovers(tmp_path: Path) -> None:
    """A static map, one agent over the whole area: its expected service is at least that of
    flying straight to any of the 10 cell centres whose footprints hold the most demand (brute
    force) and hovering there; once arrived it stays, spending no more travel."""
    rng = np.random.default_rng(5)
    rho = rng.uniform(0.0, 0.2, (20, 20))
    rho[3:6, 13:17] = 1.0
    rho[15:17, 2:4] = 0.9
    env = static_env(tmp_path, rho, N=1)
    cfg = env.cfg
    planner = OraclePlanner()
    res = run_episode(env, planner_policy(planner), episode=1, phase="explore", seed=0,
                      record=True, on_reset=planner.reset)
    got = expected_service(env, rho, res.positions)
    sums = brute_footprint_sums(rho, env.grid.mask, cfg.delta, cfg.r_c)
    for c in np.argsort(-sums.ravel(), kind="stable")[:10]:
        iy, ix = divmod(int(c), 20)
        other = GoTo(np.array([[(ix + 0.5) * cfg.delta, (iy + 0.5) * cfg.delta]]))
        ref = run_episode(env, planner_policy(other), episode=1, phase="explore", seed=0,
                          record=True)
        assert got >= expected_service(env, rho, ref.positions) - 1e-9
    moves = np.linalg.norm(np.diff(res.positions[:, 0], axis=0), axis=1)
    assert np.all(moves[cfg.T // 2:] == 0.0)


def _two_on_one_hotspot(tmp_path: Path, **kw: object) -> tuple[MultiUAVEnv, list[dict]]:
    rho = np.full((20, 20), 0.01)
    yy, xx = np.mgrid[0:20, 0:20]
    rho += np.exp(-((xx - 9.5) ** 2 + (yy - 9.5) ** 2) / (2 * 3.0**2))
    whole = ((0.0, 400.0, 0.0, 400.0),) * 2
    env = static_env(tmp_path, rho, N=2, layout="rects", subregions=whole, **kw)
    planner = OraclePlanner()
    env.reset(seed=0)
    planner.reset(env)
    return env, [env.step(planner.act(env))[4] for _ in range(env.cfg.T)]


def test_two_agents_on_one_hotspot_share_it(tmp_path: Path) -> None:
    """Both agents may fly anywhere and one narrow hotspot holds the demand: they end side by side
    (a footprint covers 29 cells; they share at most 2, where the extra service of the offset
    footprint outweighs the penalty of at most w3 = 1 per cell) and together serve more than one
    agent alone. With an overlap cost above any cell's service (fixed, w3 = 30) they share none."""
    env, infos = _two_on_one_hotspot(tmp_path)
    assert all(i["overlap_cells"] <= 2 for i in infos[-10:])
    assert np.linalg.norm(env.positions[0] - env.positions[1]) >= 2 * env.cfg.r_c - env.cfg.delta
    solo = static_env(tmp_path, np.load(tmp_path / "rho.npy"), N=1)
    p1 = OraclePlanner()
    r1 = run_episode(solo, planner_policy(p1), episode=1, phase="explore", seed=0,
                     on_reset=p1.reset).metrics["service"]
    assert sum(i["service"] for i in infos) > 1.2 * r1
    _, infos = _two_on_one_hotspot(tmp_path, overlap_penalty="fixed", w3=30.0)
    assert all(i["overlap_cells"] == 0 for i in infos[-10:])


@pytest.mark.parametrize("preset,N", [("small", 2), ("small", 3), ("paper", 4)])
def test_actions_in_range_and_never_pushed_against_a_wall(preset: str, N: int) -> None:
    """Actions are (2N,) float32 in [-1, 1]; the agents stay in their subregions and the oracle
    never asks for a move the clip to A_i would cut (its targets lie in A_i)."""
    cfg = EnvConfig.preset(preset, N=N, T=40, backend=BACKEND)
    env = MultiUAVEnv(cfg)
    planner = OraclePlanner()
    env.reset(seed=3)
    planner.reset(env)
    lo, hi = env.grid.subregions[:, [0, 2]], env.grid.subregions[:, [1, 3]]
    for _ in range(cfg.T):
        a = planner.act(env)
        assert a.dtype == np.float32 and a.shape == (2 * N,)
        assert np.all(np.abs(a) <= 1.0)
        want = env.positions + a.reshape(N, 2).astype(np.float64) * cfg.d_max
        assert planner.targets is not None
        assert np.all((planner.targets >= lo - 1e-9) & (planner.targets <= hi + 1e-9))
        env.step(a)
        assert np.all((env.positions >= lo) & (env.positions <= hi))
        np.testing.assert_allclose(env.positions, want, atol=1e-6)


class _NoBelief:
    def __getattr__(self, name: str) -> object:
        raise AssertionError(f"the oracle read belief.{name}")


def test_oracle_never_reads_the_belief() -> None:
    cfg = EnvConfig.preset("small", backend=BACKEND)
    env = MultiUAVEnv(cfg)
    planner = OraclePlanner()
    env.reset(seed=0)
    planner.reset(env)
    for _ in range(5):
        belief, env.belief = env.belief, _NoBelief()  # type: ignore[assignment]
        try:
            a = planner.act(env)
        finally:
            env.belief = belief
        env.step(a)


@pytest.mark.parametrize("restart_every", [0, 5])
def test_oracle_is_deterministic(restart_every: int) -> None:
    """Same seed, same actions and returns; a reused planner equals a fresh one."""
    cfg = EnvConfig.preset("small", N=3, backend=BACKEND)
    env = MultiUAVEnv(cfg)
    reused = OraclePlanner(restart_every=restart_every)
    runs = []
    for planner in (reused, OraclePlanner(restart_every=restart_every), reused):
        res = run_episode(env, planner_policy(planner), episode=1, phase="explore", seed=4,
                          record=True, on_reset=planner.reset)
        runs.append((res.actions, res.metrics["reward"]))
    for acts, rew in runs[1:]:
        assert np.array_equal(acts, runs[0][0]) and rew == runs[0][1]


def _mean_returns(cfg: EnvConfig, seed: int, episodes: int) -> dict[str, float]:
    out = {n: float(np.mean(planner_returns(cfg, seed, make_planner(n, seed=seed), episodes)))
           for n in OTHERS}
    out["oracle"] = float(np.mean(planner_returns(cfg, seed, OraclePlanner(), episodes)))
    return out


@pytest.mark.parametrize("seed", range(appendix_a()[1]))
def test_oracle_beats_every_planner_on_the_appendix_a_map(seed: int) -> None:
    """Each seed of the Appendix A study's map (T cut to 60 steps for time; full-scale figures in
    docs/oracle.md): the oracle earns more than PathMI, UCB, the lawnmower and random."""
    cfg, _ = appendix_a()
    cfg = cfg.replace(T=60, backend=BACKEND)
    r = _mean_returns(cfg, seed, 1)
    assert all(r["oracle"] > r[n] for n in OTHERS), r


@pytest.mark.parametrize("seed", range(5))
def test_oracle_beats_every_planner_on_the_small_preset(seed: int) -> None:
    cfg = EnvConfig.preset("small", backend=BACKEND)
    r = _mean_returns(cfg, seed, 2)
    assert all(r["oracle"] > r[n] for n in OTHERS), r


def hand_returns(cfg: EnvConfig, seed: int, planner: object, episodes: int) -> list[float]:
    """Episode returns of ``planner`` written out step by step: the scenario of ``seed``, the
    first reset seeded with it and the later ones continuing the env's generator, the planner
    reset after each env reset, the rewards of ``env.step`` summed (no hbrl loop involved)."""
    env = MultiUAVEnv(cfg.replace(scenario_seed=seed))
    out = []
    for k in range(episodes):
        env.reset(seed=seed if k == 0 else None)
        planner.reset(env)  # type: ignore[attr-defined]
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(planner.act(env))  # type: ignore[attr-defined]
            total += float(reward)
            done = terminated or truncated
        out.append(total)
    return out


def test_reference_rewards_match_the_explore_loop() -> None:
    """The random reference is the mean return of ``hbrl explore --planner random`` on the same
    seed (same env seeding, same scenario); both references are the means of the episodes run
    step by step by hand, and the oracle's lies above the random planner's."""
    seed = 2
    config = Config.preset("small")
    config = config.override({"env": {"backend": BACKEND}})
    ref = reference_rewards(config, seed, episodes=3)
    res = explore(config.override({"explore": {"planner": "random", "K_w": 3}}), seed=seed)
    assert ref["random"] == pytest.approx(np.mean([m["reward"] for m in res.metrics]), rel=1e-12)
    assert ref["random"] == pytest.approx(
        np.mean(hand_returns(config.env, seed, RandomPlanner(seed), 3)), rel=1e-12), seed
    assert ref["oracle"] == pytest.approx(
        np.mean(hand_returns(config.env, seed, OraclePlanner(), 3)), rel=1e-12), seed
    assert ref["oracle"] > ref["random"]
    # an explicit scenario seed is kept: another scenario, other references
    other = reference_rewards(config.env.replace(scenario_seed=7), 2, episodes=3)
    assert other["random"] != ref["random"]
    assert planner_returns(config, 2, RandomPlanner(2), 3) == [m["reward"] for m in res.metrics]


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="rounds"):
        OraclePlanner(rounds=0)
    with pytest.raises(ValueError, match="restart_every"):
        OraclePlanner(restart_every=-1)
    with pytest.raises(ValueError, match="episodes"):
        reference_rewards(EnvConfig.preset("small"), 0, episodes=0)


@pytest.mark.slow
def test_hbrl_explore_planner_oracle_end_to_end(tmp_path: Path) -> None:
    """``hbrl explore --planner oracle`` on the small preset: its episode rewards are the oracle's
    `planner_returns` on that seed (the same loop), and it runs on the paper preset too."""
    import subprocess
    import sys

    from hbrl.storage.io import read_metrics

    def hbrl(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "hbrl.cli", *args], capture_output=True,
                              text=True, timeout=900)

    out = tmp_path / "o.npz"
    r = hbrl("explore", "--preset", "small", "--planner", "oracle", "--episodes", "2", "--seed",
             "3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    rows = read_metrics(tmp_path / "o.metrics.csv")
    want = planner_returns(EnvConfig.preset("small"), 3, OraclePlanner(), 2)
    np.testing.assert_allclose([row["reward"] for row in rows], want, rtol=1e-9)
    paper = tmp_path / "p.npz"
    r = hbrl("explore", "--preset", "paper", "--planner", "oracle", "--episodes", "1", "--seed",
             "0", "--out", str(paper), "--config", str(_short_paper(tmp_path)))
    assert r.returncode == 0, r.stderr
    assert read_metrics(tmp_path / "p.metrics.csv")[0]["reward"] > 0


def _short_paper(tmp_path: Path) -> Path:
    p = tmp_path / "short.toml"
    p.write_text("[env]\nT = 30\n", encoding="utf-8")
    return p
