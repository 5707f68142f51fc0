//! Service-aware PathMI: weight 0 without hover is PathMI bit for bit; the service term equals a
//! brute-force loop; the hover candidate wins on a demand peak.
#![allow(clippy::needless_range_loop)]

mod common;

use common::{random_mask, Rng};
use hbrl_core::pathmi::waypoint;
use hbrl_core::{
    pathmi_actions, pathmi_scores, pathmi_service_actions, pathmi_service_scores, GridRef,
    PathMiFields, PathMiParams, ServiceParams, SERVICE_DIRECTIONS, U_BOUND,
};
use nalgebra::Point2;

struct Case {
    gy: usize,
    gx: usize,
    delta: f64,
    mask: Vec<bool>,
    var: Vec<f64>,
    visits: Vec<f64>,
    stale: Vec<f64>,
    u: Vec<f64>,
    positions: Vec<[f64; 2]>,
    bounds: Vec<[f64; 4]>,
    params: PathMiParams,
}

fn case(rng: &mut Rng) -> Case {
    let (gy, gx) = (3 + rng.below(20), 3 + rng.below(20));
    let delta = rng.range(1.0, 20.0);
    let n = gy * gx;
    let mask = random_mask(rng, n, 0.85);
    let var = (0..n).map(|_| rng.range(0.0, 1.0)).collect();
    let visits = (0..n).map(|_| rng.below(4) as f64).collect();
    let stale = (0..n).map(|_| rng.below(50) as f64).collect();
    let u = (0..n).map(|_| rng.range(-40.0, 40.0)).collect();
    let (lx, ly) = (gx as f64 * delta, gy as f64 * delta);
    let agents = 1 + rng.below(3);
    let positions = (0..agents)
        .map(|_| [rng.range(0.0, lx), rng.range(0.0, ly)])
        .collect();
    let bounds = (0..agents).map(|_| [0.0, lx, 0.0, ly]).collect();
    let params = PathMiParams {
        r_c: delta * rng.range(1.0, 4.0),
        d_max: delta * rng.range(0.0, 2.0),
        l: 1 + rng.below(5),
        omega_s: 0.2,
        s_max: 40.0,
    };
    Case {
        gy,
        gx,
        delta,
        mask,
        var,
        visits,
        stale,
        u,
        positions,
        bounds,
        params,
    }
}

fn service(weight: f64, hover: bool) -> ServiceParams {
    ServiceParams {
        service_weight: weight,
        w1: 5.0,
        n_s: 100.0,
        pi_req: 0.05,
        hover,
    }
}

#[test]
fn weight_zero_without_hover_is_pathmi_bit_for_bit() {
    let mut rng = Rng::new(21);
    for _ in 0..200 {
        let c = case(&mut rng);
        let grid = GridRef::new(c.gy, c.gx, c.delta, &c.mask).unwrap();
        let f = PathMiFields {
            var: &c.var,
            visits: &c.visits,
            staleness: &c.stale,
        };
        let pm = pathmi_scores(&grid, &f, &c.positions, &c.bounds, &c.params).unwrap();
        let s0 = service(0.0, false);
        let sv = pathmi_service_scores(&grid, &f, &c.u, &c.positions, &c.bounds, &c.params, &s0)
            .unwrap();
        assert_eq!(
            pm.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            sv.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        let a = pathmi_actions(&grid, &f, &c.positions, &c.bounds, &c.params).unwrap();
        let b = pathmi_service_actions(&grid, &f, &c.u, &c.positions, &c.bounds, &c.params, &s0)
            .unwrap();
        assert_eq!(a, b);
    }
}

#[test]
fn service_term_equals_brute_force() {
    let mut rng = Rng::new(22);
    for _ in 0..200 {
        let c = case(&mut rng);
        let grid = GridRef::new(c.gy, c.gx, c.delta, &c.mask).unwrap();
        let f = PathMiFields {
            var: &c.var,
            visits: &c.visits,
            staleness: &c.stale,
        };
        let s0 = service(0.0, true);
        let s1 = service(0.3, true);
        let pm = pathmi_service_scores(&grid, &f, &c.u, &c.positions, &c.bounds, &c.params, &s0)
            .unwrap();
        let got = pathmi_service_scores(&grid, &f, &c.u, &c.positions, &c.bounds, &c.params, &s1)
            .unwrap();
        let coef = 0.3 * 5.0 * 100.0 * 0.05;
        let r = c.params.r_c;
        for (i, (p, b)) in c.positions.iter().zip(&c.bounds).enumerate() {
            let p = Point2::new(p[0], p[1]);
            for (d, dir) in SERVICE_DIRECTIONS.iter().enumerate() {
                let mut total = 0.0;
                for l in 1..=c.params.l {
                    let w = waypoint(&p, dir, l, c.params.d_max, b);
                    for k in 0..c.gy * c.gx {
                        let cx = ((k % c.gx) as f64 + 0.5) * c.delta;
                        let cy = ((k / c.gx) as f64 + 0.5) * c.delta;
                        let inside = (cx - w.x) * (cx - w.x) + (cy - w.y) * (cy - w.y) <= r * r;
                        if c.mask[k] && inside {
                            total += (c.u[k] + c.var[k] / 2.0).clamp(-U_BOUND, U_BOUND).exp();
                        }
                    }
                }
                let want = pm[i * 9 + d] + coef * total;
                let have = got[i * 9 + d];
                assert!(
                    (have - want).abs() <= 1e-12 * want.abs(),
                    "agent {i} dir {d}: {have} vs {want}"
                );
            }
        }
    }
}

#[test]
fn hover_wins_on_the_peak_and_its_action_is_zero() {
    let (gy, gx, delta) = (20, 20, 10.0);
    let mask = vec![true; gy * gx];
    let peak = [105.0, 95.0];
    let u: Vec<f64> = (0..gy * gx)
        .map(|k| {
            let cx = ((k % gx) as f64 + 0.5) * delta;
            let cy = ((k / gx) as f64 + 0.5) * delta;
            3.0 - ((cx - peak[0]).powi(2) + (cy - peak[1]).powi(2)) / (2.0 * 25.0 * 25.0)
        })
        .collect();
    let var = vec![0.05; gy * gx];
    let zeros = vec![0.0; gy * gx];
    let ones = vec![1.0; gy * gx];
    let grid = GridRef::new(gy, gx, delta, &mask).unwrap();
    let f = PathMiFields {
        var: &var,
        visits: &zeros,
        staleness: &ones,
    };
    let params = PathMiParams {
        r_c: 30.0,
        d_max: 15.0,
        l: 4,
        omega_s: 0.1,
        s_max: 200.0,
    };
    let b = [[0.0, 200.0, 0.0, 200.0]];
    let a =
        pathmi_service_actions(&grid, &f, &u, &[peak], &b, &params, &service(1.0, true)).unwrap();
    assert_eq!(a, vec![[0.0, 0.0]]);
    let s = service(1.0, true);
    let bad = vec![f64::NAN; gy * gx];
    let e = pathmi_service_scores(&grid, &f, &bad, &[peak], &b, &params, &s).unwrap_err();
    assert!(e.to_string().starts_with("u:"), "{e}");
}
