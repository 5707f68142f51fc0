//! Every instruction-set level of the hot kernels gives the same bits: the belief step (both
//! likelihoods, both solvers that use the PCG kernels, serial and on the pool) and PathMI with
//! and without the service term.

mod common;

use common::{random_mask, Rng};
use hbrl_core::simd::{available, level, set_level, Level};
use hbrl_core::{
    pathmi_service_scores, set_num_threads, Belief, BeliefParams, Grid, GridRef, Likelihood,
    PathMiFields, PathMiParams, ServiceParams, Solver,
};

fn bits(x: &[f64]) -> Vec<u64> {
    x.iter().map(|v| v.to_bits()).collect()
}

/// Belief steps (40, or 3 on large grids) on a `gy x gx` grid; every output and the final state, as bits.
fn belief_run(gy: usize, gx: usize, likelihood: Likelihood, solver: Solver) -> Vec<u64> {
    let steps = if gy * gx > 10_000 { 3 } else { 40 };
    let mut rng = Rng::new((gy * 31 + gx) as u64);
    let mask = random_mask(&mut rng, gy * gx, 0.9);
    let params = BeliefParams {
        likelihood,
        solver,
        ..BeliefParams::default()
    };
    let mut b = Belief::new(Grid::from_mask(gy, gx, &mask).unwrap(), params).unwrap();
    let (mut vp, mut vq) = (vec![0.0; gy * gx], vec![0.0; gy * gx]);
    let mut out = Vec::new();
    for _ in 0..steps {
        let e: Vec<bool> = (0..gy * gx).map(|_| rng.bool(0.3)).collect();
        let y: Vec<f64> = (0..gy * gx).map(|_| rng.below(9) as f64).collect();
        b.step(&y, &e, &mut vp, &mut vq).unwrap();
        out.extend(bits(&vp));
        out.extend(bits(&vq));
    }
    out.extend(bits(&b.u()));
    let (lam, var, vis) = b.summary();
    out.extend(bits(&[lam, var, vis]));
    out
}

fn pathmi_run() -> Vec<u64> {
    let mut rng = Rng::new(77);
    let (gy, gx, delta) = (37, 41, 10.0);
    let n = gy * gx;
    let mask = random_mask(&mut rng, n, 0.85);
    let var: Vec<f64> = (0..n).map(|_| rng.range(0.0, 1.0)).collect();
    let visits: Vec<f64> = (0..n).map(|_| rng.below(4) as f64).collect();
    let stale: Vec<f64> = (0..n).map(|_| rng.below(50) as f64).collect();
    let u: Vec<f64> = (0..n).map(|_| rng.range(-5.0, 5.0)).collect();
    let grid = GridRef::new(gy, gx, delta, &mask).unwrap();
    let f = PathMiFields {
        var: &var,
        visits: &visits,
        staleness: &stale,
    };
    let mut out = Vec::new();
    for t in 0..30 {
        let pos = vec![
            [rng.range(0.0, 410.0), rng.range(0.0, 370.0)],
            [rng.range(0.0, 410.0), rng.range(0.0, 370.0)],
        ];
        let bounds = vec![[0.0, 250.0, 0.0, 370.0], [150.0, 410.0, 0.0, 370.0]];
        let params = PathMiParams {
            r_c: 50.0,
            d_max: 15.0,
            l: 1 + t % 5,
            omega_s: 0.1,
            s_max: 200.0,
        };
        let svc = ServiceParams {
            service_weight: (t % 3) as f64 * 0.5,
            w1: 5.0,
            n_s: 100.0,
            pi_req: 0.05,
            hover: t % 2 == 0,
        };
        let s = pathmi_service_scores(&grid, &f, &u, &pos, &bounds, &params, &svc).unwrap();
        out.extend(bits(&s));
    }
    out
}

#[test]
fn every_level_gives_the_same_bits() {
    let levels = available();
    assert!(levels.contains(&level()));
    let cases = [
        (23, 29, Likelihood::Cumulative, Solver::Pcg),
        (23, 29, Likelihood::Instant, Solver::Pcg),
        (
            31,
            17,
            Likelihood::Cumulative,
            Solver::PcgTol {
                tol: 1e-8,
                max_iter: 50,
            },
        ),
        (190, 190, Likelihood::Cumulative, Solver::Pcg), // above the parallel threshold
    ];
    let mut reference: Option<Vec<Vec<u64>>> = None;
    for &lv in &levels {
        set_level(lv).unwrap();
        assert_eq!(level(), lv);
        let mut runs: Vec<Vec<u64>> = cases
            .iter()
            .map(|&(gy, gx, lik, sol)| belief_run(gy, gx, lik, sol))
            .collect();
        set_num_threads(2).unwrap();
        runs.push(belief_run(190, 190, Likelihood::Instant, Solver::Pcg));
        set_num_threads(1).unwrap();
        runs.push(belief_run(190, 190, Likelihood::Instant, Solver::Pcg));
        runs.push(pathmi_run());
        match &reference {
            None => reference = Some(runs),
            Some(r) => {
                for (i, (a, b)) in r.iter().zip(&runs).enumerate() {
                    assert!(
                        a == b,
                        "level {} differs from {} in case {i}",
                        lv.name(),
                        levels[0].name()
                    );
                }
            }
        }
    }
    let unsupported = [Level::Scalar, Level::Sse2, Level::Avx2, Level::Avx512]
        .into_iter()
        .find(|l| !levels.contains(l));
    if let Some(l) = unsupported {
        assert!(set_level(l).is_err());
    }
    assert!(Level::from_name("neon").is_err());
}
