//! Message types exchanged between hislam actors.
//!
//! Every message is a [`Message`]: metadata ([`Meta`]) plus a typed [`Payload`]. Ports declare the
//! [`MsgType`] they carry and the graph checker refuses edges whose types differ.
//!
//! Large payloads (images, depth maps) sit behind an [`Arc`], so fan-out and in-process hops never
//! copy pixels. Pixel and compressed-image bytes are a [`Blob`], which a cross-process receiver
//! can borrow from the shared-memory sample instead of copying ([`Payload::decode_shared`]). The wire encoding (recording, shared memory) is [postcard] over serde, see
//! [`Payload::encode`]; it is specified in `docs/wire-protocol.md`.
//!
//! Conventions used throughout:
//! - Poses are camera-to-world `T_wc` (TUM convention) unless a type says otherwise; translation in
//!   metres (or the run's arbitrary monocular scale), quaternions in **xyzw** order, unit norm.
//! - Pixel `(u, v)` has its centre at integer coordinates; `u` grows right, `v` down (OpenCV).
//! - Images are row-major, interleaved RGB, 8 bits per channel.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

mod blob;
pub use blob::{
    BLOB_REF_LEN, Blob, BlobAlloc, BlobRef, BlobRefDecoder, BlobRefEncoder, F32s, MIN_SHARED,
    SharedBytes, set_blob_alloc, with_ref_decoder, with_ref_encoder,
};

/// Metadata carried by every message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub struct Meta {
    /// Sequence number of the message on its output port, assigned by the runtime, from 0.
    pub seq: u64,
    /// Index of the input frame this message derives from (0-based order of the input stream).
    pub frame: u64,
    /// Time of validity of that frame in nanoseconds since the dataset's epoch (for TUM: the
    /// timestamp in `rgb.txt`; for datasets without timestamps: `frame * period`).
    pub stamp_ns: i64,
}

impl Meta {
    /// Time of validity in seconds.
    pub fn stamp_s(&self) -> f64 {
        self.stamp_ns as f64 * 1e-9
    }
}

/// A message: metadata plus payload.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Message {
    pub meta: Meta,
    pub payload: Payload,
}

/// Pinhole camera with optional radial-tangential distortion, in pixels of the image it describes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    /// Focal lengths in pixels.
    pub fx: f64,
    pub fy: f64,
    /// Principal point in pixels (pixel centres at integer coordinates).
    pub cx: f64,
    pub cy: f64,
    /// OpenCV radial-tangential coefficients `k1 k2 p1 p2 [k3]`; empty when undistorted.
    pub distortion: Vec<f64>,
}

/// An 8-bit RGB image, row-major, interleaved (`data.len() == width * height * 3`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageRgb8 {
    pub width: u32,
    pub height: u32,
    /// The pixels (encoded like `serde_bytes`; may borrow a shared-memory sample, see [`Blob`]).
    pub data: Blob,
}

/// A single-channel f32 image, row-major (`data.len() == width * height`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageF32 {
    pub width: u32,
    pub height: u32,
    pub data: F32s,
}

/// A camera frame from a source or a preprocessing actor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub image: ImageRgb8,
    pub camera: Camera,
}

/// A camera frame as the source file stores it (JPEG or PNG bytes, not decoded), so that
/// recordings stay small and viewers (Foxglove `CompressedImage`) can show them. The `decode` actor
/// turns it into a [`Frame`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncodedFrame {
    /// `"jpeg"` or `"png"`.
    pub format: String,
    /// The file's bytes (encoded like `serde_bytes`; may borrow a shared-memory sample).
    pub data: Blob,
    /// Calibration of the image as stored (before any resize or undistortion).
    pub camera: Camera,
    /// Where the image came from (a path relative to the dataset root), for error messages.
    pub origin: String,
}

/// A rigid transform camera-to-world `T_wc`: `x_world = R(q) x_cam + t`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Translation in world units.
    pub t: [f64; 3],
    /// Unit quaternion, **xyzw**.
    pub q: [f64; 4],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        t: [0.0; 3],
        q: [0.0, 0.0, 0.0, 1.0],
    };
}

/// A pose at a time (the message's [`Meta`] carries frame index and stamp).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    /// Time in seconds (copy of the meta stamp, kept for TUM output precision).
    pub stamp_s: f64,
    pub pose: Pose,
}

/// Whether a [`Keyframe`] message adds or updates a keyframe, or withdraws it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum KeyframeStatus {
    /// The keyframe is in the map; this message carries its latest estimate (later messages for
    /// the same frame index supersede earlier ones).
    Active,
    /// The frontend removed this keyframe (redundant, or tracking was lost on it): consumers drop
    /// what they hold for this frame index. Pose and inverse depth are the last estimate.
    Removed,
}

