//! The experiment: which algorithms exist ([`Algo`]), the split of the record into training
//! and held-out days that every learner, mask and baseline shares ([`Setup`]), training
//! every algorithm and seed (in the one-environment loop, through the pipeline, or as one
//! child process per seed), evaluating them beside every baseline on the held-out days,
//! and the run directories the results go to.
//!
//! **The split is a correctness rule**: the kNN index, the normaliser and the tuned rule see
//! the training days only ([`setup_with`]); the held-out days' operator actions never reach
//! the masks the controllers are evaluated with.
//!
//! `hvacrl train`, `hvacrl eval` and `hvacrl report` are thin over [`train`], [`eval`] and
//! [`report`]; what they print is the binary's.

mod evaluate;
mod pipelined;
pub mod sources;
mod split;

pub use pipelined::{LearnerTotals, SeedRow, SeedsSideBySide};
pub use split::{algo_dir, run_dir, setup_with, Setup};

use evaluate::{evaluate_all, tune_rule};
use pipelined::{seeds_side_by_side, train_in_pipeline};
use split::{fold_days, setup};

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use hvacrl_config::{Config, MaskSourceName};
use hvacrl_learner::agents::QPolicy;
use hvacrl_learner::dqn::QNetwork;
use hvacrl_learner::pg::{load_pg_policy, train_pg, PgParams, PgPolicy, PgPolicyNet};
use hvacrl_learner::results::ReportInputs;
use hvacrl_learner::session::{
    checkpoint_path, demos_path, load_qnetwork, replay_path, Monitor, Progress, TrainSpec,
};
use hvacrl_mask::source::{FullSource, MaskSource};
use hvacrl_report::{write_report, ReportSummary};
use hvacrl_sim::control::Controller;

use crate::context::Context;
use crate::interrupt::{Interrupted, Next};
use crate::launch::{LayoutRequest, TunnelRequest};
use crate::observe::Observer;
use crate::runlock::{self, RunLock};

/// Training schedules.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Preset {
    /// 100,000 control steps per algorithm (≈ 830 simulated days, 50,000 updates): the
    /// whole job takes about three minutes on 2 cores with the factored head and the
    /// teacher (the paper's joint head about 13 minutes).
    Quick,
    /// The paper code's schedule: `[dqn] total_timesteps` (5e5 steps, ≈ 250,000 updates;
    /// about seven minutes a learner on 2 cores, taught, with the factored head).
    Paper,
}

/// The learned algorithms `hvacrl train` knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Algo {
    /// DQN acting and bootstrapping inside the kNN feasible sets (Algorithm 1).
    MaskedDqn,
    /// DQN over all 16,384 actions.
    Dqn,
    /// PPO (Stable-Baselines3 defaults) over all actions.
    Ppo,
    /// PPO sampling inside the kNN masks.
    MaskedPpo,
    /// A2C (Stable-Baselines3 defaults) over all actions.
    A2c,
    /// A2C sampling inside the kNN masks.
    MaskedA2c,
    /// PPO with the paper code's tuned configuration (8 environments × 32 steps, batch
    /// 256, 20 epochs, γ 0.98, GAE λ 0.8, lr 1e-3 decaying linearly).
    PpoTuned,
    /// The same inside the kNN masks.
    MaskedPpoTuned,
    /// A2C with SB3's defaults over 8 environments (the paper code's vanilla A2C).
    A2cTuned,
    /// The same inside the kNN masks.
    MaskedA2cTuned,
}

impl Algo {
    /// Every algorithm, in the command line's order.
    pub const ALL: [Algo; 10] = [
        Algo::MaskedDqn,
        Algo::Dqn,
        Algo::Ppo,
        Algo::MaskedPpo,
        Algo::A2c,
        Algo::MaskedA2c,
        Algo::PpoTuned,
        Algo::MaskedPpoTuned,
        Algo::A2cTuned,
        Algo::MaskedA2cTuned,
    ];

    /// The algorithm named `name` (as [`Algo::name`] spells it, in any case).
    pub fn from_name(name: &str) -> Option<Algo> {
        Algo::ALL
            .into_iter()
            .find(|a| a.name().eq_ignore_ascii_case(name))
    }

