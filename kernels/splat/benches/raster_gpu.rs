//! Benchmark of the WGSL rasterizer: forward and forward+backward at 616x344 (W x H) with 50k,
//! 200k and 1M random Gaussians, on whatever adapter wgpu picks (lavapipe on a CPU machine).
//!
//! `cargo bench -p hislam-splat --features gpu --bench raster_gpu [-- 50000 200000]`
//!
//! Baselines measured in the same run on the same scenes: the CPU reference kernel
//! (`cpu::forward`, `cpu::backward` on `threads::par_available()` threads, i.e. every core, as
//! lavapipe; results identical to one thread), and a device-side buffer copy of the
//! Gaussian parameters and the image-sized outputs (the memory-bandwidth floor of a pass over
//! the same data), reported as bytes per second. Columns `fwd x` / `f+b x` are CPU time over
//! WGSL time (> 1: the WGSL kernel is faster).
//!
//! Machine peaks, measured in the same run before the scenes: a single-thread f32
//! multiply-add loop with 64 independent accumulators (auto-vectorised by this build: the
//! compute peak of plain Rust code on one core) and a 256 MiB memcpy (one core). The achieved
//! rates use nominal FLOP counts per evaluated (pixel, Gaussian) pair of the CPU forward
//! (`ForwardState::pairs_evaluated`, same scene for both kernels): 37 forward, 37 plus 110 for
//! forward and backward (as `benches/raster.rs`; since the per-row culling of 2026-12-18 the
//! count excludes pixels outside each Gaussian's alpha ellipse). Both kernels use every core and
//! are compared with the peak times the core count.
#[path = "../tests/common/threads.rs"]
mod threads;

use std::time::Instant;

use hislam_splat::gpu::Context;
use hislam_splat::{Gaussians, OutputGrads, RenderCamera, RenderOptions, cpu};

/// Nominal f32 operations per (pixel, Gaussian) pair, forward and backward (see `raster.rs`).
const FLOP_PER_PAIR_FWD: f64 = 37.0;
const FLOP_PER_PAIR_BWD: f64 = 110.0;

/// Single-thread f32 multiply-add rate (FLOP/s) of 64 independent accumulators, in the widest
/// vector instructions the CPU kernels use on this processor: AVX2 where it has it (the row
/// kernels of `cpu::row` are chosen the same way), SSE2 (the x86_64 baseline) otherwise.
fn fma_peak() -> (f64, &'static str) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor has AVX2 (checked just above).
        return (unsafe { fma_peak_avx2() }, "AVX2, 8 lanes");
    }
    (fma_loop(), "baseline ISA")
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn fma_peak_avx2() -> f64 {
    fma_loop()
}

#[inline(always)]
fn fma_loop() -> f64 {
    let iters = 4_000_000u64;
    let mut acc = [0.0f32; 64];
    for (k, a) in acc.iter_mut().enumerate() {
        *a = 1.0 + k as f32 * 1e-3;
    }
    let t0 = Instant::now();
    for _ in 0..iters {
        acc = std::hint::black_box(acc);
        for a in acc.iter_mut() {
            *a = *a * 0.999_999 + 1e-7;
        }
    }
    std::hint::black_box(acc);
    2.0 * 64.0 * iters as f64 / t0.elapsed().as_secs_f64()
}

/// Single-thread memcpy bandwidth (bytes read + written per second) of 256 MiB, best of 3.
fn memcpy_peak() -> f64 {
    let src = vec![1u8; 256 << 20];
    let mut dst = vec![0u8; 256 << 20];
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t0 = Instant::now();
        dst.copy_from_slice(std::hint::black_box(&src));
        std::hint::black_box(&dst);
        best = best.min(t0.elapsed().as_secs_f64());
    }
    2.0 * src.len() as f64 / best
}

/// Deterministic xorshift so the benchmark needs no extra dependencies.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    fn range(&mut self, a: f32, b: f32) -> f32 {
        a + (b - a) * self.next()
    }
}

