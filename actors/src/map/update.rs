//! `map.update`: the online Gaussian map (spec 10.2, 10.7-10.9, 11.3).
//!
//! Inputs: `keyframes: Keyframe` (the frontend's estimates, re-emitted as they change),
//! `frames: Frame` (every preprocessed frame: the keyframes' images), optional `post_frames:
//! Frame` (the frontend's images of the keyframes it inserts at the end of stream, spec 11.1),
//! and the replies of its two request/reply cycles, `adam_replies: MapAdamReply` and
//! `deform_replies: MapDeformReply` (feedback edges). Outputs: `keyframes: Keyframe` (every
//! input keyframe message passed on unchanged, then at the end the refined keyframe poses, which
//! supersede them: the trajectory filler reads this stream, so `trajectory.tum` and the map
//! share one frame), `adam_requests`, `deform_requests`, `map: GaussianMap` once at the end,
//! and, only where an edge consumes it (`hislam run --rrd` wires it to `sink.rerun`),
//! `map_progress: GaussianMap`: the map after each keyframe's mapping iterations.
//!
//! What happens, in input order (never in arrival-time order, so every run is bit-identical):
//! - A keyframe joins the map once `delay` newer keyframes have come (the frontend may still
//!   remove its newest keyframes); at the end of the stream every remaining one joins. A
//!   keyframe older than the newest one when it first comes (a post-keyframe) waits for the end
//!   of input and joins then with its `post_frames` image (without one it is named in a warning
//!   and not mapped). Joining seeds its Gaussians from its image and the tracked depth (the
//!   coarse inverse depth sampled bilinearly at the map's resolution), then runs the mapping
//!   iterations: `init_iters` on the first keyframe alone, `iters` per later keyframe over the
//!   window (spec 10.8), each one a [`MapAdamRequest`] answered by `map.adam`.
//! - A pose update of a keyframe in the map replaces its view's pose and depth; before the next
//!   iteration the Gaussians anchored to every moved keyframe are moved by `map.deform`.
//! - At the end: the joint pose + map refinement (`refine_iters` iterations, one random keyframe
//!   each, exposure per keyframe; spec 11.3), then the outputs.
//!
//! The map renders at the frame resolution divided by `downscale` (a CPU schedule: the reference
//! maps at the tracker's 341x640). All params are in docs/map.md.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

use hislam_geom::Se3;
use hislam_image::{Border, resize_bilinear_u8, sample_bilinear};
use hislam_msgs::{
    Frame, Keyframe, KeyframeMotion, KeyframeStatus, LayoutChange, MapAdamReply, MapAdamRequest,
    MapDeformReply, MapDeformRequest, Message, Meta, MsgType, Payload,
};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use hislam_splat::RenderCamera;
use hislam_splat::adam;
use hislam_splat::online::{MapConfig, OnlineMap, RefineConfig};
use hislam_splat::train::TrainView;
use nalgebra::Vector6;
use rand::Rng;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::adam::{MapAdam, MapAdamParams};
use super::deform::MapDeform;
use super::{
    gaussians_from_set, params_from_grads, parts_of_se3, se3_cw_of_pose, set_from_gaussians,
    step_from_params,
};

