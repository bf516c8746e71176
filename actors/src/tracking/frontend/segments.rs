//! Map segments (issue 12, failure recovery): when tracking stays lost for `reinit_after`
//! keyframes in a row, relocalisation against the last good keyframe has failed, and the
//! frontend starts a new map segment instead of propagating one pose for the rest of the run
//! (as DROID-SLAM would) — the re-initialisation of ORB-SLAM and DSO.
//!
//! - The finished segment's keyframes leave the window (kept for the end-of-stream global BA
//!   when that is on, with their images), the factor graph is cleared, and the next keyframes
//!   initialise afresh exactly like the first segment (warm-up, two-view bootstrap, parallax
//!   check, three BA blocks).
//! - A monocular segment has its own frame and scale. The new one is placed so that its first
//!   keyframe has the pose of the last good keyframe of the previous segment (`T_cw` equal),
//!   with a scale that gives that keyframe the previous one's mean inverse depth (the scene is
//!   assumed to be as far away as it was when tracking was lost). The camera's motion during
//!   the loss is unknown: the frames between are interpolated by the filler, and the summary
//!   says which frames belong to which segment. With a metric prior (RGB-D) the scale is
//!   already fixed and only the pose is placed.
//! - The global BA adjusts each segment on its own (no edge joins two segments).

use hislam_geom::Se3;
use hislam_runtime::{ActorError, Ctx};
use serde::{Deserialize, Serialize};

use super::Frontend;
use crate::tracking::graph::{Slot, mean};

/// Where a new segment is placed once it is initialised: the last good keyframe of the one
/// before.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Anchor {
    /// Frame index of that keyframe.
    pub frame: u64,
    /// Its pose, world-to-camera `T_cw` in the run's world frame.
    #[serde(with = "crate::tracking::pose::serde_cw")]
    pub pose: Se3,
    /// Its mean inverse depth (per coarse pixel, the run's normalised scale).
    pub mean_disp: f64,
}

/// One map segment, for the summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SegmentInfo {
    /// Frame indices of its first and last keyframe (`last` grows while it is tracked).
    pub first: u64,
    pub last: u64,
    /// Keyframes it holds.
    pub keyframes: usize,
}

/// The segment bookkeeping of the frontend's state (serialised by snapshots).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SegmentsState {
    /// Keyframes lost one after another since the last good one.
    pub lost_in_row: usize,
    /// Earlier segments' keyframes, oldest first, kept for the global BA (empty when it is off).
    pub archived: Vec<Vec<Slot>>,
    /// Earlier segments, oldest first.
    pub done: Vec<SegmentInfo>,
    /// Set between a new segment's start and its initialisation.
    pub anchor: Option<Anchor>,
    /// The end-of-stream global BA over several segments, one after the other: those still
    /// waiting, those that had it, whether the last segment (initialised) takes part, and the
    /// keyframes of an uninitialised last segment, held aside meanwhile.
    pub global_pending: Vec<Vec<Slot>>,
    pub global_done: Vec<Vec<Slot>>,
    pub global_running: bool,
    pub global_current: bool,
    pub global_held: Vec<Slot>,
}

impl Frontend {
    /// After a lost keyframe: starts a new segment when `reinit_after` keyframes in a row have
    /// been lost.
    pub(super) fn after_lost(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.st.seg.lost_in_row += 1;
        let after = self.p.reinit_after;
        let (Some(first), Some(last)) = (self.st.slots.first(), self.st.slots.last()) else {
            return Ok(());
        };
        if after == 0 || self.st.seg.lost_in_row < after {
            return Ok(());
        }
        let anchor = Anchor {
            frame: last.frame,
            pose: last.pose,
            mean_disp: mean(&last.disp),
        };
        let info = SegmentInfo {
            first: first.frame,
            last: last.frame,
            keyframes: self.st.slots.len(),
        };
        self.st.seg.anchor = Some(anchor);
        let slots = std::mem::take(&mut self.st.slots);
        for s in &slots {
            self.forget_frame(s.frame);
        }
        let n = self.st.seg.done.len() + 2;
        ctx.warn(format!(
            "frame {}: tracking lost on {} keyframes in a row: map segment {n} starts (segment {} ends at frame {}; it will be placed at that keyframe's pose and depth scale)",
            self.st.lost_runs.last().map_or(0, |r| r.1),
            self.st.seg.lost_in_row,
            n - 1,
            info.last
        ));
        self.st.seg.done.push(info);
        if self.p.global_ba != "none" {
            self.st.seg.archived.push(slots);
        }
        self.st.active.clear();
        self.st.inactive.clear();
        self.st.initialized = false;
        self.st.deferrals = 0;
        self.st.deferred = None;
        self.st.last_lost = false;
        self.st.seg.lost_in_row = 0;
        Ok(())
    }

