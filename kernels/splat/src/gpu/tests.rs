//! Tests of the WGSL rasterizer on whatever adapter wgpu finds (lavapipe in CI), against an
//! independent per-pixel brute-force renderer in f64 written for these tests.
//!
//! If no adapter exists the tests fail with a clear message, unless `HISLAM_SKIP_GPU=1`.

#![allow(clippy::needless_range_loop)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Context, GaussianGrads, OutputGrads};
use crate::types::{Gaussians, RenderCamera, RenderOptions, RenderOutput};

fn context() -> Option<Context> {
    match Context::new() {
        Ok(c) => Some(c),
        Err(e) => {
            if std::env::var("HISLAM_SKIP_GPU").is_ok_and(|v| v == "1") {
                eprintln!("skipping GPU test (HISLAM_SKIP_GPU=1): {e}");
                None
            } else {
                panic!(
                    "no wgpu adapter for the WGSL splatting tests: {e}. Install lavapipe \
                     (apt-get install mesa-vulkan-drivers libvulkan1) or set HISLAM_SKIP_GPU=1"
                );
            }
        }
    }
}

fn camera(w: u32, h: u32) -> RenderCamera {
    // A slightly rotated camera so that W is not the identity.
    let (a, b) = (0.05f64, -0.03f64);
    let (ca, sa, cb, sb) = (a.cos(), a.sin(), b.cos(), b.sin());
    // R = Rx(a) * Ry(b)
    let r = [
        [cb, 0.0, sb],
        [sa * sb, ca, -sa * cb],
        [-ca * sb, sa, ca * cb],
    ];
    let r32 = r.map(|row| row.map(|v| v as f32));
    RenderCamera {
        width: w,
        height: h,
        fx: 0.9 * w as f32,
        fy: 0.9 * w as f32,
        cx: 0.5 * w as f32 - 0.3,
        cy: 0.5 * h as f32 + 0.2,
        rot_cw: r32,
        t_cw: [0.02, -0.01, 0.05],
    }
}

/// Random Gaussians in front of the camera; `flat` of them have one tiny axis.
fn scene(seed: u64, n: usize, flat: usize, scale: f32) -> Gaussians {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians::default();
    for i in 0..n {
        let z = rng.random_range(1.5f32..4.0);
        g.means.push([
            rng.random_range(-0.6f32..0.6) * z,
            rng.random_range(-0.45f32..0.45) * z,
            z,
        ]);
        let q: [f32; 4] = [
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
        ];
        g.rotations.push(q);
        let mut s = [
            (scale * rng.random_range(0.5f32..2.0)).ln(),
            (scale * rng.random_range(0.5f32..2.0)).ln(),
            (scale * rng.random_range(0.5f32..2.0)).ln(),
        ];
        if i < flat {
            s[i % 3] = -10.5;
        }
        g.log_scales.push(s);
        g.opacity_logits.push(rng.random_range(-1.5f32..0.8));
        g.colors.push([
            rng.random_range(0.0f32..1.0),
            rng.random_range(0.0f32..1.0),
            rng.random_range(-0.1f32..1.0),
        ]);
        g.anchors.push(0);
    }
    g
}

// ---------------------------------------------------------------------------------------------
// Brute-force f64 reference: per pixel, every Gaussian whose tile rectangle covers the pixel's
// tile, sorted by (camera z, index), blended with the spec's constants.

#[derive(Clone, Copy)]
struct P64 {
    mean2d: [f64; 2],
    z: f64,
    opacity: f64,
    conic: [f64; 3],
    dist: f64,
    rho: [f64; 2],
    color: [f64; 3],
    rect: [i64; 4],
}

type M3 = [[f64; 3]; 3];

fn mm(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            for k in 0..3 {
                c[i][j] += a[i][k] * b[k][j];
            }
        }
    }
    c
}

fn tr(a: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = a[j][i];
        }
    }
    c
}

fn mv(a: &M3, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2])
}

