"""The PettingZoo ParallelEnv: API and seed tests, reward split, equality with the Gymnasium env."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test

from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.envs.pettingzoo import ego_order, env, parallel_env


@pytest.mark.parametrize("mode", ["state", "patch", "map"])
def test_parallel_api_and_seed_tests_pass(mode: str) -> None:
    parallel_api_test(parallel_env("small", T=12, observation=mode), num_cycles=30)
    parallel_seed_test(lambda: parallel_env("small", T=12, observation=mode), num_cycles=30)


def test_render_test_passes_headless(monkeypatch: pytest.MonkeyPatch) -> None:
    import matplotlib

    monkeypatch.setenv("MPLBACKEND", "Agg")
    matplotlib.use("Agg")
    render_test(lambda render_mode=None: env("small", T=6, render_mode=render_mode))


def test_agents_and_spaces() -> None:
    par = parallel_env("small", N=3, observation="patch", patch_size=3)
    assert par.possible_agents == ["uav_0", "uav_1", "uav_2"]
    obs, infos = par.reset(seed=0)
    assert set(obs) == set(infos) == set(par.agents)
    for a in par.agents:
        assert obs[a].shape == (3 * 3 + 4 + 27,) and par.observation_space(a).contains(obs[a])
        assert par.action_space(a).shape == (2,)
    assert par.state().shape == (13,) and par.state_space.contains(par.state())


def test_same_seed_same_episode_as_the_gymnasium_env_and_rewards_sum_to_the_joint() -> None:
    cfg = EnvConfig.preset("small", N=3, T=25, overlap="high", observation="patch")
    gym_env = MultiUAVEnv(cfg)
    par = parallel_env(cfg)
    g_obs, _ = gym_env.reset(seed=11)
    p_obs, _ = par.reset(seed=11)
    rng = np.random.default_rng(0)
    S, w = cfg.obs_dim, 3 * cfg.patch_size ** 2
    split_overlap = 0.0
    while par.agents:
        joint = rng.uniform(-1, 1, 6).astype(np.float32)
        actions = {a: joint[2 * i:2 * i + 2] for i, a in enumerate(par.agents)}
        g_obs, g_r, g_term, _, g_info = gym_env.step(joint)
        p_obs, p_r, p_term, _, p_info = par.step(actions)
        np.testing.assert_array_equal(par.state(), g_obs[:S])
        np.testing.assert_array_equal(par.env.positions, gym_env.positions)
        for i, a in enumerate(["uav_0", "uav_1", "uav_2"]):
            np.testing.assert_array_equal(p_obs[a][:S], g_obs[:S][ego_order(3, i)])
            np.testing.assert_array_equal(p_obs[a][S:], g_obs[S + i * w:S + (i + 1) * w])
            assert p_term[a] == g_term
        assert sum(p_r.values()) == pytest.approx(g_r, rel=1e-9, abs=1e-9)
        for k in ("service", "explore", "overlap", "travel"):
            assert sum(p_info[a][k] for a in p_r) == pytest.approx(g_info[k], rel=1e-9, abs=1e-12)
        split_overlap += g_info["overlap"]
    assert split_overlap > 0  # the high-overlap strips made the penalty split matter
    assert g_term and not par.agents


def test_ego_order_puts_the_agent_first_and_keeps_the_others_cyclic() -> None:
    state = np.arange(3 * 3 + 4)
    # positions (0..5), phi (6..8), coverage (9..11), t/T (12)
    np.testing.assert_array_equal(state[ego_order(3, 1)],
                                  [2, 3, 4, 5, 0, 1, 6, 7, 8, 10, 11, 9, 12])
    np.testing.assert_array_equal(state[ego_order(3, 0)], state)


def test_shared_footprint_splits_service_equally() -> None:
    par = parallel_env("small", overlap="high", gamma_v=0.0)
    par.reset(seed=0)
    par.env.positions = np.array([[200.0, 200.0], [200.0, 200.0]])  # identical footprints
    _, rewards, _, _, infos = par.step({"uav_0": np.zeros(2), "uav_1": np.zeros(2)})
    joint = infos["uav_0"]["joint"]
    assert joint["service"] > 0
    for k in ("service", "explore", "overlap"):
        assert infos["uav_0"][k] == pytest.approx(joint[k] / 2) == pytest.approx(infos["uav_1"][k])
    assert rewards["uav_0"] == pytest.approx(rewards["uav_1"])


def test_overrides_and_bad_config() -> None:
    from hbrl.config import ConfigError

    assert parallel_env(EnvConfig.preset("small"), N=4).max_num_agents == 4
    with pytest.raises(ConfigError, match=r"env\.observation"):
        parallel_env("small", observation="pixels")
    par = parallel_env("small")
    par.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions\['uav_1'\]: expected 2 values"):
        par.step({"uav_0": np.zeros(2), "uav_1": np.zeros(3)})
    with pytest.raises(ValueError, match=r"actions: unknown agents \['uav_7'\]"):
        par.step({"uav_7": np.zeros(2)})
    with pytest.raises(ValueError, match="action: must be finite"):
        par.step({"uav_0": np.array([np.nan, 0.0])})


@pytest.mark.slow
def test_shared_policy_example_trains_for_two_episodes() -> None:
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "examples" / "marl_shared_policy.py"
    out = subprocess.run([sys.executable, str(script), "--episodes", "2", "--observation", "patch"],
                         capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("episode")]
    assert len(lines) == 2 and "uav_0" in lines[0] and "uav_1" in lines[0]


@pytest.mark.parametrize("penalty", ["variance", "fixed", "none"])
def test_split_terms_sum_to_the_joint_terms_in_every_penalty_mode(penalty: str) -> None:
    par = parallel_env("small", N=3, T=10, overlap="high", overlap_penalty=penalty)
    par.reset(seed=4)
    rng = np.random.default_rng(2)
    cells = 0
    while par.agents:
        _, rewards, _, _, infos = par.step({a: rng.uniform(-1, 1, 2) for a in par.agents})
        joint = next(iter(infos.values()))["joint"]
        cells += joint["overlap_cells"]
        for k in ("service", "explore", "overlap", "travel"):
            assert sum(i[k] for i in infos.values()) == pytest.approx(joint[k], rel=1e-9, abs=1e-12)
        want = 5.0 * joint["service"] + 0.5 * joint["explore"] - (joint["overlap"] + joint["travel"])
        assert sum(rewards.values()) == pytest.approx(want, rel=1e-9, abs=1e-9)
        if penalty == "none":
            assert all(i["overlap"] == 0.0 for i in infos.values())
    assert cells > 0
