//! Fixed policies for running recorded days: the simulator's own baselines.

use hvacrl_schema::{JointAction, Mask, Rng};

use crate::env::{Env, EpisodeSummary, StepOut};
use crate::{SimError, N_ZONES};

/// A policy that needs no learning.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FixedPolicy {
    /// Every FCU off.
    Off,
    /// Every FCU at high.
    High,
    /// A uniformly random joint action every step.
    Random,
    /// The recorded operators: the logged fan levels, per control step the level that ran
    /// most of the step's logged minutes (a step with none holds the last logged level; 0
    /// before any).
    Record,
}

impl std::str::FromStr for FixedPolicy {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "off" => Ok(FixedPolicy::Off),
            "high" => Ok(FixedPolicy::High),
            "random" => Ok(FixedPolicy::Random),
            "record" => Ok(FixedPolicy::Record),
            other => Err(format!(
                "unknown policy {other:?}: expected off, high, random or record"
            )),
        }
    }
}

/// One simulated day.
#[derive(Clone, Debug)]
pub struct DayRun {
    pub steps: Vec<StepOut>,
    pub summary: EpisodeSummary,
}

/// The level that ran most of a run of minutes, over the minutes with a logged level
/// (ties to the higher level); `None` when none is logged. The one rule for "the level of a
/// control step" wherever the logged levels are read.
pub fn majority_level(levels: impl IntoIterator<Item = Option<u8>>) -> Option<u8> {
    let mut counts = [0u32; 4];
    for l in levels.into_iter().flatten() {
        counts[(l as usize).min(3)] += 1;
    }
    if counts.iter().all(|&c| c == 0) {
        return None;
    }
    let mut best = 0;
    for l in 0..4 {
        if counts[l] >= counts[best] {
            best = l;
        }
    }
    Some(best as u8)
}

/// The recorded operators' action for control step `step` of the env's current day: per
/// zone the [`majority_level`] of the step's minutes; a zone with no logged minute in the
/// step holds `last` (its last logged level, updated here).
pub fn record_action(env: &Env, step: u32, last: &mut [u8; N_ZONES]) -> JointAction {
    let Some(day) = env.day() else {
        return JointAction::OFF;
    };
    let per = env.control_step_min();
    let m0 = (step as usize * per).min(day.minutes());
    let m1 = (m0 + per).min(day.minutes());
    for z in 0..N_ZONES {
        if let Some(l) = majority_level(day.record_levels[m0..m1].iter().map(|r| r[z])) {
            last[z] = l;
        }
    }
    JointAction::from_levels(*last).unwrap_or(JointAction::OFF)
}

/// Run `policy` on record day `day` (library index) from reset to the end of the day.
pub fn run_day(
    env: &mut Env,
    day: usize,
    policy: FixedPolicy,
    seed: u64,
) -> Result<DayRun, SimError> {
    env.reset(day, seed)?;
    let mut rng = Rng::derive(seed, 0x706f6c);
    let mut last = [0u8; N_ZONES];
    let mut steps = Vec::with_capacity(env.steps_per_episode() as usize);
    let mut summary = EpisodeSummary::default();
    let hours = env.step_hours();
    for k in 0..env.steps_per_episode() {
        let a = match policy {
            FixedPolicy::Off => JointAction::OFF,
            FixedPolicy::High => JointAction::ALL_HIGH,
            FixedPolicy::Random => Mask::FULL.sample(&mut rng),
            FixedPolicy::Record => record_action(env, k, &mut last),
        };
        let out = env.step(a)?;
        summary.add(&out, hours);
        let done = out.done;
        steps.push(out);
        if done {
            break;
        }
    }
    Ok(DayRun { steps, summary })
}
