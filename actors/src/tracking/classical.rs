//! Adapter from the frontend's [`Correspondence`] trait to the classical flow operator of
//! `kernels/flow` ([`hislam_flow::flow_update`], spec §5.6), with the geometric validity test of
//! §5.6 step 5 (`Z_j < 0.25` gives weight 0) and the damping of step 6.
//!
//! Image pyramids are cached per keyframe (by input-frame index), and so are the source templates
//! of a keyframe that starts an edge ([`SourceTemplates`]: the same for every edge and call leaving
//! it; the result is bit-identical to building them per call). The cache is not part of the
//! frontend's snapshot: it is a pure function of the keyframe images and is rebuilt on demand.

use std::collections::BTreeMap;

use hislam_flow::{
    EdgeShortcuts, EtaParams, FlowParams, GrayImage, Pyramid, SourceTemplates, eta_from_weights,
    flow_update_edge,
};
use nalgebra::Vector3;

use super::operator::{Correspondence, FlowCall, FlowError, KeyframeView};

/// The classical operator.
#[derive(Debug, Default)]
pub struct ClassicalFlow {
    pub params: FlowParams,
    pub eta: EtaParams,
    /// Per-pixel shortcuts of repeated edge calls (warm start from the previous target, no
    /// matching of pixels that get weight 0 anyway): [`hislam_flow::flow_update_edge`].
    pub shortcuts: EdgeShortcuts,
    cache: BTreeMap<u64, Pyramid>,
    /// Source templates per keyframe (built the first time the keyframe is an edge's source).
    templates: BTreeMap<u64, SourceTemplates>,
}

impl ClassicalFlow {
    fn ensure(&mut self, kf: &KeyframeView) -> Result<(), FlowError> {
        if self.cache.contains_key(&kf.frame) {
            return Ok(());
        }
        let f = kf.image.ok_or_else(|| {
            FlowError::Failed(format!(
                "keyframe of frame {} has no image any more",
                kf.frame
            ))
        })?;
        let img = &f.image;
        let g = GrayImage::from_rgb8(img.width as usize, img.height as usize, &img.data)
            .map_err(|e| FlowError::Failed(format!("frame {}: {e}", kf.frame)))?;
        let p =
            Pyramid::new(&g).map_err(|e| FlowError::Failed(format!("frame {}: {e}", kf.frame)))?;
        self.cache.insert(kf.frame, p);
        Ok(())
    }

    /// Builds the source templates of `kf` (its pyramid must be cached).
    fn ensure_templates(&mut self, kf: &KeyframeView) -> Result<(), FlowError> {
        if self.templates.contains_key(&kf.frame) {
            return Ok(());
        }
        let p = self
            .cache
            .get(&kf.frame)
            .ok_or_else(|| FlowError::Failed(format!("frame {}: pyramid missing", kf.frame)))?;
        let t = SourceTemplates::new(p, &self.params)
            .map_err(|e| FlowError::Failed(format!("frame {}: {e}", kf.frame)))?;
        self.templates.insert(kf.frame, t);
        Ok(())
    }
}

