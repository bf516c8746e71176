//! `sink.keyframes`: writes the final keyframe set of a run (diagnostics and robustness tests).
//!
//! Input `keyframes: Keyframe` (the frontend's keyframe stream: estimates re-emitted as they
//! change, `status = Removed` withdraws one). At `stop` it writes `path` (default
//! `keyframes.txt`, relative to the run's output directory): a header comment with the number of
//! messages, of `Removed` messages and of non-finite inverse-depth values seen in *any* message,
//! then one line per keyframe still active at the end, in frame order:
//! `frame stamp_s tx ty tz qx qy qz qw min_d max_d mean_d` (pose `T_wc`, translation in the run's
//! scale; `d` the coarse inverse depth, over its finite values).

use std::collections::BTreeMap;
use std::path::PathBuf;

use hislam_msgs::{KeyframeStatus, Message, MsgType, Payload, Pose};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use serde::{Deserialize, Serialize};

use crate::sinks::{format_stamp, write_atomic};

/// Parameters of `sink.keyframes`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct KeyframeSinkParams {
    /// Output file, relative to the run's output directory.
    #[serde(default = "default_path")]
    pub path: PathBuf,
}

fn default_path() -> PathBuf {
    PathBuf::from("keyframes.txt")
}

const INPUTS: &[PortSpec] = &[PortSpec::required("keyframes", MsgType::Keyframe)];

/// The `sink.keyframes` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "sink.keyframes",
    doc: "Writes the final keyframes (pose, inverse-depth range) and counts of non-finite depths",
    inputs: INPUTS,
    outputs: &[],
    params_schema: || schemars::schema_for!(KeyframeSinkParams),
    build: |table, ctx| Ok(Box::new(KeyframeSink::from_params(table, ctx)?)),
};

#[derive(Debug, Default, Serialize, Deserialize)]
struct State {
    /// Frame index -> (stamp ns, pose `T_wc`, [min, max, mean] of the finite inverse depths).
    active: BTreeMap<u64, (i64, Pose, [f64; 3])>,
    messages: u64,
    removed: u64,
    nonfinite: u64,
}

/// The `sink.keyframes` actor.
#[derive(Debug)]
pub struct KeyframeSink {
    path: PathBuf,
    st: State,
}

impl KeyframeSink {
    pub fn from_params(table: &toml::Table, ctx: &BuildCtx) -> Result<KeyframeSink, ParamError> {
        let p: KeyframeSinkParams = parse_params(table)?;
        let path = if p.path.is_absolute() {
            p.path
        } else {
            ctx.out_dir
                .clone()
                .unwrap_or_else(|| PathBuf::from("."))
                .join(p.path)
        };
        Ok(KeyframeSink {
            path,
            st: State::default(),
        })
    }
}

impl Actor for KeyframeSink {
    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::Keyframe(k) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("unexpected {} message", msg.payload.msg_type()),
            ));
        };
        self.st.messages += 1;
        let (mut lo, mut hi, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0usize);
        for &d in &k.inv_depth.data {
            if d.is_finite() {
                lo = lo.min(d as f64);
                hi = hi.max(d as f64);
                sum += d as f64;
                n += 1;
            } else {
                self.st.nonfinite += 1;
            }
        }
        match k.status {
            KeyframeStatus::Active => {
                let mean = if n > 0 { sum / n as f64 } else { f64::NAN };
                self.st
                    .active
                    .insert(msg.meta.frame, (msg.meta.stamp_ns, k.pose, [lo, hi, mean]));
            }
            KeyframeStatus::Removed => {
                self.st.removed += 1;
                self.st.active.remove(&msg.meta.frame);
            }
        }
        Ok(())
    }

    fn stop(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        let mut s = format!(
            "# messages {} removed {} nonfinite_depths {}\n# frame stamp_s tx ty tz qx qy qz qw min_d max_d mean_d\n",
            self.st.messages, self.st.removed, self.st.nonfinite
        );
        for (f, (stamp, p, d)) in &self.st.active {
            s.push_str(&format!(
                "{f} {} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.6} {:.6} {:.6}\n",
                format_stamp(*stamp),
                p.t[0],
                p.t[1],
                p.t[2],
                p.q[0],
                p.q[1],
                p.q[2],
                p.q[3],
                d[0],
                d[1],
                d[2]
            ));
        }
        write_atomic(&self.path, &s)
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}
