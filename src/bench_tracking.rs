//! `hislam bench tracking`: the tracking graph end to end on the shared datasets (TUM fr1/rpy in
//! full, the 20 Replica frames) or on given inputs, repeated `--runs` times, with the Sim3 ATE of
//! `hislam_geom` (the evaluator of `hislam eval ate`), the input rate over the whole run (wall
//! time), the time inside each actor, frames posed / lost, and whether the trajectories of the
//! repeated runs are bit-identical. The weights-free baseline DSO (`shared/tools/dso/dso.sh`) runs
//! the same number of times in the same invocation, evaluated by the same ATE code.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, anyhow, bail};
use hislam_geom::{Align, AteReport, ate::DEFAULT_MAX_DT};
use hislam_runtime::exec::{self, ExecutorKind, RunReport};
use hislam_runtime::{BuildCtx, Registry, replay};
use serde_json::{Value, json};

/// Options of `hislam bench tracking`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrackingArgs {
    /// Data folder holding `tum_fr1_rpy` and `replica_room0_20` (a missing one is skipped).
    #[arg(long, default_value = "../shared/data")]
    pub data: PathBuf,
    /// Bench these inputs (dataset folders or .mcap recordings) instead of the two datasets of
    /// --data; repeatable.
    #[arg(long = "input")]
    pub inputs: Vec<PathBuf>,
    /// Runs per input (hislam, and DSO when it runs).
    #[arg(long, default_value_t = 1)]
    pub runs: usize,
    /// Folder holding DSO's `dso.sh` (default: DATA/../tools/dso when it exists), or `none`.
    #[arg(long)]
    pub dso: Option<String>,
    /// The graph file.
    #[arg(long, default_value = "graph.toml")]
    pub graph: PathBuf,
    /// Also write the results as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Scratch folder for the runs' outputs (default: a folder under the system temp dir).
    #[arg(long)]
    pub scratch: Option<PathBuf>,
}

/// One hislam run of the graph on one input.
#[derive(Debug, Clone)]
pub struct GraphRun {
    pub report: RunReport,
    /// `OUT/trajectory.tum` as written by the sink.
    pub trajectory: String,
    /// Sim3 ATE against `OUT/groundtruth.tum`, or why it could not be computed.
    pub ate: Result<AteReport, String>,
    /// Poses in the trajectory file.
    pub poses: usize,
    /// Warnings of all actors, prefixed with the actor id.
    pub warnings: Vec<String>,
}

impl GraphRun {
    /// Frames whose keyframe the front end reported lost (warnings `tracking lost`).
    pub fn lost(&self) -> usize {
        self.warnings
            .iter()
            .filter(|w| w.contains("tracking lost"))
            .count()
    }

    /// Input frames per second over the whole run (wall time).
    pub fn fps(&self) -> f64 {
        self.report.frames as f64 / self.report.wall.as_secs_f64().max(1e-9)
    }
}

fn count_poses(text: &str) -> usize {
    text.lines()
        .filter(|l| {
            let l = l.trim();
            !l.is_empty() && !l.starts_with('#')
        })
        .count()
}

/// Sim3 ATE of the TUM file `est` against `gt` with `hislam_geom` (as `hislam eval ate`).
pub fn ate_files(gt: &Path, est: &Path) -> Result<AteReport, String> {
    let read = |p: &Path| {
        std::fs::read_to_string(p).map_err(|e| format!("{}: cannot read: {e}", p.display()))
    };
    hislam_geom::evaluate_tum(
        &gt.display().to_string(),
        &read(gt)?,
        &est.display().to_string(),
        &read(est)?,
        Align::Sim3,
        DEFAULT_MAX_DT,
    )
    .map_err(|e| e.to_string())
}

