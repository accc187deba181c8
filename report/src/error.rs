//! The report's error: a results file that could not be read or a table written
//! ([`ResultsError`], the learner's), or a figure that could not be drawn.

use std::path::PathBuf;

use hvacrl_learner::error::ResultsError;

/// Why report inputs could not be read or a report could not be written.
///
/// Every variant names the file or directory concerned. Missing inputs are not errors:
/// they give "not measured" rows and skipped figures.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A results file could not be read, or a table or directory written.
    #[error(transparent)]
    Results(#[from] ResultsError),

    /// A figure could not be drawn or encoded.
    #[error("cannot draw figure {}: {message}", path.display())]
    Plot {
        /// The PNG file.
        path: PathBuf,
        /// The plotting backend's message.
        message: String,
    },
}
