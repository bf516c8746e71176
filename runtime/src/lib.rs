//! hislam's dataflow runtime.
//!
//! The runtime is the only part of hislam that knows about threads, processes, channels
//! (crossbeam, iceoryx2) and recordings (MCAP). Actors implement [`Actor`] and are registered in a
//! [`Registry`]; the runtime builds them from `graph.toml`, wires them and runs them.

pub mod actor;
pub mod ipc;
pub mod rng;

pub use actor::{
    Actor, ActorError, ActorFactory, BuildCtx, BuildFn, Ctx, Emitted, ParamError, PortSpec,
    Registry, RemoteHost, RemoteSpawn, parse_params,
};
pub use hislam_msgs as msgs;
pub use rng::actor_rng;
