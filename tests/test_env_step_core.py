"""The env step in one core call (`hbrl._core.EnvStep`) against the NumPy-path step, bit for bit.

The same env runs twice from the same seed with the same actions: once through the core's one
call (backend "rust", the default) and once forced through the NumPy path (`_python_step`), which
uses the same Rust belief, so every number must agree exactly: observations, rewards, every
``info`` value, positions, footprints, the per-agent reward split and the final belief.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv

_core = pytest.importorskip("hbrl._core")


def _run(cfg: EnvConfig, python_step: bool, seed: int, actions: np.ndarray,
         episodes: int = 1) -> list[Any]:
    """Everything an env reports over ``episodes`` episodes (actions cycled), as plain values."""
    env = MultiUAVEnv(cfg)
    env._python_step = python_step
    assert (env._core_step is not None) == (cfg.backend == "rust")
    out: list[Any] = []
    i = 0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        out.append(obs.tobytes())
        done = False
        while not done:
            obs, r, done, _, info = env.step(actions[i % len(actions)])
            i += 1
            terms = env.agent_reward_terms()
            out.append((obs.tobytes(), r, sorted(info.items()), env.positions.tobytes(),
                        [fp.tobytes() for fp in env.footprints],
                        sorted((k, v.tobytes()) for k, v in terms.items()),
                        env._visited_count.tobytes(), env._seen.tobytes()))
        out.append([v.tobytes() for v in env.belief.get_state().values()])
    return out


def _assert_same(a: list[Any], b: list[Any]) -> None:
    assert len(a) == len(b)
    for t, (x, y) in enumerate(zip(a, b, strict=True)):
        assert x == y, f"first difference at record {t}"


def _actions(n: int, steps: int, seed: int = 0, pull: float = 0.0) -> np.ndarray:
    """Random actions in [-1.2, 1.2]; ``pull`` > 0 adds a drift of the agents towards x = Lx / 2
    (the first half of the fleet right, the rest left), so that their footprints meet."""
    a = np.random.default_rng(seed).uniform(-1.2, 1.2, (steps, n, 2))
    a[:, :, 0] += pull * np.where(np.arange(n) < n / 2, 1.0, -1.0)
    return a.reshape(steps, 2 * n).astype(np.float32)


@pytest.mark.parametrize("preset", ["small", "paper"])
@pytest.mark.parametrize("penalty", ["variance", "fixed", "none"])
@pytest.mark.parametrize("likelihood", ["cumulative", "instant"])
def test_one_call_step_equals_the_numpy_path(preset: str, penalty: str, likelihood: str) -> None:
    cfg = EnvConfig.preset(preset, overlap_penalty=penalty, likelihood=likelihood,
                           overlap="high")  # the strips overlap, so m_c >= 2 happens
    acts = _actions(cfg.N, 60, pull=0.6)
    episodes = 2 if preset == "small" else 1
    core = _run(cfg, False, 5, acts, episodes)
    ref = _run(cfg, True, 5, acts, episodes)
    _assert_same(core, ref)
    overlaps = [dict(rec[2])["overlap_cells"] for rec in core if isinstance(rec, tuple)]
    assert max(overlaps) > 0  # the overlap terms were exercised


def test_overlapping_agents_and_extreme_actions() -> None:
    """Agents pushed together (many shared cells), actions beyond the box and +-inf."""
    cfg = EnvConfig.preset("small", overlap="high", T=30)
    acts = np.zeros((30, 2 * cfg.N), np.float32)
    acts[:, 0], acts[:, 2] = 1.0, -1.0  # towards each other
    acts[::3, 1] = np.inf
    acts[1::3, 3] = -np.inf
    acts[2::3] *= 7.0
    core, ref = _run(cfg, False, 2, acts), _run(cfg, True, 2, acts)
    _assert_same(core, ref)
    assert max(dict(rec[2])["overlap_cells"] for rec in core[1:-1]) > 0


def test_bad_actions_raise_the_same_error() -> None:
    for python_step in (False, True):
        env = MultiUAVEnv(EnvConfig.preset("small"))
        env._python_step = python_step
        env.reset(seed=0)
        before = env.positions.copy()
        with pytest.raises(ValueError, match=r"^action: must be finite$"):
            env.step(np.array([0.0, np.nan, 0.0, 0.0], np.float32))
        with pytest.raises(ValueError):
            env.step(np.zeros(3, np.float32))
        np.testing.assert_array_equal(env.positions, before)


def test_numpy_backend_keeps_the_reference_path() -> None:
    env = MultiUAVEnv(EnvConfig.preset("small", backend="numpy"))
    assert env._core_step is None
    env.reset(seed=0)
    _, r, _, _, info = env.step(np.zeros(4, np.float32))
    assert np.isfinite(r) and info["service"] >= 0


def test_thread_count_does_not_change_the_step() -> None:
    """A grid above the core's parallel threshold (200 x 200 cells), 1 thread vs 2."""
    cfg = EnvConfig.preset("paper", delta=10.0, T=6, r_c=150.0)
    acts = _actions(cfg.N, 6, seed=3)
    n0 = _core.num_threads()
    try:
        _core.set_num_threads(1)
        one = _run(cfg, False, 1, acts)
        _core.set_num_threads(2)
        two = _run(cfg, False, 1, acts)
    finally:
        _core.set_num_threads(n0)
    _assert_same(one, two)
    _assert_same(one, _run(cfg, True, 1, acts))


