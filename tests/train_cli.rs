//! `hvacrl train`, `eval`, `report` end to end on a tiny schedule and network.

use std::process::Output;

use crate::util::{
    assert_fails_naming, assert_ok, hvacrl, json, json_file, stdout, words, Scratch,
};

/// A schedule small enough for a test: 16-16 hidden layers, updates every 40 steps.
/// The tuned rule searches a grid of two thermostats on one start per day; the MPC plans
/// 4 steps ahead in one sweep; one environment per worker, so a day ends every 120
/// transitions.
const TINY: &str = "[dqn]\nhidden = [16, 16]\nlearning_starts = 120\ntrain_freq = 40\ngradient_steps = 4\nbuffer_size = 2000\nbatch_size = 16\n[tuned_rule]\nsetpoints_c = [24.0, 26.0]\ndead_bands_k = [1.0]\nlevel_steps_k = [1.0]\noff_when_empty = [true]\nseeds = 1\n[mpc]\nhorizon_steps = 4\nblock_steps = 2\nsweeps = 1\n[pipeline]\nenvs_per_worker = 1\n";

/// A scratch directory with [`TINY`] in `tiny.toml`.
fn tiny_scratch(name: &str) -> Scratch {
    let s = Scratch::new(name);
    s.write("tiny.toml", TINY);
    s
}

/// `hvacrl --config tiny.toml <line>` in `s` (a [`tiny_scratch`]), which must succeed.
fn tiny(s: &Scratch, line: &str) -> Output {
    let out = hvacrl(
        &s.0,
        &[&["--config", "tiny.toml"][..], &words(line)].concat(),
    );
    assert_ok(&out);
    out
}

/// `hvacrl replay check FILE --json`'s count of sound records (the check must pass).
fn replay_kept(s: &Scratch, file: &str) -> u64 {
    let v = json(&hvacrl(&s.0, &["replay", "check", file, "--json"]));
    v["kept"].as_u64().unwrap_or_else(|| panic!("{file}: {v}"))
}

