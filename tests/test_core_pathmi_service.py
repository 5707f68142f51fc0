"""Service-aware PathMI (`pathmi_service`): the core against the NumPy reference and a brute-force
loop, PathMI bit for bit at weight 0, the hover candidate, the planner in the env."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hbrl import _core
from hbrl.config import Config, ConfigError, EnvConfig
from hbrl.envs.env import MultiUAVEnv
from hbrl.model.belief import U_BOUND
from hbrl.planners import (
    DIRECTIONS,
    HOVER,
    PathMIService,
    make_planner,
    pathmi_actions,
    pathmi_scores,
    pathmi_service_scores,
)
from hbrl.planners.pathmi import PathMIParams, ServiceTerms
from hbrl.reference.pathmi import pathmi_service_scores_reference
from hbrl.training.explore import planner_policy, run_episode

SVC = dict(w1=5.0, n_s=100.0, pi_req=0.05)


def random_fields(seed: int, gy: int = 13, gx: int = 16, u_scale: float = 2.0):
    rng = np.random.default_rng(seed)
    mask = rng.random((gy, gx)) < 0.85
    var = rng.uniform(0.0, 1.0, (gy, gx))
    visits = rng.integers(0, 5, (gy, gx)).astype(float)
    stale = rng.integers(0, 60, (gy, gx)).astype(float)
    u = rng.normal(0.0, u_scale, (gy, gx))
    return rng, mask, var, visits, stale, u


def brute_force_service(u, var, mask, positions, bounds, delta, r_c, d_max, L, hover):
    """Sum over waypoints l = 1..L of sum over the footprint's cells of exp(u + var/2), loops."""
    gy, gx = mask.shape
    dirs = list(DIRECTIONS) + ([HOVER] if hover else [])
    out = np.zeros((len(positions), len(dirs)))
    for i, ((px, py), (x0, x1, y0, y1)) in enumerate(zip(positions, bounds, strict=True)):
        for k, (dx, dy) in enumerate(dirs):
            for l in range(1, L + 1):
                wx = min(max(px + l * d_max * dx, x0), x1)
                wy = min(max(py + l * d_max * dy, y0), y1)
                for iy in range(gy):
                    for ix in range(gx):
                        cx, cy = (ix + 0.5) * delta, (iy + 0.5) * delta
                        if mask[iy, ix] and (cx - wx) ** 2 + (cy - wy) ** 2 <= r_c * r_c:
                            e = min(max(u[iy, ix] + var[iy, ix] / 2, -U_BOUND), U_BOUND)
                            out[i, k] += np.exp(e)
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3), L=st.integers(1, 5),
       r_cells=st.floats(1.0, 4.0), weight=st.sampled_from([0.0, 1e-3, 0.5, 1.0, 30.0]),
       hover=st.booleans(), u_scale=st.sampled_from([0.5, 3.0, 25.0]))
def test_core_matches_numpy_reference(seed, n, L, r_cells, weight, hover, u_scale) -> None:
    rng, mask, var, visits, stale, u = random_fields(seed, u_scale=u_scale)
    delta = 10.0
    gy, gx = mask.shape
    pos = rng.uniform([0, 0], [gx * delta, gy * delta], (n, 2))
    bounds = np.tile([0.0, gx * delta, 0.0, gy * delta], (n, 1))
    bounds[:, 1] = rng.uniform(pos[:, 0], gx * delta)
    pos[:, 0] = np.minimum(pos[:, 0], bounds[:, 1])
    kw = dict(delta=delta, r_c=r_cells * delta, d_max=12.0, L=L, omega_s=0.3, s_max=40.0,
              service_weight=weight, hover=hover, **SVC)
    got = pathmi_service_scores(var, visits, stale, u, mask, pos, bounds, **kw)
    ref = pathmi_service_scores(var, visits, stale, u, mask, pos, bounds, backend="numpy", **kw)
    assert got.shape == (n, 9 if hover else 8)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=0)
    # the service term against plain loops
    pm = pathmi_service_scores_reference(var, visits, stale, u, mask, pos, bounds,
                                         **{**kw, "service_weight": 0.0})
    svc = brute_force_service(u, var, mask, pos, bounds, delta, r_cells * delta, 12.0, L, hover)
    coef = weight * SVC["w1"] * SVC["n_s"] * SVC["pi_req"]
    np.testing.assert_allclose(got, pm + coef * svc, rtol=1e-10, atol=0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3), L=st.integers(1, 5),
       levels=st.sampled_from([0, 2, 50]), d_cells=st.sampled_from([0.0, 0.7, 1.0, 2.5]))
