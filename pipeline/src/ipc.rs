//! The pipeline's transport over iceoryx2 shared memory (docs/ARCHITECTURE.md: `<run>/transitions`,
//! `<run>/policy`).
//!
//! - `<run>/transitions`: publish/subscribe of `[Transition]` slices with a
//!   [`TransitionBatchHeader`] user header. No overflow: a full learner queue makes the
//!   send fail for that batch ([`Delivery::Full`]) and the worker sends it again, so no
//!   transition is lost and the backlog holds the workers back. One subscriber (the
//!   learner), so a batch is either delivered or not at all.
//! - `<run>/policy`: publish/subscribe of byte slices with a [`PolicyHeader`]; history 1
//!   (a worker that starts late gets the newest at once) and overflow on (a slow worker
//!   skips to the newest).
//!
//! Every process of a run opens the services with the same limits from the config, so any
//! of them may come first.
//!
//! Workers on other hosts reach the learner through `hvacrl tunnel` (iceoryx2's link
//! tunnel over Zenoh), which carries three services of a run and nothing else:
//!
//! - `<run>/policy`, as above;
//! - `<run>/remote/transitions`: the remote workers' batches, a service of their own so
//!   that the local workers' batches never cross the network and keep their one-subscriber
//!   semantics (here the tunnel's bridge subscribes too);
//! - `<run>/remote/acks`: the learner's receipts, `[run tag, (generation, next batch
//!   number) per worker]`. A remote worker keeps at most `window` batches beyond its
//!   receipt in flight ([`IpcTransitionSender::connect_remote`]). Shared memory holds a
//!   worker back by itself; across a tunnel nothing would (the Zenoh carrier's inbox drops
//!   what arrives while it is full), so the receipts are the flow control.

use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use hvacrl_ipc::{names, parse_service_name, IpcError, Port};
use hvacrl_schema::{PolicyHeader, Transition, TransitionBatchHeader};

use super::transport::{
    Delivery, PolicyPublisher, PolicySubscriber, TransitionReceiver, TransitionSender,
};
use super::PipeError;

type TrFactory = PortFactory<ipc::Service, [Transition], TransitionBatchHeader>;
type PolFactory = PortFactory<ipc::Service, [u8], PolicyHeader>;
type AckFactory = PortFactory<ipc::Service, [u64], ()>;

/// Limits every process of a run opens the services with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct IpcLimits {
    /// Worker processes that may publish at once (restarts included while the dead one
    /// is not yet cleaned).
    pub max_workers: usize,
    /// Batches the learner's queue holds.
    pub queue_batches: usize,
    /// Largest batch, transitions.
    pub max_batch: usize,
    /// Bytes of one policy snapshot.
    pub snapshot_bytes: usize,
    /// Batches a remote worker keeps in flight beyond its receipt (`[tunnel]
    /// window_batches`).
    pub window_batches: usize,
}

/// The services of pipeline run `run` that a tunnel carries to other hosts
/// ([`hvacrl_ipc::names::tunnelled`]; kept here for the binary, which takes it from here).
pub use hvacrl_ipc::names::tunnelled as tunnelled_services;

/// A node for a pipeline role (`learner`, `worker-3`, …).
pub fn node(role: &str, run: &str) -> Result<Node<ipc::Service>, PipeError> {
    Ok(hvacrl_ipc::node(role, run, false)?)
}

const HINT: &str = "it exists with other limits or another build's payload types: every process of a run must come from one hvacrl build and the same [pipeline] settings; a crashed run's leftovers are cleaned at the next start";

/// `remote`: the remote workers' service, where the tunnel's bridge is a second
/// subscriber and one more publisher.
fn open_transitions(
    node: &Node<ipc::Service>,
    run: &str,
    l: &IpcLimits,
    remote: bool,
) -> Result<TrFactory, IpcError> {
    let raw = if remote {
        names::remote_transitions(run)
    } else {
        names::transitions(run)
    };
    let bridge = remote as usize;
    // The remote queue overflows (a tunnel's bridge publishes into it and reads its own
    // samples back; without overflow it would wait on itself), and is deep enough for
    // every remote worker's window, which is what holds them back: nothing in flight is
    // overwritten. A gap would be counted by the learner as lost batches.
    let depth = if remote {
        l.queue_batches
            .max(l.window_batches.max(1) * l.max_workers.max(1) + 8)
    } else {
        l.queue_batches.max(1)
    };
    node.service_builder(&parse_service_name(&raw)?)
        .publish_subscribe::<[Transition]>()
        .user_header::<TransitionBatchHeader>()
        .enable_safe_overflow(remote)
        .subscriber_max_buffer_size(depth)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .max_subscribers(1 + bridge)
        .max_publishers(l.max_workers.max(1) + 2 + bridge)
        .max_nodes(l.max_workers.max(1) + 4 + bridge)
        .open_or_create()
        .map_err(|e| IpcError::open_service(raw, HINT, e))
}

