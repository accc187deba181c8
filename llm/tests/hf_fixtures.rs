//! Hugging Face interop without torch: checkpoints and adapters written by transformers and
//! peft themselves (`tools/hf_fixtures.py`, versions in `logits.json`) must give the
//! logits transformers computed for them, to 1e-4, on both of hvacrl's forward paths (the
//! candle model and the inference engine); what hvacrl cannot compute is refused by name.

use std::path::{Path, PathBuf};

// The BPE vocabulary under the paper template, in this test binary (one link fewer).
#[cfg(feature = "hf-tokenizer")]
#[path = "interop/bpe_template.rs"]
mod bpe_template;

use candle_core::{Device, Tensor};
use hvacrl_llm::engine::Engine;
use hvacrl_llm::{lora, Llama, LlmError};
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hf")
}

fn expected() -> Value {
    let text = std::fs::read_to_string(fixtures().join("logits.json")).expect("logits.json");
    serde_json::from_str(&text).expect("logits.json parses")
}

/// (ids, logits of the last three positions) of each prompt of fixture `name`.
fn cases(all: &Value, name: &str) -> Vec<(Vec<u32>, Vec<Vec<f32>>)> {
    all[name]
        .as_array()
        .unwrap_or_else(|| panic!("no fixture {name}"))
        .iter()
        .map(|c| {
            let ids = c["ids"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as u32)
                .collect();
            let rows = c["last3"]
                .as_array()
                .unwrap()
                .iter()
                .map(|r| {
                    r.as_array()
                        .unwrap()
                        .iter()
                        .map(|v| v.as_f64().unwrap() as f32)
                        .collect()
                })
                .collect();
            (ids, rows)
        })
        .collect()
}

/// The candle model's logits of the last three positions.
fn candle_last3(m: &Llama, ids: &[u32]) -> Vec<Vec<f32>> {
    let t = ids.len();
    let x = Tensor::from_slice(ids, (1, t), &Device::Cpu).unwrap();
    let logits = m.forward_train(&x, None).unwrap();
    let rows: Vec<Vec<Vec<f32>>> = logits.to_vec3().unwrap();
    rows[0][t - 3..].to_vec()
}

/// The engine's logits of the last three positions, fed one token at a time.
fn engine_last3(m: &Llama, ids: &[u32]) -> Vec<Vec<f32>> {
    let e = Engine::from_model(m).unwrap();
    let mut cache = e.new_cache(1, ids.len(), None).unwrap();
    let mut out = Vec::new();
    for (i, &tok) in ids.iter().enumerate() {
        let l = e.forward(&mut cache, &[tok], &[0]).unwrap();
        if i + 3 >= ids.len() {
            out.push(l);
        }
    }
    out
}

fn max_err(got: &[Vec<f32>], want: &[Vec<f32>]) -> f32 {
    got.iter()
        .flatten()
        .zip(want.iter().flatten())
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0.0, f32::max)
}

fn assert_matches(m: &Llama, all: &Value, name: &str) {
    for (ids, want) in cases(all, name) {
        for (path, got) in [
            ("candle", candle_last3(m, &ids)),
            ("engine", engine_last3(m, &ids)),
        ] {
            let err = max_err(&got, &want);
            assert!(
                err <= 1e-4,
                "{name}, {path}, prompt of {} tokens: error {err:e}",
                ids.len()
            );
        }
    }
}

fn base_dir() -> PathBuf {
    fixtures().join("llama3-bias")
}

