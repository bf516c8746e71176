//! The depth prior in another process: `examples/prior_external.toml` runs the tracking graph
//! with `prior.external` served by `examples/prior_external.py` (numpy and iceoryx2's Python
//! bindings, nothing from hislam) on the bundled sample recording.
//!
//! Runs when `python3 -c "import iceoryx2, numpy"` works; with `HISLAM_TEST_PYTHON=1` (`.ci/run`
//! sets it when `pip install iceoryx2==0.10.0 numpy` works) a missing Python or package is a
//! failure instead of a skip.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_hislam");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Whether the Python side can run (see the module doc).
fn python_ready() -> bool {
    let have = Command::new("python3")
        .args(["-c", "import iceoryx2, numpy"])
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !have {
        assert!(
            std::env::var("HISLAM_TEST_PYTHON").as_deref() != Ok("1"),
            "HISLAM_TEST_PYTHON=1 but `python3 -c 'import iceoryx2, numpy'` fails: \
             pip install numpy iceoryx2==0.10.0"
        );
        eprintln!("skipped: python3 with numpy and the iceoryx2 bindings is not installed");
    }
    have
}

/// A fresh scratch directory for one test.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hislam-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// `hislam run` of the external-prior graph on the sample, in `dir`, with `extra` arguments and
/// environment variables.
fn run(dir: &Path, extra: &[&str], env: &[(&str, &str)]) -> Output {
    let graph = root().join("examples/prior_external.toml");
    let sample = root().join("recordings/tum_fr1_rpy_150.mcap");
    let mut c = Command::new(BIN);
    c.arg("run")
        .arg("--graph")
        .arg(&graph)
        .args(extra)
        .arg("--quiet")
        .arg(&sample)
        .current_dir(dir)
        .env_remove("PRIOR_EXTERNAL_EXIT_AFTER");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("start hislam")
}

fn text(o: &Output) -> String {
    format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The frontend's summary warning `depth priors (...): N keyframes with a usable prior, M
/// without`, as (N, M).
fn prior_counts(summary: &Path) -> (u64, u64) {
    let s = std::fs::read_to_string(summary).expect("summary.json");
    let v: serde_json::Value = serde_json::from_str(&s).expect("summary json");
    let actors = v["deterministic"]["actors"].as_array().expect("actors");
    let frontend = actors
        .iter()
        .find(|a| a["id"] == "frontend")
        .expect("frontend");
    let w = frontend["warnings"]
        .as_array()
        .expect("warnings")
        .iter()
        .filter_map(|w| w.as_str())
        .find(|w| w.contains("keyframes with a usable prior"))
        .unwrap_or_else(|| panic!("no prior summary warning: {frontend}"));
    let nums: Vec<u64> = w
        .split(|c: char| !c.is_ascii_digit())
        .filter_map(|t| t.parse().ok())
        .collect();
    // "depth priors (Grid2x2): 59 keyframes with a usable prior, 0 without": the 2 of Grid2x2
    // and the 2 of 2x2 come first.
    assert!(
        w.contains("(Grid2x2)"),
        "relative prior not aligned by JDSA: {w}"
    );
    (nums[nums.len() - 2], nums[nums.len() - 1])
}

/// Two runs: every keyframe gets a usable prior from the Python process (aligned by JDSA, the
/// demo is a relative inverse depth), the trajectories are byte-identical, and the recorded run
/// verifies, the prior included (`replay --verify` starts the script again).
#[test]
fn external_prior_runs_the_sample_deterministically() {
    if !python_ready() {
        return;
    }
    let d = scratch("prior-ext");
    let a = run(&d, &["--out", "a", "--record", "a.mcap"], &[]);
    assert!(a.status.success(), "{}", text(&a));
    let b = run(&d, &["--out", "b"], &[]);
    assert!(b.status.success(), "{}", text(&b));
    let (used, without) = prior_counts(&d.join("a/summary.json"));
    assert!(
        used >= 20 && without == 0,
        "{used} with a prior, {without} without"
    );
    let ta = std::fs::read(d.join("a/trajectory.tum")).expect("trajectory a");
    let tb = std::fs::read(d.join("b/trajectory.tum")).expect("trajectory b");
    assert_eq!(String::from_utf8_lossy(&ta).lines().count(), 150);
    assert!(ta == tb, "two runs with the external prior differ");
    let v = Command::new(BIN)
        .args(["replay", "--verify", "a.mcap", "--out", "v"])
        .current_dir(&d)
        .output()
        .expect("replay");
    let out = text(&v);
    assert!(v.status.success(), "{out}");
    assert!(out.contains("0 divergences"), "{out}");
    assert!(
        !out.contains("skipped prior"),
        "the prior was not verified: {out}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// The prior process dies after 4 replies (the script's test hook): the run stops with an error
/// naming the actor and its process, the recording made so far is readable and verifies.
#[test]
fn killed_external_prior_stops_the_run_readably() {
    if !python_ready() {
        return;
    }
    let d = scratch("prior-ext-kill");
    let o = run(
        &d,
        &["--out", "o", "--record", "r.mcap"],
        &[("PRIOR_EXTERNAL_EXIT_AFTER", "4")],
    );
    let out = text(&o);
    assert!(!o.status.success(), "the run did not fail: {out}");
    assert!(!out.contains("panicked"), "{out}");
    assert!(
        out.contains("actor `prior`")
            && out.contains("host process `prior` died")
            && out.contains("exited with status 3"),
        "{out}"
    );
    let rec = hislam_runtime::record::read(&d.join("r.mcap")).expect("recording readable");
    assert_eq!(rec.topics["prior.replies"].len(), 4);
    assert!(rec.topics["frontend.prior_requests"].len() >= 5);
    let v = Command::new(BIN)
        .args(["replay", "--verify", "r.mcap", "--out", "v"])
        .current_dir(&d)
        .output()
        .expect("replay");
    let vout = text(&v);
    assert!(v.status.success(), "{vout}");
    assert!(vout.contains("0 divergences"), "{vout}");
    let _ = std::fs::remove_dir_all(&d);
}
