//! End-to-end tests of `hislam fit-map` on the shared Replica room0 excerpt.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn data_dir() -> PathBuf {
    std::env::var_os("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

fn replica() -> PathBuf {
    let d = data_dir().join("replica_room0_20");
    assert!(
        d.join("traj.txt").is_file(),
        "Replica data missing at {} (set HISLAM_DATA to the shared data folder)",
        d.display()
    );
    d
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("fit_map_{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn hislam(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hislam"))
        .args(args)
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// 4 frames at 1/8 resolution (150x85), 120 steps.
const SMALL: [&str; 8] = [
    "--scale",
    "0.125",
    "--frames",
    "4",
    "--iters",
    "120",
    "--quiet",
    "--init-downsample=1",
];

#[test]
fn fits_replica_and_writes_map_and_metrics() {
    let out = tmp("ok");
    let o = out.to_str().unwrap();
    let data = replica();
    let mut args = vec!["fit-map", "--poses", "gt", "--out", o];
    args.extend(SMALL);
    args.push(data.to_str().unwrap());
    let r = hislam(&args);
    assert!(r.status.success(), "fit-map failed: {}", stderr(&r));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    println!("{m:#}");
    let psnr = m["psnr"].as_f64().unwrap();
    // Measured 28.37 dB (4 seeding frames, bilinear downscale); the kernel test reaches 30 dB
    // with 2 seeding frames and box downscale. 27 dB is far above the untrained render.
    assert!(psnr >= 27.0, "PSNR {psnr} dB < 27");
    let ssim = m["ssim"].as_f64().unwrap();
    assert!(ssim > 0.8 && ssim <= 1.0, "SSIM {ssim}");
    let d = m["depth_l1_m"].as_f64().unwrap();
    // Measured 3.03 cm at this CI size (150x85: depth edges dominate after downscaling). The
    // issue's 1 cm target is met by the full run in docs/fit-map.md (20 frames, 300x170, 500
    // steps: 0.81 cm); this bar only catches a depth path that stopped working.
    assert!(d <= 0.04, "depth L1 {d} m > 4 cm");
    assert_eq!(m["iterations"].as_u64(), Some(120));
    assert!(m["seconds"].as_f64().unwrap() > 0.0);
    assert_eq!(m["settings"]["width"].as_u64(), Some(150));
    assert_eq!(m["settings"]["height"].as_u64(), Some(85));
    assert_eq!(
        m["settings"]["frames"],
        serde_json::json!([0, 5, 10, 15]),
        "--frames 4 spreads over the 20 frames"
    );
    let g = hislam_splat::ply::decode_ply(&std::fs::read(out.join("map.ply")).unwrap()).unwrap();
    assert_eq!(g.len() as u64, m["gaussians"].as_u64().unwrap());
    assert!(g.len() > 1000);
    assert!(g.means.iter().flatten().all(|v| v.is_finite()));
}

#[test]
fn tum_trajectory_poses_match_gt_poses() {
    // A TUM trajectory written from traj.txt (Replica frames are stamped index / 30 s) must
    // give the same map as --poses gt, bit for bit.
    let data = replica();
    let traj = std::fs::read_to_string(data.join("traj.txt")).unwrap();
    let mut tum = String::new();
    for (i, l) in traj.lines().filter(|l| !l.trim().is_empty()).enumerate() {
        let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
        let r = [[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]];
        // Rotation matrix to quaternion (xyzw), trace method with the largest-diagonal branch.
        let tr = r[0][0] + r[1][1] + r[2][2];
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            [
                (r[2][1] - r[1][2]) / s,
                (r[0][2] - r[2][0]) / s,
                (r[1][0] - r[0][1]) / s,
                0.25 * s,
            ]
        } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
            let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
            [
                0.25 * s,
                (r[0][1] + r[1][0]) / s,
                (r[0][2] + r[2][0]) / s,
                (r[2][1] - r[1][2]) / s,
            ]
        } else if r[1][1] > r[2][2] {
            let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
            [
                (r[0][1] + r[1][0]) / s,
                0.25 * s,
                (r[1][2] + r[2][1]) / s,
                (r[0][2] - r[2][0]) / s,
            ]
        } else {
            let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
            [
                (r[0][2] + r[2][0]) / s,
                (r[1][2] + r[2][1]) / s,
                0.25 * s,
                (r[1][0] - r[0][1]) / s,
            ]
        };
        tum.push_str(&format!(
            "{:.9} {} {} {} {} {} {} {}\n",
            i as f64 / 30.0,
            v[3],
            v[7],
            v[11],
            q[0],
            q[1],
            q[2],
            q[3]
        ));
    }
    let out = tmp("tum");
    let tf = out.join("traj.tum");
    std::fs::write(&tf, tum).unwrap();
    let run = |poses: &str, dir: &Path| {
        let mut args = vec![
            "fit-map",
            "--poses",
            poses,
            "--out",
            dir.to_str().unwrap(),
            "--iters",
            "5",
        ];
        args.extend(&SMALL[..4]);
        args.extend(&SMALL[6..]);
        args.push(data.to_str().unwrap());
        let r = hislam(&args);
        assert!(
            r.status.success(),
            "fit-map --poses {poses}: {}",
            stderr(&r)
        );
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap();
        m["psnr"].as_f64().unwrap()
    };
    let a = run(tf.to_str().unwrap(), &out.join("a"));
    let b = run("gt", &out.join("b"));
    // Quaternion round trip changes poses by ~1e-16: the PSNR agrees to far below 0.01 dB.
    assert!((a - b).abs() < 1e-3, "TUM poses {a} dB vs GT poses {b} dB");
}

