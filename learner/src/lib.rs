//! Learning and evaluation (DESIGN.md, `learner/`).
//!
//! This crate will hold the masked DQN and the paper's baselines, the memory-mapped replay
//! buffer, checkpoints, evaluation and the paper's tables and figures, and the run
//! orchestrator. So far only the replay buffer exists ([`replay`]); for the rest see the
//! open issues for the learner (#7) and the pipeline (#8). Until then `hvacrl sim` runs the
//! fixed policies of `hvacrl_sim::policy`.

pub mod replay;
