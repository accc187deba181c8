//! The one-process DQN training loop (masked DQN and plain DQN), with the memory-mapped
//! replay file, periodic checkpoints and `--resume`.
//!
//! Schedule (Stable-Baselines3's DQN, which the paper's code used): one environment; every
//! step's transition goes to the replay; ε decays linearly to `exploration_final_eps` over
//! `exploration_fraction` of the run; after `learning_starts` steps, every `train_freq`
//! steps run `gradient_steps` updates at `batch_size`; the target network is copied every
//! `target_update_interval` steps.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use hvacrl_config::Config;
use hvacrl_mask::source::MaskSource;
use hvacrl_schema::{Rng, Transition};
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use serde::{Deserialize, Serialize};

use crate::agents::QPolicy;
use crate::baselines::{Thermostat, ThermostatParams};
use crate::checkpoint::{Loaded, TensorSet};
use crate::dqn::{epsilon, learning_rate_at, Dqn, DqnParams, Normalizer, QNetwork, Teaching};
use crate::error::LearnError;
use crate::nstep::NStep;
use crate::replay::ReplayFile;
use crate::results::CurvePoint;

/// What to train and where its files go.
#[derive(Clone, Debug)]
pub struct TrainSpec {
    /// Name in tables ("masked-dqn" or "dqn").
    pub algo: String,
    pub seed: u64,
    /// Environment steps of the run (overrides `[dqn] total_timesteps`).
    pub total_timesteps: u64,
    /// Directory for the replay file and checkpoints.
    pub dir: PathBuf,
    /// Checkpoint every this many environment steps (0: only at the end).
    pub checkpoint_every: u64,
    /// Continue from `dir`'s checkpoint and replay.
    pub resume: bool,
    /// Periodic greedy evaluation and the reference controller of the curves.
    pub monitor: Monitor,
    /// Set (by a signal handler) to stop early: the loop finishes the current step and
    /// update, commits the replay, writes the checkpoint and returns with
    /// `interrupted` set; `--resume` continues from there.
    pub stop: Option<&'static AtomicBool>,
}

impl TrainSpec {
    /// Whether [`TrainSpec::stop`] asks the loop to stop.
    pub fn stop_requested(&self) -> bool {
        self.stop.is_some_and(|s| s.load(Ordering::Relaxed))
    }
}

/// What the one-process DQN loop measures while it trains, for curves that show learning
/// (SB3's `EvalCallback`): every training episode's reward relative to the reference
/// controller on the same start, and a periodic greedy evaluation on the held-out days.
#[derive(Clone, Debug, Default)]
pub struct Monitor {
    /// Evaluate the greedy policy every this many environment steps (0: never).
    pub eval_every: u64,
    /// Starts per held-out day of each evaluation (evaluation seeds `0..eval_seeds`, the
    /// final evaluation's first starts).
    pub eval_seeds: u32,
    /// The reference (the tuned rule): each training episode and each evaluation is also
    /// scored as the difference to this thermostat's reward on the same start.
    pub reference: Option<ThermostatParams>,
}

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

/// Progress, for bars and logs.
#[derive(Clone, Copy, Debug, Default)]
pub struct Progress {
    pub env_steps: u64,
    pub total: u64,
    pub updates: u64,
    pub episodes: u64,
    pub last_episode_reward: f64,
    pub epsilon: f64,
    pub loss: f64,
    /// Mean Q(s, a) of the last update's batch (scaled units).
    pub mean_q: f64,
}

/// Where the time went, seconds.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Timings {
    pub total_s: f64,
    pub env_s: f64,
    pub mask_s: f64,
    pub act_s: f64,
    pub update_s: f64,
    pub replay_s: f64,
    /// The reference's episodes and the periodic greedy evaluations.
    #[serde(default)]
    pub monitor_s: f64,
    /// The teacher's decisions (`[dqn] teacher`).
    #[serde(default)]
    pub teacher_s: f64,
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

