//! Keyframe slots and edges: a new keyframe's slot (its predicted pose and depth, the rotation
//! prior from the image) and the factor graph's edges (spec §6.2, §6.8).

use std::sync::Arc;

use hislam_geom::Se3;
use hislam_msgs::{Frame, Message, Meta};
use hislam_runtime::ActorError;

use super::Frontend;
use crate::tracking::graph::{
    Edge, Grid, ProximitySettings, Slot, mean, proximity_edges, reproject,
};
use crate::tracking::kernel_ba::renormalized;

impl Frontend {
    /// Appends a keyframe slot.
    pub(super) fn push_slot(
        &mut self,
        msg: &Message,
        frame: &Arc<Frame>,
    ) -> Result<(), ActorError> {
        let cam = &frame.camera;
        let img = &frame.image;
        if img.width as usize * img.height as usize * 3 != img.data.len() {
            return Err(ActorError::input(
                "keyframes",
                format!(
                    "frame {}: image {}x{} holds {} bytes",
                    msg.meta.frame,
                    img.width,
                    img.height,
                    img.data.len()
                ),
            ));
        }
        let intr = [cam.fx / 8.0, cam.fy / 8.0, cam.cx / 8.0, cam.cy / 8.0];
        if intr.iter().any(|v| !v.is_finite()) || cam.fx <= 0.0 || cam.fy <= 0.0 {
            return Err(ActorError::input(
                "keyframes",
                format!("frame {}: bad intrinsics {cam:?}", msg.meta.frame),
            ));
        }
        let grid = Grid {
            h: img.height as usize / 8,
            w: img.width as usize / 8,
            intr,
        };
        if grid.h < 4 || grid.w < 4 {
            return Err(ActorError::input(
                "keyframes",
                format!(
                    "frame {}: image {}x{} is too small",
                    msg.meta.frame, img.width, img.height
                ),
            ));
        }
        match self.st.grid {
            None => self.st.grid = Some(grid),
            Some(g) if g == grid => {}
            Some(g) => {
                return Err(ActorError::input(
                    "keyframes",
                    format!(
                        "frame {}: camera changed mid-run ({}x{} grid {:?} -> {}x{} {:?})",
                        msg.meta.frame, g.w, g.h, g.intr, grid.w, grid.h, grid.intr
                    ),
                ));
            }
        }
        let (pose, disp) = self.predict(&grid, msg.meta, frame);
        let hw = grid.hw();
        self.st.slots.push(Slot {
            frame: msg.meta.frame,
            stamp_ns: msg.meta.stamp_ns,
            image: Some(frame.clone()),
            pose,
            disp,
            eta: vec![1e-6; hw],
            prior: Vec::new(),
            align: [0.0; 4],
        });
        self.st.received += 1;
        Ok(())
    }

    /// Pose `T_cw` and inverse depth of a new keyframe stamped `stamp_ns` before its update
    /// (`motion_model`, `depth_init`). Before initialisation: identity and 1 everywhere.
    pub(super) fn predict(
        &mut self,
        grid: &Grid,
        meta: Meta,
        frame: &Arc<Frame>,
    ) -> (Se3, Vec<f32>) {
        let stamp_ns = meta.stamp_ns;
        let hw = grid.hw();
        let n = self.st.slots.len();
        if !self.st.initialized || n == 0 {
            return (Se3::identity(), vec![1.0; hw]);
        }
        let rba = self.image_rotation(n - 1, meta.frame, frame, grid);
        let last = &self.st.slots[n - 1];
        let mut pose = match (self.p.motion_model.as_str(), n >= 2) {
            ("constant_velocity", true) => {
                let prev = &self.st.slots[n - 2];
                let gap = (last.stamp_ns - prev.stamp_ns) as f64;
                let a = if gap > 0.0 {
                    ((stamp_ns - last.stamp_ns) as f64 / gap).clamp(0.0, self.p.max_extrapolation)
                } else {
                    0.0
                };
                let p = prev.pose.interpolate(&last.pose, 1.0 + a);
                if p.is_finite() { p } else { last.pose }
            }
            _ => last.pose,
        };
        if let Some(rba) = rba {
            // The motion model's camera centre, the image's rotation.
            let c = pose.inverse().t;
            let rb = rba * last.pose.rot;
            let p = Se3::new(rb, -(rb * c));
            if p.is_finite() {
                pose = p;
            }
        }
        let disp = if self.p.depth_init == "warp" {
            warped_disp(grid, &last.pose, &last.disp, &pose)
        } else {
            vec![mean(&last.disp) as f32; hw]
        };
        (pose, disp)
    }

