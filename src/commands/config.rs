//! `hvacrl config show | check FILE`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;
use hvacrl_config::Config;

use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum ConfigCmd {
    /// Print the effective configuration (defaults, shipped calibration, saved fit, --config).
    Show,
    /// Validate a configuration file: exit 0 when valid, else print what is wrong.
    Check {
        /// The file to check.
        file: PathBuf,
    },
    /// Print the commented default configuration (a starting point for your own file).
    Defaults,
}

pub fn run(ctx: &Context, cmd: ConfigCmd) -> Result<()> {
    match cmd {
        ConfigCmd::Show => {
            let cfg = ctx.config()?;
            print!("{}", cfg.to_toml_string());
        }
        ConfigCmd::Check { file } => {
            Config::load(&file)?;
            println!("{}: ok", file.display());
        }
        ConfigCmd::Defaults => print!("{}", hvacrl_config::DEFAULTS_TOML),
    }
    Ok(())
}
