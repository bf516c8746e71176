//! `map.update`'s late keyframes: those older than the newest keyframe when they first come
//! (the frontend's post-keyframes, inserted at the end of stream). They are decided at the end
//! of input, when their images from `post_frames` are certainly in: whether an image is in
//! earlier depends on how the inputs interleave.

use std::sync::Arc;

use hislam_msgs::{Keyframe, KeyframeStatus};
use hislam_runtime::Ctx;

use super::{Candidate, MapUpdate};

impl MapUpdate {
    /// Takes keyframe message `kf` of frame `f` if it concerns a late keyframe (a new one older
    /// than the newest keyframe, or a later estimate or removal of one); false otherwise.
    pub(super) fn take_late(&mut self, f: u64, kf: &Arc<Keyframe>) -> bool {
        if let std::collections::btree_map::Entry::Occupied(mut e) = self.st.late.entry(f) {
            match kf.status {
                KeyframeStatus::Active => {
                    e.insert(kf.clone());
                }
                KeyframeStatus::Removed => {
                    e.remove();
                }
            }
            return true;
        }
        if kf.status == KeyframeStatus::Active && self.st.newest_frame.is_some_and(|n| f <= n) {
            self.st.late.insert(f, kf.clone());
            return true;
        }
        false
    }

    /// At the end of input: each late keyframe with its image becomes a candidate (it joins the
    /// map with the others still waiting); one without is reported and not mapped.
    pub(super) fn late_to_candidates(&mut self, ctx: &mut Ctx) {
        for (f, kf) in std::mem::take(&mut self.st.late) {
            let img = self
                .st
                .post_frames
                .remove(&f)
                .or_else(|| self.st.frames.get(&f).cloned());
            match img {
                Some((stamp_ns, frame)) => {
                    self.st.candidates.insert(
                        f,
                        Candidate {
                            stamp_ns,
                            kf,
                            frame,
                            newer: 0,
                        },
                    );
                }
                None => {
                    self.st.dropped += 1;
                    ctx.warn(format!(
                        "map: keyframe {f} came after newer keyframes and its frame is no longer kept (no `post_frames` image); not mapped"
                    ));
                }
            }
        }
    }
}
