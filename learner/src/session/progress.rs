//! Progress and timing of a run.

use serde::{Deserialize, Serialize};

/// The training counters a one-process run ([`Progress`]) and the pipeline learner
/// (`hvacrl_pipeline::LearnerProgress`, which flattens them into its JSON) both report.
/// PPO / A2C report ε = 0 and a NaN mean Q.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Counters {
    pub total: u64,
    pub updates: u64,
    pub episodes: u64,
    pub last_episode_reward: f64,
    pub epsilon: f64,
    pub loss: f64,
    /// Mean Q(s, a) of the last update's batch (scaled units).
    pub mean_q: f64,
}

impl Counters {
    /// A run of `total` steps with `updates` already done: no episode finished and no
    /// loss or mean Q yet (NaN).
    pub fn start(total: u64, updates: u64) -> Counters {
        Counters {
            total,
            updates,
            last_episode_reward: f64::NAN,
            loss: f64::NAN,
            mean_q: f64::NAN,
            ..Counters::default()
        }
    }
}

/// Progress of a one-process run, for bars and logs: PPO / A2C ([`crate::pg`]) report it to their callback.
///
/// Beside the [`Counters`] it counts the environment steps the loop itself took
/// (`env_steps`) and is a small `Copy` value that is not serialised; the pipeline
/// learner's `hvacrl_pipeline::LearnerProgress` counts instead the transitions it consumed
/// from its workers (`consumed`), adds the transport's, snapshots', timing and per-worker
/// counters, and derives `Serialize`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Progress {
    pub env_steps: u64,
    pub counters: Counters,
}

/// Where the time went, seconds.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Timings {
    pub total_s: f64,
    pub env_s: f64,
    pub mask_s: f64,
    pub act_s: f64,
    pub update_s: f64,
    pub replay_s: f64,
    /// The reference's episodes and the periodic greedy evaluations.
    #[serde(default)]
    pub monitor_s: f64,
    /// The teacher's decisions (`[dqn] teacher`).
    #[serde(default)]
    pub teacher_s: f64,
}
