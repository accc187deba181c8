//! `hvacrl tunnel`: a pipeline run's services to and from other hosts, through iceoryx2's
//! link tunnel over Zenoh (`hvacrl_tunnel`). `hvacrl train --remote-workers` and
//! `hvacrl workers` start one as a child (`hvacrl_run::supervise::spawn_tunnel`); it can
//! also be run by hand.

use anyhow::Result;
use clap::Args;
use hvacrl_learner::pipeline::ipc::{tunnelled_services, TunnelledServices};
use hvacrl_run::pipeline::{limits_for, Layout};

use crate::args::TunnelFlags;
use crate::context::Context;

/// `hvacrl tunnel`.
#[derive(Args, Debug)]
pub struct TunnelArgs {
    /// The pipeline run id (`<run>-<algo>-s<seed>`, as `hvacrl train` prints it). Only its
    /// `policy`, `remote/transitions` and `remote/acks` services cross; nothing else.
    #[arg(long)]
    pub run: String,
    /// Workers of the run on all hosts (sizes the services like the run's processes)
    /// [default: `[pipeline] workers`].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub workers: Option<u32>,
    /// Environments per worker [default: `[pipeline] envs_per_worker`].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub envs: Option<u32>,
    #[command(flatten)]
    pub flags: TunnelFlags,
}

/// Whether service `name` is one the tunnel of pipeline run `run` carries.
pub fn admits(run: &str, name: &str) -> bool {
    tunnelled_services(run).iter().any(|s| s == name)
}

pub fn run(ctx: &Context, a: TunnelArgs) -> Result<()> {
    let _lock = crate::runlock::named("tunnel", &a.run)?;
    let stop = crate::interrupt::catch();
    let cfg = ctx.config()?;
    let spec = a.flags.spec(&cfg);
    // Refuse a tunnel that could meet no one before anything is created.
    hvacrl_tunnel::zenoh_config(&spec)?;
    let layout = Layout {
        workers: a.workers.unwrap_or(cfg.pipeline.workers),
        remote: 0,
        envs: a.envs.unwrap_or(cfg.pipeline.envs_per_worker),
        processes: true,
    };
    let held = TunnelledServices::open(&a.run, &limits_for(&cfg, &layout))?;
    let node = hvacrl_ipc::node("tunnel", &a.run, false)?;
    let where_ = |v: &[String]| {
        if v.is_empty() {
            "-".to_string()
        } else {
            v.join(", ")
        }
    };
    eprintln!(
        "tunnel of run {:?}: listening on {}, connecting to {}; carrying {}",
        a.run,
        where_(&spec.listen),
        where_(&spec.connect),
        tunnelled_services(&a.run).join(", ")
    );
    let run_id = a.run.clone();
    let mut last: Option<(usize, bool)> = None;
    hvacrl_tunnel::run(
        node,
        &spec,
        move |name| admits(&run_id, name),
        stop,
        |s| {
            let now = (s.peers, s.bridged);
            if last != Some(now) {
                eprintln!(
                    "tunnel: {} peer(s) connected, {}",
                    s.peers,
                    if s.bridged {
                        "services bridged"
                    } else {
                        "nothing bridged yet"
                    }
                );
                last = Some(now);
            }
        },
    )?;
    drop(held);
    eprintln!("tunnel of run {:?}: stopped", a.run);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_runs_three_services_cross() {
        let run = "r-masked-dqn-s0";
        assert!(admits(run, "r-masked-dqn-s0/policy"));
        assert!(admits(run, "r-masked-dqn-s0/remote/transitions"));
        assert!(admits(run, "r-masked-dqn-s0/remote/acks"));
        // The local workers' queue, the mask service, its wake-ups and other runs stay.
        assert!(!admits(run, "r-masked-dqn-s0/transitions"));
        assert!(!admits(run, "r-masked-dqn-s0/mask"));
        assert!(!admits(run, "r-masked-dqn-s1/policy"));
        assert!(!admits(run, "r-masked-dqn-s0/policy/x"));
    }
}
