//! DQN-family checkpoints and `--resume`, shared by the one-process DQN loop and the
//! pipeline learner.

use std::path::Path;

use hvacrl_config::Config;
use hvacrl_schema::Rng;
use serde::{Deserialize, Serialize};

use super::files::{
    check_checkpoint_fingerprint, checkpoint_path, curves_path, replay_path, write_curves,
};
use super::spec::TrainSpec;
use crate::checkpoint::{Loaded, TensorSet};
use crate::dqn::{Dqn, DqnParams, Normalizer, QNetwork};
use crate::error::LearnError;
use crate::replay::ReplayFile;
use crate::results::CurvePoint;

/// The log target of this module's lines: the module they were first written in
/// (`hvacrl_learner::train`, since gone), so log output and `HVACRL_LOG` filters are
/// unchanged.
const LOG_TARGET: &str = "hvacrl_learner::train";

/// Checkpoint metadata.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub algo: String,
    pub seed: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub adam_t: u64,
    pub total_timesteps: u64,
    pub hidden: Vec<usize>,
    /// The Q-network's head (checkpoints before it existed hold the joint head).
    #[serde(default)]
    pub head: hvacrl_config::QHead,
    pub schema_fingerprint: u64,
}

/// Write the learner's state.
pub fn save(
    dqn: &Dqn,
    meta: &CheckpointMeta,
    curves: &[CurvePoint],
    dir: &Path,
) -> Result<(), LearnError> {
    let mut set = TensorSet::new();
    set.add_mlp("online", &dqn.online.mlp);
    set.add_norm("online", &dqn.online.norm);
    set.add_mlp("target", &dqn.target.mlp);
    if let Some(avg) = &dqn.average {
        // The trained policy (`[dqn] policy_average`): what `hvacrl eval` loads.
        set.add_mlp("policy", avg);
    }
    let (m, v) = dqn.opt.moments();
    set.add_grads("adam.m", &dqn.online.mlp, m);
    set.add_grads("adam.v", &dqn.online.mlp, v);
    write_curves(dir, curves)?;
    set.save(&checkpoint_path(dir), meta)?;
    Ok(())
}

/// Load a Q-network (online, with its normaliser) from a checkpoint file.
pub fn load_qnetwork(path: &Path) -> Result<(QNetwork, CheckpointMeta), LearnError> {
    let l = Loaded::open(path)?;
    let meta: CheckpointMeta = l.meta()?;
    check_checkpoint_fingerprint(path, meta.schema_fingerprint)?;
    // The averaged policy where the run kept one, else the online network.
    let prefix = if l.has("policy.0.weight") {
        "policy"
    } else {
        "online"
    };
    let net = QNetwork::from_parts(l.mlp(prefix)?, l.norm("online")?)
        .map_err(|e| LearnError::Invalid(format!("checkpoint {}: {e}", path.display())))?;
    Ok((net, meta))
}

/// A learner's starting state: fresh, or resumed from the run directory's checkpoint.
pub struct Resumed {
    pub dqn: Dqn,
    pub env_steps: u64,
    pub curves: Vec<CurvePoint>,
    pub rng: Rng,
    pub hidden: Vec<usize>,
}

