//! A small team of threads that steps a vector environment's members, the calling thread
//! among them.
//!
//! A vector step is short: at n = 8 each environment's step is a few microseconds. Waking a
//! sleeping thread costs about as much as the work (a futex wake and a reschedule, tens of
//! microseconds on a virtual machine), so a pool whose threads sleep between steps loses
//! most of the parallelism. Here the helpers spin for a while after each step (`spin`,
//! `HVACRL_SPIN_US`, default 50 µs) watching for the next one, and only then sleep; the
//! caller publishes a step by bumping an epoch, works on items itself, and waits for the
//! helpers to finish theirs.
//!
//! Items are dealt in contiguous blocks, one per thread, which each thread takes from the
//! front; a thread that has finished its block takes what is left of the others' from
//! their backs (a helper the system has descheduled holds up nobody). Each block's cursor
//! and the epoch have cache lines of their own, and a thread touches another's only when
//! it steals, so the threads do not contend for lines while they work.
//!
//! A panic in a job is caught where it happens and comes back as the step's error: no
//! thread is left waiting, and the panic does not cross into Python.

use std::cell::UnsafeCell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A job: item index → done; any error message is the step's.
type JobFn<'a> = dyn Fn(usize) -> Result<(), String> + Sync + 'a;
type Job<'a> = &'a JobFn<'a>;

/// A value on cache lines of its own (two: the adjacent-line prefetcher pairs them).
#[repr(align(128))]
pub struct Padded<T>(pub T);

impl<T> std::ops::Deref for Padded<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.0
    }
}

/// A block of items, `[front, back)`, packed in one word so that its owner (taking from the
/// front) and a thief (taking from the back) agree on every item with one CAS.
struct Block(Padded<AtomicU64>);

impl Block {
    fn new() -> Block {
        Block(Padded(AtomicU64::new(0)))
    }

    fn set(&self, front: u32, back: u32) {
        self.0.store(
            (u64::from(front) << 32) | u64::from(back),
            Ordering::Release,
        );
    }

    /// Take the item at the front (`steal`: at the back), if any is left.
    fn take(&self, steal: bool) -> Option<usize> {
        let mut v = self.0.load(Ordering::Acquire);
        loop {
            let (front, back) = ((v >> 32) as u32, v as u32);
            if front >= back {
                return None;
            }
            let (next, item) = if steal {
                ((u64::from(front) << 32) | u64::from(back - 1), back - 1)
            } else {
                ((u64::from(front + 1) << 32) | u64::from(back), front)
            };
            match self
                .0
                .compare_exchange_weak(v, next, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => return Some(item as usize),
                Err(now) => v = now,
            }
        }
    }
}

/// What the caller and the helpers share.
struct Shared {
    /// Bumped once per step; helpers watch it.
    epoch: Padded<AtomicU64>,
    /// The step's job (lifetime erased; see [`Team::run`]). Written by the caller only
    /// while no helper is in a step, before the epoch that publishes it; read by helpers
    /// only after they see that epoch.
    job: UnsafeCell<Option<JobPtr>>,
    /// The step's items, one block per thread (the caller's first).
    blocks: Vec<Block>,
    /// Helpers still working on the current step.
    busy: Padded<AtomicUsize>,
    /// The first error of the step (`failed` says whether there is one).
    error: Mutex<Option<String>>,
    failed: AtomicBool,
    /// Sleeping helpers wait here; `sleepers` counts them (changed under `sleep`).
    wake: Condvar,
    sleep: Mutex<()>,
    sleepers: AtomicUsize,
    stop: AtomicBool,
    spin: Duration,
}

