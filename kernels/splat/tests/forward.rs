//! Forward pass against an independent brute-force renderer, unbiased depth on a plane and a
//! sphere, determinism and garbage-input fuzzing.
#![allow(clippy::needless_range_loop)]

mod common;

use common::{camera, random_scene, world_point};
use hislam_splat::cpu::forward;
use hislam_splat::{Gaussians, RenderCamera, RenderOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

type V = [f64; 3];

fn mv(m: &[[f64; 3]; 3], v: V) -> V {
    std::array::from_fn(|i| (0..3).map(|k| m[i][k] * v[k]).sum())
}

fn dotd(a: V, b: V) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Brute force in f64: every Gaussian at every pixel, in z order, no tiles. The RaDe-GS depth
/// slope comes from a numerical derivative of the exact ray/plane intersection distance
/// `‖r‖ (t·n) / (r·n)` with the conjugate plane normal `n = Σ_c⁻¹ t`. `dil` (px²) is added to
/// the diagonal of the 2D covariance (INRIA's low-pass filter) after the degenerate-Gaussian cull.
fn brute_force(g: &Gaussians, cam: &RenderCamera, dil: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let wr: [[f64; 3]; 3] = cam.rot_cw.map(|r| r.map(|v| v as f64));
    let (fx, fy, cx, cy) = (cam.fx as f64, cam.fy as f64, cam.cx as f64, cam.cy as f64);
    struct P {
        m: [f64; 2],
        conic: [f64; 3],
        o: f64,
        c: V,
        z: f64,
        l: f64,
        rho: [f64; 2],
    }
    let mut ps = Vec::new();
    for i in 0..g.len() {
        let mu = g.means[i].map(|v| v as f64);
        let t0 = mv(&wr, mu);
        let t: V = std::array::from_fn(|k| t0[k] + cam.t_cw[k] as f64);
        if t[2] <= 0.2 {
            continue;
        }
        let q = g.rotations[i].map(|v| v as f64);
        let qn = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
        let [qw, qx, qy, qz] = q.map(|v| v / qn);
        let r = [
            [
                1.0 - 2.0 * (qy * qy + qz * qz),
                2.0 * (qx * qy - qw * qz),
                2.0 * (qx * qz + qw * qy),
            ],
            [
                2.0 * (qx * qy + qw * qz),
                1.0 - 2.0 * (qx * qx + qz * qz),
                2.0 * (qy * qz - qw * qx),
            ],
            [
                2.0 * (qx * qz - qw * qy),
                2.0 * (qy * qz + qw * qx),
                1.0 - 2.0 * (qx * qx + qy * qy),
            ],
        ];
        let s = g.log_scales[i].map(|v| (v as f64).exp());
        // Camera-frame covariance and precision.
        let rc: [[f64; 3]; 3] = std::array::from_fn(|a| {
            std::array::from_fn(|b| (0..3).map(|k| wr[a][k] * r[k][b]).sum())
        });
        let cov: [[f64; 3]; 3] = std::array::from_fn(|a| {
            std::array::from_fn(|b| (0..3).map(|k| rc[a][k] * s[k] * s[k] * rc[b][k]).sum())
        });
        let prec: [[f64; 3]; 3] = std::array::from_fn(|a| {
            std::array::from_fn(|b| (0..3).map(|k| rc[a][k] / (s[k] * s[k]) * rc[b][k]).sum())
        });
        let limx = 1.3 * w as f64 / (2.0 * fx);
        let limy = 1.3 * h as f64 / (2.0 * fy);
        let ux = (t[0] / t[2]).clamp(-limx, limx);
        let uy = (t[1] / t[2]).clamp(-limy, limy);
        let j = [
            [fx / t[2], 0.0, -fx * ux / t[2]],
            [0.0, fy / t[2], -fy * uy / t[2]],
        ];
        let jc = |a: usize, b: usize| -> f64 {
            (0..3)
                .map(|k| (0..3).map(|l| j[a][k] * cov[k][l] * j[b][l]).sum::<f64>())
                .sum()
        };
        let (ca, cb, cc) = (jc(0, 0), jc(0, 1), jc(1, 1));
        if ca * cc - cb * cb <= 1e-6 {
            continue;
        }
        let (ca, cc) = (ca + dil, cc + dil);
        let det = ca * cc - cb * cb;
        let o = 1.0 / (1.0 + (-(g.opacity_logits[i] as f64)).exp())
            * (det / (det + 1e-6) + 1e-6).sqrt();
        let n = mv(&prec, t);
        let dist_at = |px: f64, py: f64| -> f64 {
            let rr = [(px - cx) / fx, (py - cy) / fy, 1.0];
            dotd(rr, rr).sqrt() * dotd(t, n) / dotd(rr, n)
        };
        let m = [fx * t[0] / t[2] + cx, fy * t[1] / t[2] + cy];
        let e = 1e-3;
        let rho = [
            -(dist_at(m[0] + e, m[1]) - dist_at(m[0] - e, m[1])) / (2.0 * e),
            -(dist_at(m[0], m[1] + e) - dist_at(m[0], m[1] - e)) / (2.0 * e),
        ];
        ps.push(P {
            m,
            conic: [cc / det, -cb / det, ca / det],
            o,
            c: g.colors[i].map(|v| (v as f64).max(0.0)),
            z: t[2],
            l: dotd(t, t).sqrt(),
            rho,
        });
    }
    ps.sort_by(|a, b| a.z.total_cmp(&b.z));
    let mut col = vec![0.0; 3 * w * h];
    let mut alpha = vec![0.0; w * h];
    let mut depth = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let (mut t, mut a, mut d) = (1.0f64, 0.0, 0.0);
            let mut c = [0.0; 3];
            for p in &ps {
                let dx = p.m[0] - x as f64;
                let dy = p.m[1] - y as f64;
                let power =
                    -0.5 * (p.conic[0] * dx * dx + p.conic[2] * dy * dy) - p.conic[1] * dx * dy;
                if power > 0.0 {
                    continue;
                }
                let al = (p.o * power.exp()).min(0.99);
                if al < 1.0 / 255.0 {
                    continue;
                }
                if t * (1.0 - al) < 1e-4 {
                    break;
                }
                for k in 0..3 {
                    c[k] += p.c[k] * al * t;
                }
                a += al * t;
                d += (p.l + p.rho[0] * dx + p.rho[1] * dy) * al * t;
                t *= 1.0 - al;
            }
            let k = y * w + x;
            col[3 * k..3 * k + 3].copy_from_slice(&c);
            alpha[k] = a;
            let lp =
                ((((x as f64 - cx) / fx).powi(2)) + ((y as f64 - cy) / fy).powi(2) + 1.0).sqrt();
            depth[k] = if a > 0.0 { d / lp / a } else { 0.0 };
        }
    }
    (col, alpha, depth)
}

