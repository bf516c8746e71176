//! `hislam bench tracking`: the tracking graph end to end on the shared datasets (TUM fr1/rpy in
//! full, the 20 Replica frames) or on given inputs, repeated `--runs` times, with the Sim3 ATE of
//! `hislam_geom` (the evaluator of `hislam eval ate`), the input rate over the whole run (wall
//! time), the time inside each actor, frames posed / lost, and whether the trajectories of the
//! repeated runs are bit-identical. The weights-free baseline DSO (`shared/tools/dso/dso.sh`) runs
//! the same number of times in the same invocation, evaluated by the same ATE code.
//!
//! `--all` benches every dataset folder of `--data`, the `--input` ones and the made variants of
//! fr1/rpy (`bench_variants`), gives DSO a TUM-style copy of the folders `dso.sh` cannot read
//! (KITTI, Replica), and ends with one markdown table (also in `--json`); `--only` picks rows.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, anyhow, bail};
use hislam_actors::source::Layout;
use hislam_geom::{Align, AteReport, ate::DEFAULT_MAX_DT};
use hislam_runtime::exec::{self, ExecutorKind, RunReport};
use hislam_runtime::graph::{self, Graph};
use hislam_runtime::{BuildCtx, Registry, replay};
use serde_json::{Value, json};

use crate::bench_variants::{self, Variant};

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
    /// The graph file (default: the tracking graph, the default graph without the map).
    #[arg(long, default_value = "graphs/tracking.toml")]
    pub graph: PathBuf,
    /// Also write the results as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Scratch folder for the runs' outputs (default: a folder under the system temp dir).
    #[arg(long)]
    pub scratch: Option<PathBuf>,
    /// Every dataset folder in --data (and each --input), plus the made variants of TUM fr1/rpy
    /// (10 Hz, grey, dark, exposure; docs/datasets.md), and one table at the end.
    #[arg(long)]
    pub all: bool,
    /// Only these sequences (comma-separated names as the table shows them, e.g.
    /// `kitti_snippet_1,tum_fr1_rpy_grey`).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Cache of the made inputs (fr1/rpy variants, TUM-style copies for DSO), reused by later
    /// runs (default: hislam-bench-made under the system temp dir).
    #[arg(long)]
    pub variants_dir: Option<PathBuf>,
    /// Only make the inputs (variants, TUM-style copies for DSO), print where they are and stop.
    #[arg(long)]
    pub prepare_only: bool,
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
    /// Keyframes the frontend kept (active at the end of the run), from the `sink.keyframes` the
    /// bench adds to the graph; None when the graph has no `tracking.frontend` to attach it to.
    pub keyframes: Option<usize>,
    /// The final keyframes' depth accuracy against sensor depth (median-scaled, spec §12.5),
    /// when the graph's preprocessing gets depth: (Abs Rel, Abs Diff m, δ<1.25, scale, Abs Rel
    /// with each keyframe median-scaled on its own, the median of those relative errors).
    pub depth: Option<[f64; 6]>,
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

/// Id and output file of the `sink.keyframes` the bench adds to the graph.
const KF_SINK: &str = "bench_keyframes";
const KF_FILE: &str = "bench-keyframes.txt";

/// The graph with a `sink.keyframes` on the frontend's `keyframes` output (the frontend
/// re-emits changed estimates and withdraws removed keyframes; the sink keeps the final set),
/// or the graph unchanged (false) when it has no `tracking.frontend` or the addition is refused.
/// The sink only consumes: no other actor's inputs change.
fn with_keyframe_sink(g: Graph, reg: &Registry) -> (Graph, bool) {
    let Some(fe) = g.actors.iter().find(|a| {
        a.type_name == "tracking.frontend"
            && a.factory.outputs.iter().any(|p| p.name == "keyframes")
    }) else {
        return (g, false);
    };
    let mut text = format!(
        "{}\n\n# Added by `hislam bench tracking`: the keyframes the frontend kept.\n\
         [[actor]]\nid = \"{KF_SINK}\"\ntype = \"sink.keyframes\"\nparams = {{ path = \"{KF_FILE}\" }}\n\n\
         [[edge]]\nfrom = \"{}.keyframes\"\nto = \"{KF_SINK}.keyframes\"\nqueue = 1024\n",
        g.text, fe.id
    );
    // Sensor depth for the keyframes' depth accuracy, where preprocessing gets some.
    let pre_with_depth = g.actors.iter().enumerate().find(|(i, a)| {
        a.type_name == "preprocess"
            && g.edges.iter().any(|e| {
                e.to.0 == *i
                    && a.factory
                        .inputs
                        .get(e.to.1)
                        .is_some_and(|p| p.name == "depth")
            })
    });
    if let Some((_, pre)) = pre_with_depth {
        text.push_str(&format!(
            "\n[[edge]]\nfrom = \"{}.depth\"\nto = \"{KF_SINK}.depth\"\nqueue = 1024\n",
            pre.id
        ));
    }
    match graph::load_str(&g.file, &g.dir, &text, reg) {
        Ok(g2) => (g2, true),
        Err(_) => (g, false),
    }
}

