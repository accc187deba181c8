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

/// `target_modules`: PEFT's list of module names (a name matches a module whose full name
/// is it or ends with `.name`) or a regular expression over the full module name.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TargetModules {
    List(Vec<String>),
    Regex(String),
}

/// `layers_to_transform`: one layer index or a list of them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum LayerIndexes {
    One(usize),
    Many(Vec<usize>),
}

/// `rank_pattern` / `alpha_pattern`: module-name patterns and their values, in the file's
/// order (PEFT takes the first pattern that matches).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Patterns(pub Vec<(String, f64)>);

impl Serialize for Patterns {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Patterns {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Patterns;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object of module-name patterns to numbers, or null")
            }
            fn visit_unit<E>(self) -> std::result::Result<Patterns, E> {
                Ok(Patterns::default())
            }
            fn visit_none<E>(self) -> std::result::Result<Patterns, E> {
                Ok(Patterns::default())
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Patterns, A::Error> {
                let mut v = Vec::new();
                while let Some((k, x)) = map.next_entry::<String, f64>()? {
                    v.push((k, x));
                }
                Ok(Patterns(v))
            }
        }
        d.deserialize_any(V)
    }
}

impl Patterns {
    fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The value of the first pattern matching module `key` as PEFT's `get_pattern_key`
    /// does (`re.match(rf"(.*\.)?({pattern})$", key)`).
    fn lookup(&self, key: &str, what: &str) -> Result<Option<f64>> {
        for (pattern, value) in &self.0 {
            if pattern_regex(what, pattern)
                .map_err(LlmError::Invalid)?
                .is_match(key)
            {
                return Ok(Some(*value));
            }
        }
        Ok(None)
    }
}

/// A regex `target_modules` as PEFT matches it (`re.fullmatch` over the module name).
fn target_regex(re: &str) -> std::result::Result<regex::Regex, String> {
    regex::Regex::new(&format!("^(?:{re})$")).map_err(|e| {
        format!("target_modules `{re}` is not a regular expression this loader reads: {e}")
    })
}

/// A `rank_pattern` / `alpha_pattern` key as PEFT's `get_pattern_key` matches it
/// (`re.match(rf"(.*\.)?({pattern})$", key)`).
fn pattern_regex(what: &str, pattern: &str) -> std::result::Result<regex::Regex, String> {
    regex::Regex::new(&format!(r"^(.*\.)?({pattern})$")).map_err(|e| {
        format!("{what} pattern `{pattern}` is not a regular expression this loader reads: {e}")
    })
}

/// `adapter_config.json`: the fields this project reads and writes. Other fields are
/// checked by [`LoraConfig::parse`]: those that only describe training or provenance are
/// accepted, any other one set to a value that would change what the adapter computes is
/// refused by name.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    pub r: usize,
    pub lora_alpha: f64,
    #[serde(default)]
    pub lora_dropout: f64,
    pub target_modules: TargetModules,
    #[serde(default = "default_peft")]
    pub peft_type: String,
    #[serde(default = "default_task_opt")]
    pub task_type: Option<String>,
    #[serde(default = "default_bias")]
    pub bias: String,
    #[serde(default)]
    pub use_rslora: bool,
    #[serde(default)]
    pub fan_in_fan_out: bool,
    #[serde(default)]
    pub base_model_name_or_path: Option<String>,
    /// Per-module ranks (PEFT `rank_pattern`).
    #[serde(default, skip_serializing_if = "Patterns::is_empty")]
    pub rank_pattern: Patterns,
    /// Per-module alphas (PEFT `alpha_pattern`).
    #[serde(default, skip_serializing_if = "Patterns::is_empty")]
    pub alpha_pattern: Patterns,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layers_to_transform: Option<LayerIndexes>,
}

fn default_task_opt() -> Option<String> {
    Some(default_task())
}

/// `adapter_config.json` keys that describe how an adapter was initialised or trained, or
/// where it came from: they do not change what a saved adapter computes.
const INERT_KEYS: [&str; 14] = [
    "auto_mapping",
    "revision",
    "inference_mode",
    "peft_version",
    "init_lora_weights",
    "loftq_config",
    "eva_config",
    "corda_config",
    "lora_ga_config",
    "megatron_core",
    "qalora_group_size",
    "layers_pattern",
    "exclude_modules",
    "ensure_weight_tying",
];

/// Keys that change the computation, with what to do instead.
fn unsupported_key_hint(key: &str) -> &'static str {
    match key {
        "use_dora" => "DoRA: merge the adapter into the base with peft's `merge_and_unload()`, save that model and load it as the base",
        "lora_bias" => "a bias on lora_B: merge it with peft's `merge_and_unload()` and load the merged model as the base",
        "modules_to_save" => "fully trained modules (e.g. an lm_head) saved beside the adapter: merge with `merge_and_unload()` and load the merged model",
        "layer_replication" => "layer replication changes the model's depth",
        "trainable_token_indices" => "trainable token embeddings: merge with `merge_and_unload()` and load the merged model",
        "alora_invocation_tokens" => "activated LoRA switches on at invocation tokens",
        "use_qalora" => "QA-LoRA pools the input groups",
        _ => "merge the adapter into the base with peft's `merge_and_unload()` and load the merged model",
    }
}

