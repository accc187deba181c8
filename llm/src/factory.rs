//! Mask sources and language models built from the configuration: the one place that turns
//! `[mask_service]`, `[labels]` and `[llm]` (and the command line's model flags, as a
//! [`ModelChoice`]) into a [`MaskSource`].
//!
//! Every consumer that may be handed the language model goes through here: `hvacrl train`
//! (the masked learners' source, the direct-LLM baseline), `hvacrl mask-service`,
//! `hvacrl mask …`, `hvacrl llm …` and the benchmarks. The sources that need no language
//! model (the kNN source, the split it is built on, the cache, the fixed source) are
//! `hvacrl_mask::factory`'s.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use hvacrl_config::{Config, MaskSourceName, PromptTemplateName};
use hvacrl_mask::cache::{CacheError, CachedSource, MaskCache};
use hvacrl_mask::dataset::Dataset;
use hvacrl_mask::export::ExportError;
use hvacrl_mask::factory::{fixed_source, open_cache, split_dataset};
use hvacrl_mask::knn::KnnIndex;
use hvacrl_mask::planner_labels::PlannerSource;
use hvacrl_mask::source::{FullSource, KnnSource, MaskSource};
use hvacrl_schema::SchemaError;
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::record::Record;
use hvacrl_sim::SimError;

use crate::corpus::{record_states, Labelled, Task};
use crate::decode::{DecodeOptions, LlmModel};
use crate::embedded;
use crate::eval::EvalState;
use crate::lora;
use crate::model::{Llama, LlmError};
use crate::template::{PromptFormat, Template};
use crate::tokenizer::{ByteTokenizer, Tokenizer, VOCAB_SIZE};

