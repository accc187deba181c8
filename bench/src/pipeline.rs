//! `hvacrl bench pipeline`, the transport part: transitions/s from N publishers to one
//! subscriber through (a) the pipeline's iceoryx2 transport, (b) its one-process crossbeam
//! transport, (c) a Unix-domain socket carrying bincode-encoded batches, with the CPU each
//! side spends per transition.
//!
//! Publishers send synthetic batches as fast as the transport takes them; the subscriber
//! copies every transition into a ring (what the replay does). iceoryx2 and crossbeam go
//! through the exact `TransitionSender` / `TransitionReceiver` code the pipeline uses; each
//! iceoryx2 publisher has its own node, as a worker process does. Publishers are threads of
//! this process, so per-thread CPU clocks can split the cost.

use std::io::{BufReader, BufWriter, Write as _};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use hvacrl_pipeline::ipc::{IpcLimits, IpcTransitionReceiver, IpcTransitionSender};
use hvacrl_pipeline::transport::{
    transition_channel, Delivery, TransitionReceiver, TransitionSender,
};
use hvacrl_schema::layout::OBS_DIM;
use hvacrl_schema::{Transition, TransitionBatchHeader};
use serde::Serialize;

/// One measured point.
#[derive(Clone, Debug, Serialize)]
pub struct TransportPoint {
    /// `iceoryx2`, `crossbeam` or `uds`.
    pub transport: String,
    pub publishers: usize,
    /// Transitions per batch.
    pub batch: usize,
    /// Delivered to the subscriber and copied into its ring, per second.
    pub transitions_per_s: f64,
    /// Megabytes of transitions per second.
    pub mb_per_s: f64,
    /// CPU the publishers spent per transition sent (encoding, copying, retries), µs.
    pub publisher_cpu_us_per_transition: f64,
    /// CPU the subscriber side spent per transition (receiving, decoding, the ring copy), µs.
    pub subscriber_cpu_us_per_transition: f64,
    /// Sends the transport refused because the subscriber's queue was full (retried).
    pub full_retries: u64,
}

/// CPU time of the calling thread, seconds.
pub fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe {
        libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts);
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// A run id (or domain name) no other benchmark run uses: `bench-<what>-<pid>-<ns>`.
pub(crate) fn unique(what: &str) -> String {
    format!(
        "bench-{what}-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0)
    )
}

pub(crate) fn batch_of(n: usize, worker: u32) -> Vec<Transition> {
    (0..n)
        .map(|i| {
            let mut t = Transition::zeroed();
            for (k, v) in t.obs.iter_mut().enumerate() {
                *v = (i * OBS_DIM + k) as f32 * 0.001;
            }
            t.next_obs = t.obs;
            t.env_id = worker;
            t.step = i as u32;
            t
        })
        .collect()
}

/// The ring the subscriber copies into (as the replay would).
struct Ring {
    slots: Vec<Transition>,
    next: usize,
}

impl Ring {
    fn new() -> Ring {
        Ring {
            slots: vec![Transition::zeroed(); 1 << 16],
            next: 0,
        }
    }

    fn push(&mut self, batch: &[Transition]) {
        for t in batch {
            self.slots[self.next] = *t;
            self.next = (self.next + 1) & (self.slots.len() - 1);
        }
    }
}

pub(crate) struct Shared {
    pub(crate) stop: AtomicBool,
    measuring: AtomicBool,
    sent: AtomicU64,
    retries: AtomicU64,
    pub_cpu_ns: AtomicU64,
}

