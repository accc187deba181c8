//! The pipeline as processes: this process runs the learner and supervises the mask
//! service, N `hvacrl sim-worker` children and, for remote workers, a tunnel, over iceoryx2
//! shared memory; and the watch on remote workers that fall silent.

use std::process::Child;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use hvacrl_ipc::cleanup_dead_nodes;
use hvacrl_pipeline::ipc::{IpcPolicyPublisher, IpcTransitionReceiver};
use hvacrl_pipeline::{run_learner, LearnerProgress, LearnerSpec, WorkerReport};

use super::{finished, limits_for, Job, JobOutcome, Monitor};
use crate::supervise::{
    restarts_of, spawn_mask_service, spawn_tunnel, stop_child, stop_children, Tended, WorkerProc,
};

pub(super) fn run_processes(
    job: &Job<'_>,
    lspec: &LearnerSpec,
    monitor: &mut Monitor,
) -> Result<JobOutcome> {
    let cfg = job.cfg;
    let l = &job.layout;
    let cleaned = cleanup_dead_nodes();
    if cleaned > 0 {
        job.obs.say(&format!(
            "cleaned {cleaned} dead iceoryx2 node(s) left in shared memory by a crashed run"
        ));
    }
    let lim = limits_for(cfg, l);
    let tunnel_spec = job.tunnel.clone();
    if l.remote > 0 && tunnel_spec.is_empty() {
        bail!(
            "--remote-workers needs a tunnel: --listen ADDR (e.g. tcp/0.0.0.0:7447) or --connect ADDR, or [tunnel] listen / connect in the config"
        );
    }
    let max_restarts = cfg.pipeline.max_restarts;
    // Masks the workers compute themselves need no mask service.
    let mut service = match job.masks {
        Some(_) if !cfg.mask_service.in_worker() => Some(Tended {
            child: spawn_mask_service(job.ctx, &job.run_id, &job.dir)?,
            restarts: 0,
            what: "the mask service",
            meanwhile: format!(
                "workers fall back to `{:?}` masks until it is back",
                cfg.mask_service.fallback
            ),
            log_file: job.dir.join("mask-service.log"),
        }),
        _ => None,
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
            let mut probe = job.probe()?;
            let r = run_learner(
                cfg,
                job.norm.clone(),
                lspec,
                &mut rx,
                &mut pol,
                &stop,
                probe
                    .as_mut()
                    .map(|p| p as &mut dyn hvacrl_pipeline::learner::PolicyProbe),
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
        let start_tunnel = || spawn_tunnel(job.ctx, &job.run_id, l, &tunnel_spec, &tunnel_log);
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
            stop_child(&mut t.child, Duration::from_secs(3));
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
    fn check(&mut self, seen: &[hvacrl_pipeline::WorkerSeen]) -> Vec<String> {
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