/// Entries of the receipts: the run tag, then (generation, next batch number) per worker.
fn acks_len(l: &IpcLimits) -> usize {
    1 + 2 * l.max_workers.max(1)
}

/// The limits of the services that carry only their newest sample (receipts, policy
/// snapshots): history 1, overflow on, one sample buffered per subscriber; every worker
/// (and a tunnel's bridge) subscribes, the learner and a bridge publish.
fn newest_only<P: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    builder: publish_subscribe::Builder<P, H, ipc::Service>,
    l: &IpcLimits,
) -> publish_subscribe::Builder<P, H, ipc::Service> {
    builder
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .history_size(1)
        .max_subscribers(l.max_workers.max(1) + 4)
        .max_publishers(2)
        .max_nodes(l.max_workers.max(1) + 6)
}

fn open_acks(node: &Node<ipc::Service>, run: &str, l: &IpcLimits) -> Result<AckFactory, IpcError> {
    let raw = names::remote_acks(run);
    let builder = node
        .service_builder(&parse_service_name(&raw)?)
        .publish_subscribe::<[u64]>();
    newest_only(builder, l)
        .open_or_create()
        .map_err(|e| IpcError::open_service(raw, HINT, e))
}

fn open_policy(
    node: &Node<ipc::Service>,
    run: &str,
    l: &IpcLimits,
) -> Result<PolFactory, IpcError> {
    let raw = names::policy(run);
    let builder = node
        .service_builder(&parse_service_name(&raw)?)
        .publish_subscribe::<[u8]>()
        .user_header::<PolicyHeader>();
    newest_only(builder, l)
        .open_or_create()
        .map_err(|e| IpcError::open_service(raw, HINT, e))
}

/// A remote worker's view of the learner's receipts.
struct Receipts {
    /// The service's name, [`names::remote_acks`].
    name: String,
    _service: AckFactory,
    subscriber: Subscriber<ipc::Service, [u64], ()>,
    run_tag: u64,
    /// (generation, next batch number) of this worker, from the newest receipt.
    acked: Option<(u64, u64)>,
    window: u64,
    /// When the receipt last moved (or a batch was let through without one).
    moved: std::time::Instant,
    /// The generation of this worker the learner's newest refusal named.
    refused: Option<u64>,
}

/// A closed window lets one batch through when no receipt moved for this long: batches
/// lost on the way (counted by the learner) would otherwise keep it closed.
const RECEIPT_PATIENCE: Duration = Duration::from_secs(1);

impl Receipts {
    /// Take the newest receipt; an error when it says the learner refuses this worker's
    /// generation.
    fn refresh(&mut self, worker: u32, generation: u32) -> Result<(), PipeError> {
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => {
                    let t = s.payload();
                    let i = 1 + 2 * worker as usize;
                    if t.first() == Some(&self.run_tag) && i + 1 < t.len() {
                        if t[i] == REFUSED {
                            self.refused = Some(t[i + 1]);
                            continue;
                        }
                        let acked = Some((t[i], t[i + 1]));
                        if acked != self.acked {
                            self.acked = acked;
                            self.moved = std::time::Instant::now();
                        }
                    }
                }
                Ok(None) if self.refused == Some(generation as u64) => {
                    return Err(PipeError::Invalid(format!(
                        "the learner refuses worker {worker}'s batches: this build's schema fingerprint {:#018x} is not the learner's; every host of a run needs the same hvacrl build",
                        hvacrl_schema::schema_fingerprint()
                    )))
                }
                Ok(None) => return Ok(()),
                Err(source) => {
                    return Err(IpcError::Receive {
                        service: self.name.clone(),
                        source,
                    }
                    .into())
                }
            }
        }
    }

    /// Whether batch `seq` of `generation` must wait for receipts.
    fn closed(&mut self, generation: u32, seq: u64) -> bool {
        let acked = match self.acked {
            Some((g, next)) if g == generation as u64 => next,
            _ => 0,
        };
        if seq < acked + self.window {
            return false;
        }
        if self.moved.elapsed() > RECEIPT_PATIENCE {
            self.moved = std::time::Instant::now();
            return false;
        }
        true
    }
}