    /// The `"image"` rotation prior of `frame` against slot `k` (`None` with `rotation_prior =
    /// "motion"`, or when slot `k` has no image): `R_ba`, see [`crate::tracking::predict`]. The pyramid of
    /// the newest frame is kept for the next call (scratch, a pure function of the image).
    pub(super) fn image_rotation(
        &mut self,
        k: usize,
        frame_index: u64,
        frame: &Arc<Frame>,
        grid: &Grid,
    ) -> Option<nalgebra::UnitQuaternion<f64>> {
        if self.p.rotation_prior != "image" {
            return None;
        }
        let s = &self.st.slots[k];
        let a = match self.pyramids.take() {
            Some((f, p)) if f == s.frame => p,
            _ => crate::tracking::predict::pyramid(s.image.as_ref()?)?,
        };
        let b = crate::tracking::predict::pyramid(frame)?;
        let r = crate::tracking::predict::image_rotation(&a, &b, grid.intr, self.p.rotation_radius);
        self.pyramids = Some((frame_index, b));
        r
    }

    /// Adds edges (skipping ones that exist, active or inactive); when `remove`, the oldest active
    /// edges are retired so that at most `max_factors` stay active.
    pub(super) fn add_edges(
        &mut self,
        pairs: &[(usize, usize)],
        remove: bool,
    ) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let mut new: Vec<(usize, usize)> = Vec::new();
        for &(i, j) in pairs {
            let exists = i == j
                || new.contains(&(i, j))
                || self.st.active.iter().any(|e| e.i == i && e.j == j)
                || self.st.inactive.iter().any(|e| e.i == i && e.j == j);
            if !exists {
                new.push((i, j));
            }
        }
        if remove && self.st.active.len() + new.len() > self.p.max_factors {
            let excess = self.st.active.len() + new.len() - self.p.max_factors;
            // Retire the oldest (largest age; ties: lowest index first).
            let mut order: Vec<usize> = (0..self.st.active.len()).collect();
            order.sort_by(|&a, &b| {
                self.st.active[b]
                    .age
                    .cmp(&self.st.active[a].age)
                    .then(a.cmp(&b))
            });
            let mut gone: Vec<usize> = order.into_iter().take(excess).collect();
            gone.sort_unstable();
            for k in gone.into_iter().rev() {
                let e = self.st.active.remove(k);
                self.st.inactive.push(e);
            }
        }
        for (i, j) in new {
            let mut target = vec![0.0; grid.hw() * 2];
            let (si, sj) = (&self.st.slots[i], &self.st.slots[j]);
            reproject(&grid, &si.pose, &sj.pose, &si.disp, &mut target);
            self.st.active.push(Edge {
                i,
                j,
                target,
                weight: vec![0.0; grid.hw() * 2],
                age: 0,
            });
        }
        Ok(())
    }

    pub(super) fn proximity(
        &mut self,
        src_start: usize,
        tgt_start: usize,
        rad: usize,
        nms: usize,
        remove: bool,
    ) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let existing: Vec<(usize, usize)> = self
            .st
            .active
            .iter()
            .chain(&self.st.inactive)
            .map(|e| (e.i, e.j))
            .collect();
        let s = ProximitySettings {
            src_start,
            tgt_start,
            rad,
            nms,
            thresh: self.p.frontend_thresh,
            max_factors: self.p.max_factors,
            beta: self.p.beta,
        };
        let pairs = proximity_edges(&grid, &self.st.slots, &existing, &s);
        self.add_edges(&pairs, remove)
    }
}

/// Inverse depth `disp` of a keyframe at `from` carried to the pose `to` (coarse grid; holes
/// filled from their neighbours, the mean of `disp` where the warp fails).
pub(super) fn warped_disp(grid: &Grid, from: &Se3, disp: &[f32], to: &Se3) -> Vec<f32> {
    let fallback = mean(disp) as f32;
    let k = hislam_ba::Intrinsics {
        fx: grid.intr[0],
        fy: grid.intr[1],
        cx: grid.intr[2],
        cy: grid.intr[3],
    };
    match renormalized(from).and_then(|ti| Ok((ti, renormalized(to)?))) {
        Ok((ti, tj)) => {
            let mut out = vec![0.0f32; grid.hw()];
            let e = hislam_ba::EdgeGeometry::new(&ti, &tj);
            hislam_ba::warp_inverse_depth(&e, &k, grid.h, grid.w, disp, fallback, &mut out);
            out
        }
        Err(_) => vec![fallback; grid.hw()],
    }
}
