"""Typed stubs of ``hbrl._core``, the Rust core (crate ``hbrl-python`` over ``hbrl-core``).

Conventions: every grid array has shape ``(Gy, Gx)``, C order (row-major); float arrays are
``float64``, masks ``bool``. Flat cell index ``k = iy * Gx + ix``. Cell ``(iy, ix)`` has its centre
at ``((ix + 0.5) * delta, (iy + 0.5) * delta)`` metres; positions are ``(x, y)`` metres. The
operational grid G is the set of cells where the mask is true; cells outside G never take part.

Every invalid argument raises ``ValueError`` whose message starts with the argument's name
(a wrong dtype or a non-array raises ``TypeError`` from the conversion); a numerical failure (a
solver breakdown, a non-finite result) raises ``RuntimeError``. Non-C-contiguous arrays
are rejected (use ``numpy.ascontiguousarray``). ``step``, ``pathmi`` and ``footprint_cells``
release the GIL (``EnvStep.step`` around its two parts). Results are bit-identical for every thread count.
"""

from collections.abc import Callable
from typing import Final, Protocol

import numpy as np
from numpy.typing import NDArray

__version__: Final[str]
#: Bound on the log-intensity ``u`` (clamped to ``[-U_BOUND, U_BOUND]``; ``exp`` uses the clamp).
U_BOUND: Final[float]

class BeliefParamsLike(Protocol):
    """What ``Belief`` reads from its ``params`` (see `hbrl.model.belief.BeliefParams`)."""

    tau: float
    beta: float
    n_newton: int
    n_pcg: int
    gamma_v: float
    sigma2_min: float
    sigma2_max: float
    likelihood: str
    solver: str
    pcg_tol: float
    pcg_max_iter: int