/// Checkpoint metadata.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub algo: String,
    pub seed: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub adam_t: u64,
    pub total_timesteps: u64,
    pub hidden: Vec<usize>,
    /// The Q-network's head (checkpoints before it existed hold the joint head).
    #[serde(default)]
    pub head: hvacrl_config::QHead,
    pub schema_fingerprint: u64,
}

/// The checkpoint file of a run directory.
pub fn checkpoint_path(dir: &Path) -> PathBuf {
    dir.join("checkpoint.safetensors")
}

/// The replay file of a run directory.
pub fn replay_path(dir: &Path) -> PathBuf {
    dir.join("replay.bin")
}

/// The teacher's decisions of a run directory (`[dqn] teacher`; the replay format).
pub fn demos_path(dir: &Path) -> PathBuf {
    dir.join("demos.bin")
}

fn curves_path(dir: &Path) -> PathBuf {
    dir.join("train_curve.json")
}

/// Write the learner's state.
pub(crate) fn save(
    dqn: &Dqn,
    meta: &CheckpointMeta,
    curves: &[CurvePoint],
    dir: &Path,
) -> Result<(), LearnError> {
    let mut set = TensorSet::new();
    set.add_mlp("online", &dqn.online.mlp);
    set.add_norm("online", &dqn.online.norm);
    set.add_mlp("target", &dqn.target.mlp);
    if let Some(avg) = &dqn.average {
        // The trained policy (`[dqn] policy_average`): what `hvacrl eval` loads.
        set.add_mlp("policy", avg);
    }
    let (m, v) = dqn.opt.moments();
    set.add_grads("adam.m", &dqn.online.mlp, m);
    set.add_grads("adam.v", &dqn.online.mlp, v);
    write_curves(dir, curves)?;
    set.save(&checkpoint_path(dir), meta)?;
    Ok(())
}

/// What one DQN run of `cfg` writes to disk at most: its replay file (allocated in full
/// when created) and its checkpoint (the new one is written beside the old before the
/// rename, so two exist for a moment). PPO/A2C: [`crate::pg::PgParams::checkpoint_bytes`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DiskNeeds {
    /// The replay file's length.
    pub replay: u64,
    /// One checkpoint: online, target and averaged networks and Adam's two moments.
    pub checkpoint: u64,
    /// The teacher's decisions (`demos.bin`, allocated in full; 0 without a teacher).
    pub demos: u64,
}

impl DiskNeeds {
    /// For a DQN-family run of `cfg`.
    pub fn of(cfg: &Config) -> Result<DiskNeeds, LearnError> {
        let d = &cfg.dqn;
        let mut widths = vec![hvacrl_schema::layout::OBS_DIM];
        widths.extend(d.hidden.iter().map(|&h| h as usize));
        widths.push(crate::qhead::head_width(d.head));
        Ok(DiskNeeds {
            replay: crate::replay::file_bytes(d.buffer_size)?,
            // Online, target, averaged policy, Adam's m and v.
            checkpoint: mlp_checkpoint_bytes(&widths, 5),
            demos: if d.teacher == "none" {
                0
            } else {
                crate::replay::file_bytes(d.teacher_buffer)?
            },
        })
    }
}

/// A checkpoint of `copies` f32 tensor sets of an MLP with layer widths `widths` (input
/// first), with room for the metadata.
pub(crate) fn mlp_checkpoint_bytes(widths: &[usize], copies: u64) -> u64 {
    let params: u64 = widths.windows(2).map(|w| (w[0] * w[1] + w[1]) as u64).sum();
    copies * params * 4 + 64 * 1024
}

/// Check that the run has training days and create its directory.
pub(crate) fn prepare_run(library: &DayLibrary, spec: &TrainSpec) -> Result<(), LearnError> {
    if library.train().is_empty() {
        return Err(LearnError::Invalid(
            "no training days: every day is held out or excluded ([episodes] heldout_days / excluded_days)".into(),
        ));
    }
    std::fs::create_dir_all(&spec.dir)
        .map_err(|e| LearnError::Invalid(format!("creating {}: {e}", spec.dir.display())))?;
    Ok(())
}

