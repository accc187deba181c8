//! kNN feasible-action sets (the paper's SFT labels): for a state, the k nearest recorded
//! states by weighted Euclidean distance over standardised features; per FCU, the levels
//! the operators applied in at least one of those neighbours and in at least a share τ of
//! them (τ = 0: every level seen at least once, the authors' labelling code), plus the
//! state's previous level when `[labels] stay_put` asks for it.
//!
//! Features (24): zone temperatures (7), occupancy (7), outdoor temperature (1), previous
//! levels (7), time of day (sine, cosine). Each is standardised by the dataset's mean and
//! standard deviation, then weighted by its group's weight from `[labels]`. A feature that
//! is missing (NaN) in either state is left out and the remaining squared distance is
//! scaled by (total weight / weight present), so states with a missing sensor stay
//! comparable. The search is exact (every sample is scored; the k smallest are selected),
//! and a labelled sample never counts itself as its own neighbour.
//!
//! Per FCU, the frequencies are taken over the neighbours whose action for that FCU is
//! known; when none is (room 3 has no fan record at all), the set is every level — the
//! record says nothing to restrict it.

use hvacrl_config::LabelsConfig;
use hvacrl_schema::layout::{self, StepFeatures};
use hvacrl_schema::{Mask, N_LEVELS, N_ZONES};
use rayon::prelude::*;
use serde::Serialize;

use crate::dataset::Dataset;

/// Number of distance features.
pub const N_FEATURES: usize = 24;

/// The 24 distance features of a step, in order, and each one's group weight.
fn raw_features(f: &[f32]) -> [f32; N_FEATURES] {
    let mut out = [0f32; N_FEATURES];
    let mut k = 0;
    for range in [
        layout::ZONE_TEMP.range(),
        layout::OCCUPANCY.range(),
        layout::OUTDOOR_TEMP.range(),
        layout::PREV_LEVELS.range(),
        layout::TIME.range(),
    ] {
        for i in range {
            out[k] = f[i];
            k += 1;
        }
    }
    out
}

fn feature_weights(cfg: &LabelsConfig) -> [f32; N_FEATURES] {
    let mut w = [0f32; N_FEATURES];
    for (i, wi) in w.iter_mut().enumerate() {
        *wi = match i {
            0..=6 => cfg.weight_zone_temp,
            7..=13 => cfg.weight_occupancy,
            14 => cfg.weight_outdoor_temp,
            15..=21 => cfg.weight_prev_levels,
            _ => cfg.weight_time,
        } as f32;
    }
    w
}

/// The labelled reference set and the search.
#[derive(Clone, Debug)]
pub struct KnnIndex {
    /// Standardised features, feature-major (24 columns of one value per sample), missing
    /// values stored as 0: the distance loop then runs down contiguous columns, every
    /// sample independent, which the compiler vectorises.
    cols: Vec<f32>,
    /// Per feature and sample: the feature's weight where present, 0 where missing.
    col_weights: Vec<f32>,
    n: usize,
    /// The samples again, grouped by which weighted features they have, in blocks for
    /// the search ([`KnnIndex::label`]).
    groups: Vec<Group>,
    /// Every group's lanes' samples, in order ([`PAD`] for padding).
    lanes: Vec<u32>,
    /// The padding lanes, and each sample's lane.
    pad_lanes: Vec<u32>,
    lane_of: Vec<u32>,
    /// Per sample and FCU, the levels it labels (bit l = level l): the operators' one
    /// logged level, or a planner's feasible set; 0 where unknown.
    sets: Vec<[u8; N_ZONES]>,
    mean: [f32; N_FEATURES],
    inv_std: [f32; N_FEATURES],
    weight: [f32; N_FEATURES],
    weight_total: f32,
    k: usize,
    tau: f64,
    stay_put: bool,
    dilate_up: u32,
    dilate_down: u32,
}

/// Feasible sets of one state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KnnLabel {
    /// The mask (per-FCU level sets).
    pub mask: Mask,
    /// Level shares among the neighbours with a known action, per FCU.
    pub shares: [[f32; N_LEVELS]; N_ZONES],
}

impl KnnIndex {
    /// Index every sample of `data`, each labelling its logged levels.
    pub fn build(data: &Dataset, cfg: &LabelsConfig) -> KnnIndex {
        let steps: Vec<StepFeatures> = data.samples.iter().map(|s| s.step_features()).collect();
        let sets = data
            .samples
            .iter()
            .map(|s| s.action.map(|a| a.map_or(0, |l| 1 << l.min(3))))
            .collect();
        KnnIndex::over_sets(&steps, sets, cfg)
    }

