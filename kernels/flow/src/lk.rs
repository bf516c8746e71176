//! Patch primitives: bilinear patch sampling, ZNCC integer search and inverse-compositional
//! Lucas-Kanade (translation, with bias/gain normalisation). All coordinates are in pixels of one
//! pyramid level, pixel-centre convention (see [`crate::image`]).

use crate::image::{GrayImage, Level};

/// Largest supported patch radius (patch side `2 * MAX_R + 1`).
pub const MAX_R: usize = 5;
/// Largest number of patch samples.
pub const MAX_N: usize = (2 * MAX_R + 1) * (2 * MAX_R + 1);

/// Samples the `(2r+1)^2` patch of `img` centred at `(x, y)` bilinearly (border clamped) into `out`
/// (row-major). All samples share the same fractional weights (translation only), which gives a
/// fast path when the patch lies inside the image.
#[inline]
pub fn sample_patch(img: &GrayImage, x: f32, y: f32, r: usize, out: &mut [f32]) {
    let n = 2 * r + 1;
    let fx0 = x.floor();
    let fy0 = y.floor();
    let ax = x - fx0;
    let ay = y - fy0;
    let ix = fx0 as isize - r as isize;
    let iy = fy0 as isize - r as isize;
    let w = img.width as isize;
    let h = img.height as isize;
    let (w00, w10, w01, w11) = ((1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay);
    if ix >= 0 && iy >= 0 && ix + n as isize + 1 <= w && iy + n as isize + 1 <= h {
        let (ix, iy, wu) = (ix as usize, iy as usize, img.width);
        for j in 0..n {
            let r0 = &img.data[(iy + j) * wu + ix..(iy + j) * wu + ix + n + 1];
            let r1 = &img.data[(iy + j + 1) * wu + ix..(iy + j + 1) * wu + ix + n + 1];
            let o = &mut out[j * n..(j + 1) * n];
            for i in 0..n {
                o[i] = w00 * r0[i] + w10 * r0[i + 1] + w01 * r1[i] + w11 * r1[i + 1];
            }
        }
    } else {
        for j in 0..n {
            for i in 0..n {
                let xx = ix + i as isize;
                let yy = iy + j as isize;
                out[j * n + i] = w00 * img.at_clamped(xx, yy)
                    + w10 * img.at_clamped(xx + 1, yy)
                    + w01 * img.at_clamped(xx, yy + 1)
                    + w11 * img.at_clamped(xx + 1, yy + 1);
            }
        }
    }
}

/// Mean and standard deviation of `v` (population).
#[inline]
fn mean_std(v: &[f32]) -> (f32, f32) {
    let n = v.len() as f32;
    let mean = v.iter().sum::<f32>() / n;
    let var = v.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>() / n;
    (mean, var.max(0.0).sqrt())
}

/// Smallest intensity standard deviation of a patch that is still treated as textured (in units of
/// the `[0, 1]` intensity scale; ~0.1 grey levels of 255).
pub const MIN_STD: f32 = 4e-4;

/// A normalised template patch with its inverse-compositional Hessian.
#[derive(Clone, Debug)]
pub struct Template {
    /// Patch radius.
    pub r: usize,
    /// Zero-mean, unit-variance intensities.
    pub t: [f32; MAX_N],
    /// Normalised `dI/dx` (per level pixel).
    pub gx: [f32; MAX_N],
    /// Normalised `dI/dy`.
    pub gy: [f32; MAX_N],
    /// Inverse of the 2x2 Gauss-Newton matrix `[a b; b c]`, stored `(a, b, c)`.
    pub hinv: [f32; 3],
    /// Raw mean squared gradients `(mean gx^2, mean gy^2)` of the unnormalised patch (intensity^2 /
    /// px^2): the per-axis texture measure.
    pub energy: [f32; 2],
    /// False if the patch is flat (no LK update possible).
    pub ok: bool,
}

impl Template {
    /// Template at integer position `(cx, cy)` of `lev` (border clamped).
    pub fn at_integer(lev: &Level, cx: isize, cy: isize, r: usize) -> Self {
        let n = 2 * r + 1;
        let mut t = [0.0; MAX_N];
        let mut gx = [0.0; MAX_N];
        let mut gy = [0.0; MAX_N];
        let w = lev.width() as isize;
        let h = lev.height() as isize;
        for j in 0..n {
            let yy = (cy + j as isize - r as isize).clamp(0, h - 1) as usize;
            for i in 0..n {
                let xx = (cx + i as isize - r as isize).clamp(0, w - 1) as usize;
                let k = yy * lev.width() + xx;
                t[j * n + i] = lev.img.data[k];
                gx[j * n + i] = lev.gx[k];
                gy[j * n + i] = lev.gy[k];
            }
        }
        Self::finish(r, t, gx, gy)
    }

    /// Template at sub-pixel position `(x, y)` of `lev` (bilinear).
    pub fn at(lev: &Level, x: f32, y: f32, r: usize) -> Self {
        let mut t = [0.0; MAX_N];
        let mut gx = [0.0; MAX_N];
        let mut gy = [0.0; MAX_N];
        let n = (2 * r + 1) * (2 * r + 1);
        sample_patch(&lev.img, x, y, r, &mut t[..n]);
        // Gradients: sample the gradient images with the same weights.
        sample_slice(&lev.gx, lev.width(), lev.height(), x, y, r, &mut gx[..n]);
        sample_slice(&lev.gy, lev.width(), lev.height(), x, y, r, &mut gy[..n]);
        Self::finish(r, t, gx, gy)
    }

    fn finish(r: usize, mut t: [f32; MAX_N], mut gx: [f32; MAX_N], mut gy: [f32; MAX_N]) -> Self {
        let n = (2 * r + 1) * (2 * r + 1);
        let nf = n as f32;
        let (m, s) = mean_std(&t[..n]);
        let energy = [
            gx[..n].iter().map(|g| g * g).sum::<f32>() / nf,
            gy[..n].iter().map(|g| g * g).sum::<f32>() / nf,
        ];
        let ok = s > MIN_STD;
        let inv = if ok { 1.0 / s } else { 0.0 };
        let mgx = gx[..n].iter().sum::<f32>() / nf;
        let mgy = gy[..n].iter().sum::<f32>() / nf;
        let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
        for k in 0..n {
            t[k] = (t[k] - m) * inv;
            gx[k] = (gx[k] - mgx) * inv;
            gy[k] = (gy[k] - mgy) * inv;
            a += gx[k] * gx[k];
            b += gx[k] * gy[k];
            c += gy[k] * gy[k];
        }
        // Small Tikhonov term keeps edge-only patches (rank one) from producing huge steps along the
        // edge: the update along the edge direction is then ~0.
        let reg = 1e-3 * (a + c) + 1e-6;
        let (a, c) = (a + reg, c + reg);
        let det = a * c - b * b;
        let ok = ok && det > 0.0 && det.is_finite();
        let hinv = if ok {
            [c / det, -b / det, a / det]
        } else {
            [0.0; 3]
        };
        Self {
            r,
            t,
            gx,
            gy,
            hinv,
            energy,
            ok,
        }
    }

    /// Number of samples.
    #[inline]
    pub fn n(&self) -> usize {
        (2 * self.r + 1) * (2 * self.r + 1)
    }

    /// ZNCC of this template against the patch of `img` at `(x, y)`, in `[-1, 1]`; 0 if either patch
    /// is flat.
    pub fn zncc(&self, img: &GrayImage, x: f32, y: f32) -> f32 {
        let n = self.n();
        let mut p = [0.0; MAX_N];
        sample_patch(img, x, y, self.r, &mut p[..n]);
        zncc_with(&self.t[..n], &p[..n])
    }

    /// Inverse-compositional LK from `(x, y)` in `lev`: at most `iters` Gauss-Newton steps, stopping
    /// when the step is below `eps` px. Returns the refined position. Steps are limited to `r` px
    /// each (a step larger than the patch radius is outside the linearisation's validity).
    pub fn track(&self, lev: &Level, mut x: f32, mut y: f32, iters: usize, eps: f32) -> (f32, f32) {
        if !self.ok {
            return (x, y);
        }
        let n = self.n();
        let mut p = [0.0; MAX_N];
        let maxstep = self.r as f32;
        for _ in 0..iters {
            sample_patch(&lev.img, x, y, self.r, &mut p[..n]);
            let (m, s) = mean_std(&p[..n]);
            if s <= MIN_STD {
                break;
            }
            let inv = 1.0 / s;
            let (mut bx, mut by) = (0.0f32, 0.0f32);
            for k in 0..n {
                let e = (p[k] - m) * inv - self.t[k];
                bx += self.gx[k] * e;
                by += self.gy[k] * e;
            }
            let [ia, ib, ic] = self.hinv;
            let mut dx = ia * bx + ib * by;
            let mut dy = ib * bx + ic * by;
            let norm = (dx * dx + dy * dy).sqrt();
            if !norm.is_finite() {
                break;
            }
            if norm > maxstep {
                dx *= maxstep / norm;
                dy *= maxstep / norm;
            }
            x -= dx;
            y -= dy;
            if norm < eps {
                break;
            }
        }
        (x, y)
    }
}

/// Bilinear patch sampling from a raw slice (same geometry as [`sample_patch`]).
fn sample_slice(data: &[f32], w: usize, h: usize, x: f32, y: f32, r: usize, out: &mut [f32]) {
    let n = 2 * r + 1;
    let fx0 = x.floor();
    let fy0 = y.floor();
    let ax = x - fx0;
    let ay = y - fy0;
    let ix = fx0 as isize - r as isize;
    let iy = fy0 as isize - r as isize;
    let at = |xx: isize, yy: isize| {
        let xc = xx.clamp(0, w as isize - 1) as usize;
        let yc = yy.clamp(0, h as isize - 1) as usize;
        data[yc * w + xc]
    };
    for j in 0..n {
        for i in 0..n {
            let xx = ix + i as isize;
            let yy = iy + j as isize;
            let top = at(xx, yy) + (at(xx + 1, yy) - at(xx, yy)) * ax;
            let bot = at(xx, yy + 1) + (at(xx + 1, yy + 1) - at(xx, yy + 1)) * ax;
            out[j * n + i] = top + (bot - top) * ay;
        }
    }
}

/// ZNCC of a normalised template `t` (zero mean, unit variance) with a raw patch `p`.
#[inline]
fn zncc_with(t: &[f32], p: &[f32]) -> f32 {
    let (m, s) = mean_std(p);
    if s <= MIN_STD {
        return 0.0;
    }
    let mut acc = 0.0f32;
    for (a, b) in t.iter().zip(p) {
        acc += a * (b - m);
    }
    (acc / (s * t.len() as f32)).clamp(-1.0, 1.0)
}

/// Exhaustive ZNCC search of template `tpl` in `lev` over integer offsets `[-rad, rad]^2` around the
/// (possibly fractional) position `(x0, y0)`. Returns the best position and its ZNCC. The centre is
/// tested first and ties keep the earlier candidate in raster order (deterministic, prefers the
/// prediction).
pub fn search(tpl: &Template, lev: &Level, x0: f32, y0: f32, rad: i32) -> (f32, f32, f32) {
    let n = tpl.n();
    let mut p = [0.0; MAX_N];
    sample_patch(&lev.img, x0, y0, tpl.r, &mut p[..n]);
    let mut best = (x0, y0, zncc_with(&tpl.t[..n], &p[..n]));
    for dy in -rad..=rad {
        for dx in -rad..=rad {
            if dx == 0 && dy == 0 {
                continue;
            }
            let (x, y) = (x0 + dx as f32, y0 + dy as f32);
            sample_patch(&lev.img, x, y, tpl.r, &mut p[..n]);
            let z = zncc_with(&tpl.t[..n], &p[..n]);
            if z > best.2 {
                best = (x, y, z);
            }
        }
    }
    best
}
