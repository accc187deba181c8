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

/// One column of a table: its header and how a row fills its cell.
type Column<'h, R> = (&'h str, fn(&R) -> String);

/// The headers of `cols`.
fn headers<'h, R>(cols: &[Column<'h, R>]) -> Vec<&'h str> {
    cols.iter().map(|(h, _)| *h).collect()
}

/// Markdown table of `rows`, one column per entry of `cols`.
fn md_columns<R>(rows: &[R], cols: &[Column<R>]) -> String {
    let body: Vec<Vec<String>> = rows
        .iter()
        .map(|r| cols.iter().map(|(_, f)| f(r)).collect())
        .collect();
    md_table(&headers(cols), &body)
}

/// CSV document of `rows`, one column per entry of `cols`.
fn csv_columns<R>(rows: &[R], cols: &[Column<R>]) -> String {
    let mut c = Csv::new(&headers(cols));
    for r in rows {
        c.row(cols.iter().map(|(_, f)| f(r)));
    }
    c.into_string()
}

/// "Masked against unmasked" as Markdown.
pub fn masked_vs_unmasked_md(rows: &[crate::stats::MaskedVsUnmasked]) -> String {
    if rows.is_empty() {
        return "Not measured (no masked learner beside its unmasked form).\n".to_string();
    }
    md_columns(
        rows,
        &[
            ("masked", |r| r.masked.clone()),
            ("unmasked", |r| r.unmasked.clone()),
            ("units", |r| r.units.to_string()),
            ("held-out reward/day, masked − unmasked [95 %]", |r| {
                format!(
                    "{:+.1} [{:+.1}, {:+.1}]",
                    r.heldout_diff, r.heldout_ci95[0], r.heldout_ci95[1]
                )
            }),
            ("training AUC, masked − unmasked [95 %]", |r| {
                format!(
                    "{:+.1} [{:+.1}, {:+.1}]",
                    r.auc_diff, r.auc_ci95[0], r.auc_ci95[1]
                )
            }),
            ("per (fold, seed): held-out / AUC", |r| {
                r.per_unit
                    .iter()
                    .map(|(f, s, h, a)| format!("{f}/{s}: {h:+.1} / {a:+.1}"))
                    .collect::<Vec<_>>()
                    .join("; ")
            }),
        ],
    )
}

/// "Overall performance" as Markdown.
pub fn overall_md(rows: &[OverallRow]) -> String {
    if rows.is_empty() {
        return "Not measured (no evaluated episodes).\n".to_string();
    }
    md_columns(
        rows,
        &[
            ("algorithm", |r| r.algo.clone()),
            ("mean PPD (%)", |r| pm(&r.mean_ppd, 2)),
            ("mean \\|PMV\\|", |r| pm(&r.mean_abs_pmv, 3)),
            ("energy (kWh/day)", |r| pm(&r.energy_kwh, 2)),
            ("episode reward", |r| pm(&r.reward, 2)),
            ("reward s.e.", |r| {
                format!("{:.2}", r.reward.std / (r.reward.n as f64).sqrt())
            }),
            ("action share (%)", |r| {
                format!("{:.2}", r.mask_share.mean * 100.0)
            }),
            ("mask share along its days (%)", |r| {
                format!("{:.2}", r.source_mask_share.mean * 100.0)
            }),
            ("its actions inside the mask (%)", |r| {
                r.in_source_mask
                    .map_or("–".into(), |x| format!("{:.1}", 100.0 * x))
            }),
            ("score (0 tuned rule, 1 oracle) [95 % CI]", |r| {
                score_cell(r.score.as_ref())
            }),
            ("ms / decision", |r| {
                r.decision_ms.map_or("–".into(), |ms| format!("{ms:.3}"))
            }),
            ("seeds", |r| r.seeds.to_string()),
            ("days", |r| r.days.to_string()),
        ],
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
        "in_source_mask",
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
        f.push(num(r.in_source_mask));
        c.row(f);
    }
    c.into_string()
}

