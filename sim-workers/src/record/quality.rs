//! The data-quality report: what each file held, what was dropped, set missing or filled,
//! and by which rule. Serialisable to JSON (serde) and printable as tables (`Display`).

use std::fmt;

use super::date::Date;

/// A string and how often it occurred.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ValueCount {
    pub value: String,
    pub count: usize,
}

/// A day and a count.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct DayCount {
    pub day: Date,
    pub count: usize,
}

/// A written format (`YYYY/M/D`, `H:MM`) and the rows using it.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct FormatCount {
    pub format: String,
    pub rows: usize,
}

/// Rows with this many fields (dropped for a wrong field count).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct FieldCountRows {
    pub fields: usize,
    pub rows: usize,
}

/// Rows dropped, by reason.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct DroppedRows {
    /// Field count of the header (what every row should have).
    pub expected_fields: usize,
    /// Rows whose field count differs from the header's.
    pub wrong_field_count: usize,
    /// ... broken down by the number of fields found.
    pub field_counts_found: Vec<FieldCountRows>,
    /// Rows whose date cell is not a date (after any positional repair).
    pub bad_date: usize,
    pub bad_date_values: Vec<ValueCount>,
    /// Rows whose time cell is not a time of day.
    pub bad_time: usize,
    pub bad_time_values: Vec<ValueCount>,
    /// Later rows for a (day, minute) already given.
    pub duplicate_minute: usize,
}

impl DroppedRows {
    pub fn total(&self) -> usize {
        self.wrong_field_count + self.bad_date + self.bad_time + self.duplicate_minute
    }
}

/// Plausible range applied to a column.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PlausibleRange {
    pub min: f64,
    pub max: f64,
    pub integer: bool,
    pub unit: String,
}

/// One value column of a file.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ColumnQuality {
    pub name: String,
    /// 1-based column number in the file (date = 1, time = 2).
    pub column: usize,
    /// Cells kept as values.
    pub values: usize,
    /// Empty cells (in kept rows).
    pub empty: usize,
    /// Cells that are not finite numbers, set missing.
    pub non_numeric: usize,
    /// The distinct non-numeric strings (up to 32) and their counts, most frequent first.
    pub non_numeric_values: Vec<ValueCount>,
    /// Non-numeric cells with strings beyond the 32 listed.
    pub non_numeric_other_values: usize,
    /// Numbers outside `plausible_range`, set missing.
    pub implausible: usize,
    pub plausible_range: Option<PlausibleRange>,
    pub implausible_min: Option<f64>,
    pub implausible_max: Option<f64>,
    /// Grid cells (days × 1440) without a value in the end: empty + non-numeric +
    /// implausible + minutes without a row.
    pub missing: usize,
}

/// A run of rows whose date was taken from their position.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct DateRepairBlock {
    pub first_line: usize,
    pub last_line: usize,
    /// What the date cell said (`""` when empty).
    pub stated: String,
    pub assigned: Date,
    pub rows: usize,
}

/// Outcome of the positional date repair ([`super::DateRepair`]).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct DateRepairReport {
    pub applied: bool,
    /// Why it was (not) applied.
    pub reason: String,
    /// Rows with an empty or unparsable date that got their positional date.
    pub empty_or_bad_date_rows: usize,
    /// Rows stating a repeated earlier day that got their positional date.
    pub relabelled_rows: usize,
    pub blocks: Vec<DateRepairBlock>,
}

/// One per-minute file.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct FileQuality {
    pub file: String,
    /// Non-blank lines after the header.
    pub data_lines: usize,
    /// Blank lines skipped.
    pub blank_lines: usize,
    /// Rows placed on the grid.
    pub rows_used: usize,
    pub dropped: DroppedRows,
    /// Rows earlier than their predecessor, kept at their own timestamp.
    pub out_of_order_kept: usize,
    /// Dates taken from the row position, where that repair was asked for.
    pub date_repair: Option<DateRepairReport>,
    pub date_formats: Vec<FormatCount>,
    pub time_formats: Vec<FormatCount>,
    /// Days of the file's grid.
    pub days: Vec<Date>,
    /// Grid minutes with no row at all.
    pub missing_minutes: usize,
    pub missing_minutes_by_day: Vec<DayCount>,
    pub columns: Vec<ColumnQuality>,
    /// The first few dropped rows, with line numbers.
    pub examples: Vec<String>,
}