/// Gaussian parameters as f64: mean 3, quat 4, log-scale 3, logit 1, colour 3 = 14.
fn params(g: &Gaussians, i: usize) -> [f64; 14] {
    let mut p = [0.0; 14];
    for k in 0..3 {
        p[k] = f64::from(g.means[i][k]);
        p[7 + k] = f64::from(g.log_scales[i][k]);
        p[11 + k] = f64::from(g.colors[i][k]);
    }
    for k in 0..4 {
        p[3 + k] = f64::from(g.rotations[i][k]);
    }
    p[10] = f64::from(g.opacity_logits[i]);
    p
}

/// World-to-camera pose in f64 (rotation, translation).
type Pose64 = (M3, [f64; 3]);

fn pose64(cam: &RenderCamera) -> Pose64 {
    (
        cam.rot_cw.map(|r| r.map(f64::from)),
        cam.t_cw.map(f64::from),
    )
}

fn project64(cam: &RenderCamera, pose: &Pose64, p: &[f64; 14]) -> Option<P64> {
    let w: M3 = pose.0;
    let tc = pose.1;
    let (fx, fy, cx, cy) = (
        f64::from(cam.fx),
        f64::from(cam.fy),
        f64::from(cam.cx),
        f64::from(cam.cy),
    );
    let m = mv(&w, [p[0], p[1], p[2]]);
    let t = [m[0] + tc[0], m[1] + tc[1], m[2] + tc[2]];
    if t[2] <= 0.2 {
        return None;
    }
    let qn = (p[3] * p[3] + p[4] * p[4] + p[5] * p[5] + p[6] * p[6]).sqrt();
    let (qw, qx, qy, qz) = (p[3] / qn, p[4] / qn, p[5] / qn, p[6] / qn);
    let r: M3 = [
        [
            1.0 - 2.0 * (qy * qy + qz * qz),
            2.0 * (qx * qy - qw * qz),
            2.0 * (qx * qz + qw * qy),
        ],
        [
            2.0 * (qx * qy + qw * qz),
            1.0 - 2.0 * (qx * qx + qz * qz),
            2.0 * (qy * qz - qw * qx),
        ],
        [
            2.0 * (qx * qz - qw * qy),
            2.0 * (qy * qz + qw * qx),
            1.0 - 2.0 * (qx * qx + qy * qy),
        ],
    ];
    let s = [p[7].exp(), p[8].exp(), p[9].exp()];
    let mut rs = r;
    for row in rs.iter_mut() {
        for k in 0..3 {
            row[k] *= s[k];
        }
    }
    let sigma = mm(&rs, &tr(&rs));
    let limx = 1.3 * 0.5 * f64::from(cam.width) / fx;
    let limy = 1.3 * 0.5 * f64::from(cam.height) / fy;
    let ux = t[0] / t[2];
    let uy = t[1] / t[2];
    let cux = ux.clamp(-limx, limx);
    let cuy = uy.clamp(-limy, limy);
    let j: M3 = [
        [fx / t[2], 0.0, -fx * cux / t[2]],
        [0.0, fy / t[2], -fy * cuy / t[2]],
        [0.0, 0.0, 0.0],
    ];
    let jw = mm(&j, &w);
    let cov = mm(&mm(&jw, &sigma), &tr(&jw));
    let (a, b, c) = (cov[0][0], cov[0][1], cov[1][1]);
    if a * c - b * b <= 1e-6 {
        return None;
    }
    // The default low-pass dilation (INRIA's 0.3 px²), after the degenerate cull.
    let dil = f64::from(RenderOptions::default().dilation_px2);
    let (a, c) = (a + dil, c + dil);
    let det = a * c - b * b;
    let conic = [c / det, -b / det, a / det];
    let h = (det / (det + 1e-6) + 1e-6).sqrt();
    let opacity = h / (1.0 + (-p[10]).exp());
    if opacity < 1.0 / 255.0 {
        return None;
    }
    let mid = 0.5 * (a + c);
    let lam = mid + (mid * mid - det).max(0.1).sqrt();
    // Radius where alpha falls below 1/255 along the major axis.
    let radius = (2.0 * (opacity * 255.0).ln() * lam).sqrt().ceil();
    let mean2d = [fx * ux + cx, fy * uy + cy];
    let gx = f64::from(cam.width.div_ceil(16));
    let gy = f64::from(cam.height.div_ceil(16));
    let rect = [
        ((mean2d[0] - radius) / 16.0).floor().clamp(0.0, gx) as i64,
        ((mean2d[1] - radius) / 16.0).floor().clamp(0.0, gy) as i64,
        (((mean2d[0] + radius) / 16.0).floor() + 1.0).clamp(0.0, gx) as i64,
        (((mean2d[1] + radius) / 16.0).floor() + 1.0).clamp(0.0, gy) as i64,
    ];
    // RaDe-GS: n = normalize(Sigma_c^-1 rhat), with Sigma^-1 scaled by s_min^2 (a flat
    // Gaussian's normal is its flat axis).
    let smin = s[0].min(s[1]).min(s[2]);
    let dv = [0, 1, 2].map(|k| (smin / s[k]).powi(2));
    let rc = mm(&w, &r);
    let mut rcd = rc;
    for row in rcd.iter_mut() {
        for k in 0..3 {
            row[k] *= dv[k];
        }
    }
    let mc = mm(&rcd, &tr(&rc));
    let rhat = [ux, uy, 1.0];
    let nm = mv(&mc, rhat);
    let nl = (nm[0] * nm[0] + nm[1] * nm[1] + nm[2] * nm[2]).sqrt();
    let n = nm.map(|v| v / nl);
    let nr = n[0] * ux + n[1] * uy + n[2];
    let pu = ((1.0 + uy * uy) * n[0] - ux * uy * n[1] - ux * n[2]) / nr;
    let pv = (-ux * uy * n[0] + (1.0 + ux * ux) * n[1] - uy * n[2]) / nr;
    let dist = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
    let q = 1.0 + ux * ux + uy * uy;
    let mut rho = [pu * dist / (q * fx), pv * dist / (q * fy)];
    if !rho[0].is_finite() || !rho[1].is_finite() || nr <= 1e-7 * q.sqrt() {
        rho = [0.0, 0.0];
    }
    Some(P64 {
        mean2d,
        z: t[2],
        opacity,
        conic,
        dist,
        rho,
        color: [p[11].max(0.0), p[12].max(0.0), p[13].max(0.0)],
        rect,
    })
}