    /// Index states (one step each, wire layout) that label level sets: per FCU, bit l
    /// of `sets[i][z]` says state i allows level l (0: unknown). The neighbours' shares
    /// are then shares of the neighbours whose set holds the level.
    pub fn over_sets(
        steps: &[StepFeatures],
        sets: Vec<[u8; N_ZONES]>,
        cfg: &LabelsConfig,
    ) -> KnnIndex {
        KnnIndex::over_sets_weighted(steps, sets, feature_weights(cfg), cfg)
    }

    /// [`KnnIndex::over_sets`] with a weight per distance feature (in the order of
    /// [`N_FEATURES`]: the 7 zone temperatures, the 7 occupancies, the outdoor
    /// temperature, the 7 previous levels, the time's sine and cosine) instead of
    /// `cfg`'s group weights; k, tau, stay-put and the widening are `cfg`'s.
    pub fn over_sets_weighted(
        steps: &[StepFeatures],
        sets: Vec<[u8; N_ZONES]>,
        weight: [f32; N_FEATURES],
        cfg: &LabelsConfig,
    ) -> KnnIndex {
        debug_assert_eq!(steps.len(), sets.len());
        let raw: Vec<[f32; N_FEATURES]> = steps.iter().map(|s| raw_features(s)).collect();
        let mut mean = [0f32; N_FEATURES];
        let mut inv_std = [1f32; N_FEATURES];
        for j in 0..N_FEATURES {
            let vals: Vec<f64> = raw
                .iter()
                .map(|r| r[j] as f64)
                .filter(|v| v.is_finite())
                .collect();
            if vals.is_empty() {
                continue;
            }
            let m = vals.iter().sum::<f64>() / vals.len() as f64;
            let var = vals.iter().map(|v| (v - m).powi(2)).sum::<f64>() / vals.len() as f64;
            mean[j] = m as f32;
            // A constant feature carries no information; any scale works for it.
            inv_std[j] = if var > 1e-12 {
                (1.0 / var.sqrt()) as f32
            } else {
                1.0
            };
        }
        let n = raw.len();
        let mut cols = vec![0f32; N_FEATURES * n];
        let mut col_weights = vec![0f32; N_FEATURES * n];
        for (i, r) in raw.iter().enumerate() {
            for j in 0..N_FEATURES {
                let z = (r[j] - mean[j]) * inv_std[j];
                if z.is_finite() {
                    cols[j * n + i] = z;
                    col_weights[j * n + i] = weight[j];
                }
            }
        }
        let groups = Group::all(&cols, &col_weights, n);
        let lanes: Vec<u32> = groups.iter().flat_map(|g| g.ids.iter().copied()).collect();
        let mut lane_of = vec![0u32; n];
        let mut pad_lanes = Vec::new();
        for (lane, &id) in lanes.iter().enumerate() {
            match lane_of.get_mut(id as usize) {
                Some(l) => *l = lane as u32,
                None => pad_lanes.push(lane as u32),
            }
        }
        KnnIndex {
            lanes,
            pad_lanes,
            lane_of,
            cols,
            col_weights,
            n,
            groups,
            sets,
            mean,
            inv_std,
            weight,
            weight_total: weight.iter().sum(),
            k: cfg.k as usize,
            tau: cfg.tau,
            stay_put: cfg.stay_put,
            dilate_up: cfg.dilate_up,
            dilate_down: cfg.dilate_down,
        }
    }

    /// The weight of each of the 24 distance features (from `[labels]`).
    pub fn weights(&self) -> &[f32; N_FEATURES] {
        &self.weight
    }

    /// Samples in the index.
    pub fn len(&self) -> usize {
        self.sets.len()
    }

    /// True when the index holds no sample.
    pub fn is_empty(&self) -> bool {
        self.sets.is_empty()
    }

    /// The query's standardised features (missing as 0) and presence (1 or 0).
    fn standardise(&self, f: &[f32]) -> ([f32; N_FEATURES], [f32; N_FEATURES]) {
        let raw = raw_features(f);
        let z: [f32; N_FEATURES] =
            std::array::from_fn(|j| (raw[j] - self.mean[j]) * self.inv_std[j]);
        (
            std::array::from_fn(|j| if z[j].is_finite() { z[j] } else { 0.0 }),
            std::array::from_fn(|j| if z[j].is_finite() { 1.0 } else { 0.0 }),
        )
    }

