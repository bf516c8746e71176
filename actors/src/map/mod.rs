//! The Gaussian map in the SLAM graph (spec 10, 11.3, 12.1): `map.update` (the map's rendering
//! side: keyframes in, mapping iterations, the joint refinement at the end, the final map out),
//! `map.adam` (the optimiser, a request/reply cycle with `map.update`), `map.deform` (anchored
//! deformation on keyframe pose updates, also a request/reply cycle), and the sinks that write
//! `map.ply` and the evaluation renders.
//!
//! Conventions at this boundary: messages carry poses as in `hislam_msgs` (camera-to-world
//! `T_wc` in [`Pose`], world-to-camera `T_cw` where a field says so, quaternions **xyzw**); the
//! Gaussians' own rotations are **wxyz** (kernels/splat). The conversions live here, once.

use hislam_geom::Se3;
use hislam_msgs::{F32s, GaussianParams, GaussianSet, Pose};
use hislam_runtime::{ActorFactory, Registry};
use hislam_splat::deform::RigidCw;
use hislam_splat::{GaussianGrads, GaussianStep, Gaussians};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

pub mod adam;
pub mod deform;
pub mod render;
pub mod update;

/// The CPU splatting kernels' spawner over the runtime's worker threads (the kernels create
/// none, and neither do actors).
struct RuntimeWorkers;

impl hislam_splat::cpu::Spawn for RuntimeWorkers {
    fn run(&self, workers: usize, job: &(dyn Fn(usize) + Sync)) {
        hislam_runtime::workers::run(workers, job);
    }
}

static RUNTIME_WORKERS: RuntimeWorkers = RuntimeWorkers;

/// The most worker threads a map actor's `threads` param may ask for.
pub const MAX_THREADS: usize = 64;

/// Checks a map actor's `threads` param: 1 to [`MAX_THREADS`].
pub(crate) fn check_threads(threads: usize) -> Result<(), hislam_runtime::ParamError> {
    if (1..=MAX_THREADS).contains(&threads) {
        Ok(())
    } else {
        Err(hislam_runtime::ParamError::new(
            Some("threads"),
            format!("must be in 1..={MAX_THREADS}, got {threads}"),
        ))
    }
}

/// `threads` workers for the CPU splatting kernels (1 or 0: the calling thread alone), for the
/// map actors and the binary's own commands (`hislam fit-map`, `hislam bench splat`). Their
/// results do not depend on the count (`hislam_splat::cpu::par`).
pub fn par(threads: usize) -> hislam_splat::cpu::Par {
    if threads <= 1 {
        hislam_splat::cpu::Par::SERIAL
    } else {
        hislam_splat::cpu::Par::new(threads, &RUNTIME_WORKERS)
    }
}

/// Registers the map actor types.
pub fn register(r: &mut Registry) {
    r.register(ActorFactory {
        type_name: "map.update",
        doc: "online Gaussian map: seeds each keyframe's Gaussians, mapping iterations over the window, joint pose+map refinement at the end (spec 10, 11.3)",
        inputs: update::INPUTS,
        outputs: update::OUTPUTS,
        params_schema: || schemars::schema_for!(update::MapUpdateParams),
        build: update::MapUpdate::build,
    });
    r.register(ActorFactory {
        type_name: "map.adam",
        doc: "Adam for the map (spec 10.8): holds the moments and learning rates, answers gradients with the step",
        inputs: adam::INPUTS,
        outputs: adam::OUTPUTS,
        params_schema: || schemars::schema_for!(adam::MapAdamParams),
        build: adam::MapAdam::build,
    });
    r.register(ActorFactory {
        type_name: "map.deform",
        doc: "anchored map deformation (spec 10.9, reference bugs fixed): moves each Gaussian with its keyframe",
        inputs: deform::INPUTS,
        outputs: deform::OUTPUTS,
        params_schema: || schemars::schema_for!(deform::MapDeformParams),
        build: deform::MapDeform::build,
    });
    r.register(render::PLY_FACTORY);
    r.register(render::RENDERS_FACTORY);
}

fn flat<const W: usize>(v: &[[f32; W]]) -> F32s {
    v.as_flattened().into()
}

fn chunks<const W: usize>(v: &[f32], what: &str, n: usize) -> Result<Vec<[f32; W]>, String> {
    if v.len() != W * n {
        return Err(format!(
            "{what}: {} values for {n} Gaussians (need {})",
            v.len(),
            W * n
        ));
    }
    Ok(v.chunks_exact(W)
        .map(|c| std::array::from_fn(|i| c[i]))
        .collect())
}

/// Message form of a set of Gaussians.
pub fn set_from_gaussians(g: &Gaussians) -> GaussianSet {
    GaussianSet {
        params: GaussianParams {
            means: flat(&g.means),
            rotations: flat(&g.rotations),
            log_scales: flat(&g.log_scales),
            opacity_logits: g.opacity_logits.as_slice().into(),
            colors: flat(&g.colors),
        },
        anchors: g.anchors.clone(),
    }
}

