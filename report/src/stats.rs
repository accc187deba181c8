//! The numbers behind the report's tables, computed from [`ReportInputs`] alone.
//!
//! Conventions, used throughout:
//! - a seed's value is the mean over its evaluated (held-out) days; an algorithm's value is
//!   the mean over its seeds, ± the sample standard deviation over seeds (n − 1; 0 for a
//!   single seed);
//! - a relative change of `x` against a baseline `b` is `(x − b) / |b| · 100 %`; against a
//!   zero baseline it is not measured.

use std::collections::{BTreeMap, BTreeSet};

use hvacrl_config::MpcController;
use serde::Serialize;

use hvacrl_learner::results::{CurvePoint, EvalEpisode, ReportInputs, ShareStats};

/// The producer's algorithm names, in the order every table lists them (the report's and
/// the one `hvacrl train` prints); other names follow in alphabetical order.
pub const KNOWN_ALGOS: [&str; 19] = [
    "masked-dqn",
    "dqn",
    "masked-ppo",
    "ppo",
    "masked-a2c",
    "a2c",
    "llm",
    "masked-random",
    "full-random",
    "record",
    "rule",
    "tuned-rule",
    "mpc-forecast",
    "masked-mpc-forecast",
    "mpc-forecast-observed",
    "mpc-oracle",
    "masked-mpc-oracle",
    "off",
    "high",
];

/// The normalised score's zero: the tuned rule.
pub const SCORE_FLOOR: &str = "tuned-rule";
/// The normalised score's one: planning with perfect knowledge.
pub const SCORE_CEILING: &str = "mpc-oracle";
/// A start on which the oracle beats the tuned rule by less than this share of the median
/// gap over the starts (or by less than 1 reward unit) has no meaningful scale: a small
/// denominator would let one start dominate the mean. It is left out of the score and
/// counted.
pub const MIN_SCORE_GAP_SHARE: f64 = 0.1;

/// The controllers that do not learn: the bars a learner is measured against.
pub const BASELINES: [&str; 8] = [
    "tuned-rule",
    "rule",
    "record",
    "off",
    "high",
    "full-random",
    "masked-random",
    "llm",
];

/// The vanilla (unmasked) RL algorithms that claim (b) compares the masked DQN against.
pub const VANILLA_RL: [&str; 3] = ["dqn", "ppo", "a2c"];

/// The distinct names among `names`, known ones first in [`KNOWN_ALGOS`] order.
pub fn algo_order<'a>(names: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    let set: BTreeSet<&str> = names.into_iter().collect();
    let mut out: Vec<String> = KNOWN_ALGOS
        .iter()
        .filter(|a| set.contains(**a))
        .map(|a| a.to_string())
        .collect();
    out.extend(
        set.iter()
            .filter(|a| !KNOWN_ALGOS.contains(*a))
            .map(|a| a.to_string()),
    );
    out
}

/// A mean with its spread.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanStd {
    /// The mean.
    pub mean: f64,
    /// Sample standard deviation (n − 1); 0 when `n` is 1.
    pub std: f64,
    /// Number of values.
    pub n: usize,
}

impl MeanStd {
    /// Half the width of the mean's Student-t 95 % interval; `None` for a single value.
    pub fn ci95_half_width(&self) -> Option<f64> {
        (self.n > 1).then(|| t975(self.n - 1) * self.std / (self.n as f64).sqrt())
    }
}

/// Mean and sample standard deviation of `xs`; `None` when empty.
pub fn mean_std(xs: &[f64]) -> Option<MeanStd> {
    if xs.is_empty() {
        return None;
    }
    let n = xs.len();
    let mean = xs.iter().sum::<f64>() / n as f64;
    let std = if n > 1 {
        (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    Some(MeanStd { mean, std, n })
}

/// `(x − base) / |base| · 100`, or `None` when the baseline is zero or either is not finite.
pub fn relative_change_pct(x: f64, base: f64) -> Option<f64> {
    if base == 0.0 || !base.is_finite() || !x.is_finite() {
        return None;
    }
    Some((x - base) / base.abs() * 100.0)
}

/// One seed's means over its evaluated days.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeedMeans {
    /// The cross-validation fold (0 without folds).
    pub fold: u32,
    /// The seed.
    pub seed: u64,
    /// Number of evaluated episodes (days).
    pub episodes: usize,
    /// Mean PPD, %.
    pub mean_ppd: f64,
    /// Mean |PMV|.
    pub mean_abs_pmv: f64,
    /// Energy, kWh/day.
    pub energy_kwh: f64,
    /// Episode reward.
    pub reward: f64,
    /// Allowed action share (fraction).
    pub mask_share: f64,
    /// The mask source's share along the trajectories (fraction).
    pub source_mask_share: f64,
}

/// Per-seed means of one algorithm's episodes, by ascending (fold, seed): with folds, each
/// (fold, seed) pair is its own unit.
pub fn seed_means(episodes: &[EvalEpisode], algo: &str) -> Vec<SeedMeans> {
    let mut by_seed: BTreeMap<(u32, u64), Vec<&EvalEpisode>> = BTreeMap::new();
    for e in episodes.iter().filter(|e| e.algo == algo) {
        by_seed.entry((e.fold, e.seed)).or_default().push(e);
    }
    by_seed
        .into_iter()
        .map(|((fold, seed), eps)| {
            let n = eps.len() as f64;
            let avg = |f: fn(&EvalEpisode) -> f64| eps.iter().map(|e| f(e)).sum::<f64>() / n;
            SeedMeans {
                fold,
                seed,
                episodes: eps.len(),
                mean_ppd: avg(|e| e.mean_ppd),
                mean_abs_pmv: avg(|e| e.mean_abs_pmv),
                energy_kwh: avg(|e| e.energy_kwh),
                reward: avg(|e| e.reward),
                mask_share: avg(|e| e.mean_mask_share),
                source_mask_share: avg(|e| e.source_mask_share),
            }
        })
        .collect()
}

/// One row of the "Overall performance" table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OverallRow {
    /// Algorithm name.
    pub algo: String,
    /// Number of seeds.
    pub seeds: usize,
    /// Number of distinct evaluated days.
    pub days: usize,
    /// Number of evaluated episodes.
    pub episodes: usize,
    /// Mean PPD, %.
    pub mean_ppd: MeanStd,
    /// Mean |PMV|.
    pub mean_abs_pmv: MeanStd,
    /// Energy, kWh/day.
    pub energy_kwh: MeanStd,
    /// Episode reward.
    pub reward: MeanStd,
    /// Allowed share of the joint actions (fraction; 1 unmasked).
    pub mask_share: MeanStd,
    /// The mask source's share in the states this controller visits (fraction).
    pub source_mask_share: MeanStd,
    /// Mean time to choose an action, ms (`None` for results written before it was
    /// measured).
    pub decision_ms: Option<f64>,
    /// Share of its steps whose action lies inside the mask source's mask (for
    /// `mpc-oracle`, the source's coverage of the ceiling); `None` for results written
    /// before it was measured.
    pub in_source_mask: Option<f64>,
    /// The normalised score ([`normalised_scores`]); `None` without the tuned rule's and
    /// the oracle's episodes on the same starts.
    pub score: Option<Score>,
}

