//! Sensing footprints: the cells of `G` whose centre is within `r_c` of an agent.
//!
//! The test is exactly `(cx - wx) * (cx - wx) + (cy - wy) * (cy - wy) <= r * r`, so a NumPy
//! reference using the same expression agrees bit for bit on the boundary. Only the bounding box
//! of a disc is scanned, row by row; in each row the covered columns form one interval (the test
//! is monotone in the column on either side of the centre), found from an estimate and then
//! corrected with the exact test.

use nalgebra::Point2;

use crate::error::{check_positive, Error, Result};
use crate::grid::GridRef;

/// The exact membership test of a cell centre `(cx, cy)` in the disc of radius `r` around `w`.
#[inline(always)]
pub fn within(cx: f64, cy: f64, w: &Point2<f64>, rr: f64) -> bool {
    (cx - w.x) * (cx - w.x) + (cy - w.y) * (cy - w.y) <= rr
}

/// `x` truncated to an integer (saturating; NaN -> 0). Only used for estimates that the exact
/// test then corrects, so the rounding direction does not matter.
#[inline(always)]
fn est(x: f64) -> i64 {
    x as i64
}

#[inline(always)]
fn clamp_index(i: i64, len: usize) -> usize {
    i.clamp(0, len as i64 - 1) as usize
}

/// Indices `[lo, hi]` (within `0..len`) of cells whose centre coordinate may lie within `r` of
/// `c` along one axis (a superset), or `None`.
#[inline]
fn axis_range(c: f64, r: f64, delta: f64, len: usize) -> Option<(usize, usize)> {
    let inv = 1.0 / delta;
    // Covered indices are ceil(a)..=floor(b); floor(a) and floor(b) + 1 bound them with room for
    // rounding.
    let lo = floor_i((c - r) * inv - 0.5);
    let hi = floor_i((c + r) * inv - 0.5).saturating_add(1);
    if hi < 0 || lo > len as i64 - 1 || lo > hi {
        return None;
    }
    Some((clamp_index(lo, len), clamp_index(hi, len)))
}

/// Rows `[lo, hi]` that may hold cells of the disc around `w` of radius `r` (a superset), or
/// `None` when the disc misses the grid's rows.
#[inline]
pub(crate) fn disc_rows(grid: &GridRef<'_>, w: &Point2<f64>, r: f64) -> Option<(usize, usize)> {
    axis_range(w.y, r, grid.delta(), grid.gy())
}

/// Largest coordinate (in cells) for which the estimate of [`disc_span`] is trusted.
const FAST_MAX_COORD: f64 = 1e5;
/// Largest radius (in cells) for which the estimate is trusted.
const FAST_MAX_RADIUS: f64 = 200.0;
/// Smallest half-width (in cells) for which the estimate is trusted.
const FAST_MIN_HALF: f64 = 0.01;
/// An estimated interval end this close (in cells) to an integer is decided by the exact test.
const FAST_TOL: f64 = 1e-5;

/// `floor(x)` for `|x| < 2^52` (no libm call); saturating beyond, 0 for NaN.
#[inline(always)]
fn floor_i(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x {
        t.saturating_sub(1)
    } else {
        t
    }
}

/// Columns `[lo, hi]` of row `iy` whose centres pass the exact test, or `None`.
///
/// In exact arithmetic the covered columns are `ceil(a)..=floor(b)` with
/// `a, b = (w.x -/+ h) / delta - 0.5` and `h = sqrt(r^2 - dy^2)`. When both `a` and `b` are clear
/// of integers by far more than their rounding error (sane magnitudes, see the `FAST_*` bounds),
/// the floating-point test agrees with that and the estimate is returned. Otherwise the covered
/// columns (one interval containing the column nearest to `w.x`, since the test is monotone on
/// either side of it) are found with the exact test itself.
#[inline]
pub(crate) fn disc_span(
    grid: &GridRef<'_>,
    w: &Point2<f64>,
    rr: f64,
    iy: usize,
) -> Option<(usize, usize)> {
    let cy = grid.centre_y(iy);
    let dy2 = (cy - w.y) * (cy - w.y);
    if dy2 > rr {
        return None;
    }
    span_at(grid, w, rr, cy, (rr - dy2).sqrt())
}

/// The rest of [`disc_span`] for row centre `cy`, given `h = sqrt(rr - (cy - w.y)^2)` (the row
/// must meet the disc, `(cy - w.y)^2 <= rr`). Split off so that callers with many discs on the
/// same rows can share `h`.
#[inline]
pub(crate) fn span_at(
    grid: &GridRef<'_>,
    w: &Point2<f64>,
    rr: f64,
    cy: f64,
    h: f64,
) -> Option<(usize, usize)> {
    span_at_with(grid, w, rr, cy, h, disc_is_sane(grid, w, rr))
}

/// The parts of the fast-path condition of [`span_at`] that depend on the disc only.
#[inline(always)]
pub(crate) fn disc_is_sane(grid: &GridRef<'_>, w: &Point2<f64>, rr: f64) -> bool {
    let inv = grid.inv_delta();
    rr * inv * inv < FAST_MAX_RADIUS * FAST_MAX_RADIUS
        && (w.x * inv).abs() < FAST_MAX_COORD
        && (w.y * inv).abs() < FAST_MAX_COORD
        && (grid.gx() as f64) < FAST_MAX_COORD
}

