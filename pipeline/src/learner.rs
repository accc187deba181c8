//! The learner of the pipeline: drains the workers' transition batches into the
//! memory-mapped replay, does the gradient updates the replay ratio asks for, and publishes
//! versioned policy snapshots. Checkpoints and `--resume` as in the one-environment loop
//! (both use [`hvacrl_learner::session`]).
//!
//! The replay ratio holds whatever the number of workers: the learner takes what is queued
//! and then does the updates the transitions so far owe (`replay_ratio` per transition
//! after `learning_starts`) before it takes more, so when workers produce faster than it
//! learns, the queues fill and the workers wait ([`super::transport::Delivery::Full`]). Nothing is dropped: a batch
//! missing from a worker's sequence, or one from another run, is counted and reported.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use hvacrl_config::Config;
use hvacrl_schema::{PolicyHeader, Transition, TransitionBatchHeader};
use serde::Serialize;

use super::check::{BatchRules, Defect, DefectKind, SeqState};
use super::snapshot;
use super::transport::{PolicyPublisher, TransitionReceiver};
use super::PipeError;
pub use crate::progress::LearnerProgress;
use hvacrl_learner::dqn::{epsilon, learning_rate_at, Dqn, Normalizer, QNetwork};
use hvacrl_learner::error::LearnError;
use hvacrl_learner::nstep::NStep;
use hvacrl_learner::replay::ReplayFile;
use hvacrl_learner::results::CurvePoint;
use hvacrl_learner::session::{
    demos_path, meta_of, new_or_resumed, open_replay, open_ring, save, Counters, Resumed, TrainSpec,
};

/// While no batch arrives, the snapshot is published again this often.
const IDLE_REPUBLISH: Duration = Duration::from_secs(1);

/// Most batches taken in one round before the learner catches up on its updates.
const MAX_DRAIN: usize = 4096;

/// The learner's settings beyond the DQN's.
#[derive(Clone, Debug)]
pub struct LearnerSpec {
    pub train: TrainSpec,
    /// What every batch must be (the run's tag, its workers, the task's reward bounds);
    /// a batch that is not is refused whole ([`super::check`]).
    pub rules: BatchRules,
    /// Updates per transition.
    pub replay_ratio: f64,
    /// Snapshot at most this often (and after every batch in lock step).
    pub snapshot_interval: Duration,
    pub lockstep: bool,
    /// Stop with an error when no batch arrives for this long.
    pub stall_timeout: Duration,
}

/// Scores the learner's policy while it trains: the curves' greedy-evaluation points
/// (SB3's `EvalCallback`), e.g. [`crate::probe::HeldoutProbe`] on the held-out days.
pub trait PolicyProbe: Send {
    /// Score after every this many transitions taken (0: never).
    fn every(&self) -> u64;
    /// The greedy policy's mean reward and its mean difference to a reference controller
    /// on the same starts (`None` without a reference).
    fn score(&mut self, net: &QNetwork) -> Result<(f64, Option<f64>), LearnError>;
}

/// The newest state seen from one worker (from its batch headers).
#[derive(Clone, Debug, Default, Serialize)]
pub struct WorkerSeen {
    pub worker_id: u32,
    pub generation: u32,
    pub env_steps: u64,
    pub batches: u64,
    pub transitions: u64,
    pub mask_requests: u64,
    pub mask_cache_hits: u64,
    pub mask_fallbacks: u64,
    pub policy_version: u64,
    /// Transitions carrying a teacher's label that were kept, and those dropped because
    /// the label was out of range or outside the state's mask.
    pub labels: u64,
    pub bad_labels: u64,
    /// Batches refused whole ([`super::check`]: not finite, out of range, replayed, …).
    pub bad_batches: u64,
    /// Seconds since its last batch (a worker on another host that disappeared shows here).
    pub silent_s: f64,
    /// Its time by stage, as its newest batch says (since its last start).
    pub stages: crate::stages::WorkerStages,
    /// Generation and next expected batch number, once a batch of it was taken.
    #[serde(skip)]
    seq: Option<SeqState>,
    #[serde(skip)]
    last_batch: Option<Instant>,
}

/// Progress is reported at most this often.
const REPORT: Duration = Duration::from_millis(250);

/// Report the progress with the workers as they are now.
fn report(
    p: &mut LearnerProgress,
    workers: &HashMap<u32, WorkerSeen>,
    started: Instant,
    progress: &mut dyn FnMut(&LearnerProgress),
) {
    p.workers = seen(workers);
    p.elapsed_s = started.elapsed().as_secs_f64();
    progress(p);
}