/// The tracking frontend's current estimate of one keyframe.
///
/// The message's [`Meta`] frame index and stamp are those of the input frame that became the
/// keyframe (stable across slot shifts), not of the frame that triggered the update.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Keyframe {
    /// Camera-to-world pose `T_wc` in the run's monocular scale (after initialisation the mean
    /// inverse depth of the map is `1 / scale_multiplier`, i.e. 0.5 by default).
    pub pose: Pose,
    /// Inverse depth (1 / z, in inverse world units) on the coarse grid (1/8 of the frame's
    /// resolution, `inv_depth.width == camera.width`); row-major, > 0.
    pub inv_depth: ImageF32,
    /// Intrinsics of the COARSE grid: `K/8` of the frame's full-resolution camera (coarse pixel `u`
    /// is full-resolution pixel `8u`, spec §2.4), width/height of the grid, no distortion.
    pub camera: Camera,
    pub status: KeyframeStatus,
}

/// One keyframe as a [`FlowRequest`] shows it to the flow operator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlowKeyframe {
    /// Index of the input frame that became the keyframe: its stable id (flow actors cache
    /// images and pyramids by it).
    pub frame: u64,
    /// **World-to-camera** pose `T_cw` (unlike [`Pose`] messages): `x_cam = R(q) x_world + t`,
    /// translation in the run's monocular scale.
    pub t_cw: [f64; 3],
    /// Unit quaternion of `T_cw`, **xyzw**.
    pub q_cw: [f64; 4],
    /// Current inverse depth on the coarse grid (`h * w`, row-major, inverse world units).
    pub disp: F32s,
}

/// One call of the flow operator (the role of DROID's update operator, spec §5.5), sent by the
/// frontend to every flow actor (shard). Per-edge arrays hold `h * w * 2` values, `(u, v)`
/// interleaved, in coarse pixels (coarse pixel `u` is full-resolution pixel `8u`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlowRequest {
    /// Request id, one per operator call (from 0); replies carry it back.
    pub id: u64,
    /// Coarse grid size.
    pub h: u32,
    pub w: u32,
    /// Coarse intrinsics `K/8`: `fx, fy, cx, cy` in coarse pixels.
    pub intr: [f64; 4],
    /// The keyframes the edges refer to, in frontend slot order.
    pub keyframes: Vec<FlowKeyframe>,
    /// Directed edges `(i, j)` as indices into `keyframes`; `i` is the source.
    pub edges: Vec<(u32, u32)>,
    /// Current reprojection of each source pixel into the target, per edge.
    pub coords1: F32s,
    /// The edge's previous target per edge (equal to its reprojection for a fresh edge).
    pub targets: F32s,
    /// The source keyframes of the edges (indices into `keyframes`), sorted, unique.
    pub sources: Vec<u32>,
    /// Keyframe images (full preprocessed resolution) not sent in an earlier request, by frame
    /// id; a flow actor keeps them until told to forget them.
    pub images: Vec<(u64, Arc<Frame>)>,
    /// Frame ids that no later request refers to: drop their images and caches. Applied before
    /// `images`.
    pub forget: Vec<u64>,
}

/// A flow actor's answer to one [`FlowRequest`]: the edges and sources of its shard.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlowReply {
    /// The request's id.
    pub id: u64,
    /// This shard, and the number of shards the replier was configured with.
    pub shard: u32,
    pub shards: u32,
    /// Indices into the request's `edges` answered here, increasing.
    pub edges: Vec<u32>,
    /// Per answered edge (`h * w * 2`, same layout as the request): the revised target, and the
    /// confidence per coordinate in `[0, 1]` (0 = ignore).
    pub targets: F32s,
    pub weights: F32s,
    /// Indices into the request's `sources` answered here, increasing.
    pub sources: Vec<u32>,
    /// Per answered source: the per-pixel depth damping `eta > 0` (`h * w`).
    pub eta: F32s,
}

/// One keyframe of a [`BaRequest`]: its current estimate and whether its pose is held fixed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaKeyframe {
    /// Index of the input frame that became the keyframe (its stable id; for diagnostics).
    pub frame: u64,
    /// **World-to-camera** pose `T_cw` (like [`FlowKeyframe`]): translation in the run's
    /// monocular scale, unit quaternion **xyzw**.
    pub t_cw: [f64; 3],
    pub q_cw: [f64; 4],
    /// The pose is a gauge / window-boundary pose: BA does not move it (its depths still move).
    pub fixed: bool,
    /// Inverse depth on the coarse grid (`h * w`, row-major, inverse world units).
    pub disp: F32s,
    /// The flow operator's raw depth damping `eta > 0` per coarse pixel (`h * w`); the solver
    /// uses `0.2 * eta + 1e-7`.
    pub eta: F32s,
    /// The keyframe's depth prior on the coarse grid, `h * w` raw prior inverse depth `ď` in
    /// the prior's units (`<= 0` or non-finite: no prior at that pixel), or empty when the
    /// keyframe has none ([`BaPrior`]).
    pub prior: F32s,
    /// Alignment coefficients `θ` of the prior (4 values, meaning per [`PriorAlign`]), or empty.
    pub align: Vec<f64>,
}