/// A controller's normalised score: `(reward − tuned rule) / (mpc-oracle − tuned rule)`
/// on each start (fold, day, evaluation seed), the rows paired on the start; 0 is the
/// tuned rule, 1 is planning with perfect knowledge.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Score {
    /// The mean over the units of their mean score over their starts.
    pub mean: f64,
    /// Its 95 % Student-t interval over the units; `None` with a single value. The units
    /// are (fold, training seed) pairs for a learned policy with more than one; the starts
    /// otherwise (controllers that do not learn, one training seed). Starts of one day
    /// share its weather and occupancy, so an interval over starts is narrower than one
    /// over days would be.
    pub ci95: Option<[f64; 2]>,
    /// Number of units.
    pub units: usize,
    /// What the units are: "fold × seed" or "starts".
    pub interval_over: &'static str,
    /// Episodes scored.
    pub episodes: usize,
    /// Starts left out because the oracle's gap over the tuned rule there is below
    /// [`MIN_SCORE_GAP_SHARE`] of the median gap.
    pub skipped_starts: usize,
    /// Episodes without the tuned rule's or the oracle's episode on their start.
    pub unpaired: usize,
}

/// Every controller's [`Score`], by name; empty without the tuned rule's and the
/// oracle's episodes.
pub fn normalised_scores(episodes: &[EvalEpisode]) -> BTreeMap<String, Score> {
    type Start<'a> = (u32, &'a str, u64);
    let by_start = |algo: &str| -> BTreeMap<Start<'_>, f64> {
        episodes
            .iter()
            .filter(|e| e.algo == algo)
            .map(|e| ((e.fold, e.day.as_str(), e.eval_seed), e.reward))
            .collect()
    };
    let (floor, ceiling) = (by_start(SCORE_FLOOR), by_start(SCORE_CEILING));
    let mut out = BTreeMap::new();
    let mut gaps: Vec<f64> = floor
        .iter()
        .filter_map(|(k, lo)| ceiling.get(k).map(|hi| hi - lo))
        .collect();
    if gaps.is_empty() {
        return out;
    }
    gaps.sort_by(f64::total_cmp);
    let min_gap = (MIN_SCORE_GAP_SHARE * gaps[gaps.len() / 2]).max(1.0);
    for algo in algo_order(episodes.iter().map(|e| e.algo.as_str())) {
        // The model-predictive controllers are neither learners nor baselines: the ceiling.
        let learned =
            !BASELINES.contains(&algo.as_str()) && MpcController::from_name(&algo).is_none();
        let mut scored: Vec<((u32, u64), f64)> = Vec::new();
        let mut skipped: BTreeSet<Start<'_>> = BTreeSet::new();
        let mut unpaired = 0;
        for e in episodes.iter().filter(|e| e.algo == algo) {
            let key = (e.fold, e.day.as_str(), e.eval_seed);
            let (Some(&lo), Some(&hi)) = (floor.get(&key), ceiling.get(&key)) else {
                unpaired += 1;
                continue;
            };
            if hi - lo < min_gap {
                skipped.insert(key);
                continue;
            }
            scored.push(((e.fold, e.seed), (e.reward - lo) / (hi - lo)));
        }
        let mut units: BTreeMap<(u32, u64), Vec<f64>> = BTreeMap::new();
        for &(unit, v) in &scored {
            units.entry(unit).or_default().push(v);
        }
        let per_unit: Vec<f64> = units
            .values()
            .map(|v| v.iter().sum::<f64>() / v.len() as f64)
            .collect();
        let Some(ms) = mean_std(&per_unit) else {
            continue;
        };
        let (spread, interval_over) = if learned && ms.n > 1 {
            (ms, "fold × seed")
        } else {
            let starts: Vec<f64> = scored.iter().map(|&(_, v)| v).collect();
            (mean_std(&starts).unwrap_or(ms), "starts")
        };
        let ci95 = spread
            .ci95_half_width()
            .map(|half| [ms.mean - half, ms.mean + half]);
        out.insert(
            algo,
            Score {
                mean: ms.mean,
                ci95,
                units: spread.n,
                interval_over,
                episodes: scored.len(),
                skipped_starts: skipped.len(),
                unpaired,
            },
        );
    }
    out
}

/// The "Overall performance" rows, one per algorithm with episodes.
pub fn overall_rows(episodes: &[EvalEpisode]) -> Vec<OverallRow> {
    let mut scores = normalised_scores(episodes);
    algo_order(episodes.iter().map(|e| e.algo.as_str()))
        .into_iter()
        .filter_map(|algo| {
            let seeds = seed_means(episodes, &algo);
            let col = |f: fn(&SeedMeans) -> f64| {
                let xs: Vec<f64> = seeds.iter().map(f).collect();
                mean_std(&xs)
            };
            let own: Vec<&EvalEpisode> = episodes.iter().filter(|e| e.algo == algo).collect();
            let days: BTreeSet<&str> = own.iter().map(|e| e.day.as_str()).collect();
            let timed: Vec<f64> = own.iter().filter_map(|e| e.decision_ms).collect();
            let decision_ms =
                (!timed.is_empty()).then(|| timed.iter().sum::<f64>() / timed.len() as f64);
            let inside: Vec<f64> = own.iter().filter_map(|e| e.in_source_mask).collect();
            let in_source_mask =
                (!inside.is_empty()).then(|| inside.iter().sum::<f64>() / inside.len() as f64);
            Some(OverallRow {
                seeds: seeds.len(),
                days: days.len(),
                episodes: seeds.iter().map(|s| s.episodes).sum(),
                mean_ppd: col(|s| s.mean_ppd)?,
                mean_abs_pmv: col(|s| s.mean_abs_pmv)?,
                energy_kwh: col(|s| s.energy_kwh)?,
                reward: col(|s| s.reward)?,
                mask_share: col(|s| s.mask_share)?,
                source_mask_share: col(|s| s.source_mask_share)?,
                decision_ms,
                in_source_mask,
                score: scores.remove(&algo),
                algo,
            })
        })
        .collect()
}

