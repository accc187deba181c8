//! `hvacrl bench sim`: simulator throughput on one core.

use std::sync::Arc;

use anyhow::Result;
use clap::Subcommand;
use hvacrl_bench::sim::{sim_throughput, Workload};
use hvacrl_sim::episode::DayLibrary;

use crate::context::Context;

mod soak;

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
        #[command(flatten)]
        lm: crate::args::LmArgs,
        /// Print JSON (`batch_1.p50_ms`, `batch_32.masks_per_s`, ...).
        #[arg(long)]
        json: bool,
    },
    /// The training pipeline's transport: transitions/s from 1, 2, 4, … publishers (up to
    /// the cores) to one subscriber through iceoryx2, the one-process crossbeam channel and
    /// a Unix socket with bincode, with the CPU per transition on each side; then the whole
    /// pipeline (simulator workers, learner taking into the replay, no updates) in
    /// processes and in one process, with the transport's share of worker CPU.
    /// What the tunnel to other hosts adds over local shared memory: transitions/s from
    /// publishers in one iceoryx2 domain to the learner's receiver in another, through two
    /// tunnels and Zenoh over the loopback (plaintext TCP; QUIC, what --tls uses, and TLS
    /// over TCP, both with mutual authentication), and mask-sized round trips through it
    /// (TCP) and within one domain.
    Tunnel {
        /// Timed seconds per point.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Transitions per batch, one point each.
        #[arg(long, value_delimiter = ',', default_value = "16,64,256")]
        batches: Vec<usize>,
        /// Batches a publisher keeps in flight beyond the receipts [default: `[tunnel]
        /// window_batches`].
        #[arg(long)]
        window: Option<u64>,
        /// Print JSON (`throughput[]`, `round_trip[]`).
        #[arg(long)]
        json: bool,
    },
    Pipeline {
        /// Timed seconds per transport point (0: skip the transport part).
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
        /// Transitions per published batch.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Environment steps per end-to-end point with the factored head, a tenth of them
        /// with the joint head (0: skip the end-to-end part). The steady rate counts from
        /// the learner's first batch; the rate over the run includes the workers' start-up.
        #[arg(long, default_value_t = 200_000)]
        steps: u64,
        /// Environments per worker in the end-to-end part.
        #[arg(long, default_value_t = 4)]
        envs: u32,
        /// End-to-end algorithms to measure (`dqn`, `masked-dqn`) [default: both].
        #[arg(long, value_delimiter = ',', value_parser = ["dqn", "masked-dqn"])]
        algos: Vec<String>,
        /// End-to-end Q-heads to measure [default: both].
        #[arg(long, value_delimiter = ',', value_parser = ["joint", "factored"])]
        heads: Vec<String>,
        /// End-to-end layouts to measure (`processes`, `one-process`) [default: both].
        #[arg(long, value_delimiter = ',', value_parser = ["processes", "one-process"])]
        modes: Vec<String>,
        /// End-to-end worker counts [default: 1, 2, 4, … up to the cores].
        #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u32).range(1..=1024))]
        workers: Vec<u32>,
        /// Print JSON (`transport[]` with `transport`, `publishers`, `transitions_per_s`;
        /// `ratio[]` iceoryx2 / uds; `end_to_end[]`).
        #[arg(long)]
        json: bool,
    },
    /// A chaos soak: the pipeline in processes mode (2 workers, the mask service) under
    /// random SIGKILLs of its children and once of the learner (then `--resume`), with
    /// memory, descriptors and shared memory sampled; fails unless the replay verifies,
    /// batches were lost only where workers died, the replay ratio held, nothing grew and
    /// nothing was left in iceoryx2's folders or /dev/shm.
    Soak(soak::SoakArgs),
}