/// "Paper claims re-measured" as Markdown.
pub fn claims_md(rows: &[ClaimRow]) -> String {
    md_columns(
        rows,
        &[
            ("claim", |r| r.claim.clone()),
            ("paper", |r| r.paper.clone()),
            ("measured", |r| match r.measured {
                Some(v) if r.unit == "%" && r.id.starts_with('d') => format!("{v:.2} %"),
                Some(v) if r.unit == "%" => format!("{v:+.1} %"),
                Some(v) => format!("{v:.4} {}", r.unit),
                None => r.detail.clone(),
            }),
            ("from", |r| {
                if r.measured.is_some() {
                    r.detail.clone()
                } else {
                    String::new()
                }
            }),
        ],
    )
}

/// "Paper claims re-measured" as CSV.
pub fn claims_csv(rows: &[ClaimRow]) -> String {
    csv_columns(
        rows,
        &[
            ("id", |r| r.id.clone()),
            ("claim", |r| r.claim.clone()),
            ("paper", |r| r.paper.clone()),
            ("measured", |r| num(r.measured)),
            ("unit", |r| r.unit.clone()),
            ("detail", |r| r.detail.clone()),
        ],
    )
}

/// "Action-space reduction" as Markdown.
pub fn shares_md(rows: &[ShareStats]) -> String {
    if rows.is_empty() {
        return "Not measured (no action-share statistics).\n".to_string();
    }
    md_columns(
        rows,
        &[
            ("mask source", |s| s.source.clone()),
            ("states", |s| s.states.to_string()),
            ("max share (%)", |s| format!("{:.2}", s.max * 100.0)),
            ("min share (%)", |s| format!("{:.2}", s.min * 100.0)),
            ("mean share (%)", |s| format!("{:.2}", s.mean * 100.0)),
            ("mean allowed actions (of 16,384)", |s| {
                format!("{:.0}", s.mean * JOINT_ACTIONS)
            }),
        ],
    )
}

/// "Action-space reduction" as CSV (shares in %).
pub fn shares_csv(rows: &[ShareStats]) -> String {
    csv_columns(
        rows,
        &[
            ("source", |s| s.source.clone()),
            ("states", |s| s.states.to_string()),
            ("max_share_pct", |s| (s.max * 100.0).to_string()),
            ("min_share_pct", |s| (s.min * 100.0).to_string()),
            ("mean_share_pct", |s| (s.mean * 100.0).to_string()),
            ("mean_allowed_actions", |s| {
                (s.mean * JOINT_ACTIONS).to_string()
            }),
        ],
    )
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
    fn show(v: &Option<MeanStd>) -> String {
        v.as_ref().map(|m| pm(m, 2)).unwrap_or("—".into())
    }
    s.push_str(&md_columns(
        rows,
        &[
            ("metric", |r| r.metric.clone()),
            ("full-random", |r| show(&r.full_random)),
            ("masked-random", |r| show(&r.masked_random)),
            ("masked vs full", |r| {
                r.relative_diff_pct
                    .map(|p| format!("{p:+.1} %"))
                    .unwrap_or("not measured".into())
            }),
        ],
    ));
    s
}

/// "Cold start" as CSV; empty cells where an algorithm is missing.
pub fn cold_start_csv(rows: &[ColdStartRow]) -> String {
    csv_columns(
        rows,
        &[
            ("metric", |r| r.metric.clone()),
            ("full_random", |r| num(r.full_random.map(|m| m.mean))),
            ("full_random_std", |r| num(r.full_random.map(|m| m.std))),
            ("masked_random", |r| num(r.masked_random.map(|m| m.mean))),
            ("masked_random_std", |r| num(r.masked_random.map(|m| m.std))),
            ("relative_diff_pct", |r| num(r.relative_diff_pct)),
        ],
    )
}

