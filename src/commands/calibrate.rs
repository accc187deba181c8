//! `hvacrl calibrate`: fit the zone parameters to the record.

use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::Args;
use hvacrl_sim::calibration::{calibrate, RmseReport};
use hvacrl_sim::episode::DayLibrary;
use indicatif::{ProgressBar, ProgressStyle};

use crate::context::Context;

#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
    /// Where to save the fitted parameters (default: <data.output_dir>/<calibration.fitted_file>,
    /// which later commands then use by default).
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

fn zones_line(r: &RmseReport) -> String {
    r.zone_rmse_c
        .iter()
        .map(|x| x.map_or("   -  ".to_string(), |v| format!("{v:6.3}")))
        .collect::<Vec<_>>()
        .join(" ")
}

pub fn run(ctx: &Context, a: CalibrateArgs) -> Result<()> {
    // Start from the nameplate values, so "before" means uncalibrated.
    let cfg = ctx.nameplate_config()?;
    let record = ctx.record(&cfg)?;
    let library = DayLibrary::build(&record, &cfg)?;
    // A progress bar on a terminal; nothing when stderr is redirected or with --json.
    let bar = if a.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(cfg.calibration.max_iterations as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "calibrating {bar:30} {pos}/{len} LM iterations, {msg} [{elapsed}]",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let report = calibrate(&cfg, &library, |it, cost| {
        bar.set_position(it as u64);
        bar.set_message(format!("squared error {cost:.1} K²"));
    })?;
    bar.finish_and_clear();
    let default_path = ctx.fitted_path(&cfg);
    let path = a.out.unwrap_or_else(|| default_path.clone());
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&path, report.fitted.to_toml())
        .with_context(|| format!("writing {}", path.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "calibration: {} LM iterations, squared error {:.1} -> {:.1} K²",
        report.iterations, report.initial_cost, report.final_cost
    );
    println!("fitted zones: {:?}", report.identifiable_zones);
    for (z, why) in &report.unidentifiable_zones {
        println!("not fitted: zone {z}: {why}");
    }
    println!("zone temperature RMSE, °C        zone 1 zone 2 zone 3 zone 4 zone 5 zone 6 zone 7 | mean (fitted zones)");
    for (name, r) in [
        ("training days, before", &report.train_before),
        ("training days, after ", &report.train),
        ("held-out days, before", &report.heldout_before),
        ("held-out days, after ", &report.heldout),
    ] {
        println!("  {name}         {} | {:.3}", zones_line(r), r.mean_rmse_c);
    }
    println!("held-out days: {}", report.heldout.days.join(", "));
    if path == default_path {
        println!(
            "fitted parameters written to {} (used by default from now on)",
            path.display()
        );
    } else {
        println!(
            "fitted parameters written to {} (use them with --config {0}, or save to {} to make them the default)",
            path.display(),
            default_path.display()
        );
    }
    Ok(())
}
