//! A Llama-architecture decoder in candle: RMSNorm, rotary position embeddings (the
//! Hugging Face "rotate half" convention), grouped-query attention and a SwiGLU MLP.
//!
//! Parameter names and shapes are exactly those of Hugging Face `LlamaForCausalLM`
//! safetensors (`model.embed_tokens.weight`, `model.layers.{i}.self_attn.q_proj.weight`
//! `[out, in]`, …, `model.norm.weight`, `lm_head.weight` unless the embeddings are tied),
//! and the configuration is read from the same `config.json`, so real Llama / TinyLlama
//! checkpoints load as they are (converted to f32 on the CPU).
//!
//! [`Llama::forward_train`] runs a whole right-padded batch with a causal mask, built only
//! from differentiable ops (training, validation loss): candle's, and the attention's
//! causal softmax from [`super::fused`], one pass each way. Incremental decoding, with the
//! one KV cache, is [`super::engine`]'s: the same weights run by hand-written kernels.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use hvacrl_schema::Rng;
use serde::{Deserialize, Serialize};

use super::rope::{Rope, DEFAULT_THETA};

/// Errors of the language model.
#[derive(Debug, thiserror::Error)]
pub enum LlmError {
    #[error("{0}")]
    Candle(#[from] candle_core::Error),
    #[error("cannot read {path}: {message}")]
    Read { path: String, message: String },
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
    #[error("{path}: {message}")]
    Config { path: String, message: String },
    #[error("weights {path}: tensor `{name}` {message}")]
    Weight {
        path: String,
        name: String,
        message: String,
    },
    #[error("{0}")]
    Invalid(String),
}

/// Result of the language model's functions.
pub type Result<T> = std::result::Result<T, LlmError>;

fn default_eps() -> f64 {
    1e-5
}
fn is_false(b: &bool) -> bool {
    !*b
}
fn default_max_pos() -> usize {
    2048
}
fn default_act() -> String {
    "silu".to_string()
}

/// The model's shape, read from (and written as) a Hugging Face `config.json`; fields the
/// decoder does not need are ignored on reading.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LlamaConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    /// Grouped-query attention: key/value heads (defaults to the attention heads).
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    pub vocab_size: usize,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    /// transformers 4.x: the rotary base at the top level (absent: in `rope_parameters`, or
    /// 10,000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_theta: Option<f64>,
    #[serde(default = "default_max_pos")]
    pub max_position_embeddings: usize,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    /// transformers 4.x rotary scaling (`{"rope_type": "llama3", "factor": …}`); see
    /// [`super::rope`] for what is supported.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_scaling: Option<serde_json::Value>,
    /// transformers ≥ 5: the rotary embedding with its `rope_theta`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_parameters: Option<serde_json::Value>,
    /// Biases on the q/k/v/o projections.
    #[serde(default, skip_serializing_if = "is_false")]
    pub attention_bias: bool,
    /// Biases on the gate/up/down projections.
    #[serde(default, skip_serializing_if = "is_false")]
    pub mlp_bias: bool,
    /// Width of one head when the config gives it; only `hidden_size / num_attention_heads`
    /// is supported.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_dim: Option<usize>,
    /// Share of each head that is rotated; only 1 is supported.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partial_rotary_factor: Option<f64>,
    /// Megatron tensor-parallel slicing of the projections; only 1 (no slicing).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pretraining_tp: Option<usize>,
    /// Special token ids (Llama 3 gives a list of EOS ids); written so that transformers'
    /// `generate()` knows where a sequence ends. The decoder takes them from the tokenizer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bos_token_id: Option<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eos_token_id: Option<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pad_token_id: Option<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_type: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub architectures: Vec<String>,
}

impl LlamaConfig {
    /// The shipped model's shape (`[llm]` defaults): d = 64, 3 layers, 4 heads over 2
    /// key/value heads, SwiGLU 172. On the development harness (5-step window) d = 128 with
    /// 3 layers took 19.6 ms per mask at batch 1, d = 64 with 2 layers 5.2 ms.
    pub fn embedded(vocab_size: usize) -> LlamaConfig {
        LlamaConfig {
            hidden_size: 64,
            intermediate_size: 172,
            num_hidden_layers: 3,
            num_attention_heads: 4,
            num_key_value_heads: Some(2),
            vocab_size,
            rms_norm_eps: 1e-5,
            rope_theta: Some(DEFAULT_THETA),
            max_position_embeddings: 1024,
            tie_word_embeddings: true,
            hidden_act: "silu".to_string(),
            rope_scaling: None,
            rope_parameters: None,
            attention_bias: false,
            mlp_bias: false,
            head_dim: None,
            partial_rotary_factor: None,
            pretraining_tp: None,
            bos_token_id: None,
            eos_token_id: None,
            pad_token_id: None,
            model_type: Some("llama".to_string()),
            architectures: vec!["LlamaForCausalLM".to_string()],
        }
    }

