//! PathMI planning (SPEC section 5; paper eqs. pathmi_score, xi_definition, pathmi_action).
//!
//! For each agent and each of the 8 straight-line directions, the path's waypoints are
//! `clip(p + l * d_max * d, bounds)`, `l = 1..L`; the path observes the union of the waypoints'
//! footprints (each cell once) and scores
//! `sum_c (1 / (1 + n_c) + omega_s * min(s_c / s_max, 1)) * var_c`, summed in ascending flat
//! index order. The union is built row by row as a bitmap over the agent's window (the
//! bounding box of all its discs): each waypoint's disc covers one column interval per row
//! (found with the exact test of [`crate::footprint`]), the intervals are OR-ed in, and the
//! weights of the set bits are added in ascending order. Row half-widths are shared by the
//! discs on the same `y`, the weights are computed once per agent over the window.

use nalgebra::{Point2, Vector2};

use crate::belief::clamp_u;
use crate::error::{check_nonneg, check_positive, check_shape, Error, Result};
use crate::footprint::{check_point, disc_is_sane, disc_rows, span_at_with};
use crate::grid::GridRef;
use crate::simd::multiversion;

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

/// Reusable buffers of the scoring loop.
struct Work {
    /// Waypoints of the agent's 8 paths, `8 * L`, direction-major.
    waypoints: Vec<Point2<f64>>,
    /// Distinct waypoint `y` values of the agent (discs on the same `y` share their row
    /// half-widths), and the key of each waypoint into it.
    ys: Vec<f64>,
    ykey: Vec<usize>,
    /// Per distinct `y`: the row range its discs may touch and where its half-widths start.
    yrows: Vec<Option<(usize, usize)>>,
    yoff: Vec<usize>,
    /// Half-width `sqrt(r^2 - dy^2)` of the disc in each row of the range (`-1`: row missed).
    hs: Vec<f64>,
    /// Column span of every waypoint's disc in each row of its row range, flat (an empty span is
    /// stored as `(1, 0)`), and where each waypoint's spans start.
    wspans: Vec<(usize, usize)>,
    wspan_off: Vec<usize>,
    /// Whether each waypoint equals the one before it on its path (then it shares its spans).
    wsame: Vec<bool>,
    /// Bitmap of the covered columns of one row of the window.
    bits: Vec<u64>,
    /// Weights over the agent's window (0 outside `G`).
    weights: Vec<f64>,
    /// Fixed-point prefix sums of the weights per window row (`bw + 1` per row).
    prefix: Vec<i128>,
    /// Set when a value read is invalid (negative, NaN or infinite).
    bad: bool,
}

/// Sets bits `a..=b` of a multi-word bitmap.
#[inline(always)]
fn set_bits(bits: &mut [u64], a: usize, b: usize) {
    let (wa, wb) = (a / 64, b / 64);
    if wa == wb {
        // The common case (windows up to 64 columns): one word.
        if let Some(word) = bits.get_mut(wa) {
            *word |= (u64::MAX >> (63 - b % 64)) & (u64::MAX << (a % 64));
        }
        return;
    }
    for (wi, word) in bits.iter_mut().enumerate().take(wb + 1).skip(wa) {
        let lo = if wi == wa { a % 64 } else { 0 };
        let hi = if wi == wb { b % 64 } else { 63 };
        *word |= (u64::MAX >> (63 - hi)) & (u64::MAX << lo);
    }
}

