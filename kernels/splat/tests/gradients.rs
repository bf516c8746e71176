//! Every gradient of the CPU backward pass against central finite differences.
//!
//! The hard cut-offs of the rasterizer (alpha_min, the transmittance stop, the 0.99 clamp) make
//! finite differences invalid at the pixels they switch, so these tests use the smoothed variant:
//! `alpha_min` ~ 0 and no transmittance stop, opacities below the clamp, and scenes away from the
//! near plane and the field-of-view clamp. The loss is accumulated in f64.
#![allow(clippy::needless_range_loop)]

mod common;

use common::{camera, world_point};
use hislam_splat::cpu::{backward, forward};
use hislam_splat::{Gaussians, OutputGrads, RenderCamera, RenderOptions, RenderOutput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn smooth_opts() -> RenderOptions {
    RenderOptions {
        alpha_min: 1e-12,
        transmittance_min: 0.0,
        ..RenderOptions::default()
    }
}

struct Weights {
    color: Vec<f32>,
    depth: Vec<f32>,
    alpha: Vec<f32>,
    normal: Vec<f32>,
}

fn scene(seed: u64, cam: &RenderCamera) -> Gaussians {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::default();
    for _ in 0..7 {
        let z = rng.random_range(1.5..3.0);
        let u = rng.random_range(-0.25..0.25);
        let v = rng.random_range(-0.2..0.2);
        g.means.push(world_point(cam, u, v, z));
        g.rotations
            .push(std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
        g.log_scales.push(std::array::from_fn(|_| {
            (rng.random_range(0.05f32..0.25) * z * 0.4).ln()
        }));
        g.opacity_logits.push(rng.random_range(-1.0..1.0));
        g.colors
            .push(std::array::from_fn(|_| rng.random_range(0.1..0.9)));
        g.anchors.push(0);
    }
    g
}

fn weights(seed: u64, out: &RenderOutput, use_normal: bool) -> Weights {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = out.alpha.len();
    let mut w = Weights {
        color: (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        depth: vec![0.0; n],
        alpha: (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        normal: vec![0.0; 3 * n],
    };
    for k in 0..n {
        if out.alpha[k] > 0.1 {
            w.depth[k] = rng.random_range(-1.0..1.0);
            if use_normal && out.normal[3 * k..3 * k + 3] != [0.0; 3] {
                for c in 0..3 {
                    w.normal[3 * k + c] = rng.random_range(-1.0..1.0);
                }
            }
        }
    }
    w
}

fn loss(g: &Gaussians, cam: &RenderCamera, w: &Weights, opts: &RenderOptions) -> f64 {
    let (out, _) = forward(g, cam, opts).unwrap();
    let dotw = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| *x as f64 * *y as f64)
            .sum::<f64>()
    };
    dotw(&out.color, &w.color)
        + dotw(&out.depth, &w.depth)
        + dotw(&out.alpha, &w.alpha)
        + dotw(&out.normal, &w.normal)
}

fn check(name: &str, analytic: &[f32], fd: &[f64], tol: f64) {
    let num: f64 = analytic
        .iter()
        .zip(fd)
        .map(|(a, f)| (*a as f64 - f).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = fd.iter().map(|f| f * f).sum::<f64>().sqrt();
    println!(
        "{name}: |analytic - fd| / |fd| = {:.2e} (|fd| = {den:.3e})",
        num / den
    );
    assert!(den > 1e-6, "{name}: gradient vanishes, test is meaningless");
    assert!(
        num <= tol * den,
        "{name}: analytic {analytic:?}\n fd {fd:?}"
    );
}

/// `dil`: the low-pass dilation (px²), INRIA's 0.3 (the default) or the reference's 0.
fn run(seed: u64, use_normal: bool, dil: f32) {
    let cam = camera(28, 22);
    let g = scene(seed, &cam);
    let opts = RenderOptions {
        dilation_px2: dil,
        ..smooth_opts()
    };
    let (out, state) = forward(&g, &cam, &opts).unwrap();
    let w = weights(seed + 1, &out, use_normal);
    let grads = OutputGrads {
        color: w.color.clone(),
        depth: w.depth.clone(),
        alpha: w.alpha.clone(),
        normal: if use_normal {
            w.normal.clone()
        } else {
            Vec::new()
        },
    };
    let w = Weights {
        normal: if use_normal {
            w.normal
        } else {
            vec![0.0; w.normal.len()]
        },
        ..w
    };
    let gr = backward(&g, &cam, &opts, &state, &grads).unwrap();
    let fd = |f: &dyn Fn(&mut Gaussians, f32), eps: f32| -> f64 {
        let mut gp = g.clone();
        f(&mut gp, eps);
        let mut gm = g.clone();
        f(&mut gm, -eps);
        (loss(&gp, &cam, &w, &opts) - loss(&gm, &cam, &w, &opts)) / (2.0 * eps as f64)
    };
    let n = g.len();
    let (mut a_m, mut f_m, mut a_r, mut f_r, mut a_s, mut f_s) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    let (mut a_o, mut f_o, mut a_c, mut f_c) = (vec![], vec![], vec![], vec![]);
    for i in 0..n {
        for k in 0..3 {
            a_m.push(gr.means[i][k]);
            f_m.push(fd(&|g, e| g.means[i][k] += e, 1e-3));
            a_s.push(gr.log_scales[i][k]);
            f_s.push(fd(&|g, e| g.log_scales[i][k] += e, 1e-3));
            a_c.push(gr.colors[i][k]);
            f_c.push(fd(&|g, e| g.colors[i][k] += e, 1e-3));
        }
        for k in 0..4 {
            a_r.push(gr.rotations[i][k]);
            f_r.push(fd(&|g, e| g.rotations[i][k] += e, 1e-3));
        }
        a_o.push(gr.opacity_logits[i]);
        f_o.push(fd(&|g, e| g.opacity_logits[i] += e, 1e-3));
    }
    let tol = 1e-2;
    check("means", &a_m, &f_m, tol);
    check("rotations", &a_r, &f_r, tol);
    check("log_scales", &a_s, &f_s, tol);
    check("opacity_logits", &a_o, &f_o, tol);
    check("colors", &a_c, &f_c, tol);
    // Pose: T_cw <- Exp(xi) T_cw, xi = (tau, phi).
    let mut f_p = vec![];
    for k in 0..6 {
        let eps = 1e-3;
        let lp = |s: f64| {
            let mut xi = [0.0f64; 6];
            xi[k] = s * eps;
            loss(&g, &perturb(&cam, xi), &w, &opts)
        };
        f_p.push((lp(1.0) - lp(-1.0)) / (2.0 * eps));
    }
    check("pose", &gr.pose, &f_p, tol);
}

/// `Exp(xi) * T` for the se(3) twist `xi = (tau, phi)` (f64, exact exponential).
fn perturb(cam: &RenderCamera, xi: [f64; 6]) -> RenderCamera {
    let phi = [xi[3], xi[4], xi[5]];
    let th = (phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]).sqrt();
    let k = [
        [0.0, -phi[2], phi[1]],
        [phi[2], 0.0, -phi[0]],
        [-phi[1], phi[0], 0.0],
    ];
    let k2: [[f64; 3]; 3] =
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|l| k[i][l] * k[l][j]).sum()));
    let (a, b, c) = if th < 1e-12 {
        (1.0, 0.5, 1.0 / 6.0)
    } else {
        (
            th.sin() / th,
            (1.0 - th.cos()) / (th * th),
            (th - th.sin()) / (th * th * th),
        )
    };
    let id = |i: usize, j: usize| if i == j { 1.0 } else { 0.0 };
    let r: [[f64; 3]; 3] =
        std::array::from_fn(|i| std::array::from_fn(|j| id(i, j) + a * k[i][j] + b * k2[i][j]));
    let v: [[f64; 3]; 3] =
        std::array::from_fn(|i| std::array::from_fn(|j| id(i, j) + b * k[i][j] + c * k2[i][j]));
    let w0 = cam.rot_cw.map(|r| r.map(|x| x as f64));
    let t0 = cam.t_cw.map(|x| x as f64);
    let mut out = *cam;
    for i in 0..3 {
        for j in 0..3 {
            out.rot_cw[i][j] = (0..3).map(|l| r[i][l] * w0[l][j]).sum::<f64>() as f32;
        }
        out.t_cw[i] = ((0..3)
            .map(|l| r[i][l] * t0[l] + v[i][l] * xi[l])
            .sum::<f64>()) as f32;
    }
    out
}