    /// The rotary embedding the config describes (either transformers layout).
    pub fn rope(&self) -> std::result::Result<Rope, String> {
        Rope::from_config(
            self.rope_theta,
            self.rope_scaling.as_ref(),
            self.rope_parameters.as_ref(),
            self.max_position_embeddings,
        )
    }

    /// Whether projection `name` (one of [`PROJ_NAMES`]) carries a bias.
    pub fn has_bias(&self, name: &str) -> bool {
        if Layer::module_path(name) == "self_attn" {
            self.attention_bias
        } else {
            self.mlp_bias
        }
    }

    /// Key/value heads.
    pub fn kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    /// Width of one head.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// Check the shape is one this decoder runs.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if let Some(t) = &self.model_type {
            if t != "llama" {
                return Err(format!("model_type `{t}`: only `llama` is supported"));
            }
        }
        if self.hidden_act != "silu" {
            return Err(format!(
                "hidden_act `{}`: only `silu` (SwiGLU) is supported",
                self.hidden_act
            ));
        }
        self.rope()?;
        let h = self.num_attention_heads;
        if let Some(hd) = self.head_dim {
            if h == 0 || hd * h != self.hidden_size {
                return Err(format!(
                    "head_dim {hd}: only hidden_size / num_attention_heads ({} / {h}) is supported",
                    self.hidden_size
                ));
            }
        }
        if let Some(f) = self.partial_rotary_factor {
            super::rope::check_partial_rotary_factor(f, "partial_rotary_factor")?;
        }
        if let Some(tp) = self.pretraining_tp {
            if tp != 1 {
                return Err(format!("pretraining_tp {tp}: only 1 is supported"));
            }
        }
        if h == 0 || !self.hidden_size.is_multiple_of(h) || !self.head_dim().is_multiple_of(2) {
            return Err(format!(
                "hidden_size {} must split into {h} heads of even width",
                self.hidden_size
            ));
        }
        if self.kv_heads() == 0 || !h.is_multiple_of(self.kv_heads()) {
            return Err(format!(
                "num_attention_heads {h} must be a multiple of num_key_value_heads {}",
                self.kv_heads()
            ));
        }
        if self.vocab_size == 0 || self.num_hidden_layers == 0 || self.intermediate_size == 0 {
            return Err("vocab_size, num_hidden_layers and intermediate_size must be > 0".into());
        }
        Ok(())
    }

    /// Read `config.json`.
    pub fn load(path: &Path) -> Result<LlamaConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| LlmError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        let cfg: LlamaConfig = serde_json::from_str(&text).map_err(|e| LlmError::Config {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        cfg.validate().map_err(|message| LlmError::Config {
            path: path.display().to_string(),
            message,
        })?;
        Ok(cfg)
    }

    /// Number of parameters.
    pub fn parameters(&self) -> usize {
        let d = self.hidden_size;
        let kv = self.kv_heads() * self.head_dim();
        let f = self.intermediate_size;
        let biases = if self.attention_bias {
            2 * d + 2 * kv
        } else {
            0
        } + if self.mlp_bias { 2 * f + d } else { 0 };
        let layer = d * d * 2 + d * kv * 2 + 3 * d * f + 2 * d + biases;
        let head = if self.tie_word_embeddings {
            0
        } else {
            self.vocab_size * d
        };
        self.vocab_size * d + self.num_hidden_layers * layer + d + head
    }
}

/// A LoRA adapter on one projection: `y = W x + scale · B (A dropout(x))`.
#[derive(Clone, Debug)]
pub struct LoraWeights {
    /// `[rank, in]` (PEFT `lora_A.weight`).
    pub a: Tensor,
    /// `[out, rank]` (PEFT `lora_B.weight`).
    pub b: Tensor,
    pub scale: f64,
    pub dropout: f32,
    /// Folded into the base weight (inference).
    pub merged: bool,
}

