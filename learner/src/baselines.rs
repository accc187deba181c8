//! The bars a learner has to clear: the fixed policies (`off`, `high`) and the **tuned
//! rule**, a per-zone thermostat whose parameters are searched on the training days under
//! the task's own reward (`[tuned_rule]`).
//!
//! The search runs every candidate of the grid on every training day × `seeds` noisy
//! starts and keeps, per candidate, the sums the reward is linear in (occupancy-weighted
//! PPD over steps, charged energy): the reward at any λ is then exact without simulating
//! again, which is what the λ sweep of `hvacrl tune-rule` uses.

use std::sync::Arc;

use hvacrl_config::Config;
use hvacrl_mask::source::FullSource;
use hvacrl_schema::layout::{self, ObsWindow};
use hvacrl_schema::{JointAction, Mask};
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::N_ZONES;
use rayon::prelude::*;
use serde::Serialize;

use crate::agents::{RecordPolicy, RuleController};
use crate::error::LearnError;
use crate::eval::run_episode;
use hvacrl_sim::control::Controller;

/// The thermostat family's parameters (shared by the seven zones).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ThermostatParams {
    /// Zone air setpoint, °C.
    pub setpoint_c: f64,
    /// Hysteresis: on above setpoint + band/2, off below setpoint − band/2, K.
    pub dead_band_k: f64,
    /// One fan level more per this many K above the on threshold, K.
    pub level_step_k: f64,
    /// Off while the zone is empty.
    pub off_when_empty: bool,
}

impl std::fmt::Display for ThermostatParams {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "setpoint {:.1} °C, dead band {:.1} K, level step {:.1} K, {}",
            self.setpoint_c,
            self.dead_band_k,
            self.level_step_k,
            if self.off_when_empty {
                "off when empty"
            } else {
                "on when empty"
            }
        )
    }
}

/// A thermostat per zone with hysteresis and staged fan levels.
#[derive(Clone, Debug)]
pub struct Thermostat {
    name: String,
    params: ThermostatParams,
    on: [bool; N_ZONES],
}

impl Thermostat {
    pub fn new(name: impl Into<String>, params: ThermostatParams) -> Thermostat {
        Thermostat {
            name: name.into(),
            params,
            on: [false; N_ZONES],
        }
    }

    /// The levels for zone temperatures `temps` and occupancy `occ` (updates the
    /// hysteresis state).
    pub fn levels(&mut self, temps: &[f32], occ: &[f32]) -> [u8; N_ZONES] {
        let p = self.params;
        let on_at = p.setpoint_c + p.dead_band_k / 2.0;
        let off_at = p.setpoint_c - p.dead_band_k / 2.0;
        std::array::from_fn(|z| {
            let t = temps[z] as f64;
            if !t.is_finite() || (p.off_when_empty && occ[z] <= 0.0) {
                self.on[z] = false;
                return 0;
            }
            if t > on_at {
                self.on[z] = true;
            } else if t < off_at {
                self.on[z] = false;
            }
            if !self.on[z] {
                return 0;
            }
            let above = ((t - on_at) / p.level_step_k).floor().max(0.0);
            (1.0 + above).min(3.0) as u8
        })
    }
}

impl Controller for Thermostat {
    fn name(&self) -> &str {
        &self.name
    }
    fn reset(&mut self, _: u64) {
        self.on = [false; N_ZONES];
    }
    fn act(&mut self, _: &Env, obs: &ObsWindow, _: Mask) -> JointAction {
        let newest = layout::newest(obs);
        let levels = self.levels(
            &newest[layout::ZONE_TEMP.range()],
            &newest[layout::OCCUPANCY.range()],
        );
        JointAction::from_levels(levels).unwrap_or(JointAction::OFF)
    }
}

/// One joint action at every step (`off`, `high`).
#[derive(Clone, Debug)]
pub struct FixedAction {
    name: &'static str,
    action: JointAction,
}

impl FixedAction {
    /// Every FCU off.
    pub fn off() -> FixedAction {
        FixedAction {
            name: "off",
            action: JointAction::OFF,
        }
    }
    /// Every FCU at high.
    pub fn high() -> FixedAction {
        FixedAction {
            name: "high",
            action: JointAction::ALL_HIGH,
        }
    }
}

