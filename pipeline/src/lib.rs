//! The training pipeline's data plane (docs/ARCHITECTURE.md): simulator workers publish
//! transitions to one learner, which publishes policy snapshots back. The learning itself
//! (networks, DQN, replay, checkpoints) is `hvacrl_learner`'s; starting and supervising the
//! threads and processes is `hvacrl_run::launch`'s.
//!
//! - [`transport`]: the traits both sides use, and the one-process transport (crossbeam
//!   channels between threads);
//! - [`ipc`]: the same traits over iceoryx2 shared memory, between processes;
//! - [`snapshot`]: the Q-network as snapshot bytes;
//! - [`worker`] and [`learner`]: the two loops, the same whatever the transport;
//! - [`check`]: what the learner checks in every batch before it learns from it;
//! - [`progress`]: the learner's live counters; [`stages`]: where the workers' and the
//!   learner's time goes, stage by stage; [`probe`]: the held-out probe that scores the
//!   policy while it trains.
//!
//! The processes and threads are started and supervised by `hvacrl train --workers N`.

pub mod check;
pub mod ipc;
pub mod learner;
pub mod probe;
pub mod progress;
pub mod snapshot;
pub mod stages;
pub mod transport;
pub mod worker;

pub use learner::{run_learner, LearnerOutcome, LearnerSpec, WorkerSeen};
pub use progress::LearnerProgress;
pub use stages::{StageClock, StageShares, WorkerStages};
pub use worker::{run_worker, WorkerReport, WorkerSpec};

use hvacrl_learner::error::LearnError;

/// Why a pipeline component stopped.
#[derive(Debug, thiserror::Error)]
pub enum PipeError {
    /// iceoryx2 failed (the message names the node or service; iceoryx2's error is the
    /// source).
    #[error(transparent)]
    Ipc(#[from] hvacrl_ipc::IpcError),
    #[error("{0}")]
    Closed(String),
    #[error("{0}")]
    Snapshot(String),
    #[error("mask service: {0}")]
    Mask(String),
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Learn(#[from] LearnError),
}

impl From<hvacrl_sim::SimError> for PipeError {
    fn from(e: hvacrl_sim::SimError) -> Self {
        PipeError::Learn(e.into())
    }
}

impl From<hvacrl_learner::replay::ReplayError> for PipeError {
    fn from(e: hvacrl_learner::replay::ReplayError) -> Self {
        PipeError::Learn(e.into())
    }
}
