//! The projection backward (`cpu::backward::project_backward`: screen-space gradient of one
//! Gaussian -> its parameters) on needles, discs and ordinary Gaussians, against an f64
//! evaluation: central finite differences (step 1e-7 in f64) of an independent f64 projection,
//! contracted with the same screen-space gradient the CPU rasterizer produced.
//!
//! For a needle (two scales e^-6 of the third) the 2D covariance has an eigenvalue ratio of
//! about e^12, so the f32 chain must not form quantities whose rounding is amplified by it; the
//! bound here (per Gaussian and parameter block, `max |f32 - f64| <= REL * max |f64| + ABS`)
//! fails for a kernel that forms `dL/dΣ₂ = -C G C` (C ~ 1e5 px⁻²) and multiplies it back.
#![allow(clippy::needless_range_loop)]

mod common;

use hislam_splat::cpu::backward::{EntryGrad, backward_tile, pixel_grads, project_backward};
use hislam_splat::cpu::{forward, tile_grid};
use hislam_splat::{Gaussians, OutputGrads, RenderCamera, RenderOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Relative bound per parameter block (see the module doc).
const REL: f64 = 2e-3;

type V = [f64; 3];

fn mv(m: &[[f64; 3]; 3], v: V) -> V {
    std::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}
fn mtv(m: &[[f64; 3]; 3], v: V) -> V {
    std::array::from_fn(|i| m[0][i] * v[0] + m[1][i] * v[1] + m[2][i] * v[2])
}
fn dot(a: V, b: V) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Parameters of one Gaussian in f64: mean (3), quaternion wxyz (4), log-scale (3), logit.
type Params = [f64; 11];

/// Screen-space quantities in the `EntryGrad` layout (colour left out: its gradient is a copy):
/// mean2d (2), conic (3), opacity, -, -, -, distance, rho (2). f64 twin of `cpu::project`.
fn screen(cam: &RenderCamera, opts: &RenderOptions, p: &Params) -> [f64; 12] {
    let w = cam.rot_cw.map(|r| r.map(f64::from));
    let (fx, fy) = (cam.fx as f64, cam.fy as f64);
    let t0 = mv(&w, [p[0], p[1], p[2]]);
    let t: V = std::array::from_fn(|k| t0[k] + cam.t_cw[k] as f64);
    let qn2 = p[3] * p[3] + p[4] * p[4] + p[5] * p[5] + p[6] * p[6];
    let n = qn2.sqrt();
    let [qw, qx, qy, qz] = [p[3] / n, p[4] / n, p[5] / n, p[6] / n];
    let r = [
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
    let ls = [p[7], p[8], p[9]];
    let s = ls.map(f64::exp);
    let mut sigma = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            sigma[i][j] = (0..3).map(|k| r[i][k] * s[k] * s[k] * r[j][k]).sum();
        }
    }
    let lim = [
        opts.fov_clamp as f64 * cam.width as f64 / (2.0 * fx),
        opts.fov_clamp as f64 * cam.height as f64 / (2.0 * fy),
    ];
    let iz = 1.0 / t[2];
    let ux = (t[0] * iz).clamp(-lim[0], lim[0]);
    let uy = (t[1] * iz).clamp(-lim[1], lim[1]);
    let j = [[fx * iz, 0.0, -fx * ux * iz], [0.0, fy * iz, -fy * uy * iz]];
    let tm = [mtv(&w, j[0]), mtv(&w, j[1])];
    let st = [mv(&sigma, tm[0]), mv(&sigma, tm[1])];
    let (ca, cb, cc) = (dot(tm[0], st[0]), dot(tm[0], st[1]), dot(tm[1], st[1]));
    // INRIA's low-pass dilation (RenderOptions::dilation_px2) on the diagonal.
    let dil = opts.dilation_px2 as f64;
    let (ca, cc) = (ca + dil, cc + dil);
    let det = ca * cc - cb * cb;
    let eps = 1e-6f64;
    let h = (det / (det + eps) + eps).sqrt();
    let sig = 1.0 / (1.0 + (-p[10]).exp());
    let mut y = [0.0; 12];
    y[0] = fx * t[0] / t[2] + cam.cx as f64;
    y[1] = fy * t[1] / t[2] + cam.cy as f64;
    y[2] = cc / det;
    y[3] = -cb / det;
    y[4] = ca / det;
    y[5] = sig * h;
    let dist = dot(t, t).sqrt();
    y[9] = dist;
    // RaDe-GS ray plane (the f32 kernel's form).
    let (a, b) = (t[0] / t[2], t[1] / t[2]);
    let rh = [a, b, 1.0];
    let v = mtv(&w, rh);
    let u = mtv(&r, v);
    let lmin = ls[0].min(ls[1]).min(ls[2]);
    let wd = ls.map(|l| (2.0 * (lmin - l)).exp());
    let ml = [wd[0] * u[0], wd[1] * u[1], wd[2] * u[2]];
    let m = mv(&w, mv(&r, ml));
    let den = dot(m, rh);
    let q = 1.0 + a * a + b * b;
    let nu = (1.0 + b * b) * m[0] - a * b * m[1] - a * m[2];
    let nv = -a * b * m[0] + (1.0 + a * a) * m[1] - b * m[2];
    y[10] = dist * nu / (q * fx * den);
    y[11] = dist * nv / (q * fy * den);
    y
}

