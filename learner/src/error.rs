//! The learner's errors.

use crate::checkpoint::CheckpointError;
use crate::replay::ReplayError;

/// Why training or evaluation stopped.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error(transparent)]
    Sim(#[from] hvacrl_sim::SimError),
    #[error(transparent)]
    Mask(#[from] hvacrl_mask::source::MaskSourceError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("{0}")]
    Invalid(String),
}
