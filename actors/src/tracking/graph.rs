//! Keyframe buffer and factor graph of the tracking frontend (spec §1.3, §6.2, §6.3, §6.9.2).
//!
//! Keyframes live in slots, one struct per slot ([`Slot`]): removing or inserting a keyframe moves
//! the whole struct, so no per-field bookkeeping can be forgotten (fixes spec §6.10). Edges refer to
//! slot indices and are re-indexed when a slot is removed.

use std::sync::Arc;

use hislam_geom::Se3;
use hislam_msgs::Frame;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Camera and grid shared by every keyframe of a run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    /// Coarse grid size (full resolution / 8, rounded down).
    pub h: usize,
    pub w: usize,
    /// Coarse intrinsics `K/8` (coarse pixel `u` is full-resolution pixel `8u`).
    pub intr: [f64; 4],
}

impl Grid {
    pub fn hw(&self) -> usize {
        self.h * self.w
    }
}

/// One keyframe.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Slot {
    /// Index of the input frame (message meta).
    pub frame: u64,
    /// Its time of validity, ns.
    pub stamp_ns: i64,
    /// The image, kept while the keyframe can still get new edges.
    pub image: Option<Arc<Frame>>,
    /// World-to-camera pose `T_cw`.
    #[serde(with = "super::pose::serde_cw")]
    pub pose: Se3,
    /// Coarse inverse depth, `h * w`.
    pub disp: Vec<f32>,
    /// Latest operator damping `η` for this keyframe's depths, `h * w`.
    pub eta: Vec<f32>,
    /// The keyframe's depth prior as raw inverse depth `ď` on the coarse grid (`h * w`, 0 where
    /// unknown), or empty when it has none (docs/priors.md).
    #[serde(default)]
    pub prior: Vec<f32>,
    /// Its alignment coefficients `θ` (`hislam_ba::prior::AlignModel`).
    #[serde(default)]
    pub align: [f64; 4],
}

/// A directed edge `i → j` (source `i`'s pixels observed in `j`) with the operator's latest output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Edge {
    pub i: usize,
    pub j: usize,
    /// Target `p̌`, `h * w * 2`, coarse pixels.
    pub target: Vec<f32>,
    /// Confidence per coordinate, `h * w * 2`, in `[0, 1]`.
    pub weight: Vec<f32>,
    /// Operator calls since the edge was added.
    pub age: u32,
}

/// `π(G_ij X_i(p))` for every coarse pixel of `i` into `j`, written to `out` (`h * w * 2`). Depths
/// below 0.1 are clamped so the output stays finite (the operator decides validity).
pub fn reproject(grid: &Grid, ti: &Se3, tj: &Se3, disp_i: &[f32], out: &mut [f32]) {
    let g = tj.compose(&ti.inverse());
    let (r, t) = (g.rotation_matrix(), g.t);
    let [fx, fy, cx, cy] = grid.intr;
    // Pixel column and row by counters (no integer division per pixel).
    let (mut pu, mut pv) = (0usize, 0usize);
    for k in 0..grid.hw() {
        let (u, v) = (pu as f64, pv as f64);
        pu += 1;
        if pu == grid.w {
            (pu, pv) = (0, pv + 1);
        }
        let x = r * Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0) + t * disp_i[k] as f64;
        let z = x.z.max(0.1);
        out[2 * k] = (fx * x.x / z + cx) as f32;
        out[2 * k + 1] = (fy * x.y / z + cy) as f32;
    }
}

