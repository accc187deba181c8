//! Evaluation of every controller on the held-out days: the learned policies beside the
//! tuned rule (searched on the training days), the model-predictive ceiling, the fixed and
//! random baselines, the recorded operators, the direct-LLM controller and the rule.

use anyhow::{bail, Result};
use hvacrl_learner::agents::{FullRandom, MaskedRandom, RecordPolicy, RuleController};
use hvacrl_learner::baselines::{FixedAction, Thermostat};
use hvacrl_learner::eval::evaluate;
use hvacrl_learner::results::{ReportInputs, ShareStats};
use hvacrl_llm::direct::LlmDirect;
use hvacrl_sim::control::Controller;

use crate::observe::Observer;

use super::{Algo, Learned, Setup};

/// Search the tuned rule on the training days (a progress bar over the grid).
pub(super) fn tune_rule(
    s: &Setup,
    obs: &dyn Observer,
) -> Result<hvacrl_learner::baselines::RuleSearch> {
    let n = hvacrl_learner::baselines::grid(&s.cfg).len();
    let bar = obs.progress("tuning the rule", n as u64);
    let out = hvacrl_learner::baselines::search(&s.cfg, &s.library, s.library.train(), &|_, _| {
        bar.inc(1)
    })?;
    bar.finish();
    Ok(out)
}

/// Evaluate learned networks and the baselines on the held-out days.
pub(super) fn evaluate_all(
    s: &Setup,
    nets: &[(Algo, u64, Learned)],
    eval_seeds: u32,
    tuned: Option<hvacrl_learner::baselines::RuleSearch>,
    obs: &dyn Observer,
) -> Result<ReportInputs> {
    let days = s.library.heldout().to_vec();
    if days.is_empty() {
        bail!("no held-out days to evaluate on ([episodes] heldout_days)");
    }
    let seeds: Vec<u64> = (0..eval_seeds as u64).collect();
    let mut inputs = ReportInputs::default();
    type Make = Box<dyn Fn() -> Box<dyn Controller> + Sync>;
    // (name, controller factory, training seed of a learned policy).
    let mut jobs: Vec<(String, Make, Option<u64>)> = Vec::new();
    let scale = s.cfg.dqn.reward_scale;
    for (algo, seed, net) in nets {
        let (net, masked, name) = (net.clone(), algo.masked(), algo.name());
        jobs.push((
            name.to_string(),
            Box::new(move || net.controller(name, masked, scale)),
            Some(*seed),
        ));
    }
    // The tuned rule: the thermostat grid searched on the training days, this task's reward.
    let tuned = match tuned {
        Some(t) => t,
        None => tune_rule(s, obs)?,
    };
    inputs.notes.push(format!(
        "tuned rule (thermostat grid searched on the {} training days x {} starts under this task's reward): {}; training-day return {:.1}/day vs off {:.1}, high {:.1}, record {:.1}",
        tuned.days.len(),
        tuned.seeds.len(),
        tuned.best().params,
        tuned.best().totals.reward,
        tuned.off.reward,
        tuned.high.reward,
        tuned.record.reward
    ));
    // The front over λ on the held-out days: the best thermostat at each weight.
    let mut swept: Vec<hvacrl_learner::baselines::ThermostatParams> = Vec::new();
    for factor in [0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 4.0] {
        let lambda = factor * s.cfg.reward.lambda_p;
        let p = tuned.best_at(lambda).params;
        if swept.contains(&p) {
            continue;
        }
        swept.push(p);
        let t = hvacrl_learner::baselines::totals(&s.cfg, &s.library, &days, &seeds, &|| {
            Box::new(Thermostat::new("front", p))
        })?;
        inputs.front.push(hvacrl_learner::results::FrontPoint {
            lambda_p: lambda,
            thermostat: p.to_string(),
            fold: 0,
            mean_ppd: t.mean_ppd,
            energy_kwh: t.energy_kwh,
        });
    }
    let params = tuned.best().params;
    jobs.push((
        "tuned-rule".into(),
        Box::new(move || Box::new(Thermostat::new("tuned-rule", params)) as Box<dyn Controller>),
        None,
    ));
    // The ceiling: model-predictive control on the simulator ([mpc] controllers).
    for &controller in &s.cfg.mpc.controllers {
        let spec = hvacrl_planner::MpcSpec::of(controller, &s.cfg, &s.library)?;
        let (cfg, library) = (s.cfg.clone(), s.library.clone());
        jobs.push((
            controller.name().to_string(),
            Box::new(move || {
                Box::new(hvacrl_planner::Mpc::new(&cfg, &library, spec.clone()))
                    as Box<dyn Controller>
            }),
            None,
        ));
    }
    // The baselines that need nothing fitted, each under its own name.
    let direct = s.llm_direct.clone();
    let baselines: [Make; 7] = [
        Box::new(|| Box::new(FixedAction::off())),
        Box::new(|| Box::new(FixedAction::high())),
        Box::new(|| Box::new(FullRandom::new())),
        Box::new(|| Box::new(MaskedRandom::new())),
        Box::new(|| Box::<RecordPolicy>::default()),
        Box::new(move || Box::new(LlmDirect::new(direct.clone()))),
        Box::new(|| Box::new(RuleController::default())),
    ];
    for make in baselines {
        jobs.push((make().name().to_string(), make, None));
    }
    let bar = obs.progress("evaluating", jobs.len() as u64);
    for (name, make, train_seed) in &jobs {
        bar.message(name.clone());
        let mut out = evaluate(
            &s.cfg,
            &s.library,
            s.masks.as_ref(),
            make.as_ref(),
            &seeds,
            &days,
            true,
        )?;
        if let Some(train_seed) = *train_seed {
            // A learned policy is reported under its training seed; its rows are the
            // held-out days × evaluation seeds (start-temperature noise), its traces
            // those of evaluation seed 0.
            out.traces.retain(|t| t.seed == 0);
            for e in &mut out.episodes {
                e.seed = train_seed;
            }
            for t in &mut out.traces {
                t.seed = train_seed;
            }
        }
        inputs.episodes.extend(out.episodes);
        inputs.traces.extend(out.traces);
        bar.inc(1);
    }
    bar.finish();
    // How much of the action space the kNN masks leave, over the held-out record states.
    let shares: Vec<f64> = s
        .heldout_windows
        .iter()
        .map(|w| s.masks.mask(w).map(|m| m.remaining_share()))
        .collect::<Result<_, _>>()?;
    if !shares.is_empty() {
        inputs.shares.push(ShareStats {
            source: format!("{} (held-out record states)", s.mask_name),
            states: shares.len() as u64,
            max: shares.iter().copied().fold(f64::MIN, f64::max),
            min: shares.iter().copied().fold(f64::MAX, f64::min),
            mean: shares.iter().sum::<f64>() / shares.len() as f64,
        });
    }
    Ok(inputs)
}
