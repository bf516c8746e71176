//! Viewer geometry: a keyframe's coarse inverse depth as coloured points, for the recorder's
//! Foxglove `PointCloud` mirrors ([`KeyframeClouds`], a [`ViewGeometry`] the binary hands to
//! the recorder) and the rerun sink. The back-projection itself is
//! [`hislam_geom::backproject_inverse_depth`].

use std::collections::{BTreeMap, BTreeSet};

use hislam_msgs::{ImageRgb8, Keyframe, KeyframeStatus, Message, Payload};
use hislam_runtime::record::{ViewGeometry, ViewPoints};

/// Coarse-grid stride of the keyframes' inverse depth (coarse pixel `u` is full-resolution
/// pixel `8u`, spec §2.4).
pub const COARSE: u32 = 8;

/// Frames whose colours are kept after newer frames arrived, unless a keyframe message named
/// them (bounds the memory of long runs; a keyframe whose frame is older gets no colour).
const KEEP_FRAMES: u64 = 2048;

/// The colours of a frame on the coarse grid: pixel `(8u, 8v)` for coarse pixel `(u, v)`,
/// `width / 8 x height / 8` of them, row-major.
pub fn coarse_colours(image: &ImageRgb8) -> (u32, u32, Vec<[u8; 3]>) {
    let (w, h) = (image.width / COARSE, image.height / COARSE);
    let data = image.data.as_slice();
    let mut out = Vec::with_capacity(w as usize * h as usize);
    for v in 0..h as usize {
        for u in 0..w as usize {
            let i = 3 * ((COARSE as usize * v) * image.width as usize + COARSE as usize * u);
            out.push(match data.get(i..i + 3) {
                Some(c) => [c[0], c[1], c[2]],
                None => [0, 0, 0],
            });
        }
    }
    (w, h, out)
}

/// The points of a keyframe in its camera frame (x right, y down, z forward; the run's scale),
/// with its camera-to-world pose, and a colour per point from `colours` (the keyframe frame's
/// [`coarse_colours`]) when it has one per coarse pixel. Pixels without a valid inverse depth
/// are left out; a grid whose size does not match its camera gives no points.
pub fn keyframe_points(kf: &Keyframe, colours: Option<&[[u8; 3]]>) -> ViewPoints {
    let cam = &kf.camera;
    let (w, h) = (kf.inv_depth.width as usize, kf.inv_depth.height as usize);
    let grid = (w == cam.width as usize && h == cam.height as usize)
        .then(|| {
            hislam_geom::backproject_inverse_depth(
                &kf.inv_depth.data,
                w,
                h,
                [cam.fx, cam.fy, cam.cx, cam.cy],
            )
        })
        .flatten();
    let (xyz, pixels) = grid.unwrap_or_default();
    let rgb = match colours {
        Some(c) if c.len() == w * h => pixels.iter().map(|&i| c[i]).collect(),
        _ => Vec::new(),
    };
    ViewPoints {
        pose: kf.pose,
        xyz,
        rgb,
    }
}

/// The recorder's [`ViewGeometry`]: remembers the coarse colours of every recorded `Frame`
/// (keyed by frame index and coarse size, so the tracker's resolution matches its keyframes)
/// and turns each active `Keyframe` message into its coloured points; a removed keyframe gets
/// an empty cloud (its points are withdrawn).
#[derive(Debug, Default)]
pub struct KeyframeClouds {
    /// (frame index, coarse width, coarse height) -> colours.
    colours: BTreeMap<(u64, u32, u32), Vec<[u8; 3]>>,
    /// Frame indices that a keyframe message named (their colours are kept).
    keyframes: BTreeSet<u64>,
    newest: u64,
}

impl KeyframeClouds {
    /// A boxed instance, for `hislam_runtime::record::RecordOptions::view`.
    pub fn boxed() -> Box<dyn ViewGeometry> {
        Box::new(KeyframeClouds::default())
    }
}

