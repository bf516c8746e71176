//! Real data: TUM fr1/rpy pairs against ground-truth flow from GT depth and poses.

mod common;

use common::data::{Tum, epe};
use hislam_flow::{FlowParams, Pyramid, flow_between};

#[test]
fn tum_pair_matches_gt_flow() {
    let tum = Tum::new();
    // Frames 300 -> 302: moderate rotation (about 2 coarse px of flow).
    let p = tum.pair(300, 2);
    let (a, b) = (Pyramid::new(&p.a).unwrap(), Pyramid::new(&p.b).unwrap());
    let m = flow_between(&a, &b, 10, &FlowParams::motion_filter()).unwrap();
    let gt_mag = {
        let v: Vec<f64> =
            p.gt.flow
                .iter()
                .zip(&p.gt.valid)
                .filter(|(_, v)| **v)
                .map(|(f, _)| f64::from((f[0] * f[0] + f[1] * f[1]).sqrt()))
                .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let conf: Vec<bool> = m.weight.iter().map(|w| w[0] + w[1] > 1.0).collect();
    let all = epe(&m.flow, &p.gt, None);
    let good = epe(&m.flow, &p.gt, Some(&conf));
    eprintln!(
        "GT mean |flow| {gt_mag:.3}, EPE all {:.3} (median {:.3}, n {}), w>0.5 {:.3} (n {}) coarse px",
        all.all, all.median, all.n, good.all, good.n
    );
    assert!(all.n > 1500, "too few GT-valid pixels: {}", all.n);
    assert!(gt_mag > 1.0, "pair has too little motion to test: {gt_mag}");
    // Measured: median ~0.2, confident mean ~0.3 coarse px; zero flow would give ~gt_mag.
    assert!(all.median < 0.35, "median EPE {}", all.median);
    assert!(
        good.all < 0.45 && good.n > 400,
        "confident EPE {} over {}",
        good.all,
        good.n
    );
    // The motion-filter magnitude tracks the true mean flow.
    assert!(
        (f64::from(m.mean_magnitude) - gt_mag).abs() < 0.3 * gt_mag,
        "mean magnitude {} vs GT {gt_mag}",
        m.mean_magnitude
    );
}

/// Strong roll (12-14 deg) + motion blur at gap 4 (TUM fr1/rpy 500/600/700 -> +4; the first version
/// had median EPE 1.3-4.2 coarse px there and its w > 0.5 pixels had mean EPE 1.2-4.0). The global
/// rigid model (roll + shift) must find the roll and give the per-pixel matcher a usable start, and
/// the confidence (backward LK chain + robust affine consistency) must keep wrong matches below
/// w = 0.5. Bound: < 5 % of the w > 0.5 pixels with EPE > 1 coarse px; measured 2.3 %, 3.5 %,
/// 0.2 % (600, 700, 500), with 128-489 such pixels per pair.
#[test]
fn strong_roll_pair_wrong_matches_get_low_weight() {
    let tum = Tum::new();
    let mut failures = Vec::new();
    for (start, max_bad, max_median) in [(600, 0.05, 1.0), (700, 0.05, 1.0), (500, 0.05, 1.0)] {
        let p = tum.pair(start, 4);
        let (a, b) = (Pyramid::new(&p.a).unwrap(), Pyramid::new(&p.b).unwrap());
        let m = flow_between(&a, &b, 10, &FlowParams::motion_filter()).unwrap();
        let (mut n_conf, mut n_bad) = (0usize, 0usize);
        for (k, (f, g)) in m.flow.iter().zip(&p.gt.flow).enumerate() {
            if !p.gt.valid[k] || m.weight[k][0] + m.weight[k][1] <= 1.0 {
                continue;
            }
            n_conf += 1;
            if ((f[0] - g[0]).powi(2) + (f[1] - g[1]).powi(2)).sqrt() > 1.0 {
                n_bad += 1;
            }
        }
        let all = epe(&m.flow, &p.gt, None);
        let conf: Vec<bool> = m.weight.iter().map(|w| w[0] + w[1] > 1.0).collect();
        let ce = epe(&m.flow, &p.gt, Some(&conf));
        eprintln!("confident EPE mean {:.3} median {:.3}", ce.all, ce.median);
        let w = p.a.width / 8;
        let (cx, cy) = (
            0.5 * (w as f32 - 1.0),
            0.5 * ((p.a.height / 8) as f32 - 1.0),
        );
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for (k, g) in p.gt.flow.iter().enumerate() {
            if !p.gt.valid[k] {
                continue;
            }
            let (x, y) = ((k % w) as f32 - cx, (k / w) as f32 - cy);
            let (x2, y2) = (x + g[0], y + g[1]);
            num += f64::from(x * y2 - y * x2);
            den += f64::from(x * x2 + y * y2);
        }
        eprintln!(
            "GT rotation about the centre {:.2} deg",
            num.atan2(den).to_degrees()
        );
        let bad = n_bad as f64 / n_conf.max(1) as f64;
        eprintln!(
            "{}: model {:.2} deg {:?}, median EPE {:.3}, w>0.5 px {n_conf}, of which EPE > 1: {:.1} %",
            p.name,
            m.global_angle.to_degrees(),
            m.global_shift,
            all.median,
            100.0 * bad
        );
        if n_conf <= 100 || bad >= max_bad || all.median >= max_median {
            failures.push(format!(
                "{}: {n_conf} confident px, {:.1} % of them wrong, median EPE {:.3}",
                p.name,
                100.0 * bad,
                all.median
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}

/// The per-keyframe template cache (`SourceTemplates` + `flow_update_with`) changes no bit of the
/// edge update, for the default, refine and retry parameters, from a perturbed prediction; and a
/// cache built for another parameter set (missing templates are computed on the fly) is exact too.
/// `flow_update_edge`: with no shortcut it is `flow_update_with` bit for bit; skipping the
/// certainly-unweighted pixels changes no weight and no weighted target (only weight-0 targets,
/// which become the prediction); the warm start only touches pixels whose previous target is
/// near (and not equal to) the prediction.
#[test]
fn edge_shortcuts_keep_every_weight_and_weighted_target() {
    use hislam_flow::{EdgeShortcuts, SourceTemplates, flow_update_edge, flow_update_with};
    let tum = Tum::new();
    let p = tum.pair(300, 2);
    let (a, b) = (Pyramid::new(&p.a).unwrap(), Pyramid::new(&p.b).unwrap());
    let (h, w) = hislam_flow::coarse_size(&a);
    // Predictions: a shift, some far outside the image, some not finite.
    let c1: Vec<[f32; 2]> = hislam_flow::identity_coords(h, w)
        .iter()
        .enumerate()
        .map(|(k, c)| match k % 23 {
            0 => [c[0] - 60.0, c[1]],
            1 => [f32::NAN, c[1]],
            _ => {
                let d = (k % 7) as f32 * 0.13 - 0.4;
                [c[0] + 1.2 + d, c[1] - 0.7 + 0.5 * d]
            }
        })
        .collect();
    let params = FlowParams::default();
    let tpls = SourceTemplates::new(&a, &params).unwrap();
    let want = flow_update_with(&a, &tpls, &b, &c1, &params).unwrap();
    let bits =
        |v: &[[f32; 2]]| -> Vec<[u32; 2]> { v.iter().map(|x| x.map(f32::to_bits)).collect() };
    let none = flow_update_edge(
        &a,
        &tpls,
        &b,
        &c1,
        None,
        None,
        &params,
        &EdgeShortcuts::NONE,
    );
    let none = none.unwrap();
    assert_eq!(bits(&none.target), bits(&want.target));
    assert_eq!(bits(&none.weight), bits(&want.weight));
    let skip_mask: Vec<bool> = (0..h * w).map(|k| k % 11 == 5).collect();
    let sc = EdgeShortcuts {
        skip_unweighted: true,
        warm_radius: 0.0,
        warm_top_level: 0,
    };
    let got = flow_update_edge(&a, &tpls, &b, &c1, None, Some(&skip_mask), &params, &sc).unwrap();
    let (mut weighted, mut skipped) = (0, 0);
    for k in 0..h * w {
        if skip_mask[k] {
            assert_eq!(got.weight[k], [0.0, 0.0], "masked pixel {k}");
            continue;
        }
        assert_eq!(
            got.weight[k].map(f32::to_bits),
            want.weight[k].map(f32::to_bits),
            "{k}"
        );
        if want.weight[k] != [0.0, 0.0] {
            weighted += 1;
            assert_eq!(
                got.target[k].map(f32::to_bits),
                want.target[k].map(f32::to_bits),
                "{k}"
            );
        } else if got.target[k] != want.target[k] {
            skipped += 1;
            assert!(got.target[k] == c1[k] || !c1[k][0].is_finite(), "{k}");
        }
    }
    assert!(
        weighted > 100 && skipped > 50,
        "{weighted} weighted, {skipped} skipped"
    );
    // Warm start: previous targets equal to the prediction (a fresh edge) change nothing.
    let warm = EdgeShortcuts {
        skip_unweighted: false,
        warm_radius: 0.25,
        warm_top_level: 1,
    };
    let fresh = flow_update_edge(&a, &tpls, &b, &c1, Some(&c1), None, &params, &warm).unwrap();
    assert_eq!(bits(&fresh.target), bits(&want.target));
    // Previous targets 0.1 px off: every finite pixel is warm-started, and the result differs.
    let prev: Vec<[f32; 2]> = c1.iter().map(|c| [c[0] + 0.1, c[1] - 0.1]).collect();
    let warmed = flow_update_edge(&a, &tpls, &b, &c1, Some(&prev), None, &params, &warm).unwrap();
    assert_ne!(bits(&warmed.target), bits(&want.target));
    // Bad lengths and parameters are errors.
    assert!(flow_update_edge(&a, &tpls, &b, &c1, Some(&prev[1..]), None, &params, &warm).is_err());
    let bad = EdgeShortcuts {
        warm_top_level: 3,
        ..warm
    };
    assert!(flow_update_edge(&a, &tpls, &b, &c1, Some(&prev), None, &params, &bad).is_err());
}

#[test]
fn cached_source_templates_give_identical_edges() {
    use hislam_flow::{SourceTemplates, flow_update, flow_update_with, identity_coords};
    let tum = Tum::new();
    let p = tum.pair(300, 2);
    let (a, b) = (Pyramid::new(&p.a).unwrap(), Pyramid::new(&p.b).unwrap());
    let (h, w) = hislam_flow::coarse_size(&a);
    let c1: Vec<[f32; 2]> = identity_coords(h, w)
        .iter()
        .enumerate()
        .map(|(k, c)| {
            let d = (k % 7) as f32 * 0.13 - 0.4;
            [c[0] + 1.2 + d, c[1] - 0.7 + 0.5 * d]
        })
        .collect();
    let retry = FlowParams {
        retry_radius: 4,
        retry_below: 0.9,
        ..FlowParams::default()
    };
    let sets = [FlowParams::default(), FlowParams::refine(), retry];
    for (i, params) in sets.iter().enumerate() {
        let plain = flow_update(&a, &b, &c1, params).unwrap();
        let mut nonzero = 0;
        for built_for in &sets {
            let tpls = SourceTemplates::new(&a, built_for).unwrap();
            let cached = flow_update_with(&a, &tpls, &b, &c1, params).unwrap();
            for (k, (x, y)) in plain.target.iter().zip(&cached.target).enumerate() {
                assert_eq!(
                    x.map(f32::to_bits),
                    y.map(f32::to_bits),
                    "set {i} target {k}"
                );
            }
            for (k, (x, y)) in plain.weight.iter().zip(&cached.weight).enumerate() {
                assert_eq!(
                    x.map(f32::to_bits),
                    y.map(f32::to_bits),
                    "set {i} weight {k}"
                );
                nonzero += usize::from(x[0] > 0.0);
            }
        }
        assert!(nonzero > 100, "set {i}: only {nonzero} weighted pixels");
    }
    // A cache of another image size is refused.
    let small = Pyramid::new(&p.a.resize_bilinear(64, 48).unwrap()).unwrap();
    let tpls = SourceTemplates::new(&small, &FlowParams::default()).unwrap();
    assert!(flow_update_with(&a, &tpls, &b, &c1, &FlowParams::default()).is_err());
}
