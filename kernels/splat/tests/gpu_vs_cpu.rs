//! The WGSL rasterizer (`gpu::Context::render` / `backward`) against the CPU reference
//! (`cpu::forward` / `cpu::backward`) on the same seeded scenes: images, intersection counts and
//! every gradient (incl. the camera pose) within stated tolerances, and bit-identical GPU reruns.
//!
//! Tolerances (the two kernels evaluate the same f32 maths in a different operation order, and
//! lavapipe's `exp`/`log` differ from Rust's in the last bits):
//! - images (colour, alpha, depth, normals): max absolute difference `IMG_TOL` (depth relative
//!   to the scene depth, normals only where both kernels give a normal);
//! - gradients: per array, max |gpu - cpu| <= `GRAD_REL` * max |cpu| + `GRAD_ABS`; the degenerate
//!   scene with needles uses `GRAD_REL_DEGENERATE` (justified there).
//!   Measured on lavapipe (2026-12-18): every array of the other scenes within 1.1e-4 of
//!   max |cpu| (the largest: mean2d of the degenerate scene), far inside 2e-3.
//!
//! No adapter -> the tests fail with a clear message, unless `HISLAM_SKIP_GPU=1`.
#![cfg(feature = "gpu")]

mod common;

use hislam_splat::gpu::Context;
use hislam_splat::{GaussianGrads, Gaussians, OutputGrads, RenderCamera, RenderOptions, cpu};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const IMG_TOL: f32 = 2e-4;
const GRAD_REL: f32 = 2e-3;
const GRAD_REL_DEGENERATE: f32 = 5e-3;
const GRAD_ABS: f32 = 1e-6;

fn context() -> Option<Context> {
    match Context::new() {
        Ok(c) => Some(c),
        Err(e) => {
            if std::env::var("HISLAM_SKIP_GPU").is_ok_and(|v| v == "1") {
                eprintln!("skipping GPU test (HISLAM_SKIP_GPU=1): {e}");
                None
            } else {
                panic!(
                    "no wgpu adapter for the WGSL rasterizer tests: {e}. Install \
                     mesa-vulkan-drivers (lavapipe) or set HISLAM_SKIP_GPU=1 to skip"
                );
            }
        }
    }
}

fn output_grads(seed: u64, cam: &RenderCamera, with_normal: bool) -> OutputGrads {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let p = (cam.width * cam.height) as usize;
    let mut r = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
    OutputGrads {
        color: r(3 * p),
        depth: r(p),
        alpha: r(p),
        normal: if with_normal { r(3 * p) } else { Vec::new() },
    }
}

fn max_abs_diff(name: &str, a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "{name}: lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            assert!(x.is_finite() && y.is_finite(), "{name}: non-finite value");
            (x - y).abs()
        })
        .fold(0.0, f32::max)
}

fn check_grad(case: &str, rel: f32, name: &str, gpu: &[f32], cpu: &[f32]) {
    let scale = cpu.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
    let d = max_abs_diff(name, gpu, cpu);
    let tol = rel * scale + GRAD_ABS;
    let at = gpu
        .iter()
        .zip(cpu)
        .position(|(x, y)| (x - y).abs() == d)
        .unwrap_or(0);
    eprintln!(
        "{case}: {name} max diff {d:.3e} at {at} (gpu {}, cpu {}; max |cpu| {scale:.3e}, tol {tol:.3e})",
        gpu[at], cpu[at]
    );
    assert!(
        d <= tol,
        "{case}: gradient {name}: max |gpu - cpu| = {d:e} > {tol:e} (max |cpu| = {scale:e})"
    );
}

fn flat<const K: usize>(v: &[[f32; K]]) -> Vec<f32> {
    v.iter().flatten().copied().collect()
}

fn grads_flat(g: &GaussianGrads) -> Vec<f32> {
    let mut v = flat(&g.means);
    v.extend(flat(&g.rotations));
    v.extend(flat(&g.log_scales));
    v.extend(&g.opacity_logits);
    v.extend(flat(&g.colors));
    v.extend(&g.mean2d_norm);
    v.extend(g.pose);
    v
}

