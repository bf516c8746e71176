//! ATE against numbers computed by evo (see fixtures/make_evo_fixture.py), and TUM parsing errors.

#![allow(clippy::needless_range_loop)]

use hislam_geom::ate::DEFAULT_MAX_DT;
use hislam_geom::{Align, AteError, Se3, Sim3, Vec3, Vec7, evaluate, tum, umeyama};

fn fixture(name: &str) -> String {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    std::fs::read_to_string(&p)
        .unwrap_or_else(|e| panic!("cannot read fixture {}: {e}", p.display()))
}

#[test]
fn matches_evo_to_1e4() {
    let json: serde_json::Value =
        serde_json::from_str(&fixture("evo_ate.json")).expect("evo_ate.json is valid JSON");
    assert_eq!(json["max_diff"].as_f64(), Some(DEFAULT_MAX_DT));
    let gt = tum::parse(&fixture("gt_fr1_rpy_excerpt.txt")).expect("gt parses");
    assert_eq!(gt.len(), 200);
    let results = json["results"].as_array().expect("results array");
    assert_eq!(results.len(), 6);
    for r in results {
        let est = tum::parse(&fixture(r["est"].as_str().expect("est"))).expect("est parses");
        let align: Align = r["align"]
            .as_str()
            .expect("align")
            .parse()
            .expect("align name");
        let rep = evaluate(&gt, &est, align, DEFAULT_MAX_DT).expect("evaluates");
        let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        assert_eq!(rep.pairs as u64, r["pairs"].as_u64().unwrap_or(0), "{r}");
        for (name, ours) in [
            ("rmse", rep.rmse),
            ("mean", rep.mean),
            ("median", rep.median),
            ("std", rep.std),
            ("min", rep.min),
            ("max", rep.max),
        ] {
            assert!(
                (ours - f(name)).abs() < 1e-4,
                "{name}: ours {ours} evo {} ({r})",
                f(name)
            );
            // In fact they agree to rounding.
            assert!(
                (ours - f(name)).abs() < 1e-9,
                "{name}: ours {ours} evo {} ({r})",
                f(name)
            );
        }
        assert!(
            (rep.transform.s - f("scale")).abs() < 1e-9,
            "scale {} vs {r}",
            rep.transform.s
        );
        let text = rep.to_string();
        assert!(text.contains("rmse") && text.contains("scale"), "{text}");
    }
}

#[test]
fn umeyama_recovers_a_known_similarity() {
    let truth = Sim3::exp(&Vec7::from_column_slice(&[
        0.5, -0.2, 1.0, 0.3, -0.6, 0.9, -0.8,
    ]));
    let x: Vec<Vec3> = (0..30)
        .map(|k| {
            let a = k as f64;
            Vec3::new(a.sin(), (0.7 * a).cos(), 0.1 * a)
        })
        .collect();
    let y: Vec<Vec3> = x.iter().map(|p| truth.act(p)).collect();
    let s = umeyama(&x, &y, true).expect("aligns");
    assert!((s.s - truth.s).abs() < 1e-12);
    assert!((s.t - truth.t).norm() < 1e-12);
    assert!(s.rot.angle_to(&truth.rot) < 1e-12);
    // Reflection case: mirrored data still yields a proper rotation.
    let ym: Vec<Vec3> = x.iter().map(|p| Vec3::new(-p.x, p.y, p.z)).collect();
    let m = umeyama(&x, &ym, false).expect("aligns");
    assert!((m.rotation_matrix().determinant() - 1.0).abs() < 1e-12);
    assert!(umeyama(&x[..2], &y[..2], true).is_err());
    let same = vec![Vec3::new(1.0, 2.0, 3.0); 5];
    assert!(umeyama(&same, &same, true).is_err());
}

