//! `hvacrl train --workers N`: the training pipeline, and `hvacrl sim-worker`, its worker
//! process.
//!
//! - **One process** (`--one-process`, the default on ≤ 2 cores): the mask service, N
//!   worker threads and the learner in this process, connected by crossbeam channels.
//! - **Processes** (`--processes`): this process runs the learner and supervises one
//!   `hvacrl mask-service` and N `hvacrl sim-worker` children over iceoryx2 shared memory.
//!   A child that dies is logged and restarted; children die with this process
//!   (`PR_SET_PDEATHSIG`), so `kill -9` of the learner leaves nothing running, and
//!   `--resume` continues from the replay file and the newest checkpoint.
//!
//! Both modes show the same live display (transitions/s, updates/s, episode reward, mask
//! cache hits, CPU per process) and append it once a second to `<dir>/progress.jsonl`.

use std::io::{IsTerminal, Write as _};
use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use clap::Args;
use hvacrl_config::{Config, PipelineMode};
use hvacrl_learner::dqn::{Normalizer, QNetwork};
use hvacrl_learner::pipeline::ipc::{
    IpcLimits, IpcPolicyPublisher, IpcPolicySubscriber, IpcTransitionReceiver, IpcTransitionSender,
};
use hvacrl_learner::pipeline::transport::{transition_channel, PolicyCell};
use hvacrl_learner::pipeline::{
    run_learner, run_worker, LearnerProgress, LearnerSpec, WorkerReport, WorkerSpec,
};
use hvacrl_learner::results::CurvePoint;
use hvacrl_learner::train::TrainSpec;
use hvacrl_mask::cache::MaskCache;
use hvacrl_mask::client::{Fallback, MaskClient};
use hvacrl_mask::service::ipc::{cleanup_dead_nodes, IpcClient};
use hvacrl_mask::service::thread::ThreadService;
use hvacrl_mask::service::{Service, ServiceSettings};
use hvacrl_mask::source::MaskSource;
use hvacrl_sim::episode::DayLibrary;
use indicatif::ProgressBar;
use serde::Serialize;

use crate::context::Context;

/// Pipeline flags of `hvacrl train`.
#[derive(Args, Debug, Clone, Default)]
pub struct PipelineArgs {
    /// Train through the pipeline with N simulator workers (masked DQN and DQN)
    /// [default: `[pipeline] workers` when --one-process or --processes is given; 0 only
    /// with --remote-workers].
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=1024))]
    pub workers: Option<u32>,
    /// Environments per worker [default: `[pipeline] envs_per_worker`].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub envs_per_worker: Option<u32>,
    /// Workers and mask service as threads of this process (crossbeam channels).
    #[arg(long, conflicts_with = "processes")]
    pub one_process: bool,
    /// Workers and mask service as processes (iceoryx2 shared memory).
    #[arg(long)]
    pub processes: bool,
    /// Also take transitions from K workers on other hosts (`hvacrl workers --first N`),
    /// through a tunnel this run starts (--listen / --connect, or `[tunnel]`); implies
    /// --processes. Their indices follow the local workers'.
    #[arg(long, value_name = "K", value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub remote_workers: Option<u32>,
    #[command(flatten)]
    pub tunnel: crate::commands::tunnel::TunnelFlags,
}

impl PipelineArgs {
    /// Whether the pipeline was asked for.
    pub fn wanted(&self) -> bool {
        self.workers.is_some()
            || self.envs_per_worker.is_some()
            || self.one_process
            || self.processes
            || self.remote_workers.is_some()
    }
}

/// How one pipeline run is laid out.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Workers started on this host.
    pub workers: u32,
    /// Workers on other hosts (indices `workers..workers + remote`).
    pub remote: u32,
    pub envs: u32,
    pub processes: bool,
}

impl Layout {
    /// Flags over config; `auto` means one process on ≤ 2 cores.
    pub fn resolve(cfg: &Config, a: &PipelineArgs) -> Layout {
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let processes = if a.processes || a.remote_workers.is_some() {
            true
        } else if a.one_process {
            false
        } else {
            match cfg.pipeline.mode {
                PipelineMode::Auto => cores > 2,
                PipelineMode::OneProcess => false,
                PipelineMode::Processes => true,
            }
        };
        Layout {
            workers: a.workers.unwrap_or(cfg.pipeline.workers),
            remote: a.remote_workers.unwrap_or(0),
            envs: a.envs_per_worker.unwrap_or(cfg.pipeline.envs_per_worker),
            processes,
        }
    }

    fn name(&self) -> &'static str {
        if self.processes {
            "processes (iceoryx2)"
        } else {
            "one process (crossbeam)"
        }
    }
}

