//! Policy-gradient baselines: PPO and A2C over the 16,384 joint fan-level actions, plain
//! or masked (the mask source's allowed set), with Stable-Baselines3's default settings.
//!
//! # The policy
//!
//! A categorical distribution over the joint actions whose logits come from an [`Mlp`]
//! (`130 → 64 → 64 → 16,384`), and a separate value [`Mlp`] (`130 → 64 → 64 → 1`): SB3's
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

use hvacrl_schema::math::exp_nonpos;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use hvacrl_config::Config;
use hvacrl_mask::source::MaskSource;
use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
use hvacrl_schema::{JointAction, Mask, MaskSourceKind, Rng, N_ACTIONS};
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::agents::Controller;
use crate::checkpoint::{Loaded, TensorSet};
use crate::dqn::Normalizer;
use crate::error::LearnError;
use crate::nn::{Adam, Grads, Mlp, Workspace};
use crate::results::CurvePoint;
use crate::train::{checkpoint_path, Progress, Timings, TrainSpec};

// ---------------------------------------------------------------------------------------
// Hyperparameters
// ---------------------------------------------------------------------------------------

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
        crate::train::mlp_checkpoint_bytes(&widths, 4)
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

// ---------------------------------------------------------------------------------------
// The masked categorical distribution (any number of actions)
// ---------------------------------------------------------------------------------------

/// The actions a distribution ranges over.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Support<'a> {
    /// Every action of the head.
    All,
    /// These action indices only, increasing (what [`Mask::iter`] gives).
    Only(&'a [u32]),
}

/// Iterator over a [`Support`]'s actions.
pub enum SupportIter<'a> {
    All(std::ops::Range<usize>),
    Only(std::slice::Iter<'a, u32>),
}

impl Iterator for SupportIter<'_> {
    type Item = usize;

    #[inline]
    fn next(&mut self) -> Option<usize> {
        match self {
            SupportIter::All(r) => r.next(),
            SupportIter::Only(it) => it.next().map(|&j| j as usize),
        }
    }
}

impl<'a> Support<'a> {
    /// The support of `mask` (`buf` holds the allowed indices of a partial mask).
    pub fn of_mask(mask: Mask, buf: &'a mut Vec<u32>) -> Support<'a> {
        if mask == Mask::FULL {
            Support::All
        } else {
            buf.clear();
            buf.extend(mask.iter().map(|a| a.index() as u32));
            Support::Only(buf)
        }
    }

    /// The actions, for a head of `n` outputs.
    pub fn iter(self, n: usize) -> SupportIter<'a> {
        match self {
            Support::All => SupportIter::All(0..n),
            Support::Only(ix) => SupportIter::Only(ix.iter()),
        }
    }

    /// Is action `a` in the support (of a head of `n` outputs)?
    pub fn contains(self, a: usize, n: usize) -> bool {
        match self {
            Support::All => a < n,
            Support::Only(ix) => u32::try_from(a).is_ok_and(|a| ix.binary_search(&a).is_ok()),
        }
    }
}

/// The normaliser and entropy of a masked softmax.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Softmax {
    /// `log Σ_{j ∈ support} exp(l_j)`: `log π(a) = l_a − log_z`.
    pub log_z: f64,
    /// `−Σ p_j log p_j` over the support.
    pub entropy: f64,
}

/// Softmax of `logits` over `support`: `probs` gets `p_j` on the support and exactly 0
/// elsewhere. (Degenerate logits — a NaN or an infinity — give the uniform distribution
/// over the support, as if every logit were 0, rather than NaNs.)
pub fn masked_softmax(logits: &[f32], support: Support<'_>, probs: &mut [f32]) -> Softmax {
    debug_assert_eq!(probs.len(), logits.len());
    match support {
        Support::All => softmax_dense(logits, probs),
        Support::Only(ix) => {
            probs.fill(0.0);
            softmax_sparse(logits, ix, probs)
        }
    }
}

/// Largest value, and whether the distribution is degenerate (a NaN or infinite logit).
fn max_of(values: impl Iterator<Item = f32>) -> (f32, bool) {
    let (mut max, mut nan) = (f32::NEG_INFINITY, false);
    for v in values {
        nan |= v.is_nan();
        max = max.max(v);
    }
    (max, nan || !max.is_finite())
}

/// [`max_of`] in eight lanes (vectorises).
fn dense_max(logits: &[f32]) -> (f32, bool) {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let mut nan = [false; 8];
    let mut chunks = logits.chunks_exact(8);
    for c in &mut chunks {
        for k in 0..8 {
            nan[k] |= c[k].is_nan();
            lanes[k] = if c[k] > lanes[k] { c[k] } else { lanes[k] };
        }
    }
    let (max, bad) = max_of(lanes.into_iter().chain(chunks.remainder().iter().copied()));
    (max, bad || nan.contains(&true))
}

/// The fallback for degenerate logits: uniform over `count` actions (as if all were 0).
fn uniform_over(idx: impl Iterator<Item = usize>, count: usize, probs: &mut [f32]) -> Softmax {
    let c = count.max(1) as f64;
    for j in idx {
        probs[j] = (1.0 / c) as f32;
    }
    Softmax {
        log_z: c.ln(),
        entropy: c.ln(),
    }
}

/// From `sum = Σ exp(l − max)` and `pl = Σ p (l − max)`:
/// `log_z = max + ln sum`, `H = Σ p (log_z − l) = ln sum − pl`.
fn finish(max: f32, sum: f64, pl: f64) -> Softmax {
    let ln_sum = sum.ln();
    Softmax {
        log_z: max as f64 + ln_sum,
        entropy: (ln_sum - pl).max(0.0),
    }
}

/// Softmax over every output. Sums run in eight f32 lanes over blocks of 64, blocks
/// added in f64, so the loops vectorise.
fn softmax_dense(logits: &[f32], probs: &mut [f32]) -> Softmax {
    const BLOCK: usize = 64;
    let n = logits.len();
    let (max, bad) = dense_max(logits);
    if bad {
        return uniform_over(0..n, n, probs);
    }
    let mut sum = 0f64;
    for (l, p) in logits.chunks(BLOCK).zip(probs.chunks_mut(BLOCK)) {
        let mut lanes = [0f32; 8];
        let (mut lc, mut pc) = (l.chunks_exact(8), p.chunks_exact_mut(8));
        for (l8, p8) in (&mut lc).zip(&mut pc) {
            for k in 0..8 {
                let e = exp_nonpos(l8[k] - max);
                p8[k] = e;
                lanes[k] += e;
            }
        }
        for (&lv, pv) in lc.remainder().iter().zip(pc.into_remainder()) {
            *pv = exp_nonpos(lv - max);
            lanes[0] += *pv;
        }
        sum += lanes.iter().map(|&v| v as f64).sum::<f64>();
    }
    if !(sum.is_finite() && sum > 0.0) {
        return uniform_over(0..n, n, probs);
    }
    let inv = (1.0 / sum) as f32;
    let mut pl = 0f64;
    for (l, p) in logits.chunks(BLOCK).zip(probs.chunks_mut(BLOCK)) {
        let mut lanes = [0f32; 8];
        let (mut lc, mut pc) = (l.chunks_exact(8), p.chunks_exact_mut(8));
        for (l8, p8) in (&mut lc).zip(&mut pc) {
            for k in 0..8 {
                p8[k] *= inv;
                lanes[k] += p8[k] * (l8[k] - max);
            }
        }
        for (&lv, pv) in lc.remainder().iter().zip(pc.into_remainder()) {
            *pv *= inv;
            lanes[0] += *pv * (lv - max);
        }
        pl += lanes.iter().map(|&v| v as f64).sum::<f64>();
    }
    finish(max, sum, pl)
}

/// Softmax over the listed outputs (entries of `probs` outside are left alone).
fn softmax_sparse(logits: &[f32], ix: &[u32], probs: &mut [f32]) -> Softmax {
    let idx = || ix.iter().map(|&j| j as usize);
    let (max, bad) = max_of(idx().map(|j| logits[j]));
    if bad {
        return uniform_over(idx(), ix.len(), probs);
    }
    let mut sum = 0f64;
    for j in idx() {
        let e = exp_nonpos(logits[j] - max);
        probs[j] = e;
        sum += e as f64;
    }
    if !(sum.is_finite() && sum > 0.0) {
        return uniform_over(idx(), ix.len(), probs);
    }
    let inv = (1.0 / sum) as f32;
    let mut pl = 0f64;
    for j in idx() {
        let p = probs[j] * inv;
        probs[j] = p;
        pl += p as f64 * (logits[j] - max) as f64;
    }
    finish(max, sum, pl)
}

