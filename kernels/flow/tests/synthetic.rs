//! Synthetic image pairs with known motion.

use hislam_flow::{
    EtaParams, FlowParams, GrayImage, Pyramid, eta_from_weights, flow_between, flow_update,
    identity_coords,
};

/// Deterministic smooth random texture: a sum of sinusoids, intensity in about [0.1, 0.9].
struct Texture {
    waves: Vec<(f32, f32, f32, f32)>, // kx, ky, phase, amplitude
}

impl Texture {
    fn new(seed: u64) -> Self {
        let mut s = seed;
        let mut r = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        let waves = (0..40)
            .map(|_| {
                // Wavelengths 8-40 px: a real image at the tracking resolution has been low-passed
                // by the resize; much finer texture makes bilinear interpolation itself biased.
                let lambda = 8.0 + 32.0 * r();
                let th = std::f32::consts::TAU * r();
                let k = std::f32::consts::TAU / lambda;
                (
                    k * th.cos(),
                    k * th.sin(),
                    std::f32::consts::TAU * r(),
                    0.5 + r(),
                )
            })
            .collect();
        Self { waves }
    }

    fn at(&self, x: f32, y: f32) -> f32 {
        let v: f32 = self
            .waves
            .iter()
            .map(|(kx, ky, ph, a)| a * (kx * x + ky * y + ph).sin())
            .sum();
        0.5 + 0.4 * (v / 10.0).tanh()
    }

    /// Image of `f(x, y)` sampled at `map(x, y)`.
    fn render(&self, w: usize, h: usize, map: impl Fn(f32, f32) -> (f32, f32)) -> GrayImage {
        let mut d = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (sx, sy) = map(x as f32, y as f32);
                d.push(self.at(sx, sy));
            }
        }
        GrayImage::new(w, h, d).unwrap()
    }
}

const W: usize = 240;
const H: usize = 160;

/// Mean, 95th percentile and max error (full-res px) over interior coarse pixels whose mean weight
/// is > 0.5, and their count.
fn mean_err(
    res: &[[f32; 2]],
    wts: &[[f32; 2]],
    truth: impl Fn(usize, usize) -> [f32; 2],
    interior: usize,
) -> (f32, f32, f32, usize) {
    let (w, h) = (W / 8, H / 8);
    let mut errs = Vec::new();
    for v in interior..h - interior {
        for u in interior..w - interior {
            if wts[v * w + u][0] + wts[v * w + u][1] <= 1.0 {
                continue;
            }
            let t = truth(u, v);
            let r = res[v * w + u];
            errs.push(((r[0] - t[0]).powi(2) + (r[1] - t[1]).powi(2)).sqrt() * 8.0);
        }
    }
    errs.sort_by(f32::total_cmp);
    let n = errs.len();
    if n == 0 {
        return (f32::NAN, f32::NAN, f32::NAN, 0);
    }
    (
        errs.iter().sum::<f32>() / n as f32,
        errs[n * 95 / 100],
        errs[n - 1],
        n,
    )
}

#[test]
fn subpixel_translation_is_recovered() {
    let tex = Texture::new(7);
    let (dx, dy) = (2.3f32, -1.7f32); // full-res px
    let a = tex.render(W, H, |x, y| (x, y));
    let b = tex.render(W, H, |x, y| (x - dx, y - dy));
    let (pa, pb) = (Pyramid::new(&a).unwrap(), Pyramid::new(&b).unwrap());
    let c0 = identity_coords(H / 8, W / 8);
    let r = flow_update(&pa, &pb, &c0, &FlowParams::default()).unwrap();
    let (mean, p95, max, n) = mean_err(
        &r.target,
        &r.weight,
        |u, v| [u as f32 + dx / 8.0, v as f32 + dy / 8.0],
        1,
    );
    assert!(n > 400, "only {n} confident pixels");
    // The residual bias is the bilinear interpolation error of the target patch.
    assert!(
        mean < 0.05 && p95 < 0.1 && max < 0.3,
        "mean {mean} p95 {p95} max {max} full-res px"
    );
    let wmean: f32 =
        r.weight.iter().map(|w| w[0] + w[1]).sum::<f32>() / (2 * r.weight.len()) as f32;
    assert!(wmean > 0.6, "mean weight {wmean}");
}

