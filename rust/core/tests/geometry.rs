//! Brute-force reference loops index by cell on purpose.
#![allow(clippy::needless_range_loop)]

mod common;

use std::collections::HashSet;

use common::{holey_mask, random_mask, Rng};
use hbrl_core::pathmi::{waypoint, ACTION_EPS};
use hbrl_core::{
    best_direction, coverage_counts, footprint_cells, pathmi_actions, pathmi_scores, GridRef,
    PathMiFields, PathMiParams, DIRECTIONS,
};

fn inside(grid: &GridRef<'_>, k: usize, w: [f64; 2], r: f64) -> bool {
    let (iy, ix) = (k / grid.gx(), k % grid.gx());
    let cx = (ix as f64 + 0.5) * grid.delta();
    let cy = (iy as f64 + 0.5) * grid.delta();
    (cx - w[0]) * (cx - w[0]) + (cy - w[1]) * (cy - w[1]) <= r * r
}

fn brute_footprint(grid: &GridRef<'_>, w: [f64; 2], r: f64) -> Vec<usize> {
    (0..grid.n_cells())
        .filter(|&k| grid.mask()[k] && inside(grid, k, w, r))
        .collect()
}

#[test]
fn footprint_equals_brute_force() {
    let mut rng = Rng::new(5);
    for t in 0..300 {
        let (gy, gx) = (1 + rng.below(30), 1 + rng.below(30));
        let delta = rng.range(0.5, 20.0);
        let mask = random_mask(&mut rng, gy * gx, 0.8);
        let grid = GridRef::new(gy, gx, delta, &mask).unwrap();
        let (lx, ly) = (gx as f64 * delta, gy as f64 * delta);
        let r = if t % 10 == 0 {
            // Radii that put many centres exactly on the boundary.
            delta * (1 + rng.below(4)) as f64
        } else {
            rng.range(0.01, 8.0) * delta
        };
        let positions: Vec<[f64; 2]> = (0..3)
            .map(|i| {
                if t % 10 == 0 && i == 0 {
                    // A cell centre: boundary cells at exact distance r.
                    [
                        (rng.below(gx) as f64 + 0.5) * delta,
                        (rng.below(gy) as f64 + 0.5) * delta,
                    ]
                } else {
                    [
                        rng.range(-0.3 * lx, 1.3 * lx),
                        rng.range(-0.3 * ly, 1.3 * ly),
                    ]
                }
            })
            .collect();
        let fps = footprint_cells(&grid, &positions, r).unwrap();
        for (fp, p) in fps.iter().zip(&positions) {
            assert_eq!(fp, &brute_footprint(&grid, *p, r), "t={t} p={p:?} r={r}");
        }
        let m = coverage_counts(&grid, &fps);
        for k in 0..gy * gx {
            let c = positions
                .iter()
                .filter(|p| mask[k] && inside(&grid, k, **p, r))
                .count();
            assert_eq!(m[k] as usize, c);
        }
    }
}

#[test]
fn footprint_rejects_bad_input() {
    let mask = vec![true; 16];
    let grid = GridRef::new(4, 4, 1.0, &mask).unwrap();
    assert!(footprint_cells(&grid, &[[1.0, 1.0]], 0.0)
        .unwrap_err()
        .to_string()
        .starts_with("r_c "));
    let e = footprint_cells(&grid, &[[1.0, 1.0], [f64::NAN, 0.0]], 1.0).unwrap_err();
    assert!(e.to_string().starts_with("positions[1]:"), "{e}");
    assert!(GridRef::new(4, 4, -1.0, &mask).is_err());
    assert!(GridRef::new(4, 3, 1.0, &mask).is_err());
    // Huge but finite positions: empty footprint, no panic.
    let fps = footprint_cells(&grid, &[[1e300, -1e300], [-1e300, 1e300]], 1e300).unwrap();
    assert_eq!(fps.len(), 2);
}

struct Case {
    gy: usize,
    gx: usize,
    delta: f64,
    mask: Vec<bool>,
    var: Vec<f64>,
    visits: Vec<f64>,
    staleness: Vec<f64>,
}