/// One dense BA call (spec §6.4-6.7) from the tracking frontend to a `tracking.ba` actor: a local
/// problem over the keyframes its edges touch plus the free window. Per-edge arrays hold
/// `h * w * 2` values, `(u, v)` interleaved, in coarse pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaRequest {
    /// Request id, one per BA call (from 0); the reply carries it back.
    pub id: u64,
    /// Coarse grid size.
    pub h: u32,
    pub w: u32,
    /// Coarse intrinsics `K/8`: `fx, fy, cx, cy` in coarse pixels.
    pub intr: [f64; 4],
    /// The problem's keyframes in frontend slot order; the fixed ones come first.
    pub keyframes: Vec<BaKeyframe>,
    /// Directed edges `(i, j)` as indices into `keyframes`: source `i`'s depth observed in `j`.
    pub edges: Vec<(u32, u32)>,
    /// Per edge: the flow operator's target coordinates of source pixels in the target keyframe.
    pub targets: F32s,
    /// Per edge: the confidence of each target coordinate in `[0, 1]`.
    pub weights: F32s,
    /// Gauss-Newton iterations.
    pub iters: u32,
    /// Damping of the reduced camera system: `eps` added to its diagonal, `lambda` times it.
    pub eps: f64,
    pub lambda: f64,
    /// Points whose transformed depth is below this (normalised units) are ignored.
    pub min_depth: f64,
    /// Multiplies the confidences (0.001, spec §6.4).
    pub weight_scale: f64,
    /// Lower bound on inverse depth after each step.
    pub min_disp: f32,
    /// Huber threshold on each pixel's reprojection residual (coarse px; `0`: least squares).
    pub huber: f64,
    /// How the keyframes' depth priors enter this call (`BaPrior::default()`: not at all).
    pub prior: BaPrior,
}

/// How a prior inverse depth `ď` is aligned to the map's inverse depth: `a = φ(p)·θ`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum PriorAlign {
    /// `a = θ₀ ď`, `θ₀` held fixed (metric priors such as sensor depth).
    #[default]
    Fixed,
    /// `a = θ₀ ď`, one free scale per keyframe.
    Scale,
    /// `a = θ₀ ď + θ₁`, free scale and shift per keyframe.
    ScaleShift,
    /// JDSA's 2x2 grid of scales at the image corners, bilinear in between (spec §7.1):
    /// `θ = (s00, s01, s10, s11)`, row (v) then column (u).
    Grid2x2,
}

/// The depth-prior part of a [`BaRequest`] (spec §7): with `in_ba` the BA iterations include
/// the term `alpha * (d - a)^2` (RGB-D mode); with `jdsa` one JDSA step (poses fixed, `θ` and
/// depths free, spec §7.2) follows the BA iterations and the reply carries the updated `θ`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BaPrior {
    pub align: PriorAlign,
    /// Weight `α` against the reprojection weights `weight_scale * w`.
    pub alpha: f64,
    pub in_ba: bool,
    pub jdsa: bool,
}

/// What a prior actor is asked for: the depth (and normals) of one keyframe. The message's
/// [`Meta`] carries the keyframe's frame index and stamp.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PriorRequest {
    /// The keyframe's frame index (its stable id); the reply names it.
    pub frame: u64,
    /// The keyframe image as the tracker sees it (after undistortion and resize).
    pub image: ImageRgb8,
    /// The intrinsics and size of `image` (no distortion).
    pub camera: Camera,
}

/// What a [`PriorReply`]'s `depth` holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PriorKind {
    /// Depth along the optical axis in metres (sensor depth, metric networks).
    MetricDepth,
    /// Depth up to an unknown scale (monocular networks such as Omnidata).
    RelativeDepth,
    /// Inverse depth (disparity) up to an unknown scale (and possibly a shift: Depth Anything).
    RelativeInverseDepth,
}

/// A prior actor's answer to a [`PriorRequest`], at any resolution covering the whole image
/// (the consumer resamples; pixel centres at integer coordinates scale with the image size).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PriorReply {
    /// The request's frame.
    pub frame: u64,
    pub kind: PriorKind,
    /// Row-major depth or inverse depth per `kind`; `<= 0` or non-finite: unknown there.
    /// Width and height 0: no prior for this keyframe (the keyframe proceeds without one).
    pub depth: ImageF32,
    /// Optional unit normals (`3 * width * height`, xyz interleaved, same grid as `depth`),
    /// camera frame (x right, y down, z forward), pointing towards the camera (`z < 0` on a
    /// fronto-parallel wall); empty when the prior has none.
    pub normals: F32s,
    /// Optional confidence in `[0, 1]` per depth pixel (same grid); empty: all 1.
    pub confidence: F32s,
}

/// One keyframe of a [`BaReply`], in the request's order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaKeyframeUpdate {
    /// Updated world-to-camera pose `T_cw` (equal to the request's for a fixed keyframe).
    pub t_cw: [f64; 3],
    pub q_cw: [f64; 4],
    /// Updated inverse depth (`h * w`).
    pub disp: F32s,
    /// Updated alignment coefficients `θ` (after JDSA), or the request's (empty if it had none).
    pub align: Vec<f64>,
}

/// A `tracking.ba` actor's answer to a [`BaRequest`]. Values may be non-finite if the solve
/// diverged: the frontend then does not apply them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaReply {
    /// The request's id.
    pub id: u64,
    /// Every keyframe of the request, in its order.
    pub keyframes: Vec<BaKeyframeUpdate>,
    /// Weighted squared residual before the first and after the last iteration.
    pub cost_before: f64,
    pub cost_after: f64,
    /// Iterations whose reduced system could not be factorised (pose update set to zero).
    pub failed_solves: u32,
}