#[test]
fn perfect_estimate_has_zero_error_and_recovers_scale() {
    let gt = tum::parse(&fixture("gt_fr1_rpy_excerpt.txt")).expect("gt parses");
    let s = Sim3::exp(&Vec7::from_column_slice(&[
        1.0,
        2.0,
        3.0,
        0.1,
        0.2,
        0.3,
        0.5f64.ln(),
    ]));
    let est: Vec<_> = gt
        .iter()
        .map(|p| tum::StampedPose {
            stamp: p.stamp + 0.002,
            pose: Se3::new(s.rot * p.pose.rot, s.act(&p.pose.t)),
        })
        .collect();
    let rep = evaluate(&gt, &est, Align::Sim3, DEFAULT_MAX_DT).expect("evaluates");
    assert_eq!(rep.pairs, gt.len());
    assert!(rep.rmse < 1e-9 && rep.max < 1e-9, "{rep}");
    assert!((rep.transform.s - 2.0).abs() < 1e-9);
    // Round trip through the TUM writer.
    let back = tum::parse(&tum::format(&est)).expect("own output parses");
    assert_eq!(back.len(), est.len());
    assert!((back[7].pose.t - est[7].pose.t).norm() < 1e-8);
    // Time offset beyond max_dt: nothing matches, clear error.
    let late: Vec<_> = gt
        .iter()
        .map(|p| tum::StampedPose {
            stamp: p.stamp + 100.0,
            pose: p.pose,
        })
        .collect();
    let e = evaluate(&gt, &late, Align::Sim3, DEFAULT_MAX_DT).unwrap_err();
    assert!(
        matches!(e, AteError::TooFewMatches { matched: 0, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("only 0 pose pairs"), "{e}");
}

#[test]
fn tum_errors_name_the_line() {
    let ok = "# c\n\n1.0 0 0 0 0 0 0 1\n2.0\t1 2 3 0 0 0 2\n";
    let p = tum::parse(ok).expect("parses");
    assert_eq!(p.len(), 2);
    assert!(
        (p[1].pose.rot.quaternion().w - 1.0).abs() < 1e-15,
        "normalised"
    );
    let cases = [
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", 2, "expected 8 fields"),
        ("# h\n1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n", 3, "not a number"),
        ("1 0 0 NaN 0 0 0 1\n", 1, "not finite"),
        ("1 0 0 0 0 0 0 inf\n", 1, "not finite"),
        ("1 0 0 0 0 0 0 0\n", 1, "zero norm"),
        ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", 2, "not after"),
    ];
    for (text, line, what) in cases {
        let e = tum::parse(text).unwrap_err();
        assert_eq!(e.line, line, "{text:?}: {e}");
        assert!(e.to_string().contains(what), "{text:?}: {e}");
        assert!(e.to_string().starts_with(&format!("line {line}:")), "{e}");
    }
    let few = tum::parse("1 0 0 0 0 0 0 1\n2 1 0 0 0 0 0 1\n").expect("parses");
    let e = evaluate(&few, &few, Align::Sim3, DEFAULT_MAX_DT).unwrap_err();
    assert!(e.to_string().contains("need at least 3"), "{e}");
}

#[test]
fn evaluate_tum_names_the_file() {
    let gt = fixture("gt_fr1_rpy_excerpt.txt");
    let est = fixture("est_short.txt");
    let rep =
        hislam_geom::evaluate_tum("gt.txt", &gt, "est.txt", &est, Align::Sim3, DEFAULT_MAX_DT)
            .expect("evaluates");
    assert_eq!(rep.pairs, 99);
    let e = hislam_geom::evaluate_tum("gt.txt", &gt, "est.txt", "1 2 3\n", Align::Sim3, 0.01)
        .unwrap_err();
    assert_eq!(
        e.to_string(),
        "est.txt: line 1: expected 8 fields `timestamp tx ty tz qx qy qz qw`, found 3"
    );
    let e = hislam_geom::evaluate_tum(
        "gt.txt",
        "# only a comment\n",
        "est.txt",
        &est,
        Align::Sim3,
        0.01,
    )
    .unwrap_err();
    assert_eq!(e.to_string(), "gt.txt: no poses");
}
