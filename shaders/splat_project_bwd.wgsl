// Backward step 2: one thread per Gaussian sums its per-tile partials in slot order (a fixed
// order: its tiles row-major), then applies the chain rule through the projection (EWA conic,
// opacity, colour clamp, RaDe-GS ray-plane parameters) to the stored parameters: mean, wxyz
// quaternion (unnormalised, through the normalisation), log-scale, opacity logit and colour.
// Output per Gaussian, 16 floats: d mean xyz, d logit | d quat wxyz | d log-scale xyz,
// d mean2d x | d colour rgb, d mean2d y.

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> gauss: array<GaussIn>;
@group(0) @binding(2) var<storage, read> counts: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read> part0: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> part1: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read> part2: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> grads: array<vec4<f32>>;
// Per Gaussian dL/d(tau, phi) of the left pose perturbation T_cw <- Exp(tau, phi) T_cw:
// [tau xyz, 0], [phi xyz, 0].
@group(0) @binding(6) var<storage, read_write> pose_parts: array<vec4<f32>>;

// vee of the rotation-perturbation gradient of X' = (I + [phi]x) X (I - [phi]x) for dL/dX = G.
fn rot_pert_grad(x: mat3x3<f32>, g: mat3x3<f32>) -> vec3<f32> {
    let a = x * transpose(g) - transpose(g) * x;
    // a[col][row]: (A12 - A21, A20 - A02, A01 - A10)
    return vec3<f32>(a[2][1] - a[1][2], a[0][2] - a[2][0], a[1][0] - a[0][1]);
}

fn diag3(v: vec3<f32>) -> mat3x3<f32> {
    return mat3x3<f32>(vec3<f32>(v.x, 0.0, 0.0), vec3<f32>(0.0, v.y, 0.0), vec3<f32>(0.0, 0.0, v.z));
}

fn outer(a: vec3<f32>, b: vec3<f32>) -> mat3x3<f32> {
    // a b^T: column j = a * b[j]
    return mat3x3<f32>(a * b.x, a * b.y, a * b.z);
}