    /// Weighted squared distances from the query to every sample, over the features
    /// present in both, rescaled to the total weight (infinite when nothing overlaps).
    fn distances(
        &self,
        q: &[f32; N_FEATURES],
        q_present: &[f32; N_FEATURES],
        d: &mut Vec<f32>,
        wp: &mut Vec<f32>,
    ) {
        let n = self.n;
        d.clear();
        d.resize(n, 0.0);
        wp.clear();
        wp.resize(n, 0.0);
        for j in 0..N_FEATURES {
            // A feature of weight 0 adds 0 to both sums.
            if q_present[j] == 0.0 || self.weight[j] == 0.0 {
                continue;
            }
            let qj = q[j];
            let x = &self.cols[j * n..(j + 1) * n];
            let w = &self.col_weights[j * n..(j + 1) * n];
            for (((di, wi), &xi), &ww) in d.iter_mut().zip(wp.iter_mut()).zip(x).zip(w) {
                let diff = qj - xi;
                *di += ww * diff * diff;
                *wi += ww;
            }
        }
        let total = self.weight_total;
        for (di, &wi) in d.iter_mut().zip(wp.iter()) {
            *di = if wi > 0.0 {
                *di * (total / wi)
            } else {
                f32::INFINITY
            };
        }
    }

    /// The k nearest samples' keys, `(distance bits << 32) | sample`, by exhaustive scan:
    /// every sample's distance over the contiguous columns, then the k smallest keys
    /// (distances are non-negative, so their IEEE bits order like the values; ties go to the
    /// lower index). The reference [`KnnIndex::nearest`] must equal.
    fn nearest_exhaustive(&self, features: &StepFeatures, exclude: Option<usize>) -> Vec<u64> {
        let (q, q_present) = self.standardise(features);
        let k = self.k_for(exclude);
        let (mut dist, mut wp) = (Vec::new(), Vec::new());
        self.distances(&q, &q_present, &mut dist, &mut wp);
        let mut keys: Vec<u64> = dist
            .iter()
            .enumerate()
            .filter(|&(i, _)| Some(i) != exclude)
            .map(|(i, &d)| (u64::from(d.max(0.0).to_bits()) << 32) | i as u64)
            .collect();
        if k == 0 {
            return Vec::new();
        }
        keep_smallest(&mut keys, k);
        keys
    }

    /// Neighbours to find: k, or every other sample when there are fewer.
    fn k_for(&self, exclude: Option<usize>) -> usize {
        self.k
            .min(self.len() - usize::from(exclude.is_some_and(|e| e < self.len())))
    }

    /// The k nearest samples' keys, the same as [`KnnIndex::nearest_exhaustive`]'s bit for
    /// bit (each distance is summed in the same order), in two passes. First every
    /// distance, per group of samples with the same features and [`LANES`] samples at a
    /// time with their sums side by side and no presence weights to add (a group's are the
    /// same for all its samples). Then a threshold that at least k distances do not exceed:
    /// a low order statistic of every 8th distance, checked by counting (infinite in the
    /// rare case it fails); only the samples within it are ranked.
    fn nearest(&self, features: &StepFeatures, exclude: Option<usize>) -> Vec<u64> {
        let (q, q_present) = self.standardise(features);
        let k = self.k_for(exclude);
        if k == 0 {
            return Vec::new();
        }
        // Per lane of every group's blocks, in order: the distance, NaN where no sample
        // is (padding, the excluded one), which no threshold admits.
        let mut dist = vec![0f32; self.lanes.len()];
        let mut active: Vec<(usize, f32, f32)> = Vec::with_capacity(N_FEATURES);
        let mut at = 0;
        for g in &self.groups {
            // The features of this group the query has, in the exhaustive scan's order,
            // with their place in the group's blocks; their weights summed as it sums them.
            active.clear();
            let mut wp = 0f32;
            for (pos, &j) in g.features.iter().enumerate() {
                if q_present[j] != 0.0 {
                    active.push((pos, self.weight[j], q[j]));
                    wp += self.weight[j];
                }
            }
            let out = &mut dist[at..at + g.ids.len()];
            at += g.ids.len();
            if wp <= 0.0 {
                // Nothing in common: infinitely far, as the exhaustive scan has it.
                out.fill(f32::INFINITY);
                continue;
            }
            let scale = self.weight_total / wp;
            let m = g.features.len().max(1);
            block_distances(&g.blocks, m, &active, scale, out);
        }
        for &lane in &self.pad_lanes {
            dist[lane as usize] = f32::NAN;
        }
        if let Some(e) = exclude.and_then(|e| self.lane_of.get(e)) {
            dist[*e as usize] = f32::NAN;
        }
        // A threshold at least k distances are within: the (2k/8)-th smallest of every
        // 8th distance is expected to admit about 2k (kept in a small sorted array: a
        // distance that is not among the smallest so far costs one comparison).
        let r = 2 * k / 8;
        let mut smallest: Vec<f32> = Vec::with_capacity(r + 2);
        for &d in dist.iter().step_by(8) {
            if d.is_nan() || (smallest.len() > r && d >= smallest[r]) {
                continue;
            }
            let at = smallest.partition_point(|&x| x <= d);
            smallest.insert(at, d);
            smallest.truncate(r + 1);
        }
        let mut threshold = f32::INFINITY;
        if let Some(&t) = smallest.get(r) {
            if dist.iter().filter(|&&d| d <= t).count() >= k {
                threshold = t;
            }
        }
        let mut keys: Vec<u64> = Vec::with_capacity(4 * k);
        for (&d, &id) in dist.iter().zip(&self.lanes) {
            if d <= threshold {
                keys.push((u64::from(d.to_bits()) << 32) | u64::from(id));
            }
        }
        keep_smallest(&mut keys, k);
        keys
    }

