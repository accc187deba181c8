//! `hvacrl._hvacrl`, the Rust half of the `hvacrl` Python package: the calibrated 7-zone
//! office (`Core`, one environment; `VecCore`, many, stepped across cores with the GIL
//! released) and the feasible-action masks, over `hvacrl-sim` and `hvacrl-mask` and
//! nothing above them. The Gymnasium classes are Python (`python/hvacrl/`).

mod actions;
mod env;
mod errors;
mod slot;
mod vector;
mod world;

use std::path::PathBuf;

use hvacrl_schema::layout::{BLOCKS, FIELDS, OBS_DIM, STEP_DIM, WINDOW};
use hvacrl_schema::{JointAction, N_ACTIONS, N_LEVELS, N_ZONES};
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The joint index of seven levels (Σ level_z · 4^z, FCU_1 lowest): the `Discrete(16384)`
/// action of `levels`.
#[pyfunction]
fn joint_index(levels: &Bound<'_, PyAny>) -> PyResult<u16> {
    Ok(actions::one(levels)?.index())
}

/// The seven levels of a joint index 0..16384.
#[pyfunction]
fn joint_levels<'py>(py: Python<'py>, index: i64) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let a = u32::try_from(index)
        .ok()
        .and_then(|i| JointAction::from_index(i).ok())
        .ok_or_else(|| {
            errors::value(format!(
                "joint index {index} is out of range: expected 0..{N_ACTIONS}"
            ))
        })?;
    Ok(PyArray1::from_slice(py, &a.levels().map(i64::from)))
}

/// A model output (the mask JSON) as 28 booleans, with the parser the mask service uses;
/// a malformed output raises `ValueError` with the parser's message.
#[pyfunction]
fn parse_mask<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyArray1<bool>>> {
    let parsed = hvacrl_mask::parse_mask_output(text).map_err(|e| errors::other(&e))?;
    let mut flat = [false; N_ZONES * N_LEVELS];
    env::write_flat(parsed.mask, &mut flat);
    Ok(PyArray1::from_slice(py, &flat))
}

/// The labels file `hvacrl labels build` writes (`labels.bin`): a dict of `date`, `step`,
/// `split` (lists), `window` ((n, OBS_DIM) float32) and `mask` ((n, 28) booleans).
#[pyfunction]
fn read_labels<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let file = hvacrl_mask::export::read_label_file(&path).map_err(|e| {
        pyo3::exceptions::PyOSError::new_err(format!("{}: {}", path.display(), errors::chain(&e)))
    })?;
    hvacrl_schema::check_fingerprint(file.schema_fingerprint).map_err(|e| errors::other(&e))?;
    let n = file.samples.len();
    let width = N_ZONES * N_LEVELS;
    let window = PyArray2::<f32>::zeros(py, [n, OBS_DIM], false);
    let mask = PyArray2::<bool>::zeros(py, [n, width], false);
    {
        let mut w = window.readwrite();
        let w = w.as_slice_mut()?;
        let mut m = mask.readwrite();
        let m = m.as_slice_mut()?;
        for (i, s) in file.samples.iter().enumerate() {
            if s.window.len() != OBS_DIM {
                return Err(errors::value(format!(
                    "{}: sample {i} has a window of {} values, expected {OBS_DIM}",
                    path.display(),
                    s.window.len()
                )));
            }
            w[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&s.window);
            let bits = hvacrl_schema::Mask::new(s.mask).map_err(|e| errors::other(&e))?;
            env::write_flat(bits, &mut m[i * width..(i + 1) * width]);
        }
    }
    let d = PyDict::new(py);
    d.set_item(
        "date",
        file.samples
            .iter()
            .map(|s| s.date.clone())
            .collect::<Vec<_>>(),
    )?;
    d.set_item(
        "step",
        file.samples.iter().map(|s| s.step).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "split",
        file.samples
            .iter()
            .map(|s| format!("{:?}", s.split).to_lowercase())
            .collect::<Vec<_>>(),
    )?;
    d.set_item("window", window)?;
    d.set_item("mask", mask)?;
    Ok(d)
}

#[pymodule]
fn _hvacrl(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("SCHEMA_FINGERPRINT", hvacrl_schema::schema_fingerprint())?;
    m.add("SCHEMA_VERSION", hvacrl_schema::SCHEMA_VERSION)?;
    m.add("N_ZONES", N_ZONES)?;
    m.add("N_LEVELS", N_LEVELS)?;
    m.add("N_ACTIONS", N_ACTIONS)?;
    m.add("OBS_DIM", OBS_DIM)?;
    m.add("STEP_DIM", STEP_DIM)?;
    m.add("WINDOW", WINDOW)?;
    // (name, offset, length) of each named span of a step's features; the window holds
    // WINDOW steps, oldest first, then WINDOW_BLOCKS.
    let fields: Vec<(&str, usize, usize)> =
        FIELDS.iter().map(|f| (f.name, f.offset, f.len)).collect();
    m.add("STEP_FIELDS", fields)?;
    // (name, offset, length) of each block after the WINDOW steps (offsets in the
    // window): the state observer's estimates.
    let blocks: Vec<(&str, usize, usize)> =
        BLOCKS.iter().map(|b| (b.name, b.offset, b.len)).collect();
    m.add("WINDOW_BLOCKS", blocks)?;
    let presets: Vec<&str> = hvacrl_config::TASK_PRESETS
        .iter()
        .map(|(n, _)| *n)
        .collect();
    m.add("TASK_PRESETS", presets)?;
    m.add_class::<env::Core>()?;
    m.add_class::<vector::VecCore>()?;
    m.add_function(wrap_pyfunction!(joint_index, m)?)?;
    m.add_function(wrap_pyfunction!(joint_levels, m)?)?;
    m.add_function(wrap_pyfunction!(parse_mask, m)?)?;
    m.add_function(wrap_pyfunction!(read_labels, m)?)?;
    Ok(())
}
