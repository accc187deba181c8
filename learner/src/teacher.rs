//! The planner that teaches a learner (`[dqn] teacher`), as a worker-side component of
//! the training pipeline.
//!
//! DQfD (Hester et al. 2018) with DAgger's labels (Ross et al. 2011): every simulator
//! worker holds one planner per environment ([`WorkerTeacher`]). The planner *acts* the
//! episodes that start while the learner has taken fewer than `teacher_episodes` episodes'
//! worth of transitions, and afterwards *labels* every `teacher_every`-th state the learner
//! visits. Its decision travels with the transition (`Transition::label`, flagged by
//! `Transition::labelled`); the learner checks it ([`hvacrl_schema::Transition::teacher_label`]),
//! keeps it in the run directory's `demos.bin` and adds the large-margin loss on a batch of
//! the kept decisions to every update ([`crate::dqn::Dqn::update_taught`]). A masked
//! learner's teacher plans inside its masks; plain DQN's masks are full.
//!
//! The planner runs only while training, on the training days; the evaluation acts on the
//! learner's observation alone.

use std::sync::Arc;
use std::time::Instant;

use hvacrl_config::{Config, DqnConfig, Teacher};
use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{JointAction, Mask};
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use serde::{Deserialize, Serialize};

use crate::dqn::Teaching;
use crate::error::LearnError;
use hvacrl_planner::{Mpc, MpcSpec};
use hvacrl_sim::control::Controller;

/// Who teaches, and how much (from `[dqn] teacher*`).
#[derive(Clone, Debug)]
pub struct TeacherSpec {
    /// The planner (it plans inside the learner's masks).
    pub plan: MpcSpec,
    /// Transitions (over all workers) whose episodes the teacher acts.
    pub acting_steps: u64,
    /// Label every this-many-th state of an episode the learner acts (0: never).
    pub every: u32,
    /// Threads a worker's teacher plans its environments' decisions on at once.
    pub threads: usize,
}

impl TeacherSpec {
    /// The teacher of `cfg`, or `None` for `teacher = "none"`; its forecasts are fitted on
    /// `library`'s training days. Refuses a teacher the configured head cannot learn from.
    pub fn of(cfg: &Config, library: &DayLibrary) -> Result<Option<TeacherSpec>, LearnError> {
        let d = &cfg.dqn;
        let Some(planner) = d.teacher.planner() else {
            return Ok(None);
        };
        check_head(d)?;
        let mut plan = MpcSpec::of(planner, cfg, library)?;
        plan.masked = true;
        Ok(Some(TeacherSpec {
            plan,
            acting_steps: d.teacher_episodes as u64 * cfg.episodes.steps_per_episode() as u64,
            every: d.teacher_every,
            threads: d.teacher_threads.max(1) as usize,
        }))
    }
}

/// The learner's side of teaching (`[dqn] teacher_weight`, `teacher_margin`), or `None`
/// for no teacher.
pub fn teaching_of(d: &DqnConfig) -> Option<Teaching> {
    (d.teacher != Teacher::None).then_some(Teaching {
        weight: d.teacher_weight as f32,
        margin: d.teacher_margin as f32,
        rl_weight: d.teacher_rl_weight as f32,
    })
}

/// Refuse a teacher the configured head cannot learn from (before a run writes).
pub fn check_head(d: &DqnConfig) -> Result<(), LearnError> {
    if d.teacher != Teacher::None && d.head != crate::qhead::Head::Factored {
        return Err(LearnError::Invalid(format!(
            "[dqn] teacher = \"{}\" teaches the factored head only (its margin loss takes the factored head's exact max over the mask); with head = {:?} set [dqn] teacher = \"none\"",
            d.teacher,
            d.head.name()
        )));
    }
    Ok(())
}

/// What a worker's teacher did.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct TeacherStats {
    /// Decisions taken (acted and labelled).
    pub decisions: u64,
    /// Steps the teacher acted.
    pub acted: u64,
    /// Seconds spent planning.
    pub plan_s: f64,
}

