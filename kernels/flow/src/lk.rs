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
/// SIMD lane count of the reductions (8 x f32: one AVX register, two SSE registers).
const LANES: usize = 8;
/// [`MAX_N`] rounded up to a multiple of the lane count: the length of the template buffers, whose
/// entries past the patch size are kept at zero so that reductions can run over whole lanes.
pub const MAX_NP: usize = MAX_N.div_ceil(LANES) * LANES;

/// `n` rounded up to whole lanes.
#[inline]
fn padded(n: usize) -> usize {
    n.div_ceil(LANES) * LANES
}

/// `x.floor()` without the libm call (the x86-64 baseline has no rounding instruction): exact for
/// every input (through the integer conversion where `|x| < 2^23`, `f32::floor` otherwise and for
/// NaN).
#[inline(always)]
pub(crate) fn floor(x: f32) -> f32 {
    if x.abs() < 8_388_608.0 {
        let t = x as i32 as f32;
        // `copysign` keeps `-0.0` (the only negative input whose floor is a zero).
        (if t > x { t - 1.0 } else { t }).copysign(x)
    } else {
        x.floor()
    }
}

/// Sums the 8 lanes of a pair of vectors (lanes 0-3, 4-7) in a fixed order (deterministic):
/// `((v0 + v4) + (v1 + v5)) + ((v2 + v6) + (v3 + v7))`.
#[inline(always)]
fn hsum2(v: [F4; 2]) -> f32 {
    let q = v[0].add(v[1]).lanes();
    (q[0] + q[1]) + (q[2] + q[3])
}

/// Largest patch side of [`clamped_axes`]: the search region of the largest patch and search
/// radius.
const CLAMPED_MAX: usize = 2 * (MAX_R + MAX_SEARCH) + 1;

/// Border-clamped sample positions of a side-`n` bilinear patch with top-left integer sample
/// `(ix, iy)` (`n + 1` columns and rows, `n <= CLAMPED_MAX`): column indices and row offsets
/// (`row * width`) into `img.data`, as [`GrayImage::at_clamped`] computes them per sample.
#[inline(always)]
fn clamped_axes(
    img: &GrayImage,
    ix: isize,
    iy: isize,
    n: usize,
) -> ([usize; CLAMPED_MAX + 1], [usize; CLAMPED_MAX + 1]) {
    let (mut cols, mut rows) = ([0usize; CLAMPED_MAX + 1], [0usize; CLAMPED_MAX + 1]);
    let (w, h) = (img.width as isize, img.height as isize);
    for k in 0..=n {
        cols[k] = (ix + k as isize).clamp(0, w - 1) as usize;
        rows[k] = (iy + k as isize).clamp(0, h - 1) as usize * img.width;
    }
    (cols, rows)
}

/// Samples the `(2r+1)^2` patch of `img` centred at `(x, y)` bilinearly (border clamped) into `out`
/// (row-major). All samples share the same fractional weights (translation only), which gives a
/// fast path when the patch lies inside the image.
#[inline(always)]
pub fn sample_patch(img: &GrayImage, x: f32, y: f32, r: usize, out: &mut [f32]) {
    let n = 2 * r + 1;
    let fx0 = floor(x);
    let fy0 = floor(y);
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
        let (ix, iy) = (ix as usize, iy as usize);
        match n {
            5 if ix + 8 < img.width => return sample_wide::<5, 2, 9>(img, ix, iy, ax, ay, out),
            7 if ix + 8 < img.width => return sample_wide::<7, 2, 9>(img, ix, iy, ax, ay, out),
            9 if ix + 12 < img.width => return sample_wide::<9, 3, 13>(img, ix, iy, ax, ay, out),
            _ => {}
        }
        match n {
            3 => return sample_n::<3>(img, ix, iy, ax, ay, out),
            5 => return sample_n::<5>(img, ix, iy, ax, ay, out),
            7 => return sample_n::<7>(img, ix, iy, ax, ay, out),
            9 => return sample_n::<9>(img, ix, iy, ax, ay, out),
            _ => {}
        }
        let wu = img.width;
        for j in 0..n {
            let r0 = &img.data[(iy + j) * wu + ix..(iy + j) * wu + ix + n + 1];
            let r1 = &img.data[(iy + j + 1) * wu + ix..(iy + j + 1) * wu + ix + n + 1];
            let o = &mut out[j * n..(j + 1) * n];
            for i in 0..n {
                o[i] = w00 * r0[i] + w10 * r0[i + 1] + w01 * r1[i] + w11 * r1[i + 1];
            }
        }
    } else if n <= CLAMPED_MAX {
        let (cols, rows) = clamped_axes(img, ix, iy, n);
        let d = &img.data;
        for j in 0..n {
            let (r0, r1) = (rows[j], rows[j + 1]);
            for i in 0..n {
                let (c0, c1) = (cols[i], cols[i + 1]);
                out[j * n + i] =
                    w00 * d[r0 + c0] + w10 * d[r0 + c1] + w01 * d[r1 + c0] + w11 * d[r1 + c1];
            }
        }
    } else {
        // The same samples, clamped one by one (patches larger than any the matcher uses).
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

/// Horizontal linear interpolation of `N` samples of `row` (at least `N + 1` values) at
/// fraction `ax`.
#[inline(always)]
fn hlerp<const N: usize>(row: &[f32], ax: f32, out: &mut [f32; N]) {
    let (r0, r1) = (&row[..N], &row[1..N + 1]);
    for i in 0..N {
        out[i] = r0[i] + ax * (r1[i] - r0[i]);
    }
}

/// [`sample_patch`] for a side-`N` patch inside the image (separable bilinear, rows reused).
#[inline(always)]
fn sample_n<const N: usize>(
    img: &GrayImage,
    ix: usize,
    iy: usize,
    ax: f32,
    ay: f32,
    out: &mut [f32],
) {
    let wu = img.width;
    let d = &img.data;
    let mut top = [0.0f32; N];
    hlerp(&d[iy * wu + ix..iy * wu + ix + N + 1], ax, &mut top);
    for j in 0..N {
        let k = (iy + j + 1) * wu + ix;
        let mut bot = [0.0f32; N];
        hlerp(&d[k..k + N + 1], ax, &mut bot);
        let o = &mut out[j * N..j * N + N];
        for i in 0..N {
            o[i] = top[i] + ay * (bot[i] - top[i]);
        }
        top = bot;
    }
}

/// [`sample_n`] on `W = 4 C >= N` columns (`C` whole [`F4`] vectors; needs `ix + W < width`), of
/// which the first `N` are written: the same operations per column, so the same bits.
#[inline(always)]
fn sample_wide<const N: usize, const C: usize, const W1: usize>(
    img: &GrayImage,
    ix: usize,
    iy: usize,
    ax: f32,
    ay: f32,
    out: &mut [f32],
) {
    debug_assert!(W1 == 4 * C + 1);
    let wu = img.width;
    let d = &img.data;
    let (axv, ayv) = (F4::splat(ax), F4::splat(ay));
    // Image row `j` of the patch as a fixed-size array (one bounds check per row, none per lane).
    let row_at = |j: usize| {
        d.get((iy + j) * wu + ix..)
            .and_then(|r| r.first_chunk::<W1>())
    };
    let hl = |r: &[f32; W1], c: usize| F4::lerp(F4::load(r, 4 * c), F4::load(r, 4 * c + 1), axv);
    let Some(r0) = row_at(0) else {
        return sample_n::<N>(img, ix, iy, ax, ay, out);
    };
    let mut top = [F4::zero(); C];
    for (c, t) in top.iter_mut().enumerate() {
        *t = hl(r0, c);
    }
    for j in 0..N {
        let Some(r1) = row_at(j + 1) else {
            return sample_n::<N>(img, ix, iy, ax, ay, out);
        };
        let mut row = [[0.0f32; 4]; C];
        for (c, (t, r)) in top.iter_mut().zip(row.iter_mut()).enumerate() {
            let bot = hl(r1, c);
            *r = F4::lerp(*t, bot, ayv).lanes();
            *t = bot;
        }
        out[j * N..j * N + N].copy_from_slice(&row.as_flattened()[..N]);
    }
}

/// Sums an array in index order (deterministic).
#[inline(always)]
fn sum_n<const N: usize>(v: &[f32; N]) -> f32 {
    v.iter().fold(0.0, |a, &x| a + x)
}

/// [`patch_moments`] for a patch of side `N` fully inside `img` with top-left integer sample
/// `(ix, iy)`: separable bilinear interpolation (each interpolated row is reused by the next
/// output row), per-column accumulators (vectorisable, fixed summation order).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn moments_n<const N: usize>(
    img: &GrayImage,
    ix: usize,
    iy: usize,
    ax: f32,
    ay: f32,
    a: &[f32],
    b: &[f32],
) -> [f32; 4] {
    let wu = img.width;
    let d = &img.data;
    let z = [0.0f32; N];
    let (mut s, mut s2, mut sa, mut sb) = (z, z, z, z);
    let mut top = z;
    hlerp(&d[iy * wu + ix..iy * wu + ix + N + 1], ax, &mut top);
    for j in 0..N {
        let k = (iy + j + 1) * wu + ix;
        let mut bot = z;
        hlerp(&d[k..k + N + 1], ax, &mut bot);
        let (aj, bj) = (&a[j * N..j * N + N], &b[j * N..j * N + N]);
        for i in 0..N {
            let p = top[i] + ay * (bot[i] - top[i]);
            s[i] += p;
            s2[i] += p * p;
            sa[i] += aj[i] * p;
            sb[i] += bj[i] * p;
        }
        top = bot;
    }
    [sum_n(&s), sum_n(&s2), sum_n(&sa), sum_n(&sb)]
}