/// A learner against the best baseline, paired on the evaluation starts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairedRow {
    /// The learner.
    pub algo: String,
    /// The baseline with the highest mean episode reward.
    pub baseline: String,
    /// Pairs: the learner's episodes (every training seed) whose (day, evaluation seed)
    /// the baseline also ran.
    pub pairs: usize,
    /// Mean of (learner − baseline) episode reward.
    pub reward_diff: f64,
    /// Its 95 % interval (Student t over the pairs).
    pub reward_diff_ci95: [f64; 2],
    /// Mean of (learner − baseline) mean PPD, % points.
    pub ppd_diff: f64,
    /// Mean of (learner − baseline) energy, kWh/day.
    pub energy_diff_kwh: f64,
}

/// The two-sided 97.5 % quantile of Student's t with `df` degrees of freedom.
pub fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        31..=60 => 2.042 - (df - 30) as f64 * (2.042 - 2.000) / 30.0,
        61..=120 => 2.000 - (df - 60) as f64 * (2.000 - 1.980) / 60.0,
        _ => 1.960,
    }
}

/// For each learner (an algorithm not in [`BASELINES`]), the paired difference to the
/// baseline present with the highest mean reward in `overall`.
pub fn paired_vs_best_baseline(episodes: &[EvalEpisode], overall: &[OverallRow]) -> Vec<PairedRow> {
    let Some(best) = overall
        .iter()
        .filter(|r| BASELINES.contains(&r.algo.as_str()))
        .max_by(|a, b| a.reward.mean.total_cmp(&b.reward.mean))
    else {
        return Vec::new();
    };
    let base: BTreeMap<(&str, u64), &EvalEpisode> = episodes
        .iter()
        .filter(|e| e.algo == best.algo)
        .map(|e| ((e.day.as_str(), e.eval_seed), e))
        .collect();
    overall
        .iter()
        .filter(|r| !BASELINES.contains(&r.algo.as_str()))
        .filter_map(|r| {
            let pairs: Vec<(&EvalEpisode, &EvalEpisode)> = episodes
                .iter()
                .filter(|e| e.algo == r.algo)
                .filter_map(|e| base.get(&(e.day.as_str(), e.eval_seed)).map(|b| (e, *b)))
                .collect();
            let d: Vec<f64> = pairs.iter().map(|(e, b)| e.reward - b.reward).collect();
            let ms = mean_std(&d)?;
            let half = ms.ci95_half_width().unwrap_or(f64::NAN);
            let n = pairs.len() as f64;
            Some(PairedRow {
                algo: r.algo.clone(),
                baseline: best.algo.clone(),
                pairs: pairs.len(),
                reward_diff: ms.mean,
                reward_diff_ci95: [ms.mean - half, ms.mean + half],
                ppd_diff: pairs
                    .iter()
                    .map(|(e, b)| e.mean_ppd - b.mean_ppd)
                    .sum::<f64>()
                    / n,
                energy_diff_kwh: pairs
                    .iter()
                    .map(|(e, b)| e.energy_kwh - b.energy_kwh)
                    .sum::<f64>()
                    / n,
            })
        })
        .collect()
}

/// The controller the learners are held against in the teacher table: the forecast
/// planner, the default teacher (`[dqn] teacher`), which plans from what a controller
/// could know at decision time.
pub const TEACHER_REFERENCE: &str = "mpc-forecast";

/// For each learner and MPC controller other than `reference`, the difference to
/// `reference` paired on the evaluation starts (fold, day, evaluation seed): a learner's
/// episodes are first averaged over its training seeds at each start, so a pair is one
/// start and the interval is over starts. Empty when `reference` was not evaluated.
pub fn paired_vs(
    episodes: &[EvalEpisode],
    overall: &[OverallRow],
    reference: &str,
) -> Vec<PairedRow> {
    type Start<'a> = (u32, &'a str, u64);
    let base: BTreeMap<Start, &EvalEpisode> = episodes
        .iter()
        .filter(|e| e.algo == reference)
        .map(|e| ((e.fold, e.day.as_str(), e.eval_seed), e))
        .collect();
    if base.is_empty() {
        return Vec::new();
    }
    overall
        .iter()
        .filter(|r| r.algo != reference && !BASELINES.contains(&r.algo.as_str()))
        .filter_map(|r| {
            // (reward, PPD, energy) sums and counts per start over the training seeds.
            let mut at: BTreeMap<Start, ([f64; 3], usize)> = BTreeMap::new();
            for e in episodes.iter().filter(|e| e.algo == r.algo) {
                let k = (e.fold, e.day.as_str(), e.eval_seed);
                if base.contains_key(&k) {
                    let v = at.entry(k).or_insert(([0.0; 3], 0));
                    v.0[0] += e.reward;
                    v.0[1] += e.mean_ppd;
                    v.0[2] += e.energy_kwh;
                    v.1 += 1;
                }
            }
            let diffs: Vec<[f64; 3]> = at
                .iter()
                .map(|(k, (sum, n))| {
                    let b = base[k];
                    let m = |i: usize| sum[i] / *n as f64;
                    [m(0) - b.reward, m(1) - b.mean_ppd, m(2) - b.energy_kwh]
                })
                .collect();
            let d: Vec<f64> = diffs.iter().map(|x| x[0]).collect();
            let ms = mean_std(&d)?;
            let half = ms.ci95_half_width().unwrap_or(f64::NAN);
            let n = diffs.len() as f64;
            Some(PairedRow {
                algo: r.algo.clone(),
                baseline: reference.to_string(),
                pairs: diffs.len(),
                reward_diff: ms.mean,
                reward_diff_ci95: [ms.mean - half, ms.mean + half],
                ppd_diff: diffs.iter().map(|x| x[1]).sum::<f64>() / n,
                energy_diff_kwh: diffs.iter().map(|x| x[2]).sum::<f64>() / n,
            })
        })
        .collect()
}

/// A masked learner against its unmasked form (`masked-dqn` against `dqn`, …): the
/// paper's central claim, with the interval over the independent units.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MaskedVsUnmasked {
    pub masked: String,
    pub unmasked: String,
    /// (fold, training seed) units both ran.
    pub units: usize,
    /// Mean over the units of (masked − unmasked) held-out episode reward, each unit's
    /// difference paired on its starts (day, evaluation seed).
    pub heldout_diff: f64,
    /// Its 95 % interval (Student t over the units; NaN with one unit).
    pub heldout_ci95: [f64; 2],
    /// Mean over the units of (masked − unmasked) training-curve AUC (the mean training
    /// episode reward, greedy evaluations left out).
    pub auc_diff: f64,
    pub auc_ci95: [f64; 2],
    /// The per-unit differences, (fold, seed, held-out, AUC).
    pub per_unit: Vec<(u32, u64, f64, f64)>,
}

