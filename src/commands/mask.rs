//! `hvacrl mask parse`: check one model output against the strict schema.
//! `hvacrl mask warm-cache`: fill the mask cache offline from the record's states.
//! `hvacrl mask request`: ask a running mask service for the record's states' masks.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Read};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::Subcommand;
use hvacrl_llm::corpus::{simulated_states, Task};
use hvacrl_mask::cache::CachedSource;
use hvacrl_mask::client::{Fallback, MaskClient, MaskQuery};
use hvacrl_mask::parse::parse_mask_output_with;
use hvacrl_mask::service::ipc::IpcClient;
use hvacrl_mask::service::ServiceSettings;
use hvacrl_mask::source::MaskSource;
use hvacrl_schema::layout::ObsWindow;
use hvacrl_sim::episode::DayLibrary;

use crate::context::Context;
use hvacrl_llm::factory::configured_llm;
use hvacrl_mask::factory::{knn_over, open_cache, split_dataset};

#[derive(Subcommand, Debug)]
pub enum MaskCmd {
    /// Read one model output on stdin; print the mask and the sets, or the error (exit 1).
    Parse {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Fill the mask cache offline: run the embedded mask model over the record's states
    /// (and optionally simulated days) and save the cache for `[mask_service] cache_file`.
    WarmCache {
        /// Where to write the cache [default: <output_dir>/mask-cache.bin].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also run this many simulated training days (kNN-masked policy with exploration,
        /// as in pretraining) and cache their states.
        #[arg(long, default_value_t = 0)]
        sim_days: usize,
        /// Use only the first N states (tests).
        #[arg(long)]
        limit: Option<usize>,
    },
    /// The paper's cache table: one 120-step held-out episode driven by the embedded mask
    /// model, without and with the mask cache (pre-warmed from the record), timing every
    /// control step (mask + decision + simulation). Writes `results/cache.json` of the run,
    /// which `hvacrl report --run RUN` turns into the report's cache-efficiency table.
    CacheTable {
        /// Run id (its `<algo>-s0` checkpoint acts, if present).
        #[arg(long)]
        run: String,
        /// The controller: a trained algorithm of the run (masked-dqn), else masked-random.
        #[arg(long, default_value = "masked-dqn")]
        algo: String,
        /// The held-out day (YYYY-MM-DD) [default: the first held-out day].
        #[arg(long)]
        day: Option<String>,
        /// Also warm the cache with this many simulated days (see `warm-cache`).
        #[arg(long, default_value_t = 0)]
        sim_days: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The mask sources side by side on the held-out days: coverage of `mpc-oracle`'s
    /// actions, the mask's share, Masked-Random's lift over Full-Random, what the mask
    /// costs the planner, masks/s. Writes `<output_dir>/<run>/mask-sources.{json,md}`.
    Compare {
        /// Sources, comma-separated.
        #[arg(long, value_delimiter = ',', value_parser = crate::args::mask_source, default_value = "knn,planner")]
        sources: Vec<hvacrl_config::MaskSourceName>,
        /// Evaluation starts per held-out day.
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
        eval_seeds: u32,
        /// Run name (where the table is written).
        #[arg(long, default_value = "mask-sources")]
        run: String,
        /// Training runs whose masked learner's score fills the table's learner column,
        /// as SOURCE=RUN, comma-separated (e.g. `planner=f41`).
        #[arg(long, value_delimiter = ',')]
        learner_runs: Vec<String>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Ask a running mask service (`hvacrl mask-service --run RUN`) for the masks of the
    /// record's states and print what came back (answers, fallbacks, round trips).
    Request {
        /// Run id of the service.
        #[arg(long)]
        run: String,
        /// States to ask about.
        #[arg(long, default_value_t = 16)]
        count: usize,
        /// States per request round (one client, requests in flight at once).
        #[arg(long, default_value_t = 1)]
        batch: usize,
        /// Override `[mask_service] request_timeout_ms`.
        #[arg(long)]
        timeout_ms: Option<u64>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

fn compare(
    ctx: &Context,
    sources: &[hvacrl_config::MaskSourceName],
    eval_seeds: u32,
    run: &str,
    learner_runs: &[String],
    json: bool,
) -> Result<()> {
    use hvacrl_run::experiment::sources;
    let cfg = ctx.config()?;
    let record = ctx.record(&cfg)?;
    let dir = hvacrl_run::experiment::run_dir(&cfg, run)?;
    let mut learners = Vec::new();
    for spec in learner_runs {
        let Some((source, learner_run)) = spec.split_once('=') else {
            anyhow::bail!("--learner-runs {spec:?}: expected SOURCE=RUN, e.g. planner=f41");
        };
        let source = crate::args::mask_source(source)
            .map_err(|e| anyhow::anyhow!("--learner-runs {spec:?}: {e}"))?;
        let learner_dir = hvacrl_run::experiment::run_dir(&cfg, learner_run)?;
        learners.push((source, sources::learner_score(learner_run, &learner_dir)?));
    }
    let rows = sources::compare(
        &cfg,
        &record,
        sources,
        eval_seeds,
        &learners,
        &crate::display::Terminal { quiet: json },
    )?;
    std::fs::create_dir_all(&dir)?;
    std::fs::write(
        dir.join("mask-sources.json"),
        serde_json::to_string_pretty(&rows)?,
    )?;
    let md = sources::markdown(&rows);
    std::fs::write(dir.join("mask-sources.md"), &md)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        print!("{md}");
        println!("written to {}", dir.join("mask-sources.md").display());
    }
    Ok(())
}

fn warm_cache(
    ctx: &Context,
    out: Option<PathBuf>,
    sim_days: usize,
    limit: Option<usize>,
) -> Result<()> {
    let cfg = ctx.config()?;
    let record = ctx.record(&cfg)?;
    let t0 = Instant::now();
    // States only (no labels): every recorded state, the held-out days' too.
    let (mut states, n_record) = warm_states(&cfg, &record, sim_days)?;
    if let Some(n) = limit {
        states.truncate(n);
    }
    let out = out.unwrap_or_else(|| PathBuf::from(&cfg.data.output_dir).join("mask-cache.bin"));
    let model: Arc<dyn MaskSource> = Arc::new(configured_llm(&cfg, Task::Mask)?);
    let cache = open_cache(&cfg, None, model.model_version())?;
    let src = CachedSource::new(model, cache.clone());
    let batch = cfg.mask_service.max_batch.max(1) as usize;
    let t = Instant::now();
    let (unique, failed) = fill_distinct(&src, &states, batch, true);
    let model_s = t.elapsed().as_secs_f64();
    cache.save(&out)?;
    println!(
        "mask cache {}: {} entries from {} states ({} recorded, {} simulated; {} distinct keys), \
         {:.1} s of model time ({:.0} masks/s), {} failed, {:.1} s in all",
        out.display(),
        cache.len(),
        states.len(),
        n_record.min(states.len()),
        states.len().saturating_sub(n_record),
        unique,
        model_s,
        unique as f64 / model_s.max(1e-9),
        failed,
        t0.elapsed().as_secs_f64()
    );
    println!(
        "use it with [mask_service] source = \"cache+llm\" and cache_file = {:?}",
        out.display().to_string()
    );
    Ok(())
}

fn request(
    ctx: &Context,
    run: &str,
    count: usize,
    batch: usize,
    timeout_ms: Option<u64>,
    json: bool,
) -> Result<()> {
    if batch == 0 {
        bail!("--batch 0: expected at least 1");
    }
    let mut cfg = ctx.config()?;
    if let Some(t) = timeout_ms {
        cfg.mask_service.request_timeout_ms = t.max(1);
    }
    let settings = ServiceSettings::from_config(&cfg.mask_service);
    if batch > settings.max_requests_per_client {
        bail!(
            "--batch {batch}: at most [mask_service] max_requests_per_client = {} in flight",
            settings.max_requests_per_client
        );
    }
    let record = ctx.record(&cfg)?;
    let (train, _) = split_dataset(&cfg, &record)?;
    let knn: Option<Arc<dyn MaskSource>> = match cfg.mask_service.fallback {
        hvacrl_config::FallbackPolicy::Knn => Some(Arc::new(knn_over(&cfg, &train))),
        _ => None,
    };
    let fallback = Fallback::from_policy(cfg.mask_service.fallback, knn)?;
    let transport = IpcClient::connect(run, &settings)?;
    let mut client = MaskClient::new(Box::new(transport), &settings, fallback);
    let windows: Vec<ObsWindow> = (0..count.min(train.samples.len()))
        .map(|i| train.window(i))
        .collect();
    let mut sources: BTreeMap<&'static str, u64> = BTreeMap::new();
    eprintln!("asking {run}/mask about {} states", windows.len());
    let t = Instant::now();
    for (c, chunk) in windows.chunks(batch).enumerate() {
        let queries: Vec<MaskQuery<'_>> = chunk
            .iter()
            .enumerate()
            .map(|(k, obs)| MaskQuery {
                env_id: (c * batch + k) as u32,
                day_of_year: 0,
                minute_of_day: 0,
                obs,
            })
            .collect();
        for a in client.request_many(&queries)? {
            *sources.entry(a.source.name()).or_default() += 1;
        }
    }
    let elapsed = t.elapsed();
    let rep = client.stats().report();
    if json {
        println!(
            "{}",
            serde_json::json!({
                "run": run,
                "states": windows.len(),
                "seconds": elapsed.as_secs_f64(),
                "sources": sources,
                "client": rep,
            })
        );
    } else {
        println!(
            "{} states from {run}/mask in {:.3} s: answered {}, timeouts {}, no service {}, failed {}; sources {:?}; round trip p50 {:.0} µs, p99 {:.0} µs",
            windows.len(),
            elapsed.as_secs_f64(),
            rep.answered,
            rep.timeouts,
            rep.no_service,
            rep.source_failed + rep.send_failed,
            sources,
            rep.round_trip.p50_us,
            rep.round_trip.p99_us
        );
    }
    Ok(())
}

pub fn run(ctx: &Context, cmd: MaskCmd) -> Result<()> {
    match cmd {
        MaskCmd::WarmCache {
            out,
            sim_days,
            limit,
        } => warm_cache(ctx, out, sim_days, limit)?,
        MaskCmd::CacheTable {
            run,
            algo,
            day,
            sim_days,
            json,
        } => cache_table(ctx, &run, &algo, day.as_deref(), sim_days, json)?,
        MaskCmd::Request {
            run,
            count,
            batch,
            timeout_ms,
            json,
        } => request(ctx, &run, count, batch, timeout_ms, json)?,
        MaskCmd::Compare {
            sources,
            eval_seeds,
            run,
            learner_runs,
            json,
        } => compare(ctx, &sources, eval_seeds, &run, &learner_runs, json)?,
        MaskCmd::Parse { json } => {
            let mut input = Vec::new();
            std::io::stdin()
                .read_to_end(&mut input)
                .context("reading stdin")?;
            let parsed = parse_mask_output_with(&input, &Default::default())?;
            let mask = parsed.mask;
            if json {
                let sets: Vec<Vec<u8>> = (0..7).map(|z| mask.zone_levels(z).collect()).collect();
                println!(
                    "{}",
                    serde_json::json!({
                        "mask": mask.bits(),
                        "mask_hex": format!("{:#09x}", mask.bits()),
                        "sets": sets,
                        "remaining_share": mask.remaining_share(),
                        "analysis": parsed.analysis,
                    })
                );
            } else {
                println!("mask {:#09x}: {mask}", mask.bits());
                println!(
                    "remaining share {:.2} % ({} of 16384 joint actions)",
                    100.0 * mask.remaining_share(),
                    mask.product_size()
                );
            }
        }
    }
    Ok(())
}

/// The states to warm a cache with: the record's (training and held-out days; states only,
/// no labels), then `sim_days` simulated training days. Returns them and how many are
/// recorded.
fn warm_states(
    cfg: &hvacrl_config::Config,
    record: &hvacrl_sim::record::Record,
    sim_days: usize,
) -> Result<(Vec<ObsWindow>, usize)> {
    let (train, test) = split_dataset(cfg, record)?;
    let mut states: Vec<ObsWindow> = (0..train.samples.len())
        .map(|i| train.window(i))
        .chain((0..test.samples.len()).map(|i| test.window(i)))
        .collect();
    let n_record = states.len();
    if sim_days > 0 {
        let library = Arc::new(DayLibrary::build(record, cfg)?);
        let knn = knn_over(cfg, &train);
        let sim = simulated_states(
            cfg,
            library,
            knn.index(),
            sim_days,
            cfg.llm.sim_explore,
            cfg.llm.seed,
        )?;
        states.extend(sim.into_iter().map(|l| l.obs));
    }
    Ok((states, n_record))
}

/// Fill `src`'s cache with the masks of `states`' distinct keys (a bar when `progress` and
/// stderr is a terminal); (distinct states, failed ones).
fn fill_distinct(
    src: &CachedSource,
    states: &[ObsWindow],
    batch: usize,
    progress: bool,
) -> (usize, usize) {
    let quiet = !progress || !std::io::stderr().is_terminal();
    let mut pb = None;
    let out = hvacrl_mask::factory::fill_distinct(src, states, batch, &mut |done, of| {
        pb.get_or_insert_with(|| crate::display::bar(quiet, of as u64, "warming"))
            .set_position(done as u64);
    });
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    out
}

fn cache_table(
    ctx: &Context,
    run: &str,
    algo: &str,
    day: Option<&str>,
    sim_days: usize,
    json: bool,
) -> Result<()> {
    use hvacrl_learner::agents::{MaskedRandom, QPolicy};
    use hvacrl_learner::results::{CacheRow, ReportInputs};
    use hvacrl_learner::session::{checkpoint_path, load_qnetwork};
    use hvacrl_sim::control::Controller;
    use hvacrl_sim::env::Env;

    let cfg = ctx.config()?;
    let record = ctx.record(&cfg)?;
    let library = Arc::new(DayLibrary::build(&record, &cfg)?);
    let day_index = library.named_or_first_heldout("--day", day)?;
    let dir = hvacrl_run::experiment::run_dir(&cfg, run)?;
    let ckpt = checkpoint_path(&dir.join(format!("{algo}-s0")));
    let (controller_name, net) = if ckpt.exists() {
        let (net, _) = load_qnetwork(&ckpt)?;
        (algo.to_string(), Some(Arc::new(net)))
    } else {
        eprintln!(
            "note: no {} (train one with `hvacrl train --run {run}`); the table uses masked-random",
            ckpt.display()
        );
        ("masked-random".to_string(), None)
    };
    let make_controller = || -> Box<dyn Controller> {
        match &net {
            Some(n) => Box::new(QPolicy::new(controller_name.clone(), n.clone(), true)),
            None => Box::new(MaskedRandom::new()),
        }
    };
    let llm: Arc<dyn MaskSource> = Arc::new(configured_llm(&cfg, Task::Mask)?);

    // The cache, pre-warmed offline from the record's states (as `hvacrl mask warm-cache`).
    let t = Instant::now();
    let cache = open_cache(&cfg, None, llm.model_version())?;
    let cached = CachedSource::new(llm.clone(), cache.clone());
    let (states, _) = warm_states(&cfg, &record, sim_days)?;
    fill_distinct(&cached, &states, cfg.mask_service.max_batch as usize, false);
    let warm_s = t.elapsed().as_secs_f64();
    let warm_entries = cache.len();
    let (hits0, misses0) = (cache.stats.hits.get(), cache.stats.misses.get());

    let episode = |source: &dyn MaskSource| -> Result<(Vec<f64>, f64)> {
        let mut env = Env::new(&cfg, library.clone())?;
        let mut ctrl = make_controller();
        ctrl.reset(cfg.llm.seed);
        let mut obs = env.reset(day_index, cfg.llm.seed)?;
        let mut times = Vec::with_capacity(120);
        let mut reward = 0.0;
        for _ in 0..env.steps_per_episode() {
            let t = Instant::now();
            let mask = source.mask(&obs).unwrap_or(hvacrl_schema::Mask::FULL);
            let action = ctrl.act(&env, &obs, mask);
            let out = env.step(action)?;
            times.push(t.elapsed().as_secs_f64());
            reward += out.reward;
            obs = out.obs;
            if out.done {
                break;
            }
        }
        Ok((times, reward))
    };
    let row = |mode: &str, (times, reward): (Vec<f64>, f64)| CacheRow {
        mode: mode.to_string(),
        steps: times.len() as u32,
        total_s: times.iter().sum(),
        mean_step_s: times.iter().sum::<f64>() / times.len().max(1) as f64,
        max_step_s: times.iter().copied().fold(0.0, f64::max),
        min_step_s: times.iter().copied().fold(f64::INFINITY, f64::min),
        episode_reward: reward,
    };
    let no_cache = row("no cache", episode(llm.as_ref())?);
    let with_cache = row("cache", episode(&cached)?);
    let hits = cache.stats.hits.get() - hits0;
    let misses = cache.stats.misses.get() - misses0;
    let rows = vec![no_cache, with_cache];

    let results = dir.join("results");
    let mut inputs = ReportInputs::load(&results).unwrap_or_default();
    inputs.cache = rows.clone();
    inputs.save(&results)?;
    let date = library.day(day_index).date.to_string();
    if json {
        println!(
            "{}",
            serde_json::json!({
                "run": run,
                "controller": controller_name,
                "day": date,
                "rows": rows,
                "warm": {"states": states.len(), "entries": warm_entries, "seconds": warm_s, "sim_days": sim_days},
                "episode_cache": {"hits": hits, "misses": misses,
                    "hit_rate": hits as f64 / (hits + misses).max(1) as f64},
            })
        );
    } else {
        println!(
            "cache efficiency, one {}-step episode on {date} ({controller_name}; cache warmed from {} states into {} entries in {:.1} s):",
            rows[0].steps,
            states.len(),
            warm_entries,
            warm_s
        );
        print!("{}", hvacrl_report::tables::cache_md(&rows));
        println!(
            "cache during the episode: {hits} hits, {misses} misses ({:.1} % hits); written to {}",
            100.0 * hits as f64 / (hits + misses).max(1) as f64,
            results.join("cache.json").display()
        );
    }
    Ok(())
}
