//! Brute-force reference loops index by cell on purpose.
#![allow(clippy::needless_range_loop)]

mod common;

use common::{holey_mask, Rng};
use hbrl_core::{
    log_posterior, log_posterior_gradient, set_num_threads, Belief, BeliefParams, Grid, Likelihood,
    Precision, Solver, U_BOUND,
};

fn params(likelihood: Likelihood, solver: Solver) -> BeliefParams {
    BeliefParams {
        likelihood,
        solver,
        ..BeliefParams::default()
    }
}

fn belief(gy: usize, gx: usize, mask: &[bool], p: BeliefParams) -> Belief {
    Belief::new(Grid::from_mask(gy, gx, mask).unwrap(), p).unwrap()
}

/// Random observation: a disc-ish covered patch with Poisson-like counts.
fn observation(rng: &mut Rng, gy: usize, gx: usize, scale: f64) -> (Vec<f64>, Vec<bool>) {
    let (cy, cx) = (rng.below(gy) as f64, rng.below(gx) as f64);
    let r = 1.0 + rng.range(0.0, (gy.min(gx) as f64) / 3.0);
    let mut y = vec![0.0; gy * gx];
    let mut e = vec![false; gy * gx];
    for iy in 0..gy {
        for ix in 0..gx {
            let k = iy * gx + ix;
            if (iy as f64 - cy).powi(2) + (ix as f64 - cx).powi(2) <= r * r {
                e[k] = true;
                y[k] = (rng.range(0.0, scale)).floor();
            }
        }
    }
    (y, e)
}

fn step(b: &mut Belief, y: &[f64], e: &[bool]) -> (Vec<f64>, Vec<f64>) {
    let n = y.len();
    let (mut vp, mut vq) = (vec![0.0; n], vec![0.0; n]);
    b.step(y, e, &mut vp, &mut vq).unwrap();
    (vp, vq)
}

#[test]
fn prior_and_reset() {
    let (gy, gx) = (8, 9);
    let mask = holey_mask(gy, gx);
    let mut b = belief(gy, gx, &mask, BeliefParams::default());
    let check_prior = |b: &Belief| {
        let (u, var, vis, st) = (b.u(), b.var(), b.visits(), b.staleness());
        for k in 0..gy * gx {
            assert_eq!(u[k], 0.0);
            assert_eq!(var[k], 1.0);
            assert_eq!(vis[k], 0.0);
            assert_eq!(st[k], if mask[k] { 1.0 } else { 0.0 });
        }
        assert!(b.counts().iter().all(|&v| v == 0.0));
        assert!(b.exposure().iter().all(|&v| v == 0.0));
    };
    check_prior(&b);
    let mut rng = Rng::new(1);
    let (y, e) = observation(&mut rng, gy, gx, 5.0);
    step(&mut b, &y, &e);
    b.reset();
    check_prior(&b);
    assert_eq!(b.shape(), (gy, gx));
    assert_eq!(b.n_active(), mask.iter().filter(|&&m| m).count());
}

#[test]
fn step_semantics_outside_g_visits_staleness() {
    let (gy, gx) = (10, 10);
    let mask = holey_mask(gy, gx);
    let p = BeliefParams::default();
    let mut b = belief(gy, gx, &mask, p.clone());
    let mut rng = Rng::new(2);
    let mut visits = vec![0.0; gy * gx];
    let mut stale = vec![1.0; gy * gx];
    for _ in 0..6 {
        let (y, e) = observation(&mut rng, gy, gx, 4.0);
        let var_before = b.var();
        let (vp, vq) = step(&mut b, &y, &e);
        for k in 0..gy * gx {
            if !mask[k] {
                assert_eq!(vp[k], p.sigma2_max);
                assert_eq!(vq[k], p.sigma2_max);
                continue;
            }
            assert_eq!(vp[k], (var_before[k] * (1.0 + p.gamma_v)).min(p.sigma2_max));
            if e[k] {
                visits[k] += 1.0;
                stale[k] = 1.0;
                let lam = b.u()[k].clamp(-U_BOUND, U_BOUND).exp();
                let v = (1.0 / (lam + p.tau + 4.0 * p.beta))
                    .max(p.sigma2_min)
                    .min(p.sigma2_max);
                assert_eq!(vq[k], v);
            } else {
                stale[k] += 1.0;
                assert_eq!(vq[k], vp[k]);
            }
        }
        assert_eq!(b.var(), vq);
        let (u, vis, st) = (b.u(), b.visits(), b.staleness());
        for k in 0..gy * gx {
            if mask[k] {
                assert_eq!(vis[k], visits[k]);
                assert_eq!(st[k], stale[k]);
            } else {
                assert_eq!((u[k], vis[k], st[k]), (0.0, 0.0, 0.0));
                assert_eq!(b.counts()[k], 0.0);
                assert_eq!(b.exposure()[k], 0.0);
            }
        }
    }
    let (lam, var, vis) = b.summary();
    let act = b.grid().active();
    let n = act.len() as f64;
    let u = b.u();
    let ref_lam: f64 = act.iter().map(|&k| u[k].exp()).sum::<f64>() / n;
    assert!((lam - ref_lam).abs() < 1e-12 * ref_lam);
    assert!((var - act.iter().map(|&k| b.var()[k]).sum::<f64>() / n).abs() < 1e-12);
    assert!((vis - act.iter().map(|&k| visits[k]).sum::<f64>() / n).abs() < 1e-12);
}

