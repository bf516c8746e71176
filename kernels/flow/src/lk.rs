//! Patch primitives: bilinear patch sampling, ZNCC integer search and inverse-compositional
//! Lucas-Kanade (translation, with bias/gain normalisation). All coordinates are in pixels of one
//! pyramid level, pixel-centre convention (see [`crate::image`]).

use crate::image::{GrayImage, Level};

/// Largest supported patch radius (patch side `2 * MAX_R + 1`).
pub const MAX_R: usize = 4;
/// Largest number of patch samples.
pub const MAX_N: usize = (2 * MAX_R + 1) * (2 * MAX_R + 1);
/// Largest supported search radius.
pub const MAX_SEARCH: usize = 8;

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
    let (w00, w10, w01, w11) = (
        (1.0 - ax) * (1.0 - ay),
        ax * (1.0 - ay),
        (1.0 - ax) * ay,
        ax * ay,
    );
    if ix >= 0 && iy >= 0 && ix + (n as isize) < w && iy + (n as isize) < h {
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

/// Moments of the bilinearly sampled patch `p` of `img` at `(x, y)` (same geometry as
/// [`sample_patch`]) against two weight patches: `(Σp, Σp², Σ a·p, Σ b·p)`. Fused so that LK and
/// ZNCC need no intermediate buffer.
#[inline]
pub fn patch_moments(img: &GrayImage, x: f32, y: f32, r: usize, a: &[f32], b: &[f32]) -> [f32; 4] {
    let n = 2 * r + 1;
    let fx0 = x.floor();
    let fy0 = y.floor();
    let ax = x - fx0;
    let ay = y - fy0;
    let ix = fx0 as isize - r as isize;
    let iy = fy0 as isize - r as isize;
    let w = img.width as isize;
    let h = img.height as isize;
    let (w00, w10, w01, w11) = (
        (1.0 - ax) * (1.0 - ay),
        ax * (1.0 - ay),
        (1.0 - ax) * ay,
        ax * ay,
    );
    let (mut s, mut s2, mut sa, mut sb) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
    if ix >= 0 && iy >= 0 && ix + (n as isize) < w && iy + (n as isize) < h {
        let (ix, iy, wu) = (ix as usize, iy as usize, img.width);
        for j in 0..n {
            let r0 = &img.data[(iy + j) * wu + ix..(iy + j) * wu + ix + n + 1];
            let r1 = &img.data[(iy + j + 1) * wu + ix..(iy + j + 1) * wu + ix + n + 1];
            let aj = &a[j * n..(j + 1) * n];
            let bj = &b[j * n..(j + 1) * n];
            for i in 0..n {
                let p = w00 * r0[i] + w10 * r0[i + 1] + w01 * r1[i] + w11 * r1[i + 1];
                s += p;
                s2 += p * p;
                sa += aj[i] * p;
                sb += bj[i] * p;
            }
        }
    } else {
        for j in 0..n {
            for i in 0..n {
                let xx = ix + i as isize;
                let yy = iy + j as isize;
                let p = w00 * img.at_clamped(xx, yy)
                    + w10 * img.at_clamped(xx + 1, yy)
                    + w01 * img.at_clamped(xx, yy + 1)
                    + w11 * img.at_clamped(xx + 1, yy + 1);
                s += p;
                s2 += p * p;
                sa += a[j * n + i] * p;
                sb += b[j * n + i] * p;
            }
        }
    }
    [s, s2, sa, sb]
}

/// Standard deviation from `(Σp, Σp²)` over `n` samples.
#[inline]
fn std_from(s: f32, s2: f32, n: f32) -> (f32, f32) {
    let m = s / n;
    (m, (s2 / n - m * m).max(0.0).sqrt())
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
    /// `(Σ gx·t, Σ gy·t)` of the normalised template (constant part of the LK right-hand side).
    pub gt: [f32; 2],
    /// Raw mean squared gradients `(mean gx^2, mean gy^2)` of the unnormalised patch (intensity^2 /
    /// px^2): the per-axis texture measure.
    pub energy: [f32; 2],
    /// False if the patch is flat (no LK update possible).
    pub ok: bool,
}

impl Template {
    /// Template at integer position `(cx, cy)` of `lev` (border clamped).
    pub fn at_integer(lev: &Level, cx: isize, cy: isize, r: usize) -> Self {
        let mut tpl = Self::empty(r);
        tpl.fill_integer(lev, cx, cy, r);
        tpl
    }

    /// In-place version of [`Template::at_integer`] (reuses the buffers; no copy of the struct).
    pub fn fill_integer(&mut self, lev: &Level, cx: isize, cy: isize, r: usize) {
        self.r = r;
        let tpl = self;
        let n = 2 * r + 1;
        let w = lev.width() as isize;
        let h = lev.height() as isize;
        let (x0, y0) = (cx - r as isize, cy - r as isize);
        if x0 >= 0 && y0 >= 0 && x0 + n as isize <= w && y0 + n as isize <= h {
            let (x0, y0, wu) = (x0 as usize, y0 as usize, lev.width());
            for j in 0..n {
                let k0 = (y0 + j) * wu + x0;
                tpl.t[j * n..(j + 1) * n].copy_from_slice(&lev.img.data[k0..k0 + n]);
                tpl.gx[j * n..(j + 1) * n].copy_from_slice(&lev.gx.data[k0..k0 + n]);
                tpl.gy[j * n..(j + 1) * n].copy_from_slice(&lev.gy.data[k0..k0 + n]);
            }
        } else {
            for j in 0..n {
                let yy = (y0 + j as isize).clamp(0, h - 1) as usize;
                for i in 0..n {
                    let xx = (x0 + i as isize).clamp(0, w - 1) as usize;
                    let k = yy * lev.width() + xx;
                    tpl.t[j * n + i] = lev.img.data[k];
                    tpl.gx[j * n + i] = lev.gx.data[k];
                    tpl.gy[j * n + i] = lev.gy.data[k];
                }
            }
        }
        tpl.finish();
    }

    /// Template at sub-pixel position `(x, y)` of `lev` (bilinear).
    pub fn at(lev: &Level, x: f32, y: f32, r: usize) -> Self {
        let mut tpl = Self::empty(r);
        tpl.fill_at(lev, x, y, r);
        tpl
    }

    /// In-place version of [`Template::at`].
    pub fn fill_at(&mut self, lev: &Level, x: f32, y: f32, r: usize) {
        self.r = r;
        let tpl = self;
        let n = (2 * r + 1) * (2 * r + 1);
        sample_patch(&lev.img, x, y, r, &mut tpl.t[..n]);
        // Gradients: sample the gradient images with the same weights.
        sample_patch(&lev.gx, x, y, r, &mut tpl.gx[..n]);
        sample_patch(&lev.gy, x, y, r, &mut tpl.gy[..n]);
        tpl.finish();
    }

    /// A zeroed template of radius `r` (`ok == false`).
    pub fn empty(r: usize) -> Self {
        Self {
            r,
            t: [0.0; MAX_N],
            gx: [0.0; MAX_N],
            gy: [0.0; MAX_N],
            hinv: [0.0; 3],
            gt: [0.0; 2],
            energy: [0.0; 2],
            ok: false,
        }
    }

    /// Normalises the raw patch in place and computes the Hessian (two passes).
    fn finish(&mut self) {
        let n = self.n();
        let nf = n as f32;
        let (t, gx, gy) = (&mut self.t[..n], &mut self.gx[..n], &mut self.gy[..n]);
        let (mut st, mut st2, mut sx, mut sy, mut ex, mut ey) =
            (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
        for k in 0..n {
            st += t[k];
            st2 += t[k] * t[k];
            sx += gx[k];
            sy += gy[k];
            ex += gx[k] * gx[k];
            ey += gy[k] * gy[k];
        }
        let (m, s) = std_from(st, st2, nf);
        self.energy = [ex / nf, ey / nf];
        let ok = s > MIN_STD;
        let inv = if ok { 1.0 / s } else { 0.0 };
        let (mgx, mgy) = (sx / nf, sy / nf);
        let (mut a, mut b, mut c, mut gtx, mut gty) = (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
        for k in 0..n {
            let tk = (t[k] - m) * inv;
            let xk = (gx[k] - mgx) * inv;
            let yk = (gy[k] - mgy) * inv;
            t[k] = tk;
            gx[k] = xk;
            gy[k] = yk;
            a += xk * xk;
            b += xk * yk;
            c += yk * yk;
            gtx += xk * tk;
            gty += yk * tk;
        }
        // Small Tikhonov term keeps edge-only patches (rank one) from producing huge steps along the
        // edge: the update along the edge direction is then ~0.
        let reg = 1e-3 * (a + c) + 1e-6;
        let (a, c) = (a + reg, c + reg);
        let det = a * c - b * b;
        self.ok = ok && det > 0.0 && det.is_finite();
        self.hinv = if self.ok {
            [c / det, -b / det, a / det]
        } else {
            [0.0; 3]
        };
        self.gt = [gtx, gty];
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
        let [s, s2, st, _] = patch_moments(img, x, y, self.r, &self.t[..n], &self.t[..n]);
        let (_, sd) = std_from(s, s2, n as f32);
        if sd <= MIN_STD {
            return 0.0;
        }
        // The template is zero-mean, so Σ t (p - m) = Σ t p.
        (st / (sd * n as f32)).clamp(-1.0, 1.0)
    }

    /// Inverse-compositional LK from `(x, y)` in `lev`: at most `iters` Gauss-Newton steps, stopping
    /// when the step is below `eps` px. Returns the refined position. Steps are limited to `r` px
    /// each (a step larger than the patch radius is outside the linearisation's validity).
    pub fn track(&self, lev: &Level, mut x: f32, mut y: f32, iters: usize, eps: f32) -> (f32, f32) {
        if !self.ok {
            return (x, y);
        }
        let n = self.n();
        let maxstep = self.r as f32;
        for _ in 0..iters {
            let [s, s2, sx, sy] =
                patch_moments(&lev.img, x, y, self.r, &self.gx[..n], &self.gy[..n]);
            let (_, sd) = std_from(s, s2, n as f32);
            if sd <= MIN_STD {
                break;
            }
            // Σ g (p̂ - t) with p̂ = (p - m) / sd and Σ g = 0 (centred gradients).
            let inv = 1.0 / sd;
            let bx = sx * inv - self.gt[0];
            let by = sy * inv - self.gt[1];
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

/// Exhaustive ZNCC search of template `tpl` in `lev` over integer offsets `[-rad, rad]^2` around the
/// (possibly fractional) position `(x0, y0)`. The region is sampled once (all candidates share the
/// fractional weights). Returns `(x, y, zncc_best, zncc_centre)`. The centre is tested first and ties
/// keep the earlier candidate in raster order (deterministic, prefers the prediction).
pub fn search(tpl: &Template, lev: &Level, x0: f32, y0: f32, rad: i32) -> (f32, f32, f32, f32) {
    let r = tpl.r;
    let rad = rad.max(0) as usize;
    let big = r + rad;
    let side = 2 * big + 1;
    let mut buf = [0.0f32; (2 * (MAX_R + MAX_SEARCH) + 1) * (2 * (MAX_R + MAX_SEARCH) + 1)];
    sample_patch(&lev.img, x0, y0, big, &mut buf[..side * side]);
    let n = 2 * r + 1;
    let nf = (n * n) as f32;
    let score = |ox: usize, oy: usize| -> f32 {
        let (mut s, mut s2, mut st) = (0.0f32, 0.0f32, 0.0f32);
        for j in 0..n {
            let row = &buf[(oy + j) * side + ox..(oy + j) * side + ox + n];
            let tj = &tpl.t[j * n..(j + 1) * n];
            for i in 0..n {
                let p = row[i];
                s += p;
                s2 += p * p;
                st += tj[i] * p;
            }
        }
        let (_, sd) = std_from(s, s2, nf);
        if sd <= MIN_STD {
            0.0
        } else {
            (st / (sd * nf)).clamp(-1.0, 1.0)
        }
    };
    let zc = score(rad, rad);
    let mut best = (x0, y0, zc);
    for oy in 0..=2 * rad {
        for ox in 0..=2 * rad {
            if ox == rad && oy == rad {
                continue;
            }
            let z = score(ox, oy);
            if z > best.2 {
                best = (x0 + ox as f32 - rad as f32, y0 + oy as f32 - rad as f32, z);
            }
        }
    }
    (best.0, best.1, best.2, zc)
}