/// The job pointer, lifetime erased.
#[derive(Clone, Copy)]
struct JobPtr(*const JobFn<'static>);

// SAFETY: the pointee is `Sync`, and `Team::run` keeps it alive until every helper is done.
unsafe impl Send for JobPtr {}

// SAFETY: `job` is accessed under the epoch protocol (see its doc); everything else is
// atomics and locks.
unsafe impl Sync for Shared {}

impl Shared {
    /// The step's first error, cleared for the next step.
    fn first_error(&self) -> Result<(), String> {
        if self.failed.swap(false, Ordering::AcqRel) {
            if let Some(e) = self
                .error
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .take()
            {
                return Err(e);
            }
        }
        Ok(())
    }

    /// Thread `me`'s part of a step: its own block from the front, then what is left of
    /// the others' from their backs.
    fn work(&self, me: usize, job: Job<'_>) {
        let t = self.blocks.len();
        for k in 0..t {
            let (block, steal) = (&self.blocks[(me + k) % t], k > 0);
            while let Some(i) = block.take(steal) {
                self.run_one(i, job);
            }
        }
    }

    /// Run item `i`, keeping the step's first error (a panic is one).
    fn run_one(&self, i: usize, job: Job<'_>) {
        let outcome = catch_unwind(AssertUnwindSafe(|| job(i)))
            .unwrap_or_else(|p| Err(format!("environment {i} panicked: {}", panic_message(p))));
        if let Err(e) = outcome {
            let mut slot = self.error.lock().unwrap_or_else(PoisonError::into_inner);
            slot.get_or_insert(e);
            self.failed.store(true, Ordering::Release);
        }
    }
}

/// A panic's message. The payload is dropped here, where a `Drop` of its own that panics
/// cannot unwind out of a step (its second payload is leaked instead).
pub fn panic_message(p: Box<dyn std::any::Any + Send>) -> String {
    let text = p
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into());
    if let Err(again) = catch_unwind(AssertUnwindSafe(move || drop(p))) {
        std::mem::forget(again);
    }
    text
}