#[test]
fn gradients_match_finite_differences() {
    for seed in [1, 2, 3] {
        run(seed, false, 0.3);
    }
}

#[test]
fn gradients_without_dilation_match_finite_differences() {
    // The scenes of the test above as it was before the dilation (the reference rasterizer).
    for seed in [1, 2, 3] {
        run(seed, false, 0.0);
    }
}

#[test]
fn gradients_through_depth_normals_match_finite_differences() {
    run(5, true, 0.3);
}

#[test]
fn backward_is_deterministic_and_finite_on_garbage() {
    let cam = camera(64, 48);
    let mut g = common::random_scene(9, 3000, &cam, 0.3, 6.0, 0.02);
    let opts = RenderOptions::default();
    let (out, st) = forward(&g, &cam, &opts).unwrap();
    let n = out.alpha.len();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let grads = OutputGrads {
        color: (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        depth: (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        alpha: (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        normal: (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
    };
    let a = backward(&g, &cam, &opts, &st, &grads).unwrap();
    let b = backward(&g, &cam, &opts, &st, &grads).unwrap();
    assert_eq!(format!("{a:?}"), format!("{b:?}"));
    // Garbage parameters and garbage upstream gradients: finite results, no panic.
    for i in (0..g.len()).step_by(7) {
        g.means[i][i % 3] = [f32::NAN, f32::INFINITY, 1e30][i % 3];
        g.log_scales[i][(i + 1) % 3] = [f32::INFINITY, -1e30, f32::NAN][i % 3];
    }
    let (_, st) = forward(&g, &cam, &opts).unwrap();
    let mut bad = grads.clone();
    for k in (0..n).step_by(13) {
        bad.depth[k] = f32::NAN;
        bad.color[3 * k] = f32::INFINITY;
    }
    let c = backward(&g, &cam, &opts, &st, &bad).unwrap();
    let all = c
        .means
        .iter()
        .flatten()
        .chain(c.rotations.iter().flatten())
        .chain(c.log_scales.iter().flatten())
        .chain(c.opacity_logits.iter())
        .chain(c.colors.iter().flatten())
        .chain(c.pose.iter());
    for v in all {
        assert!(v.is_finite());
    }
    // A state from another scene is an error.
    let g2 = common::random_scene(9, 10, &cam, 0.3, 6.0, 0.02);
    assert!(backward(&g2, &cam, &opts, &st, &grads).is_err());
}
