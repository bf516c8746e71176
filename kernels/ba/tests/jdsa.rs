//! JDSA (spec §7): the alignment bases against finite differences, the step's fixed point is a
//! stationary point of the JDSA objective (finite-difference gradient), and on a keyframe whose
//! prior carries a smooth scale distortion the 2x2 grid recovers it where one scale cannot.

use hislam_ba::prior::{AlignModel, JdsaOptions, KeyframePrior, aligned, jdsa_step};
use hislam_ba::reproject::project;
use hislam_ba::{BaProblem, Edge, EdgeGeometry, Intrinsics};
use hislam_geom::{Se3, Vec6};

/// The coarse grid of a 320x240 keyframe.
const H: usize = 30;
const W: usize = 40;
const K: Intrinsics = Intrinsics {
    fx: 32.0,
    fy: 32.0,
    cx: 19.5,
    cy: 14.5,
};

/// True inverse depth of keyframe 0: a slanted, gently curved surface (1/world units).
fn true_disp(px: usize) -> f32 {
    let (u, v) = ((px % W) as f32, (px / W) as f32);
    0.5 + 0.008 * u - 0.004 * v + 0.05 * (0.15 * u).sin()
}

/// Two keyframes (0 fixed at the origin, 1 translated and rotated), an edge 0 -> 1 with exact
/// targets of the true depths; pixels with `u < textured_from` have zero weight (textureless:
/// only the prior knows their depth). Keyframe 0 starts at a constant inverse depth.
fn problem(textured_from: usize) -> BaProblem {
    let t0 = Se3::identity();
    let t1 = Se3::exp(&Vec6::new(0.3, -0.05, 0.1, 0.02, -0.04, 0.01));
    let geo = EdgeGeometry::new(&t0, &t1);
    let mut target = Vec::new();
    let mut weight = Vec::new();
    for px in 0..H * W {
        let (u, v) = ((px % W) as f64, (px / W) as f64);
        let x = geo.transform(&K, u, v, true_disp(px) as f64);
        let uv = project(&K, &x);
        target.push([uv[0] as f32, uv[1] as f32]);
        let w = if px % W >= textured_from { 1.0 } else { 0.0 };
        weight.push([w, w]);
    }
    BaProblem {
        h: H,
        w: W,
        intrinsics: K,
        poses: vec![t0, t1],
        disps: vec![vec![0.6; H * W], (0..H * W).map(true_disp).collect()],
        eta: vec![vec![1e-4; H * W]; 2],
        edges: vec![Edge {
            i: 0,
            j: 1,
            target,
            weight,
        }],
        prior: Vec::new(),
    }
}

/// The prior of keyframe 0: its true inverse depth divided by a bilinear scale field with
/// corner values `corners` (s00, s01, s10, s11), so that `ď · B(p; corners)` is the truth.
fn distorted_prior(corners: [f64; 4]) -> Vec<f32> {
    let ones: Vec<f32> = vec![1.0; H * W];
    let field = aligned(AlignModel::Grid2x2, &corners, &ones, W, H);
    (0..H * W).map(|px| true_disp(px) / field[px]).collect()
}

fn abs_rel(d: &[f32]) -> f64 {
    d.iter()
        .enumerate()
        .map(|(px, &x)| {
            ((1.0 / x as f64) - 1.0 / true_disp(px) as f64).abs() * true_disp(px) as f64
        })
        .sum::<f64>()
        / d.len() as f64
}

/// The JDSA objective: reprojection cost plus `α Σ (d − φ·θ)²`.
fn objective(p: &BaProblem, kp: &KeyframePrior, o: &JdsaOptions) -> f64 {
    let a = aligned(o.model, &kp.theta, &kp.prior, W, H);
    let prior: f64 = p.disps[kp.keyframe]
        .iter()
        .zip(&a)
        .filter(|(_, a)| **a > 0.0)
        .map(|(d, a)| (*d as f64 - *a as f64).powi(2))
        .sum();
    p.cost(o.weight_scale) + o.alpha * prior
}

