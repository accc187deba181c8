//! The paper's direct-LLM control baseline as a [`Controller`].

use std::sync::Arc;

use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{JointAction, Mask};
use hvacrl_sim::control::Controller;
use hvacrl_sim::env::Env;

use crate::decode::LlmModel;

/// The paper's direct-LLM control baseline: the language model answers one level per FCU
/// (the action schema, constrained decoding) and that is the action. A decoding failure
/// (never expected: the grammar makes every output valid) keeps the previous levels and
/// is counted.
pub struct LlmDirect {
    model: Arc<LlmModel>,
    last: JointAction,
    failures: u64,
}

impl LlmDirect {
    /// A controller over a direct-task model.
    pub fn new(model: Arc<LlmModel>) -> LlmDirect {
        LlmDirect {
            model,
            last: JointAction::default(),
            failures: 0,
        }
    }

    /// Steps whose decoding failed.
    pub fn failures(&self) -> u64 {
        self.failures
    }
}

impl Controller for LlmDirect {
    fn name(&self) -> &str {
        "llm"
    }
    fn reset(&mut self, _seed: u64) {
        self.last = JointAction::default();
    }
    fn act(&mut self, _: &Env, obs: &ObsWindow, _: Mask) -> JointAction {
        match self.model.actions(std::slice::from_ref(obs)) {
            Ok(v) if !v.is_empty() => self.last = v[0],
            _ => self.failures += 1,
        }
        self.last
    }
}
