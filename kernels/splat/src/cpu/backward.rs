//! Backward pass: gradients of a scalar loss w.r.t. every Gaussian parameter and the camera pose.
//!
//! Structure (deterministic, no atomics): every (tile, Gaussian) entry of the sorted list gets its
//! own gradient slot, filled by its tile only ([`backward_tile`]); the slots are then reduced per
//! Gaussian in list order (tile-major), and the per-Gaussian pose contributions in index order.

use super::forward::{
    DET_EPS, ForwardState, NP, covariance, ewa_jacobian, fov_limits, pixel_span, ray_length,
    tile_grid,
};
use super::math::{
    M3, V3, add_m, dot, mm, mtv, mv, outer, quat_normalize, quat_to_rot, quat_to_rot_backward,
    sigmoid, transpose,
};
use super::normals::normals_from_depth_backward;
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
    let (tiles_x, _) = tile_grid(cam.width, cam.height);
    let w = cam.width as usize;
    let ox = (tile % tiles_x) * TILE_SIZE;
    let oy = (tile / tiles_x) * TILE_SIZE;
    let [start, end] = state.tile_ranges[tile as usize];
    let list = &state.list[start as usize..end as usize];
    for e in out.iter_mut() {
        *e = [0.0; 12];
    }
    let mut pix: Vec<usize> = Vec::with_capacity(NP);
    let mut tr = [0.0f32; NP];
    let mut sc = [[0.0f32; 3]; NP];
    let mut sa = [0.0f32; NP];
    let mut sd = [0.0f32; NP];
    let mut ncon = [0u32; NP];
    let mut max_n = 0u32;
    for p in 0..NP {
        let px = ox + (p as u32 % TILE_SIZE);
        let py = oy + (p as u32 / TILE_SIZE);
        if px >= cam.width || py >= cam.height {
            pix.push(usize::MAX);
            continue;
        }
        let k = py as usize * w + px as usize;
        pix.push(k);
        tr[p] = state.final_t[k];
        sc[p] = opts.background;
        ncon[p] = state.n_contrib[k];
        max_n = max_n.max(ncon[p]);
    }
    for j in (0..max_n as usize).rev() {
        let g = &state.projected[list[j] as usize];
        let [ca, cb, cc] = g.conic;
        let mut acc = [0.0f32; 12];
        let (x0, x1, y0, y1) = pixel_span(g, ox, oy);
        for p in (y0..y1).flat_map(|y| (x0..x1).map(move |x| y * TILE_SIZE as usize + x)) {
            if (j as u32) >= ncon[p] {
                continue;
            }
            let px = (ox + (p as u32 % TILE_SIZE)) as f32;
            let py = (oy + (p as u32 / TILE_SIZE)) as f32;
            let dx = g.mean2d[0] - px;
            let dy = g.mean2d[1] - py;
            let power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
            if power > 0.0 {
                continue;
            }
            let gauss = power.exp();
            let raw = g.opacity * gauss;
            let alpha = raw.min(opts.alpha_max);
            if alpha < opts.alpha_min {
                continue;
            }
            let k = pix[p];
            let t_g = tr[p] / (1.0 - alpha);
            let wgt = alpha * t_g;
            let gc = pg.color[k];
            let (ga, gd) = (pg.alpha[k], pg.dist[k]);
            let l = g.dist + g.ray_plane[0] * dx + g.ray_plane[1] * dy;
            let mut dalpha = ga * (1.0 - sa[p]) + gd * (l - sd[p]);
            for ch in 0..3 {
                dalpha += gc[ch] * (g.color[ch] - sc[p][ch]);
                acc[6 + ch] += gc[ch] * wgt;
            }
            dalpha *= t_g;
            let dl = gd * wgt;
            acc[9] += dl;
            acc[10] += dl * dx;
            acc[11] += dl * dy;
            acc[0] += dl * g.ray_plane[0];
            acc[1] += dl * g.ray_plane[1];
            if raw < opts.alpha_max {
                acc[5] += dalpha * gauss;
                let dpow = dalpha * alpha;
                acc[2] += dpow * (-0.5 * dx * dx);
                acc[3] += dpow * (-dx * dy);
                acc[4] += dpow * (-0.5 * dy * dy);
                acc[0] += dpow * (-(ca * dx + cb * dy));
                acc[1] += dpow * (-(cc * dy + cb * dx));
            }
            for ch in 0..3 {
                sc[p][ch] = alpha * g.color[ch] + (1.0 - alpha) * sc[p][ch];
            }
            sa[p] = alpha + (1.0 - alpha) * sa[p];
            sd[p] = alpha * l + (1.0 - alpha) * sd[p];
            tr[p] = t_g;
        }
        out[j] = acc;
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
    let sigma = covariance(&rot, s);
    let lim = fov_limits(cam, opts);
    let jm = ewa_jacobian(cam, lim, t);
    let tm = [mtv(wm, jm[0]), mtv(wm, jm[1])];
    let st = [mv(&sigma, tm[0]), mv(&sigma, tm[1])];
    let (ca, cb, cc) = (dot(tm[0], st[0]), dot(tm[0], st[1]), dot(tm[1], st[1]));
    let det = ca * cc - cb * cb;
    if !(det > DET_EPS) {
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

    // Conic -> 2D covariance.
    let (d_a, d_b, d_c) = (eg[2], eg[3], eg[4]);
    let d2 = det * det;
    let ga = d_a * (-cc * cc / d2) + d_b * (cb * cc / d2) + d_c * (-cb * cb / d2) + d_det_h * cc;
    let gb =
        d_a * (2.0 * cb * cc / d2) + d_b * (-(ca * cc + cb * cb) / d2) + d_c * (2.0 * ca * cb / d2)
            - 2.0 * d_det_h * cb;
    let gc = d_a * (-cb * cb / d2) + d_b * (ca * cb / d2) + d_c * (-ca * ca / d2) + d_det_h * ca;
    let g2 = [[ga, 0.5 * gb], [0.5 * gb, gc]];

    // cov2 = T Σ Tᵀ: dΣ = Tᵀ G T, dT = 2 G T Σ.
    let mut dsigma = [[0.0f32; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            dsigma[a][b] = (0..2)
                .map(|k| (0..2).map(|l| tm[k][a] * g2[k][l] * tm[l][b]).sum::<f32>())
                .sum();
        }
    }
    let dtm = [
        [
            2.0 * (g2[0][0] * st[0][0] + g2[0][1] * st[1][0]),
            2.0 * (g2[0][0] * st[0][1] + g2[0][1] * st[1][1]),
            2.0 * (g2[0][0] * st[0][2] + g2[0][1] * st[1][2]),
        ],
        [
            2.0 * (g2[1][0] * st[0][0] + g2[1][1] * st[1][0]),
            2.0 * (g2[1][0] * st[0][1] + g2[1][1] * st[1][1]),
            2.0 * (g2[1][0] * st[0][2] + g2[1][1] * st[1][2]),
        ],
    ];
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

    // Σ = R S² Rᵀ.
    let mut drot = [[0.0f32; 3]; 3];
    let dsr = mm(&dsigma, &rot);
    for a in 0..3 {
        for k in 0..3 {
            drot[a][k] += 2.0 * dsr[a][k] * s[k] * s[k];
        }
    }
    let rdr = mm(&transpose(&rot), &dsr);
    for k in 0..3 {
        out.log_scale[k] += 2.0 * s[k] * s[k] * rdr[k][k];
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
/// same inputs.
pub fn backward(
    gs: &Gaussians,
    cam: &RenderCamera,
    opts: &RenderOptions,
    state: &ForwardState,
    grads: &OutputGrads,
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
    let (tiles_x, tiles_y) = tile_grid(cam.width, cam.height);
    let mut entries = vec![[0.0f32; 12]; state.list.len()];
    for tile in 0..tiles_x * tiles_y {
        let [s, e] = state.tile_ranges[tile as usize];
        backward_tile(
            state,
            cam,
            opts,
            &pg,
            tile,
            &mut entries[s as usize..e as usize],
        );
    }
    // Fixed-order reduction: list order (tile-major, then depth).
    let mut per_g = vec![[0.0f32; 12]; gs.len()];
    for (e, &gi) in entries.iter().zip(state.list.iter()) {
        let acc = &mut per_g[gi as usize];
        for k in 0..12 {
            acc[k] += e[k];
        }
    }
    let mut out = GaussianGrads::zeros(gs.len());
    let mut dw = [[0.0f64; 3]; 3];
    let mut dtcw = [0.0f64; 3];
    for (i, eg) in per_g.iter().enumerate() {
        if !state.projected[i].visible() || eg.iter().all(|v| *v == 0.0) {
            continue;
        }
        let pgr = project_backward(gs, i, cam, opts, eg);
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
