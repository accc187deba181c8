//! End-to-end benchmarks behind `hvacrl bench …`, shared with the criterion benches.
//!
//! Timings are wall-clock on one thread (the simulator step is single-threaded; run with
//! nothing else on the core for stable numbers).

pub mod end_to_end;
pub mod learner;
pub mod mask;
pub mod mask_service;
pub mod pipeline;
pub mod process;
/// The simulator's throughput (it lives with the simulator, which the Python package's
/// benchmark also measures it from).
pub use hvacrl_sim::throughput as sim;
pub mod soak;
pub mod tunnel;