/// Params of `map.update`. Defaults are the reference schedule (spec 10.8, 11.3) at half the
/// tracker's resolution; `graph.toml` sets the CPU schedule (docs/map.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MapUpdateParams {
    /// Where each iteration's Adam step is computed: `"actor"` (a request to the `map.adam`
    /// actor on `adam_requests`) or `"kernel"` (the same computation in-process with
    /// `map.adam`'s default params: no request messages, so recordings stay small).
    pub optimizer: String,
    /// Where the deformation runs: `"actor"` (`map.deform`) or `"kernel"` (in-process).
    pub deform: String,
    /// The map's images are the frames downscaled by this factor (1: the tracker's size).
    pub downscale: f64,
    /// A keyframe joins the map when this many newer keyframes have come.
    pub delay: u32,
    /// Newest keyframes in the mapping window (reference 11).
    pub window: usize,
    /// Random non-window keyframes per iteration (reference 2).
    pub random_views: usize,
    /// Views rendered per iteration: the newest and a seeded sample of the others (0: all).
    pub views_per_iter: usize,
    /// Iterations per keyframe (reference 10).
    pub iters: u32,
    /// Iterations on the first keyframe alone (reference 1050).
    pub init_iters: u32,
    /// Densify every this many initial iterations (reference 100).
    pub init_densify_every: u64,
    /// Global iteration of the initial opacity reset to 0.01 (reference 500; 0 never).
    pub init_opacity_reset_at: u64,
    /// Online densify/prune when `iteration % densify_every == densify_offset` (150, 50).
    pub densify_every: u64,
    pub densify_offset: u64,
    /// Online prune below this opacity (reference 0.7; the newest keyframe's are spared).
    pub min_opacity: f32,
    /// Clone (else split) when the largest scale is at most this, world units (reference 0.06).
    pub clone_max_scale: f32,
    /// Prune above this largest scale, world units (reference 0.6).
    pub max_scale: f32,
    /// Mean screen-space gradient that triggers densification, px (reference 2e-4).
    pub grad_threshold: f32,
    /// Prune above this screen radius, pixels of the map's images (reference 20 at 640 px).
    pub max_screen_radius: f32,
    /// Unseen Gaussians get `opacity_reset_value` every this many iterations (501, 0.4).
    pub opacity_reset_every: u64,
    pub opacity_reset_value: f32,
    /// 1 of this many valid pixels seeds a Gaussian: first keyframe (32) and others (64).
    pub downsample_first: u32,
    pub downsample: u32,
    /// Seed scales: `"reference"` (`sqrt(point_size · knn_d²)`, about a fifth of the seed
    /// spacing) or `"paper"` (the mean distance to the 3 nearest seeds: no holes to grow out of).
    pub seed_scale: String,
    /// Target of the normal loss (spec 10.6): `"none"` (no normal term), or `"depth"`: normals
    /// of the keyframe's tracked depth (camera frame, `normals_from_depth` of the view's depth),
    /// so the normal term has a target when no prior gives normals (issue 13, item 5).
    pub normal_target: String,
    /// Loss weights (spec 10.7): colour L1 0.95, inverse-depth L1 0.25, normal 0.01, scale 10.
    pub lambda_color: f32,
    pub lambda_depth: f32,
    pub lambda_normal: f32,
    pub lambda_scale: f32,
    /// Joint pose + map refinement at the end (spec 11.3): iterations (reference 2000), SSIM
    /// weight (0.2), pose and exposure optimisation, final factor of the means' learning rate.
    pub refine_iters: u32,
    pub refine_ssim: f32,
    pub refine_poses: bool,
    pub refine_exposure: bool,
    pub refine_lr_final: f32,
    /// Estimate each keyframe's exposure `e^a I + b` online as well (the reference: only in
    /// the refinement): fitted in closed form to the map's render when the keyframe joins (its
    /// Gaussians are seeded with it undone) and at each of its renders, the map's first
    /// keyframe fixing the colour scale (`hislam_splat::online::MapConfig::online_exposure`).
    /// For cameras with automatic exposure (TUM); docs/map.md, "Exposure".
    pub online_exposure: bool,
    /// Worker threads (from the runtime, `hislam_runtime::workers`) that the rendering kernels
    /// of each mapping and refinement iteration split their tiles and Gaussians over. The CPU
    /// kernels' results are bit-identical for any count, so this changes the speed only
    /// (1: the actor's own thread alone; at most `MAX_THREADS`, 64).
    pub threads: usize,
}

impl Default for MapUpdateParams {
    fn default() -> Self {
        let m = MapConfig::default();
        let r = RefineConfig::default();
        Self {
            optimizer: "actor".into(),
            deform: "actor".into(),
            downscale: 2.0,
            normal_target: "none".into(),
            delay: 3,
            window: m.window,
            random_views: m.random_views,
            views_per_iter: m.views_per_iter,
            iters: m.iters,
            init_iters: m.init_iters,
            init_densify_every: m.init_densify_every,
            init_opacity_reset_at: m.init_opacity_reset_at,
            densify_every: m.densify_every,
            densify_offset: m.densify_offset,
            min_opacity: m.densify.min_opacity,
            clone_max_scale: m.densify.clone_max_scale,
            max_scale: m.densify.max_scale,
            grad_threshold: m.densify.grad_threshold,
            max_screen_radius: m.max_screen_radius,
            opacity_reset_every: m.opacity_reset_every,
            opacity_reset_value: m.opacity_reset_value,
            downsample_first: m.downsample_first,
            downsample: m.downsample,
            seed_scale: "reference".into(),
            lambda_color: m.train.lambda_color,
            lambda_depth: m.train.lambda_depth,
            lambda_normal: m.train.lambda_normal,
            lambda_scale: m.train.lambda_scale,
            refine_iters: r.iters,
            refine_ssim: r.lambda_ssim,
            refine_poses: r.poses,
            refine_exposure: r.exposure,
            refine_lr_final: r.lr_final_factor,
            online_exposure: m.online_exposure,
            threads: 1,
        }
    }
}

impl MapUpdateParams {
    fn config(&self) -> MapConfig {
        let d = MapConfig::default();
        MapConfig {
            train: hislam_splat::train::TrainConfig {
                lambda_color: self.lambda_color,
                lambda_depth: self.lambda_depth,
                lambda_normal: self.lambda_normal,
                lambda_scale: self.lambda_scale,
                ..d.train
            },
            window: self.window,
            random_views: self.random_views,
            views_per_iter: self.views_per_iter,
            iters: self.iters,
            init_iters: self.init_iters,
            init_densify_every: self.init_densify_every,
            init_opacity_reset_at: self.init_opacity_reset_at,
            init_densify: d.init_densify,
            densify_every: self.densify_every,
            densify_offset: self.densify_offset,
            densify: hislam_splat::train::DensifyConfig {
                grad_threshold: self.grad_threshold,
                clone_max_scale: self.clone_max_scale,
                min_opacity: self.min_opacity,
                max_scale: self.max_scale,
            },
            max_screen_radius: self.max_screen_radius,
            opacity_reset_every: self.opacity_reset_every,
            opacity_reset_value: self.opacity_reset_value,
            downsample_first: self.downsample_first,
            downsample: self.downsample,
            adaptive_point_size: self.seed_scale != "paper",
            online_exposure: self.online_exposure,
            exposure_fit: d.exposure_fit,
        }
    }