impl ViewGeometry for KeyframeClouds {
    fn observe(&mut self, msg: &Message) {
        match &msg.payload {
            Payload::Frame(f) => {
                let (w, h, c) = coarse_colours(&f.image);
                if w > 0 && h > 0 {
                    self.colours.insert((msg.meta.frame, w, h), c);
                }
                if msg.meta.frame > self.newest {
                    self.newest = msg.meta.frame;
                    let old = self.newest.saturating_sub(KEEP_FRAMES);
                    let keyframes = &self.keyframes;
                    self.colours
                        .retain(|&(f, _, _), _| f >= old || keyframes.contains(&f));
                }
            }
            Payload::Keyframe(_) => {
                self.keyframes.insert(msg.meta.frame);
            }
            _ => {}
        }
    }

    fn keyframe_points(&mut self, msg: &Message) -> Option<ViewPoints> {
        let Payload::Keyframe(kf) = &msg.payload else {
            return None;
        };
        if kf.status == KeyframeStatus::Removed {
            return Some(ViewPoints {
                pose: kf.pose,
                xyz: Vec::new(),
                rgb: Vec::new(),
            });
        }
        let key = (msg.meta.frame, kf.camera.width, kf.camera.height);
        Some(keyframe_points(
            kf,
            self.colours.get(&key).map(|c| c.as_slice()),
        ))
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use hislam_msgs::{Camera, Frame, ImageF32, Meta, Pose};

    use super::*;

    fn camera(w: u32, h: u32, f: f64) -> Camera {
        Camera {
            width: w,
            height: h,
            fx: f,
            fy: f,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            distortion: vec![],
        }
    }

    fn msg(frame: u64, payload: Payload) -> Message {
        Message {
            meta: Meta {
                seq: 0,
                frame,
                stamp_ns: frame as i64,
            },
            payload,
        }
    }

    /// A 16x8 frame: pixel (x, y) has colour (x, y, 7).
    fn frame(frame: u64) -> Message {
        let (w, h) = (16u32, 8u32);
        let data: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).flat_map(move |x| [x as u8, y as u8, 7]))
            .collect();
        msg(
            frame,
            Payload::Frame(Arc::new(Frame {
                image: ImageRgb8 {
                    width: w,
                    height: h,
                    data: data.into(),
                },
                camera: camera(w, h, 10.0),
            })),
        )
    }

    fn keyframe(frame: u64, status: KeyframeStatus) -> Message {
        msg(
            frame,
            Payload::Keyframe(Arc::new(Keyframe {
                pose: Pose {
                    t: [1.0, 2.0, 3.0],
                    q: [0.0, 0.0, 0.0, 1.0],
                },
                inv_depth: ImageF32 {
                    width: 2,
                    height: 1,
                    data: vec![0.5, 0.0].into(),
                },
                camera: camera(2, 1, 1.25),
                status,
            })),
        )
    }

    /// Keyframe points come from the inverse depth (invalid pixels dropped) with the colour of
    /// full-resolution pixel (8u, 8v) of the keyframe's frame; removed keyframes give an empty
    /// cloud.
    #[test]
    fn keyframe_clouds_colour_points_from_their_frame() {
        let mut v = KeyframeClouds::default();
        v.observe(&frame(3));
        let kf = keyframe(3, KeyframeStatus::Active);
        v.observe(&kf);
        let p = v.keyframe_points(&kf).unwrap();
        assert_eq!(p.pose.t, [1.0, 2.0, 3.0]);
        // Pixel (0, 0): ((0 - 1) / 1.25, (0 - 0.5) / 1.25, 1) * 2.
        assert_eq!(p.xyz, vec![[-1.6, -0.8, 2.0]]);
        assert_eq!(p.rgb, vec![[0, 0, 7]]);
        // No frame seen for frame 4: points without colour.
        let p = v
            .keyframe_points(&keyframe(4, KeyframeStatus::Active))
            .unwrap();
        assert_eq!((p.xyz.len(), p.rgb.len()), (1, 0));
        let p = v
            .keyframe_points(&keyframe(3, KeyframeStatus::Removed))
            .unwrap();
        assert!(p.xyz.is_empty() && p.rgb.is_empty());
        assert!(v.keyframe_points(&frame(3)).is_none());
        // Old frames' colours are dropped unless a keyframe named them.
        v.observe(&frame(5));
        v.observe(&frame(5 + KEEP_FRAMES + 1));
        assert!(v.colours.contains_key(&(3, 2, 1)));
        assert!(!v.colours.contains_key(&(5, 2, 1)));
    }
}
