//! A byte-level BPE vocabulary of Llama 3's shape (`tools/bpe_tokenizer.py`: Llama 3's
//! pre-tokenizer and chat tokens, 2,048 tokens trained on a `labels build --template
//! paper` export) under the `paper` template: hvacrl's prompt and answer ids are the ones
//! LLaMA-Factory 0.9.5's `llama3` template gives the exported rows (computed with the
//! `tokenizers` library by the script, `llamafactory_rows.json`), and a random Llama over
//! that vocabulary decodes valid masks and actions through the grammar's vocabulary scan.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use hvacrl_config::{Config, PromptTemplateName};
use hvacrl_llm::corpus::Task;
use hvacrl_llm::decode::{DecodeOptions, LlmModel};
use hvacrl_llm::template::{PromptFormat, Template};
use hvacrl_llm::tokenizer::{HfTokenizer, Tokenizer};
use hvacrl_llm::{Llama, LlamaConfig};
use hvacrl_mask::dataset::Dataset;
use hvacrl_mask::{parse_action_output, parse_mask_output};
use hvacrl_schema::layout::ObsWindow;
use hvacrl_sim::record::{DataSource, Record};
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bpe")
}

fn tokenizer() -> Arc<dyn Tokenizer> {
    Arc::new(HfTokenizer::from_file(fixtures().join("tokenizer.json")).expect("tokenizer.json"))
}

fn ids(v: &Value) -> Vec<u32> {
    v.as_array()
        .expect("an id list")
        .iter()
        .map(|x| x.as_u64().expect("an id") as u32)
        .collect()
}

fn windows() -> Vec<ObsWindow> {
    let cfg = Config::defaults();
    let record = Record::load(&DataSource::Embedded).expect("the embedded record");
    let data = Dataset::build(&record, &cfg);
    (0..data.samples.len()).map(|i| data.window(i)).collect()
}

#[test]
fn the_paper_template_gives_the_ids_llamafactory_gives_the_export() {
    let text = std::fs::read_to_string(fixtures().join("llamafactory_rows.json")).unwrap();
    let fixture: Value = serde_json::from_str(&text).unwrap();
    let rows = fixture["rows"].as_array().unwrap();
    assert!(rows.len() >= 4);
    let template = Template::new(PromptTemplateName::Paper, Task::Mask, 1);
    let format = PromptFormat::new(template, tokenizer()).unwrap();
    let all = windows();
    for (k, row) in rows.iter().enumerate() {
        assert_eq!(
            row["instruction"].as_str().unwrap(),
            template.instruction(),
            "row {k}"
        );
        // The row's state: the recorded window whose input text is the row's.
        let input = row["input"].as_str().unwrap();
        let w = all
            .iter()
            .find(|w| template.input(w) == input)
            .unwrap_or_else(|| panic!("row {k}: no recorded state has the input {input:?}"));
        let mut prompt = format.prefix_tokens();
        prompt.extend(format.query_tokens(w));
        assert_eq!(prompt, ids(&row["prompt_ids"]), "row {k}: prompt ids");
        assert_eq!(
            format.answer_tokens(row["output"].as_str().unwrap()),
            ids(&row["answer_ids"]),
            "row {k}: answer ids"
        );
    }
    // Real text tokens, not bytes: the BPE merges shorten the prompt well below its bytes.
    let p = ids(&rows[0]["prompt_ids"]).len();
    let bytes = rows[0]["instruction"].as_str().unwrap().len() + input_len(&rows[0]);
    assert!(p * 2 < bytes, "{p} tokens for {bytes} bytes");
}

fn input_len(row: &Value) -> usize {
    row["input"].as_str().unwrap().len()
}

#[test]
fn a_random_llama_over_the_bpe_vocabulary_decodes_valid_answers_under_the_paper_template() {
    let tok = tokenizer();
    let mut cfg = LlamaConfig::embedded(tok.vocab_size());
    cfg.hidden_size = 32;
    cfg.intermediate_size = 64;
    cfg.num_hidden_layers = 1;
    cfg.num_attention_heads = 2;
    cfg.num_key_value_heads = Some(1);
    let (model, _) = Llama::init(cfg, 7).unwrap();
    let all = windows();
    let batch: Vec<ObsWindow> = all.iter().step_by(97).take(6).copied().collect();
    for analysis in [None, Some(48)] {
        let opts = DecodeOptions {
            analysis,
            prompt_steps: 1,
            max_batch: 4,
        };
        let f = PromptFormat::new(
            Template::new(PromptTemplateName::Paper, Task::Mask, 1),
            tok.clone(),
        )
        .unwrap();
        let lm = LlmModel::with_format(&model, f, opts.clone()).unwrap();
        for d in lm.generate(&batch).unwrap() {
            parse_mask_output(&d.text).unwrap_or_else(|e| panic!("{e}: {}", d.text));
        }
        assert_eq!(lm.masks(&batch).unwrap().len(), batch.len());
        let f = PromptFormat::new(
            Template::new(PromptTemplateName::Paper, Task::Direct, 1),
            tok.clone(),
        )
        .unwrap();
        let lm = LlmModel::with_format(&model, f, opts).unwrap();
        for d in lm.generate(&batch).unwrap() {
            parse_action_output(&d.text).unwrap_or_else(|e| panic!("{e}: {}", d.text));
        }
    }
    // The cache version tells this format from the embedded one.
    let f = PromptFormat::new(
        Template::new(PromptTemplateName::Compact, Task::Mask, 1),
        tok.clone(),
    )
    .unwrap();
    assert_ne!(f.fingerprint(), 0);
    let lm = LlmModel::with_format(&model, f, DecodeOptions::default()).unwrap();
    let inspected = lm.inspect(&batch[0], 3, 8).unwrap();
    assert_eq!(inspected.first_top.len(), 3);
    assert!(parse_mask_output(&inspected.constrained_text).is_ok());
}
