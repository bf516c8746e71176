//! JSON Schema of `graph.toml` (`hislam schema`), including each registered actor type's params
//! schema (selected with `if`/`then` on `type`) and its ports in the description.

use serde_json::{Value, json};

use crate::actor::{PortSpec, Registry};

fn ports(ps: &[PortSpec]) -> String {
    if ps.is_empty() {
        return "none".into();
    }
    ps.iter()
        .map(|p| {
            format!(
                "{} ({}{})",
                p.name,
                p.msg,
                if p.required { "" } else { ", optional" }
            )
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// The JSON Schema (draft 2020-12) of a graph file for the actor types in `registry`.
pub fn graph_schema(registry: &Registry) -> Value {
    let types: Vec<Value> = registry.iter().map(|f| json!(f.type_name)).collect();
    let mut cases: Vec<Value> = Vec::new();
    for f in registry.iter() {
        let mut params = (f.params_schema)().to_value();
        if let Some(o) = params.as_object_mut() {
            o.remove("$schema");
            o.insert(
                "description".into(),
                json!(format!(
                    "{}. Inputs: {}. Outputs: {}.",
                    f.doc,
                    ports(f.inputs),
                    ports(f.outputs)
                )),
            );
        }
        cases.push(json!({
            "if": {"properties": {"type": {"const": f.type_name}}, "required": ["type"]},
            "then": {"properties": {"params": params}}
        }));
    }
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "hislam graph.toml",
        "description": "A hislam dataflow graph: actors and the edges between their ports. See docs/graph-toml.md.",
        "type": "object",
        "additionalProperties": false,
        "required": ["version"],
        "properties": {
            "version": {"const": crate::graph::GRAPH_VERSION, "description": "Format version."},
            "seed": {"type": "integer", "minimum": 0, "description": "Default run seed (`--seed` overrides)."},
            "actor": {
                "type": "array",
                "items": {
                    "type": "object",
                    "additionalProperties": false,
                    "required": ["id", "type"],
                    "properties": {
                        "id": {"type": "string", "pattern": "^[a-z0-9_]+$", "description": "Unique actor id."},
                        "type": {"enum": types, "description": "A registered actor type."},
                        "process": {"type": "string", "pattern": "^[a-z0-9_]+$", "description": "Separate OS process to run the actor in; absent: the main process."},
                        "host": {"type": "string", "minLength": 1, "description": "Program hosting the actor's process (needs `process`; relative to the graph file; the same for every actor of that process); absent: `hislam actor-host`. docs/wire-protocol.md."},
                        "params": {"type": "object", "description": "Parameters of the actor type."}
                    },
                    "allOf": cases
                }
            },
            "edge": {
                "type": "array",
                "items": {
                    "type": "object",
                    "additionalProperties": false,
                    "required": ["from", "to"],
                    "properties": {
                        "from": {"type": "string", "pattern": "^[a-z0-9_]+\\.[A-Za-z0-9_]+$", "description": "Output port, \"actor.port\"."},
                        "to": {"type": "string", "pattern": "^[a-z0-9_]+\\.[A-Za-z0-9_]+$", "description": "Input port, \"actor.port\"."},
                        "queue": {"type": "integer", "minimum": 1, "default": crate::graph::DEFAULT_QUEUE, "description": "Bounded queue length (threaded executor)."},
                        "policy": {"enum": ["block", "drop-oldest"], "default": "block", "description": "What a full queue does."},
                        "feedback": {"type": "boolean", "default": false, "description": "Marks an edge that closes a cycle (delivered in the next round)."}
                    }
                }
            }
        }
    })
}
