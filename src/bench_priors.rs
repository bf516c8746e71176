//! `hislam bench priors`: the depth priors and their alignment (docs/priors.md) side by side on
//! the sequences with sensor depth (TUM fr1/rpy, the 20 Replica frames): no prior (monocular),
//! the sensor depth as a metric prior (the RGB-D mode, `graphs/rgbd.toml`), and the sensor depth
//! distorted into a stand-in for a monocular prior (`prior.sensor_depth` with `distort`: a
//! relative scale, a smooth ±20 % scale field, noise, holes) aligned by one scale, by scale and
//! shift, and by JDSA's 2x2 grid. Per variant: Sim3 ATE, the final keyframes' depth Abs Rel
//! (median-scaled, spec §12.5), frames/s. Every variant is `graphs/rgbd.toml` with params
//! changed, so the comparison is of the prior and its alignment only.

use std::path::PathBuf;

use anyhow::{Context, anyhow};
use hislam_runtime::Registry;
use serde_json::{Value, json};

use crate::bench_tracking::{GraphRun, keyframe_depth, run_graph};

/// Options of `hislam bench priors`.
#[derive(clap::Args, Debug, Clone)]
pub struct PriorsArgs {
    /// Data folder holding `tum_fr1_rpy` and `replica_room0_20` (a missing one is skipped).
    #[arg(long, default_value = "../shared/data")]
    pub data: PathBuf,
    /// Bench these dataset folders (with sensor depth) instead of the two of --data; repeatable.
    #[arg(long = "input")]
    pub inputs: Vec<PathBuf>,
    /// The RGB-D graph the variants are made from.
    #[arg(long, default_value = "graphs/rgbd.toml")]
    pub graph: PathBuf,
    /// Only these variants (comma-separated: mono, rgbd, scale, scale_shift, grid).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Also write the results as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Scratch folder for the runs' outputs (default: a folder under the system temp dir).
    #[arg(long)]
    pub scratch: Option<PathBuf>,
}

/// A variant of the RGB-D graph.
struct VariantSpec {
    key: &'static str,
    what: &'static str,
    /// The frontend's `prior` and `prior_align`.
    prior: &'static str,
    align: &'static str,
    /// `prior.sensor_depth`'s `distort`.
    distort: bool,
    /// The frontend's `prior_alpha` (`None`: the graph's); the relative priors use the spec's
    /// `mono_depth_alpha` 0.01.
    alpha: Option<f64>,
}

const VARIANTS: &[VariantSpec] = &[
    VariantSpec {
        key: "mono",
        what: "no prior (monocular)",
        prior: "none",
        align: "auto",
        distort: false,
        alpha: None,
    },
    VariantSpec {
        key: "rgbd",
        what: "sensor depth, metric (RGB-D)",
        prior: "actor",
        align: "auto",
        distort: false,
        alpha: None,
    },
    VariantSpec {
        key: "scale",
        what: "distorted depth, one scale",
        prior: "actor",
        align: "scale",
        distort: true,
        alpha: Some(0.01),
    },
    VariantSpec {
        key: "scale_shift",
        what: "distorted depth, scale + shift",
        prior: "actor",
        align: "scale_shift",
        distort: true,
        alpha: Some(0.01),
    },
    VariantSpec {
        key: "grid",
        what: "distorted depth, JDSA 2x2 grid",
        prior: "actor",
        align: "grid",
        distort: true,
        alpha: Some(0.01),
    },
];

/// Id and output file of the `sink.keyframes` on the frontend's `aligned_priors`.
const PRIOR_SINK: &str = "bench_priors";
const PRIOR_FILE: &str = "bench-priors.txt";

