//! Backward pass: gradients of a scalar loss w.r.t. every Gaussian parameter and the camera pose.
//!
//! Structure (deterministic, no atomics): every (tile, Gaussian) entry of the sorted list gets its
//! own gradient slot, filled by its tile only ([`backward_tile`]); the slots are then reduced per
//! Gaussian in list order (tile-major), and the per-Gaussian pose contributions in index order.

use super::forward::{
    CHUNK, DET_EPS, ForwardState, NP, PREFETCH_AHEAD, cov2, ewa_jacobian, fov_limits, prefetch,
    ray_length, row_px, split_tile_rows, tile_grid,
};
use super::math::{
    M3, V3, add_m, dot, mtv, mv, outer, quat_normalize, quat_to_rot, quat_to_rot_backward, sigmoid,
};
use super::normals::normals_from_depth_backward;
use super::par::{self, Par};
use super::row::{BwdAcc, Entry, Isa, Thresh, bwd_entry};
use crate::error::{Result, SplatError, check_len};
use crate::types::{GaussianGrads, Gaussians, OutputGrads, RenderCamera, RenderOptions, TILE_SIZE};

/// Per entry screen-space gradient:
/// `[dmean2d.x, dmean2d.y, dconic.a, dconic.b, dconic.c, dopacity, dcolor.rgb, ddist, dray_plane.xy]`.
pub type EntryGrad = [f32; 12];

/// Per pixel gradients of the blended quantities: colour (3), accumulated alpha, blended distance.
#[derive(Clone, Debug, Default)]
pub struct PixelGrads {
    pub color: Vec<[f32; 3]>,
    pub alpha: Vec<f32>,
    pub dist: Vec<f32>,
}

fn check_grad(what: &'static str, v: &[f32], n: usize) -> Result<()> {
    if v.is_empty() {
        Ok(())
    } else {
        check_len(what, n, v.len())
    }
}

