//! The worker side: one `hvacrl sim-worker` process, and `hvacrl workers` (simulator
//! workers on this host for a learner on another, with their tunnel and mask service).

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context as _, Result};
use hvacrl_ipc::cleanup_dead_nodes;
use hvacrl_mask::client::{ClientTransport, Fallback, MaskClient};
use hvacrl_mask::service::ipc::IpcClient;
use hvacrl_mask::service::local::LocalTransport;
use hvacrl_mask::service::ServiceSettings;
use hvacrl_mask::source::MaskSource;
use hvacrl_pipeline::ipc::{IpcPolicySubscriber, IpcTransitionSender};
use hvacrl_pipeline::{run_worker, WorkerReport};
use hvacrl_sim::episode::DayLibrary;

use super::{limits_for, run_id, worker_spec, Layout, TunnelRequest};
use crate::context::Context;
use crate::experiment::Algo;
use crate::observe::Observer;
use crate::supervise::{
    spawn_mask_service, spawn_tunnel, stop_child, stop_children, Launch, Tended,
};

/// One simulator worker process of a pipeline run (`hvacrl sim-worker`, started by the
/// supervisor with these fields as flags).
#[derive(Clone, Debug, Default)]
pub struct SimWorkerSpec {
    /// The pipeline's run id (its iceoryx2 services).
    pub run: String,
    /// Worker index.
    pub worker: u32,
    /// Workers of the run (sizes the shared-memory services like the learner's).
    pub workers: u32,
    /// Start count (the supervisor adds one per restart).
    pub generation: u32,
    /// The run's seed.
    pub seed: u64,
    /// Environments [default: `[pipeline] envs_per_worker`].
    pub envs: Option<u32>,
    /// Environment steps of the whole run (the exploration schedule) [default: `[dqn]
    /// total_timesteps`].
    pub total: Option<u64>,
    /// No mask service: every action allowed (plain DQN).
    pub full_masks: bool,
    /// Where to write the worker's report (JSON) at exit.
    pub report: Option<PathBuf>,
    /// The learner is on another host: publish through the tunnel with at most this many
    /// batches beyond the learner's receipt.
    pub remote_window: Option<u64>,
}

/// Run one simulator worker process until the learner says the run is done (or a signal
/// stops it).
pub fn run_sim_worker(ctx: &Context, a: &SimWorkerSpec, obs: &dyn Observer) -> Result<()> {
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
            hvacrl_config::FallbackPolicy::Knn => {
                Some(Arc::new(hvacrl_mask::factory::knn_source(&cfg, &record)?))
            }
            _ => None,
        };
        let fb = Fallback::from_policy(cfg.mask_service.fallback, knn)?;
        let t: Box<dyn ClientTransport> = match hvacrl_mask::factory::worker_source(&cfg, &record)?
        {
            Some(src) => Box::new(LocalTransport::new(src)),
            None => Box::new(IpcClient::connect(&a.run, &settings)?),
        };
        Some(MaskClient::new(t, &settings, fb))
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
    obs.say(&format!(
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
    ));
    Ok(())
}

/// Simulator workers on this host for a learner on another (`hvacrl workers`).
#[derive(Clone, Debug)]
pub struct RemoteWorkersSpec {
    /// The training run's name (`hvacrl train --run` on the learner's host).
    pub run: String,
    /// The run's algorithm: masked-dqn or dqn.
    pub algo: Algo,
    /// The run's seed.
    pub seed: u64,
    /// Index of this host's first worker.
    pub first: u32,
    /// Workers on this host [default: `[pipeline] workers`].
    pub count: Option<u32>,
    /// Environments per worker [default: `[pipeline] envs_per_worker`].
    pub envs_per_worker: Option<u32>,
    /// The run's environment steps, as given to the learner (its exploration schedule).
    pub steps: u64,
    /// Where the tunnel meets the learner's host.
    pub tunnel: TunnelRequest,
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
pub fn run_remote_workers(ctx: &Context, a: &RemoteWorkersSpec, obs: &dyn Observer) -> Result<()> {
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
    let plan = hvacrl_tunnel::plan(&spec)?;
    if !plan.exposed.is_empty() {
        obs.say(&hvacrl_tunnel::tls::insecure_warning(&plan.exposed));
    }
    let count = a.count.unwrap_or(cfg.pipeline.workers);
    let run_id = run_id(&a.run, a.algo.name(), a.seed);
    let dir = crate::experiment::run_dir(&cfg, &a.run)?.join(format!(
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
        obs.say(&format!(
            "cleaned {cleaned} dead iceoryx2 node(s) left in shared memory by a crashed run"
        ));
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
    let mut log = |m: &str| obs.say(m);
    let tunnel_log = dir.join("tunnel.log");
    let start_tunnel = || spawn_tunnel(ctx, &run_id, &layout, &spec, &tunnel_log);
    let mut tunnel = Tended {
        child: start_tunnel()?,
        restarts: 0,
        what: "the tunnel",
        meanwhile: "the workers wait until it is back".into(),
        log_file: tunnel_log.clone(),
    };
    // Masks the workers compute themselves need no mask service.
    let mut service = match a.algo.masked() && !cfg.mask_service.in_worker() {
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
    obs.say(&format!(
        "workers {}..{} of run {run_id:?} on this host (tunnel pid {}, {} environments each, window {window} batches); logs in {}",
        a.first,
        a.first + count - 1,
        tunnel.child.id(),
        layout.envs,
        dir.display()
    ));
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
    stop_child(&mut tunnel.child, Duration::from_secs(3));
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
                obs.say(&format!(
                    "worker {w}: {} steps in {} batches, {} policy updates (newest {}), {} sends held back; stopped: {}",
                    r.env_steps, r.batches, r.policy_updates, r.newest_policy, r.full_retries, r.stopped_by
                ));
            }
        }
    }
    obs.say(&format!(
        "the learner finished run {run_id:?}; this host's workers stepped {steps} environment steps"
    ));
    Ok(())
}