#[test]
fn train_evaluates_reports_and_resumes() {
    let s = tiny_scratch("train");
    let out = tiny(
        &s,
        "train --steps 360 --algos masked-dqn,dqn,masked-a2c --eval-seeds 1 --run t --quiet",
    );
    let text = stdout(&out);
    for algo in [
        "masked-dqn",
        "dqn",
        "full-random",
        "masked-random",
        "record",
        "rule",
        "tuned-rule",
        "mpc-oracle",
        "masked-mpc-oracle",
        "mpc-forecast",
        "off",
        "high",
    ] {
        assert!(text.contains(algo), "table lacks {algo}:\n{text}");
    }
    // The normalised score: 0 for the tuned rule, 1 for the oracle, in the CSV.
    let overall = std::fs::read_to_string(s.path("runs/t/report/overall.csv")).expect("csv");
    let header: Vec<&str> = overall.lines().next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let score_of = |algo: &str| -> f64 {
        let row = overall
            .lines()
            .find(|l| l.starts_with(&format!("{algo},")))
            .unwrap_or_else(|| panic!("no {algo} row:\n{overall}"));
        row.split(',')
            .nth(col("score"))
            .expect("cell")
            .parse()
            .expect("number")
    };
    assert_eq!(score_of("tuned-rule"), 0.0);
    assert_eq!(score_of("mpc-oracle"), 1.0);
    assert!(score_of("masked-mpc-oracle").is_finite());
    assert!(text.contains("paper −39 %"), "claims missing:\n{text}");
    for f in [
        "t/masked-dqn-s0/checkpoint.safetensors",
        "t/masked-a2c-s0/checkpoint.safetensors",
        "t/dqn-s0/replay.bin",
        "t/dqn-s0/demos.bin",
        "t/results/episodes.json",
        "t/report/report.md",
        "t/report/overall.csv",
        "t/report/training_curves.png",
        "t/report/pareto.png",
        "t/report/paired.csv",
        "t/report/vs_teacher.csv",
        "t/report/q_calibration.csv",
    ] {
        assert!(s.path("runs").join(f).exists(), "{f} was not written");
    }
    // Each evaluated algorithm has 3 held-out days × 1 seed.
    let eps = json_file(&s.path("runs/t/results/episodes.json"));
    let n_masked = eps
        .as_array()
        .expect("array")
        .iter()
        .filter(|e| e["algo"] == "masked-dqn")
        .count();
    assert_eq!(n_masked, 3);
    // Masked DQN acted inside the kNN masks: its mean share is below 1.
    let share = eps
        .as_array()
        .expect("array")
        .iter()
        .find(|e| e["algo"] == "masked-dqn")
        .and_then(|e| e["mean_mask_share"].as_f64())
        .expect("share");
    assert!(share < 1.0, "share {share}");
    // Every controller saw the same starts: (day, eval_seed) pairs match across them, and
    // the starts differ between evaluation seeds (noise on by default) — checked in the
    // simulator's tests; here the pairing keys exist and the value-based learners carry Q.
    for e in eps.as_array().expect("array") {
        assert!(e["eval_seed"].is_u64(), "{e}");
        assert!(
            e["source_mask_share"]
                .as_f64()
                .is_some_and(|x| x > 0.0 && x <= 1.0),
            "{e}"
        );
        let q = &e["q0"];
        let value_based = e["algo"] == "dqn" || e["algo"] == "masked-dqn";
        assert_eq!(q.is_f64(), value_based, "{e}");
    }

    // The replay file the run left is sound.
    assert_eq!(replay_kept(&s, "runs/t/dqn-s0/replay.bin"), 360);
    // The teacher (the default mpc-forecast) acted all 360 steps of this short run, and
    // the report says the learners were taught.
    assert_eq!(replay_kept(&s, "runs/t/masked-dqn-s0/demos.bin"), 360);
    let report = std::fs::read_to_string(s.path("runs/t/report/report.md")).expect("report");
    assert!(report.contains("taught by mpc-forecast"), "{report}");

    // Resume to 480 steps: the checkpoint continues from 360.
    tiny(
        &s,
        "train --steps 480 --algos dqn --resume --eval-seeds 1 --run t --quiet",
    );
    assert_eq!(
        replay_kept(&s, "runs/t/dqn-s0/replay.bin"),
        480,
        "resume appends to the replay"
    );
    let curve = json_file(&s.path("runs/t/dqn-s0/train_curve.json"));
    let points = |greedy: bool| {
        let all = curve.as_array().expect("array").iter();
        all.filter(|p| p["greedy_eval"] == greedy)
            .collect::<Vec<_>>()
    };
    let days = points(false);
    assert_eq!(days.len(), 4, "4 days of 120 steps");
    // The periodic greedy evaluations on the held-out days are there too, each with its
    // difference to the tuned rule on the same starts.
    let probes = points(true);
    assert!(!probes.is_empty(), "{curve}");
    assert!(probes.iter().all(|p| p["vs_reference"].is_f64()), "{curve}");

    // eval re-evaluates the checkpoints; report rebuilds from the saved results.
    tiny(&s, "eval --run t --seeds 1");
    let out = hvacrl(&s.0, &["report", "--run", "t", "--json"]);
    let v = json(&out);
    assert!(v["claims"].as_array().is_some_and(|c| !c.is_empty()));
    let algos: Vec<&str> = v["overall"]
        .as_array()
        .expect("overall")
        .iter()
        .filter_map(|r| r["algo"].as_str())
        .collect();
    for a in ["off", "high", "tuned-rule", "dqn", "masked-dqn"] {
        assert!(algos.contains(&a), "overall lacks {a}: {algos:?}");
    }
    let row = &v["overall"][0];
    for k in ["reward", "mean_ppd", "energy_kwh"] {
        for f in ["mean", "std", "n"] {
            assert!(row[k][f].is_number(), "overall[0].{k}.{f}: {row}");
        }
    }
    // Each learner against the best baseline, paired on the 3 days x 1 start.
    let paired = v["paired"].as_array().expect("paired");
    assert!(
        paired.iter().any(|p| p["algo"] == "dqn" && p["pairs"] == 3),
        "{paired:?}"
    );
    let q = v["q_calibration"].as_array().expect("q calibration");
    assert!(
        q.iter()
            .any(|r| r["algo"] == "dqn" && r["mean_rel_error"].is_number()),
        "{q:?}"
    );

    // Runs combine into one report.
    let out = hvacrl(&s.0, &["report", "--run", "both", "--from", "t", "--json"]);
    assert_ok(&out);
    assert!(s.path("runs/both/report/report.md").exists());
    let out = hvacrl(
        &s.0,
        &["report", "--run", "both", "--from", "t,missing-run"],
    );
    assert_fails_naming(&out, &["missing-run"]);

    // Errors name what was wrong.
    let out = hvacrl(&s.0, &["report", "--run", "nothing-here"]);
    assert_fails_naming(&out, &["nothing-here"]);
    let out = hvacrl(&s.0, &["train", "--seeds", "5..2", "--run", "x"]);
    assert_fails_naming(&out, &["5..2"]);
    // A resume with a different network is refused.
    s.write("wide.toml", "[dqn]\nhidden = [32]\nlearning_starts = 120\n");
    let out = hvacrl(
        &s.0,
        &words("--config wide.toml train --steps 500 --algos dqn --resume --run t --quiet"),
    );
    assert_fails_naming(&out, &["cannot resume"]);
}

