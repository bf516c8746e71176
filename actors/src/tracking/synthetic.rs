//! Test scene: a camera moving inside a box room, with an oracle flow operator whose targets are
//! the true reprojections (weights 1 where the point is in front of and inside the target view).

use std::sync::Arc;

use hislam_geom::Se3;
use hislam_msgs::{Camera, Frame, ImageRgb8, Message, Meta, Payload};
use hislam_runtime::{Actor, ActorError, Ctx, Emitted, PortSpec};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::operator::{Correspondence, FlowCall, FlowError, KeyframeView};

/// Full-resolution camera of the synthetic frames.
pub const W: u32 = 320;
pub const H: u32 = 240;
pub const F: f64 = 260.0;

/// Room bounds (metres).
const LO: [f64; 3] = [-2.5, -2.0, -3.0];
const HI: [f64; 3] = [2.5, 2.0, 4.0];

/// True camera-to-world pose of synthetic frame `k` (`speed` scales the motion per frame).
pub fn true_wc(k: u64, speed: f64) -> Se3 {
    let t = k as f64 * speed;
    let c = Vector3::new(
        1.2 * (0.2 * t).sin(),
        0.5 * (0.13 * t).sin(),
        0.8 * (0.09 * t).sin(),
    );
    let r = UnitQuaternion::from_euler_angles(
        0.1 * (0.07 * t).sin(),
        0.15 * (0.17 * t).sin(),
        0.25 * (0.11 * t).sin(),
    );
    Se3::new(r, c)
}

pub fn camera() -> Camera {
    Camera {
        width: W,
        height: H,
        fx: F,
        fy: F,
        cx: (W as f64 - 1.0) / 2.0,
        cy: (H as f64 - 1.0) / 2.0,
        distortion: vec![],
    }
}

/// A frame message (blank image; the oracle does not look at pixels).
/// A textured grey frame of the size of [`camera`] (sums of sines, no detail finer than a few
/// pixels) seen through a similarity of the image plane about the image centre: shifted by
/// `(dx, dy)` px and magnified by `scale`.
pub fn textured(dx: f64, dy: f64, scale: f64) -> Arc<Frame> {
    let cam = camera();
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let xf = (x as f64 - cam.cx) / scale + cam.cx - dx;
            let yf = (y as f64 - cam.cy) / scale + cam.cy - dy;
            let v = 128.0
                + 50.0 * (xf * 0.05 + yf * 0.02).sin()
                + 40.0 * (yf * 0.07 - xf * 0.03).sin()
                + 25.0 * (0.09 * xf + 0.11 * yf).cos();
            let b = v.clamp(0.0, 255.0) as u8;
            data.extend_from_slice(&[b, b, b]);
        }
    }
    Arc::new(Frame {
        image: ImageRgb8 {
            width: w as u32,
            height: h as u32,
            data: data.into(),
        },
        camera: cam,
    })
}

pub fn frame_msg(k: u64) -> Message {
    Message {
        meta: Meta {
            seq: k,
            frame: k,
            stamp_ns: k as i64 * 33_000_000,
        },
        payload: Payload::Frame(Arc::new(Frame {
            image: ImageRgb8 {
                width: W,
                height: H,
                data: vec![128; (W * H * 3) as usize].into(),
            },
            camera: camera(),
        })),
    }
}

/// Depth (camera z) of the room along the ray `dir_c` (z = 1) from camera pose `wc`.
/// Street scene for forward motion (camera y axis down): the road 1.6 below the camera, house
/// fronts 5 to either side, a canopy 6 above, the street's end 300 ahead.
const STREET_LO: [f64; 3] = [-5.0, -6.0, -20.0];
const STREET_HI: [f64; 3] = [5.0, 1.6, 300.0];

/// Camera-to-world pose of frame `k` driving down the street: 0.8 units per frame along +z with
/// a slow lateral weave and a yaw of up to ±0.2 rad (a gentle S-bend), slight pitch jitter.
pub fn street_wc(k: u64) -> Se3 {
    let t = k as f64;
    let c = Vector3::new(1.5 * (0.05 * t).sin(), 0.05 * (0.3 * t).sin(), 0.8 * t);
    let r = UnitQuaternion::from_euler_angles(0.01 * (0.4 * t).sin(), 0.2 * (0.05 * t).sin(), 0.0);
    Se3::new(r, c)
}