/// The graph text of a variant: `base` with the frontend's prior params and the prior actor's
/// `distort` set.
fn variant_graph(
    base: &str,
    prior: &str,
    align: &str,
    distort: bool,
    alpha: Option<f64>,
) -> anyhow::Result<String> {
    let mut t: toml::Table = base.parse().context("the RGB-D graph is not valid TOML")?;
    let actors = t
        .get_mut("actor")
        .and_then(|a| a.as_array_mut())
        .ok_or_else(|| anyhow!("the graph has no [[actor]]"))?;
    let mut found = (false, false);
    let (mut frontend, mut pre) = (None, None);
    for a in actors.iter_mut() {
        let Some(tab) = a.as_table_mut() else {
            continue;
        };
        let ty = tab
            .get("type")
            .and_then(|v| v.as_str())
            .unwrap_or("")
            .to_string();
        let id = tab.get("id").and_then(|v| v.as_str()).map(str::to_string);
        let params = tab
            .entry("params")
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let Some(params) = params.as_table_mut() else {
            continue;
        };
        if ty == "preprocess" {
            pre = id.clone();
        }
        if ty == "tracking.frontend" {
            frontend = id;
            params.insert("prior".into(), prior.into());
            params.insert("prior_align".into(), align.into());
            if let Some(a) = alpha {
                params.insert("prior_alpha".into(), a.into());
            }
            found.0 = true;
        } else if ty == "prior.sensor_depth" {
            params.insert("distort".into(), distort.into());
            found.1 = true;
        }
    }
    if !(found.0 && found.1) {
        return Err(anyhow!(
            "the graph needs a tracking.frontend and a prior.sensor_depth actor"
        ));
    }
    // The aligned priors against sensor depth, like the keyframes' depth (the paper's "prior,
    // one scale" / "prior, 2x2 grid" rows): a second `sink.keyframes`.
    if let (true, Some(fe), Some(pre)) = (prior != "none", frontend, pre) {
        let extra: toml::Table = format!(
            "[[actor]]\nid = \"{PRIOR_SINK}\"\ntype = \"sink.keyframes\"\nparams = {{ path = \"{PRIOR_FILE}\" }}\n\n\
             [[edge]]\nfrom = \"{fe}.aligned_priors\"\nto = \"{PRIOR_SINK}.keyframes\"\nqueue = 1024\n\n\
             [[edge]]\nfrom = \"{pre}.depth\"\nto = \"{PRIOR_SINK}.depth\"\nqueue = 1024\n"
        )
        .parse()
        .context("the aligned-prior sink")?;
        for key in ["actor", "edge"] {
            let add = extra.get(key).and_then(|v| v.as_array()).cloned();
            if let (Some(add), Some(to)) = (add, t.get_mut(key).and_then(|v| v.as_array_mut())) {
                to.extend(add);
            }
        }
    }
    Ok(toml::to_string(&t)?)
}