/// Fraction of `i`'s coarse pixels (pose `ti`, inverse depth `disp_i`) that `j` (pose `tj`) does
/// not see: behind its camera or reprojected outside its coarse image `[0, w-1] x [0, h-1]`.
/// The view-overlap test of post-keyframe insertion (spec §6.3 without its depth factor).
pub fn outside_fraction(grid: &Grid, ti: &Se3, tj: &Se3, disp_i: &[f32]) -> f64 {
    let g = tj.compose(&ti.inverse());
    let (r, t) = (g.rotation_matrix(), g.t);
    let [fx, fy, cx, cy] = grid.intr;
    let (wmax, hmax) = ((grid.w - 1) as f64, (grid.h - 1) as f64);
    let mut outside = 0usize;
    for (k, &d) in disp_i.iter().enumerate().take(grid.hw()) {
        let (u, v) = ((k % grid.w) as f64, (k / grid.w) as f64);
        let x = r * Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0) + t * d as f64;
        let seen = x.z > 1e-9 && {
            let (pu, pv) = (fx * x.x / x.z + cx, fy * x.y / x.z + cy);
            (0.0..=wmax).contains(&pu) && (0.0..=hmax).contains(&pv)
        };
        outside += usize::from(!seen);
    }
    outside as f64 / grid.hw().max(1) as f64
}

/// Directed frame distance `D(i→j)` (spec §6.2), coarse pixels; 1000 when too few pixels project
/// in front of `j`.
pub fn frame_distance_dir(grid: &Grid, ti: &Se3, tj: &Se3, disp_i: &[f32], beta: f64) -> f64 {
    let g = tj.compose(&ti.inverse());
    let (r, t) = (g.rotation_matrix(), g.t);
    let [fx, fy, cx, cy] = grid.intr;
    let (mut num, mut den) = (0.0, 0.0);
    // The normalised coordinates per column and row (the same divisions as per pixel), and the
    // pixels visited row by row in index order (no integer division per pixel): the same
    // operations on the same values, so the same bits.
    let xn: Vec<f64> = (0..grid.w).map(|u| (u as f64 - cx) / fx).collect();
    for vi in 0..grid.h {
        let row = &disp_i[vi * grid.w..(vi + 1) * grid.w];
        let v = vi as f64;
        let yn = (v - cy) / fy;
        for (u, (&xu, &di)) in xn.iter().zip(row).enumerate() {
            let u = u as f64;
            let x0 = Vector3::new(xu, yn, 1.0);
            let d = di as f64;
            let xf = r * x0 + t * d;
            let xt = x0 + t * d;
            if xf.z > 0.25 {
                let f = ((fx * xf.x / xf.z + cx - u).powi(2) + (fy * xf.y / xf.z + cy - v).powi(2))
                    .sqrt();
                num += beta * f;
                den += beta;
            }
            if xt.z > 0.25 {
                let f = ((fx * xt.x / xt.z + cx - u).powi(2) + (fy * xt.y / xt.z + cy - v).powi(2))
                    .sqrt();
                num += (1.0 - beta) * f;
                den += 1.0 - beta;
            }
        }
    }
    if den / (grid.hw() as f64) < 0.75 {
        1000.0
    } else {
        num / den
    }
}

/// Bidirectional frame distance `½ (D(i→j) + D(j→i))`.
pub fn frame_distance(grid: &Grid, slots: &[Slot], i: usize, j: usize, beta: f64) -> f64 {
    let (a, b) = (&slots[i], &slots[j]);
    0.5 * (frame_distance_dir(grid, &a.pose, &b.pose, &a.disp, beta)
        + frame_distance_dir(grid, &b.pose, &a.pose, &b.disp, beta))
}

/// Covisibility distance of slot `i` against `i-1` and `i+1` (spec §6.3): the fraction of `i`'s
/// pixels that leave the image in both neighbours, times `1 / median(d_i)` in the run's own
/// scale: `median(d_i)` divided by `exp(log_scale)`, the scale that loop closure's Sim(3)
/// corrections gave the window's inverse depths (0 without them). The reference divides by the
/// median of the current depths, so each loop correction that rescales the window changes what
/// the threshold means (docs/tracking.md, "Loop closure": with the window's jumping scales, fr1/rpy
/// kept 74 keyframes against 119 without loop closure).
pub fn covisibility(
    grid: &Grid,
    slots: &[Slot],
    i: usize,
    log_scale: f64,
    scratch: &mut Vec<f32>,
) -> f64 {
    let hw = grid.hw();
    if i == 0 || i + 1 >= slots.len() {
        return f64::INFINITY;
    }
    let mut outside = vec![true; hw];
    scratch.resize(2 * hw, 0.0);
    for n in [i - 1, i + 1] {
        reproject(
            grid,
            &slots[i].pose,
            &slots[n].pose,
            &slots[i].disp,
            scratch,
        );
        for (k, o) in outside.iter_mut().enumerate() {
            let (u, v) = (scratch[2 * k], scratch[2 * k + 1]);
            let out = u < 0.0 || v < 0.0 || u > (grid.w - 1) as f32 || v > (grid.h - 1) as f32;
            *o &= out;
        }
    }
    let frac = outside.iter().filter(|&&o| o).count() as f64 / hw as f64;
    frac * log_scale.exp() / median(&slots[i].disp).max(1e-6)
}

