//! The masked categorical distribution (any number of actions): softmax over a support,
//! log-probabilities, sampling, the greedy action, and one sample's policy loss with its
//! gradient w.r.t. the logits.

use hvacrl_schema::math::exp_nonpos;
use hvacrl_schema::Mask;

/// The actions a distribution ranges over.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Support<'a> {
    /// Every action of the head.
    All,
    /// These action indices only, increasing (what [`Mask::iter`] gives).
    Only(&'a [u32]),
}

/// Iterator over a [`Support`]'s actions.
pub enum SupportIter<'a> {
    All(std::ops::Range<usize>),
    Only(std::slice::Iter<'a, u32>),
}

impl Iterator for SupportIter<'_> {
    type Item = usize;

    #[inline]
    fn next(&mut self) -> Option<usize> {
        match self {
            SupportIter::All(r) => r.next(),
            SupportIter::Only(it) => it.next().map(|&j| j as usize),
        }
    }
}

impl<'a> Support<'a> {
    /// The support of `mask` (`buf` holds the allowed indices of a partial mask).
    pub fn of_mask(mask: Mask, buf: &'a mut Vec<u32>) -> Support<'a> {
        if mask == Mask::FULL {
            Support::All
        } else {
            buf.clear();
            buf.extend(mask.iter().map(|a| a.index() as u32));
            Support::Only(buf)
        }
    }

    /// The actions, for a head of `n` outputs.
    pub fn iter(self, n: usize) -> SupportIter<'a> {
        match self {
            Support::All => SupportIter::All(0..n),
            Support::Only(ix) => SupportIter::Only(ix.iter()),
        }
    }

    /// Is action `a` in the support (of a head of `n` outputs)?
    pub fn contains(self, a: usize, n: usize) -> bool {
        match self {
            Support::All => a < n,
            Support::Only(ix) => u32::try_from(a).is_ok_and(|a| ix.binary_search(&a).is_ok()),
        }
    }
}

/// The normaliser and entropy of a masked softmax.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Softmax {
    /// `log Σ_{j ∈ support} exp(l_j)`: `log π(a) = l_a − log_z`.
    pub log_z: f64,
    /// `−Σ p_j log p_j` over the support.
    pub entropy: f64,
}

/// Softmax of `logits` over `support`: `probs` gets `p_j` on the support and exactly 0
/// elsewhere. (Degenerate logits — a NaN or an infinity — give the uniform distribution
/// over the support, as if every logit were 0, rather than NaNs.)
pub fn masked_softmax(logits: &[f32], support: Support<'_>, probs: &mut [f32]) -> Softmax {
    debug_assert_eq!(probs.len(), logits.len());
    match support {
        Support::All => softmax_dense(logits, probs),
        Support::Only(ix) => {
            probs.fill(0.0);
            softmax_sparse(logits, ix, probs)
        }
    }
}

/// Largest value, and whether the distribution is degenerate (a NaN or infinite logit).
fn max_of(values: impl Iterator<Item = f32>) -> (f32, bool) {
    let (mut max, mut nan) = (f32::NEG_INFINITY, false);
    for v in values {
        nan |= v.is_nan();
        max = max.max(v);
    }
    (max, nan || !max.is_finite())
}

/// [`max_of`] in eight lanes (vectorises).
fn dense_max(logits: &[f32]) -> (f32, bool) {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let mut nan = [false; 8];
    let mut chunks = logits.chunks_exact(8);
    for c in &mut chunks {
        for k in 0..8 {
            nan[k] |= c[k].is_nan();
            lanes[k] = if c[k] > lanes[k] { c[k] } else { lanes[k] };
        }
    }
    let (max, bad) = max_of(lanes.into_iter().chain(chunks.remainder().iter().copied()));
    (max, bad || nan.contains(&true))
}

/// The fallback for degenerate logits: uniform over `count` actions (as if all were 0).
fn uniform_over(idx: impl Iterator<Item = usize>, count: usize, probs: &mut [f32]) -> Softmax {
    let c = count.max(1) as f64;
    for j in idx {
        probs[j] = (1.0 / c) as f32;
    }
    Softmax {
        log_z: c.ln(),
        entropy: c.ln(),
    }
}

/// From `sum = Σ exp(l − max)` and `pl = Σ p (l − max)`:
/// `log_z = max + ln sum`, `H = Σ p (log_z − l) = ln sum − pl`.
fn finish(max: f32, sum: f64, pl: f64) -> Softmax {
    let ln_sum = sum.ln();
    Softmax {
        log_z: max as f64 + ln_sum,
        entropy: (ln_sum - pl).max(0.0),
    }
}