pub fn run(ctx: &Context, cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Soak(a) => soak::soak(ctx, a)?,
        BenchCmd::Tunnel {
            seconds,
            batches,
            window,
            json,
        } => bench_tunnel(ctx, seconds, &batches, window, json)?,
        BenchCmd::Pipeline {
            seconds,
            batch,
            steps,
            envs,
            algos,
            heads,
            modes,
            workers,
            json,
        } => {
            let points = hvacrl_bench::end_to_end::Points {
                algos,
                heads: heads
                    .iter()
                    .filter_map(|h| hvacrl_config::QHead::from_name(h))
                    .collect(),
                processes: modes.iter().map(|m| m == "processes").collect(),
                workers: workers.iter().map(|&n| n as usize).collect(),
            };
            bench_pipeline(ctx, seconds, batch, steps, envs, &points, json)?
        }
        BenchCmd::MaskService {
            seconds,
            clients,
            batches,
            json,
        } => bench_mask_service(ctx, seconds, &clients, &batches, json)?,
        BenchCmd::Mask { scale, lm, json } => {
            use hvacrl_llm::corpus::Task;
            let cfg = ctx.config()?;
            let record = ctx.record(&cfg)?;
            let data = hvacrl_llm::factory::LlmData::new(cfg, &record)?;
            let built = lm.choice().build(&data.cfg, Task::Mask)?;
            let lm = built.lm;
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
                    "mask model ({} parameters, {} threads; template {}, {} window step(s); {} ({} tokens); {}-token cached prefix, {}-token query):",
                    built.parameters,
                    r.threads,
                    r.template,
                    lm.format().template().steps,
                    built.tokenizer,
                    r.vocab_size,
                    r.prefix_tokens,
                    r.query_tokens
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
            use hvacrl_bench::learner::{learner_updates, narrow_mask, Head};
            use hvacrl_schema::Mask;
            let mut out = serde_json::Map::new();
            let mut rows = Vec::new();
            let dqn_cfg = ctx.config()?.dqn;
            let teaching = hvacrl_learner::teacher::teaching_of(&dqn_cfg);
            for head in [Head::Joint, Head::Factored] {
                for b in [64usize, 256] {
                    let full = learner_updates(b, Mask::FULL, head, updates, warmup, None);
                    let narrow = learner_updates(b, narrow_mask(), head, updates, warmup, None);
                    // Taught (the factored head only): demonstrations in the batch as
                    // configured, and the separate whole batch of them (`teacher_share = 0`).
                    let taught: Vec<_> = match (head, teaching) {
                        (Head::Factored, Some(t)) => [dqn_cfg.teacher_share, 0.0]
                            .into_iter()
                            .map(|share| {
                                hvacrl_config::DqnConfig {
                                    batch_size: b as u32,
                                    teacher_share: share,
                                    ..dqn_cfg.clone()
                                }
                                .taught_rows()
                            })
                            .map(|n| {
                                learner_updates(b, Mask::FULL, head, updates, warmup, Some((t, n)))
                            })
                            .collect(),
                        _ => Vec::new(),
                    };
                    let key = match head {
                        Head::Joint => format!("batch_{b}"),
                        Head::Factored => format!("factored_batch_{b}"),
                    };
                    out.insert(
                        key,
                        serde_json::json!({
                            "updates_per_s": full.updates_per_s,
                            "ms_per_update": full.ms_per_update,
                            "masked_updates_per_s": narrow.updates_per_s,
                            "masked_ms_per_update": narrow.ms_per_update,
                            "taught": taught.iter().map(|t| serde_json::json!({
                                "demos": t.demos,
                                "replay_rows": t.replay_rows,
                                "updates_per_s": t.updates_per_s,
                                "below_untaught": 1.0 - t.updates_per_s / full.updates_per_s,
                            })).collect::<Vec<_>>(),
                            "threads": full.threads,
                        }),
                    );
                    rows.push(full);
                    rows.push(narrow);
                    rows.extend(taught);
                }
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&out)?);
            } else {
                println!("head      batch  masks   demos  updates/s  ms/update  threads");
                for r in &rows {
                    println!(
                        "{:8}  {:5}  {:6}  {:5}  {:9.1}  {:9.2}  {}",
                        r.head,
                        r.batch,
                        r.masks,
                        r.demos,
                        r.updates_per_s,
                        r.ms_per_update,
                        r.threads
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
    use hvacrl_bench::mask_service::{in_process, measure, Plan, ServicePoint};
    use hvacrl_llm::corpus::Task;
    use hvacrl_mask::cache::CachedSource;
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
    let (train, test) = hvacrl_mask::factory::split_dataset(&cfg, &record)?;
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
    let llm: std::sync::Arc<dyn MaskSource> =
        std::sync::Arc::new(hvacrl_llm::factory::configured_llm(&cfg, Task::Mask)?);
    let cache = hvacrl_mask::factory::open_cache(&cfg, None, llm.model_version())?;
    let cached = CachedSource::new(llm.clone(), cache.clone());
    hvacrl_mask::factory::fill_distinct(&cached, &windows, 32, &mut |_, _| {});
    let cache_file = scratch.join("cache.bin");
    cache.save(&cache_file)?;
    let knn = hvacrl_mask::factory::knn_over(&cfg, &train);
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
        let svc = hvacrl_bench::mask_service::start(&plan, source, b, wait, file)
            .map_err(anyhow::Error::msg)?;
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

fn bench_tunnel(
    ctx: &Context,
    seconds: f64,
    batches: &[usize],
    window: Option<u64>,
    json: bool,
) -> Result<()> {
    use hvacrl_bench::{pipeline as bp, tunnel as bt};
    let cfg = ctx.config()?;
    let window = window.unwrap_or(cfg.tunnel.window_batches as u64).max(1);
    let queue = (cfg.pipeline.queue_batches as usize).max(4);
    let mut throughput = Vec::new();
    for &b in batches {
        let mut points = vec![bp::iceoryx2(1, b, queue, seconds).map_err(anyhow::Error::msg)?];
        for link in bt::Link::ALL {
            points.push(bt::throughput(1, b, window, seconds, link).map_err(anyhow::Error::msg)?);
        }
        for p in &points {
            if !json {
                eprintln!(
                    "{:>20}, batches of {:>3}: {:>10.0} transitions/s ({:>6.0} MB/s), publisher {:.3} µs/transition, subscriber {:.3} µs/transition, {} held back",
                    p.transport,
                    p.batch,
                    p.transitions_per_s,
                    p.mb_per_s,
                    p.publisher_cpu_us_per_transition,
                    p.subscriber_cpu_us_per_transition,
                    p.full_retries
                );
            }
        }
        throughput.extend(points);
    }
    let mut rtt = Vec::new();
    for requests in [1usize, 8, 64] {
        for tunnel in [false, true] {
            let r = bt::round_trip(requests, seconds, tunnel).map_err(anyhow::Error::msg)?;
            if !json {
                eprintln!(
                    "{:>13}, {:>2} mask request(s) ({:>6} bytes) per round trip: p50 {:>7.1} µs, p90 {:>7.1} µs, p99 {:>7.1} µs, mean {:>7.1} µs over {} round trips",
                    r.path, r.requests, r.bytes, r.p50_us, r.p90_us, r.p99_us, r.mean_us, r.round_trips
                );
            }
            rtt.push(r);
        }
    }
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "throughput": throughput,
                "round_trip": rtt,
            }))?
        );
    }
    Ok(())
}

