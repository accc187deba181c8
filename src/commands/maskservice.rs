//! `hvacrl mask-service`: the batched mask service of a run (its source built by
//! [`hvacrl_llm::factory`]).

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::Args;
use hvacrl_config::{Config, MaskSourceName};
use hvacrl_ipc::cleanup_dead_nodes;
use hvacrl_llm::factory::build_source;
use hvacrl_mask::factory::knn_source;
use hvacrl_mask::service::ipc::IpcServer;
use hvacrl_mask::service::{Service, ServiceSettings};

use crate::args::LmArgs;
use crate::context::Context;

/// `hvacrl mask-service`.
#[derive(Args, Debug)]
pub struct MaskServiceArgs {
    /// Run id: the service is `<run>/mask`.
    #[arg(long)]
    pub run: String,
    /// Override `[mask_service] source` (llm, knn, planner, cache+llm, full, fixed).
    #[arg(long, value_parser = crate::args::mask_source)]
    pub source: Option<MaskSourceName>,
    /// Override `[mask_service] max_batch`.
    #[arg(long)]
    pub max_batch: Option<u32>,
    /// Override `[mask_service] max_wait_us`.
    #[arg(long)]
    pub max_wait_us: Option<u64>,
    /// Cache file to load (overrides `[mask_service] cache_file`; `cache+llm` only).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Write the statistics (counts, latency histograms, cache hit rate) as JSON here,
    /// every 5 s and at exit [default: <output_dir>/<run>/mask-service.json].
    #[arg(long)]
    pub stats: Option<PathBuf>,
    /// Save the cache here at exit (`cache+llm`), so its misses are kept for the next start.
    #[arg(long)]
    pub save_cache: Option<PathBuf>,
    /// The language model of `llm` and `cache+llm` (default: the embedded one).
    #[command(flatten)]
    pub lm: LmArgs,
}

/// Apply `--source`, `--max-batch` and `--max-wait-us`.
pub fn apply_overrides(cfg: &mut Config, a: &MaskServiceArgs) -> Result<()> {
    if let Some(s) = a.source {
        cfg.mask_service.source = s;
    }
    if let Some(b) = a.max_batch {
        if b == 0 {
            bail!("--max-batch 0: expected at least 1");
        }
        cfg.mask_service.max_batch = b;
    }
    if let Some(w) = a.max_wait_us {
        cfg.mask_service.max_wait_us = w;
    }
    Ok(())
}

pub fn run(ctx: &Context, a: MaskServiceArgs) -> Result<()> {
    // One service per name: a second one would answer the first one's clients.
    let _lock = crate::runlock::named("mask-service", &a.run)?;
    let mut cfg = ctx.config()?;
    apply_overrides(&mut cfg, &a)?;
    let given = a.lm.given();
    if !given.is_empty()
        && !matches!(
            cfg.mask_service.source,
            MaskSourceName::Llm | MaskSourceName::CacheLlm
        )
    {
        bail!(
            "{} name the language model of the llm and cache+llm sources, but the source is \
             {}: add --source llm (or cache+llm)",
            given.join(", "),
            serde_json::to_string(&cfg.mask_service.source)?
        );
    }
    let run_dir = hvacrl_run::experiment::run_dir(&cfg, &a.run)?;
    let settings = ServiceSettings::from_config(&cfg.mask_service);
    let t = Instant::now();
    let built = build_source::<anyhow::Error>(
        &cfg,
        || {
            let record = ctx.record(&cfg)?;
            Ok(knn_source(&cfg, &record)?)
        },
        || {
            let record = ctx.record(&cfg)?;
            Ok(hvacrl_mask::factory::planner_source(&cfg, &record)?)
        },
        a.cache.as_deref(),
        &a.lm.choice(),
    )?;
    let mut server = IpcServer::create(&a.run, &settings, true)
        .with_context(|| format!("starting the mask service of run {:?}", a.run))?;
    let service = Service::new(
        built.source.clone(),
        built.name.name(),
        built.cache.clone(),
        settings.clone(),
    );
    let stats_path = a
        .stats
        .clone()
        .unwrap_or_else(|| run_dir.join("mask-service.json"));
    eprintln!(
        "mask service {:?}: source {}, max_batch {}, max_wait {} µs, up to {} clients × {} requests (ready in {:.2} s; Ctrl-C stops)",
        hvacrl_ipc::names::mask(&a.run),
        built.name,
        settings.max_batch,
        settings.max_wait.as_micros(),
        settings.max_clients,
        settings.max_requests_per_client,
        t.elapsed().as_secs_f64()
    );
    let stop = AtomicBool::new(false);
    let result = std::thread::scope(|scope| {
        let writer = scope.spawn(|| {
            let mut last = Instant::now();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                std::thread::sleep(std::time::Duration::from_millis(100));
                if last.elapsed().as_secs() >= 5 {
                    let _ = write_stats(&stats_path, &service);
                    last = Instant::now();
                }
            }
        });
        let r = service.run(&mut server, &stop);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = writer.join();
        r
    });
    result?;
    write_stats(&stats_path, &service)?;
    if let (Some(path), Some(cache)) = (&a.save_cache, &built.cache) {
        cache.save(path)?;
        eprintln!("saved {} cache entries to {}", cache.len(), path.display());
    }
    let rep = service.report();
    eprintln!(
        "mask service stopped: {} requests, {} answered, {} refused, {} undeliverable, {} batches (mean {:.1}), request p50 {:.0} µs p99 {:.0} µs; statistics in {}",
        rep.requests,
        rep.answered,
        rep.refused,
        rep.undeliverable,
        rep.batches,
        rep.mean_batch,
        rep.request_latency.summary.p50_us,
        rep.request_latency.summary.p99_us,
        stats_path.display()
    );
    if let Some(c) = &rep.cache {
        eprintln!(
            "cache: {} entries, {} hits, {} misses ({:.1} % hits), hit p50 {:.2} µs",
            c.entries,
            c.hits,
            c.misses,
            100.0 * c.hit_rate,
            c.hit_latency.summary.p50_us
        );
    }
    let cleaned = cleanup_dead_nodes();
    if cleaned > 0 {
        tracing::info!("cleaned {cleaned} dead iceoryx2 node(s) at exit");
    }
    Ok(())
}

fn write_stats(path: &Path, service: &Service) -> Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(&service.report())?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
