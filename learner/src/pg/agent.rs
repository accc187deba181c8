//! The actor-critic learner: the policy and value networks, their optimizers and buffers,
//! and acting (its update step is in `update`).

use hvacrl_schema::{Mask, Rng};

use super::categorical::{log_prob, masked_softmax, sample, SampleTerms, Softmax, Support};
use super::optim::Optimizer;
use super::params::PgParams;
use crate::error::LearnError;
use crate::nn::{Grads, Mlp, Workspace};

/// An action drawn by [`PgAgent::act`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sampled {
    pub action: u32,
    pub log_prob: f32,
    pub value: f32,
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
    pub(super) opt_pi: Optimizer,
    pub(super) opt_vf: Optimizer,
    pub(super) g_pi: Grads,
    pub(super) g_vf: Grads,
    pub(super) ws_pi: Workspace,
    pub(super) ws_vf: Workspace,
    pub(super) probs: Vec<f32>,
    pub(super) d_logits: Vec<f32>,
    pub(super) d_value: Vec<f32>,
    pub(super) support: Vec<u32>,
    pub(super) perm: Vec<usize>,
    pub(super) adv_mb: Vec<f64>,
    pub(super) terms: Vec<(SampleTerms, f64)>,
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
}