def test_weight_zero_without_hover_is_pathmi_bit_for_bit(seed, n, L, levels, d_cells) -> None:
    rng, mask, var, visits, stale, u = random_fields(seed)
    var = np.round(var * levels) / levels if levels else np.zeros_like(var)
    delta = 10.0
    gy, gx = mask.shape
    pos = rng.uniform([0, 0], [gx * delta, gy * delta], (n, 2))
    bounds = np.tile([0.0, gx * delta, 0.0, gy * delta], (n, 1))
    base = dict(delta=delta, r_c=25.0, d_max=d_cells * delta, L=L, omega_s=0.2, s_max=30.0)
    for backend in ("rust", "numpy"):
        want = pathmi_scores(var, visits, stale, mask, pos, bounds, backend=backend, **base)
        got = pathmi_service_scores(var, visits, stale, u, mask, pos, bounds, backend=backend,
                                    service_weight=0.0, hover=False, **SVC, **base)
        np.testing.assert_array_equal(got, want)
        hov = pathmi_service_scores(var, visits, stale, u, mask, pos, bounds, backend=backend,
                                    service_weight=0.0, hover=True, **SVC, **base)
        np.testing.assert_array_equal(hov[:, :8], want)  # the hover column only adds a column
    args = (var, visits, stale, mask, pos, bounds)
    plain = PathMIParams(delta, 25.0, d_cells * delta, L, 0.2, 30.0)
    zero = PathMIParams(delta, 25.0, d_cells * delta, L, 0.2, 30.0, ServiceTerms(0.0, **SVC,
                                                                                  hover=False))
    acts = _core.pathmi(*args, plain, actions=True)
    sacts = _core.pathmi(*args, zero, u, actions=True)
    np.testing.assert_array_equal(sacts, acts)
    svc = PathMIParams(delta, 25.0, d_cells * delta, L, 0.2, 30.0, ServiceTerms(0.7, **SVC))
    scores = _core.pathmi(*args, svc, u)
    sacts = _core.pathmi(*args, svc, u, actions=True)
    np.testing.assert_array_equal(sacts, pathmi_actions(scores, pos, bounds, d_cells * delta))


def test_hover_is_chosen_on_the_demand_peak() -> None:
    gy, gx, delta = 30, 30, 10.0
    cx, cy = np.meshgrid((np.arange(gx) + 0.5) * delta, (np.arange(gy) + 0.5) * delta)
    peak = np.array([155.0, 145.0])
    u = 3.0 - ((cx - peak[0]) ** 2 + (cy - peak[1]) ** 2) / (2 * 30.0**2)  # sharp hotspot
    var = np.full((gy, gx), 0.05)
    visits, stale, mask = np.zeros((gy, gx)), np.ones((gy, gx)), np.ones((gy, gx), bool)
    pos, bounds = peak[None, :], np.array([[0.0, 300.0, 0.0, 300.0]])
    kw = dict(delta=delta, r_c=40.0, d_max=15.0, L=4, omega_s=0.1, s_max=200.0, **SVC)
    s = pathmi_service_scores(var, visits, stale, u, mask, pos, bounds, service_weight=1.0,
                              hover=True, **kw)
    assert s.argmax() == 8  # the ninth candidate
    params = PathMIParams(delta, 40.0, 15.0, 4, 0.1, 200.0, ServiceTerms(1.0, **SVC))
    np.testing.assert_array_equal(
        _core.pathmi(var, visits, stale, mask, pos, bounds, params, u, actions=True),
        [[0.0, 0.0]])
    # without service, the same agent leaves the (well-known) peak
    s0 = pathmi_service_scores(var, visits, stale, u, mask, pos, bounds, service_weight=0.0,
                               hover=True, **kw)
    assert s0.argmax() != 8
    # off the peak, the service-aware planner heads towards it (+x)
    s1 = pathmi_service_scores(var, visits, stale, u, mask, pos - [60.0, 0.0], bounds,
                               service_weight=1.0, hover=True, **kw)
    assert s1.argmax() == 0


