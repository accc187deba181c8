//! `hvacrl`: one command line for the whole system.
//!
//! This crate is arguments, their conversion to the library crates' specs, and rendering
//! (progress bars, tables): `commands/` has one module per subcommand, none of which imports
//! another; the flags several commands share are in `args`, the terminal display in
//! `display`. The work itself is in the library crates: experiments, the pipeline and
//! process supervision in `hvacrl_run`, mask sources in `hvacrl_mask::factory`.

mod args;
mod commands;
mod display;

// The run crate's modules under the names every command uses.
pub(crate) use hvacrl_run::{context, interrupt, runlock};

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// LLM-guided reinforcement-learning control of a 7-zone fan-coil office.
#[derive(Parser, Debug)]
#[command(name = "hvacrl", version, about, long_about = None)]
struct Cli {
    /// Configuration file (any subset of the keys `hvacrl config show` prints).
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Building record directory (layout of data/building-2021-08); default: the copy
    /// embedded in the binary, or `data.record_dir` of the config.
    #[arg(long, global = true, value_name = "DIR")]
    data: Option<PathBuf>,
    /// Task preset: "hvac" (the whole HVAC power, the default), "paper" (the paper code's
    /// fan-power reward) or "none"; overrides `[task] preset` of the config file.
    #[arg(long, global = true, value_name = "NAME")]
    task_preset: Option<String>,
    /// Mask source of every command (`knn`, `planner`, `llm`, `cache+llm`, `full`,
    /// `fixed`); overrides `[mask_service] source`.
    #[arg(long, global = true, value_name = "NAME", value_parser = args::mask_source)]
    mask_source: Option<hvacrl_config::MaskSourceName>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The main job: train masked DQN and DQN on the record, evaluate them with the
    /// baselines on the held-out days, print the comparison and write the report.
    Train(commands::train::TrainArgs),
    /// Re-evaluate a run's checkpoints and the baselines on the held-out days.
    Eval(commands::train::EvalArgs),
    /// Rebuild a run's tables (Markdown, CSV) and figures (PNG) from its saved results.
    Report(commands::train::ReportArgs),
    /// Show or check the configuration.
    #[command(subcommand)]
    Config(commands::config::ConfigCmd),
    /// The building record: data-quality report.
    #[command(subcommand)]
    Data(commands::data::DataCmd),
    /// PMV and PPD (ISO 7730) for one set of conditions.
    Comfort(commands::comfort::ComfortArgs),
    /// Simulate one recorded day under a fixed policy.
    Sim(commands::sim::SimArgs),
    /// Fit the zone parameters to the record and report the temperature error.
    Calibrate(commands::calibrate::CalibrateArgs),
    /// The tuned rule baseline: search the thermostat grid on the training days under the
    /// task's reward, and sweep the energy weight.
    TuneRule(commands::tune::TuneArgs),
    /// Feasible-action labels (kNN) and the fine-tuning dataset.
    #[command(subcommand)]
    Labels(commands::labels::LabelsCmd),
    /// The mask language model: pretrain, LoRA fine-tune, evaluate.
    #[command(subcommand)]
    Llm(commands::llm::LlmCmd),
    /// Mask tools: check a model output against the strict schema.
    #[command(subcommand)]
    Mask(commands::mask::MaskCmd),
    /// The batched mask service of a run (iceoryx2 request/response on `<run>/mask`).
    MaskService(commands::maskservice::MaskServiceArgs),
    /// One simulator worker process of a pipeline run (started by `hvacrl train --workers N
    /// --processes`).
    SimWorker(commands::workers::SimWorkerArgs),
    /// Carry a pipeline run's services to and from other hosts (iceoryx2's link tunnel over
    /// Zenoh): its policy snapshots, remote workers' transitions and their receipts.
    Tunnel(commands::tunnel::TunnelArgs),
    /// Simulator workers on this host for a learner on another (`hvacrl train
    /// --remote-workers`): a tunnel, a mask service and the workers, supervised.
    Workers(commands::workers::WorkersArgs),
    /// The memory-mapped replay file: check its integrity.
    #[command(subcommand)]
    Replay(commands::replay::ReplayCmd),
    /// Benchmarks (simulator throughput, learner updates).
    #[command(subcommand)]
    Bench(commands::bench::BenchCmd),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Processes that hold Zenoh connections: the tunnel, and the benchmark of it.
    let networked = matches!(
        cli.command,
        Command::Tunnel(_) | Command::Bench(commands::bench::BenchCmd::Tunnel { .. })
    );
    hvacrl_run::supervise::prepare_process(networked);
    {
        use tracing_subscriber::prelude::*;
        // Zenoh's TLS and QUIC links report a refused handshake as a warning with a hint
        // about open files; the tunnel's refusal layer logs it as what it is, so it is not
        // shown twice.
        let filter =
            tracing_subscriber::EnvFilter::try_from_env("HVACRL_LOG").unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new(
                    "warn,zenoh_link_tls=error,zenoh_link_commons::quic=error",
                )
            });
        tracing_subscriber::registry()
            .with(
                tracing_subscriber::fmt::layer()
                    .with_writer(std::io::stderr)
                    .with_filter(filter),
            )
            .with(hvacrl_tunnel::refusal_layer())
            .init();
    }
    let ctx = context::Context::new(cli.config, cli.data, cli.task_preset)
        .with_mask_source(cli.mask_source);
    let result = match cli.command {
        Command::Train(a) => commands::train::train(&ctx, a),
        Command::Eval(a) => commands::train::eval(&ctx, a),
        Command::Report(a) => commands::train::report(&ctx, a),
        Command::Config(c) => commands::config::run(&ctx, c),
        Command::Data(c) => commands::data::run(&ctx, c),
        Command::Comfort(a) => commands::comfort::run(&ctx, a),
        Command::Sim(a) => commands::sim::run(&ctx, a),
        Command::Calibrate(a) => commands::calibrate::run(&ctx, a),
        Command::TuneRule(a) => commands::tune::run(&ctx, a),
        Command::Labels(c) => commands::labels::run(&ctx, c),
        Command::Llm(c) => commands::llm::run(&ctx, c),
        Command::Mask(c) => commands::mask::run(&ctx, c),
        Command::MaskService(a) => commands::maskservice::run(&ctx, a),
        Command::SimWorker(a) => commands::workers::sim_worker(&ctx, a),
        Command::Tunnel(a) => commands::tunnel::run(&ctx, a),
        Command::Workers(a) => commands::workers::remote_workers(&ctx, a),
        Command::Replay(c) => commands::replay::run(&ctx, c),
        Command::Bench(c) => commands::bench::run(&ctx, c),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => match e.downcast_ref::<interrupt::Interrupted>() {
            Some(i) => {
                eprintln!("{i}");
                ExitCode::from(130)
            }
            None => {
                eprintln!("error: {}", chain(&e));
                ExitCode::FAILURE
            }
        },
    }
}