#[test]
fn bases_are_the_jacobians_of_the_aligned_prior() {
    for model in [
        AlignModel::Scale,
        AlignModel::ScaleShift,
        AlignModel::Grid2x2,
    ] {
        let theta = [0.9, 1.1, 1.05, 0.95];
        let prior = vec![0.7f32; H * W];
        for px in [0, 5, W - 1, 3 * W + 7, H * W - 1] {
            let (u, v) = ((px % W) as f64, (px / W) as f64);
            let phi = model.basis(u, v, W, H, 0.7);
            for i in 0..model.free() {
                let h = 1e-3;
                let (mut tp, mut tm) = (theta, theta);
                tp[i] += h;
                tm[i] -= h;
                let fd = (aligned(model, &tp, &prior, W, H)[px] as f64
                    - aligned(model, &tm, &prior, W, H)[px] as f64)
                    / (2.0 * h);
                assert!(
                    (fd - phi[i]).abs() < 1e-3,
                    "{model:?} pixel {px} coefficient {i}: fd {fd} vs basis {}",
                    phi[i]
                );
            }
        }
    }
    // The grid's corners: all weight on one coefficient there.
    let phi = AlignModel::Grid2x2.basis(0.0, 0.0, W, H, 2.0);
    assert_eq!(phi, [2.0, 0.0, 0.0, 0.0]);
    let phi = AlignModel::Grid2x2.basis((W - 1) as f64, (H - 1) as f64, W, H, 1.0);
    assert!((phi[3] - 1.0).abs() < 1e-5 && phi[0].abs() < 1e-5);
}

#[test]
fn jdsa_converges_to_a_stationary_point_of_its_objective() {
    let corners = [0.8, 1.2, 1.1, 0.9];
    let mut p = problem(15);
    let o = JdsaOptions {
        model: AlignModel::Grid2x2,
        alpha: 0.01,
        ..JdsaOptions::default()
    };
    let mut priors = vec![KeyframePrior {
        keyframe: 0,
        prior: distorted_prior(corners),
        theta: [1.0; 4],
    }];
    let e0 = objective(&p, &priors[0], &o);
    let mut last = e0;
    for it in 0..200 {
        let st = jdsa_step(&mut p, &mut priors, &o).unwrap();
        assert_eq!((st.keyframes, st.solve_failures), (1, 0));
        let e = objective(&p, &priors[0], &o);
        assert!(
            e <= last * (1.0 + 1e-9) + 1e-15,
            "iteration {it}: {e} > {last}"
        );
        last = e;
    }
    assert!(last < 1e-3 * e0, "objective {e0} -> {last}");
    // Finite-difference gradient at the result: every direction is flat (relative to the
    // gradient at the start).
    let grad = |p: &BaProblem, kp: &KeyframePrior| -> Vec<f64> {
        let h = 1e-3f64;
        let mut g = Vec::new();
        for i in 0..4 {
            let (mut a, mut b) = (kp.clone(), kp.clone());
            a.theta[i] += h;
            b.theta[i] -= h;
            g.push((objective(p, &a, &o) - objective(p, &b, &o)) / (2.0 * h));
        }
        for px in [0usize, 17, 60, 100, H * W - 1] {
            let (mut pa, mut pb) = (p.clone(), p.clone());
            pa.disps[0][px] += h as f32;
            pb.disps[0][px] -= h as f32;
            g.push((objective(&pa, kp, &o) - objective(&pb, kp, &o)) / (2.0 * h));
        }
        g
    };
    let g0 = grad(
        &problem(15),
        &KeyframePrior {
            theta: [1.0; 4],
            ..priors[0].clone()
        },
    );
    let g1 = grad(&p, &priors[0]);
    let n0 = g0.iter().map(|v| v * v).sum::<f64>().sqrt();
    let n1 = g1.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(n1 < 1e-3 * n0, "gradient {n0} -> {n1}: {g1:?}");
}

