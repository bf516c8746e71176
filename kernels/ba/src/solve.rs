//! Linearisation (normal equations per edge), Schur complement onto the poses, dense Cholesky
//! solve and depth back-substitution (spec §6.5).

use crate::BaProblem;
use crate::reproject::{EdgeGeometry, pixel_jacobian};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Mat, Par};
use std::collections::BTreeMap;

/// The depth-side blocks of one source keyframe: its pixels' inverse depths couple to the source
/// pose and to the target pose of every edge leaving it ("slots").
#[derive(Clone, Debug, PartialEq)]
pub struct SourceBlock {
    /// Keyframe whose inverse depths these are.
    pub keyframe: usize,
    /// Free-pose index (0-based from `t0`) of each slot.
    pub slots: Vec<usize>,
    /// `E` blocks `J_kᵀ Ω J_d`, laid out `[slot][pixel][6]`.
    pub e: Vec<f64>,
    /// Damped depth diagonal `C' = C + η` per pixel.
    pub c: Vec<f64>,
    /// Depth gradient `b = J_dᵀ Ω r` per pixel.
    pub b: Vec<f64>,
}

/// Normal equations of the full problem, with the depth block kept in per-source form.
#[derive(Clone, Debug, PartialEq)]
pub struct Linearization {
    /// Pixels per keyframe.
    pub hw: usize,
    /// Number of free poses `t1 − t0`.
    pub free: usize,
    /// Pose Hessian `H` (6·free square, row-major).
    pub h: Vec<f64>,
    /// Pose gradient `g = Σ Jᵀ Ω r` (6·free).
    pub g: Vec<f64>,
    /// Depth blocks per source keyframe, ascending keyframe order (empty in motion-only mode).
    pub sources: Vec<SourceBlock>,
    /// Weighted cost `Σ ω r²` at the linearisation point.
    pub cost: f64,
    /// Edge-pixels that contributed.
    pub valid_pixels: usize,
    /// Edge-pixels whose target or weight was not finite.
    pub nonfinite_inputs: usize,
}

fn add_block(h: &mut [f64], n: usize, r0: usize, c0: usize, blk: &[[f64; 6]; 6]) {
    for (a, row) in blk.iter().enumerate() {
        let base = (r0 + a) * n + c0;
        for (b, v) in row.iter().enumerate() {
            h[base + b] += v;
        }
    }
}

/// Builds the normal equations at the current state. Poses `k ∈ [t0, t1)` are free; `ω =
/// weight_scale · w`. With `motion_only`, no depth blocks are built. Checks the problem first
/// ([`BaProblem::validate`]).
pub fn linearize(
    p: &BaProblem,
    t0: usize,
    t1: usize,
    weight_scale: f64,
    motion_only: bool,
) -> Result<Linearization, crate::BaError> {
    let opts = crate::BaOptions {
        t0,
        t1: Some(t1),
        ..Default::default()
    };
    p.validate(&opts)?;
    Ok(linearize_unchecked(
        p,
        t0,
        t1,
        weight_scale,
        0.0,
        motion_only,
        0.0,
    ))
}

/// Huber IRLS weight of a pixel's reprojection residual `r` (coarse px, the norm over both
/// coordinates): 1 up to `delta`, `delta / |r|` beyond (`delta <= 0`: always 1).
#[inline(always)]
pub fn huber_weight(delta: f64, r: [f64; 2]) -> f64 {
    if delta > 0.0 {
        let n = (r[0] * r[0] + r[1] * r[1]).sqrt();
        if n > delta { delta / n } else { 1.0 }
    } else {
        1.0
    }
}