#[test]
fn instant_mode_keeps_sums_zero() {
    let (gy, gx) = (7, 8);
    let mask = vec![true; gy * gx];
    let mut b = belief(gy, gx, &mask, params(Likelihood::Instant, Solver::Pcg));
    let mut rng = Rng::new(4);
    let (y, e) = observation(&mut rng, gy, gx, 6.0);
    step(&mut b, &y, &e);
    assert!(b.counts().iter().all(|&v| v == 0.0));
    assert!(b.exposure().iter().all(|&v| v == 0.0));
    assert!(b.u().iter().any(|&v| v != 0.0));
}

#[test]
fn cumulative_sums_accumulate() {
    let (gy, gx) = (6, 6);
    let mask = holey_mask(gy, gx);
    let mut b = belief(gy, gx, &mask, BeliefParams::default());
    let mut rng = Rng::new(5);
    let mut ys = vec![0.0; gy * gx];
    let mut es = vec![0.0; gy * gx];
    for _ in 0..4 {
        let (y, e) = observation(&mut rng, gy, gx, 3.0);
        for k in 0..gy * gx {
            if mask[k] && e[k] {
                ys[k] += y[k];
                es[k] += 1.0;
            }
        }
        step(&mut b, &y, &e);
    }
    assert_eq!(b.counts(), ys);
    assert_eq!(b.exposure(), es);
}

#[test]
fn gradient_matches_central_differences() {
    let (gy, gx) = (7, 6);
    let mask = holey_mask(gy, gx);
    let grid = Grid::from_mask(gy, gx, &mask).unwrap();
    let q = Precision::new(&grid, 0.8, 0.3).unwrap();
    let n = q.n();
    let mut rng = Rng::new(11);
    for mode in [Likelihood::Cumulative, Likelihood::Instant] {
        let u: Vec<f64> = (0..n).map(|_| rng.range(-1.5, 1.5)).collect();
        let (a, b): (Vec<f64>, Vec<f64>) = (0..n)
            .map(|_| match mode {
                Likelihood::Cumulative => {
                    let e = rng.below(4) as f64;
                    (e * rng.range(0.0, 3.0), e)
                }
                Likelihood::Instant => {
                    let e = if rng.bool(0.5) { 1.0 } else { 0.0 };
                    (e * rng.range(0.0, 3.0).floor(), e)
                }
            })
            .unzip();
        let mut g = vec![0.0; n];
        log_posterior_gradient(&q, &u, &a, &b, &mut g).unwrap();
        let h = 1e-5;
        for i in 0..n {
            let (mut up, mut um) = (u.clone(), u.clone());
            up[i] += h;
            um[i] -= h;
            let fd = (log_posterior(&q, &up, &a, &b).unwrap()
                - log_posterior(&q, &um, &a, &b).unwrap())
                / (2.0 * h);
            assert!(
                (fd - g[i]).abs() <= 1e-6 * (1.0 + g[i].abs()),
                "{mode:?} cell {i}: fd {fd} vs gradient {}",
                g[i]
            );
        }
    }
}

