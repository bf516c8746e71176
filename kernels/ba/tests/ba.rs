//! Dense BA: Jacobians vs finite differences, Schur step vs a dense solve of the full system,
//! convergence on a synthetic scene, motion-only mode, determinism, input validation.

#![allow(clippy::needless_range_loop)]

use hislam_ba::reproject::jacobian_i;
use hislam_ba::{
    BaError, BaOptions, BaProblem, Edge, EdgeGeometry, Intrinsics, ba_step, frame_distance,
    frame_distance_directed, induced_coords, pixel_jacobian,
};
use hislam_geom::{Se3, Vec3, Vec6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const K: Intrinsics = Intrinsics {
    fx: 40.0,
    fy: 38.0,
    cx: 15.5,
    cy: 11.5,
};

fn rand_twist(r: &mut ChaCha8Rng, t: f64, rot: f64) -> Vec6 {
    Vec6::from_fn(|k, _| r.random_range(-1.0..1.0) * if k < 3 { t } else { rot })
}

/// Projection of pixel (u, v) of keyframe i with inverse depth d into keyframe j, computed from the
/// geometry crate (independent of the BA kernel).
fn reproject(ti: &Se3, tj: &Se3, u: f64, v: f64, d: f64) -> [f64; 2] {
    let g = *tj * ti.inverse();
    let x = g.act_h(&hislam_geom::Vec4::new(
        (u - K.cx) / K.fx,
        (v - K.cy) / K.fy,
        1.0,
        d,
    ));
    [K.fx * x.x / x.z + K.cx, K.fy * x.y / x.z + K.cy]
}

#[test]
fn pixel_jacobians_match_finite_differences() {
    let mut r = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..20 {
        let ti = Se3::exp(&rand_twist(&mut r, 0.3, 0.2));
        let tj = Se3::exp(&rand_twist(&mut r, 0.3, 0.2));
        let (u, v, d) = (
            r.random_range(0.0..32.0),
            r.random_range(0.0..24.0),
            r.random_range(0.2..1.0),
        );
        let g = EdgeGeometry::new(&ti, &tj);
        let jac = pixel_jacobian(&g, &K, u, v, d).expect("in front");
        let uv = reproject(&ti, &tj, u, v, d);
        assert!((jac.uv[0] - uv[0]).abs() < 1e-10 && (jac.uv[1] - uv[1]).abs() < 1e-10);
        let ji = jacobian_i(&jac.jj, &g.ad);
        let h = 1e-6;
        for a in 0..6 {
            let mut e = Vec6::zeros();
            e[a] = h;
            let pj = reproject(&ti, &tj.retract(&e), u, v, d);
            let mj = reproject(&ti, &tj.retract(&(-e)), u, v, d);
            let pi = reproject(&ti.retract(&e), &tj, u, v, d);
            let mi = reproject(&ti.retract(&(-e)), &tj, u, v, d);
            for c in 0..2 {
                let fdj = (pj[c] - mj[c]) / (2.0 * h);
                let fdi = (pi[c] - mi[c]) / (2.0 * h);
                assert!(
                    (fdj - jac.jj[c][a]).abs() < 1e-5 * (1.0 + fdj.abs()),
                    "Jj[{c}][{a}]"
                );
                assert!(
                    (fdi - ji[c][a]).abs() < 1e-5 * (1.0 + fdi.abs()),
                    "Ji[{c}][{a}]"
                );
            }
        }
        let pd = reproject(&ti, &tj, u, v, d + h);
        let md = reproject(&ti, &tj, u, v, d - h);
        for c in 0..2 {
            let fd = (pd[c] - md[c]) / (2.0 * h);
            assert!((fd - jac.jd[c]).abs() < 1e-5 * (1.0 + fd.abs()), "Jd[{c}]");
        }
    }
    // Behind the minimum depth: no contribution.
    let back = Se3::new(Default::default(), Vec3::new(0.0, 0.0, -5.0));
    let g = EdgeGeometry::new(&Se3::identity(), &back);
    assert!(pixel_jacobian(&g, &K, 10.0, 10.0, 1.0).is_none());
}

/// A small random problem with noisy targets.
fn small_problem(
    seed: u64,
    n: usize,
    h: usize,
    w: usize,
    noise: f64,
) -> (BaProblem, Vec<Se3>, Vec<Vec<f32>>) {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let gt: Vec<Se3> = (0..n)
        .map(|k| {
            let c = Vec3::new(0.25 * k as f64, 0.05 * (k as f64).sin(), 0.0);
            let rot = Se3::exp(&Vec6::new(
                0.0,
                0.0,
                0.0,
                0.02 * k as f64,
                -0.03 * k as f64,
                0.01,
            ));
            // T_cw = [R | −R c]
            Se3::new(rot.rot, -(rot.rot * c))
        })
        .collect();
    let gt_disp: Vec<Vec<f32>> = (0..n)
        .map(|_| (0..h * w).map(|_| r.random_range(0.25..0.6)).collect())
        .collect();
    let mut edges = Vec::new();
    for i in 0..n {
        for j in 0..n {
            if i != j && (i as i64 - j as i64).abs() <= 2 {
                let mut target = Vec::with_capacity(h * w);
                let mut weight = Vec::with_capacity(h * w);
                for p in 0..h * w {
                    let uv = reproject(
                        &gt[i],
                        &gt[j],
                        (p % w) as f64,
                        (p / w) as f64,
                        gt_disp[i][p] as f64,
                    );
                    target.push([
                        (uv[0] + noise * r.random_range(-1.0..1.0)) as f32,
                        (uv[1] + noise * r.random_range(-1.0..1.0)) as f32,
                    ]);
                    weight.push([r.random_range(0.2..1.0), r.random_range(0.2..1.0)]);
                }
                edges.push(Edge {
                    i,
                    j,
                    target,
                    weight,
                });
            }
        }
    }
    let problem = BaProblem {
        h,
        w,
        intrinsics: K,
        poses: gt.clone(),
        disps: gt_disp.clone(),
        eta: (0..n)
            .map(|_| (0..h * w).map(|_| r.random_range(1e-4..1e-3)).collect())
            .collect(),
        edges,
        prior: Vec::new(),
    };
    (problem, gt, gt_disp)
}

fn perturb(p: &mut BaProblem, seed: u64, from: usize, t: f64, rot: f64, dscale: f64) {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    for k in from..p.poses.len() {
        p.poses[k] = p.poses[k].retract(&rand_twist(&mut r, t, rot));
    }
    for d in p.disps.iter_mut() {
        for v in d.iter_mut() {
            *v *= (1.0 + dscale * r.random_range(-1.0..1.0)) as f32;
        }
    }
}

/// Stacked weighted residuals of the whole problem, from the geometry crate.
fn residuals(p: &BaProblem) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    for e in &p.edges {
        for px in 0..p.h * p.w {
            let uv = reproject(
                &p.poses[e.i],
                &p.poses[e.j],
                (px % p.w) as f64,
                (px / p.w) as f64,
                p.disps[e.i][px] as f64,
            );
            for c in 0..2 {
                out.push((
                    e.target[px][c] as f64 - uv[c],
                    0.001 * e.weight[px][c] as f64,
                ));
            }
        }
    }
    out
}

