//! The mask language model (issue #5): a Llama-architecture decoder in candle with a
//! preallocated KV cache and batched left-padded inference ([`model`]), LoRA adapters in
//! the PEFT format ([`lora`]), rotary embeddings as configs describe them ([`rope`]), the fast CPU inference engine ([`engine`]), tokenizers ([`tokenizer`]), prompt templates ([`template`]), the output grammar for
//! constrained decoding ([`grammar`]).

pub mod corpus;
pub mod decode;
pub mod embedded;
pub mod engine;
pub mod eval;
pub mod fused;
pub mod grammar;
pub mod lora;
pub mod model;
pub mod rope;
pub mod template;
pub mod tokenizer;
pub mod train;

pub use model::{Llama, LlamaConfig, LlmError};
