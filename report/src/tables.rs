//! The tables as Markdown (for `report.md`) and as CSV files.
//!
//! Markdown rounds for reading; CSV keeps every digit (Rust's shortest round-trip form of
//! each `f64`) and leaves a cell empty where a value was not measured.

use std::fmt::Write as _;

use super::stats::{
    AucRow, ClaimRow, ColdStartRow, MeanStd, OverallRow, PairedRow, QCalibrationRow, Score,
};
use hvacrl_learner::results::{CacheRow, CurvePoint, ShareStats};

/// Number of joint actions of the seven 4-level FCUs, 4^7.
pub const JOINT_ACTIONS: f64 = 16_384.0;

/// A CSV document built row by row.
#[derive(Debug, Default)]
pub struct Csv {
    text: String,
}

impl Csv {
    /// A document with the given header row.
    pub fn new(header: &[&str]) -> Csv {
        let mut c = Csv::default();
        c.row(header.iter().map(|h| h.to_string()));
        c
    }

    /// Appends one row; fields with a comma, quote or line break are quoted.
    pub fn row(&mut self, fields: impl IntoIterator<Item = String>) {
        let cells: Vec<String> = fields.into_iter().map(|f| quote(&f)).collect();
        self.text.push_str(&cells.join(","));
        self.text.push('\n');
    }

    /// The document.
    pub fn into_string(self) -> String {
        self.text
    }
}

fn quote(field: &str) -> String {
    if field.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", field.replace('"', "\"\""))
    } else {
        field.to_string()
    }
}

/// A number in full precision, or an empty cell.
fn num(x: Option<f64>) -> String {
    x.map(|v| v.to_string()).unwrap_or_default()
}

/// `mean ± std` with `d` decimals.
fn pm(ms: &MeanStd, d: usize) -> String {
    format!("{:.d$} ± {:.d$}", ms.mean, ms.std)
}

/// A Markdown table cell: pipes escaped.
fn cell(s: &str) -> String {
    s.replace('|', "\\|")
}

/// Markdown table with the given header and rows.
fn md_table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "| {} |", header.join(" | "));
    let _ = writeln!(
        s,
        "|{}|",
        header.iter().map(|_| " --- ").collect::<Vec<_>>().join("|")
    );
    for r in rows {
        let cells: Vec<String> = r.iter().map(|c| cell(c)).collect();
        let _ = writeln!(s, "| {} |", cells.join(" | "));
    }
    s
}

/// "Overall performance" as Markdown.
pub fn overall_md(rows: &[OverallRow]) -> String {
    if rows.is_empty() {
        return "Not measured (no evaluated episodes).\n".to_string();
    }
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.algo.clone(),
                pm(&r.mean_ppd, 2),
                pm(&r.mean_abs_pmv, 3),
                pm(&r.energy_kwh, 2),
                pm(&r.reward, 2),
                format!("{:.2}", r.reward.std / (r.reward.n as f64).sqrt()),
                format!("{:.2}", r.mask_share.mean * 100.0),
                format!("{:.2}", r.source_mask_share.mean * 100.0),
                score_cell(r.score.as_ref()),
                r.decision_ms.map_or("–".into(), |ms| format!("{ms:.3}")),
                r.seeds.to_string(),
                r.days.to_string(),
            ]
        })
        .collect();
    md_table(
        &[
            "algorithm",
            "mean PPD (%)",
            "mean \\|PMV\\|",
            "energy (kWh/day)",
            "episode reward",
            "reward s.e.",
            "action share (%)",
            "mask share along its days (%)",
            "score (0 tuned rule, 1 oracle) [95 % CI]",
            "ms / decision",
            "seeds",
            "days",
        ],
        &body,
    )
}

/// The normalised score with its interval, or a dash.
fn score_cell(s: Option<&Score>) -> String {
    match s {
        Some(Score {
            mean,
            ci95: Some([lo, hi]),
            ..
        }) => format!("{mean:.3} [{lo:.3}, {hi:.3}]"),
        Some(s) => format!("{:.3}", s.mean),
        None => "–".into(),
    }
}