/// The `# depth ...` header line of a `sink.keyframes` file: (Abs Rel, Abs Diff, δ<1.25, scale,
/// per-keyframe-scaled Abs Rel, the median of the per-keyframe-scaled relative errors).
pub(crate) fn keyframe_depth(path: &Path) -> Option<[f64; 6]> {
    let text = std::fs::read_to_string(path).ok()?;
    let line = text.lines().find(|l| l.starts_with("# depth "))?;
    let f: Vec<&str> = line.split_whitespace().collect();
    let get = |key: &str| -> Option<f64> {
        let i = f.iter().position(|w| *w == key)?;
        f.get(i + 1)?.parse().ok()
    };
    Some([
        get("abs_rel")?,
        get("abs_diff_m")?,
        get("delta_1.25")?,
        get("scale")?,
        get("kf_abs_rel")?,
        get("kf_median_rel")?,
    ])
}

/// Keyframes listed in a `sink.keyframes` file (one line per keyframe, `#` comments).
fn count_keyframes(path: &Path) -> Option<usize> {
    std::fs::read_to_string(path).ok().map(|t| count_poses(&t))
}

/// Runs `graph` on `input` (dataset folder or .mcap recording) in this process with the threaded
/// executor, writes `out/summary.json` and the sinks' files, and evaluates the trajectory.
pub fn run_graph(
    reg: &Registry,
    graph: &Path,
    input: &Path,
    out: &Path,
) -> anyhow::Result<GraphRun> {
    run_loaded(reg, crate::load_graph(graph, reg)?, input, out)
}

/// The params that switch the back end on (the frontend's end-of-stream global BA, loop closure
/// and post-keyframe insertion, the filler's end-of-stream motion-only BA), as (actor type,
/// param, the value that switches it off).
const BACKEND_PARAMS: &[(&str, &str, &str)] = &[
    ("tracking.frontend", "global_ba", "none"),
    ("tracking.frontend", "loop_closure", "none"),
    ("tracking.frontend", "post_keyframes", "none"),
    ("tracking.filler", "refine", "none"),
];

/// The graph with its back end switched off: every back-end param ([`BACKEND_PARAMS`]) of an
/// actor of its type set to its off value; None when no back end is on.
fn backend_off(g: &Graph, reg: &Registry) -> anyhow::Result<Option<Graph>> {
    let mut doc: toml::Table =
        toml::from_str(&g.text).with_context(|| format!("{}: cannot re-read the graph", g.file))?;
    let mut changed = false;
    if let Some(actors) = doc.get_mut("actor").and_then(|a| a.as_array_mut()) {
        for a in actors.iter_mut().filter_map(|a| a.as_table_mut()) {
            let ty = a.get("type").and_then(|t| t.as_str()).unwrap_or_default();
            let keys: Vec<_> = BACKEND_PARAMS.iter().filter(|b| b.0 == ty).collect();
            let Some(params) = a.get_mut("params").and_then(|p| p.as_table_mut()) else {
                continue;
            };
            for (_, key, off) in keys {
                if params
                    .get(*key)
                    .and_then(|v| v.as_str())
                    .is_some_and(|v| v != *off)
                {
                    params.insert((*key).into(), toml::Value::String((*off).into()));
                    changed = true;
                }
            }
        }
    }
    if !changed {
        return Ok(None);
    }
    let text = toml::to_string(&doc)?;
    let name = format!("{} (back end off)", g.file);
    graph::load_str(&name, &g.dir, &text, reg)
        .map(Some)
        .map_err(|e| anyhow::anyhow!("{name}: {e}"))
}

/// [`run_graph`] on a loaded graph.
fn run_loaded(reg: &Registry, g: Graph, input: &Path, out: &Path) -> anyhow::Result<GraphRun> {
    let (g, kf_sink) = with_keyframe_sink(g, reg);
    let seed = g.seed;
    let _ = std::fs::remove_dir_all(out);
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let build = BuildCtx {
        graph_dir: g.dir.clone(),
        input: Some(input.to_path_buf()),
        out_dir: Some(out.to_path_buf()),
        replay: false,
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
        keyframes: if kf_sink {
            count_keyframes(&out.join(KF_FILE))
        } else {
            None
        },
        depth: if kf_sink {
            keyframe_depth(&out.join(KF_FILE))
        } else {
            None
        },
    })
}

