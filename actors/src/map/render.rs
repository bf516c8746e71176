//! The map's sinks: `sink.map_ply` writes the final Gaussian map as `OUT/map.ply` (INRIA 3DGS
//! layout, in the frame of `OUT/trajectory.tum`), `sink.renders` writes the evaluation renders
//! of spec 12.1 (every 5th frame, every keyframe and the last frame, at the trajectory filler's
//! poses) as `OUT/renders/`.
//!
//! `renders/NNNNNN.png` is the 8-bit RGB render of frame `NNNNNN` (input index), no exposure
//! applied; `renders/NNNNNN_depth.png` the 16-bit rendered z-depth times `depth_scale` (world
//! units of the run: metres with sensor scale, the SLAM scale in monocular runs), 0 where
//! nothing was hit; `renders/renders.json` the depth scale, the intrinsics and size the renders
//! were made at (the map's), and per frame PSNR and SSIM against the input frame at that size,
//! with their means over the evaluated frames and over the keyframes, and each frame's pose.
//!
//! With `mesh = true` (the default) the same saved images (8-bit colour, 16-bit depth) are fused
//! into a TSDF and meshed (spec 12.2, `hislam_recon`): `OUT/mesh.ply` (coloured triangles, in
//! the frame of `trajectory.tum`, SLAM units) and `OUT/mesh.json` (the parameters, in metres when
//! ground truth fixes the scale and in SLAM units otherwise, said there, and the counts).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use hislam_image::resize_bilinear_u8;
use hislam_msgs::{Frame, GaussianMap, Message, MsgType, Payload, Pose};
use hislam_runtime::{Actor, ActorError, ActorFactory, Ctx, ParamError, PortSpec, parse_params};
use hislam_splat::{RenderCamera, RenderOptions, cpu, loss};
use serde::{Deserialize, Serialize};

use super::{gaussians_from_set, se3_cw_of_pose};
use crate::sinks::write_atomic_bytes;

/// Params of `sink.map_ply`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlyParams {
    /// Output file, relative to the run's output directory.
    #[serde(default = "default_ply")]
    pub path: PathBuf,
    /// Adds a `uint anchor` property (the anchor keyframe's frame index); viewers ignore it.
    #[serde(default)]
    pub anchors: bool,
}

fn default_ply() -> PathBuf {
    PathBuf::from("map.ply")
}

const PLY_INPUTS: &[PortSpec] = &[PortSpec::required("map", MsgType::GaussianMap)];

/// The `sink.map_ply` actor type.
pub const PLY_FACTORY: ActorFactory = ActorFactory {
    type_name: "sink.map_ply",
    doc: "Writes the final Gaussian map as map.ply (INRIA 3DGS layout, frame of trajectory.tum)",
    inputs: PLY_INPUTS,
    outputs: &[],
    params_schema: || schemars::schema_for!(PlyParams),
    build: |table, ctx| {
        let p: PlyParams = parse_params(table)?;
        Ok(Box::new(PlySink {
            path: ctx.output_path(&p.path),
            anchors: p.anchors,
            map: None,
        }))
    },
};

/// The `sink.map_ply` actor.
#[derive(Debug)]
pub struct PlySink {
    path: PathBuf,
    anchors: bool,
    map: Option<Arc<GaussianMap>>,
}

impl Actor for PlySink {
    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        match &msg.payload {
            Payload::GaussianMap(m) => {
                self.map = Some(m.clone());
                Ok(())
            }
            p => Err(ActorError::input(
                port,
                format!("unexpected {}", p.msg_type()),
            )),
        }
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Some(m) = &self.map else {
            return Ok(());
        };
        if m.gaussians.anchors.is_empty() {
            // The trajectory and the recording are written as usual; only the map is missing.
            ctx.warn(format!(
                "{}: not written: the map is empty ({} keyframes joined it; see the tracking \
                 warnings: tracking may never have initialised)",
                self.path.display(),
                m.keyframes.len()
            ));
            return Ok(());
        }
        let g = gaussians_from_set(&m.gaussians).map_err(|e| ActorError::input("map", e))?;
        let bytes = hislam_splat::ply::encode_ply(&g, self.anchors)
            .map_err(|e| ActorError::failed(format!("{}: {e}", self.path.display())))?;
        write_atomic_bytes(&self.path, &bytes)
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_allocvec(&self.map).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.map = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}

