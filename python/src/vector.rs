//! `hvacrl._hvacrl.VecCore`: `n` environments stepped in Rust across cores (a team of
//! spinning threads, `hvacrl_sim::team`) with the GIL released, the engine under `hvacrl.VectorEnv`.
//!
//! The results are written into NumPy arrays allocated once, which Python reads: a step
//! makes no Python object per environment. Episodes that end are reset on the next step
//! (Gymnasium's "next step" autoreset): that step ignores the environment's action and
//! returns the new episode's first observation with reward 0.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::Arc;

use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
use hvacrl_schema::{JointAction, Mask, Rng, N_ZONES};
use hvacrl_sim::env::StepOut;
use hvacrl_sim::throughput::{round_robin, sim_throughput, Workload};
use hvacrl_sim::SimError;
use numpy::ndarray::{Array1, Array2};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::env::{entropy, flat_masks, seed_of};
use crate::errors;
use crate::slot::Slot;
use crate::world::World;
use hvacrl_sim::team::{panic_message, Cells, Padded, Team};

/// The arrays a step writes: Rust's memory, allocated once and never reallocated, which
/// Python sees through NumPy views whose base object is the `VecCore` (so the memory
/// outlives every view). Writing them needs no borrow bookkeeping per array and step; see
/// [`for_each_env`] for what a Python thread that reads them meanwhile sees.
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

/// Environment `i`'s one-number results. The arrays of these hold all n environments in
/// a cache line or two, so the threads do not write them there (each write would take the
/// line from the other thread): each environment's go to a line of its own, and the caller
/// copies them into the arrays after the step ([`Storage::set_scalars`]).
#[derive(Clone, Copy, Default)]
struct Scalars {
    reward: f64,
    terminated: bool,
    truncated: bool,
    minute: i64,
    day: i64,
}

impl Storage {
    /// Write the scalars into the arrays. Written through raw pointers, never read: Python
    /// can put any byte into the arrays' memory (a `bool` 2 through a `uint8` view), which
    /// no Rust reference may point at.
    fn set_scalars(&mut self, scalars: &[Padded<Scalars>]) {
        assert_eq!(
            scalars.len(),
            self.rewards.len(),
            "scalars for every environment"
        );
        let (reward, terminated, truncated, minute, day) = (
            self.rewards.as_mut_ptr(),
            self.terminated.as_mut_ptr(),
            self.truncated.as_mut_ptr(),
            self.minute.as_mut_ptr(),
            self.day.as_mut_ptr(),
        );
        for (i, s) in scalars.iter().enumerate() {
            // SAFETY: every array has one element per environment (`Storage::new`), `i` is
            // in bounds (checked above), and `&mut self` excludes any other Rust access.
            unsafe {
                reward.add(i).write(s.reward);
                terminated.add(i).write(s.terminated);
                truncated.add(i).write(s.truncated);
                minute.add(i).write(s.minute);
                day.add(i).write(s.day);
            }
        }
    }
}

/// Environment `i`'s rows of the arrays (the rows of different environments share a cache
/// line only at their ends) and its scalars.
struct Row<'a> {
    obs: &'a mut [f32],
    ppd: &'a mut [f64],
    abs_pmv: &'a mut [f64],
    temp: &'a mut [f64],
    power: &'a mut [f64],
    scalars: &'a mut Scalars,
}

impl Row<'_> {
    fn stepped(&mut self, s: &StepOut, day: usize) {
        self.obs.copy_from_slice(&s.obs);
        let i = &s.info;
        for z in 0..N_ZONES {
            self.ppd[z] = i.zone_ppd[z];
            self.abs_pmv[z] = i.zone_pmv[z].abs();
            self.temp[z] = i.zone_temps_c[z];
        }
        self.power
            .copy_from_slice(&[i.fan_kw, i.pump_kw, i.plant_kw, i.total_kw]);
        *self.scalars = Scalars {
            reward: s.reward,
            terminated: s.done && !s.truncated,
            truncated: s.truncated,
            minute: i64::from(i.minute),
            day: day as i64,
        };
    }

    /// A new episode's first observation: reward 0, no comfort or power yet.
    fn reset(&mut self, slot: &Slot) {
        self.obs.copy_from_slice(slot.env.obs());
        self.ppd.fill(0.0);
        self.abs_pmv.fill(0.0);
        self.temp.copy_from_slice(slot.env.building().temps());
        self.power.fill(0.0);
        *self.scalars = Scalars {
            minute: i64::from(slot.env.minute_of_day()),
            day: slot.day as i64,
            ..Scalars::default()
        };
    }
}