#[test]
fn homography_is_recovered() {
    let tex = Texture::new(11);
    // b(x) = a(Hinv x): a mild homography (rotation 2 deg, zoom 3 %, perspective).
    let hm = |x: f32, y: f32| -> (f32, f32) {
        let (c, s) = (0.02f32.cos() * 1.03, 0.02f32.sin() * 1.03);
        let xn = c * x - s * y + 3.0;
        let yn = s * x + c * y - 2.0;
        let z = 1.0 + 2e-5 * x + 1e-5 * y;
        (xn / z, yn / z)
    };
    // Inverse by fixed-point iteration (to render b(x) = a(hm^-1(x))).
    let inv = |x: f32, y: f32| -> (f32, f32) {
        let (mut px, mut py) = (x, y);
        for _ in 0..50 {
            let (qx, qy) = hm(px, py);
            px += x - qx;
            py += y - qy;
        }
        (px, py)
    };
    let a = tex.render(W, H, |x, y| (x, y));
    let b = tex.render(W, H, inv);
    let (pa, pb) = (Pyramid::new(&a).unwrap(), Pyramid::new(&b).unwrap());
    let m = flow_between(&pa, &pb, 8, &FlowParams::motion_filter()).unwrap();
    let w = W / 8;
    let mut tgt = vec![[0.0f32; 2]; m.flow.len()];
    for (k, f) in m.flow.iter().enumerate() {
        tgt[k] = [(k % w) as f32 + f[0], (k / w) as f32 + f[1]];
    }
    let (mean, p95, max, n) = mean_err(
        &tgt,
        &m.weight,
        |u, v| {
            let (x, y) = hm(8.0 * u as f32, 8.0 * v as f32);
            [x / 8.0, y / 8.0]
        },
        1,
    );
    assert!(n > 400, "only {n} confident pixels");
    assert!(
        mean < 0.1 && p95 < 0.2 && max < 0.5,
        "mean {mean} p95 {p95} max {max} full-res px"
    );
}

fn pyr(img: &GrayImage) -> Pyramid {
    Pyramid::new(img).unwrap()
}

#[test]
fn flat_dark_and_blurred_regions_get_zero_weight() {
    let tex = Texture::new(3);
    // Left third textured, middle third flat grey, right third dark with faint noise-free texture.
    let img = |dx: f32| {
        tex.render(W, H, |x, y| (x - dx, y))
            .data
            .iter()
            .enumerate()
            .map(|(k, &v)| {
                let x = k % W;
                if x < W / 3 {
                    v
                } else if x < 2 * W / 3 {
                    0.5
                } else {
                    0.02 + 0.002 * (v - 0.5)
                }
            })
            .collect::<Vec<f32>>()
    };
    let a = GrayImage::new(W, H, img(0.0)).unwrap();
    let b = GrayImage::new(W, H, img(1.5)).unwrap();
    let r = flow_update(
        &pyr(&a),
        &pyr(&b),
        &identity_coords(H / 8, W / 8),
        &FlowParams::default(),
    )
    .unwrap();
    let w = W / 8;
    let mean_w = |u0: usize, u1: usize| {
        let mut s = 0.0;
        let mut n = 0;
        for v in 2..H / 8 - 2 {
            for u in u0..u1 {
                s += r.weight[v * w + u][0] + r.weight[v * w + u][1];
                n += 2;
            }
        }
        s / n as f32
    };
    assert!(
        mean_w(2, w / 3 - 2) > 0.6,
        "textured {}",
        mean_w(2, w / 3 - 2)
    );
    assert!(
        mean_w(w / 3 + 2, 2 * w / 3 - 2) < 1e-6,
        "flat {}",
        mean_w(w / 3 + 2, 2 * w / 3 - 2)
    );
    assert!(
        mean_w(2 * w / 3 + 2, w - 2) < 0.02,
        "dark {}",
        mean_w(2 * w / 3 + 2, w - 2)
    );

    // Heavy blur: a box blur of radius 12 px of the texture removes the gradients.
    let sharp = tex.render(W, H, |x, y| (x, y));
    let mut blur = sharp.clone();
    for _ in 0..3 {
        let d = blur.data.clone();
        for y in 0..H {
            for x in 0..W {
                let mut s = 0.0;
                for k in -12isize..=12 {
                    s += blur.at_clamped(x as isize + k, y as isize);
                }
                let _ = &d;
                blur.data[y * W + x] = s / 25.0;
            }
        }
        let d = blur.data.clone();
        for y in 0..H {
            for x in 0..W {
                let mut s = 0.0;
                for k in -12isize..=12 {
                    s += d[(y as isize + k).clamp(0, H as isize - 1) as usize * W + x];
                }
                blur.data[y * W + x] = s / 25.0;
            }
        }
    }
    let r = flow_update(
        &pyr(&blur),
        &pyr(&blur),
        &identity_coords(H / 8, W / 8),
        &FlowParams::default(),
    )
    .unwrap();
    let mw: f32 = r.weight.iter().map(|w| w[0] + w[1]).sum::<f32>() / (2 * r.weight.len()) as f32;
    assert!(mw < 0.1, "blurred image mean weight {mw}");
}

