//! Map deformation on keyframe pose updates ("anchored keyframes", spec 10.9).
//!
//! Every Gaussian is anchored to the keyframe that spawned it ([`Gaussians::anchors`], inherited
//! by clones and splits). When tracking moves a keyframe (BA, loop closure, global BA), its
//! Gaussians move rigidly with it, so that they keep their place *in that keyframe's camera
//! frame*; a Sim(3) update with scale `s` (depths become `z / s`, spec 9.4) also shrinks them by
//! `s` about the camera centre.
//!
//! For a Gaussian with mean `μ`, rotation `R_g` and scales `S`, anchored to a keyframe whose
//! world-to-camera pose goes from `T_old = (R_o, t_o)` to `T_new = (R_n, t_n)` with scale `s`:
//!
//! - mean: `μ' = T_new⁻¹ ( (T_old μ) / s )`, i.e. `R_nᵀ ((R_o μ + t_o) / s − t_n)`;
//! - rotation: `R_g' = R_nᵀ R_o R_g`, the product done on **wxyz** quaternions (the map's one
//!   convention);
//! - scales: `S' = S / s` (log-scales minus `ln s`).
//!
//! Three differences from the reference, each with a test that fails on the reference formula:
//! 1. the reference scales the mean about the world origin (`μ' = (T_new⁻¹ T_old μ) / s`), which
//!    agrees with the above only for `s = 1`;
//! 2. the reference multiplies the stored wxyz quaternion as if it were xyzw;
//! 3. the reference applies a keyframe-major list of updates in storage order, which gives
//!    Gaussians appended by densification another keyframe's motion; here each Gaussian looks up
//!    its own anchor, and Gaussians whose anchor did not move are left alone.

use std::collections::BTreeMap;

use crate::error::{Result, SplatError};
use crate::types::Gaussians;

/// A world-to-camera rigid transform `x_cam = rot x_world + t` (row-major rotation, world
/// units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidCw {
    pub rot: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl RigidCw {
    /// The identity.
    pub const IDENTITY: RigidCw = RigidCw {
        rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };

    fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|r| {
            self.rot[r][0] * p[0] + self.rot[r][1] * p[1] + self.rot[r][2] * p[2] + self.t[r]
        })
    }

    /// `rotᵀ (p − t)`: camera to world.
    fn apply_inverse(&self, p: [f64; 3]) -> [f64; 3] {
        let d = [p[0] - self.t[0], p[1] - self.t[1], p[2] - self.t[2]];
        std::array::from_fn(|c| {
            self.rot[0][c] * d[0] + self.rot[1][c] * d[1] + self.rot[2][c] * d[2]
        })
    }
}

/// How one keyframe moved: its world-to-camera pose before and after, and the Sim(3) scale of
/// the update (1 for a rigid one, e.g. local or global BA).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AnchorMotion {
    pub old: RigidCw,
    pub new: RigidCw,
    pub scale: f64,
}

