//! kNN label benchmarks: the whole record's labels, and one new state's kNN mask.

use criterion::{criterion_group, criterion_main, Criterion};
use hvacrl_config::Config;
use hvacrl_mask::dataset::Dataset;
use hvacrl_mask::knn::KnnIndex;
use hvacrl_mask::source::{KnnSource, MaskSource};
use hvacrl_sim::record::{DataSource, Record};

fn bench(c: &mut Criterion) {
    let cfg = Config::defaults();
    let record = Record::load(&DataSource::Embedded).expect("embedded record");
    let data = Dataset::build(&record, &cfg);
    c.bench_function("labels_whole_record_dataset_index_label_all", |b| {
        b.iter(|| {
            let d = Dataset::build(&record, &cfg);
            let index = KnnIndex::build(&d, &cfg.labels);
            index.label_all(&d).len()
        })
    });
    let source = KnnSource::new(KnnIndex::build(&data, &cfg.labels));
    let windows: Vec<_> = (0..data.samples.len())
        .step_by(7)
        .map(|i| data.window(i))
        .collect();
    let mut i = 0;
    c.bench_function("knn_mask_one_state", |b| {
        b.iter(|| {
            i = (i + 1) % windows.len();
            source.mask(&windows[i]).expect("knn mask")
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