    fn refine(&self) -> RefineConfig {
        RefineConfig {
            iters: self.refine_iters,
            lambda_ssim: self.refine_ssim,
            lr_final_factor: self.refine_lr_final,
            poses: self.refine_poses,
            exposure: self.refine_exposure,
        }
    }

    fn check(&self) -> Result<(), ParamError> {
        let bad = |k: &str, why: &str| Err(ParamError::new(Some(k), why.to_string()));
        if !(self.downscale.is_finite() && (1.0..=16.0).contains(&self.downscale)) {
            return bad("downscale", "must be in [1, 16]");
        }
        for (k, v) in [("optimizer", &self.optimizer), ("deform", &self.deform)] {
            if v != "actor" && v != "kernel" {
                return bad(k, "must be \"actor\" or \"kernel\"");
            }
        }
        if self.normal_target != "none" && self.normal_target != "depth" {
            return bad("normal_target", "must be \"none\" or \"depth\"");
        }
        if self.seed_scale != "reference" && self.seed_scale != "paper" {
            return bad("seed_scale", "must be \"reference\" or \"paper\"");
        }
        if self.window == 0 {
            return bad("window", "must be >= 1");
        }
        super::check_threads(self.threads)?;
        if self.downsample == 0 || self.downsample_first == 0 {
            return bad("downsample", "must be >= 1");
        }
        if self.densify_every > 0 && self.densify_offset >= self.densify_every {
            return bad("densify_offset", "must be below densify_every");
        }
        if !(self.opacity_reset_value > 0.0 && self.opacity_reset_value < 1.0) {
            return bad("opacity_reset_value", "must be in (0, 1)");
        }
        if !(self.refine_lr_final > 0.0 && self.refine_lr_final.is_finite()) {
            return bad("refine_lr_final", "must be > 0");
        }
        let ws = [
            ("lambda_color", self.lambda_color),
            ("lambda_depth", self.lambda_depth),
            ("lambda_normal", self.lambda_normal),
            ("lambda_scale", self.lambda_scale),
            ("refine_ssim", self.refine_ssim),
        ];
        for (k, v) in ws {
            if !(v.is_finite() && v >= 0.0) {
                return bad(k, "must be finite and >= 0");
            }
        }
        Ok(())
    }
}

pub const INPUTS: &[PortSpec] = &[
    PortSpec::required("keyframes", MsgType::Keyframe),
    PortSpec::required("frames", MsgType::Frame),
    PortSpec::optional("post_frames", MsgType::Frame),
    // Optional: with `optimizer` / `deform = "kernel"` nothing is requested.
    PortSpec::optional("adam_replies", MsgType::MapAdamReply),
    PortSpec::optional("deform_replies", MsgType::MapDeformReply),
];
pub const OUTPUTS: &[PortSpec] = &[
    PortSpec::optional("keyframes", MsgType::Keyframe),
    PortSpec::optional("adam_requests", MsgType::MapAdamRequest),
    PortSpec::optional("deform_requests", MsgType::MapDeformRequest),
    PortSpec::optional("map", MsgType::GaussianMap),
    PortSpec::optional("map_progress", MsgType::GaussianMap),
];

/// A keyframe waiting to join the map.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Candidate {
    stamp_ns: i64,
    kf: Arc<Keyframe>,
    frame: Arc<Frame>,
    /// Newer keyframes seen since it came.
    newer: u32,
}

/// What the actor is doing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
enum Phase {
    /// Nothing outstanding.
    Idle,
    /// Waiting for deformation reply `id`.
    Deform { id: u64 },
    /// Waiting for step `id` of a batch of mapping iterations, `left` more after it.
    Iterate { id: u64, left: u32, initial: bool },
    /// Waiting for refinement step `id` on keyframe `kf`.
    Refine { id: u64, kf: u32 },
    /// The outputs are out.
    Done,
}

