use std::io::Write;
use std::process::{Command, Stdio};

use crate::util::{hvacrl, stderr, stdout, Scratch};

#[test]
fn labels_build_writes_the_fine_tuning_dataset() {
    let s = Scratch::new("labels");
    let out = hvacrl(&s.0, &["labels", "build", "--out", "ds", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    // Each top-level key once (a JSON object with a repeated key parses, keeping one of
    // them); the pretty printer indents the top level by two spaces.
    assert_eq!(text.matches("\n  \"samples\":").count(), 1, "{text}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["samples"], 1800);
    let mean = v["mean_remaining_share"].as_f64().unwrap();
    let (lo, hi) = (
        v["min_remaining_share"].as_f64().unwrap(),
        v["max_remaining_share"].as_f64().unwrap(),
    );
    assert!(lo <= mean && mean <= hi && hi <= 1.0, "{v}");
    assert!(v["logged_action_in_set"].as_f64().unwrap() > 0.0);
    for f in [
        "train.jsonl",
        "val.jsonl",
        "test.jsonl",
        "dataset_info.json",
        "labels.bin",
    ] {
        assert!(s.path(&format!("ds/{f}")).exists(), "{f}");
    }
    let first = std::fs::read_to_string(s.path("ds/train.jsonl")).unwrap();
    let row: serde_json::Value = serde_json::from_str(first.lines().next().unwrap()).unwrap();
    for key in ["instruction", "input", "output"] {
        assert!(row[key].is_string(), "Alpaca field {key}: {row}");
    }
    // The target parses back with `hvacrl mask parse`.
    let parsed = parse(&s, row["output"].as_str().unwrap());
    assert!(parsed.status.success(), "{}", stderr(&parsed));
}

fn parse(s: &Scratch, input: &str) -> std::process::Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_hvacrl"))
        .args(["mask", "parse", "--json"])
        .current_dir(&s.0)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

#[test]
fn mask_parse_prints_sets_or_names_the_error() {
    let s = Scratch::new("maskparse");
    let good = r#"{"analysis": "Zones 2 and 6 are occupied and warm.", "recommendations": {"FCU_1": [0], "FCU_2": [2, 3], "FCU_3": [0, 1], "FCU_4": [1, 2, 3], "FCU_5": [0], "FCU_6": [3], "FCU_7": [0, 1]}}"#;
    let out = parse(&s, good);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert_eq!(v["sets"][3], serde_json::json!([1, 2, 3]));
    assert_eq!(v["analysis"], "Zones 2 and 6 are occupied and warm.");
    let bad = good.replace("\"FCU_6\": [3]", "\"FCU_6\": [4]");
    let out = parse(&s, &bad);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains("FCU_6") && err.contains('4'), "{err}");
    let out = parse(&s, &good[..good.len() - 3]);
    assert!(!out.status.success());
}

#[test]
fn labels_grid_measures_every_rule() {
    let s = Scratch::new("grid");
    let out = hvacrl(&s.0, &["labels", "grid", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("json");
    let rows = v.as_array().expect("rows");
    assert_eq!(rows.len(), 16);
    let share = |r: &serde_json::Value| r["train"]["mean_remaining_share"].as_f64().expect("share");
    // "Seen once" keeps at least what a 5 % threshold keeps, k = 100 at least what k = 50 does.
    for r in rows {
        assert!((0.0..=1.0).contains(&share(r)), "{r}");
        if r["tau"] == 0.0 {
            let strict = rows
                .iter()
                .find(|o| {
                    o["features"] == r["features"]
                        && o["k"] == r["k"]
                        && o["stay_put"] == r["stay_put"]
                        && o["tau"] == 0.05
                })
                .expect("pair");
            assert!(share(r) >= share(strict), "{r} vs {strict}");
        }
    }
}
