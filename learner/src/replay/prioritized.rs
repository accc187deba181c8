//! Proportional prioritised replay (Schaul et al., 2016) over the sequence numbers of a
//! [`ReplayFile`]: a sum-tree of `priority^alpha`, one leaf per ring position
//! (`seq % capacity`), and importance weights `(N * P(i))^-beta`, normalised by the
//! largest weight in the batch.
//!
//! The sampler lives in memory next to the file (priorities are not persisted: after a
//! restart every kept transition starts at the maximum priority, as new ones do).

use std::ops::Range;

use hvacrl_schema::Rng;

use super::ReplayFile;

/// Smallest priority stored, so that no held transition becomes unreachable.
const MIN_PRIORITY: f64 = 1e-6;

/// One prioritised draw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PrioritizedSample {
    /// Sequence number of the transition ([`ReplayFile::get_seq`]).
    pub seq: u64,
    /// Importance-sampling weight, in `(0, 1]`.
    pub weight: f32,
}

/// A sum-tree over `size` leaves (a power of two); node `i` has children `2i`, `2i + 1`.
#[derive(Clone, Debug)]
struct SumTree {
    size: usize,
    nodes: Vec<f64>,
}

impl SumTree {
    fn new(leaves: usize) -> Self {
        let size = leaves.next_power_of_two();
        SumTree {
            size,
            nodes: vec![0.0; 2 * size],
        }
    }

    fn total(&self) -> f64 {
        self.nodes[1]
    }

    fn leaf(&self, i: usize) -> f64 {
        self.nodes[self.size + i]
    }

    fn set(&mut self, i: usize, v: f64) {
        let mut n = self.size + i;
        self.nodes[n] = v;
        while n > 1 {
            n /= 2;
            // Recomputed, not updated by a delta, so rounding never drifts.
            self.nodes[n] = self.nodes[2 * n] + self.nodes[2 * n + 1];
        }
    }

    /// The leaf where the prefix sum crosses `u` (`0 <= u < total`), never a zero leaf.
    fn find(&self, mut u: f64) -> usize {
        let mut n = 1;
        while n < self.size {
            let left = self.nodes[2 * n];
            if (u < left || self.nodes[2 * n + 1] <= 0.0) && left > 0.0 {
                n *= 2;
            } else {
                u -= left;
                n = 2 * n + 1;
            }
        }
        n - self.size
    }
}

/// Prioritised sampling over the transitions of a [`ReplayFile`].
#[derive(Clone, Debug)]
pub struct PrioritizedSampler {
    capacity: u64,
    alpha: f64,
    beta: f64,
    max_priority: f64,
    tree: SumTree,
    /// The sequence numbers the leaves describe (the file's range at the last `sync`).
    held: Range<u64>,
}

impl PrioritizedSampler {
    /// A sampler for `replay`, every held transition at priority 1.
    ///
    /// `alpha` (>= 0) sets how strongly priorities skew sampling (0: uniform); `beta`
    /// (in `[0, 1]`) how fully the weights correct for it (1: fully).
    pub fn new(replay: &ReplayFile, alpha: f64, beta: f64) -> Self {
        assert!(alpha >= 0.0, "alpha must be >= 0, got {alpha}");
        let capacity = replay.capacity();
        let mut s = PrioritizedSampler {
            capacity,
            alpha,
            beta,
            max_priority: 1.0,
            tree: SumTree::new(capacity as usize),
            held: 0..0,
        };
        s.sync(replay);
        s
    }

    /// Set `beta` (annealed towards 1 during training).
    pub fn set_beta(&mut self, beta: f64) {
        self.beta = beta;
    }

    /// Follow the file after pushes (or a reopen): transitions no longer held get
    /// priority 0, new ones the largest priority seen so far.
    pub fn sync(&mut self, replay: &ReplayFile) {
        assert_eq!(
            replay.capacity(),
            self.capacity,
            "sampler built for another file"
        );
        let new = replay.seq_range();
        let old = self.held.clone();
        let cap = self.capacity;
        let leaf = move |seq: u64| (seq % cap) as usize;
        // Dropped: old \ new (at most `capacity` numbers, since `old` holds no more).
        for seq in old.start..old.end.min(new.start) {
            self.tree.set(leaf(seq), 0.0);
        }
        for seq in old.start.max(new.end)..old.end {
            self.tree.set(leaf(seq), 0.0);
        }
        // Added: new \ old.
        let top = self.max_priority.powf(self.alpha);
        for seq in (new.start..new.end.min(old.start)).chain(new.start.max(old.end)..new.end) {
            self.tree.set(leaf(seq), top);
        }
        self.held = new;
    }

    /// Set the priority of transition `seq` (typically `|TD error| + epsilon`). Ignored
    /// when `seq` is no longer held (its ring position belongs to a newer transition).
    pub fn update(&mut self, seq: u64, priority: f64) {
        if !self.held.contains(&seq) {
            return;
        }
        let p = if priority.is_finite() {
            priority.max(MIN_PRIORITY)
        } else {
            self.max_priority
        };
        self.max_priority = self.max_priority.max(p);
        self.tree
            .set((seq % self.capacity) as usize, p.powf(self.alpha));
    }

    /// Probability that one draw picks `seq` (0 when not held).
    pub fn probability(&self, seq: u64) -> f64 {
        if !self.held.contains(&seq) || self.tree.total() <= 0.0 {
            return 0.0;
        }
        self.tree.leaf((seq % self.capacity) as usize) / self.tree.total()
    }

    /// Replace `out` with `batch` draws, stratified: draw `i` falls in the `i`-th of
    /// `batch` equal slices of the total priority. Empty when nothing is held.
    pub fn sample(&self, rng: &mut Rng, batch: usize, out: &mut Vec<PrioritizedSample>) {
        out.clear();
        let total = self.tree.total();
        let n = self.held.end - self.held.start;
        if n == 0 || total <= 0.0 || batch == 0 {
            return;
        }
        let seg = total / batch as f64;
        let mut max_w = 0.0f64;
        for i in 0..batch {
            let u = ((i as f64 + rng.uniform()) * seg).min(total * (1.0 - 1e-12));
            let leaf = self.tree.find(u) as u64;
            // The held number on this ring position (unique: at most `capacity` held).
            let start = self.held.start;
            let seq = start + (leaf + self.capacity - start % self.capacity) % self.capacity;
            let p = self.tree.leaf(leaf as usize) / total;
            let w = (n as f64 * p).powf(-self.beta);
            max_w = max_w.max(w);
            out.push(PrioritizedSample {
                seq,
                weight: w as f32,
            });
        }
        for s in out.iter_mut() {
            s.weight = (s.weight as f64 / max_w) as f32;
        }
    }
}