/// Converts output gradients into gradients of the raw blended sums, including the depth
/// normalisation `depth = D / (ℓ_pix A)` and the normals-from-depth chain.
pub fn pixel_grads(cam: &RenderCamera, state: &ForwardState, grads: &OutputGrads) -> PixelGrads {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let n = w * h;
    let mut d_depth = if grads.depth.is_empty() {
        vec![0.0; n]
    } else {
        grads.depth.clone()
    };
    if !grads.normal.is_empty() {
        normals_from_depth_backward(&state.depth, cam, &grads.normal, &mut d_depth);
    }
    let mut pg = PixelGrads {
        color: vec![[0.0; 3]; n],
        alpha: vec![0.0; n],
        dist: vec![0.0; n],
    };
    for k in 0..n {
        if !grads.color.is_empty() {
            pg.color[k] = [
                grads.color[3 * k],
                grads.color[3 * k + 1],
                grads.color[3 * k + 2],
            ];
        }
        let ga = if grads.alpha.is_empty() {
            0.0
        } else {
            grads.alpha[k]
        };
        let a = state.alpha[k];
        if a > 0.0 {
            let lpix = ray_length(cam, (k % w) as f32, (k / w) as f32);
            pg.dist[k] = d_depth[k] / (lpix * a);
            pg.alpha[k] = ga - d_depth[k] * state.depth[k] / a;
        } else {
            pg.alpha[k] = ga;
        }
        for v in pg.color[k]
            .iter_mut()
            .chain([&mut pg.alpha[k], &mut pg.dist[k]])
        {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
    }
    pg
}

/// Back-to-front pass over one tile: writes the gradient slot of each of the tile's list entries
/// (`out.len()` equals the tile's list length). Tiles are independent.
pub fn backward_tile(
    state: &ForwardState,
    cam: &RenderCamera,
    opts: &RenderOptions,
    pg: &PixelGrads,
    tile: u32,
    out: &mut [EntryGrad],
) {
    backward_tile_impl(state, cam, opts, pg, tile, out, true, Isa::best());
}

/// [`backward_tile`] with the per-row culling on or off (`cull`) and with the row kernels of
/// `isa` (same results, see [`super::row`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_tile_impl(
    state: &ForwardState,
    cam: &RenderCamera,
    opts: &RenderOptions,
    pg: &PixelGrads,
    tile: u32,
    out: &mut [EntryGrad],
    cull: bool,
    isa: Isa,
) {
    let (tiles_x, _) = tile_grid(cam.width, cam.height);
    let w = cam.width as usize;
    let ox = (tile % tiles_x) * TILE_SIZE;
    let oy = (tile / tiles_x) * TILE_SIZE;
    let [start, end] = state.tile_ranges[tile as usize];
    let list = &state.list[start as usize..end as usize];
    for e in out.iter_mut() {
        *e = [0.0; 12];
    }
    let mut s = BwdAcc::default();
    let mut max_n = 0u32;
    for p in 0..NP {
        let px = ox + (p as u32 % TILE_SIZE);
        let py = oy + (p as u32 / TILE_SIZE);
        if px >= cam.width || py >= cam.height {
            continue;
        }
        let (q, l) = (p / 4, p % 4);
        let k = py as usize * w + px as usize;
        s.tr[q][l] = state.final_t[k];
        for ch in 0..3 {
            s.sc[ch][q][l] = opts.background[ch];
            s.gc[ch][q][l] = pg.color[k][ch];
        }
        s.ga[q][l] = pg.alpha[k];
        s.gd[q][l] = pg.dist[k];
        s.ncon[q][l] = state.n_contrib[k];
        max_n = max_n.max(state.n_contrib[k]);
    }
    let th = Thresh {
        alpha_min: opts.alpha_min,
        alpha_max: opts.alpha_max,
        transmittance_min: opts.transmittance_min,
    };
    let pxs = row_px(ox);
    // The forward's spans of this tile's entries, when it recorded them (and culling is on).
    let cached = (cull && state.spans.len() == state.list.len())
        .then(|| &state.spans[start as usize..end as usize]);
    for j in (0..max_n as usize).rev() {
        if let Some(ahead) = j.checked_sub(PREFETCH_AHEAD) {
            prefetch(&state.projected[list[ahead] as usize]);
        }
        let g = &state.projected[list[j] as usize];
        let e = match cached {
            Some(sp) => Entry::with_spans(g, ox, oy, sp[j]),
            None => Entry::new(g, ox, oy, opts.alpha_min, cull),
        };
        out[j] = bwd_entry(&mut s, &e, &pxs, j as u32, &th, isa);
    }
}

/// Parameter gradients of one Gaussian plus its contribution to the pose gradient.
#[derive(Clone, Copy, Debug, Default)]
pub struct ParamGrad {
    pub mean: V3,
    pub rotation: [f32; 4],
    pub log_scale: V3,
    pub opacity_logit: f32,
    pub color: V3,
    /// dL/dW (world-to-camera rotation) and dL/dt_cw from this Gaussian.
    pub d_rot_cw: M3,
    pub d_t_cw: V3,
}

