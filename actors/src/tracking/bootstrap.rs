//! Two-view bootstrap of the frontend's initialisation (`init_bootstrap = "two_view"`).
//!
//! The reference starts all warm-up keyframes at the identity with inverse depth 1 and lets BA
//! find the motion (spec §6.8). With learned flow, whose correlation search covers tens of coarse
//! pixels, that works; a classical operator only corrects its prediction by a few pixels, and
//! under forward motion (no rotation to lean on, the translation direction carried by a radial
//! flow pattern around the focus of expansion) BA from the identity converges to a wrong heading.
//! So before the first BA, each consecutive keyframe pair gets a relative pose from its own flow
//! ([`hislam_geom::relative_pose`]: a robust essential matrix, or rotation only when the parallax
//! cannot tell a translation), chained with a translation length proportional to the time gap;
//! each keyframe's inverse depth is triangulated from its pair. BA then refines from there.

use hislam_geom::{Se3, TwoView, TwoViewModel, TwoViewParams, relative_pose};
use nalgebra::Vector3;

use super::graph::{Edge, Grid, Slot};

/// Least mean confidence of a pixel's two coordinates for it to take part.
const MIN_WEIGHT: f32 = 0.05;

/// What the bootstrap found.
#[derive(Clone, Debug, PartialEq)]
pub struct Bootstrap {
    /// Initial `T_cw` per slot (slot 0 keeps its pose).
    pub poses: Vec<Se3>,
    /// Initial coarse inverse depth per slot (`None`: leave it).
    pub disps: Vec<Option<Vec<f32>>>,
    /// Per consecutive pair `(k, k + 1)`: the model chosen (`None`: no usable flow) and its
    /// parallax in coarse px.
    pub pairs: Vec<(Option<TwoViewModel>, f64)>,
}

impl Bootstrap {
    /// Pairs whose translation direction was determined.
    pub fn translated_pairs(&self) -> usize {
        self.pairs
            .iter()
            .filter(|p| p.0 == Some(TwoViewModel::Essential))
            .count()
    }
}

/// The confident matches of one edge in normalised coordinates: source pixel index, its
/// bearing in the source and the target's in the destination, and the confidence.
#[derive(Default)]
struct Matches {
    pixel: Vec<usize>,
    a: Vec<[f64; 2]>,
    b: Vec<[f64; 2]>,
    w: Vec<f64>,
}

fn matches(grid: &Grid, e: &Edge) -> Matches {
    let [fx, fy, cx, cy] = grid.intr;
    let mut m = Matches::default();
    for k in 0..grid.hw() {
        let wt = 0.5 * (e.weight[2 * k] + e.weight[2 * k + 1]);
        if wt.is_nan() || wt < MIN_WEIGHT {
            continue;
        }
        let (u, v) = ((k % grid.w) as f64, (k / grid.w) as f64);
        m.pixel.push(k);
        m.a.push([(u - cx) / fx, (v - cy) / fy]);
        m.b.push([
            (e.target[2 * k] as f64 - cx) / fx,
            (e.target[2 * k + 1] as f64 - cy) / fy,
        ]);
        m.w.push(wt as f64);
    }
    m
}

/// Relative poses of consecutive slots from the flow of the edges `(k, k + 1)` in `edges`
/// (targets and weights of one operator call), chained from slot 0. `seed` drives RANSAC.
pub fn bootstrap(grid: &Grid, slots: &[Slot], edges: &[Edge], seed: u64) -> Bootstrap {
    let n = slots.len();
    let f = 0.5 * (grid.intr[0] + grid.intr[1]);
    let params = TwoViewParams {
        // One coarse pixel of Sampson distance, half a coarse pixel of parallax.
        inlier: 1.0 / f,
        min_parallax: 0.5 / f,
        ..TwoViewParams::default()
    };
    let mut rel: Vec<Option<(TwoView, Matches)>> = Vec::new();
    rel.resize_with(n.saturating_sub(1), || None);
    let mut pairs = vec![(None, 0.0); n.saturating_sub(1)];
    for e in edges.iter().filter(|e| e.j == e.i + 1 && e.j < n) {
        let m = matches(grid, e);
        let s = seed ^ (e.i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        if let Some(tv) = relative_pose(&m.a, &m.b, &m.w, s, &params) {
            pairs[e.i] = (Some(tv.model), tv.parallax * f);
            rel[e.i] = Some((tv, m));
        }
    }
    // Translation length per pair: proportional to its time gap (unit for the mean gap).
    let gaps: Vec<f64> = (1..n)
        .map(|k| (slots[k].stamp_ns - slots[k - 1].stamp_ns).max(0) as f64)
        .collect();
    let mean_gap = gaps.iter().sum::<f64>() / gaps.len().max(1) as f64;
    let mut poses = vec![slots.first().map_or(Se3::identity(), |s| s.pose); n];
    let mut disps: Vec<Option<Vec<f32>>> = vec![None; n];
    for k in 1..n {
        let prev = poses[k - 1];
        poses[k] = match &rel[k - 1] {
            Some((tv, m)) => {
                let len = if mean_gap > 0.0 {
                    gaps[k - 1] / mean_gap
                } else {
                    1.0
                };
                let t = tv.t * len;
                let g = Se3::new(tv.rot, t);
                if let Some(d) = triangulated(grid, m, tv, len) {
                    disps[k - 1] = Some(d);
                }
                g.compose(&prev)
            }
            // No usable flow: the slot's own prediction (image rotation or identity).
            None => slots[k].pose,
        };
    }
    Bootstrap {
        poses,
        disps,
        pairs,
    }
}

/// Inverse depth of a pair's source keyframe from its matches `m`, with the translation scaled
/// by `len`, where the essential model holds: triangulated per confident pixel, the rest filled
/// with the median.
fn triangulated(grid: &Grid, m: &Matches, tv: &TwoView, len: f64) -> Option<Vec<f32>> {
    if tv.model != TwoViewModel::Essential {
        return None;
    }
    let rot = tv.rot.to_rotation_matrix().into_inner();
    let t: Vector3<f64> = tv.t * len;
    let mut d = vec![f32::NAN; grid.hw()];
    let mut good = Vec::new();
    for ((&k, a), b) in m.pixel.iter().zip(&m.a).zip(&m.b) {
        if let Some((za, zb)) = hislam_geom::epipolar::triangulate(&rot, &t, a, b)
            && za > 0.0
            && zb > 0.0
        {
            d[k] = (1.0 / za) as f32;
            good.push(d[k]);
        }
    }
    if good.len() < 8 {
        return None;
    }
    good.sort_by(f32::total_cmp);
    let med = good[good.len() / 2];
    // Inverse depths beyond 20x the median are triangulation noise near the epipole.
    for v in &mut d {
        if !(v.is_finite() && *v <= 20.0 * med) {
            *v = med;
        }
    }
    Some(d)
}
