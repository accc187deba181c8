//! `hvacrl tune-rule`: the tuned rule baseline and the energy-weight sweep.
//!
//! Searches the `[tuned_rule]` thermostat grid on the training days under the task's
//! reward, beside all-off, all-high, the recorded operators and the fixed rule on the same
//! starts; then, the reward being linear in λ, re-scores every policy at each λ of the
//! sweep without simulating again and says where neither all-off nor all-high is the best.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Result};
use clap::Args;
use hvacrl_config::EnergyTerm;
use hvacrl_learner::baselines::{search, sweep, SweepRow};
use hvacrl_report::figures::{rule_sweep, Drawn};
use hvacrl_sim::episode::DayLibrary;
use serde::Serialize;

use crate::context::Context;

#[derive(Args, Debug)]
pub struct TuneArgs {
    /// Energy weights to sweep, comma-separated (default: the configured λ times 0, 1/8,
    /// 1/4, 1/2, 1, 2, 4 and 8, and a finer grid between).
    #[arg(long, value_delimiter = ',')]
    lambdas: Vec<f64>,
    /// The sweep figure (default `<output_dir>/tune-rule-<preset>.png`).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Print the result as JSON.
    #[arg(long)]
    json: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Serialize)]
struct Out<'a> {
    preset: &'a str,
    energy: EnergyTerm,
    lambda_p: f64,
    days: Vec<String>,
    seeds: &'a [u64],
    best: &'a hvacrl_learner::baselines::Candidate,
    off: &'a hvacrl_learner::baselines::Totals,
    high: &'a hvacrl_learner::baselines::Totals,
    record: &'a hvacrl_learner::baselines::Totals,
    rule: &'a hvacrl_learner::baselines::Totals,
    sweep: &'a [SweepRow],
    admissible_lambdas: Vec<f64>,
    candidates: usize,
}

pub fn run(ctx: &Context, a: TuneArgs) -> Result<()> {
    let cfg = ctx.config()?;
    let record = ctx.record(&cfg)?;
    let library = Arc::new(DayLibrary::build(&record, &cfg)?);
    let days = library.train().to_vec();
    let n = hvacrl_learner::baselines::grid(&cfg).len();
    let bar = crate::display::bar(a.quiet || a.json, n as u64, "tuned rule");
    let s = search(&cfg, &library, &days, &|_, _| bar.inc(1))?;
    bar.finish_and_clear();
    let lambda = cfg.reward.lambda_p;
    let lambdas: Vec<f64> = if a.lambdas.is_empty() {
        let base = if lambda > 0.0 { lambda } else { 1.0 };
        [
            0.0, 0.125, 0.25, 0.375, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0,
        ]
        .iter()
        .map(|m| m * base)
        .collect()
    } else {
        if let Some(bad) = a.lambdas.iter().find(|l| !l.is_finite() || **l < 0.0) {
            bail!("--lambdas: {bad} is not a weight (expected finite values >= 0)");
        }
        a.lambdas.clone()
    };
    let rows = sweep(&s, &lambdas);
    let admissible: Vec<f64> = rows
        .iter()
        .filter(|r| r.admissible)
        .map(|r| r.lambda_p)
        .collect();
    let plot = a.plot.clone().unwrap_or_else(|| {
        PathBuf::from(&cfg.data.output_dir).join(format!("tune-rule-{}.png", cfg.task.preset))
    });
    if let Some(dir) = plot.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let title = format!(
        "Tuned-rule grid on the {} training days (task {}, energy {:?}); front: best per λ",
        days.len(),
        cfg.task.preset,
        cfg.reward.energy
    );
    let drawn = rule_sweep(&plot, &s, &rows, &title)?;
    if a.json {
        let out = Out {
            preset: &cfg.task.preset,
            energy: cfg.reward.energy,
            lambda_p: lambda,
            days: days
                .iter()
                .map(|&d| library.day(d).date.to_string())
                .collect(),
            seeds: &s.seeds,
            best: s.best(),
            off: &s.off,
            high: &s.high,
            record: &s.record,
            rule: &s.rule,
            sweep: &rows,
            admissible_lambdas: admissible,
            candidates: s.candidates.len(),
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "task {:?} (energy {:?}, lambda_p {lambda}): {} thermostats × {} training days × {} starts",
        cfg.task.preset,
        cfg.reward.energy,
        s.candidates.len(),
        days.len(),
        s.seeds.len()
    );
    println!(
        "{:<12} {:>10} {:>12} {:>10} {:>14}",
        "policy", "PPD %", "kWh/day", "fan kWh", "return/day"
    );
    let b = s.best();
    for (name, t) in [
        ("tuned-rule", &b.totals),
        ("off", &s.off),
        ("high", &s.high),
        ("record", &s.record),
        ("rule", &s.rule),
    ] {
        println!(
            "{:<12} {:>10.2} {:>12.2} {:>10.2} {:>14.1}",
            name, t.mean_ppd, t.energy_kwh, t.fan_kwh, t.reward
        );
    }
    println!("tuned rule: {}", b.params);
    println!();
    println!(
        "{:>8} {:>10} {:>10} {:>10} {:>10} {:>10}  {:<52} admissible",
        "lambda", "off", "high", "record", "rule", "tuned", "best thermostat"
    );
    for r in &rows {
        println!(
            "{:>8.3} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1}  {:<52} {}",
            r.lambda_p,
            r.off,
            r.high,
            r.record,
            r.rule,
            r.tuned_reward,
            r.tuned.params.to_string(),
            if r.admissible { "yes" } else { "no" }
        );
    }
    match (admissible.first(), admissible.last()) {
        (Some(lo), Some(hi)) => println!(
            "admissible (neither all-off nor all-high best; record and tuned rule above all-off): lambda in [{lo}, {hi}] of the sweep"
        ),
        _ => println!("no swept lambda is admissible"),
    }
    match drawn {
        Drawn::Written => println!("figure: {}", plot.display()),
        Drawn::Skipped(why) => println!("figure skipped: {why}"),
    }
    Ok(())
}
