//! Actions from Python: seven fan levels (0 off, 1 low, 2 mid, 3 high), FCU_1 first.
//!
//! The fast path is a NumPy `int64` array (what `MultiDiscrete.sample()` gives); anything
//! else that converts to numbers (a list, a float array) is read element by element. A NaN,
//! a fraction or a level outside 0..=3 is refused, naming the element.

use hvacrl_schema::{JointAction, N_LEVELS, N_ZONES};
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors;

/// One level, checked; `what` names the element in the message.
fn level(x: f64, what: &dyn Fn() -> String) -> PyResult<u8> {
    if x.is_nan() {
        return Err(errors::value(format!(
            "{} is NaN: expected a fan level 0..={} (0 off, 1 low, 2 mid, 3 high)",
            what(),
            N_LEVELS - 1
        )));
    }
    if x.fract() != 0.0 || x < 0.0 || x >= N_LEVELS as f64 {
        return Err(errors::value(format!(
            "{} = {x} is out of range: expected a fan level 0..={} (0 off, 1 low, 2 mid, 3 high)",
            what(),
            N_LEVELS - 1
        )));
    }
    Ok(x as u8)
}

fn from_levels(levels: [u8; N_ZONES]) -> JointAction {
    // Every level was checked above.
    JointAction::from_levels(levels).unwrap_or(JointAction::OFF)
}

/// Seven integer levels from an int64 row; `prefix` names the row in a message.
fn from_i64(row: &[i64], prefix: &dyn Fn() -> String) -> PyResult<JointAction> {
    let mut levels = [0u8; N_ZONES];
    for (z, &v) in row.iter().enumerate() {
        if !(0..N_LEVELS as i64).contains(&v) {
            return Err(errors::value(format!(
                "{}[{z}] = {v} is out of range: expected a fan level 0..={} (0 off, 1 low, 2 mid, 3 high)",
                prefix(),
                N_LEVELS - 1
            )));
        }
        levels[z] = v as u8;
    }
    Ok(from_levels(levels))
}

/// Seven levels from numbers (any that Python converts), each checked; `name` names the
/// row in messages.
fn from_f64(row: &[f64], name: &str) -> PyResult<JointAction> {
    if row.len() != N_ZONES {
        return Err(errors::value(format!(
            "{name} has {} elements: expected {N_ZONES} fan levels, FCU_1 first",
            row.len()
        )));
    }
    let mut levels = [0u8; N_ZONES];
    for (z, &v) in row.iter().enumerate() {
        levels[z] = level(v, &|| format!("{name}[{z}]"))?;
    }
    Ok(from_levels(levels))
}

/// One joint action from `action` (seven levels).
pub fn one(action: &Bound<'_, PyAny>) -> PyResult<JointAction> {
    if let Ok(a) = action.cast::<PyArray1<i64>>() {
        if a.len() == N_ZONES {
            // SAFETY: the GIL is held and no Python code runs while the row is read; no
            // Rust reference to the array's data exists (`as_slice` checks contiguity).
            if let Ok(s) = unsafe { a.as_slice() } {
                return from_i64(s, &|| "action".to_string());
            }
        }
    }
    let values: Vec<f64> = action.extract().map_err(|_| {
        errors::value(format!(
            "action: expected {N_ZONES} fan levels (a sequence of integers 0..={}), got {}",
            N_LEVELS - 1,
            action.repr().map_or_else(|_| "?".into(), |r| r.to_string())
        ))
    })?;
    from_f64(&values, "action")
}

/// `n` joint actions from `actions` (shape `(n, 7)`) into `out` (emptied first).
pub fn batch(actions: &Bound<'_, PyAny>, n: usize, out: &mut Vec<JointAction>) -> PyResult<()> {
    out.clear();
    if let Ok(a) = actions.cast::<PyArray2<i64>>() {
        if a.shape() == [n, N_ZONES] {
            // SAFETY: as in `one`.
            if let Ok(s) = unsafe { a.as_slice() } {
                for (i, row) in s.chunks_exact(N_ZONES).enumerate() {
                    out.push(from_i64(row, &|| format!("actions[{i}]"))?);
                }
                return Ok(());
            }
        }
    }
    let rows: Vec<Vec<f64>> = actions.extract().map_err(|_| {
        errors::value(format!(
            "actions: expected an array of shape ({n}, {N_ZONES}) of fan levels 0..={}",
            N_LEVELS - 1
        ))
    })?;
    if rows.len() != n {
        return Err(errors::value(format!(
            "actions has {} rows: expected one per environment ({n})",
            rows.len()
        )));
    }
    for (i, row) in rows.iter().enumerate() {
        out.push(from_f64(row, &format!("actions[{i}]"))?);
    }
    Ok(())
}
