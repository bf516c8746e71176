//! The Gaussian map in the SLAM graph (issue 11): `hislam run` with the default `graph.toml` on
//! the first 90 frames of TUM fr1/rpy, its map schedule shortened (quarter resolution, fewer
//! iterations) to keep the test short. Checks what every run must give: `map.ply` in the INRIA
//! layout, renders of every 5th frame, every keyframe and the last frame with a JSON of their
//! metrics, a map that the mapping iterations really trained (against the same run with no
//! iterations), bit-identical outputs across runs and executors, and `replay --verify`.

use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_hislam");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tum() -> PathBuf {
    std::env::var("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root().join("../shared/data"))
        .join("tum_fr1_rpy")
}

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hislam-map-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// `graph.toml` with the source cut to 90 frames and `map.update`'s params extended by `extra`
/// (later keys win: the map's params table is rewritten).
fn graph(extra: &str) -> String {
    let base = std::fs::read_to_string(root().join("graph.toml")).unwrap();
    let g = base.replace(
        "type = \"source.dataset\"\nparams = { depth = true, depth_optional = true }\n",
        "type = \"source.dataset\"\nparams = { depth = true, depth_optional = true, max_frames = 90 }\n",
    );
    let head = "type = \"map.update\"\nparams = { ";
    let start = g.find(head).expect("graph.toml has map.update params") + head.len();
    let end = start + g[start..].find(" }").unwrap();
    let mut kv: Vec<(String, String)> = g[start..end]
        .split(", ")
        .chain(extra.split(", ").filter(|s| !s.is_empty()))
        .map(|s| {
            let (k, v) = s.split_once(" = ").unwrap();
            (k.to_string(), v.to_string())
        })
        .collect();
    let mut seen = std::collections::BTreeSet::new();
    kv.reverse();
    kv.retain(|(k, _)| seen.insert(k.clone()));
    kv.reverse();
    let params: Vec<String> = kv.iter().map(|(k, v)| format!("{k} = {v}")).collect();
    format!("{}{}{}", &g[..start], params.join(", "), &g[end..])
}

const FAST: &str = "downscale = 4.0, init_iters = 60, refine_iters = 60";

fn run(dir: &Path, name: &str, graph_text: &str, args: &[&str]) -> String {
    std::fs::write(dir.join(format!("{name}.toml")), graph_text).unwrap();
    let o = Command::new(BIN)
        .current_dir(dir)
        .args([
            "run",
            "--graph",
            &format!("{name}.toml"),
            "--out",
            name,
            "--quiet",
        ])
        .args(args)
        .arg(tum())
        .output()
        .expect("hislam runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{name}: {text}");
    assert!(!text.contains("panicked"), "{name}: {text}");
    text
}

fn renders(dir: &Path) -> serde_json::Value {
    let s = std::fs::read_to_string(dir.join("renders/renders.json")).expect("renders.json");
    serde_json::from_str(&s).unwrap()
}

