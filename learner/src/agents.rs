//! Controllers that act in an [`Env`]: the learned policies (greedy, for evaluation) and
//! the paper's non-learning baselines, behind [`Controller`] so evaluation treats them
//! alike.

use std::sync::Arc;

use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{JointAction, Mask, Rng};
use hvacrl_sim::control::Controller;
use hvacrl_sim::env::Env;
use hvacrl_sim::policy::record_action;
use hvacrl_sim::N_ZONES;

use crate::dqn::QNetwork;
use crate::nn::Workspace;

/// Uniform over all 16,384 actions (the paper's Full-Random cold start).
pub struct FullRandom {
    rng: Rng,
}

/// Uniform inside the mask (the paper's Masked-Random cold start).
pub struct MaskedRandom {
    rng: Rng,
}

impl FullRandom {
    pub fn new() -> FullRandom {
        FullRandom {
            rng: Rng::seed_from_u64(0),
        }
    }
}

impl Default for FullRandom {
    fn default() -> Self {
        Self::new()
    }
}

impl MaskedRandom {
    pub fn new() -> MaskedRandom {
        MaskedRandom {
            rng: Rng::seed_from_u64(0),
        }
    }
}

impl Default for MaskedRandom {
    fn default() -> Self {
        Self::new()
    }
}

impl Controller for FullRandom {
    fn name(&self) -> &str {
        "full-random"
    }
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::derive(seed, 0x6675_6c6c);
    }
    fn act(&mut self, _: &Env, _: &ObsWindow, _: Mask) -> JointAction {
        Mask::FULL.sample(&mut self.rng)
    }
}

impl Controller for MaskedRandom {
    fn name(&self) -> &str {
        "masked-random"
    }
    fn masked(&self) -> bool {
        true
    }
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::derive(seed, 0x6d61_736b);
    }
    fn act(&mut self, _: &Env, _: &ObsWindow, mask: Mask) -> JointAction {
        mask.sample(&mut self.rng)
    }
}

/// The recorded operators' fan levels.
#[derive(Default)]
pub struct RecordPolicy {
    last: [u8; N_ZONES],
}

impl Controller for RecordPolicy {
    fn name(&self) -> &str {
        "record"
    }
    fn reset(&mut self, _: u64) {
        self.last = [0; N_ZONES];
    }
    fn act(&mut self, env: &Env, _: &ObsWindow, _: Mask) -> JointAction {
        record_action(env, env.step_index(), &mut self.last)
    }
}

/// A rule-based occupancy controller: an FCU is off while its room is empty; in an
/// occupied room its level rises one step per `band_c` of air temperature above
/// `setpoint_c` (at least low, at most high).
#[derive(Clone, Copy, Debug)]
pub struct RuleController {
    pub setpoint_c: f64,
    pub band_c: f64,
}

impl Default for RuleController {
    /// 24 °C and 1 K bands: a common office cooling setpoint.
    fn default() -> Self {
        RuleController {
            setpoint_c: 24.0,
            band_c: 1.0,
        }
    }
}

impl Controller for RuleController {
    fn name(&self) -> &str {
        "rule"
    }
    fn act(&mut self, _: &Env, obs: &ObsWindow, _: Mask) -> JointAction {
        let newest = hvacrl_schema::layout::newest(obs);
        let temps = &newest[hvacrl_schema::layout::ZONE_TEMP.range()];
        let occ = &newest[hvacrl_schema::layout::OCCUPANCY.range()];
        let levels: [u8; N_ZONES] = std::array::from_fn(|z| {
            if occ[z] <= 0.0 {
                0
            } else {
                let over = (temps[z] as f64 - self.setpoint_c) / self.band_c;
                (over.ceil().clamp(1.0, 3.0)) as u8
            }
        });
        JointAction::from_levels(levels).unwrap_or(JointAction::OFF)
    }
}

/// A trained Q-network acting greedily (inside the mask when `masked`).
pub struct QPolicy {
    name: String,
    net: Arc<QNetwork>,
    masked: bool,
    ws: Workspace,
    /// Q-values are in reward units times this (`[dqn] reward_scale`).
    reward_scale: f64,
}

impl QPolicy {
    pub fn new(name: impl Into<String>, net: Arc<QNetwork>, masked: bool) -> QPolicy {
        QPolicy {
            name: name.into(),
            net,
            masked,
            ws: Workspace::default(),
            reward_scale: 1.0,
        }
    }

    /// The network learned `reward_scale` times the rewards (`[dqn] reward_scale`).
    pub fn with_reward_scale(mut self, reward_scale: f64) -> QPolicy {
        self.reward_scale = reward_scale;
        self
    }
}

impl Controller for QPolicy {
    fn name(&self) -> &str {
        &self.name
    }
    fn masked(&self) -> bool {
        self.masked
    }
    fn act(&mut self, _: &Env, obs: &ObsWindow, mask: Mask) -> JointAction {
        let m = if self.masked { mask } else { Mask::FULL };
        self.net
            .greedy(std::slice::from_ref(obs), &[m], &mut self.ws)[0]
    }
    fn q_value(&mut self, obs: &ObsWindow, action: JointAction) -> Option<f64> {
        let q = self.net.q_values(obs, &mut self.ws);
        q.get(action.index() as usize)
            .map(|&v| v as f64 / self.reward_scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rule_controller_follows_occupancy_and_temperature() {
        use hvacrl_schema::layout::{encode_step, window_of, StepValues};
        let v = StepValues {
            zone_temp_c: [22.0, 24.5, 25.5, 26.5, 30.0, 27.0, 23.0],
            occupancy: [3.0, 1.0, 1.0, 1.0, 1.0, 0.0, 2.0],
            outdoor_temp_c: 30.0,
            prev_levels: [0; N_ZONES],
            minute_of_day: 600.0,
            supply_water_c: 10.0,
            pump_freq_hz: 40.0,
        };
        let obs = window_of(&encode_step(&v));
        let cfg = hvacrl_config::Config::defaults();
        let lib = crate::testing::embedded_library(&cfg);
        let env = Env::new(&cfg, lib).expect("env");
        let a = RuleController::default().act(&env, &obs, Mask::FULL);
        assert_eq!(a.levels(), [1, 1, 2, 3, 3, 0, 1]);
    }
}
