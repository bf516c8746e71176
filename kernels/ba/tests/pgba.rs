//! Loop closure kernels: relative-pose factor Jacobians vs finite differences, the reference's
//! Sim(3) adjoint (spec §9.3 [BUG?]) against finite differences, relative-pose extraction,
//! a synthetic loop closed by the Sim(3) PGBA, rollback on bad input, the §9.4 conversion and
//! loop candidates.

#![allow(clippy::needless_range_loop)]

use hislam_ba::pgba::{rel_pose_residual, sim3_left_jacobian};
use hislam_ba::{
    Edge, Intrinsics, LoopDetectParams, PgbaError, PgbaOptions, PgbaProblem, RelPoseFactor,
    induced_coords, loop_candidates, pgba_step, relative_pose_factor, sim3_to_se3,
};
use hislam_geom::{Mat7, Se3, Sim3, Vec3, Vec6, Vec7};
use nalgebra::UnitQuaternion;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const K: Intrinsics = Intrinsics {
    fx: 40.0,
    fy: 38.0,
    cx: 15.5,
    cy: 11.5,
};
const H: usize = 24;
const W: usize = 32;

fn rand7(r: &mut ChaCha8Rng, t: f64, rot: f64, s: f64) -> Vec7 {
    Vec7::from_fn(|k, _| {
        r.random_range(-1.0..1.0)
            * if k < 3 {
                t
            } else if k < 6 {
                rot
            } else {
                s
            }
    })
}

#[test]
fn left_jacobian_is_the_derivative_of_exp() {
    let mut r = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..10 {
        let xi = rand7(&mut r, 0.8, 1.2, 0.4);
        let jl = sim3_left_jacobian(&xi);
        let h = 1e-6;
        for a in 0..7 {
            let mut d = Vec7::zeros();
            d[a] = h;
            // Exp(ξ + δ) Exp(ξ)⁻¹ ≈ Exp(J_l δ).
            let p = (Sim3::exp(&(xi + d)) * Sim3::exp(&xi).inverse()).log();
            let m = (Sim3::exp(&(xi - d)) * Sim3::exp(&xi).inverse()).log();
            let fd = (p - m) / (2.0 * h);
            for b in 0..7 {
                assert!((fd[b] - jl[(b, a)]).abs() < 1e-6, "J_l[{b}][{a}]");
            }
        }
    }
}

#[test]
fn relative_pose_jacobians_match_finite_differences() {
    let mut r = ChaCha8Rng::seed_from_u64(7);
    for _ in 0..20 {
        let si = Sim3::exp(&rand7(&mut r, 1.0, 0.8, 0.3));
        let sj = Sim3::exp(&rand7(&mut r, 1.0, 0.8, 0.3));
        // A measurement near the current relative pose (as in PGBA) and one far from it.
        for noise in [0.05, 0.6] {
            let near = sj * si.inverse();
            let rel = Sim3::exp(&rand7(&mut r, noise, noise, 0.0)) * near;
            let rel = rel.rigid();
            let (e, ji, jj) = rel_pose_residual(&rel, &si, &sj).expect("invertible");
            let h = 1e-6;
            for a in 0..7 {
                let mut d = Vec7::zeros();
                d[a] = h;
                let fdi = (rel_pose_residual(&rel, &si.retract(&d), &sj).expect("ok").0
                    - rel_pose_residual(&rel, &si.retract(&(-d)), &sj)
                        .expect("ok")
                        .0)
                    / (2.0 * h);
                let fdj = (rel_pose_residual(&rel, &si, &sj.retract(&d)).expect("ok").0
                    - rel_pose_residual(&rel, &si, &sj.retract(&(-d)))
                        .expect("ok")
                        .0)
                    / (2.0 * h);
                for b in 0..7 {
                    assert!(
                        (fdi[b] - ji[(b, a)]).abs() < 1e-6 * (1.0 + fdi[b].abs()),
                        "∂e/∂δ_i[{b}][{a}] fd {} vs {} (|e| {})",
                        fdi[b],
                        ji[(b, a)],
                        e.norm()
                    );
                    assert!(
                        (fdj[b] - jj[(b, a)]).abs() < 1e-6 * (1.0 + fdj[b].abs()),
                        "∂e/∂δ_j[{b}][{a}] fd {} vs {}",
                        fdj[b],
                        jj[(b, a)]
                    );
                }
            }
        }
    }
}

