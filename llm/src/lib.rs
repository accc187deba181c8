//! The mask language model: a Llama-architecture decoder in candle with a preallocated KV
//! cache and batched left-padded inference ([`model`]), LoRA adapters in the PEFT format
//! ([`lora`]), rotary embeddings as configs describe them ([`rope`]), the fast CPU
//! inference engine ([`engine`], [`fused`]), tokenizers ([`tokenizer`]), prompt templates
//! ([`template`]) and the training corpus ([`corpus`]), the output grammar for constrained
//! decoding ([`grammar`]) and the decoder that serves masks ([`decode`]), the direct-LLM controller ([`direct`]), fine-tuning
//! ([`train`]), the LLaMA-Factory dataset export ([`export`]), and the factory that builds
//! every mask source `[mask_service] source` names ([`factory`]).
//!
//! The mask service and the learner know none of this: they take an
//! `Arc<dyn hvacrl_mask::source::MaskSource>`, which [`decode::LlmModel`] is.

// Zone-indexed code reads clearer with explicit indices across parallel arrays.
#![allow(clippy::needless_range_loop)]

pub mod corpus;
pub mod decode;
pub mod direct;
pub mod embedded;
pub mod engine;
pub mod eval;
pub mod export;
pub mod factory;
pub mod fused;
pub mod grammar;
pub mod lora;
pub mod model;
pub mod rope;
pub mod template;
pub mod tokenizer;
pub mod train;

pub use model::{Llama, LlamaConfig, LlmError};
