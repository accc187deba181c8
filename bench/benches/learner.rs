//! criterion: one DQN gradient update over the 16,384-way head (batch 64 and 256; full
//! masks as in plain DQN, narrow masks as in masked DQN).

use criterion::{criterion_group, criterion_main, Criterion};
use hvacrl_bench::learner::{batch, learner, narrow_mask, Head};
use hvacrl_schema::{Mask, Rng};

fn updates(c: &mut Criterion) {
    let mut g = c.benchmark_group("dqn_update");
    g.sample_size(20);
    for &(b, m, name) in &[
        (64, Mask::FULL, "batch_64_full"),
        (64, narrow_mask(), "batch_64_narrow"),
        (256, Mask::FULL, "batch_256_full"),
        (256, narrow_mask(), "batch_256_narrow"),
    ] {
        let mut dqn = learner(&[256, 256], Head::Joint);
        let data = batch(&mut Rng::seed_from_u64(3), b, m);
        g.bench_function(name, |bch| bch.iter(|| dqn.update(&data)));
    }
    g.finish();
}

criterion_group!(benches, updates);
criterion_main!(benches);