/// Params of `sink.renders`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RendersParams {
    /// Output directory, relative to the run's output directory.
    #[serde(default = "default_renders")]
    pub dir: PathBuf,
    /// Every this many frames is rendered (reference 5), besides the keyframes and the last.
    #[serde(default = "default_every")]
    pub every: u64,
    /// 16-bit depth PNG value per world unit (reference 6553.5: 10 units full scale).
    #[serde(default = "default_depth_scale")]
    pub depth_scale: f64,
    /// Write the PNGs (the JSON with the metrics is always written).
    #[serde(default = "default_true")]
    pub images: bool,
    /// The summary metrics file, relative to the run's output directory.
    #[serde(default = "default_metrics")]
    pub metrics: PathBuf,
    /// Fuse the rendered depth and colour into a TSDF mesh (spec 12.2): `mesh_path` and a JSON
    /// beside it (same name, `.json`) with the units, parameters and counts.
    #[serde(default = "default_true")]
    pub mesh: bool,
    /// The mesh file, relative to the run's output directory.
    #[serde(default = "default_mesh_path")]
    pub mesh_path: PathBuf,
    /// Voxel edge length, in `mesh_units` (spec 12.2: 0.01 in the reference's demo, 0.006 for
    /// its Replica evaluation).
    #[serde(default = "default_mesh_voxel")]
    pub mesh_voxel: f64,
    /// Truncation distance in voxels (spec 12.2: 8, Open3D's default).
    #[serde(default = "default_mesh_trunc")]
    pub mesh_trunc_voxels: f64,
    /// A cube is meshed when each of its voxels was observed more than this often (Open3D's
    /// `weight_threshold`; spec 12.2: 2 for Replica).
    #[serde(default = "default_mesh_weight")]
    pub mesh_weight_threshold: f64,
    /// Depths beyond this, in `mesh_units`, are not fused (spec 12.2: 5).
    #[serde(default = "default_mesh_depth_max")]
    pub mesh_depth_max: f64,
    /// `"auto"`: voxel and depth limit in metres when ground truth fixes the scale of the
    /// trajectory (the Sim3 alignment's metres per unit), in SLAM units otherwise; `"metric"`
    /// requires ground truth; `"slam"`: always SLAM units (the reference's choice).
    #[serde(default)]
    pub mesh_units: MeshUnits,
    /// Worker threads (the runtime's) that each render splits its tiles and Gaussians over;
    /// the renders are bit-identical for any count (1: the actor's own thread alone; at
    /// most 64).
    #[serde(default = "default_threads")]
    pub threads: usize,
}

fn default_threads() -> usize {
    1
}

/// The units of `sink.renders`' mesh parameters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum MeshUnits {
    #[default]
    Auto,
    Metric,
    Slam,
}

fn default_mesh_path() -> PathBuf {
    PathBuf::from("mesh.ply")
}
fn default_mesh_voxel() -> f64 {
    0.01
}
fn default_mesh_trunc() -> f64 {
    8.0
}
fn default_mesh_weight() -> f64 {
    2.0
}
fn default_mesh_depth_max() -> f64 {
    5.0
}

fn default_metrics() -> PathBuf {
    PathBuf::from("map_metrics.json")
}

fn default_renders() -> PathBuf {
    PathBuf::from("renders")
}
fn default_every() -> u64 {
    5
}
fn default_depth_scale() -> f64 {
    6553.5
}
fn default_true() -> bool {
    true
}

const RENDERS_INPUTS: &[PortSpec] = &[
    PortSpec::required("map", MsgType::GaussianMap),
    PortSpec::required("poses", MsgType::Pose),
    PortSpec::required("frames", MsgType::Frame),
    // Evaluation only: ground-truth poses (for the Sim3 scale of the trajectory) and sensor
    // depth (metres, aligned with the frames) give `depth_l1_m` in map_metrics.json.
    PortSpec::optional("gt", MsgType::GtPose),
    PortSpec::optional("depth", MsgType::Depth),
];

