"""The native vector env: make_vec in each mode, autoreset, and the same numbers as single envs."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import hbrl
from hbrl.config import ConfigError, EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.envs.observation import flatten_observation
from hbrl.envs.vector import MultiUAVVectorEnv

T = 6  # short episodes, so that every run below crosses an autoreset


def _single_runs(cfg: EnvConfig, seeds: list[int], actions: np.ndarray) -> list[list[tuple]]:
    """Each env on its own, NEXT_STEP semantics by hand: (obs, reward, terminated) per step."""
    out = []
    for i, seed in enumerate(seeds):
        env = MultiUAVEnv(cfg)
        obs, _ = env.reset(seed=seed)
        rows, ended = [(obs, 0.0, False)], False
        for a in actions[:, i]:
            if ended:
                obs, _ = env.reset()
                rows.append((obs, 0.0, False))
                ended = False
            else:
                obs, r, ended, _, _ = env.step(a)
                rows.append((obs, r, ended))
        out.append(rows)
    return out


def _flat(obs: object, i: int) -> np.ndarray:
    if isinstance(obs, dict):
        return np.concatenate([obs["maps"][i].ravel(), obs["state"][i]])
    return np.asarray(obs)[i]


@pytest.mark.parametrize(("mode", "observation", "threads"), [
    ("vector_entry_point", "state", 1), ("vector_entry_point", "map", 2),
    ("vector_entry_point", "patch", 1), ("sync", "state", 1), ("async", "patch", 1),
])
def test_make_vec_equals_single_envs_across_autoresets(mode: str, observation: str,
                                                       threads: int) -> None:
    cfg = EnvConfig.preset("small", T=T, observation=observation)
    E, steps = 3, 2 * T + 3
    kwargs = {"threads": threads} if mode == "vector_entry_point" else {}
    vec = gymnasium.make_vec(hbrl.ENV_ID, num_envs=E, vectorization_mode=mode, config=cfg, **kwargs)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    if mode == "vector_entry_point":
        assert isinstance(vec.unwrapped, MultiUAVVectorEnv)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, E, 4)).astype(np.float32)
    want = _single_runs(cfg, [5, 6, 7], actions)
    obs, _ = vec.reset(seed=5)
    assert vec.observation_space.contains(obs)
    for i in range(E):
        np.testing.assert_array_equal(_flat(obs, i), flatten_observation(want[i][0][0]))
    for t in range(steps):
        obs, rew, term, trunc, info = vec.step(actions[t])
        for i in range(E):
            w_obs, w_r, w_term = want[i][t + 1]
            np.testing.assert_array_equal(_flat(obs, i), flatten_observation(w_obs))
            assert rew[i] == w_r and term[i] == w_term and not trunc[i]
    assert "service" in info and info["_service"].any()
    vec.close()


def test_same_step_autoreset_keeps_the_final_observation() -> None:
    cfg = EnvConfig.preset("small", T=T)
    vec = MultiUAVVectorEnv(2, cfg, autoreset_mode="same_step")
    assert vec.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    single = MultiUAVEnv(cfg)
    s_obs, _ = single.reset(seed=1)
    vec.reset(seed=[1, 9])
    a = np.zeros((2, 4), np.float32)
    for t in range(T):
        obs, rew, term, _, info = vec.step(a)
        s_obs, s_r, s_term, _, s_info = single.step(a[0])
        assert rew[0] == s_r and term[0] == s_term == (t == T - 1)
    np.testing.assert_array_equal(info["final_obs"][0], s_obs)
    assert info["final_info"]["belief_corr"][0] == s_info["belief_corr"]
    s_obs, _ = single.reset()
    np.testing.assert_array_equal(obs[0], s_obs)  # already the next episode's first observation


def test_reset_mask_resets_only_the_masked_envs() -> None:
    vec = MultiUAVVectorEnv(2, EnvConfig.preset("small", T=T))
    obs0, _ = vec.reset(seed=0)
    obs1, *_ = vec.step(np.ones((2, 4), np.float32))
    obs2, _ = vec.reset(seed=0, options={"reset_mask": np.array([True, False])})
    np.testing.assert_array_equal(obs2[0], obs0[0])
    np.testing.assert_array_equal(obs2[1], obs1[1])
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.array([False, False])})


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    ({"num_envs": 0}, ValueError, r"num_envs: must be an integer >= 1, got 0"),
    ({"num_envs": 2, "threads": 0}, ValueError, r"threads: must be an integer >= 1"),
    ({"num_envs": 2, "autoreset_mode": "later"}, ValueError, r"autoreset_mode: must be"),
    ({"num_envs": 2, "render_mode": "human"}, ValueError, r"render_mode: expected None"),
])
def test_bad_vector_options_raise_one_clear_error(kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        gymnasium.make_vec(hbrl.ENV_ID, vectorization_mode="vector_entry_point",
                           config=EnvConfig.preset("small"), **kwargs)


def test_unknown_observation_mode_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"env\.observation: must be one of"):
        MultiUAVVectorEnv(2, EnvConfig.preset("small", observation="rgb"))


def test_actions_of_the_wrong_shape_are_rejected() -> None:
    vec = MultiUAVVectorEnv(2, EnvConfig.preset("small"))
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions: expected shape \(2, 4\)"):
        vec.step(np.zeros((3, 4), np.float32))


def test_render_gives_one_frame_per_env() -> None:
    vec = MultiUAVVectorEnv(2, EnvConfig.preset("small"), render_mode="rgb_array")
    vec.reset(seed=0)
    frames = vec.render()
    assert frames is not None and len(frames) == 2 and frames[0].ndim == 3