/// The workers seen so far, by id, with how long each has been silent.
fn seen(workers: &HashMap<u32, WorkerSeen>) -> Vec<WorkerSeen> {
    let mut v: Vec<WorkerSeen> = workers
        .values()
        .map(|w| WorkerSeen {
            silent_s: w.last_batch.map_or(0.0, |t| t.elapsed().as_secs_f64()),
            ..w.clone()
        })
        .collect();
    v.sort_by_key(|w| w.worker_id);
    v
}

/// The result of a pipeline run's learner.
#[derive(Debug)]
pub struct LearnerOutcome {
    pub net: QNetwork,
    pub curves: Vec<CurvePoint>,
    pub progress: LearnerProgress,
}

/// The labelled transitions of `batch` whose label is bad, with the first one's reason.
fn bad_labels(batch: &[Transition]) -> (usize, Option<String>) {
    let mut first = None;
    let n = batch
        .iter()
        .filter_map(|t| match t.teacher_label() {
            Some(Err(e)) => {
                first.get_or_insert_with(|| format!("env {} step {}: {e}", t.env_id, t.step));
                Some(())
            }
            _ => None,
        })
        .count();
    (n, first)
}

/// The teacher's decision carried by `t`, as a demonstration (its state, mask and the
/// label as the action); `None` when `t` is unlabelled or its label is bad.
fn demonstration(t: &Transition) -> Option<Transition> {
    let a = t.teacher_label()?.ok()?;
    Some(Transition {
        obs: t.obs,
        next_obs: t.obs,
        mask: t.mask,
        next_mask: t.mask,
        env_id: t.env_id,
        step: t.step,
        action: a.index(),
        horizon: 1,
        episode_id: t.episode_id,
        policy_version: t.policy_version,
        ..Transition::zeroed()
    })
}

