//! `hvacrl tunnel`: a pipeline run's services to and from other hosts, through iceoryx2's
//! link tunnel over Zenoh (`hvacrl_tunnel`). `hvacrl train --remote-workers` and
//! `hvacrl workers` start one as a child; it can also be run by hand.

use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::Duration;

use anyhow::{Context as _, Result};
use clap::Args;
use hvacrl_config::Config;
use hvacrl_learner::pipeline::ipc::{tunnelled_services, TunnelledServices};
use hvacrl_tunnel::TunnelSpec;

use crate::commands::pipeline::{child_command, limits_for, Layout};
use crate::context::Context;

/// Where a tunnel meets its peers (over `[tunnel]` of the config).
#[derive(Args, Debug, Clone, Default)]
pub struct TunnelFlags {
    /// Zenoh endpoint to listen on for peers, e.g. tcp/0.0.0.0:7447 (HOST:PORT means TCP);
    /// repeatable [default: `[tunnel] listen`].
    #[arg(long, value_name = "ADDR")]
    pub listen: Vec<String>,
    /// Zenoh endpoint of a peer to connect to, e.g. tcp/10.0.0.1:7447; repeatable
    /// [default: `[tunnel] connect`].
    #[arg(long, value_name = "ADDR")]
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5) to start from [default: `[tunnel] zenoh_config`].
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

impl TunnelFlags {
    /// The flags, or the config's `[tunnel]` where no flag says where to meet.
    pub fn spec(&self, cfg: &Config) -> TunnelSpec {
        let t = &cfg.tunnel;
        let flagged = !self.listen.is_empty() || !self.connect.is_empty();
        TunnelSpec {
            listen: if flagged {
                self.listen.clone()
            } else {
                t.listen.clone()
            },
            connect: if flagged {
                self.connect.clone()
            } else {
                t.connect.clone()
            },
            zenoh_config: self
                .zenoh_config
                .clone()
                .or_else(|| (!t.zenoh_config.is_empty()).then(|| PathBuf::from(&t.zenoh_config))),
        }
    }

    /// The same flags for a child `hvacrl tunnel`.
    fn args(spec: &TunnelSpec) -> Vec<String> {
        let mut v = Vec::new();
        for e in &spec.listen {
            v.extend(["--listen".to_string(), e.clone()]);
        }
        for e in &spec.connect {
            v.extend(["--connect".to_string(), e.clone()]);
        }
        if let Some(f) = &spec.zenoh_config {
            v.extend(["--zenoh-config".to_string(), f.display().to_string()]);
        }
        v
    }
}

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
    let node = hvacrl_mask::service::ipc::node("tunnel", &a.run, false)?;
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

/// A child `hvacrl tunnel` for pipeline run `run_id`, logging to `log`.
pub fn spawn(
    ctx: &Context,
    run_id: &str,
    layout: &Layout,
    spec: &TunnelSpec,
    log: &Path,
) -> Result<Child> {
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let mut c = child_command(ctx)?;
    c.args(["tunnel", "--run", run_id])
        .arg("--workers")
        .arg((layout.workers + layout.remote).max(1).to_string())
        .arg("--envs")
        .arg(layout.envs.to_string())
        .args(TunnelFlags::args(spec))
        .stdout(Stdio::null())
        .stderr(out);
    c.spawn().context("starting the tunnel process")
}

/// Stop a child tunnel: SIGTERM, then SIGKILL after `grace`.
pub fn stop(child: &mut Child, grace: Duration) {
    if matches!(child.try_wait(), Ok(None)) {
        // SAFETY: signalling our own child by its pid.
        unsafe {
            libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
        }
    }
    let t = std::time::Instant::now();
    while t.elapsed() < grace {
        if !matches!(child.try_wait(), Ok(None)) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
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

    #[test]
    fn flags_replace_the_config_endpoints() {
        let mut cfg = Config::defaults();
        cfg.tunnel.connect = vec!["tcp/10.0.0.1:7447".into()];
        let none = TunnelFlags::default();
        assert_eq!(
            none.spec(&cfg).connect,
            vec!["tcp/10.0.0.1:7447".to_string()]
        );
        let flags = TunnelFlags {
            listen: vec!["0.0.0.0:7447".into()],
            ..TunnelFlags::default()
        };
        let s = flags.spec(&cfg);
        assert_eq!(s.listen, vec!["0.0.0.0:7447".to_string()]);
        assert!(s.connect.is_empty());
        assert_eq!(
            TunnelFlags::args(&s),
            vec!["--listen".to_string(), "0.0.0.0:7447".to_string()]
        );
    }
}