/// [`span_at`] with `sane = disc_is_sane(grid, w, rr)` computed once per disc.
#[inline(always)]
pub(crate) fn span_at_with(
    grid: &GridRef<'_>,
    w: &Point2<f64>,
    rr: f64,
    cy: f64,
    h: f64,
    sane: bool,
) -> Option<(usize, usize)> {
    let last = grid.gx() - 1;
    let inv = grid.inv_delta();
    let a = (w.x - h) * inv - 0.5;
    let b = (w.x + h) * inv - 0.5;
    if sane && h * inv > FAST_MIN_HALF {
        // ceil(a) and floor(b), and how far a and b are from the integers around them.
        let (fa, fb) = (floor_i(a), floor_i(b));
        let (ra, rb) = (a - fa as f64, b - fb as f64);
        if ra > FAST_TOL && ra < 1.0 - FAST_TOL && rb > FAST_TOL && rb < 1.0 - FAST_TOL {
            let lo = (fa + 1).max(0);
            let hi = fb.min(last as i64);
            return if lo <= hi {
                Some((lo as usize, hi as usize))
            } else {
                None
            };
        }
    }
    span_exact_at(grid, w, rr, cy, a, b)
}

/// The exact search of [`span_at`] (when the estimate `a, b` is not trusted).
#[inline(never)]
fn span_exact_at(
    grid: &GridRef<'_>,
    w: &Point2<f64>,
    rr: f64,
    cy: f64,
    a: f64,
    b: f64,
) -> Option<(usize, usize)> {
    let gx = grid.gx();
    let last = gx - 1;
    let inv = grid.inv_delta();
    let test = |ix: usize| within(grid.centre_x(ix), cy, w, rr);
    // Seed: the column nearest to w.x (or a neighbour, if the estimate is off by one).
    let ic = clamp_index(est(w.x * inv), gx);
    let seed = if test(ic) {
        ic
    } else if ic > 0 && test(ic - 1) {
        ic - 1
    } else if ic < last && test(ic + 1) {
        ic + 1
    } else {
        return None;
    };
    let mut lo = clamp_index(est(a), gx).min(seed);
    if test(lo) {
        while lo > 0 && test(lo - 1) {
            lo -= 1;
        }
    } else {
        while !test(lo) {
            lo += 1;
        }
    }
    let mut hi = clamp_index(est(b), gx).max(seed);
    if test(hi) {
        while hi < last && test(hi + 1) {
            hi += 1;
        }
    } else {
        while !test(hi) {
            hi -= 1;
        }
    }
    Some((lo, hi))
}

/// The exact procedure of [`disc_span`] alone (for tests of the fast path).
#[doc(hidden)]
pub fn disc_span_exact(
    grid: &GridRef<'_>,
    w: &Point2<f64>,
    rr: f64,
    iy: usize,
) -> Option<(usize, usize)> {
    let cy = grid.centre_y(iy);
    let gx = grid.gx();
    let cells: Vec<usize> = (0..gx)
        .filter(|&ix| within(grid.centre_x(ix), cy, w, rr))
        .collect();
    match (cells.first(), cells.last()) {
        (Some(&lo), Some(&hi)) => Some((lo, hi)),
        _ => None,
    }
}

/// [`disc_span`] exposed for tests.
#[doc(hidden)]
pub fn disc_span_fast(
    grid: &GridRef<'_>,
    w: &Point2<f64>,
    rr: f64,
    iy: usize,
) -> Option<(usize, usize)> {
    disc_span(grid, w, rr, iy)
}

pub(crate) fn check_point(name: &str, i: usize, p: &[f64; 2]) -> Result<Point2<f64>> {
    if p[0].is_finite() && p[1].is_finite() {
        Ok(Point2::new(p[0], p[1]))
    } else {
        Err(Error::invalid(
            &format!("{name}[{i}]"),
            format!("must be finite (got ({}, {}))", p[0], p[1]),
        ))
    }
}

/// Appends to `out` the flat indices (ascending) of the cells of `G` within `r` of `w`.
pub(crate) fn disc_cells_into(grid: &GridRef<'_>, w: &Point2<f64>, r: f64, out: &mut Vec<usize>) {
    let rr = r * r;
    let gx = grid.gx();
    let mask = grid.mask();
    if let Some((y0, y1)) = disc_rows(grid, w, r) {
        for iy in y0..=y1 {
            if let Some((x0, x1)) = disc_span(grid, w, rr, iy) {
                let base = iy * gx;
                for k in base + x0..=base + x1 {
                    if mask.get(k).copied().unwrap_or(false) {
                        out.push(k);
                    }
                }
            }
        }
    }
}

/// Per agent, the flat indices (ascending) of the cells of `G` within `r_c` of its position
/// `(x, y)` in metres.
pub fn footprint_cells(
    grid: &GridRef<'_>,
    positions: &[[f64; 2]],
    r_c: f64,
) -> Result<Vec<Vec<usize>>> {
    check_positive("r_c", r_c)?;
    let points = positions
        .iter()
        .enumerate()
        .map(|(i, p)| check_point("positions", i, p))
        .collect::<Result<Vec<_>>>()?;
    Ok(points
        .iter()
        .map(|w| {
            let mut cells = Vec::new();
            disc_cells_into(grid, w, r_c, &mut cells);
            cells
        })
        .collect())
}

/// `m_c`: the number of agents covering each cell (full grid, `gy * gx`), from footprints.
pub fn coverage_counts(grid: &GridRef<'_>, footprints: &[Vec<usize>]) -> Vec<u32> {
    let mut m = vec![0u32; grid.n_cells()];
    for fp in footprints {
        for &k in fp {
            if let Some(c) = m.get_mut(k) {
                *c += 1;
            }
        }
    }
    m
}

/// The union of the footprints as a full-grid exposure mask (`m_c >= 1`).
pub fn coverage_mask(grid: &GridRef<'_>, footprints: &[Vec<usize>]) -> Vec<bool> {
    coverage_counts(grid, footprints)
        .into_iter()
        .map(|c| c > 0)
        .collect()
}