/// A worker's publisher of transitions.
pub struct IpcTransitionSender {
    /// The service's name ([`names::transitions`] or [`names::remote_transitions`]).
    name: String,
    _node: Node<ipc::Service>,
    _service: TrFactory,
    publisher: Publisher<ipc::Service, [Transition], TransitionBatchHeader>,
    max_batch: usize,
    /// A remote worker's flow control.
    receipts: Option<Receipts>,
}

impl IpcTransitionSender {
    /// Connect a worker (`role` names its node) to `run`'s transitions.
    pub fn connect(run: &str, role: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        Self::open(run, role, l, None)
    }

    /// Connect a worker on another host than the learner's to `run`'s remote transitions:
    /// at most `window` batches beyond the learner's newest receipt are sent; past that a
    /// send is refused as [`Delivery::Full`] until the receipts catch up.
    pub fn connect_remote(
        run: &str,
        role: &str,
        l: &IpcLimits,
        window: u64,
    ) -> Result<Self, PipeError> {
        if window == 0 {
            return Err(PipeError::Invalid(
                "a remote worker's window is at least one batch".into(),
            ));
        }
        Self::open(run, role, l, Some(window))
    }

    fn open(run: &str, role: &str, l: &IpcLimits, window: Option<u64>) -> Result<Self, PipeError> {
        let node = node(role, run)?;
        let service = open_transitions(&node, run, l, window.is_some())?;
        let name = if window.is_some() {
            names::remote_transitions(run)
        } else {
            names::transitions(run)
        };
        let receipts = match window {
            Some(window) => {
                let acks = open_acks(&node, run, l)?;
                let acks_name = names::remote_acks(run);
                let subscriber = acks.subscriber_builder().create().map_err(|e| {
                    IpcError::create_port(Port::Subscriber, acks_name.clone(), "", e)
                })?;
                Some(Receipts {
                    name: acks_name,
                    _service: acks,
                    subscriber,
                    run_tag: hvacrl_schema::run_tag(run),
                    acked: None,
                    window,
                    moved: std::time::Instant::now(),
                    refused: None,
                })
            }
            None => None,
        };
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(l.max_batch.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(2)
            // Never spin inside iceoryx2 on a full queue: fail, and let the worker wait
            // and send the same batch again.
            .set_backpressure_handler(|_: &_| BackpressureAction::DiscardDataAndFail)
            .create()
            .map_err(|e| IpcError::create_port(Port::Publisher, name.clone(), "", e))?;
        Ok(IpcTransitionSender {
            name,
            _node: node,
            _service: service,
            publisher,
            max_batch: l.max_batch.max(1),
            receipts,
        })
    }
}

impl TransitionSender for IpcTransitionSender {
    fn send(
        &mut self,
        header: &TransitionBatchHeader,
        batch: &[Transition],
    ) -> Result<Delivery, PipeError> {
        if batch.len() > self.max_batch {
            return Err(PipeError::Invalid(format!(
                "a batch of {} transitions exceeds the slice of {} that {:?} was opened with",
                batch.len(),
                self.max_batch,
                self.name
            )));
        }
        if let Some(r) = self.receipts.as_mut() {
            r.refresh(header.worker_id, header.generation)?;
            if r.closed(header.generation, header.seq) {
                return Ok(Delivery::Full);
            }
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(batch.len())
            .map_err(|source| IpcError::Loan {
                service: self.name.clone(),
                source,
            })?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(batch);
        match sample.send() {
            Ok(0) => Ok(Delivery::NoReceiver),
            Ok(_) => Ok(Delivery::Delivered),
            Err(iceoryx2::port::SendError::UnableToDeliver) => Ok(Delivery::Full),
            Err(source) => Err(IpcError::Send {
                service: self.name.clone(),
                source,
            }
            .into()),
        }
    }
}

type TrSubscriber = Subscriber<ipc::Service, [Transition], TransitionBatchHeader>;

/// The learner's end of the remote workers' transitions, and its receipts to them.
struct RemoteInbox {
    /// [`names::remote_transitions`] and [`names::remote_acks`].
    name: String,
    acks_name: String,
    _service: TrFactory,
    subscriber: TrSubscriber,
    _acks_service: AckFactory,
    acks: Publisher<ipc::Service, [u64], ()>,
    /// What the next receipt says.
    table: Vec<u64>,
    /// Batches taken since the last receipt.
    unacked: bool,
    last_receipt: std::time::Instant,
}

/// A receipt's generation entry that says the learner refuses the worker's batches
/// (they carry another build's schema); the next entry names the generation refused, so a
/// batch forged with a worker's index but not its generation does not stop it.
const REFUSED: u64 = u64::MAX;

/// Record batch `h` in the next receipt: where its worker stands, or that the learner
/// refuses its generation (a build of another schema).
fn note(table: &mut [u64], unacked: &mut bool, h: &TransitionBatchHeader) {
    let i = 1 + 2 * h.worker_id as usize;
    if h.run_tag == table[0] && i + 1 < table.len() {
        if h.schema_fingerprint != hvacrl_schema::schema_fingerprint() {
            table[i] = REFUSED;
            table[i + 1] = h.generation as u64;
        } else {
            table[i] = h.generation as u64;
            table[i + 1] = h.seq + 1;
        }
        *unacked = true;
    }
}

impl RemoteInbox {
    fn acknowledge(&mut self) -> Result<(), PipeError> {
        if !self.unacked {
            return Ok(());
        }
        let sample = self
            .acks
            .loan_slice_uninit(self.table.len())
            .map_err(|source| IpcError::Loan {
                service: self.acks_name.clone(),
                source,
            })?;
        sample
            .write_from_slice(&self.table)
            .send()
            .map_err(|source| IpcError::Send {
                service: self.acks_name.clone(),
                source,
            })?;
        self.unacked = false;
        self.last_receipt = std::time::Instant::now();
        Ok(())
    }
}

fn subscribe(service: &TrFactory, raw: &str) -> Result<TrSubscriber, IpcError> {
    service.subscriber_builder().create().map_err(|e| {
        IpcError::create_port(
            Port::Subscriber,
            raw,
            "is another learner running this run?",
            e,
        )
    })
}

/// The learner's subscriber of transitions.
pub struct IpcTransitionReceiver {
    /// [`names::transitions`].
    name: String,
    _node: Node<ipc::Service>,
    _service: TrFactory,
    subscriber: TrSubscriber,
    remote: Option<RemoteInbox>,
    /// Which queue to try first (the two take turns).
    remote_first: bool,
}

impl IpcTransitionReceiver {
    /// The learner's end of `run`'s transitions.
    pub fn connect(run: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        let node = node("learner", run)?;
        let service = open_transitions(&node, run, l, false)?;
        let name = names::transitions(run);
        let subscriber = subscribe(&service, &name)?;
        Ok(IpcTransitionReceiver {
            name,
            _node: node,
            _service: service,
            subscriber,
            remote: None,
            remote_first: false,
        })
    }