/// Run the learner until `spec.train.total_timesteps` transitions are in the replay (or
/// `stop`), then tell the workers the run is done.
///
/// With a teacher (`[dqn] teacher`), the transitions that carry its label also go, as
/// demonstrations, to the run directory's `demos.bin`, and every update adds the
/// large-margin loss on a batch of them. A label out of range or outside its state's mask
/// drops the whole transition, counted per worker and named in the log.
#[allow(clippy::too_many_arguments)]
pub fn run_learner(
    cfg: &Config,
    norm: Normalizer,
    spec: &LearnerSpec,
    rx: &mut dyn TransitionReceiver,
    pol: &mut dyn PolicyPublisher,
    stop: &AtomicBool,
    mut probe: Option<&mut dyn PolicyProbe>,
    progress: &mut dyn FnMut(&LearnerProgress),
) -> Result<LearnerOutcome, PipeError> {
    let d = &cfg.dqn;
    let ts = &spec.train;
    hvacrl_learner::teacher::check_head(&cfg.dqn)?;
    std::fs::create_dir_all(&ts.dir)
        .map_err(|e| PipeError::Invalid(format!("creating {}: {e}", ts.dir.display())))?;
    let teaching = hvacrl_learner::teacher::teaching_of(&cfg.dqn);
    let mut demos: Option<ReplayFile> = match teaching {
        Some(_) => Some(open_ring(ts, &demos_path(&ts.dir), d.teacher_buffer)?),
        None => None,
    };
    let mut demo_batch: Vec<Transition> = Vec::with_capacity(d.batch_size as usize);
    let mut demo_buf: Vec<Transition> = Vec::new();
    let Resumed {
        mut dqn,
        env_steps,
        mut curves,
        mut rng,
        hidden,
    } = new_or_resumed(cfg, norm, ts)?;
    let mut replay = open_replay(cfg, ts)?;
    let mut nstep = NStep::new(d.n_step as usize, d.gamma);
    let mut aggregated: Vec<Transition> = Vec::new();
    let started = Instant::now();
    let mut p = LearnerProgress {
        consumed: env_steps,
        counters: Counters::start(ts.total_timesteps, dqn.updates),
        ..LearnerProgress::default()
    };
    let start_updates = dqn.updates;
    let start_consumed = env_steps;
    let mut buf = Vec::new();
    publish(pol, &dqn, spec.rules.run_tag, &mut p, 0, &mut buf)?;
    let mut last_snapshot = Instant::now();
    let mut workers: HashMap<u32, WorkerSeen> = HashMap::new();
    let rules = &spec.rules;
    // (worker, kind) pairs already named in the log: the first of each is, not a flood.
    let mut warned: HashSet<(u32, DefectKind)> = HashSet::new();
    // Running episode reward per environment: (episode id, sum).
    let mut episodes: HashMap<u32, (u64, f64)> = HashMap::new();
    let mut sample = Vec::with_capacity(d.batch_size as usize);
    let interval = d.target_update_interval.max(1) as u64;
    let mut syncs = p.consumed / interval;
    let mut last_batch = Instant::now();
    let mut last_report = Instant::now();
    let next_after = |consumed: u64| {
        consumed
            .checked_div(ts.checkpoint_every)
            .map_or(u64::MAX, |k| (k + 1) * ts.checkpoint_every)
    };
    let mut next_checkpoint = next_after(p.consumed);
    let probe_every = probe.as_ref().map_or(0, |pr| pr.every());
    let mut next_probe = p
        .consumed
        .checked_div(probe_every)
        .map_or(u64::MAX, |k| (k + 1) * probe_every);
    while p.consumed < ts.total_timesteps {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // Take every pending batch. iceoryx2 hands out the first publisher's samples first,
        // so taking one batch per round would starve the other workers; emptying every
        // queue each round serves them all.
        let t = Instant::now();
        let mut failure: Option<PipeError> = None;
        let mut got = false;
        let enough = std::cell::Cell::new(false);
        let mut take = |h: &TransitionBatchHeader, batch: &[Transition]| {
            if failure.is_some() {
                return;
            }
            // Nothing of a batch is used before all of it was checked.
            let checked = rules.check_header(h, batch.len()).and_then(|()| {
                BatchRules::check_seq(h, workers.get(&h.worker_id).and_then(|w| w.seq))
            });
            if let Err(defect) = checked.and_then(|()| rules.check_transitions(batch)) {
                refuse(&mut p, &mut workers, &mut warned, rules, h, defect);
                return;
            }
            let w = workers.entry(h.worker_id).or_insert_with(|| WorkerSeen {
                worker_id: h.worker_id,
                ..WorkerSeen::default()
            });
            let next = match w.seq {
                // A restarted worker numbers its batches from 0 again.
                Some(at) if at.generation == h.generation => at.next,
                _ => 0,
            };
            if h.seq > next {
                p.lost_batches += h.seq - next;
            }
            w.generation = h.generation;
            w.seq = Some(SeqState {
                generation: h.generation,
                next: h.seq + 1,
            });
            w.last_batch = Some(Instant::now());
            w.env_steps = h.env_steps;
            w.batches += 1;
            w.transitions += batch.len() as u64;
            w.mask_requests = h.mask_requests;
            w.mask_cache_hits = h.mask_cache_hits;
            w.mask_fallbacks = h.mask_fallbacks;
            w.policy_version = h.policy_version;
            w.stages = crate::stages::WorkerStages::of_header(h);
            if p.first_batch_s.is_none() {
                p.first_batch_s = Some(started.elapsed().as_secs_f64());
            }
            // Labels are checked before anything is learned from the batch.
            let batch: Cow<[Transition]> = match bad_labels(batch) {
                (0, _) => Cow::Borrowed(batch),
                (n, why) => {
                    if w.bad_labels == 0 {
                        tracing::warn!(
                            "worker {}: dropped {n} transition(s) with a bad teacher label ({}); counted per worker",
                            h.worker_id,
                            why.unwrap_or_default()
                        );
                    }
                    w.bad_labels += n as u64;
                    p.bad_labels += n as u64;
                    Cow::Owned(
                        batch
                            .iter()
                            .filter(|t| !matches!(t.teacher_label(), Some(Err(_))))
                            .copied()
                            .collect(),
                    )
                }
            };
            // The run takes exactly its budget: what a batch holds beyond it is counted,
            // not used.
            let room = ts.total_timesteps.saturating_sub(p.consumed) as usize;
            let batch: &[Transition] = if batch.len() > room {
                p.unused_at_end += (batch.len() - room) as u64;
                &batch[..room]
            } else {
                &batch
            };
            if let Some(dm) = demos.as_mut() {
                demo_buf.clear();
                demo_buf.extend(batch.iter().filter_map(demonstration));
                w.labels += demo_buf.len() as u64;
                p.labels += demo_buf.len() as u64;
                if let Err(e) = dm.push_slice(&demo_buf) {
                    failure = Some(e.into());
                    return;
                }
            }
            let pushed = if nstep.n() == 1 {
                replay.push_slice(batch)
            } else {
                aggregated.clear();
                for tr in batch {
                    nstep.push(tr, &mut |x| aggregated.push(x));
                }
                replay.push_slice(&aggregated)
            };
            if let Err(e) = pushed {
                failure = Some(e.into());
                return;
            }
            p.batches += 1;
            for tr in batch {
                p.consumed += 1;
                let e = episodes.entry(tr.env_id).or_insert((tr.episode_id, 0.0));
                if e.0 != tr.episode_id {
                    *e = (tr.episode_id, 0.0);
                }
                e.1 += tr.reward as f64;
                if tr.done != 0 || tr.truncated != 0 {
                    curves.push(CurvePoint {
                        algo: ts.algo.clone(),
                        seed: ts.seed,
                        env_step: p.consumed,
                        episode_reward: e.1,
                        fold: 0,
                        vs_reference: None,
                        greedy_eval: false,
                    });
                    p.counters.last_episode_reward = e.1;
                    p.counters.episodes += 1;
                    episodes.remove(&tr.env_id);
                }
            }
            enough.set(p.consumed >= ts.total_timesteps);
        };
        for _ in 0..MAX_DRAIN {
            if enough.get() || !rx.receive(&mut take)? {
                break;
            }
            got = true;
        }
        if let Some(e) = failure {
            return Err(e);
        }
        if !got {
            let idle = Instant::now();
            if last_batch.elapsed() > spec.stall_timeout {
                return Err(PipeError::Closed(format!(
                    "the learner received no transitions for {:.0} s (workers stopped or stuck?)",
                    spec.stall_timeout.as_secs_f64()
                )));
            }
            rx.wait(Duration::from_millis(1));
            pol.connect_new()?;
            // A worker across a tunnel that came after the last snapshot never gets it
            // (the history stays on this host): while nothing arrives, publish again.
            if last_snapshot.elapsed() >= IDLE_REPUBLISH {
                publish(pol, &dqn, spec.rules.run_tag, &mut p, 0, &mut buf)?;
                last_snapshot = Instant::now();
            }
            p.idle_s += idle.elapsed().as_secs_f64();
            if last_report.elapsed() > REPORT {
                report(&mut p, &workers, started, progress);
                last_report = Instant::now();
            }
            continue;
        }
        p.replay_s += t.elapsed().as_secs_f64();
        last_batch = Instant::now();

        // Target network, then the updates these transitions owe.
        if p.consumed / interval > syncs {
            syncs = p.consumed / interval;
            dqn.sync_target();
        }
        let t = Instant::now();
        let owed = if p.consumed >= d.learning_starts {
            (spec.replay_ratio * (p.consumed - d.learning_starts) as f64) as u64
        } else {
            0
        };
        dqn.opt.lr = learning_rate_at(
            d.learning_rate,
            p.consumed,
            ts.total_timesteps,
            d.lr_final_fraction,
        );
        while dqn.updates < owed && !replay.is_empty() {
            let u = match (demos.as_mut(), teaching) {
                (Some(dm), Some(t)) if !dm.is_empty() => {
                    // `teacher_share` of the batch's rows are demonstrations (0: a whole
                    // batch of them beside a whole replay batch).
                    let (from_replay, from_demos) = d.taught_rows();
                    replay.sample_uniform(&mut rng, from_replay, &mut sample);
                    dm.sample_uniform(&mut rng, from_demos, &mut demo_batch);
                    dqn.update_taught(&sample, &demo_batch, Some(t))
                }
                _ => {
                    replay.sample_uniform(&mut rng, d.batch_size as usize, &mut sample);
                    dqn.update(&sample)
                }
            };
            p.counters.loss = u.loss;
            p.counters.mean_q = u.mean_q;
            if last_report.elapsed() > REPORT {
                p.counters.updates = dqn.updates;
                report(&mut p, &workers, started, progress);
                last_report = Instant::now();
            }
        }
        p.counters.updates = dqn.updates;
        p.update_s += t.elapsed().as_secs_f64();
        p.counters.epsilon = epsilon(
            p.consumed,
            ts.total_timesteps,
            d.exploration_fraction,
            d.exploration_final_eps,
        );
        let learned = p
            .consumed
            .saturating_sub(start_consumed.max(d.learning_starts));
        p.replay_ratio = if learned > 0 {
            (dqn.updates - start_updates) as f64 / learned as f64
        } else {
            0.0
        };

        if let Some(pr) = probe.as_mut().filter(|_| p.consumed >= next_probe) {
            next_probe = (p.consumed / probe_every + 1) * probe_every;
            let t = Instant::now();
            let (mean, vs) = pr.score(&dqn.policy())?;
            curves.push(CurvePoint {
                algo: ts.algo.clone(),
                seed: ts.seed,
                env_step: p.consumed,
                episode_reward: mean,
                fold: 0,
                vs_reference: vs,
                greedy_eval: true,
            });
            p.probe_s += t.elapsed().as_secs_f64();
        }
        p.demos = demos.as_ref().map_or(0, |dm| dm.len() as u64);
        if p.consumed >= next_checkpoint {
            if let Some(dm) = &demos {
                dm.flush()?;
            }
            keep(&replay, &dqn, ts, p.consumed, &hidden, &curves)?;
            next_checkpoint = next_after(p.consumed);
        }
        let finished = p.consumed >= ts.total_timesteps;
        if !finished && (spec.lockstep || last_snapshot.elapsed() >= spec.snapshot_interval) {
            publish(pol, &dqn, spec.rules.run_tag, &mut p, 0, &mut buf)?;
            last_snapshot = Instant::now();
        }
        if last_report.elapsed() > REPORT || finished {
            report(&mut p, &workers, started, progress);
            last_report = Instant::now();
        }
    }
    // Tell the workers, then keep the state.
    publish(
        pol,
        &dqn,
        spec.rules.run_tag,
        &mut p,
        PolicyHeader::FLAG_DONE,
        &mut buf,
    )?;
    // What the workers sent beyond the run's length is counted, not used.
    for _ in 0..MAX_DRAIN {
        let mut n = 0u64;
        if !rx.receive(&mut |_, b| n = b.len() as u64)? {
            break;
        }
        p.unused_at_end += n;
    }
    // The n-step windows still open end here, as at the end of an episode.
    let mut pushed = Ok(());
    nstep.flush_all(&mut |x| {
        if pushed.is_ok() {
            pushed = replay.push(&x);
        }
    });
    pushed?;
    if let Some(dm) = &demos {
        dm.flush()?;
    }
    keep(&replay, &dqn, ts, p.consumed, &hidden, &curves)?;
    report(&mut p, &workers, started, progress);
    Ok(LearnerOutcome {
        net: dqn.policy(),
        curves,
        progress: p,
    })
}