/// One DSO run as `dso.sh` reported it, with the ATE recomputed here.
#[derive(Debug, Clone)]
struct DsoRun {
    status: String,
    posed: usize,
    total: usize,
    wall_s: f64,
    /// DSO's initialisations and resets (console counts; None when summary.tsv lacks them).
    inits: Option<u32>,
    resets: Option<u32>,
    /// `LOST!!` lines: DSO lost tracking and posed no frame after that.
    lost: Option<u32>,
    ate: Result<AteReport, String>,
}

impl DsoRun {
    /// Ran to the end without crashing, never lost track, and posed at least half the frames
    /// (an ATE over a few late poses says little): the runs of the medians.
    fn complete(&self) -> bool {
        self.status == "ok" && self.lost.unwrap_or(0) == 0 && 2 * self.posed >= self.total
    }

    /// Why a run that ended normally is not complete.
    fn incomplete(&self) -> Option<String> {
        if self.status != "ok" || self.complete() {
            None
        } else if self.lost.unwrap_or(0) > 0 {
            Some(format!("lost track, {}/{} posed", self.posed, self.total))
        } else {
            Some(format!("{}/{} posed", self.posed, self.total))
        }
    }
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
    let (c_inits, c_resets, c_lost) = (col("inits").ok(), col("resets").ok(), col("lost").ok());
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
            inits: c_inits.and_then(|c| f.get(c)?.trim().parse().ok()),
            resets: c_resets.and_then(|c| f.get(c)?.trim().parse().ok()),
            lost: c_lost.and_then(|c| f.get(c)?.trim().parse().ok()),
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

/// One sequence of the bench: its table name, its folder (or recording), and for a made
/// variant what was done.
#[derive(Debug, Clone)]
struct Input {
    name: String,
    path: PathBuf,
    made: Option<String>,
}

/// What DSO reads for an input: the folder itself (TUM, EuRoC), a TUM-style copy made here
/// (KITTI, Replica, ...), or nothing (why).
#[derive(Debug, Clone)]
enum DsoInput {
    Direct(PathBuf),
    Copy(bench_variants::Made),
    Skip(String),
}

fn dso_input(input: &Input, made_dir: &Path) -> DsoInput {
    if crate::is_mcap(&input.path) {
        return DsoInput::Skip("a recording, not a dataset folder dso.sh could read".into());
    }
    match hislam_actors::source::detect(&input.path) {
        Ok(Layout::Tum) | Ok(Layout::Euroc) => DsoInput::Direct(input.path.clone()),
        Ok(Layout::Folder) => DsoInput::Skip("an image folder: no ground truth".into()),
        Ok(_) => match bench_variants::tum_for_dso(&input.path, &input.name, made_dir) {
            Ok(m) => DsoInput::Copy(m),
            Err(e) => DsoInput::Skip(format!("no TUM-style copy: {e:#}")),
        },
        Err(e) => DsoInput::Skip(format!("not a dataset folder: {e}")),
    }
}

/// DSO's result for the table.
#[derive(Debug, Clone)]
enum DsoCell {
    Skipped(String),
    Failed(String),
    Runs {
        /// Median ATE over the complete runs (no crash, track never lost) that have one.
        ate: Option<f64>,
        crashed: usize,
        /// Runs that ended normally but are not complete (lost track, or posed under half the
        /// frames: DSO initialised late or not at all); not in the medians.
        incomplete: usize,
        incomplete_why: Vec<String>,
        total: usize,
        /// Medians over the complete runs (those with an ATE when there are some).
        posed: Option<f64>,
        fps: Option<f64>,
    },
}

/// One row of the final table.
#[derive(Debug, Clone)]
struct Row {
    name: String,
    frames: Option<u64>,
    /// hislam runs that finished, of the runs made.
    ok: usize,
    runs: usize,
    /// Medians over the finished runs.
    ate: Option<f64>,
    posed: Option<f64>,
    fps: Option<f64>,
    keyframes: Option<f64>,
    /// One run with the back end off (ATE, frames/s), when the graph has one on.
    backend_off: Option<(Option<f64>, f64)>,
    dso: DsoCell,
}

impl Row {
    fn dso_ate(&self) -> Option<f64> {
        match &self.dso {
            DsoCell::Runs { ate, .. } => *ate,
            _ => None,
        }
    }