/// Raw access to the row arrays of [`Storage`] and the scalars by environment: each
/// environment's are written by the one thread that steps it.
struct Rows {
    obs: *mut f32,
    ppd: *mut f64,
    abs_pmv: *mut f64,
    temp: *mut f64,
    power: *mut f64,
    scalars: *mut Padded<Scalars>,
    n: usize,
}

// SAFETY: threads get disjoint rows (one environment each, see `Rows::row`).
unsafe impl Sync for Rows {}

impl Rows {
    fn new(st: &mut Storage, scalars: &mut [Padded<Scalars>]) -> Rows {
        let n = st.rewards.len();
        assert_eq!(
            scalars.len(),
            n,
            "scalars of {} environments for {n}",
            scalars.len()
        );
        Rows {
            obs: st.obs.as_mut_ptr(),
            ppd: st.ppd.as_mut_ptr(),
            abs_pmv: st.abs_pmv.as_mut_ptr(),
            temp: st.zone_temp_c.as_mut_ptr(),
            power: st.power_kw.as_mut_ptr(),
            scalars: scalars.as_mut_ptr(),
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
                ppd: rows(self.ppd.add(i * N_ZONES), N_ZONES),
                abs_pmv: rows(self.abs_pmv.add(i * N_ZONES), N_ZONES),
                temp: rows(self.temp.add(i * N_ZONES), N_ZONES),
                power: rows(self.power.add(i * 4), 4),
                scalars: &mut (*self.scalars.add(i)).0,
            }
        }
    }
}

/// Most copies `VecCore::rust_steps_per_s` runs at once (a thread each).
const MAX_BENCH_COPIES: usize = 256;

