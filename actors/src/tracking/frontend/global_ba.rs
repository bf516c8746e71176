//! The frontend's end-of-stream global BA (spec §11.2, param `global_ba = "end"`).
//!
//! Once the last keyframe is tracked, the frontend builds a fresh factor graph over all its
//! keyframes: forced temporal edges within `global_radius` and proximity edges by frame distance
//! (spec §6.2) up to `global_thresh` coarse px, with non-maximum suppression (`global_nms`), at
//! most `global_edges_per_keyframe · N` (and 10⁴) edges. It runs `global_steps[0]` (operator call,
//! BA) steps on it, with the first `global_fixed` poses fixed, damping `global_eps` /
//! `global_lambda`, no JDSA and no inactive edges; then a second fresh graph from the new poses
//! for `global_steps[1]` steps. The operator calls and BA solves go to the same flow and BA
//! actors as the local updates (or the in-process ones), so a run stays bit-identical. The moved
//! keyframes are emitted on `keyframes` / `poses` before the end of stream, like any update.
//!
//! Differences from the reference: the graph is built from the frontend's own keyframes (this
//! frontend keeps fewer than DROID-SLAM, so the same distance threshold gives a comparable number
//! of edges per keyframe), and the orientation filter the reference codes without effect (spec
//! §11.2 [BUG?]) is not reproduced.

use hislam_runtime::{ActorError, Ctx};

use super::{FlowMode, Frontend, Then};
use crate::tracking::graph::{ProximitySettings, mean, proximity_edges};

/// Upper bound on the edges of one global-BA graph (the reference's `10⁴`).
const MAX_EDGES: usize = 10_000;

/// Mean confidence under which the summary counts an edge as carrying (almost) nothing.
const WEAK_EDGE: f64 = 0.05;

impl Frontend {
    /// Whether keyframe images must outlive the local window (the global BA and loop closure
    /// read them again).
    pub(super) fn keeps_images(&self) -> bool {
        self.p.global_ba != "none" || self.loop_closure_on()
    }

    /// Whether the operator may still hold frame `frame`'s image (so forgetting it frees
    /// something). In-process operators forget idempotently.
    pub(super) fn flow_holds(&self, frame: u64) -> bool {
        match &self.flow {
            FlowMode::Local(_) => true,
            FlowMode::Actors { .. } => self.st.flow_sent.contains(&frame),
        }
    }

    /// Starts the global BA at the end of input, when it is on and there are poses to move.
    pub(super) fn begin_global(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.p.global_ba == "none" || self.begin_global_segments(ctx)? {
            return Ok(());
        }
        self.global_segment(ctx)
    }

    /// The global BA of the keyframes in the window (one map segment).
    pub(super) fn global_segment(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let n = self.st.slots.len();
        if n <= self.p.global_fixed.max(1) {
            ctx.warn(format!(
                "tracking.frontend: {}global BA skipped: {n} keyframes, of which the first {} are fixed",
                self.segment_label(),
                self.p.global_fixed.max(1)
            ));
            return self.next_global_segment(ctx);
        }
        self.insert_post_keyframes(ctx)?;
        self.global_graph(0, ctx)
    }