/// "Cache efficiency" as Markdown, with the speed-up when both modes are present.
pub fn cache_md(rows: &[CacheRow]) -> String {
    if rows.is_empty() {
        return "Not measured (no cache-efficiency rows).\n".to_string();
    }
    let mut s = md_columns(
        rows,
        &[
            ("mode", |r| r.mode.clone()),
            ("steps", |r| r.steps.to_string()),
            ("total (s)", |r| format!("{:.3}", r.total_s)),
            ("mean step (s)", |r| format!("{:.4}", r.mean_step_s)),
            ("max step (s)", |r| format!("{:.4}", r.max_step_s)),
            ("min step (s)", |r| format!("{:.4}", r.min_step_s)),
            ("episode reward", |r| format!("{:.2}", r.episode_reward)),
        ],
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
    csv_columns(
        rows,
        &[
            ("mode", |r| r.mode.clone()),
            ("steps", |r| r.steps.to_string()),
            ("total_s", |r| r.total_s.to_string()),
            ("mean_step_s", |r| r.mean_step_s.to_string()),
            ("max_step_s", |r| r.max_step_s.to_string()),
            ("min_step_s", |r| r.min_step_s.to_string()),
            ("episode_reward", |r| r.episode_reward.to_string()),
        ],
    )
}

/// Training-curve AUC as Markdown.
pub fn auc_md(rows: &[AucRow]) -> String {
    if rows.is_empty() {
        return "Not measured (no training curves).\n".to_string();
    }
    md_columns(
        rows,
        &[
            ("algorithm", |r| r.algo.clone()),
            ("AUC (mean episode reward over training)", |r| {
                format!("{:.2} ± {:.2}", r.auc, r.std)
            }),
            ("seeds", |r| r.seeds.to_string()),
            ("env steps", |r| {
                format!("{:.0}–{:.0}", r.first_step, r.last_step)
            }),
        ],
    )
}

/// Training-curve AUC as CSV.
pub fn auc_csv(rows: &[AucRow]) -> String {
    csv_columns(
        rows,
        &[
            ("algo", |r| r.algo.clone()),
            ("seeds", |r| r.seeds.to_string()),
            ("first_step", |r| r.first_step.to_string()),
            ("last_step", |r| r.last_step.to_string()),
            ("auc", |r| r.auc.to_string()),
            ("auc_std", |r| r.std.to_string()),
        ],
    )
}

/// Every curve point as CSV: training episodes (`kind` "train") and periodic greedy
/// evaluations on the held-out days ("greedy-eval"), with the reward relative to the
/// reference (the tuned rule on the same starts) where it ran.
pub fn curve_csv(points: &[CurvePoint]) -> String {
    csv_columns(
        points,
        &[
            ("algo", |p| p.algo.clone()),
            ("fold", |p| p.fold.to_string()),
            ("seed", |p| p.seed.to_string()),
            ("env_step", |p| p.env_step.to_string()),
            ("kind", |p| {
                if p.greedy_eval {
                    "greedy-eval"
                } else {
                    "train"
                }
                .to_string()
            }),
            ("episode_reward", |p| p.episode_reward.to_string()),
            ("vs_tuned_rule", |p| {
                p.vs_reference.map_or(String::new(), |v| v.to_string())
            }),
        ],
    )
}

/// A paired table ("Learners against the best baseline", "… against the forecast
/// planner") as Markdown; `against` heads the column of the controller each row is
/// paired with.
pub fn paired_md(rows: &[PairedRow], against: &str) -> String {
    if rows.is_empty() {
        return "Not measured (no learner, or no baseline evaluated on the same starts).\n"
            .to_string();
    }
    md_columns(
        rows,
        &[
            ("controller", |r| r.algo.clone()),
            (against, |r| r.baseline.clone()),
            ("pairs", |r| r.pairs.to_string()),
            ("reward difference", |r| format!("{:+.1}", r.reward_diff)),
            ("95 % interval", |r| {
                let [lo, hi] = r.reward_diff_ci95;
                format!("[{lo:+.1}, {hi:+.1}]")
            }),
            ("PPD difference (points)", |r| format!("{:+.2}", r.ppd_diff)),
            ("energy difference (kWh/day)", |r| {
                format!("{:+.2}", r.energy_diff_kwh)
            }),
        ],
    )
}

/// "Learners against the best baseline" as CSV.
pub fn paired_csv(rows: &[PairedRow]) -> String {
    csv_columns(
        rows,
        &[
            ("algo", |r| r.algo.clone()),
            ("baseline", |r| r.baseline.clone()),
            ("pairs", |r| r.pairs.to_string()),
            ("reward_diff", |r| r.reward_diff.to_string()),
            ("reward_diff_ci95_lo", |r| r.reward_diff_ci95[0].to_string()),
            ("reward_diff_ci95_hi", |r| r.reward_diff_ci95[1].to_string()),
            ("ppd_diff", |r| r.ppd_diff.to_string()),
            ("energy_diff_kwh", |r| r.energy_diff_kwh.to_string()),
        ],
    )
}

/// "Q calibration" as Markdown.
pub fn q_calibration_md(rows: &[QCalibrationRow]) -> String {
    if rows.is_empty() {
        return "Not measured (no value-based learner evaluated).\n".to_string();
    }
    md_columns(
        rows,
        &[
            ("algorithm", |r| r.algo.clone()),
            ("episodes", |r| r.episodes.to_string()),
            ("mean \\|Q(s0, a0) − G0\\| / \\|G0\\|", |r| {
                format!("{:.3}", r.mean_rel_error)
            }),
            ("mean Q(s0, a0)", |r| format!("{:.1}", r.mean_q0)),
            ("mean G0 (discounted return)", |r| {
                format!("{:.1}", r.mean_return)
            }),
        ],
    )
}

/// "Q calibration" as CSV.
pub fn q_calibration_csv(rows: &[QCalibrationRow]) -> String {
    csv_columns(
        rows,
        &[
            ("algo", |r| r.algo.clone()),
            ("episodes", |r| r.episodes.to_string()),
            ("mean_rel_error", |r| r.mean_rel_error.to_string()),
            ("mean_q0", |r| r.mean_q0.to_string()),
            ("mean_return", |r| r.mean_return.to_string()),
        ],
    )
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
    fn columns_render_markdown_and_csv_bytes() {
        let shares = [ShareStats {
            source: "knn".into(),
            states: 2000,
            max: 0.4219,
            min: 0.0527,
            mean: 0.1844,
        }];
        assert_eq!(
            shares_md(&shares),
            "| mask source | states | max share (%) | min share (%) | mean share (%) | mean allowed actions (of 16,384) |\n\
             | --- | --- | --- | --- | --- | --- |\n\
             | knn | 2000 | 42.19 | 5.27 | 18.44 | 3021 |\n"
        );
        assert_eq!(
            shares_csv(&shares),
            "source,states,max_share_pct,min_share_pct,mean_share_pct,mean_allowed_actions\n\
             knn,2000,42.19,5.27,18.44,3021.2096\n"
        );
        let paired = [PairedRow {
            algo: "dqn".into(),
            baseline: "rule".into(),
            pairs: 12,
            reward_diff: 3.456,
            reward_diff_ci95: [1.0, 5.9],
            ppd_diff: -0.123,
            energy_diff_kwh: 2.5,
        }];
        assert_eq!(
            paired_md(&paired, "best baseline"),
            "| controller | best baseline | pairs | reward difference | 95 % interval | PPD difference (points) | energy difference (kWh/day) |\n\
             | --- | --- | --- | --- | --- | --- | --- |\n\
             | dqn | rule | 12 | +3.5 | [+1.0, +5.9] | -0.12 | +2.50 |\n"
        );
        assert_eq!(
            paired_csv(&paired),
            "algo,baseline,pairs,reward_diff,reward_diff_ci95_lo,reward_diff_ci95_hi,ppd_diff,energy_diff_kwh\n\
             dqn,rule,12,3.456,1,5.9,-0.123,2.5\n"
        );
        let point = |fold, env_step, vs_reference, greedy_eval| CurvePoint {
            algo: "dqn".into(),
            seed: 1,
            env_step,
            episode_reward: -50.5,
            fold,
            vs_reference,
            greedy_eval,
        };
        assert_eq!(
            curve_csv(&[point(0, 120, Some(0.25), true), point(1, 240, None, false)]),
            "algo,fold,seed,env_step,kind,episode_reward,vs_tuned_rule\n\
             dqn,0,1,120,greedy-eval,-50.5,0.25\n\
             dqn,1,1,240,train,-50.5,\n"
        );
        assert_eq!(
            q_calibration_csv(&[]),
            "algo,episodes,mean_rel_error,mean_q0,mean_return\n"
        );
    }

    #[test]
    fn markdown_escapes_pipes() {
        let t = md_table(&["h"], &[vec!["a|b".into()]]);
        assert!(t.contains("a\\|b"), "{t}");
    }
}