/// A fresh DQN learner for `spec`, or (with `spec.resume` and a checkpoint in its
/// directory) the one the checkpoint holds.
pub fn new_or_resumed(
    cfg: &Config,
    norm: Normalizer,
    spec: &TrainSpec,
) -> Result<Resumed, LearnError> {
    let d = &cfg.dqn;
    let hidden: Vec<usize> = d.hidden.iter().map(|&h| h as usize).collect();
    let params = DqnParams {
        gamma: d.gamma,
        learning_rate: d.learning_rate,
        max_grad_norm: d.max_grad_norm,
        reward_scale: d.reward_scale,
        double: d.double,
        decomposed: d.decomposed,
        policy_average: d.policy_average,
    };
    let mut rng = Rng::derive(spec.seed, 0x7472_6169);
    let mut dqn = Dqn::new(
        QNetwork::new(&hidden, d.head, norm, &mut rng),
        params.clone(),
    );
    let mut env_steps = 0u64;
    let mut curves = Vec::new();
    let ckpt = checkpoint_path(&spec.dir);
    if spec.resume && ckpt.exists() {
        let l = Loaded::open(&ckpt)?;
        let meta: CheckpointMeta = l.meta()?;
        if meta.algo != spec.algo || meta.hidden != hidden || meta.head != d.head {
            return Err(LearnError::Invalid(format!(
                "cannot resume {}: it holds {} with hidden layers {:?} and the {} head, this run is {} with {:?} and the {} head",
                ckpt.display(),
                meta.algo,
                meta.hidden,
                meta.head.name(),
                spec.algo,
                hidden,
                d.head.name()
            )));
        }
        dqn.online = QNetwork::from_parts(l.mlp("online")?, l.norm("online")?)
            .map_err(|e| LearnError::Invalid(format!("checkpoint {}: {e}", ckpt.display())))?;
        dqn.target.mlp = l.mlp("target")?;
        if l.has("policy.0.weight") {
            dqn.average = Some(l.mlp("policy")?);
        }
        dqn.target.norm = dqn.online.norm.clone();
        let (m, v) = dqn.opt.moments_mut();
        l.grads_into("adam.m", m)?;
        l.grads_into("adam.v", v)?;
        dqn.opt.t = meta.adam_t;
        dqn.updates = meta.updates;
        env_steps = meta.env_steps;
        let cp = curves_path(&spec.dir);
        if let Ok(bytes) = std::fs::read(&cp) {
            curves = serde_json::from_slice(&bytes).map_err(|e| {
                LearnError::Invalid(format!(
                    "cannot resume: the training curve {} does not parse ({e}); move it away to resume without the earlier curve",
                    cp.display()
                ))
            })?;
        }
        // A resumed run draws a fresh stream (the generator's state is not saved).
        rng = Rng::derive(spec.seed ^ env_steps, 0x7265_7375);
        tracing::info!(
            target: LOG_TARGET,
            "resuming {} from {} at step {env_steps} ({} updates)",
            spec.algo,
            ckpt.display(),
            meta.updates
        );
    }
    Ok(Resumed {
        dqn,
        env_steps,
        curves,
        rng,
        hidden,
    })
}

/// The run directory's replay file: kept with `spec.resume`, replaced otherwise.
pub fn open_replay(cfg: &Config, spec: &TrainSpec) -> Result<ReplayFile, LearnError> {
    open_ring(spec, &replay_path(&spec.dir), cfg.dqn.buffer_size)
}

/// A replay-format file of the run directory with `capacity` records: kept with
/// `spec.resume`, replaced otherwise.
pub fn open_ring(
    spec: &TrainSpec,
    replay_path: &Path,
    capacity: u64,
) -> Result<ReplayFile, LearnError> {
    if !spec.resume && replay_path.exists() {
        std::fs::remove_file(replay_path)
            .map_err(|e| LearnError::Invalid(format!("removing {}: {e}", replay_path.display())))?;
    }
    let (replay, report) = ReplayFile::create_or_open(replay_path, capacity)?;
    if let Some(r) = report {
        tracing::info!(
            target: LOG_TARGET,
            "replay {}: {} transitions kept, {} discarded",
            replay_path.display(),
            r.kept,
            r.discarded
        );
    }
    Ok(replay)
}

pub fn meta_of(spec: &TrainSpec, dqn: &Dqn, env_steps: u64, hidden: &[usize]) -> CheckpointMeta {
    CheckpointMeta {
        algo: spec.algo.clone(),
        seed: spec.seed,
        env_steps,
        updates: dqn.updates,
        adam_t: dqn.opt.t,
        total_timesteps: spec.total_timesteps,
        hidden: hidden.to_vec(),
        head: dqn.online.head(),
        schema_fingerprint: hvacrl_schema::schema_fingerprint(),
    }
}