    /// Replaces the factor graph by a fresh global one and schedules its steps.
    fn global_graph(&mut self, graph: u8, ctx: &mut Ctx) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let n = self.st.slots.len();
        let s = ProximitySettings {
            src_start: 0,
            tgt_start: 0,
            rad: self.p.global_radius,
            nms: self.p.global_nms,
            thresh: self.p.global_thresh,
            max_factors: (self.p.global_edges_per_keyframe * n).min(MAX_EDGES),
            beta: self.p.beta,
        };
        self.st.active.clear();
        self.st.inactive.clear();
        let pairs = proximity_edges(&grid, &self.st.slots, &[], &s);
        self.add_edges(&pairs, false)?;
        let missing: Vec<u64> = self
            .st
            .slots
            .iter()
            .filter(|s| s.image.is_none())
            .map(|s| s.frame)
            .collect();
        if !missing.is_empty() {
            return Err(ActorError::failed(format!(
                "global BA: keyframes of frames {missing:?} have no image (restored from a snapshot made without `global_ba`?)"
            )));
        }
        let steps = self.p.global_steps[graph as usize];
        self.st.global_log.push(format!(
            "graph {}: {} edges",
            graph + 1,
            self.st.active.len()
        ));
        if steps == 0 {
            return self.after_global(graph, false, ctx);
        }
        self.iterate(
            1,
            self.p.global_fixed,
            false,
            Then::Global { graph, first: true },
        );
        Ok(())
    }

    /// After the first step on graph `graph` (`first`): weak edges dropped, its other steps;
    /// after those: the second graph, or the end (one summary line, every keyframe emitted).
    pub(super) fn after_global(
        &mut self,
        graph: u8,
        first: bool,
        ctx: &mut Ctx,
    ) -> Result<(), ActorError> {
        if std::mem::take(&mut self.st.diverged) {
            ctx.warn(format!(
                "tracking.frontend: global BA, graph {}: a BA step produced non-finite values and was not applied",
                graph + 1
            ));
        }
        let steps = self.p.global_steps[graph as usize];
        if first {
            let prune = self.p.global_prune;
            if prune > 0.0 {
                self.st.active.retain(|e| mean(&e.weight) >= prune);
                let kept = self.st.active.len();
                self.log(format!(", {kept} kept after the first step"));
            }
            self.iterate(
                steps - 1,
                self.p.global_fixed,
                false,
                Then::Global {
                    graph,
                    first: false,
                },
            );
            return Ok(());
        }
        let weights: Vec<f64> = self.st.active.iter().map(|e| mean(&e.weight)).collect();
        let weak = weights.iter().filter(|&&w| w < WEAK_EDGE).count();
        let far: Vec<f64> = self
            .st
            .active
            .iter()
            .zip(&weights)
            .filter(|(e, _)| e.i.abs_diff(e.j) > self.p.global_radius)
            .map(|(_, &w)| w)
            .collect();
        let mean_of = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        self.log(format!(
            ", {steps} steps, then mean confidence {:.3} ({weak} edges under {WEAK_EDGE}; {:.3} over its {} proximity edges)",
            mean_of(&weights),
            mean_of(&far),
            far.len()
        ));
        if graph == 0 {
            return self.global_graph(1, ctx);
        }
        ctx.warn(format!(
            "tracking.frontend: {}global BA over {} keyframes, the first {} fixed: {}",
            self.segment_label(),
            self.st.slots.len(),
            self.p.global_fixed,
            std::mem::take(&mut self.st.global_log).join("; ")
        ));
        self.st.active.clear();
        self.emit_from(ctx, 0)?;
        self.next_global_segment(ctx)
    }

    /// Appends to the current graph's summary entry.
    fn log(&mut self, text: String) {
        if let Some(l) = self.st.global_log.last_mut() {
            l.push_str(&text);
        }
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::super::{FrontendParams, OUTPUTS};
    use super::*;
    use crate::tracking::kernel_ba::KernelBa;
    use crate::tracking::synthetic::{
        Oracle, ate_sim3, drive, final_keyframes, frame_msg, true_wc,
    };

    /// Keyframes' Sim3 ATE after `n` synthetic keyframes in the box room with an oracle whose
    /// every edge carries its own systematic error of up to `bias` coarse px, and the warnings.
    /// The local window is 6 keyframes (25 by default): a long sequence in miniature, whose
    /// local updates see a small part of the path.
    fn room(global_ba: &str, bias: f32, n: u64) -> (f64, usize, Vec<String>) {
        let p = FrontendParams {
            global_ba: global_ba.into(),
            global_fixed: 1,
            global_prune: 0.02,
            frontend_window: 6,
            ..FrontendParams::default()
        };
        room_with(p, bias, n)
    }

    fn room_with(p: FrontendParams, bias: f32, n: u64) -> (f64, usize, Vec<String>) {
        let mut f = Frontend::with_parts(
            p,
            Box::new(Oracle {
                bias,
                ..Oracle::room(1.0)
            }),
            Box::new(KernelBa),
        );
        let inputs: Vec<_> = (0..n).map(|k| ("keyframes", frame_msg(k))).collect();
        let run = drive(&mut f, OUTPUTS, &inputs, true).expect("run");
        let kfs = final_keyframes(&run);
        let est: Vec<Vector3<f64>> = kfs.values().map(|p| Vector3::from(p.t)).collect();
        let gt: Vec<Vector3<f64>> = kfs.keys().map(|&f| true_wc(f, 1.0).t).collect();
        (ate_sim3(&est, &gt).0, kfs.len(), run.warnings)
    }

    /// Chained edges with systematic errors drift; the global graph's edges to the keyframes the
    /// camera comes back to (the room's path repeats every ~31 frames) average them out. (With
    /// exact flow everywhere but these per-edge errors, the least-squares optimum over all edges
    /// has an ATE of about 0.05: that is the floor here.)
    #[test]
    fn global_ba_removes_drift_that_local_windows_accumulate() {
        let (local, n_local, _) = room("none", 0.6, 70);
        let (global, n_global, warnings) = room("end", 0.6, 70);
        assert_eq!(n_local, n_global);
        assert!(
            local > 0.07,
            "local windows alone should drift: ATE {local}"
        );
        assert!(
            global < 0.7 * local,
            "global BA: ATE {global} against {local} without"
        );
        let line: Vec<&String> = warnings
            .iter()
            .filter(|w| w.contains("global BA"))
            .collect();
        assert_eq!(line.len(), 1, "{warnings:?}");
        for g in [
            "graph 1: ",
            "kept after the first step",
            "; graph 2: ",
            "8 steps, then",
        ] {
            assert!(line[0].contains(g), "no `{g}` in {line:?}");
        }
    }

    /// Exact flow stays exact, and a stream too short for the gauge skips it with a warning.
    #[test]
    fn global_ba_keeps_exact_estimates_and_skips_when_everything_is_fixed() {
        let (ate, n, _) = room("end", 0.0, 40);
        assert!(n >= 12 && ate < 0.01, "ATE {ate} over {n} keyframes");
        let p = FrontendParams {
            global_ba: "end".into(),
            global_fixed: 50,
            ..FrontendParams::default()
        };
        let mut f = Frontend::with_parts(p, Box::new(Oracle::room(1.0)), Box::new(KernelBa));
        let inputs: Vec<_> = (0..20).map(|k| ("keyframes", frame_msg(k))).collect();
        let run = drive(&mut f, OUTPUTS, &inputs, true).expect("run");
        assert!(
            run.warnings.iter().any(|w| w.contains("global BA skipped")),
            "{:?}",
            run.warnings
        );
    }
}