/// The median (lower middle element) of finite values; 0 when empty.
pub fn median(v: &[f32]) -> f64 {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    s.sort_by(f32::total_cmp);
    s[(s.len() - 1) / 2] as f64
}

/// Mean of values (0 when empty), accumulated in f64 in index order.
pub fn mean(v: &[f32]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64
}

/// Settings of [`proximity_edges`].
#[derive(Clone, Copy, Debug)]
pub struct ProximitySettings {
    /// First source slot.
    pub src_start: usize,
    /// First target slot.
    pub tgt_start: usize,
    pub rad: usize,
    pub nms: usize,
    pub thresh: f64,
    pub max_factors: usize,
    pub beta: f64,
}

/// Lists new edge pairs by frame distance with forced temporal edges and non-maximum suppression
/// against `existing` (spec §6.9.2). Returns directed pairs, both directions, in insertion order;
/// the caller drops those that already exist.
pub fn proximity_edges(
    grid: &Grid,
    slots: &[Slot],
    existing: &[(usize, usize)],
    s: &ProximitySettings,
) -> Vec<(usize, usize)> {
    let n = slots.len();
    let mut es = Vec::new();
    if s.src_start >= n {
        return es;
    }
    let (ni, nj) = (n - s.src_start, n - s.tgt_start.min(n));
    let idx = |i: usize, j: usize| (i - s.src_start) * nj + (j - s.tgt_start);
    let mut d = vec![f64::INFINITY; ni * nj];
    for i in s.src_start..n {
        for j in s.tgt_start..n {
            // Only older targets at least `rad` keyframes back.
            if j + s.rad > i {
                continue;
            }
            let dist = frame_distance(grid, slots, i, j, s.beta);
            if dist <= 100.0 {
                d[idx(i, j)] = dist;
            }
        }
    }
    let suppress = |d: &mut [f64], a: usize, b: usize| {
        let r = (a.abs_diff(b) as i64 - 2).min(s.nms as i64).max(0);
        for da in -r..=r {
            for db in -r..=r {
                if da.abs() + db.abs() > r {
                    continue;
                }
                let (i1, j1) = (a as i64 + da, b as i64 + db);
                if i1 >= s.src_start as i64
                    && i1 < n as i64
                    && j1 >= s.tgt_start as i64
                    && j1 < n as i64
                {
                    d[idx(i1 as usize, j1 as usize)] = f64::INFINITY;
                }
            }
        }
    };
    for &(a, b) in existing {
        suppress(&mut d, a, b);
    }
    for i in s.src_start..n {
        for j in i.saturating_sub(s.rad + 1)..i {
            es.push((i, j));
            es.push((j, i));
            if j >= s.tgt_start {
                d[idx(i, j)] = f64::INFINITY;
            }
        }
    }
    let mut order: Vec<usize> = (0..d.len()).filter(|&k| d[k].is_finite()).collect();
    order.sort_by(|&a, &b| d[a].total_cmp(&d[b]).then(a.cmp(&b)));
    for k in order {
        if !d[k].is_finite() {
            continue; // suppressed after sorting
        }
        if d[k] > s.thresh {
            break;
        }
        if es.len() > s.max_factors {
            break;
        }
        let (i, j) = (s.src_start + k / nj, s.tgt_start + k % nj);
        es.push((i, j));
        es.push((j, i));
        suppress(&mut d, i, j);
    }
    es
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_geom::Vec6;

    fn grid() -> Grid {
        Grid {
            h: 10,
            w: 12,
            intr: [10.0, 10.0, 5.5, 4.5],
        }
    }

    fn slot(frame: u64, pose: Se3) -> Slot {
        Slot {
            frame,
            stamp_ns: 0,
            image: None,
            pose,
            disp: vec![0.5; 120],
            eta: vec![1e-3; 120],
            prior: Vec::new(),
            align: [0.0; 4],
        }
    }

    #[test]
    fn frame_distance_zero_for_same_pose_and_grows_with_motion() {
        let g = grid();
        let a = slot(0, Se3::identity());
        let b = slot(1, Se3::exp(&Vec6::new(0.2, 0.0, 0.0, 0.0, 0.0, 0.0)));
        let c = slot(2, Se3::exp(&Vec6::new(0.4, 0.0, 0.0, 0.0, 0.0, 0.0)));
        let s = vec![a, b, c];
        assert!(frame_distance(&g, &s, 0, 0, 0.3).abs() < 1e-12);
        let d1 = frame_distance(&g, &s, 0, 1, 0.3);
        let d2 = frame_distance(&g, &s, 0, 2, 0.3);
        // Pure x translation of 0.2 at inverse depth 0.5: flow = fx * 0.2 * 0.5 = 1 coarse px.
        assert!((d1 - 1.0).abs() < 1e-9, "{d1}");
        assert!((d2 - 2.0).abs() < 1e-9, "{d2}");
        // Moving far behind: too few valid pixels.
        let far = slot(3, Se3::exp(&Vec6::new(0.0, 0.0, -5.0, 0.0, 0.0, 0.0)));
        let s2 = [s[0].clone(), far];
        assert_eq!(
            frame_distance_dir(&g, &s2[0].pose, &s2[1].pose, &s2[0].disp, 0.3),
            1000.0
        );
    }

    /// A Sim(3) correction that rescales the keyframes (`t / s`, inverse depth `× s`, spec 9.4)
    /// changes the reference's covisibility distance by `1 / s`; with the correction's
    /// `log_scale` it is unchanged, so keyframe removal means the same after a loop correction.
    #[test]
    fn covisibility_is_unchanged_by_a_loop_rescale_given_its_log_scale() {
        let g = grid();
        let slots: Vec<Slot> = (0..3)
            .map(|k| {
                slot(
                    k,
                    Se3::exp(&Vec6::new(1.5 * k as f64, 0.0, 0.0, 0.0, 0.0, 0.0)),
                )
            })
            .collect();
        let mut scratch = Vec::new();
        let before = covisibility(&g, &slots, 1, 0.0, &mut scratch);
        assert!(
            before > 0.1,
            "part of the middle view leaves both neighbours: {before}"
        );
        let s = 1.6f64;
        let rescaled: Vec<Slot> = slots
            .iter()
            .map(|k| Slot {
                pose: Se3::new(k.pose.rot, k.pose.t / s),
                disp: k.disp.iter().map(|d| (*d as f64 * s) as f32).collect(),
                ..k.clone()
            })
            .collect();
        let reference = covisibility(&g, &rescaled, 1, 0.0, &mut scratch);
        assert!(
            (reference * s / before - 1.0).abs() < 1e-6,
            "{reference} {before}"
        );
        let run_scale = covisibility(&g, &rescaled, 1, s.ln(), &mut scratch);
        assert!(
            (run_scale / before - 1.0).abs() < 1e-6,
            "{run_scale} {before}"
        );
    }

    /// The per-pixel formulation of `frame_distance_dir` before the row-wise loop (reference).
    fn frame_distance_dir_reference(
        grid: &Grid,
        ti: &Se3,
        tj: &Se3,
        disp_i: &[f32],
        beta: f64,
    ) -> f64 {
        let g = tj.compose(&ti.inverse());
        let (r, t) = (g.rotation_matrix(), g.t);
        let [fx, fy, cx, cy] = grid.intr;
        let (mut num, mut den) = (0.0, 0.0);
        for k in 0..grid.hw() {
            let (u, v) = ((k % grid.w) as f64, (k / grid.w) as f64);
            let x0 = Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0);
            let d = disp_i[k] as f64;
            let xf = r * x0 + t * d;
            let xt = x0 + t * d;
            if xf.z > 0.25 {
                let f = ((fx * xf.x / xf.z + cx - u).powi(2) + (fy * xf.y / xf.z + cy - v).powi(2))
                    .sqrt();
                num += beta * f;
                den += beta;
            }
            if xt.z > 0.25 {
                let f = ((fx * xt.x / xt.z + cx - u).powi(2) + (fy * xt.y / xt.z + cy - v).powi(2))
                    .sqrt();
                num += (1.0 - beta) * f;
                den += 1.0 - beta;
            }
        }
        if den / (grid.hw() as f64) < 0.75 {
            1000.0
        } else {
            num / den
        }
    }

    #[test]
    fn frame_distance_dir_matches_per_pixel_reference_bit_for_bit() {
        let g = Grid {
            h: 7,
            w: 11,
            intr: [9.7, 10.3, 5.1, 3.4],
        };
        let mut st = 0x1234_5678_9abc_def0u64;
        let mut rnd = || {
            st = st
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (st >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut finite = 0;
        for case in 0..40 {
            let xi = Vec6::from_fn(|_, _| (rnd() - 0.5) * 0.6);
            let xj = Vec6::from_fn(|_, _| (rnd() - 0.5) * 0.6);
            let (ti, tj) = (Se3::exp(&xi), Se3::exp(&xj));
            let disp: Vec<f32> = (0..g.hw()).map(|_| (rnd() * 2.0 - 0.2) as f32).collect();
            let beta = [0.3, 0.0, 1.0, 0.77][case % 4];
            let want = frame_distance_dir_reference(&g, &ti, &tj, &disp, beta);
            let got = frame_distance_dir(&g, &ti, &tj, &disp, beta);
            assert_eq!(
                got.to_bits(),
                want.to_bits(),
                "case {case}: {got} vs {want}"
            );
            finite += usize::from(got < 1000.0);
        }
        assert!(finite > 20, "{finite} of 40 cases with enough valid pixels");
    }

    #[test]
    fn proximity_forced_edges_nms_and_cap() {
        let g = grid();
        let slots: Vec<Slot> = (0..10)
            .map(|k| {
                slot(
                    k,
                    Se3::exp(&Vec6::new(0.05 * k as f64, 0.0, 0.0, 0.0, 0.0, 0.0)),
                )
            })
            .collect();
        let s = ProximitySettings {
            src_start: 5,
            tgt_start: 0,
            rad: 2,
            nms: 1,
            thresh: 16.0,
            max_factors: 48,
            beta: 0.3,
        };
        let es = proximity_edges(&g, &slots, &[], &s);
        // Forced temporal edges: each source i in 5..10 to its 3 predecessors, both ways.
        for i in 5..10 {
            for j in i - 3..i {
                assert!(es.contains(&(i, j)) && es.contains(&(j, i)), "({i},{j})");
            }
        }
        // Every edge appears with its reverse and only older targets at least rad back are added.
        for &(i, j) in &es {
            assert!(es.contains(&(j, i)));
            assert_ne!(i, j);
        }
        assert!(es.len() <= 48 + 2);
        // NMS: an existing edge (9, 2) suppresses (9±1, 2), (9, 2±1) with nms 1.
        let es2 = proximity_edges(&g, &slots, &[(9, 2), (2, 9)], &s);
        for p in [(9, 1), (9, 3), (8, 2)] {
            assert!(!es2.contains(&p), "{p:?} not suppressed");
        }
        assert!(es.contains(&(9, 1)) || es.contains(&(9, 3)) || es.contains(&(8, 2)));
    }
}
