//! Depth priors end to end (issue 13, docs/priors.md): the RGB-D graph (`graphs/rgbd.toml`,
//! sensor depth as a metric prior) tracks in metres where the monocular graph cannot, replays
//! bit-identically; swapping the prior actor for `prior.files` (the same depth as `.npy` files)
//! is a change of one actor; missing and corrupt prior files are warned about per frame and the
//! run goes on.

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

/// A scratch folder, removed when dropped (the runs write recordings).
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Scratch {
        let d = std::env::temp_dir().join(format!("hislam-priors-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("scratch dir");
        Scratch(d)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn hislam(dir: &Path, args: &[&str]) -> (bool, String) {
    let o = Command::new(BIN)
        .current_dir(dir)
        .args(args)
        .output()
        .expect("hislam runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!text.contains("panicked"), "{args:?}: {text}");
    (o.status.success(), text)
}

/// Runs `graph_text` on `input` into `dir/name`; returns the summary's warnings.
fn run(dir: &Path, name: &str, graph_text: &str, input: &Path, extra: &[&str]) -> Vec<String> {
    std::fs::write(dir.join(format!("{name}.toml")), graph_text).unwrap();
    let graph = format!("{name}.toml");
    let input = input.display().to_string();
    let mut args = vec!["run", "--graph", &graph, "--out", name, "--quiet"];
    args.extend_from_slice(extra);
    args.push(&input);
    let (ok, text) = hislam(dir, &args);
    assert!(ok, "{name}: {text}");
    let s: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join(name).join("summary.json")).expect("summary.json"),
    )
    .unwrap();
    s["deterministic"]["actors"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|a| {
            let id = a["id"].as_str().unwrap_or("").to_string();
            a["warnings"]
                .as_array()
                .unwrap()
                .iter()
                .map(move |w| format!("{id}: {}", w.as_str().unwrap_or("")))
        })
        .collect()
}

/// Sim3 ATE (rmse, scale) of `dir/name` with `hislam eval ate`.
fn ate(dir: &Path, name: &str) -> (f64, f64) {
    let out = dir.join(name);
    let (gt, est) = (
        out.join("groundtruth.tum").display().to_string(),
        out.join("trajectory.tum").display().to_string(),
    );
    let (ok, text) = hislam(dir, &["eval", "ate", "--json", "--gt", &gt, "--est", &est]);
    assert!(ok, "{text}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    (v["rmse"].as_f64().unwrap(), v["scale"].as_f64().unwrap())
}

/// The depth edge of the tracking graph when its source reads depth.
const DEPTH_EDGE: &str = "\n[[edge]]\nfrom = \"source.depth\"\nto = \"pre.depth\"\nqueue = 1024\n";

/// `graph` with a `sink.keyframes` that compares the final keyframes' depth with `pre.depth`.
fn with_keyframe_sink(graph: &str) -> String {
    format!(
        "{graph}\n[[actor]]\nid = \"kfs\"\ntype = \"sink.keyframes\"\n\n\
         [[edge]]\nfrom = \"frontend.keyframes\"\nto = \"kfs.keyframes\"\nqueue = 1024\n\n\
         [[edge]]\nfrom = \"pre.depth\"\nto = \"kfs.depth\"\nqueue = 1024\n"
    )
}

/// `graph` with a second `sink.keyframes` (`priors.txt`) on the frontend's `aligned_priors`.
fn with_aligned_prior_sink(graph: &str) -> String {
    format!(
        "{graph}\n[[actor]]\nid = \"aps\"\ntype = \"sink.keyframes\"\nparams = {{ path = \"priors.txt\" }}\n\n\
         [[edge]]\nfrom = \"frontend.aligned_priors\"\nto = \"aps.keyframes\"\nqueue = 1024\n\n\
         [[edge]]\nfrom = \"pre.depth\"\nto = \"aps.depth\"\nqueue = 1024\n"
    )
}

/// A value of the `# depth ...` line of a `sink.keyframes` file of run `name`.
fn depth_stat(dir: &Path, name: &str, file: &str, key: &str) -> f64 {
    let t = std::fs::read_to_string(dir.join(name).join(file)).expect(file);
    let line = t
        .lines()
        .find(|l| l.starts_with("# depth "))
        .expect("depth line");
    let f: Vec<&str> = line.split_whitespace().collect();
    let i = f.iter().position(|w| *w == key).unwrap();
    f[i + 1].parse().unwrap()
}

/// The median scale from the final keyframes' depth to the sensor depth (`keyframes.txt`).
fn depth_scale(dir: &Path, name: &str) -> f64 {
    depth_stat(dir, name, "keyframes.txt", "scale")
}

fn with_frames(graph: &str, n: u32) -> String {
    graph.replace(
        "type = \"source.dataset\"\nparams = { depth = true }\n",
        &format!("type = \"source.dataset\"\nparams = {{ depth = true, max_frames = {n} }}\n"),
    )
}

#[test]
fn rgbd_graph_tracks_in_metres_and_replays_bit_identically() {
    let d = Scratch::new("rgbd");
    let tum = data("tum_fr1_rpy");
    let rgbd = with_aligned_prior_sink(&with_keyframe_sink(&with_frames(
        &std::fs::read_to_string(root().join("graphs/rgbd.toml")).unwrap(),
        150,
    )));
    assert_ne!(
        rgbd,
        std::fs::read_to_string(root().join("graphs/rgbd.toml")).unwrap()
    );
    let w = run(&d.0, "a", &rgbd, &tum, &["--record", "a.mcap"]);
    let usable: Vec<&String> = w.iter().filter(|w| w.contains("usable prior")).collect();
    assert!(
        usable.len() == 1 && usable[0].contains(", 0 without"),
        "{w:?}"
    );
    // Sensor depth fixes the scale: the keyframes' depth is in metres (median ratio to the
    // sensor depth about 1), and the trajectory is accurate.
    let (rmse, _) = ate(&d.0, "a");
    assert!(rmse < 0.05, "RGB-D ATE {rmse}");
    let s = depth_scale(&d.0, "a");
    assert!(
        (0.95..1.05).contains(&s),
        "RGB-D depth scale {s}: not metric"
    );
    // The aligned prior of a metric prior is the sensor depth itself (θ = 1): metric, and off
    // the sensor depth only by the coarse grid's resampling.
    let ps = depth_stat(&d.0, "a", "priors.txt", "scale");
    let pm = depth_stat(&d.0, "a", "priors.txt", "kf_median_rel");
    assert!((0.98..1.02).contains(&ps), "aligned prior scale {ps}");
    assert!(pm < 0.02, "aligned prior median relative error {pm}");
    // No waiting for parallax at the start (the monocular graph defers its initialisation).
    assert!(
        !w.iter().any(|w| w.contains("too little parallax")),
        "{w:?}"
    );
    // The monocular graph on the same frames: its scale is the normalisation's.
    let mono = std::fs::read_to_string(root().join("graphs/tracking.toml"))
        .unwrap()
        .replace(
            "type = \"source.dataset\"\n",
            "type = \"source.dataset\"\nparams = { max_frames = 150, depth = true }\n",
        )
        + DEPTH_EDGE;
    run(&d.0, "mono", &with_keyframe_sink(&mono), &tum, &[]);
    let s = depth_scale(&d.0, "mono");
    assert!(!(0.8..1.25).contains(&s), "monocular depth scale {s}");
    // Same seed, other executor: byte-identical; the recording replays with no divergence.
    run(&d.0, "b", &rgbd, &tum, &["--executor", "deterministic"]);
    let read = |n: &str| std::fs::read(d.0.join(n).join("trajectory.tum")).unwrap();
    assert_eq!(read("a"), read("b"));
    let (ok, text) = hislam(&d.0, &["replay", "--verify", "a.mcap"]);
    assert!(ok, "{text}");
    assert!(
        text.contains("0 divergences") || text.contains("no divergence"),
        "{text}"
    );
}

/// Writes `v` (`h` rows of `w`) as a float32 `.npy` file.
fn write_npy(path: &Path, w: usize, h: usize, v: &[f32]) {
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({h}, {w}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for x in v {
        bytes.extend_from_slice(&x.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn priors_swap_by_one_actor_and_bad_files_are_warned() {
    let d = Scratch::new("files");
    let replica = data("replica_room0_20");
    let rgbd = std::fs::read_to_string(root().join("graphs/rgbd.toml")).unwrap();
    let w = run(&d.0, "sensor", &rgbd, &replica, &[]);
    assert!(w.iter().any(|w| w.contains(", 0 without")), "{w:?}");
    let (sensor_ate, _) = ate(&d.0, "sensor");

    // The same depth as .npy files (metres), named by frame index.
    let files = d.0.join("depth");
    std::fs::create_dir_all(&files).unwrap();
    for k in 0..20 {
        let png = replica.join(format!("results/depth{k:06}.png"));
        let img = image::open(&png).unwrap().into_luma16();
        let (w, h) = img.dimensions();
        let v: Vec<f32> = img.into_raw().iter().map(|&r| r as f32 / 6553.5).collect();
        write_npy(
            &files.join(format!("{k:06}.npy")),
            w as usize,
            h as usize,
            &v,
        );
    }
    // The swap: the prior actor's declaration, and its depth edge (prior.files has no depth
    // input).
    let sensor_actor = "[[actor]]\nid = \"prior\"\ntype = \"prior.sensor_depth\"\n";
    let files_actor = format!(
        "[[actor]]\nid = \"prior\"\ntype = \"prior.files\"\nparams = {{ dir = \"{}\", format = \"npy\", kind = \"metric_depth\" }}\n",
        files.display()
    );
    let depth_edge = "[[edge]]\nfrom = \"pre.depth\"\nto = \"prior.depth\"\nqueue = 1024\n";
    assert!(rgbd.contains(sensor_actor) && rgbd.contains(depth_edge));
    let g = rgbd
        .replace(sensor_actor, &files_actor)
        .replace(depth_edge, "");
    let w = run(&d.0, "files", &g, &replica, &[]);
    assert!(w.iter().any(|w| w.contains(", 0 without")), "{w:?}");
    let (files_ate, files_scale) = ate(&d.0, "files");
    assert!(
        files_ate < 0.015 && sensor_ate < 0.015,
        "ATE sensor {sensor_ate}, files {files_ate}"
    );
    assert!((0.9..1.1).contains(&files_scale), "scale {files_scale}");

    // Frame 0 (always a keyframe) without its file, then with a NaN map: warned, the run goes on.
    std::fs::remove_file(files.join("000000.npy")).unwrap();
    let w = run(&d.0, "missing", &g, &replica, &[]);
    assert!(
        w.iter()
            .any(|w| w.contains("frame 0") && w.contains("000000.npy")),
        "{w:?}"
    );
    assert!(w.iter().any(|w| w.contains(", 1 without")), "{w:?}");
    write_npy(&files.join("000000.npy"), 120, 68, &[f32::NAN; 120 * 68]);
    let w = run(&d.0, "nan", &g, &replica, &[]);
    assert!(
        w.iter().any(|w| w.contains("frame 0: prior unusable")),
        "{w:?}"
    );
    assert!(w.iter().any(|w| w.contains(", 1 without")), "{w:?}");
}

/// A recording without sensor depth (the bundled sample) cannot feed the RGB-D graph's prior:
/// a clear error naming the topic and the actor, not a run that waits forever.
#[test]
fn rgbd_graph_on_a_recording_without_depth_is_refused() {
    let d = Scratch::new("nodepth");
    let sample = root().join("recordings/tum_fr1_rpy_150.mcap");
    let graph = root().join("graphs/rgbd.toml");
    let (ok, text) = hislam(
        &d.0,
        &[
            "run",
            "--graph",
            &graph.display().to_string(),
            "--out",
            "o",
            "--quiet",
            &sample.display().to_string(),
        ],
    );
    assert!(!ok, "{text}");
    assert!(
        text.contains("`source.depth`") && text.contains("actor `prior` (prior.sensor_depth)"),
        "{text}"
    );
}
