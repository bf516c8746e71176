//! Training on real data: Replica room0 frames with GT poses, map initialised from GT depth.
//!
//! CI-sized version of the issue target (which is `examples/fit_replica.rs`): 4 frames at
//! 150x85 (1/8 resolution), 120 steps.
#![allow(clippy::needless_range_loop)]

mod common;

use hislam_splat::init::InitOptions;
use hislam_splat::ply::{decode_ply, encode_ply};
use hislam_splat::train::{FitConfig, fit_map};

#[test]
fn fit_replica_small() {
    let views = common::replica::load_views(&[0, 6, 12, 18], 8);
    let cfg = FitConfig {
        iterations: 120,
        seed_every: 2,
        init: InitOptions {
            downsample: 1,
            adaptive_point_size: false,
            ..InitOptions::default()
        },
        ..FitConfig::default()
    };
    let mut first = None;
    let (g, m) = fit_map(views.clone(), &cfg, |it, s| {
        if it == 1 {
            first = Some(*s);
        }
    })
    .unwrap();
    let first = first.unwrap();
    println!("first step: {first:?}\nfinal: {m:?}");
    assert_eq!(m.iterations, 120);
    assert!(m.psnr >= 30.0, "mean training PSNR {:.2} dB < 30", m.psnr);
    assert!(
        m.psnr > first.psnr + 3.0,
        "training must improve PSNR: {:.2} -> {:.2}",
        first.psnr,
        m.psnr
    );
    let d = m.depth_l1_m.unwrap();
    assert!(d <= 0.02, "depth L1 {d} m > 2 cm");
    // Same seed, same result, bit for bit (short runs); the PLY round-trips the fitted map.
    let short = FitConfig {
        iterations: 10,
        ..cfg
    };
    let (g1, m1) = fit_map(views.clone(), &short, |_, _| {}).unwrap();
    let (g2, m2) = fit_map(views, &short, |_, _| {}).unwrap();
    assert_eq!(m1, m2);
    assert_eq!(g1, g2);
    let back = decode_ply(&encode_ply(&g, true).unwrap()).unwrap();
    assert_eq!(back.means, g.means);
}

#[test]
fn densify_clones_splits_and_prunes() {
    use hislam_splat::Gaussians;
    use hislam_splat::train::{DensifyConfig, TrainConfig, TrainView, Trainer};
    use rand::SeedableRng;
    let cam = common::camera(16, 16);
    let mut g = Gaussians::default();
    for (ls, logit) in [(-4.0f32, 0.0f32), (-1.0, 0.0), (-4.0, -8.0), (-4.0, 0.0)] {
        g.means.push([0.1, 0.2, 2.0]);
        g.rotations.push([0.9, 0.1, 0.2, 0.3]);
        g.log_scales.push([ls, ls - 0.5, ls]);
        g.opacity_logits.push(logit);
        g.colors.push([0.5; 3]);
        g.anchors.push(7);
    }
    let view = TrainView {
        camera: cam,
        rgb: vec![0.5; 3 * 256],
        depth: None,
        normal_prior: None,
    };
    let mut t = Trainer::new(g, vec![view], TrainConfig::default()).unwrap();
    t.grad2d_sum = vec![1e-3, 1e-3, 0.0, 1e-5];
    t.grad2d_count = vec![1, 1, 0, 1];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let (added, removed) = t.densify(&DensifyConfig::default(), &mut rng);
    // #0 cloned (small, high gradient), #1 split into 2 (large), #2 pruned (opacity), #3 kept.
    assert_eq!((added, removed), (3, 2));
    let g = &t.gaussians;
    assert_eq!(g.len(), 5);
    assert_eq!(t.adam.len(), 5);
    assert_eq!(g.log_scales[0], [-4.0, -4.5, -4.0]);
    assert_eq!(g.log_scales[2], [-4.0, -4.5, -4.0]);
    let shrunk = -1.0 - 1.6f32.ln();
    assert!(
        (g.log_scales[3][0] - shrunk).abs() < 1e-6 && (g.log_scales[4][0] - shrunk).abs() < 1e-6
    );
    assert_ne!(g.means[3], g.means[4]);
    assert!(g.anchors.iter().all(|a| *a == 7));
    // One step still works on the densified set.
    t.step(0).unwrap();
}