/// Scores of one agent's 8 paths, appended to `out`; `work.bad` is set when a value read is
/// invalid.
///
/// Each disc's covered columns per row come from [`span_at`] (the exact test of
/// [`crate::footprint`]); the union of a path's discs is a bitmap per row of the agent's window
/// (the bounding box of all spans), and the weights of its set bits are added in ascending
/// column order, rows ascending: exactly the cells of the union, each once, in ascending flat
/// index order (cells outside `G` weigh `+0.0`, which leaves the non-negative sum unchanged).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn agent_scores(
    grid: &GridRef<'_>,
    f: &PathMiFields<'_>,
    prm: &PathMiParams,
    dirs: &[[f64; 2]],
    service: Option<(&[f64], f64)>,
    p: &Point2<f64>,
    b: &[f64; 4],
    work: &mut Work,
    out: &mut Vec<f64>,
) {
    let r = prm.r_c;
    let rr = r * r;
    let gx = grid.gx();
    work.waypoints.clear();
    for dir in dirs {
        work.waypoints
            .extend((1..=prm.l).map(|l| waypoint(p, dir, l, prm.d_max, b)));
    }
    // Row half-widths, once per distinct y.
    work.ys.clear();
    work.ykey.clear();
    work.yrows.clear();
    work.yoff.clear();
    work.hs.clear();
    for w in &work.waypoints {
        let key = match work.ys.iter().position(|&y| y.to_bits() == w.y.to_bits()) {
            Some(k) => k,
            None => {
                work.ys.push(w.y);
                let rows = disc_rows(grid, w, r);
                work.yrows.push(rows);
                work.yoff.push(work.hs.len());
                if let Some((a, b)) = rows {
                    for iy in a..=b {
                        let cy = grid.centre_y(iy);
                        let dy2 = (cy - w.y) * (cy - w.y);
                        work.hs
                            .push(if dy2 > rr { -1.0 } else { (rr - dy2).sqrt() });
                    }
                }
                work.ys.len() - 1
            }
        };
        work.ykey.push(key);
    }
    // Spans of every waypoint's disc, and the window.
    work.wspans.clear();
    work.wspan_off.clear();
    work.wsame.clear();
    let mut bb: Option<(usize, usize, usize, usize)> = None;
    for (wi, (w, &key)) in work.waypoints.iter().zip(&work.ykey).enumerate() {
        // A waypoint equal to the one before it on the same path (clipped at the bounds, or
        // hovering) shares its spans.
        let same = wi % prm.l != 0
            && wi
                .checked_sub(1)
                .and_then(|j| work.waypoints.get(j))
                .is_some_and(|v| v.x.to_bits() == w.x.to_bits() && v.y.to_bits() == w.y.to_bits());
        work.wsame.push(same);
        if same {
            let prev = work.wspan_off.last().copied().unwrap_or(work.wspans.len());
            work.wspan_off.push(prev);
            continue;
        }
        work.wspan_off.push(work.wspans.len());
        let (Some(&Some((a, b))), Some(&off)) = (work.yrows.get(key), work.yoff.get(key)) else {
            continue;
        };
        let sane = disc_is_sane(grid, w, rr);
        let hs = work.hs.get(off..off + (b - a + 1)).unwrap_or(&[]);
        for (iy, &h) in (a..=b).zip(hs) {
            let span = if h < 0.0 {
                None
            } else {
                span_at_with(grid, w, rr, grid.centre_y(iy), h, sane)
            };
            match span {
                Some((x0, x1)) => {
                    work.wspans.push((x0, x1));
                    bb = Some(match bb {
                        None => (iy, iy, x0, x1),
                        Some((y0, y1, c0, c1)) => (y0.min(iy), y1.max(iy), c0.min(x0), c1.max(x1)),
                    });
                }
                None => work.wspans.push((1, 0)),
            }
        }
    }
    let Some((by0, by1, bx0, bx1)) = bb else {
        out.extend(dirs.iter().map(|_| 0.0));
        return;
    };
    let bw = bx1 - bx0 + 1;
    let bh = by1 - by0 + 1;
    // Weights over the window, row by row (0 outside G and for invalid values).
    work.weights.clear();
    work.weights.resize(bw * bh, 0.0);
    let (omega, s_max) = (prm.omega_s, prm.s_max);
    let valid = |v: f64| (0.0..f64::INFINITY).contains(&v);
    let mut bad = false;
    let mut w_max = 0.0f64;
    for (iy, wrow) in (by0..=by1).zip(work.weights.chunks_exact_mut(bw)) {
        let k0 = iy * gx + bx0;
        let (Some(var), Some(vis), Some(st), Some(mask)) = (
            f.var.get(k0..k0 + bw),
            f.visits.get(k0..k0 + bw),
            f.staleness.get(k0..k0 + bw),
            grid.mask().get(k0..k0 + bw),
        ) else {
            bad = true;
            continue;
        };
        for ((((wk, &v), &n), &s), &m) in wrow.iter_mut().zip(var).zip(vis).zip(st).zip(mask) {
            let wv = (1.0 / (1.0 + n) + omega * (s / s_max).min(1.0)) * v;
            let ok = valid(v) & valid(n) & valid(s);
            *wk = if m & ok { wv } else { 0.0 };
            bad |= m & !ok;
            w_max = w_max.max(*wk); // NaN never wins; +inf does (then `exact` is off)
        }
    }
    work.bad |= bad;
    // Exact fixed-point prefix sums per window row: q = trunc(weight * 2^e) as an integer with
    // the largest weight near 2^100, so any union sums exactly (order-free: paths over the same
    // multiset of weights tie exactly) and the result is the correctly rounded sum of the q.
    let e = fixed_point_exponent(w_max);
    let (scale, unscale) = (pow2(e), pow2(-e));
    work.prefix.clear();
    work.prefix.reserve(bh * (bw + 1));
    for wrow in work.weights.chunks_exact(bw) {
        let mut acc: i128 = 0;
        work.prefix.push(0);
        for &wk in wrow {
            acc = acc.wrapping_add(to_fixed(wk * scale));
            work.prefix.push(acc);
        }
    }
    // Per path: the union bitmap of its rows, runs of set bits summed by prefix differences
    // (or, if a weight overflowed to infinity, by adding the weights in ascending order).
    let exact = w_max.is_finite();
    let nw = bw.div_ceil(64);
    work.bits.clear();
    work.bits.resize(nw * bh, 0);
    let Work {
        yrows,
        ykey,
        wspans,
        wspan_off,
        wsame,
        bits,
        prefix,
        weights,
        ..
    } = work;
    let first = out.len();
    for d in 0..dirs.len() {
        bits.fill(0);
        let (mut ylo, mut yhi) = (usize::MAX, 0);
        for wi in d * prm.l..(d + 1) * prm.l {
            if wsame.get(wi).copied().unwrap_or(false) {
                continue; // the same disc as the waypoint before: already in the bitmap
            }
            let Some((a, b)) = ykey.get(wi).and_then(|&k| yrows.get(k).copied().flatten()) else {
                continue;
            };
            let Some(spans) = wspan_off
                .get(wi)
                .and_then(|&o| wspans.get(o..o + (b - a + 1)))
            else {
                continue;
            };
            for (iy, &(x0, x1)) in (a..=b).zip(spans) {
                if x0 <= x1 {
                    let ry = iy - by0;
                    if let Some(row) = bits.get_mut(ry * nw..(ry + 1) * nw) {
                        set_bits(row, x0 - bx0, x1 - bx0);
                    }
                    ylo = ylo.min(ry);
                    yhi = yhi.max(ry);
                }
            }
        }
        let mut total: i128 = 0;
        let mut acc = 0.0;
        for ry in ylo..=yhi {
            let (Some(row), Some(prow), Some(wrow)) = (
                bits.get(ry * nw..(ry + 1) * nw),
                prefix.get(ry * (bw + 1)..(ry + 1) * (bw + 1)),
                weights.get(ry * bw..(ry + 1) * bw),
            ) else {
                continue;
            };
            let mut add_run = |s0: usize, end: usize| {
                if exact {
                    let at = |c: usize| prow.get(c).copied().unwrap_or(0);
                    total = total.wrapping_add(at(end).wrapping_sub(at(s0)));
                } else {
                    acc = wrow
                        .get(s0..end)
                        .unwrap_or(&[])
                        .iter()
                        .fold(acc, |a, &v| a + v);
                }
            };
            // Runs [start, end) of set bits, across words.
            let mut start: Option<usize> = None;
            for (wi, &word) in row.iter().enumerate() {
                let base = wi * 64;
                let mut pos = 0u32;
                while pos < 64 {
                    match start {
                        Some(s0) => {
                            let zeros = !word >> pos;
                            if zeros == 0 {
                                break; // the run goes on into the next word
                            }
                            pos += zeros.trailing_zeros();
                            add_run(s0, base + pos as usize);
                            start = None;
                        }
                        None => {
                            let ones = word >> pos;
                            if ones == 0 {
                                break;
                            }
                            pos += ones.trailing_zeros();
                            start = Some(base + pos as usize);
                        }
                    }
                }
            }
            if let Some(s0) = start {
                add_run(s0, bw);
            }
        }
        out.push(if exact { total as f64 * unscale } else { acc });
    }
    if let Some((u, coef)) = service {
        let window = Window { by0, by1, bx0, bw };
        work.bad |= add_service(grid, f, u, coef, prm.l, &window, work, &mut out[first..]);
    }
}

