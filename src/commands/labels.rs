//! `hvacrl labels build`: feasible-action labels (the record's kNN sets, or the
//! planner's) and the fine-tuning dataset.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;
use hvacrl_llm::export::{write_dataset, write_planner_dataset};
use hvacrl_mask::knn::{label_stats, KnnIndex, LabelStats};
use hvacrl_mask::planner_labels::{self, PlannerLabels};

use crate::args::LabelFrom;
use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum LabelsCmd {
    /// Label states with their feasible sets and write the fine-tuning dataset (Alpaca
    /// JSONL for LLaMA-Factory, with dataset_info.json, and labels.bin for hvacrl's own
    /// training). `--from knn`: the record's 5-minute states, each with its kNN sets.
    /// `--from planner`: the planner's episodes on the training days (`[planner_labels]`),
    /// each state with the levels within the margin of the plan, and planner-labels.jsonl
    /// (the regrets, read by the `planner` source through `[planner_labels] file`).
    Build {
        /// Output directory.
        #[arg(long, default_value = "runs/labels")]
        out: PathBuf,
        /// Where the sets come from.
        #[arg(long, value_enum, default_value_t = LabelFrom::Knn)]
        from: LabelFrom,
        /// Prompt template of the rows (default: `[llm] template`): `paper` for
        /// LLaMA-Factory (its `llama3` template), `compact` for the embedded model's prompt.
        #[arg(long, value_enum)]
        template: Option<crate::args::TemplateArg>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// The remaining-share statistics of the kNN masks for a grid of label rules (feature
    /// set × tau × k × stay-put) against the paper's 18.44 / 42.19 / 5.27 %: the training
    /// days' states labelled leave-one-out, and the held-out days' states against the
    /// training days (as the controllers are evaluated).
    Grid {
        /// Print the grid as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(serde::Serialize)]
struct GridRow {
    features: &'static str,
    tau: f64,
    k: u32,
    stay_put: bool,
    train: LabelStats,
    heldout: LabelStats,
}

pub fn run(ctx: &Context, cmd: LabelsCmd) -> Result<()> {
    match cmd {
        LabelsCmd::Grid { json } => grid(ctx, json)?,
        LabelsCmd::Build {
            out,
            from,
            template,
            json,
        } => {
            let mut cfg = ctx.config()?;
            if let Some(t) = template {
                cfg.llm.template = t.into();
            }
            let record = ctx.record(&cfg)?;
            if let LabelFrom::Planner = from {
                return build_planner(&cfg, &record, &out, json);
            }
            let r = write_dataset(&record, &cfg, &out)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
                return Ok(());
            }
            println!(
                "{} labelled states (k = {}, tau = {}): train {} ({} days), val {} ({}), test {} ({})",
                r.stats.samples,
                r.k,
                r.tau,
                r.train_samples,
                r.train_days.len(),
                r.val_samples,
                r.val_days.join(", "),
                r.test_samples,
                r.test_days.join(", ")
            );
            let sizes: Vec<String> = r
                .stats
                .mean_set_size
                .iter()
                .map(|s| format!("{s:.2}"))
                .collect();
            println!("mean set size per FCU: {}", sizes.join(" "));
            println!(
                "remaining joint-action share: mean {:.2} %, max {:.2} %, min {:.2} %  (paper: 18.44 / 42.19 / 5.27 %)",
                100.0 * r.stats.mean_remaining_share,
                100.0 * r.stats.max_remaining_share,
                100.0 * r.stats.min_remaining_share
            );
            println!(
                "logged action inside its own set: {:.1} % of steps",
                100.0 * r.stats.logged_action_in_set
            );
            println!(
                "dropped steps (no FCU action known): {} of {}",
                r.dataset.dropped_no_action, r.dataset.steps_considered
            );
            println!(
                "written to {} (template {}: see template.json)",
                out.display(),
                r.template
            );
        }
    }
    Ok(())
}

/// `labels build --from planner`.
fn build_planner(
    cfg: &hvacrl_config::Config,
    record: &hvacrl_sim::record::Record,
    out: &std::path::Path,
    json: bool,
) -> Result<()> {
    let library = std::sync::Arc::new(hvacrl_sim::episode::DayLibrary::build(record, cfg)?);
    let p = &cfg.planner_labels;
    let started = std::time::Instant::now();
    // Labelled now, or a label file re-exported (another margin, template) without
    // planning again: the bar counts the labelling episodes, if any.
    let episodes = if p.file.is_empty() {
        library.train().len() as u64 * u64::from(p.starts)
    } else {
        0
    };
    let bar = crate::display::bar(json || episodes == 0, episodes, "labelling episodes");
    let labels = hvacrl_mask::factory::planner_labels(cfg, &library, &|| bar.inc(1))?;
    bar.finish_and_clear();
    std::fs::create_dir_all(out)?;
    let file = out.join(planner_labels::FILE_NAME);
    labels.write(&file)?;
    let r = write_planner_dataset(&labels, cfg, out)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    print_planner_report(&labels, &r, started.elapsed().as_secs_f64());
    println!("written to {} and {}", file.display(), out.display());
    Ok(())
}

fn print_planner_report(
    labels: &PlannerLabels,
    r: &hvacrl_llm::export::PlannerLabelsReport,
    seconds: f64,
) {
    let explored = labels.states.iter().filter(|s| s.explored).count();
    println!(
        "{} states labelled by {} in {seconds:.0} s ({} days x {} starts, {} random steps): train {} ({} days), val {} ({})",
        labels.states.len(),
        r.planner,
        labels.header.days.len(),
        labels.header.starts,
        explored,
        r.train_samples,
        r.train_days.len(),
        r.val_samples,
        r.val_days.join(", ")
    );
    let sizes: Vec<String> = r.mean_set_size.iter().map(|s| format!("{s:.2}")).collect();
    println!(
        "at margin {}: mean set size per FCU {}; their own joint share mean {:.2} %, max {:.2} %, min {:.2} %",
        r.margin,
        sizes.join(" "),
        100.0 * r.mean_remaining_share,
        100.0 * r.max_remaining_share,
        100.0 * r.min_remaining_share
    );
}

fn grid(ctx: &Context, json: bool) -> Result<()> {
    let cfg = ctx.config()?;
    let record = ctx.record(&cfg)?;
    let (train, test) = hvacrl_mask::factory::split_dataset(&cfg, &record)?;
    let mut rows = Vec::new();
    // Which row is the configured rule (every `[labels]` key equal).
    let mut configured = Vec::new();
    // (name, previous levels weight, time weight)
    let feature_sets: [(&'static str, f64, f64); 2] = [
        ("15: outdoor + 7 temps + 7 occupancies", 0.0, 0.0),
        ("24: + previous levels + time", 1.0, 1.0),
    ];
    for (features, w_prev, w_time) in feature_sets {
        for tau in [0.0, 0.05] {
            for k in [50, 100] {
                for stay_put in [false, true] {
                    let mut l = cfg.labels.clone();
                    l.weight_prev_levels = w_prev;
                    l.weight_time = w_time;
                    l.tau = tau;
                    l.k = k;
                    l.stay_put = stay_put;
                    let index = KnnIndex::build(&train, &l);
                    let own = label_stats(&train, &index.label_all(&train));
                    let held: Vec<_> = test
                        .samples
                        .iter()
                        .map(|s| index.label(&s.step_features(), None))
                        .collect();
                    configured.push(l == cfg.labels);
                    rows.push(GridRow {
                        features,
                        tau,
                        k,
                        stay_put,
                        train: own,
                        heldout: label_stats(&test, &held),
                    });
                }
            }
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "remaining joint-action share, mean / max / min % (paper: 18.44 / 42.19 / 5.27), and the logged action inside its own mask; {} training states (leave-one-out), {} held-out states",
        train.samples.len(),
        test.samples.len()
    );
    println!(
        "{:<40} {:>10} {:>5} {:>9} {:>24} {:>8} {:>24} {:>8}",
        "features", "tau", "k", "stay-put", "train share %", "logged", "held-out share %", "logged"
    );
    let pct = |s: &LabelStats| {
        format!(
            "{:.2} / {:.2} / {:.2}",
            100.0 * s.mean_remaining_share,
            100.0 * s.max_remaining_share,
            100.0 * s.min_remaining_share
        )
    };
    for (r, &is_current) in rows.iter().zip(&configured) {
        println!(
            "{:<40} {:>10} {:>5} {:>9} {:>24} {:>7.1}% {:>24} {:>7.1}%{}",
            r.features,
            if r.tau == 0.0 {
                "seen once".to_string()
            } else {
                format!("{}", r.tau)
            },
            r.k,
            if r.stay_put { "yes" } else { "no" },
            pct(&r.train),
            100.0 * r.train.logged_action_in_set,
            pct(&r.heldout),
            100.0 * r.heldout.logged_action_in_set,
            if is_current { "  <- config" } else { "" }
        );
    }
    Ok(())
}