/// Per pixel, the blended Gaussians in order with their alpha-clamp state.
type Masks = Vec<Vec<(usize, bool)>>;

struct Ref {
    color: Vec<f64>,
    depth: Vec<f64>,
    alpha: Vec<f64>,
}

/// Brute-force render. With `frozen`, each pixel blends exactly the listed Gaussians with the
/// listed clamp decisions (the branch of the piecewise-smooth function at the unperturbed
/// parameters), which makes central differences valid across the hard cut-offs.
fn render64(cam: &RenderCamera, ps: &[[f64; 14]], frozen: Option<&Masks>) -> (Ref, Masks) {
    render64_pose(cam, &pose64(cam), ps, frozen)
}

fn render64_pose(
    cam: &RenderCamera,
    pose: &Pose64,
    ps: &[[f64; 14]],
    frozen: Option<&Masks>,
) -> (Ref, Masks) {
    let proj: Vec<Option<P64>> = ps.iter().map(|p| project64(cam, pose, p)).collect();
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (fx, fy, cx, cy) = (
        f64::from(cam.fx),
        f64::from(cam.fy),
        f64::from(cam.cx),
        f64::from(cam.cy),
    );
    let mut out = Ref {
        color: vec![0.0; 3 * w * h],
        depth: vec![0.0; w * h],
        alpha: vec![0.0; w * h],
    };
    let mut masks: Masks = vec![Vec::new(); w * h];
    for y in 0..h {
        for x in 0..w {
            let pix = y * w + x;
            let (tx, ty) = ((x / 16) as i64, (y / 16) as i64);
            let order: Vec<(usize, Option<bool>)> = match frozen {
                Some(m) => m[pix].iter().map(|&(g, c)| (g, Some(c))).collect(),
                None => {
                    let mut v: Vec<usize> = (0..ps.len())
                        .filter(|&g| {
                            proj[g].is_some_and(|p| {
                                tx >= p.rect[0]
                                    && tx < p.rect[2]
                                    && ty >= p.rect[1]
                                    && ty < p.rect[3]
                            })
                        })
                        .collect();
                    v.sort_by(|&a, &b| {
                        let (za, zb) = (proj[a].map_or(0.0, |p| p.z), proj[b].map_or(0.0, |p| p.z));
                        (za as f32).total_cmp(&(zb as f32)).then(a.cmp(&b))
                    });
                    v.into_iter().map(|g| (g, None)).collect()
                }
            };
            let (mut t, mut a, mut dacc) = (1.0f64, 0.0f64, 0.0f64);
            let mut c = [0.0f64; 3];
            for (g, clamp) in order {
                let Some(p) = proj[g] else { continue };
                let d = [p.mean2d[0] - x as f64, p.mean2d[1] - y as f64];
                let power = -0.5 * (p.conic[0] * d[0] * d[0] + p.conic[2] * d[1] * d[1])
                    - p.conic[1] * d[0] * d[1];
                let raw = p.opacity * power.exp();
                let alpha = match clamp {
                    Some(true) => 0.99,
                    Some(false) => raw,
                    None => {
                        if power > 0.0 {
                            continue;
                        }
                        let al = raw.min(0.99);
                        if al < 1.0 / 255.0 {
                            continue;
                        }
                        if t * (1.0 - al) < 1e-4 {
                            break;
                        }
                        al
                    }
                };
                let wgt = alpha * t;
                for k in 0..3 {
                    c[k] += p.color[k] * wgt;
                }
                a += wgt;
                dacc += (p.dist + p.rho[0] * d[0] + p.rho[1] * d[1]) * wgt;
                t *= 1.0 - alpha;
                masks[pix].push((g, raw >= 0.99));
            }
            for k in 0..3 {
                out.color[3 * pix + k] = c[k];
            }
            out.alpha[pix] = a;
            if a > 0.0 {
                let l =
                    (((x as f64 - cx) / fx).powi(2) + ((y as f64 - cy) / fy).powi(2) + 1.0).sqrt();
                out.depth[pix] = dacc / (l * a);
            }
        }
    }
    (out, masks)
}

