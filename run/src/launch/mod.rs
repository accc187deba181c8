//! Launching the training pipeline (`hvacrl_pipeline`): N simulator workers, a mask service
//! and one learner, as threads, processes or remote workers.
//!
//! - **One process** (`--one-process`, the default on ≤ 2 cores): the mask service, N
//!   worker threads and the learner in this process, connected by crossbeam channels.
//! - **Processes** (`--processes`): this process runs the learner and supervises one
//!   `hvacrl mask-service` and N `hvacrl sim-worker` children over iceoryx2 shared memory
//!   ([`crate::supervise`]). A child that dies is logged and restarted; children die with
//!   this process (`PR_SET_PDEATHSIG`), so `kill -9` of the learner leaves nothing running,
//!   and `--resume` continues from the replay file and the newest checkpoint.
//! - **Remote workers** (`hvacrl workers`, [`run_remote_workers`]): workers on another host
//!   than the learner, through a tunnel.
//!
//! Both local modes report the same progress (transitions/s, updates/s, episode reward, mask
//! cache hits, CPU per process) to the caller's [`Observer`] and append it once a second to
//! `<dir>/progress.jsonl`.

pub(crate) mod layout;
mod monitor;
mod processes;
mod threads;
mod workers;

pub use layout::{Layout, LayoutRequest};
pub use workers::{run_remote_workers, run_sim_worker, RemoteWorkersSpec, SimWorkerSpec};

use monitor::Monitor;
use processes::run_processes;
use threads::run_threads;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context as _, Result};
use hvacrl_config::Config;
use hvacrl_learner::dqn::{Normalizer, QNetwork};
use hvacrl_learner::results::CurvePoint;
use hvacrl_learner::session::TrainSpec;
use hvacrl_mask::cache::MaskCache;
use hvacrl_mask::client::Fallback;
use hvacrl_mask::source::MaskSource;
use hvacrl_pipeline::check::BatchRules;
use hvacrl_pipeline::ipc::IpcLimits;
use hvacrl_pipeline::{LearnerProgress, LearnerSpec, WorkerReport, WorkerSpec};
use hvacrl_sim::episode::DayLibrary;
use hvacrl_tunnel::TunnelSpec;

use crate::context::Context;
use crate::observe::Observer;
use crate::supervise::Launch;

/// Where a tunnel meets its peers, as asked for (over `[tunnel]` of the config).
#[derive(Clone, Debug, Default)]
pub struct TunnelRequest {
    /// Zenoh endpoints to listen on.
    pub listen: Vec<String>,
    /// Zenoh endpoints of peers to connect to.
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5) to start from.
    pub zenoh_config: Option<PathBuf>,
    /// This host's TLS directory (`hvacrl tunnel certs`).
    pub tls: Option<PathBuf>,
    /// Allow plaintext endpoints off the loopback.
    pub insecure: bool,
}

impl TunnelRequest {
    /// Whether anything was asked for.
    pub fn is_empty(&self) -> bool {
        self.listen.is_empty()
            && self.connect.is_empty()
            && self.zenoh_config.is_none()
            && self.tls.is_none()
            && !self.insecure
    }

    /// The request, or the config's `[tunnel]` where it does not say where to meet.
    pub fn spec(&self, cfg: &Config) -> TunnelSpec {
        let t = &cfg.tunnel;
        let flagged = !self.listen.is_empty() || !self.connect.is_empty();
        TunnelSpec {
            listen: if flagged {
                self.listen.clone()
            } else {
                t.listen.clone()
            },
            connect: if flagged {
                self.connect.clone()
            } else {
                t.connect.clone()
            },
            zenoh_config: self
                .zenoh_config
                .clone()
                .or_else(|| (!t.zenoh_config.is_empty()).then(|| PathBuf::from(&t.zenoh_config))),
            tls: self
                .tls
                .clone()
                .or_else(|| (!t.tls.is_empty()).then(|| PathBuf::from(&t.tls))),
            insecure: self.insecure || t.insecure,
        }
    }
}

/// The masks a masked run's service answers with.
#[derive(Clone)]
pub struct Masks {
    pub source: Arc<dyn MaskSource>,
    pub name: hvacrl_config::MaskSourceName,
    pub cache: Option<Arc<MaskCache>>,
    /// The kNN source, for `fallback = "knn"`.
    pub knn: Arc<dyn MaskSource>,
}

/// One pipeline run: one algorithm, one seed.
pub struct Job<'a> {
    pub ctx: &'a Context,
    pub cfg: &'a Config,
    pub library: &'a Arc<DayLibrary>,
    /// `None`: plain DQN (every action allowed, no mask service).
    pub masks: Option<Masks>,
    pub norm: Normalizer,
    pub algo: String,
    pub seed: u64,
    pub steps: u64,
    pub dir: PathBuf,
    /// The iceoryx2 run id (service names).
    pub run_id: String,
    pub layout: Layout,
    pub checkpoint_every: u64,
    pub resume: bool,
    /// Who watches it.
    pub obs: &'a dyn Observer,
    /// Where the tunnel for remote workers meets them (`layout.remote > 0`).
    pub tunnel: hvacrl_tunnel::TunnelSpec,
    /// Score the policy on the held-out days while it trains (`None`: never).
    pub monitor: Option<hvacrl_learner::session::Monitor>,
}