#[test]
fn schur_step_equals_dense_solve_of_full_system() {
    let (n, h, w) = (4, 4, 5);
    let (mut p, _, _) = small_problem(3, n, h, w, 0.3);
    perturb(&mut p, 4, 1, 0.01, 0.01, 0.05);
    // Unknowns: poses 1..n (t0 = 1, so the first free pose is local index 0: the back-substitution
    // must include it, unlike the reference) and all depths.
    let t0 = 1;
    let np = 6 * (n - t0);
    let nd = n * h * w;
    let m = np + nd;
    // Numeric Jacobian of the residual function (perturbing a f64 copy of the state).
    let base = residuals(&p);
    let nr = base.len();
    let mut jac = vec![0.0; nr * m];
    let step = 1e-6;
    for k in 0..m {
        let eval = |sgn: f64| {
            let mut q = p.clone();
            if k < np {
                let mut e = Vec6::zeros();
                e[k % 6] = sgn * step;
                let kf = t0 + k / 6;
                q.poses[kf] = q.poses[kf].retract(&e);
                residuals(&q)
            } else {
                // Depth perturbation in f64: evaluate with the projection directly.
                let (kf, px) = ((k - np) / (h * w), (k - np) % (h * w));
                let mut out = Vec::new();
                for e in &q.edges {
                    for pp in 0..h * w {
                        let mut d = q.disps[e.i][pp] as f64;
                        if e.i == kf && pp == px {
                            d += sgn * step;
                        }
                        let uv = reproject(
                            &q.poses[e.i],
                            &q.poses[e.j],
                            (pp % w) as f64,
                            (pp / w) as f64,
                            d,
                        );
                        for c in 0..2 {
                            out.push((e.target[pp][c] as f64 - uv[c], 0.0));
                        }
                    }
                }
                out
            }
        };
        let (rp, rm) = (eval(1.0), eval(-1.0));
        for row in 0..nr {
            // residual r = target − π, so ∂π/∂x = −∂r/∂x.
            jac[row * m + k] = -(rp[row].0 - rm[row].0) / (2.0 * step);
        }
    }
    // Dense normal equations (Jᵀ Ω J + diag(0, η)) δ = Jᵀ Ω r.
    let mut a = faer::Mat::<f64>::zeros(m, m);
    let mut b = faer::Mat::<f64>::zeros(m, 1);
    for row in 0..nr {
        let (res, om) = base[row];
        for x in 0..m {
            let jx = jac[row * m + x];
            if jx == 0.0 {
                continue;
            }
            b[(x, 0)] += om * jx * res;
            for y in 0..m {
                a[(x, y)] += om * jx * jac[row * m + y];
            }
        }
    }
    for kf in 0..n {
        for px in 0..h * w {
            let x = np + kf * h * w + px;
            a[(x, x)] += p.eta[kf][px] as f64;
        }
    }
    let delta = {
        use faer::prelude::Solve;
        a.llt(faer::Side::Lower).expect("SPD").solve(&b)
    };
    let mut q = p.clone();
    let opts = BaOptions {
        t0,
        iterations: 1,
        eps: 0.0,
        lambda: 0.0,
        disp_min: -1e9,
        ..Default::default()
    };
    let stats = ba_step(&mut q, &opts).expect("valid problem");
    assert_eq!(stats.solve_failures, 0);
    for kf in t0..n {
        let mut xi = Vec6::zeros();
        for c in 0..6 {
            xi[c] = delta[(6 * (kf - t0) + c, 0)];
        }
        let expect = p.poses[kf].retract(&xi);
        let err = (expect.inverse() * q.poses[kf]).log().norm();
        assert!(
            err < 1e-6 * (1.0 + xi.norm()),
            "pose {kf}: {err} (step {})",
            xi.norm()
        );
    }
    let mut worst: f64 = 0.0;
    for kf in 0..n {
        for px in 0..h * w {
            let want = p.disps[kf][px] as f64 + delta[(np + kf * h * w + px, 0)];
            worst = worst.max((q.disps[kf][px] as f64 - want).abs());
        }
    }
    // f32 storage of the inverse depths limits the agreement.
    assert!(worst < 1e-5, "depth step differs by {worst}");
    // The reference's back-substitution (first free pose left out, spec §6.5 [BUG?]) does not
    // solve the same system: its depth steps are off by far more than the tolerance above.
    let mut quirk = p.clone();
    ba_step(
        &mut quirk,
        &BaOptions {
            compat_skip_first_pose_backsub: true,
            ..opts
        },
    )
    .expect("valid");
    let mut worst_quirk: f64 = 0.0;
    for kf in 0..n {
        for px in 0..h * w {
            let want = p.disps[kf][px] as f64 + delta[(np + kf * h * w + px, 0)];
            worst_quirk = worst_quirk.max((quirk.disps[kf][px] as f64 - want).abs());
        }
    }
    assert!(
        worst_quirk > 100.0 * worst.max(1e-6),
        "quirk {worst_quirk} vs exact {worst}"
    );
}