fn brute_scores(
    c: &Case,
    positions: &[[f64; 2]],
    bounds: &[[f64; 4]],
    p: &PathMiParams,
) -> Vec<f64> {
    let grid = GridRef::new(c.gy, c.gx, c.delta, &c.mask).unwrap();
    let mut out = Vec::new();
    for (pos, b) in positions.iter().zip(bounds) {
        for d in &DIRECTIONS {
            let mut set = HashSet::new();
            for l in 1..=p.l {
                let x = (pos[0] + l as f64 * p.d_max * d[0]).clamp(b[0], b[1]);
                let y = (pos[1] + l as f64 * p.d_max * d[1]).clamp(b[2], b[3]);
                for k in 0..c.gy * c.gx {
                    if c.mask[k] && inside(&grid, k, [x, y], p.r_c) {
                        set.insert(k);
                    }
                }
            }
            let mut cells: Vec<usize> = set.into_iter().collect();
            cells.sort_unstable();
            let mut s = 0.0;
            for k in cells {
                s += (1.0 / (1.0 + c.visits[k]) + p.omega_s * (c.staleness[k] / p.s_max).min(1.0))
                    * c.var[k];
            }
            out.push(s);
        }
    }
    out
}

fn random_case(rng: &mut Rng) -> Case {
    let (gy, gx) = (5 + rng.below(40), 5 + rng.below(40));
    let mask = if rng.bool(0.5) {
        holey_mask(gy, gx)
    } else {
        random_mask(rng, gy * gx, 0.85)
    };
    let n = gy * gx;
    Case {
        gy,
        gx,
        delta: rng.range(1.0, 25.0),
        mask,
        var: (0..n).map(|_| rng.range(0.01, 1.0)).collect(),
        visits: (0..n).map(|_| rng.below(5) as f64).collect(),
        staleness: (0..n).map(|_| rng.below(300) as f64).collect(),
    }
}

#[test]
fn pathmi_equals_brute_force_union() {
    let mut rng = Rng::new(17);
    for t in 0..150 {
        let c = random_case(&mut rng);
        let grid = GridRef::new(c.gy, c.gx, c.delta, &c.mask).unwrap();
        let (lx, ly) = (c.gx as f64 * c.delta, c.gy as f64 * c.delta);
        let n_agents = 1 + rng.below(3);
        let positions: Vec<[f64; 2]> = (0..n_agents)
            .map(|_| [rng.range(0.0, lx), rng.range(0.0, ly)])
            .collect();
        let bounds: Vec<[f64; 4]> = positions
            .iter()
            .map(|p| {
                if rng.bool(0.5) {
                    [0.0, lx, 0.0, ly]
                } else {
                    [
                        rng.range(0.0, p[0]),
                        rng.range(p[0], lx),
                        rng.range(0.0, p[1]),
                        rng.range(p[1], ly),
                    ]
                }
            })
            .collect();
        let p = PathMiParams {
            r_c: c.delta * rng.range(0.3, 6.0),
            // Sometimes waypoints further apart than 2 r_c (disjoint discs in a row).
            d_max: c.delta * rng.range(0.0, if t % 3 == 0 { 15.0 } else { 2.0 }),
            l: 1 + rng.below(6),
            omega_s: rng.range(0.0, 2.0),
            s_max: rng.range(1.0, 300.0),
        };
        let f = PathMiFields {
            var: &c.var,
            visits: &c.visits,
            staleness: &c.staleness,
        };
        let got = pathmi_scores(&grid, &f, &positions, &bounds, &p).unwrap();
        let want = brute_scores(&c, &positions, &bounds, &p);
        // Same cells; the sums (exact fixed-point prefix sums) differ from the sequential
        // brute-force sum only by the latter's rounding.
        assert_eq!(got.len(), want.len(), "case {t}");
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g - w).abs() <= 1e-12 * w.abs(),
                "case {t}: {got:?} vs {want:?}"
            );
        }
        let acts = pathmi_actions(&grid, &f, &positions, &bounds, &p).unwrap();
        for (i, a) in acts.iter().enumerate() {
            let row = &got[i * 8..i * 8 + 8];
            let best = best_direction(row);
            assert!(row.iter().all(|&v| v <= row[best]));
            assert!(
                row[..best].iter().all(|&v| v < row[best]),
                "ties go to the first"
            );
            let d = DIRECTIONS[best];
            let b = bounds[i];
            let pos = positions[i];
            let wx = (pos[0] + p.d_max * d[0]).clamp(b[0], b[1]);
            let wy = (pos[1] + p.d_max * d[1]).clamp(b[2], b[3]);
            let (dx, dy) = (wx - pos[0], wy - pos[1]);
            let nrm = (dx * dx + dy * dy).sqrt().max(ACTION_EPS);
            assert_eq!(
                *a,
                [(dx / nrm).clamp(-1.0, 1.0), (dy / nrm).clamp(-1.0, 1.0)]
            );
        }
    }
}