/// Checkpoint: the replay's committed state, then the learner's (so a resumed run never
/// holds a checkpoint newer than its replay).
/// Count batch `h`, refused for `defect`, for its worker (when its index is one of the
/// run's) and its kind, and name the first of each worker and kind in the log.
fn refuse(
    p: &mut LearnerProgress,
    workers: &mut HashMap<u32, WorkerSeen>,
    warned: &mut HashSet<(u32, DefectKind)>,
    rules: &BatchRules,
    h: &TransitionBatchHeader,
    defect: Defect,
) {
    let kind = defect.kind();
    p.bad_batches += 1;
    *p.bad_batch_kinds.entry(kind).or_default() += 1;
    if matches!(kind, DefectKind::Schema | DefectKind::Run) {
        p.foreign_batches += 1;
    }
    let known = h.worker_id < rules.workers;
    if known {
        workers
            .entry(h.worker_id)
            .or_insert_with(|| WorkerSeen {
                worker_id: h.worker_id,
                ..WorkerSeen::default()
            })
            .bad_batches += 1;
    }
    let who = if known { h.worker_id } else { u32::MAX };
    if warned.insert((who, kind)) {
        tracing::warn!(
            "refused a batch of {} transition(s) from worker {} (generation {}, batch {}): {defect}; refused batches are counted per worker and kind, never learned from",
            h.count,
            h.worker_id,
            h.generation,
            h.seq
        );
    }
}

