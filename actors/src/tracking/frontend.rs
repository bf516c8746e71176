//! `tracking.frontend`: keyframe buffer, factor graph, initialisation and the per-keyframe local
//! update of DROID-SLAM / HI-SLAM2 (spec §6.8, §6.9). The flow operator is, by default in
//! `graph.toml`, a separate `tracking.flow` actor (`flow = "actor"`): each operator call is a
//! [`FlowRequest`] on `flow_requests` and the frontend continues when every shard's
//! [`FlowReply`] has come back on `flow_replies` (a `feedback = true` edge). `flow = "classical"`
//! calls the same operator in-process through the [`Correspondence`] trait (same numbers). Dense
//! BA is, the same way, a separate `tracking.ba` actor (`ba = "actor"`: a [`BaRequest`] on
//! `ba_requests`, the [`BaReply`] on `ba_replies`) or an in-process [`BundleAdjuster`]
//! (`ba = "kernel"` / `"reference"`, same numbers). The frontend keeps the factor graph either way.
//!
//! The frontend is a state machine: keyframes that arrive while a request (flow or BA) is
//! outstanding are
//! queued and taken in arrival order once it is idle, so its outputs do not depend on how its
//! two input ports interleave (record/replay stays exact with the threaded executor).
//!
//! Poses inside are world-to-camera `T_cw`; emitted poses are `T_wc`. Inverse depths are per
//! coarse pixel (1/8 resolution) in the run's normalised scale (mean inverse depth
//! `1 / scale_multiplier` right after initialisation).

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;

use hislam_ba::prior::AlignModel;
use hislam_ba::reference::PriorUse;
use hislam_geom::Se3;
use hislam_msgs::{
    BaReply, BaRequest, Camera, FlowKeyframe, FlowReply, FlowRequest, Frame, ImageF32, Keyframe,
    KeyframeStatus, Message, Meta, MsgType, Payload, PoseStamped, PriorAlign, PriorReply,
    PriorRequest,
};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::ba::{BaParams, BaProblem, BundleAdjuster};
use super::ba_actor::{align_from_msg, align_to_msg, request_from_problem};
use super::graph::{
    Edge, Grid, ProximitySettings, Slot, covisibility, frame_distance, mean, proximity_edges,
    reproject,
};
use super::kernel_ba::renormalized;
use super::operator::{Correspondence, FlowCall, KeyframeView};
use super::pose;
use super::robust::{edge_health, ranges_text};

mod global_ba;
#[path = "loop_closure.rs"]
pub mod loop_closure;

/// Params of `tracking.frontend` (defaults: spec §14 and its hard-coded constants).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FrontendParams {
    /// Flow operator: `"actor"` (requests to `tracking.flow` actors wired to `flow_requests` /
    /// `flow_replies`) or `"classical"` (kernels/flow called in-process; the same numbers).
    pub flow: String,
    /// With `flow = "actor"`: the number of flow actors (shards) answering each request.
    #[schemars(range(min = 1))]
    pub flow_shards: usize,
    /// BA solver: `"actor"` (requests to a `tracking.ba` actor wired to `ba_requests` /
    /// `ba_replies`), or in-process `"kernel"` (kernels/ba) or `"reference"` (the CPU reference
    /// `hislam_ba::reference::SchurBa`). `"actor"` and `"kernel"` give the same numbers with a
    /// kernel-solver actor.
    pub ba: String,
    /// Keyframes collected before initialisation.
    pub warmup: usize,
    /// If the stream ends before `warmup` keyframes, initialise anyway with at least this many
    /// (2: a two-view initialisation, e.g. a short clip whose motion filter kept only its first and
    /// last frame; the filler then interpolates the frames between them).
    pub min_init_keyframes: usize,
    /// Operator calls in each of the three initialisation blocks.
    pub init_iters: usize,
    /// Index distance of the initial edges.
    pub init_radius: usize,
    /// NMS radius of the proximity edges added during initialisation.
    pub init_nms: usize,
    /// Keyframes kept at least during initialisation pruning, and the most removed there.
    pub init_min_keyframes: usize,
    pub init_max_removals: usize,
    /// Operator calls per new keyframe, and after it is kept.
    pub iters1: usize,
    pub iters2: usize,
    /// Edge lifetime in operator calls.
    pub max_age: u32,
    /// Most active edges.
    pub max_factors: usize,
    /// Frame distance (coarse px) below which a keyframe may be removed.
    pub keyframe_thresh: f64,
    /// Covisibility distance below which a keyframe may be removed.
    pub covis_thresh: f64,
    /// Most frame distance for proximity edges (coarse px).
    pub frontend_thresh: f64,
    /// Proximity-edge targets lie in the last `frontend_window` keyframes.
    pub frontend_window: usize,
    pub frontend_radius: usize,
    pub frontend_nms: usize,
    /// Weight of the full (vs translation-only) induced flow in the frame distance.
    pub beta: f64,
    /// Mean inverse depth after initialisation is `1 / scale_multiplier`.
    pub scale_multiplier: f64,
    /// Damping of the reduced camera system (added, and times its diagonal).
    pub eps: f64,
    pub lambda: f64,
    /// A new keyframe whose edges have mean weight below this is declared lost (pose propagated,
    /// keyframe dropped, warning).
    pub lost_weight: f64,
    /// ... or whose confidence-weighted residual (coarse px) is above this after `iters1` calls.
    pub lost_residual: f64,
    /// Pose prediction of a new keyframe (the start of its flow search and BA):
    /// `"constant_velocity"` (the motion between the last two keyframes, per unit of time,
    /// continued to the new keyframe's stamp) or `"constant_position"` (the last keyframe's pose,
    /// DROID-SLAM's rule, spec §6.9.6).
    pub motion_model: String,
    /// The largest ratio of the new keyframe's time gap to the last one that the
    /// constant-velocity prediction extrapolates (longer gaps are predicted with this ratio).
    pub max_extrapolation: f64,
    /// Initial inverse depth of a new keyframe: `"warp"` (the last keyframe's inverse depth carried
    /// to the predicted pose, holes filled from their neighbours) or `"mean"` (its mean, a constant
    /// map: DROID-SLAM's rule, spec §6.9.6).
    pub depth_init: String,
    /// Huber threshold (coarse px) on each pixel's reprojection residual in every BA call:
    /// larger residuals are down-weighted by `huber / |r|`, so confidently wrong matches of a
    /// classical operator cannot pull the poses (0: least squares, the reference).
    pub huber: f64,
    /// Rotation of a new keyframe, and of the keyframes initialisation starts from:
    /// `"image"` (the global rigid image motion against the previous keyframe, within
    /// ±`rotation_radius` coarse px: see `tracking::predict`) or `"motion"` (the motion model's
    /// rotation; identity at initialisation, the reference).
    pub rotation_prior: String,
    /// Shift search radius of the `"image"` rotation prior (coarse px).
    pub rotation_radius: i32,
    /// Start of initialisation: `"two_view"` (relative poses of consecutive warm-up keyframes
    /// from their own flow, a robust essential matrix or rotation only, and triangulated inverse
    /// depths: `tracking::bootstrap`) or `"none"` (identity poses, inverse depth 1: the
    /// reference).
    pub init_bootstrap: String,
    /// With `"two_view"`: the least fraction of consecutive warm-up pairs whose translation
    /// the flow determines (enough parallax); below it the oldest warm-up keyframe is dropped
    /// and initialisation waits for the next one.
    pub init_min_translated: f64,
    /// ... at most this many times (then it initialises on what it has).
    pub init_max_deferrals: u32,
    /// Depth priors (docs/priors.md): `"none"`, or `"actor"`: one request per keyframe to a prior
    /// actor wired to `prior_requests` / `prior_replies`; the keyframe waits for its reply.
    pub prior: String,
    /// How priors are aligned to the map (spec §7): `"auto"` (`"fixed"` for metric depth, the
    /// RGB-D mode, in which the prior is a term of every BA call and fixes the scale; `"grid"`,
    /// JDSA's 2x2 scale grid, for relative priors), `"scale"`, `"scale_shift"`, `"fixed"`,
    /// `"grid"` (the last four per keyframe after every BA call but the first of an update,
    /// spec §7.3, except `"fixed"`).
    pub prior_align: String,
    /// Weight `α` of the prior residual against the reprojection weights `0.001·w` (spec
    /// `mono_depth_alpha`: 0.001 Replica, 0.01 other data).
    pub prior_alpha: f64,
    /// Prior pixels whose confidence is below this are unknown.
    pub prior_min_confidence: f64,
    /// End-of-stream global BA (spec §11.2, `global_ba`): `"none"` or `"end"`: once the last
    /// keyframe is tracked, two fresh factor graphs over all keyframes (proximity edges by frame
    /// distance), each run for its number of (operator call, BA) steps; the moved keyframes are
    /// emitted before the end of stream. Keyframe images are kept for it (flow actors still
    /// forget them meanwhile and get them again).
    pub global_ba: String,
    /// Most frame distance of a global-BA edge (coarse px; `backend_thresh`).
    pub global_thresh: f64,
    /// Forced temporal edges (`backend_radius`) and NMS radius (`backend_nms`) of its graphs.
    pub global_radius: usize,
    pub global_nms: usize,
    /// Operator + BA steps on the first and on the second graph.
    pub global_steps: [usize; 2],
    /// Keyframes (oldest first) whose poses stay fixed (the gauge; `t0` of the reference).
    pub global_fixed: usize,
    /// Damping of its BA calls (reference: `ε = 1e-2`, `λ = 1e-5`).
    pub global_eps: f64,
    pub global_lambda: f64,
    /// Most edges per keyframe (reference: `min(10⁴, 20·N)`), and at most 10⁴ in all.
    pub global_edges_per_keyframe: usize,
    /// After each graph's first step, edges whose mean confidence is below this are dropped
    /// (the operator found nothing there: they would only cost time); 0 keeps every edge, the
    /// reference.
    pub global_prune: f64,
    /// Loop closure (issue 14, `loop_closure.rs`): `"none"`, or `"actor"`: a `LoopQuery` after
    /// every keyframe update to a `loop.detect` actor (`loop_queries` / `loop_candidates`), the
    /// flow check of its pairs, and a `PgbaRequest` to a `loop.pgba` actor (`pgba_requests` /
    /// `pgba_replies`). Keeps every keyframe's image.
    pub loop_closure: String,
    /// Flow check: a loop pair is accepted when the operator's mean confidence over both of its
    /// edges is at least this.
    pub loop_min_weight: f64,
    /// Gauss-Newton steps (2 iterations each) of one PGBA call.
    pub loop_pgba_steps: usize,
    /// Operator + BA calls that re-settle the window after a PGBA.
    pub loop_settle_calls: usize,
}