/// Four `f32` lanes with lane-wise IEEE operations: each operation is the scalar one per lane, so
/// the bits are those of the scalar code. On x86-64 an SSE register through `std::arch` (SSE2 is
/// part of the baseline, nothing is detected at run time): left to itself, the vectoriser packed
/// the four accumulators of one column into a register, with scalar arithmetic and shuffles.
/// Elsewhere the plain-array [`F4Array`].
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy, Debug)]
struct F4(std::arch::x86_64::__m128);

/// Elsewhere: [`F4Array`].
#[cfg(not(target_arch = "x86_64"))]
type F4 = F4Array;

// SAFETY (every `unsafe` block of this impl): the intrinsics need SSE, which every x86-64 CPU
// has (it is part of the target's baseline features); the loads and stores access a
// bounds-checked four-element slice or array.
#[cfg(target_arch = "x86_64")]
impl F4 {
    /// `s[o..o + 4]`.
    #[inline(always)]
    fn load(s: &[f32], o: usize) -> F4 {
        let c = &s[o..o + 4];
        F4(unsafe { std::arch::x86_64::_mm_loadu_ps(c.as_ptr()) })
    }

    #[inline(always)]
    fn from_array(a: [f32; 4]) -> F4 {
        F4(unsafe { std::arch::x86_64::_mm_loadu_ps(a.as_ptr()) })
    }

    /// Writes the lanes to `s[o..o + 4]`.
    #[inline(always)]
    fn store(self, s: &mut [f32], o: usize) {
        let c = &mut s[o..o + 4];
        unsafe { std::arch::x86_64::_mm_storeu_ps(c.as_mut_ptr(), self.0) };
    }

    #[inline(always)]
    fn splat(x: f32) -> F4 {
        F4(unsafe { std::arch::x86_64::_mm_set1_ps(x) })
    }

    #[inline(always)]
    fn zero() -> F4 {
        F4(unsafe { std::arch::x86_64::_mm_setzero_ps() })
    }

    #[inline(always)]
    fn add(self, o: F4) -> F4 {
        F4(unsafe { std::arch::x86_64::_mm_add_ps(self.0, o.0) })
    }

    #[inline(always)]
    fn sub(self, o: F4) -> F4 {
        F4(unsafe { std::arch::x86_64::_mm_sub_ps(self.0, o.0) })
    }

    #[inline(always)]
    fn mul(self, o: F4) -> F4 {
        F4(unsafe { std::arch::x86_64::_mm_mul_ps(self.0, o.0) })
    }

    #[inline(always)]
    fn div(self, o: F4) -> F4 {
        F4(unsafe { std::arch::x86_64::_mm_div_ps(self.0, o.0) })
    }

    /// `f32::max(x, 0.0)` per lane, `f32::sqrt` per lane (both correctly rounded or exact; a NaN
    /// lane gives 0 as with `f32::max`; the sign of a zero may differ, which no caller sees).
    #[inline(always)]
    fn max0_sqrt(self) -> F4 {
        use std::arch::x86_64::{_mm_max_ps, _mm_setzero_ps, _mm_sqrt_ps};
        F4(unsafe { _mm_sqrt_ps(_mm_max_ps(self.0, _mm_setzero_ps())) })
    }

    /// Per lane `if sd <= min { 0.0 } else { x.clamp(-1.0, 1.0) }` (a ZNCC score). `maxps` and
    /// `minps` return their second operand when either is NaN, so a NaN `x` stays the same NaN as
    /// with `f32::clamp`; a NaN `sd` is not `<= min`, as in the scalar comparison.
    #[inline(always)]
    fn clamp1_unless_flat(self, sd: F4, min: F4) -> F4 {
        use std::arch::x86_64::{_mm_andnot_ps, _mm_cmple_ps, _mm_max_ps, _mm_min_ps, _mm_set1_ps};
        unsafe {
            let c = _mm_min_ps(_mm_set1_ps(1.0), _mm_max_ps(_mm_set1_ps(-1.0), self.0));
            F4(_mm_andnot_ps(_mm_cmple_ps(sd.0, min.0), c))
        }
    }

    /// The four lanes.
    #[inline(always)]
    fn lanes(self) -> [f32; 4] {
        let mut out = [0.0f32; 4];
        unsafe { std::arch::x86_64::_mm_storeu_ps(out.as_mut_ptr(), self.0) };
        out
    }

    /// The 4x4 transpose: lane `l` of output `k` is lane `k` of input `l` (shuffles only).
    #[inline(always)]
    fn transpose(r: [F4; 4]) -> [F4; 4] {
        use std::arch::x86_64::{_mm_movehl_ps, _mm_movelh_ps, _mm_unpackhi_ps, _mm_unpacklo_ps};
        unsafe {
            let t0 = _mm_unpacklo_ps(r[0].0, r[1].0);
            let t1 = _mm_unpacklo_ps(r[2].0, r[3].0);
            let t2 = _mm_unpackhi_ps(r[0].0, r[1].0);
            let t3 = _mm_unpackhi_ps(r[2].0, r[3].0);
            [
                F4(_mm_movelh_ps(t0, t1)),
                F4(_mm_movehl_ps(t1, t0)),
                F4(_mm_movelh_ps(t2, t3)),
                F4(_mm_movehl_ps(t3, t2)),
            ]
        }
    }
}

/// The portable [`F4`]: four lanes in a plain array (the compiler maps what it can to SIMD). On
/// x86-64 only the tests use it (against the SSE version).
#[derive(Clone, Copy, Debug)]
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
struct F4Array([f32; 4]);

#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
impl F4Array {
    #[inline(always)]
    fn load(s: &[f32], o: usize) -> Self {
        let c = &s[o..o + 4];
        Self([c[0], c[1], c[2], c[3]])
    }

    #[inline(always)]
    fn from_array(a: [f32; 4]) -> Self {
        Self(a)
    }

    #[inline(always)]
    fn store(self, s: &mut [f32], o: usize) {
        s[o..o + 4].copy_from_slice(&self.0);
    }

    #[inline(always)]
    fn splat(x: f32) -> Self {
        Self([x; 4])
    }

