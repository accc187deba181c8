//! The control environment: one recorded day per episode, 5-minute control steps of
//! 1-minute physics steps, the paper's reward, and a vectorised version over rayon.
//!
//! Reward (DESIGN.md): `-PPD_mean - lambda_P * P`, with PPD in % (the occupancy-weighted
//! mean over zones, 0 when nobody is in) and P the mean electrical power over the step in
//! kW that `[reward] energy` charges: the whole HVAC draw (fans + pump + plant, "hvac") or
//! the fans alone ("fans", the paper's code). Comfort is evaluated at the end of each
//! control step with that minute's occupancy. The day's last step is terminal
//! (`[episodes] terminal_at_end`, the paper) or a time limit.

use std::sync::Arc;

use hvacrl_config::{Config, EnergyTerm};
use hvacrl_schema::layout::{self, ObsWindow, StepFeatures};
use hvacrl_schema::{JointAction, Rng};
use rayon::prelude::*;
use serde::Serialize;

use crate::building::{Building, BuildingState, SolvedStates, StepPower};
use crate::comfort::ComfortModel;
use crate::episode::{DayDrivers, DayLibrary, ForecastError};
use crate::thermal::{MassObserver, ZoneInputs};
use crate::{SimError, N_ZONES};

/// What happened during one control step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StepInfo {
    /// Minute of the day at the end of the step.
    pub minute: u32,
    /// Occupancy-weighted mean PPD over zones, % (0 when empty).
    pub ppd_mean: f64,
    /// Occupancy-weighted mean |PMV| over zones (0 when empty).
    pub pmv_abs_mean: f64,
    /// Mean fan power over the step, kW.
    pub fan_kw: f64,
    /// Mean pump power, kW.
    pub pump_kw: f64,
    /// Mean plant (chiller) power, kW.
    pub plant_kw: f64,
    /// Mean total HVAC power, kW.
    pub total_kw: f64,
    /// Energy over the step, kWh.
    pub energy_kwh: f64,
    /// Zone air temperatures at the end of the step, °C.
    pub zone_temps_c: [f64; N_ZONES],
    /// Occupants per zone at the end of the step.
    pub occupancy: [f64; N_ZONES],
    /// PMV per zone at the end of the step.
    pub zone_pmv: [f64; N_ZONES],
    /// PPD per zone at the end of the step, % (not in the serialised form, which predates
    /// it: it follows from `zone_pmv`).
    #[serde(skip)]
    pub zone_ppd: [f64; N_ZONES],
    /// Fan levels applied during the step.
    pub levels: [u8; N_ZONES],
    /// Heat removed by the coils, mean over the step, kW.
    pub cooling_kw: f64,
}

/// The result of [`Env::step`].
#[derive(Clone, Debug, PartialEq)]
pub struct StepOut {
    /// Observation window after the step.
    pub obs: ObsWindow,
    /// The step's reward.
    pub reward: f64,
    /// The part of `reward` each zone's FCU is charged with (its occupants' share of the
    /// PPD term, its fan's and its coil's share of the plant's energy); `reward` minus
    /// their sum is shared (pump, standby, loads outside the zones). For decomposed
    /// learning targets (`[dqn] decomposed`).
    pub zone_rewards: [f64; N_ZONES],
    /// The episode is over (end of the working day).
    pub done: bool,
    /// The end was a time limit rather than a terminal state (at day end when
    /// `[episodes] terminal_at_end` is false).
    pub truncated: bool,
    /// Metrics of the step.
    pub info: StepInfo,
}

/// Day-level totals of an episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct EpisodeSummary {
    pub steps: u32,
    /// Mean over steps of the step's occupancy-weighted PPD, %.
    pub mean_ppd: f64,
    /// Mean over steps of the step's occupancy-weighted |PMV|.
    pub mean_abs_pmv: f64,
    pub fan_kwh: f64,
    pub pump_kwh: f64,
    pub plant_kwh: f64,
    pub total_kwh: f64,
    pub total_reward: f64,
}

impl EpisodeSummary {
    /// Add one step.
    pub fn add(&mut self, out: &StepOut, hours: f64) {
        let n = self.steps as f64;
        let i = &out.info;
        self.mean_ppd = (self.mean_ppd * n + i.ppd_mean) / (n + 1.0);
        self.mean_abs_pmv = (self.mean_abs_pmv * n + i.pmv_abs_mean) / (n + 1.0);
        self.fan_kwh += i.fan_kw * hours;
        self.pump_kwh += i.pump_kw * hours;
        self.plant_kwh += i.plant_kw * hours;
        self.total_kwh += i.total_kw * hours;
        self.total_reward += out.reward;
        self.steps += 1;
    }
}

/// A saved [`Env`] state: the building's evolving state, the day, the step, the
/// observation window and the noise stream. [`Env::restore`] continues from it
/// bit-identically, in the env it was taken from or in any env built from the same
/// configuration (what a model-predictive controller plans with); restoring into an env of
/// another configuration is refused.
#[derive(Clone, Debug)]
pub struct EnvSnapshot {
    model: u64,
    building: BuildingState,
    episode: EpisodeState,
}

/// The part of an [`Env`]'s state besides the building that a snapshot saves: the episode
/// under way.
#[derive(Clone, Debug)]
struct EpisodeState {
    day: Option<Arc<DayDrivers>>,
    /// Control steps taken in the current episode.
    step_index: u32,
    obs: ObsWindow,
    /// The mass temperatures as the observation's state estimate has them.
    observer: MassObserver,
    rng: Rng,
    /// Episodes started so far.
    id: u64,
}

