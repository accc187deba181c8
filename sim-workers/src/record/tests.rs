use std::path::PathBuf;
use std::sync::OnceLock;

use super::*;

/// The error of `result`, asserted to match `pattern` (its message shows where not).
macro_rules! err_matching {
    ($result:expr, $pattern:pat) => {{
        let err = $result.unwrap_err();
        assert!(matches!(err, $pattern), "{err}");
        err
    }};
}

/// The embedded record, loaded once for all tests.
fn rec() -> &'static Record {
    static R: OnceLock<Record> = OnceLock::new();
    R.get_or_init(|| Record::load(&DataSource::Embedded).expect("embedded record loads"))
}

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/building-2021-08")
}

/// `got` within `tol` of the README's `readme`, or both absent.
fn assert_as_readme(what: &str, got: Option<f64>, readme: Option<f64>, tol: f64) {
    match (readme, got) {
        (Some(want), Some(got)) => assert!((got - want).abs() <= tol, "{what} {got} vs {want}"),
        (None, None) => {}
        (w, g) => panic!("{what} {g:?} vs README {w:?}"),
    }
}

fn d(s: &str) -> Date {
    s.parse().unwrap()
}

/// A fresh empty directory under the system temp dir.
fn temp_dir(tag: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!(
        "hvacrl-record-test-{tag}-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}

fn gz(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

const ROOM_HEADER: &str = "date,time,FCU_temp_setpoint,FCU_onoff_setpoint,FCU_fan_setpoint,FCU_temp_feedback,FCU_mode_setpoint,FCU_temp_setpoint_feedback,FCU_onoff_feedback,FCU_lock_feedback,FCU_fan_feedback,FCU_mode_feedback,supply_pressure,return_pressure,waterflow,supply_temp,return_temp,occupant_num,occupant_transform,room_temp1,room_RH1,room_temp2,room_RH2,differential_pressure";

/// A 24-field room row with the given date, time, supply_pressure cell and room_temp1.
fn room_row(date: &str, time: &str, p_sup: &str, t1: &str) -> String {
    format!("{date},{time},,,,,,25.0,1.0,0.0,2.0,1.0,{p_sup},,1.5,7.0,12.0,2.0,0.0,{t1},50.0,26.0,50.0,-1.0")
}

// ---------------------------------------------------------------- dates and weather

#[test]
fn dates_parse_in_both_forms() {
    let a = Date::parse("2021-08-10").unwrap();
    assert_eq!(
        a,
        Date {
            year: 2021,
            month: 8,
            day: 10
        }
    );
    assert_eq!(Date::parse("2021/8/7"), Date::new(2021, 8, 7));
    assert_eq!(Date::parse("2021/08/11"), Date::new(2021, 8, 11));
    assert_eq!(Date::parse(" 2021-8-7 "), Date::new(2021, 8, 7));
    assert_eq!(Date::parse("2021/8/7").unwrap().to_string(), "2021-08-07");
    for bad in [
        "",
        "2021",
        "2021/13/1",
        "2021-02-29",
        "21/8/7",
        "2021/8-7",
        "2021/8/7/1",
        "x",
        "2021/008/07",
    ] {
        assert!(Date::parse(bad).is_none(), "{bad:?} must not parse");
    }
    assert_eq!(Date::parse("2020-02-29").unwrap().day_of_year(), 60);
    let err = "2021/8/32".parse::<Date>().unwrap_err();
    assert!(err.to_string().contains("`2021/8/32`"), "{err}");
    assert!(err.to_string().contains("YYYY-MM-DD"), "{err}");
    assert_eq!(d("2021-08-07").day_of_year(), 219);
    assert_eq!(d("2021-08-07").iso_weekday(), 6); // Saturday
    assert_eq!(d("2021-08-09").iso_weekday(), 1); // Monday
    assert!(d("2021-08-22").is_weekend());
    assert_eq!(parse_time_of_day("0:00"), Some(0));
    assert_eq!(parse_time_of_day("09:00"), Some(540));
    assert_eq!(parse_time_of_day("23:59"), Some(1439));
    for bad in ["24:00", "9:0", "9:60", "", ":00", "a:00"] {
        assert_eq!(parse_time_of_day(bad), None, "{bad:?}");
    }
}

#[test]
fn weather_hour_5241_is_2021_08_07_0900() {
    let w = rec().weather();
    assert_eq!(w.hours(), 8760);
    let doy = d("2021-08-07").day_of_year();
    assert_eq!(Weather::hour_index(doy, 9 * 60), 5241);
    // The file's row HOUR=5241: 25.36000061, 554.0900269, 57.34999847.
    let p = w.at(doy, 540);
    assert!((p.dry_bulb_c - 25.36).abs() < 1e-4, "{p:?}");
    assert!((p.global_horizontal_w_m2 - 554.09).abs() < 1e-2, "{p:?}");
    assert!((p.diffuse_horizontal_w_m2 - 57.35).abs() < 1e-2, "{p:?}");
    assert_eq!(w.hour(5241), p);
    // 09:30: halfway to hour 5242 (25.97).
    let h = w.at(doy, 570);
    assert!((h.dry_bulb_c - 0.5 * (25.36 + 25.97)).abs() < 1e-3, "{h:?}");
    // Through the record: record day 0 is 2021-08-07.
    assert_eq!(rec().weather_at(0, 540), p);
    // Year wrap: Dec 31 23:30 lies between hour 8759 and hour 0.
    let e = w.at(365, 23 * 60 + 30);
    let (a, b) = (w.hour(8759).dry_bulb_c, w.hour(0).dry_bulb_c);
    assert!((e.dry_bulb_c - 0.5 * (a + b)).abs() < 1e-3);
}

// ---------------------------------------------------------------- the embedded record

#[test]
fn embedded_record_has_the_fifteen_days() {
    let r = rec();
    let mut want = vec![d("2021-08-07")];
    want.extend((9..=22).map(|k| Date::new(2021, 8, k).unwrap()));
    assert_eq!(r.days(), &want[..]);
    // Room 3 lacks 2021-08-14.
    let d14 = r.day_index(d("2021-08-14")).unwrap();
    assert_eq!(r.room_table(2).days().len(), 14);
    assert!(r.room_table(2).day_index(d("2021-08-14")).is_none());
    assert_eq!(r.quality().zones[2].days_absent, vec![d("2021-08-14")]);
    assert!((0..MINUTES_PER_DAY).all(|m| r.room_air_temp_c(d14, 2, m).is_none()));
    assert!(r.room_air_temp_c(d14, 1, 600).is_some());
    for z in [0, 1, 3, 4, 5, 6] {
        assert_eq!(r.room_table(z).days().len(), 15);
    }
    let q = r.quality();
    for (z, f) in q.files.iter().take(ZONES).enumerate() {
        assert!(f.file.ends_with(ROOM_FILES[z]));
        let rows = if z == 2 { 20_160 } else { 21_600 };
        assert_eq!(
            (f.data_lines, f.rows_used, f.dropped.total()),
            (rows, rows, 0)
        );
        assert_eq!(f.missing_minutes, 0);
    }
    // Mixed date and time forms occur and are all read.
    let r1 = q.file("history/room_1.csv.gz").unwrap();
    let forms: Vec<&str> = r1.date_formats.iter().map(|f| f.format.as_str()).collect();
    assert!(
        forms.contains(&"YYYY/M/D") && forms.contains(&"YYYY/MM/DD"),
        "{forms:?}"
    );
    let tforms: Vec<&str> = r1.time_formats.iter().map(|f| f.format.as_str()).collect();
    assert_eq!(tforms, ["H:MM", "HH:MM"]);
}

#[test]
fn readme_facts_remeasured_over_working_hours() {
    let r = rec();
    let occ_readme = [
        Some(0.40),
        Some(0.91),
        None,
        Some(1.98),
        Some(0.82),
        Some(2.03),
        Some(0.79),
    ];
    let off_readme = [
        Some(0.86),
        Some(0.40),
        None,
        Some(0.54),
        Some(0.54),
        Some(0.39),
        Some(0.81),
    ];
    for z in 0..ZONES {
        let (mut n, mut sum, mut known, mut off, mut total, mut occ_missing) = (0, 0.0, 0, 0, 0, 0);
        for day in 0..r.days().len() {
            for m in WORK_START_MINUTE..WORK_END_MINUTE {
                if r.room_table(z).day_index(r.days()[day]).is_none() {
                    continue;
                }
                total += 1;
                match r.occupancy_measured(day, z, m) {
                    Some(v) => {
                        n += 1;
                        sum += v;
                    }
                    None => occ_missing += 1,
                }
                if let Some(l) = r.fan_level(day, z, m) {
                    known += 1;
                    off += usize::from(l == 0);
                }
            }
        }
        let mean = (n > 0).then(|| sum / n as f64);
        let share = (known > 0).then(|| off as f64 / known as f64);
        let what = |name: &str| format!("zone {}: {name}", z + 1);
        assert_as_readme(&what("occupancy"), mean, occ_readme[z], 0.02);
        assert_as_readme(&what("off share"), share, off_readme[z], 0.01);
        // The report states the same figures.
        let zq = &r.quality().zones[z];
        assert_eq!(zq.occupancy_mean_measured, mean);
        assert_eq!(zq.fcu_off_share, share);
        // Room 4's occupancy is missing about 11 % of working hours.
        if z == 3 {
            let miss = occ_missing as f64 / total as f64;
            assert!(
                (miss - 0.11).abs() < 0.01,
                "room 4 occupancy missing {miss}"
            );
        }
    }
    // Room 7's room_temp1 is missing 53 % of working hours (README) — and so is room_temp2.
    let z7 = &r.quality().zones[6];
    let miss = z7.air_temp_missing as f64 / z7.working_minutes as f64;
    assert!((miss - 0.533).abs() < 0.01, "{miss}");
}

#[test]
fn room_3_lacks_occupancy_and_fan_feedback_and_says_so() {
    let r = rec();
    for day in 0..r.days().len() {
        for m in (0..MINUTES_PER_DAY).step_by(7) {
            assert_eq!(r.fan_level(day, 2, m), None);
            assert_eq!(r.occupancy_measured(day, 2, m), None);
            assert_eq!(r.occupancy_source(day, 2, m), OccupancySource::Profile);
            assert_eq!(r.occupancy(day, 2, m), f64::from(r.occupancy_profile(2)[m]));
        }
    }
    let notes = r.quality().notes.join("\n");
    assert!(notes.contains("zone 3: no occupancy measured"), "{notes}");
    assert!(notes.contains("zone 3: no FCU feedback"), "{notes}");
    let z3 = &r.quality().zones[2];
    assert_eq!(z3.occupancy_all_day.measured, 0);
    assert_eq!(z3.occupancy_all_day.profile, 15 * MINUTES_PER_DAY);
}

#[test]
fn occupancy_and_outdoor_temperature_are_always_defined_and_counted() {
    let r = rec();
    let nd = r.days().len();
    let mut counted = [0usize; 3];
    for z in 0..ZONES {
        let zq = &r.quality().zones[z];
        let f = zq.occupancy_all_day;
        assert_eq!(
            f.measured + f.same_minute_other_day + f.profile,
            nd * MINUTES_PER_DAY
        );
        for day in 0..nd {
            for m in 0..MINUTES_PER_DAY {
                let v = r.occupancy(day, z, m);
                assert!(v.is_finite() && v >= 0.0);
                match r.occupancy_source(day, z, m) {
                    OccupancySource::Measured => {
                        counted[0] += 1;
                        assert_eq!(r.occupancy_measured(day, z, m), Some(v));
                    }
                    OccupancySource::SameMinuteOtherDay(e) => {
                        counted[1] += 1;
                        assert_ne!(e, day);
                        assert_eq!(r.occupancy_measured(e, z, m), Some(v));
                        assert_eq!(r.occupancy_measured(day, z, m), None);
                    }
                    OccupancySource::Profile => counted[2] += 1,
                }
            }
        }
    }
    let tot = |f: fn(&OccupancyFill) -> usize| -> usize {
        r.quality()
            .zones
            .iter()
            .map(|z| f(&z.occupancy_all_day))
            .sum()
    };
    assert_eq!(
        counted,
        [
            tot(|f| f.measured),
            tot(|f| f.same_minute_other_day),
            tot(|f| f.profile)
        ]
    );
    // Room 4 (zone index 3): 2021-08-22 (Sunday) working hours filled from 2021-08-21 (Saturday).
    let d22 = r.day_index(d("2021-08-22")).unwrap();
    let d21 = r.day_index(d("2021-08-21")).unwrap();
    assert_eq!(
        r.occupancy_source(d22, 3, 600),
        OccupancySource::SameMinuteOtherDay(d21)
    );
    assert!(
        r.quality().zones[3]
            .occupancy_working_hours
            .same_minute_other_day
            > 900
    );

    // Outdoor temperature: 2021-08-07 00:00..00:14 missing in pump_1, held from 00:15.
    let o = r.quality().outdoor_temp;
    assert_eq!(
        o.measured + o.interpolated + o.held + o.weather,
        nd * MINUTES_PER_DAY
    );
    assert_eq!((o.held, o.interpolated, o.weather), (15, 0, 0));
    assert_eq!(r.outdoor_source(0, 0), OutdoorSource::Held);
    assert_eq!(r.outdoor_temp_c(0, 0), r.outdoor_temp_c(0, 15));
    assert_eq!(r.outdoor_source(0, 15), OutdoorSource::Measured);
    for day in 0..nd {
        for m in 0..MINUTES_PER_DAY {
            let t = r.outdoor_temp_c(day, m);
            assert!((15.0..45.0).contains(&t), "{t}");
        }
    }
}

#[test]
fn initial_temperatures_at_nine() {
    let r = rec();
    let q = r.quality();
    let total: usize = q.initial_temp_rules.iter().map(|(_, n)| n).sum();
    assert_eq!(total, r.days().len() * ZONES);
    for day in 0..r.days().len() {
        let t = r.initial_zone_temps_c(day);
        let s = r.initial_zone_temp_sources(day);
        for z in 0..ZONES {
            assert!((15.0..40.0).contains(&t[z]), "{t:?}");
            if s[z] == InitialTempSource::Sensor {
                assert_eq!(Some(t[z]), r.room_air_temp_c(day, z, WORK_START_MINUTE));
            }
        }
    }
    // Room 7 has no air sensor on 2021-08-07..15 and room 3 no rows on 2021-08-14.
    let d7 = r.day_index(d("2021-08-07")).unwrap();
    assert_ne!(
        r.initial_zone_temp_sources(d7)[6],
        InitialTempSource::Sensor
    );
    let d14 = r.day_index(d("2021-08-14")).unwrap();
    assert_ne!(
        r.initial_zone_temp_sources(d14)[2],
        InitialTempSource::Sensor
    );
    assert_eq!(
        q.initial_temp_fills.len(),
        total - q.initial_temp_rules[0].1
    );
}

#[test]
fn non_numeric_cells_are_counted_by_string() {
    let q = rec().quality();
    let r1 = q.file("history/room_1.csv.gz").unwrap();
    assert_eq!(
        r1.non_numeric_count("supply_pressure", "P_sup error"),
        19_865
    );
    assert_eq!(
        r1.non_numeric_count("return_pressure", "P_re error"),
        19_873
    );
    assert_eq!(r1.non_numeric_count("differential_pressure", "dp_error"), 9);
    let r7 = q.file("history/room_7.csv.gz").unwrap();
    assert_eq!(
        r7.non_numeric_count("supply_pressure", "P_sup error"),
        10_022
    );
    let r5 = q.file("history/room_5.csv.gz").unwrap();
    assert_eq!(r5.non_numeric_count("supply_temp", "tw_sup error"), 2_898);
    let p = q.file("history/pump_1.csv.gz").unwrap();
    assert_eq!(p.non_numeric_count("pump_onoff_feedback", "None"), 1);
    // Room 6's return_temp (74..86) is all implausible for a water temperature.
    let r6 = q.file("history/room_6.csv.gz").unwrap();
    let c = r6.column("return_temp").unwrap();
    assert_eq!((c.values, c.implausible), (0, 21_588));
    assert!(rec().room_return_water_temp_c(0, 5, 600).is_none());
    // Text and JSON forms carry them.
    let text = q.to_string();
    assert!(text.contains("`P_sup error` ×19865"), "{text}");
    let json = q.to_json();
    assert!(json.contains("\"P_sup error\""));
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["days"].as_array().unwrap().len(), 15);
}

#[test]
fn heat_pump_dates_repaired_from_position_and_counted() {
    let r = rec();
    let hp = r.quality().file("history/heatpump_1.csv.gz").unwrap();
    let rep = hp.date_repair.as_ref().unwrap();
    assert!(rep.applied, "{}", rep.reason);
    assert_eq!(
        (rep.empty_or_bad_date_rows, rep.relabelled_rows),
        (5_760, 1_440)
    );
    assert_eq!(rep.blocks[0].stated, "2021-08-17");
    assert_eq!(rep.blocks[0].assigned, d("2021-08-18"));
    assert_eq!(rep.blocks[0].first_line, 14_402);
    assert_eq!(hp.dropped.total(), 0);
    assert_eq!(hp.days.len(), 15);
    // The plant is off on Sundays: the supply water drifts to ambient (~27 °C) on
    // 2021-08-15 and on the repaired 2021-08-22, and is chilled (~9 °C) on weekdays.
    let mean = |day: usize| {
        let v: Vec<f64> = (WORK_START_MINUTE..WORK_END_MINUTE)
            .filter_map(|m| r.supply_water_temp_c(day, m))
            .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let i = |s: &str| r.day_index(d(s)).unwrap();
    assert!(mean(i("2021-08-15")) > 20.0);
    assert!(mean(i("2021-08-22")) > 20.0);
    assert!(mean(i("2021-08-19")) < 12.0);
    assert!(mean(i("2021-08-18")) < 12.0);
}

#[test]
fn strict_policy_fails_on_the_heat_pump_empty_date() {
    let bytes = DataSource::Embedded.read(HEATPUMP_FILE).unwrap();
    let days = rec().days().to_vec();
    let err = load_minute_csv(
        "heatpump_1.csv.gz",
        &bytes,
        &HEATPUMP_SPEC,
        BadRowPolicy::Error,
        Some(DateRepair { days: &days }),
    )
    .unwrap_err();
    match &err {
        RecordError::BadDate {
            file,
            line,
            column,
            value,
        } => assert_eq!(
            (file.as_str(), *line, *column, value.as_str()),
            ("heatpump_1.csv.gz", 15_842, 1, "")
        ),
        e => panic!("{e}"),
    }
    assert!(err.to_string().contains("line 15842, column 1"), "{err}");
    // Without the repair, DropAndCount drops and counts them.
    let (_, q) = load_minute_csv(
        "hp",
        &bytes,
        &HEATPUMP_SPEC,
        BadRowPolicy::DropAndCount,
        None,
    )
    .unwrap();
    assert_eq!(
        (q.dropped.bad_date, q.dropped.duplicate_minute),
        (5_760, 1_440)
    );
    assert_eq!(q.dropped.bad_date_values[0].value, "");
    assert_eq!(q.days.len(), 10);
}

#[test]
fn unknown_day_lists_the_available_days() {
    let err = rec().day_index(d("2021-08-08")).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, RecordError::UnknownDay { .. }));
    assert!(msg.contains("unknown day 2021-08-08"), "{msg}");
    assert!(msg.contains("2021-08-07, 2021-08-09"), "{msg}");
    assert!(msg.contains("2021-08-22"), "{msg}");
    assert!(msg.contains("15 days"), "{msg}");
}

#[test]
fn accessors_cover_the_plant() {
    let r = rec();
    let day = r.day_index(d("2021-08-10")).unwrap();
    let m = 600;
    assert!(r.pump_power_kw(day, m).is_some());
    assert!(r.pump_freq_hz(day, m).is_some());
    assert!(r.pump_on(day, m).is_some());
    assert!(r.supply_water_temp_c(day, m).is_some());
    assert!(r.room_water_flow(day, 1, m).is_some());
    assert!(r.room_rh_pct(day, 1, m).is_some());
    // The first 15 minutes of the record are empty in pump_1.
    assert_eq!(r.pump_power_kw(0, 0), None);
    // Air temperature: mean of the two sensors where both are present.
    let t = r.room_table(0);
    let (c1, c2) = (
        t.column_index("room_temp1").unwrap(),
        t.column_index("room_temp2").unwrap(),
    );
    let td = t.day_index(r.days()[day]).unwrap();
    let (a, b) = (t.value(c1, td, m).unwrap(), t.value(c2, td, m).unwrap());
    let got = r.room_air_temp_c(day, 0, m).unwrap();
    assert!((got - 0.5 * (a + b)).abs() < 1e-4);
}

// ---------------------------------------------------------------- bad input

#[test]
fn wrong_field_count_is_an_error_with_the_line_or_counted() {
    let mut csv = format!("{ROOM_HEADER}\n");
    csv += &room_row("2021/8/7", "0:00", "1.0", "26.0");
    csv += "\n";
    csv += &room_row("2021/8/7", "0:01", "1.0", "26.0");
    csv += ",extra\n"; // line 3: 25 fields
    csv += "\n"; // line 4: blank
    csv += "2021/8/7,0:02,1\n"; // line 5: 3 fields
    let err = load_room_csv("hand.csv", csv.as_bytes(), BadRowPolicy::Error).unwrap_err();
    match err {
        RecordError::FieldCount {
            ref file,
            line,
            expected,
            found,
        } => assert_eq!(
            (file.as_str(), line, expected, found),
            ("hand.csv", 3, 24, 25)
        ),
        ref e => panic!("{e}"),
    }
    assert!(
        err.to_string()
            .starts_with("hand.csv: line 3: expected 24 fields"),
        "{err}"
    );
    let (t, q) = load_room_csv("hand.csv", csv.as_bytes(), BadRowPolicy::DropAndCount).unwrap();
    assert_eq!((q.data_lines, q.rows_used, q.blank_lines), (3, 1, 1));
    assert_eq!(q.dropped.wrong_field_count, 2);
    assert_eq!(
        q.dropped.field_counts_found,
        vec![
            FieldCountRows { fields: 3, rows: 1 },
            FieldCountRows {
                fields: 25,
                rows: 1
            }
        ]
    );
    assert_eq!(q.missing_minutes, 1439);
    assert_eq!(t.days(), &[d("2021-08-07")]);
}

#[test]
fn bad_dates_times_duplicates_and_order() {
    let rows = [
        room_row("2021/8/7", "0:00", "1", "26"),    // line 2
        room_row("2021-08-07", "0:02", "1", "26"),  // line 3
        room_row("2021/8/7", "0:01", "1", "26"),    // line 4: out of order (kept)
        room_row("2021/08/07", "00:02", "1", "27"), // line 5: duplicate of line 3
        room_row("07.08.2021", "0:03", "1", "26"),  // line 6: bad date
        room_row("2021/8/7", "25:00", "1", "26"),   // line 7: bad time
    ];
    let csv = format!("{ROOM_HEADER}\n{}\n", rows.join("\n"));
    let err = err_matching!(
        load_room_csv("x.csv", csv.as_bytes(), BadRowPolicy::Error),
        RecordError::BadDate {
            line: 6,
            column: 1,
            ..
        }
    );
    assert!(
        err.to_string()
            .contains("x.csv: line 6, column 1: bad date `07.08.2021`"),
        "{err}"
    );
    let (t, q) = load_room_csv("x.csv", csv.as_bytes(), BadRowPolicy::DropAndCount).unwrap();
    assert_eq!(q.rows_used, 3);
    assert_eq!(q.out_of_order_kept, 1);
    assert_eq!(
        (
            q.dropped.bad_date,
            q.dropped.bad_time,
            q.dropped.duplicate_minute
        ),
        (1, 1, 1)
    );
    assert_eq!(q.dropped.bad_date_values[0].value, "07.08.2021");
    assert_eq!(q.dropped.bad_time_values[0].value, "25:00");
    let c = t.column_index("room_temp1").unwrap();
    assert_eq!(
        t.value(c, 0, 2),
        Some(26.0),
        "the first row of a minute wins"
    );
    assert_eq!(t.value(c, 0, 1), Some(26.0));
    assert!(
        q.examples.iter().any(|e| e.contains("line 5: duplicate")),
        "{:?}",
        q.examples
    );

    // Strict: the duplicate and the out-of-order row are errors naming both lines.
    let csv2 = format!("{ROOM_HEADER}\n{}\n{}\n", rows[0], rows[0]);
    err_matching!(
        load_room_csv("y.csv", csv2.as_bytes(), BadRowPolicy::Error),
        RecordError::DuplicateMinute {
            line: 3,
            first_line: 2,
            ..
        }
    );
    let csv3 = format!("{ROOM_HEADER}\n{}\n{}\n", rows[1], rows[2]);
    err_matching!(
        load_room_csv("z.csv", csv3.as_bytes(), BadRowPolicy::Error),
        RecordError::OutOfOrder { line: 3, .. }
    );
    let csv4 = format!("{ROOM_HEADER}\n{}\n", rows[5]);
    err_matching!(
        load_room_csv("w.csv", csv4.as_bytes(), BadRowPolicy::Error),
        RecordError::BadTime {
            line: 2,
            column: 2,
            ..
        }
    );
}

#[test]
fn non_numeric_and_implausible_cells_are_counted_not_fatal() {
    let rows = [
        room_row("2021/8/7", "9:00", "P_sup error", "26.5"),
        room_row("2021/8/7", "9:01", "P_sup error", "abc"),
        room_row("2021/8/7", "9:02", "NaN", "99.0"),
        room_row("2021/8/7", "9:03", "", "inf"),
    ];
    let csv = format!("{ROOM_HEADER}\n{}\n", rows.join("\n"));
    for policy in [BadRowPolicy::Error, BadRowPolicy::DropAndCount] {
        let (t, q) = load_room_csv("n.csv", csv.as_bytes(), policy).unwrap();
        let sp = q.column("supply_pressure").unwrap();
        assert_eq!((sp.non_numeric, sp.empty, sp.values), (3, 1, 0));
        assert_eq!(q.non_numeric_count("supply_pressure", "P_sup error"), 2);
        assert_eq!(q.non_numeric_count("supply_pressure", "NaN"), 1);
        assert_eq!(sp.column, 13);
        let t1 = q.column("room_temp1").unwrap();
        assert_eq!((t1.values, t1.non_numeric, t1.implausible), (1, 2, 1));
        assert_eq!(t1.implausible_max, Some(99.0));
        assert_eq!(t1.missing, 1440 - 1);
        let c = t.column_index("room_temp1").unwrap();
        assert_eq!(t.value(c, 0, 540), Some(26.5));
        assert_eq!(t.value(c, 0, 542), None);
    }
}

#[test]
fn header_problems_are_errors() {
    let bad = "date,time,room_temp1\n2021/8/7,0:00,25\n";
    let err = load_room_csv("h.csv", bad.as_bytes(), BadRowPolicy::DropAndCount).unwrap_err();
    assert!(matches!(err, RecordError::Header { .. }));
    assert!(err.to_string().contains("h.csv: line 1 (header)"), "{err}");
    assert!(err.to_string().contains("FCU_onoff_feedback"), "{err}");
    let err = load_room_csv("e.csv", b"", BadRowPolicy::DropAndCount).unwrap_err();
    assert!(matches!(err, RecordError::Empty { .. }), "{err}");
    let swapped = ROOM_HEADER.replacen("date,time", "time,date", 1);
    let err = load_room_csv("s.csv", swapped.as_bytes(), BadRowPolicy::Error).unwrap_err();
    assert!(matches!(err, RecordError::Header { .. }), "{err}");
    let err = load_room_csv("u.csv", b"date,time\n\xff\xfe\n", BadRowPolicy::Error).unwrap_err();
    assert!(matches!(err, RecordError::Utf8 { line: 2, .. }), "{err}");
    let only_header = format!("{ROOM_HEADER}\n");
    let err = load_room_csv("o.csv", only_header.as_bytes(), BadRowPolicy::Error).unwrap_err();
    assert!(matches!(err, RecordError::NoRows { .. }), "{err}");
}

#[test]
fn raw_history_is_refused_or_counted() {
    let src = DataSource::Dir(data_dir());
    let rel = "history-raw/room_1.csv.gz";
    let bytes = src.read(rel).unwrap();
    let name = src.describe(rel);
    let err = load_room_csv(&name, &bytes, BadRowPolicy::Error).unwrap_err();
    match &err {
        RecordError::FieldCount {
            file,
            line,
            expected,
            found,
        } => {
            assert!(file.ends_with(rel), "{file}");
            assert_eq!((*line, *expected, *found), (7_202, 24, 28));
        }
        e => panic!("{e}"),
    }
    assert!(
        err.to_string().contains("line 7202: expected 24 fields"),
        "{err}"
    );
    let (t, q) = load_room_csv(&name, &bytes, BadRowPolicy::DropAndCount).unwrap();
    assert_eq!(q.data_lines, 21_600);
    assert_eq!(q.rows_used, 7_200);
    assert_eq!(q.dropped.wrong_field_count, 14_400);
    assert_eq!(
        q.dropped.field_counts_found,
        vec![
            FieldCountRows {
                fields: 28,
                rows: 1_440
            },
            FieldCountRows {
                fields: 29,
                rows: 12_960
            }
        ]
    );
    assert_eq!(t.days().len(), 5);
    assert_eq!(*t.days().last().unwrap(), d("2021-08-12"));
    assert!(
        q.examples[0].contains("line 7202: 28 fields, expected 24"),
        "{:?}",
        q.examples
    );
}

#[test]
fn missing_and_corrupt_files_are_named() {
    let err = DataSource::Embedded
        .read("history/room_9.csv.gz")
        .unwrap_err();
    assert!(matches!(err, RecordError::Missing { .. }));
    assert_eq!(
        err.to_string(),
        "embedded:history/room_9.csv.gz: file not found"
    );
    // history-raw is not embedded.
    assert!(DataSource::Embedded
        .read("history-raw/room_1.csv.gz")
        .is_err());

    let dir = temp_dir("missing");
    let err = Record::load(&DataSource::Dir(dir.clone())).unwrap_err();
    match &err {
        RecordError::Missing { file } => assert!(file.ends_with("history/room_1.csv.gz"), "{file}"),
        e => panic!("{e}"),
    }
    // A corrupt gzip names the file.
    std::fs::create_dir_all(dir.join("history")).unwrap();
    std::fs::write(dir.join("history/room_1.csv.gz"), b"not gzip at all").unwrap();
    let err = DataSource::Dir(dir.clone())
        .read("history/room_1.csv.gz")
        .unwrap_err();
    assert!(matches!(err, RecordError::Gzip { .. }), "{err}");
    assert!(
        err.to_string()
            .contains("room_1.csv.gz: not a valid gzip stream"),
        "{err}"
    );
    // A plain CSV stands in for a missing .gz.
    std::fs::remove_file(dir.join("history/room_1.csv.gz")).unwrap();
    std::fs::write(dir.join("history/room_1.csv"), b"a,b\n").unwrap();
    assert_eq!(
        DataSource::Dir(dir.clone())
            .read("history/room_1.csv.gz")
            .unwrap(),
        b"a,b\n"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_users_directory_loads_like_the_embedded_copy() {
    // Same files, some of them as plain CSV, one room file with a dirty extra line.
    let dir = temp_dir("userdir");
    for (rel, _) in embedded::FILES {
        let bytes = DataSource::Embedded.read(rel).unwrap();
        let path = dir.join(rel);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        if *rel == "history/room_2.csv.gz" {
            let mut text = bytes.clone();
            text.extend_from_slice(b"2021/8/7,0:00,1,2\n");
            std::fs::write(path.with_extension(""), text).unwrap(); // plain room_2.csv
        } else if rel.ends_with(".gz") {
            std::fs::write(path, gz(&bytes)).unwrap();
        } else {
            std::fs::write(path, bytes).unwrap();
        }
    }
    let r = Record::load(&DataSource::Dir(dir.clone())).unwrap();
    let e = rec();
    assert_eq!(r.days(), e.days());
    for (day, z, m) in [(0, 0, 600), (3, 1, 700), (14, 6, 800), (5, 3, 0)] {
        assert_eq!(r.room_air_temp_c(day, z, m), e.room_air_temp_c(day, z, m));
        assert_eq!(r.occupancy(day, z, m), e.occupancy(day, z, m));
        assert_eq!(r.fan_level(day, z, m), e.fan_level(day, z, m));
    }
    let q2 = r.quality().file("room_2.csv").unwrap();
    assert_eq!(q2.dropped.wrong_field_count, 1);
    assert!(
        q2.examples[0].contains("line 21602: 4 fields"),
        "{:?}",
        q2.examples
    );
    err_matching!(
        Record::load_with_policy(&DataSource::Dir(dir.clone()), BadRowPolicy::Error),
        RecordError::FieldCount { line: 21_602, .. }
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn profiles_fill_their_missing_minutes() {
    let q = rec().quality();
    let p1 = &q.profiles[0];
    assert_eq!(p1.rows_used, 1438);
    assert_eq!(p1.minutes_filled_from_neighbour, 2);
    assert_eq!(p1.filled_minutes, ["13:22", "13:34"]);
    assert!(q.profiles[1..]
        .iter()
        .all(|p| p.minutes_filled_from_neighbour == 0));
    let prof = rec().occupancy_profile(0);
    assert_eq!(prof[802], prof[801]);
    // Strict: a bad row in a profile is an error with its line.
    err_matching!(
        parse_profile(
            "p.csv",
            b"time,occupant_num\n0:00,1\n0:01,x\n",
            BadRowPolicy::Error
        ),
        RecordError::BadNumber {
            line: 3,
            column: 2,
            ..
        }
    );
}

#[test]
fn weather_file_is_strict() {
    let good = DataSource::Embedded.read(WEATHER_FILE).unwrap();
    let text = String::from_utf8(good).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines.truncate(100);
    let parse = |lines: &[&str]| Weather::parse("w.csv", lines.join("\n").as_bytes());
    err_matching!(
        parse(&lines),
        RecordError::RowCount {
            expected: 8760,
            found: 99,
            ..
        }
    );
    lines[5] = "1,7,x,1,1,1,1,1,1,1,1";
    err_matching!(
        parse(&lines),
        RecordError::WeatherHour {
            line: 6,
            expected: 4,
            ..
        }
    );
    lines[5] = "1,4,x,1,1,1,1,1,1,1,1";
    let err = err_matching!(
        parse(&lines),
        RecordError::BadNumber {
            line: 6,
            column: 3,
            ..
        }
    );
    assert!(err.to_string().contains("`DRY_BULB_T`"), "{err}");
}

#[test]
#[ignore = "prints the report and the load time; run with --ignored --nocapture"]
fn print_report() {
    let t = std::time::Instant::now();
    let r = Record::load(&DataSource::Embedded).unwrap();
    let el = t.elapsed();
    println!("{}", r.quality());
    println!("load time {el:?}");
}

#[test]
fn fast_number_parse_agrees_with_std() {
    use super::table::parse_number;
    let cases = [
        "0",
        "-0",
        "1",
        "25.0",
        "-150.0",
        "0.1",
        "232889.68",
        "2.5842105263157897",
        "1.",
        ".5",
        "+3.25",
        "-",
        ".",
        "",
        "1e3",
        "1.5E-2",
        "nan",
        "NaN",
        "inf",
        "-inf",
        "1.2.3",
        "12a",
        "P_sup error",
        "None",
        "999999999999999",
        "0.000000000000001",
        "123456789.123456",
        "9007199254740993",
        "0.30000000000000004",
    ];
    for c in cases {
        let std = c.parse::<f64>().ok().filter(|v| v.is_finite());
        let fast = parse_number(c);
        assert_eq!(fast.map(f64::to_bits), std.map(f64::to_bits), "{c:?}");
    }
    // Every decimal with up to 6 fraction digits in a sweep.
    let mut x: u64 = 12345;
    for _ in 0..100_000 {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let int = (x >> 40) % 1_000_000;
        let frac = (x >> 8) % 1_000_000;
        let s = format!("{int}.{frac:06}");
        assert_eq!(
            parse_number(&s).map(f64::to_bits),
            s.parse::<f64>().ok().map(f64::to_bits),
            "{s}"
        );
    }
}