#[test]
fn forward_matches_brute_force() {
    // INRIA's 0.3 px² low-pass dilation (the default) and none (the HI-SLAM2 reference).
    for dil in [0.3f32, 0.0] {
        forward_matches_brute_force_with(dil);
    }
}

fn forward_matches_brute_force_with(dil: f32) {
    let cam = camera(70, 45);
    let g = random_scene(7, 400, &cam, 1.0, 5.0, 0.04);
    let opts = RenderOptions {
        dilation_px2: dil,
        ..RenderOptions::default()
    };
    let (out, _) = forward(&g, &cam, &opts).unwrap();
    let (col, alpha, depth) = brute_force(&g, &cam, dil as f64);
    let mut worst = [0.0f64; 3];
    let mut bad = 0;
    for k in 0..alpha.len() {
        let ec = (0..3)
            .map(|c| (out.color[3 * k + c] as f64 - col[3 * k + c]).abs())
            .fold(0.0, f64::max);
        let ea = (out.alpha[k] as f64 - alpha[k]).abs();
        let ed = if alpha[k] > 0.3 {
            (out.depth[k] as f64 - depth[k]).abs() / depth[k]
        } else {
            0.0
        };
        if ec > 1e-3 || ea > 1e-3 || ed > 1e-3 {
            bad += 1;
        }
        worst = [worst[0].max(ec), worst[1].max(ea), worst[2].max(ed)];
    }
    let hit = alpha.iter().filter(|a| **a > 0.3).count();
    assert!(
        hit > alpha.len() / 2,
        "scene too sparse: {hit} covered pixels"
    );
    // Pixels on an alpha threshold (1/255, T cut-off) can flip between f32 and f64: allow 0.2%.
    assert!(
        bad * 500 <= alpha.len(),
        "{bad} pixels differ; worst colour/alpha/rel-depth {worst:?}"
    );
    println!("worst colour/alpha/rel-depth error {worst:?}, {bad} pixels above 1e-3");
}

#[test]
fn forward_is_deterministic() {
    let cam = camera(96, 64);
    let g = random_scene(3, 2000, &cam, 0.5, 6.0, 0.01);
    let (a, _) = forward(&g, &cam, &RenderOptions::default()).unwrap();
    let (b, _) = forward(&g, &cam, &RenderOptions::default()).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.color), bits(&b.color));
    assert_eq!(bits(&a.depth), bits(&b.depth));
    assert_eq!(bits(&a.alpha), bits(&b.alpha));
    assert_eq!(bits(&a.normal), bits(&b.normal));
}

