//! The paper-style evaluation report: tables (Markdown and CSV) and figures (PNG) made
//! from [`ReportInputs`] alone.
//!
//! ```no_run
//! use hvacrl_learner::results::ReportInputs;
//! use hvacrl_report as report;
//! # fn main() -> Result<(), report::ReportError> {
//! let inputs = ReportInputs::load("runs/eval".as_ref())?;
//! let summary = report::write_report(&inputs, "runs/eval/report".as_ref())?;
//! for s in &summary.skipped {
//!     eprintln!("skipped {}: {}", s.figure, s.reason);
//! }
//! # Ok(()) }
//! ```
//!
//! [`write_report`] writes into its output directory:
//!
//! | output | what it is |
//! | --- | --- |
//! | `report.md` | the notes, every table below and links to the figures |
//! | `overall.csv` | **Overall performance**: per algorithm, mean ± std over seeds (a seed's value is its mean over its held-out days) of mean PPD (%), mean \|PMV\|, energy (kWh/day), episode reward and allowed action share, the normalised score (0 tuned rule, 1 MPC oracle) with its interval, the decision time, with the numbers of seeds and days |
//! | `claims.csv` | **Paper claims re-measured**: (a) masked-dqn mean PPD vs dqn (paper −39 %); (b) masked-dqn energy vs each of dqn, ppo, a2c present (paper: lower); (c) masked-random vs full-random episode reward, `(R_masked − R_full)/\|R_full\|` (paper +24 %); (d) mean remaining action share per mask source (paper 18.44 %, max 42.19 %, min 5.27 %). A row whose inputs are missing says "not measured (… missing)"; no number is ever invented |
//! | `action_share.csv` | **Action-space reduction**: per mask source, max/min/mean remaining share of the 16,384 joint actions (%) over its states |
//! | `cold_start.csv` | **Cold start**: reward, PPD and energy of full-random and masked-random, with masked relative to full (%) |
//! | `cache.csv` | **Cache efficiency** of the mask service (only when measured) |
//! | `paired.csv` | **Learners and the MPC against the best baseline**: per learner and MPC controller, the mean paired difference of episode reward (and PPD, energy) to the non-learning controller with the best mean reward, over the (day, evaluation seed) starts both ran, with a Student-t 95 % interval |
//! | `vs_teacher.csv` | **Learners and planners against the forecast planner, their teacher**: the same columns, against `mpc-forecast` (the default `[dqn] teacher`), each learner's episodes averaged over its training seeds at each (fold, day, evaluation seed) start first, so the interval is over starts |
//! | `q_calibration.csv` | **Q calibration**: per value-based learner, mean \|Q(s₀, a₀) − G₀\| / \|G₀\| over its evaluated episodes (G₀ the discounted return with the DQN's γ) |
//! | `auc.csv` | **Training-curve AUC**: per algorithm, the area under the mean learning curve divided by its span of environment steps (the mean episode reward over training), ± std over seeds |
//! | `curve.csv` | every training episode's reward (and, where the tuned rule ran on the same start, the difference to it) and every periodic greedy evaluation on the held-out days |
//! | `training_curves.png` | each training episode's reward minus the tuned rule's on the same start, smoothed over 20 episodes, mean ± std over seeds, with the periodic greedy evaluations on the held-out days as markers; without the reference, the mean episode reward with the AUC in the legend |
//! | `action_share_day.png` | remaining action share (%, log scale) over the day for every masked algorithm |
//! | `cold_start.png` | per-step reward over one day for full-random and masked-random, mean ± std over seeds |
//! | `pareto.png` | energy against mean PPD: a point per algorithm and seed, a large labelled marker per algorithm, and the tuned rule's front over λ on the same days (grey) |
//! | `room6_day.png` | Room 6's occupancy, fan level and air temperature over one day of masked-dqn (or the first traced algorithm) |
//!
//! How each number is computed is in [`stats`]; how each figure is drawn in [`figures`].
//! Missing inputs never fail the report: their rows say "not measured" and their figures
//! are listed in [`ReportSummary::skipped`].

mod error;
pub mod figures;
pub mod stats;
pub mod tables;

#[cfg(test)]
mod tests;

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

pub use error::ReportError;
pub use figures::Drawn;
pub use stats::{AucRow, ClaimNumbers, ClaimRow, ColdStartRow, MeanStd, OverallRow, Tables};

use hvacrl_learner::error::ResultsError;
use hvacrl_learner::results::ReportInputs;

