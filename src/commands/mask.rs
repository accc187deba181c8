//! `hvacrl mask parse`: check one model output against the strict schema.

use std::io::Read;

use anyhow::{Context as _, Result};
use clap::Subcommand;
use hvacrl_mask::parse::parse_mask_output_with;

use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum MaskCmd {
    /// Read one model output on stdin; print the mask and the sets, or the error (exit 1).
    Parse {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(_ctx: &Context, cmd: MaskCmd) -> Result<()> {
    match cmd {
        MaskCmd::Parse { json } => {
            let mut input = Vec::new();
            std::io::stdin()
                .read_to_end(&mut input)
                .context("reading stdin")?;
            let parsed = parse_mask_output_with(&input, &Default::default())?;
            let mask = parsed.mask;
            if json {
                let sets: Vec<Vec<u8>> = (0..7).map(|z| mask.zone_levels(z).collect()).collect();
                println!(
                    "{}",
                    serde_json::json!({
                        "mask": mask.bits(),
                        "mask_hex": format!("{:#09x}", mask.bits()),
                        "sets": sets,
                        "remaining_share": mask.remaining_share(),
                        "analysis": parsed.analysis,
                    })
                );
            } else {
                println!("mask {:#09x}: {mask}", mask.bits());
                println!(
                    "remaining share {:.2} % ({} of 16384 joint actions)",
                    100.0 * mask.remaining_share(),
                    mask.product_size()
                );
            }
        }
    }
    Ok(())
}