#[test]
fn converges_on_synthetic_scene_and_is_deterministic() {
    let (n, h, w) = (6, 12, 16);
    let (mut p, gt, gt_disp) = small_problem(11, n, h, w, 0.0);
    perturb(&mut p, 12, 2, 0.02, 0.02, 0.1);
    let start = p.clone();
    let opts = BaOptions {
        t0: 2,
        iterations: 4,
        ..Default::default()
    };
    let mut costs = Vec::new();
    for _ in 0..8 {
        let s = ba_step(&mut p, &opts).expect("valid");
        assert_eq!(s.solve_failures, 0);
        costs.push(s.final_cost);
    }
    assert!(
        costs[0]
            < ba_step(
                &mut start.clone(),
                &BaOptions {
                    iterations: 0,
                    ..opts
                }
            )
            .expect("ok")
            .final_cost
    );
    for k in 0..n {
        let err = (gt[k].inverse() * p.poses[k]).log().norm();
        assert!(err < 1e-4, "pose {k} error {err}");
    }
    let mut worst: f64 = 0.0;
    for k in 0..n {
        for px in 0..h * w {
            worst = worst.max(((p.disps[k][px] - gt_disp[k][px]) / gt_disp[k][px]).abs() as f64);
        }
    }
    assert!(worst < 1e-3, "relative inverse-depth error {worst}");
    assert!(*costs.last().unwrap_or(&1.0) < 1e-6, "{costs:?}");
    // Same input, same bits.
    let mut again = start.clone();
    for _ in 0..8 {
        ba_step(&mut again, &opts).expect("valid");
    }
    assert_eq!(again, p);
}

