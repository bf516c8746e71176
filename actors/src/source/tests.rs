use std::path::Path;

use hislam_msgs::Payload;
use hislam_runtime::{BuildCtx, Emitted};

use super::FACTORY;
use super::text::{normalize_quat, quat_to_rot, rot_to_quat};
use crate::testutil::{Harness, TempDir, build, build_err, data_dir};

fn source(params: &str) -> Harness {
    let actor = build(&FACTORY, params, &BuildCtx::default()).unwrap();
    Harness::new(FACTORY, actor)
}

fn run(params: &str) -> Result<Vec<Emitted>, String> {
    let mut h = source(params);
    h.start().map_err(|e| e.to_string())?;
    h.drain(10_000).map_err(|e| e.to_string())
}

fn on(emitted: &[Emitted], port: usize) -> Vec<&Emitted> {
    emitted.iter().filter(|e| e.port == port).collect()
}

fn write_png(path: &Path, w: u32, h: u32, v: u8) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::GrayImage::from_pixel(w, h, image::Luma([v]))
        .save_with_format(path, image::ImageFormat::Png)
        .unwrap();
}

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

fn p(path: &Path) -> String {
    format!("path = '{}'", path.display())
}

#[test]
fn tum_real_frames_gt_and_depth() {
    let root = data_dir("tum_fr1_rpy");
    let out = run(&format!("{}\nmax_frames = 4\ndepth = true", p(&root))).unwrap();
    let frames = on(&out, 0);
    assert_eq!(frames.len(), 4);
    let Payload::EncodedFrame(f) = &frames[0].payload else {
        panic!()
    };
    assert_eq!(f.format, "jpeg");
    assert_eq!(f.origin, "rgb/1305031229.528748.jpg");
    assert_eq!(frames[0].stamp_ns, 1_305_031_229_528_748_000);
    assert_eq!(frames[0].frame, 0);
    assert_eq!(frames[3].frame, 3);
    assert_eq!((f.camera.width, f.camera.height), (640, 480));
    assert_eq!(f.camera.fx, 517.306408);
    assert_eq!(f.camera.distortion.len(), 5);
    assert_eq!(f.data, std::fs::read(root.join(&f.origin)).unwrap());
    // Ground truth: the nearest line of groundtruth.txt, found independently here.
    let gt_text = std::fs::read_to_string(root.join("groundtruth.txt")).unwrap();
    let gts: Vec<Vec<f64>> = gt_text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect();
    let gt = on(&out, 1);
    assert_eq!(gt.len(), 4);
    for (g, fr) in gt.iter().zip(&frames) {
        assert_eq!((g.frame, g.stamp_ns), (fr.frame, fr.stamp_ns));
        let t = fr.stamp_ns as f64 * 1e-9;
        let best = gts
            .iter()
            .min_by(|a, b| (a[0] - t).abs().total_cmp(&(b[0] - t).abs()))
            .unwrap();
        assert!((best[0] - t).abs() < 0.02);
        let Payload::GtPose(ps) = &g.payload else {
            panic!()
        };
        assert_eq!(ps.pose.t, [best[1], best[2], best[3]]);
        let q = normalize_quat([best[4], best[5], best[6], best[7]]);
        for (a, b) in ps.pose.q.iter().zip(q) {
            assert!((a - b).abs() < 1e-12);
        }
    }
    let depth = on(&out, 2);
    assert_eq!(depth.len(), 4);
    let Payload::Depth(d) = &depth[0].payload else {
        panic!()
    };
    assert_eq!((d.width, d.height), (640, 480));
    let valid: Vec<f32> = d.data.iter().copied().filter(|&v| v > 0.0).collect();
    assert!(valid.len() > 100_000, "{} valid depths", valid.len());
    assert!(valid.iter().all(|&v| (0.2..10.0).contains(&v)));
    // Raw 16-bit value / 5000, checked on one pixel decoded independently.
    let raw = image::open(root.join("depth/1305031229.528784.png"))
        .unwrap()
        .into_luma16();
    let i = 240 * 640 + 320;
    assert_eq!(d.data[i], (f64::from(raw.as_raw()[i]) / 5000.0) as f32);
}