/// The reference CUDA kernel's `adjSim3` (spec §9.3 [BUG?]) used for `J_i = −J_j · Ad`: rotation
/// block scaled by `s`, and the σ component `J_σ` alone (the `−tᵀ J_τ` term dropped). The
/// Jacobian it gives disagrees with finite differences (rotation and σ columns), while the exact
/// adjoint ([`hislam_ba::sim3_pixel_jacobian`], tested in `ba.rs`) agrees.
#[test]
fn reference_adjoint_gives_wrong_source_jacobians() {
    let proj = |si: &Sim3, sj: &Sim3, u: f64, v: f64, d: f64| {
        let x = (*sj * si.inverse()).act_h(&hislam_geom::Vec4::new(
            (u - K.cx) / K.fx,
            (v - K.cy) / K.fy,
            1.0,
            d,
        ));
        [K.fx * x.x / x.z + K.cx, K.fy * x.y / x.z + K.cy]
    };
    let mut r = ChaCha8Rng::seed_from_u64(11);
    let (mut worst_rot, mut worst_sigma) = (0.0f64, 0.0f64);
    for _ in 0..10 {
        let si = Sim3::exp(&rand7(&mut r, 0.3, 0.15, 0.15));
        let sj = Sim3::exp(&rand7(&mut r, 0.3, 0.15, 0.15));
        let (u, v, d) = (
            r.random_range(0.0..32.0),
            r.random_range(0.0..24.0),
            r.random_range(0.2..1.0),
        );
        let jac = hislam_ba::sim3_pixel_jacobian(&si, &sj, &K, u, v, d).expect("in front");
        let g = sj * si.inverse();
        // The reference's adjoint (as a matrix whose transpose the kernel applies).
        let rm = g.rotation_matrix();
        let mut ad_ref = Mat7::zeros();
        ad_ref.fixed_view_mut::<3, 3>(0, 0).copy_from(&(rm * g.s));
        ad_ref
            .fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(hislam_geom::hat(&g.t) * rm * g.s));
        ad_ref.fixed_view_mut::<3, 3>(3, 3).copy_from(&(rm * g.s));
        ad_ref[(6, 6)] = 1.0;
        let h = 1e-6;
        for c in 0..2 {
            let jj = nalgebra::SVector::<f64, 7>::from_row_slice(&jac.jj[c]);
            let ji_ref = -(ad_ref.transpose() * jj);
            for a in 0..7 {
                let mut e = Vec7::zeros();
                e[a] = h;
                let fd = (proj(&si.retract(&e), &sj, u, v, d)[c]
                    - proj(&si.retract(&(-e)), &sj, u, v, d)[c])
                    / (2.0 * h);
                assert!((fd - jac.ji[c][a]).abs() < 1e-5 * (1.0 + fd.abs()));
                let err = (fd - ji_ref[a]).abs();
                if (3..6).contains(&a) {
                    worst_rot = worst_rot.max(err);
                } else if a == 6 {
                    worst_sigma = worst_sigma.max(err);
                    assert!(ji_ref[a].abs() < 1e-9, "the reference's σ_i column is zero");
                }
            }
        }
    }
    assert!(
        worst_rot > 0.1,
        "reference rotation columns off: {worst_rot}"
    );
    assert!(worst_sigma > 1.0, "reference σ column off: {worst_sigma}");
}

/// Inverse depth of a slanted wall in front of camera `pose` (world→camera): the plane z_w = 4.
fn wall_disp(pose: &Se3) -> Vec<f32> {
    let inv = pose.inverse();
    let c = inv.t;
    let mut d = vec![0.0f32; H * W];
    for y in 0..H {
        for x in 0..W {
            let ray_c = Vec3::new((x as f64 - K.cx) / K.fx, (y as f64 - K.cy) / K.fy, 1.0);
            let ray_w = inv.rot * ray_c;
            // c + λ ray_w hits z_w = 4 + 0.05 x_w; depth along camera z is λ (ray_c.z = 1).
            let lam = (4.0 - c.z + 0.05 * c.x) / (ray_w.z - 0.05 * ray_w.x);
            d[y * W + x] = (1.0 / lam) as f32;
        }
    }
    d
}

fn exact_edge(poses: &[Se3], disps: &[Vec<f32>], i: usize, j: usize) -> Edge {
    let (t, _) = induced_coords(&poses[i], &poses[j], &disps[i], &K, H, W);
    Edge {
        i,
        j,
        target: t,
        weight: vec![[1.0, 1.0]; H * W],
    }
}