/// Every `masked-X` with an `X` in `episodes`: [`MaskedVsUnmasked`].
pub fn masked_vs_unmasked(
    episodes: &[EvalEpisode],
    curves: &[CurvePoint],
) -> Vec<MaskedVsUnmasked> {
    let algos = algo_order(episodes.iter().map(|e| e.algo.as_str()));
    let mut rows = Vec::new();
    for masked in &algos {
        let Some(unmasked) = masked.strip_prefix("masked-") else {
            continue;
        };
        if !algos.iter().any(|a| a == unmasked) {
            continue;
        }
        type Start<'a> = (&'a str, u64);
        let mut units: BTreeMap<(u32, u64), [BTreeMap<Start, f64>; 2]> = BTreeMap::new();
        for e in episodes {
            let side = if &e.algo == masked {
                0
            } else if e.algo == unmasked {
                1
            } else {
                continue;
            };
            units.entry((e.fold, e.seed)).or_default()[side]
                .insert((e.day.as_str(), e.eval_seed), e.reward);
        }
        let auc = |algo: &str, fold: u32, seed: u64| -> Option<f64> {
            let xs: Vec<f64> = curves
                .iter()
                .filter(|c| c.algo == algo && c.fold == fold && c.seed == seed && !c.greedy_eval)
                .map(|c| c.episode_reward)
                .collect();
            (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
        };
        let mut per_unit = Vec::new();
        for (&(fold, seed), [m, u]) in &units {
            let d: Vec<f64> = m
                .iter()
                .filter_map(|(k, r)| u.get(k).map(|b| r - b))
                .collect();
            let (Some(held), Some(am), Some(au)) = (
                mean_std(&d).map(|x| x.mean),
                auc(masked, fold, seed),
                auc(unmasked, fold, seed),
            ) else {
                continue;
            };
            per_unit.push((fold, seed, held, am - au));
        }
        let interval = |xs: Vec<f64>| -> Option<(f64, [f64; 2])> {
            let ms = mean_std(&xs)?;
            let half = ms.ci95_half_width().unwrap_or(f64::NAN);
            Some((ms.mean, [ms.mean - half, ms.mean + half]))
        };
        let (Some((heldout_diff, heldout_ci95)), Some((auc_diff, auc_ci95))) = (
            interval(per_unit.iter().map(|u| u.2).collect()),
            interval(per_unit.iter().map(|u| u.3).collect()),
        ) else {
            continue;
        };
        rows.push(MaskedVsUnmasked {
            masked: masked.clone(),
            unmasked: unmasked.to_string(),
            units: per_unit.len(),
            heldout_diff,
            heldout_ci95,
            auc_diff,
            auc_ci95,
            per_unit,
        });
    }
    rows
}

/// How well a value-based learner's Q predicts its own return.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QCalibrationRow {
    pub algo: String,
    pub episodes: usize,
    /// Mean over episodes of |Q(s₀, a₀) − G₀| / |G₀|, G₀ the discounted return.
    pub mean_rel_error: f64,
    /// Mean Q(s₀, a₀) and mean G₀, reward units.
    pub mean_q0: f64,
    pub mean_return: f64,
}

/// The Q calibration of every algorithm whose episodes carry Q(s₀, a₀).
pub fn q_calibration(episodes: &[EvalEpisode]) -> Vec<QCalibrationRow> {
    algo_order(episodes.iter().map(|e| e.algo.as_str()))
        .into_iter()
        .filter_map(|algo| {
            let eps: Vec<(f64, f64)> = episodes
                .iter()
                .filter(|e| e.algo == algo)
                .filter_map(|e| e.q0.map(|q| (q, e.discounted_return)))
                .collect();
            if eps.is_empty() {
                return None;
            }
            let n = eps.len() as f64;
            Some(QCalibrationRow {
                algo,
                episodes: eps.len(),
                mean_rel_error: eps
                    .iter()
                    .map(|(q, g)| (q - g).abs() / g.abs().max(1e-9))
                    .sum::<f64>()
                    / n,
                mean_q0: eps.iter().map(|p| p.0).sum::<f64>() / n,
                mean_return: eps.iter().map(|p| p.1).sum::<f64>() / n,
            })
        })
        .collect()
}

/// One row of the "Paper claims re-measured" table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClaimRow {
    /// Stable identifier: "a", "b:dqn", "b:ppo", "b:a2c", "b", "c", "d:<source>", "d".
    pub id: String,
    /// What is compared.
    pub claim: String,
    /// What the paper reports.
    pub paper: String,
    /// The re-measured number, in `unit`; `None` when not measured.
    pub measured: Option<f64>,
    /// Unit of `measured`.
    pub unit: String,
    /// The inputs of the number, or "not measured (… missing)".
    pub detail: String,
}

/// The claims table's numbers by name, for a CLI's `--json` (all in %).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ClaimNumbers {
    /// (a) masked-dqn mean PPD relative to dqn (paper: −39 %).
    pub ppd_masked_dqn_vs_dqn_pct: Option<f64>,
    /// (b) masked-dqn energy relative to dqn.
    pub energy_masked_dqn_vs_dqn_pct: Option<f64>,
    /// (b) masked-dqn energy relative to ppo.
    pub energy_masked_dqn_vs_ppo_pct: Option<f64>,
    /// (b) masked-dqn energy relative to a2c.
    pub energy_masked_dqn_vs_a2c_pct: Option<f64>,
    /// (c) masked-random episode reward improvement over full-random (paper: +24 %).
    pub reward_masked_random_vs_full_random_pct: Option<f64>,
    /// (d) mean remaining action share of the first mask source (paper: 18.44 %).
    pub share_mean_pct: Option<f64>,
    /// (d) its largest remaining share (paper: 42.19 %).
    pub share_max_pct: Option<f64>,
    /// (d) its smallest remaining share (paper: 5.27 %).
    pub share_min_pct: Option<f64>,
}

/// A claims row that could not be measured, with why.
fn not_measured(id: &str, claim: &str, paper: &str, unit: &str, why: &str) -> ClaimRow {
    ClaimRow {
        id: id.to_string(),
        claim: claim.to_string(),
        paper: paper.to_string(),
        measured: None,
        unit: unit.to_string(),
        detail: format!("not measured ({why})"),
    }
}

/// "x missing" or "x, y missing" for the algorithms of `names` absent from `rows`.
fn missing(rows: &BTreeMap<&str, &OverallRow>, names: &[&str]) -> Option<String> {
    let absent: Vec<&str> = names
        .iter()
        .copied()
        .filter(|n| !rows.contains_key(n))
        .collect();
    (!absent.is_empty()).then(|| format!("{} missing", absent.join(", ")))
}