/// Chains a screen-space gradient of Gaussian `i` back to its parameters (recomputes the
/// projection). Returns zeros if the Gaussian is not projectable.
pub fn project_backward(
    gs: &Gaussians,
    i: usize,
    cam: &RenderCamera,
    opts: &RenderOptions,
    eg: &EntryGrad,
) -> ParamGrad {
    let mut out = ParamGrad::default();
    let mu = gs.means[i];
    let (qn, qnorm) = quat_normalize(gs.rotations[i]);
    if qnorm == 0.0 {
        return out;
    }
    let ls = gs.log_scales[i];
    let logit = gs.opacity_logits[i];
    let col = gs.colors[i];
    let wm = &cam.rot_cw;
    let t0 = mv(wm, mu);
    let t = [
        t0[0] + cam.t_cw[0],
        t0[1] + cam.t_cw[1],
        t0[2] + cam.t_cw[2],
    ];
    let rot = quat_to_rot(qn);
    let s = [ls[0].exp(), ls[1].exp(), ls[2].exp()];
    let lim = fov_limits(cam, opts);
    let jm = ewa_jacobian(cam, lim, t);
    let tm = [mtv(wm, jm[0]), mtv(wm, jm[1])];
    let dil = opts.dilation_px2;
    let raw = cov2(&rot, s, &tm);
    let cv = raw.dilated(dil);
    let det = cv.det;
    if !(raw.det > DET_EPS) || !(det > DET_EPS) {
        return out;
    }
    let h = (det / (det + DET_EPS) + DET_EPS).sqrt();
    let sig = sigmoid(logit);

    // Opacity and colour.
    let d_op = eg[5];
    out.opacity_logit = d_op * h * sig * (1.0 - sig);
    let d_det_h = d_op * sig * DET_EPS / (2.0 * h * (det + DET_EPS) * (det + DET_EPS));
    for ch in 0..3 {
        out.color[ch] = if col[ch] >= 0.0 { eg[6 + ch] } else { 0.0 };
    }

    // Conic C = Σ₂⁻¹ and the opacity factor's det(Σ₂), as functions of M (Σ₂ = M Mᵀ + d I, the
    // constant dilation changes no derivative with respect to Σ₂):
    // dL/dM = 2 (dL/dΣ₂) M with dL/dΣ₂ = -C G C + d_det adj(Σ₂), G = dL/dC. Forming dL/dΣ₂
    // (entries ~ 1/λ_min²) and multiplying by M (columns ~ sqrt(λ_max)) cancels in f32 by the
    // eigenvalue ratio; instead use P = C M = adj(Σ₂) M / det, whose column k is
    // `Σ_{l≠k} (m_k × m_l) w_l / det` with `w_l = (m_l.y, -m_l.x)` and the crosses of [`Cov2`]:
    // dL/dM = 2 (d_det det P - C G P), no cancellation beyond the 2D products themselves.
    let (d_a, d_b, d_c) = (eg[2], eg[3], eg[4]);
    let x = cv.x;
    let wv = cv.m.map(|m| [m[1], -m[0]]);
    let comb =
        |u: f32, p: [f32; 2], v: f32, q: [f32; 2]| [u * p[0] + v * q[0], u * p[1] + v * q[1]];
    // adj(Σ₂ + d I) m_k = adj(Σ₂) m_k + d m_k (= det P_k), d the low-pass dilation.
    let adjm = [
        comb(x[2], wv[1], -x[1], wv[2]),
        comb(-x[2], wv[0], x[0], wv[2]),
        comb(x[1], wv[0], -x[0], wv[1]),
    ];
    let adjm: [[f32; 2]; 3] =
        std::array::from_fn(|k| [adjm[k][0] + dil * cv.m[k][0], adjm[k][1] + dil * cv.m[k][1]]);
    let id = 1.0 / det;
    let conic = [cv.c * id, -cv.b * id, cv.a * id];
    let mut dtl = [[0.0f32; 3]; 2];
    for k in 0..3 {
        let p = [adjm[k][0] * id, adjm[k][1] * id];
        // G p, G = [[d_a, d_b / 2], [d_b / 2, d_c]].
        let gp = [d_a * p[0] + 0.5 * d_b * p[1], 0.5 * d_b * p[0] + d_c * p[1]];
        let cgp = [
            conic[0] * gp[0] + conic[1] * gp[1],
            conic[1] * gp[0] + conic[2] * gp[1],
        ];
        let dm = [
            2.0 * (d_det_h * adjm[k][0] - cgp[0]),
            2.0 * (d_det_h * adjm[k][1] - cgp[1]),
        ];
        // m_k = s_k (T R)_{·k}: d log s_k = dm · m_k, d(T R)_{ik} = dm_i s_k.
        out.log_scale[k] += dm[0] * cv.m[k][0] + dm[1] * cv.m[k][1];
        dtl[0][k] = dm[0] * s[k];
        dtl[1][k] = dm[1] * s[k];
    }
    // (T R) rows = Rᵀ T rows: dT_i = R dTl_i, dR = Σ_i T_i dTl_iᵀ.
    let dtm = [mv(&rot, dtl[0]), mv(&rot, dtl[1])];
    let mut drot = [[0.0f32; 3]; 3];
    add_m(&mut drot, &outer(tm[0], dtl[0]));
    add_m(&mut drot, &outer(tm[1], dtl[1]));
    // T = J W.
    let dj = [mv(wm, dtm[0]), mv(wm, dtm[1])];
    add_m(&mut out.d_rot_cw, &outer(jm[0], dtm[0]));
    add_m(&mut out.d_rot_cw, &outer(jm[1], dtm[1]));
    let mut dt = [0.0f32; 3];
    let iz = 1.0 / t[2];
    dt[2] += dj[0][0] * (-cam.fx * iz * iz) + dj[1][1] * (-cam.fy * iz * iz);
    let (ux, uy) = (t[0] * iz, t[1] * iz);
    if ux.abs() < lim[0] {
        dt[0] += dj[0][2] * (-cam.fx * iz * iz);
        dt[2] += dj[0][2] * (2.0 * cam.fx * t[0] * iz * iz * iz);
    } else {
        dt[2] += dj[0][2] * (cam.fx * ux.clamp(-lim[0], lim[0]) * iz * iz);
    }
    if uy.abs() < lim[1] {
        dt[1] += dj[1][2] * (-cam.fy * iz * iz);
        dt[2] += dj[1][2] * (2.0 * cam.fy * t[1] * iz * iz * iz);
    } else {
        dt[2] += dj[1][2] * (cam.fy * uy.clamp(-lim[1], lim[1]) * iz * iz);
    }

    // Screen mean.
    let (dmx, dmy) = (eg[0], eg[1]);
    dt[0] += dmx * cam.fx * iz;
    dt[1] += dmy * cam.fy * iz;
    dt[2] += -(dmx * cam.fx * t[0] + dmy * cam.fy * t[1]) * iz * iz;

    // Distance and RaDe-GS ray plane.
    let dist = dot(t, t).sqrt();
    let mut ddist = eg[9];
    ray_plane_backward(
        cam,
        &rot,
        ls,
        t,
        dist,
        [eg[10], eg[11]],
        &mut ddist,
        &mut dt,
        &mut drot,
        &mut out.log_scale,
        &mut out.d_rot_cw,
    );
    if dist > 0.0 {
        for k in 0..3 {
            dt[k] += ddist * t[k] / dist;
        }
    }

    // Rotation (through the normalisation).
    let dqn = quat_to_rot_backward(qn, &drot);
    let qd: f32 = (0..4).map(|k| qn[k] * dqn[k]).sum();
    for k in 0..4 {
        out.rotation[k] = (dqn[k] - qn[k] * qd) / qnorm;
    }

    // t = W μ + t_cw.
    out.mean = mtv(wm, dt);
    add_m(&mut out.d_rot_cw, &outer(dt, mu));
    out.d_t_cw = dt;
    out
}

