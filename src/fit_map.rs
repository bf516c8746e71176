//! `hislam fit-map`: fits a 3D Gaussian map to posed images ("known poses + 3DGS", the paper's
//! baseline, and a way to test the mapper in isolation).
//!
//! Reads a dataset with the `source.dataset` readers, decodes the images, takes camera-to-world
//! poses from the dataset's ground truth or a TUM trajectory (associated by time stamp), GT depth
//! when asked (metres), undistorts and downscales, then runs [`hislam_splat::train::fit_map`]
//! (CPU rasterizer) or, with `--backend gpu` and the `gpu` cargo feature,
//! `hislam_splat::train::fit_map_gpu` (WGSL rasterizer) and writes `DIR/map.ply` (INRIA layout)
//! and `DIR/metrics.json`.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, anyhow, bail};
use clap::{Args, ValueEnum};
use hislam_actors::decode::decode_rgb8;
use hislam_actors::source::layouts::ASSOC_NS;
use hislam_actors::source::text::quat_to_rot;
use hislam_actors::source::{Dataset, OpenOptions, decode_depth, open};
use hislam_image::{Distortion, Intrinsics, UndistortMap, resize_bilinear_f32, scale_intrinsics};
use hislam_msgs::Pose;
use hislam_splat::RenderCamera;
use hislam_splat::init::InitOptions;
use hislam_splat::train::{FitConfig, FitMetrics, TrainView, fit_map};

/// Where the poses come from.
#[derive(Clone, Debug, PartialEq)]
pub enum PoseSource {
    /// The dataset's own ground truth.
    Gt,
    /// A TUM trajectory file (`stamp tx ty tz qx qy qz qw`, camera-to-world, seconds).
    Tum(PathBuf),
}

impl std::str::FromStr for PoseSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "gt" {
            Ok(PoseSource::Gt)
        } else if s.is_empty() {
            Err("expected `gt` or a TUM trajectory file".into())
        } else {
            Ok(PoseSource::Tum(PathBuf::from(s)))
        }
    }
}

/// Depth supervision and initialisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DepthSource {
    /// The dataset's sensor / rendered depth (TUM, Replica).
    Gt,
    /// No depth: random initial depths, colour loss only.
    None,
}

/// Rasterizer backend of the training steps (the final evaluation always renders on the CPU).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Backend {
    /// The CPU reference kernels (`hislam_splat::cpu`).
    Cpu,
    /// The WGSL kernels on the first wgpu adapter (needs the `gpu` cargo feature).
    Gpu,
}

/// Arguments of `hislam fit-map`.
#[derive(Args, Clone, Debug)]
pub struct FitMapArgs {
    /// Poses: `gt` (the dataset's ground truth) or a TUM trajectory file (camera-to-world).
    #[arg(long)]
    pub poses: PoseSource,
    /// Depth: `gt` (dataset depth, metres) or `none` (random initial depths).
    #[arg(long, value_enum, default_value = "gt")]
    pub depth: DepthSource,
    /// Optimisation steps in total.
    #[arg(long, default_value_t = 300)]
    pub iters: u64,
    #[arg(long, value_enum, default_value = "cpu")]
    pub backend: Backend,
    /// Downscale factor of the images (0 < F <= 1; intrinsics are scaled with them).
    #[arg(long, conflicts_with = "width")]
    pub scale: Option<f64>,
    /// Target width in pixels (height keeps the aspect ratio).
    #[arg(long)]
    pub width: Option<u32>,
    /// Use N frames spread evenly over the posed frames (default: all).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Every k-th used frame seeds Gaussians from its depth (default: about 4 seeding frames).
    #[arg(long)]
    pub seed_every: Option<usize>,
    /// Keep 1 of this many valid pixels of a seeding frame as initial Gaussians.
    #[arg(long, default_value_t = 2)]
    pub init_downsample: u32,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Screen-space low-pass dilation of the rasterizer, px² (`RenderOptions::dilation_px2`):
    /// 0.3 is INRIA's 3DGS (what splat viewers render), 0 the HI-SLAM2 reference rasterizer.
    #[arg(long, default_value_t = 0.3)]
    pub dilation: f32,
    /// Also write `DIR/views/`: per training view the target image and hislam's render of the
    /// final map (`NNNNNN_gt.npy`, `NNNNNN_hislam.npy`, float32 H x W x 3, linear RGB) and
    /// `views.json` (size, intrinsics, world-to-camera pose of each), for
    /// `tools/ply_check.py`.
    #[arg(long)]
    pub views: bool,
    /// Output directory: map.ply (the fitted Gaussians, INRIA 3DGS layout with anchors, in the
    /// poses' world frame), metrics.json (PSNR/SSIM, depth L1, timings) and, with --views,
    /// views/ (per view the target and hislam's render as float32 .npy, views.json).
    #[arg(long)]
    pub out: PathBuf,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// The dataset directory.
    pub input: PathBuf,
}