/// [`linearize`] without the input checks (the caller has validated `p` for this range).
pub(crate) fn linearize_unchecked(
    p: &BaProblem,
    t0: usize,
    t1: usize,
    weight_scale: f64,
    huber: f64,
    motion_only: bool,
    prior_weight: f64,
) -> Linearization {
    let hw = p.h * p.w;
    let free = t1.saturating_sub(t0);
    let n = 6 * free;
    let local = |k: usize| (k >= t0 && k < t1).then(|| k - t0);
    let mut lin = Linearization {
        hw,
        free,
        h: vec![0.0; n * n],
        g: vec![0.0; n],
        sources: Vec::new(),
        cost: 0.0,
        valid_pixels: 0,
        nonfinite_inputs: 0,
    };
    let mut by_source: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (k, e) in p.edges.iter().enumerate() {
        by_source.entry(e.i).or_default().push(k);
    }
    let k = &p.intrinsics;
    for (&src, edge_ids) in &by_source {
        let mut slots: Vec<usize> = Vec::new();
        if let Some(l) = local(src) {
            slots.push(l);
        }
        for &ei in edge_ids {
            let j = p.edges[ei].j;
            if j != src
                && let Some(l) = local(j)
                && !slots.contains(&l)
            {
                slots.push(l);
            }
        }
        let slot_of = |l: usize| slots.iter().position(|&s| s == l);
        let with_depth = !motion_only;
        let mut e_blk = if with_depth {
            vec![0.0; slots.len() * hw * 6]
        } else {
            Vec::new()
        };
        let mut c = if with_depth {
            p.eta[src].iter().map(|&v| v as f64).collect()
        } else {
            Vec::new()
        };
        let mut b = if with_depth {
            vec![0.0; hw]
        } else {
            Vec::new()
        };
        let disp = &p.disps[src];
        for &ei in edge_ids {
            let edge = &p.edges[ei];
            let pose_terms = edge.i != edge.j;
            let geo = EdgeGeometry::new(&p.poses[edge.i], &p.poses[edge.j]);
            let li = if pose_terms { local(edge.i) } else { None };
            let lj = if pose_terms { local(edge.j) } else { None };
            let si = li.and_then(slot_of);
            let sj = lj.and_then(slot_of);
            let mut hjj = [[0.0f64; 6]; 6];
            let mut gj = [0.0f64; 6];
            let adt = geo.ad.transpose();
            // Pixel column and row by counters (no integer division per pixel).
            let (mut pu, mut pv) = (0usize, 0usize);
            for px in 0..hw {
                let (u, v) = (pu as f64, pv as f64);
                pu += 1;
                if pu == p.w {
                    (pu, pv) = (0, pv + 1);
                }
                let t = edge.target[px];
                let w = edge.weight[px];
                if !(t[0].is_finite() && t[1].is_finite() && w[0].is_finite() && w[1].is_finite()) {
                    lin.nonfinite_inputs += 1;
                    continue;
                }
                if !(w[0] > 0.0 || w[1] > 0.0) {
                    continue;
                }
                let Some(jac) = pixel_jacobian(&geo, k, u, v, disp[px] as f64) else {
                    continue;
                };
                lin.valid_pixels += 1;
                let mut ejp = [0.0f64; 6];
                let rw = huber_weight(huber, [t[0] as f64 - jac.uv[0], t[1] as f64 - jac.uv[1]]);
                for cc in 0..2 {
                    let om = rw * weight_scale * w[cc].max(0.0) as f64;
                    if om <= 0.0 {
                        continue;
                    }
                    let r = t[cc] as f64 - jac.uv[cc];
                    let jrow = &jac.jj[cc];
                    let jd = jac.jd[cc];
                    lin.cost += om * r * r;
                    for a in 0..6 {
                        let oa = om * jrow[a];
                        gj[a] += oa * r;
                        ejp[a] += oa * jd;
                        // Upper triangle only; mirrored once per edge below.
                        for bb in a..6 {
                            hjj[a][bb] += oa * jrow[bb];
                        }
                    }
                    if with_depth {
                        c[px] += om * jd * jd;
                        b[px] += om * jd * r;
                    }
                }
                if with_depth {
                    if let Some(s) = sj {
                        let o = (s * hw + px) * 6;
                        for a in 0..6 {
                            e_blk[o + a] += ejp[a];
                        }
                    }
                    if let Some(s) = si {
                        // E_i = −Adᵀ E_j
                        let o = (s * hw + px) * 6;
                        for a in 0..6 {
                            let mut acc = 0.0;
                            for bb in 0..6 {
                                acc += adt[(a, bb)] * ejp[bb];
                            }
                            e_blk[o + a] -= acc;
                        }
                    }
                }
            }
            for a in 1..6 {
                for bb in 0..a {
                    hjj[a][bb] = hjj[bb][a];
                }
            }
            // Pose blocks from the J_j accumulation: J_i = −J_j Ad.
            let hj = nalgebra::Matrix6::from_fn(|a, bb| hjj[a][bb]);
            let gjv = nalgebra::Vector6::from_fn(|a, _| gj[a]);
            let to_arr = |m: &nalgebra::Matrix6<f64>| {
                let mut out = [[0.0; 6]; 6];
                for (a, row) in out.iter_mut().enumerate() {
                    for (bb, v) in row.iter_mut().enumerate() {
                        *v = m[(a, bb)];
                    }
                }
                out
            };
            if let Some(l) = lj {
                add_block(&mut lin.h, n, 6 * l, 6 * l, &hjj);
                for a in 0..6 {
                    lin.g[6 * l + a] += gj[a];
                }
            }
            if let Some(l) = li {
                let hii = adt * hj * geo.ad;
                add_block(&mut lin.h, n, 6 * l, 6 * l, &to_arr(&hii));
                let gi = -(adt * gjv);
                for a in 0..6 {
                    lin.g[6 * l + a] += gi[a];
                }
            }
            if let (Some(a), Some(bl)) = (li, lj) {
                let hij = -(adt * hj);
                add_block(&mut lin.h, n, 6 * a, 6 * bl, &to_arr(&hij));
                add_block(&mut lin.h, n, 6 * bl, 6 * a, &to_arr(&hij.transpose()));
            }
        }
        // The prior term `α (d − a)²` of an aligned prior `a` (sensor depth in BA): not part of
        // the reprojection cost reported in `lin.cost`.
        if with_depth
            && prior_weight > 0.0
            && let Some(a) = p.prior.get(src).filter(|a| a.len() == hw)
        {
            for px in 0..hw {
                if crate::prior::valid(a[px]) {
                    c[px] += prior_weight;
                    b[px] -= prior_weight * (disp[px] as f64 - a[px] as f64);
                }
            }
        }
        if with_depth {
            lin.sources.push(SourceBlock {
                keyframe: src,
                slots,
                e: e_blk,
                c,
                b,
            });
        }
    }
    lin
}

