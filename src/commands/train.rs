//! `hvacrl train`, `hvacrl eval`, `hvacrl report`: the main job.
//!
//! `hvacrl train` with no arguments trains masked DQN (kNN masks) and plain DQN in one
//! process on the shipped record, evaluates them beside the cold-start baselines
//! (Full-Random, Masked-Random), the recorded operators and a rule-based controller on the
//! held-out days, prints the comparison, and writes the report under `runs/<run>/`.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};
use hvacrl_config::Config;
use hvacrl_learner::agents::{
    Controller, FullRandom, LlmDirect, MaskedRandom, QPolicy, RecordPolicy, RuleController,
};
use hvacrl_learner::baselines::{FixedAction, Thermostat};
use hvacrl_learner::dqn::{Normalizer, QNetwork};
use hvacrl_learner::eval::evaluate;
use hvacrl_learner::pg::{load_pg_policy, train_pg, PgParams, PgPolicy, PgPolicyNet};
use hvacrl_learner::report::write_report;
use hvacrl_learner::results::{ReportInputs, ShareStats};
use hvacrl_learner::train::{
    checkpoint_path, demos_path, load_qnetwork, replay_path, train_dqn, Monitor, Progress,
    TrainSpec,
};
use hvacrl_mask::llm::corpus::Task;
use hvacrl_mask::llm::decode::LlmModel;
use hvacrl_mask::source::{FullSource, MaskSource};
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::record::Record;
use indicatif::{ProgressBar, ProgressStyle};

use crate::context::Context;
use crate::interrupt::{Interrupted, Next};
use crate::runlock::{self, RunLock};

/// Training schedules.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Preset {
    /// 100,000 control steps per algorithm (≈ 830 simulated days, 50,000 updates): the
    /// whole job takes about eight minutes on 2 cores with the factored head and the
    /// teacher (about four untaught; the paper's joint head about 13 minutes).
    Quick,
    /// The paper code's schedule: `[dqn] total_timesteps` (5e5 steps, ≈ 250,000 updates).
    Paper,
}

