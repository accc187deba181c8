//! Progress and timing of a run.

use serde::{Deserialize, Serialize};

/// Progress of a one-process run, for bars and logs: PPO / A2C ([`crate::pg`]) report it to their callback.
///
/// Not merged with the pipeline learner's `hvacrl_pipeline::LearnerProgress`: this one
/// counts the environment steps the loop itself took (`env_steps`) and is a small `Copy`
/// value that is not serialised; `LearnerProgress` counts the transitions the learner consumed from its
/// workers (`consumed`), adds the transport's, snapshots', timing and per-worker counters,
/// and derives `Serialize` (and, holding the workers, is not `Copy`). `total`, `updates`,
/// `episodes`, `last_episode_reward`, `epsilon`, `loss` and `mean_q` carry the same
/// quantities in both (PPO / A2C report ε = 0 and a NaN mean Q).
#[derive(Clone, Copy, Debug, Default)]
pub struct Progress {
    pub env_steps: u64,
    pub total: u64,
    pub updates: u64,
    pub episodes: u64,
    pub last_episode_reward: f64,
    pub epsilon: f64,
    pub loss: f64,
    /// Mean Q(s, a) of the last update's batch (scaled units).
    pub mean_q: f64,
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