/// What a pipeline run gives back.
pub struct JobOutcome {
    pub net: QNetwork,
    pub curves: Vec<CurvePoint>,
    pub progress: LearnerProgress,
    pub workers: Vec<WorkerReport>,
    pub restarts: u32,
}

/// The iceoryx2 run id of an algorithm and seed of a run: distinct for every pipeline
/// that may run side by side.
pub fn run_id(run: &str, algo: &str, seed: u64) -> String {
    format!("{run}-{algo}-s{seed}")
}

/// The limits every process of a run on this host opens its services with.
pub fn limits_for(cfg: &Config, l: &Layout) -> IpcLimits {
    let all = (l.workers + l.remote).max(1) as usize;
    IpcLimits {
        max_workers: all + 2,
        queue_batches: cfg.pipeline.queue_batches as usize * all,
        max_batch: (l.envs * cfg.pipeline.batch_steps) as usize,
        snapshot_bytes: snapshot_bytes(cfg),
        window_batches: cfg.tunnel.window_batches as usize,
    }
}

fn snapshot_bytes(cfg: &Config) -> usize {
    let hidden: Vec<usize> = cfg.dqn.hidden.iter().map(|&h| h as usize).collect();
    hvacrl_pipeline::snapshot::snapshot_len_for(&hidden, cfg.dqn.head)
}

pub(super) fn worker_spec(
    cfg: &Config,
    job_run: &str,
    seed: u64,
    steps: u64,
    l: &Layout,
    w: u32,
    g: u32,
) -> WorkerSpec {
    WorkerSpec {
        run: job_run.to_string(),
        run_tag: hvacrl_schema::run_tag(job_run),
        worker_id: w,
        generation: g,
        envs: l.envs as usize,
        seed,
        total_timesteps: steps,
        batch_steps: cfg.pipeline.batch_steps as usize,
        lockstep: cfg.pipeline.lockstep,
        hidden: cfg.dqn.hidden.iter().map(|&h| h as usize).collect(),
        head: cfg.dqn.head,
        max_requests: cfg.mask_service.max_requests_per_client.max(1) as usize,
        stall_timeout: Duration::from_secs_f64(cfg.pipeline.stall_timeout_s),
    }
}

/// What the learner of `job` takes from its workers, local and remote: this build's
/// schema, the run's tag, worker indices below the layout's, batches of at most the
/// workers' size, rewards within the task's bounds on the job's days.
fn batch_rules(cfg: &Config, job: &Job<'_>) -> Result<BatchRules> {
    let env = hvacrl_sim::env::Env::new(cfg, job.library.clone())?;
    Ok(BatchRules {
        fingerprint: hvacrl_schema::schema_fingerprint(),
        run_tag: hvacrl_schema::run_tag(&job.run_id),
        workers: job.layout.workers + job.layout.remote,
        max_batch: limits_for(cfg, &job.layout).max_batch,
        // Rounded down, so that no reward the simulator gives falls below it as f32.
        reward_floor: (env.reward_floor() as f32).next_down(),
    })
}

/// Run one pipeline job to its end.
pub fn run_job(job: &Job<'_>) -> Result<JobOutcome> {
    let cfg = job.cfg;
    let lspec = LearnerSpec {
        train: TrainSpec {
            algo: job.algo.clone(),
            seed: job.seed,
            total_timesteps: job.steps,
            dir: job.dir.clone(),
            checkpoint_every: job.checkpoint_every,
            resume: job.resume,
            // The pipeline learner has its own stop flag (`run_learner`'s `stop`).
            stop: None,
            monitor: Default::default(),
        },
        rules: batch_rules(cfg, job)?,
        replay_ratio: cfg.pipeline.replay_ratio,
        snapshot_interval: Duration::from_millis(cfg.pipeline.snapshot_interval_ms),
        lockstep: cfg.pipeline.lockstep,
        stall_timeout: Duration::from_secs_f64(cfg.pipeline.stall_timeout_s),
    };
    if job.layout.workers + job.layout.remote == 0 {
        bail!("--workers 0: a run needs workers here or on other hosts (--remote-workers K)");
    }
    std::fs::create_dir_all(&job.dir).with_context(|| format!("creating {}", job.dir.display()))?;
    job.obs.say(&format!(
        "{} seed {}: pipeline {} with {} worker(s){} × {} environments, replay ratio {}, run id {:?}",
        job.algo,
        job.seed,
        job.layout.name(),
        job.layout.workers,
        match job.layout.remote {
            0 => String::new(),
            k => format!(" here and {k} on other hosts"),
        },
        job.layout.envs,
        cfg.pipeline.replay_ratio,
        job.run_id
    ));
    let mut monitor = Monitor::new(job)?;
    if job.layout.processes {
        run_processes(job, &lspec, &mut monitor)
    } else {
        run_threads(job, &lspec, &mut monitor)
    }
}