/// Relative-change claim row of `metric(x)` against `metric(base)`.
fn compare(
    rows: &BTreeMap<&str, &OverallRow>,
    id: &str,
    claim: &str,
    paper: &str,
    (x, base): (&str, &str),
    metric: fn(&OverallRow) -> f64,
    what: &str,
) -> ClaimRow {
    if let Some(why) = missing(rows, &[x, base]) {
        return not_measured(id, claim, paper, "%", &why);
    }
    let (vx, vb) = (metric(rows[x]), metric(rows[base]));
    match relative_change_pct(vx, vb) {
        Some(pct) => ClaimRow {
            id: id.to_string(),
            claim: claim.to_string(),
            paper: paper.to_string(),
            measured: Some(pct),
            unit: "%".to_string(),
            detail: format!("{x} {vx:.4} vs {base} {vb:.4} ({what})"),
        },
        None => not_measured(id, claim, paper, "%", &format!("{base} {what} is {vb}")),
    }
}

/// The "Paper claims re-measured" rows and their numbers by name.
pub fn claims(overall: &[OverallRow], shares: &[ShareStats]) -> (Vec<ClaimRow>, ClaimNumbers) {
    let rows: BTreeMap<&str, &OverallRow> = overall.iter().map(|r| (r.algo.as_str(), r)).collect();
    let mut out = Vec::new();
    let mut nums = ClaimNumbers::default();

    let a = compare(
        &rows,
        "a",
        "(a) masked-dqn mean PPD vs dqn",
        "−39 %",
        ("masked-dqn", "dqn"),
        |r| r.mean_ppd.mean,
        "mean PPD, %",
    );
    nums.ppd_masked_dqn_vs_dqn_pct = a.measured;
    out.push(a);

    let vanilla: Vec<&str> = VANILLA_RL
        .iter()
        .copied()
        .filter(|v| rows.contains_key(v))
        .collect();
    let b_claim = "(b) masked-dqn energy vs vanilla RL";
    if !rows.contains_key("masked-dqn") {
        out.push(not_measured(
            "b",
            b_claim,
            "lower",
            "%",
            "masked-dqn missing",
        ));
    } else if vanilla.is_empty() {
        out.push(not_measured(
            "b",
            b_claim,
            "lower",
            "%",
            "dqn, ppo, a2c missing",
        ));
    }
    if rows.contains_key("masked-dqn") {
        for v in vanilla {
            let row = compare(
                &rows,
                &format!("b:{v}"),
                &format!("(b) masked-dqn energy vs {v}"),
                "lower",
                ("masked-dqn", v),
                |r| r.energy_kwh.mean,
                "kWh/day",
            );
            match v {
                "dqn" => nums.energy_masked_dqn_vs_dqn_pct = row.measured,
                "ppo" => nums.energy_masked_dqn_vs_ppo_pct = row.measured,
                _ => nums.energy_masked_dqn_vs_a2c_pct = row.measured,
            }
            out.push(row);
        }
    }

    let c = compare(
        &rows,
        "c",
        "(c) masked-random vs full-random episode reward",
        "+24 %",
        ("masked-random", "full-random"),
        |r| r.reward.mean,
        "episode reward",
    );
    nums.reward_masked_random_vs_full_random_pct = c.measured;
    out.push(c);

    let d_paper = "18.44 % (max 42.19 %, min 5.27 %)";
    if shares.is_empty() {
        out.push(not_measured(
            "d",
            "(d) mean remaining action share",
            d_paper,
            "%",
            "action-share statistics missing",
        ));
    }
    for (i, s) in shares.iter().enumerate() {
        if i == 0 {
            nums.share_mean_pct = Some(s.mean * 100.0);
            nums.share_max_pct = Some(s.max * 100.0);
            nums.share_min_pct = Some(s.min * 100.0);
        }
        out.push(ClaimRow {
            id: format!("d:{}", s.source),
            claim: format!("(d) mean remaining action share, {}", s.source),
            paper: d_paper.to_string(),
            measured: Some(s.mean * 100.0),
            unit: "%".to_string(),
            detail: format!(
                "max {:.2} %, min {:.2} % over {} states",
                s.max * 100.0,
                s.min * 100.0,
                s.states
            ),
        });
    }
    (out, nums)
}

/// One row of the "Cold start" table: a metric for full-random and masked-random.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ColdStartRow {
    /// The metric ("episode reward", "mean PPD (%)", "energy (kWh/day)").
    pub metric: String,
    /// full-random's value over seeds.
    pub full_random: Option<MeanStd>,
    /// masked-random's value over seeds.
    pub masked_random: Option<MeanStd>,
    /// masked-random relative to full-random, %.
    pub relative_diff_pct: Option<f64>,
}

/// The "Cold start" rows: reward, PPD and energy of full-random against masked-random.
pub fn cold_start(overall: &[OverallRow]) -> Vec<ColdStartRow> {
    let find = |name: &str| overall.iter().find(|r| r.algo == name);
    let (full, masked) = (find("full-random"), find("masked-random"));
    type Metric = fn(&OverallRow) -> MeanStd;
    let metrics: [(&str, Metric); 3] = [
        ("episode reward", |r| r.reward),
        ("mean PPD (%)", |r| r.mean_ppd),
        ("energy (kWh/day)", |r| r.energy_kwh),
    ];
    metrics
        .iter()
        .map(|(name, f)| {
            let fr = full.map(f);
            let mr = masked.map(f);
            ColdStartRow {
                metric: name.to_string(),
                full_random: fr,
                masked_random: mr,
                relative_diff_pct: match (mr, fr) {
                    (Some(m), Some(b)) => relative_change_pct(m.mean, b.mean),
                    _ => None,
                },
            }
        })
        .collect()
}

/// One algorithm's learning curve over seeds on a common grid of environment steps.
#[derive(Debug, Clone, PartialEq)]
pub struct MeanCurve {
    /// Algorithm name.
    pub algo: String,
    /// Number of seeds.
    pub seeds: usize,
    /// The grid of environment steps.
    pub steps: Vec<f64>,
    /// Mean episode reward over seeds at each grid step.
    pub mean: Vec<f64>,
    /// Sample standard deviation over seeds at each grid step.
    pub std: Vec<f64>,
    /// Area under the mean curve divided by the step span (the mean episode reward over
    /// training), ± the standard deviation of the seeds' own normalised areas.
    pub auc: MeanStd,
}

