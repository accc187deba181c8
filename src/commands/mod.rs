//! One module per subcommand (none imports another: shared flags are in `crate::args`,
//! the terminal display in `crate::display`).
pub mod bench;
pub mod calibrate;
pub mod comfort;
pub mod config;
pub mod data;
pub mod labels;
pub mod llm;
pub mod mask;
pub mod maskservice;
pub mod replay;
pub mod sim;
pub mod train;
pub mod tune;
pub mod tunnel;
pub mod workers;
