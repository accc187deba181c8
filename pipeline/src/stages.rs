//! Where a pipeline run's time goes, stage by stage: each worker's loop (simulate, act,
//! teach, mask, publish, wait), carried in its batch headers, and the learner's (learn,
//! take into the replay, snapshots, probe, idle). [`StageShares`] turns two readings into
//! the shares the live display and `progress.jsonl` show.

use hvacrl_schema::TransitionBatchHeader;
use serde::{Deserialize, Serialize};

use crate::LearnerProgress;

/// Seconds a worker process has spent in each stage of its loop since it started.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WorkerStages {
    /// Stepping its environments.
    pub simulate_s: f64,
    /// Choosing actions (the policy's forward pass, ε-greedy inside the mask).
    pub act_s: f64,
    /// In the teacher's planner (`[dqn] teacher`).
    pub teach_s: f64,
    /// Getting masks: computing them (`[mask_service] placement = "worker"`) or waiting
    /// for the mask service's answers.
    pub mask_s: f64,
    /// In the transport's send.
    pub publish_s: f64,
    /// Waiting for a full queue to drain, for a policy snapshot or the lock step.
    pub wait_s: f64,
    /// Since the worker started.
    pub total_s: f64,
}

const US: f64 = 1e6;

impl WorkerStages {
    /// The stages a batch header carries.
    pub fn of_header(h: &TransitionBatchHeader) -> WorkerStages {
        WorkerStages {
            simulate_s: h.simulate_us as f64 / US,
            act_s: h.act_us as f64 / US,
            teach_s: h.teach_us as f64 / US,
            mask_s: h.mask_us as f64 / US,
            publish_s: h.publish_us as f64 / US,
            wait_s: h.wait_us as f64 / US,
            total_s: h.total_us as f64 / US,
        }
    }

    /// Stamp them on a batch header.
    pub fn stamp(&self, h: &mut TransitionBatchHeader) {
        let us = |s: f64| (s.max(0.0) * US) as u64;
        h.simulate_us = us(self.simulate_s);
        h.act_us = us(self.act_s);
        h.teach_us = us(self.teach_s);
        h.mask_us = us(self.mask_s);
        h.publish_us = us(self.publish_s);
        h.wait_us = us(self.wait_s);
        h.total_us = us(self.total_s);
    }

    fn zip(&self, o: &WorkerStages, f: impl Fn(f64, f64) -> f64) -> WorkerStages {
        WorkerStages {
            simulate_s: f(self.simulate_s, o.simulate_s),
            act_s: f(self.act_s, o.act_s),
            teach_s: f(self.teach_s, o.teach_s),
            mask_s: f(self.mask_s, o.mask_s),
            publish_s: f(self.publish_s, o.publish_s),
            wait_s: f(self.wait_s, o.wait_s),
            total_s: f(self.total_s, o.total_s),
        }
    }
}

/// The run's stage clocks at one moment: every worker's (summed over workers; a restarted
/// worker's clock starts again, so sums are taken per reading) and the learner's.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageClock {
    pub workers: WorkerStages,
    pub learn_s: f64,
    pub take_s: f64,
    pub snapshot_s: f64,
    pub probe_s: f64,
    pub idle_s: f64,
    pub learner_s: f64,
}

impl StageClock {
    /// The clocks in a learner's progress.
    pub fn of(p: &LearnerProgress) -> StageClock {
        StageClock {
            workers: p.workers.iter().fold(WorkerStages::default(), |a, w| {
                a.zip(&w.stages, |x, y| x + y)
            }),
            learn_s: p.update_s,
            take_s: p.replay_s,
            snapshot_s: p.snapshot_s,
            probe_s: p.probe_s,
            idle_s: p.idle_s,
            learner_s: p.elapsed_s,
        }
    }
}

/// Shares of the workers' time (summed over workers) by stage of their loop.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct WorkerShares {
    pub simulate: f64,
    pub act: f64,
    pub teach: f64,
    pub mask: f64,
    pub publish: f64,
    pub wait: f64,
    /// The rest of the loop (bookkeeping, building the batch).
    pub other: f64,
}

/// Shares of the learner's time by what it did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct LearnerShares {
    /// Gradient updates.
    pub learn: f64,
    /// Taking batches into the replay (checks, copies).
    pub take: f64,
    pub snapshot: f64,
    pub probe: f64,
    /// Waiting for batches.
    pub idle: f64,
}