/// The agent's window: rows `by0..=by1`, columns `bx0..bx0 + bw`.
struct Window {
    by0: usize,
    by1: usize,
    bx0: usize,
    bw: usize,
}

/// Adds `coef * sum_{l=1..L} sum_{c in footprint(waypoint l)} E[rho_c]` to each candidate's
/// score (`scores`, one per candidate, waypoints direction-major in `work`), with
/// `E[rho_c] = exp(clamp(u_c + var_c / 2))` on `G` (0 outside). Each waypoint's disc is summed
/// on its own (rows ascending, columns ascending), the waypoints in order `l = 1..L`. Returns
/// `true` if a value read is invalid (`u` not finite, `var` not finite and `>= 0`).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn add_service(
    grid: &GridRef<'_>,
    f: &PathMiFields<'_>,
    u: &[f64],
    coef: f64,
    l: usize,
    win: &Window,
    work: &mut Work,
    scores: &mut [f64],
) -> bool {
    let gx = grid.gx();
    let (bw, bx0) = (win.bw, win.bx0);
    let mut bad = false;
    let erho = &mut work.weights; // reused: the PathMI weights are not needed any more
    erho.clear();
    erho.resize(bw * (win.by1 - win.by0 + 1), 0.0);
    for (iy, row) in (win.by0..=win.by1).zip(erho.chunks_exact_mut(bw)) {
        let k0 = iy * gx + bx0;
        let (Some(ur), Some(vr), Some(mr)) = (
            u.get(k0..k0 + bw),
            f.var.get(k0..k0 + bw),
            grid.mask().get(k0..k0 + bw),
        ) else {
            bad = true;
            continue;
        };
        for (((e, &uk), &vk), &m) in row.iter_mut().zip(ur).zip(vr).zip(mr) {
            let ok = uk.is_finite() & (0.0..f64::INFINITY).contains(&vk);
            *e = if m & ok {
                clamp_u(uk + vk / 2.0).exp()
            } else {
                0.0
            };
            bad |= m & !ok;
        }
    }
    let Work {
        yrows,
        ykey,
        wspans,
        wspan_off,
        weights: erho,
        ..
    } = work;
    for (d, score) in scores.iter_mut().enumerate() {
        let mut total = 0.0;
        for wi in d * l..(d + 1) * l {
            let Some((a, b)) = ykey.get(wi).and_then(|&k| yrows.get(k).copied().flatten()) else {
                continue;
            };
            let Some(spans) = wspan_off
                .get(wi)
                .and_then(|&o| wspans.get(o..o + (b - a + 1)))
            else {
                continue;
            };
            let mut disc = 0.0;
            for (iy, &(x0, x1)) in (a..=b).zip(spans) {
                if x0 <= x1 {
                    let at = (iy - win.by0) * bw;
                    let cells = erho.get(at + x0 - bx0..=at + x1 - bx0).unwrap_or(&[]);
                    disc = cells.iter().fold(disc, |acc, &v| acc + v);
                }
            }
            total += disc;
        }
        *score += coef * total;
    }
    bad
}