impl EnvSnapshot {
    /// The day the snapshot's episode runs on.
    pub fn day(&self) -> Option<&Arc<DayDrivers>> {
        self.episode.day.as_ref()
    }

    /// Control steps taken in the snapshot's episode.
    pub fn step_index(&self) -> u32 {
        self.episode.step_index
    }

    /// Replace the exogenous inputs the episode continues with (a forecast of the rest of
    /// the day instead of the recorded day): `day` must cover the same minutes.
    pub fn set_day(&mut self, day: Arc<DayDrivers>) -> Result<(), SimError> {
        let n = day.minutes();
        let lengths = [
            day.wall_irradiance_w_m2.len(),
            day.occupancy.len(),
            day.supply_water_c.len(),
            day.record_pump_on.len(),
            day.record_heat_pump_on.len(),
        ];
        if lengths.iter().any(|&l| l != n) {
            return Err(SimError::InvalidInput(format!(
                "the replacement day's inputs cover different numbers of minutes: outdoor {n}, irradiance, occupancy, supply water and plant schedule {lengths:?}"
            )));
        }
        if let Some(old) = &self.episode.day {
            if old.start_minute != day.start_minute || old.minutes() != day.minutes() {
                return Err(SimError::InvalidInput(format!(
                    "the replacement day covers minutes {}..{} but the episode runs on {}..{}",
                    day.start_minute,
                    day.start_minute as usize + day.minutes(),
                    old.start_minute,
                    old.start_minute as usize + old.minutes()
                )));
            }
        }
        self.episode.day = Some(day);
        Ok(())
    }
}

/// Solved hydraulic states shared by the envs of one configuration
/// ([`Env::share_solved_states`]).
#[derive(Clone, Debug)]
pub struct SharedSolved {
    model: u64,
    states: SolvedStates,
}

impl SharedSolved {
    /// How many states are held.
    pub fn len(&self) -> usize {
        self.states.len()
    }

    /// True when none is held.
    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }
}

/// A cheap identity of the configuration an env was built from (snapshots restore only
/// into an env of the same configuration).
fn model_id(cfg: &Config) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    format!("{cfg:?}").hash(&mut h);
    h.finish()
}

/// One environment.
#[derive(Debug)]
pub struct Env {
    model: u64,
    building: Building,
    comfort: ComfortModel,
    library: Arc<DayLibrary>,
    lambda_p: f64,
    energy: EnergyTerm,
    terminal_at_end: bool,
    control_min: usize,
    physics_min: usize,
    steps_per_episode: u32,
    initial_temp_noise_c: f64,
    mix_training_days: bool,
    /// The forecast's error model: the observation is told the weather as the forecast
    /// planner is.
    forecast_error: ForecastError,
    episode: EpisodeState,
}

impl Env {
    /// An environment over the days of `library`.
    pub fn new(cfg: &Config, library: Arc<DayLibrary>) -> Result<Env, SimError> {
        Ok(Env {
            model: model_id(cfg),
            building: Building::new(cfg)?,
            comfort: ComfortModel::new(&cfg.comfort),
            library,
            lambda_p: cfg.reward.lambda_p,
            energy: cfg.reward.energy,
            terminal_at_end: cfg.episodes.terminal_at_end,
            control_min: cfg.episodes.control_step_min as usize,
            physics_min: cfg.episodes.physics_step_min as usize,
            steps_per_episode: cfg.episodes.steps_per_episode(),
            initial_temp_noise_c: cfg.episodes.initial_temp_noise_c,
            mix_training_days: cfg.episodes.mix_training_days,
            forecast_error: ForecastError::of(&cfg.mpc),
            episode: EpisodeState {
                day: None,
                step_index: 0,
                obs: [0.0; layout::OBS_DIM],
                observer: MassObserver::default(),
                rng: Rng::seed_from_u64(0),
                id: 0,
            },
        })
    }

    /// Solve each hydraulic state once between this env and every other env given the same
    /// `states` (see [`SolvedStates`]); `states` must have been made for this env's
    /// configuration ([`Env::solved_states_for`]), else it is refused. Results are
    /// bit-identical with and without sharing.
    pub fn share_solved_states(&mut self, states: &SharedSolved) -> Result<(), SimError> {
        if states.model != self.model {
            return Err(SimError::InvalidInput(
                "the solved hydraulic states were made for an environment of another configuration"
                    .into(),
            ));
        }
        self.building.share_solved(states.states.clone());
        Ok(())
    }

    /// An empty set of solved hydraulic states for the envs of `cfg` to share.
    pub fn solved_states_for(cfg: &Config) -> SharedSolved {
        SharedSolved {
            model: model_id(cfg),
            states: SolvedStates::new(),
        }
    }