fn keep(
    replay: &hvacrl_learner::replay::ReplayFile,
    dqn: &Dqn,
    ts: &TrainSpec,
    consumed: u64,
    hidden: &[usize],
    curves: &[CurvePoint],
) -> Result<(), PipeError> {
    replay.flush()?;
    save(dqn, &meta_of(ts, dqn, consumed, hidden), curves, &ts.dir)?;
    Ok(())
}

/// Publish the online network as the next snapshot.
fn publish(
    pol: &mut dyn PolicyPublisher,
    dqn: &Dqn,
    run_tag: u64,
    p: &mut LearnerProgress,
    flags: u32,
    buf: &mut Vec<u8>,
) -> Result<(), PipeError> {
    let t = Instant::now();
    // Versions count snapshots (updates may not move between two of them).
    let version = p.snapshots + p.snapshots_skipped + 1;
    let mut h: PolicyHeader = snapshot::encode(&dqn.online, version, run_tag, buf);
    h.transitions_consumed = p.consumed;
    h.updates = dqn.updates;
    h.flags = flags;
    if pol.publish(&h, buf)? {
        p.snapshots += 1;
    } else {
        p.snapshots_skipped += 1;
    }
    p.snapshot_s += t.elapsed().as_secs_f64();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::{transition_channel, PolicyCell, TransitionSender};
    use hvacrl_schema::schema_fingerprint;

    fn header(run_tag: u64, seq: u64, count: usize) -> TransitionBatchHeader {
        TransitionBatchHeader {
            schema_fingerprint: schema_fingerprint(),
            run_tag,
            seq,
            count: count as u32,
            ..TransitionBatchHeader::default()
        }
    }

    /// A learner of `total` transitions in `dir`, run id tag 7, replay ratio 0.5.
    fn spec(dir: &std::path::Path, total: u64) -> LearnerSpec {
        LearnerSpec {
            train: TrainSpec {
                algo: "masked-dqn".into(),
                seed: 0,
                total_timesteps: total,
                dir: dir.to_path_buf(),
                checkpoint_every: 0,
                resume: false,
                stop: None,
                monitor: Default::default(),
            },
            rules: BatchRules {
                fingerprint: schema_fingerprint(),
                run_tag: 7,
                workers: 4,
                max_batch: 16,
                reward_floor: -500.0,
            },
            replay_ratio: 0.5,
            snapshot_interval: Duration::from_millis(1),
            lockstep: false,
            stall_timeout: Duration::from_secs(10),
        }
    }

    /// An untaught learner small enough to train in a test: 8 hidden units, batches of 8,
    /// learning after 16 transitions.
    fn untaught_tiny() -> Config {
        let mut cfg = Config::defaults();
        cfg.dqn.teacher = hvacrl_config::Teacher::None;
        cfg.dqn.hidden = vec![8];
        cfg.dqn.learning_starts = 16;
        cfg.dqn.batch_size = 8;
        cfg
    }

    /// Run the learner on what `rx` holds.
    fn learn(cfg: &Config, spec: &LearnerSpec, rx: &mut dyn TransitionReceiver) -> LearnerOutcome {
        let mut cell = PolicyCell::new();
        let stop = AtomicBool::new(false);
        run_learner(
            cfg,
            Normalizer::identity(),
            spec,
            rx,
            &mut cell,
            &stop,
            None,
            &mut |_| {},
        )
        .unwrap()
    }

    #[test]
    fn gaps_and_foreign_batches_are_counted_and_the_ratio_holds() {
        let cfg = untaught_tiny();
        let dir = std::env::temp_dir().join(format!("hvacrl-learner-test-{}", std::process::id()));
        let spec = spec(&dir, 48);
        let (mut tx, mut rx) = transition_channel(8);
        let mut batch = vec![Transition::zeroed(); 16];
        batch[15].truncated = 1;
        // Batches 0 and 1, then 3 (2 never arrives), and one of another run between them.
        for (tag, seq) in [(7, 0), (7, 1), (99, 2), (7, 3)] {
            tx.send(&header(tag, seq, 16), &batch).unwrap();
        }
        let out = learn(&cfg, &spec, &mut rx);
        let p = &out.progress;
        assert_eq!(p.consumed, 48);
        assert_eq!(p.lost_batches, 1);
        assert_eq!(p.foreign_batches, 1);
        // 0.5 updates per transition after the first 16.
        assert_eq!(p.counters.updates, 16);
        assert!((p.replay_ratio - 0.5).abs() < 1e-9, "{}", p.replay_ratio);
        // Each batch taken ends an episode (its last step is truncated).
        assert_eq!(out.curves.len(), 3);
        assert!(dir.join("checkpoint.safetensors").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Labelled transitions become demonstrations; a label out of range, outside its
    /// state's mask or with a bad flag drops its transition, counted for its worker, and
    /// never reaches the replay.
    #[test]
    fn bad_labels_are_counted_per_worker_and_never_learned_from() {
        use hvacrl_schema::{JointAction, Mask, N_ZONES};
        let mut cfg = Config::defaults();
        cfg.dqn.hidden = vec![8];
        cfg.dqn.learning_starts = 8;
        cfg.dqn.batch_size = 8;
        cfg.dqn.n_step = 1;
        let dir =
            std::env::temp_dir().join(format!("hvacrl-learner-labels-{}", std::process::id()));
        let spec = spec(&dir, 28);
        let (mut tx, mut rx) = transition_channel(8);
        let good = JointAction::from_levels([0, 1, 0, 1, 0, 1, 0]).unwrap();
        let narrow = Mask::from_zone_sets([0b0011; N_ZONES]).unwrap();
        let mut batch = vec![Transition::zeroed(); 16];
        for (i, t) in batch.iter_mut().enumerate() {
            t.mask = narrow.bits();
            t.step = i as u32;
            if i % 2 == 0 {
                *t = t.with_label(good);
            }
        }
        // Worker 1: 16 transitions, 8 labelled, all good.
        let mut h = header(7, 0, 16);
        h.worker_id = 1;
        tx.send(&h, &batch).unwrap();
        // Worker 2: the same with three bad labels (out of range, outside the mask, a
        // flag that is not 0/1).
        batch[0].label = 20_000;
        batch[2] = batch[2].with_label(JointAction::from_levels([3; N_ZONES]).unwrap());
        batch[5].labelled = 9;
        let mut h = header(7, 0, 16);
        h.worker_id = 2;
        tx.send(&h, &batch).unwrap();
        let out = learn(&cfg, &spec, &mut rx);
        let p = &out.progress;
        assert_eq!(p.bad_labels, 3);
        assert_eq!(p.consumed, 16 + 12, "the three are dropped, not consumed");
        assert_eq!(p.labels, 8 + 6);
        assert_eq!(p.demos, 14);
        let seen = |id: u32| {
            p.workers
                .iter()
                .find(|w| w.worker_id == id)
                .unwrap()
                .clone()
        };
        assert_eq!((seen(1).labels, seen(1).bad_labels), (8, 0));
        assert_eq!((seen(2).labels, seen(2).bad_labels), (6, 3));
        assert!(p.counters.updates > 0, "the learner kept training");
        // Nothing with a bad label is in the replay.
        let replay = hvacrl_learner::replay::check(dir.join("replay.bin")).unwrap();
        assert_eq!(replay.kept, 28);
        let demos = hvacrl_learner::replay::check(dir.join("demos.bin")).unwrap();
        assert_eq!(demos.kept, 14);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A fuzz of the learner's door: 12,000 batches forged (another schema or run, a
    /// worker index past the run's, a count that is not the payload's, empty or oversized,
    /// a batch number already taken, header padding), filled with NaN or infinities,
    /// or out of range (actions, masks, flags, steps, horizons, rewards), in random order
    /// among good ones. None reaches the replay, each is counted under its kind, and the
    /// learner trains on the good ones as if the others had not come.
    #[test]
    fn forged_truncated_and_out_of_range_batches_never_reach_the_replay() {
        use hvacrl_schema::{JointAction, Mask, Rng, N_ZONES};
        let mut cfg = untaught_tiny();
        cfg.dqn.n_step = 1;
        let dir = std::env::temp_dir().join(format!("hvacrl-learner-fuzz-{}", std::process::id()));
        const FORGED: usize = 12_000;
        const GOOD_EVERY: usize = 40;
        let good_batches = FORGED / GOOD_EVERY + 1;
        let spec = spec(&dir, (good_batches * 3) as u64);
        let (mut tx, mut rx) = transition_channel(FORGED + good_batches + 1);
        let mut rng = Rng::seed_from_u64(11);
        let good = |seq: u64, n: usize| {
            let mut h = header(7, seq, n);
            h.worker_id = 1;
            h.generation = 2;
            let b: Vec<Transition> = (0..n)
                .map(|i| {
                    let mut t = Transition::zeroed();
                    t.obs[0] = 1.0; // what a good transition carries
                    t.reward = -30.0;
                    t.step = 480 + i as u32;
                    t
                })
                .collect();
            (h, b)
        };
        let mut seq = 0u64;
        let mut sent_good = 0usize;
        let mut kinds = std::collections::BTreeMap::<DefectKind, u64>::new();
        for i in 0..FORGED {
            if i % GOOD_EVERY == 0 {
                tx.send(&good(seq, 3).0, &good(seq, 3).1).unwrap();
                seq += 1;
                sent_good += 1;
            }
            let n = 1 + rng.below(3) as usize;
            let (mut h, mut b) = good(seq, n);
            for t in b.iter_mut() {
                t.obs[0] = -1.0; // what a forged one carries, if it got through
            }
            let k = rng.below(b.len() as u64) as usize;
            let at = rng.below(hvacrl_schema::layout::OBS_DIM as u64) as usize;
            let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][rng.below(3) as usize];
            let kind = match rng.below(22) {
                0 => {
                    h.schema_fingerprint ^= 1 << rng.below(64);
                    DefectKind::Schema
                }
                1 => {
                    h.run_tag = rng.next_u64() | 8;
                    DefectKind::Run
                }
                2 => {
                    h.worker_id = 4 + rng.below(1 << 20) as u32;
                    DefectKind::Worker
                }
                3 => {
                    // Truncated: the header promises more than the payload holds.
                    h.count = n as u32 + 1 + rng.below(100) as u32;
                    DefectKind::Count
                }
                4 => {
                    b.clear();
                    h.count = 0;
                    DefectKind::Size
                }
                5 => {
                    b = vec![b[0]; 17];
                    h.count = 17;
                    DefectKind::Size
                }
                6 => {
                    h.seq = rng.below(seq);
                    DefectKind::Sequence
                }
                7 => {
                    h._pad = 1 + rng.below(1 << 31) as u32;
                    DefectKind::Field
                }
                8 => {
                    b[k].obs[at] = bad;
                    DefectKind::NonFinite
                }
                9 => {
                    b[k].next_obs[at] = bad;
                    DefectKind::NonFinite
                }
                10 => {
                    b[k].reward = bad;
                    DefectKind::NonFinite
                }
                11 => {
                    b[k].zone_rewards[rng.below(N_ZONES as u64) as usize] = bad;
                    DefectKind::NonFinite
                }
                12 => {
                    b[k].action = 16_384 + rng.below(49_152) as u16;
                    DefectKind::Action
                }
                13 => {
                    b[k].mask = Mask::singleton(JointAction::OFF).bits();
                    b[k].action = 1 + rng.below(16_383) as u16;
                    DefectKind::Action
                }
                14 => {
                    b[k].mask = (rng.next_u64() as u32) | (1 << 28);
                    DefectKind::Mask
                }
                15 => {
                    b[k].next_mask &= !(0xF << (4 * rng.below(N_ZONES as u64)));
                    DefectKind::Mask
                }
                16 => {
                    b[k].reward = 1e-3 + rng.uniform() as f32 * 1e6;
                    DefectKind::Reward
                }
                17 => {
                    b[k].reward = -500.5 - rng.uniform() as f32 * 1e9;
                    DefectKind::Reward
                }
                18 => {
                    b[k].done = 2 + rng.below(254) as u8;
                    DefectKind::Field
                }
                19 => {
                    b[k].step = 1441 + rng.below(1 << 30) as u32;
                    DefectKind::Field
                }
                20 => {
                    b[k].horizon = 2 + rng.below(1000) as u32;
                    DefectKind::Field
                }
                _ => {
                    b[k]._pad2 = 1 + rng.below(1 << 31) as u32;
                    DefectKind::Field
                }
            };
            *kinds.entry(kind).or_default() += 1;
            tx.send(&h, &b).unwrap();
        }
        tx.send(&good(seq, 3).0, &good(seq, 3).1).unwrap();
        sent_good += 1;
        assert_eq!(sent_good, good_batches);
        let out = learn(&cfg, &spec, &mut rx);
        let p = &out.progress;
        assert_eq!(
            p.bad_batches, FORGED as u64,
            "every forged batch is counted"
        );
        assert_eq!(p.bad_batch_kinds, kinds, "each under its kind");
        assert_eq!(p.consumed, 3 * good_batches as u64);
        assert_eq!(
            p.lost_batches, 0,
            "refused batches do not read as lost ones"
        );
        assert!(p.counters.updates > 0, "the learner kept training");
        let w = p.workers.iter().find(|w| w.worker_id == 1).unwrap();
        assert_eq!(w.batches, good_batches as u64);
        assert!(w.bad_batches > 0);
        let (replay, _) = hvacrl_learner::replay::ReplayFile::open(dir.join("replay.bin")).unwrap();
        assert_eq!(replay.len(), 3 * good_batches);
        for i in 0..replay.len() {
            assert_eq!(
                replay.get(i).obs[0],
                1.0,
                "slot {i} holds a forged transition"
            );
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