/// "Overall performance" as CSV.
pub fn overall_csv(rows: &[OverallRow]) -> String {
    let mut c = Csv::new(&[
        "algo",
        "seeds",
        "days",
        "episodes",
        "mean_ppd_pct",
        "mean_ppd_std",
        "mean_abs_pmv",
        "mean_abs_pmv_std",
        "energy_kwh_per_day",
        "energy_kwh_per_day_std",
        "episode_reward",
        "episode_reward_std",
        "mask_share",
        "mask_share_std",
        "source_mask_share",
        "source_mask_share_std",
        "score",
        "score_ci95_lo",
        "score_ci95_hi",
        "score_units",
        "score_interval_over",
        "score_skipped_starts",
        "score_unpaired",
        "decision_ms",
    ]);
    for r in rows {
        let mut f = vec![
            r.algo.clone(),
            r.seeds.to_string(),
            r.days.to_string(),
            r.episodes.to_string(),
        ];
        for ms in [
            &r.mean_ppd,
            &r.mean_abs_pmv,
            &r.energy_kwh,
            &r.reward,
            &r.mask_share,
            &r.source_mask_share,
        ] {
            f.push(ms.mean.to_string());
            f.push(ms.std.to_string());
        }
        match &r.score {
            Some(sc) => f.extend([
                sc.mean.to_string(),
                num(sc.ci95.map(|c| c[0])),
                num(sc.ci95.map(|c| c[1])),
                sc.units.to_string(),
                sc.interval_over.to_string(),
                sc.skipped_starts.to_string(),
                sc.unpaired.to_string(),
            ]),
            None => f.extend(std::iter::repeat_n(String::new(), 7)),
        }
        f.push(num(r.decision_ms));
        c.row(f);
    }
    c.into_string()
}

/// "Paper claims re-measured" as Markdown.
pub fn claims_md(rows: &[ClaimRow]) -> String {
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            let measured = match r.measured {
                Some(v) if r.unit == "%" && r.id.starts_with('d') => format!("{v:.2} %"),
                Some(v) if r.unit == "%" => format!("{v:+.1} %"),
                Some(v) => format!("{v:.4} {}", r.unit),
                None => r.detail.clone(),
            };
            let detail = if r.measured.is_some() {
                r.detail.clone()
            } else {
                String::new()
            };
            vec![r.claim.clone(), r.paper.clone(), measured, detail]
        })
        .collect();
    md_table(&["claim", "paper", "measured", "from"], &body)
}

/// "Paper claims re-measured" as CSV.
pub fn claims_csv(rows: &[ClaimRow]) -> String {
    let mut c = Csv::new(&["id", "claim", "paper", "measured", "unit", "detail"]);
    for r in rows {
        c.row([
            r.id.clone(),
            r.claim.clone(),
            r.paper.clone(),
            num(r.measured),
            r.unit.clone(),
            r.detail.clone(),
        ]);
    }
    c.into_string()
}

/// "Action-space reduction" as Markdown.
pub fn shares_md(rows: &[ShareStats]) -> String {
    if rows.is_empty() {
        return "Not measured (no action-share statistics).\n".to_string();
    }
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|s| {
            vec![
                s.source.clone(),
                s.states.to_string(),
                format!("{:.2}", s.max * 100.0),
                format!("{:.2}", s.min * 100.0),
                format!("{:.2}", s.mean * 100.0),
                format!("{:.0}", s.mean * JOINT_ACTIONS),
            ]
        })
        .collect();
    md_table(
        &[
            "mask source",
            "states",
            "max share (%)",
            "min share (%)",
            "mean share (%)",
            "mean allowed actions (of 16,384)",
        ],
        &body,
    )
}

/// "Action-space reduction" as CSV (shares in %).
pub fn shares_csv(rows: &[ShareStats]) -> String {
    let mut c = Csv::new(&[
        "source",
        "states",
        "max_share_pct",
        "min_share_pct",
        "mean_share_pct",
        "mean_allowed_actions",
    ]);
    for s in rows {
        c.row([
            s.source.clone(),
            s.states.to_string(),
            (s.max * 100.0).to_string(),
            (s.min * 100.0).to_string(),
            (s.mean * 100.0).to_string(),
            (s.mean * JOINT_ACTIONS).to_string(),
        ]);
    }
    c.into_string()
}

