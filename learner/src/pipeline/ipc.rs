//! The pipeline's transport over iceoryx2 shared memory (DESIGN.md: `<run>/transitions`,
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

use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use hvacrl_schema::{PolicyHeader, Transition, TransitionBatchHeader};

use super::transport::{
    Delivery, PolicyPublisher, PolicySubscriber, TransitionReceiver, TransitionSender,
};
use super::PipeError;

type TrFactory = PortFactory<ipc::Service, [Transition], TransitionBatchHeader>;
type PolFactory = PortFactory<ipc::Service, [u8], PolicyHeader>;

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
}

fn err(what: impl Into<String>, detail: impl std::fmt::Debug) -> PipeError {
    PipeError::Ipc(format!("{}: {detail:?}", what.into()))
}

/// The iceoryx2 service names of a run.
pub fn transitions_service(run: &str) -> String {
    format!("{run}/transitions")
}

/// The policy service of a run.
pub fn policy_service(run: &str) -> String {
    format!("{run}/policy")
}

fn service_name(raw: &str) -> Result<ServiceName, PipeError> {
    raw.try_into()
        .map_err(|e| err(format!("service name {raw:?}"), e))
}

/// A node for a pipeline role (`learner`, `worker-3`, …).
pub fn node(role: &str, run: &str) -> Result<Node<ipc::Service>, PipeError> {
    hvacrl_mask::service::ipc::node(role, run, false).map_err(|e| PipeError::Ipc(e.to_string()))
}

const HINT: &str = " (it exists with other limits or another build's payload types: every process of a run must come from one hvacrl build and the same [pipeline] settings; a crashed run's leftovers are cleaned at the next start)";

fn open_transitions(
    node: &Node<ipc::Service>,
    run: &str,
    l: &IpcLimits,
) -> Result<TrFactory, PipeError> {
    let raw = transitions_service(run);
    node.service_builder(&service_name(&raw)?)
        .publish_subscribe::<[Transition]>()
        .user_header::<TransitionBatchHeader>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(l.queue_batches.max(1))
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .max_subscribers(1)
        .max_publishers(l.max_workers.max(1) + 2)
        .max_nodes(l.max_workers.max(1) + 4)
        .open_or_create()
        .map_err(|e| err(format!("cannot open {raw:?}{HINT}"), e))
}

fn open_policy(
    node: &Node<ipc::Service>,
    run: &str,
    l: &IpcLimits,
) -> Result<PolFactory, PipeError> {
    let raw = policy_service(run);
    node.service_builder(&service_name(&raw)?)
        .publish_subscribe::<[u8]>()
        .user_header::<PolicyHeader>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .history_size(1)
        .max_subscribers(l.max_workers.max(1) + 4)
        .max_publishers(2)
        .max_nodes(l.max_workers.max(1) + 6)
        .open_or_create()
        .map_err(|e| err(format!("cannot open {raw:?}{HINT}"), e))
}

/// A worker's publisher of transitions.
pub struct IpcTransitionSender {
    _node: Node<ipc::Service>,
    _service: TrFactory,
    publisher: Publisher<ipc::Service, [Transition], TransitionBatchHeader>,
    max_batch: usize,
}

