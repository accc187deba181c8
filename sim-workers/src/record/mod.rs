//! The building operation record (August 2021, 7-zone fan-coil office) and its
//! data-quality report.
//!
//! [`Record::load`] reads the main record — `history/room_1..7.csv.gz`, `history/pump_1.csv.gz`,
//! `history/heatpump_1.csv.gz` — plus `weather/climate_hourly.csv` and
//! `occupancy/oneday_room_1..7.csv`, either from the copy embedded in the binary
//! ([`DataSource::Embedded`]) or from a directory with the same layout ([`DataSource::Dir`]).
//! Every per-minute file goes through the same parser ([`load_minute_csv`], whose docs list
//! the rules): rows that cannot be placed are errors or dropped and
//! counted, dirty cells are set missing and counted, nothing is dropped silently. The values
//! then sit on dense day-major grids (`days × 1440`, NaN = missing) so that every accessor is
//! O(1).
//!
//! # Derived quantities and fill rules
//!
//! * **Room air temperature** ([`Record::room_air_temp_c`]): the mean of `room_temp1` and
//!   `room_temp2` where both are present (5..45 °C), the one present otherwise, else `None`.
//!   (The README says room 7's `room_temp1` is missing 53 % of the time and to use
//!   `room_temp2`; in this export `room_temp2` is missing at exactly the same minutes — days
//!   2021-08-07..15 — so nothing can be recovered from it. In rooms 4 and 5 the two columns
//!   are identical, in room 6 they differ on 6 minutes by < 0.03 °C.)
//! * **Applied fan level** ([`Record::fan_level`]): `FCU_onoff_feedback × FCU_fan_feedback`
//!   (README; 0 = off, 1..3 = low..high). `onoff = 0` gives 0 even where the fan feedback is
//!   absent; `onoff = 1` with an absent fan feedback, or an absent `onoff`, gives `None`.
//!   Room 3 has no FCU feedback at all: its level is `None` everywhere (the report says so).
//! * **Occupancy** ([`Record::occupancy`], always defined): the measured `occupant_num`;
//!   else the same minute of the nearest other recorded day that has a measurement there,
//!   preferring a day of the same kind (weekday vs. Saturday/Sunday), then the smallest
//!   calendar distance, then the earlier day; else the zone's profile
//!   `occupancy/oneday_room_N.csv` (N = zone + 1) at that minute. Each rule is counted per
//!   zone. Room 3 has no occupancy data at all (profile everywhere); room 4's is missing
//!   about 11 % of working hours.
//! * **Outdoor temperature** ([`Record::outdoor_temp_c`], always defined): the measured
//!   `outdoor_temp` of `pump_1`; a gap of at most [`MAX_OUTDOOR_GAP_MIN`] minutes inside a
//!   day with measurements on both sides: linear interpolation; such a gap touching
//!   midnight: the nearest measured value held; longer gaps: the weather file's dry bulb
//!   ([`Weather::at`]). Counted by rule. (Only 2021-08-07 00:00–00:14 is missing: held.)
//! * **Initial zone temperatures** ([`Record::initial_zone_temps_c`], at 09:00): the room air
//!   temperature at 09:00; else the nearest minute within ±[`INITIAL_TEMP_WINDOW_MIN`] min
//!   (earlier first on ties); else the FCU's own reading `FCU_temp_feedback` in that window;
//!   else the mean of the other zones' sensor-based values of that day; else the outdoor
//!   temperature. Each zone-day that did not use the 09:00 reading is listed in the report.
//! * **Heat pump dates**: `heatpump_1.csv.gz` labels its 11th block of 1,440 rows
//!   `2021-08-17` again and leaves the date of the last 5,760 rows empty; the rows are
//!   otherwise in exact minute order, one block per recorded day (the plant-off Sundays
//!   2021-08-15 and 2021-08-22 fall on blocks 8 and 15). Those rows take the date of their
//!   position ([`DateRepair`], applied only when that evidence holds; counted). Under
//!   [`BadRowPolicy::Error`] the empty date is an error instead.
//!
//! # Plausible ranges (values outside are set missing and counted)
//!
//! Air temperatures 5..45 °C, RH 0..100 %, water temperatures 3..40 °C (room 6's
//! `return_temp` reads 74..86 throughout — °F? — and is therefore missing; room 5's
//! `supply_temp` reads 0.0 for long stretches), occupancy 0..50 integer, on/off 0..1 and fan
//! 0..3 integers, outdoor −40..55 °C, pump power 0..30 kW, frequency 0..60 Hz; see
//! [`ROOM_RANGES`], [`PUMP_SPEC`], [`HEATPUMP_SPEC`].
//!
//! # Units and oddities (not corrected, reported)
//!
//! * `waterflow` has no documented unit and two regimes: rooms 1, 4, 7 read 5.3..7.0 with
//!   little variation, rooms 2, 3, 5, 6 read 0.6..2.1. Returned as recorded.
//! * In rooms 1 and 7 `supply_temp` is mostly above `return_temp` (median ≈ 20 vs 25 °C, and
//!   `return_temp` dips to 9 °C when chilled water flows): the sensors look swapped.
//!   Returned as recorded.
//! * `pump_1` `Active_power` (kW; its integral matches the `Active_energy` counter) reads
//!   0, ~0.8 or 7..10 kW — far above the pump's rated 3.0 kW, so the meter probably covers
//!   more than the pump. `pump_frequency_feedback` keeps the last setpoint (30..45 Hz) while
//!   `pump_onoff_feedback` is 0; use [`Record::pump_on`] to tell.

mod date;
mod embedded;
mod error;
mod quality;
mod table;
mod weather;

#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};

use rayon::prelude::*;

