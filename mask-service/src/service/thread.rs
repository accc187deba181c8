//! One-process mode: the same [`Service`] loop on a thread, fed by crossbeam channels, with
//! clients that speak the same [`ClientTransport`] API as the iceoryx2 ones.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam::channel::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use hvacrl_schema::{MaskRequest, MaskResponse};

use super::{Queued, ServerPort, Service, ServiceError, ServiceReport};
use crate::client::{ClientTransport, Fallback, MaskClient, Sent};

type Envelope = (MaskRequest, Sender<MaskResponse>);

struct ChannelPort {
    rx: Receiver<Envelope>,
    stash: Option<Envelope>,
    closed: bool,
}

impl ServerPort for ChannelPort {
    type Reply = Sender<MaskResponse>;

    fn poll(&mut self, out: &mut Vec<Queued<Self::Reply>>) -> Result<(), ServiceError> {
        let now = Instant::now();
        if let Some((req, reply_to)) = self.stash.take() {
            out.push(Queued {
                req,
                reply_to,
                arrived: now,
            });
        }
        loop {
            match self.rx.try_recv() {
                Ok((req, reply_to)) => out.push(Queued {
                    req,
                    reply_to,
                    arrived: now,
                }),
                Err(TryRecvError::Empty) => return Ok(()),
                Err(TryRecvError::Disconnected) => {
                    self.closed = true;
                    return Ok(());
                }
            }
        }
    }

    fn reply(&mut self, to: Self::Reply, _client_id: u32, resp: &MaskResponse) -> bool {
        to.send(*resp).is_ok()
    }

    fn idle(&mut self, timeout: Duration) {
        match self.rx.recv_timeout(timeout) {
            Ok(env) => self.stash = Some(env),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => self.closed = true,
        }
    }

    fn should_stop(&self) -> bool {
        self.closed && self.stash.is_none()
    }
}

/// A mask service running on a thread of this process.
pub struct ThreadService {
    tx: Option<Sender<Envelope>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<Result<(), ServiceError>>>,
    service: Arc<Service>,
}

impl ThreadService {
    /// Start `service` on a thread.
    pub fn spawn(service: Service) -> ThreadService {
        let service = Arc::new(service);
        let (tx, rx) = channel::unbounded::<Envelope>();
        let stop = Arc::new(AtomicBool::new(false));
        let (svc, st) = (service.clone(), stop.clone());
        let handle = std::thread::Builder::new()
            .name("hvacrl-mask-service".into())
            .spawn(move || {
                let mut port = ChannelPort {
                    rx,
                    stash: None,
                    closed: false,
                };
                svc.run(&mut port, &st)
            })
            .ok();
        ThreadService {
            tx: Some(tx),
            stop,
            handle,
            service,
        }
    }

    /// A client of this service.
    pub fn client(&self, fallback: Fallback) -> MaskClient {
        self.connector().client(fallback)
    }

    /// A handle that other threads use to make their own clients (a [`MaskClient`] stays on
    /// the thread that made it, as an iceoryx2 one must).
    pub fn connector(&self) -> ThreadConnector {
        ThreadConnector {
            tx: self.tx.clone(),
            settings: self.service.settings().clone(),
        }
    }

    /// Statistics so far.
    pub fn report(&self) -> ServiceReport {
        self.service.report()
    }

    /// Stop the thread (answering what is queued) and return its statistics.
    pub fn shutdown(mut self) -> Result<ServiceReport, ServiceError> {
        self.stop_thread()?;
        Ok(self.service.report())
    }

    fn stop_thread(&mut self) -> Result<(), ServiceError> {
        self.stop.store(true, Ordering::Relaxed);
        self.tx = None;
        match self.handle.take().map(|h| h.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(ServiceError::Thread("panicked".into())),
            None => Ok(()),
        }
    }
}

impl Drop for ThreadService {
    fn drop(&mut self) {
        let _ = self.stop_thread();
    }
}

