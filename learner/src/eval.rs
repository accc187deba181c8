//! Evaluation: run controllers on days × seeds and collect the report's inputs.

use std::sync::Arc;

use hvacrl_config::Config;
use hvacrl_mask::source::MaskSource;
use hvacrl_sim::env::{Env, EpisodeSummary};
use hvacrl_sim::episode::DayLibrary;
use rayon::prelude::*;

use hvacrl_schema::Mask;

use crate::error::LearnError;
use crate::results::{EvalEpisode, StepTrace};
use hvacrl_sim::control::Controller;

/// Makes a fresh controller for each evaluated episode (controllers are stateful).
pub type ControllerFactory<'a> = dyn Fn() -> Box<dyn Controller> + Sync + 'a;

/// What one evaluation produced.
#[derive(Clone, Debug, Default)]
pub struct EvalOutput {
    pub episodes: Vec<EvalEpisode>,
    pub traces: Vec<StepTrace>,
}

/// Run one episode of `ctl` on library day `day` with `seed`; `gamma` discounts the
/// episode's return for the Q calibration. The source's mask is computed at every step
/// (for unmasked controllers too, for the share along their trajectories).
pub fn run_episode(
    env: &mut Env,
    source: &dyn MaskSource,
    ctl: &mut dyn Controller,
    day: usize,
    seed: u64,
    gamma: f64,
    want_trace: bool,
) -> Result<(EvalEpisode, Vec<StepTrace>), LearnError> {
    run_episode_on(env, source, ctl, (day, day), seed, gamma, want_trace)
}

/// [`run_episode`] on a synthetic day: `days.0`'s drivers with `days.1`'s occupancy
/// ([`Env::reset_mixed`]; the same day twice is the record's day).
pub fn run_episode_on(
    env: &mut Env,
    source: &dyn MaskSource,
    ctl: &mut dyn Controller,
    days: (usize, usize),
    seed: u64,
    gamma: f64,
    want_trace: bool,
) -> Result<(EvalEpisode, Vec<StepTrace>), LearnError> {
    let day = days.0;
    let mut obs = env.reset_mixed(days.0, days.1, seed)?;
    ctl.reset(seed);
    let date = env.library().day(day).date.to_string();
    let hours = env.step_hours();
    let mut summary = EpisodeSummary::default();
    let mut share_sum = 0.0;
    let mut traces = Vec::new();
    let masked = ctl.masked();
    let (mut source_share_sum, mut q0, mut discounted, mut discount) = (0.0, None, 0.0, 1.0);
    let mut decision_s = 0.0;
    let mut inside = 0usize;
    for k in 0..env.steps_per_episode() {
        let source_mask = source.mask(&obs)?;
        let mask = if masked { source_mask } else { Mask::FULL };
        let started = std::time::Instant::now();
        let action = ctl.act(env, &obs, mask);
        decision_s += started.elapsed().as_secs_f64();
        if let Some(e) = ctl.take_error() {
            return Err(e.into());
        }
        if k == 0 {
            q0 = ctl.q_value(&obs, action);
        }
        inside += usize::from(source_mask.contains(action));
        let out = env.step(action)?;
        summary.add(&out, hours);
        discounted += discount * out.reward;
        discount *= gamma;
        share_sum += mask.remaining_share();
        source_share_sum += source_mask.remaining_share();
        if want_trace {
            let i = &out.info;
            traces.push(StepTrace {
                algo: ctl.name().to_string(),
                seed,
                day: date.clone(),
                step: k,
                minute: i.minute,
                reward: out.reward,
                ppd: i.ppd_mean,
                total_kw: i.total_kw,
                mask_share: mask.remaining_share(),
                zone_temps_c: i.zone_temps_c,
                occupancy: i.occupancy,
                levels: i.levels,
            });
        }
        obs = out.obs;
        if out.done {
            break;
        }
    }
    let ep = EvalEpisode {
        algo: ctl.name().to_string(),
        seed,
        day: date,
        mean_ppd: summary.mean_ppd,
        mean_abs_pmv: summary.mean_abs_pmv,
        energy_kwh: summary.total_kwh,
        fan_kwh: summary.fan_kwh,
        pump_kwh: summary.pump_kwh,
        plant_kwh: summary.plant_kwh,
        reward: summary.total_reward,
        mean_mask_share: share_sum / summary.steps.max(1) as f64,
        fold: 0,
        eval_seed: seed,
        source_mask_share: source_share_sum / summary.steps.max(1) as f64,
        q0,
        discounted_return: discounted,
        decision_ms: Some(1000.0 * decision_s / summary.steps.max(1) as f64),
        in_source_mask: Some(inside as f64 / summary.steps.max(1) as f64),
    };
    Ok((ep, traces))
}

/// Evaluate the controllers that `make` builds on every (seed, day), in parallel over
/// episodes. Traces are kept for the first day only (the figures need one day).
pub fn evaluate(
    cfg: &Config,
    library: &Arc<DayLibrary>,
    source: &dyn MaskSource,
    make: &ControllerFactory<'_>,
    seeds: &[u64],
    days: &[usize],
    traces: bool,
) -> Result<EvalOutput, LearnError> {
    let jobs: Vec<(u64, usize)> = seeds
        .iter()
        .flat_map(|&s| days.iter().map(move |&d| (s, d)))
        .collect();
    let results: Vec<Result<(EvalEpisode, Vec<StepTrace>), LearnError>> = jobs
        .par_iter()
        .map(|&(seed, day)| {
            let mut env = Env::new(cfg, library.clone())?;
            let mut ctl = make();
            let want = traces && Some(&day) == days.first();
            run_episode(
                &mut env,
                source,
                ctl.as_mut(),
                day,
                seed,
                cfg.dqn.gamma,
                want,
            )
        })
        .collect();
    let mut out = EvalOutput::default();
    for r in results {
        let (ep, tr) = r?;
        out.episodes.push(ep);
        out.traces.extend(tr);
    }
    Ok(out)
}
