//! `loop.detect`: loop-closure candidates (spec 8). Answers each [`LoopQuery`] of the tracking
//! frontend with exactly one [`LoopCandidates`], so the frontend applies loop results at a
//! message-determined point (it waits for the answer before its next keyframe) and the run stays
//! deterministic.
//!
//! Per query, with `kx = query − lag` (a keyframe that has left the newest positions):
//! 1. nothing if `kx < min_query`, `kx` was already processed, or `kx` is skipped after a job;
//! 2. candidates `i ≤ kx − min_age` (the temporal criterion) with bidirectional frame distance
//!    `D(i, kx) < max_distance` (coarse px, spec 6.2, current poses and depths) and geodesic
//!    relative rotation angle `‖Log(R_kx R_iᵀ)‖ < max_angle_deg` (the spec's [REC] in place of
//!    the reference's Euler-angle norm), at most `max_candidates`, the oldest
//!    ([`hislam_ba::loop_candidates`]);
//! 3. the pairs `(i, kx)` join the pending list; a job (all pending pairs) is released when the
//!    list holds more than `max_pending` pairs, or when it is non-empty and
//!    `kx − (first pending kx) > batch_gap`, or on a `flush` query; after a job the next
//!    `skip_after_job` keyframes are skipped.
//!
//! Defaults are the reference's rules in this frontend's keyframe counts: it keeps about 2.5×
//! fewer keyframes than DROID-SLAM (TUM fr1/rpy: about 88 keyframes in 723 frames), so the
//! reference's 55 / 60 / 4 / 3 / 2 keyframes become 20 / 24 / 2 / 2 / 1 here; the distance
//! threshold (22 coarse px), angle (120°), 10 candidates and 24 pending pairs are the
//! reference's.

use std::collections::BTreeSet;
use std::sync::Arc;

use hislam_ba::{Intrinsics, LoopDetectParams, loop_candidates};
use hislam_msgs::{LoopCandidates, LoopQuery, Message, MsgType, Payload};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::pose;

/// Params of `loop.detect` (keyframe counts of this frontend, see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct LoopDetectActorParams {
    /// The tested keyframe is `lag` keyframes behind the query's newest (reference: 4).
    pub lag: u32,
    /// No detection before this keyframe index (reference: 60).
    pub min_query: u32,
    /// Candidates are at least this many keyframes older than the tested one (reference: 55
    /// behind the newest, about 51 behind the tested one).
    pub min_age: u32,
    /// Bidirectional frame distance threshold, coarse pixels (reference `pgba_thresh`: 22).
    pub max_distance: f64,
    /// Largest relative rotation angle, degrees (reference: 120, as an Euler-angle norm).
    pub max_angle_deg: f64,
    /// At most this many candidates per tested keyframe, the oldest (reference: 10).
    pub max_candidates: u32,
    /// A job is released when more than this many pairs are pending (reference: 24).
    pub max_pending: u32,
    /// ... or when the tested keyframe is more than this many past the first pending one
    /// (reference: 3).
    pub batch_gap: u32,
    /// Keyframes skipped after a job (reference: 2).
    pub skip_after_job: u32,
}

impl Default for LoopDetectActorParams {
    fn default() -> Self {
        LoopDetectActorParams {
            lag: 2,
            min_query: 24,
            min_age: 20,
            max_distance: 22.0,
            max_angle_deg: 120.0,
            max_candidates: 10,
            max_pending: 24,
            batch_gap: 2,
            skip_after_job: 1,
        }
    }
}

/// Inputs and outputs of `loop.detect`.
pub const INPUTS: &[PortSpec] = &[PortSpec::required("queries", MsgType::LoopQuery)];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::optional("candidates", MsgType::LoopCandidates)];

/// The detector's state between queries (snapshotted for `replay --from-frame`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DetectState {
    /// Pending pairs `(old, new)` by frame index, in detection order.
    pub pending: Vec<(u64, u64)>,
    /// Keyframe index (in the query's list) of the first pending pair's tested keyframe.
    pub first_kx: Option<u32>,
    /// Tested keyframes (frame indices) already processed.
    pub processed: BTreeSet<u64>,
    /// Keyframes still to skip after the last job.
    pub skip: u32,
}

/// The `loop.detect` actor.
pub struct LoopDetect {
    p: LoopDetectActorParams,
    st: DetectState,
}

