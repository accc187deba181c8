//! A simulator worker: M environments stepped together (rayon), masks from the mask
//! service, actions from the newest policy snapshot it holds (ε-greedy inside the mask),
//! transitions published in batches. The same loop runs as a thread (one-process mode)
//! or as the `hvacrl sim-worker` process.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hvacrl_config::Config;
use hvacrl_mask::client::{MaskClient, MaskQuery};
use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{
    schema_fingerprint, JointAction, Mask, Rng, Transition, TransitionBatchHeader,
};
use hvacrl_sim::env::VecEnv;
use hvacrl_sim::episode::DayLibrary;
use serde::{Deserialize, Serialize};

use super::snapshot;
use super::stages::WorkerStages;
use super::transport::{Delivery, PolicySubscriber, TransitionSender};
use super::PipeError;
use hvacrl_learner::dqn::{epsilon, Normalizer, QNetwork};
use hvacrl_learner::nn::Workspace;
use hvacrl_learner::teacher::{TeacherSpec, TeacherStats, WorkerTeacher};

/// What one worker does.
#[derive(Clone, Debug)]
pub struct WorkerSpec {
    /// Run id (for messages) and its tag (stamped on batches).
    pub run: String,
    pub run_tag: u64,
    /// Worker index, 0..N.
    pub worker_id: u32,
    /// Start count of this worker (0, then +1 per restart): new streams, new episode ids.
    pub generation: u32,
    /// Environments.
    pub envs: usize,
    /// The run's seed.
    pub seed: u64,
    /// Environment steps of the whole run (the exploration schedule's length).
    pub total_timesteps: u64,
    /// Steps of all environments per published batch.
    pub batch_steps: usize,
    /// Act on a batch only with a policy that has learned from all transitions sent.
    pub lockstep: bool,
    /// `[dqn] hidden`.
    pub hidden: Vec<usize>,
    /// `[dqn] head`.
    pub head: hvacrl_learner::qhead::Head,
    /// Most mask requests in flight at once (`[mask_service] max_requests_per_client`).
    pub max_requests: usize,
    /// Give up when the learner takes nothing for this long.
    pub stall_timeout: Duration,
}

impl WorkerSpec {
    /// The id of environment `i` of this worker, unique in the run.
    pub fn env_id(&self, i: usize) -> u32 {
        self.worker_id * self.envs as u32 + i as u32
    }
}

/// What a worker did, and where its time went.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct WorkerReport {
    pub worker_id: u32,
    pub generation: u32,
    pub env_steps: u64,
    pub batches: u64,
    /// Sends refused because the learner's queue was full (each retried).
    pub full_retries: u64,
    /// Sends refused because no learner was connected (each retried).
    pub no_learner_retries: u64,
    pub policy_updates: u64,
    pub newest_policy: u64,
    /// Snapshots refused (torn, other architecture): the worker kept its policy.
    pub bad_snapshots: u64,
    /// Snapshots of another run (never expected).
    pub foreign_snapshots: u64,
    pub mask_requests: u64,
    pub mask_cache_hits: u64,
    pub mask_fallbacks: u64,
    /// Seconds: the whole loop, the simulator, masks, acting, sending (the transport's
    /// own cost), waiting on a full queue or for the lock step, taking snapshots.
    pub total_s: f64,
    pub sim_s: f64,
    pub mask_s: f64,
    pub act_s: f64,
    pub send_s: f64,
    pub wait_s: f64,
    pub snapshot_s: f64,
    /// The teacher's decisions, the steps it acted and its planning time (`[dqn]
    /// teacher`; zero when untaught).
    #[serde(default)]
    pub teacher: TeacherStats,
    /// Why it stopped.
    pub stopped_by: String,
}

impl WorkerReport {
    /// Its time so far by stage (`teach_s`: the teacher's planning, by the teacher's own
    /// clock; `started`: when the loop started).
    fn stages(&self, teach_s: f64, started: Instant) -> WorkerStages {
        WorkerStages {
            simulate_s: self.sim_s,
            act_s: self.act_s,
            teach_s,
            mask_s: self.mask_s,
            publish_s: self.send_s,
            wait_s: self.wait_s + self.snapshot_s,
            total_s: started.elapsed().as_secs_f64(),
        }
    }
}

