//! The embedded model's prompts and its training text.
//!
//! The prompts and answers are the configured template's ([`super::template`]: `compact`
//! for the embedded model, `paper` for a real Llama), the same that `labels build` exports
//! and the decoder prompts with.
//!
//! # Examples
//!
//! - **record**: every 5-minute state of the record's non-held-out days, labelled with the
//!   kNN sets of the index over those days (leave-one-out, as `hvacrl labels build`), and
//!   for the direct-control task with the operators' logged levels;
//! - **simulator days**: episodes of the calibrated simulator over the same days, driven by
//!   a behaviour that acts inside the kNN mask on most steps and uniformly at random on the
//!   rest (so the states a learning controller visits are covered), each state labelled by
//!   the same kNN index; direct targets are the most frequent neighbour level per FCU.
//!
//! Unknown logged levels (room 3 has no fan record) get the rule "1 if occupied, else 0".

use std::sync::Arc;

use hvacrl_config::Config;
use hvacrl_schema::layout::{self, ObsWindow};
use hvacrl_schema::{JointAction, Mask, Rng, N_LEVELS, N_ZONES};
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;

use hvacrl_mask::dataset::Dataset;
use hvacrl_mask::knn::{KnnIndex, KnnLabel};
use hvacrl_mask::source::newest_step;

/// What the model is asked for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    /// Feasible level sets per FCU (the hierarchical method).
    Mask,
    /// One level per FCU (the paper's direct-LLM control baseline).
    Direct,
}

impl Task {
    /// The constant header of the embedded model's prompt.
    pub fn header(self) -> &'static str {
        match self {
            Task::Mask => "hvacrl: feasible fan-level sets per FCU for the state below\n",
            Task::Direct => "hvacrl: one fan level per FCU for the state below\n",
        }
    }

    /// Name on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Task::Mask => "mask",
            Task::Direct => "direct",
        }
    }
}

/// Ends the prompt; the answer follows.
pub const ANSWER_MARK: &str = "=>";

/// One training sequence: prefix + window (prompt) and the answer (target).
#[derive(Clone, Debug, PartialEq)]
pub struct Example {
    pub task: Task,
    pub prompt: Vec<u32>,
    pub target: Vec<u32>,
}

impl Example {
    /// Prompt then target.
    pub fn tokens(&self) -> Vec<u32> {
        let mut v = self.prompt.clone();
        v.extend_from_slice(&self.target);
        v
    }
}

fn rule_level(obs: &ObsWindow, zone: usize) -> u8 {
    u8::from(layout::newest(obs)[layout::OCCUPANCY.offset + zone] >= 0.5)
}

/// The logged levels, unknown ones by the rule.
pub fn logged_or_rule(obs: &ObsWindow, action: &[Option<u8>; N_ZONES]) -> JointAction {
    let mut lv = [0u8; N_ZONES];
    for z in 0..N_ZONES {
        lv[z] = action[z].unwrap_or_else(|| rule_level(obs, z)).min(3);
    }
    JointAction::from_levels(lv).unwrap_or_default()
}

/// The most frequent neighbour level per FCU (ties: the lower level); FCUs without any
/// known neighbour action by the rule.
pub fn modal_action(obs: &ObsWindow, label: &KnnLabel) -> JointAction {
    let mut lv = [0u8; N_ZONES];
    for z in 0..N_ZONES {
        let sh = &label.shares[z];
        if sh.iter().all(|&s| s <= 0.0) {
            lv[z] = rule_level(obs, z);
        } else {
            let mut best = 0;
            for l in 1..N_LEVELS {
                if sh[l] > sh[best] {
                    best = l;
                }
            }
            lv[z] = best as u8;
        }
    }
    JointAction::from_levels(lv).unwrap_or_default()
}

/// A state with its labels.
#[derive(Clone, Debug)]
pub struct Labelled {
    pub obs: ObsWindow,
    pub mask: Mask,
    /// Direct-control target.
    pub action: JointAction,
}

/// `mask` with each FCU's logged level (where known) added to its set.
pub fn with_logged(mask: Mask, logged: &[Option<u8>; N_ZONES]) -> Mask {
    let mut sets = [0u8; N_ZONES];
    for z in 0..N_ZONES {
        sets[z] = mask.zone_set(z) | logged[z].map_or(0, |l| 1 << l.min(3));
    }
    Mask::from_zone_sets(sets).unwrap_or(mask)
}

/// The record's states of `data` labelled by `index`; `leave_one_out` when `index` was
/// built on `data` itself.
pub fn record_states(data: &Dataset, index: &KnnIndex, leave_one_out: bool) -> Vec<Labelled> {
    (0..data.samples.len())
        .map(|i| {
            let obs = data.window(i);
            let label = index.label(&data.samples[i].step_features(), leave_one_out.then_some(i));
            Labelled {
                obs,
                mask: label.mask,
                action: logged_or_rule(&obs, &data.samples[i].action),
            }
        })
        .collect()
}

/// States of `days` simulated episodes over the library's training days, labelled by
/// `index`. `explore` is the share of steps with a uniformly random joint action.
pub fn simulated_states(
    cfg: &Config,
    library: Arc<DayLibrary>,
    index: &KnnIndex,
    days: usize,
    explore: f64,
    seed: u64,
) -> Result<Vec<Labelled>, hvacrl_sim::SimError> {
    let train: Vec<usize> = library.train().to_vec();
    if train.is_empty() || days == 0 {
        return Ok(Vec::new());
    }
    let mut env = Env::new(cfg, library)?;
    let mut rng = Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(days * env.steps_per_episode() as usize);
    for ep in 0..days {
        let day = train[rng.below(train.len() as u64) as usize];
        let mut obs = env.reset(day, Rng::derive(seed, ep as u64).below(u64::MAX))?;
        loop {
            let label = index.label(&newest_step(&obs), None);
            let action = modal_action(&obs, &label);
            out.push(Labelled {
                obs,
                mask: label.mask,
                action,
            });
            let act = if rng.uniform() < explore {
                Mask::FULL.sample(&mut rng)
            } else {
                label.mask.sample(&mut rng)
            };
            let step = env.step(act)?;
            if step.done {
                break;
            }
            obs = step.obs;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_logged_levels_follow_the_rule() {
        let obs = [0.5f32; layout::OBS_DIM];
        let mut unknown = [Some(2u8); N_ZONES];
        unknown[2] = None;
        let mut o = obs;
        o[4 * layout::STEP_DIM + layout::OCCUPANCY.offset + 2] = 0.0;
        assert_eq!(logged_or_rule(&o, &unknown).level(2), 0);
        assert_eq!(logged_or_rule(&obs, &unknown).level(2), 1);
        assert_eq!(logged_or_rule(&obs, &unknown).level(0), 2);
    }
}