/// The masks a masked run's service answers with.
#[derive(Clone)]
pub struct Masks {
    pub source: Arc<dyn MaskSource>,
    pub name: String,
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
    pub quiet: bool,
    /// Where the tunnel for remote workers meets them (`layout.remote > 0`).
    pub tunnel: hvacrl_tunnel::TunnelSpec,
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
pub(crate) fn limits_for(cfg: &Config, l: &Layout) -> IpcLimits {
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
    hvacrl_learner::pipeline::snapshot::snapshot_len_for(&hidden, cfg.dqn.head)
}

fn worker_spec(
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
        run_tag: hvacrl_schema::run_tag(&job.run_id),
        replay_ratio: cfg.pipeline.replay_ratio,
        snapshot_interval: Duration::from_millis(cfg.pipeline.snapshot_interval_ms),
        lockstep: cfg.pipeline.lockstep,
        stall_timeout: Duration::from_secs_f64(cfg.pipeline.stall_timeout_s),
    };
    if job.layout.workers + job.layout.remote == 0 {
        bail!("--workers 0: a run needs workers here or on other hosts (--remote-workers K)");
    }
    std::fs::create_dir_all(&job.dir).with_context(|| format!("creating {}", job.dir.display()))?;
    eprintln!(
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
    );
    let mut monitor = Monitor::new(job)?;
    if job.layout.processes {
        run_processes(job, &lspec, &mut monitor)
    } else {
        run_threads(job, &lspec, &mut monitor)
    }
}

fn fallback(cfg: &Config, masks: &Masks) -> Result<Fallback> {
    Ok(Fallback::from_policy(
        cfg.mask_service.fallback,
        Some(masks.knn.clone()),
    )?)
}

fn run_threads(job: &Job<'_>, lspec: &LearnerSpec, monitor: &mut Monitor) -> Result<JobOutcome> {
    let cfg = job.cfg;
    let l = &job.layout;
    let settings = ServiceSettings::from_config(&cfg.mask_service);
    let service = job.masks.as_ref().map(|m| {
        ThreadService::spawn(Service::new(
            m.source.clone(),
            &m.name,
            m.cache.clone(),
            settings.clone(),
        ))
    });
    let fb = job.masks.as_ref().map(|m| fallback(cfg, m)).transpose()?;
    let (tx, mut rx) = transition_channel(cfg.pipeline.queue_batches as usize * l.workers as usize);
    let mut cell = PolicyCell::new();
    let stop = AtomicBool::new(false);
    let worker_error: Mutex<Option<String>> = Mutex::new(None);
    let (learned, reports) = std::thread::scope(|scope| {
        let mut handles = Vec::new();
        for w in 0..l.workers {
            let mut tx = tx.clone();
            let mut sub = cell.clone();
            let connector = service.as_ref().map(|s| s.connector());
            let fb = fb.clone();
            let spec = worker_spec(cfg, &job.run_id, job.seed, job.steps, l, w, 0);
            let (stop, worker_error) = (&stop, &worker_error);
            let library = job.library.clone();
            handles.push(scope.spawn(move || {
                let client = connector.zip(fb).map(|(c, fb)| c.client(fb));
                let r = run_worker(cfg, library, &spec, client, &mut tx, &mut sub, stop);
                if let Err(e) = &r {
                    if let Ok(mut g) = worker_error.lock() {
                        g.get_or_insert_with(|| format!("worker {w}: {e}"));
                    }
                    stop.store(true, Ordering::Relaxed);
                }
                r.ok()
            }));
        }
        drop(tx);
        // A signal (`crate::interrupt`) stops the learner and the workers like an error.
        scope.spawn(|| {
            while !stop.load(Ordering::Relaxed) {
                if crate::interrupt::requested() {
                    stop.store(true, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        let pids = vec![("process".to_string(), std::process::id())];
        let out = run_learner(
            cfg,
            job.norm.clone(),
            lspec,
            &mut rx,
            &mut cell,
            &stop,
            &mut |p| monitor.show(p, &pids, 0),
        );
        stop.store(true, Ordering::Relaxed);
        let reports: Vec<WorkerReport> = handles
            .into_iter()
            .filter_map(|h| h.join().ok().flatten())
            .collect();
        (out, reports)
    });
    if let Some(s) = service {
        let _ = s.shutdown();
    }
    monitor.finish();
    if let Ok(Some(e)) = worker_error.into_inner() {
        bail!("{e}");
    }
    finished(job, learned?, reports, 0)
}

/// The outcome of a run that took all its transitions (an error otherwise).
fn finished(
    job: &Job<'_>,
    out: hvacrl_learner::pipeline::LearnerOutcome,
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

/// `hvacrl` itself, for child processes.
fn exe() -> Result<PathBuf> {
    std::env::current_exe().context("locating the hvacrl executable")
}

/// A child `hvacrl` command with this process's `--config` and `--data`, which dies with
/// this process.
pub(crate) fn child_command(ctx: &Context) -> Result<Command> {
    let mut c = Command::new(exe()?);
    if let Some(f) = ctx.config_file() {
        c.arg("--config").arg(f);
    }
    if let Some(d) = ctx.data_dir() {
        c.arg("--data").arg(d);
    }
    if let Some(t) = ctx.task() {
        c.arg("--task-preset").arg(t);
    }
    // SAFETY: prctl only sets this child's parent-death signal; it allocates nothing and
    // is async-signal-safe, as pre_exec requires.
    unsafe {
        c.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong);
            Ok(())
        });
    }
    Ok(c)
}

struct WorkerProc {
    child: Child,
    generation: u32,
    restarts: u32,
    /// Exited by itself with success (the learner's done flag, or a SIGTERM).
    finished: bool,
}

/// What sim-worker children of a run on this host are started with.
struct Launch<'a> {
    ctx: &'a Context,
    run_id: &'a str,
    dir: &'a Path,
    /// Workers of the whole run (sizes the services).
    workers: u32,
    envs: u32,
    seed: u64,
    steps: u64,
    full_masks: bool,
    /// Workers whose learner is on another host: their window.
    remote_window: Option<u64>,
    /// Cores per worker.
    threads: usize,
    /// Generation of the first start (restarts count on from it).
    first_generation: u32,
}

impl Job<'_> {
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

impl Launch<'_> {
    fn log(&self, w: u32) -> PathBuf {
        self.dir.join(format!("worker-{w}.log"))
    }

    fn spawn(&self, w: u32, generation: u32) -> Result<Child> {
        let log_path = self.log(w);
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let mut c = child_command(self.ctx)?;
        c.args(["sim-worker", "--run", self.run_id])
            .arg("--worker")
            .arg(w.to_string())
            .arg("--workers")
            .arg(self.workers.to_string())
            .arg("--generation")
            .arg(generation.to_string())
            .arg("--seed")
            .arg(self.seed.to_string())
            .arg("--envs")
            .arg(self.envs.to_string())
            .arg("--total")
            .arg(self.steps.to_string())
            .arg("--report")
            .arg(self.dir.join(format!("worker-{w}.json")))
            .env("RAYON_NUM_THREADS", self.threads.to_string())
            .stdout(Stdio::null())
            .stderr(log);
        if self.full_masks {
            c.arg("--full-masks");
        }
        if let Some(n) = self.remote_window {
            c.arg("--remote-window").arg(n.to_string());
        }
        c.spawn().context("starting a sim-worker process")
    }

    fn start(&self, w: u32) -> Result<WorkerProc> {
        Ok(WorkerProc {
            child: self.spawn(w, self.first_generation)?,
            generation: self.first_generation,
            restarts: 0,
            finished: false,
        })
    }

    /// Look after worker `w`: an exit with success means it was told the run is over (or
    /// to stop); a failure is logged and the worker restarted with a new generation, up
    /// to `max_restarts` times.
    fn tend(
        &self,
        p: &mut WorkerProc,
        w: u32,
        max_restarts: u32,
        log: &mut dyn FnMut(&str),
    ) -> Result<()> {
        if p.finished {
            return Ok(());
        }
        let Ok(Some(status)) = p.child.try_wait() else {
            return Ok(());
        };
        if status.success() {
            p.finished = true;
            return Ok(());
        }
        if p.restarts >= max_restarts {
            bail!(
                "worker {w} exited ({status}) after {} restarts ([pipeline] max_restarts = {max_restarts}); see {}",
                p.restarts,
                self.log(w).display()
            );
        }
        p.restarts += 1;
        p.generation += 1;
        let last = last_line(&self.log(w));
        log(&format!(
            "worker {w} (pid {}) exited ({status}){}; restarting it (start {})",
            p.child.id(),
            last.map(|l| format!(": {l}")).unwrap_or_default(),
            p.generation
        ));
        p.child = self.spawn(w, p.generation)?;
        Ok(())
    }
}

fn spawn_mask_service(
    ctx: &Context,
    run_id: &str,
    dir: &Path,
) -> Result<hvacrl_bench::mask_service::ServiceProcess> {
    let mut c = child_command(ctx)?;
    let stats = dir.join("mask-service.json");
    c.args(["mask-service", "--run", run_id])
        .arg("--stats")
        .arg(&stats);
    hvacrl_bench::mask_service::ServiceProcess::spawn(
        c,
        run_id,
        &dir.join("mask-service.log"),
        Some(stats),
        Duration::from_secs(300),
    )
    .map_err(|e| anyhow::anyhow!("starting the mask service: {e}"))
}

/// A child process that is restarted when it dies (the mask service, a tunnel).
trait Restartable {
    fn exited(&mut self) -> Option<std::process::ExitStatus>;
}

impl Restartable for hvacrl_bench::mask_service::ServiceProcess {
    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        hvacrl_bench::mask_service::ServiceProcess::exited(self)
    }
}

