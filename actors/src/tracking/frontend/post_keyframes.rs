//! Post-keyframe insertion at the end of stream (spec §11.1, param `post_keyframes = "end"`).
//!
//! The motion filter keeps a frame when the image has moved enough for tracking; a map needs
//! more: where two consecutive keyframes see different parts of the scene, the frames between
//! them are its only views of what lies between. Before the global BA of each map segment, every
//! pair of consecutive keyframes `(a, b)` is tested: `F` = the mean of the fraction of `a`'s
//! coarse pixels that `b` does not see and the reverse ([`outside_fraction`], at the poses and
//! inverse depths when the pair settles, below). Above `post_covis`, `k = min(post_max_per_gap,
//! ceil(F / post_covis) - 1)` frames evenly spaced in frame index between them become keyframes
//! (at most `post_max_fraction` times the segment's keyframes in all, to the pairs that share
//! least first): pose by SE(3) interpolation on `T_cw` (by stamp), inverse depth warped from the
//! nearer of the two. The global BA then refines their poses and depths with the others, and
//! they are emitted like every keyframe; their images go out first on `post_frames` (the map's
//! copy of them).
//!
//! Differences from the reference: the reference tests each keyframe against both neighbours
//! and multiplies the fraction by the median depth (a monocular scale, so its threshold depends
//! on the run's scale) and inserts at most one frame on each side, at the midpoint of the
//! motion filter's accumulated motion; this tests pairs, with a fraction of the image only, and
//! inserts where a pair shares little view even when the motion filter kept just two keyframes
//! (a short clip: the reference's rule tests keyframes `1 ..= N-2` and inserts nothing then).
//!
//! Frames are held from the `frames` input. A pair is decided once no local update can change
//! it any more (both keyframes older than the newest [`SETTLED`], after initialisation), at its
//! poses and depths then; the frames inside it that it does not pick are dropped, and so are
//! those that arrive later. Memory is bounded by the window plus at most `post_max_per_gap`
//! frames per pair (at 320x240, 230 kB a frame). The decision is made at a point fixed by the
//! keyframe messages, so the keyframes inserted do not depend on how the two inputs interleave.
//! At the end the budget (`post_max_fraction`) goes to the decided pairs and the newest ones,
//! judged then, by descending `F`.

use std::sync::Arc;

use hislam_msgs::{Message, Payload};
use hislam_runtime::{ActorError, Ctx};
use serde::{Deserialize, Serialize};

use super::Frontend;
use crate::tracking::graph::{Grid, Slot, outside_fraction};

/// Keyframes at the end of the window that a local update may still remove or replace: pairs
/// among the others no longer change until the end of stream.
const SETTLED: usize = 4;

/// Frame indices strictly between `a` and `b` at which `k` evenly spaced keyframes go.
fn positions(a: u64, b: u64, k: usize) -> Vec<u64> {
    let gap = b.saturating_sub(a);
    let mut out: Vec<u64> = (1..=k as u64)
        .map(|j| a + (j * gap + (k as u64).div_ceil(2)) / (k as u64 + 1))
        .filter(|&f| f > a && f < b)
        .collect();
    out.dedup();
    out
}

/// The decision on one pair of consecutive keyframes `(a, b)` (keyed by `a`'s frame).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PostPair {
    /// `b`'s frame.
    pub b: u64,
    /// The overlap measure `F` (fraction of the image).
    pub f: f64,
    /// Frames asked for (0: none).
    pub k: usize,
}

impl Frontend {
    /// Whether post-keyframe insertion is on.
    pub(super) fn post_on(&self) -> bool {
        self.p.post_keyframes != "none"
    }

    /// A frame from the `frames` input: held while it may become a post-keyframe (dropped at
    /// once when it lies inside a pair already decided and is not one of its picks).
    pub(super) fn take_post_frame(&mut self, msg: &Message) -> Result<(), ActorError> {
        if !self.post_on() {
            return Ok(());
        }
        let Payload::Frame(_) = &msg.payload else {
            return Err(ActorError::input(
                "frames",
                format!("expected Frame, got {}", msg.payload.msg_type()),
            ));
        };
        let f = msg.meta.frame;
        let dropped = self
            .st
            .post_pairs
            .range(..f)
            .next_back()
            .is_some_and(|(&a, d)| f < d.b && !positions(a, d.b, d.k).contains(&f));
        if !dropped {
            self.st.post.insert(f, msg.clone());
        }
        Ok(())
    }