fn max_abs_diff(a: &[f32], b: &[f64]) -> (f64, usize) {
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(i, (x, y))| ((f64::from(*x) - y).abs(), i))
        .fold((0.0, 0), |m, v| if v.0 > m.0 { v } else { m })
}

fn all_params(g: &Gaussians) -> Vec<[f64; 14]> {
    (0..g.len()).map(|i| params(g, i)).collect()
}

#[test]
fn forward_matches_brute_force() {
    let Some(ctx) = context() else { return };
    let cam = camera(64, 48);
    // Second scene: opaque layers, so the transmittance cut-off and the 0.99 clamp matter.
    let mut dense = scene(8, 300, 0, 0.12);
    for l in dense.opacity_logits.iter_mut() {
        *l += 4.0;
    }
    forward_case(&ctx, &cam, &dense);
    let g = scene(7, 300, 30, 0.1);
    forward_case(&ctx, &cam, &g);
}

fn forward_case(ctx: &Context, cam: &RenderCamera, g: &Gaussians) {
    let cam = *cam;
    let fwd = ctx
        .render(g, &cam, &RenderOptions::default())
        .expect("render");
    let (r, _) = render64(&cam, &all_params(g), None);
    let out = &fwd.output;
    assert!(
        fwd.n_intersections > 300,
        "scene too sparse: {}",
        fwd.n_intersections
    );
    let (dc, ic) = max_abs_diff(&out.color, &r.color);
    let (da, ia) = max_abs_diff(&out.alpha, &r.alpha);
    let (dd, id) = max_abs_diff(&out.depth, &r.depth);
    eprintln!(
        "adapter {}: max |d colour| {dc:.2e} at {ic}, |d alpha| {da:.2e} at {ia}, |d depth| {dd:.2e} at {id}",
        ctx.adapter_name()
    );
    assert!(dc < 2e-4, "colour differs by {dc} at {ic}");
    assert!(da < 2e-4, "alpha differs by {da} at {ia}");
    assert!(dd < 5e-4, "depth differs by {dd} at {id}");
    let covered = r.alpha.iter().filter(|&&a| a > 0.5).count();
    let deep = fwd.output.alpha.iter().filter(|&&a| a > 0.999).count();
    eprintln!("{covered} pixels with alpha > 0.5, {deep} with alpha > 0.999");
    assert!(
        covered > 64 * 48 / 2,
        "too little coverage to be a test: {covered}"
    );
}

