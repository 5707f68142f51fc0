//! The whole environment step (paper Algorithm 1, inner loop) around the belief step.
//!
//! [`EnvStep`] holds the grid with its cell size, the agents' subregions `A_i` and their cells
//! `G_i`, the step's parameters and all per-step scratch. A step is two calls, with the sensing
//! counts drawn in between by the caller (so a random stream outside the core stays the same):
//!
//! 1. [`EnvStep::sense`]: clip the actions and move, eqs. (action_mapping), (position_update);
//!    footprints `C_i(t)`, eq. (coverage_footprint); overlap counts `m_c`; exposure `C(t)`.
//!    [`EnvStep::covered`] then lists the covered cells (ascending flat indices), one count per
//!    cell is to be drawn, eq. (observation_model).
//! 2. [`EnvStep::update`]: the counts in, the belief step ([`Belief::step`]), the reward terms
//!    of eqs. (service_reward), (explore_reward), (overlap_penalty) and the travel distance, the
//!    coverage bookkeeping of eq. (coverage_progress) and the belief summary `phi` of eq.
//!    (state_space).
//!
//! **Summation order.** The reward terms are sums over the covered cells (resp. the cells with
//! `m_c >= 2`, the agents) in ascending order, added by [`numpy_sum`]: the pairwise order of
//! NumPy's `ndarray.sum` on a contiguous float64 array, so the terms equal those of the NumPy
//! reference bit for bit. The order is fixed by the data's length alone (no thread count or
//! instruction set enters), and nothing here runs on the pool except the belief step itself.

use std::str::FromStr;

use nalgebra::Point2;

use crate::belief::Belief;
use crate::error::{check_nonneg, check_positive, check_shape, Error, Result};
use crate::footprint::{check_point, disc_cells_into};
use crate::grid::Grid;

/// The overlap penalty of eq. (overlap_penalty), and its documented alternatives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OverlapPenalty {
    /// `sum_{m_c >= 2} (1 - var~_c / sigma2_max)` (the paper).
    Variance,
    /// One per cell with `m_c >= 2`.
    Fixed,
    /// No penalty.
    None,
}

impl FromStr for OverlapPenalty {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "variance" => Ok(Self::Variance),
            "fixed" => Ok(Self::Fixed),
            "none" => Ok(Self::None),
            other => Err(Error::invalid(
                "overlap_penalty",
                format!("expected 'variance', 'fixed' or 'none', got {other:?}"),
            )),
        }
    }
}

/// The step's scalar parameters (the belief's are the belief's own).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepParams {
    /// Largest move per step along each axis (metres), `>= 0`.
    pub d_max: f64,
    /// Sensing radius (metres), `> 0`.
    pub r_c: f64,
    /// Step duration: the travel term is `delta_t` times the distance flown, `>= 0`.
    pub delta_t: f64,
    /// The overlap penalty.
    pub overlap: OverlapPenalty,
}

/// What [`EnvStep::update`] returns: the unscaled reward terms and the bookkeeping counts.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// `N_req = sum_{c in C(t)} y_c`, eqs. (total_requests), (service_reward).
    pub service: f64,
    /// `sum_{c in C(t)} (var~_c - var+_c)`, eq. (explore_reward).
    pub explore: f64,
    /// The overlap penalty (eq. overlap_penalty in the configured mode).
    pub overlap: f64,
    /// `delta_t * sum_i ||p_i(t+1) - p_i(t)||`.
    pub travel: f64,
    /// Cells with `m_c >= 2`, whatever the penalty mode.
    pub overlap_cells: usize,
    /// Per agent, the cells of its own `G_i` it saw for the first time this episode.
    pub fresh: Vec<usize>,
    /// Cells of `G` seen for the first time this episode (by any agent).
    pub fresh_any: usize,
    /// `(mean exp(u), mean var, mean visits)` over `G` after the step ([`Belief::summary`]).
    pub summary: (f64, f64, f64),
}