/// Why a source or a model could not be built.
#[derive(Debug, thiserror::Error)]
pub enum FactoryError {
    /// The record could not be split into training and held-out states.
    #[error(transparent)]
    Export(#[from] ExportError),
    /// The day library could not be built from the record.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The language model failed (an embedded model, a prompt format, decoding setup).
    #[error(transparent)]
    Llm(#[from] LlmError),
    /// A base model directory could not be loaded.
    #[error("loading the base model from {}", dir.display())]
    LoadBase {
        dir: PathBuf,
        #[source]
        source: LlmError,
    },
    /// A LoRA adapter directory could not be loaded.
    #[error("loading the LoRA adapter from {}", dir.display())]
    LoadAdapter {
        dir: PathBuf,
        #[source]
        source: LlmError,
    },
    /// A file or directory could not be read or written.
    #[error("{what} {}", path.display())]
    Io {
        /// "reading", "writing".
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An adapter's `hvacrl_format.json` is not JSON.
    #[error("{} is not JSON", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// An adapter is decoded with another template than it was fine-tuned with.
    #[error(
        "the adapter {} was fine-tuned with template {trained} ({trained_steps} window steps); \
         decoding asked for template {asked} ({asked_steps} steps): pass --template {trained} \
         (and the same [llm] prompt_steps)",
        dir.display()
    )]
    AdapterTemplate {
        dir: PathBuf,
        trained: String,
        /// As recorded (JSON text: a number, or `null`).
        trained_steps: String,
        asked: &'static str,
        asked_steps: usize,
    },
    /// An adapter is decoded with another tokenizer than it was fine-tuned with.
    #[error(
        "the adapter {} was fine-tuned with another tokenizer ({trained_vocab} tokens, \
         fingerprint {trained_fingerprint}) than the one given ({vocab} tokens, fingerprint \
         {fingerprint}): pass the tokenizer it was trained with (--tokenizer)",
        dir.display()
    )]
    AdapterTokenizer {
        dir: PathBuf,
        /// As recorded (JSON text).
        trained_vocab: String,
        trained_fingerprint: String,
        vocab: usize,
        fingerprint: String,
    },
    /// A base with a real vocabulary and no tokenizer to read it with.
    #[error(
        "the base has {vocab} embedding rows and no tokenizer.json beside its config.json: \
         pass its tokenizer with --tokenizer <tokenizer.json> (or set [llm] tokenizer)"
    )]
    NoTokenizer { vocab: usize },
    /// A `tokenizer.json` could not be loaded (or this build cannot read one).
    #[error("{0}")]
    Tokenizer(String),
    /// The mask cache file could not be used.
    #[error(transparent)]
    Cache(#[from] CacheError),
    /// `[mask_service] fixed_zone_sets` is not a valid mask.
    #[error(transparent)]
    Mask(#[from] SchemaError),
    /// The planner's labels could not be made or read.
    #[error(transparent)]
    PlannerLabels(#[from] hvacrl_mask::planner_labels::PlannerLabelError),
}

/// Result of the factory's functions.
pub type Result<T> = std::result::Result<T, FactoryError>;

fn read_error(path: &Path) -> impl FnOnce(std::io::Error) -> FactoryError + '_ {
    move |source| FactoryError::Io {
        what: "reading",
        path: path.to_path_buf(),
        source,
    }
}

/// A mask source built from config.
pub struct BuiltSource {
    /// The source the service (or trainer) calls.
    pub source: Arc<dyn MaskSource>,
    /// What it is (`[mask_service] source`).
    pub name: MaskSourceName,
    /// The cache, for `cache+llm`.
    pub cache: Option<Arc<MaskCache>>,
}

/// The source `[mask_service] source` names (`knn` and `planner` are built over the
/// training days by `knn` and `planner`); the language model is the one `lm` and `[llm]`
/// name.
pub fn build_source<E>(
    cfg: &Config,
    knn: impl FnOnce() -> std::result::Result<KnnSource, E>,
    planner: impl FnOnce() -> std::result::Result<PlannerSource, E>,
    cache_file: Option<&Path>,
    lm: &ModelChoice,
) -> std::result::Result<BuiltSource, E>
where
    E: From<FactoryError>,
{
    let ms = &cfg.mask_service;
    let (source, cache): (Arc<dyn MaskSource>, _) = match ms.source {
        MaskSourceName::Knn => (Arc::new(knn()?), None),
        MaskSourceName::Llm => (Arc::new(lm.build(cfg, Task::Mask)?.lm), None),
        MaskSourceName::CacheLlm => {
            let model: Arc<dyn MaskSource> = Arc::new(lm.build(cfg, Task::Mask)?.lm);
            let cache =
                open_cache(cfg, cache_file, model.model_version()).map_err(FactoryError::from)?;
            (
                Arc::new(CachedSource::new(model, cache.clone())),
                Some(cache),
            )
        }
        MaskSourceName::Planner => (Arc::new(planner()?), None),
        MaskSourceName::Full => (Arc::new(FullSource), None),
        MaskSourceName::Fixed => (
            Arc::new(fixed_source(cfg).map_err(FactoryError::from)?),
            None,
        ),
    };
    Ok(BuiltSource {
        source,
        name: ms.source,
        cache,
    })
}

// ---------------------------------------------------------------------------------------
// The language model

/// Which language model answers: the base, the adapter, the tokenizer and the template
/// named on the command line; each one not named comes from `[llm]`, else the embedded
/// model's.
#[derive(Clone, Debug, Default)]
pub struct ModelChoice {
    /// Base model directory (Hugging Face layout).
    pub base: Option<PathBuf>,
    /// LoRA adapter directory (PEFT layout).
    pub adapter: Option<PathBuf>,
    /// A Hugging Face tokenizer.json.
    pub tokenizer: Option<PathBuf>,
    /// Prompt template.
    pub template: Option<PromptTemplateName>,
}

impl ModelChoice {
    /// The template this choice and the config name.
    pub fn template(&self, cfg: &Config) -> PromptTemplateName {
        self.template.unwrap_or(cfg.llm.template)
    }

    /// The base directory: the choice's, else `[llm] base` (None: the embedded base).
    pub fn base(&self, cfg: &Config) -> Option<PathBuf> {
        let configured = (!cfg.llm.base.is_empty()).then(|| PathBuf::from(&cfg.llm.base));
        self.base.clone().or(configured)
    }

    /// The adapter directory for `task`: the choice's, else `[llm] mask_adapter` /
    /// `direct_adapter`.
    pub fn adapter(&self, cfg: &Config, task: Task) -> Option<PathBuf> {
        let key = match task {
            Task::Mask => &cfg.llm.mask_adapter,
            Task::Direct => &cfg.llm.direct_adapter,
        };
        let configured = (!key.is_empty()).then(|| PathBuf::from(key));
        self.adapter.clone().or(configured)
    }

    /// True when nothing but the embedded model and its format is asked for.
    fn is_embedded(&self, cfg: &Config, task: Task) -> bool {
        self.base(cfg).is_none()
            && self.adapter(cfg, task).is_none()
            && self.tokenizer.is_none()
            && cfg.llm.tokenizer.is_empty()
            && self.template(cfg) == PromptTemplateName::Compact
    }

    /// The model ready to decode `task`, its parameter count, and where its tokenizer came
    /// from.
    pub fn build(&self, cfg: &Config, task: Task) -> Result<BuiltLm> {
        let opts = decode_options(cfg);
        if self.is_embedded(cfg, task) {
            let lm = embedded::llm(task, opts)?;
            return Ok(BuiltLm {
                lm,
                parameters: embedded::base()?.cfg.parameters(),
                tokenizer: "the embedded byte vocabulary".into(),
            });
        }
        let (base, adapter) = (self.base(cfg), self.adapter(cfg, task));
        let model = load_model(base.as_deref(), adapter.as_deref(), task)?;
        let (tok, source) = resolve_tokenizer(
            cfg,
            self.tokenizer.as_deref(),
            base.as_deref(),
            model.cfg.vocab_size,
        )?;
        let template = Template::new(self.template(cfg), task, cfg.llm.prompt_steps as usize);
        if let Some(dir) = &adapter {
            check_adapter_format(dir, &template, tok.as_ref())?;
        }
        let format = PromptFormat::new(template, tok)?;
        let version = match (&base, &adapter) {
            (None, None) => embedded::weights_checksum(task),
            // another adapter on the embedded base
            (None, Some(_)) => {
                embedded::base_checksum() ^ weights_checksum(None, adapter.as_deref())?
            }
            _ => weights_checksum(base.as_deref(), adapter.as_deref())?,
        };
        let lm = LlmModel::with_format(&model, format, opts)?.with_version(version);
        Ok(BuiltLm {
            lm,
            parameters: model.cfg.parameters(),
            tokenizer: source,
        })
    }
}

/// A language model built from a [`ModelChoice`].
pub struct BuiltLm {
    pub lm: LlmModel,
    pub parameters: usize,
    /// Where the tokenizer came from, for messages.
    pub tokenizer: String,
}

/// The language model `[llm]` configures for `task` (the embedded one by default): what
/// every command without model flags decodes with.
pub fn configured_llm(cfg: &Config, task: Task) -> Result<LlmModel> {
    Ok(ModelChoice::default().build(cfg, task)?.lm)
}

/// Decoding settings from the config.
pub fn decode_options(cfg: &Config) -> DecodeOptions {
    DecodeOptions {
        analysis: (!cfg.llm.skip_analysis).then_some(cfg.llm.max_analysis_bytes as usize),
        prompt_steps: cfg.llm.prompt_steps as usize,
        max_batch: 128,
    }
}

/// The base (embedded when `base` is None) with the task's adapter.
pub fn load_model(base: Option<&Path>, adapter: Option<&Path>, task: Task) -> Result<Llama> {
    let mut m = match base {
        None if adapter.is_none() => return Ok(embedded::model(task)?),
        None => embedded::base()?,
        Some(dir) => Llama::load_dir(dir).map_err(|source| FactoryError::LoadBase {
            dir: dir.to_path_buf(),
            source,
        })?,
    };
    if let Some(dir) = adapter {
        lora::load(&mut m, dir).map_err(|source| FactoryError::LoadAdapter {
            dir: dir.to_path_buf(),
            source,
        })?;
    }
    Ok(m)
}

/// The tokenizer for a base with `vocab` embedding rows: `explicit`, else `[llm]
/// tokenizer`, else `<base>/tokenizer.json`, else the byte vocabulary (only for a base of
/// its size: a real vocabulary without its tokenizer is refused, naming the flag).
pub fn resolve_tokenizer(
    cfg: &Config,
    explicit: Option<&Path>,
    base: Option<&Path>,
    vocab: usize,
) -> Result<(Arc<dyn Tokenizer>, String)> {
    let configured = (!cfg.llm.tokenizer.is_empty()).then(|| PathBuf::from(&cfg.llm.tokenizer));
    let beside = base
        .map(|b| b.join("tokenizer.json"))
        .filter(|p| p.is_file());
    let path = explicit.map(Path::to_path_buf).or(configured).or(beside);
    match path {
        Some(p) => Ok((hf_tokenizer(&p)?, p.display().to_string())),
        None if vocab == VOCAB_SIZE => Ok((
            Arc::new(ByteTokenizer),
            "the embedded byte vocabulary".into(),
        )),
        None => Err(FactoryError::NoTokenizer { vocab }),
    }
}

#[cfg(feature = "hf-tokenizer")]
fn hf_tokenizer(path: &Path) -> Result<Arc<dyn Tokenizer>> {
    let t = crate::tokenizer::HfTokenizer::from_file(path)
        .map_err(|e| FactoryError::Tokenizer(e.to_string()))?;
    Ok(Arc::new(t))
}

#[cfg(not(feature = "hf-tokenizer"))]
fn hf_tokenizer(path: &Path) -> Result<Arc<dyn Tokenizer>> {
    Err(FactoryError::Tokenizer(format!(
        "cannot load the tokenizer {}: this build of hvacrl-mask has no `hf-tokenizer` feature",
        path.display()
    )))
}

/// What `llm finetune` records beside an adapter: the template and tokenizer it was
/// trained with, so that decoding it with another is refused instead of answering badly.
pub const ADAPTER_FORMAT_FILE: &str = "hvacrl_format.json";

/// Write `dir`'s [`ADAPTER_FORMAT_FILE`].
pub fn write_adapter_format(dir: &Path, template: &Template, tok: &dyn Tokenizer) -> Result<()> {
    let v = serde_json::json!({
        "template": template.name.name(),
        "task": template.task.name(),
        "window_steps": template.steps,
        "tokenizer_fingerprint": format!("{:016x}", tok.fingerprint()),
        "tokenizer_vocab_size": tok.vocab_size(),
    });
    let p = dir.join(ADAPTER_FORMAT_FILE);
    let text = serde_json::to_string_pretty(&v).map_err(|source| FactoryError::Json {
        path: p.clone(),
        source,
    })? + "\n";
    std::fs::write(&p, text).map_err(|source| FactoryError::Io {
        what: "writing",
        path: p.clone(),
        source,
    })
}

/// Refuse to decode an adapter with a template or tokenizer other than the ones
/// `llm finetune` trained it with (adapters without the record, e.g. from LLaMA-Factory,
/// pass: the user names their template).
pub fn check_adapter_format(dir: &Path, template: &Template, tok: &dyn Tokenizer) -> Result<()> {
    let p = dir.join(ADAPTER_FORMAT_FILE);
    let Ok(text) = std::fs::read_to_string(&p) else {
        return Ok(());
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|source| FactoryError::Json {
            path: p.clone(),
            source,
        })?;
    let trained = v["template"].as_str().unwrap_or("?");
    if trained != template.name.name() || v["window_steps"].as_u64() != Some(template.steps as u64)
    {
        return Err(FactoryError::AdapterTemplate {
            dir: dir.to_path_buf(),
            trained: trained.to_string(),
            trained_steps: v["window_steps"].to_string(),
            asked: template.name.name(),
            asked_steps: template.steps,
        });
    }
    let fp = format!("{:016x}", tok.fingerprint());
    if v["tokenizer_fingerprint"].as_str() != Some(fp.as_str()) {
        return Err(FactoryError::AdapterTokenizer {
            dir: dir.to_path_buf(),
            trained_vocab: v["tokenizer_vocab_size"].to_string(),
            trained_fingerprint: v["tokenizer_fingerprint"].to_string(),
            vocab: tok.vocab_size(),
            fingerprint: fp,
        });
    }
    Ok(())
}

/// A checksum of a base's and an adapter's weight files (the cache's model version): every
/// byte of files up to 1 GiB; for larger ones their length, first and last 16 MiB and 64
/// evenly spaced 1 MiB blocks (an 8B model is 16 GB).
pub fn weights_checksum(base: Option<&Path>, adapter: Option<&Path>) -> Result<u64> {
    use std::io::{Read, Seek, SeekFrom};
    let mut h = 0u64;
    for (i, dir) in [base, adapter].into_iter().enumerate() {
        let Some(dir) = dir else {
            continue;
        };
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(read_error(dir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|x| x == "safetensors")
                    || p.file_name()
                        .is_some_and(|n| n == "config.json" || n == "adapter_config.json")
            })
            .collect();
        files.sort();
        for f in files {
            let mut file = std::fs::File::open(&f).map_err(read_error(&f))?;
            let len = file.metadata().map_err(read_error(&f))?.len();
            let mut bytes = Vec::new();
            if len <= 1 << 30 {
                file.read_to_end(&mut bytes).map_err(read_error(&f))?;
            } else {
                bytes.extend_from_slice(&len.to_le_bytes());
                let mut take = |at: u64, n: u64| -> std::io::Result<()> {
                    file.seek(SeekFrom::Start(at))?;
                    let start = bytes.len();
                    bytes.resize(start + n as usize, 0);
                    file.read_exact(&mut bytes[start..])
                };
                let mut sample = || -> std::io::Result<()> {
                    take(0, 16 << 20)?;
                    take(len - (16 << 20), 16 << 20)?;
                    for k in 0..64 {
                        take(len / 64 * k, 1 << 20)?;
                    }
                    Ok(())
                };
                sample().map_err(read_error(&f))?;
            }
            h ^= hvacrl_schema::checksum_words(&bytes).rotate_left(i as u32 + 1);
            h = h.rotate_left(7);
        }
    }
    Ok(h)
}