/// One planner per environment of a worker.
pub struct WorkerTeacher {
    spec: TeacherSpec,
    planners: Vec<Mpc>,
    /// The pool the decisions of one step are planned on together (`spec.threads` > 1).
    pool: Option<rayon::ThreadPool>,
    /// Whether the teacher acts environment `i`'s current episode.
    acting: Vec<bool>,
    pub stats: TeacherStats,
}

impl WorkerTeacher {
    /// Planners for `envs` environments built from `cfg` and `library`.
    pub fn new(
        cfg: &Config,
        library: &Arc<DayLibrary>,
        spec: TeacherSpec,
        envs: usize,
    ) -> WorkerTeacher {
        let planners = (0..envs)
            .map(|_| Mpc::new(cfg, library, spec.plan.clone()))
            .collect();
        let pool = (spec.threads > 1)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(spec.threads)
                    .thread_name(|i| format!("hvacrl-teacher-{i}"))
                    .build()
                    .map_err(|e| {
                        tracing::warn!(
                            "teacher: no pool of {} threads ({e}); planning on one",
                            spec.threads
                        )
                    })
                    .ok()
            })
            .flatten();
        WorkerTeacher {
            spec,
            planners,
            pool,
            acting: vec![false; envs],
            stats: TeacherStats::default(),
        }
    }

    /// Environment `i` starts an episode (`seed` seeds its planner's forecasts) when the
    /// learner has taken `consumed` transitions: the teacher acts it while that is below
    /// its acting budget.
    pub fn start_episode(&mut self, i: usize, seed: u64, consumed: u64) {
        if let Some(p) = self.planners.get_mut(i) {
            p.reset(seed);
        }
        if let Some(a) = self.acting.get_mut(i) {
            *a = consumed < self.spec.acting_steps;
        }
    }

    /// Whether the teacher acts environment `i`'s current episode.
    pub fn acts(&self, i: usize) -> bool {
        self.acting.get(i).copied().unwrap_or(false)
    }

    /// Whether the teacher decides at environment `i`'s step `step` (0-based in the
    /// episode): every step of an episode it acts, every `every`-th otherwise.
    pub fn decides(&self, i: usize, step: u32) -> bool {
        self.acts(i) || (self.spec.every > 0 && step.is_multiple_of(self.spec.every))
    }

    /// The teacher's decisions for the environments `wanted` marks (`envs`, `obs` and
    /// `masks` index alike): on `[dqn] teacher_threads` threads at once, each environment
    /// by its own planner (the same decisions as one after the other). `plan_s` counts the
    /// time the worker waited for them.
    pub fn decide_all(
        &mut self,
        wanted: &[bool],
        envs: &[Env],
        obs: &[ObsWindow],
        masks: &[Mask],
    ) -> Result<Vec<Option<JointAction>>, LearnError> {
        let n = self.planners.len();
        if [wanted.len(), envs.len(), obs.len(), masks.len()] != [n; 4] {
            return Err(LearnError::Invalid(format!(
                "teacher: {n} planners, asked with {} flags, {} environments, {} observations and {} masks",
                wanted.len(),
                envs.len(),
                obs.len(),
                masks.len()
            )));
        }
        let Some(pool) = self
            .pool
            .as_ref()
            .filter(|_| wanted.iter().filter(|&&w| w).count() > 1)
        else {
            return (0..wanted.len())
                .map(|i| {
                    wanted[i]
                        .then(|| self.decide(i, &envs[i], &obs[i], masks[i]))
                        .transpose()
                })
                .collect();
        };
        use rayon::prelude::*;
        let t = Instant::now();
        let acting = &self.acting;
        let out: Vec<Result<Option<JointAction>, LearnError>> = pool.install(|| {
            self.planners
                .par_iter_mut()
                .enumerate()
                .map(|(i, p)| {
                    if !wanted.get(i).copied().unwrap_or(false) {
                        return Ok(None);
                    }
                    plan(p, &envs[i], &obs[i], masks[i]).map(Some)
                })
                .collect()
        });
        let out: Vec<Option<JointAction>> = out.into_iter().collect::<Result<_, _>>()?;
        for (i, a) in out.iter().enumerate() {
            if a.is_some() {
                self.stats.decisions += 1;
                self.stats.acted += acting.get(i).copied().unwrap_or(false) as u64;
            }
        }
        self.stats.plan_s += t.elapsed().as_secs_f64();
        Ok(out)
    }

    /// The teacher's decision at `env`'s state inside `mask`.
    pub fn decide(
        &mut self,
        i: usize,
        env: &Env,
        obs: &ObsWindow,
        mask: Mask,
    ) -> Result<JointAction, LearnError> {
        let t = Instant::now();
        let acts = self.acts(i);
        let p = self.planners.get_mut(i).ok_or_else(|| {
            LearnError::Invalid(format!("teacher: no planner for environment {i}"))
        })?;
        let a = plan(p, env, obs, mask)?;
        self.stats.decisions += 1;
        self.stats.acted += acts as u64;
        self.stats.plan_s += t.elapsed().as_secs_f64();
        Ok(a)
    }
}

