//! Loading the shared TUM / Replica data for tests and the benchmark (I/O lives here, not in the
//! library). Panics with a clear message when the data is missing.

#![allow(dead_code)]

use hislam_flow::gt::{
    Camera, DepthView, GtFlow, Pose, TumSample, gt_flow_coarse, interpolate_tum,
    parse_replica_traj, parse_tum_trajectory, warp_depth,
};
use hislam_flow::{GrayImage, tracking_size};
use std::path::{Path, PathBuf};

/// `$HISLAM_DATA` or `<workspace>/../shared/data`.
pub fn data_root() -> PathBuf {
    let p = match std::env::var_os("HISLAM_DATA") {
        Some(p) => PathBuf::from(p),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
    };
    assert!(
        p.join("tum_fr1_rpy/rgb.txt").is_file() && p.join("replica_room0_20/traj.txt").is_file(),
        "shared data not found at {} (set HISLAM_DATA to the folder holding tum_fr1_rpy and \
         replica_room0_20)",
        p.display()
    );
    p
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()))
}

/// Raw RGB -> grayscale `[0, 1]` at raw resolution.
pub fn load_gray(p: &Path) -> GrayImage {
    let img = image::open(p).unwrap_or_else(|e| panic!("cannot decode {}: {e}", p.display()));
    let rgb = img.to_rgb8();
    GrayImage::from_rgb8(rgb.width() as usize, rgb.height() as usize, rgb.as_raw())
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// 16-bit depth PNG scaled to metres.
pub fn load_depth(p: &Path, scale: f32) -> (usize, usize, Vec<f32>) {
    let img = image::open(p).unwrap_or_else(|e| panic!("cannot decode {}: {e}", p.display()));
    let d = img.to_luma16();
    let v = d.as_raw().iter().map(|&x| f32::from(x) / scale).collect();
    (d.width() as usize, d.height() as usize, v)
}

/// One evaluation pair at the tracking resolution.
pub struct Pair {
    /// Label, e.g. `tum 100+2`.
    pub name: String,
    /// Dataset (`tum` / `replica`) and frame gap.
    pub dataset: &'static str,
    pub gap: usize,
    pub path_a: PathBuf,
    pub path_b: PathBuf,
    /// Grayscale images resized to the tracking resolution.
    pub a: GrayImage,
    pub b: GrayImage,
    pub gt: GtFlow,
}

fn list(p: &Path) -> Vec<(f64, String)> {
    read(p)
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let mut it = l.split_whitespace();
            let t = it.next().and_then(|s| s.parse().ok()).unwrap_or(f64::NAN);
            (t, it.next().unwrap_or("").to_string())
        })
        .collect()
}

/// TUM fr1/rpy loader.
pub struct Tum {
    root: PathBuf,
    rgb: Vec<(f64, String)>,
    depth: Vec<(f64, String)>,
    gt: Vec<TumSample>,
    cam: Camera,
}

impl Tum {
    pub fn new() -> Self {
        let root = data_root().join("tum_fr1_rpy");
        let cam = Camera::from_calib(&read(&root.join("calib.txt")), 640, 480).expect("calib");
        let gt = parse_tum_trajectory(&read(&root.join("groundtruth.txt"))).expect("groundtruth");
        Self {
            rgb: list(&root.join("rgb.txt")),
            depth: list(&root.join("depth.txt")),
            gt,
            cam,
            root,
        }
    }

    pub fn len(&self) -> usize {
        self.rgb.len()
    }

    pub fn rgb_path(&self, i: usize) -> PathBuf {
        self.root.join(&self.rgb[i].1)
    }

    /// Gray image at the tracking resolution (400x536).
    pub fn gray(&self, i: usize) -> GrayImage {
        let g = load_gray(&self.rgb_path(i));
        let (h, w) = tracking_size(g.height, g.width);
        g.resize_bilinear(w, h).expect("resize")
    }

    fn pose(&self, t: f64) -> Pose {
        interpolate_tum(&self.gt, t, 0.05).unwrap_or_else(|| panic!("no ground truth at t={t}"))
    }

