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
