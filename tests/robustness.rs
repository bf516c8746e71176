//! Robustness of the default pipeline (issue 3) on real data with injected bad frames.
//!
//! Each test builds a temporary TUM-layout dataset from the first frames of
//! `../shared/data/tum_fr1_rpy` (same stamps, calibration and ground truth), replaces runs of
//! frames by black, constant grey, heavily box-blurred, very dark (x0.05) or pure-noise images,
//! runs `hislam run` with `graphs/tracking.toml` plus a `sink.keyframes`, and checks: the run
//! succeeds, every frame has a finite pose, the summary's warnings name the bad frames, no final
//! keyframe comes from a bad frame, no keyframe message ever carries a non-finite inverse depth,
//! and the Sim3 ATE on the good frames stays close to the clean run's ATE on the same frames.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use hislam_geom::{Align, Se3, StampedPose, evaluate};

const BIN: &str = env!("CARGO_BIN_EXE_hislam");
/// Frames of each run (TUM fr1/rpy has ~90 degrees of rotation in the first 120).
const N: usize = 120;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn data() -> PathBuf {
    std::env::var("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root().join("../shared/data"))
        .join("tum_fr1_rpy")
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Bad {
    Black,
    Grey,
    /// Box blur of radius 12 px, applied twice (a ~25 px wide tent).
    Blur,
    /// Intensities x 0.05.
    Dark,
    /// Uniform noise from a fixed-seed LCG.
    Noise,
    /// The photographic negative `255 - I`: a good frame whose zero-mean correlation with any
    /// positive frame is negative, so no positive keyframe ever matches it (a cut to a view
    /// the last good keyframe cannot relocalise against), while negatives match each other as
    /// well as the originals do.
    Invert,
}

fn box_blur(img: &mut image::RgbImage, r: i64) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    for pass in 0..2 {
        let src = img.clone();
        for y in 0..h {
            for x in 0..w {
                let mut s = [0u32; 3];
                let mut n = 0u32;
                for d in -r..=r {
                    let (xx, yy) = if pass == 0 {
                        ((x + d).clamp(0, w - 1), y)
                    } else {
                        (x, (y + d).clamp(0, h - 1))
                    };
                    let p = src.get_pixel(xx as u32, yy as u32).0;
                    for (sc, &pc) in s.iter_mut().zip(&p) {
                        *sc += pc as u32;
                    }
                    n += 1;
                }
                img.put_pixel(x as u32, y as u32, image::Rgb(s.map(|v| (v / n) as u8)));
            }
        }
    }
}

fn corrupt(img: &mut image::RgbImage, bad: Bad, seed: u64) {
    match bad {
        Bad::Black => img.pixels_mut().for_each(|p| p.0 = [0, 0, 0]),
        Bad::Grey => img.pixels_mut().for_each(|p| p.0 = [128, 128, 128]),
        Bad::Blur => box_blur(img, 12),
        Bad::Dark => img.pixels_mut().for_each(|p| {
            p.0 = p.0.map(|v| (v as f32 * 0.05).round() as u8);
        }),
        Bad::Invert => img.pixels_mut().for_each(|p| p.0 = p.0.map(|v| 255 - v)),
        Bad::Noise => {
            let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
            img.pixels_mut().for_each(|p| {
                for v in &mut p.0 {
                    s = s
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(1_442_695_040_888_963_407);
                    *v = (s >> 56) as u8;
                }
            })
        }
    }
}

/// A scratch directory removed at drop.
struct Scratch(PathBuf);
impl Scratch {
    fn new(name: &str) -> Scratch {
        let d = std::env::temp_dir().join(format!("hislam-robust-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(d.join("data/rgb")).unwrap();
        Scratch(d)
    }
}
impl Drop for Scratch {
    fn drop(&mut self) {
        if std::env::var_os("HISLAM_KEEP").is_none() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// Writes a TUM-layout dataset of the first `N` frames into `dir/data`, bad frames as PNG.
fn make_dataset(dir: &Path, bad_of: &dyn Fn(usize) -> Option<Bad>) {
    make_dataset_of(dir, &(0..N).collect::<Vec<_>>(), bad_of)
}

/// Writes a TUM-layout dataset of the source frames `frames` (indices, in that order; their
/// own stamps, so the ground truth still matches) into `dir/data`, bad frames (by position in
/// `frames`) as PNG.
fn make_dataset_of(dir: &Path, frames: &[usize], bad_of: &dyn Fn(usize) -> Option<Bad>) {
    let src = data();
    let list = std::fs::read_to_string(src.join("rgb.txt"))
        .unwrap_or_else(|e| panic!("{}: {e} (set HISLAM_DATA)", src.display()));
    let out = dir.join("data");
    for f in ["calib.txt", "groundtruth.txt"] {
        std::fs::copy(src.join(f), out.join(f)).unwrap();
    }
    let mut rgb = String::from("# timestamp filename\n");
    let lines: Vec<&str> = list.lines().filter(|l| !l.starts_with('#')).collect();
    for (k, line) in frames.iter().map(|&i| lines[i]).enumerate() {
        let mut it = line.split_whitespace();
        let (t, f) = (it.next().unwrap(), it.next().unwrap());
        match bad_of(k) {
            None => {
                std::fs::copy(src.join(f), out.join(f)).unwrap();
                rgb.push_str(&format!("{t} {f}\n"));
            }
            Some(b) => {
                let mut img = image::open(src.join(f)).unwrap().to_rgb8();
                corrupt(&mut img, b, k as u64);
                let name = format!("rgb/bad{k:04}.png");
                img.save(out.join(&name)).unwrap();
                rgb.push_str(&format!("{t} {name}\n"));
            }
        }
    }
    std::fs::write(out.join("rgb.txt"), rgb).unwrap();
}

fn read_tum(path: &Path) -> Vec<StampedPose> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    hislam_geom::tum::parse(&text).unwrap()
}

struct Outcome {
    est: Vec<StampedPose>,
    gt: Vec<StampedPose>,
    warnings: Vec<String>,
    /// Frame indices of the final keyframes.
    keyframes: Vec<u64>,
    /// Non-finite inverse-depth values in any keyframe message.
    nonfinite_depths: u64,
}

/// Runs the tracking graph (`graphs/tracking.toml`: the default graph without the map, plus
/// `sink.keyframes`) on `dir/data`.
fn run(dir: &Path) -> Outcome {
    let mut graph = std::fs::read_to_string(root().join("graphs/tracking.toml")).unwrap();
    graph.push_str(
        "\n[[actor]]\nid = \"kfsink\"\ntype = \"sink.keyframes\"\n\n\
         [[edge]]\nfrom = \"frontend.keyframes\"\nto = \"kfsink.keyframes\"\nqueue = 1024\n",
    );
    std::fs::write(dir.join("graph.toml"), graph).unwrap();
    let o = Command::new(BIN)
        .args([
            "run",
            "--graph",
            "graph.toml",
            "--out",
            "out",
            "--quiet",
            "data",
        ])
        .current_dir(dir)
        .output()
        .unwrap();
    let (out, err) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(!err.contains("panicked"), "panic: {err}");
    assert!(o.status.success(), "run failed:\n{out}\n{err}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("out/summary.json")).unwrap())
            .unwrap();
    assert!(s["deterministic"]["failure"].is_null(), "{s}");
    let mut warnings = Vec::new();
    for a in s["deterministic"]["actors"].as_array().unwrap() {
        for w in a["warnings"].as_array().unwrap() {
            warnings.push(format!("{}: {}", a["id"], w.as_str().unwrap()));
        }
    }
    let kf = std::fs::read_to_string(dir.join("out/keyframes.txt")).unwrap();
    let head: Vec<&str> = kf.lines().next().unwrap().split_whitespace().collect();
    assert_eq!(head[5], "nonfinite_depths", "{kf}");
    let keyframes = kf
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
        .collect();
    Outcome {
        est: read_tum(&dir.join("out/trajectory.tum")),
        gt: read_tum(&dir.join("out/groundtruth.tum")),
        warnings,
        keyframes,
        nonfinite_depths: head[6].parse().unwrap(),
    }
}

/// Sim3 ATE RMSE (m) over the frames in `keep` (indices into `est`).
fn ate(o: &Outcome, keep: &dyn Fn(usize) -> bool) -> f64 {
    let est: Vec<StampedPose> = o
        .est
        .iter()
        .enumerate()
        .filter(|(k, _)| keep(*k))
        .map(|(_, p)| *p)
        .collect();
    evaluate(&o.gt, &est, Align::Sim3, 0.02).unwrap().rmse
}

fn finite(p: &Se3) -> bool {
    p.to_data().iter().all(|v| v.is_finite())
}

/// Checks the common properties of a run with bad frames `bad` (a set of frame indices), whose
/// maximal runs are `ranges` (inclusive).
fn check_bad_run(o: &Outcome, bad: &BTreeSet<usize>, ranges: &[(usize, usize)]) {
    check_posed(o, N);
    for &k in &o.keyframes {
        assert!(
            !bad.contains(&(k as usize)),
            "keyframe from bad frame {k}; keyframes {:?}; warnings {:#?}",
            o.keyframes,
            o.warnings
        );
    }
    // Each bad run is named by a warning `frames A-B:` that starts with it and covers it; up to
    // `reanchor_after` (3) good frames after it may be counted too (they cannot match the
    // keyframe from before the run until the motion filter re-anchors).
    for &(a, b) in ranges {
        let named = o.warnings.iter().any(|w| {
            w.split(&format!("frames {a}-"))
                .nth(1)
                .and_then(|r| r.split(':').next()?.parse::<usize>().ok())
                .is_some_and(|z| (b..=b + 3).contains(&z))
        });
        assert!(named, "no warning names frames {a}-{b}: {:#?}", o.warnings);
    }
}

/// A finite pose for each of the `n` frames, finite keyframe depths.
fn check_posed(o: &Outcome, n: usize) {
    assert_eq!(o.est.len(), n, "a pose for every frame");
    assert!(o.est.iter().all(|p| finite(&p.pose)), "finite poses");
    assert_eq!(o.nonfinite_depths, 0, "non-finite keyframe depths");
}

fn ranges_of(bad: &BTreeSet<usize>) -> Vec<(usize, usize)> {
    let mut r: Vec<(usize, usize)> = Vec::new();
    for &k in bad {
        match r.last_mut() {
            Some(last) if last.1 + 1 == k => last.1 = k,
            _ => r.push((k, k)),
        }
    }
    r
}

/// Bad-frame runs of every kind in the middle of the sequence, and a sequence that starts dark.
/// Measured (2026-12-17, loaded 2-core VM): see docs/tracking.md "Robustness".
#[test]
fn bad_frames_are_skipped_reported_and_do_not_corrupt_the_trajectory() {
    let kinds = [
        (30usize, Bad::Black),
        (45, Bad::Grey),
        (60, Bad::Blur),
        (75, Bad::Dark),
        (90, Bad::Noise),
    ];
    const LEN: usize = 6;
    let bad_of = |k: usize| {
        kinds
            .iter()
            .find(|(s, _)| (*s..*s + LEN).contains(&k))
            .map(|&(_, b)| b)
    };
    let bad: BTreeSet<usize> = (0..N).filter(|&k| bad_of(k).is_some()).collect();

    let clean_dir = Scratch::new("clean");
    make_dataset(&clean_dir.0, &|_| None);
    let clean = run(&clean_dir.0);
    assert_eq!(clean.est.len(), N);

    let d = Scratch::new("mixed");
    make_dataset(&d.0, &bad_of);
    let o = run(&d.0);
    check_bad_run(&o, &bad, &ranges_of(&bad));
    let good = |k: usize| !bad.contains(&k);
    let (a_clean, a_bad) = (ate(&clean, &good), ate(&o, &good));
    println!(
        "mixed bad frames: ATE on good frames {a_bad:.4} m vs clean {a_clean:.4} m; keyframes {:?}; warnings {:#?}",
        o.keyframes, o.warnings
    );
    assert!(
        a_bad < a_clean + 0.01,
        "ATE on the good frames {a_bad:.4} m vs clean run {a_clean:.4} m"
    );

    // A sequence that starts dark: no keyframe until the light comes on.
    let d = Scratch::new("darkstart");
    const DARK: usize = 10;
    make_dataset(&d.0, &|k| (k < DARK).then_some(Bad::Dark));
    let o = run(&d.0);
    let bad: BTreeSet<usize> = (0..DARK).collect();
    check_bad_run(&o, &bad, &[(0, DARK - 1)]);
    let good = |k: usize| k >= DARK;
    let (a_clean, a_bad) = (ate(&clean, &good), ate(&o, &good));
    println!(
        "dark start: ATE on good frames {a_bad:.4} m vs clean {a_clean:.4} m; keyframes {:?}; warnings {:#?}",
        o.keyframes, o.warnings
    );
    assert!(
        a_bad < a_clean + 0.01,
        "ATE on the good frames {a_bad:.4} m vs clean run {a_clean:.4} m"
    );
}

/// A cut in the video: frames 0-119 of fr1/rpy, then frames 420-599 as negatives (`Bad::Invert`:
/// a view no keyframe before the cut can match, whatever the tracker's reach). Relocalisation
/// fails on keyframe after keyframe and, after `reinit_after` of them, a second map segment is
/// initialised on the new view (`actors/src/tracking/frontend/segments.rs`). Without it, every
/// frame after the cut held the last good pose. Checked: every frame posed, the summary names
/// both segments, and the second segment's frames (from its initialisation on) have a Sim3 ATE
/// within 1 cm of a clean run on the negatives of frames 420-599 alone, on the same frames.
#[test]
fn a_cut_in_the_video_starts_a_new_map_segment() {
    const CUT: usize = 120;
    let frames: Vec<usize> = (0..CUT).chain(420..600).collect();
    let d = Scratch::new("cut");
    let invert = |k: usize| (k >= CUT).then_some(Bad::Invert);
    make_dataset_of(&d.0, &frames, &invert);
    let o = run(&d.0);
    check_posed(&o, frames.len());
    let started = o
        .warnings
        .iter()
        .find(|w| w.contains("map segment 2 starts"))
        .unwrap_or_else(|| panic!("no new segment: {:#?}", o.warnings));
    assert!(
        o.warnings
            .iter()
            .any(|w| w.contains("2 map segments after lost tracking: frames ")),
        "{:#?}",
        o.warnings
    );
    // "map segment 2 initialised on frames A..=B": tracked from A on.
    let init = o
        .warnings
        .iter()
        .find_map(|w| {
            let rest = w.split("map segment 2 initialised on frames ").nth(1)?;
            rest.split("..=").next()?.parse::<usize>().ok()
        })
        .unwrap_or_else(|| panic!("segment 2 not initialised: {:#?}", o.warnings));
    assert!(init >= CUT, "{started}; initialised at {init}");

    let clean_dir = Scratch::new("cut-clean");
    make_dataset_of(&clean_dir.0, &frames[CUT..], &|_| Some(Bad::Invert));
    let clean = run(&clean_dir.0);
    let (a_seg, a_clean) = (ate(&o, &|k| k >= init), ate(&clean, &|k| k + CUT >= init));
    println!(
        "cut: second segment from frame {init}: ATE {a_seg:.4} m vs clean {a_clean:.4} m; warnings {:#?}",
        o.warnings
    );
    assert!(
        a_seg < a_clean + 0.01,
        "ATE of the second segment {a_seg:.4} m vs clean run {a_clean:.4} m"
    );
}
