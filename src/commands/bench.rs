//! `hvacrl bench sim`: simulator throughput on one core.

use std::sync::Arc;

use anyhow::Result;
use clap::Subcommand;
use hvacrl_bench::sim::{sim_throughput, Workload};
use hvacrl_sim::episode::DayLibrary;

use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum BenchCmd {
    /// Control steps per second for one environment (hydraulics and comfort included),
    /// and the share of time in hydraulics, comfort and zones.
    Sim {
        /// Episodes per workload (120 control steps each).
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..))]
        episodes: u32,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(ctx: &Context, cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Sim { episodes, json } => {
            let cfg = ctx.config()?;
            let record = ctx.record(&cfg)?;
            let lib = Arc::new(DayLibrary::build(&record, &cfg)?);
            let results = [Workload::Record, Workload::Random]
                .into_iter()
                .map(|w| sim_throughput(&cfg, lib.clone(), w, episodes, 0))
                .collect::<Result<Vec<_>, _>>()?;
            if json {
                println!("{}", serde_json::to_string_pretty(&results)?);
            } else {
                println!("workload  control steps/s  µs/step  hydraulics  comfort  zones+water  Newton solves");
                for r in &results {
                    println!(
                        "{:8}  {:15.0}  {:7.2}  {:9.1}%  {:6.1}%  {:10.1}%  {}",
                        format!("{:?}", r.workload).to_lowercase(),
                        r.control_steps_per_s,
                        r.step_us,
                        100.0 * r.share_hydraulics,
                        100.0 * r.share_comfort,
                        100.0 * r.share_zones_and_water,
                        r.newton_solves
                    );
                }
            }
        }
    }
    Ok(())
}