/// Runs `graph` on `input` (dataset folder or .mcap recording) in this process with the threaded
/// executor, writes `out/summary.json` and the sinks' files, and evaluates the trajectory.
pub fn run_graph(
    reg: &Registry,
    graph: &Path,
    input: &Path,
    out: &Path,
) -> anyhow::Result<GraphRun> {
    let g = crate::load_graph(graph, reg)?;
    let seed = g.seed;
    let _ = std::fs::remove_dir_all(out);
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let build = BuildCtx {
        graph_dir: g.dir.clone(),
        input: Some(input.to_path_buf()),
        out_dir: Some(out.to_path_buf()),
    };
    let host = crate::remote_host()?;
    let mut actors = exec::instantiate(&g, seed, &build, Some(&host))?;
    if crate::is_mcap(input) {
        let rec = replay::read_sources(input, &g)?;
        replay::swap_sources(&g, &mut actors, &rec)?;
    }
    let report = crate::execute(
        &g,
        actors,
        seed,
        ExecutorKind::Threaded,
        None,
        Some(input),
        true,
    )?;
    crate::write_summary(out, &g, &report)?;
    if let Some(f) = &report.failure {
        bail!("{}: run stopped: {f}", input.display());
    }
    let traj_path = out.join("trajectory.tum");
    let trajectory = std::fs::read_to_string(&traj_path).with_context(|| {
        format!(
            "{}: cannot read (the graph needs a sink.trajectory_tum)",
            traj_path.display()
        )
    })?;
    let gt = out.join("groundtruth.tum");
    let ate = if gt.exists() {
        ate_files(&gt, &traj_path)
    } else {
        Err("no ground truth".into())
    };
    let warnings = report
        .actors
        .iter()
        .flat_map(|a| a.warnings.iter().map(move |w| format!("{}: {w}", a.id)))
        .collect();
    Ok(GraphRun {
        poses: count_poses(&trajectory),
        trajectory,
        ate,
        warnings,
        report,
    })
}

/// One DSO run as `dso.sh` reported it, with the ATE recomputed here.
#[derive(Debug, Clone)]
struct DsoRun {
    status: String,
    posed: usize,
    total: usize,
    wall_s: f64,
    ate: Result<AteReport, String>,
}

/// Where `dso.sh` lives, or None (with the reason) when DSO is not to run.
fn dso_dir(args: &TrackingArgs) -> Result<PathBuf, String> {
    match args.dso.as_deref() {
        Some("none") => Err("--dso none".into()),
        Some(d) => Ok(PathBuf::from(d)),
        None => {
            let d = args.data.join("..").join("tools").join("dso");
            if d.join("dso.sh").exists() {
                Ok(d)
            } else {
                Err(format!("{} not found (give --dso DIR)", d.display()))
            }
        }
    }
}

/// Runs `dso.sh run DS --runs N --out DIR` and reads its summary.tsv and pose files.
fn run_dso(dir: &Path, ds: &Path, runs: usize, out: &Path) -> anyhow::Result<Vec<DsoRun>> {
    let script = dir.join("dso.sh");
    if !script.exists() {
        bail!("{}: not found", script.display());
    }
    let _ = std::fs::remove_dir_all(out);
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let o = Command::new("bash")
        .arg(&script)
        .arg("run")
        .arg(ds)
        .arg("--runs")
        .arg(runs.to_string())
        .arg("--out")
        .arg(out)
        .output()
        .with_context(|| format!("cannot start {}", script.display()))?;
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        let tail: Vec<&str> = err.lines().rev().take(5).collect();
        bail!(
            "{} run failed ({}): {}",
            script.display(),
            o.status,
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        );
    }
    let tsv = out.join("summary.tsv");
    let text =
        std::fs::read_to_string(&tsv).with_context(|| format!("{}: cannot read", tsv.display()))?;
    let mut lines = text.lines();
    let head: Vec<&str> = lines
        .next()
        .ok_or_else(|| anyhow!("{}: empty", tsv.display()))?
        .split('\t')
        .collect();
    let col = |name: &str| {
        head.iter()
            .position(|h| *h == name)
            .ok_or_else(|| anyhow!("{}: no column `{name}`", tsv.display()))
    };
    let (c_run, c_exit, c_posed, c_total, c_wall) = (
        col("run")?,
        col("exit")?,
        col("all_posed")?,
        col("total")?,
        col("wall_s")?,
    );
    let gt = ds.join("groundtruth.txt");
    let mut res = Vec::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split('\t').collect();
        let get = |c: usize| {
            f.get(c)
                .copied()
                .ok_or_else(|| anyhow!("{}:{}: too few columns", tsv.display(), n + 2))
        };
        let run = get(c_run)?;
        // The run folder is `<dataset>_<calib>_<label>_run<i>`.
        let suffix = format!("_run{run}");
        let run_dir = std::fs::read_dir(out)?
            .filter_map(Result::ok)
            .map(|e| e.path())
            .find(|p| {
                p.is_dir()
                    && p.file_name()
                        .and_then(|s| s.to_str())
                        .is_some_and(|s| s.ends_with(&suffix))
            });
        let ate = match run_dir {
            Some(d) if d.join("result_allframes.txt").exists() => {
                ate_files(&gt, &d.join("result_allframes.txt"))
            }
            _ => Err("no pose file".into()),
        };
        res.push(DsoRun {
            status: get(c_exit)?.to_string(),
            posed: get(c_posed)?.trim().parse().unwrap_or(0),
            total: get(c_total)?.trim().parse().unwrap_or(0),
            wall_s: get(c_wall)?.trim().parse().unwrap_or(f64::NAN),
            ate,
        });
    }
    Ok(res)
}

