//! The batched mask service (docs/ARCHITECTURE.md).
//!
//! One [`Service`] drains every pending [`MaskRequest`], refuses requests from another
//! schema, answers cache hits at once, forms batches of the rest (at most
//! `[mask_service] max_batch`, waiting at most `max_wait_us` for a batch to fill when the
//! source batches), runs the source once per batch and answers each client.
//!
//! The same loop serves two transports behind one client API ([`crate::client`]):
//! - [`ipc`]: iceoryx2 request/response between processes (`hvacrl mask-service`);
//! - [`thread`]: crossbeam channels to a thread of this process (one-process mode).
//!
//! [`local`] is the client API without a service: the source answers in the asking thread
//! (`[mask_service] placement = "worker"`).

pub mod ipc;
pub mod local;
pub mod thread;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hvacrl_config::{FallbackPolicy, MaskServiceConfig};
use hvacrl_schema::{layout::ObsWindow, MaskRequest, MaskResponse, MaskSourceKind, MaskStatus};
use serde::Serialize;

use crate::cache::{CacheReport, MaskCache};
use crate::source::MaskSource;
use crate::stats::{Counter, Histogram, HistogramExport};

/// The service's settings, from `[mask_service]`.
#[derive(Clone, Debug, PartialEq)]
pub struct ServiceSettings {
    /// Largest batch given to the source at once.
    pub max_batch: usize,
    /// Longest a request waits for its batch to fill (batching sources only).
    pub max_wait: Duration,
    /// Clients the service admits at once.
    pub max_clients: usize,
    /// Requests one client may have in flight.
    pub max_requests_per_client: usize,
    /// How long a client waits for an answer before its fallback.
    pub request_timeout: Duration,
    /// What a client applies on a timeout.
    pub fallback: FallbackPolicy,
}

impl ServiceSettings {
    /// The settings the config names.
    pub fn from_config(cfg: &MaskServiceConfig) -> ServiceSettings {
        ServiceSettings {
            max_batch: cfg.max_batch.max(1) as usize,
            max_wait: Duration::from_micros(cfg.max_wait_us),
            max_clients: cfg.max_clients.max(1) as usize,
            max_requests_per_client: cfg.max_requests_per_client.max(1) as usize,
            request_timeout: Duration::from_millis(cfg.request_timeout_ms.max(1)),
            fallback: cfg.fallback,
        }
    }
}

/// Counts and latencies of a running service.
#[derive(Debug, Default)]
pub struct ServiceStats {
    /// Requests received.
    pub requests: Counter,
    /// Requests answered with a mask.
    pub answered: Counter,
    /// Requests refused for another schema fingerprint.
    pub refused: Counter,
    /// Requests the source failed on.
    pub failed: Counter,
    /// Answers not delivered because the client had gone (died or dropped the request).
    pub undeliverable: Counter,
    /// Batches run through the source.
    pub batches: Counter,
    /// States in those batches.
    pub batched_states: Counter,
    /// Dead nodes (crashed clients or servers) whose resources were cleaned.
    pub dead_nodes_cleaned: Counter,
    /// Arrival to answer, per request.
    pub request_latency: Histogram,
    /// Source time per batch.
    pub batch_latency: Histogram,
}

/// A snapshot of a service's statistics (written as JSON by `hvacrl mask-service`).
#[derive(Clone, Debug, Serialize)]
pub struct ServiceReport {
    /// Source name (`llm`, `knn`, `cache+llm`, `full`, `fixed`).
    pub source: String,
    /// Requests received.
    pub requests: u64,
    /// Answered with a mask.
    pub answered: u64,
    /// Refused (schema fingerprint).
    pub refused: u64,
    /// Source failures.
    pub failed: u64,
    /// Answers whose client had gone.
    pub undeliverable: u64,
    /// Batches.
    pub batches: u64,
    /// Mean batch size.
    pub mean_batch: f64,
    /// Dead nodes cleaned.
    pub dead_nodes_cleaned: u64,
    /// Arrival to answer.
    pub request_latency: HistogramExport,
    /// Source time per batch.
    pub batch_latency: HistogramExport,
    /// The cache, when there is one.
    pub cache: Option<CacheReport>,
}

/// A request waiting in the service, with the transport's handle to answer it.
pub struct Queued<P> {
    /// The request.
    pub req: MaskRequest,
    /// The transport's handle for the answer.
    pub reply_to: P,
    /// When it was taken from the transport.
    pub arrived: Instant,
}

