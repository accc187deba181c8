//! Simulator micro-benchmarks: one control step, PMV, a Newton solve, one physics step.

use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion};
use hvacrl_config::Config;
use hvacrl_schema::{Mask, Rng};
use hvacrl_sim::building::Building;
use hvacrl_sim::comfort::ComfortModel;
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::hydraulics::{NetworkState, PipeNetwork, Topology};
use hvacrl_sim::record::{DataSource, Record};
use hvacrl_sim::thermal::ZoneInputs;

fn setup() -> (Config, Arc<DayLibrary>) {
    let cfg = Config::defaults();
    let record = Record::load(&DataSource::Embedded).expect("embedded record");
    let lib = Arc::new(DayLibrary::build(&record, &cfg).expect("days"));
    (cfg, lib)
}

fn bench(c: &mut Criterion) {
    let (cfg, lib) = setup();
    let mut env = Env::new(&cfg, lib.clone()).expect("env");
    let mut rng = Rng::seed_from_u64(1);
    let day = lib.train()[0];
    env.reset(day, 0).expect("reset");
    c.bench_function("env_control_step_random_action", |b| {
        b.iter(|| {
            if env.step_index() >= env.steps_per_episode() {
                env.reset(day, 0).expect("reset");
            }
            env.step(Mask::FULL.sample(&mut rng)).expect("step")
        })
    });

    let comfort = ComfortModel::new(&cfg.comfort);
    let mut t = 24.0;
    c.bench_function("pmv_ppd_fixed_inputs", |b| {
        b.iter(|| {
            t = if t > 30.0 { 22.0 } else { t + 0.013 };
            comfort.at(std::hint::black_box(t))
        })
    });

    let hp = hvacrl_sim::building::hydraulic_params(&cfg);
    let mut net = PipeNetwork::new(
        Topology::embedded(),
        hvacrl_sim::building::pump_curve(&cfg),
        &hp,
    )
    .expect("net");
    let states: Vec<NetworkState> = (0..64u8)
        .map(|k| {
            let levels: [u8; 7] = std::array::from_fn(|z| {
                if (k >> (z % 6)) & 1 == 1 || z == 6 {
                    3
                } else {
                    0
                }
            });
            NetworkState::from_fan_levels(cfg.pump.freq_hz, &levels, &hp).expect("state")
        })
        .collect();
    let mut i = 0;
    c.bench_function("newton_solve_new_valve_state", |b| {
        b.iter(|| {
            i = (i + 1) % states.len();
            net.solve(&states[i]).expect("solve").iterations
        })
    });

    let mut bld = Building::new(&cfg).expect("building");
    bld.set_levels([1, 2, 3, 0, 1, 2, 3]).expect("levels");
    bld.set_temps([27.0; 7]);
    let inputs = ZoneInputs {
        outdoor_c: 32.0,
        wall_irradiance_w_m2: [200.0; 7],
        occupancy: [1.0; 7],
    };
    c.bench_function("building_physics_minute", |b| {
        b.iter(|| {
            bld.step(
                std::hint::black_box(&inputs),
                7.0,
                hvacrl_sim::building::Scheduled::NONE,
                60.0,
            )
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
