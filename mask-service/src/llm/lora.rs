//! LoRA adapters in the PEFT format: `adapter_config.json` (`r`, `lora_alpha`,
//! `lora_dropout`, `target_modules`, …) and `adapter_model.safetensors` with
//! `base_model.model.model.layers.{i}.self_attn.q_proj.lora_A.weight` `[r, in]` and
//! `….lora_B.weight` `[out, r]`, so an adapter trained by PEFT / LLaMA-Factory loads here
//! and one trained here loads there. Scale `alpha / r` (or `alpha / √r` with rsLoRA).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor, Var};
use hvacrl_schema::Rng;
use serde::{Deserialize, Serialize};

use super::model::{
    load_safetensors, proj_path, save_safetensors, write_atomic, Llama, LlmError, LoraWeights,
    NamedVars, Result, PROJ_NAMES,
};

fn default_peft() -> String {
    "LORA".to_string()
}
fn default_task() -> String {
    "CAUSAL_LM".to_string()
}
fn default_bias() -> String {
    "none".to_string()
}

/// `adapter_config.json` (the fields this project reads and writes; others are ignored).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    pub r: usize,
    pub lora_alpha: f64,
    #[serde(default)]
    pub lora_dropout: f64,
    pub target_modules: Vec<String>,
    #[serde(default = "default_peft")]
    pub peft_type: String,
    #[serde(default = "default_task")]
    pub task_type: String,
    #[serde(default = "default_bias")]
    pub bias: String,
    #[serde(default)]
    pub use_rslora: bool,
    #[serde(default)]
    pub fan_in_fan_out: bool,
    #[serde(default)]
    pub base_model_name_or_path: Option<String>,
}

impl LoraConfig {
    /// Adapters on every attention and MLP projection.
    pub fn all_projections(r: usize, alpha: f64, dropout: f64) -> LoraConfig {
        LoraConfig {
            r,
            lora_alpha: alpha,
            lora_dropout: dropout,
            target_modules: PROJ_NAMES.iter().map(|s| s.to_string()).collect(),
            peft_type: default_peft(),
            task_type: default_task(),
            bias: default_bias(),
            use_rslora: false,
            fan_in_fan_out: false,
            base_model_name_or_path: None,
        }
    }

    /// `alpha / r` (rsLoRA: `alpha / √r`).
    pub fn scale(&self) -> f64 {
        if self.use_rslora {
            self.lora_alpha / (self.r as f64).sqrt()
        } else {
            self.lora_alpha / self.r as f64
        }
    }

    fn check(&self, origin: &str) -> Result<()> {
        let bad = |m: String| {
            Err(LlmError::Config {
                path: origin.to_string(),
                message: m,
            })
        };
        if self.peft_type != "LORA" {
            return bad(format!("peft_type `{}`: only LORA", self.peft_type));
        }
        if self.r == 0 {
            return bad("r must be > 0".into());
        }
        if self.bias != "none" {
            return bad(format!("bias `{}`: only `none`", self.bias));
        }
        if self.fan_in_fan_out {
            return bad("fan_in_fan_out = true is for GPT-2 Conv1D layers, not Llama".into());
        }
        if !(0.0..1.0).contains(&self.lora_dropout) {
            return bad(format!("lora_dropout {} outside [0, 1)", self.lora_dropout));
        }
        for m in &self.target_modules {
            if !PROJ_NAMES.contains(&m.as_str()) {
                return bad(format!(
                    "target module `{m}`: expected some of {}",
                    PROJ_NAMES.join(", ")
                ));
            }
        }
        Ok(())
    }
}

fn peft_name(layer: usize, module: &str, ab: &str) -> String {
    format!(
        "base_model.model.{}.lora_{ab}.weight",
        proj_path(layer, module)
    )
}

/// Put fresh adapters on `model` (A uniform in ±1/√in as PEFT's Kaiming init, B zero, so
/// the adapted model starts equal to the base) and return them as the only trainable
/// variables.
pub fn attach(model: &mut Llama, cfg: &LoraConfig, seed: u64) -> Result<NamedVars> {
    cfg.check("LoRA config")?;
    let mut rng = Rng::seed_from_u64(seed);
    let mut vars = Vec::new();
    let dev = Device::Cpu;
    for (i, layer) in model.layers.iter_mut().enumerate() {
        for m in &cfg.target_modules {
            let Some(p) = layer.proj_mut(m) else {
                continue;
            };
            let (out, inp) = p.weight.dims2()?;
            let bound = 1.0 / (inp as f64).sqrt();
            let a: Vec<f32> = (0..cfg.r * inp)
                .map(|_| ((rng.uniform() * 2.0 - 1.0) * bound) as f32)
                .collect();
            let a = Var::from_tensor(&Tensor::from_vec(a, (cfg.r, inp), &dev)?)?;
            let b = Var::from_tensor(&Tensor::zeros((out, cfg.r), p.weight.dtype(), &dev)?)?;
            p.lora = Some(LoraWeights {
                a: a.as_tensor().clone(),
                b: b.as_tensor().clone(),
                scale: cfg.scale(),
                dropout: cfg.lora_dropout as f32,
                merged: false,
            });
            vars.push((peft_name(i, m, "A"), a));
            vars.push((peft_name(i, m, "B"), b));
        }
    }
    Ok(vars)
}