/// "Cold start" as Markdown.
pub fn cold_start_md(rows: &[ColdStartRow]) -> String {
    let absent: Vec<&str> = [
        ("full-random", rows.iter().all(|r| r.full_random.is_none())),
        (
            "masked-random",
            rows.iter().all(|r| r.masked_random.is_none()),
        ),
    ]
    .iter()
    .filter(|(_, gone)| *gone)
    .map(|(n, _)| *n)
    .collect();
    let mut s = String::new();
    if !absent.is_empty() {
        let _ = writeln!(s, "Not measured ({} missing).\n", absent.join(", "));
        if absent.len() == 2 {
            return s;
        }
    }
    let show = |v: &Option<MeanStd>| v.as_ref().map(|m| pm(m, 2)).unwrap_or("—".into());
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.metric.clone(),
                show(&r.full_random),
                show(&r.masked_random),
                r.relative_diff_pct
                    .map(|p| format!("{p:+.1} %"))
                    .unwrap_or("not measured".into()),
            ]
        })
        .collect();
    s.push_str(&md_table(
        &["metric", "full-random", "masked-random", "masked vs full"],
        &body,
    ));
    s
}

/// "Cold start" as CSV; empty cells where an algorithm is missing.
pub fn cold_start_csv(rows: &[ColdStartRow]) -> String {
    let mut c = Csv::new(&[
        "metric",
        "full_random",
        "full_random_std",
        "masked_random",
        "masked_random_std",
        "relative_diff_pct",
    ]);
    for r in rows {
        c.row([
            r.metric.clone(),
            num(r.full_random.map(|m| m.mean)),
            num(r.full_random.map(|m| m.std)),
            num(r.masked_random.map(|m| m.mean)),
            num(r.masked_random.map(|m| m.std)),
            num(r.relative_diff_pct),
        ]);
    }
    c.into_string()
}

/// "Cache efficiency" as Markdown, with the speed-up when both modes are present.
pub fn cache_md(rows: &[CacheRow]) -> String {
    if rows.is_empty() {
        return "Not measured (no cache-efficiency rows).\n".to_string();
    }
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.mode.clone(),
                r.steps.to_string(),
                format!("{:.3}", r.total_s),
                format!("{:.4}", r.mean_step_s),
                format!("{:.4}", r.max_step_s),
                format!("{:.4}", r.min_step_s),
                format!("{:.2}", r.episode_reward),
            ]
        })
        .collect();
    let mut s = md_table(
        &[
            "mode",
            "steps",
            "total (s)",
            "mean step (s)",
            "max step (s)",
            "min step (s)",
            "episode reward",
        ],
        &body,
    );
    let find = |m: &str| rows.iter().find(|r| r.mode == m);
    if let (Some(off), Some(on)) = (find("no cache"), find("cache")) {
        if on.total_s > 0.0 {
            let _ = writeln!(
                s,
                "\nSpeed-up of the cache: {:.2}× in total time.",
                off.total_s / on.total_s
            );
        }
    }
    s
}

/// "Cache efficiency" as CSV.
pub fn cache_csv(rows: &[CacheRow]) -> String {
    let mut c = Csv::new(&[
        "mode",
        "steps",
        "total_s",
        "mean_step_s",
        "max_step_s",
        "min_step_s",
        "episode_reward",
    ]);
    for r in rows {
        c.row([
            r.mode.clone(),
            r.steps.to_string(),
            r.total_s.to_string(),
            r.mean_step_s.to_string(),
            r.max_step_s.to_string(),
            r.min_step_s.to_string(),
            r.episode_reward.to_string(),
        ]);
    }
    c.into_string()
}

/// Training-curve AUC as Markdown.
pub fn auc_md(rows: &[AucRow]) -> String {
    if rows.is_empty() {
        return "Not measured (no training curves).\n".to_string();
    }
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.algo.clone(),
                format!("{:.2} ± {:.2}", r.auc, r.std),
                r.seeds.to_string(),
                format!("{:.0}–{:.0}", r.first_step, r.last_step),
            ]
        })
        .collect();
    md_table(
        &[
            "algorithm",
            "AUC (mean episode reward over training)",
            "seeds",
            "env steps",
        ],
        &body,
    )
}

/// Training-curve AUC as CSV.
pub fn auc_csv(rows: &[AucRow]) -> String {
    let mut c = Csv::new(&["algo", "seeds", "first_step", "last_step", "auc", "auc_std"]);
    for r in rows {
        c.row([
            r.algo.clone(),
            r.seeds.to_string(),
            r.first_step.to_string(),
            r.last_step.to_string(),
            r.auc.to_string(),
            r.std.to_string(),
        ]);
    }
    c.into_string()
}