    /// Its name in run directories, checkpoints, tables and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Algo::MaskedDqn => "masked-dqn",
            Algo::Dqn => "dqn",
            Algo::Ppo => "ppo",
            Algo::MaskedPpo => "masked-ppo",
            Algo::A2c => "a2c",
            Algo::MaskedA2c => "masked-a2c",
            Algo::PpoTuned => "ppo-tuned",
            Algo::MaskedPpoTuned => "masked-ppo-tuned",
            Algo::A2cTuned => "a2c-tuned",
            Algo::MaskedA2cTuned => "masked-a2c-tuned",
        }
    }
    /// Whether it trains and acts inside the masks.
    pub fn masked(self) -> bool {
        matches!(
            self,
            Algo::MaskedDqn
                | Algo::MaskedPpo
                | Algo::MaskedA2c
                | Algo::MaskedPpoTuned
                | Algo::MaskedA2cTuned
        )
    }
    /// The policy-gradient parameters, for PPO and A2C.
    pub fn pg(self) -> Option<PgParams> {
        match self {
            Algo::Ppo | Algo::MaskedPpo => Some(PgParams::ppo()),
            Algo::A2c | Algo::MaskedA2c => Some(PgParams::a2c()),
            Algo::PpoTuned | Algo::MaskedPpoTuned => Some(PgParams::ppo_tuned()),
            Algo::A2cTuned | Algo::MaskedA2cTuned => Some(PgParams::a2c_tuned()),
            Algo::MaskedDqn | Algo::Dqn => None,
        }
    }
}

/// A trained policy, ready for evaluation.
#[derive(Clone)]
pub(crate) enum Learned {
    Q(Arc<QNetwork>),
    Pg(Arc<PgPolicyNet>),
}

impl Learned {
    pub(crate) fn controller(
        &self,
        name: &'static str,
        masked: bool,
        reward_scale: f64,
    ) -> Box<dyn Controller> {
        match self {
            Learned::Q(net) => {
                Box::new(QPolicy::new(name, net.clone(), masked).with_reward_scale(reward_scale))
            }
            Learned::Pg(net) => Box::new(PgPolicy::new(name, net.clone())),
        }
    }
}

fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let bad = || format!("--seeds {s:?}: expected a number like 3 or a range like 0..5");
    if let Some((a, b)) = s.split_once("..") {
        let a: u64 = a.trim().parse().with_context(bad)?;
        let b: u64 = b.trim().parse().with_context(bad)?;
        if b <= a {
            bail!("--seeds {s:?}: the range is empty (end is exclusive)");
        }
        Ok((a..b).collect())
    } else {
        Ok(vec![s.trim().parse().with_context(bad)?])
    }
}

/// The locks of everything `a` trains, taken before anything is written, started or
/// replaced: every (directory, algorithm, seed) and, in the pipeline, every run id (its
/// iceoryx2 services are machine-wide). A second run of the same name is refused here
/// with the first one's pid and command.
fn lock_training(a: &TrainPlan, seeds: &[u64], dirs: &[PathBuf]) -> Result<Vec<RunLock>> {
    let mut locks = Vec::new();
    for d in dirs {
        for algo in &a.algos {
            for &seed in seeds {
                locks.push(runlock::algo_seed(d, algo.name(), seed)?);
            }
        }
    }
    if a.pipeline.wanted() {
        for algo in &a.algos {
            for &seed in seeds {
                let id = crate::launch::run_id(&a.run, algo.name(), seed);
                locks.push(runlock::named("pipeline", &id)?);
            }
        }
    }
    Ok(locks)
}

