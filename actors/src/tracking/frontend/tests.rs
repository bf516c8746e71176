//! Tests of the frontend's state machine on synthetic rooms and streets.

use std::collections::BTreeMap;

use hislam_msgs::Pose;
use nalgebra::Vector3;

use super::*;
use crate::tracking::ba::SchurBa;
use crate::tracking::kernel_ba::KernelBa;
use crate::tracking::synthetic::{Oracle, ate_sim3, drive, final_keyframes, frame_msg, true_wc};

fn frontend(speed: f64, blind: Vec<u64>) -> Frontend {
    Frontend::with_parts(
        FrontendParams::default(),
        Box::new(Oracle {
            blind,
            ..Oracle::room(speed)
        }),
        Box::new(SchurBa::default()),
    )
}

fn ate(kfs: &BTreeMap<u64, Pose>, speed: f64) -> (f64, f64) {
    let est: Vec<Vector3<f64>> = kfs.values().map(|p| Vector3::from(p.t)).collect();
    let gt: Vec<Vector3<f64>> = kfs.keys().map(|&f| true_wc(f, speed).t).collect();
    ate_sim3(&est, &gt)
}

fn inputs(n: u64) -> Vec<(&'static str, Message)> {
    (0..n).map(|k| ("keyframes", frame_msg(k))).collect()
}

#[test]
fn recovers_synthetic_trajectory_with_oracle_flow() {
    let mut f = frontend(1.0, vec![]);
    let run = drive(&mut f, OUTPUTS, &inputs(40), true).unwrap();
    let kfs = final_keyframes(&run);
    let st = f.state();
    assert!(st.initialized);
    assert_eq!(kfs.len(), st.slots.len());
    assert!(kfs.len() >= 12, "{} keyframes kept", kfs.len());
    assert!(st.active.len() <= FrontendParams::default().max_factors);
    let (rmse, _) = ate(&kfs, 1.0);
    // Trajectory extent is ~2.4 m; exact targets must give a near-exact trajectory.
    assert!(rmse < 0.01, "ATE {rmse} m over {} keyframes", kfs.len());
    // Scale normalisation held at init time: inverse depths stay in a sane normalised range.
    for s in &st.slots {
        let m = mean(&s.disp);
        assert!(
            m > 0.05 && m < 5.0,
            "frame {} mean inverse depth {m}",
            s.frame
        );
    }
    assert!(run.warnings.is_empty(), "{:?}", run.warnings);
}

/// Forward driving down a street (the oracle's street scene: 0.8 units per keyframe along
/// the optical axis, an S-bend of ±0.2 rad yaw) with exact flow: the estimator alone (factor
/// graph, prediction, BA) keeps the path and its scale with every prediction rule.
#[test]
fn street_with_oracle_flow_keeps_path_and_scale() {
    for (mm, di, huber) in [
        ("constant_position", "mean", 0.0),
        ("constant_velocity", "mean", 0.0),
        ("constant_velocity", "warp", 0.5),
    ] {
        let p = FrontendParams {
            motion_model: mm.into(),
            depth_init: di.into(),
            huber,
            ..FrontendParams::default()
        };
        let (rmse, n) = street_run(p, f32::INFINITY, 60);
        assert!(n >= 12, "{mm} {di}: {n} keyframes");
        // 47 units of driving: exact targets must give a near-exact path.
        assert!(rmse < 0.01, "{mm} {di} huber {huber}: ATE {rmse}");
    }
}

/// The street with a matcher of limited reach (`capture`: beyond 1.5 coarse px from the
/// prediction it confidently reports no motion, as a local search does) and keyframes every
/// 0.8 units: initialised from the identity (the reference), BA explains the confident
/// zero flows of the fast-moving periphery by a wrong motion; the two-view bootstrap starts it
/// from each consecutive pair's own flow, whose smaller displacements the matcher reaches.
fn street_ate(bootstrap: &str, capture: f32) -> f64 {
    let p = FrontendParams {
        init_bootstrap: bootstrap.into(),
        motion_model: "constant_velocity".into(),
        depth_init: "warp".into(),
        huber: 0.5,
        ..FrontendParams::default()
    };
    street_run(p, capture, 40).0
}