#[test]
fn relative_pose_extraction_recovers_the_measured_motion() {
    let ti = Se3::identity();
    let tj = Se3::exp(&Vec6::new(0.1, -0.05, 0.02, 0.01, 0.03, -0.02));
    let disp = wall_disp(&ti);
    let (target, _) = induced_coords(&ti, &tj, &disp, &K, H, W);
    // Start from a perturbed pose: the iterations (re-projecting with T̃) must return to tj.
    let tj0 = Se3::exp(&Vec6::new(0.01, 0.01, -0.01, 0.003, -0.002, 0.004)).compose(&tj);
    let mut weight = vec![[1.0f32, 1.0]; H * W];
    let f =
        relative_pose_factor(0, 1, &ti, &tj0, &disp, &target, &weight, &K, H, W).expect("valid");
    let err = (f.rel.compose(&tj.inverse())).log().norm();
    assert!(err < 1e-6, "relative pose error {err}");
    assert!(f.var.iter().all(|v| v.is_finite() && *v >= 0.0));
    assert!(
        f.var.iter().all(|v| *v < 1e-8),
        "exact targets: tiny variance {:?}",
        f.var
    );
    // Noisy targets: larger variance.
    let mut r = ChaCha8Rng::seed_from_u64(5);
    let noisy: Vec<[f32; 2]> = target
        .iter()
        .map(|t| {
            [
                t[0] + r.random_range(-0.5..0.5),
                t[1] + r.random_range(-0.5..0.5),
            ]
        })
        .collect();
    let g = relative_pose_factor(0, 1, &ti, &tj, &disp, &noisy, &weight, &K, H, W).expect("valid");
    assert!(g.var[0] > 100.0 * f.var[0].max(1e-15));
    let inf = g.information(1e-3);
    assert!(inf.iter().all(|v| v.is_finite() && *v > 0.0));
    assert_eq!(
        inf[6],
        inf[..6].iter().copied().fold(f64::INFINITY, f64::min)
    );
    // Too few valid weights: no factor.
    for w in weight.iter_mut() {
        *w = [0.05, f32::NAN];
    }
    assert!(relative_pose_factor(0, 1, &ti, &tj, &disp, &target, &weight, &K, H, W).is_none());
}

/// Ground truth: a camera moving along an arc that returns near its start, looking at the wall.
fn loop_gt(n: usize) -> Vec<Se3> {
    (0..n)
        .map(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
            // Camera centre on a circle of radius 0.5 in the x-y plane, small yaw.
            let c = Vec3::new(0.5 * a.cos() - 0.5, 0.5 * a.sin(), 0.1 * a.sin());
            let rot = UnitQuaternion::from_euler_angles(0.05 * a.sin(), 0.08 * a.cos(), 0.0);
            // T_cw = (R, −R c).
            Se3::new(rot, -(rot * c))
        })
        .collect()
}

/// A drifted estimate: camera centres scaled by a growing factor and a small rotation drift,
/// frame 0 exact. Inverse depths follow the drifted scale.
fn drifted(gt: &[Se3]) -> (Vec<Se3>, Vec<Vec<f32>>) {
    let mut poses = Vec::new();
    let mut disps = Vec::new();
    for (k, g) in gt.iter().enumerate() {
        let s = 1.0 + 0.03 * k as f64;
        let inv = g.inverse();
        let drift_rot = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.004 * k as f64);
        let c = inv.t * s + Vec3::new(0.004 * k as f64, 0.0, 0.0);
        let rot = drift_rot * inv.rot;
        let twc = Se3::new(rot, c);
        poses.push(twc.inverse());
        disps.push(wall_disp(g).iter().map(|d| d / s as f32).collect());
    }
    (poses, disps)
}

fn centre(p: &Se3) -> Vec3 {
    p.inverse().t
}