#[test]
fn start_stride_max_frames() {
    let root = data_dir("tum_fr1_rpy");
    let out = run(&format!(
        "{}\nstart = 2\nstride = 3\nmax_frames = 3",
        p(&root)
    ))
    .unwrap();
    let text = std::fs::read_to_string(root.join("rgb.txt")).unwrap();
    let listed: Vec<&str> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().nth(1).unwrap())
        .collect();
    let origins: Vec<String> = on(&out, 0)
        .iter()
        .map(|e| match &e.payload {
            Payload::EncodedFrame(f) => f.origin.clone(),
            _ => panic!(),
        })
        .collect();
    assert_eq!(origins, vec![listed[2], listed[5], listed[8]]);
    assert_eq!(
        on(&out, 0).iter().map(|e| e.frame).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
    assert!(
        build_err(
            &FACTORY,
            &format!("{}\nstride = 0", p(&root)),
            &BuildCtx::default()
        )
        .contains("stride")
    );
}

#[test]
fn replica_real() {
    let root = data_dir("replica_room0_20");
    let out = run(&format!("{}\ndepth = true", p(&root))).unwrap();
    let frames = on(&out, 0);
    assert_eq!(frames.len(), 20);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.stamp_ns, (i as i64 * 1_000_000_000 + 15) / 30);
    }
    let Payload::EncodedFrame(f) = &frames[7].payload else {
        panic!()
    };
    assert_eq!(f.origin, "results/frame000007.jpg");
    assert_eq!((f.camera.width, f.camera.height), (1200, 680));
    assert_eq!(
        (f.camera.fx, f.camera.cx, f.camera.cy),
        (600.0, 599.5, 339.5)
    );
    assert!(f.camera.distortion.is_empty());
    // traj.txt line 8 (frame 7), parsed independently.
    let traj = std::fs::read_to_string(root.join("traj.txt")).unwrap();
    let m: Vec<f64> = traj
        .lines()
        .nth(7)
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    let gt = on(&out, 1);
    assert_eq!(gt.len(), 20);
    let Payload::GtPose(ps) = &gt[7].payload else {
        panic!()
    };
    assert_eq!(ps.pose.t, [m[3], m[7], m[11]]);
    let r = quat_to_rot(ps.pose.q);
    for i in 0..3 {
        for j in 0..3 {
            assert!((r[i][j] - m[4 * i + j]).abs() < 1e-9);
        }
    }
    let depth = on(&out, 2);
    assert_eq!(depth.len(), 20);
    let Payload::Depth(d) = &depth[0].payload else {
        panic!()
    };
    let raw = image::open(root.join("results/depth000000.png"))
        .unwrap()
        .into_luma16();
    let i = 300 * 1200 + 600;
    assert_eq!(d.data[i], (f64::from(raw.as_raw()[i]) / 6553.5) as f32);
    assert!(d.data[i] > 0.1);
}

#[test]
fn euroc_fake() {
    let dir = TempDir::new("euroc");
    let cam = dir.path().join("mav0/cam0");
    let names = ["1403636579763555584", "1403636579813555456"];
    let mut csv = String::from("#timestamp [ns],filename\n");
    for n in names {
        write_png(&cam.join(format!("data/{n}.png")), 8, 6, 100);
        csv.push_str(&format!("{n},{n}.png\n"));
    }
    write(&cam.join("data.csv"), &csv);
    write(
        &cam.join("sensor.yaml"),
        "sensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, 0.1,\n         \
         0.0, 1.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n         0.0, 0.0, 0.0, 1.0]\n\
         rate_hz: 20\nresolution: [8, 6]\ncamera_model: pinhole\n\
         intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv\n\
         distortion_model: radial-tangential\n\
         distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n",
    );
    // Body rotated 90 degrees about z: the camera, 0.1 m along body x, sits 0.1 m along world y.
    let s = std::f64::consts::FRAC_1_SQRT_2;
    write(
        &dir.path().join("mav0/state_groundtruth_estimate0/data.csv"),
        &format!(
            "#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z, v_x, v_y, v_z\n\
             1403636579763555584,1.0,2.0,3.0,{s},0.0,0.0,{s},0,0,0\n"
        ),
    );
    let out = run(&p(dir.path())).unwrap();
    let frames = on(&out, 0);
    assert_eq!(frames.len(), 2);
    assert_eq!(frames[1].stamp_ns, 1403636579813555456);
    let Payload::EncodedFrame(f) = &frames[0].payload else {
        panic!()
    };
    assert_eq!(f.origin, "mav0/cam0/data/1403636579763555584.png");
    assert_eq!(f.format, "png");
    assert_eq!(
        (f.camera.width, f.camera.height, f.camera.fx, f.camera.cy),
        (8, 6, 458.654, 248.375)
    );
    assert_eq!(f.camera.distortion.len(), 4);
    // GT only for the first frame (the second is 50 ms away).
    let gt = on(&out, 1);
    assert_eq!(gt.len(), 1);
    let Payload::GtPose(ps) = &gt[0].payload else {
        panic!()
    };
    for (a, b) in ps.pose.t.iter().zip([1.0, 2.1, 3.0]) {
        assert!((a - b).abs() < 1e-12, "{:?}", ps.pose.t);
    }
    for (a, b) in ps.pose.q.iter().zip([0.0, 0.0, s, s]) {
        assert!((a - b).abs() < 1e-12, "{:?}", ps.pose.q);
    }
}

