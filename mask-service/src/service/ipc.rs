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
use iceoryx2::node::NodeView as _;
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory;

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
) -> Result<EventFactory, ServiceError> {
    let raw = format!("{run}/mask/wake/{client_id}");
    let name: ServiceName = raw
        .as_str()
        .try_into()
        .map_err(|e| ipc_err(format!("service name {raw:?}"), e, ""))?;
    node.service_builder(&name)
        .event()
        .max_listeners(2)
        .max_notifiers(4)
        .max_nodes(6)
        .open_or_create()
        .map_err(|e| ipc_err(format!("cannot open the wake-up event {raw:?}"), e, ""))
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

/// The iceoryx2 service name of a run's mask service.
pub fn service_name(run: &str) -> String {
    format!("{run}/mask")
}

fn ipc_err(what: impl Into<String>, detail: impl std::fmt::Debug, hint: &str) -> ServiceError {
    ServiceError::Ipc {
        what: what.into(),
        detail: format!("{detail:?}"),
        hint: hint.to_string(),
    }
}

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

/// iceoryx2 logs to stderr at warning level by default (e.g. that no iceoryx2 config file
/// exists, which is how this project runs); keep errors only unless `IOX2_LOG_LEVEL` says
/// otherwise.
/// iceoryx2 logs at error level only, unless `IOX2_LOG_LEVEL` says otherwise.
pub fn quiet_iceoryx2_logs() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| set_log_level_from_env_or(LogLevel::Error));
}

/// The environment variable that names this process's iceoryx2 domain (see [`iceoryx2_config`]).
pub const DOMAIN_ENV: &str = "HVACRL_IPC_DOMAIN";