/// Per Gaussian screen-space gradients of the CPU rasterizer (the sum `cpu::backward` forms).
fn entry_grads(
    g: &Gaussians,
    cam: &RenderCamera,
    opts: &RenderOptions,
    og: &OutputGrads,
) -> (Vec<EntryGrad>, Vec<bool>) {
    let (_, state) = forward(g, cam, opts).expect("forward");
    let pg = pixel_grads(cam, &state, og);
    let (tx, ty) = tile_grid(cam.width, cam.height);
    let mut entries = vec![[0.0f32; 12]; state.list.len()];
    for tile in 0..tx * ty {
        let [s, e] = state.tile_ranges[tile as usize];
        backward_tile(
            &state,
            cam,
            opts,
            &pg,
            tile,
            &mut entries[s as usize..e as usize],
        );
    }
    let mut per_g = vec![[0.0f32; 12]; g.len()];
    for (e, &gi) in entries.iter().zip(&state.list) {
        for k in 0..12 {
            per_g[gi as usize][k] += e[k];
        }
    }
    let vis = state.projected.iter().map(|p| p.visible()).collect();
    (per_g, vis)
}

/// Worst `max |f32 - f64| / max |f64|` over the parameter blocks of the Gaussians with
/// `i % 5 == class` (`None`: all), and where it occurred.
/// Both without the low-pass dilation (the hard case: the needle's own 2D covariance) and with
/// INRIA's 0.3 px² (the default).
fn worst_error(g: &Gaussians, cam: &RenderCamera, class: Option<usize>) -> (f64, String) {
    [0.0f32, 0.3]
        .map(|dil| {
            let opts = RenderOptions {
                dilation_px2: dil,
                ..RenderOptions::default()
            };
            let (e, at) = worst_error_with(g, cam, class, &opts);
            (e, format!("{at} (dilation {dil} px²)"))
        })
        .into_iter()
        .fold((0.0, String::new()), |a, b| if b.0 > a.0 { b } else { a })
}

fn worst_error_with(
    g: &Gaussians,
    cam: &RenderCamera,
    class: Option<usize>,
    opts: &RenderOptions,
) -> (f64, String) {
    let opts = *opts;
    let n = (cam.width * cam.height) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut r = |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
    let og = OutputGrads {
        color: r(3 * n),
        depth: r(n),
        alpha: r(n),
        normal: Vec::new(),
    };
    let (per_g, vis) = entry_grads(g, cam, &opts, &og);
    let mut worst = (0.0f64, String::from("none"));
    let mut checked = 0;
    for i in 0..g.len() {
        if !vis[i] || class.is_some_and(|c| i % 5 != c) || per_g[i].iter().all(|v| *v == 0.0) {
            continue;
        }
        checked += 1;
        let eg = per_g[i];
        let pg = project_backward(g, i, cam, &opts, &eg);
        let mut p: Params = [0.0; 11];
        for k in 0..3 {
            p[k] = g.means[i][k] as f64;
            p[7 + k] = g.log_scales[i][k] as f64;
        }
        for k in 0..4 {
            p[3 + k] = g.rotations[i][k] as f64;
        }
        p[10] = g.opacity_logits[i] as f64;
        let mut truth = [0.0f64; 11];
        for k in 0..11 {
            let h = 1e-7 * p[k].abs().max(1.0);
            let (mut pp, mut pm) = (p, p);
            pp[k] += h;
            pm[k] -= h;
            let (yp, ym) = (screen(cam, &opts, &pp), screen(cam, &opts, &pm));
            truth[k] = (0..12)
                .map(|c| eg[c] as f64 * (yp[c] - ym[c]) / (2.0 * h))
                .sum();
        }
        let got: [f64; 11] = std::array::from_fn(|k| match k {
            0..3 => pg.mean[k] as f64,
            3..7 => pg.rotation[k - 3] as f64,
            7..10 => pg.log_scale[k - 7] as f64,
            _ => pg.opacity_logit as f64,
        });
        for (name, lo, hi) in [
            ("mean", 0, 3),
            ("rotation", 3, 7),
            ("log_scale", 7, 10),
            ("logit", 10, 11),
        ] {
            let scale = truth[lo..hi].iter().fold(0.0f64, |a, v| a.max(v.abs()));
            let err = (lo..hi).fold(0.0f64, |a, k| a.max((got[k] - truth[k]).abs()));
            let rel = err / (scale + 1e-9);
            if rel > worst.0 {
                worst = (
                    rel,
                    format!(
                        "Gaussian {i} {name}: f32 {:?} f64 {:?}",
                        &got[lo..hi],
                        &truth[lo..hi]
                    ),
                );
            }
        }
    }
    assert!(checked > 0, "no Gaussian checked");
    worst
}

fn check(name: &str, class: Option<usize>, needles: bool) {
    let cam = common::camera(64, 48);
    let g = common::degenerate_scene(&cam, needles);
    let (rel, at) = worst_error(&g, &cam, class);
    eprintln!("{name}: worst relative error {rel:.3e} ({at})");
    assert!(
        rel <= REL,
        "{name}: project_backward differs from f64 by {rel:e} of the block's max: {at}"
    );
}

#[test]
fn needles_match_f64() {
    check("needles", Some(1), true);
}

#[test]
fn discs_match_f64() {
    check("discs", Some(0), true);
}

#[test]
fn ordinary_gaussians_match_f64() {
    let cam = common::camera(64, 48);
    let g = common::random_scene(11, 300, &cam, 1.0, 4.0, 0.02);
    let (rel, at) = worst_error(&g, &cam, None);
    eprintln!("ordinary: worst relative error {rel:.3e} ({at})");
    assert!(rel <= REL, "ordinary: {rel:e}: {at}");
}
