//! Compares the kernels with reference outputs of OpenCV 5.1 (`cv2.resize` INTER_LINEAR and
//! `cv2.undistort`), generated once by `fixtures/make_fixtures.py`. The inputs are integer formulas
//! recomputed here, so the fixtures hold only outputs.

use hislam_image::{Distortion, Intrinsics, UndistortMap, resize_bilinear_f32, resize_bilinear_u8};

fn fixture(name: &str) -> (usize, usize, usize, Vec<f64>) {
    let path = format!("{}/tests/fixtures/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let mut lines = text.lines();
    let head: Vec<usize> = lines
        .next()
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    let vals: Vec<f64> = lines.map(|l| l.trim().parse().unwrap()).collect();
    assert_eq!(vals.len(), head[0] * head[1] * head[2], "{path}");
    (head[0], head[1], head[2], vals)
}

fn hash_pattern(w: usize, h: usize, c: usize) -> Vec<u8> {
    let mut v = Vec::new();
    for y in 0..h {
        for x in 0..w {
            for k in 0..c {
                v.push(((x * 37 + y * 91 + k * 53 + x * y * 7) % 256) as u8);
            }
        }
    }
    v
}

fn smooth_pattern(w: usize, h: usize, c: usize) -> Vec<u8> {
    let mut v = Vec::new();
    for y in 0..h {
        for x in 0..w {
            for k in 0..c {
                v.push((2 * x + 2 * y + 30 * k + (x * y) / 16) as u8);
            }
        }
    }
    v
}

#[test]
fn resize_matches_opencv() {
    let src = hash_pattern(13, 7, 3);
    let srcf: Vec<f32> = src.iter().map(|&v| f32::from(v)).collect();
    for (dw, dh) in [(5, 4), (29, 15), (8, 8)] {
        let (w, h, c, want) = fixture(&format!("resize_f32_13x7_to_{dw}x{dh}.txt"));
        assert_eq!((w, h, c), (dw, dh, 3));
        let got = resize_bilinear_f32(&srcf, 13, 7, 3, dw, dh).unwrap();
        for (i, (g, r)) in got.iter().zip(&want).enumerate() {
            assert!(
                (f64::from(*g) - r).abs() < 1e-3,
                "f32 {dw}x{dh} [{i}]: {g} vs {r}"
            );
        }
        // OpenCV's 8-bit fixed-point path is reproduced exactly.
        let (_, _, _, want) = fixture(&format!("resize_u8_13x7_to_{dw}x{dh}.txt"));
        let got = resize_bilinear_u8(&src, 13, 7, 3, dw, dh).unwrap();
        let got: Vec<f64> = got.iter().map(|&v| f64::from(v)).collect();
        assert_eq!(got, want, "u8 {dw}x{dh}");
    }
}

#[test]
fn undistort_matches_opencv() {
    let src = smooth_pattern(32, 24, 3);
    let (w, h, c, want) = fixture("undistort_32x24.txt");
    assert_eq!((w, h, c), (32, 24, 3));
    let k = Intrinsics {
        fx: 30.0,
        fy: 28.0,
        cx: 15.3,
        cy: 11.7,
    };
    let d = Distortion::from_coeffs(&[0.262383, -0.953104, -0.005358, 0.002628, 1.163314]).unwrap();
    let map = UndistortMap::new(k, &d, 32, 24).unwrap();
    let got = map.apply_u8(&src, 3).unwrap();
    // Bit-exact: OpenCV's 1/32-pixel map and 15-bit weights are reproduced.
    let got: Vec<f64> = got.iter().map(|&v| f64::from(v)).collect();
    assert_eq!(got, want);
}

fn fnv1a64(data: &[u8]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for &b in data {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Full-size cases (TUM 640x480 -> 536x400, Replica 1200x680 -> 616x344, an upsampling) against
/// hashes of `cv2.resize` outputs: bit-exact.
#[test]
fn resize_full_size_bit_exact() {
    let path = format!(
        "{}/tests/fixtures/resize_u8_hashes.txt",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let mut n = 0;
    for line in text.lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        let v: Vec<usize> = t[..5].iter().map(|s| s.parse().unwrap()).collect();
        let want = u64::from_str_radix(t[5], 16).unwrap();
        let src = hash_pattern(v[0], v[1], v[2]);
        let got = resize_bilinear_u8(&src, v[0], v[1], v[2], v[3], v[4]).unwrap();
        assert_eq!(fnv1a64(&got), want, "{line}");
        n += 1;
    }
    assert_eq!(n, 3);
}

/// `cv2.undistort` at full TUM size with the TUM calibration, and on a noise pattern: bit-exact.
#[test]
fn undistort_full_size_bit_exact() {
    let path = format!(
        "{}/tests/fixtures/undistort_u8_hashes.txt",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let d = Distortion::from_coeffs(&[0.262383, -0.953104, -0.005358, 0.002628, 1.163314]).unwrap();
    let mut n = 0;
    for line in text.lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        let (w, h, c): (usize, usize, usize) = (
            t[0].parse().unwrap(),
            t[1].parse().unwrap(),
            t[2].parse().unwrap(),
        );
        let f: Vec<f64> = t[3..7].iter().map(|s| s.parse().unwrap()).collect();
        let want = u64::from_str_radix(t[7], 16).unwrap();
        let k = Intrinsics {
            fx: f[0],
            fy: f[1],
            cx: f[2],
            cy: f[3],
        };
        let map = UndistortMap::new(k, &d, w, h).unwrap();
        let got = map.apply_u8(&hash_pattern(w, h, c), c).unwrap();
        assert_eq!(fnv1a64(&got), want, "{line}");
        n += 1;
    }
    assert_eq!(n, 2);
}
