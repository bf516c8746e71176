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
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        let waves = (0..40)
            .map(|_| {
                let lambda = 5.0 + 35.0 * r();
                let th = std::f32::consts::TAU * r();
                let k = std::f32::consts::TAU / lambda;
                (k * th.cos(), k * th.sin(), std::f32::consts::TAU * r(), 0.5 + r())
            })
            .collect();
        Self { waves }
    }

    fn at(&self, x: f32, y: f32) -> f32 {
        let v: f32 = self.waves.iter().map(|(kx, ky, ph, a)| a * (kx * x + ky * y + ph).sin()).sum();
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

fn mean_err(res: &[[f32; 2]], truth: impl Fn(usize, usize) -> [f32; 2], interior: usize) -> (f32, f32, usize) {
    let (w, h) = (W / 8, H / 8);
    let (mut s, mut mx, mut n) = (0.0f32, 0.0f32, 0usize);
    for v in interior..h - interior {
        for u in interior..w - interior {
            let t = truth(u, v);
            let r = res[v * w + u];
            let e = ((r[0] - t[0]).powi(2) + (r[1] - t[1]).powi(2)).sqrt() * 8.0;
            s += e;
            mx = mx.max(e);
            n += 1;
        }
    }
    (s / n as f32, mx, n)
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
    let (mean, max, _) = mean_err(&r.target, |u, v| [u as f32 + dx / 8.0, v as f32 + dy / 8.0], 1);
    assert!(mean < 0.05 && max < 0.1, "mean {mean} max {max} full-res px");
    let wmean: f32 = r.weight.iter().map(|w| w[0] + w[1]).sum::<f32>() / (2 * r.weight.len()) as f32;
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
    let (mean, max, _) = mean_err(
        &tgt,
        |u, v| {
            let (x, y) = hm(8.0 * u as f32, 8.0 * v as f32);
            [x / 8.0, y / 8.0]
        },
        1,
    );
    assert!(mean < 0.1 && max < 0.5, "mean {mean} max {max} full-res px");
}
