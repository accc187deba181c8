//! Quality of a mask model against the kNN labels, on held-out states.

use std::time::Instant;

use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{JointAction, Mask, N_LEVELS, N_ZONES};
use serde::Serialize;

use super::decode::LlmModel;
use super::model::Result;
use hvacrl_mask::parse::{parse_action_output, parse_mask_output};

/// One held-out state: its window, the kNN sets, the operators' levels (None = unknown).
#[derive(Clone, Debug)]
pub struct EvalState {
    pub obs: ObsWindow,
    pub knn: Mask,
    pub logged: [Option<u8>; N_ZONES],
}

/// What `hvacrl llm eval` reports for the mask task.
#[derive(Clone, Debug, Serialize)]
pub struct MaskQuality {
    pub states: usize,
    /// Share of outputs that parse under the strict schema (must be 1.0).
    pub valid_output_rate: f64,
    /// Share of (state, FCU) pairs whose set equals the kNN set.
    pub fcu_exact_set_match: f64,
    /// The same per FCU, FCU_1 first.
    pub fcu_exact_set_match_per_fcu: [f64; N_ZONES],
    /// Allowed levels that the kNN set allows too.
    pub level_precision: f64,
    /// kNN-allowed levels that the model allows too.
    pub level_recall: f64,
    /// Share of states whose logged action (known FCUs) lies inside the model's mask.
    pub logged_action_in_mask: f64,
    /// The same for the kNN mask (the teacher).
    pub logged_action_in_knn_mask: f64,
    /// Mean share of the 16,384 joint actions the model's masks keep.
    pub mean_remaining_share: f64,
    /// The same for the kNN masks.
    pub knn_mean_remaining_share: f64,
    /// Decoding throughput during the evaluation (batched).
    pub masks_per_s: f64,
}

/// What `hvacrl llm eval --task direct` reports.
#[derive(Clone, Debug, Serialize)]
pub struct DirectQuality {
    pub states: usize,
    pub valid_output_rate: f64,
    /// Share of (state, known FCU) pairs where the chosen level is the operators'.
    pub fcu_level_accuracy: f64,
    /// Share of states whose chosen action lies inside the kNN mask.
    pub action_in_knn_mask: f64,
    pub actions_per_s: f64,
}

fn logged_inside(mask: Mask, logged: &[Option<u8>; N_ZONES]) -> bool {
    (0..N_ZONES).all(|z| logged[z].is_none_or(|l| mask.allows(z, l)))
}

/// Evaluate a mask model.
pub fn mask_quality(model: &LlmModel, states: &[EvalState]) -> Result<MaskQuality> {
    let windows: Vec<ObsWindow> = states.iter().map(|s| s.obs).collect();
    let t0 = Instant::now();
    let out = model.generate(&windows)?;
    let secs = t0.elapsed().as_secs_f64();
    let n = states.len().max(1) as f64;
    let (mut valid, mut exact, mut tp, mut fp, mut fnn) = (0usize, 0usize, 0usize, 0usize, 0usize);
    let mut per_fcu = [0usize; N_ZONES];
    let (mut inside, mut inside_knn) = (0usize, 0usize);
    let (mut share, mut share_knn) = (0f64, 0f64);
    for (s, d) in states.iter().zip(&out) {
        let knn = s.knn;
        share_knn += knn.remaining_share();
        if logged_inside(knn, &s.logged) {
            inside_knn += 1;
        }
        let Ok(p) = parse_mask_output(&d.text) else {
            continue;
        };
        valid += 1;
        let m = p.mask;
        share += m.remaining_share();
        if logged_inside(m, &s.logged) {
            inside += 1;
        }
        for z in 0..N_ZONES {
            if m.zone_set(z) == knn.zone_set(z) {
                exact += 1;
                per_fcu[z] += 1;
            }
            for l in 0..N_LEVELS as u8 {
                match (m.allows(z, l), knn.allows(z, l)) {
                    (true, true) => tp += 1,
                    (true, false) => fp += 1,
                    (false, true) => fnn += 1,
                    _ => {}
                }
            }
        }
    }
    let ratio = |a: usize, b: usize| {
        if b == 0 {
            f64::NAN
        } else {
            a as f64 / b as f64
        }
    };
    Ok(MaskQuality {
        states: states.len(),
        valid_output_rate: valid as f64 / n,
        fcu_exact_set_match: exact as f64 / (n * N_ZONES as f64),
        fcu_exact_set_match_per_fcu: per_fcu.map(|c| c as f64 / n),
        level_precision: ratio(tp, tp + fp),
        level_recall: ratio(tp, tp + fnn),
        logged_action_in_mask: inside as f64 / n,
        logged_action_in_knn_mask: inside_knn as f64 / n,
        mean_remaining_share: share / valid.max(1) as f64,
        knn_mean_remaining_share: share_knn / n,
        masks_per_s: states.len() as f64 / secs.max(1e-9),
    })
}

/// Evaluate a direct-control model.
pub fn direct_quality(model: &LlmModel, states: &[EvalState]) -> Result<DirectQuality> {
    let windows: Vec<ObsWindow> = states.iter().map(|s| s.obs).collect();
    let t0 = Instant::now();
    let out = model.generate(&windows)?;
    let secs = t0.elapsed().as_secs_f64();
    let (mut valid, mut right, mut known, mut in_knn) = (0usize, 0usize, 0usize, 0usize);
    for (s, d) in states.iter().zip(&out) {
        let Ok(p) = parse_action_output(&d.text) else {
            continue;
        };
        valid += 1;
        for z in 0..N_ZONES {
            if let Some(l) = s.logged[z] {
                known += 1;
                right += usize::from(l == p.levels[z]);
            }
        }
        if JointAction::from_levels(p.levels).is_ok_and(|a| s.knn.contains(a)) {
            in_knn += 1;
        }
    }
    let n = states.len().max(1) as f64;
    Ok(DirectQuality {
        states: states.len(),
        valid_output_rate: valid as f64 / n,
        fcu_level_accuracy: right as f64 / known.max(1) as f64,
        action_in_knn_mask: in_knn as f64 / n,
        actions_per_s: states.len() as f64 / secs.max(1e-9),
    })
}
