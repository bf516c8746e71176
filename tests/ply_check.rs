//! `map.ply` against an independent INRIA-convention renderer: `hislam fit-map --views` on the
//! Replica excerpt, then `tools/ply_check.py` (gswarp, a port of INRIA's
//! diff-gaussian-rasterization, from PyPI) renders the PLY at the same poses and intrinsics.
//!
//! Needs a Python with the pinned packages: `python3 tools/ply_check.py --setup VENV`, then
//! `HISLAM_PLY_CHECK_PYTHON=VENV/bin/python` (`.ci/run` does both). Without it the test says
//! that it was skipped; with `HISLAM_TEST_PLY_CHECK=1` a missing Python is a failure.

use std::path::{Path, PathBuf};
use std::process::Command;

fn replica() -> PathBuf {
    let d = std::env::var_os("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
        .join("replica_room0_20");
    assert!(
        d.join("traj.txt").is_file(),
        "Replica data missing at {} (set HISLAM_DATA to the shared data folder)",
        d.display()
    );
    d
}

fn python() -> Option<PathBuf> {
    let py = std::env::var_os("HISLAM_PLY_CHECK_PYTHON").map(PathBuf::from);
    let required = std::env::var("HISLAM_TEST_PLY_CHECK").as_deref() == Ok("1");
    match py {
        Some(p) if p.is_file() => Some(p),
        _ if required => panic!(
            "HISLAM_TEST_PLY_CHECK=1 but HISLAM_PLY_CHECK_PYTHON is not a Python with the \
             packages of tools/ply_check.py --setup"
        ),
        _ => {
            eprintln!(
                "skipped: the PLY check needs HISLAM_PLY_CHECK_PYTHON (run `python3 \
                 tools/ply_check.py --setup VENV` and point it at VENV/bin/python)"
            );
            None
        }
    }
}

/// Mean PSNRs `(independent vs hislam, independent vs target, hislam vs target)` of a fit with
/// dilation `dil` (px²): 4 frames at 1/8 size (150x85), 120 steps.
fn check(py: &Path, dil: &str) -> (f64, f64, f64) {
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("ply_check_{dil}"));
    let _ = std::fs::remove_dir_all(&out);
    let data = replica();
    let r = Command::new(env!("CARGO_BIN_EXE_hislam"))
        .args([
            "fit-map", "--poses", "gt", "--scale", "0.125", "--frames", "4",
        ])
        .args([
            "--iters",
            "120",
            "--init-downsample=1",
            "--quiet",
            "--views",
        ])
        .args(["--dilation", dil, "--out"])
        .arg(&out)
        .arg(&data)
        .output()
        .unwrap();
    assert!(
        r.status.success(),
        "fit-map failed: {}",
        String::from_utf8_lossy(&r.stderr)
    );
    let json = out.join("check.json");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/ply_check.py");
    let r = Command::new(py)
        .arg(&script)
        .arg(out.join("views"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(
        r.status.success(),
        "ply_check.py failed: {}\n{}",
        stdout,
        String::from_utf8_lossy(&r.stderr)
    );
    eprintln!("dilation {dil} px²:\n{stdout}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let m = |k: &str| v["mean"][k].as_f64().unwrap();
    (m("gswarp_vs_hislam"), m("gswarp_vs_gt"), m("hislam_vs_gt"))
}

#[test]
fn map_ply_renders_the_same_in_an_inria_renderer() {
    let Some(py) = python() else { return };
    // Trained with INRIA's 0.3 px² dilation (the default): the independent renderer
    // reproduces hislam's renders (66 dB on the 300x170 views of docs/benchmarks.md) and so
    // scores what hislam scores against the images.
    let (vs_hislam, vs_gt, hislam_gt) = check(&py, "0.3");
    assert!(vs_hislam >= 45.0, "independent vs hislam {vs_hislam:.2} dB");
    assert!(
        (vs_gt - hislam_gt).abs() <= 1.0,
        "independent {vs_gt:.2} dB vs hislam {hislam_gt:.2} dB against the images"
    );
    // Without it (the HI-SLAM2 reference rasterizer) the renders differ: the check sees it.
    let (vs_hislam0, _, _) = check(&py, "0");
    assert!(
        vs_hislam0 < vs_hislam - 10.0,
        "without dilation {vs_hislam0:.2} dB, with {vs_hislam:.2} dB"
    );
}