/// Backward of [`super::forward::ray_plane`]; adds into the given accumulators.
#[allow(clippy::too_many_arguments)]
fn ray_plane_backward(
    cam: &RenderCamera,
    rot: &M3,
    log_scale: V3,
    t: V3,
    dist: f32,
    drho: [f32; 2],
    ddist: &mut f32,
    dt: &mut V3,
    drot: &mut M3,
    dls: &mut V3,
    dw: &mut M3,
) {
    let wm = &cam.rot_cw;
    let a = t[0] / t[2];
    let b = t[1] / t[2];
    let r = [a, b, 1.0];
    let v = mtv(wm, r);
    let u = mtv(rot, v);
    let lmin = log_scale[0].min(log_scale[1]).min(log_scale[2]);
    let w = [
        (2.0 * (lmin - log_scale[0])).exp(),
        (2.0 * (lmin - log_scale[1])).exp(),
        (2.0 * (lmin - log_scale[2])).exp(),
    ];
    let ml = [w[0] * u[0], w[1] * u[1], w[2] * u[2]];
    let mw = mv(rot, ml);
    let m = mv(wm, mw);
    let den = dot(m, r);
    let q = 1.0 + a * a + b * b;
    if !(den > 1e-7 * dot(m, m).sqrt() * q.sqrt()) {
        return;
    }
    let nu = (1.0 + b * b) * m[0] - a * b * m[1] - a * m[2];
    let nv = -a * b * m[0] + (1.0 + a * a) * m[1] - b * m[2];
    let rho = [
        dist * nu / (q * cam.fx * den),
        dist * nv / (q * cam.fy * den),
    ];
    if !(rho[0].is_finite() && rho[1].is_finite()) {
        return;
    }
    let s = drho[0] * rho[0] + drho[1] * rho[1];
    if dist > 0.0 {
        *ddist += s / dist;
    }
    let dnu = drho[0] * dist / (q * cam.fx * den);
    let dnv = drho[1] * dist / (q * cam.fy * den);
    let dq = -s / q;
    let dden = -s / den;
    let mut dm = [0.0f32; 3];
    let (mut da, mut db) = (0.0f32, 0.0f32);
    dm[0] += dnu * (1.0 + b * b);
    dm[1] += -dnu * a * b;
    dm[2] += -dnu * a;
    da += dnu * (-b * m[1] - m[2]);
    db += dnu * (2.0 * b * m[0] - a * m[1]);
    dm[0] += -dnv * a * b;
    dm[1] += dnv * (1.0 + a * a);
    dm[2] += -dnv * b;
    da += dnv * (-b * m[0] + 2.0 * a * m[1]);
    db += dnv * (-a * m[0] - m[2]);
    for k in 0..3 {
        dm[k] += dden * r[k];
    }
    da += dden * m[0];
    db += dden * m[1];
    da += 2.0 * a * dq;
    db += 2.0 * b * dq;
    let dmw = mtv(wm, dm);
    add_m(dw, &outer(dm, mw));
    add_m(drot, &outer(dmw, ml));
    let dml = mtv(rot, dmw);
    let mut du = [0.0f32; 3];
    for k in 0..3 {
        dls[k] += dml[k] * u[k] * (-2.0 * w[k]);
        du[k] = dml[k] * w[k];
    }
    add_m(drot, &outer(v, du));
    let dv = mv(rot, du);
    add_m(dw, &outer(r, dv));
    let dr = mv(wm, dv);
    da += dr[0];
    db += dr[1];
    let iz = 1.0 / t[2];
    dt[0] += da * iz;
    dt[1] += db * iz;
    dt[2] += -(da * a + db * b) * iz;
}

