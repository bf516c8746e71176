//! `cargo bench -p hislam-splat --bench raster`: CPU forward and forward+backward at 616x344
//! with 50k, 200k and 1M random Gaussians (seeded), next to two baselines measured in the same
//! run on the same core: a scalar f32 FMA loop (single-core compute peak of this code style) and
//! a memory copy (bandwidth). `HISLAM_BENCH_REPS` sets the repetitions (default 3, median).
#![allow(clippy::needless_range_loop)]

use std::hint::black_box;
use std::time::Instant;

use hislam_splat::RenderOptions;
use hislam_splat::cpu::{backward, forward};
use hislam_splat::synthetic::{bench_camera, random_output_grads, random_scene};

/// Nominal f32 operations per evaluated (pixel, Gaussian) pair (counted by the forward pass;
/// the backward pass evaluates at most as many): power (9), exp (~10), alpha
/// clamp/tests (4), blending of colour/alpha/distance (14). The backward pass is about 3x.
const FLOP_PER_PAIR_FWD: f64 = 37.0;
const FLOP_PER_PAIR_BWD: f64 = 110.0;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let reps: usize = std::env::var("HISLAM_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    // Baseline 1: scalar FMA throughput (8 independent chains).
    let iters = 50_000_000u64;
    let t0 = Instant::now();
    let mut acc = [1.0f32, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7];
    for _ in 0..iters / 8 {
        acc = black_box(acc);
        for a in acc.iter_mut() {
            *a = *a * 0.999_999 + 1e-7;
        }
    }
    black_box(acc);
    let fma_flops = 2.0 * iters as f64 / t0.elapsed().as_secs_f64();
    // Baseline 2: memory copy bandwidth (256 MiB read + write).
    let src = vec![1u8; 256 << 20];
    let mut dst = vec![0u8; 256 << 20];
    let t0 = Instant::now();
    dst.copy_from_slice(black_box(&src));
    black_box(&dst);
    let bw = 2.0 * src.len() as f64 / t0.elapsed().as_secs_f64();
    drop((src, dst));
    println!(
        "baseline: scalar f32 multiply-add loop {:.2} GFLOP/s, memcpy {:.2} GB/s (one core)",
        fma_flops / 1e9,
        bw / 1e9
    );

    let cam = bench_camera();
    let opts = RenderOptions::default();
    let n_pix = (cam.width * cam.height) as usize;
    let grads = random_output_grads(n_pix, 1);
    println!(
        "| Gaussians | forward ms | fwd+bwd ms | pairs/px | fwd GFLOP/s (% of multiply-add baseline) | bwd GFLOP/s |"
    );
    println!("|---|---|---|---|---|---|");
    for n in [50_000usize, 200_000, 1_000_000] {
        let g = random_scene(n, 7, &cam);
        let (_, st) = forward(&g, &cam, &opts).expect("forward");
        let pr = st.pairs_evaluated as f64;
        let mut tf = Vec::new();
        let mut tb = Vec::new();
        for _ in 0..reps {
            let t0 = Instant::now();
            let (out, st) = forward(&g, &cam, &opts).expect("forward");
            let f = t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            let gr = backward(&g, &cam, &opts, &st, &grads).expect("backward");
            let b = t1.elapsed().as_secs_f64();
            black_box((out, gr));
            tf.push(f);
            tb.push(f + b);
        }
        let (f, fb) = (median(tf), median(tb));
        let gf = pr * FLOP_PER_PAIR_FWD / f;
        let gb = pr * FLOP_PER_PAIR_BWD / (fb - f);
        println!(
            "| {n} | {:.1} | {:.1} | {:.1} | {:.2} ({:.0}%) | {:.2} |",
            f * 1e3,
            fb * 1e3,
            pr / n_pix as f64,
            gf / 1e9,
            100.0 * gf / fma_flops,
            gb / 1e9
        );
    }
}