/// Write `adapter_config.json` and `adapter_model.safetensors` into `dir`.
pub fn save(model: &Llama, cfg: &LoraConfig, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| LlmError::Write {
        path: dir.display().to_string(),
        message: e.to_string(),
    })?;
    let mut tensors = HashMap::new();
    for (i, layer) in model.layers.iter().enumerate() {
        for m in PROJ_NAMES {
            if let Some(l) = layer.proj(m).and_then(|p| p.lora.as_ref()) {
                if l.merged {
                    return Err(LlmError::Invalid(
                        "save the adapter before merging it into the base weights".into(),
                    ));
                }
                tensors.insert(peft_name(i, m, "A"), l.a.clone());
                tensors.insert(peft_name(i, m, "B"), l.b.clone());
            }
        }
    }
    if tensors.is_empty() {
        return Err(LlmError::Invalid(
            "the model carries no LoRA adapter".into(),
        ));
    }
    let json = serde_json::to_string_pretty(cfg).map_err(|e| LlmError::Invalid(e.to_string()))?;
    write_atomic(&dir.join("adapter_config.json"), json.as_bytes())?;
    save_safetensors(&tensors, &dir.join("adapter_model.safetensors"))
}

/// Load a PEFT adapter directory onto `model` (unmerged). Every tensor of the file must
/// belong to a layer and projection of the model, with matching shapes.
pub fn load(model: &mut Llama, dir: &Path) -> Result<LoraConfig> {
    let cfg_path = dir.join("adapter_config.json");
    let text = std::fs::read_to_string(&cfg_path).map_err(|e| LlmError::Read {
        path: cfg_path.display().to_string(),
        message: e.to_string(),
    })?;
    let cfg: LoraConfig = serde_json::from_str(&text).map_err(|e| LlmError::Config {
        path: cfg_path.display().to_string(),
        message: e.to_string(),
    })?;
    let origin = cfg_path.display().to_string();
    cfg.check(&origin)?;
    let wpath = dir.join("adapter_model.safetensors");
    let tensors = load_safetensors(&wpath)?;
    apply(model, &cfg, &tensors, &wpath.display().to_string())?;
    Ok(cfg)
}

/// Load an adapter from its config and weights in memory (the embedded adapter).
pub fn load_bytes(model: &mut Llama, cfg_json: &str, weights: &[u8]) -> Result<LoraConfig> {
    let cfg: LoraConfig = serde_json::from_str(cfg_json).map_err(|e| LlmError::Config {
        path: "embedded adapter_config.json".into(),
        message: e.to_string(),
    })?;
    cfg.check("embedded adapter_config.json")?;
    let tensors = candle_core::safetensors::load_buffer(weights, &Device::Cpu)?;
    apply(model, &cfg, &tensors, "embedded adapter")?;
    Ok(cfg)
}