#[test]
fn pgba_closes_a_synthetic_loop() {
    let n = 12;
    let gt = loop_gt(n);
    let (est, disps) = drifted(&gt);
    let gt_disps: Vec<Vec<f32>> = gt.iter().map(wall_disp).collect();
    let mut edges = Vec::new();
    let mut rel = Vec::new();
    // Odometry: weak relative-pose factors (σ_τ = 0.1, σ_φ = 0.03) consistent with the drifted estimate (edges that left the
    // window), and reprojection edges (frozen targets, consistent with the estimate) only next to
    // the two loop keyframes, as PGBA includes the inactive edges of its sources.
    for k in [0, n - 2] {
        edges.push(exact_edge(&est, &disps, k, k + 1));
        edges.push(exact_edge(&est, &disps, k + 1, k));
    }
    for k in 0..n - 1 {
        rel.push(RelPoseFactor {
            i: k,
            j: k + 1,
            rel: est[k + 1].compose(&est[k].inverse()),
            var: [1e-2, 1e-2, 1e-2, 1e-3, 1e-3, 1e-3],
            valid: 1.0,
        });
    }
    // The loop: accurate edges between the last keyframe and the first, both ways (targets from
    // the ground truth geometry).
    edges.push(exact_edge(&gt, &gt_disps, n - 1, 0));
    edges.push(exact_edge(&gt, &gt_disps, 0, n - 1));
    let mut problem = PgbaProblem {
        h: H,
        w: W,
        intrinsics: K,
        poses: est.iter().map(Sim3::from_se3).collect(),
        disps: disps.clone(),
        eta: vec![vec![1e-7; H * W]; n],
        edges,
        rel,
    };
    let end_before = (centre(&est[n - 1]) - centre(&gt[n - 1])).norm();
    // Poses 0 and 1 fixed (the monocular gauge: with edges 0 ↔ 1 they fix the scale of the
    // depths, as the frontend's first two keyframes do).
    let opts = PgbaOptions {
        t0: 2,
        ..PgbaOptions::default()
    };
    let mut last = f64::INFINITY;
    for step in 0..6 {
        let s = pgba_step(&mut problem, &opts).expect("converges");
        assert!(
            s.final_cost <= s.initial_cost * (1.0 + 1e-9),
            "step {step}: {s:?}"
        );
        last = s.final_cost;
    }
    let mut d = problem.disps.clone();
    let (se3, scales) = sim3_to_se3(&problem.poses, &mut d);
    assert_eq!(scales[0], 1.0, "pose 0 is fixed");
    let end_after = (centre(&se3[n - 1]) - centre(&gt[n - 1])).norm();
    assert!(
        end_after * 10.0 < end_before,
        "end error {end_before} -> {end_after} (cost {last})"
    );
    // Scale drift corrected: the last keyframe's depth is back near the ground truth.
    let ratio = d[n - 1][H * W / 2] / gt_disps[n - 1][H * W / 2];
    assert!((ratio - 1.0).abs() < 0.05, "depth ratio {ratio}");
    // Deterministic.
    let mut again = PgbaProblem {
        poses: est.iter().map(Sim3::from_se3).collect(),
        disps,
        ..problem.clone()
    };
    for _ in 0..6 {
        pgba_step(&mut again, &opts).expect("converges");
    }
    assert_eq!(again, problem);
}

#[test]
fn pgba_rejects_bad_input_and_rolls_back() {
    let n = 4;
    let gt = loop_gt(n);
    let disps: Vec<Vec<f32>> = gt.iter().map(wall_disp).collect();
    let mut problem = PgbaProblem {
        h: H,
        w: W,
        intrinsics: K,
        poses: gt.iter().map(Sim3::from_se3).collect(),
        disps,
        eta: vec![vec![1e-7; H * W]; n],
        edges: vec![exact_edge(
            &gt,
            &gt.iter().map(wall_disp).collect::<Vec<_>>(),
            0,
            1,
        )],
        rel: Vec::new(),
    };
    let opts = PgbaOptions::default();
    let mut bad = problem.clone();
    bad.disps[1][3] = f32::NAN;
    let before = format!("{bad:?}");
    assert!(matches!(
        pgba_step(&mut bad, &opts),
        Err(PgbaError::Invalid(_))
    ));
    assert!(format!("{bad:?}") == before, "left untouched");
    let mut bad = problem.clone();
    bad.poses[2].t.x = f64::INFINITY;
    assert!(matches!(
        pgba_step(&mut bad, &opts),
        Err(PgbaError::Invalid(_))
    ));
    let mut bad = problem.clone();
    bad.rel.push(RelPoseFactor {
        i: 0,
        j: 9,
        rel: Se3::identity(),
        var: [1.0; 6],
        valid: 1.0,
    });
    assert!(matches!(
        pgba_step(&mut bad, &opts),
        Err(PgbaError::FactorIndex { .. })
    ));
    // A non-finite target is switched off, not propagated.
    problem.edges[0].target[5] = [f32::NAN, f32::INFINITY];
    pgba_step(&mut problem, &opts).expect("finite");
    assert!(problem.disps.iter().flatten().all(|d| d.is_finite()));
    // A cost that rises is rolled back: zero damping on a problem already at its optimum, with a
    // relative-pose factor whose huge information makes any step overshoot is not needed; instead
    // demand a strict decrease (negative tolerance) at the optimum.
    let strict = PgbaOptions {
        max_cost_rise: -0.5,
        ..opts
    };
    let before = format!("{problem:?}");
    assert!(matches!(
        pgba_step(&mut problem, &strict),
        Err(PgbaError::CostRose { .. })
    ));
    assert!(format!("{problem:?}") == before, "rolled back");
}