#[derive(Debug, Serialize, Deserialize)]
struct State {
    map: OnlineMap,
    phase: Phase,
    /// Keyframe messages not handled yet (input order).
    pending: VecDeque<Message>,
    /// Frames whose keyframe message may still come (newer than the newest keyframe seen).
    frames: BTreeMap<u64, (i64, Arc<Frame>)>,
    candidates: BTreeMap<u64, Candidate>,
    /// Per keyframe in the map: stamp and its latest estimate from tracking.
    in_map: BTreeMap<u64, (i64, Arc<Keyframe>)>,
    /// Keyframes whose pose changed since their Gaussians last moved: the pose they follow.
    motions: BTreeMap<u64, Se3Data>,
    /// Mapping batches to run: (iterations, initial).
    todo: VecDeque<(u32, bool)>,
    newest_frame: Option<u64>,
    next_id: u64,
    ended: bool,
    /// Meta of the requests sent now: the keyframe message being handled (input order), or at
    /// the end the newest frame (all frames are in by then). Never the last message to arrive:
    /// that depends on how the two input streams interleave.
    work_meta: Meta,
    /// The newest frame seen.
    last_frame: Meta,
    /// Keyframe poses `T_cw` moved by the refinement, in f64 (the render cameras hold f32).
    refined: BTreeMap<u32, Se3Data>,
    /// Sums for the summary line: online iterations' loss and PSNR.
    psnr_sum: f64,
    psnr_n: u64,
    refine_psnr: Vec<f64>,
    dropped: u64,
    /// Keyframes older than the newest one when they first came (the frontend's post-keyframes,
    /// inserted at the end of stream): their latest estimate, decided at the end of input, when
    /// their image (`post_frames`) is certainly in.
    #[serde(default)]
    late: BTreeMap<u64, Arc<Keyframe>>,
    /// Images of those keyframes from `post_frames`.
    #[serde(default)]
    post_frames: BTreeMap<u64, (i64, Arc<Frame>)>,
}

/// A `T_cw` as plain data (translation, xyzw quaternion) for snapshots.
type Se3Data = ([f64; 3], [f64; 4]);

/// The `map.update` actor.
#[derive(Debug)]
pub struct MapUpdate {
    p: MapUpdateParams,
    st: State,
    /// With `optimizer = "kernel"`: the in-process optimiser (its state is part of snapshots).
    adam: Option<MapAdam>,
    /// A reply computed in-process, applied by the next turn of [`MapUpdate::pump`].
    inline_adam: Option<MapAdamReply>,
    inline_deform: Option<MapDeformReply>,
}

impl MapUpdate {
    pub fn build(table: &toml::Table, _ctx: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: MapUpdateParams = parse_params(table)?;
        p.check()?;
        Ok(Box::new(MapUpdate::new(p)))
    }

    pub fn new(p: MapUpdateParams) -> Self {
        let map = OnlineMap::new(p.config());
        let adam = (p.optimizer == "kernel").then(|| MapAdam::new(MapAdamParams::default()));
        MapUpdate {
            p,
            adam,
            inline_adam: None,
            inline_deform: None,
            st: State {
                map,
                phase: Phase::Idle,
                pending: VecDeque::new(),
                frames: BTreeMap::new(),
                candidates: BTreeMap::new(),
                in_map: BTreeMap::new(),
                motions: BTreeMap::new(),
                todo: VecDeque::new(),
                newest_frame: None,
                next_id: 0,
                ended: false,
                work_meta: Meta::default(),
                last_frame: Meta::default(),
                refined: BTreeMap::new(),
                psnr_sum: 0.0,
                psnr_n: 0,
                refine_psnr: Vec::new(),
                dropped: 0,
                late: BTreeMap::new(),
                post_frames: BTreeMap::new(),
            },
        }
    }

    fn fail(&self, why: impl std::fmt::Display) -> ActorError {
        ActorError::failed(format!("map.update: {why}"))
    }