/// The parameters of a set of 3D Gaussians, structure of arrays (spec 10.1), or a gradient or
/// optimiser step of the same layout. `n` Gaussians: `means` and `log_scales` `3n` (x, y, z),
/// `rotations` `4n` (quaternions **wxyz**, real part first, not necessarily normalised),
/// `opacity_logits` `n` (opacity = sigmoid), `colors` `3n` (linear RGB in [0, 1]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GaussianParams {
    /// Means in world coordinates (the SLAM world of the trajectory), world units.
    pub means: F32s,
    pub rotations: F32s,
    /// Natural logarithms of the standard deviations along the Gaussian's axes.
    pub log_scales: F32s,
    pub opacity_logits: F32s,
    pub colors: F32s,
}

/// A set of Gaussians with the keyframe each is anchored to (the input frame index of the
/// keyframe that spawned it; clones and splits inherit it).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GaussianSet {
    pub params: GaussianParams,
    pub anchors: Vec<u32>,
}

/// A change of the map's layout (which Gaussian sits at which index) since the previous
/// [`MapAdamRequest`]; an optimiser applies them in order to its per-Gaussian state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum LayoutChange {
    /// This many Gaussians were appended (fresh state).
    Append(u32),
    /// Only the Gaussians with `true` remain, in order (one flag per Gaussian before).
    Retain(Vec<bool>),
    /// The state of these Gaussians (indices after the previous changes) restarts.
    Reset(Vec<u32>),
}

/// One optimiser step of the map (`map.update` to `map.adam`, spec 10.8 / 11.3): the gradients
/// of one iteration's loss with respect to every Gaussian parameter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapAdamRequest {
    /// Request id (from 0); the reply carries it back.
    pub id: u64,
    /// Layout changes since the previous request, applied before the step.
    pub layout: Vec<LayoutChange>,
    /// dL/d(parameter), same layout as the map after `layout`.
    pub grads: GaussianParams,
    /// Multiplies the means' learning rate (the refinement's decay; 1 online).
    pub lr_means_factor: f32,
    /// Refinement only: one keyframe's camera gradients, `[dτ (3), dφ (3), da, db]` for the
    /// left-perturbation twist `T_cw <- Exp(τ, φ) T_cw` (translation first) and the exposure
    /// `e^a I + b`.
    pub camera: Option<(u64, [f32; 8])>,
}

/// The step `map.adam` computed: add it to the parameters (`x += step`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapAdamReply {
    pub id: u64,
    pub step: GaussianParams,
    /// With a camera request: the twist to apply (`T_cw <- Exp(step[..6]) T_cw`) and the
    /// exposure increments `[da, db]`.
    pub camera: Option<(u64, [f32; 8])>,
}

/// How one keyframe moved: its world-to-camera pose before and after (translation, unit
/// quaternion **xyzw**), and the Sim(3) scale of the update (1 for BA; depths become `z / s`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyframeMotion {
    /// The keyframe's input frame index (the anchor id of its Gaussians).
    pub frame: u64,
    pub old_t_cw: [f64; 3],
    pub old_q_cw: [f64; 4],
    pub new_t_cw: [f64; 3],
    pub new_q_cw: [f64; 4],
    pub scale: f64,
}

/// A map deformation (`map.update` to `map.deform`, spec 10.9): the Gaussians and the keyframes
/// that moved.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapDeformRequest {
    pub id: u64,
    pub gaussians: GaussianSet,
    pub motions: Vec<KeyframeMotion>,
}

/// The deformed Gaussians (same order and anchors as the request's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapDeformReply {
    pub id: u64,
    pub gaussians: GaussianSet,
    /// How many Gaussians moved.
    pub moved: u64,
}

/// One keyframe of a [`GaussianMap`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapKeyframe {
    /// Input frame index and time of validity (ns) of the keyframe.
    pub frame: u64,
    pub stamp_ns: i64,
    /// Camera-to-world pose `T_wc` after the refinement.
    pub pose: Pose,
    /// Exposure `[a, b]` (`I' = e^a I + b`): estimated online with `map.update`'s
    /// `online_exposure`, then by the refinement; the map's colours are in the exposure `[0, 0]`.
    pub exposure: [f32; 2],
}

/// The Gaussian map at the end of a run (`map.update` to the map sinks): Gaussians in the
/// frame of the trajectory (camera-to-world poses, OpenCV camera axes), its keyframes, and the
/// camera (intrinsics, size) the map was trained at.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GaussianMap {
    pub gaussians: GaussianSet,
    pub keyframes: Vec<MapKeyframe>,
    pub camera: Camera,
}

/// One keyframe of a [`LoopQuery`]: its current estimate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopKeyframe {
    /// The keyframe's input frame index (its stable id; loop pairs name it).
    pub frame: u64,
    /// **World-to-camera** pose `T_cw` (translation in the run's scale, unit quaternion xyzw).
    pub t_cw: [f64; 3],
    pub q_cw: [f64; 4],
    /// Inverse depth on the coarse grid (`h * w`, row-major, inverse world units).
    pub disp: F32s,
}

