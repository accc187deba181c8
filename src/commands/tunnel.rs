//! `hvacrl tunnel`: a pipeline run's services to and from other hosts, through iceoryx2's
//! link tunnel over Zenoh (`hvacrl_tunnel`). `hvacrl train --remote-workers` and
//! `hvacrl workers` start one as a child (`hvacrl_run::supervise::spawn_tunnel`); it can
//! also be run by hand.

use anyhow::Result;
use std::path::PathBuf;

use clap::{Args, Subcommand};
use hvacrl_pipeline::ipc::{tunnelled_services, TunnelledServices};
use hvacrl_run::launch::{limits_for, Layout};

use crate::args::TunnelFlags;
use crate::context::Context;

/// `hvacrl tunnel`.
#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct TunnelArgs {
    #[command(subcommand)]
    pub action: Option<TunnelAction>,
    /// The pipeline run id (`<run>-<algo>-s<seed>`, as `hvacrl train` prints it). Only its
    /// `policy`, `remote/transitions` and `remote/acks` services cross; nothing else.
    #[arg(long, required = true)]
    pub run: Option<String>,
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

/// What else `hvacrl tunnel` does.
#[derive(Subcommand, Debug)]
pub enum TunnelAction {
    /// A run's TLS files: its own certificate authority and one certificate per host, in
    /// OUT/<host>/ (ca.pem, cert.pem, key.pem readable by its owner only). Copy each
    /// host's directory to it and name it with --tls (or `[tunnel] tls`). The CA's key is
    /// not kept: to add a host, make a new set for every host.
    Certs {
        /// Where to write the hosts' directories (never overwritten).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// The hosts, as their peers reach them (DNS names or IP addresses), comma-separated.
        #[arg(long, value_name = "HOST,...", value_delimiter = ',', required = true)]
        hosts: Vec<String>,
        /// Days the certificates are valid.
        #[arg(long, default_value_t = 365, value_parser = clap::value_parser!(u32).range(1..=3650))]
        days: u32,
    },
}

/// Whether service `name` is one the tunnel of pipeline run `run` carries.
pub fn admits(run: &str, name: &str) -> bool {
    tunnelled_services(run).iter().any(|s| s == name)
}

pub fn run(ctx: &Context, a: TunnelArgs) -> Result<()> {
    if let Some(TunnelAction::Certs { out, hosts, days }) = &a.action {
        let dirs = hvacrl_tunnel::make_certs(out, hosts, *days)?;
        eprintln!(
            "a CA and {} host certificate(s), valid {days} days, in {}:",
            dirs.len(),
            out.display()
        );
        for (h, d) in hosts.iter().zip(&dirs) {
            eprintln!(
                "  {h}: copy {} to {h}, then --tls <that directory>",
                d.display()
            );
        }
        return Ok(());
    }
    let Some(run) = a.run.clone() else {
        anyhow::bail!("hvacrl tunnel needs --run RUN_ID (or the subcommand `certs`)");
    };
    let _lock = crate::runlock::named("tunnel", &run)?;
    let stop = crate::interrupt::catch();
    let cfg = ctx.config()?;
    let spec = a.flags.spec(&cfg);
    // Refuse a tunnel that could meet no one, or would meet anyone, before anything is
    // created.
    hvacrl_tunnel::plan(&spec)?;
    let layout = Layout {
        workers: a.workers.unwrap_or(cfg.pipeline.workers),
        remote: 0,
        envs: a.envs.unwrap_or(cfg.pipeline.envs_per_worker),
        processes: true,
    };
    let held = TunnelledServices::open(&run, &limits_for(&cfg, &layout))?;
    let node = hvacrl_ipc::node("tunnel", &run, false)?;
    let where_ = |v: &[String]| {
        if v.is_empty() {
            "-".to_string()
        } else {
            v.join(", ")
        }
    };
    eprintln!(
        "tunnel of run {:?}: listening on {}, connecting to {}, {}; carrying {}",
        run,
        where_(&spec.listen),
        where_(&spec.connect),
        match &spec.tls {
            Some(d) => format!("TLS with mutual authentication ({})", d.display()),
            None => "no TLS".to_string(),
        },
        tunnelled_services(&run).join(", ")
    );
    let identity = hvacrl_tunnel::RunIdentity {
        run: run.clone(),
        fingerprint: hvacrl_schema::schema_fingerprint(),
    };
    let run_id = run.clone();
    let mut last: Option<(usize, bool)> = None;
    hvacrl_tunnel::run(
        node,
        &spec,
        &identity,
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
    eprintln!("tunnel of run {run:?}: stopped");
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
