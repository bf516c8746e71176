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
