//! The `hislam` command line.

mod bench_priors;
mod bench_splat;
mod bench_tracking;
mod bench_variants;
mod fit_map;

/// Test helper: the actor registry, the repository root and the text of a shipped graph
/// (`rel`, relative to the root).
#[cfg(test)]
pub(crate) fn shipped_graph(
    rel: &str,
) -> (hislam_runtime::Registry, &'static std::path::Path, String) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(dir.join(rel)).unwrap();
    (hislam_actors::registry(), dir, text)
}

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

/// What a run of the default graph writes in its output directory (`hislam run --out DIR`).
const OUTPUTS: &str = "\
Files a run of the default graph writes in --out DIR (poses and points in one world frame: \
camera-to-world, OpenCV camera axes x right / y down / z forward, the run's SLAM units):
  trajectory.tum     camera-to-world pose of every input frame: stamp tx ty tz qx qy qz qw
  groundtruth.tum    the dataset's ground truth at the same frames (when it has one)
  summary.json       frames, warnings of every actor, time per actor and per edge
  map.ply            the Gaussian map, INRIA 3DGS layout (opens in 3DGS viewers)
  points.ply         the keyframes' coloured points (x y z red green blue), kept where a
                     neighbouring keyframe sees the same depth within 5 %
  mesh.ply           coloured triangle mesh: TSDF fusion of the renders (spec 12.2)
  mesh.json          the mesh's voxel, truncation, weight and depth limit, their units (metres
                     when ground truth fixes the scale, SLAM units otherwise), counts
  renders/           every 5th frame, every keyframe and the last rendered from the map at the
                     trajectory's poses: NNNNNN.png (RGB), NNNNNN_depth.png (16-bit z-depth x
                     depth_scale), renders.json (depth scale, intrinsics, pose and PSNR/SSIM
                     per frame; PSNR over every pixel and, as the reference, over pixels > 0)
  map_metrics.json   PSNR (both), SSIM, keyframes, Gaussians, depth L1 in metres, the map's
                     wall times
graphs/tracking.toml (tracking only) writes trajectory.tum, groundtruth.tum, points.ply and
summary.json. docs/map.md and docs/exports.md describe each file.";

#[derive(Parser)]
#[command(
    name = "hislam",
    version,
    about = "Monocular dense SLAM (HI-SLAM2) as a dataflow graph of deterministic actors",
    after_help = OUTPUTS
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