#[test]
fn pathmi_ties_go_to_first_direction() {
    let (gy, gx) = (100, 100);
    let mask = vec![true; gy * gx];
    let ones = vec![1.0; gy * gx];
    let zeros = vec![0.0; gy * gx];
    let grid = GridRef::new(gy, gx, 20.0, &mask).unwrap();
    let f = PathMiFields {
        var: &ones,
        visits: &zeros,
        staleness: &ones,
    };
    let p = PathMiParams {
        r_c: 100.0,
        d_max: 20.0,
        l: 5,
        omega_s: 0.5,
        s_max: 200.0,
    };
    // Agent in the middle of a uniform belief: axis paths tie, diagonals may differ by lattice
    // effects; whatever the maximum, ties resolve to the lowest index, and the axis ones tie.
    let s = pathmi_scores(
        &grid,
        &f,
        &[[1000.0, 1000.0]],
        &[[0.0, 2000.0, 0.0, 2000.0]],
        &p,
    )
    .unwrap();
    assert_eq!(s[0], s[1]);
    assert_eq!(s[0], s[2]);
    assert_eq!(s[0], s[3]);
    let best = best_direction(&s);
    assert!(s[..best].iter().all(|&v| v < s[best]));
    // With L = 1 and d_max = 0 every path is the same footprint: all tie, direction 0 wins.
    let p0 = PathMiParams {
        d_max: 0.0,
        l: 1,
        ..p
    };
    let s0 = pathmi_scores(
        &grid,
        &f,
        &[[1010.0, 1010.0]],
        &[[0.0, 2000.0, 0.0, 2000.0]],
        &p0,
    )
    .unwrap();
    assert!(s0.iter().all(|&v| v == s0[0]));
    assert_eq!(best_direction(&s0), 0);
    assert_eq!(best_direction(&[1.0, 3.0, 3.0, 2.0]), 1);
    assert_eq!(best_direction(&[f64::NAN, 1.0]), 1);
    // Action for direction 0 from the middle: unit +x.
    let a = pathmi_actions(
        &grid,
        &f,
        &[[1010.0, 1010.0]],
        &[[0.0, 2000.0, 0.0, 2000.0]],
        &p,
    )
    .unwrap();
    let best = best_direction(
        &pathmi_scores(
            &grid,
            &f,
            &[[1010.0, 1010.0]],
            &[[0.0, 2000.0, 0.0, 2000.0]],
            &p,
        )
        .unwrap(),
    );
    let d = DIRECTIONS[best];
    let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
    assert_eq!(a[0], [d[0] / n, d[1] / n]);
}

#[test]
fn pathmi_waypoints_are_clipped_to_bounds() {
    let b = [10.0, 50.0, 20.0, 60.0];
    let p = nalgebra::Point2::new(45.0, 25.0);
    assert_eq!(
        waypoint(&p, &[1.0, 0.0], 1, 10.0, &b),
        nalgebra::Point2::new(50.0, 25.0)
    );
    assert_eq!(
        waypoint(&p, &[1.0, -1.0], 3, 10.0, &b),
        nalgebra::Point2::new(50.0, 20.0)
    );
    assert_eq!(
        waypoint(&p, &[-1.0, 1.0], 2, 10.0, &b),
        nalgebra::Point2::new(25.0, 45.0)
    );
    // A point-sized subregion: every waypoint is the agent itself, all paths tie, the action is 0.
    let (gy, gx) = (10, 10);
    let mask = vec![true; gy * gx];
    let grid = GridRef::new(gy, gx, 10.0, &mask).unwrap();
    let v: Vec<f64> = (0..100).map(|k| 0.1 + k as f64 / 100.0).collect();
    let z = vec![0.0; 100];
    let f = PathMiFields {
        var: &v,
        visits: &z,
        staleness: &z,
    };
    let prm = PathMiParams {
        r_c: 15.0,
        d_max: 10.0,
        l: 4,
        omega_s: 0.0,
        s_max: 1.0,
    };
    let pos = [[35.0, 35.0]];
    let bnd = [[35.0, 35.0, 35.0, 35.0]];
    let s = pathmi_scores(&grid, &f, &pos, &bnd, &prm).unwrap();
    assert!(s.iter().all(|&x| x == s[0]));
    assert_eq!(
        pathmi_actions(&grid, &f, &pos, &bnd, &prm).unwrap(),
        vec![[0.0, 0.0]]
    );
    // Clipping at an edge: going left from the left boundary observes what staying does.
    let bnd = [[0.0, 100.0, 0.0, 100.0]];
    let s = pathmi_scores(&grid, &f, &[[0.0, 50.0]], &bnd, &prm).unwrap();
    let stay = PathMiParams {
        d_max: 0.0,
        l: 1,
        ..prm
    };
    let s_stay = pathmi_scores(&grid, &f, &[[0.0, 50.0]], &bnd, &stay).unwrap();
    assert_eq!(s[1], s_stay[1]);
}

