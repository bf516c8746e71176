//! The frontend with depth priors on the synthetic room (oracle flow): the RGB-D mode recovers
//! the metric scale, JDSA aligns a distorted relative prior, and bad replies are warned about.

use std::collections::BTreeMap;
use std::sync::Arc;

use hislam_msgs::{F32s, ImageF32, KeyframeStatus, Payload, Pose, PriorKind, PriorReply};
use hislam_runtime::{Actor, Ctx};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::frontend::{Frontend, FrontendParams, OUTPUTS};
use super::kernel_ba::KernelBa;
use super::synthetic::{Oracle, ate_sim3, camera, frame_msg, true_inverse_depth, true_wc};

const SPEED: f64 = 1.0;

/// The true depth (metres, camera z) of frame `k` at the full resolution of [`camera`].
fn true_depth(k: u64) -> Vec<f32> {
    let c = camera();
    true_inverse_depth(
        k,
        SPEED,
        false,
        [c.fx, c.fy, c.cx, c.cy],
        c.height as usize,
        c.width as usize,
    )
    .into_iter()
    .map(|d| 1.0 / d)
    .collect()
}

fn frontend(p: FrontendParams, blind_left: bool) -> Frontend {
    let _ = blind_left;
    Frontend::with_parts(p, Box::new(Oracle::room(SPEED)), Box::new(KernelBa))
}

struct PriorRun {
    keyframes: BTreeMap<u64, (Pose, Vec<f32>)>,
    warnings: Vec<String>,
    requests: usize,
}

/// Feeds `n` synthetic frames as keyframes, answering every prior request the frontend sends
/// with `reply(frame)` (`None`: an empty reply, no prior).
fn run(f: &mut Frontend, n: u64, reply: impl Fn(u64) -> Option<PriorReply>) -> PriorRun {
    let mut emitted = Vec::new();
    let mut warnings = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut requests = 0;
    let mut answered = 0;
    fn call(
        f: &mut Frontend,
        st: (
            &mut Vec<hislam_runtime::Emitted>,
            &mut ChaCha8Rng,
            &mut Vec<String>,
        ),
        what: &dyn Fn(&mut Frontend, &mut Ctx),
    ) {
        let mut ctx = Ctx::new("frontend", OUTPUTS, st.0, st.1, st.2);
        what(f, &mut ctx);
    }
    for k in 0..=n {
        if k < n {
            call(f, (&mut emitted, &mut rng, &mut warnings), &|f, ctx| {
                f.step("keyframes", &frame_msg(k), ctx).unwrap()
            });
        } else {
            call(f, (&mut emitted, &mut rng, &mut warnings), &|f, ctx| {
                f.flush(ctx).unwrap()
            });
        }
        loop {
            let asked: Vec<u64> = emitted[answered..]
                .iter()
                .filter_map(|e| match &e.payload {
                    Payload::PriorRequest(r) => Some(r.frame),
                    _ => None,
                })
                .collect();
            answered = emitted.len();
            if asked.is_empty() {
                break;
            }
            for fr in asked {
                requests += 1;
                let r = reply(fr).unwrap_or_else(|| crate::prior::no_prior(fr));
                let m = hislam_msgs::Message {
                    meta: frame_msg(fr).meta,
                    payload: Payload::PriorReply(Arc::new(r)),
                };
                call(f, (&mut emitted, &mut rng, &mut warnings), &|f, ctx| {
                    f.step("prior_replies", &m, ctx).unwrap()
                });
            }
        }
    }
    call(f, (&mut emitted, &mut rng, &mut warnings), &|f, ctx| {
        f.stop(ctx).unwrap()
    });
    let mut keyframes = BTreeMap::new();
    for e in &emitted {
        if let Payload::Keyframe(kf) = &e.payload {
            match kf.status {
                KeyframeStatus::Active => {
                    keyframes.insert(e.frame, (kf.pose, kf.inv_depth.data.to_vec()));
                }
                KeyframeStatus::Removed => {
                    keyframes.remove(&e.frame);
                }
            }
        }
    }
    PriorRun {
        keyframes,
        warnings,
        requests,
    }
}

fn depth_reply(k: u64, kind: PriorKind, f: impl Fn(f32, usize, usize) -> f32) -> PriorReply {
    let c = camera();
    let (w, h) = (c.width as usize, c.height as usize);
    let z = true_depth(k);
    let data: Vec<f32> = (0..w * h).map(|i| f(z[i], i % w, i / w)).collect();
    PriorReply {
        frame: k,
        kind,
        depth: ImageF32 {
            width: w as u32,
            height: h as u32,
            data: data.into(),
        },
        normals: F32s::new(),
        confidence: F32s::new(),
    }
}

fn ate(r: &PriorRun) -> (f64, f64) {
    let est: Vec<Vector3<f64>> = r
        .keyframes
        .values()
        .map(|(p, _)| Vector3::from(p.t))
        .collect();
    let gt: Vec<Vector3<f64>> = r.keyframes.keys().map(|&f| true_wc(f, SPEED).t).collect();
    ate_sim3(&est, &gt)
}

fn prior_params() -> FrontendParams {
    FrontendParams {
        prior: "actor".into(),
        ..FrontendParams::default()
    }
}

#[test]
fn metric_prior_gives_metric_scale() {
    let mut f = frontend(prior_params(), false);
    let r = run(&mut f, 40, |k| {
        Some(depth_reply(k, PriorKind::MetricDepth, |z, _, _| z))
    });
    assert_eq!(r.requests, 40);
    let (rmse, s) = ate(&r);
    assert!(rmse < 0.02, "ATE {rmse}");
    assert!((s - 1.0).abs() < 0.02, "Sim3 scale {s}: not metric");
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("40 keyframes with a usable prior")),
        "{:?}",
        r.warnings
    );
    // Without the prior the scale is the monocular normalisation's, far from 1.
    let mut g = frontend(FrontendParams::default(), false);
    let r0 = run(&mut g, 40, |_| None);
    assert_eq!(r0.requests, 0);
    let (_, s0) = ate(&r0);
    assert!((s0 - 1.0).abs() > 0.1, "monocular scale {s0}");
}
