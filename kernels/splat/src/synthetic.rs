//! Synthetic scenes for benchmarks: a reproducible "fog" of random Gaussians filling a camera's
//! view frustum, the scene of `benches/raster.rs` and `benches/raster_stages.rs` and the baseline
//! of `hislam bench splat`. Not a realistic map (every pixel sees ~100 semi-transparent Gaussians
//! of ~2 px standard deviation at 616x344 and 200k Gaussians); a fitted map is the realistic case.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::types::{Gaussians, OutputGrads, RenderCamera};

/// The benchmark camera the scene was designed for: 616x344 px, fx = fy = 560 px, at the origin
/// looking down +z (identity `T_cw`).
pub fn bench_camera() -> RenderCamera {
    RenderCamera {
        width: 616,
        height: 344,
        fx: 560.0,
        fy: 560.0,
        cx: 307.5,
        cy: 171.5,
        rot_cw: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t_cw: [0.0; 3],
    }
}

/// `n` random Gaussians (ChaCha8 seeded by `seed`) in the view of `cam` taken at the origin
/// looking down +z: camera-frame depth z uniform in 1..10 m, the image-plane position uniform
/// over the image of [`bench_camera`] scaled to `cam`'s size and focal length, log-scales
/// `ln(0.004 z · 560 / fx) ± 0.5` (about 2.2 px standard deviation, for any focal length),
/// random unnormalised wxyz rotations, opacity logits in -2..2, colours in 0..1, anchor 0.
/// The points are in the camera frame: render them with the identity pose of `cam`.
/// For [`bench_camera`] this is bit for bit the scene the kernel benchmarks have always used.
pub fn random_scene(n: usize, seed: u64, cam: &RenderCamera) -> Gaussians {
    let hu = 0.55 * (cam.width as f32 / 616.0) * (560.0 / cam.fx);
    let hv = 0.31 * (cam.height as f32 / 344.0) * (560.0 / cam.fy);
    let s = 0.004 * (560.0 / cam.fx);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::default();
    for _ in 0..n {
        let z: f32 = rng.random_range(1.0..10.0);
        let u = rng.random_range(-hu..hu);
        let v = rng.random_range(-hv..hv);
        g.means.push([u * z, v * z, z]);
        g.rotations
            .push(std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
        g.log_scales.push(std::array::from_fn(|_| {
            (s * z).ln() + rng.random_range(-0.5..0.5)
        }));
        g.opacity_logits.push(rng.random_range(-2.0..2.0));
        g.colors
            .push(std::array::from_fn(|_| rng.random_range(0.0..1.0)));
        g.anchors.push(0);
    }
    g
}

/// Output gradients for timing a backward pass over `n_pix` pixels: colour and depth uniform in
/// ±1e-3 (ChaCha8 seeded by `seed`), no alpha or normal gradients.
pub fn random_output_grads(n_pix: usize, seed: u64) -> OutputGrads {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    OutputGrads {
        color: (0..3 * n_pix)
            .map(|_| rng.random_range(-1e-3..1e-3))
            .collect(),
        depth: (0..n_pix).map(|_| rng.random_range(-1e-3..1e-3)).collect(),
        alpha: Vec::new(),
        normal: Vec::new(),
    }
}

/// A camera with `cam`'s size and intrinsics at the origin (identity `T_cw`), for
/// [`random_scene`].
pub fn at_origin(cam: &RenderCamera) -> RenderCamera {
    RenderCamera {
        rot_cw: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t_cw: [0.0; 3],
        ..*cam
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_scene_is_the_historic_one() {
        // The scene the benchmarks used before this module (inline copies in the benches).
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let g = random_scene(500, 7, &bench_camera());
        for i in 0..500 {
            let z: f32 = rng.random_range(1.0..10.0);
            let u = rng.random_range(-0.55f32..0.55);
            let v = rng.random_range(-0.31f32..0.31);
            assert_eq!(g.means[i], [u * z, v * z, z]);
            let r: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            assert_eq!(g.rotations[i], r);
            let ls: [f32; 3] =
                std::array::from_fn(|_| (0.004 * z).ln() + rng.random_range(-0.5..0.5));
            assert_eq!(g.log_scales[i], ls);
            assert_eq!(g.opacity_logits[i], rng.random_range(-2.0..2.0));
            let c: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.0..1.0));
            assert_eq!(g.colors[i], c);
        }
    }

    #[test]
    fn scene_fills_the_view_of_any_camera() {
        let mut cam = bench_camera();
        cam.width = 600;
        cam.height = 340;
        cam.fx = 300.0;
        cam.fy = 300.0;
        cam.cx = 299.5;
        cam.cy = 169.5;
        let g = random_scene(20_000, 3, &cam);
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for m in &g.means {
            xs.push(cam.fx * m[0] / m[2] + cam.cx);
            ys.push(cam.fy * m[1] / m[2] + cam.cy);
        }
        let span = |v: &[f32]| {
            let lo = v.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            (lo, hi)
        };
        let (x0, x1) = span(&xs);
        let (y0, y1) = span(&ys);
        assert!(
            x0 > -5.0 && x0 < 5.0 && x1 > 595.0 && x1 < 605.0,
            "{x0} {x1}"
        );
        assert!(
            y0 > -5.0 && y0 < 5.0 && y1 > 335.0 && y1 < 345.0,
            "{y0} {y1}"
        );
    }
}
