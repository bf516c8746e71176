//! The `hislam` command line.

mod bench_tracking;
mod fit_map;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use clap::{Parser, Subcommand, ValueEnum};
use hislam_runtime::exec::{self, ExecutorKind, Observer, RunReport};
use hislam_runtime::graph::{self, Graph};
use hislam_runtime::ipc::{HostArgs, IceoryxHost};
use hislam_runtime::record::{self, Compression, RecordOptions, Recorder, RunInfo};
use hislam_runtime::{BuildCtx, Registry, replay};

#[derive(Parser)]
#[command(
    name = "hislam",
    version,
    about = "Monocular dense SLAM (HI-SLAM2) as a dataflow graph of deterministic actors"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum Executor {
    Threaded,
    Deterministic,
}

impl From<Executor> for ExecutorKind {
    fn from(e: Executor) -> ExecutorKind {
        match e {
            Executor::Threaded => ExecutorKind::Threaded,
            Executor::Deterministic => ExecutorKind::Deterministic,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum BenchWhat {
    /// The recorder's overhead on a run of test actors.
    Recorder,
    /// Tracking end to end (ATE, frames/s, per-actor time, repeatability) with DSO side by side.
    Tracking,
}

#[derive(Subcommand)]
enum EvalWhat {
    /// Absolute trajectory error (TUM files: `stamp tx ty tz qx qy qz qw`, camera-to-world),
    /// with timestamp association and Umeyama alignment, as evo computes it.
    Ate {
        /// Ground-truth trajectory (TUM format).
        #[arg(long)]
        gt: PathBuf,
        /// Estimated trajectory (TUM format).
        #[arg(long)]
        est: PathBuf,
        /// Alignment before the error: sim3 (monocular), se3 or none.
        #[arg(long, default_value = "sim3")]
        align: String,
        /// Largest time difference for associating two poses, seconds.
        #[arg(long, default_value_t = hislam_geom::ate::DEFAULT_MAX_DT)]
        max_dt: f64,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum Cmd {
    /// Runs a graph on a dataset directory or a recording (.mcap: the graph's source actors are
    /// replaced by replayers of the recorded source topics).
    Run {
        /// The graph file.
        #[arg(long, default_value = "graph.toml")]
        graph: PathBuf,
        /// Record every message to this MCAP file.
        #[arg(long)]
        record: Option<PathBuf>,
        /// Output directory (summary.json, sink outputs).
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Run seed (default: the graph's `seed`).
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long, value_enum, default_value = "threaded")]
        executor: Executor,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Dataset directory or .mcap recording (optional for graphs whose sources need none).
        input: Option<PathBuf>,
    },
    /// Replays a recording: re-runs its graph from the recorded source messages, or with
    /// --verify checks that every actor reproduces its recorded outputs byte for byte.
    Replay {
        file: PathBuf,
        /// Feed each actor its recorded inputs in recorded order and compare its outputs.
        #[arg(long)]
        verify: bool,
        /// Only this actor.
        #[arg(long)]
        actor: Option<String>,
        /// Output directory for a plain replay.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "deterministic")]
        executor: Executor,
    },
    /// Checks a graph file and prints every problem as FILE:LINE:COL: error: MESSAGE.
    Check { file: PathBuf },
    /// Prints the JSON Schema of graph.toml for the registered actor types.
    Schema,
    /// Evaluation of outputs against ground truth.
    Eval {
        #[command(subcommand)]
        what: EvalWhat,
    },
    /// Hosts actors placed in another process (`process = "..."`); started by `hislam run`.
    #[command(hide = true)]
    ActorHost {
        #[arg(long)]
        process: String,
        #[arg(long)]
        service: String,
        #[arg(long)]
        parent: Option<u32>,
    },
    /// Fits a 3D Gaussian map to posed images (known poses + 3DGS): writes DIR/map.ply and
    /// DIR/metrics.json.
    FitMap(fit_map::FitMapArgs),
    /// Benchmarks.
    Bench {
        #[arg(value_enum)]
        what: BenchWhat,
        /// Messages per run.
        #[arg(long, default_value_t = 20000)]
        count: u64,
        /// Repetitions (the median is reported).
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Payload bytes per message.
        #[arg(long, default_value_t = 4096)]
        bytes: usize,
        /// Options of `bench tracking`.
        #[command(flatten)]
        tracking: bench_tracking::TrackingArgs,
    },
}

fn registry() -> Registry {
    hislam_actors::registry()
}

fn load_graph(path: &Path, reg: &Registry) -> anyhow::Result<Graph> {
    graph::load(path, reg).map_err(|e| {
        eprintln!("{e}");
        anyhow!(
            "{}: {} error{} in the graph",
            path.display(),
            e.0.len(),
            if e.0.len() == 1 { "" } else { "s" }
        )
    })
}

fn is_mcap(p: &Path) -> bool {
    p.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
}

/// Runs a built graph, recording and showing progress; returns the report.
#[allow(clippy::too_many_arguments)]
fn execute(
    graph: &Graph,
    actors: Vec<Box<dyn hislam_runtime::Actor>>,
    seed: u64,
    kind: ExecutorKind,
    record_to: Option<&Path>,
    input: Option<&Path>,
    quiet: bool,
) -> anyhow::Result<RunReport> {
    let recorder = match record_to {
        Some(p) => Some(Recorder::start(
            p,
            graph,
            &RunInfo {
                seed,
                executor: kind.name().into(),
                input: input.map(Path::to_path_buf),
            },
            &RecordOptions::default(),
        )?),
        None => None,
    };
    let obs = recorder
        .as_ref()
        .map(Recorder::observer)
        .unwrap_or_default()
        .with_progress(graph);
    let show = !quiet && std::io::stderr().is_terminal();
    let done = std::sync::atomic::AtomicBool::new(false);
    let report = std::thread::scope(|s| {
        let progress = show.then(|| {
            let obs = obs.clone();
            let done = &done;
            s.spawn(move || {
                let bar = indicatif::ProgressBar::new_spinner();
                bar.set_style(
                    indicatif::ProgressStyle::with_template(
                        "{spinner} {pos} frames {per_sec} {elapsed}",
                    )
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
                );
                while !done.load(std::sync::atomic::Ordering::Relaxed) {
                    bar.set_position(obs.frames());
                    std::thread::sleep(Duration::from_millis(100));
                }
                bar.finish_and_clear();
            })
        });
        let r = match kind {
            ExecutorKind::Deterministic => exec::run_deterministic(graph, actors, seed, &obs),
            ExecutorKind::Threaded => exec::run_threaded(graph, actors, seed, &obs),
        };
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(p) = progress {
            let _ = p.join();
        }
        r
    });
    drop(obs);
    if let Some(rec) = recorder {
        rec.finish(report.failure.as_ref().map(|f| f.to_string()))?;
    }
    Ok(report)
}

fn write_summary(out: &Path, graph: &Graph, r: &RunReport) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let p = out.join("summary.json");
    let text = serde_json::to_string_pretty(&hislam_runtime::summary::summary(graph, r))?;
    std::fs::write(&p, text + "\n").with_context(|| format!("{}: cannot write", p.display()))?;
    Ok(())
}

fn finish_run(r: &RunReport, quiet: bool) -> anyhow::Result<()> {
    if let Some(f) = &r.failure {
        bail!("run stopped: {f}");
    }
    if !quiet {
        eprintln!(
            "{} frames in {:.3} s ({:.1} frames/s)",
            r.frames,
            r.wall.as_secs_f64(),
            r.frames as f64 / r.wall.as_secs_f64().max(1e-9)
        );
    }
    Ok(())
}

fn main() {
    exec::install_panic_hook();
    if let Err(e) = real_main() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn real_main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let reg = registry();
    match cli.cmd {
        Cmd::FitMap(args) => {
            fit_map::run(&args)?;
        }
        Cmd::Check { file } => {
            load_graph(&file, &reg)?;
            println!("{}: ok", file.display());
        }
        Cmd::Schema => {
            println!(
                "{}",
                serde_json::to_string_pretty(&hislam_runtime::schema::graph_schema(&reg))?
            );
        }
        Cmd::Run {
            graph,
            record,
            out,
            seed,
            executor,
            quiet,
            input,
        } => {
            let g = load_graph(&graph, &reg)?;
            let seed = seed.unwrap_or(g.seed);
            let build = BuildCtx {
                graph_dir: g.dir.clone(),
                input: input.clone(),
                out_dir: Some(out.clone()),
            };
            let recording = match &input {
                Some(i) if is_mcap(i) => Some(record::read(i)?),
                _ => None,
            };
            let host = remote_host()?;
            let mut actors = exec::instantiate(&g, seed, &build, Some(&host))?;
            if let Some(rec) = &recording {
                if let Some(t) = &rec.truncated
                    && !quiet
                {
                    eprintln!(
                        "note: {}: incomplete recording ({t}); replaying its complete part",
                        input.as_deref().unwrap_or(Path::new("")).display()
                    );
                }
                replay::swap_sources(&g, &mut actors, rec)?;
            }
            let r = execute(
                &g,
                actors,
                seed,
                executor.into(),
                record.as_deref(),
                input.as_deref(),
                quiet,
            )?;
            write_summary(&out, &g, &r)?;
            finish_run(&r, quiet)?;
        }
        Cmd::Replay {
            file,
            verify,
            actor,
            out,
            executor,
        } => {
            let rec = record::read(&file)?;
            let g = replay::graph_of(&rec, &file, &reg)?;
            let seed = rec.seed().unwrap_or(g.seed);
            let build = BuildCtx {
                graph_dir: g.dir.clone(),
                input: rec.run.get("input").map(PathBuf::from),
                out_dir: Some(out.clone()),
            };
            if let Some(t) = &rec.truncated {
                println!(
                    "{}: incomplete recording ({t}); read {} messages",
                    file.display(),
                    rec.messages
                );
            }
            if verify {
                let t0 = Instant::now();
                let rep = replay::verify(&g, &rec, &build, actor.as_deref())?;
                for s in &rep.skipped {
                    println!("skipped {s}");
                }
                match &rep.divergence {
                    Some(d) => bail!("divergence: {d}"),
                    None => println!(
                        "0 divergences ({} messages, {} actors) in {:.3} s",
                        rep.messages,
                        rep.actors,
                        t0.elapsed().as_secs_f64()
                    ),
                }
            } else {
                let host = remote_host()?;
                let mut actors = exec::instantiate(&g, seed, &build, Some(&host))?;
                replay::swap_sources(&g, &mut actors, &rec)?;
                if let Some(a) = &actor
                    && g.actor_index(a).is_none()
                {
                    bail!("no actor `{a}` in the recorded graph");
                }
                let r = execute(&g, actors, seed, executor.into(), None, None, true)?;
                write_summary(&out, &g, &r)?;
                finish_run(&r, false)?;
            }
        }
        Cmd::Eval {
            what:
                EvalWhat::Ate {
                    gt,
                    est,
                    align,
                    max_dt,
                    json,
                },
        } => eval_ate(&gt, &est, &align, max_dt, json)?,
        Cmd::ActorHost {
            process,
            service,
            parent,
        } => hislam_runtime::ipc::host_main(
            HostArgs {
                process,
                service,
                parent,
            },
            &reg,
        )?,
        Cmd::Bench {
            what: BenchWhat::Recorder,
            count,
            reps,
            bytes,
            ..
        } => bench_recorder(&reg, count, reps, bytes)?,
        Cmd::Bench {
            what: BenchWhat::Tracking,
            tracking,
            ..
        } => bench_tracking::run(&reg, &tracking)?,
    }
    Ok(())
}

/// The host of actors placed in other processes: this binary, run as `hislam actor-host`.
fn remote_host() -> anyhow::Result<IceoryxHost> {
    let exe = std::env::current_exe().context("cannot find the hislam executable")?;
    Ok(IceoryxHost::new(exe))
}

fn eval_ate(gt: &Path, est: &Path, align: &str, max_dt: f64, json: bool) -> anyhow::Result<()> {
    let read = |p: &Path| {
        std::fs::read_to_string(p).with_context(|| format!("{}: cannot read", p.display()))
    };
    let align: hislam_geom::ate::Align = align.parse().map_err(|e| anyhow!("--align: {e}"))?;
    let report = hislam_geom::evaluate_tum(
        &gt.display().to_string(),
        &read(gt)?,
        &est.display().to_string(),
        &read(est)?,
        align,
        max_dt,
    )?;
    if json {
        let v = serde_json::json!({
            "rmse": report.rmse,
            "mean": report.mean,
            "median": report.median,
            "max": report.max,
            "min": report.min,
            "std": report.std,
            "pairs": report.pairs,
            "scale": report.transform.s,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("{report}");
    }
    Ok(())
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Recorder overhead: the same graph (a counter source, two scaling stages, a fan-in) run with
/// and without recording, alternating, `reps` times each, in this process; prints medians.
fn bench_recorder(reg: &Registry, count: u64, reps: usize, bytes: usize) -> anyhow::Result<()> {
    let text = format!(
        "version = 1\n\
         [[actor]]\nid = \"src\"\ntype = \"test.counter\"\nparams = {{ count = {count} }}\n\
         [[actor]]\nid = \"pad\"\ntype = \"test.pad\"\nparams = {{ bytes = {bytes} }}\n\
         [[actor]]\nid = \"scale\"\ntype = \"test.scale\"\nparams = {{ factor = 2.0 }}\n\
         [[actor]]\nid = \"sum\"\ntype = \"test.sum\"\n\
         [[edge]]\nfrom = \"src.out\"\nto = \"pad.in\"\n\
         [[edge]]\nfrom = \"src.out\"\nto = \"scale.in\"\n\
         [[edge]]\nfrom = \"scale.out\"\nto = \"sum.a\"\n"
    );
    let g = graph::load_str("<bench>", Path::new("."), &text, reg)
        .map_err(|e| anyhow!("bench graph: {e}"))?;
    let dir = std::env::temp_dir().join(format!("hislam-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let build = BuildCtx::default();
    println!(
        "recorder overhead: {count} frames, {bytes}-byte payloads, {reps} reps, threaded executor"
    );
    for (name, comp) in [("lz4", Compression::Lz4), ("zstd", Compression::Zstd)] {
        let mut base = Vec::new();
        let mut rec = Vec::new();
        let mut size = 0u64;
        for _ in 0..reps {
            let actors = exec::instantiate(&g, 0, &build, None)?;
            let r = exec::run_threaded(&g, actors, 0, &Observer::default());
            base.push(r.wall.as_secs_f64());
            let path = dir.join("bench.mcap");
            let t0 = Instant::now();
            let recorder = Recorder::start(
                &path,
                &g,
                &RunInfo {
                    seed: 0,
                    executor: "threaded".into(),
                    input: None,
                },
                &RecordOptions {
                    compression: comp,
                    ..RecordOptions::default()
                },
            )?;
            let obs = recorder.observer();
            let actors = exec::instantiate(&g, 0, &build, None)?;
            let r = exec::run_threaded(&g, actors, 0, &obs);
            drop(obs);
            recorder.finish(r.failure.map(|f| f.to_string()))?;
            rec.push(t0.elapsed().as_secs_f64());
            size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        }
        let b = median(&mut base);
        let r = median(&mut rec);
        println!(
            "  {name:4}: baseline (no recorder) {:.1} ms, recorded {:.1} ms, overhead {:+.1} % ({:.1} MB file)",
            b * 1e3,
            r * 1e3,
            (r / b - 1.0) * 100.0,
            size as f64 / 1e6
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