impl FileQuality {
    pub fn column(&self, name: &str) -> Option<&ColumnQuality> {
        self.columns.iter().find(|c| c.name == name)
    }
    /// How often `value` stood in column `name` where a number should be.
    pub fn non_numeric_count(&self, name: &str, value: &str) -> usize {
        self.column(name)
            .and_then(|c| c.non_numeric_values.iter().find(|v| v.value == value))
            .map_or(0, |v| v.count)
    }
}

/// An occupancy profile file (`occupancy/oneday_room_N.csv`).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ProfileQuality {
    pub file: String,
    pub data_lines: usize,
    pub rows_used: usize,
    pub dropped_wrong_field_count: usize,
    pub dropped_bad_time: usize,
    pub dropped_non_numeric: usize,
    pub dropped_implausible: usize,
    pub dropped_duplicate_minute: usize,
    /// Minutes absent from the file, filled with the previous minute's value (minute 0:
    /// the next available one).
    pub minutes_filled_from_neighbour: usize,
    pub filled_minutes: Vec<String>,
}

/// The hourly weather file.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct WeatherQuality {
    pub file: String,
    pub rows: usize,
}

/// How a zone's occupancy was obtained, in minutes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct OccupancyFill {
    /// The zone's own measured count.
    pub measured: usize,
    /// Same minute of the nearest other recorded day with a measurement.
    pub same_minute_other_day: usize,
    /// The zone's one-day profile `oneday_room_N.csv`.
    pub profile: usize,
}

/// One zone over the record.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ZoneQuality {
    /// 1-based zone (room) number.
    pub zone: usize,
    pub file: String,
    /// Days of the record missing from the room file.
    pub days_absent: Vec<Date>,
    /// Occupancy sources over all minutes of all record days.
    pub occupancy_all_day: OccupancyFill,
    /// Occupancy sources over 09:00–19:00 (minutes 540..1140) of all record days.
    pub occupancy_working_hours: OccupancyFill,
    /// 09:00–19:00 of all record days: minutes considered.
    pub working_minutes: usize,
    /// Mean measured occupancy over measured working minutes (before any fill).
    pub occupancy_mean_measured: Option<f64>,
    /// Working minutes with a known applied fan level.
    pub fan_level_known: usize,
    /// Share (0..1) of those with level 0 (FCU off).
    pub fcu_off_share: Option<f64>,
    /// Working minutes with an air temperature, from both sensors / from one only.
    pub air_temp_both_sensors: usize,
    pub air_temp_one_sensor: usize,
    pub air_temp_missing: usize,
}

/// How the outdoor temperature was obtained, in minutes over all record days.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct OutdoorFill {
    pub measured: usize,
    /// Linear interpolation across a gap of at most 30 minutes inside a day.
    pub interpolated: usize,
    /// A gap of at most 30 minutes touching midnight: the nearest measured value held.
    pub held: usize,
    /// Longer gaps: the weather file's dry-bulb temperature (interpolated between hours).
    pub weather: usize,
}

/// Rule that gave a zone's initial (09:00) temperature.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum InitialTempSource {
    /// The room air sensors at 09:00.
    Sensor,
    /// The room air sensors at the nearest minute within ±30 min of 09:00.
    NearbyMinute,
    /// The FCU's own temperature reading (`FCU_temp_feedback`, 0.5 °C steps) within ±30 min.
    FcuSensor,
    /// Mean of the other zones' sensor-based initial temperatures that day.
    OtherZonesMean,
    /// No zone had a reading: the outdoor temperature at 09:00.
    Outdoor,
}

/// A zone-day whose initial temperature did not come from the 09:00 sensor reading.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct InitialTempFill {
    pub day: Date,
    pub zone: usize,
    pub source: InitialTempSource,
    pub value_c: f64,
}