/// Kernel form of a message's Gaussians, sizes checked.
pub fn gaussians_from_set(s: &GaussianSet) -> Result<Gaussians, String> {
    let n = s.anchors.len();
    let p = &s.params;
    if p.opacity_logits.len() != n {
        return Err(format!(
            "{} opacities for {n} anchors",
            p.opacity_logits.len()
        ));
    }
    Ok(Gaussians {
        means: chunks(&p.means, "means", n)?,
        rotations: chunks(&p.rotations, "rotations", n)?,
        log_scales: chunks(&p.log_scales, "log_scales", n)?,
        opacity_logits: p.opacity_logits.to_vec(),
        colors: chunks(&p.colors, "colors", n)?,
        anchors: s.anchors.clone(),
    })
}

/// Message form of a gradient.
pub fn params_from_grads(g: &GaussianGrads) -> GaussianParams {
    GaussianParams {
        means: flat(&g.means),
        rotations: flat(&g.rotations),
        log_scales: flat(&g.log_scales),
        opacity_logits: g.opacity_logits.as_slice().into(),
        colors: flat(&g.colors),
    }
}

/// Kernel form of a gradient message for `n` Gaussians (no 2D statistics, no pose).
pub fn grads_from_params(p: &GaussianParams, n: usize) -> Result<GaussianGrads, String> {
    if p.opacity_logits.len() != n {
        return Err(format!(
            "{} opacity gradients for {n} Gaussians",
            p.opacity_logits.len()
        ));
    }
    Ok(GaussianGrads {
        means: chunks(&p.means, "means", n)?,
        rotations: chunks(&p.rotations, "rotations", n)?,
        log_scales: chunks(&p.log_scales, "log_scales", n)?,
        opacity_logits: p.opacity_logits.to_vec(),
        colors: chunks(&p.colors, "colors", n)?,
        mean2d_norm: vec![0.0; n],
        pose: [0.0; 6],
    })
}

/// Message form of an optimiser step.
pub fn params_from_step(s: &GaussianStep) -> GaussianParams {
    GaussianParams {
        means: flat(&s.means),
        rotations: flat(&s.rotations),
        log_scales: flat(&s.log_scales),
        opacity_logits: s.opacity_logits.as_slice().into(),
        colors: flat(&s.colors),
    }
}

/// Kernel form of a step message for `n` Gaussians.
pub fn step_from_params(p: &GaussianParams, n: usize) -> Result<GaussianStep, String> {
    if p.opacity_logits.len() != n {
        return Err(format!(
            "{} opacity steps for {n} Gaussians",
            p.opacity_logits.len()
        ));
    }
    Ok(GaussianStep {
        means: chunks(&p.means, "means", n)?,
        rotations: chunks(&p.rotations, "rotations", n)?,
        log_scales: chunks(&p.log_scales, "log_scales", n)?,
        opacity_logits: p.opacity_logits.to_vec(),
        colors: chunks(&p.colors, "colors", n)?,
    })
}

/// `T_cw` of a camera-to-world [`Pose`] (`None` if not finite).
pub fn se3_cw_of_pose(p: &Pose) -> Option<Se3> {
    let twc = Se3::from_data(&[p.t[0], p.t[1], p.t[2], p.q[0], p.q[1], p.q[2], p.q[3]])?;
    Some(twc.inverse())
}

/// The camera-to-world [`Pose`] of a `T_cw`.
pub fn pose_of_se3_cw(t_cw: &Se3) -> Pose {
    let d = t_cw.inverse().to_data();
    Pose {
        t: [d[0], d[1], d[2]],
        q: [d[3], d[4], d[5], d[6]],
    }
}

/// `T_cw` from translation and **xyzw** quaternion (message fields `t_cw`, `q_cw`).
pub fn se3_of_parts(t: [f64; 3], q: [f64; 4]) -> Option<Se3> {
    Se3::from_data(&[t[0], t[1], t[2], q[0], q[1], q[2], q[3]])
}

/// Translation and **xyzw** quaternion of a `T_cw`.
pub fn parts_of_se3(t: &Se3) -> ([f64; 3], [f64; 4]) {
    let d = t.to_data();
    ([d[0], d[1], d[2]], [d[3], d[4], d[5], d[6]])
}

/// The kernels' world-to-camera form of a `T_cw`.
pub fn rigid_of_se3(t: &Se3) -> RigidCw {
    let r = t.rotation_matrix();
    RigidCw {
        rot: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
        t: [t.t.x, t.t.y, t.t.z],
    }
}

/// A `T_cw` from the kernels' form (the rotation re-orthonormalised through its quaternion).
pub fn se3_of_rigid(r: &RigidCw) -> Se3 {
    let m = nalgebra::Matrix3::from_fn(|i, j| r.rot[i][j]);
    let rot = UnitQuaternion::from_matrix(&m);
    let q: Quaternion<f64> = *rot.quaternion();
    Se3::new(
        UnitQuaternion::new_normalize(q),
        Vector3::new(r.t[0], r.t[1], r.t[2]),
    )
}