pub(super) fn fallback(cfg: &Config, masks: &Masks) -> Result<Fallback> {
    Ok(Fallback::from_policy(
        cfg.mask_service.fallback,
        Some(masks.knn.clone()),
    )?)
}

/// The outcome of a run that took all its transitions (an error otherwise).
pub(super) fn finished(
    job: &Job<'_>,
    out: hvacrl_pipeline::LearnerOutcome,
    workers: Vec<WorkerReport>,
    restarts: u32,
) -> Result<JobOutcome> {
    if out.progress.consumed < job.steps {
        if crate::interrupt::requested() {
            return Err(crate::interrupt::Interrupted {
                what: format!("{} seed {}", job.algo, job.seed),
                env_steps: Some(out.progress.consumed),
                total: job.steps,
                next: crate::interrupt::Next::Resume,
            }
            .into());
        }
        bail!(
            "the run stopped at {} of {} transitions",
            out.progress.consumed,
            job.steps
        );
    }
    Ok(JobOutcome {
        net: out.net,
        curves: out.curves,
        progress: out.progress,
        workers,
        restarts,
    })
}

impl Job<'_> {
    /// The learner's held-out probe ([`Job::monitor`]), on this process's days and masks.
    fn probe(&self) -> Result<Option<hvacrl_pipeline::probe::HeldoutProbe>> {
        let Some(m) = self.monitor.clone().filter(|m| m.eval_every > 0) else {
            return Ok(None);
        };
        let env = hvacrl_sim::env::Env::new(self.cfg, self.library.clone())?;
        let source: Arc<dyn MaskSource> = match &self.masks {
            Some(m) => m.source.clone(),
            None => Arc::new(hvacrl_mask::source::FullSource),
        };
        Ok(Some(hvacrl_pipeline::probe::HeldoutProbe::new(
            m, env, source,
        )))
    }

    fn launch(&self) -> Launch<'_> {
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        Launch {
            ctx: self.ctx,
            run_id: &self.run_id,
            dir: &self.dir,
            workers: self.layout.workers + self.layout.remote,
            envs: self.layout.envs,
            seed: self.seed,
            steps: self.steps,
            full_masks: self.masks.is_none(),
            remote_window: None,
            threads: (cores / (self.layout.workers as usize + 1)).max(1),
            first_generation: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learner_progress_json_keeps_its_flat_keys() {
        let json = serde_json::to_string(&LearnerProgress::default()).expect("serialises");
        assert!(
            json.starts_with(
                "{\"consumed\":0,\"total\":0,\"updates\":0,\"episodes\":0,\
                 \"last_episode_reward\":0.0,\"epsilon\":0.0,\"loss\":0.0,\"mean_q\":0.0,\
                 \"batches\":0,"
            ),
            "{json}"
        );
    }

    #[test]
    fn flags_replace_the_config_endpoints() {
        let mut cfg = Config::defaults();
        cfg.tunnel.connect = vec!["tcp/10.0.0.1:7447".into()];
        let none = TunnelRequest::default();
        assert_eq!(
            none.spec(&cfg).connect,
            vec!["tcp/10.0.0.1:7447".to_string()]
        );
        let flags = TunnelRequest {
            listen: vec!["0.0.0.0:7447".into()],
            ..TunnelRequest::default()
        };
        let s = flags.spec(&cfg);
        assert_eq!(s.listen, vec!["0.0.0.0:7447".to_string()]);
        assert!(s.connect.is_empty());
        assert_eq!(
            crate::supervise::tunnel_args(&s),
            vec!["--listen".to_string(), "0.0.0.0:7447".to_string()]
        );
    }

    #[test]
    fn a_layout_is_one_process_on_two_cores_unless_asked_otherwise() {
        let cfg = Config::defaults();
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let auto = Layout::resolve(&cfg, &LayoutRequest::default());
        assert_eq!(auto.processes, cores > 2);
        assert_eq!(auto.workers, cfg.pipeline.workers);
        let remote = LayoutRequest {
            one_process: true,
            remote_workers: Some(2),
            ..LayoutRequest::default()
        };
        let l = Layout::resolve(&cfg, &remote);
        assert!(l.processes, "remote workers need processes");
        assert_eq!(l.remote, 2);
        assert!(remote.wanted() && !LayoutRequest::default().wanted());
        // Services are sized for every worker of the run, here and elsewhere.
        let lim = limits_for(&cfg, &l);
        assert_eq!(lim.max_workers, (l.workers + 2) as usize + 2);
    }

    #[test]
    fn run_ids_are_distinct_per_algorithm_and_seed() {
        assert_eq!(run_id("main", "masked-dqn", 3), "main-masked-dqn-s3");
        assert_ne!(run_id("main", "dqn", 0), run_id("main", "dqn", 1));
    }
}