/// `log π(a)` from a [`masked_softmax`]; −∞ outside the support.
pub fn log_prob(logits: &[f32], support: Support<'_>, sm: &Softmax, a: usize) -> f64 {
    if support.contains(a, logits.len()) {
        logits[a] as f64 - sm.log_z
    } else {
        f64::NEG_INFINITY
    }
}

/// Draw from `probs` (a [`masked_softmax`]) by inverse CDF with `u` uniform in `[0, 1)`;
/// only actions of positive probability are returned.
pub fn sample(probs: &[f32], support: Support<'_>, u: f64) -> usize {
    match support {
        Support::All => sample_dense(probs, u),
        Support::Only(ix) => sample_from(probs, ix.iter().map(|&j| j as usize), u),
    }
}

/// Inverse CDF over the actions `idx`.
fn sample_from(probs: &[f32], idx: impl Iterator<Item = usize> + Clone, u: f64) -> usize {
    let total: f64 = idx.clone().map(|j| probs[j] as f64).sum();
    let target = u * total;
    let mut acc = 0f64;
    let mut last = None;
    for j in idx.clone() {
        let p = probs[j] as f64;
        if p > 0.0 {
            acc += p;
            last = Some(j);
            if acc > target {
                return j;
            }
        }
    }
    // Rounding left `u · total` at or above the sum: the last action with mass.
    last.or_else(|| idx.clone().next()).unwrap_or(0)
}

/// [`sample_from`] over every action: block sums first (vectorised), then a scan of the
/// block the target falls in.
fn sample_dense(probs: &[f32], u: f64) -> usize {
    const BLOCK: usize = 64;
    let block_sum = |b: &[f32]| {
        let mut lanes = [0f32; 8];
        let mut c = b.chunks_exact(8);
        for c8 in &mut c {
            for k in 0..8 {
                lanes[k] += c8[k];
            }
        }
        lanes
            .iter()
            .chain(c.remainder())
            .map(|&v| v as f64)
            .sum::<f64>()
    };
    let total: f64 = probs.chunks(BLOCK).map(block_sum).sum();
    let target = u * total;
    let mut acc = 0f64;
    let mut last_block = None;
    for (i, b) in probs.chunks(BLOCK).enumerate() {
        let s = block_sum(b);
        if s > 0.0 {
            last_block = Some(i);
            if acc + s > target {
                let j = sample_from(b, 0..b.len(), ((target - acc) / s).clamp(0.0, 1.0));
                return i * BLOCK + j;
            }
        }
        acc += s;
    }
    match last_block {
        Some(i) => {
            let b = &probs[i * BLOCK..((i + 1) * BLOCK).min(probs.len())];
            i * BLOCK + sample_from(b, 0..b.len(), 1.0)
        }
        None => 0,
    }
}

/// The first action of largest logit inside the support.
pub fn argmax(logits: &[f32], support: Support<'_>) -> usize {
    let mut best = (f32::NEG_INFINITY, None);
    for j in support.iter(logits.len()) {
        if logits[j] > best.0 || best.1.is_none() {
            best = (logits[j], Some(j));
        }
    }
    best.1.unwrap_or(0)
}

/// One sample of the policy loss: the action taken, its log-probability under the
/// rollout's policy, and its advantage (already normalised if that is on).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PolicySample {
    pub action: usize,
    pub old_log_prob: f64,
    pub advantage: f64,
}

/// Coefficients of one sample's policy loss `weight · (L_pg − ent_coef · H)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PolicyCoefs {
    /// PPO's ε, or `None` for `L_pg = −A · log π(a)`.
    pub clip: Option<f64>,
    pub ent_coef: f64,
    /// Usually `1 / minibatch`.
    pub weight: f64,
}

/// What one sample's policy loss evaluated to.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SampleTerms {
    pub log_prob: f64,
    /// `π(a) / π_old(a)`.
    pub ratio: f64,
    /// `L_pg`: `−min(r A, clip(r, 1 − ε, 1 + ε) A)`, or `−A log π(a)`.
    pub policy_loss: f64,
    pub entropy: f64,
    /// `|r − 1| > ε` (SB3's clip fraction).
    pub clipped: bool,
}

/// One sample's policy loss `weight · (L_pg − ent_coef · H)` and its gradient w.r.t. the
/// logits, written to `d_logits` (0 outside the support): with `p` the masked softmax,
/// - `L_pg`: `g · (p_j − 1[j = a])` where `g = A · r` while the unclipped term is the
///   minimum (`A` without clipping) and 0 once the clip is active;
/// - entropy: `∂H/∂l_j = −p_j (log p_j + H)`.
///
/// `d_logits` (the logits' length) first receives the probabilities, so no scratch is
/// needed and samples can be processed in parallel.
pub fn policy_loss_grad(
    logits: &[f32],
    support: Support<'_>,
    s: &PolicySample,
    c: &PolicyCoefs,
    d_logits: &mut [f32],
) -> SampleTerms {
    let n = logits.len();
    debug_assert_eq!(d_logits.len(), n);
    let sm = masked_softmax(logits, support, d_logits);
    let lp = log_prob(logits, support, &sm, s.action);
    let ratio = (lp - s.old_log_prob).exp();
    let adv = s.advantage;
    let (policy_loss, g, clipped) = match c.clip {
        Some(eps) => {
            let s1 = ratio * adv;
            let s2 = ratio.clamp(1.0 - eps, 1.0 + eps) * adv;
            let g = if s1 <= s2 { adv * ratio } else { 0.0 };
            (-s1.min(s2), g, (ratio - 1.0).abs() > eps)
        }
        None => (-adv * lp, adv, false),
    };
    let c_pg = (c.weight * g) as f32;
    let c_ent = (c.weight * c.ent_coef) as f32;
    // d_j = p_j (c_pg + c_ent (log p_j + H)), in place (d holds p).
    let shift = (sm.entropy - sm.log_z) as f32;
    match support {
        Support::All if c_ent != 0.0 => {
            for (d, &l) in d_logits.iter_mut().zip(logits) {
                *d *= c_pg + c_ent * (l + shift);
            }
        }
        Support::All => d_logits.iter_mut().for_each(|d| *d *= c_pg),
        Support::Only(ix) => {
            for &j in ix {
                let j = j as usize;
                d_logits[j] *= c_pg + c_ent * (logits[j] + shift);
            }
        }
    }
    if support.contains(s.action, n) {
        d_logits[s.action] -= c_pg;
    }
    SampleTerms {
        log_prob: lp,
        ratio,
        policy_loss,
        entropy: sm.entropy,
        clipped,
    }
}

// ---------------------------------------------------------------------------------------
// Rollouts and GAE
// ---------------------------------------------------------------------------------------

/// How a rollout step ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StepEnd {
    /// The episode goes on: the next step's value bootstraps.
    Continue,
    /// A true terminal state: no bootstrap.
    Terminal,
    /// A time-limit end: bootstrap from `next_value = V(s_T)` of the terminal observation.
    Truncated { next_value: f32 },
}

/// One environment step of a rollout.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RolloutStep {
    /// Action index (a [`JointAction`] index for the 16,384-way head).
    pub action: u32,
    /// The state's mask (the update uses the same masked distribution).
    pub mask: Mask,
    /// `log π(a)` when acting.
    pub log_prob: f32,
    /// `V(s)` when acting.
    pub value: f32,
    pub reward: f32,
    pub end: StepEnd,
}

/// One environment of a rollout and its running episode.
struct Slot {
    env: Env,
    obs: hvacrl_schema::layout::ObsWindow,
    mask: Mask,
    ep_reward: f64,
}

/// The steps of one rollout with their (normalised) network inputs.
#[derive(Clone, Debug)]
pub struct Rollout {
    n_in: usize,
    inputs: Vec<f32>,
    steps: Vec<RolloutStep>,
    /// `V` of the observation after the last step (used when that step is
    /// [`StepEnd::Continue`]).
    pub last_value: f32,
}

impl Rollout {
    /// An empty rollout of inputs with `n_in` features.
    pub fn new(n_in: usize) -> Rollout {
        Rollout {
            n_in,
            inputs: Vec::new(),
            steps: Vec::new(),
            last_value: 0.0,
        }
    }

    /// Append a step; `input` is the network input (`n_in` features).
    pub fn push(&mut self, input: &[f32], step: RolloutStep) {
        assert_eq!(input.len(), self.n_in, "rollout input width");
        self.inputs.extend_from_slice(input);
        self.steps.push(step);
    }