pub use date::{format_minute, parse_time_of_day, Date, DateParseError};
pub use error::RecordError;
pub use quality::{
    ColumnQuality, DateRepairBlock, DateRepairReport, DayCount, DroppedRows, FieldCountRows,
    FileQuality, FormatCount, InitialTempFill, InitialTempSource, OccupancyFill, OutdoorFill,
    PlausibleRange, ProfileQuality, QualityReport, ValueCount, WeatherQuality, ZoneQuality,
};
pub use table::{
    load_minute_csv, load_room_csv, BadRowPolicy, DateRepair, MinuteTable, Plausible, RoomTable,
    TableSpec, HEATPUMP_SPEC, PUMP_SPEC, ROOM_RANGES, ROOM_REQUIRED, ROOM_SPEC,
};
pub use weather::{parse_profile, Weather, WeatherPoint, HOURS_PER_YEAR};

/// Minutes in a day: the grid's second axis.
pub const MINUTES_PER_DAY: usize = 1440;
/// Zones (rooms, FCUs) of the building.
pub const ZONES: usize = 7;
/// 09:00, start of an episode's working day.
pub const WORK_START_MINUTE: usize = 540;
/// 19:00, end (exclusive) of the working day.
pub const WORK_END_MINUTE: usize = 1140;
/// Longest outdoor-temperature gap (minutes) bridged by interpolation or holding.
pub const MAX_OUTDOOR_GAP_MIN: usize = 30;
/// Search window (± minutes) around 09:00 for the initial zone temperatures.
pub const INITIAL_TEMP_WINDOW_MIN: usize = 30;

/// Record files, relative to the data directory.
pub const ROOM_FILES: [&str; ZONES] = [
    "history/room_1.csv.gz",
    "history/room_2.csv.gz",
    "history/room_3.csv.gz",
    "history/room_4.csv.gz",
    "history/room_5.csv.gz",
    "history/room_6.csv.gz",
    "history/room_7.csv.gz",
];
pub const PUMP_FILE: &str = "history/pump_1.csv.gz";
pub const HEATPUMP_FILE: &str = "history/heatpump_1.csv.gz";
pub const WEATHER_FILE: &str = "weather/climate_hourly.csv";
/// One-day occupancy profiles of zones 1..7 (the data also has `oneday_room_8.csv`, embedded
/// but unused: the building has seven zones).
pub const PROFILE_FILES: [&str; ZONES] = [
    "occupancy/oneday_room_1.csv",
    "occupancy/oneday_room_2.csv",
    "occupancy/oneday_room_3.csv",
    "occupancy/oneday_room_4.csv",
    "occupancy/oneday_room_5.csv",
    "occupancy/oneday_room_6.csv",
    "occupancy/oneday_room_7.csv",
];

/// Where record files come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DataSource {
    /// The copy of `data/building-2021-08` compiled into the binary (`history/*.csv.gz`,
    /// `weather/climate_hourly.csv`, `occupancy/oneday_room_*.csv`; not `history-raw/`).
    Embedded,
    /// A directory with the same layout (a user's own building data). For a name ending in
    /// `.gz` the uncompressed file without `.gz` is accepted too.
    Dir(PathBuf),
}

impl DataSource {
    /// The record a command reads: the directory given (`--data`), else `[data] record_dir`
    /// when it is set, else the embedded copy.
    pub fn resolve(given: Option<&Path>, record_dir: &str) -> DataSource {
        match (given, record_dir) {
            (Some(d), _) => DataSource::Dir(d.to_path_buf()),
            (None, "") => DataSource::Embedded,
            (None, d) => DataSource::Dir(PathBuf::from(d)),
        }
    }

    /// What the source is, for messages: "the embedded copy" or the directory.
    pub fn name(&self) -> String {
        match self {
            DataSource::Embedded => "the embedded copy".to_string(),
            DataSource::Dir(d) => d.display().to_string(),
        }
    }

    /// The name of `rel` used in messages: `embedded:<rel>` or the full path.
    pub fn describe(&self, rel: &str) -> String {
        match self {
            DataSource::Embedded => format!("embedded:{rel}"),
            DataSource::Dir(d) => d.join(rel).display().to_string(),
        }
    }

    /// The bytes of `rel` (a path relative to the data directory, `/`-separated), gunzipped
    /// when `rel` ends in `.gz` (and the gzip form was found).
    pub fn read(&self, rel: &str) -> Result<Vec<u8>, RecordError> {
        self.read_named(rel).map(|(_, b)| b)
    }

    /// As [`DataSource::read`], with the name of the file actually read (for a directory,
    /// the plain `x.csv` where it stood in for a missing `x.csv.gz`).
    pub fn read_named(&self, rel: &str) -> Result<(String, Vec<u8>), RecordError> {
        let (name, bytes, gz) = match self {
            DataSource::Embedded => match embedded::get(rel) {
                Some(b) => (self.describe(rel), b.to_vec(), rel.ends_with(".gz")),
                None => {
                    return Err(RecordError::Missing {
                        file: self.describe(rel),
                    })
                }
            },
            DataSource::Dir(d) => match std::fs::read(d.join(rel)) {
                Ok(b) => (self.describe(rel), b, rel.ends_with(".gz")),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                    let plain = rel.strip_suffix(".gz");
                    match plain.map(|p| (p, std::fs::read(d.join(p)))) {
                        Some((p, Ok(b))) => (self.describe(p), b, false),
                        Some((p, Err(e))) if e.kind() != std::io::ErrorKind::NotFound => {
                            return Err(RecordError::Io {
                                file: self.describe(p),
                                source: e,
                            })
                        }
                        _ => {
                            return Err(RecordError::Missing {
                                file: self.describe(rel),
                            })
                        }
                    }
                }
                Err(e) => {
                    return Err(RecordError::Io {
                        file: self.describe(rel),
                        source: e,
                    })
                }
            },
        };
        if !gz {
            return Ok((name, bytes));
        }
        let mut out = Vec::with_capacity(bytes.len() * 8);
        std::io::Read::read_to_end(&mut flate2::read::MultiGzDecoder::new(&bytes[..]), &mut out)
            .map_err(|e| RecordError::Gzip {
                file: name.clone(),
                source: e,
            })?;
        Ok((name, out))
    }
}

/// Where a zone's occupancy value came from (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum OccupancySource {
    Measured,
    /// Same minute of this other record day (index into [`Record::days`]).
    SameMinuteOtherDay(usize),
    Profile,
}