/// A loop-detection query of the tracking frontend to `loop.detect` (spec 8), sent after each
/// keyframe update: every keyframe in index order with its current estimate; `query` is the
/// keyframe to test against the older ones. Exactly one [`LoopCandidates`] answers it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopQuery {
    /// Query id (from 0); the answer carries it back.
    pub id: u64,
    /// Coarse grid size.
    pub h: u32,
    pub w: u32,
    /// Coarse intrinsics `K/8`: `fx, fy, cx, cy` in coarse pixels.
    pub intr: [f64; 4],
    /// All keyframes, oldest first.
    pub keyframes: Vec<LoopKeyframe>,
    /// Index into `keyframes` of the keyframe to test.
    pub query: u32,
    /// The stream ended: emit whatever is pending (spec 8 step 7).
    pub flush: bool,
}

/// `loop.detect`'s answer to a [`LoopQuery`]: a loop job (the pending pairs, when the batching
/// rule of spec 8 step 6 released them), or no pairs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopCandidates {
    /// The query's id.
    pub id: u64,
    /// Loop pairs `(old, new)` by keyframe frame index; empty: nothing to do now.
    pub pairs: Vec<(u64, u64)>,
    /// Candidates found for this query (before batching; for the summary).
    pub found: u32,
}

/// One keyframe of a [`PgbaRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PgbaKeyframe {
    /// Input frame index of the keyframe (diagnostics).
    pub frame: u64,
    /// **World-to-camera** pose `T_cw` (the Sim(3) pose starts at scale 1, spec 9.4).
    pub t_cw: [f64; 3],
    pub q_cw: [f64; 4],
    /// Inverse depth on the coarse grid (`h * w`).
    pub disp: F32s,
    /// The flow operator's raw depth damping per pixel (`h * w`); the solver uses
    /// `0.2 * eta + 1e-7`.
    pub eta: F32s,
}

/// A relative-pose factor of a [`PgbaRequest`] (spec 9.1): measured `T_ij` (camera i to camera
/// j, world-to-camera convention: `T_ij ~ T_j T_i^-1`) and the diagonal of its covariance,
/// `(tau, phi)` order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PgbaRelPose {
    /// Indices into the request's `keyframes`.
    pub i: u32,
    pub j: u32,
    pub t: [f64; 3],
    pub q: [f64; 4],
    pub var: [f64; 6],
}

/// One Sim(3) pose-graph BA call (spec 9.2) to `loop.pgba`: keyframes, reprojection edges with
/// their flow targets and weights (`h * w * 2` per edge, `(u, v)` interleaved, coarse pixels),
/// relative-pose factors, and the solver settings. Keyframes `< t0` are fixed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PgbaRequest {
    /// Request id (from 0); the reply carries it back.
    pub id: u64,
    pub h: u32,
    pub w: u32,
    /// Coarse intrinsics `K/8`.
    pub intr: [f64; 4],
    pub keyframes: Vec<PgbaKeyframe>,
    /// First free keyframe (indices into `keyframes`).
    pub t0: u32,
    /// Directed edges `(i, j)` into `keyframes`.
    pub edges: Vec<(u32, u32)>,
    pub targets: F32s,
    pub weights: F32s,
    pub rel: Vec<PgbaRelPose>,
    /// Calls of the Gauss-Newton step (each `iters` iterations) with the same targets.
    pub steps: u32,
    pub iters: u32,
    /// Damping of the reduced system (spec: 1e-3 added, 1e-5 relative).
    pub eps: f64,
    pub lambda: f64,
    /// Reprojection weight scale (0.001) and relative-pose information scale `pw` (1e-3).
    pub weight_scale: f64,
    pub pose_weight: f64,
    /// Inverse-depth bounds after each step (spec: 0.001 and 10).
    pub min_disp: f32,
    pub max_disp: f32,
}

/// One keyframe of a [`PgbaReply`]: the optimised Sim(3) world-to-camera pose `x -> s R x + t`
/// and inverse depth in that Sim(3) frame (the caller converts, spec 9.4: `T = (R, t / s)`,
/// `d <- s d`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PgbaKeyframeUpdate {
    pub t_cw: [f64; 3],
    pub q_cw: [f64; 4],
    pub scale: f64,
    pub disp: F32s,
}

/// `loop.pgba`'s answer: every keyframe of the request in order, or, when the solve failed
/// (non-finite values, a rising cost, a singular system), `rejected` with the reason and no
/// keyframes: the caller keeps its state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PgbaReply {
    pub id: u64,
    pub keyframes: Vec<PgbaKeyframeUpdate>,
    /// Total cost (reprojection + relative pose) before the first and after the last step.
    pub cost_before: f64,
    pub cost_after: f64,
    /// Why the result must not be applied (which step, iteration and keyframe), or `None`.
    pub rejected: Option<String>,
}