/// The results tuple `(obs, rewards, terminated, truncated, info)` of `arrays`, in the
/// order of [`Storage`]'s fields.
fn results<'py>(py: Python<'py>, arrays: [Bound<'py, PyAny>; 10]) -> PyResult<Bound<'py, PyAny>> {
    let [obs, rewards, terminated, truncated, ppd, abs_pmv, temp, power, minute, day] = arrays;
    let info = PyDict::new(py);
    info.set_item("ppd", ppd)?;
    info.set_item("abs_pmv", abs_pmv)?;
    info.set_item("zone_temp_c", temp)?;
    info.set_item("power_kw", power)?;
    info.set_item("minute", minute)?;
    info.set_item("day", day)?;
    Ok((obs, rewards, terminated, truncated, info)
        .into_pyobject(py)?
        .into_any())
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
/// of `storage`. An environment whose `f` fails (or panics) is left in whatever state the
/// failure left it, so it is marked to start a new episode on the next step.
///
/// The writes happen with the GIL released. A Python thread that reads the arrays while
/// another steps the environment sees some rows old and some new, as with any NumPy array
/// an extension fills without the GIL; hvacrl's own classes never do.
fn for_each_env<F>(team: &mut Team, envs: &mut Envs, storage: &mut Storage, f: F) -> PyResult<()>
where
    F: Fn(usize, &mut Slot, &mut Row<'_>) -> Result<(), SimError> + Sync,
{
    let n = envs.slots.len();
    let slots = Cells::new(&mut envs.slots);
    let rows = Rows::new(storage, &mut envs.scalars);
    let job = |i: usize| {
        // SAFETY: the team hands out each index once per run, and `storage` and `scalars`
        // are borrowed mutably for the whole run.
        let (slot, mut row) = unsafe { (slots.get(i), rows.row(i)) };
        let failure = match catch_unwind(AssertUnwindSafe(|| f(i, &mut *slot, &mut row))) {
            Ok(Ok(())) => return Ok(()),
            Ok(Err(e)) => format!("environment {i}: {}", errors::chain(&e)),
            Err(p) => format!("environment {i} panicked: {}", panic_message(p)),
        };
        slot.running = false;
        Err(failure)
    };
    let done = team.run(n, &job).map_err(errors::value);
    storage.set_scalars(&envs.scalars);
    done
}

/// The environments, and their scalars (see [`Scalars`]).
struct Envs {
    slots: Vec<Slot>,
    scalars: Vec<Padded<Scalars>>,
}

/// The memory of the arrays a step writes, a Python object of its own: the NumPy views'
/// base. Were the base the `VecCore`, whose cached tuple holds the views, the two would be
/// a reference cycle that Python's collector cannot see (NumPy arrays do not show it their
/// base), and neither, nor the team's threads, would ever be freed.
#[pyclass(module = "hvacrl._hvacrl")]
struct Buffers {
    storage: Storage,
}

#[pyclass(module = "hvacrl._hvacrl")]
pub struct VecCore {
    world: Arc<World>,
    envs: Envs,
    buffers: Py<Buffers>,
    team: Team,
    /// The tuple `buffers` made (views of `Buffers`' storage), which `step` returns.
    views: Option<Py<PyAny>>,
    /// Whether `reset` has run (`step` before it is refused, as Gymnasium's envs refuse it).
    reset_done: bool,
    /// The step's actions (kept to reuse the allocation).
    actions: Vec<JointAction>,
}

#[pymethods]
impl VecCore {
    #[new]
    #[pyo3(signature = (n, task=None, days=None, mask=None, config=None, data=None))]
    fn new(
        py: Python<'_>,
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
        let spin = hvacrl_sim::team::spin_from_env().map_err(errors::value)?;
        let world = World::shared(task, days, mask, config, data)?;
        let base = entropy();
        let slots = (0..n)
            .map(|i| Slot::new(&world, base.wrapping_add(i as u64)))
            .collect::<Result<Vec<_>, SimError>>()
            .map_err(errors::sim)?;
        Ok(VecCore {
            world,
            envs: Envs {
                slots,
                scalars: (0..n).map(|_| Padded(Scalars::default())).collect(),
            },
            buffers: Py::new(
                py,
                Buffers {
                    storage: Storage::new(n),
                },
            )?,
            team: Team::new(threads_for(n), spin),
            views: None,
            reset_done: false,
            actions: Vec::with_capacity(n),
        })
    }

    /// Number of environments.
    fn __len__(&self) -> usize {
        self.envs.slots.len()
    }

    /// The arrays every step writes: `(obs, rewards, terminated, truncated, info)`, `info`
    /// a dict of arrays (`ppd`, `abs_pmv`, `zone_temp_c`: (n, 7); `power_kw`: (n, 4) fans,
    /// pump, plant, total; `minute`, `day`: (n,), `day` an index into `dates`). The next
    /// step overwrites them.
    fn buffers<'py>(this: Bound<'py, Self>) -> PyResult<Bound<'py, PyAny>> {
        let py = this.py();
        let me = this.try_borrow()?;
        if let Some(v) = &me.views {
            return Ok(v.bind(py).clone());
        }
        let owner = me.buffers.bind(py);
        let held = owner.try_borrow()?;
        let st = &held.storage;
        let base = || owner.clone().into_any();
        // SAFETY: the views' base is the `Buffers` object that owns the memory, so the
        // memory outlives them, and its arrays are never reallocated (only their elements
        // are written).
        let arrays = unsafe {
            [
                PyArray2::borrow_from_array(&st.obs, base()).into_any(),
                PyArray1::borrow_from_array(&st.rewards, base()).into_any(),
                PyArray1::borrow_from_array(&st.terminated, base()).into_any(),
                PyArray1::borrow_from_array(&st.truncated, base()).into_any(),
                PyArray2::borrow_from_array(&st.ppd, base()).into_any(),
                PyArray2::borrow_from_array(&st.abs_pmv, base()).into_any(),
                PyArray2::borrow_from_array(&st.zone_temp_c, base()).into_any(),
                PyArray2::borrow_from_array(&st.power_kw, base()).into_any(),
                PyArray1::borrow_from_array(&st.minute, base()).into_any(),
                PyArray1::borrow_from_array(&st.day, base()).into_any(),
            ]
        };
        let views = results(py, arrays)?;
        drop(held);
        drop(me);
        this.try_borrow_mut()?.views = Some(views.clone().unbind());
        Ok(views)
    }

    /// What [`buffers`](Self::buffers) holds, copied into new arrays. The scalars come from
    /// Rust's own copy of them, which Python cannot write (see [`Storage::set_scalars`]).
    fn copies<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let held = self.buffers.bind(py).try_borrow()?;
        let (st, sc) = (&held.storage, &self.envs.scalars);
        results(
            py,
            [
                PyArray2::from_array(py, &st.obs).into_any(),
                PyArray1::from_iter(py, sc.iter().map(|s| s.0.reward)).into_any(),
                PyArray1::from_iter(py, sc.iter().map(|s| s.0.terminated)).into_any(),
                PyArray1::from_iter(py, sc.iter().map(|s| s.0.truncated)).into_any(),
                PyArray2::from_array(py, &st.ppd).into_any(),
                PyArray2::from_array(py, &st.abs_pmv).into_any(),
                PyArray2::from_array(py, &st.zone_temp_c).into_any(),
                PyArray2::from_array(py, &st.power_kw).into_any(),
                PyArray1::from_iter(py, sc.iter().map(|s| s.0.minute)).into_any(),
                PyArray1::from_iter(py, sc.iter().map(|s| s.0.day)).into_any(),
            ],
        )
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
        let mut held = self.buffers.bind(py).try_borrow_mut()?;
        let (team, envs, storage) = (&mut self.team, &mut self.envs, &mut held.storage);
        py.detach(|| {
            for_each_env(team, envs, storage, |i, slot, row| {
                slot.reset(&world, seed.map(|s| s.wrapping_add(i as u64)), day)?;
                row.reset(slot);
                Ok(())
            })
        })?;
        self.reset_done = true;
        Ok(())
    }

    /// Step every environment with its row of `actions` ((n, 7) fan levels); the results
    /// are in the buffers, whose tuple (`buffers()`) it returns, or with `copy` in new
    /// arrays (`copies()`).
    #[pyo3(signature = (actions, copy=false))]
    fn step<'py>(
        this: Bound<'py, Self>,
        actions: &Bound<'py, PyAny>,
        copy: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let py = this.py();
        if copy {
            let mut me = this.try_borrow_mut()?;
            me.step_inner(py, actions)?;
            return me.copies(py);
        }
        // `try_`: another Python thread stepping this env meanwhile gets an exception.
        let views = this
            .try_borrow()?
            .views
            .as_ref()
            .map(|v| v.bind(py).clone());
        let views = match views {
            Some(v) => v,
            None => Self::buffers(this.clone())?,
        };
        this.try_borrow_mut()?.step_inner(py, actions)?;
        Ok(views)
    }

    /// The feasible levels of every environment's state: (n, 28) booleans.
    fn action_masks<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<bool>>> {
        let windows: Vec<ObsWindow> = self.envs.slots.iter().map(|s| *s.env.obs()).collect();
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
        self.envs.slots[0].env.steps_per_episode()
    }

    /// The benchmark's Rust reference (`examples/bench.py`): control steps/s of one
    /// environment of this configuration stepped by a Rust loop with no Python in it,
    /// uniformly random joint actions drawn beforehand on `episodes` training days; the
    /// code of `hvacrl bench sim` (its random workload), run in this process with the GIL
    /// released, on the calling thread (as the vector env's own share of a step runs on
    /// it). With `copies` > 1, that many run at once, one thread each: the mean of their
    /// rates (with `slowest`, the slowest's). With `envs` > 1, each copy steps that many
    /// environments in turn, sharing their solved hydraulic states
    /// (`hvacrl_sim::throughput::round_robin`): a vector env's threads without the vector
    /// env. A vector env's step waits for its slowest thread, so the slowest copy's rate is
    /// the most its steps could reach per core.
    #[pyo3(signature = (episodes=200, copies=1, envs=1, slowest=false))]
    fn rust_steps_per_s(
        &self,
        py: Python<'_>,
        episodes: u32,
        copies: usize,
        envs: usize,
        slowest: bool,
    ) -> PyResult<f64> {
        if episodes == 0 || !(1..=MAX_BENCH_COPIES).contains(&copies) || envs == 0 {
            return Err(errors::value(format!(
                "episodes = {episodes}, copies = {copies}, envs = {envs}: expected at least \
                 one episode, 1..={MAX_BENCH_COPIES} copies and at least one environment"
            )));
        }
        let world = &*self.world;
        let one = || {
            let rate = if envs == 1 {
                sim_throughput(
                    &world.cfg,
                    world.library.clone(),
                    Workload::Random,
                    episodes,
                    0,
                )
                .map(|b| b.control_steps_per_s)
            } else {
                round_robin(&world.cfg, world.library.clone(), episodes, envs, 0)
            };
            rate.map_err(|e| errors::chain(&e))
        };
        if copies == 1 {
            return py.detach(one).map_err(errors::value);
        }
        let rates = py
            .detach(|| {
                std::thread::scope(|s| {
                    let runs = (0..copies)
                        .map(|_| std::thread::Builder::new().spawn_scoped(s, one))
                        .collect::<Result<Vec<_>, _>>()
                        .map_err(|e| format!("copies = {copies}: cannot start its threads: {e}"))?;
                    runs.into_iter()
                        .map(|r| {
                            r.join()
                                .unwrap_or_else(|_| Err("a benchmark thread panicked".into()))
                        })
                        .collect::<Result<Vec<f64>, String>>()
                })
            })
            .map_err(errors::value)?;
        Ok(if slowest {
            rates.iter().copied().fold(f64::INFINITY, f64::min)
        } else {
            rates.iter().sum::<f64>() / rates.len() as f64
        })
    }

    /// The benchmark's vector env without Python: `rounds` steps of every environment by
    /// a Rust loop, on the same team and code as `step`, with the GIL released and
    /// uniformly random joint actions drawn beforehand (seed `seed`); control steps per
    /// second, all environments together. The environments go on from where they were.
    #[pyo3(signature = (rounds=3000, seed=0))]
    fn rust_loop_steps_per_s(&mut self, py: Python<'_>, rounds: usize, seed: u64) -> PyResult<f64> {
        if !self.reset_done {
            return Err(errors::sim(SimError::NotReset));
        }
        let n = self.envs.slots.len();
        let Some(total) = rounds.checked_mul(n).filter(|&t| t > 0 && t <= 1 << 26) else {
            return Err(errors::value(format!(
                "rounds = {rounds}: expected 1 to {} rounds of {n} environments",
                (1usize << 26) / n
            )));
        };
        let mut rng = Rng::seed_from_u64(seed);
        let plan: Vec<JointAction> = (0..total).map(|_| Mask::FULL.sample(&mut rng)).collect();
        let world = &*self.world;
        let mut held = self.buffers.bind(py).try_borrow_mut()?;
        let (team, envs, storage) = (&mut self.team, &mut self.envs, &mut held.storage);
        let secs = py.detach(|| -> PyResult<f64> {
            let start = std::time::Instant::now();
            for acts in plan.chunks_exact(n) {
                step_all(team, envs, storage, world, acts)?;
            }
            Ok(start.elapsed().as_secs_f64())
        })?;
        Ok(total as f64 / secs)
    }

    /// Threads the environments are stepped on, the caller's included.
    #[getter]
    fn threads(&self) -> usize {
        self.team.threads()
    }
}

impl VecCore {
    fn step_inner(&mut self, py: Python<'_>, actions: &Bound<'_, PyAny>) -> PyResult<()> {
        if !self.reset_done {
            return Err(errors::sim(SimError::NotReset));
        }
        crate::actions::batch(actions, self.envs.slots.len(), &mut self.actions)?;
        let (world, acts) = (&*self.world, &self.actions);
        let mut held = self.buffers.bind(py).try_borrow_mut()?;
        let (team, envs, storage) = (&mut self.team, &mut self.envs, &mut held.storage);
        py.detach(|| step_all(team, envs, storage, world, acts))
    }
}

/// One step of every environment with its action (`acts[i]`); an environment whose episode
/// has ended starts a new one instead (Gymnasium's next-step autoreset).
fn step_all(
    team: &mut Team,
    envs: &mut Envs,
    storage: &mut Storage,
    world: &World,
    acts: &[JointAction],
) -> PyResult<()> {
    for_each_env(team, envs, storage, |i, slot, row| {
        if slot.running {
            let out = slot.step(acts[i])?;
            row.stepped(&out, slot.day);
        } else {
            slot.reset(world, None, None)?;
            row.reset(slot);
        }
        Ok(())
    })
}