/// Largest relative spread of the depth taps of one resampled pixel (beyond: invalid).
const DEPTH_SPREAD: f32 = 0.02;

/// Runs `hislam fit-map`; returns the metrics it wrote.
pub fn run(a: &FitMapArgs) -> anyhow::Result<FitMetrics> {
    let started = Instant::now();
    if a.iters == 0 {
        bail!("--iters must be at least 1 (got 0)");
    }
    if !cfg!(feature = "gpu") && a.backend == Backend::Gpu {
        bail!(
            "--backend gpu is not available in this build: rebuild with `cargo build --release \
             --features gpu` (the WGSL rasterizer on wgpu) or use --backend cpu"
        );
    }
    // Open the device before reading any data, so that a missing adapter fails fast.
    #[cfg(feature = "gpu")]
    let gpu_ctx = match a.backend {
        Backend::Gpu => {
            Some(hislam_splat::gpu::Context::new().map_err(|e| anyhow!("--backend gpu: {e}"))?)
        }
        Backend::Cpu => None,
    };
    if let Some(s) = a.scale
        && !(s > 0.0 && s <= 1.0)
    {
        bail!("--scale must be in (0, 1], got {s}");
    }
    if a.width == Some(0) {
        bail!("--width must be positive");
    }
    if a.frames == Some(0) {
        bail!("--frames must be at least 1");
    }
    if a.init_downsample == 0 {
        bail!("--init-downsample must be at least 1");
    }
    if !(a.dilation >= 0.0 && a.dilation.is_finite()) {
        bail!(
            "--dilation must be a finite value >= 0 (px²), got {}",
            a.dilation
        );
    }
    let want_depth = a.depth == DepthSource::Gt;
    let opts = OpenOptions {
        depth: want_depth,
        ..OpenOptions::default()
    };
    let ds = open(&a.input, &opts)
        .with_context(|| format!("cannot open dataset {}", a.input.display()))?;
    let poses = frame_poses(&ds, &a.poses)?;
    let mut posed: Vec<(usize, Pose)> = poses
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.map(|p| (i, p)))
        .collect();
    if want_depth {
        posed.retain(|(i, _)| ds.frames[*i].depth.is_some());
        if posed.is_empty() {
            bail!(
                "{}: no posed frame has an associated depth image (try --depth none)",
                a.input.display()
            );
        }
    }
    let used = spread(&posed, a.frames);
    let (w0, h0) = (ds.width as usize, ds.height as usize);
    let (w1, h1) = match (a.scale, a.width) {
        (Some(s), _) => (
            ((w0 as f64 * s).round() as usize).max(1),
            ((h0 as f64 * s).round() as usize).max(1),
        ),
        (None, Some(w)) => {
            let w = w as usize;
            if w > w0 {
                bail!("--width {w} is larger than the images ({w0})");
            }
            (w, ((h0 * w) as f64 / w0 as f64).round().max(1.0) as usize)
        }
        (None, None) => (w0, h0),
    };
    let k0 = Intrinsics {
        fx: ds.calib.fx,
        fy: ds.calib.fy,
        cx: ds.calib.cx,
        cy: ds.calib.cy,
    };
    let dist = Distortion::from_coeffs(&ds.calib.distortion)
        .map_err(|e| anyhow!("{}: calibration: {e}", ds.root.display()))?;
    let umap = if dist.is_zero() {
        None
    } else {
        Some(
            UndistortMap::new(k0, &dist, w0, h0)
                .map_err(|e| anyhow!("{}: undistortion: {e}", ds.root.display()))?,
        )
    };
    let k1 = scale_intrinsics(k0, (w0, h0), (w1, h1));
    let mut views = Vec::with_capacity(used.len());
    for &(i, pose) in &used {
        views.push(load_view(&ds, i, &pose, umap.as_ref(), (w1, h1), k1)?);
    }
    let n_seed = a
        .seed_every
        .unwrap_or_else(|| views.len().div_ceil(4).max(1));
    let mut train = hislam_splat::train::TrainConfig::default();
    train.render.dilation_px2 = a.dilation;
    let kept_views = if a.views { views.clone() } else { Vec::new() };
    let cfg = FitConfig {
        train,
        iterations: a.iters,
        seed_every: n_seed,
        seed: a.seed,
        init: InitOptions {
            downsample: a.init_downsample,
            adaptive_point_size: false,
            ..InitOptions::default()
        },
        par: hislam_actors::map::par(std::thread::available_parallelism().map_or(1, |n| n.get())),
        ..FitConfig::default()
    };
    let show = !a.quiet && std::io::stderr().is_terminal();
    let bar = if show {
        indicatif::ProgressBar::new(a.iters)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let progress = |it: u64, s: &hislam_splat::train::StepStats| {
        bar.set_position(it);
        bar.set_message(format!("{:.2} dB", s.psnr));
    };
    #[cfg(feature = "gpu")]
    let (fitted, adapter) = match &gpu_ctx {
        Some(ctx) => (
            hislam_splat::train::fit_map_gpu(views, &cfg, ctx, progress),
            Some(ctx.adapter_name().to_string()),
        ),
        None => (fit_map(views, &cfg, progress), None),
    };
    #[cfg(not(feature = "gpu"))]
    let (fitted, adapter): (_, Option<String>) = (fit_map(views, &cfg, progress), None);
    let (g, m) = fitted.map_err(|e| anyhow!("fit-map: {e}"))?;
    bar.finish_and_clear();
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create output directory {}", a.out.display()))?;
    let ply_path = a.out.join("map.ply");
    let ply = hislam_splat::ply::encode_ply(&g, true).map_err(|e| anyhow!("map.ply: {e}"))?;
    std::fs::write(&ply_path, ply).with_context(|| format!("writing {}", ply_path.display()))?;
    if a.views {
        write_views(&a.out, &g, &kept_views, &used, &cfg)?;
    }
    let seconds = started.elapsed().as_secs_f64();
    let json = serde_json::json!({
        "psnr": m.psnr,
        "psnr_reference": m.psnr_reference,
        "ssim": m.ssim,
        "depth_l1_m": m.depth_l1_m,
        "iterations": m.iterations,
        "gaussians": m.gaussians,
        "seconds": seconds,
        "settings": {
            "input": a.input.display().to_string(),
            "layout": ds.layout.name(),
            "poses": match &a.poses {
                PoseSource::Gt => "gt".to_string(),
                PoseSource::Tum(p) => p.display().to_string(),
            },
            "depth": want_depth,
            "backend": match a.backend {
                Backend::Cpu => "cpu",
                Backend::Gpu => "gpu",
            },
            "adapter": adapter,
            "frames": used.iter().map(|(i, _)| *i).collect::<Vec<_>>(),
            "width": w1,
            "height": h1,
            "fx": k1.fx, "fy": k1.fy, "cx": k1.cx, "cy": k1.cy,
            "undistorted": umap.is_some(),
            "seed_every": n_seed,
            "init_downsample": a.init_downsample,
            "seed": a.seed,
            "dilation_px2": a.dilation,
        },
    });
    let mpath = a.out.join("metrics.json");
    let text = serde_json::to_string_pretty(&json).context("metrics.json")?;
    std::fs::write(&mpath, text + "\n").with_context(|| format!("writing {}", mpath.display()))?;
    if !a.quiet {
        eprintln!(
            "fit-map: {} views {w1}x{h1}, {} steps: PSNR {:.2} dB, SSIM {:.4}{}, {} Gaussians, \
             {seconds:.1} s -> {}",
            used.len(),
            m.iterations,
            m.psnr,
            m.ssim,
            m.depth_l1_m
                .map(|d| format!(", depth L1 {:.2} cm", d * 100.0))
                .unwrap_or_default(),
            m.gaussians,
            a.out.display()
        );
    }
    Ok(m)
}