impl Default for FrontendParams {
    fn default() -> Self {
        FrontendParams {
            flow: "classical".into(),
            flow_shards: 1,
            ba: "kernel".into(),
            warmup: 12,
            min_init_keyframes: 2,
            init_iters: 8,
            init_radius: 3,
            init_nms: 2,
            init_min_keyframes: 8,
            init_max_removals: 4,
            iters1: 4,
            iters2: 2,
            max_age: 25,
            max_factors: 48,
            keyframe_thresh: 4.0,
            covis_thresh: 0.1,
            frontend_thresh: 16.0,
            frontend_window: 25,
            frontend_radius: 2,
            frontend_nms: 1,
            beta: 0.3,
            scale_multiplier: 2.0,
            eps: 0.1,
            lambda: 1e-4,
            lost_weight: 0.02,
            lost_residual: 4.0,
            motion_model: "constant_position".into(),
            max_extrapolation: 2.0,
            depth_init: "mean".into(),
            huber: 0.0,
            rotation_prior: "motion".into(),
            rotation_radius: 10,
            init_bootstrap: "none".into(),
            init_min_translated: 0.5,
            init_max_deferrals: 8,
            prior: "none".into(),
            prior_align: "auto".into(),
            prior_alpha: 0.01,
            prior_min_confidence: 0.5,
            global_ba: "none".into(),
            global_thresh: 22.0,
            global_radius: 2,
            global_nms: 3,
            global_steps: [4, 8],
            global_fixed: 10,
            global_eps: 1e-2,
            global_lambda: 1e-5,
            global_edges_per_keyframe: 20,
            global_prune: 0.0,
            loop_closure: "none".into(),
            loop_min_weight: 0.05,
            loop_pgba_steps: 3,
            loop_settle_calls: 2,
        }
    }
}

/// Everything the frontend knows, serialised by snapshot.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrontendState {
    pub grid: Option<Grid>,
    pub slots: Vec<Slot>,
    pub active: Vec<Edge>,
    pub inactive: Vec<Edge>,
    pub initialized: bool,
    /// Keyframes received, lost, removed (for the summary and tests).
    pub received: u64,
    pub lost: u64,
    pub removed: u64,
    /// Keyframe messages waiting for the frontend to be idle.
    pub queue: VecDeque<Message>,
    /// The operator-call loop in progress.
    pub iter: Option<Loop>,
    /// The flow request awaiting its replies (`flow = "actor"`).
    pub outstanding: Option<Outstanding>,
    /// Id of the next flow request.
    pub next_request: u64,
    /// The BA request awaiting its reply (`ba = "actor"`).
    pub ba_outstanding: Option<BaOutstanding>,
    /// Id of the next BA request.
    pub next_ba_request: u64,
    /// End of input seen (`flush`), and its work started.
    pub ended: bool,
    pub end_started: bool,
    /// Frames whose images the flow actors hold, and frames they may forget (sent with the next
    /// request).
    pub flow_sent: BTreeSet<u64>,
    pub flow_forget: Vec<u64>,
    /// Frame ranges of keyframes lost one after the other, and whether the last one was lost.
    pub lost_runs: Vec<(u64, u64)>,
    pub last_lost: bool,
    /// Set when a BA call produced non-finite values (the step is not applied).
    pub diverged: bool,
    /// The state before the update in progress, restored when its keyframe is lost.
    pub before: Option<Box<FrontendState>>,
    /// Initialisation attempts deferred for too little parallax, and the frames dropped then.
    pub deferrals: u32,
    pub deferred: Option<(u64, u64)>,
    /// Frames whose prior was requested and not answered yet, and replies not yet attached to
    /// their keyframe (`prior = "actor"`).
    pub prior_pending: BTreeSet<u64>,
    pub prior_ready: BTreeMap<u64, Arc<PriorReply>>,
    /// The alignment model in use, fixed by the first usable prior.
    pub prior_align: Option<PriorAlign>,
    /// Keyframes with a usable prior, and those without (the reasons were warned).
    pub prior_used: u64,
    pub prior_unusable: u64,
    /// The end-of-stream global BA's summary so far, one entry per graph.
    #[serde(default)]
    pub global_log: Vec<String>,
    /// Loop closure (`loop_closure.rs`).
    #[serde(default)]
    pub lc: loop_closure::LoopClosureState,
}

/// What follows an operator-call loop (the steps of spec §6.8 / §6.9 between BA blocks).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Then {
    /// Initialisation: after the bootstrap's operator call (no BA), then after the first, second
    /// and third block.
    Boot,
    Init1,
    Init2,
    Init3,
    /// Per-keyframe update after the `iters1` block (`t1`: slot count when the keyframe came).
    Update1 {
        t0: usize,
        t1: usize,
    },
    /// After the `iters2` block.
    Update2 {
        t0: usize,
    },
    /// End-of-stream global BA (`global_ba`): after the first step on graph 0 or 1 (`first`:
    /// weak edges are dropped), then after its remaining steps.
    Global {
        graph: u8,
        first: bool,
    },
    /// Loop closure: after the flow check of loop edges (no BA), and after the re-settling
    /// calls that follow a PGBA.
    LoopCheck,
    LoopSettle,
}

/// `left` more (operator call, BA on poses `[t0, n)`) pairs, then `then`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Loop {
    pub left: usize,
    /// Calls of the loop in all (`calls - left` is the index of the next).
    pub calls: usize,
    pub t0: usize,
    pub use_inactive: bool,
    pub then: Then,
}

/// A flow request and the replies received so far (one slot per shard).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Outstanding {
    pub request: Arc<FlowRequest>,
    pub replies: Vec<Option<Arc<FlowReply>>>,
}

/// A BA request awaiting its reply, and the slot of each of its keyframes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaOutstanding {
    pub request: Arc<BaRequest>,
    pub slots: Vec<usize>,
}

/// Where the frontend's BA solver lives.
enum BaMode {
    /// Called in-process.
    Local(Box<dyn BundleAdjuster>),
    /// A `tracking.ba` actor over `ba_requests` / `ba_replies`.
    Actor,
}

/// Where the frontend's flow operator lives.
enum FlowMode {
    /// Called in-process.
    Local(Box<dyn Correspondence>),
    /// `tracking.flow` actors over `flow_requests` / `flow_replies`.
    Actors { shards: usize },
}

/// Inputs and outputs of `tracking.frontend`.
pub const INPUTS: &[PortSpec] = &[
    PortSpec::required("keyframes", MsgType::Frame),
    PortSpec::optional("flow_replies", MsgType::FlowReply),
    PortSpec::optional("ba_replies", MsgType::BaReply),
    PortSpec::optional("prior_replies", MsgType::PriorReply),
    PortSpec::optional("loop_candidates", MsgType::LoopCandidates),
    PortSpec::optional("pgba_replies", MsgType::PgbaReply),
];
pub const OUTPUTS: &[PortSpec] = &[
    PortSpec::optional("poses", MsgType::Pose),
    PortSpec::optional("keyframes", MsgType::Keyframe),
    PortSpec::optional("flow_requests", MsgType::FlowRequest),
    PortSpec::optional("ba_requests", MsgType::BaRequest),
    PortSpec::optional("prior_requests", MsgType::PriorRequest),
    PortSpec::optional("loop_queries", MsgType::LoopQuery),
    PortSpec::optional("pgba_requests", MsgType::PgbaRequest),
];

/// The frontend actor.
pub struct Frontend {
    p: FrontendParams,
    st: FrontendState,
    flow: FlowMode,
    ba: BaMode,
    // Scratch buffers (not state).
    coords: Vec<f32>,
    prob: BaProblem,
    /// The image pyramid of the newest keyframe (frame index), for the rotation prior.
    pyramids: Option<(u64, hislam_flow::Pyramid)>,
}

impl Frontend {
    /// Frame index and time of validity (ns) of the newest keyframe slot, which requests to
    /// the flow and BA actors carry as their metadata; `(0, 0)` with no slot.
    fn newest_stamp(&self) -> (u64, i64) {
        self.st
            .slots
            .last()
            .map_or((0, 0), |s| (s.frame, s.stamp_ns))
    }

    /// A frontend with an explicit operator and solver (tests, alternative operators).
    pub fn with_parts(
        p: FrontendParams,
        flow: Box<dyn Correspondence>,
        ba: Box<dyn BundleAdjuster>,
    ) -> Frontend {
        Frontend::new(p, FlowMode::Local(flow), BaMode::Local(ba))
    }

