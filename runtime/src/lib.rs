//! hislam's dataflow runtime.
//!
//! The runtime is the only part of hislam that knows about threads, processes, channels
//! (crossbeam, iceoryx2) and recordings (MCAP). Actors implement [`Actor`] and are registered in a
//! [`Registry`]; the runtime builds them from `graph.toml` ([`graph`]), wires them and runs them
//! ([`exec`]), records runs ([`record`]) and replays or verifies them ([`replay`]); an actor that
//! splits one call's work across cores gets its worker threads from [`workers`].

pub mod actor;
pub mod exec;
pub mod graph;
pub mod ipc;
pub mod record;
pub mod replay;
pub mod rng;
pub mod schema;
pub mod summary;
pub mod workers;

pub use actor::{
    Actor, ActorError, ActorFactory, BuildCtx, BuildFn, Ctx, Emitted, LiveTimings, ParamError,
    PortSpec, Registry, RemoteHost, RemoteSpawn, parse_params, restore_stateless,
};
pub use hislam_msgs as msgs;
pub use rng::actor_rng;