/// Writes `dir/views/`: `views.json` and, per view, the target and hislam's render of `g`
/// (CPU reference renderer, the fit's render options) as float32 `.npy` (H x W x 3).
fn write_views(
    dir: &std::path::Path,
    g: &hislam_splat::Gaussians,
    views: &[TrainView],
    used: &[(usize, Pose)],
    cfg: &FitConfig,
) -> anyhow::Result<()> {
    let vdir = dir.join("views");
    std::fs::create_dir_all(&vdir).with_context(|| format!("cannot create {}", vdir.display()))?;
    let opts = &cfg.train.render;
    let mut list = Vec::with_capacity(views.len());
    for (v, (frame, _)) in views.iter().zip(used) {
        let c = &v.camera;
        let (out, _) = hislam_splat::cpu::forward_with(g, c, opts, cfg.par)
            .map_err(|e| anyhow!("rendering view {frame}: {e}"))?;
        let shape = [c.height as usize, c.width as usize, 3];
        let (gt, render) = (
            format!("{frame:06}_gt.npy"),
            format!("{frame:06}_hislam.npy"),
        );
        for (name, data) in [(&gt, &v.rgb), (&render, &out.color)] {
            let p = vdir.join(name);
            std::fs::write(&p, npy_f32(&shape, data))
                .with_context(|| format!("writing {}", p.display()))?;
        }
        list.push(serde_json::json!({
            "frame": frame,
            "width": c.width, "height": c.height,
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "rot_cw": c.rot_cw, "t_cw": c.t_cw,
            "gt": gt, "hislam": render,
        }));
    }
    let json = serde_json::json!({
        "ply": "../map.ply",
        "convention": "T_cw world-to-camera, OpenCV axes (x right, y down, z forward); pixel \
            (x, y) is the ray through ((x - cx) / fx, (y - cy) / fy, 1) (pixel centres at integers); \
            images linear RGB in [0, 1], H x W x 3 float32",
        "render_options": {
            "near": opts.near, "alpha_max": opts.alpha_max, "alpha_min": opts.alpha_min,
            "transmittance_min": opts.transmittance_min, "fov_clamp": opts.fov_clamp,
            "background": opts.background, "dilation_px2": opts.dilation_px2,
        },
        "views": list,
    });
    let p = vdir.join("views.json");
    let text = serde_json::to_string_pretty(&json).context("views.json")?;
    std::fs::write(&p, text + "\n").with_context(|| format!("writing {}", p.display()))?;
    Ok(())
}

