//! `hvacrl._hvacrl.Core`: one environment, the engine under `hvacrl.Office7Env`.

use std::path::PathBuf;
use std::sync::Arc;

use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
use hvacrl_schema::{Mask, N_ACTIONS, N_LEVELS, N_ZONES};
use hvacrl_sim::env::StepInfo;
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use crate::errors;
use crate::slot::Slot;
use crate::world::World;

/// A seed from Python: an integer in 0..2^64.
pub fn seed_of(seed: Option<&Bound<'_, PyAny>>) -> PyResult<Option<u64>> {
    let Some(s) = seed.filter(|s| !s.is_none()) else {
        return Ok(None);
    };
    let v: i128 = s
        .extract()
        .map_err(|_| errors::value("seed: expected an integer 0..2**64 or None"))?;
    u64::try_from(v)
        .map(Some)
        .map_err(|_| errors::value(format!("seed = {v} is out of range: expected 0..2**64")))
}

/// Entropy for an environment nobody seeded (Gymnasium's reset(seed=None) first time).
pub fn entropy() -> u64 {
    use std::hash::{BuildHasher, RandomState};
    RandomState::new().hash_one(std::time::SystemTime::now())
}

/// The 28-long per-FCU form of `mask` (FCU_1's levels 0..3 first), as `MaskablePPO` takes
/// it for `MultiDiscrete([4] * 7)`.
pub fn write_flat(mask: Mask, out: &mut [bool]) {
    for z in 0..N_ZONES {
        for l in 0..N_LEVELS {
            out[z * N_LEVELS + l] = mask.allows(z, l as u8);
        }
    }
}

/// The 16,384-long joint form of `mask` (index = Σ level_z · 4^z, FCU_1 lowest).
pub fn write_joint(mask: Mask, out: &mut [bool]) {
    out.fill(false);
    for a in mask.iter() {
        out[a.index() as usize] = true;
    }
}

/// Masks as an `(n, 28)` array of booleans (see [`write_flat`]).
pub fn flat_masks<'py>(py: Python<'py>, masks: &[Mask]) -> PyResult<Bound<'py, PyArray2<bool>>> {
    let width = N_ZONES * N_LEVELS;
    let out = PyArray2::<bool>::zeros(py, [masks.len(), width], false);
    {
        let mut w = out.readwrite();
        let flat = w.as_slice_mut()?;
        for (m, row) in masks.iter().zip(flat.chunks_exact_mut(width)) {
            write_flat(*m, row);
        }
    }
    Ok(out)
}

/// The step's `info` dict.
fn info_dict<'py>(
    py: Python<'py>,
    world: &World,
    day: usize,
    i: &StepInfo,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let abs_pmv: [f64; N_ZONES] = std::array::from_fn(|z| i.zone_pmv[z].abs());
    d.set_item("day", world.library.day(day).date.to_string())?;
    d.set_item("minute", i.minute)?;
    d.set_item("ppd", PyArray1::from_slice(py, &i.zone_ppd))?;
    d.set_item("abs_pmv", PyArray1::from_slice(py, &abs_pmv))?;
    d.set_item("zone_temp_c", PyArray1::from_slice(py, &i.zone_temps_c))?;
    d.set_item("occupancy", PyArray1::from_slice(py, &i.occupancy))?;
    d.set_item("levels", PyArray1::from_slice(py, &i.levels))?;
    d.set_item("ppd_mean", i.ppd_mean)?;
    d.set_item("pmv_abs_mean", i.pmv_abs_mean)?;
    let p = PyDict::new(py);
    p.set_item("fans", i.fan_kw)?;
    p.set_item("pump", i.pump_kw)?;
    p.set_item("plant", i.plant_kw)?;
    p.set_item("total", i.total_kw)?;
    d.set_item("power_kw", p)?;
    d.set_item("energy_kwh", i.energy_kwh)?;
    d.set_item("cooling_kw", i.cooling_kw)?;
    Ok(d)
}

/// One environment (see `hvacrl.Office7Env`, which wraps it).
#[pyclass(module = "hvacrl._hvacrl")]
pub struct Core {
    world: Arc<World>,
    slot: Slot,
}

#[pymethods]
impl Core {
    #[new]
    #[pyo3(signature = (task=None, days=None, mask=None, config=None, data=None))]
    fn new(
        task: Option<String>,
        days: Option<Bound<'_, PyAny>>,
        mask: Option<String>,
        config: Option<Bound<'_, PyAny>>,
        data: Option<PathBuf>,
    ) -> PyResult<Core> {
        let world = World::shared(task, days, mask, config, data)?;
        let slot = Slot::new(&world, entropy()).map_err(errors::sim)?;
        Ok(Core { world, slot })
    }