    pub fn clear(&mut self) {
        self.inputs.clear();
        self.steps.clear();
        self.last_value = 0.0;
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    pub fn n_in(&self) -> usize {
        self.n_in
    }

    pub fn steps(&self) -> &[RolloutStep] {
        &self.steps
    }

    /// Step `i`'s input.
    pub fn input(&self, i: usize) -> &[f32] {
        &self.inputs[i * self.n_in..(i + 1) * self.n_in]
    }
}

/// Generalised advantage estimation (SB3's `compute_returns_and_advantage`): returns
/// `(advantages, returns = advantages + values)`.
///
/// `δ_t = r_t + γ V_next − V_t` with `V_next` the next step's value, `last_value` after
/// the rollout's last step, `V(s_T)` at a time-limit end and 0 at a terminal;
/// `A_t = δ_t + γ λ A_{t+1}`, not carried across an episode end.
pub fn gae(
    steps: &[RolloutStep],
    last_value: f32,
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let n = steps.len();
    let mut adv = vec![0f32; n];
    let mut ret = vec![0f32; n];
    let mut next_adv = 0f64;
    for t in (0..n).rev() {
        let s = &steps[t];
        let (next_v, carry) = match s.end {
            StepEnd::Continue => {
                let v = steps.get(t + 1).map_or(last_value, |n| n.value);
                (v as f64, 1.0)
            }
            StepEnd::Terminal => (0.0, 0.0),
            StepEnd::Truncated { next_value } => (next_value as f64, 0.0),
        };
        let delta = s.reward as f64 + gamma * next_v - s.value as f64;
        let a = delta + gamma * lambda * carry * next_adv;
        adv[t] = a as f32;
        ret[t] = (a + s.value as f64) as f32;
        next_adv = a;
    }
    (adv, ret)
}

// ---------------------------------------------------------------------------------------
// Optimizers
// ---------------------------------------------------------------------------------------

/// PyTorch's RMSprop (`centered = False`, no momentum, no weight decay), fused and in
/// place: `s ← α s + (1 − α) g²`, `θ ← θ − lr · g / (√s + ε)`.
#[derive(Clone, Debug)]
pub struct RmsProp {
    pub lr: f64,
    pub alpha: f64,
    pub eps: f64,
    /// Steps taken.
    pub t: u64,
    square_avg: Grads,
}

impl RmsProp {
    pub fn new(mlp: &Mlp, lr: f64, alpha: f64, eps: f64) -> RmsProp {
        RmsProp {
            lr,
            alpha,
            eps,
            t: 0,
            square_avg: mlp.zero_grads(),
        }
    }

    /// One step with the (dense) gradient scaled by `scale`.
    pub fn step(&mut self, mlp: &mut Mlp, g: &Grads, scale: f32) {
        self.t += 1;
        let (lr, a, eps) = (self.lr as f32, self.alpha as f32, self.eps as f32);
        let update = |p: &mut [f32], s: &mut [f32], g: &[f32]| {
            for ((p, s), &g) in p.iter_mut().zip(s.iter_mut()).zip(g) {
                let g = g * scale;
                *s = a * *s + (1.0 - a) * g * g;
                *p -= lr * g / (s.sqrt() + eps);
            }
        };
        for (l, layer) in mlp.layers.iter_mut().enumerate() {
            update(&mut layer.w, &mut self.square_avg.w[l], &g.w[l]);
            update(&mut layer.b, &mut self.square_avg.b[l], &g.b[l]);
        }
    }
}

/// Either optimizer, one per network.
#[derive(Clone, Debug)]
enum Optimizer {
    Adam(Adam),
    RmsProp(RmsProp),
}

impl Optimizer {
    fn new(mlp: &Mlp, p: &PgParams) -> Optimizer {
        match p.optimizer {
            PgOptimizer::Adam { eps } => {
                let mut a = Adam::new(mlp, p.learning_rate);
                a.eps = eps;
                Optimizer::Adam(a)
            }
            PgOptimizer::RmsProp { alpha, eps } => {
                Optimizer::RmsProp(RmsProp::new(mlp, p.learning_rate, alpha, eps))
            }
        }
    }

    fn step(&mut self, mlp: &mut Mlp, g: &Grads, scale: f32) {
        match self {
            Optimizer::Adam(a) => a.step(mlp, g, scale),
            Optimizer::RmsProp(r) => r.step(mlp, g, scale),
        }
    }

    fn set_lr(&mut self, lr: f64) {
        match self {
            Optimizer::Adam(a) => a.lr = lr,
            Optimizer::RmsProp(r) => r.lr = lr,
        }
    }
}

// ---------------------------------------------------------------------------------------
// The learner
// ---------------------------------------------------------------------------------------

/// An action drawn by [`PgAgent::act`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sampled {
    pub action: u32,
    pub log_prob: f32,
    pub value: f32,
}

/// Loss terms of one minibatch (means over its samples).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MinibatchStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    /// SB3's `approx_kl`: mean of `(r − 1) − log r`.
    pub approx_kl: f64,
    pub clip_fraction: f64,
    /// `policy_loss − ent_coef · entropy + vf_coef · value_loss`.
    pub loss: f64,
}

/// Statistics of one rollout's update (means over its minibatches).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub loss: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Gradient steps taken.
    pub gradient_steps: u64,
}

/// The actor-critic learner: policy and value networks, their optimizers and buffers.
///
/// Masks other than [`Mask::FULL`] index the 16,384 joint actions, so they need a
/// 16,384-way policy head; a full mask works with any head (the tests use small ones).
#[derive(Debug)]
pub struct PgAgent {
    pub policy: Mlp,
    pub value: Mlp,
    pub params: PgParams,
    /// Gradient steps taken.
    pub updates: u64,
    opt_pi: Optimizer,
    opt_vf: Optimizer,
    g_pi: Grads,
    g_vf: Grads,
    ws_pi: Workspace,
    ws_vf: Workspace,
    probs: Vec<f32>,
    d_logits: Vec<f32>,
    d_value: Vec<f32>,
    support: Vec<u32>,
    perm: Vec<usize>,
    adv_mb: Vec<f64>,
    terms: Vec<(SampleTerms, f64)>,
}