/// A float32 little-endian `.npy` file (format 1.0, C order) of `data` with `shape`.
fn npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({},), }}",
        dims.join(", ")
    );
    // Magic (6) + version (2) + length (2) + header, padded with spaces to a multiple of 64,
    // ending in a newline.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + 4 * data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// The camera-to-world pose of every dataset frame, if known.
pub(crate) fn frame_poses(ds: &Dataset, src: &PoseSource) -> anyhow::Result<Vec<Option<Pose>>> {
    match src {
        PoseSource::Gt => {
            let p: Vec<Option<Pose>> = ds.frames.iter().map(|f| f.gt).collect();
            if p.iter().all(Option::is_none) {
                bail!(
                    "--poses gt: the {} dataset {} has no ground-truth poses (pass a TUM \
                     trajectory file instead)",
                    ds.layout.name(),
                    ds.root.display()
                );
            }
            Ok(p)
        }
        PoseSource::Tum(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read trajectory {}", path.display()))?;
            let traj = hislam_geom::tum::parse(&text)
                .map_err(|e| anyhow!("{}:{}: {}", path.display(), e.line, e.reason))?;
            let stamps: Vec<i64> = traj
                .iter()
                .map(|p| (p.stamp * 1e9).round() as i64)
                .collect();
            let out: Vec<Option<Pose>> = ds
                .frames
                .iter()
                .map(|f| {
                    nearest(&stamps, f.stamp_ns).map(|j| {
                        let p = &traj[j].pose;
                        let c = p.rot.quaternion().coords;
                        Pose {
                            t: [p.t[0], p.t[1], p.t[2]],
                            q: [c[0], c[1], c[2], c[3]],
                        }
                    })
                })
                .collect();
            let matched = out.iter().filter(|p| p.is_some()).count();
            let need = ds.frames.len().div_ceil(2).max(1);
            if matched < need {
                bail!(
                    "{}: only {matched} of {} frames have a trajectory pose within {} ms of \
                     their stamp (need at least {need}); is it the trajectory of {}?",
                    path.display(),
                    ds.frames.len(),
                    ASSOC_NS / 1_000_000,
                    ds.root.display()
                );
            }
            Ok(out)
        }
    }
}

