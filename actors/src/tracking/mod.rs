//! The tracking front end (spec §3.2, §6, §11.4): `tracking.motion_filter` (keyframe selection),
//! `tracking.frontend` (keyframe buffer, factor graph, dense BA through a trait),
//! `tracking.flow` (the flow operator as its own actor, answering the frontend's requests),
//! `tracking.ba` (dense BA as its own actor, likewise) and `tracking.filler` (a pose for every
//! input frame).
//!
//! The numerics are kernels': SE(3) is `hislam_geom`'s ([`pose`] converts it to and from the
//! message layouts), the BA solvers are `kernels/ba`'s and the flow operator is `kernels/flow`'s.
//! Solver and operator sit behind small traits here ([`operator::Correspondence`],
//! [`ba::BundleAdjuster`]) with thin adapters, so alternatives and test oracles plug in.

// Numeric loops index several arrays in lockstep; iterator chains would obscure them.
#![allow(clippy::needless_range_loop)]

pub mod ba;
pub mod ba_actor;
pub mod bootstrap;
pub mod classical;
pub mod filler;
pub mod flow;
pub mod frontend;
pub mod graph;
pub mod kernel_ba;
pub mod loop_detect;
pub mod loop_pgba;
pub mod motion_filter;
pub mod operator;
pub mod pose;
pub mod predict;
pub mod prior;
#[cfg(test)]
mod prior_tests;
pub mod quality;
pub mod robust;
#[cfg(test)]
pub(crate) mod synthetic;

use hislam_runtime::{ActorFactory, ParamError, Registry};

/// Builds the flow operator named by the `flow` param of `tracking.frontend`.
pub fn make_operator(name: &str) -> Result<Box<dyn operator::Correspondence>, ParamError> {
    match name {
        "classical" => Ok(Box::new(classical::ClassicalFlow::default())),
        other => Err(ParamError::new(
            Some("flow"),
            format!("unknown flow operator `{other}` (known: classical)"),
        )),
    }
}

/// Builds the BA solver named by the `ba` param of `tracking.frontend`.
pub fn make_ba(name: &str) -> Result<Box<dyn ba::BundleAdjuster>, ParamError> {
    match name {
        "kernel" => Ok(Box::new(kernel_ba::KernelBa)),
        "reference" => Ok(Box::new(ba::SchurBa::default())),
        other => Err(ParamError::new(
            Some("ba"),
            format!("unknown BA solver `{other}` (known: kernel, reference)"),
        )),
    }
}

/// Registers the tracking actor types.
pub fn register(r: &mut Registry) {
    r.register(ActorFactory {
        type_name: "tracking.motion_filter",
        doc: "keyframe selection by mean coarse flow against the last keyframe (spec 3.2)",
        inputs: motion_filter::INPUTS,
        outputs: motion_filter::OUTPUTS,
        params_schema: || schemars::schema_for!(motion_filter::MotionFilterParams),
        build: motion_filter::MotionFilter::build,
    });
    r.register(ActorFactory {
        type_name: "tracking.frontend",
        doc: "keyframe buffer and factor graph; requests flow and dense BA: keyframe poses and coarse inverse depths (spec 6)",
        inputs: frontend::INPUTS,
        outputs: frontend::OUTPUTS,
        params_schema: || schemars::schema_for!(frontend::FrontendParams),
        build: frontend::Frontend::build,
    });
    r.register(ActorFactory {
        type_name: "tracking.flow",
        doc: "flow operator (spec 5.5): revised targets, weights and depth damping for the frontend's edges of its shard",
        inputs: flow::INPUTS,
        outputs: flow::OUTPUTS,
        params_schema: || schemars::schema_for!(flow::FlowActorParams),
        build: flow::FlowActor::build,
    });
    r.register(ActorFactory {
        type_name: "tracking.ba",
        doc: "dense BA (spec 6.4-6.7): updated poses and inverse depths for the frontend's local problem",
        inputs: ba_actor::INPUTS,
        outputs: ba_actor::OUTPUTS,
        params_schema: || schemars::schema_for!(ba_actor::BaActorParams),
        build: ba_actor::BaActor::build,
    });
    r.register(ActorFactory {
        type_name: "loop.detect",
        doc: "loop-closure candidates (spec 8): frame distance, orientation and age checks against older keyframes, batched into loop jobs",
        inputs: loop_detect::INPUTS,
        outputs: loop_detect::OUTPUTS,
        params_schema: || schemars::schema_for!(loop_detect::LoopDetectActorParams),
        build: loop_detect::LoopDetect::build,
    });
    r.register(ActorFactory {
        type_name: "loop.pgba",
        doc: "Sim(3) pose-graph BA (spec 9.2): optimised Sim(3) poses and inverse depths, or a rejection with the reason",
        inputs: loop_pgba::INPUTS,
        outputs: loop_pgba::OUTPUTS,
        params_schema: || schemars::schema_for!(loop_pgba::LoopPgbaParams),
        build: loop_pgba::LoopPgba::build,
    });
    r.register(ActorFactory {
        type_name: "tracking.filler",
        doc: "a pose for every input frame from the keyframe estimates (spec 11.4)",
        inputs: filler::INPUTS,
        outputs: filler::OUTPUTS,
        params_schema: || schemars::schema_for!(filler::FillerParams),
        build: filler::Filler::build,
    });
}
