//! Model-predictive control on the calibrated simulator: the ceiling every learner is
//! scored against (`mpc-oracle`, `mpc-forecast` and their masked and `-observed`
//! variants), and the teacher's planner. It needs the simulator, not the learner: workers,
//! the teacher and the evaluation all use it.
//!
//! At each control step the controller restores a copy of the simulator to the real
//! environment's state ([`Env::snapshot`]), searches a plan of fan levels for the next
//! `horizon` steps that maximises the task's reward summed over the horizon, and executes
//! the plan's first action; the rest of the plan warm-starts the next decision.
//!
//! **Search.** The plan holds one level per FCU and step. It is improved by coordinate
//! descent over (block, FCU, level): a move sets one FCU's level for a whole block of
//! `block` steps; each (block, FCU) tries every other allowed level and keeps the best,
//! and a pass over all blocks and FCUs is a sweep (at most `sweeps`, fewer when a sweep
//! changes nothing). The incumbent's state at each block start is cached, so a move in
//! block b simulates only from b on. The start is the best of three plans: the previous
//! plan shifted by one step, "hold the current levels" and "all off". With H = 12 and
//! blocks of 4 a sweep simulates about 21 × (12 + 8 + 4) ≈ 500 control steps instead of
//! enumerating 16,384 actions per step.
//!
//! **Knowledge.** [`Knowledge::Oracle`] plans with the day's recorded inputs, the same the
//! real environment is driven by: with no other randomness in a step, its predictions are
//! exact. [`Knowledge::Forecast`] plans with what a controller could know at decision time
//! ([`Forecaster`]).
//!
//! **Masks.** A masked controller executes only actions inside the current state's
//! per-FCU level sets. `[mpc] mask_scope` says which steps of its plan are held to them:
//! the whole horizon (default: the plan assumes the current mask throughout, and cannot
//! count on switching on later a fan the current mask keeps off) or the first block only
//! (the masks of the states later blocks reach are not known, so those may use any level).

use std::sync::Arc;

use hvacrl_config::{
    Config, MaskScope, MpcConfig, MpcController, OccupancyForecast, PlannerKnowledge,
};
use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{JointAction, Mask, Rng};
use hvacrl_sim::control::Controller;
use hvacrl_sim::env::{Env, EnvSnapshot};
use hvacrl_sim::episode::{DayDrivers, DayLibrary, ForecastError};
use hvacrl_sim::{SimError, N_ZONES};

/// Fan levels of the seven FCUs for one control step.
type Levels = [u8; N_ZONES];

/// What the planner knows of the rest of the day.
#[derive(Clone, Debug)]
pub enum Knowledge {
    /// The recorded occupancy, weather and supply water: perfect knowledge.
    Oracle,
    /// Forecasts available at decision time.
    Forecast(Forecaster),
}

/// The forecasts of `mpc-forecast`, made at each decision for the minutes of its horizon:
///
/// - occupancy: the occupancy now held over the horizon (persistence), or the training
///   days' mean occupancy at each minute (`[mpc] occupancy_forecast = "profile"`);
/// - supply water: the temperature now, held (persistence);
/// - outdoor temperature: the recorded value plus an error `σ_T · √(lead / 1 h) · z`;
/// - irradiance on each wall: the recorded value times `max(0, 1 + σ_I · √(lead / 1 h) · z')`;
///
/// with `z`, `z'` standard normal, drawn once per decision and redrawn independently at
/// the next: within one forecast the error is fully correlated over the horizon (the whole
/// forecast is off by a level), its spread grows with the square root of the lead;
/// σ_T = `[mpc] outdoor_error_c` and σ_I = `[mpc] irradiance_error` ([`ForecastError`], the
/// model the observation's forecast is told the weather by too). The recorded plant
/// schedule is a schedule, known ahead.
#[derive(Clone, Debug)]
pub struct Forecaster {
    occupancy: OccupancyForecast,
    /// The training days' mean occupancy per episode minute.
    profile: Arc<Vec<Levels64>>,
    errors: ForecastError,
}

type Levels64 = [f64; N_ZONES];