#[test]
fn out_of_image_targets_get_zero_weight_and_clamp_holds() {
    let tex = Texture::new(5);
    let a = pyr(&tex.render(W, H, |x, y| (x, y)));
    let (h, w) = (H / 8, W / 8);
    // Predictions pushed 40 coarse px to the right: nothing can be matched inside the image.
    let c1: Vec<[f32; 2]> = identity_coords(h, w)
        .iter()
        .map(|c| [c[0] + 40.0, c[1]])
        .collect();
    let r = flow_update(&a, &a, &c1, &FlowParams::default()).unwrap();
    for (k, (t, wt)) in r.target.iter().zip(&r.weight).enumerate() {
        let d = ((t[0] - c1[k][0]).powi(2) + (t[1] - c1[k][1]).powi(2)).sqrt();
        assert!(d <= 4.0 + 1e-4, "correction {d} exceeds the clamp");
        if t[0] * 8.0 > (W - 1) as f32 {
            assert_eq!(*wt, [0.0, 0.0]);
        }
    }
    // Every source pixel of the right half maps outside.
    assert!(
        r.weight
            .iter()
            .enumerate()
            .filter(|(k, _)| k % w > w / 2)
            .all(|(_, wt)| *wt == [0.0, 0.0])
    );
}

#[test]
fn deterministic_and_nan_free_on_garbage() {
    let mut s = 12345u64;
    let mut rnd = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut da: Vec<f32> = (0..W * H).map(|_| rnd()).collect();
    let db: Vec<f32> = (0..W * H).map(|_| rnd() * 1e6 - 5e5).collect();
    da[17] = f32::NAN;
    da[400] = f32::INFINITY;
    let a = pyr(&GrayImage::new(W, H, da).unwrap());
    let b = pyr(&GrayImage::new(W, H, db).unwrap());
    let (h, w) = (H / 8, W / 8);
    let mut c1 = identity_coords(h, w);
    c1[3] = [f32::NAN, 1.0];
    c1[5] = [f32::INFINITY, -1e30];
    c1[7] = [1e30, 1e30];
    let p = FlowParams::default();
    let r1 = flow_update(&a, &b, &c1, &p).unwrap();
    let r2 = flow_update(&a, &b, &c1, &p).unwrap();
    assert_eq!(r1, r2, "same input must give identical output");
    for (t, wt) in r1.target.iter().zip(&r1.weight) {
        assert!(t[0].is_finite() && t[1].is_finite());
        assert!((0.0..=1.0).contains(&wt[0]) && (0.0..=1.0).contains(&wt[1]));
    }
    assert_eq!(r1.weight[3], [0.0, 0.0]);
    assert_eq!(r1.weight[5], [0.0, 0.0]);
    let m1 = flow_between(&a, &b, 8, &FlowParams::motion_filter()).unwrap();
    let m2 = flow_between(&a, &b, 8, &FlowParams::motion_filter()).unwrap();
    assert_eq!(m1, m2);
    assert!(m1.mean_magnitude.is_finite());
    // Size errors are reported, not panics.
    assert!(flow_update(&a, &b, &c1[..10], &p).is_err());
    let small = pyr(&GrayImage::new(64, 64, vec![0.5; 64 * 64]).unwrap());
    assert!(flow_update(&a, &small, &c1, &p).is_err());
    let bad = FlowParams {
        patch_radius: [9, 3, 3, 2],
        ..FlowParams::default()
    };
    assert!(flow_update(&a, &b, &c1, &bad).is_err());
}

#[test]
fn eta_is_positive_and_larger_where_unobserved() {
    let w1 = vec![[1.0f32, 1.0], [0.0, 0.0], [0.5, 0.5]];
    let w2 = vec![[1.0f32, 1.0], [0.0, 0.0], [f32::NAN, 0.5]];
    let p = EtaParams::default();
    let eta = eta_from_weights(&[&w1, &w2], 3, &p).unwrap();
    assert!((eta[0] - 1e-3).abs() < 1e-9);
    assert!((eta[1] - 5e-3).abs() < 1e-9);
    assert!(eta.iter().all(|e| *e > 0.0));
    let none = eta_from_weights(&[], 3, &p).unwrap();
    assert!(none.iter().all(|e| (*e - 5e-3).abs() < 1e-9));
    assert!(eta_from_weights(&[&w1[..2]], 3, &p).is_err());
    assert!(
        eta_from_weights(
            &[&w1],
            3,
            &EtaParams {
                eta0: 0.0,
                kappa: 4.0
            }
        )
        .is_err()
    );
}