    /// Label the state `features` (one step, wire layout), leaving out sample `exclude`.
    pub fn label(&self, features: &StepFeatures, exclude: Option<usize>) -> KnnLabel {
        self.label_of(features, &self.nearest(features, exclude))
    }

    /// [`KnnIndex::label`] by the exhaustive scan (the reference the search is tested
    /// and benchmarked against).
    pub fn label_exhaustive(&self, features: &StepFeatures, exclude: Option<usize>) -> KnnLabel {
        self.label_of(features, &self.nearest_exhaustive(features, exclude))
    }

    /// The label of `features` from its neighbours' keys.
    fn label_of(&self, features: &StepFeatures, keys: &[u64]) -> KnnLabel {
        let mut counts = [[0u32; N_LEVELS]; N_ZONES];
        // Per FCU, the neighbours whose set for it is known.
        let mut known = [0u32; N_ZONES];
        for &key in keys {
            let i = (key & 0xFFFF_FFFF) as usize;
            for z in 0..N_ZONES {
                let set = self.sets[i][z];
                if set != 0 {
                    known[z] += 1;
                    for (l, c) in counts[z].iter_mut().enumerate() {
                        *c += u32::from(set >> l & 1);
                    }
                }
            }
        }
        let mut sets = [0u8; N_ZONES];
        let mut shares = [[0f32; N_LEVELS]; N_ZONES];
        for z in 0..N_ZONES {
            let n = known[z];
            if n == 0 {
                sets[z] = 0xF;
                continue;
            }
            let mut best = 0;
            for l in 0..N_LEVELS {
                let f = counts[z][l] as f64 / n as f64;
                shares[z][l] = f as f32;
                if counts[z][l] > 0 && f >= self.tau {
                    sets[z] |= 1 << l;
                }
                if counts[z][l] > counts[z][best] {
                    best = l;
                }
            }
            if sets[z] == 0 {
                // tau above every share: keep the most frequent level.
                sets[z] = 1 << best;
            }
            if self.stay_put {
                let prev = features[layout::PREV_LEVELS.offset + z];
                if prev.is_finite() && (0.0..N_LEVELS as f32).contains(&prev) {
                    sets[z] |= 1 << (prev.round() as usize);
                }
            }
            sets[z] = dilate(sets[z], self.dilate_up, self.dilate_down);
        }
        // Every zone set is non-empty by construction.
        let mask = Mask::from_zone_sets(sets).unwrap_or(Mask::FULL);
        KnnLabel { mask, shares }
    }

    /// Label every sample of `data` (the index's own dataset), in parallel.
    pub fn label_all(&self, data: &Dataset) -> Vec<KnnLabel> {
        (0..data.samples.len())
            .into_par_iter()
            .map(|i| self.label(&data.samples[i].step_features(), Some(i)))
            .collect()
    }
}

/// Keep the `k` smallest of `keys` (k ≥ 1), in no order.
fn keep_smallest(keys: &mut Vec<u64>, k: usize) {
    if keys.len() > k {
        keys.select_nth_unstable(k - 1);
        keys.truncate(k);
    }
}