impl Forecaster {
    /// The forecaster of `cfg`, with the occupancy profile of `library`'s training days.
    pub fn new(cfg: &MpcConfig, library: &DayLibrary) -> Result<Forecaster, SimError> {
        let train = library.train();
        if cfg.occupancy_forecast == OccupancyForecast::Profile && train.is_empty() {
            return Err(SimError::InvalidInput(
                "[mpc] occupancy_forecast = \"profile\" needs training days for its mean profile, and the split has none".into(),
            ));
        }
        let minutes = train
            .iter()
            .map(|&d| library.day(d).occupancy.len())
            .min()
            .unwrap_or(0);
        let profile: Vec<Levels64> = (0..minutes)
            .map(|m| {
                std::array::from_fn(|z| {
                    train
                        .iter()
                        .map(|&d| library.day(d).occupancy[m][z])
                        .sum::<f64>()
                        / train.len() as f64
                })
            })
            .collect();
        Ok(Forecaster {
            occupancy: cfg.occupancy_forecast,
            profile: Arc::new(profile),
            errors: ForecastError::of(cfg),
        })
    }

    /// `day` with minutes `m0 + 1 ..= m0 + lead` replaced by their forecast made at episode
    /// minute `m0`; the errors are drawn from `rng`.
    pub fn forecast(&self, day: &DayDrivers, m0: usize, lead: usize, rng: &mut Rng) -> DayDrivers {
        let mut f = day.clone();
        let n = day.minutes();
        if m0 >= n {
            return f;
        }
        let (z_t, z_i) = (rng.normal(), rng.normal());
        let occupancy_now = day.occupancy[m0];
        let supply_now = day.supply_water_c[m0];
        for m in (m0 + 1)..(m0 + lead + 1).min(n) {
            let lead = (m - m0) as f64;
            f.occupancy[m] = match self.occupancy {
                OccupancyForecast::Persistence => occupancy_now,
                OccupancyForecast::Profile => self.profile.get(m).copied().unwrap_or(occupancy_now),
            };
            f.supply_water_c[m] = supply_now;
            f.outdoor_c[m] = self.errors.outdoor_c(day.outdoor_c[m], lead, z_t);
            let gain = self.errors.irradiance_gain(lead, z_i);
            for w in &mut f.wall_irradiance_w_m2[m] {
                *w *= gain;
            }
        }
        f
    }
}

/// The planner's settings (`[mpc]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanSettings {
    /// Control steps planned ahead.
    pub horizon: usize,
    /// Steps per move block.
    pub block: usize,
    /// Coordinate-descent sweeps per decision at most.
    pub sweeps: usize,
}

impl PlanSettings {
    /// The settings of `[mpc]`.
    pub fn of(cfg: &MpcConfig) -> PlanSettings {
        PlanSettings {
            horizon: cfg.horizon_steps.max(1) as usize,
            block: cfg.block_steps.max(1) as usize,
            sweeps: cfg.sweeps.max(1) as usize,
        }
    }
}

/// One of the named MPC controllers of `[mpc] controllers`.
#[derive(Clone, Debug)]
pub struct MpcSpec {
    /// Its name in tables ("mpc-oracle", "masked-mpc-forecast", ...).
    pub name: &'static str,
    /// Plans inside the mask.
    pub masked: bool,
    /// Which steps of its plan a masked controller holds to the mask.
    pub mask_scope: MaskScope,
    pub knowledge: Knowledge,
    /// Plans from the observed air temperatures with each zone's mass at its air
    /// temperature instead of the simulator's full state (`-observed`).
    pub observed: bool,
    pub settings: PlanSettings,
}

impl MpcSpec {
    /// The controller `controller` under `cfg`, its forecasts fitted on `library`'s
    /// training days.
    pub fn of(
        controller: MpcController,
        cfg: &Config,
        library: &DayLibrary,
    ) -> Result<MpcSpec, SimError> {
        let knowledge = match controller.knowledge() {
            PlannerKnowledge::Oracle => Knowledge::Oracle,
            PlannerKnowledge::Forecast => Knowledge::Forecast(Forecaster::new(&cfg.mpc, library)?),
        };
        let observed = controller.observed();
        Ok(MpcSpec {
            name: controller.name(),
            masked: controller.masked(),
            mask_scope: cfg.mpc.mask_scope,
            knowledge,
            observed,
            settings: PlanSettings::of(&cfg.mpc),
        })
    }
}

/// A receding-horizon controller planning on its own copy of the simulator.
pub struct Mpc {
    spec: MpcSpec,
    /// The planning model: an env of the evaluated env's configuration.
    model: Result<Env, String>,
    /// The incumbent plan, one entry per step of the horizon.
    plan: Vec<Levels>,
    /// A trial plan (scratch).
    trial: Vec<Levels>,
    /// The incumbent's state at each block start, and its reward before each block.
    starts: Vec<EnvSnapshot>,
    prefix: Vec<f64>,
    /// The incumbent's reward over the horizon.
    total: f64,
    rng: Rng,
    error: Option<String>,
    rollout_steps: u64,
}