/// One planner's decision at `env`'s state inside `mask`, or the error it met.
fn plan(p: &mut Mpc, env: &Env, obs: &ObsWindow, mask: Mask) -> Result<JointAction, LearnError> {
    let a = p.act(env, obs, mask);
    match p.take_error() {
        Some(e) => Err(e.into()),
        None => Ok(a),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A teacher for the joint head is refused by name; no teacher is no teacher.
    #[test]
    fn a_teacher_for_the_joint_head_is_refused_by_name() {
        let mut cfg = Config::defaults();
        let library = crate::testing::embedded_library(&cfg);
        cfg.dqn.head = hvacrl_config::QHead::Joint;
        cfg.dqn.decomposed = false;
        let err = TeacherSpec::of(&cfg, &library)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_else(|| panic!("a teacher for the joint head was accepted"));
        assert!(
            err.contains("teacher") && err.contains("joint") && err.contains("\"none\""),
            "{err}"
        );
        cfg.dqn.teacher = Teacher::None;
        assert!(check_head(&cfg.dqn).is_ok());
        assert!(TeacherSpec::of(&cfg, &library).expect("none").is_none());
        assert!(teaching_of(&cfg.dqn).is_none());
    }

    /// The teacher acts the episodes that start inside its budget and labels every
    /// `every`-th state after them.
    #[test]
    fn the_teacher_acts_its_episodes_then_labels_every_kth_state() {
        let cfg = Config::defaults();
        let library = crate::testing::embedded_library(&cfg);
        let spec = TeacherSpec::of(&cfg, &library)
            .expect("teacher")
            .expect("the default config is taught");
        assert_eq!(cfg.episodes.steps_per_episode(), 120);
        assert_eq!(spec.acting_steps, cfg.dqn.teacher_episodes as u64 * 120);
        let every = spec.every;
        let budget = spec.acting_steps;
        let mut t = WorkerTeacher::new(&cfg, &library, spec, 2);
        t.start_episode(0, 1, budget - 1);
        t.start_episode(1, 2, budget);
        assert!(t.acts(0) && !t.acts(1));
        assert!((0..120).all(|s| t.decides(0, s)));
        let labelled = (0..120).filter(|&s| t.decides(1, s)).count();
        assert_eq!(labelled, 120usize.div_ceil(every as usize));
    }

    /// Planning a step's decisions on several threads decides what one thread does.
    #[test]
    fn planner_threads_decide_what_one_thread_decides() {
        let mut cfg = Config::defaults();
        // A short horizon keeps the test quick; the decisions are the point.
        cfg.mpc.horizon_steps = 6;
        cfg.mpc.block_steps = 3;
        cfg.mpc.sweeps = 1;
        let library = crate::testing::embedded_library(&cfg);
        let envs: Vec<Env> = (0..3)
            .map(|i| {
                let mut e = Env::new(&cfg, library.clone()).expect("env");
                e.reset(library.train()[i], 7 + i as u64).expect("reset");
                e
            })
            .collect();
        let obs: Vec<ObsWindow> = envs.iter().map(|e| *e.obs()).collect();
        let masks = vec![Mask::FULL; 3];
        let wanted = [true, false, true];
        let decide = |threads: usize| {
            let mut spec = TeacherSpec::of(&cfg, &library)
                .expect("teacher")
                .expect("taught");
            spec.threads = threads;
            let mut t = WorkerTeacher::new(&cfg, &library, spec, 3);
            for i in 0..3 {
                t.start_episode(i, 11 + i as u64, 0);
            }
            let d = t
                .decide_all(&wanted, &envs, &obs, &masks)
                .expect("decisions");
            (d, t.stats.decisions, t.stats.acted)
        };
        let (one, n1, a1) = decide(1);
        let (two, n2, a2) = decide(2);
        assert_eq!(one, two);
        assert_eq!(one[1], None);
        assert!(one[0].is_some() && one[2].is_some());
        assert_eq!((n1, a1), (2, 2));
        assert_eq!((n2, a2), (2, 2));
    }

    /// What the student acts on is what it could know at decision time: on a held-out
    /// day, perturbing the day's true future beyond the forecast (occupancy, weather,
    /// irradiance, supply water from the forecast's longest lead past the decision's
    /// minute on) leaves every decision up to that minute unchanged.
    #[test]
    fn the_students_decisions_do_not_see_the_days_future() {
        use crate::agents::QPolicy;
        use crate::dqn::{Normalizer, QNetwork};
        use hvacrl_schema::Rng;
        let cfg = Config::defaults();
        let library = crate::testing::embedded_library(&cfg);
        let day = library.heldout()[0];
        let mut rng = Rng::seed_from_u64(5);
        let net = QNetwork::new(
            &[32, 32],
            crate::qhead::Head::Factored,
            Normalizer::identity(),
            &mut rng,
        );
        let mut student = QPolicy::new("student", Arc::new(net), false);
        // The student's decisions along the day, perturbed after step `cut`.
        let mut decisions = |cut: Option<u32>| -> Vec<u16> {
            let mut env = Env::new(&cfg, library.clone()).expect("env");
            env.reset(day, 3).expect("reset");
            student.reset(3);
            if let Some(cut) = cut {
                let mut snap = env.snapshot();
                let mut d = (**snap.day().expect("a day")).clone();
                let horizon = hvacrl_schema::layout::FORECAST_OUTDOOR_LEADS_MIN
                    .into_iter()
                    .chain(hvacrl_schema::layout::FORECAST_SUN_LEADS_MIN)
                    .max()
                    .unwrap_or(0) as usize;
                let from = cut as usize * env.control_step_min() + horizon + 1;
                for m in from..d.minutes() {
                    d.outdoor_c[m] += 6.0;
                    d.supply_water_c[m] += 3.0;
                    for z in 0..hvacrl_schema::N_ZONES {
                        d.occupancy[m][z] = 4.0 - d.occupancy[m][z].min(4.0);
                        d.wall_irradiance_w_m2[m][z] *= 2.0;
                    }
                }
                snap.set_day(Arc::new(d)).expect("same minutes");
                env.restore(&snap).expect("restore");
            }
            let mut out = Vec::new();
            while env.step_index() < env.steps_per_episode() {
                let obs = *env.obs();
                let a = student.act(&env, &obs, Mask::FULL);
                out.push(a.index());
                env.step(a).expect("step");
            }
            out
        };
        let truth = decisions(None);
        for cut in [10, 60, 100] {
            let perturbed = decisions(Some(cut));
            let k = cut as usize + 1;
            assert_eq!(
                truth[..k],
                perturbed[..k],
                "decisions up to step {cut} changed"
            );
            assert_ne!(
                truth, perturbed,
                "the perturbation must reach the later decisions"
            );
        }
    }
}