/// Many exact Newton iterations converge to a zero gradient of the public log posterior: the
/// step's internal gradient/Hessian agree with `log_posterior_gradient`.
#[test]
fn newton_converges_to_stationary_point() {
    let (gy, gx) = (9, 8);
    let mask = holey_mask(gy, gx);
    for mode in [Likelihood::Cumulative, Likelihood::Instant] {
        let p = BeliefParams {
            n_newton: 25,
            ..params(mode, Solver::Cholesky)
        };
        let mut b = belief(gy, gx, &mask, p);
        let mut rng = Rng::new(8);
        let (y, e) = observation(&mut rng, gy, gx, 8.0);
        step(&mut b, &y, &e);
        let q = b.precision();
        let (a, bb): (Vec<f64>, Vec<f64>) = match mode {
            Likelihood::Cumulative => (b.counts_active(), b.exposure_active()),
            Likelihood::Instant => b
                .grid()
                .active()
                .iter()
                .map(|&k| if e[k] { (y[k], 1.0) } else { (0.0, 0.0) })
                .unzip(),
        };
        let mut g = vec![0.0; q.n()];
        log_posterior_gradient(q, &b.u_active(), &a, &bb, &mut g).unwrap();
        let gmax = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(gmax < 1e-9, "{mode:?}: gradient {gmax}");
        // The Belief's own log posterior equals the public one.
        let lp = b.log_posterior(&y, &e).unwrap();
        let lp2 = log_posterior(q, &b.u_active(), &a, &bb).unwrap();
        assert!((lp - lp2).abs() <= 1e-12 * lp.abs().max(1.0));
    }
}

#[test]
fn pcg_50_equals_cholesky() {
    let (gy, gx) = (12, 10);
    let mask = holey_mask(gy, gx);
    for mode in [Likelihood::Cumulative, Likelihood::Instant] {
        let mk = |solver| BeliefParams {
            n_newton: 2,
            n_pcg: 50,
            ..params(mode, solver)
        };
        let mut bp = belief(gy, gx, &mask, mk(Solver::Pcg));
        let mut bc = belief(gy, gx, &mask, mk(Solver::Cholesky));
        let mut bt = belief(
            gy,
            gx,
            &mask,
            mk(Solver::PcgTol {
                tol: 1e-13,
                max_iter: 500,
            }),
        );
        let mut rng = Rng::new(21);
        for _ in 0..3 {
            let (y, e) = observation(&mut rng, gy, gx, 5.0);
            step(&mut bp, &y, &e);
            step(&mut bc, &y, &e);
            step(&mut bt, &y, &e);
            // Keep them on the same iterate so each step compares one solve.
            let (uc, up, ut) = (bc.u_active(), bp.u_active(), bt.u_active());
            let (uc, up, ut) = (&uc[..], &up[..], &ut[..]);
            let norm = uc.iter().map(|v| v * v).sum::<f64>().sqrt();
            let diff = |x: &[f64]| {
                x.iter()
                    .zip(uc)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f64>()
                    .sqrt()
            };
            assert!(
                diff(up) <= 1e-10 * norm,
                "{mode:?}: pcg {}",
                diff(up) / norm
            );
            assert!(
                diff(ut) <= 1e-10 * norm,
                "{mode:?}: pcg-tol {}",
                diff(ut) / norm
            );
        }
    }
}

#[test]
fn cholesky_newton_step_increases_log_posterior() {
    let (gy, gx) = (10, 11);
    let mask = holey_mask(gy, gx);
    for mode in [Likelihood::Cumulative, Likelihood::Instant] {
        let p = BeliefParams {
            n_newton: 1,
            ..params(mode, Solver::Cholesky)
        };
        let mut b = belief(gy, gx, &mask, p);
        let mut rng = Rng::new(31);
        // Undamped Newton on y*u - exp(u) can overshoot from far below the optimum (the paper's
        // algorithm has no line search), so use counts that do not exceed the current intensity
        // by much; then each exact Newton step must increase the log posterior.
        for t in 0..8 {
            let (y, e) = observation(&mut rng, gy, gx, if t < 4 { 2.0 } else { 3.0 });
            let u0 = b.u();
            step(&mut b, &y, &e);
            let lp1 = b.log_posterior(&y, &e).unwrap();
            // Same data, previous u.
            let mut probe = belief(gy, gx, &mask, b.params().clone());
            probe
                .set_state(
                    &u0,
                    &b.var(),
                    &b.visits(),
                    &b.staleness(),
                    &b.counts(),
                    &b.exposure(),
                )
                .unwrap();
            let lp0 = probe.log_posterior(&y, &e).unwrap();
            assert!(
                lp1 > lp0,
                "{mode:?}: -log posterior rose: {} -> {}",
                -lp0,
                -lp1
            );
        }
    }
}

