//! The tracking actors' poses on messages and in snapshots. The frontend keeps world-to-camera
//! poses `T_cw` as [`hislam_geom::Se3`] (all SE(3) maths is `hislam_geom`'s); messages carry them
//! either as `T_cw` in the `t_cw` / `q_cw` fields of flow and BA requests and replies, or as
//! camera-to-world `T_wc` in a [`Pose`]. Quaternions are **xyzw** throughout, as in
//! [`Se3::to_data`].
//!
//! The `T_cw` fields are read back exactly as written (the quaternion is not renormalised), so a
//! pose that crosses a request, a reply or a snapshot keeps its bits.

use hislam_geom::{Se3, Vec3};
use hislam_msgs::Pose;
use nalgebra::{Quaternion, UnitQuaternion};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// The pose with translation `t` (world units) and unit xyzw quaternion `q`, taken as they are
/// (not renormalised: the solvers renormalise their input).
pub fn from_parts(t: [f64; 3], q: [f64; 4]) -> Se3 {
    Se3::new(
        UnitQuaternion::new_unchecked(Quaternion::new(q[3], q[0], q[1], q[2])),
        Vec3::from(t),
    )
}

/// Translation (world units) and xyzw quaternion of `p`, the inverse of [`from_parts`].
pub fn parts(p: &Se3) -> ([f64; 3], [f64; 4]) {
    let d = p.to_data();
    ([d[0], d[1], d[2]], [d[3], d[4], d[5], d[6]])
}

/// A world-to-camera pose `T_cw` as the message convention, camera-to-world `T_wc`.
pub fn to_pose_wc(t_cw: &Se3) -> Pose {
    let (t, q) = parts(&t_cw.inverse());
    Pose { t, q }
}

/// A camera-to-world message pose `T_wc` (its quaternion normalised) as world-to-camera `T_cw`.
pub fn from_pose_wc(p: &Pose) -> Se3 {
    let q = Quaternion::new(p.q[3], p.q[0], p.q[1], p.q[2]);
    Se3::new(UnitQuaternion::new_normalize(q), Vec3::from(p.t)).inverse()
}

/// Serde for an [`Se3`] field (`#[serde(with = "pose::serde_cw")]`): the struct `{ q, t }`
/// (xyzw quaternion, translation), read back bit for bit.
pub mod serde_cw {
    use super::*;

    #[derive(Serialize, Deserialize)]
    struct Cw {
        q: [f64; 4],
        t: [f64; 3],
    }

    pub fn serialize<S: Serializer>(p: &Se3, s: S) -> Result<S::Ok, S::Error> {
        let (t, q) = parts(p);
        Cw { q, t }.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Se3, D::Error> {
        let Cw { q, t } = Cw::deserialize(d)?;
        Ok(from_parts(t, q))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_geom::Vec6;

    #[test]
    fn message_conventions_roundtrip() {
        let a = Se3::exp(&Vec6::new(0.1, 0.2, 0.3, 0.1, 0.0, -0.2));
        let (t, q) = parts(&a);
        assert_eq!(from_parts(t, q), a);
        let back = from_pose_wc(&to_pose_wc(&a));
        assert!((back.t - a.t).norm() < 1e-12);
        assert!(back.rot.angle_to(&a.rot) < 1e-12);
        // T_wc maps the camera origin to the camera centre in the world.
        let wc = to_pose_wc(&a);
        let c = a.inverse().act(&Vec3::zeros());
        assert!((Vec3::from(wc.t) - c).norm() < 1e-12);
        // Snapshots keep the layout `{ q, t }` of the earlier frontend pose type, and every bit.
        #[derive(Serialize, Deserialize)]
        struct S(#[serde(with = "serde_cw")] Se3);
        let bytes = postcard::to_allocvec(&S(a)).unwrap();
        let mut want = Vec::new();
        for v in q.iter().chain(&t) {
            want.extend_from_slice(&postcard::to_allocvec(v).unwrap());
        }
        assert_eq!(bytes, want);
        assert_eq!(postcard::from_bytes::<S>(&bytes).unwrap().0, a);
    }
}
