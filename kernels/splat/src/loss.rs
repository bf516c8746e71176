//! Losses of the mapper (spec 10.7, 11.3) with their gradients, and image metrics.
//!
//! Images are RGB interleaved (`3 * width * height`, linear, nominally [0, 1]), depths and masks
//! `width * height`, row-major. Every loss returns its value (f64, summed in a fixed order) and the
//! gradient w.r.t. its first argument, already multiplied by `weight`.

use crate::error::{Result, check_len};

/// A loss value and its gradient w.r.t. the rendered input.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LossGrad {
    /// `weight * loss`.
    pub value: f64,
    /// d(value)/d(rendered input), same layout as the input.
    pub grad: Vec<f32>,
}

#[inline]
fn sign(v: f32) -> f32 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Per-image affine exposure (colour) transform `I' = M I + b` (the paper's 3x3 + 3 form). The
/// reference code's `e^a I + b` (one gain, one bias) is `M = e^a·Id`, `b = (b, b, b)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Exposure {
    /// Colour matrix, row-major: `out[r] = Σ_c matrix[r][c] in[c] + bias[r]`.
    pub matrix: [[f32; 3]; 3],
    pub bias: [f32; 3],
}

impl Default for Exposure {
    fn default() -> Self {
        Self {
            matrix: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            bias: [0.0; 3],
        }
    }
}

/// Gradient of a loss w.r.t. the exposure parameters.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ExposureGrad {
    pub matrix: [[f32; 3]; 3],
    pub bias: [f32; 3],
}

impl Exposure {
    /// The reference code's exposure `e^a I + b` from `[a, b]`: one gain and one bias for all
    /// channels.
    pub fn gain_bias(ab: [f32; 2]) -> Self {
        let g = ab[0].exp();
        Self {
            matrix: [[g, 0.0, 0.0], [0.0, g, 0.0], [0.0, 0.0, g]],
            bias: [ab[1]; 3],
        }
    }

    /// Applies the transform to an interleaved RGB image.
    pub fn apply(&self, img: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; img.len()];
        for (o, i) in out.chunks_exact_mut(3).zip(img.chunks_exact(3)) {
            for r in 0..3 {
                o[r] = self.matrix[r][0] * i[0]
                    + self.matrix[r][1] * i[1]
                    + self.matrix[r][2] * i[2]
                    + self.bias[r];
            }
        }
        out
    }

    /// Given dL/d(output), returns dL/d(input) and dL/d(exposure) (summed in pixel order).
    pub fn backward(&self, img: &[f32], d_out: &[f32]) -> (Vec<f32>, ExposureGrad) {
        let mut d_in = vec![0.0; img.len()];
        let mut gm = [[0.0f64; 3]; 3];
        let mut gb = [0.0f64; 3];
        for ((di, i), g) in d_in
            .chunks_exact_mut(3)
            .zip(img.chunks_exact(3))
            .zip(d_out.chunks_exact(3))
        {
            for r in 0..3 {
                gb[r] += g[r] as f64;
                for c in 0..3 {
                    gm[r][c] += (g[r] * i[c]) as f64;
                    di[c] += self.matrix[r][c] * g[r];
                }
            }
        }
        let grad = ExposureGrad {
            matrix: gm.map(|r| r.map(|v| v as f32)),
            bias: gb.map(|v| v as f32),
        };
        (d_in, grad)
    }
}

/// `weight * mean(|rendered - gt| * M)` over all `3 * H * W` values, where `M` masks out pixels
/// whose GT channel sum is `<= mask_threshold` (reference `rgb_boundary_threshold = 0.01`; pass a
/// negative value for no mask). Masked values count as 0 in the mean.
pub fn l1_color(
    rendered: &[f32],
    gt: &[f32],
    mask_threshold: f32,
    weight: f32,
) -> Result<LossGrad> {
    check_len("l1_color gt", rendered.len(), gt.len())?;
    let n = rendered.len().max(1) as f64;
    let mut grad = vec![0.0; rendered.len()];
    let mut sum = 0.0f64;
    for ((g, r), t) in grad
        .chunks_exact_mut(3)
        .zip(rendered.chunks_exact(3))
        .zip(gt.chunks_exact(3))
    {
        if !(t[0] + t[1] + t[2] > mask_threshold) {
            continue;
        }
        for c in 0..3 {
            let d = r[c] - t[c];
            if d.is_finite() {
                sum += d.abs() as f64;
                g[c] = weight * sign(d) / n as f32;
            }
        }
    }
    Ok(LossGrad {
        value: weight as f64 * sum / n,
        grad,
    })
}