#[test]
fn rade_depth_follows_a_tilted_plane() {
    let Some(ctx) = context() else { return };
    // One flat, opaque disc on the plane z = 2 + 0.4 x (camera = world frame). RaDe-GS linearises
    // the ray distance at the Gaussian's centre ray, so near that ray the error is second order
    // in the ray offset (u, v), while the biased z-depth of the centre is first order.
    let mut cam = camera(64, 48);
    cam.fx = 300.0;
    cam.fy = 300.0;
    cam.rot_cw = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    cam.t_cw = [0.0; 3];
    let slope = 0.4f64;
    // Plane normal along (-slope, 0, 1): rotate the local z axis about y by -atan(slope).
    let ang = -(slope.atan());
    let q = [(ang / 2.0).cos() as f32, 0.0, (ang / 2.0).sin() as f32, 0.0];
    let cx = f64::from(cam.cx);
    let cy = f64::from(cam.cy);
    let g = Gaussians {
        means: vec![[0.0, 0.0, 2.0]],
        rotations: vec![q],
        log_scales: vec![[0.5f32.ln(), 0.5f32.ln(), -11.0]],
        opacity_logits: vec![8.0],
        colors: vec![[1.0, 1.0, 1.0]],
        anchors: vec![0],
    };
    let out = ctx
        .render(&g, &cam, &RenderOptions::default())
        .expect("render")
        .output;
    let (mut worst, mut worst_biased, mut n) = (0.0f64, 0.0f64, 0);
    for y in 0..48 {
        for x in 0..64 {
            let i = y * 64 + x;
            let u = (x as f64 - cx) / 300.0;
            let v = (y as f64 - cy) / 300.0;
            if out.alpha[i] < 0.5 || u.abs() > 0.05 || v.abs() > 0.05 {
                continue;
            }
            // The ray (u, v, 1) meets z = 2 + slope * x at z = 2 / (1 - slope * u).
            let z = 2.0 / (1.0 - slope * u);
            worst = worst.max((f64::from(out.depth[i]) - z).abs() / z);
            worst_biased = worst_biased.max((2.0 - z).abs() / z);
            n += 1;
        }
    }
    eprintln!(
        "plane: {n} px, worst relative depth error {worst:.2e} (biased z-depth: {worst_biased:.2e})"
    );
    assert!(n > 600, "disc covers too few pixels: {n}");
    // Second-order bound: (slope^2 + 1/2) u^2 + v^2 / 2 <= 3.2e-3 for |u|, |v| <= 0.05.
    assert!(
        worst < 3.5e-3,
        "RaDe-GS depth off the plane by {worst} (relative)"
    );
    assert!(
        worst_biased > 4.0 * worst,
        "biased {worst_biased} vs RaDe-GS {worst}"
    );
}

/// Exp(xi) * T for xi = (tau, phi) with only a translation or only a rotation part (enough for
/// central differences along one axis): rotation by Rodrigues, translation added.
fn exp_left(xi: &[f64; 6], pose: &Pose64) -> Pose64 {
    let (tau, phi) = ([xi[0], xi[1], xi[2]], [xi[3], xi[4], xi[5]]);
    let th = (phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]).sqrt();
    let mut r: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    if th > 0.0 {
        let k = phi.map(|v| v / th);
        let kx: M3 = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
        let kx2 = mm(&kx, &kx);
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] += th.sin() * kx[i][j] + (1.0 - th.cos()) * kx2[i][j];
            }
        }
    }
    let rot = mm(&r, &pose.0);
    let t = mv(&r, pose.1);
    (rot, [t[0] + tau[0], t[1] + tau[1], t[2] + tau[2]])
}