    /// The overlap test of the pair of slots `(ia, ia + 1)`: `F` and the frames it asks for
    /// (`k = 0`: none).
    fn judge(&self, grid: &Grid, ia: usize) -> PostPair {
        let (a, b) = (&self.st.slots[ia], &self.st.slots[ia + 1]);
        let f = 0.5
            * (outside_fraction(grid, &a.pose, &b.pose, &a.disp)
                + outside_fraction(grid, &b.pose, &a.pose, &b.disp));
        let thresh = self.p.post_covis;
        let k = if f.is_nan() || f <= thresh || b.frame <= a.frame + 1 {
            0
        } else {
            ((f / thresh).ceil() as usize)
                .saturating_sub(1)
                .clamp(1, self.p.post_max_per_gap.max(1))
        };
        PostPair { b: b.frame, f, k }
    }

    /// After a new keyframe (message order): every pair of keyframes that no local update can
    /// change any more (both older than the newest [`SETTLED`]) is decided now, at its current
    /// poses and depths, and the frames inside it that it does not pick are dropped. A pair's
    /// decision is a function of the frontend's state at a point fixed by the keyframe
    /// messages, so the inserted keyframes do not depend on how the inputs interleave.
    pub(super) fn settle_post_pairs(&mut self) -> Result<(), ActorError> {
        if !self.post_on() || !self.st.initialized {
            return Ok(());
        }
        let n = self.st.slots.len();
        if n <= SETTLED + 1 {
            return Ok(());
        }
        let grid = self.grid()?;
        for ia in 0..n - SETTLED - 1 {
            let a = self.st.slots[ia].frame;
            if self.st.post_pairs.contains_key(&a) {
                continue;
            }
            let d = self.judge(&grid, ia);
            let keep = positions(a, d.b, d.k);
            let drop: Vec<u64> = self
                .st
                .post
                .range(a + 1..d.b)
                .map(|(&f, _)| f)
                .filter(|f| !keep.contains(f))
                .collect();
            for f in drop {
                self.st.post.remove(&f);
            }
            self.st.post_pairs.insert(a, d);
        }
        Ok(())
    }