/// Gradients of a scalar loss w.r.t. all Gaussian parameters and the camera pose, given the
/// loss gradients w.r.t. the rendered images. `state` must come from [`super::forward`] on the
/// same inputs. Runs on the calling thread ([`backward_with`] splits the work; the result
/// does not depend on the split).
pub fn backward(
    gs: &Gaussians,
    cam: &RenderCamera,
    opts: &RenderOptions,
    state: &ForwardState,
    grads: &OutputGrads,
) -> Result<GaussianGrads> {
    backward_with(gs, cam, opts, state, grads, Par::default())
}

/// Fills the gradient slot of every list entry ([`backward_tile`] per tile), one tile row per
/// work item (a row's entries are contiguous in the tile-major list).
pub fn backward_all(
    state: &ForwardState,
    cam: &RenderCamera,
    opts: &RenderOptions,
    pg: &PixelGrads,
    par: Par,
) -> Vec<EntryGrad> {
    let (tiles_x, tiles_y) = tile_grid(cam.width, cam.height);
    let mut entries = vec![[0.0f32; 12]; state.list.len()];
    let items: Vec<_> = split_tile_rows(&mut entries, &state.tile_ranges, tiles_x, tiles_y)
        .into_iter()
        .enumerate()
        .map(|(ty, (base, row))| (ty as u32, base, row))
        .collect();
    par::map(par, items, |(ty, base, row)| {
        for tx in 0..tiles_x {
            let tile = ty * tiles_x + tx;
            let [s, e] = state.tile_ranges[tile as usize];
            backward_tile(
                state,
                cam,
                opts,
                pg,
                tile,
                &mut row[s as usize - base..e as usize - base],
            );
        }
    });
    entries
}

