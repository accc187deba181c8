//! `hvacrl data report`: what the loader read, dropped and filled.

use anyhow::Result;
use clap::Subcommand;

use hvacrl_sim::record::BadRowPolicy;

use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum DataCmd {
    /// Load the record and print its data-quality report.
    Report {
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
        /// Refuse the record at the first row that would be dropped or repaired (wrong field
        /// count, bad date or time), naming file, line and column, instead of counting it.
        #[arg(long)]
        strict: bool,
    },
}

pub fn run(ctx: &Context, cmd: DataCmd) -> Result<()> {
    match cmd {
        DataCmd::Report { json, strict } => {
            let cfg = ctx.config()?;
            let policy = if strict {
                BadRowPolicy::Error
            } else {
                BadRowPolicy::DropAndCount
            };
            let record = ctx.record_with_policy(&cfg, policy)?;
            if json {
                println!("{}", record.quality().to_json());
            } else {
                println!("{}", record.quality());
            }
        }
    }
    Ok(())
}
