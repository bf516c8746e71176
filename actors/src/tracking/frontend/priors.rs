//! The depth-prior side of the frontend (docs/priors.md).

use std::sync::Arc;

use hislam_ba::prior::AlignModel;
use hislam_msgs::{Frame, ImageF32, Keyframe, Message, Payload, PriorAlign, PriorRequest};
use hislam_runtime::{ActorError, Ctx};

use super::Frontend;
use crate::tracking::ba_actor::{align_from_msg, align_to_msg};
use crate::tracking::graph::Slot;
use crate::tracking::prior;

/// The depth-prior side of the frontend (docs/priors.md); numerics in `tracking::prior` and
/// `hislam_ba::prior`.
impl Frontend {
    /// Sends the prior request of a keyframe when it arrives (the prior actor works while the
    /// keyframe waits in the queue).
    pub(super) fn request_prior(
        &mut self,
        msg: &Message,
        f: &Arc<Frame>,
        ctx: &mut Ctx,
    ) -> Result<(), ActorError> {
        let mut camera = f.camera.clone();
        camera.distortion.clear();
        let request = PriorRequest {
            frame: msg.meta.frame,
            image: f.image.clone(),
            camera,
        };
        self.st.prior_pending.insert(msg.meta.frame);
        ctx.emit_at(
            "prior_requests",
            msg.meta.frame,
            msg.meta.stamp_ns,
            Payload::PriorRequest(Arc::new(request)),
        )
    }

    /// `kf` with its inverse depth replaced by the slot's aligned prior `φ(p)·θ` on the coarse
    /// grid (0 where the keyframe has no prior value), for the optional `aligned_priors` output
    /// (the paper's "prior, one scale" / "prior, 2x2 grid" depth rows: `hislam bench priors`).
    /// `None` when that output is not wired or the slot has no prior.
    pub(super) fn aligned_prior_of(&self, ctx: &Ctx, s: &Slot, kf: &Keyframe) -> Option<Keyframe> {
        if s.prior.is_empty() || !ctx.is_connected("aligned_priors") {
            return None;
        }
        let model = align_from_msg(self.st.prior_align?);
        let (w, h) = (kf.inv_depth.width as usize, kf.inv_depth.height as usize);
        let a = hislam_ba::prior::aligned(model, &s.align, &s.prior, w, h);
        Some(Keyframe {
            inv_depth: ImageF32 {
                width: kf.inv_depth.width,
                height: kf.inv_depth.height,
                data: a.into(),
            },
            ..kf.clone()
        })
    }

    /// Whether priors are metric and fix the scale (alignment `Fixed`).
    pub(super) fn metric_prior(&self) -> bool {
        self.st.prior_align == Some(PriorAlign::Fixed)
            && self.st.slots.iter().any(|s| !s.prior.is_empty())
    }

    /// Attaches the newest slot's prior reply (resampled to the coarse grid), or warns why it
    /// has none; after initialisation its alignment starts from the median ratio (spec §7.4).
    pub(super) fn attach_prior(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.p.prior != "actor" {
            return Ok(());
        }
        let grid = self.grid()?;
        let Some(slot) = self.st.slots.last() else {
            return Ok(());
        };
        let frame = slot.frame;
        let (iw, ih) = slot.image.as_ref().map_or((0, 0), |f| {
            (f.image.width as usize, f.image.height as usize)
        });
        let Some(reply) = self.st.prior_ready.remove(&frame) else {
            self.st.prior_unusable += 1;
            ctx.warn(format!("tracking.frontend: frame {frame}: no prior reply; keyframe proceeds without a prior"));
            return Ok(());
        };
        let coarse = prior::coarse_prior(&reply, iw, ih, &grid, self.p.prior_min_confidence as f32);
        let d = match coarse {
            Ok(d) => d,
            Err(why) => {
                self.st.prior_unusable += 1;
                ctx.warn(format!(
                    "tracking.frontend: frame {frame}: prior unusable ({why}); keyframe proceeds without a prior"
                ));
                return Ok(());
            }
        };
        let model = match self.st.prior_align {
            Some(a) => align_from_msg(a),
            None => {
                let m = prior::align_model(&self.p.prior_align, reply.kind)
                    .ok_or_else(|| ActorError::failed("unknown prior_align"))?;
                self.st.prior_align = Some(align_to_msg(m));
                m
            }
        };
        let initialized = self.st.initialized;
        let Some(slot) = self.st.slots.last_mut() else {
            return Ok(());
        };
        slot.prior = d;
        self.st.prior_used += 1;
        if initialized {
            match model {
                AlignModel::Fixed => {
                    // A metric prior is a better start than the warped depth where it is known.
                    slot.align = [1.0, 0.0, 0.0, 0.0];
                    for (d, &pr) in slot.disp.iter_mut().zip(&slot.prior) {
                        if hislam_ba::prior::valid(pr) {
                            *d = pr;
                        }
                    }
                }
                m => match m.initial(&slot.disp, &slot.prior) {
                    Some(t) => slot.align = t,
                    None => {
                        slot.prior.clear();
                        self.st.prior_used -= 1;
                        self.st.prior_unusable += 1;
                        ctx.warn(format!("tracking.frontend: frame {frame}: too few pixels with both a prior and a depth estimate to align the prior; keyframe proceeds without it"));
                    }
                },
            }
        }
        Ok(())
    }

    /// With a metric prior: every warm-up slot's inverse depth from its prior (unknown pixels:
    /// the median of the known ones); `false` (nothing changed) without one, or when a warm-up
    /// keyframe has no prior.
    pub(super) fn take_prior_depths(&mut self) -> bool {
        if self.st.prior_align != Some(PriorAlign::Fixed)
            || self.st.slots.iter().any(|s| s.prior.is_empty())
        {
            return false;
        }
        for slot in &mut self.st.slots {
            let mut known: Vec<f32> = slot
                .prior
                .iter()
                .copied()
                .filter(|&v| hislam_ba::prior::valid(v))
                .collect();
            known.sort_by(f32::total_cmp);
            let fill = known[known.len() / 2];
            for (d, &pr) in slot.disp.iter_mut().zip(&slot.prior) {
                *d = if hislam_ba::prior::valid(pr) {
                    pr
                } else {
                    fill
                };
            }
        }
        true
    }

    /// Alignment at initialisation (spec §7.4): per keyframe `θ` from the median ratio; for a
    /// metric prior the whole warm-up map is scaled once so that its median inverse depth
    /// matches the prior's (`θ = 1`, the scale is then metric).
    pub(super) fn init_alignment(&mut self) {
        let Some(model) = self.st.prior_align.map(align_from_msg) else {
            return;
        };
        if model == AlignModel::Fixed {
            let (d, pr): (Vec<f32>, Vec<f32>) = self
                .st
                .slots
                .iter()
                .filter(|s| !s.prior.is_empty())
                .flat_map(|s| s.disp.iter().copied().zip(s.prior.iter().copied()))
                .unzip();
            let Some(r) = AlignModel::Scale.initial(&d, &pr).map(|t| t[0]) else {
                return;
            };
            for slot in &mut self.st.slots {
                slot.pose.t = slot.pose.t.map(|v| v * r);
                for x in &mut slot.disp {
                    *x = (*x as f64 / r) as f32;
                }
                slot.align = [1.0, 0.0, 0.0, 0.0];
            }
            return;
        }
        for slot in &mut self.st.slots {
            if slot.prior.is_empty() {
                continue;
            }
            match model.initial(&slot.disp, &slot.prior) {
                Some(t) => slot.align = t,
                None => slot.prior.clear(),
            }
        }
    }
}