/// What `--resume` continues: the checkpoint's steps and updates and the replay's
/// transitions, or that there is nothing to continue.
fn resume_note(algo: Algo, seed: u64, dir: &Path, total: u64) -> String {
    let ckpt = checkpoint_path(dir);
    let who = format!("{} seed {seed}", algo.name());
    if !ckpt.exists() {
        return format!(
            "--resume: {who} has no checkpoint in {}; it starts from step 0",
            dir.display()
        );
    }
    let meta =
        hvacrl_learner::checkpoint::Loaded::open(&ckpt).and_then(|l| l.meta::<serde_json::Value>());
    let field = |m: &serde_json::Value, k: &str| m.get(k).and_then(|v| v.as_u64());
    let (steps, updates) = match &meta {
        Ok(m) => (field(m, "env_steps"), field(m, "updates")),
        Err(_) => (None, None),
    };
    let replay = replay_path(dir);
    let replay_note = match hvacrl_learner::replay::check(&replay) {
        Ok(r) => format!("replay {} of {} transitions", r.kept, r.capacity),
        Err(_) if !replay.exists() => "no replay file (it starts empty)".to_string(),
        Err(e) => format!("replay unreadable ({e})"),
    };
    match (steps, updates) {
        (Some(st), Some(up)) => format!(
            "resuming {who} from {}: step {st} of {total}, {up} updates, {replay_note}",
            ckpt.display()
        ),
        _ => format!(
            "resuming {who} from {} (its metadata has no step count), {replay_note}",
            ckpt.display()
        ),
    }
}

/// Refuse a run the disk cannot hold (replay files allocated in full, checkpoints, logs),
/// before anything is written.
fn check_disk(
    cfg: &Config,
    a: &TrainPlan,
    seeds: &[u64],
    dirs: &[PathBuf],
    top: &Path,
) -> Result<()> {
    let needs = hvacrl_learner::session::DiskNeeds::of(cfg)?;
    let mut plan = crate::disk::Plan::default();
    for d in dirs {
        for algo in &a.algos {
            for &seed in seeds {
                let adir = algo_dir(d, algo.name(), seed);
                // A replay-format file is allocated in full when created; one that
                // `--resume` keeps needs nothing, one the run replaces is freed first.
                let mut ring = |what: &str, path: PathBuf, bytes: u64| {
                    if !(a.resume && path.exists()) {
                        plan.need(format!("{what} {} seed {seed}", algo.name()), bytes);
                        plan.frees(crate::disk::allocated_bytes(&path));
                    }
                };
                if algo.pg().is_none() {
                    ring("replay", replay_path(&adir), needs.replay);
                    // The pipeline does not teach.
                    if needs.demos > 0 && !a.pipeline.wanted() {
                        ring("teacher's decisions", demos_path(&adir), needs.demos);
                    }
                }
                // The new checkpoint is written beside the old one, then renamed over it.
                let one = algo.pg().map_or(needs.checkpoint, |p| p.checkpoint_bytes());
                let copies = if checkpoint_path(&adir).exists() {
                    1
                } else {
                    2
                };
                plan.need(
                    format!("checkpoints {} seed {seed}", algo.name()),
                    copies * one,
                );
            }
        }
    }
    // Curves, logs, results, tables and figures: a few MB per run at most.
    plan.need("logs and results", 16 << 20);
    plan.check(top)
}

/// What `hvacrl train` is asked to do.
#[derive(Clone, Debug)]
pub struct TrainPlan {
    /// Schedule (unless `steps` says otherwise).
    pub preset: Preset,
    /// Environment steps per algorithm and seed.
    pub steps: Option<u64>,
    /// Algorithms to train.
    pub algos: Vec<Algo>,
    /// Training seeds: one number or a range `A..B` (end exclusive).
    pub seeds: String,
    /// Evaluation seeds per held-out day.
    pub eval_seeds: u32,
    /// Run name: files go to `<output_dir>/<run>/`.
    pub run: String,
    /// Continue each algorithm from its checkpoint and replay file.
    pub resume: bool,
    /// Checkpoint every this many environment steps.
    pub checkpoint_every: u64,
    /// Leave-days-out folds (1: the configured split).
    pub folds: u32,
    /// No progress output beyond results and notes (also passed to per-seed children).
    pub quiet: bool,
    /// Train only: no evaluation, no report.
    pub no_eval: bool,
    /// The pipeline, when asked for.
    pub pipeline: LayoutRequest,
    /// Where a tunnel for remote workers meets them.
    pub tunnel: TunnelRequest,
}

/// A finished evaluation: what was saved and written, for the caller to show.
pub struct Finished {
    /// The run directory.
    pub dir: PathBuf,
    /// Everything the report was made from (saved under `dir/results`).
    pub inputs: ReportInputs,
    /// The report's summary (`dir/report`).
    pub summary: ReportSummary,
    /// Since the command started.
    pub elapsed: std::time::Duration,
}