/// Where the time went between two [`StageClock`] readings.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StageShares {
    pub workers: WorkerShares,
    pub learner: LearnerShares,
}

impl StageShares {
    /// The shares between `from` and `to` (`from` = default: since the start). A worker
    /// that restarted in between makes its stage's difference negative; those are left
    /// out (clamped to 0) rather than shown wrong.
    pub fn between(from: &StageClock, to: &StageClock) -> StageShares {
        let w = to.workers.zip(&from.workers, |a, b| (a - b).max(0.0));
        let share = |x: f64, of: f64| {
            if of > 0.0 {
                (x / of).clamp(0.0, 1.0)
            } else {
                0.0
            }
        };
        let t = w.total_s;
        let named = w.simulate_s + w.act_s + w.teach_s + w.mask_s + w.publish_s + w.wait_s;
        let l = to.learner_s - from.learner_s;
        StageShares {
            workers: WorkerShares {
                simulate: share(w.simulate_s, t),
                act: share(w.act_s, t),
                teach: share(w.teach_s, t),
                mask: share(w.mask_s, t),
                publish: share(w.publish_s, t),
                wait: share(w.wait_s, t),
                other: share((t - named).max(0.0), t),
            },
            learner: LearnerShares {
                learn: share(to.learn_s - from.learn_s, l),
                take: share(to.take_s - from.take_s, l),
                snapshot: share(to.snapshot_s - from.snapshot_s, l),
                probe: share(to.probe_s - from.probe_s, l),
                idle: share(to.idle_s - from.idle_s, l),
            },
        }
    }

    /// One line for the live display: `workers: simulate 38% act 30% … · learner: learn
    /// 80% …` (stages under 0.5 % left out).
    pub fn line(&self) -> String {
        let pct = |parts: &[(&str, f64)]| -> String {
            parts
                .iter()
                .filter(|(_, v)| *v >= 0.005)
                .map(|(n, v)| format!("{n} {:.0}%", 100.0 * v))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let w = &self.workers;
        let l = &self.learner;
        format!(
            "workers: {}  learner: {}",
            pct(&[
                ("simulate", w.simulate),
                ("act", w.act),
                ("teach", w.teach),
                ("mask", w.mask),
                ("publish", w.publish),
                ("wait", w.wait),
            ]),
            pct(&[
                ("learn", l.learn),
                ("take", l.take),
                ("snapshot", l.snapshot),
                ("probe", l.probe),
                ("idle", l.idle),
            ])
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_header_carries_the_stages_and_shares_add_up() {
        let s = WorkerStages {
            simulate_s: 4.0,
            act_s: 2.0,
            teach_s: 1.0,
            mask_s: 2.0,
            publish_s: 0.25,
            wait_s: 0.5,
            total_s: 10.0,
        };
        let mut h = TransitionBatchHeader::default();
        s.stamp(&mut h);
        assert_eq!(WorkerStages::of_header(&h), s);
        let to = StageClock {
            workers: s,
            learn_s: 6.0,
            take_s: 1.0,
            snapshot_s: 0.5,
            probe_s: 0.5,
            idle_s: 2.0,
            learner_s: 10.0,
        };
        let sh = StageShares::between(&StageClock::default(), &to);
        let w = sh.workers;
        assert_eq!((w.simulate, w.act, w.teach, w.mask), (0.4, 0.2, 0.1, 0.2));
        let sum = w.simulate + w.act + w.teach + w.mask + w.publish + w.wait + w.other;
        assert!((sum - 1.0).abs() < 1e-12, "{sum}");
        assert_eq!(sh.learner.learn, 0.6);
        let line = sh.line();
        assert!(
            line.contains("simulate 40%") && line.contains("learn 60%"),
            "{line}"
        );
        // Between two readings only the difference counts.
        let later = StageClock {
            workers: s.zip(&s, |a, b| a + 2.0 * b),
            learner_s: 30.0,
            learn_s: 26.0,
            ..to
        };
        let d = StageShares::between(&to, &later);
        assert_eq!(d.workers.simulate, 0.4);
        assert_eq!(d.learner.learn, 1.0);
    }
}