/// Exponent `e` of the fixed-point scale `2^e` for weights up to `w_max`: the largest weight
/// maps near `2^100`, so a window of up to `2^26` cells sums without overflow in `i128`.
fn fixed_point_exponent(w_max: f64) -> i32 {
    if !(w_max > 0.0 && w_max.is_finite()) {
        return 0;
    }
    // Binary exponent of w_max (normal numbers; subnormal ones are treated as 2^-1023).
    let ex = ((w_max.to_bits() >> 52) & 0x7ff) as i32 - 1023;
    (100 - ex).clamp(-1000, 1000)
}

/// `2^e` for `|e| <= 1022`, exactly.
fn pow2(e: i32) -> f64 {
    f64::from_bits(((e.clamp(-1022, 1023) + 1023) as u64) << 52)
}

/// `trunc(x)` as an integer for `0 <= x < 2^104` (exact for integral `x`; saturating beyond,
/// 0 for NaN or negative values).
#[inline(always)]
fn to_fixed(x: f64) -> i128 {
    const TWO52: f64 = 4_503_599_627_370_496.0;
    // i64 conversions (one instruction each); both parts are below 2^52.
    let hi = ((x * (1.0 / TWO52)) as i64).clamp(0, 1 << 52);
    let lo = ((x - hi as f64 * TWO52) as i64).clamp(0, 1 << 52);
    (i128::from(hi) << 52) + i128::from(lo)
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
    scores_with(grid, fields, positions, bounds, params, &DIRECTIONS, None)
}