/// One row of the training-curve AUC table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AucRow {
    /// Algorithm name.
    pub algo: String,
    /// Number of seeds.
    pub seeds: usize,
    /// First environment step of the common grid.
    pub first_step: f64,
    /// Last environment step of the common grid.
    pub last_step: f64,
    /// Normalised area under the mean curve.
    pub auc: f64,
    /// Its standard deviation over seeds.
    pub std: f64,
}

impl From<&MeanCurve> for AucRow {
    fn from(c: &MeanCurve) -> AucRow {
        AucRow {
            algo: c.algo.clone(),
            seeds: c.seeds,
            first_step: c.steps.first().copied().unwrap_or(0.0),
            last_step: c.steps.last().copied().unwrap_or(0.0),
            auc: c.auc.mean,
            std: c.auc.std,
        }
    }
}

/// One seed's curve: `(step, value)` points by ascending step, episodes ending on the
/// same step averaged, then a trailing moving average over `smooth` points (1: none).
fn seed_curve(points: &[(u64, f64)], smooth: usize) -> Vec<(f64, f64)> {
    let mut by_step: BTreeMap<u64, (f64, usize)> = BTreeMap::new();
    for &(step, v) in points {
        let e = by_step.entry(step).or_insert((0.0, 0));
        e.0 += v;
        e.1 += 1;
    }
    let raw: Vec<(f64, f64)> = by_step
        .into_iter()
        .map(|(s, (sum, n))| (s as f64, sum / n as f64))
        .collect();
    let w = smooth.max(1);
    (0..raw.len())
        .map(|i| {
            let lo = (i + 1).saturating_sub(w);
            let win = &raw[lo..=i];
            (
                raw[i].0,
                win.iter().map(|p| p.1).sum::<f64>() / win.len() as f64,
            )
        })
        .collect()
}

/// Linear interpolation of a sorted, non-empty curve at `x`, held constant outside it.
fn interp(curve: &[(f64, f64)], x: f64) -> f64 {
    let i = curve.partition_point(|p| p.0 < x);
    if i == 0 {
        return curve[0].1;
    }
    if i == curve.len() {
        return curve[curve.len() - 1].1;
    }
    let (x0, y0) = curve[i - 1];
    let (x1, y1) = curve[i];
    if x1 == x0 {
        return y1;
    }
    y0 + (y1 - y0) * (x - x0) / (x1 - x0)
}

/// Trapezoid area of `ys` over `xs` divided by the span; the mean of `ys` for a zero span.
fn normalised_area(xs: &[f64], ys: &[f64]) -> f64 {
    let span = xs.last().copied().unwrap_or(0.0) - xs.first().copied().unwrap_or(0.0);
    if span <= 0.0 {
        return ys.iter().sum::<f64>() / ys.len().max(1) as f64;
    }
    let area: f64 = xs
        .windows(2)
        .zip(ys.windows(2))
        .map(|(x, y)| (x[1] - x[0]) * (y[0] + y[1]) / 2.0)
        .sum();
    area / span
}

/// Mean learning curves, one per algorithm with curve points.
///
/// The common grid is the union of all seeds' episode-end steps inside the span every
/// seed covers (from the latest first step to the earliest last step); each seed is
/// linearly interpolated onto it, so a seed's trapezoid area over that span is exact. When
/// the seeds' spans do not overlap, the grid is the union of all steps and a seed is held
/// at its end values outside its own span.
pub fn mean_curves(curves: &[CurvePoint]) -> Vec<MeanCurve> {
    mean_curves_of(curves, |p| (!p.greedy_eval).then_some(p.episode_reward), 1)
}

/// Training episodes: this many per seed in the moving average of the curves read
/// against the reference.
pub const RELATIVE_SMOOTHING: usize = 20;

/// Mean curves of the training episodes' reward relative to the reference controller on
/// the same start ([`CurvePoint::vs_reference`]), each seed smoothed over
/// [`RELATIVE_SMOOTHING`] episodes. Empty where no point has a reference.
pub fn relative_curves(curves: &[CurvePoint]) -> Vec<MeanCurve> {
    mean_curves_of(
        curves,
        |p| if p.greedy_eval { None } else { p.vs_reference },
        RELATIVE_SMOOTHING,
    )
}

/// Mean curves of the periodic greedy evaluations on the held-out days: relative to the
/// reference where they have one, else their mean daily reward.
pub fn greedy_eval_curves(curves: &[CurvePoint]) -> Vec<MeanCurve> {
    mean_curves_of(
        curves,
        |p| {
            p.greedy_eval
                .then(|| p.vs_reference.unwrap_or(p.episode_reward))
        },
        1,
    )
}

/// Mean curves over seeds of the value `value` picks from each point (None: not part of
/// this curve), per algorithm.
pub fn mean_curves_of(
    curves: &[CurvePoint],
    value: impl Fn(&CurvePoint) -> Option<f64>,
    smooth: usize,
) -> Vec<MeanCurve> {
    algo_order(curves.iter().map(|c| c.algo.as_str()))
        .into_iter()
        .filter_map(|algo| {
            // One curve per (fold, seed): the folds' runs are separate trainings.
            let mut by_seed: BTreeMap<(u32, u64), Vec<(u64, f64)>> = BTreeMap::new();
            for p in curves.iter().filter(|p| p.algo == algo) {
                if let Some(v) = value(p) {
                    by_seed
                        .entry((p.fold, p.seed))
                        .or_default()
                        .push((p.env_step, v));
                }
            }
            if by_seed.is_empty() {
                return None;
            }
            let seeds: Vec<Vec<(f64, f64)>> =
                by_seed.values().map(|v| seed_curve(v, smooth)).collect();
            let lo = seeds
                .iter()
                .map(|c| c[0].0)
                .fold(f64::NEG_INFINITY, f64::max);
            let hi = seeds
                .iter()
                .map(|c| c[c.len() - 1].0)
                .fold(f64::INFINITY, f64::min);
            let inside = |x: f64| lo >= hi || (lo..=hi).contains(&x);
            let grid: Vec<f64> = seeds
                .iter()
                .flatten()
                .map(|p| p.0 as u64)
                .collect::<BTreeSet<u64>>()
                .into_iter()
                .map(|s| s as f64)
                .filter(|&x| inside(x))
                .collect();
            let per_seed: Vec<Vec<f64>> = seeds
                .iter()
                .map(|c| grid.iter().map(|&x| interp(c, x)).collect())
                .collect();
            let mut mean = Vec::with_capacity(grid.len());
            let mut std = Vec::with_capacity(grid.len());
            for i in 0..grid.len() {
                let col: Vec<f64> = per_seed.iter().map(|v| v[i]).collect();
                let ms = mean_std(&col)?;
                mean.push(ms.mean);
                std.push(ms.std);
            }
            let areas: Vec<f64> = per_seed.iter().map(|v| normalised_area(&grid, v)).collect();
            let mut auc = mean_std(&areas)?;
            // By linearity this equals the mean of the seeds' areas; computed on the mean
            // curve itself, as the table says.
            auc.mean = normalised_area(&grid, &mean);
            Some(MeanCurve {
                algo,
                seeds: seeds.len(),
                steps: grid,
                mean,
                std,
                auc,
            })
        })
        .collect()
}

