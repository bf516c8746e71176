//! Losses and Adam: gradients against central finite differences, reference values.
#![allow(clippy::needless_range_loop)]

use hislam_splat::adam::{Adam, AdamConfig};
use hislam_splat::loss::{self, Exposure};
use hislam_splat::{GaussianGrads, Gaussians};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rand_vec(rng: &mut ChaCha8Rng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

/// Central differences of `f` at `x` for every coordinate.
fn fd(x: &[f32], eps: f32, f: &dyn Fn(&[f32]) -> f64) -> Vec<f64> {
    (0..x.len())
        .map(|i| {
            let mut p = x.to_vec();
            p[i] += eps;
            let mut m = x.to_vec();
            m[i] -= eps;
            (f(&p) - f(&m)) / (2.0 * eps as f64)
        })
        .collect()
}

fn assert_close(name: &str, a: &[f32], f: &[f64], tol: f64) {
    let num: f64 = a
        .iter()
        .zip(f)
        .map(|(x, y)| (*x as f64 - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = f.iter().map(|v| v * v).sum::<f64>().sqrt();
    println!("{name}: rel err {:.2e}", num / den);
    assert!(
        den > 0.0 && num <= tol * den,
        "{name}: rel err {}",
        num / den
    );
}

#[test]
fn ssim_gradient_and_identity() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (w, h) = (13, 9);
    let gt = rand_vec(&mut rng, 3 * w * h, 0.0, 1.0);
    let x = rand_vec(&mut rng, 3 * w * h, 0.0, 1.0);
    let (s_same, _) = loss::ssim(&gt, &gt, w, h).unwrap();
    // With zero padding the border windows still give exactly 1 for identical images.
    assert!((s_same - 1.0).abs() < 1e-5, "ssim(x, x) = {s_same}");
    let (s, g) = loss::ssim(&x, &gt, w, h).unwrap();
    assert!(s < 0.5, "random images must not look alike: {s}");
    let f = fd(&x, 1e-3, &|v| loss::ssim(v, &gt, w, h).unwrap().0);
    assert_close("ssim", &g, &f, 1e-2);
}

#[test]
fn l1_and_exposure_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let n = 40;
    let gt = rand_vec(&mut rng, 3 * n, 0.0, 1.0);
    let x = rand_vec(&mut rng, 3 * n, 0.0, 1.0);
    let e = Exposure {
        matrix: [[1.1, 0.05, -0.02], [0.0, 0.9, 0.1], [0.03, 0.0, 1.05]],
        bias: [0.02, -0.01, 0.03],
    };
    let f = |v: &[f32]| loss::l1_color(&e.apply(v), &gt, 0.01, 0.95).unwrap().value;
    let l = loss::l1_color(&e.apply(&x), &gt, 0.01, 0.95).unwrap();
    let (dx, de) = e.backward(&x, &l.grad);
    assert_close("l1+exposure input", &dx, &fd(&x, 1e-4, &f), 1e-3);
    // Exposure parameters.
    let flat =
        |e: &Exposure| -> Vec<f32> { e.matrix.iter().flatten().copied().chain(e.bias).collect() };
    let unflat = |v: &[f32]| Exposure {
        matrix: [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]],
        bias: [v[9], v[10], v[11]],
    };
    let fe = fd(&flat(&e), 1e-4, &|v| {
        loss::l1_color(&unflat(v).apply(&x), &gt, 0.01, 0.95)
            .unwrap()
            .value
    });
    let ae: Vec<f32> = de.matrix.iter().flatten().copied().chain(de.bias).collect();
    assert_close("exposure params", &ae, &fe, 1e-3);
    // Mask: black GT pixels do not count.
    let black = vec![0.0; 3 * n];
    assert_eq!(loss::l1_color(&x, &black, 0.01, 1.0).unwrap().value, 0.0);
    assert!(loss::l1_color(&x, &gt[1..], 0.01, 1.0).is_err());
}