/// `n` keyframes down the street with the oracle of reach `capture`: the Sim3 ATE of the
/// final keyframes and how many there are.
fn street_run(p: FrontendParams, capture: f32, n: u64) -> (f64, usize) {
    let mut f = Frontend::with_parts(
        p,
        Box::new(Oracle {
            street: true,
            capture,
            ..Oracle::room(1.0)
        }),
        Box::new(KernelBa),
    );
    let run = drive(&mut f, OUTPUTS, &inputs(n), true).unwrap();
    let kfs = final_keyframes(&run);
    let est: Vec<Vector3<f64>> = kfs.values().map(|p| Vector3::from(p.t)).collect();
    let gt: Vec<Vector3<f64>> = kfs
        .keys()
        .map(|&f| crate::tracking::synthetic::street_wc(f).t)
        .collect();
    (ate_sim3(&est, &gt).0, kfs.len())
}

#[test]
fn two_view_bootstrap_initialises_forward_motion_a_local_matcher_cannot() {
    let (reference, two_view) = (street_ate("none", 1.5), street_ate("two_view", 1.5));
    assert!(
        two_view < 0.1,
        "two-view bootstrap: ATE {two_view} over 31 units"
    );
    // Measured: reference 1.94, two-view 0.0011 (31 units of driving).
    assert!(
        reference > 0.5,
        "the reference start did not fail: ATE {reference}"
    );
    // With exact flow both start well.
    assert!(street_ate("two_view", f32::INFINITY) < 0.01);
}

/// The prediction params are checked by name when the actor is built.
#[test]
fn unknown_prediction_rules_are_refused() {
    let ctx = BuildCtx::default();
    for (key, bad) in [
        ("motion_model", "\"ballistic\""),
        ("depth_init", "\"zero\""),
        ("rotation_prior", "\"imu\""),
        ("huber", "-1.0"),
    ] {
        let table: toml::Table = toml::from_str(&format!("{key} = {bad}")).unwrap();
        let err = Frontend::build(&table, &ctx).err().expect("refused");
        assert_eq!(err.key.as_deref(), Some(key), "{err:?}");
    }
}

#[test]
fn kernel_ba_recovers_the_trajectory_too() {
    let mut f = Frontend::with_parts(
        FrontendParams::default(),
        Box::new(Oracle::room(1.0)),
        Box::new(KernelBa),
    );
    let run = drive(&mut f, OUTPUTS, &inputs(24), true).unwrap();
    let kfs = final_keyframes(&run);
    assert!(kfs.len() >= 8);
    let (rmse, _) = ate(&kfs, 1.0);
    assert!(rmse < 0.01, "ATE {rmse} m");
}

#[test]
fn snapshot_restore_continues_identically() {
    let all = inputs(22);
    let mut a = frontend(1.0, vec![]);
    let full = drive(&mut a, OUTPUTS, &all, true).unwrap();

    let mut b = frontend(1.0, vec![]);
    let first = drive(&mut b, OUTPUTS, &all[..16], false).unwrap();
    let snap = b.snapshot().unwrap();
    let mut c = frontend(1.0, vec![]);
    c.restore(&snap).unwrap();
    let rest = drive(&mut c, OUTPUTS, &all[16..], true).unwrap();
    let mut joined = first.emitted;
    joined.extend(rest.emitted);
    assert_eq!(joined, full.emitted);
    assert_eq!(c.snapshot().unwrap(), a.snapshot().unwrap());
    assert!(c.restore(&snap[..snap.len() / 2]).is_err());
}

#[test]
fn lost_keyframe_is_dropped_with_warning_and_propagated() {
    let mut f = frontend(1.0, vec![17]);
    let run = drive(&mut f, OUTPUTS, &inputs(24), true).unwrap();
    assert!(
        run.warnings
            .iter()
            .any(|w| w.contains("frame 17: tracking lost")),
        "{:?}",
        run.warnings
    );
    assert_eq!(f.state().lost, 1);
    let kfs = final_keyframes(&run);
    assert!(!kfs.contains_key(&17));
    let (rmse, _) = ate(&kfs, 1.0);
    assert!(rmse < 0.01, "ATE {rmse}");
}

