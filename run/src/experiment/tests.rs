use hvacrl_learner::dqn::Normalizer;
use hvacrl_learner::results::CurvePoint;
use hvacrl_sim::record::{DataSource, Record};

use super::*;

fn record() -> Record {
    Record::load(&DataSource::Embedded).expect("the embedded record loads")
}

#[test]
fn seeds_are_one_number_or_a_half_open_range() {
    assert_eq!(parse_seeds("3").expect("one"), vec![3]);
    assert_eq!(parse_seeds(" 0..4 ").expect("range"), vec![0, 1, 2, 3]);
    for bad in ["", "x", "2..2", "5..1", "1..b"] {
        let e = parse_seeds(bad).expect_err("refused").to_string();
        assert!(e.starts_with(&format!("--seeds {bad:?}")), "{e}");
    }
}

#[test]
fn a_run_name_is_a_plain_name() {
    let cfg = Config::defaults();
    let d = run_dir(&cfg, "main").expect("plain");
    assert_eq!(d, Path::new(&cfg.data.output_dir).join("main"));
    assert_eq!(
        algo_dir(&d, "masked-dqn", 2),
        d.join("masked-dqn-s2"),
        "checkpoints live under <run>/<algo>-s<seed>"
    );
    for bad in ["", ".", "..", "a/b", "a\\b"] {
        assert!(run_dir(&cfg, bad).is_err(), "{bad:?}");
    }
}

#[test]
fn every_algorithm_is_found_by_its_name_and_masked_ones_say_so() {
    for a in Algo::ALL {
        assert_eq!(Algo::from_name(a.name()), Some(a));
        assert_eq!(Algo::from_name(&a.name().to_uppercase()), Some(a));
        assert_eq!(a.masked(), a.name().starts_with("masked-"), "{}", a.name());
        // DQN learners have no policy-gradient parameters; PPO and A2C all do.
        assert_eq!(a.pg().is_none(), a.name().ends_with("dqn"), "{}", a.name());
    }
    assert_eq!(Algo::from_name("sac"), None);
}

#[test]
fn folds_partition_the_days_outside_the_excluded_ones() {
    let cfg = Config::defaults();
    let record = record();
    let folds = fold_days(&cfg, &record, 3).expect("three folds");
    assert_eq!(folds.len(), 3);
    let mut all: Vec<String> = folds.iter().flatten().cloned().collect();
    let n = all.len();
    all.sort();
    all.dedup();
    assert_eq!(all.len(), n, "a day in two folds");
    for d in &cfg.episodes.excluded_days {
        assert!(!all.contains(d), "excluded day {d} in a fold");
    }
    assert_eq!(
        n + cfg.episodes.excluded_days.len(),
        record.days().len(),
        "every other day is in a fold"
    );
    // Day i goes to fold i mod k: the folds differ in size by one at most.
    let sizes: Vec<usize> = folds.iter().map(Vec::len).collect();
    assert!(sizes.iter().max().unwrap_or(&0) - sizes.iter().min().unwrap_or(&0) <= 1);
    let e = fold_days(&cfg, &record, 99).expect_err("too many folds");
    assert!(e.to_string().contains("--folds 99"), "{e}");
}

#[test]
fn the_split_keeps_the_heldout_days_out_of_the_masks_and_the_normaliser() {
    let cfg = Config::defaults();
    let record = record();
    let s = setup_with(cfg.clone(), &record).expect("setup");
    let (train, test) = hvacrl_mask::factory::split_dataset(&cfg, &record).expect("split");
    assert!(!test.samples.is_empty());
    for sample in &train.samples {
        assert!(
            !cfg.episodes.heldout_days.contains(&sample.date),
            "held-out day {} among the training states",
            sample.date
        );
    }
    assert_eq!(s.heldout_windows.len(), test.samples.len());
    // The normaliser is fitted on the training states alone.
    let windows: Vec<_> = (0..train.samples.len()).map(|i| train.window(i)).collect();
    let norm = Normalizer::fit(&windows);
    // (bit for bit: features missing from the record are NaN in both)
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let steps = hvacrl_schema::layout::STEPS_DIM;
    assert_eq!(bits(&s.norm.mean[..steps]), bits(&norm.mean[..steps]));
    assert_eq!(bits(&s.norm.inv_std[..steps]), bits(&norm.inv_std[..steps]));
    // The blocks the record lacks (NaN in its windows) take the simulator's scale.
    assert!(norm.mean[steps..].iter().all(|v| v.is_nan()));
    assert!(s.norm.mean[steps..].iter().all(|v| v.is_finite()));
    assert!(s.norm.inv_std[steps..]
        .iter()
        .all(|&v| v.is_finite() && v > 0.0));
    assert_eq!(s.mask_name, hvacrl_config::MaskSourceName::Knn);
}

#[test]
fn seeds_side_by_side_report_the_mean_and_sample_sd_of_the_last_days() {
    let curve = |rewards: &[f64]| -> Vec<CurvePoint> {
        rewards
            .iter()
            .map(|&r| CurvePoint {
                algo: "masked-dqn".into(),
                seed: 0,
                env_step: 0,
                episode_reward: r,
                fold: 0,
                vs_reference: None,
                greedy_eval: false,
            })
            .collect()
    };
    let totals = LearnerTotals {
        consumed: 1000,
        updates: 500,
        elapsed_s: 2.0,
    };
    // The last five episodes count: [.., 0, 10, 10, 10, 10, 10] → 10.
    let a = SeedRow::new(
        0,
        Some(&totals),
        &curve(&[0.0, 10.0, 10.0, 10.0, 10.0, 10.0]),
    );
    let b = SeedRow::new(1, None, &curve(&[20.0]));
    assert_eq!(a.last5_reward, 10.0);
    assert_eq!(b.last5_reward, 20.0);
    let t = SeedsSideBySide::new(Algo::MaskedDqn, vec![a, b]);
    assert_eq!(t.mean, 15.0);
    assert!((t.sd - 50f64.sqrt()).abs() < 1e-12, "{}", t.sd);
    let text = t.table();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    assert!(
        lines[1].contains("500") && lines[1].contains("1000"),
        "{text}"
    );
    // A seed without its pipeline summary shows no rate rather than a made-up one.
    assert!(lines[2].contains("NaN"), "{text}");
    assert!(lines[3].contains("15.0 ± 7.1 (sd over seeds)"), "{text}");
}