impl LoopDetect {
    /// A detector with `p`.
    pub fn new(p: LoopDetectActorParams) -> Self {
        LoopDetect {
            p,
            st: DetectState::default(),
        }
    }

    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: LoopDetectActorParams = parse_params(table)?;
        if !(p.max_distance > 0.0 && p.max_angle_deg > 0.0) {
            return Err(ParamError::new(
                Some("max_distance"),
                "max_distance and max_angle_deg must be positive",
            ));
        }
        Ok(Box::new(LoopDetect::new(p)))
    }

    /// Answers one query (updates the pending list; see the module doc).
    pub fn answer(&mut self, q: &LoopQuery) -> Result<LoopCandidates, String> {
        let (h, w) = (q.h as usize, q.w as usize);
        let n = q.keyframes.len();
        if let Some(k) = q.keyframes.iter().find(|k| k.disp.len() != h * w) {
            return Err(format!(
                "keyframe of frame {}: {} inverse depths, the {w}x{h} grid has {}",
                k.frame,
                k.disp.len(),
                h * w
            ));
        }
        if n > 0 && q.query as usize >= n {
            return Err(format!("query index {} is not below {n}", q.query));
        }
        let mut found = 0u32;
        let kx = q.query.checked_sub(self.p.lag);
        if let Some(kx) = kx.filter(|&kx| kx >= self.p.min_query && n > 0) {
            let frame = q.keyframes[kx as usize].frame;
            if self.st.skip > 0 {
                self.st.skip -= 1;
                self.st.processed.insert(frame);
            } else if self.st.processed.insert(frame) {
                let poses: Vec<_> = q
                    .keyframes
                    .iter()
                    .map(|k| pose::from_parts(k.t_cw, k.q_cw))
                    .collect();
                let disps: Vec<Vec<f32>> = q.keyframes.iter().map(|k| k.disp.to_vec()).collect();
                let k = Intrinsics {
                    fx: q.intr[0],
                    fy: q.intr[1],
                    cx: q.intr[2],
                    cy: q.intr[3],
                };
                let dp = LoopDetectParams {
                    min_age: self.p.min_age as usize,
                    max_distance: self.p.max_distance,
                    max_angle_deg: self.p.max_angle_deg,
                    max_candidates: self.p.max_candidates as usize,
                };
                let c = loop_candidates(&poses, &disps, &k, h, w, kx as usize, &dp);
                found = c.len() as u32;
                if !c.is_empty() && self.st.pending.is_empty() {
                    self.st.first_kx = Some(kx);
                }
                self.st
                    .pending
                    .extend(c.iter().map(|&i| (q.keyframes[i].frame, frame)));
            }
        }
        let gap = match (kx, self.st.first_kx) {
            (Some(kx), Some(f)) => kx.saturating_sub(f) > self.p.batch_gap,
            _ => false,
        };
        let release = !self.st.pending.is_empty()
            && (self.st.pending.len() > self.p.max_pending as usize || gap || q.flush);
        let pairs = if release {
            self.st.first_kx = None;
            self.st.skip = self.p.skip_after_job;
            std::mem::take(&mut self.st.pending)
        } else {
            Vec::new()
        };
        Ok(LoopCandidates {
            id: q.id,
            pairs,
            found,
        })
    }
}

impl Actor for LoopDetect {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::LoopQuery(q) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected LoopQuery, got {}", msg.payload.msg_type()),
            ));
        };
        let a = self
            .answer(q)
            .map_err(|e| ActorError::input(port, format!("query {}: {e}", q.id)))?;
        ctx.emit(
            "candidates",
            &msg.meta,
            Payload::LoopCandidates(Arc::new(a)),
        )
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
    use super::*;
    use hislam_geom::{Se3, Vec3};
    use hislam_msgs::LoopKeyframe;
    use nalgebra::UnitQuaternion;

    /// `n` keyframes walking away along x and back: keyframe `n − 1` is back at keyframe 0.
    fn query(id: u64, n: usize, flush: bool) -> LoopQuery {
        let (h, w) = (12usize, 16usize);
        let keyframes = (0..n)
            .map(|k| {
                let half = 20usize;
                let x = if k < half { k } else { 2 * half - k - 1 } as f64 * 0.1;
                let (t_cw, q_cw) = pose::parts(&Se3::new(
                    UnitQuaternion::identity(),
                    Vec3::new(-x, 0.0, 0.0),
                ));
                LoopKeyframe {
                    frame: 10 * k as u64,
                    t_cw,
                    q_cw,
                    disp: vec![0.25; h * w].into(),
                }
            })
            .collect();
        LoopQuery {
            id,
            h: h as u32,
            w: w as u32,
            intr: [20.0, 20.0, 7.5, 5.5],
            keyframes,
            query: n as u32 - 1,
            flush,
        }
    }

    #[test]
    fn detects_batches_and_skips() {
        let mut d = LoopDetect::new(LoopDetectActorParams {
            max_distance: 1.5,
            ..Default::default()
        });
        let mut jobs = Vec::new();
        let mut found = Vec::new();
        for n in 1..=40 {
            let a = d.answer(&query(n as u64, n, n == 40)).expect("valid");
            assert_eq!(a.id, n as u64);
            found.push(a.found);
            if !a.pairs.is_empty() {
                jobs.push((n, a.pairs));
            }
        }
        // Queries up to 26 test nothing (kx = n − 1 − lag < min_query); late keyframes walk back
        // towards the start and find the oldest ones.
        assert!(found[..26].iter().all(|&f| f == 0), "{found:?}");
        assert!(!jobs.is_empty(), "{found:?}");
        for (_, pairs) in &jobs {
            for &(old, new) in pairs {
                assert!(new >= old + 10 * 20, "{old} {new}");
            }
        }
        // Deterministic: a second detector gives the same answers; snapshot/restore resumes.
        let mut e = LoopDetect::new(d.p.clone());
        let mut again = Vec::new();
        for n in 1..=40 {
            let a = e.answer(&query(n as u64, n, n == 40)).expect("valid");
            if !a.pairs.is_empty() {
                again.push((n, a.pairs));
            }
            if n == 30 {
                let snap = e.snapshot().expect("snapshot");
                let mut f = LoopDetect::new(e.p.clone());
                f.restore(&snap).expect("restore");
                assert_eq!(f.st, e.st);
            }
        }
        assert_eq!(again, jobs);
        // Bad input.
        let mut q = query(0, 3, false);
        q.query = 7;
        assert!(d.answer(&q).is_err());
    }
}