/// Message payloads. The variant name is the message type name used in port declarations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Payload {
    /// A camera frame, decoded.
    Frame(Arc<Frame>),
    /// A camera frame as stored by the dataset (compressed).
    EncodedFrame(Arc<EncodedFrame>),
    /// Ground-truth camera pose, for evaluation sinks only: algorithm actors never declare it.
    GtPose(PoseStamped),
    /// Estimated camera pose of one frame.
    Pose(PoseStamped),
    /// A dense depth map in metres, 0 where invalid, aligned with a frame.
    Depth(Arc<ImageF32>),
    /// A scalar, for tests and simple diagnostics.
    Scalar(f64),
    /// Opaque bytes, for transport tests and benchmarks.
    Bytes(#[serde(with = "serde_bytes")] Vec<u8>),
    /// A keyframe estimate from the tracking frontend.
    Keyframe(Arc<Keyframe>),
    /// A flow-operator call from the tracking frontend.
    FlowRequest(Arc<FlowRequest>),
    /// A flow actor's answer to a [`FlowRequest`].
    FlowReply(Arc<FlowReply>),
    /// A dense BA call from the tracking frontend.
    BaRequest(Arc<BaRequest>),
    /// A BA actor's answer to a [`BaRequest`].
    BaReply(Arc<BaReply>),
    /// A map optimiser step request (gradients).
    MapAdamRequest(Arc<MapAdamRequest>),
    /// A map optimiser's step.
    MapAdamReply(Arc<MapAdamReply>),
    /// A map deformation request.
    MapDeformRequest(Arc<MapDeformRequest>),
    /// The deformed Gaussians.
    MapDeformReply(Arc<MapDeformReply>),
    /// The final Gaussian map.
    GaussianMap(Arc<GaussianMap>),
    /// A depth-prior request for one keyframe.
    PriorRequest(Arc<PriorRequest>),
    /// A prior actor's depth (and normals) for a keyframe.
    PriorReply(Arc<PriorReply>),
    /// A loop-detection query (spec 8).
    LoopQuery(Arc<LoopQuery>),
    /// Loop pairs released for a query.
    LoopCandidates(Arc<LoopCandidates>),
    /// A Sim(3) pose-graph BA call (spec 9.2).
    PgbaRequest(Arc<PgbaRequest>),
    /// Its result or rejection.
    PgbaReply(Arc<PgbaReply>),
}

/// The type of a payload, as named in port declarations and in `graph.toml` diagnostics.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum MsgType {
    Frame,
    EncodedFrame,
    GtPose,
    Pose,
    Depth,
    Scalar,
    Bytes,
    Keyframe,
    FlowRequest,
    FlowReply,
    BaRequest,
    BaReply,
    MapAdamRequest,
    MapAdamReply,
    MapDeformRequest,
    MapDeformReply,
    GaussianMap,
    PriorRequest,
    PriorReply,
    LoopQuery,
    LoopCandidates,
    PgbaRequest,
    PgbaReply,
}

impl MsgType {
    /// All message types, in declaration order.
    pub const ALL: &'static [MsgType] = &[
        MsgType::Frame,
        MsgType::EncodedFrame,
        MsgType::GtPose,
        MsgType::Pose,
        MsgType::Depth,
        MsgType::Scalar,
        MsgType::Bytes,
        MsgType::Keyframe,
        MsgType::FlowRequest,
        MsgType::FlowReply,
        MsgType::BaRequest,
        MsgType::BaReply,
        MsgType::MapAdamRequest,
        MsgType::MapAdamReply,
        MsgType::MapDeformRequest,
        MsgType::MapDeformReply,
        MsgType::GaussianMap,
        MsgType::PriorRequest,
        MsgType::PriorReply,
        MsgType::LoopQuery,
        MsgType::LoopCandidates,
        MsgType::PgbaRequest,
        MsgType::PgbaReply,
    ];

    /// The type's name (same as the [`Payload`] variant).
    pub fn name(self) -> &'static str {
        match self {
            MsgType::Frame => "Frame",
            MsgType::EncodedFrame => "EncodedFrame",
            MsgType::GtPose => "GtPose",
            MsgType::Pose => "Pose",
            MsgType::Depth => "Depth",
            MsgType::Scalar => "Scalar",
            MsgType::Bytes => "Bytes",
            MsgType::Keyframe => "Keyframe",
            MsgType::FlowRequest => "FlowRequest",
            MsgType::FlowReply => "FlowReply",
            MsgType::BaRequest => "BaRequest",
            MsgType::BaReply => "BaReply",
            MsgType::MapAdamRequest => "MapAdamRequest",
            MsgType::MapAdamReply => "MapAdamReply",
            MsgType::MapDeformRequest => "MapDeformRequest",
            MsgType::MapDeformReply => "MapDeformReply",
            MsgType::GaussianMap => "GaussianMap",
            MsgType::PriorRequest => "PriorRequest",
            MsgType::PriorReply => "PriorReply",
            MsgType::LoopQuery => "LoopQuery",
            MsgType::LoopCandidates => "LoopCandidates",
            MsgType::PgbaRequest => "PgbaRequest",
            MsgType::PgbaReply => "PgbaReply",
        }
    }
}

impl std::fmt::Display for MsgType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Errors of the wire encoding.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("cannot encode message: {0}")]
    Encode(postcard::Error),
    #[error("cannot decode message: {0}")]
    Decode(postcard::Error),
}

