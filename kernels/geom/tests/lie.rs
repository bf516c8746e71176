//! Lie-group identities and Jacobians against finite differences.

#![allow(clippy::needless_range_loop)]

use hislam_geom::{Se3, Sim3, Vec3, Vec4, Vec6, Vec7, hat};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(7)
}

fn rand_vec6(r: &mut ChaCha8Rng, scale: f64) -> Vec6 {
    Vec6::from_fn(|_, _| r.random_range(-1.0..1.0) * scale)
}

fn rand_vec7(r: &mut ChaCha8Rng, scale: f64) -> Vec7 {
    Vec7::from_fn(|_, _| r.random_range(-1.0..1.0) * scale)
}

fn close_se3(a: &Se3, b: &Se3, tol: f64) -> bool {
    (a.matrix() - b.matrix()).abs().max() < tol
}

fn sim3_matrix(s: &Sim3) -> nalgebra::Matrix4<f64> {
    let mut m = nalgebra::Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(s.rotation_matrix() * s.s));
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&s.t);
    m
}

#[test]
fn se3_exp_log_roundtrip() {
    let mut r = rng();
    for scale in [1e-9, 1e-6, 1e-3, 0.1, 1.0, 2.5] {
        for _ in 0..50 {
            let mut xi = rand_vec6(&mut r, scale);
            // Keep the angle below π, where log is the inverse of exp.
            let n = xi.fixed_rows::<3>(3).norm();
            if n > 3.0 {
                xi.fixed_rows_mut::<3>(3).scale_mut(3.0 / n);
            }
            let back = Se3::exp(&xi).log();
            assert!(
                (back - xi).norm() < 1e-9 * (1.0 + xi.norm()),
                "{xi} vs {back}"
            );
            let x = Se3::exp(&xi);
            assert!(close_se3(&Se3::exp(&x.log()), &x, 1e-10));
        }
    }
}

#[test]
fn se3_exp_log_edge_cases() {
    // A long translation with a rotation far below the series thresholds, and a large rotation.
    for xi in [
        [0.1, -0.2, 0.3, 0.4, -0.5, 0.2],
        [1.0, 2.0, -3.0, 1e-9, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 2.5, 0.3],
    ] {
        let xi = Vec6::from_column_slice(&xi);
        let t = Se3::exp(&xi);
        assert!((t.log() - xi).abs().max() < 1e-9, "{xi} vs {}", t.log());
        let id = t.compose(&t.inverse());
        assert!(id.t.norm() < 1e-12 && id.rot.angle() < 1e-12);
    }
}

#[test]
fn se3_interpolation() {
    let a = Se3::exp(&Vec6::new(0.1, 0.2, 0.3, 0.1, 0.0, -0.2));
    let b = Se3::exp(&Vec6::new(0.5, -0.2, 0.1, -0.3, 0.2, 0.1));
    assert!(close_se3(&a.interpolate(&b, 0.0), &a, 1e-12));
    assert!(close_se3(&a.interpolate(&b, 1.0), &b, 1e-12));
    // Halfway twice is the whole way; a = 2 repeats the motion from a to b once more.
    let m = a.interpolate(&b, 0.5);
    assert!(close_se3(&(m * a.inverse() * m), &b, 1e-12));
    let d = b * a.inverse();
    assert!(close_se3(&a.interpolate(&b, 2.0), &(d * d * a), 1e-12));
}

#[test]
fn se3_exp_matches_matrix_exponential() {
    let mut r = rng();
    for _ in 0..20 {
        let xi = rand_vec6(&mut r, 1.0);
        let mut g = nalgebra::Matrix4::zeros();
        g.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&hat(&xi.fixed_rows::<3>(3).into_owned()));
        g.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&xi.fixed_rows::<3>(0));
        assert!((g.exp() - Se3::exp(&xi).matrix()).abs().max() < 1e-12);
    }
}