/// Inverse of a damped depth diagonal entry; 0 where it is not positive (an unobserved pixel with
/// no damping), so such a pixel neither moves nor enters the Schur complement.
#[inline]
fn inv_c(c: f64) -> f64 {
    if c > 1e-300 { 1.0 / c } else { 0.0 }
}

/// The reduced camera system `S = H − E C'⁻¹ Eᵀ`, `rhs = g − E C'⁻¹ b` (undamped; row-major).
pub(crate) fn reduced_system(lin: &Linearization) -> (Vec<f64>, Vec<f64>) {
    let n = 6 * lin.free;
    let hw = lin.hw;
    let mut s = lin.h.clone();
    let mut rhs = lin.g.clone();
    for sb in &lin.sources {
        let q: Vec<f64> = sb.c.iter().map(|&c| inv_c(c)).collect();
        let m = sb.slots.len();
        for a in 0..m {
            let ea = &sb.e[a * hw * 6..(a + 1) * hw * 6];
            let mut ra = [0.0f64; 6];
            for px in 0..hw {
                let f = q[px] * sb.b[px];
                for c in 0..6 {
                    ra[c] += ea[px * 6 + c] * f;
                }
            }
            let la = sb.slots[a];
            for c in 0..6 {
                rhs[6 * la + c] -= ra[c];
            }
            for bb in a..m {
                let eb = &sb.e[bb * hw * 6..(bb + 1) * hw * 6];
                // Diagonal slot blocks are symmetric: upper triangle only. Two loops with constant
                // bounds (unrolled); each entry gets the same products in pixel order.
                let mut blk = if a == bb {
                    schur_block::<true>(&q, ea, eb)
                } else {
                    schur_block::<false>(&q, ea, eb)
                };
                if a == bb {
                    for r in 1..6 {
                        for c in 0..r {
                            blk[r][c] = blk[c][r];
                        }
                    }
                }
                let lb = sb.slots[bb];
                for r in 0..6 {
                    for c in 0..6 {
                        s[(6 * la + r) * n + 6 * lb + c] -= blk[r][c];
                        if a != bb {
                            s[(6 * lb + c) * n + 6 * la + r] -= blk[r][c];
                        }
                    }
                }
            }
        }
    }
    (s, rhs)
}

/// `Σ_px q[px] e_a[px] e_b[px]ᵀ` over the pixels with `q != 0` (6x6, accumulated in pixel order,
/// each term `(e_a[r] q) e_b[c]`); with `UPPER` only the entries `c >= r`.
#[inline(always)]
fn schur_block<const UPPER: bool>(q: &[f64], ea: &[f64], eb: &[f64]) -> [[f64; 6]; 6] {
    let mut blk = [[0.0f64; 6]; 6];
    for ((&qa, va), vb) in q.iter().zip(ea.chunks_exact(6)).zip(eb.chunks_exact(6)) {
        if qa == 0.0 {
            continue;
        }
        for r in 0..6 {
            let f = va[r] * qa;
            let lo = if UPPER { r } else { 0 };
            for c in lo..6 {
                blk[r][c] += f * vb[c];
            }
        }
    }
    blk
}

