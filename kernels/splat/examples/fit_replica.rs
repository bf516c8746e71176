//! Fits Gaussians to the 20 Replica room0 frames with GT poses and a map initialised from GT
//! depth, then prints the training-view metrics (the issue-4 training target).
//!
//! `cargo run --release -p hislam-splat --example fit_replica -- [factor] [iterations] [downsample]`
//! (defaults: factor 2 = 600x340, 3000 iterations, init downsample 4).
#![allow(clippy::needless_range_loop)]

#[path = "../tests/common/replica.rs"]
mod replica;

use hislam_splat::init::InitOptions;
use hislam_splat::train::{FitConfig, fit_map};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |i: usize, d: u64| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let factor = arg(1, 2) as usize;
    let iterations = arg(2, 3000);
    let downsample = arg(3, 4) as u32;
    let frames: Vec<usize> = (0..20).collect();
    let views = replica::load_views(&frames, factor);
    let (w, h) = (views[0].camera.width, views[0].camera.height);
    let cfg = FitConfig {
        iterations,
        seed_every: 5,
        init: InitOptions {
            downsample,
            adaptive_point_size: false,
            ..InitOptions::default()
        },
        ..FitConfig::default()
    };
    let start = std::time::Instant::now();
    let (g, m) = fit_map(views, &cfg, |it, s| {
        if it % 100 == 0 || it == 1 {
            eprintln!(
                "iter {it}: loss {:.4} psnr {:.2} dB depth L1 {:.4} m visible {} ({:.1} s)",
                s.loss,
                s.psnr,
                s.depth_l1.unwrap_or(f64::NAN),
                s.visible,
                start.elapsed().as_secs_f64()
            );
        }
    })
    .expect("fit");
    println!(
        "replica room0 20 frames {w}x{h}: {} iterations, {} Gaussians, mean PSNR {:.2} dB, SSIM {:.4}, depth L1 {:.4} m, {:.1} s",
        m.iterations,
        g.len(),
        m.psnr,
        m.ssim,
        m.depth_l1_m.unwrap_or(f64::NAN),
        start.elapsed().as_secs_f64()
    );
}
