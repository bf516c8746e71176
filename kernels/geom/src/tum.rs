//! TUM trajectory text format: one pose per line, `timestamp tx ty tz qx qy qz qw`
//! (camera→world `T_wc`, seconds and metres), `#` comments and blank lines ignored.

use crate::Se3;
use std::fmt::Write as _;

/// A pose with its time stamp.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StampedPose {
    /// Time stamp in seconds.
    pub stamp: f64,
    /// Camera→world pose `T_wc` (TUM convention), translation in metres (or the run's scale).
    pub pose: Se3,
}

/// A line of a TUM file that could not be read (1-based line number).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}: {reason}")]
pub struct TumError {
    /// 1-based line number in the text.
    pub line: usize,
    /// What is wrong with it.
    pub reason: String,
}

/// Parses TUM trajectory text. Fields are separated by white space (spaces, tabs, or commas, as
/// some tools write). Every pose line must have 8 finite numbers, a non-zero quaternion (it is
/// normalised) and a time stamp strictly greater than the previous line's.
pub fn parse(text: &str) -> Result<Vec<StampedPose>, TumError> {
    let mut out: Vec<StampedPose> = Vec::new();
    for (k, raw) in text.lines().enumerate() {
        let line = k + 1;
        let s = raw.trim();
        if s.is_empty() || s.starts_with('#') {
            continue;
        }
        let err = |reason: String| TumError { line, reason };
        let fields: Vec<&str> = s
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|f| !f.is_empty())
            .collect();
        if fields.len() != 8 {
            return Err(err(format!(
                "expected 8 fields `timestamp tx ty tz qx qy qz qw`, found {}",
                fields.len()
            )));
        }
        let mut v = [0.0f64; 8];
        for (n, f) in fields.iter().enumerate() {
            let x: f64 = f
                .parse()
                .map_err(|_| err(format!("field {} `{f}` is not a number", n + 1)))?;
            if !x.is_finite() {
                return Err(err(format!("field {} `{f}` is not finite", n + 1)));
            }
            v[n] = x;
        }
        let data = [v[1], v[2], v[3], v[4], v[5], v[6], v[7]];
        let pose =
            Se3::from_data(&data).ok_or_else(|| err("quaternion has zero norm".to_string()))?;
        if let Some(prev) = out.last()
            && v[0] <= prev.stamp
        {
            return Err(err(format!(
                "time stamp {} is not after the previous one ({})",
                v[0], prev.stamp
            )));
        }
        out.push(StampedPose { stamp: v[0], pose });
    }
    Ok(out)
}

/// Formats poses as TUM text (`timestamp tx ty tz qx qy qz qw`, 6 decimals for the stamp and 9
/// for the pose), one line per pose, with a header comment.
pub fn format(poses: &[StampedPose]) -> String {
    let mut s = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for p in poses {
        let d = p.pose.to_data();
        let _ = writeln!(
            s,
            "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            p.stamp, d[0], d[1], d[2], d[3], d[4], d[5], d[6]
        );
    }
    s
}