fn bench_pipeline(
    ctx: &Context,
    seconds: f64,
    batch: usize,
    steps: u64,
    envs: u32,
    selected: &hvacrl_bench::end_to_end::Points,
    json: bool,
) -> Result<()> {
    use hvacrl_bench::pipeline as bp;
    let cfg = ctx.config()?;
    let queue = (cfg.pipeline.queue_batches as usize).max(4);
    let scratch = std::env::temp_dir();
    let mut points = Vec::new();
    for n in bp::publisher_counts().into_iter().filter(|_| seconds > 0.0) {
        points.push(bp::iceoryx2(n, batch, queue, seconds).map_err(anyhow::Error::msg)?);
        points.push(bp::crossbeam(n, batch, queue, seconds));
        points.push(bp::uds(n, batch, seconds, &scratch).map_err(anyhow::Error::msg)?);
        if !json {
            for p in &points[points.len() - 3..] {
                eprintln!(
                    "{:>9} × {}: {:>10.0} transitions/s ({:>6.0} MB/s), publisher {:.3} µs/transition, subscriber {:.3} µs/transition, {} full",
                    p.transport,
                    p.publishers,
                    p.transitions_per_s,
                    p.mb_per_s,
                    p.publisher_cpu_us_per_transition,
                    p.subscriber_cpu_us_per_transition,
                    p.full_retries
                );
            }
        }
    }
    let ratio: Vec<serde_json::Value> = bp::publisher_counts()
        .into_iter()
        .map(|n| {
            let get = |t: &str| {
                points
                    .iter()
                    .find(|p| p.transport == t && p.publishers == n)
                    .map(|p| p.transitions_per_s)
                    .unwrap_or(f64::NAN)
            };
            serde_json::json!({
                "publishers": n,
                "iceoryx2_over_uds": get("iceoryx2") / get("uds"),
                "iceoryx2_over_crossbeam": get("iceoryx2") / get("crossbeam"),
            })
        })
        .collect();
    let e2e = if steps > 0 {
        hvacrl_bench::end_to_end::end_to_end(ctx, &cfg, steps, envs, selected, &mut |p| {
            if !json {
                eprintln!(
                    "end to end, {}, {} head, {}, {} worker(s) × {}: {:.0} transitions/s steady ({:.0} over the run, {:.2} s start-up, {} lost); {}; transport {:.2} % of worker CPU (send {:.3} s of {:.2} s busy; simulator {:.2} s, masks {:.2} s, acting {:.2} s, waiting {:.2} s)",
                    p.algo,
                    p.head,
                    p.mode,
                    p.workers,
                    p.envs_per_worker,
                    p.steady_transitions_per_s,
                    p.transitions_per_s,
                    p.startup_s,
                    p.lost_batches,
                    p.stages.line(),
                    100.0 * p.transport_share_of_worker_cpu,
                    p.worker_send_s,
                    p.worker_busy_s,
                    p.worker_sim_s,
                    p.worker_mask_s,
                    p.worker_act_s,
                    p.worker_wait_s
                );
            }
        })?
    } else {
        Vec::new()
    };
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let report = serde_json::json!({
        "cores": cores,
        "batch": batch,
        "transport": points,
        "ratio": ratio,
        "end_to_end": e2e,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "transport     publishers  transitions/s      MB/s  publisher µs/tr  subscriber µs/tr"
        );
        for p in &points {
            println!(
                "{:<12} {:>11} {:>14.0} {:>9.0} {:>16.3} {:>17.3}",
                p.transport,
                p.publishers,
                p.transitions_per_s,
                p.mb_per_s,
                p.publisher_cpu_us_per_transition,
                p.subscriber_cpu_us_per_transition
            );
        }
        for r in &ratio {
            println!(
                "{} publisher(s): iceoryx2 / uds = {:.2}, iceoryx2 / crossbeam = {:.2}",
                r["publishers"], r["iceoryx2_over_uds"], r["iceoryx2_over_crossbeam"]
            );
        }
        for p in &e2e {
            println!(
                "end to end {:<10} {:<8} {:<12} {} worker(s) × {}: {:>8.0} transitions/s steady, {:>8.0} over the run, {} lost, transport {:.2} % of worker CPU",
                p.algo,
                p.head,
                p.mode,
                p.workers,
                p.envs_per_worker,
                p.steady_transitions_per_s,
                p.transitions_per_s,
                p.lost_batches,
                100.0 * p.transport_share_of_worker_cpu
            );
        }
    }
    Ok(())
}
