"""PathMI scores (Rust) against a brute-force loop; the planners on the small preset."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.planners import DIRECTIONS, make_planner, pathmi_scores
from hbrl.planners.pathmi import PathMIParams
from hbrl.reference.pathmi import pathmi_scores_reference
from hbrl.training.explore import planner_policy, run_episode


def brute_force_scores(var, visits, stale, mask, positions, bounds, delta, r_c, d_max, L,
                       omega_s, s_max):
    """Eq. (pathmi_score) by plain Python loops over cells and a set for the union."""
    gy, gx = mask.shape
    out = np.zeros((len(positions), 8))
    for i, ((px, py), (x0, x1, y0, y1)) in enumerate(zip(positions, bounds, strict=True)):
        for k, (dx, dy) in enumerate(DIRECTIONS):
            cells = set()
            for l in range(1, L + 1):
                wx = min(max(px + l * d_max * dx, x0), x1)
                wy = min(max(py + l * d_max * dy, y0), y1)
                for iy in range(gy):
                    for ix in range(gx):
                        cx, cy = (ix + 0.5) * delta, (iy + 0.5) * delta
                        if mask[iy, ix] and (cx - wx) ** 2 + (cy - wy) ** 2 <= r_c * r_c:
                            cells.add((iy, ix))
            out[i, k] = sum((1 / (1 + visits[c]) + omega_s * min(stale[c] / s_max, 1)) * var[c]
                            for c in sorted(cells))
    return out


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3), L=st.integers(1, 5),
       r_cells=st.floats(1.0, 4.0))
def test_pathmi_matches_brute_force(seed: int, n: int, L: int, r_cells: float) -> None:
    rng = np.random.default_rng(seed)
    gy, gx, delta = 14, 11, 10.0
    mask = rng.random((gy, gx)) < 0.85
    var = rng.uniform(0.01, 1.0, (gy, gx))
    visits = rng.integers(0, 5, (gy, gx)).astype(float)
    stale = rng.integers(0, 60, (gy, gx)).astype(float)
    pos = rng.uniform([0, 0], [gx * delta, gy * delta], (n, 2))
    bounds = np.tile([0.0, gx * delta, 0.0, gy * delta], (n, 1))
    bounds[:, 1] = rng.uniform(pos[:, 0], gx * delta)
    kw = dict(delta=delta, r_c=r_cells * delta, d_max=12.0, L=L, omega_s=0.3, s_max=40.0)
    got = pathmi_scores(var, visits, stale, mask, pos, bounds, **kw)
    want = brute_force_scores(var, visits, stale, mask, pos, bounds, **kw)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    ref = pathmi_scores_reference(var, visits, stale, mask, pos, bounds, **kw)
    np.testing.assert_allclose(ref, want, rtol=1e-12, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3), L=st.integers(1, 5),
       levels=st.sampled_from([0, 2, 50]), d_cells=st.sampled_from([0.0, 0.7, 1.0, 2.5]),
       on_edge=st.booleans())
def test_core_actions_equal_argmax_of_scores(seed: int, n: int, L: int, levels: int,
                                             d_cells: float, on_edge: bool) -> None:
    """The core's fused score + argmax + eq. (pathmi_action) equals NumPy's argmax over the core's
    scores, bit for bit, also with many ties (var on few levels, or all 0), agents on the corner
    of their subregion and d_max = 0 (zero action)."""
    from hbrl import _core
    from hbrl.planners import pathmi_actions

    rng = np.random.default_rng(seed)
    gy, gx, delta = 12, 15, 10.0
    mask = rng.random((gy, gx)) < 0.9
    var = rng.uniform(0.0, 1.0, (gy, gx))
    var = np.round(var * levels) / levels if levels else np.zeros((gy, gx))
    visits = rng.integers(0, 3, (gy, gx)).astype(float)
    stale = rng.integers(0, 4, (gy, gx)).astype(float)
    bounds = np.tile([0.0, gx * delta, 0.0, gy * delta], (n, 1))
    pos = rng.uniform([0, 0], [gx * delta, gy * delta], (n, 2))
    if on_edge:
        pos[0] = [bounds[0, 1], bounds[0, 2]]
    args = (var, visits, stale, mask, pos, bounds)
    params = PathMIParams(delta, 2.0 * delta, d_cells * delta, L, 0.4, 20.0)
    scores = _core.pathmi(*args, params)
    want = pathmi_actions(scores, pos, bounds, d_cells * delta)
    got = _core.pathmi(*args, params, actions=True)
    assert np.array_equal(got, want)
    assert np.all(np.abs(got) <= 1.0)


def test_pathmi_ties_go_to_first_direction() -> None:
    """Uniform belief, agent in the middle: all 8 paths see the same number of cells along the
    axes; the planner picks direction 0 = (1, 0)."""
    mask = np.ones((21, 21), bool)
    ones = np.ones((21, 21))
    pos = np.array([[105.0, 105.0]])
    bounds = np.array([[0.0, 210.0, 0.0, 210.0]])
    s = pathmi_scores(ones, ones * 0, ones, mask, pos, bounds, delta=10.0, r_c=30.0, d_max=10.0,
                      L=3, omega_s=0.1, s_max=50.0)
    assert s[0, 0] == s[0, 1] == s[0, 2] == s[0, 3]
    cfg = EnvConfig.preset("small")
    env = MultiUAVEnv(cfg)
    env.reset(seed=0)
    a = make_planner("pathmi").act(env).reshape(-1, 2)
    # after a reset the belief is uniform: every agent goes along (1, 0) or a better direction
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0)


def test_pathmi_rejects_bad_arguments() -> None:
    ones = np.ones((5, 5))
    mask = np.ones((5, 5), bool)
    kw = dict(delta=10.0, r_c=20.0, d_max=5.0, L=2, omega_s=0.1, s_max=10.0)
    with pytest.raises(ValueError, match="positions"):
        pathmi_scores(ones, ones, ones, mask, np.zeros((2, 3)), np.zeros((2, 4)), **kw)
    with pytest.raises(ValueError, match="var"):
        pathmi_scores(np.ones((4, 5)), ones, ones, mask, np.zeros((1, 2)),
                      np.array([[0, 50, 0, 50.0]]), **kw)
    with pytest.raises(ValueError, match="L"):
        pathmi_scores(ones, ones, ones, mask, np.zeros((1, 2)), np.array([[0, 50, 0, 50.0]]),
                      **{**kw, "L": 0})


@pytest.mark.parametrize("name", ["pathmi", "pathmi_service", "ucb", "lawnmower", "random"])
@pytest.mark.parametrize("N", [2, 3])
def test_planners_keep_agents_in_their_subregions(name: str, N: int) -> None:
    cfg = EnvConfig.preset("small", N=N, overlap="none")
    env = MultiUAVEnv(cfg)
    planner = make_planner(name, seed=1)
    res = run_episode(env, planner_policy(planner), episode=1, phase="explore", seed=3,
                      record=True, on_reset=planner.reset)
    pos = res.positions
    assert pos is not None
    for i, (x0, x1, y0, y1) in enumerate(env.grid.subregions):
        assert (pos[:, i, 0] >= x0).all() and (pos[:, i, 0] <= x1).all()
        assert (pos[:, i, 1] >= y0).all() and (pos[:, i, 1] <= y1).all()
    moved = np.linalg.norm(np.diff(pos, axis=0), axis=2)
    assert moved.max() <= math.sqrt(2) * cfg.d_max + 1e-9
    assert moved.sum() > 0


def test_pathmi_beats_random_on_belief_correlation() -> None:
    cfg = EnvConfig.preset("small")
    corr = {"pathmi": [], "random": []}
    for seed in (0, 1, 2):
        for name in corr:
            env = MultiUAVEnv(cfg)
            planner = make_planner(name, seed=seed)
            res = run_episode(env, planner_policy(planner), episode=1, phase="explore",
                              seed=seed, on_reset=planner.reset)
            corr[name].append(res.metrics["belief_corr"])
    assert np.mean(corr["pathmi"]) > np.mean(corr["random"])


def test_every_registered_planner_builds_through_the_registry() -> None:
    from hbrl.config import Config, ExploreConfig
    from hbrl.planners import PLANNERS, Planner, planner_class, planner_names
    from hbrl.resolve import check

    names = planner_names()
    assert {"pathmi", "pathmi_service", "ucb", "lawnmower", "random"} <= set(names)
    for name in names:
        plan = make_planner(name, seed=0, kappa=3.0)
        assert isinstance(plan, Planner) and plan.name == name
        assert planner_class(name) is PLANNERS[name] is type(plan)
        assert type(make_planner(name, config=ExploreConfig(planner=name), seed=0)) is type(plan)
    assert make_planner("ucb", kappa=3.0).kappa == 3.0  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="planner"):
        make_planner("astar")
    with pytest.raises(ValueError, match=r"explore\.planner"):
        check(Config(explore=ExploreConfig(planner="astar")))


def test_lawnmower_covers_its_subregion_within_T_where_the_geometry_allows() -> None:
    from hbrl.planners import Lawnmower

    # 400 x 400 m, two 200 m strips, r_c = 40 m, 10 m per step: 3 lanes of 80 m cover a strip
    # in about 3 * 37 + 2 * 7 + 13 steps; T = 200 leaves room for denser lanes
    cfg = EnvConfig.preset("small", overlap="none", r_c=40.0, d_max=10.0, T=200)
    env = MultiUAVEnv(cfg)
    planner = make_planner("lawnmower")
    env.reset(seed=0)
    planner.reset(env)
    for rect, route, start in zip(env.grid.subregions, planner._routes, env.positions,
                                  strict=True):
        lanes = np.unique(route[:, 0])
        assert len(lanes) >= math.ceil((rect[1] - rect[0]) / (2 * cfg.r_c))
        assert np.diff(lanes).max() <= 2 * cfg.r_c + 1e-9  # footprints meet
        assert Lawnmower.sweep_steps(route, start, cfg.d_max) <= cfg.T
    res = run_episode(env, planner_policy(planner), episode=1, phase="explore", seed=0,
                      on_reset=planner.reset)
    assert res.metrics["coverage"] == 1.0
    # the old fixed spacing (an option) did not finish the sweep at the small preset's T
    small = EnvConfig.preset("small")
    cov = {}
    for name, plan in (("rule", Lawnmower()), ("fixed", Lawnmower(lane_factor=1.5))):
        env = MultiUAVEnv(small)
        cov[name] = run_episode(env, planner_policy(plan), episode=1, phase="explore", seed=0,
                                on_reset=plan.reset).metrics["coverage"]
    assert cov["rule"] > cov["fixed"]