    /// Save the state (see [`EnvSnapshot`]).
    pub fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot {
            model: self.model,
            building: self.building.state(),
            episode: self.episode.clone(),
        }
    }

    /// Save the state into `out`, reusing its buffers (no allocation in a planning loop).
    pub fn save(&self, out: &mut EnvSnapshot) {
        out.model = self.model;
        self.building.save_state(&mut out.building);
        out.episode.clone_from(&self.episode);
    }

    /// Continue from `snap`; refused when it was taken from an env of another
    /// configuration.
    pub fn restore(&mut self, snap: &EnvSnapshot) -> Result<(), SimError> {
        if snap.model != self.model {
            return Err(SimError::InvalidInput(
                "the snapshot was taken from an environment of another configuration".into(),
            ));
        }
        self.building.restore_state(&snap.building);
        self.episode.clone_from(&snap.episode);
        Ok(())
    }

    /// The day library.
    pub fn library(&self) -> &Arc<DayLibrary> {
        &self.library
    }

    /// The building (for inspection).
    pub fn building(&self) -> &Building {
        &self.building
    }

    /// The building, to change its state (a planner's model, a test).
    pub fn building_mut(&mut self) -> &mut Building {
        &mut self.building
    }

    /// Current observation window.
    pub fn obs(&self) -> &ObsWindow {
        &self.episode.obs
    }

    /// The running episode's day.
    pub fn day(&self) -> Option<&Arc<DayDrivers>> {
        self.episode.day.as_ref()
    }

    /// Control steps taken in this episode.
    pub fn step_index(&self) -> u32 {
        self.episode.step_index
    }

    /// Episodes started so far.
    pub fn episode_id(&self) -> u64 {
        self.episode.id
    }

    /// The lowest reward one control step can give on this environment's days: every
    /// occupant at 100 % PPD while the HVAC draws its most ([`Building::rated_kw`], linear
    /// in the outdoor temperature, so at the hottest or the coldest recorded minute,
    /// whichever draws more). Rewards lie in `[reward_floor(), 0]`; the learner refuses a
    /// transition outside it.
    pub fn reward_floor(&self) -> f64 {
        let (coldest, hottest) = self
            .library()
            .days()
            .iter()
            .flat_map(|d| d.outdoor_c.iter().copied())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
                (lo.min(t), hi.max(t))
            });
        [coldest, hottest]
            .into_iter()
            .filter(|t| t.is_finite())
            .map(|t| {
                let (hvac_kw, fans_kw) = self.building.rated_kw(t);
                -(100.0 + self.lambda_p * self.energy.charged(hvac_kw, fans_kw))
            })
            .fold(-100.0, f64::min)
    }

    /// Control steps per episode.
    pub fn steps_per_episode(&self) -> u32 {
        self.steps_per_episode
    }

    /// Minute of the day now.
    pub fn minute_of_day(&self) -> u32 {
        self.episode.day.as_ref().map_or(0, |d| d.start_minute)
            + self.episode.step_index * self.control_min as u32
    }

    /// Whether training episodes mix days (`[episodes] mix_training_days`).
    pub fn mixes_training_days(&self) -> bool {
        self.mix_training_days
    }

    /// Start an episode on record day `day` (index into the library). Deterministic for
    /// `seed`: the seed drives the optional initial-temperature noise and nothing else.
    pub fn reset(&mut self, day: usize, seed: u64) -> Result<ObsWindow, SimError> {
        self.reset_mixed(day, day, seed)
    }

    /// Start an episode on a synthetic day: everything of record day `day` (weather, sun,
    /// plant schedule and water, start temperatures) but the occupancy of record day
    /// `occupancy_day` (training augmentation, `[episodes] mix_training_days`).
    pub fn reset_mixed(
        &mut self,
        day: usize,
        occupancy_day: usize,
        seed: u64,
    ) -> Result<ObsWindow, SimError> {
        let days = self.library.days();
        let (Some(base), Some(occ)) = (days.get(day), days.get(occupancy_day)) else {
            return Err(SimError::InvalidInput(format!(
                "day index {day} or {occupancy_day} is out of range: the library has {} days",
                days.len()
            )));
        };
        let drivers = if day == occupancy_day {
            base.clone()
        } else {
            if occ.occupancy.len() != base.occupancy.len() {
                return Err(SimError::InvalidInput(format!(
                    "cannot mix {} with the occupancy of {}: {} and {} minutes",
                    base.date,
                    occ.date,
                    base.occupancy.len(),
                    occ.occupancy.len()
                )));
            }
            let mut d = (**base).clone();
            d.occupancy = occ.occupancy.clone();
            Arc::new(d)
        };
        self.episode.rng = Rng::seed_from_u64(seed);
        let mut temps = drivers.initial_temps_c;
        if self.initial_temp_noise_c > 0.0 {
            for t in &mut temps {
                *t += self.initial_temp_noise_c * self.episode.rng.normal();
            }
        }
        self.building.set_levels([0; N_ZONES])?;
        self.building.set_temps(temps);
        self.episode.observer = MassObserver::start(self.building.temps());
        let forecast = Self::forecast(&drivers, 0, &self.forecast_error, &mut self.episode.rng);
        self.episode.day = Some(drivers);
        self.episode.step_index = 0;
        self.episode.id += 1;
        let features = self.features(0);
        self.episode.obs = layout::window_of(&features);
        layout::set_mass_estimate(&mut self.episode.obs, &self.episode.observer.features());
        layout::set_forecast(&mut self.episode.obs, &forecast);
        Ok(self.episode.obs)
    }

    fn zone_inputs(day: &DayDrivers, m: usize) -> ZoneInputs {
        ZoneInputs {
            outdoor_c: day.outdoor_c[m],
            wall_irradiance_w_m2: day.wall_irradiance_w_m2[m],
            occupancy: day.occupancy[m],
        }
    }

    /// The step features at episode minute `m` (clamped to the day).
    fn features(&self, m: usize) -> StepFeatures {
        let Some(day) = &self.episode.day else {
            return [0f32; layout::STEP_DIM];
        };
        let m = m.min(day.minutes() - 1);
        let temps = self.building.temps();
        layout::encode_step(&layout::StepValues {
            zone_temp_c: std::array::from_fn(|z| temps[z] as f32),
            occupancy: std::array::from_fn(|z| day.occupancy[m][z] as f32),
            outdoor_temp_c: day.outdoor_c[m] as f32,
            prev_levels: self.building.levels(),
            minute_of_day: (day.start_minute as usize + m) as f64,
            supply_water_c: day.supply_water_c[m] as f32,
            pump_freq_hz: self.building.pump_freq_hz() as f32,
        })
    }

    /// The weather forecast made at episode minute `m` (clamped to the day), in
    /// [`layout::FORECAST`]'s order: the recorded outdoor temperature and wall irradiance
    /// ahead with `mpc-forecast`'s error model ([`ForecastError`], `z`, `z'` drawn once per
    /// decision from the episode's stream), and the irradiance now as measured. Leads past
    /// the day's end read its last minute.
    fn forecast(
        day: &DayDrivers,
        m: usize,
        errors: &ForecastError,
        rng: &mut Rng,
    ) -> [f32; layout::FORECAST.len] {
        let last = day.minutes() - 1;
        let (z_t, z_i) = (rng.normal(), rng.normal());
        let sun = |minute: usize| {
            let w = &day.wall_irradiance_w_m2[minute.min(last)];
            w.iter().sum::<f64>() / N_ZONES as f64
        };
        let mut out = [0f32; layout::FORECAST.len];
        let outdoor = layout::FORECAST_OUTDOOR_LEADS_MIN.iter().map(|&lead| {
            errors.outdoor_c(
                day.outdoor_c[(m + lead as usize).min(last)],
                lead as f64,
                z_t,
            )
        });
        let irradiance = layout::FORECAST_SUN_LEADS_MIN
            .iter()
            .map(|&lead| sun(m + lead as usize) * errors.irradiance_gain(lead as f64, z_i));
        for (o, v) in out.iter_mut().zip(outdoor.chain(irradiance)) {
            *o = v as f32;
        }
        out
    }

    /// Apply `action` for one control step.
    pub fn step(&mut self, action: JointAction) -> Result<StepOut, SimError> {
        // Borrowed, not cloned: every environment on a day shares it, and a clone would
        // write its count twice a step from every thread stepping one.
        let Some(day) = self.episode.day.as_deref() else {
            return Err(SimError::NotReset);
        };
        if self.episode.step_index >= self.steps_per_episode {
            return Err(SimError::NotReset);
        }
        self.building.set_levels(action.levels())?;
        let m0 = self.episode.step_index as usize * self.control_min;
        let dt = self.physics_min as f64 * 60.0;
        let mut acc = StepPower::default();
        let substeps = self.control_min / self.physics_min;
        for k in 0..substeps {
            let m = (m0 + k * self.physics_min).min(day.minutes() - 1);
            let inputs = Self::zone_inputs(day, m);
            let p = self
                .building
                .step(&inputs, day.supply_water_c[m], day.scheduled(m), dt);
            // The air sensors' readings and the irradiance of this minute: all the
            // observer reads of the building.
            self.episode.observer.update(
                self.building.zone_params(),
                self.building.temps(),
                &inputs.wall_irradiance_w_m2,
                dt,
            );
            acc.fan_w += p.fan_w;
            acc.pump_w += p.pump_w;
            acc.plant_w += p.plant_w;
            acc.water_heat_w += p.water_heat_w;
            for z in 0..N_ZONES {
                acc.zone_fan_w[z] += p.zone_fan_w[z];
                acc.zone_plant_w[z] += p.zone_plant_w[z];
            }
        }
        let inv = 1.0 / substeps as f64;
        self.episode.step_index += 1;
        let m_end = (m0 + self.control_min).min(day.minutes() - 1);
        let occupancy = day.occupancy[m_end];
        let temps = *self.building.temps();
        let mut zone_pmv = [0.0; N_ZONES];
        let mut zone_ppd = [0.0; N_ZONES];
        let (mut people, mut ppd_sum, mut pmv_sum) = (0.0, 0.0, 0.0);
        for z in 0..N_ZONES {
            let c = self.comfort.at(temps[z]);
            zone_pmv[z] = c.pmv;
            zone_ppd[z] = c.ppd;
            let n = occupancy[z].max(0.0);
            people += n;
            ppd_sum += n * c.ppd;
            pmv_sum += n * c.pmv.abs();
        }
        let (ppd_mean, pmv_abs_mean) = if people > 0.0 {
            (ppd_sum / people, pmv_sum / people)
        } else {
            (0.0, 0.0)
        };
        let fan_kw = acc.fan_w * inv / 1000.0;
        let pump_kw = acc.pump_w * inv / 1000.0;
        let plant_kw = acc.plant_w * inv / 1000.0;
        let total_kw = fan_kw + pump_kw + plant_kw;
        let reward = -ppd_mean - self.lambda_p * self.energy.charged(total_kw, fan_kw);
        // Each zone's part of the reward: its occupants' share of the PPD term and its
        // fan's (and coil's share of the plant's) energy; the rest (pump, standby, the
        // loads outside the seven zones) is shared.
        let zone_rewards: [f64; N_ZONES] = std::array::from_fn(|z| {
            let ppd = if people > 0.0 {
                occupancy[z].max(0.0) * zone_ppd[z] / people
            } else {
                0.0
            };
            let fan = acc.zone_fan_w[z] * inv / 1000.0;
            let plant = acc.zone_plant_w[z] * inv / 1000.0;
            -ppd - self.lambda_p * self.energy.charged(fan + plant, fan)
        });
        let done = self.episode.step_index >= self.steps_per_episode;
        let features = self.features(m_end);
        layout::push_step(&mut self.episode.obs, &features);
        layout::set_mass_estimate(&mut self.episode.obs, &self.episode.observer.features());
        let forecast = Self::forecast(day, m_end, &self.forecast_error, &mut self.episode.rng);
        layout::set_forecast(&mut self.episode.obs, &forecast);
        Ok(StepOut {
            obs: self.episode.obs,
            reward,
            zone_rewards,
            done,
            truncated: done && !self.terminal_at_end,
            info: StepInfo {
                minute: day.start_minute + (m0 + self.control_min) as u32,
                ppd_mean,
                pmv_abs_mean,
                fan_kw,
                pump_kw,
                plant_kw,
                total_kw,
                energy_kwh: total_kw * self.control_min as f64 / 60.0,
                zone_temps_c: temps,
                occupancy,
                zone_pmv,
                zone_ppd,
                levels: self.building.levels(),
                cooling_kw: acc.water_heat_w * inv / 1000.0,
            },
        })
    }

    /// Minutes per control step.
    pub fn control_step_min(&self) -> usize {
        self.control_min
    }

    /// Hours per control step.
    pub fn step_hours(&self) -> f64 {
        self.control_min as f64 / 60.0
    }
}