    #[inline(always)]
    fn zero() -> Self {
        Self([0.0; 4])
    }

    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] + o.0[i]))
    }

    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] - o.0[i]))
    }

    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] * o.0[i]))
    }

    #[inline(always)]
    fn div(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] / o.0[i]))
    }

    #[inline(always)]
    fn max0_sqrt(self) -> Self {
        Self(self.0.map(|x| x.max(0.0).sqrt()))
    }

    #[inline(always)]
    fn lerp(a: Self, b: Self, t: Self) -> Self {
        a.add(t.mul(b.sub(a)))
    }

    #[inline(always)]
    fn clamp1_unless_flat(self, sd: Self, min: Self) -> Self {
        Self(std::array::from_fn(|l| {
            if sd.0[l] <= min.0[l] {
                0.0
            } else {
                self.0[l].clamp(-1.0, 1.0)
            }
        }))
    }

    #[inline(always)]
    fn lanes(self) -> [f32; 4] {
        self.0
    }

    #[inline(always)]
    fn transpose(r: [Self; 4]) -> [Self; 4] {
        std::array::from_fn(|k| Self(std::array::from_fn(|l| r[l].0[k])))
    }
}

#[cfg(target_arch = "x86_64")]
impl F4 {
    /// `a + t * (b - a)` per lane (the linear interpolation of [`hlerp`] and [`sample_n`]).
    #[inline(always)]
    fn lerp(a: F4, b: F4, t: F4) -> F4 {
        a.add(t.mul(b.sub(a)))
    }
}

/// [`moments_n`] computed on `W = 4 C >= N` columns (`C` whole [`F4`] vectors per row) of which
/// only the first `N` enter the sums: each of those columns gets exactly the operations of
/// [`moments_n`], and the final sums run over the same `N` values in the same order, so the
/// result is bit-identical. Needs `W + 1` image values from `ix` in every row (`ix + W < width`)
/// and `(N - 1) N + W` weight values (the extra columns read whatever follows; they are
/// discarded).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn moments_wide<const N: usize, const C: usize, const W1: usize, const AW: usize>(
    img: &GrayImage,
    ix: usize,
    iy: usize,
    ax: f32,
    ay: f32,
    a: &[f32],
    b: &[f32],
) -> [f32; 4] {
    debug_assert!(W1 == 4 * C + 1 && AW == (N - 1) * N + 4 * C);
    let wu = img.width;
    let d = &img.data;
    // The `N + 1` image rows (`W1` values each) and the weights as fixed-size arrays: one bounds
    // check each, none in the loops. The callers guarantee the lengths.
    let mut rows = [&[0.0f32; W1]; 2 * MAX_R + 2];
    for (j, row) in rows.iter_mut().enumerate().take(N + 1) {
        match d
            .get((iy + j) * wu + ix..)
            .and_then(|r| r.first_chunk::<W1>())
        {
            Some(r) => *row = r,
            None => return moments_n::<N>(img, ix, iy, ax, ay, a, b),
        }
    }
    let (Some(a), Some(b)) = (a.first_chunk::<AW>(), b.first_chunk::<AW>()) else {
        return moments_n::<N>(img, ix, iy, ax, ay, a, b);
    };
    let (axv, ayv) = (F4::splat(ax), F4::splat(ay));
    // Horizontal interpolation of vector `c` of image row `j` (see `hlerp`).
    let hl = |j: usize, c: usize| {
        let r: &[f32] = rows[j];
        F4::lerp(F4::load(r, 4 * c), F4::load(r, 4 * c + 1), axv)
    };
    // One vector column at a time (7 live registers: no spills); each lane still accumulates its
    // rows in order.
    let z = [[0.0f32; 4]; C];
    let (mut s, mut s2, mut sa, mut sb) = (z, z, z, z);
    for c in 0..C {
        let (mut vs, mut vs2, mut vsa, mut vsb) = (F4::zero(), F4::zero(), F4::zero(), F4::zero());
        let mut top = hl(0, c);
        for j in 0..N {
            let bot = hl(j + 1, c);
            let p = F4::lerp(top, bot, ayv);
            vs = vs.add(p);
            vs2 = vs2.add(p.mul(p));
            vsa = vsa.add(F4::load(a, j * N + 4 * c).mul(p));
            vsb = vsb.add(F4::load(b, j * N + 4 * c).mul(p));
            top = bot;
        }
        (s[c], s2[c], sa[c], sb[c]) = (vs.lanes(), vs2.lanes(), vsa.lanes(), vsb.lanes());
    }
    let first = |v: &[[f32; 4]; C]| {
        let mut acc = 0.0f32;
        for i in 0..N {
            acc += v[i / 4][i % 4];
        }
        acc
    };
    [first(&s), first(&s2), first(&sa), first(&sb)]
}

/// Moments of the bilinearly sampled patch `p` of `img` at `(x, y)` (same geometry as
/// [`sample_patch`], border clamped) against two weight patches (row-major, at least `(2r+1)^2`
/// values): `(Σp, Σp², Σ a·p, Σ b·p)`. Fused so that LK and ZNCC need no intermediate buffer; the
/// inside case is specialised per patch side.
#[inline]
pub fn patch_moments(img: &GrayImage, x: f32, y: f32, r: usize, a: &[f32], b: &[f32]) -> [f32; 4] {
    match r {
        2 => moments_at::<5, 2, 9, 28>(img, x, y, a, b),
        3 => moments_at::<7, 2, 9, 50>(img, x, y, a, b),
        4 => moments_at::<9, 3, 13, 84>(img, x, y, a, b),
        _ => moments_any(img, x, y, r, a, b),
    }
}

/// [`patch_moments`] for a patch of side `N` (`C` vectors per row on the wide path), inlined
/// into the LK and ZNCC loops.
#[inline(always)]
fn moments_at<const N: usize, const C: usize, const W1: usize, const AW: usize>(
    img: &GrayImage,
    x: f32,
    y: f32,
    a: &[f32],
    b: &[f32],
) -> [f32; 4] {
    let r = N / 2;
    let fx0 = floor(x);
    let fy0 = floor(y);
    let ax = x - fx0;
    let ay = y - fy0;
    let ix = fx0 as isize - r as isize;
    let iy = fy0 as isize - r as isize;
    let w = img.width as isize;
    let h = img.height as isize;
    if ix >= 0 && iy >= 0 && ix + (N as isize) < w && iy + (N as isize) < h {
        let (ix, iy) = (ix as usize, iy as usize);
        // Whole-vector rows where the image and the weight buffers are long enough.
        let wd = 4 * C;
        if ix + wd < img.width && a.len().min(b.len()) >= (N - 1) * N + wd {
            return moments_wide::<N, C, W1, AW>(img, ix, iy, ax, ay, a, b);
        }
        return moments_n::<N>(img, ix, iy, ax, ay, a, b);
    }
    moments_border_n::<N, C, AW>(img, ix, iy, ax, ay, a, b)
}

