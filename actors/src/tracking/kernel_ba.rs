//! Adapter from the frontend's [`BundleAdjuster`] trait to `kernels/ba` ([`hislam_ba::ba_step`]).

use hislam_ba::prior::{self, JdsaOptions, KeyframePrior, jdsa_step};
use hislam_ba::{BaOptions, Intrinsics, ba_step};
use hislam_geom::Se3;

use super::ba::{BaError, BaParams, BaProblem, BaStats, BundleAdjuster};

/// Dense BA of `kernels/ba` (faer Cholesky on the reduced camera system, exact back-substitution).
///
/// The frontend's local problems list fixed poses first (`fixed` is a prefix), which is the
/// `[t0, ..)` gauge of the kernel; a problem with a fixed pose after a free one is refused.
#[derive(Debug, Default)]
pub struct KernelBa;

/// `p` with its quaternion renormalised, as the kernel takes it; an error when `p` is not finite
/// or its quaternion (near) zero.
pub(crate) fn renormalized(p: &Se3) -> Result<Se3, BaError> {
    Se3::from_data(&p.to_data()).ok_or_else(|| BaError::Shape(format!("invalid pose {p:?}")))
}

impl BundleAdjuster for KernelBa {
    fn solve(&mut self, p: &mut BaProblem, params: &BaParams) -> Result<BaStats, BaError> {
        let n = p.poses.len();
        let hw = p.h * p.w;
        let t0 = p.fixed.iter().take_while(|&&f| f).count();
        if p.fixed[t0..].iter().any(|&f| f) {
            return Err(BaError::Shape("fixed poses must come first".into()));
        }
        if p.disps.len() != n * hw || p.eta.len() != n * hw {
            return Err(BaError::Shape(format!(
                "{} depths / {} damping values for {n} poses of {hw} pixels",
                p.disps.len(),
                p.eta.len()
            )));
        }
        if p.targets.len() != p.edges.len() * hw * 2 || p.weights.len() != p.targets.len() {
            return Err(BaError::Shape(
                "targets/weights do not match the edges".into(),
            ));
        }
        let pair =
            |v: &[f32]| -> Vec<[f32; 2]> { v.chunks_exact(2).map(|c| [c[0], c[1]]).collect() };
        let mut kp = hislam_ba::BaProblem {
            h: p.h,
            w: p.w,
            intrinsics: Intrinsics {
                fx: p.intr[0],
                fy: p.intr[1],
                cx: p.intr[2],
                cy: p.intr[3],
            },
            poses: p.poses.iter().map(renormalized).collect::<Result<_, _>>()?,
            disps: p.disps.chunks_exact(hw).map(<[f32]>::to_vec).collect(),
            eta: p
                .eta
                .chunks_exact(hw)
                .map(|c| {
                    c.iter()
                        .map(|&e| hislam_ba::damping_from_operator(e))
                        .collect()
                })
                .collect(),
            edges: p
                .edges
                .iter()
                .enumerate()
                .map(|(e, &(i, j))| hislam_ba::Edge {
                    i,
                    j,
                    target: pair(&p.targets[e * hw * 2..(e + 1) * hw * 2]),
                    weight: pair(&p.weights[e * hw * 2..(e + 1) * hw * 2]),
                })
                .collect(),
            prior: Vec::new(),
        };
        let use_prior = params.prior.active() && !p.prior.is_empty();
        if use_prior && (p.prior.len() != n * hw || p.align.len() != n * 4) {
            return Err(BaError::Shape(format!(
                "{} prior values and {} alignment coefficients for {n} keyframes of {hw} pixels",
                p.prior.len(),
                p.align.len()
            )));
        }
        let theta = |k: usize| -> [f64; 4] {
            let mut t = [0.0; 4];
            t.copy_from_slice(&p.align[4 * k..4 * k + 4]);
            t
        };
        let model = params.prior.model;
        if use_prior && params.prior.in_ba {
            kp.prior = (0..n)
                .map(|k| prior::aligned(model, &theta(k), &p.prior[k * hw..(k + 1) * hw], p.w, p.h))
                .collect();
        }
        let opts = BaOptions {
            t0,
            t1: None,
            iterations: params.iters,
            eps: params.eps,
            lambda: params.lambda,
            weight_scale: params.weight_scale,
            disp_min: params.min_disp,
            huber: params.huber,
            prior_weight: if use_prior && params.prior.in_ba {
                params.prior.alpha
            } else {
                0.0
            },
            ..BaOptions::default()
        };
        let st = ba_step(&mut kp, &opts).map_err(|e| BaError::Shape(e.to_string()))?;
        if use_prior && params.prior.jdsa {
            let mut priors: Vec<KeyframePrior> = (0..n)
                .filter(|&k| {
                    p.prior[k * hw..(k + 1) * hw]
                        .iter()
                        .any(|&v| prior::valid(v))
                })
                .map(|k| KeyframePrior {
                    keyframe: k,
                    prior: p.prior[k * hw..(k + 1) * hw].to_vec(),
                    theta: theta(k),
                })
                .collect();
            let jopts = JdsaOptions {
                model,
                alpha: params.prior.alpha,
                weight_scale: params.weight_scale,
                huber: params.huber,
                disp_min: params.min_disp,
                ..JdsaOptions::default()
            };
            jdsa_step(&mut kp, &mut priors, &jopts).map_err(|e| BaError::Shape(e.to_string()))?;
            for kpr in &priors {
                p.align[4 * kpr.keyframe..4 * kpr.keyframe + 4].copy_from_slice(&kpr.theta);
            }
        }
        p.poses.copy_from_slice(&kp.poses);
        for (k, d) in kp.disps.iter().enumerate() {
            p.disps[k * hw..(k + 1) * hw].copy_from_slice(d);
        }
        Ok(BaStats {
            cost_before: st.initial_cost,
            cost_after: st.final_cost,
            failed_solves: st.solve_failures,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracking::ba::SchurBa;
    use hislam_geom::Vec6;

    /// The kernel and the reference solver take the same step on the same problem.
    #[test]
    fn kernel_matches_reference_step() {
        let (h, w) = (6usize, 8usize);
        let intr = [6.0, 6.0, 3.5, 2.5];
        let poses: Vec<Se3> = (0..3)
            .map(|k| {
                Se3::exp(&Vec6::new(
                    0.1 * k as f64,
                    0.02,
                    -0.03 * k as f64,
                    0.01,
                    0.02 * k as f64,
                    0.0,
                ))
            })
            .collect();
        let edges = vec![(0, 1), (1, 0), (1, 2), (2, 1), (0, 2)];
        let mut targets = Vec::new();
        for e in 0..edges.len() {
            for k in 0..h * w {
                targets.push((k % w) as f32 + 0.3 * ((e + k) as f32 * 0.7).sin());
                targets.push((k / w) as f32 + 0.2 * ((e * 3 + k) as f32 * 0.3).cos());
            }
        }
        let p0 = BaProblem {
            intr,
            h,
            w,
            poses,
            fixed: vec![true, false, false],
            disps: (0..3 * h * w)
                .map(|k| 0.4 + 0.1 * (k as f32 * 0.1).sin())
                .collect(),
            eta: vec![1e-3; 3 * h * w],
            weights: vec![0.8; targets.len()],
            targets,
            edges,
            ..BaProblem::default()
        };
        let params = BaParams::FRONTEND;
        let (mut a, mut b) = (p0.clone(), p0.clone());
        let sa = SchurBa::default().solve(&mut a, &params).unwrap();
        let sb = KernelBa.solve(&mut b, &params).unwrap();
        assert!((sa.cost_before - sb.cost_before).abs() < 1e-9 * sa.cost_before.max(1.0));
        for k in 0..3 {
            let e = a.poses[k].compose(&b.poses[k].inverse()).log();
            assert!(e.iter().all(|v| v.abs() < 1e-7), "pose {k}: {e:?}");
        }
        for (x, y) in a.disps.iter().zip(&b.disps) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
        let mut bad = p0.clone();
        bad.fixed = vec![false, true, false];
        assert!(KernelBa.solve(&mut bad, &params).is_err());
    }
}