    fn new(p: FrontendParams, flow: FlowMode, ba: BaMode) -> Frontend {
        Frontend {
            p,
            st: FrontendState::default(),
            flow,
            ba,
            coords: Vec::new(),
            prob: BaProblem::default(),
            pyramids: None,
        }
    }

    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: FrontendParams = parse_params(table)?;
        for (key, value, known) in [
            (
                "motion_model",
                &p.motion_model,
                &["constant_velocity", "constant_position"][..],
            ),
            ("depth_init", &p.depth_init, &["warp", "mean"][..]),
            (
                "rotation_prior",
                &p.rotation_prior,
                &["image", "motion"][..],
            ),
            (
                "init_bootstrap",
                &p.init_bootstrap,
                &["two_view", "none"][..],
            ),
            ("prior", &p.prior, &["none", "actor"][..]),
            ("loop_closure", &p.loop_closure, &["none", "actor"][..]),
            ("prior_align", &p.prior_align, super::prior::ALIGN_NAMES),
            ("global_ba", &p.global_ba, &["none", "end"][..]),
        ] {
            if !known.contains(&value.as_str()) {
                return Err(ParamError::new(
                    Some(key),
                    format!("unknown value `{value}` (known: {})", known.join(", ")),
                ));
            }
        }
        if !(0.0..=1.0).contains(&p.init_min_translated) {
            return Err(ParamError::new(
                Some("init_min_translated"),
                "must be a fraction in [0, 1]",
            ));
        }
        if !(p.huber.is_finite() && p.huber >= 0.0) {
            return Err(ParamError::new(
                Some("huber"),
                "must be a finite value >= 0 (coarse px; 0 turns it off)",
            ));
        }
        if !(p.prior_alpha.is_finite() && p.prior_alpha > 0.0) {
            return Err(ParamError::new(
                Some("prior_alpha"),
                "must be a finite value > 0",
            ));
        }
        if !(0.0..=1.0).contains(&p.prior_min_confidence) {
            return Err(ParamError::new(
                Some("prior_min_confidence"),
                "must be in [0, 1]",
            ));
        }
        if !(p.max_extrapolation.is_finite() && p.max_extrapolation >= 0.0) {
            return Err(ParamError::new(
                Some("max_extrapolation"),
                "must be a finite value >= 0",
            ));
        }
        let ba = if p.ba == "actor" {
            BaMode::Actor
        } else {
            BaMode::Local(super::make_ba(&p.ba).map_err(|e| {
                ParamError::new(
                    Some("ba"),
                    format!("{} (or `actor`: a tracking.ba actor)", e.message),
                )
            })?)
        };
        let flow = if p.flow == "actor" {
            if p.flow_shards == 0 {
                return Err(ParamError::new(Some("flow_shards"), "must be at least 1"));
            }
            FlowMode::Actors {
                shards: p.flow_shards,
            }
        } else {
            FlowMode::Local(super::make_operator(&p.flow).map_err(|e| {
                ParamError::new(
                    Some("flow"),
                    format!("{} (or `actor`: tracking.flow actors)", e.message),
                )
            })?)
        };
        Ok(Box::new(Frontend::new(p, flow, ba)))
    }

    /// The same frontend with its BA solver replaced by a `tracking.ba` actor (requests on
    /// `ba_requests`, replies on `ba_replies`).
    pub fn with_ba_actor(mut self) -> Frontend {
        self.ba = BaMode::Actor;
        self
    }

    /// A frontend whose flow operator is `shards` `tracking.flow` actors.
    pub fn with_flow_actors(
        p: FrontendParams,
        shards: usize,
        ba: Box<dyn BundleAdjuster>,
    ) -> Frontend {
        Frontend::new(
            p,
            FlowMode::Actors {
                shards: shards.max(1),
            },
            BaMode::Local(ba),
        )
    }

    /// The current state (tests and diagnostics).
    pub fn state(&self) -> &FrontendState {
        &self.st
    }

    fn grid(&self) -> Result<Grid, ActorError> {
        self.st
            .grid
            .ok_or_else(|| ActorError::failed("frontend has no camera yet"))
    }

    /// Appends a keyframe slot.
    fn push_slot(&mut self, msg: &Message, frame: &Arc<Frame>) -> Result<(), ActorError> {
        let cam = &frame.camera;
        let img = &frame.image;
        if img.width as usize * img.height as usize * 3 != img.data.len() {
            return Err(ActorError::input(
                "keyframes",
                format!(
                    "frame {}: image {}x{} holds {} bytes",
                    msg.meta.frame,
                    img.width,
                    img.height,
                    img.data.len()
                ),
            ));
        }
        let intr = [cam.fx / 8.0, cam.fy / 8.0, cam.cx / 8.0, cam.cy / 8.0];
        if intr.iter().any(|v| !v.is_finite()) || cam.fx <= 0.0 || cam.fy <= 0.0 {
            return Err(ActorError::input(
                "keyframes",
                format!("frame {}: bad intrinsics {cam:?}", msg.meta.frame),
            ));
        }
        let grid = Grid {
            h: img.height as usize / 8,
            w: img.width as usize / 8,
            intr,
        };
        if grid.h < 4 || grid.w < 4 {
            return Err(ActorError::input(
                "keyframes",
                format!(
                    "frame {}: image {}x{} is too small",
                    msg.meta.frame, img.width, img.height
                ),
            ));
        }
        match self.st.grid {
            None => self.st.grid = Some(grid),
            Some(g) if g == grid => {}
            Some(g) => {
                return Err(ActorError::input(
                    "keyframes",
                    format!(
                        "frame {}: camera changed mid-run ({}x{} grid {:?} -> {}x{} {:?})",
                        msg.meta.frame, g.w, g.h, g.intr, grid.w, grid.h, grid.intr
                    ),
                ));
            }
        }
        let (pose, disp) = self.predict(&grid, msg.meta, frame);
        let hw = grid.hw();
        self.st.slots.push(Slot {
            frame: msg.meta.frame,
            stamp_ns: msg.meta.stamp_ns,
            image: Some(frame.clone()),
            pose,
            disp,
            eta: vec![1e-6; hw],
            prior: Vec::new(),
            align: [0.0; 4],
        });
        self.st.received += 1;
        Ok(())
    }

    /// Pose `T_cw` and inverse depth of a new keyframe stamped `stamp_ns` before its update
    /// (`motion_model`, `depth_init`). Before initialisation: identity and 1 everywhere.
    fn predict(&mut self, grid: &Grid, meta: Meta, frame: &Arc<Frame>) -> (Se3, Vec<f32>) {
        let stamp_ns = meta.stamp_ns;
        let hw = grid.hw();
        let n = self.st.slots.len();
        if !self.st.initialized || n == 0 {
            return (Se3::identity(), vec![1.0; hw]);
        }
        let rba = self.image_rotation(n - 1, meta.frame, frame, grid);
        let last = &self.st.slots[n - 1];
        let mut pose = match (self.p.motion_model.as_str(), n >= 2) {
            ("constant_velocity", true) => {
                let prev = &self.st.slots[n - 2];
                let gap = (last.stamp_ns - prev.stamp_ns) as f64;
                let a = if gap > 0.0 {
                    ((stamp_ns - last.stamp_ns) as f64 / gap).clamp(0.0, self.p.max_extrapolation)
                } else {
                    0.0
                };
                let p = prev.pose.interpolate(&last.pose, 1.0 + a);
                if p.is_finite() { p } else { last.pose }
            }
            _ => last.pose,
        };
        if let Some(rba) = rba {
            // The motion model's camera centre, the image's rotation.
            let c = pose.inverse().t;
            let rb = rba * last.pose.rot;
            let p = Se3::new(rb, -(rb * c));
            if p.is_finite() {
                pose = p;
            }
        }
        let fallback = mean(&last.disp) as f32;
        let disp = if self.p.depth_init == "warp" {
            let k = hislam_ba::Intrinsics {
                fx: grid.intr[0],
                fy: grid.intr[1],
                cx: grid.intr[2],
                cy: grid.intr[3],
            };
            let g = renormalized(&last.pose).and_then(|ti| Ok((ti, renormalized(&pose)?)));
            match g {
                Ok((ti, tj)) => {
                    let mut out = vec![0.0f32; hw];
                    let e = hislam_ba::EdgeGeometry::new(&ti, &tj);
                    hislam_ba::warp_inverse_depth(
                        &e, &k, grid.h, grid.w, &last.disp, fallback, &mut out,
                    );
                    out
                }
                Err(_) => vec![fallback; hw],
            }
        } else {
            vec![fallback; hw]
        };
        (pose, disp)
    }

    /// The `"image"` rotation prior of `frame` against slot `k` (`None` with `rotation_prior =
    /// "motion"`, or when slot `k` has no image): `R_ba`, see [`super::predict`]. The pyramid of
    /// the newest frame is kept for the next call (scratch, a pure function of the image).
    fn image_rotation(
        &mut self,
        k: usize,
        frame_index: u64,
        frame: &Arc<Frame>,
        grid: &Grid,
    ) -> Option<nalgebra::UnitQuaternion<f64>> {
        if self.p.rotation_prior != "image" {
            return None;
        }
        let s = &self.st.slots[k];
        let a = match self.pyramids.take() {
            Some((f, p)) if f == s.frame => p,
            _ => super::predict::pyramid(s.image.as_ref()?)?,
        };
        let b = super::predict::pyramid(frame)?;
        let r = super::predict::image_rotation(&a, &b, grid.intr, self.p.rotation_radius);
        self.pyramids = Some((frame_index, b));
        r
    }

    /// Adds edges (skipping ones that exist, active or inactive); when `remove`, the oldest active
    /// edges are retired so that at most `max_factors` stay active.
    fn add_edges(&mut self, pairs: &[(usize, usize)], remove: bool) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let mut new: Vec<(usize, usize)> = Vec::new();
        for &(i, j) in pairs {
            let exists = i == j
                || new.contains(&(i, j))
                || self.st.active.iter().any(|e| e.i == i && e.j == j)
                || self.st.inactive.iter().any(|e| e.i == i && e.j == j);
            if !exists {
                new.push((i, j));
            }
        }
        if remove && self.st.active.len() + new.len() > self.p.max_factors {
            let excess = self.st.active.len() + new.len() - self.p.max_factors;
            // Retire the oldest (largest age; ties: lowest index first).
            let mut order: Vec<usize> = (0..self.st.active.len()).collect();
            order.sort_by(|&a, &b| {
                self.st.active[b]
                    .age
                    .cmp(&self.st.active[a].age)
                    .then(a.cmp(&b))
            });
            let mut gone: Vec<usize> = order.into_iter().take(excess).collect();
            gone.sort_unstable();
            for k in gone.into_iter().rev() {
                let e = self.st.active.remove(k);
                self.st.inactive.push(e);
            }
        }
        for (i, j) in new {
            let mut target = vec![0.0; grid.hw() * 2];
            let (si, sj) = (&self.st.slots[i], &self.st.slots[j]);
            reproject(&grid, &si.pose, &sj.pose, &si.disp, &mut target);
            self.st.active.push(Edge {
                i,
                j,
                target,
                weight: vec![0.0; grid.hw() * 2],
                age: 0,
            });
        }
        Ok(())
    }

    fn proximity(
        &mut self,
        src_start: usize,
        tgt_start: usize,
        rad: usize,
        nms: usize,
        remove: bool,
    ) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let existing: Vec<(usize, usize)> = self
            .st
            .active
            .iter()
            .chain(&self.st.inactive)
            .map(|e| (e.i, e.j))
            .collect();
        let s = ProximitySettings {
            src_start,
            tgt_start,
            rad,
            nms,
            thresh: self.p.frontend_thresh,
            max_factors: self.p.max_factors,
            beta: self.p.beta,
        };
        let pairs = proximity_edges(&grid, &self.st.slots, &existing, &s);
        self.add_edges(&pairs, remove)
    }

    /// Starts one operator call on the active edges. In-process (`flow = "classical"`) or with
    /// no active edge the call completes here and `Ok(false)` is returned; with flow actors a
    /// request is emitted and `Ok(true)` says the frontend now awaits the replies.
    fn operator_call(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        let grid = self.grid()?;
        if self.st.active.is_empty() {
            return Ok(false);
        }
        let hw2 = grid.hw() * 2;
        let ne = self.st.active.len();
        self.coords.resize(ne * hw2, 0.0);
        let mut targets = vec![0.0f32; ne * hw2];
        for (k, e) in self.st.active.iter().enumerate() {
            let (si, sj) = (&self.st.slots[e.i], &self.st.slots[e.j]);
            reproject(
                &grid,
                &si.pose,
                &sj.pose,
                &si.disp,
                &mut self.coords[k * hw2..(k + 1) * hw2],
            );
            targets[k * hw2..(k + 1) * hw2].copy_from_slice(&e.target);
        }
        let mut sources: Vec<usize> = self.st.active.iter().map(|e| e.i).collect();
        sources.sort_unstable();
        sources.dedup();
        let edges: Vec<(usize, usize)> = self.st.active.iter().map(|e| (e.i, e.j)).collect();
        match &mut self.flow {
            FlowMode::Local(op) => {
                let mut weights = vec![0.0f32; ne * hw2];
                let mut eta = vec![0.0f32; sources.len() * grid.hw()];
                let views: Vec<KeyframeView> = self
                    .st
                    .slots
                    .iter()
                    .map(|s| KeyframeView {
                        frame: s.frame,
                        image: s.image.as_ref(),
                        pose: &s.pose,
                        disp: &s.disp,
                    })
                    .collect();
                op.update(
                    &views,
                    FlowCall {
                        h: grid.h,
                        w: grid.w,
                        intr: grid.intr,
                        edges: &edges,
                        coords1: &self.coords[..ne * hw2],
                        targets: &mut targets,
                        weights: &mut weights,
                        sources: &sources,
                        eta: &mut eta,
                    },
                )
                .map_err(|e| ActorError::failed(e.to_string()))?;
                self.apply_flow(&targets, &weights, &sources, &eta)?;
                Ok(false)
            }
            FlowMode::Actors { shards } => {
                let shards = *shards;
                // Keyframes the edges refer to, in slot order; edges and sources index them.
                let mut used: Vec<usize> = edges.iter().flat_map(|&(i, j)| [i, j]).collect();
                used.sort_unstable();
                used.dedup();
                let local = |k: usize| used.binary_search(&k).unwrap_or(0) as u32;
                let mut images = Vec::new();
                let mut keyframes = Vec::with_capacity(used.len());
                for &k in &used {
                    let s = &self.st.slots[k];
                    if !self.st.flow_sent.contains(&s.frame) {
                        let img = s.image.clone().ok_or_else(|| {
                            ActorError::failed(format!(
                                "keyframe of frame {} has no image any more",
                                s.frame
                            ))
                        })?;
                        images.push((s.frame, img));
                        self.st.flow_sent.insert(s.frame);
                    }
                    let (t_cw, q_cw) = pose::parts(&s.pose);
                    keyframes.push(FlowKeyframe {
                        frame: s.frame,
                        t_cw,
                        q_cw,
                        disp: s.disp.clone().into(),
                    });
                }
                let request = Arc::new(FlowRequest {
                    id: self.st.next_request,
                    h: grid.h as u32,
                    w: grid.w as u32,
                    intr: grid.intr,
                    keyframes,
                    edges: edges.iter().map(|&(i, j)| (local(i), local(j))).collect(),
                    coords1: self.coords[..ne * hw2].to_vec().into(),
                    targets: targets.into(),
                    sources: sources.iter().map(|&s| local(s)).collect(),
                    images,
                    forget: std::mem::take(&mut self.st.flow_forget),
                });
                self.st.next_request += 1;
                let newest = self.newest_stamp();
                ctx.emit_at(
                    "flow_requests",
                    newest.0,
                    newest.1,
                    Payload::FlowRequest(request.clone()),
                )?;
                self.st.outstanding = Some(Outstanding {
                    request,
                    replies: vec![None; shards],
                });
                Ok(true)
            }
        }
    }

    /// Takes one flow actor's reply; when every shard has answered, merges the replies in shard
    /// order, applies them and returns `true`.
    fn take_reply(&mut self, reply: &Arc<FlowReply>) -> Result<bool, ActorError> {
        let bad = |why: String| ActorError::input("flow_replies", why);
        let Some(out) = self.st.outstanding.as_mut() else {
            return Err(bad(format!(
                "reply {} (shard {}) while no flow request is outstanding",
                reply.id, reply.shard
            )));
        };
        let shards = out.replies.len();
        if reply.id != out.request.id {
            return Err(bad(format!(
                "reply to request {}, the outstanding request is {}",
                reply.id, out.request.id
            )));
        }
        if reply.shards as usize != shards || reply.shard as usize >= shards {
            return Err(bad(format!(
                "reply from shard {} of {}, but the frontend has flow_shards = {shards}",
                reply.shard, reply.shards
            )));
        }
        if out.replies[reply.shard as usize].is_some() {
            return Err(bad(format!(
                "a second reply from shard {} to request {}",
                reply.shard, reply.id
            )));
        }
        out.replies[reply.shard as usize] = Some(reply.clone());
        if out.replies.iter().any(Option::is_none) {
            return Ok(false);
        }
        let Some(out) = self.st.outstanding.take() else {
            return Ok(false);
        };
        let r = &out.request;
        let hw = r.h as usize * r.w as usize;
        let (ne, ns) = (r.edges.len(), r.sources.len());
        let mut targets = vec![0.0f32; ne * hw * 2];
        let mut weights = vec![0.0f32; ne * hw * 2];
        let mut eta = vec![0.0f32; ns * hw];
        let (mut edge_seen, mut src_seen) = (vec![false; ne], vec![false; ns]);
        for rep in out.replies.iter().flatten() {
            if rep.targets.len() != rep.edges.len() * hw * 2
                || rep.weights.len() != rep.edges.len() * hw * 2
                || rep.eta.len() != rep.sources.len() * hw
            {
                return Err(bad(format!(
                    "reply {} of shard {}: array lengths do not match its {} edges and {} sources on a {}x{} grid",
                    rep.id,
                    rep.shard,
                    rep.edges.len(),
                    rep.sources.len(),
                    r.w,
                    r.h
                )));
            }
            for (n, &e) in rep.edges.iter().enumerate() {
                let e = e as usize;
                if e >= ne || edge_seen[e] {
                    return Err(bad(format!(
                        "reply {} of shard {}: edge {e} is out of range or answered twice",
                        rep.id, rep.shard
                    )));
                }
                edge_seen[e] = true;
                let (d, s) = (e * hw * 2..(e + 1) * hw * 2, n * hw * 2..(n + 1) * hw * 2);
                targets[d.clone()].copy_from_slice(&rep.targets[s.clone()]);
                weights[d].copy_from_slice(&rep.weights[s]);
            }
            for (n, &k) in rep.sources.iter().enumerate() {
                let k = k as usize;
                if k >= ns || src_seen[k] {
                    return Err(bad(format!(
                        "reply {} of shard {}: source {k} is out of range or answered twice",
                        rep.id, rep.shard
                    )));
                }
                src_seen[k] = true;
                eta[k * hw..(k + 1) * hw].copy_from_slice(&rep.eta[n * hw..(n + 1) * hw]);
            }
        }
        if edge_seen.iter().chain(&src_seen).any(|s| !s) {
            return Err(bad(format!(
                "the replies to request {} leave edges or sources unanswered (shard params of the flow actors?)",
                r.id
            )));
        }
        let mut sources: Vec<usize> = self.st.active.iter().map(|e| e.i).collect();
        sources.sort_unstable();
        sources.dedup();
        self.apply_flow(&targets, &weights, &sources, &eta)?;
        Ok(true)
    }

    /// Stores an operator call's results in the active edges and the sources' damping.
    fn apply_flow(
        &mut self,
        targets: &[f32],
        weights: &[f32],
        sources: &[usize],
        eta: &[f32],
    ) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let hw2 = grid.hw() * 2;
        if targets.len() != self.st.active.len() * hw2 || eta.len() != sources.len() * grid.hw() {
            return Err(ActorError::failed(
                "flow results do not match the active edges",
            ));
        }
        for (k, e) in self.st.active.iter_mut().enumerate() {
            let (t, w) = (
                &targets[k * hw2..(k + 1) * hw2],
                &weights[k * hw2..(k + 1) * hw2],
            );
            for q in 0..hw2 {
                // Non-finite operator output is treated as "no information".
                if t[q].is_finite() && w[q].is_finite() {
                    e.target[q] = t[q];
                    e.weight[q] = w[q].clamp(0.0, 1.0);
                } else {
                    e.weight[q] = 0.0;
                }
            }
            e.age += 1;
        }
        for (k, &s) in sources.iter().enumerate() {
            let src = &eta[k * grid.hw()..(k + 1) * grid.hw()];
            for (dst, &v) in self.st.slots[s].eta.iter_mut().zip(src) {
                *dst = if v.is_finite() && v > 0.0 { v } else { 1e-6 };
            }
        }
        Ok(())
    }

    /// Tells the operator that no later call refers to the keyframe of `frame`.
    fn forget_frame(&mut self, frame: u64) {
        match &mut self.flow {
            FlowMode::Local(op) => op.forget(frame),
            FlowMode::Actors { .. } => {
                if self.st.flow_sent.remove(&frame) {
                    self.st.flow_forget.push(frame);
                }
            }
        }
    }

    /// One BA call on poses `[t0, n)`; edges: active plus inactive ones with both ends `>= t0 - 3`
    /// (`use_inactive`). In-process (or with no edge) the call completes here and `Ok(false)` is
    /// returned; with a BA actor a request is emitted and `Ok(true)` says the frontend now awaits
    /// the reply.
    fn bundle_adjust(
        &mut self,
        t0: usize,
        use_inactive: bool,
        ctx: &mut Ctx,
    ) -> Result<bool, ActorError> {
        let grid = self.grid()?;
        let n = self.st.slots.len();
        let lo = t0.saturating_sub(3);
        let edges: Vec<&Edge> = self
            .st
            .active
            .iter()
            .chain(
                self.st
                    .inactive
                    .iter()
                    .filter(|e| use_inactive && e.i >= lo && e.j >= lo),
            )
            .collect();
        if edges.is_empty() {
            return Ok(false);
        }
        // Local problem: every slot touched by an edge, plus the free window.
        let mut used = vec![false; n];
        for e in &edges {
            used[e.i] = true;
            used[e.j] = true;
        }
        let mut local = vec![usize::MAX; n];
        let mut slots_l = Vec::new();
        for k in 0..n {
            if used[k] || k >= t0 {
                local[k] = slots_l.len();
                slots_l.push(k);
            }
        }
        let p = &mut self.prob;
        p.intr = grid.intr;
        p.h = grid.h;
        p.w = grid.w;
        p.poses.clear();
        p.fixed.clear();
        p.disps.clear();
        p.eta.clear();
        p.edges.clear();
        p.targets.clear();
        p.weights.clear();
        p.prior.clear();
        p.align.clear();
        let with_prior = slots_l.iter().any(|&k| !self.st.slots[k].prior.is_empty());
        for &k in &slots_l {
            let s = &self.st.slots[k];
            p.poses.push(s.pose);
            p.fixed.push(k < t0);
            p.disps.extend_from_slice(&s.disp);
            p.eta.extend_from_slice(&s.eta);
            if with_prior {
                if s.prior.is_empty() {
                    p.prior.extend(std::iter::repeat_n(0.0, s.disp.len()));
                } else {
                    p.prior.extend_from_slice(&s.prior);
                }
                p.align.extend_from_slice(&s.align);
            }
        }
        for e in &edges {
            p.edges.push((local[e.i], local[e.j]));
            p.targets.extend_from_slice(&e.target);
            p.weights.extend_from_slice(&e.weight);
        }
        let prior = match self.st.prior_align.map(align_from_msg) {
            Some(model) if with_prior => PriorUse {
                model,
                alpha: self.p.prior_alpha,
                in_ba: model == AlignModel::Fixed,
                jdsa: model != AlignModel::Fixed && self.st.iter.is_some_and(jdsa_now),
            },
            _ => PriorUse::OFF,
        };
        let global = self
            .st
            .iter
            .is_some_and(|l| matches!(l.then, Then::Global { .. }));
        let (eps, lambda) = if global {
            (self.p.global_eps, self.p.global_lambda)
        } else {
            (self.p.eps, self.p.lambda)
        };
        let params = BaParams {
            eps,
            lambda,
            huber: self.p.huber,
            prior,
            ..BaParams::FRONTEND
        };
        match &mut self.ba {
            BaMode::Local(ba) => {
                ba.solve(p, &params)
                    .map_err(|e| ActorError::failed(e.to_string()))?;
                let p = std::mem::take(&mut self.prob);
                let applied = self.apply_ba(&slots_l, &p.poses, &p.disps, &p.align);
                self.prob = p;
                applied?;
                Ok(false)
            }
            BaMode::Actor => {
                let frames: Vec<u64> = slots_l.iter().map(|&k| self.st.slots[k].frame).collect();
                let request = Arc::new(request_from_problem(
                    self.st.next_ba_request,
                    p,
                    &params,
                    &frames,
                ));
                self.st.next_ba_request += 1;
                let newest = self.newest_stamp();
                ctx.emit_at(
                    "ba_requests",
                    newest.0,
                    newest.1,
                    Payload::BaRequest(request.clone()),
                )?;
                self.st.ba_outstanding = Some(BaOutstanding {
                    request,
                    slots: slots_l,
                });
                Ok(true)
            }
        }
    }

    /// Takes the BA actor's reply to the outstanding request and applies it.
    fn take_ba_reply(&mut self, reply: &BaReply) -> Result<(), ActorError> {
        let bad = |why: String| ActorError::input("ba_replies", why);
        let Some(out) = self.st.ba_outstanding.take() else {
            return Err(bad(format!(
                "reply {} while no BA request is outstanding",
                reply.id
            )));
        };
        let r = &out.request;
        if reply.id != r.id {
            return Err(bad(format!(
                "reply to request {}, the outstanding request is {}",
                reply.id, r.id
            )));
        }
        let hw = r.h as usize * r.w as usize;
        if reply.keyframes.len() != r.keyframes.len()
            || reply.keyframes.iter().any(|k| k.disp.len() != hw)
        {
            return Err(bad(format!(
                "reply {}: {} keyframes for a request of {} on a {}x{} grid (or a wrong depth count)",
                reply.id,
                reply.keyframes.len(),
                r.keyframes.len(),
                r.w,
                r.h
            )));
        }
        let poses: Vec<Se3> = reply
            .keyframes
            .iter()
            .map(|k| pose::from_parts(k.t_cw, k.q_cw))
            .collect();
        let disps: Vec<f32> = reply
            .keyframes
            .iter()
            .flat_map(|k| k.disp.iter().copied())
            .collect();
        let align: Vec<f64> = if reply.keyframes.iter().all(|k| k.align.len() == 4) {
            reply
                .keyframes
                .iter()
                .flat_map(|k| k.align.iter().copied())
                .collect()
        } else {
            Vec::new()
        };
        self.apply_ba(&out.slots, &poses, &disps, &align)
    }

    /// Writes a solved problem (local keyframe `l` = slot `slots_l[l]`, `disps` keyframe-major)
    /// back to the slots, unless it holds non-finite values.
    fn apply_ba(
        &mut self,
        slots_l: &[usize],
        poses: &[Se3],
        disps: &[f32],
        align: &[f64],
    ) -> Result<(), ActorError> {
        let hw = self.grid()?.hw();
        if poses.len() != slots_l.len()
            || disps.len() != slots_l.len() * hw
            || slots_l.iter().any(|&k| k >= self.st.slots.len())
        {
            return Err(ActorError::failed(
                "BA results do not match the problem's keyframes",
            ));
        }
        if !poses.iter().all(Se3::is_finite)
            || !disps.iter().all(|d| d.is_finite())
            || !align.iter().all(|a| a.is_finite())
        {
            // Not applied; the caller undoes the update (or fails initialisation).
            self.st.diverged = true;
            return Ok(());
        }
        for (l, &k) in slots_l.iter().enumerate() {
            let s = &mut self.st.slots[k];
            s.pose = poses[l];
            s.disp.copy_from_slice(&disps[l * hw..(l + 1) * hw]);
            if !s.prior.is_empty()
                && let Some(a) = align.get(4 * l..4 * l + 4)
            {
                s.align.copy_from_slice(a);
            }
        }
        Ok(())
    }

    /// Removes slot `r`, dropping its edges (not stored) and re-indexing the others.
    fn remove_slot(&mut self, r: usize) -> Slot {
        let slot = self.st.slots.remove(r);
        self.forget_frame(slot.frame);
        for set in [&mut self.st.active, &mut self.st.inactive] {
            set.retain(|e| e.i != r && e.j != r);
            for e in set.iter_mut() {
                if e.i > r {
                    e.i -= 1;
                }
                if e.j > r {
                    e.j -= 1;
                }
            }
        }
        slot
    }

    /// Schedules `calls` (operator call, BA) pairs, then `then`.
    fn iterate(&mut self, calls: usize, t0: usize, use_inactive: bool, then: Then) {
        self.st.iter = Some(Loop {
            left: calls,
            calls,
            t0,
            use_inactive,
            then,
        });
    }

    /// Runs until the frontend awaits flow or BA replies or has nothing left to do: the current loop,
    /// then queued keyframes in arrival order, then the end-of-input work.
    fn pump(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        loop {
            if self.waiting() {
                return Ok(());
            }
            if let Some(lp) = self.st.iter {
                if lp.left == 0 {
                    self.st.iter = None;
                    self.then(lp.then, ctx)?;
                } else if !self.operator_call(ctx)? {
                    self.finish_call(ctx)?;
                }
                continue;
            }
            if let Some(front) = self.st.queue.front()
                && self.st.prior_pending.contains(&front.meta.frame)
            {
                // The keyframe waits for its prior (bit-identical runs whatever the timing).
                return Ok(());
            }
            if let Some(msg) = self.st.queue.pop_front() {
                self.begin_keyframe(&msg, ctx)?;
                continue;
            }
            if self.st.ended && !self.st.end_started {
                self.st.end_started = true;
                self.begin_end(ctx)?;
                continue;
            }
            return Ok(());
        }
    }

    /// The BA half of a loop step, once the operator call completed. With a BA actor the step
    /// ends when its reply comes ([`Frontend::end_call`]).
    fn finish_call(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Some(lp) = self.st.iter else {
            return Err(ActorError::failed("flow results outside an iteration"));
        };
        // The bootstrap's operator call is followed by the two-view fit, not BA.
        if matches!(lp.then, Then::Boot | Then::LoopCheck)
            || !self.bundle_adjust(lp.t0, lp.use_inactive, ctx)?
        {
            self.end_call();
        }
        Ok(())
    }

    /// One (operator call, BA) pair of the current loop is done.
    fn end_call(&mut self) {
        if let Some(l) = self.st.iter.as_mut() {
            l.left -= 1;
        }
    }

    /// Whether a flow or BA request awaits its reply.
    fn waiting(&self) -> bool {
        self.st.outstanding.is_some() || self.st.ba_outstanding.is_some() || self.st.lc.waiting()
    }

    /// A new keyframe: a slot, then initialisation (once `warmup` are collected) or the local
    /// update.
    fn begin_keyframe(&mut self, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::Frame(frame) = &msg.payload else {
            return Err(ActorError::input(
                "keyframes",
                format!("expected Frame, got {}", msg.payload.msg_type()),
            ));
        };
        if !frame.camera.distortion.iter().all(|&k| k == 0.0) && self.st.received == 0 {
            ctx.warn("tracking.frontend: frames carry lens distortion; the pinhole model ignores it (undistort in preprocessing)");
        }
        self.push_slot(msg, frame)?;
        self.attach_prior(ctx)?;
        if !self.st.initialized {
            if self.st.slots.len() >= self.p.warmup {
                self.begin_init()?;
            }
            return Ok(());
        }
        self.begin_update()
    }

    /// End of input: initialise on a short stream.
    fn begin_end(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.st.initialized {
            return self.begin_global(ctx);
        }
        if self.st.slots.len() >= self.p.min_init_keyframes.max(2) {
            let (n, first, last) = (
                self.st.slots.len(),
                self.st.slots.first().map_or(0, |s| s.frame),
                self.st.slots.last().map_or(0, |s| s.frame),
            );
            ctx.warn(format!(
                "tracking.frontend: stream ended after {n} keyframes (< warmup {}); initialised on those (frames {first}..={last}; other frames are interpolated by the filler)",
                self.p.warmup
            ));
            self.begin_init()
        } else {
            ctx.warn(format!(
                "tracking.frontend: only {} keyframe(s), fewer than min_init_keyframes = {}: no trajectory",
                self.st.slots.len(),
                self.p.min_init_keyframes.max(2)
            ));
            Ok(())
        }
    }

    /// Initialisation on the collected keyframes (spec §6.8), without JDSA: first block. With
    /// the `"image"` rotation prior the keyframes start at the rotations chained from their
    /// images (camera centres at the origin) instead of the identity.
    fn begin_init(&mut self) -> Result<(), ActorError> {
        let n = self.st.slots.len();
        if self.p.rotation_prior == "image" {
            let grid = self.grid()?;
            for k in 1..n {
                let (f, img) = (self.st.slots[k].frame, self.st.slots[k].image.clone());
                let Some(img) = img else { continue };
                let r = self.image_rotation(k - 1, f, &img, &grid);
                let prev = self.st.slots[k - 1].pose;
                self.st.slots[k].pose = match r {
                    Some(rba) => Se3::new(rba * prev.rot, nalgebra::Vector3::zeros()),
                    None => prev,
                };
            }
        }
        // Sensor depth (a metric prior) gives every warm-up keyframe its depth: no two-view
        // bootstrap, no wait for parallax.
        if self.take_prior_depths() {
            return self.init_blocks();
        }
        if self.p.init_bootstrap == "two_view" && n >= 2 {
            let consecutive: Vec<(usize, usize)> = (1..n).map(|k| (k - 1, k)).collect();
            self.add_edges(&consecutive, false)?;
            self.iterate(1, 1, false, Then::Boot);
            return Ok(());
        }
        self.init_blocks()
    }

    /// The first block of the reference initialisation: edges within `init_radius`.
    fn init_blocks(&mut self) -> Result<(), ActorError> {
        self.init_alignment();
        let n = self.st.slots.len();
        let mut pairs = Vec::new();
        for i in 0..n {
            for j in 0..n {
                if i != j && i.abs_diff(j) <= self.p.init_radius {
                    pairs.push((i, j));
                }
            }
        }
        self.add_edges(&pairs, false)?;
        self.iterate(self.p.init_iters, 1, false, Then::Init1);
        Ok(())
    }

    /// After the bootstrap's operator call on the consecutive warm-up edges: the two-view poses
    /// and depths (`tracking::bootstrap`), or, with too little parallax, the oldest warm-up
    /// keyframe dropped to wait for the next.
    fn after_boot(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let seed = rand::RngCore::next_u64(ctx.rng());
        let b = super::bootstrap::bootstrap(&grid, &self.st.slots, &self.st.active, seed);
        self.st.active.clear();
        let pairs = b.pairs.len();
        let translated = b.translated_pairs();
        let need = (self.p.init_min_translated * pairs as f64).ceil() as usize;
        // Not at the end of input (`end_started` is set in message order, unlike `ended`, which
        // depends on when the end arrives while keyframes are still queued).
        if translated < need
            && !self.st.end_started
            && self.st.deferrals < self.p.init_max_deferrals
            && self.st.slots.len() > 2
        {
            let slot = self.remove_slot(0);
            self.st.deferrals += 1;
            match self.st.deferred.as_mut() {
                Some(r) => r.1 = slot.frame,
                None => self.st.deferred = Some((slot.frame, slot.frame)),
            }
            return Ok(());
        }
        if translated < need {
            ctx.warn(format!(
                "tracking.frontend: initialised with too little parallax (translation found in {translated} of {pairs} warm-up keyframe pairs, frames {}..={}): the start is a rotation-only estimate, positions and scale stay undetermined until the camera translates",
                self.st.slots.first().map_or(0, |s| s.frame),
                self.st.slots.last().map_or(0, |s| s.frame)
            ));
        }
        if let Some((a, z)) = self.st.deferred {
            ctx.warn(format!(
                "tracking.frontend: frames {a}-{z}: too little parallax to initialise ({} deferrals; translation found in {translated} of {pairs} warm-up pairs at the end); tracking starts at frame {}, earlier frames hold its pose",
                self.st.deferrals,
                self.st.slots.first().map_or(0, |s| s.frame)
            ));
        }
        let mut all: Vec<f32> = b.disps.iter().flatten().flatten().copied().collect();
        all.sort_by(f32::total_cmp);
        let fill = all.get(all.len() / 2).copied().unwrap_or(1.0);
        for (k, s) in self.st.slots.iter_mut().enumerate() {
            s.pose = b.poses[k];
            match &b.disps[k] {
                Some(d) => s.disp.copy_from_slice(d),
                None => s.disp.iter_mut().for_each(|v| *v = fill),
            }
        }
        self.init_blocks()
    }

    /// The per-keyframe local update (spec §6.9): first block.
    fn begin_update(&mut self) -> Result<(), ActorError> {
        // Kept to undo the whole update when the new keyframe turns out lost.
        self.st.before = None;
        self.st.diverged = false;
        self.st.before = Some(Box::new(self.st.clone()));
        let max_age = self.p.max_age;
        let mut k = 0;
        while k < self.st.active.len() {
            if self.st.active[k].age > max_age {
                let e = self.st.active.remove(k);
                self.st.inactive.push(e);
            } else {
                k += 1;
            }
        }
        let t1 = self.st.slots.len();
        self.proximity(
            t1.saturating_sub(5),
            t1.saturating_sub(self.p.frontend_window),
            self.p.frontend_radius,
            self.p.frontend_nms,
            true,
        )?;
        let t0 = self
            .st
            .active
            .iter()
            .map(|e| e.i)
            .min()
            .map_or(2, |m| (m + 1).max(2));
        self.iterate(self.p.iters1, t0, true, Then::Update1 { t0, t1 });
        Ok(())
    }

    /// What follows an operator-call loop.
    fn then(&mut self, then: Then, ctx: &mut Ctx) -> Result<(), ActorError> {
        let it = self.p.init_iters;
        match then {
            Then::Boot => self.after_boot(ctx)?,
            Then::Init1 => {
                self.proximity(0, 0, 2, self.p.init_nms, false)?;
                self.iterate(it, 1, false, Then::Init2);
            }
            Then::Init2 => {
                // Remove redundant keyframes.
                let grid = self.grid()?;
                let mut removals = 0;
                while self.st.slots.len() > self.p.init_min_keyframes
                    && removals < self.p.init_max_removals
                {
                    let m = self.st.slots.len();
                    let best = (0..m - 2)
                        .map(|k| {
                            (
                                frame_distance(&grid, &self.st.slots, k, k + 2, self.p.beta),
                                k,
                            )
                        })
                        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    match best {
                        Some((d, k)) if d < self.p.keyframe_thresh => {
                            self.remove_slot(k + 1);
                            self.st.removed += 1;
                            removals += 1;
                        }
                        _ => break,
                    }
                }
                self.st.active.clear();
                self.st.inactive.clear();
                self.proximity(0, 0, 2, self.p.init_nms, false)?;
                self.iterate(it, 1, false, Then::Init3);
            }
            Then::Init3 => {
                self.finish_init()?;
                // An initialisation at the end of input is emitted by `stop` (after the global
                // BA, when that is on).
                if self.st.end_started {
                    self.begin_global(ctx)?;
                } else {
                    self.emit_from(ctx, 0)?;
                }
            }
            Then::Update1 { t0, t1 } => self.after_update1(t0, t1, ctx)?,
            Then::Update2 { t0 } => {
                self.forget_old();
                self.emit_from(ctx, self.update_from(t0))?;
                self.loop_after_update(ctx)?;
            }
            Then::Global { graph, first } => self.after_global(graph, first, ctx)?,
            Then::LoopCheck => self.loop_after_check(ctx)?,
            Then::LoopSettle => self.loop_after_settle(ctx)?,
        }
        Ok(())
    }

    /// Scale normalisation and edge retirement at the end of initialisation.
    fn finish_init(&mut self) -> Result<(), ActorError> {
        if std::mem::take(&mut self.st.diverged) {
            return Err(ActorError::failed(
                "initialisation failed: BA produced non-finite values",
            ));
        }
        // Scale normalisation: mean inverse depth becomes 1 / scale_multiplier.
        let all: Vec<f32> = self
            .st
            .slots
            .iter()
            .flat_map(|s| s.disp.iter().copied())
            .collect();
        // A metric prior (RGB-D mode) has fixed the scale already.
        let s = if self.metric_prior() {
            1.0
        } else {
            mean(&all) * self.p.scale_multiplier
        };
        if !(s.is_finite() && s > 0.0) {
            return Err(ActorError::failed(format!(
                "initialisation failed: mean inverse depth {s}"
            )));
        }
        for slot in &mut self.st.slots {
            slot.pose.t = slot.pose.t.map(|v| v * s);
            for d in &mut slot.disp {
                *d = (*d as f64 / s) as f32;
            }
            slot.align = slot.align.map(|t| t / s);
        }
        self.st.initialized = true;
        let t1 = self.st.slots.len();
        let mut k = 0;
        while k < self.st.active.len() {
            if self.st.active[k].i + 4 < t1 {
                let e = self.st.active.remove(k);
                self.st.inactive.push(e);
            } else {
                k += 1;
            }
        }
        Ok(())
    }

    /// The first slot whose estimate an update starting at `t0` changed.
    fn update_from(&self, t0: usize) -> usize {
        t0.saturating_sub(3)
            .min(self.st.slots.len().saturating_sub(1))
    }

    /// After the `iters1` block: lost tracking, keyframe removal or the `iters2` block.
    fn after_update1(&mut self, t0: usize, t1: usize, ctx: &mut Ctx) -> Result<(), ActorError> {
        // Lost tracking: the new keyframe's edges carry (almost) no weight, their residual
        // exploded, or BA diverged. The update is undone and the keyframe dropped.
        let before = self.st.before.take();
        let newest = t1 - 1;
        let grid = self.grid()?;
        let h = edge_health(&grid, &self.st.slots, &self.st.active, newest);
        let diverged = std::mem::take(&mut self.st.diverged);
        if diverged || h.mean_weight < self.p.lost_weight || h.residual > self.p.lost_residual {
            if let Some(b) = before {
                // Back to the estimate before this update; the request bookkeeping and the
                // keyframes queued meanwhile are kept (they are not part of the estimate).
                let cur = std::mem::replace(&mut self.st, *b);
                self.st.queue = cur.queue;
                self.st.iter = cur.iter;
                self.st.outstanding = cur.outstanding;
                self.st.next_request = cur.next_request;
                self.st.ba_outstanding = cur.ba_outstanding;
                self.st.next_ba_request = cur.next_ba_request;
                self.st.ended = cur.ended;
                self.st.end_started = cur.end_started;
                self.st.flow_sent = cur.flow_sent;
                self.st.flow_forget = cur.flow_forget;
                self.st.prior_pending = cur.prior_pending;
                self.st.prior_ready = cur.prior_ready;
            }
            let mut slot = self.remove_slot(newest);
            let prev = &self.st.slots[newest - 1];
            slot.pose = prev.pose;
            self.st.lost += 1;
            match self.st.lost_runs.last_mut() {
                Some(r) if self.st.last_lost => r.1 = slot.frame,
                _ => self.st.lost_runs.push((slot.frame, slot.frame)),
            }
            self.st.last_lost = true;
            ctx.warn(format!(
                "frame {}: tracking lost (mean weight {:.4}, residual {:.2} coarse px{}), keyframe dropped, pose propagated from frame {}",
                slot.frame,
                h.mean_weight,
                h.residual,
                if diverged { ", BA diverged" } else { "" },
                prev.frame
            ));
            self.emit_slot(ctx, &slot, KeyframeStatus::Removed)?;
            return self.emit_from(ctx, newest);
        }
        if std::mem::take(&mut self.st.last_lost) {
            ctx.warn(format!(
                "frame {}: tracking recovered (relocalised against the last good keyframe, frame {})",
                self.st.slots[newest].frame,
                self.st.slots[newest - 1].frame
            ));
        }

        let r = t1 - 2;
        let removable = t1 >= 4
            && frame_distance(&grid, &self.st.slots, t1 - 3, r, self.p.beta)
                < self.p.keyframe_thresh
            && covisibility(&grid, &self.st.slots, r, &mut self.coords) < self.p.covis_thresh;
        if removable {
            let slot = self.remove_slot(r);
            self.st.removed += 1;
            self.emit_slot(ctx, &slot, KeyframeStatus::Removed)?;
            self.forget_old();
            self.emit_from(ctx, self.update_from(t0))?;
            self.loop_after_update(ctx)
        } else {
            self.iterate(self.p.iters2, t0, true, Then::Update2 { t0 });
            Ok(())
        }
    }

    /// Drops images and inactive edges that can no longer take part (bounded memory).
    fn forget_old(&mut self) {
        let n = self.st.slots.len();
        let keep_from = n.saturating_sub(self.p.frontend_window + 5);
        self.st.inactive.retain(|e| e.i.max(e.j) >= keep_from);
        // Loop closure checks edges to any old keyframe: the operator keeps every image then.
        let forget_upto = if self.loop_closure_on() { 0 } else { keep_from };
        for k in 0..forget_upto {
            let in_use = self.st.active.iter().any(|e| e.i == k || e.j == k);
            if !in_use && self.st.slots[k].image.is_some() {
                let f = self.st.slots[k].frame;
                if self.keeps_images() {
                    // The global BA needs it again at the end; the operator may forget it.
                    if self.flow_holds(f) {
                        self.forget_frame(f);
                    }
                } else {
                    self.st.slots[k].image = None;
                    self.forget_frame(f);
                }
            }
        }
    }

    fn emit_slot(&self, ctx: &mut Ctx, s: &Slot, status: KeyframeStatus) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let pose = pose::to_pose_wc(&s.pose);
        let kf = Keyframe {
            pose,
            inv_depth: ImageF32 {
                width: grid.w as u32,
                height: grid.h as u32,
                data: s.disp.clone().into(),
            },
            camera: Camera {
                width: grid.w as u32,
                height: grid.h as u32,
                fx: grid.intr[0],
                fy: grid.intr[1],
                cx: grid.intr[2],
                cy: grid.intr[3],
                distortion: vec![],
            },
            status,
        };
        if status == KeyframeStatus::Active || self.st.initialized {
            ctx.emit_at(
                "keyframes",
                s.frame,
                s.stamp_ns,
                Payload::Keyframe(Arc::new(kf)),
            )?;
        }
        if status == KeyframeStatus::Active {
            let stamp_s = s.stamp_ns as f64 * 1e-9;
            ctx.emit_at(
                "poses",
                s.frame,
                s.stamp_ns,
                Payload::Pose(PoseStamped { stamp_s, pose }),
            )?;
        }
        Ok(())
    }

    fn emit_from(&self, ctx: &mut Ctx, from: usize) -> Result<(), ActorError> {
        for s in &self.st.slots[from.min(self.st.slots.len())..] {
            self.emit_slot(ctx, s, KeyframeStatus::Active)?;
        }
        Ok(())
    }
}

