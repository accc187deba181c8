//! `hvacrl replay check FILE`: integrity of a replay file.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Subcommand;
use hvacrl_learner::replay::check;

use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum ReplayCmd {
    /// Verify a replay file (header, schema fingerprint, commit records, every committed
    /// block's checksum) without changing it; exit non-zero when it is foreign, truncated,
    /// corrupt, or has blocks that a learner would discard on open.
    Check {
        /// The replay file.
        file: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(_ctx: &Context, cmd: ReplayCmd) -> Result<()> {
    match cmd {
        ReplayCmd::Check { file, json } => {
            let report = check(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{report}");
            }
            if !report.is_clean() {
                bail!(
                    "{}: not clean: {} block(s) failed their checksum, {} of 2 commit records valid (see the report above)",
                    file.display(),
                    report.blocks_failed,
                    report.commit_records_valid
                );
            }
        }
    }
    Ok(())
}
