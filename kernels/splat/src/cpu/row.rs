//! Per tile-row inner loops of the two tile passes, over the (up to 16) pixels of one tile row
//! for one Gaussian: a portable scalar version, an SSE2 one (`x86_64`, where SSE2 is part of
//! the base ISA) that evaluates four pixels per instruction and an AVX2 one (eight pixels,
//! chosen at run time where the processor has AVX2; see [`Isa`]).
//!
//! Exactness: all versions perform, per pixel, the same IEEE f32 operations in the same order
//! (no fused multiply-add, no reassociation; the conditions of the scalar loop become lane masks
//! with the same NaN behaviour), and the backward pass's per-entry sums go into the same eight
//! column partial sums ([`Part`]) in the same order in all of them, folded in one fixed order.
//! The outputs are bit-identical (tested in `backward.rs`), so a run's results do not depend on
//! the processor it runs on.
//!
//! Tile state is kept as structure-of-arrays in groups of four pixels: index `q = 4 y + x / 4`,
//! lane `x % 4`, for the tile-local pixel `(x, y)`.

use super::forward::{Projected, RowCull, pixel_span};
use super::math::exp_fast;

/// The instruction set of the row loops. Every choice gives the same bits (the lanes perform
/// the scalar operations; no FMA), so a run's outputs do not depend on the machine's ISA.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    /// The portable loops (the reference; on x86_64 only the tests choose it).
    #[cfg_attr(target_arch = "x86_64", allow(dead_code))]
    Scalar,
    /// Four pixels per instruction (x86_64 base ISA).
    Sse2,
    /// Eight pixels per instruction (where the processor has AVX2).
    Avx2,
}

impl Isa {
    /// The widest instruction set this processor runs (detected once, then cached by `std`).
    #[inline]
    pub(crate) fn best() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                Isa::Avx2
            } else {
                Isa::Sse2
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Isa::Scalar
    }

    /// Every instruction set this processor runs, the reference first (for tests).
    #[cfg(test)]
    pub(crate) fn available() -> Vec<Isa> {
        let mut v = vec![Isa::Scalar];
        #[cfg(target_arch = "x86_64")]
        {
            v.push(Isa::Sse2);
            if std::arch::is_x86_feature_detected!("avx2") {
                v.push(Isa::Avx2);
            }
        }
        v
    }
}

/// Four-pixel groups per tile.
pub(crate) const NQ: usize = 64;

/// A per-tile array of f32 in four-pixel groups.
pub(crate) type Quads = [[f32; 4]; NQ];

/// A per-tile array of u32 in four-pixel groups.
pub(crate) type QuadsU = [[u32; 4]; NQ];

/// One list entry (a Gaussian in a tile): its constants and the pixels it may cover.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Entry {
    /// Projected mean (px).
    pub mx: f32,
    pub my: f32,
    /// Conic `(a, b, c)`.
    pub ca: f32,
    pub cb: f32,
    pub cc: f32,
    pub opacity: f32,
    pub color: [f32; 3],
    /// RaDe-GS centre distance and ray-plane coefficients.
    pub dist: f32,
    pub rp: [f32; 2],
    /// Tile y origin (image px) and the tile-local pixel rows `y0..y1` covered.
    pub oy: u32,
    pub y0: usize,
    pub y1: usize,
    /// Per tile row `y0..y1`: the culled pixel span `[lo, hi)` ([`RowCull::span`]), computed
    /// up front in one independent loop (its f64 square roots overlap).
    pub spans: [(u8, u8); 16],
}

impl Entry {
    pub(crate) fn new(g: &Projected, ox: u32, oy: u32, alpha_min: f32, cull: bool) -> Self {
        let (x0, x1, y0, y1) = pixel_span(g, ox, oy);
        let mut sp = [(0u8, 0u8); 16];
        RowCull::new(g, alpha_min, cull).spans((ox, oy), (x0, x1, y0, y1), &mut sp);
        Self::from_parts(g, oy, (y0, y1), sp)
    }

    /// [`Entry::new`] with the row spans a forward pass computed for this entry (culled or not;
    /// [`super::forward::ForwardState::spans`]).
    pub(crate) fn with_spans(g: &Projected, ox: u32, oy: u32, spans: [(u8, u8); 16]) -> Self {
        let (_, _, y0, y1) = pixel_span(g, ox, oy);
        Self::from_parts(g, oy, (y0, y1), spans)
    }

    #[inline(always)]
    fn from_parts(g: &Projected, oy: u32, (y0, y1): (usize, usize), spans: [(u8, u8); 16]) -> Self {
        Self {
            mx: g.mean2d[0],
            my: g.mean2d[1],
            ca: g.conic[0],
            cb: g.conic[1],
            cc: g.conic[2],
            opacity: g.opacity,
            color: g.color,
            dist: g.dist,
            rp: g.ray_plane,
            oy,
            y0,
            y1,
            spans,
        }
    }

    /// The row `y`'s `mean.y - py` and culled span, `None` when empty.
    #[inline(always)]
    fn row(&self, y: usize) -> Option<(f32, (usize, usize))> {
        let (lo, hi) = self.spans[y];
        if lo >= hi {
            return None;
        }
        let span = (lo as usize, hi as usize);
        Some((self.my - (self.oy + y as u32) as f32, span))
    }
}

/// Thresholds of [`crate::types::RenderOptions`] used by the tile loops.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Thresh {
    pub alpha_min: f32,
    pub alpha_max: f32,
    pub transmittance_min: f32,
}

/// Forward tile state (front to back).
#[derive(Clone, Debug)]
pub(crate) struct FwdAcc {
    pub tr: Quads,
    pub c: [Quads; 3],
    pub a: Quads,
    pub d: Quads,
    /// 1 + list position of the last blended Gaussian.
    pub last: QuadsU,
    /// `u32::MAX` where the pixel is finished (saturated or outside the image), else 0.
    pub done: QuadsU,
}

