//! The one-process DQN training loop (masked DQN and plain DQN), with the memory-mapped
//! replay file, periodic checkpoints and `--resume`.
//!
//! Schedule (Stable-Baselines3's DQN, which the paper's code used): one environment; every
//! step's transition goes to the replay; ε decays linearly to `exploration_final_eps` over
//! `exploration_fraction` of the run; after `learning_starts` steps, every `train_freq`
//! steps run `gradient_steps` updates at `batch_size`; the target network is copied every
//! `target_update_interval` steps.
//!
//! The run bookkeeping it shares with PPO / A2C and the pipeline learner (the run spec,
//! progress, the run directory's files, checkpoints and `--resume`) is in
//! [`crate::session`]; its public items are re-exported here under their older paths.

use std::sync::Arc;
use std::time::Instant;

use hvacrl_config::Config;
use hvacrl_mask::source::MaskSource;
use hvacrl_schema::{Rng, Transition};
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;

use crate::agents::QPolicy;
use crate::baselines::Thermostat;
use crate::dqn::{epsilon, learning_rate_at, Normalizer, QNetwork, Teaching};
use crate::error::LearnError;
use crate::nstep::NStep;
use crate::replay::ReplayFile;
use crate::results::CurvePoint;
pub use crate::session::{
    checkpoint_path, demos_path, load_qnetwork, replay_path, CheckpointMeta, DiskNeeds, Monitor,
    Progress, Timings, TrainSpec,
};
use crate::session::{
    meta_of, new_or_resumed, open_replay, open_ring, prepare_run, save, start_episode_at, Resumed,
};

// The DQN loop's monitoring (the settings, [`Monitor`], are part of the run spec).
impl Monitor {
    /// Reward of the reference on `(day, seed)`'s start, if there is a reference.
    fn reference_reward(
        &self,
        env: &mut Env,
        source: &dyn MaskSource,
        days: (usize, usize),
        seed: u64,
    ) -> Result<Option<f64>, LearnError> {
        let Some(p) = self.reference else {
            return Ok(None);
        };
        let mut ctl = Thermostat::new("reference", p);
        let (ep, _) = crate::eval::run_episode_on(env, source, &mut ctl, days, seed, 1.0, false)?;
        Ok(Some(ep.reward))
    }

    /// The greedy policy's mean held-out reward, and its mean difference to the
    /// reference's on the same starts. The policy acts inside `source`'s masks (plain
    /// DQN's source gives full ones). `reference` holds the reference's rewards on these
    /// starts: filled by the first call, reused by the later ones.
    fn evaluate(
        &self,
        env: &mut Env,
        source: &dyn MaskSource,
        net: &QNetwork,
        days: &[usize],
        reference: &mut Vec<Option<f64>>,
    ) -> Result<(f64, Option<f64>), LearnError> {
        let mut ctl = QPolicy::new("greedy", Arc::new(net.clone()), true);
        let starts: Vec<(usize, u64)> = (0..self.eval_seeds.max(1) as u64)
            .flat_map(|seed| days.iter().map(move |&day| (day, seed)))
            .collect();
        if reference.len() != starts.len() {
            reference.clear();
            for &(day, seed) in &starts {
                reference.push(self.reference_reward(env, source, (day, day), seed)?);
            }
        }
        let (mut sum, mut diff) = (0.0, 0.0);
        for (&(day, seed), r) in starts.iter().zip(reference.iter()) {
            let (ep, _) = crate::eval::run_episode(env, source, &mut ctl, day, seed, 1.0, false)?;
            sum += ep.reward;
            diff += r.map_or(0.0, |r| ep.reward - r);
        }
        let n = starts.len().max(1) as f64;
        Ok((sum / n, self.reference.map(|_| diff / n)))
    }
}

/// The result of a run.
#[derive(Debug)]
pub struct TrainOutcome {
    pub net: QNetwork,
    pub curves: Vec<CurvePoint>,
    pub env_steps: u64,
    pub updates: u64,
    pub timings: Timings,
    /// Stopped by [`TrainSpec::stop`] before `total_timesteps` (the checkpoint holds
    /// `env_steps`).
    pub interrupted: bool,
}

