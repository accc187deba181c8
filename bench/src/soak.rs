//! `hvacrl bench soak`: the pipeline in processes mode (2 workers, the mask service) under
//! random SIGKILLs, once the learner itself (then `--resume`), with the learner's memory,
//! descriptors and shared memory sampled over time, and at the end: every transition in the
//! replay verifies, batches were lost only where workers were killed, the learner kept its
//! replay ratio, nothing grew without bound, and nothing is left in iceoryx2's folders or
//! `/dev/shm`.
//!
//! The run lives in an iceoryx2 domain of its own (`soak-<pid>`), so what it leaves behind
//! is exactly what is found under that domain's root and with its `/dev/shm` prefix.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use hvacrl_run::observe::Observer;
use hvacrl_run::supervise::{alive, signal};
use hvacrl_run::Context;
use hvacrl_schema::Rng;
use serde::Serialize;
use serde_json::Value;

/// One sample of the run's resources.
#[derive(Clone, Debug, Default, Serialize)]
struct Sample {
    t_s: f64,
    transitions: u64,
    learner_rss_mib: f64,
    learner_anon_mib: f64,
    children_rss_mib: f64,
    learner_fds: u64,
    children_fds: u64,
    shm_files: u64,
    shm_mib: f64,
    iceoryx2_entries: u64,
    kills: u64,
    restarts: u64,
    /// The current learner has reported progress (its pipeline runs): samples taken while
    /// a learner starts up (loading, the tuned rule, before its services and children
    /// exist) hold fewer descriptors and are no reference for growth.
    #[serde(skip)]
    running: bool,
}

/// What a soak found: its kills, its throughput, the resources over time, what it left
/// behind, and its failures (empty when it passed).
#[derive(Debug, Default, Serialize)]
pub struct Summary {
    pub minutes: f64,
    pub kills_worker: u64,
    pub kills_mask_service: u64,
    pub kills_learner: u64,
    pub transitions: u64,
    pub lost_batches: u64,
    pub foreign_batches: u64,
    pub replay_ratio: f64,
    pub replay_ratio_configured: f64,
    pub replay_kept: u64,
    pub replay_clean: bool,
    pub learner_rss_mib_early: f64,
    pub learner_rss_mib_late: f64,
    pub learner_rss_mib_max: f64,
    pub learner_anon_mib_early: f64,
    pub learner_anon_mib_late: f64,
    pub children_rss_mib_max: f64,
    pub learner_fds_early: u64,
    pub learner_fds_late: u64,
    pub shm_files_max: u64,
    pub shm_mib_max: f64,
    pub left_shm: Vec<String>,
    pub left_iceoryx2: Vec<String>,
    pub failures: Vec<String>,
}

/// The newest progress line of the run (`progress.jsonl`), if any.
fn last_progress(path: &Path) -> Option<Value> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .rev()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .find(|v| v.get("transitions").is_some())
}

fn pids_of(line: &Value) -> Vec<(String, u32)> {
    line["pids"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| Some((p[0].as_str()?.to_string(), p[1].as_u64()? as u32)))
                .collect()
        })
        .unwrap_or_default()
}

/// Resident memory of `pid` in MiB: all of it (`VmRSS:`), or its heap and stacks alone
/// (`RssAnon:`, without the replay file's mapped pages, which fill as the replay does).
fn rss_mib(pid: u32) -> f64 {
    status_mib(pid, "VmRSS:")
}

fn anon_mib(pid: u32) -> f64 {
    status_mib(pid, "RssAnon:")
}

fn status_mib(pid: u32, key: &str) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn fds(pid: u32) -> u64 {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count() as u64)
}

/// The domain's files in `/dev/shm` (name, bytes on disk).
fn shm_files(domain: &str) -> Vec<(String, u64)> {
    let prefix = format!("iox2_{domain}_");
    std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            if !name.starts_with(&prefix) {
                return None;
            }
            Some((name, hvacrl_run::disk::allocated_bytes(&e.path())))
        })
        .collect()
}

/// Every file and directory under `root` (relative names).
fn tree(root: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            out.push(
                p.strip_prefix(root)
                    .unwrap_or(&p)
                    .to_string_lossy()
                    .into_owned(),
            );
            if p.is_dir() {
                stack.push(p);
            }
        }
    }
    out.sort();
    out
}

struct Learner {
    child: Child,
    /// Its lost and foreign batches so far (a new learner counts from 0).
    lost: u64,
    foreign: u64,
}

