//! Rough timings: `cargo run --release -p hbrl-core --example bench`.
//! Belief step (paper defaults: 3 Newton x 8 PCG) at 100x100 and 1000x1000, Cholesky step at
//! 100x100, PathMI scores for N = 2, L = 5, 100x100 grid, r_c = 5 delta, d_max = 15 m.
//! For profiling: `PATHMI_ONLY=1` (200k PathMI calls) or `STEP_ONLY=1` (3000 steps at 100x100).

use std::time::Instant;

use hbrl_core::{
    num_threads, pathmi_scores, Belief, BeliefParams, Grid, GridRef, PathMiFields, PathMiParams,
    Solver,
};

/// Minimum over 5 batches of the mean time per call (robust to a busy machine).
fn time<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    f();
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..reps.div_ceil(5) {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / reps.div_ceil(5) as f64);
    }
    best
}

fn bench_step(g: usize, solver: Solver, reps: usize) -> hbrl_core::Result<f64> {
    let mask = vec![true; g * g];
    let params = BeliefParams {
        solver,
        ..BeliefParams::default()
    };
    let mut b = Belief::new(Grid::from_mask(g, g, &mask)?, params)?;
    let n = g * g;
    let (mut vp, mut vq) = (vec![0.0; n], vec![0.0; n]);
    let mut y = vec![0.0; n];
    let mut e = vec![false; n];
    let c = g as f64 / 2.0;
    let r = g as f64 / 10.0;
    for k in 0..n {
        let (iy, ix) = ((k / g) as f64, (k % g) as f64);
        e[k] = (iy - c).powi(2) + (ix - c).powi(2) <= r * r;
        y[k] = if e[k] { (k % 5) as f64 } else { 0.0 };
    }
    let mut err = None;
    let t = time(reps, || {
        if let Err(x) = b.step(&y, &e, &mut vp, &mut vq) {
            err = Some(x);
        }
    });
    err.map_or(Ok(t), Err)
}

fn pathmi_only() -> hbrl_core::Result<()> {
    let g = 100;
    let delta = 20.0;
    let mask = vec![true; g * g];
    let grid = GridRef::new(g, g, delta, &mask)?;
    let var: Vec<f64> = (0..g * g).map(|k| 0.1 + (k % 7) as f64 / 10.0).collect();
    let visits: Vec<f64> = (0..g * g).map(|k| (k % 3) as f64).collect();
    let stale: Vec<f64> = (0..g * g).map(|k| (k % 11) as f64).collect();
    let f = PathMiFields {
        var: &var,
        visits: &visits,
        staleness: &stale,
    };
    let p = PathMiParams {
        r_c: 5.0 * delta,
        d_max: 15.0,
        l: 5,
        omega_s: 0.5,
        s_max: 200.0,
    };
    let pos = [[500.0, 1000.0], [1500.0, 1000.0]];
    let bnd = [[0.0, 1000.0, 0.0, 2000.0], [1000.0, 2000.0, 0.0, 2000.0]];
    let mut sink = 0.0;
    for _ in 0..200000 {
        if let Ok(s) = pathmi_scores(&grid, &f, &pos, &bnd, &p) {
            sink += s[0];
        }
    }
    println!("{sink}");
    Ok(())
}

fn main() -> hbrl_core::Result<()> {
    println!("threads: {}", num_threads());
    if std::env::var_os("PATHMI_ONLY").is_some() {
        return pathmi_only();
    }
    if std::env::var_os("STEP_ONLY").is_some() {
        println!("{}", bench_step(100, Solver::Pcg, 3000)?);
        return Ok(());
    }
    println!(
        "belief step 100x100 (pcg):      {:9.1} us",
        1e6 * bench_step(100, Solver::Pcg, 200)?
    );
    println!(
        "belief step 100x100 (cholesky): {:9.1} us",
        1e6 * bench_step(100, Solver::Cholesky, 50)?
    );
    println!(
        "belief step 1000x1000 (pcg):    {:9.1} ms",
        1e3 * bench_step(1000, Solver::Pcg, 5)?
    );

    let g = 100;
    let delta = 20.0;
    let mask = vec![true; g * g];
    let grid = GridRef::new(g, g, delta, &mask)?;
    let var: Vec<f64> = (0..g * g).map(|k| 0.1 + (k % 7) as f64 / 10.0).collect();
    let visits: Vec<f64> = (0..g * g).map(|k| (k % 3) as f64).collect();
    let stale: Vec<f64> = (0..g * g).map(|k| (k % 11) as f64).collect();
    let f = PathMiFields {
        var: &var,
        visits: &visits,
        staleness: &stale,
    };
    let p = PathMiParams {
        r_c: 5.0 * delta,
        d_max: 15.0,
        l: 5,
        omega_s: 0.5,
        s_max: 200.0,
    };
    let pos = [[500.0, 1000.0], [1500.0, 1000.0]];
    let bnd = [[0.0, 1000.0, 0.0, 2000.0], [1000.0, 2000.0, 0.0, 2000.0]];
    let mut sink = 0.0;
    let t = time(5000, || {
        if let Ok(s) = pathmi_scores(&grid, &f, &pos, &bnd, &p) {
            sink += s[0];
        }
    });
    println!(
        "pathmi scores N=2 L=5 100x100:  {:9.1} us  ({sink:.0})",
        1e6 * t
    );
    Ok(())
}
