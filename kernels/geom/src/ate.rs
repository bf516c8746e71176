//! Absolute trajectory error (spec §12.3), matching `evo_ape tum GT EST -a [-s]`: timestamp
//! association, Umeyama alignment of the estimate onto the ground truth, statistics of the
//! translation error.

use crate::tum::StampedPose;
use crate::umeyama::{UmeyamaError, umeyama};
use crate::{Sim3, Vec3};
use std::fmt;

/// evo's default `--t_max_diff` (seconds) for timestamp association.
pub const DEFAULT_MAX_DT: f64 = 0.01;

/// Alignment applied to the estimate before measuring the error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Align {
    /// Rotation, translation and scale (monocular; `evo_ape -as`).
    Sim3,
    /// Rotation and translation only (`evo_ape -a`).
    Se3,
    /// No alignment.
    None,
}

impl std::str::FromStr for Align {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "sim3" => Ok(Align::Sim3),
            "se3" => Ok(Align::Se3),
            "none" => Ok(Align::None),
            o => Err(format!(
                "unknown alignment `{o}` (expected sim3, se3 or none)"
            )),
        }
    }
}

/// Why the ATE could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AteError {
    /// Too few pairs within `max_dt` of each other.
    #[error(
        "only {matched} pose pairs matched within {max_dt} s (ground truth {gt} poses, estimate \
         {est} poses); need at least {needed}"
    )]
    TooFewMatches {
        matched: usize,
        needed: usize,
        gt: usize,
        est: usize,
        max_dt: f64,
    },
    /// The alignment failed (e.g. all estimated positions identical).
    #[error("alignment failed: {0}")]
    Align(#[from] UmeyamaError),
    /// `max_dt` is negative or not finite.
    #[error("invalid max time difference {0}")]
    BadMaxDt(f64),
}

/// ATE statistics (metres, or the ground truth's units).
#[derive(Clone, Debug, PartialEq)]
pub struct AteReport {
    /// Root mean square of the translation errors.
    pub rmse: f64,
    /// Mean error.
    pub mean: f64,
    /// Median error (mean of the two middle values for an even count, as numpy).
    pub median: f64,
    /// Largest error.
    pub max: f64,
    /// Smallest error.
    pub min: f64,
    /// Population standard deviation of the errors (numpy `std`).
    pub std: f64,
    /// Number of associated pose pairs.
    pub pairs: usize,
    /// Alignment used.
    pub align: Align,
    /// The similarity applied to the estimate (`s = 1` unless [`Align::Sim3`]).
    pub transform: Sim3,
    /// Per-pair errors, in ground-truth order of the matched pairs.
    pub errors: Vec<f64>,
}

impl fmt::Display for AteReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let al = match self.align {
            Align::Sim3 => "sim3",
            Align::Se3 => "se3",
            Align::None => "none",
        };
        writeln!(f, "ATE (translation, alignment {al}, {} pairs)", self.pairs)?;
        writeln!(f, "  rmse   {:.6}", self.rmse)?;
        writeln!(f, "  mean   {:.6}", self.mean)?;
        writeln!(f, "  median {:.6}", self.median)?;
        writeln!(f, "  std    {:.6}", self.std)?;
        writeln!(f, "  min    {:.6}", self.min)?;
        writeln!(f, "  max    {:.6}", self.max)?;
        write!(f, "  scale  {:.6}", self.transform.s)
    }
}

/// Timestamp association as evo's `sync.associate_trajectories` (nearest stamp): for each pose of
/// the shorter trajectory (the estimate on equal length) the nearest stamp of the other one is
/// taken if it is within `max_dt` seconds (the earlier of two equally near ones). Returns index
/// pairs `(gt, est)` in the shorter trajectory's order. A stamp of the longer one may be used twice.
pub fn associate(gt: &[StampedPose], est: &[StampedPose], max_dt: f64) -> Vec<(usize, usize)> {
    let gt_longer = gt.len() >= est.len();
    let (short, long) = if gt_longer { (est, gt) } else { (gt, est) };
    let stamps: Vec<f64> = long.iter().map(|p| p.stamp).collect();
    let sorted = stamps.windows(2).all(|w| w[1] >= w[0]);
    let mut pairs = Vec::new();
    if stamps.is_empty() {
        return pairs;
    }
    for (k, p) in short.iter().enumerate() {
        let s = p.stamp;
        let best = if sorted {
            if s < stamps[0] - max_dt || s > stamps[stamps.len() - 1] + max_dt {
                None
            } else {
                // First index with a stamp > s, clamped (numpy searchsorted side="right").
                let ub = stamps.partition_point(|&x| x <= s).min(stamps.len() - 1);
                let d_ub = stamps[ub] - s;
                let d_lb = if ub > 0 {
                    s - stamps[ub - 1]
                } else {
                    f64::INFINITY
                };
                if d_ub <= max_dt && d_ub < d_lb {
                    Some(ub)
                } else if d_lb <= max_dt && d_lb <= d_ub {
                    Some(ub - 1)
                } else {
                    None
                }
            }
        } else {
            let mut best = 0usize;
            let mut best_d = f64::INFINITY;
            for (m, &q) in stamps.iter().enumerate() {
                let d = (q - s).abs();
                if d < best_d {
                    best_d = d;
                    best = m;
                }
            }
            (best_d <= max_dt).then_some(best)
        };
        if let Some(m) = best {
            pairs.push(if gt_longer { (m, k) } else { (k, m) });
        }
    }
    pairs
}