/// A projection (with a bias where the config asks for one) and an optional LoRA adapter.
#[derive(Clone, Debug)]
pub struct Proj {
    /// `[out, in]`.
    pub weight: Tensor,
    /// `[out]` (`attention_bias` / `mlp_bias`).
    pub bias: Option<Tensor>,
    pub lora: Option<LoraWeights>,
}

impl Proj {
    fn forward(&self, x: &Tensor, drop: Option<&mut Rng>) -> Result<Tensor> {
        let y = x.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        match &self.lora {
            Some(l) if !l.merged => {
                let xd = match drop {
                    Some(rng) if l.dropout > 0.0 => dropout(x, l.dropout, rng)?,
                    _ => x.clone(),
                };
                let low = xd.matmul(&l.a.t()?)?.matmul(&l.b.t()?)?;
                Ok((y + low.affine(l.scale, 0.0)?)?)
            }
            _ => Ok(y),
        }
    }

    /// Fold the adapter into the base weight.
    pub fn merge(&mut self) -> Result<()> {
        if let Some(l) = &mut self.lora {
            if !l.merged {
                let delta = l.b.matmul(&l.a)?.affine(l.scale, 0.0)?;
                self.weight = (&self.weight + delta)?;
                l.merged = true;
            }
        }
        Ok(())
    }

    /// Take the adapter back out of the base weight.
    pub fn unmerge(&mut self) -> Result<()> {
        if let Some(l) = &mut self.lora {
            if l.merged {
                let delta = l.b.matmul(&l.a)?.affine(l.scale, 0.0)?;
                self.weight = (&self.weight - delta)?;
                l.merged = false;
            }
        }
        Ok(())
    }
}

/// Inverted dropout with the project's seeded RNG.
fn dropout(x: &Tensor, p: f32, rng: &mut Rng) -> Result<Tensor> {
    let n = x.elem_count();
    let keep = 1.0 / (1.0 - p);
    let m: Vec<f32> = (0..n)
        .map(|_| if rng.uniform() < p as f64 { 0.0 } else { keep })
        .collect();
    let m = Tensor::from_vec(m, x.shape(), x.device())?;
    Ok((x * m)?)
}

/// One decoder block.
#[derive(Clone, Debug)]
pub struct Layer {
    pub q_proj: Proj,
    pub k_proj: Proj,
    pub v_proj: Proj,
    pub o_proj: Proj,
    pub gate_proj: Proj,
    pub up_proj: Proj,
    pub down_proj: Proj,
    pub input_layernorm: Tensor,
    pub post_attention_layernorm: Tensor,
}

/// The projections LoRA may adapt, with their Hugging Face module names.
pub const PROJ_NAMES: [&str; 7] = [
    "q_proj",
    "k_proj",
    "v_proj",
    "o_proj",
    "gate_proj",
    "up_proj",
    "down_proj",
];

impl Layer {
    /// A projection by module name.
    pub fn proj_mut(&mut self, name: &str) -> Option<&mut Proj> {
        Some(match name {
            "q_proj" => &mut self.q_proj,
            "k_proj" => &mut self.k_proj,
            "v_proj" => &mut self.v_proj,
            "o_proj" => &mut self.o_proj,
            "gate_proj" => &mut self.gate_proj,
            "up_proj" => &mut self.up_proj,
            "down_proj" => &mut self.down_proj,
            _ => return None,
        })
    }

    /// A projection by module name.
    pub fn proj(&self, name: &str) -> Option<&Proj> {
        Some(match name {
            "q_proj" => &self.q_proj,
            "k_proj" => &self.k_proj,
            "v_proj" => &self.v_proj,
            "o_proj" => &self.o_proj,
            "gate_proj" => &self.gate_proj,
            "up_proj" => &self.up_proj,
            "down_proj" => &self.down_proj,
            _ => return None,
        })
    }

    /// Every projection, in [`PROJ_NAMES`] order.
    fn projs_mut(&mut self) -> [&mut Proj; 7] {
        [
            &mut self.q_proj,
            &mut self.k_proj,
            &mut self.v_proj,
            &mut self.o_proj,
            &mut self.gate_proj,
            &mut self.up_proj,
            &mut self.down_proj,
        ]
    }

