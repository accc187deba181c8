//! The mask language model (embedded weights, constrained decoding without the analysis):
//! one uncached mask at batch 1, and a batch of 32.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use hvacrl_config::Config;
use hvacrl_llm::corpus::Task;
use hvacrl_llm::decode::DecodeOptions;
use hvacrl_llm::embedded;
use hvacrl_mask::dataset::Dataset;
use hvacrl_sim::record::{DataSource, Record};

fn bench(c: &mut Criterion) {
    let cfg = Config::defaults();
    let record = Record::load(&DataSource::Embedded).expect("embedded record");
    let data = Dataset::build(&record, &cfg);
    let windows: Vec<_> = (0..data.samples.len())
        .step_by(5)
        .map(|i| data.window(i))
        .collect();
    let opts = DecodeOptions {
        prompt_steps: cfg.llm.prompt_steps as usize,
        ..DecodeOptions::default()
    };
    let lm = embedded::llm(Task::Mask, opts).expect("embedded model");
    let mut i = 0;
    c.bench_function("llm_mask_batch_1", |b| {
        b.iter(|| {
            i = (i + 1) % windows.len();
            lm.masks(std::slice::from_ref(&windows[i])).expect("mask")
        })
    });
    let mut g = c.benchmark_group("llm_mask_batch");
    g.throughput(Throughput::Elements(32));
    let mut k = 0;
    g.bench_function("32", |b| {
        b.iter(|| {
            k = (k + 32) % (windows.len() - 32);
            lm.masks(&windows[k..k + 32]).expect("masks")
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