#[test]
fn motion_only_moves_poses_not_depths() {
    let (n, h, w) = (4, 10, 12);
    let (mut p, gt, gt_disp) = small_problem(21, n, h, w, 0.0);
    perturb(&mut p, 22, 3, 0.03, 0.02, 0.0);
    let opts = BaOptions {
        t0: 3,
        iterations: 10,
        motion_only: true,
        ..Default::default()
    };
    let s = ba_step(&mut p, &opts).expect("valid");
    assert!(s.final_cost < 1e-3 * s.initial_cost, "{s:?}");
    assert_eq!(p.disps, gt_disp);
    for k in 0..3 {
        assert_eq!(p.poses[k], gt[k]);
    }
    let err = (gt[3].inverse() * p.poses[3]).log().norm();
    assert!(err < 1e-5, "pose error {err}");
}

#[test]
fn depth_bounds_and_bad_input() {
    let (mut p, _, _) = small_problem(31, 3, 4, 4, 0.0);
    for d in p.disps[1].iter_mut() {
        *d = 1e-5;
    }
    let opts = BaOptions {
        iterations: 1,
        disp_max: Some(0.5),
        ..Default::default()
    };
    ba_step(&mut p, &opts).expect("valid");
    assert!(
        p.disps
            .iter()
            .flatten()
            .all(|&d| (0.001..=0.5).contains(&d))
    );

    let mut bad = p.clone();
    bad.edges[0].target.pop();
    let e = ba_step(&mut bad, &opts).unwrap_err();
    assert!(
        matches!(e, BaError::PixelCount { what: "target", .. }),
        "{e}"
    );
    assert!(e.to_string().contains("edge 0"), "{e}");
    let mut bad = p.clone();
    bad.disps[2][3] = f32::NAN;
    let e = ba_step(&mut bad, &opts).unwrap_err();
    assert!(e.to_string().contains("keyframe 2"), "{e}");
    let mut bad = p.clone();
    bad.edges[1].j = 9;
    assert!(matches!(
        ba_step(&mut bad, &opts),
        Err(BaError::EdgeIndex { edge: 1, .. })
    ));
    let mut bad = p.clone();
    bad.eta.pop();
    assert!(matches!(
        ba_step(&mut bad, &opts),
        Err(BaError::KeyframeCount { what: "eta", .. })
    ));
    let e = ba_step(&mut p.clone(), &BaOptions { t0: 4, ..opts }).unwrap_err();
    assert!(matches!(e, BaError::Range { .. }), "{e}");
    // Non-finite targets switch pixels off instead of poisoning the solve.
    let mut nanp = p.clone();
    nanp.edges[0].target[0] = [f32::NAN, 0.0];
    let s = ba_step(&mut nanp, &opts).expect("valid");
    assert_eq!(s.nonfinite_inputs, 1);
    assert!(nanp.poses.iter().all(|x| x.is_finite()));
}

