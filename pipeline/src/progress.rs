//! The pipeline learner's live counters.

use hvacrl_learner::session::Counters;
use serde::Serialize;

use crate::WorkerSeen;

/// The pipeline learner's live counters ([`crate::run_learner`] reports them).
///
/// The [`Counters`] of the one-process loops' `hvacrl_learner::session::Progress` (see there
/// how the two differ), beside `consumed`: transitions taken from the workers, not
/// environment steps of this process.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LearnerProgress {
    pub consumed: u64,
    /// `total`, `updates`, … at the top level of the JSON, as they always were.
    #[serde(flatten)]
    pub counters: Counters,
    pub batches: u64,
    pub snapshots: u64,
    /// Snapshots the transport could not place (all its buffers in use).
    pub snapshots_skipped: u64,
    /// Batches missing from a worker's sequence (never expected: the transport does not drop).
    pub lost_batches: u64,
    /// Batches of another run or schema (never expected); they are among `bad_batches`.
    pub foreign_batches: u64,
    /// Batches refused whole before anything in them was used
    /// ([`crate::check`]), in all and by kind.
    pub bad_batches: u64,
    pub bad_batch_kinds: std::collections::BTreeMap<crate::check::DefectKind, u64>,
    /// Transitions still queued when the run had all it needed (counted, not used).
    pub unused_at_end: u64,
    /// Teacher's labels kept as demonstrations, and labelled transitions dropped because
    /// the label was out of range or outside the state's mask (`[dqn] teacher`).
    pub labels: u64,
    pub bad_labels: u64,
    /// Demonstrations held (`demos.bin`, at most `[dqn] teacher_buffer`).
    pub demos: u64,
    /// Updates per transition taken since the start of learning.
    pub replay_ratio: f64,
    pub elapsed_s: f64,
    /// Seconds from the learner's start to the first batch it took (the workers'
    /// start-up: loading the record, building their environments and masks).
    pub first_batch_s: Option<f64>,
    /// Seconds spent in updates, in taking batches into the replay, in snapshots, idle.
    pub update_s: f64,
    pub replay_s: f64,
    pub snapshot_s: f64,
    pub idle_s: f64,
    /// Seconds spent scoring the policy on the held-out days (the curves' greedy points).
    pub probe_s: f64,
    pub workers: Vec<WorkerSeen>,
}
