//! Depth-prior actors (spec §4; docs/priors.md): each answers the frontend's [`PriorRequest`]s
//! (one per keyframe) with a [`PriorReply`]: a depth or inverse-depth map of stated kind, at any
//! resolution, optionally with normals and a confidence. The frontend aligns the prior to its
//! map (JDSA, spec §7, or a fixed metric scale: the RGB-D mode) inside its BA calls.
//!
//! - `prior.sensor_depth`: the dataset's depth images (after preprocessing: `pre.depth`) as a
//!   metric prior, or, with `distort`, turned into a stand-in with the errors of a monocular
//!   prior (relative scale, a smooth scale field, noise, holes) for tests and benchmarks of JDSA.
//! - `prior.files`: depth maps from a folder (float32 `.npy`, 16-bit PNG with a stated scale)
//!   named by frame index: priors computed offline by any network.
//! - `prior.external`: a prior served by a program in another process (another language), e.g.
//!   `examples/prior_external.py` wrapping a numpy function; this binary declares its ports only.
//! - `prior.depth_anything_v2` (cargo feature `depth-anything`): Depth Anything V2 in Rust
//!   (kernels/depth_anything on candle, CPU) from the user's weights file.
//!
//! Any other implementation (another process, another language) only needs the contract in
//! docs/priors.md and docs/wire-protocol.md.

use hislam_msgs::{F32s, ImageF32, PriorKind, PriorReply};
use hislam_runtime::{ActorFactory, Registry};

// Depth Anything V2 on candle (cargo feature `depth-anything`).
#[cfg(feature = "depth-anything")]
pub mod depth_anything;
pub mod external;
pub mod files;
pub mod sensor_depth;

/// How to get `prior.depth_anything_v2` in a build without it.
pub const DEPTH_ANYTHING_FEATURE: &str = "it needs the cargo feature `depth-anything` (e.g. \
    `cargo run --release --features depth-anything --bin hislam`; docs/priors.md)";

/// Registers the prior actor types.
pub fn register(r: &mut Registry) {
    r.register(ActorFactory {
        type_name: "prior.sensor_depth",
        doc: "sensor depth (pre.depth) as a metric depth prior (RGB-D mode); `distort` makes it a stand-in for a monocular prior",
        inputs: sensor_depth::INPUTS,
        outputs: sensor_depth::OUTPUTS,
        params_schema: || schemars::schema_for!(sensor_depth::SensorDepthParams),
        build: sensor_depth::SensorDepth::build,
    });
    r.register(ActorFactory {
        type_name: "prior.files",
        doc: "depth priors from a folder (float32 .npy or 16-bit PNG), one file per keyframe named by frame index",
        inputs: files::INPUTS,
        outputs: files::OUTPUTS,
        params_schema: || schemars::schema_for!(files::FilesParams),
        build: files::PriorFiles::build,
    });
    r.register(ActorFactory {
        type_name: "prior.external",
        doc: "a depth prior served by another program (`process` + `host`, e.g. examples/prior_external.py); params go to that program",
        inputs: external::INPUTS,
        outputs: external::OUTPUTS,
        params_schema: external::params_schema,
        build: external::build,
    });
    #[cfg(feature = "depth-anything")]
    r.register(ActorFactory {
        type_name: depth_anything::TYPE,
        doc: "Depth Anything V2 (candle, CPU) from a weights file: relative inverse depth per keyframe",
        inputs: depth_anything::INPUTS,
        outputs: depth_anything::OUTPUTS,
        params_schema: || schemars::schema_for!(depth_anything::DepthAnythingParams),
        build: depth_anything::DepthAnything::build,
    });
    #[cfg(not(feature = "depth-anything"))]
    r.register_unavailable("prior.depth_anything_v2", DEPTH_ANYTHING_FEATURE);
}

/// A reply saying that there is no prior for `frame` (the keyframe proceeds without one).
pub fn no_prior(frame: u64) -> PriorReply {
    PriorReply {
        frame,
        kind: PriorKind::MetricDepth,
        depth: ImageF32 {
            width: 0,
            height: 0,
            data: F32s::new(),
        },
        normals: F32s::new(),
        confidence: F32s::new(),
    }
}

/// Parses a prior kind name of the params (`metric_depth`, `relative_depth`,
/// `relative_inverse_depth`).
pub fn parse_kind(s: &str) -> Option<PriorKind> {
    match s {
        "metric_depth" => Some(PriorKind::MetricDepth),
        "relative_depth" => Some(PriorKind::RelativeDepth),
        "relative_inverse_depth" => Some(PriorKind::RelativeInverseDepth),
        _ => None,
    }
}
