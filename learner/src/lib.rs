//! Learning (docs/ARCHITECTURE.md, `learner/`): the networks, the masked DQN (factored and
//! joint heads) and the policy-gradient baselines, the memory-mapped replay buffer, n-step
//! returns, checkpoints and run sessions, the teacher's labels, the controllers evaluation
//! runs and the results files. The training pipeline that feeds it is `hvacrl_pipeline`'s,
//! the report on its results `hvacrl_report`'s; it links neither candle nor the language
//! model.

pub mod agents;
pub mod baselines;
pub mod checkpoint;
pub mod dqn;
pub mod error;
pub mod eval;
pub mod nn;
pub mod nstep;
pub mod pg;
pub mod qhead;
pub mod replay;
pub mod results;
pub mod session;
pub mod teacher;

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