// dL/dq (unit quaternion wxyz) from dL/dR, G[col][row] = dL/dR[row][col].
fn quat_grad(q: vec4<f32>, g: mat3x3<f32>) -> vec4<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    let g00 = g[0][0]; let g01 = g[1][0]; let g02 = g[2][0];
    let g10 = g[0][1]; let g11 = g[1][1]; let g12 = g[2][1];
    let g20 = g[0][2]; let g21 = g[1][2]; let g22 = g[2][2];
    let dw = 2.0 * (-z * g01 + y * g02 + z * g10 - x * g12 - y * g20 + x * g21);
    let dx = 2.0 * (y * g01 + z * g02 + y * g10 - 2.0 * x * g11 - w * g12 + z * g20 + w * g21 - 2.0 * x * g22);
    let dy = 2.0 * (-2.0 * y * g00 + x * g01 + w * g02 + x * g10 + z * g12 - w * g20 + z * g21 - 2.0 * y * g22);
    let dz = 2.0 * (-2.0 * z * g00 - w * g01 + x * g02 + w * g10 - 2.0 * z * g11 + y * g12 + x * g20 + y * g21);
    return vec4<f32>(dw, dx, dy, dz);
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let gi = gid.x + gid.y * nwg.x * 256u;
    if (gi >= cam.counts.x) {
        return;
    }
    let zero = vec4<f32>(0.0);
    let n = counts[gi];
    if (n == 0u) {
        grads[4u * gi] = zero;
        grads[4u * gi + 1u] = zero;
        grads[4u * gi + 2u] = zero;
        grads[4u * gi + 3u] = zero;
        pose_parts[2u * gi] = zero;
        pose_parts[2u * gi + 1u] = zero;
        return;
    }
    var s0 = vec4<f32>(0.0);
    var s1 = vec4<f32>(0.0);
    var s2 = vec4<f32>(0.0);
    let off = offsets[gi];
    for (var j = 0u; j < n; j = j + 1u) {
        s0 = s0 + part0[off + j];
        s1 = s1 + part1[off + j];
        s2 = s2 + part2[off + j];
    }
    let s = array<f32, 12>(s0.x, s0.y, s0.z, s0.w, s1.x, s1.y, s1.z, s1.w, s2.x, s2.y, s2.z, s2.w);
    let g = gauss[gi];
    let o = project_full(cam, g);
    let d_mean2d = vec2<f32>(s[0], s[1]);
    let d_conic = vec3<f32>(s[2], s[3], s[4]);
    let d_opac = s[5];
    var d_color = vec3<f32>(s[6], s[7], s[8]);
    let d_dist = s[9];
    let d_rho = vec2<f32>(s[10], s[11]);

    let fx = cam.intr.x;
    let fy = cam.intr.y;
    let t = o.t;
    let iz = 1.0 / t.z;
    let w = cam_rot(cam);

    // Colour clamp.
    d_color = select(vec3<f32>(0.0), d_color, g.color.xyz >= vec3<f32>(0.0));

    // Opacity: o = sigmoid(l) * h(det).
    let d_logit = d_opac * o.hfac * o.sig * (1.0 - o.sig);
    let d_h = d_opac * o.sig;
    let den = o.det + DET_MIN;
    var d_det = d_h * (DET_MIN / (den * den)) / (2.0 * o.hfac);

    // Conic C = Sigma2^-1 and det(Sigma2) as functions of M (Sigma2 = M M^T, M = T R S):
    // dL/dM = 2 (d_det det P - C G P), P = C M = adj(Sigma2) M / det, G = dL/dC. Column k of
    // adj(Sigma2) M is sum_{l != k} (m_k x m_l) w_l with w_l = (m_l.y, -m_l.x), i.e. by
    // components cross(u1, xc) and cross(xc, u0) over k. Never forms dL/dSigma2 (entries
    // ~ 1/lambda_min^2), whose product with M cancels by the eigenvalue ratio in f32. Same form
    // as `cpu::backward::project_backward`.
    // With the dilation d: adj(Sigma2 + d I) m_k = adj(Sigma2) m_k + d m_k.
    let dil = cam.lim.z;
    let adj_x = cross(o.u1, o.xc) + dil * o.u0;
    let adj_y = cross(o.xc, o.u0) + dil * o.u1;
    let inv_det = 1.0 / o.det;
    let p_x = adj_x * inv_det;
    let p_y = adj_y * inv_det;
    let gp_x = d_conic.x * p_x + 0.5 * d_conic.y * p_y;
    let gp_y = 0.5 * d_conic.y * p_x + d_conic.z * p_y;
    let cgp_x = o.conic.x * gp_x + o.conic.y * gp_y;
    let cgp_y = o.conic.y * gp_x + o.conic.z * gp_y;
    let dm_x = 2.0 * (d_det * adj_x - cgp_x);
    let dm_y = 2.0 * (d_det * adj_y - cgp_y);
    // m_k = s_k (T R)_{.k}: d log s_k = dm_k . m_k; d(T R) rows, then T = (T R) R^T, R.
    var d_log_s = dm_x * o.u0 + dm_y * o.u1;
    let d_tl0 = dm_x * o.s;
    let d_tl1 = dm_y * o.s;
    let d_tm0 = o.rot * d_tl0;
    let d_tm1 = o.rot * d_tl1;
    var d_rot = outer(o.tm0, d_tl0) + outer(o.tm1, d_tl1);
    // T = J W -> dL/dJ rows.
    let d_j0 = w * d_tm0;
    let d_j1 = w * d_tm1;
    var d_t = vec3<f32>(0.0);
    // J00 = fx / tz, J11 = fy / tz
    d_t.z = d_t.z - d_j0.x * fx * iz * iz - d_j1.y * fy * iz * iz;
    // J02 = -fx u / tz, u = clamp(tx / tz)
    let ux = t.x * iz;
    let uy = t.y * iz;
    let cux = clamp(ux, -cam.lim.x, cam.lim.x);
    let cuy = clamp(uy, -cam.lim.y, cam.lim.y);
    let dj02 = d_j0.z;
    let dj12 = d_j1.z;
    d_t.z = d_t.z + dj02 * fx * cux * iz * iz + dj12 * fy * cuy * iz * iz;
    if (!o.clamp_x) {
        // du/dtx = 1/tz, du/dtz = -tx/tz^2
        d_t.x = d_t.x - dj02 * fx * iz * iz;
        d_t.z = d_t.z + dj02 * fx * t.x * iz * iz * iz;
    }
    if (!o.clamp_y) {
        d_t.y = d_t.y - dj12 * fy * iz * iz;
        d_t.z = d_t.z + dj12 * fy * t.y * iz * iz * iz;
    }

    // Mean 2D.
    d_t.x = d_t.x + d_mean2d.x * fx * iz;
    d_t.y = d_t.y + d_mean2d.y * fy * iz;
    d_t.z = d_t.z - (d_mean2d.x * fx * t.x + d_mean2d.y * fy * t.y) * iz * iz;

    // Centre distance |t|.
    let dist = o.dist;
    d_t = d_t + d_dist * t / dist;

    // RaDe-GS rho = (P_u l / (q fx), P_v l / (q fy)).
    var d_minv = mat3x3<f32>(vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0));
    var d_mc_pose = vec3<f32>(0.0);
    if (o.rho_ok) {
        let a = ux;
        let b = uy;
        let q = 1.0 + a * a + b * b;
        let kx = dist / (q * fx);
        let ky = dist / (q * fy);
        let d_pu = d_rho.x * kx;
        let d_pv = d_rho.y * ky;
        let d_l = d_rho.x * o.pu / (q * fx) + d_rho.y * o.pv / (q * fy);
        let d_q = -(d_rho.x * o.rho.x + d_rho.y * o.rho.y) / q;
        let au = vec3<f32>(1.0 + b * b, -a * b, -a);
        let av = vec3<f32>(-a * b, 1.0 + a * a, -b);
        let d_nu = d_pu / o.dn;
        let d_nv = d_pv / o.dn;
        let d_dn = -(d_pu * o.pu + d_pv * o.pv) / o.dn;
        var d_m = d_nu * au + d_nv * av + d_dn * o.rhat;
        var d_r = d_dn * o.m;
        let d_au = d_nu * o.m;
        let d_av = d_nv * o.m;
        var d_ua = -b * d_au.y - d_au.z - b * d_av.x + 2.0 * a * d_av.y + 2.0 * a * d_q;
        var d_bb = 2.0 * b * d_au.x - a * d_au.y - a * d_av.x - d_av.z + 2.0 * b * d_q;
        // m = Mc rhat
        d_r = d_r + o.mc * d_m;
        d_ua = d_ua + d_r.x;
        d_bb = d_bb + d_r.y;
        let d_mc = outer(d_m, o.rhat);
        // a = tx / tz, b = ty / tz
        d_t.x = d_t.x + d_ua * iz;
        d_t.y = d_t.y + d_bb * iz;
        d_t.z = d_t.z - (d_ua * t.x + d_bb * t.y) * iz * iz;
        d_t = d_t + d_l * t / dist;
        // Mc = W Minv W^T
        d_minv = transpose(w) * d_mc * w;
        d_mc_pose = rot_pert_grad(o.mc, d_mc);
    }

    // Minv = R D R^T, D = exp(2 (lmin - log_s)); the common factor exp(2 lmin) has zero gradient
    // (rho is homogeneous of degree 0 in D), so only the per-axis -2 D_k d/dD_k remains.
    if (o.rho_ok) {
        let dvec = o.dvec;
        let symm = d_minv + transpose(d_minv);
        d_rot = d_rot + symm * o.rot * diag3(dvec);
        let rr = transpose(o.rot) * d_minv * o.rot;
        let dd = vec3<f32>(rr[0][0], rr[1][1], rr[2][2]);
        d_log_s = d_log_s - 2.0 * dd * dvec;
    }
    let d_qn = quat_grad(o.qn, d_rot);
    let d_q = (d_qn - o.qn * dot(o.qn, d_qn)) / o.qnorm;
    let d_mean = transpose(w) * d_t;

    // Pose: d p_C / d tau = I, d p_C / d phi = -[p_C]x; W enters through T = J W
    // (dT = J [phi]x W: sum_i (dL/dJ_i) x J_i) and through Mc.
    let d_phi = cross(t, d_t) + cross(d_j0, o.j0) + cross(d_j1, o.j1) + d_mc_pose;
    pose_parts[2u * gi] = vec4<f32>(d_t, 0.0);
    pose_parts[2u * gi + 1u] = vec4<f32>(d_phi, 0.0);

    grads[4u * gi] = vec4<f32>(d_mean, d_logit);
    grads[4u * gi + 1u] = d_q;
    grads[4u * gi + 2u] = vec4<f32>(d_log_s, d_mean2d.x);
    grads[4u * gi + 3u] = vec4<f32>(d_color, d_mean2d.y);
}
