//! `map.update`'s outputs: the map as a message (`map`, `map_progress`) and the end of the run
//! (the refined keyframes, the map and the summary line).

use std::sync::Arc;

use hislam_msgs::{Camera, GaussianMap, Keyframe, MapKeyframe, Payload};
use hislam_runtime::{ActorError, Ctx};

use super::super::{pose_of_se3_cw, set_from_gaussians};
use super::{MapUpdate, Phase};

impl MapUpdate {
    /// Each mapped keyframe, in view order, with its pose: the tracker's exactly, or the refined
    /// one.
    fn mapped_keyframes(&self) -> Vec<MapKeyframe> {
        let mut out = Vec::new();
        for (id, mv) in &self.st.map.views {
            let f = *id as u64;
            let Some((stamp, kf)) = self.st.in_map.get(&f) else {
                continue;
            };
            let pose = match self.st.refined.get(id) {
                Some((t, q)) => super::super::se3_of_parts(*t, *q)
                    .map(|p| pose_of_se3_cw(&p))
                    .unwrap_or(kf.pose),
                None => kf.pose,
            };
            out.push(MapKeyframe {
                frame: f,
                stamp_ns: *stamp,
                pose,
                exposure: mv.exposure,
            });
        }
        out
    }

    /// The map as a message: the Gaussians, the mapped keyframes and the render camera (all
    /// zero for an empty map).
    pub(super) fn map_message(&self) -> GaussianMap {
        self.map_message_with(self.mapped_keyframes())
    }

    fn map_message_with(&self, keyframes: Vec<MapKeyframe>) -> GaussianMap {
        let cam = self.st.map.views.values().next().map(|v| v.view.camera);
        let f = |v: Option<f32>| v.map_or(0.0, f64::from);
        let camera = Camera {
            width: cam.map_or(0, |c| c.width),
            height: cam.map_or(0, |c| c.height),
            fx: f(cam.map(|c| c.fx)),
            fy: f(cam.map(|c| c.fy)),
            cx: f(cam.map(|c| c.cx)),
            cy: f(cam.map(|c| c.cy)),
            distortion: vec![],
        };
        GaussianMap {
            gaussians: set_from_gaussians(&self.st.map.gaussians),
            keyframes,
            camera,
        }
    }

    /// The refined keyframes, the map and the summary line.
    pub(super) fn finish(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let keyframes = self.mapped_keyframes();
        for mk in &keyframes {
            if let Some((_, kf)) = self.st.in_map.get(&mk.frame) {
                let refined = Keyframe {
                    pose: mk.pose,
                    ..(**kf).clone()
                };
                ctx.emit_at(
                    "keyframes",
                    mk.frame,
                    mk.stamp_ns,
                    Payload::Keyframe(Arc::new(refined)),
                )?;
            }
        }
        let map = self.map_message_with(keyframes);
        let meta = self.st.work_meta;
        ctx.emit("map", &meta, Payload::GaussianMap(Arc::new(map)))?;
        let c = self.st.map.counts;
        let online = if self.st.psnr_n > 0 {
            self.st.psnr_sum / self.st.psnr_n as f64
        } else {
            0.0
        };
        let tail = self.st.refine_psnr.len().min(100);
        let refined = if tail > 0 {
            let s = &self.st.refine_psnr[self.st.refine_psnr.len() - tail..];
            s.iter().sum::<f64>() / tail as f64
        } else {
            0.0
        };
        ctx.warn(format!(
            "map: {} keyframes, {} Gaussians ({} seeded, {} cloned or split, {} pruned), {} \
             mapping iterations (mean training PSNR {online:.2} dB), {} refinement iterations \
             (last {tail}: {refined:.2} dB){}",
            self.st.map.views.len(),
            self.st.map.gaussians.len(),
            c.added,
            c.cloned_or_split,
            c.pruned,
            c.iterations,
            self.st.refine_psnr.len(),
            if self.st.dropped > 0 {
                format!(", {} keyframes not mapped (no frame)", self.st.dropped)
            } else {
                String::new()
            }
        ));
        self.st.phase = Phase::Done;
        Ok(())
    }
}
