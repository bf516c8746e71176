//! The run summary (`OUT/summary.json`).
//!
//! Layout: `{"deterministic": {...}, "timing": {...}}`. The `deterministic` part is the same for
//! every run of the same graph, input and seed on the deterministic executor (and on the
//! threaded one when no edge drops messages); `timing` holds what depends on the machine and
//! the schedule: wall time, rates, time spent inside each actor (measured by the executor around
//! each call; actors never read clocks) and queue drops.

use serde_json::{Value, json};

use crate::exec::RunReport;
use crate::graph::Graph;

/// The summary of a run as JSON.
pub fn summary(graph: &Graph, r: &RunReport) -> Value {
    let wall_s = r.wall.as_secs_f64();
    let actors: Vec<Value> = r
        .actors
        .iter()
        .map(|a| {
            json!({
                "id": a.id,
                "type": a.type_name,
                "calls": a.calls,
                "messages_in": a.messages_in,
                "messages_out": a.messages_out,
                "warnings": a.warnings,
            })
        })
        .collect();
    let timing: Vec<Value> = r
        .actors
        .iter()
        .map(|a| {
            let total = a.step_ns as f64 * 1e-9;
            json!({
                "id": a.id,
                "step_total_s": total,
                "end_of_input_s": a.end_ns as f64 * 1e-9,
                "step_mean_us": if a.calls > 0 { total * 1e6 / a.calls as f64 } else { 0.0 },
            })
        })
        .collect();
    let edges: Vec<Value> = graph
        .edges
        .iter()
        .zip(&r.edge_drops)
        .map(|(e, d)| {
            json!({
                "from": graph.topic(e.from.0, e.from.1),
                "to": format!("{}.{}", graph.actors[e.to.0].id, graph.actors[e.to.0].factory.inputs[e.to.1].name),
                "drops": d,
            })
        })
        .collect();
    json!({
        "deterministic": {
            "hislam_version": env!("CARGO_PKG_VERSION"),
            "executor": r.executor.name(),
            "seed": r.seed,
            "frames": r.frames,
            "failure": r.failure.as_ref().map(|f| f.to_string()),
            "actors": actors,
        },
        "timing": {
            "wall_s": wall_s,
            "frames_per_s": if wall_s > 0.0 { r.frames as f64 / wall_s } else { 0.0 },
            "actors": timing,
            "edges": edges,
        }
    })
}