/// The scaled distances of a group's blocks (`m` features each) to the query's `active`
/// features `(place in the block, weight, value)`, into `out`, one per lane. With AVX where
/// the CPU has it (8 lanes per instruction instead of 4; the same operations in the same
/// order, so the same bits: no fused multiply-add).
fn block_distances(
    blocks: &[f32],
    m: usize,
    active: &[(usize, f32, f32)],
    scale: f32,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX (checked just above).
        unsafe { block_distances_avx(blocks, m, active, scale, out) };
        return;
    }
    block_distances_portable(blocks, m, active, scale, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn block_distances_avx(
    blocks: &[f32],
    m: usize,
    active: &[(usize, f32, f32)],
    scale: f32,
    out: &mut [f32],
) {
    block_distances_portable(blocks, m, active, scale, out);
}

#[inline(always)]
fn block_distances_portable(
    blocks: &[f32],
    m: usize,
    active: &[(usize, f32, f32)],
    scale: f32,
    out: &mut [f32],
) {
    for (block, out) in blocks
        .chunks_exact(m * LANES)
        .zip(out.chunks_exact_mut(LANES))
    {
        let mut d = [0f32; LANES];
        for &(pos, w, qj) in active {
            let x = &block[pos * LANES..(pos + 1) * LANES];
            for (dl, &xl) in d.iter_mut().zip(x) {
                let diff = qj - xl;
                *dl += w * diff * diff;
            }
        }
        for (o, &dl) in out.iter_mut().zip(&d) {
            *o = (dl * scale).max(0.0);
        }
    }
}

/// Samples a search block holds: their distances are summed side by side.
const LANES: usize = 16;

/// The id of a block's unused lanes.
const PAD: u32 = u32::MAX;

/// The samples that have the same weighted features (most have all; a sensor gap leaves
/// some out), in blocks of [`LANES`] samples: per block, each feature's values of its
/// samples side by side.
#[derive(Clone, Debug)]
struct Group {
    /// The features (ascending) the group's samples have, each of non-zero weight.
    features: Vec<usize>,
    /// Standardised values: block, then feature, then lane.
    blocks: Vec<f32>,
    /// Each lane's sample ([`PAD`] past the last).
    ids: Vec<u32>,
}

impl Group {
    /// Group the index's samples, the largest group first.
    fn all(cols: &[f32], col_weights: &[f32], n: usize) -> Vec<Group> {
        let mut by_pattern: std::collections::BTreeMap<u32, Vec<u32>> = Default::default();
        for i in 0..n {
            let pattern = (0..N_FEATURES)
                .filter(|&j| col_weights[j * n + i] != 0.0)
                .fold(0u32, |bits, j| bits | 1 << j);
            by_pattern.entry(pattern).or_default().push(i as u32);
        }
        let mut groups: Vec<Group> = by_pattern
            .into_iter()
            .map(|(pattern, ids)| {
                let features: Vec<usize> =
                    (0..N_FEATURES).filter(|&j| pattern >> j & 1 == 1).collect();
                let m = features.len().max(1);
                let n_blocks = ids.len().div_ceil(LANES);
                let mut blocks = vec![0f32; n_blocks * m * LANES];
                let mut lanes = vec![PAD; n_blocks * LANES];
                for (k, &i) in ids.iter().enumerate() {
                    let (b, l) = (k / LANES, k % LANES);
                    lanes[k] = i;
                    for (p, &j) in features.iter().enumerate() {
                        blocks[(b * m + p) * LANES + l] = cols[j * n + i as usize];
                    }
                }
                Group {
                    features,
                    blocks,
                    ids: lanes,
                }
            })
            .collect();
        groups.sort_by_key(|g| std::cmp::Reverse(g.ids.len()));
        groups
    }
}

/// A zone's level set (bit l = level l) with every level up to `up` steps above and
/// `down` steps below a level in it added.
fn dilate(set: u8, up: u32, down: u32) -> u8 {
    let (mut high, mut low) = (set, set);
    for _ in 0..up {
        high |= high << 1;
    }
    for _ in 0..down {
        low |= low >> 1;
    }
    (high | low) & 0xF
}

/// The label statistics the paper's Table reports, re-measured.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LabelStats {
    pub samples: usize,
    /// Mean number of allowed levels per FCU.
    pub mean_set_size: [f64; N_ZONES],
    /// Remaining joint-action share |Ã|/16,384.
    pub mean_remaining_share: f64,
    pub max_remaining_share: f64,
    pub min_remaining_share: f64,
    /// Share of steps whose logged action lies inside its own set (zones whose action is
    /// unknown do not count against it).
    pub logged_action_in_set: f64,
    /// The same per FCU, over steps where that FCU's action is known.
    pub logged_level_in_set: [f64; N_ZONES],
}