    /// The insertion for the keyframes of the current segment (before its global BA); one
    /// summary line.
    pub(super) fn insert_post_keyframes(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if !self.post_on() || self.st.slots.len() < 2 {
            return Ok(());
        }
        let grid = self.grid()?;
        // Pass 1: each pair's overlap and the frames it asks for (decided when it settled, or
        // now for the newest pairs).
        let mut asks: Vec<(f64, usize, usize)> = Vec::new(); // (F, slot of a, frames)
        let (mut tested, mut largest) = (0usize, 0.0f64);
        for ia in 0..self.st.slots.len() - 1 {
            let (a, b) = (self.st.slots[ia].frame, self.st.slots[ia + 1].frame);
            if b <= a + 1 {
                continue;
            }
            tested += 1;
            let d = match self.st.post_pairs.get(&a) {
                Some(d) if d.b == b => *d,
                _ => self.judge(&grid, ia),
            };
            largest = largest.max(d.f);
            if d.k > 0 {
                asks.push((d.f, ia, d.k));
            }
        }
        let over = asks.len();
        // Pass 2: the budget goes to the pairs that share least first (ties: earlier pair).
        let mut budget = (self.p.post_max_fraction * self.st.slots.len() as f64).floor() as usize;
        let asked: usize = asks.iter().map(|a| a.2).sum();
        let capped = asked > budget;
        asks.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        let mut new: Vec<Slot> = Vec::new();
        for &(_, ia, k) in &asks {
            let k = k.min(budget);
            if k == 0 {
                break;
            }
            let (a, b) = (&self.st.slots[ia], &self.st.slots[ia + 1]);
            for m in positions(a.frame, b.frame, k) {
                let Some(msg) = self.st.post.get(&m) else {
                    continue;
                };
                let Payload::Frame(frame) = &msg.payload else {
                    continue;
                };
                let span = (b.stamp_ns - a.stamp_ns) as f64;
                let t = if span > 0.0 {
                    ((msg.meta.stamp_ns - a.stamp_ns) as f64 / span).clamp(0.0, 1.0)
                } else {
                    (m - a.frame) as f64 / (b.frame - a.frame) as f64
                };
                let pose = a.pose.interpolate(&b.pose, t);
                if !pose.is_finite() {
                    continue;
                }
                let near = if t <= 0.5 { a } else { b };
                let disp = super::slots::warped_disp(&grid, &near.pose, &near.disp, &pose);
                new.push(Slot {
                    frame: m,
                    stamp_ns: msg.meta.stamp_ns,
                    image: Some(frame.clone()),
                    pose,
                    disp,
                    eta: vec![1e-6; grid.hw()],
                    prior: Vec::new(),
                    align: [0.0; 4],
                });
                budget -= 1;
            }
        }
        new.sort_by_key(|s| s.frame);
        let inserted: Vec<u64> = new.iter().map(|s| s.frame).collect();
        for s in new {
            let at = self.st.slots.partition_point(|o| o.frame < s.frame);
            if let Some(img) = &s.image {
                ctx.emit_at(
                    "post_frames",
                    s.frame,
                    s.stamp_ns,
                    Payload::Frame(Arc::clone(img)),
                )?;
            }
            self.st.slots.insert(at, s);
        }
        // The local graph's edges refer to slot indices; the global BA replaces them.
        self.st.active.clear();
        self.st.inactive.clear();
        if let (Some(first), Some(last)) = (self.st.slots.first(), self.st.slots.last()) {
            let (lo, hi) = (first.frame, last.frame);
            self.st.post.retain(|&f, _| f < lo || f > hi);
        }
        ctx.warn(format!(
            "tracking.frontend: {}post-keyframe insertion: {over} of {tested} pairs of consecutive keyframes share less than {:.0} % of their view (the least: {:.0} %); {} keyframes inserted{}{}",
            self.segment_label(),
            100.0 * (1.0 - self.p.post_covis),
            100.0 * (1.0 - largest),
            inserted.len(),
            if capped {
                format!(" of {asked} asked for (post_max_fraction {})", self.p.post_max_fraction)
            } else {
                String::new()
            },
            if inserted.is_empty() {
                String::new()
            } else {
                format!(" (frames {})", inserted.iter().map(u64::to_string).collect::<Vec<_>>().join(", "))
            }
        ));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::super::{FrontendParams, OUTPUTS};
    use super::*;
    use crate::tracking::kernel_ba::KernelBa;
    use crate::tracking::synthetic::{
        Oracle, ate_sim3, drive, final_keyframes, frame_msg, true_wc,
    };

    /// The insertion's summary line.
    fn summary(run: &crate::tracking::synthetic::Run) -> &String {
        run.warnings
            .iter()
            .find(|w| w.contains("post-keyframe insertion"))
            .expect("summary line")
    }

    fn port(name: &str) -> usize {
        OUTPUTS.iter().position(|p| p.name == name).expect("port")
    }

    /// The box room with exact flow, keyframe candidates every `step` frames (a motion filter
    /// that keeps few) and, with `frames`, every frame on `frames`: in `order` "frames_first"
    /// (the whole `frames` stream before the keyframes) or "interleaved" (each frame just after
    /// its keyframe candidate). Returns the run.
    fn room(
        post: &str,
        frames: bool,
        order: &str,
        n: u64,
        step: u64,
    ) -> crate::tracking::synthetic::Run {
        room_with(post, frames, order, n, step, 0.5)
    }

    fn room_with(
        post: &str,
        frames: bool,
        order: &str,
        n: u64,
        step: u64,
        max_fraction: f64,
    ) -> crate::tracking::synthetic::Run {
        let p = FrontendParams {
            global_ba: "end".into(),
            global_fixed: 1,
            post_keyframes: post.into(),
            post_max_fraction: max_fraction,
            warmup: 6,
            ..FrontendParams::default()
        };
        let mut f = Frontend::with_parts(p, Box::new(Oracle::room(1.0)), Box::new(KernelBa));
        let mut inputs: Vec<(&str, Message)> = Vec::new();
        if frames && order == "frames_first" {
            inputs.extend((0..n).map(|k| ("frames", frame_msg(k))));
        }
        for k in 0..n {
            if k % step == 0 {
                inputs.push(("keyframes", frame_msg(k)));
            }
            if frames && order == "interleaved" {
                inputs.push(("frames", frame_msg(k)));
            }
        }
        drive(&mut f, OUTPUTS, &inputs, true).expect("run")
    }

    /// Where consecutive keyframes share little view, frames between them become keyframes:
    /// their images go out on `post_frames`, their poses (from the global BA) are as exact as
    /// the others', and what is inserted does not depend on how the two inputs interleave
    /// (frames are dropped early only where they cannot be picked).
    #[test]
    fn frames_between_keyframes_that_share_little_view_become_keyframes() {
        let (n, step) = (60, 4);
        let run = room("end", true, "interleaved", n, step);
        let kfs = final_keyframes(&run);
        let inserted: Vec<u64> = run
            .emitted
            .iter()
            .filter(|e| e.port == port("post_frames"))
            .map(|e| e.frame)
            .collect();
        // Frames off the candidates' grid are inserted (a removed candidate may come back too).
        assert!(
            inserted.iter().any(|f| f % step != 0),
            "nothing inserted: {:?}",
            run.warnings
        );
        assert!(
            inserted.iter().all(|f| kfs.contains_key(f)),
            "every image is a keyframe"
        );
        let line = summary(&run);
        assert!(
            line.contains(&format!("{} keyframes inserted", inserted.len())),
            "{line}"
        );
        let est: Vec<Vector3<f64>> = kfs.values().map(|p| Vector3::from(p.t)).collect();
        let gt: Vec<Vector3<f64>> = kfs.keys().map(|&f| true_wc(f, 1.0).t).collect();
        let (ate, _) = ate_sim3(&est, &gt);
        assert!(ate < 0.01, "ATE {ate} over {} keyframes", kfs.len());

        let other = room("end", true, "frames_first", n, step);
        let key = |r: &crate::tracking::synthetic::Run| -> Vec<(usize, u64, String)> {
            r.emitted
                .iter()
                .map(|e| (e.port, e.frame, format!("{:?}", e.payload)))
                .collect()
        };
        assert_eq!(
            key(&run),
            key(&other),
            "the input order changed the outputs"
        );
    }

    /// Frames inside settled pairs are dropped unless they are candidates: what is held stays
    /// bounded by the window and a few frames per pair, not by the stream's length.
    #[test]
    fn held_frames_stay_bounded() {
        let p = FrontendParams {
            global_ba: "end".into(),
            global_fixed: 1,
            post_keyframes: "end".into(),
            warmup: 6,
            ..FrontendParams::default()
        };
        let mut f = Frontend::with_parts(p, Box::new(Oracle::room(0.5)), Box::new(KernelBa));
        let mut inputs: Vec<(&str, Message)> = Vec::new();
        for k in 0..120u64 {
            if k % 8 == 0 {
                inputs.push(("keyframes", frame_msg(k)));
            }
            inputs.push(("frames", frame_msg(k)));
        }
        drive(&mut f, OUTPUTS, &inputs, false).expect("run");
        let held = f.state().post.len();
        let kfs = f.state().slots.len();
        // Settled pairs keep only what they picked (at most `post_max_per_gap` = 3 frames);
        // the newest pairs and the frames after the newest keyframe are all held.
        // Pairs are 8 frames apart: each settled one drops at least 7 - 3 of its inner frames.
        assert!(kfs >= 10, "{kfs} keyframes");
        let settled = kfs - SETTLED - 1;
        assert!(
            held <= 3 * settled + 8 * (SETTLED + 2) && held <= 120 - 4 * settled,
            "{held} frames held of 120 ({kfs} keyframes)"
        );
        assert_eq!(f.state().post_pairs.len(), settled);
    }

    /// `post_max_fraction` bounds what is inserted, and the summary line says what was asked.
    #[test]
    fn the_budget_bounds_the_insertion() {
        let run = room_with("end", true, "interleaved", 60, 4, 0.1);
        let post = run
            .emitted
            .iter()
            .filter(|e| e.port == port("post_frames"))
            .count();
        let kfs = final_keyframes(&run).len();
        assert!(
            post >= 1 && post <= (0.1 * (kfs - post) as f64) as usize,
            "{post} of {kfs}"
        );
        let line = summary(&run);
        assert!(line.contains("asked for (post_max_fraction 0.1)"), "{line}");
    }

    /// Off, or without the `frames` input, nothing is inserted; on, it needs the global BA.
    #[test]
    fn nothing_is_inserted_when_off_or_without_frames() {
        let (n, step) = (60, 4);
        for (post, frames) in [("none", true), ("end", false)] {
            let run = room(post, frames, "interleaved", n, step);
            let kfs = final_keyframes(&run);
            assert!(kfs.keys().all(|f| f % step == 0), "{post}, frames {frames}");
            assert!(run.emitted.iter().all(|e| e.port != port("post_frames")));
            assert!(
                kfs.values().all(|p| p.t.iter().all(|v| v.is_finite())),
                "{post}"
            );
        }
        let t: toml::Table = toml::from_str("post_keyframes = \"end\"").expect("toml");
        let b = hislam_runtime::BuildCtx::default();
        let e = Frontend::build(&t, &b).err().expect("needs the global BA");
        assert!(e.to_string().contains("global_ba"), "{e}");
    }

    #[test]
    fn positions_are_evenly_spaced_and_strictly_inside() {
        assert_eq!(positions(0, 19, 1), vec![10]);
        assert_eq!(positions(0, 19, 2), vec![6, 13]);
        assert_eq!(positions(0, 19, 3), vec![5, 10, 14]);
        assert_eq!(positions(4, 6, 3), vec![5]);
        assert!(positions(4, 5, 2).is_empty());
    }
}