impl Controller for FixedAction {
    fn name(&self) -> &str {
        self.name
    }
    fn act(&mut self, _: &Env, _: &ObsWindow, _: Mask) -> JointAction {
        self.action
    }
}

/// A policy's totals over the tuning days × seeds: what the reward is linear in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Totals {
    /// Episodes summed.
    pub episodes: usize,
    /// Mean over episodes of the day's mean occupancy-weighted PPD, %.
    pub mean_ppd: f64,
    /// Mean HVAC energy per day (fans + pump + heat pump), kWh.
    pub energy_kwh: f64,
    /// Mean fan energy per day, kWh.
    pub fan_kwh: f64,
    /// Mean over episodes of the sum of the steps' PPD (the comfort part of the return).
    pub ppd_sum: f64,
    /// Mean over episodes of the sum of the steps' charged mean power, kW (the energy
    /// part of the return before λ).
    pub charged_kw_sum: f64,
    /// Mean return at the configured λ.
    pub reward: f64,
}

impl Totals {
    /// The mean day's return at weight `lambda_p`: exact, the reward being linear in λ.
    pub fn reward_at(&self, lambda_p: f64) -> f64 {
        -self.ppd_sum - lambda_p * self.charged_kw_sum
    }
}

/// Run `make`'s controller on every (day, seed) and total it.
pub fn totals(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    days: &[usize],
    seeds: &[u64],
    make: &(dyn Fn() -> Box<dyn Controller> + Sync),
) -> Result<Totals, LearnError> {
    let jobs: Vec<(usize, u64)> = days
        .iter()
        .flat_map(|&d| seeds.iter().map(move |&s| (d, s)))
        .collect();
    let eps = jobs
        .par_iter()
        .map(|&(day, seed)| {
            let mut env = Env::new(cfg, library.clone())?;
            let mut ctl = make();
            let (ep, _) = run_episode(
                &mut env,
                &FullSource,
                ctl.as_mut(),
                day,
                seed,
                cfg.dqn.gamma,
                false,
            )?;
            Ok::<_, LearnError>(ep)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let steps = cfg.episodes.steps_per_episode() as f64;
    let per_hour = 60.0 / cfg.episodes.control_step_min as f64;
    let n = eps.len().max(1) as f64;
    let mut t = Totals {
        episodes: eps.len(),
        ..Totals::default()
    };
    for e in &eps {
        t.mean_ppd += e.mean_ppd / n;
        t.energy_kwh += e.energy_kwh / n;
        t.fan_kwh += e.fan_kwh / n;
        t.ppd_sum += e.mean_ppd * steps / n;
        t.charged_kw_sum += cfg.reward.energy.charged(e.energy_kwh, e.fan_kwh) * per_hour / n;
        t.reward += e.reward / n;
    }
    Ok(t)
}

/// One candidate of the search.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Candidate {
    pub params: ThermostatParams,
    pub totals: Totals,
}

/// The search's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct RuleSearch {
    /// Every candidate, in grid order.
    pub candidates: Vec<Candidate>,
    /// Index of the best candidate at the configured λ.
    pub best: usize,
    /// The reference policies on the same days and starts.
    pub off: Totals,
    pub high: Totals,
    pub record: Totals,
    pub rule: Totals,
    /// Library day indices and seeds searched over.
    pub days: Vec<usize>,
    pub seeds: Vec<u64>,
}

impl RuleSearch {
    /// The best candidate at the configured λ.
    pub fn best(&self) -> &Candidate {
        &self.candidates[self.best]
    }

    /// The best candidate at weight `lambda_p`.
    pub fn best_at(&self, lambda_p: f64) -> &Candidate {
        let mut best = &self.candidates[0];
        for c in &self.candidates {
            if c.totals.reward_at(lambda_p) > best.totals.reward_at(lambda_p) {
                best = c;
            }
        }
        best
    }
}