    fn ratio(&self) -> Option<f64> {
        Some(self.ate? / self.dso_ate()?)
    }

    fn json(&self) -> Value {
        let (dso_ate, crashed, total, dso_posed, dso_fps, dso_note) = match &self.dso {
            DsoCell::Runs {
                ate,
                crashed,
                incomplete,
                total,
                posed,
                fps,
                ..
            } => (
                *ate,
                Some(*crashed),
                Some(*total),
                *posed,
                *fps,
                (*incomplete > 0).then(|| format!("{incomplete} run(s) incomplete")),
            ),
            DsoCell::Skipped(w) => (None, None, None, None, None, Some(format!("skipped: {w}"))),
            DsoCell::Failed(w) => (None, None, None, None, None, Some(format!("failed: {w}"))),
        };
        json!({
            "name": self.name,
            "frames": self.frames,
            "hislam_runs": self.runs,
            "hislam_finished": self.ok,
            "hislam_ate_median_m": self.ate,
            "hislam_posed_median": self.posed,
            "hislam_frames_per_s_median": self.fps,
            "keyframes_median": self.keyframes,
            "backend_off_ate_m": self.backend_off.and_then(|b| b.0),
            "backend_off_frames_per_s": self.backend_off.map(|b| b.1),
            "dso_ate_median_m": dso_ate,
            "dso_crashed": crashed,
            "dso_incomplete": match &self.dso {
                DsoCell::Runs { incomplete, .. } => Some(*incomplete),
                _ => None,
            },
            "dso_runs": total,
            "dso_posed_median": dso_posed,
            "dso_frames_per_s_median": dso_fps,
            "dso_note": dso_note,
            "ate_ratio_hislam_over_dso": self.ratio(),
        })
    }
}

/// Median (mean of the two middle values for an even count); None when empty.
fn median(v: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "n/a".into(), |x| format!("{x:.digits$}"))
}

