"""The check of an optimizer state read back from a checkpoint: Adam's first moment is bounded
by its second (`hbrl.storage.checkpoint_checks._adam_moments`), for every state Adam can make
and for no state beyond it."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st

from hbrl.errors import FileCheckError
from hbrl.storage.checkpoint_checks import _adam_moments

GRADS = st.lists(st.lists(st.floats(-1e6, 1e6, allow_nan=False, width=32), min_size=3,
                          max_size=3), min_size=1, max_size=60)
BETAS = st.sampled_from([(0.9, 0.999), (0.5, 0.9), (0.0, 0.99), (0.95, 0.9999)])


def _adam_after(grads: list[list[float]], betas: tuple[float, float]) -> th.optim.Optimizer:
    w = th.nn.Parameter(th.zeros(3))
    opt = th.optim.Adam([w], lr=1e-3, betas=betas)
    for g in grads:
        w.grad = th.tensor(g, dtype=th.float32)
        opt.step()
    return opt


@settings(max_examples=200, deadline=None)
@given(grads=GRADS, betas=BETAS)
def test_every_state_adam_makes_passes(grads: list[list[float]],
                                       betas: tuple[float, float]) -> None:
    opt = _adam_after(grads, betas)
    group = opt.param_groups[0]
    _adam_moments(Path("ck.pt"), "optimizer", group, opt.state[group["params"][0]])


def test_the_bound_is_reached_by_a_worst_case_gradient_sequence() -> None:
    """Gradients g_k proportional to (b1^2 / b2)^k backwards in time make Cauchy-Schwarz an
    equality: the ratio |m| / sqrt(v) approaches the bound, 7.27 for SB3's betas."""
    b1, b2 = 0.9, 0.999
    n = 400
    grads = [[(b1 / b2) ** (n - 1 - t)] * 3 for t in range(n)]  # newest gradient last
    opt = _adam_after(grads, (b1, b2))
    state = opt.state[opt.param_groups[0]["params"][0]]
    ratio = float(state["exp_avg"][0] / state["exp_avg_sq"][0].sqrt())
    bound = (1 - b1) / math.sqrt((1 - b2) * (1 - b1 * b1 / b2))
    assert bound == pytest.approx(7.27, abs=0.01)
    assert 0.9 * bound < ratio <= bound * (1 + 1e-3)


@pytest.mark.parametrize("scale", [10.0, 1e6])
def test_a_first_moment_beyond_the_bound_is_refused(scale: float) -> None:
    opt = _adam_after([[1.0, -2.0, 0.5]] * 5, (0.9, 0.999))
    group = opt.param_groups[0]
    state = opt.state[group["params"][0]]
    state["exp_avg"] = state["exp_avg"] * scale
    with pytest.raises(FileCheckError, match=r"ck\.pt: optimizer: exp_avg beyond what Adam"):
        _adam_moments(Path("ck.pt"), "optimizer", group, state)


@pytest.mark.parametrize("dtype", [th.int64, th.float64, th.float16])
def test_a_moment_of_another_dtype_is_refused_before_torch_casts_it(dtype: th.dtype) -> None:
    import copy

    from hbrl.storage.checkpoint_checks import _load_optimizer

    opt = _adam_after([[1.0, -2.0, 0.5]], (0.9, 0.999))
    good = opt.state_dict()
    bad = copy.deepcopy(good)
    bad["state"][0]["exp_avg_sq"] = bad["state"][0]["exp_avg_sq"].to(dtype)
    with pytest.raises(FileCheckError, match=rf"opt\.state\.0\.exp_avg_sq: dtype {dtype}"):
        _load_optimizer(Path("ck.pt"), "opt", opt, bad)
    _load_optimizer(Path("ck.pt"), "opt", opt, copy.deepcopy(good))  # its own state loads