/// Statistics of `labels` against the logged actions of `data`.
pub fn label_stats(data: &Dataset, labels: &[KnnLabel]) -> LabelStats {
    let n = labels.len();
    let mut s = LabelStats {
        samples: n,
        min_remaining_share: if n > 0 { f64::INFINITY } else { 0.0 },
        ..Default::default()
    };
    let mut inside = 0usize;
    let mut level_in = [0usize; N_ZONES];
    let mut level_known = [0usize; N_ZONES];
    for (sample, label) in data.samples.iter().zip(labels) {
        let share = label.mask.remaining_share();
        s.mean_remaining_share += share;
        s.max_remaining_share = s.max_remaining_share.max(share);
        s.min_remaining_share = s.min_remaining_share.min(share);
        let mut all_in = true;
        for z in 0..N_ZONES {
            s.mean_set_size[z] += label.mask.zone_count(z) as f64;
            if let Some(l) = sample.action[z] {
                level_known[z] += 1;
                if label.mask.allows(z, l) {
                    level_in[z] += 1;
                } else {
                    all_in = false;
                }
            }
        }
        inside += all_in as usize;
    }
    if n > 0 {
        s.mean_remaining_share /= n as f64;
        for z in 0..N_ZONES {
            s.mean_set_size[z] /= n as f64;
        }
        s.logged_action_in_set = inside as f64 / n as f64;
    }
    for z in 0..N_ZONES {
        s.logged_level_in_set[z] = if level_known[z] > 0 {
            level_in[z] as f64 / level_known[z] as f64
        } else {
            f64::NAN
        };
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_config::Config;
    use hvacrl_sim::record::{DataSource, Record};

    fn setup() -> (Config, Dataset, KnnIndex) {
        let cfg = Config::defaults();
        let record = Record::load(&DataSource::Embedded).unwrap();
        let data = Dataset::build(&record, &cfg);
        let index = KnnIndex::build(&data, &cfg.labels);
        (cfg, data, index)
    }

    /// Independent brute force: full sort of every distance.
    fn naive_counts(index: &KnnIndex, data: &Dataset, q: usize) -> [[u32; N_LEVELS]; N_ZONES] {
        // Straight from the definition: standardise, leave out NaNs, rescale.
        let z = |i: usize| -> [f32; N_FEATURES] {
            let raw = raw_features(&data.samples[i].features);
            std::array::from_fn(|j| (raw[j] - index.mean[j]) * index.inv_std[j])
        };
        let qa = z(q);
        let mut all: Vec<(f32, usize)> = (0..index.len())
            .filter(|&i| i != q)
            .map(|i| {
                let r = z(i);
                let (mut d, mut wp) = (0f32, 0f32);
                for j in 0..N_FEATURES {
                    let diff = qa[j] - r[j];
                    if diff.is_finite() {
                        d += index.weight[j] * diff * diff;
                        wp += index.weight[j];
                    }
                }
                let d = if wp > 0.0 {
                    d * (index.weight_total / wp)
                } else {
                    f32::INFINITY
                };
                (d, i)
            })
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut counts = [[0u32; N_LEVELS]; N_ZONES];
        for &(_, i) in &all[..index.k] {
            for z in 0..N_ZONES {
                if let Some(l) = data.samples[i].action[z] {
                    counts[z][l as usize] += 1;
                }
            }
        }
        counts
    }

    #[test]
    fn search_is_exact_and_excludes_the_query() {
        let (_, data, index) = setup();
        for q in [0, 17, 333, 901, 1799] {
            let label = index.label(&data.samples[q].step_features(), Some(q));
            let counts = naive_counts(&index, &data, q);
            let _ = &data;
            for z in 0..N_ZONES {
                let n: u32 = counts[z].iter().sum();
                for l in 0..N_LEVELS {
                    let share = if n > 0 {
                        counts[z][l] as f32 / n as f32
                    } else {
                        0.0
                    };
                    assert!(
                        (label.shares[z][l] - share).abs() < 1e-6,
                        "sample {q} zone {z} level {l}"
                    );
                    if n > 0 {
                        assert_eq!(
                            label.mask.allows(z, l as u8),
                            counts[z][l] > 0 && share as f64 >= index.tau,
                            "sample {q} zone {z} level {l}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_search_finds_the_exhaustive_scans_neighbours_bit_for_bit() {
        let (cfg, data, index) = setup();
        let mut wide = cfg.labels.clone();
        // Every feature group weighted, k past the default: other groups and bounds.
        wide.weight_prev_levels = 0.5;
        wide.weight_time = 2.0;
        wide.k = 120;
        let indexes = [index, KnnIndex::build(&data, &wide)];
        assert!(
            indexes[0].groups.len() > 1,
            "the record has sensor gaps: several groups"
        );
        let mut rng = hvacrl_schema::Rng::seed_from_u64(7);
        let mut checked = 0;
        for index in &indexes {
            for (q, s) in data.samples.iter().enumerate() {
                let f = s.step_features();
                let sorted = |mut v: Vec<u64>| {
                    v.sort_unstable();
                    v
                };
                // Record states (leaving themselves out), then the same state moved off
                // the record, and with a feature missing.
                assert_eq!(
                    sorted(index.nearest(&f, Some(q))),
                    sorted(index.nearest_exhaustive(&f, Some(q))),
                    "sample {q}"
                );
                let mut moved = f;
                for v in moved.iter_mut() {
                    *v += 0.3 * rng.normal() as f32;
                }
                assert_eq!(
                    sorted(index.nearest(&moved, None)),
                    sorted(index.nearest_exhaustive(&moved, None)),
                    "sample {q} moved"
                );
                if q % 5 == 0 {
                    moved[layout::ZONE_TEMP.offset + q % N_ZONES] = f32::NAN;
                    assert_eq!(
                        sorted(index.nearest(&moved, None)),
                        sorted(index.nearest_exhaustive(&moved, None)),
                        "sample {q} moved, a zone temperature missing"
                    );
                    assert_eq!(
                        index.label(&moved, None),
                        index.label_exhaustive(&moved, None)
                    );
                }
                checked += 1;
            }
        }
        assert!(checked > 1000, "{checked} states");
    }

    #[test]
    fn a_zone_without_any_record_keeps_every_level() {
        let (_, data, index) = setup();
        let labels = index.label_all(&data);
        // Room 3 has no fan feedback at all.
        assert!(labels.iter().all(|l| l.mask.zone_set(2) == 0xF));
        assert!(data.samples.iter().all(|s| s.action[2].is_none()));
    }

    #[test]
    fn tau_controls_the_set_size() {
        let (cfg, data, _) = setup();
        let mut loose = cfg.labels.clone();
        loose.tau = 0.0;
        let mut strict = cfg.labels.clone();
        strict.tau = 0.9;
        let a = label_stats(&data, &KnnIndex::build(&data, &loose).label_all(&data));
        let b = label_stats(&data, &KnnIndex::build(&data, &cfg.labels).label_all(&data));
        let c = label_stats(&data, &KnnIndex::build(&data, &strict).label_all(&data));
        assert!(a.mean_remaining_share >= b.mean_remaining_share);
        assert!(b.mean_remaining_share >= c.mean_remaining_share);
        assert!(
            b.min_remaining_share <= b.mean_remaining_share
                && b.mean_remaining_share <= b.max_remaining_share
        );
        assert!((0.0..=1.0).contains(&b.logged_action_in_set));
    }

    #[test]
    fn tau_zero_keeps_the_levels_seen_and_stay_put_adds_the_previous_one() {
        let (cfg, data, _) = setup();
        let mut seen = cfg.labels.clone();
        seen.tau = 0.0;
        seen.stay_put = false;
        let index = KnnIndex::build(&data, &seen);
        let mut stay = seen.clone();
        stay.stay_put = true;
        let stay_index = KnnIndex::build(&data, &stay);
        let mut differ = 0;
        for q in (0..data.samples.len()).step_by(37) {
            let f = data.samples[q].step_features();
            let label = index.label(&f, Some(q));
            let counts = naive_counts(&index, &data, q);
            for z in 0..N_ZONES {
                if counts[z].iter().sum::<u32>() == 0 {
                    continue; // no neighbour knows this FCU: every level (tested above)
                }
                for l in 0..N_LEVELS {
                    assert_eq!(
                        label.mask.allows(z, l as u8),
                        counts[z][l] > 0,
                        "sample {q} zone {z} level {l}: tau = 0 keeps exactly the levels seen"
                    );
                }
            }
            let with_stay = stay_index.label(&f, Some(q));
            for z in 0..N_ZONES {
                let prev = f[layout::PREV_LEVELS.offset + z];
                if prev.is_finite() {
                    assert!(with_stay.mask.allows(z, prev as u8), "sample {q} zone {z}");
                }
                assert_eq!(
                    with_stay.mask.zone_set(z) & label.mask.zone_set(z),
                    label.mask.zone_set(z),
                    "stay-put only adds"
                );
            }
            differ += (with_stay.mask != label.mask) as usize;
        }
        assert!(
            differ > 0,
            "stay-put changed no mask: the test sees nothing"
        );
    }

    #[test]
    fn dilation_adds_the_levels_next_to_the_kept_ones() {
        assert_eq!(dilate(0b0001, 0, 0), 0b0001);
        assert_eq!(dilate(0b0001, 1, 0), 0b0011);
        assert_eq!(dilate(0b0001, 0, 1), 0b0001);
        assert_eq!(dilate(0b0100, 1, 1), 0b1110);
        assert_eq!(dilate(0b0100, 1, 0), 0b1100);
        assert_eq!(dilate(0b0100, 0, 1), 0b0110);
        assert_eq!(dilate(0b0101, 1, 0), 0b1111);
        assert_eq!(dilate(0b1000, 0, 2), 0b1110);
        assert_eq!(dilate(0b1000, 3, 0), 0b1000);
        assert_eq!(dilate(0b0001, 3, 0), 0b1111);
        // On the record: a label dilated up is its plain label plus one level more.
        let (cfg, data, index) = setup();
        let mut wide = cfg.labels.clone();
        wide.dilate_up = 1;
        let wide_index = KnnIndex::build(&data, &wide);
        let mut grew = 0;
        for q in (0..data.samples.len()).step_by(41) {
            let f = data.samples[q].step_features();
            let (plain, widened) = (index.label(&f, Some(q)), wide_index.label(&f, Some(q)));
            for z in 0..N_ZONES {
                let p = plain.mask.zone_set(z);
                let want = (p | (p << 1)) & 0xF;
                assert_eq!(widened.mask.zone_set(z), want, "sample {q} zone {z}");
                grew += (want != p) as usize;
            }
        }
        assert!(grew > 0, "dilation changed no set: the test sees nothing");
    }

    #[test]
    fn missing_features_do_not_poison_distances() {
        let (_, data, index) = setup();
        let mut f = data.samples[500].step_features();
        f[layout::ZONE_TEMP.offset + 3] = f32::NAN;
        let with_nan = index.label(&f, None);
        assert!(with_nan.shares.iter().flatten().all(|s| s.is_finite()));
        assert_eq!(with_nan.mask.zone_set(2), 0xF);
        // Absurd values from the wire neither panic nor turn distances into NaN.
        f[layout::OUTDOOR_TEMP.offset] = 1e30;
        f[layout::ZONE_TEMP.offset] = f32::INFINITY;
        let wild = index.label(&f, None);
        assert!(wild.shares.iter().flatten().all(|s| s.is_finite()));
    }
}

#[cfg(test)]
mod timing {
    use super::*;

    #[test]
    #[ignore = "timing, run by hand in release mode"]
    fn knn_timing_breakdown() {
        let cfg = hvacrl_config::Config::defaults();
        let record =
            hvacrl_sim::record::Record::load(&hvacrl_sim::record::DataSource::Embedded).unwrap();
        let data = Dataset::build(&record, &cfg);
        let index = KnnIndex::build(&data, &cfg.labels);
        let f = data.samples[100].step_features();
        let (q, qp) = index.standardise(&f);
        let t = std::time::Instant::now();
        let (mut d, mut w) = (Vec::new(), Vec::new());
        for _ in 0..1000 {
            index.distances(&q, &qp, &mut d, &mut w);
            std::hint::black_box(&d);
        }
        eprintln!("distances: {:.1} µs/query", t.elapsed().as_secs_f64() * 1e3);
        // The best of 20 passes over every 7th record state (the first warms the caches).
        let states: Vec<StepFeatures> = data
            .samples
            .iter()
            .step_by(7)
            .map(|s| s.step_features())
            .collect();
        let time = |f: &dyn Fn(&StepFeatures)| {
            (0..std::env::var("KNN_PASSES")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(20))
                .map(|_| {
                    let t = std::time::Instant::now();
                    states.iter().for_each(f);
                    t.elapsed().as_secs_f64() * 1e6 / states.len() as f64
                })
                .fold(f64::INFINITY, f64::min)
        };
        let search = time(&|f| {
            std::hint::black_box(index.label(f, None));
        });
        let exhaustive = time(&|f| {
            std::hint::black_box(index.label_exhaustive(f, None));
        });
        eprintln!(
            "label: search {search:.2} µs, exhaustive {exhaustive:.2} µs per query ({} states, {} samples)",
            states.len(),
            index.len()
        );
    }
}
