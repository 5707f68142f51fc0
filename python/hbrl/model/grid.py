"""The discretised service area: grid, subregions, operational grid G and sensing footprints.

Conventions (SPEC section 1): ``Gx = floor(Lx / delta)``, ``Gy = floor(Ly / delta)``; grid arrays
are ``(Gy, Gx)``; cell ``(iy, ix)`` has its centre at ``((ix + 0.5) delta, (iy + 0.5) delta)``
metres; positions are ``(x, y)`` metres. A subregion is a rectangle ``(xmin, xmax, ymin, ymax)``;
its cells ``G_i`` are those whose centre lies inside it, and ``G`` is their union.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["CNN_MIN", "MAP_MAX", "Grid", "centre_counts", "empty_subregion", "footprint_cells",
           "footprint_cells_reference", "pool_factor", "pooled_shape", "strip_subregions"]

#: Largest side of the ``"map"`` observation's channels after pooling.
MAP_MAX = 64
#: Smallest side SB3's ``NatureCNN`` takes (``train.map_extractor = "cnn"``).
CNN_MIN = 36

Rect = tuple[float, float, float, float]

OVERLAP_LEVELS = {"none": 0.0, "partial": 0.25, "high": 0.5}


def strip_subregions(Lx: float, Ly: float, N: int, overlap: float) -> list[Rect]:
    """``N`` vertical strips of equal width ``Lx / N``, each widened on both sides by
    ``overlap * width`` and clipped to the area (SPEC section 3)."""
    w = Lx / N
    return [
        (max(0.0, i * w - overlap * w), min(Lx, (i + 1) * w + overlap * w), 0.0, float(Ly))
        for i in range(N)
    ]


def centre_counts(lo: NDArray[np.float64], hi: NDArray[np.float64], n: int,
                  delta: float) -> NDArray[np.int64]:
    """How many of the cell centres ``(i + 0.5) delta``, ``0 <= i < n``, lie in each closed
    interval ``[lo, hi]`` (arrays of the same shape, metres), with exactly the float comparisons
    of `Grid.build`, in O(1) per interval whatever ``n``."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    # first and last index guessed from the division, then moved to the exact comparison
    a = np.clip(np.ceil(lo / delta - 0.5) - 2, 0, n)
    while (step := (a < n) & ((a + 0.5) * delta < lo)).any():
        a = a + step
    b = np.clip(np.floor(hi / delta - 0.5) + 2, -1, n - 1)
    while (step := (b >= 0) & ((b + 0.5) * delta > hi)).any():
        b = b - step
    return np.maximum(b - a + 1, 0).astype(np.int64)


def empty_subregion(Lx: float, Ly: float, delta: float, N: int, overlap: float | None = None,
                    rects: Sequence[Rect] = ()) -> int | None:
    """The index of the first subregion that holds no cell centre (its cells ``G_i`` would be
    empty), or ``None``: the ``N`` strips of `strip_subregions` with ``overlap``, or ``rects``
    when ``overlap`` is ``None``. Returns ``-1`` when more strips than ``3 Gx`` are asked for:
    a strip spans at most ``2 Lx / N``, so a centre lies in at most 3 strips and some strip is
    empty (found without listing them)."""
    gx, gy = math.floor(Lx / delta), math.floor(Ly / delta)
    if overlap is None:
        r = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
        full = (centre_counts(r[:, 0], r[:, 1], gx, delta) > 0) & (
            centre_counts(r[:, 2], r[:, 3], gy, delta) > 0)
        bad = np.flatnonzero(~full)
        return int(bad[0]) if bad.size else None
    if N > 3 * gx:
        return -1
    if centre_counts(np.array([0.0]), np.array([float(Ly)]), gy, delta)[0] == 0:
        return 0
    w = Lx / N
    for start in range(0, N, 1 << 16):  # the same float operations as strip_subregions
        i = np.arange(start, min(N, start + (1 << 16)))
        lo = np.maximum(0.0, i * w - overlap * w)
        hi = np.minimum(Lx, (i + 1) * w + overlap * w)
        bad = np.flatnonzero(centre_counts(lo, hi, gx, delta) == 0)
        if bad.size:
            return start + int(bad[0])
    return None


