//! The mask service over iceoryx2 request/response, service `<run>/mask`.
//!
//! Server and clients open the service with the same limits from `[mask_service]`
//! (clients, requests in flight per client, nodes), so either may start first; a service
//! left with other limits by another configuration is refused with a message naming the
//! keys. Before that, [`check_limits`] checks that the machine can provide them: open files
//! (iceoryx2 maps one shared-memory segment per connection) and `/dev/shm` space.
//!
//! Crashed processes leave their iceoryx2 nodes behind; the server cleans dead nodes at
//! start and every half second, so a `kill -9`'d client frees its slot and a restarted
//! server can take over the service of one that died.

use std::collections::HashMap;
use std::time::Duration;

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::node::Node;
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory;

use hvacrl_ipc::{cleanup_dead_nodes, names, node, parse_service_name, IpcError, Port};
use hvacrl_schema::{MaskRequest, MaskResponse};

use super::{Queued, ServerPort, ServiceError, ServiceSettings};
use crate::client::{ClientTransport, Sent};

type Factory = PortFactory<ipc::Service, MaskRequest, (), MaskResponse, ()>;
type IoxServer = Server<ipc::Service, MaskRequest, (), MaskResponse, ()>;
type IoxActive = ActiveRequest<ipc::Service, MaskRequest, (), MaskResponse, ()>;
type IoxClient = Client<ipc::Service, MaskRequest, (), MaskResponse, ()>;
type IoxPending = PendingResponse<ipc::Service, MaskRequest, (), MaskResponse, ()>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// The event service a client waits on: the server notifies it after each answer, so a
/// waiting client sleeps in the kernel instead of polling.
fn wake_service(
    node: &Node<ipc::Service>,
    run: &str,
    client_id: u32,
) -> Result<EventFactory, IpcError> {
    let raw = names::mask_wake(run, client_id);
    node.service_builder(&parse_service_name(&raw)?)
        .event()
        .max_listeners(2)
        .max_notifiers(4)
        .max_nodes(6)
        .open_or_create()
        .map_err(|e| IpcError::open_service(raw, "", e))
}

/// How long a waiting side yields the CPU before it starts to sleep: long enough to cover
/// a cache hit or a kNN answer (tens of µs), short against the language model (ms), whose
/// waiters then sleep instead of taking turns on the cores it needs.
const SPIN: Duration = Duration::from_micros(200);

/// The shortest and the longest nap of an idle service.
const MIN_NAP: Duration = Duration::from_micros(50);
const MAX_NAP: Duration = Duration::from_millis(1);

/// A client yields for less: many clients yielding on 2 cores would take turns with the
/// one service thread that answers them (measured: 64 clients took the cache's throughput
/// from 150,000 to 11,000 requests/s).
const CLIENT_SPIN: Duration = Duration::from_micros(50);

/// File descriptors and `/dev/shm` bytes the limits need (rough upper bounds).
pub fn needed_resources(s: &ServiceSettings) -> (u64, u64) {
    let fds = 64 + 6 * s.max_clients as u64;
    let per_request =
        (std::mem::size_of::<MaskRequest>() + std::mem::size_of::<MaskResponse>()) as u64 + 256;
    let shm = s.max_clients as u64 * s.max_requests_per_client as u64 * per_request * 4 + (8 << 20);
    (fds, shm)
}

/// Check (and where allowed raise) the machine's limits for these settings. The error names
/// what is missing and the config keys that size it.
pub fn check_limits(s: &ServiceSettings) -> Result<(), ServiceError> {
    let (fds, shm) = needed_resources(s);
    // Open files.
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit only read/write the struct we pass.
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) == 0 && lim.rlim_cur < fds {
            if lim.rlim_max < fds {
                return Err(ServiceError::Limits(format!(
                    "the mask service needs about {fds} open files for [mask_service] max_clients = {}, \
                     but this process may open at most {} (hard limit); raise it (`ulimit -Hn`) or lower max_clients",
                    s.max_clients, lim.rlim_max
                )));
            }
            let raised = libc::rlimit {
                rlim_cur: fds as libc::rlim_t,
                rlim_max: lim.rlim_max,
            };
            tracing::info!(
                "raising the open-file limit from {} to {fds} for {} clients",
                lim.rlim_cur,
                s.max_clients
            );
            if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) != 0 {
                return Err(ServiceError::Limits(format!(
                    "the mask service needs about {fds} open files for [mask_service] max_clients = {}, \
                     the soft limit is {} and could not be raised",
                    s.max_clients, lim.rlim_cur
                )));
            }
        }
    }
    // Shared memory.
    #[cfg(target_os = "linux")]
    {
        let path = c"/dev/shm";
        // SAFETY: statvfs writes into the zeroed struct we pass.
        let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
        if unsafe { libc::statvfs(path.as_ptr(), &mut st) } == 0 {
            let free = st.f_bavail as u64 * st.f_frsize as u64;
            if free < shm {
                return Err(ServiceError::Limits(format!(
                    "the mask service needs about {} MiB of shared memory in /dev/shm for [mask_service] \
                     max_clients = {} × max_requests_per_client = {}, only {} MiB are free; free some \
                     (stale iceoryx2 files of crashed runs: `hvacrl mask-service --cleanup`) or lower those keys",
                    shm >> 20,
                    s.max_clients,
                    s.max_requests_per_client,
                    free >> 20
                )));
            }
        }
    }
    Ok(())
}

