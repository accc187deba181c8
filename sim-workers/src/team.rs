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
//! The caller never waits for a helper that has not started on a step: a helper joins a
//! step only while it is open, and the caller closes it when every item is taken, then
//! waits only for the helpers that joined (and are finishing an item). A helper that is
//! asleep, or that the system has put on the caller's own core, costs the step its share
//! of the parallelism, never a wait for the scheduler (which had the caller spin for
//! milliseconds waiting for a helper that could not run; steps per second fell eightfold
//! for a while after the process had run other threads). While it waits, the caller
//! spins briefly and then yields its core, so that a helper sharing it can finish.
//!
//! Waking sleeping helpers is worth it only when they will be useful: when steps come
//! densely (the last ended within the spin window, so the helpers will stay awake for the
//! next ones) or when a step's work is long against the time a helper takes to wake (both
//! measured as the team runs). Otherwise, as when a policy computes for a few hundred
//! microseconds between steps, the caller runs the step alone and the helpers sleep on: a
//! helper woken then joined only at the end of the step, and made it slower than one
//! thread's.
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

/// `Shared::open` between steps.
const CLOSED: u64 = u64::MAX;

/// What the caller and the helpers share.
struct Shared {
    /// Bumped once per step; helpers watch it.
    epoch: Padded<AtomicU64>,
    /// The epoch of the step helpers may join, or [`CLOSED`].
    open: Padded<AtomicU64>,
    /// The step's job (lifetime erased; see [`Team::run`]). Written by the caller only
    /// while the team is closed and no helper is in it (`active` zero), before the epoch
    /// that publishes it; read by helpers only after they have joined that epoch's step.
    job: UnsafeCell<Option<JobPtr>>,
    /// The step's items, one block per thread (the caller's first).
    blocks: Vec<Block>,
    /// Helpers in the current step (or checking whether they may join it).
    active: Padded<AtomicUsize>,
    /// The first error of the step (`failed` says whether there is one).
    error: Mutex<Option<String>>,
    failed: AtomicBool,
    /// Sleeping helpers wait here; `sleepers` counts them (changed under `sleep`).
    wake: Condvar,
    sleep: Mutex<()>,
    sleepers: AtomicUsize,
    stop: AtomicBool,
    spin: Duration,
    /// When the first helper woken for a step joined it: nanoseconds since `base`, plus 1
    /// (0: none since the caller last woke them).
    joined_at: Padded<AtomicU64>,
    base: Instant,
    /// Tests: helpers wait here until it is opened before they look for steps (a helper
    /// the system has not run yet).
    #[cfg(test)]
    gate: Arc<(Mutex<bool>, Condvar)>,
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
    fn work(&self, me: usize, job: Job<'_>) -> usize {
        let t = self.blocks.len();
        let mut done = 0;
        for k in 0..t {
            let (block, steal) = (&self.blocks[(me + k) % t], k > 0);
            while let Some(i) = block.take(steal) {
                self.run_one(i, job);
                done += 1;
            }
        }
        done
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
/// published before the thread got going is still its to join, if it is still open).
fn helper(shared: Arc<Shared>, me: usize, mut seen: u64) {
    let mut woken = false;
    #[cfg(test)]
    {
        let (open, cv) = &*shared.gate;
        let mut g = open.lock().unwrap_or_else(PoisonError::into_inner);
        while !*g {
            g = cv.wait(g).unwrap_or_else(PoisonError::into_inner);
        }
    }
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
                woken = true;
                continue;
            }
            std::hint::spin_loop();
        }
        // Join the step if it is still open. Both sides are SeqCst: the caller closes and
        // then reads `active`, a helper counts itself and then reads `open`, so either the
        // caller sees this helper and waits for it, or this helper sees the step closed
        // (or a later one open: it goes round again and joins that) and leaves the job be.
        shared.active.fetch_add(1, Ordering::SeqCst);
        if shared.open.load(Ordering::SeqCst) == seen {
            if std::mem::take(&mut woken) {
                let at = shared.base.elapsed().as_nanos() as u64 + 1;
                let _ =
                    shared
                        .joined_at
                        .compare_exchange(0, at, Ordering::AcqRel, Ordering::Relaxed);
            }
            // SAFETY: the job was written before the epoch just seen was published, and the
            // caller does not touch it again before `active` is back to zero.
            if let Some(JobPtr(ptr)) = unsafe { *shared.job.get() } {
                // SAFETY: `Team::run` waits for `active` to reach zero before it returns, so
                // the closure is alive here.
                let f = unsafe { &*ptr };
                shared.work(me, f);
            }
        }
        shared.active.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The team (see the module doc).
pub struct Team {
    shared: Arc<Shared>,
    helpers: Vec<JoinHandle<()>>,
    /// When the last step ended.
    last_end: Option<Instant>,
    /// Moving means, ns: the caller's time per item, and a sleeping helper's time from
    /// being woken to joining a step.
    item_ns: f64,
    wake_ns: f64,
}

/// Weight of a new sample in the team's moving means.
const EMA: f64 = 0.1;

/// How long helpers spin for the next step before they sleep, unless `HVACRL_SPIN_US` says.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(50);

/// The spin of `HVACRL_SPIN_US` (whole microseconds; unset: [`DEFAULT_SPIN`]); a value
/// that is not one is an error naming it, never silently the default.
pub fn spin_from_env() -> Result<Duration, String> {
    let Some(v) = std::env::var_os("HVACRL_SPIN_US") else {
        return Ok(DEFAULT_SPIN);
    };
    v.to_str()
        .and_then(|s| s.trim().parse::<u64>().ok())
        .map(Duration::from_micros)
        .ok_or_else(|| {
            format!(
                "HVACRL_SPIN_US = {v:?}: expected whole microseconds for the vector env's \
                 threads to spin between steps (default {})",
                DEFAULT_SPIN.as_micros()
            )
        })
}

impl Team {
    /// A team of `threads` (the caller and `threads - 1` helpers) whose helpers spin for
    /// `spin` after each step before they sleep ([`spin_from_env`]).
    pub fn new(threads: usize, spin: Duration) -> Team {
        #[cfg(test)]
        return Team::build(threads, spin, Arc::new((Mutex::new(true), Condvar::new())));
        #[cfg(not(test))]
        Team::build(threads, spin)
    }

