//! The run bookkeeping the learners share: PPO / A2C ([`crate::pg`]) and the pipeline
//! learner of the DQN family (`hvacrl_pipeline::learner`).
//!
//! - what a run is and where its files go: [`TrainSpec`] (with the DQN loop's
//!   [`Monitor`]);
//! - progress and time: [`Counters`], [`Progress`] (the one-process loops; how it differs from the
//!   pipeline learner's `LearnerProgress` is said there) and [`Timings`];
//! - the run directory: its files ([`checkpoint_path`], [`replay_path`], [`demos_path`],
//!   the training curve), the disk a run needs ([`DiskNeeds`]), the checkpoints' schema
//!   fingerprint check, and preparing the directory;
//! - episode bookkeeping: the training day and start of each episode;
//! - DQN-family checkpoints and `--resume` ([`CheckpointMeta`], [`load_qnetwork`], and the
//!   learner state a run starts from), shared by the one-process loop and the pipeline
//!   learner.

mod episode;
mod files;
mod progress;
mod resume;
mod spec;

pub use episode::start_episode;
pub use files::{check_checkpoint_fingerprint, mlp_checkpoint_bytes, prepare_run, write_curves};
pub use files::{checkpoint_path, demos_path, replay_path, DiskNeeds};
pub use progress::{Counters, Progress, Timings};
pub use resume::{load_qnetwork, CheckpointMeta};
pub use resume::{meta_of, new_or_resumed, open_replay, open_ring, save, Resumed};
pub use spec::{Monitor, TrainSpec};
