//! The mask service's client: one API over both transports (iceoryx2 between processes, a
//! channel to a thread in one-process mode), with the failure behaviour of issue #6.
//!
//! - A request not answered within `[mask_service] request_timeout_ms` gets the configured
//!   fallback (`full`: every action; `last`: the environment's last served mask; `knn`: the
//!   kNN labels computed in the client) and is counted. So is a request sent while no
//!   service is up, which falls back at once.
//! - A service that restarts is picked up by the same client: iceoryx2 connects the client
//!   port to the new server on the next request.
//! - A refusal for another schema fingerprint is an error naming both fingerprints: it is
//!   a build mismatch, and no fallback hides it.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use hvacrl_config::FallbackPolicy;
use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{Mask, MaskRequest, MaskResponse, MaskSourceKind, MaskStatus};
use serde::Serialize;

use crate::service::ServiceSettings;
use crate::source::MaskSource;
use crate::stats::{Counter, Histogram, LatencySummary};

/// What a transport reports after sending a request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sent {
    /// A server has it.
    Queued,
    /// No server is connected: it will not be answered.
    NoServer,
}

/// What the client needs from a transport.
pub trait ClientTransport {
    /// Send a request; answers arrive through [`ClientTransport::poll`].
    fn send(&mut self, req: &MaskRequest) -> Result<Sent, String>;

    /// Move every answer that has arrived into `out`.
    fn poll(&mut self, out: &mut Vec<MaskResponse>);

    /// Forget a request that timed out (its answer, if it comes, is dropped).
    fn abandon(&mut self, request_id: u64);

    /// Wait a little for answers (`remaining` is the time left before the deadline).
    fn wait(&mut self, remaining: Duration);

    /// Something went wrong with the server (a timeout): clean up after dead processes so a
    /// restarted service can take over.
    fn recover(&mut self) {}

    /// The client id the transport registered with the service (its wake-up channel), if
    /// it chose one.
    fn client_id(&self) -> Option<u32> {
        None
    }
}

/// A client id unique within this host: the process id and a counter.
pub fn next_client_id() -> u32 {
    let n = NEXT_CLIENT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    std::process::id().wrapping_mul(1024).wrapping_add(n)
}

/// One state to ask about.
#[derive(Clone, Copy, Debug)]
pub struct MaskQuery<'a> {
    /// Environment id (for the `last` fallback).
    pub env_id: u32,
    /// Day of year of the episode's recorded day.
    pub day_of_year: u32,
    /// Minute of the day.
    pub minute_of_day: u32,
    /// The observation window.
    pub obs: &'a ObsWindow,
}

/// Why an answer is a fallback.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum FallbackReason {
    /// No answer within the timeout.
    Timeout,
    /// No service was connected.
    NoService,
    /// The transport refused the request (e.g. too many in flight).
    SendFailed,
    /// The service's source failed on the state.
    SourceFailed,
}

/// One answer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskAnswer {
    /// The mask to act in.
    pub mask: Mask,
    /// Where it came from (`fallback` for fallbacks).
    pub source: MaskSourceKind,
    /// Model version the service reported (0 for fallbacks).
    pub model_version: u64,
    /// Request to answer (or to fallback).
    pub round_trip: Duration,
    /// Why it is a fallback, when it is one.
    pub fallback: Option<FallbackReason>,
}

/// An error no fallback should hide.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MaskClientError {
    /// The service runs another wire schema.
    #[error("the mask service refused the request: this client has schema fingerprint {ours:#018x}, the service has {theirs:#018x}; rebuild both from the same hvacrl version")]
    FingerprintMismatch { ours: u64, theirs: u64 },
    /// The configuration asks for something this client cannot do.
    #[error("mask client: {0}")]
    Config(String),
}

/// Counts and latencies of a client.
#[derive(Debug, Default)]
pub struct ClientStats {
    /// Requests made.
    pub requests: Counter,
    /// Answered by the service.
    pub answered: Counter,
    /// Fallbacks after a timeout.
    pub timeouts: Counter,
    /// Fallbacks because no service was up.
    pub no_service: Counter,
    /// Fallbacks because the transport refused the request.
    pub send_failed: Counter,
    /// Fallbacks because the source failed.
    pub source_failed: Counter,
    /// Answers that came after their request timed out (dropped).
    pub late: Counter,
    /// Answers served from the service's cache.
    pub cache_hits: Counter,
    /// Round trip of answered requests.
    pub round_trip: Histogram,
}