fn apply(
    model: &mut Llama,
    cfg: &LoraConfig,
    tensors: &HashMap<String, Tensor>,
    origin: &str,
) -> Result<()> {
    let werr = |name: &str, message: String| LlmError::Weight {
        path: origin.to_string(),
        name: name.to_string(),
        message,
    };
    // PEFT also writes `….lora_A.default.weight` in some versions: accept both.
    let get = |name: &str| -> Option<&Tensor> {
        tensors
            .get(name)
            .or_else(|| tensors.get(&name.replace(".weight", ".default.weight")))
    };
    let mut used = 0usize;
    for (i, layer) in model.layers.iter_mut().enumerate() {
        for m in PROJ_NAMES {
            let (an, bn) = (peft_name(i, m, "A"), peft_name(i, m, "B"));
            let (a, b) = match (get(&an), get(&bn)) {
                (Some(a), Some(b)) => (a, b),
                (None, None) => continue,
                (Some(_), None) => return Err(werr(&bn, "is missing (lora_A is there)".into())),
                (None, Some(_)) => return Err(werr(&an, "is missing (lora_B is there)".into())),
            };
            let Some(p) = layer.proj_mut(m) else {
                continue;
            };
            let (out, inp) = p.weight.dims2()?;
            if a.dims() != [cfg.r, inp] {
                return Err(werr(
                    &an,
                    format!("has shape {:?}, expected [{}, {inp}]", a.dims(), cfg.r),
                ));
            }
            if b.dims() != [out, cfg.r] {
                return Err(werr(
                    &bn,
                    format!("has shape {:?}, expected [{out}, {}]", b.dims(), cfg.r),
                ));
            }
            p.lora = Some(LoraWeights {
                a: a.to_dtype(candle_core::DType::F32)?,
                b: b.to_dtype(candle_core::DType::F32)?,
                scale: cfg.scale(),
                dropout: cfg.lora_dropout as f32,
                merged: false,
            });
            used += 2;
        }
    }
    if used == 0 {
        return Err(LlmError::Invalid(format!(
            "{origin}: no lora_A/lora_B tensor matches a layer of the model ({} layers)",
            model.layers.len()
        )));
    }
    if used < tensors.len() {
        let known: Vec<&String> = tensors
            .keys()
            .filter(|k| {
                !(0..model.layers.len()).any(|i| {
                    PROJ_NAMES.iter().any(|m| {
                        let a = peft_name(i, m, "A");
                        let b = peft_name(i, m, "B");
                        **k == a
                            || **k == b
                            || **k == a.replace(".weight", ".default.weight")
                            || **k == b.replace(".weight", ".default.weight")
                    })
                })
            })
            .take(3)
            .collect();
        return Err(LlmError::Invalid(format!(
            "{origin}: tensors that match no layer of the model, e.g. {known:?}"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::llm::model::LlamaConfig;

    fn cfg() -> LlamaConfig {
        LlamaConfig {
            hidden_size: 16,
            intermediate_size: 24,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: Some(2),
            vocab_size: 40,
            rms_norm_eps: 1e-5,
            rope_theta: 10_000.0,
            max_position_embeddings: 64,
            tie_word_embeddings: true,
            hidden_act: "silu".into(),
            rope_scaling: None,
            model_type: None,
            architectures: vec![],
        }
    }

    fn logits(m: &Llama) -> Vec<f32> {
        let ids = Tensor::from_slice(&[1u32, 5, 9, 2], (1, 4), &Device::Cpu).unwrap();
        m.forward_train(&ids, None)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    fn randomise_b(vars: &NamedVars, seed: u64) {
        let mut rng = Rng::seed_from_u64(seed);
        for (name, v) in vars {
            if name.contains("lora_B") {
                let n = v.elem_count();
                let data: Vec<f32> = (0..n).map(|_| rng.normal() as f32 * 0.1).collect();
                v.set(&Tensor::from_vec(data, v.shape(), &Device::Cpu).unwrap())
                    .unwrap();
            }
        }
    }

    #[test]
    fn fresh_adapter_is_identity_then_merge_unmerge_and_peft_round_trip() {
        let (base, _) = Llama::init(cfg(), 1).unwrap();
        let want = logits(&base);
        let mut m = base.clone();
        let lc = LoraConfig::all_projections(4, 8.0, 0.0);
        let vars = attach(&mut m, &lc, 2).unwrap();
        assert_eq!(
            vars.len(),
            2 * 7 * 2,
            "A and B for 7 projections x 2 layers"
        );
        assert_eq!(logits(&m), want, "B = 0: the adapted model equals the base");
        randomise_b(&vars, 3);
        let adapted = logits(&m);
        assert!(adapted.iter().zip(&want).any(|(a, b)| (a - b).abs() > 1e-3));
        let dir = std::env::temp_dir().join(format!("hvacrl-lora-{}", std::process::id()));
        save(&m, &lc, &dir).unwrap();
        let names = load_safetensors(&dir.join("adapter_model.safetensors")).unwrap();
        assert!(
            names.contains_key("base_model.model.model.layers.0.self_attn.q_proj.lora_A.weight")
        );
        assert_eq!(
            names["base_model.model.model.layers.1.mlp.down_proj.lora_B.weight"].dims(),
            &[16, 4]
        );
        let mut merged = m.clone();
        merged.merge_lora().unwrap();
        let got = logits(&merged);
        for (a, b) in got.iter().zip(&adapted) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        merged.unmerge_lora().unwrap();
        let w0 = base.layers[0].q_proj.weight.flatten_all().unwrap();
        let w1 = merged.layers[0].q_proj.weight.flatten_all().unwrap();
        let diff = (w0 - w1).unwrap().abs().unwrap().max(0).unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
        // load onto a fresh copy of the base
        let mut again = base.clone();
        let back = load(&mut again, &dir).unwrap();
        assert_eq!(back, lc);
        assert_eq!(logits(&again), adapted);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn adapter_errors_name_the_problem() {
        let (mut m, _) = Llama::init(cfg(), 1).unwrap();
        let dir = std::env::temp_dir().join(format!("hvacrl-lora-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let lc = LoraConfig::all_projections(4, 8.0, 0.0);
        std::fs::write(
            dir.join("adapter_config.json"),
            serde_json::to_string(&lc).unwrap(),
        )
        .unwrap();
        let mut t = HashMap::new();
        t.insert(
            peft_name(0, "q_proj", "A"),
            Tensor::zeros((3, 16), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
        t.insert(
            peft_name(0, "q_proj", "B"),
            Tensor::zeros((16, 4), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
        save_safetensors(&t, &dir.join("adapter_model.safetensors")).unwrap();
        let err = load(&mut m, &dir).unwrap_err().to_string();
        assert!(
            err.contains("q_proj.lora_A") && err.contains("[4, 16]"),
            "{err}"
        );
        let mut bad = lc.clone();
        bad.target_modules.push("wq".into());
        std::fs::write(
            dir.join("adapter_config.json"),
            serde_json::to_string(&bad).unwrap(),
        )
        .unwrap();
        let err = load(&mut m, &dir).unwrap_err().to_string();
        assert!(err.contains("`wq`"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
