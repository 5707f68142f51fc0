"""Phase 1 stopped by Ctrl-C anywhere: the buffer, its metrics and B* hold the same whole episodes."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from conftest import BACKEND
from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.training import explore as explore_mod

K = 3


@pytest.fixture(scope="module")
def cfg() -> Config:
    return Config.preset("small").override({"env": {"backend": BACKEND, "T": 12},
                                            "explore": {"K_w": K}})


@pytest.fixture(scope="module")
def full(cfg: Config) -> explore_mod.ExploreResult:
    return explore_mod.explore(cfg, seed=5)


def _interrupt_step(monkeypatch: pytest.MonkeyPatch, at: int) -> None:
    """Raise KeyboardInterrupt on the ``at``-th env step of the run (0-based)."""
    calls = {"n": 0}
    step = MultiUAVEnv.step

    def wrapped(self: MultiUAVEnv, action: Any) -> Any:
        if calls["n"] == at:
            raise KeyboardInterrupt
        calls["n"] += 1
        return step(self, action)

    monkeypatch.setattr(MultiUAVEnv, "step", wrapped)


def _check_prefix(res: explore_mod.ExploreResult, full: explore_mod.ExploreResult, n: int,
                  T: int) -> None:
    """``res`` holds exactly the first ``n`` episodes of the uninterrupted run ``full``."""
    assert res.interrupted
    assert [r["episode"] for r in res.metrics] == list(range(1, n + 1))
    assert res.buffer.config.explore.K_w == n
    assert len(res.buffer) == n * T
    np.testing.assert_array_equal(res.buffer.obs, full.buffer.obs[: n * T])
    np.testing.assert_array_equal(res.buffer.rewards, full.buffer.rewards[: n * T])
    np.testing.assert_array_equal(res.buffer.episode_rewards, full.buffer.episode_rewards[:n])
    assert [r["reward"] for r in res.metrics] == [r["reward"] for r in full.metrics[:n]]
    if n == len(full.metrics):  # B* of the last finished episode equals the full run's
        for key in ("u", "var", "counts", "exposure"):
            np.testing.assert_array_equal(res.buffer.belief[key], full.buffer.belief[key])
    # B*'s count sums are the last finished episode's service
    assert res.buffer.belief["counts"].sum() == pytest.approx(res.metrics[-1]["service"])


@pytest.mark.parametrize("episode, offset", [(1, 0), (1, 7), (2, 11)])
def test_interrupt_inside_an_episode_keeps_the_finished_ones(
        cfg: Config, full: explore_mod.ExploreResult, monkeypatch: pytest.MonkeyPatch,
        episode: int, offset: int) -> None:
    T = cfg.env.T
    _interrupt_step(monkeypatch, episode * T + offset)
    res = explore_mod.explore(cfg, seed=5)
    _check_prefix(res, full, episode, T)


@pytest.mark.parametrize("at_episode", [1, 2, 3])
def test_interrupt_in_the_episode_callback_keeps_that_episode(
        cfg: Config, full: explore_mod.ExploreResult, at_episode: int) -> None:
    def tick(row: dict[str, Any]) -> None:
        if row["episode"] == at_episode:
            raise KeyboardInterrupt

    res = explore_mod.explore(cfg, seed=5, on_episode=tick)
    _check_prefix(res, full, at_episode, cfg.env.T)


def test_interrupt_before_any_episode_propagates(cfg: Config,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    _interrupt_step(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        explore_mod.explore(cfg, seed=5)


def test_episodes_argument_must_agree_with_the_config(cfg: Config) -> None:
    with pytest.raises(ValueError, match=r"explore\.K_w"):
        explore_mod.explore(cfg, K + 1, seed=5)