/// The compact markdown table (one row per sequence) and its notes.
fn table(rows: &[Row], runs: usize) -> String {
    let mut t = String::from(
        "| sequence | frames | hislam ATE (m) | back end off: ATE (m), frames/s | DSO ATE (m) | DSO crashed | posed hislam / DSO | frames/s hislam / DSO | keyframes | ATE hislam / DSO |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let mut notes = Vec::new();
    for r in rows {
        let frames = r.frames.map_or_else(|| "n/a".into(), |f| f.to_string());
        let mut ate = if r.ok == 0 {
            "failed".to_string()
        } else {
            opt(r.ate, 4)
        };
        if r.ok < r.runs && r.ok > 0 {
            ate.push_str(&format!(" ({}/{} ran)", r.ok, r.runs));
        }
        let (dso_ate, crashed, dso_posed, dso_fps) = match &r.dso {
            DsoCell::Runs {
                ate,
                crashed,
                incomplete,
                incomplete_why,
                total,
                posed,
                fps,
            } => (
                if *crashed == *total {
                    "n/a (all crashed)".into()
                } else if *crashed + *incomplete == *total {
                    "n/a (none complete)".into()
                } else if ate.is_none() {
                    notes.push(format!(
                        "{}: the DSO runs that finished posed too few frames for an ATE (initialisation failed; inits and resets in the run log)",
                        r.name
                    ));
                    "n/a (no poses)".into()
                } else {
                    opt(*ate, 4)
                },
                if *incomplete > 0 {
                    notes.push(format!(
                        "{}: {incomplete} DSO run(s) ended normally but incomplete, not in the medians ({})",
                        r.name,
                        incomplete_why.join("; ")
                    ));
                    format!("{crashed}/{total}, {incomplete} incomplete")
                } else {
                    format!("{crashed}/{total}")
                },
                opt(*posed, 0),
                opt(*fps, 1),
            ),
            DsoCell::Skipped(w) => {
                notes.push(format!("{}: DSO skipped ({w})", r.name));
                ("skipped".into(), "-".into(), "-".into(), "-".into())
            }
            DsoCell::Failed(w) => {
                notes.push(format!("{}: DSO did not run ({w})", r.name));
                ("failed".into(), "-".into(), "-".into(), "-".into())
            }
        };
        if let (DsoCell::Runs { posed: Some(p), .. }, Some(f)) = (&r.dso, r.frames)
            && *p > 0.0
            && *p < 0.9 * f as f64
        {
            notes.push(format!(
                "{}: DSO posed only {p:.0} of {f} frames (it initialised late or stopped); its ATE covers those",
                r.name
            ));
        }
        t.push_str(&format!(
            "| {} | {frames} | {ate} | {} | {dso_ate} | {crashed} | {} / {dso_posed} | {} / {dso_fps} | {} | {} |\n",
            r.name,
            r.backend_off.map_or_else(
                || "-".into(),
                |(a, f)| format!("{}, {f:.1}", opt(a, 4))
            ),
            opt(r.posed, 0),
            opt(r.fps, 1),
            opt(r.keyframes, 0),
            r.ratio().map_or_else(|| "n/a".into(), |x| format!("{x:.2}")),
        ));
    }
    t.push_str(&format!(
        "\nATE: Sim3-aligned RMSE over all posed frames (hislam_geom, the same code for both), median over \
         {runs} hislam run(s) and over the complete DSO runs (no crash, track never lost, at least half the frames posed); posed, frames/s, keyframes: medians; \
         keyframes: those the hislam frontend kept at the end of the run; back end off: one run of the same graph with the back end \
         (the frontend's end-of-stream global BA, loop closure and post-keyframe insertion, the filler's motion-only BA) switched off, whose frames/s is the speed of the online part (the same computation up to the end of stream).\n"
    ));
    for n in notes {
        t.push_str(&format!("- {n}\n"));
    }
    t
}

/// Benches one input: `runs` hislam runs, then DSO when wanted and possible. Prints as it goes
/// and returns the JSON record and the table row.
fn bench_input(
    reg: &Registry,
    args: &TrackingArgs,
    input: &Input,
    made_dir: &Path,
    scratch: &Path,
) -> anyhow::Result<(Value, Row)> {
    let name = input.name.as_str();
    println!("== {name}: {}", input.path.display());
    if let Some(m) = &input.made {
        println!("  made by the bench: {m}");
    }
    let mut results: Vec<Result<GraphRun, String>> = Vec::new();
    for k in 0..args.runs {
        let out = scratch.join(format!("{name}-run{}", k + 1));
        match run_graph(reg, &args.graph, &input.path, &out) {
            Ok(r) => {
                println!(
                    "  hislam run {}: {} frames, {} posed, {} lost, {} keyframes; Sim3 ATE {}; {:.1} s wall, {:.1} frames/s",
                    k + 1,
                    r.report.frames,
                    r.poses,
                    r.lost(),
                    r.keyframes.map_or_else(|| "n/a".into(), |n| n.to_string()),
                    fmt_ate(&r.ate),
                    r.report.wall.as_secs_f64(),
                    r.fps()
                );
                results.push(Ok(r));
            }
            Err(e) => {
                println!("  hislam run {}: FAILED: {e:#}", k + 1);
                results.push(Err(format!("{e:#}")));
            }
        }
    }
    let runs: Vec<&GraphRun> = results.iter().filter_map(|r| r.as_ref().ok()).collect();
    let identical = runs.windows(2).all(|w| w[0].trajectory == w[1].trajectory);
    if let Some(first) = runs.first() {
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
                .map(|r| {
                    r.report
                        .actors
                        .get(i)
                        .map_or_else(|| "?".into(), |a| format!("{:.2}", a.step_ns as f64 * 1e-9))
                })
                .collect();
            println!("    {:<15} {}", a.id, t.join("  "));
        }
        let mut warned = first.warnings.clone();
        warned.dedup();
        for w in warned.iter().take(10) {
            println!("  warning (run 1): {w}");
        }
        if warned.len() > 10 {
            println!("  ... {} more warnings in summary.json", warned.len() - 10);
        }
    }

    // The back end off, once: the comparison, and the online part's speed.
    let backend_off = match backend_off(&crate::load_graph(&args.graph, reg)?, reg)? {
        None => None,
        Some(g) => match run_loaded(reg, g, &input.path, &scratch.join(format!("{name}-off"))) {
            Ok(r) => {
                println!(
                    "  back end off: {} posed; Sim3 ATE {}; {:.1} s wall, {:.1} frames/s (the online part)",
                    r.poses,
                    fmt_ate(&r.ate),
                    r.report.wall.as_secs_f64(),
                    r.fps()
                );
                Some((r.ate.as_ref().ok().map(|a| a.rmse), r.fps()))
            }
            Err(e) => {
                println!("  back end off: FAILED: {e:#}");
                None
            }
        },
    };

    let dso_cell;
    // What DSO reads: nothing (why), the folder itself, or a TUM-style copy made here.
    let plan = dso_dir(args).and_then(|dir| match dso_input(input, made_dir) {
        DsoInput::Skip(why) => Err(why),
        DsoInput::Direct(p) => Ok((dir, p, None)),
        DsoInput::Copy(m) => {
            println!(
                "  DSO input: {} ({}{})",
                m.path.display(),
                m.note,
                if m.reused {
                    "; made by an earlier run"
                } else {
                    ""
                }
            );
            Ok((dir, m.path, Some(m.note)))
        }
    });
    let dso_json = match plan {
        Err(why) => {
            println!("  DSO: skipped ({why})");
            dso_cell = DsoCell::Skipped(why.clone());
            json!({ "skipped": why })
        }
        Ok((dir, ds, copy_note)) => {
            let t0 = Instant::now();
            match run_dso(&dir, &ds, args.runs, &scratch.join(format!("{name}-dso"))) {
                Err(e) => {
                    println!("  DSO: failed to run: {e:#}");
                    dso_cell = DsoCell::Failed(format!("{e:#}"));
                    json!({ "error": format!("{e:#}"), "input": ds.display().to_string() })
                }
                Ok(d) => {
                    let fps_of = |r: &DsoRun| {
                        (r.complete() && r.wall_s > 0.0).then(|| r.total as f64 / r.wall_s)
                    };
                    for (k, r) in d.iter().enumerate() {
                        let n = |x: Option<u32>| x.map_or_else(|| "?".into(), |x| x.to_string());
                        println!(
                            "  DSO run {}: [{}{}] {}/{} posed; Sim3 ATE {}; {} inits, {} resets; {:.1} s wall, {} frames/s",
                            k + 1,
                            r.status,
                            r.incomplete().map_or_else(String::new, |w| format!(
                                ", incomplete ({w}): not in the medians"
                            )),
                            r.posed,
                            r.total,
                            fmt_ate(&r.ate),
                            n(r.inits),
                            n(r.resets),
                            r.wall_s,
                            opt(fps_of(r), 1)
                        );
                    }
                    let incomplete: Vec<String> = d.iter().filter_map(DsoRun::incomplete).collect();
                    let crashed = d.iter().filter(|r| r.status != "ok").count();
                    println!(
                        "  DSO: {crashed} of {} runs crashed, {} incomplete ({:.0} s in all, images prepared once and cached)",
                        d.len(),
                        incomplete.len(),
                        t0.elapsed().as_secs_f64()
                    );
                    let mut ok: Vec<&DsoRun> = d.iter().filter(|r| r.complete()).collect();
                    // posed and frames/s of the same runs as the ATE, when some have one.
                    if ok.iter().any(|r| r.ate.is_ok()) {
                        ok.retain(|r| r.ate.is_ok());
                    }
                    dso_cell = DsoCell::Runs {
                        incomplete: incomplete.len(),
                        incomplete_why: incomplete.clone(),
                        ate: median(
                            &ok.iter()
                                .filter_map(|r| r.ate.as_ref().ok().map(|a| a.rmse))
                                .collect::<Vec<_>>(),
                        ),
                        crashed,
                        total: d.len(),
                        posed: median(&ok.iter().map(|r| r.posed as f64).collect::<Vec<_>>()),
                        fps: median(&ok.iter().filter_map(|r| fps_of(r)).collect::<Vec<_>>()),
                    };
                    json!({
                        "input": ds.display().to_string(),
                        "input_made": copy_note,
                        "runs": d.iter().map(|r| json!({
                            "status": r.status, "posed": r.posed, "frames": r.total,
                            "wall_s": r.wall_s, "inits": r.inits, "resets": r.resets,
                            "lost": r.lost, "complete": r.complete(), "incomplete": r.incomplete(),
                            "ate": ate_json(&r.ate),
                        })).collect::<Vec<_>>(),
                        "crashed": crashed,
                    })
                }
            }
        }
    };

    let row = Row {
        name: name.to_string(),
        frames: runs.first().map(|r| r.report.frames),
        ok: runs.len(),
        runs: results.len(),
        ate: median(
            &runs
                .iter()
                .filter_map(|r| r.ate.as_ref().ok().map(|a| a.rmse))
                .collect::<Vec<_>>(),
        ),
        posed: median(&runs.iter().map(|r| r.poses as f64).collect::<Vec<_>>()),
        fps: median(&runs.iter().map(|r| r.fps()).collect::<Vec<_>>()),
        keyframes: median(
            &runs
                .iter()
                .filter_map(|r| r.keyframes.map(|k| k as f64))
                .collect::<Vec<_>>(),
        ),
        backend_off,
        dso: dso_cell,
    };
    let v = json!({
        "name": name,
        "input": input.path.display().to_string(),
        "made": input.made,
        "bit_identical": identical,
        "hislam": results.iter().map(|r| match r {
            Ok(r) => json!({
                "frames": r.report.frames,
                "posed": r.poses,
                "lost": r.lost(),
                "keyframes": r.keyframes,
                "ate": ate_json(&r.ate),
                "wall_s": r.report.wall.as_secs_f64(),
                "frames_per_s": r.fps(),
                "actor_s": r.report.actors.iter().map(|a| json!({
                    "id": a.id, "s": a.step_ns as f64 * 1e-9,
                })).collect::<Vec<_>>(),
                "warnings": r.warnings,
            }),
            Err(e) => json!({ "error": e }),
        }).collect::<Vec<_>>(),
        "dso": dso_json,
        "row": row.json(),
    });
    Ok((v, row))
}