/// What the service loop needs from a transport.
pub trait ServerPort {
    /// The handle an answer goes to.
    type Reply;

    /// Move every waiting request into `out`.
    fn poll(&mut self, out: &mut Vec<Queued<Self::Reply>>) -> Result<(), ServiceError>;

    /// Answer one request of client `client_id`; false when the client is gone.
    fn reply(&mut self, to: Self::Reply, client_id: u32, resp: &MaskResponse) -> bool;

    /// Wait up to `timeout` for requests (may return early).
    fn idle(&mut self, timeout: Duration);

    /// Periodic cleanup (dead iceoryx2 nodes); returns how many were cleaned.
    fn housekeeping(&mut self) -> u64 {
        0
    }

    /// Whether the transport asks the loop to end (a termination signal).
    fn should_stop(&self) -> bool {
        false
    }
}

/// Why the service stopped or could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// iceoryx2 refused an operation (the message names the node or service).
    #[error(transparent)]
    Ipc(#[from] hvacrl_ipc::IpcError),
    /// The machine cannot provide what the config asks for.
    #[error("{0}")]
    Limits(String),
    /// The one-process service thread died.
    #[error("the mask service thread {0}")]
    Thread(String),
}

/// The batched mask service over any transport.
pub struct Service {
    source: Arc<dyn MaskSource>,
    source_name: String,
    cache: Option<Arc<MaskCache>>,
    settings: ServiceSettings,
    fingerprint: u64,
    stats: Arc<ServiceStats>,
}

impl Service {
    /// A service answering from `source` (named as in config), with `cache` when the source
    /// is a [`crate::cache::CachedSource`] whose statistics should be reported.
    pub fn new(
        source: Arc<dyn MaskSource>,
        source_name: &str,
        cache: Option<Arc<MaskCache>>,
        settings: ServiceSettings,
    ) -> Service {
        Service {
            source,
            source_name: source_name.to_string(),
            cache,
            settings,
            fingerprint: hvacrl_schema::schema_fingerprint(),
            stats: Arc::new(ServiceStats::default()),
        }
    }

    /// Answer under another fingerprint (tests of the refusal path only).
    #[doc(hidden)]
    pub fn with_fingerprint(mut self, fingerprint: u64) -> Service {
        self.fingerprint = fingerprint;
        self
    }

    /// The settings.
    pub fn settings(&self) -> &ServiceSettings {
        &self.settings
    }

    /// Live statistics (shared with the loop).
    pub fn stats(&self) -> Arc<ServiceStats> {
        self.stats.clone()
    }

    /// A snapshot of the statistics.
    pub fn report(&self) -> ServiceReport {
        report(&self.stats, &self.source_name, self.cache.as_deref())
    }

    fn response(&self, req: &MaskRequest, status: MaskStatus) -> MaskResponse {
        response_to(req, status, &*self.source, self.fingerprint)
    }

    fn send<P: ServerPort>(&self, port: &mut P, q: Queued<P::Reply>, mut resp: MaskResponse) {
        let waited = q.arrived.elapsed();
        resp.service_latency_us = waited.as_micros().min(u32::MAX as u128) as u32;
        self.stats.request_latency.record(waited);
        if !port.reply(q.reply_to, q.req.client_id, &resp) {
            self.stats.undeliverable.add(1);
        }
    }

    /// Handle the requests from `queue[from..]` that need no batch: refusals and cache hits.
    fn triage<P: ServerPort>(&self, port: &mut P, queue: &mut Vec<Queued<P::Reply>>, from: usize) {
        let mut i = from;
        while i < queue.len() {
            let req = queue[i].req;
            self.stats.requests.add(1);
            if req.schema_fingerprint != self.fingerprint {
                self.stats.refused.add(1);
                tracing::warn!(
                    "refused mask request {} from client {}: schema fingerprint {:#018x}, this service has {:#018x}",
                    req.request_id,
                    req.client_id,
                    req.schema_fingerprint,
                    self.fingerprint
                );
                let resp = self.response(&req, MaskStatus::FingerprintMismatch);
                let q = queue.remove(i);
                self.send(port, q, resp);
                continue;
            }
            if let Some(mask) = self.source.lookup(&req.obs) {
                let mut resp = self.response(&req, MaskStatus::Ok);
                resp.mask = mask.bits();
                resp.source = MaskSourceKind::Cache as u8;
                self.stats.answered.add(1);
                let q = queue.remove(i);
                self.send(port, q, resp);
                continue;
            }
            i += 1;
        }
    }