/// A figure that was not drawn.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SkippedFigure {
    /// Its file name (for example "cold_start.png").
    pub figure: String,
    /// Why (which inputs are missing).
    pub reason: String,
}

/// What [`write_report`] wrote and the numbers it reported, for a CLI's `--json`.
#[derive(Debug, Clone, Serialize)]
pub struct ReportSummary {
    /// The output directory.
    pub out_dir: String,
    /// Every file written, `report.md` last.
    pub written: Vec<String>,
    /// Figures not drawn, with the reason.
    pub skipped: Vec<SkippedFigure>,
    /// The "Overall performance" rows.
    pub overall: Vec<OverallRow>,
    /// The "Paper claims re-measured" rows.
    pub claims: Vec<ClaimRow>,
    /// The claims' numbers by name.
    pub claim_numbers: ClaimNumbers,
    /// The "Cold start" rows.
    pub cold_start: Vec<ColdStartRow>,
    /// The training-curve AUC rows.
    pub auc: Vec<AucRow>,
    /// Each learner against the best baseline, paired on the evaluation starts.
    pub paired: Vec<stats::PairedRow>,
    /// Each learner and planner against the forecast planner (the default teacher).
    pub vs_teacher: Vec<stats::PairedRow>,
    /// Q(s₀, a₀) against the discounted return, value-based learners.
    pub q_calibration: Vec<stats::QCalibrationRow>,
    /// Each masked learner against its unmasked form, over (fold, seed) units.
    pub masked_vs_unmasked: Vec<stats::MaskedVsUnmasked>,
}

/// The figures, in the order the report shows them: file name, caption.
const FIGURES: [(&str, &str); 5] = [
    ("training_curves.png", "Training curves"),
    (
        "action_share_day.png",
        "Remaining action share over the day",
    ),
    (
        "cold_start.png",
        "Cold start: full-random against masked-random",
    ),
    ("pareto.png", "Energy against comfort"),
    ("room6_day.png", "Room 6 over one day"),
];

/// Writes the report (see the [module docs](self)) into `out_dir`, creating it.
///
/// Existing files of the same names are replaced. Returns what was written and skipped
/// and the tables' numbers.
pub fn write_report(inputs: &ReportInputs, out_dir: &Path) -> Result<ReportSummary, ReportError> {
    fs::create_dir_all(out_dir).map_err(|source| ResultsError::CreateDir {
        path: out_dir.to_path_buf(),
        source,
    })?;
    let t = Tables::compute(inputs);
    let auc: Vec<AucRow> = t.curves.iter().map(AucRow::from).collect();
    let mut written = Vec::new();
    let mut skipped = Vec::new();

    let mut csv = |name: &str, text: String| -> Result<(), ReportError> {
        let path = out_dir.join(name);
        write_text(&path, &text)?;
        written.push(path);
        Ok(())
    };
    csv("overall.csv", tables::overall_csv(&t.overall))?;
    csv("claims.csv", tables::claims_csv(&t.claims))?;
    csv("action_share.csv", tables::shares_csv(&inputs.shares))?;
    csv("cold_start.csv", tables::cold_start_csv(&t.cold_start))?;
    if !inputs.cache.is_empty() {
        csv("cache.csv", tables::cache_csv(&inputs.cache))?;
    }
    csv("auc.csv", tables::auc_csv(&auc))?;
    csv("curve.csv", tables::curve_csv(&inputs.curves))?;
    csv("paired.csv", tables::paired_csv(&t.paired))?;
    csv("vs_teacher.csv", tables::paired_csv(&t.vs_teacher))?;
    csv(
        "q_calibration.csv",
        tables::q_calibration_csv(&t.q_calibration),
    )?;

    let mut drawn = Vec::new();
    for (name, caption) in FIGURES {
        let path = out_dir.join(name);
        let outcome = match name {
            "training_curves.png" => {
                figures::training_curves(&path, &t.curves, &t.relative, &t.greedy_evals)?
            }
            "action_share_day.png" => figures::action_share_day(&path, &inputs.traces)?,
            "cold_start.png" => figures::cold_start(&path, &inputs.traces)?,
            "pareto.png" => figures::pareto(&path, &inputs.episodes, &inputs.front)?,
            _ => figures::room6_day(&path, &inputs.traces)?,
        };
        match outcome {
            Drawn::Written => {
                written.push(path);
                drawn.push((name, caption));
            }
            Drawn::Skipped(reason) => skipped.push(SkippedFigure {
                figure: name.to_string(),
                reason,
            }),
        }
    }

    let md_path = out_dir.join("report.md");
    write_text(&md_path, &markdown(inputs, &t, &auc, &drawn, &skipped))?;
    written.push(md_path);

    Ok(ReportSummary {
        out_dir: out_dir.display().to_string(),
        written: written.iter().map(|p| p.display().to_string()).collect(),
        skipped,
        overall: t.overall,
        claims: t.claims,
        claim_numbers: t.claim_numbers,
        cold_start: t.cold_start,
        auc,
        paired: t.paired,
        vs_teacher: t.vs_teacher,
        q_calibration: t.q_calibration,
        masked_vs_unmasked: t.masked_vs_unmasked,
    })
}