/// Moves every Gaussian whose anchor is in `motions` with its keyframe (module docs). Returns
/// how many Gaussians moved. Refuses non-finite poses and scales `<= 0` before touching
/// anything.
pub fn deform(g: &mut Gaussians, motions: &BTreeMap<u32, AnchorMotion>) -> Result<usize> {
    for (k, m) in motions {
        let finite = m.scale.is_finite()
            && m.scale > 0.0
            && [m.old, m.new]
                .iter()
                .all(|p| p.rot.iter().flatten().chain(&p.t).all(|v| v.is_finite()));
        if !finite {
            return Err(SplatError::Invalid(format!(
                "deformation of keyframe {k}: non-finite pose or scale {} (must be > 0)",
                m.scale
            )));
        }
    }
    if g.anchors.len() != g.len() {
        return Err(SplatError::Invalid(format!(
            "deform: {} anchors for {} Gaussians",
            g.anchors.len(),
            g.len()
        )));
    }
    // Per moved keyframe: the rotation R_nᵀ R_o as a wxyz quaternion.
    let rots: BTreeMap<u32, [f64; 4]> = motions
        .iter()
        .map(|(k, m)| {
            let r: [[f64; 3]; 3] = std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..3).map(|l| m.new.rot[l][i] * m.old.rot[l][j]).sum())
            });
            (*k, rot_to_quat_wxyz(&r))
        })
        .collect();
    let mut moved = 0;
    for i in 0..g.len() {
        let Some(m) = motions.get(&g.anchors[i]) else {
            continue;
        };
        let mu = g.means[i].map(f64::from);
        let pc = m.old.apply(mu).map(|v| v / m.scale);
        g.means[i] = m.new.apply_inverse(pc).map(|v| v as f32);
        let q = g.rotations[i].map(f64::from);
        g.rotations[i] = quat_mul_wxyz(rots[&g.anchors[i]], q).map(|v| v as f32);
        let ds = m.scale.ln() as f32;
        for s in &mut g.log_scales[i] {
            *s -= ds;
        }
        moved += 1;
    }
    Ok(moved)
}

