//! `hvacrl bench sim`: simulator throughput on one core.

use std::sync::Arc;

use anyhow::Result;
use clap::Subcommand;
use hvacrl_bench::sim::{sim_throughput, Workload};
use hvacrl_sim::episode::DayLibrary;

use crate::context::Context;

#[derive(Subcommand, Debug)]
pub enum BenchCmd {
    /// Control steps per second for one environment (hydraulics and comfort included),
    /// and the share of time in hydraulics, comfort and zones.
    Sim {
        /// Episodes per workload (120 control steps each).
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..))]
        episodes: u32,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// DQN gradient updates per second over the 16,384-way head at batch 64 and 256, with
    /// full masks (plain DQN) and narrow masks (masked DQN).
    Learner {
        /// Updates timed per configuration.
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..))]
        updates: u32,
        /// Untimed updates first (1,000 reaches a training run's steady state).
        #[arg(long, default_value_t = 1000)]
        warmup: u32,
        /// Print JSON (`batch_64.updates_per_s` is the plain-DQN figure).
        #[arg(long)]
        json: bool,
    },
    /// The mask service end to end over iceoryx2: requests/s and round-trip p50/p99 against
    /// concurrent clients and the batch limit, for the language model, the cache (all hits)
    /// and the kNN source, beside the same sources called in-process.
    MaskService {
        /// Timed seconds per point.
        #[arg(long, default_value_t = 1.5)]
        seconds: f64,
        /// Concurrent clients (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "1,4,16,64")]
        clients: Vec<usize>,
        /// Batch limits for the language model (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "1,32")]
        batches: Vec<u32>,
        /// Print JSON (`points[]`, `in_process[]`, `ipc_overhead`, `cache`).
        #[arg(long)]
        json: bool,
    },
    /// The mask language model: latency of one uncached mask at batch 1 (p50, p99) and
    /// masks/s at batch 8, 32 and 128, on the held-out days' states, beside the kNN source.
    Mask {
        /// Multiplies the timed queries (100) and batches.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        scale: u32,
        /// Base model directory (default: the embedded model).
        #[arg(long)]
        base: Option<std::path::PathBuf>,
        /// LoRA adapter directory.
        #[arg(long)]
        adapter: Option<std::path::PathBuf>,
        /// Print JSON (`batch_1.p50_ms`, `batch_32.masks_per_s`, ...).
        #[arg(long)]
        json: bool,
    },
}

