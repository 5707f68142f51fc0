"""The LGCP belief: Rust core against the NumPy reference, the paper's equations, invariants."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hbrl.config import ConfigError, EnvConfig
from hbrl.model.belief import U_BOUND, BeliefParams, LGCPBelief, precision_matrix

PAPER = dict(tau=1.0, beta=0.2, n_newton=3, n_pcg=8, gamma_v=0.002, sigma2_min=0.01,
             sigma2_max=1.0)


def random_mask(rng: np.random.Generator, shape: tuple[int, int], p: float = 0.8) -> np.ndarray:
    mask = rng.random(shape) < p
    mask[0, 0] = True
    return mask


def random_step(rng: np.random.Generator, mask: np.ndarray, cover: float = 0.3):
    e = rng.random(mask.shape) < cover
    y = np.where(e, rng.binomial(100, 0.05 * rng.random(mask.shape)), 0).astype(float)
    return y, e


#: The seed of each case of `test_rust_matches_numpy_over_100_steps`: fixed, so every run
#: draws the same masks and counts (Python's hash() of a string changes from run to run).
EQUIVALENCE_SEEDS = {("cumulative", (12, 17)): 1217, ("cumulative", (30, 30)): 3030,
                     ("instant", (12, 17)): 51217, ("instant", (30, 30)): 53030}


@pytest.mark.parametrize("likelihood", ["cumulative", "instant"])
@pytest.mark.parametrize("shape", [(12, 17), (30, 30)])
def test_rust_matches_numpy_over_100_steps(likelihood: str, shape: tuple[int, int]) -> None:
    seed = EQUIVALENCE_SEEDS[(likelihood, shape)]
    rng = np.random.default_rng(seed)
    mask = random_mask(rng, shape)
    rs = LGCPBelief(mask, **PAPER, backend="rust", likelihood=likelihood)
    ref = LGCPBelief(mask, **PAPER, backend="numpy", likelihood=likelihood)
    for t in range(100):
        y, e = random_step(rng, mask)
        a_pred, a_post = rs.step(y, e)
        b_pred, b_post = ref.step(y, e)
        where = f"seed {seed}, step {t}"
        np.testing.assert_allclose(a_pred, b_pred, rtol=1e-10, atol=1e-12, err_msg=where)
        np.testing.assert_allclose(a_post, b_post, rtol=1e-10, atol=1e-12, err_msg=where)
    where = f"seed {seed}, after 100 steps"
    np.testing.assert_allclose(rs.u, ref.u, rtol=1e-10, atol=1e-10, err_msg=where)
    np.testing.assert_allclose(rs.var, ref.var, rtol=1e-10, atol=1e-12, err_msg=where)
    np.testing.assert_array_equal(rs.visits, ref.visits, err_msg=where)
    np.testing.assert_array_equal(rs.staleness, ref.staleness, err_msg=where)
    np.testing.assert_allclose(rs.counts, ref.counts, rtol=0, atol=0, err_msg=where)
    np.testing.assert_allclose(rs.exposure, ref.exposure, rtol=0, atol=0, err_msg=where)
    np.testing.assert_allclose(rs.summary(), ref.summary(), rtol=1e-10, err_msg=where)
    assert np.abs(rs.u).max() > 0.1, where  # the test moved the belief


@pytest.mark.parametrize("solver", ["cholesky", "pcg_tol"])
def test_exact_and_tolerance_solvers_match_numpy(solver: str) -> None:
    seed = 3
    rng = np.random.default_rng(seed)
    mask = random_mask(rng, (15, 11))
    rs = LGCPBelief(mask, **PAPER, backend="rust", solver=solver)
    ref = LGCPBelief(mask, **PAPER, backend="numpy", solver=solver)
    for _ in range(30):
        y, e = random_step(rng, mask)
        rs.step(y, e)
        ref.step(y, e)
    np.testing.assert_allclose(rs.u, ref.u, rtol=1e-8, atol=1e-9, err_msg=f"seed {seed}")
    np.testing.assert_allclose(rs.var, ref.var, rtol=1e-8, atol=1e-10, err_msg=f"seed {seed}")


def test_pcg_converges_to_cholesky_mode() -> None:
    """With many PCG iterations and Newton steps the mode equals the exact Newton solution."""
    seed = 4
    rng = np.random.default_rng(seed)
    mask = random_mask(rng, (10, 10))
    many = dict(PAPER, n_newton=20, n_pcg=200)
    a = LGCPBelief(mask, **many, backend="rust")
    b = LGCPBelief(mask, **many, backend="rust", solver="cholesky")
    for _ in range(5):
        y, e = random_step(rng, mask, cover=0.5)
        a.step(y, e)
        b.step(y, e)
    np.testing.assert_allclose(a.u, b.u, rtol=1e-9, atol=1e-9, err_msg=f"seed {seed}")


def test_single_cell_newton_solves_the_paper_equations() -> None:
    """One cell, Q = tau: the mode solves y - exp(u) - tau u = 0 (eq. gradient = 0) and the
    variance is 1 / (exp(u) + tau + 4 beta) (eq. variance_update)."""
    mask = np.ones((1, 1), bool)
    tau, beta = 1.0, 0.2
    b = LGCPBelief(mask, tau=tau, beta=beta, n_newton=50, n_pcg=5, gamma_v=0.002,
                   sigma2_min=0.01, sigma2_max=1.0, likelihood="instant")
    y = np.array([[7.0]])
    var_pred, var_post = b.step(y, np.ones((1, 1), bool))
    u = b.u[0, 0]
    assert abs(7.0 - np.exp(u) - tau * u) < 1e-10
    assert var_pred[0, 0] == pytest.approx(1.0)  # min(1 * 1.002, sigma2_max)
    assert var_post[0, 0] == pytest.approx(1.0 / (np.exp(u) + tau + 4 * beta))


def test_variance_predict_and_uncovered_cells() -> None:
    mask = np.ones((4, 4), bool)
    b = LGCPBelief(mask, **{**PAPER, "sigma2_max": 2.0}, backend="rust")
    e = np.zeros((4, 4), bool)
    e[0, 0] = True
    _, post = b.step(np.zeros((4, 4)), e)
    assert post[1, 1] == pytest.approx(2.0)  # min(2 * 1.002, 2)
    state = b.get_state()
    state["var"] = np.full((4, 4), 0.5)
    b.set_state(state)
    pred, post = b.step(np.zeros((4, 4)), np.zeros((4, 4), bool))
    np.testing.assert_allclose(pred, 0.5 * 1.002)  # eq. (variance_predict)
    np.testing.assert_allclose(post, pred)  # no observation: the prediction stays


def test_gamma_zero_switches_decay_off() -> None:
    mask = np.ones((5, 5), bool)
    b = LGCPBelief(mask, **{**PAPER, "gamma_v": 0.0})
    e = np.zeros((5, 5), bool)
    e[2, 2] = True
    b.step(np.ones((5, 5)) * e, e)
    v = b.var[2, 2]
    for _ in range(10):
        b.step(np.zeros((5, 5)), np.zeros((5, 5), bool))
    assert b.var[2, 2] == v


def test_visits_staleness_and_mask() -> None:
    mask = np.ones((3, 4), bool)
    mask[1, 1] = False
    b = LGCPBelief(mask)
    np.testing.assert_array_equal(b.staleness, mask.astype(float))  # 1 on G after a reset
    e = np.zeros((3, 4), bool)
    e[0, 0] = e[1, 1] = True  # (1, 1) is outside G: ignored
    b.step(np.zeros((3, 4)), e)
    assert b.visits[0, 0] == 1 and b.visits[1, 1] == 0
    assert b.staleness[0, 0] == 1 and b.staleness[0, 1] == 2 and b.staleness[1, 1] == 0
    assert b.u[1, 1] == 0 and b.var[1, 1] == 1.0
    b.reset()
    assert b.visits.sum() == 0 and np.all(b.u == 0)


def test_state_round_trip_is_exact() -> None:
    seed = 5
    rng = np.random.default_rng(seed)
    mask = random_mask(rng, (9, 9))
    a = LGCPBelief(mask)
    for _ in range(20):
        a.step(*random_step(rng, mask))
    state = a.get_state()
    b = LGCPBelief(mask)
    b.set_state(state)
    for k, v in state.items():
        np.testing.assert_array_equal(b.get_state()[k], v, err_msg=f"{k}, seed {seed}")
    y, e = random_step(rng, mask)
    np.testing.assert_array_equal(a.step(y, e)[1], b.step(y, e)[1], err_msg=f"seed {seed}")


def test_precision_matrix_structure() -> None:
    mask = np.array([[1, 1, 0], [1, 1, 1], [0, 0, 1]], bool)
    Q = precision_matrix(mask, tau=1.0, beta=0.2).toarray()
    np.testing.assert_allclose(Q, Q.T)
    np.testing.assert_allclose(Q.sum(axis=1), 1.0)  # rows sum to tau
    # cell (1,1) has neighbours (0,1), (1,0), (1,2) in G: degree 3
    np.testing.assert_allclose(Q[3, 3], 1.0 + 0.2 * 3)


@pytest.mark.parametrize("backend", ["rust", "numpy"])
def test_invalid_arguments_raise_value_error(backend: str) -> None:
    mask = np.ones((4, 4), bool)
    for kwargs, name in [({"tau": 0.0}, "tau"), ({"beta": -1.0}, "beta"),
                         ({"n_newton": 0}, "n_newton"), ({"n_pcg": 0}, "n_pcg"),
                         ({"sigma2_min": 2.0}, "sigma2_min"), ({"likelihood": "x"}, "likelihood"),
                         ({"gamma_v": float("nan")}, "gamma_v")]:
        with pytest.raises(ValueError, match=name):
            LGCPBelief(mask, backend=backend, **kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="backend"):
        LGCPBelief(mask, backend="gpu")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="mask"):
        LGCPBelief(np.zeros((4, 4), bool), backend=backend)
    b = LGCPBelief(mask, backend=backend)
    e = np.ones((4, 4), bool)
    with pytest.raises(ValueError, match="y"):
        b.step(np.full((4, 4), -1.0), e)
    with pytest.raises(ValueError, match="y"):
        b.step(np.full((4, 4), np.nan), e)
    with pytest.raises(ValueError, match="y"):
        b.step(np.zeros((3, 4)), e)
    with pytest.raises(ValueError, match="exposure"):
        b.step(np.zeros((4, 4)), np.ones((4, 5), bool))
    with pytest.raises(ValueError, match="var"):
        b.set_state({**b.get_state(), "var": np.full((4, 4), 5.0)})


def test_params_object_and_keywords_build_the_same_belief() -> None:
    seed = 11
    rng = np.random.default_rng(seed)
    mask = random_mask(rng, (9, 13))
    cfg = EnvConfig.preset("small", tau=2.0, beta=0.3, n_pcg=5, likelihood="instant")
    params = cfg.belief_params()
    assert params == BeliefParams(tau=2.0, beta=0.3, n_pcg=5, likelihood="instant")
    assert isinstance(params.tau, float) and isinstance(params.n_pcg, int)
    by_kw = LGCPBelief(mask, tau=2.0, beta=0.3, n_pcg=5, likelihood="instant")
    by_params = LGCPBelief(mask, params)
    ref = LGCPBelief(mask, params, backend="numpy")  # a keyword overrides the object's field
    assert ref.params == params.replace(backend="numpy") and ref.backend == "numpy"
    for _ in range(20):
        y, e = random_step(rng, mask)
        for b in (by_kw, by_params, ref):
            b.step(y, e)
    np.testing.assert_array_equal(by_kw.u, by_params.u, err_msg=f"seed {seed}")
    np.testing.assert_allclose(by_params.u, ref.u, rtol=1e-10, atol=1e-10, err_msg=f"seed {seed}")
    with pytest.raises(ValueError, match="params"):
        LGCPBelief(mask, {"tau": 1.0})  # type: ignore[arg-type]


def test_params_validation_names_the_field_in_python_and_in_the_core() -> None:
    with pytest.raises(ValueError, match=r"^n_pcg"):
        BeliefParams(n_pcg=0)
    with pytest.raises(ValueError, match=r"^solver"):
        BeliefParams(solver="lu")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^env\.sigma2_min"):
        EnvConfig.preset("paper", sigma2_min=2.0)
    from hbrl import _core

    class Raw:  # bypasses the dataclass: the core's BeliefParams::validate still refuses
        tau, beta, n_newton, n_pcg, gamma_v = -1.0, 0.2, 3, 8, 0.0
        sigma2_min, sigma2_max, likelihood, solver, pcg_tol, pcg_max_iter = (
            0.01, 1.0, "cumulative", "pcg", 1e-10, 1000)

    with pytest.raises(ValueError, match=r"^tau"):
        _core.Belief(np.ones((3, 3), bool), Raw())


@pytest.mark.parametrize("backend", ["rust", "numpy"])
def test_numerical_failure_raises_runtime_error(backend: str) -> None:
    mask = np.ones((4, 4), bool)
    b = LGCPBelief(mask, backend=backend)
    state = {**b.get_state(), "u": np.full((4, 4), U_BOUND), "counts": np.full((4, 4), 1e308)}
    b.set_state(state)
    with pytest.raises(RuntimeError, match="log_posterior"):
        b.log_posterior(np.zeros((4, 4)), np.zeros((4, 4), bool))


def test_non_contiguous_inputs_are_copied() -> None:
    mask = np.ones((6, 6), bool)
    a, b = LGCPBelief(mask), LGCPBelief(mask)
    y = np.arange(72, dtype=float).reshape(6, 12)[:, ::2] % 5
    e = (np.arange(72).reshape(12, 6)[::2] % 3 == 0)
    a.step(y, e)
    b.step(np.ascontiguousarray(y), np.ascontiguousarray(e))
    np.testing.assert_array_equal(a.u, b.u)


masks = st.tuples(st.integers(1, 12), st.integers(1, 12), st.integers(0, 2**32 - 1)).map(
    lambda t: random_mask(np.random.default_rng(t[2]), (t[0], t[1]), 0.7))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mask=masks, seed=st.integers(0, 2**32 - 1),
       scale=st.sampled_from([0.0, 1.0, 1e3, 1e6]),
       tau=st.sampled_from([1e-6, 1.0, 1e6]), beta=st.sampled_from([0.0, 1e-6, 0.2, 1e6]),
       cover=st.sampled_from([0.0, 0.3, 1.0]),
       likelihood=st.sampled_from(["cumulative", "instant"]))
def test_invariants_hold_for_extreme_inputs(mask, seed, scale, tau, beta, cover, likelihood):
    rng = np.random.default_rng(seed)
    b = LGCPBelief(mask, tau=tau, beta=beta, likelihood=likelihood)
    for _ in range(8):
        e = rng.random(mask.shape) < cover
        y = np.floor(rng.random(mask.shape) * scale) * e
        pred, post = b.step(y, e)
        for arr in (pred, post, b.u, b.var):
            assert np.isfinite(arr).all()
        on = mask
        assert (b.var[on] >= 0.01).all() and (b.var[on] <= 1.0).all()
        assert (pred[on] >= 0.01).all() and (pred[on] <= 1.0).all()
        assert (np.abs(b.u) <= U_BOUND).all()