// ---------------------------------------------------------------------------------------
// The language model's data

/// The record split the language model trains and is evaluated on.
pub struct LlmData {
    pub cfg: Config,
    pub library: Arc<DayLibrary>,
    /// kNN over the non-held-out days (the index `hvacrl train` uses).
    pub index: KnnIndex,
    pub train: Vec<Labelled>,
    pub val: Vec<Labelled>,
    /// The held-out days' states, with their kNN labels and logged actions.
    pub test: Vec<Labelled>,
    /// Held-out days' raw dataset (logged actions with unknowns).
    pub test_data: Dataset,
    pub val_days: Vec<String>,
    /// The logged levels (None = unknown) of `train` and `val`, in order.
    pub train_logged: Vec<[Option<u8>; 7]>,
    pub val_logged: Vec<[Option<u8>; 7]>,
}

impl LlmData {
    /// The split of `record` under `cfg`: training and validation days (by day, the rule
    /// `labels build` exports with), and the held-out days.
    pub fn new(cfg: Config, record: &Record) -> Result<LlmData> {
        let library = Arc::new(DayLibrary::build(record, &cfg)?);
        let (fit, test_data) = split_dataset(&cfg, record)?;
        let index = KnnIndex::build(&fit, &cfg.labels);
        let all = record_states(&fit, &index, true);
        // validation: a share of the non-held-out days (by day, so neighbouring 5-minute
        // states do not sit on both sides), the rule `labels build` exports with
        let days: Vec<String> = fit.samples.iter().map(|s| s.date.clone()).collect();
        let val_days = hvacrl_mask::export::validation_days(days, cfg.llm.validation_share);
        let (mut train, mut val) = (Vec::new(), Vec::new());
        let (mut train_logged, mut val_logged) = (Vec::new(), Vec::new());
        for (s, l) in fit.samples.iter().zip(all) {
            if val_days.contains(&s.date) {
                val.push(l);
                val_logged.push(s.action);
            } else {
                train.push(l);
                train_logged.push(s.action);
            }
        }
        let test = record_states(&test_data, &index, false);
        Ok(LlmData {
            cfg,
            library,
            index,
            train,
            val,
            test,
            test_data,
            val_days,
            train_logged,
            val_logged,
        })
    }