/// The exposure `[a, 0]` (`I ≈ e^a Î`: a gain, no bias) that maps a render `rendered` onto
/// the image `gt` (RGB interleaved, colours in [0, 1]): `e^a = Σ I / Σ Î`, the ratio of the
/// image's sum to the render's, over the pixels whose image channel sum is above
/// `fit.mask_threshold` (the colour L1's mask) and that the render covers, accumulated alpha
/// (`alpha` per pixel; `None`: every pixel) at least `fit.min_alpha`.
///
/// Why a ratio of sums and no bias: the render's errors (blur, misplaced edges, noise) have
/// about zero mean, so the ratio is unbiased, where a least-squares gain and bias is
/// flattened by them (regression dilution: on fr1/rpy's 22 dB renders the fitted gains came
/// out 10-40 % low and the map's colours drifted brighter keyframe after keyframe; docs/map.md,
/// "Exposure"). A camera's automatic exposure is a gain (exposure time, analogue gain). The
/// render is not divided by its alpha: the colour loss is on the blended colour, so a map
/// fitted to its images already matches them where it is not fully opaque.
///
/// `None` when fewer than `fit.min_pixels` pixels qualify or the gain comes out outside
/// `[1/max_gain, max_gain]`: a view the map does not cover yet, or a render that does not
/// resemble its image, says nothing about the exposure.
pub fn fit_exposure(
    rendered: &[f32],
    gt: &[f32],
    alpha: Option<&[f32]>,
    fit: &ExposureFit,
) -> Result<Option<[f32; 2]>> {
    check_len("fit_exposure gt", rendered.len(), gt.len())?;
    if let Some(a) = alpha {
        check_len("fit_exposure alpha", rendered.len(), 3 * a.len())?;
    }
    let (mut sx, mut sy, mut pixels) = (0.0f64, 0.0f64, 0usize);
    for (k, (r, t)) in rendered.chunks_exact(3).zip(gt.chunks_exact(3)).enumerate() {
        if !(t[0] + t[1] + t[2] > fit.mask_threshold && alpha.is_none_or(|a| a[k] >= fit.min_alpha))
        {
            continue;
        }
        if !r.iter().chain(t).all(|v| v.is_finite()) {
            continue;
        }
        pixels += 1;
        for c in 0..3 {
            sx += r[c] as f64;
            sy += t[c] as f64;
        }
    }
    if pixels < fit.min_pixels.max(1) || !(sx > 1e-6 * pixels as f64) {
        return Ok(None);
    }
    let gain = sy / sx;
    let max_gain = fit.max_gain as f64;
    if !(gain >= 1.0 / max_gain && gain <= max_gain) {
        return Ok(None);
    }
    Ok(Some([gain.ln() as f32, 0.0]))
}

/// Limits of [`fit_exposure`].
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExposureFit {
    /// Pixels whose image channel sum is at most this are left out (the colour L1's mask).
    pub mask_threshold: f32,
    /// Pixels the render covers with less accumulated alpha are left out.
    pub min_alpha: f32,
    /// Fewer qualifying pixels give no fit.
    pub min_pixels: usize,
    /// Gains outside `[1/max_gain, max_gain]` give no fit.
    pub max_gain: f32,
}

impl Default for ExposureFit {
    fn default() -> Self {
        Self {
            mask_threshold: 0.01,
            min_alpha: 0.8,
            min_pixels: 200,
            max_gain: 2.0,
        }
    }
}

/// `weight * mean(|1/rendered - 1/target| * M_d)` over all pixels, with `M_d` = both depths
/// `> min_depth` (reference 0.01). Depths in world units (z-depth).
pub fn inverse_depth_l1(
    rendered: &[f32],
    target: &[f32],
    min_depth: f32,
    weight: f32,
) -> Result<LossGrad> {
    check_len("inverse_depth_l1 target", rendered.len(), target.len())?;
    let n = rendered.len().max(1) as f64;
    let mut grad = vec![0.0; rendered.len()];
    let mut sum = 0.0f64;
    for ((g, &r), &t) in grad.iter_mut().zip(rendered).zip(target) {
        if r > min_depth && t > min_depth && r.is_finite() && t.is_finite() {
            let d = 1.0 / r - 1.0 / t;
            sum += d.abs() as f64;
            *g = weight * sign(d) * (-1.0 / (r * r)) / n as f32;
        }
    }
    Ok(LossGrad {
        value: weight as f64 * sum / n,
        grad,
    })
}