/// The table name of an `--input` path.
fn input_name(p: &Path) -> String {
    p.file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("input")
        .to_string()
}

/// A sequence before the variants are made: a folder, or a variant of fr1/rpy.
#[derive(Debug, Clone)]
enum Candidate {
    Path(PathBuf),
    Variant(Variant),
}

/// The sequences to bench, in order: without `--all` the two datasets of --data (or the
/// --input ones); with it every dataset folder of --data (by name), the --input ones and the
/// fr1/rpy variants. Then `--only`, then the variants are made (or found in the cache).
fn select_inputs(args: &TrackingArgs, made_dir: &Path) -> anyhow::Result<Vec<Input>> {
    let mut cand: Vec<(String, Candidate)> = Vec::new();
    if !args.all {
        if args.inputs.is_empty() {
            for (dir, what) in [
                ("tum_fr1_rpy", "TUM fr1/rpy, all frames"),
                ("replica_room0_20", "Replica room0, 20 frames"),
            ] {
                let p = args.data.join(dir);
                if p.is_dir() {
                    cand.push((dir.to_string(), Candidate::Path(p)));
                } else {
                    println!("== {dir}: skipped ({what}: {} not found)", p.display());
                }
            }
        }
    } else {
        let mut dirs: Vec<PathBuf> = match std::fs::read_dir(&args.data) {
            Ok(rd) => rd
                .filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect(),
            Err(e) => {
                println!("== {}: no data folder ({e})", args.data.display());
                Vec::new()
            }
        };
        dirs.sort();
        for p in dirs {
            let name = p
                .file_name()
                .and_then(|s| s.to_str())
                .unwrap_or("")
                .to_string();
            if name.starts_with('.') {
                continue;
            }
            match hislam_actors::source::detect(&p) {
                Ok(l) => {
                    let variants = name == VARIANT_BASE && l == Layout::Tum;
                    cand.push((name, Candidate::Path(p)));
                    if variants {
                        for v in bench_variants::VARIANTS {
                            cand.push((v.name(VARIANT_BASE), Candidate::Variant(v)));
                        }
                    }
                }
                Err(e) => println!("== {name}: skipped (not a dataset folder: {e})"),
            }
        }
        if !cand.iter().any(|(n, _)| n == VARIANT_BASE) {
            println!(
                "== {VARIANT_BASE} variants: skipped ({} is not a TUM folder)",
                args.data.join(VARIANT_BASE).display()
            );
        }
    }
    for p in &args.inputs {
        let mut name = input_name(p);
        while cand.iter().any(|(n, _)| *n == name) {
            name.push_str("_input");
        }
        cand.push((name, Candidate::Path(p.clone())));
    }
    if !args.only.is_empty() {
        let names: Vec<&str> = cand.iter().map(|(n, _)| n.as_str()).collect();
        if let Some(bad) = args.only.iter().find(|o| !names.contains(&o.as_str())) {
            bail!(
                "--only {bad}: no such sequence (have: {}{})",
                names.join(", "),
                if args.all {
                    ""
                } else {
                    "; --all adds every folder of --data and the variants"
                }
            );
        }
        cand.retain(|(n, _)| args.only.contains(n));
    }
    let wanted: Vec<Variant> = cand
        .iter()
        .filter_map(|(_, c)| match c {
            Candidate::Variant(v) => Some(*v),
            Candidate::Path(_) => None,
        })
        .collect();
    let made = if wanted.is_empty() {
        Vec::new()
    } else {
        let t0 = Instant::now();
        let m = bench_variants::make_variants(
            &args.data.join(VARIANT_BASE),
            VARIANT_BASE,
            &wanted,
            made_dir,
        )?;
        let built = m.iter().filter(|m| !m.reused).count();
        println!(
            "made {} variant(s) of {VARIANT_BASE} under {} ({built} built in {:.1} s, {} reused)",
            m.len(),
            made_dir.display(),
            t0.elapsed().as_secs_f64(),
            m.len() - built
        );
        m
    };
    let mut out = Vec::new();
    for (name, c) in cand {
        match c {
            Candidate::Path(path) => out.push(Input {
                name,
                path,
                made: None,
            }),
            Candidate::Variant(_) => {
                let m = made
                    .iter()
                    .find(|m| m.name == name)
                    .ok_or_else(|| anyhow!("variant {name} was not made"))?;
                out.push(Input {
                    name,
                    path: m.path.clone(),
                    made: Some(m.note.clone()),
                });
            }
        }
    }
    Ok(out)
}