    /// The training and validation states replaced by the planner's labelled states of
    /// the training days (`[planner_labels]`: its file, else labelled now), each with the
    /// mask the `planner` source answers it from its nearest other states and the
    /// planner's action; validation by day under the same rule. The held-out states stay.
    pub fn with_planner_labels(mut self) -> Result<LlmData> {
        let labels = hvacrl_mask::factory::planner_labels(&self.cfg, &self.library, &|| {})?;
        let masks = crate::export::planner_targets(&labels, &self.cfg);
        let val_days = hvacrl_mask::export::validation_days(
            labels.header.days.clone(),
            self.cfg.llm.validation_share,
        );
        let (mut train, mut val) = (Vec::new(), Vec::new());
        let (mut train_logged, mut val_logged) = (Vec::new(), Vec::new());
        for (s, mask) in labels.states.iter().zip(masks) {
            let l = Labelled {
                obs: s.obs(),
                mask,
                action: hvacrl_schema::JointAction::from_levels(s.action)?,
            };
            if val_days.contains(&s.date) {
                val.push(l);
                val_logged.push(s.action.map(Some));
            } else {
                train.push(l);
                train_logged.push(s.action.map(Some));
            }
        }
        self.train = train;
        self.val = val;
        self.train_logged = train_logged;
        self.val_logged = val_logged;
        self.val_days = val_days;
        Ok(self)
    }