/// Masks of a batch of states.
fn masks_for(
    client: &mut Option<MaskClient>,
    queries: &[MaskQuery<'_>],
    max_requests: usize,
) -> Result<Vec<Mask>, PipeError> {
    let Some(c) = client else {
        return Ok(vec![Mask::FULL; queries.len()]);
    };
    let mut out = Vec::with_capacity(queries.len());
    for chunk in queries.chunks(max_requests.max(1)) {
        let answers = c
            .request_many(chunk)
            .map_err(|e| PipeError::Mask(e.to_string()))?;
        out.extend(answers.into_iter().map(|a| a.mask));
    }
    Ok(out)
}

/// A state to ask the mask of: its environment, recorded day, minute and window.
struct Ask {
    env: usize,
    day_of_year: u32,
    minute_of_day: u32,
    obs: ObsWindow,
}

impl Ask {
    /// Environment `i`'s current state.
    fn current(venv: &VecEnv, i: usize) -> Ask {
        let e = &venv.envs()[i];
        Ask {
            env: i,
            day_of_year: e.day().map(|d| d.day_of_year).unwrap_or(0),
            minute_of_day: e.minute_of_day(),
            obs: *e.obs(),
        }
    }
}

/// The masks of `states`, asked together (the service batches them).
fn masks_of(
    client: &mut Option<MaskClient>,
    spec: &WorkerSpec,
    states: &[Ask],
) -> Result<Vec<Mask>, PipeError> {
    let queries: Vec<MaskQuery> = states
        .iter()
        .map(|a| MaskQuery {
            env_id: spec.env_id(a.env),
            day_of_year: a.day_of_year,
            minute_of_day: a.minute_of_day,
            obs: &a.obs,
        })
        .collect();
    masks_for(client, &queries, spec.max_requests)
}

/// The policy a worker acts with.
struct Held {
    net: QNetwork,
    /// Version of the snapshot in `net` (None before the first).
    version: Option<u64>,
    consumed: u64,
    done: bool,
}

impl Held {
    fn new(hidden: &[usize], head: hvacrl_learner::qhead::Head) -> Held {
        let mut rng = Rng::seed_from_u64(0);
        Held {
            net: QNetwork::new(hidden, head, Normalizer::identity(), &mut rng),
            version: None,
            consumed: 0,
            done: false,
        }
    }
}

/// Take the newest snapshot if there is one; true when the policy changed.
fn refresh(
    policy: &mut dyn PolicySubscriber,
    held: &mut Held,
    spec: &WorkerSpec,
    report: &mut WorkerReport,
) -> Result<bool, PipeError> {
    let mut outcome: Result<bool, PipeError> = Ok(false);
    let have = held.version;
    policy.latest(have, &mut |h, bytes| {
        if h.run_tag != spec.run_tag {
            report.foreign_snapshots += 1;
            return;
        }
        match snapshot::decode_into(h, bytes, &mut held.net) {
            Ok(()) => {
                report.policy_updates += 1;
                report.newest_policy = h.version;
                held.version = Some(h.version);
                held.consumed = h.transitions_consumed;
                held.done = h.done();
                outcome = Ok(true);
            }
            Err(e) => {
                report.bad_snapshots += 1;
                if report.bad_snapshots == 1 {
                    tracing::warn!("worker {}: {e}", spec.worker_id);
                }
                // A first snapshot that does not fit this worker's network cannot be
                // acted on: stop with the reason.
                if held.version.is_none() {
                    outcome = Err(e);
                }
            }
        }
    })?;
    outcome
}

/// Run one worker until the learner says the run is done or `stop` is set.
#[allow(clippy::too_many_arguments)]
pub fn run_worker(
    cfg: &Config,
    library: Arc<DayLibrary>,
    spec: &WorkerSpec,
    mut masks: Option<MaskClient>,
    tx: &mut dyn TransitionSender,
    policy: &mut dyn PolicySubscriber,
    stop: &AtomicBool,
) -> Result<WorkerReport, PipeError> {
    let started = Instant::now();
    let mut r = WorkerReport {
        worker_id: spec.worker_id,
        generation: spec.generation,
        ..WorkerReport::default()
    };
    if spec.envs == 0 {
        return Err(PipeError::Invalid(
            "a worker needs at least one environment".into(),
        ));
    }
    let stream = (spec.worker_id as u64) << 32 | spec.generation as u64;
    let mut venv = VecEnv::new(
        cfg,
        library.clone(),
        spec.envs,
        Rng::derive(spec.seed, stream).next_u64(),
    )?;
    let mut rng = Rng::derive(spec.seed ^ 0x776f_726b, stream);
    let mut obs: Vec<ObsWindow> = venv.reset_all()?;
    let mut episode: Vec<u64> = vec![(spec.generation as u64) << 32; spec.envs];
    let d = &cfg.dqn;
    let mut teacher =
        TeacherSpec::of(cfg, &library)?.map(|t| WorkerTeacher::new(cfg, &library, t, spec.envs));
    // The planner's forecast errors of an episode: one seed per (run, env, episode).
    let episode_seed = |i: usize, episode: u64| {
        Rng::derive(
            spec.seed ^ 0x7465_6163,
            (spec.env_id(i) as u64) << 40 ^ episode,
        )
        .next_u64()
    };

    // The first snapshot: the learner's initial (or resumed) network.
    let mut held = Held::new(&spec.hidden, spec.head);
    let waiting = Instant::now();
    while held.version.is_none() {
        if stop.load(Ordering::Relaxed) {
            r.stopped_by = "stop requested before the first policy".into();
            return Ok(r);
        }
        if !refresh(policy, &mut held, spec, &mut r)? {
            if waiting.elapsed() > spec.stall_timeout {
                return Err(PipeError::Closed(format!(
                    "worker {}: no policy snapshot on {:?} within {:.0} s (is the learner running?)",
                    spec.worker_id,
                    hvacrl_ipc::names::policy(&spec.run),
                    spec.stall_timeout.as_secs_f64()
                )));
            }
            policy.wait(Duration::from_millis(5));
        }
    }
    r.snapshot_s += waiting.elapsed().as_secs_f64();
    let lock_base = held.consumed;
    if let Some(t) = teacher.as_mut() {
        for (i, &e) in episode.iter().enumerate() {
            t.start_episode(i, episode_seed(i, e), held.consumed);
        }
    }

    let t = Instant::now();
    let first: Vec<Ask> = (0..spec.envs).map(|i| Ask::current(&venv, i)).collect();
    let mut mask: Vec<Mask> = masks_of(&mut masks, spec, &first)?;
    r.mask_s += t.elapsed().as_secs_f64();

    let cap = spec.envs * spec.batch_steps.max(1);
    let mut batch: Vec<Transition> = Vec::with_capacity(cap);
    let mut ws = Workspace::default();
    let mut seq = 0u64;
    let mut sent = 0u64;
    let mut greedy_idx: Vec<usize> = Vec::with_capacity(spec.envs);
    let mut greedy_obs: Vec<ObsWindow> = Vec::with_capacity(spec.envs);
    let mut greedy_masks: Vec<Mask> = Vec::with_capacity(spec.envs);
    loop {
        if stop.load(Ordering::Relaxed) {
            r.stopped_by = "stop requested".into();
            break;
        }
        let t = Instant::now();
        refresh(policy, &mut held, spec, &mut r)?;
        // Lock step: act on this batch only with a policy that has seen every transition
        // sent so far.
        if spec.lockstep && batch.is_empty() {
            let since = Instant::now();
            while held.consumed < lock_base + sent && !held.done {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                if since.elapsed() > spec.stall_timeout {
                    return Err(PipeError::Closed(format!(
                        "worker {}: the learner published no policy for {:.0} s",
                        spec.worker_id,
                        spec.stall_timeout.as_secs_f64()
                    )));
                }
                policy.wait(Duration::from_millis(1));
                refresh(policy, &mut held, spec, &mut r)?;
            }
        }
        r.snapshot_s += t.elapsed().as_secs_f64();
        let h = &held;
        if h.done {
            r.stopped_by = "the learner finished the run".into();
            break;
        }
        // ε-greedy inside the mask; the schedule follows the learner's transition count.
        let t = Instant::now();
        let eps = epsilon(
            h.consumed,
            spec.total_timesteps,
            d.exploration_fraction,
            d.exploration_final_eps,
        );
        let mut actions = vec![JointAction::OFF; spec.envs];
        greedy_idx.clear();
        greedy_obs.clear();
        greedy_masks.clear();
        for i in 0..spec.envs {
            if rng.uniform() < eps {
                actions[i] = mask[i].sample(&mut rng);
            } else {
                greedy_idx.push(i);
                greedy_obs.push(obs[i]);
                greedy_masks.push(mask[i]);
            }
        }
        if !greedy_idx.is_empty() {
            let g = h.net.greedy(&greedy_obs, &greedy_masks, &mut ws);
            for (&i, a) in greedy_idx.iter().zip(g) {
                actions[i] = a;
            }
        }
        let version = h.version.unwrap_or(0);
        r.act_s += t.elapsed().as_secs_f64();
        // The teacher's decisions: it acts its own episodes and labels every k-th state of
        // the learner's.
        let mut labels: Vec<Option<JointAction>> = vec![None; spec.envs];
        if let Some(tc) = teacher.as_mut() {
            let wanted: Vec<bool> = venv
                .envs()
                .iter()
                .enumerate()
                .map(|(i, e)| tc.decides(i, e.step_index()))
                .collect();
            if wanted.iter().any(|&w| w) {
                labels = tc.decide_all(&wanted, venv.envs(), &obs, &mask)?;
                for (i, a) in labels.iter().enumerate() {
                    if let Some(a) = a.filter(|_| tc.acts(i)) {
                        actions[i] = a;
                    }
                }
            }
        }

        let days: Vec<u32> = venv
            .envs()
            .iter()
            .map(|e| e.day().map(|d| d.day_of_year).unwrap_or(0))
            .collect();
        let t = Instant::now();
        let outs = venv.step(&actions)?;
        r.sim_s += t.elapsed().as_secs_f64();
        r.env_steps += spec.envs as u64;

        // Masks of the next states, and of the first state of every new episode (the
        // finished environments are already reset).
        let t = Instant::now();
        let mut states: Vec<Ask> = outs
            .iter()
            .enumerate()
            .map(|(i, o)| Ask {
                env: i,
                day_of_year: days[i],
                minute_of_day: o.info.minute,
                obs: o.obs,
            })
            .collect();
        for (i, o) in outs.iter().enumerate() {
            if o.done {
                states.push(Ask::current(&venv, i));
            }
        }
        let got = masks_of(&mut masks, spec, &states)?;
        r.mask_s += t.elapsed().as_secs_f64();

        let mut reset_k = spec.envs;
        for (i, out) in outs.iter().enumerate() {
            let tr = Transition {
                obs: obs[i],
                next_obs: out.obs,
                reward: out.reward as f32,
                mask: mask[i].bits(),
                next_mask: got[i].bits(),
                env_id: spec.env_id(i),
                step: out.info.minute,
                action: actions[i].index(),
                done: (out.done && !out.truncated) as u8,
                truncated: out.truncated as u8,
                horizon: 1,
                label: 0,
                labelled: 0,
                _pad: 0,
                zone_rewards: out.zone_rewards.map(|r| r as f32),
                _pad2: 0,
                episode_id: episode[i],
                policy_version: version,
            };
            batch.push(match labels[i] {
                Some(a) => tr.with_label(a),
                None => tr,
            });
            if out.done {
                episode[i] += 1;
                if let Some(tc) = teacher.as_mut() {
                    tc.start_episode(i, episode_seed(i, episode[i]), held.consumed);
                }
                obs[i] = states[reset_k].obs;
                mask[i] = got[reset_k];
                reset_k += 1;
            } else {
                obs[i] = out.obs;
                mask[i] = got[i];
            }
        }

        if batch.len() >= cap {
            let stats = masks.as_ref().map(|c| c.stats());
            let mut header = TransitionBatchHeader {
                schema_fingerprint: schema_fingerprint(),
                run_tag: spec.run_tag,
                seq,
                env_steps: r.env_steps,
                mask_requests: stats.as_ref().map(|s| s.requests.get()).unwrap_or(0),
                mask_cache_hits: stats.as_ref().map(|s| s.cache_hits.get()).unwrap_or(0),
                mask_fallbacks: stats.as_ref().map(|s| s.fallbacks()).unwrap_or(0),
                policy_version: version,
                worker_id: spec.worker_id,
                generation: spec.generation,
                count: batch.len() as u32,
                _pad: 0,
                ..TransitionBatchHeader::default()
            };
            r.stages(teacher.as_ref().map_or(0.0, |t| t.stats.plan_s), started)
                .stamp(&mut header);
            if !deliver(tx, &header, &batch, spec, stop, &mut r)? {
                break;
            }
            seq += 1;
            sent += batch.len() as u64;
            r.batches += 1;
            batch.clear();
        }
    }
    if let Some(c) = masks.as_ref() {
        let s = c.stats();
        r.mask_requests = s.requests.get();
        r.mask_cache_hits = s.cache_hits.get();
        r.mask_fallbacks = s.fallbacks();
    }
    if let Some(t) = &teacher {
        r.teacher = t.stats;
    }
    r.total_s = started.elapsed().as_secs_f64();
    Ok(r)
}

/// Send one batch until it is delivered; false when the run stopped first.
fn deliver(
    tx: &mut dyn TransitionSender,
    header: &TransitionBatchHeader,
    batch: &[Transition],
    spec: &WorkerSpec,
    stop: &AtomicBool,
    r: &mut WorkerReport,
) -> Result<bool, PipeError> {
    let mut nap = Duration::from_micros(20);
    let mut no_learner_since: Option<Instant> = None;
    let mut full_since: Option<Instant> = None;
    loop {
        let t = Instant::now();
        let d = tx.send(header, batch)?;
        r.send_s += t.elapsed().as_secs_f64();
        match d {
            Delivery::Delivered => return Ok(true),
            Delivery::Full => {
                r.full_retries += 1;
                no_learner_since = None;
                // A learner that takes nothing for this long is gone (across a tunnel, a
                // vanished learner looks like a full queue that never drains).
                give_up_after(&mut full_since, spec, || {
                    "the learner took no batch".to_string()
                })?;
            }
            Delivery::NoReceiver => {
                r.no_learner_retries += 1;
                full_since = None;
                give_up_after(&mut no_learner_since, spec, || {
                    format!(
                        "no learner on {:?}",
                        hvacrl_ipc::names::transitions(&spec.run)
                    )
                })?;
            }
        }
        if stop.load(Ordering::Relaxed) {
            r.stopped_by = "stop requested".into();
            return Ok(false);
        }
        let t = Instant::now();
        std::thread::sleep(nap);
        r.wait_s += t.elapsed().as_secs_f64();
        nap = (nap * 2).min(Duration::from_millis(5));
    }
}

/// Start `since` now if it is not running; once it is older than `spec.stall_timeout`, the
/// worker gives up: "worker N: {what} for T s".
fn give_up_after(
    since: &mut Option<Instant>,
    spec: &WorkerSpec,
    what: impl FnOnce() -> String,
) -> Result<(), PipeError> {
    if since.get_or_insert_with(Instant::now).elapsed() > spec.stall_timeout {
        return Err(PipeError::Closed(format!(
            "worker {}: {} for {:.0} s",
            spec.worker_id,
            what(),
            spec.stall_timeout.as_secs_f64()
        )));
    }
    Ok(())
}