/// Where the outdoor temperature came from (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum OutdoorSource {
    Measured,
    Interpolated,
    Held,
    Weather,
}

const OCC_PROFILE: u16 = u16::MAX;
const FAN_UNKNOWN: u8 = u8::MAX;

/// The loaded record: days × 1440 minute grids, zone-major inside a day.
#[derive(Clone)]
pub struct Record {
    days: Vec<Date>,
    rooms: Vec<RoomTable>,
    pump: MinuteTable,
    heatpump: MinuteTable,
    weather: Weather,
    profiles: Vec<Vec<f32>>,
    // zone grids, index (day * ZONES + zone) * 1440 + minute
    air_temp: Vec<f32>,
    rh: Vec<f32>,
    fan: Vec<u8>,
    occ_measured: Vec<f32>,
    occ: Vec<f32>,
    occ_src: Vec<u16>,
    water_flow: Vec<f32>,
    supply_t: Vec<f32>,
    return_t: Vec<f32>,
    // plant grids, index day * 1440 + minute
    outdoor: Vec<f32>,
    outdoor_src: Vec<u8>,
    pump_power: Vec<f32>,
    pump_freq: Vec<f32>,
    pump_on: Vec<f32>,
    supply_water: Vec<f32>,
    initial: Vec<[f64; ZONES]>,
    initial_src: Vec<[InitialTempSource; ZONES]>,
    quality: QualityReport,
}

impl std::fmt::Debug for Record {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Record")
            .field("source", &self.quality.source)
            .field("days", &self.days)
            .field("zones", &ZONES)
            .finish_non_exhaustive()
    }
}

fn opt(v: f32) -> Option<f64> {
    (!v.is_nan()).then_some(f64::from(v))
}

