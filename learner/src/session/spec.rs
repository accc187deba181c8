//! What a run is and where its files go.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::baselines::ThermostatParams;

/// What to train and where its files go.
#[derive(Clone, Debug)]
pub struct TrainSpec {
    /// Name in tables ("masked-dqn" or "dqn").
    pub algo: String,
    pub seed: u64,
    /// Environment steps of the run (overrides `[dqn] total_timesteps`).
    pub total_timesteps: u64,
    /// Directory for the replay file and checkpoints.
    pub dir: PathBuf,
    /// Checkpoint every this many environment steps (0: only at the end).
    pub checkpoint_every: u64,
    /// Continue from `dir`'s checkpoint and replay.
    pub resume: bool,
    /// Periodic greedy evaluation and the reference controller of the curves.
    pub monitor: Monitor,
    /// Set (by a signal handler) to stop early: the loop finishes the current step and
    /// update, commits the replay, writes the checkpoint and returns with
    /// `interrupted` set; `--resume` continues from there.
    pub stop: Option<&'static AtomicBool>,
}

impl TrainSpec {
    /// Whether [`TrainSpec::stop`] asks the loop to stop.
    pub fn stop_requested(&self) -> bool {
        self.stop.is_some_and(|s| s.load(Ordering::Relaxed))
    }
}

/// What a DQN-family run measures while it trains, for curves that show learning (SB3's
/// `EvalCallback`): a periodic greedy evaluation on the held-out days, also scored as the
/// difference to the reference controller on the same starts (the pipeline learner's
/// [`crate::train::HeldoutProbe`]).
#[derive(Clone, Debug, Default)]
pub struct Monitor {
    /// Evaluate the greedy policy every this many environment steps (0: never).
    pub eval_every: u64,
    /// Starts per held-out day of each evaluation (evaluation seeds `0..eval_seeds`, the
    /// final evaluation's first starts).
    pub eval_seeds: u32,
    /// The reference (the tuned rule): each training episode and each evaluation is also
    /// scored as the difference to this thermostat's reward on the same start.
    pub reference: Option<ThermostatParams>,
}