thread_local! {
    /// A domain set for this thread by [`in_domain`], over [`DOMAIN_ENV`].
    static DOMAIN: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// Run `f` with this thread's nodes created in `domain` (benchmarks and tests that play two
/// hosts in one process); the nodes keep their domain afterwards.
pub fn in_domain<R>(domain: &str, f: impl FnOnce() -> R) -> R {
    let before = DOMAIN.with(|d| d.replace(Some(domain.to_string())));
    let out = f();
    DOMAIN.with(|d| *d.borrow_mut() = before);
    out
}

/// The iceoryx2 configuration of the current domain. Without one (neither [`in_domain`] nor
/// `HVACRL_IPC_DOMAIN`), iceoryx2's own (its config file or defaults). A domain `D` is a
/// separate iceoryx2 system on the same machine: its files live under
/// `/tmp/iceoryx2/domains/D/` and its shared memory is named `iox2_D_…`, so processes of two
/// domains never meet; each host of a tunnelled run can be played by a domain.
pub fn iceoryx2_config() -> Result<Config, ServiceError> {
    let domain = DOMAIN
        .with(|d| d.borrow().clone())
        .or_else(|| std::env::var(DOMAIN_ENV).ok().filter(|d| !d.is_empty()));
    let mut cfg = Config::global_config().clone();
    let Some(d) = domain else {
        return Ok(cfg);
    };
    if d.len() > 48
        || !d
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
    {
        return Err(ipc_err(
            format!("{DOMAIN_ENV}={d:?}"),
            "not an iceoryx2 domain",
            " (a domain is 1 to 48 letters, digits, '-' or '_')",
        ));
    }
    let bad = |what: &str, e: SemanticStringError| {
        ipc_err(
            format!("{DOMAIN_ENV}={d:?}"),
            e,
            &format!(" (as an iceoryx2 {what})"),
        )
    };
    let root = format!("{}domains/{d}/", cfg.global.root_path());
    cfg.global
        .set_root_path(&Path::new(root.as_bytes()).map_err(|e| bad("root path", e))?);
    cfg.global.prefix =
        FileName::new(format!("iox2_{d}_").as_bytes()).map_err(|e| bad("file prefix", e))?;
    Ok(cfg)
}

/// Remove what iceoryx2 keeps of domain `domain` once none of its processes runs: its
/// directory and its shared-memory files (iceoryx2 keeps a management file per domain).
/// Only for domains made for one run (benchmarks, tests), never a shared one.
pub fn remove_domain(domain: &str) {
    let Ok(cfg) = in_domain(domain, iceoryx2_config) else {
        return;
    };
    let _ = std::fs::remove_dir_all(cfg.global.root_path().to_string());
    let prefix = format!("iox2_{domain}_");
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// An iceoryx2 node named `hvacrl-<role>-<run>` (so `iox2 node list` shows who is who).
/// With `signals`, SIGINT/SIGTERM are caught by iceoryx2 (the process polls for them);
/// otherwise they keep their default action.
pub fn node(role: &str, run: &str, signals: bool) -> Result<Node<ipc::Service>, ServiceError> {
    quiet_iceoryx2_logs();
    let raw = format!("hvacrl-{role}-{run}");
    let name = NodeName::new(&raw).map_err(|e| ipc_err(format!("node name {raw:?}"), e, ""))?;
    NodeBuilder::new()
        .config(&iceoryx2_config()?)
        .name(&name)
        .signal_handling_mode(if signals {
            SignalHandlingMode::HandleTerminationRequests
        } else {
            SignalHandlingMode::Disabled
        })
        .create::<ipc::Service>()
        .map_err(|e| ipc_err("cannot create an iceoryx2 node", e, ""))
}

fn open(
    node: &Node<ipc::Service>,
    run: &str,
    s: &ServiceSettings,
) -> Result<Factory, ServiceError> {
    let raw = service_name(run);
    let name: ServiceName = raw
        .as_str()
        .try_into()
        .map_err(|e| ipc_err(format!("service name {raw:?} (from the run id)"), e, ""))?;
    node.service_builder(&name)
        .request_response::<MaskRequest, MaskResponse>()
        .max_clients(s.max_clients)
        .max_servers(2)
        .max_nodes(s.max_clients + 4)
        .max_active_requests_per_client(s.max_requests_per_client)
        .max_loaned_requests(2)
        .max_response_buffer_size(2)
        .open_or_create()
        .map_err(|e| {
            ipc_err(
                format!("cannot open the mask service {raw:?}"),
                e,
                " (it exists with other limits or another build's payload types: every process of a run must come from one hvacrl build and use the same \
                 [mask_service] max_clients and max_requests_per_client)",
            )
        })
}

/// Remove what crashed processes left in iceoryx2's shared memory; returns how many dead
/// nodes were cleaned.
pub fn cleanup_dead_nodes() -> u64 {
    quiet_iceoryx2_logs();
    let Ok(cfg) = iceoryx2_config() else {
        return 0;
    };
    let (mut n, stuck) = clean_dead_nodes(&cfg, None);
    // Dead nodes iceoryx2 could not clean and whose details file is already gone
    // (`drop_orphan_service_tags`): once their orphaned tags are gone, once more.
    let mut dropped = false;
    for &id in &stuck {
        dropped |= drop_orphan_service_tags(&cfg, id);
    }
    if dropped {
        n += clean_dead_nodes(&cfg, Some(&stuck)).0;
    }
    n
}

/// One round of iceoryx2's own cleanup over the dead nodes (those of `only`, if given):
/// how many were cleaned, and the ids of those that failed without a details file.
fn clean_dead_nodes(cfg: &Config, only: Option<&[u128]>) -> (u64, Vec<u128>) {
    let mut n = 0;
    let mut stuck = Vec::new();
    let _ = Node::<ipc::Service>::list(cfg, |state| {
        if let NodeState::<ipc::Service>::Dead(view) = state {
            let (id, no_details) = (view.id().value(), view.details().is_none());
            if only.is_some_and(|o| !o.contains(&id)) {
                return CallbackProgression::Continue;
            }
            if view.try_remove_stale_resources().is_ok() {
                n += 1;
            } else if no_details {
                stuck.push(id);
            }
        }
        CallbackProgression::Continue
    });
    (n, stuck)
}

/// A process killed while it opens a service leaves that service's tag in its node's
/// directory unfinished (still writable; iceoryx2 lists only finished, read-only ones). The
/// next cleanup of the dead node removes its details and port tags, does not see the tag,
/// and fails to remove the directory the tag keeps non-empty; every later cleanup fails the
/// same way, so the node stays in `<root>/nodes/` for good (the node full test runs left
/// behind). Remove the tags, finished or not, of services that no longer exist (a live
/// service's tag is kept: that service still counts the node), so that the next cleanup
/// can finish. Returns whether any tag was removed. (iceoryx2 looks for a details-less node
/// under the default root whatever the domain, so this helps in the default domain only.)
fn drop_orphan_service_tags(cfg: &Config, node_id: u128) -> bool {
    let root = cfg.global.root_path().to_string();
    let root = std::path::Path::new(&root);
    let nodes = root.join(cfg.global.node.directory.to_string());
    let services = root.join(cfg.global.service.directory.to_string());
    let tag_suffix = cfg.global.node.service_tag_suffix.to_string();
    let static_suffix = cfg.global.service.static_config_storage_suffix.to_string();
    let mut removed = false;
    for e in std::fs::read_dir(nodes.join(node_id.to_string()))
        .into_iter()
        .flatten()
        .flatten()
    {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(service) = name.strip_suffix(&tag_suffix) else {
            continue;
        };
        if !services.join(format!("{service}{static_suffix}")).exists()
            && std::fs::remove_file(e.path()).is_ok()
        {
            removed = true;
        }
    }
    removed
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
            ipc_err(
                format!("cannot create the server of {:?}", service_name(run)),
                e,
                " (is another mask service already serving this run?)",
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
            ipc_err(
                format!("cannot create a client of {:?}", service_name(run)),
                e,
                " (more clients than [mask_service] max_clients? dead ones are cleaned by the service)",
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
