//! One module per subcommand.
pub mod bench;
pub mod calibrate;
pub mod comfort;
pub mod config;
pub mod data;
pub mod labels;
pub mod llm;
pub mod mask;
pub mod maskservice;
pub mod pipeline;
pub mod replay;
pub mod sim;
pub mod soak;
pub mod train;
pub mod tune;
pub mod tunnel;
