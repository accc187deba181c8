//! `hvacrl bench pipeline`'s end-to-end rows: the whole training pipeline
//! ([`hvacrl_run::launch`]) with real simulator workers, in one process and as processes,
//! for 1..N workers, plain and masked DQN, both Q-heads; the learner only takes transitions
//! into the replay (its updates would set the pace).

use std::sync::Arc;

use anyhow::{Context as _, Result};
use hvacrl_config::Config;
use hvacrl_run::Context;
use hvacrl_sim::episode::DayLibrary;

use crate::pipeline as bp;

/// One end-to-end point of `bench pipeline`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EndToEnd {
    /// `dqn` (every action allowed, no mask service) or `masked-dqn` (kNN masks from the
    /// mask service).
    pub algo: &'static str,
    /// The Q-network's head: `joint` (16,384 outputs) or `factored` (30).
    pub head: &'static str,
    pub mode: &'static str,
    pub workers: u32,
    pub envs_per_worker: u32,
    pub transitions: u64,
    /// Transitions over the whole run, from the learner's start (the workers' start-up
    /// included).
    pub transitions_per_s: f64,
    /// Transitions after the first batch over the time after it: the steady rate, without
    /// the start-up (processes load the record and build their environments first).
    pub steady_transitions_per_s: f64,
    /// Seconds from the learner's start to its first batch.
    pub startup_s: f64,
    /// The learner's run, and its time taking batches into the replay (checks, copies).
    pub elapsed_s: f64,
    pub learner_take_s: f64,
    /// The learner's time publishing snapshots, and the workers' taking them (decoding,
    /// and the wait for the first): a cost per second of the run, not per transition.
    pub learner_snapshot_s: f64,
    pub worker_snapshot_s: f64,
    /// Where the workers' and the learner's time went, by stage, over the whole run.
    pub stages: hvacrl_pipeline::StageShares,
    /// Σ worker time in the transport's send / Σ worker busy time (not waiting).
    pub transport_share_of_worker_cpu: f64,
    /// Worker time shares: simulator, masks, acting, sending, waiting on a full queue.
    pub worker_sim_s: f64,
    pub worker_act_s: f64,
    pub worker_mask_s: f64,
    pub worker_send_s: f64,
    pub worker_wait_s: f64,
    pub worker_busy_s: f64,
    pub lost_batches: u64,
}

/// Which end-to-end points to measure (every one by default).
#[derive(Clone, Debug, Default)]
pub struct Points {
    /// `dqn`, `masked-dqn` (empty: both).
    pub algos: Vec<String>,
    /// `joint`, `factored` (empty: both).
    pub heads: Vec<hvacrl_config::QHead>,
    /// Processes (`true`) and one process (`false`) (empty: both).
    pub processes: Vec<bool>,
    /// Worker counts (empty: 1, 2, 4, … up to the cores).
    pub workers: Vec<usize>,
}

impl Points {
    fn wants<T: PartialEq>(list: &[T], x: &T) -> bool {
        list.is_empty() || list.contains(x)
    }
}