/// Makes clients of a [`ThreadService`] on any thread.
#[derive(Clone)]
pub struct ThreadConnector {
    tx: Option<Sender<Envelope>>,
    settings: super::ServiceSettings,
}

impl ThreadConnector {
    /// A client of the service.
    pub fn client(&self, fallback: Fallback) -> MaskClient {
        let (rtx, rrx) = channel::unbounded();
        let transport = ChannelClient {
            tx: self.tx.clone(),
            reply_tx: rtx,
            reply_rx: rrx,
        };
        MaskClient::new(Box::new(transport), &self.settings, fallback)
    }
}

struct ChannelClient {
    tx: Option<Sender<Envelope>>,
    reply_tx: Sender<MaskResponse>,
    reply_rx: Receiver<MaskResponse>,
}

impl ClientTransport for ChannelClient {
    fn send(&mut self, req: &MaskRequest) -> Result<Sent, String> {
        match &self.tx {
            Some(tx) => match tx.send((*req, self.reply_tx.clone())) {
                Ok(()) => Ok(Sent::Queued),
                Err(_) => Ok(Sent::NoServer),
            },
            None => Ok(Sent::NoServer),
        }
    }

    fn poll(&mut self, out: &mut Vec<MaskResponse>) {
        out.extend(self.reply_rx.try_iter());
    }

    fn abandon(&mut self, _request_id: u64) {}