#[test]
fn sim3_to_se3_keeps_world_points() {
    let s = Sim3::exp(&Vec7::from_column_slice(&[
        0.3, -0.2, 0.1, 0.1, 0.2, -0.1, 0.4,
    ]));
    let mut d = vec![vec![0.5f32, 0.25]];
    let (t, sc) = sim3_to_se3(&[s], &mut d);
    assert!((sc[0] - s.s).abs() < 1e-15);
    // Pixel ray x0 with inverse depth 0.5: camera point x0/0.5.
    let x0 = Vec3::new(0.1, -0.2, 1.0);
    let w_sim = s.inverse().act(&(x0 / 0.5));
    let w_se3 = t[0].inverse().act(&(x0 / d[0][0] as f64));
    assert!((w_sim - w_se3).norm() < 1e-6, "{w_sim} vs {w_se3}");
    let f = RelPoseFactor {
        i: 0,
        j: 1,
        rel: Se3::new(UnitQuaternion::identity(), Vec3::new(2.0, 0.0, 0.0)),
        var: [1.0; 6],
        valid: 1.0,
    };
    assert_eq!(f.rescaled(2.0).rel.t.x, 1.0);
}

#[test]
fn loop_candidates_are_old_near_and_oldest_first() {
    let n = 30;
    // Keyframes 0..15 walk away along x, 15..30 come back: keyframe 29 is near keyframe 0.
    let poses: Vec<Se3> = (0..n)
        .map(|k| {
            let x = if k < 15 { k as f64 } else { (29 - k) as f64 } * 0.2;
            Se3::new(UnitQuaternion::identity(), Vec3::new(-x, 0.0, 0.0))
        })
        .collect();
    let disps: Vec<Vec<f32>> = poses.iter().map(wall_disp).collect();
    let p = LoopDetectParams {
        min_age: 10,
        max_distance: 3.0,
        max_angle_deg: 120.0,
        max_candidates: 2,
    };
    let c = loop_candidates(&poses, &disps, &K, H, W, 29, &p);
    assert_eq!(c, vec![0, 1]);
    // Too young a query: nothing.
    assert!(loop_candidates(&poses, &disps, &K, H, W, 5, &p).is_empty());
    // Rotated by 150°: rejected by the orientation check.
    let mut rp = poses.clone();
    rp[29] = Se3::new(
        UnitQuaternion::from_euler_angles(0.0, 150f64.to_radians(), 0.0),
        Vec3::zeros(),
    );
    let c = loop_candidates(
        &rp,
        &disps,
        &K,
        H,
        W,
        29,
        &LoopDetectParams {
            max_distance: 1e9,
            ..p
        },
    );
    assert!(c.is_empty(), "{c:?}");
}

/// With exact reprojection edges only (all pairs) and one keyframe perturbed in translation,
/// rotation and scale, PGBA returns it to the ground truth (poses 0 and 1 fixed).
#[test]
fn pgba_recovers_ground_truth_from_exact_edges() {
    let n = 5;
    let gt = loop_gt(n);
    let gd: Vec<Vec<f32>> = gt.iter().map(wall_disp).collect();
    let mut edges = Vec::new();
    for i in 0..n {
        for j in 0..n {
            if i != j {
                edges.push(exact_edge(&gt, &gd, i, j));
            }
        }
    }
    let mut poses: Vec<Sim3> = gt.iter().map(Sim3::from_se3).collect();
    poses[4] = Sim3::exp(&Vec7::from_column_slice(&[
        0.03, -0.02, 0.01, 0.01, 0.0, 0.01, 0.1,
    ])) * poses[4];
    let mut p = PgbaProblem {
        h: H,
        w: W,
        intrinsics: K,
        poses,
        disps: gd,
        eta: vec![vec![1e-7; H * W]; n],
        edges,
        rel: vec![],
    };
    let opts = PgbaOptions {
        t0: 2,
        ..Default::default()
    };
    for _ in 0..4 {
        pgba_step(&mut p, &opts).expect("converges");
    }
    let mut d = p.disps.clone();
    let (se3, _) = sim3_to_se3(&p.poses, &mut d);
    for k in 0..n {
        let e = (centre(&se3[k]) - centre(&gt[k])).norm();
        assert!(e < 1e-6, "keyframe {k}: {e}");
    }
}