#[test]
fn frame_distance_and_induced_coords() {
    let (h, w) = (24, 32);
    let disp = vec![0.5f32; h * w];
    let id = Se3::identity();
    assert!(frame_distance(&id, &id, &disp, &disp, &K, h, w, 0.3).abs() < 1e-12);
    // Pure x translation at constant inverse depth d, with z unchanged: both flows are fx·d·tx.
    let t = Se3::new(Default::default(), Vec3::new(0.2, 0.0, 0.0));
    let dd = frame_distance_directed(&id, &t, &disp, &K, h, w, 0.3);
    assert!((dd - K.fx * 0.5 * 0.2).abs() < 1e-9, "{dd}");
    // Pure rotation: translation-only flow is zero, so D is β times the mean rotational flow.
    let rz = Se3::exp(&Vec6::new(0.0, 0.0, 0.0, 0.0, 0.02, 0.0));
    let (coords, valid) = induced_coords(&id, &rz, &disp, &K, h, w);
    assert!(valid.iter().all(|&v| v));
    let mean_flow: f64 = coords
        .iter()
        .enumerate()
        .map(|(p, c)| {
            ((c[0] as f64 - (p % w) as f64).powi(2) + (c[1] as f64 - (p / w) as f64).powi(2)).sqrt()
        })
        .sum::<f64>()
        / (h * w) as f64;
    let dr = frame_distance_directed(&id, &rz, &disp, &K, h, w, 0.3);
    assert!(
        (dr - 0.3 * mean_flow).abs() < 1e-4,
        "{dr} vs {}",
        0.3 * mean_flow
    );
    // Everything behind the camera: invalid.
    let behind = Se3::new(Default::default(), Vec3::new(0.0, 0.0, -10.0));
    assert_eq!(
        frame_distance_directed(&id, &behind, &disp, &K, h, w, 0.3),
        1000.0
    );
}

#[test]
fn cholesky_solve_rejects_indefinite_systems() {
    let x = hislam_ba::cholesky_solve(2, &[4.0, 1.0, 1.0, 3.0], &[1.0, 2.0]).expect("SPD");
    assert!((4.0 * x[0] + x[1] - 1.0).abs() < 1e-14 && (x[0] + 3.0 * x[1] - 2.0).abs() < 1e-14);
    assert!(hislam_ba::cholesky_solve(2, &[1.0, 2.0, 2.0, 1.0], &[1.0, 2.0]).is_none());
    assert!(hislam_ba::cholesky_solve(2, &[0.0, 0.0, 0.0, 0.0], &[1.0, 2.0]).is_none());
    assert!(hislam_ba::cholesky_solve(3, &[4.0, 1.0, 1.0, 3.0], &[1.0, 2.0]).is_none());
    // A BA call whose reduced system is singular (no damping, no observations of a free pose)
    // reports the failure and leaves that pose where it was.
    let (mut p, _, _) = small_problem(41, 3, 4, 4, 0.0);
    p.edges.retain(|e| e.i != 2 && e.j != 2);
    let before = p.poses[2];
    let s = ba_step(
        &mut p,
        &BaOptions {
            t0: 1,
            iterations: 1,
            eps: 0.0,
            lambda: 0.0,
            ..Default::default()
        },
    )
    .expect("valid");
    assert_eq!(s.solve_failures, 1);
    assert_eq!(p.poses[2], before);
}