/// The true camera-to-world pose of frame `k` in the oracle's scene.
pub fn scene_wc(k: u64, speed: f64, street: bool) -> Se3 {
    if street {
        street_wc(k)
    } else {
        true_wc(k, speed)
    }
}

fn depth(wc: &Se3, dir_c: &Vector3<f64>, street: bool) -> f64 {
    let (lo, hi) = if street {
        (STREET_LO, STREET_HI)
    } else {
        (LO, HI)
    };
    let o = wc.t;
    let d: Vector3<f64> = wc.rotation_matrix() * dir_c;
    let mut t = f64::INFINITY;
    for a in 0..3 {
        if d[a] > 1e-12 {
            t = t.min((hi[a] - o[a]) / d[a]);
        } else if d[a] < -1e-12 {
            t = t.min((lo[a] - o[a]) / d[a]);
        }
    }
    t
}

/// True inverse depth (1 / camera z, world units) of the scene on a coarse grid of `h * w`
/// pixels with coarse intrinsics `intr` (fx, fy, cx, cy), seen from frame `k`'s true pose.
pub fn true_inverse_depth(
    k: u64,
    speed: f64,
    street: bool,
    intr: [f64; 4],
    h: usize,
    w: usize,
) -> Vec<f32> {
    let wc = scene_wc(k, speed, street);
    let [fx, fy, cx, cy] = intr;
    (0..h * w)
        .map(|p| {
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            let dir = Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0);
            (1.0 / depth(&wc, &dir, street)) as f32
        })
        .collect()
}

/// Oracle operator: exact reprojections of the true geometry.
pub struct Oracle {
    pub speed: f64,
    /// Most correction per call (coarse px), like a real operator moving gradually.
    pub clamp: f32,
    /// Frames whose edges get zero weight (simulated textureless frames).
    pub blind: Vec<u64>,
    /// The street scene and trajectory ([`street_wc`]) instead of the box room.
    pub street: bool,
    /// Capture range of a classical matcher (coarse px): a pixel whose true target lies farther
    /// than this from the prediction gets the prediction itself as target with full confidence
    /// (it matched the structure it was shown, the failure mode of a local search). Infinite:
    /// exact targets everywhere.
    pub capture: f32,
    /// A systematic error of each edge (coarse px): every target of edge `i → j` is shifted by
    /// one offset of up to `bias` per coordinate, a fixed pseudo-random function of the two
    /// frames (a matcher's consistent mistake on that pair). Chained edges then drift, as a
    /// real front end does; 0: none.
    pub bias: f32,
    /// A scene cut before this frame (a fast motion the matcher cannot follow): edges between a
    /// frame before it and one at or after it get zero weight, as if the views did not overlap.
    pub cut: Option<u64>,
}

impl Oracle {
    /// The box room at `speed`: exact targets everywhere (no clamp beyond 4 coarse px per call,
    /// no blind frame, infinite capture, no bias, no cut); tests change single fields with
    /// `Oracle { bias: 0.6, ..Oracle::room(1.0) }`.
    pub fn room(speed: f64) -> Oracle {
        Oracle {
            speed,
            clamp: 4.0,
            blind: vec![],
            street: false,
            capture: f32::INFINITY,
            bias: 0.0,
            cut: None,
        }
    }
}

