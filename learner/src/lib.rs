//! Learning and evaluation (DESIGN.md, `learner/`): the masked DQN and the paper's
//! baselines, the memory-mapped replay buffer, checkpoints, evaluation and the paper's
//! tables and figures, and the training pipeline's workers, learner and transports.

pub mod agents;
pub mod baselines;
pub mod checkpoint;
pub mod dqn;
pub mod error;
pub mod eval;
pub mod mpc;
pub mod nn;
pub mod nstep;
pub mod pg;
pub mod pipeline;
pub mod qhead;
pub mod replay;
pub mod report;
pub mod results;
pub mod session;
pub mod teacher;
pub mod train;

#[cfg(test)]
pub(crate) mod testing {
    //! Test support shared by the modules' tests.

    use std::sync::Arc;

    use hvacrl_config::Config;
    use hvacrl_sim::episode::DayLibrary;
    use hvacrl_sim::record::{DataSource, Record};

    /// The days of the embedded record under `cfg`.
    pub(crate) fn embedded_library(cfg: &Config) -> Arc<DayLibrary> {
        let record = Record::load(&DataSource::Embedded).expect("embedded record");
        Arc::new(DayLibrary::build(&record, cfg).expect("days"))
    }
}