/// Helper `me`'s loop (`me` ≥ 1: its block); `seen` is the epoch when it was made (a step
/// published before the thread got going is still its to join).
fn helper(shared: Arc<Shared>, me: usize, mut seen: u64) {
    loop {
        // Spin for the next step, then sleep.
        let start = Instant::now();
        let mut spins = 0u32;
        loop {
            if shared.stop.load(Ordering::Acquire) {
                return;
            }
            let e = shared.epoch.load(Ordering::Acquire);
            if e != seen {
                seen = e;
                break;
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && start.elapsed() > shared.spin {
                // Sleep. The caller bumps the epoch, then reads `sleepers` (both SeqCst):
                // either it sees this helper counted and wakes it under `sleep`, or this
                // helper sees the new epoch and does not wait.
                let mut guard = shared.sleep.lock().unwrap_or_else(PoisonError::into_inner);
                shared.sleepers.fetch_add(1, Ordering::SeqCst);
                while shared.epoch.load(Ordering::SeqCst) == seen
                    && !shared.stop.load(Ordering::SeqCst)
                {
                    guard = shared
                        .wake
                        .wait(guard)
                        .unwrap_or_else(PoisonError::into_inner);
                }
                shared.sleepers.fetch_sub(1, Ordering::SeqCst);
                continue;
            }
            std::hint::spin_loop();
        }
        // SAFETY: the epoch just seen was published after the job was written, and the
        // caller does not touch `job` again before `busy` is back to zero.
        if let Some(JobPtr(ptr)) = unsafe { *shared.job.get() } {
            // SAFETY: `Team::run` waits for `busy` to reach zero before it returns, so the
            // closure is alive here.
            let f = unsafe { &*ptr };
            shared.work(me, f);
        }
        shared.busy.fetch_sub(1, Ordering::AcqRel);
    }
}

/// The team (see the module doc).
pub struct Team {
    shared: Arc<Shared>,
    helpers: Vec<JoinHandle<()>>,
}

impl Team {
    /// A team of `threads` (the caller and `threads - 1` helpers).
    pub fn new(threads: usize) -> Team {
        let spin = std::env::var("HVACRL_SPIN_US")
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(50);
        let shared = Arc::new(Shared {
            epoch: Padded(AtomicU64::new(0)),
            job: UnsafeCell::new(None),
            // A helper that fails to start leaves its block to be stolen by the others.
            blocks: (0..threads.max(1)).map(|_| Block::new()).collect(),
            busy: Padded(AtomicUsize::new(0)),
            error: Mutex::new(None),
            failed: AtomicBool::new(false),
            wake: Condvar::new(),
            sleep: Mutex::new(()),
            sleepers: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
            spin: Duration::from_micros(spin),
        });
        let helpers = (1..threads.max(1))
            .filter_map(|i| {
                let s = shared.clone();
                std::thread::Builder::new()
                    .name(format!("hvacrl-vec-{i}"))
                    .spawn(move || helper(s, i, 0))
                    .ok()
            })
            .collect();
        Team { shared, helpers }
    }

    /// Threads in the team, the caller included.
    pub fn threads(&self) -> usize {
        self.helpers.len() + 1
    }

    /// Run `job(i)` for every `i < items`, spread over the team; the first error, if any
    /// (every item runs, whether or not another failed). `&mut`: one step at a time, and
    /// no job can start another on the same team.
    pub fn run(&mut self, items: usize, job: Job<'_>) -> Result<(), String> {
        let s = &*self.shared;
        let Ok(n) = u32::try_from(items) else {
            return Err(format!(
                "{items} items: a team runs at most {} at once",
                u32::MAX
            ));
        };
        if self.helpers.is_empty() || items <= 1 {
            for i in 0..items {
                s.run_one(i, job);
            }
            return s.first_error();
        }
        // SAFETY (the lifetime erasure): this function does not return (nor unwind: jobs'
        // panics and their payloads are caught in `run_one`) before every helper has left
        // the step (`busy` back to zero), and none touches the job after that.
        let erased: *const JobFn<'_> = job;
        let ptr = JobPtr(unsafe {
            std::mem::transmute::<*const JobFn<'_>, *const JobFn<'static>>(erased)
        });
        // SAFETY: no helper is in a step (the last run waited for `busy` == 0, and `&mut
        // self` rules out another run meanwhile), so none reads `job` until the epoch below
        // publishes it.
        unsafe { *s.job.get() = Some(ptr) };
        let t = s.blocks.len() as u64;
        for (k, block) in s.blocks.iter().enumerate() {
            let edge = |k: u64| (u64::from(n) * k / t) as u32;
            block.set(edge(k as u64), edge(k as u64 + 1));
        }
        s.busy.store(self.helpers.len(), Ordering::Release);
        s.epoch.fetch_add(1, Ordering::SeqCst);
        if s.sleepers.load(Ordering::SeqCst) > 0 {
            let _guard = s.sleep.lock().unwrap_or_else(PoisonError::into_inner);
            s.wake.notify_all();
        }
        s.work(0, job);
        while s.busy.load(Ordering::Acquire) > 0 {
            std::hint::spin_loop();
        }
        // SAFETY: every helper is out of the step.
        unsafe { *s.job.get() = None };
        s.first_error()
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        {
            let _guard = self
                .shared
                .sleep
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            self.shared.wake.notify_all();
        }
        for h in self.helpers.drain(..) {
            let _ = h.join();
        }
    }
}

/// Mutable access to distinct elements of a slice from the team's threads: each index is
/// handed to exactly one thread per [`Team::run`], so no element is aliased.
pub struct Cells<'a, T> {
    ptr: *mut T,
    len: usize,
    _slice: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: elements go to one thread each (see the type doc); `T: Send` lets them move.
unsafe impl<T: Send> Sync for Cells<'_, T> {}

impl<'a, T> Cells<'a, T> {
    pub fn new(slice: &'a mut [T]) -> Cells<'a, T> {
        Cells {
            ptr: slice.as_mut_ptr(),
            len: slice.len(),
            _slice: std::marker::PhantomData,
        }
    }

    /// Element `i`.
    ///
    /// # Safety
    /// No other reference to element `i` may be live: call it once per index and run.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn get(&self, i: usize) -> &mut T {
        assert!(i < self.len, "index {i} of {}", self.len);
        // SAFETY: in bounds (checked), and unaliased by the caller's contract.
        unsafe { &mut *self.ptr.add(i) }
    }
}