/// Run the end-to-end points `points` selects, `steps` transitions each (a tenth of that
/// with the joint head) with `envs` environments per worker; `on_point` sees each as it is measured. The runs' files go
/// under `[data] output_dir` and are removed.
pub fn end_to_end(
    ctx: &Context,
    cfg: &Config,
    steps: u64,
    envs: u32,
    points: &Points,
    on_point: &mut dyn FnMut(&EndToEnd),
) -> Result<Vec<EndToEnd>> {
    let mut e2e = Vec::new();
    let record = ctx.record(cfg)?;
    let library = Arc::new(DayLibrary::build(&record, cfg)?);
    let mut run_cfg = cfg.clone();
    // Every mode and head acts greedily on every step after the first (ε = 0), so the
    // rows compare the same work: with the default schedule ε depends on the
    // transitions the learner has taken when a worker acts, which differs by mode.
    run_cfg.dqn.exploration_fraction = 0.0;
    run_cfg.dqn.exploration_final_eps = 0.0;
    // The transport and the workers' acting, untaught: the teacher's planning (3-4 ms a
    // decision) would set the pace.
    run_cfg.dqn.teacher = hvacrl_config::Teacher::None;
    let knn: Arc<dyn hvacrl_mask::source::MaskSource> =
        Arc::new(hvacrl_mask::factory::knn_source(cfg, &record)?);
    let masked = hvacrl_run::launch::Masks {
        source: knn.clone(),
        name: hvacrl_config::MaskSourceName::Knn,
        cache: None,
        knn,
    };
    let variants = [
        ("dqn", hvacrl_config::QHead::Joint, None),
        (
            "masked-dqn",
            hvacrl_config::QHead::Joint,
            Some(masked.clone()),
        ),
        ("dqn", hvacrl_config::QHead::Factored, None),
        ("masked-dqn", hvacrl_config::QHead::Factored, Some(masked)),
    ];
    let workers = if points.workers.is_empty() {
        bp::publisher_counts()
    } else {
        points.workers.clone()
    };
    for (algo, head, masks) in variants {
        if !Points::wants(&points.algos, &algo.to_string()) || !Points::wants(&points.heads, &head)
        {
            continue;
        }
        let mut run_cfg = run_cfg.clone();
        run_cfg.dqn.head = head;
        // The joint head acts 25 times slower: a tenth of the steps measures it as well.
        let steps = match head {
            hvacrl_config::QHead::Joint => (steps / 10).max(1),
            hvacrl_config::QHead::Factored => steps,
        };
        // Take into the replay only: the learner's updates would set the pace.
        run_cfg.dqn.learning_starts = steps + 1;
        // Decomposed targets need the factored head (the config refuses them with the
        // joint one, in the workers too).
        run_cfg.dqn.decomposed &= head == hvacrl_config::QHead::Factored;
        for processes in [true, false] {
            if !Points::wants(&points.processes, &processes) {
                continue;
            }
            for &n in &workers {
                let mode = if processes {
                    "processes"
                } else {
                    "one-process"
                };
                let run = format!(
                    "bench-pipeline-{}-{algo}-{}-{mode}-{n}",
                    std::process::id(),
                    head.name()
                );
                let dir = std::path::Path::new(&cfg.data.output_dir).join(&run);
                // Worker processes read their configuration from files: hand them
                // this benchmark's (head, ε, no learning) as a whole file.
                std::fs::create_dir_all(&cfg.data.output_dir)?;
                let cfg_file =
                    std::path::Path::new(&cfg.data.output_dir).join(format!("{run}.toml"));
                std::fs::write(&cfg_file, run_cfg.to_toml_string())
                    .with_context(|| format!("writing {}", cfg_file.display()))?;
                let child_ctx = Context::new(
                    Some(cfg_file.clone()),
                    ctx.data_dir().map(|p| p.to_path_buf()),
                    ctx.task().map(str::to_string),
                )
                .with_mask_source(ctx.mask_source());
                let job = hvacrl_run::launch::Job {
                    ctx: &child_ctx,
                    cfg: &run_cfg,
                    library: &library,
                    masks: masks.clone(),
                    norm: hvacrl_learner::dqn::Normalizer::identity(),
                    algo: algo.into(),
                    seed: 0,
                    steps,
                    dir: dir.clone(),
                    run_id: run.clone(),
                    layout: hvacrl_run::launch::Layout {
                        workers: n as u32,
                        remote: 0,
                        envs,
                        processes,
                    },
                    checkpoint_every: 0,
                    resume: false,
                    obs: &hvacrl_run::observe::Silent,
                    tunnel: Default::default(),
                    monitor: None,
                };
                let out = hvacrl_run::launch::run_job(&job);
                let _ = std::fs::remove_file(&cfg_file);
                let out = out?;
                let _ = std::fs::remove_dir_all(&dir);
                let w = &out.workers;
                let sum = |f: &dyn Fn(&hvacrl_pipeline::WorkerReport) -> f64| {
                    w.iter().map(f).sum::<f64>()
                };
                let busy = sum(&|r| r.total_s - r.wait_s - r.snapshot_s);
                let pr = &out.progress;
                let startup = pr.first_batch_s.unwrap_or(0.0);
                // The first batch's transitions arrived at `startup`: the steady rate counts
                // the rest over the rest of the run.
                let first = (envs as u64 * run_cfg.pipeline.batch_steps as u64).min(pr.consumed);
                let steady = (pr.consumed - first) as f64 / (pr.elapsed_s - startup).max(1e-9);
                let p = EndToEnd {
                    algo,
                    head: head.name(),
                    mode,
                    workers: n as u32,
                    envs_per_worker: envs,
                    transitions: out.progress.consumed,
                    transitions_per_s: out.progress.consumed as f64 / out.progress.elapsed_s,
                    steady_transitions_per_s: steady,
                    startup_s: startup,
                    elapsed_s: pr.elapsed_s,
                    learner_take_s: pr.replay_s,
                    learner_snapshot_s: pr.snapshot_s,
                    worker_snapshot_s: sum(&|r| r.snapshot_s),
                    stages: hvacrl_pipeline::StageShares::between(
                        &Default::default(),
                        &hvacrl_pipeline::StageClock::of(pr),
                    ),
                    transport_share_of_worker_cpu: sum(&|r| r.send_s) / busy.max(1e-9),
                    worker_sim_s: sum(&|r| r.sim_s),
                    worker_act_s: sum(&|r| r.act_s),
                    worker_mask_s: sum(&|r| r.mask_s),
                    worker_send_s: sum(&|r| r.send_s),
                    worker_wait_s: sum(&|r| r.wait_s),
                    worker_busy_s: busy,
                    lost_batches: out.progress.lost_batches,
                };
                on_point(&p);
                e2e.push(p);
            }
        }
    }
    Ok(e2e)
}
