//! Learner speed: DQN gradient updates per second over the 16,384-way head or the factored
//! one, at a given batch size, with full masks (plain DQN: the joint target max needs the
//! whole head) and with narrow masks (masked DQN: the target max is taken inside the mask).

use std::time::Instant;

use hvacrl_learner::dqn::{Dqn, DqnParams, Normalizer, QNetwork, Teaching};
pub use hvacrl_learner::qhead::Head;
use hvacrl_schema::{Mask, Rng, Transition};
use serde::Serialize;

/// One measured configuration.
#[derive(Clone, Debug, Serialize)]
pub struct LearnerBench {
    pub batch: usize,
    /// "full" (plain DQN) or "narrow" (masked DQN with a 12-action next-state mask).
    pub masks: String,
    /// "joint" or "factored".
    pub head: String,
    /// Demonstrations per update (0: untaught), and transitions from the replay.
    pub demos: usize,
    pub replay_rows: usize,
    pub updates: u32,
    pub updates_per_s: f64,
    pub ms_per_update: f64,
    pub threads: usize,
    pub warmup: u32,
}

/// A fixed narrow mask like the kNN labels (2 × 2 × 3 × 1 × 1 × 1 × 1 = 12 actions).
pub fn narrow_mask() -> Mask {
    Mask::from_zone_sets([0b0011, 0b0110, 0b0111, 0b0001, 0b0010, 0b0100, 0b1000])
        .unwrap_or(Mask::FULL)
}

/// Random transitions whose masks are `mask`.
pub fn batch(rng: &mut Rng, n: usize, mask: Mask) -> Vec<Transition> {
    (0..n)
        .map(|_| {
            let mut t = Transition::zeroed();
            for v in t.obs.iter_mut().chain(t.next_obs.iter_mut()) {
                *v = rng.normal() as f32;
            }
            t.action = mask.sample(rng).index();
            t.reward = -10.0 * rng.uniform() as f32;
            t.mask = mask.bits();
            t.next_mask = mask.bits();
            t
        })
        .collect()
}

/// A learner with the paper's network (142 → 256 → 256 → 16,384, `Head::Joint`) or the
/// factored head (142 → 256 → 256 → 30).
pub fn learner(hidden: &[usize], head: Head) -> Dqn {
    let mut rng = Rng::seed_from_u64(1);
    Dqn::new(
        QNetwork::new(hidden, head, Normalizer::identity(), &mut rng),
        DqnParams {
            gamma: 0.99,
            learning_rate: 2.3e-3,
            max_grad_norm: 10.0,
            reward_scale: 1.0,
            double: false,
            decomposed: false,
            policy_average: 0.0,
        },
    )
}

/// Time `updates` updates at `batch_size` after `warmup` untimed ones (a long warm-up
/// reaches the steady state of a training run, where most head rows' Adam moments have
/// decayed for hundreds of steps). `taught`: with the teacher's large-margin loss, on
/// batches of (replay rows, demonstrations) as the pipeline's learner takes them
/// (`DqnConfig::taught_rows`; the factored head).
pub fn learner_updates(
    batch_size: usize,
    mask: Mask,
    head: Head,
    updates: u32,
    warmup: u32,
    taught: Option<(Teaching, (usize, usize))>,
) -> LearnerBench {
    let mut dqn = learner(&[256, 256], head);
    let mut rng = Rng::seed_from_u64(2);
    let (replay_rows, demos) = taught.map_or((batch_size, 0), |(_, rows)| rows);
    let batches: Vec<Vec<Transition>> =
        (0..8).map(|_| batch(&mut rng, replay_rows, mask)).collect();
    let demo_batches: Vec<Vec<Transition>> = (0..8).map(|_| batch(&mut rng, demos, mask)).collect();
    let step = |dqn: &mut Dqn, k: u32| {
        let k = k as usize % batches.len();
        match taught {
            Some((t, _)) => dqn.update_taught(&batches[k], &demo_batches[k], Some(t)),
            None => dqn.update(&batches[k]),
        }
    };
    for k in 0..warmup.max(1) {
        step(&mut dqn, k);
    }
    let t0 = Instant::now();
    for k in 0..updates {
        step(&mut dqn, k);
    }
    let s = t0.elapsed().as_secs_f64();
    LearnerBench {
        batch: batch_size,
        masks: if mask == Mask::FULL { "full" } else { "narrow" }.to_string(),
        demos,
        replay_rows,
        head: head.name().to_string(),
        updates,
        updates_per_s: updates as f64 / s,
        ms_per_update: 1e3 * s / updates as f64,
        threads: rayon::current_num_threads(),
        warmup,
    }
}