/// Parameters of the service-aware PathMI (`pathmi_service`): the expected service along a path
/// is weighted by `service_weight * w1 * n_s * pi_req` (in that order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServiceParams {
    /// Weight of the expected service, `>= 0` (0: PathMI's scores, plus the hover column).
    pub service_weight: f64,
    /// Service weight of the reward (eq. reward), `>= 0`.
    pub w1: f64,
    /// Sampling trials per cell and step, `>= 0`.
    pub n_s: f64,
    /// Request probability, `>= 0`.
    pub pi_req: f64,
    /// Adds a ninth candidate that hovers: all its waypoints at `clip(p, bounds)`.
    pub hover: bool,
}

impl ServiceParams {
    /// Checks every range; the error names the parameter.
    pub fn validate(&self) -> Result<()> {
        check_nonneg("service_weight", self.service_weight)?;
        check_nonneg("w1", self.w1)?;
        check_nonneg("n_s", self.n_s)?;
        check_nonneg("pi_req", self.pi_req)
    }

    /// The candidate directions: [`DIRECTIONS`], then `[0, 0]` with `hover`.
    pub fn directions(&self) -> &'static [[f64; 2]] {
        if self.hover {
            &SERVICE_DIRECTIONS
        } else {
            &DIRECTIONS
        }
    }
}

/// [`DIRECTIONS`] and the hover candidate (zero motion), last.
pub const SERVICE_DIRECTIONS: [[f64; 2]; N_DIRECTIONS + 1] = [
    [1.0, 0.0],
    [-1.0, 0.0],
    [0.0, 1.0],
    [0.0, -1.0],
    [1.0, 1.0],
    [1.0, -1.0],
    [-1.0, 1.0],
    [-1.0, -1.0],
    [0.0, 0.0],
];

/// Service-aware PathMI scores, `N * K` values row-major, `K = 8` (or 9 with `hover`, the hover
/// candidate last): PathMI's score plus
/// `service_weight * w1 * n_s * pi_req * sum_{l=1..L} sum_{c in footprint(waypoint l)} E[rho_c]`
/// with `E[rho_c] = exp(clamp(u_c + var_c / 2, -U_BOUND, U_BOUND))` over the cells of `G` (the
/// per-waypoint sum: the service reward is earned at every step). `service_weight = 0` skips
/// the service term, so without `hover` the result is [`pathmi_scores`] bit for bit. `u` must be
/// finite on the cells of `G` the paths read.
pub fn pathmi_service_scores(
    grid: &GridRef<'_>,
    fields: &PathMiFields<'_>,
    u: &[f64],
    positions: &[[f64; 2]],
    bounds: &[[f64; 4]],
    params: &PathMiParams,
    service: &ServiceParams,
) -> Result<Vec<f64>> {
    service.validate()?;
    check_shape("u", u.len(), grid.gy(), grid.gx())?;
    let coef = service.service_weight * service.w1 * service.n_s * service.pi_req;
    let svc = (service.service_weight > 0.0).then_some((u, coef));
    let dirs = service.directions();
    scores_with(grid, fields, positions, bounds, params, dirs, svc)
}

fn check_u(grid: &GridRef<'_>, u: &[f64]) -> Result<()> {
    for (k, (&v, &m)) in u.iter().zip(grid.mask()).enumerate() {
        if m && !v.is_finite() {
            return Err(Error::bad_value("u", "must be finite", k, v));
        }
    }
    Ok(())
}