#[test]
fn pathmi_rejects_bad_input() {
    let (gy, gx) = (6, 6);
    let mask = vec![true; 36];
    let grid = GridRef::new(gy, gx, 1.0, &mask).unwrap();
    let ok = vec![1.0; 36];
    let f = PathMiFields {
        var: &ok,
        visits: &ok,
        staleness: &ok,
    };
    let p = PathMiParams {
        r_c: 1.5,
        d_max: 1.0,
        l: 3,
        omega_s: 0.1,
        s_max: 10.0,
    };
    let pos = [[2.0, 2.0]];
    let bnd = [[0.0, 6.0, 0.0, 6.0]];
    let err = |f: &PathMiFields<'_>, pos: &[[f64; 2]], bnd: &[[f64; 4]], p: &PathMiParams| {
        pathmi_scores(&grid, f, pos, bnd, p)
            .unwrap_err()
            .to_string()
    };
    assert!(err(&f, &pos, &bnd, &PathMiParams { r_c: 0.0, ..p }).starts_with("r_c "));
    assert!(err(&f, &pos, &bnd, &PathMiParams { d_max: -1.0, ..p }).starts_with("d_max "));
    assert!(err(&f, &pos, &bnd, &PathMiParams { l: 0, ..p }).starts_with("L "));
    assert!(err(&f, &pos, &bnd, &PathMiParams { s_max: 0.0, ..p }).starts_with("s_max "));
    assert!(err(
        &f,
        &pos,
        &bnd,
        &PathMiParams {
            omega_s: f64::NAN,
            ..p
        }
    )
    .starts_with("omega_s "));
    assert!(err(&f, &pos, &[], &p).starts_with("bounds:"));
    assert!(err(&f, &pos, &[[5.0, 1.0, 0.0, 6.0]], &p).starts_with("bounds[0]:"));
    assert!(err(&f, &[[f64::INFINITY, 0.0]], &bnd, &p).starts_with("positions[0]:"));
    let mut bad = ok.clone();
    bad[7] = -1.0;
    let fb = PathMiFields { visits: &bad, ..f };
    assert_eq!(
        err(&fb, &pos, &bnd, &p),
        "visits: must be finite and >= 0 (cell 7 is -1)"
    );
    let fb = PathMiFields { var: &ok[1..], ..f };
    assert_eq!(
        err(&fb, &pos, &bnd, &p),
        "var: expected shape (6, 6), got 35 values"
    );
    // No agents: empty result.
    assert!(pathmi_scores(&grid, &f, &[], &[], &p).unwrap().is_empty());
}

#[test]
fn disc_span_shortcut_equals_exact_test() {
    use hbrl_core::footprint::{disc_span_exact, disc_span_fast};
    let mut rng = Rng::new(23);
    for t in 0..4000 {
        let (gy, gx) = (1 + rng.below(60), 1 + rng.below(60));
        let delta = [1.0, 0.1, 20.0, 3.7, rng.range(0.01, 50.0)][t % 5];
        let mask = vec![true; gy * gx];
        let grid = GridRef::new(gy, gx, delta, &mask).unwrap();
        let w = if t % 3 == 0 {
            // On a cell centre or a cell edge, with radii that are multiples of delta/2.
            let fx = (rng.below(2 * gx + 4) as f64 - 2.0) * 0.5;
            let fy = (rng.below(2 * gy + 4) as f64 - 2.0) * 0.5;
            nalgebra::Point2::new(fx * delta, fy * delta)
        } else {
            nalgebra::Point2::new(
                rng.range(-0.2, 1.2) * gx as f64 * delta,
                rng.range(-0.2, 1.2) * gy as f64 * delta,
            )
        };
        let r = if t % 3 == 0 {
            (1 + rng.below(20)) as f64 * 0.5 * delta
        } else {
            rng.range(0.001, 15.0) * delta
        };
        let rr = r * r;
        for iy in 0..gy {
            assert_eq!(
                disc_span_fast(&grid, &w, rr, iy),
                disc_span_exact(&grid, &w, rr, iy),
                "t={t} w={w:?} r={r} iy={iy} delta={delta}"
            );
        }
    }
}
