//! The update step of [`PgAgent`]: one minibatch's loss and gradients, the joint
//! gradient-norm clip and the optimizer steps, and the epochs over a rollout.

use hvacrl_schema::Rng;
use rayon::prelude::*;

use super::agent::PgAgent;
use super::categorical::{policy_loss_grad, PolicyCoefs, PolicySample, Support};
use super::rollout::{gae, Rollout};
use crate::nn::{Mlp, Workspace};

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

impl MinibatchStats {
    /// Add `o`'s terms to these.
    fn accumulate(&mut self, o: &MinibatchStats) {
        self.policy_loss += o.policy_loss;
        self.value_loss += o.value_loss;
        self.entropy += o.entropy;
        self.approx_kl += o.approx_kl;
        self.clip_fraction += o.clip_fraction;
        self.loss += o.loss;
    }

    /// Divide every term by `k`.
    fn divide(&mut self, k: f64) {
        self.policy_loss /= k;
        self.value_loss /= k;
        self.entropy /= k;
        self.approx_kl /= k;
        self.clip_fraction /= k;
        self.loss /= k;
    }
}

/// Statistics of one rollout's update (means over its minibatches).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    /// The minibatches' loss terms, averaged.
    pub mean: MinibatchStats,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Gradient steps taken.
    pub gradient_steps: u64,
}

impl PgAgent {
    /// Gradients of one minibatch's loss (rollout steps `idx`, with the rollout's
    /// advantages and returns) into the gradient buffers; no optimizer step.
    pub(super) fn minibatch(
        &mut self,
        rollout: &Rollout,
        idx: &[usize],
        adv: &[f32],
        ret: &[f32],
    ) -> MinibatchStats {
        let b = idx.len();
        let n_act = self.policy.n_out();
        let p = &self.params;
        fill_inputs(&mut self.ws_pi, &self.policy, rollout, idx);
        fill_inputs(&mut self.ws_vf, &self.value, rollout, idx);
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

        // (`loss` is still 0 here: it is made of the means.)
        st.divide(b as f64);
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
                out.mean.accumulate(&st);
                out.gradient_steps += 1;
            }
        }
        self.perm = perm;
        let k = out.gradient_steps.max(1) as f64;
        out.mean.divide(k);
        out.grad_norm /= k;
        out
    }
}
/// The inputs of rollout steps `idx`, as `net`'s batch in `ws`.
fn fill_inputs(ws: &mut Workspace, net: &Mlp, rollout: &Rollout, idx: &[usize]) {
    let n_in = rollout.n_in();
    for (col, &i) in ws.input_mut(net, idx.len()).chunks_exact_mut(n_in).zip(idx) {
        col.copy_from_slice(rollout.input(i));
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