#[test]
fn sim3_jacobians_match_finite_differences_and_constrain_source_scale() {
    use hislam_geom::{Sim3, Vec7};
    let proj = |si: &Sim3, sj: &Sim3, u: f64, v: f64, d: f64| {
        let x = (*sj * si.inverse()).act_h(&hislam_geom::Vec4::new(
            (u - K.cx) / K.fx,
            (v - K.cy) / K.fy,
            1.0,
            d,
        ));
        [K.fx * x.x / x.z + K.cx, K.fy * x.y / x.z + K.cy]
    };
    let mut r = ChaCha8Rng::seed_from_u64(51);
    let mut max_sigma_i: f64 = 0.0;
    for _ in 0..20 {
        let rv = |r: &mut ChaCha8Rng| {
            Vec7::from_fn(|k, _| r.random_range(-1.0..1.0) * if k < 3 { 0.3 } else { 0.15 })
        };
        let si = Sim3::exp(&rv(&mut r));
        let sj = Sim3::exp(&rv(&mut r));
        let (u, v, d) = (
            r.random_range(0.0..32.0),
            r.random_range(0.0..24.0),
            r.random_range(0.2..1.0),
        );
        let jac = hislam_ba::sim3_pixel_jacobian(&si, &sj, &K, u, v, d).expect("in front");
        let uv = proj(&si, &sj, u, v, d);
        assert!((jac.uv[0] - uv[0]).abs() < 1e-10 && (jac.uv[1] - uv[1]).abs() < 1e-10);
        let h = 1e-6;
        for a in 0..7 {
            let mut e = Vec7::zeros();
            e[a] = h;
            let (pj, mj) = (
                proj(&si, &sj.retract(&e), u, v, d),
                proj(&si, &sj.retract(&(-e)), u, v, d),
            );
            let (pi, mi) = (
                proj(&si.retract(&e), &sj, u, v, d),
                proj(&si.retract(&(-e)), &sj, u, v, d),
            );
            for c in 0..2 {
                let fdj = (pj[c] - mj[c]) / (2.0 * h);
                let fdi = (pi[c] - mi[c]) / (2.0 * h);
                assert!(
                    (fdj - jac.jj[c][a]).abs() < 1e-5 * (1.0 + fdj.abs()),
                    "Jj[{c}][{a}] {fdj} vs {}",
                    jac.jj[c][a]
                );
                assert!(
                    (fdi - jac.ji[c][a]).abs() < 1e-5 * (1.0 + fdi.abs()),
                    "Ji[{c}][{a}] {fdi} vs {}",
                    jac.ji[c][a]
                );
            }
        }
        let (pd, md) = (proj(&si, &sj, u, v, d + h), proj(&si, &sj, u, v, d - h));
        for c in 0..2 {
            assert!(((pd[c] - md[c]) / (2.0 * h) - jac.jd[c]).abs() < 1e-5);
            // σ_i column = d·J_d (exact adjoint); the reference kernel's is identically zero.
            assert!((jac.ji[c][6] - d * jac.jd[c]).abs() < 1e-9);
            max_sigma_i = max_sigma_i.max(jac.ji[c][6].abs());
            assert!(jac.jj[c][6].abs() < 1e-9, "projection is scale invariant");
        }
    }
    assert!(
        max_sigma_i > 1.0,
        "source-scale column should constrain s_i: {max_sigma_i}"
    );
}

#[test]
fn linearize_checks_its_input() {
    let (mut p, _, _) = small_problem(61, 3, 4, 4, 0.0);
    assert!(hislam_ba::linearize(&p, 1, 3, 0.001, false).is_ok());
    assert!(matches!(
        hislam_ba::linearize(&p, 1, 4, 0.001, false),
        Err(BaError::Range { .. })
    ));
    p.edges[0].weight.truncate(3);
    assert!(matches!(
        hislam_ba::linearize(&p, 1, 3, 0.001, false),
        Err(BaError::PixelCount { what: "weight", .. })
    ));
}

/// The Huber weight: 1 inside the threshold, `delta / |r|` outside, 1 when turned off.
#[test]
fn huber_weight_down_weights_large_residuals() {
    assert_eq!(hislam_ba::huber_weight(0.5, [0.3, 0.4]), 1.0);
    assert!((hislam_ba::huber_weight(0.5, [3.0, 4.0]) - 0.1).abs() < 1e-12);
    assert_eq!(hislam_ba::huber_weight(0.0, [30.0, 40.0]), 1.0);
}