/// Reset `env` to a training day drawn uniformly by `rng`
/// ([`hvacrl_sim::env::draw_training_day`]), with a start-temperature seed fixed by the
/// run's seed and the episode number.
pub(crate) fn start_episode(
    env: &mut Env,
    rng: &mut Rng,
    seed: u64,
    episode: u64,
) -> Result<hvacrl_schema::layout::ObsWindow, hvacrl_sim::SimError> {
    start_episode_at(env, rng, seed, episode).map(|(obs, _, _)| obs)
}

/// [`start_episode`], also returning the days (the day, the day of its occupancy:
/// `[episodes] mix_training_days`) and the start seed.
pub(crate) fn start_episode_at(
    env: &mut Env,
    rng: &mut Rng,
    seed: u64,
    episode: u64,
) -> Result<(hvacrl_schema::layout::ObsWindow, (usize, usize), u64), hvacrl_sim::SimError> {
    let (day, occupancy_day) = hvacrl_sim::env::draw_training_day(env, rng);
    let start = seed.wrapping_mul(1_000_003).wrapping_add(episode);
    Ok((
        env.reset_mixed(day, occupancy_day, start)?,
        (day, occupancy_day),
        start,
    ))
}

/// Write a run's training curve (`train_curve.json`) atomically.
pub(crate) fn write_curves(dir: &Path, curves: &[CurvePoint]) -> Result<(), LearnError> {
    let json = serde_json::to_vec(curves).map_err(|e| LearnError::Invalid(e.to_string()))?;
    let cp = curves_path(dir);
    let tmp = cp.with_extension("json.tmp");
    std::fs::write(&tmp, json)
        .and_then(|_| std::fs::rename(&tmp, &cp))
        .map_err(|e| LearnError::Invalid(format!("writing {}: {e}", cp.display())))
}

/// Refuse a checkpoint written with another wire schema.
pub(crate) fn check_checkpoint_fingerprint(path: &Path, theirs: u64) -> Result<(), LearnError> {
    hvacrl_schema::check_fingerprint(theirs)
        .map_err(|e| LearnError::Invalid(format!("checkpoint {}: {e}", path.display())))
}

/// Load a Q-network (online, with its normaliser) from a checkpoint file.
pub fn load_qnetwork(path: &Path) -> Result<(QNetwork, CheckpointMeta), LearnError> {
    let l = Loaded::open(path)?;
    let meta: CheckpointMeta = l.meta()?;
    check_checkpoint_fingerprint(path, meta.schema_fingerprint)?;
    // The averaged policy where the run kept one, else the online network.
    let prefix = if l.has("policy.0.weight") {
        "policy"
    } else {
        "online"
    };
    let net = QNetwork::from_parts(l.mlp(prefix)?, l.norm("online")?)
        .map_err(|e| LearnError::Invalid(format!("checkpoint {}: {e}", path.display())))?;
    Ok((net, meta))
}

/// A learner's starting state: fresh, or resumed from the run directory's checkpoint.
pub(crate) struct Resumed {
    pub dqn: Dqn,
    pub env_steps: u64,
    pub curves: Vec<CurvePoint>,
    pub rng: Rng,
    pub hidden: Vec<usize>,
}