impl PgAgent {
    /// Set both optimizers' learning rate (`lr_linear_decay`).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.opt_pi.set_lr(lr);
        self.opt_vf.set_lr(lr);
    }

    /// A learner over given networks (`policy`: `n_in → … → n_actions`, `value`:
    /// `n_in → … → 1`).
    pub fn new(policy: Mlp, value: Mlp, params: PgParams) -> Result<PgAgent, LearnError> {
        params.validate()?;
        if value.n_out() != 1 || value.n_in() != policy.n_in() {
            return Err(LearnError::Invalid(format!(
                "value network {:?} does not fit policy network {:?} (same input, one output)",
                value.sizes(),
                policy.sizes()
            )));
        }
        Ok(PgAgent {
            opt_pi: Optimizer::new(&policy, &params),
            opt_vf: Optimizer::new(&value, &params),
            g_pi: policy.zero_grads(),
            g_vf: value.zero_grads(),
            ws_pi: Workspace::default(),
            ws_vf: Workspace::default(),
            probs: vec![0.0; policy.n_out()],
            d_logits: Vec::new(),
            d_value: Vec::new(),
            support: Vec::new(),
            perm: Vec::new(),
            adv_mb: Vec::new(),
            terms: Vec::new(),
            policy,
            value,
            params,
            updates: 0,
        })
    }

    /// Fresh networks of `params.hidden` widths.
    pub fn init(
        n_in: usize,
        n_actions: usize,
        params: PgParams,
        rng: &mut Rng,
    ) -> Result<PgAgent, LearnError> {
        let sizes = |n_out: usize| {
            let mut s = vec![n_in];
            s.extend_from_slice(&params.hidden);
            s.push(n_out);
            s
        };
        let policy = Mlp::new(&sizes(n_actions), rng);
        let value = Mlp::new(&sizes(1), rng);
        PgAgent::new(policy, value, params)
    }

    /// `V(x)` for one input.
    pub fn value_of(&mut self, input: &[f32]) -> f32 {
        self.ws_vf.input_mut(&self.value, 1).copy_from_slice(input);
        self.value.forward(&mut self.ws_vf);
        self.ws_vf.output()[0]
    }

    /// The masked distribution of one input (`probs`, 0 outside the mask) and its stats.
    pub fn distribution(&mut self, input: &[f32], mask: Mask) -> (&[f32], Softmax) {
        self.ws_pi.input_mut(&self.policy, 1).copy_from_slice(input);
        self.policy.forward(&mut self.ws_pi);
        let support = Support::of_mask(mask, &mut self.support);
        let sm = masked_softmax(self.ws_pi.output(), support, &mut self.probs);
        (&self.probs, sm)
    }

    /// Sample an action inside `mask` for one input, with its log-probability and `V`.
    pub fn act(&mut self, input: &[f32], mask: Mask, rng: &mut Rng) -> Sampled {
        let (_, sm) = self.distribution(input, mask);
        let support = if mask == Mask::FULL {
            Support::All
        } else {
            Support::Only(&self.support)
        };
        let a = sample(&self.probs, support, rng.uniform());
        let lp = log_prob(self.ws_pi.output(), support, &sm, a);
        let value = self.value_of(input);
        Sampled {
            action: a as u32,
            log_prob: lp as f32,
            value,
        }
    }

    /// Gradients of one minibatch's loss (rollout steps `idx`, with the rollout's
    /// advantages and returns) into the gradient buffers; no optimizer step.
    fn minibatch(
        &mut self,
        rollout: &Rollout,
        idx: &[usize],
        adv: &[f32],
        ret: &[f32],
    ) -> MinibatchStats {
        let b = idx.len();
        let n_in = rollout.n_in();
        let n_act = self.policy.n_out();
        let p = &self.params;
        for (col, &i) in self
            .ws_pi
            .input_mut(&self.policy, b)
            .chunks_exact_mut(n_in)
            .zip(idx)
        {
            col.copy_from_slice(rollout.input(i));
        }
        for (col, &i) in self
            .ws_vf
            .input_mut(&self.value, b)
            .chunks_exact_mut(n_in)
            .zip(idx)
        {
            col.copy_from_slice(rollout.input(i));
        }
        self.policy.forward(&mut self.ws_pi);
        self.value.forward(&mut self.ws_vf);

        // Advantages of the minibatch, standardised as SB3 does (unbiased std).
        self.adv_mb.clear();
        self.adv_mb.extend(idx.iter().map(|&i| adv[i] as f64));
        if p.normalize_advantage && b > 1 {
            let mean = self.adv_mb.iter().sum::<f64>() / b as f64;
            let var = self.adv_mb.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / (b - 1) as f64;
            let inv = 1.0 / (var.sqrt() + 1e-8);
            self.adv_mb.iter_mut().for_each(|a| *a = (*a - mean) * inv);
        }

        let coefs = PolicyCoefs {
            clip: p.clip_range,
            ent_coef: p.ent_coef,
            weight: 1.0 / b as f64,
        };
        self.d_logits.resize(n_act * b, 0.0);
        let logits = self.ws_pi.output();
        let steps = rollout.steps();
        let work = |buf: &mut Vec<u32>, ((d, l), (&i, &advantage)): SampleItem<'_>| {
            let step = &steps[i];
            let s = PolicySample {
                action: step.action as usize,
                old_log_prob: step.log_prob as f64,
                advantage,
            };
            let t = policy_loss_grad(l, Support::of_mask(step.mask, buf), &s, &coefs, d);
            (t, s.old_log_prob)
        };
        // Samples are independent: split them over the pool (deterministic either way).
        if rayon::current_num_threads() > 1 {
            self.d_logits
                .par_chunks_mut(n_act)
                .zip(logits.par_chunks(n_act))
                .zip(idx.par_iter().zip(self.adv_mb.par_iter()))
                .map_init(Vec::new, work)
                .collect_into_vec(&mut self.terms);
        } else {
            self.terms.clear();
            for x in self
                .d_logits
                .chunks_mut(n_act)
                .zip(logits.chunks(n_act))
                .zip(idx.iter().zip(&self.adv_mb))
            {
                self.terms.push(work(&mut self.support, x));
            }
        }
        let mut st = MinibatchStats::default();
        for (t, old) in &self.terms {
            st.policy_loss += t.policy_loss;
            st.entropy += t.entropy;
            st.approx_kl += (t.ratio - 1.0) - (t.log_prob - old);
            st.clip_fraction += t.clipped as u8 as f64;
        }
        self.policy
            .backward_dense(&mut self.ws_pi, &self.d_logits, &mut self.g_pi);

        self.d_value.clear();
        let vf_scale = 2.0 * p.vf_coef / b as f64;
        for (k, &i) in idx.iter().enumerate() {
            let e = self.ws_vf.output()[k] as f64 - ret[i] as f64;
            st.value_loss += e * e;
            self.d_value.push((vf_scale * e) as f32);
        }
        self.value
            .backward_dense(&mut self.ws_vf, &self.d_value, &mut self.g_vf);

        let bf = b as f64;
        st.policy_loss /= bf;
        st.value_loss /= bf;
        st.entropy /= bf;
        st.approx_kl /= bf;
        st.clip_fraction /= bf;
        st.loss = st.policy_loss - p.ent_coef * st.entropy + p.vf_coef * st.value_loss;
        st
    }

    /// Clip both gradients by their joint norm and step both optimizers; returns the norm
    /// before clipping.
    fn apply_grads(&mut self) -> f64 {
        let norm = (self.g_pi.norm_sq() + self.g_vf.norm_sq()).sqrt();
        let max = self.params.max_grad_norm;
        let scale = if max > 0.0 && norm > max {
            (max / (norm + 1e-6)) as f32
        } else {
            1.0
        };
        self.opt_pi.step(&mut self.policy, &self.g_pi, scale);
        self.opt_vf.step(&mut self.value, &self.g_vf, scale);
        self.updates += 1;
        norm
    }

    /// Update on one rollout: GAE, then `n_epochs` passes over shuffled minibatches of
    /// `batch_size`, one optimizer step each.
    pub fn update(&mut self, rollout: &Rollout, rng: &mut Rng) -> UpdateStats {
        let mut out = UpdateStats::default();
        let n = rollout.len();
        if n == 0 {
            return out;
        }
        let (adv, ret) = gae(
            rollout.steps(),
            rollout.last_value,
            self.params.gamma,
            self.params.gae_lambda,
        );
        let mut perm = std::mem::take(&mut self.perm);
        perm.clear();
        perm.extend(0..n);
        let bs = self.params.batch_size.min(n);
        for _ in 0..self.params.n_epochs {
            shuffle(&mut perm, rng);
            for idx in perm.chunks(bs) {
                let st = self.minibatch(rollout, idx, &adv, &ret);
                out.grad_norm += self.apply_grads();
                out.policy_loss += st.policy_loss;
                out.value_loss += st.value_loss;
                out.entropy += st.entropy;
                out.approx_kl += st.approx_kl;
                out.clip_fraction += st.clip_fraction;
                out.loss += st.loss;
                out.gradient_steps += 1;
            }
        }
        self.perm = perm;
        let k = out.gradient_steps.max(1) as f64;
        out.policy_loss /= k;
        out.value_loss /= k;
        out.entropy /= k;
        out.approx_kl /= k;
        out.clip_fraction /= k;
        out.loss /= k;
        out.grad_norm /= k;
        out
    }
}

/// One sample of a minibatch: (d_logits, logits) and (rollout index, advantage).
type SampleItem<'a> = ((&'a mut [f32], &'a [f32]), (&'a usize, &'a f64));

/// Fisher–Yates.
fn shuffle(v: &mut [usize], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        v.swap(i, j);
    }
}

// ---------------------------------------------------------------------------------------
// The trained policy, for evaluation
// ---------------------------------------------------------------------------------------

/// A trained policy network with its normaliser: what acts, and what a checkpoint holds.
#[derive(Clone, Debug, PartialEq)]
pub struct PgPolicyNet {
    /// `OBS_DIM → hidden… → N_ACTIONS` logits.
    pub mlp: Mlp,
    pub norm: Normalizer,
    /// Trained (and so evaluated) inside the mask source's masks.
    pub masked: bool,
}

impl PgPolicyNet {
    fn logits<'w>(&self, obs: &ObsWindow, ws: &'w mut Workspace) -> &'w [f32] {
        self.norm.apply(obs, ws.input_mut(&self.mlp, 1));
        self.mlp.forward(ws);
        ws.output()
    }

    /// The most probable action inside `mask` (the argmax of the logits).
    pub fn greedy(&self, obs: &ObsWindow, mask: Mask, ws: &mut Workspace) -> JointAction {
        let mut buf = Vec::new();
        let support = Support::of_mask(mask, &mut buf);
        let a = argmax(self.logits(obs, ws), support);
        JointAction::from_index(a as u32).unwrap_or(JointAction::OFF)
    }

    /// The masked action probabilities (0 outside `mask`) of one observation.
    pub fn probabilities(&self, obs: &ObsWindow, mask: Mask, ws: &mut Workspace) -> Vec<f32> {
        let mut buf = Vec::new();
        let support = Support::of_mask(mask, &mut buf);
        let logits = self.logits(obs, ws);
        let mut probs = vec![0f32; logits.len()];
        masked_softmax(logits, support, &mut probs);
        probs
    }
}

/// A trained PPO / A2C policy acting greedily (inside the mask when it was trained
/// masked).
pub struct PgPolicy {
    name: String,
    net: Arc<PgPolicyNet>,
    ws: Workspace,
}