fn quat_z_to(n: [f32; 3]) -> [f32; 4] {
    // Rotation taking local z to n.
    let axis = [-n[1], n[0], 0.0];
    let s = (axis[0] * axis[0] + axis[1] * axis[1]).sqrt();
    let ang = n[2].clamp(-1.0, 1.0).acos();
    if s < 1e-9 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    let h = 0.5 * ang;
    [h.cos(), axis[0] / s * h.sin(), axis[1] / s * h.sin(), 0.0]
}

fn identity_cam(w: u32, h: u32, f: f32) -> RenderCamera {
    RenderCamera {
        width: w,
        height: h,
        fx: f,
        fy: f,
        cx: (w as f32 - 1.0) / 2.0,
        cy: (h as f32 - 1.0) / 2.0,
        rot_cw: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t_cw: [0.0; 3],
    }
}

fn push_disc(g: &mut Gaussians, p: [f32; 3], n: [f32; 3], r: f32) {
    g.means.push(p);
    g.rotations.push(quat_z_to(n));
    g.log_scales.push([r.ln(), r.ln(), 1e-4f32.ln()]);
    g.opacity_logits.push(4.0);
    g.colors.push([0.5; 3]);
    g.anchors.push(0);
}

#[test]
fn unbiased_depth_on_a_tilted_plane() {
    let cam = identity_cam(64, 48, 60.0);
    let n = {
        let (a, b) = (0.5f32, 0.3f32);
        [a.sin() * b.cos(), b.sin(), -a.cos() * b.cos()]
    };
    let c = [0.0, 0.0, 3.0f32];
    let e1 = {
        let v = [n[2], 0.0, -n[0]];
        let l = (v[0] * v[0] + v[2] * v[2]).sqrt();
        [v[0] / l, 0.0, v[2] / l]
    };
    let e2 = [
        n[1] * e1[2] - n[2] * e1[1],
        n[2] * e1[0] - n[0] * e1[2],
        n[0] * e1[1] - n[1] * e1[0],
    ];
    let mut g = Gaussians::default();
    let step = 0.05;
    for i in -60..=60 {
        for j in -60..=60 {
            let (a, b) = (i as f32 * step, j as f32 * step);
            let p = std::array::from_fn(|k| c[k] + a * e1[k] + b * e2[k]);
            push_disc(&mut g, p, n, step);
        }
    }
    // The unbiased depth of the reference rasterizer, without the low-pass dilation (which
    // widens the footprint of each disc beyond its plane and so blurs depth at the 1e-3 level).
    let opts = RenderOptions {
        dilation_px2: 0.0,
        ..RenderOptions::default()
    };
    let (out, _) = forward(&g, &cam, &opts).unwrap();
    let mut worst = 0.0f32;
    let mut worst_biased = 0.0f32;
    let cn = c[0] * n[0] + c[1] * n[1] + c[2] * n[2];
    for y in 4..44 {
        for x in 4..60 {
            let k = y * 64 + x;
            let r = [
                (x as f32 - cam.cx) / cam.fx,
                (y as f32 - cam.cy) / cam.fy,
                1.0,
            ];
            let z = cn / (r[0] * n[0] + r[1] * n[1] + r[2] * n[2]);
            assert!(out.alpha[k] > 0.99, "plane must cover pixel {x},{y}");
            worst = worst.max((out.depth[k] - z).abs());
            // Centre-depth ("biased") rendering of the same discs differs by up to half the
            // depth range of a disc's footprint.
            worst_biased =
                worst_biased.max((step * (n[0] * n[0] + n[1] * n[1]).sqrt() / n[2].abs()) * 0.5);
        }
    }
    println!("plane: worst depth error {worst} m (biased scale {worst_biased} m)");
    assert!(worst < 2e-3, "plane depth error {worst} m at 3 m");
    // Normals of the rendered depth agree with the plane normal (pointing at the camera).
    let k = 24 * 64 + 32;
    let dotn =
        out.normal[3 * k] * n[0] + out.normal[3 * k + 1] * n[1] + out.normal[3 * k + 2] * n[2];
    assert!(
        dotn > 0.999,
        "normal {:?} vs {n:?}",
        &out.normal[3 * k..3 * k + 3]
    );
}