/// Solves the damped reduced system `(S + diag(ε + λ diag S)) Δξ = rhs` by dense Cholesky.
/// Returns the pose update (6 per free pose) and whether the factorisation succeeded (on failure
/// the update is zero).
pub(crate) fn solve_poses(lin: &Linearization, eps: f64, lambda: f64) -> (Vec<f64>, bool) {
    let n = 6 * lin.free;
    if n == 0 {
        return (Vec::new(), true);
    }
    let (mut s, rhs) = reduced_system(lin);
    for k in 0..n {
        s[k * n + k] += eps + lambda * s[k * n + k];
    }
    match cholesky_solve(n, &s, &rhs) {
        Some(x) => (x, true),
        None => (vec![0.0; n], false),
    }
}

/// Solves `A x = b` for a symmetric positive definite `A` (n×n, row-major; the lower triangle is
/// read) by faer's dense LLᵀ, sequentially (no thread pool: deterministic and friendly to the other
/// actors on the machine). `None` if the sizes disagree, `A` is not positive definite or the
/// result is not finite.
pub fn cholesky_solve(n: usize, a: &[f64], b: &[f64]) -> Option<Vec<f64>> {
    if a.len() != n * n || b.len() != n {
        return None;
    }
    let mut l = Mat::<f64>::from_fn(n, n, |r, c| a[r * n + c]);
    let mut mem = MemBuffer::new(cholesky_in_place_scratch::<f64>(
        n,
        Par::Seq,
        Default::default(),
    ));
    let stack = MemStack::new(&mut mem);
    cholesky_in_place(
        l.as_mut(),
        Default::default(),
        Par::Seq,
        stack,
        Default::default(),
    )
    .ok()?;
    let mut x = Mat::<f64>::from_fn(n, 1, |r, _| b[r]);
    // L y = b, then Lᵀ x = y (only L's lower triangle is read either way).
    solve_lower_triangular_in_place(l.as_ref(), x.as_mut(), Par::Seq);
    solve_upper_triangular_in_place(l.as_ref().transpose(), x.as_mut(), Par::Seq);
    let out: Vec<f64> = (0..n).map(|r| x[(r, 0)]).collect();
    out.iter().all(|v| v.is_finite()).then_some(out)
}

/// Depth back-substitution `Δd = C'⁻¹ (b − Eᵀ Δξ)` for one source keyframe (all slots, including
/// the first free pose: the reference skips it, spec §6.5 [BUG?]; `skip_first` reproduces that).
pub(crate) fn depth_update(sb: &SourceBlock, dxi: &[f64], hw: usize, skip_first: bool) -> Vec<f64> {
    let mut out = Vec::with_capacity(hw);
    for px in 0..hw {
        let mut acc = sb.b[px];
        for (a, &l) in sb.slots.iter().enumerate() {
            if skip_first && l == 0 {
                continue;
            }
            let o = (a * hw + px) * 6;
            for c in 0..6 {
                acc -= sb.e[o + c] * dxi[6 * l + c];
            }
        }
        out.push(inv_c(sb.c[px]) * acc);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Schur block loop before [`schur_block`] (one loop with a run-time lower bound).
    fn schur_block_reference(q: &[f64], ea: &[f64], eb: &[f64], diag: bool) -> [[f64; 6]; 6] {
        let mut blk = [[0.0f64; 6]; 6];
        for px in 0..q.len() {
            let qa = q[px];
            if qa == 0.0 {
                continue;
            }
            let va = &ea[px * 6..px * 6 + 6];
            let vb = &eb[px * 6..px * 6 + 6];
            let lo = usize::from(diag);
            for r in 0..6 {
                let f = va[r] * qa;
                for c in (r * lo)..6 {
                    blk[r][c] += f * vb[c];
                }
            }
        }
        blk
    }

    #[test]
    fn schur_block_matches_reference_bit_for_bit() {
        let mut st = 0x0bad_5eed_u64;
        let mut rnd = || {
            st = st
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (st >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let hw = 997;
        // Some pixels unobserved (q = 0), values over several magnitudes (rounding matters).
        let q: Vec<f64> = (0..hw)
            .map(|k| if k % 7 == 3 { 0.0 } else { inv_c(rnd() + 0.6) })
            .collect();
        let ea: Vec<f64> = (0..hw * 6)
            .map(|k| rnd() * (1 + k % 5) as f64 * 1e3)
            .collect();
        let eb: Vec<f64> = (0..hw * 6).map(|_| rnd() * 37.0).collect();
        let bits = |m: [[f64; 6]; 6]| m.map(|r| r.map(f64::to_bits));
        assert_eq!(
            bits(schur_block::<true>(&q, &ea, &ea)),
            bits(schur_block_reference(&q, &ea, &ea, true))
        );
        assert_eq!(
            bits(schur_block::<false>(&q, &ea, &eb)),
            bits(schur_block_reference(&q, &ea, &eb, false))
        );
        assert_ne!(schur_block::<false>(&q, &ea, &eb)[5][0], 0.0);
    }
}
