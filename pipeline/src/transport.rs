//! The pipeline's transport: what workers and the learner need from a channel, and its
//! one-process implementation (crossbeam channels and a shared latest-snapshot cell).
//! The iceoryx2 implementation of the same traits is in [`super::ipc`]; the Unix-socket
//! one the benchmark compares against is in the bench crate.
//!
//! Transitions go one way, in batches, and are never dropped by the transport: a full
//! queue answers [`Delivery::Full`] and the worker sends the same batch again later (that
//! wait is what holds the replay ratio). Policy snapshots go the other way and only the
//! newest matters: a subscriber that falls behind skips to it.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam::channel::{Receiver, RecvTimeoutError, Sender, TrySendError};
use hvacrl_schema::{PolicyHeader, Transition, TransitionBatchHeader};

use super::PipeError;

/// What became of one send.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Delivery {
    /// The learner's queue holds it.
    Delivered,
    /// The queue is full: send it again later.
    Full,
    /// No learner is connected (not up yet, or gone): send it again later.
    NoReceiver,
}

/// A worker's end of `<run>/transitions`.
pub trait TransitionSender {
    /// Offer one batch. Nothing is kept on anything but [`Delivery::Delivered`].
    fn send(
        &mut self,
        header: &TransitionBatchHeader,
        batch: &[Transition],
    ) -> Result<Delivery, PipeError>;
}

/// The learner's end of `<run>/transitions`.
pub trait TransitionReceiver {
    /// Hand the oldest pending batch to `f`; false when none is pending.
    fn receive(
        &mut self,
        f: &mut dyn FnMut(&TransitionBatchHeader, &[Transition]),
    ) -> Result<bool, PipeError>;

    /// Wait up to `timeout` for a batch to arrive (may return early).
    fn wait(&mut self, timeout: Duration);
}

/// The learner's end of `<run>/policy`.
pub trait PolicyPublisher {
    /// Publish one snapshot; false when it could not be placed now (it is skipped; a later
    /// one supersedes it).
    fn publish(&mut self, header: &PolicyHeader, weights: &[u8]) -> Result<bool, PipeError>;

    /// Connect subscribers that came since the last publish and hand them the newest
    /// snapshot (called while the learner waits for transitions).
    fn connect_new(&mut self) -> Result<(), PipeError> {
        Ok(())
    }
}

/// A worker's end of `<run>/policy`.
pub trait PolicySubscriber {
    /// Hand the newest snapshot newer than `have` (a version) to `f`, skipping older
    /// pending ones; false when there is none. Never blocks.
    fn latest(
        &mut self,
        have: Option<u64>,
        f: &mut dyn FnMut(&PolicyHeader, &[u8]),
    ) -> Result<bool, PipeError>;

    /// Wait up to `timeout` for a snapshot (may return early).
    fn wait(&mut self, timeout: Duration);
}

/// One batch in the one-process queue.
type Batch = (TransitionBatchHeader, Vec<Transition>);

/// The one-process transitions channel: a bounded crossbeam queue of batches.
pub fn transition_channel(queue_batches: usize) -> (ChannelSender, ChannelReceiver) {
    let (tx, rx) = crossbeam::channel::bounded(queue_batches.max(1));
    (ChannelSender { tx }, ChannelReceiver { rx, pending: None })
}

/// A worker thread's sender.
#[derive(Clone)]
pub struct ChannelSender {
    tx: Sender<Batch>,
}

impl TransitionSender for ChannelSender {
    fn send(
        &mut self,
        header: &TransitionBatchHeader,
        batch: &[Transition],
    ) -> Result<Delivery, PipeError> {
        match self.tx.try_send((*header, batch.to_vec())) {
            Ok(()) => Ok(Delivery::Delivered),
            Err(TrySendError::Full(_)) => Ok(Delivery::Full),
            Err(TrySendError::Disconnected(_)) => Ok(Delivery::NoReceiver),
        }
    }
}

/// The learner thread's receiver.
pub struct ChannelReceiver {
    rx: Receiver<Batch>,
    /// A batch `wait` took off the queue.
    pending: Option<Batch>,
}

