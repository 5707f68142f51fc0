//! The GMRF precision `Q = tau * I + beta * L_G` over the active cells.
//!
//! `L_G` is the 4-neighbour graph Laplacian of `G`: an edge joins two cells of `G` that share a
//! side, the diagonal is the degree within `G`. `Q` is stored twice: as a faer
//! [`SparseColMat`] (symmetric, full pattern, for the exact Cholesky solver and for inspection),
//! and as four neighbour slots per active cell for a fast branch-free matvec.

use faer::sparse::{SparseColMat, SparseColMatRef, Triplet};

use crate::error::{check_nonneg, check_positive, Error, Result};
use crate::grid::{Grid, NOT_ACTIVE};

/// The precision matrix of the GMRF prior over the active cells (in `Grid::active` order).
#[derive(Debug, Clone)]
pub struct Precision {
    tau: f64,
    beta: f64,
    /// `tau + beta * degree`, the diagonal of `Q`.
    diag: Vec<f64>,
    /// Neighbours of each active cell (active indices) in ascending flat order: up, left, right,
    /// down. A missing neighbour points at the cell itself.
    nbr: Vec<[u32; 4]>,
    degree: Vec<u8>,
    mat: SparseColMat<usize, f64>,
    /// Position of each diagonal entry in the value array of `mat`.
    diag_pos: Vec<usize>,
}

impl Precision {
    /// Builds `Q` for the operational grid of `grid` (`tau > 0`, `beta >= 0`).
    pub fn new(grid: &Grid, tau: f64, beta: f64) -> Result<Self> {
        check_positive("tau", tau)?;
        check_nonneg("beta", beta)?;
        let n = grid.n_active();
        if u32::try_from(n).is_err() {
            return Err(Error::invalid(
                "mask",
                "too many active cells (max 2^32 - 1)",
            ));
        }
        let gx = grid.gx();
        let gy = grid.gy();
        let index_of = grid.index_of();
        let lookup = |k: usize| index_of.get(k).copied().unwrap_or(NOT_ACTIVE);
        let mut nbr = Vec::with_capacity(n);
        let mut degree = Vec::with_capacity(n);
        let mut diag = Vec::with_capacity(n);
        let mut triplets = Vec::with_capacity(5 * n);
        for (i, &k) in grid.active().iter().enumerate() {
            let (iy, ix) = (k / gx, k % gx);
            let cand = [
                if iy > 0 { lookup(k - gx) } else { NOT_ACTIVE },
                if ix > 0 { lookup(k - 1) } else { NOT_ACTIVE },
                if ix + 1 < gx {
                    lookup(k + 1)
                } else {
                    NOT_ACTIVE
                },
                if iy + 1 < gy {
                    lookup(k + gx)
                } else {
                    NOT_ACTIVE
                },
            ];
            let mut slots = [i as u32; 4];
            let mut deg = 0u8;
            for (slot, &j) in slots.iter_mut().zip(cand.iter()) {
                if j != NOT_ACTIVE {
                    *slot = j as u32;
                    deg += 1;
                    triplets.push(Triplet::new(j, i, -beta));
                }
            }
            let d = tau + beta * f64::from(deg);
            triplets.push(Triplet::new(i, i, d));
            nbr.push(slots);
            degree.push(deg);
            diag.push(d);
        }
        let mat = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
            .map_err(|e| Error::Solver(format!("could not assemble Q: {e:?}")))?;
        let mut diag_pos = Vec::with_capacity(n);
        {
            let sym = mat.symbolic();
            let col_ptr = sym.col_ptr();
            let row_idx = sym.row_idx();
            for i in 0..n {
                let (lo, hi) = (col_ptr[i], col_ptr[i + 1]);
                let pos = row_idx[lo..hi]
                    .iter()
                    .position(|&r| r == i)
                    .ok_or_else(|| Error::Solver("Q has no diagonal entry".into()))?;
                diag_pos.push(lo + pos);
            }
        }
        Ok(Self {
            tau,
            beta,
            diag,
            nbr,
            degree,
            mat,
            diag_pos,
        })
    }

    /// Number of active cells (the order of `Q`).
    pub fn n(&self) -> usize {
        self.diag.len()
    }

    /// `tau`.
    pub fn tau(&self) -> f64 {
        self.tau
    }

    /// `beta`.
    pub fn beta(&self) -> f64 {
        self.beta
    }

    /// The diagonal of `Q`, `tau + beta * degree`.
    pub fn diag(&self) -> &[f64] {
        &self.diag
    }

    /// Degree of each active cell within `G` (0 to 4).
    pub fn degrees(&self) -> &[u8] {
        &self.degree
    }

    /// `Q` as a faer sparse matrix (symmetric, both triangles stored).
    pub fn matrix(&self) -> SparseColMatRef<'_, usize, f64> {
        self.mat.as_ref()
    }

    pub(crate) fn sparse(&self) -> &SparseColMat<usize, f64> {
        &self.mat
    }

    pub(crate) fn diag_positions(&self) -> &[usize] {
        &self.diag_pos
    }

    /// `(Q x)_i` for one active cell, with `x` of length [`Precision::n`].
    ///
    /// Computed as `(tau + 4 beta) x_i - beta * (x_up + x_left + x_right + x_down)` where a missing
    /// neighbour slot holds `x_i` itself, which equals `(tau + beta deg) x_i - beta * sum`.
    #[inline(always)]
    pub(crate) fn row_dot(&self, c_self: f64, i: usize, x: &[f64]) -> f64 {
        let [a, b, c, d] = self.nbr[i];
        c_self * x[i] - self.beta * (x[a as usize] + x[b as usize] + x[c as usize] + x[d as usize])
    }

    /// The constant `tau + 4 beta` used by [`Precision::row_dot`].
    #[inline]
    pub(crate) fn c_self(&self) -> f64 {
        self.tau + 4.0 * self.beta
    }

    /// `out = Q x` (serial). Both slices must have length [`Precision::n`].
    pub fn matvec(&self, x: &[f64], out: &mut [f64]) -> Result<()> {
        let n = self.n();
        if x.len() != n {
            return Err(Error::Length {
                name: "x".into(),
                expected: n,
                got: x.len(),
            });
        }
        if out.len() != n {
            return Err(Error::Length {
                name: "out".into(),
                expected: n,
                got: out.len(),
            });
        }
        let c = self.c_self();
        for (i, o) in out.iter_mut().enumerate() {
            *o = self.row_dot(c, i, x);
        }
        Ok(())
    }
}