impl Default for FwdAcc {
    fn default() -> Self {
        Self {
            tr: [[1.0; 4]; NQ],
            c: [[[0.0; 4]; NQ]; 3],
            a: [[0.0; 4]; NQ],
            d: [[0.0; 4]; NQ],
            last: [[0; 4]; NQ],
            done: [[0; 4]; NQ],
        }
    }
}

/// Backward tile state (back to front) and the tile's pixel gradients.
#[derive(Clone, Debug)]
pub(crate) struct BwdAcc {
    pub tr: Quads,
    /// Colour, alpha and distance blended behind the current Gaussian.
    pub sc: [Quads; 3],
    pub sa: Quads,
    pub sd: Quads,
    /// Per pixel number of contributing list entries (0 outside the image).
    pub ncon: QuadsU,
    /// Pixel gradients: colour, alpha, distance (0 outside the image).
    pub gc: [Quads; 3],
    pub ga: Quads,
    pub gd: Quads,
}

impl Default for BwdAcc {
    fn default() -> Self {
        let z = [[0.0; 4]; NQ];
        Self {
            tr: z,
            sc: [z; 3],
            sa: z,
            sd: z,
            ncon: [[0; 4]; NQ],
            gc: [z; 3],
            ga: z,
            gd: z,
        }
    }
}

/// `(q, lane)` of tile-local pixel `(x, y)`.
#[inline(always)]
fn ql(x: usize, y: usize) -> (usize, usize) {
    (4 * y + x / 4, x % 4)
}

/// Forward: blends entry `g` (list position `j1 - 1`) into its pixels, row by row. `px[x]` is
/// the image x of the tile's pixel column `x` as f32. Returns (pairs evaluated, pixels newly
/// finished).
#[inline]
pub(crate) fn fwd_entry(
    s: &mut FwdAcc,
    g: &Entry,
    px: &[f32; 16],
    j1: u32,
    th: &Thresh,
    isa: Isa,
) -> (u64, usize) {
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY: `Isa::Avx2` is only chosen where the processor has AVX2 (`Isa::best`,
        // `Isa::available`).
        Isa::Avx2 => return unsafe { avx::fwd_entry(s, g, px, j1, th) },
        // SAFETY: SSE2 is part of the x86_64 base ISA.
        Isa::Sse2 => return unsafe { sse::fwd_entry(s, g, px, j1, th) },
        Isa::Scalar => {}
    }
    let _ = isa;
    let (mut evaluated, mut fin) = (0u64, 0usize);
    for y in g.y0..g.y1 {
        if let Some((dy, span)) = g.row(y) {
            let (e, f) = fwd_row_scalar(s, g, dy, px, y, span, j1, th);
            evaluated += e;
            fin += f;
        }
    }
    (evaluated, fin)
}

/// The portable forward row (the reference for the SIMD ones).
#[allow(clippy::too_many_arguments)]
fn fwd_row_scalar(
    s: &mut FwdAcc,
    g: &Entry,
    dy: f32,
    px: &[f32; 16],
    y: usize,
    (xa, xb): (usize, usize),
    j1: u32,
    th: &Thresh,
) -> (u64, usize) {
    let (mut evaluated, mut fin) = (0u64, 0usize);
    for x in xa..xb {
        let (q, l) = ql(x, y);
        if s.done[q][l] != 0 {
            continue;
        }
        evaluated += 1;
        let dx = g.mx - px[x];
        let power = -0.5 * (g.ca * dx * dx + g.cc * dy * dy) - g.cb * dx * dy;
        if power > 0.0 {
            continue;
        }
        let alpha = (g.opacity * exp_fast(power)).min(th.alpha_max);
        if alpha < th.alpha_min {
            continue;
        }
        let tr = s.tr[q][l];
        let test_t = tr * (1.0 - alpha);
        if test_t < th.transmittance_min {
            s.done[q][l] = u32::MAX;
            fin += 1;
            continue;
        }
        let w = alpha * tr;
        for ch in 0..3 {
            s.c[ch][q][l] += g.color[ch] * w;
        }
        s.a[q][l] += w;
        s.d[q][l] += (g.dist + g.rp[0] * dx + g.rp[1] * dy) * w;
        s.tr[q][l] = test_t;
        s.last[q][l] = j1;
    }
    (evaluated, fin)
}

/// Per-entry gradient partial sums of the backward pass: `part[k][c]` sums term `k` over the
/// entry's pixels in tile columns `x` with `x % 8 == c`, in pixel order (rows top to bottom,
/// then `x < x + 8`); [`fold`] adds the eight in column order. Every row kernel (scalar, SSE2,
/// AVX2) adds the same terms into the same partials in the same order, so their results are
/// bit-identical, and the SIMD ones keep the partials in vector lanes instead of adding every
/// pixel's terms one by one.
pub(crate) type Part = [[f32; 8]; 12];

/// `part[k][0] + part[k][1] + ... + part[k][7]`, left to right, for each term `k`.
#[inline]
pub(crate) fn fold(part: &Part) -> [f32; 12] {
    std::array::from_fn(|k| {
        let p = &part[k];
        let mut v = p[0];
        for c in 1..8 {
            v += p[c];
        }
        v
    })
}

/// Backward: the gradient of entry `g` (list position `j`) from its pixels (the sums of
/// [`Part`], see [`super::backward::EntryGrad`] for the terms), and the tile state moved in
/// front of `g`.
#[inline]
pub(crate) fn bwd_entry(
    s: &mut BwdAcc,
    g: &Entry,
    px: &[f32; 16],
    j: u32,
    th: &Thresh,
    isa: Isa,
) -> [f32; 12] {
    let mut part: Part = [[0.0; 8]; 12];
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY: `Isa::Avx2` is only chosen where the processor has AVX2.
        Isa::Avx2 => unsafe { avx::bwd_entry(s, g, px, j, th, &mut part) },
        // SAFETY: SSE2 is part of the x86_64 base ISA.
        Isa::Sse2 => unsafe { sse::bwd_entry(s, g, px, j, th, &mut part) },
        Isa::Scalar => bwd_entry_scalar(s, g, px, j, th, &mut part),
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = isa;
        bwd_entry_scalar(s, g, px, j, th, &mut part);
    }
    fold(&part)
}

