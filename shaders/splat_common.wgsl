// Shared definitions of the Gaussian splatting kernels (hislam-splat, feature `gpu`).
// The host prepends this file to every splat_*.wgsl kernel, so the tile size and the blending
// constants are defined exactly once.
//
// Conventions (same as kernels/splat/src/lib.rs): camera frame x right, y down, z forward;
// pixel (x, y) is the ray through pixel coordinate (x, y) (pixel centres at integers), so the
// projected mean is (fx * tx / tz + cx, fy * ty / tz + cy). Quaternions are wxyz, normalised on use.

const TILE: u32 = 16u;
const TILE_PIXELS: u32 = 256u;
// The blending thresholds (alpha clamp/minimum, transmittance cut-off, near plane) and the
// background come from `RenderOptions` through `Camera.opts` / `Camera.bg`.
const DET_MIN: f32 = 1e-6;
// Per (tile, Gaussian) partial gradient width: mean2d (2), conic (3), opacity (1), colour (3),
// centre distance (1), ray-plane slope rho (2).
const NPART: u32 = 12u;

struct Camera {
    // width, height, tiles_x, tiles_y
    size: vec4<u32>,
    // fx, fy, cx, cy
    intr: vec4<f32>,
    // rows of the world-to-camera rotation (xyz), w unused
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    // translation (xyz), w unused
    t: vec4<f32>,
    // lim_x, lim_y (tangent clamps fov_clamp tan(fov/2)), dilation (px^2, added to the 2D
    // covariance), unused
    lim: vec4<f32>,
    // number of Gaussians, number of intersections, padded sort length, unused
    counts: vec4<u32>,
    // RenderOptions: near (world units), alpha_max, alpha_min, transmittance_min
    opts: vec4<f32>,
    // RenderOptions: background colour rgb (linear), unused
    bg: vec4<f32>,
};

// One input Gaussian: mean xyz + opacity logit, quaternion wxyz, log-scale xyz, linear RGB.
struct GaussIn {
    mean_op: vec4<f32>,
    quat: vec4<f32>,
    log_scale: vec4<f32>,
    color: vec4<f32>,
};

// One projected Gaussian.
struct Proj {
    // mean2d x, y (px), camera z, effective opacity
    p0: vec4<f32>,
    // conic a, b, c (1/px^2), centre distance |t|
    p1: vec4<f32>,
    // clamped colour rgb, radius (px)
    p2: vec4<f32>,
    // rho x, rho y (distance per pixel), unused, unused
    p3: vec4<f32>,
};

fn is_finite_f(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn finite3(v: vec3<f32>) -> bool {
    return is_finite_f(v.x) && is_finite_f(v.y) && is_finite_f(v.z);
}

fn finite4(v: vec4<f32>) -> bool {
    return finite3(v.xyz) && is_finite_f(v.w);
}

fn cam_rot(cam: Camera) -> mat3x3<f32> {
    // WGSL matrices are column-major: build from the rows, then transpose.
    return transpose(mat3x3<f32>(cam.r0.xyz, cam.r1.xyz, cam.r2.xyz));
}

// Rotation matrix of a unit quaternion (w, x, y, z).
fn quat_to_mat(q: vec4<f32>) -> mat3x3<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    // columns
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// Per-pixel blending weight of a projected Gaussian at offset d = mean2d - pixel.
// Returns (alpha, G, power); alpha = 0 when the Gaussian is skipped at this pixel.
fn splat_alpha(conic: vec3<f32>, opacity: f32, d: vec2<f32>, alpha_max: f32, alpha_min: f32) -> vec3<f32> {
    let power = -0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) - conic.y * d.x * d.y;
    if (power > 0.0) {
        return vec3<f32>(0.0, 0.0, power);
    }
    let g = exp(power);
    let a = min(alpha_max, opacity * g);
    if (a < alpha_min) {
        return vec3<f32>(0.0, g, power);
    }
    return vec3<f32>(a, g, power);
}

// Length of the unit-z ray through pixel (x, y): converts distance along the ray to z-depth.
fn ray_len(cam: Camera, px: vec2<f32>) -> f32 {
    let u = (px.x - cam.intr.z) / cam.intr.x;
    let v = (px.y - cam.intr.w) / cam.intr.y;
    return sqrt(u * u + v * v + 1.0);
}