fn fmt_ate(a: &Result<AteReport, String>) -> String {
    match a {
        Ok(r) => format!("{:.4} m ({} pairs)", r.rmse, r.pairs),
        Err(e) => format!("n/a ({e})"),
    }
}

fn ate_json(a: &Result<AteReport, String>) -> Value {
    match a {
        Ok(r) => json!({
            "rmse_m": r.rmse, "mean_m": r.mean, "median_m": r.median, "max_m": r.max,
            "pairs": r.pairs, "scale": r.transform.s,
        }),
        Err(e) => json!({ "error": e }),
    }
}

/// Benches one input: `runs` hislam runs, then DSO when wanted and possible. Prints as it goes
/// and returns the JSON record.
fn bench_input(
    reg: &Registry,
    args: &TrackingArgs,
    name: &str,
    input: &Path,
    scratch: &Path,
) -> anyhow::Result<Value> {
    println!("== {name}: {}", input.display());
    let mut runs = Vec::new();
    for k in 0..args.runs {
        let out = scratch.join(format!("{name}-run{}", k + 1));
        let r = run_graph(reg, &args.graph, input, &out)?;
        println!(
            "  hislam run {}: {} frames, {} posed, {} lost; Sim3 ATE {}; {:.1} s wall, {:.1} frames/s",
            k + 1,
            r.report.frames,
            r.poses,
            r.lost(),
            fmt_ate(&r.ate),
            r.report.wall.as_secs_f64(),
            r.fps()
        );
        runs.push(r);
    }
    let Some(first) = runs.first() else {
        bail!("--runs must be at least 1");
    };
    let identical = runs.iter().all(|r| r.trajectory == first.trajectory);
    println!(
        "  trajectories of the {} runs bit-identical: {}",
        runs.len(),
        if runs.len() < 2 {
            "n/a (1 run)"
        } else if identical {
            "yes"
        } else {
            "NO"
        }
    );
    println!("  time inside each actor (s, per run; actors run in parallel threads):");
    for (i, a) in first.report.actors.iter().enumerate() {
        let t: Vec<String> = runs
            .iter()
            .map(|r| format!("{:.2}", r.report.actors[i].step_ns as f64 * 1e-9))
            .collect();
        println!("    {:<12} {}", a.id, t.join("  "));
    }
    let mut warned = first.warnings.clone();
    warned.dedup();
    for w in warned.iter().take(10) {
        println!("  warning (run 1): {w}");
    }
    if warned.len() > 10 {
        println!("  ... {} more warnings in summary.json", warned.len() - 10);
    }

    let dso_json = if input.join("rgb.txt").exists() || input.join("mav0").exists() {
        match dso_dir(args) {
            Err(why) => {
                println!("  DSO: skipped ({why})");
                json!({ "skipped": why })
            }
            Ok(dir) => {
                let t0 = Instant::now();
                match run_dso(&dir, input, args.runs, &scratch.join(format!("{name}-dso"))) {
                    Err(e) => {
                        println!("  DSO: failed to run: {e:#}");
                        json!({ "error": format!("{e:#}") })
                    }
                    Ok(d) => {
                        for (k, r) in d.iter().enumerate() {
                            let fps = if r.status == "ok" && r.wall_s > 0.0 {
                                format!("{:.1}", r.total as f64 / r.wall_s)
                            } else {
                                "n/a".into()
                            };
                            println!(
                                "  DSO run {}: [{}] {}/{} posed; Sim3 ATE {}; {:.1} s wall, {fps} frames/s",
                                k + 1,
                                r.status,
                                r.posed,
                                r.total,
                                fmt_ate(&r.ate),
                                r.wall_s
                            );
                        }
                        let crashed = d.iter().filter(|r| r.status != "ok").count();
                        println!(
                            "  DSO: {crashed} of {} runs crashed ({:.0} s in all, images prepared once and cached)",
                            d.len(),
                            t0.elapsed().as_secs_f64()
                        );
                        json!({
                            "runs": d.iter().map(|r| json!({
                                "status": r.status, "posed": r.posed, "frames": r.total,
                                "wall_s": r.wall_s, "ate": ate_json(&r.ate),
                            })).collect::<Vec<_>>(),
                            "crashed": crashed,
                        })
                    }
                }
            }
        }
    } else {
        let why = "dso.sh reads TUM-style (rgb.txt) or EuRoC-style folders only";
        println!("  DSO: skipped ({why})");
        json!({ "skipped": why })
    };

    Ok(json!({
        "name": name,
        "input": input.display().to_string(),
        "bit_identical": identical,
        "hislam": runs.iter().map(|r| json!({
            "frames": r.report.frames,
            "posed": r.poses,
            "lost": r.lost(),
            "ate": ate_json(&r.ate),
            "wall_s": r.report.wall.as_secs_f64(),
            "frames_per_s": r.fps(),
            "actor_s": r.report.actors.iter().map(|a| json!({
                "id": a.id, "s": a.step_ns as f64 * 1e-9,
            })).collect::<Vec<_>>(),
            "warnings": r.warnings,
        })).collect::<Vec<_>>(),
        "dso": dso_json,
    }))
}

