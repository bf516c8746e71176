//! `cargo bench -p hislam-flow --bench flow`: our classical flow against OpenCV DIS on the shared TUM
//! fr1/rpy and Replica room0 data, end-point error against ground-truth flow from GT depth + poses,
//! and time per pair, in one run. DIS runs through `bench/dis_flow.py` (python3 +
//! opencv-python-headless); env `HISLAM_DIS_PRESET` (default `medium`), `HISLAM_PYTHON` (default
//! `python3`).

#[path = "../tests/common/data.rs"]
mod data;

use data::{Pair, Replica, Tum, epe};
use hislam_flow::{
    FlowParams, Pyramid, SourceTemplates, flow_between, flow_between_strided, flow_update,
    flow_update_with, identity_coords,
};
use std::process::Command;
use std::time::Instant;

/// Runs per measurement; times are the mean thread CPU time per run (the kernel's CPU clock of a
/// thread advances in scheduler ticks, so single runs would be quantised).
const REPEAT: usize = 8;

struct Row {
    dataset: &'static str,
    gap: usize,
    n_valid: usize,
    ours: f64,
    ours_conf: f64,
    frac_conf: f64,
    dis: Option<f64>,
    dis_on_conf: Option<f64>,
    ours_ms: f64,
    pyr_ms: f64,
    dis_ms: Option<f64>,
    edge_init: f64,
    edge_after: f64,
    edge_conf: f64,
    edge_ms: f64,
    mag: f64,
    mag2: f64,
    gt_mag: f64,
    mf2_ms: f64,
    ref_init: f64,
    ref_after: f64,
    ref_conf: f64,
    ref_ms: f64,
    edge_cached_ms: f64,
    tpl_ms: f64,
}

/// CPU time of this thread in ms (`/proc/thread-self/schedstat`, Linux): robust to other jobs on a
/// shared machine, unlike wall time. Falls back to wall time elsewhere.
fn thread_ms(wall0: Instant) -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| {
            s.split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or_else(|| wall0.elapsed().as_secs_f64() * 1e3, |ns| ns * 1e-6)
}

fn best_of<T>(mut f: impl FnMut() -> T) -> (T, f64) {
    let mut out = None;
    let w0 = Instant::now();
    let t0 = thread_ms(w0);
    for _ in 0..REPEAT {
        out = Some(f());
    }
    (
        out.expect("REPEAT > 0"),
        (thread_ms(w0) - t0) / REPEAT as f64,
    )
}

/// Deterministic uniform noise in [-a, a] (LCG; no RNG dependency needed for a benchmark).
fn noise(state: &mut u64, a: f32) -> f32 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * a
}

/// DIS flow per pair (coarse px) and its time (ms).
type DisOut = Vec<(Vec<[f32; 2]>, f64)>;

