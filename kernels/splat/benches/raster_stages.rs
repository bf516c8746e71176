//! `cargo bench -p hislam-splat --bench raster_stages -- [N ...]`: wall time of every stage of the
//! CPU forward and backward passes (the scene of `benches/raster.rs`, 616x344), on one thread and
//! on `threads::par_available()` threads, plus a hash of all outputs and gradients (FNV-1a over the f32
//! bits) that must not depend on the thread count. `HISLAM_BENCH_REPS` repetitions (default 3,
//! median per stage).
#[path = "../tests/common/threads.rs"]
mod threads;

use std::hint::black_box;
use std::time::Instant;

use hislam_splat::cpu::backward::{backward_all, pixel_grads};
use hislam_splat::cpu::forward::{bin_tiles_with, project_all, rasterize_all};
use hislam_splat::cpu::{
    ForwardState, Par, backward_with, forward_with, normals_from_depth, tile_grid,
};
use hislam_splat::synthetic::{bench_camera, random_output_grads, random_scene};
use hislam_splat::{GaussianGrads, RenderOptions, RenderOutput};

/// On-CPU time of the calling thread in seconds (`/proc/thread-self/schedstat`, Linux), so the
/// single-thread figures hold on a loaded machine; NaN where unavailable.
fn thread_cpu() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns * 1e-9)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn fnv(h: &mut u64, v: &[f32]) {
    for x in v {
        for b in x.to_bits().to_le_bytes() {
            *h = (*h ^ b as u64).wrapping_mul(0x100_0000_01b3);
        }
    }
}

/// FNV-1a of every output image and gradient array.
pub fn hash(out: &RenderOutput, g: &GaussianGrads) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for v in [&out.color, &out.depth, &out.alpha, &out.normal] {
        fnv(&mut h, v);
    }
    let f3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    fnv(&mut h, &f3(&g.means));
    fnv(
        &mut h,
        &g.rotations.iter().flatten().copied().collect::<Vec<f32>>(),
    );
    fnv(&mut h, &f3(&g.log_scales));
    fnv(&mut h, &g.opacity_logits);
    fnv(&mut h, &f3(&g.colors));
    fnv(&mut h, &g.mean2d_norm);
    fnv(&mut h, &g.pose);
    h
}

fn main() {
    let reps: usize = std::env::var("HISLAM_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let ns: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let ns = if ns.is_empty() { vec![200_000] } else { ns };
    let cam = bench_camera();
    let opts = RenderOptions::default();
    let n_pix = (cam.width * cam.height) as usize;
    let grads = random_output_grads(n_pix, 1);
    let (tx, ty) = tile_grid(cam.width, cam.height);
    let stages = [
        "project",
        "bin",
        "raster",
        "normals",
        "fwd total",
        "pixel grads",
        "bwd tiles",
        "bwd total",
        "fwd+bwd",
        "fwd+bwd on-CPU (calling thread)",
    ];
    for n in ns {
        let g = random_scene(n, 7, &cam);
        for par in [Par::SERIAL, threads::par_available()] {
            let mut t = vec![Vec::new(); stages.len()];
            let mut hashes = Vec::new();
            let mut pairs = 0u64;
            for _ in 0..reps {
                let c = Instant::now();
                let projected = project_all(&g, &cam, &opts, par);
                t[0].push(c.elapsed().as_secs_f64());
                let c = Instant::now();
                let (list, tile_ranges) = bin_tiles_with(&projected, tx, ty, par);
                t[1].push(c.elapsed().as_secs_f64());
                let mut st = ForwardState {
                    width: cam.width,
                    height: cam.height,
                    projected,
                    list,
                    tile_ranges,
                    final_t: vec![1.0; n_pix],
                    n_contrib: vec![0; n_pix],
                    ..ForwardState::default()
                };
                let mut out = RenderOutput {
                    width: cam.width,
                    height: cam.height,
                    color: vec![0.0; 3 * n_pix],
                    depth: vec![0.0; n_pix],
                    alpha: vec![0.0; n_pix],
                    normal: Vec::new(),
                };
                let c = Instant::now();
                black_box(rasterize_all(&mut st, &mut out, &cam, &opts, par));
                t[2].push(c.elapsed().as_secs_f64());
                let c = Instant::now();
                black_box(normals_from_depth(&out.depth, &cam));
                t[3].push(c.elapsed().as_secs_f64());
                let cpu0 = thread_cpu();
                let c = Instant::now();
                let (out, st) = forward_with(&g, &cam, &opts, par).expect("forward");
                let f = c.elapsed().as_secs_f64();
                let cpu_f = thread_cpu() - cpu0;
                t[4].push(f);
                let c = Instant::now();
                let pg = pixel_grads(&cam, &st, &grads);
                t[5].push(c.elapsed().as_secs_f64());
                let c = Instant::now();
                black_box(backward_all(&st, &cam, &opts, &pg, par));
                t[6].push(c.elapsed().as_secs_f64());
                let cpu1 = thread_cpu();
                let c = Instant::now();
                let gr = backward_with(&g, &cam, &opts, &st, &grads, par).expect("backward");
                let b = c.elapsed().as_secs_f64();
                t[7].push(b);
                t[8].push(f + b);
                t[9].push(cpu_f + thread_cpu() - cpu1);
                hashes.push(hash(&out, &gr));
                pairs = st.pairs_evaluated;
            }
            let cells: Vec<String> = t
                .into_iter()
                .map(|v| format!("{:.1}", median(v) * 1e3))
                .collect();
            println!(
                "n {n} threads {}: {} ms; pairs/px {:.1}; hash {:016x}{}",
                par.threads,
                stages
                    .iter()
                    .zip(&cells)
                    .map(|(s, c)| format!("{s} {c}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                pairs as f64 / n_pix as f64,
                hashes[0],
                if hashes.iter().all(|h| *h == hashes[0]) {
                    ""
                } else {
                    " (DIFFERS between reps)"
                }
            );
        }
    }
}