/// Every curve point as CSV: training episodes (`kind` "train") and periodic greedy
/// evaluations on the held-out days ("greedy-eval"), with the reward relative to the
/// reference (the tuned rule on the same starts) where it ran.
pub fn curve_csv(points: &[CurvePoint]) -> String {
    let mut c = Csv::new(&[
        "algo",
        "fold",
        "seed",
        "env_step",
        "kind",
        "episode_reward",
        "vs_tuned_rule",
    ]);
    for p in points {
        c.row([
            p.algo.clone(),
            p.fold.to_string(),
            p.seed.to_string(),
            p.env_step.to_string(),
            if p.greedy_eval {
                "greedy-eval"
            } else {
                "train"
            }
            .to_string(),
            p.episode_reward.to_string(),
            p.vs_reference.map_or(String::new(), |v| v.to_string()),
        ]);
    }
    c.into_string()
}

/// A paired table ("Learners against the best baseline", "… against the forecast
/// planner") as Markdown; `against` heads the column of the controller each row is
/// paired with.
pub fn paired_md(rows: &[PairedRow], against: &str) -> String {
    if rows.is_empty() {
        return "Not measured (no learner, or no baseline evaluated on the same starts).\n"
            .to_string();
    }
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.algo.clone(),
                r.baseline.clone(),
                r.pairs.to_string(),
                format!("{:+.1}", r.reward_diff),
                format!(
                    "[{:+.1}, {:+.1}]",
                    r.reward_diff_ci95[0], r.reward_diff_ci95[1]
                ),
                format!("{:+.2}", r.ppd_diff),
                format!("{:+.2}", r.energy_diff_kwh),
            ]
        })
        .collect();
    md_table(
        &[
            "controller",
            against,
            "pairs",
            "reward difference",
            "95 % interval",
            "PPD difference (points)",
            "energy difference (kWh/day)",
        ],
        &body,
    )
}

/// "Learners against the best baseline" as CSV.
pub fn paired_csv(rows: &[PairedRow]) -> String {
    let mut c = Csv::new(&[
        "algo",
        "baseline",
        "pairs",
        "reward_diff",
        "reward_diff_ci95_lo",
        "reward_diff_ci95_hi",
        "ppd_diff",
        "energy_diff_kwh",
    ]);
    for r in rows {
        c.row([
            r.algo.clone(),
            r.baseline.clone(),
            r.pairs.to_string(),
            r.reward_diff.to_string(),
            r.reward_diff_ci95[0].to_string(),
            r.reward_diff_ci95[1].to_string(),
            r.ppd_diff.to_string(),
            r.energy_diff_kwh.to_string(),
        ]);
    }
    c.into_string()
}

/// "Q calibration" as Markdown.
pub fn q_calibration_md(rows: &[QCalibrationRow]) -> String {
    if rows.is_empty() {
        return "Not measured (no value-based learner evaluated).\n".to_string();
    }
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.algo.clone(),
                r.episodes.to_string(),
                format!("{:.3}", r.mean_rel_error),
                format!("{:.1}", r.mean_q0),
                format!("{:.1}", r.mean_return),
            ]
        })
        .collect();
    md_table(
        &[
            "algorithm",
            "episodes",
            "mean \\|Q(s0, a0) − G0\\| / \\|G0\\|",
            "mean Q(s0, a0)",
            "mean G0 (discounted return)",
        ],
        &body,
    )
}

/// "Q calibration" as CSV.
pub fn q_calibration_csv(rows: &[QCalibrationRow]) -> String {
    let mut c = Csv::new(&[
        "algo",
        "episodes",
        "mean_rel_error",
        "mean_q0",
        "mean_return",
    ]);
    for r in rows {
        c.row([
            r.algo.clone(),
            r.episodes.to_string(),
            r.mean_rel_error.to_string(),
            r.mean_q0.to_string(),
            r.mean_return.to_string(),
        ]);
    }
    c.into_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_quotes_only_when_needed() {
        let mut c = Csv::new(&["a", "b"]);
        c.row(["x,y".to_string(), "say \"hi\"".to_string()]);
        c.row(["plain".to_string(), "1.5".to_string()]);
        assert_eq!(
            c.into_string(),
            "a,b\n\"x,y\",\"say \"\"hi\"\"\"\nplain,1.5\n"
        );
    }

    #[test]
    fn markdown_escapes_pipes() {
        let t = md_table(&["h"], &[vec!["a|b".into()]]);
        assert!(t.contains("a\\|b"), "{t}");
    }
}
