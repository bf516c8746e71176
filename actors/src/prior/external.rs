//! `prior.external`: a depth prior served by a program in another process (any language), over
//! the wire protocol (docs/wire-protocol.md, "A prior actor in Python").
//!
//! This binary only declares the type: its ports (`requests`: [`PriorRequest`], `replies`:
//! [`PriorReply`], one reply per request) and an open params table that is handed to the
//! external program unchanged, which checks it. The actor itself lives in that program, so the
//! graph places it with `process = "NAME"` and `host = "PROGRAM"` (a path relative to the graph
//! file); `examples/prior_external.py` is such a program (numpy and iceoryx2's Python bindings
//! only) and `examples/prior_external.toml` a graph using it. Built in this process it refuses,
//! naming what is missing.
//!
//! [`PriorRequest`]: hislam_msgs::PriorRequest
//! [`PriorReply`]: hislam_msgs::PriorReply

use hislam_runtime::{Actor, BuildCtx, ParamError};

pub use super::files::{INPUTS, OUTPUTS};

/// The params schema: any table (the external program defines and checks its params).
pub fn params_schema() -> schemars::Schema {
    schemars::json_schema!({
        "type": "object",
        "description": "Params of the external program (passed to it as TOML text; it checks them)."
    })
}

/// Refuses to build in this process: the actor is implemented by the external `host` program.
pub fn build(_table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
    Err(ParamError::new(
        None,
        "prior.external runs in another program: place it with `process = \"NAME\"` and \
         `host = \"PROGRAM\"` (e.g. examples/prior_external.py; docs/wire-protocol.md)",
    ))
}