/// Whether the BA call of loop `lp` runs JDSA (spec §7.3, with this frontend's call counts):
/// initialisation blocks 2 and 3 from their third call, a keyframe update from its second call.
fn jdsa_now(lp: Loop) -> bool {
    let idx = lp.calls - lp.left;
    match lp.then {
        Then::Boot | Then::Init1 => false,
        Then::Init2 | Then::Init3 => (2..7).contains(&idx),
        Then::Update1 { .. } => idx >= 1,
        Then::Update2 { .. } => true,
        Then::Global { .. } => false,
        Then::LoopCheck | Then::LoopSettle => false,
    }
}

/// The depth-prior side of the frontend (docs/priors.md); numerics in `tracking::prior` and
/// `hislam_ba::prior`.
impl Frontend {
    /// Sends the prior request of a keyframe when it arrives (the prior actor works while the
    /// keyframe waits in the queue).
    fn request_prior(
        &mut self,
        msg: &Message,
        f: &Arc<Frame>,
        ctx: &mut Ctx,
    ) -> Result<(), ActorError> {
        let mut camera = f.camera.clone();
        camera.distortion.clear();
        let request = PriorRequest {
            frame: msg.meta.frame,
            image: f.image.clone(),
            camera,
        };
        self.st.prior_pending.insert(msg.meta.frame);
        ctx.emit_at(
            "prior_requests",
            msg.meta.frame,
            msg.meta.stamp_ns,
            Payload::PriorRequest(Arc::new(request)),
        )
    }