/// A snapshot of [`ClientStats`].
#[derive(Clone, Debug, Serialize)]
pub struct ClientReport {
    /// Requests made.
    pub requests: u64,
    /// Answered by the service.
    pub answered: u64,
    /// Fallbacks after a timeout.
    pub timeouts: u64,
    /// Fallbacks because no service was up.
    pub no_service: u64,
    /// Fallbacks because the transport refused the request.
    pub send_failed: u64,
    /// Fallbacks because the source failed.
    pub source_failed: u64,
    /// Answers that came too late.
    pub late: u64,
    /// Answers from the service's cache.
    pub cache_hits: u64,
    /// Round trip of answered requests.
    pub round_trip: LatencySummary,
}

impl ClientStats {
    /// Fallbacks of every kind.
    pub fn fallbacks(&self) -> u64 {
        self.timeouts.get()
            + self.no_service.get()
            + self.send_failed.get()
            + self.source_failed.get()
    }

    /// A snapshot.
    pub fn report(&self) -> ClientReport {
        ClientReport {
            requests: self.requests.get(),
            answered: self.answered.get(),
            timeouts: self.timeouts.get(),
            no_service: self.no_service.get(),
            send_failed: self.send_failed.get(),
            source_failed: self.source_failed.get(),
            late: self.late.get(),
            cache_hits: self.cache_hits.get(),
            round_trip: self.round_trip.summary(),
        }
    }
}

/// The fallback a client applies.
#[derive(Clone)]
pub enum Fallback {
    /// Every action allowed.
    Full,
    /// The environment's last served mask (full before the first).
    Last,
    /// Masks from a local source (the kNN labels).
    Local(Arc<dyn MaskSource>),
}

impl std::fmt::Debug for Fallback {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Fallback::Full => write!(f, "Full"),
            Fallback::Last => write!(f, "Last"),
            Fallback::Local(s) => write!(f, "Local({})", s.kind().name()),
        }
    }
}

impl Fallback {
    /// The fallback the config names; `knn` needs the kNN source.
    pub fn from_policy(
        policy: FallbackPolicy,
        knn: Option<Arc<dyn MaskSource>>,
    ) -> Result<Fallback, MaskClientError> {
        Ok(match policy {
            FallbackPolicy::Full => Fallback::Full,
            FallbackPolicy::Last => Fallback::Last,
            FallbackPolicy::Knn => Fallback::Local(knn.ok_or_else(|| {
                MaskClientError::Config(
                    "[mask_service] fallback = \"knn\" needs the kNN index in the client; build it \
                     from the record or choose fallback = \"full\" or \"last\""
                        .into(),
                )
            })?),
        })
    }
}

static NEXT_CLIENT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);

/// A mask-service client over any transport.
pub struct MaskClient {
    transport: Box<dyn ClientTransport>,
    timeout: Duration,
    fallback: Fallback,
    fingerprint: u64,
    client_id: u32,
    next_id: u64,
    last: HashMap<u32, Mask>,
    stats: Arc<ClientStats>,
    inbox: Vec<MaskResponse>,
}

impl MaskClient {
    /// A client over `transport` with the settings' timeout and `fallback`.
    pub fn new(
        transport: Box<dyn ClientTransport>,
        settings: &ServiceSettings,
        fallback: Fallback,
    ) -> MaskClient {
        let client_id = transport.client_id().unwrap_or_else(next_client_id);
        MaskClient {
            transport,
            timeout: settings.request_timeout,
            fallback,
            fingerprint: hvacrl_schema::schema_fingerprint(),
            client_id,
            next_id: 1,
            last: HashMap::new(),
            stats: Arc::new(ClientStats::default()),
            inbox: Vec::new(),
        }
    }

    /// Send under another fingerprint (tests of the refusal path only).
    #[doc(hidden)]
    pub fn with_fingerprint(mut self, fingerprint: u64) -> MaskClient {
        self.fingerprint = fingerprint;
        self
    }

    /// Another timeout.
    pub fn with_timeout(mut self, timeout: Duration) -> MaskClient {
        self.timeout = timeout;
        self
    }

    /// Live statistics.
    pub fn stats(&self) -> Arc<ClientStats> {
        self.stats.clone()
    }

    /// The mask for one state.
    pub fn request(&mut self, q: MaskQuery<'_>) -> Result<MaskAnswer, MaskClientError> {
        let mut v = self.request_many(std::slice::from_ref(&q))?;
        v.pop()
            .ok_or_else(|| MaskClientError::Config("no answer".into()))
    }

    fn fallback_mask(&self, q: &MaskQuery<'_>) -> Mask {
        match &self.fallback {
            Fallback::Full => Mask::FULL,
            Fallback::Last => self.last.get(&q.env_id).copied().unwrap_or(Mask::FULL),
            Fallback::Local(src) => src.mask(q.obs).unwrap_or(Mask::FULL),
        }
    }