fn bwd_entry_scalar(
    s: &mut BwdAcc,
    g: &Entry,
    px: &[f32; 16],
    j: u32,
    th: &Thresh,
    part: &mut Part,
) {
    for y in g.y0..g.y1 {
        if let Some((dy, span)) = g.row(y) {
            bwd_row_scalar(s, g, dy, px, y, span, j, th, part);
        }
    }
}

/// The portable backward row (the reference for the SIMD ones).
#[allow(clippy::too_many_arguments)]
fn bwd_row_scalar(
    s: &mut BwdAcc,
    g: &Entry,
    dy: f32,
    px: &[f32; 16],
    y: usize,
    (xa, xb): (usize, usize),
    j: u32,
    th: &Thresh,
    part: &mut Part,
) {
    let (ca, cb, cc) = (g.ca, g.cb, g.cc);
    for x in xa..xb {
        let (q, l) = ql(x, y);
        if j >= s.ncon[q][l] {
            continue;
        }
        let dx = g.mx - px[x];
        let power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
        if power > 0.0 {
            continue;
        }
        let gauss = exp_fast(power);
        let raw = g.opacity * gauss;
        let alpha = raw.min(th.alpha_max);
        if alpha < th.alpha_min {
            continue;
        }
        let c = x % 8;
        let t_g = s.tr[q][l] / (1.0 - alpha);
        let wgt = alpha * t_g;
        let (ga, gd) = (s.ga[q][l], s.gd[q][l]);
        let lv = g.dist + g.rp[0] * dx + g.rp[1] * dy;
        let mut dalpha = ga * (1.0 - s.sa[q][l]) + gd * (lv - s.sd[q][l]);
        for ch in 0..3 {
            let gc = s.gc[ch][q][l];
            dalpha += gc * (g.color[ch] - s.sc[ch][q][l]);
            part[6 + ch][c] += gc * wgt;
        }
        dalpha *= t_g;
        let dl = gd * wgt;
        part[9][c] += dl;
        part[10][c] += dl * dx;
        part[11][c] += dl * dy;
        part[0][c] += dl * g.rp[0];
        part[1][c] += dl * g.rp[1];
        if raw < th.alpha_max {
            part[5][c] += dalpha * gauss;
            let dpow = dalpha * alpha;
            part[2][c] += dpow * (-0.5 * dx * dx);
            part[3][c] += dpow * (-dx * dy);
            part[4][c] += dpow * (-0.5 * dy * dy);
            part[0][c] += dpow * (-(ca * dx + cb * dy));
            part[1][c] += dpow * (-(cc * dy + cb * dx));
        }
        for ch in 0..3 {
            s.sc[ch][q][l] = alpha * g.color[ch] + (1.0 - alpha) * s.sc[ch][q][l];
        }
        s.sa[q][l] = alpha + (1.0 - alpha) * s.sa[q][l];
        s.sd[q][l] = alpha * lv + (1.0 - alpha) * s.sd[q][l];
        s.tr[q][l] = t_g;
    }
}