/// Everything the tables need, computed once.
#[derive(Debug, Clone)]
pub struct Tables {
    /// "Overall performance" rows.
    pub overall: Vec<OverallRow>,
    /// "Paper claims re-measured" rows.
    pub claims: Vec<ClaimRow>,
    /// The claims' numbers by name.
    pub claim_numbers: ClaimNumbers,
    /// "Cold start" rows.
    pub cold_start: Vec<ColdStartRow>,
    /// Mean learning curves (for the AUC table and the training-curve figure).
    pub curves: Vec<MeanCurve>,
    /// Training episodes relative to the reference on the same start, smoothed.
    pub relative: Vec<MeanCurve>,
    /// The periodic greedy evaluations on the held-out days.
    pub greedy_evals: Vec<MeanCurve>,
    /// Each learner against the best baseline, paired on the starts.
    pub paired: Vec<PairedRow>,
    /// Each learner and planner against the forecast planner ([`TEACHER_REFERENCE`]),
    /// paired on the starts (training seeds averaged per start).
    pub vs_teacher: Vec<PairedRow>,
    /// Q(s₀, a₀) against the discounted return.
    pub q_calibration: Vec<QCalibrationRow>,
    /// Each masked learner against its unmasked form, over (fold, seed) units.
    pub masked_vs_unmasked: Vec<MaskedVsUnmasked>,
}