    fn fall_back(&self, q: &MaskQuery<'_>, reason: FallbackReason, since: Instant) -> MaskAnswer {
        let c = match reason {
            FallbackReason::Timeout => &self.stats.timeouts,
            FallbackReason::NoService => &self.stats.no_service,
            FallbackReason::SendFailed => &self.stats.send_failed,
            FallbackReason::SourceFailed => &self.stats.source_failed,
        };
        c.add(1);
        MaskAnswer {
            mask: self.fallback_mask(q),
            source: MaskSourceKind::Fallback,
            model_version: 0,
            round_trip: since.elapsed(),
            fallback: Some(reason),
        }
    }

    /// Masks for several states at once (one per environment of a worker): all requests
    /// go out before the client waits, so the service can batch them. More than
    /// `[mask_service] max_requests_per_client` at once: the excess falls back
    /// (`SendFailed`).
    pub fn request_many(
        &mut self,
        queries: &[MaskQuery<'_>],
    ) -> Result<Vec<MaskAnswer>, MaskClientError> {
        let start = Instant::now();
        let mut answers: Vec<Option<MaskAnswer>> = vec![None; queries.len()];
        let mut waiting: HashMap<u64, usize> = HashMap::with_capacity(queries.len());
        for (i, q) in queries.iter().enumerate() {
            self.stats.requests.add(1);
            let id = self.next_id;
            self.next_id += 1;
            let req = MaskRequest {
                schema_fingerprint: self.fingerprint,
                request_id: id,
                client_id: self.client_id,
                env_id: q.env_id,
                day_of_year: q.day_of_year,
                minute_of_day: q.minute_of_day,
                obs: *q.obs,
                _pad: [0; hvacrl_schema::wire::MASK_REQUEST_PAD],
            };
            match self.transport.send(&req) {
                Ok(Sent::Queued) => {
                    waiting.insert(id, i);
                }
                Ok(Sent::NoServer) => {
                    self.transport.abandon(id);
                    answers[i] = Some(self.fall_back(q, FallbackReason::NoService, start));
                }
                Err(e) => {
                    tracing::debug!("mask request {id} not sent: {e}");
                    answers[i] = Some(self.fall_back(q, FallbackReason::SendFailed, start));
                }
            }
        }
        let deadline = start + self.timeout;
        let mut refused = None;
        while !waiting.is_empty() {
            self.inbox.clear();
            self.transport.poll(&mut self.inbox);
            for r in std::mem::take(&mut self.inbox) {
                let Some(i) = waiting.remove(&r.request_id) else {
                    self.stats.late.add(1);
                    continue;
                };
                let q = &queries[i];
                let answer = match (r.status(), r.mask(), r.source()) {
                    (Ok(MaskStatus::Ok), Ok(mask), Ok(source)) => {
                        self.stats.answered.add(1);
                        if source == MaskSourceKind::Cache {
                            self.stats.cache_hits.add(1);
                        }
                        let rt = start.elapsed();
                        self.stats.round_trip.record(rt);
                        self.last.insert(q.env_id, mask);
                        MaskAnswer {
                            mask,
                            source,
                            model_version: r.model_version,
                            round_trip: rt,
                            fallback: None,
                        }
                    }
                    (Ok(MaskStatus::FingerprintMismatch), _, _) => {
                        // Not a fallback: the whole call is an error (below).
                        refused = Some(r.service_fingerprint);
                        MaskAnswer {
                            mask: Mask::FULL,
                            source: MaskSourceKind::Fallback,
                            model_version: 0,
                            round_trip: start.elapsed(),
                            fallback: None,
                        }
                    }
                    _ => self.fall_back(q, FallbackReason::SourceFailed, start),
                };
                answers[i] = Some(answer);
            }
            if waiting.is_empty() {
                break;
            }
            let now = Instant::now();
            if now >= deadline {
                let ids: Vec<(u64, usize)> = waiting.drain().collect();
                for (id, i) in ids {
                    self.transport.abandon(id);
                    answers[i] = Some(self.fall_back(&queries[i], FallbackReason::Timeout, start));
                }
                self.transport.recover();
                break;
            }
            self.transport.wait(deadline - now);
        }
        if let Some(theirs) = refused {
            return Err(MaskClientError::FingerprintMismatch {
                ours: self.fingerprint,
                theirs,
            });
        }
        Ok(answers
            .into_iter()
            .enumerate()
            .map(|(i, a)| {
                a.unwrap_or_else(|| self.fall_back(&queries[i], FallbackReason::Timeout, start))
            })
            .collect())
    }
}