#[test]
fn bad_input_gives_clear_errors() {
    let data = replica();
    let d = data.to_str().unwrap();
    let out = tmp("err");
    let o = out.to_str().unwrap();
    let check = |args: &[&str], want: &str| {
        let r = hislam(args);
        let e = stderr(&r);
        assert!(!r.status.success(), "{args:?} must fail");
        assert!(e.contains(want), "{args:?}: expected `{want}` in: {e}");
    };
    check(
        &["fit-map", "--poses", "gt", "--out", o, "/nonexistent/ds"],
        "/nonexistent/ds",
    );
    check(
        &["fit-map", "--poses", "gt", "--iters", "0", "--out", o, d],
        "--iters must be at least 1",
    );
    check(
        &["fit-map", "--poses", "gt", "--iters", "x", "--out", o, d],
        "--iters",
    );
    if !cfg!(feature = "gpu") {
        check(
            &[
                "fit-map",
                "--poses",
                "gt",
                "--backend",
                "gpu",
                "--out",
                o,
                d,
            ],
            "not available in this build",
        );
    }
    // A trajectory whose stamps are far from the frames'.
    let tf = out.join("far.tum");
    std::fs::write(&tf, "1000.0 0 0 0 0 0 0 1\n1001.0 0 0 0 0 0 0 1\n").unwrap();
    check(
        &["fit-map", "--poses", tf.to_str().unwrap(), "--out", o, d],
        "only 0 of 20 frames have a trajectory pose",
    );
    // A dataset without ground truth: an image folder with calib.txt.
    let folder = out.join("folder");
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::copy(
        data.join("results/frame000000.jpg"),
        folder.join("000000.jpg"),
    )
    .unwrap();
    std::fs::write(folder.join("calib.txt"), "600 600 599.5 339.5\n").unwrap();
    check(
        &[
            "fit-map",
            "--poses",
            "gt",
            "--depth",
            "none",
            "--out",
            o,
            folder.to_str().unwrap(),
        ],
        "has no ground-truth poses",
    );
}

/// `--backend gpu` (WGSL forward + backward on the first wgpu adapter, lavapipe in CI) against
/// `--backend cpu` on the same small fit: 3 frames at 1/16 resolution (75x43), 40 steps. The
/// metrics must track the CPU run closely (the two rasterizers agree to f32 rounding per step;
/// see kernels/splat/tests/gpu_vs_cpu.rs) and a second GPU run must give the same map and
/// metrics bit for bit. No adapter -> fails with a clear message unless `HISLAM_SKIP_GPU=1`.
#[cfg(feature = "gpu")]
#[test]
fn gpu_backend_tracks_cpu_and_is_deterministic() {
    if std::env::var("HISLAM_SKIP_GPU").is_ok_and(|v| v == "1") {
        eprintln!("skipping the GPU fit-map test (HISLAM_SKIP_GPU=1)");
        return;
    }
    let data = replica();
    let run = |name: &str, backend: &str| -> (serde_json::Value, Vec<u8>) {
        let out = tmp(name);
        let o = out.to_str().unwrap();
        let args = [
            "fit-map",
            "--poses",
            "gt",
            "--backend",
            backend,
            "--scale",
            "0.0625",
            "--frames",
            "3",
            "--iters",
            "40",
            "--quiet",
            "--init-downsample=1",
            "--out",
            o,
            data.to_str().unwrap(),
        ];
        let r = hislam(&args);
        assert!(
            r.status.success(),
            "fit-map --backend {backend} failed (no Vulkan driver? install mesa-vulkan-drivers \
             or set HISLAM_SKIP_GPU=1): {}",
            stderr(&r)
        );
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
        (m, std::fs::read(out.join("map.ply")).unwrap())
    };
    let (mc, _) = run("cpu_small", "cpu");
    let (mg, ply_g) = run("gpu_small", "gpu");
    let (mg2, ply_g2) = run("gpu_small_again", "gpu");
    println!("cpu: {mc:#}\ngpu: {mg:#}");
    assert_eq!(mg["settings"]["backend"], "gpu");
    assert!(
        mg["settings"]["adapter"].is_string(),
        "adapter name recorded"
    );
    let f = |m: &serde_json::Value, k: &str| m[k].as_f64().unwrap();
    let (pc, pg) = (f(&mc, "psnr"), f(&mg, "psnr"));
    let (dc, dg) = (f(&mc, "depth_l1_m"), f(&mg, "depth_l1_m"));
    let (sc, sg) = (f(&mc, "ssim"), f(&mg, "ssim"));
    // The fit must have done something (not two equally broken runs).
    assert!(pc >= 20.0, "CPU PSNR {pc} dB");
    assert!((pg - pc).abs() <= 0.05, "PSNR gpu {pg} vs cpu {pc} dB");
    assert!((sg - sc).abs() <= 1e-3, "SSIM gpu {sg} vs cpu {sc}");
    assert!(
        (dg - dc).abs() <= 0.02 * dc,
        "depth L1 gpu {dg} vs cpu {dc} m"
    );
    assert_eq!(mg["gaussians"], mc["gaussians"]);
    // Deterministic: same map and metrics bit for bit (wall time aside).
    assert!(ply_g == ply_g2, "two GPU runs wrote different maps");
    for k in ["psnr", "ssim", "depth_l1_m", "iterations", "gaussians"] {
        assert_eq!(mg[k], mg2[k], "{k} differs between two GPU runs");
    }
}

