//! `hvacrl._hvacrl.VecCore`: `n` environments stepped in Rust across cores (a team of
//! spinning threads, `team.rs`) with the GIL released, the engine under `hvacrl.VectorEnv`.
//!
//! The results are written into NumPy arrays allocated once, which Python reads: a step
//! makes no Python object per environment. Episodes that end are reset on the next step
//! (Gymnasium's "next step" autoreset): that step ignores the environment's action and
//! returns the new episode's first observation with reward 0.

use std::path::PathBuf;
use std::sync::Arc;

use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
use hvacrl_schema::{JointAction, N_ZONES};
use hvacrl_sim::env::StepOut;
use hvacrl_sim::SimError;
use numpy::ndarray::{Array1, Array2};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::env::{entropy, flat_masks, seed_of};
use crate::errors;
use crate::slot::Slot;
use crate::team::{Cells, Team};
use crate::world::World;

/// The arrays a step writes: Rust's memory, allocated once and never reallocated, which
/// Python sees through NumPy views whose base object is the `VecCore` (so the memory
/// outlives every view). Rust writes them only while it holds the GIL, so no Python code
/// reads them half-written; writing needs no borrow bookkeeping per array and step.
struct Storage {
    obs: Array2<f32>,
    rewards: Array1<f64>,
    terminated: Array1<bool>,
    truncated: Array1<bool>,
    ppd: Array2<f64>,
    abs_pmv: Array2<f64>,
    zone_temp_c: Array2<f64>,
    power_kw: Array2<f64>,
    minute: Array1<i64>,
    day: Array1<i64>,
}

impl Storage {
    fn new(n: usize) -> Storage {
        Storage {
            obs: Array2::zeros((n, OBS_DIM)),
            rewards: Array1::zeros(n),
            terminated: Array1::from_elem(n, false),
            truncated: Array1::from_elem(n, false),
            ppd: Array2::zeros((n, N_ZONES)),
            abs_pmv: Array2::zeros((n, N_ZONES)),
            zone_temp_c: Array2::zeros((n, N_ZONES)),
            power_kw: Array2::zeros((n, 4)),
            minute: Array1::zeros(n),
            day: Array1::zeros(n),
        }
    }
}

/// Environment `i`'s rows of the arrays.
struct Row<'a> {
    obs: &'a mut [f32],
    reward: &'a mut f64,
    terminated: &'a mut bool,
    truncated: &'a mut bool,
    ppd: &'a mut [f64],
    abs_pmv: &'a mut [f64],
    temp: &'a mut [f64],
    power: &'a mut [f64],
    minute: &'a mut i64,
    day: &'a mut i64,
}

impl Row<'_> {
    fn stepped(&mut self, s: &StepOut, day: usize) {
        self.obs.copy_from_slice(&s.obs);
        *self.reward = s.reward;
        *self.terminated = s.done && !s.truncated;
        *self.truncated = s.truncated;
        let i = &s.info;
        for z in 0..N_ZONES {
            self.ppd[z] = i.zone_ppd[z];
            self.abs_pmv[z] = i.zone_pmv[z].abs();
            self.temp[z] = i.zone_temps_c[z];
        }
        self.power
            .copy_from_slice(&[i.fan_kw, i.pump_kw, i.plant_kw, i.total_kw]);
        *self.minute = i64::from(i.minute);
        *self.day = day as i64;
    }

    /// A new episode's first observation: reward 0, no comfort or power yet.
    fn reset(&mut self, slot: &Slot) {
        self.obs.copy_from_slice(slot.env.obs());
        *self.reward = 0.0;
        *self.terminated = false;
        *self.truncated = false;
        self.ppd.fill(0.0);
        self.abs_pmv.fill(0.0);
        self.temp.copy_from_slice(slot.env.building().temps());
        self.power.fill(0.0);
        *self.minute = i64::from(slot.env.minute_of_day());
        *self.day = slot.day as i64;
    }
}

/// Raw access to the arrays of [`Storage`] by environment: each environment's rows are
/// written by the one thread that steps it.
struct Rows {
    obs: *mut f32,
    reward: *mut f64,
    terminated: *mut bool,
    truncated: *mut bool,
    ppd: *mut f64,
    abs_pmv: *mut f64,
    temp: *mut f64,
    power: *mut f64,
    minute: *mut i64,
    day: *mut i64,
    n: usize,
}

// SAFETY: threads get disjoint rows (one environment each, see `Rows::row`).
unsafe impl Sync for Rows {}