fn median(sorted: &[f64]) -> f64 {
    let n = sorted.len();
    if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    }
}

/// Associates, aligns the estimate onto the ground truth (over all pairs) and returns the
/// translation-error statistics. Both trajectories hold camera→world poses (TUM).
pub fn evaluate(
    gt: &[StampedPose],
    est: &[StampedPose],
    align: Align,
    max_dt: f64,
) -> Result<AteReport, AteError> {
    if !(max_dt.is_finite() && max_dt >= 0.0) {
        return Err(AteError::BadMaxDt(max_dt));
    }
    let pairs = associate(gt, est, max_dt);
    let needed = if align == Align::None { 1 } else { 3 };
    if pairs.len() < needed {
        return Err(AteError::TooFewMatches {
            matched: pairs.len(),
            needed,
            gt: gt.len(),
            est: est.len(),
            max_dt,
        });
    }
    let y: Vec<Vec3> = pairs.iter().map(|&(g, _)| gt[g].pose.t).collect();
    let x: Vec<Vec3> = pairs.iter().map(|&(_, e)| est[e].pose.t).collect();
    let transform = match align {
        Align::Sim3 => umeyama(&x, &y, true)?,
        Align::Se3 => umeyama(&x, &y, false)?,
        Align::None => Sim3::identity(),
    };
    let errors: Vec<f64> = x
        .iter()
        .zip(&y)
        .map(|(a, b)| (transform.act(a) - b).norm())
        .collect();
    let n = errors.len() as f64;
    let mean = errors.iter().sum::<f64>() / n;
    let rmse = (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let std = (errors.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n).sqrt();
    let mut sorted = errors.clone();
    sorted.sort_by(f64::total_cmp);
    Ok(AteReport {
        rmse,
        mean,
        median: median(&sorted),
        max: sorted[sorted.len() - 1],
        min: sorted[0],
        std,
        pairs: pairs.len(),
        align,
        transform,
        errors,
    })
}

/// Error of [`evaluate_tum`]: a file that does not parse, or the evaluation itself.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// A TUM file has a bad line.
    #[error("{file}: {source}")]
    Parse {
        /// The file's name as the user gave it.
        file: String,
        /// The bad line.
        source: crate::tum::TumError,
    },
    /// A TUM file holds no poses.
    #[error("{file}: no poses")]
    Empty {
        /// The file's name as the user gave it.
        file: String,
    },
    /// Association or alignment failed.
    #[error(transparent)]
    Ate(#[from] AteError),
}

/// `hislam eval ate` logic on file contents: parses both TUM texts (errors name the file and
/// line), associates within `max_dt` seconds, aligns and returns the report. The caller reads the
/// files; `gt_name`/`est_name` are only used in error messages.
pub fn evaluate_tum(
    gt_name: &str,
    gt_text: &str,
    est_name: &str,
    est_text: &str,
    align: Align,
    max_dt: f64,
) -> Result<AteReport, EvalError> {
    let read = |name: &str, text: &str| -> Result<Vec<StampedPose>, EvalError> {
        let poses = crate::tum::parse(text).map_err(|source| EvalError::Parse {
            file: name.to_string(),
            source,
        })?;
        if poses.is_empty() {
            return Err(EvalError::Empty {
                file: name.to_string(),
            });
        }
        Ok(poses)
    };
    let gt = read(gt_name, gt_text)?;
    let est = read(est_name, est_text)?;
    Ok(evaluate(&gt, &est, align, max_dt)?)
}
