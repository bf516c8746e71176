//! Loader of the 20-frame Replica room0 excerpt for tests and examples (shared data, never
//! copied into the repo). Images are box-downsampled by an integer factor.
#![allow(dead_code)]

use std::path::PathBuf;

use hislam_splat::RenderCamera;
use hislam_splat::train::TrainView;

/// `<workspace>/../shared/data/replica_room0_20`, or `$HISLAM_DATA/replica_room0_20`.
pub fn replica_dir() -> PathBuf {
    let base = std::env::var_os("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    let dir = base.join("replica_room0_20");
    assert!(
        dir.join("traj.txt").is_file(),
        "Replica data missing at {} (set HISLAM_DATA to the shared data folder)",
        dir.display()
    );
    dir
}

/// Views `frames` at 1200x680 / `factor`, with GT poses (traj.txt: camera-to-world, OpenCV axes)
/// and GT depth (PNG / 6553.5 m). Downsampled pixel `x` is centred on full-res `f x + (f-1)/2`;
/// a depth block with an invalid or a >2% spread sample is invalid.
pub fn load_views(frames: &[usize], factor: usize) -> Vec<TrainView> {
    let dir = replica_dir();
    let traj = std::fs::read_to_string(dir.join("traj.txt")).expect("read traj.txt");
    let poses: Vec<Vec<f64>> = traj
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            l.split_whitespace()
                .map(|v| v.parse().expect("traj.txt number"))
                .collect()
        })
        .collect();
    let f = factor;
    let (fw, fh) = (1200usize, 680usize);
    let (w, h) = (fw / f, fh / f);
    let off = (f as f32 - 1.0) / 2.0;
    frames
        .iter()
        .map(|&i| {
            let p = &poses[i];
            assert_eq!(p.len(), 16, "traj.txt line {}", i + 1);
            // T_cw = inverse of camera-to-world.
            let mut rot = [[0.0f32; 3]; 3];
            let mut t = [0.0f32; 3];
            for r in 0..3 {
                for c in 0..3 {
                    rot[r][c] = p[c * 4 + r] as f32;
                }
            }
            for r in 0..3 {
                t[r] = -(0..3).map(|c| p[c * 4 + r] * p[c * 4 + 3]).sum::<f64>() as f32;
            }
            let rgb_path = dir.join(format!("results/frame{i:06}.jpg"));
            let img = image::open(&rgb_path)
                .unwrap_or_else(|e| panic!("{}: {e}", rgb_path.display()))
                .to_rgb8();
            let dpath = dir.join(format!("results/depth{i:06}.png"));
            let dimg = image::open(&dpath)
                .unwrap_or_else(|e| panic!("{}: {e}", dpath.display()))
                .to_luma16();
            assert_eq!((img.width() as usize, img.height() as usize), (fw, fh));
            let mut rgb = vec![0.0f32; 3 * w * h];
            let mut depth = vec![0.0f32; w * h];
            for y in 0..h {
                for x in 0..w {
                    let mut acc = [0.0f32; 3];
                    let (mut dmin, mut dmax, mut dsum) = (f32::INFINITY, 0.0f32, 0.0f32);
                    for dy in 0..f {
                        for dx in 0..f {
                            let px = img.get_pixel((f * x + dx) as u32, (f * y + dy) as u32);
                            for c in 0..3 {
                                acc[c] += px[c] as f32 / 255.0;
                            }
                            let d = dimg.get_pixel((f * x + dx) as u32, (f * y + dy) as u32)[0]
                                as f32
                                / 6553.5;
                            dmin = dmin.min(d);
                            dmax = dmax.max(d);
                            dsum += d;
                        }
                    }
                    let k = y * w + x;
                    for c in 0..3 {
                        rgb[3 * k + c] = acc[c] / (f * f) as f32;
                    }
                    depth[k] = if dmin > 0.0 && dmax - dmin <= 0.02 * dmin {
                        dsum / (f * f) as f32
                    } else {
                        0.0
                    };
                }
            }
            TrainView {
                camera: RenderCamera {
                    width: w as u32,
                    height: h as u32,
                    fx: 600.0 / f as f32,
                    fy: 600.0 / f as f32,
                    cx: (599.5 - off) / f as f32,
                    cy: (339.5 - off) / f as f32,
                    rot_cw: rot,
                    t_cw: t,
                },
                rgb,
                depth: Some(depth),
                normal_prior: None,
            }
        })
        .collect()
}