fn loss_weights(seed: u64, w: u32, h: u32) -> OutputGrads {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let p = (w * h) as usize;
    OutputGrads {
        color: (0..3 * p).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
        depth: (0..p).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
        alpha: (0..p).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
        normal: Vec::new(),
    }
}

fn loss64(r: &Ref, wt: &OutputGrads) -> f64 {
    let mut l = 0.0;
    for (a, b) in r.color.iter().zip(&wt.color) {
        l += a * f64::from(*b);
    }
    for (a, b) in r.depth.iter().zip(&wt.depth) {
        l += a * f64::from(*b);
    }
    for (a, b) in r.alpha.iter().zip(&wt.alpha) {
        l += a * f64::from(*b);
    }
    l
}

fn grad_of(g: &GaussianGrads, i: usize, k: usize) -> f64 {
    f64::from(match k {
        0..=2 => g.means[i][k],
        3..=6 => g.rotations[i][k - 3],
        7..=9 => g.log_scales[i][k - 7],
        10 => g.opacity_logits[i],
        _ => g.colors[i][k - 11],
    })
}

#[test]
fn backward_matches_frozen_branch_central_differences() {
    let Some(ctx) = context() else { return };
    let cam = camera(48, 32);
    backward_case(&ctx, &cam, &scene(11, 24, 4, 0.08));
    // Opaque layers: the 0.99 clamp and the transmittance stop are on many pixels.
    let mut dense = scene(12, 24, 2, 0.12);
    for l in dense.opacity_logits.iter_mut() {
        *l += 4.0;
    }
    backward_case(&ctx, &cam, &dense);
}

fn backward_case(ctx: &Context, cam: &RenderCamera, g: &Gaussians) {
    let cam = *cam;
    let wt = loss_weights(3, cam.width, cam.height);
    let fwd = ctx
        .render(g, &cam, &RenderOptions::default())
        .expect("render");
    let grads = ctx.backward(&fwd, &wt).expect("backward");
    let ps = all_params(g);
    let (_, masks) = render64(&cam, &ps, None);
    let names = [
        "mx", "my", "mz", "qw", "qx", "qy", "qz", "lsx", "lsy", "lsz", "logit", "r", "g", "b",
    ];
    let mut worst = 0.0f64;
    let mut checked = 0;
    for i in 0..g.len() {
        for k in 0..14 {
            let eps = 1e-5;
            let mut pp = ps.clone();
            pp[i][k] += eps;
            let lp = loss64(&render64(&cam, &pp, Some(&masks)).0, &wt);
            pp[i][k] -= 2.0 * eps;
            let lm = loss64(&render64(&cam, &pp, Some(&masks)).0, &wt);
            let fd = (lp - lm) / (2.0 * eps);
            let an = grad_of(&grads, i, k);
            let err = (an - fd).abs() / (1.0 + fd.abs());
            if fd != 0.0 || an != 0.0 {
                checked += 1;
            }
            assert!(
                err < 2e-3,
                "Gaussian {i} d/d{}: WGSL {an:.6e}, central differences {fd:.6e}",
                names[k]
            );
            worst = worst.max(err);
        }
    }
    eprintln!("backward: {checked} non-zero gradients checked, worst relative error {worst:.2e}");
    // Pose: T_cw <- Exp(xi) T_cw, xi = (tau, phi).
    let base = pose64(&cam);
    let mut worst_pose = 0.0f64;
    for k in 0..6 {
        let eps = 1e-6;
        let mut l = [0.0; 2];
        for (s, sign) in [1.0f64, -1.0].iter().enumerate() {
            let mut xi = [0.0f64; 6];
            xi[k] = sign * eps;
            let pose = exp_left(&xi, &base);
            l[s] = loss64(&render64_pose(&cam, &pose, &ps, Some(&masks)).0, &wt);
        }
        let fd = (l[0] - l[1]) / (2.0 * eps);
        let an = f64::from(grads.pose[k]);
        let err = (an - fd).abs() / (1.0 + fd.abs());
        eprintln!("pose d/dxi{k}: WGSL {an:.6e}, central differences {fd:.6e}");
        assert!(
            err < 2e-3,
            "pose d/dxi{k}: WGSL {an:.6e}, central differences {fd:.6e}"
        );
        worst_pose = worst_pose.max(err);
    }
    eprintln!("pose: worst relative error {worst_pose:.2e}");
    assert!(checked > 200, "too few non-zero gradients: {checked}");
}