class Belief:
    """LGCP belief (Laplace approximation, GMRF prior ``Q = tau*I + beta*L_G``) over a grid.

    Prior / after ``reset()``: ``u = 0``, ``var = sigma2_max``, ``visits = 0``, ``staleness = 1``
    on G, counts ``Y = 0`` and exposure ``E = 0``. Outside G: ``u = 0``, ``var = sigma2_max``,
    ``visits = staleness = counts = exposure = 0``, forever.
    """

    def __init__(self, mask: NDArray[np.bool_], params: BeliefParamsLike) -> None:
        """Build the belief at its prior.

        Args:
            mask: ``(Gy, Gx)`` bool, the operational grid G (at least one true cell).
            params: a `hbrl.model.belief.BeliefParams` (or any object with its attributes), read by
                name and checked by the core (``BeliefParams::validate``):

                - ``tau``: prior precision per cell, ``> 0``;
                - ``beta``: Laplacian (smoothness) weight, ``>= 0``;
                - ``n_newton``: Newton iterations per step, ``>= 1``;
                - ``n_pcg``: Jacobi-PCG iterations per Newton iteration (solver ``"pcg"``), ``>= 1``;
                - ``gamma_v``: variance inflation per step, ``>= 0`` (0 = no temporal decay);
                - ``sigma2_min``, ``sigma2_max``: variance bounds, ``0 < sigma2_min <= sigma2_max``
                  (``sigma2_max`` is also the prior variance);
                - ``likelihood``: ``"cumulative"`` (counts and exposure summed over the episode)
                  or ``"instant"`` (the current step's counts only);
                - ``solver``: ``"pcg"`` (exactly ``n_pcg`` iterations from ``d = 0``),
                  ``"pcg_tol"`` (until ``||r|| <= pcg_tol * ||g||`` or ``pcg_max_iter``
                  iterations) or ``"cholesky"`` (exact sparse Cholesky; symbolic factorisation
                  once per mask);
                - ``pcg_tol`` (``>= 0``) and ``pcg_max_iter`` (``>= 1``): used by ``"pcg_tol"``.
        """

    def step(
        self, y: NDArray[np.float64], exposure: NDArray[np.bool_]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """One environment step: variance predict, Newton, variance update, visits, staleness.

        Args:
            y: ``(Gy, Gx)`` float64 counts, finite and ``>= 0`` everywhere.
            exposure: ``(Gy, Gx)`` bool, the covered cells (ignored outside G).

        Returns:
            ``(var_pred, var_post)``: new ``(Gy, Gx)`` float64 arrays, the predicted and the
            posterior variance (both ``sigma2_max`` outside G).
        """

    def reset(self) -> None:
        """Back to the prior (also clears the counts and exposure sums)."""

    def set_state(
        self,
        u: NDArray[np.float64],
        var: NDArray[np.float64],
        visits: NDArray[np.float64],
        staleness: NDArray[np.float64],
        counts: NDArray[np.float64],
        exposure: NDArray[np.float64],
    ) -> None:
        """Restore a whole state; all arrays ``(Gy, Gx)`` float64, values outside G ignored.

        Checked on G: ``u`` finite with ``|u| <= U_BOUND``; ``var`` in
        ``[sigma2_min, sigma2_max]``; the others finite and ``>= 0``. Nothing changes on error.
        """

    def summary(self) -> tuple[float, float, float]:
        """``(mean exp(u), mean var, mean visits)`` over G."""

    def log_posterior(self, y: NDArray[np.float64], exposure: NDArray[np.bool_]) -> float:
        """Log posterior (up to a constant) at the current ``u``.

        ``sum(a*u - b*exp(u)) - u^T Q u / 2`` over G. Cumulative mode: ``a = Y``, ``b = E`` (the
        stored sums; ``y`` and ``exposure`` are only validated). Instant mode: ``a = e*y``,
        ``b = e`` from the arguments.
        """

    @property
    def u(self) -> NDArray[np.float64]:
        """Posterior mean log-intensity, new ``(Gy, Gx)`` float64 array (0 outside G)."""

    @property
    def var(self) -> NDArray[np.float64]:
        """Posterior variance, new ``(Gy, Gx)`` float64 array (``sigma2_max`` outside G)."""

    @property
    def visits(self) -> NDArray[np.float64]:
        """Visit counts ``n``, new ``(Gy, Gx)`` float64 array (0 outside G)."""

    @property
    def staleness(self) -> NDArray[np.float64]:
        """Staleness ``s``, new ``(Gy, Gx)`` float64 array (1 on G after reset, 0 outside G)."""

    @property
    def counts(self) -> NDArray[np.float64]:
        """Summed counts ``Y``, new ``(Gy, Gx)`` float64 array (always 0 in the instant mode)."""

    @property
    def exposure(self) -> NDArray[np.float64]:
        """Summed exposure ``E``, new ``(Gy, Gx)`` float64 array (always 0 in the instant mode)."""

    @property
    def shape(self) -> tuple[int, int]:
        """``(Gy, Gx)``."""

    @property
    def n_active(self) -> int:
        """Number of cells of G."""

class EnvStep:
    """The whole env step around a `Belief` in one call (`hbrl.envs.env.MultiUAVEnv`, backend "rust").

    ``mask``: ``(Gy, Gx)`` bool, G; ``delta``: cell size (m); ``lo``, ``hi``: ``(N, 2)`` float64,
    each agent's subregion ``A_i`` as ``(xmin, ymin)`` and ``(xmax, ymax)`` (m, ``lo <= hi``);
    ``regions``: ``(N, Gy * Gx)`` bool, each agent's own cells G_i; ``d_max`` (m, >= 0),
    ``r_c`` (m, > 0), ``delta_t`` (>= 0); ``overlap_penalty``: ``"variance"``, ``"fixed"`` or
    ``"none"``.
    """

    def __init__(
        self,
        mask: NDArray[np.bool_],
        delta: float,
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        regions: NDArray[np.bool_],
        d_max: float,
        r_c: float,
        delta_t: float,
        overlap_penalty: str,
    ) -> None: ...
    def step(
        self,
        belief: Belief,
        positions: NDArray[np.float64],
        action: NDArray[np.float64],
        visited: NDArray[np.bool_],
        seen: NDArray[np.bool_],
        draw: Callable[[NDArray[np.int64]], NDArray[np.int64] | NDArray[np.float64]],
    ) -> tuple[
        NDArray[np.float64],
        list[NDArray[np.int64]],
        NDArray[np.int64],
        tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]],
        tuple[float, float, float, float],
        int,
        list[int],
        int,
        tuple[float, float, float],
    ]:
        """One env step from ``positions`` ``(N, 2)`` and the raw ``action`` ``(N, 2)`` (float64).

        With the GIL released: actions clipped to [-1, 1] (NaN: ``ValueError("action: must be
        finite")``), moves clipped to ``A_i``, footprints, overlap counts ``m_c``. Then
        ``draw(covered)`` is called with the covered cells (ascending flat indices, int64) and
        must return one count per cell (1-D int64 or float64). Then, GIL released again: the
        belief step, the reward terms (sums over cells in ascending order, in NumPy's pairwise
        order), the coverage marks ``visited`` ``(N, Gy * Gx)`` and ``seen`` ``(Gy * Gx,)``
        (bool, updated in place) and the belief summary.

        Returns ``(positions, footprints, covered, (y, var_pred, var_post, m), (service,
        explore, overlap, travel), overlap_cells, fresh, fresh_any, summary)``: the new
        positions ``(N, 2)``; per agent its footprint (int64 flat indices, ascending); the
        covered cells; the counts, predicted and posterior variances and ``m_c`` at the covered
        cells; the unscaled reward terms; the number of cells with ``m_c >= 2``; per agent the
        cells of G_i seen for the first time, and those of G; ``(mean exp(u), mean var,
        mean visits)`` over G after the step.
        """