impl Payload {
    /// The payload's message type.
    pub fn msg_type(&self) -> MsgType {
        match self {
            Payload::Frame(_) => MsgType::Frame,
            Payload::EncodedFrame(_) => MsgType::EncodedFrame,
            Payload::GtPose(_) => MsgType::GtPose,
            Payload::Pose(_) => MsgType::Pose,
            Payload::Depth(_) => MsgType::Depth,
            Payload::Scalar(_) => MsgType::Scalar,
            Payload::Bytes(_) => MsgType::Bytes,
            Payload::Keyframe(_) => MsgType::Keyframe,
            Payload::FlowRequest(_) => MsgType::FlowRequest,
            Payload::FlowReply(_) => MsgType::FlowReply,
            Payload::BaRequest(_) => MsgType::BaRequest,
            Payload::BaReply(_) => MsgType::BaReply,
            Payload::MapAdamRequest(_) => MsgType::MapAdamRequest,
            Payload::MapAdamReply(_) => MsgType::MapAdamReply,
            Payload::MapDeformRequest(_) => MsgType::MapDeformRequest,
            Payload::MapDeformReply(_) => MsgType::MapDeformReply,
            Payload::GaussianMap(_) => MsgType::GaussianMap,
            Payload::PriorRequest(_) => MsgType::PriorRequest,
            Payload::PriorReply(_) => MsgType::PriorReply,
            Payload::LoopQuery(_) => MsgType::LoopQuery,
            Payload::LoopCandidates(_) => MsgType::LoopCandidates,
            Payload::PgbaRequest(_) => MsgType::PgbaRequest,
            Payload::PgbaReply(_) => MsgType::PgbaReply,
        }
    }

