//! `hislam bench tracking --all`: the inputs it makes (fr1/rpy variants, the TUM-style copy of a
//! KITTI folder for DSO) on small subsets made here, checked against the formulas stated in
//! docs/datasets.md and against the source files; and one real `--all --only` run printing its
//! table row. Reads `../shared/data`.

use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_hislam");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn data() -> PathBuf {
    root().join("../shared/data")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hislam-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn data_lines(text: &str) -> Vec<&str> {
    text.lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .collect()
}

fn nums(l: &str) -> Vec<f64> {
    l.split_whitespace().map(|t| t.parse().unwrap()).collect()
}

/// fr1/rpy frames 0, 1, 2, 300, 500 (t = 0 .. 16.7 s: both exposure steps are covered).
const TUM_PICK: [usize; 5] = [0, 1, 2, 300, 500];

fn make_subsets(dir: &Path) {
    let tum = data().join("tum_fr1_rpy");
    let t = dir.join("tum_fr1_rpy");
    std::fs::create_dir_all(t.join("rgb")).unwrap();
    let rgb = std::fs::read_to_string(tum.join("rgb.txt")).unwrap();
    let lines = data_lines(&rgb);
    let mut list = String::from("# timestamp filename\n");
    for &i in &TUM_PICK {
        let rel = lines[i].split_whitespace().nth(1).unwrap();
        std::os::unix::fs::symlink(tum.join(rel), t.join(rel)).unwrap();
        list.push_str(lines[i]);
        list.push('\n');
    }
    std::fs::write(t.join("rgb.txt"), list).unwrap();
    for f in ["calib.txt", "groundtruth.txt"] {
        std::fs::copy(tum.join(f), t.join(f)).unwrap();
    }

    let kitti = data().join("kitti_snippet_1");
    let k = dir.join("kitti_snippet_1");
    std::fs::create_dir_all(k.join("image_0")).unwrap();
    for i in 0..5 {
        let f = format!("image_0/{i:06}.png");
        std::os::unix::fs::symlink(kitti.join(&f), k.join(&f)).unwrap();
    }
    for f in ["times.txt", "poses.txt"] {
        let text = std::fs::read_to_string(kitti.join(f)).unwrap();
        let head: Vec<&str> = text.lines().take(5).collect();
        std::fs::write(k.join(f), head.join("\n") + "\n").unwrap();
    }
    std::fs::copy(kitti.join("calib.txt"), k.join("calib.txt")).unwrap();
    // Not a dataset: skipped with a line, not an error.
    std::fs::create_dir_all(dir.join("notes")).unwrap();
}

/// `hislam bench tracking --all --prepare-only` on `data`: (stdout, name -> input path, name ->
/// DSO input path).
fn prepare(data: &Path, made: &Path) -> (String, Vec<(String, PathBuf, Option<PathBuf>)>) {
    let o = Command::new(BIN)
        .args(["bench", "tracking", "--all", "--prepare-only", "--data"])
        .arg(data)
        .arg("--variants-dir")
        .arg(made)
        .current_dir(root())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let mut seqs: Vec<(String, PathBuf, Option<PathBuf>)> = Vec::new();
    for l in out.lines() {
        if let Some(rest) = l.strip_prefix("input ") {
            let (name, path) = rest.split_once(": ").unwrap();
            seqs.push((name.to_string(), PathBuf::from(path), None));
        } else if let Some(rest) = l.trim().strip_prefix("dso input: ")
            && !rest.starts_with("none")
        {
            let p = rest.split(" (").next().unwrap();
            seqs.last_mut().unwrap().2 = Some(PathBuf::from(p));
        }
    }
    (out, seqs)
}

fn rgb8(p: &Path) -> image::RgbImage {
    image::open(p).unwrap().into_rgb8()
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n as f64
}

/// The exposure gain as docs/datasets.md states it.
fn gain(t: f64) -> f64 {
    let mut g = 1.0 + 0.4 * (2.0 * std::f64::consts::PI * t / 8.0).sin();
    if t >= 8.0 {
        g *= 0.6;
    }
    if t >= 16.0 {
        g *= 1.5;
    }
    g
}