/// The offset of edge `fi → fj` in `[-1, 1]²` (SplitMix64 of the pair: fixed, no state).
fn edge_offset(fi: u64, fj: u64) -> [f32; 2] {
    let mut z = fi.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ fj.wrapping_add(0xD1B5_4A32_D192_ED03);
    let mut next = || {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut x = z;
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x ^= x >> 31;
        (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    };
    [next(), next()]
}

impl Correspondence for Oracle {
    fn update(&mut self, kfs: &[KeyframeView], c: FlowCall) -> Result<(), FlowError> {
        let [fx, fy, cx, cy] = c.intr;
        let hw = c.h * c.w;
        for (e, &(i, j)) in c.edges.iter().enumerate() {
            let (fi, fj) = (kfs[i].frame, kfs[j].frame);
            let wci = scene_wc(fi, self.speed, self.street);
            let cwj = scene_wc(fj, self.speed, self.street).inverse();
            let cut = self.cut.is_some_and(|c| (fi < c) != (fj < c));
            let blind = cut || self.blind.contains(&fi) || self.blind.contains(&fj);
            let off = edge_offset(fi, fj).map(|o| o * self.bias);
            let rot: Matrix3<f64> = Matrix3::identity();
            for k in 0..hw {
                let o = (e * hw + k) * 2;
                let (u, v) = ((k % c.w) as f64, (k / c.w) as f64);
                let dir = rot * Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0);
                let z = depth(&wci, &dir, self.street);
                let xj = cwj.act(&wci.act(&(dir * z)));
                let (pu, pv) = (fx * xj.x / xj.z + cx, fy * xj.y / xj.z + cy);
                let inside = xj.z > 0.05
                    && pu >= 0.0
                    && pv >= 0.0
                    && pu <= (c.w - 1) as f64
                    && pv <= (c.h - 1) as f64;
                let (c0, c1) = (c.coords1[o], c.coords1[o + 1]);
                let miss = (pu as f32 - c0).hypot(pv as f32 - c1) > self.capture;
                if inside && !blind && miss {
                    c.targets[o] = c0;
                    c.targets[o + 1] = c1;
                    c.weights[o] = 1.0;
                    c.weights[o + 1] = 1.0;
                } else if inside && !blind {
                    let (pu, pv) = (pu as f32 + off[0], pv as f32 + off[1]);
                    c.targets[o] = c0 + (pu - c0).clamp(-self.clamp, self.clamp);
                    c.targets[o + 1] = c1 + (pv - c1).clamp(-self.clamp, self.clamp);
                    c.weights[o] = 1.0;
                    c.weights[o + 1] = 1.0;
                } else {
                    c.targets[o] = c.coords1[o];
                    c.targets[o + 1] = c.coords1[o + 1];
                    c.weights[o] = 0.0;
                    c.weights[o + 1] = 0.0;
                }
            }
        }
        c.eta.iter_mut().for_each(|v| *v = 1e-3);
        Ok(())
    }
}

/// Output of driving an actor by hand.
pub struct Run {
    pub emitted: Vec<Emitted>,
    pub warnings: Vec<String>,
}

/// Feeds `inputs` then calls `stop` (when `stop`), as an executor would.
pub fn drive(
    actor: &mut dyn Actor,
    outputs: &[PortSpec],
    inputs: &[(&str, Message)],
    stop: bool,
) -> Result<Run, ActorError> {
    let mut emitted = Vec::new();
    let mut warnings = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    {
        let mut ctx = Ctx::new("test", outputs, &mut emitted, &mut rng, &mut warnings);
        actor.start(&mut ctx)?;
        for (port, m) in inputs {
            actor.step(port, m, &mut ctx)?;
        }
        if stop {
            actor.stop(&mut ctx)?;
        }
    }
    Ok(Run { emitted, warnings })
}

/// Latest Active keyframe pose per frame of a frontend's `keyframes` output, removed ones
/// dropped.
pub fn final_keyframes(run: &Run) -> std::collections::BTreeMap<u64, hislam_msgs::Pose> {
    let mut m = std::collections::BTreeMap::new();
    for e in &run.emitted {
        if let Payload::Keyframe(k) = &e.payload {
            match k.status {
                hislam_msgs::KeyframeStatus::Active => m.insert(e.frame, k.pose),
                hislam_msgs::KeyframeStatus::Removed => m.remove(&e.frame),
            };
        }
    }
    m
}

/// Sim(3) Umeyama alignment of `est` onto `gt` (camera centres; `hislam_geom::umeyama`);
/// returns the RMSE after alignment and the scale. Panics on degenerate input (test helper).
pub fn ate_sim3(est: &[Vector3<f64>], gt: &[Vector3<f64>]) -> (f64, f64) {
    let a = hislam_geom::umeyama::umeyama(est, gt, true).expect("Sim3 alignment");
    let rmse = (est
        .iter()
        .zip(gt)
        .map(|(e, g)| (a.s * (a.rot * e) + a.t - g).norm_squared())
        .sum::<f64>()
        / est.len() as f64)
        .sqrt();
    (rmse, a.s)
}