// Everything the projection of one Gaussian needs, recomputed identically by the backward pass.
struct ProjFull {
    valid: bool,
    t: vec3<f32>,
    rot: mat3x3<f32>,   // rotation of the normalised quaternion (local -> world)
    qn: vec4<f32>,      // normalised quaternion
    qnorm: f32,
    s: vec3<f32>,       // scales
    j0: vec3<f32>,      // rows of the EWA Jacobian J (camera frame)
    j1: vec3<f32>,
    tm0: vec3<f32>,     // rows of T = J W (world frame)
    tm1: vec3<f32>,
    // M = T R S (2x3): column k is m_k = (u0[k], u1[k]), the screen image of local axis k (px).
    u0: vec3<f32>,
    u1: vec3<f32>,
    xc: vec3<f32>,      // xc[k] = m_{k+1} x m_{k+2} (2D cross, indices mod 3), px^2
    clamp_x: bool,
    clamp_y: bool,
    cov: vec3<f32>,     // 2D covariance a, b, c, dilated (Sigma2 + d I)
    det: f32,           // |xc|^2 + d (a + c) + d^2: det(Sigma2 + d I) (Cauchy-Binet)
    conic: vec3<f32>,
    hfac: f32,
    sig: f32,
    opacity: f32,
    mean2d: vec2<f32>,
    radius: f32,
    color: vec3<f32>,
    dist: f32,
    rho: vec2<f32>,
    // RaDe-GS intermediates
    dvec: vec3<f32>,    // s_min^2 / s^2 per axis
    rho_ok: bool,
    mc: mat3x3<f32>,    // camera-frame inverse covariance, scaled by s_min^2
    m: vec3<f32>,       // mc * rhat
    rhat: vec3<f32>,
    dn: f32,
    pu: f32,
    pv: f32,
};

