//! The run directory: its files, the disk a run needs, the checkpoints' schema check, and
//! preparing the directory.

use std::path::{Path, PathBuf};

use hvacrl_config::Config;
use hvacrl_sim::episode::DayLibrary;

use super::spec::TrainSpec;
use crate::error::LearnError;
use crate::results::CurvePoint;

/// The checkpoint file of a run directory.
pub fn checkpoint_path(dir: &Path) -> PathBuf {
    dir.join("checkpoint.safetensors")
}

/// The replay file of a run directory.
pub fn replay_path(dir: &Path) -> PathBuf {
    dir.join("replay.bin")
}

/// The teacher's decisions of a run directory (`[dqn] teacher`; the replay format).
pub fn demos_path(dir: &Path) -> PathBuf {
    dir.join("demos.bin")
}

pub(super) fn curves_path(dir: &Path) -> PathBuf {
    dir.join("train_curve.json")
}

/// What one DQN run of `cfg` writes to disk at most: its replay file (allocated in full
/// when created) and its checkpoint (the new one is written beside the old before the
/// rename, so two exist for a moment). PPO/A2C: [`crate::pg::PgParams::checkpoint_bytes`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DiskNeeds {
    /// The replay file's length.
    pub replay: u64,
    /// One checkpoint: online, target and averaged networks and Adam's two moments.
    pub checkpoint: u64,
    /// The teacher's decisions (`demos.bin`, allocated in full; 0 without a teacher).
    pub demos: u64,
}

impl DiskNeeds {
    /// For a DQN-family run of `cfg`.
    pub fn of(cfg: &Config) -> Result<DiskNeeds, LearnError> {
        let d = &cfg.dqn;
        let mut widths = vec![hvacrl_schema::layout::OBS_DIM];
        widths.extend(d.hidden.iter().map(|&h| h as usize));
        widths.push(crate::qhead::head_width(d.head));
        Ok(DiskNeeds {
            replay: crate::replay::file_bytes(d.buffer_size)?,
            // Online, target, averaged policy, Adam's m and v.
            checkpoint: mlp_checkpoint_bytes(&widths, 5),
            demos: if d.teacher == hvacrl_config::Teacher::None {
                0
            } else {
                crate::replay::file_bytes(d.teacher_buffer)?
            },
        })
    }
}

/// A checkpoint of `copies` f32 tensor sets of an MLP with layer widths `widths` (input
/// first), with room for the metadata.
pub fn mlp_checkpoint_bytes(widths: &[usize], copies: u64) -> u64 {
    let params: u64 = widths.windows(2).map(|w| (w[0] * w[1] + w[1]) as u64).sum();
    copies * params * 4 + 64 * 1024
}

/// Check that the run has training days and create its directory.
pub fn prepare_run(library: &DayLibrary, spec: &TrainSpec) -> Result<(), LearnError> {
    if library.train().is_empty() {
        return Err(LearnError::Invalid(
            "no training days: every day is held out or excluded ([episodes] heldout_days / excluded_days)".into(),
        ));
    }
    std::fs::create_dir_all(&spec.dir)
        .map_err(|e| LearnError::Invalid(format!("creating {}: {e}", spec.dir.display())))?;
    Ok(())
}

/// Write a run's training curve (`train_curve.json`) atomically.
pub fn write_curves(dir: &Path, curves: &[CurvePoint]) -> Result<(), LearnError> {
    let json = serde_json::to_vec(curves).map_err(|e| LearnError::Invalid(e.to_string()))?;
    let cp = curves_path(dir);
    let tmp = cp.with_extension("json.tmp");
    std::fs::write(&tmp, json)
        .and_then(|_| std::fs::rename(&tmp, &cp))
        .map_err(|e| LearnError::Invalid(format!("writing {}: {e}", cp.display())))
}

/// Refuse a checkpoint written with another wire schema.
pub fn check_checkpoint_fingerprint(path: &Path, theirs: u64) -> Result<(), LearnError> {
    hvacrl_schema::check_fingerprint(theirs)
        .map_err(|e| LearnError::Invalid(format!("checkpoint {}: {e}", path.display())))
}