/// Confident wrong matches: a fifth of the targets of every edge displaced by 3 coarse px, with
/// full weight (what a classical operator does on repeated texture). Least squares bends the poses
/// towards them; the Huber loss (0.5 px) keeps them close to the truth.
#[test]
fn huber_loss_resists_confident_outliers() {
    let (n, h, w) = (6, 12, 16);
    let (mut p, gt, _) = small_problem(21, n, h, w, 0.0);
    let mut r = ChaCha8Rng::seed_from_u64(22);
    for e in &mut p.edges {
        for (t, wt) in e.target.iter_mut().zip(e.weight.iter_mut()) {
            if r.random_range(0.0..1.0) < 0.2 {
                let a: f64 = r.random_range(0.0..std::f64::consts::TAU);
                t[0] += (3.0 * a.cos()) as f32;
                t[1] += (3.0 * a.sin()) as f32;
                *wt = [1.0, 1.0];
            }
        }
    }
    perturb(&mut p, 23, 2, 0.02, 0.02, 0.1);
    let pose_error = |huber: f64| {
        let mut q = p.clone();
        let opts = BaOptions {
            t0: 2,
            iterations: 4,
            huber,
            ..Default::default()
        };
        for _ in 0..8 {
            ba_step(&mut q, &opts).expect("valid");
        }
        (2..n)
            .map(|k| (gt[k].inverse() * q.poses[k]).log().norm())
            .fold(0.0f64, f64::max)
    };
    let (ls, hub) = (pose_error(0.0), pose_error(0.5));
    assert!(
        hub < 0.5 * ls,
        "worst pose error: least squares {ls}, Huber {hub}"
    );
}

/// Motion-only linearisation (the trajectory filler's solve: depths fixed, one free pose that is
/// only ever an edge target): its gradient `g = Σ Jᵀ Ω r` is `−½ ∇cost` by central finite
/// differences of the cost under the left update `Exp(ξ)·T_cw`, and no depth blocks are built.
#[test]
fn motion_only_gradient_matches_finite_differences() {
    let (n, h, w) = (4, 6, 8);
    let (mut p, _, _) = small_problem(31, n, h, w, 0.3);
    // Only edges into the last pose, as the filler builds them (keyframes -> frame).
    p.edges.retain(|e| e.j == n - 1);
    perturb(&mut p, 32, n - 1, 0.02, 0.02, 0.0);
    let lin = hislam_ba::linearize(&p, n - 1, n, 0.001, true).expect("valid");
    assert!(lin.sources.is_empty());
    assert_eq!(lin.g.len(), 6);
    let base = p.poses[n - 1];
    let eps = 1e-6;
    for a in 0..6 {
        let mut xi = Vec6::zeros();
        xi[a] = eps;
        let mut q = p.clone();
        q.poses[n - 1] = base.retract(&xi);
        let cp = q.cost(0.001);
        q.poses[n - 1] = base.retract(&(-xi));
        let cm = q.cost(0.001);
        let fd = -0.25 * (cp - cm) / eps;
        let tol = 1e-5 * (1.0 + fd.abs());
        assert!(
            (lin.g[a] - fd).abs() < tol,
            "component {a}: analytic {} vs finite difference {fd}",
            lin.g[a]
        );
    }
    // The Hessian is symmetric positive definite (6 dof observed by two edges).
    for a in 0..6 {
        for b in 0..6 {
            assert!((lin.h[6 * a + b] - lin.h[6 * b + a]).abs() < 1e-12);
        }
        assert!(lin.h[6 * a + a] > 0.0);
    }
}

/// The robust cost is the Huber loss of each pixel's residual norm applied to its weighted
/// squares (computed here from the geometry crate), and equals the plain cost without Huber.
#[test]
fn robust_cost_is_the_huber_loss() {
    let (n, h, w) = (3, 5, 6);
    let (mut p, _, _) = small_problem(41, n, h, w, 0.8);
    perturb(&mut p, 42, 1, 0.01, 0.01, 0.0);
    assert_eq!(p.robust_cost(0.001, 0.0), p.cost(0.001));
    let delta = 0.5;
    let res = residuals(&p);
    let mut expected = 0.0;
    let mut beyond = 0;
    for px in res.chunks_exact(2) {
        let (r0, w0) = px[0];
        let (r1, w1) = px[1];
        let nrm = (r0 * r0 + r1 * r1).sqrt();
        let sq = w0 * r0 * r0 + w1 * r1 * r1;
        if nrm > delta {
            beyond += 1;
            expected += sq * (2.0 * delta * nrm - delta * delta) / (nrm * nrm);
        } else {
            expected += sq;
        }
    }
    assert!(beyond > 10, "{beyond} pixels beyond the threshold");
    let got = p.robust_cost(0.001, delta);
    assert!(
        (got - expected).abs() < 1e-9 * expected,
        "{got} vs {expected}"
    );
    assert!(got < p.cost(0.001));
}
