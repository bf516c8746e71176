//! End-to-end tests of the runtime through the `hislam` binary (and a few through the library).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use hislam_runtime::graph;
use hislam_runtime::record;

const BIN: &str = env!("CARGO_BIN_EXE_hislam");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn graphs() -> PathBuf {
    root().join("tests/graphs")
}

/// A fresh scratch directory for one test.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hislam-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn hislam(args: &[&str], cwd: &Path) -> Output {
    Command::new(BIN)
        .args(args)
        .current_dir(cwd)
        .env_remove("HISLAM_TEST_SCALE_BUG")
        .output()
        .unwrap()
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn assert_no_panic(o: &Output) {
    let (out, err) = text(o);
    assert!(
        !err.contains("panicked at") && !out.contains("panicked at"),
        "the binary panicked:\n{out}\n{err}"
    );
}

#[test]
fn check_reports_every_problem_with_positions_golden() {
    let o = hislam(&["check", "tests/graphs/broken.toml"], &root());
    assert!(!o.status.success());
    let (_, err) = text(&o);
    let expected = std::fs::read_to_string(graphs().join("broken.expected")).unwrap();
    let mut lines: Vec<&str> = err.lines().collect();
    let last = lines.pop().unwrap();
    assert_eq!(
        last,
        "error: tests/graphs/broken.toml: 17 errors in the graph"
    );
    assert_eq!(lines.join("\n"), expected.trim_end());
}

#[test]
fn check_accepts_good_graphs_and_reports_toml_syntax_errors() {
    for g in ["pipeline.toml", "feedback.toml"] {
        let o = hislam(&["check", &format!("tests/graphs/{g}")], &root());
        assert!(o.status.success(), "{g}: {:?}", text(&o));
    }
    let d = scratch("syntax");
    std::fs::write(
        d.join("g.toml"),
        "version = 1\n[[actor]]\nid = \"a\"\ntype = = \"test.counter\"\n",
    )
    .unwrap();
    let o = hislam(&["check", "g.toml"], &d);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.starts_with("g.toml:4:"), "{err}");
    assert!(err.contains("error: invalid TOML"), "{err}");
    let o = hislam(&["check", "missing.toml"], &d);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("missing.toml:1:1: error: cannot read the graph file"),
        "{err}"
    );
}

#[test]
fn execution_order_is_topological_with_declaration_ties_golden() {
    let reg = hislam_actors::registry();
    let g = graph::load(&graphs().join("order.toml"), &reg).unwrap();
    let ids: Vec<&str> = g.order.iter().map(|&i| g.actors[i].id.as_str()).collect();
    assert_eq!(ids, ["a", "b", "c", "d", "e"]);
}

#[test]
fn deterministic_input_order_golden() {
    let d = scratch("order");
    let g = graphs().join("order.toml");
    let o = hislam(
        &[
            "run",
            "--graph",
            g.to_str().unwrap(),
            "--executor",
            "deterministic",
            "--record",
            "r.mcap",
            "--quiet",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let rec = record::read(&d.join("r.mcap")).unwrap();
    let e: Vec<(String, u64)> = rec.inputs["e"]
        .iter()
        .take(6)
        .map(|i| (i.topic.clone(), i.seq))
        .collect();
    let want: Vec<(String, u64)> = [
        ("c.out", 0),
        ("d.out", 0),
        ("c.out", 1),
        ("d.out", 1),
        ("c.out", 2),
        ("d.out", 2),
    ]
    .iter()
    .map(|(t, s)| (t.to_string(), *s))
    .collect();
    assert_eq!(e, want);
}

fn run_recorded(d: &Path, graph: &str, executor: &str, name: &str) -> Output {
    let g = graphs().join(graph);
    hislam(
        &[
            "run",
            "--graph",
            g.to_str().unwrap(),
            "--executor",
            executor,
            "--record",
            name,
            "--out",
            "out",
            "--quiet",
        ],
        d,
    )
}

#[test]
fn threaded_run_recorded_then_verify_reports_zero_divergences() {
    let d = scratch("verify");
    for (g, ex) in [
        ("pipeline.toml", "threaded"),
        ("pipeline.toml", "deterministic"),
        ("feedback.toml", "threaded"),
        ("feedback.toml", "deterministic"),
    ] {
        let o = run_recorded(&d, g, ex, "r.mcap");
        assert!(o.status.success(), "{g} {ex}: {:?}", text(&o));
        let o = hislam(&["replay", "--verify", "r.mcap"], &d);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{g} {ex}: {out}\n{err}");
        assert!(out.contains("0 divergences ("), "{out}");
        let actors = if g == "pipeline.toml" { 5 } else { 3 };
        assert!(
            out.contains(&format!("messages, {actors} actors)")),
            "{out}"
        );
        // One actor alone.
        let o = hislam(&["replay", "--verify", "--actor", "sum", "r.mcap"], &d);
        let (out, _) = text(&o);
        assert!(o.status.success() && out.contains("1 actors)"), "{out}");
    }
}

#[test]
fn a_changed_actor_makes_verify_report_actor_port_and_seq() {
    let d = scratch("bug");
    let o = run_recorded(&d, "pipeline.toml", "threaded", "r.mcap");
    assert!(o.status.success(), "{:?}", text(&o));
    let o = Command::new(BIN)
        .args(["replay", "--verify", "r.mcap"])
        .current_dir(&d)
        .env("HISLAM_TEST_SCALE_BUG", "17")
        .output()
        .unwrap();
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("divergence: actor scale, port out, seq 17: recorded frame 17"),
        "{err}"
    );
    assert!(
        err.contains("Scalar(34)") && err.contains("Scalar(1034)"),
        "{err}"
    );
}

#[test]
fn summary_is_written_with_deterministic_and_timing_parts() {
    let d = scratch("summary");
    let o = run_recorded(&d, "pipeline.toml", "deterministic", "r.mcap");
    assert!(o.status.success(), "{:?}", text(&o));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("out/summary.json")).unwrap())
            .unwrap();
    let det = &s["deterministic"];
    assert_eq!(det["frames"], 250);
    assert_eq!(det["seed"], 7);
    assert_eq!(det["executor"], "deterministic");
    let sum = det["actors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["id"] == "sum")
        .unwrap();
    assert_eq!(sum["messages_in"], 250);
    // 200 totals on `out` for inputs on `a`, one final total at stop.
    assert_eq!(sum["messages_out"], 201);
    assert!(s["timing"]["wall_s"].as_f64().unwrap() > 0.0);
    assert!(s["timing"]["frames_per_s"].as_f64().unwrap() > 0.0);
    // The deterministic part is the same on a second run.
    let o = run_recorded(&d, "pipeline.toml", "deterministic", "r2.mcap");
    assert!(o.status.success());
    let s2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("out/summary.json")).unwrap())
            .unwrap();
    assert_eq!(s["deterministic"], s2["deterministic"]);
}

