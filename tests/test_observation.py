"""Observation modes: the paper's state (unchanged), belief patches and pooled belief maps."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hbrl
from hbrl.config import Config, ConfigError, EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.envs.observation import flat_width, flatten_observation, unflatten_observations
from hbrl.storage.buffer import BufferFileError, WarmStartBuffer, load, save

# two agents on a 400 m map whose subregions leave a gap: cells outside G exist
GAPPED = {"layout": "rects", "subregions": [[0.0, 150.0, 0.0, 400.0], [250.0, 400.0, 0.0, 300.0]]}


def _walk(env: MultiUAVEnv, seed: int, steps: int) -> list:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        out.append(env.step(rng.uniform(-1, 1, 2 * env.cfg.N).astype(np.float32))[0])
    return out


def _channel_value(env: MultiUAVEnv, c: int, iy: int, ix: int) -> float:
    """Channel ``c`` of cell (iy, ix) from the module docstring's definitions, 0 off G."""
    cfg, b = env.cfg, env.belief
    if not (0 <= iy < env.grid.gy and 0 <= ix < env.grid.gx) or not env.grid.mask[iy, ix]:
        return 0.0
    if c == 0:
        return math.exp(b.u[iy, ix]) / (cfg.n_s * cfg.pi_req)
    if c == 1:
        return b.var[iy, ix] / cfg.sigma2_max
    return min(b.staleness[iy, ix] / cfg.staleness_max, 1.0)


def test_state_part_is_the_papers_state_in_every_mode() -> None:
    runs = {m: _walk(MultiUAVEnv(EnvConfig.preset("small", observation=m, T=12)), 3, 12)
            for m in ("state", "patch", "map")}
    S = EnvConfig.preset("small").obs_dim
    for s, p, m in zip(runs["state"], runs["patch"], runs["map"], strict=True):
        assert s.shape == (S,) and s.dtype == np.float32
        np.testing.assert_array_equal(p[:S], s)
        np.testing.assert_array_equal(m["state"], s)


