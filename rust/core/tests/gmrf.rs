//! Brute-force reference loops index by cell on purpose.
#![allow(clippy::needless_range_loop)]

mod common;

use common::{holey_mask, random_mask, Rng};
use hbrl_core::{Grid, Precision};

fn dense(q: &Precision) -> Vec<Vec<f64>> {
    let n = q.n();
    let mut a = vec![vec![0.0; n]; n];
    let m = q.matrix();
    let sym = m.symbolic();
    let (cp, ri, v) = (sym.col_ptr(), sym.row_idx(), m.val());
    for j in 0..n {
        for p in cp[j]..cp[j + 1] {
            a[ri[p]][j] += v[p];
        }
    }
    a
}

fn brute_degree(gy: usize, gx: usize, mask: &[bool], k: usize) -> usize {
    let (iy, ix) = (k / gx, k % gx);
    let mut d = 0;
    if iy > 0 && mask[k - gx] {
        d += 1;
    }
    if iy + 1 < gy && mask[k + gx] {
        d += 1;
    }
    if ix > 0 && mask[k - 1] {
        d += 1;
    }
    if ix + 1 < gx && mask[k + 1] {
        d += 1;
    }
    d
}

fn check_q(gy: usize, gx: usize, mask: &[bool], tau: f64, beta: f64) {
    let grid = Grid::from_mask(gy, gx, mask).unwrap();
    let q = Precision::new(&grid, tau, beta).unwrap();
    let a = dense(&q);
    let n = q.n();
    assert_eq!(n, mask.iter().filter(|&&m| m).count());
    for i in 0..n {
        for j in 0..n {
            assert_eq!(a[i][j], a[j][i], "Q not symmetric at ({i}, {j})");
        }
        let row: f64 = a[i].iter().sum();
        assert!((row - tau).abs() <= 1e-12, "row {i} sums to {row}, not tau");
        let k = grid.active()[i];
        let deg = brute_degree(gy, gx, mask, k);
        assert_eq!(usize::from(q.degrees()[i]), deg, "degree of cell {k}");
        assert!((a[i][i] - (tau + beta * deg as f64)).abs() <= 1e-15);
        assert_eq!(q.diag()[i], a[i][i]);
        // Off-diagonal entries are -beta exactly for 4-neighbours within G, else 0.
        for j in 0..n {
            if i != j {
                let kj = grid.active()[j];
                let adjacent = (k / gx == kj / gx && k.abs_diff(kj) == 1) || k.abs_diff(kj) == gx;
                let expect = if adjacent { -beta } else { 0.0 };
                assert_eq!(a[i][j], expect, "Q[{i}][{j}]");
            }
        }
    }
    // The fast matvec equals the sparse matrix product.
    let mut rng = Rng::new(7);
    let x: Vec<f64> = (0..n).map(|_| rng.range(-2.0, 2.0)).collect();
    let mut y = vec![0.0; n];
    q.matvec(&x, &mut y).unwrap();
    for i in 0..n {
        let yi: f64 = (0..n).map(|j| a[i][j] * x[j]).sum();
        assert!(
            (y[i] - yi).abs() <= 1e-12 * (1.0 + yi.abs()),
            "matvec row {i}"
        );
    }
}

#[test]
fn q_full_grid() {
    check_q(6, 7, &[true; 42], 1.0, 0.2);
}

#[test]
fn q_masked_grid_with_holes_and_islands() {
    check_q(12, 11, &holey_mask(12, 11), 0.7, 0.35);
}

#[test]
fn q_single_cell() {
    let mut mask = vec![false; 9];
    mask[4] = true;
    check_q(3, 3, &mask, 2.0, 0.5);
    check_q(1, 1, &[true], 1.0, 0.2);
}

#[test]
fn q_random_masks() {
    let mut rng = Rng::new(3);
    for t in 0..5 {
        let (gy, gx) = (3 + rng.below(8), 3 + rng.below(8));
        let mask = random_mask(&mut rng, gy * gx, 0.6);
        check_q(gy, gx, &mask, 0.5 + t as f64, 0.1 * t as f64);
    }
}

#[test]
fn q_rejects_bad_parameters() {
    let grid = Grid::from_mask(2, 2, &[true; 4]).unwrap();
    let e = Precision::new(&grid, 0.0, 0.2).unwrap_err().to_string();
    assert!(e.starts_with("tau must be"), "{e}");
    let e = Precision::new(&grid, 1.0, -0.1).unwrap_err().to_string();
    assert!(e.starts_with("beta must be"), "{e}");
    assert!(Precision::new(&grid, f64::NAN, 0.2).is_err());
    let q = Precision::new(&grid, 1.0, 0.2).unwrap();
    let mut out = vec![0.0; 4];
    assert!(q.matvec(&[1.0; 3], &mut out).is_err());
}
