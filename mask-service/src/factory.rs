//! The mask sources that need no language model, built from the configuration: the
//! record's split, the kNN source over its training days, the mask cache and the fixed
//! source. `hvacrl_llm::factory` builds every source `[mask_service] source` names on top
//! of these.
//!
//! The split between the training days and the held-out days ([`split_dataset`]) is a
//! correctness rule: the kNN index is built over the training days only, so the held-out
//! days' operator actions never leak into the masks the controllers are evaluated with.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hvacrl_config::Config;
use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{Mask, SchemaError};
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::record::Record;

use crate::cache::{CacheError, CachedSource, MaskCache, Quantisation};
use crate::dataset::Dataset;
use crate::export::ExportError;
use crate::knn::KnnIndex;
use crate::planner_labels::{self, PlannerLabelError, PlannerLabels, PlannerSource};
use crate::source::{FixedSource, KnnSource};

/// The record's states outside the held-out days, and the held-out ones (the split
/// `labels build` exports, [`crate::export::split_dataset`]).
pub fn split_dataset(cfg: &Config, record: &Record) -> Result<(Dataset, Dataset), ExportError> {
    crate::export::split_dataset(record, cfg)
}

/// The kNN source over the training days (never the held-out days' operator actions).
pub fn knn_source(cfg: &Config, record: &Record) -> Result<KnnSource, ExportError> {
    let (train, _) = split_dataset(cfg, record)?;
    Ok(knn_over(cfg, &train))
}

/// The kNN source over an already split-off training set (see [`split_dataset`]).
pub fn knn_over(cfg: &Config, train: &Dataset) -> KnnSource {
    KnnSource::new(KnnIndex::build(train, &cfg.labels))
}

/// The planner's labels of `library`'s training days: read from `[planner_labels] file`
/// when one is named (checked against this split and task), else made now, `done` called
/// after each labelling episode.
pub fn planner_labels(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    done: &(dyn Fn() + Sync),
) -> Result<PlannerLabels, PlannerLabelError> {
    let names = |days: &[usize]| -> Vec<String> {
        days.iter()
            .map(|&d| library.day(d).date.to_string())
            .collect()
    };
    let file = &cfg.planner_labels.file;
    if !file.is_empty() {
        return PlannerLabels::read(
            Path::new(file),
            cfg,
            &names(library.train()),
            &names(library.heldout()),
        );
    }
    tracing::info!(
        "labelling the {} training days with {} ({} starts a day)",
        library.train().len(),
        cfg.planner_labels.planner,
        cfg.planner_labels.starts
    );
    planner_labels::label_days(cfg, library, library.train(), done)
}

/// The `planner` source over the training days of `record` (see [`planner_labels`]).
pub fn planner_source(cfg: &Config, record: &Record) -> Result<PlannerSource, PlannerLabelError> {
    let library = Arc::new(DayLibrary::build(record, cfg)?);
    planner_over(cfg, &library)
}

/// The `planner` source over `library`'s training days.
pub fn planner_over(
    cfg: &Config,
    library: &Arc<DayLibrary>,
) -> Result<PlannerSource, PlannerLabelError> {
    Ok(PlannerSource::new(
        &planner_labels(cfg, library, &|| {})?,
        cfg,
    ))
}

/// Why a worker could not build the source it computes its masks from.
#[derive(Debug, thiserror::Error)]
pub enum WorkerSourceError {
    #[error(transparent)]
    Knn(#[from] ExportError),
    #[error(transparent)]
    Fixed(#[from] SchemaError),
}

/// The source a pipeline worker computes its own masks from, when `[mask_service]`
/// places them there ([`hvacrl_config::MaskServiceConfig::in_worker`]); `None` when the
/// mask service computes them. Built from the record as the service builds it, so both
/// answer the same.
pub fn worker_source(
    cfg: &Config,
    record: &Record,
) -> Result<Option<Arc<dyn crate::source::MaskSource>>, WorkerSourceError> {
    use hvacrl_config::MaskSourceName as N;
    let ms = &cfg.mask_service;
    if !ms.in_worker() {
        return Ok(None);
    }
    Ok(Some(match ms.source {
        N::Knn => Arc::new(knn_source(cfg, record)?),
        N::Fixed => Arc::new(fixed_source(cfg)?),
        N::Full => Arc::new(crate::source::FullSource),
        // `in_worker` is false for every other source.
        N::Llm | N::CacheLlm | N::Planner => return Ok(None),
    }))
}

/// The fixed source of `[mask_service] fixed_zone_sets` (a zone with no level is refused).
pub fn fixed_source(cfg: &Config) -> Result<FixedSource, SchemaError> {
    let mut sets = [0u8; 7];
    sets.copy_from_slice(&cfg.mask_service.fixed_zone_sets);
    Ok(FixedSource(Mask::from_zone_sets(sets)?))
}

/// The mask model's cache: loaded from `file` (or `[mask_service] cache_file`) when one is
/// named, else empty; `version` is the model's ([`crate::source::MaskSource::model_version`]),
/// and a file another model filled is refused.
pub fn open_cache(
    cfg: &Config,
    file: Option<&Path>,
    version: u64,
) -> Result<Arc<MaskCache>, CacheError> {
    let ms = &cfg.mask_service;
    let quant = Quantisation::from_config(ms);
    let path: Option<PathBuf> = file
        .map(Path::to_path_buf)
        .or_else(|| (!ms.cache_file.is_empty()).then(|| PathBuf::from(&ms.cache_file)));
    let cache = match path {
        Some(p) => {
            let c = MaskCache::load(&p, quant, "llm", version, ms.cache_max_entries as usize)?;
            tracing::info!("mask cache {}: {} entries", p.display(), c.len());
            c
        }
        None => MaskCache::new(quant, "llm", version, ms.cache_max_entries as usize),
    };
    Ok(Arc::new(cache))
}

/// Fill `src`'s cache with the masks of `states`' distinct cache keys, `batch` at a time;
/// `progress(done, of)` after each batch. Returns (distinct states, failed ones).
pub fn fill_distinct(
    src: &CachedSource,
    states: &[ObsWindow],
    batch: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> (usize, usize) {
    let cache = src.cache();
    let mut seen = HashSet::new();
    let unique: Vec<ObsWindow> = states
        .iter()
        .filter(|o| seen.insert(cache.key(o)))
        .copied()
        .collect();
    let mut failed = 0usize;
    let mut done = 0usize;
    for chunk in unique.chunks(batch.max(1)) {
        failed += src.fill(chunk).iter().filter(|r| r.is_err()).count();
        done += chunk.len();
        progress(done, unique.len());
    }
    (unique.len(), failed)
}