impl Correspondence for ClassicalFlow {
    fn update(&mut self, kfs: &[KeyframeView], c: FlowCall) -> Result<(), FlowError> {
        let hw = c.h * c.w;
        let [fx, fy, cx, cy] = c.intr;
        let mut coords = vec![[0.0f32; 2]; hw];
        let mut prev = vec![[0.0f32; 2]; hw];
        let mut depth_ok = vec![false; hw];
        let mut skip = vec![false; hw];
        for (e, &(i, j)) in c.edges.iter().enumerate() {
            self.ensure(&kfs[i])?;
            self.ensure(&kfs[j])?;
            self.ensure_templates(&kfs[i])?;
            let o = e * hw * 2;
            for (k, p) in coords.iter_mut().enumerate() {
                *p = [c.coords1[o + 2 * k], c.coords1[o + 2 * k + 1]];
                prev[k] = [c.targets[o + 2 * k], c.targets[o + 2 * k + 1]];
            }
            // Depth test (§5.6 step 5) first: those pixels get weight 0, so the operator need
            // not match them.
            let g = kfs[j].pose.compose(&kfs[i].pose.inverse());
            let (rot, t) = (g.rotation_matrix(), g.t);
            // Pixel column and row by counters (no integer division per pixel).
            let (mut pu, mut pv) = (0usize, 0usize);
            for k in 0..hw {
                let (u, v) = (pu as f64, pv as f64);
                pu += 1;
                if pu == c.w {
                    (pu, pv) = (0, pv + 1);
                }
                let x = rot * Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0)
                    + t * kfs[i].disp[k] as f64;
                depth_ok[k] = x.z >= 0.25;
                skip[k] = !depth_ok[k];
            }
            let (src, dst) = (&self.cache[&kfs[i].frame], &self.cache[&kfs[j].frame]);
            let tpls = &self.templates[&kfs[i].frame];
            let r = flow_update_edge(
                src,
                tpls,
                dst,
                &coords,
                Some(&prev),
                Some(&skip),
                &self.params,
                &self.shortcuts,
            )
            .map_err(|e| FlowError::Failed(format!("edge ({i}, {j}): {e}")))?;
            for k in 0..hw {
                let ok = depth_ok[k];
                c.targets[o + 2 * k] = r.target[k][0];
                c.targets[o + 2 * k + 1] = r.target[k][1];
                c.weights[o + 2 * k] = if ok { r.weight[k][0] } else { 0.0 };
                c.weights[o + 2 * k + 1] = if ok { r.weight[k][1] } else { 0.0 };
            }
        }
        // Damping per source from the mean weight of its outgoing edges (spec §5.6 step 6).
        let mut per_edge: Vec<Vec<[f32; 2]>> = Vec::with_capacity(c.edges.len());
        for e in 0..c.edges.len() {
            let o = e * hw * 2;
            per_edge.push(
                c.weights[o..o + hw * 2]
                    .chunks_exact(2)
                    .map(|w| [w[0], w[1]])
                    .collect(),
            );
        }
        for (s, &src) in c.sources.iter().enumerate() {
            let refs: Vec<&[[f32; 2]]> = c
                .edges
                .iter()
                .zip(&per_edge)
                .filter(|((i, _), _)| *i == src)
                .map(|(_, w)| w.as_slice())
                .collect();
            let eta = eta_from_weights(&refs, hw, &self.eta)
                .map_err(|e| FlowError::Failed(e.to_string()))?;
            c.eta[s * hw..(s + 1) * hw].copy_from_slice(&eta);
        }
        Ok(())
    }

    fn forget(&mut self, frame: u64) {
        self.cache.remove(&frame);
        self.templates.remove(&frame);
    }

    fn cache_gray8(
        &mut self,
        frame: u64,
        width: usize,
        height: usize,
        gray: &[u8],
    ) -> Result<(), FlowError> {
        if self.cache.contains_key(&frame) {
            return Ok(());
        }
        let g = GrayImage::from_gray8(width, height, gray)
            .map_err(|e| FlowError::Failed(format!("frame {frame}: {e}")))?;
        let p = Pyramid::new(&g).map_err(|e| FlowError::Failed(format!("frame {frame}: {e}")))?;
        self.cache.insert(frame, p);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use hislam_msgs::{Frame, ImageRgb8};

    use super::*;
    use hislam_geom::Se3;

    fn textured(sx: f64) -> Arc<Frame> {
        crate::tracking::synthetic::textured(sx, 0.0, 1.0)
    }

    /// A pure 8-pixel shift moves the targets by one coarse pixel with confident weights.
    #[test]
    fn classical_operator_follows_a_shift() {
        let (a, b) = (textured(0.0), textured(8.0));
        let (h, w) = (30usize, 40usize);
        let disp = vec![0.5f32; h * w];
        let pose = Se3::identity();
        let kfs = [
            KeyframeView {
                frame: 0,
                image: Some(&a),
                pose: &pose,
                disp: &disp,
            },
            KeyframeView {
                frame: 1,
                image: Some(&b),
                pose: &pose,
                disp: &disp,
            },
        ];
        let coords1: Vec<f32> = (0..h * w)
            .flat_map(|k| [(k % w) as f32, (k / w) as f32])
            .collect();
        let mut targets = coords1.clone();
        let mut weights = vec![0.0; h * w * 2];
        let mut eta = vec![0.0; h * w];
        let mut op = ClassicalFlow::default();
        op.update(
            &kfs,
            FlowCall {
                h,
                w,
                intr: [32.5, 32.5, 19.9, 14.9],
                edges: &[(0, 1)],
                coords1: &coords1,
                targets: &mut targets,
                weights: &mut weights,
                sources: &[0],
                eta: &mut eta,
            },
        )
        .unwrap();
        let (mut err, mut n, mut wsum) = (0.0f64, 0usize, 0.0f64);
        for k in 0..h * w {
            let (u, v) = ((k % w) as f32, (k / w) as f32);
            if weights[2 * k] > 0.1 && weights[2 * k + 1] > 0.1 {
                err += ((targets[2 * k] - u - 1.0).abs() + (targets[2 * k + 1] - v).abs()) as f64;
                n += 1;
            }
            wsum += weights[2 * k] as f64;
        }
        assert!(n > h * w / 3, "{n} confident pixels");
        assert!(err / (n as f64) < 0.1, "mean error {}", err / n as f64);
        assert!(wsum > 0.0 && eta.iter().all(|&e| e > 0.0));
        op.forget(0);
        assert!(!op.cache.contains_key(&0) && !op.templates.contains_key(&0));
    }

    /// Real data: the first `HISLAM_TUM_FRAMES` (default 150) frames of TUM fr1/rpy at 320x240
    /// (2x2 box downsampling, distortion ignored), motion filter -> frontend -> filler, Sim3 ATE
    /// against the ground truth. Prints the figures; asserts only that every frame got a pose.
    #[test]
    #[ignore = "needs ../shared/data/tum_fr1_rpy and ~1 min; run with --ignored --nocapture"]
    fn tum_prefix_end_to_end() {
        use crate::tracking::filler::{self, Filler};
        use crate::tracking::frontend::{self, Frontend, FrontendParams};
        use crate::tracking::kernel_ba::KernelBa;
        use crate::tracking::motion_filter::{self, MotionFilter, MotionFilterParams};
        use crate::tracking::synthetic::drive;
        use hislam_msgs::{Camera, Message, Meta, Payload};

        let root = std::env::var("HISLAM_DATA")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(|_| {
                std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data")
            });
        let dir = root.join("tum_fr1_rpy");
        let list = std::fs::read_to_string(dir.join("rgb.txt"))
            .unwrap_or_else(|e| panic!("{}: {e} (set HISLAM_DATA)", dir.display()));
        let n: usize = std::env::var("HISLAM_TUM_FRAMES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(150);
        let mut frames = Vec::new();
        for (k, line) in list
            .lines()
            .filter(|l| !l.starts_with('#'))
            .take(n)
            .enumerate()
        {
            let mut it = line.split_whitespace();
            let (t, f) = (it.next().unwrap(), it.next().unwrap());
            let img = image::open(dir.join(f)).unwrap().to_rgb8();
            let (w, h) = (img.width() as usize / 2, img.height() as usize / 2);
            let src = img.as_raw();
            let mut data = vec![0u8; w * h * 3];
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        let s: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                            .iter()
                            .map(|(dx, dy)| src[((2 * y + dy) * 2 * w + 2 * x + dx) * 3 + c] as u32)
                            .sum();
                        data[(y * w + x) * 3 + c] = (s / 4) as u8;
                    }
                }
            }
            let stamp_ns = (t.parse::<f64>().unwrap() * 1e9).round() as i64;
            frames.push(Message {
                meta: Meta {
                    seq: k as u64,
                    frame: k as u64,
                    stamp_ns,
                },
                payload: Payload::Frame(Arc::new(Frame {
                    image: ImageRgb8 {
                        width: w as u32,
                        height: h as u32,
                        data: data.into(),
                    },
                    camera: Camera {
                        width: w as u32,
                        height: h as u32,
                        fx: 517.306408 / 2.0,
                        fy: 516.469215 / 2.0,
                        cx: (318.643040 - 0.5) / 2.0,
                        cy: (255.313989 - 0.5) / 2.0,
                        distortion: vec![],
                    },
                })),
            });
        }
        let t = std::time::Instant::now();
        let thresh = std::env::var("HISLAM_MF_THRESH")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(2.4);
        let mut mf = MotionFilter::new(MotionFilterParams {
            thresh,
            ..MotionFilterParams::default()
        });
        let inputs: Vec<(&str, Message)> = frames.iter().map(|m| ("frames", m.clone())).collect();
        let r = drive(&mut mf, motion_filter::OUTPUTS, &inputs, true).unwrap();
        let kf_in: Vec<(&str, Message)> = r
            .emitted
            .iter()
            .filter(|e| e.port == 0)
            .map(|e| {
                let meta = Meta {
                    seq: 0,
                    frame: e.frame,
                    stamp_ns: e.stamp_ns,
                };
                (
                    "keyframes",
                    Message {
                        meta,
                        payload: e.payload.clone(),
                    },
                )
            })
            .collect();
        let t_mf = t.elapsed().as_secs_f64();
        let mut fe = Frontend::with_parts(
            FrontendParams::default(),
            Box::new(ClassicalFlow::default()),
            Box::new(KernelBa),
        );
        let r2 = drive(&mut fe, frontend::OUTPUTS, &kf_in, true).unwrap();
        let t_fe = t.elapsed().as_secs_f64() - t_mf;
        let mut fin: Vec<(&str, Message)> = inputs.clone();
        for e in r2.emitted.iter().filter(|e| e.port == 1) {
            let meta = Meta {
                seq: 0,
                frame: e.frame,
                stamp_ns: e.stamp_ns,
            };
            fin.push((
                "keyframes",
                Message {
                    meta,
                    payload: e.payload.clone(),
                },
            ));
        }
        let mut fl = Filler::default();
        let r3 = drive(&mut fl, filler::OUTPUTS, &fin, true).unwrap();
        let wall = t.elapsed().as_secs_f64();
        let mut est = Vec::new();
        for e in &r3.emitted {
            if let Payload::Pose(p) = &e.payload {
                let d = [
                    p.pose.t[0],
                    p.pose.t[1],
                    p.pose.t[2],
                    p.pose.q[0],
                    p.pose.q[1],
                    p.pose.q[2],
                    p.pose.q[3],
                ];
                est.push(hislam_geom::StampedPose {
                    stamp: p.stamp_s,
                    pose: hislam_geom::Se3::from_data(&d).unwrap(),
                });
            }
        }
        let gt =
            hislam_geom::tum::parse(&std::fs::read_to_string(dir.join("groundtruth.txt")).unwrap())
                .unwrap();
        let rep = hislam_geom::evaluate(&gt, &est, hislam_geom::Align::Sim3, 0.02).unwrap();
        println!(
            "TUM fr1/rpy first {n} frames at 320x240, motion thresh {thresh}: {} keyframes in, {} kept, {} lost; Sim3 ATE RMSE {:.4} m (pairs {}); wall {:.1} s ({:.1} frames/s; motion filter {:.1} s, frontend {:.1} s); warnings {:?}",
            kf_in.len(),
            fe.state().slots.len(),
            fe.state().lost,
            rep.rmse,
            rep.pairs,
            wall,
            n as f64 / wall,
            t_mf,
            t_fe,
            r2.warnings
        );
        assert_eq!(est.len(), n);
    }
}