/// What `hvacrl bench soak` is asked to do.
#[derive(Clone, Debug)]
pub struct SoakSpec {
    /// How long to run.
    pub minutes: f64,
    /// Mean seconds between kills (exponential; at least 1 s apart).
    pub kill_every_s: f64,
    /// Seed of the kill schedule.
    pub seed: u64,
    /// Run name (files under `<output_dir>/<run>/`).
    pub run: String,
}

/// A finished soak: its summary (also in `<run>/soak.json`), its samples and figure.
pub struct Soaked {
    pub summary: Summary,
    pub csv: PathBuf,
    pub png: PathBuf,
}

/// Run a training pipeline under random kills of its workers, its mask service and (once)
/// its learner for `a.minutes`, sampling its resources, then check what it left behind.
pub fn soak(ctx: &Context, a: &SoakSpec, obs: &dyn Observer) -> Result<Soaked> {
    if a.minutes <= 0.0 || a.kill_every_s <= 0.0 {
        bail!("--minutes and --kill-every-s must be positive");
    }
    hvacrl_ipc::quiet_iceoryx2_logs();
    let mut cfg = ctx.config()?;
    // Every kill is a restart: the soak must not run out of them.
    cfg.pipeline.max_restarts = 1_000_000;
    // The soak kills the mask service too: masks come from it, not from the workers.
    cfg.mask_service.placement = hvacrl_config::MaskPlacement::Service;
    let dir = hvacrl_run::experiment::run_dir(&cfg, &a.run)?;
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let cfg_path = dir.join("soak.toml");
    std::fs::write(&cfg_path, cfg.to_toml_string())
        .with_context(|| format!("writing {}", cfg_path.display()))?;
    let domain = format!("soak-{}", std::process::id());
    let iox_root = PathBuf::from(
        hvacrl_ipc::in_domain(&domain, hvacrl_ipc::iceoryx2_config)?
            .global
            .root_path()
            .to_string(),
    );
    let train_run = format!("{}-train", a.run);
    let algo_dir = hvacrl_run::experiment::algo_dir(
        &hvacrl_run::experiment::run_dir(&cfg, &train_run)?,
        "masked-dqn",
        0,
    );
    let progress = algo_dir.join("progress.jsonl");
    let exe = std::env::current_exe().context("locating the hvacrl executable")?;
    let start = |resume: bool, n: u32| -> Result<Child> {
        let mut c = Command::new(&exe);
        c.arg("--config").arg(&cfg_path);
        if let Some(d) = ctx.data_dir() {
            c.arg("--data").arg(d);
        }
        c.args([
            "train",
            "--algos",
            "masked-dqn",
            "--steps",
            "1000000000",
            "--workers",
            "2",
            "--processes",
            "--no-eval",
            "--quiet",
            "--checkpoint-every",
            "50000",
            "--run",
            &train_run,
        ]);
        if resume {
            c.arg("--resume");
        }
        let log = dir.join(format!("learner-{n}.log"));
        c.env(hvacrl_ipc::DOMAIN_ENV, &domain)
            .stdout(Stdio::null())
            .stderr(
                std::fs::File::create(&log)
                    .with_context(|| format!("creating {}", log.display()))?,
            );
        c.spawn().context("starting the soak's learner")
    };
    let total = Duration::from_secs_f64(a.minutes * 60.0);
    let mut rng = Rng::derive(a.seed, 0x736f_616b);
    let next_gap = |rng: &mut Rng| {
        let u = rng.uniform().max(1e-9);
        Duration::from_secs_f64((-u.ln() * a.kill_every_s).max(1.0))
    };
    let mut learners = vec![Learner {
        child: start(false, 0)?,
        lost: 0,
        foreign: 0,
    }];
    let started = Instant::now();
    let mut summary = Summary {
        minutes: a.minutes,
        replay_ratio_configured: cfg.pipeline.replay_ratio,
        ..Summary::default()
    };
    let mut samples: Vec<Sample> = Vec::new();
    let csv_path = dir.join("soak.csv");
    let mut csv = std::fs::File::create(&csv_path)
        .with_context(|| format!("creating {}", csv_path.display()))?;
    writeln!(csv, "t_s,transitions,learner_rss_mib,learner_anon_mib,children_rss_mib,learner_fds,children_fds,shm_files,shm_mib,iceoryx2_entries,kills,restarts")?;
    let mut next_kill = started + Duration::from_secs(5) + next_gap(&mut rng);
    let learner_kill_at = started + total / 2;
    let mut learner_killed = false;
    let mut learner_kill_minute: Option<f64> = None;
    let mut last_sample = Instant::now() - Duration::from_secs(10);
    let bar = obs.progress("soak", total.as_secs());
    let mut restarts_before = 0u64;
    while started.elapsed() < total {
        std::thread::sleep(Duration::from_millis(100));
        let cur = learners.last_mut().context("a learner")?;
        if let Ok(Some(status)) = cur.child.try_wait() {
            bail!(
                "the soak's learner exited by itself ({status}); see {}",
                dir.join(format!("learner-{}.log", learners.len() - 1))
                    .display()
            );
        }
        let line = last_progress(&progress);
        let pids = line.as_ref().map(pids_of).unwrap_or_default();
        if let Some(l) = &line {
            cur.lost = l["lost_batches"].as_u64().unwrap_or(0);
            cur.foreign = l["foreign_batches"].as_u64().unwrap_or(0);
        }
        let now = Instant::now();
        if !learner_killed && now >= learner_kill_at && line.is_some() {
            // The learner itself: its children die with it; the next one resumes.
            let kids: Vec<u32> = pids
                .iter()
                .filter(|(n, _)| n != "learner")
                .map(|p| p.1)
                .collect();
            let _ = cur.child.kill();
            let _ = cur.child.wait();
            summary.kills_learner += 1;
            learner_killed = true;
            learner_kill_minute = Some(started.elapsed().as_secs_f64() / 60.0);
            let t = Instant::now();
            while kids.iter().any(|&p| alive(p)) {
                if t.elapsed() > Duration::from_secs(30) {
                    bail!("the killed learner's children outlived it by 30 s: {kids:?}");
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            restarts_before += line
                .as_ref()
                .and_then(|l| l["restarts"].as_u64())
                .unwrap_or(0);
            // Its last progress line must not be read as the new learner's.
            let n = learners.len() as u32;
            learners.push(Learner {
                child: start(true, n)?,
                lost: 0,
                foreign: 0,
            });
            let t = Instant::now();
            while last_progress(&progress).and_then(|l| l["pids"][0][1].as_u64())
                != learners.last().map(|l| l.child.id() as u64)
            {
                if t.elapsed() > Duration::from_secs(120) {
                    bail!("the resumed learner reported no progress in 120 s");
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            next_kill = Instant::now() + next_gap(&mut rng);
            continue;
        }
        if now >= next_kill {
            let victims: Vec<&(String, u32)> =
                pids.iter().filter(|(n, _)| n != "learner").collect();
            if !victims.is_empty() {
                let (name, pid) = victims[rng.below(victims.len() as u64) as usize];
                if alive(*pid) {
                    signal(*pid, libc::SIGKILL);
                    if name == "mask" {
                        summary.kills_mask_service += 1;
                    } else {
                        summary.kills_worker += 1;
                    }
                }
            }
            next_kill = now + next_gap(&mut rng);
        }
        if last_sample.elapsed() >= Duration::from_secs(1) {
            last_sample = Instant::now();
            let learner_pid = learners.last().map_or(0, |l| l.child.id());
            let children: Vec<u32> = pids
                .iter()
                .filter(|(n, _)| n != "learner")
                .map(|p| p.1)
                .collect();
            let shm = shm_files(&domain);
            let running = line.as_ref().is_some_and(|l| {
                l["pids"][0][1].as_u64() == Some(learner_pid as u64)
                    && l["transitions"].as_u64().unwrap_or(0) > 0
            });
            let s = Sample {
                running,
                t_s: started.elapsed().as_secs_f64(),
                transitions: line
                    .as_ref()
                    .and_then(|l| l["transitions"].as_u64())
                    .unwrap_or(0),
                learner_rss_mib: rss_mib(learner_pid),
                learner_anon_mib: anon_mib(learner_pid),
                children_rss_mib: children.iter().map(|&p| rss_mib(p)).sum(),
                learner_fds: fds(learner_pid),
                children_fds: children.iter().map(|&p| fds(p)).sum(),
                shm_files: shm.len() as u64,
                shm_mib: shm.iter().map(|s| s.1).sum::<u64>() as f64 / 1048576.0,
                iceoryx2_entries: tree(&iox_root).len() as u64,
                kills: summary.kills_worker + summary.kills_mask_service + summary.kills_learner,
                restarts: restarts_before
                    + line
                        .as_ref()
                        .and_then(|l| l["restarts"].as_u64())
                        .unwrap_or(0),
            };
            writeln!(
                csv,
                "{:.1},{},{:.1},{:.1},{:.1},{},{},{},{:.1},{},{},{}",
                s.t_s,
                s.transitions,
                s.learner_rss_mib,
                s.learner_anon_mib,
                s.children_rss_mib,
                s.learner_fds,
                s.children_fds,
                s.shm_files,
                s.shm_mib,
                s.iceoryx2_entries,
                s.kills,
                s.restarts
            )?;
            bar.set(started.elapsed().as_secs());
            bar.message(format!(
                "{} transitions, {} kills, learner {:.0} MiB, shm {} files",
                s.transitions, s.kills, s.learner_rss_mib, s.shm_files
            ));
            samples.push(s);
        }
    }
    bar.finish();

    // A clean stop: SIGINT, the checkpoint, exit 130.
    let last = learners.last_mut().context("a learner")?;
    signal(last.child.id(), libc::SIGINT);
    let t = Instant::now();
    let status = loop {
        if let Ok(Some(s)) = last.child.try_wait() {
            break s;
        }
        if t.elapsed() > Duration::from_secs(60) {
            let _ = last.child.kill();
            bail!("the learner did not stop within 60 s of SIGINT");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    if let Some(l) = last_progress(&progress) {
        last.lost = l["lost_batches"].as_u64().unwrap_or(last.lost);
        last.foreign = l["foreign_batches"].as_u64().unwrap_or(last.foreign);
        summary.replay_ratio = l["replay_ratio"].as_f64().unwrap_or(0.0);
    }
    if status.code() != Some(130) {
        summary.failures.push(format!(
            "the learner ended with {status} after SIGINT, not 130"
        ));
    }
    // The children are gone with their learner; give them a moment to exit.
    std::thread::sleep(Duration::from_secs(2));
    let check = hvacrl_learner::replay::check(hvacrl_learner::session::replay_path(&algo_dir));
    match &check {
        Ok(r) => {
            summary.replay_kept = r.kept;
            summary.replay_clean = r.is_clean();
            summary.transitions = r.total_written;
            if !r.is_clean() {
                summary
                    .failures
                    .push(format!("the replay does not verify: {r}"));
            }
        }
        Err(e) => summary.failures.push(format!("the replay: {e}")),
    }
    summary.lost_batches = learners.iter().map(|l| l.lost).sum();
    summary.foreign_batches = learners.iter().map(|l| l.foreign).sum();
    if summary.lost_batches > summary.kills_worker {
        summary.failures.push(format!(
            "{} batches lost, more than the {} killed workers' last batches",
            summary.lost_batches, summary.kills_worker
        ));
    }
    if summary.foreign_batches > 0 {
        summary
            .failures
            .push(format!("{} foreign batches", summary.foreign_batches));
    }
    let ratio = summary.replay_ratio / summary.replay_ratio_configured.max(1e-9);
    if !(0.95..=1.05).contains(&ratio) {
        summary.failures.push(format!(
            "replay ratio {:.3}, configured {}",
            summary.replay_ratio, summary.replay_ratio_configured
        ));
    }
    // Growth: the learner's memory and descriptors late in the run against early on (the
    // first sample a quarter in with the learner's pipeline running), and shared memory's
    // maximum.
    let at = |frac: f64| -> Option<&Sample> {
        let t = frac * a.minutes * 60.0;
        samples
            .iter()
            .find(|s| s.t_s >= t && s.running && s.learner_rss_mib > 0.0)
    };
    if let (Some(early), Some(late)) = (
        at(0.25),
        samples
            .iter()
            .rev()
            .find(|s| s.running && s.learner_rss_mib > 0.0),
    ) {
        summary.learner_rss_mib_early = early.learner_rss_mib;
        summary.learner_rss_mib_late = late.learner_rss_mib;
        summary.learner_anon_mib_early = early.learner_anon_mib;
        summary.learner_anon_mib_late = late.learner_anon_mib;
        summary.learner_fds_early = early.learner_fds;
        summary.learner_fds_late = late.learner_fds;
        // The heap (the replay's mapped pages fill with the replay and are not a leak).
        if late.learner_anon_mib > early.learner_anon_mib * 1.25 + 32.0 {
            summary.failures.push(format!(
                "the learner's heap grew from {:.0} MiB to {:.0} MiB",
                early.learner_anon_mib, late.learner_anon_mib
            ));
        }
        if late.learner_fds > early.learner_fds + 16 {
            summary.failures.push(format!(
                "the learner's descriptors grew from {} to {}",
                early.learner_fds, late.learner_fds
            ));
        }
    }
    summary.learner_rss_mib_max = samples
        .iter()
        .map(|s| s.learner_rss_mib)
        .fold(0.0, f64::max);
    summary.children_rss_mib_max = samples
        .iter()
        .map(|s| s.children_rss_mib)
        .fold(0.0, f64::max);
    summary.shm_files_max = samples.iter().map(|s| s.shm_files).max().unwrap_or(0);
    summary.shm_mib_max = samples.iter().map(|s| s.shm_mib).fold(0.0, f64::max);
    // The reference is the first half of the time the pipeline ran (from the first
    // sample with a running learner): a start-up slowed by a loaded machine holds no
    // services yet, and would make every later file look like growth.
    let running: Vec<&Sample> = samples.iter().filter(|s| s.running).collect();
    let mid = match (running.first(), running.last()) {
        (Some(first), Some(last)) => first.t_s + (last.t_s - first.t_s) / 2.0,
        _ => a.minutes * 30.0,
    };
    let early_shm = running
        .iter()
        .filter(|s| s.t_s <= mid)
        .map(|s| s.shm_files)
        .max()
        .unwrap_or(0);
    if summary.shm_files_max > early_shm + 8 {
        summary.failures.push(format!(
            "shared memory grew: {} files at most in the first half of the run, {} later",
            early_shm, summary.shm_files_max
        ));
    }
    // Leftovers: nothing of the domain once every process is gone, but the domain's
    // management segment (`…global_mgmt`, which iceoryx2 keeps for the domain's life by
    // design) and its two empty top folders.
    let leftovers = || -> (Vec<String>, Vec<String>) {
        let shm = shm_files(&domain)
            .into_iter()
            .map(|s| s.0)
            .filter(|n| !n.ends_with(".global_mgmt"))
            .collect();
        let iox = tree(&iox_root)
            .into_iter()
            .filter(|e| e != "nodes" && e != "services")
            .collect();
        (shm, iox)
    };
    // Every process has exited; what a node killed last left is cleaned by the learner's
    // last housekeeping, which a loaded machine may not have reached when the learner's
    // exit is seen. Clean dead nodes again for up to 10 s before calling anything a leak.
    let (mut shm, mut iox) = leftovers();
    let deadline = Instant::now() + Duration::from_secs(10);
    while (!shm.is_empty() || !iox.is_empty()) && Instant::now() < deadline {
        hvacrl_ipc::in_domain(&domain, hvacrl_ipc::cleanup_dead_nodes);
        std::thread::sleep(Duration::from_millis(200));
        (shm, iox) = leftovers();
    }
    summary.left_shm = shm;
    summary.left_iceoryx2 = iox;
    if !summary.left_shm.is_empty() || !summary.left_iceoryx2.is_empty() {
        let named = |v: &[String]| {
            let mut n: Vec<&str> = v.iter().take(8).map(String::as_str).collect();
            if v.len() > 8 {
                n.push("…");
            }
            n.join(", ")
        };
        summary.failures.push(format!(
            "left behind: {} file(s) in /dev/shm ({}), {} in {} ({})",
            summary.left_shm.len(),
            named(&summary.left_shm),
            summary.left_iceoryx2.len(),
            iox_root.display(),
            named(&summary.left_iceoryx2)
        ));
    }
    hvacrl_ipc::remove_domain(&domain);
    let png = dir.join("soak.png");
    let line = |f: fn(&Sample) -> f64| samples.iter().map(|s| (s.t_s / 60.0, f(s))).collect();
    let kill_at = learner_kill_minute.map(|m| vec![(m, "learner killed, resumed")]);
    hvacrl_report::figures::time_series(
        &png,
        &format!(
            "soak: {} kills of workers, {} of the mask service, {} of the learner",
            summary.kills_worker, summary.kills_mask_service, summary.kills_learner
        ),
        ("minutes", "MiB"),
        &[
            ("learner resident", line(|s| s.learner_rss_mib)),
            ("learner heap (anonymous)", line(|s| s.learner_anon_mib)),
            ("children resident (sum)", line(|s| s.children_rss_mib)),
            ("/dev/shm of the run", line(|s| s.shm_mib)),
        ],
        kill_at.as_deref().unwrap_or(&[]),
    )?;
    let out = dir.join("soak.json");
    std::fs::write(&out, serde_json::to_vec_pretty(&summary)?)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(Soaked {
        summary,
        csv: csv_path,
        png,
    })
}