    /// The held-out states for `llm eval`.
    pub fn eval_states(&self) -> Vec<EvalState> {
        self.test
            .iter()
            .zip(&self.test_data.samples)
            .map(|(l, s)| EvalState {
                obs: l.obs,
                knn: l.mask,
                logged: s.action,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::from_layers(true, &[]).expect("the shipped defaults load")
    }

    #[test]
    fn a_real_vocabulary_without_a_tokenizer_is_refused_naming_the_flag() {
        let e = resolve_tokenizer(&cfg(), None, None, 32_000)
            .err()
            .expect("refused");
        let m = e.to_string();
        assert!(m.contains("32000 embedding rows"), "{m}");
        assert!(m.contains("--tokenizer"), "{m}");
        let (t, source) =
            resolve_tokenizer(&cfg(), None, None, VOCAB_SIZE).expect("the byte vocabulary");
        assert_eq!(t.vocab_size(), VOCAB_SIZE);
        assert_eq!(source, "the embedded byte vocabulary");
    }

    #[test]
    fn an_adapter_is_decoded_only_with_its_own_template_and_tokenizer() {
        let dir = std::env::temp_dir().join(format!("hvacrl-factory-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let compact = Template::new(PromptTemplateName::Compact, Task::Mask, 1);
        let paper = Template::new(PromptTemplateName::Paper, Task::Mask, 5);
        // No record: anything passes (an adapter from elsewhere).
        check_adapter_format(&dir, &paper, &ByteTokenizer).expect("no record, no check");
        write_adapter_format(&dir, &compact, &ByteTokenizer).expect("written");
        check_adapter_format(&dir, &compact, &ByteTokenizer).expect("its own format");
        let e = check_adapter_format(&dir, &paper, &ByteTokenizer)
            .expect_err("another template is refused");
        assert!(matches!(e, FactoryError::AdapterTemplate { .. }), "{e}");
        assert!(e.to_string().contains("pass --template compact"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_fixed_source_refuses_an_empty_zone_by_name() {
        let mut c = cfg();
        c.mask_service.source = MaskSourceName::Fixed;
        c.mask_service.fixed_zone_sets = vec![0b1111, 0, 0b1111, 0b1111, 0b1111, 0b1111, 0b1111];
        let r = build_source::<FactoryError>(
            &c,
            || unreachable!("kNN is not asked for"),
            || unreachable!("the planner is not asked for"),
            None,
            &ModelChoice::default(),
        );
        let e = r.err().expect("an empty zone set is refused");
        assert!(matches!(e, FactoryError::Mask(_)), "{e}");
    }
}