    /// The map's view of keyframe `kf` seen in `frame`: image at the map's size, camera with
    /// the pose, and the tracked depth sampled from the coarse inverse depth.
    fn view_of(&self, kf: &Keyframe, frame: &Frame, id: u64) -> Result<TrainView, ActorError> {
        let (w, h) = (frame.image.width as usize, frame.image.height as usize);
        let c = &frame.camera;
        let mw = ((w as f64 / self.p.downscale).round() as usize).max(8);
        let mh = ((h as f64 / self.p.downscale).round() as usize).max(8);
        let rgb8 = resize_bilinear_u8(&frame.image.data, w, h, 3, mw, mh)
            .map_err(|e| self.fail(format!("frame {id}: {e}")))?;
        let rgb: Vec<f32> = rgb8.iter().map(|v| *v as f32 / 255.0).collect();
        // Half-pixel-centred resize: map pixel X covers frame pixel (X + 0.5) / s - 0.5.
        let (sx, sy) = (mw as f64 / w as f64, mh as f64 / h as f64);
        let (fx, fy) = (c.fx * sx, c.fy * sy);
        let (cx, cy) = ((c.cx + 0.5) * sx - 0.5, (c.cy + 0.5) * sy - 0.5);
        let t_cw = se3_cw_of_pose(&kf.pose)
            .ok_or_else(|| self.fail(format!("keyframe {id}: non-finite pose")))?;
        let r = t_cw.rotation_matrix();
        let camera = RenderCamera {
            width: mw as u32,
            height: mh as u32,
            fx: fx as f32,
            fy: fy as f32,
            cx: cx as f32,
            cy: cy as f32,
            rot_cw: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)] as f32)),
            t_cw: [t_cw.t.x as f32, t_cw.t.y as f32, t_cw.t.z as f32],
        };
        let depth = self.resample_depth(kf, &camera, id)?;
        let normal_prior = (self.p.normal_target == "depth")
            .then(|| hislam_splat::cpu::normals_from_depth(&depth, &camera));
        Ok(TrainView {
            camera,
            rgb,
            depth: Some(depth),
            normal_prior,
        })
    }

    fn id32(&self, frame: u64) -> Result<u32, ActorError> {
        u32::try_from(frame).map_err(|_| self.fail(format!("frame index {frame} exceeds u32")))
    }

    /// Handles one keyframe message (in input order). Returns false when it must wait for its
    /// frame.
    fn handle(&mut self, msg: &Message, ctx: &mut Ctx) -> Result<bool, ActorError> {
        let Payload::Keyframe(kf) = &msg.payload else {
            return Ok(true);
        };
        let f = msg.meta.frame;
        if let Some(c) = self.st.candidates.get_mut(&f) {
            match kf.status {
                KeyframeStatus::Active => c.kf = kf.clone(),
                KeyframeStatus::Removed => {
                    self.st.candidates.remove(&f);
                }
            }
            return Ok(true);
        }
        if self.st.in_map.contains_key(&f) {
            let id = self.id32(f)?;
            match kf.status {
                KeyframeStatus::Active => {
                    let frame_view = self.st.map.views.get(&id).map(|v| v.view.camera);
                    if let Some(cam) = frame_view {
                        let old = se3_of_camera(&cam);
                        self.st
                            .motions
                            .entry(f)
                            .or_insert_with(|| parts_of_se3(&old));
                        let t_cw = se3_cw_of_pose(&kf.pose)
                            .ok_or_else(|| self.fail(format!("keyframe {f}: non-finite pose")))?;
                        let mv = &self.st.map.views[&id];
                        let mut view = mv.view.clone();
                        set_pose(&mut view.camera, &t_cw);
                        view.depth = Some(self.resample_depth(kf, &view.camera, f)?);
                        self.st.map.set_view(id, view).map_err(|e| self.fail(e))?;
                    }
                    if let Some(e) = self.st.in_map.get_mut(&f) {
                        e.1 = kf.clone();
                    }
                }
                KeyframeStatus::Removed => {
                    self.st.map.remove_keyframe(id);
                    self.st.in_map.remove(&f);
                    self.st.motions.remove(&f);
                }
            }
            return Ok(true);
        }
        if self.take_late(f, kf) {
            return Ok(true);
        }
        if kf.status == KeyframeStatus::Removed {
            return Ok(true);
        }
        // A new keyframe: it needs its frame.
        let Some((stamp, frame)) = self.st.frames.get(&f).cloned() else {
            if !self.st.ended {
                return Ok(false);
            }
            self.st.dropped += 1;
            ctx.warn(format!("map: keyframe {f} has no frame; not mapped"));
            return Ok(true);
        };
        for c in self.st.candidates.values_mut() {
            c.newer += 1;
        }
        self.st.candidates.insert(
            f,
            Candidate {
                stamp_ns: stamp,
                kf: kf.clone(),
                frame,
                newer: 0,
            },
        );
        self.st.newest_frame = Some(self.st.newest_frame.map_or(f, |n| n.max(f)));
        // Frames up to this keyframe can no longer become keyframes.
        self.st.frames = self.st.frames.split_off(&(f + 1));
        let ready: Vec<u64> = self
            .st
            .candidates
            .iter()
            .filter(|(_, c)| c.newer >= self.p.delay)
            .map(|(k, _)| *k)
            .collect();
        for k in ready {
            self.join(k, ctx)?;
        }
        Ok(true)
    }

    /// Inverse depth of `kf` resampled at `cam`'s pixels, as z-depth (0 = invalid).
    fn resample_depth(
        &self,
        kf: &Keyframe,
        cam: &RenderCamera,
        f: u64,
    ) -> Result<Vec<f32>, ActorError> {
        let (gw, gh) = (kf.inv_depth.width as usize, kf.inv_depth.height as usize);
        if kf.inv_depth.data.len() != gw * gh || gw == 0 || gh == 0 {
            return Err(self.fail(format!("keyframe {f}: bad inverse-depth grid {gw}x{gh}")));
        }
        let g = &kf.camera;
        let (mw, mh) = (cam.width as usize, cam.height as usize);
        let mut depth = vec![0.0f32; mw * mh];
        for y in 0..mh {
            for x in 0..mw {
                let nx = (x as f64 - cam.cx as f64) / cam.fx as f64;
                let ny = (y as f64 - cam.cy as f64) / cam.fy as f64;
                let u = (g.fx * nx + g.cx) as f32;
                let v = (g.fy * ny + g.cy) as f32;
                let d =
                    sample_bilinear(&kf.inv_depth.data, gw, gh, u, v, Border::Clamp).unwrap_or(0.0);
                if d.is_finite() && d > 1e-6 {
                    depth[y * mw + x] = 1.0 / d;
                }
            }
        }
        Ok(depth)
    }

    /// Keyframe `k` joins the map; its mapping iterations are queued.
    fn join(&mut self, k: u64, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Some(c) = self.st.candidates.remove(&k) else {
            return Ok(());
        };
        let view = self.view_of(&c.kf, &c.frame, k)?;
        let id = self.id32(k)?;
        let first = self.st.map.views.is_empty();
        let seeded = self
            .st
            .map
            .add_keyframe_with(id, view, super::par(self.p.threads), ctx.rng())
            .map_err(|e| self.fail(format!("keyframe {k}: {e}")))?;
        if seeded == 0 {
            ctx.warn(format!(
                "map: keyframe {k} has no valid tracked depth; no Gaussians seeded from it \
                 (it still supervises the colour)"
            ));
        }
        self.st.in_map.insert(k, (c.stamp_ns, c.kf));
        if first {
            self.st.todo.push_back((self.p.init_iters, true));
        } else {
            self.st.todo.push_back((self.p.iters, false));
        }
        Ok(())
    }

    fn new_id(&mut self) -> u64 {
        let id = self.st.next_id;
        self.st.next_id += 1;
        id
    }

    /// Sends the deformation of every moved keyframe; false when nothing moved.
    fn send_deform(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        let mut motions = Vec::new();
        for (f, old) in std::mem::take(&mut self.st.motions) {
            let Some(v) = self.id32(f).ok().and_then(|id| self.st.map.views.get(&id)) else {
                continue;
            };
            let (nt, nq) = parts_of_se3(&se3_of_camera(&v.view.camera));
            if (nt, nq) == old {
                continue;
            }
            motions.push(KeyframeMotion {
                frame: f,
                old_t_cw: old.0,
                old_q_cw: old.1,
                new_t_cw: nt,
                new_q_cw: nq,
                scale: 1.0,
            });
        }
        if motions.is_empty() {
            return Ok(false);
        }
        let id = self.new_id();
        let req = MapDeformRequest {
            id,
            gaussians: set_from_gaussians(&self.st.map.gaussians),
            motions,
        };
        if self.p.deform == "kernel" {
            self.inline_deform = Some(MapDeform::answer(&req).map_err(|e| self.fail(e))?);
        } else {
            let meta = self.st.work_meta;
            ctx.emit(
                "deform_requests",
                &meta,
                Payload::MapDeformRequest(Arc::new(req)),
            )?;
        }
        self.st.phase = Phase::Deform { id };
        Ok(true)
    }

    /// Sends the gradients of one mapping iteration.
    fn send_iteration(
        &mut self,
        left: u32,
        initial: bool,
        ctx: &mut Ctx,
    ) -> Result<(), ActorError> {
        let ids = if initial {
            self.st
                .map
                .window
                .back()
                .copied()
                .into_iter()
                .collect::<Vec<_>>()
        } else {
            self.st.map.pick_views(ctx.rng())
        };
        let (grads, stats) = self
            .st
            .map
            .gradients(&ids, initial, super::par(self.p.threads))
            .map_err(|e| self.fail(e))?;
        let grads = params_from_grads(&grads);
        let bad = nonfinite(&grads);
        if bad > 0 {
            ctx.warn(format!(
                "map: iteration {} (keyframe {}): {bad} non-finite gradient values, treated as 0",
                self.st.map.iteration,
                self.st.map.window.front().copied().unwrap_or(0)
            ));
        }
        self.st.psnr_sum += stats.psnr;
        self.st.psnr_n += 1;
        let id = self.new_id();
        let req = MapAdamRequest {
            id,
            layout: layout_msgs(self.st.map.take_layout()),
            grads,
            lr_means_factor: 1.0,
            camera: None,
        };
        self.request_step(req, ctx)?;
        self.st.phase = Phase::Iterate { id, left, initial };
        Ok(())
    }

    /// Sends an optimiser request, or answers it in-process (`optimizer = "kernel"`).
    fn request_step(&mut self, req: MapAdamRequest, ctx: &mut Ctx) -> Result<(), ActorError> {
        if let Some(a) = self.adam.as_mut() {
            let r = a
                .answer(&req)
                .map_err(|e| ActorError::failed(format!("map.update: optimiser: {e}")))?;
            self.inline_adam = Some(r);
            return Ok(());
        }
        let meta = self.st.work_meta;
        ctx.emit(
            "adam_requests",
            &meta,
            Payload::MapAdamRequest(Arc::new(req)),
        )
    }

    /// Sends refinement iteration `it` (on a random keyframe).
    fn send_refine(&mut self, it: u32, ctx: &mut Ctx) -> Result<(), ActorError> {
        let keys: Vec<u32> = self.st.map.views.keys().copied().collect();
        let kf = keys[ctx.rng().random_range(0..keys.len())];
        let cfg = self.p.refine();
        let g = self
            .st
            .map
            .refine_gradients(kf, &cfg, super::par(self.p.threads))
            .map_err(|e| self.fail(e))?;
        self.st.refine_psnr.push(g.psnr);
        let id = self.new_id();
        let req = MapAdamRequest {
            id,
            layout: layout_msgs(self.st.map.take_layout()),
            grads: params_from_grads(&g.gaussians),
            lr_means_factor: cfg.lr_means_factor(it),
            camera: Some((kf as u64, g.camera)),
        };
        self.request_step(req, ctx)?;
        self.st.phase = Phase::Refine { id, kf };
        Ok(())
    }

    /// Runs whatever can run now, in input order, until a reply is awaited or nothing is left.
    fn pump(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        loop {
            if let Some(r) = self.inline_adam.take() {
                self.apply_adam(&r, ctx)?;
                continue;
            }
            if let Some(r) = self.inline_deform.take() {
                self.apply_deform(&r)?;
                continue;
            }
            if self.st.phase != Phase::Idle {
                return Ok(());
            }
            if let Some(&(n, initial)) = self.st.todo.front() {
                if self.send_deform(ctx)? {
                    continue;
                }
                self.st.todo.pop_front();
                if n > 0 && !self.st.map.views.is_empty() {
                    self.send_iteration(n - 1, initial, ctx)?;
                }
                continue;
            }
            if let Some(msg) = self.st.pending.front().cloned() {
                self.st.work_meta = msg.meta;
                if !self.handle(&msg, ctx)? {
                    return Ok(());
                }
                self.st.pending.pop_front();
                continue;
            }
            if !self.st.ended {
                return Ok(());
            }
            self.st.work_meta = self.st.last_frame;
            self.late_to_candidates(ctx);
            if let Some(k) = self.st.candidates.keys().next().copied() {
                self.join(k, ctx)?;
                continue;
            }
            if self.send_deform(ctx)? {
                continue;
            }
            if self.p.refine_iters > 0 && !self.st.map.views.is_empty() {
                let started = self.st.refine_psnr.len() as u32;
                if started < self.p.refine_iters {
                    self.send_refine(started, ctx)?;
                    continue;
                }
            }
            if self.st.phase == Phase::Idle {
                if self.p.online_exposure {
                    // After the refinement: the map's colours in the median exposure.
                    let m = self.st.map.normalise_exposure();
                    if m != 0.0 {
                        ctx.warn(format!(
                            "map: colours moved from the first keyframe's exposure to the \
                             median keyframe's (gain {:.4}; the {} keyframes' exposure gains \
                             now {})",
                            m.exp(),
                            self.st.map.views.len(),
                            exposure_range(&self.st.map)
                        ));
                    }
                }
                self.finish(ctx)?;
            }
            return Ok(());
        }
    }

    fn on_adam(&mut self, r: &MapAdamReply, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.apply_adam(r, ctx)?;
        self.pump(ctx)
    }

    /// Applies an optimiser reply; sends the next iteration of a batch (not [`Self::pump`]).
    fn apply_adam(&mut self, r: &MapAdamReply, ctx: &mut Ctx) -> Result<(), ActorError> {
        let n = self.st.map.gaussians.len();
        let mut step = step_from_params(&r.step, n).map_err(|e| self.fail(e))?;
        let bad = nonfinite(&r.step);
        if bad > 0 {
            // Rejected: the parameters stay; the iteration still counts (schedule unchanged).
            ctx.warn(format!(
                "map: iteration {} (keyframe {}): optimiser step with {bad} non-finite values \
                 rejected",
                self.st.map.iteration,
                self.st.map.window.front().copied().unwrap_or(0)
            ));
            step = hislam_splat::GaussianStep::zeros(n);
        }
        match self.st.phase {
            Phase::Iterate { id, left, initial } if id == r.id => {
                self.st
                    .map
                    .apply_step(&step, initial, ctx.rng())
                    .map_err(|e| self.fail(e))?;
                self.st.phase = Phase::Idle;
                if left > 0 {
                    self.send_iteration(left - 1, initial, ctx)?;
                } else if ctx.is_connected("map_progress") {
                    let map = self.map_message();
                    let meta = self.st.work_meta;
                    ctx.emit("map_progress", &meta, Payload::GaussianMap(Arc::new(map)))?;
                }
            }
            Phase::Refine { id, kf } if id == r.id => {
                self.st
                    .map
                    .gaussians
                    .apply_step(&step)
                    .map_err(|e| self.fail(e))?;
                if let Some((k, d)) = r.camera {
                    if k != kf as u64 {
                        return Err(self.fail(format!("camera step for {k}, asked for {kf}")));
                    }
                    if d.iter().all(|v| v.is_finite()) {
                        // The refinement moves the f64 pose (from the tracker's, first time).
                        let base = match self.st.refined.get(&kf) {
                            Some((t, q)) => super::se3_of_parts(*t, *q),
                            None => self
                                .st
                                .in_map
                                .get(&(kf as u64))
                                .and_then(|(_, k)| se3_cw_of_pose(&k.pose)),
                        }
                        .ok_or_else(|| self.fail(format!("keyframe {kf}: no pose to refine")))?;
                        let v = self.st.map.views.get_mut(&kf).ok_or_else(|| {
                            ActorError::failed(format!("map.update: keyframe {kf} vanished"))
                        })?;
                        let xi = Vector6::from_fn(|i, _| d[i] as f64);
                        let t = Se3::exp(&xi).compose(&base);
                        set_pose(&mut v.view.camera, &t);
                        self.st.refined.insert(kf, parts_of_se3(&t));
                        v.exposure[0] += d[6];
                        v.exposure[1] += d[7];
                    }
                }
                self.st.phase = Phase::Idle;
            }
            _ => {
                return Err(self.fail(format!(
                    "unexpected optimiser reply {} in {:?}",
                    r.id, self.st.phase
                )));
            }
        }
        Ok(())
    }

    fn on_deform(&mut self, r: &MapDeformReply, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.apply_deform(r)?;
        self.pump(ctx)
    }

    fn apply_deform(&mut self, r: &MapDeformReply) -> Result<(), ActorError> {
        match self.st.phase {
            Phase::Deform { id } if id == r.id => {
                let g = gaussians_from_set(&r.gaussians).map_err(|e| self.fail(e))?;
                if g.len() != self.st.map.gaussians.len()
                    || g.anchors != self.st.map.gaussians.anchors
                {
                    return Err(self.fail("the deformation reply changed the Gaussians' layout"));
                }
                self.st.map.gaussians = g;
                self.st.phase = Phase::Idle;
                Ok(())
            }
            _ => Err(self.fail(format!(
                "unexpected deformation reply {} in {:?}",
                r.id, self.st.phase
            ))),
        }
    }
}