/// Depth L1 in world units over pixels where both depths are `> min_depth` (a metric, mean over
/// the valid pixels). Returns 0 if no pixel is valid.
pub fn depth_l1(rendered: &[f32], target: &[f32], min_depth: f32) -> f64 {
    let (mut s, mut n) = (0.0f64, 0usize);
    for (&r, &t) in rendered.iter().zip(target) {
        if r > min_depth && t > min_depth && r.is_finite() && t.is_finite() {
            s += (r - t).abs() as f64;
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { s / n as f64 }
}

/// `weight * mean_pixels(1 - n · n̄)` with `n̄` the normalised prior (spec 10.6). Pixels whose prior
/// is shorter than 0.2 contribute 0; pixels whose rendered normal is zero (border, no depth)
/// contribute 1 with no gradient. Normals xyz interleaved.
pub fn normal_cosine(rendered: &[f32], prior: &[f32], weight: f32) -> Result<LossGrad> {
    check_len("normal_cosine prior", rendered.len(), prior.len())?;
    let n = (rendered.len() / 3).max(1) as f64;
    let mut grad = vec![0.0; rendered.len()];
    let mut sum = 0.0f64;
    for ((g, r), p) in grad
        .chunks_exact_mut(3)
        .zip(rendered.chunks_exact(3))
        .zip(prior.chunks_exact(3))
    {
        let pl = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if !(pl >= 0.2) || !pl.is_finite() {
            continue;
        }
        if r == [0.0; 3] {
            sum += 1.0;
            continue;
        }
        let pn = [p[0] / pl, p[1] / pl, p[2] / pl];
        sum += (1.0 - (r[0] * pn[0] + r[1] * pn[1] + r[2] * pn[2])) as f64;
        for c in 0..3 {
            g[c] = -weight * pn[c] / n as f32;
        }
    }
    Ok(LossGrad {
        value: weight as f64 * sum / n,
        grad,
    })
}

/// `weight * mean_{g, axis} |s_{g,axis} - mean_axis(s_g)|` on activated scales `s = exp(log_s)`
/// (paper Eq. 15, reference weight 10). Gradient w.r.t. the log-scales.
pub fn scale_regularizer(log_scales: &[[f32; 3]], weight: f32) -> (f64, Vec<[f32; 3]>) {
    let n = (3 * log_scales.len()).max(1) as f64;
    let mut grad = vec![[0.0; 3]; log_scales.len()];
    let mut sum = 0.0f64;
    for (g, ls) in grad.iter_mut().zip(log_scales) {
        let s = ls.map(f32::exp);
        if !s.iter().all(|v| v.is_finite()) {
            continue;
        }
        let m = (s[0] + s[1] + s[2]) / 3.0;
        let dr = [0, 1, 2].map(|k| {
            sum += (s[k] - m).abs() as f64;
            weight * sign(s[k] - m) / n as f32
        });
        let mean_dr = (dr[0] + dr[1] + dr[2]) / 3.0;
        for k in 0..3 {
            g[k] = (dr[k] - mean_dr) * s[k];
        }
    }
    (weight as f64 * sum / n, grad)
}

/// 1D Gaussian window of SSIM: 11 taps, sigma 1.5, normalised (as 3DGS).
fn window() -> [f32; 11] {
    let mut w = [0.0f32; 11];
    let mut s = 0.0;
    for (i, v) in w.iter_mut().enumerate() {
        let x = i as f32 - 5.0;
        *v = (-(x * x) / (2.0 * 1.5 * 1.5)).exp();
        s += *v;
    }
    w.map(|v| v / s)
}

/// Separable "same" convolution with the SSIM window, zero padding (self-adjoint).
fn blur(img: &[f32], w: usize, h: usize, win: &[f32; 11]) -> Vec<f32> {
    let mut tmp = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (k, wk) in win.iter().enumerate() {
                let xx = x as isize + k as isize - 5;
                if xx >= 0 && (xx as usize) < w {
                    s += wk * img[y * w + xx as usize];
                }
            }
            tmp[y * w + x] = s;
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (k, wk) in win.iter().enumerate() {
                let yy = y as isize + k as isize - 5;
                if yy >= 0 && (yy as usize) < h {
                    s += wk * tmp[yy as usize * w + x];
                }
            }
            out[y * w + x] = s;
        }
    }
    out
}

