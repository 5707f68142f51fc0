//! PathMI planning (SPEC section 5; paper eqs. pathmi_score, xi_definition, pathmi_action).
//!
//! For each agent and each of the 8 straight-line directions, the path's waypoints are
//! `clip(p + l * d_max * d, bounds)`, `l = 1..L`; the path observes the union of the waypoints'
//! footprints (each cell once) and scores
//! `sum_c (1 / (1 + n_c) + omega_s * min(s_c / s_max, 1)) * var_c`, summed in ascending flat
//! index order. The union is scanned row by row: each waypoint's disc covers one column interval
//! per row, the intervals are merged, so no per-cell scratch is needed.

use nalgebra::{Point2, Vector2};

use crate::error::{check_nonneg, check_positive, check_shape, Error, Result};
use crate::footprint::{check_point, disc_cols, disc_rows, disc_span};
use crate::grid::GridRef;

/// The candidate directions, in this order (not normalised).
pub const DIRECTIONS: [[f64; 2]; 8] = [
    [1.0, 0.0],
    [-1.0, 0.0],
    [0.0, 1.0],
    [0.0, -1.0],
    [1.0, 1.0],
    [1.0, -1.0],
    [-1.0, 1.0],
    [-1.0, -1.0],
];

/// Number of candidate directions.
pub const N_DIRECTIONS: usize = 8;

/// Guard of the action's normalisation (`epsilon` of eq. pathmi_action).
pub const ACTION_EPS: f64 = 1e-6;

/// Parameters of PathMI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathMiParams {
    /// Footprint radius in metres, `> 0`.
    pub r_c: f64,
    /// Waypoint spacing (maximum displacement per step) in metres, `>= 0`.
    pub d_max: f64,
    /// Waypoints per path, `>= 1`.
    pub l: usize,
    /// Staleness weight, `>= 0`.
    pub omega_s: f64,
    /// Staleness normaliser (the episode length `T`), `> 0`.
    pub s_max: f64,
}

impl PathMiParams {
    /// Checks every range; the error names the parameter.
    pub fn validate(&self) -> Result<()> {
        check_positive("r_c", self.r_c)?;
        check_nonneg("d_max", self.d_max)?;
        if self.l < 1 {
            return Err(Error::param("L", "must be >= 1", self.l as f64));
        }
        check_nonneg("omega_s", self.omega_s)?;
        check_positive("s_max", self.s_max)?;
        Ok(())
    }
}

/// The belief fields PathMI reads (full grid, `gy * gx` each; only cells of `G` are read).
#[derive(Debug, Clone, Copy)]
pub struct PathMiFields<'a> {
    /// Posterior variance `var_c`.
    pub var: &'a [f64],
    /// Visit counts `n_c`.
    pub visits: &'a [f64],
    /// Staleness `s_c`.
    pub staleness: &'a [f64],
}

fn check_fields(grid: &GridRef<'_>, f: &PathMiFields<'_>) -> Result<()> {
    let (gy, gx) = (grid.gy(), grid.gx());
    let mask = grid.mask();
    for (name, x) in [
        ("var", f.var),
        ("visits", f.visits),
        ("staleness", f.staleness),
    ] {
        check_shape(name, x.len(), gy, gx)?;
        // Branch-free scan first (fast path), then locate the offending cell.
        let ok = x.iter().zip(mask).fold(true, |ok, (&v, &m)| {
            ok & (!m | (0.0..f64::INFINITY).contains(&v))
        });
        if !ok {
            for (k, (&v, &m)) in x.iter().zip(mask).enumerate() {
                if m && !(0.0..f64::INFINITY).contains(&v) {
                    return Err(Error::bad_value(name, "must be finite and >= 0", k, v));
                }
            }
        }
    }
    Ok(())
}

fn check_agents(positions: &[[f64; 2]], bounds: &[[f64; 4]]) -> Result<Vec<Point2<f64>>> {
    if bounds.len() != positions.len() {
        return Err(Error::Length {
            name: "bounds".into(),
            expected: positions.len(),
            got: bounds.len(),
        });
    }
    for (i, b) in bounds.iter().enumerate() {
        if !(b.iter().all(|v| v.is_finite()) && b[0] <= b[1] && b[2] <= b[3]) {
            return Err(Error::invalid(
                &format!("bounds[{i}]"),
                format!(
                    "must be finite with xmin <= xmax and ymin <= ymax (got [{}, {}, {}, {}])",
                    b[0], b[1], b[2], b[3]
                ),
            ));
        }
    }
    positions
        .iter()
        .enumerate()
        .map(|(i, p)| check_point("positions", i, p))
        .collect()
}

/// Waypoint `l` (1-based) of direction `dir` from `p`, clipped to `b = [xmin, xmax, ymin, ymax]`.
#[inline]
pub fn waypoint(
    p: &Point2<f64>,
    dir: &[f64; 2],
    l: usize,
    d_max: f64,
    b: &[f64; 4],
) -> Point2<f64> {
    let step = l as f64 * d_max;
    let x = (p.x + step * dir[0]).max(b[0]).min(b[1]);
    let y = (p.y + step * dir[1]).max(b[2]).min(b[3]);
    Point2::new(x, y)
}