    /// Also take the batches of workers on other hosts (`<run>/remote/transitions`), and
    /// send them receipts.
    pub fn with_remote(mut self, run: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        let service = open_transitions(&self._node, run, l, true)?;
        let name = names::remote_transitions(run);
        let subscriber = subscribe(&service, &name)?;
        let acks_factory = open_acks(&self._node, run, l)?;
        let acks_name = names::remote_acks(run);
        let acks = acks_factory
            .publisher_builder()
            .initial_max_slice_len(acks_len(l))
            .create()
            .map_err(|e| IpcError::create_port(Port::Publisher, acks_name.clone(), "", e))?;
        let mut table = vec![0u64; acks_len(l)];
        table[0] = hvacrl_schema::run_tag(run);
        self.remote = Some(RemoteInbox {
            name,
            acks_name,
            _service: service,
            subscriber,
            _acks_service: acks_factory,
            acks,
            table,
            unacked: false,
            last_receipt: std::time::Instant::now(),
        });
        Ok(self)
    }
}

/// Take one batch from `subscriber` of service `name`.
fn take(
    subscriber: &TrSubscriber,
    name: &str,
    f: &mut dyn FnMut(&TransitionBatchHeader, &[Transition]),
    mut seen: impl FnMut(&TransitionBatchHeader),
) -> Result<bool, PipeError> {
    match subscriber.receive() {
        Ok(Some(sample)) => {
            seen(sample.user_header());
            f(sample.user_header(), sample.payload());
            Ok(true)
        }
        Ok(None) => Ok(false),
        Err(source) => Err(IpcError::Receive {
            service: name.to_string(),
            source,
        }
        .into()),
    }
}

impl TransitionReceiver for IpcTransitionReceiver {
    fn receive(
        &mut self,
        f: &mut dyn FnMut(&TransitionBatchHeader, &[Transition]),
    ) -> Result<bool, PipeError> {
        let Some(remote) = self.remote.as_mut() else {
            return take(&self.subscriber, &self.name, f, |_| {});
        };
        self.remote_first = !self.remote_first;
        for from_remote in [self.remote_first, !self.remote_first] {
            let got = if from_remote {
                let RemoteInbox {
                    name,
                    subscriber,
                    table,
                    unacked,
                    ..
                } = &mut *remote;
                take(subscriber, name, f, |h| note(table, unacked, h))?
            } else {
                take(&self.subscriber, &self.name, f, |_| {})?
            };
            if got {
                // A learner that never runs dry still sends receipts, every 2 ms.
                if remote.last_receipt.elapsed() > Duration::from_millis(2) {
                    remote.acknowledge()?;
                }
                return Ok(true);
            }
        }
        // Both queues are empty: the learner has taken all that arrived; say so.
        remote.acknowledge()?;
        Ok(false)
    }

