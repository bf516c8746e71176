//! Benchmark of the WGSL rasterizer: forward and forward+backward at 616x344 (W x H) with 50k,
//! 200k and 1M random Gaussians, on whatever adapter wgpu picks (lavapipe on a CPU machine).
//!
//! `cargo bench -p hislam-splat --features gpu --bench raster_gpu [-- 50000 200000]`
//!
//! Baselines measured in the same run on the same scenes: the CPU reference kernel
//! (`cpu::forward`, `cpu::backward`, single-threaded), and a device-side buffer copy of the
//! Gaussian parameters and the image-sized outputs (the memory-bandwidth floor of a pass over
//! the same data), reported as bytes per second. Columns `fwd x` / `f+b x` are CPU time over
//! WGSL time (> 1: the WGSL kernel is faster).

use std::time::Instant;

use hislam_splat::gpu::Context;
use hislam_splat::{Gaussians, OutputGrads, RenderCamera, RenderOptions, cpu};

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
         CPU = hislam_splat::cpu (single thread), WGSL = gpu::Context on the adapter above"
    );
    println!(
        "{:>9} {:>9} {:>11} {:>11} {:>11} {:>11} {:>8} {:>8} {:>10}",
        "gaussians",
        "isects",
        "cpu fwd ms",
        "wgsl fwd",
        "cpu f+b ms",
        "wgsl f+b",
        "fwd x",
        "f+b x",
        "copy GB/s"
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
        println!(
            "{:>9} {:>9} {:>11.1} {:>11.1} {:>11.1} {:>11.1} {:>8.2} {:>8.2} {:>10.2}",
            n,
            isects,
            cf,
            tf,
            cfb,
            tfb,
            cf / tf,
            cfb / tfb,
            bytes as f64 / copy_s / 1e9
        );
    }
    Ok(())
}