/// [`moments_border`] for the matcher's patch side `N` (`C = ceil(N / 4)` vectors per row): the
/// same clamped taps, the same 4-weight formula on [`F4`] lanes and the same raster-order sums,
/// with every loop bound a constant; with weight patches of at least `AW` values the four sums
/// run as the lanes of one accumulator (see below), so the same bits.
#[inline(never)]
#[allow(clippy::too_many_arguments)]
fn moments_border_n<const N: usize, const C: usize, const AW: usize>(
    img: &GrayImage,
    ix: isize,
    iy: isize,
    ax: f32,
    ay: f32,
    a: &[f32],
    b: &[f32],
) -> [f32; 4] {
    debug_assert!(N <= 2 * MAX_R + 1 && C == N.div_ceil(4));
    let (w00, w10, w01, w11) = (
        (1.0 - ax) * (1.0 - ay),
        ax * (1.0 - ay),
        (1.0 - ax) * ay,
        ax * ay,
    );
    let (w, h) = (img.width as isize, img.height as isize);
    // Clamped column indices and row offsets of the `N + 1` taps per axis (`clamped_axes`).
    let (mut cols, mut rows) = ([0usize; 2 * MAX_R + 2], [0usize; 2 * MAX_R + 2]);
    for k in 0..=N {
        cols[k] = (ix + k as isize).clamp(0, w - 1) as usize;
        rows[k] = (iy + k as isize).clamp(0, h - 1) as usize * img.width;
    }
    let d = &img.data;
    // The clamped rows gathered once (columns past `N` are zero; they only reach the discarded
    // lanes).
    let mut g = [[0.0f32; 16]; 2 * MAX_R + 2];
    for (gk, &r) in g.iter_mut().zip(&rows).take(N + 1) {
        for (gi, &c) in gk.iter_mut().zip(&cols).take(N + 1) {
            *gi = d[r + c];
        }
    }
    let (v00, v10, v01, v11) = (
        F4::splat(w00),
        F4::splat(w10),
        F4::splat(w01),
        F4::splat(w11),
    );
    let sample = |j: usize, c: usize| {
        let (g0, g1, o) = (&g[j], &g[j + 1], 4 * c);
        v00.mul(F4::load(g0, o))
            .add(v10.mul(F4::load(g0, o + 1)))
            .add(v01.mul(F4::load(g1, o)))
            .add(v11.mul(F4::load(g1, o + 1)))
    };
    if let (Some(a), Some(b)) = (a.first_chunk::<AW>(), b.first_chunk::<AW>()) {
        // The four raster-order sums as the lanes of one accumulator: the products of 4 samples
        // `[p, p², a p, b p]` (one vector each) transposed into one vector per sample, added
        // sample by sample (the lanes past the patch row are not added).
        let mut acc = F4::zero();
        for j in 0..N {
            for c in 0..C {
                let p = sample(j, c);
                let o = j * N + 4 * c;
                let (pa, pb) = (F4::load(a, o).mul(p), F4::load(b, o).mul(p));
                let t = F4::transpose([p, p.mul(p), pa, pb]);
                for tk in t.iter().take(N - 4 * c) {
                    acc = acc.add(*tk);
                }
            }
        }
        return acc.lanes();
    }
    let (a, b) = (&a[..N * N], &b[..N * N]);
    let (mut s, mut s2, mut sa, mut sb) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
    for j in 0..N {
        let mut row = [[0.0f32; 4]; C];
        for (c, out) in row.iter_mut().enumerate() {
            *out = sample(j, c).lanes();
        }
        let (aj, bj) = (&a[j * N..j * N + N], &b[j * N..j * N + N]);
        for (i, &p) in row.as_flattened()[..N].iter().enumerate() {
            s += p;
            s2 += p * p;
            sa += aj[i] * p;
            sb += bj[i] * p;
        }
    }
    [s, s2, sa, sb]
}

/// [`patch_moments`] for the other radii (no wide path).
#[inline(never)]
fn moments_any(img: &GrayImage, x: f32, y: f32, r: usize, a: &[f32], b: &[f32]) -> [f32; 4] {
    let n = 2 * r + 1;
    let fx0 = floor(x);
    let fy0 = floor(y);
    let ax = x - fx0;
    let ay = y - fy0;
    let ix = fx0 as isize - r as isize;
    let iy = fy0 as isize - r as isize;
    let w = img.width as isize;
    let h = img.height as isize;
    if ix >= 0 && iy >= 0 && ix + (n as isize) < w && iy + (n as isize) < h {
        let (ix, iy) = (ix as usize, iy as usize);
        match r {
            1 => return moments_n::<3>(img, ix, iy, ax, ay, a, b),
            2 => return moments_n::<5>(img, ix, iy, ax, ay, a, b),
            3 => return moments_n::<7>(img, ix, iy, ax, ay, a, b),
            4 => return moments_n::<9>(img, ix, iy, ax, ay, a, b),
            _ => {}
        }
    }
    moments_border(img, ix, iy, ax, ay, n, a, b)
}