#[test]
fn se3_group_laws_and_data_layout() {
    let mut r = rng();
    let a = Se3::exp(&rand_vec6(&mut r, 1.0));
    let b = Se3::exp(&rand_vec6(&mut r, 1.0));
    assert!(close_se3(&(a * a.inverse()), &Se3::identity(), 1e-12));
    assert!(((a * b).matrix() - a.matrix() * b.matrix()).abs().max() < 1e-12);
    let p = Vec3::new(0.3, -1.0, 2.0);
    assert!(((a * b).act(&p) - a.act(&b.act(&p))).norm() < 1e-12);
    let d = a.to_data();
    assert!(close_se3(
        &Se3::from_data(&d).unwrap_or_default(),
        &a,
        1e-15
    ));
    // xyzw layout: a rotation of 90° about z has q = (0, 0, sin45°, cos45°).
    let rz = Se3::exp(&Vec6::new(
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        std::f64::consts::FRAC_PI_2,
    ));
    let dz = rz.to_data();
    assert!((dz[5] - 0.5f64.sqrt()).abs() < 1e-12 && (dz[6] - 0.5f64.sqrt()).abs() < 1e-12);
    assert!(Se3::from_data(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).is_none());
    assert!(Se3::from_data(&[f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).is_none());
}

#[test]
fn se3_adjoint_identity() {
    let mut r = rng();
    for _ in 0..20 {
        let t = Se3::exp(&rand_vec6(&mut r, 1.5));
        let xi = rand_vec6(&mut r, 0.7);
        let lhs = t * Se3::exp(&xi) * t.inverse();
        let rhs = Se3::exp(&(t.adjoint() * xi));
        assert!(close_se3(&lhs, &rhs, 1e-11));
        // Ad(a b) = Ad(a) Ad(b), Ad(a⁻¹) = Ad(a)⁻¹
        let u = Se3::exp(&rand_vec6(&mut r, 1.0));
        assert!(((t * u).adjoint() - t.adjoint() * u.adjoint()).abs().max() < 1e-11);
        assert!(
            (t.inverse().adjoint() * t.adjoint() - hislam_geom::Mat6::identity())
                .abs()
                .max()
                < 1e-11
        );
    }
}

#[test]
fn homogeneous_action_jacobian_vs_finite_differences() {
    // d/dξ [Exp(ξ)·T·[X,d]]_{0:3} at ξ = 0 is [d·I | −[x']×] (spec §6.4).
    let mut r = rng();
    let t = Se3::exp(&rand_vec6(&mut r, 1.0));
    let x = Vec4::new(0.2, -0.4, 1.0, 0.6);
    let y = t.act_h(&x);
    let xp = y.xyz();
    let h = 1e-6;
    for k in 0..6 {
        let mut e = Vec6::zeros();
        e[k] = h;
        let yp = t.retract(&e).act_h(&x);
        let ym = t.retract(&(-e)).act_h(&x);
        let fd = (yp - ym).xyz() / (2.0 * h);
        let expected = if k < 3 {
            let mut v = Vec3::zeros();
            v[k] = x.w;
            v
        } else {
            let mut w = Vec3::zeros();
            w[k - 3] = 1.0;
            -hat(&xp) * w
        };
        assert!(
            (fd - expected).norm() < 1e-7,
            "col {k}: fd {fd} vs {expected}"
        );
    }
}

#[test]
fn sim3_exp_log_roundtrip_and_matrix_exponential() {
    let mut r = rng();
    for scale in [1e-9, 1e-5, 0.1, 1.0] {
        for _ in 0..30 {
            let xi = rand_vec7(&mut r, scale);
            let x = Sim3::exp(&xi);
            let back = x.log();
            assert!(
                (back - xi).norm() < 1e-9 * (1.0 + xi.norm()),
                "{xi} vs {back}"
            );
            let mut g = nalgebra::Matrix4::zeros();
            g.fixed_view_mut::<3, 3>(0, 0).copy_from(
                &(hat(&xi.fixed_rows::<3>(3).into_owned()) + nalgebra::Matrix3::identity() * xi[6]),
            );
            g.fixed_view_mut::<3, 1>(0, 3)
                .copy_from(&xi.fixed_rows::<3>(0));
            assert!((g.exp() - sim3_matrix(&x)).abs().max() < 1e-11);
        }
    }
}

#[test]
fn sim3_group_laws_adjoint_and_action() {
    let mut r = rng();
    for _ in 0..20 {
        let a = Sim3::exp(&rand_vec7(&mut r, 1.0));
        let b = Sim3::exp(&rand_vec7(&mut r, 1.0));
        assert!(
            (sim3_matrix(&(a * b)) - sim3_matrix(&a) * sim3_matrix(&b))
                .abs()
                .max()
                < 1e-11
        );
        assert!(
            (sim3_matrix(&(a * a.inverse())) - nalgebra::Matrix4::identity())
                .abs()
                .max()
                < 1e-12
        );
        let xi = rand_vec7(&mut r, 0.5);
        let lhs = a * Sim3::exp(&xi) * a.inverse();
        let rhs = Sim3::exp(&(a.adjoint() * xi));
        assert!((sim3_matrix(&lhs) - sim3_matrix(&rhs)).abs().max() < 1e-10);
        // Homogeneous action [sRX + d t, d] equals the point action on X/d, scaled by d.
        let x = Vec4::new(0.3, 0.1, 1.0, 0.5);
        let y = a.act_h(&x);
        let p = a.act(&(x.xyz() / x.w)) * x.w;
        assert!((y.xyz() - p).norm() < 1e-12 && y.w == x.w);
        let d = a.to_data();
        let back = Sim3::from_data(&d).unwrap_or_default();
        assert!((sim3_matrix(&back) - sim3_matrix(&a)).abs().max() < 1e-14);
    }
    assert!(Sim3::from_data(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0]).is_none());
}

#[test]
fn sim3_homogeneous_jacobian_scale_column() {
    // d/dσ of Exp(σ e_7)·[X, d] = [x', 0]: the scale column of the Sim3 Jacobian (spec §9.3).
    let mut r = rng();
    let a = Sim3::exp(&rand_vec7(&mut r, 1.0));
    let x = Vec4::new(0.2, -0.4, 1.0, 0.6);
    let xp = a.act_h(&x).xyz();
    let h = 1e-6;
    let mut e = Vec7::zeros();
    e[6] = h;
    let fd = (a.retract(&e).act_h(&x) - a.retract(&(-e)).act_h(&x)).xyz() / (2.0 * h);
    assert!((fd - xp).norm() < 1e-8);
}