    fn wait(&mut self, timeout: Duration) {
        std::thread::sleep(timeout.min(Duration::from_micros(100)));
    }
}

/// The learner's publisher of snapshots.
pub struct IpcPolicyPublisher {
    /// [`names::policy`].
    name: String,
    _node: Node<ipc::Service>,
    _service: PolFactory,
    publisher: Publisher<ipc::Service, [u8], PolicyHeader>,
    max_bytes: usize,
}

impl IpcPolicyPublisher {
    /// The learner's end of `run`'s policy.
    pub fn connect(run: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        let node = node("policy", run)?;
        let service = open_policy(&node, run, l)?;
        let name = names::policy(run);
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(l.snapshot_bytes.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            // A snapshot is megabytes; iceoryx2's worst case (one per subscriber buffer and
            // borrow) would be hundreds. Keep a few: when all are in use, skip a snapshot.
            .override_sample_preallocation(|_| 6)
            .create()
            .map_err(|e| IpcError::create_port(Port::Publisher, name.clone(), "", e))?;
        Ok(IpcPolicyPublisher {
            name,
            _node: node,
            _service: service,
            publisher,
            max_bytes: l.snapshot_bytes.max(1),
        })
    }
}

impl PolicyPublisher for IpcPolicyPublisher {
    fn publish(&mut self, header: &PolicyHeader, weights: &[u8]) -> Result<bool, PipeError> {
        if weights.len() > self.max_bytes {
            return Err(PipeError::Invalid(format!(
                "a snapshot of {} bytes exceeds the {} bytes that {:?} was opened with",
                weights.len(),
                self.max_bytes,
                self.name
            )));
        }
        let Ok(mut sample) = self.publisher.loan_slice_uninit(weights.len()) else {
            return Ok(false);
        };
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(weights);
        sample.send().map_err(|source| IpcError::Send {
            service: self.name.clone(),
            source,
        })?;
        Ok(true)
    }

    fn connect_new(&mut self) -> Result<(), PipeError> {
        // Delivers the history (the newest snapshot) to subscribers that came since.
        self.publisher.update_connections().map_err(|source| {
            IpcError::UpdateConnections {
                service: self.name.clone(),
                source,
            }
            .into()
        })
    }
}

/// A worker's subscriber of snapshots.
pub struct IpcPolicySubscriber {
    /// [`names::policy`].
    name: String,
    _node: Node<ipc::Service>,
    _service: PolFactory,
    subscriber: Subscriber<ipc::Service, [u8], PolicyHeader>,
}

impl IpcPolicySubscriber {
    /// A worker's end of `run`'s policy.
    pub fn connect(run: &str, role: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        let node = node(&format!("{role}-policy"), run)?;
        let service = open_policy(&node, run, l)?;
        let name = names::policy(run);
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::create_port(Port::Subscriber, name.clone(), "", e))?;
        Ok(IpcPolicySubscriber {
            name,
            _node: node,
            _service: service,
            subscriber,
        })
    }
}

impl PolicySubscriber for IpcPolicySubscriber {
    fn latest(
        &mut self,
        have: Option<u64>,
        f: &mut dyn FnMut(&PolicyHeader, &[u8]),
    ) -> Result<bool, PipeError> {
        let mut newest = None;
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => newest = Some(s),
                Ok(None) => break,
                Err(source) => {
                    return Err(IpcError::Receive {
                        service: self.name.clone(),
                        source,
                    }
                    .into())
                }
            }
        }
        let Some(s) = newest else {
            return Ok(false);
        };
        let h = s.user_header();
        if have.is_some_and(|v| v >= h.version) && !h.done() {
            return Ok(false);
        }
        f(h, s.payload());
        Ok(true)
    }

