"""The environment: Gymnasium/SB3 checks, the paper's reward terms, dynamics, demand sources."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
import pytest

import hbrl
from hbrl.config import ConfigError, EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.model.demand import GaussianHotspots
from hbrl.model.grid import strip_subregions

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_gymnasium_and_sb3_env_checkers_pass() -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    cfg = EnvConfig.preset("small")
    env = gymnasium.make(hbrl.ENV_ID, config=cfg)
    check_env(env.unwrapped)
    sb3_check_env(MultiUAVEnv(cfg), warn=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3 * cfg.N + 4,) and obs.dtype == np.float32


def test_episode_terminates_at_T_and_state_layout() -> None:
    cfg = EnvConfig.preset("small", T=7)
    env = MultiUAVEnv(cfg)
    obs, _ = env.reset(seed=1)
    assert obs[-1] == 0.0
    np.testing.assert_allclose(obs[:4], 2 * env.positions.ravel() / 400 - 1, atol=1e-6)
    for t in range(7):
        obs, _, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        assert terminated == (t == 6) and not truncated
    assert obs[-1] == pytest.approx(1.0)
    assert "belief_corr" in info


def _two_agents_over_the_same_cells(penalty: str, var: float) -> tuple[MultiUAVEnv, dict]:
    cfg = EnvConfig.preset("small", overlap="high", gamma_v=0.0, overlap_penalty=penalty)
    env = MultiUAVEnv(cfg)
    env.reset(seed=0)
    env.positions = np.array([[200.0, 200.0], [200.0, 200.0]])
    state = env.belief.get_state()
    state["var"] = np.full(env.grid.shape, var)
    env.belief.set_state(state)
    _, reward, _, _, info = env.step(np.zeros(4, np.float32))
    info["reward"] = reward
    return env, info


def _brute_footprint(env: MultiUAVEnv, x: float, y: float) -> list[tuple[int, int]]:
    cells = []
    for iy in range(env.grid.gy):
        for ix in range(env.grid.gx):
            cx, cy = (ix + 0.5) * env.cfg.delta, (iy + 0.5) * env.cfg.delta
            if env.grid.mask[iy, ix] and (cx - x) ** 2 + (cy - y) ** 2 <= env.cfg.r_c ** 2:
                cells.append((iy, ix))
    return cells


@pytest.mark.parametrize(("var", "per_cell_variance"), [(1.0, 0.0), (0.1, 0.9), (0.5, 0.5)])
def test_overlap_penalty_matches_the_papers_table(var: float, per_cell_variance: float) -> None:
    """Table "Comparison of overlap penalty strategies": never visited, recently visited, stale."""
    env, info = _two_agents_over_the_same_cells("variance", var)
    n = len(_brute_footprint(env, 200.0, 200.0))
    assert n > 0
    assert info["overlap"] == pytest.approx(n * per_cell_variance)
    _, fixed = _two_agents_over_the_same_cells("fixed", var)
    assert fixed["overlap"] == pytest.approx(n * 1.0)
    _, none = _two_agents_over_the_same_cells("none", var)
    assert none["overlap"] == 0.0
    assert info["overlap_cells"] == fixed["overlap_cells"] == none["overlap_cells"] == n


def test_reward_is_the_weighted_sum_of_independently_computed_terms() -> None:
    cfg = EnvConfig.preset("small", overlap="high", w1=5.0, w2=0.5, w3=1.0)
    env = MultiUAVEnv(cfg)
    env.reset(seed=2)
    env.positions = np.array([[200.0, 200.0], [220.0, 200.0]])
    state = env.belief.get_state()
    var0 = np.random.default_rng(0).uniform(0.05, 1.0, env.grid.shape)
    state["var"] = var0
    env.belief.set_state(state)
    counts_before = env.belief.counts.copy()
    action = np.array([1.0, 0.0, 0.0, -0.5], np.float32)
    _, reward, _, _, info = env.step(action)
    p0, p1 = (220.0, 200.0), (220.0, 190.0)
    np.testing.assert_allclose(env.positions, [p0, p1])
    c0, c1 = set(_brute_footprint(env, *p0)), set(_brute_footprint(env, *p1))
    covered, both = c0 | c1, c0 & c1
    pred = np.minimum(var0 * (1 + cfg.gamma_v), cfg.sigma2_max)
    post = env.belief.var
    explore = sum(pred[c] - post[c] for c in covered)
    overlap = sum(1 - pred[c] / cfg.sigma2_max for c in both)
    travel = cfg.delta_t * (20.0 + 10.0)
    service = (env.belief.counts - counts_before).sum()
    assert info["explore"] == pytest.approx(explore, rel=1e-9)
    assert info["overlap"] == pytest.approx(overlap, rel=1e-9)
    assert info["travel"] == pytest.approx(travel, rel=1e-9)
    assert info["service"] == pytest.approx(service) and info["n_req"] == info["service"]
    assert reward == pytest.approx(5.0 * service + 0.5 * explore - (overlap + travel), rel=1e-9)


def test_drift_stays_within_r_b_and_positions_in_subregions() -> None:
    cfg = EnvConfig.preset("small", T=200, sigma_h=20.0, init="random")
    env = MultiUAVEnv(cfg)
    env.reset(seed=3)
    demand = env.demand
    assert isinstance(demand, GaussianHotspots)
    rng = np.random.default_rng(0)
    for _ in range(cfg.T):
        env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        assert (np.abs(demand.centres - demand.base) <= cfg.r_b + 1e-9).all()
        lo, hi = env.grid.subregions[:, [0, 2]], env.grid.subregions[:, [1, 3]]
        assert (env.positions >= lo).all() and (env.positions <= hi).all()
        assert 0.0 <= env.rho_bar.min() and env.rho_bar.max() <= 1.0


@pytest.mark.parametrize(("level", "factor"), [("none", 0.0), ("partial", 0.25), ("high", 0.5)])
def test_strip_layouts_have_the_spec_widths(level: str, factor: float) -> None:
    cfg = EnvConfig.preset("paper", N=4, overlap=level)
    rects = cfg.subregion_rects()
    w = 2000 / 4
    assert rects == strip_subregions(2000, 2000, 4, factor)
    assert rects[1][1] - rects[1][0] == pytest.approx(w * (1 + 2 * factor))  # interior strip
    assert rects[0][0] == 0.0 and rects[-1][1] == 2000.0  # clipped to the area


@pytest.mark.parametrize("N", [2, 3, 4])
def test_fleet_sizes_work(N: int) -> None:
    env = MultiUAVEnv(EnvConfig.preset("small", N=N, T=5))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3 * N + 4,) and env.action_space.shape == (2 * N,)
    for _ in range(5):
        obs, r, *_ = env.step(env.action_space.sample())
        assert np.isfinite(r) and env.observation_space.contains(obs)


def test_same_seed_same_trajectory_and_other_seed_differs() -> None:
    def rollout(seed: int) -> np.ndarray:
        env = MultiUAVEnv(EnvConfig.preset("small", T=20))
        env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = [env.step(rng.uniform(-1, 1, 4).astype(np.float32))[0] for _ in range(20)]
        return np.array(out)

    np.testing.assert_array_equal(rollout(4), rollout(4))
    assert not np.array_equal(rollout(4), rollout(5))


def test_reset_with_belief_option_restores_the_posterior() -> None:
    env = MultiUAVEnv(EnvConfig.preset("small"))
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.ones(4, np.float32))
    state = env.belief.get_state()
    env.reset(options={"belief": state})
    for k in ("u", "var", "counts", "exposure"):
        np.testing.assert_array_equal(env.belief.get_state()[k], state[k])
    assert env.belief.visits.sum() == 0  # Algorithm 2 restarts visits and staleness
    env.reset()
    assert np.all(env.belief.u == 0)


def test_raster_and_points_demand_load(tmp_path: Path) -> None:
    raster = EXAMPLES / "demand_raster_small.csv"
    cfg = EnvConfig.preset("small", demand="raster", demand_file=str(raster))
    env = MultiUAVEnv(cfg)
    env.reset(seed=0)
    want = np.loadtxt(raster, delimiter=",")
    np.testing.assert_allclose(env.rho_bar, want / want.max())
    np.save(tmp_path / "r.npy", want)
    env = MultiUAVEnv(cfg.replace(demand_file=str(tmp_path / "r.npy")))
    env.reset(seed=0)
    np.testing.assert_allclose(env.rho_bar, want / want.max())
    pts = EnvConfig.preset("small", demand="points", demand_file=str(EXAMPLES / "demand_points.csv"))
    env = MultiUAVEnv(pts)
    env.reset(seed=0)
    assert env.rho_bar.max() == pytest.approx(1.0) and env.rho_bar.min() >= 0


def test_bad_demand_files_are_rejected(tmp_path: Path) -> None:
    np.save(tmp_path / "wrong.npy", np.ones((3, 3)))
    with pytest.raises(ConfigError, match=r"wrong\.npy.*shape"):
        MultiUAVEnv(EnvConfig.preset("small", demand="raster", demand_file=str(tmp_path / "wrong.npy")))
    np.save(tmp_path / "neg.npy", -np.ones((20, 20)))
    with pytest.raises(ConfigError, match="negative"):
        MultiUAVEnv(EnvConfig.preset("small", demand="raster", demand_file=str(tmp_path / "neg.npy")))
    (tmp_path / "p.csv").write_text("x,y\n10,10\n-5,3\n")
    with pytest.raises(ConfigError, match="inside the area"):
        MultiUAVEnv(EnvConfig.preset("small", demand="points", demand_file=str(tmp_path / "p.csv")))
    with pytest.raises(ConfigError, match="not found"):
        MultiUAVEnv(EnvConfig.preset("small", demand="raster", demand_file=str(tmp_path / "no.npy")))


def test_rgb_render() -> None:
    env = MultiUAVEnv(EnvConfig.preset("small"), render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(4, np.float32))
    frame = env.render()
    assert frame is not None and frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 10  # not a blank image


def test_human_render_draws_into_a_figure_under_a_headless_backend() -> None:
    import matplotlib
    import matplotlib.pyplot as plt

    matplotlib.use("Agg")
    env = MultiUAVEnv(EnvConfig.preset("small", T=4), render_mode="human")
    env.reset(seed=0)
    fig = env._fig
    assert fig is not None and len(fig.axes) == 3
    for _ in range(3):
        env.step(np.ones(4, np.float32))
    assert env.render() is None and env._fig is fig  # one window, redrawn in place
    assert fig._suptitle.get_text() == "t = 3 / 4"
    assert all(len(ax.images) == 1 for ax in fig.axes)
    env.close()
    assert not plt.fignum_exists(fig.number)
    with pytest.raises(ValueError, match="render_mode: expected None, 'rgb_array' or 'human'"):
        MultiUAVEnv(EnvConfig.preset("small"), render_mode="ansi")


@pytest.mark.slow
def test_human_render_runs_with_mplbackend_agg_in_a_fresh_process() -> None:
    import os
    import subprocess
    import sys

    code = ("import gymnasium, numpy as np, hbrl\n"
            "from hbrl.config import EnvConfig\n"
            "env = gymnasium.make(hbrl.ENV_ID, config=EnvConfig.preset('small', T=3),"
            " render_mode='human')\n"
            "env.reset(seed=0)\n"
            "for _ in range(3): env.step(np.zeros(4, np.float32))\n"
            "import matplotlib; print(matplotlib.get_backend()); env.close()\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "MPLBACKEND": "Agg"}, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().lower() == "agg"