/// Train every algorithm and seed of `a`, then evaluate them beside the baselines on the
/// held-out days and write the report (`None`: `--no-eval`, nothing evaluated).
pub fn train(ctx: &Context, a: &TrainPlan, obs: &dyn Observer) -> Result<Option<Finished>> {
    let started = Instant::now();
    let seeds = parse_seeds(&a.seeds)?;
    check_tunnel(ctx, a, &seeds, obs)?;
    if a.folds > 1 {
        if a.pipeline.wanted() {
            bail!("--folds trains in the one-environment loop: the pipeline's worker processes read the configured split, not the fold's (drop --workers/--one-process/--processes)");
        }
        let cfg = ctx.config()?;
        let dir = run_dir(&cfg, &a.run)?;
        let fold_dirs: Vec<PathBuf> = (0..a.folds)
            .map(|f| dir.join(format!("fold-{f}")))
            .collect();
        let _locks = lock_training(a, &seeds, &fold_dirs)?;
        check_disk(&cfg, a, &seeds, &fold_dirs, &dir)?;
        let record = ctx.record(&cfg)?;
        let folds = fold_days(&cfg, &record, a.folds)?;
        let mut all = ReportInputs::default();
        all.notes.push(format!(
            "{}-fold leave-days-out cross-validation: {}; each fold's kNN index, normaliser and tuned rule see its training days only; a (fold, seed) pair is one unit of the mean ± std",
            folds.len(),
            folds
                .iter()
                .enumerate()
                .map(|(f, d)| format!("fold {f} holds out {}", d.join(", ")))
                .collect::<Vec<_>>()
                .join("; ")
        ));
        for (f, days) in folds.iter().enumerate() {
            let mut cfg_f = cfg.clone();
            cfg_f.episodes.heldout_days = days.clone();
            obs.say(&format!(
                "fold {}/{}: holding out {}",
                f + 1,
                folds.len(),
                days.join(", ")
            ));
            let s = setup_with(cfg_f, &record)?;
            let fold_dir = dir.join(format!("fold-{f}"));
            if let Some(mut inputs) = train_split(ctx, &s, a, &seeds, &fold_dir, started, obs)? {
                for e in &mut inputs.episodes {
                    e.fold = f as u32;
                }
                for p in &mut inputs.front {
                    p.fold = f as u32;
                }
                for c in &mut inputs.curves {
                    c.fold = f as u32;
                }
                for sh in &mut inputs.shares {
                    sh.source = format!("fold {f}: {}", sh.source);
                }
                for n in &mut inputs.notes {
                    *n = format!("fold {f}: {n}");
                }
                all.merge(inputs);
            }
        }
        if a.no_eval {
            return Ok(None);
        }
        return finish(&dir, all, started).map(Some);
    }
    let cfg = ctx.config()?;
    let dir = run_dir(&cfg, &a.run)?;
    let _locks = lock_training(a, &seeds, std::slice::from_ref(&dir))?;
    check_disk(&cfg, a, &seeds, std::slice::from_ref(&dir), &dir)?;
    let record = ctx.record(&cfg)?;
    let s = setup_with(cfg, &record)?;
    match train_split(ctx, &s, a, &seeds, &dir, started, obs)? {
        Some(inputs) => finish(&dir, inputs, started).map(Some),
        None => Ok(None),
    }
}

/// The report's notes on a run's setup: the task, the mask source and schedule, the DQN
/// learners and their teacher.
/// Refuse a tunnel that would be wrong before anything is trained: one without remote
/// workers, one for several algorithms or seeds, one that would listen on or connect to
/// plaintext off the loopback without `--insecure` (which is warned about), one whose TLS
/// files are not there.
fn check_tunnel(ctx: &Context, a: &TrainPlan, seeds: &[u64], obs: &dyn Observer) -> Result<()> {
    let t = &a.tunnel;
    if a.pipeline.remote_workers.is_none() {
        if !t.is_empty() {
            bail!("--listen / --connect / --zenoh-config / --tls / --insecure set up a tunnel for --remote-workers K; without remote workers nothing would use it");
        }
        return Ok(());
    }
    if seeds.len() > 1 || a.algos.len() > 1 {
        bail!(
            "--remote-workers trains one algorithm and one seed per run (each needs its own tunnel and port); got algorithms {:?} and seeds {seeds:?}",
            a.algos.iter().map(|al| al.name()).collect::<Vec<_>>()
        );
    }
    let cfg = ctx.config()?;
    let plan = hvacrl_tunnel::plan(&t.spec(&cfg))?;
    if !plan.exposed.is_empty() {
        obs.say(&hvacrl_tunnel::tls::insecure_warning(&plan.exposed));
    }
    Ok(())
}