/// [`Record`] accessors `name(day, zone, minute) -> Option<f64>` of per-zone minute
/// columns (NaN = missing), one per `name: column;`.
macro_rules! zone_columns {
    ($($(#[$doc:meta])* $name:ident: $column:ident;)+) => {$(
        $(#[$doc])*
        #[inline]
        pub fn $name(&self, day: usize, zone: usize, minute: usize) -> Option<f64> {
            opt(self.$column[self.zi(day, zone, minute)])
        }
    )+};
}

/// Maps a table's column onto the record's days (NaN for days the table lacks).
fn on_record_days(table: &MinuteTable, column: &str, days: &[Date]) -> Vec<f32> {
    let col = table
        .column(column)
        .expect("required column checked at parse");
    let mut out = vec![f32::NAN; days.len() * MINUTES_PER_DAY];
    for (d, day) in days.iter().enumerate() {
        if let Some(td) = table.day_index(*day) {
            out[d * MINUTES_PER_DAY..(d + 1) * MINUTES_PER_DAY]
                .copy_from_slice(&col[td * MINUTES_PER_DAY..(td + 1) * MINUTES_PER_DAY]);
        }
    }
    out
}

fn median(mut v: Vec<f32>) -> Option<f32> {
    if v.is_empty() {
        return None;
    }
    v.sort_unstable_by(f32::total_cmp);
    Some(v[v.len() / 2])
}

/// `(day, zone, minute)` → index into the zone grids (zone-major inside a day).
fn zone_index(d: usize, z: usize, m: usize) -> usize {
    (d * ZONES + z) * MINUTES_PER_DAY + m
}

/// The zone grids read from the room tables (index [`zone_index`]), before the occupancy
/// fill ([`Record::assemble`]).
struct ZoneGrids {
    air_temp: Vec<f32>,
    rh: Vec<f32>,
    fan: Vec<u8>,
    occ_measured: Vec<f32>,
    water_flow: Vec<f32>,
    supply_t: Vec<f32>,
    return_t: Vec<f32>,
    /// `FCU_temp_feedback`: only the initial temperatures use it.
    fcu_temp: Vec<f32>,
}

/// The zone grids of the room tables, with each zone's quality counters and notes (zone by
/// zone, then the note on zones whose two air sensors are identical).
fn zone_grids(
    days: &[Date],
    rooms: &[RoomTable],
    notes: &mut Vec<String>,
) -> (ZoneGrids, Vec<ZoneQuality>) {
    let nd = days.len();
    let zn = nd * ZONES * MINUTES_PER_DAY;
    let mut air_temp = vec![f32::NAN; zn];
    let mut rh = vec![f32::NAN; zn];
    let mut fan = vec![FAN_UNKNOWN; zn];
    let mut occ_measured = vec![f32::NAN; zn];
    let mut water_flow = vec![f32::NAN; zn];
    let mut supply_t = vec![f32::NAN; zn];
    let mut return_t = vec![f32::NAN; zn];
    let mut fcu_temp = vec![f32::NAN; zn];
    let mut zones_q: Vec<ZoneQuality> = Vec::with_capacity(ZONES);
    let mut identical_sensors = Vec::new();

    for (z, room) in rooms.iter().enumerate() {
        let col = |name: &str| on_record_days(room, name, days);
        let t1 = col("room_temp1");
        let t2 = col("room_temp2");
        let h1 = col("room_RH1");
        let h2 = col("room_RH2");
        let onoff = col("FCU_onoff_feedback");
        let fanfb = col("FCU_fan_feedback");
        let occ = col("occupant_num");
        let wf = col("waterflow");
        let st = col("supply_temp");
        let rt = col("return_temp");
        let ft = col("FCU_temp_feedback");
        let mut zq = ZoneQuality {
            zone: z + 1,
            file: room.file().to_string(),
            days_absent: days
                .iter()
                .copied()
                .filter(|d| room.day_index(*d).is_none())
                .collect(),
            ..ZoneQuality::default()
        };
        let (mut both, mut differ) = (0usize, 0usize);
        let mut occ_sum = 0f64;
        let mut off = 0usize;
        let (mut t1_missing, mut t2_missing) = (0usize, 0usize);
        for d in 0..nd {
            for m in 0..MINUTES_PER_DAY {
                let k = d * MINUTES_PER_DAY + m;
                let o = zone_index(d, z, m);
                let (a, b) = (t1[k], t2[k]);
                air_temp[o] = match (a.is_nan(), b.is_nan()) {
                    (false, false) => 0.5 * (a + b),
                    (false, true) => a,
                    (true, false) => b,
                    (true, true) => f32::NAN,
                };
                if !a.is_nan() && !b.is_nan() {
                    both += 1;
                    differ += usize::from(a != b);
                }
                rh[o] = match (h1[k].is_nan(), h2[k].is_nan()) {
                    (false, false) => 0.5 * (h1[k] + h2[k]),
                    (false, true) => h1[k],
                    (true, false) => h2[k],
                    (true, true) => f32::NAN,
                };
                fan[o] = if onoff[k] == 0.0 {
                    0
                } else if onoff[k] == 1.0 && !fanfb[k].is_nan() {
                    fanfb[k] as u8
                } else {
                    FAN_UNKNOWN
                };
                occ_measured[o] = occ[k];
                water_flow[o] = wf[k];
                supply_t[o] = st[k];
                return_t[o] = rt[k];
                fcu_temp[o] = ft[k];
                if (WORK_START_MINUTE..WORK_END_MINUTE).contains(&m) {
                    zq.working_minutes += 1;
                    if !occ[k].is_nan() {
                        zq.occupancy_working_hours.measured += 1;
                        occ_sum += f64::from(occ[k]);
                    }
                    if fan[o] != FAN_UNKNOWN {
                        zq.fan_level_known += 1;
                        off += usize::from(fan[o] == 0);
                    }
                    match (a.is_nan(), b.is_nan()) {
                        (false, false) => zq.air_temp_both_sensors += 1,
                        (true, true) => zq.air_temp_missing += 1,
                        _ => zq.air_temp_one_sensor += 1,
                    }
                    t1_missing += usize::from(a.is_nan());
                    t2_missing += usize::from(b.is_nan());
                }
            }
        }
        let w = zq.working_minutes;
        zq.occupancy_mean_measured = (zq.occupancy_working_hours.measured > 0)
            .then(|| occ_sum / zq.occupancy_working_hours.measured as f64);
        zq.fcu_off_share = (zq.fan_level_known > 0).then(|| off as f64 / zq.fan_level_known as f64);
        if both > 0 && differ == 0 {
            identical_sensors.push(z + 1);
        }
        let zone = z + 1;
        if !zq.days_absent.is_empty() {
            let ds: Vec<String> = zq.days_absent.iter().map(|d| d.to_string()).collect();
            notes.push(format!(
                "zone {zone}: {} has no rows for {}: all its values are missing there",
                room.file(),
                ds.join(", ")
            ));
        }
        if occ.iter().all(|v| v.is_nan()) {
            notes.push(format!(
                "zone {zone}: no occupancy measured on any day (`occupant_num` empty \
                 throughout): occupancy is the {} profile at every minute",
                PROFILE_FILES[z]
            ));
        } else if zq.occupancy_working_hours.measured < w {
            notes.push(format!(
                "zone {zone}: occupancy missing on {} of working minutes (filled, see the zone table)",
                pct(w - zq.occupancy_working_hours.measured, w)
            ));
        }
        if fan
            .chunks(MINUTES_PER_DAY)
            .skip(z)
            .step_by(ZONES)
            .all(|c| c.iter().all(|&l| l == FAN_UNKNOWN))
        {
            notes.push(format!(
                "zone {zone}: no FCU feedback on any day (`FCU_onoff_feedback`, \
                 `FCU_fan_feedback` empty throughout): fan_level is None everywhere, the \
                 operators' fan levels for this zone are unknown"
            ));
        } else if zq.fan_level_known < w {
            notes.push(format!(
                "zone {zone}: applied fan level unknown on {} of working minutes",
                pct(w - zq.fan_level_known, w)
            ));
        }
        if zq.air_temp_missing + zq.air_temp_one_sensor > 0 {
            notes.push(format!(
                "zone {zone}: working minutes without room_temp1 {}, without room_temp2 {}, \
                 without either (air temperature None) {}",
                pct(t1_missing, w),
                pct(t2_missing, w),
                pct(zq.air_temp_missing, w)
            ));
        }
        zones_q.push(zq);
    }
    if !identical_sensors.is_empty() {
        notes.push(format!(
            "zones {}: room_temp1 and room_temp2 are identical wherever both are present \
             (one sensor exported twice); the air temperature is that sensor",
            identical_sensors
                .iter()
                .map(|z| z.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    (
        ZoneGrids {
            air_temp,
            rh,
            fan,
            occ_measured,
            water_flow,
            supply_t,
            return_t,
            fcu_temp,
        },
        zones_q,
    )
}

/// Notes on the water-flow regimes and the supply/return orientation, per zone.
fn water_notes(nd: usize, grids: &ZoneGrids, notes: &mut Vec<String>) {
    let ZoneGrids {
        fan,
        water_flow,
        supply_t,
        return_t,
        ..
    } = grids;
    let mut flows = Vec::new();
    let mut swapped = Vec::new();
    for z in 0..ZONES {
        let mut lo = f32::INFINITY;
        let mut hi = f32::NEG_INFINITY;
        let (mut s_on, mut r_on) = (Vec::new(), Vec::new());
        for d in 0..nd {
            for m in 0..MINUTES_PER_DAY {
                let o = zone_index(d, z, m);
                if !water_flow[o].is_nan() {
                    lo = lo.min(water_flow[o]);
                    hi = hi.max(water_flow[o]);
                }
                if fan[o] != FAN_UNKNOWN && fan[o] > 0 {
                    if !supply_t[o].is_nan() {
                        s_on.push(supply_t[o]);
                    }
                    if !return_t[o].is_nan() {
                        r_on.push(return_t[o]);
                    }
                }
            }
        }
        if lo <= hi {
            flows.push(format!("zone {} {lo}..{hi}", z + 1));
        }
        if let (Some(s), Some(r)) = (median(s_on), median(r_on)) {
            if s > r + 2.0 {
                swapped.push(format!("zone {} (median {s} vs {r} °C)", z + 1));
            }
        }
    }
    notes.push(format!(
        "waterflow has no documented unit; ranges: {} (two regimes: not one unit or sensor type)",
        flows.join(", ")
    ));
    if !swapped.is_empty() {
        notes.push(format!(
            "supply_temp above return_temp while the FCU runs in {}: the sensors look \
             swapped; returned as recorded",
            swapped.join(", ")
        ));
    }
}

/// Notes on each file's columns without a plausible value or with many implausible ones, and
/// on its repaired dates.
fn file_notes(files: &[FileQuality], notes: &mut Vec<String>) {
    for f in files {
        for c in &f.columns {
            if c.implausible > 0 && c.values == 0 {
                notes.push(format!(
                    "{}: `{}` has no plausible value: all {} numbers lie in {}..{} \
                     (outside {}..{} {}) and are set missing",
                    f.file,
                    c.name,
                    c.implausible,
                    c.implausible_min.unwrap_or(f64::NAN),
                    c.implausible_max.unwrap_or(f64::NAN),
                    c.plausible_range.as_ref().map_or(f64::NAN, |r| r.min),
                    c.plausible_range.as_ref().map_or(f64::NAN, |r| r.max),
                    c.plausible_range.as_ref().map_or("", |r| r.unit.as_str()),
                ));
            } else if c.implausible * 20 > c.values + c.implausible {
                notes.push(format!(
                    "{}: `{}`: {} of {} numbers implausible ({}..{}), set missing",
                    f.file,
                    c.name,
                    c.implausible,
                    c.values + c.implausible,
                    c.implausible_min.unwrap_or(f64::NAN),
                    c.implausible_max.unwrap_or(f64::NAN),
                ));
            }
        }
        if let Some(r) = &f.date_repair {
            if r.applied && !r.blocks.is_empty() {
                notes.push(format!(
                    "{}: {} rows with an empty date and {} rows repeating an earlier day's \
                     date were dated from their position ({} blocks, listed above)",
                    f.file,
                    r.empty_or_bad_date_rows,
                    r.relabelled_rows,
                    r.blocks.len()
                ));
            }
        }
    }
}

/// The occupancy fill (see the module docs): the filled grid and each value's source (the
/// record day it came from, or `OCC_PROFILE`), counted per zone into `zones_q`.
fn fill_occupancy(
    days: &[Date],
    occ_measured: &[f32],
    profiles: &[Vec<f32>],
    zones_q: &mut [ZoneQuality],
) -> (Vec<f32>, Vec<u16>) {
    let nd = days.len();
    let zn = nd * ZONES * MINUTES_PER_DAY;
    let mut occ = occ_measured.to_vec();
    let mut occ_src: Vec<u16> = (0..zn)
        .map(|o| ((o / MINUTES_PER_DAY / ZONES) as u16).min(OCC_PROFILE - 1))
        .collect();
    // Donor order per day: same kind (weekday / weekend), nearest, earlier first.
    let donors: Vec<Vec<usize>> = (0..nd)
        .map(|d| {
            let mut v: Vec<usize> = (0..nd).filter(|&e| e != d).collect();
            v.sort_by_key(|&e| {
                let dist = days[e].days_since_epoch() - days[d].days_since_epoch();
                (
                    days[e].is_weekend() != days[d].is_weekend(),
                    dist.abs(),
                    dist > 0,
                )
            });
            v
        })
        .collect();
    for z in 0..ZONES {
        for (d, day_donors) in donors.iter().enumerate() {
            for m in 0..MINUTES_PER_DAY {
                let o = zone_index(d, z, m);
                let work = (WORK_START_MINUTE..WORK_END_MINUTE).contains(&m);
                let zq = &mut zones_q[z];
                if !occ[o].is_nan() {
                    zq.occupancy_all_day.measured += 1;
                    continue;
                }
                if let Some(&e) = day_donors
                    .iter()
                    .find(|&&e| !occ_measured[zone_index(e, z, m)].is_nan())
                {
                    occ[o] = occ_measured[zone_index(e, z, m)];
                    occ_src[o] = e as u16;
                    zq.occupancy_all_day.same_minute_other_day += 1;
                    if work {
                        zq.occupancy_working_hours.same_minute_other_day += 1;
                    }
                } else {
                    occ[o] = profiles[z][m];
                    occ_src[o] = OCC_PROFILE;
                    zq.occupancy_all_day.profile += 1;
                    if work {
                        zq.occupancy_working_hours.profile += 1;
                    }
                }
            }
        }
    }
    (occ, occ_src)
}

/// The outdoor temperature of every minute (the fill rules of the module docs), each
/// minute's source, and how often each rule was used.
fn outdoor_temps(
    days: &[Date],
    pump: &MinuteTable,
    weather: &Weather,
) -> (Vec<f32>, Vec<u8>, OutdoorFill) {
    let nd = days.len();
    let measured_ot = on_record_days(pump, "outdoor_temp", days);
    let mut outdoor = measured_ot.clone();
    let mut outdoor_src = vec![0u8; nd * MINUTES_PER_DAY];
    let mut of = OutdoorFill::default();
    for (d, date) in days.iter().enumerate() {
        let base = d * MINUTES_PER_DAY;
        let day = &measured_ot[base..base + MINUTES_PER_DAY];
        let mut m = 0;
        while m < MINUTES_PER_DAY {
            if !day[m].is_nan() {
                of.measured += 1;
                m += 1;
                continue;
            }
            let a = m;
            while m < MINUTES_PER_DAY && day[m].is_nan() {
                m += 1;
            }
            let b = m; // gap [a, b)
            let left = a.checked_sub(1).map(|i| day[i]);
            let right = (b < MINUTES_PER_DAY).then(|| day[b]);
            let short = b - a <= MAX_OUTDOOR_GAP_MIN;
            for g in a..b {
                let (v, s) = match (short, left, right) {
                    (true, Some(l), Some(r)) => {
                        let t = (g + 1 - a) as f32 / (b - a + 1) as f32;
                        of.interpolated += 1;
                        (l + (r - l) * t, 1)
                    }
                    (true, Some(x), None) | (true, None, Some(x)) => {
                        of.held += 1;
                        (x, 2)
                    }
                    _ => {
                        of.weather += 1;
                        (weather.at(date.day_of_year(), g).dry_bulb_c as f32, 3)
                    }
                };
                outdoor[base + g] = v;
                outdoor_src[base + g] = s;
            }
        }
    }
    (outdoor, outdoor_src, of)
}

/// Notes on the pump's power meter and its frequency feedback while off.
fn pump_notes(pump_power: &[f32], pump_freq: &[f32], pump_on: &[f32], notes: &mut Vec<String>) {
    let running: Vec<f32> = pump_power
        .iter()
        .zip(pump_on)
        .filter(|(p, on)| **on == 1.0 && **p > 2.0)
        .map(|(p, _)| *p)
        .collect();
    let off_minutes = pump_on.iter().filter(|&&x| x == 0.0).count();
    let off_freq = pump_on
        .iter()
        .zip(pump_freq)
        .filter(|(on, f)| **on == 0.0 && **f > 0.0)
        .count();
    if let Some(med) = median(running) {
        notes.push(format!(
            "pump Active_power (kW, consistent with the Active_energy counter) has a \
             median of {med} kW while running, above the pump's rated 3.0 kW: the meter \
             likely covers more than the pump"
        ));
    }
    if off_freq > 0 {
        notes.push(format!(
            "pump_frequency_feedback stays above 0 Hz on {off_freq} of {off_minutes} \
             minutes with pump_onoff_feedback = 0 (it holds the last setpoint): use pump_on"
        ));
    }
}

/// The initial zone temperatures at 09:00 of every day (the rules of the module docs).
struct InitialTemps {
    initial: Vec<[f64; ZONES]>,
    initial_src: Vec<[InitialTempSource; ZONES]>,
    /// The zone-days that did not use the 09:00 reading.
    fills: Vec<InitialTempFill>,
    /// How often each rule was used.
    rules: Vec<(InitialTempSource, usize)>,
}

fn initial_temps(
    days: &[Date],
    air_temp: &[f32],
    fcu_temp: &[f32],
    outdoor: &[f32],
) -> InitialTemps {
    let nd = days.len();
    let mut initial = vec![[0f64; ZONES]; nd];
    let mut initial_src = vec![[InitialTempSource::Sensor; ZONES]; nd];
    let mut fills = Vec::new();
    let window = |grid: &[f32], d: usize, z: usize| -> Option<f32> {
        (0..=INITIAL_TEMP_WINDOW_MIN).find_map(|k| {
            [WORK_START_MINUTE - k, WORK_START_MINUTE + k]
                .into_iter()
                .map(|m| grid[zone_index(d, z, m)])
                .find(|v| !v.is_nan())
        })
    };
    for d in 0..nd {
        let mut pending = Vec::new();
        let mut sensor_vals = Vec::new();
        for z in 0..ZONES {
            let at = air_temp[zone_index(d, z, WORK_START_MINUTE)];
            let (v, s) = if !at.is_nan() {
                (Some(at), InitialTempSource::Sensor)
            } else if let Some(v) = window(air_temp, d, z) {
                (Some(v), InitialTempSource::NearbyMinute)
            } else if let Some(v) = window(fcu_temp, d, z) {
                (Some(v), InitialTempSource::FcuSensor)
            } else {
                (None, InitialTempSource::OtherZonesMean)
            };
            initial_src[d][z] = s;
            match v {
                Some(v) => {
                    initial[d][z] = f64::from(v);
                    if matches!(
                        s,
                        InitialTempSource::Sensor | InitialTempSource::NearbyMinute
                    ) {
                        sensor_vals.push(f64::from(v));
                    }
                }
                None => pending.push(z),
            }
        }
        for z in pending {
            if sensor_vals.is_empty() {
                initial[d][z] = f64::from(outdoor[d * MINUTES_PER_DAY + WORK_START_MINUTE]);
                initial_src[d][z] = InitialTempSource::Outdoor;
            } else {
                initial[d][z] = sensor_vals.iter().sum::<f64>() / sensor_vals.len() as f64;
            }
        }
        for z in 0..ZONES {
            if initial_src[d][z] != InitialTempSource::Sensor {
                fills.push(InitialTempFill {
                    day: days[d],
                    zone: z + 1,
                    source: initial_src[d][z],
                    value_c: initial[d][z],
                });
            }
        }
    }
    let initial_temp_rules = [
        InitialTempSource::Sensor,
        InitialTempSource::NearbyMinute,
        InitialTempSource::FcuSensor,
        InitialTempSource::OtherZonesMean,
        InitialTempSource::Outdoor,
    ]
    .into_iter()
    .map(|s| (s, initial_src.iter().flatten().filter(|&&x| x == s).count()))
    .collect();
    InitialTemps {
        initial,
        initial_src,
        fills,
        rules: initial_temp_rules,
    }
}

impl Record {
    /// Loads the main record from `src`; bad rows are dropped and counted
    /// ([`BadRowPolicy::DropAndCount`]), the heat pump's lost dates repaired from position.
    pub fn load(src: &DataSource) -> Result<Record, RecordError> {
        Record::load_with_policy(src, BadRowPolicy::DropAndCount)
    }

    /// As [`Record::load`], with the row policy of every per-minute file and profile.
    /// `BadRowPolicy::Error` fails on the embedded record (the heat pump file's empty dates).
    pub fn load_with_policy(src: &DataSource, policy: BadRowPolicy) -> Result<Record, RecordError> {
        let t0 = std::time::Instant::now();
        // Rooms and pump in parallel; errors reported in file order.
        let mut minute_files: Vec<(&str, &TableSpec)> =
            ROOM_FILES.iter().map(|f| (*f, &ROOM_SPEC)).collect();
        minute_files.push((PUMP_FILE, &PUMP_SPEC));
        let parsed: Vec<Result<(MinuteTable, FileQuality), RecordError>> = minute_files
            .par_iter()
            .map(|(rel, spec)| {
                let (name, bytes) = src.read_named(rel)?;
                load_minute_csv(&name, &bytes, spec, policy, None)
            })
            .collect();
        let mut rooms = Vec::with_capacity(ZONES);
        let mut files = Vec::with_capacity(ZONES + 2);
        for r in parsed {
            let (t, q) = r?;
            rooms.push(t);
            files.push(q);
        }
        let pump = rooms.pop().expect("pump parsed");

        let mut days: Vec<Date> = rooms
            .iter()
            .chain(std::iter::once(&pump))
            .flat_map(|t| t.days().iter().copied())
            .collect();
        days.sort_unstable();
        days.dedup();

        let (hp_name, hp_bytes) = src.read_named(HEATPUMP_FILE)?;
        let (heatpump, hq) = load_minute_csv(
            &hp_name,
            &hp_bytes,
            &HEATPUMP_SPEC,
            policy,
            Some(DateRepair { days: &days }),
        )?;
        files.push(hq);

        let (w_name, w_bytes) = src.read_named(WEATHER_FILE)?;
        let weather = Weather::parse(&w_name, &w_bytes)?;
        let mut profiles = Vec::with_capacity(ZONES);
        let mut profile_q = Vec::with_capacity(ZONES);
        for rel in PROFILE_FILES {
            let (name, bytes) = src.read_named(rel)?;
            let (p, q) = parse_profile(&name, &bytes, policy)?;
            profiles.push(p);
            profile_q.push(q);
        }

        let source = match src {
            DataSource::Embedded => "embedded copy of data/building-2021-08".to_string(),
            DataSource::Dir(d) => format!("directory {}", d.display()),
        };
        let rec = Record::assemble(
            days, rooms, pump, heatpump, weather, profiles, files, profile_q, source, w_name,
        );
        tracing::debug!(
            elapsed_ms = t0.elapsed().as_secs_f64() * 1e3,
            days = rec.days.len(),
            "building record loaded"
        );
        Ok(rec)
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        days: Vec<Date>,
        rooms: Vec<RoomTable>,
        pump: MinuteTable,
        heatpump: MinuteTable,
        weather: Weather,
        profiles: Vec<Vec<f32>>,
        files: Vec<FileQuality>,
        profile_q: Vec<ProfileQuality>,
        source: String,
        weather_file: String,
    ) -> Record {
        let nd = days.len();
        let mut notes: Vec<String> = vec![
            "applied fan level = FCU_onoff_feedback × FCU_fan_feedback (README); on/off = 0 \
             gives level 0 even where the fan feedback is absent"
                .to_string(),
        ];
        let (grids, mut zones_q) = zone_grids(&days, &rooms, &mut notes);

        // Water flow regimes and supply/return orientation, per zone.
        water_notes(nd, &grids, &mut notes);
        file_notes(&files, &mut notes);

        // Occupancy fill.
        let (occ, occ_src) = fill_occupancy(&days, &grids.occ_measured, &profiles, &mut zones_q);

        // Plant.
        let (outdoor, outdoor_src, of) = outdoor_temps(&days, &pump, &weather);
        let pump_power = on_record_days(&pump, "Active_power", &days);
        let pump_freq = on_record_days(&pump, "pump_frequency_feedback", &days);
        let pump_on = on_record_days(&pump, "pump_onoff_feedback", &days);
        let supply_water = on_record_days(&heatpump, "heatpump_supplytemp_feedback", &days);
        pump_notes(&pump_power, &pump_freq, &pump_on, &mut notes);

        // Initial temperatures at 09:00.
        let initial = initial_temps(&days, &grids.air_temp, &grids.fcu_temp, &outdoor);

        let ZoneGrids {
            air_temp,
            rh,
            fan,
            occ_measured,
            water_flow,
            supply_t,
            return_t,
            fcu_temp: _,
        } = grids;
        let quality = QualityReport {
            source,
            days: days.clone(),
            files,
            profiles: profile_q,
            weather: WeatherQuality {
                file: weather_file,
                rows: weather.hours(),
            },
            zones: zones_q,
            outdoor_temp: of,
            initial_temp_rules: initial.rules,
            initial_temp_fills: initial.fills,
            notes,
        };
        Record {
            days,
            rooms,
            pump,
            heatpump,
            weather,
            profiles,
            air_temp,
            rh,
            fan,
            occ_measured,
            occ,
            occ_src,
            water_flow,
            supply_t,
            return_t,
            outdoor,
            outdoor_src,
            pump_power,
            pump_freq,
            pump_on,
            supply_water,
            initial: initial.initial,
            initial_src: initial.initial_src,
            quality,
        }
    }

    #[inline]
    fn zi(&self, day: usize, zone: usize, minute: usize) -> usize {
        debug_assert!(day < self.days.len() && zone < ZONES && minute < MINUTES_PER_DAY);
        (day * ZONES + zone) * MINUTES_PER_DAY + minute
    }
    #[inline]
    fn pi(&self, day: usize, minute: usize) -> usize {
        debug_assert!(day < self.days.len() && minute < MINUTES_PER_DAY);
        day * MINUTES_PER_DAY + minute
    }

    /// Days present (sorted). Day indices of all accessors index this list.
    pub fn days(&self) -> &[Date] {
        &self.days
    }
    /// Index of `d` in [`Record::days`]; [`RecordError::UnknownDay`] (listing the available
    /// days) if the record does not contain it.
    pub fn day_index(&self, d: Date) -> Result<usize, RecordError> {
        self.days
            .binary_search(&d)
            .map_err(|_| RecordError::UnknownDay {
                day: d,
                available: self.days.clone(),
            })
    }
    pub fn quality(&self) -> &QualityReport {
        &self.quality
    }
    pub fn weather(&self) -> &Weather {
        &self.weather
    }
    /// The weather file at this record day and minute.
    pub fn weather_at(&self, day: usize, minute: usize) -> WeatherPoint {
        self.weather.at(self.days[day].day_of_year(), minute)
    }

    // All per-minute accessors: `day` indexes `days()`, `zone` 0..7, `minute` 0..1440;
    // out-of-range indices panic.

    /// Room air temperature (°C): mean of the two sensors, or the one present; `None` if both
    /// are missing.
    #[inline]
    pub fn room_air_temp_c(&self, day: usize, zone: usize, minute: usize) -> Option<f64> {
        opt(self.air_temp[self.zi(day, zone, minute)])
    }
    /// Applied fan level 0..3 (`FCU_onoff_feedback × FCU_fan_feedback`); `None` where unknown.
    #[inline]
    pub fn fan_level(&self, day: usize, zone: usize, minute: usize) -> Option<u8> {
        let l = self.fan[self.zi(day, zone, minute)];
        (l != FAN_UNKNOWN).then_some(l)
    }
    /// Occupancy (people), always defined: measured, else filled (see the module docs).
    #[inline]
    pub fn occupancy(&self, day: usize, zone: usize, minute: usize) -> f64 {
        f64::from(self.occ[self.zi(day, zone, minute)])
    }
    /// The measured occupancy only (before any fill).
    #[inline]
    pub fn occupancy_measured(&self, day: usize, zone: usize, minute: usize) -> Option<f64> {
        opt(self.occ_measured[self.zi(day, zone, minute)])
    }
    /// Which rule gave [`Record::occupancy`].
    pub fn occupancy_source(&self, day: usize, zone: usize, minute: usize) -> OccupancySource {
        match self.occ_src[self.zi(day, zone, minute)] {
            OCC_PROFILE => OccupancySource::Profile,
            e if usize::from(e) == day => OccupancySource::Measured,
            e => OccupancySource::SameMinuteOtherDay(usize::from(e)),
        }
    }
    /// Outdoor temperature (°C), always defined: measured `outdoor_temp`, else filled.
    #[inline]
    pub fn outdoor_temp_c(&self, day: usize, minute: usize) -> f64 {
        f64::from(self.outdoor[self.pi(day, minute)])
    }
    pub fn outdoor_source(&self, day: usize, minute: usize) -> OutdoorSource {
        match self.outdoor_src[self.pi(day, minute)] {
            0 => OutdoorSource::Measured,
            1 => OutdoorSource::Interpolated,
            2 => OutdoorSource::Held,
            _ => OutdoorSource::Weather,
        }
    }
    /// Pump meter `Active_power`, kW (see the module docs: reads ~9 kW while running).
    #[inline]
    pub fn pump_power_kw(&self, day: usize, minute: usize) -> Option<f64> {
        opt(self.pump_power[self.pi(day, minute)])
    }
    /// `pump_frequency_feedback`, Hz (holds the last setpoint while the pump is off).
    #[inline]
    pub fn pump_freq_hz(&self, day: usize, minute: usize) -> Option<f64> {
        opt(self.pump_freq[self.pi(day, minute)])
    }
    /// `pump_onoff_feedback`.
    #[inline]
    pub fn pump_on(&self, day: usize, minute: usize) -> Option<bool> {
        opt(self.pump_on[self.pi(day, minute)]).map(|v| v == 1.0)
    }
    /// The heat pump's `heatpump_workingmode_feedback` (optional column; this record: 1 =
    /// cooling 08:25-17:45 on every day, 8 otherwise). `None` where missing or absent.
    pub fn heat_pump_mode(&self, day: usize, minute: usize) -> Option<f64> {
        let col = self
            .heatpump
            .column_index("heatpump_workingmode_feedback")?;
        let td = self.heatpump.day_index(self.days[day])?;
        self.heatpump.value(col, td, minute)
    }
    /// Whether the heat pump could cool: the pump runs (`pump_on`) and, where the record
    /// has a working mode, the mode is cooling (1). `None` where the pump state is missing.
    pub fn heat_pump_on(&self, day: usize, minute: usize) -> Option<bool> {
        let pump = self.pump_on(day, minute)?;
        Some(pump && self.heat_pump_mode(day, minute).is_none_or(|m| m == 1.0))
    }
    /// Heat pump supply water temperature `heatpump_supplytemp_feedback` (°C, 1 °C steps,
    /// 3..40 °C accepted). While the plant is off it drifts to ambient (19..29 °C).
    #[inline]
    pub fn supply_water_temp_c(&self, day: usize, minute: usize) -> Option<f64> {
        opt(self.supply_water[self.pi(day, minute)])
    }
    zone_columns! {
        /// `waterflow` of the zone's FCU coil, as recorded (unit undocumented, see module docs).
        room_water_flow: water_flow;
        /// Relative humidity (%): mean of `room_RH1`/`room_RH2`, or the one present.
        room_rh_pct: rh;
        /// The zone's FCU `supply_temp` (°C, 3..40 accepted; rooms 1, 7 look swapped).
        room_supply_water_temp_c: supply_t;
        /// The zone's FCU `return_temp` (°C, 3..40 accepted; room 6's is all missing).
        room_return_water_temp_c: return_t;
    }
    /// Initial zone temperatures (°C) at 09:00 of `day`, always defined (module docs).
    pub fn initial_zone_temps_c(&self, day: usize) -> [f64; ZONES] {
        self.initial[day]
    }
    /// The rules that gave [`Record::initial_zone_temps_c`].
    pub fn initial_zone_temp_sources(&self, day: usize) -> [InitialTempSource; ZONES] {
        self.initial_src[day]
    }
    /// The zone's one-day occupancy profile (1,440 counts).
    pub fn occupancy_profile(&self, zone: usize) -> &[f32] {
        &self.profiles[zone]
    }
    /// The full parsed room file of `zone` (all 22 value columns). Its day indices are the
    /// table's own ([`MinuteTable::day_index`]); room 3's lacks 2021-08-14.
    pub fn room_table(&self, zone: usize) -> &RoomTable {
        &self.rooms[zone]
    }
    pub fn pump_table(&self) -> &MinuteTable {
        &self.pump
    }
    pub fn heatpump_table(&self) -> &MinuteTable {
        &self.heatpump
    }
}

fn pct(n: usize, d: usize) -> String {
    if d == 0 {
        "—".to_string()
    } else {
        format!("{:.1}%", 100.0 * n as f64 / d as f64)
    }
}