fn run_dis(pairs: &[Pair]) -> Result<DisOut, String> {
    let dir = std::env::temp_dir().join(format!("hislam-flow-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let mut jobs = String::new();
    for (k, p) in pairs.iter().enumerate() {
        jobs.push_str(&format!(
            "{}\t{}\t{}\t{}\t{}\n",
            p.path_a.display(),
            p.path_b.display(),
            p.a.width,
            p.a.height,
            dir.join(format!("{k}.f32")).display()
        ));
    }
    let jf = dir.join("jobs.tsv");
    std::fs::write(&jf, jobs).map_err(|e| e.to_string())?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/bench/dis_flow.py");
    let py = std::env::var("HISLAM_PYTHON").unwrap_or_else(|_| "python3".into());
    let preset = std::env::var("HISLAM_DIS_PRESET").unwrap_or_else(|_| "medium".into());
    let out = Command::new(&py)
        .arg(script)
        .arg(&jf)
        .arg(&preset)
        .arg(REPEAT.to_string())
        .output()
        .map_err(|e| format!("cannot run {py}: {e}"))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    if stdout.contains("NO_OPENCV") {
        return Err(
            "OpenCV for Python is not installed: pip install opencv-python-headless".into(),
        );
    }
    if !out.status.success() {
        return Err(format!(
            "dis_flow.py failed: {stdout} {}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    if let Some(l) = stdout.lines().next() {
        println!(
            "baseline: {l}, cv2.setNumThreads(1); times are mean thread CPU time over {REPEAT} runs"
        );
    }
    let mut res = Vec::new();
    for (k, p) in pairs.iter().enumerate() {
        let ms: f64 = stdout
            .lines()
            .find_map(|l| {
                let v: Vec<&str> = l.split_whitespace().collect();
                (v.len() == 3 && v[0] == "ms" && v[1] == k.to_string())
                    .then(|| v[2].parse().ok())?
            })
            .ok_or(format!("no timing for pair {k}"))?;
        let bytes = std::fs::read(dir.join(format!("{k}.f32"))).map_err(|e| e.to_string())?;
        let n = p.gt.flow.len();
        if bytes.len() != n * 8 {
            return Err(format!(
                "pair {k}: DIS output has {} bytes, need {}",
                bytes.len(),
                n * 8
            ));
        }
        let f: Vec<[f32; 2]> = bytes
            .chunks_exact(8)
            .map(|c| {
                [
                    f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                    f32::from_le_bytes([c[4], c[5], c[6], c[7]]),
                ]
            })
            .collect();
        res.push((f, ms));
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(res)
}

/// `HISLAM_FLOW_SET="search_radius=0,lk_iters0=5"` overrides parameters (for tuning).
fn apply_overrides(p: &mut FlowParams) {
    let Ok(spec) = std::env::var("HISLAM_FLOW_SET") else {
        return;
    };
    for kv in spec.split(',').filter(|s| !s.is_empty()) {
        let (k, v) = kv
            .split_once('=')
            .unwrap_or_else(|| panic!("bad override {kv}"));
        let f: f32 = v.parse().unwrap_or_else(|_| panic!("bad value in {kv}"));
        match k {
            "search_level" => p.search_level = f as usize,
            "search_radius" => p.search_radius = f as i32,
            "search_patch_radius" => p.search_patch_radius = f as usize,
            "search_margin" => p.search_margin = f,
            "retry_radius" => p.retry_radius = f as i32,
            "retry_below" => p.retry_below = f,
            "lk_top_level" => p.lk_top_level = f as usize,
            "r0" | "r1" | "r2" | "r3" => {
                p.patch_radius[k[1..].parse::<usize>().unwrap_or(0)] = f as usize
            }
            "it0" | "it1" | "it2" | "it3" => {
                p.lk_iters[k[2..].parse::<usize>().unwrap_or(0)] = f as usize
            }
            "lk_eps" => p.lk_eps = f,
            "zncc_lo" => p.zncc_lo = f,
            "zncc_span" => p.zncc_span = f,
            "fb_sigma" => p.fb_sigma = f,
            "fb_iters" => p.fb_iters = f as usize,
            "tex_tau" => p.tex_tau = f,
            _ => panic!("unknown parameter {k}"),
        }
    }
}

fn main() {
    let t_load = Instant::now();
    let tum = Tum::new();
    let rep = Replica::new();
    let mut pairs = Vec::new();
    for start in [0, 60, 120, 200, 300, 400, 500, 600, 700] {
        for gap in [1, 2, 4] {
            if start + gap < tum.len() {
                pairs.push(tum.pair(start, gap));
            }
        }
    }
    for start in [0, 6, 12] {
        for gap in [1, 2, 4] {
            pairs.push(rep.pair(start, gap));
        }
    }
    println!(
        "loaded {} pairs (GT flow from GT depth + poses) in {:.1} s",
        pairs.len(),
        t_load.elapsed().as_secs_f64()
    );
    // Global-shift search radius of the motion filter, coarse px.
    let global: i32 = std::env::var("HISLAM_FLOW_GLOBAL")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    if let Ok(only) = std::env::var("HISLAM_FLOW_ONLY") {
        pairs.retain(|p| only.split(',').any(|o| p.name == o));
    }
    if std::env::var_os("HISLAM_FLOW_QUICK").is_some() {
        let mut i = 0;
        pairs.retain(|_| {
            i += 1;
            i % 4 == 1
        });
    }
    let dis = run_dis(&pairs);
    if let Err(e) = &dis {
        println!("DIS baseline skipped: {e}");
    }
    let mut mf = FlowParams::motion_filter();
    let mut ep = FlowParams::default();
    apply_overrides(&mut mf);
    apply_overrides(&mut ep);
    println!("motion-filter params: {mf:?}, global shift radius {global} coarse px");
    let mut rows = Vec::new();
    for (k, p) in pairs.iter().enumerate() {
        let ((pa, pb), pyr_ms) = best_of(|| {
            (
                Pyramid::new(&p.a).expect("pyramid"),
                Pyramid::new(&p.b).expect("pyramid"),
            )
        });
        let (m, ours_ms) = best_of(|| flow_between(&pa, &pb, global, &mf).expect("flow"));
        let (m2, mf2_ms) =
            best_of(|| flow_between_strided(&pa, &pb, global, &mf, 2).expect("flow"));
        if std::env::var_os("HISLAM_FLOW_DEBUG").is_some() {
            let (mut gx, mut gy, mut n) = (0.0f64, 0.0f64, 0.0f64);
            let (mut ox, mut oy) = (0.0f64, 0.0f64);
            for ((g, v), f) in p.gt.flow.iter().zip(&p.gt.valid).zip(&m.flow) {
                if *v {
                    gx += f64::from(g[0]);
                    gy += f64::from(g[1]);
                    ox += f64::from(f[0]);
                    oy += f64::from(f[1]);
                    n += 1.0;
                }
            }
            println!(
                "{}: global shift {:?}, mean GT flow ({:.2}, {:.2}), mean ours ({:.2}, {:.2})",
                p.name,
                m.global_shift,
                gx / n,
                gy / n,
                ox / n,
                oy / n
            );
        }
        let conf: Vec<bool> = m.weight.iter().map(|w| 0.5 * (w[0] + w[1]) > 0.5).collect();
        let e_all = epe(&m.flow, &p.gt, None);
        let e_conf = epe(&m.flow, &p.gt, Some(&conf));
        let (dis_all, dis_conf, dis_ms) = match &dis {
            Ok(d) => (
                Some(epe(&d[k].0, &p.gt, None).all),
                Some(epe(&d[k].0, &p.gt, Some(&conf)).all),
                Some(d[k].1),
            ),
            Err(_) => (None, None, None),
        };
        // Edge mode: a BA-like prediction = GT + uniform noise of +-1.5 coarse px, one call.
        let (h, w) = (p.a.height / 8, p.a.width / 8);
        let c0 = identity_coords(h, w);
        let mut st = 0x9e3779b97f4a7c15u64 ^ k as u64;
        let c1: Vec<[f32; 2]> = c0
            .iter()
            .zip(&p.gt.flow)
            .map(|(c, g)| {
                [
                    c[0] + g[0] + noise(&mut st, 1.5),
                    c[1] + g[1] + noise(&mut st, 1.5),
                ]
            })
            .collect();
        let (r, edge_ms) = best_of(|| flow_update(&pa, &pb, &c1, &ep).expect("flow_update"));
        // The same edge with the source templates built once per keyframe (the frontend's path):
        // must be bit-identical to `flow_update`.
        let (tpls, tpl_ms) = best_of(|| SourceTemplates::new(&pa, &ep).expect("templates"));
        let (rc, edge_cached_ms) =
            best_of(|| flow_update_with(&pa, &tpls, &pb, &c1, &ep).expect("flow_update_with"));
        assert!(
            rc == r,
            "{}: cached templates changed the edge result",
            p.name
        );
        let f_init: Vec<[f32; 2]> = c1
            .iter()
            .zip(&c0)
            .map(|(a, c)| [a[0] - c[0], a[1] - c[1]])
            .collect();
        let f_after: Vec<[f32; 2]> = r
            .target
            .iter()
            .zip(&c0)
            .map(|(a, c)| [a[0] - c[0], a[1] - c[1]])
            .collect();
        // Refine mode: a nearly converged prediction (GT + U(-0.3, 0.3)), FlowParams::refine().
        let c1r: Vec<[f32; 2]> = c0
            .iter()
            .zip(&p.gt.flow)
            .map(|(c, g)| {
                [
                    c[0] + g[0] + noise(&mut st, 0.3),
                    c[1] + g[1] + noise(&mut st, 0.3),
                ]
            })
            .collect();
        let rp = FlowParams::refine();
        let (rr, refine_ms) = best_of(|| flow_update(&pa, &pb, &c1r, &rp).expect("flow_update"));
        let fr_init: Vec<[f32; 2]> = c1r
            .iter()
            .zip(&c0)
            .map(|(a, c)| [a[0] - c[0], a[1] - c[1]])
            .collect();
        let fr_after: Vec<[f32; 2]> = rr
            .target
            .iter()
            .zip(&c0)
            .map(|(a, c)| [a[0] - c[0], a[1] - c[1]])
            .collect();
        let rconf: Vec<bool> = rr
            .weight
            .iter()
            .map(|w| 0.5 * (w[0] + w[1]) > 0.5)
            .collect();
        let econf: Vec<bool> = r.weight.iter().map(|w| 0.5 * (w[0] + w[1]) > 0.5).collect();
        let nconf = conf
            .iter()
            .zip(&p.gt.valid)
            .filter(|(c, v)| **c && **v)
            .count();
        rows.push(Row {
            dataset: p.dataset,
            gap: p.gap,
            n_valid: e_all.n,
            ours: e_all.all,
            ours_conf: e_conf.all,
            frac_conf: nconf as f64 / e_all.n.max(1) as f64,
            dis: dis_all,
            dis_on_conf: dis_conf,
            ours_ms,
            pyr_ms,
            dis_ms,
            edge_init: epe(&f_init, &p.gt, None).all,
            edge_after: epe(&f_after, &p.gt, None).all,
            edge_conf: epe(&f_after, &p.gt, Some(&econf)).all,
            edge_ms,
            mag: f64::from(m.mean_magnitude),
            mag2: f64::from(m2.mean_magnitude),
            gt_mag: {
                let v: Vec<f64> =
                    p.gt.flow
                        .iter()
                        .zip(&p.gt.valid)
                        .filter(|(_, v)| **v)
                        .map(|(f, _)| f64::from((f[0] * f[0] + f[1] * f[1]).sqrt()))
                        .collect();
                v.iter().sum::<f64>() / v.len().max(1) as f64
            },
            mf2_ms,
            ref_init: epe(&fr_init, &p.gt, None).all,
            ref_after: epe(&fr_after, &p.gt, None).all,
            ref_conf: epe(&fr_after, &p.gt, Some(&rconf)).all,
            ref_ms: refine_ms,
            edge_cached_ms,
            tpl_ms,
        });
        let last = &rows[rows.len() - 1];
        println!(
            "{:<14} valid {:4} med ours {:5.3} DIS {:>5}  ours EPE {:6.3} (w>0.5: {:6.3}, {:4.1}% of px)  DIS {:>6} (on our w>0.5 px {:>6})  ours {:5.2} ms + pyr {:5.2} ms, DIS {:>6} ms | edge: {:5.3} -> {:5.3} (w>0.5 {:5.3}) {:4.2} ms",
            p.name,
            last.n_valid,
            e_all.median,
            fmt(dis.as_ref().ok().map(|d| epe(&d[k].0, &p.gt, None).median)),
            last.ours,
            last.ours_conf,
            100.0 * last.frac_conf,
            fmt(last.dis),
            fmt(last.dis_on_conf),
            last.ours_ms,
            last.pyr_ms,
            fmt(last.dis_ms),
            last.edge_init,
            last.edge_after,
            last.edge_conf,
            last.edge_ms
        );
    }
    let nr = rows.len().max(1) as f64;
    println!(
        "\nedge update, mean over {} pairs: flow_update {:.2} ms (baseline, same run) vs flow_update_with {:.2} ms + {:.2} ms for SourceTemplates::new once per source keyframe (results bit-identical)",
        rows.len(),
        rows.iter().map(|r| r.edge_ms).sum::<f64>() / nr,
        rows.iter().map(|r| r.edge_cached_ms).sum::<f64>() / nr,
        rows.iter().map(|r| r.tpl_ms).sum::<f64>() / nr,
    );
    println!(
        "\nrefine mode (FlowParams::refine(), prediction GT + U(-0.3, 0.3) coarse px): EPE before -> after (w>0.5), ms per edge"
    );
    for ds in ["tum", "replica"] {
        for gap in [1, 2, 4] {
            let g: Vec<&Row> = rows
                .iter()
                .filter(|r| r.dataset == ds && r.gap == gap)
                .collect();
            if g.is_empty() {
                continue;
            }
            let n = g.len() as f64;
            println!(
                "{ds:<8} gap {gap}: {:6.3} -> {:6.3} ({:6.3})  {:5.2} ms",
                g.iter().map(|r| r.ref_init).sum::<f64>() / n,
                g.iter().map(|r| r.ref_after).sum::<f64>() / n,
                g.iter().map(|r| r.ref_conf).sum::<f64>() / n,
                g.iter().map(|r| r.ref_ms).sum::<f64>() / n,
            );
        }
    }
    println!(
        "\nmotion filter: mean |flow| (coarse px), ours dense / ours stride 2 / GT, and stride-2 time"
    );
    for ds in ["tum", "replica"] {
        for gap in [1, 2, 4] {
            let g: Vec<&Row> = rows
                .iter()
                .filter(|r| r.dataset == ds && r.gap == gap)
                .collect();
            if g.is_empty() {
                continue;
            }
            let n = g.len() as f64;
            println!(
                "{ds:<8} gap {gap}: {:6.3} / {:6.3} / {:6.3}   stride-2 {:5.2} ms (+ pyramids)",
                g.iter().map(|r| r.mag).sum::<f64>() / n,
                g.iter().map(|r| r.mag2).sum::<f64>() / n,
                g.iter().map(|r| r.gt_mag).sum::<f64>() / n,
                g.iter().map(|r| r.mf2_ms).sum::<f64>() / n,
            );
        }
    }
    println!(
        "\nsummary (EPE in coarse px = 8 full-res px of the tracking resolution; mean over pairs)"
    );
    println!(
        "{:<8} {:>3} {:>6} | {:>8} {:>9} {:>6} | {:>8} {:>9} | {:>8} {:>8} {:>8} | {:>9} {:>9} {:>9} {:>8}",
        "data",
        "gap",
        "pairs",
        "ours",
        "ours w>.5",
        "frac",
        "DIS",
        "DIS w>.5",
        "ours ms",
        "pyr ms",
        "DIS ms",
        "edge init",
        "edge out",
        "edge w>.5",
        "edge ms"
    );
    for ds in ["tum", "replica"] {
        for gap in [1, 2, 4] {
            let g: Vec<&Row> = rows
                .iter()
                .filter(|r| r.dataset == ds && r.gap == gap)
                .collect();
            if g.is_empty() {
                continue;
            }
            let mean =
                |f: &dyn Fn(&Row) -> f64| g.iter().map(|r| f(r)).sum::<f64>() / g.len() as f64;
            let mean_o = |f: &dyn Fn(&Row) -> Option<f64>| {
                g.iter()
                    .map(|r| f(r))
                    .sum::<Option<f64>>()
                    .map(|s| s / g.len() as f64)
            };
            println!(
                "{:<8} {:>3} {:>6} | {:>8.3} {:>9.3} {:>5.1}% | {:>8} {:>9} | {:>8.2} {:>8.2} {:>8} | {:>9.3} {:>9.3} {:>9.3} {:>8.2}",
                ds,
                gap,
                g.len(),
                mean(&|r| r.ours),
                mean(&|r| r.ours_conf),
                100.0 * mean(&|r| r.frac_conf),
                fmt(mean_o(&|r| r.dis)),
                fmt(mean_o(&|r| r.dis_on_conf)),
                mean(&|r| r.ours_ms),
                mean(&|r| r.pyr_ms),
                fmt(mean_o(&|r| r.dis_ms)),
                mean(&|r| r.edge_init),
                mean(&|r| r.edge_after),
                mean(&|r| r.edge_conf),
                mean(&|r| r.edge_ms),
            );
        }
    }
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |x| format!("{x:.3}"))
}
