//! Optimizers: PyTorch's RMSprop (A2C) beside [`Adam`] (PPO), one per network.

use super::params::{PgOptimizer, PgParams};
use crate::nn::{Adam, Grads, Mlp};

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
pub(super) enum Optimizer {
    Adam(Adam),
    RmsProp(RmsProp),
}

impl Optimizer {
    pub(super) fn new(mlp: &Mlp, p: &PgParams) -> Optimizer {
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

    pub(super) fn step(&mut self, mlp: &mut Mlp, g: &Grads, scale: f32) {
        match self {
            Optimizer::Adam(a) => a.step(mlp, g, scale),
            Optimizer::RmsProp(r) => r.step(mlp, g, scale),
        }
    }

    pub(super) fn set_lr(&mut self, lr: f64) {
        match self {
            Optimizer::Adam(a) => a.lr = lr,
            Optimizer::RmsProp(r) => r.lr = lr,
        }
    }
}