/// Whether a JSON value is the "off" value of a config field (null, false, 0, "", [], {}).
fn is_off(v: &serde_json::Value) -> bool {
    match v {
        serde_json::Value::Null => true,
        serde_json::Value::Bool(b) => !b,
        serde_json::Value::Number(n) => n.as_f64() == Some(0.0),
        serde_json::Value::String(s) => s.is_empty(),
        serde_json::Value::Array(a) => a.is_empty(),
        serde_json::Value::Object(o) => o.is_empty(),
    }
}

impl LoraConfig {
    /// Adapters on every attention and MLP projection.
    pub fn all_projections(r: usize, alpha: f64, dropout: f64) -> LoraConfig {
        LoraConfig {
            r,
            lora_alpha: alpha,
            lora_dropout: dropout,
            target_modules: TargetModules::List(PROJ_NAMES.iter().map(|s| s.to_string()).collect()),
            peft_type: default_peft(),
            task_type: default_task_opt(),
            bias: default_bias(),
            use_rslora: false,
            fan_in_fan_out: false,
            base_model_name_or_path: None,
            rank_pattern: Patterns::default(),
            alpha_pattern: Patterns::default(),
            layers_to_transform: None,
        }
    }

    /// Read `adapter_config.json` text (`origin` names it in errors), refusing by name
    /// every field set to something this loader would not compute.
    pub fn parse(text: &str, origin: &str) -> Result<LoraConfig> {
        let bad = |message: String| LlmError::Config {
            path: origin.to_string(),
            message,
        };
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        let serde_json::Value::Object(fields) = &value else {
            return Err(bad("expected a JSON object".into()));
        };
        const READ: [&str; 13] = [
            "r",
            "lora_alpha",
            "lora_dropout",
            "target_modules",
            "peft_type",
            "task_type",
            "bias",
            "use_rslora",
            "fan_in_fan_out",
            "base_model_name_or_path",
            "rank_pattern",
            "alpha_pattern",
            "layers_to_transform",
        ];
        for (key, v) in fields {
            if READ.contains(&key.as_str()) || INERT_KEYS.contains(&key.as_str()) || is_off(v) {
                continue;
            }
            return Err(bad(format!(
                "`{key}` = {v} changes what the adapter computes and is not supported here ({})",
                unsupported_key_hint(key)
            )));
        }
        // From the text, not the parsed value: the patterns keep the file's order.
        let cfg: LoraConfig = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        cfg.check(origin)?;
        Ok(cfg)
    }

    /// The full PEFT module name of layer `layer`'s projection `module`.
    fn key(layer: usize, module: &str) -> String {
        proj_path(layer, module)
    }

    /// Whether this config puts an adapter on layer `layer`'s `module`, as PEFT's
    /// `check_target_module_exists` decides (list names, regex, `layers_to_transform`).
    pub fn targets(&self, layer: usize, module: &str) -> Result<bool> {
        let key = Self::key(layer, module);
        Ok(match &self.target_modules {
            TargetModules::Regex(re) => target_regex(re).map_err(LlmError::Invalid)?.is_match(&key),
            TargetModules::List(names) => {
                let found = names
                    .iter()
                    .any(|t| *t == key || key.ends_with(&format!(".{t}")));
                found
                    && match &self.layers_to_transform {
                        None => true,
                        Some(LayerIndexes::One(i)) => *i == layer,
                        Some(LayerIndexes::Many(v)) => v.is_empty() || v.contains(&layer),
                    }
            }
        })
    }

    /// The rank of layer `layer`'s `module`: its `rank_pattern` entry, else `r`.
    pub fn rank(&self, layer: usize, module: &str) -> Result<usize> {
        match self
            .rank_pattern
            .lookup(&Self::key(layer, module), "rank_pattern")?
        {
            Some(r) if r >= 1.0 && r.fract() == 0.0 => Ok(r as usize),
            Some(r) => Err(LlmError::Invalid(format!(
                "rank_pattern gives {} the rank {r}: expected a positive integer",
                Self::key(layer, module)
            ))),
            None => Ok(self.r),
        }
    }