/// `hislam bench splat` on a small fitted map: one row per scene and kernel with positive times
/// and pair counts, the map's Gaussian count in the header; bad map directories give errors
/// that name the file and the field.
#[test]
fn bench_splat_measures_a_fitted_map() {
    let out = tmp("bench");
    let o = out.to_str().unwrap();
    let data = replica();
    let r = hislam(&[
        "fit-map",
        "--poses",
        "gt",
        "--scale",
        "0.125",
        "--frames",
        "3",
        "--iters",
        "5",
        "--quiet",
        "--out",
        o,
        data.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "fit-map failed: {}", stderr(&r));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    let n = m["gaussians"].as_u64().unwrap();
    let r = hislam(&["bench", "splat", "--map", o, "--views", "2", "--reps", "1"]);
    assert!(r.status.success(), "bench splat failed: {}", stderr(&r));
    let text = String::from_utf8_lossy(&r.stdout).into_owned();
    println!("{text}");
    assert!(
        text.contains(&format!("({n} Gaussians), 2 views of 150x85")),
        "{text}"
    );
    assert!(text.contains("-> 12.0 ms per forward+backward"), "{text}");
    let rows: Vec<Vec<&str>> = text
        .lines()
        .filter(|l| l.starts_with("| fitted map") || l.starts_with("| synthetic"))
        .map(|l| l.split('|').map(str::trim).collect())
        .collect();
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    assert_eq!(rows.len(), if cores > 1 { 4 } else { 2 }, "{text}");
    for row in &rows {
        // | scene | kernel | fwd | bwd | total | pairs/px | x budget |
        let f: f64 = row[3].parse().unwrap();
        let b: f64 = row[4].parse().unwrap();
        let t: f64 = row[5].parse().unwrap();
        let p: f64 = row[6].parse().unwrap();
        assert!(f > 0.0 && b > 0.0 && (t - f - b).abs() < 0.11, "{row:?}");
        assert!(p > 0.0, "{row:?}");
    }
    // The synthetic baseline has the map's size and Gaussian count.
    assert!(
        text.contains(&format!("synthetic random_scene ({n}, 150x85)")),
        "{text}"
    );

    let check = |args: &[&str], want: &str| {
        let r = hislam(args);
        let e = stderr(&r);
        assert!(!r.status.success(), "{args:?} must fail");
        assert!(e.contains(want), "{args:?}: expected `{want}` in: {e}");
    };
    let bad = tmp("bench_bad");
    let b = bad.to_str().unwrap();
    check(&["bench", "splat", "--map", b], "metrics.json");
    std::fs::copy(out.join("map.ply"), bad.join("map.ply")).unwrap();
    let mut broken = m.clone();
    broken["settings"]["frames"] = serde_json::json!("all");
    std::fs::write(bad.join("metrics.json"), broken.to_string()).unwrap();
    check(&["bench", "splat", "--map", b], "settings.frames");
    let mut moved = m.clone();
    moved["settings"]["input"] = serde_json::json!("/nonexistent/replica");
    std::fs::write(bad.join("metrics.json"), moved.to_string()).unwrap();
    check(&["bench", "splat", "--map", b], "/nonexistent/replica");
    // ... and `--input` points at the dataset instead.
    let r = hislam(&[
        "bench",
        "splat",
        "--map",
        b,
        "--input",
        data.to_str().unwrap(),
        "--views",
        "1",
        "--reps",
        "1",
        "--backends",
        "cpu",
    ]);
    assert!(r.status.success(), "--input: {}", stderr(&r));
    std::fs::write(bad.join("map.ply"), b"ply\nformat ascii 1.0\nend_header\n").unwrap();
    std::fs::write(bad.join("metrics.json"), m.to_string()).unwrap();
    check(&["bench", "splat", "--map", b], "map.ply");
    let empty = hislam_splat::ply::encode_ply(&hislam_splat::Gaussians::default(), true).unwrap();
    std::fs::write(bad.join("map.ply"), empty).unwrap();
    check(&["bench", "splat", "--map", b], "the map has no Gaussians");
    if !cfg!(feature = "gpu") {
        check(
            &["bench", "splat", "--backends", "gpu"],
            "not available in this build",
        );
    }
}