/// `fit_map_gpu` (WGSL forward + backward each step, CPU losses and Adam) against `fit_map` on
/// the same small Replica fit: 3 frames at 1/16 resolution (75x42), 40 steps. The metrics must
/// track the CPU run closely (measured: PSNR 13.6346 vs 13.6345 dB, SSIM 0.496865 vs 0.496877,
/// depth L1 7.727 vs 7.716 cm, same Gaussian count) and a second GPU run must give the same map bit for bit. No
/// adapter -> fails with a clear message unless `HISLAM_SKIP_GPU=1`.
#[cfg(feature = "gpu")]
#[test]
fn gpu_fit_tracks_cpu_fit_and_is_deterministic() {
    use hislam_splat::train::fit_map_gpu;
    let ctx = match hislam_splat::gpu::Context::new() {
        Ok(c) => c,
        Err(e) if std::env::var("HISLAM_SKIP_GPU").is_ok_and(|v| v == "1") => {
            eprintln!("skipping GPU test (HISLAM_SKIP_GPU=1): {e}");
            return;
        }
        Err(e) => {
            panic!("no wgpu adapter ({e}): install mesa-vulkan-drivers or set HISLAM_SKIP_GPU=1")
        }
    };
    let views = common::replica::load_views(&[0, 9, 18], 16);
    let cfg = FitConfig {
        iterations: 40,
        seed_every: 1,
        init: InitOptions {
            downsample: 1,
            adaptive_point_size: false,
            ..InitOptions::default()
        },
        ..FitConfig::default()
    };
    let mut first = None;
    let (gc, mc) = fit_map(views.clone(), &cfg, |it, s| {
        if it == 1 {
            first = Some(*s);
        }
    })
    .unwrap();
    let mut first_gpu = None;
    let (gg, mg) = fit_map_gpu(views.clone(), &cfg, &ctx, |it, s| {
        if it == 1 {
            first_gpu = Some(*s);
        }
    })
    .unwrap();
    let (gg2, mg2) = fit_map_gpu(views, &cfg, &ctx, |_, _| {}).unwrap();
    let (first, first_gpu) = (first.unwrap(), first_gpu.unwrap());
    println!(
        "cpu: first {first:?}\n     final {mc:?}\ngpu: first {first_gpu:?}\n     final {mg:?}"
    );
    assert!(mc.psnr > first.psnr + 1.0, "the CPU fit must improve");
    assert!(
        (first_gpu.psnr - first.psnr).abs() < 1e-3,
        "first-step renders differ"
    );
    assert!(
        (mg.psnr - mc.psnr).abs() <= 0.05,
        "PSNR gpu {} vs cpu {} dB",
        mg.psnr,
        mc.psnr
    );
    assert!(
        (mg.ssim - mc.ssim).abs() <= 1e-3,
        "SSIM gpu {} vs cpu {}",
        mg.ssim,
        mc.ssim
    );
    let (dc, dg) = (mc.depth_l1_m.unwrap(), mg.depth_l1_m.unwrap());
    assert!(
        (dg - dc).abs() <= 0.02 * dc,
        "depth L1 gpu {dg} vs cpu {dc} m"
    );
    assert_eq!(mg.gaussians, mc.gaussians);
    let max_mean_diff = gg
        .means
        .iter()
        .flatten()
        .zip(gc.means.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    println!("max |mean gpu - mean cpu| after 40 steps: {max_mean_diff:e} m");
    // Measured 1.5e-3 m (2026-12-17, lavapipe): Adam's normalised steps turn f32-level gradient
    // differences of Gaussians with near-zero gradients into full-size steps of either sign.
    assert!(
        max_mean_diff < 5e-3,
        "GPU and CPU maps drifted apart: {max_mean_diff} m"
    );
    assert_eq!(mg, mg2, "two GPU fits gave different metrics");
    assert!(gg == gg2, "two GPU fits gave different maps");
}
