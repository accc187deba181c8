//! Checkpoints of PPO / A2C runs: the policy with its normaliser and the value network.

use std::path::Path;

use hvacrl_schema::layout::OBS_DIM;
use hvacrl_schema::N_ACTIONS;
use serde::{Deserialize, Serialize};

use super::agent::PgAgent;
use super::params::PgParams;
use super::policy::{PgPolicy, PgPolicyNet};
use crate::checkpoint::{Loaded, TensorSet};
use crate::dqn::Normalizer;
use crate::error::LearnError;
use crate::nn::Mlp;
use crate::results::CurvePoint;
use crate::session::checkpoint_path;

/// Checkpoint metadata of a PPO / A2C run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PgCheckpointMeta {
    /// "ppo", "masked-ppo", "a2c" or "masked-a2c".
    pub algo: String,
    pub seed: u64,
    pub env_steps: u64,
    /// Gradient steps.
    pub updates: u64,
    pub total_timesteps: u64,
    pub masked: bool,
    pub params: PgParams,
    pub schema_fingerprint: u64,
}

pub(super) fn save_pg(
    agent: &PgAgent,
    norm: &Normalizer,
    meta: &PgCheckpointMeta,
    curves: &[CurvePoint],
    dir: &Path,
) -> Result<(), LearnError> {
    let mut set = TensorSet::new();
    set.add_mlp("policy", &agent.policy);
    set.add_norm("policy", norm);
    set.add_mlp("value", &agent.value);
    crate::session::write_curves(dir, curves)?;
    set.save(&checkpoint_path(dir), meta)?;
    Ok(())
}

/// Load the policy (with its normaliser and masked flag) from a
/// [`train_pg`](super::train_pg) checkpoint.
pub fn load_pg_policy(path: &Path) -> Result<(PgPolicyNet, PgCheckpointMeta), LearnError> {
    let l = Loaded::open(path)?;
    let meta: PgCheckpointMeta = l.meta()?;
    crate::session::check_checkpoint_fingerprint(path, meta.schema_fingerprint)?;
    let mlp = l.mlp("policy")?;
    if mlp.n_in() != OBS_DIM || mlp.n_out() != N_ACTIONS {
        return Err(LearnError::Invalid(format!(
            "checkpoint {}: policy network {:?} does not map {OBS_DIM} features to {N_ACTIONS} actions",
            path.display(),
            mlp.sizes()
        )));
    }
    let net = PgPolicyNet {
        mlp,
        norm: l.norm("policy")?,
        masked: meta.masked,
    };
    Ok((net, meta))
}

/// Load the value network of a [`train_pg`](super::train_pg) checkpoint.
pub fn load_pg_value(path: &Path) -> Result<Mlp, LearnError> {
    Ok(Loaded::open(path)?.mlp("value")?)
}

impl PgPolicy {
    /// The policy of a checkpoint written by [`train_pg`](super::train_pg), named by its `algo`.
    pub fn from_checkpoint(path: &Path) -> Result<PgPolicy, LearnError> {
        let (net, meta) = load_pg_policy(path)?;
        Ok(PgPolicy::new(meta.algo, std::sync::Arc::new(net)))
    }
}
