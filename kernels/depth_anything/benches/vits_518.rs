//! Time per frame of Depth Anything V2 ViT-S at input size 518 on the CPU, with RANDOM weights
//! (the arithmetic of the real model, not its predictions):
//!
//!     cargo bench -p hislam-depth-anything --bench vits_518 [-- RUNS]
//!
//! Prints, per input, the median and min wall time of RUNS (default 3) runs after one warm-up:
//! a 518x518 image (518x518 network input) and a 640x480 image (686x518 network input, what
//! `prior.depth_anything_v2` runs on 4:3 keyframes), preprocessing included. Threads: candle's
//! default (all cores).

use std::time::Instant;

use hislam_depth_anything::random::random_weights;
use hislam_depth_anything::{Config, DepthAnythingV2, Encoder, input_size_for};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let runs: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(3)
        .max(1);
    let cfg = Config::of(Encoder::Vits);
    let t = Instant::now();
    let model = DepthAnythingV2::new(&cfg, &random_weights(&cfg, 0)?)?;
    println!(
        "ViT-S, random weights: built in {:.2} s; {} threads",
        t.elapsed().as_secs_f64(),
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    );
    for (w, h) in [(518usize, 518usize), (640, 480)] {
        let rgb: Vec<u8> = (0..3 * w * h).map(|i| (i * 37 % 251) as u8).collect();
        let (iw, ih) = input_size_for(w, h, 518);
        let _ = model.infer(&rgb, w, h, 518)?;
        let mut times: Vec<f64> = (0..runs)
            .map(|_| {
                let t = Instant::now();
                let r = model.infer(&rgb, w, h, 518);
                r.map(|_| t.elapsed().as_secs_f64())
            })
            .collect::<Result<_, _>>()?;
        times.sort_by(f64::total_cmp);
        println!(
            "image {w}x{h} -> input {iw}x{ih}: median {:.2} s, min {:.2} s per frame ({runs} runs)",
            times[times.len() / 2],
            times[0]
        );
    }
    Ok(())
}