/// `run`: the run the batches are stamped with (the remote transport's receipts count
/// only its own run's batches).
pub(crate) fn publisher_loop(
    tx: &mut dyn TransitionSender,
    shared: &Shared,
    run: &str,
    worker: u32,
    batch: usize,
) {
    let b = batch_of(batch, worker);
    let mut h = TransitionBatchHeader {
        schema_fingerprint: hvacrl_schema::schema_fingerprint(),
        run_tag: hvacrl_schema::run_tag(run),
        worker_id: worker,
        count: batch as u32,
        ..TransitionBatchHeader::default()
    };
    let mut cpu0 = None;
    let (mut sent, mut retries) = (0u64, 0u64);
    while !shared.stop.load(Ordering::Relaxed) {
        if cpu0.is_none() && shared.measuring.load(Ordering::Relaxed) {
            cpu0 = Some(thread_cpu_s());
            sent = 0;
            retries = 0;
        }
        match tx.send(&h, &b) {
            Ok(Delivery::Delivered) => {
                h.seq += 1;
                sent += batch as u64;
            }
            Ok(_) => {
                retries += 1;
                std::thread::yield_now();
            }
            Err(e) => {
                eprintln!("publisher {worker}: {e}");
                break;
            }
        }
    }
    if let Some(c) = cpu0 {
        shared.sent.fetch_add(sent, Ordering::Relaxed);
        shared.retries.fetch_add(retries, Ordering::Relaxed);
        shared
            .pub_cpu_ns
            .fetch_add(((thread_cpu_s() - c) * 1e9) as u64, Ordering::Relaxed);
    }
}