#[test]
fn deterministic_runs_record_identical_messages_and_seeds_matter() {
    let d = scratch("det");
    let topics = |name: &str| {
        let rec = record::read(&d.join(name)).unwrap();
        rec.topics
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    v.iter().map(|m| m.data.clone()).collect::<Vec<_>>(),
                )
            })
            .collect::<Vec<_>>()
    };
    assert!(
        run_recorded(&d, "pipeline.toml", "deterministic", "a.mcap")
            .status
            .success()
    );
    assert!(
        run_recorded(&d, "pipeline.toml", "deterministic", "b.mcap")
            .status
            .success()
    );
    assert_eq!(topics("a.mcap"), topics("b.mcap"));
    let g = graphs().join("pipeline.toml");
    let o = hislam(
        &[
            "run",
            "--graph",
            g.to_str().unwrap(),
            "--executor",
            "deterministic",
            "--seed",
            "8",
            "--record",
            "c.mcap",
            "--quiet",
        ],
        &d,
    );
    assert!(o.status.success());
    assert_ne!(
        topics("a.mcap"),
        topics("c.mcap"),
        "the seed reaches test.noise"
    );
}

#[test]
fn run_on_a_recording_replays_its_sources() {
    let d = scratch("runmcap");
    assert!(
        run_recorded(&d, "pipeline.toml", "deterministic", "a.mcap")
            .status
            .success()
    );
    let g = graphs().join("pipeline.toml");
    let o = hislam(
        &[
            "run",
            "--graph",
            g.to_str().unwrap(),
            "--executor",
            "deterministic",
            "--record",
            "b.mcap",
            "--quiet",
            "a.mcap",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let a = record::read(&d.join("a.mcap")).unwrap();
    let b = record::read(&d.join("b.mcap")).unwrap();
    for t in ["src.out", "src2.out", "sum.out", "sum.total"] {
        let x: Vec<_> = a.topics[t].iter().map(|m| &m.data).collect();
        let y: Vec<_> = b.topics[t].iter().map(|m| &m.data).collect();
        assert_eq!(x, y, "{t}");
    }
    // Plain replay also runs.
    let o = hislam(&["replay", "a.mcap", "--out", "rep"], &d);
    assert!(o.status.success(), "{:?}", text(&o));
    assert!(d.join("rep/summary.json").exists());
}

#[test]
fn actor_error_and_panic_stop_the_graph_and_keep_the_recording() {
    for mode in ["error", "panic"] {
        let d = scratch(&format!("fail-{mode}"));
        let g = format!(
            "version = 1\n\
             [[actor]]\nid = \"src\"\ntype = \"test.counter\"\nparams = {{ count = 100 }}\n\
             [[actor]]\nid = \"fail\"\ntype = \"test.fail_at\"\nparams = {{ seq = 3, mode = \"{mode}\" }}\n\
             [[actor]]\nid = \"sum\"\ntype = \"test.sum\"\n\
             [[edge]]\nfrom = \"src.out\"\nto = \"fail.in\"\n\
             [[edge]]\nfrom = \"fail.out\"\nto = \"sum.a\"\n"
        );
        std::fs::write(d.join("g.toml"), g).unwrap();
        for ex in ["threaded", "deterministic"] {
            let o = hislam(
                &[
                    "run",
                    "--graph",
                    "g.toml",
                    "--executor",
                    ex,
                    "--record",
                    "r.mcap",
                    "--quiet",
                ],
                &d,
            );
            let (_, err) = text(&o);
            assert!(!o.status.success(), "{mode} {ex}");
            assert_eq!(err.lines().count(), 1, "one-line cause: {err}");
            assert!(
                err.contains("actor `fail` (input `in`, seq 3, frame 3)"),
                "{mode} {ex}: {err}"
            );
            if mode == "panic" {
                assert!(
                    err.contains("panicked: test.fail_at: deliberate panic"),
                    "{err}"
                );
            }
            let rec = record::read(&d.join("r.mcap")).unwrap();
            let end = rec.end.as_ref().expect("the recording was finalised");
            assert!(end["failure"].contains("actor `fail`"));
            assert_eq!(rec.topics["fail.out"].len(), 3);
            assert!(d.join("out/summary.json").exists());
            let o = hislam(&["replay", "--verify", "r.mcap"], &d);
            assert!(o.status.success(), "{:?}", text(&o));
        }
    }
}

#[test]
fn actor_in_another_process_gives_the_same_bytes_and_replays() {
    let d = scratch("remote");
    let graph = |placement: &str| {
        format!(
            "version = 1\n[[actor]]\nid = \"src\"\ntype = \"test.counter\"\nparams = {{ count = 25 }}\n\
             [[actor]]\nid = \"noise\"\ntype = \"test.noise\"\n{placement}\
             [[actor]]\nid = \"scale\"\ntype = \"test.scale\"\n{placement}params = {{ factor = 3.0 }}\n\
             [[edge]]\nfrom = \"src.out\"\nto = \"noise.in\"\n\
             [[edge]]\nfrom = \"noise.out\"\nto = \"scale.in\"\n"
        )
    };
    std::fs::write(d.join("local.toml"), graph("")).unwrap();
    std::fs::write(d.join("remote.toml"), graph("process = \"worker\"\n")).unwrap();
    for (g, r) in [("local.toml", "local.mcap"), ("remote.toml", "remote.mcap")] {
        let o = hislam(&["run", "--graph", g, "--record", r, "--quiet"], &d);
        assert_no_panic(&o);
        assert!(o.status.success(), "{g}: {:?}", text(&o));
    }
    let a = record::read(&d.join("local.mcap")).unwrap();
    let b = record::read(&d.join("remote.mcap")).unwrap();
    for t in ["noise.out", "scale.out"] {
        let x: Vec<_> = a.topics[t].iter().map(|m| &m.data).collect();
        let y: Vec<_> = b.topics[t].iter().map(|m| &m.data).collect();
        assert_eq!(x.len(), 25, "{t}");
        assert_eq!(x, y, "{t}: outputs of the actor in another process differ");
    }
    // The shared-memory edges were recorded, so the run verifies like any other.
    let o = hislam(&["replay", "--verify", "remote.mcap"], &d);
    assert!(o.status.success(), "{:?}", text(&o));
    assert!(text(&o).0.contains("0 divergences"), "{:?}", text(&o));
}

#[test]
fn sigkilled_recording_replays_its_complete_part() {
    let d = scratch("kill");
    std::fs::write(
        d.join("g.toml"),
        "version = 1\n\
         [[actor]]\nid = \"src\"\ntype = \"test.counter\"\nparams = { count = 100000000 }\n\
         [[actor]]\nid = \"pad\"\ntype = \"test.pad\"\nparams = { bytes = 2048 }\n\
         [[actor]]\nid = \"scale\"\ntype = \"test.scale\"\nparams = { factor = 3.0 }\n\
         [[edge]]\nfrom = \"src.out\"\nto = \"pad.in\"\n\
         [[edge]]\nfrom = \"src.out\"\nto = \"scale.in\"\n",
    )
    .unwrap();
    let mut child = Command::new(BIN)
        .args(["run", "--graph", "g.toml", "--record", "r.mcap", "--quiet"])
        .current_dir(&d)
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let path = d.join("r.mcap");
    while std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0) < 3_000_000 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the run recorded too little"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    let _ = child.wait();
    let o = hislam(&["replay", "--verify", "r.mcap"], &d);
    assert_no_panic(&o);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("incomplete recording"), "{out}");
    assert!(out.contains("0 divergences ("), "{out}");
    let rec = record::read(&path).unwrap();
    assert!(rec.end.is_none());
    assert!(
        rec.topics["pad.out"].len() > 100,
        "{}",
        rec.topics["pad.out"].len()
    );
    // Running a graph on it works as well.
    let o = hislam(
        &[
            "run",
            "--graph",
            "g.toml",
            "--executor",
            "deterministic",
            "--out",
            "o2",
            "--quiet",
            "r.mcap",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
}

#[test]
fn corrupt_and_truncated_recordings_give_clear_errors() {
    let d = scratch("corrupt");
    assert!(
        run_recorded(&d, "pipeline.toml", "threaded", "good.mcap")
            .status
            .success()
    );
    let good = std::fs::read(d.join("good.mcap")).unwrap();
    std::fs::write(d.join("junk.mcap"), b"this is not an mcap file at all").unwrap();
    let o = hislam(&["replay", "--verify", "junk.mcap"], &d);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("junk.mcap: not an MCAP file (bad magic)"),
        "{err}"
    );
    let o = hislam(&["replay", "--verify", "nothere.mcap"], &d);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("nothere.mcap"));
    // Cut inside the header: no run metadata.
    std::fs::write(d.join("short.mcap"), &good[..20]).unwrap();
    let o = hislam(&["replay", "--verify", "short.mcap"], &d);
    assert_no_panic(&o);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("short.mcap"), "{:?}", text(&o));
    // Cut and damaged at many places, in an uncompressed (the default) and a zstd recording:
    // never a panic; either a clean partial verify or an error. (A damaged chunk size used to
    // abort inside the mcap reader with "capacity overflow".)
    let g = graphs().join("pipeline.toml");
    let o = hislam(
        &[
            "run",
            "--graph",
            g.to_str().unwrap(),
            "--record",
            "good_zstd.mcap",
            "--compression",
            "zstd-1",
            "--out",
            "out",
            "--quiet",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let good_zstd = std::fs::read(d.join("good_zstd.mcap")).unwrap();
    for good in [&good, &good_zstd] {
        for k in 1..40 {
            let cut = good.len() * k / 40;
            std::fs::write(d.join("cut.mcap"), &good[..cut]).unwrap();
            let o = hislam(&["replay", "--verify", "cut.mcap"], &d);
            assert_no_panic(&o);
            if o.status.success() {
                assert!(text(&o).0.contains("0 divergences"), "{:?}", text(&o));
            }
            let mut bad = good.clone();
            for b in bad.iter_mut().skip(cut).take(64) {
                *b ^= 0x5a;
            }
            std::fs::write(d.join("bad.mcap"), &bad).unwrap();
            let o = hislam(&["replay", "--verify", "bad.mcap"], &d);
            assert_no_panic(&o);
        }
    }
}

#[test]
fn schema_lists_actor_types_with_params_and_ports() {
    let o = hislam(&["schema"], &root());
    assert!(o.status.success());
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let cases = s["properties"]["actor"]["items"]["allOf"]
        .as_array()
        .unwrap();
    let counter = cases
        .iter()
        .find(|c| c["if"]["properties"]["type"]["const"] == "test.counter")
        .unwrap();
    let params = &counter["then"]["properties"]["params"];
    assert!(params["properties"]["count"].is_object(), "{params}");
    assert!(
        params["description"]
            .as_str()
            .unwrap()
            .contains("Outputs: out (Scalar)")
    );
    let types = s["properties"]["actor"]["items"]["properties"]["type"]["enum"]
        .as_array()
        .unwrap();
    assert!(types.iter().any(|t| t == "test.sum"));
}

#[test]
fn drop_oldest_counts_drops_and_still_verifies() {
    let d = scratch("drops");
    std::fs::write(
        d.join("g.toml"),
        "version = 1\n\
         [[actor]]\nid = \"src\"\ntype = \"test.counter\"\nparams = { count = 3000 }\n\
         [[actor]]\nid = \"pad\"\ntype = \"test.pad\"\nparams = { bytes = 20000 }\n\
         [[actor]]\nid = \"sum\"\ntype = \"test.sum\"\n\
         [[edge]]\nfrom = \"src.out\"\nto = \"pad.in\"\nqueue = 1\npolicy = \"drop-oldest\"\n\
         [[edge]]\nfrom = \"src.out\"\nto = \"sum.a\"\n",
    )
    .unwrap();
    let o = hislam(
        &["run", "--graph", "g.toml", "--record", "r.mcap", "--quiet"],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("out/summary.json")).unwrap())
            .unwrap();
    let drops = s["timing"]["edges"][0]["drops"].as_u64().unwrap();
    let pad_in = s["deterministic"]["actors"][1]["messages_in"]
        .as_u64()
        .unwrap();
    assert_eq!(
        pad_in + drops,
        3000,
        "every message is consumed or counted as dropped"
    );
    let o = hislam(&["replay", "--verify", "r.mcap"], &d);
    assert!(o.status.success(), "{:?}", text(&o));
}

