//! The held-out probe that scores the learner while it trains ([`HeldoutProbe`]): the
//! greedy policy on the held-out days against the tuned rule, the learning curve's points.

use std::sync::Arc;

use hvacrl_mask::source::MaskSource;
use hvacrl_sim::env::Env;

use hvacrl_learner::agents::QPolicy;
use hvacrl_learner::baselines::Thermostat;
use hvacrl_learner::dqn::QNetwork;
use hvacrl_learner::error::LearnError;
use hvacrl_learner::eval::run_episode;
use hvacrl_learner::session::Monitor;

use crate::learner::PolicyProbe;

/// The greedy policy on the held-out days every [`Monitor::eval_every`] transitions, inside
/// `source`'s masks (plain DQN's source gives full ones), against the monitor's reference
/// (the tuned rule) on the same starts.
pub struct HeldoutProbe {
    monitor: Monitor,
    env: Env,
    source: Arc<dyn MaskSource>,
    days: Vec<usize>,
    /// The reference's rewards on the starts, filled by the first score.
    reference: Vec<Option<f64>>,
}

impl HeldoutProbe {
    /// A probe on `env`'s library's held-out days.
    pub fn new(monitor: Monitor, env: Env, source: Arc<dyn MaskSource>) -> HeldoutProbe {
        let days = env.library().heldout().to_vec();
        HeldoutProbe {
            monitor,
            env,
            source,
            days,
            reference: Vec::new(),
        }
    }

    fn starts(&self) -> Vec<(usize, u64)> {
        (0..self.monitor.eval_seeds.max(1) as u64)
            .flat_map(|seed| self.days.iter().map(move |&day| (day, seed)))
            .collect()
    }
}

impl PolicyProbe for HeldoutProbe {
    fn every(&self) -> u64 {
        if self.days.is_empty() {
            0
        } else {
            self.monitor.eval_every
        }
    }

    fn score(&mut self, net: &QNetwork) -> Result<(f64, Option<f64>), LearnError> {
        let starts = self.starts();
        let source = self.source.as_ref();
        if self.reference.len() != starts.len() {
            self.reference.clear();
            for &(day, seed) in &starts {
                let r = match self.monitor.reference {
                    Some(p) => {
                        let mut ctl = Thermostat::new("reference", p);
                        let (ep, _) =
                            run_episode(&mut self.env, source, &mut ctl, day, seed, 1.0, false)?;
                        Some(ep.reward)
                    }
                    None => None,
                };
                self.reference.push(r);
            }
        }
        let mut ctl = QPolicy::new("greedy", Arc::new(net.clone()), true);
        let (mut sum, mut diff) = (0.0, 0.0);
        for (&(day, seed), r) in starts.iter().zip(&self.reference) {
            let (ep, _) = run_episode(&mut self.env, source, &mut ctl, day, seed, 1.0, false)?;
            sum += ep.reward;
            diff += r.map_or(0.0, |r| ep.reward - r);
        }
        let n = starts.len().max(1) as f64;
        Ok((sum / n, self.monitor.reference.map(|_| diff / n)))
    }
}
