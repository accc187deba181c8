//! `hvacrl labels build`: the fine-tuning dataset, written in the Alpaca layout that
//! LLaMA-Factory reads (`instruction`, `input`, `output`, with a `dataset_info.json`), so a
//! user with a GPU can fine-tune Llama-3-8B as the paper did, and in a compact binary form
//! for the project's own training (`labels.bin`, [`hvacrl_mask::export::LabelFile`]).
//!
//! The split and the labels are `hvacrl_mask::export`'s, the ones every command uses.

use std::io::Write;
use std::path::Path;

use hvacrl_config::Config;
use hvacrl_mask::dataset::DatasetReport;
use hvacrl_mask::export::{
    build_labels, io, split_days, validation_days, DaySplit, ExportError, LabelFile,
    LabelledSample, Split,
};
use hvacrl_mask::knn::{label_stats, LabelStats};
use hvacrl_mask::planner_labels::{PlannerLabels, PlannerSource};
use hvacrl_schema::layout::OBS_DIM;
use hvacrl_schema::schema_fingerprint;
use hvacrl_schema::Mask;
use hvacrl_sim::record::{Date, Record};
use serde::Serialize;

use crate::corpus::Task;
use crate::template::Template;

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
    let mut rows = RowWriter::create(out, &template, data.samples.len())?;
    for (i, (s, label)) in data.samples.iter().zip(&labels).enumerate() {
        let window = data.window(i);
        let action = crate::corpus::logged_or_rule(&window, &s.action);
        let at = (s.date.as_str(), s.step, split_of(&s.date));
        rows.push(at, &window, label.mask, action, s.action)?;
    }
    let counts = rows.finish(out)?;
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

/// The rows of a fine-tuning dataset as they are written: one Alpaca row per state into
/// `train.jsonl`, `val.jsonl` or `test.jsonl` by its split, and the same state kept for
/// `labels.bin`; [`RowWriter::finish`] flushes them and writes the metadata and the
/// binary file beside them.
struct RowWriter<'t> {
    template: &'t Template,
    instruction: String,
    files: Vec<(std::path::PathBuf, std::io::BufWriter<std::fs::File>)>,
    counts: [usize; 3],
    samples: Vec<LabelledSample>,
}

impl<'t> RowWriter<'t> {
    fn create(out: &Path, template: &'t Template, capacity: usize) -> Result<Self, ExportError> {
        let mut files = Vec::new();
        for name in ["train.jsonl", "val.jsonl", "test.jsonl"] {
            let p = out.join(name);
            let f = std::fs::File::create(&p).map_err(io(&p))?;
            files.push((p, std::io::BufWriter::new(f)));
        }
        Ok(RowWriter {
            template,
            instruction: template.instruction(),
            files,
            counts: [0; 3],
            samples: Vec::with_capacity(capacity),
        })
    }

    /// One state at (date, step, split): its window, its target mask, the action the
    /// answer's analysis names, and the action stored in `labels.bin`.
    fn push(
        &mut self,
        (date, step, split): (&str, u32, Split),
        window: &hvacrl_schema::layout::ObsWindow,
        mask: Mask,
        action: hvacrl_schema::JointAction,
        stored_action: [Option<u8>; 7],
    ) -> Result<(), ExportError> {
        let idx = split as usize;
        let row = serde_json::json!({
            "instruction": self.instruction,
            "input": self.template.input(window),
            "output": self.template.answer(window, mask, action, true),
        });
        let (p, w) = &mut self.files[idx];
        writeln!(w, "{row}").map_err(io(p))?;
        self.counts[idx] += 1;
        debug_assert_eq!(window.len(), OBS_DIM);
        self.samples.push(LabelledSample {
            date: date.to_string(),
            step,
            split,
            window: window.to_vec(),
            mask: mask.bits(),
            action: stored_action,
        });
        Ok(())
    }

    /// Flush the rows, write `dataset_info.json`, `template.json` and `labels.bin`; the
    /// rows per split (train, val, test).
    fn finish(mut self, out: &Path) -> Result<[usize; 3], ExportError> {
        for (p, w) in &mut self.files {
            w.flush().map_err(io(p))?;
        }
        write_meta(out, self.template)?;
        write_label_file(out, self.samples)?;
        Ok(self.counts)
    }
}

