//! `hvacrl bench mask`: latency and throughput of the mask language model (constrained
//! decoding, prefix KV cache, no result cache), beside the kNN source.

use std::time::Instant;

use hvacrl_llm::decode::LlmModel;
use hvacrl_mask::source::MaskSource;
use hvacrl_schema::layout::ObsWindow;
use serde::Serialize;

/// One batch size's throughput.
#[derive(Clone, Debug, Serialize)]
pub struct BatchRate {
    pub batch: usize,
    pub batches: usize,
    pub masks_per_s: f64,
    pub ms_per_batch: f64,
}

/// Latency of single uncached queries.
#[derive(Clone, Debug, Serialize)]
pub struct Latency {
    pub queries: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    pub masks_per_s: f64,
}

/// The whole benchmark.
#[derive(Clone, Debug, Serialize)]
pub struct MaskBench {
    pub threads: usize,
    /// The prompt template, the tokenizer's vocabulary and the tokens of a query.
    pub template: String,
    pub vocab_size: usize,
    pub prefix_tokens: usize,
    pub query_tokens: usize,
    pub batch_1: Latency,
    pub batch_8: BatchRate,
    pub batch_32: BatchRate,
    pub batch_128: BatchRate,
    /// The kNN source on the same windows, one at a time, µs per mask.
    pub knn_us_per_mask: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

/// Time `queries` single-window decodes (a different window each, cycling).
pub fn latency(model: &LlmModel, windows: &[ObsWindow], queries: usize) -> Latency {
    let mut t = Vec::with_capacity(queries);
    for i in 0..queries {
        let w = &windows[i % windows.len()];
        let t0 = Instant::now();
        let out = model.masks(std::slice::from_ref(w));
        t.push(t0.elapsed().as_secs_f64() * 1e3);
        assert!(out.is_ok(), "decoding failed: {out:?}");
    }
    let mean = t.iter().sum::<f64>() / t.len().max(1) as f64;
    t.sort_by(f64::total_cmp);
    Latency {
        queries,
        p50_ms: percentile(&t, 0.5),
        p99_ms: percentile(&t, 0.99),
        mean_ms: mean,
        masks_per_s: 1e3 / mean,
    }
}

/// Masks per second at batch size `batch` over `batches` batches.
pub fn rate(model: &LlmModel, windows: &[ObsWindow], batch: usize, batches: usize) -> BatchRate {
    let t0 = Instant::now();
    for k in 0..batches {
        let b: Vec<ObsWindow> = (0..batch)
            .map(|i| windows[(k * batch + i) % windows.len()])
            .collect();
        let out = model.masks(&b);
        assert!(out.is_ok(), "decoding failed: {out:?}");
    }
    let s = t0.elapsed().as_secs_f64();
    BatchRate {
        batch,
        batches,
        masks_per_s: (batch * batches) as f64 / s,
        ms_per_batch: 1e3 * s / batches as f64,
    }
}

/// Run everything; `scale` multiplies the number of timed queries and batches.
pub fn bench_mask(
    model: &LlmModel,
    knn: &dyn MaskSource,
    windows: &[ObsWindow],
    scale: usize,
) -> MaskBench {
    let scale = scale.max(1);
    // warm-up
    let _ = model.masks(&windows[..windows.len().min(8)]);
    let batch_1 = latency(model, windows, 100 * scale);
    let batch_8 = rate(model, windows, 8, 20 * scale);
    let batch_32 = rate(model, windows, 32, 8 * scale);
    let batch_128 = rate(model, windows, 128, 2 * scale);
    let t0 = Instant::now();
    for w in windows {
        let _ = knn.mask(w);
    }
    let knn_us = t0.elapsed().as_secs_f64() * 1e6 / windows.len().max(1) as f64;
    MaskBench {
        threads: rayon::current_num_threads(),
        template: model.format().template().name.name().to_string(),
        vocab_size: model.format().tokenizer().vocab_size(),
        prefix_tokens: model.prefix_len(),
        query_tokens: model.format().query_tokens(&windows[0]).len(),
        batch_1,
        batch_8,
        batch_32,
        batch_128,
        knn_us_per_mask: knn_us,
    }
}