impl Mpc {
    /// A controller for envs built from `cfg` and `library` (its model is one of them).
    pub fn new(cfg: &Config, library: &Arc<DayLibrary>, spec: MpcSpec) -> Mpc {
        Mpc {
            spec,
            model: Env::new(cfg, library.clone()).map_err(|e| e.to_string()),
            plan: Vec::new(),
            trial: Vec::new(),
            starts: Vec::new(),
            prefix: Vec::new(),
            total: 0.0,
            rng: Rng::seed_from_u64(0),
            error: None,
            rollout_steps: 0,
        }
    }

    /// Control steps simulated while planning so far.
    pub fn rollout_steps(&self) -> u64 {
        self.rollout_steps
    }

    /// The plan of the last decision (its first entry was executed).
    pub fn plan(&self) -> &[Levels] {
        &self.plan
    }

    /// What each level of each FCU costs against the last decision's plan: entry
    /// `[z][l]` is the plan's reward over the horizon minus the reward of the same plan
    /// with FCU `z` at level `l` for the first block, from the state that decision planned
    /// from (0 for the level the plan executes; never below 0: a level better than the
    /// plan costs nothing). An error before any decision.
    pub fn first_block_regrets(&mut self) -> Result<[[f64; 4]; N_ZONES], SimError> {
        let (Some(root), false) = (self.starts.first().cloned(), self.plan.is_empty()) else {
            return Err(SimError::NotReset);
        };
        let block = self.spec.settings.block.min(self.plan.len());
        let mut regrets = [[0.0; 4]; N_ZONES];
        for (z, row) in regrets.iter_mut().enumerate() {
            for (l, r) in row.iter_mut().enumerate() {
                // The level the plan executes costs nothing (its block may hold other
                // levels after the first step, from the warm start).
                if self.plan[0][z] as usize == l {
                    continue;
                }
                self.trial.clone_from(&self.plan);
                for s in &mut self.trial[..block] {
                    s[z] = l as u8;
                }
                let v = simulate(
                    model_of(&mut self.model)?,
                    &root,
                    &self.trial,
                    &mut self.rollout_steps,
                )?;
                *r = (self.total - v).max(0.0);
            }
        }
        Ok(regrets)
    }

