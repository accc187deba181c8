//! `hvacrl labels build`: kNN feasible-action labels and the fine-tuning dataset.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;
use hvacrl_mask::export::write_dataset;

use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum LabelsCmd {
    /// Mine the record's 5-minute state–action dataset, label every state with its kNN
    /// feasible sets, and write the fine-tuning dataset (Alpaca JSONL for LLaMA-Factory,
    /// with dataset_info.json, and labels.bin for hvacrl's own training).
    Build {
        /// Output directory.
        #[arg(long, default_value = "runs/labels")]
        out: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(ctx: &Context, cmd: LabelsCmd) -> Result<()> {
    match cmd {
        LabelsCmd::Build { out, json } => {
            let cfg = ctx.config()?;
            let record = ctx.record(&cfg)?;
            let r = write_dataset(&record, &cfg, &out)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
                return Ok(());
            }
            println!(
                "{} labelled states (k = {}, tau = {}): train {} ({} days), val {} ({}), test {} ({})",
                r.samples,
                r.k,
                r.tau,
                r.train_samples,
                r.train_days.len(),
                r.val_samples,
                r.val_days.join(", "),
                r.test_samples,
                r.test_days.join(", ")
            );
            let sizes: Vec<String> = r
                .stats
                .mean_set_size
                .iter()
                .map(|s| format!("{s:.2}"))
                .collect();
            println!("mean set size per FCU: {}", sizes.join(" "));
            println!(
                "remaining joint-action share: mean {:.2} %, max {:.2} %, min {:.2} %  (paper: 18.44 / 42.19 / 5.27 %)",
                100.0 * r.stats.mean_remaining_share,
                100.0 * r.stats.max_remaining_share,
                100.0 * r.stats.min_remaining_share
            );
            println!(
                "logged action inside its own set: {:.1} % of steps",
                100.0 * r.stats.logged_action_in_set
            );
            println!(
                "dropped steps (no FCU action known): {} of {}",
                r.dataset.dropped_no_action, r.dataset.steps_considered
            );
            println!("written to {}", out.display());
        }
    }
    Ok(())
}
