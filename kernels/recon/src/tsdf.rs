//! Truncated signed distance fusion of depth images into a sparse voxel grid (spec 12.2: the
//! reference fuses its rendered depth and colour with Open3D's `VoxelBlockGrid`; this follows
//! the same rules).
//!
//! Voxel `(i, j, k)` (integers, any sign) has its centre at `((i, j, k) + 0.5) voxel` in world
//! units. Voxels live in cubic blocks of [`BLOCK`]³, allocated where a view's depth points fall
//! (the blocks along each valid pixel's ray between depths `d - trunc` and `d + trunc`, as
//! `VoxelBlockGrid` touches them). Integrating a view updates every voxel of the blocks it
//! touched:
//!
//! * the voxel centre goes to the camera, `x_c = T_cw x_w`; it is skipped unless `z > 0`;
//! * it projects to the nearest pixel `(round(fx x/z + cx), round(fy y/z + cy))`; skipped outside
//!   the image or where the depth `d` is not in `(0, depth_max]`;
//! * `sdf = d - z` (along the optical axis, as `VoxelBlockGrid`); skipped if `sdf < -trunc`;
//! * `tsdf = min(1, sdf / trunc)`, weight +1 per observation, `tsdf` and colour are the running
//!   means over the observations.

use std::collections::BTreeMap;

use hislam_geom::Se3;

use crate::{ReconError, check_size};

/// Voxels per block side.
pub const BLOCK: usize = 8;
const BLOCK_VOXELS: usize = BLOCK * BLOCK * BLOCK;

/// A pinhole camera (OpenCV axes, pixel centres at integer coordinates), in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pinhole {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// One depth image with its colour and pose.
#[derive(Clone, Copy, Debug)]
pub struct DepthView<'a> {
    pub camera: Pinhole,
    /// World-to-camera pose `T_cw`.
    pub t_cw: Se3,
    /// z-depth per pixel (row-major, world units); `<= 0` or non-finite means no depth.
    pub depth: &'a [f32],
    /// Linear RGB in `[0, 1]` per pixel, interleaved (`3 * width * height` values).
    pub color: &'a [f32],
}

/// Fusion parameters, in world units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TsdfParams {
    /// Voxel edge length (spec 12.2: 0.006 on Replica, 0.01 in the reference's demo).
    pub voxel: f64,
    /// Truncation distance (spec 12.2: 8 voxels, Open3D's default multiplier).
    pub trunc: f64,
    /// Depths beyond this are ignored (spec 12.2: 5).
    pub depth_max: f64,
}

impl TsdfParams {
    /// The spec's parameters for a voxel size: truncation 8 voxels, maximum depth 5.
    pub fn with_voxel(voxel: f64) -> TsdfParams {
        TsdfParams {
            voxel,
            trunc: 8.0 * voxel,
            depth_max: 5.0,
        }
    }

    fn validate(&self) -> Result<(), ReconError> {
        let pos = |name, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ReconError::Param {
                    name,
                    reason: format!("must be finite and > 0, got {v}"),
                })
            }
        };
        pos("voxel", self.voxel)?;
        pos("trunc", self.trunc)?;
        pos("depth_max", self.depth_max)
    }
}

/// One block of voxels, `x` fastest: index `(z * BLOCK + y) * BLOCK + x`.
#[derive(Clone, Debug)]
pub(crate) struct Block {
    pub(crate) tsdf: Vec<f32>,
    pub(crate) weight: Vec<f32>,
    pub(crate) color: Vec<[f32; 3]>,
}

impl Block {
    fn new() -> Block {
        Block {
            tsdf: vec![1.0; BLOCK_VOXELS],
            weight: vec![0.0; BLOCK_VOXELS],
            color: vec![[0.0; 3]; BLOCK_VOXELS],
        }
    }
}

/// A sparse TSDF volume.
#[derive(Clone, Debug)]
pub struct TsdfVolume {
    pub(crate) params: TsdfParams,
    /// Blocks by block coordinate (voxel `i` is in block `i.div_euclid(BLOCK)`).
    pub(crate) blocks: BTreeMap<[i32; 3], Block>,
}

impl TsdfVolume {
    /// An empty volume; refuses non-positive or non-finite parameters.
    pub fn new(params: TsdfParams) -> Result<TsdfVolume, ReconError> {
        params.validate()?;
        Ok(TsdfVolume {
            params,
            blocks: BTreeMap::new(),
        })
    }

    /// The parameters the volume was made with.
    pub fn params(&self) -> TsdfParams {
        self.params
    }

    /// Number of allocated blocks (each [`BLOCK`]³ voxels).
    pub fn blocks(&self) -> usize {
        self.blocks.len()
    }