/// Runs one scene through both kernels and compares everything.
fn compare(
    ctx: &Context,
    case: &str,
    g: &Gaussians,
    cam: &RenderCamera,
    opts: &RenderOptions,
    with_normal: bool,
    rel: f32,
) {
    let (co, state) = cpu::forward(g, cam, opts).expect("cpu forward");
    let fwd = ctx.render(g, cam, opts).expect("gpu render");
    let go = &fwd.output;
    assert_eq!(
        fwd.n_intersections as usize,
        state.list.len(),
        "{case}: intersection count gpu vs cpu"
    );
    let zmax = co.depth.iter().copied().fold(1.0f32, f32::max);
    let dc = max_abs_diff("color", &go.color, &co.color);
    let da = max_abs_diff("alpha", &go.alpha, &co.alpha);
    let dd = max_abs_diff("depth", &go.depth, &co.depth) / zmax;
    // Normals: compare only where both kernels define one (a depth on the edge of coverage may
    // be zero on one side and tiny on the other).
    let mut dn = 0.0f32;
    for k in 0..go.normal.len() / 3 {
        let a = &go.normal[3 * k..3 * k + 3];
        let b = &co.normal[3 * k..3 * k + 3];
        if a != [0.0; 3] && b != [0.0; 3] {
            for c in 0..3 {
                dn = dn.max((a[c] - b[c]).abs());
            }
        }
    }
    eprintln!(
        "{case}: {} isects, colour {dc:.2e} alpha {da:.2e} depth(rel) {dd:.2e} normal {dn:.2e}",
        fwd.n_intersections
    );
    assert!(dc <= IMG_TOL, "{case}: colour differs by {dc:e}");
    assert!(da <= IMG_TOL, "{case}: alpha differs by {da:e}");
    assert!(dd <= IMG_TOL, "{case}: depth differs by {dd:e} (relative)");
    assert!(dn <= 10.0 * IMG_TOL, "{case}: normal differs by {dn:e}");

    let og = output_grads(7, cam, with_normal);
    let cg = cpu::backward(g, cam, opts, &state, &og).expect("cpu backward");
    let gg = ctx.backward(&fwd, &og).expect("gpu backward");
    check_grad(case, rel, "means", &flat(&gg.means), &flat(&cg.means));
    check_grad(
        case,
        rel,
        "rotations",
        &flat(&gg.rotations),
        &flat(&cg.rotations),
    );
    check_grad(
        case,
        rel,
        "log_scales",
        &flat(&gg.log_scales),
        &flat(&cg.log_scales),
    );
    check_grad(
        case,
        rel,
        "opacity_logits",
        &gg.opacity_logits,
        &cg.opacity_logits,
    );
    check_grad(case, rel, "colors", &flat(&gg.colors), &flat(&cg.colors));
    check_grad(case, rel, "mean2d_norm", &gg.mean2d_norm, &cg.mean2d_norm);
    check_grad(case, rel, "pose", &gg.pose, &cg.pose);

    // Bit-identical rerun on the GPU.
    let fwd2 = ctx.render(g, cam, opts).expect("gpu render (rerun)");
    let gg2 = ctx.backward(&fwd2, &og).expect("gpu backward (rerun)");
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    assert!(
        bits(&fwd2.output.color) == bits(&go.color)
            && bits(&fwd2.output.depth) == bits(&go.depth)
            && bits(&fwd2.output.alpha) == bits(&go.alpha)
            && bits(&fwd2.output.normal) == bits(&go.normal),
        "{case}: GPU forward rerun is not bit-identical"
    );
    assert!(
        bits(&grads_flat(&gg2)) == bits(&grads_flat(&gg)),
        "{case}: GPU backward rerun is not bit-identical"
    );
}

#[test]
fn random_scenes_64x48() {
    let Some(ctx) = context() else { return };
    let cam = common::camera(64, 48);
    for seed in 0..2u64 {
        let g = common::random_scene(seed, 300, &cam, 1.0, 4.0, 0.02);
        compare(
            &ctx,
            &format!("64x48 seed {seed}"),
            &g,
            &cam,
            &RenderOptions::default(),
            seed == 1,
            GRAD_REL,
        );
    }
}