/// Per-cell weight `(1 / (1 + n_c) + omega_s * min(s_c / s_max, 1)) * var_c`, and whether the
/// three values are valid (finite and `>= 0`).
#[inline(always)]
fn weight(f: &PathMiFields<'_>, prm: &PathMiParams, k: usize) -> (f64, bool) {
    let (v, n, s) = (
        f.var.get(k).copied().unwrap_or(f64::NAN),
        f.visits.get(k).copied().unwrap_or(f64::NAN),
        f.staleness.get(k).copied().unwrap_or(f64::NAN),
    );
    let ok = (0.0..f64::INFINITY).contains(&v)
        & (0.0..f64::INFINITY).contains(&n)
        & (0.0..f64::INFINITY).contains(&s);
    (
        (1.0 / (1.0 + n) + prm.omega_s * (s / prm.s_max).min(1.0)) * v,
        ok,
    )
}

/// Reusable buffers of the scoring loop.
struct Work {
    /// Waypoints of the agent's 8 paths, `8 * L`, direction-major.
    waypoints: Vec<Point2<f64>>,
    /// Row range of each waypoint's disc (`None`: misses the grid).
    rows: Vec<Option<(usize, usize)>>,
    /// Column span of every waypoint's disc in each row of its row range, flat (an empty span is
    /// stored as `(1, 0)`), and where each waypoint's spans start.
    wspans: Vec<(usize, usize)>,
    wspan_off: Vec<usize>,
    /// The spans of one row, sorted.
    spans: Vec<(usize, usize)>,
    /// Weights over the agent's bounding box (0 outside `G`).
    weights: Vec<f64>,
    /// Set when a value read is invalid (negative, NaN or infinite).
    bad: bool,
}

/// The agent's bounding box of cells any of its paths can read: `(y0, y1, x0, x1)`.
fn agent_bbox(grid: &GridRef<'_>, work: &Work, r: f64) -> Option<(usize, usize, usize, usize)> {
    let mut bb: Option<(usize, usize, usize, usize)> = None;
    for (w, rows) in work.waypoints.iter().zip(&work.rows) {
        let Some((y0, y1)) = *rows else { continue };
        let Some((x0, x1)) = disc_cols(grid, w, r) else {
            continue;
        };
        bb = Some(match bb {
            None => (y0, y1, x0, x1),
            Some((a, b, c, d)) => (a.min(y0), b.max(y1), c.min(x0), d.max(x1)),
        });
    }
    bb
}

/// Scores of one agent's 8 paths, appended to `out`; `work.bad` is set when a value read is
/// invalid.
fn agent_scores(
    grid: &GridRef<'_>,
    f: &PathMiFields<'_>,
    prm: &PathMiParams,
    p: &Point2<f64>,
    b: &[f64; 4],
    work: &mut Work,
    out: &mut Vec<f64>,
) {
    let r = prm.r_c;
    let rr = r * r;
    let (gx, mask) = (grid.gx(), grid.mask());
    work.waypoints.clear();
    for dir in &DIRECTIONS {
        work.waypoints
            .extend((1..=prm.l).map(|l| waypoint(p, dir, l, prm.d_max, b)));
    }
    work.rows.clear();
    work.rows
        .extend(work.waypoints.iter().map(|w| disc_rows(grid, w, r)));
    let Some((by0, by1, bx0, bx1)) = agent_bbox(grid, work, r) else {
        out.extend([0.0; N_DIRECTIONS]);
        return;
    };
    work.wspans.clear();
    work.wspan_off.clear();
    for (w, rows) in work.waypoints.iter().zip(&work.rows) {
        work.wspan_off.push(work.wspans.len());
        if let Some((a, b)) = *rows {
            for iy in a..=b {
                work.wspans
                    .push(disc_span(grid, w, rr, iy).unwrap_or((1, 0)));
            }
        }
    }
    let bw = bx1 - bx0 + 1;
    work.weights.clear();
    for iy in by0..=by1 {
        for ix in bx0..=bx1 {
            let k = iy * gx + ix;
            let wk = if mask.get(k).copied().unwrap_or(false) {
                let (wk, ok) = weight(f, prm, k);
                work.bad |= !ok;
                wk
            } else {
                0.0
            };
            work.weights.push(wk);
        }
    }
    let Work {
        rows,
        wspans,
        wspan_off,
        spans,
        weights,
        bad,
        ..
    } = work;
    // Sum of the weights of columns x0..=x1 of row iy, in ascending order. Cells outside G
    // weigh +0.0, which leaves the (non-negative) sum unchanged, bit for bit.
    let row_sum = |iy: usize, x0: usize, x1: usize, acc: &mut f64, bad: &mut bool| {
        let in_box = iy >= by0 && iy <= by1 && x0 >= bx0 && x1 <= bx1;
        let off = (iy.wrapping_sub(by0)) * bw;
        match weights.get(off + x0.wrapping_sub(bx0)..=off + x1.wrapping_sub(bx0)) {
            Some(ws) if in_box => {
                for &v in ws {
                    *acc += v;
                }
            }
            // Outside the box (cannot happen: the box covers every disc): compute directly.
            _ => {
                for ix in x0..=x1 {
                    let k = iy * gx + ix;
                    if mask.get(k).copied().unwrap_or(false) {
                        let (v, ok) = weight(f, prm, k);
                        *bad |= !ok;
                        *acc += v;
                    }
                }
            }
        }
    };
    for (wrows, woff) in rows.chunks_exact(prm.l).zip(wspan_off.chunks_exact(prm.l)) {
        let mut acc = 0.0;
        let (mut y0, mut y1) = (usize::MAX, 0);
        for &(a, b) in wrows.iter().flatten() {
            y0 = y0.min(a);
            y1 = y1.max(b);
        }
        for iy in y0..=y1 {
            spans.clear();
            for (wr, &off) in wrows.iter().zip(woff) {
                let Some((a, b)) = *wr else { continue };
                if iy < a || iy > b {
                    continue;
                }
                let Some(&span) = wspans.get(off + (iy - a)) else {
                    continue;
                };
                if span.0 > span.1 {
                    continue;
                }
                // Insertion keeps the spans sorted (L is small).
                spans.push(span);
                let mut j = spans.len() - 1;
                while j > 0 && spans[j - 1] > spans[j] {
                    spans.swap(j - 1, j);
                    j -= 1;
                }
            }
            let mut merged: Option<(usize, usize)> = None;
            for &(a, b) in spans.iter() {
                merged = match merged {
                    Some((lo, hi)) if a <= hi + 1 => Some((lo, hi.max(b))),
                    Some((lo, hi)) => {
                        row_sum(iy, lo, hi, &mut acc, bad);
                        Some((a, b))
                    }
                    None => Some((a, b)),
                };
            }
            if let Some((lo, hi)) = merged {
                row_sum(iy, lo, hi, &mut acc, bad);
            }
        }
        out.push(acc);
    }
}