    /// The team of [`Team::new`]; in tests, its helpers start looking for steps once
    /// `gate` holds `true`.
    fn build(
        threads: usize,
        spin: Duration,
        #[cfg(test)] gate: Arc<(Mutex<bool>, Condvar)>,
    ) -> Team {
        let shared = Arc::new(Shared {
            epoch: Padded(AtomicU64::new(0)),
            open: Padded(AtomicU64::new(CLOSED)),
            job: UnsafeCell::new(None),
            // A helper that fails to start leaves its block to be stolen by the others.
            blocks: (0..threads.max(1)).map(|_| Block::new()).collect(),
            active: Padded(AtomicUsize::new(0)),
            error: Mutex::new(None),
            failed: AtomicBool::new(false),
            wake: Condvar::new(),
            sleep: Mutex::new(()),
            sleepers: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
            spin,
            joined_at: Padded(AtomicU64::new(0)),
            base: Instant::now(),
            #[cfg(test)]
            gate,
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
        Team {
            shared,
            helpers,
            last_end: None,
            item_ns: 0.0,
            // A futex wake and a reschedule on a virtual machine, until measured.
            wake_ns: 50_000.0,
        }
    }

    /// Threads in the team, the caller included.
    pub fn threads(&self) -> usize {
        self.helpers.len() + 1
    }

    /// Whether sleeping helpers are worth waking for a step of `items` (module doc).
    fn worth_waking(&self, items: usize) -> bool {
        let dense = self
            .last_end
            .is_some_and(|end| end.elapsed() < self.shared.spin);
        dense || items as f64 * self.item_ns > 2.0 * self.wake_ns
    }
}

/// What the caller learns from its part of a step: it ran `mine` items since `start`, and
/// the step ends now. (A function of the two fields: `run` holds the shared state.)
fn ended(item_ns: &mut f64, last_end: &mut Option<Instant>, start: Instant, mine: usize) {
    let now = Instant::now();
    if mine > 0 {
        let per = (now - start).as_nanos() as f64 / mine as f64;
        *item_ns = if *item_ns == 0.0 {
            per
        } else {
            *item_ns + EMA * (per - *item_ns)
        };
    }
    *last_end = Some(now);
}

impl Team {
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
        let asleep = s.sleepers.load(Ordering::SeqCst) >= self.helpers.len();
        if self.helpers.is_empty() || items <= 1 || (asleep && !self.worth_waking(items)) {
            let start = Instant::now();
            for i in 0..items {
                s.run_one(i, job);
            }
            ended(&mut self.item_ns, &mut self.last_end, start, items);
            return s.first_error();
        }
        // SAFETY (the lifetime erasure): this function does not return (nor unwind: jobs'
        // panics and their payloads are caught in `run_one`) before it has closed the step
        // and every helper that joined it has left (`active` back to zero); a helper that
        // comes later finds the step closed and does not touch the job.
        let erased: *const JobFn<'_> = job;
        let ptr = JobPtr(unsafe {
            std::mem::transmute::<*const JobFn<'_>, *const JobFn<'static>>(erased)
        });
        // SAFETY: the team is closed and no helper is in it (the last run closed it and
        // waited for `active` == 0; a helper that comes meanwhile finds it closed), and
        // `&mut self` rules out another run, so none reads `job` until the step below
        // opens and its epoch publishes it.
        unsafe { *s.job.get() = Some(ptr) };
        let t = s.blocks.len() as u64;
        for (k, block) in s.blocks.iter().enumerate() {
            let edge = |k: u64| (u64::from(n) * k / t) as u32;
            block.set(edge(k as u64), edge(k as u64 + 1));
        }
        let epoch = s.epoch.load(Ordering::Relaxed).wrapping_add(1);
        s.open.store(epoch, Ordering::SeqCst);
        s.epoch.store(epoch, Ordering::SeqCst);
        let start = Instant::now();
        let woke = s.sleepers.load(Ordering::SeqCst) > 0;
        // Read only when waking: a dense step (helpers awake) needs no clock read for it.
        let woke_at = if woke {
            s.base.elapsed().as_nanos() as u64
        } else {
            0
        };
        if woke {
            s.joined_at.store(0, Ordering::Relaxed);
            let _guard = s.sleep.lock().unwrap_or_else(PoisonError::into_inner);
            s.wake.notify_all();
        }
        // Every item is taken when the caller's `work` returns (it empties every block).
        let mine = s.work(0, job);
        s.open.store(CLOSED, Ordering::SeqCst);
        ended(&mut self.item_ns, &mut self.last_end, start, mine);
        if woke {
            // A helper that had not joined by now took at least the step to wake.
            let joined = s.joined_at.swap(0, Ordering::AcqRel);
            let waited = if joined > 0 {
                (joined - 1).saturating_sub(woke_at)
            } else {
                s.base.elapsed().as_nanos() as u64 - woke_at
            };
            self.wake_ns += EMA * (waited as f64 - self.wake_ns);
        }
        let mut spins = 0u32;
        while s.active.load(Ordering::SeqCst) > 0 {
            // A joined helper is finishing an item: spin while it likely runs on a core of
            // its own, then give the core up in case it waits for this one.
            spins = spins.saturating_add(1);
            if spins < 4096 {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        // SAFETY: the step is closed and every helper that joined it is out.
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;
    use std::sync::atomic::AtomicU32;

    /// Run `steps` steps of `items` items on `team`; every item must run exactly once per
    /// step. Returns the threads that ran items.
    fn steps(team: &mut Team, items: usize, steps: usize) -> HashSet<std::thread::ThreadId> {
        let runs: Vec<AtomicU32> = (0..items).map(|_| AtomicU32::new(0)).collect();
        let who = Mutex::new(HashSet::new());
        for step in 0..steps {
            let job = |i: usize| -> Result<(), String> {
                runs[i].fetch_add(1, Ordering::Relaxed);
                who.lock().unwrap().insert(std::thread::current().id());
                // Enough work that helpers get to take part.
                std::hint::black_box((0..2_000u64).fold(i as u64, |a, b| a.wrapping_mul(31) ^ b));
                Ok(())
            };
            team.run(items, &job).unwrap();
            for (i, r) in runs.iter().enumerate() {
                assert_eq!(
                    r.load(Ordering::Relaxed),
                    step as u32 + 1,
                    "item {i} at step {step}"
                );
            }
        }
        who.into_inner().unwrap()
    }

    #[test]
    fn every_item_runs_once_per_step() {
        for threads in 1..=4 {
            let mut team = Team::new(threads, DEFAULT_SPIN);
            assert_eq!(team.threads(), threads);
            for items in [0, 1, 2, 3, 7, 8, 33] {
                steps(&mut team, items, 50);
            }
        }
    }

    #[test]
    fn the_caller_never_waits_for_a_helper_that_has_not_started() {
        // Helpers that cannot run (asleep, or waiting for the caller's own core) leave the
        // caller to run every item; once they run, they join later steps, never a stale one.
        let gate = Arc::new((Mutex::new(false), Condvar::new()));
        let mut team = Team::build(3, DEFAULT_SPIN, gate.clone());
        let me = std::thread::current().id();
        let who = steps(&mut team, 8, 200);
        assert_eq!(
            who,
            HashSet::from([me]),
            "only the caller ran while helpers were held"
        );
        *gate.0.lock().unwrap() = true;
        gate.1.notify_all();
        // The helpers start, with the epoch far ahead of what they saw; each step still
        // runs every item once, and the helpers take part (within a generous time).
        let start = Instant::now();
        let mut who = HashSet::new();
        while who.len() < 2 && start.elapsed() < Duration::from_secs(20) {
            who.extend(steps(&mut team, 64, 20));
        }
        assert!(
            who.len() >= 2,
            "no helper joined a step after the gate opened"
        );
    }

    /// Steps of `items` items of about `work_us` each, `gap` apart; how many of them the
    /// caller ran alone.
    fn sparse_steps(team: &mut Team, items: usize, work_us: u64, gap: Duration) -> usize {
        let me = std::thread::current().id();
        let mut alone = 0;
        for _ in 0..30 {
            std::thread::sleep(gap);
            let others = AtomicU32::new(0);
            let job = |_: usize| -> Result<(), String> {
                if std::thread::current().id() != me {
                    others.fetch_add(1, Ordering::Relaxed);
                }
                let end = Instant::now() + Duration::from_micros(work_us);
                while Instant::now() < end {
                    std::hint::spin_loop();
                }
                Ok(())
            };
            team.run(items, &job).unwrap();
            alone += usize::from(others.load(Ordering::Relaxed) == 0);
        }
        alone
    }

    #[test]
    fn sleeping_helpers_are_woken_only_when_worth_it() {
        let mut team = Team::new(2, DEFAULT_SPIN);
        // Short steps far apart (a policy computing between them): the helper sleeps, and
        // waking it would cost more than the step; the caller runs them alone.
        let alone = sparse_steps(&mut team, 4, 2, Duration::from_millis(3));
        assert!(
            alone >= 20,
            "the caller ran {alone} of 30 short, sparse steps alone"
        );
        // Long steps far apart: worth waking the helper for.
        let alone = sparse_steps(&mut team, 8, 2_000, Duration::from_millis(3));
        assert!(alone < 30, "no helper joined a step of 16 ms of work");
    }

    #[test]
    fn errors_and_panics_come_back_and_every_item_still_runs() {
        for threads in [1, 3] {
            let mut team = Team::new(threads, DEFAULT_SPIN);
            let ran = AtomicU32::new(0);
            let job = |i: usize| -> Result<(), String> {
                ran.fetch_add(1, Ordering::Relaxed);
                match i {
                    5 => Err("item five failed".into()),
                    9 => panic!("item nine panicked"),
                    _ => Ok(()),
                }
            };
            let err = team.run(12, &job).unwrap_err();
            assert_eq!(ran.load(Ordering::Relaxed), 12, "{threads} threads");
            assert!(
                err == "item five failed" || err.contains("item nine panicked"),
                "{err}"
            );
            // The error is the step's: the next step starts clean.
            team.run(12, &|_| Ok(())).unwrap();
        }
    }
}