fn run_notes(s: &Setup, a: &TrainPlan, seeds: &[u64], steps: u64) -> Vec<String> {
    let mut notes = Vec::new();
    let source_note = match s.mask_name {
        MaskSourceName::Knn => {
            let l = &s.cfg.labels;
            format!(
                "kNN over the record's training days (k = {}, {}, distance weights zone temperatures {} / occupancy {} / outdoor {} / previous levels {} / time {}{}{})",
                l.k,
                if l.tau == 0.0 {
                    "every level seen among the neighbours".to_string()
                } else {
                    format!("levels seen in >= {} of the neighbours", l.tau)
                },
                l.weight_zone_temp,
                l.weight_occupancy,
                l.weight_outdoor_temp,
                l.weight_prev_levels,
                l.weight_time,
                if l.stay_put { ", previous level always allowed" } else { "" },
                match (l.dilate_up, l.dilate_down) {
                    (0, 0) => String::new(),
                    (u, d) => format!(", each set widened by {u} level(s) up and {d} down"),
                }
            )
        }
        MaskSourceName::Llm => "the embedded language model (LoRA mask adapter, kNN-labelled training days)"
            .to_string(),
        MaskSourceName::CacheLlm => "the embedded language model behind the mask cache (LoRA mask adapter, kNN-labelled training days)"
            .to_string(),
        other => other.name().to_string(),
    };
    let c = &s.cfg;
    notes.push(format!(
        "task {:?}: reward = -PPD - {} x {} power (kW); the day's last step {}; start-temperature noise {} °C (evaluation starts fixed per day and evaluation seed)",
        c.task.preset,
        c.reward.lambda_p,
        c.reward.energy.describe(),
        if c.episodes.terminal_at_end { "is terminal" } else { "bootstraps (time limit)" },
        c.episodes.initial_temp_noise_c
    ));
    notes.push(format!(
        "mask source: {source_note}; schedule: {steps} control steps per algorithm and seed, seeds {:?}; evaluation on held-out days {} with {} seeds each",
        seeds,
        s.cfg.episodes.heldout_days.join(", "),
        a.eval_seeds
    ));
    let d = &s.cfg.dqn;
    notes.push(format!(
        "DQN learners: {} head{}, {} target, {}-step returns, gamma {}, Adam {} decaying to {} x, rewards x {}, hidden {:?}, policy {}; training days {}",
        d.head.name(),
        if d.decomposed { " with decomposed per-zone targets" } else { "" },
        if d.double { "Double DQN" } else { "max" },
        d.n_step,
        d.gamma,
        d.learning_rate,
        d.lr_final_fraction,
        d.reward_scale,
        d.hidden,
        if d.policy_average > 0.0 {
            format!("the running average of the online weights (rate {})", d.policy_average)
        } else {
            "the last online network".to_string()
        },
        if s.cfg.episodes.mix_training_days {
            "mixed (weather of one, occupancy of another)"
        } else {
            "as recorded"
        }
    ));
    if d.teacher != hvacrl_config::Teacher::None {
        notes.push(format!(
            "DQN learners are taught by {} (inside each learner's masks) while training, in the simulator workers: it acts the training episodes that start in the first {} episodes' worth of transitions and labels every {}th state the learner visits, the label travelling with the transition; every update adds {} x the large-margin loss (margin {}) on {} of its decisions (DQfD); evaluation acts on the learner's observation alone",
            d.teacher,
            d.teacher_episodes,
            d.teacher_every,
            d.teacher_weight,
            d.teacher_margin,
            d.batch_size
        ));
    }
    notes
}