    fn module_path(name: &str) -> &'static str {
        match name {
            "q_proj" | "k_proj" | "v_proj" | "o_proj" => "self_attn",
            _ => "mlp",
        }
    }
}

/// Hugging Face name of layer `i`'s projection `name`, without `.weight`.
pub fn proj_path(i: usize, name: &str) -> String {
    format!("model.layers.{i}.{}.{name}", Layer::module_path(name))
}

/// The decoder.
#[derive(Clone, Debug)]
pub struct Llama {
    pub cfg: LlamaConfig,
    pub embed_tokens: Tensor,
    pub layers: Vec<Layer>,
    pub norm: Tensor,
    /// None when tied to the embeddings.
    pub lm_head: Option<Tensor>,
    cos: Tensor,
    sin: Tensor,
}

fn rope_tables(cfg: &LlamaConfig, dev: &Device) -> Result<(Tensor, Tensor)> {
    let hd = cfg.head_dim();
    let n = cfg.max_position_embeddings;
    let inv_freq = cfg.rope().map_err(LlmError::Invalid)?.inv_freq(hd);
    let mut cos = Vec::with_capacity(n * hd / 2);
    let mut sin = Vec::with_capacity(n * hd / 2);
    for p in 0..n {
        for &inv in &inv_freq {
            let a = p as f64 * inv;
            cos.push(a.cos() as f32);
            sin.push(a.sin() as f32);
        }
    }
    Ok((
        Tensor::from_vec(cos, (n, hd / 2), dev)?,
        Tensor::from_vec(sin, (n, hd / 2), dev)?,
    ))
}

/// The rotary inverse-frequency buffers older transformers versions saved with a
/// checkpoint (`model.layers.{i}.self_attn.rotary_emb.inv_freq`): recomputed from the
/// config, as transformers does.
fn is_rope_buffer(name: &str) -> bool {
    name.ends_with(".rotary_emb.inv_freq")
}

/// The named trainable variables of a freshly initialised model.
pub type NamedVars = Vec<(String, Var)>;