/// The grid of `[tuned_rule]`.
pub fn grid(cfg: &Config) -> Vec<ThermostatParams> {
    let r = &cfg.tuned_rule;
    let mut out = Vec::new();
    for &setpoint_c in &r.setpoints_c {
        for &dead_band_k in &r.dead_bands_k {
            for &level_step_k in &r.level_steps_k {
                for &off_when_empty in &r.off_when_empty {
                    out.push(ThermostatParams {
                        setpoint_c,
                        dead_band_k,
                        level_step_k,
                        off_when_empty,
                    });
                }
            }
        }
    }
    out
}

/// Search the `[tuned_rule]` grid on library days `days` (the training days) under the
/// task's reward, `[tuned_rule] seeds` starts per day (seeds distinct from the
/// evaluation's 0, 1, …: 1,000,000 + i). `progress(done, total)` after each candidate.
pub fn search(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    days: &[usize],
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<RuleSearch, LearnError> {
    if days.is_empty() {
        return Err(LearnError::Invalid(
            "the tuned rule needs at least one training day".into(),
        ));
    }
    let seeds: Vec<u64> = (0..cfg.tuned_rule.seeds as u64)
        .map(|i| 1_000_000 + i)
        .collect();
    let params = grid(cfg);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let candidates = params
        .par_iter()
        .map(|&p| {
            let t = totals(cfg, library, days, &seeds, &|| {
                Box::new(Thermostat::new("tuned-rule", p))
            })?;
            let k = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(k, params.len());
            Ok(Candidate {
                params: p,
                totals: t,
            })
        })
        .collect::<Result<Vec<_>, LearnError>>()?;
    let mut best = 0;
    for (i, c) in candidates.iter().enumerate() {
        if c.totals.reward > candidates[best].totals.reward {
            best = i;
        }
    }
    let off = totals(cfg, library, days, &seeds, &|| Box::new(FixedAction::off()))?;
    let high = totals(
        cfg,
        library,
        days,
        &seeds,
        &|| Box::new(FixedAction::high()),
    )?;
    let record = totals(cfg, library, days, &seeds, &|| {
        Box::<RecordPolicy>::default()
    })?;
    let rule = totals(cfg, library, days, &seeds, &|| {
        Box::new(RuleController::default())
    })?;
    Ok(RuleSearch {
        candidates,
        best,
        off,
        high,
        record,
        rule,
        days: days.to_vec(),
        seeds,
    })
}

/// One λ of the sweep: the fixed policies' and the tuned rule's returns at that weight.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SweepRow {
    pub lambda_p: f64,
    pub off: f64,
    pub high: f64,
    pub record: f64,
    pub rule: f64,
    /// The best thermostat at this λ.
    pub tuned: Candidate,
    pub tuned_reward: f64,
    /// Neither all-off nor all-high is the best of these, and the recorded operators and
    /// the tuned rule both beat all-off.
    pub admissible: bool,
}