    /// Encodes the payload with postcard (deterministic: the same value gives the same bytes).
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        postcard::to_stdvec(self).map_err(CodecError::Encode)
    }

    /// Decodes a payload written by [`Payload::encode`] (every buffer is copied out of `bytes`).
    pub fn decode(bytes: &[u8]) -> Result<Payload, CodecError> {
        postcard::from_bytes(bytes).map_err(CodecError::Decode)
    }

    /// Decodes a payload written by [`Payload::encode`] from `source.bytes()` without copying its
    /// large byte buffers: every [`Blob`] of at least [`MIN_SHARED`] bytes (frame pixels,
    /// compressed images) becomes a view into `source`, which the payload keeps alive. Other
    /// fields (numbers, `Vec<f32>` depth maps, strings) are copied as by [`Payload::decode`].
    /// The decoded value equals the one [`Payload::decode`] gives.
    pub fn decode_shared(source: &Arc<dyn SharedBytes>) -> Result<Payload, CodecError> {
        blob::decode_with_source(source, || {
            postcard::from_bytes(source.bytes()).map_err(CodecError::Decode)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payload_roundtrip_and_type() {
        let p = Payload::Frame(Arc::new(Frame {
            image: ImageRgb8 {
                width: 2,
                height: 1,
                data: vec![1, 2, 3, 4, 5, 6].into(),
            },
            camera: Camera {
                width: 2,
                height: 1,
                fx: 1.0,
                fy: 1.0,
                cx: 0.5,
                cy: 0.0,
                distortion: vec![],
            },
        }));
        let bytes = p.encode().unwrap();
        assert_eq!(Payload::decode(&bytes).unwrap(), p);
        assert_eq!(p.msg_type(), MsgType::Frame);
        assert_eq!(bytes, p.encode().unwrap());
        assert!(Payload::decode(&bytes[..bytes.len() - 1]).is_err());
    }

    #[test]
    fn keyframe_roundtrip_and_type() {
        let k = Payload::Keyframe(Arc::new(Keyframe {
            pose: Pose::IDENTITY,
            inv_depth: ImageF32 {
                width: 2,
                height: 1,
                data: vec![0.5, 0.25].into(),
            },
            camera: Camera {
                width: 2,
                height: 1,
                fx: 60.0,
                fy: 60.0,
                cx: 1.0,
                cy: 0.5,
                distortion: vec![],
            },
            status: KeyframeStatus::Removed,
        }));
        assert_eq!(k.msg_type(), MsgType::Keyframe);
        assert_eq!(MsgType::Keyframe.name(), "Keyframe");
        assert!(MsgType::ALL.contains(&MsgType::Keyframe));
        assert_eq!(Payload::decode(&k.encode().unwrap()).unwrap(), k);
    }

    #[test]
    fn ba_messages_roundtrip_with_their_wire_tags() {
        let req = Payload::BaRequest(Arc::new(BaRequest {
            id: 3,
            h: 1,
            w: 2,
            intr: [4.0, 4.0, 1.0, 0.5],
            keyframes: vec![BaKeyframe {
                frame: 7,
                t_cw: [0.0, 0.1, 0.2],
                q_cw: [0.0, 0.0, 0.0, 1.0],
                fixed: true,
                disp: vec![0.5, 0.25].into(),
                eta: vec![1e-6, 2e-6].into(),
                prior: vec![0.4, 0.0].into(),
                align: vec![1.0, 1.0, 1.0, 1.0],
            }],
            edges: vec![(0, 0)],
            targets: vec![0.0, 0.0, 1.0, 0.0].into(),
            weights: vec![1.0; 4].into(),
            iters: 2,
            eps: 0.1,
            lambda: 1e-4,
            min_depth: 0.25,
            weight_scale: 0.001,
            min_disp: 0.001,
            huber: 0.0,
            prior: BaPrior {
                align: PriorAlign::Grid2x2,
                alpha: 0.01,
                in_ba: false,
                jdsa: true,
            },
        }));
        let rep = Payload::BaReply(Arc::new(BaReply {
            id: 3,
            keyframes: vec![BaKeyframeUpdate {
                t_cw: [0.0, 0.1, 0.2],
                q_cw: [0.0, 0.0, 0.0, 1.0],
                disp: vec![f32::NAN, 0.25].into(),
                align: vec![0.9, 1.1, 1.0, 1.0],
            }],
            cost_before: 2.0,
            cost_after: 1.0,
            failed_solves: 0,
        }));
        // Tags 10 and 11 (docs/wire-protocol.md), then the id.
        let (a, b) = (req.encode().unwrap(), rep.encode().unwrap());
        assert_eq!(&a[..2], &[10, 3]);
        assert_eq!(&b[..2], &[11, 3]);
        assert_eq!(Payload::decode(&a).unwrap(), req);
        assert_eq!(req.msg_type(), MsgType::BaRequest);
        assert_eq!(MsgType::BaReply.name(), "BaReply");
        // Non-finite values survive bit for bit (the frontend decides not to apply them).
        let Payload::BaReply(r) = Payload::decode(&b).unwrap() else {
            panic!("not a BaReply");
        };
        assert!(r.keyframes[0].disp[0].is_nan());
        assert_eq!(Payload::BaReply(r).encode().unwrap(), b);
    }

    #[test]
    fn prior_messages_roundtrip_with_their_wire_tags() {
        let req = Payload::PriorRequest(Arc::new(PriorRequest {
            frame: 12,
            image: ImageRgb8 {
                width: 1,
                height: 1,
                data: vec![1, 2, 3].into(),
            },
            camera: Camera {
                width: 1,
                height: 1,
                fx: 1.0,
                fy: 1.0,
                cx: 0.0,
                cy: 0.0,
                distortion: vec![],
            },
        }));
        let rep = Payload::PriorReply(Arc::new(PriorReply {
            frame: 12,
            kind: PriorKind::RelativeInverseDepth,
            depth: ImageF32 {
                width: 1,
                height: 1,
                data: vec![0.5].into(),
            },
            normals: vec![0.0, 0.0, -1.0].into(),
            confidence: F32s::new(),
        }));
        // Tags 17 and 18 (docs/wire-protocol.md), then the frame.
        let (a, b) = (req.encode().unwrap(), rep.encode().unwrap());
        assert_eq!(&a[..2], &[17, 12]);
        assert_eq!(&b[..3], &[18, 12, 2]);
        assert_eq!(Payload::decode(&a).unwrap(), req);
        assert_eq!(Payload::decode(&b).unwrap(), rep);
        assert_eq!(rep.msg_type(), MsgType::PriorReply);
        assert_eq!(MsgType::PriorRequest.name(), "PriorRequest");
    }

    #[test]
    fn loop_messages_roundtrip_with_their_wire_tags() {
        let q = Payload::LoopQuery(Arc::new(LoopQuery {
            id: 3,
            h: 1,
            w: 1,
            intr: [1.0, 1.0, 0.0, 0.0],
            keyframes: vec![LoopKeyframe {
                frame: 5,
                t_cw: [0.0; 3],
                q_cw: [0.0, 0.0, 0.0, 1.0],
                disp: vec![0.5].into(),
            }],
            query: 0,
            flush: false,
        }));
        let c = Payload::LoopCandidates(Arc::new(LoopCandidates {
            id: 3,
            pairs: vec![(1, 5)],
            found: 1,
        }));
        let r = Payload::PgbaRequest(Arc::new(PgbaRequest {
            id: 4,
            h: 1,
            w: 1,
            intr: [1.0, 1.0, 0.0, 0.0],
            keyframes: vec![],
            t0: 0,
            edges: vec![],
            targets: F32s::new(),
            weights: F32s::new(),
            rel: vec![],
            steps: 1,
            iters: 2,
            eps: 1e-3,
            lambda: 1e-5,
            weight_scale: 1e-3,
            pose_weight: 1e-3,
            min_disp: 1e-3,
            max_disp: 10.0,
        }));
        let a = Payload::PgbaReply(Arc::new(PgbaReply {
            id: 4,
            keyframes: vec![],
            cost_before: 1.0,
            cost_after: 0.5,
            rejected: Some("x".into()),
        }));
        // Tags 19-22 (docs/wire-protocol.md), then the id.
        for (p, tag, ty) in [
            (&q, 19u8, MsgType::LoopQuery),
            (&c, 20, MsgType::LoopCandidates),
            (&r, 21, MsgType::PgbaRequest),
            (&a, 22, MsgType::PgbaReply),
        ] {
            let b = p.encode().unwrap();
            assert_eq!(b[0], tag);
            assert_eq!(&Payload::decode(&b).unwrap(), p);
            assert_eq!(p.msg_type(), ty);
        }
    }
}