#[test]
fn two_runs_are_bit_identical() {
    let Some(ctx) = context() else { return };
    let cam = camera(64, 48);
    let g = scene(5, 400, 20, 0.06);
    let wt = loss_weights(9, cam.width, cam.height);
    let run = || -> (RenderOutput, GaussianGrads) {
        let f = ctx
            .render(&g, &cam, &RenderOptions::default())
            .expect("render");
        let gr = ctx.backward(&f, &wt).expect("backward");
        (f.output, gr)
    };
    let (o1, g1) = run();
    let (o2, g2) = run();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&o1.color), bits(&o2.color));
    assert_eq!(bits(&o1.depth), bits(&o2.depth));
    assert_eq!(bits(&o1.alpha), bits(&o2.alpha));
    assert_eq!(bits(&o1.normal), bits(&o2.normal));
    let flat = |g: &GaussianGrads| {
        let mut v: Vec<u32> = Vec::new();
        v.extend(g.means.iter().flatten().map(|x| x.to_bits()));
        v.extend(g.rotations.iter().flatten().map(|x| x.to_bits()));
        v.extend(g.log_scales.iter().flatten().map(|x| x.to_bits()));
        v.extend(g.opacity_logits.iter().map(|x| x.to_bits()));
        v.extend(g.colors.iter().flatten().map(|x| x.to_bits()));
        v.extend(g.pose.iter().map(|x| x.to_bits()));
        v
    };
    assert_eq!(flat(&g1), flat(&g2));
    assert!(
        g1.means.iter().flatten().any(|&x| x != 0.0),
        "gradients are all zero"
    );
}

#[test]
fn garbage_inputs_give_finite_outputs() {
    let Some(ctx) = context() else { return };
    let cam = camera(64, 48);
    let mut g = scene(13, 300, 10, 0.05);
    let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 0.0];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for i in (0..g.len()).step_by(3) {
        let v = bad[rng.random_range(0..bad.len())];
        match rng.random_range(0..5) {
            0 => g.means[i][rng.random_range(0..3)] = v,
            1 => g.rotations[i] = [v; 4],
            2 => g.log_scales[i][rng.random_range(0..3)] = v,
            3 => g.opacity_logits[i] = v,
            _ => g.colors[i][rng.random_range(0..3)] = v,
        }
    }
    let fwd = ctx
        .render(&g, &cam, &RenderOptions::default())
        .expect("render");
    let o = &fwd.output;
    for (name, v) in [
        ("colour", &o.color),
        ("depth", &o.depth),
        ("alpha", &o.alpha),
        ("normal", &o.normal),
    ] {
        assert!(v.iter().all(|x| x.is_finite()), "non-finite {name}");
    }
    let gr = ctx
        .backward(&fwd, &loss_weights(2, cam.width, cam.height))
        .expect("backward");
    assert!(
        gr.means.iter().flatten().all(|x| x.is_finite()),
        "non-finite mean gradient"
    );
    assert!(
        gr.rotations.iter().flatten().all(|x| x.is_finite()),
        "non-finite rotation gradient"
    );
    assert!(
        gr.log_scales.iter().flatten().all(|x| x.is_finite()),
        "non-finite scale gradient"
    );
    assert!(
        gr.opacity_logits.iter().all(|x| x.is_finite()),
        "non-finite opacity gradient"
    );
    assert!(
        gr.colors.iter().flatten().all(|x| x.is_finite()),
        "non-finite colour gradient"
    );
    // Inconsistent inputs are an error, not a panic.
    let mut short = g.clone();
    short.colors.pop();
    assert!(ctx.render(&short, &cam, &RenderOptions::default()).is_err());
    let bad = OutputGrads {
        depth: vec![0.0; 3],
        ..OutputGrads::default()
    };
    assert!(ctx.backward(&fwd, &bad).is_err());
}