/// Mean SSIM over all pixels and channels (11x11 Gaussian window, sigma 1.5, C1 = 0.01²,
/// C2 = 0.03², zero padding, as 3DGS) and its gradient w.r.t. `rendered`. For the loss
/// `weight * (1 - SSIM)` use `value = weight * (1 - ssim)` and `grad * -weight`.
pub fn ssim(rendered: &[f32], gt: &[f32], width: usize, height: usize) -> Result<(f64, Vec<f32>)> {
    let n = width * height;
    check_len("ssim rendered", 3 * n, rendered.len())?;
    check_len("ssim gt", 3 * n, gt.len())?;
    let win = window();
    let (c1, c2) = (0.01f32 * 0.01, 0.03f32 * 0.03);
    let mut grad = vec![0.0f32; 3 * n];
    let mut total = 0.0f64;
    let scale = 1.0 / (3 * n).max(1) as f32;
    for ch in 0..3 {
        let x: Vec<f32> = (0..n).map(|k| rendered[3 * k + ch]).collect();
        let y: Vec<f32> = (0..n).map(|k| gt[3 * k + ch]).collect();
        let xx: Vec<f32> = x.iter().map(|v| v * v).collect();
        let yy: Vec<f32> = y.iter().map(|v| v * v).collect();
        let xy: Vec<f32> = x.iter().zip(&y).map(|(a, b)| a * b).collect();
        let (mx, my) = (blur(&x, width, height, &win), blur(&y, width, height, &win));
        let (sxx, syy, sxy) = (
            blur(&xx, width, height, &win),
            blur(&yy, width, height, &win),
            blur(&xy, width, height, &win),
        );
        let mut g_mu = vec![0.0f32; n];
        let mut g_s = vec![0.0f32; n];
        let mut g_c = vec![0.0f32; n];
        for k in 0..n {
            let (ux, uy) = (mx[k], my[k]);
            let vx = sxx[k] - ux * ux;
            let vy = syy[k] - uy * uy;
            let cxy = sxy[k] - ux * uy;
            let a1 = 2.0 * ux * uy + c1;
            let a2 = 2.0 * cxy + c2;
            let b1 = ux * ux + uy * uy + c1;
            let b2 = vx + vy + c2;
            let s = a1 * a2 / (b1 * b2);
            if !s.is_finite() {
                continue;
            }
            total += s as f64;
            let dmu = 2.0 * uy * a2 / (b1 * b2) - 2.0 * ux * a1 * a2 / (b1 * b1 * b2);
            let dvx = -a1 * a2 / (b1 * b2 * b2);
            let dc = 2.0 * a1 / (b1 * b2);
            g_s[k] = dvx * scale;
            g_c[k] = dc * scale;
            g_mu[k] = (dmu - 2.0 * dvx * ux - dc * uy) * scale;
        }
        let (bm, bs, bc) = (
            blur(&g_mu, width, height, &win),
            blur(&g_s, width, height, &win),
            blur(&g_c, width, height, &win),
        );
        for k in 0..n {
            grad[3 * k + ch] = bm[k] + 2.0 * x[k] * bs[k] + y[k] * bc[k];
        }
    }
    Ok((total / (3 * n).max(1) as f64, grad))
}

/// PSNR in dB of the render `a` against the target `b` as HI-SLAM2 evaluates it (spec 12.1):
/// `10 log10(1 / MSE)` with `a` clamped to [0, 1] and the MSE over the values where the target
/// is > 0 only. Pure-black target values, such as the border that undistortion leaves (5 % of a
/// TUM fr1 frame at 160x120), are left out; [`psnr`] counts every value. With no target value
/// > 0, every value counts.
pub fn psnr_reference(a: &[f32], b: &[f32]) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (x, &y) in a.iter().zip(b) {
        if y > 0.0 {
            sum += ((x.clamp(0.0, 1.0) - y) as f64).powi(2);
            n += 1;
        }
    }
    if n == 0 {
        let c: Vec<f32> = a.iter().map(|x| x.clamp(0.0, 1.0)).collect();
        return psnr(&c, b);
    }
    10.0 * (1.0 / (sum / n as f64).max(1e-20)).log10()
}

/// PSNR in dB of `a` against `b` (values in [0, 1]) over all values: `10 log10(1 / MSE)`.
pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len()).max(1);
    let mse: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / n as f64;
    10.0 * (1.0 / mse.max(1e-20)).log10()
}
