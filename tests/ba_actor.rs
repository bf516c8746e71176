//! The `tracking.ba` actor in the default graph (issue 3): the graph check refuses mis-wired BA
//! request/reply edges, and BA as an actor gives the trajectory bytes of the in-frontend solver
//! (`ba = "kernel"`) with both executors, with a recording that verifies.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use hislam_runtime::record;

const BIN: &str = env!("CARGO_BIN_EXE_hislam");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hislam-ba-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn hislam(args: &[&str], cwd: &Path) -> Output {
    Command::new(BIN)
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn default_graph() -> String {
    std::fs::read_to_string(root().join("graph.toml")).unwrap()
}

/// `graphs/tracking.toml`: the default graph's tracking actors (the same `frontend` and `ba`
/// params and edges) without the map, which the BA actor never talks to; the runs below use it
/// so that they cost seconds, not minutes, in a debug build.
fn tracking_graph() -> String {
    let g = std::fs::read_to_string(root().join("graphs/tracking.toml")).unwrap();
    for piece in [REPLY_EDGE, REQUEST_EDGE, "ba = \"actor\", max_factors"] {
        assert!(
            g.contains(piece) && default_graph().contains(piece),
            "graph.toml and graphs/tracking.toml differ in `{piece}`"
        );
    }
    g
}

/// `graph.toml` with `from` replaced by `to` (which must occur exactly once).
fn edit(g: &str, from: &str, to: &str) -> String {
    assert_eq!(g.matches(from).count(), 1, "`{from}` in graph.toml");
    g.replace(from, to)
}

const REPLY_EDGE: &str =
    "[[edge]]\nfrom = \"ba.replies\"\nto = \"frontend.ba_replies\"\nfeedback = true\n";
const REQUEST_EDGE: &str = "[[edge]]\nfrom = \"frontend.ba_requests\"\nto = \"ba.requests\"\n";

#[test]
fn check_accepts_the_default_graph_and_rejects_miswired_ba() {
    let d = scratch("check");
    let g = default_graph();
    assert!(
        g.contains("ba = \"actor\", max_factors"),
        "the default graph uses the BA actor"
    );
    let o = hislam(&["check", "graph.toml"], &root());
    assert!(o.status.success(), "{}", text(&o));
    let cases = [
        (
            "no_feedback",
            edit(&g, REPLY_EDGE, &REPLY_EDGE.replace("feedback = true\n", "")),
            "cycle without a feedback edge",
        ),
        (
            "reply_to_flow",
            edit(
                &g,
                REPLY_EDGE,
                &REPLY_EDGE.replace("ba_replies", "flow_replies"),
            ),
            "message type mismatch: `ba.replies` carries BaReply, `frontend.flow_replies` expects FlowReply",
        ),
        (
            "flow_to_ba",
            edit(
                &g,
                REQUEST_EDGE,
                &REQUEST_EDGE.replace("ba_requests", "flow_requests"),
            ),
            "message type mismatch: `frontend.flow_requests` carries FlowRequest, `ba.requests` expects BaRequest",
        ),
        (
            "unwired",
            edit(&g, REQUEST_EDGE, ""),
            "actor `ba`: required input `requests` (BaRequest) is not connected",
        ),
    ];
    for (name, graph, want) in cases {
        let file = format!("{name}.toml");
        std::fs::write(d.join(&file), graph).unwrap();
        let o = hislam(&["check", &file], &d);
        assert!(!o.status.success(), "{name}: accepted");
        assert!(text(&o).contains(want), "{name}: {}", text(&o));
    }
}

/// Runs `graph` (a tracking graph: its source has no params) on the first 30 frames of TUM
/// fr1/rpy; returns the trajectory bytes.
fn run_30(d: &Path, graph: &str, name: &str, executor: &str, record: bool) -> (Output, Vec<u8>) {
    let data = std::env::var_os("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/data"))
        .join("tum_fr1_rpy");
    if !data.join("rgb.txt").exists() {
        panic!("{}: missing (set HISLAM_DATA)", data.display());
    }
    let graph = edit(
        graph,
        "type = \"source.dataset\"\n",
        "type = \"source.dataset\"\nparams = { max_frames = 30 }\n",
    );
    std::fs::write(d.join(format!("{name}.toml")), graph).unwrap();
    let (g, rec) = (format!("{name}.toml"), format!("{name}.mcap"));
    let mut args = vec![
        "run",
        "--graph",
        &g,
        "--out",
        name,
        "--executor",
        executor,
        "--quiet",
    ];
    if record {
        args.extend(["--record", &rec]);
    }
    args.push(data.to_str().unwrap());
    let o = hislam(&args, d);
    let traj = std::fs::read(d.join(name).join("trajectory.tum")).unwrap_or_default();
    (o, traj)
}

#[test]
fn ba_actor_tracks_the_sample_like_the_in_frontend_solver() {
    let d = scratch("same");
    let actor = tracking_graph();
    let inline = edit(
        &actor,
        "ba = \"actor\", max_factors",
        "ba = \"kernel\", max_factors",
    );
    let (o, want) = run_30(&d, &inline, "inline", "threaded", false);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(String::from_utf8_lossy(&want).lines().count(), 30);
    for ex in ["threaded", "deterministic"] {
        let name = format!("actor_{ex}");
        let (o, got) = run_30(&d, &actor, &name, ex, true);
        assert!(o.status.success(), "{ex}: {}", text(&o));
        assert!(got == want, "{ex}: the BA actor changed the trajectory");
        let rec = record::read(&d.join(format!("{name}.mcap"))).unwrap();
        let (reqs, reps) = (
            &rec.topics["frontend.ba_requests"],
            &rec.topics["ba.replies"],
        );
        assert!(!reqs.is_empty() && reqs.len() == reps.len(), "{ex}");
        let o = hislam(&["replay", "--verify", &format!("{name}.mcap")], &d);
        assert!(o.status.success(), "{ex}: {}", text(&o));
        assert!(text(&o).contains("0 divergences"), "{ex}: {}", text(&o));
    }
    // Two recordings: kept only when the test fails.
    let _ = std::fs::remove_dir_all(&d);
}

/// Mistakes `hislam check` cannot see (it checks params against their schema but does not build
/// the actors, and which ports a frontend uses depends on its params) fail the run instead of
/// writing a trajectory: an unknown solver name at build time, `ba = "actor"` with no BA actor
/// wired at the end of input (the frontend's feedback never comes).
#[test]
fn ba_mistakes_the_check_cannot_see_fail_the_run() {
    let d = scratch("missing");
    let g = tracking_graph();
    let bad = edit(
        &g,
        "params = { solver = \"kernel\" }",
        "params = { solver = \"gpu\" }",
    );
    let (o, traj) = run_30(&d, &bad, "bad", "deterministic", false);
    assert!(
        !o.status.success() && traj.is_empty(),
        "ran with solver gpu"
    );
    assert!(
        text(&o).contains("param `solver`") && text(&o).contains("unknown BA solver `gpu`"),
        "{}",
        text(&o)
    );
    let g = edit(&g, REQUEST_EDGE, "");
    let g = edit(&g, REPLY_EDGE, "");
    let g = edit(
        &g,
        "[[actor]]\nid = \"ba\"\ntype = \"tracking.ba\"\nparams = { solver = \"kernel\" }\n",
        "",
    );
    let (o, traj) = run_30(&d, &g, "missing", "deterministic", false);
    assert!(!o.status.success(), "ran without a BA actor");
    assert!(traj.is_empty());
    assert!(text(&o).contains("frontend"), "{}", text(&o));
    assert!(text(&o).contains("feedback"), "{}", text(&o));
}