fn open(
    node: &Node<ipc::Service>,
    run: &str,
    s: &ServiceSettings,
) -> Result<Factory, ServiceError> {
    let raw = names::mask(run);
    node.service_builder(&parse_service_name(&raw)?)
        .request_response::<MaskRequest, MaskResponse>()
        .max_clients(s.max_clients)
        .max_servers(2)
        .max_nodes(s.max_clients + 4)
        .max_active_requests_per_client(s.max_requests_per_client)
        .max_loaned_requests(2)
        .max_response_buffer_size(2)
        .open_or_create()
        .map_err(|e| {
            IpcError::open_service(
                raw,
                "it exists with other limits or another build's payload types: every process of a run must come from one hvacrl build and use the same \
                 [mask_service] max_clients and max_requests_per_client",
                e,
            )
            .into()
        })
}

/// The server side of `<run>/mask`.
pub struct IpcServer {
    node: Node<ipc::Service>,
    run: String,
    /// Wake-up notifiers by client id (created at a client's first request).
    wakers: HashMap<u32, Option<(EventFactory, Notifier<ipc::Service>)>>,
    max_wakers: usize,
    _service: Factory,
    server: IoxServer,
    terminated: bool,
    last_request: Option<std::time::Instant>,
}

impl IpcServer {
    /// Create the server for `run`. With `signals`, SIGINT/SIGTERM end [`IpcServer::terminated`]
    /// (the `hvacrl mask-service` process); threads in other programs pass false.
    pub fn create(
        run: &str,
        s: &ServiceSettings,
        signals: bool,
    ) -> Result<IpcServer, ServiceError> {
        check_limits(s)?;
        let node = node("mask-service", run, signals)?;
        let cleaned = cleanup_dead_nodes();
        if cleaned > 0 {
            tracing::info!("cleaned {cleaned} dead iceoryx2 node(s) left by crashed processes");
        }
        let service = open(&node, run, s)?;
        let server = service.server_builder().create().map_err(|e| {
            IpcError::create_port(
                Port::Server,
                names::mask(run),
                "is another mask service already serving this run?",
                e,
            )
        })?;
        Ok(IpcServer {
            node,
            run: run.to_string(),
            wakers: HashMap::new(),
            max_wakers: 2 * s.max_clients + 16,
            _service: service,
            server,
            terminated: false,
            last_request: None,
        })
    }

    /// Whether SIGINT or SIGTERM arrived.
    pub fn terminated(&self) -> bool {
        self.terminated
    }
}

impl ServerPort for IpcServer {
    type Reply = IoxActive;

    fn poll(&mut self, out: &mut Vec<Queued<IoxActive>>) -> Result<(), ServiceError> {
        loop {
            match self.server.receive() {
                Ok(Some(active)) => {
                    let req = *active.payload();
                    out.push(Queued {
                        req,
                        reply_to: active,
                        arrived: std::time::Instant::now(),
                    });
                    self.last_request = Some(std::time::Instant::now());
                }
                Ok(None) => return Ok(()),
                Err(e) => {
                    // A connection to a dead client fails; the cleanup removes it.
                    tracing::debug!("mask service receive: {e:?}");
                    return Ok(());
                }
            }
        }
    }

    fn reply(&mut self, to: IoxActive, client_id: u32, resp: &MaskResponse) -> bool {
        if !to.is_connected() || to.send_copy(*resp).is_err() {
            // Gone: forget its wake-up channel too.
            self.wakers.remove(&client_id);
            return false;
        }
        drop(to);
        if self.wakers.len() >= self.max_wakers && !self.wakers.contains_key(&client_id) {
            self.wakers.clear();
        }
        let (node, run) = (&self.node, &self.run);
        let waker = self.wakers.entry(client_id).or_insert_with(|| {
            let f = wake_service(node, run, client_id).ok()?;
            let n = f.notifier_builder().create().ok()?;
            Some((f, n))
        });
        if let Some((_, n)) = waker {
            let _ = n.notify();
        }
        true
    }