/// The `sink.renders` actor type.
pub const RENDERS_FACTORY: ActorFactory = ActorFactory {
    type_name: "sink.renders",
    doc: "Evaluation renders of the final map at the trajectory's poses (spec 12.1): PNGs, 16-bit depth, PSNR/SSIM JSON",
    inputs: RENDERS_INPUTS,
    outputs: &[],
    params_schema: || schemars::schema_for!(RendersParams),
    build: |table, ctx| {
        let p: RendersParams = parse_params(table)?;
        if p.every == 0 {
            return Err(ParamError::new(Some("every"), "must be >= 1"));
        }
        super::check_threads(p.threads)?;
        if !(p.depth_scale.is_finite() && p.depth_scale > 0.0) {
            return Err(ParamError::new(Some("depth_scale"), "must be > 0"));
        }
        for (name, v) in [
            ("mesh_voxel", p.mesh_voxel),
            ("mesh_trunc_voxels", p.mesh_trunc_voxels),
            ("mesh_depth_max", p.mesh_depth_max),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ParamError::new(Some(name), "must be > 0"));
            }
        }
        if !(p.mesh_weight_threshold.is_finite() && p.mesh_weight_threshold >= 0.0) {
            return Err(ParamError::new(
                Some("mesh_weight_threshold"),
                "must be >= 0",
            ));
        }
        Ok(Box::new(RendersSink {
            dir: ctx.output_path(&p.dir),
            metrics_path: ctx.output_path(&p.metrics),
            mesh_path: ctx.output_path(&p.mesh_path),
            p,
            st: RendersState::default(),
        }))
    },
};

#[derive(Debug, Default, Serialize, Deserialize)]
struct RendersState {
    map: Option<Arc<GaussianMap>>,
    poses: BTreeMap<u64, Pose>,
    /// Frames that may be evaluated, by input index (every frame until the map says which are
    /// keyframes).
    frames: BTreeMap<u64, Arc<Frame>>,
    /// Ground-truth camera-to-world poses and sensor depths by frame index.
    gt: BTreeMap<u64, Pose>,
    depth: BTreeMap<u64, Arc<hislam_msgs::ImageF32>>,
}

/// The `sink.renders` actor.
#[derive(Debug)]
pub struct RendersSink {
    dir: PathBuf,
    metrics_path: PathBuf,
    mesh_path: PathBuf,
    p: RendersParams,
    st: RendersState,
}

#[derive(Serialize)]
struct FrameMetrics {
    frame: u64,
    keyframe: bool,
    /// PSNR over every pixel-channel, dB.
    psnr: f64,
    /// PSNR as the reference evaluates it (spec 12.1): over the pixel-channels where the frame
    /// is > 0 (undistortion's black border left out), dB.
    psnr_reference: f64,
    /// PSNR over every pixel-channel of the render with the frame's exposure `e^a I + b`
    /// applied (`exposure`: a keyframe's own, for other frames interpolated linearly in the
    /// frame index between the keyframes before and after it), dB.
    psnr_exposure: f64,
    exposure: [f32; 2],
    ssim: f64,
    /// The camera-to-world pose the frame was rendered at, `[tx, ty, tz, qx, qy, qz, qw]` (its
    /// line of trajectory.tum).
    t_wc: [f64; 7],
}

#[derive(Serialize)]
struct RendersJson {
    depth_scale: f64,
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    depth_units: &'static str,
    frames: Vec<FrameMetrics>,
    mean_psnr: f64,
    mean_psnr_reference: f64,
    mean_psnr_exposure: f64,
    mean_ssim: f64,
    keyframes_mean_psnr: f64,
    keyframes_mean_psnr_reference: f64,
    keyframes_mean_psnr_exposure: f64,
    keyframes_mean_ssim: f64,
}

