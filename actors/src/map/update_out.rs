//! `map.update`'s outputs: the map as a message (`map`, `map_progress`) and the end of the run
//! (the refined keyframes, the map and the summary line).

use std::sync::Arc;

use hislam_msgs::{Camera, GaussianMap, Keyframe, MapKeyframe, Payload};
use hislam_runtime::{ActorError, Ctx};

use super::super::{pose_of_se3_cw, set_from_gaussians};
use super::{MapUpdate, Phase};

impl MapUpdate {
    /// Each mapped keyframe with its pose: the tracker's exactly, or the refined one.
    fn mapped_keyframes(&self) -> Vec<(i64, Keyframe, MapKeyframe)> {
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
            let refined = Keyframe {
                pose,
                ..(**kf).clone()
            };
            let mk = MapKeyframe {
                frame: f,
                stamp_ns: *stamp,
                pose,
                exposure: mv.exposure,
            };
            out.push((*stamp, refined, mk));
        }
        out
    }

    /// The map as a message: the Gaussians, the mapped keyframes and the render camera.
    pub(super) fn map_message(&self) -> GaussianMap {
        let keyframes = self
            .mapped_keyframes()
            .into_iter()
            .map(|(_, _, mk)| mk)
            .collect();
        let cam = self.st.map.views.values().next().map(|v| v.view.camera);
        let camera = cam.map_or(
            Camera {
                width: 0,
                height: 0,
                fx: 0.0,
                fy: 0.0,
                cx: 0.0,
                cy: 0.0,
                distortion: vec![],
            },
            |c| Camera {
                width: c.width,
                height: c.height,
                fx: c.fx as f64,
                fy: c.fy as f64,
                cx: c.cx as f64,
                cy: c.cy as f64,
                distortion: vec![],
            },
        );
        GaussianMap {
            gaussians: set_from_gaussians(&self.st.map.gaussians),
            keyframes,
            camera,
        }
    }

    /// The refined keyframes, the map and the summary line.
    pub(super) fn finish(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        for (stamp, refined, mk) in self.mapped_keyframes() {
            ctx.emit_at(
                "keyframes",
                mk.frame,
                stamp,
                Payload::Keyframe(Arc::new(refined)),
            )?;
        }
        let map = self.map_message();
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