#[test]
fn made_inputs_follow_the_formulas_and_are_cached() {
    let dir = scratch("bench-all-made");
    let d = dir.join("data");
    let made = dir.join("made");
    make_subsets(&d);
    let (out, seqs) = prepare(&d, &made);
    assert!(
        out.contains("== notes: skipped (not a dataset folder"),
        "{out}"
    );
    let names: Vec<&str> = seqs.iter().map(|s| s.0.as_str()).collect();
    assert_eq!(
        names,
        [
            "kitti_snippet_1",
            "tum_fr1_rpy",
            "tum_fr1_rpy_10hz",
            "tum_fr1_rpy_grey",
            "tum_fr1_rpy_dark",
            "tum_fr1_rpy_exposure",
            "tum_fr1_rpy_loop"
        ],
        "{out}"
    );
    let path = |n: &str| seqs.iter().find(|s| s.0 == n).unwrap().1.clone();
    let src = d.join("tum_fr1_rpy");
    let src_lines: Vec<String> = data_lines(&std::fs::read_to_string(src.join("rgb.txt")).unwrap())
        .iter()
        .map(|s| s.to_string())
        .collect();
    let t0: f64 = nums(src_lines[0].split(' ').next().unwrap())[0];
    // The constructed loop: even frames forward, odd frames backward, restamped every 1/15 s,
    // images symlinked, ground truth re-indexed to the new stamps.
    {
        let p = path("tum_fr1_rpy_loop");
        let text = std::fs::read_to_string(p.join("rgb.txt")).unwrap();
        let lines = data_lines(&text);
        assert_eq!(lines.len(), 5, "{text}");
        let gt = std::fs::read_to_string(p.join("groundtruth.txt")).unwrap();
        let gt_lines = data_lines(&gt);
        for (k, (l, si)) in lines.iter().zip([0usize, 2, 4, 3, 1]).enumerate() {
            let (ts, rel) = l.split_once(' ').unwrap();
            let t = ts.parse::<f64>().unwrap();
            assert!((t - (t0 + k as f64 * 2.0 / 30.0)).abs() < 1e-5, "{l}");
            let img = p.join(rel);
            assert!(img.symlink_metadata().unwrap().file_type().is_symlink());
            let (_, srel) = src_lines[si].split_once(' ').unwrap();
            assert_eq!(rgb8(&img), rgb8(&src.join(srel)));
        }
        for g in &gt_lines {
            let t = nums(g.split(' ').next().unwrap())[0];
            let k = ((t - t0) * 15.0).round();
            assert!((t - (t0 + k / 15.0)).abs() < 1e-5, "gt at a new stamp: {g}");
        }
    }
    for v in ["10hz", "grey", "dark", "exposure"] {
        let p = path(&format!("tum_fr1_rpy_{v}"));
        assert_eq!(
            std::fs::read(p.join("calib.txt")).unwrap(),
            std::fs::read(src.join("calib.txt")).unwrap()
        );
        assert!(p.join("groundtruth.txt").is_file());
        let text = std::fs::read_to_string(p.join("rgb.txt")).unwrap();
        let lines = data_lines(&text);
        let want = if v == "10hz" { 2 } else { 5 };
        assert_eq!(lines.len(), want, "{v}: {text}");
        for (k, l) in lines.iter().enumerate() {
            let (ts, rel) = l.split_once(' ').unwrap();
            let si = if v == "10hz" { 3 * k } else { k };
            let (sts, srel) = src_lines[si].split_once(' ').unwrap();
            assert_eq!(ts, sts, "{v}: time stamps are kept");
            let img = p.join(rel);
            let s = rgb8(&src.join(srel));
            match v {
                "10hz" => {
                    assert!(img.symlink_metadata().unwrap().file_type().is_symlink());
                    assert_eq!(rgb8(&img), s);
                }
                "grey" => {
                    let g = image::open(&img).unwrap();
                    assert_eq!(g.color(), image::ColorType::L8, "{v}: one channel");
                    let g = g.into_luma8();
                    assert_eq!(g.dimensions(), (640, 480));
                    for (a, b) in g.pixels().zip(s.pixels()) {
                        let y = (299 * b[0] as u32 + 587 * b[1] as u32 + 114 * b[2] as u32 + 500)
                            / 1000;
                        assert_eq!(a[0] as u32, y);
                    }
                }
                _ => {
                    let m = rgb8(&img);
                    assert_eq!(m.dimensions(), (640, 480));
                    let t = ts.parse::<f64>().unwrap() - t0;
                    let f = |x: u8| -> f64 {
                        let x = x as f64;
                        if v == "dark" {
                            (255.0 * 0.5 * (x / 255.0).powf(2.2)).round()
                        } else {
                            (x * gain(t)).round().clamp(0.0, 255.0)
                        }
                    };
                    let want = mean(s.iter().map(|&x| f(x)));
                    let got = mean(m.iter().map(|&x| x as f64));
                    // JPEG q95 re-encoding moves the mean by well under one grey level.
                    assert!(
                        (got - want).abs() < 1.0,
                        "{v} {ts} (t {t:.2} s): mean {got:.2}, formula gives {want:.2} (source {:.2})",
                        mean(s.iter().map(|&x| x as f64))
                    );
                }
            }
        }
    }

    // The TUM-style copy of the 5 KITTI frames for DSO.
    let (_, _, k) = seqs.iter().find(|s| s.0 == "kitti_snippet_1").unwrap();
    let k = k.clone().expect("a DSO input for the KITTI folder");
    let kd = d.join("kitti_snippet_1");
    let calib = std::fs::read_to_string(kd.join("calib.txt")).unwrap();
    let p0 = nums(calib.lines().next().unwrap().strip_prefix("P0:").unwrap());
    let c = nums(&std::fs::read_to_string(k.join("calib.txt")).unwrap());
    assert_eq!(c.len(), 9);
    let want = [
        p0[0],
        p0[5],
        p0[2] - 5.0,
        p0[6] - 1.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    for (a, b) in c.iter().zip(want) {
        assert!((a - b).abs() < 1e-9, "calib {c:?}, want {want:?}");
    }
    let times = std::fs::read_to_string(kd.join("times.txt")).unwrap();
    let poses = std::fs::read_to_string(kd.join("poses.txt")).unwrap();
    let rgb = std::fs::read_to_string(k.join("rgb.txt")).unwrap();
    let gt = std::fs::read_to_string(k.join("groundtruth.txt")).unwrap();
    let (rgb, gt) = (data_lines(&rgb), data_lines(&gt));
    assert_eq!((rgb.len(), gt.len()), (5, 5));
    for (i, ((l, g), (t, pose))) in rgb
        .iter()
        .zip(&gt)
        .zip(times.lines().zip(poses.lines()))
        .enumerate()
    {
        let (ts, rel) = l.split_once(' ').unwrap();
        let t: f64 = t.trim().parse().unwrap();
        assert!((ts.parse::<f64>().unwrap() - t).abs() < 1e-9);
        let img = image::open(k.join(rel)).unwrap();
        assert_eq!(
            (img.width(), img.height()),
            (1216, 368),
            "sides divisible by 16"
        );
        let orig = image::open(kd.join(format!("image_0/{i:06}.png")))
            .unwrap()
            .into_luma8();
        let img = img.into_luma8();
        for (x, y) in [(0, 0), (1215, 367), (600, 180)] {
            assert_eq!(
                img.get_pixel(x, y),
                orig.get_pixel(x + 5, y + 1),
                "centre crop"
            );
        }
        let g = nums(g);
        let m = nums(pose);
        assert!((g[0] - t).abs() < 1e-9);
        for (a, b) in [(g[1], m[3]), (g[2], m[7]), (g[3], m[11])] {
            assert!((a - b).abs() < 1e-6, "translation {g:?} vs {m:?}");
        }
        let r = hislam_geom::Se3::from_data(&[g[1], g[2], g[3], g[4], g[5], g[6], g[7]])
            .expect("a unit quaternion")
            .rotation_matrix();
        for a in 0..3 {
            for b in 0..3 {
                assert!(
                    (r[(a, b)] - m[4 * a + b]).abs() < 1e-6,
                    "rotation of frame {i}: {r:?} vs {m:?}"
                );
            }
        }
    }

    // A second run finds everything made.
    let (out2, seqs2) = prepare(&d, &made);
    assert!(out2.contains("(0 built in"), "{out2}");
    assert_eq!(
        seqs.iter().map(|s| (&s.1, &s.2)).collect::<Vec<_>>(),
        seqs2.iter().map(|s| (&s.1, &s.2)).collect::<Vec<_>>()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn all_only_kitti_prints_its_table_row() {
    let dir = scratch("bench-all-kitti");
    let json = dir.join("bench.json");
    let o = Command::new(BIN)
        .args([
            "bench",
            "tracking",
            "--all",
            "--only",
            "kitti_snippet_1",
            "--dso",
            "none",
            "--runs",
            "1",
            "--json",
        ])
        .arg(&json)
        .arg("--variants-dir")
        .arg(dir.join("made"))
        .current_dir(root())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        out.contains(
            "| sequence | frames | hislam ATE (m) | back end off: ATE (m), frames/s | DSO ATE (m) |"
        ),
        "{out}"
    );
    let rows: Vec<&str> = out.lines().filter(|l| l.starts_with("| kitti")).collect();
    assert_eq!(rows.len(), 1, "{out}");
    assert!(rows[0].starts_with("| kitti_snippet_1 | 51 | "), "{out}");
    assert!(rows[0].contains("| skipped |"), "{out}");
    assert!(
        out.contains("kitti_snippet_1: DSO skipped (--dso none)"),
        "{out}"
    );
    assert!(!out.contains("== tum_fr1_rpy"), "--only: {out}");

    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let row = &v["rows"][0];
    assert_eq!(v["rows"].as_array().unwrap().len(), 1);
    assert_eq!(row["name"], "kitti_snippet_1");
    assert_eq!(row["frames"], 51);
    assert_eq!(row["hislam_posed_median"], 51.0);
    assert!(row["hislam_ate_median_m"].as_f64().unwrap() > 0.0, "{row}");
    // The graph's back end (global BA) is on: one more run with it off, side by side.
    assert!(row["backend_off_ate_m"].as_f64().unwrap() > 0.0, "{row}");
    assert!(
        row["backend_off_frames_per_s"].as_f64().unwrap() > 0.0,
        "{row}"
    );
    assert!(out.contains("  back end off: 51 posed; Sim3 ATE"), "{out}");
    let kf = row["keyframes_median"].as_f64().unwrap();
    assert!((2.0..=51.0).contains(&kf), "{row}");
    assert_eq!(v["inputs"][0]["hislam"][0]["keyframes"].as_f64(), Some(kf));
    assert!(v["table_markdown"].as_str().unwrap().contains(rows[0]));

    let o = Command::new(BIN)
        .args(["bench", "tracking", "--all", "--only", "kitti_snippet_9"])
        .arg("--variants-dir")
        .arg(dir.join("made"))
        .current_dir(root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("--only kitti_snippet_9: no such sequence (have: kitti_snippet_1, "),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