    /// Plan from the env's current state inside `mask`; the first action of the plan.
    fn decide(&mut self, env: &Env, mask: Mask) -> Result<JointAction, SimError> {
        let steps_left = env.steps_per_episode().saturating_sub(env.step_index()) as usize;
        let h = self.spec.settings.horizon.min(steps_left);
        if h == 0 {
            return Err(SimError::NotReset);
        }
        let block = self.spec.settings.block.min(h);
        let n_blocks = h.div_ceil(block);
        let mask = if self.spec.masked { mask } else { Mask::FULL };
        let allowed: [Vec<u8>; N_ZONES] = std::array::from_fn(|z| mask.zone_levels(z).collect());
        // The steps held to the mask: the first block, or the whole horizon.
        let held = match self.spec.mask_scope {
            MaskScope::FirstBlock => block,
            MaskScope::Horizon => h,
        };
        let every: [Vec<u8>; N_ZONES] =
            std::array::from_fn(|z| Mask::FULL.zone_levels(z).collect());
        let levels_at = |t: usize| if t < held { &allowed } else { &every };
        let mut root = env.snapshot();
        if let Knowledge::Forecast(f) = &self.spec.knowledge {
            if let Some(day) = root.day() {
                let m0 = env.step_index() as usize * env.control_step_min();
                let lead = h * env.control_step_min();
                let forecast = f.forecast(day, m0, lead, &mut self.rng);
                root.set_day(Arc::new(forecast))?;
            }
        }
        let model = model_of(&mut self.model)?;
        if self.spec.observed {
            // What the observation shows: the air temperatures, the mass at them.
            model.restore(&root)?;
            let air = *model.building().temps();
            model.building_mut().set_temps(air);
            root = model.snapshot();
        }
        let project = |t: usize, levels: Levels| -> Levels {
            std::array::from_fn(|z| nearest(&levels_at(t)[z], levels[z]))
        };
        // Starting plans: the last plan shifted by a step, holding the levels, all off.
        let now = env.building().levels();
        let mut shifted: Vec<Levels> = self.plan.iter().skip(1).copied().collect();
        let last = shifted.last().copied().unwrap_or(now);
        shifted.resize(h, last);
        shifted.truncate(h);
        let mut best: Option<(f64, Vec<Levels>)> = None;
        for start in [shifted, vec![now; h], vec![[0; N_ZONES]; h]] {
            let start: Vec<Levels> = start
                .into_iter()
                .enumerate()
                .map(|(t, l)| project(t, l))
                .collect();
            let v = simulate(model, &root, &start, &mut self.rollout_steps)?;
            if best.as_ref().is_none_or(|(b, _)| v > *b) {
                best = Some((v, start));
            }
        }
        let Some((_, plan)) = best else {
            return Err(SimError::NotReset);
        };
        self.plan = plan;
        self.trial.clone_from(&self.plan);
        self.starts.resize_with(n_blocks, || root.clone());
        self.starts[0] = root;
        self.prefix.resize(n_blocks, 0.0);
        self.refresh(0, block)?;
        for _ in 0..self.spec.settings.sweeps {
            let mut improved = false;
            for b in 0..n_blocks {
                let range = b * block..((b + 1) * block).min(h);
                for z in 0..N_ZONES {
                    let mut choice: Option<(f64, u8)> = None;
                    for &l in &levels_at(b * block)[z] {
                        if self.plan[range.clone()].iter().all(|s| s[z] == l) {
                            continue;
                        }
                        self.trial[b * block..].copy_from_slice(&self.plan[b * block..]);
                        for s in &mut self.trial[range.clone()] {
                            s[z] = l;
                        }
                        let v = self.prefix[b]
                            + simulate(
                                model_of(&mut self.model)?,
                                &self.starts[b],
                                &self.trial[b * block..],
                                &mut self.rollout_steps,
                            )?;
                        let bar = choice.map_or(self.total, |(c, _)| c);
                        if v > bar + 1e-9 {
                            choice = Some((v, l));
                        }
                    }
                    if let Some((_, l)) = choice {
                        for s in &mut self.plan[range.clone()] {
                            s[z] = l;
                        }
                        self.refresh(b, block)?;
                        improved = true;
                    }
                }
            }
            if !improved {
                break;
            }
        }
        JointAction::from_levels(self.plan[0])
            .map_err(|e| SimError::InvalidInput(format!("the plan's first action: {e}")))
    }

    /// Re-simulate the incumbent from block `from`: the block starts after it, the
    /// prefix rewards and the total.
    fn refresh(&mut self, from: usize, block: usize) -> Result<(), SimError> {
        let model = model_of(&mut self.model)?;
        model.restore(&self.starts[from])?;
        let mut total = self.prefix[from];
        for t in from * block..self.plan.len() {
            if t % block == 0 && t / block > from {
                model.save(&mut self.starts[t / block]);
                self.prefix[t / block] = total;
            }
            total += model
                .step(JointAction::from_levels(self.plan[t]).map_err(bad_plan)?)?
                .reward;
            self.rollout_steps += 1;
        }
        self.total = total;
        Ok(())
    }
}

/// The planning model, or why it could not be built.
fn model_of(model: &mut Result<Env, String>) -> Result<&mut Env, SimError> {
    model
        .as_mut()
        .map_err(|e| SimError::InvalidInput(format!("the planning model: {e}")))
}

fn bad_plan(e: hvacrl_schema::SchemaError) -> SimError {
    SimError::InvalidInput(format!("a plan step: {e}"))
}

/// The reward of `plan` from `from`, simulated on `model`.
fn simulate(
    model: &mut Env,
    from: &EnvSnapshot,
    plan: &[Levels],
    steps: &mut u64,
) -> Result<f64, SimError> {
    model.restore(from)?;
    let mut total = 0.0;
    for levels in plan {
        total += model
            .step(JointAction::from_levels(*levels).map_err(bad_plan)?)?
            .reward;
    }
    *steps += plan.len() as u64;
    Ok(total)
}

/// The allowed level closest to `level` (the lower one on a tie); `level` itself when the
/// set is empty (masks always allow a level per FCU).
fn nearest(allowed: &[u8], level: u8) -> u8 {
    allowed
        .iter()
        .copied()
        .min_by_key(|&l| ((l as i16 - level as i16).abs(), l))
        .unwrap_or(level)
}