/// NumPy's `np.clip` on floats: `min(max(x, lo), hi)` with `max(a, b) = a > b ? a : b` and
/// `min(a, b) = a < b ? a : b` (so signed zeros come out as in NumPy; `x` is never NaN here).
#[inline]
fn np_clip(x: f64, lo: f64, hi: f64) -> f64 {
    let m = if x > lo { x } else { lo };
    if m < hi {
        m
    } else {
        hi
    }
}

/// The sum of `a` in NumPy's order (`0.0 + pairwise(a)`, as `ndarray.sum` of a contiguous
/// float64 array): fewer than 8 values one by one; up to 128 in 8 accumulators (element `j`
/// into `j % 8`, combined as `((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))`, then the rest
/// one by one); longer halves split at a multiple of 8 below `n / 2`, summed recursively.
pub fn numpy_sum(a: &[f64]) -> f64 {
    0.0 + pairwise(a)
}

fn pairwise(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        a.iter().fold(0.0, |s, &x| s + x)
    } else if n <= 128 {
        let mut r = [0.0; 8];
        r.copy_from_slice(&a[..8]);
        let whole = n - n % 8;
        for block in a[8..whole].chunks_exact(8) {
            for (rj, &x) in r.iter_mut().zip(block) {
                *rj += x;
            }
        }
        let res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        a[whole..].iter().fold(res, |s, &x| s + x)
    } else {
        let half = n / 2;
        let n2 = half - half % 8;
        pairwise(&a[..n2]) + pairwise(&a[n2..])
    }
}

/// The environment step around a [`Belief`] (see the module docs).
#[derive(Debug)]
pub struct EnvStep {
    grid: Grid,
    lo: Vec<[f64; 2]>,
    hi: Vec<[f64; 2]>,
    /// `G_i` of every agent, `N * gy * gx` (agent-major).
    regions: Vec<bool>,
    params: StepParams,
    old: Vec<[f64; 2]>,
    positions: Vec<[f64; 2]>,
    footprints: Vec<Vec<usize>>,
    m: Vec<u32>,
    covered: Vec<usize>,
    multi: Vec<usize>,
    y: Vec<f64>,
    exposure: Vec<bool>,
    var_pred: Vec<f64>,
    var_post: Vec<f64>,
    terms: Vec<f64>,
    /// `true` between [`EnvStep::sense`] and [`EnvStep::update`].
    sensed: bool,
}

impl EnvStep {
    /// An env step over `grid` (its cell size is the env's `delta`) for `N = lo.len()` agents with
    /// subregions `[lo_i, hi_i]` (`(xmin, ymin)`, `(xmax, ymax)` in metres, `lo <= hi`) and own
    /// cells `regions` (`N * gy * gx`, agent-major).
    pub fn new(
        grid: Grid,
        lo: &[[f64; 2]],
        hi: &[[f64; 2]],
        regions: &[bool],
        params: StepParams,
    ) -> Result<Self> {
        let n = lo.len();
        if n == 0 {
            return Err(Error::invalid("lo", "must hold at least one agent"));
        }
        if hi.len() != n {
            return Err(Error::Length {
                name: "hi".to_owned(),
                expected: n,
                got: hi.len(),
            });
        }
        for (i, (l, h)) in lo.iter().zip(hi).enumerate() {
            let ok = (0..2).all(|k| l[k].is_finite() && h[k].is_finite() && l[k] <= h[k]);
            if !ok {
                return Err(Error::invalid(
                    &format!("bounds[{i}]"),
                    format!("must be finite with lo <= hi (got {l:?}, {h:?})"),
                ));
            }
        }
        let cells = grid.n_cells();
        if Some(regions.len()) != n.checked_mul(cells) {
            return Err(Error::Length {
                name: "regions".to_owned(),
                expected: n.saturating_mul(cells),
                got: regions.len(),
            });
        }
        check_nonneg("d_max", params.d_max)?;
        check_positive("r_c", params.r_c)?;
        check_nonneg("delta_t", params.delta_t)?;
        Ok(Self {
            lo: lo.to_vec(),
            hi: hi.to_vec(),
            regions: regions.to_vec(),
            params,
            old: vec![[0.0; 2]; n],
            positions: vec![[0.0; 2]; n],
            footprints: vec![Vec::new(); n],
            m: vec![0; cells],
            covered: Vec::new(),
            multi: Vec::new(),
            y: vec![0.0; cells],
            exposure: vec![false; cells],
            var_pred: vec![0.0; cells],
            var_post: vec![0.0; cells],
            terms: Vec::new(),
            sensed: false,
            grid,
        })
    }

