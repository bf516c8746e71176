//! Tests of `map.update`: input-order independence, missing frames, params.
use std::collections::VecDeque;

use hislam_msgs::{Camera, GaussianMap, ImageF32, Pose};
use hislam_runtime::Emitted;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::map::adam::{MapAdam, MapAdamParams};
use crate::map::deform::MapDeform;
use crate::tracking::synthetic::textured;

fn meta(frame: u64) -> Meta {
    Meta {
        seq: 0,
        frame,
        stamp_ns: frame as i64 * 33_000_000,
    }
}

fn frame(k: u64) -> Message {
    Message {
        meta: meta(k),
        payload: Payload::Frame(textured(0.6 * k as f64, 0.0, 1.0)),
    }
}

/// Keyframe estimate of frame `k`: a camera moving along x, version `v` slightly off.
fn keyframe(k: u64, v: u32, status: KeyframeStatus) -> Message {
    let cam = textured(0.0, 0.0, 1.0).camera.clone();
    let (gw, gh) = (cam.width / 8, cam.height / 8);
    let kf = Keyframe {
        pose: Pose {
            t: [0.01 * k as f64 + 0.001 * v as f64, 0.0, 0.0],
            q: [0.0, 0.0, 0.0, 1.0],
        },
        inv_depth: ImageF32 {
            width: gw,
            height: gh,
            data: vec![0.5 + 0.01 * v as f32; (gw * gh) as usize].into(),
        },
        camera: Camera {
            width: gw,
            height: gh,
            fx: cam.fx / 8.0,
            fy: cam.fy / 8.0,
            cx: cam.cx / 8.0,
            cy: cam.cy / 8.0,
            distortion: vec![],
        },
        status,
    };
    Message {
        meta: meta(k),
        payload: Payload::Keyframe(Arc::new(kf)),
    }
}

fn params() -> MapUpdateParams {
    MapUpdateParams {
        downscale: 4.0,
        init_iters: 8,
        iters: 3,
        refine_iters: 5,
        downsample: 4,
        downsample_first: 2,
        views_per_iter: 2,
        densify_every: 4,
        densify_offset: 1,
        ..MapUpdateParams::default()
    }
}