/// Non-finite values among a message's per-Gaussian arrays (gradients or a step).
/// `min .. max` of the keyframes' exposure gains `e^a`, after the median's move.
fn exposure_range(map: &OnlineMap) -> String {
    let a = map.views.values().map(|v| v.exposure[0]);
    let lo = a.clone().fold(f32::INFINITY, f32::min);
    let hi = a.fold(f32::NEG_INFINITY, f32::max);
    format!("{:.3} .. {:.3}", lo.exp(), hi.exp())
}

fn nonfinite(p: &hislam_msgs::GaussianParams) -> usize {
    [
        &p.means,
        &p.rotations,
        &p.log_scales,
        &p.opacity_logits,
        &p.colors,
    ]
    .iter()
    .map(|v| v.iter().filter(|x| !x.is_finite()).count())
    .sum()
}

fn layout_msgs(v: Vec<adam::LayoutChange>) -> Vec<LayoutChange> {
    v.into_iter()
        .map(|c| match c {
            adam::LayoutChange::Append(n) => LayoutChange::Append(n as u32),
            adam::LayoutChange::Retain(k) => LayoutChange::Retain(k),
            adam::LayoutChange::Reset(ids) => {
                LayoutChange::Reset(ids.into_iter().map(|i| i as u32).collect())
            }
        })
        .collect()
}

