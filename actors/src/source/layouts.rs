//! Dataset layouts: detection and indexing (file lists, time stamps, calibration, ground truth).
//! Nothing here decodes images; the first image's header is read for the size.

use std::path::{Path, PathBuf};

use hislam_msgs::Pose;
use hislam_runtime::ActorError;

use super::text::{
    Calib, check_intrinsics, data_lines, number, numbers, parse_calib, pose_from_matrix,
    quat_to_rot, read_text, rot_to_quat, stamp_ns,
};

/// The dataset layouts [`open`] recognises, in detection order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// TUM RGB-D: `rgb.txt`.
    Tum,
    /// Replica in the NICE-SLAM layout: `results/frame*.jpg`.
    Replica,
    /// EuRoC MAV: `mav0/cam0/data.csv` (or `cam0/data.csv` inside `mav0`).
    Euroc,
    /// KITTI odometry: `image_0/` or `image_2/` plus `times.txt`.
    Kitti,
    /// A folder of images plus `calib.txt`.
    Folder,
}

impl Layout {
    pub fn name(self) -> &'static str {
        match self {
            Layout::Tum => "TUM RGB-D",
            Layout::Replica => "Replica (NICE-SLAM)",
            Layout::Euroc => "EuRoC",
            Layout::Kitti => "KITTI odometry",
            Layout::Folder => "image folder",
        }
    }
}

/// One frame of a dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameEntry {
    /// Image path relative to the dataset root.
    pub image: PathBuf,
    /// Time of validity in nanoseconds (layout-specific epoch, see `docs/datasets.md`).
    pub stamp_ns: i64,
    /// Sensor depth image relative to the root, when the layout has one and depth was asked for.
    pub depth: Option<PathBuf>,
    /// Ground-truth camera-to-world pose, when known for this frame.
    pub gt: Option<Pose>,
}

/// An indexed dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub layout: Layout,
    pub root: PathBuf,
    /// Calibration of the images as stored.
    pub calib: Calib,
    /// Image size in pixels, from the first image's header.
    pub width: u32,
    pub height: u32,
    pub frames: Vec<FrameEntry>,
    /// Raw depth units per metre (TUM 5000, Replica 6553.5), when depth was asked for.
    pub depth_scale: Option<f64>,
}

/// Options for [`open`].
#[derive(Clone, Debug, PartialEq)]
pub struct OpenOptions {
    /// A `calib.txt` overriding the dataset's own calibration.
    pub calib: Option<PathBuf>,
    /// Frames per second for layouts without time stamps (image folder).
    pub fps: f64,
    /// KITTI ground-truth poses file (12 values per line).
    pub poses: Option<PathBuf>,
    /// Index sensor depth (TUM, Replica); an error for layouts without depth unless
    /// `depth_optional`.
    pub depth: bool,
    /// With `depth`: a layout without sensor depth is not an error (no depth is emitted).
    pub depth_optional: bool,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions {
            calib: None,
            fps: 30.0,
            poses: None,
            depth: false,
            depth_optional: false,
        }
    }
}

/// Max time difference for associating ground truth (and TUM depth) with a frame: 20 ms (TUM).
pub const ASSOC_NS: i64 = 20_000_000;

/// Replica frames are stamped `index / 30` seconds.
pub const REPLICA_FPS: i64 = 30;

/// Detects the layout of `root` (see [`Layout`] for the rules, tried in order).
pub fn detect(root: &Path) -> Result<Layout, ActorError> {
    if !root.is_dir() {
        return Err(ActorError::Io {
            path: root.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "dataset directory does not exist",
            ),
        });
    }
    if root.join("rgb.txt").is_file() {
        return Ok(Layout::Tum);
    }
    if root.join("results").is_dir() {
        return Ok(Layout::Replica);
    }
    if root.join("mav0/cam0/data.csv").is_file() || root.join("cam0/data.csv").is_file() {
        return Ok(Layout::Euroc);
    }
    if (root.join("image_0").is_dir() || root.join("image_2").is_dir())
        && root.join("times.txt").is_file()
    {
        return Ok(Layout::Kitti);
    }
    if !list_images(root)?.is_empty() || ["images", "rgb"].iter().any(|d| root.join(d).is_dir()) {
        return Ok(Layout::Folder);
    }
    Err(ActorError::data(
        root,
        None,
        "unknown dataset layout: expected rgb.txt (TUM), results/ (Replica), mav0/cam0/data.csv \
         (EuRoC), image_0/ or image_2/ with times.txt (KITTI), or image files with calib.txt",
    ))
}