/// The planner a learner is taught from (`[dqn] teacher`): it acts the first
/// `teacher_episodes` training episodes, then labels every `teacher_every`-th state the
/// learner visits; its decisions (state, mask, action) are kept in the run directory's
/// `demos.bin` (the replay format, so `--resume` keeps them) and every update adds the
/// large-margin loss on a batch of them. It plans inside the learner's masks (plain DQN's
/// are full).
pub(crate) struct Teacher {
    mpc: crate::mpc::Mpc,
    demos: ReplayFile,
    /// Environment steps acted by the teacher at the start of the run.
    acting_steps: u64,
    every: u64,
    teaching: Teaching,
    batch: Vec<Transition>,
    /// Decisions taken so far in this process.
    decisions: u64,
}

impl Teacher {
    /// Refuse a teacher the configured head cannot learn from (before a run writes).
    pub(crate) fn check(cfg: &Config) -> Result<(), LearnError> {
        let d = &cfg.dqn;
        if d.teacher != "none" && d.head != crate::qhead::Head::Factored {
            return Err(LearnError::Invalid(format!(
                "[dqn] teacher = {:?} teaches the factored head only (its margin loss takes the factored head's exact max over the mask); with head = {:?} set [dqn] teacher = \"none\"",
                d.teacher,
                d.head.name()
            )));
        }
        Ok(())
    }

    /// The teacher of `cfg`, or `None` for `teacher = "none"`.
    pub(crate) fn of(
        cfg: &Config,
        library: &Arc<DayLibrary>,
        spec: &TrainSpec,
        steps_per_episode: u64,
    ) -> Result<Option<Teacher>, LearnError> {
        let d = &cfg.dqn;
        if d.teacher == "none" {
            return Ok(None);
        }
        let mut plan = crate::mpc::MpcSpec::named(&d.teacher, cfg, library)?;
        plan.masked = true;
        Ok(Some(Teacher {
            mpc: crate::mpc::Mpc::new(cfg, library, plan),
            demos: open_ring(spec, &demos_path(&spec.dir), d.teacher_buffer)?,
            acting_steps: d.teacher_episodes as u64 * steps_per_episode,
            every: d.teacher_every as u64,
            teaching: Teaching {
                weight: d.teacher_weight as f32,
                margin: d.teacher_margin as f32,
            },
            batch: Vec::new(),
            decisions: 0,
        }))
    }

    /// The teacher's decision at `env`'s state inside `mask`, kept as a demonstration.
    fn decide(
        &mut self,
        env: &Env,
        obs: &hvacrl_schema::layout::ObsWindow,
        mask: hvacrl_schema::Mask,
    ) -> Result<hvacrl_schema::JointAction, LearnError> {
        use crate::agents::Controller;
        let a = self.mpc.act(env, obs, mask);
        if let Some(e) = self.mpc.take_error() {
            return Err(e);
        }
        self.decisions += 1;
        self.demos.push(&Transition {
            obs: *obs,
            next_obs: *obs,
            mask: mask.bits(),
            next_mask: mask.bits(),
            action: a.index(),
            horizon: 1,
            ..Transition::zeroed()
        })?;
        Ok(a)
    }

    /// A batch of the kept decisions for an update (empty before the first).
    fn sample(&mut self, rng: &mut Rng, n: usize) -> (&[Transition], Teaching) {
        if self.demos.is_empty() {
            self.batch.clear();
        } else {
            self.demos.sample_uniform(rng, n, &mut self.batch);
        }
        (&self.batch, self.teaching)
    }
}