    fn idle(&mut self, timeout: Duration) {
        // Yield for the first SPIN after the last request (a busy service answers within
        // microseconds), then sleep in naps.
        let since = *self
            .last_request
            .get_or_insert_with(std::time::Instant::now);
        if since.elapsed() < SPIN {
            std::thread::yield_now();
            return;
        }
        // Naps grow with the idle time, from 50 µs to 1 ms (a quarter of the time idle so
        // far): a service idle between bursts wakes 1,000 times a second, not 20,000,
        // and leaves the cores to the processes it shares them with.
        let nap = timeout.min((since.elapsed() / 4).clamp(MIN_NAP, MAX_NAP));
        if self.node.wait(nap).is_err() {
            self.terminated = true;
        }
    }

    fn housekeeping(&mut self) -> u64 {
        cleanup_dead_nodes()
    }

    fn should_stop(&self) -> bool {
        self.terminated
    }
}

/// The client side of `<run>/mask`.
pub struct IpcClient {
    _node: Node<ipc::Service>,
    _service: Factory,
    client: IoxClient,
    client_id: u32,
    /// Woken by the server after each answer (None: the event could not be made; the
    /// client then naps).
    wake: Option<(EventFactory, Listener<ipc::Service>)>,
    pending: HashMap<u64, IoxPending>,
    sent_at: std::time::Instant,
}

impl IpcClient {
    /// Connect to `run`'s mask service (creating the service if no server is up yet, so a
    /// client may start first and be answered once the server comes).
    pub fn connect(run: &str, s: &ServiceSettings) -> Result<IpcClient, ServiceError> {
        let node = node("mask-client", run, false)?;
        let service = open(&node, run, s)?;
        let client = service.client_builder().create().map_err(|e| {
            IpcError::create_port(
                Port::Client,
                names::mask(run),
                "more clients than [mask_service] max_clients? dead ones are cleaned by the service",
                e,
            )
        })?;
        let client_id = crate::client::next_client_id();
        let wake = wake_service(&node, run, client_id)
            .ok()
            .and_then(|f| f.listener_builder().create().ok().map(|l| (f, l)));
        if wake.is_none() {
            tracing::debug!("mask client {client_id}: no wake-up event, polling instead");
        }
        Ok(IpcClient {
            _node: node,
            _service: service,
            client,
            client_id,
            wake,
            pending: HashMap::new(),
            sent_at: std::time::Instant::now(),
        })
    }
}

impl ClientTransport for IpcClient {
    fn send(&mut self, req: &MaskRequest) -> Result<Sent, String> {
        let pending = self.client.send_copy(*req).map_err(|e| format!("{e:?}"))?;
        if pending.number_of_server_connections() == 0 {
            return Ok(Sent::NoServer);
        }
        self.pending.insert(req.request_id, pending);
        self.sent_at = std::time::Instant::now();
        Ok(Sent::Queued)
    }

    fn poll(&mut self, out: &mut Vec<MaskResponse>) {
        self.pending.retain(|_, p| match p.receive() {
            Ok(Some(resp)) => {
                out.push(*resp);
                false
            }
            _ => true,
        });
    }

    fn abandon(&mut self, request_id: u64) {
        self.pending.remove(&request_id);
    }

    fn wait(&mut self, remaining: Duration) {
        let waited = self.sent_at.elapsed();
        if waited < CLIENT_SPIN {
            std::thread::yield_now();
        } else if let Some((_, l)) = &self.wake {
            // Sleep until the server says an answer is there (or a short timeout, in case
            // the server is another build without wake-ups, or restarting).
            let _ = l.timed_wait(|_| {}, remaining.min(Duration::from_millis(2)));
        } else {
            // Naps grow with the wait (a tenth of it, 20 µs to 1 ms): a client waiting for
            // the language model wakes a few times per answer, so 64 waiting clients do
            // not crowd out the service on 2 cores.
            let nap = (waited / 10).clamp(Duration::from_micros(20), Duration::from_millis(1));
            std::thread::sleep(remaining.min(nap));
        }
    }

    fn recover(&mut self) {
        cleanup_dead_nodes();
    }

    fn client_id(&self) -> Option<u32> {
        Some(self.client_id)
    }
}