fn project_full(cam: Camera, g: GaussIn) -> ProjFull {
    var o: ProjFull;
    o.valid = false;
    if (!(finite4(g.mean_op) && finite4(g.quat) && finite3(g.log_scale.xyz) && finite3(g.color.xyz))) {
        return o;
    }
    let w = cam_rot(cam);
    let t = w * g.mean_op.xyz + cam.t.xyz;
    o.t = t;
    if (!(t.z > cam.opts.x) || !finite3(t)) {
        return o;
    }
    let qn2 = dot(g.quat, g.quat);
    if (!(qn2 > 1e-24) || !is_finite_f(qn2)) {
        return o;
    }
    o.qnorm = sqrt(qn2);
    o.qn = g.quat / o.qnorm;
    o.rot = quat_to_mat(o.qn);
    o.s = exp(g.log_scale.xyz);
    if (!finite3(o.s)) {
        return o;
    }

    let fx = cam.intr.x;
    let fy = cam.intr.y;
    let inv_z = 1.0 / t.z;
    let ux = t.x * inv_z;
    let uy = t.y * inv_z;
    let cux = clamp(ux, -cam.lim.x, cam.lim.x);
    let cuy = clamp(uy, -cam.lim.y, cam.lim.y);
    o.clamp_x = cux != ux;
    o.clamp_y = cuy != uy;
    o.j0 = vec3<f32>(fx * inv_z, 0.0, -fx * cux * inv_z);
    o.j1 = vec3<f32>(0.0, fy * inv_z, -fy * cuy * inv_z);
    // Rows of T = J W, then of T R (local frame), and M = T R S by columns. The 2D covariance
    // M M^T from the columns, its determinant by Cauchy-Binet (a sum of squares: exact to a few
    // ulps however elongated the Gaussian; `ac - b^2` cancels by the eigenvalue ratio). Same
    // form as `cpu::forward::cov2`.
    o.tm0 = o.j0 * w;
    o.tm1 = o.j1 * w;
    let tl0 = o.tm0 * o.rot;
    let tl1 = o.tm1 * o.rot;
    o.u0 = o.s * tl0;
    o.u1 = o.s * tl1;
    let n = cross(tl0, tl1);
    o.xc = vec3<f32>(o.s.y * o.s.z * n.x, o.s.z * o.s.x * n.y, o.s.x * o.s.y * n.z);
    // Low-pass dilation d = cam.lim.z (RenderOptions::dilation_px2): Sigma2 + d I, its
    // determinant |xc|^2 + d (a + c) + d^2 (same order as `Cov2::dilated`).
    let dil = cam.lim.z;
    let ca = dot(o.u0, o.u0);
    let cc = dot(o.u1, o.u1);
    o.cov = vec3<f32>(ca + dil, dot(o.u0, o.u1), cc + dil);
    let raw_det = dot(o.xc, o.xc);
    o.det = raw_det + dil * (ca + cc) + dil * dil;
    if (!(raw_det > DET_MIN) || !(o.det > DET_MIN) || !finite3(o.cov) || !is_finite_f(o.det)) {
        return o;
    }
    let inv_det = 1.0 / o.det;
    o.conic = vec3<f32>(o.cov.z * inv_det, -o.cov.y * inv_det, o.cov.x * inv_det);
    o.hfac = sqrt(o.det / (o.det + DET_MIN) + DET_MIN);
    o.sig = sigmoid(g.mean_op.w);
    o.opacity = o.sig * o.hfac;
    if (!(o.opacity >= cam.opts.z)) {
        return o;
    }
    // Radius beyond which alpha < alpha_min along the major axis (tighter and safer than the
    // reference's 3 sigma: no pixel with alpha >= 1/255 is dropped; same as the CPU kernel).
    let mid = 0.5 * (o.cov.x + o.cov.z);
    let lam = mid + sqrt(max(0.1, mid * mid - o.det));
    o.radius = ceil(sqrt(2.0 * log(o.opacity / cam.opts.z) * lam));
    o.mean2d = vec2<f32>(fx * ux + cam.intr.z, fy * uy + cam.intr.w);
    if (!finite3(o.conic) || !is_finite_f(o.radius) || !is_finite_f(o.mean2d.x) || !is_finite_f(o.mean2d.y)) {
        return o;
    }
    o.color = max(g.color.xyz, vec3<f32>(0.0));

    // RaDe-GS ray-plane parameters (spec 10.5), using the homogeneous form
    // P = (A . m) / (m . rhat), equal to the normalised-normal form.
    o.dist = length(t);
    o.rhat = vec3<f32>(ux, uy, 1.0);
    // Sigma^-1 up to a positive factor: R diag(s_min^2 / s^2) R^T. No eigen-solver and no flat
    // threshold: for a flat Gaussian the weight of its flat axis dominates by construction.
    // (Same form as the CPU reference; rho is invariant to the common factor.)
    let lmin = min(g.log_scale.x, min(g.log_scale.y, g.log_scale.z));
    let dvec = exp(2.0 * (vec3<f32>(lmin) - g.log_scale.xyz));
    o.dvec = dvec;
    let rc = w * o.rot;
    let rcd = rc * mat3x3<f32>(vec3<f32>(dvec.x, 0.0, 0.0), vec3<f32>(0.0, dvec.y, 0.0), vec3<f32>(0.0, 0.0, dvec.z));
    o.mc = rcd * transpose(rc);
    o.m = o.mc * o.rhat;
    let mlen = length(o.m);
    let mr = dot(o.m, o.rhat);
    o.dn = mr;
    let a = ux;
    let b = uy;
    let q = 1.0 + a * a + b * b;
    o.pu = ((1.0 + b * b) * o.m.x - a * b * o.m.y - a * o.m.z) / o.dn;
    o.pv = (-a * b * o.m.x + (1.0 + a * a) * o.m.y - b * o.m.z) / o.dn;
    o.rho = vec2<f32>(o.pu * o.dist / (q * fx), o.pv * o.dist / (q * fy));
    // Degenerate (edge-on) plane or non-finite: centre distance everywhere.
    o.rho_ok = mr > 1e-7 * mlen * sqrt(q) && is_finite_f(o.rho.x) && is_finite_f(o.rho.y);
    if (!o.rho_ok) {
        o.rho = vec2<f32>(0.0);
    }
    o.valid = true;
    return o;
}

// Tile rectangle [min.xy, max.xy) touched by a projected Gaussian.
fn tile_rect(cam: Camera, mean2d: vec2<f32>, radius: f32) -> vec4<u32> {
    let gx = f32(cam.size.z);
    let gy = f32(cam.size.w);
    let tf = f32(TILE);
    let x0 = clamp(floor((mean2d.x - radius) / tf), 0.0, gx);
    let y0 = clamp(floor((mean2d.y - radius) / tf), 0.0, gy);
    let x1 = clamp(floor((mean2d.x + radius) / tf) + 1.0, 0.0, gx);
    let y1 = clamp(floor((mean2d.y + radius) / tf) + 1.0, 0.0, gy);
    return vec4<u32>(u32(x0), u32(y0), u32(x1), u32(y1));
}