#[test]
fn slow_motion_removes_redundant_keyframes_and_keeps_slots_whole() {
    let mut f = frontend(0.35, vec![]);
    let run = drive(&mut f, OUTPUTS, &inputs(40), true).unwrap();
    let st = f.state();
    assert!(st.removed > 0, "no keyframe removed at low speed");
    // Slots stay whole structs, in frame order, every field sized (spec 6.10 fix).
    let hw = st.grid.unwrap().hw();
    for w in st.slots.windows(2) {
        assert!(w[0].frame < w[1].frame);
    }
    for s in &st.slots {
        assert_eq!((s.disp.len(), s.eta.len()), (hw, hw));
    }
    for e in st.active.iter().chain(&st.inactive) {
        assert!(e.i < st.slots.len() && e.j < st.slots.len() && e.i != e.j);
    }
    let kfs = final_keyframes(&run);
    let (rmse, _) = ate(&kfs, 0.35);
    assert!(rmse < 0.01, "ATE {rmse}");
}

#[test]
fn removing_a_slot_moves_every_field_and_reindexes_edges() {
    let mut f = frontend(1.0, vec![]);
    drive(&mut f, OUTPUTS, &inputs(14), false).unwrap();
    let n = f.st.slots.len();
    let after = f.st.slots[n - 1].clone();
    let edges_before =
        f.st.active
            .iter()
            .filter(|e| e.i == n - 1 || e.j == n - 1)
            .count();
    f.remove_slot(n - 2);
    assert_eq!(f.st.slots[n - 2], after);
    let edges_after =
        f.st.active
            .iter()
            .filter(|e| e.i == n - 2 || e.j == n - 2)
            .count();
    assert!(edges_after <= edges_before && edges_after > 0);
    assert!(f.st.active.iter().all(|e| e.i < n - 1 && e.j < n - 1));
}

#[test]
fn short_stream_initialises_at_stop_and_bad_input_is_an_error() {
    let mut f = frontend(1.0, vec![]);
    let run = drive(&mut f, OUTPUTS, &inputs(6), true).unwrap();
    assert!(f.state().initialized);
    assert!(
        run.warnings
            .iter()
            .any(|w| w.contains("initialised on those"))
    );
    let kfs = final_keyframes(&run);
    assert!(kfs.len() >= 3);

    let mut g = frontend(1.0, vec![]);
    let bad = Message {
        meta: Default::default(),
        payload: Payload::Scalar(1.0),
    };
    assert!(drive(&mut g, OUTPUTS, &[("keyframes", bad)], false).is_err());
    let mut m = frame_msg(0);
    if let Payload::Frame(fr) = &mut m.payload {
        Arc::make_mut(fr).image.data.make_mut().pop();
    }
    let e = drive(&mut g, OUTPUTS, &[("keyframes", m)], false)
        .err()
        .unwrap();
    assert!(e.to_string().contains("bytes"), "{e}");
}

#[test]
fn two_keyframes_initialise_two_view_and_one_gives_a_clear_warning() {
    // A short clip whose motion filter kept only its first and last frame.
    let two = [("keyframes", frame_msg(0)), ("keyframes", frame_msg(3))];
    let mut f = frontend(1.0, vec![]);
    let run = drive(&mut f, OUTPUTS, &two, true).unwrap();
    assert!(f.state().initialized);
    let kfs = final_keyframes(&run);
    assert_eq!(kfs.keys().copied().collect::<Vec<_>>(), vec![0, 3]);
    // Monocular: only the direction of the baseline is observable; compare it to the truth.
    let est = Vector3::from(kfs[&3].t) - Vector3::from(kfs[&0].t);
    let gt = true_wc(3, 1.0).t - true_wc(0, 1.0).t;
    let cos = est.dot(&gt) / (est.norm() * gt.norm());
    assert!(
        cos > 0.99,
        "baseline direction off: cos {cos}, est {est:?}, gt {gt:?}"
    );
    assert!(
        run.warnings.iter().any(|w| w.contains("frames 0..=3")),
        "{:?}",
        run.warnings
    );

    let mut g = frontend(1.0, vec![]);
    let run = drive(&mut g, OUTPUTS, &two[..1], true).unwrap();
    assert!(!g.state().initialized);
    assert!(final_keyframes(&run).is_empty());
    assert!(
        run.warnings.iter().any(|w| w.contains("no trajectory")),
        "{:?}",
        run.warnings
    );
}

