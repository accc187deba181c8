//! Hyperparameters of PPO and A2C, with Stable-Baselines3's defaults and the paper code's
//! tuned configurations.

use hvacrl_schema::layout::OBS_DIM;
use hvacrl_schema::N_ACTIONS;
use serde::{Deserialize, Serialize};

use crate::error::LearnError;

/// Which policy-gradient algorithm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PgAlgo {
    Ppo,
    A2c,
}

impl PgAlgo {
    /// "ppo" or "a2c".
    pub fn name(self) -> &'static str {
        match self {
            PgAlgo::Ppo => "ppo",
            PgAlgo::A2c => "a2c",
        }
    }
}

/// The optimizer of both networks.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum PgOptimizer {
    /// Adam (β = 0.9, 0.999) with this ε.
    Adam { eps: f64 },
    /// PyTorch's RMSprop (not centred, no momentum, no weight decay).
    RmsProp { alpha: f64, eps: f64 },
}

/// Hyperparameters of PPO / A2C (not in the config file yet; see [`PgParams::ppo`] and
/// [`PgParams::a2c`] for SB3's defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PgParams {
    pub algo: PgAlgo,
    /// Hidden widths of both the policy and the value network.
    pub hidden: Vec<usize>,
    /// Environment steps per rollout.
    pub n_steps: usize,
    /// Minibatch size of the update.
    pub batch_size: usize,
    /// Passes over each rollout.
    pub n_epochs: usize,
    pub learning_rate: f64,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// PPO's ratio clip ε; `None` is the plain policy gradient `−A · log π(a)` (A2C).
    pub clip_range: Option<f64>,
    /// Standardise the advantages of each minibatch.
    pub normalize_advantage: bool,
    pub ent_coef: f64,
    pub vf_coef: f64,
    /// Global gradient-norm clip over both networks (0: none).
    pub max_grad_norm: f64,
    pub optimizer: PgOptimizer,
    /// Environments per rollout (SB3's `n_envs`): a rollout is `n_steps` steps of each.
    #[serde(default = "one_env")]
    pub n_envs: usize,
    /// The learning rate decays linearly to 0 over the run (SB3's `linear_schedule`).
    #[serde(default)]
    pub lr_linear_decay: bool,
    /// The paper code's tuned configuration ([`PgParams::ppo_tuned`],
    /// [`PgParams::a2c_tuned`]): named "ppo-tuned" / "a2c-tuned" in tables.
    #[serde(default)]
    pub tuned: bool,
}

fn one_env() -> usize {
    1
}

impl PgParams {
    /// Stable-Baselines3's PPO defaults.
    pub fn ppo() -> PgParams {
        PgParams {
            algo: PgAlgo::Ppo,
            hidden: vec![64, 64],
            n_steps: 2048,
            batch_size: 64,
            n_epochs: 10,
            learning_rate: 3e-4,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: Some(0.2),
            normalize_advantage: true,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            optimizer: PgOptimizer::Adam { eps: 1e-5 },
            n_envs: 1,
            lr_linear_decay: false,
            tuned: false,
        }
    }

    /// The paper code's tuned PPO for its vanilla baselines: 8 environments of 32 steps,
    /// batch 256, 20 epochs, γ 0.98, GAE λ 0.8, Adam at 1e-3 decaying linearly to 0.
    pub fn ppo_tuned() -> PgParams {
        PgParams {
            n_steps: 32,
            batch_size: 256,
            n_epochs: 20,
            learning_rate: 1e-3,
            gamma: 0.98,
            gae_lambda: 0.8,
            n_envs: 8,
            lr_linear_decay: true,
            tuned: true,
            ..PgParams::ppo()
        }
    }

    /// Stable-Baselines3's A2C defaults (one update over each 5-step rollout).
    pub fn a2c() -> PgParams {
        PgParams {
            algo: PgAlgo::A2c,
            hidden: vec![64, 64],
            n_steps: 5,
            batch_size: 5,
            n_epochs: 1,
            learning_rate: 7e-4,
            gamma: 0.99,
            gae_lambda: 1.0,
            clip_range: None,
            normalize_advantage: false,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            optimizer: PgOptimizer::RmsProp {
                alpha: 0.99,
                eps: 1e-5,
            },
            n_envs: 1,
            lr_linear_decay: false,
            tuned: false,
        }
    }

    /// The paper code's A2C for its vanilla baselines: SB3's defaults over 8 environments
    /// (a 40-step update).
    pub fn a2c_tuned() -> PgParams {
        PgParams {
            n_envs: 8,
            batch_size: 40,
            tuned: true,
            ..PgParams::a2c()
        }
    }

    /// The name in tables: "ppo" / "a2c", or "masked-ppo" / "masked-a2c".
    pub fn algo_name(&self, masked: bool) -> String {
        let base = if self.tuned {
            format!("{}-tuned", self.algo.name())
        } else {
            self.algo.name().to_string()
        };
        if masked {
            format!("masked-{base}")
        } else {
            base
        }
    }

    /// The bytes of one checkpoint of a run with these parameters, at most: the policy
    /// (`OBS_DIM → hidden → N_ACTIONS`), its two Adam moments, and room for the (smaller)
    /// value network's (what a run's free-space check counts).
    pub fn checkpoint_bytes(&self) -> u64 {
        let mut widths = vec![OBS_DIM];
        widths.extend(&self.hidden);
        widths.push(N_ACTIONS);
        crate::session::mlp_checkpoint_bytes(&widths, 4)
    }

    /// Check ranges (the parameters do not go through the config validator).
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |what: &str, v: String| {
            Err(LearnError::Invalid(format!(
                "{} parameter {what} = {v} is out of range",
                self.algo.name()
            )))
        };
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("hidden", format!("{:?}", self.hidden));
        }
        if self.n_steps == 0 {
            return bad("n_steps", "0".into());
        }
        if self.n_envs == 0 || self.n_envs > 256 {
            return bad("n_envs", self.n_envs.to_string());
        }
        if self.batch_size == 0 {
            return bad("batch_size", "0".into());
        }
        if self.n_epochs == 0 {
            return bad("n_epochs", "0".into());
        }
        if !(self.learning_rate > 0.0 && self.learning_rate < 1.0) {
            return bad("learning_rate", self.learning_rate.to_string());
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return bad("gamma", self.gamma.to_string());
        }
        if !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gae_lambda", self.gae_lambda.to_string());
        }
        if let Some(c) = self.clip_range {
            if !(c > 0.0 && c < 1.0) {
                return bad("clip_range", c.to_string());
            }
        }
        for (name, v) in [
            ("ent_coef", self.ent_coef),
            ("vf_coef", self.vf_coef),
            ("max_grad_norm", self.max_grad_norm),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(name, v.to_string());
            }
        }
        Ok(())
    }
}
