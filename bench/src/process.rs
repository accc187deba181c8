//! Process helpers shared by `hvacrl bench soak` and the whole-process tests: the
//! supervisor's ([`hvacrl_run::supervise`]).

pub use hvacrl_run::supervise::alive;