/// A camera turning on the spot (1 cm of translation per keyframe, 0.06 rad of yaw): the loop
/// PGBA of `tracking.frontend` (`loop_closure.rs`) with stored relative-pose factors on the old
/// keyframes only, and the local window (the last four) tied by reprojection edges alone.
/// Reprojection hardly sees a keyframe's Sim(3) scale when the baseline is tiny, so a slightly
/// inconsistent loop edge moves the window's scales freely; relative-pose factors extracted from
/// the window's own edges (what `loop_window_factors` adds to the request) tie them to their
/// neighbours.
#[test]
fn window_factors_keep_the_scales_of_a_turning_window_together() {
    let n = 10;
    let gt: Vec<Se3> = (0..n)
        .map(|k| {
            let a = 0.06 * k as f64;
            let rot = UnitQuaternion::from_euler_angles(0.0, a, 0.0);
            let c = Vec3::new(0.003 * k as f64, 0.0, 0.0);
            Se3::new(rot, -(rot * c))
        })
        .collect();
    let gd: Vec<Vec<f32>> = gt.iter().map(wall_disp).collect();
    let window = n - 4..n;
    let solve = |with_window_factors: bool| -> Vec<f64> {
        let mut edges = Vec::new();
        let mut rel = Vec::new();
        let mut r = ChaCha8Rng::seed_from_u64(11);
        let mut noisy = |mut e: Edge| {
            for t in e.target.iter_mut() {
                t[0] += r.random_range(-0.3..0.3);
                t[1] += r.random_range(-0.3..0.3);
            }
            e
        };
        for k in 0..n - 1 {
            let (a, b) = (
                noisy(exact_edge(&gt, &gd, k, k + 1)),
                noisy(exact_edge(&gt, &gd, k + 1, k)),
            );
            if window.contains(&k) {
                edges.push(a);
                edges.push(b);
            } else {
                rel.push(RelPoseFactor {
                    i: k,
                    j: k + 1,
                    rel: gt[k + 1].compose(&gt[k].inverse()),
                    var: [1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5],
                    valid: 1.0,
                });
            }
        }
        if with_window_factors {
            for e in &edges {
                let f = relative_pose_factor(
                    e.i, e.j, &gt[e.i], &gt[e.j], &gd[e.i], &e.target, &e.weight, &K, H, W,
                )
                .expect("valid edge");
                rel.push(f);
            }
        }
        // The loop: the last keyframe against the first, measured with a yaw 0.01 rad off.
        let off = Se3::new(
            UnitQuaternion::from_euler_angles(0.0, 0.03, 0.0),
            Vec3::zeros(),
        )
        .compose(&gt[n - 1]);
        let mut offset = gt.clone();
        offset[n - 1] = off;
        edges.push(exact_edge(&offset, &gd, 0, n - 1));
        edges.push(exact_edge(&gt, &gd, n - 1, 0));
        let mut p = PgbaProblem {
            h: H,
            w: W,
            intrinsics: K,
            poses: gt.iter().map(Sim3::from_se3).collect(),
            disps: gd.clone(),
            eta: vec![vec![1e-7; H * W]; n],
            edges,
            rel,
        };
        let opts = PgbaOptions {
            t0: 1,
            ..PgbaOptions::default()
        };
        for _ in 0..3 {
            pgba_step(&mut p, &opts).expect("converges");
        }
        let mut d = p.disps.clone();
        sim3_to_se3(&p.poses, &mut d).1
    };
    let jump = |s: &[f64]| {
        (n - 4..n)
            .map(|k| (s[k] / s[k - 1]).ln().abs())
            .fold(0.0, f64::max)
    };
    let (without, with) = (solve(false), solve(true));
    assert!(jump(&with) < 0.01, "with window factors: {with:?}");
    assert!(
        jump(&without) > 10.0 * jump(&with),
        "without: {without:?}, with: {with:?}"
    );
}