/// Runs `map.update` with `map.adam` and `map.deform` wired by hand on `inputs` (in this
/// order; replies are delivered before the next input, or with `late` after all inputs
/// queued so far), then flushes. Returns every output (requests included) and the warnings.
fn drive(inputs: Vec<(&'static str, Message)>, late: bool) -> (Vec<Emitted>, Vec<String>) {
    drive_with(params(), inputs, late)
}

fn drive_with(
    p: MapUpdateParams,
    inputs: Vec<(&'static str, Message)>,
    late: bool,
) -> (Vec<Emitted>, Vec<String>) {
    drive_connected(p, inputs, late, None)
}

/// [`drive_with`] with `map.update`'s outputs consumed as `connected` says (`None`: all).
fn drive_connected(
    p: MapUpdateParams,
    inputs: Vec<(&'static str, Message)>,
    late: bool,
    connected: Option<&[bool]>,
) -> (Vec<Emitted>, Vec<String>) {
    let mut map = MapUpdate::new(p);
    let mut adam = MapAdam::new(MapAdamParams::default());
    let mut deform = MapDeform;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (mut out, mut warnings) = (Vec::new(), Vec::new());
    let port = |name: &str| OUTPUTS.iter().position(|p| p.name == name).unwrap();
    let mut queue: VecDeque<(&str, Message)> = inputs.into();
    let mut flushed = false;
    loop {
        let (p, m) = match queue.pop_front() {
            Some(x) => x,
            None if !flushed => {
                flushed = true;
                ("<flush>", frame(0))
            }
            None => break,
        };
        let mut em = Vec::new();
        {
            let mut ctx = Ctx::new("map", OUTPUTS, &mut em, &mut rng, &mut warnings);
            if let Some(c) = connected {
                ctx = ctx.with_connected(c);
            }
            if p == "<flush>" {
                map.flush(&mut ctx).unwrap();
            } else {
                map.step(p, &m, &mut ctx).unwrap();
            }
        }
        for e in em {
            let msg = Message {
                meta: meta(e.frame),
                payload: e.payload.clone(),
            };
            out.push(e.clone());
            let (mut rem, mut r2, mut w2) = (Vec::new(), ChaCha8Rng::seed_from_u64(1), Vec::new());
            if e.port == port("adam_requests") {
                let mut c = Ctx::new(
                    "adam",
                    crate::map::adam::OUTPUTS,
                    &mut rem,
                    &mut r2,
                    &mut w2,
                );
                adam.step("requests", &msg, &mut c).unwrap();
                for r in rem {
                    push(
                        &mut queue,
                        late,
                        (
                            "adam_replies",
                            Message {
                                meta: meta(r.frame),
                                payload: r.payload,
                            },
                        ),
                    );
                }
            } else if e.port == port("deform_requests") {
                let mut c = Ctx::new(
                    "deform",
                    crate::map::deform::OUTPUTS,
                    &mut rem,
                    &mut r2,
                    &mut w2,
                );
                deform.step("requests", &msg, &mut c).unwrap();
                for r in rem {
                    push(
                        &mut queue,
                        late,
                        (
                            "deform_replies",
                            Message {
                                meta: meta(r.frame),
                                payload: r.payload,
                            },
                        ),
                    );
                }
            }
        }
    }
    assert!(!map.awaiting_feedback());
    (out, warnings)
}

fn push(q: &mut VecDeque<(&'static str, Message)>, late: bool, m: (&'static str, Message)) {
    if late {
        q.push_back(m)
    } else {
        q.push_front(m)
    }
}

/// Keyframes 0, 3, ..., 18; after each, an update of the keyframe three before it (already in
/// the map from keyframe 9 on); keyframe 9 is removed right after it came.
fn keyframe_stream() -> Vec<Message> {
    let mut v = Vec::new();
    for k in (0..=18).step_by(3) {
        v.push(keyframe(k, 0, KeyframeStatus::Active));
        if k >= 9 && k - 9 != 9 {
            v.push(keyframe(k - 9, 1, KeyframeStatus::Active));
        }
        if k == 9 {
            v.push(keyframe(9, 0, KeyframeStatus::Removed));
        }
    }
    v
}

#[test]
fn outputs_do_not_depend_on_how_keyframes_and_frames_interleave() {
    let frames: Vec<Message> = (0..20).map(frame).collect();
    // Frames first, then every keyframe message.
    let mut a: Vec<(&str, Message)> = frames.iter().map(|f| ("frames", f.clone())).collect();
    a.extend(keyframe_stream().into_iter().map(|k| ("keyframes", k)));
    // Each keyframe message before its frame where possible (the actor must wait).
    let mut b: Vec<(&str, Message)> = Vec::new();
    let mut next_frame = 0;
    for k in keyframe_stream() {
        b.push(("keyframes", k.clone()));
        while next_frame <= k.meta.frame {
            b.push(("frames", frames[next_frame as usize].clone()));
            next_frame += 1;
        }
    }
    b.extend(
        frames[next_frame as usize..]
            .iter()
            .map(|f| ("frames", f.clone())),
    );
    let (oa, wa) = drive(a, false);
    let (ob, wb) = drive(b, true);
    // Each output port is its own stream: compare them port by port.
    for (p, spec) in OUTPUTS.iter().enumerate() {
        let pa: Vec<&Emitted> = oa.iter().filter(|e| e.port == p).collect();
        let pb: Vec<&Emitted> = ob.iter().filter(|e| e.port == p).collect();
        assert_eq!(
            pa.len(),
            pb.len(),
            "port {}: message counts differ",
            spec.name
        );
        if let Some(i) = (0..pa.len()).find(|&i| pa[i] != pb[i]) {
            panic!(
                "port {}: message {i} depends on the interleaving (frames {} / {})",
                spec.name, pa[i].frame, pb[i].frame
            );
        }
    }
    assert_eq!(wa, wb);
    // The map holds the keyframes that were not removed, with trained Gaussians.
    let map_port = OUTPUTS.iter().position(|p| p.name == "map").unwrap();
    let maps: Vec<&Emitted> = oa.iter().filter(|e| e.port == map_port).collect();
    assert_eq!(maps.len(), 1);
    let Payload::GaussianMap(m) = &maps[0].payload else {
        panic!("not a map")
    };
    let frames_in: Vec<u64> = m.keyframes.iter().map(|k| k.frame).collect();
    assert_eq!(frames_in, [0, 3, 6, 12, 15, 18]);
    assert!(!m.gaussians.anchors.is_empty());
    assert!(
        m.gaussians
            .anchors
            .iter()
            .all(|a| frames_in.contains(&(*a as u64)))
    );
    assert!(
        wa.iter().any(|w| w.starts_with("map: 6 keyframes")),
        "{wa:?}"
    );
    // Where `map_progress` is consumed: the map after each keyframe's mapping iterations, one
    // more keyframe each time, before the end's refinement.
    let progress_port = OUTPUTS
        .iter()
        .position(|p| p.name == "map_progress")
        .unwrap();
    let progress: Vec<&GaussianMap> = oa
        .iter()
        .filter(|e| e.port == progress_port)
        .map(|e| match &e.payload {
            Payload::GaussianMap(m) => &**m,
            _ => panic!("not a map"),
        })
        .collect();
    let sizes: Vec<usize> = progress.iter().map(|m| m.keyframes.len()).collect();
    assert_eq!(sizes, [1, 2, 3, 4, 5, 6]);
    assert!(progress.iter().all(|m| !m.gaussians.anchors.is_empty()));
    assert_ne!(
        progress[5].gaussians, m.gaussians,
        "the refinement moved nothing"
    );
    // Where nothing consumes it, it is not built, and nothing else changes.
    let mut connected = vec![true; OUTPUTS.len()];
    connected[progress_port] = false;
    let (oc, wc) = drive_connected(
        params(),
        frames
            .iter()
            .map(|f| ("frames", f.clone()))
            .chain(keyframe_stream().into_iter().map(|k| ("keyframes", k)))
            .collect(),
        false,
        Some(&connected),
    );
    let without: Vec<&Emitted> = oa.iter().filter(|e| e.port != progress_port).collect();
    assert_eq!(oc.iter().collect::<Vec<_>>(), without);
    assert_eq!(wc, wa);
}

#[test]
fn a_keyframe_without_its_frame_is_named_and_skipped() {
    let mut inputs: Vec<(&str, Message)> = (0..5).map(|k| ("frames", frame(k))).collect();
    inputs.push(("keyframes", keyframe(0, 0, KeyframeStatus::Active)));
    inputs.push(("keyframes", keyframe(3, 0, KeyframeStatus::Active)));
    inputs.push(("keyframes", keyframe(40, 0, KeyframeStatus::Active)));
    let (_, w) = drive(inputs, true);
    assert!(
        w.iter().any(|w| w.contains("keyframe 40 has no frame")),
        "{w:?}"
    );
    assert!(w.iter().any(|w| w.starts_with("map: 2 keyframes")), "{w:?}");
}

#[test]
fn bad_params_are_refused_with_their_key() {
    for (k, v) in [
        ("downscale", "0.5"),
        ("seed_scale", "\"huge\""),
        ("densify_offset", "200"),
        ("optimizer", "\"sgd\""),
        ("lambda_depth", "-1.0"),
        ("normal_target", "\"prior\""),
        ("threads", "0"),
        ("threads", "65"),
    ] {
        let t: toml::Table = toml::from_str(&format!("{k} = {v}")).unwrap();
        let Err(e) = MapUpdate::build(&t, &BuildCtx::default()) else {
            panic!("{k} = {v} accepted");
        };
        assert_eq!(e.key.as_deref(), Some(k), "{e}");
    }
}

/// `normal_target = "depth"`: the view's normal target is its tracked depth's normals (a
/// fronto-parallel plane: `(0, 0, -1)` inside the border); `"none"`: no target.
#[test]
fn normal_target_from_the_tracked_depth() {
    let Payload::Keyframe(kf) = keyframe(0, 0, KeyframeStatus::Active).payload else {
        unreachable!()
    };
    let Payload::Frame(fr) = frame(0).payload else {
        unreachable!()
    };
    let m = MapUpdate::new(params());
    assert!(m.view_of(&kf, &fr, 0).unwrap().normal_prior.is_none());
    let m = MapUpdate::new(MapUpdateParams {
        normal_target: "depth".into(),
        ..params()
    });
    let v = m.view_of(&kf, &fr, 0).unwrap();
    let n = v.normal_prior.expect("a normal target");
    let (w, h) = (v.camera.width as usize, v.camera.height as usize);
    assert_eq!(n.len(), 3 * w * h);
    let c = 3 * ((h / 2) * w + w / 2);
    assert!(
        n[c].abs() < 1e-3 && n[c + 1].abs() < 1e-3 && (n[c + 2] + 1.0).abs() < 1e-3,
        "{:?}",
        &n[c..c + 3]
    );
}

/// The 20 frames, then [`keyframe_stream`].
fn frames_then_keyframes() -> Vec<(&'static str, Message)> {
    let mut inputs: Vec<(&str, Message)> = (0..20).map(|k| ("frames", frame(k))).collect();
    inputs.extend(keyframe_stream().into_iter().map(|k| ("keyframes", k)));
    inputs
}

#[test]
fn in_process_optimiser_and_deformation_give_the_actors_results() {
    let inputs = frames_then_keyframes();
    let (actors, wa) = drive(inputs.clone(), false);
    let kernel = MapUpdateParams {
        optimizer: "kernel".into(),
        deform: "kernel".into(),
        ..params()
    };
    let (inline, wi) = drive_with(kernel, inputs, false);
    let port = |n: &str| OUTPUTS.iter().position(|p| p.name == n).unwrap();
    for name in ["keyframes", "map"] {
        let a: Vec<&Emitted> = actors.iter().filter(|e| e.port == port(name)).collect();
        let b: Vec<&Emitted> = inline.iter().filter(|e| e.port == port(name)).collect();
        assert!(a == b, "port {name} differs between actor and kernel mode");
    }
    assert!(inline.iter().all(|e| e.port != port("adam_requests")));
    assert!(inline.iter().all(|e| e.port != port("deform_requests")));
    assert!(actors.iter().any(|e| e.port == port("deform_requests")));
    assert_eq!(wa, wi);
}

/// `threads` only changes the speed: the map, its keyframes and every request are the same bytes
/// with the kernels' work split over 3 runtime workers as on the actor's thread alone.
#[test]
fn worker_threads_do_not_change_the_map() {
    let inputs = frames_then_keyframes();
    let (one, w1) = drive(inputs.clone(), false);
    let three = MapUpdateParams {
        threads: 3,
        ..params()
    };
    let (many, w3) = drive_with(three, inputs, false);
    let port = |n: &str| OUTPUTS.iter().position(|p| p.name == n).unwrap();
    assert!(one.iter().any(|e| e.port == port("map")));
    assert!(one == many, "the outputs differ between 1 and 3 threads");
    assert_eq!(w1, w3);
}

#[test]
fn a_late_new_keyframe_does_not_hold_up_the_others() {
    // Keyframe 2 comes after keyframe 6: its frame is gone; it is named, the rest is mapped.
    let mut inputs: Vec<(&str, Message)> = (0..20).map(|k| ("frames", frame(k))).collect();
    for k in [0, 3, 6] {
        inputs.push(("keyframes", keyframe(k, 0, KeyframeStatus::Active)));
    }
    inputs.push(("keyframes", keyframe(2, 0, KeyframeStatus::Active)));
    for k in [9, 12, 15] {
        inputs.push(("keyframes", keyframe(k, 0, KeyframeStatus::Active)));
    }
    let (_, w) = drive(inputs, false);
    assert!(w.iter().any(|w| w.contains("keyframe 2")), "{w:?}");
    assert!(w.iter().any(|w| w.starts_with("map: 6 keyframes")), "{w:?}");
}

fn without_depth(k: u64) -> Message {
    let Payload::Keyframe(kf) = keyframe(k, 0, KeyframeStatus::Active).payload else {
        unreachable!()
    };
    let mut kf = (*kf).clone();
    kf.inv_depth.data = vec![0.0; kf.inv_depth.data.len()].into();
    Message {
        meta: meta(k),
        payload: Payload::Keyframe(Arc::new(kf)),
    }
}

#[test]
fn a_keyframe_without_depth_is_named() {
    let mut inputs: Vec<(&str, Message)> = (0..12).map(|k| ("frames", frame(k))).collect();
    inputs.push(("keyframes", keyframe(0, 0, KeyframeStatus::Active)));
    inputs.push(("keyframes", without_depth(2)));
    for k in [4, 6, 8] {
        inputs.push(("keyframes", keyframe(k, 0, KeyframeStatus::Active)));
    }
    let (_, w) = drive(inputs, false);
    assert!(
        w.iter()
            .any(|w| w.contains("keyframe 2 has no valid tracked depth")),
        "{w:?}"
    );
    assert!(w.iter().any(|w| w.starts_with("map: 5 keyframes")), "{w:?}");
}

#[test]
fn a_non_finite_step_is_rejected_and_named() {
    let mut map = MapUpdate::new(params());
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut warnings = Vec::new();
    let mut em = Vec::new();
    let mut inputs: Vec<(&str, Message)> = (0..8).map(|k| ("frames", frame(k))).collect();
    for k in [0, 2, 4, 6] {
        inputs.push(("keyframes", keyframe(k, 0, KeyframeStatus::Active)));
    }
    for (port, m) in inputs {
        let mut ctx = Ctx::new("map", OUTPUTS, &mut em, &mut rng, &mut warnings);
        map.step(port, &m, &mut ctx).unwrap();
    }
    // Keyframe 0 joined: its first iteration waits for a step; answer it with a NaN.
    let Phase::Iterate { id, .. } = map.st.phase else {
        panic!("no iteration outstanding: {:?}", map.st.phase)
    };
    let n = map.st.map.gaussians.len();
    assert!(n > 0);
    let before = map.st.map.gaussians.clone();
    let mut bad = hislam_splat::GaussianStep::zeros(n);
    bad.means[0][1] = f32::NAN;
    bad.colors[1][0] = 0.25;
    let reply = MapAdamReply {
        id,
        step: crate::map::params_from_step(&bad),
        camera: None,
    };
    let mut ctx = Ctx::new("map", OUTPUTS, &mut em, &mut rng, &mut warnings);
    let msg = Message {
        meta: meta(6),
        payload: Payload::MapAdamReply(Arc::new(reply)),
    };
    map.step("adam_replies", &msg, &mut ctx).unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("iteration 0 (keyframe 0)")
                && w.contains("1 non-finite values rejected")),
        "{warnings:?}"
    );
    assert_eq!(
        map.st.map.gaussians.means, before.means,
        "the whole step is rejected"
    );
    assert_eq!(map.st.map.gaussians.colors, before.colors);
    assert!(
        matches!(map.st.phase, Phase::Iterate { .. }),
        "the run goes on"
    );
}

/// A keyframe older than the newest one (the frontend's post-keyframe, inserted at the end of
/// stream) joins the map with its `post_frames` image, whether that image comes before or after
/// its keyframe message; without it the keyframe is named and not mapped.
#[test]
fn a_late_keyframe_joins_with_its_post_frame_in_either_order() {
    let base = || {
        let mut v: Vec<(&str, Message)> = (0..10).map(|k| ("frames", frame(k))).collect();
        for k in [0, 3, 6, 9] {
            v.push(("keyframes", keyframe(k, 0, KeyframeStatus::Active)));
        }
        v
    };
    let mut image_first = base();
    image_first.push(("post_frames", frame(4)));
    image_first.push(("keyframes", keyframe(4, 0, KeyframeStatus::Active)));
    let mut image_after = base();
    image_after.push(("keyframes", keyframe(4, 0, KeyframeStatus::Active)));
    image_after.push(("post_frames", frame(4)));
    let (oa, wa) = drive(image_first, true);
    let (ob, wb) = drive(image_after, true);
    assert!(
        wa.iter().any(|w| w.starts_with("map: 5 keyframes")),
        "{wa:?}"
    );
    // The keyframes pass-through follows the input order; everything else is the same.
    let kf_port = OUTPUTS.iter().position(|p| p.name == "keyframes").unwrap();
    let strip = |o: &[Emitted]| -> Vec<String> {
        o.iter()
            .filter(|e| e.port != kf_port)
            .map(|e| format!("{} {} {:?}", e.port, e.frame, e.payload))
            .collect()
    };
    assert_eq!(strip(&oa), strip(&ob));
    assert_eq!(wa, wb);

    let mut no_image = base();
    no_image.push(("keyframes", keyframe(4, 0, KeyframeStatus::Active)));
    let (_, w) = drive(no_image, true);
    assert!(
        w.iter()
            .any(|w| w.contains("keyframe 4 came after newer keyframes")),
        "{w:?}"
    );
    assert!(w.iter().any(|w| w.starts_with("map: 4 keyframes")), "{w:?}");
}