/// Train every algorithm and seed on `s`'s split into `dir`, then evaluate them with the
/// baselines on its held-out days (`None` with `--no-eval`).
fn train_split(
    ctx: &Context,
    s: &Setup,
    a: &TrainPlan,
    seeds: &[u64],
    dir: &Path,
    started: Instant,
    obs: &dyn Observer,
) -> Result<Option<ReportInputs>> {
    let dir = dir.to_path_buf();
    let replaced = a.algos.iter().any(|al| {
        seeds
            .iter()
            .any(|&sd| algo_dir(&dir, al.name(), sd).exists())
    });
    if replaced && !a.resume {
        obs.say(&format!(
            "note: {} exists; its checkpoints and replay files for these algorithms are replaced (--resume continues them)",
            dir.display()
        ));
    }
    let steps = a.steps.unwrap_or(match a.preset {
        Preset::Quick => 100_000,
        Preset::Paper => s.cfg.dqn.total_timesteps,
    });
    let mut inputs = ReportInputs {
        notes: run_notes(s, a, seeds, steps),
        ..ReportInputs::default()
    };
    let full = FullSource;
    let mut nets: Vec<(Algo, u64, Learned)> = Vec::new();
    // Ctrl-C / SIGTERM from here to the end of training: a checkpoint, then a clean exit.
    let interrupt = crate::interrupt::catch();
    // The tuned rule first: the one-process DQN runs score every training episode and a
    // periodic greedy evaluation against it on the same starts.
    let tuned = tune_rule(s, obs)?;
    let monitor = Monitor {
        eval_every: (steps / 20).max(1),
        eval_seeds: 1,
        reference: Some(tuned.best().params),
    };
    for &algo in &a.algos {
        if a.pipeline.wanted() && seeds.len() > 1 && algo.pg().is_none() {
            // Seeds side by side, one `hvacrl train` child each.
            for (seed, learned, curves) in
                seeds_side_by_side(ctx, s, a, algo, seeds, steps, &dir, obs)?
            {
                inputs.curves.extend(curves);
                nets.push((algo, seed, learned));
            }
            continue;
        }
        for &seed in seeds {
            let source: &dyn MaskSource = if algo.masked() {
                s.masks.as_ref()
            } else {
                &full
            };
            let spec = TrainSpec {
                algo: algo.name().to_string(),
                seed,
                total_timesteps: steps,
                dir: algo_dir(&dir, algo.name(), seed),
                checkpoint_every: a.checkpoint_every,
                resume: a.resume,
                stop: Some(interrupt),
                monitor: monitor.clone(),
            };
            if a.resume {
                obs.say(&resume_note(algo, seed, &spec.dir, steps));
            }
            let bar = obs.progress(&format!("{} seed {seed}", algo.name()), steps);
            let mut next_line = 0u64;
            let mut on_progress = |p: &Progress| {
                // For a display without a live bar (logs, CI): a line every tenth of the run.
                if p.env_steps >= next_line && algo.pg().is_some() {
                    bar.status(&format!(
                        "{} seed {seed}: step {}/{}  updates {}  last day reward {:.0}",
                        algo.name(),
                        p.env_steps,
                        p.counters.total,
                        p.counters.updates,
                        p.counters.last_episode_reward
                    ));
                    next_line = p.env_steps + (p.counters.total / 10).max(1);
                } else if p.env_steps >= next_line {
                    bar.status(&format!(
                        "{} seed {seed}: step {}/{}  eps {:.2}  updates {}  last day reward {:.0}  mean Q {:.1}",
                        algo.name(),
                        p.env_steps,
                        p.counters.total,
                        p.counters.epsilon,
                        p.counters.updates,
                        p.counters.last_episode_reward,
                        p.counters.mean_q
                    ));
                    next_line = p.env_steps + (p.counters.total / 10).max(1);
                }
                bar.set(p.env_steps);
                bar.message(format!(
                    "eps {:.2}  updates {}  last day reward {:.0}  loss {:.3}",
                    p.counters.epsilon,
                    p.counters.updates,
                    p.counters.last_episode_reward,
                    p.counters.loss
                ));
            };
            let what = || format!("training {} (seed {seed})", algo.name());
            let stopped = |env_steps: u64, next: Next| -> anyhow::Error {
                Interrupted {
                    what: format!("{} seed {seed}", algo.name()),
                    env_steps: Some(env_steps),
                    total: steps,
                    next,
                }
                .into()
            };
            let Some(params) = algo.pg() else {
                // The DQN family trains through the pipeline, one process or several.
                bar.finish();
                let (learned, curves) = train_in_pipeline(
                    ctx,
                    s,
                    a,
                    algo,
                    seed,
                    steps,
                    &dir,
                    Some(monitor.clone()),
                    obs,
                )
                .with_context(what)?;
                inputs.curves.extend(curves);
                nets.push((algo, seed, learned));
                continue;
            };
            let (learned, curves, env_steps, updates, t) = {
                {
                    let out = train_pg(
                        &s.cfg,
                        &s.library,
                        source,
                        s.norm.clone(),
                        &params,
                        &spec,
                        &mut on_progress,
                    )
                    .with_context(what)?;
                    if out.interrupted {
                        bar.finish();
                        return Err(stopped(out.env_steps, Next::StartsOver));
                    }
                    (
                        Learned::Pg(Arc::new(out.policy)),
                        out.curves,
                        out.env_steps,
                        out.updates,
                        out.timings,
                    )
                }
            };
            bar.finish();
            obs.say(&format!(
                "{} seed {seed}: {env_steps} steps, {updates} updates in {:.0} s (updates {:.0} s, acting {:.0} s, masks {:.1} s, simulator {:.1} s, monitor {:.0} s)",
                algo.name(),
                t.total_s,
                t.update_s,
                t.act_s,
                t.mask_s,
                t.env_s,
                t.monitor_s
            ));
            inputs.curves.extend(curves);
            nets.push((algo, seed, learned));
        }
    }
    // Training is over: a signal from here on ends the process at once (every checkpoint
    // is written); one that came in between still stops before the evaluation.
    crate::interrupt::release();
    if crate::interrupt::requested() {
        return Err(Interrupted {
            what: "training finished; stopped before the evaluation".into(),
            env_steps: Some(steps),
            total: steps,
            next: Next::Evaluate(a.run.clone()),
        }
        .into());
    }
    if a.no_eval {
        obs.say(&format!(
            "trained {} network(s) in {:.0} s; evaluate them with: hvacrl eval --run {}",
            nets.len(),
            started.elapsed().as_secs_f64(),
            a.run
        ));
        return Ok(None);
    }
    let eval = evaluate_all(s, &nets, a.eval_seeds, Some(tuned), obs)?;
    inputs.merge(eval);
    if let Some(c) = &s.mask_cache {
        let r = c.report();
        obs.say(&format!(
            "mask cache: {} entries, {} hits, {} misses ({:.1} % hits), hit p50 {:.2} µs",
            r.entries,
            r.hits,
            r.misses,
            100.0 * r.hit_rate,
            r.hit_latency.summary.p50_us
        ));
    }
    Ok(Some(inputs))
}

