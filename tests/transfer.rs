//! Tracking on video the tracker was not developed on (issue 12): forward driving in grey at 10 Hz
//! on a wide image (the two KITTI odometry snippets of `../shared/data`), with the default
//! `graphs/tracking.toml` (the default graph without the map), and a sequence without parallax. Sim3 ATE by `hislam eval ate`.

use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_hislam");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn data(name: &str) -> PathBuf {
    std::env::var("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root().join("../shared/data"))
        .join(name)
}

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hislam-transfer-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn run(input: &Path, out: &Path) -> serde_json::Value {
    let o = Command::new(BIN)
        .current_dir(root())
        .args(["run", "--graph", "graphs/tracking.toml", "--out"])
        .arg(out)
        .arg(input)
        .output()
        .expect("hislam runs");
    assert!(
        o.status.success(),
        "hislam run {}: {}",
        input.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    let s = std::fs::read_to_string(out.join("summary.json")).expect("summary.json");
    serde_json::from_str(&s).expect("summary is JSON")
}

fn warnings(summary: &serde_json::Value) -> Vec<String> {
    summary["deterministic"]["actors"]
        .as_array()
        .into_iter()
        .flatten()
        .flat_map(|a| a["warnings"].as_array().cloned().unwrap_or_default())
        .filter_map(|w| w.as_str().map(str::to_string))
        .collect()
}

fn poses(out: &Path) -> Vec<[f64; 8]> {
    std::fs::read_to_string(out.join("trajectory.tum"))
        .expect("trajectory.tum")
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| {
            let v: Vec<f64> = l
                .split_whitespace()
                .map(|x| x.parse().expect("number"))
                .collect();
            let mut a = [0.0; 8];
            a.copy_from_slice(&v[..8]);
            a
        })
        .collect()
}

/// Forward driving: every frame posed, Sim3 ATE at most 1 m on about 60 m of driving (before
/// issue 12: 5.6 and 3.9 m; the path folded over at the start and in the turn).
#[test]
fn kitti_snippets_are_tracked() {
    for name in ["kitti_snippet_1", "kitti_snippet_2"] {
        let input = data(name);
        if !input.is_dir() {
            panic!(
                "{}: missing (the tests read ../shared/data)",
                input.display()
            );
        }
        let out = scratch(name);
        run(&input, &out);
        assert_eq!(poses(&out).len(), 51, "{name}: frames posed");
        let o = Command::new(BIN)
            .args(["eval", "ate", "--json", "--gt"])
            .arg(out.join("groundtruth.tum"))
            .arg("--est")
            .arg(out.join("trajectory.tum"))
            .output()
            .expect("eval runs");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let ev: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON");
        let rmse = ev["rmse"].as_f64().expect("rmse");
        assert!(rmse <= 1.0, "{name}: Sim3 ATE {rmse} m");
        let _ = std::fs::remove_dir_all(&out);
    }
}

/// A camera that never moves (30 copies of one KITTI frame in an image folder): the run ends
/// normally, says that it had no parallax, and poses every frame where it is (no made-up path).
#[test]
fn no_parallax_is_reported_not_invented() {
    let dir = scratch("static");
    let img = dir.join("images");
    std::fs::create_dir_all(&img).expect("images dir");
    let src = data("kitti_snippet_1").join("image_0/000010.png");
    for k in 0..30 {
        std::fs::copy(&src, img.join(format!("{k:02}.png"))).expect("copy frame");
    }
    std::fs::write(dir.join("calib.txt"), "707.09 707.09 601.89 183.11\n").expect("calib");
    let out = dir.join("out");
    let summary = run(&dir, &out);
    let w = warnings(&summary);
    assert!(
        w.iter().any(|w| w.contains("too little parallax")),
        "no parallax warning in {w:?}"
    );
    let p = poses(&out);
    assert_eq!(p.len(), 30);
    for q in &p {
        let moved = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        assert!(moved < 1e-6, "a static camera moved by {moved}: {q:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