impl Rows {
    fn new(st: &mut Storage) -> Rows {
        let n = st.rewards.len();
        Rows {
            obs: st.obs.as_mut_ptr(),
            reward: st.rewards.as_mut_ptr(),
            terminated: st.terminated.as_mut_ptr(),
            truncated: st.truncated.as_mut_ptr(),
            ppd: st.ppd.as_mut_ptr(),
            abs_pmv: st.abs_pmv.as_mut_ptr(),
            temp: st.zone_temp_c.as_mut_ptr(),
            power: st.power_kw.as_mut_ptr(),
            minute: st.minute.as_mut_ptr(),
            day: st.day.as_mut_ptr(),
            n,
        }
    }

    /// Environment `i`'s rows.
    ///
    /// # Safety
    /// No other reference to row `i` may be live (one call per index and step), and the
    /// storage must outlive the row and not be touched otherwise meanwhile.
    #[allow(clippy::mut_from_ref)]
    unsafe fn row(&self, i: usize) -> Row<'_> {
        assert!(i < self.n, "row {i} of {}", self.n);
        // SAFETY: every array has `n` rows of the widths below in standard layout
        // (`Storage::new`), row `i` is in bounds, and unaliased by the caller's contract.
        unsafe {
            use std::slice::from_raw_parts_mut as rows;
            Row {
                obs: rows(self.obs.add(i * OBS_DIM), OBS_DIM),
                reward: &mut *self.reward.add(i),
                terminated: &mut *self.terminated.add(i),
                truncated: &mut *self.truncated.add(i),
                ppd: rows(self.ppd.add(i * N_ZONES), N_ZONES),
                abs_pmv: rows(self.abs_pmv.add(i * N_ZONES), N_ZONES),
                temp: rows(self.temp.add(i * N_ZONES), N_ZONES),
                power: rows(self.power.add(i * 4), 4),
                minute: &mut *self.minute.add(i),
                day: &mut *self.day.add(i),
            }
        }
    }
}

/// Threads a vector env steps on: `RAYON_NUM_THREADS` (the same knob as the rest of
/// hvacrl), else every core; never more than the environments.
fn threads_for(n: usize) -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&t| t > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |t| t.get()))
        .min(n)
        .max(1)
}