/// The returns at each λ of `lambdas`.
pub fn sweep(search: &RuleSearch, lambdas: &[f64]) -> Vec<SweepRow> {
    lambdas
        .iter()
        .map(|&l| {
            let tuned = *search.best_at(l);
            let (off, high, record, rule) = (
                search.off.reward_at(l),
                search.high.reward_at(l),
                search.record.reward_at(l),
                search.rule.reward_at(l),
            );
            let tuned_reward = tuned.totals.reward_at(l);
            let best_other = record.max(rule).max(tuned_reward);
            SweepRow {
                lambda_p: l,
                off,
                high,
                record,
                rule,
                tuned,
                tuned_reward,
                admissible: best_other > off
                    && best_other > high
                    && record > off
                    && tuned_reward > off,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_thermostat_has_hysteresis_stages_and_turns_off_when_empty() {
        let p = ThermostatParams {
            setpoint_c: 25.0,
            dead_band_k: 1.0,
            level_step_k: 1.0,
            off_when_empty: true,
        };
        let mut t = Thermostat::new("t", p);
        let occ = [1.0f32; N_ZONES];
        // Below the on threshold (25.5) from off: stays off.
        let l = t.levels(&[25.4, 25.6, 26.6, 27.7, 30.0, 24.0, 25.6], &occ);
        assert_eq!(l, [0, 1, 2, 3, 3, 0, 1]);
        // Inside the band after being on: stays on at low; below 24.5: off.
        let l = t.levels(&[25.4, 25.0, 24.4, 25.4, 25.4, 25.4, 25.6], &occ);
        assert_eq!(l, [0, 1, 0, 1, 1, 0, 1]);
        // Empty zones are off whatever their temperature.
        let mut empty = occ;
        empty[6] = 0.0;
        let l = t.levels(&[25.4, 25.0, 24.4, 25.4, 25.4, 25.4, 29.0], &empty);
        assert_eq!(l[6], 0);
        let mut keep = Thermostat::new(
            "t",
            ThermostatParams {
                off_when_empty: false,
                ..p
            },
        );
        assert_eq!(keep.levels(&[29.0; N_ZONES], &[0.0; N_ZONES]), [3; N_ZONES]);
    }

    #[test]
    fn totals_reproduce_the_return_at_the_configured_lambda() {
        let cfg = Config::defaults();
        let lib = crate::testing::embedded_library(&cfg);
        let days = &lib.train()[..2];
        for make in [
            &(|| Box::new(FixedAction::high()) as Box<dyn Controller>)
                as &(dyn Fn() -> Box<dyn Controller> + Sync),
            &|| Box::<RecordPolicy>::default() as Box<dyn Controller>,
        ] {
            let t = totals(&cfg, &lib, days, &[7, 8], make).expect("totals");
            assert_eq!(t.episodes, 4);
            let r = t.reward_at(cfg.reward.lambda_p);
            assert!(
                (r - t.reward).abs() < 1e-6 * t.reward.abs().max(1.0),
                "linear reward {r} vs simulated {}",
                t.reward
            );
        }
    }

    /// A whole held-out day: the oracle beats a reasonable thermostat and all off, the
    /// masked oracle stays inside its (off-or-low) mask and still beats all off, and the
    /// decision time is recorded.
    #[test]
    fn the_oracle_beats_a_thermostat_and_keeps_inside_its_mask() {
        let mut cfg = Config::defaults();
        cfg.mpc.horizon_steps = 6;
        cfg.mpc.block_steps = 3;
        cfg.mpc.sweeps = 1;
        let lib = crate::testing::embedded_library(&cfg);
        let day = lib.heldout()[0];
        let full = FullSource;
        let mut env = Env::new(&cfg, lib.clone()).unwrap();
        let run = |env: &mut Env,
                   ctl: &mut dyn Controller,
                   source: &dyn hvacrl_mask::source::MaskSource| {
            run_episode(env, source, ctl, day, 1, 0.95, true).unwrap()
        };
        let planner = |which| {
            let spec = hvacrl_planner::MpcSpec::of(which, &cfg, &lib).unwrap();
            hvacrl_planner::Mpc::new(&cfg, &lib, spec)
        };
        let mut oracle = planner(hvacrl_config::MpcController::MpcOracle);
        let (o, _) = run(&mut env, &mut oracle, &full);
        let mut rule = Thermostat::new(
            "thermostat",
            ThermostatParams {
                setpoint_c: 25.0,
                dead_band_k: 1.0,
                level_step_k: 1.0,
                off_when_empty: true,
            },
        );
        let (t, _) = run(&mut env, &mut rule, &full);
        let mut off = FixedAction::off();
        let (z, _) = run(&mut env, &mut off, &full);
        assert!(
            o.reward > t.reward,
            "oracle {} vs thermostat {}",
            o.reward,
            t.reward
        );
        assert!(
            o.reward > z.reward,
            "oracle {} vs off {}",
            o.reward,
            z.reward
        );
        // A mask allowing off or low only: the masked oracle's levels stay in it.
        let low =
            hvacrl_mask::source::FixedSource(Mask::from_zone_sets([0b0011; N_ZONES]).unwrap());
        let mut masked = planner(hvacrl_config::MpcController::MaskedMpcOracle);
        let (m, traces) = run(&mut env, &mut masked, &low);
        assert!(traces.iter().all(|t| t.levels.iter().all(|&l| l <= 1)));
        assert!(
            m.reward > z.reward,
            "masked oracle {} vs off {}",
            m.reward,
            z.reward
        );
        assert!(o.decision_ms.is_some_and(|ms| ms > 0.0));
    }
}