#[test]
fn variance_stays_within_bounds() {
    let (gy, gx) = (9, 9);
    let mask = holey_mask(gy, gx);
    let cases = [
        BeliefParams::default(),
        // tau + 4 beta < 1 / sigma2_max: the upper clamp binds.
        BeliefParams {
            tau: 0.1,
            beta: 0.05,
            sigma2_max: 2.0,
            gamma_v: 0.5,
            ..BeliefParams::default()
        },
        BeliefParams {
            gamma_v: 0.0,
            sigma2_min: 0.2,
            sigma2_max: 0.2,
            likelihood: Likelihood::Instant,
            ..BeliefParams::default()
        },
    ];
    for p in cases {
        let mut b = belief(gy, gx, &mask, p.clone());
        let mut rng = Rng::new(41);
        for t in 0..30 {
            let scale = if t % 5 == 0 { 1e6 } else { 20.0 };
            let (y, e) = observation(&mut rng, gy, gx, scale);
            let (vp, vq) = step(&mut b, &y, &e);
            for v in vp.iter().chain(&vq).chain(&b.var()) {
                assert!(
                    *v >= p.sigma2_min && *v <= p.sigma2_max,
                    "{v} out of bounds"
                );
            }
            assert!(b.u().iter().all(|v| v.is_finite() && v.abs() <= U_BOUND));
        }
    }
}

#[test]
fn set_state_round_trip_and_validation() {
    let (gy, gx) = (8, 8);
    let mask = holey_mask(gy, gx);
    let mut a = belief(gy, gx, &mask, BeliefParams::default());
    let mut rng = Rng::new(51);
    for _ in 0..4 {
        let (y, e) = observation(&mut rng, gy, gx, 5.0);
        step(&mut a, &y, &e);
    }
    let mut b = belief(gy, gx, &mask, BeliefParams::default());
    b.set_state(
        &a.u(),
        &a.var(),
        &a.visits(),
        &a.staleness(),
        &a.counts(),
        &a.exposure(),
    )
    .unwrap();
    let (y, e) = observation(&mut rng, gy, gx, 5.0);
    let ra = step(&mut a, &y, &e);
    let rb = step(&mut b, &y, &e);
    assert_eq!(ra, rb);
    assert_eq!(a.u(), b.u());

    let k = b.grid().active()[3];
    let good = || {
        (
            b.u(),
            b.var(),
            b.visits(),
            b.staleness(),
            b.counts(),
            b.exposure(),
        )
    };
    let (u, var, vis, st, c, ex) = good();
    let before = b.u();
    let mut bad_var = var.clone();
    bad_var[k] = 5.0;
    let err = b
        .set_state(&u, &bad_var, &vis, &st, &c, &ex)
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("var:") && err.contains(&format!("cell {k} is 5")),
        "{err}"
    );
    let mut bad_u = u.clone();
    bad_u[k] = f64::NAN;
    assert!(b
        .set_state(&bad_u, &var, &vis, &st, &c, &ex)
        .unwrap_err()
        .to_string()
        .starts_with("u:"));
    let mut bad_c = c.clone();
    bad_c[k] = -1.0;
    assert!(b
        .set_state(&u, &var, &vis, &st, &bad_c, &ex)
        .unwrap_err()
        .to_string()
        .starts_with("counts:"));
    let err = b
        .set_state(&u, &var, &vis[1..], &st, &c, &ex)
        .unwrap_err()
        .to_string();
    assert_eq!(err, "visits: expected shape (8, 8), got 63 values");
    assert_eq!(b.u(), before, "a failed set_state must not change anything");
    // Values outside G are ignored.
    let outside = (0..gy * gx).find(|&k| !mask[k]).unwrap();
    let mut odd = var.clone();
    odd[outside] = f64::NAN;
    b.set_state(&u, &odd, &vis, &st, &c, &ex).unwrap();
    assert_eq!(b.var()[outside], 1.0);
}