    fn run_batch<P: ServerPort>(&self, port: &mut P, queue: &mut Vec<Queued<P::Reply>>) {
        let n = queue.len().min(self.settings.max_batch);
        let batch: Vec<Queued<P::Reply>> = queue.drain(..n).collect();
        let obs: Vec<ObsWindow> = batch.iter().map(|q| q.req.obs).collect();
        let t = Instant::now();
        let answers = self.source.answer_misses(&obs);
        self.stats.batch_latency.record(t.elapsed());
        self.stats.batches.add(1);
        self.stats.batched_states.add(n as u64);
        for (q, a) in batch.into_iter().zip(answers) {
            let resp = match a {
                Ok((mask, kind)) => {
                    self.stats.answered.add(1);
                    let mut r = self.response(&q.req, MaskStatus::Ok);
                    r.mask = mask.bits();
                    r.source = kind as u8;
                    r
                }
                Err(e) => {
                    self.stats.failed.add(1);
                    tracing::warn!("mask source failed on request {}: {e}", q.req.request_id);
                    self.response(&q.req, MaskStatus::SourceFailed)
                }
            };
            self.send(port, q, resp);
        }
    }

    /// Serve until `stop` is set.
    pub fn run<P: ServerPort>(&self, port: &mut P, stop: &AtomicBool) -> Result<(), ServiceError> {
        let mut queue: Vec<Queued<P::Reply>> = Vec::with_capacity(self.settings.max_batch * 2);
        let mut last_housekeeping = Instant::now();
        let batches = self.source.batches();
        while !stop.load(Ordering::Relaxed) && !port.should_stop() {
            let before = queue.len();
            port.poll(&mut queue)?;
            if queue.len() > before {
                self.triage(port, &mut queue, before);
            }
            if last_housekeeping.elapsed() >= Duration::from_millis(500) {
                self.stats.dead_nodes_cleaned.add(port.housekeeping());
                last_housekeeping = Instant::now();
            }
            let Some(oldest) = queue.first().map(|q| q.arrived) else {
                port.idle(Duration::from_millis(1));
                continue;
            };
            let age = oldest.elapsed();
            if !batches || queue.len() >= self.settings.max_batch || age >= self.settings.max_wait {
                self.run_batch(port, &mut queue);
            } else {
                port.idle((self.settings.max_wait - age).min(Duration::from_micros(200)));
            }
        }
        // Answer what is left rather than leave clients to time out.
        while !queue.is_empty() {
            self.run_batch(port, &mut queue);
        }
        Ok(())
    }
}

/// The answer to `req` from `source` under schema `fingerprint`, with `status`: the full
/// mask (the caller puts the answer's mask in), the source's tag and model version. The
/// service and the in-worker transport ([`local`]) both answer with it.
pub fn response_to(
    req: &MaskRequest,
    status: MaskStatus,
    source: &dyn MaskSource,
    fingerprint: u64,
) -> MaskResponse {
    MaskResponse {
        request_id: req.request_id,
        model_version: source.model_version(),
        mask: hvacrl_schema::Mask::FULL.bits(),
        service_latency_us: 0,
        source: source.kind() as u8,
        status: status as u8,
        _pad: [0; 6],
        service_fingerprint: fingerprint,
    }
}

/// A statistics snapshot.
pub fn report(stats: &ServiceStats, source: &str, cache: Option<&MaskCache>) -> ServiceReport {
    let batches = stats.batches.get();
    ServiceReport {
        source: source.to_string(),
        requests: stats.requests.get(),
        answered: stats.answered.get(),
        refused: stats.refused.get(),
        failed: stats.failed.get(),
        undeliverable: stats.undeliverable.get(),
        batches,
        mean_batch: if batches > 0 {
            stats.batched_states.get() as f64 / batches as f64
        } else {
            0.0
        },
        dead_nodes_cleaned: stats.dead_nodes_cleaned.get(),
        request_latency: stats.request_latency.export(),
        batch_latency: stats.batch_latency.export(),
        cache: cache.map(|c| c.report()),
    }
}
