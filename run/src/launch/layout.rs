//! How a pipeline run is laid out: asked for on the command line ([`LayoutRequest`]),
//! resolved over the configuration ([`Layout`]).

use hvacrl_config::{Config, PipelineMode};

/// How a pipeline run was asked for (the command line's flags; `None` and `false`: the
/// config decides).
#[derive(Clone, Debug, Default)]
pub struct LayoutRequest {
    /// Simulator workers on this host.
    pub workers: Option<u32>,
    /// Environments per worker.
    pub envs_per_worker: Option<u32>,
    /// Workers and mask service as threads of this process.
    pub one_process: bool,
    /// Workers and mask service as processes.
    pub processes: bool,
    /// Workers on other hosts (implies processes).
    pub remote_workers: Option<u32>,
}

impl LayoutRequest {
    /// Whether the pipeline was asked for.
    pub fn wanted(&self) -> bool {
        self.workers.is_some()
            || self.envs_per_worker.is_some()
            || self.one_process
            || self.processes
            || self.remote_workers.is_some()
    }
}

/// How one pipeline run is laid out.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Workers started on this host.
    pub workers: u32,
    /// Workers on other hosts (indices `workers..workers + remote`).
    pub remote: u32,
    pub envs: u32,
    pub processes: bool,
}

impl Layout {
    /// Flags over config; `auto` means one process on ≤ 2 cores.
    pub fn resolve(cfg: &Config, a: &LayoutRequest) -> Layout {
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let processes = if a.processes || a.remote_workers.is_some() {
            true
        } else if a.one_process {
            false
        } else {
            match cfg.pipeline.mode {
                PipelineMode::Auto => cores > 2,
                PipelineMode::OneProcess => false,
                PipelineMode::Processes => true,
            }
        };
        Layout {
            workers: a.workers.unwrap_or(cfg.pipeline.workers),
            remote: a.remote_workers.unwrap_or(0),
            envs: a.envs_per_worker.unwrap_or(cfg.pipeline.envs_per_worker),
            processes,
        }
    }

    pub(super) fn name(&self) -> &'static str {
        if self.processes {
            "processes (iceoryx2)"
        } else {
            "one process (crossbeam)"
        }
    }
}