class _ServiceParams(Protocol):
    """The service-aware part of `_PathMIParams` (``hbrl.planners.pathmi.ServiceTerms``)."""

    @property
    def weight(self) -> float: ...  #: weight of the expected service along a path, ``>= 0``
    @property
    def w1(self) -> float: ...  #: the reward's service weight, ``>= 0``
    @property
    def n_s(self) -> float: ...  #: sampling trials per cell and step, ``>= 0``
    @property
    def pi_req(self) -> float: ...  #: request probability, ``>= 0``
    @property
    def hover(self) -> bool: ...  #: add the ninth, hovering candidate

class _PathMIParams(Protocol):
    """What `pathmi` reads of its parameters (``hbrl.planners.pathmi.PathMIParams``), by attribute."""

    @property
    def delta(self) -> float: ...  #: cell size in metres, ``> 0``
    @property
    def r_c(self) -> float: ...  #: footprint radius in metres, ``> 0``
    @property
    def d_max(self) -> float: ...  #: waypoint spacing in metres, ``>= 0``
    @property
    def L(self) -> int: ...  #: waypoints per path, ``>= 1``
    @property
    def omega_s(self) -> float: ...  #: staleness weight, ``>= 0``
    @property
    def s_max(self) -> float: ...  #: staleness normaliser (episode length T), ``> 0``
    @property
    def service(self) -> _ServiceParams | None: ...  #: None: the paper's PathMI

