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
