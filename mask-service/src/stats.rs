//! Lock-free latency histograms and counters for the mask service and its cache.
//!
//! A [`Histogram`] records durations in log-linear buckets (8 per power of two, so any
//! quantile is within 12.5 % of the true value) with relaxed atomics: recording costs a few
//! nanoseconds and never blocks, so the service can time every request.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use serde::Serialize;

const SUB: usize = 8;
const SUB_BITS: u32 = 3;
const BUCKETS: usize = 64 * SUB;

/// A histogram of durations, in nanoseconds.
pub struct Histogram {
    buckets: Box<[AtomicU64]>,
    count: AtomicU64,
    sum_ns: AtomicU64,
    max_ns: AtomicU64,
    min_ns: AtomicU64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram::new()
    }
}

impl std::fmt::Debug for Histogram {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Histogram({:?})", self.summary())
    }
}

fn bucket_of(ns: u64) -> usize {
    if ns < SUB as u64 {
        return ns as usize;
    }
    let exp = 63 - ns.leading_zeros(); // >= SUB_BITS
    let sub = ((ns >> (exp - SUB_BITS)) as usize) & (SUB - 1);
    ((exp - SUB_BITS + 1) as usize) * SUB + sub
}

/// The smallest value that falls into bucket `b` (its lower edge).
fn bucket_floor(b: usize) -> u64 {
    if b < SUB {
        return b as u64;
    }
    let exp = (b / SUB) as u32 + SUB_BITS - 1;
    if exp >= 64 {
        return u64::MAX;
    }
    let sub = (b % SUB) as u64;
    (1u64 << exp) | (sub << (exp - SUB_BITS))
}

/// Quantiles of a [`Histogram`], in microseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct LatencySummary {
    /// Values recorded.
    pub count: u64,
    /// Mean, µs.
    pub mean_us: f64,
    /// Median, µs (bucket midpoint).
    pub p50_us: f64,
    /// 90th percentile, µs.
    pub p90_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// Smallest value, µs.
    pub min_us: f64,
    /// Largest value, µs.
    pub max_us: f64,
}

impl Histogram {
    /// An empty histogram.
    pub fn new() -> Histogram {
        Histogram {
            buckets: (0..BUCKETS).map(|_| AtomicU64::new(0)).collect(),
            count: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
            min_ns: AtomicU64::new(u64::MAX),
        }
    }

    /// Record one duration.
    pub fn record(&self, d: Duration) {
        self.record_ns(d.as_nanos().min(u64::MAX as u128) as u64);
    }

    /// Record one value in nanoseconds.
    pub fn record_ns(&self, ns: u64) {
        self.buckets[bucket_of(ns).min(BUCKETS - 1)].fetch_add(1, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
        self.min_ns.fetch_min(ns, Ordering::Relaxed);
    }

    /// Values recorded.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    /// The `q` quantile (0..=1) in nanoseconds: the midpoint of the bucket holding it, or
    /// `None` when empty.
    pub fn quantile_ns(&self, q: f64) -> Option<f64> {
        let n = self.count();
        if n == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * n as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (b, c) in self.buckets.iter().enumerate() {
            seen += c.load(Ordering::Relaxed);
            if seen >= rank {
                let lo = bucket_floor(b) as f64;
                let hi = bucket_floor(b + 1) as f64;
                let mid = 0.5 * (lo + hi);
                let max = self.max_ns.load(Ordering::Relaxed) as f64;
                let min = self.min_ns.load(Ordering::Relaxed) as f64;
                return Some(mid.clamp(min, max));
            }
        }
        Some(self.max_ns.load(Ordering::Relaxed) as f64)
    }

    /// Count, mean and quantiles in µs.
    pub fn summary(&self) -> LatencySummary {
        let n = self.count();
        if n == 0 {
            return LatencySummary::default();
        }
        let q = |p| self.quantile_ns(p).unwrap_or(0.0) / 1e3;
        LatencySummary {
            count: n,
            mean_us: self.sum_ns.load(Ordering::Relaxed) as f64 / n as f64 / 1e3,
            p50_us: q(0.5),
            p90_us: q(0.9),
            p99_us: q(0.99),
            min_us: self.min_ns.load(Ordering::Relaxed) as f64 / 1e3,
            max_us: self.max_ns.load(Ordering::Relaxed) as f64 / 1e3,
        }
    }

    /// Non-empty buckets as (lower edge ns, upper edge ns, count), for export.
    pub fn buckets(&self) -> Vec<(u64, u64, u64)> {
        self.buckets
            .iter()
            .enumerate()
            .filter_map(|(b, c)| {
                let c = c.load(Ordering::Relaxed);
                (c > 0).then(|| (bucket_floor(b), bucket_floor(b + 1), c))
            })
            .collect()
    }
}

/// A histogram for export: the summary and the non-empty buckets.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct HistogramExport {
    /// Count, mean and quantiles, µs.
    #[serde(flatten)]
    pub summary: LatencySummary,
    /// Non-empty buckets: `[lower ns, upper ns, count]`.
    pub buckets_ns: Vec<[u64; 3]>,
}

impl Histogram {
    /// Summary and buckets.
    pub fn export(&self) -> HistogramExport {
        HistogramExport {
            summary: self.summary(),
            buckets_ns: self
                .buckets()
                .into_iter()
                .map(|(a, b, c)| [a, b, c])
                .collect(),
        }
    }
}

/// A relaxed atomic counter.
#[derive(Debug, Default)]
pub struct Counter(AtomicU64);

impl Counter {
    /// Add `n`.
    pub fn add(&self, n: u64) {
        self.0.fetch_add(n, Ordering::Relaxed);
    }

    /// The value.
    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_monotone_and_cover_their_values() {
        let mut last = 0;
        for ns in (0..5000u64).chain([1 << 20, 123_456_789, u64::MAX / 3]) {
            let b = bucket_of(ns);
            assert!(b >= last || ns < 5000, "monotone");
            last = b;
            assert!(
                bucket_floor(b) <= ns && ns < bucket_floor(b + 1),
                "{ns} in bucket {b}"
            );
        }
    }

    #[test]
    fn quantiles_are_within_an_eighth() {
        let h = Histogram::new();
        for us in 1..=1000u64 {
            h.record(Duration::from_micros(us));
        }
        let s = h.summary();
        assert_eq!(s.count, 1000);
        assert!((s.mean_us - 500.5).abs() < 1e-6, "{}", s.mean_us);
        for (got, want) in [(s.p50_us, 500.0), (s.p90_us, 900.0), (s.p99_us, 990.0)] {
            assert!((got - want).abs() <= want / 8.0, "{got} vs {want}");
        }
        assert_eq!(s.min_us, 1.0);
        assert_eq!(s.max_us, 1000.0);
        assert_eq!(h.buckets().iter().map(|b| b.2).sum::<u64>(), 1000);
        assert!(Histogram::new().quantile_ns(0.5).is_none());
    }
}