#[test]
fn unbiased_depth_on_a_sphere() {
    let cam = identity_cam(64, 64, 70.0);
    let c = [0.0, 0.0, 4.0f32];
    let rad = 1.0f32;
    let mut g = Gaussians::default();
    let n_pts = 6000;
    for i in 0..n_pts {
        // Fibonacci sphere, keep the half facing the camera.
        let y = 1.0 - 2.0 * (i as f32 + 0.5) / n_pts as f32;
        let rr = (1.0 - y * y).sqrt();
        let phi = i as f32 * 2.399_963;
        let d = [rr * phi.cos(), y, rr * phi.sin()];
        if d[2] > 0.0 {
            continue;
        }
        let p = std::array::from_fn(|k| c[k] + rad * d[k]);
        push_disc(&mut g, p, d, 0.03);
    }
    // The unbiased depth of the reference rasterizer, without the low-pass dilation (which
    // widens the footprint of each disc beyond its plane and so blurs depth at the 1e-3 level).
    let opts = RenderOptions {
        dilation_px2: 0.0,
        ..RenderOptions::default()
    };
    let (out, _) = forward(&g, &cam, &opts).unwrap();
    let mut worst = 0.0f32;
    let mut count = 0;
    for y in 0..64 {
        for x in 0..64 {
            let r = [
                (x as f32 - cam.cx) / cam.fx,
                (y as f32 - cam.cy) / cam.fy,
                1.0,
            ];
            // Ray z*r hits |z r - c| = rad.
            let a = r[0] * r[0] + r[1] * r[1] + 1.0;
            let b = -2.0 * (r[0] * c[0] + r[1] * c[1] + r[2] * c[2]);
            let cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2] - rad * rad;
            let disc = b * b - 4.0 * a * cc;
            // Stay away from the silhouette, where discs seen edge-on dominate.
            let pr = ((x as f32 - cam.cx).powi(2) + (y as f32 - cam.cy).powi(2)).sqrt();
            if disc < 0.0 || pr > 12.0 {
                continue;
            }
            let z = (-b - disc.sqrt()) / (2.0 * a);
            let k = y * 64 + x;
            assert!(out.alpha[k] > 0.9, "sphere must cover pixel {x},{y}");
            worst = worst.max((out.depth[k] - z).abs());
            count += 1;
        }
    }
    println!("sphere: worst depth error {worst} m over {count} pixels");
    assert!(count > 400);
    assert!(worst < 3e-3, "sphere depth error {worst} m at 3 m");
}

#[test]
fn garbage_inputs_give_finite_outputs() {
    let cam = camera(40, 30);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let specials = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.0,
        -0.0,
        1e30,
        -1e30,
        1e-30,
        f32::MAX,
        f32::MIN_POSITIVE,
    ];
    for round in 0..20 {
        let mut g = random_scene(100 + round, 200, &cam, 0.1, 8.0, 0.02);
        for _ in 0..60 {
            let i = rng.random_range(0..g.len());
            let v = specials[rng.random_range(0..specials.len())];
            match rng.random_range(0..5) {
                0 => g.means[i][rng.random_range(0..3)] = v,
                1 => g.rotations[i][rng.random_range(0..4)] = v,
                2 => g.log_scales[i][rng.random_range(0..3)] = v,
                3 => g.opacity_logits[i] = v,
                _ => g.colors[i][rng.random_range(0..3)] = v,
            }
        }
        if round % 4 == 0 {
            g.rotations[0] = [0.0; 4];
        }
        let (out, _) = forward(&g, &cam, &RenderOptions::default()).unwrap();
        assert!(
            out.color
                .iter()
                .chain(&out.depth)
                .chain(&out.alpha)
                .chain(&out.normal)
                .all(|v| v.is_finite())
        );
    }
    // Malformed inputs are errors, not panics.
    let mut g = random_scene(1, 10, &cam, 1.0, 2.0, 0.02);
    g.colors.pop();
    assert!(forward(&g, &cam, &RenderOptions::default()).is_err());
    let g = random_scene(1, 10, &cam, 1.0, 2.0, 0.02);
    let mut bad = cam;
    bad.fx = f32::NAN;
    assert!(forward(&g, &bad, &RenderOptions::default()).is_err());
    bad = cam;
    bad.width = 0;
    assert!(forward(&g, &bad, &RenderOptions::default()).is_err());
}

#[test]
fn pixel_convention_centres_at_integers() {
    // A small bright Gaussian whose mean projects exactly onto pixel (10, 7) must peak there.
    let cam = identity_cam(24, 16, 30.0);
    let z = 2.0;
    let p = world_point(&cam, (10.0 - cam.cx) / cam.fx, (7.0 - cam.cy) / cam.fy, z);
    let mut g = Gaussians::default();
    g.means.push(p);
    g.rotations.push([1.0, 0.0, 0.0, 0.0]);
    g.log_scales.push([(0.02f32).ln(); 3]);
    g.opacity_logits.push(0.0);
    g.colors.push([1.0; 3]);
    g.anchors.push(0);
    let (out, _) = forward(&g, &cam, &RenderOptions::default()).unwrap();
    let k = 7 * 24 + 10;
    assert!(
        (out.alpha[k] - 0.5).abs() < 1e-4,
        "alpha at the mean {}",
        out.alpha[k]
    );
    assert!(
        (out.alpha[k - 1] - out.alpha[k + 1]).abs() < 1e-5,
        "symmetric left/right"
    );
    assert!(
        (out.alpha[k - 24] - out.alpha[k + 24]).abs() < 1e-5,
        "symmetric up/down"
    );
}
