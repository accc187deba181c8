//! `hvacrl train`, `hvacrl eval`, `hvacrl report`: the main job.
//!
//! `hvacrl train` with no arguments trains masked DQN (kNN masks) and plain DQN in one
//! process on the shipped record, evaluates them beside the cold-start baselines
//! (Full-Random, Masked-Random), the recorded operators and a rule-based controller on the
//! held-out days, prints the comparison, and writes the report under `runs/<run>/`. The
//! experiment is [`hvacrl_run::experiment`]; this module is its flags and its tables.

use anyhow::Result;
use clap::Args;
use hvacrl_learner::results::{EvalEpisode, ReportInputs};
use hvacrl_report::ReportSummary;
use hvacrl_run::experiment::{self, Algo, Finished, Preset, TrainPlan};

use crate::args::PipelineArgs;
use crate::context::Context;
use crate::display::Terminal;

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Schedule.
    #[arg(long, value_enum, default_value_t = Preset::Quick)]
    preset: Preset,
    /// Environment steps per algorithm and seed (overrides the preset).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    steps: Option<u64>,
    /// Algorithms to train, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Algo::MaskedDqn, Algo::Dqn])]
    algos: Vec<Algo>,
    /// Training seeds: one number or a range `A..B` (end exclusive).
    #[arg(long, default_value = "0")]
    seeds: String,
    /// Evaluation seeds per held-out day (initial-temperature noise).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    eval_seeds: u32,
    /// Run name: files go to `<output_dir>/<run>/`.
    #[arg(long, default_value = "main")]
    run: String,
    /// Continue each algorithm from its checkpoint and replay file in the run directory.
    #[arg(long)]
    resume: bool,
    /// Checkpoint every this many environment steps.
    #[arg(long, default_value_t = 10_000)]
    checkpoint_every: u64,
    /// Leave-days-out cross-validation: split the record's days (date order, every K-th day
    /// into one fold) into K folds and train, tune and evaluate once per fold with that
    /// fold held out (kNN index, normaliser and tuned rule fitted on the other days only).
    /// 1: the configured split (`[episodes] heldout_days`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=15))]
    folds: u32,
    /// No progress bars.
    #[arg(long)]
    quiet: bool,
    /// Train only: no evaluation, no report (the checkpoints and training curves are
    /// written; `hvacrl eval --run RUN` evaluates them later).
    #[arg(long)]
    no_eval: bool,
    #[command(flatten)]
    pipeline: PipelineArgs,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Run name (its checkpoints are evaluated).
    #[arg(long, default_value = "main")]
    run: String,
    /// Evaluation seeds per held-out day.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    seeds: u32,
}

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Run name.
    #[arg(long, default_value = "main")]
    run: String,
    /// Combine the results of these runs (comma-separated) into `--run`'s results first;
    /// an algorithm present in several runs is taken from the first run that has it. The
    /// combination replaces `--run`'s results: name `--run` among them to keep its own (a
    /// run with results that `--from` does not name is refused).
    #[arg(long, value_delimiter = ',')]
    from: Vec<String>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub fn train(ctx: &Context, a: TrainArgs) -> Result<()> {
    let plan = TrainPlan {
        preset: a.preset,
        steps: a.steps,
        algos: a.algos,
        seeds: a.seeds,
        eval_seeds: a.eval_seeds,
        run: a.run,
        resume: a.resume,
        checkpoint_every: a.checkpoint_every,
        folds: a.folds,
        quiet: a.quiet,
        no_eval: a.no_eval,
        pipeline: a.pipeline.request(),
        tunnel: a.pipeline.tunnel.request(),
    };
    if let Some(f) = experiment::train(ctx, &plan, &Terminal { quiet: a.quiet })? {
        print_finished(&f);
    }
    Ok(())
}

/// `hvacrl eval`: re-evaluate a run's checkpoints and the baselines.
pub fn eval(ctx: &Context, a: EvalArgs) -> Result<()> {
    let f = experiment::eval(ctx, &a.run, a.seeds, &Terminal { quiet: false })?;
    print_finished(&f);
    Ok(())
}

/// `hvacrl report`: rebuild the tables and figures from a run's saved results.
pub fn report(ctx: &Context, a: ReportArgs) -> Result<()> {
    let (dir, inputs, summary) = experiment::report(ctx, &a.run, &a.from)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_table(&inputs);
        println!("report written to {}", dir.join("report").display());
    }
    Ok(())
}

/// The comparison, the paper's claims re-measured, and where the report is.
fn print_finished(f: &Finished) {
    print_table(&f.inputs);
    println!();
    print_claims(&f.summary);
    println!();
    println!(
        "report: {} (tables, CSV, figures); results: {}; {:.0} s in all",
        f.dir.join("report").join("report.md").display(),
        f.dir.join("results").display(),
        f.elapsed.as_secs_f64()
    );
}

fn print_claims(summary: &ReportSummary) {
    for c in &summary.claims {
        let measured = c
            .measured
            .map(|v| {
                if c.id.starts_with('d') {
                    format!("{v:.2} {}", c.unit)
                } else {
                    format!("{v:+.1} {}", c.unit)
                }
            })
            .unwrap_or_else(|| "not measured".into());
        println!(
            "{:<58} paper {:<10} measured {measured}  {}",
            c.claim, c.paper, c.detail
        );
    }
}

fn print_table(inputs: &ReportInputs) {
    use std::collections::BTreeMap;
    // algo → (fold, seed) → episodes
    type Units<'a> = BTreeMap<(u32, u64), Vec<&'a EvalEpisode>>;
    let mut by: BTreeMap<String, Units<'_>> = BTreeMap::new();
    for e in &inputs.episodes {
        by.entry(e.algo.clone())
            .or_default()
            .entry((e.fold, e.seed))
            .or_default()
            .push(e);
    }
    let scores = hvacrl_report::stats::normalised_scores(&inputs.episodes);
    println!(
        "{:<19} {:>5} {:>7} {:>6} {:>10} {:>9} {:>7} {:>9} {:>9} {:>7} {:>8}",
        "algorithm",
        "seeds",
        "PPD %",
        "|PMV|",
        "energy kWh",
        "reward",
        "share %",
        "mask % on",
        "in mask %",
        "score",
        "ms/dec"
    );
    for name in hvacrl_report::stats::algo_order(by.keys().map(String::as_str)) {
        let name = &name;
        let seeds = &by[name];
        let m = |f: &dyn Fn(&EvalEpisode) -> f64| {
            let per: Vec<f64> = seeds
                .values()
                .map(|v| v.iter().map(|e| f(e)).sum::<f64>() / v.len() as f64)
                .collect();
            per.iter().sum::<f64>() / per.len() as f64
        };
        let score = scores
            .get(name.as_str())
            .map_or("–".to_string(), |s| format!("{:.2}", s.mean));
        println!(
            "{:<19} {:>5} {:>7.2} {:>6.3} {:>10.2} {:>9.1} {:>7.2} {:>9.2} {:>9.1} {:>7} {:>8.3}",
            name,
            seeds.len(),
            m(&|e| e.mean_ppd),
            m(&|e| e.mean_abs_pmv),
            m(&|e| e.energy_kwh),
            m(&|e| e.reward),
            100.0 * m(&|e| e.mean_mask_share),
            100.0 * m(&|e| e.source_mask_share),
            100.0 * m(&|e| e.in_source_mask.unwrap_or(f64::NAN)),
            score,
            m(&|e| e.decision_ms.unwrap_or(f64::NAN))
        );
    }
}
