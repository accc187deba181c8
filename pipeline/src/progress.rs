//! The pipeline learner's live counters.

use serde::Serialize;

use crate::WorkerSeen;

/// The pipeline learner's live counters ([`crate::run_learner`] reports them).
///
/// Beside the one-process loops' `hvacrl_learner::session::Progress` (see there how the two differ): `consumed`
/// counts transitions taken from the workers, not environment steps of this process.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LearnerProgress {
    pub consumed: u64,
    pub total: u64,
    pub updates: u64,
    pub episodes: u64,
    pub last_episode_reward: f64,
    pub epsilon: f64,
    pub loss: f64,
    pub mean_q: f64,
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
    /// Seconds spent in updates, in taking batches into the replay, in snapshots, idle.
    pub update_s: f64,
    pub replay_s: f64,
    pub snapshot_s: f64,
    pub idle_s: f64,
    /// Seconds spent scoring the policy on the held-out days (the curves' greedy points).
    pub probe_s: f64,
    pub workers: Vec<WorkerSeen>,
}