#[test]
fn random_scene_160x120() {
    let Some(ctx) = context() else { return };
    let cam = common::camera(160, 120);
    let g = common::random_scene(11, 600, &cam, 1.0, 5.0, 0.015);
    compare(
        &ctx,
        "160x120",
        &g,
        &cam,
        &RenderOptions::default(),
        true,
        GRAD_REL,
    );
}

#[test]
fn near_opaque_scene() {
    let Some(ctx) = context() else { return };
    let cam = common::camera(64, 48);
    let mut g = common::random_scene(3, 300, &cam, 1.0, 3.0, 0.03);
    for o in &mut g.opacity_logits {
        *o = 6.0 + (*o).abs();
    }
    compare(
        &ctx,
        "near-opaque",
        &g,
        &cam,
        &RenderOptions::default(),
        false,
        GRAD_REL,
    );
}

#[test]
fn degenerate_gaussians() {
    let Some(ctx) = context() else { return };
    let cam = common::camera(64, 48);
    let g = common::degenerate_scene(&cam, false);
    compare(
        &ctx,
        "degenerate",
        &g,
        &cam,
        &RenderOptions::default(),
        true,
        GRAD_REL,
    );
}

/// Needles: two scales e^-6 of the third, a 2D eigenvalue ratio of about e^12. Until
/// 2026-12-18 this failed (rotation gradients off by 2.6x between the kernels) because both
/// projection backwards formed `dL/dΣ₂ = -C G C` (entries ~ 1/λ_min²) and multiplied it back by
/// `T` and `Σ`: f32 rounding amplified by the eigenvalue ratio (the CPU chain alone, against
/// f64 in `tests/needle_projection.rs`: Gaussian 36's log-scale gradient 0.64 for 2.0e-4). Both
/// kernels now chain through `P = Σ₂⁻¹ M` in cross-product form and take `det Σ₂` by
/// Cauchy-Binet (`cpu::forward::cov2`); the CPU chain is within 4.4e-4 of f64 on these needles.
///
/// Tolerance `GRAD_REL_DEGENERATE` = 5e-3 of max |cpu| per array. Measured on lavapipe (AMD
/// EPYC, 2026-12-18): pose 2.0e-3 (a sum over all Gaussians of terms up to max |d mean| whose
/// per-Gaussian differences, 4.5e-4 of it, come from the two kernels' different per-pixel
/// summation order feeding the needles' sensitive chain), rotations 6.0e-4, means 4.5e-4,
/// mean2d 4.5e-4, others <= 5.2e-5; images as in the other scenes (colour 3.8e-6).
#[test]
fn degenerate_gaussians_with_needles() {
    let Some(ctx) = context() else { return };
    let cam = common::camera(64, 48);
    let g = common::degenerate_scene(&cam, true);
    compare(
        &ctx,
        "degenerate with needles",
        &g,
        &cam,
        &RenderOptions::default(),
        true,
        GRAD_REL_DEGENERATE,
    );
}

#[test]
fn non_default_options() {
    let Some(ctx) = context() else { return };
    let cam = common::camera(64, 48);
    let g = common::random_scene(8, 300, &cam, 0.4, 3.0, 0.02);
    let opts = RenderOptions {
        near: 0.6,
        alpha_max: 0.95,
        alpha_min: 0.01,
        transmittance_min: 1e-3,
        fov_clamp: 1.1,
        background: [0.2, 0.5, 0.9],
        dilation_px2: 0.7,
    };
    compare(
        &ctx,
        "non-default options",
        &g,
        &cam,
        &opts,
        false,
        GRAD_REL,
    );
}

#[test]
fn bad_options_are_rejected() {
    let Some(ctx) = context() else { return };
    let cam = common::camera(64, 48);
    let g = common::random_scene(1, 10, &cam, 1.0, 3.0, 0.02);
    let opts = RenderOptions {
        alpha_min: f32::NAN,
        ..RenderOptions::default()
    };
    let err = ctx
        .render(&g, &cam, &opts)
        .err()
        .expect("NaN alpha_min must be rejected");
    assert!(err.to_string().contains("RenderOptions"), "{err}");
}
