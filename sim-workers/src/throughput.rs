//! Simulator throughput: control steps per second for one environment, and where the time
//! goes (hydraulics, comfort, zones and water loop). `hvacrl bench sim` prints it, and the
//! Python package's benchmark measures it in its own process as the Rust reference.

use std::sync::Arc;
use std::time::Instant;

use crate::building::Building;
use crate::comfort::ComfortModel;
use crate::env::Env;
use crate::episode::DayLibrary;
use crate::policy::record_action;
use crate::{SimError, N_ZONES};
use hvacrl_config::Config;
use hvacrl_schema::{JointAction, Mask, Rng};
use serde::Serialize;

/// Which actions drive the benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Workload {
    /// A uniformly random joint action every step (the worst case for hydraulics: the
    /// valve pattern changes almost every step).
    Random,
    /// The recorded operators' levels.
    Record,
}

/// Result for one workload.
#[derive(Clone, Debug, Serialize)]
pub struct SimBench {
    pub workload: Workload,
    pub episodes: u32,
    pub control_steps: u64,
    /// Control steps per second on one core, hydraulics and comfort included.
    pub control_steps_per_s: f64,
    /// Mean time of one control step, µs.
    pub step_us: f64,
    /// Shares of the step time.
    pub share_hydraulics: f64,
    pub share_comfort: f64,
    pub share_zones_and_water: f64,
    /// Newton solves of the pipe network during the timed run (cache misses).
    pub newton_solves: u64,
}

/// Run `episodes` episodes of `workload` on the training days and time them.
pub fn sim_throughput(
    cfg: &Config,
    library: Arc<DayLibrary>,
    workload: Workload,
    episodes: u32,
    seed: u64,
) -> Result<SimBench, SimError> {
    let mut env = Env::new(cfg, library.clone())?;
    let train = library.train().to_vec();
    let mut rng = Rng::seed_from_u64(seed);
    // Pre-draw the action sequences so the timed loop only steps.
    let mut plan: Vec<(usize, Vec<JointAction>)> = Vec::new();
    for e in 0..episodes {
        let day = train[e as usize % train.len()];
        env.reset(day, seed)?;
        let mut last = [0u8; N_ZONES];
        let actions = (0..env.steps_per_episode())
            .map(|k| match workload {
                Workload::Random => Mask::FULL.sample(&mut rng),
                Workload::Record => record_action(&env, k, &mut last),
            })
            .collect();
        plan.push((day, actions));
    }
    // Warm-up episode (fills the hydraulic cache the way a long run does).
    let mut env = Env::new(cfg, library.clone())?;
    if let Some((day, actions)) = plan.first() {
        env.reset(*day, seed)?;
        for a in actions {
            env.step(*a)?;
        }
    }
    let solves_before = env.building().network().solves();
    let mut temps_seen = Vec::new();
    let t0 = Instant::now();
    let mut steps = 0u64;
    for (day, actions) in &plan {
        env.reset(*day, seed)?;
        for a in actions {
            let out = env.step(*a)?;
            steps += 1;
            if temps_seen.len() < 100_000 {
                temps_seen.push(out.info.zone_temps_c);
            }
        }
    }
    let total = t0.elapsed().as_secs_f64();
    let newton_solves = env.building().network().solves() - solves_before;

    // Hydraulics alone: the same level sequence on a building whose cache was warmed the same way.
    let mut b = Building::new(cfg)?;
    if let Some((_, actions)) = plan.first() {
        for a in actions {
            b.set_levels(a.levels())?;
        }
    }
    let t1 = Instant::now();
    for (_, actions) in &plan {
        b.set_levels([0; N_ZONES])?;
        for a in actions {
            b.set_levels(a.levels())?;
        }
    }
    let hyd = t1.elapsed().as_secs_f64();

    // Comfort alone: seven PMV evaluations per step at the temperatures the run produced.
    let comfort = ComfortModel::new(&cfg.comfort);
    let t2 = Instant::now();
    let mut sink = 0.0;
    for t in &temps_seen {
        for &tz in t {
            sink += comfort.at(tz).ppd;
        }
    }
    let comfort_s = t2.elapsed().as_secs_f64() * steps as f64 / temps_seen.len().max(1) as f64;
    std::hint::black_box(sink);

    let share_h = (hyd / total).min(1.0);
    let share_c = (comfort_s / total).min(1.0 - share_h);
    Ok(SimBench {
        workload,
        episodes,
        control_steps: steps,
        control_steps_per_s: steps as f64 / total,
        step_us: total / steps as f64 * 1e6,
        share_hydraulics: share_h,
        share_comfort: share_c,
        share_zones_and_water: 1.0 - share_h - share_c,
        newton_solves,
    })
}

/// Control steps per second of `envs` environments stepped in turn on the calling thread:
/// what one thread of a vector environment does, with nothing of the vector environment
/// (no synchronisation, no results written anywhere). `episodes` episodes' worth of
/// uniformly random joint actions in all, drawn beforehand, on the training days; each
/// environment starts its next day when its episode ends, and they share their solved
/// hydraulic states, as a vector environment's do. Each environment runs one episode
/// first, untimed.
pub fn round_robin(
    cfg: &Config,
    library: Arc<DayLibrary>,
    episodes: u32,
    envs: usize,
    seed: u64,
) -> Result<f64, SimError> {
    if envs == 0 || episodes == 0 {
        return Err(SimError::InvalidInput(format!(
            "{envs} environments, {episodes} episodes: expected at least one of each"
        )));
    }
    let train = library.train().to_vec();
    if train.is_empty() {
        return Err(SimError::InvalidInput(
            "the library has no training days".into(),
        ));
    }
    let solved = Env::solved_states_for(cfg);
    let mut rng = Rng::seed_from_u64(seed);
    let mut pool = Vec::with_capacity(envs);
    let mut next_day = 0usize;
    for _ in 0..envs {
        let mut env = Env::new(cfg, library.clone())?;
        env.share_solved_states(&solved)?;
        env.reset(train[next_day % train.len()], seed)?;
        for _ in 0..env.steps_per_episode() {
            env.step(Mask::FULL.sample(&mut rng))?;
        }
        next_day += 1;
        env.reset(train[next_day % train.len()], seed)?;
        next_day += 1;
        pool.push(env);
    }
    let steps = episodes as usize * pool[0].steps_per_episode() as usize;
    let actions: Vec<JointAction> = (0..steps).map(|_| Mask::FULL.sample(&mut rng)).collect();
    let t0 = Instant::now();
    for (k, a) in actions.iter().enumerate() {
        let env = &mut pool[k % envs];
        if env.step_index() >= env.steps_per_episode() {
            env.reset(train[next_day % train.len()], seed)?;
            next_day += 1;
        }
        std::hint::black_box(env.step(*a)?);
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_robin_steps_every_environment_and_refuses_none() {
        let cfg = Config::defaults();
        let library = Arc::new(DayLibrary::embedded(&cfg));
        let rate = round_robin(&cfg, library.clone(), 2, 3, 7).unwrap();
        assert!(rate.is_finite() && rate > 0.0, "{rate}");
        for (episodes, envs) in [(0, 3), (2, 0)] {
            let err = round_robin(&cfg, library.clone(), episodes, envs, 7).unwrap_err();
            assert!(err.to_string().contains("expected at least one"), "{err}");
        }
    }
}
