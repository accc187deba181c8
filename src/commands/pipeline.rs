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
use std::path::PathBuf;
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
    /// [default: `[pipeline] workers` when --one-process or --processes is given].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1024))]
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
}

impl PipelineArgs {
    /// Whether the pipeline was asked for.
    pub fn wanted(&self) -> bool {
        self.workers.is_some()
            || self.envs_per_worker.is_some()
            || self.one_process
            || self.processes
    }
}

/// How one pipeline run is laid out.
#[derive(Clone, Debug)]
pub struct Layout {
    pub workers: u32,
    pub envs: u32,
    pub processes: bool,
}

impl Layout {
    /// Flags over config; `auto` means one process on ≤ 2 cores.
    pub fn resolve(cfg: &Config, a: &PipelineArgs) -> Layout {
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let processes = if a.processes {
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

fn limits(cfg: &Config, l: &Layout, snapshot_bytes: usize) -> IpcLimits {
    IpcLimits {
        max_workers: l.workers as usize + 2,
        queue_batches: cfg.pipeline.queue_batches as usize * l.workers.max(1) as usize,
        max_batch: (l.envs * cfg.pipeline.batch_steps) as usize,
        snapshot_bytes,
    }
}

fn snapshot_bytes(cfg: &Config) -> usize {
    let hidden: Vec<usize> = cfg.dqn.hidden.iter().map(|&h| h as usize).collect();
    hvacrl_learner::pipeline::snapshot::snapshot_len_for(&hidden)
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
        },
        run_tag: hvacrl_schema::run_tag(&job.run_id),
        replay_ratio: cfg.pipeline.replay_ratio,
        snapshot_interval: Duration::from_millis(cfg.pipeline.snapshot_interval_ms),
        lockstep: cfg.pipeline.lockstep,
        stall_timeout: Duration::from_secs_f64(cfg.pipeline.stall_timeout_s),
    };
    std::fs::create_dir_all(&job.dir).with_context(|| format!("creating {}", job.dir.display()))?;
    eprintln!(
        "{} seed {}: pipeline {} with {} worker(s) × {} environments, replay ratio {}, run id {:?}",
        job.algo,
        job.seed,
        job.layout.name(),
        job.layout.workers,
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

fn spawn_worker(job: &Job<'_>, w: u32, generation: u32, threads: usize) -> Result<Child> {
    let log_path = job.dir.join(format!("worker-{w}.log"));
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut c = child_command(job.ctx)?;
    c.args(["sim-worker", "--run", &job.run_id])
        .arg("--worker")
        .arg(w.to_string())
        .arg("--workers")
        .arg(job.layout.workers.to_string())
        .arg("--generation")
        .arg(generation.to_string())
        .arg("--seed")
        .arg(job.seed.to_string())
        .arg("--envs")
        .arg(job.layout.envs.to_string())
        .arg("--total")
        .arg(job.steps.to_string())
        .arg("--report")
        .arg(job.dir.join(format!("worker-{w}.json")))
        .env("RAYON_NUM_THREADS", threads.to_string())
        .stdout(Stdio::null())
        .stderr(log);
    if job.masks.is_none() {
        c.arg("--full-masks");
    }
    c.spawn().context("starting a sim-worker process")
}

fn spawn_mask_service(job: &Job<'_>) -> Result<hvacrl_bench::mask_service::ServiceProcess> {
    let mut c = child_command(job.ctx)?;
    let stats = job.dir.join("mask-service.json");
    c.args(["mask-service", "--run", &job.run_id])
        .arg("--stats")
        .arg(&stats);
    hvacrl_bench::mask_service::ServiceProcess::spawn(
        c,
        &job.run_id,
        &job.dir.join("mask-service.log"),
        Some(stats),
        Duration::from_secs(300),
    )
    .map_err(|e| anyhow::anyhow!("starting the mask service: {e}"))
}

fn run_processes(job: &Job<'_>, lspec: &LearnerSpec, monitor: &mut Monitor) -> Result<JobOutcome> {
    let cfg = job.cfg;
    let l = &job.layout;
    let cleaned = cleanup_dead_nodes();
    if cleaned > 0 {
        eprintln!("cleaned {cleaned} dead iceoryx2 node(s) left in shared memory by a crashed run");
    }
    let lim = limits(cfg, l, snapshot_bytes(cfg));
    let mut service = match job.masks {
        Some(_) => Some(spawn_mask_service(job)?),
        None => None,
    };
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let threads = (cores / (l.workers as usize + 1)).max(1);
    let stop = AtomicBool::new(false);
    let latest: Mutex<Option<LearnerProgress>> = Mutex::new(None);
    let mut service_restarts = 0u32;
    let max_restarts = cfg.pipeline.max_restarts;
    let result = std::thread::scope(|scope| -> Result<_> {
        let learner = scope.spawn(|| -> Result<_> {
            let mut rx = IpcTransitionReceiver::connect(&job.run_id, &lim)?;
            let mut pol = IpcPolicyPublisher::connect(&job.run_id, &lim)?;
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
            procs.push(WorkerProc {
                child: spawn_worker(job, w, 0, threads)?,
                generation: 0,
                restarts: 0,
                finished: false,
            });
        }
        let mut failure: Option<anyhow::Error> = None;
        while !learner.is_finished() {
            std::thread::sleep(Duration::from_millis(100));
            for (w, p) in procs.iter_mut().enumerate() {
                if p.finished {
                    continue;
                }
                let Ok(Some(status)) = p.child.try_wait() else {
                    continue;
                };
                if learner.is_finished() {
                    break;
                }
                if status.success() {
                    // It was told the run is over (or to stop): not a failure.
                    p.finished = true;
                    continue;
                }
                if p.restarts >= max_restarts {
                    failure = Some(anyhow::anyhow!(
                        "worker {w} exited ({status}) after {} restarts ([pipeline] max_restarts = {max_restarts}); see {}",
                        p.restarts,
                        job.dir.join(format!("worker-{w}.log")).display()
                    ));
                    break;
                }
                p.restarts += 1;
                p.generation += 1;
                let last = last_line(&job.dir.join(format!("worker-{w}.log")));
                monitor.log(&format!(
                    "worker {w} (pid {}) exited ({status}){}; restarting it (start {})",
                    p.child.id(),
                    last.map(|l| format!(": {l}")).unwrap_or_default(),
                    p.generation
                ));
                match spawn_worker(job, w as u32, p.generation, threads) {
                    Ok(c) => p.child = c,
                    Err(e) => {
                        failure = Some(e);
                        break;
                    }
                }
            }
            if let Some(s) = service.as_mut() {
                if let Some(status) = s.exited() {
                    service_restarts += 1;
                    monitor.log(&format!(
                        "the mask service exited ({status}); workers fall back to `{:?}` masks until it is back; restarting it",
                        cfg.mask_service.fallback
                    ));
                    if service_restarts > max_restarts {
                        failure = Some(anyhow::anyhow!(
                            "the mask service exited {service_restarts} times; see {}",
                            job.dir.join("mask-service.log").display()
                        ));
                    } else {
                        match spawn_mask_service(job) {
                            Ok(n) => *s = n,
                            Err(e) => failure = Some(e),
                        }
                    }
                }
            }
            if failure.is_some() {
                stop.store(true, Ordering::Relaxed);
                break;
            }
            let mut pids: Vec<(String, u32)> = vec![("learner".into(), std::process::id())];
            if let Some(pid) = service.as_ref().and_then(|s| s.pid()) {
                pids.push(("mask".into(), pid));
            }
            for (w, p) in procs.iter().enumerate() {
                pids.push((format!("w{w}"), p.child.id()));
            }
            let snapshot = latest.lock().ok().and_then(|g| g.clone());
            if let Some(p) = snapshot {
                let restarts = procs.iter().map(|p| p.restarts).sum::<u32>() + service_restarts;
                monitor.show(&p, &pids, restarts);
            }
        }
        let learned = learner
            .join()
            .map_err(|_| anyhow::anyhow!("the learner thread panicked"))?;
        // The learner published its last snapshot with the done flag; give the workers a
        // moment to see it, then stop the rest.
        stop_children(&mut procs, Duration::from_secs(5));
        if let Some(e) = failure {
            return Err(e);
        }
        let restarts = procs.iter().map(|p| p.restarts).sum::<u32>() + service_restarts;
        Ok((learned?, restarts))
    });
    if let Some(s) = service.take() {
        let _ = s.stop();
    }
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
}

static TERMINATE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_terminate(_: libc::c_int) {
    TERMINATE.store(true, Ordering::Relaxed);
}

pub fn sim_worker(ctx: &Context, a: SimWorkerArgs) -> Result<()> {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(
            libc::SIGTERM,
            on_terminate as *const () as libc::sighandler_t,
        );
        libc::signal(
            libc::SIGINT,
            on_terminate as *const () as libc::sighandler_t,
        );
    }
    let cfg = ctx.config()?;
    let record = ctx.record(&cfg)?;
    let library = Arc::new(DayLibrary::build(&record, &cfg)?);
    let layout = Layout {
        workers: a.workers.max(a.worker + 1),
        envs: a.envs.unwrap_or(cfg.pipeline.envs_per_worker),
        processes: true,
    };
    let steps = a.total.unwrap_or(cfg.dqn.total_timesteps);
    let spec = worker_spec(&cfg, &a.run, a.seed, steps, &layout, a.worker, a.generation);
    let lim = limits(&cfg, &layout, snapshot_bytes(&cfg));
    let role = format!("worker-{}", a.worker);
    let mut tx = IpcTransitionSender::connect(&a.run, &role, &lim)?;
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
    let r = run_worker(&cfg, library, &spec, masks, &mut tx, &mut sub, &TERMINATE);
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