#[test]
fn kitti_fake() {
    let dir = TempDir::new("kitti");
    let seq = dir.path().join("sequences/05");
    for i in 0..3 {
        write_png(&seq.join(format!("image_0/{i:06}.png")), 10, 4, 50);
    }
    write(
        &seq.join("times.txt"),
        "0.000000e+00\n1.036896e-01\n2.073793e-01\n",
    );
    write(
        &seq.join("calib.txt"),
        "P0: 7.070912e+02 0.000000e+00 6.018873e+02 0.000000e+00 0.000000e+00 7.070912e+02 \
         1.831104e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\n\
         P1: 7.070912e+02 0 6.018873e+02 -3.798145e+02 0 7.070912e+02 1.831104e+02 0 0 0 1 0\n",
    );
    write(
        &dir.path().join("poses/05.txt"),
        "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 -0.1 0 0 1 1.25\n0 -1 0 1 1 0 0 2 0 0 1 3\n",
    );
    let out = run(&p(&seq)).unwrap();
    let frames = on(&out, 0);
    assert_eq!(frames.len(), 3);
    assert_eq!(frames[1].stamp_ns, 103_689_600);
    let Payload::EncodedFrame(f) = &frames[2].payload else {
        panic!()
    };
    assert_eq!(f.origin, "image_0/000002.png");
    assert_eq!(
        (f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy),
        (707.0912, 707.0912, 601.8873, 183.1104)
    );
    let gt = on(&out, 1);
    assert_eq!(gt.len(), 3);
    let Payload::GtPose(ps) = &gt[1].payload else {
        panic!()
    };
    assert_eq!(ps.pose.t, [0.5, -0.1, 1.25]);
    let Payload::GtPose(ps) = &gt[2].payload else {
        panic!()
    };
    let want = rot_to_quat(&[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]);
    assert_eq!(ps.pose.q, want);
    assert!((want[2] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12);
}

#[test]
fn folder_fake_with_fps_and_calib_override() {
    let dir = TempDir::new("folder");
    for name in ["b.png", "a.png", "c.png"] {
        write_png(&dir.path().join(name), 6, 5, 9);
    }
    write(
        &dir.path().join("calib.txt"),
        "100 101 2.5 2 0.1 -0.01 0.001 0.002\n",
    );
    let out = run(&format!("{}\nfps = 10.0", p(dir.path()))).unwrap();
    let frames = on(&out, 0);
    let stamps: Vec<i64> = frames.iter().map(|e| e.stamp_ns).collect();
    assert_eq!(stamps, vec![0, 100_000_000, 200_000_000]);
    let Payload::EncodedFrame(f) = &frames[0].payload else {
        panic!()
    };
    assert_eq!(f.origin, "a.png");
    assert_eq!(
        (f.camera.fx, f.camera.fy, f.camera.width, f.camera.height),
        (100.0, 101.0, 6, 5)
    );
    assert_eq!(f.camera.distortion, vec![0.1, -0.01, 0.001, 0.002]);
    assert!(on(&out, 1).is_empty());
    // `calib` overrides the dataset's calibration.
    let other = dir.path().join("other/calib.txt");
    write(&other, "50 50 3 2\n");
    let out = run(&format!("{}\ncalib = '{}'", p(dir.path()), other.display())).unwrap();
    let Payload::EncodedFrame(f) = &on(&out, 0)[0].payload else {
        panic!()
    };
    assert_eq!((f.camera.fx, f.camera.distortion.len()), (50.0, 0));
}

#[test]
fn snapshot_restore_resumes() {
    let root = data_dir("replica_room0_20");
    let mut h = source(&format!("{}\nmax_frames = 6", p(&root)));
    h.start().unwrap();
    let first = h.drain(3).unwrap();
    let snap = h.actor.snapshot().unwrap();
    let rest = h.drain(100).unwrap();
    let mut h2 = source(&format!("{}\nmax_frames = 6", p(&root)));
    h2.actor.restore(&snap).unwrap();
    h2.start().unwrap();
    let rest2 = h2.drain(100).unwrap();
    assert_eq!(rest, rest2);
    assert_eq!(on(&first, 0).len() + on(&rest, 0).len(), 6);
}

// ---- bad input: each error names the file (and line) ----

/// A fake TUM dataset with two frames.
fn fake_tum(dir: &Path) {
    write_png(&dir.join("rgb/1.000000.png"), 4, 3, 1);
    write_png(&dir.join("rgb/1.033000.png"), 4, 3, 2);
    write(
        &dir.join("rgb.txt"),
        "# color images\n# x\n# timestamp filename\n1.000000 rgb/1.000000.png\n1.033000 rgb/1.033000.png\n",
    );
    write(&dir.join("calib.txt"), "500 500 2 1.5\n");
    write(
        &dir.join("groundtruth.txt"),
        "# gt\n1.0001 1 2 3 0 0 0 1\n1.0331 1 2 3 0 0 0 1\n",
    );
}

#[test]
fn bad_missing_directory() {
    let dir = TempDir::new("missing");
    let root = dir.path().join("nope");
    let e = run(&p(&root)).unwrap_err();
    assert_eq!(
        e,
        format!("{}: dataset directory does not exist", root.display())
    );
}

#[test]
fn bad_unknown_layout_and_no_input() {
    let dir = TempDir::new("unknown");
    write(&dir.path().join("readme.txt"), "hello");
    let e = run(&p(dir.path())).unwrap_err();
    assert!(
        e.starts_with(&format!(
            "{}: unknown dataset layout: expected rgb.txt (TUM)",
            dir.path().display()
        )),
        "{e}"
    );
    let e = build_err(&FACTORY, "", &BuildCtx::default());
    assert_eq!(
        e,
        "param `path`: no dataset: set `path` or pass an INPUT directory to the run"
    );
    let e = build_err(&FACTORY, "bogus = 1", &BuildCtx::default());
    assert!(e.starts_with("param `bogus`: unknown"), "{e}");
}

#[test]
fn bad_missing_rgb_entry_file() {
    let dir = TempDir::new("tum-missing");
    fake_tum(dir.path());
    std::fs::remove_file(dir.path().join("rgb/1.033000.png")).unwrap();
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}:5: listed file {} does not exist",
            dir.path().join("rgb.txt").display(),
            dir.path().join("rgb/1.033000.png").display()
        )
    );
}