multiversion! {
    /// Scores of the candidates `dirs` for every agent (with the service term if `service`), on
    /// the instruction set of [`crate::simd::level`].
    fn scores_with<'a>(
        grid: &GridRef<'a>,
        fields: &PathMiFields<'a>,
        positions: &[[f64; 2]],
        bounds: &[[f64; 4]],
        params: &PathMiParams,
        dirs: &[[f64; 2]],
        service: Option<(&[f64], f64)>,
    ) -> Result<Vec<f64>> {
        scores_body(grid, fields, positions, bounds, params, dirs, service)
    }
}

/// The body of `scores_with`, inlined into each instruction-set copy.
#[inline(always)]
fn scores_body(
    grid: &GridRef<'_>,
    fields: &PathMiFields<'_>,
    positions: &[[f64; 2]],
    bounds: &[[f64; 4]],
    params: &PathMiParams,
    dirs: &[[f64; 2]],
    service: Option<(&[f64], f64)>,
) -> Result<Vec<f64>> {
    params.validate()?;
    let (gy, gx) = (grid.gy(), grid.gx());
    check_shape("var", fields.var.len(), gy, gx)?;
    check_shape("visits", fields.visits.len(), gy, gx)?;
    check_shape("staleness", fields.staleness.len(), gy, gx)?;
    let points = check_agents(positions, bounds)?;
    let n_wp = dirs.len() * params.l;
    let mut work = Work {
        waypoints: Vec::with_capacity(n_wp),
        ys: Vec::with_capacity(n_wp),
        ykey: Vec::with_capacity(n_wp),
        yrows: Vec::with_capacity(n_wp),
        yoff: Vec::with_capacity(n_wp),
        hs: Vec::new(),
        wspans: Vec::new(),
        wspan_off: Vec::with_capacity(n_wp),
        wsame: Vec::with_capacity(n_wp),
        bits: Vec::new(),
        weights: Vec::new(),
        prefix: Vec::new(),
        bad: false,
    };
    let mut scores = Vec::with_capacity(points.len() * dirs.len());
    for (p, b) in points.iter().zip(bounds) {
        agent_scores(
            grid,
            fields,
            params,
            dirs,
            service,
            p,
            b,
            &mut work,
            &mut scores,
        );
    }
    if work.bad {
        check_fields(grid, fields)?;
        if let Some((u, _)) = service {
            check_u(grid, u)?;
        }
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
    Ok(actions_of(
        &scores,
        &DIRECTIONS,
        positions,
        bounds,
        params.d_max,
    ))
}

/// Service-aware PathMI actions (see [`pathmi_service_scores`]): as [`pathmi_actions`] over the
/// 8 or 9 candidates; the hover candidate's action is the zero vector (for an agent inside its
/// bounds).
pub fn pathmi_service_actions(
    grid: &GridRef<'_>,
    fields: &PathMiFields<'_>,
    u: &[f64],
    positions: &[[f64; 2]],
    bounds: &[[f64; 4]],
    params: &PathMiParams,
    service: &ServiceParams,
) -> Result<Vec<[f64; 2]>> {
    let scores = pathmi_service_scores(grid, fields, u, positions, bounds, params, service)?;
    let dirs = service.directions();
    Ok(actions_of(&scores, dirs, positions, bounds, params.d_max))
}

/// Eq. (pathmi_action) for each agent's best candidate of `dirs` (argmax, ties to the first).
fn actions_of(
    scores: &[f64],
    dirs: &[[f64; 2]],
    positions: &[[f64; 2]],
    bounds: &[[f64; 4]],
    d_max: f64,
) -> Vec<[f64; 2]> {
    scores
        .chunks_exact(dirs.len())
        .zip(positions.iter().zip(bounds))
        .map(|(row, (p, b))| {
            let p = Point2::new(p[0], p[1]);
            let dir = dirs.get(best_direction(row)).copied().unwrap_or([0.0, 0.0]);
            let dp: Vector2<f64> = waypoint(&p, &dir, 1, d_max, b) - p;
            let a = dp / dp.norm().max(ACTION_EPS);
            [a.x.clamp(-1.0, 1.0), a.y.clamp(-1.0, 1.0)]
        })
        .collect()
}
