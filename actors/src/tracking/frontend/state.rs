//! The frontend's serialised state (snapshots) and the steps of its state machine.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;

use hislam_msgs::{BaRequest, FlowReply, FlowRequest, Message, PriorAlign, PriorReply};
use serde::{Deserialize, Serialize};

use crate::tracking::graph::{Edge, Grid, Slot};

/// Everything the frontend knows, serialised by snapshot.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrontendState {
    pub grid: Option<Grid>,
    pub slots: Vec<Slot>,
    pub active: Vec<Edge>,
    pub inactive: Vec<Edge>,
    pub initialized: bool,
    /// Keyframes received, lost, removed (for the summary and tests).
    pub received: u64,
    pub lost: u64,
    pub removed: u64,
    /// Keyframe messages waiting for the frontend to be idle.
    pub queue: VecDeque<Message>,
    /// The operator-call loop in progress.
    pub iter: Option<Loop>,
    /// The flow request awaiting its replies (`flow = "actor"`).
    pub outstanding: Option<Outstanding>,
    /// Id of the next flow request.
    pub next_request: u64,
    /// The BA request awaiting its reply (`ba = "actor"`).
    pub ba_outstanding: Option<BaOutstanding>,
    /// Id of the next BA request.
    pub next_ba_request: u64,
    /// End of input seen (`flush`), and its work started.
    pub ended: bool,
    pub end_started: bool,
    /// Frames whose images the flow actors hold, and frames they may forget (sent with the next
    /// request).
    pub flow_sent: BTreeSet<u64>,
    pub flow_forget: Vec<u64>,
    /// Frame ranges of keyframes lost one after the other, and whether the last one was lost.
    pub lost_runs: Vec<(u64, u64)>,
    pub last_lost: bool,
    /// Set when a BA call produced non-finite values (the step is not applied).
    pub diverged: bool,
    /// The state before the update in progress, restored when its keyframe is lost.
    pub before: Option<Box<FrontendState>>,
    /// Initialisation attempts deferred for too little parallax, and the frames dropped then.
    pub deferrals: u32,
    pub deferred: Option<(u64, u64)>,
    /// Frames whose prior was requested and not answered yet, and replies not yet attached to
    /// their keyframe (`prior = "actor"`).
    pub prior_pending: BTreeSet<u64>,
    pub prior_ready: BTreeMap<u64, Arc<PriorReply>>,
    /// The alignment model in use, fixed by the first usable prior.
    pub prior_align: Option<PriorAlign>,
    /// Keyframes with a usable prior, and those without (the reasons were warned).
    pub prior_used: u64,
    pub prior_unusable: u64,
    /// The end-of-stream global BA's summary so far, one entry per graph.
    #[serde(default)]
    pub global_log: Vec<String>,
    /// Loop closure (`loop_closure.rs`).
    #[serde(default)]
    pub lc: super::loop_closure::LoopClosureState,
    /// Map segments after lost tracking (`segments.rs`).
    #[serde(default)]
    pub seg: super::segments::SegmentsState,
    /// Frames from the `frames` input that post-keyframe insertion may still use, by frame
    /// index (`post_keyframes.rs`).
    #[serde(default)]
    pub post: BTreeMap<u64, Message>,
    /// Pairs of keyframes decided once they settled, by the first one's frame.
    #[serde(default)]
    pub post_pairs: BTreeMap<u64, super::post_keyframes::PostPair>,
}

/// What follows an operator-call loop (the steps of spec §6.8 / §6.9 between BA blocks).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Then {
    /// Initialisation: after the bootstrap's operator call (no BA), then after the first, second
    /// and third block.
    Boot,
    Init1,
    Init2,
    Init3,
    /// Per-keyframe update after the `iters1` block (`t1`: slot count when the keyframe came).
    Update1 {
        t0: usize,
        t1: usize,
    },
    /// After the `iters2` block.
    Update2 {
        t0: usize,
    },
    /// End-of-stream global BA (`global_ba`): after the first step on graph 0 or 1 (`first`:
    /// weak edges are dropped), then after its remaining steps.
    Global {
        graph: u8,
        first: bool,
    },
    /// Loop closure: after the flow check of loop edges (no BA), and after the re-settling
    /// calls that follow a PGBA.
    LoopCheck,
    LoopSettle,
}

/// `left` more (operator call, BA on poses `[t0, n)`) pairs, then `then`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Loop {
    pub left: usize,
    /// Calls of the loop in all (`calls - left` is the index of the next).
    pub calls: usize,
    pub t0: usize,
    pub use_inactive: bool,
    pub then: Then,
}

/// A flow request and the replies received so far (one slot per shard).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Outstanding {
    pub request: Arc<FlowRequest>,
    pub replies: Vec<Option<Arc<FlowReply>>>,
}

/// A BA request awaiting its reply, and the slot of each of its keyframes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaOutstanding {
    pub request: Arc<BaRequest>,
    pub slots: Vec<usize>,
}
