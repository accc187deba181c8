//! The shipped model: the pretrained base (`data/llm/base`, Hugging Face layout) and its
//! two LoRA adapters (`data/llm/mask-lora`, `data/llm/direct-lora`, PEFT layout), built
//! into the binary so that the main job needs no training. `hvacrl llm pretrain` and
//! `hvacrl llm finetune --out data/llm/…` regenerate them.

use super::corpus::Task;
use super::decode::{DecodeOptions, LlmModel};
use super::lora;
use super::model::{Llama, LlamaConfig, LlmError, Result};

const BASE_CONFIG: &str = include_str!("../../data/llm/base/config.json");
const BASE_WEIGHTS: &[u8] = include_bytes!("../../data/llm/base/model.safetensors");
const MASK_CONFIG: &str = include_str!("../../data/llm/mask-lora/adapter_config.json");
const MASK_WEIGHTS: &[u8] = include_bytes!("../../data/llm/mask-lora/adapter_model.safetensors");
const DIRECT_CONFIG: &str = include_str!("../../data/llm/direct-lora/adapter_config.json");
const DIRECT_WEIGHTS: &[u8] =
    include_bytes!("../../data/llm/direct-lora/adapter_model.safetensors");

/// Bytes of the embedded weights (base + both adapters).
pub fn size_bytes() -> usize {
    BASE_WEIGHTS.len() + MASK_WEIGHTS.len() + DIRECT_WEIGHTS.len()
}

/// The embedded base model.
pub fn base() -> Result<Llama> {
    let cfg: LlamaConfig = serde_json::from_str(BASE_CONFIG).map_err(|e| LlmError::Config {
        path: "embedded data/llm/base/config.json".into(),
        message: e.to_string(),
    })?;
    Llama::from_bytes(
        cfg,
        BASE_WEIGHTS,
        "embedded data/llm/base/model.safetensors",
    )
}

/// The embedded base with `task`'s adapter (not merged).
pub fn model(task: Task) -> Result<Llama> {
    let mut m = base()?;
    match task {
        Task::Mask => lora::load_bytes(&mut m, MASK_CONFIG, MASK_WEIGHTS)?,
        Task::Direct => lora::load_bytes(&mut m, DIRECT_CONFIG, DIRECT_WEIGHTS)?,
    };
    Ok(m)
}

/// The embedded model ready to decode `task`.
pub fn llm(task: Task, opts: DecodeOptions) -> Result<LlmModel> {
    Ok(LlmModel::new(&model(task)?, task, opts)?.with_version(weights_checksum(task)))
}

/// The version [`llm`] reports for `task` with `opts`, without loading the model.
pub fn llm_version(task: Task, opts: &DecodeOptions) -> u64 {
    super::decode::model_version(weights_checksum(task), opts)
}

/// FNV-1a over the embedded base's weights (for a model of the embedded base with another
/// adapter).
pub fn base_checksum() -> u64 {
    hvacrl_schema::checksum64(BASE_WEIGHTS)
}

/// FNV-1a over the embedded base and `task`'s adapter weights.
pub fn weights_checksum(task: Task) -> u64 {
    let adapter = match task {
        Task::Mask => MASK_WEIGHTS,
        Task::Direct => DIRECT_WEIGHTS,
    };
    hvacrl_schema::checksum64(BASE_WEIGHTS) ^ hvacrl_schema::checksum64(adapter).rotate_left(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_mask::parse::{parse_action_output, parse_mask_output};
    use hvacrl_schema::layout::{self, OBS_DIM};

    #[test]
    fn embedded_weights_load_and_give_valid_masks_and_actions() {
        assert!(size_bytes() < 8 << 20, "a few MB: {}", size_bytes());
        let mut w = [0f32; OBS_DIM];
        for k in 0..layout::WINDOW {
            let s = &mut w[k * layout::STEP_DIM..(k + 1) * layout::STEP_DIM];
            for z in 0..7 {
                s[layout::ZONE_TEMP.offset + z] = 25.5 + z as f32 * 0.3;
                s[layout::OCCUPANCY.offset + z] = (z % 2) as f32;
                s[layout::PREV_LEVELS.offset + z] = (z % 3) as f32;
            }
            s[layout::OUTDOOR_TEMP.offset] = 31.0;
            s[layout::TIME.offset] = 0.5;
            s[layout::TIME.offset + 1] = -0.8;
        }
        let lm = llm(Task::Mask, DecodeOptions::default()).unwrap();
        let d = lm.generate(&[w, w]).unwrap();
        assert_eq!(d[0], d[1]);
        let m = parse_mask_output(&d[0].text).unwrap().mask;
        assert!(m.product_size() >= 1);
        let lm = llm(Task::Direct, DecodeOptions::default()).unwrap();
        let d = lm.generate(&[w]).unwrap();
        assert!(parse_action_output(&d[0].text).is_ok(), "{}", d[0].text);
    }
}