#[test]
fn normals_of_a_fronto_parallel_wall_face_the_camera() {
    let Some(ctx) = context() else { return };
    let mut cam = camera(64, 48);
    cam.rot_cw = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    cam.t_cw = [0.0; 3];
    let g = Gaussians {
        means: vec![[0.0, 0.0, 2.0]],
        rotations: vec![[1.0, 0.0, 0.0, 0.0]],
        log_scales: vec![[1.0f32.ln(), 1.0f32.ln(), -11.0]],
        opacity_logits: vec![8.0],
        colors: vec![[1.0, 1.0, 1.0]],
        anchors: vec![0],
    };
    let out = ctx
        .render(&g, &cam, &RenderOptions::default())
        .expect("render")
        .output;
    let i = 24 * 64 + 32;
    let n = &out.normal[3 * i..3 * i + 3];
    assert!(
        (n[2] + 1.0).abs() < 1e-4 && n[0].abs() < 1e-2 && n[1].abs() < 1e-2,
        "normal {n:?}"
    );
    assert_eq!(
        &out.normal[0..3],
        &[0.0, 0.0, 0.0],
        "border normal must be zero"
    );
}

#[test]
fn empty_scene_renders_black() {
    let Some(ctx) = context() else { return };
    let cam = camera(40, 24);
    let fwd = ctx
        .render(&Gaussians::default(), &cam, &RenderOptions::default())
        .expect("render");
    assert_eq!(fwd.n_intersections, 0);
    assert!(fwd.output.color.iter().all(|&c| c == 0.0));
    assert!(fwd.output.alpha.iter().all(|&a| a == 0.0));
    let gr = ctx
        .backward(&fwd, &loss_weights(1, 40, 24))
        .expect("backward");
    assert!(gr.means.is_empty());
}

/// The radix sort's tile lists equal the CPU binning exactly (Gaussian order per tile: depth,
/// ties by index), on scenes with many equal depths (ties must keep emission order) and more
/// than 2^16 intersections (several blocks and all six digit passes).
#[test]
fn tile_lists_equal_cpu_binning() {
    let Some(ctx) = context() else { return };
    let cam = camera(200, 120);
    let opts = RenderOptions::default();
    for (seed, n) in [(21u64, 300usize), (22, 6000)] {
        let mut g = scene(seed, n, n / 10, 1.0);
        // Every third Gaussian at the depth of its predecessor: equal sort keys in shared tiles.
        for i in (1..n).step_by(3) {
            let z = g.means[i - 1][2];
            g.means[i][2] = z;
            g.means[i][0] = g.means[i - 1][0] + 0.01;
        }
        let fwd = ctx.render(&g, &cam, &opts).expect("render");
        let (list, ranges) = ctx.tile_lists(&fwd).expect("tile lists");
        let projected = crate::cpu::forward::project_all(&g, &cam, &opts, crate::cpu::Par::SERIAL);
        let (tx, ty) = crate::cpu::tile_grid(cam.width, cam.height);
        let (cpu_list, cpu_ranges) = crate::cpu::forward::bin_tiles(&projected, tx, ty);
        assert_eq!(list.len(), cpu_list.len(), "seed {seed}: intersections");
        assert_eq!(ranges, cpu_ranges, "seed {seed}: tile ranges");
        assert!(list == cpu_list, "seed {seed}: tile lists differ");
        if n > 1000 {
            assert!(list.len() > 1 << 16, "only {} intersections", list.len());
        }
    }
}
