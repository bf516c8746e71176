//! `hislam run --rrd` (cargo feature `rerun`): the default graph (tracking and map) on the bundled
//! sample logs to an .rrd that rerun's own CLI verifies (`rerun rrd verify`) and whose entities
//! it lists (`rerun rrd print`); `--viewer` without a viewer is a note, not an error. The loop
//! and PGBA entities are checked by the sink's unit test (the sample has no loop).
//!
//! Needs the `rerun` CLI of PyPI `rerun-sdk==0.36.3` (the SDK version): `HISLAM_RERUN_CLI=PATH`
//! (`.ci/run` installs it into a venv). Without it the test says that it was skipped; with
//! `HISLAM_TEST_RERUN=1` a missing CLI is a failure.
#![cfg(feature = "rerun")]

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rerun_cli() -> Option<PathBuf> {
    let cli = std::env::var_os("HISLAM_RERUN_CLI").map(PathBuf::from);
    let required = std::env::var("HISLAM_TEST_RERUN").as_deref() == Ok("1");
    match cli {
        Some(p) if p.is_file() => Some(p),
        _ if required => panic!(
            "HISLAM_TEST_RERUN=1 but HISLAM_RERUN_CLI is not the `rerun` CLI of rerun-sdk==0.36.3"
        ),
        _ => {
            eprintln!(
                "skipped: the .rrd check needs HISLAM_RERUN_CLI (pip install rerun-sdk==0.36.3 \
                 in a venv, then point it at VENV/bin/rerun)"
            );
            None
        }
    }
}

fn rerun(cli: &Path, args: &[&str], rrd: &Path) -> String {
    let o = Command::new(cli).args(args).arg(rrd).output().unwrap();
    let out = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "rerun {args:?} failed:\n{out}");
    out
}

/// Rows logged to the chunks that hold `column` (`Chunk(..) with N rows (..) - ENTITY - data
/// columns: [.. COLUMN ..]` in `rerun rrd print --verbose`).
fn rows(listing: &str, column: &str) -> usize {
    listing
        .lines()
        .filter(|l| l.contains(&format!("{column} ")) || l.contains(&format!("{column}]")))
        .filter_map(|l| {
            l.split(" with ")
                .nth(1)?
                .split(' ')
                .next()?
                .parse::<usize>()
                .ok()
        })
        .sum()
}

#[test]
fn rrd_of_the_sample_verifies_and_holds_the_entities() {
    let Some(cli) = rerun_cli() else { return };
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("rerun_sample");
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let rrd = d.join("run.rrd");
    let o = Command::new(env!("CARGO_BIN_EXE_hislam"))
        .args(["run", "--quiet", "--out"])
        .arg(d.join("out"))
        .arg("--rrd")
        .arg(&rrd)
        .args(["--viewer", "--viewer-url", "rerun+http://127.0.0.1:9/proxy"])
        .arg("recordings/tum_fr1_rpy_150.mcap")
        .current_dir(root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "hislam run --rrd failed:\n{err}");
    // No viewer listens on port 9: a note, and the file is still written.
    assert!(err.contains("no rerun viewer at"), "{err}");
    assert!(std::fs::metadata(&rrd).unwrap().len() > 1 << 20);
    // The trajectory is the graph's, whatever the sink does.
    let traj = std::fs::read_to_string(d.join("out/trajectory.tum")).unwrap();
    assert_eq!(traj.lines().filter(|l| !l.starts_with('#')).count(), 150);
    rerun(&cli, &["rrd", "verify"], &rrd);
    // `rerun rrd print --verbose` names each chunk's entity and its components
    // (`/world/camera@Transform3D:translation`).
    let listing = rerun(&cli, &["rrd", "print", "--verbose"], &rrd);
    for what in [
        "/world/camera@Transform3D:translation",
        "/world/camera/image@Pinhole:image_from_camera",
        "/world/camera/image@Image:buffer",
        "/points@Points3D:positions",
        "/points@Points3D:colors",
        "/world/trajectory@LineStrips3D:strips",
        "/world/groundtruth@LineStrips3D:strips",
        "/plot/keyframes@Scalars:scalars",
        "/plot/ba/cost_before@Scalars:scalars",
        "/plot/ba/cost_after@Scalars:scalars",
        "/plot/path_length@Scalars:scalars",
        "/world/map@Points3D:positions",
        "/world/map@Points3D:colors",
        "/plot/map/gaussians@Scalars:scalars",
        "/timing/frontend@Scalars:scalars",
        "/timing/map@Scalars:scalars",
    ] {
        assert!(
            listing.contains(what),
            "no {what} in `rerun rrd print --verbose`:\n{}",
            &listing[..listing.len().min(4000)]
        );
    }
    // The map after each keyframe's mapping (`map.map_progress`) and at the end.
    let map_logs = rows(&listing, "/world/map@Points3D:positions");
    assert!(map_logs > 10, "the map was logged {map_logs} times");
    // Every frame's image (`pre.frames`), not only the keyframe candidates'.
    let images = rows(&listing, "/world/camera/image@Image:buffer");
    assert_eq!(images, 150, "images logged");
    // One entity per keyframe, and the removed ones cleared.
    let keyframes: std::collections::BTreeSet<&str> = listing
        .split("/world/keyframes/")
        .skip(1)
        .filter_map(|s| s.split(['/', '@', ' ']).next())
        .collect();
    assert!(keyframes.len() >= 10, "{keyframes:?}");
    assert!(
        listing.contains("@Clear:is_recursive"),
        "no removed keyframe cleared"
    );
    let _ = std::fs::remove_dir_all(&d);
}