#[test]
fn invalid_input_is_an_error() {
    let (gy, gx) = (20, 20);
    let mask = vec![true; gy * gx];
    let mut b = belief(gy, gx, &mask, BeliefParams::default());
    let (mut vp, mut vq) = (vec![0.0; 400], vec![0.0; 400]);
    let e = vec![true; 400];
    let err = b.step(&[0.0; 399], &e, &mut vp, &mut vq).unwrap_err();
    assert_eq!(
        err.to_string(),
        "y: expected shape (20, 20), got 399 values"
    );
    let mut y = vec![0.0; 400];
    y[17] = -1.0;
    let err = b.step(&y, &e, &mut vp, &mut vq).unwrap_err();
    assert_eq!(
        err.to_string(),
        "y: counts must be finite and >= 0 (cell 17 is -1)"
    );
    y[17] = f64::NAN;
    assert!(b.step(&y, &e, &mut vp, &mut vq).is_err());
    y[17] = f64::INFINITY;
    assert!(b.step(&y, &e, &mut vp, &mut vq).is_err());
    y[17] = 0.0;
    assert!(b
        .step(&y, &e[1..], &mut vp, &mut vq)
        .unwrap_err()
        .to_string()
        .starts_with("exposure:"));
    assert!(b.step(&y, &e, &mut vp[1..], &mut vq).is_err());
    assert!(b.log_posterior(&y[1..], &e).is_err());
    // A failed step changed nothing.
    assert!(b.u().iter().all(|&v| v == 0.0));
    assert!(b.staleness().iter().all(|&v| v == 1.0));

    let grid = || Grid::from_mask(gy, gx, &mask).unwrap();
    let bad = |p: BeliefParams| Belief::new(grid(), p).unwrap_err().to_string();
    let d = BeliefParams::default;
    assert!(bad(BeliefParams { tau: 0.0, ..d() }).starts_with("tau must be"));
    assert!(bad(BeliefParams {
        tau: f64::NAN,
        ..d()
    })
    .starts_with("tau "));
    assert!(bad(BeliefParams { beta: -1.0, ..d() }).starts_with("beta "));
    assert!(bad(BeliefParams { n_newton: 0, ..d() }).starts_with("n_newton "));
    assert!(bad(BeliefParams { n_pcg: 0, ..d() }).starts_with("n_pcg "));
    assert!(bad(BeliefParams {
        gamma_v: -0.1,
        ..d()
    })
    .starts_with("gamma_v "));
    assert!(bad(BeliefParams {
        sigma2_min: 0.0,
        ..d()
    })
    .starts_with("sigma2_min "));
    assert!(bad(BeliefParams {
        sigma2_min: 2.0,
        ..d()
    })
    .starts_with("sigma2_min "));
    assert!(bad(BeliefParams {
        sigma2_max: f64::INFINITY,
        ..d()
    })
    .starts_with("sigma2_max "));
    let tol = |tol, max_iter| BeliefParams {
        solver: Solver::PcgTol { tol, max_iter },
        ..d()
    };
    assert!(bad(tol(-1.0, 10)).starts_with("pcg_tol "));
    assert!(bad(tol(1e-8, 0)).starts_with("pcg_max_iter "));
    assert!(Grid::from_mask(2, 2, &[false; 4])
        .unwrap_err()
        .to_string()
        .starts_with("mask:"));
    assert!(Grid::from_mask(2, 3, &[true; 4])
        .unwrap_err()
        .to_string()
        .starts_with("mask:"));
    assert!(Grid::new(2, 2, 0.0, &[true; 4])
        .unwrap_err()
        .to_string()
        .starts_with("delta "));
    assert!("poisson"
        .parse::<Likelihood>()
        .unwrap_err()
        .to_string()
        .starts_with("likelihood:"));
}

fn run_big(threads: usize, solver: Solver) -> (Vec<u64>, Vec<u64>, [u64; 3], u64) {
    set_num_threads(threads).unwrap();
    assert_eq!(hbrl_core::num_threads(), threads);
    let (gy, gx) = (300, 300);
    let mut mask = vec![true; gy * gx];
    for (k, m) in mask.iter_mut().enumerate() {
        if (k / gx) % 37 == 5 && (k % gx) > 40 {
            *m = false;
        }
    }
    let p = BeliefParams {
        solver,
        ..BeliefParams::default()
    };
    let mut b = belief(gy, gx, &mask, p);
    let mut rng = Rng::new(99);
    let mut y = vec![0.0; gy * gx];
    let mut e = vec![false; gy * gx];
    for _ in 0..3 {
        let (cy, cx) = (rng.below(gy) as f64, rng.below(gx) as f64);
        for k in 0..gy * gx {
            let (iy, ix) = ((k / gx) as f64, (k % gx) as f64);
            e[k] = (iy - cy).powi(2) + (ix - cx).powi(2) <= 6400.0;
            y[k] = if e[k] {
                rng.range(0.0, 6.0).floor()
            } else {
                0.0
            };
        }
        step(&mut b, &y, &e);
    }
    let (l, v, n) = b.summary();
    let lp = b.log_posterior(&y, &e).unwrap();
    let bits = |x: Vec<f64>| x.into_iter().map(f64::to_bits).collect::<Vec<_>>();
    (
        bits(b.u()),
        bits(b.var()),
        [l.to_bits(), v.to_bits(), n.to_bits()],
        lp.to_bits(),
    )
}

#[test]
fn bit_identical_for_one_and_two_threads() {
    for solver in [
        Solver::Pcg,
        Solver::PcgTol {
            tol: 1e-8,
            max_iter: 40,
        },
    ] {
        let one = run_big(1, solver);
        let two = run_big(2, solver);
        assert!(
            one == two,
            "{solver:?}: results differ between 1 and 2 threads"
        );
    }
    assert!(set_num_threads(0).is_err());
}
