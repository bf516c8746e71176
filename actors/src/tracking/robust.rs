//! Health checks of the frontend's per-keyframe update (docs/tracking.md, "Robustness"): the
//! confidence and the reprojection residual of the edges touching the newest keyframe, and the
//! text of lost-frame ranges for the run summary.

use super::graph::{Edge, Grid, Slot, reproject};

/// Weight and residual of the edges touching one keyframe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeHealth {
    /// Mean confidence over every coordinate of those edges (0 without edges).
    pub mean_weight: f64,
    /// Confidence-weighted mean distance (coarse px) between each target and the reprojection
    /// under the current poses and depths (0 when no weight).
    pub residual: f64,
}

/// The health of the edges that touch slot `k` (in `active`).
pub fn edge_health(grid: &Grid, slots: &[Slot], active: &[Edge], k: usize) -> EdgeHealth {
    let (mut wsum, mut wcnt) = (0.0f64, 0usize);
    let (mut rsum, mut rw) = (0.0f64, 0.0f64);
    let mut coords = vec![0.0f32; grid.hw() * 2];
    for e in active.iter().filter(|e| e.i == k || e.j == k) {
        let (si, sj) = (&slots[e.i], &slots[e.j]);
        reproject(grid, &si.pose, &sj.pose, &si.disp, &mut coords);
        for p in 0..grid.hw() {
            let (wx, wy) = (e.weight[2 * p] as f64, e.weight[2 * p + 1] as f64);
            wsum += wx + wy;
            wcnt += 2;
            let w = 0.5 * (wx + wy);
            if w > 0.0 {
                let dx = (e.target[2 * p] - coords[2 * p]) as f64;
                let dy = (e.target[2 * p + 1] - coords[2 * p + 1]) as f64;
                let d = (dx * dx + dy * dy).sqrt();
                if d.is_finite() {
                    rsum += w * d;
                    rw += w;
                }
            }
        }
    }
    EdgeHealth {
        mean_weight: if wcnt > 0 { wsum / wcnt as f64 } else { 0.0 },
        residual: if rw > 0.0 { rsum / rw } else { 0.0 },
    }
}

/// `"3-5, 9"`: inclusive frame ranges as text.
pub fn ranges_text(runs: &[(u64, u64)]) -> String {
    runs.iter()
        .map(|&(a, b)| {
            if a == b {
                format!("{a}")
            } else {
                format!("{a}-{b}")
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_maximal_runs() {
        assert_eq!(ranges_text(&[]), "");
        assert_eq!(ranges_text(&[(3, 5), (9, 9)]), "3-5, 9");
    }
}
