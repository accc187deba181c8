//! `hvacrl sim-worker`, the worker process of a pipeline run, and `hvacrl workers`,
//! simulator workers on this host for a learner on another. The pipeline itself is
//! [`hvacrl_run::launch`].

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use hvacrl_run::experiment::Algo;
use hvacrl_run::launch::{run_remote_workers, run_sim_worker, RemoteWorkersSpec, SimWorkerSpec};

use crate::args::TunnelFlags;
use crate::context::Context;
use crate::display::Terminal;

/// `hvacrl sim-worker`: one worker process of a pipeline run (started by
/// `hvacrl train --workers N --processes`).
#[derive(Args, Debug)]
pub struct SimWorkerArgs {
    /// The pipeline's run id (its iceoryx2 services `<run>/transitions`, `<run>/policy`,
    /// `<run>/mask`).
    #[arg(long)]
    run: String,
    /// Worker index.
    #[arg(long, default_value_t = 0)]
    worker: u32,
    /// Workers of the run (sizes the shared-memory services like the learner's).
    #[arg(long, default_value_t = 1)]
    workers: u32,
    /// Start count (the supervisor adds one per restart).
    #[arg(long, default_value_t = 0)]
    generation: u32,
    /// The run's seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Environments [default: `[pipeline] envs_per_worker`].
    #[arg(long)]
    envs: Option<u32>,
    /// Environment steps of the whole run (the exploration schedule).
    #[arg(long)]
    total: Option<u64>,
    /// No mask service: every action allowed (plain DQN).
    #[arg(long)]
    full_masks: bool,
    /// Write the worker's report (JSON) here at exit.
    #[arg(long)]
    report: Option<PathBuf>,
    /// The learner is on another host (`hvacrl workers`): publish on `<run>/remote/transitions`
    /// through the tunnel, with at most this many batches beyond the learner's receipt.
    #[arg(long, value_name = "BATCHES", value_parser = clap::value_parser!(u64).range(1..=4096))]
    remote_window: Option<u64>,
}

pub fn sim_worker(ctx: &Context, a: SimWorkerArgs) -> Result<()> {
    let spec = SimWorkerSpec {
        run: a.run,
        worker: a.worker,
        workers: a.workers,
        generation: a.generation,
        seed: a.seed,
        envs: a.envs,
        total: a.total,
        full_masks: a.full_masks,
        report: a.report,
        remote_window: a.remote_window,
    };
    run_sim_worker(ctx, &spec, &Terminal { quiet: true })
}

/// `hvacrl workers`: simulator workers on this host for a learner on another.
#[derive(Args, Debug)]
pub struct WorkersArgs {
    /// The training run's name (`hvacrl train --run` on the learner's host).
    #[arg(long)]
    run: String,
    /// The run's algorithm: masked-dqn or dqn.
    #[arg(long, value_enum, default_value = "masked-dqn")]
    algo: Algo,
    /// The run's seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Index of this host's first worker: the learner's host runs workers 0..N-1
    /// (`--workers N`), the first remote host N.., the next N+K.., and so on.
    #[arg(long)]
    first: u32,
    /// Workers on this host [default: `[pipeline] workers`].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1024))]
    count: Option<u32>,
    /// Environments per worker [default: `[pipeline] envs_per_worker`].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    envs_per_worker: Option<u32>,
    /// The run's environment steps, as given to the learner (its exploration schedule)
    /// [default: 100,000, `hvacrl train`'s quick preset].
    #[arg(long, default_value_t = 100_000)]
    steps: u64,
    #[command(flatten)]
    tunnel: TunnelFlags,
}

/// Run `hvacrl workers`: the tunnel, a mask service (masked runs) and the workers,
/// supervised like the learner's own, until the learner says the run is done.
pub fn remote_workers(ctx: &Context, a: WorkersArgs) -> Result<()> {
    let spec = RemoteWorkersSpec {
        run: a.run,
        algo: a.algo,
        seed: a.seed,
        first: a.first,
        count: a.count,
        envs_per_worker: a.envs_per_worker,
        steps: a.steps,
        tunnel: a.tunnel.request(),
    };
    run_remote_workers(ctx, &spec, &Terminal { quiet: false })
}
