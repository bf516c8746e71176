//! The params of `tracking.frontend` and their defaults.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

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
    /// After this many keyframes lost in a row, relocalisation against the last good keyframe
    /// is given up and a new map segment is initialised (`segments.rs`); 0: never (the pose
    /// stays propagated until a keyframe relocalises).
    pub reinit_after: usize,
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
    /// Post-keyframe insertion at the end of stream (spec §11.1, `frontend/post_keyframes.rs`):
    /// `"none"` or `"end"`: before the global BA, every pair of consecutive keyframes whose views
    /// overlap too little (`post_covis`) gets frames between them as new keyframes, taken from
    /// the `frames` input (every preprocessed frame) and sent on `post_frames` (the map's images
    /// of them). Needs `global_ba = "end"` (the new keyframes' poses and depths come from it).
    pub post_keyframes: String,
    /// A pair of consecutive keyframes `(a, b)` gets `min(post_max_per_gap, ceil(F /
    /// post_covis) - 1)` new keyframes, evenly spaced in frame index, when `F` (the mean of the
    /// fraction of `a`'s coarse pixels that reproject outside `b` and the reverse, at the
    /// current poses and depths) exceeds `post_covis` (a fraction of the image).
    pub post_covis: f64,
    pub post_max_per_gap: usize,
    /// At most this fraction of a segment's keyframes are inserted (the pairs that share least
    /// first): it bounds what the insertion adds to the global BA and the map.
    pub post_max_fraction: f64,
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
    /// Each PGBA request also carries relative-pose factors of the active edges at the current
    /// estimate (the reference has factors of inactive edges only; `loop_closure.rs`).
    pub loop_window_factors: bool,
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
            reinit_after: 4,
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
            post_keyframes: "none".into(),
            post_covis: 0.2,
            post_max_per_gap: 3,
            post_max_fraction: 0.5,
            loop_closure: "none".into(),
            loop_min_weight: 0.05,
            loop_pgba_steps: 3,
            loop_settle_calls: 2,
            loop_window_factors: true,
        }
    }
}
