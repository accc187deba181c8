//! The mask sources side by side (`hvacrl mask compare`): for each source, on the
//! held-out days and the evaluation's starts,
//!
//! - **coverage**: the share of the steps of `mpc-oracle` (the ceiling, acting unmasked)
//!   whose action lies inside the source's mask of the state, and the mask's share of the
//!   joint actions along those steps;
//! - **masked-random lift**: Masked-Random's episode reward against Full-Random's,
//!   (masked − full) / |full|, the paper's +23.92 %;
//! - **the masked planner**: `masked-mpc-oracle`'s reward per day against `mpc-oracle`'s
//!   (what the mask costs the ceiling);
//! - **masks/s**: the source answering the record's held-out states in batches of
//!   `[mask_service] max_batch`, on this thread.
//!
//! Every source is built as `hvacrl train` builds it (`[mask_service] source`, over the
//! training days only).

use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Result};
use hvacrl_config::{Config, MaskSourceName, MpcController};
use hvacrl_learner::agents::{FullRandom, MaskedRandom};
use hvacrl_learner::eval::evaluate;
use hvacrl_learner::results::EvalEpisode;
use hvacrl_mask::source::MaskSource;
use hvacrl_planner::{Mpc, MpcSpec};
use hvacrl_schema::layout::ObsWindow;
use hvacrl_sim::control::Controller;
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::record::Record;
use serde::Serialize;

use super::Algo;
use crate::observe::Observer;

/// One source's row.
#[derive(Clone, Debug, Serialize)]
pub struct SourceRow {
    pub source: MaskSourceName,
    /// Share of `mpc-oracle`'s steps whose action is inside the mask.
    pub oracle_coverage: f64,
    /// The mask's mean share of the joint actions along `mpc-oracle`'s steps.
    pub mask_share: f64,
    pub full_random_reward: f64,
    pub masked_random_reward: f64,
    /// (masked-random − full-random) / |full-random|.
    pub masked_random_lift: f64,
    pub oracle_reward: f64,
    pub masked_oracle_reward: f64,
    /// `masked-mpc-oracle` − `mpc-oracle`, reward per day (one episode is a day).
    pub masked_oracle_gap: f64,
    /// Masks per second, one thread, batches of `[mask_service] max_batch`.
    pub masks_per_s: f64,
    /// Episodes per controller (days × starts).
    pub episodes: usize,
    /// The masked learner's normalised score inside this source, from a training run
    /// (`--learner-runs`), with the run's name; `None` when no run was named.
    pub masked_learner: Option<LearnerScore>,
}

/// A masked learner's score read from a run's results.
#[derive(Clone, Debug, Serialize)]
pub struct LearnerScore {
    pub run: String,
    pub algo: String,
    pub score: f64,
    pub ci95: Option<[f64; 2]>,
    pub reward: f64,
}

/// The normalised score of the first masked learner ([`Algo::masked`]) in the results of
/// `run` (`<dir>/results`).
pub fn learner_score(run: &str, dir: &std::path::Path) -> Result<LearnerScore> {
    let inputs = hvacrl_learner::results::ReportInputs::load(&dir.join("results"))?;
    let scores = hvacrl_report::stats::normalised_scores(&inputs.episodes);
    let masked_learner = |name: &str| Algo::from_name(name).is_some_and(Algo::masked);
    let Some((algo, s)) = scores.iter().find(|(a, _)| masked_learner(a)) else {
        bail!(
            "run {run:?} has no scored masked learner in {}",
            dir.join("results").display()
        );
    };
    let own: Vec<f64> = inputs
        .episodes
        .iter()
        .filter(|e| &e.algo == algo)
        .map(|e| e.reward)
        .collect();
    Ok(LearnerScore {
        run: run.to_string(),
        algo: algo.clone(),
        score: s.mean,
        ci95: s.ci95,
        reward: mean(own.into_iter()),
    })
}

fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n.max(1) as f64
}

