//! Actors in other OS processes, connected over iceoryx2 shared memory.
//!
//! [`IceoryxHost`] implements [`crate::RemoteHost`]: for every actor placed with
//! `process = "NAME"` it starts (once per name) a child process `<host_exe> actor-host --process
//! NAME --service PREFIX --parent PID`, which calls [`host_main`] with its own registry, builds
//! the real actor there and serves its calls. The returned proxy forwards every call and returns
//! exactly the messages and warnings the real actor produced, so executors treat it like a local
//! actor. The protocol is specified in `docs/wire-protocol.md` (module [`wire`]).

mod arena;
mod chan;
mod host;
mod proxy;
pub mod wire;

pub use host::{HostArgs, host_main};
pub use proxy::{ARENA_OFF_ENV, IceoryxHost};

/// Sets how long this process's transport spins (yielding the core) waiting for a sample before
/// it blocks on the wake-up event; default 20 us, or `HISLAM_IPC_SPIN_US` (microseconds) from the
/// environment. Hosts started by an [`IceoryxHost`] afterwards get the same setting. Zero: block
/// at once (pure event wait).
pub fn set_spin(spin: std::time::Duration) {
    chan::set_spin(spin);
}

/// This process's current spin time (see [`set_spin`]).
pub fn spin() -> std::time::Duration {
    chan::spin()
}

/// Errors of the cross-process transport.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// iceoryx2 refused an operation (node, service, port, loan, send, receive).
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    /// The host executable could not be started.
    #[error("cannot start actor host `{}`: {source}", exe.display())]
    Spawn {
        exe: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The hosting process exited or was killed.
    #[error("actor `{actor}`: its host process `{process}` died ({status})")]
    Died {
        actor: String,
        process: String,
        /// E.g. "killed by signal 9 (SIGKILL)" or "exited with status 3".
        status: String,
    },
    /// No complete reply within the configured time.
    #[error("actor `{actor}` (process `{process}`): no reply within {after:?}")]
    Timeout {
        actor: String,
        process: String,
        after: std::time::Duration,
    },
    /// The remote actor returned an error.
    #[error("{message} (actor `{actor}` in process `{process}`)")]
    Remote {
        actor: String,
        process: String,
        message: String,
    },
    /// A peer broke the protocol (bad magic or version, unexpected reply).
    #[error("wire protocol: {0}")]
    Protocol(String),
    /// A payload could not be encoded or decoded.
    #[error("postcard: {0}")]
    Codec(postcard::Error),
    /// Bad `actor-host` command-line arguments.
    #[error("actor-host arguments: {0}")]
    Args(String),
    /// The host's parent process (the graph runner) is gone.
    #[error("the parent process is gone")]
    ParentGone,
    /// The shared-memory blob arena could not be created or mapped.
    #[error("blob arena: {0}")]
    Arena(String),
    /// An internal lock was poisoned by a panic in another thread.
    #[error("internal lock poisoned")]
    Poisoned,
}

impl From<IpcError> for crate::ActorError {
    fn from(e: IpcError) -> crate::ActorError {
        crate::ActorError::Failed(e.to_string())
    }
}
