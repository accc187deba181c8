//! The one trait of everything that acts in an [`Env`]: the learned policies, the rule
//! baselines, the planners and the language model, so that evaluation treats them alike.

use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{JointAction, Mask};

use crate::env::Env;
use crate::SimError;

/// Something that chooses joint actions.
pub trait Controller: Send {
    /// Name in tables ("masked-dqn", "full-random", …).
    fn name(&self) -> &str;

    /// Does it act inside the mask source's masks (so its mask share is reported)? Most
    /// controllers act on every action.
    fn masked(&self) -> bool {
        false
    }

    /// Start of an episode (a controller without state between episodes ignores it).
    fn reset(&mut self, _seed: u64) {}

    /// The action for the env's current step; `mask` is the state's mask (full for
    /// unmasked controllers).
    fn act(&mut self, env: &Env, obs: &ObsWindow, mask: Mask) -> JointAction;

    /// The controller's own estimate of the return of `action` in `obs`, in reward units
    /// (value-based learners; `None` for the rest).
    fn q_value(&mut self, _obs: &ObsWindow, _action: JointAction) -> Option<f64> {
        None
    }

    /// Why the last [`Controller::act`] could not choose as designed (a planner whose
    /// model failed), taken once; the evaluation stops with it instead of scoring the
    /// fallback action.
    fn take_error(&mut self) -> Option<SimError> {
        None
    }
}
