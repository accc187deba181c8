//! Whole-report tests on synthetic inputs whose numbers are known by hand.

use std::fs;
use std::path::PathBuf;

use super::*;
use hvacrl_learner::results::{CacheRow, CurvePoint, EvalEpisode, ShareStats, StepTrace};

const DAYS: [&str; 2] = ["2021-08-12", "2021-08-13"];
const SEEDS: [u64; 2] = [1, 2];

/// Per-algorithm bases: (PPD %, energy kWh/day, episode reward).
fn bases(algo: &str) -> (f64, f64, f64) {
    match algo {
        "masked-dqn" => (10.0, 80.0, -50.0),
        "dqn" => (20.0, 100.0, -60.0),
        "masked-random" => (30.0, 90.0, -76.0),
        _ => (40.0, 120.0, -100.0),
    }
}

/// Seed 1's per-day values are base + {0, 2} (PPD), base + {0, 1} (energy), base + {−1.5,
/// −0.5} (reward); seed 2 adds 4, 1 and 2. So an algorithm's overall mean is base + 3 (PPD),
/// base + 1 (energy) and base (reward); the seed means' std is √8, √0.5 and √2.
fn episode(algo: &str, seed: u64, d: usize) -> EvalEpisode {
    let (p, e, r) = bases(algo);
    let (s, d) = ((seed - 1) as f64, d as f64);
    let ppd = p + 4.0 * s + 2.0 * d;
    EvalEpisode {
        algo: algo.into(),
        seed,
        day: DAYS[d as usize].into(),
        mean_ppd: ppd,
        mean_abs_pmv: ppd / 100.0,
        energy_kwh: e + s + d,
        fan_kwh: 1.0,
        pump_kwh: 2.0,
        plant_kwh: e + s + d - 3.0,
        reward: r + 2.0 * (s - 0.5) + (d - 0.5),
        mean_mask_share: if algo.starts_with("masked") { 0.2 } else { 1.0 },
        fold: 0,
        eval_seed: 0,
        source_mask_share: 0.2,
        q0: None,
        discounted_return: r,
        decision_ms: None,
        in_source_mask: None,
    }
}

fn trace(algo: &str, seed: u64, day: &str, step: u32) -> StepTrace {
    let masked = algo.starts_with("masked");
    let k = f64::from(step);
    StepTrace {
        algo: algo.into(),
        seed,
        day: day.into(),
        step,
        minute: 545 + 5 * step,
        reward: -0.5 + 0.01 * k + 0.05 * seed as f64 + if masked { 0.2 } else { 0.0 },
        ppd: 10.0 + k,
        total_kw: 5.0 + 0.1 * k,
        mask_share: if masked { 0.05 + 0.01 * k } else { 1.0 },
        zone_temps_c: [26.0 + 0.05 * k; 7],
        occupancy: [f64::from(step % 4); 7],
        levels: [(step % 4) as u8; 7],
    }
}

/// Seed s's curve is base + s + 0.001·env_step over env steps 120..=6000: its normalised
/// area is its value at the middle step 3060, base + s + 3.06.
fn curve(algo: &str, seed: u64) -> Vec<CurvePoint> {
    let base = bases(algo).2;
    (1..=50)
        .map(|k| {
            let env_step = 120 * k;
            CurvePoint {
                algo: algo.into(),
                seed,
                env_step,
                episode_reward: base + seed as f64 + 0.001 * env_step as f64,
                fold: 0,
                vs_reference: None,
                greedy_eval: false,
            }
        })
        .collect()
}

