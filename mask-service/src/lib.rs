//! Feasible-action masks for the hierarchical controller (DESIGN.md, `mask-service/`).
//!
//! This crate will hold the kNN feasible-action labels mined from the record, the prompt
//! and JSON formats with the strict mask parser, the Llama-architecture mask model
//! (candle) with LoRA fine-tuning, the mask cache and the batched mask service. None of it
//! exists yet: see the open issues for labels (#4), the language model (#5) and the
//! service (#6). Until then masks come from [`hvacrl_schema::Mask`] directly.
