//! DQN-family learners trained through the pipeline: one algorithm and seed
//! ([`train_in_pipeline`]), or several seeds side by side, one `hvacrl train` child process
//! each ([`seeds_side_by_side`]), with the table across seeds.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context as _, Result};
use hvacrl_learner::results::CurvePoint;
use hvacrl_learner::session::{checkpoint_path, load_qnetwork};
use serde::{Deserialize, Serialize};

use crate::context::Context;
use crate::interrupt::{Interrupted, Next};
use crate::observe::Observer;

use super::{algo_dir, Algo, Learned, Setup, TrainPlan};

/// Train one DQN-family algorithm and seed through the pipeline (`--workers N`).
#[allow(clippy::too_many_arguments)]
pub(super) fn train_in_pipeline(
    ctx: &Context,
    s: &Setup,
    a: &TrainPlan,
    algo: Algo,
    seed: u64,
    steps: u64,
    dir: &Path,
    monitor: Option<hvacrl_learner::session::Monitor>,
    obs: &dyn Observer,
) -> Result<(Learned, Vec<CurvePoint>)> {
    use crate::launch::{run_id, run_job, Job, Layout, Masks};
    if algo.pg().is_some() {
        bail!(
            "--workers/--one-process/--processes: the pipeline trains masked-dqn and dqn; {} trains in the one-environment loop (drop the pipeline flags for it)",
            algo.name()
        );
    }
    let masks = algo.masked().then(|| Masks {
        source: s.masks.clone(),
        name: s.mask_name,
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
        obs,
        tunnel: a.tunnel.spec(&s.cfg),
        monitor,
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
    obs.say(&format!(
        "{} seed {seed}: {} transitions, {} updates (ratio {:.3}) in {:.1} s: {:.0} transitions/s, {:.0} updates/s; learner {:.1} s updating, {:.1} s idle; {} batches, {} lost, {} refused ({} of another run or schema); {} snapshots ({} skipped); {} restarts; masks: {req} requests, {hits} cache hits, {fb} fallbacks",
        algo.name(),
        p.consumed,
        p.counters.updates,
        p.replay_ratio,
        p.elapsed_s,
        p.consumed as f64 / p.elapsed_s.max(1e-9),
        p.counters.updates as f64 / p.elapsed_s.max(1e-9),
        p.update_s,
        p.idle_s,
        p.batches,
        p.lost_batches,
        p.bad_batches,
        p.foreign_batches,
        p.snapshots,
        p.snapshots_skipped,
        out.restarts
    ));
    let (decisions, acted, plan_s) = out.workers.iter().fold((0, 0, 0.0), |acc, w| {
        (
            acc.0 + w.teacher.decisions,
            acc.1 + w.teacher.acted,
            acc.2 + w.teacher.plan_s,
        )
    });
    if decisions > 0 || p.bad_labels > 0 {
        obs.say(&format!(
            "{} seed {seed}: teacher {:?}: {decisions} decisions ({acted} acted, the rest labels) in {plan_s:.1} s of the workers' time; {} labels kept, {} demonstrations held, {} labelled transitions dropped (bad label); held-out probe {:.1} s",
            algo.name(),
            s.cfg.dqn.teacher,
            p.labels,
            p.demos,
            p.bad_labels,
            p.probe_s
        ));
    }
    let summary = PipelineSummary {
        algo: algo.name(),
        layout: LayoutSummary {
            envs_per_worker: job.layout.envs,
            processes: job.layout.processes,
            workers: job.layout.workers,
        },
        learner: p,
        restarts: out.restarts,
        seed,
        workers: &out.workers,
    };
    let path = job.dir.join(PIPELINE_SUMMARY);
    std::fs::write(&path, serde_json::to_vec_pretty(&summary)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok((Learned::Q(Arc::new(out.net)), out.curves))
}

/// Train one DQN-family algorithm for several seeds at once: one `hvacrl train --seeds S
/// --no-eval` child per seed, each with its own pipeline run id and an equal share of the
/// cores; then a table across seeds.
#[allow(clippy::too_many_arguments)]
pub(super) fn seeds_side_by_side(
    ctx: &Context,
    s: &Setup,
    a: &TrainPlan,
    algo: Algo,
    seeds: &[u64],
    steps: u64,
    dir: &Path,
    obs: &dyn Observer,
) -> Result<Vec<(u64, Learned, Vec<CurvePoint>)>> {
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
        let mut c = crate::supervise::child_command(ctx)?;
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
        obs.say(&format!(
            "{} seed {seed}: pid {}, run id {:?}, log {}",
            algo.name(),
            child.id(),
            crate::launch::run_id(&a.run, algo.name(), seed),
            log_path.display()
        ));
        children.push((seed, child, log_path));
    }
    let bar = obs.progress(&format!("{} seeds", algo.name()), seeds.len() as u64);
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
                    // A child this process started and has not reaped.
                    crate::supervise::signal(child.id(), libc::SIGINT);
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
    bar.finish();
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
    let mut out = Vec::new();
    let mut rows = Vec::new();
    for &seed in seeds {
        let d = algo_dir(dir, algo.name(), seed);
        let (net, _) = load_qnetwork(&checkpoint_path(&d))?;
        let curves: Vec<CurvePoint> = std::fs::read(d.join("train_curve.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        let learner = std::fs::read(d.join(PIPELINE_SUMMARY))
            .ok()
            .and_then(|b| serde_json::from_slice::<PipelineTotals>(&b).ok())
            .map(|t| t.learner);
        rows.push(SeedRow::new(seed, learner.as_ref(), &curves));
        out.push((seed, Learned::Q(Arc::new(net)), curves));
    }
    obs.result(&SeedsSideBySide::new(algo, rows).table());
    Ok(out)
}

/// A pipeline run's summary beside its checkpoint (`<algo>-s<seed>/pipeline.json`).
const PIPELINE_SUMMARY: &str = "pipeline.json";

/// What `pipeline.json` holds (keys in alphabetical order, as the file always had them).
#[derive(Serialize)]
struct PipelineSummary<'a> {
    algo: &'a str,
    layout: LayoutSummary,
    learner: &'a hvacrl_pipeline::LearnerProgress,
    restarts: u32,
    seed: u64,
    workers: &'a [hvacrl_pipeline::WorkerReport],
}

#[derive(Serialize)]
struct LayoutSummary {
    envs_per_worker: u32,
    processes: bool,
    workers: u32,
}

/// The part of `pipeline.json` read back for the seeds-side-by-side table.
#[derive(Deserialize)]
struct PipelineTotals {
    learner: LearnerTotals,
}

/// A pipeline learner's totals.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
pub struct LearnerTotals {
    /// Transitions taken from the workers.
    pub consumed: u64,
    /// Gradient updates.
    pub updates: u64,
    /// Wall-clock seconds.
    pub elapsed_s: f64,
}

/// One seed of an algorithm trained side by side with others.
#[derive(Clone, Debug, PartialEq)]
pub struct SeedRow {
    pub seed: u64,
    /// The learner's totals (`None`: its `pipeline.json` is missing or unreadable).
    pub learner: Option<LearnerTotals>,
    /// Mean reward of its last five training episodes (0 without any).
    pub last5_reward: f64,
}

impl SeedRow {
    /// The row of `seed` from its learner's totals and its training curve.
    pub fn new(seed: u64, learner: Option<&LearnerTotals>, curves: &[CurvePoint]) -> SeedRow {
        let last: Vec<f64> = curves
            .iter()
            .rev()
            .take(5)
            .map(|c| c.episode_reward)
            .collect();
        SeedRow {
            seed,
            learner: learner.copied(),
            last5_reward: last.iter().sum::<f64>() / last.len().max(1) as f64,
        }
    }
}

/// The seeds of one algorithm side by side, and the spread over them.
#[derive(Clone, Debug, PartialEq)]
pub struct SeedsSideBySide {
    pub algo: Algo,
    pub rows: Vec<SeedRow>,
    /// Mean over seeds of the last-five-episodes reward.
    pub mean: f64,
    /// Its sample standard deviation over seeds (0 for one seed).
    pub sd: f64,
}

impl SeedsSideBySide {
    pub fn new(algo: Algo, rows: Vec<SeedRow>) -> SeedsSideBySide {
        let finals: Vec<f64> = rows.iter().map(|r| r.last5_reward).collect();
        let n = finals.len() as f64;
        let mean = finals.iter().sum::<f64>() / n;
        let sd =
            (finals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
        SeedsSideBySide {
            algo,
            rows,
            mean,
            sd,
        }
    }

    /// The table `hvacrl train` prints.
    pub fn table(&self) -> String {
        let mut t = format!(
            "{:<12} {:>6} {:>12} {:>10} {:>12} {:>10} {:>16}",
            "algorithm",
            "seed",
            "transitions",
            "updates",
            "transit./s",
            "wall s",
            "last 5 days rew."
        );
        for r in &self.rows {
            let (consumed, updates, elapsed) = r
                .learner
                .map_or((0, 0, f64::NAN), |l| (l.consumed, l.updates, l.elapsed_s));
            t += &format!(
                "\n{:<12} {:>6} {:>12} {:>10} {:>12.0} {:>10.1} {:>16.1}",
                self.algo.name(),
                r.seed,
                consumed,
                updates,
                consumed as f64 / elapsed,
                elapsed,
                r.last5_reward
            );
        }
        t += &format!(
            "\n{:<12} {:>6} {:>66}",
            self.algo.name(),
            "mean",
            format!("{:.1} ± {:.1} (sd over seeds)", self.mean, self.sd)
        );
        t
    }
}
