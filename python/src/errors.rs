//! Rust errors as Python exceptions, with the messages the CLI prints.
//!
//! A bad value (a day, a level, a task, a seed, a config value) is a `ValueError`; a config
//! key that does not exist is a `KeyError`; a file that cannot be read an `OSError`; stepping
//! an episode that has ended a `RuntimeError`. The message is the error's own text followed
//! by its causes, each once, as `hvacrl` prints them.

use std::error::Error;

use hvacrl_config::ConfigError;
use hvacrl_sim::SimError;
use pyo3::exceptions::{PyKeyError, PyOSError, PyRuntimeError, PyValueError};
use pyo3::PyErr;

/// The error and its causes, each cause once (a cause whose text the message already
/// carries is skipped), joined with ": ".
pub fn chain(e: &(dyn Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        cause = c.source();
    }
    out
}

/// A `ValueError` with `message`.
pub fn value(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}

/// A config error: unknown keys are `KeyError`s, unreadable files `OSError`s, the rest
/// `ValueError`s.
pub fn config(e: ConfigError) -> PyErr {
    let text = chain(&e);
    match &e {
        ConfigError::Io { .. } => PyOSError::new_err(text),
        ConfigError::Invalid { message, .. } if message.contains("unknown field") => {
            PyKeyError::new_err(text)
        }
        _ => PyValueError::new_err(text),
    }
}

/// A simulator error: an episode not reset (or already over) is a `RuntimeError`, the rest
/// bad input (`ValueError`).
pub fn sim(e: SimError) -> PyErr {
    let text = chain(&e);
    match e {
        SimError::NotReset => PyRuntimeError::new_err(format!(
            "{text}: call reset() before step(), and again after an episode ends"
        )),
        _ => PyValueError::new_err(text),
    }
}

/// Any other error of the Rust side, as a `ValueError` with its chain.
pub fn other(e: &(dyn Error + 'static)) -> PyErr {
    PyValueError::new_err(chain(e))
}
