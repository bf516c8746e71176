//! `cargo run --release -p hislam-flow --example edge_speed`: thread CPU time of the frontend's
//! edge update (`flow_update_edge`, default shortcuts) on TUM fr1/rpy pairs with a BA-like
//! prediction (ground-truth flow + uniform noise of +-1.5 coarse px), and an FNV hash of every
//! output bit, so that a kernel change can be checked for speed and bit-identity in one run.
//! Env `HISLAM_EDGE_REPEAT` (default 20): calls per pair; the fastest call counts (the least
//! disturbed by other jobs on a shared machine).

#[path = "../tests/common/data.rs"]
mod data;

use data::Tum;
use hislam_flow::{EdgeShortcuts, FlowParams, Pyramid, SourceTemplates, flow_update_edge};

/// CPU time of this thread, ms (`/proc/thread-self/schedstat`).
fn thread_ms() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns * 1e-6)
}

fn main() {
    let tum = Tum::new();
    let repeat: usize = std::env::var("HISLAM_EDGE_REPEAT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let p = FlowParams::default();
    let sc = EdgeShortcuts::default();
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    let mut total = 0.0;
    for (k, start) in [0usize, 120, 300, 500, 700].into_iter().enumerate() {
        let pair = tum.pair(start, 2);
        let (pa, pb) = (
            Pyramid::new(&pair.a).expect("pyramid"),
            Pyramid::new(&pair.b).expect("pyramid"),
        );
        let tpls = SourceTemplates::new(&pa, &p).expect("templates");
        let (h, w) = (pair.a.height / 8, pair.a.width / 8);
        let mut st = 0x9e37_79b9_7f4a_7c15u64 ^ k as u64;
        let mut noise = || {
            st = st
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((st >> 40) as f32 / 16_777_216.0 * 2.0 - 1.0) * 1.5
        };
        let c1: Vec<[f32; 2]> = (0..h * w)
            .map(|i| {
                let g = pair.gt.flow[i];
                let (u, v) = ((i % w) as f32, (i / w) as f32);
                let g = if g[0].is_finite() { g } else { [0.0, 0.0] };
                [u + g[0] + noise(), v + g[1] + noise()]
            })
            .collect();
        let mut r = None;
        let mut ms = f64::INFINITY;
        for _ in 0..repeat {
            let t0 = thread_ms();
            r = Some(
                flow_update_edge(&pa, &tpls, &pb, &c1, Some(&c1), None, &p, &sc).expect("edge"),
            );
            ms = ms.min(thread_ms() - t0);
        }
        total += ms;
        let r = r.expect("repeat > 0");
        for (t, wt) in r.target.iter().zip(&r.weight) {
            for b in [t[0], t[1], wt[0], wt[1]] {
                hash = (hash ^ u64::from(b.to_bits())).wrapping_mul(0x100_0000_01b3);
            }
        }
        println!("tum {start}+2 ({w}x{h} coarse): {ms:.2} ms per edge call (fastest of {repeat})");
    }
    println!("total {total:.2} ms, output hash {hash:016x}");
}
