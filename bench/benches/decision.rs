//! criterion: the learner's greedy decision, observation → joint action, for one state on
//! one thread (the default network: 142 → 256 → 256 → the factored head's 30 outputs;
//! the paper's joint head of 16,384 beside it), with full masks (DQN) and a narrow mask
//! (masked DQN). The planner's decision (`benches/mpc.rs`) is the cost it replaces.

use criterion::{criterion_group, criterion_main, Criterion};
use hvacrl_bench::learner::{learner, narrow_mask, Head};
use hvacrl_learner::nn::Workspace;
use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
use hvacrl_schema::{Mask, Rng};

fn decisions(c: &mut Criterion) {
    let mut g = c.benchmark_group("learner_decision");
    g.sample_size(50);
    let mut rng = Rng::seed_from_u64(11);
    let obs: Vec<ObsWindow> = (0..64)
        .map(|_| std::array::from_fn::<f32, OBS_DIM, _>(|_| rng.uniform() as f32))
        .collect();
    for head in [Head::Factored, Head::Joint] {
        let net = learner(&[256, 256], head).policy();
        for (masks, mask) in [("full", Mask::FULL), ("narrow", narrow_mask())] {
            let mut ws = Workspace::default();
            let mut k = 0;
            g.bench_function(format!("{}_{masks}", head.name()), |b| {
                b.iter(|| {
                    k = (k + 1) % obs.len();
                    net.greedy(&obs[k..k + 1], &[mask], &mut ws)
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, decisions);
criterion_main!(benches);
