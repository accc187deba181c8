//! The learner's errors: [`LearnError`] (training and evaluation) and [`ReportError`]
//! (loading report inputs and writing reports; [`crate::results`] and [`crate::report`]
//! both use it, so neither depends on the other for it).

use std::path::PathBuf;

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

/// Why a results file could not be read or written (the files `hvacrl_report` reads).
///
/// Every variant names the file or directory concerned. Missing inputs are not errors:
/// they give "not measured" rows and skipped figures.
#[derive(Debug, thiserror::Error)]
pub enum ResultsError {
    /// An input file exists but could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },

    /// An input file is not valid JSON of the expected records.
    #[error("malformed {}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// serde_json's message (with line and column).
        message: String,
    },

    /// An output directory could not be created.
    #[error("cannot create directory {}: {source}", path.display())]
    CreateDir {
        /// The directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },

    /// An output file could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },

    /// Records could not be encoded as JSON (for example a non-finite number).
    #[error("cannot encode {} as JSON: {message}", path.display())]
    Encode {
        /// The file being written.
        path: PathBuf,
        /// serde_json's message.
        message: String,
    },
}
