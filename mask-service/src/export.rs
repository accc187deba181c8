//! `hvacrl labels build`: the fine-tuning dataset, written in the Alpaca layout that
//! LLaMA-Factory reads (`instruction`, `input`, `output`, with a `dataset_info.json`), so a
//! user with a GPU can fine-tune Llama-3-8B as the paper did, and in a compact binary form
//! for the project's own training.
//!
//! One split and one labelling, the same as `llm finetune`, `llm pretrain` and `llm eval`
//! use: the episode config's held-out days form `test`; of the remaining days a share
//! `[llm] validation_share` (at least one day when the share is above 0, never all) forms
//! `val`, picked by a fixed seed ([`validation_days`]); the rest `train`. The kNN index
//! holds only the non-held-out days: their states are labelled leave-one-out, the held-out
//! states against it, so no target draws on a held-out day's operator actions.

use std::io::Write;
use std::path::Path;

use hvacrl_config::Config;
use hvacrl_schema::layout::OBS_DIM;
use hvacrl_schema::{schema_fingerprint, Rng};
use hvacrl_sim::episode::config_days;
use hvacrl_sim::record::{Date, Record};
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, DatasetReport};
use crate::knn::{label_stats, KnnIndex, KnnLabel, LabelStats};
use crate::llm::corpus::Task;
use crate::llm::template::Template;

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

/// What `labels build` reports.
#[derive(Clone, Debug, Serialize)]
pub struct LabelsReport {
    pub train_samples: usize,
    pub val_samples: usize,
    pub test_samples: usize,
    pub train_days: Vec<String>,
    pub val_days: Vec<String>,
    pub test_days: Vec<String>,
    pub k: u32,
    pub tau: f64,
    /// The prompt template of the rows (`[llm] template`).
    pub template: String,
    /// The label statistics, flattened into the report (their `samples` is every state).
    #[serde(flatten)]
    pub stats: LabelStats,
    pub dataset: DatasetReport,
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

fn io(path: &Path) -> impl Fn(std::io::Error) -> ExportError + '_ {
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

/// Write `train.jsonl`, `val.jsonl`, `test.jsonl`, `dataset_info.json` and `labels.bin`
/// into `out`; return the report.
pub fn write_dataset(
    record: &Record,
    cfg: &Config,
    out: &Path,
) -> Result<LabelsReport, ExportError> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    let (data, _, labels) = build_labels(record, cfg)?;
    let DaySplit { train, val, test } = split_days(record, cfg)?;
    let split_of = |date: &str| -> Split {
        if test.iter().any(|d| d.to_string() == date) {
            Split::Test
        } else if val.iter().any(|d| d.to_string() == date) {
            Split::Val
        } else {
            Split::Train
        }
    };
    let template = Template::new(cfg.llm.template, Task::Mask, cfg.llm.prompt_steps as usize);
    let instr = template.instruction();
    let mut files = Vec::new();
    for name in ["train.jsonl", "val.jsonl", "test.jsonl"] {
        let p = out.join(name);
        let f = std::fs::File::create(&p).map_err(io(&p))?;
        files.push((p, std::io::BufWriter::new(f)));
    }
    let mut counts = [0usize; 3];
    let mut samples = Vec::with_capacity(data.samples.len());
    for (i, (s, label)) in data.samples.iter().zip(&labels).enumerate() {
        let window = data.window(i);
        let split = split_of(&s.date);
        let idx = split as usize;
        let action = crate::llm::corpus::logged_or_rule(&window, &s.action);
        let target = template.answer(&window, label.mask, action, true);
        let row = serde_json::json!({
            "instruction": instr,
            "input": template.input(&window),
            "output": target,
        });
        let (p, w) = &mut files[idx];
        writeln!(w, "{row}").map_err(io(p))?;
        counts[idx] += 1;
        debug_assert_eq!(window.len(), OBS_DIM);
        samples.push(LabelledSample {
            date: s.date.clone(),
            step: s.step,
            split,
            window: window.to_vec(),
            mask: label.mask.bits(),
            action: s.action,
        });
    }
    for (p, w) in &mut files {
        w.flush().map_err(io(p))?;
    }
    let info = serde_json::json!({
        "hvacrl_train": {"file_name": "train.jsonl", "columns": {"prompt": "instruction", "query": "input", "response": "output"}},
        "hvacrl_val": {"file_name": "val.jsonl", "columns": {"prompt": "instruction", "query": "input", "response": "output"}},
        "hvacrl_test": {"file_name": "test.jsonl", "columns": {"prompt": "instruction", "query": "input", "response": "output"}},
    });
    let p = out.join("dataset_info.json");
    std::fs::write(&p, serde_json::to_string_pretty(&info).unwrap_or_default()).map_err(io(&p))?;
    // Which template the rows follow, and the LLaMA-Factory template that rebuilds its
    // prompts from them, so a model fine-tuned on them is prompted alike at run time.
    let meta = serde_json::json!({
        "template": template.name.name(),
        "window_steps": template.steps,
        "llamafactory_template": template.llamafactory_template(),
        "note": match template.llamafactory_template() {
            Some(t) => format!("fine-tune with LLaMA-Factory's `template: {t}`; decode with `--template {}`", template.name.name()),
            None => "the compact template is the embedded model's (BOS, header, window, `=>`, answer, EOS); no LLaMA-Factory template reproduces it: export with `--template paper` for LLaMA-Factory".to_string(),
        },
    });
    let p = out.join("template.json");
    std::fs::write(&p, serde_json::to_string_pretty(&meta).unwrap_or_default()).map_err(io(&p))?;
    let p = out.join("labels.bin");
    let file = LabelFile {
        schema_fingerprint: schema_fingerprint(),
        samples,
    };
    let bytes = bincode::serde::encode_to_vec(&file, bincode::config::standard()).map_err(|e| {
        ExportError::Encode {
            path: p.display().to_string(),
            message: e.to_string(),
        }
    })?;
    std::fs::write(&p, bytes).map_err(io(&p))?;
    let names = |v: &[Date]| v.iter().map(|d| d.to_string()).collect::<Vec<_>>();
    Ok(LabelsReport {
        train_samples: counts[0],
        val_samples: counts[1],
        test_samples: counts[2],
        train_days: names(&train),
        val_days: names(&val),
        test_days: names(&test),
        k: cfg.labels.k,
        tau: cfg.labels.tau,
        template: template.name.name().to_string(),
        stats: label_stats(&data, &labels),
        dataset: data.report,
    })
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

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_sim::record::DataSource;

