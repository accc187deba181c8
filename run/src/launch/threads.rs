//! The pipeline in one process: the mask service, N worker threads and the learner,
//! connected by crossbeam channels.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use anyhow::{bail, Result};
use hvacrl_mask::client::MaskClient;
use hvacrl_mask::service::local::LocalTransport;
use hvacrl_mask::service::thread::ThreadService;
use hvacrl_mask::service::{Service, ServiceSettings};
use hvacrl_pipeline::transport::{transition_channel, PolicyCell};
use hvacrl_pipeline::{run_learner, run_worker, LearnerSpec, WorkerReport};

use super::{fallback, finished, worker_spec, Job, JobOutcome, Monitor};

pub(super) fn run_threads(
    job: &Job<'_>,
    lspec: &LearnerSpec,
    monitor: &mut Monitor,
) -> Result<JobOutcome> {
    let cfg = job.cfg;
    let l = &job.layout;
    let settings = ServiceSettings::from_config(&cfg.mask_service);
    // Masks the workers compute themselves need no service thread.
    let local = job
        .masks
        .as_ref()
        .filter(|m| cfg.mask_service.in_worker_for(m.name))
        .map(|m| m.source.clone());
    let service = job.masks.as_ref().filter(|_| local.is_none()).map(|m| {
        ThreadService::spawn(Service::new(
            m.source.clone(),
            m.name.name(),
            m.cache.clone(),
            settings.clone(),
        ))
    });
    let fb = job.masks.as_ref().map(|m| fallback(cfg, m)).transpose()?;
    let (tx, mut rx) = transition_channel(cfg.pipeline.queue_batches as usize * l.workers as usize);
    let mut cell = PolicyCell::new();
    let stop = AtomicBool::new(false);
    let worker_error: Mutex<Option<String>> = Mutex::new(None);
    let mut probe = job.probe()?;
    let threads = job.launch().threads;
    let (learned, reports) = std::thread::scope(|scope| {
        let mut handles = Vec::new();
        for w in 0..l.workers {
            let mut tx = tx.clone();
            let mut sub = cell.clone();
            let connector = service.as_ref().map(|s| s.connector());
            let fb = fb.clone();
            let local = local.clone();
            let settings = &settings;
            let spec = worker_spec(cfg, &job.run_id, job.seed, job.steps, l, w, 0);
            let (stop, worker_error) = (&stop, &worker_error);
            let library = job.library.clone();
            handles.push(scope.spawn(move || {
                // Each worker steps its environments and acts on a pool of its own, of the
                // threads a worker process gets (the cores over the workers and the
                // learner): worker threads sharing the global pool took turns on it.
                let work = || {
                    let client = match local {
                        Some(src) => fb.map(|fb| {
                            MaskClient::new(Box::new(LocalTransport::new(src)), settings, fb)
                        }),
                        None => connector.zip(fb).map(|(c, fb)| c.client(fb)),
                    };
                    run_worker(cfg, library, &spec, client, &mut tx, &mut sub, stop)
                };
                let r = match rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(move |i| format!("hvacrl-worker-{w}-{i}"))
                    .build()
                {
                    Ok(pool) => pool.install(work),
                    Err(e) => {
                        tracing::warn!(
                            "worker {w}: no thread pool of its own ({e}); using the process's"
                        );
                        work()
                    }
                };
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
            probe
                .as_mut()
                .map(|p| p as &mut dyn hvacrl_pipeline::learner::PolicyProbe),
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