impl Restartable for Child {
    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.try_wait().ok().flatten()
    }
}

/// A service child of the supervisor, restarted when it dies.
struct Tended<C> {
    child: C,
    restarts: u32,
    /// Names it in the log, says what its absence means, and where it logs.
    what: &'static str,
    meanwhile: String,
    log_file: PathBuf,
}

impl<C: Restartable> Tended<C> {
    /// Restart it with `start` when it has exited, up to `max_restarts` times in all.
    fn tend(
        &mut self,
        max_restarts: u32,
        log: &mut dyn FnMut(&str),
        start: impl FnOnce() -> Result<C>,
    ) -> Result<()> {
        let Some(status) = self.child.exited() else {
            return Ok(());
        };
        self.restarts += 1;
        log(&format!(
            "{} exited ({status}){}; {}; restarting it",
            self.what,
            last_line(&self.log_file)
                .map(|l| format!(": {l}"))
                .unwrap_or_default(),
            self.meanwhile
        ));
        if self.restarts > max_restarts {
            bail!(
                "{} exited {} times; see {}",
                self.what,
                self.restarts,
                self.log_file.display()
            );
        }
        self.child = start()?;
        Ok(())
    }
}

fn run_processes(job: &Job<'_>, lspec: &LearnerSpec, monitor: &mut Monitor) -> Result<JobOutcome> {
    let cfg = job.cfg;
    let l = &job.layout;
    let cleaned = cleanup_dead_nodes();
    if cleaned > 0 {
        eprintln!("cleaned {cleaned} dead iceoryx2 node(s) left in shared memory by a crashed run");
    }
    let lim = limits_for(cfg, l);
    let tunnel_spec = job.tunnel.clone();
    if l.remote > 0 && tunnel_spec.is_empty() {
        bail!(
            "--remote-workers needs a tunnel: --listen ADDR (e.g. tcp/0.0.0.0:7447) or --connect ADDR, or [tunnel] listen / connect in the config"
        );
    }
    let max_restarts = cfg.pipeline.max_restarts;
    let mut service = match job.masks {
        Some(_) => Some(Tended {
            child: spawn_mask_service(job.ctx, &job.run_id, &job.dir)?,
            restarts: 0,
            what: "the mask service",
            meanwhile: format!(
                "workers fall back to `{:?}` masks until it is back",
                cfg.mask_service.fallback
            ),
            log_file: job.dir.join("mask-service.log"),
        }),
        None => None,
    };
    let launch = job.launch();
    let stop = AtomicBool::new(false);
    // Set by the learner thread once its services exist (a tunnel started before them
    // would mirror them with iceoryx2's defaults).
    let connected = AtomicBool::new(false);
    let latest: Mutex<Option<LearnerProgress>> = Mutex::new(None);
    let mut tunnel: Option<Tended<Child>> = None;
    let mut remote_watch = RemoteWatch::new(l.workers, l.remote);
    let result = std::thread::scope(|scope| -> Result<_> {
        let learner = scope.spawn(|| -> Result<_> {
            let mut rx = IpcTransitionReceiver::connect(&job.run_id, &lim)?;
            if l.remote > 0 {
                rx = rx.with_remote(&job.run_id, &lim)?;
            }
            let mut pol = IpcPolicyPublisher::connect(&job.run_id, &lim)?;
            connected.store(true, Ordering::Release);
            let r = run_learner(
                cfg,
                job.norm.clone(),
                lspec,
                &mut rx,
                &mut pol,
                &stop,
                &mut |p| {
                    if let Ok(mut g) = latest.lock() {
                        *g = Some(p.clone());
                    }
                },
            );
            Ok(r?)
        });
        let mut procs: Vec<WorkerProc> = Vec::new();
        for w in 0..l.workers {
            procs.push(launch.start(w)?);
        }
        let tunnel_log = job.dir.join("tunnel.log");
        let start_tunnel =
            || crate::commands::tunnel::spawn(job.ctx, &job.run_id, l, &tunnel_spec, &tunnel_log);
        let mut failure: Option<anyhow::Error> = None;
        while !learner.is_finished() {
            std::thread::sleep(Duration::from_millis(100));
            if crate::interrupt::requested() {
                // The children got the terminal's signal too: they are stopping, not
                // failing; the learner commits its replay and writes the checkpoint.
                stop.store(true, Ordering::Relaxed);
                continue;
            }
            let mut log = |m: &str| monitor.log(m);
            let mut tend = || -> Result<()> {
                if l.remote > 0 && tunnel.is_none() && connected.load(Ordering::Acquire) {
                    let child = start_tunnel()?;
                    log(&format!(
                        "tunnel (pid {}) for {} remote worker(s): listening on {:?}, connecting to {:?}; log {}",
                        child.id(),
                        l.remote,
                        tunnel_spec.listen,
                        tunnel_spec.connect,
                        tunnel_log.display()
                    ));
                    tunnel = Some(Tended {
                        child,
                        restarts: 0,
                        what: "the tunnel",
                        meanwhile: "remote workers wait until it is back".into(),
                        log_file: tunnel_log.clone(),
                    });
                }
                for (w, p) in procs.iter_mut().enumerate() {
                    if learner.is_finished() {
                        return Ok(());
                    }
                    launch.tend(p, w as u32, max_restarts, &mut log)?;
                }
                if let Some(s) = service.as_mut() {
                    s.tend(max_restarts, &mut log, || {
                        spawn_mask_service(job.ctx, &job.run_id, &job.dir)
                    })?;
                }
                if let Some(t) = tunnel.as_mut() {
                    t.tend(max_restarts, &mut log, start_tunnel)?;
                }
                Ok(())
            };
            if let Err(e) = tend() {
                failure = Some(e);
                stop.store(true, Ordering::Relaxed);
                break;
            }
            let mut pids: Vec<(String, u32)> = vec![("learner".into(), std::process::id())];
            if let Some(pid) = service.as_ref().and_then(|s| s.child.pid()) {
                pids.push(("mask".into(), pid));
            }
            if let Some(t) = tunnel.as_ref() {
                pids.push(("tunnel".into(), t.child.id()));
            }
            for (w, p) in procs.iter().enumerate() {
                pids.push((format!("w{w}"), p.child.id()));
            }
            let snapshot = latest.lock().ok().and_then(|g| g.clone());
            if let Some(p) = snapshot {
                for m in remote_watch.check(&p.workers) {
                    monitor.log(&m);
                }
                let restarts = restarts_of(&procs, &service, &tunnel);
                monitor.show(&p, &pids, restarts);
            }
        }
        let learned = learner
            .join()
            .map_err(|_| anyhow::anyhow!("the learner thread panicked"))?;
        // The learner published its last snapshot with the done flag; give the workers a
        // moment to see it (the remote ones through the tunnel), then stop the rest.
        stop_children(&mut procs, Duration::from_secs(5));
        if let Some(t) = tunnel.as_mut() {
            std::thread::sleep(Duration::from_secs(2));
            crate::commands::tunnel::stop(&mut t.child, Duration::from_secs(3));
        }
        if let Some(e) = failure {
            return Err(e);
        }
        Ok((learned?, restarts_of(&procs, &service, &tunnel)))
    });
    if let Some(s) = service.take() {
        let _ = s.child.stop();
    }
    // Children killed during the run (and restarted) leave dead nodes that only a live
    // process can clean; the last ones may have died after the mask service's last round.
    cleanup_dead_nodes();
    monitor.finish();
    let (out, restarts) = result?;
    let workers = (0..l.workers)
        .filter_map(|w| {
            let t = std::fs::read_to_string(job.dir.join(format!("worker-{w}.json"))).ok()?;
            serde_json::from_str::<WorkerReport>(&t).ok()
        })
        .collect();
    finished(job, out, workers, restarts)
}