/// Index of the stamp in sorted `stamps` nearest to `t`, within [`ASSOC_NS`].
fn nearest(stamps: &[i64], t: i64) -> Option<usize> {
    let i = stamps.partition_point(|&s| s < t);
    [i.checked_sub(1), (i < stamps.len()).then_some(i)]
        .into_iter()
        .flatten()
        .min_by_key(|&j| (stamps[j] - t).abs())
        .filter(|&j| (stamps[j] - t).abs() <= ASSOC_NS)
}

/// `n` items spread evenly over `v` (first item kept), or all of them.
pub(crate) fn spread<T: Copy>(v: &[T], n: Option<usize>) -> Vec<T> {
    match n {
        Some(n) if n < v.len() => (0..n).map(|k| v[k * v.len() / n]).collect(),
        _ => v.to_vec(),
    }
}

/// Decodes, undistorts and resizes frame `i` into a training view with `T_cw`.
fn load_view(
    ds: &Dataset,
    i: usize,
    pose: &Pose,
    umap: Option<&UndistortMap>,
    (w1, h1): (usize, usize),
    k1: Intrinsics,
) -> anyhow::Result<TrainView> {
    let entry = &ds.frames[i];
    let path = ds.root.join(&entry.image);
    let format = match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("jpg" | "jpeg") => "jpeg",
        Some("png") => "png",
        _ => bail!("{}: not a .jpg/.jpeg/.png image", path.display()),
    };
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let img = decode_rgb8(format, &bytes, &path.display().to_string())?;
    let (w0, h0) = (ds.width as usize, ds.height as usize);
    if (img.width as usize, img.height as usize) != (w0, h0) {
        bail!(
            "{}: image is {}x{}, the dataset's first image is {w0}x{h0}",
            path.display(),
            img.width,
            img.height
        );
    }
    let rgb8 = match umap {
        Some(m) => m
            .apply_u8(&img.data, 3)
            .map_err(|e| anyhow!("{}: undistortion: {e}", path.display()))?,
        None => img.data.into_vec(),
    };
    let rgbf: Vec<f32> = rgb8.iter().map(|&v| f32::from(v) / 255.0).collect();
    let rgb = if (w1, h1) == (w0, h0) {
        rgbf
    } else {
        resize_bilinear_f32(&rgbf, w0, h0, 3, w1, h1)
            .map_err(|e| anyhow!("{}: resize: {e}", path.display()))?
    };
    let depth = match (&entry.depth, ds.depth_scale) {
        (Some(dp), Some(scale)) => {
            let dpath = ds.root.join(dp);
            let b =
                std::fs::read(&dpath).with_context(|| format!("reading {}", dpath.display()))?;
            let d = decode_depth(&dpath, &b, scale)?;
            if (d.width as usize, d.height as usize) != (w0, h0) {
                bail!(
                    "{}: depth is {}x{}, the RGB images are {w0}x{h0}",
                    dpath.display(),
                    d.width,
                    d.height
                );
            }
            let d = match umap {
                Some(m) => undistort_depth(&d.data, m),
                None => d.data.into_vec(),
            };
            Some(resize_depth(&d, (w0, h0), (w1, h1)))
        }
        _ => None,
    };
    let camera = camera_of(pose, (w1, h1), k1)
        .ok_or_else(|| anyhow!("frame {}: pose is not finite", entry.image.display()))?;
    Ok(TrainView {
        camera,
        rgb,
        depth,
        normal_prior: None,
    })
}

/// The render camera of a camera-to-world `pose` (world units) with intrinsics `k` (pixels) for
/// `w x h` images: `T_cw` is the inverse of the pose. `None` when the pose is not finite.
pub(crate) fn camera_of(
    pose: &Pose,
    (w, h): (usize, usize),
    k: Intrinsics,
) -> Option<RenderCamera> {
    let r = quat_to_rot(pose.q);
    let mut rot_cw = [[0.0f32; 3]; 3];
    let mut t_cw = [0.0f32; 3];
    for row in 0..3 {
        for col in 0..3 {
            rot_cw[row][col] = r[col][row] as f32;
        }
        t_cw[row] = -(0..3).map(|c| r[c][row] * pose.t[c]).sum::<f64>() as f32;
    }
    if !(rot_cw.iter().flatten().chain(&t_cw)).all(|v| v.is_finite()) {
        return None;
    }
    Some(RenderCamera {
        width: w as u32,
        height: h as u32,
        fx: k.fx as f32,
        fy: k.fy as f32,
        cx: k.cx as f32,
        cy: k.cy as f32,
        rot_cw,
        t_cw,
    })
}

