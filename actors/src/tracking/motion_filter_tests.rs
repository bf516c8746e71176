use hislam_msgs::{ImageRgb8, Meta};

use super::*;
use crate::tracking::synthetic::{camera, drive};

/// A smooth texture shifted right by `sx` and down by `sy` full-resolution pixels.
fn textured(k: u64, sx: f64, sy: f64, flat: bool) -> Message {
    let (w, h) = (320usize, 240usize);
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f64 - sx, y as f64 - sy);
            let v = if flat {
                100.0
            } else {
                128.0
                    + 50.0 * (xf * 0.05 + yf * 0.02).sin()
                    + 40.0 * (yf * 0.07 - xf * 0.03).sin()
                    + 25.0 * (0.09 * xf + 0.11 * yf).cos()
            };
            let b = v.clamp(0.0, 255.0) as u8;
            data.extend_from_slice(&[b, b, b]);
        }
    }
    Message {
        meta: Meta {
            seq: k,
            frame: k,
            stamp_ns: k as i64,
        },
        payload: Payload::Frame(Arc::new(Frame {
            image: ImageRgb8 {
                width: w as u32,
                height: h as u32,
                data: data.into(),
            },
            camera: camera(),
        })),
    }
}

fn gray(m: &Message) -> Gray {
    match &m.payload {
        Payload::Frame(f) => coarse_gray(f),
        _ => unreachable!(),
    }
}

/// The synthetic sine textures have no detail finer than the coarse grid: by the sharpness
/// measure they look like heavy blur, so these tests switch the blur test off.
fn smooth() -> MotionFilterParams {
    MotionFilterParams {
        min_sharpness: 0.0,
        ..MotionFilterParams::default()
    }
}

/// The integer floor and the padded sampler give `f32::floor` and `Gray::sample` bit for bit,
/// inside, near and far outside the image, at -0.0, integers, and huge or non-finite values.
#[test]
fn padded_sampler_matches_gray_sample_bit_for_bit() {
    let g = gray(&textured(3, 1.5, -2.0, false));
    let sb = PaddedSampler::new(&g, 3);
    let mut s = 12345u32;
    let mut rnd = || {
        s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (s >> 8) as f32 / (1u32 << 24) as f32
    };
    let mut xs: Vec<f32> = vec![
        0.0,
        -0.0,
        -1e-30,
        1e-30,
        -0.5,
        -1.0,
        -3.0,
        -3.000_001,
        -4.0,
        2.0,
        8_388_607.5,
        8_388_608.0,
        -8_388_609.0,
        1e30,
        -1e30,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        (g.w - 1) as f32,
        g.w as f32 + 1.999,
        g.w as f32 + 2.0,
    ];
    for _ in 0..4000 {
        xs.push((rnd() - 0.2) * 1.4 * g.w as f32);
    }
    for &x in &xs {
        if let Some((f, i)) = floor_small(x) {
            assert_eq!(f.to_bits(), x.floor().to_bits(), "{x}");
            assert_eq!(i, x.floor() as isize, "{x}");
        } else {
            assert!(x.is_nan() || x.abs() >= 8_388_608.0, "{x}");
        }
    }
    // `Gray::sample` itself overflows `isize` (debug builds panic) on huge coordinates.
    xs.retain(|x| x.is_nan() || x.abs() <= 1e15);
    for (n, &x) in xs.iter().enumerate() {
        let y = xs[(n * 7 + 3) % xs.len()] * g.h as f32 / g.w as f32;
        for (u, v) in [(x, y), (y, x), (x, x * 0.5)] {
            assert_eq!(
                sb.sample(u, v).to_bits(),
                g.sample(u, v).to_bits(),
                "{u} {v}"
            );
        }
    }
    // Windows (radius 0 to 8: the last takes the per-sample path) at every pixel, with
    // displacements that keep them inside, push them across the padded border, or are huge.
    let mut seen = 0usize;
    for r in [0isize, 1, 2, 3, 8] {
        for y in 0..g.h {
            for x in 0..g.w {
                let n = (y * g.w + x) * 7 % xs.len();
                let f = [xs[n] * 0.1, xs[(n + 5) % xs.len()] * 0.07];
                let mut got = Vec::new();
                sb.window(x, y, r, f, |dx, dy, s| got.push((dx, dy, s.to_bits())));
                let mut want = Vec::new();
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (u, v) = (
                            (x as isize + dx) as f32 + f[0],
                            (y as isize + dy) as f32 + f[1],
                        );
                        want.push((dx, dy, g.sample(u, v).to_bits()));
                    }
                }
                assert_eq!(got, want, "{x} {y} {r} {f:?}");
                seen += got.len();
            }
        }
    }
    assert!(seen > 0);
}

