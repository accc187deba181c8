//! Mask codec micro-benchmarks.

use criterion::{criterion_group, criterion_main, Criterion};
use hvacrl_schema::{JointAction, Mask, Rng, N_ACTIONS};

fn bench(c: &mut Criterion) {
    let mask = Mask::from_zone_sets([0b0011, 0b0110, 0b1111, 0b1000, 0b0111, 0b0001, 0b1110])
        .expect("mask");
    let mut rng = Rng::seed_from_u64(3);
    c.bench_function("mask_sample", |b| b.iter(|| mask.sample(&mut rng)));
    let mut out = Box::new([0f32; N_ACTIONS]);
    c.bench_function("mask_additive_16384", |b| {
        b.iter(|| mask.write_additive(1e9, &mut out))
    });
    c.bench_function("mask_iterate_allowed", |b| {
        b.iter(|| {
            mask.iter()
                .map(|a: JointAction| a.index() as u32)
                .sum::<u32>()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
