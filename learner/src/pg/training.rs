//! The PPO / A2C training loop: rollouts over one or more environments, an update after
//! each, periodic checkpoints.

use std::sync::Arc;
use std::time::Instant;

use hvacrl_config::Config;
use hvacrl_mask::source::MaskSource;
use hvacrl_schema::layout::OBS_DIM;
use hvacrl_schema::{JointAction, Mask, MaskSourceKind, Rng, N_ACTIONS};
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;

use super::agent::PgAgent;
use super::checkpoint::{save_pg, PgCheckpointMeta};
use super::params::PgParams;
use super::policy::PgPolicyNet;
use super::rollout::{Rollout, RolloutStep, StepEnd};
use crate::dqn::Normalizer;
use crate::error::LearnError;
use crate::nn::Mlp;
use crate::results::CurvePoint;
use crate::session::{Counters, Progress, Timings, TrainSpec};

/// One environment of a rollout and its running episode.
struct Slot {
    env: Env,
    obs: hvacrl_schema::layout::ObsWindow,
    mask: Mask,
    ep_reward: f64,
}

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
/// derived name. `spec.total_timesteps` is the budget (whole rollouts, see the
/// [`crate::pg`] docs); the checkpoint `checkpoint.safetensors` and `train_curve.json` are written to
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
    crate::session::prepare_run(library, spec)?;

    let mut init_rng = Rng::derive(spec.seed, 0x7067_696e);
    let mut agent = PgAgent::init(OBS_DIM, N_ACTIONS, params.clone(), &mut init_rng)?;
    let mut rng = Rng::derive(spec.seed, 0x7067_7472);
    let total = spec.total_timesteps;
    let mut t = Timings::default();
    let started = Instant::now();
    let mut curves = Vec::new();
    let mut env_steps = 0u64;
    // What `progress` is shown besides the steps and updates: episodes finished, the last
    // one's reward, the last update's loss.
    let mut shown = Counters::start(total, 0);
    // The number of the next episode to start (its start seed).
    let mut next_episode = 0u64;
    let mut next_checkpoint = spec.checkpoint_every;
    let checkpoint = |agent: &PgAgent, curves: &[CurvePoint], env_steps| {
        let meta = PgCheckpointMeta {
            algo: algo.clone(),
            seed: spec.seed,
            env_steps,
            updates: agent.updates,
            total_timesteps: total,
            masked,
            params: params.clone(),
            schema_fingerprint: hvacrl_schema::schema_fingerprint(),
        };
        save_pg(agent, &norm, &meta, curves, &spec.dir)
    };
    let new_episode = |env: &mut Env, rng: &mut Rng, episode: u64| {
        crate::session::start_episode(env, rng, spec.seed, episode)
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
                shown.last_episode_reward = slot.ep_reward;
                slot.ep_reward = 0.0;
                shown.episodes += 1;
                next_episode += 1;
                new_episode(&mut slot.env, &mut rng, next_episode - 1)?
            } else {
                out.obs
            };
            let timer = Instant::now();
            slot.mask = source.mask(&slot.obs)?;
            t.mask_s += timer.elapsed().as_secs_f64();
            if env_steps.is_multiple_of(every) {
                shown.updates = agent.updates;
                progress(&Progress {
                    env_steps,
                    counters: shown,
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
        shown.loss = stats.mean.loss;
        t.update_s += timer.elapsed().as_secs_f64();
        if spec.checkpoint_every > 0 && env_steps >= next_checkpoint && env_steps < total {
            checkpoint(&agent, &curves, env_steps)?;
            while next_checkpoint <= env_steps {
                next_checkpoint += spec.checkpoint_every;
            }
        }
    }
    checkpoint(&agent, &curves, env_steps)?;
    shown.updates = agent.updates;
    progress(&Progress {
        env_steps,
        counters: shown,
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
