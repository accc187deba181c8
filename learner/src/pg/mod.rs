//! Policy-gradient baselines: PPO and A2C over the 16,384 joint fan-level actions, plain
//! or masked (the mask source's allowed set), with Stable-Baselines3's default settings.
//!
//! # The policy
//!
//! A categorical distribution over the joint actions whose logits come from an [`Mlp`]
//! (`142 → 64 → 64 → 16,384`), and a separate value [`Mlp`] (`142 → 64 → 64 → 1`): SB3's
//! `ActorCriticPolicy` default for discrete actions (separate `pi` and `vf` networks,
//! `net_arch = [64, 64]` for both, no shared layers; SB3's flatten extractor has no
//! parameters). Masking follows sb3-contrib's `MaskablePPO`: disallowed actions get
//! probability exactly 0 (their logits are skipped rather than set to −1e8), sampling,
//! log-probabilities and the entropy are over the allowed set only, and every rollout step
//! stores its mask so the update re-evaluates the same masked distribution. The greedy
//! action (evaluation, [`PgPolicy`]) is the argmax of the logits inside the mask.
//!
//! The categorical code ([`masked_softmax`], [`sample`], [`argmax`],
//! [`policy_loss_grad`]) works for any number of actions; masks ([`Mask`]) only make sense
//! for the 16,384-way head (a full mask works with any head).
//!
//! # What is mirrored from SB3 (PPO and A2C defaults)
//!
//! | | PPO ([`PgParams::ppo`]) | A2C ([`PgParams::a2c`]) |
//! | --- | --- | --- |
//! | rollout length `n_steps` (one env) | 2048 | 5 |
//! | minibatch | 64, reshuffled each epoch | the whole rollout |
//! | epochs per rollout | 10 | 1 |
//! | learning rate | 3e-4 | 7e-4 |
//! | optimizer | Adam, ε = 1e-5 (SB3 sets it for actor-critic policies) | RMSprop, α = 0.99, ε = 1e-5 (PyTorch's, not centred, no momentum) |
//! | γ / GAE λ | 0.99 / 0.95 | 0.99 / 1.0 |
//! | policy loss | clipped surrogate, clip 0.2 (no value clipping, no target KL) | −A · log π(a) |
//! | advantage normalisation | per minibatch, `(A − mean) / (std + 1e-8)` with the unbiased std | off |
//! | ent_coef / vf_coef | 0.0 / 0.5 | 0.0 / 0.5 |
//! | gradient clip | global L2 norm 0.5 over both networks together | same |
//!
//! The loss is `policy_loss − ent_coef · mean(H) + vf_coef · mean((R − V)²)`, one optimizer
//! step per minibatch. Time-limit ends (every episode here ends by the 120-step limit) are
//! not terminal: as SB3 does with `TimeLimit.truncated`, the step's target bootstraps from
//! V of the terminal observation (`r + γ V(s_T)`) and GAE does not carry across the end.
//! A run collects whole rollouts until `total_timesteps` is reached, so like SB3's
//! `learn` it may overshoot by up to `n_steps − 1` environment steps.
//!
//! # Deviations from SB3
//!
//! - Hidden activations are ReLU (what [`Mlp`] has), not SB3's Tanh.
//! - Initialisation is PyTorch's default `Linear` init ([`crate::nn::Linear::new`]), not
//!   SB3's orthogonal init (gains √2 / 0.01 for the action head / 1 for the value head).
//! - Observations are standardised by a fixed [`Normalizer`] fitted before training (as
//!   for DQN); SB3 feeds raw observations unless wrapped in `VecNormalize`.
//! - `updates` counts gradient steps (minibatches), where SB3's `n_updates` counts epochs.
//! - `--resume` is not supported (only DQN resumes); checkpoints are for evaluation.
//!
//! # Speed
//!
//! The policy loss needs the whole 16,384-way head: one minibatch of 64 is a dense head
//! GEMM forward and backward (through [`Mlp::backward_dense`]) plus 64 softmaxes, which
//! run in parallel over the samples on the rayon pool. The exponential is computed in
//! plain, vectorisable arithmetic rather than by libm's `expf` (see `exp_nonpos`): after
//! faer's AVX-512 kernels the latter ran ~60× slower on the project's Xeon. Measured there
//! (release, two threads, machine shared): a 2048-step PPO update (320 minibatches) ≈ 2.8 s,
//! sampling one action ≈ 0.2 ms, one A2C update ≈ 3 ms.
//!
//! # Layout
//!
//! The module is split by concern; everything public is re-exported here, so every item
//! keeps its `crate::pg::…` path:
//!
//! - `params`: the hyperparameters ([`PgParams`], [`PgAlgo`], [`PgOptimizer`]);
//! - `categorical`: the masked categorical distribution ([`Support`], [`masked_softmax`],
//!   [`sample`], [`argmax`], [`policy_loss_grad`], …);
//! - `rollout`: the rollout buffer ([`Rollout`], [`RolloutStep`], [`StepEnd`]) and [`gae`];
//! - `optim`: [`RmsProp`] and the per-network optimizer choice;
//! - `agent`: the actor-critic learner [`PgAgent`] (both networks, acting);
//! - `update`: its update step (minibatch loss and gradients, clipping, optimizer steps);
//! - `policy`: the trained policy for evaluation ([`PgPolicyNet`], [`PgPolicy`]);
//! - `checkpoint`: PPO / A2C checkpoints ([`PgCheckpointMeta`], [`load_pg_policy`]);
//! - `training`: the training loop [`train_pg`].
//!
//! [`Mlp`]: crate::nn::Mlp
//! [`Mlp::backward_dense`]: crate::nn::Mlp::backward_dense
//! [`Mask`]: hvacrl_schema::Mask
//! [`Normalizer`]: crate::dqn::Normalizer

mod agent;
mod categorical;
mod checkpoint;
mod optim;
mod params;
mod policy;
mod rollout;
mod training;
mod update;

#[cfg(test)]
mod tests;

pub use agent::{PgAgent, Sampled};
pub use categorical::{
    argmax, log_prob, masked_softmax, policy_loss_grad, sample, PolicyCoefs, PolicySample,
    SampleTerms, Softmax, Support, SupportIter,
};
pub use checkpoint::{load_pg_policy, load_pg_value, PgCheckpointMeta};
pub use optim::RmsProp;
pub use params::{PgAlgo, PgOptimizer, PgParams};
pub use policy::{PgPolicy, PgPolicyNet};
pub use rollout::{gae, Rollout, RolloutStep, StepEnd};
pub use training::{train_pg, PgOutcome};
pub use update::{MinibatchStats, UpdateStats};