/// An error and its causes, `: `-separated (as anyhow's `{:#}`), leaving out a cause whose
/// text the message before it already carries (errors that print their source as well as
/// returning it, such as iceoryx2's inside `hvacrl_ipc::IpcError`).
fn chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    let mut last = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !last.is_empty() && last.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
        last = text;
    }
    out
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// clap's own consistency check of every subcommand: duplicate flags, a global flag
    /// that collides with a subcommand's (the `--task` of `llm` once did), bad defaults.
    #[test]
    fn the_command_line_is_consistent() {
        super::Cli::command().debug_assert();
    }

    #[test]
    fn an_error_chain_names_each_cause_once() {
        #[derive(Debug)]
        struct Inner;
        impl std::fmt::Display for Inner {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "no such service")
            }
        }
        impl std::error::Error for Inner {}
        #[derive(Debug)]
        struct Outer(Inner);
        impl std::fmt::Display for Outer {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "cannot open run/mask: {}", self.0)
            }
        }
        impl std::error::Error for Outer {
            fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
                Some(&self.0)
            }
        }
        let e = anyhow::Error::new(Outer(Inner)).context("starting the mask service");
        assert_eq!(
            super::chain(&e),
            "starting the mask service: cannot open run/mask: no such service"
        );
        let plain = anyhow::anyhow!("disk full").context("writing the replay");
        assert_eq!(super::chain(&plain), format!("{plain:#}"));
    }
}