/// Run the subscriber for `warmup + seconds`, counting only the timed part.
pub(crate) fn subscriber_loop(
    rx: &mut dyn TransitionReceiver,
    shared: &Shared,
    warmup: Duration,
    seconds: f64,
) -> (u64, f64, f64) {
    let mut ring = Ring::new();
    let start = Instant::now();
    while start.elapsed() < warmup {
        let _ = rx.receive(&mut |_, b| ring.push(b));
    }
    shared.measuring.store(true, Ordering::Relaxed);
    let t0 = Instant::now();
    let cpu0 = thread_cpu_s();
    let mut got = 0u64;
    while t0.elapsed().as_secs_f64() < seconds {
        match rx.receive(&mut |_, b| {
            ring.push(b);
            got += b.len() as u64;
        }) {
            Ok(true) => {}
            Ok(false) => std::thread::yield_now(),
            Err(e) => {
                eprintln!("subscriber: {e}");
                break;
            }
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu = thread_cpu_s() - cpu0;
    shared.stop.store(true, Ordering::Relaxed);
    std::hint::black_box(&ring.slots[ring.next]);
    (got, wall, cpu)
}

pub(crate) fn point(
    transport: &str,
    publishers: usize,
    batch: usize,
    shared: &Shared,
    (got, wall, sub_cpu): (u64, f64, f64),
) -> TransportPoint {
    let sent = shared.sent.load(Ordering::Relaxed).max(1) as f64;
    TransportPoint {
        transport: transport.to_string(),
        publishers,
        batch,
        transitions_per_s: got as f64 / wall,
        mb_per_s: got as f64 * std::mem::size_of::<Transition>() as f64 / wall / 1e6,
        publisher_cpu_us_per_transition: shared.pub_cpu_ns.load(Ordering::Relaxed) as f64
            / 1e3
            / sent,
        subscriber_cpu_us_per_transition: sub_cpu * 1e6 / got.max(1) as f64,
        full_retries: shared.retries.load(Ordering::Relaxed),
    }
}

pub(crate) fn shared() -> Shared {
    Shared {
        stop: AtomicBool::new(false),
        measuring: AtomicBool::new(false),
        sent: AtomicU64::new(0),
        retries: AtomicU64::new(0),
        pub_cpu_ns: AtomicU64::new(0),
    }
}

pub(crate) const WARMUP: Duration = Duration::from_millis(300);

/// The pipeline's iceoryx2 transport, `publishers` nodes publishing to one subscriber.
pub fn iceoryx2(
    publishers: usize,
    batch: usize,
    queue: usize,
    seconds: f64,
) -> Result<TransportPoint, String> {
    let run = unique(&format!("pipe-{publishers}"));
    let lim = IpcLimits {
        max_workers: publishers + 2,
        queue_batches: queue,
        max_batch: batch,
        snapshot_bytes: 1,
        window_batches: 16,
    };
    let s = shared();
    let mut rx = IpcTransitionReceiver::connect(&run, &lim).map_err(|e| e.to_string())?;
    let out = std::thread::scope(|scope| {
        for w in 0..publishers {
            let (s, run) = (&s, &run);
            scope.spawn(move || {
                match IpcTransitionSender::connect(run, &format!("bench-{w}"), &lim) {
                    Ok(mut tx) => publisher_loop(&mut tx, s, run, w as u32, batch),
                    Err(e) => eprintln!("publisher {w}: {e}"),
                }
            });
        }
        subscriber_loop(&mut rx, &s, WARMUP, seconds)
    });
    Ok(point("iceoryx2", publishers, batch, &s, out))
}

/// The one-process transport: crossbeam channels between threads.
pub fn crossbeam(publishers: usize, batch: usize, queue: usize, seconds: f64) -> TransportPoint {
    let s = shared();
    let (tx, mut rx) = transition_channel(queue);
    let out = std::thread::scope(|scope| {
        for w in 0..publishers {
            let mut tx = tx.clone();
            let s = &s;
            scope.spawn(move || publisher_loop(&mut tx, s, "crossbeam", w as u32, batch));
        }
        drop(tx);
        subscriber_loop(&mut rx, &s, WARMUP, seconds)
    });
    point("crossbeam", publishers, batch, &s, out)
}

/// A transition as bincode sees it (field by field, little-endian, fixed-width integers).
struct Wire(Transition);

/// `Wire`'s bincode encoding and decoding: the fields of `Transition` in this order, then
/// its padding (not on the wire, zero).
macro_rules! wire_fields {
    ($($field:ident),+; padding $($pad:ident),+) => {
        impl bincode::Encode for Wire {
            fn encode<E: bincode::enc::Encoder>(
                &self,
                e: &mut E,
            ) -> Result<(), bincode::error::EncodeError> {
                $(self.0.$field.encode(e)?;)+
                Ok(())
            }
        }

        impl<C> bincode::Decode<C> for Wire {
            fn decode<D: bincode::de::Decoder<Context = C>>(
                d: &mut D,
            ) -> Result<Self, bincode::error::DecodeError> {
                Ok(Wire(Transition {
                    $($field: bincode::Decode::decode(d)?,)+
                    $($pad: 0,)+
                }))
            }
        }
    };
}

wire_fields!(
    obs, next_obs, reward, mask, next_mask, env_id, step, action, done, truncated, horizon,
    label, labelled, zone_rewards, episode_id, policy_version;
    padding _pad, _pad2
);

fn wire_config() -> impl bincode::config::Config {
    bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
}

/// Batches over a Unix-domain socket, bincode-encoded: a sender per publisher connection.
struct UdsSender {
    out: BufWriter<UnixStream>,
    scratch: Vec<Wire>,
}

impl TransitionSender for UdsSender {
    fn send(
        &mut self,
        _h: &TransitionBatchHeader,
        batch: &[Transition],
    ) -> Result<Delivery, hvacrl_pipeline::PipeError> {
        self.scratch.clear();
        self.scratch.extend(batch.iter().map(|t| Wire(*t)));
        bincode::encode_into_std_write(&self.scratch, &mut self.out, wire_config())
            .and_then(|_| {
                self.out
                    .flush()
                    .map_err(|e| bincode::error::EncodeError::Io { inner: e, index: 0 })
            })
            .map_err(|e| hvacrl_pipeline::PipeError::Closed(format!("socket: {e}")))?;
        Ok(Delivery::Delivered)
    }
}

/// A Unix-domain socket with bincode: one reader thread per connection decodes batches and
/// copies them into its ring (the natural way to serve sockets).
pub fn uds(
    publishers: usize,
    batch: usize,
    seconds: f64,
    scratch: &Path,
) -> Result<TransportPoint, String> {
    let path = scratch.join(format!(
        "bench-pipe-{}-{publishers}.sock",
        std::process::id()
    ));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let s = shared();
    let got = AtomicU64::new(0);
    let sub_cpu_ns = AtomicU64::new(0);
    let result = std::thread::scope(|scope| -> Result<(u64, f64, f64), String> {
        for w in 0..publishers {
            let (s, path) = (&s, &path);
            scope.spawn(move || match UnixStream::connect(path) {
                Ok(stream) => {
                    let mut tx = UdsSender {
                        out: BufWriter::with_capacity(1 << 20, stream),
                        scratch: Vec::new(),
                    };
                    publisher_loop(&mut tx, s, "uds", w as u32, batch);
                }
                Err(e) => eprintln!("publisher {w}: {e}"),
            });
        }
        let mut readers = Vec::new();
        for _ in 0..publishers {
            let (stream, _) = listener.accept().map_err(|e| e.to_string())?;
            let (s, got, sub_cpu_ns) = (&s, &got, &sub_cpu_ns);
            readers.push(scope.spawn(move || {
                let mut input = BufReader::with_capacity(1 << 20, stream);
                let mut ring = Ring::new();
                let mut cpu0 = None;
                let mut mine = 0u64;
                // Read to the end of the stream (the publisher closes it when told to stop),
                // so no publisher is left blocked in a write.
                loop {
                    let batch: Result<Vec<Wire>, _> =
                        bincode::decode_from_std_read(&mut input, wire_config());
                    let Ok(batch) = batch else { break };
                    let ts: Vec<Transition> = batch.into_iter().map(|w| w.0).collect();
                    ring.push(&ts);
                    if s.measuring.load(Ordering::Relaxed) && !s.stop.load(Ordering::Relaxed) {
                        if cpu0.is_none() {
                            cpu0 = Some(thread_cpu_s());
                        }
                        mine += ts.len() as u64;
                    }
                }
                if let Some(c) = cpu0 {
                    sub_cpu_ns.fetch_add(((thread_cpu_s() - c) * 1e9) as u64, Ordering::Relaxed);
                }
                got.fetch_add(mine, Ordering::Relaxed);
                std::hint::black_box(&ring.slots[ring.next]);
            }));
        }
        std::thread::sleep(WARMUP);
        s.measuring.store(true, Ordering::Relaxed);
        let t0 = Instant::now();
        std::thread::sleep(Duration::from_secs_f64(seconds));
        let wall = t0.elapsed().as_secs_f64();
        s.stop.store(true, Ordering::Relaxed);
        for r in readers {
            let _ = r.join();
        }
        Ok((
            got.load(Ordering::Relaxed),
            wall,
            sub_cpu_ns.load(Ordering::Relaxed) as f64 * 1e-9,
        ))
    });
    let _ = std::fs::remove_file(&path);
    Ok(point("uds", publishers, batch, &s, result?))
}

/// Publishers to measure on this machine: 1, 2, 4, … up to the cores.
pub fn publisher_counts() -> Vec<usize> {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut v = vec![1];
    while v[v.len() - 1] * 2 <= cores {
        let n = v[v.len() - 1] * 2;
        v.push(n);
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wire_encoding_round_trips_a_transition_field_by_field() {
        let mut t = Transition::zeroed();
        t.obs[0] = 1.5;
        t.next_obs[OBS_DIM - 1] = -2.0;
        (t.reward, t.mask, t.next_mask, t.env_id, t.step) = (0.25, 7, 9, 3, 11);
        (t.action, t.done, t.truncated, t.horizon) = (1234, 1, 0, 6);
        (t.label, t.labelled, t.zone_rewards[6]) = (77, 1, 0.5);
        (t.episode_id, t.policy_version) = (u64::MAX, 5);
        let bytes = bincode::encode_to_vec(Wire(t), wire_config()).unwrap();
        // Fixed-width fields, no padding.
        let padding = 1 + 4;
        assert_eq!(bytes.len(), size_of::<Transition>() - padding);
        let (Wire(back), read): (Wire, usize) =
            bincode::decode_from_slice(&bytes, wire_config()).unwrap();
        assert_eq!((back, read), (t, bytes.len()));
    }
}