impl Actor for RendersSink {
    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        match &msg.payload {
            Payload::GaussianMap(m) => self.st.map = Some(m.clone()),
            Payload::Pose(p) => {
                self.st.poses.insert(msg.meta.frame, p.pose);
            }
            Payload::Frame(f) => {
                self.st.frames.insert(msg.meta.frame, f.clone());
            }
            Payload::GtPose(p) => {
                self.st.gt.insert(msg.meta.frame, p.pose);
            }
            Payload::Depth(d) => {
                self.st.depth.insert(msg.meta.frame, d.clone());
            }
            p => {
                return Err(ActorError::input(
                    port,
                    format!("unexpected {}", p.msg_type()),
                ));
            }
        }
        Ok(())
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Some(m) = self.st.map.clone() else {
            return Ok(());
        };
        if m.gaussians.anchors.is_empty() || m.camera.width == 0 {
            ctx.warn("renders: the map is empty, nothing rendered");
            return Ok(());
        }
        let g = gaussians_from_set(&m.gaussians).map_err(|e| ActorError::input("map", e))?;
        let keyframes: std::collections::BTreeSet<u64> =
            m.keyframes.iter().map(|k| k.frame).collect();
        let last = self.st.poses.keys().next_back().copied();
        let (mw, mh) = (m.camera.width as usize, m.camera.height as usize);
        let mut rows = Vec::new();
        // Metres per SLAM unit: the Sim3 alignment of the trajectory to the ground truth (the
        // depth error is reported only where the dataset has depth).
        let gt_scale = self.gt_scale();
        let scale = gt_scale.filter(|_| !self.st.depth.is_empty());
        let mut fusion = if self.p.mesh {
            Some(MeshFusion::new(&self.p, gt_scale, &m.camera)?)
        } else {
            None
        };
        let mut depth_errs: Vec<f64> = Vec::new();
        for (&f, pose) in &self.st.poses {
            if !(f % self.p.every == 0 || keyframes.contains(&f) || Some(f) == last) {
                continue;
            }
            let Some(frame) = self.st.frames.get(&f) else {
                continue;
            };
            let Some(t_cw) = se3_cw_of_pose(pose) else {
                ctx.warn(format!("renders: frame {f} has a non-finite pose; skipped"));
                continue;
            };
            let r = t_cw.rotation_matrix();
            let cam = RenderCamera {
                width: m.camera.width,
                height: m.camera.height,
                fx: m.camera.fx as f32,
                fy: m.camera.fy as f32,
                cx: m.camera.cx as f32,
                cy: m.camera.cy as f32,
                rot_cw: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)] as f32)),
                t_cw: [t_cw.t.x as f32, t_cw.t.y as f32, t_cw.t.z as f32],
            };
            let (out, _) = cpu::forward_with(
                &g,
                &cam,
                &RenderOptions::default(),
                super::par(self.p.threads),
            )
            .map_err(|e| ActorError::failed(format!("renders: frame {f}: {e}")))?;
            let (w, h) = (frame.image.width as usize, frame.image.height as usize);
            let gt8 = resize_bilinear_u8(&frame.image.data, w, h, 3, mw, mh)
                .map_err(|e| ActorError::failed(format!("renders: frame {f}: {e}")))?;
            let gt: Vec<f32> = gt8.iter().map(|v| *v as f32 / 255.0).collect();
            let clamped: Vec<f32> = out.color.iter().map(|v| v.clamp(0.0, 1.0)).collect();
            let psnr = loss::psnr(&clamped, &gt);
            // The frame's exposure: a keyframe's own, interpolated between keyframes otherwise.
            let exposure = exposure_at(&m.keyframes, f);
            let exposed: Vec<f32> = loss::Exposure::gain_bias(exposure)
                .apply(&out.color)
                .into_iter()
                .map(|v| v.clamp(0.0, 1.0))
                .collect();
            let psnr_exposure = loss::psnr(&exposed, &gt);
            let psnr_reference = loss::psnr_reference(&clamped, &gt);
            let ssim = loss::ssim(&clamped, &gt, mw, mh)
                .map_err(|e| ActorError::failed(format!("renders: frame {f}: {e}")))?
                .0;
            if let (Some(s), Some(d)) = (scale, self.st.depth.get(&f))
                && let Some(e) = depth_l1(&out.depth, mw, mh, d, s)
            {
                depth_errs.push(e);
            }
            rows.push(FrameMetrics {
                frame: f,
                keyframe: keyframes.contains(&f),
                psnr,
                psnr_reference,
                psnr_exposure,
                exposure,
                ssim,
                t_wc: [
                    pose.t[0], pose.t[1], pose.t[2], pose.q[0], pose.q[1], pose.q[2], pose.q[3],
                ],
            });
            let rgb: Vec<u8> = clamped.iter().map(|v| (v * 255.0).round() as u8).collect();
            let depth: Vec<u16> = out
                .depth
                .iter()
                .map(|d| (*d as f64 * self.p.depth_scale).round().clamp(0.0, 65535.0) as u16)
                .collect();
            if let Some(fu) = &mut fusion {
                // The saved images exactly (8-bit colour, 16-bit depth), as the reference
                // fuses its saved renders.
                fu.integrate(&t_cw, &rgb, &depth)
                    .map_err(|e| ActorError::failed(format!("renders: mesh, frame {f}: {e}")))?;
            }
            if self.p.images {
                self.write_png(&format!("{f:06}.png"), |buf| {
                    image::RgbImage::from_raw(mw as u32, mh as u32, rgb)
                        .map(|im| im.write_to(buf, image::ImageFormat::Png))
                })?;
                self.write_png(&format!("{f:06}_depth.png"), |buf| {
                    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(mw as u32, mh as u32, depth)
                        .map(|im| im.write_to(buf, image::ImageFormat::Png))
                })?;
            }
        }
        if let Some(fu) = fusion {
            fu.write(&self.mesh_path, ctx)?;
        }
        let mean = |it: &mut dyn Iterator<Item = f64>| {
            let v: Vec<f64> = it.collect();
            if v.is_empty() {
                0.0
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let json = RendersJson {
            depth_scale: self.p.depth_scale,
            width: m.camera.width,
            height: m.camera.height,
            fx: m.camera.fx as f32,
            fy: m.camera.fy as f32,
            cx: m.camera.cx as f32,
            cy: m.camera.cy as f32,
            depth_units: "z-depth in the run's world units (the SLAM scale of trajectory.tum)",
            mean_psnr: mean(&mut rows.iter().map(|r| r.psnr)),
            mean_psnr_reference: mean(&mut rows.iter().map(|r| r.psnr_reference)),
            mean_psnr_exposure: mean(&mut rows.iter().map(|r| r.psnr_exposure)),
            mean_ssim: mean(&mut rows.iter().map(|r| r.ssim)),
            keyframes_mean_psnr: mean(&mut rows.iter().filter(|r| r.keyframe).map(|r| r.psnr)),
            keyframes_mean_psnr_reference: mean(
                &mut rows.iter().filter(|r| r.keyframe).map(|r| r.psnr_reference),
            ),
            keyframes_mean_psnr_exposure: mean(
                &mut rows.iter().filter(|r| r.keyframe).map(|r| r.psnr_exposure),
            ),
            keyframes_mean_ssim: mean(&mut rows.iter().filter(|r| r.keyframe).map(|r| r.ssim)),
            frames: rows,
        };
        ctx.warn(format!(
            "renders: {} frames at {}x{}, mean PSNR {:.2} dB, SSIM {:.3} (keyframes {:.2} dB); the reference's PSNR (lit pixels) {:.2} dB (keyframes {:.2} dB); with each frame's exposure {:.2} dB (keyframes {:.2} dB)",
            json.frames.len(),
            mw,
            mh,
            json.mean_psnr,
            json.mean_ssim,
            json.keyframes_mean_psnr,
            json.mean_psnr_reference,
            json.keyframes_mean_psnr_reference,
            json.mean_psnr_exposure,
            json.keyframes_mean_psnr_exposure
        ));
        let metrics = serde_json::json!({
            "psnr": json.mean_psnr,
            "ssim": json.mean_ssim,
            "frames_evaluated": json.frames.len(),
            "keyframes": m.keyframes.len(),
            "gaussians": m.gaussians.anchors.len(),
            "keyframes_psnr": json.keyframes_mean_psnr,
            "psnr_reference": json.mean_psnr_reference,
            "keyframes_psnr_reference": json.keyframes_mean_psnr_reference,
            "psnr_exposure": json.mean_psnr_exposure,
            "keyframes_psnr_exposure": json.keyframes_mean_psnr_exposure,
            "depth_l1_m": (!depth_errs.is_empty())
                .then(|| depth_errs.iter().sum::<f64>() / depth_errs.len() as f64),
            "depth_frames": depth_errs.len(),
            "metres_per_unit": scale,
            "render_size": [mw, mh],
        });
        let text = serde_json::to_string_pretty(&json)
            .map_err(|e| ActorError::failed(format!("renders.json: {e}")))?;
        write_atomic_bytes(&self.dir.join("renders.json"), (text + "\n").as_bytes())?;
        let mtext = serde_json::to_string_pretty(&metrics)
            .map_err(|e| ActorError::failed(format!("map_metrics.json: {e}")))?;
        write_atomic_bytes(&self.metrics_path, (mtext + "\n").as_bytes())
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_allocvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}

/// The exposure `[a, b]` of frame `f`: a keyframe's own; between two keyframes, linear in the
/// frame index; before the first or after the last keyframe, the nearest one's; zero without
/// keyframes.
fn exposure_at(keyframes: &[hislam_msgs::MapKeyframe], f: u64) -> [f32; 2] {
    let before = keyframes
        .iter()
        .filter(|k| k.frame <= f)
        .max_by_key(|k| k.frame);
    let after = keyframes
        .iter()
        .filter(|k| k.frame >= f)
        .min_by_key(|k| k.frame);
    match (before, after) {
        (Some(b), Some(a)) if a.frame > b.frame => {
            let t = (f - b.frame) as f32 / (a.frame - b.frame) as f32;
            std::array::from_fn(|i| b.exposure[i] + t * (a.exposure[i] - b.exposure[i]))
        }
        (Some(k), _) | (None, Some(k)) => k.exposure,
        (None, None) => [0.0; 2],
    }
}

/// The TSDF fusion of the evaluation renders into `mesh.ply` (spec 12.2).
struct MeshFusion {
    vol: hislam_recon::TsdfVolume,
    camera: hislam_recon::Pinhole,
    depth_scale: f64,
    weight_threshold: f64,
    /// Metres per world unit when the parameters are metric.
    metric: Option<f64>,
    frames: usize,
    voxel: f64,
    depth_max: f64,
    trunc_voxels: f64,
}

impl MeshFusion {
    fn new(
        p: &RendersParams,
        gt_scale: Option<f64>,
        cam: &hislam_msgs::Camera,
    ) -> Result<MeshFusion, ActorError> {
        let metric = match p.mesh_units {
            MeshUnits::Slam => None,
            MeshUnits::Auto => gt_scale,
            MeshUnits::Metric => Some(gt_scale.ok_or_else(|| {
                ActorError::failed(
                    "renders: mesh_units = \"metric\" needs ground truth to fix the scale, and \
                     this run has none (use \"auto\" or \"slam\")",
                )
            })?),
        };
        let per_unit = metric.unwrap_or(1.0);
        let voxel = p.mesh_voxel / per_unit;
        let params = hislam_recon::TsdfParams {
            voxel,
            trunc: p.mesh_trunc_voxels * voxel,
            depth_max: p.mesh_depth_max / per_unit,
        };
        let vol = hislam_recon::TsdfVolume::new(params)
            .map_err(|e| ActorError::failed(format!("renders: mesh: {e}")))?;
        Ok(MeshFusion {
            vol,
            camera: hislam_recon::Pinhole {
                width: cam.width,
                height: cam.height,
                fx: cam.fx,
                fy: cam.fy,
                cx: cam.cx,
                cy: cam.cy,
            },
            depth_scale: p.depth_scale,
            weight_threshold: p.mesh_weight_threshold,
            metric,
            frames: 0,
            voxel: p.mesh_voxel,
            depth_max: p.mesh_depth_max,
            trunc_voxels: p.mesh_trunc_voxels,
        })
    }

    fn integrate(
        &mut self,
        t_cw: &hislam_geom::Se3,
        rgb: &[u8],
        depth: &[u16],
    ) -> Result<(), hislam_recon::ReconError> {
        let d: Vec<f32> = depth
            .iter()
            .map(|&v| (v as f64 / self.depth_scale) as f32)
            .collect();
        let c: Vec<f32> = rgb.iter().map(|&v| v as f32 / 255.0).collect();
        self.vol.integrate(&hislam_recon::DepthView {
            camera: self.camera,
            t_cw: *t_cw,
            depth: &d,
            color: &c,
        })?;
        self.frames += 1;
        Ok(())
    }

    /// Writes the mesh and the JSON beside it.
    fn write(self, path: &std::path::Path, ctx: &mut Ctx) -> Result<(), ActorError> {
        let mesh = self.vol.extract_mesh(self.weight_threshold as f32);
        let bytes = hislam_recon::ply::encode_mesh(&mesh)
            .map_err(|e| ActorError::failed(format!("{}: {e}", path.display())))?;
        write_atomic_bytes(path, &bytes)?;
        let tp = self.vol.params();
        let units = if self.metric.is_some() {
            "metres"
        } else {
            "slam"
        };
        let json = serde_json::json!({
            "mesh": path.file_name().map(|n| n.to_string_lossy().into_owned()),
            "frame": "world frame of trajectory.tum (camera-to-world poses, OpenCV camera axes), \
                      vertex coordinates in its SLAM units",
            "param_units": units,
            "metres_per_unit": self.metric,
            "voxel": self.voxel,
            "trunc_voxels": self.trunc_voxels,
            "weight_threshold": self.weight_threshold,
            "depth_max": self.depth_max,
            "voxel_slam": tp.voxel,
            "trunc_slam": tp.trunc,
            "depth_max_slam": tp.depth_max,
            "depth_scale": self.depth_scale,
            "frames_fused": self.frames,
            "blocks": self.vol.blocks(),
            "vertices": mesh.vertices.len(),
            "faces": mesh.faces.len(),
        });
        let text = serde_json::to_string_pretty(&json)
            .map_err(|e| ActorError::failed(format!("mesh.json: {e}")))?;
        write_atomic_bytes(&path.with_extension("json"), (text + "\n").as_bytes())?;
        ctx.warn(format!(
            "mesh: {} vertices, {} faces from {} rendered frames (voxel {} {units}, weight > {})",
            mesh.vertices.len(),
            mesh.faces.len(),
            self.frames,
            self.voxel,
            self.weight_threshold
        ));
        Ok(())
    }
}

/// Mean `|s z_render - z_gt|` (metres) over the render's pixels where both depths are valid;
/// `gt` is at the frame's size, sampled at each render pixel's centre (half-pixel-centred
/// scaling, nearest pixel). `None` without a valid pair.
fn depth_l1(
    render: &[f32],
    mw: usize,
    mh: usize,
    gt: &hislam_msgs::ImageF32,
    s: f64,
) -> Option<f64> {
    let (gw, gh) = (gt.width as usize, gt.height as usize);
    if gt.data.len() != gw * gh || gw == 0 || gh == 0 {
        return None;
    }
    let (sx, sy) = (gw as f64 / mw as f64, gh as f64 / mh as f64);
    let (mut sum, mut n) = (0.0f64, 0usize);
    for y in 0..mh {
        let gy = (((y as f64 + 0.5) * sy - 0.5).round().max(0.0) as usize).min(gh - 1);
        for x in 0..mw {
            let gx = (((x as f64 + 0.5) * sx - 0.5).round().max(0.0) as usize).min(gw - 1);
            let (r, g) = (render[y * mw + x] as f64, gt.data[gy * gw + gx] as f64);
            if r > 0.0 && g > 0.0 && r.is_finite() && g.is_finite() {
                sum += (s * r - g).abs();
                n += 1;
            }
        }
    }
    (n > 0).then(|| sum / n as f64)
}

impl RendersSink {
    /// Metres per SLAM unit from the Sim3 (Umeyama) alignment of the trajectory's positions to
    /// the ground truth at the same frames; `None` without ground truth.
    fn gt_scale(&self) -> Option<f64> {
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for (f, p) in &self.st.poses {
            if let Some(g) = self.st.gt.get(f) {
                x.push(hislam_geom::Vec3::new(p.t[0], p.t[1], p.t[2]));
                y.push(hislam_geom::Vec3::new(g.t[0], g.t[1], g.t[2]));
            }
        }
        hislam_geom::umeyama::umeyama(&x, &y, true)
            .ok()
            .map(|s| s.s)
            .filter(|s| s.is_finite() && *s > 0.0)
    }

    fn write_png(
        &self,
        name: &str,
        encode: impl FnOnce(&mut std::io::Cursor<Vec<u8>>) -> Option<image::ImageResult<()>>,
    ) -> Result<(), ActorError> {
        let path = self.dir.join(name);
        let mut buf = std::io::Cursor::new(Vec::new());
        match encode(&mut buf) {
            Some(Ok(())) => write_atomic_bytes(&path, buf.get_ref()),
            Some(Err(e)) => Err(ActorError::failed(format!("{}: {e}", path.display()))),
            None => Err(ActorError::failed(format!(
                "{}: wrong buffer size",
                path.display()
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_runtime::BuildCtx;
    use rand::SeedableRng;

    #[test]
    fn a_frames_exposure_is_its_keyframes_or_interpolated_between_them() {
        let kf = |frame: u64, exposure: [f32; 2]| hislam_msgs::MapKeyframe {
            frame,
            stamp_ns: 0,
            pose: Pose {
                t: [0.0; 3],
                q: [0.0, 0.0, 0.0, 1.0],
            },
            exposure,
        };
        assert_eq!(exposure_at(&[], 3), [0.0; 2]);
        let ks = [kf(10, [0.2, -0.1]), kf(20, [0.4, 0.1])];
        assert_eq!(exposure_at(&ks, 10), [0.2, -0.1]);
        assert_eq!(exposure_at(&ks, 20), [0.4, 0.1]);
        let mid = exposure_at(&ks, 15);
        assert!(
            (mid[0] - 0.3).abs() < 1e-6 && mid[1].abs() < 1e-6,
            "{mid:?}"
        );
        assert_eq!(
            exposure_at(&ks, 2),
            [0.2, -0.1],
            "before the first: the first's"
        );
        assert_eq!(
            exposure_at(&ks, 30),
            [0.4, 0.1],
            "after the last: the last's"
        );
    }

    #[test]
    fn an_empty_map_writes_no_ply_and_says_why() {
        let dir = std::env::temp_dir().join(format!("hislam-ply-empty-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let ctx = BuildCtx {
            out_dir: Some(dir.clone()),
            ..BuildCtx::default()
        };
        let mut sink = (PLY_FACTORY.build)(&toml::Table::new(), &ctx).unwrap();
        let map = GaussianMap {
            gaussians: hislam_msgs::GaussianSet::default(),
            keyframes: vec![],
            camera: hislam_msgs::Camera {
                width: 0,
                height: 0,
                fx: 0.0,
                fy: 0.0,
                cx: 0.0,
                cy: 0.0,
                distortion: vec![],
            },
        };
        let msg = Message {
            meta: hislam_msgs::Meta::default(),
            payload: Payload::GaussianMap(Arc::new(map)),
        };
        let (mut em, mut w) = (Vec::new(), Vec::new());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut c = Ctx::new("ply", &[], &mut em, &mut rng, &mut w);
        sink.step("map", &msg, &mut c).unwrap();
        sink.stop(&mut c).unwrap();
        assert!(!dir.join("map.ply").exists());
        assert!(
            w.iter()
                .any(|w| w.contains("not written: the map is empty")),
            "{w:?}"
        );
    }

    #[test]
    fn mesh_params_are_checked() {
        let ctx = BuildCtx::default();
        for (bad, name) in [
            ("mesh_voxel = 0.0", "mesh_voxel"),
            ("mesh_trunc_voxels = -1.0", "mesh_trunc_voxels"),
            ("mesh_weight_threshold = -0.5", "mesh_weight_threshold"),
            ("mesh_units = \"feet\"", "mesh_units"),
            ("threads = 0", "threads"),
            ("threads = 1000", "threads"),
        ] {
            let e = crate::testutil::build_err(&RENDERS_FACTORY, bad, &ctx);
            assert!(e.contains(name), "{bad}: {e}");
        }
        assert!(crate::testutil::build(&RENDERS_FACTORY, "mesh_units = \"slam\"", &ctx).is_ok());
    }

    #[test]
    fn depth_l1_scales_the_render_and_samples_the_sensor_depth_at_render_pixels() {
        // A 4x2 render of depth 1 unit against an 8x4 sensor depth of 2 m with one hole.
        let render = vec![1.0f32; 8];
        let mut gt = vec![2.0f32; 32];
        gt[0] = 0.0;
        gt[1] = 0.0;
        gt[8] = 0.0;
        gt[9] = 0.0;
        let img = hislam_msgs::ImageF32 {
            width: 8,
            height: 4,
            data: gt.into(),
        };
        // At 2 m per unit the error is 0; at 1.5 m per unit it is 0.5 m on the 7 valid pixels.
        assert_eq!(depth_l1(&render, 4, 2, &img, 2.0), Some(0.0));
        let e = depth_l1(&render, 4, 2, &img, 1.5).unwrap();
        assert!((e - 0.5).abs() < 1e-12, "{e}");
        // Nothing valid: no figure.
        assert_eq!(depth_l1(&[0.0; 8], 4, 2, &img, 1.0), None);
    }
}
