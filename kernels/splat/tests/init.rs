//! RGB-D initialisation: back-projection matches the renderer's pixel convention, kNN scales
//! match a brute-force search, seeded subsets are reproducible.
#![allow(clippy::needless_range_loop)]

mod common;

use hislam_splat::RenderOptions;
use hislam_splat::cpu::forward;
use hislam_splat::init::{InitOptions, MAX_RING, init_from_rgbd, knn3_mean_sq};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn knn_matches_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pts: Vec<[f32; 3]> = (0..1500)
        .map(|_| {
            let (u, v): (f32, f32) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            [u, v, 2.0 + 0.3 * u * v + rng.random_range(-0.01..0.01)]
        })
        .collect();
    let cell = 0.05;
    let fast = knn3_mean_sq(&pts, cell);
    for (i, p) in pts.iter().enumerate() {
        let mut d: Vec<f32> = pts
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, q)| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
            .collect();
        d.sort_by(f32::total_cmp);
        if d[2] <= (MAX_RING as f32 * cell).powi(2) {
            let want = (d[0] + d[1] + d[2]) / 3.0;
            assert!(
                (fast[i] - want).abs() <= 1e-6 * want.max(1e-6),
                "point {i}: {} vs {want}",
                fast[i]
            );
        }
    }
}

#[test]
fn init_reprojects_onto_its_pixels() {
    let cam = common::camera(40, 30);
    let (w, h) = (40usize, 30usize);
    let depth: Vec<f32> = (0..w * h)
        .map(|k| {
            if k % 7 == 0 {
                0.0
            } else {
                2.0 + (k % w) as f32 * 0.01
            }
        })
        .collect();
    let rgb: Vec<f32> = (0..3 * w * h).map(|k| (k % 11) as f32 / 11.0).collect();
    let opts = InitOptions {
        downsample: 1,
        ..InitOptions::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let g = init_from_rgbd(&rgb, &depth, &cam, &opts, 4, &mut rng).unwrap();
    assert_eq!(g.len(), depth.iter().filter(|d| **d > 0.0).count());
    assert!(g.anchors.iter().all(|a| *a == 4));
    // Each Gaussian projects back to the pixel it came from (pixel-centre convention).
    let proj = |p: [f32; 3]| {
        let r = cam.rot_cw;
        let t: Vec<f32> = (0..3)
            .map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + cam.t_cw[i])
            .collect();
        [
            cam.fx * t[0] / t[2] + cam.cx,
            cam.fy * t[1] / t[2] + cam.cy,
            t[2],
        ]
    };
    let valid: Vec<usize> = (0..w * h).filter(|k| depth[*k] > 0.0).collect();
    for (i, &k) in valid.iter().enumerate() {
        let q = proj(g.means[i]);
        assert!((q[0] - (k % w) as f32).abs() < 1e-3 && (q[1] - (k / w) as f32).abs() < 1e-3);
        assert!((q[2] - depth[k]).abs() < 1e-4);
        assert_eq!(g.colors[i], [rgb[3 * k], rgb[3 * k + 1], rgb[3 * k + 2]]);
    }
    // Rendering the dense init reproduces the depth it came from.
    let (out, _) = forward(&g, &cam, &RenderOptions::default()).unwrap();
    let k = 15 * w + 20;
    assert!(
        (out.depth[k] - depth[k]).abs() < 0.02,
        "{} vs {}",
        out.depth[k],
        depth[k]
    );
    // Seeded subsets: same seed, same Gaussians; the size is 1/downsample of the valid pixels.
    let opts = InitOptions {
        downsample: 8,
        ..InitOptions::default()
    };
    let a = init_from_rgbd(
        &rgb,
        &depth,
        &cam,
        &opts,
        0,
        &mut ChaCha8Rng::seed_from_u64(9),
    )
    .unwrap();
    let b = init_from_rgbd(
        &rgb,
        &depth,
        &cam,
        &opts,
        0,
        &mut ChaCha8Rng::seed_from_u64(9),
    )
    .unwrap();
    assert_eq!(a, b);
    assert_eq!(a.len(), valid.len() / 8);
    assert!(init_from_rgbd(&rgb[1..], &depth, &cam, &opts, 0, &mut rng).is_err());
}
