//! The trained policy, for evaluation.

use std::sync::Arc;

use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{JointAction, Mask};
use hvacrl_sim::env::Env;

use super::categorical::{argmax, masked_softmax, Support};
use crate::dqn::Normalizer;
use crate::nn::{Mlp, Workspace};
use hvacrl_sim::control::Controller;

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
}

impl Controller for PgPolicy {
    fn name(&self) -> &str {
        &self.name
    }
    fn masked(&self) -> bool {
        self.net.masked
    }
    fn act(&mut self, _: &Env, obs: &ObsWindow, mask: Mask) -> JointAction {
        let m = if self.net.masked { mask } else { Mask::FULL };
        self.net.greedy(obs, m, &mut self.ws)
    }
}