    fn wait(&mut self, timeout: Duration) {
        std::thread::sleep(timeout.min(Duration::from_micros(200)));
    }
}

/// The services a tunnel carries for a run, opened (or created) with the run's limits by a
/// node of their own, and held while the tunnel runs.
///
/// A tunnel that finds a service only on the far side creates its local mirror with
/// iceoryx2's default settings, which the run's processes then cannot open (they ask for
/// their queue depth, history and overflow). Held here first, with the same limits as the
/// processes, the services exist on both sides before the link looks, and both sides export
/// their own.
pub struct TunnelledServices {
    _node: Node<ipc::Service>,
    _transitions: TrFactory,
    _policy: PolFactory,
    _acks: AckFactory,
}

impl TunnelledServices {
    pub fn open(run: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        let node = node("tunnel-services", run)?;
        Ok(TunnelledServices {
            _transitions: open_transitions(&node, run, l, true)?,
            _policy: open_policy(&node, run, l)?,
            _acks: open_acks(&node, run, l)?,
            _node: node,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> IpcLimits {
        IpcLimits {
            max_workers: 3,
            queue_batches: 4,
            max_batch: 2,
            snapshot_bytes: 1,
            window_batches: 3,
        }
    }

    fn header(run: &str, seq: u64) -> TransitionBatchHeader {
        TransitionBatchHeader {
            schema_fingerprint: hvacrl_schema::schema_fingerprint(),
            run_tag: hvacrl_schema::run_tag(run),
            worker_id: 1,
            generation: 7,
            seq,
            count: 2,
            ..TransitionBatchHeader::default()
        }
    }

    /// The receipts hold a remote worker to its window, and open it as the learner takes
    /// batches (the same service on one host: the tunnel only moves the samples).
    #[test]
    fn a_remote_worker_keeps_its_window_and_the_receipts_open_it() {
        let run = format!(
            "ipc-window-{}-{}",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.subsec_nanos())
                .unwrap_or(0)
        );
        let l = limits();
        let mut rx = IpcTransitionReceiver::connect(&run, &l)
            .and_then(|r| r.with_remote(&run, &l))
            .unwrap();
        let mut tx = IpcTransitionSender::connect_remote(&run, "w1", &l, 3).unwrap();
        let batch = [Transition::zeroed(), Transition::zeroed()];
        for seq in 0..3 {
            assert_eq!(
                tx.send(&header(&run, seq), &batch).unwrap(),
                Delivery::Delivered
            );
        }
        // Three in flight, no receipt yet: the fourth waits.
        assert_eq!(tx.send(&header(&run, 3), &batch).unwrap(), Delivery::Full);
        let mut taken = Vec::new();
        while rx
            .receive(&mut |h, b| taken.push((h.seq, b.len())))
            .unwrap()
        {}
        assert_eq!(taken, vec![(0, 2), (1, 2), (2, 2)]);
        // The learner ran dry and said so: three more fit.
        for seq in 3..6 {
            assert_eq!(
                tx.send(&header(&run, seq), &batch).unwrap(),
                Delivery::Delivered
            );
        }
        assert_eq!(tx.send(&header(&run, 6), &batch).unwrap(), Delivery::Full);
        // A restarted worker (a new generation) numbers from 0 with a window of its own;
        // the receipts of the earlier start count nothing for it.
        let mut restarted = header(&run, 0);
        restarted.generation = 8;
        assert_eq!(tx.send(&restarted, &batch).unwrap(), Delivery::Delivered);
        restarted.seq = 3;
        assert_eq!(tx.send(&restarted, &batch).unwrap(), Delivery::Full);
        // A batch of another build's schema: the learner refuses it, and its receipts say
        // so, so the worker stops with the reason instead of waiting; a refusal of another
        // generation (a batch forged with this worker's index) does not stop it.
        let mut foreign = header(&run, 1);
        foreign.generation = 9;
        foreign.schema_fingerprint ^= 1;
        assert_eq!(tx.send(&foreign, &batch).unwrap(), Delivery::Delivered);
        while rx.receive(&mut |_, _| {}).unwrap() {}
        tx.send(&restarted, &batch)
            .expect("another generation's refusal does not stop this one");
        let mut refused = header(&run, 2);
        refused.generation = 9;
        let e = tx.send(&refused, &batch).unwrap_err().to_string();
        assert!(
            e.contains("refuses worker 1") && e.contains("schema fingerprint"),
            "{e}"
        );
    }
}
