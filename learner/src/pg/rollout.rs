//! Rollouts and GAE: the steps one rollout collected, with their network inputs, and the
//! advantages and returns computed from them.

use hvacrl_schema::Mask;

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
    /// Action index (a [`JointAction`](hvacrl_schema::JointAction) index for the 16,384-way head).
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