/// Detects the layout and indexes the dataset.
pub fn open(root: &Path, opts: &OpenOptions) -> Result<Dataset, ActorError> {
    let layout = detect(root)?;
    let (calib, frames, depth_scale) = match layout {
        Layout::Tum => tum(root, opts)?,
        Layout::Replica => replica(root, opts)?,
        Layout::Euroc => euroc(root, opts)?,
        Layout::Kitti => kitti(root, opts)?,
        Layout::Folder => folder(root, opts)?,
    };
    if opts.depth && depth_scale.is_none() && !opts.depth_optional {
        return Err(ActorError::data(
            root,
            None,
            format!(
                "param `depth = true` but the {} layout has no sensor depth",
                layout.name()
            ),
        ));
    }
    let Some(first) = frames.first() else {
        return Err(ActorError::data(
            root,
            None,
            format!(
                "empty dataset: the {} layout lists no frames",
                layout.name()
            ),
        ));
    };
    let (width, height) = image_size(&root.join(&first.image))?;
    Ok(Dataset {
        layout,
        root: root.to_path_buf(),
        calib,
        width,
        height,
        frames,
        depth_scale,
    })
}

type Indexed = (Calib, Vec<FrameEntry>, Option<f64>);

/// Width and height from an image file's header (the pixels are not decoded).
pub fn image_size(path: &Path) -> Result<(u32, u32), ActorError> {
    let reader = image::ImageReader::open(path)
        .map_err(|source| ActorError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .with_guessed_format()
        .map_err(|source| ActorError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    reader
        .into_dimensions()
        .map_err(|e| ActorError::data(path, None, format!("cannot read image header: {e}")))
}

fn is_image(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

/// Image files directly in `dir`, sorted by file name.
fn list_images(dir: &Path) -> Result<Vec<PathBuf>, ActorError> {
    let rd = std::fs::read_dir(dir).map_err(|source| ActorError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut v = Vec::new();
    for e in rd {
        let e = e.map_err(|source| ActorError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let p = e.path();
        if p.is_file() && is_image(&p) {
            v.push(p);
        }
    }
    v.sort();
    Ok(v)
}

fn rel(root: &Path, p: &Path) -> PathBuf {
    p.strip_prefix(root).unwrap_or(p).to_path_buf()
}

fn calib_or(root: &Path, opts: &OpenOptions, layout: &str) -> Result<Calib, ActorError> {
    let path = opts.calib.clone().unwrap_or_else(|| root.join("calib.txt"));
    if !path.is_file() && opts.calib.is_none() {
        return Err(ActorError::data(
            root,
            None,
            format!(
                "{layout} dataset has no calib.txt (`fx fy cx cy [k1 k2 p1 p2 [k3]]`); add one or \
                 set the source's `calib` param"
            ),
        ));
    }
    parse_calib(&path, &read_text(&path)?)
}

/// A time-sorted list of stamped poses for nearest-stamp association.
struct Track(Vec<(i64, Pose)>);

impl Track {
    fn new(mut v: Vec<(i64, Pose)>) -> Track {
        v.sort_by_key(|(t, _)| *t);
        Track(v)
    }
    /// The pose nearest to `t` within [`ASSOC_NS`] (ties go to the earlier sample).
    fn nearest(&self, t: i64) -> Option<Pose> {
        let i = self.0.partition_point(|(s, _)| *s < t);
        let mut best: Option<(i64, Pose)> = None;
        for j in [i.wrapping_sub(1), i] {
            if let Some(&(s, p)) = self.0.get(j) {
                let d = (s - t).abs();
                if d <= ASSOC_NS && best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, p));
                }
            }
        }
        best.map(|(_, p)| p)
    }
}

/// Nearest entry of a sorted stamp list within [`ASSOC_NS`].
fn nearest_index(stamps: &[i64], t: i64) -> Option<usize> {
    let i = stamps.partition_point(|s| *s < t);
    [i.wrapping_sub(1), i]
        .into_iter()
        .filter_map(|j| stamps.get(j).map(|s| (j, (s - t).abs())))
        .filter(|(_, d)| *d <= ASSOC_NS)
        .min_by_key(|(_, d)| *d)
        .map(|(j, _)| j)
}

/// `stamp path` lines (TUM rgb.txt / depth.txt); every listed file must exist.
fn stamped_files(root: &Path, name: &str) -> Result<Vec<(i64, PathBuf)>, ActorError> {
    let path = root.join(name);
    let text = read_text(&path)?;
    let mut out = Vec::new();
    for (line, l) in data_lines(&text) {
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() != 2 {
            return Err(ActorError::data(
                &path,
                Some(line),
                format!("expected 2 values (timestamp filename), got {}", toks.len()),
            ));
        }
        let t = stamp_ns(&path, line, toks[0])?;
        let file = PathBuf::from(toks[1]);
        if !root.join(&file).is_file() {
            return Err(ActorError::data(
                &path,
                Some(line),
                format!("listed file {} does not exist", root.join(&file).display()),
            ));
        }
        out.push((t, file));
    }
    Ok(out)
}

fn tum(root: &Path, opts: &OpenOptions) -> Result<Indexed, ActorError> {
    let rgb = stamped_files(root, "rgb.txt")?;
    let calib = calib_or(root, opts, "TUM")?;
    let gt_path = root.join("groundtruth.txt");
    let track = if gt_path.is_file() {
        let text = read_text(&gt_path)?;
        let mut v = Vec::new();
        for (line, l) in data_lines(&text) {
            let toks: Vec<&str> = l.split_whitespace().collect();
            if toks.len() != 8 {
                return Err(ActorError::data(
                    &gt_path,
                    Some(line),
                    format!(
                        "expected 8 values (timestamp tx ty tz qx qy qz qw), got {}",
                        toks.len()
                    ),
                ));
            }
            let t = stamp_ns(&gt_path, line, toks[0])?;
            let x = numbers(&gt_path, line, &toks[1..].join(" "), "pose value")?;
            v.push((
                t,
                pose_tq(&gt_path, line, [x[0], x[1], x[2]], [x[3], x[4], x[5], x[6]])?,
            ));
        }
        Some(Track::new(v))
    } else {
        None
    };
    let depth = if opts.depth {
        let mut d = stamped_files(root, "depth.txt")?;
        d.sort_by_key(|(t, _)| *t);
        Some(d)
    } else {
        None
    };
    let depth_stamps: Vec<i64> = depth.iter().flatten().map(|(t, _)| *t).collect();
    let frames = rgb
        .into_iter()
        .map(|(t, image)| FrameEntry {
            image,
            stamp_ns: t,
            depth: depth
                .as_ref()
                .and_then(|d| nearest_index(&depth_stamps, t).map(|i| d[i].1.clone())),
            gt: track.as_ref().and_then(|tr| tr.nearest(t)),
        })
        .collect();
    Ok((calib, frames, opts.depth.then_some(5000.0)))
}

/// A pose from translation and an xyzw quaternion, refusing a zero quaternion.
fn pose_tq(path: &Path, line: usize, t: [f64; 3], q: [f64; 4]) -> Result<Pose, ActorError> {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n.is_nan() || n <= 1e-6 {
        return Err(ActorError::data(
            path,
            Some(line),
            "quaternion has zero norm",
        ));
    }
    Ok(Pose {
        t,
        q: super::text::normalize_quat(q),
    })
}

/// The trailing decimal digits of a file stem (`frame000123` -> 123).
fn trailing_index(p: &Path) -> Option<(String, u64)> {
    let stem = p.file_stem()?.to_str()?;
    let digits: String = stem
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    let n = digits.parse().ok()?;
    Some((digits, n))
}

fn replica(root: &Path, opts: &OpenOptions) -> Result<Indexed, ActorError> {
    let results = root.join("results");
    let mut imgs: Vec<(u64, String, PathBuf)> = Vec::new();
    for p in list_images(&results)? {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if !name.starts_with("frame") {
            continue;
        }
        let Some((digits, n)) = trailing_index(&p) else {
            return Err(ActorError::data(&p, None, "frame file name has no index"));
        };
        imgs.push((n, digits, p));
    }
    imgs.sort();
    // Calibration: explicit param, then calib.txt, then cam_params.json.
    let json_path = root.join("cam_params.json");
    let mut scale = 6553.5;
    let calib = if opts.calib.is_some() || root.join("calib.txt").is_file() {
        calib_or(root, opts, "Replica")?
    } else if json_path.is_file() {
        let v: serde_json::Value = serde_json::from_str(&read_text(&json_path)?)
            .map_err(|e| ActorError::data(&json_path, Some(e.line()), e.to_string()))?;
        let get = |k: &str| {
            v["camera"][k].as_f64().ok_or_else(|| {
                ActorError::data(&json_path, None, format!("missing number camera.{k}"))
            })
        };
        if let Some(s) = v["camera"]["scale"].as_f64() {
            scale = s;
        }
        let (fx, fy) = (get("fx")?, get("fy")?);
        check_intrinsics(&json_path, None, fx, fy)?;
        Calib {
            fx,
            fy,
            cx: get("cx")?,
            cy: get("cy")?,
            distortion: vec![],
        }
    } else {
        return Err(ActorError::data(
            root,
            None,
            "Replica dataset has neither calib.txt nor cam_params.json",
        ));
    };
    let traj_path = root.join("traj.txt");
    let gts: Vec<Pose> = if traj_path.is_file() {
        let text = read_text(&traj_path)?;
        let mut v = Vec::new();
        for (line, l) in data_lines(&text) {
            let x = numbers(&traj_path, line, l, "pose value")?;
            if x.len() != 16 {
                return Err(ActorError::data(
                    &traj_path,
                    Some(line),
                    format!(
                        "expected 16 values (row-major 4x4 camera-to-world), got {}",
                        x.len()
                    ),
                ));
            }
            v.push(pose_from_matrix(&traj_path, line, &x)?);
        }
        v
    } else {
        vec![]
    };
    let mut frames = Vec::with_capacity(imgs.len());
    for (n, digits, p) in imgs {
        let depth = if opts.depth {
            let d = results.join(format!("depth{digits}.png"));
            if !d.is_file() {
                return Err(ActorError::Io {
                    path: d,
                    source: std::io::Error::new(
                        std::io::ErrorKind::NotFound,
                        "depth image missing",
                    ),
                });
            }
            Some(rel(root, &d))
        } else {
            None
        };
        let stamp_ns = i64::try_from(n)
            .ok()
            .and_then(|n| n.checked_mul(1_000_000_000))
            .map(|v| (v + REPLICA_FPS / 2) / REPLICA_FPS)
            .ok_or_else(|| ActorError::data(&p, None, "frame index too large"))?;
        frames.push(FrameEntry {
            image: rel(root, &p),
            stamp_ns,
            depth,
            gt: usize::try_from(n).ok().and_then(|i| gts.get(i).copied()),
        });
    }
    Ok((calib, frames, opts.depth.then_some(scale)))
}

/// The bracketed list after `key:` in a YAML file (`intrinsics: [458.6, 457.3, 367.2, 248.3]`),
/// possibly spanning lines; searched from byte `from`. Returns the values and the 1-based line.
fn yaml_list(
    path: &Path,
    text: &str,
    key: &str,
    from: usize,
) -> Result<(Vec<f64>, usize), ActorError> {
    let pat = format!("{key}:");
    let Some(pos) = text[from..].find(&pat).map(|p| p + from) else {
        return Err(ActorError::data(path, None, format!("missing `{key}`")));
    };
    let line = text[..pos].matches('\n').count() + 1;
    let rest = &text[pos + pat.len()..];
    let (Some(open), Some(close)) = (rest.find('['), rest.find(']')) else {
        return Err(ActorError::data(
            path,
            Some(line),
            format!("`{key}` is not a [list]"),
        ));
    };
    if close < open {
        return Err(ActorError::data(
            path,
            Some(line),
            format!("`{key}` is not a [list]"),
        ));
    }
    Ok((numbers(path, line, &rest[open + 1..close], key)?, line))
}

fn euroc(root: &Path, opts: &OpenOptions) -> Result<Indexed, ActorError> {
    let mav = if root.join("mav0/cam0/data.csv").is_file() {
        root.join("mav0")
    } else {
        root.to_path_buf()
    };
    let cam = mav.join("cam0");
    let yaml_path = cam.join("sensor.yaml");
    let yaml = read_text(&yaml_path)?;
    let calib = if opts.calib.is_some() {
        calib_or(root, opts, "EuRoC")?
    } else {
        let (k, line) = yaml_list(&yaml_path, &yaml, "intrinsics", 0)?;
        if k.len() != 4 {
            return Err(ActorError::data(
                &yaml_path,
                Some(line),
                format!("expected 4 intrinsics (fu fv cu cv), got {}", k.len()),
            ));
        }
        check_intrinsics(&yaml_path, Some(line), k[0], k[1])?;
        let (d, line) = yaml_list(&yaml_path, &yaml, "distortion_coefficients", 0)?;
        if !matches!(d.len(), 0 | 4 | 5) {
            return Err(ActorError::data(
                &yaml_path,
                Some(line),
                format!("expected 4 or 5 distortion coefficients, got {}", d.len()),
            ));
        }
        Calib {
            fx: k[0],
            fy: k[1],
            cx: k[2],
            cy: k[3],
            distortion: d,
        }
    };
    // Body-to-sensor extrinsics (camera pose in the IMU/body frame), row-major 4x4.
    let t_bs = match yaml.find("T_BS:") {
        Some(p) => {
            let (v, line) = yaml_list(&yaml_path, &yaml, "data", p)?;
            if v.len() != 16 {
                return Err(ActorError::data(
                    &yaml_path,
                    Some(line),
                    format!("T_BS: expected 16 values, got {}", v.len()),
                ));
            }
            pose_from_matrix(&yaml_path, line, &v)?
        }
        None => Pose::IDENTITY,
    };
    let csv_path = cam.join("data.csv");
    let text = read_text(&csv_path)?;
    let mut frames = Vec::new();
    for (line, l) in data_lines(&text) {
        let toks: Vec<&str> = l.split(',').map(str::trim).collect();
        if toks.len() != 2 {
            return Err(ActorError::data(
                &csv_path,
                Some(line),
                format!(
                    "expected 2 values (timestamp [ns], filename), got {}",
                    toks.len()
                ),
            ));
        }
        let t: i64 = toks[0].parse().map_err(|_| {
            ActorError::data(
                &csv_path,
                Some(line),
                format!("`{}` is not a time stamp in ns", toks[0]),
            )
        })?;
        let img = cam.join("data").join(toks[1]);
        if !img.is_file() {
            return Err(ActorError::data(
                &csv_path,
                Some(line),
                format!("listed file {} does not exist", img.display()),
            ));
        }
        frames.push(FrameEntry {
            image: rel(root, &img),
            stamp_ns: t,
            depth: None,
            gt: None,
        });
    }
    let gt_path = mav.join("state_groundtruth_estimate0/data.csv");
    if gt_path.is_file() {
        let text = read_text(&gt_path)?;
        let mut v = Vec::new();
        let (rbs, tbs) = (quat_to_rot(t_bs.q), t_bs.t);
        for (line, l) in data_lines(&text) {
            let toks: Vec<&str> = l.split(',').map(str::trim).collect();
            if toks.len() < 8 {
                return Err(ActorError::data(
                    &gt_path,
                    Some(line),
                    format!(
                        "expected at least 8 values (timestamp px py pz qw qx qy qz ...), got {}",
                        toks.len()
                    ),
                ));
            }
            let t: i64 = toks[0].parse().map_err(|_| {
                ActorError::data(
                    &gt_path,
                    Some(line),
                    format!("`{}` is not a time stamp in ns", toks[0]),
                )
            })?;
            let x = numbers(&gt_path, line, &toks[1..8].join(" "), "pose value")?;
            let body = pose_tq(&gt_path, line, [x[0], x[1], x[2]], [x[4], x[5], x[6], x[3]])?;
            // Camera pose: T_W_cam = T_W_body * T_body_cam.
            let rwb = quat_to_rot(body.q);
            let mut r = [[0.0; 3]; 3];
            let mut tc = body.t;
            for i in 0..3 {
                for j in 0..3 {
                    r[i][j] = (0..3).map(|k| rwb[i][k] * rbs[k][j]).sum();
                }
                tc[i] += (0..3).map(|k| rwb[i][k] * tbs[k]).sum::<f64>();
            }
            v.push((
                t,
                Pose {
                    t: tc,
                    q: rot_to_quat(&r),
                },
            ));
        }
        let track = Track::new(v);
        for f in &mut frames {
            f.gt = track.nearest(f.stamp_ns);
        }
    }
    Ok((calib, frames, None))
}

fn kitti(root: &Path, opts: &OpenOptions) -> Result<Indexed, ActorError> {
    let (dir, pname) = if root.join("image_0").is_dir() {
        ("image_0", "P0:")
    } else {
        ("image_2", "P2:")
    };
    let imgs = list_images(&root.join(dir))?;
    let calib = if opts.calib.is_some() {
        calib_or(root, opts, "KITTI")?
    } else {
        let path = root.join("calib.txt");
        let text = read_text(&path)?;
        let Some((line, l)) = data_lines(&text).find(|(_, l)| l.starts_with(pname)) else {
            return Err(ActorError::data(
                &path,
                None,
                format!("no `{pname}` line (camera of {dir})"),
            ));
        };
        let v = numbers(&path, line, &l[pname.len()..], "projection value")?;
        if v.len() != 12 {
            return Err(ActorError::data(
                &path,
                Some(line),
                format!(
                    "expected 12 values (row-major 3x4 projection), got {}",
                    v.len()
                ),
            ));
        }
        check_intrinsics(&path, Some(line), v[0], v[5])?;
        Calib {
            fx: v[0],
            fy: v[5],
            cx: v[2],
            cy: v[6],
            distortion: vec![],
        }
    };
    let times_path = root.join("times.txt");
    let text = read_text(&times_path)?;
    let mut stamps = Vec::new();
    for (line, l) in data_lines(&text) {
        let s = number(&times_path, line, l, "time stamp")?;
        stamps.push((s * 1e9).round() as i64);
    }
    if stamps.len() != imgs.len() {
        return Err(ActorError::data(
            &times_path,
            None,
            format!(
                "lists {} time stamps for {} images in {dir}/",
                stamps.len(),
                imgs.len()
            ),
        ));
    }
    let seq = root.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let poses_path = opts.poses.clone().or_else(|| {
        [
            root.join("poses.txt"),
            root.join("poses").join(format!("{seq}.txt")),
            root.join("../../poses").join(format!("{seq}.txt")),
        ]
        .into_iter()
        .find(|p| p.is_file())
    });
    let mut gts = Vec::new();
    if let Some(path) = &poses_path {
        let text = read_text(path)?;
        for (line, l) in data_lines(&text) {
            let x = numbers(path, line, l, "pose value")?;
            if x.len() != 12 {
                return Err(ActorError::data(
                    path,
                    Some(line),
                    format!(
                        "expected 12 values (row-major 3x4 camera-to-world), got {}",
                        x.len()
                    ),
                ));
            }
            gts.push(pose_from_matrix(path, line, &x)?);
        }
    }
    let frames = imgs
        .iter()
        .zip(stamps)
        .enumerate()
        .map(|(i, (p, t))| FrameEntry {
            image: rel(root, p),
            stamp_ns: t,
            depth: None,
            gt: gts.get(i).copied(),
        })
        .collect();
    Ok((calib, frames, None))
}

fn folder(root: &Path, opts: &OpenOptions) -> Result<Indexed, ActorError> {
    let mut imgs = list_images(root)?;
    if imgs.is_empty() {
        for d in ["images", "rgb"] {
            if root.join(d).is_dir() {
                imgs = list_images(&root.join(d))?;
                break;
            }
        }
    }
    let calib = calib_or(root, opts, "image folder")?;
    if !(opts.fps.is_finite() && opts.fps > 0.0) {
        return Err(ActorError::failed(format!(
            "param `fps` must be positive, got {}",
            opts.fps
        )));
    }
    let frames = imgs
        .iter()
        .enumerate()
        .map(|(i, p)| FrameEntry {
            image: rel(root, p),
            stamp_ns: (i as f64 * 1e9 / opts.fps).round() as i64,
            depth: None,
            gt: None,
        })
        .collect();
    Ok((calib, frames, None))
}