#[test]
fn every_run_writes_a_trained_map_its_renders_and_replays_bit_identically() {
    let d = scratch("run");
    let g = graph(FAST);
    run(&d, "a", &g, &["--record", "a.mcap"]);
    let out = d.join("a");

    // map.ply: the INRIA layout, readable, non-trivial, finite.
    let ply = std::fs::read(out.join("map.ply")).expect("map.ply");
    let text_head = String::from_utf8_lossy(&ply[..ply.len().min(600)]).to_string();
    for prop in [
        "f_dc_0",
        "opacity",
        "scale_0",
        "rot_0",
        "format binary_little_endian",
    ] {
        assert!(
            text_head.contains(prop),
            "map.ply header lacks {prop}: {text_head}"
        );
    }
    let g_map = hislam_splat::ply::decode_ply(&ply).expect("map.ply decodes");
    assert!(g_map.len() > 500, "{} Gaussians", g_map.len());
    assert!(g_map.means.iter().flatten().all(|v| v.is_finite()));

    // Renders: every 5th frame, every keyframe, the last frame; PNG + 16-bit depth each.
    let r = renders(&out);
    let frames = r["frames"].as_array().unwrap();
    let ids: Vec<u64> = frames
        .iter()
        .map(|f| f["frame"].as_u64().unwrap())
        .collect();
    for k in (0..90).step_by(5).chain([89]) {
        assert!(ids.contains(&k), "frame {k} not rendered: {ids:?}");
    }
    let keyframes = frames.iter().filter(|f| f["keyframe"] == true).count();
    assert!(keyframes >= 5, "{keyframes} keyframes rendered");
    for k in &ids {
        assert!(out.join(format!("renders/{k:06}.png")).exists());
        let depth = image::open(out.join(format!("renders/{k:06}_depth.png"))).unwrap();
        assert!(
            matches!(depth, image::DynamicImage::ImageLuma16(_)),
            "16-bit depth"
        );
    }
    assert_eq!(r["depth_scale"], 6553.5);
    assert_eq!(r["width"], 80);
    let trained = r["keyframes_mean_psnr"].as_f64().unwrap();

    // map_metrics.json: the summary figures, depth L1 in metres (TUM has depth and ground
    // truth), the map's wall times (added by the binary).
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("map_metrics.json")).unwrap())
            .unwrap();
    assert_eq!(m["frames_evaluated"].as_u64().unwrap() as usize, ids.len());
    assert_eq!(m["keyframes"].as_u64().unwrap() as usize, keyframes);
    assert_eq!(m["gaussians"].as_u64().unwrap() as usize, g_map.len());
    assert_eq!(m["psnr"], r["mean_psnr"]);
    assert_eq!(m["psnr_reference"], r["mean_psnr_reference"]);
    let dl1 = m["depth_l1_m"]
        .as_f64()
        .expect("depth_l1_m with sensor depth");
    // (fr1/rpy is nearly pure rotation: the trajectory's Sim3 scale, and so this figure, is
    // poorly determined on 90 frames; the computation itself is unit-tested in the sink.)
    assert!(dl1.is_finite() && dl1 > 0.0, "depth L1 {dl1} m");
    assert!(m["metres_per_unit"].as_f64().unwrap() > 0.0);
    assert!(m["end_of_stream_s"].as_f64().unwrap() > 0.0);
    assert!(m["online_s"].as_f64().is_some());

    // points.ply and mesh.ply: coloured binary PLYs in the frame of trajectory.tum; mesh.json
    // says the units (metres here: TUM has ground truth) and the counts.
    let vertices = |f: &str| -> (usize, usize) {
        let b = std::fs::read(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        let end = b
            .windows(11)
            .position(|w| w == b"end_header\n")
            .expect("PLY header")
            + 11;
        let head = String::from_utf8_lossy(&b[..end]).to_string();
        assert!(head.contains("format binary_little_endian 1.0") && head.contains("uchar red"));
        let count = |el: &str| {
            head.lines()
                .find_map(|l| l.strip_prefix(&format!("element {el} ")))
                .map_or(0, |n| n.parse::<usize>().unwrap())
        };
        let (v, fc) = (count("vertex"), count("face"));
        assert_eq!(b.len() - end, 15 * v + 13 * fc, "{f}: body size");
        (v, fc)
    };
    let (pts, _) = vertices("points.ply");
    assert!(pts > 500, "{pts} points");
    let (mv, mf) = vertices("mesh.ply");
    let mj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("mesh.json")).unwrap()).unwrap();
    assert_eq!(mj["param_units"], "metres");
    assert_eq!(mj["vertices"].as_u64().unwrap() as usize, mv);
    assert_eq!(mj["faces"].as_u64().unwrap() as usize, mf);
    assert_eq!(mj["frames_fused"].as_u64().unwrap() as usize, ids.len());
    assert!(mv > 1000 && mf > mv, "{mv} vertices, {mf} faces");

    // The same run without any mapping or refinement iteration: the seeded map only.
    run(
        &d,
        "seed",
        &graph(&format!(
            "{FAST}, iters = 0, init_iters = 0, refine_iters = 0"
        )),
        &[],
    );
    let seeded = renders(&d.join("seed"))["keyframes_mean_psnr"]
        .as_f64()
        .unwrap();
    assert!(
        trained > seeded + 2.0,
        "training did not improve the keyframe renders: {seeded:.2} -> {trained:.2} dB"
    );

    // Bit-identical: again with the threaded executor, and with the deterministic one.
    run(&d, "b", &g, &[]);
    run(&d, "c", &g, &["--executor", "deterministic"]);
    for f in [
        "map.ply",
        "trajectory.tum",
        "renders/renders.json",
        "points.ply",
        "mesh.ply",
        "mesh.json",
    ] {
        let a = std::fs::read(out.join(f)).unwrap();
        assert_eq!(
            a,
            std::fs::read(d.join("b").join(f)).unwrap(),
            "{f} differs between runs"
        );
        assert_eq!(
            a,
            std::fs::read(d.join("c").join(f)).unwrap(),
            "{f} differs by executor"
        );
    }

    // Every actor, the map's included, reproduces its outputs from the recording.
    let o = Command::new(BIN)
        .current_dir(&d)
        .args(["replay", "--verify", "a.mcap"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && text.contains("0 divergences"),
        "{text}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn the_tracking_graph_is_the_default_graph_without_the_map() {
    // Every actor of graphs/tracking.toml appears in graph.toml with the same params.
    let full = std::fs::read_to_string(root().join("graph.toml")).unwrap();
    let track = std::fs::read_to_string(root().join("graphs/tracking.toml")).unwrap();
    let actors = |s: &str| -> Vec<String> {
        s.split("[[actor]]")
            .skip(1)
            .map(|b| {
                b.lines()
                    .filter(|l| {
                        l.starts_with("id =")
                            || l.starts_with("type =")
                            || l.starts_with("params =")
                    })
                    .collect::<Vec<_>>()
                    .join("\n")
            })
            .collect()
    };
    // The full graph's source also reads sensor depth (for the evaluation sink only), and its
    // frontend inserts post-keyframes, which serve the map (docs/tracking.md, "Post-keyframe
    // insertion"): the tracking graph, and with it the tracking benchmarks, leaves them off.
    let full = full.replacen("params = { depth = true, depth_optional = true }\n", "", 1);
    let post = ", post_keyframes = \"end\", post_covis = 0.05 }";
    assert_eq!(full.matches(post).count(), 1);
    let full = full.replacen(post, " }", 1);
    let (f, t) = (actors(&full), actors(&track));
    for a in &t {
        assert!(
            f.contains(a),
            "graphs/tracking.toml actor not in graph.toml as is:\n{a}"
        );
    }
    assert!(f.len() > t.len());
    assert!(full.contains("type = \"map.update\"") && !track.contains("map.update"));
}
