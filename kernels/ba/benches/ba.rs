//! One dense-BA call (2 Gauss–Newton iterations) on a frontend-sized window: 8 keyframes, ~20
//! edges, 43×80 coarse grid (TUM 344×640 / 8). Baseline in the same run: the linearisation alone
//! (one pass over all edge pixels computing residuals and Jacobians, the part that must scale
//! with the number of pixels), so the ratio shows what the Schur complement and solve add.
//!
//! cargo bench -p hislam-ba --bench ba

#![allow(clippy::needless_range_loop)]

use hislam_ba::{BaOptions, BaProblem, Edge, Intrinsics, ba_step, linearize};
use hislam_geom::{Se3, Vec3, Vec4, Vec6};
use std::hint::black_box;
use std::time::Instant;

fn lcg(state: &mut u64) -> f64 {
    // Deterministic, dependency-free noise in [0, 1).
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*state >> 11) as f64) / ((1u64 << 53) as f64)
}

fn problem() -> BaProblem {
    let (h, w, n) = (43usize, 80usize, 8usize);
    let k = Intrinsics::downscaled(517.3, 516.5, 318.6, 255.3 * 344.0 / 480.0, 8.0);
    let mut s = 42u64;
    let gt: Vec<Se3> = (0..n)
        .map(|i| {
            let c = Vec3::new(0.05 * i as f64, 0.02 * (i as f64).sin(), 0.01 * i as f64);
            let r = Se3::exp(&Vec6::new(
                0.0,
                0.0,
                0.0,
                0.03 * i as f64,
                -0.04 * i as f64,
                0.02,
            ));
            Se3::new(r.rot, -(r.rot * c))
        })
        .collect();
    let disps: Vec<Vec<f32>> = (0..n)
        .map(|_| {
            (0..h * w)
                .map(|_| (0.3 + 0.4 * lcg(&mut s)) as f32)
                .collect()
        })
        .collect();
    let mut edges = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let dist = (i as i64 - j as i64).abs();
            if i != j && (dist == 1 || (dist == 2 && i % 2 == 0) || (dist == 3 && i % 3 == 0)) {
                let mut target = Vec::with_capacity(h * w);
                let mut weight = Vec::with_capacity(h * w);
                let g = gt[j] * gt[i].inverse();
                for p in 0..h * w {
                    let (u, v) = ((p % w) as f64, (p / w) as f64);
                    let x = g.act_h(&Vec4::new(
                        (u - k.cx) / k.fx,
                        (v - k.cy) / k.fy,
                        1.0,
                        disps[i][p] as f64,
                    ));
                    target.push([
                        (k.fx * x.x / x.z + k.cx + 0.2 * (lcg(&mut s) - 0.5)) as f32,
                        (k.fy * x.y / x.z + k.cy + 0.2 * (lcg(&mut s) - 0.5)) as f32,
                    ]);
                    weight.push([lcg(&mut s) as f32, lcg(&mut s) as f32]);
                }
                edges.push(Edge {
                    i,
                    j,
                    target,
                    weight,
                });
            }
        }
    }
    let mut poses = gt;
    for (i, p) in poses.iter_mut().enumerate().skip(2) {
        *p = p.retract(&Vec6::new(
            0.01,
            -0.01,
            0.005,
            0.003 * i as f64,
            0.002,
            -0.002,
        ));
    }
    BaProblem {
        h,
        w,
        intrinsics: k,
        eta: vec![vec![1e-6; h * w]; n],
        poses,
        disps,
        edges,
        prior: Vec::new(),
    }
}

/// (median, minimum) in ms; the minimum is the more stable figure on a shared machine.
fn stats_ms(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

/// This thread's user+system CPU time in clock ticks (Linux `/proc`, usually 100 per second).
/// Under a loaded machine wall time is mostly waiting; CPU time is what the code costs.
fn cpu_ticks() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After the command name: state is field 3 of the file; utime and stime are fields 14 and 15.
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

fn cpu_ms_per_call(reps: usize, mut f: impl FnMut()) -> Option<f64> {
    let t0 = cpu_ticks()?;
    for _ in 0..reps {
        f();
    }
    let t1 = cpu_ticks()?;
    Some((t1 - t0) as f64 * 10.0 / reps as f64)
}

fn main() {
    let base = problem();
    let opts = BaOptions {
        t0: 2,
        ..Default::default()
    };
    println!(
        "dense BA bench: {} keyframes, {} edges, {}x{} grid, {} GN iterations per call, t0 = {}",
        base.poses.len(),
        base.edges.len(),
        base.h,
        base.w,
        opts.iterations,
        opts.t0
    );
    let reps = 30;
    let mut t_step = Vec::new();
    let mut t_lin = Vec::new();
    let mut last = None;
    for _ in 0..reps {
        let mut p = base.clone();
        let t = Instant::now();
        let s = ba_step(&mut p, &opts);
        t_step.push(t.elapsed().as_secs_f64() * 1e3);
        last = Some(s);
        let t = Instant::now();
        black_box(linearize(black_box(&base), 2, 8, 0.001, false).ok());
        t_lin.push(t.elapsed().as_secs_f64() * 1e3);
    }
    match last {
        Some(Ok(s)) => println!(
            "cost {:.4} -> {:.4}, valid edge-pixels {}, solve failures {}",
            s.initial_cost, s.final_cost, s.valid_pixels, s.solve_failures
        ),
        Some(Err(e)) => println!("BA failed: {e}"),
        None => {}
    }
    let (step, step_min) = stats_ms(t_step);
    let (lin, lin_min) = stats_ms(t_lin);
    println!(
        "ba_step (2 iterations)            median {step:8.3} ms, min {step_min:8.3} ms over {reps} runs"
    );
    println!(
        "baseline: one linearisation pass  median {lin:8.3} ms, min {lin_min:8.3} ms (ba_step = {:.2}x it)",
        step / lin
    );
    let cpu_reps = 60;
    let step_cpu = cpu_ms_per_call(cpu_reps, || {
        let mut p = base.clone();
        black_box(ba_step(&mut p, &opts).ok());
    });
    let lin_cpu = cpu_ms_per_call(cpu_reps, || {
        black_box(linearize(black_box(&base), 2, 8, 0.001, false).ok());
    });
    if let (Some(a), Some(b)) = (step_cpu, lin_cpu) {
        println!(
            "CPU time per call (/proc, 10 ms ticks, {cpu_reps} calls): ba_step {a:.1} ms, \
             linearisation baseline {b:.1} ms"
        );
    }
}