impl PgPolicy {
    pub fn new(name: impl Into<String>, net: Arc<PgPolicyNet>) -> PgPolicy {
        PgPolicy {
            name: name.into(),
            net,
            ws: Workspace::default(),
        }
    }

    /// The policy of a checkpoint written by [`train_pg`], named by its `algo`.
    pub fn from_checkpoint(path: &Path) -> Result<PgPolicy, LearnError> {
        let (net, meta) = load_pg_policy(path)?;
        Ok(PgPolicy::new(meta.algo, Arc::new(net)))
    }
}

impl Controller for PgPolicy {
    fn name(&self) -> &str {
        &self.name
    }
    fn masked(&self) -> bool {
        self.net.masked
    }
    fn reset(&mut self, _: u64) {}
    fn act(&mut self, _: &Env, obs: &ObsWindow, mask: Mask) -> JointAction {
        let m = if self.net.masked { mask } else { Mask::FULL };
        self.net.greedy(obs, m, &mut self.ws)
    }
}

// ---------------------------------------------------------------------------------------
// Checkpoints
// ---------------------------------------------------------------------------------------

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

fn save_pg(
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
    crate::train::write_curves(dir, curves)?;
    set.save(&checkpoint_path(dir), meta)?;
    Ok(())
}

/// Load the policy (with its normaliser and masked flag) from a [`train_pg`] checkpoint.
pub fn load_pg_policy(path: &Path) -> Result<(PgPolicyNet, PgCheckpointMeta), LearnError> {
    let l = Loaded::open(path)?;
    let meta: PgCheckpointMeta = l.meta()?;
    crate::train::check_checkpoint_fingerprint(path, meta.schema_fingerprint)?;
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

/// Load the value network of a [`train_pg`] checkpoint.
pub fn load_pg_value(path: &Path) -> Result<Mlp, LearnError> {
    Ok(Loaded::open(path)?.mlp("value")?)
}

// ---------------------------------------------------------------------------------------
// Training loop
// ---------------------------------------------------------------------------------------

/// The result of a PPO / A2C run.
#[derive(Debug)]
pub struct PgOutcome {
    pub policy: PgPolicyNet,
    pub value: Mlp,
    pub curves: Vec<CurvePoint>,
    pub env_steps: u64,
    /// Gradient steps.
    pub updates: u64,
    /// `replay_s` is 0 (no replay); `update_s` includes GAE.
    pub timings: Timings,
    /// Stopped by `spec.stop` at a rollout's end before the budget (checkpoint written).
    pub interrupted: bool,
}

/// Train PPO or A2C (by `params`) with masks from `source`; a full-mask source makes the
/// plain algorithm ("ppo" / "a2c"), any other the masked one ("masked-ppo" /
/// "masked-a2c"). `spec.algo` may be empty (the derived name is used) or must equal the
/// derived name. `spec.total_timesteps` is the budget (whole rollouts, see the module
/// docs); the checkpoint `checkpoint.safetensors` and `train_curve.json` are written to
/// `spec.dir` every `checkpoint_every` steps (at the next rollout end) and at the end.
/// `Progress::epsilon` is 0 and `Progress::loss` is the last update's total loss.
pub fn train_pg(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    source: &dyn MaskSource,
    norm: Normalizer,
    params: &PgParams,
    spec: &TrainSpec,
    progress: &mut dyn FnMut(&Progress),
) -> Result<PgOutcome, LearnError> {
    params.validate()?;
    let masked = source.kind() != MaskSourceKind::Full;
    let algo = params.algo_name(masked);
    if spec.resume {
        return Err(LearnError::Invalid(format!(
            "--resume is only supported for DQN; {algo} runs start from scratch"
        )));
    }
    if !spec.algo.is_empty() && spec.algo != algo {
        return Err(LearnError::Invalid(format!(
            "run named {:?}, but {} with the {} mask source is {algo:?}",
            spec.algo,
            params.algo.name(),
            source.kind().name()
        )));
    }
    crate::train::prepare_run(library, spec)?;

    let mut init_rng = Rng::derive(spec.seed, 0x7067_696e);
    let mut agent = PgAgent::init(OBS_DIM, N_ACTIONS, params.clone(), &mut init_rng)?;
    let mut rng = Rng::derive(spec.seed, 0x7067_7472);
    let total = spec.total_timesteps;
    let mut t = Timings::default();
    let started = Instant::now();
    let mut curves = Vec::new();
    let mut env_steps = 0u64;
    // Episodes finished, and the number of the next episode to start (its start seed).
    let mut episode = 0u64;
    let mut next_episode = 0u64;
    let mut last_ep_reward = f64::NAN;
    let mut last_loss = f64::NAN;
    let mut next_checkpoint = spec.checkpoint_every;
    let meta_of = |agent: &PgAgent, env_steps: u64| PgCheckpointMeta {
        algo: algo.clone(),
        seed: spec.seed,
        env_steps,
        updates: agent.updates,
        total_timesteps: total,
        masked,
        params: params.clone(),
        schema_fingerprint: hvacrl_schema::schema_fingerprint(),
    };
    let new_episode = |env: &mut Env, rng: &mut Rng, episode: u64| {
        crate::train::start_episode(env, rng, spec.seed, episode)
    };

    // One slot per environment (`n_envs`); a rollout takes `n_steps` of each in turn
    // (the policy does not change while it collects, so this is SB3's vectorised rollout
    // in another order).
    let n_envs = params.n_envs.max(1);
    let mut slots = Vec::with_capacity(n_envs);
    for _ in 0..n_envs {
        let mut env = Env::new(cfg, library.clone())?;
        let obs = new_episode(&mut env, &mut rng, next_episode)?;
        next_episode += 1;
        let timer = Instant::now();
        let mask = source.mask(&obs)?;
        t.mask_s += timer.elapsed().as_secs_f64();
        slots.push(Slot {
            env,
            obs,
            mask,
            ep_reward: 0.0,
        });
    }
    let mut x = vec![0f32; OBS_DIM];
    let mut xt = vec![0f32; OBS_DIM];
    let mut rollout = Rollout::new(OBS_DIM);
    let every = (total / 200).max(1);
    let mut interrupted = false;
    while env_steps < total {
        if spec.stop_requested() {
            interrupted = true;
            break;
        }
        if params.lr_linear_decay {
            let left = 1.0 - (env_steps as f64 / total.max(1) as f64).min(1.0);
            agent.set_learning_rate(params.learning_rate * left);
        }
        rollout.clear();
        while rollout.len() < params.n_steps * n_envs {
            let k = rollout.len() / params.n_steps;
            let last_of_segment = n_envs > 1 && (rollout.len() + 1).is_multiple_of(params.n_steps);
            let slot = &mut slots[k];
            norm.apply(&slot.obs, &mut x);
            let timer = Instant::now();
            let s = agent.act(&x, slot.mask, &mut rng);
            t.act_s += timer.elapsed().as_secs_f64();
            let action = JointAction::from_index(s.action)
                .map_err(|e| LearnError::Invalid(format!("sampled action {}: {e}", s.action)))?;
            let timer = Instant::now();
            let out = slot.env.step(action)?;
            t.env_s += timer.elapsed().as_secs_f64();
            env_steps += 1;
            slot.ep_reward += out.reward;
            let end = if !out.done && !last_of_segment {
                StepEnd::Continue
            } else if out.truncated || !out.done {
                // A time limit, or the end of this environment's segment of the rollout:
                // bootstrap from the next state's value.
                norm.apply(&out.obs, &mut xt);
                let timer = Instant::now();
                let v = agent.value_of(&xt);
                t.act_s += timer.elapsed().as_secs_f64();
                StepEnd::Truncated { next_value: v }
            } else {
                StepEnd::Terminal
            };
            rollout.push(
                &x,
                RolloutStep {
                    action: s.action,
                    mask: slot.mask,
                    log_prob: s.log_prob,
                    value: s.value,
                    reward: out.reward as f32,
                    end,
                },
            );
            slot.obs = if out.done {
                curves.push(CurvePoint {
                    algo: algo.clone(),
                    seed: spec.seed,
                    env_step: env_steps,
                    episode_reward: slot.ep_reward,
                    fold: 0,
                    vs_reference: None,
                    greedy_eval: false,
                });
                last_ep_reward = slot.ep_reward;
                slot.ep_reward = 0.0;
                episode += 1;
                next_episode += 1;
                new_episode(&mut slot.env, &mut rng, next_episode - 1)?
            } else {
                out.obs
            };
            let timer = Instant::now();
            slot.mask = source.mask(&slot.obs)?;
            t.mask_s += timer.elapsed().as_secs_f64();
            if env_steps.is_multiple_of(every) {
                progress(&Progress {
                    env_steps,
                    total,
                    updates: agent.updates,
                    episodes: episode,
                    last_episode_reward: last_ep_reward,
                    epsilon: 0.0,
                    loss: last_loss,
                    mean_q: f64::NAN,
                });
            }
        }
        let timer = Instant::now();
        if matches!(
            rollout.steps().last().map(|s| s.end),
            Some(StepEnd::Continue)
        ) {
            norm.apply(&slots[n_envs - 1].obs, &mut x);
            rollout.last_value = agent.value_of(&x);
        }
        let stats = agent.update(&rollout, &mut rng);
        last_loss = stats.loss;
        t.update_s += timer.elapsed().as_secs_f64();
        if spec.checkpoint_every > 0 && env_steps >= next_checkpoint && env_steps < total {
            save_pg(
                &agent,
                &norm,
                &meta_of(&agent, env_steps),
                &curves,
                &spec.dir,
            )?;
            while next_checkpoint <= env_steps {
                next_checkpoint += spec.checkpoint_every;
            }
        }
    }
    save_pg(
        &agent,
        &norm,
        &meta_of(&agent, env_steps),
        &curves,
        &spec.dir,
    )?;
    progress(&Progress {
        env_steps,
        total,
        updates: agent.updates,
        episodes: episode,
        last_episode_reward: last_ep_reward,
        epsilon: 0.0,
        loss: last_loss,
        mean_q: f64::NAN,
    });
    t.total_s = started.elapsed().as_secs_f64();
    Ok(PgOutcome {
        policy: PgPolicyNet {
            mlp: agent.policy,
            norm,
            masked,
        },
        value: agent.value,
        curves,
        env_steps,
        updates: agent.updates,
        timings: t,
        interrupted,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const LOGITS: [f32; 6] = [1.0, 2.0, 0.5, -1.0, 3.0, 0.0];

    fn small_mask() -> Mask {
        Mask::from_zone_sets([0b0011, 0b0110, 0b1000, 0b0001, 0b1000, 0b0011, 0b0001])
            .expect("valid")
    }

    /// (a) Hand-computed softmax, log-probabilities and entropy, masked and not; zeros
    /// outside the mask; samples inside it.
    #[test]
    fn masked_softmax_matches_hand_computation() {
        let mut probs = [0f32; 6];
        // Support {0, 1, 4}: e^1 + e^2 + e^3 = 30.19287485.
        let only = [0u32, 1, 4];
        let sup = Support::Only(&only);
        let sm = masked_softmax(&LOGITS, sup, &mut probs);
        assert!((sm.log_z - 3.407_605_964_444_38).abs() < 1e-6, "{sm:?}");
        assert!(
            (sm.entropy - 0.832_395_581_839_938_9).abs() < 1e-6,
            "{sm:?}"
        );
        let expect = [0.090_030_573, 0.244_728_471, 0.0, 0.0, 0.665_240_956, 0.0];
        for (p, e) in probs.iter().zip(expect) {
            assert!((*p as f64 - e).abs() < 1e-6, "{probs:?}");
        }
        for j in [2, 3, 5] {
            assert_eq!(probs[j], 0.0);
            assert_eq!(log_prob(&LOGITS, sup, &sm, j), f64::NEG_INFINITY);
        }
        assert!((log_prob(&LOGITS, sup, &sm, 1) - (2.0 - 3.407_605_964)).abs() < 1e-6);
        assert_eq!(argmax(&LOGITS, Support::Only(&[0, 1, 2])), 1);
        assert_eq!(argmax(&LOGITS, sup), 4);

        let sm = masked_softmax(&LOGITS, Support::All, &mut probs);
        assert!((sm.log_z - 3.502_835_243_708_68).abs() < 1e-6);
        assert!((sm.entropy - 1.147_799_981_468_766).abs() < 1e-6);
        assert!((probs[3] as f64 - 0.011_077_544_434).abs() < 1e-7);

        // Inverse-CDF samples: inside the support, at the right frequencies.
        masked_softmax(&LOGITS, sup, &mut probs);
        let mut rng = Rng::seed_from_u64(1);
        let mut counts = [0u32; 6];
        for _ in 0..20_000 {
            counts[sample(&probs, sup, rng.uniform())] += 1;
        }
        assert_eq!(counts[2] + counts[3] + counts[5], 0, "{counts:?}");
        assert!(
            (counts[4] as f64 / 20_000.0 - 0.6652).abs() < 0.015,
            "{counts:?}"
        );
        assert_eq!(sample(&probs, sup, 0.999_999_999_9), 4);
        assert_eq!(sample(&probs, sup, 0.0), 0);

        // Full support (block-wise inverse CDF): frequencies, and far-apart mass.
        masked_softmax(&LOGITS, Support::All, &mut probs);
        let mut counts = [0u32; 6];
        for _ in 0..20_000 {
            counts[sample(&probs, Support::All, rng.uniform())] += 1;
        }
        for (c, p) in counts.iter().zip(probs) {
            assert!(
                (*c as f64 / 20_000.0 - p as f64).abs() < 0.015,
                "{counts:?}"
            );
        }
        let mut wide = vec![0f32; N_ACTIONS];
        wide[5] = 0.25;
        wide[700] = 0.25;
        wide[N_ACTIONS - 1] = 0.5;
        let mut hits = [0u32; 3];
        for _ in 0..4000 {
            match sample(&wide, Support::All, rng.uniform()) {
                5 => hits[0] += 1,
                700 => hits[1] += 1,
                a => {
                    assert_eq!(a, N_ACTIONS - 1);
                    hits[2] += 1
                }
            }
        }
        assert!(hits[0] > 850 && hits[1] > 850 && hits[2] > 1800, "{hits:?}");
        assert_eq!(sample(&wide, Support::All, 0.0), 5);
        assert_eq!(sample(&wide, Support::All, 0.999_999_999), N_ACTIONS - 1);

        // The 16,384-way head with a joint mask.
        let m = small_mask();
        let mut buf = Vec::new();
        assert!(matches!(Support::of_mask(m, &mut buf), Support::Only(_)));
        assert_eq!(buf.len(), m.product_size() as usize);
        let sup = Support::Only(&buf);
        let mut rng = Rng::seed_from_u64(2);
        let logits: Vec<f32> = (0..N_ACTIONS).map(|_| rng.normal() as f32).collect();
        let mut probs = vec![0f32; N_ACTIONS];
        masked_softmax(&logits, sup, &mut probs);
        let mut mass = 0f64;
        for (a, &p) in probs.iter().enumerate() {
            let act = JointAction::from_index(a as u32).expect("in range");
            if m.contains(act) {
                assert!(p > 0.0);
                mass += p as f64;
            } else {
                assert_eq!(p, 0.0);
            }
        }
        assert!((mass - 1.0).abs() < 1e-5);
        for _ in 0..500 {
            let a = sample(&probs, sup, rng.uniform());
            assert!(m.contains(JointAction::from_index(a as u32).expect("in range")));
        }
        let g = argmax(&logits, sup);
        assert!(m.contains(JointAction::from_index(g as u32).expect("in range")));
    }

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0f64;
        for k in 0..=200_000 {
            let x = -87.0 * k as f32 / 200_000.0;
            let exact = (x as f64).exp();
            worst = worst.max((exp_nonpos(x) as f64 - exact).abs() / exact);
        }
        assert!(worst < 2e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpos(0.0), 1.0);
        assert_eq!(exp_nonpos(-88.0), 0.0);
        assert_eq!(exp_nonpos(f32::NEG_INFINITY), 0.0);
        // Degenerate logits give the uniform distribution, not NaNs.
        let mut probs = [0f32; 3];
        let sm = masked_softmax(&[0.0, f32::NAN, 1.0], Support::All, &mut probs);
        assert_eq!(probs, [1.0 / 3.0; 3]);
        assert!((sm.entropy - 3f64.ln()).abs() < 1e-12);
    }

    /// The per-sample loss `weight · (L_pg − ent_coef · H)` computed directly in f64.
    fn sample_loss(logits: &[f64], only: &[usize], s: &PolicySample, c: &PolicyCoefs) -> f64 {
        let max = only
            .iter()
            .map(|&j| logits[j])
            .fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = only.iter().map(|&j| (logits[j] - max).exp()).sum();
        let log_z = max + z.ln();
        let h: f64 = only
            .iter()
            .map(|&j| {
                let lp = logits[j] - log_z;
                -lp.exp() * lp
            })
            .sum();
        let lp = logits[s.action] - log_z;
        let r = (lp - s.old_log_prob).exp();
        let pg = match c.clip {
            Some(e) => -(r * s.advantage).min(r.clamp(1.0 - e, 1.0 + e) * s.advantage),
            None => -s.advantage * lp,
        };
        c.weight * (pg - c.ent_coef * h)
    }

    /// (b) The analytic gradient w.r.t. the logits of the clipped surrogate (both
    /// regions, both advantage signs), the plain policy gradient and the entropy bonus,
    /// against central differences, masked and not.
    #[test]
    fn logit_gradients_match_finite_differences() {
        let only_ix = [0u32, 1, 4, 5];
        let only: Vec<usize> = only_ix.iter().map(|&j| j as usize).collect();
        let all: Vec<usize> = (0..6).collect();
        let mut d = [0f32; 6];
        // log π(1) over {0, 1, 4, 5} and over everything.
        let lp_of = |sup: Support<'_>| {
            let mut p = [0f32; 6];
            let sm = masked_softmax(&LOGITS, sup, &mut p);
            log_prob(&LOGITS, sup, &sm, 1)
        };
        for (sup, ix) in [(Support::Only(&only_ix), &only), (Support::All, &all)] {
            let lp = lp_of(sup);
            // (ratio, advantage, clip): unclipped, clipped above with A > 0 (zero pg
            // gradient), clipped below with A < 0, clipped the "inactive" way (r > 1 + ε,
            // A < 0: the unclipped term is the min), and the plain gradient.
            let cases: [(f64, f64, Option<f64>); 5] = [
                (1.05, 1.3, Some(0.2)),
                (1.5, 0.8, Some(0.2)),
                (0.5, -0.7, Some(0.2)),
                (1.6, -1.1, Some(0.2)),
                (1.0, 0.9, None),
            ];
            for (r, adv, clip) in cases {
                for ent_coef in [0.0, 0.3] {
                    let s = PolicySample {
                        action: 1,
                        old_log_prob: lp - r.ln(),
                        advantage: adv,
                    };
                    let c = PolicyCoefs {
                        clip,
                        ent_coef,
                        weight: 0.25,
                    };
                    let t = policy_loss_grad(&LOGITS, sup, &s, &c, &mut d);
                    assert!((t.ratio - r).abs() < 1e-5);
                    let base: Vec<f64> = LOGITS.iter().map(|&v| v as f64).collect();
                    let direct = sample_loss(&base, ix, &s, &c);
                    let ours = c.weight * (t.policy_loss - ent_coef * t.entropy);
                    assert!((direct - ours).abs() < 1e-6, "{direct} vs {ours}");
                    for j in 0..6 {
                        let h = 1e-5;
                        let mut up = base.clone();
                        up[j] += h;
                        let mut down = base.clone();
                        down[j] -= h;
                        let fd = (sample_loss(&up, ix, &s, &c) - sample_loss(&down, ix, &s, &c))
                            / (2.0 * h);
                        assert!(
                            (fd - d[j] as f64).abs() < 1e-5,
                            "r {r} A {adv} clip {clip:?} ent {ent_coef} logit {j}: fd {fd} analytic {}",
                            d[j]
                        );
                        if !ix.contains(&j) {
                            assert_eq!(d[j], 0.0);
                        }
                    }
                }
            }
        }
    }

    fn tiny_agent(params: PgParams, n_in: usize, n_actions: usize, seed: u64) -> PgAgent {
        let mut rng = Rng::seed_from_u64(seed);
        PgAgent::init(n_in, n_actions, params, &mut rng).expect("valid")
    }

    /// (b, assembled) The minibatch loss's gradient w.r.t. both networks' parameters
    /// (advantage normalisation, mixed clip regions, entropy and value terms) against
    /// central differences of the same loss.
    #[test]
    fn minibatch_gradients_match_finite_differences() {
        let mut params = PgParams::ppo();
        params.hidden = vec![8];
        params.ent_coef = 0.05;
        let mut agent = tiny_agent(params, 5, 6, 3);
        let mut rng = Rng::seed_from_u64(4);
        let mut rollout = Rollout::new(5);
        let ratios = [1.0, 1.6, 0.5, 1.05, 0.7, 1.3];
        for (k, &r) in ratios.iter().enumerate() {
            let x: Vec<f32> = (0..5).map(|_| rng.normal() as f32).collect();
            let s = agent.act(&x, Mask::FULL, &mut rng);
            rollout.push(
                &x,
                RolloutStep {
                    action: s.action,
                    mask: Mask::FULL,
                    log_prob: s.log_prob - (r as f32).ln(),
                    value: s.value,
                    reward: k as f32 - 2.0,
                    end: StepEnd::Continue,
                },
            );
        }
        rollout.last_value = 0.3;
        let (adv, ret) = gae(rollout.steps(), rollout.last_value, 0.99, 0.95);
        let idx = [0usize, 1, 2, 3, 4, 5];
        let st = agent.minibatch(&rollout, &idx, &adv, &ret);
        assert!(st.clip_fraction > 0.0 && st.clip_fraction < 1.0, "{st:?}");
        let (g_pi, g_vf) = (agent.g_pi.clone(), agent.g_vf.clone());
        let h = 2e-3f32;
        let mut check = |which: usize, l: usize, k: usize, bias: bool| {
            let analytic = {
                let g = if which == 0 { &g_pi } else { &g_vf };
                if bias {
                    g.b[l][k]
                } else {
                    g.w[l][k]
                }
            } as f64;
            let mut eval = |delta: f32| {
                let net = if which == 0 {
                    &mut agent.policy
                } else {
                    &mut agent.value
                };
                let p = if bias {
                    &mut net.layers[l].b[k]
                } else {
                    &mut net.layers[l].w[k]
                };
                *p += delta;
                let loss = agent.minibatch(&rollout, &idx, &adv, &ret).loss;
                let net = if which == 0 {
                    &mut agent.policy
                } else {
                    &mut agent.value
                };
                let p = if bias {
                    &mut net.layers[l].b[k]
                } else {
                    &mut net.layers[l].w[k]
                };
                *p -= delta;
                loss
            };
            let fd = (eval(h) - eval(-h)) / (2.0 * h as f64);
            assert!(
                (fd - analytic).abs() < 5e-3 * (1.0 + fd.abs()),
                "net {which} layer {l} {} {k}: fd {fd} analytic {analytic}",
                if bias { "b" } else { "w" }
            );
        };
        for l in 0..2 {
            for k in (0..[40, 48][l]).step_by(7) {
                check(0, l, k, false);
            }
            for k in 0..[8, 6][l] {
                check(0, l, k, true);
            }
            for k in (0..[40, 8][l]).step_by(3) {
                check(1, l, k, false);
            }
            check(1, l, 0, true);
        }
    }

    fn step(value: f32, reward: f32, end: StepEnd) -> RolloutStep {
        RolloutStep {
            action: 0,
            mask: Mask::FULL,
            log_prob: 0.0,
            value,
            reward,
            end,
        }
    }

    /// (c) GAE on a hand-computed 3-step example: a time-limit end bootstraps from
    /// V(s_T) and does not carry the advantage across; a terminal does not bootstrap.
    #[test]
    fn gae_matches_hand_computation() {
        let (g, l) = (0.9, 0.8);
        let steps = [
            step(0.5, 1.0, StepEnd::Continue),
            step(1.0, 2.0, StepEnd::Truncated { next_value: 4.0 }),
            step(1.5, 3.0, StepEnd::Continue),
        ];
        // δ2 = 3 + 0.9·2 − 1.5 = 3.3;  δ1 = 2 + 0.9·4 − 1 = 4.6;  δ0 = 1 + 0.9·1 − 0.5 = 1.4
        // A2 = 3.3;  A1 = 4.6;  A0 = 1.4 + 0.9·0.8·4.6 = 4.712.
        let (adv, ret) = gae(&steps, 2.0, g, l);
        let close =
            |a: &[f32], b: &[f64]| a.iter().zip(b).all(|(x, y)| (*x as f64 - y).abs() < 1e-5);
        assert!(close(&adv, &[4.712, 4.6, 3.3]), "{adv:?}");
        assert!(close(&ret, &[5.212, 5.6, 4.8]), "{ret:?}");
        // A terminal instead: δ1 = 2 − 1 = 1, A0 = 1.4 + 0.72 = 2.12.
        let mut steps = steps;
        steps[1].end = StepEnd::Terminal;
        let (adv, _) = gae(&steps, 2.0, g, l);
        assert!(close(&adv, &[2.12, 1.0, 3.3]), "{adv:?}");
        // λ = 1 (A2C): discounted returns minus values.
        let (adv, ret) = gae(&steps[2..], 2.0, 0.99, 1.0);
        assert!(close(&ret, &[3.0 + 0.99 * 2.0]) && close(&adv, &[3.0 + 1.98 - 1.5]));
    }

    /// A one-step bandit: reward 1 for `good`, 0 otherwise; every step is terminal.
    fn bandit(agent: &mut PgAgent, mask: Mask, good: u32, rounds: usize, n: usize) -> (f64, f64) {
        let mut rng = Rng::seed_from_u64(11);
        let n_in = agent.policy.n_in();
        let probe: Vec<f32> = vec![0.5; n_in];
        let p_good = |agent: &mut PgAgent| agent.distribution(&probe, mask).0[good as usize] as f64;
        let before = p_good(agent);
        let mut rollout = Rollout::new(n_in);
        for _ in 0..rounds {
            rollout.clear();
            for _ in 0..n {
                let x: Vec<f32> = (0..n_in).map(|_| 0.5 + 0.1 * rng.normal() as f32).collect();
                let s = agent.act(&x, mask, &mut rng);
                let reward = (s.action == good) as u8 as f32;
                rollout.push(
                    &x,
                    RolloutStep {
                        action: s.action,
                        mask,
                        log_prob: s.log_prob,
                        value: s.value,
                        reward,
                        end: StepEnd::Terminal,
                    },
                );
            }
            agent.update(&rollout, &mut rng);
        }
        (before, p_good(agent))
    }

    /// (d) On a bandit, PPO and A2C raise the probability of the rewarded action; masked,
    /// the distribution stays exactly zero outside the mask.
    #[test]
    fn bandit_probability_of_the_good_action_rises() {
        let mut ppo = PgParams::ppo();
        ppo.hidden = vec![16];
        ppo.n_steps = 64;
        ppo.learning_rate = 3e-3;
        let mut agent = tiny_agent(ppo.clone(), 4, 6, 5);
        let (before, after) = bandit(&mut agent, Mask::FULL, 2, 15, 64);
        assert!(
            after > 0.8 && after > before + 0.5,
            "ppo: {before} -> {after}"
        );
        assert_eq!(agent.updates, 15 * 10);

        let mut a2c = PgParams::a2c();
        a2c.hidden = vec![16];
        a2c.learning_rate = 3e-3;
        let mut agent = tiny_agent(a2c, 4, 6, 6);
        let (before, after) = bandit(&mut agent, Mask::FULL, 2, 300, 5);
        assert!(
            after > 0.8 && after > before + 0.3,
            "a2c: {before} -> {after}"
        );
        assert_eq!(agent.updates, 300);

        // Masked, on the real 16,384-way head.
        let m = small_mask();
        let good = m.iter().nth(3).expect("mask has actions").index() as u32;
        let mut agent = tiny_agent(ppo, 4, N_ACTIONS, 7);
        let (before, after) = bandit(&mut agent, m, good, 10, 64);
        assert!(
            after > 0.5 && after > before + 0.3,
            "masked ppo: {before} -> {after}"
        );
        let probe = vec![0.5f32; 4];
        let probs = agent.distribution(&probe, m).0.to_vec();
        for (a, &p) in probs.iter().enumerate() {
            if !m.contains(JointAction::from_index(a as u32).expect("in range")) {
                assert_eq!(p, 0.0);
            }
        }
    }

    #[test]
    fn rmsprop_matches_pytorch_formula() {
        let mut mlp = Mlp::new(&[2, 1], &mut Rng::seed_from_u64(1));
        let w0 = mlp.layers[0].w.clone();
        let mut g = mlp.zero_grads();
        g.w[0] = vec![0.5, -2.0];
        g.b[0] = vec![1.0];
        let mut opt = RmsProp::new(&mlp, 0.1, 0.99, 1e-5);
        opt.step(&mut mlp, &g, 0.5);
        // s = 0.01 g², step = lr g / (√s + ε) ≈ lr · sign(g) · 10.
        for (k, &gv) in [0.5f32, -2.0].iter().enumerate() {
            let gs = gv * 0.5;
            let s = 0.01 * gs * gs;
            let expect = w0[k] - 0.1 * gs / (s.sqrt() + 1e-5);
            assert!((mlp.layers[0].w[k] - expect).abs() < 1e-5);
        }
    }

    #[test]
    fn params_defaults_and_names() {
        let p = PgParams::ppo();
        p.validate().expect("valid");
        PgParams::a2c().validate().expect("valid");
        assert_eq!(p.algo_name(true), "masked-ppo");
        assert_eq!(PgParams::a2c().algo_name(false), "a2c");
        let mut bad = PgParams::ppo();
        bad.clip_range = Some(1.5);
        assert!(bad.validate().is_err());
    }

    /// A short run on the real env (one episode, two rollouts): curves, checkpoint,
    /// greedy evaluation inside the mask, and the refusals.
    #[test]
    fn train_pg_smoke() {
        use hvacrl_mask::source::FixedSource;
        let cfg = Config::defaults();
        let lib = crate::testing::embedded_library(&cfg);
        let dir = std::env::temp_dir().join(format!("hvacrl-pg-{}", std::process::id()));
        let m = small_mask();
        let source = FixedSource(m);
        let mut params = PgParams::ppo();
        params.hidden = vec![8];
        params.n_steps = 64;
        params.n_epochs = 2;
        let mut spec = TrainSpec {
            algo: String::new(),
            seed: 3,
            total_timesteps: 121,
            dir: dir.clone(),
            checkpoint_every: 0,
            resume: false,
            stop: None,
            monitor: Default::default(),
        };
        let mut calls = 0;
        let out = train_pg(
            &cfg,
            &lib,
            &source,
            Normalizer::identity(),
            &params,
            &spec,
            &mut |_| calls += 1,
        )
        .expect("train");
        assert_eq!(out.env_steps, 128, "two whole rollouts");
        assert_eq!(out.updates, 2 * 2);
        assert_eq!(out.curves.len(), 1);
        assert_eq!(out.curves[0].env_step, 120);
        assert_eq!(out.curves[0].algo, "masked-ppo");
        assert!(out.curves[0].episode_reward.is_finite());
        assert!(out.policy.masked && calls > 0);

        let path = checkpoint_path(&dir);
        let (net, meta) = load_pg_policy(&path).expect("load");
        assert_eq!(net, out.policy);
        assert_eq!(
            (meta.algo.as_str(), meta.env_steps, meta.updates),
            ("masked-ppo", 128, 4)
        );
        assert_eq!(load_pg_value(&path).expect("value"), out.value);
        let mut ctl = PgPolicy::from_checkpoint(&path).expect("controller");
        assert_eq!(ctl.name(), "masked-ppo");
        assert!(ctl.masked());
        let mut env = Env::new(&cfg, lib.clone()).expect("env");
        let obs = env.reset(lib.train()[0], 1).expect("reset");
        assert!(m.contains(ctl.act(&env, &obs, m)));

        spec.algo = "ppo".into();
        let e = train_pg(
            &cfg,
            &lib,
            &source,
            Normalizer::identity(),
            &params,
            &spec,
            &mut |_| {},
        )
        .expect_err("name mismatch");
        assert!(e.to_string().contains("masked-ppo"), "{e}");
        spec.algo = String::new();
        spec.resume = true;
        let e = train_pg(
            &cfg,
            &lib,
            &source,
            Normalizer::identity(),
            &params,
            &spec,
            &mut |_| {},
        )
        .expect_err("resume");
        assert!(e.to_string().contains("only supported for DQN"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Several environments per rollout (the tuned configurations): a rollout is
    /// `n_steps` of each, every environment runs its own episodes (each finished episode
    /// is one curve point, all at 120 steps of their environment), and the names say
    /// "tuned".
    #[test]
    fn rollouts_over_several_environments() {
        use hvacrl_mask::source::FixedSource;
        let cfg = Config::defaults();
        let lib = crate::testing::embedded_library(&cfg);
        let dir = std::env::temp_dir().join(format!("hvacrl-pg-envs-{}", std::process::id()));
        let mut params = PgParams::a2c_tuned();
        params.hidden = vec![8];
        assert_eq!(params.algo_name(true), "masked-a2c-tuned");
        assert_eq!(PgParams::ppo_tuned().algo_name(false), "ppo-tuned");
        params.n_envs = 3;
        params.n_steps = 40;
        params.batch_size = 120;
        let spec = TrainSpec {
            algo: String::new(),
            seed: 5,
            total_timesteps: 360,
            dir: dir.clone(),
            checkpoint_every: 0,
            resume: false,
            stop: None,
            monitor: Default::default(),
        };
        let out = train_pg(
            &cfg,
            &lib,
            &FixedSource(small_mask()),
            Normalizer::identity(),
            &params,
            &spec,
            &mut |_| {},
        )
        .expect("train");
        // 3 rollouts of 3 × 40 steps: each environment did 120 steps, one whole day.
        assert_eq!(out.env_steps, 360);
        assert_eq!(out.updates, 3);
        assert_eq!(out.curves.len(), 3, "one finished day per environment");
        assert!(out.curves.iter().all(|c| c.episode_reward.is_finite()));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
