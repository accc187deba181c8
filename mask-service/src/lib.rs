//! Feasible-action masks for the hierarchical controller (docs/ARCHITECTURE.md, `mask-service/`).
//!
//! - [`dataset`]: the record's 5-minute state–action dataset, with a rule per column for
//!   missing values;
//! - [`knn`]: the kNN feasible-action sets (the paper's SFT labels) and their statistics;
//! - [`prompt`]: the prompt (instruction, domain knowledge, the 5-step window, the schema)
//!   and the rule-based analysis of the targets;
//! - [`parse`]: the strict parser of model output, shared by everything that reads it;
//! - [`export`]: the record's train/held-out split, its kNN labels and the labels file;
//! - [`planner_labels`]: feasible sets from the planner's regrets on the training days,
//!   their file and the `planner` source;
//! - [`factory`]: the sources that need no language model, built from the configuration;
//! - [`source`]: the [`source::MaskSource`] trait and the kNN, full and fixed sources (the
//!   language model, `hvacrl_llm`, is one more implementation of it);
//! - [`cache`]: the discretised-state mask cache and [`cache::CachedSource`];
//! - [`service`]: the batched mask service over iceoryx2 or a thread, and [`client`], its
//!   client with timeout and fallback;
//! - [`stats`]: lock-free latency histograms.

// Zone-indexed code reads clearer with explicit indices across parallel arrays.
#![allow(clippy::needless_range_loop)]

pub mod cache;
pub mod client;
pub mod dataset;
pub mod export;
pub mod factory;
pub mod knn;
pub mod parse;
pub mod planner_labels;
pub mod prompt;
pub mod service;
pub mod source;
pub mod stats;

pub use parse::{
    parse_action_output, parse_action_output_with, parse_mask_output, parse_mask_output_with,
    render_action_output, render_mask_output, ParseError, ParseLimits, ParsedAction, ParsedOutput,
};