/// Softmax over every output. Sums run in eight f32 lanes over blocks of 64, blocks
/// added in f64, so the loops vectorise.
fn softmax_dense(logits: &[f32], probs: &mut [f32]) -> Softmax {
    const BLOCK: usize = 64;
    let n = logits.len();
    let (max, bad) = dense_max(logits);
    if bad {
        return uniform_over(0..n, n, probs);
    }
    let mut sum = 0f64;
    for (l, p) in logits.chunks(BLOCK).zip(probs.chunks_mut(BLOCK)) {
        let mut lanes = [0f32; 8];
        let (mut lc, mut pc) = (l.chunks_exact(8), p.chunks_exact_mut(8));
        for (l8, p8) in (&mut lc).zip(&mut pc) {
            for k in 0..8 {
                let e = exp_nonpos(l8[k] - max);
                p8[k] = e;
                lanes[k] += e;
            }
        }
        for (&lv, pv) in lc.remainder().iter().zip(pc.into_remainder()) {
            *pv = exp_nonpos(lv - max);
            lanes[0] += *pv;
        }
        sum += lanes.iter().map(|&v| v as f64).sum::<f64>();
    }
    if !(sum.is_finite() && sum > 0.0) {
        return uniform_over(0..n, n, probs);
    }
    let inv = (1.0 / sum) as f32;
    let mut pl = 0f64;
    for (l, p) in logits.chunks(BLOCK).zip(probs.chunks_mut(BLOCK)) {
        let mut lanes = [0f32; 8];
        let (mut lc, mut pc) = (l.chunks_exact(8), p.chunks_exact_mut(8));
        for (l8, p8) in (&mut lc).zip(&mut pc) {
            for k in 0..8 {
                p8[k] *= inv;
                lanes[k] += p8[k] * (l8[k] - max);
            }
        }
        for (&lv, pv) in lc.remainder().iter().zip(pc.into_remainder()) {
            *pv *= inv;
            lanes[0] += *pv * (lv - max);
        }
        pl += lanes.iter().map(|&v| v as f64).sum::<f64>();
    }
    finish(max, sum, pl)
}

/// Softmax over the listed outputs (entries of `probs` outside are left alone).
fn softmax_sparse(logits: &[f32], ix: &[u32], probs: &mut [f32]) -> Softmax {
    let idx = || ix.iter().map(|&j| j as usize);
    let (max, bad) = max_of(idx().map(|j| logits[j]));
    if bad {
        return uniform_over(idx(), ix.len(), probs);
    }
    let mut sum = 0f64;
    for j in idx() {
        let e = exp_nonpos(logits[j] - max);
        probs[j] = e;
        sum += e as f64;
    }
    if !(sum.is_finite() && sum > 0.0) {
        return uniform_over(idx(), ix.len(), probs);
    }
    let inv = (1.0 / sum) as f32;
    let mut pl = 0f64;
    for j in idx() {
        let p = probs[j] * inv;
        probs[j] = p;
        pl += p as f64 * (logits[j] - max) as f64;
    }
    finish(max, sum, pl)
}

/// `log π(a)` from a [`masked_softmax`]; −∞ outside the support.
pub fn log_prob(logits: &[f32], support: Support<'_>, sm: &Softmax, a: usize) -> f64 {
    if support.contains(a, logits.len()) {
        logits[a] as f64 - sm.log_z
    } else {
        f64::NEG_INFINITY
    }
}

/// Draw from `probs` (a [`masked_softmax`]) by inverse CDF with `u` uniform in `[0, 1)`;
/// only actions of positive probability are returned.
pub fn sample(probs: &[f32], support: Support<'_>, u: f64) -> usize {
    match support {
        Support::All => sample_dense(probs, u),
        Support::Only(ix) => sample_from(probs, ix.iter().map(|&j| j as usize), u),
    }
}

/// Inverse CDF over the actions `idx`.
fn sample_from(probs: &[f32], idx: impl Iterator<Item = usize> + Clone, u: f64) -> usize {
    let total: f64 = idx.clone().map(|j| probs[j] as f64).sum();
    let target = u * total;
    let mut acc = 0f64;
    let mut last = None;
    for j in idx.clone() {
        let p = probs[j] as f64;
        if p > 0.0 {
            acc += p;
            last = Some(j);
            if acc > target {
                return j;
            }
        }
    }
    // Rounding left `u · total` at or above the sum: the last action with mass.
    last.or_else(|| idx.clone().next()).unwrap_or(0)
}