/// The `T_cw` of a render camera.
fn se3_of_camera(c: &RenderCamera) -> Se3 {
    super::se3_of_rigid(&hislam_splat::deform::RigidCw {
        rot: c.rot_cw.map(|r| r.map(f64::from)),
        t: c.t_cw.map(f64::from),
    })
}

fn set_pose(c: &mut RenderCamera, t_cw: &Se3) {
    let r = t_cw.rotation_matrix();
    c.rot_cw = std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)] as f32));
    c.t_cw = [t_cw.t.x as f32, t_cw.t.y as f32, t_cw.t.z as f32];
}

impl Actor for MapUpdate {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        match (port, &msg.payload) {
            ("keyframes", Payload::Keyframe(_)) => {
                ctx.emit("keyframes", &msg.meta, msg.payload.clone())?;
                self.st.pending.push_back(msg.clone());
                self.pump(ctx)
            }
            ("frames", Payload::Frame(f)) => {
                let newer = self.st.newest_frame.is_none_or(|n| msg.meta.frame > n);
                if newer {
                    self.st
                        .frames
                        .insert(msg.meta.frame, (msg.meta.stamp_ns, f.clone()));
                }
                if self.st.last_frame.frame <= msg.meta.frame {
                    self.st.last_frame = Meta { seq: 0, ..msg.meta };
                }
                self.pump(ctx)
            }
            ("post_frames", Payload::Frame(f)) => {
                self.st
                    .post_frames
                    .insert(msg.meta.frame, (msg.meta.stamp_ns, f.clone()));
                self.pump(ctx)
            }
            ("adam_replies", Payload::MapAdamReply(r)) => self.on_adam(r, ctx),
            ("deform_replies", Payload::MapDeformReply(r)) => self.on_deform(r, ctx),
            _ => Err(ActorError::input(
                port,
                format!("unexpected {} message", msg.payload.msg_type()),
            )),
        }
    }

    fn flush(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.st.ended = true;
        self.pump(ctx)
    }

    fn awaiting_feedback(&self) -> bool {
        !matches!(self.st.phase, Phase::Idle | Phase::Done)
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        let adam = self.adam.as_ref().map(|a| a.snapshot()).transpose()?;
        postcard::to_allocvec(&(&self.st, adam)).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        let (st, adam): (State, Option<Vec<u8>>) =
            postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        self.st = st;
        match (self.adam.as_mut(), adam) {
            (Some(a), Some(b)) => a.restore(&b)?,
            (None, None) => {}
            _ => {
                return Err(ActorError::Snapshot(
                    "snapshot and params disagree on optimizer = \"kernel\"".into(),
                ));
            }
        }
        Ok(())
    }
}

#[path = "update_late.rs"]
mod late;
#[path = "update_out.rs"]
mod out;

#[cfg(test)]
#[path = "update_tests.rs"]
mod tests;