pub fn run(ctx: &Context, cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::MaskService {
            seconds,
            clients,
            batches,
            json,
        } => bench_mask_service(ctx, seconds, &clients, &batches, json)?,
        BenchCmd::Mask {
            scale,
            base,
            adapter,
            json,
        } => {
            use crate::commands::llm::{decode_options, load_model, LlmData};
            use hvacrl_mask::llm::corpus::Task;
            let data = LlmData::load(ctx)?;
            let model = load_model(base.as_deref(), adapter.as_deref(), Task::Mask)?;
            let lm = hvacrl_mask::llm::decode::LlmModel::new(
                &model,
                Task::Mask,
                decode_options(&data.cfg),
            )?;
            let knn = hvacrl_mask::source::KnnSource::new(data.index.clone());
            let windows: Vec<_> = data.test.iter().map(|l| l.obs).collect();
            if windows.is_empty() {
                anyhow::bail!("no held-out states to benchmark on");
            }
            let r = hvacrl_bench::mask::bench_mask(&lm, &knn, &windows, scale as usize);
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "mask model ({} parameters, {} threads, {}-token cached prefix, prompt of {} window step(s)):",
                    model.cfg.parameters(),
                    r.threads,
                    r.prefix_tokens,
                    data.cfg.llm.prompt_steps
                );
                println!(
                    "  batch 1: p50 {:.2} ms, p99 {:.2} ms, {:.0} masks/s ({} queries)",
                    r.batch_1.p50_ms, r.batch_1.p99_ms, r.batch_1.masks_per_s, r.batch_1.queries
                );
                for b in [&r.batch_8, &r.batch_32, &r.batch_128] {
                    println!(
                        "  batch {:3}: {:.0} masks/s ({:.1} ms per batch)",
                        b.batch, b.masks_per_s, b.ms_per_batch
                    );
                }
                println!("  kNN source: {:.1} µs per mask", r.knn_us_per_mask);
            }
        }
        BenchCmd::Sim { episodes, json } => {
            let cfg = ctx.config()?;
            let record = ctx.record(&cfg)?;
            let lib = Arc::new(DayLibrary::build(&record, &cfg)?);
            let results = [Workload::Record, Workload::Random]
                .into_iter()
                .map(|w| sim_throughput(&cfg, lib.clone(), w, episodes, 0))
                .collect::<Result<Vec<_>, _>>()?;
            if json {
                println!("{}", serde_json::to_string_pretty(&results)?);
            } else {
                println!("workload  control steps/s  µs/step  hydraulics  comfort  zones+water  Newton solves");
                for r in &results {
                    println!(
                        "{:8}  {:15.0}  {:7.2}  {:9.1}%  {:6.1}%  {:10.1}%  {}",
                        format!("{:?}", r.workload).to_lowercase(),
                        r.control_steps_per_s,
                        r.step_us,
                        100.0 * r.share_hydraulics,
                        100.0 * r.share_comfort,
                        100.0 * r.share_zones_and_water,
                        r.newton_solves
                    );
                }
            }
        }
        BenchCmd::Learner {
            updates,
            warmup,
            json,
        } => {
            use hvacrl_bench::learner::{learner_updates, narrow_mask};
            use hvacrl_schema::Mask;
            let mut out = serde_json::Map::new();
            let mut rows = Vec::new();
            for b in [64usize, 256] {
                let full = learner_updates(b, Mask::FULL, updates, warmup);
                let narrow = learner_updates(b, narrow_mask(), updates, warmup);
                out.insert(
                    format!("batch_{b}"),
                    serde_json::json!({
                        "updates_per_s": full.updates_per_s,
                        "ms_per_update": full.ms_per_update,
                        "masked_updates_per_s": narrow.updates_per_s,
                        "masked_ms_per_update": narrow.ms_per_update,
                        "threads": full.threads,
                    }),
                );
                rows.push(full);
                rows.push(narrow);
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&out)?);
            } else {
                println!("batch  masks   updates/s  ms/update  threads");
                for r in &rows {
                    println!(
                        "{:5}  {:6}  {:9.1}  {:9.2}  {}",
                        r.batch, r.masks, r.updates_per_s, r.ms_per_update, r.threads
                    );
                }
            }
        }
    }
    Ok(())
}