    fn wait(&mut self, remaining: Duration) {
        if let Ok(r) = self.reply_rx.recv_timeout(remaining) {
            // Put it back for the next poll.
            let _ = self.reply_tx.send(r);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cache::{CachedSource, MaskCache, Quantisation};
    use crate::client::{FallbackReason, MaskQuery};
    use crate::service::ServiceSettings;
    use crate::source::{FixedSource, MaskSource, MaskSourceError};
    use hvacrl_config::FallbackPolicy;
    use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
    use hvacrl_schema::{Mask, MaskSourceKind};
    use std::sync::Mutex;

    fn settings(max_batch: usize, max_wait_ms: u64) -> ServiceSettings {
        ServiceSettings {
            max_batch,
            max_wait: Duration::from_millis(max_wait_ms),
            max_clients: 8,
            max_requests_per_client: 64,
            request_timeout: Duration::from_secs(10),
            fallback: FallbackPolicy::Full,
        }
    }

    fn obs(i: usize) -> ObsWindow {
        let mut o = [0f32; OBS_DIM];
        o[OBS_DIM - 26] = 20.0 + i as f32; // newest step's first zone temperature
        o
    }

    /// A batching source that records the size of every batch it is given.
    struct Recorder {
        sizes: Mutex<Vec<usize>>,
    }

    impl MaskSource for Recorder {
        fn kind(&self) -> MaskSourceKind {
            MaskSourceKind::Llm
        }
        fn batches(&self) -> bool {
            true
        }
        fn mask(&self, _: &ObsWindow) -> Result<Mask, MaskSourceError> {
            Ok(Mask::FULL)
        }
        fn masks(&self, batch: &[ObsWindow]) -> Vec<Result<Mask, MaskSourceError>> {
            if let Ok(mut s) = self.sizes.lock() {
                s.push(batch.len());
            }
            batch.iter().map(|_| Ok(Mask::FULL)).collect()
        }
    }

    #[test]
    fn batches_are_capped_and_a_lone_request_waits_at_most_max_wait() {
        let rec = Arc::new(Recorder {
            sizes: Mutex::new(Vec::new()),
        });
        // 20 requests in flight at once, max_batch 8: batches of 8, 8 and 4 (the last one
        // after waiting up to max_wait for more).
        let svc = ThreadService::spawn(Service::new(rec.clone(), "llm", None, settings(8, 50)));
        let mut c = svc.client(Fallback::Full);
        let windows: Vec<ObsWindow> = (0..20).map(obs).collect();
        let qs: Vec<MaskQuery<'_>> = windows
            .iter()
            .enumerate()
            .map(|(i, o)| MaskQuery {
                env_id: i as u32,
                day_of_year: 0,
                minute_of_day: 0,
                obs: o,
            })
            .collect();
        let t = Instant::now();
        let answers = c.request_many(&qs).expect("answers");
        assert!(answers.iter().all(|a| a.fallback.is_none()));
        let sizes = rec.sizes.lock().expect("sizes").clone();
        assert_eq!(sizes.iter().sum::<usize>(), 20);
        assert!(sizes.iter().all(|&n| n <= 8), "{sizes:?}");
        assert!(sizes.len() >= 3, "{sizes:?}");
        // One request alone is answered after about max_wait, not never and not at once.
        let t1 = Instant::now();
        let a = c.request(qs[0]).expect("answer");
        let waited = t1.elapsed();
        assert!(a.fallback.is_none());
        assert!(
            waited >= Duration::from_millis(45) && waited < Duration::from_secs(2),
            "{waited:?}"
        );
        assert!(t.elapsed() < Duration::from_secs(5));
        let rep = svc.shutdown().expect("shutdown");
        assert_eq!(rep.answered, 21);
        assert_eq!(rep.batches as usize, sizes.len() + 1);
    }

    #[test]
    fn one_process_mode_serves_the_cache_and_the_same_client_api() {
        let m = Mask::from_zone_sets([3, 6, 12, 1, 2, 4, 8]).expect("mask");
        let quant = Quantisation {
            temp_step_c: 0.5,
            occupancy_step: 1.0,
            outdoor_step_c: 1.0,
            time_step_min: 60.0,
            prev_levels: true,
        };
        let cache = Arc::new(MaskCache::new(quant, "fixed", 1, 1000));
        let src = Arc::new(CachedSource::new(Arc::new(FixedSource(m)), cache.clone()));
        let svc = ThreadService::spawn(Service::new(
            src,
            "cache+llm",
            Some(cache.clone()),
            settings(32, 1),
        ));
        let handles: Vec<_> = (0..4)
            .map(|t| {
                let conn = svc.connector();
                std::thread::spawn(move || {
                    let mut c = conn.client(Fallback::Full);
                    let windows: Vec<ObsWindow> = (0..10).map(|i| obs(t * 10 + i)).collect();
                    let mut sources = Vec::new();
                    for _ in 0..2 {
                        for o in &windows {
                            let a = c
                                .request(MaskQuery {
                                    env_id: 0,
                                    day_of_year: 0,
                                    minute_of_day: 0,
                                    obs: o,
                                })
                                .expect("answer");
                            assert_eq!(a.mask, m);
                            sources.push(a.source);
                        }
                    }
                    sources
                })
            })
            .collect();
        for h in handles {
            let sources = h.join().expect("client");
            // First pass: the model (tagged by its kind); second pass: all cache hits.
            assert!(sources[..10].iter().all(|&s| s == MaskSourceKind::Fallback
                || s == MaskSourceKind::Full
                || s == MaskSourceKind::Cache));
            assert!(
                sources[10..].iter().all(|&s| s == MaskSourceKind::Cache),
                "{sources:?}"
            );
        }
        let rep = svc.shutdown().expect("shutdown");
        let cache_rep = rep.cache.expect("cache report");
        assert_eq!(cache_rep.entries, 40);
        assert_eq!(cache_rep.hits, 40);
        assert_eq!(cache_rep.misses, 40);
        assert!(cache_rep.hit_latency.summary.p50_us < 50.0, "{cache_rep:?}");
    }

    #[test]
    fn a_stopped_thread_service_means_fallbacks_not_hangs() {
        let svc = ThreadService::spawn(Service::new(
            Arc::new(FixedSource(Mask::FULL)),
            "full",
            None,
            settings(4, 1),
        ));
        let mut c = svc.client(Fallback::Last);
        drop(svc);
        let o = obs(0);
        let a = c
            .request(MaskQuery {
                env_id: 0,
                day_of_year: 0,
                minute_of_day: 0,
                obs: &o,
            })
            .expect("fallback");
        assert_eq!(a.fallback, Some(FallbackReason::NoService));
    }
}