#[test]
fn fake_tum_ok_and_missing_calib() {
    let dir = TempDir::new("tum-ok");
    fake_tum(dir.path());
    let out = run(&p(dir.path())).unwrap();
    assert_eq!((on(&out, 0).len(), on(&out, 1).len()), (2, 2));
    std::fs::remove_file(dir.path().join("calib.txt")).unwrap();
    let e = run(&p(dir.path())).unwrap_err();
    assert!(
        e.starts_with(&format!(
            "{}: TUM dataset has no calib.txt",
            dir.path().display()
        )),
        "{e}"
    );
    // depth = true without depth.txt names the missing file.
    write(&dir.path().join("calib.txt"), "500 500 2 1.5\n");
    let e = run(&format!("{}\ndepth = true", p(dir.path()))).unwrap_err();
    assert!(
        e.starts_with(&format!("{}: ", dir.path().join("depth.txt").display())),
        "{e}"
    );
}

#[test]
fn bad_calib_values() {
    let dir = TempDir::new("calib");
    fake_tum(dir.path());
    let calib = dir.path().join("calib.txt");
    for (text, want) in [
        (
            "500 500 2 1.5 0.1\n",
            "1: expected 4, 8 or 9 values (fx fy cx cy [k1 k2 p1 p2 [k3]]), got 5",
        ),
        (
            "500 500 2\n",
            "1: expected 4, 8 or 9 values (fx fy cx cy [k1 k2 p1 p2 [k3]]), got 3",
        ),
        (
            "500 abc 2 1.5\n",
            "1: calibration value: `abc` is not a number",
        ),
        (
            "500 500 nan 1.5\n",
            "1: calibration value: `nan` is not a finite number",
        ),
        (
            "-5 500 2 1.5\n",
            "1: focal lengths must be positive, got fx -5 fy 500",
        ),
        (
            "\n500 500 2 1.5\n1 2 3 4\n",
            "3: unexpected second line: a calibration is one line `fx fy cx cy [k1 k2 p1 p2 [k3]]`",
        ),
    ] {
        write(&calib, text);
        let e = run(&p(dir.path())).unwrap_err();
        assert_eq!(e, format!("{}:{want}", calib.display()));
    }
}