impl Tables {
    /// Computes every table from the inputs.
    pub fn compute(inputs: &ReportInputs) -> Tables {
        let overall = overall_rows(&inputs.episodes);
        let (claims, claim_numbers) = claims(&overall, &inputs.shares);
        let cold_start = cold_start(&overall);
        Tables {
            claims,
            claim_numbers,
            cold_start,
            curves: mean_curves(&inputs.curves),
            relative: relative_curves(&inputs.curves),
            greedy_evals: greedy_eval_curves(&inputs.curves),
            paired: paired_vs_best_baseline(&inputs.episodes, &overall),
            vs_teacher: paired_vs(&inputs.episodes, &overall, TEACHER_REFERENCE),
            q_calibration: q_calibration(&inputs.episodes),
            masked_vs_unmasked: masked_vs_unmasked(&inputs.episodes, &inputs.curves),
            overall,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9 * (1.0 + b.abs())
    }

    #[test]
    fn mean_std_is_sample_std() {
        let ms = mean_std(&[1.0, 2.0, 3.0, 4.0]).expect("non-empty");
        assert!(close(ms.mean, 2.5));
        assert!(close(ms.std, (5.0f64 / 3.0).sqrt()));
        assert_eq!(mean_std(&[7.0]).map(|m| m.std), Some(0.0));
        assert!(mean_std(&[]).is_none());
    }

    #[test]
    fn relative_change_uses_abs_baseline() {
        assert_eq!(relative_change_pct(6.0, 10.0), Some(-40.0));
        assert_eq!(relative_change_pct(-76.0, -100.0), Some(24.0));
        assert_eq!(relative_change_pct(1.0, 0.0), None);
    }

    fn ep(algo: &str, seed: u64, day: &str, eval_seed: u64, reward: f64) -> EvalEpisode {
        EvalEpisode {
            algo: algo.into(),
            seed,
            day: day.into(),
            mean_ppd: 10.0,
            mean_abs_pmv: 0.3,
            energy_kwh: 50.0,
            fan_kwh: 1.0,
            pump_kwh: 9.0,
            plant_kwh: 40.0,
            reward,
            mean_mask_share: 1.0,
            fold: 0,
            eval_seed,
            source_mask_share: 0.2,
            q0: (algo == "dqn").then_some(reward * 0.5),
            discounted_return: reward,
            decision_ms: None,
            in_source_mask: None,
        }
    }

    #[test]
    fn learners_are_paired_with_the_best_baseline_on_the_same_starts() {
        let mut eps = Vec::new();
        for (d, day) in ["2021-08-12", "2021-08-17"].iter().enumerate() {
            for s in 0..2u64 {
                let base = -100.0 * (d as f64 + 1.0) - 10.0 * s as f64;
                eps.push(ep("tuned-rule", s, day, s, base));
                eps.push(ep("off", s, day, s, base - 500.0));
                // The learner (training seed 7) is worse by 1, 2, 3, 4 on the four starts.
                let k = (2 * d as u64 + s + 1) as f64;
                eps.push(ep("dqn", 7, day, s, base - k));
            }
        }
        let overall = overall_rows(&eps);
        let p = paired_vs_best_baseline(&eps, &overall);
        assert_eq!(p.len(), 1);
        assert_eq!(
            (p[0].algo.as_str(), p[0].baseline.as_str()),
            ("dqn", "tuned-rule")
        );
        assert_eq!(p[0].pairs, 4);
        assert!(close(p[0].reward_diff, -2.5));
        // sd of {1,2,3,4} = √(5/3); t(3) = 3.182.
        let half = 3.182 * (5.0f64 / 3.0).sqrt() / 2.0;
        assert!(close(p[0].reward_diff_ci95[0], -2.5 - half));
        assert!(close(p[0].reward_diff_ci95[1], -2.5 + half));
        assert_eq!(t975(14), 2.145);
        assert_eq!(t975(1000), 1.96);
        let q = q_calibration(&eps);
        assert_eq!(q.len(), 1);
        assert_eq!(q[0].episodes, 4);
        assert!(close(q[0].mean_rel_error, 0.5));
    }

    /// Against the teacher, a learner's training seeds are averaged at each start first:
    /// two seeds at +1 and +3 over the planner on a start are one pair of +2.
    #[test]
    fn learners_are_paired_with_the_teacher_per_start_over_their_seeds() {
        let mut eps = Vec::new();
        for (d, day) in ["2021-08-12", "2021-08-17"].iter().enumerate() {
            for s in 0..2u64 {
                let base = -100.0 * (d as f64 + 1.0) - 10.0 * s as f64;
                eps.push(ep("tuned-rule", s, day, s, base - 50.0));
                eps.push(ep(TEACHER_REFERENCE, s, day, s, base));
                let k = (2 * d as u64 + s + 1) as f64;
                eps.push(ep("dqn", 0, day, s, base + k - 1.0));
                eps.push(ep("dqn", 1, day, s, base + k + 1.0));
            }
        }
        let overall = overall_rows(&eps);
        let p = paired_vs(&eps, &overall, TEACHER_REFERENCE);
        assert_eq!(p.len(), 1, "{p:?}");
        assert_eq!(p[0].baseline, TEACHER_REFERENCE);
        assert_eq!(p[0].pairs, 4, "one pair per start, not per seed");
        assert!(close(p[0].reward_diff, 2.5));
        let half = 3.182 * (5.0f64 / 3.0).sqrt() / 2.0;
        assert!(close(p[0].reward_diff_ci95[0], 2.5 - half));
        assert!(paired_vs(&eps, &overall, "mpc-none").is_empty());
    }

    /// The normalised score on hand-made starts: per day (r − tuned) / (oracle − tuned),
    /// the mean over a unit's days, a t interval over units; the floor scores 0 and the
    /// ceiling 1; a start without a gap is skipped and counted; no oracle, no scores.
    #[test]
    fn the_normalised_score_is_paired_per_start() {
        let mut eps = Vec::new();
        for (d, day) in ["2021-08-12", "2021-08-17", "2021-08-20"]
            .iter()
            .enumerate()
        {
            for s in 0..2u64 {
                let base = -1000.0 - 10.0 * d as f64 - s as f64;
                // Oracle gaps of 100 and 200; the third day has none (skipped).
                let gap = [100.0, 200.0, 0.5][d];
                eps.push(ep("tuned-rule", s, day, s, base));
                eps.push(ep("mpc-oracle", s, day, s, base + gap));
                // Learner seed 7 gets half of the gap, seed 8 a quarter.
                eps.push(ep("dqn", 7, day, s, base + gap / 2.0));
                eps.push(ep("dqn", 8, day, s, base + gap / 4.0));
                eps.push(ep("off", s, day, s, base - gap));
            }
        }
        // An episode on a start the oracle did not run is unpaired.
        eps.push(ep("dqn", 7, "2021-08-23", 0, -900.0));
        let sc = normalised_scores(&eps);
        assert!(close(sc["tuned-rule"].mean, 0.0) && close(sc["mpc-oracle"].mean, 1.0));
        assert!(close(sc["off"].mean, -1.0));
        // A baseline's units are its starts: 4 scored, 2 skipped (the gap of 0.5 is below
        // a tenth of the median gap, 100 → 10).
        let off = &sc["off"];
        assert_eq!(
            (off.interval_over, off.units, off.skipped_starts),
            ("starts", 4, 2)
        );
        let dqn = &sc["dqn"];
        assert_eq!(
            (dqn.units, dqn.episodes, dqn.skipped_starts, dqn.unpaired),
            (2, 8, 2, 1)
        );
        assert_eq!(dqn.interval_over, "fold × seed");
        assert!(close(dqn.mean, 0.375));
        // Units 0.5 and 0.25: sd = 0.25/√2, t(1) = 12.706, half = 12.706 · sd / √2.
        let half = 12.706 * (0.25 / 2f64.sqrt()) / 2f64.sqrt();
        let ci = dqn.ci95.unwrap();
        assert!(close(ci[0], 0.375 - half) && close(ci[1], 0.375 + half));
        let row = overall_rows(&eps)
            .into_iter()
            .find(|r| r.algo == "dqn")
            .unwrap();
        assert_eq!(row.score.as_ref(), Some(dqn));
        let no_oracle: Vec<EvalEpisode> = eps
            .iter()
            .filter(|e| e.algo != "mpc-oracle")
            .cloned()
            .collect();
        assert!(normalised_scores(&no_oracle).is_empty());
        // One training seed: the interval is over its starts (4 scored, all 0.5 → [0.5, 0.5]
        // for seed 7; add spread by moving one start).
        let mut one: Vec<EvalEpisode> = eps
            .iter()
            .filter(|e| !(e.algo == "dqn" && e.seed == 8))
            .cloned()
            .collect();
        for e in one.iter_mut() {
            if e.algo == "dqn" && e.day == "2021-08-12" && e.eval_seed == 0 {
                e.reward += 50.0; // score 1.0 on this start instead of 0.5
            }
        }
        let d = &normalised_scores(&one)["dqn"];
        assert_eq!((d.units, d.interval_over), (4, "starts"));
        // Starts {1, 0.5, 0.5, 0.5}: mean 0.625, sd 0.25, t(3) = 3.182.
        assert!(close(d.mean, 0.625));
        assert!(close(d.ci95.unwrap()[1] - d.mean, 3.182 * 0.25 / 2.0));
        // A single value has no interval.
        let single: Vec<EvalEpisode> = one
            .iter()
            .filter(|e| e.algo != "dqn" || (e.day == "2021-08-12" && e.eval_seed == 0))
            .cloned()
            .collect();
        assert_eq!(normalised_scores(&single)["dqn"].ci95, None);
    }

    #[test]
    fn order_puts_known_names_first() {
        let o = algo_order(["zeta", "dqn", "alpha", "masked-dqn", "dqn"]);
        assert_eq!(o, vec!["masked-dqn", "dqn", "alpha", "zeta"]);
    }

    fn pt(seed: u64, env_step: u64, r: f64) -> CurvePoint {
        CurvePoint {
            algo: "x".into(),
            seed,
            env_step,
            episode_reward: r,
            fold: 0,
            vs_reference: None,
            greedy_eval: false,
        }
    }

    #[test]
    fn auc_is_exact_trapezoid_over_overlap() {
        // Seed 1: 0→0, 100→10, 200→10: area over [0,200] = 500 + 1000 = 1500 → 7.5.
        // Seed 2: 0→2, 200→6 (interpolated 4 at 100): area = 800 → 4.0.
        let pts = vec![
            pt(1, 0, 0.0),
            pt(1, 100, 10.0),
            pt(1, 200, 10.0),
            pt(2, 0, 2.0),
            pt(2, 200, 6.0),
        ];
        let c = &mean_curves(&pts)[0];
        assert_eq!(c.steps, vec![0.0, 100.0, 200.0]);
        assert!(close(c.mean[1], 7.0));
        assert!(close(c.auc.mean, 5.75));
        assert!(close(c.auc.std, (2.0f64 * 1.75 * 1.75).sqrt()));
    }

    #[test]
    fn auc_single_point_is_its_value() {
        let c = &mean_curves(&[pt(1, 50, -3.0)])[0];
        assert!(close(c.auc.mean, -3.0));
        assert_eq!(c.auc.std, 0.0);
    }
}
