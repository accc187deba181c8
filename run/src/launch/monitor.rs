//! A pipeline run's progress: rates over the last seconds, mask-cache hits, CPU per
//! process; shown through the caller's observer and appended once a second to
//! `<dir>/progress.jsonl`.

use std::io::Write as _;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use hvacrl_pipeline::{LearnerProgress, StageClock, StageShares};
use serde::Serialize;

use super::Job;
use crate::observe::Progress;
use crate::supervise::cpu_seconds;

#[derive(Serialize)]
struct ProgressLine<'a> {
    elapsed_s: f64,
    transitions: u64,
    total: u64,
    transitions_per_s: f64,
    updates: u64,
    updates_per_s: f64,
    replay_ratio: f64,
    episodes: u64,
    last_episode_reward: f64,
    epsilon: f64,
    loss: f64,
    mask_cache_hit_rate: f64,
    mask_fallbacks: u64,
    lost_batches: u64,
    foreign_batches: u64,
    /// Batches refused whole (`hvacrl_pipeline::check`), in all and by kind.
    bad_batches: u64,
    bad_batch_kinds: &'a std::collections::BTreeMap<hvacrl_pipeline::check::DefectKind, u64>,
    /// Teacher's labels kept and labelled transitions dropped for a bad label.
    labels: u64,
    bad_labels: u64,
    restarts: u32,
    /// The processes (name, pid): this one (`learner` or `process`), `mask`, `w0`…
    pids: &'a [(String, u32)],
    /// CPU per process, % of one core.
    cpu_percent: Vec<(String, f64)>,
    /// Where the workers' and the learner's time went over the last ~5 s, by stage.
    stages: StageShares,
    workers: &'a [hvacrl_pipeline::WorkerSeen],
}

/// The progress of a run: shown through the caller's [`Observer`], and logged.
pub(super) struct Monitor {
    bar: Box<dyn Progress>,
    log: std::fs::File,
    last_line: Instant,
    /// Recent (time, transitions, updates, stage clocks) samples.
    window: std::collections::VecDeque<(Instant, u64, u64, StageClock)>,
    cpu: Vec<(u32, f64, Instant)>,
    rates: (f64, f64),
}

impl Monitor {
    pub(super) fn new(job: &Job<'_>) -> Result<Monitor> {
        let path = job.dir.join("progress.jsonl");
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let bar = job
            .obs
            .progress(&format!("{} s{}", job.algo, job.seed), job.steps);
        Ok(Monitor {
            bar,
            log,
            last_line: Instant::now(),
            window: std::collections::VecDeque::new(),
            cpu: Vec::new(),
            rates: (0.0, 0.0),
        })
    }

    /// A supervisor event: above the bar, and in the log.
    pub(super) fn log(&mut self, msg: &str) {
        self.bar.event(msg);
        let _ = writeln!(self.log, "{}", serde_json::json!({ "event": msg }));
    }

    fn cpu_percent(&mut self, pids: &[(String, u32)]) -> Vec<(String, f64)> {
        let now = Instant::now();
        let mut out = Vec::new();
        let mut next = Vec::new();
        for (name, pid) in pids {
            let Some(c) = cpu_seconds(*pid) else { continue };
            if let Some((_, c0, t0)) = self.cpu.iter().find(|(p, _, _)| p == pid) {
                let dt = now.duration_since(*t0).as_secs_f64();
                if dt > 0.0 {
                    out.push((name.clone(), 100.0 * (c - c0) / dt));
                }
            }
            next.push((*pid, c, now));
        }
        self.cpu = next;
        out
    }

    pub(super) fn show(&mut self, p: &LearnerProgress, pids: &[(String, u32)], restarts: u32) {
        // Rates over the last ~5 s: the learner takes transitions in rounds (all that is
        // queued, then the updates they owe), so a shorter window would flicker to 0.
        let now = Instant::now();
        let clock = StageClock::of(p);
        self.window
            .push_back((now, p.consumed, p.counters.updates, clock));
        while self
            .window
            .front()
            .is_some_and(|(t, _, _, _)| now.duration_since(*t) > Duration::from_secs(5))
        {
            self.window.pop_front();
        }
        let stages = match self.window.front() {
            Some((_, _, _, c0)) if *c0 != clock => StageShares::between(c0, &clock),
            _ => StageShares::between(&StageClock::default(), &clock),
        };
        if let Some(&(t0, c0, u0, _)) = self.window.front() {
            let dt = now.duration_since(t0).as_secs_f64();
            if dt > 0.2 {
                self.rates = (
                    p.consumed.saturating_sub(c0) as f64 / dt,
                    p.counters.updates.saturating_sub(u0) as f64 / dt,
                );
            }
        }
        let (req, hits, fb) = p.workers.iter().fold((0, 0, 0), |a, w| {
            (
                a.0 + w.mask_requests,
                a.1 + w.mask_cache_hits,
                a.2 + w.mask_fallbacks,
            )
        });
        let hit_rate = if req > 0 {
            hits as f64 / req as f64
        } else {
            0.0
        };
        self.bar.set(p.consumed.min(p.counters.total));
        if self.last_line.elapsed() < Duration::from_secs(1) && p.consumed < p.counters.total {
            return;
        }
        self.last_line = now;
        let cpu = self.cpu_percent(pids);
        let cpu_text: Vec<String> = cpu.iter().map(|(n, c)| format!("{n} {c:.0}%")).collect();
        self.bar.message(format!(
            "{:.0} tr/s  {:.0} upd/s  day reward {:.0}  cache {:.0}%  fallbacks {}  labels {}  bad {}  refused {}  cpu {}  |  {}",
            self.rates.0,
            self.rates.1,
            p.counters.last_episode_reward,
            100.0 * hit_rate,
            fb,
            p.labels,
            p.bad_labels,
            p.bad_batches,
            cpu_text.join(" "),
            stages.line()
        ));
        self.bar.status(&format!(
                "step {}/{}  {:.0} tr/s  {:.0} upd/s  updates {}  day reward {:.0}  cache {:.0}%  fallbacks {}  lost {}  refused batches {}  labels {}  bad labels {}  cpu {}  |  {}",
                p.consumed,
                p.counters.total,
                self.rates.0,
                self.rates.1,
                p.counters.updates,
                p.counters.last_episode_reward,
                100.0 * hit_rate,
                fb,
                p.lost_batches,
                p.bad_batches,
                p.labels,
                p.bad_labels,
                cpu_text.join(" "),
                stages.line()
            ));
        let line = ProgressLine {
            elapsed_s: p.elapsed_s,
            transitions: p.consumed,
            total: p.counters.total,
            transitions_per_s: self.rates.0,
            updates: p.counters.updates,
            updates_per_s: self.rates.1,
            replay_ratio: p.replay_ratio,
            episodes: p.counters.episodes,
            last_episode_reward: p.counters.last_episode_reward,
            epsilon: p.counters.epsilon,
            loss: p.counters.loss,
            mask_cache_hit_rate: hit_rate,
            mask_fallbacks: fb,
            lost_batches: p.lost_batches,
            foreign_batches: p.foreign_batches,
            bad_batches: p.bad_batches,
            bad_batch_kinds: &p.bad_batch_kinds,
            labels: p.labels,
            bad_labels: p.bad_labels,
            restarts,
            pids,
            cpu_percent: cpu,
            stages,
            workers: &p.workers,
        };
        if let Ok(j) = serde_json::to_string(&line) {
            let _ = writeln!(self.log, "{j}");
        }
    }

    pub(super) fn finish(&mut self) {
        self.bar.finish();
    }
}