/// The sequence whose variants the bench makes.
const VARIANT_BASE: &str = "tum_fr1_rpy";

/// `hislam bench tracking`.
pub fn run(reg: &Registry, args: &TrackingArgs) -> anyhow::Result<()> {
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let scratch = args.scratch.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("hislam-bench-tracking-{}", std::process::id()))
    });
    let made_dir = args
        .variants_dir
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join("hislam-bench-made"));
    let inputs = select_inputs(args, &made_dir)?;
    for i in &inputs {
        if !i.path.exists() {
            bail!("{}: not found", i.path.display());
        }
    }
    if args.prepare_only {
        for i in &inputs {
            println!("input {}: {}", i.name, i.path.display());
            if let Some(m) = &i.made {
                println!("  made: {m}");
            }
            match dso_input(i, &made_dir) {
                DsoInput::Direct(p) => println!("  dso input: {} (read by dso.sh)", p.display()),
                DsoInput::Copy(m) => println!("  dso input: {} ({})", m.path.display(), m.note),
                DsoInput::Skip(w) => println!("  dso input: none ({w})"),
            }
        }
        return Ok(());
    }
    let load_start = crate::load_average();
    println!(
        "bench tracking: graph {}, {} run(s) per input, threaded executor; load average at start {load_start}",
        args.graph.display(),
        args.runs
    );
    let mut results = Vec::new();
    let mut rows = Vec::new();
    for input in &inputs {
        let (v, row) = bench_input(reg, args, input, &made_dir, &scratch)?;
        results.push(v);
        rows.push(row);
    }
    println!(
        "flow vs OpenCV DIS (end-point error and time per pair, same run): \
         `cargo bench -p hislam-flow --bench flow` (docs/benchmarks-flow.md)"
    );
    let table = table(&rows, args.runs);
    let load_end = crate::load_average();
    println!("load average at end {load_end}\n\n{table}");
    if let Some(p) = &args.json {
        let v = json!({
            "graph": args.graph.display().to_string(),
            "runs": args.runs,
            "load_average": { "start": load_start, "end": load_end },
            "inputs": results,
            "rows": rows.iter().map(Row::json).collect::<Vec<_>>(),
            "table_markdown": table,
        });
        std::fs::write(p, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("{}: cannot write", p.display()))?;
    }
    if args.scratch.is_none() {
        let _ = std::fs::remove_dir_all(&scratch);
    }
    let failed: Vec<&str> = rows
        .iter()
        .filter(|r| r.ok < r.runs)
        .map(|r| r.name.as_str())
        .collect();
    if !failed.is_empty() {
        bail!("hislam runs failed on: {}", failed.join(", "));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The back-end-off graph of the tracking graph switches off every back-end param, the
    /// filler's end-of-stream refinement included, and leaves a graph without a back end alone.
    #[test]
    fn backend_off_switches_the_frontend_and_filler_back_end_off() {
        let (reg, dir, on) = crate::shipped_graph("graphs/tracking.toml");
        let g = graph::load_str("on.toml", dir, &on, &reg).unwrap();
        let off = backend_off(&g, &reg).unwrap().expect("a back end is on");
        let doc: toml::Table = toml::from_str(&off.text).unwrap();
        let params = |ty: &str| {
            doc["actor"]
                .as_array()
                .unwrap()
                .iter()
                .find(|a| a["type"].as_str() == Some(ty))
                .unwrap()["params"]
                .clone()
        };
        assert_eq!(
            params("tracking.frontend")["global_ba"].as_str(),
            Some("none")
        );
        assert_eq!(params("tracking.filler")["refine"].as_str(), Some("none"));
        let off_text = off.text.clone();
        let g_off = graph::load_str("off.toml", dir, &off_text, &reg).unwrap();
        assert!(backend_off(&g_off, &reg).unwrap().is_none());
    }
}
