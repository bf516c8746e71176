use std::sync::Arc;

use hislam_msgs::{Camera, ImageF32, Keyframe, Meta};

use super::*;
use crate::tracking::synthetic::{drive, frame_msg};

fn kf(frame: u64, t: [f64; 3], yaw: f64, status: KeyframeStatus) -> Message {
    let pose = Pose {
        t,
        q: [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
    };
    Message {
        meta: Meta {
            seq: 0,
            frame,
            stamp_ns: frame as i64 * 33_000_000,
        },
        payload: Payload::Keyframe(Arc::new(Keyframe {
            pose,
            inv_depth: ImageF32 {
                width: 1,
                height: 1,
                data: vec![0.5].into(),
            },
            camera: Camera {
                width: 1,
                height: 1,
                fx: 1.0,
                fy: 1.0,
                cx: 0.0,
                cy: 0.0,
                distortion: vec![],
            },
            status,
        })),
    }
}

#[test]
fn every_frame_gets_an_interpolated_pose() {
    let mut inputs: Vec<(&str, Message)> = (0..13).map(|k| ("frames", frame_msg(k))).collect();
    inputs.push(("keyframes", kf(0, [0.0; 3], 0.0, KeyframeStatus::Active)));
    inputs.push(("keyframes", kf(5, [9.0; 3], 0.0, KeyframeStatus::Active)));
    inputs.push((
        "keyframes",
        kf(10, [1.0, 0.0, 0.0], 0.4, KeyframeStatus::Active),
    ));
    inputs.push(("keyframes", kf(5, [9.0; 3], 0.0, KeyframeStatus::Removed)));
    // A later estimate supersedes the first one.
    inputs.push((
        "keyframes",
        kf(10, [2.0, 0.0, 0.0], 0.4, KeyframeStatus::Active),
    ));
    let mut f = Filler::default();
    let run = drive(&mut f, OUTPUTS, &inputs, true).unwrap();
    assert_eq!(run.emitted.len(), 13);
    let poses: Vec<(u64, Pose)> = run
        .emitted
        .iter()
        .map(|e| match &e.payload {
            Payload::Pose(p) => (e.frame, p.pose),
            _ => unreachable!(),
        })
        .collect();
    assert_eq!(
        poses.iter().map(|p| p.0).collect::<Vec<_>>(),
        (0..13).collect::<Vec<_>>()
    );
    // Halfway between keyframes 0 and 10: rotation half of 0.4 rad about z.
    let q = poses[5].1.q;
    assert!((2.0 * q[2].atan2(q[3]) - 0.2).abs() < 1e-9, "{q:?}");
    // Removed keyframe 5 is not an anchor: the camera centre is not near (9, 9, 9).
    assert!(poses[5].1.t[1].abs() < 1.0, "{:?}", poses[5].1.t);
    // After the last keyframe the pose is held.
    assert_eq!(poses[12].1, poses[10].1);
    assert!((poses[10].1.t[0] - 2.0).abs() < 1e-12);
    assert_eq!(
        run.warnings,
        [
            "tracking.filler: 13 frames posed: 2 at keyframes, 9 interpolated between keyframes (at most 9 in a row), 2 after the last keyframe hold its pose (frames 11-12)"
        ]
    );
}

/// The oracle scene (a curved trajectory in a box room): keyframes 0 and 8 at their true
/// poses and inverse depths, frames between them far from the straight interpolation. The
/// motion-only BA brings every frame to its true pose (the oracle's exact flow); without
/// `refine` the same input gives today's interpolation, and a snapshot taken before `stop`
/// gives the same poses.
#[test]
fn motion_ba_fixes_wrong_interpolated_poses() {
    use crate::tracking::synthetic::{Oracle, scene_wc, true_inverse_depth};
    let speed = 1.0;
    let (h, w) = (30usize, 40usize);
    let cam = crate::tracking::synthetic::camera();
    let intr = [cam.fx / 8.0, cam.fy / 8.0, cam.cx / 8.0, cam.cy / 8.0];
    let kf_msg = |k: u64| -> Message {
        let (t, q) = crate::tracking::pose::parts(&scene_wc(k, speed, false));
        let mut m = kf(k, [0.0; 3], 0.0, KeyframeStatus::Active);
        m.payload = Payload::Keyframe(Arc::new(Keyframe {
            pose: Pose { t, q },
            inv_depth: ImageF32 {
                width: w as u32,
                height: h as u32,
                data: true_inverse_depth(k, speed, false, intr, h, w).into(),
            },
            camera: Camera {
                width: w as u32,
                height: h as u32,
                fx: intr[0],
                fy: intr[1],
                cx: intr[2],
                cy: intr[3],
                distortion: vec![],
            },
            status: KeyframeStatus::Active,
        }));
        m
    };
    let mut inputs: Vec<(&str, Message)> = vec![("keyframes", kf_msg(0))];
    inputs.extend((0..9).map(|k| ("frames", frame_msg(k))));
    inputs.push(("keyframes", kf_msg(8)));
    let oracle = || -> Box<dyn Correspondence> {
        Box::new(Oracle {
            clamp: 100.0,
            ..Oracle::room(speed)
        })
    };
    let refine = FillerParams {
        refine: "motion_ba".into(),
        ..FillerParams::default()
    };
    let centre_errors = |run: &crate::tracking::synthetic::Run| -> Vec<f64> {
        run.emitted
            .iter()
            .map(|e| match &e.payload {
                Payload::Pose(p) => {
                    let truth = scene_wc(e.frame, speed, false).t;
                    (nalgebra::Vector3::from(p.pose.t) - truth).norm()
                }
                _ => f64::NAN,
            })
            .collect()
    };
    let mut plain = Filler::with_operator(FillerParams::default(), None);
    let interp = centre_errors(&drive(&mut plain, OUTPUTS, &inputs, true).unwrap());
    let mut f = Filler::with_operator(refine.clone(), Some(oracle()));
    let run = drive(&mut f, OUTPUTS, &inputs, true).unwrap();
    let refined = centre_errors(&run);
    assert_eq!(refined.len(), 9);
    for k in 1..8 {
        assert!(
            interp[k] > 0.05,
            "frame {k}: interpolation error {}",
            interp[k]
        );
        assert!(
            refined[k] < 1e-3,
            "frame {k}: refined error {} (interpolated {})",
            refined[k],
            interp[k]
        );
    }
    assert!(
        run.warnings[0].ends_with(
            "motion-only BA: 7 frames refined, 0 kept the interpolated pose (0 gained less than refine_min_gain, 0 non-finite, 0 operator failures, 0 without image or keyframe depth)"
        ),
        "{:?}",
        run.warnings
    );
    // Snapshot before stop, restore into a fresh filler: the same poses, bit for bit.
    let (before_stop, last) = inputs.split_at(inputs.len() - 1);
    let mut a = Filler::with_operator(refine.clone(), Some(oracle()));
    drive(&mut a, OUTPUTS, before_stop, false).unwrap();
    let mut b = Filler::with_operator(refine, Some(oracle()));
    b.restore(&a.snapshot().unwrap()).unwrap();
    assert_eq!(b.rs, a.rs);
    let again = drive(&mut b, OUTPUTS, last, true).unwrap();
    let poses = |r: &crate::tracking::synthetic::Run| -> Vec<Payload> {
        r.emitted.iter().map(|e| e.payload.clone()).collect()
    };
    assert_eq!(poses(&again), poses(&run));
}

/// The acceptance rule: a finite refinement is kept unless its robust cost rose; anything
/// non-finite keeps the interpolated pose.
#[test]
fn refinement_judged_by_its_robust_cost() {
    let p = Se3::identity();
    assert_eq!(judge(&p, 2.0, 1.0, 1.0), Outcome::Accepted(p));
    assert_eq!(judge(&p, 1.0, 1.0, 1.0), Outcome::Accepted(p));
    assert_eq!(judge(&p, 1.0, 1.5, 1.0), Outcome::Worse);
    // The gain test: a cost halved passes at 2, a cost lowered by a fifth does not.
    assert_eq!(judge(&p, 2.0, 1.0, 2.0), Outcome::Accepted(p));
    assert_eq!(judge(&p, 1.25, 1.0, 2.0), Outcome::Worse);
    assert_eq!(judge(&p, 1.0, f64::NAN, 1.0), Outcome::NonFinite);
    assert_eq!(judge(&p, f64::INFINITY, 1.0, 1.0), Outcome::NonFinite);
    let mut bad = p;
    bad.t.x = f64::NAN;
    assert_eq!(judge(&bad, 2.0, 1.0, 1.0), Outcome::NonFinite);
}

/// An operator that reports the interpolated pose's projections as targets in the last
/// round after pulling the pose away in the first: the refined pose's cost is higher, so the
/// interpolated pose is kept and counted.
#[test]
fn refinement_that_raises_the_cost_is_dropped() {
    struct Pull {
        call: usize,
        first: Vec<f32>,
    }
    impl Correspondence for Pull {
        fn update(
            &mut self,
            _kfs: &[KeyframeView],
            c: FlowCall,
        ) -> Result<(), crate::tracking::operator::FlowError> {
            if self.call == 0 {
                self.first = c.coords1.to_vec();
                for (t, &x) in c.targets.iter_mut().zip(c.coords1).step_by(2) {
                    *t = x + 2.0;
                }
            } else {
                c.targets.copy_from_slice(&self.first);
            }
            c.weights.iter_mut().for_each(|w| *w = 1.0);
            self.call += 1;
            Ok(())
        }
    }
    let (h, w) = (6usize, 8usize);
    let depth = |k: u64, x: f64| -> Message {
        let mut m = kf(k, [x, 0.0, 0.0], 0.0, KeyframeStatus::Active);
        if let Payload::Keyframe(kf) = &mut m.payload {
            let kf = Arc::make_mut(kf);
            kf.inv_depth = ImageF32 {
                width: w as u32,
                height: h as u32,
                data: vec![0.5; h * w].into(),
            };
            kf.camera = Camera {
                width: w as u32,
                height: h as u32,
                fx: 8.0,
                fy: 8.0,
                cx: 3.5,
                cy: 2.5,
                distortion: vec![],
            };
        }
        m
    };
    let inputs: Vec<(&str, Message)> = vec![
        ("frames", frame_msg(0)),
        ("frames", frame_msg(1)),
        ("frames", frame_msg(2)),
        ("keyframes", depth(0, 0.0)),
        ("keyframes", depth(2, 0.2)),
    ];
    let p = FillerParams {
        refine: "motion_ba".into(),
        refine_calls: 2,
        refine_gn_iters: 1,
        ..FillerParams::default()
    };
    let mut plain = Filler::default();
    let want = drive(&mut plain, OUTPUTS, &inputs, true).unwrap();
    let op = Pull {
        call: 0,
        first: Vec::new(),
    };
    let mut f = Filler::with_operator(p, Some(Box::new(op)));
    let run = drive(&mut f, OUTPUTS, &inputs, true).unwrap();
    assert_eq!(run.emitted[1].payload, want.emitted[1].payload);
    assert!(
        run.warnings[0].contains(
            "0 frames refined, 1 kept the interpolated pose (1 gained less than refine_min_gain"
        ),
        "{:?}",
        run.warnings
    );
}

#[test]
fn snapshot_restore_and_errors() {
    let mut f = Filler::default();
    drive(
        &mut f,
        OUTPUTS,
        &[("frames", frame_msg(0)), ("frames", frame_msg(1))],
        false,
    )
    .unwrap();
    let mut g = Filler::default();
    g.restore(&f.snapshot().unwrap()).unwrap();
    assert_eq!(g.st, f.st);
    let run = drive(&mut g, OUTPUTS, &[], true).unwrap();
    assert!(run.emitted.is_empty() && run.warnings.len() == 1);
    let mut bad = kf(0, [f64::NAN, 0.0, 0.0], 0.0, KeyframeStatus::Active);
    bad.meta.frame = 3;
    assert!(drive(&mut g, OUTPUTS, &[("keyframes", bad)], false).is_err());
    assert!(
        drive(
            &mut g,
            OUTPUTS,
            &[("frames", kf(0, [0.0; 3], 0.0, KeyframeStatus::Active))],
            false
        )
        .is_err()
    );
}
