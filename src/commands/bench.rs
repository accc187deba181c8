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
    /// DQN gradient updates per second over the 16,384-way head at batch 64 and 256, with
    /// full masks (plain DQN) and narrow masks (masked DQN).
    Learner {
        /// Updates timed per configuration.
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..))]
        updates: u32,
        /// Untimed updates first (1,000 reaches a training run's steady state).
        #[arg(long, default_value_t = 1000)]
        warmup: u32,
        /// Print JSON (`batch_64.updates_per_s` is the plain-DQN figure).
        #[arg(long)]
        json: bool,
    },
    /// The mask language model: latency of one uncached mask at batch 1 (p50, p99) and
    /// masks/s at batch 8, 32 and 128, on the held-out days' states, beside the kNN source.
    Mask {
        /// Multiplies the timed queries (100) and batches.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        scale: u32,
        /// Base model directory (default: the embedded model).
        #[arg(long)]
        base: Option<std::path::PathBuf>,
        /// LoRA adapter directory.
        #[arg(long)]
        adapter: Option<std::path::PathBuf>,
        /// Print JSON (`batch_1.p50_ms`, `batch_32.masks_per_s`, ...).
        #[arg(long)]
        json: bool,
    },
}

pub fn run(ctx: &Context, cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Mask {
            scale,
            base,
            adapter,
            json,
        } => {
            use crate::commands::llm::{decode_options, load_model, LlmData};
            use hvacrl_mask::llm::corpus::Task;
            let data = LlmData::load(ctx)?;
            let model = load_model(base.as_deref(), adapter.as_deref(), Task::Mask)?;
            let lm = hvacrl_mask::llm::decode::LlmModel::new(
                &model,
                Task::Mask,
                decode_options(&data.cfg),
            )?;
            let knn = hvacrl_mask::source::KnnSource::new(data.index.clone());
            let windows: Vec<_> = data.test.iter().map(|l| l.obs).collect();
            if windows.is_empty() {
                anyhow::bail!("no held-out states to benchmark on");
            }
            let r = hvacrl_bench::mask::bench_mask(&lm, &knn, &windows, scale as usize);
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "mask model ({} parameters, {} threads, {}-token cached prefix, prompt of {} window step(s)):",
                    model.cfg.parameters(),
                    r.threads,
                    r.prefix_tokens,
                    data.cfg.llm.prompt_steps
                );
                println!(
                    "  batch 1: p50 {:.2} ms, p99 {:.2} ms, {:.0} masks/s ({} queries)",
                    r.batch_1.p50_ms, r.batch_1.p99_ms, r.batch_1.masks_per_s, r.batch_1.queries
                );
                for b in [&r.batch_8, &r.batch_32, &r.batch_128] {
                    println!(
                        "  batch {:3}: {:.0} masks/s ({:.1} ms per batch)",
                        b.batch, b.masks_per_s, b.ms_per_batch
                    );
                }
                println!("  kNN source: {:.1} µs per mask", r.knn_us_per_mask);
            }
        }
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
        BenchCmd::Learner {
            updates,
            warmup,
            json,
        } => {
            use hvacrl_bench::learner::{learner_updates, narrow_mask};
            use hvacrl_schema::Mask;
            let mut out = serde_json::Map::new();
            let mut rows = Vec::new();
            for b in [64usize, 256] {
                let full = learner_updates(b, Mask::FULL, updates, warmup);
                let narrow = learner_updates(b, narrow_mask(), updates, warmup);
                out.insert(
                    format!("batch_{b}"),
                    serde_json::json!({
                        "updates_per_s": full.updates_per_s,
                        "ms_per_update": full.ms_per_update,
                        "masked_updates_per_s": narrow.updates_per_s,
                        "masked_ms_per_update": narrow.ms_per_update,
                        "threads": full.threads,
                    }),
                );
                rows.push(full);
                rows.push(narrow);
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&out)?);
            } else {
                println!("batch  masks   updates/s  ms/update  threads");
                for r in &rows {
                    println!(
                        "{:5}  {:6}  {:9.1}  {:9.2}  {}",
                        r.batch, r.masks, r.updates_per_s, r.ms_per_update, r.threads
                    );
                }
            }
        }
    }
    Ok(())
}