fn scene(n: usize) -> Gaussians {
    let mut r = Rng(0x9E37_79B9_7F4A_7C15);
    let mut g = Gaussians::default();
    // A room-like depth range; scales shrink with count so coverage stays comparable.
    let base = 0.02 * (200_000.0 / n as f32).sqrt();
    for _ in 0..n {
        let z = r.range(1.0, 5.0);
        g.means
            .push([r.range(-0.55, 0.55) * z, r.range(-0.31, 0.31) * z, z]);
        g.rotations.push([
            r.range(-1.0, 1.0),
            r.range(-1.0, 1.0),
            r.range(-1.0, 1.0),
            r.range(-1.0, 1.0),
        ]);
        g.log_scales.push([
            (base * r.range(0.3, 2.0)).ln(),
            (base * r.range(0.3, 2.0)).ln(),
            (base * r.range(0.3, 2.0)).ln(),
        ]);
        g.opacity_logits.push(r.range(-2.0, 2.0));
        g.colors.push([r.next(), r.next(), r.next()]);
        g.anchors.push(0);
    }
    g
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let counts: Vec<usize> = {
        let args: Vec<usize> = std::env::args()
            .skip(1)
            .filter_map(|a| a.parse().ok())
            .collect();
        if args.is_empty() {
            vec![50_000, 200_000, 1_000_000]
        } else {
            args
        }
    };
    let ctx = Context::new()?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (peak_flops, isa) = fma_peak();
    let peak_bw = memcpy_peak();
    println!(
        "peak (same run): f32 multiply-add ({isa}, mul + add, no FMA as the kernels) {:.2} \
         GFLOP/s per core ({cores} cores: {:.2}), memcpy {:.2} GB/s (one core)",
        peak_flops / 1e9,
        peak_flops * cores as f64 / 1e9,
        peak_bw / 1e9
    );
    let (w, h) = (616u32, 344u32);
    let cam = RenderCamera {
        width: w,
        height: h,
        fx: 600.0 * w as f32 / 1200.0,
        fy: 600.0 * w as f32 / 1200.0,
        cx: w as f32 / 2.0,
        cy: h as f32 / 2.0,
        rot_cw: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t_cw: [0.0; 3],
    };
    let p = (w * h) as usize;
    let grads = OutputGrads {
        color: vec![1.0 / p as f32; 3 * p],
        depth: vec![0.1 / p as f32; p],
        alpha: vec![0.0; p],
        normal: Vec::new(),
    };
    let opts = RenderOptions::default();
    println!("adapter: {}", ctx.adapter_name());
    let reps: usize = std::env::var("HISLAM_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    println!(
        "image {w}x{h}, after one warm-up run, median of {reps} (HISLAM_BENCH_REPS); \
         CPU = hislam_splat::cpu ({} threads), WGSL = gpu::Context on the adapter above",
        threads::par_available().threads
    );
    println!(
        "{:>9} {:>9} {:>11} {:>11} {:>11} {:>11} {:>8} {:>8} {:>10} {:>9} {:>16} {:>16}",
        "gaussians",
        "isects",
        "cpu fwd ms",
        "wgsl fwd",
        "cpu f+b ms",
        "wgsl f+b",
        "fwd x",
        "f+b x",
        "copy GB/s",
        "pairs/px",
        "cpu f+b GFLOP/s",
        "wgsl f+b GFLOP/s"
    );
    for &n in &counts {
        let g = scene(n);
        // Warm-up (pipeline caches, allocations).
        let f = match ctx.render(&g, &cam, &opts) {
            Ok(f) => f,
            Err(e) => {
                println!("{n:>9} forward failed: {e}");
                continue;
            }
        };
        let isects = f.n_intersections;
        if let Err(e) = ctx.backward(&f, &grads) {
            println!("{n:>9} {isects:>9} backward failed: {e}");
            continue;
        }
        let pairs = cpu::forward(&g, &cam, &opts)?.1.pairs_evaluated as f64;
        let flop_fb = pairs * (FLOP_PER_PAIR_FWD + FLOP_PER_PAIR_BWD);
        let (mut tf, mut tfb, mut cf, mut cfb) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..reps.max(1) {
            let t0 = Instant::now();
            let f = ctx.render(&g, &cam, &opts)?;
            tf.push(t0.elapsed().as_secs_f64() * 1e3);
            let t0 = Instant::now();
            let f2 = ctx.render(&g, &cam, &opts)?;
            let gr = ctx.backward(&f2, &grads)?;
            tfb.push(t0.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box((f.output.color.len(), gr.means.len()));

            let t0 = Instant::now();
            let (out, _) = cpu::forward(&g, &cam, &opts)?;
            cf.push(t0.elapsed().as_secs_f64() * 1e3);
            let t0 = Instant::now();
            let (_, state) = cpu::forward(&g, &cam, &opts)?;
            let cg = cpu::backward(&g, &cam, &opts, &state, &grads)?;
            cfb.push(t0.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box((out.color.len(), cg.means.len()));
        }
        let bytes = (n * 64 + p * 40) as u64;
        let copy_s = ctx.copy_bandwidth_probe(bytes)?;
        let (tf, tfb, cf, cfb) = (median(tf), median(tfb), median(cf), median(cfb));
        let (gc, gw) = (flop_fb / cfb / 1e6, flop_fb / tfb / 1e6);
        println!(
            "{:>9} {:>9} {:>11.1} {:>11.1} {:>11.1} {:>11.1} {:>8.2} {:>8.2} {:>10.2} {:>9.1} {:>8.2} ({:>4.1}%) {:>8.3} ({:>4.2}%)",
            n,
            isects,
            cf,
            tf,
            cfb,
            tfb,
            cf / tf,
            cfb / tfb,
            bytes as f64 / copy_s / 1e9,
            pairs / p as f64,
            gc,
            100.0 * gc * 1e9 / (peak_flops * cores as f64),
            gw,
            100.0 * gw * 1e9 / (peak_flops * cores as f64)
        );
    }
    Ok(())
}