#[test]
fn bad_groundtruth_line() {
    let dir = TempDir::new("gt");
    fake_tum(dir.path());
    let gt = dir.path().join("groundtruth.txt");
    write(&gt, "# gt\n1.0001 1 2 3 0 0 0 1\n1.0331 1 2 3 0 0 1\n");
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}:3: expected 8 values (timestamp tx ty tz qx qy qz qw), got 7",
            gt.display()
        )
    );
    write(&gt, "1.0001 1 2 NaN 0 0 0 1\n");
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}:1: pose value: `NaN` is not a finite number",
            gt.display()
        )
    );
    write(&gt, "1.0001 1 2 3 0 0 0 0\n");
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(e, format!("{}:1: quaternion has zero norm", gt.display()));
}

#[test]
fn bad_empty_dataset() {
    let dir = TempDir::new("empty");
    fake_tum(dir.path());
    write(&dir.path().join("rgb.txt"), "# color images\n");
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}: empty dataset: the TUM RGB-D layout lists no frames",
            dir.path().display()
        )
    );
    // An image folder with an empty images/ directory.
    let dir = TempDir::new("empty-folder");
    std::fs::create_dir_all(dir.path().join("images")).unwrap();
    write(&dir.path().join("calib.txt"), "1 1 0 0\n");
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}: empty dataset: the image folder layout lists no frames",
            dir.path().display()
        )
    );
    // start beyond the end.
    let dir = TempDir::new("start");
    fake_tum(dir.path());
    let e = run(&format!("{}\nstart = 5", p(dir.path()))).unwrap_err();
    assert!(e.contains("no frames selected: start 5"), "{e}");
}

#[test]
fn bad_header_of_truncated_first_image() {
    let dir = TempDir::new("trunc");
    fake_tum(dir.path());
    let img = dir.path().join("rgb/1.000000.png");
    let bytes = std::fs::read(&img).unwrap();
    std::fs::write(&img, &bytes[..10]).unwrap();
    let e = run(&p(dir.path())).unwrap_err();
    assert!(
        e.starts_with(&format!("{}: cannot read image header", img.display())),
        "{e}"
    );
}

