use crate::util::{hvacrl, json, stderr, stdout, Scratch};

#[test]
fn comfort_json_matches_iso_7730() {
    let s = Scratch::new("comfort");
    let v = json(&hvacrl(
        &s.0,
        &[
            "comfort", "--ta", "22", "--vr", "0.1", "--rh", "60", "--met", "1.2", "--clo", "0.5",
            "--json",
        ],
    ));
    // ISO 7730 Annex D, first row: PMV -0.75 (printed -0.8), PPD 16.9 %.
    assert!((v["pmv"].as_f64().unwrap() + 0.75).abs() < 0.01, "{v}");
    assert!((v["ppd"].as_f64().unwrap() - 16.9).abs() < 0.15, "{v}");
    let out = hvacrl(&s.0, &["comfort", "--ta", "25", "--rh", "150"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("rh"), "{}", stderr(&out));
}

#[test]
fn sim_runs_a_recorded_day_and_writes_csv_and_png() {
    let s = Scratch::new("sim");
    let v = json(&hvacrl(
        &s.0,
        &[
            "sim",
            "--day",
            "2021-08-12",
            "--policy",
            "record",
            "--json",
            "--out",
            "day.csv",
            "--plot",
            "day.png",
        ],
    ));
    assert_eq!(v["steps"], 120);
    let e = &v["energy_kwh"];
    let total = e["total"].as_f64().unwrap();
    let parts =
        e["fans"].as_f64().unwrap() + e["pump"].as_f64().unwrap() + e["plant"].as_f64().unwrap();
    assert!(total > 0.0 && (total - parts).abs() < 1e-9, "{v}");
    let ppd = v["mean_ppd"].as_f64().unwrap();
    assert!((0.0..100.0).contains(&ppd), "{v}");
    let csv = std::fs::read_to_string(s.path("day.csv")).unwrap();
    assert_eq!(csv.lines().count(), 121, "header + 120 steps");
    assert!(csv.starts_with("minute,reward,ppd_mean"));
    let png = std::fs::read(s.path("day.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}

#[test]
fn sim_is_deterministic_and_policies_differ() {
    let s = Scratch::new("det");
    let args = [
        "sim",
        "--day",
        "2021-08-10",
        "--policy",
        "random",
        "--seed",
        "3",
        "--json",
    ];
    let a = stdout(&hvacrl(&s.0, &args));
    let b = stdout(&hvacrl(&s.0, &args));
    assert_eq!(a, b);
    let off = json(&hvacrl(
        &s.0,
        &["sim", "--day", "2021-08-10", "--policy", "off", "--json"],
    ));
    let high = json(&hvacrl(
        &s.0,
        &["sim", "--day", "2021-08-10", "--policy", "high", "--json"],
    ));
    // With every FCU off the fans draw nothing, but the plant runs on the day's recorded
    // schedule (`plant.schedule = "record"`): the pump and the heat pump's loads outside
    // the seven zones remain, and cooling the zones costs more on top.
    assert_eq!(off["energy_kwh"]["fans"].as_f64().unwrap(), 0.0);
    assert!(off["energy_kwh"]["pump"].as_f64().unwrap() > 1.0);
    assert!(off["energy_kwh"]["plant"].as_f64().unwrap() > 1.0);
    let (off_kwh, high_kwh) = (
        off["energy_kwh"]["total"].as_f64().unwrap(),
        high["energy_kwh"]["total"].as_f64().unwrap(),
    );
    assert!(high_kwh > off_kwh + 5.0, "high {high_kwh} vs off {off_kwh}");
    // The metered heat pump of that day is reported beside the simulated one.
    assert!(off["metered_heat_pump_kwh"].as_f64().unwrap() > 10.0);
    assert!(
        high["mean_ppd"].as_f64().unwrap() < off["mean_ppd"].as_f64().unwrap(),
        "cooling a hot August day helps comfort"
    );
}

#[test]
fn sim_rejects_unknown_days_and_policies() {
    let s = Scratch::new("bad");
    let out = hvacrl(&s.0, &["sim", "--day", "2021-08-08"]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("2021-08-08") && err.contains("2021-08-09"),
        "lists the available days: {err}"
    );
    let out = hvacrl(&s.0, &["sim", "--policy", "smart"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("smart"));
    let out = hvacrl(&s.0, &["--data", "no/such/dir", "sim"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("no/such/dir"), "{}", stderr(&out));
}

#[test]
fn data_report_counts_what_was_filled_and_dropped() {
    let s = Scratch::new("report");
    let out = hvacrl(&s.0, &["data", "report", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        text.contains("P_sup error"),
        "non-numeric cells are counted by value"
    );
    let _: serde_json::Value = serde_json::from_str(&text).unwrap();
    let human = stdout(&hvacrl(&s.0, &["data", "report"]));
    assert!(human.contains("room_3"), "{human}");
}

#[test]
fn calibrate_saves_a_fit_that_later_commands_use() {
    let s = Scratch::new("calib");
    // A short fit: 2 iterations on 3 training days.
    let cfg = s.write(
        "quick.toml",
        "[calibration]\nmax_iterations = 2\n[episodes]\nexcluded_days = [\"2021-08-07\", \"2021-08-09\", \"2021-08-10\", \"2021-08-11\", \"2021-08-13\", \"2021-08-14\", \"2021-08-15\", \"2021-08-16\", \"2021-08-22\"]\n",
    );
    let v = json(&hvacrl(
        &s.0,
        &["--config", cfg.to_str().unwrap(), "calibrate", "--json"],
    ));
    let before = v["train_before"]["mean_rmse_c"].as_f64().unwrap();
    let after = v["train"]["mean_rmse_c"].as_f64().unwrap();
    assert!(after < before, "{before} -> {after}");
    assert!(v["heldout"]["mean_rmse_c"].as_f64().is_some());
    assert!(s.path("runs/calibration.toml").exists());
    let shown: toml::Table = stdout(&hvacrl(&s.0, &["config", "show"])).parse().unwrap();
    let fitted = v["fitted"]["beta"].as_array().unwrap();
    let used = shown["zones"]["beta"].as_array().unwrap();
    assert_eq!(fitted.len(), used.len());
    for (f, u) in fitted.iter().zip(used) {
        let (f, u) = (f.as_f64().unwrap(), u.as_float().unwrap());
        assert!(
            (f - u).abs() <= 1e-12 * f.abs(),
            "saved fit is used by default: beta {f} vs {u}"
        );
    }
}

/// A copy of the shipped record in `dir`, with `history/room_1.csv.gz` replaced by the raw
/// export (rows of 24, 28 and 29 fields after 2021-08-13).
fn record_copy_with_raw_room_1(dir: &std::path::Path) {
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/building-2021-08");
    for sub in ["history", "weather", "occupancy", "topology"] {
        let to = dir.join(sub);
        std::fs::create_dir_all(&to).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
    std::fs::copy(
        src.join("history-raw/room_1.csv.gz"),
        dir.join("history/room_1.csv.gz"),
    )
    .unwrap();
}

#[test]
fn a_users_record_with_bad_rows_is_reported_or_refused() {
    let s = Scratch::new("userdata");
    record_copy_with_raw_room_1(&s.path("rec"));
    let out = hvacrl(&s.0, &["--data", "rec", "data", "report", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    let text = v.to_string();
    assert!(
        text.contains("14400"),
        "the 14,400 rows with 28 or 29 fields are counted as dropped: {text:.2000}"
    );

    let out = hvacrl(&s.0, &["--data", "rec", "data", "report", "--strict"]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("room_1.csv.gz") && err.contains("7202") && err.contains("28"),
        "names file, line and field count: {err}"
    );

    std::fs::remove_file(s.path("rec/history/pump_1.csv.gz")).unwrap();
    let out = hvacrl(&s.0, &["--data", "rec", "sim"]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("pump_1.csv"),
        "names the missing file: {}",
        stderr(&out)
    );
}

#[test]
fn bench_sim_reports_throughput_and_shares() {
    let s = Scratch::new("bench");
    let v = json(&hvacrl(
        &s.0,
        &["bench", "sim", "--episodes", "1", "--json"],
    ));
    for r in v.as_array().unwrap() {
        assert_eq!(r["control_steps"], 120);
        assert!(r["control_steps_per_s"].as_f64().unwrap() > 0.0);
        let shares: f64 = ["share_hydraulics", "share_comfort", "share_zones_and_water"]
            .iter()
            .map(|k| r[*k].as_f64().unwrap())
            .sum();
        assert!((shares - 1.0).abs() < 1e-9, "{r}");
    }
    let out = hvacrl(&s.0, &["bench", "sim", "--episodes", "0"]);
    assert!(!out.status.success(), "zero episodes is refused");
}