/// Sums the per-entry slots per Gaussian in list order (tile-major, then depth). The Gaussians
/// are split into contiguous index ranges, one work item each, and every item scans the whole
/// list for its own Gaussians: each Gaussian's sum still runs over its entries in list order, so
/// the result does not depend on the split (nor on `par`).
pub fn reduce_entries(entries: &[EntryGrad], list: &[u32], n: usize, par: Par) -> Vec<EntryGrad> {
    let mut per_g = vec![[0.0f32; 12]; n];
    let parts = (2 * par.workers()).min(n.max(1));
    let size = n.div_ceil(parts).max(1);
    let items: Vec<_> = per_g.chunks_mut(size).enumerate().collect();
    par::map(par, items, |(c, dst)| {
        let lo = (c * size) as u32;
        let len = dst.len() as u32;
        for (e, &gi) in entries.iter().zip(list) {
            // Wrapping: `gi < lo` maps above `len`.
            let k = gi.wrapping_sub(lo);
            if k < len {
                let acc = &mut dst[k as usize];
                for (a, v) in acc.iter_mut().zip(e) {
                    *a += v;
                }
            }
        }
    });
    per_g
}

/// [`backward`] on `par` threads: the per-entry slots are filled per tile row, summed per
/// Gaussian in list order, chained to the parameters per Gaussian chunk and the pose terms
/// summed in index order (f64), so the result is bit-identical for every `par`.
pub fn backward_with(
    gs: &Gaussians,
    cam: &RenderCamera,
    opts: &RenderOptions,
    state: &ForwardState,
    grads: &OutputGrads,
    par: Par,
) -> Result<GaussianGrads> {
    super::forward::check_inputs(gs, cam)?;
    if state.width != cam.width || state.height != cam.height {
        return Err(SplatError::State(format!(
            "state is {}x{}, camera {}x{}",
            state.width, state.height, cam.width, cam.height
        )));
    }
    if state.projected.len() != gs.len() {
        return Err(SplatError::State(format!(
            "state has {} Gaussians, input {}",
            state.projected.len(),
            gs.len()
        )));
    }
    let n = (cam.width * cam.height) as usize;
    check_grad("OutputGrads.color", &grads.color, 3 * n)?;
    check_grad("OutputGrads.depth", &grads.depth, n)?;
    check_grad("OutputGrads.alpha", &grads.alpha, n)?;
    check_grad("OutputGrads.normal", &grads.normal, 3 * n)?;
    let pg = pixel_grads(cam, state, grads);
    let entries = backward_all(state, cam, opts, &pg, par);
    let per_g = reduce_entries(&entries, &state.list, gs.len(), par);
    drop(entries);
    let items: Vec<_> = per_g.chunks(CHUNK).enumerate().collect();
    let chunks = par::map(par, items, |(c, egs)| {
        egs.iter()
            .enumerate()
            .map(|(k, eg)| {
                let i = c * CHUNK + k;
                if !state.projected[i].visible() || eg.iter().all(|v| *v == 0.0) {
                    None
                } else {
                    Some(project_backward(gs, i, cam, opts, eg))
                }
            })
            .collect::<Vec<_>>()
    });
    let mut out = GaussianGrads::zeros(gs.len());
    let mut dw = [[0.0f64; 3]; 3];
    let mut dtcw = [0.0f64; 3];
    for (i, pgr) in chunks.iter().flatten().enumerate() {
        let Some(pgr) = pgr else { continue };
        let eg = &per_g[i];
        out.means[i] = pgr.mean;
        out.rotations[i] = pgr.rotation;
        out.log_scales[i] = pgr.log_scale;
        out.opacity_logits[i] = pgr.opacity_logit;
        out.colors[i] = pgr.color;
        out.mean2d_norm[i] = (eg[0] * eg[0] + eg[1] * eg[1]).sqrt();
        for a in 0..3 {
            dtcw[a] += pgr.d_t_cw[a] as f64;
            for b in 0..3 {
                dw[a][b] += pgr.d_rot_cw[a][b] as f64;
            }
        }
    }
    // Left twist: δW = [φ]× W, δt = [φ]× t + τ.
    let wm = cam.rot_cw.map(|r| r.map(|v| v as f64));
    let mut mmat = [[0.0f64; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            mmat[a][b] = (0..3).map(|k| dw[a][k] * wm[b][k]).sum();
        }
    }
    let tc = cam.t_cw.map(|v| v as f64);
    let tx = [
        tc[1] * dtcw[2] - tc[2] * dtcw[1],
        tc[2] * dtcw[0] - tc[0] * dtcw[2],
        tc[0] * dtcw[1] - tc[1] * dtcw[0],
    ];
    out.pose = [
        dtcw[0] as f32,
        dtcw[1] as f32,
        dtcw[2] as f32,
        (mmat[2][1] - mmat[1][2] + tx[0]) as f32,
        (mmat[0][2] - mmat[2][0] + tx[1]) as f32,
        (mmat[1][0] - mmat[0][1] + tx[2]) as f32,
    ];
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::forward::{TileBuf, forward_with, rasterize_tile_impl};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The branch-free integer rounding of the row spans equals the f64 one, for random conics
    /// from round to needle-thin, means on and off the tile, and every row and column window.
    #[test]
    fn fast_row_span_equals_span() {
        use crate::cpu::forward::{Projected, RowCull};
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut checked = 0u64;
        for i in 0..20_000 {
            let e: f32 = rng.random_range(-12.0..6.0);
            let a: f32 = (rng.random_range(-1.0f32..1.0) + e).exp();
            let c: f32 = (rng.random_range(-1.0f32..1.0) + if i % 3 == 0 { -e } else { e }).exp();
            let b: f32 = rng.random_range(-1.0f32..1.0) * (a * c).sqrt();
            let g = Projected {
                mean2d: [rng.random_range(-40.0..60.0), rng.random_range(-40.0..60.0)],
                conic: [a, b, c],
                opacity: rng.random_range(0.001..1.0),
                ..Projected::default()
            };
            let rc = RowCull::new(&g, 1.0 / 255.0, true);
            let ox = 16 * rng.random_range(0u32..3);
            let oy = 16 * rng.random_range(0u32..3);
            let x0 = rng.random_range(0usize..=16);
            let x1 = rng.random_range(x0..=16);
            let y0 = rng.random_range(0usize..=16);
            let y1 = rng.random_range(y0..=16);
            let (mut a4, mut b4) = ([(0u8, 0u8); 16], [(0u8, 0u8); 16]);
            rc.spans((ox, oy), (x0, x1, y0, y1), &mut a4);
            rc.spans_scalar((ox, oy), (x0, x1, y0, y1), &mut b4);
            assert_eq!(a4, b4, "conic {a} {b} {c}, mean {:?}", g.mean2d);
            for py in 0..48u32 {
                let x0 = rng.random_range(0usize..=16);
                let x1 = rng.random_range(x0..=16);
                assert_eq!(
                    rc.span(py, ox, x0, x1),
                    rc.span_fast(py, ox, x0, x1),
                    "conic {a} {b} {c}, mean {:?}, row {py}, ox {ox}, [{x0}, {x1})",
                    g.mean2d
                );
                checked += 1;
            }
        }
        assert!(checked > 900_000);
    }

    /// Per-row culling changes the work, not a bit of the images or the per-entry gradients:
    /// random Gaussians with needles, discs and large flat ones, every tile with and without.
    #[test]
    fn row_culling_is_exact() {
        let cam = RenderCamera {
            width: 100,
            height: 70,
            fx: 80.0,
            fy: 85.0,
            cx: 49.3,
            cy: 35.6,
            rot_cw: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            t_cw: [0.0; 3],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut g = Gaussians::default();
        for i in 0..1500 {
            let z: f32 = rng.random_range(0.5..5.0);
            g.means.push([
                rng.random_range(-0.7f32..0.7) * z,
                rng.random_range(-0.5f32..0.5) * z,
                z,
            ]);
            g.rotations
                .push(std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
            let base = (0.03 * z).ln();
            let mut ls: [f32; 3] = std::array::from_fn(|_| base + rng.random_range(-1.0..1.0));
            match i % 4 {
                0 => {
                    ls[0] -= 6.0;
                    ls[1] -= 6.0;
                }
                1 => ls[i % 3] -= 9.0,
                2 => ls = ls.map(|v| v + 1.5),
                _ => {}
            }
            g.log_scales.push(ls);
            g.opacity_logits.push(rng.random_range(-3.0..6.0));
            g.colors
                .push(std::array::from_fn(|_| rng.random_range(0.0..1.0)));
            g.anchors.push(0);
        }
        let opts = RenderOptions::default();
        let (_, st) = forward_with(&g, &cam, &opts, Par::SERIAL).expect("forward");
        let n = (cam.width * cam.height) as usize;
        let og = OutputGrads {
            color: (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
            depth: (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
            alpha: (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
            normal: Vec::new(),
        };
        let pg = pixel_grads(&cam, &st, &og);
        let (tx, ty) = tile_grid(cam.width, cam.height);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let (mut culled, mut full) = (0u64, 0u64);
        let mut isas = std::collections::BTreeSet::new();
        for tile in 0..tx * ty {
            let (mut a, mut b) = (TileBuf::default(), TileBuf::default());
            rasterize_tile_impl(&st, &cam, &opts, tile, &mut a, true, Isa::best(), None);
            rasterize_tile_impl(&st, &cam, &opts, tile, &mut b, false, Isa::best(), None);
            let flat = |t: &TileBuf| {
                let mut v: Vec<f32> = t.color.iter().flatten().copied().collect();
                v.extend(&t.alpha);
                v.extend(&t.depth);
                v.extend(&t.final_t);
                v
            };
            assert!(
                bits(&flat(&a)) == bits(&flat(&b)),
                "tile {tile}: forward differs"
            );
            assert_eq!(a.n_contrib, b.n_contrib);
            // Every row kernel this processor runs (portable, SSE2, AVX2) against the best one.
            for isa in Isa::available() {
                let mut c = TileBuf::default();
                rasterize_tile_impl(&st, &cam, &opts, tile, &mut c, true, isa, None);
                assert!(
                    bits(&flat(&a)) == bits(&flat(&c)),
                    "tile {tile}: {isa:?} forward differs"
                );
                assert_eq!(a.n_contrib, c.n_contrib, "{isa:?}");
                assert_eq!(a.evaluated, c.evaluated, "{isa:?}");
                isas.insert(format!("{isa:?}"));
            }
            culled += a.evaluated;
            full += b.evaluated;
            let [s, e] = st.tile_ranges[tile as usize];
            let len = (e - s) as usize;
            let (mut ea, mut eb) = (vec![[0.0f32; 12]; len], vec![[0.0f32; 12]; len]);
            backward_tile_impl(&st, &cam, &opts, &pg, tile, &mut ea, true, Isa::best());
            backward_tile_impl(&st, &cam, &opts, &pg, tile, &mut eb, false, Isa::best());
            let fe = |v: &[EntryGrad]| bits(&v.iter().flatten().copied().collect::<Vec<_>>());
            assert!(fe(&ea) == fe(&eb), "tile {tile}: backward differs");
            for isa in Isa::available() {
                let mut ec = vec![[0.0f32; 12]; len];
                backward_tile_impl(&st, &cam, &opts, &pg, tile, &mut ec, true, isa);
                assert!(fe(&ea) == fe(&ec), "tile {tile}: {isa:?} backward differs");
            }
        }
        assert!(
            culled < full,
            "culling skipped nothing ({culled} of {full})"
        );
        println!("row kernels compared: {isas:?}");
        #[cfg(target_arch = "x86_64")]
        assert!(isas.contains("Sse2"), "{isas:?}");
    }
}