impl Llama {
    /// Build from named tensors (Hugging Face names); missing or mis-shaped tensors are
    /// errors naming the tensor and `origin`.
    pub fn from_tensors(
        cfg: LlamaConfig,
        tensors: &HashMap<String, Tensor>,
        origin: &str,
    ) -> Result<Llama> {
        cfg.validate().map_err(|message| LlmError::Config {
            path: origin.to_string(),
            message,
        })?;
        let dev = Device::Cpu;
        let d = cfg.hidden_size;
        let kv = cfg.kv_heads() * cfg.head_dim();
        let get = |name: &str, shape: &[usize]| -> Result<Tensor> {
            let t = tensors.get(name).ok_or_else(|| LlmError::Weight {
                path: origin.to_string(),
                name: name.to_string(),
                message: "is missing".to_string(),
            })?;
            if t.dims() != shape {
                return Err(LlmError::Weight {
                    path: origin.to_string(),
                    name: name.to_string(),
                    message: format!("has shape {:?}, expected {shape:?}", t.dims()),
                });
            }
            Ok(t.to_dtype(DType::F32)?.to_device(&dev)?)
        };
        let proj = |i: usize, name: &str, shape: &[usize]| -> Result<Proj> {
            let path = proj_path(i, name);
            let biased = cfg.has_bias(name);
            Ok(Proj {
                weight: get(&format!("{path}.weight"), shape)?,
                bias: if biased {
                    Some(get(&format!("{path}.bias"), &shape[..1])?)
                } else {
                    None
                },
                lora: None,
            })
        };
        let f = cfg.intermediate_size;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            layers.push(Layer {
                q_proj: proj(i, "q_proj", &[d, d])?,
                k_proj: proj(i, "k_proj", &[kv, d])?,
                v_proj: proj(i, "v_proj", &[kv, d])?,
                o_proj: proj(i, "o_proj", &[d, d])?,
                gate_proj: proj(i, "gate_proj", &[f, d])?,
                up_proj: proj(i, "up_proj", &[f, d])?,
                down_proj: proj(i, "down_proj", &[d, f])?,
                input_layernorm: get(&format!("model.layers.{i}.input_layernorm.weight"), &[d])?,
                post_attention_layernorm: get(
                    &format!("model.layers.{i}.post_attention_layernorm.weight"),
                    &[d],
                )?,
            });
        }
        let embed_tokens = get("model.embed_tokens.weight", &[cfg.vocab_size, d])?;
        let lm_head = if cfg.tie_word_embeddings && !tensors.contains_key("lm_head.weight") {
            None
        } else {
            Some(get("lm_head.weight", &[cfg.vocab_size, d])?)
        };
        let norm = get("model.norm.weight", &[d])?;
        let (cos, sin) = rope_tables(&cfg, &dev)?;
        let model = Llama {
            cfg,
            embed_tokens,
            layers,
            norm,
            lm_head,
            cos,
            sin,
        };
        // What the model holds is what it would save: every other tensor is a leftover.
        let used = model.named_tensors();
        let mut leftover: Vec<&String> = tensors
            .keys()
            .filter(|k| !used.contains_key(*k) && !is_rope_buffer(k))
            .collect();
        if !leftover.is_empty() {
            leftover.sort();
            let n = leftover.len();
            let hint = if leftover.iter().any(|k| k.ends_with(".bias")) {
                " (biases: the config's attention_bias / mlp_bias say whether the model has them)"
            } else if leftover.iter().any(|k| k.contains("lora_")) {
                " (LoRA tensors belong in an adapter directory, loaded with --adapter)"
            } else {
                ""
            };
            return Err(LlmError::Weight {
                path: origin.to_string(),
                name: leftover[0].clone(),
                message: format!(
                    "is not part of a Llama with this config ({n} such tensor(s), e.g. {:?}){hint}",
                    &leftover[..n.min(3)]
                ),
            });
        }
        Ok(model)
    }

    /// A freshly initialised model (normal(0, 0.02) matrices, the output projections scaled
    /// by 1/√(2·layers) as in GPT-2, unit norms), with its parameters as named variables.
    pub fn init(cfg: LlamaConfig, seed: u64) -> Result<(Llama, NamedVars)> {
        cfg.validate()
            .map_err(|m| LlmError::Invalid(format!("model config: {m}")))?;
        let mut rng = Rng::seed_from_u64(seed);
        let dev = Device::Cpu;
        let d = cfg.hidden_size;
        let kv = cfg.kv_heads() * cfg.head_dim();
        let f = cfg.intermediate_size;
        let mut vars: NamedVars = Vec::new();
        let mut tensors = HashMap::new();
        let resid = 0.02 / (2.0 * cfg.num_hidden_layers as f64).sqrt();
        // std > 0: normal(0, std); 0: ones (norms); < 0: zeros (biases).
        let mut add = |name: String, shape: &[usize], std: f64| -> Result<()> {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = if std == 0.0 {
                vec![1.0; n]
            } else if std < 0.0 {
                vec![0.0; n]
            } else {
                (0..n).map(|_| (rng.normal() * std) as f32).collect()
            };
            let var = Var::from_tensor(&Tensor::from_vec(data, shape, &dev)?)?;
            tensors.insert(name.clone(), var.as_tensor().clone());
            vars.push((name, var));
            Ok(())
        };
        add(
            "model.embed_tokens.weight".into(),
            &[cfg.vocab_size, d],
            0.02,
        )?;
        for i in 0..cfg.num_hidden_layers {
            for (name, shape, std) in [
                ("q_proj", [d, d], 0.02),
                ("k_proj", [kv, d], 0.02),
                ("v_proj", [kv, d], 0.02),
                ("o_proj", [d, d], resid),
                ("gate_proj", [f, d], 0.02),
                ("up_proj", [f, d], 0.02),
                ("down_proj", [d, f], resid),
            ] {
                add(format!("{}.weight", proj_path(i, name)), &shape, std)?;
                if cfg.has_bias(name) {
                    add(format!("{}.bias", proj_path(i, name)), &shape[..1], -1.0)?;
                }
            }
            add(
                format!("model.layers.{i}.input_layernorm.weight"),
                &[d],
                0.0,
            )?;
            add(
                format!("model.layers.{i}.post_attention_layernorm.weight"),
                &[d],
                0.0,
            )?;
        }
        add("model.norm.weight".into(), &[d], 0.0)?;
        if !cfg.tie_word_embeddings {
            add("lm_head.weight".into(), &[cfg.vocab_size, d], 0.02)?;
        }
        let model = Llama::from_tensors(cfg, &tensors, "initialisation")?;
        Ok((model, vars))
    }

    /// Load `config.json` and `model.safetensors` (or every `*.safetensors` shard) from a
    /// Hugging Face model directory.
    pub fn load_dir(dir: &Path) -> Result<Llama> {
        let cfg = LlamaConfig::load(&dir.join("config.json"))?;
        let mut tensors = HashMap::new();
        let single = dir.join("model.safetensors");
        let files: Vec<std::path::PathBuf> = if single.exists() {
            vec![single]
        } else {
            let mut v: Vec<_> = std::fs::read_dir(dir)
                .map_err(|e| LlmError::Read {
                    path: dir.display().to_string(),
                    message: e.to_string(),
                })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                .collect();
            v.sort();
            v
        };
        if files.is_empty() {
            return Err(LlmError::Read {
                path: dir.display().to_string(),
                message: "no model.safetensors (or *.safetensors shards) in the directory"
                    .to_string(),
            });
        }
        for f in &files {
            tensors.extend(load_safetensors(f)?);
        }
        Llama::from_tensors(cfg, &tensors, &dir.display().to_string())
    }

    /// Load from safetensors bytes (the embedded weights).
    pub fn from_bytes(cfg: LlamaConfig, bytes: &[u8], origin: &str) -> Result<Llama> {
        let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
        Llama::from_tensors(cfg, &tensors, origin)
    }

    /// The base weights by Hugging Face name (LoRA adapters excluded; merged adapters are
    /// part of the weights).
    pub fn named_tensors(&self) -> HashMap<String, Tensor> {
        let mut m = HashMap::new();
        m.insert(
            "model.embed_tokens.weight".to_string(),
            self.embed_tokens.clone(),
        );
        for (i, l) in self.layers.iter().enumerate() {
            for name in PROJ_NAMES {
                if let Some(p) = l.proj(name) {
                    m.insert(format!("{}.weight", proj_path(i, name)), p.weight.clone());
                    if let Some(b) = &p.bias {
                        m.insert(format!("{}.bias", proj_path(i, name)), b.clone());
                    }
                }
            }
            m.insert(
                format!("model.layers.{i}.input_layernorm.weight"),
                l.input_layernorm.clone(),
            );
            m.insert(
                format!("model.layers.{i}.post_attention_layernorm.weight"),
                l.post_attention_layernorm.clone(),
            );
        }
        m.insert("model.norm.weight".to_string(), self.norm.clone());
        if let Some(h) = &self.lm_head {
            m.insert("lm_head.weight".to_string(), h.clone());
        }
        m
    }

    /// Write `config.json` and `model.safetensors` into `dir` (Hugging Face layout).
    pub fn save_dir(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| LlmError::Write {
            path: dir.display().to_string(),
            message: e.to_string(),
        })?;
        let cfg = serde_json::to_string_pretty(&self.cfg)
            .map_err(|e| LlmError::Invalid(e.to_string()))?;
        write_atomic(&dir.join("config.json"), cfg.as_bytes())?;
        save_safetensors(&self.named_tensors(), &dir.join("model.safetensors"))
    }

    /// Every projection of every layer, layer by layer in [`PROJ_NAMES`] order.
    fn projs_mut(&mut self) -> impl Iterator<Item = &mut Proj> {
        self.layers.iter_mut().flat_map(Layer::projs_mut)
    }

    /// Fold every LoRA adapter into its base weight.
    pub fn merge_lora(&mut self) -> Result<()> {
        self.projs_mut().try_for_each(Proj::merge)
    }

    /// Take every merged adapter back out.
    pub fn unmerge_lora(&mut self) -> Result<()> {
        self.projs_mut().try_for_each(Proj::unmerge)
    }

    /// Drop every adapter (after merging, the weights keep its effect).
    pub fn drop_lora(&mut self) {
        self.projs_mut().for_each(|p| p.lora = None);
    }

    /// The rotary tables `[max_positions, head_dim / 2]` (cos, sin).
    pub(crate) fn rope(&self) -> (&Tensor, &Tensor) {
        (&self.cos, &self.sin)
    }

    fn head(&self) -> &Tensor {
        self.lm_head.as_ref().unwrap_or(&self.embed_tokens)
    }

    /// Logits `[batch, seq, vocab]` of a right-padded batch `[batch, seq]` (u32 ids), causal
    /// attention, differentiable. `dropout` drives the LoRA dropout (None: evaluation).
    pub fn forward_train(&self, ids: &Tensor, dropout: Option<&mut Rng>) -> Result<Tensor> {
        let (b, t) = ids.dims2()?;
        let logits = self.forward_train_rows(ids, None, dropout)?;
        Ok(logits.reshape((b, t, self.cfg.vocab_size))?)
    }

    /// Logits `[n, vocab]` of the positions `rows` (u32 indices into the flattened
    /// `batch × seq` positions; None: all of them) of a right-padded batch, as
    /// [`Llama::forward_train`] computes them. Training asks only for the positions its loss
    /// weighs: with a real vocabulary (128k for Llama 3) the head's logits and their
    /// gradients are most of the memory, and most positions are prompt or padding.
    pub fn forward_train_rows(
        &self,
        ids: &Tensor,
        rows: Option<&Tensor>,
        mut dropout: Option<&mut Rng>,
    ) -> Result<Tensor> {
        let (b, t) = ids.dims2()?;
        if t > self.cfg.max_position_embeddings {
            return Err(LlmError::Invalid(format!(
                "sequence of {t} tokens exceeds max_position_embeddings {}",
                self.cfg.max_position_embeddings
            )));
        }
        let cfg = &self.cfg;
        let (h, kvh, hd) = (cfg.num_attention_heads, cfg.kv_heads(), cfg.head_dim());
        let g = h / kvh;
        let d = cfg.hidden_size;
        let eps = cfg.rms_norm_eps as f32;
        let cos = self.cos.narrow(0, 0, t)?;
        let sin = self.sin.narrow(0, 0, t)?;
        let scale = 1.0 / (hd as f64).sqrt();
        let mut x = self.embed_tokens.index_select(&ids.flatten_all()?, 0)?; // [b*t, d]
        for l in &self.layers {
            let hn = candle_nn::ops::rms_norm_slow(&x, &l.input_layernorm, eps)?;
            let q = l.q_proj.forward(&hn, dropout.as_deref_mut())?;
            let k = l.k_proj.forward(&hn, dropout.as_deref_mut())?;
            let v = l.v_proj.forward(&hn, dropout.as_deref_mut())?;
            let q = q.reshape((b, t, h, hd))?.transpose(1, 2)?.contiguous()?;
            let k = k.reshape((b, t, kvh, hd))?.transpose(1, 2)?.contiguous()?;
            let v = v.reshape((b, t, kvh, hd))?.transpose(1, 2)?.contiguous()?;
            let q = candle_nn::rotary_emb::rope_slow(&q, &cos, &sin)?;
            let k = candle_nn::rotary_emb::rope_slow(&k, &cos, &sin)?;
            let q = q.reshape((b, kvh, g * t, hd))?;
            // Scores [b, kvh, g·t, t]: the query of row r is at position r mod t.
            let att = super::fused::causal_softmax(&q.matmul(&k.t()?)?, scale)?;
            let y = att.matmul(&v)?; // [b, kvh, g*t, hd]
            let y = y
                .reshape((b, h, t, hd))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((b * t, d))?;
            x = (x + l.o_proj.forward(&y, dropout.as_deref_mut())?)?;
            let hn = candle_nn::ops::rms_norm_slow(&x, &l.post_attention_layernorm, eps)?;
            let gate = l.gate_proj.forward(&hn, dropout.as_deref_mut())?;
            let up = l.up_proj.forward(&hn, dropout.as_deref_mut())?;
            let m = (candle_nn::ops::silu(&gate)? * up)?;
            x = (x + l.down_proj.forward(&m, dropout.as_deref_mut())?)?;
        }
        let x = match rows {
            Some(r) => x.index_select(r, 0)?,
            None => x,
        };
        let x = candle_nn::ops::rms_norm_slow(&x, &self.norm, eps)?;
        Ok(x.matmul(&self.head().t()?)?)
    }
}

/// Read a safetensors file into named tensors.
pub fn load_safetensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).map_err(|e| LlmError::Read {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| LlmError::Read {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Write named tensors as safetensors (temp file + rename).
pub fn save_safetensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    candle_core::safetensors::save(tensors, &tmp).map_err(|e| LlmError::Write {
        path: tmp.display().to_string(),
        message: e.to_string(),
    })?;
    std::fs::rename(&tmp, path).map_err(|e| LlmError::Write {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Write a file via a temp file and rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| LlmError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        })
}

#[cfg(test)]
pub(crate) mod tests;