/// The precomputed-gradient LK gives the reference's bits (real frames and a shift).
#[test]
fn mean_flow_matches_the_reference_bit_for_bit() {
    let pairs = [(0, 1.0, 0.5), (1, 7.3, -3.1), (2, -12.0, 9.0)];
    for (k, sx, sy) in pairs {
        let a = gray(&textured(k, 0.0, 0.0, false));
        let b = gray(&textured(k + 1, sx, sy, false));
        for (levels, iters, radius) in [(3, 6, 2), (2, 4, 1), (1, 8, 3)] {
            let fast = mean_flow(&a, &b, levels, iters, radius);
            let slow = mean_flow_reference(&a, &b, levels, iters, radius);
            assert_eq!(
                fast.0.to_bits(),
                slow.0.to_bits(),
                "{sx} {sy} {levels} {radius}"
            );
            assert_eq!(fast.1, slow.1);
            assert!(fast.1 > 0 || radius == 3);
        }
    }
}

#[test]
fn coarse_lk_recovers_a_known_shift() {
    let a = gray(&textured(0, 0.0, 0.0, false));
    for (sx, sy) in [(8.0, 0.0), (16.0, -8.0), (28.0, 12.0)] {
        let b = gray(&textured(1, sx, sy, false));
        let (m, n) = mean_flow(&a, &b, 3, 8, 2);
        let want = (sx * sx + sy * sy).sqrt() / 8.0;
        assert!(n > 500, "{n} well-conditioned pixels");
        assert!(
            (m - want).abs() < 0.25 * want.max(1.0),
            "shift ({sx},{sy}): {m} vs {want}"
        );
    }
    let flat = gray(&textured(2, 0.0, 0.0, true));
    assert_eq!(mean_flow(&flat, &flat, 3, 8, 2), (0.0, 0));
}

#[test]
fn keyframes_every_few_frames_last_at_stop_and_snapshot() {
    const OUT: &[PortSpec] = OUTPUTS;
    // 1 coarse px (8 full px) per frame; threshold 2.4 -> a keyframe every 3 frames.
    let frames: Vec<(&str, Message)> = (0..11u64)
        .map(|k| ("frames", textured(k, 8.0 * k as f64, 0.0, false)))
        .collect();
    let mut mf = MotionFilter::new(smooth());
    let run = drive(&mut mf, OUT, &frames, true).unwrap();
    let kf: Vec<u64> = run
        .emitted
        .iter()
        .filter(|e| e.port == 0)
        .map(|e| e.frame)
        .collect();
    assert_eq!(kf, vec![0, 3, 6, 9, 10], "keyframes {kf:?}");
    let motion: Vec<f64> = run
        .emitted
        .iter()
        .filter_map(|e| match e.payload {
            Payload::Scalar(s) if e.port == 1 => Some(s),
            _ => None,
        })
        .collect();
    assert_eq!(motion.len(), 11);
    assert!((motion[1] - 1.0).abs() < 0.25, "{motion:?}");

    // Snapshot mid-stream and continue: same outputs.
    let mut a = MotionFilter::new(smooth());
    let r1 = drive(&mut a, OUT, &frames[..5], false).unwrap();
    let mut b = MotionFilter::new(smooth());
    b.restore(&a.snapshot().unwrap()).unwrap();
    let r2 = drive(&mut b, OUT, &frames[5..], true).unwrap();
    let mut joined = r1.emitted;
    joined.extend(r2.emitted);
    assert_eq!(joined, run.emitted);
}

#[test]
fn textureless_frames_give_no_keyframe_and_bad_input_errors() {
    let frames: Vec<(&str, Message)> = (0..4u64)
        .map(|k| ("frames", textured(k, 0.0, 0.0, true)))
        .collect();
    // Textureless frames are never keyframes, not even the first or the last one, and the
    // run of them is named in a warning.
    let mut mf = MotionFilter::new(MotionFilterParams::default());
    let run = drive(&mut mf, OUTPUTS, &frames, true).unwrap();
    let kf: Vec<u64> = run
        .emitted
        .iter()
        .filter(|e| e.port == 0)
        .map(|e| e.frame)
        .collect();
    assert_eq!(kf, Vec::<u64>::new());
    assert!(
        run.warnings
            .iter()
            .any(|w| w.starts_with("frames 0-3: 4 unusable frames (textureless 4")),
        "{:?}",
        run.warnings
    );
    // Textured frames after them: the first one becomes the first keyframe.
    let mut mf = MotionFilter::new(smooth());
    let mut seq = frames.clone();
    seq.extend((4..6u64).map(|k| ("frames", textured(k, 8.0 * k as f64, 0.0, false))));
    let run = drive(&mut mf, OUTPUTS, &seq, true).unwrap();
    let kf: Vec<u64> = run
        .emitted
        .iter()
        .filter(|e| e.port == 0)
        .map(|e| e.frame)
        .collect();
    assert_eq!(kf, vec![4, 5]);
    let mut bad = textured(0, 0.0, 0.0, false);
    if let Payload::Frame(f) = &mut bad.payload {
        Arc::make_mut(f).image.width = 10;
    }
    assert!(drive(&mut mf, OUTPUTS, &[("frames", bad)], false).is_err());
    let t: toml::Table = "thresh = -1.0".parse().unwrap();
    assert!(MotionFilter::build(&t, &BuildCtx::default()).is_err());
}