/// Save `inputs` under `dir/results` and write the report under `dir/report`.
fn finish(dir: &Path, inputs: ReportInputs, started: Instant) -> Result<Finished> {
    inputs.save(&dir.join("results"))?;
    let summary = write_report(&inputs, &dir.join("report"))?;
    Ok(Finished {
        dir: dir.to_path_buf(),
        inputs,
        summary,
        elapsed: started.elapsed(),
    })
}

/// `hvacrl eval`: re-evaluate a run's checkpoints and the baselines.
pub fn eval(ctx: &Context, run: &str, eval_seeds: u32, obs: &dyn Observer) -> Result<Finished> {
    let started = Instant::now();
    let s = setup(ctx)?;
    let dir = run_dir(&s.cfg, run)?;
    // A run still training is refused (its checkpoints are the ones being written).
    let mut _locks = Vec::new();
    let mut nets = Vec::new();
    let entries = std::fs::read_dir(&dir).with_context(|| {
        format!(
            "reading run directory {} (train first: hvacrl train --run {})",
            dir.display(),
            run
        )
    })?;
    for e in entries {
        let e = e?;
        let ckpt = checkpoint_path(&e.path());
        if !ckpt.exists() {
            continue;
        }
        let algo_name = hvacrl_learner::checkpoint::Loaded::open(&ckpt)?
            .meta::<serde_json::Value>()?
            .get("algo")
            .and_then(|a| a.as_str())
            .unwrap_or_default()
            .to_string();
        let Some(algo) = Algo::from_name(&algo_name) else {
            obs.say(&format!(
                "skipping {}: unknown algorithm {algo_name:?}",
                ckpt.display()
            ));
            continue;
        };
        let (seed, learned) = if algo.pg().is_some() {
            let (net, meta) = load_pg_policy(&ckpt)?;
            (meta.seed, Learned::Pg(Arc::new(net)))
        } else {
            let (net, meta) = load_qnetwork(&ckpt)?;
            (meta.seed, Learned::Q(Arc::new(net)))
        };
        _locks.push(runlock::algo_seed(&dir, algo.name(), seed)?);
        nets.push((algo, seed, learned));
    }
    if nets.is_empty() {
        bail!(
            "no checkpoints under {} (expected <algo>-s<seed>/checkpoint.safetensors)",
            dir.display()
        );
    }
    let mut inputs = ReportInputs::load(&dir.join("results")).unwrap_or_default();
    inputs.episodes.clear();
    inputs.traces.clear();
    inputs.shares.clear();
    inputs.front.clear();
    inputs.merge(evaluate_all(&s, &nets, eval_seeds, None, obs)?);
    finish(&dir, inputs, started)
}

