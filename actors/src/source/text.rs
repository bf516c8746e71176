//! Parsers for the small text files of datasets (calibrations, time stamps, poses). Every error
//! names the file and the 1-based line.

use std::path::Path;

use hislam_msgs::Pose;
use hislam_runtime::ActorError;

/// Reads a whole text file; a missing or unreadable file is an [`ActorError::Io`] naming it.
pub fn read_text(path: &Path) -> Result<String, ActorError> {
    std::fs::read_to_string(path).map_err(|source| ActorError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Lines that carry data: 1-based line number and trimmed text, skipping blank lines and lines
/// starting with `#`.
pub fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Parses one finite number; `what` names the field in the error.
pub fn number(path: &Path, line: usize, tok: &str, what: &str) -> Result<f64, ActorError> {
    let v: f64 = tok.parse().map_err(|_| {
        ActorError::data(path, Some(line), format!("{what}: `{tok}` is not a number"))
    })?;
    if !v.is_finite() {
        return Err(ActorError::data(
            path,
            Some(line),
            format!("{what}: `{tok}` is not a finite number"),
        ));
    }
    Ok(v)
}

/// Splits a line on whitespace (and commas, for CSV files) and parses every token as a finite
/// number.
pub fn numbers(path: &Path, line: usize, text: &str, what: &str) -> Result<Vec<f64>, ActorError> {
    text.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| number(path, line, t, what))
        .collect()
}

/// Parses a decimal time stamp in seconds (`1305031229.528748`) to integer nanoseconds without
/// going through binary floating point, so stamps round-trip exactly.
pub fn stamp_ns(path: &Path, line: usize, tok: &str) -> Result<i64, ActorError> {
    let bad = || {
        ActorError::data(
            path,
            Some(line),
            format!("time stamp `{tok}` is not a decimal number of seconds"),
        )
    };
    let (neg, body) = match tok.strip_prefix('-') {
        Some(b) => (true, b),
        None => (false, tok),
    };
    let (int, frac) = body.split_once('.').unwrap_or((body, ""));
    if int.is_empty() && frac.is_empty() {
        return Err(bad());
    }
    if !int.bytes().all(|b| b.is_ascii_digit()) || !frac.bytes().all(|b| b.is_ascii_digit()) {
        return Err(bad());
    }
    let secs: i64 = if int.is_empty() {
        0
    } else {
        int.parse().map_err(|_| bad())?
    };
    let mut ns: i64 = 0;
    for (i, b) in frac.bytes().enumerate() {
        if i < 9 {
            ns = ns * 10 + i64::from(b - b'0');
        }
    }
    for _ in frac.len()..9 {
        ns *= 10;
    }
    let total = secs
        .checked_mul(1_000_000_000)
        .and_then(|s| s.checked_add(ns))
        .ok_or_else(bad)?;
    Ok(if neg { -total } else { total })
}

/// A calibration in the HI-SLAM2/DROID `calib.txt` format: one line `fx fy cx cy [k1 k2 p1 p2
/// [k3]]` (pixels; distortion dimensionless, OpenCV order).
#[derive(Clone, Debug, PartialEq)]
pub struct Calib {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Vec<f64>,
}

/// Parses a `calib.txt` (the first data line; any further data line is an error).
pub fn parse_calib(path: &Path, text: &str) -> Result<Calib, ActorError> {
    let mut lines = data_lines(text);
    let Some((line, first)) = lines.next() else {
        return Err(ActorError::data(
            path,
            None,
            "empty calibration: expected one line `fx fy cx cy [k1 k2 p1 p2 [k3]]`",
        ));
    };
    if let Some((l2, _)) = lines.next() {
        return Err(ActorError::data(
            path,
            Some(l2),
            "unexpected second line: a calibration is one line `fx fy cx cy [k1 k2 p1 p2 [k3]]`",
        ));
    }
    let v = numbers(path, line, first, "calibration value")?;
    if !matches!(v.len(), 4 | 8 | 9) {
        return Err(ActorError::data(
            path,
            Some(line),
            format!(
                "expected 4, 8 or 9 values (fx fy cx cy [k1 k2 p1 p2 [k3]]), got {}",
                v.len()
            ),
        ));
    }
    check_intrinsics(path, Some(line), v[0], v[1])?;
    Ok(Calib {
        fx: v[0],
        fy: v[1],
        cx: v[2],
        cy: v[3],
        distortion: v[4..].to_vec(),
    })
}

/// Refuses zero or negative focal lengths.
pub fn check_intrinsics(
    path: &Path,
    line: Option<usize>,
    fx: f64,
    fy: f64,
) -> Result<(), ActorError> {
    if fx <= 0.0 || fy <= 0.0 {
        return Err(ActorError::data(
            path,
            line,
            format!("focal lengths must be positive, got fx {fx} fy {fy}"),
        ));
    }
    Ok(())
}

/// Unit quaternion (xyzw) from a row-major rotation matrix (Shepperd's method).
pub fn rot_to_quat(r: &[[f64; 3]; 3]) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
            0.25 * s,
        ]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[2][1] - r[1][2]) / s,
        ]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
            (r[0][2] - r[2][0]) / s,
        ]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
            (r[1][0] - r[0][1]) / s,
        ]
    };
    normalize_quat(q)
}