    /// The scale of layer `layer`'s `module`: `alpha / r` (rsLoRA `alpha / √r`) with its
    /// `alpha_pattern` and `rank_pattern` entries.
    pub fn scale_of(&self, layer: usize, module: &str) -> Result<f64> {
        let r = self.rank(layer, module)? as f64;
        let alpha = self
            .alpha_pattern
            .lookup(&Self::key(layer, module), "alpha_pattern")?
            .unwrap_or(self.lora_alpha);
        Ok(if self.use_rslora {
            alpha / r.sqrt()
        } else {
            alpha / r
        })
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
        match &self.target_modules {
            TargetModules::List(names) => {
                for m in names {
                    let last = m.rsplit('.').next().unwrap_or(m);
                    if !PROJ_NAMES.contains(&last) {
                        return bad(format!(
                            "target module `{m}`: expected some of {} (or a full module name ending in one)",
                            PROJ_NAMES.join(", ")
                        ));
                    }
                }
            }
            TargetModules::Regex(re) => {
                if let Err(m) = target_regex(re) {
                    return bad(m);
                }
            }
        }
        for (what, p) in [
            ("rank_pattern", &self.rank_pattern),
            ("alpha_pattern", &self.alpha_pattern),
        ] {
            for (pattern, _) in &p.0 {
                if let Err(m) = pattern_regex(what, pattern) {
                    return bad(m);
                }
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
        for m in PROJ_NAMES {
            if !cfg.targets(i, m)? {
                continue;
            }
            let Some(p) = layer.proj_mut(m) else {
                continue;
            };
            let r = cfg.rank(i, m)?;
            let (out, inp) = p.weight.dims2()?;
            let bound = 1.0 / (inp as f64).sqrt();
            let a: Vec<f32> = (0..r * inp)
                .map(|_| ((rng.uniform() * 2.0 - 1.0) * bound) as f32)
                .collect();
            let a = Var::from_tensor(&Tensor::from_vec(a, (r, inp), &dev)?)?;
            let b = Var::from_tensor(&Tensor::zeros((out, r), p.weight.dtype(), &dev)?)?;
            p.lora = Some(LoraWeights {
                a: a.as_tensor().clone(),
                b: b.as_tensor().clone(),
                scale: cfg.scale_of(i, m)?,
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
    let cfg = LoraConfig::parse(&text, &cfg_path.display().to_string())?;
    let wpath = dir.join("adapter_model.safetensors");
    if !wpath.exists() && dir.join("adapter_model.bin").exists() {
        return Err(LlmError::Read {
            path: dir.join("adapter_model.bin").display().to_string(),
            message: "a pickled PyTorch adapter: save it as safetensors (peft: `model.save_pretrained(dir, safe_serialization=True)`)".into(),
        });
    }
    let tensors = load_safetensors(&wpath)?;
    apply(model, &cfg, &tensors, &wpath.display().to_string())?;
    Ok(cfg)
}

/// Load an adapter from its config and weights in memory (the embedded adapter).
pub fn load_bytes(model: &mut Llama, cfg_json: &str, weights: &[u8]) -> Result<LoraConfig> {
    let cfg = LoraConfig::parse(cfg_json, "embedded adapter_config.json")?;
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
            if !cfg.targets(i, m)? {
                return Err(werr(
                    &an,
                    format!(
                        "adapts {}, which the config's target_modules {:?} does not name",
                        proj_path(i, m),
                        cfg.target_modules
                    ),
                ));
            }
            let r = cfg.rank(i, m)?;
            let (out, inp) = p.weight.dims2()?;
            if a.dims() != [r, inp] {
                return Err(werr(
                    &an,
                    format!("has shape {:?}, expected [{r}, {inp}] (rank {r})", a.dims()),
                ));
            }
            if b.dims() != [out, r] {
                return Err(werr(
                    &bn,
                    format!("has shape {:?}, expected [{out}, {r}] (rank {r})", b.dims()),
                ));
            }
            p.lora = Some(LoraWeights {
                a: a.to_dtype(candle_core::DType::F32)?,
                b: b.to_dtype(candle_core::DType::F32)?,
                scale: cfg.scale_of(i, m)?,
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
    use crate::model::tests::tiny_cfg;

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
        let (base, _) = Llama::init(tiny_cfg(true), 1).unwrap();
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

    /// peft takes the first pattern in the file that matches a module: the order of
    /// `rank_pattern` / `alpha_pattern` is kept, and a pattern matches whole name segments.
    #[test]
    fn patterns_match_as_peft_does() {
        let text = |patterns: &str| {
            format!(
                r#"{{"r": 4, "lora_alpha": 8, "target_modules": ["q_proj"], "alpha_pattern": {patterns}}}"#
            )
        };
        let first = LoraConfig::parse(
            &text(r#"{"q_proj": 2, "layers.1.self_attn.q_proj": 6}"#),
            "t",
        )
        .unwrap();
        let second = LoraConfig::parse(
            &text(r#"{"layers.1.self_attn.q_proj": 6, "q_proj": 2}"#),
            "t",
        )
        .unwrap();
        assert_eq!(first.scale_of(1, "q_proj").unwrap(), 0.5);
        assert_eq!(second.scale_of(1, "q_proj").unwrap(), 1.5);
        assert_eq!(second.scale_of(0, "q_proj").unwrap(), 0.5);
        // `proj` is not a whole segment of `q_proj`: no match, the default alpha.
        let partial = LoraConfig::parse(&text(r#"{"proj": 2}"#), "t").unwrap();
        assert_eq!(partial.scale_of(0, "q_proj").unwrap(), 2.0);
        let bad = LoraConfig::parse(&text(r#"{"(q_proj": 2}"#), "t")
            .unwrap_err()
            .to_string();
        assert!(bad.contains("(q_proj"), "{bad}");
    }

    #[test]
    fn adapter_errors_name_the_problem() {
        let (mut m, _) = Llama::init(tiny_cfg(true), 1).unwrap();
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
        if let TargetModules::List(v) = &mut bad.target_modules {
            v.push("wq".into());
        }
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