#[test]
fn folds_hold_out_every_day_once() {
    let s = tiny_scratch("folds");
    tiny(
        &s,
        "train --folds 3 --steps 240 --algos dqn --eval-seeds 1 --run f --quiet",
    );
    let eps = json_file(&s.path("runs/f/results/episodes.json"));
    let dqn: Vec<&serde_json::Value> = eps
        .as_array()
        .expect("array")
        .iter()
        .filter(|e| e["algo"] == "dqn")
        .collect();
    // 15 days, each held out by exactly one fold.
    let mut days: Vec<&str> = dqn.iter().filter_map(|e| e["day"].as_str()).collect();
    assert_eq!(days.len(), 15, "{dqn:?}");
    days.sort();
    days.dedup();
    assert_eq!(days.len(), 15);
    let mut folds: Vec<u64> = dqn.iter().filter_map(|e| e["fold"].as_u64()).collect();
    folds.dedup();
    assert_eq!(folds, [0, 1, 2]);
    for f in 0..3 {
        assert!(s
            .path(&format!("runs/f/fold-{f}/dqn-s0/checkpoint.safetensors"))
            .exists());
    }
    // Each fold's training curve stays its own (one curve per fold and seed).
    let curves = json_file(&s.path("runs/f/results/curves.json"));
    let mut curve_folds: Vec<u64> = curves
        .as_array()
        .expect("array")
        .iter()
        .filter_map(|c| c["fold"].as_u64())
        .collect();
    curve_folds.dedup();
    assert_eq!(curve_folds, [0, 1, 2]);
    let out = hvacrl(
        &s.0,
        &["train", "--folds", "3", "--workers", "2", "--run", "x"],
    );
    assert_fails_naming(&out, &["--folds"]);
}

#[test]
fn tune_rule_searches_the_grid_and_sweeps_lambda() {
    let s = tiny_scratch("tune");
    let out = tiny(&s, "tune-rule --lambdas 0,4,1000 --plot sweep.png --json");
    let v = json(&out);
    assert_eq!(v["candidates"], 2);
    assert_eq!(v["preset"], "hvac");
    let sweep = v["sweep"].as_array().expect("sweep");
    assert_eq!(sweep.len(), 3);
    // With energy a thousand times dearer than comfort, all-off is the best fixed policy.
    assert_eq!(sweep[2]["admissible"], false, "{}", sweep[2]);
    assert!(sweep[2]["off"].as_f64() > sweep[2]["high"].as_f64());
    assert!(s.path("sweep.png").exists());
    let out = hvacrl(&s.0, &["tune-rule", "--lambdas", "-1"]);
    assert_fails_naming(&out, &["-1"]);
}