/// Hamilton product `a ⊗ b` of wxyz quaternions (the rotation `R(a) R(b)`).
pub fn quat_mul_wxyz(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

/// The unit wxyz quaternion of a rotation matrix (Shepperd's method, `w >= 0`).
pub fn rot_to_quat_wxyz(r: &[[f64; 3]; 3]) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
        ]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
        ]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [
            (r[0][2] - r[2][0]) / s,
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
        ]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [
            (r[1][0] - r[0][1]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
        ]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::forward;
    use crate::synthetic::{bench_camera, random_scene};
    use crate::types::{RenderCamera, RenderOptions};

    fn rot(axis: [f64; 3], angle: f64) -> [[f64; 3]; 3] {
        let n = axis.iter().map(|v| v * v).sum::<f64>().sqrt();
        let [x, y, z] = axis.map(|v| v / n);
        let (s, c) = angle.sin_cos();
        let t = 1.0 - c;
        [
            [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
            [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
            [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
        ]
    }

    fn cam_of(base: &RenderCamera, p: &RigidCw) -> RenderCamera {
        RenderCamera {
            rot_cw: p.rot.map(|r| r.map(|v| v as f32)),
            t_cw: p.t.map(|v| v as f32),
            ..*base
        }
    }

    fn small_scene(anchor: u32) -> (Gaussians, RenderCamera) {
        let cam = RenderCamera {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 31.5,
            cy: 23.5,
            ..bench_camera()
        };
        let cam = RenderCamera {
            rot_cw: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            t_cw: [0.0; 3],
            ..cam
        };
        let mut g = random_scene(300, 7, &cam);
        g.anchors = vec![anchor; g.len()];
        (g, cam)
    }

    fn moved_pose() -> (RigidCw, RigidCw) {
        let old = RigidCw {
            rot: rot([0.2, 1.0, 0.1], 0.15),
            t: [0.1, -0.05, 0.2],
        };
        let new = RigidCw {
            rot: rot([1.0, -0.3, 0.5], 0.4),
            t: [-0.3, 0.2, 0.1],
        };
        (old, new)
    }

    /// Camera-frame mean of Gaussian `i` seen from `p`.
    fn in_cam(g: &Gaussians, i: usize, p: &RigidCw) -> [f64; 3] {
        p.apply(g.means[i].map(f64::from))
    }

    /// The reference formula for the mean (scale about the world origin).
    fn reference_mean(mu: [f64; 3], m: &AnchorMotion) -> [f64; 3] {
        m.new.apply_inverse(m.old.apply(mu)).map(|v| v / m.scale)
    }

    #[test]
    fn gaussians_keep_their_place_in_the_moved_camera_and_shrink_about_its_centre() {
        let (mut g, _) = small_scene(3);
        let (old, new) = moved_pose();
        let m = AnchorMotion {
            old,
            new,
            scale: 1.25,
        };
        let before: Vec<[f64; 3]> = (0..g.len()).map(|i| in_cam(&g, i, &old)).collect();
        let g0 = g.clone();
        let n = deform(&mut g, &BTreeMap::from([(3, m)])).unwrap();
        assert_eq!(n, g.len());
        let mut worst_ref = 0.0f64;
        for i in 0..g.len() {
            let after = in_cam(&g, i, &new);
            for k in 0..3 {
                assert!(
                    (after[k] - before[i][k] / 1.25).abs() < 1e-5,
                    "{i}: {after:?}"
                );
            }
            assert!((g.log_scales[i][0] - (g0.log_scales[i][0] - 1.25f32.ln())).abs() < 1e-6);
            // The reference formula misses the camera-frame position by a visible amount.
            let r = new.apply(reference_mean(g0.means[i].map(f64::from), &m));
            let d = (0..3)
                .map(|k| (r[k] - before[i][k] / 1.25).powi(2))
                .sum::<f64>();
            worst_ref = worst_ref.max(d.sqrt());
        }
        assert!(worst_ref > 0.05, "reference formula error {worst_ref}");
    }

    #[test]
    fn rigid_update_reproduces_the_render_from_the_moved_keyframe() {
        let (mut g, cam) = small_scene(0);
        let (old, new) = moved_pose();
        // Flat, rotated Gaussians so that the rotation update is visible.
        for (i, q) in g.rotations.iter_mut().enumerate() {
            let a = 0.3 + 0.01 * i as f64;
            let h = rot_to_quat_wxyz(&rot([1.0, 0.5, -0.2], a));
            *q = h.map(|v| v as f32);
        }
        for s in &mut g.log_scales {
            s[2] = s[0] - 2.0;
        }
        let opts = RenderOptions::default();
        let before = forward(&g, &cam_of(&cam, &old), &opts).unwrap().0;
        let m = AnchorMotion {
            old,
            new,
            scale: 1.0,
        };
        let mut ours = g.clone();
        deform(&mut ours, &BTreeMap::from([(0, m)])).unwrap();
        let after = forward(&ours, &cam_of(&cam, &new), &opts).unwrap().0;
        let max_diff = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max)
        };
        let d = max_diff(&before.color, &after.color);
        assert!(d < 2e-3, "render changed by {d}");
        // The reference quaternion convention (wxyz read as xyzw): the render changes.
        let mut refq = g.clone();
        deform(&mut refq, &BTreeMap::from([(0, m)])).unwrap();
        let r = rot_to_quat_wxyz(&{
            let mut r = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    r[i][j] = (0..3).map(|l| new.rot[l][i] * old.rot[l][j]).sum();
                }
            }
            r
        });
        for (q, q0) in refq.rotations.iter_mut().zip(&g.rotations) {
            // Stored wxyz taken as xyzw, multiplied as xyzw, written back as is.
            // The stored (w, x, y, z) read as lietorch's (x, y, z, w): the quaternion whose
            // wxyz form is (z, w, x, y); the product is written back in xyzw order and read
            // later as wxyz.
            let b = q0.map(f64::from);
            let prod = quat_mul_wxyz(r, [b[3], b[0], b[1], b[2]]);
            *q = [prod[1], prod[2], prod[3], prod[0]].map(|v| v as f32);
        }
        let wrong = forward(&refq, &cam_of(&cam, &new), &opts).unwrap().0;
        let dr = max_diff(&before.color, &wrong.color);
        assert!(
            dr > 0.05,
            "reference convention changed the render by only {dr}"
        );
    }

    #[test]
    fn each_gaussian_follows_its_own_anchor_after_densification_reorders_storage() {
        // Two keyframes; densification appended a clone of a keyframe-0 Gaussian after the
        // keyframe-1 ones (storage no longer grouped by anchor).
        let (mut g, _) = small_scene(0);
        g.retain(&(0..g.len()).map(|i| i < 4).collect::<Vec<_>>());
        g.anchors = vec![0, 0, 1, 1];
        let clone = Gaussians {
            means: vec![g.means[0]],
            rotations: vec![g.rotations[0]],
            log_scales: vec![g.log_scales[0]],
            opacity_logits: vec![g.opacity_logits[0]],
            colors: vec![g.colors[0]],
            anchors: vec![0],
        };
        g.extend(clone);
        let (old, new) = moved_pose();
        let motions = BTreeMap::from([
            (
                0,
                AnchorMotion {
                    old,
                    new,
                    scale: 1.0,
                },
            ),
            (
                1,
                AnchorMotion {
                    old: RigidCw::IDENTITY,
                    new: RigidCw::IDENTITY,
                    scale: 1.0,
                },
            ),
        ]);
        let g0 = g.clone();
        deform(&mut g, &motions).unwrap();
        // The clone (index 4) moved exactly like its original (index 0).
        for k in 0..3 {
            assert!((g.means[4][k] - g.means[0][k]).abs() < 1e-6);
        }
        // The keyframe-1 Gaussians did not move.
        assert_eq!(g.means[2], g0.means[2]);
        assert_eq!(g.means[3], g0.means[3]);
        // The reference's lookup: a keyframe-major list of (keyframe, gaussian) matches, whose
        // keyframe column is applied in storage order.
        let mut pairs: Vec<(u32, usize)> = (0..g0.len()).map(|i| (g0.anchors[i], i)).collect();
        pairs.sort();
        let reference_mean_of = |i: usize| {
            let m = &motions[&pairs[i].0];
            reference_mean(g0.means[i].map(f64::from), m).map(|v| v as f32)
        };
        // Index 2 (anchored to keyframe 1, which did not move) gets keyframe 0's motion.
        let d: f32 = (0..3)
            .map(|k| (reference_mean_of(2)[k] - g0.means[2][k]).abs())
            .sum();
        assert!(d > 0.01, "reference lookup moved index 2 by {d}");
    }

    #[test]
    fn bad_motions_are_refused_and_unmoved_anchors_untouched() {
        let (mut g, _) = small_scene(5);
        let g0 = g.clone();
        let m = AnchorMotion {
            old: RigidCw::IDENTITY,
            new: RigidCw {
                t: [f64::NAN, 0.0, 0.0],
                ..RigidCw::IDENTITY
            },
            scale: 1.0,
        };
        assert!(deform(&mut g, &BTreeMap::from([(5, m)])).is_err());
        let bad_scale = AnchorMotion {
            scale: 0.0,
            ..AnchorMotion {
                old: RigidCw::IDENTITY,
                new: RigidCw::IDENTITY,
                scale: 1.0,
            }
        };
        assert!(deform(&mut g, &BTreeMap::from([(5, bad_scale)])).is_err());
        assert_eq!(g, g0);
        let (old, new) = moved_pose();
        let other = AnchorMotion {
            old,
            new,
            scale: 2.0,
        };
        assert_eq!(deform(&mut g, &BTreeMap::from([(6, other)])).unwrap(), 0);
        assert_eq!(g, g0);
    }

    #[test]
    fn quaternion_helpers_agree_with_matrices() {
        let a = rot([0.3, -1.0, 0.2], 0.7);
        let b = rot([1.0, 0.1, 0.4], -1.1);
        let qa = rot_to_quat_wxyz(&a);
        let qb = rot_to_quat_wxyz(&b);
        let qab = quat_mul_wxyz(qa, qb);
        let ab: [[f64; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..3).map(|l| a[i][l] * b[l][j]).sum())
        });
        let m = crate::cpu::math::quat_to_rot(qab.map(|v| v as f32));
        for i in 0..3 {
            for j in 0..3 {
                assert!((m[i][j] as f64 - ab[i][j]).abs() < 1e-6);
            }
        }
    }
}
