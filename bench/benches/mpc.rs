//! criterion: one decision of the model-predictive controllers (`[mpc]` defaults: a 12-step
//! horizon, blocks of 4, 2 sweeps), taken along a held-out day: each iteration plans from
//! the env's state, warm-started by the previous decision's plan as in an evaluation, and
//! applies the action (one control step, a few µs of the total).

use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion};
use hvacrl_config::{Config, MpcController};
use hvacrl_planner::{Mpc, MpcSpec};
use hvacrl_schema::Mask;
use hvacrl_sim::control::Controller;
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::record::{DataSource, Record};

fn decisions(c: &mut Criterion) {
    let cfg = Config::defaults();
    let record = Record::load(&DataSource::Embedded).expect("embedded record");
    let lib = Arc::new(DayLibrary::build(&record, &cfg).expect("days"));
    let day = lib.heldout()[0];
    let mut g = c.benchmark_group("mpc_decision");
    g.sample_size(30);
    // The masked oracle plans inside a mask of two levels per FCU (off or low for the
    // first four, medium or high for the rest), about the kNN masks' width.
    let narrow = Mask::from_zone_sets([0b0011, 0b0011, 0b0011, 0b0011, 0b1100, 0b1100, 0b1100])
        .expect("mask");
    for (controller, mask) in [
        (MpcController::MpcOracle, Mask::FULL),
        (MpcController::MaskedMpcOracle, narrow),
        (MpcController::MpcForecast, Mask::FULL),
    ] {
        let name = controller.name();
        let spec = MpcSpec::of(controller, &cfg, &lib).expect("spec");
        let mut mpc = Mpc::new(&cfg, &lib, spec);
        let mut env = Env::new(&cfg, lib.clone()).expect("env");
        let mut seed = 0;
        env.reset(day, seed).expect("reset");
        mpc.reset(seed);
        g.bench_function(format!("{name}_h12"), |b| {
            b.iter(|| {
                if env.step_index() >= env.steps_per_episode() {
                    seed += 1;
                    env.reset(day, seed).expect("reset");
                    mpc.reset(seed);
                }
                let obs = *env.obs();
                let a = mpc.act(&env, &obs, mask);
                assert!(mpc.take_error().is_none());
                env.step(a).expect("step")
            })
        });
    }
    g.finish();
}

criterion_group!(benches, decisions);
criterion_main!(benches);