/// The text of `report.md`.
fn markdown(
    inputs: &ReportInputs,
    t: &Tables,
    auc: &[AucRow],
    drawn: &[(&str, &str)],
    skipped: &[SkippedFigure],
) -> String {
    let mut s = String::from("# hvacrl evaluation report\n\n");
    if !inputs.notes.is_empty() {
        for n in &inputs.notes {
            let _ = writeln!(s, "- {n}");
        }
        s.push('\n');
    }
    let _ = writeln!(
        s,
        "Values are the mean ± sample standard deviation over seeds (over (fold, seed) \
         pairs with `--folds`); a seed's value is its mean over its held-out days; the \
         reward's standard error is that standard deviation over √seeds. Relative changes \
         are (x − baseline) / |baseline|. The score is (reward − tuned rule) / \
         (mpc-oracle − tuned rule) per start (fold, day, evaluation seed), averaged per \
         (fold, seed), with a Student-t 95 % interval over those units for a learner with \
         several, over the starts otherwise; 0 is the tuned rule, 1 planning with the \
         day's true inputs; starts where the oracle beats the tuned rule by less than a \
         tenth of the median gap are left out and counted. The decision time is the mean \
         wall time per action on one evaluation thread.\n"
    );
    let sections: [(&str, String, Option<&str>); 10] = [
        (
            "Overall performance",
            tables::overall_md(&t.overall),
            Some("overall.csv"),
        ),
        (
            "Learners and the MPC against the best baseline (paired on the evaluation starts)",
            tables::paired_md(&t.paired, "best baseline"),
            Some("paired.csv"),
        ),
        (
            "Learners and planners against the forecast planner, their teacher (paired on the starts, training seeds averaged per start)",
            tables::paired_md(&t.vs_teacher, "against"),
            Some("vs_teacher.csv"),
        ),
        (
            "Masked against unmasked (the paper's claim; interval over (fold, seed) units)",
            tables::masked_vs_unmasked_md(&t.masked_vs_unmasked),
            None,
        ),
        (
            "Q calibration",
            tables::q_calibration_md(&t.q_calibration),
            Some("q_calibration.csv"),
        ),
        (
            "Paper claims re-measured",
            tables::claims_md(&t.claims),
            Some("claims.csv"),
        ),
        (
            "Action-space reduction",
            tables::shares_md(&inputs.shares),
            Some("action_share.csv"),
        ),
        (
            "Cold start",
            tables::cold_start_md(&t.cold_start),
            Some("cold_start.csv"),
        ),
        (
            "Cache efficiency",
            tables::cache_md(&inputs.cache),
            (!inputs.cache.is_empty()).then_some("cache.csv"),
        ),
        ("Training-curve AUC", tables::auc_md(auc), Some("auc.csv")),
    ];
    for (title, body, csv) in sections {
        let _ = writeln!(s, "## {title}\n\n{body}");
        if let Some(csv) = csv {
            let _ = writeln!(s, "Data: [{csv}]({csv})\n");
        }
    }
    s.push_str("## Figures\n\n");
    for (name, caption) in drawn {
        let _ = writeln!(s, "### {caption}\n\n![{caption}]({name})\n");
    }
    if !skipped.is_empty() {
        s.push_str("Not drawn:\n\n");
        for k in skipped {
            let _ = writeln!(s, "- `{}`: {}", k.figure, k.reason);
        }
        s.push('\n');
    }
    s
}

fn write_text(path: &Path, text: &str) -> Result<(), ReportError> {
    fs::write(path, text).map_err(|source| {
        ResultsError::Write {
            path: PathBuf::from(path),
            source,
        }
        .into()
    })
}
