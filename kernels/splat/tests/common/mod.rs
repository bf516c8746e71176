//! Shared helpers of the integration tests: seeded random scenes and cameras.
#![allow(dead_code)]

pub mod replica;
pub mod threads;

use hislam_splat::{Gaussians, RenderCamera};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn camera(w: u32, h: u32) -> RenderCamera {
    // A slightly rotated, translated camera so the pose terms are exercised.
    let (a, b) = (0.1f32, -0.07f32);
    let rx = [
        [1.0, 0.0, 0.0],
        [0.0, a.cos(), -a.sin()],
        [0.0, a.sin(), a.cos()],
    ];
    let ry = [
        [b.cos(), 0.0, b.sin()],
        [0.0, 1.0, 0.0],
        [-b.sin(), 0.0, b.cos()],
    ];
    let mut r = [[0.0f32; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| rx[i][k] * ry[k][j]).sum();
        }
    }
    RenderCamera {
        width: w,
        height: h,
        fx: 0.9 * w as f32,
        fy: 0.9 * w as f32,
        cx: 0.5 * w as f32 - 0.3,
        cy: 0.5 * h as f32 + 0.2,
        rot_cw: r,
        t_cw: [0.05, -0.03, 0.1],
    }
}

/// World point that the camera sees at normalised image coords `(u, v)` and depth `z`.
pub fn world_point(cam: &RenderCamera, u: f32, v: f32, z: f32) -> [f32; 3] {
    let pc = [u * z - cam.t_cw[0], v * z - cam.t_cw[1], z - cam.t_cw[2]];
    let r = cam.rot_cw;
    [
        r[0][0] * pc[0] + r[1][0] * pc[1] + r[2][0] * pc[2],
        r[0][1] * pc[0] + r[1][1] * pc[1] + r[2][1] * pc[2],
        r[0][2] * pc[0] + r[1][2] * pc[1] + r[2][2] * pc[2],
    ]
}

/// `n` random Gaussians in the camera's view, depths in `[zmin, zmax]`, pixel-ish sizes.
pub fn random_scene(
    seed: u64,
    n: usize,
    cam: &RenderCamera,
    zmin: f32,
    zmax: f32,
    size: f32,
) -> Gaussians {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::default();
    let hw = cam.width as f32 / (2.0 * cam.fx);
    let hh = cam.height as f32 / (2.0 * cam.fy);
    for _ in 0..n {
        let z = rng.random_range(zmin..zmax);
        let u = rng.random_range(-hw..hw);
        let v = rng.random_range(-hh..hh);
        g.means.push(world_point(cam, u, v, z));
        let q: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        g.rotations.push(q);
        let base = (size * z).ln();
        g.log_scales
            .push(std::array::from_fn(|_| base + rng.random_range(-0.7..0.7)));
        g.opacity_logits.push(rng.random_range(-2.0..3.0));
        g.colors
            .push(std::array::from_fn(|_| rng.random_range(0.0..1.0)));
        g.anchors.push(0);
    }
    g
}

/// Discs, Gaussians behind the camera or just past the near plane, sub-pixel Gaussians and,
/// with `needles`, needles (two scales 400x smaller than the third).
pub fn degenerate_scene(cam: &RenderCamera, needles: bool) -> Gaussians {
    let mut g = random_scene(5, 200, cam, 1.0, 3.0, 0.03);
    for i in 0..g.len() {
        match i % 5 {
            // Flat (a disc): one scale 1e-4 of the others.
            0 => g.log_scales[i][i % 3] -= 9.0,
            // Needle.
            1 if needles => {
                g.log_scales[i][0] -= 6.0;
                g.log_scales[i][1] -= 6.0;
            }
            // Behind the camera / just past the near plane.
            2 if i % 10 == 2 => g.means[i] = world_point(cam, 0.0, 0.0, -1.0),
            2 => g.means[i] = world_point(cam, 0.01, 0.02, 0.21),
            // Tiny (sub-pixel).
            3 => g.log_scales[i] = [-9.0; 3],
            _ => {}
        }
    }
    g
}