impl Controller for Mpc {
    fn name(&self) -> &str {
        self.spec.name
    }

    fn masked(&self) -> bool {
        self.spec.masked
    }

    fn reset(&mut self, seed: u64) {
        self.plan.clear();
        self.rng = Rng::derive(seed, 0x6d70_6366);
    }

    fn act(&mut self, env: &Env, _: &ObsWindow, mask: Mask) -> JointAction {
        match self.decide(env, mask) {
            Ok(a) => a,
            Err(e) => {
                self.error = Some(format!("{}: planning failed: {e}", self.spec.name));
                JointAction::OFF
            }
        }
    }

    fn take_error(&mut self) -> Option<SimError> {
        self.error.take().map(SimError::Controller)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_sim::record::{DataSource, Record};

    fn setup() -> (Config, Arc<DayLibrary>) {
        let mut cfg = Config::defaults();
        cfg.mpc.horizon_steps = 6;
        cfg.mpc.block_steps = 3;
        cfg.mpc.sweeps = 1;
        let record = Record::load(&DataSource::Embedded).expect("embedded record");
        let lib = Arc::new(DayLibrary::build(&record, &cfg).expect("days"));
        (cfg, lib)
    }

    #[test]
    fn nearest_prefers_the_closest_then_the_lower_level() {
        assert_eq!(nearest(&[0, 1, 2, 3], 2), 2);
        assert_eq!(nearest(&[1, 3], 2), 1);
        assert_eq!(nearest(&[3], 0), 3);
        assert_eq!(nearest(&[0, 3], 1), 0);
        assert_eq!(nearest(&[], 2), 2);
    }

    /// `mpc-forecast-observed` is the forecast planner planning from the air temperatures
    /// with the mass at them: at the start of a day (mass = air) it decides as
    /// `mpc-forecast` does; later in the day the building's mass has drifted from its air
    /// and the two plan from different states.
    #[test]
    fn the_observed_planner_differs_from_the_forecast_planner_only_in_its_state() {
        let (cfg, lib) = setup();
        let spec = MpcSpec::of(MpcController::MpcForecastObserved, &cfg, &lib).unwrap();
        assert!(spec.observed && !spec.masked);
        assert!(
            !MpcSpec::of(MpcController::MpcForecast, &cfg, &lib)
                .unwrap()
                .observed
        );
        let mut observed = Mpc::new(&cfg, &lib, spec);
        let mut full = Mpc::new(
            &cfg,
            &lib,
            MpcSpec::of(MpcController::MpcForecast, &cfg, &lib).unwrap(),
        );
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        let day = lib.heldout()[0];
        env.reset(day, 1).unwrap();
        observed.reset(1);
        full.reset(1);
        let obs = *env.obs();
        assert_eq!(env.building().mass_temps(), env.building().temps());
        assert_eq!(
            observed.act(&env, &obs, Mask::FULL),
            full.act(&env, &obs, Mask::FULL)
        );
        let mut drift = 0f64;
        for _ in 0..60 {
            env.step(JointAction::from_levels([2; N_ZONES]).unwrap())
                .unwrap();
            let b = env.building();
            drift = b
                .mass_temps()
                .iter()
                .zip(b.temps())
                .map(|(m, a)| (m - a).abs())
                .fold(0.0, f64::max);
        }
        assert!(
            drift > 0.1,
            "the mass follows its air with a lag ({drift} K)"
        );
        assert!(observed.take_error().is_none() && full.take_error().is_none());
    }

    /// The oracle's plan is what it predicts: its predicted reward of the first step is the
    /// reward the real env then gives (same inputs, no other randomness), and the reward
    /// it reports for its plan matches a fresh simulation of it.
    #[test]
    fn the_oracle_predicts_its_own_steps_exactly() {
        let (cfg, lib) = setup();
        let spec = MpcSpec::of(MpcController::MpcOracle, &cfg, &lib).unwrap();
        let mut mpc = Mpc::new(&cfg, &lib, spec);
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        let day = lib.heldout()[0];
        env.reset(day, 3).unwrap();
        mpc.reset(3);
        for _ in 0..30 {
            env.step(JointAction::OFF).unwrap();
        }
        let a = mpc.act(&env, &env.obs().clone(), Mask::FULL);
        assert!(mpc.take_error().is_none());
        let predicted = mpc.total;
        let mut check = Env::new(&cfg, lib.clone()).unwrap();
        check.restore(&env.snapshot()).unwrap();
        let mut sim = 0.0;
        for levels in mpc.plan().to_vec() {
            sim += check
                .step(JointAction::from_levels(levels).unwrap())
                .unwrap()
                .reward;
        }
        assert!((sim - predicted).abs() < 1e-9, "{sim} vs {predicted}");
        assert_eq!(JointAction::from_levels(mpc.plan()[0]).unwrap(), a);
        assert!(mpc.rollout_steps() > 0);
    }

    /// `mask_scope`: "horizon" holds every planned step to the mask, "first-block" only
    /// the first block; with an all-off mask after 40 steps off, the first-block plan
    /// switches fans on later (it counts on them), and both execute only masked levels.
    #[test]
    fn the_mask_scope_says_which_planned_steps_keep_to_the_mask() {
        let (mut cfg, lib) = setup();
        let day = lib.heldout()[0];
        let low = Mask::from_zone_sets([0b0001; N_ZONES]).unwrap();
        let mut plans = Vec::new();
        for scope in [MaskScope::Horizon, MaskScope::FirstBlock] {
            cfg.mpc.mask_scope = scope;
            let spec = MpcSpec::of(MpcController::MaskedMpcOracle, &cfg, &lib).unwrap();
            assert_eq!(spec.mask_scope, scope);
            let mut mpc = Mpc::new(&cfg, &lib, spec);
            let mut env = Env::new(&cfg, lib.clone()).unwrap();
            env.reset(day, 3).unwrap();
            mpc.reset(3);
            for _ in 0..40 {
                env.step(JointAction::OFF).unwrap();
            }
            let a = mpc.act(&env, &env.obs().clone(), low);
            assert!(mpc.take_error().is_none());
            assert!(
                low.contains(a),
                "{scope:?}: executed {a:?} outside the mask"
            );
            let block = cfg.mpc.block_steps as usize;
            assert!(mpc.plan()[..block]
                .iter()
                .all(|s| s.iter().all(|&l| l <= 1)));
            plans.push(mpc.plan().to_vec());
        }
        assert!(
            plans[0].iter().all(|s| s.iter().all(|&l| l <= 1)),
            "horizon: {:?}",
            plans[0]
        );
        let block = cfg.mpc.block_steps as usize;
        assert!(
            plans[1][block..].iter().any(|s| s.iter().any(|&l| l > 0)),
            "first-block: later blocks never left the mask: {:?}",
            plans[1]
        );
    }

    /// The forecast replaces only the horizon's minutes; persistence holds occupancy and
    /// supply water; zero error keeps the recorded weather; the draws are per seed.
    #[test]
    fn forecasts_change_only_the_horizon() {
        let (mut cfg, lib) = setup();
        cfg.mpc.outdoor_error_c = 0.0;
        cfg.mpc.irradiance_error = 0.0;
        let f = Forecaster::new(&cfg.mpc, &lib).unwrap();
        let day = lib.day(lib.heldout()[0]);
        let mut rng = Rng::seed_from_u64(1);
        let g = f.forecast(day, 100, 60, &mut rng);
        assert_eq!(g.outdoor_c, day.outdoor_c);
        assert_eq!(g.wall_irradiance_w_m2, day.wall_irradiance_w_m2);
        assert_eq!(g.occupancy[..=100], day.occupancy[..=100]);
        assert_eq!(g.occupancy[161..], day.occupancy[161..]);
        assert!(g.occupancy[101..=160]
            .iter()
            .all(|o| *o == day.occupancy[100]));
        assert!(g.supply_water_c[101..=160]
            .iter()
            .all(|&t| t == day.supply_water_c[100]));
        cfg.mpc.outdoor_error_c = 1.0;
        cfg.mpc.occupancy_forecast = OccupancyForecast::Profile;
        let f = Forecaster::new(&cfg.mpc, &lib).unwrap();
        let g = f.forecast(day, 100, 60, &mut Rng::seed_from_u64(1));
        let h = f.forecast(day, 100, 60, &mut Rng::seed_from_u64(1));
        assert_eq!(g.outdoor_c, h.outdoor_c, "deterministic per stream");
        let err_at = |m: usize| g.outdoor_c[m] - day.outdoor_c[m];
        assert!(
            (err_at(160) / err_at(115) - 2.0).abs() < 1e-9,
            "error grows with √lead"
        );
        assert_eq!(g.occupancy[130], f.profile[130]);
    }
}