#[test]
fn the_grid_recovers_a_smooth_scale_distortion_one_scale_does_not() {
    let corners = [0.8, 1.2, 1.15, 0.85];
    let run = |model: AlignModel| -> (f64, [f64; 4]) {
        let mut p = problem(25);
        let mut priors = vec![KeyframePrior {
            keyframe: 0,
            prior: distorted_prior(corners),
            theta: model
                .initial(&p.disps[0], &distorted_prior(corners))
                .unwrap(),
        }];
        let o = JdsaOptions {
            model,
            alpha: 0.01,
            ..JdsaOptions::default()
        };
        for _ in 0..100 {
            jdsa_step(&mut p, &mut priors, &o).unwrap();
        }
        (abs_rel(&p.disps[0]), priors[0].theta)
    };
    let (grid, theta) = run(AlignModel::Grid2x2);
    let (one, _) = run(AlignModel::Scale);
    let (shift, _) = run(AlignModel::ScaleShift);
    assert!(grid < 0.002, "grid Abs Rel {grid}");
    assert!(one > 0.02, "one scale Abs Rel {one}");
    assert!(shift > 0.02, "scale + shift Abs Rel {shift}");
    for (t, c) in theta.iter().zip(corners) {
        assert!((t - c).abs() < 0.02 * c, "grid {theta:?} vs {corners:?}");
    }
    // The textured part alone (no prior) only fixes its own pixels.
    let mut p = problem(25);
    for _ in 0..100 {
        jdsa_step(&mut p, &mut [], &JdsaOptions::default()).unwrap();
    }
    assert!(
        abs_rel(&p.disps[0]) > 0.05,
        "no prior: {}",
        abs_rel(&p.disps[0])
    );
}

#[test]
fn bad_priors_are_errors_and_invalid_pixels_are_ignored() {
    let mut p = problem(0);
    let o = JdsaOptions::default();
    let mut wrong = vec![KeyframePrior {
        keyframe: 0,
        prior: vec![1.0; 5],
        theta: [1.0; 4],
    }];
    assert!(jdsa_step(&mut p, &mut wrong, &o).is_err());
    let mut beyond = vec![KeyframePrior {
        keyframe: 7,
        prior: vec![1.0; H * W],
        theta: [1.0; 4],
    }];
    assert!(jdsa_step(&mut p, &mut beyond, &o).is_err());
    // NaN, negative and zero prior values are "no prior there": finite results.
    let mut pr = distorted_prior([1.0; 4]);
    pr[0] = f32::NAN;
    pr[1] = -1.0;
    pr[2] = 0.0;
    let mut priors = vec![KeyframePrior {
        keyframe: 0,
        prior: pr,
        theta: [1.0; 4],
    }];
    let st = jdsa_step(&mut p, &mut priors, &o).unwrap();
    assert_eq!(st.prior_pixels, H * W - 3);
    assert!(p.disps[0].iter().all(|d| d.is_finite() && *d > 0.0));
    assert!(priors[0].theta.iter().all(|t| t.is_finite()));
}

#[test]
fn the_prior_term_in_ba_fixes_textureless_depth() {
    let run = |weight: f64| -> f64 {
        let mut p = problem(25);
        p.prior = vec![(0..H * W).map(true_disp).collect(), Vec::new()];
        let o = hislam_ba::BaOptions {
            t0: 2,
            iterations: 20,
            prior_weight: weight,
            ..Default::default()
        };
        hislam_ba::ba_step(&mut p, &o).unwrap();
        abs_rel(&p.disps[0])
    };
    let (with, without) = (run(0.01), run(0.0));
    assert!(with < 1e-3, "with the prior term: Abs Rel {with}");
    assert!(without > 0.05, "without: Abs Rel {without}");
    // A prior of the wrong size is refused.
    let mut p = problem(25);
    p.prior = vec![vec![1.0; 3], Vec::new()];
    assert!(hislam_ba::ba_step(&mut p, &hislam_ba::BaOptions::default()).is_err());
}