#[test]
fn params_defaults_and_unknown_flow() {
    let t: toml::Table = "flow = \"nope\"".parse().unwrap();
    let e = Frontend::build(&t, &BuildCtx::default()).err().unwrap();
    assert_eq!(e.key.as_deref(), Some("flow"));
    let t: toml::Table = "bogus = 1".parse().unwrap();
    assert!(Frontend::build(&t, &BuildCtx::default()).is_err());
    // Defaults: classical flow (kernels/flow) and kernels/ba.
    assert!(Frontend::build(&toml::Table::new(), &BuildCtx::default()).is_ok());
    let t: toml::Table = "ba = \"reference\"".parse().unwrap();
    assert!(Frontend::build(&t, &BuildCtx::default()).is_ok());
}

/// Keyframes, warnings and finished segments of a room run whose views before frame `cut` do
/// not overlap those from it on (a fast motion no matcher follows).
fn segment_run(
    reinit_after: usize,
    global_ba: &str,
    cut: u64,
    n: u64,
) -> (BTreeMap<u64, Pose>, Vec<String>, usize) {
    let p = FrontendParams {
        reinit_after,
        global_ba: global_ba.into(),
        global_fixed: 1,
        ..FrontendParams::default()
    };
    let mut f = Frontend::with_parts(
        p,
        Box::new(Oracle {
            cut: Some(cut),
            ..Oracle::room(1.0)
        }),
        Box::new(SchurBa::default()),
    );
    let run = drive(&mut f, OUTPUTS, &inputs(n), true).unwrap();
    (
        final_keyframes(&run),
        run.warnings,
        f.state().seg.done.len(),
    )
}

fn keyframes_from(kfs: &BTreeMap<u64, Pose>, from: u64) -> BTreeMap<u64, Pose> {
    kfs.range(from..).map(|(f, p)| (*f, *p)).collect()
}

/// After a cut, relocalisation against the last good keyframe can never succeed: without
/// re-initialisation every later keyframe is lost and the rest of the run holds one pose. With
/// it, a second segment is initialised on the keyframes after the cut, tracks the rest exactly
/// (up to its own Sim3), is placed at the last good keyframe, and the summary says so.
#[test]
fn lost_tracking_starts_a_new_map_segment_that_tracks_the_rest() {
    let (kfs0, w0, done0) = segment_run(0, "none", 20, 60);
    assert_eq!(done0, 0);
    assert!(keyframes_from(&kfs0, 20).is_empty(), "{kfs0:?}");
    assert!(
        w0.iter()
            .any(|w| w.contains("tracking lost on 40 keyframes")),
        "{w0:?}"
    );

    let (kfs, w, done) = segment_run(4, "none", 20, 60);
    assert_eq!(done, 1, "{w:?}");
    let seg2 = keyframes_from(&kfs, 20);
    assert!(seg2.len() >= 10, "{seg2:?}");
    assert!(*seg2.keys().next().unwrap() >= 24, "{seg2:?}");
    let (rmse, _) = ate(&seg2, 1.0);
    assert!(rmse < 1e-3, "second segment ATE {rmse}");
    let first = kfs.range(..20).next_back().unwrap().1;
    let placed = seg2.values().next().unwrap();
    assert_eq!(first.t, placed.t, "placed at the last good keyframe's pose");
    for line in [
        "frame 23: tracking lost on 4 keyframes in a row: map segment 2 starts (segment 1 ends at frame 19",
        "map segment 2 initialised on frames 24..=",
        "2 map segments after lost tracking: frames 0-19 (",
    ] {
        assert!(w.iter().any(|x| x.contains(line)), "no `{line}` in {w:?}");
    }
}

/// The global BA adjusts each segment on its own and emits both.
#[test]
fn global_ba_adjusts_each_segment_on_its_own() {
    let (kfs, w, done) = segment_run(4, "end", 20, 60);
    assert_eq!(done, 1);
    for line in ["segment 1: global BA over", "segment 2: global BA over"] {
        assert!(w.iter().any(|x| x.contains(line)), "no `{line}` in {w:?}");
    }
    let (before, _) = ate(&kfs.range(..20).map(|(f, p)| (*f, *p)).collect(), 1.0);
    let (after, _) = ate(&keyframes_from(&kfs, 20), 1.0);
    assert!(before < 1e-3 && after < 1e-3, "ATE {before} / {after}");
}