impl TransitionReceiver for ChannelReceiver {
    fn receive(
        &mut self,
        f: &mut dyn FnMut(&TransitionBatchHeader, &[Transition]),
    ) -> Result<bool, PipeError> {
        let b = match self.pending.take() {
            Some(b) => b,
            None => match self.rx.try_recv() {
                Ok(b) => b,
                Err(_) => return Ok(false),
            },
        };
        f(&b.0, &b.1);
        Ok(true)
    }

    fn wait(&mut self, timeout: Duration) {
        if self.pending.is_some() {
            return;
        }
        match self.rx.recv_timeout(timeout) {
            Ok(b) => self.pending = Some(b),
            Err(RecvTimeoutError::Timeout) => {}
            // Every worker is gone: do not spin.
            Err(RecvTimeoutError::Disconnected) => std::thread::sleep(timeout),
        }
    }
}

/// A published snapshot: header and weight bytes.
type Snapshot = Arc<(PolicyHeader, Vec<u8>)>;

/// The newest snapshot, shared by the learner thread and the worker threads.
#[derive(Clone, Default)]
pub struct PolicyCell {
    inner: Arc<(Mutex<Option<Snapshot>>, std::sync::Condvar)>,
}

impl PolicyCell {
    /// An empty cell.
    pub fn new() -> PolicyCell {
        PolicyCell::default()
    }

    fn get(&self) -> Option<Snapshot> {
        self.inner.0.lock().map(|g| g.clone()).unwrap_or(None)
    }
}

impl PolicyPublisher for PolicyCell {
    fn publish(&mut self, header: &PolicyHeader, weights: &[u8]) -> Result<bool, PipeError> {
        let snap = Arc::new((*header, weights.to_vec()));
        let mut g = self
            .inner
            .0
            .lock()
            .map_err(|_| PipeError::Closed("the policy cell's lock is poisoned".into()))?;
        *g = Some(snap);
        self.inner.1.notify_all();
        Ok(true)
    }
}

impl PolicySubscriber for PolicyCell {
    fn latest(
        &mut self,
        have: Option<u64>,
        f: &mut dyn FnMut(&PolicyHeader, &[u8]),
    ) -> Result<bool, PipeError> {
        let Some(snap) = self.get() else {
            return Ok(false);
        };
        if have.is_some_and(|v| v >= snap.0.version) && !snap.0.done() {
            return Ok(false);
        }
        f(&snap.0, &snap.1);
        Ok(true)
    }

    fn wait(&mut self, timeout: Duration) {
        if let Ok(g) = self.inner.0.lock() {
            let _ = self.inner.1.wait_timeout(g, timeout);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_queue_refuses_and_keeps_nothing() {
        let (mut tx, mut rx) = transition_channel(2);
        let h = TransitionBatchHeader::default();
        let batch = [Transition::zeroed(); 3];
        assert_eq!(tx.send(&h, &batch).unwrap(), Delivery::Delivered);
        assert_eq!(tx.send(&h, &batch).unwrap(), Delivery::Delivered);
        assert_eq!(tx.send(&h, &batch).unwrap(), Delivery::Full);
        let mut n = 0;
        while rx.receive(&mut |_, b| n += b.len()).unwrap() {}
        assert_eq!(n, 6);
        drop(rx);
        assert_eq!(tx.send(&h, &batch).unwrap(), Delivery::NoReceiver);
    }

    #[test]
    fn subscribers_skip_to_the_newest_snapshot() {
        let mut cell = PolicyCell::new();
        let mut sub = cell.clone();
        let mut h = PolicyHeader {
            schema_fingerprint: 0,
            version: 1,
            byte_len: 1,
            checksum: 0,
            transitions_consumed: 0,
            updates: 0,
            run_tag: 0,
            tensor_count: 0,
            flags: 0,
        };
        assert!(!sub.latest(None, &mut |_, _| {}).unwrap());
        cell.publish(&h, &[1]).unwrap();
        h.version = 2;
        cell.publish(&h, &[2]).unwrap();
        let mut got = Vec::new();
        assert!(sub
            .latest(None, &mut |h, w| got.push((h.version, w[0])))
            .unwrap());
        assert_eq!(got, vec![(2, 2)]);
        assert!(!sub.latest(Some(2), &mut |_, _| {}).unwrap());
    }
}
