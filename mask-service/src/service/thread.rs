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

    fn reply(&mut self, to: Self::Reply, resp: &MaskResponse) -> bool {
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
        let (rtx, rrx) = channel::unbounded();
        let transport = ChannelClient {
            tx: self.tx.clone(),
            reply_tx: rtx,
            reply_rx: rrx,
        };
        MaskClient::new(Box::new(transport), self.service.settings(), fallback)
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
            Some(Err(_)) => Err(ServiceError::Limits(
                "the mask service thread panicked".into(),
            )),
            None => Ok(()),
        }
    }
}

impl Drop for ThreadService {
    fn drop(&mut self) {
        let _ = self.stop_thread();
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