def pathmi(
    var: NDArray[np.float64],
    visits: NDArray[np.float64],
    staleness: NDArray[np.float64],
    mask: NDArray[np.bool_],
    positions: NDArray[np.float64],
    bounds: NDArray[np.float64],
    params: _PathMIParams,
    u: NDArray[np.float64] | None = None,
    actions: bool = False,
) -> NDArray[np.float64]:
    """PathMI in one call: scores ``(N, 8)`` float64, or with ``actions`` ``(N, 2)`` in
    ``[-1, 1]``.

    Directions in this order: ``(1,0) (-1,0) (0,1) (0,-1) (1,1) (1,-1) (-1,1) (-1,-1)`` (not
    normalised). Waypoint ``l = 1..L`` of agent ``i`` is ``p_i + l*d_max*d`` clipped to
    ``bounds[i]``; a path observes the union of its waypoints' footprints (cells of G within
    ``r_c``, each once) and scores ``sum (1/(1+n_c) + omega_s*min(s_c/s_max, 1)) * var_c``,
    summed in ascending flat index order. With ``params.service`` (the service-aware planner)
    each score adds ``weight * w1 * n_s * pi_req * sum_{l=1..L} sum_{c in footprint(waypoint l)}
    E[rho_c]``, ``E[rho_c] = exp(clamp(u_c + var_c / 2, -U_BOUND, U_BOUND))`` over the cells of G
    (each waypoint's footprint on its own: the service reward is earned at every step); with
    ``hover`` a ninth candidate, last, stays at ``clip(p_i, bounds[i])`` (scores ``(N, 9)``).
    A weight of 0 skips the service term: without ``hover`` the result is the paper's PathMI bit
    for bit. Actions: per agent the best candidate (argmax, ties to the first), ``dp`` = its first
    waypoint minus the position, action ``dp / max(||dp||, 1e-6)`` clipped per component (hover:
    the zero vector for an agent inside its bounds).

    Args:
        var, visits, staleness: ``(Gy, Gx)`` float64; finite and ``>= 0`` on the cells of G a
            path reads (an invalid value there raises, naming the first invalid cell of G).
        mask: ``(Gy, Gx)`` bool, G.
        positions: ``(N, 2)`` float64, ``(x, y)`` metres.
        bounds: ``(N, 4)`` float64, ``xmin, xmax, ymin, ymax`` metres per agent.
        params: the parameters, read by attribute (`_PathMIParams`).
        u: ``(Gy, Gx)`` float64 posterior mean log-intensity, finite on the cells of G read;
            required with ``params.service``.
        actions: return the actions instead of the scores.
    """

def footprint_cells(
    mask: NDArray[np.bool_], positions: NDArray[np.float64], delta: float, r_c: float
) -> list[NDArray[np.int64]]:
    """Per agent, the flat indices (ascending, int64) of the cells of G within ``r_c`` metres.

    A cell is inside iff ``(cx-x)*(cx-x) + (cy-y)*(cy-y) <= r_c*r_c`` for its centre ``(cx, cy)``.

    Args:
        mask: ``(Gy, Gx)`` bool, G.
        positions: ``(N, 2)`` float64, ``(x, y)`` metres (finite).
        delta: cell size in metres, ``> 0``.
        r_c: radius in metres, ``> 0``.
    """

def set_num_threads(n: int) -> None:
    """Replace the core's thread pool by one with ``n >= 1`` threads (1 = serial).

    The initial size comes from ``HBRL_NUM_THREADS`` (default: the available parallelism; an
    invalid value falls back to the default). Results do not depend on the thread count.
    """

def num_threads() -> int:
    """Number of threads of the core's pool."""

def simd_level() -> str:
    """The instruction set the hot kernels use: ``"avx512"``, ``"avx2"``, ``"sse2"`` (baseline
    x86-64) or ``"scalar"`` (other architectures).

    Chosen on first use: the widest the CPU has, capped by the environment variable
    ``HBRL_SIMD`` (a name of `simd_levels`; an invalid or unsupported value is ignored). Results
    are bit-identical on every level.
    """

def simd_levels() -> list[str]:
    """The instruction sets this CPU supports, narrowest first (e.g. ``["sse2", "avx2"]``)."""

def set_simd_level(name: str) -> None:
    """Use the instruction set ``name`` (one of `simd_levels`) from now on; ``ValueError`` if the
    CPU does not support it or the name is unknown."""