    /// Whether priors are metric and fix the scale (alignment `Fixed`).
    fn metric_prior(&self) -> bool {
        self.st.prior_align == Some(PriorAlign::Fixed)
            && self.st.slots.iter().any(|s| !s.prior.is_empty())
    }

    /// Attaches the newest slot's prior reply (resampled to the coarse grid), or warns why it
    /// has none; after initialisation its alignment starts from the median ratio (spec §7.4).
    fn attach_prior(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.p.prior != "actor" {
            return Ok(());
        }
        let grid = self.grid()?;
        let Some(slot) = self.st.slots.last() else {
            return Ok(());
        };
        let frame = slot.frame;
        let (iw, ih) = slot.image.as_ref().map_or((0, 0), |f| {
            (f.image.width as usize, f.image.height as usize)
        });
        let Some(reply) = self.st.prior_ready.remove(&frame) else {
            self.st.prior_unusable += 1;
            ctx.warn(format!("tracking.frontend: frame {frame}: no prior reply; keyframe proceeds without a prior"));
            return Ok(());
        };
        let coarse =
            super::prior::coarse_prior(&reply, iw, ih, &grid, self.p.prior_min_confidence as f32);
        let d = match coarse {
            Ok(d) => d,
            Err(why) => {
                self.st.prior_unusable += 1;
                ctx.warn(format!(
                    "tracking.frontend: frame {frame}: prior unusable ({why}); keyframe proceeds without a prior"
                ));
                return Ok(());
            }
        };
        let model = match self.st.prior_align {
            Some(a) => align_from_msg(a),
            None => {
                let m = super::prior::align_model(&self.p.prior_align, reply.kind)
                    .ok_or_else(|| ActorError::failed("unknown prior_align"))?;
                self.st.prior_align = Some(align_to_msg(m));
                m
            }
        };
        let initialized = self.st.initialized;
        let Some(slot) = self.st.slots.last_mut() else {
            return Ok(());
        };
        slot.prior = d;
        self.st.prior_used += 1;
        if initialized {
            match model {
                AlignModel::Fixed => {
                    // A metric prior is a better start than the warped depth where it is known.
                    slot.align = [1.0, 0.0, 0.0, 0.0];
                    for (d, &pr) in slot.disp.iter_mut().zip(&slot.prior) {
                        if hislam_ba::prior::valid(pr) {
                            *d = pr;
                        }
                    }
                }
                m => match m.initial(&slot.disp, &slot.prior) {
                    Some(t) => slot.align = t,
                    None => {
                        slot.prior.clear();
                        self.st.prior_used -= 1;
                        self.st.prior_unusable += 1;
                        ctx.warn(format!("tracking.frontend: frame {frame}: too few pixels with both a prior and a depth estimate to align the prior; keyframe proceeds without it"));
                    }
                },
            }
        }
        Ok(())
    }

