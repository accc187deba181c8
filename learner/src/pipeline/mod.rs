//! The training pipeline (DESIGN.md, "Processes and data flow"): simulator workers publish
//! transitions to one learner, which publishes policy snapshots back.
//!
//! - [`transport`]: the traits both sides use, and the one-process transport (crossbeam
//!   channels between threads);
//! - [`ipc`]: the same traits over iceoryx2 shared memory, between processes;
//! - [`snapshot`]: the Q-network as snapshot bytes;
//! - [`worker`] and [`learner`]: the two loops, the same whatever the transport;
//! - [`check`]: what the learner checks in every batch before it learns from it.
//!
//! The processes and threads are started and supervised by `hvacrl train --workers N`.

pub mod check;
pub mod ipc;
pub mod learner;
pub mod snapshot;
pub mod transport;
pub mod worker;

pub use learner::{run_learner, LearnerOutcome, LearnerProgress, LearnerSpec, WorkerSeen};
pub use worker::{run_worker, WorkerReport, WorkerSpec};

use crate::error::LearnError;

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

impl From<crate::replay::ReplayError> for PipeError {
    fn from(e: crate::replay::ReplayError) -> Self {
        PipeError::Learn(e.into())
    }
}