/// Normalises a quaternion and makes `w >= 0` (a canonical sign for output files).
pub fn normalize_quat(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let s = if q[3] < 0.0 { -1.0 / n } else { 1.0 / n };
    [q[0] * s, q[1] * s, q[2] * s, q[3] * s]
}

/// Row-major rotation matrix of a unit quaternion (xyzw).
pub fn quat_to_rot(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [x, y, z, w] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// A pose from a row-major 3x4 `[R | t]` (12 values) or 4x4 matrix (16 values; the last row is
/// checked to be `0 0 0 1`). The rotation must be orthonormal to 1e-3.
pub fn pose_from_matrix(path: &Path, line: usize, v: &[f64]) -> Result<Pose, ActorError> {
    if v.len() == 16 {
        let last = [v[12], v[13], v[14], v[15]];
        if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-6 {
            return Err(ActorError::data(
                path,
                Some(line),
                format!("last row of the 4x4 pose is {last:?}, expected [0, 0, 0, 1]"),
            ));
        }
    }
    let r = [[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]];
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > 1e-3 {
                return Err(ActorError::data(
                    path,
                    Some(line),
                    "rotation part of the pose is not orthonormal",
                ));
            }
        }
    }
    Ok(Pose {
        t: [v[3], v[7], v[11]],
        q: rot_to_quat(&r),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_are_exact() {
        let p = Path::new("x");
        assert_eq!(
            stamp_ns(p, 1, "1305031229.528748").unwrap(),
            1_305_031_229_528_748_000
        );
        assert_eq!(stamp_ns(p, 1, "12").unwrap(), 12_000_000_000);
        assert_eq!(stamp_ns(p, 1, "0.0000000015").unwrap(), 1);
        assert_eq!(stamp_ns(p, 1, "-1.5").unwrap(), -1_500_000_000);
        assert!(stamp_ns(p, 1, "1e5").is_err());
        assert!(stamp_ns(p, 1, "nan").is_err());
        assert!(stamp_ns(p, 1, ".").is_err());
    }

    #[test]
    fn quaternion_roundtrip() {
        for q in [
            [0.0, 0.0, 0.0, 1.0],
            [0.6504, 0.6012, -0.3056, -0.3496],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.7, 0.0, 0.7],
            [0.1, -0.2, 0.95, 0.05],
        ] {
            let q = normalize_quat(q);
            let back = rot_to_quat(&quat_to_rot(q));
            for k in 0..4 {
                assert!((q[k] - back[k]).abs() < 1e-12, "{q:?} {back:?}");
            }
        }
    }

    #[test]
    fn calib_variants() {
        let p = Path::new("calib.txt");
        assert_eq!(parse_calib(p, "1 2 3 4\n").unwrap().distortion.len(), 0);
        assert_eq!(
            parse_calib(p, "1 2 3 4 .1 .2 .3 .4")
                .unwrap()
                .distortion
                .len(),
            4
        );
        assert_eq!(
            parse_calib(p, "1 2 3 4 .1 .2 .3 .4 .5")
                .unwrap()
                .distortion
                .len(),
            5
        );
        let e = parse_calib(p, "1 2 3 4 5").unwrap_err().to_string();
        assert_eq!(
            e,
            "calib.txt:1: expected 4, 8 or 9 values (fx fy cx cy [k1 k2 p1 p2 [k3]]), got 5"
        );
        let e = parse_calib(p, "1 2 x 4").unwrap_err().to_string();
        assert_eq!(e, "calib.txt:1: calibration value: `x` is not a number");
        let e = parse_calib(p, "1 NaN 3 4").unwrap_err().to_string();
        assert_eq!(
            e,
            "calib.txt:1: calibration value: `NaN` is not a finite number"
        );
        let e = parse_calib(p, "0 1 3 4").unwrap_err().to_string();
        assert_eq!(
            e,
            "calib.txt:1: focal lengths must be positive, got fx 0 fy 1"
        );
        assert!(parse_calib(p, "\n\n").is_err());
    }
}
