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
    /// most of the step's minutes (missing minutes hold the last logged level; 0 before any).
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

/// The most frequent level among per-level minute counts, ties to the higher level; `None`
/// when every count is zero. Shared by every reader of the logged levels, so that "the
/// level that ran most of a control step" means one thing everywhere.
pub fn majority_level(counts: &[u32; 4]) -> Option<u8> {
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

/// The recorded operators' action for control step `step` of the env's current day.
pub fn record_action(env: &Env, step: u32, last: &mut [u8; N_ZONES]) -> JointAction {
    let Some(day) = env.day() else {
        return JointAction::OFF;
    };
    let per = (day.minutes() as u32 / env.steps_per_episode().max(1)) as usize;
    let m0 = step as usize * per;
    let mut levels = [0u8; N_ZONES];
    for z in 0..N_ZONES {
        let mut counts = [0u32; 4];
        for m in m0..(m0 + per).min(day.minutes()) {
            if let Some(l) = day.record_levels[m][z] {
                last[z] = l.min(3);
            }
            counts[last[z] as usize] += 1;
        }
        levels[z] = majority_level(&counts).unwrap_or(last[z]);
    }
    JointAction::from_levels(levels).unwrap_or(JointAction::OFF)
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