/// Train (masked) DQN with masks from `source` (a full-mask source makes it plain DQN).
pub fn train_dqn(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    source: &dyn MaskSource,
    norm: Normalizer,
    spec: &TrainSpec,
    progress: &mut dyn FnMut(&Progress),
) -> Result<TrainOutcome, LearnError> {
    let d = &cfg.dqn;
    Teacher::check(cfg)?;
    prepare_run(library, spec)?;
    let Resumed {
        mut dqn,
        mut env_steps,
        mut curves,
        mut rng,
        hidden,
    } = new_or_resumed(cfg, norm, spec)?;
    let mut replay = open_replay(cfg, spec)?;
    let mut nstep = NStep::new(d.n_step as usize, d.gamma);

    let mut env = Env::new(cfg, library.clone())?;
    let total = spec.total_timesteps;
    let mut t = Timings::default();
    let started = Instant::now();
    let mut batch = Vec::with_capacity(d.batch_size as usize);
    let mut episode = 0u64;
    let mut ep_reward = 0.0;
    let mut last_ep_reward = f64::NAN;
    let mut last_loss = f64::NAN;
    let mut last_q = f64::NAN;
    let new_episode =
        |env: &mut Env, rng: &mut Rng, episode: u64| start_episode_at(env, rng, spec.seed, episode);
    let (mut obs, mut day, mut start) = new_episode(&mut env, &mut rng, episode)?;
    let mut teacher = Teacher::of(cfg, library, spec, env.steps_per_episode() as u64)?;
    if let Some(tc) = teacher.as_mut() {
        crate::agents::Controller::reset(&mut tc.mpc, start);
    }
    let mon = &spec.monitor;
    let mut side_env = Env::new(cfg, library.clone())?;
    let heldout = library.heldout().to_vec();
    // The reference's rewards on the evaluation starts, filled at the first evaluation.
    let mut heldout_reference = Vec::new();
    let mut next_eval = env_steps
        .checked_div(mon.eval_every)
        .map_or(u64::MAX, |k| (k + 1) * mon.eval_every);
    let timer = Instant::now();
    let mut mask = source.mask(&obs)?;
    t.mask_s += timer.elapsed().as_secs_f64();
    let every = (total / 200).max(1);
    let mut interrupted = false;
    while env_steps < total {
        if spec.stop_requested() {
            interrupted = true;
            break;
        }
        let eps = epsilon(
            env_steps,
            total,
            d.exploration_fraction,
            d.exploration_final_eps,
        );
        let timer = Instant::now();
        let action = match teacher.as_mut() {
            Some(tc) if env_steps < tc.acting_steps => {
                let a = tc.decide(&env, &obs, mask)?;
                t.teacher_s += timer.elapsed().as_secs_f64();
                a
            }
            Some(tc) if tc.every > 0 && env_steps.is_multiple_of(tc.every) => {
                tc.decide(&env, &obs, mask)?;
                t.teacher_s += timer.elapsed().as_secs_f64();
                let timer = Instant::now();
                let a = dqn.act(&obs, mask, eps, &mut rng);
                t.act_s += timer.elapsed().as_secs_f64();
                a
            }
            _ => {
                let a = dqn.act(&obs, mask, eps, &mut rng);
                t.act_s += timer.elapsed().as_secs_f64();
                a
            }
        };
        let timer = Instant::now();
        let out = env.step(action)?;
        t.env_s += timer.elapsed().as_secs_f64();
        let timer = Instant::now();
        let next_mask = source.mask(&out.obs)?;
        t.mask_s += timer.elapsed().as_secs_f64();
        let tr = Transition {
            obs,
            next_obs: out.obs,
            reward: out.reward as f32,
            mask: mask.bits(),
            next_mask: next_mask.bits(),
            env_id: 0,
            step: out.info.minute,
            action: action.index(),
            done: (out.done && !out.truncated) as u8,
            truncated: out.truncated as u8,
            horizon: 1,
            _pad: 0,
            zone_rewards: out.zone_rewards.map(|r| r as f32),
            _pad2: 0,
            episode_id: episode,
            policy_version: dqn.updates,
        };
        let timer = Instant::now();
        let mut pushed = Ok(());
        nstep.push(&tr, &mut |x| {
            if pushed.is_ok() {
                pushed = replay.push(&x);
            }
        });
        pushed?;
        t.replay_s += timer.elapsed().as_secs_f64();
        env_steps += 1;
        ep_reward += out.reward;
        if out.done {
            let timer = Instant::now();
            let vs = mon.reference_reward(&mut side_env, source, day, start)?;
            t.monitor_s += timer.elapsed().as_secs_f64();
            curves.push(CurvePoint {
                algo: spec.algo.clone(),
                seed: spec.seed,
                env_step: env_steps,
                episode_reward: ep_reward,
                fold: 0,
                vs_reference: vs.map(|r| ep_reward - r),
                greedy_eval: false,
            });
            last_ep_reward = ep_reward;
            ep_reward = 0.0;
            episode += 1;
            (obs, day, start) = new_episode(&mut env, &mut rng, episode)?;
            if let Some(tc) = teacher.as_mut() {
                crate::agents::Controller::reset(&mut tc.mpc, start);
            }
            let timer = Instant::now();
            mask = source.mask(&obs)?;
            t.mask_s += timer.elapsed().as_secs_f64();
        } else {
            obs = out.obs;
            mask = next_mask;
        }
        if env_steps.is_multiple_of(d.target_update_interval.max(1) as u64) {
            dqn.sync_target();
        }
        if env_steps >= d.learning_starts && env_steps.is_multiple_of(d.train_freq.max(1) as u64) {
            let timer = Instant::now();
            dqn.opt.lr = learning_rate_at(d.learning_rate, env_steps, total, d.lr_final_fraction);
            for _ in 0..d.gradient_steps {
                replay.sample_uniform(&mut rng, d.batch_size as usize, &mut batch);
                let u = match teacher.as_mut() {
                    Some(tc) => {
                        let (demos, teaching) = tc.sample(&mut rng, d.batch_size as usize);
                        dqn.update_taught(&batch, demos, Some(teaching))
                    }
                    None => dqn.update(&batch),
                };
                last_loss = u.loss;
                last_q = u.mean_q;
            }
            t.update_s += timer.elapsed().as_secs_f64();
        }
        if env_steps >= next_eval && !heldout.is_empty() {
            next_eval += mon.eval_every;
            let timer = Instant::now();
            let (mean, vs) = mon.evaluate(
                &mut side_env,
                source,
                &dqn.policy(),
                &heldout,
                &mut heldout_reference,
            )?;
            t.monitor_s += timer.elapsed().as_secs_f64();
            curves.push(CurvePoint {
                algo: spec.algo.clone(),
                seed: spec.seed,
                env_step: env_steps,
                episode_reward: mean,
                fold: 0,
                vs_reference: vs,
                greedy_eval: true,
            });
        }
        if spec.checkpoint_every > 0 && env_steps.is_multiple_of(spec.checkpoint_every) {
            if let Some(tc) = &teacher {
                tc.demos.flush()?;
            }
            save(
                &dqn,
                &meta_of(spec, &dqn, env_steps, &hidden),
                &curves,
                &spec.dir,
            )?;
        }
        if env_steps.is_multiple_of(every) || env_steps == total {
            progress(&Progress {
                env_steps,
                total,
                updates: dqn.updates,
                episodes: episode,
                last_episode_reward: last_ep_reward,
                epsilon: eps,
                loss: last_loss,
                mean_q: last_q,
            });
        }
    }
    let mut pushed = Ok(());
    nstep.flush_all(&mut |x| {
        if pushed.is_ok() {
            pushed = replay.push(&x);
        }
    });
    pushed?;
    replay.flush()?;
    if let Some(tc) = &teacher {
        tc.demos.flush()?;
        tracing::info!(
            "{} seed {}: {} teacher decisions, {} kept",
            spec.algo,
            spec.seed,
            tc.decisions,
            tc.demos.len()
        );
    }
    save(
        &dqn,
        &meta_of(spec, &dqn, env_steps, &hidden),
        &curves,
        &spec.dir,
    )?;
    t.total_s = started.elapsed().as_secs_f64();
    Ok(TrainOutcome {
        net: dqn.policy(),
        curves,
        env_steps,
        updates: dqn.updates,
        timings: t,
        interrupted,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A teacher for the joint head is refused by name by the training loop before it
    /// writes anything (`Teacher::check`, ahead of the run directory); no teacher is no
    /// teacher.
    #[test]
    fn a_teacher_for_the_joint_head_is_refused_by_name() {
        let mut cfg = Config::defaults();
        cfg.dqn.head = hvacrl_config::QHead::Joint;
        cfg.dqn.decomposed = false;
        let library = crate::testing::embedded_library(&cfg);
        let dir = std::env::temp_dir().join(format!("hvacrl-teacher-{}", std::process::id()));
        let spec = TrainSpec {
            algo: "dqn".into(),
            seed: 0,
            total_timesteps: 10,
            dir: dir.clone(),
            checkpoint_every: 0,
            resume: false,
            monitor: Monitor::default(),
            stop: None,
        };
        let err = train_dqn(
            &cfg,
            &library,
            &hvacrl_mask::source::FullSource,
            Normalizer::identity(),
            &spec,
            &mut |_| {},
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_else(|| panic!("a teacher for the joint head trained"));
        assert!(
            err.contains("teacher") && err.contains("joint") && err.contains("\"none\""),
            "{err}"
        );
        assert!(!dir.exists(), "nothing may be written");
        cfg.dqn.teacher = "none".into();
        assert!(Teacher::check(&cfg).is_ok());
        assert!(Teacher::of(&cfg, &library, &spec, 120)
            .expect("no teacher")
            .is_none());
    }
}
