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

use super::pose::{from_pose_wc, to_pose_wc};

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

    /// One summary line saying how each input frame is posed: at a keyframe, interpolated
    /// between two (with the longest run of interpolated frames), or holding the first / last
    /// keyframe's pose before / after them (with their frame ranges).
    fn coverage(&self) -> String {
        let (Some(&first), Some(&last)) = (
            self.st.keyframes.keys().next(),
            self.st.keyframes.keys().next_back(),
        ) else {
            return String::new();
        };
        let (mut at, mut between, mut run, mut longest) = (0usize, 0usize, 0usize, 0usize);
        let (mut before, mut after): (Vec<u64>, Vec<u64>) = (Vec::new(), Vec::new());
        for &f in self.st.frames.keys() {
            if self.st.keyframes.contains_key(&f) {
                at += 1;
                run = 0;
            } else if f < first {
                before.push(f);
            } else if f > last {
                after.push(f);
            } else {
                between += 1;
                run += 1;
                longest = longest.max(run);
            }
        }
        let span = |v: &[u64]| match (v.first(), v.last()) {
            (Some(a), Some(b)) if a == b => format!(" (frame {a})"),
            (Some(a), Some(b)) => format!(" (frames {a}-{b})"),
            _ => String::new(),
        };
        let mut text = format!(
            "tracking.filler: {} frames posed: {at} at keyframes, {between} interpolated between keyframes (at most {longest} in a row)",
            self.st.frames.len()
        );
        if !before.is_empty() {
            text += &format!(
                ", {} before the first keyframe hold its pose{}",
                before.len(),
                span(&before)
            );
        }
        if !after.is_empty() {
            text += &format!(
                ", {} after the last keyframe hold its pose{}",
                after.len(),
                span(&after)
            );
        }
        text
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
                let (t0, t1) = (from_pose_wc(&p0), from_pose_wc(&p1));
                Some(to_pose_wc(&t0.interpolate(&t1, a)))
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
        ctx.warn(self.coverage());
        for (frame, stamp_ns) in frames {
            if let Some(pose) = self.pose_at(frame, stamp_ns) {
                let stamp_s = stamp_ns as f64 * 1e-9;
                ctx.emit_at(
                    "poses",
                    frame,
                    stamp_ns,
                    Payload::Pose(PoseStamped { stamp_s, pose }),
                )?;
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

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use hislam_msgs::{Camera, ImageF32, Keyframe, Meta};

    use super::*;
    use crate::tracking::synthetic::{drive, frame_msg};

    fn kf(frame: u64, t: [f64; 3], yaw: f64, status: KeyframeStatus) -> Message {
        let pose = Pose {
            t,
            q: [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
        };
        Message {
            meta: Meta {
                seq: 0,
                frame,
                stamp_ns: frame as i64 * 33_000_000,
            },
            payload: Payload::Keyframe(Arc::new(Keyframe {
                pose,
                inv_depth: ImageF32 {
                    width: 1,
                    height: 1,
                    data: vec![0.5].into(),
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
                status,
            })),
        }
    }

    #[test]
    fn every_frame_gets_an_interpolated_pose() {
        let mut inputs: Vec<(&str, Message)> = (0..13).map(|k| ("frames", frame_msg(k))).collect();
        inputs.push(("keyframes", kf(0, [0.0; 3], 0.0, KeyframeStatus::Active)));
        inputs.push(("keyframes", kf(5, [9.0; 3], 0.0, KeyframeStatus::Active)));
        inputs.push((
            "keyframes",
            kf(10, [1.0, 0.0, 0.0], 0.4, KeyframeStatus::Active),
        ));
        inputs.push(("keyframes", kf(5, [9.0; 3], 0.0, KeyframeStatus::Removed)));
        // A later estimate supersedes the first one.
        inputs.push((
            "keyframes",
            kf(10, [2.0, 0.0, 0.0], 0.4, KeyframeStatus::Active),
        ));
        let mut f = Filler::default();
        let run = drive(&mut f, OUTPUTS, &inputs, true).unwrap();
        assert_eq!(run.emitted.len(), 13);
        let poses: Vec<(u64, Pose)> = run
            .emitted
            .iter()
            .map(|e| match &e.payload {
                Payload::Pose(p) => (e.frame, p.pose),
                _ => unreachable!(),
            })
            .collect();
        assert_eq!(
            poses.iter().map(|p| p.0).collect::<Vec<_>>(),
            (0..13).collect::<Vec<_>>()
        );
        // Halfway between keyframes 0 and 10: rotation half of 0.4 rad about z.
        let q = poses[5].1.q;
        assert!((2.0 * q[2].atan2(q[3]) - 0.2).abs() < 1e-9, "{q:?}");
        // Removed keyframe 5 is not an anchor: the camera centre is not near (9, 9, 9).
        assert!(poses[5].1.t[1].abs() < 1.0, "{:?}", poses[5].1.t);
        // After the last keyframe the pose is held.
        assert_eq!(poses[12].1, poses[10].1);
        assert!((poses[10].1.t[0] - 2.0).abs() < 1e-12);
        assert_eq!(
            run.warnings,
            [
                "tracking.filler: 13 frames posed: 2 at keyframes, 9 interpolated between keyframes (at most 9 in a row), 2 after the last keyframe hold its pose (frames 11-12)"
            ]
        );
    }

    #[test]
    fn snapshot_restore_and_errors() {
        let mut f = Filler::default();
        drive(
            &mut f,
            OUTPUTS,
            &[("frames", frame_msg(0)), ("frames", frame_msg(1))],
            false,
        )
        .unwrap();
        let mut g = Filler::default();
        g.restore(&f.snapshot().unwrap()).unwrap();
        assert_eq!(g.st, f.st);
        let run = drive(&mut g, OUTPUTS, &[], true).unwrap();
        assert!(run.emitted.is_empty() && run.warnings.len() == 1);
        let mut bad = kf(0, [f64::NAN, 0.0, 0.0], 0.0, KeyframeStatus::Active);
        bad.meta.frame = 3;
        assert!(drive(&mut g, OUTPUTS, &[("keyframes", bad)], false).is_err());
        assert!(
            drive(
                &mut g,
                OUTPUTS,
                &[("frames", kf(0, [0.0; 3], 0.0, KeyframeStatus::Active))],
                false
            )
            .is_err()
        );
    }
}
