//! `mesh.ply` against Open3D's TSDF fusion (`VoxelBlockGrid`, the reference's, spec 12.2) of
//! the same rendered depth and colour, intrinsics, poses and parameters: `hislam run` on the 20
//! Replica frames, then `tools/mesh_check.py`.
//!
//! Needs a Python with open3d: `python3 tools/mesh_check.py --setup VENV`, then
//! `HISLAM_MESH_CHECK_PYTHON=VENV/bin/python` (`.ci/run` does both). Without it the test says
//! that it was skipped; with `HISLAM_TEST_MESH_CHECK=1` a missing Python is a failure.

use std::path::{Path, PathBuf};
use std::process::Command;

fn python() -> Option<PathBuf> {
    let py = std::env::var_os("HISLAM_MESH_CHECK_PYTHON").map(PathBuf::from);
    let required = std::env::var("HISLAM_TEST_MESH_CHECK").as_deref() == Ok("1");
    match py {
        Some(p) if p.is_file() => Some(p),
        _ if required => panic!(
            "HISLAM_TEST_MESH_CHECK=1 but HISLAM_MESH_CHECK_PYTHON is not a Python with the \
             packages of tools/mesh_check.py --setup"
        ),
        _ => {
            eprintln!(
                "skipped: the mesh check needs HISLAM_MESH_CHECK_PYTHON (run `python3 \
                 tools/mesh_check.py --setup VENV` and point it at VENV/bin/python)"
            );
            None
        }
    }
}

#[test]
fn mesh_ply_lies_on_open3d_s_tsdf_mesh_of_the_same_renders() {
    let Some(py) = python() else { return };
    let data = std::env::var_os("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
        .join("replica_room0_20");
    assert!(data.is_dir(), "Replica data missing at {}", data.display());
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("mesh_check");
    let _ = std::fs::remove_dir_all(&out);
    let r = Command::new(env!("CARGO_BIN_EXE_hislam"))
        .args(["run", "--quiet", "--out"])
        .arg(&out)
        .arg(&data)
        .output()
        .unwrap();
    assert!(
        r.status.success(),
        "hislam run failed: {}",
        String::from_utf8_lossy(&r.stderr)
    );
    let json = out.join("check.json");
    let r = Command::new(py)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/mesh_check.py"))
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(
        r.status.success(),
        "mesh_check.py failed: {stdout}\n{}",
        String::from_utf8_lossy(&r.stderr)
    );
    eprintln!("{stdout}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let x = &v["voxel_block_grid"];
    let f = |k: &str| x[k].as_f64().unwrap();
    // Each mesh's vertices lie within half a voxel of the other's surface, on average (0.33 and
    // 0.30 voxel measured, docs/benchmarks.md).
    for k in [
        "hislam_to_open3d_mean_voxels",
        "open3d_to_hislam_mean_voxels",
    ] {
        assert!(f(k) <= 0.5, "{k} = {:.3}", f(k));
    }
    // The same surfaces: vertex counts within 10 %.
    let (ours, theirs) = (
        v["hislam_vertices"].as_f64().unwrap(),
        x["vertices"].as_f64().unwrap(),
    );
    assert!(
        (ours / theirs - 1.0).abs() < 0.1,
        "{ours} vs {theirs} vertices"
    );
    let _ = std::fs::remove_dir_all(&out);
}