    /// Number of agents.
    pub fn n_agents(&self) -> usize {
        self.lo.len()
    }

    /// The grid (with the env's cell size).
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Part 1 of the step, from the positions `p_i(t)` and the raw actions (`N` each).
    pub fn sense(&mut self, positions: &[[f64; 2]], actions: &[[f64; 2]]) -> Result<()> {
        self.sensed = false;
        let n = self.n_agents();
        for (name, got) in [("positions", positions.len()), ("action", actions.len())] {
            if got != n {
                return Err(Error::Length {
                    name: name.to_owned(),
                    expected: n,
                    got,
                });
            }
        }
        for (i, p) in positions.iter().enumerate() {
            check_point("positions", i, p)?;
        }
        if actions.iter().flatten().any(|v| v.is_nan()) {
            // +-inf is clipped to +-1 below, as np.clip does; only NaN stays non-finite
            return Err(Error::invalid("action", "must be finite"));
        }
        let d_max = self.params.d_max;
        for i in 0..n {
            let (p, a) = (positions[i], actions[i]);
            self.old[i] = p;
            for k in 0..2 {
                // eq. (action_mapping), then eq. (position_update) clipped to A_i
                let ak = np_clip(a[k], -1.0, 1.0);
                self.positions[i][k] = np_clip(p[k] + ak * d_max, self.lo[i][k], self.hi[i][k]);
            }
        }
        // eq. (coverage_footprint): C_i(t); overlap counts m_c; exposure C(t)
        for &k in &self.covered {
            self.m[k] = 0;
            self.exposure[k] = false;
            self.y[k] = 0.0;
        }
        let grid = self.grid.view();
        for (i, fp) in self.footprints.iter_mut().enumerate() {
            fp.clear();
            let [x, y] = self.positions[i];
            disc_cells_into(&grid, &Point2::new(x, y), self.params.r_c, fp);
            for &k in fp.iter() {
                if let Some(c) = self.m.get_mut(k) {
                    *c += 1;
                }
            }
        }
        self.covered.clear();
        self.multi.clear();
        for fp in &self.footprints {
            self.covered.extend_from_slice(fp);
        }
        self.covered.sort_unstable();
        self.covered.dedup();
        for &k in &self.covered {
            self.exposure[k] = true;
            if self.m[k] >= 2 {
                self.multi.push(k);
            }
        }
        self.sensed = true;
        Ok(())
    }

    /// The positions `p_i(t+1)` after [`EnvStep::sense`].
    pub fn positions(&self) -> &[[f64; 2]] {
        &self.positions
    }

    /// The footprints `C_i(t)` (flat indices, ascending) of the last [`EnvStep::sense`].
    pub fn footprints(&self) -> &[Vec<usize>] {
        &self.footprints
    }

    /// The covered cells `C(t)` (ascending flat indices) of the last [`EnvStep::sense`].
    pub fn covered(&self) -> &[usize] {
        &self.covered
    }

    /// `m_c` on the full grid for the last [`EnvStep::sense`].
    pub fn overlap_counts(&self) -> &[u32] {
        &self.m
    }

