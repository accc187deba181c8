//! `hvacrl bench soak`: its flags and its summary ([`hvacrl_bench::soak`] runs it).

use anyhow::{bail, Result};
use clap::Args;
use hvacrl_bench::soak::{soak as run_soak, SoakSpec};

use crate::context::Context;
use crate::display::Terminal;

#[derive(Args, Debug)]
pub struct SoakArgs {
    /// How long to run.
    #[arg(long, default_value_t = 30.0)]
    minutes: f64,
    /// Mean seconds between kills (exponential; at least 1 s apart).
    #[arg(long, default_value_t = 10.0)]
    kill_every_s: f64,
    /// Seed of the kill schedule.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run name (files under `<output_dir>/<run>/`).
    #[arg(long, default_value = "soak")]
    run: String,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub fn soak(ctx: &Context, a: SoakArgs) -> Result<()> {
    let s = run_soak(
        ctx,
        &SoakSpec {
            minutes: a.minutes,
            kill_every_s: a.kill_every_s,
            seed: a.seed,
            run: a.run,
        },
        &Terminal { quiet: false },
    )?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s.summary)?);
    } else {
        println!(
            "soak {:.1} min: kills {} workers, {} mask service, {} learner (then --resume)",
            a.minutes,
            s.summary.kills_worker,
            s.summary.kills_mask_service,
            s.summary.kills_learner
        );
        println!(
            "  transitions {}  replay {} kept, verifies: {}  lost batches {}  foreign {}  replay ratio {:.3} (configured {})",
            s.summary.transitions,
            s.summary.replay_kept,
            s.summary.replay_clean,
            s.summary.lost_batches,
            s.summary.foreign_batches,
            s.summary.replay_ratio,
            s.summary.replay_ratio_configured
        );
        println!(
            "  learner RSS {:.0} MiB a quarter in, {:.0} MiB at the end (max {:.0}; heap {:.0} -> {:.0} MiB); children max {:.0} MiB; fds {} -> {}; /dev/shm max {} files {:.1} MiB",
            s.summary.learner_rss_mib_early,
            s.summary.learner_rss_mib_late,
            s.summary.learner_rss_mib_max,
            s.summary.learner_anon_mib_early,
            s.summary.learner_anon_mib_late,
            s.summary.children_rss_mib_max,
            s.summary.learner_fds_early,
            s.summary.learner_fds_late,
            s.summary.shm_files_max,
            s.summary.shm_mib_max
        );
        println!(
            "  left behind: {} /dev/shm files, {} iceoryx2 entries; samples in {}, figure {}",
            s.summary.left_shm.len(),
            s.summary.left_iceoryx2.len(),
            s.csv.display(),
            s.png.display()
        );
    }
    if !s.summary.failures.is_empty() {
        bail!("the soak failed: {}", s.summary.failures.join("; "));
    }
    Ok(())
}
