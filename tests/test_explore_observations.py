"""Phase 1 records the observation that training will use, in every observation mode."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import BACKEND
from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.envs.observation import flat_width, flatten_observation, unflatten_observations
from hbrl.training.explore import explore


@pytest.mark.parametrize("mode", ["state", "patch", "map"])
def test_explore_records_the_configured_observation(mode: str) -> None:
    cfg = Config.preset("small").override({"env": {"backend": BACKEND, "T": 10,
                                                   "observation": mode},
                                           "explore": {"K_w": 2}})
    res = explore(cfg, seed=3)
    buf = res.buffer
    assert buf.obs.shape == (2 * cfg.env.T, flat_width(cfg.env))
    assert buf.next_obs.shape == buf.obs.shape
    np.testing.assert_array_equal(buf.obs[1:cfg.env.T], buf.next_obs[:cfg.env.T - 1])
    env = MultiUAVEnv(cfg.env)
    obs, _ = env.reset(seed=3)  # the first recorded observation is the first reset's
    np.testing.assert_array_equal(buf.obs[0], flatten_observation(obs))
    batch = unflatten_observations(cfg.env, buf.obs[:3])
    if mode == "map":
        assert set(batch) == {"maps", "state"}
        np.testing.assert_array_equal(batch["maps"][0], obs["maps"])
        np.testing.assert_array_equal(batch["state"][0], obs["state"])
    else:
        np.testing.assert_array_equal(batch[0], obs)