fn bench_mask_service(
    ctx: &Context,
    seconds: f64,
    clients: &[usize],
    batches: &[u32],
    json: bool,
) -> Result<()> {
    use hvacrl_bench::mask_service::{in_process, measure, Plan, ServicePoint, ServiceProcess};
    use hvacrl_mask::cache::CachedSource;
    use hvacrl_mask::llm::corpus::Task;
    use hvacrl_mask::llm::embedded;
    use hvacrl_mask::service::ServiceSettings;
    use hvacrl_mask::source::MaskSource;

    if seconds.is_nan()
        || seconds <= 0.0
        || clients.is_empty()
        || clients.contains(&0)
        || batches.contains(&0)
    {
        anyhow::bail!("--seconds must be > 0, --clients and --batches lists of positive numbers");
    }
    let cfg = ctx.config()?;
    let max_clients = *clients.iter().max().unwrap_or(&1);
    if max_clients > cfg.mask_service.max_clients as usize {
        anyhow::bail!(
            "--clients {max_clients} exceeds [mask_service] max_clients = {}",
            cfg.mask_service.max_clients
        );
    }
    let record = ctx.record(&cfg)?;
    let (train, test) = crate::commands::maskservice::split_dataset(&cfg, &record)?;
    let windows: Vec<_> = (0..test.samples.len()).map(|i| test.window(i)).collect();
    let exe = std::env::current_exe()?;
    let scratch =
        std::env::temp_dir().join(format!("hvacrl-bench-mask-service-{}", std::process::id()));
    std::fs::create_dir_all(&scratch)?;
    let plan = Plan {
        exe: &exe,
        config: ctx.config_file(),
        settings: ServiceSettings::from_config(&cfg.mask_service),
        windows: &windows,
        seconds,
        scratch: &scratch,
    };
    let wait = cfg.mask_service.max_wait_us;

    // In-process references, and a cache holding every state asked about.
    let opts = crate::commands::llm::decode_options(&cfg);
    let llm: std::sync::Arc<dyn MaskSource> = std::sync::Arc::new(embedded::llm(Task::Mask, opts)?);
    let cache = crate::commands::maskservice::open_cache(&cfg, None)?;
    let cached = CachedSource::new(llm.clone(), cache.clone());
    crate::commands::mask::fill_distinct(&cached, &windows, 32, false);
    let cache_file = scratch.join("cache.bin");
    cache.save(&cache_file)?;
    let knn = crate::commands::maskservice::knn_over(&cfg, &train);
    let inproc = vec![
        in_process("llm", llm.as_ref(), &windows, 100),
        in_process("cache+llm", &cached, &windows, 20_000),
        in_process("knn", &knn, &windows, 2_000),
    ];

    let mut points: Vec<ServicePoint> = Vec::new();
    let mut cache_stats = serde_json::Value::Null;
    let mut runs: Vec<(&str, u32, Option<&std::path::Path>)> =
        batches.iter().map(|&b| ("llm", b, None)).collect();
    runs.push(("cache+llm", 32, Some(cache_file.as_path())));
    runs.push(("knn", 32, None));
    for (source, b, file) in runs {
        let svc =
            ServiceProcess::start(&plan, source, b, wait, file).map_err(anyhow::Error::msg)?;
        for &n in clients {
            let p = measure(&plan, &svc, source, b, wait, n);
            if !json {
                eprintln!(
                    "  {source:>9} max_batch {b:>3}, {n:>2} clients: {:>8.0} req/s, round trip p50 {:>8.1} µs, p99 {:>8.1} µs{}",
                    p.requests_per_s,
                    p.round_trip.p50_us,
                    p.round_trip.p99_us,
                    if p.fallbacks > 0 { format!(", {} fallbacks", p.fallbacks) } else { String::new() }
                );
            }
            points.push(p);
        }
        if let Some(stats) = svc.stop() {
            if source == "cache+llm" {
                cache_stats = stats["cache"].clone();
            }
        }
    }
    let _ = std::fs::remove_dir_all(&scratch);

    let overhead: Vec<serde_json::Value> = inproc
        .iter()
        .filter_map(|ip| {
            let p = points
                .iter()
                .filter(|p| p.source == ip.source && p.clients == 1)
                .min_by(|a, b| a.round_trip.p50_us.total_cmp(&b.round_trip.p50_us))?;
            Some(serde_json::json!({
                "source": ip.source,
                "in_process_p50_us": ip.latency.p50_us,
                "ipc_round_trip_p50_us": p.round_trip.p50_us,
                "ratio": p.round_trip.p50_us / ip.latency.p50_us.max(1e-9),
                "added_us": p.round_trip.p50_us - ip.latency.p50_us,
            }))
        })
        .collect();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if json {
        println!(
            "{}",
            serde_json::json!({
                "cores": threads,
                "max_wait_us": wait,
                "points": points,
                "in_process": inproc,
                "ipc_overhead": overhead,
                "cache": cache_stats,
            })
        );
    } else {
        println!("in-process, one state per call:");
        for ip in &inproc {
            println!(
                "  {:>9}: p50 {:.2} µs, p99 {:.2} µs",
                ip.source, ip.latency.p50_us, ip.latency.p99_us
            );
        }
        println!("IPC overhead at 1 client (round trip p50 / in-process p50):");
        for o in &overhead {
            println!(
                "  {:>9}: {:.1} µs vs {:.1} µs in-process: ×{:.2} (+{:.1} µs)",
                o["source"].as_str().unwrap_or(""),
                o["ipc_round_trip_p50_us"].as_f64().unwrap_or(f64::NAN),
                o["in_process_p50_us"].as_f64().unwrap_or(f64::NAN),
                o["ratio"].as_f64().unwrap_or(f64::NAN),
                o["added_us"].as_f64().unwrap_or(f64::NAN)
            );
        }
        if !cache_stats.is_null() {
            println!(
                "cache in the service: hit rate {:.1} %, per-hit latency p50 {:.2} µs, p99 {:.2} µs",
                100.0 * cache_stats["hit_rate"].as_f64().unwrap_or(0.0),
                cache_stats["hit_latency"]["p50_us"].as_f64().unwrap_or(f64::NAN),
                cache_stats["hit_latency"]["p99_us"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}