#[test]
fn input_fallback_and_relative_paths() {
    let dir = TempDir::new("input");
    fake_tum(dir.path());
    // No `path`: the run's INPUT is used.
    let ctx = BuildCtx {
        input: Some(dir.path().to_path_buf()),
        ..Default::default()
    };
    let mut h = Harness::new(FACTORY, build(&FACTORY, "max_frames = 1", &ctx).unwrap());
    h.start().unwrap();
    assert_eq!(on(&h.drain(10).unwrap(), 0).len(), 1);
    // A relative `path` and `calib` resolve against the graph's directory.
    write(&dir.path().join("c2.txt"), "7 7 1 1\n");
    let ctx = BuildCtx {
        graph_dir: dir.path().parent().unwrap().to_path_buf(),
        ..Default::default()
    };
    let name = dir.path().file_name().unwrap().to_str().unwrap();
    let params = format!("path = '{name}'\ncalib = '{name}/c2.txt'");
    let mut h = Harness::new(FACTORY, build(&FACTORY, &params, &ctx).unwrap());
    h.start().unwrap();
    let out = h.drain(10).unwrap();
    let Payload::EncodedFrame(f) = &on(&out, 0)[0].payload else {
        panic!()
    };
    assert_eq!(f.camera.fx, 7.0);
}

#[test]
fn euroc_mav0_as_root_and_kitti_bad_times() {
    let dir = TempDir::new("euroc-mav0");
    let cam = dir.path().join("cam0");
    write_png(&cam.join("data/100.png"), 4, 4, 1);
    write(
        &cam.join("data.csv"),
        "#timestamp [ns],filename\n100,100.png\n",
    );
    write(
        &cam.join("sensor.yaml"),
        "intrinsics: [1, 2, 3, 4]\ndistortion_coefficients: [0, 0, 0]\n",
    );
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}:2: expected 4 or 5 distortion coefficients, got 3",
            cam.join("sensor.yaml").display()
        )
    );
    write(
        &cam.join("sensor.yaml"),
        "intrinsics: [1, 2, 3, 4]\ndistortion_coefficients: [0, 0, 0, 0]\n",
    );
    let out = run(&p(dir.path())).unwrap();
    assert_eq!(on(&out, 0)[0].stamp_ns, 100);
    assert!(on(&out, 1).is_empty());

    let dir = TempDir::new("kitti-bad");
    write_png(&dir.path().join("image_2/000000.png"), 4, 4, 1);
    write(&dir.path().join("times.txt"), "0.0\n0.1\n");
    write(
        &dir.path().join("calib.txt"),
        "P2: 1 0 2 0 0 1 2 0 0 0 1 0\n",
    );
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}: lists 2 time stamps for 1 images in image_2/",
            dir.path().join("times.txt").display()
        )
    );
    write(&dir.path().join("times.txt"), "0.0\n");
    write(
        &dir.path().join("calib.txt"),
        "P0: 1 0 2 0 0 1 2 0 0 0 1 0\n",
    );
    let e = run(&p(dir.path())).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}: no `P2:` line (camera of image_2)",
            dir.path().join("calib.txt").display()
        )
    );
}

#[test]
fn tum_depth_association() {
    let dir = TempDir::new("tum-depth");
    fake_tum(dir.path());
    // Depth near frame 0 only (frame 1 is 33 ms from the nearest depth image).
    let raw =
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(4, 3, image::Luma([10_000]));
    std::fs::create_dir_all(dir.path().join("depth")).unwrap();
    raw.save(dir.path().join("depth/1.005.png")).unwrap();
    write(
        &dir.path().join("depth.txt"),
        "# depth\n1.005 depth/1.005.png\n",
    );
    let out = run(&format!("{}\ndepth = true", p(dir.path()))).unwrap();
    let depth = on(&out, 2);
    // One depth message per frame: frame 1 has none associated, so it gets an empty one (the
    // depth prior's signal that there is no depth for it).
    assert_eq!(depth.len(), 2);
    assert_eq!((depth[0].frame, depth[1].frame), (0, 1));
    let Payload::Depth(d) = &depth[0].payload else {
        panic!()
    };
    assert!(d.data.iter().all(|&v| v == 2.0));
    let Payload::Depth(d) = &depth[1].payload else {
        panic!()
    };
    assert_eq!((d.width, d.height, d.data.len()), (0, 0, 0));
    // An 8-bit depth image is refused (its values would be rescaled by 257).
    write_png(&dir.path().join("depth/1.005.png"), 4, 3, 7);
    let e = run(&format!("{}\ndepth = true", p(dir.path()))).unwrap_err();
    assert_eq!(
        e,
        format!(
            "{}: depth image must be a 16-bit grey PNG, got L8",
            dir.path().join("depth/1.005.png").display()
        )
    );
}