def test_patch_windows_match_a_cell_by_cell_reading_of_the_belief() -> None:
    cfg = EnvConfig.preset("small", observation="patch", patch_size=7, **GAPPED)
    env = MultiUAVEnv(cfg)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    k, h, S = 7, 3, cfg.obs_dim
    seen_pad = seen_value = 0
    for _ in range(15):
        obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        assert obs.shape == (flat_width(cfg),) and env.observation_space.contains(obs)
        win = obs[S:].reshape(cfg.N, 3, k, k)
        for i, (x, y) in enumerate(env.positions):
            ix = min(int(x // cfg.delta), env.grid.gx - 1)
            iy = min(int(y // cfg.delta), env.grid.gy - 1)
            for c in range(3):
                for r in range(k):
                    for q in range(k):
                        want = _channel_value(env, c, iy - h + r, ix - h + q)
                        assert win[i, c, r, q] == pytest.approx(want, rel=1e-6, abs=0)
                        seen_pad += want == 0.0
                        seen_value += want != 0.0
    assert seen_pad > 0 and seen_value > 0  # the walk met both padding and cells of G


@settings(max_examples=25, deadline=None)
@given(k=st.sampled_from([1, 3, 5]), x=st.floats(0, 400), y=st.floats(0, 300))
def test_patch_centre_is_the_agents_own_cell(k: int, x: float, y: float) -> None:
    cfg = EnvConfig.preset("small", observation="patch", patch_size=k, **GAPPED)
    env = MultiUAVEnv(cfg)
    env.reset(seed=0)
    env.positions = np.array([[min(x, 150.0), y], [max(x, 250.0), y]])
    obs = env._obs()
    centre = obs[cfg.obs_dim:].reshape(cfg.N, 3, k, k)[:, :, k // 2, k // 2]
    for i, (px, py) in enumerate(env.positions):
        iy, ix = min(int(py // 20), 19), min(int(px // 20), 19)
        want = [_channel_value(env, c, iy, ix) for c in range(3)]
        np.testing.assert_allclose(centre[i], want, rtol=1e-6)


def test_map_is_pooled_to_at_most_64_cells_by_block_means_over_G() -> None:
    # 65 x 65 cells pool by 2 to 33 x 33; the last row and column of blocks are half outside
    cfg = EnvConfig.preset("small", Lx=1300.0, Ly=1300.0, observation="map", T=5,
                           layout="rects", subregions=[[0.0, 700.0, 0.0, 1300.0],
                                                       [800.0, 1300.0, 0.0, 1300.0]])
    env = MultiUAVEnv(cfg)
    obs = _walk(env, 2, 5)[-1]
    maps = obs["maps"]
    assert maps.shape == (3, 33, 33) and maps.dtype == np.float32
    assert env.observation_space.contains(obs)
    for c in range(3):
        for by, bx in [(0, 0), (10, 17), (32, 32), (16, 20), (5, 30), (7, 18)]:
            cells = [(iy, ix) for iy in (2 * by, 2 * by + 1) for ix in (2 * bx, 2 * bx + 1)
                     if iy < 65 and ix < 65 and env.grid.mask[iy, ix]]
            want = np.mean([_channel_value(env, c, *cell) for cell in cells]) if cells else 0.0
            assert maps[c, by, bx] == pytest.approx(want, rel=1e-6, abs=1e-12)
    assert (maps[:, :, 18] == 0).all()  # x in [720, 760) m: the gap between the subregions
    flat = gymnasium.spaces.flatten(env.observation_space, obs)
    np.testing.assert_array_equal(flat, flatten_observation(obs))
    back = unflatten_observations(cfg, np.stack([flat, 2 * flat]))
    np.testing.assert_array_equal(back["maps"][1], 2 * maps)
    np.testing.assert_array_equal(back["state"][0], obs["state"])
    with pytest.raises(ValueError, match=r"expected shape \(M, 3277\)"):
        unflatten_observations(cfg, flat[None, :-1])


def test_small_map_is_not_pooled() -> None:
    env = MultiUAVEnv(EnvConfig.preset("small", observation="map", **GAPPED))
    obs = _walk(env, 0, 3)[-1]
    assert obs["maps"].shape == (3, 20, 20)
    for c in range(3):
        for iy, ix in [(0, 0), (10, 9), (19, 19), (5, 16)]:
            assert obs["maps"][c, iy, ix] == pytest.approx(_channel_value(env, c, iy, ix), rel=1e-6)


@pytest.mark.parametrize("mode", ["state", "patch", "map"])
def test_gymnasium_checker_passes_in_every_mode(mode: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(hbrl.ENV_ID, config=EnvConfig.preset("small", observation=mode, T=6))
    check_env(env.unwrapped)


def test_sb3_checker_and_multi_input_policy_accept_map_and_patch() -> None:
    from stable_baselines3 import SAC
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    sb3_check_env(MultiUAVEnv(EnvConfig.preset("small", observation="patch")), warn=False)
    env = MultiUAVEnv(EnvConfig.preset("small", observation="map", T=6))
    model = SAC("MultiInputPolicy", env, learning_starts=4, batch_size=4, buffer_size=50,
                policy_kwargs={"net_arch": [16]}, seed=0)
    model.learn(12)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert action.shape == (4,) and np.isfinite(action).all()


@pytest.mark.parametrize(("fields", "match"), [
    ({"observation": "image"}, r"env\.observation: must be one of 'state', 'patch', 'map'"),
    ({"patch_size": 4}, r"env\.patch_size: must be an odd integer"),
    ({"patch_size": 0}, r"env\.patch_size: must be an odd integer"),
])
def test_bad_observation_options_name_the_field(fields: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        EnvConfig.preset("small", **fields)


def _buffer_for(cfg: Config) -> WarmStartBuffer:
    env = MultiUAVEnv(cfg.env)
    obs = [flatten_observation(o) for o in _walk(env, 0, cfg.env.T)]
    T, N = cfg.env.T, cfg.env.N
    return WarmStartBuffer(
        obs=np.array(obs[:-1]), actions=np.zeros((T, 2 * N), np.float32), rewards=np.zeros(T),
        next_obs=np.array(obs[1:]), dones=np.arange(T) == T - 1,
        belief={k: v for k, v in env.belief.get_state().items()
                if k in ("u", "var", "counts", "exposure")},
        episode_rewards=np.zeros(1), config=cfg)


@pytest.mark.parametrize("mode", ["patch", "map"])
def test_buffer_records_its_observation_and_the_loader_names_a_mismatch(
        tmp_path: Path, mode: str) -> None:
    cfg = Config.preset("small").override({"env": {"observation": mode, "T": 6}})
    path = save(tmp_path / "b.npz", _buffer_for(cfg))
    buf = load(path, cfg)
    assert buf.config.env.observation == mode and buf.obs.shape == (6, flat_width(cfg.env))
    state_cfg = cfg.override({"env": {"observation": "state"}})
    with pytest.raises(BufferFileError, match=rf"env\.observation = '{mode}'.*"
                                          r"trains on env\.observation = 'state'"):
        load(path, state_cfg)
    if mode == "patch":
        with pytest.raises(BufferFileError, match=r"env\.patch_size 5 does not match the config's 3"):
            load(path, cfg.override({"env": {"patch_size": 3}}))


def test_phase1_records_the_patch_observation_training_uses(tmp_path: Path) -> None:
    from hbrl.training.explore import explore

    cfg = Config.preset("small").override({"env": {"observation": "patch", "T": 8},
                                           "explore": {"K_w": 1}})
    res = explore(cfg, seed=0)
    assert res.buffer.obs.shape == (8, flat_width(cfg.env))
    path = save(tmp_path / "p.npz", res.buffer)
    assert load(path, cfg).config.env.observation == "patch"
    ref = _walk(MultiUAVEnv(cfg.env), 0, 0)[0]  # the first observation of the same seed
    np.testing.assert_array_equal(res.buffer.obs[0], ref)


@pytest.mark.slow
@pytest.mark.parametrize(("toml", "field"), [
    ('[env]\nobservation = "pixels"\n', "env.observation"),
    ('[env]\nobservation = "patch"\npatch_size = 4\n', "env.patch_size"),
])
def test_cli_rejects_bad_observation_options_with_exit_2(tmp_path: Path, toml: str,
                                                         field: str) -> None:
    import subprocess
    import sys

    (tmp_path / "bad.toml").write_text(toml)
    out = subprocess.run([sys.executable, "-m", "hbrl.cli", "explore", "--preset", "small",
                          "--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "b.npz")],
                         capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in out.stderr
    assert not (tmp_path / "b.npz").exists()