#[cfg(target_arch = "x86_64")]
mod sse {
    //! SSE2 twins of the scalar rows: the same operations lane by lane.
    use super::{BwdAcc, Entry, FwdAcc, Part, Thresh};
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "sse2")]
    fn ld(a: &[f32; 4]) -> __m128 {
        // SAFETY: `a` is a valid reference to 4 f32 (16 bytes); unaligned load.
        unsafe { _mm_loadu_ps(a.as_ptr()) }
    }

    #[inline]
    #[target_feature(enable = "sse2")]
    fn st(a: &mut [f32; 4], v: __m128) {
        // SAFETY: `a` is a valid exclusive reference to 4 f32; unaligned store.
        unsafe { _mm_storeu_ps(a.as_mut_ptr(), v) }
    }

    #[inline]
    #[target_feature(enable = "sse2")]
    fn ldu(a: &[u32; 4]) -> __m128i {
        // SAFETY: `a` is a valid reference to 4 u32 (16 bytes); unaligned load.
        unsafe { _mm_loadu_si128(a.as_ptr().cast()) }
    }

    #[inline]
    #[target_feature(enable = "sse2")]
    fn stu(a: &mut [u32; 4], v: __m128i) {
        // SAFETY: `a` is a valid exclusive reference to 4 u32; unaligned store.
        unsafe { _mm_storeu_si128(a.as_mut_ptr().cast(), v) }
    }

    #[inline]
    #[target_feature(enable = "sse2")]
    fn c(v: f32) -> __m128 {
        _mm_set1_ps(v)
    }

    /// `m ? a : b` per lane (`m` all-ones or all-zeros).
    #[inline]
    #[target_feature(enable = "sse2")]
    fn sel(m: __m128, a: __m128, b: __m128) -> __m128 {
        _mm_or_ps(_mm_and_ps(m, a), _mm_andnot_ps(m, b))
    }

    #[inline]
    #[target_feature(enable = "sse2")]
    fn neg(v: __m128) -> __m128 {
        _mm_xor_ps(v, _mm_set1_ps(-0.0))
    }

    /// [`super::exp_fast`] on four lanes, operation for operation.
    #[inline]
    #[target_feature(enable = "sse2")]
    #[allow(clippy::excessive_precision)]
    fn exp4(x: __m128) -> __m128 {
        const MAGIC: f32 = 12_582_912.0;
        // x.max(-87).min(88): maxps returns the second operand for NaN, as f32::max does here.
        let x = _mm_min_ps(_mm_max_ps(x, _mm_set1_ps(-87.0)), _mm_set1_ps(88.0));
        let m = _mm_set1_ps(MAGIC);
        let t = _mm_add_ps(_mm_mul_ps(x, _mm_set1_ps(std::f32::consts::LOG2_E)), m);
        let n = _mm_sub_ps(t, m);
        let ni = _mm_sub_epi32(_mm_castps_si128(t), _mm_set1_epi32(MAGIC.to_bits() as i32));
        let r = _mm_sub_ps(
            _mm_sub_ps(x, _mm_mul_ps(n, _mm_set1_ps(0.693_359_375))),
            _mm_mul_ps(n, _mm_set1_ps(-2.121_944_40e-4)),
        );
        let z = _mm_mul_ps(r, r);
        let mut p = _mm_add_ps(_mm_mul_ps(c(1.987_569_150_0e-4), r), c(1.398_199_950_7e-3));
        p = _mm_add_ps(_mm_mul_ps(p, r), c(8.333_451_907_3e-3));
        p = _mm_add_ps(_mm_mul_ps(p, r), c(4.166_579_589_4e-2));
        p = _mm_add_ps(_mm_mul_ps(p, r), c(1.666_666_545_9e-1));
        p = _mm_add_ps(_mm_mul_ps(p, r), c(5.000_000_120_1e-1));
        let e = _mm_add_ps(_mm_add_ps(_mm_mul_ps(p, z), r), c(1.0));
        let sc = _mm_slli_epi32::<23>(_mm_add_epi32(ni, _mm_set1_epi32(127)));
        _mm_mul_ps(e, _mm_castsi128_ps(sc))
    }

    /// Lanes of group `g4` (pixels `4 g4 .. 4 g4 + 4` of the row) inside `[xa, xb)`.
    #[inline]
    #[target_feature(enable = "sse2")]
    fn span_mask(g4: usize, xa: usize, xb: usize) -> __m128 {
        let x = _mm_add_epi32(_mm_set1_epi32(4 * g4 as i32), _mm_setr_epi32(0, 1, 2, 3));
        let ge = _mm_cmpgt_epi32(x, _mm_set1_epi32(xa as i32 - 1));
        let lt = _mm_cmplt_epi32(x, _mm_set1_epi32(xb as i32));
        _mm_castsi128_ps(_mm_and_si128(ge, lt))
    }

    /// `-0.5 * (ca dx² + cc dy²) - cb dx dy` with the scalar code's association:
    /// `(-0.5 * ((ca dx) dx + ccdy2)) - (cb dx) dy`.
    #[inline]
    #[target_feature(enable = "sse2")]
    fn power(g: &Entry, dx: __m128, ccdy2: __m128, dy: __m128) -> __m128 {
        let q = _mm_add_ps(_mm_mul_ps(_mm_mul_ps(_mm_set1_ps(g.ca), dx), dx), ccdy2);
        _mm_sub_ps(
            _mm_mul_ps(_mm_set1_ps(-0.5), q),
            _mm_mul_ps(_mm_mul_ps(_mm_set1_ps(g.cb), dx), dy),
        )
    }

    #[target_feature(enable = "sse2")]
    pub(super) fn fwd_entry(
        s: &mut FwdAcc,
        g: &Entry,
        px: &[f32; 16],
        j1: u32,
        th: &Thresh,
    ) -> (u64, usize) {
        let (mut evaluated, mut fin) = (0u64, 0usize);
        for y in g.y0..g.y1 {
            if let Some((dy, span)) = g.row(y) {
                let (e, f) = fwd_row(s, g, dy, px, y, span, j1, th);
                evaluated += e;
                fin += f;
            }
        }
        (evaluated, fin)
    }

    #[inline]
    #[target_feature(enable = "sse2")]
    #[allow(clippy::too_many_arguments)]
    fn fwd_row(
        s: &mut FwdAcc,
        g: &Entry,
        dy_s: f32,
        px: &[f32; 16],
        y: usize,
        (xa, xb): (usize, usize),
        j1: u32,
        th: &Thresh,
    ) -> (u64, usize) {
        let (mut evaluated, mut fin) = (0u64, 0usize);
        let dy = _mm_set1_ps(dy_s);
        let ccdy2 = _mm_set1_ps(g.cc * dy_s * dy_s);
        let rpdy = _mm_set1_ps(g.rp[1] * dy_s);
        let one = _mm_set1_ps(1.0);
        for g4 in xa / 4..xb.div_ceil(4) {
            let q = 4 * y + g4;
            let done = _mm_castsi128_ps(ldu(&s.done[q]));
            let act = _mm_andnot_ps(done, span_mask(g4, xa, xb));
            let am = _mm_movemask_ps(act);
            if am == 0 {
                continue;
            }
            evaluated += am.count_ones() as u64;
            let pxv = ld(&[px[4 * g4], px[4 * g4 + 1], px[4 * g4 + 2], px[4 * g4 + 3]]);
            let dx = _mm_sub_ps(_mm_set1_ps(g.mx), pxv);
            let pw = power(g, dx, ccdy2, dy);
            let alpha = _mm_min_ps(
                _mm_mul_ps(_mm_set1_ps(g.opacity), exp4(pw)),
                _mm_set1_ps(th.alpha_max),
            );
            // !(power > 0) && !(alpha < alpha_min), as the scalar `continue`s.
            let m1 = _mm_and_ps(
                act,
                _mm_and_ps(
                    _mm_cmpngt_ps(pw, _mm_setzero_ps()),
                    _mm_cmpnlt_ps(alpha, _mm_set1_ps(th.alpha_min)),
                ),
            );
            if _mm_movemask_ps(m1) == 0 {
                continue;
            }
            let tr = ld(&s.tr[q]);
            let test_t = _mm_mul_ps(tr, _mm_sub_ps(one, alpha));
            let lt = _mm_cmplt_ps(test_t, _mm_set1_ps(th.transmittance_min));
            let f = _mm_and_ps(m1, lt);
            let fm = _mm_movemask_ps(f);
            if fm != 0 {
                fin += fm.count_ones() as usize;
                stu(&mut s.done[q], _mm_castps_si128(_mm_or_ps(done, f)));
            }
            let b = _mm_andnot_ps(lt, m1);
            if _mm_movemask_ps(b) == 0 {
                continue;
            }
            let w = _mm_mul_ps(alpha, tr);
            for ch in 0..3 {
                let c = ld(&s.c[ch][q]);
                let n = _mm_add_ps(c, _mm_mul_ps(_mm_set1_ps(g.color[ch]), w));
                st(&mut s.c[ch][q], sel(b, n, c));
            }
            let a = ld(&s.a[q]);
            st(&mut s.a[q], sel(b, _mm_add_ps(a, w), a));
            let l = _mm_add_ps(
                _mm_add_ps(_mm_set1_ps(g.dist), _mm_mul_ps(_mm_set1_ps(g.rp[0]), dx)),
                rpdy,
            );
            let d = ld(&s.d[q]);
            st(&mut s.d[q], sel(b, _mm_add_ps(d, _mm_mul_ps(l, w)), d));
            st(&mut s.tr[q], sel(b, test_t, tr));
            let bi = _mm_castps_si128(b);
            let last = ldu(&s.last[q]);
            let nl = _mm_or_si128(
                _mm_and_si128(bi, _mm_set1_epi32(j1 as i32)),
                _mm_andnot_si128(bi, last),
            );
            stu(&mut s.last[q], nl);
        }
        (evaluated, fin)
    }

    #[target_feature(enable = "sse2")]
    pub(super) fn bwd_entry(
        s: &mut BwdAcc,
        g: &Entry,
        px: &[f32; 16],
        j: u32,
        th: &Thresh,
        part: &mut Part,
    ) {
        for y in g.y0..g.y1 {
            if let Some((dy, span)) = g.row(y) {
                bwd_row(s, g, dy, px, y, span, j, th, part);
            }
        }
    }

    /// `part[k][h .. h + 4] = m ? part + t : part` per lane (columns `h + lane` mod 8).
    #[inline]
    #[target_feature(enable = "sse2")]
    fn add(part: &mut Part, k: usize, h: usize, m: __m128, t: __m128) {
        // SAFETY: `h` is 0 or 4, so `part[k][h .. h + 4]` is 4 f32 inside the row.
        let p = unsafe { part[k].as_mut_ptr().add(h) };
        // SAFETY: as above; unaligned load and store through the exclusive reference.
        unsafe {
            let v = _mm_loadu_ps(p);
            _mm_storeu_ps(p, sel(m, _mm_add_ps(v, t), v));
        }
    }

    #[inline]
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "sse2")]
    fn bwd_row(
        s: &mut BwdAcc,
        g: &Entry,
        dy_s: f32,
        px: &[f32; 16],
        y: usize,
        (xa, xb): (usize, usize),
        j: u32,
        th: &Thresh,
        part: &mut Part,
    ) {
        let dy = _mm_set1_ps(dy_s);
        let ccdy2 = _mm_set1_ps(g.cc * dy_s * dy_s);
        let rpdy = _mm_set1_ps(g.rp[1] * dy_s);
        let one = _mm_set1_ps(1.0);
        let jv = _mm_set1_epi32(j as i32);
        // Row constants of the scalar expressions `-0.5 * dy * dy`, `cb * dy`, `cc * dy`.
        let hdy2 = _mm_set1_ps(-0.5 * dy_s * dy_s);
        let cbdy = _mm_set1_ps(g.cb * dy_s);
        let ccdy = _mm_set1_ps(g.cc * dy_s);
        for g4 in xa / 4..xb.div_ceil(4) {
            let q = 4 * y + g4;
            // Partial-sum columns of this group: x % 8 = 4 (g4 % 2) + lane.
            let h = 4 * (g4 % 2);
            // j < ncon (both < 2^31).
            let live = _mm_castsi128_ps(_mm_cmpgt_epi32(ldu(&s.ncon[q]), jv));
            let act0 = _mm_and_ps(live, span_mask(g4, xa, xb));
            if _mm_movemask_ps(act0) == 0 {
                continue;
            }
            let pxv = ld(&[px[4 * g4], px[4 * g4 + 1], px[4 * g4 + 2], px[4 * g4 + 3]]);
            let dx = _mm_sub_ps(_mm_set1_ps(g.mx), pxv);
            let pw = power(g, dx, ccdy2, dy);
            let gauss = exp4(pw);
            let raw = _mm_mul_ps(_mm_set1_ps(g.opacity), gauss);
            let alpha = _mm_min_ps(raw, _mm_set1_ps(th.alpha_max));
            let act = _mm_and_ps(
                act0,
                _mm_and_ps(
                    _mm_cmpngt_ps(pw, _mm_setzero_ps()),
                    _mm_cmpnlt_ps(alpha, _mm_set1_ps(th.alpha_min)),
                ),
            );
            if _mm_movemask_ps(act) == 0 {
                continue;
            }
            let fullm = _mm_and_ps(act, _mm_cmplt_ps(raw, _mm_set1_ps(th.alpha_max)));
            let oma = _mm_sub_ps(one, alpha);
            let tr = ld(&s.tr[q]);
            let t_g = _mm_div_ps(tr, oma);
            let wgt = _mm_mul_ps(alpha, t_g);
            let ga = ld(&s.ga[q]);
            let gd = ld(&s.gd[q]);
            let sa = ld(&s.sa[q]);
            let sd = ld(&s.sd[q]);
            let lv = _mm_add_ps(
                _mm_add_ps(_mm_set1_ps(g.dist), _mm_mul_ps(_mm_set1_ps(g.rp[0]), dx)),
                rpdy,
            );
            let mut dalpha = _mm_add_ps(
                _mm_mul_ps(ga, _mm_sub_ps(one, sa)),
                _mm_mul_ps(gd, _mm_sub_ps(lv, sd)),
            );
            for ch in 0..3 {
                let gc = ld(&s.gc[ch][q]);
                let sc = ld(&s.sc[ch][q]);
                let col = _mm_set1_ps(g.color[ch]);
                dalpha = _mm_add_ps(dalpha, _mm_mul_ps(gc, _mm_sub_ps(col, sc)));
                add(part, 6 + ch, h, act, _mm_mul_ps(gc, wgt));
                let ns = _mm_add_ps(_mm_mul_ps(alpha, col), _mm_mul_ps(oma, sc));
                st(&mut s.sc[ch][q], sel(act, ns, sc));
            }
            dalpha = _mm_mul_ps(dalpha, t_g);
            let dl = _mm_mul_ps(gd, wgt);
            add(part, 9, h, act, dl);
            add(part, 10, h, act, _mm_mul_ps(dl, dx));
            add(part, 11, h, act, _mm_mul_ps(dl, dy));
            add(part, 0, h, act, _mm_mul_ps(dl, _mm_set1_ps(g.rp[0])));
            add(part, 1, h, act, _mm_mul_ps(dl, _mm_set1_ps(g.rp[1])));
            if _mm_movemask_ps(fullm) != 0 {
                add(part, 5, h, fullm, _mm_mul_ps(dalpha, gauss));
                let dpow = _mm_mul_ps(dalpha, alpha);
                let hdx2 = _mm_mul_ps(_mm_mul_ps(_mm_set1_ps(-0.5), dx), dx);
                add(part, 2, h, fullm, _mm_mul_ps(dpow, hdx2));
                add(part, 3, h, fullm, _mm_mul_ps(dpow, _mm_mul_ps(neg(dx), dy)));
                add(part, 4, h, fullm, _mm_mul_ps(dpow, hdy2));
                let e0 = _mm_add_ps(_mm_mul_ps(_mm_set1_ps(g.ca), dx), cbdy);
                add(part, 0, h, fullm, _mm_mul_ps(dpow, neg(e0)));
                let e1 = _mm_add_ps(ccdy, _mm_mul_ps(_mm_set1_ps(g.cb), dx));
                add(part, 1, h, fullm, _mm_mul_ps(dpow, neg(e1)));
            }
            let ns = _mm_add_ps(alpha, _mm_mul_ps(oma, sa));
            st(&mut s.sa[q], sel(act, ns, sa));
            let ns = _mm_add_ps(_mm_mul_ps(alpha, lv), _mm_mul_ps(oma, sd));
            st(&mut s.sd[q], sel(act, ns, sd));
            st(&mut s.tr[q], sel(act, t_g, tr));
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx {
    //! AVX2 twins of the rows: the SSE2 rows' operations on eight lanes (two four-pixel groups
    //! `q`, `q + 1` of the tile state, adjacent in memory), no FMA.
    use super::{BwdAcc, Entry, FwdAcc, Part, Thresh};
    use std::arch::x86_64::*;

    /// Eight f32 of the tile state from group `q` on (`q + 1 < 64`: `q = 4 y + 2 g8`).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn ld(a: &[[f32; 4]; 64], q: usize) -> __m256 {
        debug_assert!(q + 1 < 64);
        // SAFETY: groups q and q + 1 are 8 contiguous f32 inside `a` (q + 1 < 64).
        unsafe { _mm256_loadu_ps(a.as_ptr().add(q).cast()) }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn st(a: &mut [[f32; 4]; 64], q: usize, v: __m256) {
        debug_assert!(q + 1 < 64);
        // SAFETY: as in `ld`, through an exclusive reference.
        unsafe { _mm256_storeu_ps(a.as_mut_ptr().add(q).cast(), v) }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn ldu(a: &[[u32; 4]; 64], q: usize) -> __m256i {
        debug_assert!(q + 1 < 64);
        // SAFETY: as in `ld`.
        unsafe { _mm256_loadu_si256(a.as_ptr().add(q).cast()) }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn stu(a: &mut [[u32; 4]; 64], q: usize, v: __m256i) {
        debug_assert!(q + 1 < 64);
        // SAFETY: as in `st`.
        unsafe { _mm256_storeu_si256(a.as_mut_ptr().add(q).cast(), v) }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn c(v: f32) -> __m256 {
        _mm256_set1_ps(v)
    }

    /// `m ? a : b` per lane (`m` all-ones or all-zeros).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn sel(m: __m256, a: __m256, b: __m256) -> __m256 {
        _mm256_or_ps(_mm256_and_ps(m, a), _mm256_andnot_ps(m, b))
    }

    /// [`super::super::math::exp_fast`] on eight lanes, operation for operation.
    #[inline]
    #[target_feature(enable = "avx2")]
    #[allow(clippy::excessive_precision)]
    fn exp8(x: __m256) -> __m256 {
        const MAGIC: f32 = 12_582_912.0;
        // maxps/minps return the second operand for NaN, as the SSE2 and scalar code do.
        let x = _mm256_min_ps(_mm256_max_ps(x, c(-87.0)), c(88.0));
        let m = c(MAGIC);
        let t = _mm256_add_ps(_mm256_mul_ps(x, c(std::f32::consts::LOG2_E)), m);
        let n = _mm256_sub_ps(t, m);
        let ni = _mm256_sub_epi32(
            _mm256_castps_si256(t),
            _mm256_set1_epi32(MAGIC.to_bits() as i32),
        );
        let r = _mm256_sub_ps(
            _mm256_sub_ps(x, _mm256_mul_ps(n, c(0.693_359_375))),
            _mm256_mul_ps(n, c(-2.121_944_40e-4)),
        );
        let z = _mm256_mul_ps(r, r);
        let mut p = _mm256_add_ps(
            _mm256_mul_ps(c(1.987_569_150_0e-4), r),
            c(1.398_199_950_7e-3),
        );
        p = _mm256_add_ps(_mm256_mul_ps(p, r), c(8.333_451_907_3e-3));
        p = _mm256_add_ps(_mm256_mul_ps(p, r), c(4.166_579_589_4e-2));
        p = _mm256_add_ps(_mm256_mul_ps(p, r), c(1.666_666_545_9e-1));
        p = _mm256_add_ps(_mm256_mul_ps(p, r), c(5.000_000_120_1e-1));
        let e = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(p, z), r), c(1.0));
        let sc = _mm256_slli_epi32::<23>(_mm256_add_epi32(ni, _mm256_set1_epi32(127)));
        _mm256_mul_ps(e, _mm256_castsi256_ps(sc))
    }

    /// Lanes of group `g8` (pixels `8 g8 .. 8 g8 + 8` of the row) inside `[xa, xb)`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn span_mask(g8: usize, xa: usize, xb: usize) -> __m256 {
        let x = _mm256_add_epi32(
            _mm256_set1_epi32(8 * g8 as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        );
        let ge = _mm256_cmpgt_epi32(x, _mm256_set1_epi32(xa as i32 - 1));
        let lt = _mm256_cmpgt_epi32(_mm256_set1_epi32(xb as i32), x);
        _mm256_castsi256_ps(_mm256_and_si256(ge, lt))
    }

    #[target_feature(enable = "avx2")]
    pub(super) fn fwd_entry(
        s: &mut FwdAcc,
        g: &Entry,
        px: &[f32; 16],
        j1: u32,
        th: &Thresh,
    ) -> (u64, usize) {
        let (mut evaluated, mut fin) = (0u64, 0usize);
        for y in g.y0..g.y1 {
            if let Some((dy, span)) = g.row(y) {
                let (e, f) = fwd_row(s, g, dy, px, y, span, j1, th);
                evaluated += e;
                fin += f;
            }
        }
        (evaluated, fin)
    }

    /// The SSE2 `fwd_row` on eight lanes: the same per-lane operations and masks.
    #[inline]
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    fn fwd_row(
        s: &mut FwdAcc,
        g: &Entry,
        dy_s: f32,
        px: &[f32; 16],
        y: usize,
        (xa, xb): (usize, usize),
        j1: u32,
        th: &Thresh,
    ) -> (u64, usize) {
        let (mut evaluated, mut fin) = (0u64, 0usize);
        let dy = c(dy_s);
        let ccdy2 = c(g.cc * dy_s * dy_s);
        let rpdy = c(g.rp[1] * dy_s);
        let one = c(1.0);
        for g8 in xa / 8..xb.div_ceil(8) {
            let q = 4 * y + 2 * g8;
            let done_i = ldu(&s.done, q);
            let done = _mm256_castsi256_ps(done_i);
            let act = _mm256_andnot_ps(done, span_mask(g8, xa, xb));
            let am = _mm256_movemask_ps(act);
            if am == 0 {
                continue;
            }
            evaluated += am.count_ones() as u64;
            // SAFETY: 8 g8 + 8 <= 16 (g8 < 2).
            let pxv = unsafe { _mm256_loadu_ps(px.as_ptr().add(8 * g8)) };
            let dx = _mm256_sub_ps(c(g.mx), pxv);
            // `(-0.5 * ((ca dx) dx + ccdy2)) - (cb dx) dy`, the scalar association.
            let qf = _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(c(g.ca), dx), dx), ccdy2);
            let pw = _mm256_sub_ps(
                _mm256_mul_ps(c(-0.5), qf),
                _mm256_mul_ps(_mm256_mul_ps(c(g.cb), dx), dy),
            );
            let alpha = _mm256_min_ps(_mm256_mul_ps(c(g.opacity), exp8(pw)), c(th.alpha_max));
            // !(power > 0) && !(alpha < alpha_min), as the scalar `continue`s (NaN: true).
            let m1 = _mm256_and_ps(
                act,
                _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_NGT_UQ>(pw, _mm256_setzero_ps()),
                    _mm256_cmp_ps::<_CMP_NLT_UQ>(alpha, c(th.alpha_min)),
                ),
            );
            if _mm256_movemask_ps(m1) == 0 {
                continue;
            }
            let tr = ld(&s.tr, q);
            let test_t = _mm256_mul_ps(tr, _mm256_sub_ps(one, alpha));
            let lt = _mm256_cmp_ps::<_CMP_LT_OQ>(test_t, c(th.transmittance_min));
            let f = _mm256_and_ps(m1, lt);
            let fm = _mm256_movemask_ps(f);
            if fm != 0 {
                fin += fm.count_ones() as usize;
                stu(&mut s.done, q, _mm256_castps_si256(_mm256_or_ps(done, f)));
            }
            let b = _mm256_andnot_ps(lt, m1);
            if _mm256_movemask_ps(b) == 0 {
                continue;
            }
            let w = _mm256_mul_ps(alpha, tr);
            for ch in 0..3 {
                let cv = ld(&s.c[ch], q);
                let n = _mm256_add_ps(cv, _mm256_mul_ps(c(g.color[ch]), w));
                st(&mut s.c[ch], q, sel(b, n, cv));
            }
            let a = ld(&s.a, q);
            st(&mut s.a, q, sel(b, _mm256_add_ps(a, w), a));
            let l = _mm256_add_ps(
                _mm256_add_ps(c(g.dist), _mm256_mul_ps(c(g.rp[0]), dx)),
                rpdy,
            );
            let d = ld(&s.d, q);
            st(
                &mut s.d,
                q,
                sel(b, _mm256_add_ps(d, _mm256_mul_ps(l, w)), d),
            );
            st(&mut s.tr, q, sel(b, test_t, tr));
            let bi = _mm256_castps_si256(b);
            let last = ldu(&s.last, q);
            let nl = _mm256_or_si256(
                _mm256_and_si256(bi, _mm256_set1_epi32(j1 as i32)),
                _mm256_andnot_si256(bi, last),
            );
            stu(&mut s.last, q, nl);
        }
        (evaluated, fin)
    }

    #[target_feature(enable = "avx2")]
    pub(super) fn bwd_entry(
        s: &mut BwdAcc,
        g: &Entry,
        px: &[f32; 16],
        j: u32,
        th: &Thresh,
        part: &mut Part,
    ) {
        for y in g.y0..g.y1 {
            if let Some((dy, span)) = g.row(y) {
                bwd_row(s, g, dy, px, y, span, j, th, part);
            }
        }
    }

    /// `part[k] = m ? part[k] + t : part[k]` per lane (lane = column x % 8).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn add(part: &mut Part, k: usize, m: __m256, t: __m256) {
        let p = part[k].as_mut_ptr();
        // SAFETY: `part[k]` is 8 contiguous f32; unaligned load and store through the exclusive
        // reference.
        unsafe {
            let v = _mm256_loadu_ps(p);
            _mm256_storeu_ps(p, sel(m, _mm256_add_ps(v, t), v));
        }
    }

    /// The SSE2 `bwd_row` on eight lanes: the same per-lane operations, masks and partials.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2")]
    fn bwd_row(
        s: &mut BwdAcc,
        g: &Entry,
        dy_s: f32,
        px: &[f32; 16],
        y: usize,
        (xa, xb): (usize, usize),
        j: u32,
        th: &Thresh,
        part: &mut Part,
    ) {
        let dy = c(dy_s);
        let ccdy2 = c(g.cc * dy_s * dy_s);
        let rpdy = c(g.rp[1] * dy_s);
        let one = c(1.0);
        let jv = _mm256_set1_epi32(j as i32);
        let hdy2 = c(-0.5 * dy_s * dy_s);
        let cbdy = c(g.cb * dy_s);
        let ccdy = c(g.cc * dy_s);
        let sign = c(-0.0);
        for g8 in xa / 8..xb.div_ceil(8) {
            let q = 4 * y + 2 * g8;
            // j < ncon (both < 2^31).
            let live = _mm256_castsi256_ps(_mm256_cmpgt_epi32(ldu(&s.ncon, q), jv));
            let act0 = _mm256_and_ps(live, span_mask(g8, xa, xb));
            if _mm256_movemask_ps(act0) == 0 {
                continue;
            }
            // SAFETY: 8 g8 + 8 <= 16 (g8 < 2).
            let pxv = unsafe { _mm256_loadu_ps(px.as_ptr().add(8 * g8)) };
            let dx = _mm256_sub_ps(c(g.mx), pxv);
            let qf = _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(c(g.ca), dx), dx), ccdy2);
            let pw = _mm256_sub_ps(
                _mm256_mul_ps(c(-0.5), qf),
                _mm256_mul_ps(_mm256_mul_ps(c(g.cb), dx), dy),
            );
            let gauss = exp8(pw);
            let raw = _mm256_mul_ps(c(g.opacity), gauss);
            let alpha = _mm256_min_ps(raw, c(th.alpha_max));
            let act = _mm256_and_ps(
                act0,
                _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_NGT_UQ>(pw, _mm256_setzero_ps()),
                    _mm256_cmp_ps::<_CMP_NLT_UQ>(alpha, c(th.alpha_min)),
                ),
            );
            if _mm256_movemask_ps(act) == 0 {
                continue;
            }
            let fullm = _mm256_and_ps(act, _mm256_cmp_ps::<_CMP_LT_OQ>(raw, c(th.alpha_max)));
            let oma = _mm256_sub_ps(one, alpha);
            let tr = ld(&s.tr, q);
            let t_g = _mm256_div_ps(tr, oma);
            let wgt = _mm256_mul_ps(alpha, t_g);
            let ga = ld(&s.ga, q);
            let gd = ld(&s.gd, q);
            let sa = ld(&s.sa, q);
            let sd = ld(&s.sd, q);
            let lv = _mm256_add_ps(
                _mm256_add_ps(c(g.dist), _mm256_mul_ps(c(g.rp[0]), dx)),
                rpdy,
            );
            let mut dalpha = _mm256_add_ps(
                _mm256_mul_ps(ga, _mm256_sub_ps(one, sa)),
                _mm256_mul_ps(gd, _mm256_sub_ps(lv, sd)),
            );
            for ch in 0..3 {
                let gc = ld(&s.gc[ch], q);
                let sc = ld(&s.sc[ch], q);
                let col = c(g.color[ch]);
                dalpha = _mm256_add_ps(dalpha, _mm256_mul_ps(gc, _mm256_sub_ps(col, sc)));
                add(part, 6 + ch, act, _mm256_mul_ps(gc, wgt));
                let ns = _mm256_add_ps(_mm256_mul_ps(alpha, col), _mm256_mul_ps(oma, sc));
                st(&mut s.sc[ch], q, sel(act, ns, sc));
            }
            dalpha = _mm256_mul_ps(dalpha, t_g);
            let dl = _mm256_mul_ps(gd, wgt);
            add(part, 9, act, dl);
            add(part, 10, act, _mm256_mul_ps(dl, dx));
            add(part, 11, act, _mm256_mul_ps(dl, dy));
            add(part, 0, act, _mm256_mul_ps(dl, c(g.rp[0])));
            add(part, 1, act, _mm256_mul_ps(dl, c(g.rp[1])));
            if _mm256_movemask_ps(fullm) != 0 {
                add(part, 5, fullm, _mm256_mul_ps(dalpha, gauss));
                let dpow = _mm256_mul_ps(dalpha, alpha);
                let hdx2 = _mm256_mul_ps(_mm256_mul_ps(c(-0.5), dx), dx);
                add(part, 2, fullm, _mm256_mul_ps(dpow, hdx2));
                let ndx = _mm256_xor_ps(dx, sign);
                add(part, 3, fullm, _mm256_mul_ps(dpow, _mm256_mul_ps(ndx, dy)));
                add(part, 4, fullm, _mm256_mul_ps(dpow, hdy2));
                let e0 = _mm256_add_ps(_mm256_mul_ps(c(g.ca), dx), cbdy);
                add(part, 0, fullm, _mm256_mul_ps(dpow, _mm256_xor_ps(e0, sign)));
                let e1 = _mm256_add_ps(ccdy, _mm256_mul_ps(c(g.cb), dx));
                add(part, 1, fullm, _mm256_mul_ps(dpow, _mm256_xor_ps(e1, sign)));
            }
            let ns = _mm256_add_ps(alpha, _mm256_mul_ps(oma, sa));
            st(&mut s.sa, q, sel(act, ns, sa));
            let ns = _mm256_add_ps(_mm256_mul_ps(alpha, lv), _mm256_mul_ps(oma, sd));
            st(&mut s.sd, q, sel(act, ns, sd));
            st(&mut s.tr, q, sel(act, t_g, tr));
        }
    }
}