    /// With a metric prior: every warm-up slot's inverse depth from its prior (unknown pixels:
    /// the median of the known ones); `false` (nothing changed) without one, or when a warm-up
    /// keyframe has no prior.
    fn take_prior_depths(&mut self) -> bool {
        if self.st.prior_align != Some(PriorAlign::Fixed)
            || self.st.slots.iter().any(|s| s.prior.is_empty())
        {
            return false;
        }
        for slot in &mut self.st.slots {
            let mut known: Vec<f32> = slot
                .prior
                .iter()
                .copied()
                .filter(|&v| hislam_ba::prior::valid(v))
                .collect();
            known.sort_by(f32::total_cmp);
            let fill = known[known.len() / 2];
            for (d, &pr) in slot.disp.iter_mut().zip(&slot.prior) {
                *d = if hislam_ba::prior::valid(pr) {
                    pr
                } else {
                    fill
                };
            }
        }
        true
    }

    /// Alignment at initialisation (spec §7.4): per keyframe `θ` from the median ratio; for a
    /// metric prior the whole warm-up map is scaled once so that its median inverse depth
    /// matches the prior's (`θ = 1`, the scale is then metric).
    fn init_alignment(&mut self) {
        let Some(model) = self.st.prior_align.map(align_from_msg) else {
            return;
        };
        if model == AlignModel::Fixed {
            let (d, pr): (Vec<f32>, Vec<f32>) = self
                .st
                .slots
                .iter()
                .filter(|s| !s.prior.is_empty())
                .flat_map(|s| s.disp.iter().copied().zip(s.prior.iter().copied()))
                .unzip();
            let Some(r) = AlignModel::Scale.initial(&d, &pr).map(|t| t[0]) else {
                return;
            };
            for slot in &mut self.st.slots {
                slot.pose.t = slot.pose.t.map(|v| v * r);
                for x in &mut slot.disp {
                    *x = (*x as f64 / r) as f32;
                }
                slot.align = [1.0, 0.0, 0.0, 0.0];
            }
            return;
        }
        for slot in &mut self.st.slots {
            if slot.prior.is_empty() {
                continue;
            }
            match model.initial(&slot.disp, &slot.prior) {
                Some(t) => slot.align = t,
                None => slot.prior.clear(),
            }
        }
    }
}