/// PathMI scores, `N * 8` values row-major (agent, direction in [`DIRECTIONS`] order).
///
/// `positions[i] = [x, y]` metres; `bounds[i] = [xmin, xmax, ymin, ymax]` metres (agent `i`'s
/// subregion, where its waypoints are clipped). `var`, `visits` and `staleness` must be finite
/// and `>= 0` on the cells of `G` that the paths read (checked there; the error names the first
/// invalid cell of `G`); other cells are ignored.
pub fn pathmi_scores(
    grid: &GridRef<'_>,
    fields: &PathMiFields<'_>,
    positions: &[[f64; 2]],
    bounds: &[[f64; 4]],
    params: &PathMiParams,
) -> Result<Vec<f64>> {
    params.validate()?;
    let (gy, gx) = (grid.gy(), grid.gx());
    check_shape("var", fields.var.len(), gy, gx)?;
    check_shape("visits", fields.visits.len(), gy, gx)?;
    check_shape("staleness", fields.staleness.len(), gy, gx)?;
    let points = check_agents(positions, bounds)?;
    let n_wp = N_DIRECTIONS * params.l;
    let mut work = Work {
        waypoints: Vec::with_capacity(n_wp),
        rows: Vec::with_capacity(n_wp),
        wspans: Vec::new(),
        wspan_off: Vec::with_capacity(n_wp),
        spans: Vec::with_capacity(params.l),
        weights: Vec::new(),
        bad: false,
    };
    let mut scores = Vec::with_capacity(points.len() * N_DIRECTIONS);
    for (p, b) in points.iter().zip(bounds) {
        agent_scores(grid, fields, params, p, b, &mut work, &mut scores);
    }
    if work.bad {
        check_fields(grid, fields)?;
    }
    Ok(scores)
}

/// Index of the best direction of one agent's scores: argmax, ties to the first (NaN never wins).
pub fn best_direction(scores_row: &[f64]) -> usize {
    let mut best = 0;
    let mut best_v = f64::NEG_INFINITY;
    for (j, &v) in scores_row.iter().enumerate() {
        if v > best_v {
            best = j;
            best_v = v;
        }
    }
    best
}

/// PathMI actions, one `[ax, ay]` in `[-1, 1]^2` per agent: the unit vector toward the first
/// waypoint of the best path, `dp / max(||dp||, 1e-6)`, clipped per component.
pub fn pathmi_actions(
    grid: &GridRef<'_>,
    fields: &PathMiFields<'_>,
    positions: &[[f64; 2]],
    bounds: &[[f64; 4]],
    params: &PathMiParams,
) -> Result<Vec<[f64; 2]>> {
    let scores = pathmi_scores(grid, fields, positions, bounds, params)?;
    Ok(scores
        .chunks_exact(N_DIRECTIONS)
        .zip(positions.iter().zip(bounds))
        .map(|(row, (p, b))| {
            let p = Point2::new(p[0], p[1]);
            let dir = &DIRECTIONS[best_direction(row)];
            let dp: Vector2<f64> = waypoint(&p, dir, 1, params.d_max, b) - p;
            let a = dp / dp.norm().max(ACTION_EPS);
            [a.x.clamp(-1.0, 1.0), a.y.clamp(-1.0, 1.0)]
        })
        .collect())
}