@st.composite
def _configs(draw: st.DrawFn) -> tuple[EnvConfig, np.ndarray, int]:
    n = draw(st.integers(1, 3))
    lx = draw(st.sampled_from([200.0, 300.0, 400.0]))
    delta = draw(st.sampled_from([10.0, 20.0, 25.0]))
    cfg = EnvConfig.preset(
        "small", N=n, Lx=lx, Ly=draw(st.sampled_from([200.0, 400.0])), delta=delta,
        T=draw(st.integers(1, 8)), r_c=draw(st.floats(delta, 120.0)),
        d_max=draw(st.floats(0.0, 80.0)), overlap=draw(st.sampled_from(["none", "partial", "high"])),
        overlap_penalty=draw(st.sampled_from(["variance", "fixed", "none"])),
        likelihood=draw(st.sampled_from(["cumulative", "instant"])),
        init=draw(st.sampled_from(["center", "random"])),
        gamma_v=draw(st.sampled_from([0.0, 0.002, 0.3])),
        sigma2_min=draw(st.sampled_from([0.01, 0.2])),
        delta_t=draw(st.sampled_from([0.0, 0.01, 2.0])))
    acts = draw(st.lists(st.lists(st.floats(-3.0, 3.0, width=32), min_size=2 * n,
                                  max_size=2 * n), min_size=1, max_size=8))
    return cfg, np.array(acts, np.float32), draw(st.integers(0, 2**31))


@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(_configs())
def test_property_random_configs(case: tuple[EnvConfig, np.ndarray, int]) -> None:
    cfg, acts, seed = case
    core, ref = _run(cfg, False, seed, acts), _run(cfg, True, seed, acts)
    _assert_same(core, ref)
    env = MultiUAVEnv(cfg)
    env.reset(seed=seed)
    for a in acts[: cfg.T]:
        obs, r, _, _, info = env.step(a)
        assert np.isfinite(r) and np.isfinite(obs).all()
        assert all(np.isfinite(v) for v in info.values())
        assert info["service"] >= 0 and info["overlap"] >= 0 and info["travel"] >= 0
        assert 0.0 <= info["coverage"] <= 1.0
        var = env.belief.var[env.grid.mask]
        assert (var >= cfg.sigma2_min).all() and (var <= cfg.sigma2_max).all()
        lo, hi = env._lo, env._hi
        assert ((env.positions >= lo) & (env.positions <= hi)).all()