/// `dataset_info.json` (LLaMA-Factory's) and `template.json`: which template the rows
/// follow, and the LLaMA-Factory template that rebuilds its prompts from them, so a model
/// fine-tuned on them is prompted alike at run time.
fn write_meta(out: &Path, template: &Template) -> Result<(), ExportError> {
    let info = serde_json::json!({
        "hvacrl_train": {"file_name": "train.jsonl", "columns": {"prompt": "instruction", "query": "input", "response": "output"}},
        "hvacrl_val": {"file_name": "val.jsonl", "columns": {"prompt": "instruction", "query": "input", "response": "output"}},
        "hvacrl_test": {"file_name": "test.jsonl", "columns": {"prompt": "instruction", "query": "input", "response": "output"}},
    });
    let p = out.join("dataset_info.json");
    std::fs::write(&p, serde_json::to_string_pretty(&info).unwrap_or_default()).map_err(io(&p))?;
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
    std::fs::write(&p, serde_json::to_string_pretty(&meta).unwrap_or_default()).map_err(io(&p))
}

/// `labels.bin`: the samples with the schema fingerprint.
fn write_label_file(out: &Path, samples: Vec<LabelledSample>) -> Result<(), ExportError> {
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
    std::fs::write(&p, bytes).map_err(io(&p))
}

/// The planner source's leave-one-out masks of `labels`' states (the fine-tuning targets).
pub fn planner_targets(labels: &PlannerLabels, cfg: &Config) -> Vec<Mask> {
    PlannerSource::new(labels, cfg).leave_one_out(labels)
}

/// What `labels build --from planner` reports.
#[derive(Clone, Debug, Serialize)]
pub struct PlannerLabelsReport {
    pub train_samples: usize,
    pub val_samples: usize,
    pub train_days: Vec<String>,
    pub val_days: Vec<String>,
    pub margin: f64,
    pub planner: String,
    pub template: String,
    /// Mean allowed levels per FCU of the targets.
    pub mean_set_size: [f64; 7],
    /// The targets' joint share: mean, max, min.
    pub mean_remaining_share: f64,
    pub max_remaining_share: f64,
    pub min_remaining_share: f64,
}

/// The fine-tuning dataset of planner labels, in the layout of [`write_dataset`]
/// (`train.jsonl`, `val.jsonl` and an empty `test.jsonl`: the labels hold training days
/// only; `dataset_info.json`, `template.json`, `labels.bin`), the validation days by the
/// rule every command shares. Each state's target is what the `planner` source answers
/// it from its nearest other states ([`PlannerSource::leave_one_out`], at
/// `[planner_labels] margin`, `k`, `tau`), as the kNN dataset's targets are. The label
/// file itself is written beside them by the caller.
pub fn write_planner_dataset(
    labels: &PlannerLabels,
    cfg: &Config,
    out: &Path,
) -> Result<PlannerLabelsReport, ExportError> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    let margin = cfg.planner_labels.margin;
    let masks = planner_targets(labels, cfg);
    let val_days = validation_days(labels.header.days.clone(), cfg.llm.validation_share);
    let template = Template::new(cfg.llm.template, Task::Mask, cfg.llm.prompt_steps as usize);
    let mut rows = RowWriter::create(out, &template, labels.states.len())?;
    let mut sizes = [0f64; 7];
    let (mut sum, mut max, mut min) = (0f64, 0f64, 1f64);
    for (s, &mask) in labels.states.iter().zip(&masks) {
        let split = if val_days.contains(&s.date) {
            Split::Val
        } else {
            Split::Train
        };
        let action = hvacrl_schema::JointAction::from_levels(s.action)
            .map_err(|e| ExportError::Invalid(format!("{} step {}: {e}", s.date, s.step)))?;
        rows.push(
            (s.date.as_str(), s.step, split),
            &s.obs(),
            mask,
            action,
            s.action.map(Some),
        )?;
        for (z, size) in sizes.iter_mut().enumerate() {
            *size += mask.zone_set(z).count_ones() as f64;
        }
        let share = mask.remaining_share();
        sum += share;
        max = max.max(share);
        min = min.min(share);
    }
    let counts = rows.finish(out)?;
    let n = labels.states.len().max(1) as f64;
    let train_days = labels
        .header
        .days
        .iter()
        .filter(|d| !val_days.contains(d))
        .cloned()
        .collect();
    Ok(PlannerLabelsReport {
        train_samples: counts[0],
        val_samples: counts[1],
        train_days,
        val_days,
        margin,
        planner: labels.header.planner.name().to_string(),
        template: template.name.name().to_string(),
        mean_set_size: sizes.map(|x| x / n),
        mean_remaining_share: sum / n,
        max_remaining_share: max,
        min_remaining_share: if labels.states.is_empty() { 0.0 } else { min },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_mask::dataset::Dataset;
    use hvacrl_mask::export::{read_label_file, validation_days};
    use hvacrl_mask::knn::KnnIndex;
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
            let parsed = hvacrl_mask::parse_mask_output(v["output"].as_str().unwrap()).unwrap();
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
            crate::corpus::Task::Mask.header().trim_end()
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