    #[test]
    fn dataset_files_are_complete_and_reload() {
        let mut cfg = Config::defaults();
        cfg.llm.template = hvacrl_config::PromptTemplateName::Paper;
        let record = Record::load(&DataSource::Embedded).unwrap();
        let dir = std::env::temp_dir().join(format!("hvacrl-labels-{}", std::process::id()));
        let r = write_dataset(&record, &cfg, &dir).unwrap();
        assert_eq!(
            r.train_samples + r.val_samples + r.test_samples,
            r.stats.samples
        );
        assert_eq!(r.test_days, cfg.episodes.heldout_days);
        assert!(!r.val_days.is_empty() && r.val_days.iter().all(|d| !r.train_days.contains(d)));
        // Every JSONL row has the Alpaca fields, and its output parses to the labelled mask.
        let file = read_label_file(&dir.join("labels.bin")).unwrap();
        assert_eq!(file.samples.len(), r.stats.samples);
        let train = std::fs::read_to_string(dir.join("train.jsonl")).unwrap();
        let train_samples: Vec<&LabelledSample> = file
            .samples
            .iter()
            .filter(|s| s.split == Split::Train)
            .collect();
        assert_eq!(train.lines().count(), train_samples.len());
        for (line, s) in train.lines().zip(&train_samples).step_by(97) {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            assert!(v["instruction"].as_str().unwrap().contains("FCU_7"));
            assert_eq!(v["input"].as_str().unwrap().lines().count(), 5);
            let parsed = crate::parse::parse_mask_output(v["output"].as_str().unwrap()).unwrap();
            assert_eq!(parsed.mask.bits(), s.mask);
        }
        // One labelling and one split with the language model's training and evaluation:
        // the index holds the non-held-out days only (held-out states are new queries, the
        // others leave-one-out), and the validation days are `validation_days`'.
        let data = Dataset::build(&record, &cfg);
        let (fit, test) = data.split_off_days(&cfg.episodes.heldout_days);
        let index = KnnIndex::build(&fit, &cfg.labels);
        let fit_days: Vec<String> = fit.samples.iter().map(|s| s.date.clone()).collect();
        assert_eq!(
            r.val_days,
            validation_days(fit_days, cfg.llm.validation_share)
        );
        let held: Vec<&LabelledSample> = file
            .samples
            .iter()
            .filter(|s| s.split == Split::Test)
            .collect();
        assert_eq!(held.len(), test.samples.len());
        for (s, t) in held.iter().zip(&test.samples) {
            assert_eq!(s.mask, index.label(&t.step_features(), None).mask.bits());
        }
        let kept: Vec<&LabelledSample> = file
            .samples
            .iter()
            .filter(|s| s.split != Split::Test)
            .collect();
        for (j, (s, f)) in kept.iter().zip(&fit.samples).enumerate().step_by(53) {
            assert_eq!(s.mask, index.label(&f.step_features(), Some(j)).mask.bits());
        }
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("dataset_info.json")).unwrap())
                .unwrap();
        assert_eq!(info["hvacrl_train"]["file_name"], "train.jsonl");
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("template.json")).unwrap())
                .unwrap();
        assert_eq!(meta["template"], "paper");
        assert_eq!(meta["llamafactory_template"], "llama3");
        assert_eq!(r.template, "paper");
        // The compact template's rows are the embedded model's prompt text.
        cfg.llm.template = hvacrl_config::PromptTemplateName::Compact;
        let r = write_dataset(&record, &cfg, &dir).unwrap();
        assert_eq!(r.template, "compact");
        let first = std::fs::read_to_string(dir.join("train.jsonl")).unwrap();
        let v: serde_json::Value = serde_json::from_str(first.lines().next().unwrap()).unwrap();
        assert_eq!(
            v["instruction"],
            crate::llm::corpus::Task::Mask.header().trim_end()
        );
        let input = v["input"].as_str().unwrap();
        // The window's lines, then the answer mark on its own line.
        assert_eq!(input.lines().count(), cfg.llm.prompt_steps as usize + 1);
        assert!(input.ends_with("\n=>"), "{input}");
        // A foreign file is refused.
        std::fs::write(dir.join("bad.bin"), b"not labels").unwrap();
        assert!(read_label_file(&dir.join("bad.bin")).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