#[test]
fn inverse_depth_normal_and_scale_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let n = 50;
    let t = rand_vec(&mut rng, n, 0.5, 4.0);
    let mut d = rand_vec(&mut rng, n, 0.5, 4.0);
    d[3] = 0.0; // invalid: no gradient, no contribution
    let l = loss::inverse_depth_l1(&d, &t, 0.01, 0.25).unwrap();
    assert_eq!(l.grad[3], 0.0);
    let f = fd(&d, 1e-4, &|v| {
        loss::inverse_depth_l1(v, &t, 0.01, 0.25).unwrap().value
    });
    assert_close("inverse depth", &l.grad, &f, 1e-3);

    let prior = rand_vec(&mut rng, 3 * n, -1.0, 1.0);
    let nr: Vec<f32> = rand_vec(&mut rng, 3 * n, -1.0, 1.0);
    let l = loss::normal_cosine(&nr, &prior, 0.1).unwrap();
    let f = fd(&nr, 1e-3, &|v| {
        loss::normal_cosine(v, &prior, 0.1).unwrap().value
    });
    assert_close("normal cosine", &l.grad, &f, 1e-3);
    // Identical normals give 0 loss.
    let unit: Vec<f32> = prior
        .chunks(3)
        .flat_map(|p| {
            let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            [p[0] / l, p[1] / l, p[2] / l]
        })
        .collect();
    assert!(loss::normal_cosine(&unit, &prior, 1.0).unwrap().value.abs() < 1e-6);

    let ls: Vec<[f32; 3]> = (0..20)
        .map(|_| std::array::from_fn(|_| rng.random_range(-4.0..-1.0)))
        .collect();
    let (_, g) = loss::scale_regularizer(&ls, 10.0);
    let flat: Vec<f32> = ls.iter().flatten().copied().collect();
    let f = fd(&flat, 1e-4, &|v| {
        let s: Vec<[f32; 3]> = v.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        loss::scale_regularizer(&s, 10.0).0
    });
    assert_close("scale regulariser", g.as_flattened(), &f, 1e-3);
    assert_eq!(loss::scale_regularizer(&[[0.3; 3]], 10.0).0, 0.0);
}

#[test]
fn psnr_reference_values() {
    let a = vec![0.5f32; 300];
    let mut b = a.clone();
    b.iter_mut().for_each(|v| *v += 0.1);
    assert!((loss::psnr(&a, &b) - 20.0).abs() < 1e-4);
}

#[test]
fn adam_matches_the_textbook_update() {
    let mut g = Gaussians {
        means: vec![[1.0, 2.0, 3.0]],
        rotations: vec![[1.0, 0.0, 0.0, 0.0]],
        log_scales: vec![[-3.0; 3]],
        opacity_logits: vec![0.0],
        colors: vec![[0.5; 3]],
        anchors: vec![0],
    };
    let cfg = AdamConfig::default();
    let mut adam = Adam::new(cfg, 1);
    let grads = [0.3f32, -0.1, 0.05];
    let (mut m, mut v, mut x) = (0.0f64, 0.0f64, 1.0f64);
    for (k, &gv) in grads.iter().enumerate() {
        let mut gr = GaussianGrads::zeros(1);
        gr.means[0][0] = gv;
        gr.opacity_logits[0] = f32::NAN; // ignored
        adam.step(&mut g, &gr).unwrap();
        let t = (k + 1) as i32;
        m = 0.9 * m + 0.1 * gv as f64;
        v = 0.999 * v + 0.001 * (gv as f64).powi(2);
        let mh = m / (1.0 - 0.9f64.powi(t));
        let vh = v / (1.0 - 0.999f64.powi(t));
        x -= cfg.lr_means as f64 * mh / (vh.sqrt() + 1e-15);
    }
    assert!(
        (g.means[0][0] as f64 - x).abs() < 1e-6,
        "{} vs {x}",
        g.means[0][0]
    );
    assert_eq!(g.means[0][1], 2.0);
    assert_eq!(g.opacity_logits[0], 0.0);
    // Moments follow retain/push.
    adam.push(2);
    assert_eq!(adam.len(), 3);
    adam.retain(&[false, true, true]);
    assert_eq!(adam.len(), 2);
}