/// Each source of `sources` measured on the held-out days of `cfg`'s split, `eval_seeds`
/// starts a day; `learners` gives, per source, a masked learner's score from its run.
pub fn compare(
    cfg: &Config,
    record: &Record,
    sources: &[MaskSourceName],
    eval_seeds: u32,
    learners: &[(MaskSourceName, LearnerScore)],
    obs: &dyn Observer,
) -> Result<Vec<SourceRow>> {
    let library = Arc::new(DayLibrary::build(record, cfg)?);
    let days = library.heldout().to_vec();
    if days.is_empty() {
        bail!("no held-out days to compare the mask sources on ([episodes] heldout_days)");
    }
    let (train, test) = hvacrl_mask::factory::split_dataset(cfg, record)?;
    let windows: Vec<ObsWindow> = (0..test.samples.len()).map(|i| test.window(i)).collect();
    let seeds: Vec<u64> = (0..u64::from(eval_seeds)).collect();
    let bar = obs.progress("mask sources", sources.len() as u64 * 4);
    let mut rows = Vec::new();
    for &name in sources {
        let mut c = cfg.clone();
        c.mask_service.source = name;
        let built = hvacrl_llm::factory::build_source::<hvacrl_llm::factory::FactoryError>(
            &c,
            || Ok(hvacrl_mask::factory::knn_over(&c, &train)),
            || Ok(hvacrl_mask::factory::planner_over(&c, &library)?),
            None,
            &hvacrl_llm::factory::ModelChoice::default(),
        )?;
        let source = built.source.as_ref();
        let run = |make: &(dyn Fn() -> Box<dyn Controller> + Sync)| -> Result<Vec<EvalEpisode>> {
            let out = evaluate(&c, &library, source, make, &seeds, &days, false)?;
            bar.inc(1);
            Ok(out.episodes)
        };
        let mpc = |controller: MpcController| -> Result<Vec<EvalEpisode>> {
            let spec = MpcSpec::of(controller, &c, &library)?;
            run(&|| Box::new(Mpc::new(&c, &library, spec.clone())))
        };
        let oracle = mpc(MpcController::MpcOracle)?;
        let masked_oracle = mpc(MpcController::MaskedMpcOracle)?;
        let full = run(&|| Box::new(FullRandom::new()))?;
        let masked = run(&|| Box::new(MaskedRandom::new()))?;
        let reward = |eps: &[EvalEpisode]| mean(eps.iter().map(|e| e.reward));
        let (full_r, masked_r) = (reward(&full), reward(&masked));
        rows.push(SourceRow {
            source: name,
            oracle_coverage: mean(oracle.iter().map(|e| e.in_source_mask.unwrap_or(f64::NAN))),
            mask_share: mean(oracle.iter().map(|e| e.source_mask_share)),
            full_random_reward: full_r,
            masked_random_reward: masked_r,
            masked_random_lift: (masked_r - full_r) / full_r.abs(),
            oracle_reward: reward(&oracle),
            masked_oracle_reward: reward(&masked_oracle),
            masked_oracle_gap: reward(&masked_oracle) - reward(&oracle),
            masks_per_s: masks_per_s(source, &windows, c.mask_service.max_batch as usize)?,
            episodes: oracle.len(),
            masked_learner: learners
                .iter()
                .find(|(s, _)| *s == name)
                .map(|(_, l)| l.clone()),
        });
    }
    bar.finish();
    Ok(rows)
}

/// The source's masks/s over `windows` in batches of `batch`, at least 1 s of them.
fn masks_per_s(source: &dyn MaskSource, windows: &[ObsWindow], batch: usize) -> Result<f64> {
    if windows.is_empty() {
        return Ok(f64::NAN);
    }
    let t = Instant::now();
    let mut n = 0usize;
    while t.elapsed().as_secs_f64() < 1.0 {
        for chunk in windows.chunks(batch.max(1)) {
            for r in source.masks(chunk) {
                r?;
            }
            n += chunk.len();
        }
    }
    Ok(n as f64 / t.elapsed().as_secs_f64())
}

/// The rows as a Markdown table.
pub fn markdown(rows: &[SourceRow]) -> String {
    let mut s = String::from(
        "| source | oracle coverage (%) | mask share (%) | masked-random lift (%) | masked-random / full-random reward | masked planner − planner (reward/day) | masked learner's score | masks/s |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for r in rows {
        let learner = r
            .masked_learner
            .as_ref()
            .map_or("–".to_string(), |l| match l.ci95 {
                Some([lo, hi]) => format!(
                    "{:.2} [{lo:.2}, {hi:.2}] ({}, run {})",
                    l.score, l.algo, l.run
                ),
                None => format!("{:.2} ({}, run {})", l.score, l.algo, l.run),
            });
        s.push_str(&format!(
            "| {} | {:.1} | {:.2} | {:+.2} | {:.1} / {:.1} | {:+.1} ({:.1} vs {:.1}) | {learner} | {:.0} |\n",
            r.source,
            100.0 * r.oracle_coverage,
            100.0 * r.mask_share,
            100.0 * r.masked_random_lift,
            r.masked_random_reward,
            r.full_random_reward,
            r.masked_oracle_gap,
            r.masked_oracle_reward,
            r.oracle_reward,
            r.masks_per_s
        ));
    }
    s
}