/// The bundled sample recording (150 TUM frames as JPEG, ground truth).
fn sample() -> PathBuf {
    root().join("recordings/tum_fr1_rpy_150.mcap")
}

fn source_mcap_graph(dir: &Path, params: &str) {
    std::fs::write(
        dir.join("g.toml"),
        format!(
            "version = 1\n[[actor]]\nid = \"src\"\ntype = \"source.mcap\"\nparams = {params}\n"
        ),
    )
    .unwrap();
}

#[test]
fn source_mcap_actor_replays_a_recordings_source_topics() {
    let d = scratch("srcmcap");
    std::fs::create_dir_all(d.join("recs")).unwrap();
    std::fs::copy(sample(), d.join("recs/in.mcap")).unwrap();
    // The path is relative to the graph file, not to the working directory.
    std::fs::create_dir_all(d.join("graphs")).unwrap();
    source_mcap_graph(&d.join("graphs"), "{ path = \"../recs/in.mcap\" }");
    let o = hislam(
        &[
            "run",
            "--graph",
            "graphs/g.toml",
            "--record",
            "out.mcap",
            "--quiet",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let src = record::read(&sample()).unwrap();
    let out = record::read(&d.join("out.mcap")).unwrap();
    for port in ["frames", "gt"] {
        let want = &src.topics[&format!("source.{port}")];
        let got = &out.topics[&format!("src.{port}")];
        assert_eq!(want.len(), got.len(), "{port}");
        assert!(!want.is_empty());
        for (w, g) in want.iter().zip(got) {
            assert_eq!(w.data, g.data, "{port} seq {}", w.msg.meta.seq);
        }
    }
    // The emission order across ports is the recorded one.
    let order = |r: &record::Recording, a: &str| -> Vec<(String, u64)> {
        let mut v: Vec<(u64, String, u64)> = ["frames", "gt"]
            .iter()
            .flat_map(|p| {
                r.topics[&format!("{a}.{p}")]
                    .iter()
                    .map(move |m| (m.counter, p.to_string(), m.msg.meta.seq))
            })
            .collect();
        v.sort();
        v.into_iter().map(|(_, p, s)| (p, s)).collect()
    };
    assert_eq!(order(&src, "source"), order(&out, "src"));
    // Its recording verifies (the actor is rebuilt from the recorded graph's params).
    let o = hislam(&["replay", "--verify", "out.mcap"], &d);
    let (stdout, err) = text(&o);
    assert!(o.status.success(), "{stdout}\n{err}");
    assert!(stdout.contains("0 divergences ("), "{stdout}");
    assert!(!stdout.contains("skipped src"), "{stdout}");
    // `run X.mcap` (source swap) still works on a recording made with source.mcap.
    let o = hislam(
        &[
            "run",
            "--graph",
            "graphs/g.toml",
            "--out",
            "o2",
            "--quiet",
            "out.mcap",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
}

#[test]
fn source_mcap_bad_inputs_name_the_file() {
    let d = scratch("srcmcapbad");
    std::fs::write(d.join("junk.mcap"), b"not an mcap file").unwrap();
    let good = std::fs::read(sample()).unwrap();
    // Magic and header only: no run metadata readable.
    std::fs::write(d.join("short.mcap"), &good[..40]).unwrap();
    std::fs::copy(sample(), d.join("s.mcap")).unwrap();
    let cases = [
        ("{ path = \"nothere.mcap\" }", "nothere.mcap"),
        ("{ path = \"junk.mcap\" }", "junk.mcap: not an MCAP file"),
        ("{ path = \"short.mcap\" }", "short.mcap"),
        (
            "{ path = \"s.mcap\", actor = \"camera\" }",
            "s.mcap: no messages on the source topics `camera.frames`",
        ),
    ];
    for (params, want) in cases {
        source_mcap_graph(&d, params);
        let o = hislam(&["run", "--graph", "g.toml", "--quiet"], &d);
        assert_no_panic(&o);
        assert!(!o.status.success(), "{params}");
        let (_, err) = text(&o);
        assert!(err.contains(want), "{params}: {err}");
        // The diagnostic points into the graph file as well.
        assert!(err.contains("g.toml"), "{params}: {err}");
    }
}

fn b64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => (c - b'A') as u32,
            b'a'..=b'z' => (c - b'a' + 26) as u32,
            b'0'..=b'9' => (c - b'0' + 52) as u32,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("bad base64 byte {c}"),
        }
    };
    let b = s.trim_end_matches('=').as_bytes();
    let mut out = Vec::new();
    for c in b.chunks(4) {
        let mut n = 0u32;
        for (i, x) in c.iter().enumerate() {
            n |= val(*x) << (18 - 6 * i);
        }
        let bytes = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
        out.extend_from_slice(&bytes[..c.len() - 1]);
    }
    out
}

#[test]
fn base64_of_the_recorder_round_trips() {
    for n in 0..20usize {
        let data: Vec<u8> = (0..n).map(|i| (i * 37 + n) as u8).collect();
        let mut s = String::new();
        record::base64_into(&data, &mut s);
        assert_eq!(s.len(), n.div_ceil(3) * 4);
        assert_eq!(b64_decode(&s), data, "{n}");
    }
    let mut s = String::new();
    record::base64_into(b"Man", &mut s);
    assert_eq!(s, "TWFu");
    s.clear();
    record::base64_into(b"Ma", &mut s);
    assert_eq!(s, "TWE=");
}

/// Foxglove mirrors: CompressedImage of the JPEG frames (default) and RawImage of decoded frames
/// (`--foxglove all`), readable by a plain MCAP reader; hislam's reader and replay ignore them.
#[test]
fn foxglove_image_channels_are_readable_and_ignored_by_replay() {
    let d = scratch("foxglove");
    std::fs::copy(sample(), d.join("in.mcap")).unwrap();
    std::fs::write(
        d.join("g.toml"),
        "version = 1\n\
         [[actor]]\nid = \"src\"\ntype = \"source.mcap\"\nparams = { path = \"in.mcap\" }\n\
         [[actor]]\nid = \"decode\"\ntype = \"decode\"\n\
         [[edge]]\nfrom = \"src.frames\"\nto = \"decode.frames\"\n",
    )
    .unwrap();
    let o = hislam(
        &[
            "run",
            "--graph",
            "g.toml",
            "--record",
            "r.mcap",
            "--foxglove",
            "all",
            "--quiet",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let rec = record::read(&d.join("r.mcap")).unwrap();
    assert!(rec.topics.keys().all(|t| !t.starts_with("/foxglove/")));
    let frames = &rec.topics["src.frames"];
    let decoded = &rec.topics["decode.frames"];
    // Structural check with the mcap crate: channels, schemas, and the first messages.
    let bytes = std::fs::read(d.join("r.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let chan = |topic: &str| {
        summary
            .channels
            .values()
            .find(|c| c.topic == topic)
            .unwrap_or_else(|| panic!("no channel {topic}"))
            .clone()
    };
    let ci = chan("/foxglove/src.frames");
    let ri = chan("/foxglove/decode.frames");
    for (c, name) in [
        (&ci, "foxglove.CompressedImage"),
        (&ri, "foxglove.RawImage"),
    ] {
        let s = c.schema.as_ref().unwrap();
        assert_eq!(s.name, name);
        assert_eq!(s.encoding, "jsonschema");
        assert_eq!(c.message_encoding, "json");
        let schema: serde_json::Value = serde_json::from_slice(&s.data).unwrap();
        assert!(schema["properties"]["data"].is_object(), "{schema}");
    }
    let mut n_ci = 0;
    let mut n_ri = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.id == ci.id {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            let want = match &frames[n_ci].msg.payload {
                hislam_runtime::msgs::Payload::EncodedFrame(f) => f.clone(),
                other => panic!("{other:?}"),
            };
            assert_eq!(v["format"], want.format.as_str());
            assert_eq!(b64_decode(v["data"].as_str().unwrap()), want.data.as_ref());
            let ns = frames[n_ci].msg.meta.stamp_ns as u64;
            assert_eq!(v["timestamp"]["sec"], ns / 1_000_000_000);
            assert_eq!(v["timestamp"]["nsec"], ns % 1_000_000_000);
            assert_eq!(m.log_time, ns);
            n_ci += 1;
        } else if m.channel.id == ri.id && n_ri < 3 {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            let want = match &decoded[n_ri].msg.payload {
                hislam_runtime::msgs::Payload::Frame(f) => f.clone(),
                other => panic!("{other:?}"),
            };
            assert_eq!(v["encoding"], "rgb8");
            assert_eq!(v["width"], want.image.width);
            assert_eq!(v["height"], want.image.height);
            assert_eq!(v["step"], want.image.width * 3);
            assert_eq!(
                b64_decode(v["data"].as_str().unwrap()),
                want.image.data.as_ref()
            );
            n_ri += 1;
        }
    }
    assert_eq!(n_ci, frames.len());
    assert_eq!(n_ri, 3);
    // Replay ignores the mirrors.
    let o = hislam(&["replay", "--verify", "r.mcap"], &d);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("0 divergences ("), "{out}");
    // Another reader: the reference Python `mcap` package, when installed.
    if let Some(out) = foxglove_python_check(&d.join("r.mcap")) {
        assert!(
            out.contains(&format!(
                "ok: {} CompressedImage, {} RawImage, 0 FrameTransform, 0 PointCloud",
                frames.len(),
                decoded.len()
            )),
            "{out}"
        );
    }
    // Off: no mirror channels.
    let o = hislam(
        &[
            "run",
            "--graph",
            "g.toml",
            "--record",
            "off.mcap",
            "--foxglove",
            "off",
            "--quiet",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let bytes = std::fs::read(d.join("off.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert!(
        summary
            .channels
            .values()
            .all(|c| !c.topic.starts_with("/foxglove/"))
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// `tools/check_foxglove.py` on `path` with the Python of `HISLAM_FOXGLOVE_CHECK_PYTHON` (a venv
/// made by `tools/check_foxglove.py --setup VENV`; default `python3`): its output, or `None` when
/// it reports that its packages or the Foxglove schemas are missing (a failure with
/// `HISLAM_TEST_FOXGLOVE_CHECK=1`).
fn foxglove_python_check(path: &Path) -> Option<String> {
    let required = std::env::var("HISLAM_TEST_FOXGLOVE_CHECK").as_deref() == Ok("1");
    let py = std::env::var_os("HISLAM_FOXGLOVE_CHECK_PYTHON").unwrap_or("python3".into());
    let p = Command::new(&py)
        .arg(root().join("tools/check_foxglove.py"))
        .arg(path)
        .output();
    let out = match &p {
        Ok(p) => String::from_utf8_lossy(&p.stdout).into_owned(),
        Err(e) => format!("cannot start {}: {e}", Path::new(&py).display()),
    };
    match p {
        Ok(p) if p.status.success() => {
            eprintln!("tools/check_foxglove.py: {out}");
            Some(out)
        }
        Ok(p) if p.status.code() == Some(77) && !required => {
            eprintln!("skipped the Python check: {out}");
            None
        }
        Err(_) if !required => {
            eprintln!("skipped the Python check: {out}");
            None
        }
        _ => panic!(
            "tools/check_foxglove.py failed (HISLAM_TEST_FOXGLOVE_CHECK={}): {out}",
            u8::from(required)
        ),
    }
}

/// The 3D mirrors on the tracking pipeline (in-process flow and BA: a smaller recording):
/// `foxglove.FrameTransform` world -> camera of every estimated pose (the filler's; the
/// frontend's unconnected `poses` port gets none), `foxglove.PointCloud` of every keyframe
/// message, equal to the keyframe's back-projected inverse depth coloured by its frame; replay
/// ignores them; the reference Python reader validates them against Foxglove's schemas.
#[test]
fn foxglove_pose_and_keyframe_mirrors_match_the_recorded_messages() {
    use hislam_runtime::msgs::{KeyframeStatus, Payload};
    let d = scratch("foxglove3d");
    std::fs::copy(sample(), d.join("in.mcap")).unwrap();
    let mut g = String::from(
        "version = 1\n\
         [[actor]]\nid = \"source\"\ntype = \"source.mcap\"\nparams = { path = \"in.mcap\" }\n\
         [[actor]]\nid = \"decode\"\ntype = \"decode\"\n\
         [[actor]]\nid = \"pre\"\ntype = \"preprocess\"\nparams = { target_pixels = 76800 }\n\
         [[actor]]\nid = \"motion\"\ntype = \"tracking.motion_filter\"\n\
         params = { thresh = 2.4, min_overlap = 0.2 }\n\
         [[actor]]\nid = \"frontend\"\ntype = \"tracking.frontend\"\n\
         params = { flow = \"classical\", ba = \"kernel\", max_factors = 16, iters1 = 2, iters2 = 1 }\n\
         [[actor]]\nid = \"filler\"\ntype = \"tracking.filler\"\n\
         [[actor]]\nid = \"traj\"\ntype = \"sink.trajectory_tum\"\n",
    );
    for (from, to) in [
        ("source.frames", "decode.frames"),
        ("decode.frames", "pre.frames"),
        ("pre.frames", "motion.frames"),
        ("pre.frames", "filler.frames"),
        ("motion.keyframes", "frontend.keyframes"),
        ("frontend.keyframes", "filler.keyframes"),
        ("filler.poses", "traj.poses"),
    ] {
        g.push_str(&format!(
            "[[edge]]\nfrom = \"{from}\"\nto = \"{to}\"\nqueue = 1024\n"
        ));
    }
    std::fs::write(d.join("g.toml"), g).unwrap();
    let o = hislam(
        &[
            "run",
            "--graph",
            "g.toml",
            "--record",
            "r.mcap",
            "--executor",
            "deterministic",
            "--out",
            "out",
            "--quiet",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let rec = record::read(&d.join("r.mcap")).unwrap();
    assert!(rec.topics.keys().all(|t| !t.starts_with("/foxglove/")));
    let bytes = std::fs::read(d.join("r.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mirrors: std::collections::BTreeMap<String, (u16, String)> = summary
        .channels
        .values()
        .filter(|c| c.topic.starts_with("/foxglove/"))
        .map(|c| {
            let s = c.schema.as_ref().unwrap();
            assert_eq!(
                (s.encoding.as_str(), c.message_encoding.as_str()),
                ("jsonschema", "json")
            );
            (c.topic.clone(), (c.id, s.name.clone()))
        })
        .collect();
    let names: Vec<(&str, &str)> = mirrors
        .iter()
        .map(|(t, (_, n))| (t.as_str(), n.as_str()))
        .collect();
    assert_eq!(
        names,
        [
            ("/foxglove/filler.poses", "foxglove.FrameTransform"),
            ("/foxglove/frontend.keyframes", "foxglove.PointCloud"),
            ("/foxglove/source.frames", "foxglove.CompressedImage"),
        ]
    );
    let poses = &rec.topics["filler.poses"];
    let keyframes = &rec.topics["frontend.keyframes"];
    let frames = &rec.topics["pre.frames"];
    let (tf_ch, pc_ch) = (
        mirrors["/foxglove/filler.poses"].0,
        mirrors["/foxglove/frontend.keyframes"].0,
    );
    let (mut n_tf, mut n_pc, mut n_removed) = (0, 0, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let v: serde_json::Value = if m.channel.id == tf_ch || m.channel.id == pc_ch {
            serde_json::from_slice(&m.data).unwrap()
        } else {
            continue;
        };
        let f = |v: &serde_json::Value| v.as_f64().unwrap();
        if m.channel.id == tf_ch {
            let Payload::Pose(p) = &poses[n_tf].msg.payload else {
                panic!("not a pose")
            };
            assert_eq!(m.log_time, poses[n_tf].msg.meta.stamp_ns as u64);
            assert_eq!(
                (&v["parent_frame_id"], &v["child_frame_id"]),
                (&"world".into(), &"camera".into())
            );
            let t = &v["translation"];
            let q = &v["rotation"];
            assert_eq!([f(&t["x"]), f(&t["y"]), f(&t["z"])], p.pose.t);
            assert_eq!([f(&q["x"]), f(&q["y"]), f(&q["z"]), f(&q["w"])], p.pose.q);
            n_tf += 1;
        } else {
            let km = &keyframes[n_pc].msg;
            let Payload::Keyframe(kf) = &km.payload else {
                panic!("not a keyframe")
            };
            let p = &v["pose"];
            assert_eq!(
                [
                    f(&p["position"]["x"]),
                    f(&p["position"]["y"]),
                    f(&p["position"]["z"])
                ],
                kf.pose.t
            );
            assert_eq!(f(&p["orientation"]["w"]), kf.pose.q[3]);
            let data = b64_decode(v["data"].as_str().unwrap());
            if kf.status == KeyframeStatus::Removed {
                assert!(data.is_empty());
                n_removed += 1;
            } else {
                // The keyframe's points, coloured by its frame at the tracker's resolution.
                let frame = frames
                    .iter()
                    .find(|r| r.msg.meta.frame == km.meta.frame)
                    .unwrap();
                let Payload::Frame(fr) = &frame.msg.payload else {
                    panic!("not a frame")
                };
                let (_, _, colours) = hislam_actors::view::coarse_colours(&fr.image);
                let want = hislam_actors::view::keyframe_points(kf, Some(&colours));
                assert!(!want.xyz.is_empty() && want.rgb.len() == want.xyz.len());
                assert_eq!(v["point_stride"], 16);
                let mut expect = Vec::new();
                for (x, c) in want.xyz.iter().zip(&want.rgb) {
                    for k in x {
                        expect.extend_from_slice(&k.to_le_bytes());
                    }
                    expect.extend_from_slice(&[c[0], c[1], c[2], 255]);
                }
                assert!(
                    data == expect,
                    "cloud {n_pc} differs from the keyframe's points"
                );
            }
            n_pc += 1;
        }
    }
    assert_eq!((n_tf, n_pc), (poses.len(), keyframes.len()));
    assert!(
        n_removed < n_pc && n_tf == 150,
        "{n_tf} poses, {n_pc} clouds"
    );
    // Replay ignores the mirrors.
    let o = hislam(&["replay", "--verify", "r.mcap"], &d);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("0 divergences ("), "{out}");
    if let Some(out) = foxglove_python_check(&d.join("r.mcap")) {
        assert!(
            out.contains(&format!(
                "ok: 150 CompressedImage, 0 RawImage, {n_tf} FrameTransform, {n_pc} PointCloud"
            )),
            "{out}"
        );
        assert!(
            !out.contains(" 0 keyframe poses on the trajectory"),
            "{out}"
        );
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn request_reply_cycle_completes_at_end_of_stream_in_both_executors() {
    let d = scratch("reqrep");
    let mut outs = Vec::new();
    for ex in ["threaded", "deterministic", "threaded"] {
        let o = run_recorded(&d, "request_reply.toml", ex, "r.mcap");
        assert_no_panic(&o);
        assert!(o.status.success(), "{ex}: {:?}", text(&o));
        let rec = record::read(&d.join("r.mcap")).unwrap();
        // 40 inputs and the request sent at the end of input each got their reply.
        let out: Vec<Vec<u8>> = rec.topics["ask.out"]
            .iter()
            .map(|m| m.data.clone())
            .collect();
        assert_eq!(out.len(), 41, "{ex}");
        let count = &rec.topics["ask.count"];
        assert_eq!(count.len(), 1, "{ex}");
        assert_eq!(
            count[0].msg.payload,
            hislam_msgs::Payload::Scalar(41.0),
            "{ex}"
        );
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("out/summary.json")).unwrap())
                .unwrap();
        let drops: u64 = s["timing"]["edges"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["drops"].as_u64().unwrap())
            .sum();
        assert_eq!(drops, 0, "{ex}: {s}");
        // The end of input is in the recorded input order, so replay calls `flush` there.
        assert!(rec.inputs["ask"].iter().any(|i| i.is_end_of_input()));
        let o = hislam(&["replay", "--verify", "r.mcap"], &d);
        assert!(o.status.success(), "{ex}: {:?}", text(&o));
        assert!(text(&o).0.contains("0 divergences"), "{:?}", text(&o));
        outs.push(out);
    }
    assert_eq!(
        outs[0], outs[1],
        "threaded and deterministic outputs differ"
    );
    assert_eq!(outs[0], outs[2], "two threaded runs differ");
}

/// The requesting actor of a feedback cycle placed in another process: `flush` and
/// `awaiting_feedback` reach it over the wire (protocol revision 3), so its end-of-input request
/// is answered exactly as in-process, in both executors. Before revision 3 the remote `ask`
/// never saw the end of input and sent 40 requests, not 41.
#[test]
fn feedback_cycle_with_the_requester_in_another_process_completes() {
    let d = scratch("reqrep_remote");
    let text_g = std::fs::read_to_string(graphs().join("request_reply.toml")).unwrap();
    let remote = text_g.replace(
        "id = \"ask\"\ntype = \"test.ask\"\n",
        "id = \"ask\"\ntype = \"test.ask\"\nprocess = \"worker\"\n",
    );
    assert_ne!(remote, text_g);
    std::fs::write(d.join("remote.toml"), remote).unwrap();
    std::fs::copy(graphs().join("request_reply.toml"), d.join("local.toml")).unwrap();
    let mut outs = Vec::new();
    for (g, ex) in [
        ("local.toml", "threaded"),
        ("remote.toml", "threaded"),
        ("remote.toml", "deterministic"),
    ] {
        let o = hislam(
            &[
                "run",
                "--graph",
                g,
                "--executor",
                ex,
                "--record",
                "r.mcap",
                "--out",
                "out",
                "--quiet",
            ],
            &d,
        );
        assert_no_panic(&o);
        assert!(o.status.success(), "{g} {ex}: {:?}", text(&o));
        let rec = record::read(&d.join("r.mcap")).unwrap();
        let out: Vec<Vec<u8>> = rec.topics["ask.out"]
            .iter()
            .map(|m| m.data.clone())
            .collect();
        assert_eq!(out.len(), 41, "{g} {ex}");
        assert_eq!(
            rec.topics["ask.count"][0].msg.payload,
            hislam_msgs::Payload::Scalar(41.0),
            "{g} {ex}"
        );
        let o = hislam(&["replay", "--verify", "r.mcap"], &d);
        assert!(o.status.success(), "{g} {ex}: {:?}", text(&o));
        assert!(text(&o).0.contains("0 divergences"), "{:?}", text(&o));
        outs.push(out);
    }
    assert_eq!(outs[0], outs[1], "remote and local outputs differ");
    assert_eq!(
        outs[0], outs[2],
        "remote deterministic and local outputs differ"
    );
}

/// The shared TUM fr1/rpy folder (`HISLAM_DATA` or `../shared/data`); panics when it is absent.
fn tum_data() -> PathBuf {
    let data = std::env::var_os("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/data"))
        .join("tum_fr1_rpy");
    if !data.join("rgb.txt").exists() {
        panic!("{}: missing (set HISLAM_DATA)", data.display());
    }
    data
}

/// The default `graph.toml` with its dataset source cut to the first 30 frames.
fn default_graph_30_frames() -> String {
    let base = std::fs::read_to_string(root().join("graph.toml")).unwrap();
    let g = base.replace(
        "type = \"source.dataset\"\nparams = { depth = true, depth_optional = true }\n",
        "type = \"source.dataset\"\nparams = { depth = true, depth_optional = true, max_frames = 30 }\n",
    );
    assert_ne!(base, g, "graph.toml has no `source.dataset` actor");
    g
}

/// The default graph with one flow shard in another process (iceoryx2) on the first 30 frames of
/// TUM fr1/rpy: the same trajectory bytes as in-process, and the recording verifies.
#[test]
fn flow_actor_in_another_process_tracks_the_sample_identically() {
    let data = tum_data();
    let d = scratch("remote_flow");
    let base = default_graph_30_frames();
    let remote = base.replace(
        "id = \"flow1\"\ntype = \"tracking.flow\"\n",
        "id = \"flow1\"\ntype = \"tracking.flow\"\nprocess = \"flow\"\n",
    );
    assert_ne!(base, remote);
    std::fs::write(d.join("local.toml"), &base).unwrap();
    std::fs::write(d.join("remote.toml"), &remote).unwrap();
    let ds = data.to_str().unwrap();
    for g in ["local", "remote"] {
        let o = hislam(
            &[
                "run",
                "--graph",
                &format!("{g}.toml"),
                "--out",
                g,
                "--record",
                &format!("{g}.mcap"),
                "--quiet",
                ds,
            ],
            &d,
        );
        assert_no_panic(&o);
        assert!(o.status.success(), "{g}: {:?}", text(&o));
    }
    let a = std::fs::read(d.join("local/trajectory.tum")).unwrap();
    let b = std::fs::read(d.join("remote/trajectory.tum")).unwrap();
    assert_eq!(String::from_utf8_lossy(&a).lines().count(), 30);
    assert_eq!(
        a, b,
        "a flow shard in another process changed the trajectory"
    );
    let rec = record::read(&d.join("remote.mcap")).unwrap();
    assert!(!rec.topics["flow1.replies"].is_empty());
    let o = hislam(&["replay", "--verify", "remote.mcap"], &d);
    assert!(o.status.success(), "{:?}", text(&o));
    assert!(text(&o).0.contains("0 divergences"), "{:?}", text(&o));
    // A recording of ~2 GB: kept only when the test fails.
    let _ = std::fs::remove_dir_all(&d);
}

/// The number `N` of "0 divergences (N messages, ...)".
fn compared(out: &str) -> u64 {
    let s = out.split("0 divergences (").nth(1).unwrap();
    s.split(' ').next().unwrap().parse().unwrap()
}

#[test]
fn snapshots_let_verify_start_mid_recording() {
    let d = scratch("snapshots");
    for (g, ex) in [
        ("pipeline.toml", "threaded"),
        ("pipeline.toml", "deterministic"),
        ("feedback.toml", "threaded"),
    ] {
        let gp = graphs().join(g);
        let o = hislam(
            &[
                "run",
                "--graph",
                gp.to_str().unwrap(),
                "--executor",
                ex,
                "--record",
                "s.mcap",
                "--snapshot-every",
                if g == "pipeline.toml" { "7" } else { "2" },
                "--out",
                "out",
                "--quiet",
            ],
            &d,
        );
        assert!(o.status.success(), "{g} {ex}: {:?}", text(&o));
        let rec = record::read(&d.join("s.mcap")).unwrap();
        assert!(!rec.snapshots.is_empty(), "{g} {ex}: no snapshots recorded");
        // The reader's selections: only the snapshot each actor continues from, or none; the
        // head alone (graph and seed, no messages).
        let last = record::read_messages(
            &d.join("s.mcap"),
            &|_| true,
            record::SnapshotFilter::LastAtOrBefore(60),
            record::Bytes::Keep,
        )
        .unwrap();
        for (a, all) in &rec.snapshots {
            let want = all
                .iter()
                .rev()
                .find(|s| s.state.frame.is_some_and(|f| f <= 60));
            let got = last.snapshots.get(a).and_then(|v| v.first());
            assert_eq!(
                want.map(|s| &s.state),
                got.map(|s| &s.state),
                "{g} {ex}: {a}"
            );
            assert!(last.snapshots.get(a).is_none_or(|v| v.len() <= 1));
        }
        assert_eq!(last.topics.len(), rec.topics.len());
        let none = record::read_messages(
            &d.join("s.mcap"),
            &|_| true,
            record::SnapshotFilter::None,
            record::Bytes::Keep,
        )
        .unwrap();
        assert!(none.snapshots.is_empty());
        let head = record::read_head(&d.join("s.mcap")).unwrap();
        assert_eq!(head.graph_text(), rec.graph_text());
        assert_eq!(head.seed(), rec.seed());
        assert!(head.topics.is_empty() && head.inputs.is_empty());
        let full = hislam(&["replay", "--verify", "s.mcap"], &d);
        assert!(full.status.success(), "{g} {ex}: {:?}", text(&full));
        let n_full = compared(&text(&full).0);
        let from = if g == "pipeline.toml" { "60" } else { "2" };
        let o = hislam(&["replay", "--verify", "--from-frame", from, "s.mcap"], &d);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{g} {ex}: {out}\n{err}");
        assert!(out.contains(": snapshot after "), "{g} {ex}: {out}");
        let n_from = compared(&out);
        assert!(
            n_from < n_full,
            "{g} {ex}: resuming compared {n_from} messages, the full verify {n_full}"
        );
    }
    // A resumed actor is still checked: a change after the snapshot is found (actor, port, seq),
    // one before it is not replayed at all.
    let o = run_recorded(&d, "pipeline.toml", "threaded", "plain.mcap");
    assert!(o.status.success(), "{:?}", text(&o));
    let gp = graphs().join("pipeline.toml");
    let o = hislam(
        &[
            "run",
            "--graph",
            gp.to_str().unwrap(),
            "--record",
            "s.mcap",
            "--snapshot-every",
            "7",
            "--out",
            "out",
            "--quiet",
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let bug = |at: &str| {
        Command::new(BIN)
            .args(["replay", "--verify", "--from-frame", "60", "s.mcap"])
            .current_dir(&d)
            .env("HISLAM_TEST_SCALE_BUG", at)
            .output()
            .unwrap()
    };
    let o = bug("90");
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("divergence: actor scale, port out, seq 90:"),
        "{err}"
    );
    let o = bug("17");
    assert!(o.status.success(), "{:?}", text(&o));
    // Errors: no snapshots in the recording, snapshots without a recording, a start frame
    // without --verify.
    let o = hislam(
        &["replay", "--verify", "--from-frame", "5", "plain.mcap"],
        &d,
    );
    let (_, err) = text(&o);
    assert!(
        !o.status.success() && err.contains("holds no snapshots"),
        "{err}"
    );
    let o = hislam(
        &[
            "run",
            "--graph",
            gp.to_str().unwrap(),
            "--snapshot-every",
            "3",
        ],
        &d,
    );
    let (_, err) = text(&o);
    assert!(
        !o.status.success() && err.contains("needs --record"),
        "{err}"
    );
    let o = hislam(&["replay", "--from-frame", "5", "s.mcap"], &d);
    let (_, err) = text(&o);
    assert!(
        !o.status.success() && err.contains("needs --verify"),
        "{err}"
    );
    assert_no_panic(&o);
}

/// Every actor of the tracking graph continues bit-identically from its snapshot: the
/// snapshot holds all of its state (30 TUM frames, snapshots every 5 steps).
#[test]
fn tracking_graph_resumes_from_snapshots_bit_identically() {
    let data = tum_data();
    let d = scratch("snap_tracking");
    std::fs::write(d.join("g.toml"), default_graph_30_frames()).unwrap();
    let o = hislam(
        &[
            "run",
            "--graph",
            "g.toml",
            "--record",
            "t.mcap",
            "--snapshot-every",
            "5",
            "--foxglove",
            "off",
            "--out",
            "out",
            "--quiet",
            data.to_str().unwrap(),
        ],
        &d,
    );
    assert_no_panic(&o);
    assert!(o.status.success(), "{:?}", text(&o));
    let (_, err) = text(&o);
    assert!(!err.contains("no snapshots of actor"), "{err}");
    // Frame 29 is the last: the flow and BA actors do most of their work once the stream ends
    // (the front end initialises on the keyframes it has), so their snapshots are that late.
    let o = hislam(&["replay", "--verify", "--from-frame", "29", "t.mcap"], &d);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("0 divergences ("), "{out}");
    for a in [
        "source", "decode", "pre", "motion", "frontend", "flow0", "ba", "filler",
    ] {
        assert!(
            out.contains(&format!("from {a}: snapshot after ")),
            "{a} did not resume from a snapshot:\n{out}"
        );
    }
    // Replay reads recordings without the messages' bytes (`Bytes::Drop`) and verification
    // compares re-encoded messages: postcard's encoding must give every recorded message's
    // bytes back, for every payload type the tracking graph records.
    let keep = record::read(&d.join("t.mcap")).unwrap();
    let drop = record::read_messages(
        &d.join("t.mcap"),
        &|_| true,
        record::SnapshotFilter::None,
        record::Bytes::Drop,
    )
    .unwrap();
    let mut types = std::collections::BTreeSet::new();
    for (topic, msgs) in &keep.topics {
        let dropped = &drop.topics[topic];
        assert_eq!(msgs.len(), dropped.len(), "{topic}");
        for (m, dm) in msgs.iter().zip(dropped) {
            assert!(dm.data.is_empty());
            assert_eq!(
                postcard::to_stdvec(&m.msg).unwrap(),
                m.data,
                "{topic} seq {}",
                m.msg.meta.seq
            );
            assert_eq!(postcard::to_stdvec(&dm.msg).unwrap(), m.data, "{topic}");
            types.insert(m.msg.payload.msg_type().to_string());
        }
    }
    assert!(types.len() >= 6, "payload types covered: {types:?}");
    let _ = std::fs::remove_dir_all(&d);
}

/// `hislam replay` never rewrites what the recorded run wrote: a sink's absolute output path
/// (as `hislam run --rrd` records one) goes into the replay's `--out` directory instead.
#[test]
fn replay_writes_absolute_sink_paths_into_its_own_output_directory() {
    let d = scratch("replaypaths");
    let abs = d.join("kept");
    std::fs::create_dir_all(&abs).unwrap();
    let track = std::fs::read_to_string(root().join("graphs/tracking.toml")).unwrap();
    let g = track
        .replacen(
            "type = \"source.dataset\"\n",
            "type = \"source.dataset\"\nparams = { max_frames = 40 }\n",
            1,
        )
        .replacen(
            "id = \"traj\"\ntype = \"sink.trajectory_tum\"\n",
            &format!(
                "id = \"traj\"\ntype = \"sink.trajectory_tum\"\nparams = {{ path = \"{}\" }}\n",
                abs.join("run.tum").display()
            ),
            1,
        );
    assert_ne!(
        g, track,
        "graphs/tracking.toml changed: the test's edit found nothing"
    );
    std::fs::write(d.join("g.toml"), g).unwrap();
    let o = hislam(
        &[
            "run",
            "--graph",
            "g.toml",
            "--record",
            "r.mcap",
            "--out",
            "out",
            "--quiet",
            tum_data().to_str().unwrap(),
        ],
        &d,
    );
    assert!(o.status.success(), "{:?}", text(&o));
    let written = std::fs::read(abs.join("run.tum")).expect("the run wrote its trajectory");
    // Make any rewrite visible even if its bytes were equal.
    std::fs::write(abs.join("run.tum"), b"the recorded run's file\n").unwrap();
    let o = hislam(&["replay", "--verify", "r.mcap", "--out", "rep"], &d);
    let (out, err) = text(&o);
    assert!(
        o.status.success() && out.contains("0 divergences ("),
        "{out}\n{err}"
    );
    assert_eq!(
        std::fs::read(abs.join("run.tum")).unwrap(),
        b"the recorded run's file\n",
        "replay rewrote the recorded run's file"
    );
    assert_eq!(std::fs::read(d.join("rep/run.tum")).unwrap(), written);
}
