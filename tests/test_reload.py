"""A trained policy reloaded from its run folder acts exactly as the trained one did.

SB3's own save/load tests compare a reloaded model's actions with the original's; these do the
same for hbrl's weights-only files: `hbrl.training.run.load_policy` rebuilds the deterministic actor
from the run's ``config.toml`` and ``model.pt``, and on the same observations it must give the
trained model's actions bit for bit. A loader that skipped the weights, loaded the wrong network
or built another architecture would give other actions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import BACKEND, tuned
from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.training.run import load_policy, train

pytestmark = pytest.mark.slow

SEED = 4  #: the training seed of every run here
OBS_SEED = 123  #: the seed of the observations compared


def observations(cfg: Config, n: int = 40) -> list[np.ndarray]:
    """``n`` observations of the run's env: resets of several scenarios and random steps."""
    env = MultiUAVEnv(cfg.env)
    rng = np.random.default_rng(OBS_SEED)
    out = []
    obs, _ = env.reset(seed=OBS_SEED)
    for k in range(n):
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(
            rng.uniform(-1, 1, 2 * cfg.env.N).astype(np.float32))
        if terminated or truncated or k % 15 == 14:
            obs, _ = env.reset(seed=OBS_SEED + k)
    return out


@pytest.mark.parametrize("method", ["sac", "hbrl_plus", "sac_plus"])
def test_a_reloaded_policy_gives_the_trained_actions(method: str, tmp_path: Path) -> None:
    cfg = Config.preset("small").override({
        "env": {"backend": BACKEND, "T": 25}, "explore": {"K_w": 1},
        "train": {"K": 3, "learning_starts": 10, "n_critics": 3, "offline_updates": 5}})
    res = train(tuned(cfg, method=method), tmp_path / "run", seed=SEED)
    assert res.model is not None and res.model._n_updates > 0, f"seed {SEED}: nothing learned"
    config, policy = load_policy(tmp_path / "run")
    assert policy is not None
    env = MultiUAVEnv(config.env)
    trained = res.model.policy
    for i, obs in enumerate(observations(config)):
        want, _ = trained.predict(obs, deterministic=True)
        got = policy(env, obs)
        assert got.dtype == np.float32 and got.shape == (2 * cfg.env.N,)
        np.testing.assert_array_equal(
            got, np.asarray(want, dtype=np.float32),
            err_msg=f"{method}, training seed {SEED}, observation {i} (seed {OBS_SEED})")
    # and a fresh, untrained policy acts otherwise: the comparison can tell them apart
    fresh = type(trained)(trained.observation_space, trained.action_space,
                          lambda _: cfg.train.learning_rate, **_policy_kwargs(trained))
    obs = observations(config, 1)[0]
    assert not np.array_equal(fresh.predict(obs, deterministic=True)[0],
                              trained.predict(obs, deterministic=True)[0])


def _policy_kwargs(policy: object) -> dict[str, object]:
    """The keyword arguments the policy was built with (SB3 keeps them for saving)."""
    data = policy._get_constructor_parameters()  # type: ignore[attr-defined]
    return {k: v for k, v in data.items()
            if k not in ("observation_space", "action_space", "lr_schedule")}
