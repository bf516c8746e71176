//! End-to-end test of `hislam bench tracking`: the same code path as the full benchmark (graph run
//! in-process, trajectory from the sink, Sim3 ATE by `hislam_geom`, repeatability check), on the
//! bundled 150-frame sample recording. No timing assertions.

use std::path::PathBuf;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_hislam");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hislam-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn bench_tracking_reports_ate_and_repeatability_on_the_sample() {
    let dir = scratch("bench-tracking");
    let json = dir.join("bench.json");
    let o = Command::new(BIN)
        .args([
            "bench", "tracking", "--runs", "2", "--dso", "none", "--input",
        ])
        .arg(root().join("recordings/tum_fr1_rpy_150.mcap"))
        .arg("--json")
        .arg(&json)
        .arg("--scratch")
        .arg(dir.join("runs"))
        .current_dir(root())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("Sim3 ATE"), "{out}");
    assert!(out.contains("bit-identical: yes"), "{out}");
    // An .mcap input is no dataset folder dso.sh could read: DSO is skipped with its reason.
    assert!(out.contains("DSO: skipped ("), "{out}");

    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let inp = &v["inputs"][0];
    assert_eq!(inp["bit_identical"], true);
    let runs = inp["hislam"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    for r in runs {
        assert_eq!(r["frames"], 150, "{r}");
        assert_eq!(r["posed"], 150, "{r}");
        assert_eq!(r["lost"], 0, "{r}");
        let rmse = r["ate"]["rmse_m"].as_f64().unwrap();
        // The sample's documented figure is 0.023 m (docs/benchmarks.md); 0.05 m is issue 3's bar.
        assert!(rmse > 0.0 && rmse < 0.05, "ATE {rmse} m");
        assert!(r["ate"]["pairs"].as_u64().unwrap() >= 140, "{r}");
        let actors: Vec<&str> = r["actor_s"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["id"].as_str().unwrap())
            .collect();
        assert!(actors.contains(&"frontend"), "{actors:?}");
    }
    // The ATE printed is the one `hislam eval ate` gives on the run's files.
    let e = Command::new(BIN)
        .args(["eval", "ate", "--json", "--gt"])
        .arg(dir.join("runs/tum_fr1_rpy_150-run1/groundtruth.tum"))
        .arg("--est")
        .arg(dir.join("runs/tum_fr1_rpy_150-run1/trajectory.tum"))
        .output()
        .unwrap();
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let ev: serde_json::Value = serde_json::from_slice(&e.stdout).unwrap();
    assert_eq!(ev["rmse"], runs[0]["ate"]["rmse_m"]);
    // A reader that goes away (`hislam eval ate ... | head -1`) is no error and no panic.
    let mut child = Command::new(BIN)
        .args(["eval", "ate", "--gt"])
        .arg(dir.join("runs/tum_fr1_rpy_150-run1/groundtruth.tum"))
        .arg("--est")
        .arg(dir.join("runs/tum_fr1_rpy_150-run1/trajectory.tum"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && !err.contains("panicked"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_tracking_skips_missing_data_and_rejects_a_missing_input() {
    let dir = scratch("bench-tracking-missing");
    let o = Command::new(BIN)
        .args(["bench", "tracking", "--dso", "none", "--data"])
        .arg(dir.join("nothing-here"))
        .current_dir(root())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}");
    assert!(out.contains("== tum_fr1_rpy: skipped"), "{out}");
    assert!(out.contains("== replica_room0_20: skipped"), "{out}");

    let o = Command::new(BIN)
        .args(["bench", "tracking", "--dso", "none", "--input"])
        .arg(dir.join("missing.mcap"))
        .current_dir(root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("missing.mcap: not found"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