/// M environments stepped together with rayon. An environment whose episode ends is reset
/// on a training day drawn from its own seeded stream.
pub struct VecEnv {
    envs: Vec<Env>,
    rngs: Vec<Rng>,
}

impl VecEnv {
    /// `n` environments; env `i` draws its days from stream `i` of `seed`.
    pub fn new(
        cfg: &Config,
        library: Arc<DayLibrary>,
        n: usize,
        seed: u64,
    ) -> Result<VecEnv, SimError> {
        let envs = (0..n)
            .map(|_| Env::new(cfg, library.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let rngs = (0..n).map(|i| Rng::derive(seed, i as u64)).collect();
        Ok(VecEnv { envs, rngs })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True when there are no environments.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The environments.
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// Reset every environment on a random training day.
    pub fn reset_all(&mut self) -> Result<Vec<ObsWindow>, SimError> {
        self.envs
            .iter_mut()
            .zip(self.rngs.iter_mut())
            .map(|(env, rng)| reset_random(env, rng))
            .collect()
    }

    /// Step every environment with its action. Finished episodes are reset (the returned
    /// `StepOut` still holds the final observation; `Env::obs` the new episode's first).
    pub fn step(&mut self, actions: &[JointAction]) -> Result<Vec<StepOut>, SimError> {
        if actions.len() != self.envs.len() {
            return Err(SimError::InvalidInput(format!(
                "VecEnv::step got {} actions for {} environments",
                actions.len(),
                self.envs.len()
            )));
        }
        let step = |((env, rng), &a): ((&mut Env, &mut Rng), &JointAction)| {
            let out = env.step(a)?;
            if out.done {
                reset_random(env, rng)?;
            }
            Ok(out)
        };
        // One thread: step in the caller's thread (handing the steps to a pool of one
        // thread and waiting costs a context switch per step, about as long as a step).
        if rayon::current_num_threads() <= 1 {
            return self
                .envs
                .iter_mut()
                .zip(self.rngs.iter_mut())
                .zip(actions)
                .map(step)
                .collect();
        }
        self.envs
            .par_iter_mut()
            .zip(self.rngs.par_iter_mut())
            .zip(actions.par_iter())
            .map(step)
            .collect()
    }
}

fn reset_random(env: &mut Env, rng: &mut Rng) -> Result<ObsWindow, SimError> {
    let (day, occupancy_day) = draw_training_day(env, rng);
    let seed = rng.next_u64();
    env.reset_mixed(day, occupancy_day, seed)
}

/// A training day drawn uniformly by `rng`, and the day whose occupancy it takes: the same
/// day, or with `[episodes] mix_training_days` another uniform draw.
pub fn draw_training_day(env: &Env, rng: &mut Rng) -> (usize, usize) {
    let train = env.library().train();
    let day = train[rng.below(train.len() as u64) as usize];
    let occupancy_day = if env.mixes_training_days() {
        train[rng.below(train.len() as u64) as usize]
    } else {
        day
    };
    (day, occupancy_day)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_schema::Mask;

    fn library(cfg: &Config) -> Arc<DayLibrary> {
        Arc::new(DayLibrary::embedded(cfg))
    }

    /// The defaults with noise on the initial temperatures, and their library.
    fn noisy_defaults() -> (Config, Arc<DayLibrary>) {
        let mut cfg = Config::defaults();
        cfg.episodes.initial_temp_noise_c = 0.3;
        let lib = library(&cfg);
        (cfg, lib)
    }

    fn run(env: &mut Env, day: usize, seed: u64) -> Vec<StepOut> {
        env.reset(day, seed).unwrap();
        let mut rng = Rng::seed_from_u64(seed);
        let mut out = Vec::new();
        loop {
            let o = env.step(Mask::FULL.sample(&mut rng)).unwrap();
            let done = o.done;
            out.push(o);
            if done {
                return out;
            }
        }
    }

    #[test]
    fn episodes_are_deterministic_for_a_seed() {
        let (cfg, lib) = noisy_defaults();
        let mut a = Env::new(&cfg, lib.clone()).unwrap();
        let mut b = Env::new(&cfg, lib.clone()).unwrap();
        let day = lib.train()[1];
        let ra = run(&mut a, day, 7);
        // b has a different history first: determinism must not depend on it.
        run(&mut b, lib.train()[0], 3);
        let rb = run(&mut b, day, 7);
        assert_eq!(ra, rb);
        assert_eq!(ra.len(), 120);
        let rc = run(&mut b, day, 8);
        assert_ne!(ra, rc, "another seed changes the initial-temperature noise");
    }

    /// The window's state estimate is the building's mass temperature (the observer reads
    /// only the air sensors and the irradiance; here its model is the plant), starts at the
    /// air temperatures and separates from them as the day goes on.
    #[test]
    fn the_window_carries_the_observers_mass_estimate() {
        let (cfg, lib) = noisy_defaults();
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        let obs = env.reset(lib.train()[2], 5).unwrap();
        let air = &obs[layout::ZONE_TEMP.range_in_window(layout::WINDOW - 1)];
        assert_eq!(layout::mass_estimate(&obs), air);
        let mut rng = Rng::seed_from_u64(4);
        let (mut worst, mut apart) = (0f64, 0f64);
        for _ in 0..120 {
            let out = env.step(Mask::FULL.sample(&mut rng)).unwrap();
            let est = layout::mass_estimate(&out.obs);
            let truth = env.building().mass_temps();
            for z in 0..N_ZONES {
                worst = worst.max((est[z] as f64 - truth[z]).abs());
                apart = apart.max((truth[z] - out.info.zone_temps_c[z]).abs());
            }
        }
        assert!(worst < 1e-4, "estimate off the simulated mass by {worst} K");
        assert!(
            apart > 0.3,
            "mass and air must separate in a day (by {apart} K)"
        );
    }

    /// The window's forecast is the recorded weather ahead: exact without forecast error,
    /// the irradiance now exact with it, and the errors change from decision to decision.
    #[test]
    fn the_window_carries_the_weather_ahead() {
        let mut cfg = Config::defaults();
        let lib = library(&cfg);
        let day = lib.train()[1];
        let d = lib.day(day);
        let sun = |m: usize| d.wall_irradiance_w_m2[m].iter().sum::<f64>() / N_ZONES as f64;
        let block = layout::FORECAST.range();
        let check = |env: &mut Env, exact: bool| {
            let mut seen = Vec::new();
            for k in 0..10usize {
                let obs = *env.obs();
                let f = &obs[block.clone()];
                let m = k * env.control_step_min();
                assert!(
                    (f[2] as f64 - sun(m)).abs() < 1e-3,
                    "irradiance now at step {k}"
                );
                if exact {
                    assert!((f[0] as f64 - d.outdoor_c[m + 30]).abs() < 1e-4);
                    assert!((f[1] as f64 - d.outdoor_c[m + 60]).abs() < 1e-4);
                    assert!((f[4] as f64 - sun(m + 60)).abs() < 1e-3);
                }
                seen.push(f[1] as f64 - d.outdoor_c[m + 60]);
                env.step(JointAction::OFF).unwrap();
            }
            seen
        };
        cfg.mpc.outdoor_error_c = 0.0;
        cfg.mpc.irradiance_error = 0.0;
        let mut exact = Env::new(&cfg, lib.clone()).unwrap();
        exact.reset(day, 1).unwrap();
        check(&mut exact, true);
        let mut noisy = Env::new(&Config::defaults(), lib.clone()).unwrap();
        noisy.reset(day, 1).unwrap();
        let errors = check(&mut noisy, false);
        assert!(errors.iter().any(|e| e.abs() > 0.05), "{errors:?}");
        assert!(
            errors.windows(2).any(|w| w[0] != w[1]),
            "one draw per decision"
        );
    }

    /// A restored env continues bit-identically: in itself after other steps, and in
    /// another env of the same configuration whose hydraulic cache saw other states; an
    /// env of another configuration refuses the snapshot; a forecast day must cover the
    /// episode's minutes.
    #[test]
    fn a_restored_env_continues_bit_identically() {
        let cfg = Config::defaults();
        let lib = library(&cfg);
        let day = lib.train()[3];
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        env.reset(day, 11).unwrap();
        let mut rng = Rng::seed_from_u64(2);
        for _ in 0..37 {
            env.step(Mask::FULL.sample(&mut rng)).unwrap();
        }
        let snap = env.snapshot();
        let actions: Vec<JointAction> = (0..83).map(|_| Mask::FULL.sample(&mut rng)).collect();
        let reference: Vec<StepOut> = actions.iter().map(|&a| env.step(a).unwrap()).collect();
        assert!(reference.last().unwrap().done);
        // The same env, after a detour through other actions.
        env.restore(&snap).unwrap();
        for _ in 0..20 {
            env.step(JointAction::ALL_HIGH).unwrap();
        }
        env.restore(&snap).unwrap();
        assert_eq!(env.obs(), &snap.episode.obs);
        let again: Vec<StepOut> = actions.iter().map(|&a| env.step(a).unwrap()).collect();
        assert_eq!(again, reference);
        // Another env of the same configuration, with another history and a saved copy
        // that reuses a snapshot's buffers.
        let mut other = Env::new(&cfg, lib.clone()).unwrap();
        run(&mut other, lib.train()[0], 5);
        let mut copy = other.snapshot();
        env.restore(&snap).unwrap();
        env.save(&mut copy);
        other.restore(&copy).unwrap();
        assert_eq!(other.step_index(), 37);
        let there: Vec<StepOut> = actions.iter().map(|&a| other.step(a).unwrap()).collect();
        assert_eq!(there, reference);
        // Another configuration refuses it.
        let mut hot = cfg.clone();
        hot.reward.lambda_p += 1.0;
        let mut foreign = Env::new(&hot, lib.clone()).unwrap();
        let err = foreign.restore(&snap).unwrap_err();
        assert!(err.to_string().contains("another configuration"), "{err}");
        // A replacement day must cover the same minutes.
        let mut forecast = snap.clone();
        let mut short = (**snap.day().unwrap()).clone();
        short.outdoor_c.pop();
        short.occupancy.pop();
        assert!(forecast.set_day(Arc::new(short)).is_err());
        let mut ragged = (**snap.day().unwrap()).clone();
        ragged.supply_water_c.pop();
        let err = forecast.set_day(Arc::new(ragged)).unwrap_err();
        assert!(
            err.to_string().contains("different numbers of minutes"),
            "{err}"
        );
        let mut warmer = (**snap.day().unwrap()).clone();
        warmer.outdoor_c.iter_mut().for_each(|t| *t += 3.0);
        forecast.set_day(Arc::new(warmer)).unwrap();
        env.restore(&forecast).unwrap();
        let o = env.step(actions[0]).unwrap();
        assert_ne!(o, reference[0], "the replaced day drives the step");
    }

    #[test]
    fn reward_is_the_papers_formula() {
        let cfg = Config::defaults();
        let lib = library(&cfg);
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        for o in run(&mut env, lib.train()[2], 1) {
            let i = o.info;
            let expected = -i.ppd_mean - cfg.reward.lambda_p * i.total_kw;
            assert!((o.reward - expected).abs() < 1e-9);
            assert!((i.total_kw - (i.fan_kw + i.pump_kw + i.plant_kw)).abs() < 1e-12);
            if i.occupancy.iter().all(|&n| n == 0.0) {
                assert_eq!(i.ppd_mean, 0.0);
            } else {
                assert!(
                    i.ppd_mean >= 5.0 - 1e-9,
                    "PPD is at least 5 % when occupied"
                );
            }
        }
    }

    /// Every step's reward and every zone's part lie in `[reward_floor, 0]`, at random
    /// levels and with every fan at its top level on the hottest training day, for both
    /// energy terms; the floor is not so loose that it checks nothing (within 20x of the
    /// worst step seen).
    #[test]
    fn rewards_lie_between_the_floor_and_zero() {
        for energy in [
            hvacrl_config::EnergyTerm::Hvac,
            hvacrl_config::EnergyTerm::Fans,
        ] {
            let mut cfg = Config::defaults();
            cfg.reward.energy = energy;
            let lib = library(&cfg);
            let mut env = Env::new(&cfg, lib.clone()).unwrap();
            let floor = env.reward_floor();
            assert!(floor.is_finite() && floor < -100.0, "{floor}");
            let mut worst = 0.0f64;
            for &day in lib.train() {
                let mut outs = run(&mut env, day, 3);
                env.reset(day, 4).unwrap();
                loop {
                    let o = env.step(JointAction::ALL_HIGH).unwrap();
                    let done = o.done;
                    outs.push(o);
                    if done {
                        break;
                    }
                }
                for o in outs {
                    worst = worst.min(o.reward);
                    assert!((floor..=0.0).contains(&o.reward), "{} vs {floor}", o.reward);
                    for r in o.zone_rewards {
                        assert!((floor..=0.0).contains(&r), "zone {r} vs {floor}");
                    }
                }
            }
            assert!(floor > 20.0 * worst, "floor {floor}, worst step {worst}");
        }
    }

    /// A mixed day takes the occupancy of the second day and everything else of the
    /// first; the same day twice is `reset`; `draw_training_day` draws a second day only
    /// when mixing is on.
    #[test]
    fn mixed_days_take_the_occupancy_of_the_other_day() {
        let mut cfg = Config::defaults();
        cfg.episodes.initial_temp_noise_c = 0.0;
        cfg.episodes.mix_training_days = false;
        let lib = library(&cfg);
        let (a, b) = (lib.train()[0], lib.train()[1]);
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        let plain = env.reset(a, 1).unwrap();
        assert_eq!(env.reset_mixed(a, a, 1).unwrap(), plain);
        env.reset_mixed(a, b, 1).unwrap();
        let d = env.day().unwrap().clone();
        assert_eq!(d.occupancy, lib.days()[b].occupancy);
        assert_ne!(d.occupancy, lib.days()[a].occupancy);
        assert_eq!(d.outdoor_c, lib.days()[a].outdoor_c);
        assert_eq!(d.initial_temps_c, lib.days()[a].initial_temps_c);
        assert!(env.reset_mixed(a, 999, 1).is_err());
        let mut rng = Rng::seed_from_u64(5);
        assert!(!env.mixes_training_days());
        assert!((0..50).all(|_| {
            let (x, y) = draw_training_day(&env, &mut rng);
            x == y
        }));
        cfg.episodes.mix_training_days = true;
        let env = Env::new(&cfg, lib.clone()).unwrap();
        assert!((0..50).any(|_| {
            let (x, y) = draw_training_day(&env, &mut rng);
            x != y && lib.train().contains(&y)
        }));
    }

    /// The zone parts of the reward: with the fans' reward they sum to the whole reward
    /// (fans are all it charges, and the PPD term is all zones'); with the HVAC reward
    /// the remainder is the shared draw (pump, standby, outside loads), at most the
    /// charge of pump + plant; a zone whose fan is off and which is empty is charged 0.
    #[test]
    fn zone_rewards_split_the_reward() {
        use hvacrl_schema::Mask;
        for energy in [EnergyTerm::Fans, EnergyTerm::Hvac] {
            let mut cfg = Config::defaults();
            cfg.reward.energy = energy;
            let lib = library(&cfg);
            let mut env = Env::new(&cfg, lib.clone()).unwrap();
            env.reset(lib.train()[2], 3).unwrap();
            let mut rng = Rng::seed_from_u64(4);
            let mut some_plant = false;
            for _ in 0..120 {
                let a = Mask::FULL.sample(&mut rng);
                let o = env.step(a).unwrap();
                let parts: f64 = o.zone_rewards.iter().sum();
                let shared = o.reward - parts;
                let i = o.info;
                match energy {
                    EnergyTerm::Fans => assert!(shared.abs() < 1e-9, "{shared}"),
                    EnergyTerm::Hvac => {
                        let lam = cfg.reward.lambda_p;
                        assert!(shared <= 1e-9, "shared part {shared} is a cost");
                        assert!(
                            shared >= -lam * (i.pump_kw + i.plant_kw) - 1e-9,
                            "shared {shared} vs pump + plant {}",
                            lam * (i.pump_kw + i.plant_kw)
                        );
                        some_plant |= shared > -lam * (i.pump_kw + i.plant_kw) + 1e-6;
                    }
                }
                for z in 0..N_ZONES {
                    if a.level(z) == 0 && i.occupancy[z] == 0.0 {
                        assert_eq!(o.zone_rewards[z], 0.0);
                    }
                    assert!(o.zone_rewards[z] <= 0.0);
                }
                if o.done {
                    break;
                }
            }
            if energy == EnergyTerm::Hvac {
                assert!(some_plant, "the coils are charged a part of the plant");
            }
        }
    }

    #[test]
    fn the_fans_reward_charges_fan_power_only_and_the_day_end_is_terminal() {
        let mut cfg = Config::defaults();
        cfg.reward.energy = EnergyTerm::Fans;
        cfg.reward.lambda_p = 50.0;
        let lib = library(&cfg);
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        let steps = run(&mut env, lib.train()[2], 1);
        for o in &steps {
            let i = o.info;
            assert!((o.reward - (-i.ppd_mean - 50.0 * i.fan_kw)).abs() < 1e-9);
        }
        let last = steps.last().unwrap();
        assert!(last.done && !last.truncated, "terminal at 19:00 by default");
        cfg.episodes.terminal_at_end = false;
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        let last = run(&mut env, lib.train()[2], 1).pop().unwrap();
        assert!(last.done && last.truncated, "a time limit when asked");
    }

    #[test]
    fn observation_follows_the_layout() {
        let mut cfg = Config::defaults();
        // The recorded 09:00 temperatures exactly (the default adds 0.5 °C of noise).
        cfg.episodes.initial_temp_noise_c = 0.0;
        let lib = library(&cfg);
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        let day = lib.train()[0];
        let obs0 = env.reset(day, 0).unwrap();
        let d = lib.day(day);
        let newest = layout::newest(&obs0);
        for z in 0..N_ZONES {
            assert_eq!(
                newest[layout::ZONE_TEMP.offset + z],
                d.initial_temps_c[z] as f32
            );
            assert_eq!(newest[layout::PREV_LEVELS.offset + z], 0.0);
        }
        let a = JointAction::from_levels([1, 2, 3, 0, 1, 2, 3]).unwrap();
        let o = env.step(a).unwrap();
        let newest = layout::newest(&o.obs);
        assert_eq!(newest[layout::PREV_LEVELS.offset + 2], 3.0);
        assert_eq!(newest[layout::OUTDOOR_TEMP.offset], d.outdoor_c[5] as f32);
        assert_eq!(newest[layout::PLANT_PUMP_FREQ], cfg.pump.freq_hz as f32);
        // The oldest block is still the reset state.
        assert_eq!(o.obs[layout::PREV_LEVELS.range_in_window(0).start], 0.0);
    }

    #[test]
    fn misuse_is_a_clear_error() {
        let cfg = Config::defaults();
        let lib = library(&cfg);
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        assert!(matches!(
            env.step(JointAction::OFF),
            Err(SimError::NotReset)
        ));
        let err = env.reset(99, 0).unwrap_err();
        assert!(err.to_string().contains("99"), "{err}");
        run(&mut env, 0, 0);
        assert!(matches!(
            env.step(JointAction::OFF),
            Err(SimError::NotReset)
        ));
    }

    #[test]
    fn vec_env_steps_all_and_resets_finished_episodes() {
        let cfg = Config::defaults();
        let lib = library(&cfg);
        let mut v = VecEnv::new(&cfg, lib.clone(), 3, 5).unwrap();
        v.reset_all().unwrap();
        let mut rng = Rng::seed_from_u64(0);
        let mut dones = 0;
        for _ in 0..130 {
            let actions: Vec<_> = (0..3).map(|_| Mask::FULL.sample(&mut rng)).collect();
            dones += v.step(&actions).unwrap().iter().filter(|o| o.done).count();
        }
        assert_eq!(dones, 3);
        assert!(v.envs().iter().all(|e| e.step_index() == 10));
        assert!(v
            .envs()
            .iter()
            .all(|e| lib.train().contains(&e.day().unwrap().record_day)));
        assert!(v.step(&[JointAction::OFF]).is_err());
    }

    #[test]
    fn envs_sharing_solved_states_step_bit_identically() {
        let cfg = Config::defaults();
        let lib = library(&cfg);
        let shared = Env::solved_states_for(&cfg);
        let mut a = Env::new(&cfg, lib.clone()).unwrap();
        let mut b = Env::new(&cfg, lib.clone()).unwrap();
        let mut alone = Env::new(&cfg, lib.clone()).unwrap();
        a.share_solved_states(&shared).unwrap();
        b.share_solved_states(&shared).unwrap();
        let day = lib.train()[0];
        let mut rng = Rng::seed_from_u64(3);
        let actions: Vec<JointAction> = (0..60).map(|_| Mask::FULL.sample(&mut rng)).collect();
        for env in [&mut a, &mut b, &mut alone] {
            env.reset(day, 1).unwrap();
        }
        for &act in &actions {
            a.step(act).unwrap();
        }
        let solved = shared.len();
        assert!(solved > 1);
        for &act in &actions {
            assert_eq!(b.step(act).unwrap(), alone.step(act).unwrap());
        }
        assert_eq!(shared.len(), solved, "b solved nothing a had not");
        // Another configuration's states are refused.
        let mut other = Config::defaults();
        other.reward.lambda_p += 1.0;
        let mut c = Env::new(&other, lib).unwrap();
        assert!(c.share_solved_states(&shared).is_err());
    }
}
