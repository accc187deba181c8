//! `hvacrl bench mask-service`: the mask service end to end over iceoryx2.
//!
//! For each source and batch limit a real `hvacrl mask-service` process is started; N client
//! threads (N = 1, 4, 16, 64), each with its own iceoryx2 node and client port, ask in a
//! closed loop (one request in flight per client) for the masks of recorded states. The
//! same source is also called in-process, so the IPC overhead is a measured ratio.

use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hvacrl_mask::client::{Fallback, MaskClient, MaskQuery};
use hvacrl_mask::service::ipc::IpcClient;
use hvacrl_mask::service::ServiceSettings;
use hvacrl_mask::source::MaskSource;
use hvacrl_mask::stats::{Histogram, LatencySummary};
use hvacrl_schema::layout::ObsWindow;
use serde::Serialize;

/// One (source, batch limit, clients) point.
#[derive(Clone, Debug, Serialize)]
pub struct ServicePoint {
    /// Source name.
    pub source: String,
    /// `max_batch` of the service.
    pub max_batch: u32,
    /// `max_wait_us` of the service.
    pub max_wait_us: u64,
    /// Concurrent clients.
    pub clients: usize,
    /// Requests answered per second, all clients together.
    pub requests_per_s: f64,
    /// Round trip, client side.
    pub round_trip: LatencySummary,
    /// Requests that fell back (timeouts): should be 0.
    pub fallbacks: u64,
    /// Share of answers served from the cache.
    pub cache_hit_share: f64,
}

/// The same source called in-process, one state at a time.
#[derive(Clone, Debug, Serialize)]
pub struct InProcess {
    /// Source name.
    pub source: String,
    /// Per call.
    pub latency: LatencySummary,
}

/// Fixed inputs of a run.
pub struct Plan<'a> {
    /// The `hvacrl` executable.
    pub exe: &'a Path,
    /// A config file for the service processes (or none).
    pub config: Option<&'a Path>,
    /// Settings every client uses (the config's).
    pub settings: ServiceSettings,
    /// States asked about.
    pub windows: &'a [ObsWindow],
    /// Timed seconds per point.
    pub seconds: f64,
    /// Scratch directory (stats files).
    pub scratch: &'a Path,
}

/// A running `hvacrl mask-service` child (the supervisor's, [`hvacrl_run::supervise`]).
pub use hvacrl_run::supervise::ServiceProcess;

/// Start one `hvacrl mask-service` for the benchmark and wait for its banner.
pub fn start(
    plan: &Plan<'_>,
    source: &str,
    max_batch: u32,
    max_wait_us: u64,
    cache: Option<&Path>,
) -> Result<ServiceProcess, String> {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let run = format!(
        "bench-{}-{}-b{max_batch}-{}",
        std::process::id(),
        source.replace('+', "-"),
        NEXT.fetch_add(1, Ordering::Relaxed)
    );
    let log = plan.scratch.join(format!("{run}.log"));
    let stats = plan.scratch.join(format!("{run}.json"));
    let mut cmd = Command::new(plan.exe);
    if let Some(c) = plan.config {
        cmd.arg("--config").arg(c);
    }
    cmd.args(["mask-service", "--run", &run, "--source", source])
        .arg("--max-batch")
        .arg(max_batch.to_string())
        .arg("--max-wait-us")
        .arg(max_wait_us.to_string())
        .arg("--stats")
        .arg(&stats);
    if let Some(c) = cache {
        cmd.arg("--cache").arg(c);
    }
    ServiceProcess::spawn(cmd, &run, &log, Some(stats), Duration::from_secs(120))
}

/// Closed-loop clients against a running service for `plan.seconds`.
pub fn measure(
    plan: &Plan<'_>,
    svc: &ServiceProcess,
    source: &str,
    max_batch: u32,
    max_wait_us: u64,
    clients: usize,
) -> ServicePoint {
    let hist = Arc::new(Histogram::new());
    let done = Arc::new(AtomicU64::new(0));
    let fallbacks = Arc::new(AtomicU64::new(0));
    let hits = Arc::new(AtomicU64::new(0));
    let timing = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let windows: Arc<Vec<ObsWindow>> = Arc::new(plan.windows.to_vec());
    let handles: Vec<_> = (0..clients)
        .map(|c| {
            let (hist, done, fallbacks, hits, timing, stop, windows) = (
                hist.clone(),
                done.clone(),
                fallbacks.clone(),
                hits.clone(),
                timing.clone(),
                stop.clone(),
                windows.clone(),
            );
            let (run, settings) = (svc.run.clone(), plan.settings.clone());
            std::thread::spawn(move || {
                let Ok(t) = IpcClient::connect(&run, &settings) else {
                    return;
                };
                let mut client = MaskClient::new(Box::new(t), &settings, Fallback::Full);
                let mut i = c * 7919;
                while !stop.load(Ordering::Relaxed) {
                    let obs = &windows[i % windows.len()];
                    i += 1;
                    let q = MaskQuery {
                        env_id: c as u32,
                        day_of_year: 0,
                        minute_of_day: 0,
                        obs,
                    };
                    let Ok(a) = client.request(q) else { break };
                    if timing.load(Ordering::Relaxed) {
                        if a.fallback.is_some() {
                            fallbacks.fetch_add(1, Ordering::Relaxed);
                        } else {
                            hist.record(a.round_trip);
                            done.fetch_add(1, Ordering::Relaxed);
                            if a.source == hvacrl_schema::MaskSourceKind::Cache {
                                hits.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    }
                }
            })
        })
        .collect();
    // Warm-up: connections made, caches of the OS and the service filled.
    std::thread::sleep(Duration::from_millis(300 + 10 * clients as u64));
    timing.store(true, Ordering::Relaxed);
    let t = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(plan.seconds));
    timing.store(false, Ordering::Relaxed);
    let elapsed = t.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    for h in handles {
        let _ = h.join();
    }
    let n = done.load(Ordering::Relaxed);
    ServicePoint {
        source: source.to_string(),
        max_batch,
        max_wait_us,
        clients,
        requests_per_s: n as f64 / elapsed,
        round_trip: hist.summary(),
        fallbacks: fallbacks.load(Ordering::Relaxed),
        cache_hit_share: if n > 0 {
            hits.load(Ordering::Relaxed) as f64 / n as f64
        } else {
            0.0
        },
    }
}

/// One source called in-process, one state at a time.
pub fn in_process(
    name: &str,
    source: &dyn MaskSource,
    windows: &[ObsWindow],
    calls: usize,
) -> InProcess {
    let h = Histogram::new();
    for w in windows.iter().take(calls.min(8)) {
        let _ = source.mask(w);
    }
    for k in 0..calls {
        let w = &windows[k % windows.len()];
        let t = Instant::now();
        let _ = std::hint::black_box(source.mask(w));
        h.record(t.elapsed());
    }
    InProcess {
        source: name.to_string(),
        latency: h.summary(),
    }
}