/// Undistorts a depth image by nearest-neighbour lookup (no mixing across edges; 0 outside).
fn undistort_depth(src: &[f32], m: &UndistortMap) -> Vec<f32> {
    let (w, h) = (m.width as i64, m.height as i64);
    m.map
        .iter()
        .map(|&[u, v]| {
            let (x, y) = (u.round() as i64, v.round() as i64);
            if u.is_finite() && v.is_finite() && (0..w).contains(&x) && (0..h).contains(&y) {
                src[(y * w + x) as usize]
            } else {
                0.0
            }
        })
        .collect()
}

/// Resamples depth (metres, 0 = invalid) from `w0 x h0` to `w1 x h1` with the half-pixel
/// bilinear mapping of the colour resize; a pixel whose taps include an invalid depth or spread
/// by more than [`DEPTH_SPREAD`] (a depth edge) is invalid.
fn resize_depth(src: &[f32], (w0, h0): (usize, usize), (w1, h1): (usize, usize)) -> Vec<f32> {
    if (w0, h0) == (w1, h1) {
        return src.to_vec();
    }
    let taps = |d: usize, s: usize, n: usize| {
        let x = ((d as f64 + 0.5) * s as f64 / n as f64 - 0.5).clamp(0.0, (s - 1) as f64);
        let x0 = x.floor() as usize;
        let x1 = (x0 + 1).min(s - 1);
        (x0, x1, (x - x0 as f64) as f32)
    };
    let mut out = vec![0.0f32; w1 * h1];
    for y in 0..h1 {
        let (y0, y1, b) = taps(y, h0, h1);
        for x in 0..w1 {
            let (x0, x1, a) = taps(x, w0, w1);
            let v = [
                (src[y0 * w0 + x0], (1.0 - a) * (1.0 - b)),
                (src[y0 * w0 + x1], a * (1.0 - b)),
                (src[y1 * w0 + x0], (1.0 - a) * b),
                (src[y1 * w0 + x1], a * b),
            ];
            let used = v.iter().filter(|(_, w)| *w > 0.0);
            let (mut lo, mut hi, mut acc, mut bad) = (f32::INFINITY, 0.0f32, 0.0f32, false);
            for &(d, wgt) in used {
                if !(d.is_finite() && d > 0.0) {
                    bad = true;
                }
                lo = lo.min(d);
                hi = hi.max(d);
                acc += d * wgt;
            }
            out[y * w1 + x] = if bad || hi - lo > DEPTH_SPREAD * lo {
                0.0
            } else {
                acc
            };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_resize_keeps_planes_and_drops_edges() {
        // 4x2 -> 2x1: each output averages a 2x2 block.
        let src = [1.0, 1.0, 2.0, 4.0, 1.0, 1.0, 2.0, 4.0];
        let out = resize_depth(&src, (4, 2), (2, 1));
        assert_eq!(out[0], 1.0);
        assert_eq!(out[1], 0.0, "a depth edge must be invalid");
        let src = [1.0, 0.0, 1.0, 1.0];
        assert_eq!(resize_depth(&src, (2, 2), (1, 1)), vec![0.0]);
    }

    #[test]
    fn nearest_stamp_within_tolerance() {
        let s = [0, 100_000_000, 200_000_000];
        assert_eq!(nearest(&s, 95_000_000), Some(1));
        assert_eq!(nearest(&s, 150_000_000), None);
        assert_eq!(nearest(&s, 210_000_000), Some(2));
        assert_eq!(nearest(&[], 0), None);
    }

    #[test]
    fn spread_picks_evenly() {
        let v: Vec<usize> = (0..20).collect();
        assert_eq!(spread(&v, Some(4)), vec![0, 5, 10, 15]);
        assert_eq!(spread(&v, None).len(), 20);
    }
}