    /// Fuses one view (see the module documentation). Returns the number of voxel updates.
    pub fn integrate(&mut self, view: &DepthView) -> Result<u64, ReconError> {
        let cam = view.camera;
        let (w, h) = (cam.width as usize, cam.height as usize);
        check_size("depth", view.depth.len(), w * h)?;
        check_size("color", view.color.len(), 3 * w * h)?;
        for (name, v) in [
            ("fx", cam.fx),
            ("fy", cam.fy),
            ("cx", cam.cx),
            ("cy", cam.cy),
        ] {
            if !v.is_finite() || ((name == "fx" || name == "fy") && v <= 0.0) {
                return Err(ReconError::Param {
                    name,
                    reason: format!("bad intrinsic {v}"),
                });
            }
        }
        if !view.t_cw.is_finite() {
            return Err(ReconError::Param {
                name: "t_cw",
                reason: "pose is not finite".into(),
            });
        }
        let p = self.params;
        let rc = view.t_cw.rotation_matrix();
        let tc = view.t_cw.t;
        let t_wc = view.t_cw.inverse();
        let rw = t_wc.rotation_matrix();
        let tw = t_wc.t;
        let bl = p.voxel * BLOCK as f64;
        // The blocks this view touches, sorted and unique.
        let mut keys: Vec<[i32; 3]> = Vec::new();
        for v in 0..h {
            for u in 0..w {
                let d = view.depth[v * w + u] as f64;
                if !(d > 0.0 && d <= p.depth_max) {
                    continue;
                }
                // The blocks along the ray between depths d - trunc and d + trunc, sampled every
                // half block side (and at both ends).
                let (t0, t1) = ((d - p.trunc).max(0.0), d + p.trunc);
                let steps = ((t1 - t0) / (0.5 * bl)).ceil().max(1.0) as usize;
                let ray = [
                    (u as f64 - cam.cx) / cam.fx,
                    (v as f64 - cam.cy) / cam.fy,
                    1.0,
                ];
                for s in 0..=steps {
                    let t = t0 + (t1 - t0) * s as f64 / steps as f64;
                    let xw: [f64; 3] = std::array::from_fn(|r| {
                        t * (rw[(r, 0)] * ray[0] + rw[(r, 1)] * ray[1] + rw[(r, 2)] * ray[2])
                            + tw[r]
                    });
                    keys.push(std::array::from_fn(|a| (xw[a] / bl).floor() as i32));
                }
            }
        }
        keys.sort_unstable();
        keys.dedup();
        let mut updates = 0u64;
        for key in keys {
            let block = self.blocks.entry(key).or_insert_with(Block::new);
            for z in 0..BLOCK {
                for y in 0..BLOCK {
                    for x in 0..BLOCK {
                        let g = [
                            key[0] as i64 * BLOCK as i64 + x as i64,
                            key[1] as i64 * BLOCK as i64 + y as i64,
                            key[2] as i64 * BLOCK as i64 + z as i64,
                        ];
                        let xw: [f64; 3] = std::array::from_fn(|a| (g[a] as f64 + 0.5) * p.voxel);
                        let xc: [f64; 3] = std::array::from_fn(|r| {
                            rc[(r, 0)] * xw[0] + rc[(r, 1)] * xw[1] + rc[(r, 2)] * xw[2] + tc[r]
                        });
                        if xc[2] <= 0.0 {
                            continue;
                        }
                        let uf = (cam.fx * xc[0] / xc[2] + cam.cx + 0.5).floor();
                        let vf = (cam.fy * xc[1] / xc[2] + cam.cy + 0.5).floor();
                        if !(uf >= 0.0 && vf >= 0.0 && uf < w as f64 && vf < h as f64) {
                            continue;
                        }
                        let pix = vf as usize * w + uf as usize;
                        let d = view.depth[pix] as f64;
                        if !(d > 0.0 && d <= p.depth_max) {
                            continue;
                        }
                        let sdf = d - xc[2];
                        if sdf < -p.trunc {
                            continue;
                        }
                        let tsdf = (sdf / p.trunc).min(1.0) as f32;
                        let i = (z * BLOCK + y) * BLOCK + x;
                        let wt = block.weight[i];
                        let wn = wt + 1.0;
                        block.tsdf[i] = (block.tsdf[i] * wt + tsdf) / wn;
                        let c = &view.color[3 * pix..3 * pix + 3];
                        for (k, ck) in block.color[i].iter_mut().enumerate() {
                            *ck = (*ck * wt + c[k]) / wn;
                        }
                        block.weight[i] = wn;
                        updates += 1;
                    }
                }
            }
        }
        Ok(updates)
    }
}