@dataclass(frozen=True)
class Grid:
    """Geometry of one scenario: the cell grid and the agents' subregions.

    Attributes:
        Lx, Ly: area size (m). delta: cell size (m). gx, gy: cells per row / column.
        subregions: ``(N, 4)`` rectangles ``xmin, xmax, ymin, ymax`` (m).
        region_masks: ``(N, Gy, Gx)`` bool, the cells ``G_i`` of each subregion.
        mask: ``(Gy, Gx)`` bool, the operational grid ``G``.
    """

    Lx: float
    Ly: float
    delta: float
    gx: int
    gy: int
    subregions: NDArray[np.float64]
    region_masks: NDArray[np.bool_]
    mask: NDArray[np.bool_]

    @classmethod
    def build(cls, Lx: float, Ly: float, delta: float, subregions: Sequence[Rect]) -> Grid:
        gx, gy = math.floor(Lx / delta), math.floor(Ly / delta)
        rects = np.asarray(subregions, dtype=np.float64).reshape(-1, 4)
        cx, cy = cell_centres(gx, gy, delta)
        masks = np.stack([
            (cx[None, :] >= r[0]) & (cx[None, :] <= r[1]) & (cy[:, None] >= r[2])
            & (cy[:, None] <= r[3])
            for r in rects
        ])
        return cls(float(Lx), float(Ly), float(delta), gx, gy, rects, masks,
                   np.asarray(masks.any(axis=0), dtype=bool))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.gy, self.gx)

    @property
    def centres(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(cx, cy)``: cell-centre x of each column ``(Gx,)`` and y of each row ``(Gy,)``."""
        return cell_centres(self.gx, self.gy, self.delta)


def cell_centres(gx: int, gy: int, delta: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cell-centre x of each column ``(Gx,)`` and y of each row ``(Gy,)``, metres (SPEC section 1)."""
    return ((np.arange(gx, dtype=np.float64) + 0.5) * delta,
            (np.arange(gy, dtype=np.float64) + 0.5) * delta)


def footprint_cells_reference(
    mask: NDArray[np.bool_], positions: NDArray[np.float64], delta: float, r_c: float
) -> list[NDArray[np.int64]]:
    """NumPy reference of eq. (coverage_footprint): for each agent, the flat indices (ascending)
    of the cells of G whose centre is within ``r_c`` of the agent (squared-distance test)."""
    gy, gx = mask.shape
    cx, cy = cell_centres(gx, gy, delta)
    out = []
    for x, y in np.asarray(positions, dtype=np.float64).reshape(-1, 2):
        dx, dy = cx[None, :] - x, cy[:, None] - y
        inside = (dx * dx + dy * dy <= r_c * r_c) & mask
        out.append(np.flatnonzero(inside.ravel()).astype(np.int64))
    return out


def footprint_cells(
    mask: NDArray[np.bool_],
    positions: NDArray[np.float64],
    delta: float,
    r_c: float,
    backend: str = "rust",
) -> list[NDArray[np.int64]]:
    """Footprint cells C_i(t) of every agent, eq. (coverage_footprint).

    ``mask``: ``(Gy, Gx)`` bool; ``positions``: ``(N, 2)`` metres. Returns N arrays of flat cell
    indices into the ``(Gy, Gx)`` grid, ascending.
    """
    if backend == "numpy":
        return footprint_cells_reference(mask, positions, delta, r_c)
    from hbrl import _core

    return list(_core.footprint_cells(mask, positions, float(delta), float(r_c)))


def pool_factor(gy: int, gx: int, limit: int = MAP_MAX) -> int:
    """Smallest integer ``f >= 1`` with ``ceil(gy / f) <= limit`` and ``ceil(gx / f) <= limit``."""
    return max(1, math.ceil(max(gy, gx) / limit))


def pooled_shape(gy: int, gx: int) -> tuple[int, int]:
    """``(H, W)``: the ``(gy, gx)`` grid pooled by `pool_factor` (the ``"map"`` channels)."""
    f = pool_factor(gy, gx)
    return math.ceil(gy / f), math.ceil(gx / f)
