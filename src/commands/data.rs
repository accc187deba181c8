//! `hvacrl data report`: what the loader read, dropped and filled.

use anyhow::Result;
use clap::Subcommand;

use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum DataCmd {
    /// Load the record and print its data-quality report.
    Report {
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(ctx: &Context, cmd: DataCmd) -> Result<()> {
    match cmd {
        DataCmd::Report { json } => {
            let cfg = ctx.config()?;
            let record = ctx.record(&cfg)?;
            if json {
                println!("{}", record.quality().to_json());
            } else {
                println!("{}", record.quality());
            }
        }
    }
    Ok(())
}