#[derive(Subcommand)]
enum BenchWhat {
    /// The recorder's overhead: the real graph (with and without `--record`, interleaved), then
    /// a graph of do-nothing test actors.
    Recorder(BenchArgs),
    /// Tracking end to end (ATE, frames/s, per-actor time, repeatability) with DSO side by side.
    Tracking(bench_tracking::TrackingArgs),
    /// Depth priors and their alignment side by side (no prior, sensor depth, distorted depth
    /// aligned by one scale / scale + shift / JDSA's 2x2 grid): ATE and keyframe depth Abs Rel.
    Priors(bench_priors::PriorsArgs),
    /// The CPU splatting kernels (forward + backward) on a fitted map's training views, against
    /// the synthetic benchmark scene of the same size, 1 thread and every core.
    Splat(bench_splat::SplatArgs),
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
    #[command(after_help = OUTPUTS)]
    Run {
        /// The graph file.
        #[arg(long, default_value = "graph.toml")]
        graph: PathBuf,
        /// Record every message to this MCAP file.
        #[arg(long)]
        record: Option<PathBuf>,
        /// Foxglove mirror channels in the recording (docs/viewing.md): off, compressed
        /// (CompressedImage of every encoded frame, FrameTransform world -> camera of every
        /// estimated pose, PointCloud of every keyframe estimate) or all (also RawImage of every
        /// decoded frame: large).
        #[arg(long, default_value = "compressed")]
        foxglove: String,
        /// Log the run to rerun into this .rrd file (build with `--features rerun`): camera poses
        /// and images, keyframe point clouds, trajectory, map, scalars (docs/viewing.md).
        #[arg(long)]
        rrd: Option<PathBuf>,
        /// Stream the run to a running rerun viewer (build with `--features rerun`); without one
        /// listening, the run goes on without streaming and says so.
        #[arg(long)]
        viewer: bool,
        /// The viewer's gRPC proxy URL, for --viewer.
        #[arg(long, default_value = "rerun+http://127.0.0.1:9876/proxy")]
        viewer_url: String,
        /// Chunk compression of the recording: none (default), lz4 or zstd-N (level N). The
        /// recorder thread's CPU time on the default graph is about 3 % (none), 10 % (lz4) and
        /// 30 % (zstd-1) of the run's wall time on 2 cores, for files of 102 %, 80 % and 72 % of
        /// the message bytes (docs/benchmarks.md, "Recorder").
        #[arg(long, default_value = "none")]
        compression: String,
        /// With --record: also record every actor's state every N of its steps (sources: polls),
        /// so that `replay --verify --from-frame F` can start mid-recording. 0 = never.
        #[arg(long, default_value_t = 0)]
        snapshot_every: u64,
        /// Output directory (its files: below). Without ./graph.toml the built-in default graph
        /// runs.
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
        /// With --verify: continue each actor from its last snapshot at or before this source
        /// frame (a run recorded with --snapshot-every N) instead of from the start.
        #[arg(long)]
        from_frame: Option<u64>,
        /// Output directory for a plain replay: the files a run of the recorded graph writes
        /// (`hislam run --help`).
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
    #[command(subcommand)]
    Bench(BenchWhat),
}

/// Options of `hislam bench recorder`.
#[derive(clap::Args)]
struct BenchArgs {
    /// The graph run with and without recording.
    #[arg(long, default_value = "graph.toml")]
    graph: PathBuf,
    /// Its INPUT: a recording (sources replayed) or a dataset directory
    /// (e.g. ../shared/data/tum_fr1_rpy).
    #[arg(long, default_value = "recordings/tum_fr1_rpy_150.mcap")]
    input: PathBuf,
    /// Runs of each kind on the real graph (baseline and each recorder setting, interleaved).
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Recorder settings to compare, comma-separated `COMPRESSION[-LEVEL]`: none, lz4, zstd,
    /// zstd-1, zstd-3, ...
    #[arg(long, default_value = "none,zstd-1")]
    compression: String,
    /// Chunk size in MiB (a chunk is also finished every 256 messages).
    #[arg(long, default_value_t = 4.0)]
    chunk_mib: f64,
    /// Foxglove image mirror channels: off, compressed, all.
    #[arg(long, default_value = "compressed")]
    foxglove: String,
    /// Only the synthetic graph.
    #[arg(long)]
    synthetic_only: bool,
    /// Synthetic graph: messages per run.
    #[arg(long, default_value_t = 20000)]
    count: u64,
    /// Synthetic graph: repetitions (the median is reported).
    #[arg(long, default_value_t = 5)]
    synthetic_reps: usize,
    /// Synthetic graph: payload bytes per message.
    #[arg(long, default_value_t = 4096)]
    bytes: usize,
}

fn registry() -> Registry {
    hislam_actors::registry()
}

/// The graphs of the repository built into the binary, for an installed `hislam` run outside
/// a checkout: used when the path given is one of these and no such file exists.
const BUILT_IN: &[(&str, &str)] = &[
    ("graph.toml", include_str!("../graph.toml")),
    (
        "graphs/tracking.toml",
        include_str!("../graphs/tracking.toml"),
    ),
];

fn load_graph(path: &Path, reg: &Registry) -> anyhow::Result<Graph> {
    let built_in = BUILT_IN
        .iter()
        .find(|(p, _)| Path::new(p) == path && !path.exists());
    let loaded = match built_in {
        Some((p, text)) => graph::load_str(&format!("{p} (built in)"), Path::new("."), text, reg),
        None => graph::load(path, reg),
    };
    loaded.map_err(|e| {
        eprintln!("{e}");
        anyhow!(
            "{}: {} error{} in the graph",
            path.display(),
            e.0.len(),
            if e.0.len() == 1 { "" } else { "s" }
        )
    })
}

/// With `--rrd` or a reachable `--viewer`: the graph plus a `sink.rerun` actor (id `rerun`)
/// fed, for each of its inputs, by the last output of that message type and the input's name
/// (consumed or not: `map.map_progress` is read by nothing else), else by the last output of
/// that type that the graph consumes. In the default graph: `pre.frames`, `filler.poses`,
/// `map.keyframes`, `source.gt`, `map.map`, `map.map_progress`, `ba.replies`; with loop closure
/// also `loopdet.candidates` and `pgba.replies`. A viewer URL where nothing listens is dropped
/// with a note.
fn with_rerun_sink(
    g: Graph,
    reg: &Registry,
    rrd: Option<PathBuf>,
    viewer: Option<String>,
    quiet: bool,
) -> anyhow::Result<Graph> {
    if rrd.is_none() && viewer.is_none() {
        return Ok(g);
    }
    let Some(factory) = reg.get("sink.rerun") else {
        bail!(
            "--rrd and --viewer need a hislam built with the rerun feature \
             (cargo build --release --features rerun)"
        );
    };
    let viewer = viewer.filter(|url| match viewer_reachable(url) {
        Ok(()) => true,
        Err(e) => {
            eprintln!(
                "note: no rerun viewer at {url} ({e}); the run goes on without streaming \
                 (start a viewer with `rerun`, from `pip install rerun-sdk==0.36.3`)"
            );
            false
        }
    });
    if rrd.is_none() && viewer.is_none() {
        return Ok(g);
    }
    let id = (0..)
        .map(|k| {
            if k == 0 {
                "rerun".to_string()
            } else {
                format!("rerun{k}")
            }
        })
        .find(|id| g.actor_index(id).is_none())
        .unwrap_or_default();
    let mut params = Vec::new();
    if let Some(p) = rrd {
        let p = std::path::absolute(&p).with_context(|| format!("--rrd {}", p.display()))?;
        params.push(format!(
            "rrd = {}",
            toml::Value::from(p.display().to_string())
        ));
    }
    if let Some(u) = viewer {
        params.push(format!("viewer = {}", toml::Value::from(u)));
    }
    let mut text = g.text.clone();
    text.push_str(&format!(
        "\n# Added by `hislam run --rrd/--viewer`.\n[[actor]]\nid = \"{id}\"\ntype = \"sink.rerun\"\nparams = {{ {} }}\n",
        params.join(", ")
    ));
    let outputs: Vec<(usize, usize)> = g
        .actors
        .iter()
        .enumerate()
        .flat_map(|(ai, a)| (0..a.factory.outputs.len()).map(move |pi| (ai, pi)))
        .collect();
    for input in factory.inputs {
        let port = |&(ai, pi): &(usize, usize)| &g.actors[ai].factory.outputs[pi];
        let named = outputs
            .iter()
            .rfind(|o| port(o).msg == input.msg && port(o).name == input.name);
        let from = named
            .or_else(|| {
                outputs
                    .iter()
                    .rfind(|&&o| port(&o).msg == input.msg && g.edges.iter().any(|e| e.from == o))
            })
            .copied();
        if let Some((ai, pi)) = from {
            text.push_str(&format!(
                "[[edge]]\nfrom = \"{}\"\nto = \"{id}.{}\"\nqueue = 1024\n",
                g.topic(ai, pi),
                input.name
            ));
            if !quiet {
                eprintln!("rerun: {} <- {}", input.name, g.topic(ai, pi));
            }
        }
    }
    graph::load_str(&g.file, &g.dir, &text, reg).map_err(|e| {
        eprintln!("{e}");
        anyhow!("{}: the graph with the rerun sink does not check", g.file)
    })
}

/// Whether something listens at the host and port of a `rerun+http://HOST:PORT/...` URL.
fn viewer_reachable(url: &str) -> anyhow::Result<()> {
    use std::net::ToSocketAddrs;
    let rest = url.split_once("://").map(|(_, r)| r).unwrap_or(url);
    let host_port = rest.split('/').next().unwrap_or(rest);
    let addr = host_port
        .to_socket_addrs()
        .with_context(|| format!("cannot resolve `{host_port}`"))?
        .next()
        .ok_or_else(|| anyhow!("no address for `{host_port}`"))?;
    std::net::TcpStream::connect_timeout(&addr, std::time::Duration::from_millis(500))?;
    Ok(())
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
    record_to: Option<(&Path, &RecordOptions)>,
    input: Option<&Path>,
    quiet: bool,
) -> anyhow::Result<RunReport> {
    let recorder = match record_to {
        Some((p, opts)) => Some(Recorder::start(
            p,
            graph,
            &RunInfo {
                seed,
                executor: kind.name().into(),
                input: input.map(Path::to_path_buf),
            },
            opts,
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
    for f in obs.snapshot_failures() {
        eprintln!("warning: no snapshots of actor {f}");
    }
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
    add_map_timing(out, r)
}

/// Adds the map's wall times to `OUT/map_metrics.json` (written by `sink.renders`) when the run
/// has a `map.update` actor: time inside it before the end of the input (the online part) and
/// from then on (the last keyframes' mapping and the refinement). Timing lives here, not in the
/// sink: actors never read clocks.
fn add_map_timing(out: &Path, r: &RunReport) -> anyhow::Result<()> {
    let p = out.join("map_metrics.json");
    let Some(a) = r.actors.iter().find(|a| a.type_name == "map.update") else {
        return Ok(());
    };
    let Ok(text) = std::fs::read_to_string(&p) else {
        return Ok(());
    };
    let mut v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))?;
    if let Some(o) = v.as_object_mut() {
        let s = |ns: u64| ns as f64 * 1e-9;
        o.insert(
            "online_s".into(),
            s(a.step_ns - a.end_ns.min(a.step_ns)).into(),
        );
        o.insert("end_of_stream_s".into(), s(a.end_ns).into());
        o.insert("run_wall_s".into(), r.wall.as_secs_f64().into());
    }
    let text = serde_json::to_string_pretty(&v)?;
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
            rrd,
            viewer,
            viewer_url,
            foxglove,
            compression,
            snapshot_every,
            out,
            seed,
            executor,
            quiet,
            input,
        } => {
            if snapshot_every > 0 && record.is_none() {
                bail!(
                    "--snapshot-every needs --record FILE (snapshots are written to the recording)"
                );
            }
            let g = load_graph(&graph, &reg)?;
            let g = with_rerun_sink(g, &reg, rrd, viewer.then_some(viewer_url), quiet)?;
            let seed = seed.unwrap_or(g.seed);
            let rec_opts = record_setting(
                &compression,
                &RecordOptions {
                    foxglove: foxglove.parse().map_err(|e| anyhow!("--foxglove: {e}"))?,
                    view: Some(hislam_actors::view::KeyframeClouds::boxed),
                    snapshot_every,
                    ..RecordOptions::default()
                },
            )?;
            let build = BuildCtx {
                graph_dir: g.dir.clone(),
                input: input.clone(),
                out_dir: Some(out.clone()),
                replay: false,
            };
            let recording = match &input {
                Some(i) if is_mcap(i) => Some(replay::read_sources(i, &g)?),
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
                record.as_deref().map(|p| (p, &rec_opts)),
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
            from_frame,
            out,
            executor,
        } => {
            if from_frame.is_some() && !verify {
                bail!(
                    "--from-frame needs --verify (a plain replay re-runs the graph from its sources)"
                );
            }
            // Only what is needed is decoded: a plain replay needs the sources' topics, one
            // actor's verification its inputs, outputs and snapshots.
            let head = record::read_head(&file)?;
            let g = replay::graph_of(&head, &file, &reg)?;
            let mut wanted: Option<Vec<String>> = None;
            if !verify {
                wanted = Some(replay::source_topics(&g));
            } else if let Some(ai) = actor.as_deref().and_then(|a| g.actor_index(a)) {
                let mut t: Vec<String> = (0..g.actors[ai].factory.outputs.len())
                    .map(|p| g.topic(ai, p))
                    .collect();
                t.extend(
                    g.edges
                        .iter()
                        .filter(|e| e.to.0 == ai)
                        .map(|e| g.topic(e.from.0, e.from.1)),
                );
                t.push(format!("{}{}", record::SNAPSHOTS_PREFIX, g.actors[ai].id));
                wanted = Some(t);
            }
            // Snapshots are large: keep only the one each actor continues from.
            let snaps = match from_frame {
                Some(f) => record::SnapshotFilter::LastAtOrBefore(f),
                None => record::SnapshotFilter::None,
            };
            // Replay and verification need the decoded messages, not their bytes as well.
            let drop = record::Bytes::Drop;
            let rec = match &wanted {
                Some(t) => record::read_messages(
                    &file,
                    &|topic| t.iter().any(|x| x == topic),
                    snaps,
                    drop,
                )?,
                None => record::read_messages(&file, &|_| true, snaps, drop)?,
            };
            let seed = rec.seed().unwrap_or(g.seed);
            // Relative paths in params resolve against the recorded graph file's directory.
            let graph_dir = rec
                .run
                .get("graph_file")
                .and_then(|f| Path::new(f).parent())
                .map(Path::to_path_buf)
                .unwrap_or_else(|| g.dir.clone());
            let build = BuildCtx {
                graph_dir,
                input: rec.run.get("input").map(PathBuf::from),
                out_dir: Some(out.clone()),
                replay: true,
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
                // Actors of another program (`host = "..."`) are started again in it.
                let host = match g.actors.iter().any(|a| a.host.is_some()) {
                    true => Some(remote_host()?),
                    false => None,
                };
                let rep = replay::verify_with(
                    &g,
                    &rec,
                    &build,
                    actor.as_deref(),
                    from_frame,
                    host.as_ref().map(|h| h as &dyn hislam_runtime::RemoteHost),
                )?;
                for s in &rep.skipped {
                    println!("skipped {s}");
                }
                for s in &rep.resumed {
                    println!("from {s}");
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
        Cmd::Bench(BenchWhat::Recorder(args)) => {
            if !args.synthetic_only {
                bench_recorder_real(&reg, &args)?;
            }
            bench_recorder(&reg, args.count, args.synthetic_reps, args.bytes)?;
        }
        Cmd::Bench(BenchWhat::Tracking(tracking)) => bench_tracking::run(&reg, &tracking)?,
        Cmd::Bench(BenchWhat::Priors(priors)) => bench_priors::run(&reg, &priors)?,
        Cmd::Bench(BenchWhat::Splat(splat)) => bench_splat::run(&splat)?,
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
        print_stdout(&serde_json::to_string_pretty(&v)?)
    } else {
        print_stdout(&report.to_string())
    }
}

/// Writes `text` and a newline to stdout; a reader that closed the pipe early (`| head`) is not
/// an error (`println!` would panic).
fn print_stdout(text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

/// Parses `zstd-3`, `lz4`, `none` into recorder options.
fn record_setting(s: &str, base: &RecordOptions) -> anyhow::Result<RecordOptions> {
    let (c, level) = match s.split_once('-') {
        Some((c, l)) => (
            c,
            l.parse::<u32>()
                .map_err(|_| anyhow!("--compression: bad level in `{s}`"))?,
        ),
        None => (s, base.level),
    };
    Ok(RecordOptions {
        compression: c.parse().map_err(|e| anyhow!("--compression: {e}"))?,
        level,
        ..base.clone()
    })
}

/// Recorder overhead on a real graph: the same binary runs `graph` on `input` without a
/// recorder and with each recorder setting, interleaved (baseline, setting 1, setting 2, ...,
/// baseline, ...), `reps` times; prints median walls, overhead, bytes written and the recorder
/// thread's busy time. The recorded wall includes creating and finishing the file.
fn bench_recorder_real(reg: &Registry, args: &BenchArgs) -> anyhow::Result<()> {
    let g = load_graph(&args.graph, reg)?;
    let base_opts = RecordOptions {
        flush_bytes: (args.chunk_mib * (1 << 20) as f64) as usize,
        foxglove: args
            .foxglove
            .parse()
            .map_err(|e| anyhow!("--foxglove: {e}"))?,
        view: Some(hislam_actors::view::KeyframeClouds::boxed),
        ..RecordOptions::default()
    };
    let settings: Vec<(String, RecordOptions)> = args
        .compression
        .split(',')
        .map(|s| Ok((s.to_string(), record_setting(s.trim(), &base_opts)?)))
        .collect::<anyhow::Result<_>>()?;
    let recording = if is_mcap(&args.input) {
        Some(replay::read_sources(&args.input, &g)?)
    } else {
        None
    };
    let dir = std::env::temp_dir().join(format!("hislam-bench-real-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let build = BuildCtx {
        graph_dir: g.dir.clone(),
        input: Some(args.input.clone()),
        out_dir: Some(dir.join("out")),
        replay: false,
    };
    let host = remote_host()?;
    println!(
        "recorder overhead, real graph {} on {}, threaded executor, {} interleaved runs per setting, chunks {} MiB, foxglove {}; load average at start {}",
        args.graph.display(),
        args.input.display(),
        args.reps,
        args.chunk_mib,
        args.foxglove,
        load_average()
    );
    let run_once = |rec: Option<&RecordOptions>| -> anyhow::Result<(f64, u64, Option<record::RecordStats>, u64)> {
        let seed = g.seed;
        let mut actors = exec::instantiate(&g, seed, &build, Some(&host))?;
        if let Some(r) = &recording {
            replay::swap_sources(&g, &mut actors, r)?;
        }
        let path = dir.join("bench.mcap");
        let t0 = Instant::now();
        let (report, stats) = match rec {
            None => (exec::run_threaded(&g, actors, seed, &Observer::default()), None),
            Some(o) => {
                let recorder = Recorder::start(
                    &path,
                    &g,
                    &RunInfo {
                        seed,
                        executor: "threaded".into(),
                        input: Some(args.input.clone()),
                    },
                    o,
                )?;
                let obs = recorder.observer();
                let r = exec::run_threaded(&g, actors, seed, &obs);
                drop(obs);
                let st = recorder.finish(r.failure.as_ref().map(|f| f.to_string()))?;
                (r, Some(st))
            }
        };
        let wall = t0.elapsed().as_secs_f64();
        if let Some(f) = &report.failure {
            bail!("bench run failed: {f}");
        }
        let size = if rec.is_some() {
            std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0)
        } else {
            0
        };
        Ok((wall, report.frames, stats, size))
    };
    let mut base = Vec::new();
    let mut walls: Vec<Vec<f64>> = vec![Vec::new(); settings.len()];
    let mut last: Vec<(record::RecordStats, u64)> = vec![Default::default(); settings.len()];
    let mut busy: Vec<Vec<f64>> = vec![Vec::new(); settings.len()];
    let mut frames = 0;
    for _ in 0..args.reps {
        let (w, f, _, _) = run_once(None)?;
        base.push(w);
        frames = f;
        for (k, (_, o)) in settings.iter().enumerate() {
            let (w, _, st, size) = run_once(Some(o))?;
            walls[k].push(w);
            let st = st.unwrap_or_default();
            busy[k].push(st.busy.as_secs_f64());
            last[k] = (st, size);
        }
    }
    let fmt_runs = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.2}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let b = median(&mut base.clone());
    println!(
        "  baseline (no recorder): median {b:.2} s over {frames} frames (runs {} s)",
        fmt_runs(&base)
    );
    for (k, (name, _)) in settings.iter().enumerate() {
        let r = median(&mut walls[k].clone());
        let bz = median(&mut busy[k]);
        let (st, size) = &last[k];
        println!(
            "  {name:7}: median {r:.2} s (runs {} s), overhead {:+.1} %, {:.1} MB written ({:.1} MB of messages, {} records, {} Foxglove mirrors), {:.1} MB/s over the run, recorder thread busy {bz:.2} s ({:.1} % of the baseline wall)",
            fmt_runs(&walls[k]),
            (r / b - 1.0) * 100.0,
            *size as f64 / 1e6,
            st.bytes as f64 / 1e6,
            st.messages,
            st.mirrors,
            *size as f64 / 1e6 / r,
            bz / b * 100.0
        );
    }
    println!("  load average at end {}", load_average());
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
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
        "recorder overhead, synthetic graph (do-nothing actors): {count} frames, {bytes}-byte \
         payloads, {reps} reps, threaded executor"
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
