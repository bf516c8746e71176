//! PLY round trip in the INRIA layout and errors on bad files.
#![allow(clippy::needless_range_loop)]

mod common;

use hislam_splat::ply::{decode_ply, encode_ply};

#[test]
fn ply_round_trip() {
    let cam = common::camera(32, 24);
    let mut g = common::random_scene(5, 57, &cam, 0.5, 3.0, 0.02);
    for (i, a) in g.anchors.iter_mut().enumerate() {
        *a = i as u32 * 3;
    }
    let bytes = encode_ply(&g, true).unwrap();
    let text = String::from_utf8_lossy(&bytes[..600]);
    assert!(text.starts_with(
        "ply\nformat binary_little_endian 1.0\nelement vertex 57\nproperty float x\n"
    ));
    assert!(
        text.contains("property float f_dc_0\n")
            && text.contains("property float rot_3\nproperty uint anchor\nend_header\n")
    );
    let back = decode_ply(&bytes).unwrap();
    assert_eq!(back.means, g.means);
    assert_eq!(back.rotations, g.rotations);
    assert_eq!(back.log_scales, g.log_scales);
    assert_eq!(back.opacity_logits, g.opacity_logits);
    assert_eq!(back.anchors, g.anchors);
    for (a, b) in back.colors.iter().flatten().zip(g.colors.iter().flatten()) {
        assert!((a - b).abs() < 1e-6);
    }
    // Without anchors: 17 floats per vertex, anchors read back as 0.
    let bytes = encode_ply(&g, false).unwrap();
    let hdr_end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    assert_eq!(bytes.len() - hdr_end, 57 * 17 * 4);
    assert!(decode_ply(&bytes).unwrap().anchors.iter().all(|a| *a == 0));
}

#[test]
fn ply_bad_files_are_errors() {
    let cam = common::camera(32, 24);
    let g = common::random_scene(5, 4, &cam, 0.5, 3.0, 0.02);
    let good = encode_ply(&g, false).unwrap();
    let err = |b: &[u8]| decode_ply(b).unwrap_err().to_string();
    assert!(err(&good[..good.len() - 3]).contains("truncated"));
    assert!(err(b"hello").contains("end_header"));
    assert!(
        err(b"ply\nformat ascii 1.0\nelement vertex 1\nend_header\n")
            .contains("binary_little_endian")
    );
    let s = String::from_utf8_lossy(&good).replace("property float rot_3\n", "");
    assert!(err(s.as_bytes()).contains("rot_3") || err(s.as_bytes()).contains("truncated"));
    assert!(err(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999999999999999\nend_header\n").contains("vertex count"));
    assert!(err(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n\0\0\0\0").contains("missing vertex property `y`"));
    // Random garbage never panics.
    let mut x: u64 = 1;
    for _ in 0..200 {
        let mut b = good.clone();
        for _ in 0..8 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let i = (x >> 33) as usize % b.len();
            b[i] = (x >> 13) as u8;
        }
        let _ = decode_ply(&b);
    }
}
