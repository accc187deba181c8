//! The split of the record into training and held-out days, which every learner, mask
//! and baseline of a run shares: **the kNN index, the normaliser and the tuned rule see
//! the training days only**, so the held-out days' operator actions never leak into the
//! masks the controllers are evaluated with. Also the leave-days-out folds and the run
//! directories.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Result};
use hvacrl_config::{Config, MaskSourceName};
use hvacrl_learner::dqn::Normalizer;
use hvacrl_llm::corpus::Task;
use hvacrl_llm::decode::LlmModel;
use hvacrl_mask::source::MaskSource;
use hvacrl_schema::layout::{self, ObsWindow};
use hvacrl_schema::{Mask, Rng};
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::record::Record;

use crate::context::Context;

/// Everything the jobs share: record, days, normaliser and mask source.
pub struct Setup {
    pub cfg: Config,
    pub library: Arc<DayLibrary>,
    /// The masks the masked learners train and act with (`[mask_service] source`).
    pub masks: Arc<dyn MaskSource>,
    /// Its name in tables.
    pub mask_name: MaskSourceName,
    /// The in-process mask cache (`cache+llm`).
    pub mask_cache: Option<Arc<hvacrl_mask::cache::MaskCache>>,
    /// The direct-LLM baseline (the embedded direct-control model).
    pub llm_direct: Arc<LlmModel>,
    pub norm: Normalizer,
    /// Windows of the record's held-out days (for the share statistics).
    pub heldout_windows: Vec<ObsWindow>,
    /// The kNN source over the training days (the pipeline's `knn` fallback).
    pub knn: Arc<dyn MaskSource>,
}

pub(super) fn setup(ctx: &Context) -> Result<Setup> {
    let cfg = ctx.config()?;
    let record: Record = ctx.record(&cfg)?;
    setup_with(cfg, &record)
}

/// [`setup`] for a given configuration (a fold's split).
pub fn setup_with(cfg: Config, record: &Record) -> Result<Setup> {
    let library = Arc::new(DayLibrary::build(record, &cfg)?);
    // The kNN index and the normaliser see the training days only: the held-out days'
    // operator actions must not leak into the masks the controllers are evaluated with.
    let (train, test) = hvacrl_mask::factory::split_dataset(&cfg, record)?;
    let knn = hvacrl_mask::factory::knn_over(&cfg, &train);
    // `cache+llm` runs the cache in this process, in front of the configured model.
    let built = hvacrl_llm::factory::build_source::<hvacrl_llm::factory::FactoryError>(
        &cfg,
        || Ok(knn.clone()),
        || Ok(hvacrl_mask::factory::planner_over(&cfg, &library)?),
        None,
        &hvacrl_llm::factory::ModelChoice::default(),
    )?;
    let knn: Arc<dyn MaskSource> = Arc::new(knn);
    let (masks, mask_name, mask_cache) = (built.source, built.name, built.cache);
    let llm_direct = Arc::new(hvacrl_llm::factory::configured_llm(&cfg, Task::Direct)?);
    let windows: Vec<_> = (0..train.samples.len()).map(|i| train.window(i)).collect();
    let norm = learner_normalizer(&cfg, &library, &windows)?;
    let heldout_windows = (0..test.samples.len()).map(|i| test.window(i)).collect();
    Ok(Setup {
        cfg,
        library,
        masks,
        mask_name,
        mask_cache,
        llm_direct,
        norm,
        heldout_windows,
        knn,
    })
}

/// The learners' normaliser: the step features' scale from the record's training states,
/// the blocks' (the mass estimate and the forecast, which the record does not have) from
/// the simulator's training days, one episode each under seeded random actions; a block
/// the config turns off (`[dqn] state_estimate`, `forecast`) is blinded.
pub fn learner_normalizer(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    record_windows: &[ObsWindow],
) -> Result<Normalizer> {
    let mut norm = Normalizer::fit(record_windows);
    let mut env = Env::new(cfg, library.clone())?;
    let mut rng = Rng::seed_from_u64(0x0B5E_7A7E);
    let mut simulated = Vec::new();
    for (i, &day) in library.train().iter().enumerate() {
        let mut obs = env.reset(day, i as u64)?;
        loop {
            simulated.push(obs);
            let out = env.step(Mask::FULL.sample(&mut rng))?;
            if out.done {
                break;
            }
            obs = out.obs;
        }
    }
    let from_sim = Normalizer::fit(&simulated);
    for block in layout::BLOCKS {
        norm.copy_from(&from_sim, block.range());
    }
    if !cfg.dqn.state_estimate {
        norm.blind(layout::MASS_ESTIMATE.range());
    }
    if !cfg.dqn.forecast {
        norm.blind(layout::FORECAST.range());
    }
    Ok(norm)
}

/// A run's directory, `<output_dir>/<run>` (a plain name, refused otherwise).
pub fn run_dir(cfg: &Config, run: &str) -> Result<PathBuf> {
    if run.is_empty() || run.contains(['/', '\\']) || run == "." || run == ".." {
        bail!("--run {run:?}: expected a plain name (letters, digits, '-', '_')");
    }
    Ok(Path::new(&cfg.data.output_dir).join(run))
}

/// A run's directory of one algorithm and seed.
pub fn algo_dir(run: &Path, algo: &str, seed: u64) -> PathBuf {
    run.join(format!("{algo}-s{seed}"))
}

/// The days of each of `k` folds: the record's days outside `[episodes] excluded_days`,
/// in date order, day i in fold i mod k.
pub(super) fn fold_days(cfg: &Config, record: &Record, k: u32) -> Result<Vec<Vec<String>>> {
    let excluded =
        hvacrl_sim::episode::config_days(record, "excluded_days", &cfg.episodes.excluded_days)?;
    let days: Vec<String> = record
        .days()
        .iter()
        .filter(|d| !excluded.contains(d))
        .map(|d| d.to_string())
        .collect();
    if (k as usize) > days.len() {
        bail!(
            "--folds {k}: the record has only {} days to split",
            days.len()
        );
    }
    Ok((0..k as usize)
        .map(|f| days.iter().skip(f).step_by(k as usize).cloned().collect())
        .collect())
}