    /// Depth seen from the pose of RGB frame `i`: the nearest depth frame, splatted from its own
    /// time's pose to the RGB time's pose.
    fn depth_at_rgb(&self, i: usize) -> (Vec<f32>, Pose) {
        let t = self.rgb[i].0;
        let k = self
            .depth
            .iter()
            .enumerate()
            .min_by(|a, b| (a.1.0 - t).abs().total_cmp(&(b.1.0 - t).abs()))
            .map(|(k, _)| k)
            .expect("depth list");
        let (_, _, d) = load_depth(&self.root.join(&self.depth[k].1), 5000.0);
        let tw_rgb = self.pose(t);
        let tw_d = self.pose(self.depth[k].0);
        (
            warp_depth(&d, &self.cam, &tw_d, &tw_rgb).expect("warp"),
            tw_rgb,
        )
    }

    pub fn pair(&self, i: usize, gap: usize) -> Pair {
        let j = i + gap;
        let (da, pa) = self.depth_at_rgb(i);
        let (db, pb) = self.depth_at_rgb(j);
        let a = self.gray(i);
        let b = self.gray(j);
        let gt = gt_flow_coarse(
            &self.cam,
            &DepthView {
                depth: &da,
                t_wc: pa,
            },
            &DepthView {
                depth: &db,
                t_wc: pb,
            },
            (a.width, a.height),
            0.05,
        )
        .expect("gt");
        Pair {
            name: format!("tum {i}+{gap}"),
            dataset: "tum",
            gap,
            path_a: self.rgb_path(i),
            path_b: self.rgb_path(j),
            a,
            b,
            gt,
        }
    }
}

/// Replica room0 (20 frames) loader.
pub struct Replica {
    root: PathBuf,
    poses: Vec<Pose>,
    cam: Camera,
}

impl Replica {
    pub fn new() -> Self {
        let root = data_root().join("replica_room0_20");
        let cam = Camera::from_calib(&read(&root.join("calib.txt")), 1200, 680).expect("calib");
        let poses = parse_replica_traj(&read(&root.join("traj.txt"))).expect("traj");
        Self { root, poses, cam }
    }

    pub fn rgb_path(&self, i: usize) -> PathBuf {
        self.root.join(format!("results/frame{i:06}.jpg"))
    }

    pub fn gray(&self, i: usize) -> GrayImage {
        let g = load_gray(&self.rgb_path(i));
        let (h, w) = tracking_size(g.height, g.width);
        g.resize_bilinear(w, h).expect("resize")
    }

    pub fn pair(&self, i: usize, gap: usize) -> Pair {
        let j = i + gap;
        let dep =
            |k: usize| load_depth(&self.root.join(format!("results/depth{k:06}.png")), 6553.5).2;
        let a = self.gray(i);
        let b = self.gray(j);
        let (di, dj) = (dep(i), dep(j));
        let gt = gt_flow_coarse(
            &self.cam,
            &DepthView {
                depth: &di,
                t_wc: self.poses[i],
            },
            &DepthView {
                depth: &dj,
                t_wc: self.poses[j],
            },
            (a.width, a.height),
            0.05,
        )
        .expect("gt");
        Pair {
            name: format!("replica {i}+{gap}"),
            dataset: "replica",
            gap,
            path_a: self.rgb_path(i),
            path_b: self.rgb_path(j),
            a,
            b,
            gt,
        }
    }
}

/// End-point error statistics of a coarse flow against GT (coarse px).
pub struct Epe {
    /// Mean EPE over valid GT pixels.
    pub all: f64,
    /// Median EPE.
    pub median: f64,
    /// Number of valid GT pixels.
    pub n: usize,
}

/// Mean EPE (coarse px) over GT-valid pixels where `mask` (if given) is true.
pub fn epe(flow: &[[f32; 2]], gt: &GtFlow, mask: Option<&[bool]>) -> Epe {
    let mut e = Vec::new();
    for (k, (f, g)) in flow.iter().zip(&gt.flow).enumerate() {
        if !gt.valid[k] || mask.is_some_and(|m| !m[k]) {
            continue;
        }
        e.push(f64::from(
            ((f[0] - g[0]).powi(2) + (f[1] - g[1]).powi(2)).sqrt(),
        ));
    }
    let n = e.len();
    let all = if n > 0 {
        e.iter().sum::<f64>() / n as f64
    } else {
        f64::NAN
    };
    e.sort_by(f64::total_cmp);
    Epe {
        all,
        median: if n > 0 { e[n / 2] } else { f64::NAN },
        n,
    }
}