fn inputs(algos: &[&str]) -> ReportInputs {
    let mut inp = ReportInputs::default();
    for a in algos {
        for seed in SEEDS {
            for (d, day) in DAYS.iter().enumerate() {
                inp.episodes.push(episode(a, seed, d));
                inp.traces.extend((0..24).map(|k| trace(a, seed, day, k)));
            }
            inp.curves.extend(curve(a, seed));
        }
    }
    inp.shares.push(ShareStats {
        source: "knn".into(),
        states: 2000,
        max: 0.4219,
        min: 0.0527,
        mean: 0.1844,
    });
    inp.cache = ["no cache", "cache"]
        .iter()
        .zip([4.0, 1.0])
        .map(|(m, t)| CacheRow {
            mode: m.to_string(),
            steps: 120,
            total_s: t,
            mean_step_s: t / 120.0,
            max_step_s: t / 10.0,
            min_step_s: t / 1000.0,
            episode_reward: -50.0,
        })
        .collect();
    inp.notes.push("mask source: knn".into());
    inp
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("hvacrl-report-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    dir
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9 * (1.0 + b.abs())
}

/// The fields of one CSV line (RFC 4180 quoting, no line breaks inside fields).
fn split_csv(line: &str) -> Vec<String> {
    let (mut fields, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => fields.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    fields.push(cur);
    fields
}

/// Rows of a CSV file (header excluded), each checked to have the header's width.
fn csv_rows(path: &std::path::Path) -> Vec<Vec<String>> {
    let text = fs::read_to_string(path).expect("csv written");
    let mut lines = text.lines();
    let header = split_csv(lines.next().expect("header"));
    lines
        .map(|l| {
            let cells = split_csv(l);
            assert_eq!(cells.len(), header.len(), "{}: {l}", path.display());
            cells
        })
        .collect()
}

fn assert_png(path: &std::path::Path) {
    let bytes = fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        bytes.starts_with(b"\x89PNG\r\n\x1a\n"),
        "{}",
        path.display()
    );
    assert!(
        bytes.len() > 5_000,
        "{}: {} bytes",
        path.display(),
        bytes.len()
    );
}

const ALL: [&str; 4] = ["masked-dqn", "dqn", "masked-random", "full-random"];

#[test]
fn overall_and_claims_match_hand_computation() {
    let t = Tables::compute(&inputs(&ALL));
    let algos: Vec<&str> = t.overall.iter().map(|r| r.algo.as_str()).collect();
    assert_eq!(algos, ALL);
    let m = &t.overall[0];
    assert_eq!((m.seeds, m.days, m.episodes), (2, 2, 4));
    assert!(close(m.mean_ppd.mean, 13.0) && close(m.mean_ppd.std, 8f64.sqrt()));
    assert!(close(m.mean_abs_pmv.mean, 0.13));
    assert!(close(m.energy_kwh.mean, 81.0) && close(m.energy_kwh.std, 0.5f64.sqrt()));
    assert!(close(m.reward.mean, -50.0) && close(m.reward.std, 2f64.sqrt()));
    assert!(close(m.mask_share.mean, 0.2));

    let n = &t.claim_numbers;
    let pick = |o: Option<f64>| o.expect("measured");
    assert!(close(
        pick(n.ppd_masked_dqn_vs_dqn_pct),
        (13.0 - 23.0) / 23.0 * 100.0
    ));
    assert!(close(
        pick(n.energy_masked_dqn_vs_dqn_pct),
        (81.0 - 101.0) / 101.0 * 100.0
    ));
    assert_eq!(n.energy_masked_dqn_vs_ppo_pct, None);
    assert!(close(pick(n.reward_masked_random_vs_full_random_pct), 24.0));
    assert!(close(pick(n.share_mean_pct), 18.44));
    assert!(close(pick(n.share_max_pct), 42.19));
    assert!(close(pick(n.share_min_pct), 5.27));
    let ids: Vec<&str> = t.claims.iter().map(|c| c.id.as_str()).collect();
    assert_eq!(ids, ["a", "b:dqn", "c", "d:knn"]);

    let cs = &t.cold_start;
    assert!(close(pick(cs[0].relative_diff_pct), 24.0));
    assert!(close(
        pick(cs[1].relative_diff_pct),
        (33.0 - 43.0) / 43.0 * 100.0
    ));
    assert!(close(
        pick(cs[2].relative_diff_pct),
        (91.0 - 121.0) / 121.0 * 100.0
    ));

    let c = &t.curves[0];
    assert_eq!(c.steps.len(), 50);
    assert!(close(c.auc.mean, -50.0 + 1.5 + 3.06), "{}", c.auc.mean);
    assert!(close(c.auc.std, 0.5f64.sqrt()));
}

#[test]
fn full_report_writes_tables_and_figures() {
    let dir = scratch("full");
    let summary = write_report(&inputs(&ALL), &dir).expect("report");
    assert!(summary.skipped.is_empty(), "{:?}", summary.skipped);
    // 10 CSV tables (paired, against the teacher, Q calibration and the curve points
    // included), 5 figures, report.md.
    assert_eq!(summary.written.len(), 10 + 5 + 1);
    let curve = csv_rows(&dir.join("curve.csv"));
    assert_eq!(
        curve.len(),
        inputs(&ALL).curves.len(),
        "a row per curve point"
    );

    let rows = csv_rows(&dir.join("overall.csv"));
    assert_eq!(rows.len(), 4);
    assert_eq!(rows[1][0], "dqn");
    assert_eq!(rows[1][4].parse::<f64>().ok(), Some(23.0));
    let claims = csv_rows(&dir.join("claims.csv"));
    assert_eq!(claims.len(), 4);
    let c: f64 = claims[2][3].parse().expect("claim (c) is a number");
    assert!(close(c, 24.0));
    assert_eq!(csv_rows(&dir.join("action_share.csv")).len(), 1);
    assert_eq!(csv_rows(&dir.join("cold_start.csv")).len(), 3);
    assert_eq!(csv_rows(&dir.join("cache.csv")).len(), 2);
    let auc = csv_rows(&dir.join("auc.csv"));
    assert_eq!(auc.len(), 4);
    let a: f64 = auc[0][4].parse().expect("auc is a number");
    assert!(close(a, -45.44));

    for (name, _) in FIGURES {
        assert_png(&dir.join(name));
    }
    let md = fs::read_to_string(dir.join("report.md")).expect("report.md");
    for needle in [
        "mask source: knn",
        "## Overall performance",
        "## Learners and the MPC against the best baseline",
        "## Q calibration",
        "## Paper claims re-measured",
        "−39 %",
        "+24.0 %",
        "18.44 %",
        "## Action-space reduction",
        "## Cold start",
        "## Cache efficiency",
        "4.00×",
        "## Training-curve AUC",
        "![Training curves](training_curves.png)",
        "(room6_day.png)",
    ] {
        assert!(md.contains(needle), "report.md lacks {needle:?}:\n{md}");
    }
    let json = serde_json::to_string(&summary).expect("summary serialises");
    assert!(json.contains("\"ppd_masked_dqn_vs_dqn_pct\""), "{json}");
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn missing_inputs_give_not_measured_and_skipped_figures() {
    let dir = scratch("empty");
    let summary = write_report(&ReportInputs::default(), &dir).expect("empty inputs are no error");
    assert_eq!(summary.skipped.len(), FIGURES.len());
    assert!(summary.claims.iter().all(|c| c.measured.is_none()));
    assert!(summary
        .claims
        .iter()
        .all(|c| c.detail.starts_with("not measured (")));
    assert!(summary.overall.is_empty() && summary.auc.is_empty());
    assert!(!dir.join("cache.csv").exists());
    for (name, _) in FIGURES {
        assert!(!dir.join(name).exists(), "{name} drawn from nothing");
    }
    assert_eq!(csv_rows(&dir.join("overall.csv")).len(), 0);
    let cold = csv_rows(&dir.join("cold_start.csv"));
    assert_eq!(cold.len(), 3);
    assert!(cold.iter().all(|r| r[1].is_empty() && r[5].is_empty()));
    let md = fs::read_to_string(dir.join("report.md")).expect("report.md");
    assert!(
        md.contains("not measured (masked-dqn, dqn missing)"),
        "{md}"
    );
    assert!(
        md.contains("Not measured (no cache-efficiency rows)"),
        "{md}"
    );
    assert!(md.contains("`pareto.png`: no evaluated episodes"), "{md}");
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn partial_inputs_measure_only_what_is_there() {
    let dir = scratch("partial");
    let mut inp = inputs(&["dqn", "full-random"]);
    inp.curves.clear();
    inp.shares.clear();
    inp.cache.clear();
    let summary = write_report(&inp, &dir).expect("report");
    let by_id = |id: &str| {
        summary
            .claims
            .iter()
            .find(|c| c.id == id)
            .unwrap_or_else(|| panic!("claim {id}"))
    };
    assert_eq!(by_id("a").detail, "not measured (masked-dqn missing)");
    assert_eq!(by_id("b").detail, "not measured (masked-dqn missing)");
    assert_eq!(by_id("c").detail, "not measured (masked-random missing)");
    assert_eq!(
        by_id("d").detail,
        "not measured (action-share statistics missing)"
    );
    let skipped: Vec<&str> = summary.skipped.iter().map(|s| s.figure.as_str()).collect();
    // No curves, and no masked traces; cold start draws full-random alone.
    assert_eq!(skipped, ["training_curves.png", "action_share_day.png"]);
    assert_png(&dir.join("cold_start.png"));
    assert_png(&dir.join("room6_day.png"));
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn unwritable_output_names_the_path() {
    let dir = scratch("blocked");
    fs::create_dir_all(&dir).expect("scratch");
    let file = dir.join("not-a-dir");
    fs::write(&file, "x").expect("write");
    let err = write_report(&ReportInputs::default(), &file).expect_err("a file is no directory");
    assert!(err.to_string().contains("not-a-dir"), "{err}");
    let _ = fs::remove_dir_all(&dir);
}

/// Masked DQN's base reward is 10 above DQN's on every start and every curve point: the
/// masked-vs-unmasked row says +10 in both, over the 2 (fold, seed) units, and only
/// learners whose unmasked form ran get a row (masked-random has no "random").
#[test]
fn masked_against_unmasked_pairs_each_unit() {
    let inp = inputs(&["masked-dqn", "dqn", "masked-random"]);
    let t = stats::Tables::compute(&inp);
    assert_eq!(t.masked_vs_unmasked.len(), 1);
    let r = &t.masked_vs_unmasked[0];
    assert_eq!(
        (r.masked.as_str(), r.unmasked.as_str(), r.units),
        ("masked-dqn", "dqn", 2)
    );
    assert!(
        close(r.heldout_diff, 10.0) && close(r.auc_diff, 10.0),
        "{r:?}"
    );
    assert!(close(r.heldout_ci95[0], 10.0) && close(r.heldout_ci95[1], 10.0));
    assert_eq!(
        r.per_unit.iter().map(|u| (u.0, u.1)).collect::<Vec<_>>(),
        [(0, 1), (0, 2)]
    );
    let md = tables::masked_vs_unmasked_md(&t.masked_vs_unmasked);
    assert!(
        md.contains("| masked-dqn | dqn | 2 | +10.0 [+10.0, +10.0] | +10.0 [+10.0, +10.0] |"),
        "{md}"
    );
    let none = stats::Tables::compute(&inputs(&["dqn"]));
    assert!(none.masked_vs_unmasked.is_empty());
}