impl IpcTransitionSender {
    /// Connect a worker (`role` names its node) to `run`'s transitions.
    pub fn connect(run: &str, role: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        let node = node(role, run)?;
        let service = open_transitions(&node, run, l)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(l.max_batch.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(2)
            // Never spin inside iceoryx2 on a full queue: fail, and let the worker wait
            // and send the same batch again.
            .set_backpressure_handler(|_: &_| BackpressureAction::DiscardDataAndFail)
            .create()
            .map_err(|e| {
                err(
                    format!("cannot publish on {:?}", transitions_service(run)),
                    e,
                )
            })?;
        Ok(IpcTransitionSender {
            _node: node,
            _service: service,
            publisher,
            max_batch: l.max_batch.max(1),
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
            return Err(PipeError::Ipc(format!(
                "a batch of {} transitions exceeds the service's slice of {}",
                batch.len(),
                self.max_batch
            )));
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(batch.len())
            .map_err(|e| err("cannot loan a transition batch", e))?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(batch);
        match sample.send() {
            Ok(0) => Ok(Delivery::NoReceiver),
            Ok(_) => Ok(Delivery::Delivered),
            Err(iceoryx2::port::SendError::UnableToDeliver) => Ok(Delivery::Full),
            Err(e) => Err(err("cannot send a transition batch", e)),
        }
    }
}

/// The learner's subscriber of transitions.
pub struct IpcTransitionReceiver {
    _node: Node<ipc::Service>,
    _service: TrFactory,
    subscriber: Subscriber<ipc::Service, [Transition], TransitionBatchHeader>,
}

impl IpcTransitionReceiver {
    /// The learner's end of `run`'s transitions.
    pub fn connect(run: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        let node = node("learner", run)?;
        let service = open_transitions(&node, run, l)?;
        let subscriber = service.subscriber_builder().create().map_err(|e| {
            err(
                format!(
                    "cannot subscribe to {:?} (is another learner running this run?)",
                    transitions_service(run)
                ),
                e,
            )
        })?;
        Ok(IpcTransitionReceiver {
            _node: node,
            _service: service,
            subscriber,
        })
    }
}

impl TransitionReceiver for IpcTransitionReceiver {
    fn receive(
        &mut self,
        f: &mut dyn FnMut(&TransitionBatchHeader, &[Transition]),
    ) -> Result<bool, PipeError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => {
                f(sample.user_header(), sample.payload());
                Ok(true)
            }
            Ok(None) => Ok(false),
            Err(e) => Err(err("cannot receive transitions", e)),
        }
    }

    fn wait(&mut self, timeout: Duration) {
        std::thread::sleep(timeout.min(Duration::from_micros(100)));
    }
}

/// The learner's publisher of snapshots.
pub struct IpcPolicyPublisher {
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
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(l.snapshot_bytes.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            // A snapshot is megabytes; iceoryx2's worst case (one per subscriber buffer and
            // borrow) would be hundreds. Keep a few: when all are in use, skip a snapshot.
            .override_sample_preallocation(|_| 6)
            .create()
            .map_err(|e| err(format!("cannot publish on {:?}", policy_service(run)), e))?;
        Ok(IpcPolicyPublisher {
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
            return Err(PipeError::Ipc(format!(
                "a snapshot of {} bytes exceeds the policy service's {} bytes",
                weights.len(),
                self.max_bytes
            )));
        }
        let Ok(mut sample) = self.publisher.loan_slice_uninit(weights.len()) else {
            return Ok(false);
        };
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(weights);
        sample
            .send()
            .map_err(|e| err("cannot send a policy snapshot", e))?;
        Ok(true)
    }

    fn connect_new(&mut self) -> Result<(), PipeError> {
        // Delivers the history (the newest snapshot) to subscribers that came since.
        self.publisher
            .update_connections()
            .map_err(|e| err("cannot connect new policy subscribers", e))
    }
}

/// A worker's subscriber of snapshots.
pub struct IpcPolicySubscriber {
    _node: Node<ipc::Service>,
    _service: PolFactory,
    subscriber: Subscriber<ipc::Service, [u8], PolicyHeader>,
}

impl IpcPolicySubscriber {
    /// A worker's end of `run`'s policy.
    pub fn connect(run: &str, role: &str, l: &IpcLimits) -> Result<Self, PipeError> {
        let node = node(&format!("{role}-policy"), run)?;
        let service = open_policy(&node, run, l)?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| err(format!("cannot subscribe to {:?}", policy_service(run)), e))?;
        Ok(IpcPolicySubscriber {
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
                Err(e) => return Err(err("cannot receive a policy snapshot", e)),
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