/// Load a scratch copy of the base whose config.json is `edit`ed (the copy is removed).
fn load_edited(tag: &str, edit: impl FnOnce(&mut Value)) -> Result<Llama, LlmError> {
    let dir = std::env::temp_dir().join(format!("hvacrl-hf-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(base_dir().join("config.json")).unwrap())
            .unwrap();
    edit(&mut cfg);
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    std::fs::copy(
        base_dir().join("model.safetensors"),
        dir.join("model.safetensors"),
    )
    .unwrap();
    let m = Llama::load_dir(&dir);
    std::fs::remove_dir_all(&dir).ok();
    m
}

/// A scratch copy of the `lora-patterns` adapter with `config` as its adapter_config.json.
fn edited_adapter(tag: &str, config: &Value) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("hvacrl-hf-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("adapter_config.json"), config.to_string()).unwrap();
    std::fs::copy(
        base_dir().join("lora-patterns/adapter_model.safetensors"),
        dir.join("adapter_model.safetensors"),
    )
    .unwrap();
    dir
}

/// transformers-5 `rope_parameters` with Llama-3.1 scaling, attention and MLP biases, an
/// untied head, grouped-query attention, f16 weights.
#[test]
fn a_transformers_5_llama3_checkpoint_with_biases_gives_transformers_logits() {
    let all = expected();
    let m = Llama::load_dir(&base_dir()).unwrap();
    assert!(m.cfg.attention_bias && m.cfg.mlp_bias && m.cfg.rope_parameters.is_some());
    assert_matches(&m, &all, "llama3-bias");
    // The fixture tells the scaling apart: without it transformers computes other logits,
    // and so does hvacrl.
    let scaled = cases(&all, "llama3-bias");
    let unscaled = cases(&all, "llama3-bias-unscaled");
    let gap = scaled
        .iter()
        .zip(&unscaled)
        .map(|((_, a), (_, b))| max_err(a, b))
        .fold(0.0, f32::max);
    assert!(gap > 1e-2, "scaling changes the logits by only {gap:e}");
    let plain = load_edited("plain-rope", |c| {
        c["rope_parameters"] = serde_json::json!({"rope_type": "default", "rope_theta": 10000.0});
    })
    .unwrap();
    assert_matches(&plain, &all, "llama3-bias-unscaled");
}

/// The same checkpoint in the transformers-4 layout (top-level `rope_theta`, `rope_scaling`
/// with the legacy `type` key) loads to the same model.
#[test]
fn the_transformers_4_layout_reads_the_same() {
    let all = expected();
    let m = load_edited("v4", |c| {
        let p = c["rope_parameters"].take();
        c.as_object_mut().unwrap().remove("rope_parameters");
        c["rope_theta"] = p["rope_theta"].clone();
        c["rope_scaling"] = serde_json::json!({
            "type": "llama3",
            "factor": p["factor"],
            "low_freq_factor": p["low_freq_factor"],
            "high_freq_factor": p["high_freq_factor"],
            "original_max_position_embeddings": p["original_max_position_embeddings"],
        });
    })
    .unwrap();
    assert_matches(&m, &all, "llama3-bias");
}

/// Adapters written by peft: `rank_pattern` and `alpha_pattern` (per-module ranks and
/// scales), and a regular-expression `target_modules` with rsLoRA; unmerged (candle) and
/// merged (engine).
#[test]
fn peft_adapters_with_patterns_and_regex_targets_give_peft_logits() {
    let all = expected();
    for name in ["lora-patterns", "lora-regex"] {
        let mut m = Llama::load_dir(&base_dir()).unwrap();
        let cfg = lora::load(&mut m, &base_dir().join(name)).unwrap();
        assert_matches(&m, &all, name);
        if name == "lora-patterns" {
            // Three different scales: 8/4, 32/4 (v_proj), 8/2 (down_proj), 2/4 (layer 0 up).
            let s = |l: usize, p: &str| cfg.scale_of(l, p).unwrap();
            assert_eq!(s(0, "q_proj"), 2.0);
            assert_eq!(s(1, "v_proj"), 8.0);
            assert_eq!(s(0, "down_proj"), 4.0);
            assert_eq!(s(0, "up_proj"), 0.5);
            assert_eq!(s(1, "up_proj"), 2.0);
            assert_eq!(cfg.rank(1, "q_proj").unwrap(), 6);
        }
    }
}

/// Leftover tensors, rope types this decoder does not compute, DoRA, fields that change an
/// adapter's computation and pickled adapters are refused by name.
#[test]
fn what_cannot_be_computed_is_refused_by_name() {
    // Biases in the file, but the config says there are none: transformers would drop
    // them with a warning; hvacrl refuses.
    let err = load_edited("no-bias", |c| {
        c["attention_bias"] = Value::Bool(false);
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("self_attn") && err.contains(".bias") && err.contains("attention_bias"),
        "{err}"
    );
    for (kind, extra) in [
        ("yarn", serde_json::json!({"factor": 4.0})),
        ("dynamic", serde_json::json!({"factor": 2.0})),
    ] {
        let err = load_edited(kind, |c| {
            let mut p = extra.clone();
            p["rope_type"] = Value::from(kind);
            p["rope_theta"] = Value::from(10000.0);
            c["rope_parameters"] = p;
        })
        .unwrap_err()
        .to_string();
        assert!(err.contains(&format!("`{kind}`")), "{err}");
    }
    let err = load_edited("head-dim", |c| {
        c["head_dim"] = Value::from(8);
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("head_dim 8"), "{err}");

    // Adapters.
    let adapter = base_dir().join("lora-patterns");
    let text = std::fs::read_to_string(adapter.join("adapter_config.json")).unwrap();
    for (key, value, says) in [
        ("use_dora", Value::Bool(true), "merge_and_unload"),
        ("lora_bias", Value::Bool(true), "lora_B"),
        (
            "modules_to_save",
            serde_json::json!(["lm_head"]),
            "modules_to_save",
        ),
        ("a_future_option", Value::from(3), "a_future_option"),
    ] {
        let mut c: Value = serde_json::from_str(&text).unwrap();
        c[key] = value;
        let dir = edited_adapter(key, &c);
        let mut m = Llama::load_dir(&base_dir()).unwrap();
        let err = lora::load(&mut m, &dir).unwrap_err().to_string();
        assert!(err.contains(key) && err.contains(says), "{key}: {err}");
        std::fs::remove_dir_all(&dir).ok();
    }
    // An adapter whose tensors adapt a module its target_modules does not name.
    let mut c: Value = serde_json::from_str(&text).unwrap();
    c["target_modules"] = serde_json::json!(["q_proj", "v_proj", "down_proj"]);
    let dir = edited_adapter("targets", &c);
    let mut m = Llama::load_dir(&base_dir()).unwrap();
    let err = lora::load(&mut m, &dir).unwrap_err().to_string();
    assert!(
        err.contains("up_proj") && err.contains("does not name"),
        "{err}"
    );
    // A pickled adapter.
    std::fs::remove_file(dir.join("adapter_model.safetensors")).unwrap();
    std::fs::write(dir.join("adapter_model.bin"), b"not read").unwrap();
    let err = lora::load(&mut m, &dir).unwrap_err().to_string();
    assert!(
        err.contains("adapter_model.bin") && err.contains("safetensors"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
