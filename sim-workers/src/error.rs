//! The simulator crate's error type.

use crate::hydraulics::HydraulicsError;
use crate::record::RecordError;
use crate::water::WaterLoopError;

/// Anything that can go wrong building or running the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The building record could not be loaded or lacks what was asked for.
    #[error(transparent)]
    Record(#[from] RecordError),
    /// The pipe network could not be built or solved.
    #[error(transparent)]
    Hydraulics(#[from] HydraulicsError),
    /// The solved flows cannot be ordered for the water temperatures.
    #[error(transparent)]
    WaterLoop(#[from] WaterLoopError),
    /// A wire value (action, mask) is invalid.
    #[error(transparent)]
    Schema(#[from] hvacrl_schema::SchemaError),
    /// A caller passed a value outside what is allowed; the message names it.
    #[error("{0}")]
    InvalidInput(String),
    /// A controller could not choose as designed (a planner whose model failed); the
    /// message names the controller.
    #[error("{0}")]
    Controller(String),
    /// `step` was called before `reset`, or after the episode ended.
    #[error("the environment has no running episode: call reset first")]
    NotReset,
    /// Writing an output (CSV, PNG, parameters) failed.
    #[error("cannot write {path}: {message}")]
    Output { path: String, message: String },
}