/// `hislam bench tracking`.
pub fn run(reg: &Registry, args: &TrackingArgs) -> anyhow::Result<()> {
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let scratch = args.scratch.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("hislam-bench-tracking-{}", std::process::id()))
    });
    let inputs: Vec<(String, PathBuf)> = if args.inputs.is_empty() {
        [
            ("tum_fr1_rpy", "TUM fr1/rpy, all frames"),
            ("replica_room0_20", "Replica room0, 20 frames"),
        ]
        .iter()
        .filter_map(|(dir, what)| {
            let p = args.data.join(dir);
            if p.is_dir() {
                Some((dir.to_string(), p))
            } else {
                println!("== {dir}: skipped ({what}: {} not found)", p.display());
                None
            }
        })
        .collect()
    } else {
        args.inputs
            .iter()
            .map(|p| {
                let name = p
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .unwrap_or("input")
                    .to_string();
                (name, p.clone())
            })
            .collect()
    };
    println!(
        "bench tracking: graph {}, {} run(s) per input, threaded executor",
        args.graph.display(),
        args.runs
    );
    let mut results = Vec::new();
    for (name, input) in &inputs {
        if !input.exists() {
            bail!("{}: not found", input.display());
        }
        results.push(bench_input(reg, args, name, input, &scratch)?);
    }
    println!(
        "flow vs OpenCV DIS (end-point error and time per pair, same run): \
         `cargo bench -p hislam-flow --bench flow` (docs/benchmarks-flow.md)"
    );
    if let Some(p) = &args.json {
        let v = json!({ "graph": args.graph.display().to_string(), "runs": args.runs, "inputs": results });
        std::fs::write(p, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("{}: cannot write", p.display()))?;
    }
    if args.scratch.is_none() {
        let _ = std::fs::remove_dir_all(&scratch);
    }
    Ok(())
}
