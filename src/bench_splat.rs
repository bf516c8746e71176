//! `hislam bench splat`: the CPU splatting kernels (forward + backward, `hislam_splat::cpu`) on a
//! real fitted map, rendered from its training views, against the synthetic benchmark scene
//! (`hislam_splat::synthetic::random_scene`) with the same number of Gaussians and the same camera
//! size and intrinsics, measured in the same run, on one thread and on every core. Prints the
//! medians, the (pixel, Gaussian) pairs evaluated per pixel and the real-time budget of the
//! issue-4 target (10 mapping iterations per keyframe at the tracker's keyframe rate).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, anyhow, bail};
use clap::Args;
use hislam_actors::source::{OpenOptions, open};
use hislam_image::Intrinsics;
use hislam_splat::cpu::{Par, backward_with, forward_with};
use hislam_splat::synthetic::{at_origin, bench_camera, random_output_grads, random_scene};
use hislam_splat::{Gaussians, OutputGrads, RenderCamera, RenderOptions};

use crate::fit_map::{Backend, PoseSource, camera_of, frame_poses, spread};

/// Options of `hislam bench splat`.
#[derive(Args, Clone, Debug)]
pub struct SplatArgs {
    /// A `hislam fit-map` output directory (`map.ply` and `metrics.json`, whose settings give the
    /// dataset, poses, frames, image size and intrinsics of the training views). Without it only
    /// the synthetic scene is measured, at 616x344 with `--gaussians` Gaussians.
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// The dataset directory, when it is not where `metrics.json` says (`settings.input`).
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Gaussians of the synthetic scene when no `--map` is given (with a map: the map's count).
    #[arg(long, default_value_t = 200_000)]
    pub gaussians: usize,
    /// Kernels to measure, comma-separated: `cpu` (1 thread and every core), `gpu` (the WGSL
    /// kernels on the first wgpu adapter; needs a build with `--features gpu`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "cpu")]
    pub backends: Vec<Backend>,
    /// Training views to render, spread evenly over the map's frames.
    #[arg(long, default_value_t = 5)]
    pub views: usize,
    /// Repetitions per view and thread count (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Keyframes per second of video the tracker takes (TUM fr1/rpy: 200 keyframes in 24.1 s,
    /// `hislam bench tracking`), for the real-time budget.
    #[arg(long, default_value_t = 8.3)]
    pub keyframes_per_s: f64,
    /// Mapping iterations per keyframe (spec 10.8: 10), for the real-time budget.
    #[arg(long, default_value_t = 10)]
    pub iters_per_keyframe: u32,
}

/// What `metrics.json` of a fit-map run says about its views.
struct MapViews {
    input: PathBuf,
    poses: PoseSource,
    frames: Vec<usize>,
    size: (usize, usize),
    k: Intrinsics,
}

fn read_settings(dir: &Path) -> anyhow::Result<MapViews> {
    let path = dir.join("metrics.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let s = &v["settings"];
    let field = |k: &str| {
        s.get(k)
            .ok_or_else(|| anyhow!("{}: settings.{k} is missing", path.display()))
    };
    let num = |k: &str| {
        field(k)?
            .as_f64()
            .filter(|x| x.is_finite())
            .ok_or_else(|| anyhow!("{}: settings.{k} is not a number", path.display()))
    };
    let text_of = |k: &str| {
        field(k)?
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| anyhow!("{}: settings.{k} is not a string", path.display()))
    };
    let frames = field("frames")?
        .as_array()
        .and_then(|a| {
            a.iter()
                .map(|f| f.as_u64().map(|i| i as usize))
                .collect::<Option<Vec<_>>>()
        })
        .filter(|f| !f.is_empty())
        .ok_or_else(|| {
            anyhow!(
                "{}: settings.frames is not a non-empty list of frame indices",
                path.display()
            )
        })?;
    let (w, h) = (num("width")?, num("height")?);
    if !(w >= 1.0 && h >= 1.0 && w <= 16384.0 && h <= 16384.0) {
        bail!(
            "{}: settings.width/height {w}x{h} out of range",
            path.display()
        );
    }
    let poses = text_of("poses")?
        .parse::<PoseSource>()
        .map_err(|e| anyhow!("{}: settings.poses: {e}", path.display()))?;
    Ok(MapViews {
        input: PathBuf::from(text_of("input")?),
        poses,
        frames,
        size: (w as usize, h as usize),
        k: Intrinsics {
            fx: num("fx")?,
            fy: num("fy")?,
            cx: num("cx")?,
            cy: num("cy")?,
        },
    })
}

/// The frame indices and cameras of `n` of the map's training views (spread evenly, as
/// `fit-map --frames` picks them).
fn cameras(
    mv: &MapViews,
    input: &Path,
    n: usize,
) -> anyhow::Result<(Vec<usize>, Vec<RenderCamera>)> {
    let ds = open(input, &OpenOptions::default())
        .with_context(|| format!("cannot open dataset {}", input.display()))?;
    let poses = frame_poses(&ds, &mv.poses)?;
    let frames = spread(&mv.frames, Some(n.max(1)));
    let mut out = Vec::with_capacity(frames.len());
    for &i in &frames {
        let pose = poses
            .get(i)
            .copied()
            .flatten()
            .ok_or_else(|| anyhow!("{}: frame {i} of the map has no pose", input.display()))?;
        out.push(
            camera_of(&pose, mv.size, mv.k)
                .ok_or_else(|| anyhow!("{}: frame {i}: pose is not finite", input.display()))?,
        );
    }
    Ok((frames, out))
}

/// The WGSL kernels' device (uninhabited in a build without the `gpu` feature).
#[cfg(feature = "gpu")]
type GpuCtx = hislam_splat::gpu::Context;
#[cfg(not(feature = "gpu"))]
type GpuCtx = std::convert::Infallible;

/// Where a pass runs.
enum Kernel<'a> {
    Cpu(Par),
    Gpu(&'a GpuCtx),
}

/// Median forward and backward wall time (s) of `reps` runs and the (pixel, Gaussian) pairs
/// evaluated per pixel (CPU kernel; NaN for the GPU, which does not count them). The GPU times
/// include the uploads and the read-back of images and gradients, as the trainer uses them.
fn time_view(
    g: &Gaussians,
    cam: &RenderCamera,
    grads: &OutputGrads,
    kernel: &Kernel,
    reps: usize,
) -> anyhow::Result<(f64, f64, f64)> {
    let opts = RenderOptions::default();
    let (mut f, mut b) = (Vec::new(), Vec::new());
    let mut pairs = f64::NAN;
    let n_pix = f64::from(cam.width) * f64::from(cam.height);
    for _ in 0..reps.max(1) {
        match kernel {
            Kernel::Cpu(par) => {
                let c = Instant::now();
                let (out, st) =
                    forward_with(g, cam, &opts, *par).map_err(|e| anyhow!("forward: {e}"))?;
                f.push(c.elapsed().as_secs_f64());
                let c = Instant::now();
                let gr = backward_with(g, cam, &opts, &st, grads, *par)
                    .map_err(|e| anyhow!("backward: {e}"))?;
                b.push(c.elapsed().as_secs_f64());
                std::hint::black_box((out, gr));
                pairs = st.pairs_evaluated as f64 / n_pix;
            }
            #[cfg(not(feature = "gpu"))]
            Kernel::Gpu(never) => match **never {},
            #[cfg(feature = "gpu")]
            Kernel::Gpu(ctx) => {
                let c = Instant::now();
                let fwd = ctx
                    .render(g, cam, &opts)
                    .map_err(|e| anyhow!("gpu forward: {e}"))?;
                f.push(c.elapsed().as_secs_f64());
                let c = Instant::now();
                let gr = ctx
                    .backward(&fwd, grads)
                    .map_err(|e| anyhow!("gpu backward: {e}"))?;
                b.push(c.elapsed().as_secs_f64());
                std::hint::black_box((fwd.output, gr));
            }
        }
    }
    Ok((crate::median(&mut f), crate::median(&mut b), pairs))
}

/// A scene to render: its Gaussians and the cameras of its views.
struct Scene {
    name: String,
    gaussians: Gaussians,
    cams: Vec<RenderCamera>,
}

/// Runs the benchmark and prints its table.
pub fn run(a: &SplatArgs) -> anyhow::Result<()> {
    if a.views == 0 || a.reps == 0 {
        bail!("--views and --reps must be at least 1");
    }
    if a.backends.is_empty() {
        bail!("--backends: name at least one of cpu, gpu");
    }
    if !(a.keyframes_per_s > 0.0 && a.keyframes_per_s.is_finite()) || a.iters_per_keyframe == 0 {
        bail!("--keyframes-per-s and --iters-per-keyframe must be positive");
    }
    if !cfg!(feature = "gpu") && a.backends.contains(&Backend::Gpu) {
        bail!(
            "--backends gpu is not available in this build: rebuild with `cargo build --release \
             --features gpu` (the WGSL rasterizer on wgpu)"
        );
    }
    // Open the device before reading any data, so that a missing adapter fails fast.
    #[cfg(feature = "gpu")]
    let gpu_ctx: Option<GpuCtx> = if a.backends.contains(&Backend::Gpu) {
        Some(hislam_splat::gpu::Context::new().map_err(|e| anyhow!("--backends gpu: {e}"))?)
    } else {
        None
    };
    #[cfg(not(feature = "gpu"))]
    let gpu_ctx: Option<GpuCtx> = None;
    let mut scenes = Vec::new();
    let mut header = String::new();
    if let Some(dir) = &a.map {
        let mv = read_settings(dir)?;
        let ply_path = dir.join("map.ply");
        let bytes =
            std::fs::read(&ply_path).with_context(|| format!("reading {}", ply_path.display()))?;
        let map = hislam_splat::ply::decode_ply(&bytes)
            .map_err(|e| anyhow!("{}: {e}", ply_path.display()))?;
        if map.is_empty() {
            bail!("{}: the map has no Gaussians", ply_path.display());
        }
        let input = a.input.clone().unwrap_or_else(|| mv.input.clone());
        let (frames, cams) = cameras(&mv, &input, a.views)?;
        header = format!(
            "map {} ({} Gaussians), {} views of {}x{} (frames {frames:?})",
            dir.display(),
            map.len(),
            cams.len(),
            mv.size.0,
            mv.size.1,
        );
        scenes.push(Scene {
            name: "fitted map (median over views)".into(),
            gaussians: map,
            cams,
        });
    }
    let synth_cam = match scenes.first() {
        Some(s) => at_origin(&s.cams[0]),
        None => bench_camera(),
    };
    let n_synth = scenes.first().map_or(a.gaussians, |s| s.gaussians.len());
    if n_synth == 0 {
        bail!("--gaussians must be at least 1");
    }
    scenes.push(Scene {
        name: format!(
            "synthetic random_scene ({n_synth}, {}x{})",
            synth_cam.width, synth_cam.height
        ),
        gaussians: random_scene(n_synth, 7, &synth_cam),
        cams: vec![synth_cam],
    });
    let (w, h) = (synth_cam.width as usize, synth_cam.height as usize);
    let n_pix = w * h;
    let grads = random_output_grads(n_pix, 1);
    let budget_ms = 1e3 / (a.keyframes_per_s * f64::from(a.iters_per_keyframe));
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!(
        "bench splat: {header}{}{} reps, {cores} cores, load average {}",
        if header.is_empty() { "" } else { "; " },
        a.reps,
        crate::load_average()
    );
    #[cfg(feature = "gpu")]
    if let Some(ctx) = &gpu_ctx {
        println!("gpu adapter: {}", ctx.adapter_name());
    }
    println!(
        "real-time budget: {} iterations x {} keyframes/s -> {budget_ms:.1} ms per forward+backward",
        a.iters_per_keyframe, a.keyframes_per_s
    );
    println!(
        "| scene | kernel | forward ms | backward ms | fwd+bwd ms | pairs/px | x budget |\n\
         |---|---|---:|---:|---:|---:|---:|"
    );
    let mut kernels: Vec<(String, Kernel)> = Vec::new();
    for b in &a.backends {
        match b {
            Backend::Cpu => {
                kernels.push(("cpu, 1 thread".into(), Kernel::Cpu(Par::SERIAL)));
                if cores > 1 {
                    kernels.push((
                        format!("cpu, {cores} threads"),
                        Kernel::Cpu(hislam_actors::map::par(cores)),
                    ));
                }
            }
            Backend::Gpu => {
                if let Some(ctx) = &gpu_ctx {
                    kernels.push(("wgsl".into(), Kernel::Gpu(ctx)));
                }
            }
        }
    }
    for (kname, kernel) in &kernels {
        if matches!(kernel, Kernel::Gpu(_)) {
            // One untimed pass first: pipeline and buffer set-up.
            let s = &scenes[0];
            time_view(&s.gaussians, &s.cams[0], &grads, kernel, 1)?;
        }
        for s in &scenes {
            let (mut fs, mut bs, mut ps) = (Vec::new(), Vec::new(), Vec::new());
            for cam in &s.cams {
                let (f, b, p) = time_view(&s.gaussians, cam, &grads, kernel, a.reps)?;
                fs.push(f);
                bs.push(b);
                ps.push(p);
            }
            let (f, b) = (crate::median(&mut fs), crate::median(&mut bs));
            let p = ps.iter().sum::<f64>() / ps.len() as f64;
            let tot = (f + b) * 1e3;
            let pairs = if p.is_nan() {
                "-".to_string()
            } else {
                format!("{p:.1}")
            };
            println!(
                "| {} | {kname} | {:.1} | {:.1} | {tot:.1} | {pairs} | {:.1}x |",
                s.name,
                f * 1e3,
                b * 1e3,
                tot / budget_ms
            );
        }
    }
    Ok(())
}