/// A fresh DQN learner for `spec`, or (with `spec.resume` and a checkpoint in its
/// directory) the one the checkpoint holds.
pub(crate) fn new_or_resumed(
    cfg: &Config,
    norm: Normalizer,
    spec: &TrainSpec,
) -> Result<Resumed, LearnError> {
    let d = &cfg.dqn;
    let hidden: Vec<usize> = d.hidden.iter().map(|&h| h as usize).collect();
    let params = DqnParams {
        gamma: d.gamma,
        learning_rate: d.learning_rate,
        max_grad_norm: d.max_grad_norm,
        reward_scale: d.reward_scale,
        double: d.double,
        decomposed: d.decomposed,
        policy_average: d.policy_average,
    };
    let mut rng = Rng::derive(spec.seed, 0x7472_6169);
    let mut dqn = Dqn::new(
        QNetwork::new(&hidden, d.head, norm, &mut rng),
        params.clone(),
    );
    let mut env_steps = 0u64;
    let mut curves = Vec::new();
    let ckpt = checkpoint_path(&spec.dir);
    if spec.resume && ckpt.exists() {
        let l = Loaded::open(&ckpt)?;
        let meta: CheckpointMeta = l.meta()?;
        if meta.algo != spec.algo || meta.hidden != hidden || meta.head != d.head {
            return Err(LearnError::Invalid(format!(
                "cannot resume {}: it holds {} with hidden layers {:?} and the {} head, this run is {} with {:?} and the {} head",
                ckpt.display(),
                meta.algo,
                meta.hidden,
                meta.head.name(),
                spec.algo,
                hidden,
                d.head.name()
            )));
        }
        dqn.online = QNetwork::from_parts(l.mlp("online")?, l.norm("online")?)
            .map_err(|e| LearnError::Invalid(format!("checkpoint {}: {e}", ckpt.display())))?;
        dqn.target.mlp = l.mlp("target")?;
        if l.has("policy.0.weight") {
            dqn.average = Some(l.mlp("policy")?);
        }
        dqn.target.norm = dqn.online.norm.clone();
        let (m, v) = dqn.opt.moments_mut();
        l.grads_into("adam.m", m)?;
        l.grads_into("adam.v", v)?;
        dqn.opt.t = meta.adam_t;
        dqn.updates = meta.updates;
        env_steps = meta.env_steps;
        let cp = curves_path(&spec.dir);
        if let Ok(bytes) = std::fs::read(&cp) {
            curves = serde_json::from_slice(&bytes).map_err(|e| {
                LearnError::Invalid(format!(
                    "cannot resume: the training curve {} does not parse ({e}); move it away to resume without the earlier curve",
                    cp.display()
                ))
            })?;
        }
        // A resumed run draws a fresh stream (the generator's state is not saved).
        rng = Rng::derive(spec.seed ^ env_steps, 0x7265_7375);
        tracing::info!(
            "resuming {} from {} at step {env_steps} ({} updates)",
            spec.algo,
            ckpt.display(),
            meta.updates
        );
    }
    Ok(Resumed {
        dqn,
        env_steps,
        curves,
        rng,
        hidden,
    })
}

/// The run directory's replay file: kept with `spec.resume`, replaced otherwise.
pub(crate) fn open_replay(cfg: &Config, spec: &TrainSpec) -> Result<ReplayFile, LearnError> {
    open_ring(spec, &replay_path(&spec.dir), cfg.dqn.buffer_size)
}

/// A replay-format file of the run directory with `capacity` records: kept with
/// `spec.resume`, replaced otherwise.
fn open_ring(
    spec: &TrainSpec,
    replay_path: &Path,
    capacity: u64,
) -> Result<ReplayFile, LearnError> {
    if !spec.resume && replay_path.exists() {
        std::fs::remove_file(replay_path)
            .map_err(|e| LearnError::Invalid(format!("removing {}: {e}", replay_path.display())))?;
    }
    let (replay, report) = ReplayFile::create_or_open(replay_path, capacity)?;
    if let Some(r) = report {
        tracing::info!(
            "replay {}: {} transitions kept, {} discarded",
            replay_path.display(),
            r.kept,
            r.discarded
        );
    }
    Ok(replay)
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

pub(crate) fn meta_of(
    spec: &TrainSpec,
    dqn: &Dqn,
    env_steps: u64,
    hidden: &[usize],
) -> CheckpointMeta {
    CheckpointMeta {
        algo: spec.algo.clone(),
        seed: spec.seed,
        env_steps,
        updates: dqn.updates,
        adam_t: dqn.opt.t,
        total_timesteps: spec.total_timesteps,
        hidden: hidden.to_vec(),
        head: dqn.online.head(),
        schema_fingerprint: hvacrl_schema::schema_fingerprint(),
    }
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