    /// At the end of a new segment's initialisation, after its scale normalisation (mean
    /// inverse depth `1 / scale_multiplier`): the segment moves to its anchor. Returns the
    /// summary line, `None` for the first segment.
    pub(super) fn place_segment(&mut self) -> Option<String> {
        let a = self.st.seg.anchor.take()?;
        let first = self.st.slots.first()?;
        let (first_frame, first_pose) = (first.frame, first.pose);
        let s = if self.metric_prior() {
            1.0
        } else {
            let d = mean(&first.disp);
            if d > 0.0 && a.mean_disp > 0.0 {
                d / a.mean_disp
            } else {
                1.0
            }
        };
        // Scale first, then the rigid move that takes the first keyframe's (scaled) pose to
        // the anchor's: `T_cw' = T_cw · T_c0w⁻¹ · T_aw`.
        let g = Se3::new(first_pose.rot, first_pose.t * s).inverse() * a.pose;
        for slot in &mut self.st.slots {
            slot.pose.t = slot.pose.t.map(|v| v * s);
            for d in &mut slot.disp {
                *d = (*d as f64 / s) as f32;
            }
            slot.align = slot.align.map(|t| t / s);
            slot.pose = slot.pose * g;
        }
        Some(format!(
            "tracking.frontend: map segment {} initialised on frames {first_frame}..={}, placed at the pose of frame {} with its depth scale (x{s:.3})",
            self.st.seg.done.len() + 1,
            self.st.slots.last().map_or(first_frame, |s| s.frame),
            a.frame
        ))
    }

    /// The summary line of a run with more than one segment.
    pub(super) fn segments_summary(&self, ctx: &mut Ctx) {
        if self.st.seg.done.is_empty() {
            return;
        }
        let mut parts: Vec<String> = self
            .st
            .seg
            .done
            .iter()
            .map(|s| format!("frames {}-{} ({} keyframes)", s.first, s.last, s.keyframes))
            .collect();
        match (self.st.slots.first(), self.st.slots.last()) {
            (Some(a), Some(z)) if self.st.initialized => parts.push(format!(
                "frames {}-{} ({} keyframes)",
                a.frame,
                z.frame,
                self.st.slots.len()
            )),
            _ => {
                parts.push("not initialised before the end (its frames hold the last pose)".into())
            }
        }
        ctx.warn(format!(
            "tracking.frontend: {} map segments after lost tracking: {}; frames between segments are interpolated, and each segment after the first is placed at the last good keyframe of the one before (its scale and the motion during the loss are estimates)",
            parts.len(),
            parts.join(", ")
        ));
    }
}

impl Frontend {
    /// Starts the global BA segment by segment (oldest first) when the run has more than one.
    /// `false`: a single segment, for the caller to adjust as usual.
    pub(super) fn begin_global_segments(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        if self.st.seg.archived.is_empty() {
            return Ok(false);
        }
        let mut pending = std::mem::take(&mut self.st.seg.archived);
        let current = std::mem::take(&mut self.st.slots);
        self.st.seg.global_current = self.st.initialized;
        if self.st.initialized {
            pending.push(current);
        } else {
            self.st.seg.global_held = current;
        }
        self.st.seg.global_pending = pending;
        self.st.seg.global_running = true;
        self.next_global_segment(ctx)?;
        Ok(true)
    }

    /// The global BA of one segment is over (or skipped): the next, or back to the last
    /// segment as the frontend's window.
    pub(super) fn next_global_segment(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let sg = &mut self.st.seg;
        if !sg.global_running {
            return Ok(());
        }
        if !self.st.slots.is_empty() {
            sg.global_done.push(std::mem::take(&mut self.st.slots));
        }
        self.st.active.clear();
        self.st.inactive.clear();
        if sg.global_pending.is_empty() {
            sg.global_running = false;
            let mut done = std::mem::take(&mut sg.global_done);
            self.st.slots = if sg.global_current {
                done.pop().unwrap_or_default()
            } else {
                std::mem::take(&mut sg.global_held)
            };
            sg.archived = done;
            return Ok(());
        }
        self.st.slots = sg.global_pending.remove(0);
        self.global_segment(ctx)
    }

    /// `segment k: ` while the global BA goes segment by segment, `""` otherwise.
    pub(super) fn segment_label(&self) -> String {
        if self.st.seg.global_running {
            format!("segment {}: ", self.st.seg.global_done.len() + 1)
        } else {
            String::new()
        }
    }
}