/// Run `f(i, slot, row)` for every environment `i` on `team`, each writing its own rows
/// of `storage`.
///
/// The writes happen with the GIL released. A Python thread that reads the arrays while
/// another steps the environment sees some rows old and some new, as with any NumPy array
/// an extension fills without the GIL; hvacrl's own classes never do.
fn for_each_env<F>(team: &Team, slots: &mut [Slot], storage: &mut Storage, f: F) -> PyResult<()>
where
    F: Fn(usize, &mut Slot, &mut Row<'_>) -> Result<(), SimError> + Sync,
{
    let n = slots.len();
    let slots = Cells::new(slots);
    let rows = Rows::new(storage);
    let job = |i: usize| {
        // SAFETY: the team hands out each index once per run, and `storage` is borrowed
        // mutably for the whole run.
        let (slot, mut row) = unsafe { (slots.get(i), rows.row(i)) };
        f(i, slot, &mut row).map_err(|e| format!("environment {i}: {}", errors::chain(&e)))
    };
    team.run(n, &job).map_err(errors::value)
}

#[pyclass(module = "hvacrl._hvacrl")]
pub struct VecCore {
    world: Arc<World>,
    slots: Vec<Slot>,
    storage: Storage,
    team: Team,
    /// The tuple `buffers` made (views of `storage`), which `step` returns.
    views: Option<Py<PyAny>>,
}

#[pymethods]
impl VecCore {
    #[new]
    #[pyo3(signature = (n, task=None, days=None, mask=None, config=None, data=None))]
    fn new(
        n: usize,
        task: Option<String>,
        days: Option<Bound<'_, PyAny>>,
        mask: Option<String>,
        config: Option<Bound<'_, PyAny>>,
        data: Option<PathBuf>,
    ) -> PyResult<VecCore> {
        if n == 0 {
            return Err(errors::value(
                "n = 0: a vector environment needs at least one environment",
            ));
        }
        let world = World::shared(task, days, mask, config, data)?;
        let base = entropy();
        let slots = (0..n)
            .map(|i| Slot::new(&world, base.wrapping_add(i as u64)))
            .collect::<Result<Vec<_>, SimError>>()
            .map_err(errors::sim)?;
        Ok(VecCore {
            world,
            slots,
            storage: Storage::new(n),
            team: Team::new(threads_for(n)),
            views: None,
        })
    }

    /// Number of environments.
    fn __len__(&self) -> usize {
        self.slots.len()
    }

    /// The arrays every step writes: `(obs, rewards, terminated, truncated, info)`, `info`
    /// a dict of arrays (`ppd`, `abs_pmv`, `zone_temp_c`: (n, 7); `power_kw`: (n, 4) fans,
    /// pump, plant, total; `minute`, `day`: (n,), `day` an index into `dates`).
    fn buffers<'py>(this: Bound<'py, Self>) -> PyResult<Bound<'py, PyAny>> {
        let py = this.py();
        if let Some(v) = &this.borrow().views {
            return Ok(v.bind(py).clone());
        }
        let me = this.borrow();
        let st = &me.storage;
        let base = || this.clone().into_any();
        // SAFETY: the views' base is this object, so the memory outlives them, and the
        // arrays of `storage` are never reallocated (only their elements are written).
        let (obs, rewards, terminated, truncated, ppd, abs_pmv, temp, power, minute, day) = unsafe {
            (
                PyArray2::borrow_from_array(&st.obs, base()),
                PyArray1::borrow_from_array(&st.rewards, base()),
                PyArray1::borrow_from_array(&st.terminated, base()),
                PyArray1::borrow_from_array(&st.truncated, base()),
                PyArray2::borrow_from_array(&st.ppd, base()),
                PyArray2::borrow_from_array(&st.abs_pmv, base()),
                PyArray2::borrow_from_array(&st.zone_temp_c, base()),
                PyArray2::borrow_from_array(&st.power_kw, base()),
                PyArray1::borrow_from_array(&st.minute, base()),
                PyArray1::borrow_from_array(&st.day, base()),
            )
        };
        let info = PyDict::new(py);
        info.set_item("ppd", ppd)?;
        info.set_item("abs_pmv", abs_pmv)?;
        info.set_item("zone_temp_c", temp)?;
        info.set_item("power_kw", power)?;
        info.set_item("minute", minute)?;
        info.set_item("day", day)?;
        let views = (obs, rewards, terminated, truncated, info)
            .into_pyobject(py)?
            .into_any();
        drop(me);
        this.borrow_mut().views = Some(views.clone().unbind());
        Ok(views)
    }

    /// Reset every environment: environment `i` with seed `seed + i` (Gymnasium's
    /// convention) or from its own stream, on `day` or drawn from the pool.
    #[pyo3(signature = (seed=None, day=None))]
    fn reset(
        &mut self,
        py: Python<'_>,
        seed: Option<Bound<'_, PyAny>>,
        day: Option<&str>,
    ) -> PyResult<()> {
        let seed = seed_of(seed.as_ref())?;
        let day = day.map(|d| self.world.day_index(d)).transpose()?;
        let world = self.world.clone();
        let (team, slots, storage) = (&self.team, &mut self.slots, &mut self.storage);
        py.detach(|| {
            for_each_env(team, slots, storage, |i, slot, row| {
                slot.reset(&world, seed.map(|s| s.wrapping_add(i as u64)), day)?;
                row.reset(slot);
                Ok(())
            })
        })
    }

    /// Step every environment with its row of `actions` ((n, 7) fan levels); results in
    /// the buffers, whose tuple (`buffers()`) it returns.
    fn step(this: Bound<'_, Self>, actions: &Bound<'_, PyAny>) -> PyResult<Py<PyAny>> {
        let py = this.py();
        let views = match &this.borrow().views {
            Some(v) => v.clone_ref(py),
            None => Self::buffers(this.clone())?.unbind(),
        };
        this.borrow_mut().step_inner(py, actions)?;
        Ok(views)
    }

    /// The feasible levels of every environment's state: (n, 28) booleans.
    fn action_masks<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<bool>>> {
        let windows: Vec<ObsWindow> = self.slots.iter().map(|s| *s.env.obs()).collect();
        let world = self.world.clone();
        let masks = py.detach(|| world.masks(&windows))?;
        flat_masks(py, &masks)
    }

    /// Every day of the record, in order (what `info["day"]` indexes).
    #[getter]
    fn dates(&self) -> Vec<String> {
        self.world.dates()
    }

    /// Control steps per episode.
    #[getter]
    fn steps_per_episode(&self) -> u32 {
        self.slots[0].env.steps_per_episode()
    }

    /// Threads the environments are stepped on, the caller's included.
    #[getter]
    fn threads(&self) -> usize {
        self.team.threads()
    }
}

impl VecCore {
    fn step_inner(&mut self, py: Python<'_>, actions: &Bound<'_, PyAny>) -> PyResult<()> {
        let acts: Vec<JointAction> = crate::actions::batch(actions, self.slots.len())?;
        let world = self.world.clone();
        let (team, slots, storage) = (&self.team, &mut self.slots, &mut self.storage);
        py.detach(|| {
            for_each_env(team, slots, storage, |i, slot, row| {
                if slot.running {
                    let out = slot.step(acts[i])?;
                    row.stepped(&out, slot.day);
                } else {
                    slot.reset(&world, None, None)?;
                    row.reset(slot);
                }
                Ok(())
            })
        })
    }
}