/// [`patch_moments`] of a side-`n` patch with top-left integer sample `(ix, iy)` that is not
/// inside the image (or of a side without a specialised path): border-clamped 4-weight bilinear
/// samples, summed in raster order.
#[inline(never)]
#[allow(clippy::too_many_arguments)]
fn moments_border(
    img: &GrayImage,
    ix: isize,
    iy: isize,
    ax: f32,
    ay: f32,
    n: usize,
    a: &[f32],
    b: &[f32],
) -> [f32; 4] {
    let (w00, w10, w01, w11) = (
        (1.0 - ax) * (1.0 - ay),
        ax * (1.0 - ay),
        (1.0 - ax) * ay,
        ax * ay,
    );
    let (mut s, mut s2, mut sa, mut sb) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
    if n > CLAMPED_MAX {
        // The same sums, clamped sample by sample (patches larger than any the matcher uses).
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
        return [s, s2, sa, sb];
    }
    let (cols, rows) = clamped_axes(img, ix, iy, n);
    let d = &img.data;
    if n <= 2 * MAX_R + 1 {
        // The matcher's patches: the clamped rows gathered once into a contiguous buffer, the
        // samples of a row on `F4` lanes (the same 4-weight formula per lane), then the sums in
        // raster order as below.
        let mut g = [[0.0f32; 16]; 2 * MAX_R + 2];
        for (gk, &r) in g.iter_mut().zip(&rows[..=n]) {
            for (gi, &c) in gk.iter_mut().zip(&cols[..=n]) {
                *gi = d[r + c];
            }
        }
        let (v00, v10, v01, v11) = (
            F4::splat(w00),
            F4::splat(w10),
            F4::splat(w01),
            F4::splat(w11),
        );
        let mut row = [0.0f32; 12];
        for j in 0..n {
            let (g0, g1) = (&g[j], &g[j + 1]);
            for o in (0..n).step_by(4) {
                let p = v00
                    .mul(F4::load(g0, o))
                    .add(v10.mul(F4::load(g0, o + 1)))
                    .add(v01.mul(F4::load(g1, o)))
                    .add(v11.mul(F4::load(g1, o + 1)));
                p.store(&mut row, o);
            }
            for (i, &p) in row[..n].iter().enumerate() {
                s += p;
                s2 += p * p;
                sa += a[j * n + i] * p;
                sb += b[j * n + i] * p;
            }
        }
        return [s, s2, sa, sb];
    }
    for j in 0..n {
        let (r0, r1) = (rows[j], rows[j + 1]);
        for i in 0..n {
            let (c0, c1) = (cols[i], cols[i + 1]);
            let p = w00 * d[r0 + c0] + w10 * d[r0 + c1] + w01 * d[r1 + c0] + w11 * d[r1 + c1];
            s += p;
            s2 += p * p;
            sa += a[j * n + i] * p;
            sb += b[j * n + i] * p;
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
    pub t: [f32; MAX_NP],
    /// Normalised `dI/dx` (per level pixel).
    pub gx: [f32; MAX_NP],
    /// Normalised `dI/dy`.
    pub gy: [f32; MAX_NP],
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
                // Plain loops: `copy_from_slice` of 5-9 values is a libc call each.
                let (ri, rx, ry) = (
                    &lev.img.data[k0..k0 + n],
                    &lev.gx.data[k0..k0 + n],
                    &lev.gy.data[k0..k0 + n],
                );
                let o = j * n;
                let dst = tpl.t[o..o + n]
                    .iter_mut()
                    .zip(&mut tpl.gx[o..o + n])
                    .zip(&mut tpl.gy[o..o + n]);
                for (((dt, dx), dy), ((&a, &b), &c)) in dst.zip(ri.iter().zip(rx).zip(ry)) {
                    *dt = a;
                    *dx = b;
                    *dy = c;
                }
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
            t: [0.0; MAX_NP],
            gx: [0.0; MAX_NP],
            gy: [0.0; MAX_NP],
            hinv: [0.0; 3],
            gt: [0.0; 2],
            energy: [0.0; 2],
            ok: false,
        }
    }

    /// Normalises the raw patch in place and computes the Hessian (two passes, 8-lane sums). The
    /// buffer entries past the patch are zeroed.
    fn finish(&mut self) {
        let n = self.n();
        let np = padded(n);
        let nf = n as f32;
        for buf in [&mut self.t, &mut self.gx, &mut self.gy] {
            buf[n..np].fill(0.0);
        }
        let (t, gx, gy) = (&mut self.t[..np], &mut self.gx[..np], &mut self.gy[..np]);
        // Each 8-lane accumulator of the scalar formulation is two `F4` halves (lanes 0-3, 4-7);
        // `hsum2` adds them in `hsum`'s order.
        let z = [F4::zero(); 2];
        let (mut st, mut st2, mut sx, mut sy, mut ex, mut ey) = (z, z, z, z, z, z);
        for k in (0..np).step_by(LANES) {
            for h in 0..2 {
                let o = k + 4 * h;
                let (tc, xc, yc) = (F4::load(t, o), F4::load(gx, o), F4::load(gy, o));
                st[h] = st[h].add(tc);
                st2[h] = st2[h].add(tc.mul(tc));
                sx[h] = sx[h].add(xc);
                sy[h] = sy[h].add(yc);
                ex[h] = ex[h].add(xc.mul(xc));
                ey[h] = ey[h].add(yc.mul(yc));
            }
        }
        let (m, s) = std_from(hsum2(st), hsum2(st2), nf);
        self.energy = [hsum2(ex) / nf, hsum2(ey) / nf];
        let ok = s > MIN_STD;
        let inv = if ok { 1.0 / s } else { 0.0 };
        let (mgx, mgy) = (hsum2(sx) / nf, hsum2(sy) / nf);
        let (mv, mxv, myv, invv) = (F4::splat(m), F4::splat(mgx), F4::splat(mgy), F4::splat(inv));
        let (mut a, mut b, mut c, mut gtx, mut gty) = (z, z, z, z, z);
        for k in (0..np).step_by(LANES) {
            for h in 0..2 {
                let o = k + 4 * h;
                // Zero past the patch: keeps the padding at 0 and out of the sums.
                let mk = if o + 4 <= n {
                    invv
                } else {
                    F4::from_array(std::array::from_fn(|i| if o + i < n { inv } else { 0.0 }))
                };
                let tk = F4::load(t, o).sub(mv).mul(mk);
                let xk = F4::load(gx, o).sub(mxv).mul(mk);
                let yk = F4::load(gy, o).sub(myv).mul(mk);
                tk.store(t, o);
                xk.store(gx, o);
                yk.store(gy, o);
                a[h] = a[h].add(xk.mul(xk));
                b[h] = b[h].add(xk.mul(yk));
                c[h] = c[h].add(yk.mul(yk));
                gtx[h] = gtx[h].add(xk.mul(tk));
                gty[h] = gty[h].add(yk.mul(tk));
            }
        }
        let (a, b, c) = (hsum2(a), hsum2(b), hsum2(c));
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
        self.gt = [hsum2(gtx), hsum2(gty)];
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
        let [s, s2, st, _] = patch_moments(img, x, y, self.r, &self.t, &self.t);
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
    pub fn track(&self, lev: &Level, x: f32, y: f32, iters: usize, eps: f32) -> (f32, f32) {
        let img = &lev.img;
        let (gx, gy) = (&self.gx[..], &self.gy[..]);
        // The moments specialised per patch side and inlined into the loop (same function).
        match self.r {
            2 => self.track_with(x, y, iters, eps, |x, y| {
                moments_at::<5, 2, 9, 28>(img, x, y, gx, gy)
            }),
            3 => self.track_with(x, y, iters, eps, |x, y| {
                moments_at::<7, 2, 9, 50>(img, x, y, gx, gy)
            }),
            4 => self.track_with(x, y, iters, eps, |x, y| {
                moments_at::<9, 3, 13, 84>(img, x, y, gx, gy)
            }),
            r => self.track_with(x, y, iters, eps, |x, y| patch_moments(img, x, y, r, gx, gy)),
        }
    }

    /// [`Template::track`] with `moments(x, y)` = the moments of the patch at `(x, y)` against the
    /// gradients.
    #[inline(always)]
    fn track_with(
        &self,
        mut x: f32,
        mut y: f32,
        iters: usize,
        eps: f32,
        moments: impl Fn(f32, f32) -> [f32; 4],
    ) -> (f32, f32) {
        if !self.ok {
            return (x, y);
        }
        let n = self.n();
        let maxstep = self.r as f32;
        for _ in 0..iters {
            let [s, s2, sx, sy] = moments(x, y);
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
    search_with(tpl, lev, x0, y0, rad, &mut SearchScratch::default())
}

/// Reusable buffers of [`search_with`] (avoids zeroing kilobytes of stack per search).
#[derive(Clone, Debug, Default)]
pub struct SearchScratch {
    buf: Vec<f32>,
    st: Vec<f32>,
    hs: Vec<f32>,
    hs2: Vec<f32>,
}

/// [`search`] with caller-owned buffers; identical results.
pub fn search_with(
    tpl: &Template,
    lev: &Level,
    x0: f32,
    y0: f32,
    rad: i32,
    sc: &mut SearchScratch,
) -> (f32, f32, f32, f32) {
    let r = tpl.r;
    let rad = rad.max(0) as usize;
    // Fixed-size versions of the common shapes (same operations in the same order: identical
    // results, no loop overhead on 3-9 element loops).
    match (r, rad) {
        (2, 2) => return search_n::<5, 5, 2, 9>(tpl, lev, x0, y0),
        (2, 1) => return search_n::<5, 3, 1, 7>(tpl, lev, x0, y0),
        (2, 3) => return search_n::<5, 7, 2, 11>(tpl, lev, x0, y0),
        (2, 4) => return search_n::<5, 9, 3, 13>(tpl, lev, x0, y0),
        (3, 2) => return search_n::<7, 5, 2, 11>(tpl, lev, x0, y0),
        _ => {}
    }
    search_any(tpl, lev, x0, y0, rad, sc)
}

/// Row length of the padded search buffer of [`search_n`]: room for `N - 1 + 4 NV` values for
/// every fixed shape (at most 16).
const SEARCH_ROW: usize = 16;

/// The `SIDE x SIDE` bilinear search region of [`search_n`] centred at `(x, y)`, rows padded to
/// [`SEARCH_ROW`]: in each row the first `SIDE` values are [`sample_patch`]'s (same operations, so
/// the same bits); the values past them (more interpolated image columns, or zeros) only reach the
/// discarded lanes past the candidates. Inside the image the rows are written straight from the
/// vector registers (no zeroed buffer, no copy).
#[inline(always)]
fn search_rows<const SIDE: usize>(img: &GrayImage, x: f32, y: f32) -> [[f32; SEARCH_ROW]; SIDE] {
    let r = SIDE / 2;
    let (fx0, fy0) = (floor(x), floor(y));
    let (ax, ay) = (x - fx0, y - fy0);
    let (ix, iy) = (fx0 as isize - r as isize, fy0 as isize - r as isize);
    // `sample_patch`'s conditions for its `sample_wide` path (which implies its inside test).
    if ix >= 0 && iy >= 0 && iy + (SIDE as isize) < img.height as isize {
        let (ixu, iyu) = (ix as usize, iy as usize);
        let rows = match SIDE {
            7 if ixu + 8 < img.width => rows_wide::<SIDE, 2, 9>(img, ixu, iyu, ax, ay),
            9 if ixu + 12 < img.width => rows_wide::<SIDE, 3, 13>(img, ixu, iyu, ax, ay),
            _ => None,
        };
        if let Some(rows) = rows {
            return rows;
        }
    }
    let mut flat = [[0.0f32; SIDE]; SIDE];
    sample_patch(img, x, y, r, flat.as_flattened_mut());
    let mut buf = [[0.0f32; SEARCH_ROW]; SIDE];
    for (b, f) in buf.iter_mut().zip(&flat) {
        b[..SIDE].copy_from_slice(f);
    }
    buf
}

/// [`sample_wide`] of a side-`SIDE` region (top-left integer sample `(ix, iy)`, `W = 4 C` columns,
/// `4 C <= SEARCH_ROW`) into whole padded rows; `None` if the image rows are too short.
#[inline(always)]
fn rows_wide<const SIDE: usize, const C: usize, const W1: usize>(
    img: &GrayImage,
    ix: usize,
    iy: usize,
    ax: f32,
    ay: f32,
) -> Option<[[f32; SEARCH_ROW]; SIDE]> {
    debug_assert!(W1 == 4 * C + 1 && 4 * C <= SEARCH_ROW);
    let wu = img.width;
    let d = &img.data;
    // The last row read must exist (then so do all before it).
    d.get((iy + SIDE) * wu + ix..)?.first_chunk::<W1>()?;
    let (axv, ayv) = (F4::splat(ax), F4::splat(ay));
    let row_at = |j: usize| &d[(iy + j) * wu + ix..(iy + j) * wu + ix + W1];
    let hl = |r: &[f32], c: usize| F4::lerp(F4::load(r, 4 * c), F4::load(r, 4 * c + 1), axv);
    let r0 = row_at(0);
    let mut top = [F4::zero(); C];
    for (c, t) in top.iter_mut().enumerate() {
        *t = hl(r0, c);
    }
    // `from_fn` builds the rows in index order.
    Some(std::array::from_fn(|j| {
        let r1 = row_at(j + 1);
        let mut row = [0.0f32; SEARCH_ROW];
        for (c, t) in top.iter_mut().enumerate() {
            let bot = hl(r1, c);
            F4::lerp(*t, bot, ayv).store(&mut row, 4 * c);
            *t = bot;
        }
        row
    }))
}

/// [`search_with`] for patch side `N = 2r+1`, `NC = 2 rad + 1` candidates per axis (`NV =
/// ceil(NC / 4)` vectors of candidates per row) and sampled region side `SIDE = N + NC - 1`, on
/// stack arrays. Same sums in the same order as [`search_any`]: every candidate column `ox` is
/// one lane, and the lanes past `NC` are discarded.
#[inline(never)]
fn search_n<const N: usize, const NC: usize, const NV: usize, const SIDE: usize>(
    tpl: &Template,
    lev: &Level,
    x0: f32,
    y0: f32,
) -> (f32, f32, f32, f32) {
    debug_assert!(SIDE == N + NC - 1 && tpl.r * 2 + 1 == N && NV == NC.div_ceil(4));
    debug_assert!(N - 1 + 4 * NV <= SEARCH_ROW);
    let rad = NC / 2;
    let nf = (N * N) as f32;
    let buf = search_rows::<SIDE>(&lev.img, x0, y0);
    // Box sums of p and p^2 over each candidate window, horizontal part per row.
    let z = [F4::zero(); NV];
    let mut hs = [z; SIDE];
    let mut hs2 = [z; SIDE];
    for ((row, h1), h2) in buf.iter().zip(hs.iter_mut()).zip(hs2.iter_mut()) {
        for i in 0..N {
            for c in 0..NV {
                let p = F4::load(row, i + 4 * c);
                h1[c] = h1[c].add(p);
                h2[c] = h2[c].add(p.mul(p));
            }
        }
    }
    let mut st = [z; NC];
    for (oy, acc) in st.iter_mut().enumerate() {
        for j in 0..N {
            let row = &buf[oy + j];
            let tj = &tpl.t[j * N..(j + 1) * N];
            for (i, &tv) in tj.iter().enumerate() {
                let tv = F4::splat(tv);
                for (c, a) in acc.iter_mut().enumerate() {
                    *a = a.add(tv.mul(F4::load(row, i + 4 * c)));
                }
            }
        }
    }
    // Scores of all candidates (std_from and the normalisation, lane-wise).
    let (nv, minv) = (F4::splat(nf), F4::splat(MIN_STD));
    let mut score = [[[0.0f32; 4]; NV]; NC];
    for (oy, out) in score.iter_mut().enumerate() {
        for c in 0..NV {
            let (mut s, mut s2) = (F4::zero(), F4::zero());
            for j in 0..N {
                s = s.add(hs[oy + j][c]);
                s2 = s2.add(hs2[oy + j][c]);
            }
            let m = s.div(nv);
            let sd = s2.div(nv).sub(m.mul(m)).max0_sqrt();
            out[c] = st[oy][c]
                .div(sd.mul(nv))
                .clamp1_unless_flat(sd, minv)
                .lanes();
        }
    }
    let zc = score[rad][rad / 4][rad % 4];
    let mut best = (x0, y0, zc);
    for (oy, row) in score.iter().enumerate() {
        for (ox, &z) in row.as_flattened().iter().enumerate().take(NC) {
            if ox == rad && oy == rad {
                continue;
            }
            if z > best.2 {
                best = (x0 + ox as f32 - rad as f32, y0 + oy as f32 - rad as f32, z);
            }
        }
    }
    (best.0, best.1, best.2, zc)
}

/// [`search_with`] for any shape, on the scratch buffers.
fn search_any(
    tpl: &Template,
    lev: &Level,
    x0: f32,
    y0: f32,
    rad: usize,
    sc: &mut SearchScratch,
) -> (f32, f32, f32, f32) {
    let r = tpl.r;
    let big = r + rad;
    let side = 2 * big + 1;
    let n = 2 * r + 1;
    let nf = (n * n) as f32;
    let nc = 2 * rad + 1;
    let reset = |v: &mut Vec<f32>, len: usize| {
        v.clear();
        v.resize(len, 0.0);
    };
    reset(&mut sc.buf, side * side);
    reset(&mut sc.st, nc * nc);
    reset(&mut sc.hs, side * nc);
    reset(&mut sc.hs2, side * nc);
    let (buf, st, hs, hs2) = (&mut sc.buf, &mut sc.st, &mut sc.hs, &mut sc.hs2);
    sample_patch(&lev.img, x0, y0, big, buf);
    // Cross-correlation with the template for all candidates at once (`st`): for each template
    // sample, a contiguous row segment of candidates is accumulated (vectorisable axpy), fixed
    // order. Box sums of p and p^2 over each candidate window (`hs`, `hs2`): horizontal sums per
    // row, then vertical sums per candidate.
    for y in 0..side {
        let row = &buf[y * side..(y + 1) * side];
        let (h1, h2) = (
            &mut hs[y * nc..(y + 1) * nc],
            &mut hs2[y * nc..(y + 1) * nc],
        );
        for i in 0..n {
            for ((a, b), &p) in h1.iter_mut().zip(h2.iter_mut()).zip(&row[i..i + nc]) {
                *a += p;
                *b += p * p;
            }
        }
    }
    for oy in 0..nc {
        let acc = &mut st[oy * nc..(oy + 1) * nc];
        for j in 0..n {
            let row = &buf[(oy + j) * side..(oy + j + 1) * side];
            let tj = &tpl.t[j * n..(j + 1) * n];
            for (i, &tv) in tj.iter().enumerate() {
                for (a, &p) in acc.iter_mut().zip(&row[i..i + nc]) {
                    *a += tv * p;
                }
            }
        }
    }
    let score = |ox: usize, oy: usize| -> f32 {
        let (mut s, mut s2) = (0.0f32, 0.0f32);
        for j in 0..n {
            s += hs[(oy + j) * nc + ox];
            s2 += hs2[(oy + j) * nc + ox];
        }
        let (_, sd) = std_from(s, s2, nf);
        if sd <= MIN_STD {
            0.0
        } else {
            (st[oy * nc + ox] / (sd * nf)).clamp(-1.0, 1.0)
        }
    };
    let zc = score(rad, rad);
    let mut best = (x0, y0, zc);
    for oy in 0..nc {
        for ox in 0..nc {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Pyramid;

    fn texture(w: usize, h: usize) -> GrayImage {
        let mut s = 12345u64;
        let data = (0..w * h)
            .map(|k| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let (x, y) = ((k % w) as f32, (k / w) as f32);
                0.5 + 0.3 * (0.21 * x + 0.13 * y).sin() + 0.1 * ((s >> 40) as f32 / 16777216.0)
            })
            .collect();
        GrayImage::new(w, h, data).unwrap()
    }

    /// The fast floor equals `f32::floor` bit for bit (signed zeros, halves, large values, NaN).
    #[test]
    fn fast_floor_is_exact() {
        let mut v = vec![
            0.0f32,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            1.5,
            -1.5,
            8_388_607.5,
            -8_388_607.5,
            8_388_608.0,
            -8_388_609.0,
            3e9,
            -3e9,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            0.999_999_94,
            -0.999_999_94,
        ];
        v.extend((0..2000).map(|k| (k as f32 - 1000.0) * 0.037));
        for x in v {
            assert_eq!(floor(x).to_bits(), x.floor().to_bits(), "{x}");
        }
        assert!(floor(f32::NAN).is_nan());
    }

    /// The whole-vector moments give the exact-width moments' bits (every radius, positions
    /// across the image including the right border where the wide path does not apply).
    #[test]
    fn wide_moments_match_exact_width_moments() {
        let img = texture(61, 37);
        let wa: Vec<f32> = (0..MAX_NP)
            .map(|k| ((k * 37) % 17) as f32 * 0.1 - 0.8)
            .collect();
        let wb: Vec<f32> = (0..MAX_NP)
            .map(|k| ((k * 11) % 13) as f32 * 0.07 - 0.4)
            .collect();
        let mut wide_used = 0;
        for r in 1..=MAX_R {
            let n = 2 * r + 1;
            for k in 0..400 {
                let x = r as f32 + (k % 50) as f32 * 1.13 + 0.01 * (k % 7) as f32;
                let y = r as f32 + (k / 50) as f32 * 3.1 + 0.37;
                let (fx, fy) = (x.floor(), y.floor());
                let (ix, iy) = (fx as isize - r as isize, fy as isize - r as isize);
                if ix < 0 || iy < 0 || ix + n as isize >= 61 || iy + n as isize >= 37 {
                    continue;
                }
                let (ix, iy, ax, ay) = (ix as usize, iy as usize, x - fx, y - fy);
                let exact = match r {
                    1 => moments_n::<3>(&img, ix, iy, ax, ay, &wa, &wb),
                    2 => moments_n::<5>(&img, ix, iy, ax, ay, &wa, &wb),
                    3 => moments_n::<7>(&img, ix, iy, ax, ay, &wa, &wb),
                    _ => moments_n::<9>(&img, ix, iy, ax, ay, &wa, &wb),
                };
                let got = patch_moments(&img, x, y, r, &wa, &wb);
                assert_eq!(
                    got.map(f32::to_bits),
                    exact.map(f32::to_bits),
                    "r {r} at ({x}, {y})"
                );
                wide_used += usize::from(r > 1 && ix + if r == 4 { 12 } else { 8 } < 61);
            }
        }
        assert!(wide_used > 300, "{wide_used}");
    }

    /// The whole-vector patch sampling gives the exact-width sampling's bits.
    #[test]
    fn wide_sampling_matches_exact_width_sampling() {
        let img = texture(61, 37);
        let mut wide_used = 0;
        for r in [2usize, 3, 4] {
            let n = 2 * r + 1;
            for k in 0..300 {
                let x = r as f32 + (k % 50) as f32 * 1.13 + 0.01 * (k % 7) as f32;
                let y = r as f32 + (k / 50) as f32 * 4.1 + 0.37;
                let (fx, fy) = (x.floor(), y.floor());
                let (ix, iy) = (fx as isize - r as isize, fy as isize - r as isize);
                if ix < 0 || iy < 0 || ix + n as isize >= 61 || iy + n as isize >= 37 {
                    continue;
                }
                let (ix, iy, ax, ay) = (ix as usize, iy as usize, x - fx, y - fy);
                let mut exact = [0.0f32; MAX_N];
                match r {
                    2 => sample_n::<5>(&img, ix, iy, ax, ay, &mut exact),
                    3 => sample_n::<7>(&img, ix, iy, ax, ay, &mut exact),
                    _ => sample_n::<9>(&img, ix, iy, ax, ay, &mut exact),
                }
                let mut got = [0.0f32; MAX_N];
                sample_patch(&img, x, y, r, &mut got);
                assert_eq!(
                    got.map(f32::to_bits),
                    exact.map(f32::to_bits),
                    "r {r} at ({x}, {y})"
                );
                wide_used += usize::from(ix + if r == 4 { 12 } else { 8 } < 61);
            }
        }
        assert!(wide_used > 300, "{wide_used}");
    }

    fn hsum(v: [f32; LANES]) -> f32 {
        ((v[0] + v[4]) + (v[1] + v[5])) + ((v[2] + v[6]) + (v[3] + v[7]))
    }

    /// The scalar 8-lane `Template::finish` the `F4` version replaced.
    fn finish_reference(tpl: &mut Template) {
        let n = tpl.n();
        let np = padded(n);
        let nf = n as f32;
        for buf in [&mut tpl.t, &mut tpl.gx, &mut tpl.gy] {
            buf[n..np].fill(0.0);
        }
        let (t, gx, gy) = (&mut tpl.t[..np], &mut tpl.gx[..np], &mut tpl.gy[..np]);
        let z = [0.0f32; LANES];
        let (mut st, mut st2, mut sx, mut sy, mut ex, mut ey) = (z, z, z, z, z, z);
        for ((tc, xc), yc) in t
            .chunks_exact(LANES)
            .zip(gx.chunks_exact(LANES))
            .zip(gy.chunks_exact(LANES))
        {
            for i in 0..LANES {
                st[i] += tc[i];
                st2[i] += tc[i] * tc[i];
                sx[i] += xc[i];
                sy[i] += yc[i];
                ex[i] += xc[i] * xc[i];
                ey[i] += yc[i] * yc[i];
            }
        }
        let (m, s) = std_from(hsum(st), hsum(st2), nf);
        tpl.energy = [hsum(ex) / nf, hsum(ey) / nf];
        let ok = s > MIN_STD;
        let inv = if ok { 1.0 / s } else { 0.0 };
        let (mgx, mgy) = (hsum(sx) / nf, hsum(sy) / nf);
        let (mut a, mut b, mut c, mut gtx, mut gty) = (z, z, z, z, z);
        for (ci, ((tc, xc), yc)) in t
            .chunks_exact_mut(LANES)
            .zip(gx.chunks_exact_mut(LANES))
            .zip(gy.chunks_exact_mut(LANES))
            .enumerate()
        {
            for i in 0..LANES {
                // Zero past the patch: keeps the padding at 0 and out of the sums.
                let mk = if ci * LANES + i < n { inv } else { 0.0 };
                let tk = (tc[i] - m) * mk;
                let xk = (xc[i] - mgx) * mk;
                let yk = (yc[i] - mgy) * mk;
                tc[i] = tk;
                xc[i] = xk;
                yc[i] = yk;
                a[i] += xk * xk;
                b[i] += xk * yk;
                c[i] += yk * yk;
                gtx[i] += xk * tk;
                gty[i] += yk * tk;
            }
        }
        let (a, b, c) = (hsum(a), hsum(b), hsum(c));
        // Small Tikhonov term keeps edge-only patches (rank one) from producing huge steps along the
        // edge: the update along the edge direction is then ~0.
        let reg = 1e-3 * (a + c) + 1e-6;
        let (a, c) = (a + reg, c + reg);
        let det = a * c - b * b;
        tpl.ok = ok && det > 0.0 && det.is_finite();
        tpl.hinv = if tpl.ok {
            [c / det, -b / det, a / det]
        } else {
            [0.0; 3]
        };
        tpl.gt = [hsum(gtx), hsum(gty)];
    }

    /// `Template::finish` on `F4` halves gives the bits of the scalar 8-lane version, for every
    /// radius and sub-pixel templates across the image (border ones included).
    #[test]
    fn finish_matches_scalar_reference() {
        let pyr = Pyramid::new(&texture(96, 80)).unwrap();
        let mut checked = 0;
        for l in 0..3 {
            let lev = &pyr.levels[l];
            for r in 1..=MAX_R {
                for k in 0..40 {
                    let (x, y) = (-2.3 + 1.37 * k as f32, 0.61 * k as f32 - 1.1);
                    let got = Template::at(lev, x, y, r);
                    let mut want = Template::empty(r);
                    let n = (2 * r + 1) * (2 * r + 1);
                    sample_patch(&lev.img, x, y, r, &mut want.t[..n]);
                    sample_patch(&lev.gx, x, y, r, &mut want.gx[..n]);
                    sample_patch(&lev.gy, x, y, r, &mut want.gy[..n]);
                    finish_reference(&mut want);
                    let b = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                    assert_eq!(b(&got.t), b(&want.t), "t l {l} r {r} k {k}");
                    assert_eq!(b(&got.gx), b(&want.gx));
                    assert_eq!(b(&got.gy), b(&want.gy));
                    assert_eq!(b(&got.hinv), b(&want.hinv));
                    assert_eq!(b(&got.gt), b(&want.gt));
                    assert_eq!(b(&got.energy), b(&want.energy));
                    assert_eq!(got.ok, want.ok);
                    checked += usize::from(got.ok);
                }
            }
        }
        assert!(checked > 300, "{checked}");
    }

    /// The SSE `F4` and the portable `F4Array` give the same bits lane by lane (the portable one
    /// is what non-x86 builds use), on ordinary and awkward values.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn sse_lanes_match_portable_lanes() {
        let mut v = vec![
            0.0f32,
            -0.0,
            1.0,
            -1.5,
            1e-40,
            -3e38,
            3e38,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            0.1,
            7.25,
        ];
        v.extend((0..52).map(|k| ((k * 7919) % 113) as f32 * 0.37 - 20.0));
        let b = |x: [f32; 4]| x.map(f32::to_bits);
        for k in (0..v.len() - 8).step_by(3) {
            let (x, y) = (F4::load(&v, k), F4::load(&v, k + 4));
            let (xa, ya) = (F4Array::load(&v, k), F4Array::load(&v, k + 4));
            assert_eq!(b(x.add(y).lanes()), b(xa.add(ya).lanes()), "add at {k}");
            assert_eq!(b(x.sub(y).lanes()), b(xa.sub(ya).lanes()), "sub at {k}");
            assert_eq!(b(x.mul(y).lanes()), b(xa.mul(ya).lanes()), "mul at {k}");
            let (q, qa) = (x.div(y).lanes(), xa.div(ya).lanes());
            for l in 0..4 {
                // Division by zero or of infinities: both NaN (the payload may differ).
                assert!(q[l].to_bits() == qa[l].to_bits() || (q[l].is_nan() && qa[l].is_nan()));
            }
            // max(x, 0) then sqrt: equal except for the sign of a zero, which no caller sees.
            let (m, ma) = (x.max0_sqrt().lanes(), xa.max0_sqrt().lanes());
            for l in 0..4 {
                assert!(m[l].to_bits() == ma[l].to_bits() || (m[l] == 0.0 && ma[l] == 0.0));
            }
            let t = F4::splat(v[k + 1]);
            let ta = F4Array::splat(v[k + 1]);
            assert_eq!(
                b(F4::lerp(x, y, t).lanes()),
                b(F4Array::lerp(xa, ya, ta).lanes()),
                "lerp at {k}"
            );
            let min = F4::splat(v[k + 2]);
            let mina = F4Array::splat(v[k + 2]);
            assert_eq!(
                b(x.clamp1_unless_flat(y, min).lanes()),
                b(xa.clamp1_unless_flat(ya, mina).lanes()),
                "clamp1_unless_flat at {k}"
            );
            let mut out = [0.0f32; 4];
            let mut outa = [0.0f32; 4];
            x.store(&mut out, 0);
            xa.store(&mut outa, 0);
            assert_eq!(b(out), b(outa));
            assert_eq!(
                b(F4::from_array(out).lanes()),
                b(F4Array::from_array(out).lanes())
            );
            let rows: [[f32; 4]; 4] =
                std::array::from_fn(|r| std::array::from_fn(|l| v[(k + 4 * r + l) % v.len()]));
            let t = F4::transpose(rows.map(F4::from_array));
            let ta = F4Array::transpose(rows.map(F4Array::from_array));
            for (o, (tv, tav)) in t.iter().zip(&ta).enumerate() {
                let want: [f32; 4] = std::array::from_fn(|l| rows[l][o]);
                assert_eq!(b(tv.lanes()), b(want), "transpose at {k}");
                assert_eq!(b(tav.lanes()), b(want), "portable transpose at {k}");
            }
        }
    }

    /// The border paths (clamped indices computed once per row and column) give the bits of
    /// clamping every sample on its own, for patch sides up to beyond `CLAMPED_MAX`.
    #[test]
    fn border_paths_match_per_sample_clamping() {
        let img = texture(23, 17);
        let wa: Vec<f32> = (0..31 * 31)
            .map(|k| ((k * 37) % 17) as f32 * 0.1 - 0.8)
            .collect();
        let wb: Vec<f32> = (0..31 * 31)
            .map(|k| ((k * 11) % 13) as f32 * 0.07 - 0.4)
            .collect();
        let mut border = 0;
        for r in [1usize, 2, 3, 4, 6, 12, 15] {
            let n = 2 * r + 1;
            for k in 0..120 {
                let x = -6.3 + (k % 12) as f32 * 3.01;
                let y = -5.7 + (k / 12) as f32 * 2.47;
                let (fx, fy) = (x.floor(), y.floor());
                let (ax, ay) = (x - fx, y - fy);
                let (ix, iy) = (fx as isize - r as isize, fy as isize - r as isize);
                let (w00, w10, w01, w11) = (
                    (1.0 - ax) * (1.0 - ay),
                    ax * (1.0 - ay),
                    (1.0 - ax) * ay,
                    ax * ay,
                );
                let mut want = vec![0.0f32; n * n];
                let (mut s, mut s2, mut sa, mut sb) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
                for j in 0..n {
                    for i in 0..n {
                        let (xx, yy) = (ix + i as isize, iy + j as isize);
                        let p = w00 * img.at_clamped(xx, yy)
                            + w10 * img.at_clamped(xx + 1, yy)
                            + w01 * img.at_clamped(xx, yy + 1)
                            + w11 * img.at_clamped(xx + 1, yy + 1);
                        want[j * n + i] = p;
                        s += p;
                        s2 += p * p;
                        sa += wa[j * n + i] * p;
                        sb += wb[j * n + i] * p;
                    }
                }
                let inside = ix >= 0 && iy >= 0 && ix + (n as isize) < 23 && iy + (n as isize) < 17;
                if inside {
                    continue;
                }
                border += 1;
                let mut got = vec![0.0f32; n * n];
                sample_patch(&img, x, y, r, &mut got);
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "sample r {r} at ({x}, {y})");
                let m = patch_moments(&img, x, y, r, &wa, &wb);
                assert_eq!(
                    bits(&m),
                    bits(&[s, s2, sa, sb]),
                    "moments r {r} at ({x}, {y})"
                );
                // Weight patches of exactly `n * n` values (no whole-vector loads past them).
                let m = patch_moments(&img, x, y, r, &wa[..n * n], &wb[..n * n]);
                assert_eq!(
                    bits(&m),
                    bits(&[s, s2, sa, sb]),
                    "moments r {r} at ({x}, {y}), exact-length weights"
                );
            }
        }
        assert!(border > 500, "{border}");
    }

    /// The fixed-size searches give the same bits as the general one, inside and at the border.
    #[test]
    fn fixed_size_search_matches_general_search() {
        let pyr = Pyramid::new(&texture(96, 80)).unwrap();
        let lev = &pyr.levels[1];
        let mut sc = SearchScratch::default();
        let mut checked = 0;
        for (r, rad) in [(2, 2), (2, 1), (2, 3), (2, 4), (3, 2)] {
            for k in 0..60 {
                let (cx, cy) = ((k * 7) % 48, (k * 5) % 40);
                let tpl = Template::at_integer(lev, cx as isize, cy as isize, r);
                let (x0, y0) = (cx as f32 + 0.37 * (k % 5) as f32 - 0.6, cy as f32 + 0.29);
                let fast = search_with(&tpl, lev, x0, y0, rad as i32, &mut sc);
                let slow = search_any(&tpl, lev, x0, y0, rad, &mut sc);
                let bits = |v: (f32, f32, f32, f32)| {
                    [v.0.to_bits(), v.1.to_bits(), v.2.to_bits(), v.3.to_bits()]
                };
                assert_eq!(bits(fast), bits(slow), "r {r} rad {rad} at ({x0}, {y0})");
                checked += usize::from(fast.2 > 0.0);
            }
        }
        assert!(checked > 100, "{checked} searches with a positive score");
    }
}