/// `hvacrl report`: rebuild the tables and figures from a run's saved results, first
/// combining the results of the runs `from` into the run's when any are named.
pub fn report(
    ctx: &Context,
    run: &str,
    from: &[String],
) -> Result<(PathBuf, ReportInputs, ReportSummary)> {
    let cfg = ctx.config()?;
    let dir = run_dir(&cfg, run)?;
    let results = dir.join("results");
    if !from.is_empty() {
        // The combination replaces --run's results: a run with results of its own that
        // --from does not name would lose them.
        if results
            .join(hvacrl_learner::results::files::EPISODES)
            .exists()
            && !from.iter().any(|f| f == run)
        {
            bail!(
                "--run {run} has results of its own ({}) and --from does not name it: they would be replaced by the combination. Name it first to keep them (--from {run},{}) or write the combination to a new run name",
                results.display(),
                from.join(",")
            );
        }
        let combined = combine_runs(&cfg, from)?;
        combined.save(&results)?;
    }
    if !results.exists() {
        bail!(
            "no results in {} (run hvacrl train --run {} first)",
            results.display(),
            run
        );
    }
    let inputs = ReportInputs::load(&results)?;
    let summary = write_report(&inputs, &dir.join("report"))?;
    Ok((dir, inputs, summary))
}

/// The results of several runs as one: each algorithm's rows (episodes, traces, curves)
/// from the first run listed that has it, so shared baselines are not counted twice.
fn combine_runs(cfg: &Config, runs: &[String]) -> Result<ReportInputs> {
    let mut out = ReportInputs::default();
    let mut taken: Vec<String> = Vec::new();
    for run in runs {
        let results = run_dir(cfg, run)?.join("results");
        if !results.exists() {
            bail!("--from {run}: no results in {}", results.display());
        }
        let r = ReportInputs::load(&results)?;
        let mut algos: Vec<String> = r.episodes.iter().map(|e| e.algo.clone()).collect();
        algos.sort();
        algos.dedup();
        let new: Vec<String> = algos.into_iter().filter(|a| !taken.contains(a)).collect();
        let keep = |a: &String| new.contains(a);
        out.episodes
            .extend(r.episodes.into_iter().filter(|e| keep(&e.algo)));
        out.traces
            .extend(r.traces.into_iter().filter(|t| keep(&t.algo)));
        out.curves
            .extend(r.curves.into_iter().filter(|c| keep(&c.algo)));
        for sh in r.shares {
            if !out.shares.iter().any(|o| o.source == sh.source) {
                out.shares.push(sh);
            }
        }
        out.cache.extend(r.cache);
        if out.front.is_empty() {
            out.front = r.front;
        }
        for n in r.notes {
            out.notes.push(format!("{run}: {n}"));
        }
        taken.extend(new);
    }
    Ok(out)
}

#[cfg(test)]
mod tests;
