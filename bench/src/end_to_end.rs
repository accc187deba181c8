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
    pub transitions_per_s: f64,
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

/// Run every end-to-end point of `steps` transitions with `envs` environments per worker;
/// `on_point` sees each as it is measured. The runs' files go under `[data] output_dir`
/// and are removed.
pub fn end_to_end(
    ctx: &Context,
    cfg: &Config,
    steps: u64,
    envs: u32,
    on_point: &mut dyn FnMut(&EndToEnd),
) -> Result<Vec<EndToEnd>> {
    let mut e2e = Vec::new();
    let record = ctx.record(cfg)?;
    let library = Arc::new(DayLibrary::build(&record, cfg)?);
    let mut run_cfg = cfg.clone();
    // Take into the replay only: the learner's updates would set the pace.
    run_cfg.dqn.learning_starts = steps + 1;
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
    for (algo, head, masks) in variants {
        let mut run_cfg = run_cfg.clone();
        run_cfg.dqn.head = head;
        // Decomposed targets need the factored head (the config refuses them with the
        // joint one, in the workers too).
        run_cfg.dqn.decomposed &= head == hvacrl_config::QHead::Factored;
        for processes in [true, false] {
            for n in bp::publisher_counts() {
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
                let p = EndToEnd {
                    algo,
                    head: head.name(),
                    mode,
                    workers: n as u32,
                    envs_per_worker: envs,
                    transitions: out.progress.consumed,
                    transitions_per_s: out.progress.consumed as f64 / out.progress.elapsed_s,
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