def test_bad_service_arguments_name_the_field() -> None:
    _, mask, var, visits, stale, u = random_fields(1)
    pos, bounds = np.array([[50.0, 50.0]]), np.array([[0.0, 160.0, 0.0, 130.0]])
    kw = dict(delta=10.0, r_c=25.0, d_max=10.0, L=3, omega_s=0.1, s_max=50.0, **SVC)
    for field, value in (("service_weight", -1.0), ("pi_req", np.nan), ("w1", np.inf)):
        with pytest.raises(ValueError, match=field):
            pathmi_service_scores(var, visits, stale, u, mask, pos, bounds,
                                  **{**kw, "service_weight": 1.0, field: value})
    bad_u = u.copy()
    bad_u[tuple(np.argwhere(mask)[0])] = np.nan
    with pytest.raises(ValueError, match="u"):
        pathmi_service_scores(var, visits, stale, bad_u, mask, pos, bounds, service_weight=1.0,
                              **kw)
    params = PathMIParams(10.0, 25.0, 10.0, 3, 0.1, 50.0, ServiceTerms(1.0, **SVC))
    with pytest.raises(ValueError, match=r"^u"):  # the core checks the cells its paths read
        _core.pathmi(var, visits, stale, mask, pos, bounds, params, np.full_like(u, np.nan))
    with pytest.raises(ValueError, match=r"^u"):  # and needs u at all
        _core.pathmi(var, visits, stale, mask, pos, bounds, params)
    with pytest.raises(ValueError, match="L"):
        PathMIParams(10.0, 25.0, 10.0, 0, 0.1, 50.0)
    with pytest.raises(ValueError, match="service_weight"):
        PathMIService(service_weight=-0.5)


@pytest.mark.parametrize("backend", ["rust", "numpy"])
def test_planner_with_weight_zero_flies_as_pathmi(backend: str) -> None:
    cfg = EnvConfig.preset("small", backend=backend)
    paths = []
    for planner in (make_planner("pathmi"),
                    make_planner("pathmi_service", service_weight=0.0, hover=False)):
        env = MultiUAVEnv(cfg)
        res = run_episode(env, planner_policy(planner), episode=1, phase="explore", seed=4,
                          record=True, on_reset=planner.reset)
        paths.append(res.positions)
    np.testing.assert_array_equal(paths[0], paths[1])


def test_service_aware_planner_earns_more_service_than_pathmi() -> None:
    cfg = EnvConfig.preset("small")
    service = {"pathmi": 0.0, "pathmi_service": 0.0}
    for seed in (0, 1, 2):
        for name in service:
            env = MultiUAVEnv(cfg)
            planner = make_planner(name, seed=seed)
            res = run_episode(env, planner_policy(planner), episode=1, phase="explore",
                              seed=seed, on_reset=planner.reset)
            service[name] += res.metrics["service"]
    assert service["pathmi_service"] > service["pathmi"]


def test_config_fields_reach_the_planner() -> None:
    cfg = Config.preset("small").override(
        {"explore": {"planner": "pathmi_service", "service_weight": 2.5, "hover": False}})
    plan = make_planner(cfg.explore.planner, config=cfg.explore, seed=0)
    assert isinstance(plan, PathMIService)
    assert (plan.service_weight, plan.hover) == (2.5, False)
    with pytest.raises(ConfigError, match=r"explore\.service_weight"):
        Config.preset("small").override({"explore": {"service_weight": -1.0}})
    with pytest.raises(ConfigError, match=r"explore\.hover"):
        Config.preset("small").override({"explore": {"hover": "yes"}})
