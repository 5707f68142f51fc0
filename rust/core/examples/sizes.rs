//! Per-cell cost of the belief step at several grid sizes (for tuning):
//! `cargo run --release -p hbrl-core --example sizes`.

use std::time::Instant;

use hbrl_core::{Belief, BeliefParams, Grid};

fn main() -> hbrl_core::Result<()> {
    for g in [30usize, 50, 70, 100, 140, 200, 300] {
        let n = g * g;
        let mask = vec![true; n];
        let mut b = Belief::new(Grid::from_mask(g, g, &mask)?, BeliefParams::default())?;
        let (mut vp, mut vq) = (vec![0.0; n], vec![0.0; n]);
        let c = g as f64 / 2.0;
        let r = g as f64 / 10.0;
        let e: Vec<bool> = (0..n)
            .map(|k| ((k / g) as f64 - c).powi(2) + ((k % g) as f64 - c).powi(2) <= r * r)
            .collect();
        let y: Vec<f64> = (0..n)
            .map(|k| if e[k] { (k % 5) as f64 } else { 0.0 })
            .collect();
        let reps = (2_000_000 / n).max(5);
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            let t = Instant::now();
            for _ in 0..reps {
                b.step(&y, &e, &mut vp, &mut vq)?;
            }
            best = best.min(t.elapsed().as_secs_f64() / reps as f64);
        }
        println!(
            "{g:4}x{g:<4} {:9.1} us  {:6.3} ns/cell/pcg-iter",
            best * 1e6,
            best * 1e9 / (n as f64 * 24.0)
        );
    }
    Ok(())
}
