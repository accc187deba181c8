//! The record's split and its kNN labels, and the binary labels file (`labels.bin`) that
//! `hvacrl labels build` writes beside the fine-tuning dataset (`hvacrl_llm::export`).
//!
//! One split and one labelling, the same as `llm finetune`, `llm pretrain` and `llm eval`
//! use: the episode config's held-out days form `test`; of the remaining days a share
//! `[llm] validation_share` (at least one day when the share is above 0, never all) forms
//! `val`, picked by a fixed seed ([`validation_days`]); the rest `train`. The kNN index
//! holds only the non-held-out days: their states are labelled leave-one-out, the held-out
//! states against it, so no target draws on a held-out day's operator actions.

use std::path::Path;

use hvacrl_config::Config;
use hvacrl_schema::Rng;
use hvacrl_sim::episode::config_days;
use hvacrl_sim::record::{Date, Record};
use serde::{Deserialize, Serialize};

use crate::dataset::Dataset;
use crate::knn::{KnnIndex, KnnLabel};

/// Which split a sample belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

/// One labelled sample of the binary form.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelledSample {
    pub date: String,
    pub step: u32,
    pub split: Split,
    /// The 5-step window, oldest first (wire layout).
    pub window: Vec<f32>,
    /// The kNN mask (28 bits).
    pub mask: u32,
    /// The logged action per FCU (None = unknown).
    pub action: [Option<u8>; 7],
}

/// The binary file's content (`labels.bin`, bincode 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelFile {
    pub schema_fingerprint: u64,
    pub samples: Vec<LabelledSample>,
}

/// Errors of the export.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("cannot write {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot encode {path}: {message}")]
    Encode { path: String, message: String },
    #[error("{0}")]
    Invalid(String),
}

pub fn io(path: &Path) -> impl Fn(std::io::Error) -> ExportError + '_ {
    move |source| ExportError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Days of each split.
#[derive(Clone, Debug, PartialEq)]
pub struct DaySplit {
    pub train: Vec<Date>,
    pub val: Vec<Date>,
    pub test: Vec<Date>,
}

/// The validation days among `days` (the non-held-out days, in order): a share `share`
/// of them, at least one when `share > 0`, never all; picked with a fixed seed. The one
/// rule `labels build` and the language model's training and evaluation share.
pub fn validation_days(mut days: Vec<String>, share: f64) -> Vec<String> {
    days.dedup();
    let wanted = (share * days.len() as f64).round() as usize;
    let n_val = wanted
        .max(usize::from(share > 0.0))
        .min(days.len().saturating_sub(1));
    let mut rng = Rng::seed_from_u64(0x006c_6c6d_7661);
    let mut val = Vec::new();
    for _ in 0..n_val {
        let i = rng.below(days.len() as u64) as usize;
        val.push(days.remove(i));
    }
    val.sort();
    val
}

/// The splits by day.
pub fn split_days(record: &Record, cfg: &Config) -> Result<DaySplit, ExportError> {
    let test = config_days(record, "heldout_days", &cfg.episodes.heldout_days)
        .map_err(|e| ExportError::Invalid(e.to_string()))?;
    let rest: Vec<String> = record
        .days()
        .iter()
        .filter(|d| !test.contains(d))
        .map(|d| d.to_string())
        .collect();
    let val_names = validation_days(rest, cfg.llm.validation_share);
    let (val, train): (Vec<Date>, Vec<Date>) = record
        .days()
        .iter()
        .copied()
        .filter(|d| !test.contains(d))
        .partition(|d| val_names.contains(&d.to_string()));
    Ok(DaySplit { train, val, test })
}

/// The held-out days of `cfg` (`[episodes] heldout_days`), checked against the record.
pub fn heldout_days(record: &Record, cfg: &Config) -> Result<Vec<String>, ExportError> {
    Ok(
        config_days(record, "heldout_days", &cfg.episodes.heldout_days)
            .map_err(|e| ExportError::Invalid(e.to_string()))?
            .iter()
            .map(|d| d.to_string())
            .collect(),
    )
}

/// `data` split into the states outside the days `heldout` and those on them, each in
/// the dataset's order; an error when nothing is left outside them.
pub fn split_off_heldout(
    data: &Dataset,
    heldout: &[String],
) -> Result<(Dataset, Dataset), ExportError> {
    let (fit, test) = data.split_off_days(heldout);
    if fit.samples.is_empty() {
        return Err(ExportError::Invalid(format!(
            "the record has no training states outside the held-out days {heldout:?}"
        )));
    }
    Ok((fit, test))
}

/// The record's states outside the held-out days (the kNN index, the language model's
/// training and validation) and the held-out ones: the one split every command uses.
pub fn split_dataset(record: &Record, cfg: &Config) -> Result<(Dataset, Dataset), ExportError> {
    let heldout = heldout_days(record, cfg)?;
    split_off_heldout(&Dataset::build(record, cfg), &heldout)
}

/// The record's states and their kNN labels: an index over the states outside the
/// held-out days labels those leave-one-out and the held-out states as new queries. The
/// labels are in the dataset's order; the index is returned for further queries.
pub fn build_labels(
    record: &Record,
    cfg: &Config,
) -> Result<(Dataset, KnnIndex, Vec<KnnLabel>), ExportError> {
    let heldout = heldout_days(record, cfg)?;
    let data = Dataset::build(record, cfg);
    let (fit, _) = split_off_heldout(&data, &heldout)?;
    let index = KnnIndex::build(&fit, &cfg.labels);
    // `split_off_days` keeps the order: the j-th non-held-out state is the index's j-th.
    let mut j = 0;
    let labels = data
        .samples
        .iter()
        .map(|s| {
            if heldout.contains(&s.date) {
                index.label(&s.step_features(), None)
            } else {
                j += 1;
                index.label(&s.step_features(), Some(j - 1))
            }
        })
        .collect();
    Ok((data, index, labels))
}

/// Read `labels.bin` back, checking the schema fingerprint.
pub fn read_label_file(path: &Path) -> Result<LabelFile, ExportError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    let (file, _): (LabelFile, usize) =
        bincode::serde::decode_from_slice(&bytes, bincode::config::standard()).map_err(|e| {
            ExportError::Invalid(format!(
                "{} is not an hvacrl labels file: {e}",
                path.display()
            ))
        })?;
    hvacrl_schema::check_fingerprint(file.schema_fingerprint)
        .map_err(|e| ExportError::Invalid(format!("{}: {e}", path.display())))?;
    Ok(file)
}