/// [`sample_from`] over every action: block sums first (vectorised), then a scan of the
/// block the target falls in.
fn sample_dense(probs: &[f32], u: f64) -> usize {
    const BLOCK: usize = 64;
    let block_sum = |b: &[f32]| {
        let mut lanes = [0f32; 8];
        let mut c = b.chunks_exact(8);
        for c8 in &mut c {
            for k in 0..8 {
                lanes[k] += c8[k];
            }
        }
        lanes
            .iter()
            .chain(c.remainder())
            .map(|&v| v as f64)
            .sum::<f64>()
    };
    let total: f64 = probs.chunks(BLOCK).map(block_sum).sum();
    let target = u * total;
    let mut acc = 0f64;
    let mut last_block = None;
    for (i, b) in probs.chunks(BLOCK).enumerate() {
        let s = block_sum(b);
        if s > 0.0 {
            last_block = Some(i);
            if acc + s > target {
                let j = sample_from(b, 0..b.len(), ((target - acc) / s).clamp(0.0, 1.0));
                return i * BLOCK + j;
            }
        }
        acc += s;
    }
    match last_block {
        Some(i) => {
            let b = &probs[i * BLOCK..((i + 1) * BLOCK).min(probs.len())];
            i * BLOCK + sample_from(b, 0..b.len(), 1.0)
        }
        None => 0,
    }
}

/// The first action of largest logit inside the support.
pub fn argmax(logits: &[f32], support: Support<'_>) -> usize {
    let mut best = (f32::NEG_INFINITY, None);
    for j in support.iter(logits.len()) {
        if logits[j] > best.0 || best.1.is_none() {
            best = (logits[j], Some(j));
        }
    }
    best.1.unwrap_or(0)
}

/// One sample of the policy loss: the action taken, its log-probability under the
/// rollout's policy, and its advantage (already normalised if that is on).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PolicySample {
    pub action: usize,
    pub old_log_prob: f64,
    pub advantage: f64,
}

/// Coefficients of one sample's policy loss `weight · (L_pg − ent_coef · H)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PolicyCoefs {
    /// PPO's ε, or `None` for `L_pg = −A · log π(a)`.
    pub clip: Option<f64>,
    pub ent_coef: f64,
    /// Usually `1 / minibatch`.
    pub weight: f64,
}

/// What one sample's policy loss evaluated to.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SampleTerms {
    pub log_prob: f64,
    /// `π(a) / π_old(a)`.
    pub ratio: f64,
    /// `L_pg`: `−min(r A, clip(r, 1 − ε, 1 + ε) A)`, or `−A log π(a)`.
    pub policy_loss: f64,
    pub entropy: f64,
    /// `|r − 1| > ε` (SB3's clip fraction).
    pub clipped: bool,
}

/// One sample's policy loss `weight · (L_pg − ent_coef · H)` and its gradient w.r.t. the
/// logits, written to `d_logits` (0 outside the support): with `p` the masked softmax,
/// - `L_pg`: `g · (p_j − 1[j = a])` where `g = A · r` while the unclipped term is the
///   minimum (`A` without clipping) and 0 once the clip is active;
/// - entropy: `∂H/∂l_j = −p_j (log p_j + H)`.
///
/// `d_logits` (the logits' length) first receives the probabilities, so no scratch is
/// needed and samples can be processed in parallel.
pub fn policy_loss_grad(
    logits: &[f32],
    support: Support<'_>,
    s: &PolicySample,
    c: &PolicyCoefs,
    d_logits: &mut [f32],
) -> SampleTerms {
    let n = logits.len();
    debug_assert_eq!(d_logits.len(), n);
    let sm = masked_softmax(logits, support, d_logits);
    let lp = log_prob(logits, support, &sm, s.action);
    let ratio = (lp - s.old_log_prob).exp();
    let adv = s.advantage;
    let (policy_loss, g, clipped) = match c.clip {
        Some(eps) => {
            let s1 = ratio * adv;
            let s2 = ratio.clamp(1.0 - eps, 1.0 + eps) * adv;
            let g = if s1 <= s2 { adv * ratio } else { 0.0 };
            (-s1.min(s2), g, (ratio - 1.0).abs() > eps)
        }
        None => (-adv * lp, adv, false),
    };
    let c_pg = (c.weight * g) as f32;
    let c_ent = (c.weight * c.ent_coef) as f32;
    // d_j = p_j (c_pg + c_ent (log p_j + H)), in place (d holds p).
    let shift = (sm.entropy - sm.log_z) as f32;
    match support {
        Support::All if c_ent != 0.0 => {
            for (d, &l) in d_logits.iter_mut().zip(logits) {
                *d *= c_pg + c_ent * (l + shift);
            }
        }
        Support::All => d_logits.iter_mut().for_each(|d| *d *= c_pg),
        Support::Only(ix) => {
            for &j in ix {
                let j = j as usize;
                d_logits[j] *= c_pg + c_ent * (logits[j] + shift);
            }
        }
    }
    if support.contains(s.action, n) {
        d_logits[s.action] -= c_pg;
    }
    SampleTerms {
        log_prob: lp,
        ratio,
        policy_loss,
        entropy: sm.entropy,
        clipped,
    }
}
