//! hvacrl's top floor below the command line: experiments and the processes that run them.
//!
//! - [`experiment`]: the algorithm registry ([`experiment::Algo`]), the split of the record
//!   into training and held-out days that keeps the held-out days' operator actions out of
//!   the masks ([`experiment::setup_with`]), training every algorithm and seed, evaluating
//!   every controller on the held-out days, run directories, seeds side by side.
//! - [`launch`]: starting the training pipeline (`hvacrl_pipeline`, the data plane) in its
//!   layouts (one process, processes, remote workers) and jobs.
//! - [`supervise`]: child processes, their parent-death signal, restarts, stopping and CPU
//!   accounting; with [`interrupt`] (SIGINT / SIGTERM) the one home of process-control
//!   `unsafe`.
//! - [`runlock`] and [`disk`]: runs that cannot hurt each other (one holder per run, seed and
//!   service) or themselves (refused before a disk fills).
//! - [`context`]: the effective configuration and the record, loaded once per command.
//! - [`observe`]: how a run reports progress ([`observe::Observer`]); the terminal display is
//!   the binary's.
//!
//! Mask sources built from the configuration live in `hvacrl_llm::factory`; the learners in
//! `hvacrl_learner`, the report in `hvacrl_report`.

pub mod context;
pub mod disk;
pub mod experiment;
pub mod interrupt;
pub mod launch;
pub mod observe;
pub mod runlock;
pub mod supervise;

pub use context::Context;