fn restarts_of<A, B>(procs: &[WorkerProc], a: &Option<Tended<A>>, b: &Option<Tended<B>>) -> u32 {
    procs.iter().map(|p| p.restarts).sum::<u32>()
        + a.as_ref().map_or(0, |t| t.restarts)
        + b.as_ref().map_or(0, |t| t.restarts)
}

/// Notices remote workers that fall silent (their host or the link went away) and come
/// back; the learner carries on with the others meanwhile.
struct RemoteWatch {
    ids: std::ops::Range<u32>,
    started: Instant,
    silent: std::collections::BTreeSet<u32>,
    unheard_reported: bool,
}

/// Seconds without a batch after which a remote worker is reported.
const REMOTE_SILENCE_S: f64 = 10.0;

impl RemoteWatch {
    fn new(local: u32, remote: u32) -> RemoteWatch {
        RemoteWatch {
            ids: local..local + remote,
            started: Instant::now(),
            silent: Default::default(),
            unheard_reported: false,
        }
    }

    /// Messages about what changed since the last call.
    fn check(&mut self, seen: &[hvacrl_learner::pipeline::WorkerSeen]) -> Vec<String> {
        let mut out = Vec::new();
        for w in seen.iter().filter(|w| self.ids.contains(&w.worker_id)) {
            let id = w.worker_id;
            if w.silent_s > REMOTE_SILENCE_S && self.silent.insert(id) {
                out.push(format!(
                    "remote worker {id} sent nothing for {:.0} s (its host, its tunnel or the link is down?); the learner carries on with the others",
                    w.silent_s
                ));
            } else if w.silent_s < 1.0 && self.silent.remove(&id) {
                out.push(format!("remote worker {id} is back"));
            }
        }
        if !self.ids.is_empty()
            && !self.unheard_reported
            && self.started.elapsed().as_secs_f64() > 3.0 * REMOTE_SILENCE_S
        {
            let unheard: Vec<u32> = self
                .ids
                .clone()
                .filter(|id| !seen.iter().any(|w| w.worker_id == *id))
                .collect();
            if !unheard.is_empty() {
                out.push(format!(
                    "remote worker(s) {unheard:?} not heard from after {:.0} s (started with `hvacrl workers --first {}`?)",
                    self.started.elapsed().as_secs_f64(),
                    self.ids.start
                ));
                self.unheard_reported = true;
            }
        }
        out
    }
}