/// The learned algorithms `hvacrl train` knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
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
    fn pg(self) -> Option<PgParams> {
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
enum Learned {
    Q(Arc<QNetwork>),
    Pg(Arc<PgPolicyNet>),
}

impl Learned {
    fn controller(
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

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Schedule.
    #[arg(long, value_enum, default_value_t = Preset::Quick)]
    preset: Preset,
    /// Environment steps per algorithm and seed (overrides the preset).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    steps: Option<u64>,
    /// Algorithms to train, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Algo::MaskedDqn, Algo::Dqn])]
    algos: Vec<Algo>,
    /// Training seeds: one number or a range `A..B` (end exclusive).
    #[arg(long, default_value = "0")]
    seeds: String,
    /// Evaluation seeds per held-out day (initial-temperature noise).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    eval_seeds: u32,
    /// Run name: files go to `<output_dir>/<run>/`.
    #[arg(long, default_value = "main")]
    run: String,
    /// Continue each algorithm from its checkpoint and replay file in the run directory.
    #[arg(long)]
    resume: bool,
    /// Checkpoint every this many environment steps.
    #[arg(long, default_value_t = 10_000)]
    checkpoint_every: u64,
    /// Leave-days-out cross-validation: split the record's days (date order, every K-th day
    /// into one fold) into K folds and train, tune and evaluate once per fold with that
    /// fold held out (kNN index, normaliser and tuned rule fitted on the other days only).
    /// 1: the configured split (`[episodes] heldout_days`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=15))]
    folds: u32,
    /// No progress bars.
    #[arg(long)]
    quiet: bool,
    /// Train only: no evaluation, no report (the checkpoints and training curves are
    /// written; `hvacrl eval --run RUN` evaluates them later).
    #[arg(long)]
    no_eval: bool,
    #[command(flatten)]
    pipeline: crate::commands::pipeline::PipelineArgs,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Run name (its checkpoints are evaluated).
    #[arg(long, default_value = "main")]
    run: String,
    /// Evaluation seeds per held-out day.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    seeds: u32,
}

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Run name.
    #[arg(long, default_value = "main")]
    run: String,
    /// Combine the results of these runs (comma-separated) into `--run`'s results first;
    /// an algorithm present in several runs is taken from the first run that has it.
    #[arg(long, value_delimiter = ',')]
    from: Vec<String>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// Everything the jobs share: record, days, normaliser and mask source.
struct Setup {
    cfg: Config,
    library: Arc<DayLibrary>,
    /// The masks the masked learners train and act with (`[mask_service] source`).
    masks: Arc<dyn MaskSource>,
    /// Its name in tables.
    mask_name: String,
    /// The in-process mask cache (`cache+llm`).
    mask_cache: Option<Arc<hvacrl_mask::cache::MaskCache>>,
    /// The direct-LLM baseline (the embedded direct-control model).
    llm_direct: Arc<LlmModel>,
    norm: Normalizer,
    /// Windows of the record's held-out days (for the share statistics).
    heldout_windows: Vec<hvacrl_schema::layout::ObsWindow>,
    /// The kNN source over the training days (the pipeline's `knn` fallback).
    knn: Arc<dyn MaskSource>,
}

fn setup(ctx: &Context) -> Result<Setup> {
    let cfg = ctx.config()?;
    let record: Record = ctx.record(&cfg)?;
    setup_with(cfg, &record)
}

/// [`setup`] for a given configuration (a fold's split).
fn setup_with(cfg: Config, record: &Record) -> Result<Setup> {
    let library = Arc::new(DayLibrary::build(record, &cfg)?);
    // The kNN index and the normaliser see the training days only: the held-out days'
    // operator actions must not leak into the masks the controllers are evaluated with.
    let (train, test) = crate::commands::maskservice::split_dataset(&cfg, record)?;
    let knn = crate::commands::maskservice::knn_over(&cfg, &train);
    // `cache+llm` runs the cache in this process, in front of the configured model.
    let built = crate::commands::maskservice::build_source(
        &cfg,
        || Ok(knn.clone()),
        None,
        &crate::commands::llm::LmArgs::default(),
    )?;
    let knn: Arc<dyn MaskSource> = Arc::new(knn);
    let (masks, mask_name, mask_cache) = (built.source, built.name, built.cache);
    let llm_direct = Arc::new(crate::commands::llm::configured_llm(&cfg, Task::Direct)?);
    let windows: Vec<_> = (0..train.samples.len()).map(|i| train.window(i)).collect();
    let norm = Normalizer::fit(&windows);
    let heldout_windows = (0..test.samples.len()).map(|i| test.window(i)).collect();
    Ok(Setup {
        cfg,
        library,
        masks,
        mask_name: mask_name.to_string(),
        mask_cache,
        llm_direct,
        norm,
        heldout_windows,
        knn,
    })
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

pub fn run_dir(cfg: &Config, run: &str) -> Result<PathBuf> {
    if run.is_empty() || run.contains(['/', '\\']) || run == "." || run == ".." {
        bail!("--run {run:?}: expected a plain name (letters, digits, '-', '_')");
    }
    Ok(Path::new(&cfg.data.output_dir).join(run))
}

pub(crate) fn algo_dir(run: &Path, algo: &str, seed: u64) -> PathBuf {
    run.join(format!("{algo}-s{seed}"))
}

/// The days of each of `k` folds: the record's days outside `[episodes] excluded_days`,
/// in date order, day i in fold i mod k.
fn fold_days(cfg: &Config, record: &Record, k: u32) -> Result<Vec<Vec<String>>> {
    let excluded =
        hvacrl_sim::episode::config_days(record, "excluded_days", &cfg.episodes.excluded_days)?;
    let days: Vec<String> = record
        .days()
        .iter()
        .filter(|d| !excluded.contains(d))
        .map(|d| d.to_string())
        .collect();
    if (k as usize) > days.len() {
        bail!(
            "--folds {k}: the record has only {} days to split",
            days.len()
        );
    }
    Ok((0..k as usize)
        .map(|f| days.iter().skip(f).step_by(k as usize).cloned().collect())
        .collect())
}

/// The locks of everything `a` trains, taken before anything is written, started or
/// replaced: every (directory, algorithm, seed) and, in the pipeline, every run id (its
/// iceoryx2 services are machine-wide). A second run of the same name is refused here
/// with the first one's pid and command.
fn lock_training(a: &TrainArgs, seeds: &[u64], dirs: &[PathBuf]) -> Result<Vec<RunLock>> {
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
                let id = crate::commands::pipeline::run_id(&a.run, algo.name(), seed);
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
    a: &TrainArgs,
    seeds: &[u64],
    dirs: &[PathBuf],
    top: &Path,
) -> Result<()> {
    let needs = hvacrl_learner::train::DiskNeeds::of(cfg)?;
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

pub fn train(ctx: &Context, a: TrainArgs) -> Result<()> {
    let started = Instant::now();
    let seeds = parse_seeds(&a.seeds)?;
    if a.folds > 1 {
        if a.pipeline.wanted() {
            bail!("--folds trains in the one-environment loop: the pipeline's worker processes read the configured split, not the fold's (drop --workers/--one-process/--processes)");
        }
        let cfg = ctx.config()?;
        let dir = run_dir(&cfg, &a.run)?;
        let fold_dirs: Vec<PathBuf> = (0..a.folds)
            .map(|f| dir.join(format!("fold-{f}")))
            .collect();
        let _locks = lock_training(&a, &seeds, &fold_dirs)?;
        check_disk(&cfg, &a, &seeds, &fold_dirs, &dir)?;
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
            eprintln!(
                "fold {}/{}: holding out {}",
                f + 1,
                folds.len(),
                days.join(", ")
            );
            let s = setup_with(cfg_f, &record)?;
            let fold_dir = dir.join(format!("fold-{f}"));
            if let Some(mut inputs) = train_split(ctx, &s, &a, &seeds, &fold_dir, started)? {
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
            return Ok(());
        }
        return finish(&dir, all, started);
    }
    let cfg = ctx.config()?;
    let dir = run_dir(&cfg, &a.run)?;
    let _locks = lock_training(&a, &seeds, std::slice::from_ref(&dir))?;
    check_disk(&cfg, &a, &seeds, std::slice::from_ref(&dir), &dir)?;
    let record = ctx.record(&cfg)?;
    let s = setup_with(cfg, &record)?;
    match train_split(ctx, &s, &a, &seeds, &dir, started)? {
        Some(inputs) => finish(&dir, inputs, started),
        None => Ok(()),
    }
}

/// Train every algorithm and seed on `s`'s split into `dir`, then evaluate them with the
/// baselines on its held-out days (`None` with `--no-eval`).
fn train_split(
    ctx: &Context,
    s: &Setup,
    a: &TrainArgs,
    seeds: &[u64],
    dir: &Path,
    started: Instant,
) -> Result<Option<ReportInputs>> {
    let dir = dir.to_path_buf();
    let replaced = a.algos.iter().any(|al| {
        seeds
            .iter()
            .any(|&sd| algo_dir(&dir, al.name(), sd).exists())
    });
    if replaced && !a.resume {
        eprintln!(
            "note: {} exists; its checkpoints and replay files for these algorithms are replaced (--resume continues them)",
            dir.display()
        );
    }
    let steps = a.steps.unwrap_or(match a.preset {
        Preset::Quick => 100_000,
        Preset::Paper => s.cfg.dqn.total_timesteps,
    });
    let mut inputs = ReportInputs::default();
    let source_note = match s.mask_name.as_str() {
        "knn" => {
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
        "llm" => "the embedded language model (LoRA mask adapter, kNN-labelled training days)"
            .to_string(),
        "cache+llm" => "the embedded language model behind the mask cache (LoRA mask adapter, kNN-labelled training days)"
            .to_string(),
        other => other.to_string(),
    };
    let c = &s.cfg;
    inputs.notes.push(format!(
        "task {:?}: reward = -PPD - {} x {} power (kW); the day's last step {}; start-temperature noise {} °C (evaluation starts fixed per day and evaluation seed)",
        c.task.preset,
        c.reward.lambda_p,
        c.reward.energy.describe(),
        if c.episodes.terminal_at_end { "is terminal" } else { "bootstraps (time limit)" },
        c.episodes.initial_temp_noise_c
    ));
    inputs.notes.push(format!(
        "mask source: {source_note}; schedule: {steps} control steps per algorithm and seed, seeds {:?}; evaluation on held-out days {} with {} seeds each",
        seeds,
        s.cfg.episodes.heldout_days.join(", "),
        a.eval_seeds
    ));
    let d = &s.cfg.dqn;
    inputs.notes.push(format!(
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
    if d.teacher != "none" && a.pipeline.wanted() {
        let note = format!(
            "DQN learners trained through the pipeline are not taught: [dqn] teacher = {:?} applies to the one-environment loop (the workers plan nothing)",
            d.teacher
        );
        if !a.quiet {
            eprintln!("note: {note}");
        }
        inputs.notes.push(note);
    } else if d.teacher != "none" {
        inputs.notes.push(format!(
            "DQN learners are taught by {} (inside each learner's masks) while training: it acts the first {} training episodes and labels every {}th state the learner visits; every update adds {} x the large-margin loss (margin {}) on {} of its decisions (DQfD); evaluation acts on the learner's observation alone",
            d.teacher,
            d.teacher_episodes,
            d.teacher_every,
            d.teacher_weight,
            d.teacher_margin,
            d.batch_size
        ));
    }
    let full = FullSource;
    let mut nets: Vec<(Algo, u64, Learned)> = Vec::new();
    // Ctrl-C / SIGTERM from here to the end of training: a checkpoint, then a clean exit.
    let interrupt = crate::interrupt::catch();
    // The tuned rule first: the one-process DQN runs score every training episode and a
    // periodic greedy evaluation against it on the same starts.
    let tuned = tune_rule(s, a.quiet)?;
    let monitor = Monitor {
        eval_every: (steps / 20).max(1),
        eval_seeds: 1,
        reference: Some(tuned.best().params),
    };
    let t = &a.pipeline.tunnel;
    if a.pipeline.remote_workers.is_none()
        && (!t.listen.is_empty() || !t.connect.is_empty() || t.zenoh_config.is_some())
    {
        bail!("--listen / --connect / --zenoh-config set up a tunnel for --remote-workers K; without remote workers nothing would use it");
    }
    if a.pipeline.remote_workers.is_some() && (seeds.len() > 1 || a.algos.len() > 1) {
        bail!(
            "--remote-workers trains one algorithm and one seed per run (each needs its own tunnel and port); got algorithms {:?} and seeds {seeds:?}",
            a.algos.iter().map(|al| al.name()).collect::<Vec<_>>()
        );
    }
    for &algo in &a.algos {
        if a.pipeline.wanted() && seeds.len() > 1 && algo.pg().is_none() {
            // Seeds side by side, one `hvacrl train` child each.
            for (seed, learned, curves) in seeds_side_by_side(ctx, s, a, algo, seeds, steps, &dir)?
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
                eprintln!("{}", resume_note(algo, seed, &spec.dir, steps));
            }
            let bar = bar(a.quiet, steps, &format!("{} seed {seed}", algo.name()));
            let tty = !a.quiet && std::io::stderr().is_terminal();
            let mut next_line = 0u64;
            let mut on_progress = |p: &Progress| {
                // Without a terminal (logs, CI) a line every tenth of the run instead.
                if !tty && !a.quiet && p.env_steps >= next_line && algo.pg().is_some() {
                    eprintln!(
                        "{} seed {seed}: step {}/{}  updates {}  last day reward {:.0}",
                        algo.name(),
                        p.env_steps,
                        p.total,
                        p.updates,
                        p.last_episode_reward
                    );
                    next_line = p.env_steps + (p.total / 10).max(1);
                } else if !tty && !a.quiet && p.env_steps >= next_line {
                    eprintln!(
                        "{} seed {seed}: step {}/{}  eps {:.2}  updates {}  last day reward {:.0}  mean Q {:.1}",
                        algo.name(),
                        p.env_steps,
                        p.total,
                        p.epsilon,
                        p.updates,
                        p.last_episode_reward,
                        p.mean_q
                    );
                    next_line = p.env_steps + (p.total / 10).max(1);
                }
                bar.set_position(p.env_steps);
                bar.set_message(format!(
                    "eps {:.2}  updates {}  last day reward {:.0}  loss {:.3}",
                    p.epsilon, p.updates, p.last_episode_reward, p.loss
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
            if a.pipeline.wanted() {
                bar.finish_and_clear();
                let (learned, curves) =
                    train_in_pipeline(ctx, s, a, algo, seed, steps, &dir).with_context(what)?;
                inputs.curves.extend(curves);
                nets.push((algo, seed, learned));
                continue;
            }
            let (learned, curves, env_steps, updates, t) = match algo.pg() {
                None => {
                    let out = train_dqn(
                        &s.cfg,
                        &s.library,
                        source,
                        s.norm.clone(),
                        &spec,
                        &mut on_progress,
                    )
                    .with_context(what)?;
                    if out.interrupted {
                        bar.finish_and_clear();
                        return Err(stopped(out.env_steps, Next::Resume));
                    }
                    (
                        Learned::Q(Arc::new(out.net)),
                        out.curves,
                        out.env_steps,
                        out.updates,
                        out.timings,
                    )
                }
                Some(params) => {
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
                        bar.finish_and_clear();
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
            bar.finish_and_clear();
            let teacher = if t.teacher_s > 0.0 {
                format!(", teacher {:.0} s", t.teacher_s)
            } else {
                String::new()
            };
            eprintln!(
                "{} seed {seed}: {env_steps} steps, {updates} updates in {:.0} s (updates {:.0} s, acting {:.0} s, masks {:.1} s, simulator {:.1} s{teacher}, monitor {:.0} s)",
                algo.name(),
                t.total_s,
                t.update_s,
                t.act_s,
                t.mask_s,
                t.env_s,
                t.monitor_s
            );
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
        eprintln!(
            "trained {} network(s) in {:.0} s; evaluate them with: hvacrl eval --run {}",
            nets.len(),
            started.elapsed().as_secs_f64(),
            a.run
        );
        return Ok(None);
    }
    let eval = evaluate_all(s, &nets, a.eval_seeds, Some(tuned), a.quiet)?;
    inputs.merge(eval);
    if let Some(c) = &s.mask_cache {
        let r = c.report();
        eprintln!(
            "mask cache: {} entries, {} hits, {} misses ({:.1} % hits), hit p50 {:.2} µs",
            r.entries,
            r.hits,
            r.misses,
            100.0 * r.hit_rate,
            r.hit_latency.summary.p50_us
        );
    }
    Ok(Some(inputs))
}

/// Train one DQN-family algorithm and seed through the pipeline (`--workers N`).
fn train_in_pipeline(
    ctx: &Context,
    s: &Setup,
    a: &TrainArgs,
    algo: Algo,
    seed: u64,
    steps: u64,
    dir: &Path,
) -> Result<(Learned, Vec<hvacrl_learner::results::CurvePoint>)> {
    use crate::commands::pipeline::{run_id, run_job, Job, Layout, Masks};
    if algo.pg().is_some() {
        bail!(
            "--workers/--one-process/--processes: the pipeline trains masked-dqn and dqn; {} trains in the one-environment loop (drop the pipeline flags for it)",
            algo.name()
        );
    }
    let masks = algo.masked().then(|| Masks {
        source: s.masks.clone(),
        name: s.mask_name.clone(),
        cache: s.mask_cache.clone(),
        knn: s.knn.clone(),
    });
    let job = Job {
        ctx,
        cfg: &s.cfg,
        library: &s.library,
        masks,
        norm: s.norm.clone(),
        algo: algo.name().to_string(),
        seed,
        steps,
        dir: algo_dir(dir, algo.name(), seed),
        run_id: run_id(&a.run, algo.name(), seed),
        layout: Layout::resolve(&s.cfg, &a.pipeline),
        checkpoint_every: a.checkpoint_every,
        resume: a.resume,
        quiet: a.quiet,
        tunnel: a.pipeline.tunnel.spec(&s.cfg),
    };
    let out = run_job(&job)?;
    let p = &out.progress;
    let (req, hits, fb) = p.workers.iter().fold((0, 0, 0), |acc, w| {
        (
            acc.0 + w.mask_requests,
            acc.1 + w.mask_cache_hits,
            acc.2 + w.mask_fallbacks,
        )
    });
    eprintln!(
        "{} seed {seed}: {} transitions, {} updates (ratio {:.3}) in {:.1} s: {:.0} transitions/s, {:.0} updates/s; learner {:.1} s updating, {:.1} s idle; {} batches, {} lost, {} foreign; {} snapshots ({} skipped); {} restarts; masks: {req} requests, {hits} cache hits, {fb} fallbacks",
        algo.name(),
        p.consumed,
        p.updates,
        p.replay_ratio,
        p.elapsed_s,
        p.consumed as f64 / p.elapsed_s.max(1e-9),
        p.updates as f64 / p.elapsed_s.max(1e-9),
        p.update_s,
        p.idle_s,
        p.batches,
        p.lost_batches,
        p.foreign_batches,
        p.snapshots,
        p.snapshots_skipped,
        out.restarts
    );
    let summary = serde_json::json!({
        "algo": algo.name(),
        "seed": seed,
        "layout": { "workers": job.layout.workers, "envs_per_worker": job.layout.envs, "processes": job.layout.processes },
        "learner": p,
        "workers": out.workers,
        "restarts": out.restarts,
    });
    std::fs::write(
        job.dir.join("pipeline.json"),
        serde_json::to_vec_pretty(&summary)?,
    )
    .with_context(|| format!("writing {}", job.dir.join("pipeline.json").display()))?;
    Ok((Learned::Q(Arc::new(out.net)), out.curves))
}

/// Train one DQN-family algorithm for several seeds at once: one `hvacrl train --seeds S
/// --no-eval` child per seed, each with its own pipeline run id and an equal share of the
/// cores; then a table across seeds.
fn seeds_side_by_side(
    ctx: &Context,
    s: &Setup,
    a: &TrainArgs,
    algo: Algo,
    seeds: &[u64],
    steps: u64,
    dir: &Path,
) -> Result<Vec<(u64, Learned, Vec<hvacrl_learner::results::CurvePoint>)>> {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let share = (cores / seeds.len()).max(1);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut children = Vec::new();
    for &seed in seeds {
        let log_path = dir.join(format!("{}-s{seed}.log", algo.name()));
        let log = std::fs::File::create(&log_path)
            .with_context(|| format!("creating {}", log_path.display()))?;
        let mut c = crate::commands::pipeline::child_command(ctx)?;
        c.args(["train", "--no-eval", "--quiet", "--run", &a.run])
            .arg("--algos")
            .arg(algo.name())
            .arg("--seeds")
            .arg(seed.to_string())
            .arg("--steps")
            .arg(steps.to_string())
            .arg("--checkpoint-every")
            .arg(a.checkpoint_every.to_string());
        let p = &a.pipeline;
        c.arg("--workers")
            .arg(p.workers.unwrap_or(s.cfg.pipeline.workers).to_string());
        if let Some(m) = p.envs_per_worker {
            c.arg("--envs-per-worker").arg(m.to_string());
        }
        if p.one_process {
            c.arg("--one-process");
        }
        if p.processes {
            c.arg("--processes");
        }
        if a.resume {
            c.arg("--resume");
        }
        // Its own process group: the terminal's Ctrl-C reaches this process alone, which
        // passes one SIGINT on to each seed (a second one would stop a seed at once).
        std::os::unix::process::CommandExt::process_group(&mut c, 0);
        c.env("RAYON_NUM_THREADS", share.to_string())
            .stdout(std::process::Stdio::null())
            .stderr(log);
        let child = c.spawn().context("starting a per-seed hvacrl train")?;
        eprintln!(
            "{} seed {seed}: pid {}, run id {:?}, log {}",
            algo.name(),
            child.id(),
            crate::commands::pipeline::run_id(&a.run, algo.name(), seed),
            log_path.display()
        );
        children.push((seed, child, log_path));
    }
    let bar = bar(
        a.quiet,
        seeds.len() as u64,
        &format!("{} seeds", algo.name()),
    );
    let mut failed = Vec::new();
    // Wait for all; a signal to this process is passed on once, so each seed checkpoints
    // and stops.
    let mut statuses: Vec<Option<std::process::ExitStatus>> = vec![None; children.len()];
    let mut forwarded = false;
    while statuses.iter().any(|s| s.is_none()) {
        for (i, (_, child, _)) in children.iter_mut().enumerate() {
            if statuses[i].is_none() {
                if let Some(st) = child.try_wait().context("waiting for a per-seed run")? {
                    statuses[i] = Some(st);
                    bar.inc(1);
                }
            }
        }
        if !forwarded && crate::interrupt::requested() {
            forwarded = true;
            for (i, (_, child, _)) in children.iter().enumerate() {
                if statuses[i].is_none() {
                    // SAFETY: signalling a child this process started and has not reaped.
                    unsafe {
                        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
                    }
                }
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    for ((seed, _child, log), status) in children.into_iter().zip(statuses) {
        let Some(status) = status else { continue };
        if !status.success() {
            let tail: String = std::fs::read_to_string(&log)
                .unwrap_or_default()
                .lines()
                .rev()
                .take(3)
                .collect::<Vec<_>>()
                .join(" | ");
            failed.push(format!(
                "seed {seed}: {status} ({tail}; log {})",
                log.display()
            ));
        }
    }
    bar.finish_and_clear();
    if !failed.is_empty() && crate::interrupt::requested() {
        return Err(Interrupted {
            what: format!("{} seeds {seeds:?}, each wrote its checkpoint", algo.name()),
            env_steps: None,
            total: steps,
            next: Next::Resume,
        }
        .into());
    }
    if !failed.is_empty() {
        bail!(
            "{} of {} seeds failed: {}",
            failed.len(),
            seeds.len(),
            failed.join("; ")
        );
    }
    println!(
        "{:<12} {:>6} {:>12} {:>10} {:>12} {:>10} {:>16}",
        "algorithm", "seed", "transitions", "updates", "transit./s", "wall s", "last 5 days rew."
    );
    let mut out = Vec::new();
    let mut finals = Vec::new();
    for &seed in seeds {
        let d = algo_dir(dir, algo.name(), seed);
        let (net, _) = load_qnetwork(&checkpoint_path(&d))?;
        let curves: Vec<hvacrl_learner::results::CurvePoint> =
            std::fs::read(d.join("train_curve.json"))
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok())
                .unwrap_or_default();
        let summary: serde_json::Value = std::fs::read(d.join("pipeline.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        let l = &summary["learner"];
        let last: Vec<f64> = curves
            .iter()
            .rev()
            .take(5)
            .map(|c| c.episode_reward)
            .collect();
        let last_mean = last.iter().sum::<f64>() / last.len().max(1) as f64;
        finals.push(last_mean);
        let (consumed, elapsed) = (
            l["consumed"].as_u64().unwrap_or(0),
            l["elapsed_s"].as_f64().unwrap_or(f64::NAN),
        );
        println!(
            "{:<12} {:>6} {:>12} {:>10} {:>12.0} {:>10.1} {:>16.1}",
            algo.name(),
            seed,
            consumed,
            l["updates"].as_u64().unwrap_or(0),
            consumed as f64 / elapsed,
            elapsed,
            last_mean
        );
        out.push((seed, Learned::Q(Arc::new(net)), curves));
    }
    let n = finals.len() as f64;
    let mean = finals.iter().sum::<f64>() / n;
    let sd = (finals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
    println!(
        "{:<12} {:>6} {:>66}",
        algo.name(),
        "mean",
        format!("{mean:.1} ± {sd:.1} (sd over seeds)")
    );
    Ok(out)
}

/// Search the tuned rule on the training days (a progress bar over the grid).
fn tune_rule(s: &Setup, quiet: bool) -> Result<hvacrl_learner::baselines::RuleSearch> {
    let n = hvacrl_learner::baselines::grid(&s.cfg).len();
    let bar = bar(quiet, n as u64, "tuning the rule");
    let out = hvacrl_learner::baselines::search(&s.cfg, &s.library, s.library.train(), &|_, _| {
        bar.inc(1)
    })?;
    bar.finish_and_clear();
    Ok(out)
}

/// Evaluate learned networks and the baselines on the held-out days.
fn evaluate_all(
    s: &Setup,
    nets: &[(Algo, u64, Learned)],
    eval_seeds: u32,
    tuned: Option<hvacrl_learner::baselines::RuleSearch>,
    quiet: bool,
) -> Result<ReportInputs> {
    let days = s.library.heldout().to_vec();
    if days.is_empty() {
        bail!("no held-out days to evaluate on ([episodes] heldout_days)");
    }
    let seeds: Vec<u64> = (0..eval_seeds as u64).collect();
    let mut inputs = ReportInputs::default();
    type Make = Box<dyn Fn() -> Box<dyn Controller> + Sync>;
    // (name, controller factory, training seed of a learned policy).
    let mut jobs: Vec<(String, Make, Option<u64>)> = Vec::new();
    let scale = s.cfg.dqn.reward_scale;
    for (algo, seed, net) in nets {
        let (net, masked, name) = (net.clone(), algo.masked(), algo.name());
        jobs.push((
            name.to_string(),
            Box::new(move || net.controller(name, masked, scale)),
            Some(*seed),
        ));
    }
    // The tuned rule: the thermostat grid searched on the training days, this task's reward.
    let tuned = match tuned {
        Some(t) => t,
        None => tune_rule(s, quiet)?,
    };
    inputs.notes.push(format!(
        "tuned rule (thermostat grid searched on the {} training days x {} starts under this task's reward): {}; training-day return {:.1}/day vs off {:.1}, high {:.1}, record {:.1}",
        tuned.days.len(),
        tuned.seeds.len(),
        tuned.best().params,
        tuned.best().totals.reward,
        tuned.off.reward,
        tuned.high.reward,
        tuned.record.reward
    ));
    // The front over λ on the held-out days: the best thermostat at each weight.
    let mut swept: Vec<hvacrl_learner::baselines::ThermostatParams> = Vec::new();
    for factor in [0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 4.0] {
        let lambda = factor * s.cfg.reward.lambda_p;
        let p = tuned.best_at(lambda).params;
        if swept.contains(&p) {
            continue;
        }
        swept.push(p);
        let t = hvacrl_learner::baselines::totals(&s.cfg, &s.library, &days, &seeds, &|| {
            Box::new(Thermostat::new("front", p))
        })?;
        inputs.front.push(hvacrl_learner::results::FrontPoint {
            lambda_p: lambda,
            thermostat: p.to_string(),
            fold: 0,
            mean_ppd: t.mean_ppd,
            energy_kwh: t.energy_kwh,
        });
    }
    let params = tuned.best().params;
    jobs.push((
        "tuned-rule".into(),
        Box::new(move || Box::new(Thermostat::new("tuned-rule", params)) as Box<dyn Controller>),
        None,
    ));
    // The ceiling: model-predictive control on the simulator ([mpc] controllers).
    for name in &s.cfg.mpc.controllers {
        let spec = hvacrl_learner::mpc::MpcSpec::named(name, &s.cfg, &s.library)?;
        let (cfg, library) = (s.cfg.clone(), s.library.clone());
        jobs.push((
            name.clone(),
            Box::new(move || {
                Box::new(hvacrl_learner::mpc::Mpc::new(&cfg, &library, spec.clone()))
                    as Box<dyn Controller>
            }),
            None,
        ));
    }
    jobs.push((
        "off".into(),
        Box::new(|| Box::new(FixedAction::off()) as Box<dyn Controller>),
        None,
    ));
    jobs.push((
        "high".into(),
        Box::new(|| Box::new(FixedAction::high()) as Box<dyn Controller>),
        None,
    ));
    jobs.push((
        "full-random".into(),
        Box::new(|| Box::new(FullRandom::new()) as Box<dyn Controller>),
        None,
    ));
    jobs.push((
        "masked-random".into(),
        Box::new(|| Box::new(MaskedRandom::new()) as Box<dyn Controller>),
        None,
    ));
    jobs.push((
        "record".into(),
        Box::new(|| Box::<RecordPolicy>::default() as Box<dyn Controller>),
        None,
    ));
    let direct = s.llm_direct.clone();
    jobs.push((
        "llm".into(),
        Box::new(move || Box::new(LlmDirect::new(direct.clone())) as Box<dyn Controller>),
        None,
    ));
    jobs.push((
        "rule".into(),
        Box::new(|| Box::new(RuleController::default()) as Box<dyn Controller>),
        None,
    ));
    let bar = bar(quiet, jobs.len() as u64, "evaluating");
    for (name, make, train_seed) in &jobs {
        bar.set_message(name.clone());
        let mut out = evaluate(
            &s.cfg,
            &s.library,
            s.masks.as_ref(),
            make.as_ref(),
            &seeds,
            &days,
            true,
        )?;
        if let Some(train_seed) = *train_seed {
            // A learned policy is reported under its training seed; its rows are the
            // held-out days × evaluation seeds (start-temperature noise), its traces
            // those of evaluation seed 0.
            out.traces.retain(|t| t.seed == 0);
            for e in &mut out.episodes {
                e.seed = train_seed;
            }
            for t in &mut out.traces {
                t.seed = train_seed;
            }
        }
        inputs.episodes.extend(out.episodes);
        inputs.traces.extend(out.traces);
        bar.inc(1);
    }
    bar.finish_and_clear();
    // How much of the action space the kNN masks leave, over the held-out record states.
    let shares: Vec<f64> = s
        .heldout_windows
        .iter()
        .map(|w| s.masks.mask(w).map(|m| m.remaining_share()))
        .collect::<Result<_, _>>()?;
    if !shares.is_empty() {
        inputs.shares.push(ShareStats {
            source: format!("{} (held-out record states)", s.mask_name),
            states: shares.len() as u64,
            max: shares.iter().copied().fold(f64::MIN, f64::max),
            min: shares.iter().copied().fold(f64::MAX, f64::min),
            mean: shares.iter().sum::<f64>() / shares.len() as f64,
        });
    }
    Ok(inputs)
}

fn finish(dir: &Path, inputs: ReportInputs, started: Instant) -> Result<()> {
    let results = dir.join("results");
    inputs.save(&results)?;
    let summary = write_report(&inputs, &dir.join("report"))?;
    print_table(&inputs);
    println!();
    for c in &summary.claims {
        let measured = c
            .measured
            .map(|v| {
                if c.id.starts_with('d') {
                    format!("{v:.2} {}", c.unit)
                } else {
                    format!("{v:+.1} {}", c.unit)
                }
            })
            .unwrap_or_else(|| "not measured".into());
        println!(
            "{:<58} paper {:<10} measured {measured}  {}",
            c.claim, c.paper, c.detail
        );
    }
    println!();
    println!(
        "report: {} (tables, CSV, figures); results: {}; {:.0} s in all",
        dir.join("report").join("report.md").display(),
        results.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn print_table(inputs: &ReportInputs) {
    use std::collections::BTreeMap;
    // algo → (fold, seed) → episodes
    type Units<'a> = BTreeMap<(u32, u64), Vec<&'a hvacrl_learner::results::EvalEpisode>>;
    let mut by: BTreeMap<String, Units<'_>> = BTreeMap::new();
    for e in &inputs.episodes {
        by.entry(e.algo.clone())
            .or_default()
            .entry((e.fold, e.seed))
            .or_default()
            .push(e);
    }
    let scores = hvacrl_learner::report::stats::normalised_scores(&inputs.episodes);
    println!(
        "{:<19} {:>5} {:>7} {:>6} {:>10} {:>9} {:>7} {:>9} {:>7} {:>8}",
        "algorithm",
        "seeds",
        "PPD %",
        "|PMV|",
        "energy kWh",
        "reward",
        "share %",
        "mask % on",
        "score",
        "ms/dec"
    );
    let order = [
        "masked-dqn",
        "dqn",
        "masked-ppo",
        "ppo",
        "masked-a2c",
        "a2c",
        "llm",
        "masked-random",
        "full-random",
        "record",
        "rule",
        "tuned-rule",
        "mpc-forecast",
        "masked-mpc-forecast",
        "mpc-oracle",
        "masked-mpc-oracle",
        "off",
        "high",
    ];
    let mut names: Vec<&String> = by.keys().collect();
    names.sort_by_key(|n| order.iter().position(|o| o == n).unwrap_or(order.len()));
    for name in names {
        let seeds = &by[name];
        let m = |f: &dyn Fn(&hvacrl_learner::results::EvalEpisode) -> f64| {
            let per: Vec<f64> = seeds
                .values()
                .map(|v| v.iter().map(|e| f(e)).sum::<f64>() / v.len() as f64)
                .collect();
            per.iter().sum::<f64>() / per.len() as f64
        };
        let score = scores
            .get(name.as_str())
            .map_or("–".to_string(), |s| format!("{:.2}", s.mean));
        println!(
            "{:<19} {:>5} {:>7.2} {:>6.3} {:>10.2} {:>9.1} {:>7.2} {:>9.2} {:>7} {:>8.3}",
            name,
            seeds.len(),
            m(&|e| e.mean_ppd),
            m(&|e| e.mean_abs_pmv),
            m(&|e| e.energy_kwh),
            m(&|e| e.reward),
            100.0 * m(&|e| e.mean_mask_share),
            100.0 * m(&|e| e.source_mask_share),
            score,
            m(&|e| e.decision_ms.unwrap_or(f64::NAN))
        );
    }
}

pub(crate) fn bar(quiet: bool, len: u64, prefix: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template(
            "{prefix:>18} [{elapsed_precise}] {bar:30} {pos}/{len} (eta {eta}) {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b.set_prefix(prefix.to_string());
    b
}

/// `hvacrl eval`: re-evaluate a run's checkpoints and the baselines.
pub fn eval(ctx: &Context, a: EvalArgs) -> Result<()> {
    let started = Instant::now();
    let s = setup(ctx)?;
    let dir = run_dir(&s.cfg, &a.run)?;
    // A run still training is refused (its checkpoints are the ones being written).
    let mut _locks = Vec::new();
    let mut nets = Vec::new();
    let entries = std::fs::read_dir(&dir).with_context(|| {
        format!(
            "reading run directory {} (train first: hvacrl train --run {})",
            dir.display(),
            a.run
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
        let Ok(algo) = Algo::from_str(&algo_name, true) else {
            eprintln!(
                "skipping {}: unknown algorithm {algo_name:?}",
                ckpt.display()
            );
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
    inputs.merge(evaluate_all(&s, &nets, a.seeds, None, false)?);
    finish(&dir, inputs, started)
}

/// `hvacrl report`: rebuild the tables and figures from a run's saved results.
pub fn report(ctx: &Context, a: ReportArgs) -> Result<()> {
    let cfg = ctx.config()?;
    let dir = run_dir(&cfg, &a.run)?;
    let results = dir.join("results");
    if !a.from.is_empty() {
        let combined = combine_runs(&cfg, &a.from)?;
        combined.save(&results)?;
    }
    if !results.exists() {
        bail!(
            "no results in {} (run hvacrl train --run {} first)",
            results.display(),
            a.run
        );
    }
    let inputs = ReportInputs::load(&results)?;
    let summary = write_report(&inputs, &dir.join("report"))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_table(&inputs);
        println!("report written to {}", dir.join("report").display());
    }
    Ok(())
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