/// The reference metric leaves out black target values and clamps the render: a render
/// that is right wherever the target is lit scores as its lit part, however wrong it is on
/// the black border; the all-values PSNR does not.
#[test]
fn reference_psnr_leaves_out_black_target_values() {
    let target = [0.0, 0.0, 0.5, 0.5, 0.25, 0.75];
    let render = [0.9, 0.4, 0.5, 0.6, 0.25, 1.3];
    // Lit values: errors 0, 0.1, 0, 0.25 (1.3 clamped to 1).
    let mse: f64 = (0.01 + 0.0625) / 4.0;
    let want = 10.0 * (1.0 / mse).log10();
    assert!((loss::psnr_reference(&render, &target) - want).abs() < 1e-4);
    assert!(loss::psnr(&render, &target) < want - 3.0);
    // No lit value: every value counts.
    let dark = [0.0; 3];
    assert!((loss::psnr_reference(&[0.1, 0.1, 0.1], &dark) - 20.0).abs() < 1e-4);
}

#[test]
fn exposure_fit_recovers_the_gain_through_render_noise() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let n = 40 * 32;
    let clean = rand_vec(&mut rng, 3 * n, 0.05, 0.8);
    let a = 0.2f32;
    let mut gt: Vec<f32> = clean.iter().map(|v| a.exp() * v).collect();
    // The render: zero-mean pixel noise.
    let render: Vec<f32> = clean
        .iter()
        .map(|v| v + rng.random_range(-0.15f32..0.15))
        .collect();
    let mut alpha = vec![1.0f32; n];
    // The first 300 pixels are not covered: their image content is unrelated and must not
    // enter the fit.
    for k in 0..300 {
        alpha[k] = 0.2;
        for c in 0..3 {
            gt[3 * k + c] = 0.9;
        }
    }
    let fit = loss::ExposureFit::default();
    let e = loss::fit_exposure(&render, &gt, Some(&alpha), &fit)
        .unwrap()
        .unwrap();
    assert!((e[0] - a).abs() < 0.01 && e[1] == 0.0, "{e:?}");
    // A least-squares gain and bias is flattened by the same noise (regression dilution).
    let m = |v: &[f32]| v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
    let (x, y) = (&render[900..], &gt[900..]);
    let (mx, my) = (m(x), m(y));
    let cov: f64 = x
        .iter()
        .zip(y)
        .map(|(p, q)| (*p as f64 - mx) * (*q as f64 - my))
        .sum();
    let var: f64 = x.iter().map(|p| (*p as f64 - mx).powi(2)).sum();
    assert!((a as f64) - (cov / var).ln() > 0.05, "{}", (cov / var).ln());
    // Counting the uncovered pixels biases the fit.
    let all = loss::fit_exposure(&render, &gt, None, &fit)
        .unwrap()
        .unwrap();
    assert!((all[0] - a).abs() > 0.02, "{all:?}");
    // No fit: too few covered pixels, a black render, a gain beyond the limit.
    let sparse = vec![0.0f32; n];
    assert_eq!(
        loss::fit_exposure(&render, &gt, Some(&sparse), &fit).unwrap(),
        None
    );
    let black = vec![0.0f32; 3 * n];
    assert_eq!(loss::fit_exposure(&black, &gt, None, &fit).unwrap(), None);
    let bright: Vec<f32> = clean.iter().map(|v| 3.0 * v).collect();
    assert_eq!(
        loss::fit_exposure(&clean, &bright, None, &fit).unwrap(),
        None
    );
    // Wrong sizes are an error, not a panic.
    assert!(loss::fit_exposure(&render, &gt[..30], None, &fit).is_err());
    assert!(loss::fit_exposure(&render, &gt, Some(&alpha[..10]), &fit).is_err());
}
