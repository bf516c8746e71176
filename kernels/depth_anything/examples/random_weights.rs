//! Writes RANDOM Depth Anything V2 weights (original key layout, safetensors) for plumbing
//! tests and benchmarks: a random network predicts nothing.
//!
//!     cargo run --release -p hislam-depth-anything --example random_weights -- OUT.safetensors [vits|vitb|vitl] [SEED]

use hislam_depth_anything::random::random_weights;
use hislam_depth_anything::{Config, Encoder};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(out) = args.first() else {
        return Err("usage: random_weights OUT.safetensors [vits|vitb|vitl] [SEED]".into());
    };
    let enc = args.get(1).map(String::as_str).unwrap_or("vits");
    let encoder = Encoder::parse(enc).ok_or(format!("unknown encoder `{enc}`"))?;
    let seed: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let cfg = Config::of(encoder);
    let w = random_weights(&cfg, seed)?;
    hislam_depth_anything::candle_core::safetensors::save(&w, out)?;
    println!(
        "{out}: {} tensors, encoder {enc}, seed {seed} (random weights)",
        w.len()
    );
    Ok(())
}