/// The data-quality report of a [`super::Record`].
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct QualityReport {
    /// Where the data came from.
    pub source: String,
    pub days: Vec<Date>,
    /// Per-minute files: rooms 1..7, pump, heat pump.
    pub files: Vec<FileQuality>,
    pub profiles: Vec<ProfileQuality>,
    pub weather: WeatherQuality,
    pub zones: Vec<ZoneQuality>,
    pub outdoor_temp: OutdoorFill,
    /// Count of zone-days per initial-temperature rule, in the order of
    /// [`InitialTempSource`]: sensor, nearby minute, FCU sensor, other zones, outdoor.
    pub initial_temp_rules: Vec<(InitialTempSource, usize)>,
    pub initial_temp_fills: Vec<InitialTempFill>,
    /// Findings stated in words (derived from the counts above).
    pub notes: Vec<String>,
}

impl QualityReport {
    pub fn file(&self, name_suffix: &str) -> Option<&FileQuality> {
        self.files.iter().find(|f| f.file.ends_with(name_suffix))
    }
    /// The report as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("the report serialises")
    }
}

fn short(file: &str) -> &str {
    file.rsplit(['/', ':']).next().unwrap_or(file)
}

fn pct(n: usize, d: usize) -> String {
    if d == 0 {
        "—".to_string()
    } else {
        format!("{:.1}%", 100.0 * n as f64 / d as f64)
    }
}

