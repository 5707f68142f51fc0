//! The cell grid and the operational grid `G` (the cells where the mask is true).
//!
//! Conventions: arrays are `(gy, gx)` row-major, flat index `k = iy * gx + ix`; the centre of cell
//! `(iy, ix)` is `((ix + 0.5) * delta, (iy + 0.5) * delta)` metres, positions are `(x, y)`.

use nalgebra::Point2;

use crate::error::{check_positive, check_shape, Error, Result};

/// Marks a cell outside `G` in [`Grid::index_of`].
pub const NOT_ACTIVE: usize = usize::MAX;

/// A borrowed, validated view of a grid: shape, cell size and mask. Cheap to build (no
/// allocation), used by the footprint and PathMI routines.
#[derive(Debug, Clone, Copy)]
pub struct GridRef<'a> {
    gy: usize,
    gx: usize,
    delta: f64,
    inv_delta: f64,
    mask: &'a [bool],
}

impl<'a> GridRef<'a> {
    /// Validates `mask` (`gy * gx` values, at least one true) and `delta` (finite, `> 0`).
    pub fn new(gy: usize, gx: usize, delta: f64, mask: &'a [bool]) -> Result<Self> {
        check_shape("mask", mask.len(), gy, gx)?;
        check_positive("delta", delta)?;
        if !mask.iter().any(|&m| m) {
            return Err(Error::invalid(
                "mask",
                "must have at least one true cell (the operational grid is empty)",
            ));
        }
        Ok(Self {
            gy,
            gx,
            delta,
            inv_delta: 1.0 / delta,
            mask,
        })
    }

    /// `1 / delta`.
    #[inline]
    pub fn inv_delta(&self) -> f64 {
        self.inv_delta
    }

    /// Number of rows.
    pub fn gy(&self) -> usize {
        self.gy
    }

    /// Number of columns.
    pub fn gx(&self) -> usize {
        self.gx
    }

    /// Cell size in metres.
    pub fn delta(&self) -> f64 {
        self.delta
    }

    /// The mask, `gy * gx` values, row-major.
    pub fn mask(&self) -> &'a [bool] {
        self.mask
    }

    /// Number of cells, `gy * gx`.
    pub fn n_cells(&self) -> usize {
        self.mask.len()
    }

    /// Whether flat cell `k` is in `G` (false for out-of-range `k`).
    #[inline]
    pub fn in_g(&self, k: usize) -> bool {
        self.mask.get(k).copied().unwrap_or(false)
    }

    /// x coordinate of the centres of column `ix`.
    #[inline]
    pub fn centre_x(&self, ix: usize) -> f64 {
        (ix as f64 + 0.5) * self.delta
    }

    /// y coordinate of the centres of row `iy`.
    #[inline]
    pub fn centre_y(&self, iy: usize) -> f64 {
        (iy as f64 + 0.5) * self.delta
    }

    /// Centre of cell `(iy, ix)` as a point `(x, y)`.
    pub fn centre(&self, iy: usize, ix: usize) -> Point2<f64> {
        Point2::new(self.centre_x(ix), self.centre_y(iy))
    }
}

/// An owned grid with its operational grid `G`: the active cells (flat indices, ascending) and
/// the inverse map `index_of` (flat index -> position in `active`, or [`NOT_ACTIVE`]).
#[derive(Debug, Clone)]
pub struct Grid {
    gy: usize,
    gx: usize,
    delta: f64,
    mask: Vec<bool>,
    active: Vec<usize>,
    index_of: Vec<usize>,
}

impl Grid {
    /// Builds the grid from a `(gy, gx)` row-major mask and the cell size `delta` (metres).
    pub fn new(gy: usize, gx: usize, delta: f64, mask: &[bool]) -> Result<Self> {
        GridRef::new(gy, gx, delta, mask)?;
        let mut active = Vec::new();
        let mut index_of = vec![NOT_ACTIVE; mask.len()];
        for (k, (&m, slot)) in mask.iter().zip(index_of.iter_mut()).enumerate() {
            if m {
                *slot = active.len();
                active.push(k);
            }
        }
        Ok(Self {
            gy,
            gx,
            delta,
            mask: mask.to_vec(),
            active,
            index_of,
        })
    }

    /// A grid for the belief alone, where the cell size plays no part (`delta = 1`).
    pub fn from_mask(gy: usize, gx: usize, mask: &[bool]) -> Result<Self> {
        Self::new(gy, gx, 1.0, mask)
    }

    /// The borrowed view of this grid.
    pub fn view(&self) -> GridRef<'_> {
        GridRef {
            gy: self.gy,
            gx: self.gx,
            delta: self.delta,
            inv_delta: 1.0 / self.delta,
            mask: &self.mask,
        }
    }

    /// Number of rows.
    pub fn gy(&self) -> usize {
        self.gy
    }

    /// Number of columns.
    pub fn gx(&self) -> usize {
        self.gx
    }

    /// `(gy, gx)`.
    pub fn shape(&self) -> (usize, usize) {
        (self.gy, self.gx)
    }

    /// Cell size in metres.
    pub fn delta(&self) -> f64 {
        self.delta
    }

    /// The mask, row-major.
    pub fn mask(&self) -> &[bool] {
        &self.mask
    }

    /// Number of cells, `gy * gx`.
    pub fn n_cells(&self) -> usize {
        self.mask.len()
    }

    /// Number of cells of `G`.
    pub fn n_active(&self) -> usize {
        self.active.len()
    }

    /// The cells of `G`, flat indices in ascending order.
    pub fn active(&self) -> &[usize] {
        &self.active
    }

    /// Flat index -> position in [`Grid::active`], or [`NOT_ACTIVE`] outside `G`.
    pub fn index_of(&self) -> &[usize] {
        &self.index_of
    }

    /// Centre of cell `(iy, ix)`.
    pub fn centre(&self, iy: usize, ix: usize) -> Point2<f64> {
        self.view().centre(iy, ix)
    }
}