    /// `(var~, var+)` of the last [`EnvStep::update`] on the full grid.
    pub fn variances(&self) -> (&[f64], &[f64]) {
        (&self.var_pred, &self.var_post)
    }

    /// `(var~, var+, m_c)` at the covered cells (in [`EnvStep::covered`] order) of the last
    /// [`EnvStep::update`].
    pub fn covered_fields(&self) -> (Vec<f64>, Vec<f64>, Vec<u32>) {
        let at = |v: &[f64], k: usize| v.get(k).copied().unwrap_or(f64::NAN);
        let cov = &self.covered;
        (
            cov.iter().map(|&k| at(&self.var_pred, k)).collect(),
            cov.iter().map(|&k| at(&self.var_post, k)).collect(),
            cov.iter()
                .map(|&k| self.m.get(k).copied().unwrap_or(0))
                .collect(),
        )
    }

    /// Part 2 of the step: `counts` are the `y_c` of the covered cells (in [`EnvStep::covered`]
    /// order, finite and `>= 0`). `visited` (`N * gy * gx`, agent-major) and `seen` (`gy * gx`)
    /// are the episode's coverage marks, updated in place.
    pub fn update(
        &mut self,
        belief: &mut Belief,
        counts: &[f64],
        visited: &mut [bool],
        seen: &mut [bool],
    ) -> Result<StepOutcome> {
        if !self.sensed {
            return Err(Error::invalid(
                "counts",
                "no sensed step to complete (sense first)",
            ));
        }
        let (gy, gx) = self.grid.shape();
        if belief.shape() != (gy, gx) {
            let (by, bx) = belief.shape();
            return Err(Error::invalid(
                "belief",
                format!("grid ({by}, {bx}) differs from the env's ({gy}, {gx})"),
            ));
        }
        if counts.len() != self.covered.len() {
            return Err(Error::Length {
                name: "counts".to_owned(),
                expected: self.covered.len(),
                got: counts.len(),
            });
        }
        let n = self.n_agents();
        let cells = self.grid.n_cells();
        if visited.len() != self.regions.len() {
            return Err(Error::Length {
                name: "visited".to_owned(),
                expected: self.regions.len(),
                got: visited.len(),
            });
        }
        check_shape("seen", seen.len(), gy, gx)?;
        for (&k, &c) in self.covered.iter().zip(counts) {
            if !(c.is_finite() && c >= 0.0) {
                return Err(Error::bad_value("counts", "must be finite and >= 0", k, c));
            }
            self.y[k] = c;
        }
        self.sensed = false;
        // belief step: variance predict, Laplace/Newton, variance update
        belief.step(
            &self.y,
            &self.exposure,
            &mut self.var_pred,
            &mut self.var_post,
        )?;
        let (vp, vq) = (&self.var_pred, &self.var_post);
        // eqs. (total_requests), (service_reward)
        let terms = &mut self.terms;
        terms.clear();
        terms.extend(self.covered.iter().map(|&k| self.y[k]));
        let service = numpy_sum(terms);
        // eq. (explore_reward)
        terms.clear();
        terms.extend(self.covered.iter().map(|&k| vp[k] - vq[k]));
        let explore = numpy_sum(terms);
        // eq. (overlap_penalty)
        let overlap = match self.params.overlap {
            OverlapPenalty::Variance => {
                let s2max = belief.params().sigma2_max;
                terms.clear();
                terms.extend(self.multi.iter().map(|&k| 1.0 - vp[k] / s2max));
                numpy_sum(terms)
            }
            OverlapPenalty::Fixed => self.multi.len() as f64,
            OverlapPenalty::None => 0.0,
        };
        terms.clear();
        terms.extend(self.positions.iter().zip(&self.old).map(|(p, o)| {
            let (dx, dy) = (p[0] - o[0], p[1] - o[1]);
            (0.0 + dx * dx + dy * dy).sqrt()
        }));
        let travel = self.params.delta_t * numpy_sum(terms);
        // eq. (coverage_progress): cells of G_i seen by agent i; cells of G seen by anyone
        let mut fresh = vec![0; n];
        for (i, fp) in self.footprints.iter().enumerate() {
            let base = i * cells;
            for &k in fp {
                if self.regions[base + k] && !visited[base + k] {
                    visited[base + k] = true;
                    fresh[i] += 1;
                }
            }
        }
        let mut fresh_any = 0;
        for &k in &self.covered {
            if !seen[k] {
                seen[k] = true;
                fresh_any += 1;
            }
        }
        Ok(StepOutcome {
            service,
            explore,
            overlap,
            travel,
            overlap_cells: self.multi.len(),
            fresh,
            fresh_any,
            summary: belief.summary(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::belief::BeliefParams;
    use crate::footprint::{coverage_counts, footprint_cells};

    /// A 20 x 30 grid of 10 m cells, two overlapping strips, a belief on the same mask.
    fn setup(overlap: OverlapPenalty) -> (EnvStep, Belief) {
        let (gy, gx, delta) = (20, 30, 10.0);
        let mask = vec![true; gy * gx];
        let lo = [[0.0, 0.0], [120.0, 0.0]];
        let hi = [[180.0, 200.0], [300.0, 200.0]];
        let mut regions = vec![false; 2 * gy * gx];
        for iy in 0..gy {
            for ix in 0..gx {
                let cx = (ix as f64 + 0.5) * delta;
                for (i, (l, h)) in lo.iter().zip(&hi).enumerate() {
                    regions[i * gy * gx + iy * gx + ix] = cx >= l[0] && cx <= h[0];
                }
            }
        }
        let params = StepParams {
            d_max: 15.0,
            r_c: 35.0,
            delta_t: 0.01,
            overlap,
        };
        let grid = Grid::new(gy, gx, delta, &mask).unwrap();
        let env = EnvStep::new(grid.clone(), &lo, &hi, &regions, params).unwrap();
        let belief = Belief::new(grid, BeliefParams::default()).unwrap();
        (env, belief)
    }

    #[test]
    fn numpy_sum_follows_the_pairwise_order() {
        // sequentially every +1 on 1e16 is a tie rounded back to 1e16; NumPy's 8 accumulators
        // add the ones among themselves first
        let mut a = vec![1.0; 16];
        a[0] = 1e16;
        assert_eq!(numpy_sum(&a), 1e16 + 14.0);
        assert_eq!(a.iter().fold(0.0, |s, &x| s + x), 1e16);
        // 136 values split at 64: the first half as above (1e16 + 56), the second exact (72)
        let mut b = vec![1.0; 136];
        b[0] = 1e16;
        assert_eq!(numpy_sum(&b), 1e16 + 128.0);
        // short sums are sequential; the empty sum is +0
        assert_eq!(numpy_sum(&[0.1, 0.2, 0.3]), 0.1 + 0.2 + 0.3);
        assert_eq!(numpy_sum(&[]).to_bits(), 0.0f64.to_bits());
        assert_eq!(numpy_sum(&[-0.0]).to_bits(), 0.0f64.to_bits());
        let ints: Vec<f64> = (0..1000).map(f64::from).collect();
        assert_eq!(numpy_sum(&ints), 499_500.0);
    }

    #[test]
    fn movement_is_clipped_to_the_action_box_and_the_subregion() {
        let (mut env, _) = setup(OverlapPenalty::Variance);
        let pos = [[170.0, 5.0], [150.0, 100.0]];
        env.sense(&pos, &[[f64::INFINITY, -3.0], [-0.5, 0.25]])
            .unwrap();
        // agent 0: x + 15 clipped to its xmax 180, y - 15 clipped to 0; agent 1 inside
        assert_eq!(env.positions(), &[[180.0, 0.0], [142.5, 103.75]]);
        let err = env.sense(&pos, &[[f64::NAN, 0.0], [0.0, 0.0]]).unwrap_err();
        assert_eq!(err.to_string(), "action: must be finite");
        let err = env.sense(&pos, &[[0.0, 0.0]]).unwrap_err();
        assert!(err.to_string().starts_with("action:"), "{err}");
    }

    #[test]
    fn footprints_overlap_counts_and_covered_cells() {
        let (mut env, _) = setup(OverlapPenalty::Variance);
        let pos = [[150.0, 100.0], [160.0, 100.0]];
        env.sense(&pos, &[[0.0, 0.0], [0.0, 0.0]]).unwrap();
        let owned = env.grid().clone();
        let grid = owned.view();
        let fps = footprint_cells(&grid, &pos, 35.0).unwrap();
        assert_eq!(env.footprints(), &fps[..]);
        let m = coverage_counts(&grid, &fps);
        assert_eq!(env.overlap_counts(), &m[..]);
        let want: Vec<usize> = (0..m.len()).filter(|&k| m[k] > 0).collect();
        assert_eq!(env.covered(), &want[..]);
        assert!(m.contains(&2));
        // a later step far away leaves no stale count behind
        env.sense(&[[20.0, 20.0], [280.0, 180.0]], &[[0.0, 0.0], [0.0, 0.0]])
            .unwrap();
        let fps = footprint_cells(&grid, env.positions(), 35.0).unwrap();
        assert_eq!(env.overlap_counts(), &coverage_counts(&grid, &fps)[..]);
    }

    #[test]
    fn update_equals_the_belief_step_and_the_terms_by_hand() {
        for mode in [
            OverlapPenalty::Variance,
            OverlapPenalty::Fixed,
            OverlapPenalty::None,
        ] {
            let (mut env, mut belief) = setup(mode);
            let (_, mut twin) = setup(mode);
            let cells = env.grid().n_cells();
            let mut visited = vec![false; 2 * cells];
            let mut seen = vec![false; cells];
            let pos = [[150.0, 100.0], [140.0, 95.0]];
            let act = [[0.5, -0.2], [1.0, 1.0]];
            env.sense(&pos, &act).unwrap();
            let cov = env.covered().to_vec();
            let counts: Vec<f64> = (0..cov.len()).map(|j| (j % 7) as f64).collect();
            let out = env
                .update(&mut belief, &counts, &mut visited, &mut seen)
                .unwrap();
            // the same belief step by hand
            let mut y = vec![0.0; cells];
            let mut e = vec![false; cells];
            for (&k, &c) in cov.iter().zip(&counts) {
                y[k] = c;
                e[k] = true;
            }
            let (mut vp, mut vq) = (vec![0.0; cells], vec![0.0; cells]);
            twin.step(&y, &e, &mut vp, &mut vq).unwrap();
            assert_eq!(env.variances(), (&vp[..], &vq[..]));
            assert_eq!(belief.u(), twin.u());
            assert_eq!(out.summary, twin.summary());
            let m = env.overlap_counts();
            let multi: Vec<usize> = cov.iter().copied().filter(|&k| m[k] >= 2).collect();
            assert_eq!(out.overlap_cells, multi.len());
            assert!(!multi.is_empty());
            let gather = |f: &dyn Fn(usize) -> f64, ks: &[usize]| -> Vec<f64> {
                ks.iter().map(|&k| f(k)).collect()
            };
            assert_eq!(out.service, numpy_sum(&counts));
            assert_eq!(out.explore, numpy_sum(&gather(&|k| vp[k] - vq[k], &cov)));
            let overlap = match mode {
                OverlapPenalty::Variance => numpy_sum(&gather(&|k| 1.0 - vp[k], &multi)),
                OverlapPenalty::Fixed => multi.len() as f64,
                OverlapPenalty::None => 0.0,
            };
            assert_eq!(out.overlap, overlap);
            let p = env.positions();
            let d: Vec<f64> = (0..2)
                .map(|i| ((p[i][0] - pos[i][0]).powi(2) + (p[i][1] - pos[i][1]).powi(2)).sqrt())
                .collect();
            assert_eq!(out.travel, 0.01 * (d[0] + d[1]));
            // coverage: every covered cell is new; own cells per agent
            assert_eq!(out.fresh_any, cov.len());
            assert_eq!(seen.iter().filter(|&&s| s).count(), cov.len());
            for (i, fp) in env.footprints().iter().enumerate() {
                let own = fp.iter().filter(|&&k| env.regions[i * cells + k]).count();
                assert_eq!(out.fresh[i], own);
            }
            // the same place again: nothing new
            let now = env.positions().to_vec();
            env.sense(&now, &[[0.0, 0.0], [0.0, 0.0]]).unwrap();
            let zeros = vec![0.0; env.covered().len()];
            let again = env
                .update(&mut belief, &zeros, &mut visited, &mut seen)
                .unwrap();
            assert_eq!((again.fresh_any, again.fresh.clone()), (0, vec![0, 0]));
            assert_eq!(again.travel, 0.0);
        }
    }

    #[test]
    fn bad_calls_are_errors_not_panics() {
        let (mut env, mut belief) = setup(OverlapPenalty::Variance);
        let cells = env.grid().n_cells();
        let (mut visited, mut seen) = (vec![false; 2 * cells], vec![false; cells]);
        let err = env
            .update(&mut belief, &[], &mut visited, &mut seen)
            .unwrap_err();
        assert!(err.to_string().starts_with("counts:"), "{err}");
        env.sense(&[[50.0, 50.0], [200.0, 50.0]], &[[0.0, 0.0], [0.0, 0.0]])
            .unwrap();
        let n = env.covered().len();
        let err = env
            .update(&mut belief, &vec![0.0; n + 1], &mut visited, &mut seen)
            .unwrap_err();
        assert!(err.to_string().starts_with("counts:"), "{err}");
        let mut bad = vec![0.0; n];
        bad[0] = -1.0;
        let err = env
            .update(&mut belief, &bad, &mut visited, &mut seen)
            .unwrap_err();
        assert!(err.to_string().starts_with("counts:"), "{err}");
        let err = env
            .update(&mut belief, &vec![0.0; n], &mut visited[..3], &mut seen)
            .unwrap_err();
        assert!(err.to_string().starts_with("visited:"), "{err}");
        let other = Grid::from_mask(2, 2, &[true; 4]).unwrap();
        let mut small = Belief::new(other, BeliefParams::default()).unwrap();
        let err = env
            .update(&mut small, &vec![0.0; n], &mut visited, &mut seen)
            .unwrap_err();
        assert!(err.to_string().starts_with("belief:"), "{err}");
        let err = env
            .sense(&[[f64::NAN, 0.0], [0.0, 0.0]], &[[0.0, 0.0], [0.0, 0.0]])
            .unwrap_err();
        assert!(err.to_string().starts_with("positions[0]"), "{err}");
        assert!("square".parse::<OverlapPenalty>().is_err());
        let grid = Grid::new(2, 2, 1.0, &[true; 4]).unwrap();
        let p = StepParams {
            d_max: 1.0,
            r_c: 1.0,
            delta_t: 0.0,
            overlap: OverlapPenalty::None,
        };
        let lo = [[1.0, 0.0]];
        let err = EnvStep::new(grid.clone(), &lo, &[[0.0, 1.0]], &[true; 4], p).unwrap_err();
        assert!(err.to_string().starts_with("bounds[0]"), "{err}");
        let err = EnvStep::new(grid, &lo, &[[2.0, 1.0]], &[true; 3], p).unwrap_err();
        assert!(err.to_string().starts_with("regions"), "{err}");
    }
}
