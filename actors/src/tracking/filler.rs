//! `tracking.filler`: a pose for every input frame (spec §11.4).
//!
//! This first version interpolates on SE(3) between the bracketing keyframes' latest estimates
//! (`T_t = Exp(a · Log(T_1 T_0⁻¹)) · T_0` on world-to-camera poses, `a` from the time stamps);
//! frames before the first (after the last) keyframe get its pose. The reference's motion-only BA
//! refinement of each frame against its two keyframes (6 operator calls) is not done yet.
//! Everything is emitted at `stop()`, in input-frame order, once all keyframe estimates are final.

use std::collections::BTreeMap;

use hislam_msgs::{KeyframeStatus, Message, MsgType, Payload, Pose, PoseStamped};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::se3::Se3;

/// Params of `tracking.filler` (none yet).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FillerParams {}

pub const INPUTS: &[PortSpec] = &[
    PortSpec::required("frames", MsgType::Frame),
    PortSpec::required("keyframes", MsgType::Keyframe),
];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::required("poses", MsgType::Pose)];

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct FillerState {
    /// Input frame index -> stamp (ns).
    frames: BTreeMap<u64, i64>,
    /// Keyframe frame index -> (stamp ns, latest `T_wc`).
    keyframes: BTreeMap<u64, (i64, Pose)>,
}

/// The filler actor.
#[derive(Debug, Default)]
pub struct Filler {
    st: FillerState,
}

impl Filler {
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let _p: FillerParams = parse_params(table)?;
        Ok(Box::new(Filler::default()))
    }

    /// The pose (`T_wc`) of a frame at `stamp_ns` from the keyframes, `None` without keyframes.
    fn pose_at(&self, frame: u64, stamp_ns: i64) -> Option<Pose> {
        let before = self.st.keyframes.range(..=frame).next_back();
        let after = self.st.keyframes.range(frame..).next();
        match (before, after) {
            (Some((_, &(_, p))), None) | (None, Some((_, &(_, p)))) => Some(p),
            (Some((&f0, &(s0, p0))), Some((&f1, &(s1, p1)))) => {
                if f0 == f1 {
                    return Some(p0);
                }
                let span = (s1 - s0) as f64;
                let a = if span > 0.0 {
                    ((stamp_ns - s0) as f64 / span).clamp(0.0, 1.0)
                } else {
                    (frame - f0) as f64 / (f1 - f0) as f64
                };
                let (t0, t1) = (Se3::from_pose_wc(&p0), Se3::from_pose_wc(&p1));
                Some(t0.interpolate(&t1, a).to_pose_wc())
            }
            (None, None) => None,
        }
    }
}

impl Actor for Filler {
    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        match (port, &msg.payload) {
            ("frames", Payload::Frame(_)) => {
                self.st.frames.insert(msg.meta.frame, msg.meta.stamp_ns);
            }
            ("keyframes", Payload::Keyframe(k)) => {
                let ok = k.pose.t.iter().chain(&k.pose.q).all(|v| v.is_finite());
                if !ok {
                    return Err(ActorError::input(
                        port,
                        format!("frame {}: non-finite keyframe pose", msg.meta.frame),
                    ));
                }
                match k.status {
                    KeyframeStatus::Active => {
                        self.st
                            .keyframes
                            .insert(msg.meta.frame, (msg.meta.stamp_ns, k.pose));
                    }
                    KeyframeStatus::Removed => {
                        self.st.keyframes.remove(&msg.meta.frame);
                    }
                }
            }
            (p, other) => {
                return Err(ActorError::input(
                    p,
                    format!("unexpected {} message", other.msg_type()),
                ));
            }
        }
        Ok(())
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.st.keyframes.is_empty() {
            if !self.st.frames.is_empty() {
                ctx.warn(format!(
                    "tracking.filler: no keyframe estimates, no poses for {} frames",
                    self.st.frames.len()
                ));
            }
            return Ok(());
        }
        let frames: Vec<(u64, i64)> = self.st.frames.iter().map(|(&f, &s)| (f, s)).collect();
        for (frame, stamp_ns) in frames {
            if let Some(pose) = self.pose_at(frame, stamp_ns) {
                let stamp_s = stamp_ns as f64 * 1e-9;
                ctx.emit_at("poses", frame, stamp_ns, Payload::Pose(PoseStamped { stamp_s, pose }))?;
            }
        }
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}
