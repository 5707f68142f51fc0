"""The core's instruction-set levels: named, settable, and every level gives the same bits
(belief steps, PathMI, a whole explore episode)."""

from __future__ import annotations

import numpy as np
import pytest

from hbrl import _core
from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.planners import make_planner
from hbrl.training.explore import planner_policy, run_episode


@pytest.fixture
def restore_level():
    before = _core.simd_level()
    yield
    _core.set_simd_level(before)


def test_levels_are_named_and_checked(restore_level) -> None:
    levels = _core.simd_levels()
    assert _core.simd_level() in levels
    assert set(levels) <= {"scalar", "sse2", "avx2", "avx512"}
    assert _core.num_threads() >= 1
    for name in levels:
        _core.set_simd_level(name)
        assert _core.simd_level() == name
    with pytest.raises(ValueError, match="simd"):
        _core.set_simd_level("neon")
    missing = [n for n in ("sse2", "avx2", "avx512") if n not in levels]
    if missing:
        with pytest.raises(ValueError, match="not supported"):
            _core.set_simd_level(missing[0])


def episode_bits(planner: str) -> list[bytes]:
    cfg = EnvConfig.preset("small")
    env = MultiUAVEnv(cfg)
    plan = make_planner(planner, seed=0)
    res = run_episode(env, planner_policy(plan), episode=1, phase="explore", seed=5, record=True,
                      on_reset=plan.reset)
    state = env.belief.get_state()
    return [np.ascontiguousarray(res.positions).tobytes()] + [state[k].tobytes()
                                                              for k in sorted(state)]


@pytest.mark.parametrize("planner", ["pathmi", "pathmi_service"])
def test_every_level_gives_the_same_episode(restore_level, planner: str) -> None:
    runs = {}
    for name in _core.simd_levels():
        _core.set_simd_level(name)
        runs[name] = episode_bits(planner)
    first = next(iter(runs.values()))
    for name, bits in runs.items():
        assert bits == first, name