impl fmt::Display for QualityReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "Data-quality report — {}", self.source)?;
        let days: Vec<String> = self.days.iter().map(|d| d.to_string()).collect();
        writeln!(f, "{} days: {}", days.len(), days.join(", "))?;
        writeln!(f)?;
        writeln!(f, "Rows per file (dropped rows by reason)")?;
        writeln!(
            f,
            "{:<20} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>8} {:>8}",
            "file", "lines", "used", "fields", "date", "time", "dup", "order*", "dated**", "no-row"
        )?;
        for q in &self.files {
            let rep = q
                .date_repair
                .as_ref()
                .filter(|r| r.applied)
                .map_or(0, |r| r.empty_or_bad_date_rows + r.relabelled_rows);
            writeln!(
                f,
                "{:<20} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>8} {:>8}",
                short(&q.file),
                q.data_lines,
                q.rows_used,
                q.dropped.wrong_field_count,
                q.dropped.bad_date,
                q.dropped.bad_time,
                q.dropped.duplicate_minute,
                q.out_of_order_kept,
                rep,
                q.missing_minutes
            )?;
        }
        writeln!(
            f,
            "  * out-of-order rows are kept at their timestamp; ** dates taken from the row position; \
             no-row = grid minutes without any row"
        )?;
        for q in &self.files {
            if let Some(r) = &q.date_repair {
                if r.applied {
                    for b in &r.blocks {
                        writeln!(
                            f,
                            "  {}: lines {}–{} state date `{}`: dated {} from their position ({} rows)",
                            short(&q.file),
                            b.first_line,
                            b.last_line,
                            b.stated,
                            b.assigned,
                            b.rows
                        )?;
                    }
                } else {
                    writeln!(
                        f,
                        "  {}: positional date repair not applied: {}",
                        short(&q.file),
                        r.reason
                    )?;
                }
            }
            let mut forms: Vec<String> = q
                .date_formats
                .iter()
                .map(|x| format!("{} ×{}", x.format, x.rows))
                .collect();
            forms.extend(
                q.time_formats
                    .iter()
                    .map(|x| format!("{} ×{}", x.format, x.rows)),
            );
            if q.date_formats.len() > 1 || q.time_formats.len() > 1 {
                writeln!(f, "  {}: mixed forms: {}", short(&q.file), forms.join(", "))?;
            }
        }
        writeln!(f)?;
        writeln!(
            f,
            "Cells set missing, by rule (columns with nothing to report are left out)"
        )?;
        writeln!(
            f,
            "{:<16} {:<28} {:>7} {:>7} {:>7} {:>7}  details",
            "file", "column", "empty", "non-num", "implaus", "missing"
        )?;
        for q in &self.files {
            let grid = q.days.len() * super::MINUTES_PER_DAY;
            for c in &q.columns {
                if c.empty == 0 && c.non_numeric == 0 && c.implausible == 0 && c.missing == 0 {
                    continue;
                }
                let mut det = Vec::new();
                for v in &c.non_numeric_values {
                    det.push(format!("`{}` ×{}", v.value, v.count));
                }
                if c.non_numeric_other_values > 0 {
                    det.push(format!("+{} other strings", c.non_numeric_other_values));
                }
                if let (Some(lo), Some(hi), Some(r)) =
                    (c.implausible_min, c.implausible_max, &c.plausible_range)
                {
                    det.push(format!(
                        "outside {}..{} {}: {}..{}",
                        r.min, r.max, r.unit, lo, hi
                    ));
                }
                writeln!(
                    f,
                    "{:<16} {:<28} {:>7} {:>7} {:>7} {:>7}  {}",
                    short(&q.file),
                    c.name,
                    c.empty,
                    c.non_numeric,
                    c.implausible,
                    pct(c.missing, grid),
                    det.join("; ")
                )?;
            }
        }
        writeln!(f)?;
        writeln!(f, "Zones, 09:00–19:00 of all record days")?;
        writeln!(
            f,
            "{:<5} {:>8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}  occupancy fills (other day / profile), days absent",
            "zone",
            "minutes",
            "occ meas",
            "occ mean",
            "fan known",
            "FCU off",
            "T 2 sens",
            "T missing",
        )?;
        for z in &self.zones {
            let w = z.working_minutes;
            let absent: Vec<String> = z.days_absent.iter().map(|d| d.to_string()).collect();
            writeln!(
                f,
                "{:<5} {:>8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}  {} / {}{}",
                z.zone,
                w,
                pct(z.occupancy_working_hours.measured, w),
                z.occupancy_mean_measured
                    .map_or("—".to_string(), |m| format!("{m:.3}")),
                pct(z.fan_level_known, w),
                z.fcu_off_share
                    .map_or("—".to_string(), |s| format!("{:.1}%", 100.0 * s)),
                pct(z.air_temp_both_sensors, w),
                pct(z.air_temp_missing, w),
                z.occupancy_working_hours.same_minute_other_day,
                z.occupancy_working_hours.profile,
                if absent.is_empty() {
                    String::new()
                } else {
                    format!("; absent: {}", absent.join(", "))
                }
            )?;
        }
        writeln!(f)?;
        let o = &self.outdoor_temp;
        writeln!(
            f,
            "Outdoor temperature (minutes): measured {}, interpolated {}, held {}, weather file {}",
            o.measured, o.interpolated, o.held, o.weather
        )?;
        let rules: Vec<String> = self
            .initial_temp_rules
            .iter()
            .map(|(s, n)| format!("{s:?} {n}"))
            .collect();
        writeln!(
            f,
            "Initial zone temperatures at 09:00 (zone-days): {}",
            rules.join(", ")
        )?;
        for x in &self.initial_temp_fills {
            writeln!(
                f,
                "  {} zone {}: {:?} → {:.2} °C",
                x.day, x.zone, x.source, x.value_c
            )?;
        }
        for p in &self.profiles {
            if p.minutes_filled_from_neighbour > 0
                || p.dropped_wrong_field_count
                    + p.dropped_bad_time
                    + p.dropped_non_numeric
                    + p.dropped_implausible
                    + p.dropped_duplicate_minute
                    > 0
            {
                writeln!(
                    f,
                    "Profile {}: {} lines, {} used; dropped: fields {}, time {}, non-numeric {}, implausible {}, duplicate {}; minutes filled from a neighbour: {} ({})",
                    short(&p.file),
                    p.data_lines,
                    p.rows_used,
                    p.dropped_wrong_field_count,
                    p.dropped_bad_time,
                    p.dropped_non_numeric,
                    p.dropped_implausible,
                    p.dropped_duplicate_minute,
                    p.minutes_filled_from_neighbour,
                    p.filled_minutes.join(", ")
                )?;
            }
        }
        writeln!(
            f,
            "Weather: {} ({} hourly rows)",
            self.weather.file, self.weather.rows
        )?;
        if !self.notes.is_empty() {
            writeln!(f)?;
            writeln!(f, "Notes")?;
            for n in &self.notes {
                writeln!(f, "- {n}")?;
            }
        }
        Ok(())
    }
}