impl Actor for Frontend {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        match (port, &msg.payload) {
            ("keyframes", Payload::Frame(f)) => {
                if self.p.prior == "actor" {
                    self.request_prior(msg, f, ctx)?;
                }
                self.st.queue.push_back(msg.clone());
            }
            ("prior_replies", Payload::PriorReply(r)) => {
                if self.st.prior_pending.remove(&r.frame) {
                    self.st.prior_ready.insert(r.frame, r.clone());
                } else {
                    ctx.warn(format!(
                        "tracking.frontend: prior reply for frame {}, which is no keyframe awaiting a prior: ignored",
                        r.frame
                    ));
                }
            }
            ("flow_replies", Payload::FlowReply(r)) => {
                if self.take_reply(r)? {
                    self.finish_call(ctx)?;
                }
            }
            ("loop_candidates", Payload::LoopCandidates(c)) => self.loop_take_candidates(c)?,
            ("pgba_replies", Payload::PgbaReply(r)) => self.loop_take_pgba(r, ctx)?,
            ("ba_replies", Payload::BaReply(r)) => {
                self.take_ba_reply(r)?;
                self.end_call();
            }
            _ => {
                return Err(ActorError::input(
                    port,
                    format!("unexpected {} message", msg.payload.msg_type()),
                ));
            }
        }
        self.pump(ctx)
    }

    fn flush(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.st.ended = true;
        self.pump(ctx)
    }

    fn awaiting_feedback(&self) -> bool {
        self.waiting() || !self.st.prior_pending.is_empty()
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if !self.st.ended {
            // Called without `flush` (tests, recordings made before the end-of-input hook).
            self.flush(ctx)?;
        }
        if self.st.outstanding.is_some() {
            return Err(ActorError::failed(
                "stopped while a flow request awaits its replies (is `flow_replies` wired from every tracking.flow shard?)",
            ));
        }
        if self.st.ba_outstanding.is_some() {
            return Err(ActorError::failed(
                "stopped while a BA request awaits its reply (is `ba_requests` wired to a tracking.ba actor and its `replies` back to `ba_replies`?)",
            ));
        }
        if !self.st.prior_pending.is_empty() {
            return Err(ActorError::failed(format!(
                "stopped while {} prior requests await their replies (is `prior_requests` wired to a prior actor and its `replies` back to `prior_replies`?)",
                self.st.prior_pending.len()
            )));
        }
        if self.p.prior == "actor" {
            ctx.warn(format!(
                "tracking.frontend: depth priors ({}): {} keyframes with a usable prior, {} without",
                self.st
                    .prior_align
                    .map_or("none arrived".to_string(), |a| format!("{a:?}")),
                self.st.prior_used,
                self.st.prior_unusable
            ));
        }
        if self.st.lc.waiting() {
            return Err(ActorError::failed(
                "stopped while a loop query or PGBA request awaits its reply (are `loop_queries` / `loop_candidates` wired to a loop.detect actor and `pgba_requests` / `pgba_replies` to a loop.pgba actor?)",
            ));
        }
        self.loop_summary(ctx);
        if !self.st.initialized {
            return Ok(());
        }
        if self.st.lost > 0 {
            ctx.warn(format!(
                "tracking.frontend: tracking lost on {} keyframes (frames {})",
                self.st.lost,
                ranges_text(&self.st.lost_runs)
            ));
        }
        self.emit_from(ctx, 0)
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use hislam_msgs::Pose;
    use nalgebra::Vector3;

    use super::*;
    use crate::tracking::ba::SchurBa;
    use crate::tracking::kernel_ba::KernelBa;
    use crate::tracking::synthetic::{
        Oracle, ate_sim3, drive, final_keyframes, frame_msg, true_wc,
    };

    fn frontend(speed: f64, blind: Vec<u64>) -> Frontend {
        Frontend::with_parts(
            FrontendParams::default(),
            Box::new(Oracle {
                speed,
                clamp: 4.0,
                blind,
                street: false,
                capture: f32::INFINITY,
                bias: 0.0,
            }),
            Box::new(SchurBa::default()),
        )
    }

    fn ate(kfs: &BTreeMap<u64, Pose>, speed: f64) -> (f64, f64) {
        let est: Vec<Vector3<f64>> = kfs.values().map(|p| Vector3::from(p.t)).collect();
        let gt: Vec<Vector3<f64>> = kfs.keys().map(|&f| true_wc(f, speed).t).collect();
        ate_sim3(&est, &gt)
    }

    fn inputs(n: u64) -> Vec<(&'static str, Message)> {
        (0..n).map(|k| ("keyframes", frame_msg(k))).collect()
    }

    #[test]
    fn recovers_synthetic_trajectory_with_oracle_flow() {
        let mut f = frontend(1.0, vec![]);
        let run = drive(&mut f, OUTPUTS, &inputs(40), true).unwrap();
        let kfs = final_keyframes(&run);
        let st = f.state();
        assert!(st.initialized);
        assert_eq!(kfs.len(), st.slots.len());
        assert!(kfs.len() >= 12, "{} keyframes kept", kfs.len());
        assert!(st.active.len() <= FrontendParams::default().max_factors);
        let (rmse, _) = ate(&kfs, 1.0);
        // Trajectory extent is ~2.4 m; exact targets must give a near-exact trajectory.
        assert!(rmse < 0.01, "ATE {rmse} m over {} keyframes", kfs.len());
        // Scale normalisation held at init time: inverse depths stay in a sane normalised range.
        for s in &st.slots {
            let m = mean(&s.disp);
            assert!(
                m > 0.05 && m < 5.0,
                "frame {} mean inverse depth {m}",
                s.frame
            );
        }
        assert!(run.warnings.is_empty(), "{:?}", run.warnings);
    }

    /// Forward driving down a street (the oracle's street scene: 0.8 units per keyframe along
    /// the optical axis, an S-bend of ±0.2 rad yaw) with exact flow: the estimator alone (factor
    /// graph, prediction, BA) keeps the path and its scale with every prediction rule.
    #[test]
    fn street_with_oracle_flow_keeps_path_and_scale() {
        for (mm, di, huber) in [
            ("constant_position", "mean", 0.0),
            ("constant_velocity", "mean", 0.0),
            ("constant_velocity", "warp", 0.5),
        ] {
            let p = FrontendParams {
                motion_model: mm.into(),
                depth_init: di.into(),
                huber,
                ..FrontendParams::default()
            };
            let (rmse, n) = street_run(p, f32::INFINITY, 60);
            assert!(n >= 12, "{mm} {di}: {n} keyframes");
            // 47 units of driving: exact targets must give a near-exact path.
            assert!(rmse < 0.01, "{mm} {di} huber {huber}: ATE {rmse}");
        }
    }

    /// The street with a matcher of limited reach (`capture`: beyond 1.5 coarse px from the
    /// prediction it confidently reports no motion, as a local search does) and keyframes every
    /// 0.8 units: initialised from the identity (the reference), BA explains the confident
    /// zero flows of the fast-moving periphery by a wrong motion; the two-view bootstrap starts it
    /// from each consecutive pair's own flow, whose smaller displacements the matcher reaches.
    fn street_ate(bootstrap: &str, capture: f32) -> f64 {
        let p = FrontendParams {
            init_bootstrap: bootstrap.into(),
            motion_model: "constant_velocity".into(),
            depth_init: "warp".into(),
            huber: 0.5,
            ..FrontendParams::default()
        };
        street_run(p, capture, 40).0
    }

    /// `n` keyframes down the street with the oracle of reach `capture`: the Sim3 ATE of the
    /// final keyframes and how many there are.
    fn street_run(p: FrontendParams, capture: f32, n: u64) -> (f64, usize) {
        let mut f = Frontend::with_parts(
            p,
            Box::new(Oracle {
                speed: 1.0,
                clamp: 4.0,
                blind: vec![],
                street: true,
                capture,
                bias: 0.0,
            }),
            Box::new(KernelBa),
        );
        let run = drive(&mut f, OUTPUTS, &inputs(n), true).unwrap();
        let kfs = final_keyframes(&run);
        let est: Vec<Vector3<f64>> = kfs.values().map(|p| Vector3::from(p.t)).collect();
        let gt: Vec<Vector3<f64>> = kfs
            .keys()
            .map(|&f| crate::tracking::synthetic::street_wc(f).t)
            .collect();
        (ate_sim3(&est, &gt).0, kfs.len())
    }

    #[test]
    fn two_view_bootstrap_initialises_forward_motion_a_local_matcher_cannot() {
        let (reference, two_view) = (street_ate("none", 1.5), street_ate("two_view", 1.5));
        assert!(
            two_view < 0.1,
            "two-view bootstrap: ATE {two_view} over 31 units"
        );
        // Measured: reference 1.94, two-view 0.0011 (31 units of driving).
        assert!(
            reference > 0.5,
            "the reference start did not fail: ATE {reference}"
        );
        // With exact flow both start well.
        assert!(street_ate("two_view", f32::INFINITY) < 0.01);
    }

    /// The prediction params are checked by name when the actor is built.
    #[test]
    fn unknown_prediction_rules_are_refused() {
        let ctx = BuildCtx::default();
        for (key, bad) in [
            ("motion_model", "\"ballistic\""),
            ("depth_init", "\"zero\""),
            ("rotation_prior", "\"imu\""),
            ("huber", "-1.0"),
        ] {
            let table: toml::Table = toml::from_str(&format!("{key} = {bad}")).unwrap();
            let err = Frontend::build(&table, &ctx).err().expect("refused");
            assert_eq!(err.key.as_deref(), Some(key), "{err:?}");
        }
    }

    #[test]
    fn kernel_ba_recovers_the_trajectory_too() {
        let mut f = Frontend::with_parts(
            FrontendParams::default(),
            Box::new(Oracle {
                speed: 1.0,
                clamp: 4.0,
                blind: vec![],
                street: false,
                capture: f32::INFINITY,
                bias: 0.0,
            }),
            Box::new(KernelBa),
        );
        let run = drive(&mut f, OUTPUTS, &inputs(24), true).unwrap();
        let kfs = final_keyframes(&run);
        assert!(kfs.len() >= 8);
        let (rmse, _) = ate(&kfs, 1.0);
        assert!(rmse < 0.01, "ATE {rmse} m");
    }

    #[test]
    fn snapshot_restore_continues_identically() {
        let all = inputs(22);
        let mut a = frontend(1.0, vec![]);
        let full = drive(&mut a, OUTPUTS, &all, true).unwrap();

        let mut b = frontend(1.0, vec![]);
        let first = drive(&mut b, OUTPUTS, &all[..16], false).unwrap();
        let snap = b.snapshot().unwrap();
        let mut c = frontend(1.0, vec![]);
        c.restore(&snap).unwrap();
        let rest = drive(&mut c, OUTPUTS, &all[16..], true).unwrap();
        let mut joined = first.emitted;
        joined.extend(rest.emitted);
        assert_eq!(joined, full.emitted);
        assert_eq!(c.snapshot().unwrap(), a.snapshot().unwrap());
        assert!(c.restore(&snap[..snap.len() / 2]).is_err());
    }

    #[test]
    fn lost_keyframe_is_dropped_with_warning_and_propagated() {
        let mut f = frontend(1.0, vec![17]);
        let run = drive(&mut f, OUTPUTS, &inputs(24), true).unwrap();
        assert!(
            run.warnings
                .iter()
                .any(|w| w.contains("frame 17: tracking lost")),
            "{:?}",
            run.warnings
        );
        assert_eq!(f.state().lost, 1);
        let kfs = final_keyframes(&run);
        assert!(!kfs.contains_key(&17));
        let (rmse, _) = ate(&kfs, 1.0);
        assert!(rmse < 0.01, "ATE {rmse}");
    }

    #[test]
    fn slow_motion_removes_redundant_keyframes_and_keeps_slots_whole() {
        let mut f = frontend(0.35, vec![]);
        let run = drive(&mut f, OUTPUTS, &inputs(40), true).unwrap();
        let st = f.state();
        assert!(st.removed > 0, "no keyframe removed at low speed");
        // Slots stay whole structs, in frame order, every field sized (spec 6.10 fix).
        let hw = st.grid.unwrap().hw();
        for w in st.slots.windows(2) {
            assert!(w[0].frame < w[1].frame);
        }
        for s in &st.slots {
            assert_eq!((s.disp.len(), s.eta.len()), (hw, hw));
        }
        for e in st.active.iter().chain(&st.inactive) {
            assert!(e.i < st.slots.len() && e.j < st.slots.len() && e.i != e.j);
        }
        let kfs = final_keyframes(&run);
        let (rmse, _) = ate(&kfs, 0.35);
        assert!(rmse < 0.01, "ATE {rmse}");
    }

    #[test]
    fn removing_a_slot_moves_every_field_and_reindexes_edges() {
        let mut f = frontend(1.0, vec![]);
        drive(&mut f, OUTPUTS, &inputs(14), false).unwrap();
        let n = f.st.slots.len();
        let after = f.st.slots[n - 1].clone();
        let edges_before =
            f.st.active
                .iter()
                .filter(|e| e.i == n - 1 || e.j == n - 1)
                .count();
        f.remove_slot(n - 2);
        assert_eq!(f.st.slots[n - 2], after);
        let edges_after =
            f.st.active
                .iter()
                .filter(|e| e.i == n - 2 || e.j == n - 2)
                .count();
        assert!(edges_after <= edges_before && edges_after > 0);
        assert!(f.st.active.iter().all(|e| e.i < n - 1 && e.j < n - 1));
    }

    #[test]
    fn short_stream_initialises_at_stop_and_bad_input_is_an_error() {
        let mut f = frontend(1.0, vec![]);
        let run = drive(&mut f, OUTPUTS, &inputs(6), true).unwrap();
        assert!(f.state().initialized);
        assert!(
            run.warnings
                .iter()
                .any(|w| w.contains("initialised on those"))
        );
        let kfs = final_keyframes(&run);
        assert!(kfs.len() >= 3);

        let mut g = frontend(1.0, vec![]);
        let bad = Message {
            meta: Default::default(),
            payload: Payload::Scalar(1.0),
        };
        assert!(drive(&mut g, OUTPUTS, &[("keyframes", bad)], false).is_err());
        let mut m = frame_msg(0);
        if let Payload::Frame(fr) = &mut m.payload {
            Arc::make_mut(fr).image.data.make_mut().pop();
        }
        let e = drive(&mut g, OUTPUTS, &[("keyframes", m)], false)
            .err()
            .unwrap();
        assert!(e.to_string().contains("bytes"), "{e}");
    }

    #[test]
    fn two_keyframes_initialise_two_view_and_one_gives_a_clear_warning() {
        // A short clip whose motion filter kept only its first and last frame.
        let two = [("keyframes", frame_msg(0)), ("keyframes", frame_msg(3))];
        let mut f = frontend(1.0, vec![]);
        let run = drive(&mut f, OUTPUTS, &two, true).unwrap();
        assert!(f.state().initialized);
        let kfs = final_keyframes(&run);
        assert_eq!(kfs.keys().copied().collect::<Vec<_>>(), vec![0, 3]);
        // Monocular: only the direction of the baseline is observable; compare it to the truth.
        let est = Vector3::from(kfs[&3].t) - Vector3::from(kfs[&0].t);
        let gt = true_wc(3, 1.0).t - true_wc(0, 1.0).t;
        let cos = est.dot(&gt) / (est.norm() * gt.norm());
        assert!(
            cos > 0.99,
            "baseline direction off: cos {cos}, est {est:?}, gt {gt:?}"
        );
        assert!(
            run.warnings.iter().any(|w| w.contains("frames 0..=3")),
            "{:?}",
            run.warnings
        );

        let mut g = frontend(1.0, vec![]);
        let run = drive(&mut g, OUTPUTS, &two[..1], true).unwrap();
        assert!(!g.state().initialized);
        assert!(final_keyframes(&run).is_empty());
        assert!(
            run.warnings.iter().any(|w| w.contains("no trajectory")),
            "{:?}",
            run.warnings
        );
    }

    #[test]
    fn params_defaults_and_unknown_flow() {
        let t: toml::Table = "flow = \"nope\"".parse().unwrap();
        let e = Frontend::build(&t, &BuildCtx::default()).err().unwrap();
        assert_eq!(e.key.as_deref(), Some("flow"));
        let t: toml::Table = "bogus = 1".parse().unwrap();
        assert!(Frontend::build(&t, &BuildCtx::default()).is_err());
        // Defaults: classical flow (kernels/flow) and kernels/ba.
        assert!(Frontend::build(&toml::Table::new(), &BuildCtx::default()).is_ok());
        let t: toml::Table = "ba = \"reference\"".parse().unwrap();
        assert!(Frontend::build(&t, &BuildCtx::default()).is_ok());
    }
}
