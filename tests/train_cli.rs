//! `hvacrl train`, `eval`, `report` end to end on a tiny schedule and network.

use crate::util::{hvacrl, stderr, stdout, Scratch};

/// A schedule small enough for a test: 16-16 hidden layers, updates every 40 steps.
const TINY: &str = "[dqn]\nhidden = [16, 16]\nlearning_starts = 120\ntrain_freq = 40\ngradient_steps = 4\nbuffer_size = 2000\nbatch_size = 16\n";

#[test]
fn train_evaluates_reports_and_resumes() {
    let s = Scratch::new("train");
    s.write("tiny.toml", TINY);
    let out = hvacrl(
        &s.0,
        &[
            "--config",
            "tiny.toml",
            "train",
            "--steps",
            "360",
            "--algos",
            "masked-dqn,dqn,masked-a2c",
            "--eval-seeds",
            "1",
            "--run",
            "t",
            "--quiet",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    for algo in [
        "masked-dqn",
        "dqn",
        "full-random",
        "masked-random",
        "record",
        "rule",
    ] {
        assert!(text.contains(algo), "table lacks {algo}:\n{text}");
    }
    assert!(text.contains("paper −39 %"), "claims missing:\n{text}");
    for f in [
        "t/masked-dqn-s0/checkpoint.safetensors",
        "t/masked-a2c-s0/checkpoint.safetensors",
        "t/dqn-s0/replay.bin",
        "t/results/episodes.json",
        "t/report/report.md",
        "t/report/overall.csv",
        "t/report/training_curves.png",
        "t/report/pareto.png",
    ] {
        assert!(s.path("runs").join(f).exists(), "{f} was not written");
    }
    // Each evaluated algorithm has 3 held-out days × 1 seed.
    let eps: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(s.path("runs/t/results/episodes.json")).expect("episodes"),
    )
    .expect("json");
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

    // The replay file the run left is sound.
    let out = hvacrl(
        &s.0,
        &["replay", "check", "runs/t/dqn-s0/replay.bin", "--json"],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("json");
    assert_eq!(v["kept"], 360);

    // Resume to 480 steps: the checkpoint continues from 360.
    let out = hvacrl(
        &s.0,
        &[
            "--config",
            "tiny.toml",
            "train",
            "--steps",
            "480",
            "--algos",
            "dqn",
            "--resume",
            "--eval-seeds",
            "1",
            "--run",
            "t",
            "--quiet",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let out = hvacrl(
        &s.0,
        &["replay", "check", "runs/t/dqn-s0/replay.bin", "--json"],
    );
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("json");
    assert_eq!(v["kept"], 480, "resume appends to the replay");
    let curve: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(s.path("runs/t/dqn-s0/train_curve.json")).expect("curve"),
    )
    .expect("json");
    assert_eq!(
        curve.as_array().map(|a| a.len()),
        Some(4),
        "4 days of 120 steps"
    );

    // eval re-evaluates the checkpoints; report rebuilds from the saved results.
    let out = hvacrl(
        &s.0,
        &[
            "--config",
            "tiny.toml",
            "eval",
            "--run",
            "t",
            "--seeds",
            "1",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let out = hvacrl(&s.0, &["report", "--run", "t", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("json");
    assert!(v["claims"].as_array().is_some_and(|c| !c.is_empty()));

    // Runs combine into one report.
    let out = hvacrl(&s.0, &["report", "--run", "both", "--from", "t", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(s.path("runs/both/report/report.md").exists());
    let out = hvacrl(
        &s.0,
        &["report", "--run", "both", "--from", "t,missing-run"],
    );
    assert!(!out.status.success());
    assert!(stderr(&out).contains("missing-run"), "{}", stderr(&out));

    // Errors name what was wrong.
    let out = hvacrl(&s.0, &["report", "--run", "nothing-here"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("nothing-here"), "{}", stderr(&out));
    let out = hvacrl(&s.0, &["train", "--seeds", "5..2", "--run", "x"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("5..2"), "{}", stderr(&out));
    // A resume with a different network is refused.
    s.write("wide.toml", "[dqn]\nhidden = [32]\nlearning_starts = 120\n");
    let out = hvacrl(
        &s.0,
        &[
            "--config",
            "wide.toml",
            "train",
            "--steps",
            "500",
            "--algos",
            "dqn",
            "--resume",
            "--run",
            "t",
            "--quiet",
        ],
    );
    assert!(!out.status.success());
    assert!(stderr(&out).contains("cannot resume"), "{}", stderr(&out));
}