/// The last non-empty line of a log file.
fn last_line(path: &std::path::Path) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .map(str::to_string)
}

/// Wait up to `grace` for the workers to finish, then SIGTERM, then SIGKILL.
fn stop_children(procs: &mut [WorkerProc], grace: Duration) {
    let t = Instant::now();
    while t.elapsed() < grace {
        if procs
            .iter_mut()
            .all(|p| matches!(p.child.try_wait(), Ok(Some(_))))
        {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    for p in procs.iter_mut() {
        if matches!(p.child.try_wait(), Ok(None)) {
            // SAFETY: signalling our own child by its pid.
            unsafe {
                libc::kill(p.child.id() as libc::pid_t, libc::SIGTERM);
            }
        }
    }
    let t = Instant::now();
    for p in procs.iter_mut() {
        while t.elapsed() < Duration::from_secs(3) {
            if !matches!(p.child.try_wait(), Ok(None)) {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if matches!(p.child.try_wait(), Ok(None)) {
            let _ = p.child.kill();
            let _ = p.child.wait();
        }
    }
}

/// CPU time of a process, seconds (user + system), from `/proc/<pid>/stat`.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which may hold spaces) start after the last ')'.
    let rest = &text[text.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let tick = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Some((utime + stime) / tick.max(1.0))
}

/// One line of `progress.jsonl`.
#[derive(Serialize)]
struct ProgressLine<'a> {
    elapsed_s: f64,
    transitions: u64,
    total: u64,
    transitions_per_s: f64,
    updates: u64,
    updates_per_s: f64,
    replay_ratio: f64,
    episodes: u64,
    last_episode_reward: f64,
    epsilon: f64,
    loss: f64,
    mask_cache_hit_rate: f64,
    mask_fallbacks: u64,
    lost_batches: u64,
    foreign_batches: u64,
    restarts: u32,
    /// The processes (name, pid): this one (`learner` or `process`), `mask`, `w0`…
    pids: &'a [(String, u32)],
    /// CPU per process, % of one core.
    cpu_percent: Vec<(String, f64)>,
    workers: &'a [hvacrl_learner::pipeline::WorkerSeen],
}

/// The live display and the JSON-lines log.
pub struct Monitor {
    bar: ProgressBar,
    log: std::fs::File,
    tty: bool,
    quiet: bool,
    last_line: Instant,
    /// Recent (time, transitions, updates) samples.
    window: std::collections::VecDeque<(Instant, u64, u64)>,
    cpu: Vec<(u32, f64, Instant)>,
    rates: (f64, f64),
}

impl Monitor {
    fn new(job: &Job<'_>) -> Result<Monitor> {
        let path = job.dir.join("progress.jsonl");
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let bar = crate::commands::train::bar(
            job.quiet,
            job.steps,
            &format!("{} s{}", job.algo, job.seed),
        );
        Ok(Monitor {
            bar,
            log,
            tty: std::io::stderr().is_terminal(),
            quiet: job.quiet,
            last_line: Instant::now(),
            window: std::collections::VecDeque::new(),
            cpu: Vec::new(),
            rates: (0.0, 0.0),
        })
    }

    /// A supervisor event: above the bar, and in the log.
    fn log(&mut self, msg: &str) {
        self.bar.println(msg);
        if !self.tty || self.quiet {
            eprintln!("{msg}");
        }
        let _ = writeln!(self.log, "{}", serde_json::json!({ "event": msg }));
    }

    fn cpu_percent(&mut self, pids: &[(String, u32)]) -> Vec<(String, f64)> {
        let now = Instant::now();
        let mut out = Vec::new();
        let mut next = Vec::new();
        for (name, pid) in pids {
            let Some(c) = cpu_seconds(*pid) else { continue };
            if let Some((_, c0, t0)) = self.cpu.iter().find(|(p, _, _)| p == pid) {
                let dt = now.duration_since(*t0).as_secs_f64();
                if dt > 0.0 {
                    out.push((name.clone(), 100.0 * (c - c0) / dt));
                }
            }
            next.push((*pid, c, now));
        }
        self.cpu = next;
        out
    }

    fn show(&mut self, p: &LearnerProgress, pids: &[(String, u32)], restarts: u32) {
        // Rates over the last ~5 s: the learner takes transitions in rounds (all that is
        // queued, then the updates they owe), so a shorter window would flicker to 0.
        let now = Instant::now();
        self.window.push_back((now, p.consumed, p.updates));
        while self
            .window
            .front()
            .is_some_and(|(t, _, _)| now.duration_since(*t) > Duration::from_secs(5))
        {
            self.window.pop_front();
        }
        if let Some(&(t0, c0, u0)) = self.window.front() {
            let dt = now.duration_since(t0).as_secs_f64();
            if dt > 0.2 {
                self.rates = (
                    p.consumed.saturating_sub(c0) as f64 / dt,
                    p.updates.saturating_sub(u0) as f64 / dt,
                );
            }
        }
        let (req, hits, fb) = p.workers.iter().fold((0, 0, 0), |a, w| {
            (
                a.0 + w.mask_requests,
                a.1 + w.mask_cache_hits,
                a.2 + w.mask_fallbacks,
            )
        });
        let hit_rate = if req > 0 {
            hits as f64 / req as f64
        } else {
            0.0
        };
        self.bar.set_position(p.consumed.min(p.total));
        if self.last_line.elapsed() < Duration::from_secs(1) && p.consumed < p.total {
            return;
        }
        self.last_line = now;
        let cpu = self.cpu_percent(pids);
        let cpu_text: Vec<String> = cpu.iter().map(|(n, c)| format!("{n} {c:.0}%")).collect();
        self.bar.set_message(format!(
            "{:.0} tr/s  {:.0} upd/s  day reward {:.0}  cache {:.0}%  fallbacks {}  cpu {}",
            self.rates.0,
            self.rates.1,
            p.last_episode_reward,
            100.0 * hit_rate,
            fb,
            cpu_text.join(" ")
        ));
        if !self.tty && !self.quiet {
            eprintln!(
                "step {}/{}  {:.0} tr/s  {:.0} upd/s  updates {}  day reward {:.0}  cache {:.0}%  fallbacks {}  lost {}  cpu {}",
                p.consumed,
                p.total,
                self.rates.0,
                self.rates.1,
                p.updates,
                p.last_episode_reward,
                100.0 * hit_rate,
                fb,
                p.lost_batches,
                cpu_text.join(" ")
            );
        }
        let line = ProgressLine {
            elapsed_s: p.elapsed_s,
            transitions: p.consumed,
            total: p.total,
            transitions_per_s: self.rates.0,
            updates: p.updates,
            updates_per_s: self.rates.1,
            replay_ratio: p.replay_ratio,
            episodes: p.episodes,
            last_episode_reward: p.last_episode_reward,
            epsilon: p.epsilon,
            loss: p.loss,
            mask_cache_hit_rate: hit_rate,
            mask_fallbacks: fb,
            lost_batches: p.lost_batches,
            foreign_batches: p.foreign_batches,
            restarts,
            pids,
            cpu_percent: cpu,
            workers: &p.workers,
        };
        if let Ok(j) = serde_json::to_string(&line) {
            let _ = writeln!(self.log, "{j}");
        }
    }

    fn finish(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// `hvacrl sim-worker`: one worker process of a pipeline run (started by
/// `hvacrl train --workers N --processes`).
#[derive(Args, Debug)]
pub struct SimWorkerArgs {
    /// The pipeline's run id (its iceoryx2 services `<run>/transitions`, `<run>/policy`,
    /// `<run>/mask`).
    #[arg(long)]
    run: String,
    /// Worker index.
    #[arg(long, default_value_t = 0)]
    worker: u32,
    /// Workers of the run (sizes the shared-memory services like the learner's).
    #[arg(long, default_value_t = 1)]
    workers: u32,
    /// Start count (the supervisor adds one per restart).
    #[arg(long, default_value_t = 0)]
    generation: u32,
    /// The run's seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Environments [default: `[pipeline] envs_per_worker`].
    #[arg(long)]
    envs: Option<u32>,
    /// Environment steps of the whole run (the exploration schedule).
    #[arg(long)]
    total: Option<u64>,
    /// No mask service: every action allowed (plain DQN).
    #[arg(long)]
    full_masks: bool,
    /// Write the worker's report (JSON) here at exit.
    #[arg(long)]
    report: Option<PathBuf>,
    /// The learner is on another host (`hvacrl workers`): publish on `<run>/remote/transitions`
    /// through the tunnel, with at most this many batches beyond the learner's receipt.
    #[arg(long, value_name = "BATCHES", value_parser = clap::value_parser!(u64).range(1..=4096))]
    remote_window: Option<u64>,
}

pub fn sim_worker(ctx: &Context, a: SimWorkerArgs) -> Result<()> {
    let stop = crate::interrupt::catch();
    let cfg = ctx.config()?;
    let record = ctx.record(&cfg)?;
    let library = Arc::new(DayLibrary::build(&record, &cfg)?);
    let layout = Layout {
        workers: a.workers.max(a.worker + 1),
        remote: 0,
        envs: a.envs.unwrap_or(cfg.pipeline.envs_per_worker),
        processes: true,
    };
    let steps = a.total.unwrap_or(cfg.dqn.total_timesteps);
    let spec = worker_spec(&cfg, &a.run, a.seed, steps, &layout, a.worker, a.generation);
    let lim = limits_for(&cfg, &layout);
    let role = format!("worker-{}", a.worker);
    let mut tx = match a.remote_window {
        Some(w) => IpcTransitionSender::connect_remote(&a.run, &role, &lim, w)?,
        None => IpcTransitionSender::connect(&a.run, &role, &lim)?,
    };
    let mut sub = IpcPolicySubscriber::connect(&a.run, &role, &lim)?;
    let masks = if a.full_masks {
        None
    } else {
        let settings = ServiceSettings::from_config(&cfg.mask_service);
        let knn: Option<Arc<dyn MaskSource>> = match cfg.mask_service.fallback {
            hvacrl_config::FallbackPolicy::Knn => Some(Arc::new(
                crate::commands::maskservice::knn_source(&cfg, &record)?,
            )),
            _ => None,
        };
        let fb = Fallback::from_policy(cfg.mask_service.fallback, knn)?;
        let t = IpcClient::connect(&a.run, &settings)?;
        Some(MaskClient::new(Box::new(t), &settings, fb))
    };
    let r = run_worker(&cfg, library, &spec, masks, &mut tx, &mut sub, stop);
    let report = match r {
        Ok(r) => r,
        Err(e) => bail!("worker {} of {:?}: {e}", a.worker, a.run),
    };
    if let Some(p) = &a.report {
        let tmp = p.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec_pretty(&report)?)
            .and_then(|_| std::fs::rename(&tmp, p))
            .with_context(|| format!("writing {}", p.display()))?;
    }
    eprintln!(
        "worker {} (start {}): {} steps in {} batches, {:.1} s ({:.1} s simulator, {:.1} s masks, {:.1} s acting, {:.3} s sending, {:.1} s waiting); stopped: {}",
        report.worker_id,
        report.generation,
        report.env_steps,
        report.batches,
        report.total_s,
        report.sim_s,
        report.mask_s,
        report.act_s,
        report.send_s,
        report.wait_s,
        report.stopped_by
    );
    Ok(())
}

/// `hvacrl workers`: simulator workers on this host for a learner on another.
#[derive(Args, Debug)]
pub struct WorkersArgs {
    /// The training run's name (`hvacrl train --run` on the learner's host).
    #[arg(long)]
    run: String,
    /// The run's algorithm: masked-dqn or dqn.
    #[arg(long, value_enum, default_value = "masked-dqn")]
    algo: crate::commands::train::Algo,
    /// The run's seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Index of this host's first worker: the learner's host runs workers 0..N-1
    /// (`--workers N`), the first remote host N.., the next N+K.., and so on.
    #[arg(long)]
    first: u32,
    /// Workers on this host [default: `[pipeline] workers`].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1024))]
    count: Option<u32>,
    /// Environments per worker [default: `[pipeline] envs_per_worker`].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    envs_per_worker: Option<u32>,
    /// The run's environment steps, as given to the learner (its exploration schedule)
    /// [default: 100,000, `hvacrl train`'s quick preset].
    #[arg(long, default_value_t = 100_000)]
    steps: u64,
    #[command(flatten)]
    tunnel: crate::commands::tunnel::TunnelFlags,
}

/// A generation no earlier start of these workers had: tenths of a second since 2026,
/// spaced by 1,024 so restarts (+1 each) never reach the next start's.
fn fresh_generation() -> u32 {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() / 100)
        .unwrap_or(0);
    ((t.saturating_sub(17_672_256_000) as u64 % (1 << 21)) as u32) << 10
}

/// Run `hvacrl workers`: the tunnel, a mask service (masked runs) and the workers,
/// supervised like the learner's own, until the learner says the run is done.
pub fn remote_workers(ctx: &Context, a: WorkersArgs) -> Result<()> {
    use crate::commands::train::Algo;
    let _lock = crate::runlock::named(
        "workers",
        &format!("{}-from-{}", run_id(&a.run, a.algo.name(), a.seed), a.first),
    )?;
    let terminate = crate::interrupt::catch();
    let cfg = ctx.config()?;
    if !matches!(a.algo, Algo::MaskedDqn | Algo::Dqn) {
        bail!(
            "--algo {}: the pipeline trains masked-dqn and dqn",
            a.algo.name()
        );
    }
    let spec = a.tunnel.spec(&cfg);
    hvacrl_tunnel::zenoh_config(&spec)?;
    let count = a.count.unwrap_or(cfg.pipeline.workers);
    let run_id = run_id(&a.run, a.algo.name(), a.seed);
    let dir = crate::commands::train::run_dir(&cfg, &a.run)?.join(format!(
        "remote-{}-s{}-w{}",
        a.algo.name(),
        a.seed,
        a.first
    ));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let layout = Layout {
        workers: count,
        remote: a.first,
        envs: a.envs_per_worker.unwrap_or(cfg.pipeline.envs_per_worker),
        processes: true,
    };
    let cleaned = cleanup_dead_nodes();
    if cleaned > 0 {
        eprintln!("cleaned {cleaned} dead iceoryx2 node(s) left in shared memory by a crashed run");
    }
    // The Zenoh carrier's inbox holds 64 samples per service: the windows of all of this
    // host's workers stay below it.
    let window = (cfg.tunnel.window_batches as u64).min((48 / count as u64).max(1));
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let launch = Launch {
        ctx,
        run_id: &run_id,
        dir: &dir,
        workers: a.first + count,
        envs: layout.envs,
        seed: a.seed,
        steps: a.steps,
        full_masks: !a.algo.masked(),
        remote_window: Some(window),
        threads: (cores / count as usize).max(1),
        // The learner may have seen these worker ids before (this host restarted): a new
        // generation tells it the batch numbers start again.
        first_generation: fresh_generation(),
    };
    let max_restarts = cfg.pipeline.max_restarts;
    let mut log = |m: &str| eprintln!("{m}");
    let tunnel_log = dir.join("tunnel.log");
    let start_tunnel = || crate::commands::tunnel::spawn(ctx, &run_id, &layout, &spec, &tunnel_log);
    let mut tunnel = Tended {
        child: start_tunnel()?,
        restarts: 0,
        what: "the tunnel",
        meanwhile: "the workers wait until it is back".into(),
        log_file: tunnel_log.clone(),
    };
    let mut service = match a.algo.masked() {
        true => Some(Tended {
            child: spawn_mask_service(ctx, &run_id, &dir)?,
            restarts: 0,
            what: "the mask service",
            meanwhile: format!(
                "workers fall back to `{:?}` masks until it is back",
                cfg.mask_service.fallback
            ),
            log_file: dir.join("mask-service.log"),
        }),
        false => None,
    };
    let mut procs = Vec::new();
    for w in a.first..a.first + count {
        procs.push(launch.start(w)?);
    }
    eprintln!(
        "workers {}..{} of run {run_id:?} on this host (tunnel pid {}, {} environments each, window {window} batches); logs in {}",
        a.first,
        a.first + count - 1,
        tunnel.child.id(),
        layout.envs,
        dir.display()
    );
    let mut outcome = Ok(());
    while !procs.iter().all(|p| p.finished) {
        if terminate.load(Ordering::Relaxed) {
            outcome = Err(anyhow::anyhow!("stopped by a signal"));
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
        let mut tend = || -> Result<()> {
            for (i, p) in procs.iter_mut().enumerate() {
                launch.tend(p, a.first + i as u32, max_restarts, &mut log)?;
            }
            if let Some(s) = service.as_mut() {
                s.tend(max_restarts, &mut log, || {
                    spawn_mask_service(ctx, &run_id, &dir)
                })?;
            }
            tunnel.tend(max_restarts, &mut log, start_tunnel)
        };
        if let Err(e) = tend() {
            outcome = Err(e);
            break;
        }
    }
    stop_children(&mut procs, Duration::from_secs(2));
    crate::commands::tunnel::stop(&mut tunnel.child, Duration::from_secs(3));
    if let Some(s) = service.take() {
        let _ = s.child.stop();
    }
    cleanup_dead_nodes();
    outcome?;
    let mut steps = 0;
    for w in a.first..a.first + count {
        if let Ok(t) = std::fs::read_to_string(dir.join(format!("worker-{w}.json"))) {
            if let Ok(r) = serde_json::from_str::<WorkerReport>(&t) {
                steps += r.env_steps;
                eprintln!(
                    "worker {w}: {} steps in {} batches, {} policy updates (newest {}), {} sends held back; stopped: {}",
                    r.env_steps, r.batches, r.policy_updates, r.newest_policy, r.full_retries, r.stopped_by
                );
            }
        }
    }
    eprintln!("the learner finished run {run_id:?}; this host's workers stepped {steps} environment steps");
    Ok(())
}