/// Runs the bench and prints the table.
pub fn run(reg: &Registry, args: &PriorsArgs) -> anyhow::Result<()> {
    let base = std::fs::read_to_string(&args.graph)
        .with_context(|| format!("{}: cannot read", args.graph.display()))?;
    let inputs: Vec<PathBuf> = if args.inputs.is_empty() {
        ["tum_fr1_rpy", "replica_room0_20"]
            .iter()
            .map(|n| args.data.join(n))
            .filter(|p| p.is_dir())
            .collect()
    } else {
        args.inputs.clone()
    };
    if inputs.is_empty() {
        return Err(anyhow!(
            "no input: neither tum_fr1_rpy nor replica_room0_20 under {}",
            args.data.display()
        ));
    }
    let scratch = args.scratch.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("hislam-bench-priors-{}", std::process::id()))
    });
    std::fs::create_dir_all(&scratch)
        .with_context(|| format!("{}: cannot create", scratch.display()))?;
    let mut rows: Vec<Value> = Vec::new();
    println!(
        "| sequence | variant | ATE [m] | keyframe depth Abs Rel [%], one scale per run | δ<1.25 [%] | scale | Abs Rel [%], per keyframe | median rel. error [%], per keyframe | aligned prior: Abs Rel [%], per keyframe | aligned prior: median rel. error [%], per keyframe | keyframes | frames/s |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for input in &inputs {
        let name = input
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        for v in VARIANTS {
            let (key, what) = (v.key, v.what);
            if !args.only.is_empty() && !args.only.iter().any(|o| o == key) {
                continue;
            }
            let text = variant_graph(&base, v.prior, v.align, v.distort, v.alpha)?;
            let gfile = scratch.join(format!("{key}.toml"));
            std::fs::write(&gfile, &text)
                .with_context(|| format!("{}: cannot write", gfile.display()))?;
            let out = scratch.join(format!("{name}-{key}"));
            let r: GraphRun = run_graph(reg, &gfile, input, &out)?;
            let ate = r.ate.as_ref().map(|a| a.rmse).ok();
            let d = r.depth;
            let a = keyframe_depth(&out.join(PRIOR_FILE));
            let pct = |v: Option<[f64; 6]>, i: usize| {
                v.map_or("-".to_string(), |v| format!("{:.2}", 100.0 * v[i]))
            };
            println!(
                "| {name} | {what} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} |",
                ate.map_or("-".into(), |a| format!("{a:.4}")),
                pct(d, 0),
                d.map_or("-".into(), |d| format!("{:.1}", 100.0 * d[2])),
                d.map_or("-".into(), |d| format!("{:.3}", d[3])),
                pct(d, 4),
                pct(d, 5),
                pct(a, 4),
                pct(a, 5),
                r.keyframes.map_or("-".into(), |k| k.to_string()),
                r.fps()
            );
            rows.push(json!({
                "sequence": name,
                "variant": key,
                "what": what,
                "ate_m": ate,
                "depth_abs_rel": d.map(|d| d[0]),
                "depth_abs_diff_m": d.map(|d| d[1]),
                "depth_delta_1_25": d.map(|d| d[2]),
                "depth_scale": d.map(|d| d[3]),
                "depth_abs_rel_per_keyframe": d.map(|d| d[4]),
                "depth_median_rel_per_keyframe": d.map(|d| d[5]),
                "aligned_prior_abs_rel_per_keyframe": a.map(|a| a[4]),
                "aligned_prior_median_rel_per_keyframe": a.map(|a| a[5]),
                "keyframes": r.keyframes,
                "frames_per_s": r.fps(),
                "poses": r.poses,
                "frames": r.report.frames,
            }));
        }
    }
    if let Some(j) = &args.json {
        std::fs::write(j, serde_json::to_string_pretty(&rows)?)
            .with_context(|| format!("{}: cannot write", j.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_runtime::graph;

    /// Every variant of the RGB-D graph loads; the ones with a prior get the aligned-prior sink
    /// on the frontend's `aligned_priors` (with the sensor depth to compare against), the
    /// monocular one does not.
    #[test]
    fn variants_load_and_the_prior_variants_get_the_aligned_prior_sink() {
        let (reg, dir, base) = crate::shipped_graph("graphs/rgbd.toml");
        for v in VARIANTS {
            let text = variant_graph(&base, v.prior, v.align, v.distort, v.alpha).unwrap();
            let g = graph::load_str("variant.toml", dir, &text, &reg)
                .unwrap_or_else(|e| panic!("{}: {e}", v.key));
            let sink = g.actors.iter().position(|a| a.id == PRIOR_SINK);
            assert_eq!(sink.is_some(), v.prior != "none", "{}", v.key);
            if let Some(i) = sink {
                let from: Vec<String> = g
                    .edges
                    .iter()
                    .filter(|e| e.to.0 == i)
                    .map(|e| {
                        let a = &g.actors[e.from.0];
                        format!("{}.{}", a.id, a.factory.outputs[e.from.1].name)
                    })
                    .collect();
                assert_eq!(from, ["frontend.aligned_priors", "pre.depth"], "{}", v.key);
            }
        }
    }
}