    /// Start an episode; returns the first observation. `day` (YYYY-MM-DD) or one drawn
    /// from the pool; `seed` as `hvacrl sim --seed`.
    #[pyo3(signature = (seed=None, day=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<Bound<'py, PyAny>>,
        day: Option<&str>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let seed = seed_of(seed.as_ref())?;
        let day = day.map(|d| self.world.day_index(d)).transpose()?;
        self.slot
            .reset(&self.world, seed, day)
            .map_err(errors::sim)?;
        Ok(PyArray1::from_slice(py, self.slot.env.obs()))
    }

    /// One control step: `(obs, reward, terminated, truncated, info)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let a = crate::actions::one(action)?;
        let out = self.slot.step(a).map_err(errors::sim)?;
        let info = info_dict(py, &self.world, self.slot.day, &out.info)?;
        let obs = PyArray1::from_slice(py, &out.obs);
        (
            obs,
            out.reward,
            out.done && !out.truncated,
            out.truncated,
            info,
        )
            .into_pyobject(py)
    }

    /// The feasible levels of the current state: 28 booleans, FCU_1's levels 0..3 first.
    fn action_masks<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<bool>>> {
        let m = self
            .world
            .masks(std::slice::from_ref(self.slot.env.obs()))?;
        let mut flat = [false; N_ZONES * N_LEVELS];
        write_flat(m[0], &mut flat);
        Ok(PyArray1::from_slice(py, &flat))
    }

    /// The same as 16,384 booleans over the joint actions (for a `Discrete` wrapper).
    fn action_masks_joint<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<bool>>> {
        let m = self
            .world
            .masks(std::slice::from_ref(self.slot.env.obs()))?;
        let mut joint = vec![false; N_ACTIONS];
        write_joint(m[0], &mut joint);
        Ok(PyArray1::from_vec(py, joint))
    }

    /// The masks of many observations (`(n, OBS_DIM)` float32): `(n, 28)` booleans.
    fn masks_for<'py>(
        &self,
        py: Python<'py>,
        states: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray2<bool>>> {
        let shape = states.shape();
        if shape[1] != OBS_DIM {
            return Err(errors::value(format!(
                "states: shape ({}, {}), expected (n, {OBS_DIM})",
                shape[0], shape[1]
            )));
        }
        let s = states.as_array();
        let windows: Vec<ObsWindow> = s
            .rows()
            .into_iter()
            .map(|r| std::array::from_fn(|k| r[k]))
            .collect();
        let world = self.world.clone();
        let masks = py.detach(|| world.masks(&windows))?;
        flat_masks(py, &masks)
    }

    /// What the recorded operators did in the coming step (7 levels), as
    /// `hvacrl sim --policy record` applies it.
    fn record_action<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let levels = self.slot.record_action().levels().map(i64::from);
        PyArray1::from_slice(py, &levels)
    }

    /// The current observation.
    fn obs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        PyArray1::from_slice(py, self.slot.env.obs())
    }

    /// The running episode's day (YYYY-MM-DD).
    #[getter]
    fn day(&self) -> String {
        self.world.library.day(self.slot.day).date.to_string()
    }

    /// Minute of the day now.
    #[getter]
    fn minute(&self) -> u32 {
        self.slot.env.minute_of_day()
    }

    /// Control steps taken in this episode.
    #[getter]
    fn step_index(&self) -> u32 {
        self.slot.env.step_index()
    }

    /// Control steps per episode.
    #[getter]
    fn steps_per_episode(&self) -> u32 {
        self.slot.env.steps_per_episode()
    }

    /// Minutes per control step.
    #[getter]
    fn control_step_min(&self) -> usize {
        self.slot.env.control_step_min()
    }

    /// The days episodes are drawn from.
    #[getter]
    fn pool(&self) -> Vec<String> {
        let dates = self.world.dates();
        self.world.pool.iter().map(|&i| dates[i].clone()).collect()
    }

    /// Every day of the record, in order.
    #[getter]
    fn dates(&self) -> Vec<String> {
        self.world.dates()
    }

    /// The training and the held-out days of the configuration.
    #[getter]
    fn split(&self) -> (Vec<String>, Vec<String>) {
        let dates = self.world.dates();
        let pick = |v: &[usize]| v.iter().map(|&i| dates[i].clone()).collect();
        (
            pick(self.world.library.train()),
            pick(self.world.library.heldout()),
        )
    }

    /// The effective configuration's reward: (task preset, lambda_P, energy term).
    #[getter]
    fn task(&self) -> (String, f64, String) {
        let c = &self.world.cfg;
        (
            c.task.preset.clone(),
            c.reward.lambda_p,
            c.reward.energy.describe().to_string(),
        )
    }

    /// The mask source's config name (`[mask_service] source`).
    #[getter]
    fn mask_source(&self) -> String {
        self.world.cfg.mask_service.source.name().to_string()
    }
}
