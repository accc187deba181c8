//! The typical-year hourly weather file and the one-day occupancy profiles.

use super::date::{format_minute, parse_time_of_day};
use super::error::RecordError;
use super::quality::ProfileQuality;
use super::table::{field_count, numbered_lines, utf8_text, BadRowPolicy};
use super::MINUTES_PER_DAY;

/// Hours in the (non-leap) typical year of the weather file.
pub const HOURS_PER_YEAR: usize = 8760;

/// Weather at one instant.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct WeatherPoint {
    /// `DRY_BULB_T`, °C.
    pub dry_bulb_c: f64,
    /// `HORI_TOTAL_RAD`, global horizontal irradiance, W/m².
    pub global_horizontal_w_m2: f64,
    /// `HORI_SCATTER_RAD`, diffuse horizontal irradiance, W/m².
    pub diffuse_horizontal_w_m2: f64,
}

/// `weather/climate_hourly.csv`: 8,760 hourly rows of a typical (non-leap) year. Row *h*
/// (`HOUR` = *h*, 0-based) is the value at *h* hours after January 1 00:00, so day of year
/// *d* (1-based) at *HH*:00 is hour `(d − 1) × 24 + HH`; 2021-08-07 09:00 is hour 5241.
#[derive(Clone, Debug)]
pub struct Weather {
    dry_bulb: Vec<f32>,
    global: Vec<f32>,
    diffuse: Vec<f32>,
    /// Humidity ratio `DAMP`, g/kg.
    humidity_ratio: Vec<f32>,
}

impl Weather {
    /// Parses the weather file strictly: the header must have `HOUR`, `DRY_BULB_T`,
    /// `HORI_TOTAL_RAD`, `HORI_SCATTER_RAD` and `DAMP`; exactly 8,760 rows, row *i* with
    /// `HOUR` = *i*; every used cell a finite number. Any deviation is an error naming file,
    /// line and column (the file is a clean typical year; nothing is filled).
    pub fn parse(file: &str, bytes: &[u8]) -> Result<Weather, RecordError> {
        let text = utf8_text(file, bytes)?;
        let mut lines = numbered_lines(text);
        const NEED: [&str; 5] = [
            "HOUR",
            "DRY_BULB_T",
            "HORI_TOTAL_RAD",
            "HORI_SCATTER_RAD",
            "DAMP",
        ];
        let Some((_, header)) = lines.next() else {
            return Err(RecordError::Empty {
                file: file.to_string(),
                expected: format!("columns {}", NEED.join(", ")),
            });
        };
        let names: Vec<&str> = header.split(',').map(str::trim).collect();
        let mut idx = [0usize; 5];
        for (k, need) in NEED.iter().enumerate() {
            idx[k] = names
                .iter()
                .position(|n| n == need)
                .ok_or_else(|| RecordError::Header {
                    file: file.to_string(),
                    expected: format!("columns {} (`{need}` missing)", NEED.join(", ")),
                    found: header.to_string(),
                })?;
        }
        let mut w = Weather {
            dry_bulb: Vec::with_capacity(HOURS_PER_YEAR),
            global: Vec::with_capacity(HOURS_PER_YEAR),
            diffuse: Vec::with_capacity(HOURS_PER_YEAR),
            humidity_ratio: Vec::with_capacity(HOURS_PER_YEAR),
        };
        let mut cells: Vec<&str> = Vec::with_capacity(names.len());
        for (line, l) in lines {
            if l.trim().is_empty() {
                continue;
            }
            cells.clear();
            cells.extend(l.split(',').map(str::trim));
            if cells.len() != names.len() {
                return Err(RecordError::FieldCount {
                    file: file.to_string(),
                    line,
                    expected: names.len(),
                    found: cells.len(),
                });
            }
            let hour = w.dry_bulb.len();
            let h = cells[idx[0]];
            if h.parse::<usize>().ok() != Some(hour) {
                return Err(RecordError::WeatherHour {
                    file: file.to_string(),
                    line,
                    column: idx[0] + 1,
                    expected: hour,
                    found: h.to_string(),
                });
            }
            let mut vals = [0f32; 4];
            for k in 0..4 {
                let c = idx[k + 1];
                vals[k] = cells[c]
                    .parse::<f32>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| RecordError::BadNumber {
                        file: file.to_string(),
                        line,
                        column: c + 1,
                        column_name: names[c].to_string(),
                        value: cells[c].to_string(),
                    })?;
            }
            w.dry_bulb.push(vals[0]);
            w.global.push(vals[1]);
            w.diffuse.push(vals[2]);
            w.humidity_ratio.push(vals[3]);
        }
        if w.dry_bulb.len() != HOURS_PER_YEAR {
            return Err(RecordError::RowCount {
                file: file.to_string(),
                expected: HOURS_PER_YEAR,
                found: w.dry_bulb.len(),
            });
        }
        Ok(w)
    }

    /// Number of hourly rows (8,760).
    pub fn hours(&self) -> usize {
        self.dry_bulb.len()
    }

    /// The row of hour `h` (0-based hour of the year), exactly as in the file.
    pub fn hour(&self, h: usize) -> WeatherPoint {
        WeatherPoint {
            dry_bulb_c: f64::from(self.dry_bulb[h]),
            global_horizontal_w_m2: f64::from(self.global[h]),
            diffuse_horizontal_w_m2: f64::from(self.diffuse[h]),
        }
    }

    /// Humidity ratio (g/kg) at hour `h`.
    pub fn humidity_ratio_g_kg(&self, h: usize) -> f64 {
        f64::from(self.humidity_ratio[h])
    }

    /// The 0-based hour of the year of `day_of_year` (1-based) at `minute` (floor).
    pub fn hour_index(day_of_year: u32, minute: usize) -> usize {
        let d = day_of_year.clamp(1, 365) as usize - 1;
        (d * 24 + minute / 60) % HOURS_PER_YEAR
    }

    /// Weather at `minute` (0..1440) of `day_of_year` (1-based; day 366 of a leap year is
    /// read as day 365), linear in time between the hourly rows; after 23:00 of December 31
    /// it interpolates towards hour 0 (the year wraps).
    pub fn at(&self, day_of_year: u32, minute: usize) -> WeatherPoint {
        let h0 = Self::hour_index(day_of_year, minute);
        let h1 = (h0 + 1) % HOURS_PER_YEAR;
        let t = (minute % 60) as f32 / 60.0;
        let lerp = |v: &[f32]| f64::from(v[h0] + (v[h1] - v[h0]) * t);
        WeatherPoint {
            dry_bulb_c: lerp(&self.dry_bulb),
            global_horizontal_w_m2: lerp(&self.global),
            diffuse_horizontal_w_m2: lerp(&self.diffuse),
        }
    }
}

/// Parses `occupancy/oneday_room_N.csv` (`time,occupant_num`, one row per minute) into 1,440
/// counts. Rows with a wrong field count, a bad time, a non-numeric count, a count outside
/// 0..50 or a repeated minute: error under [`BadRowPolicy::Error`], else dropped and counted.
/// Minutes without a row are filled with the previous minute's value (minute 0: the first
/// minute that has one) and counted. (`oneday_room_1.csv` lacks 13:22 and 13:34.)
pub fn parse_profile(
    file: &str,
    bytes: &[u8],
    policy: BadRowPolicy,
) -> Result<(Vec<f32>, ProfileQuality), RecordError> {
    let text = utf8_text(file, bytes)?;
    let mut lines = numbered_lines(text);
    let expected = "`time,occupant_num`";
    let Some((_, header)) = lines.next() else {
        return Err(RecordError::Empty {
            file: file.to_string(),
            expected: expected.to_string(),
        });
    };
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    if names.len() != 2 || names[0] != "time" || names[1] != "occupant_num" {
        return Err(RecordError::Header {
            file: file.to_string(),
            expected: expected.to_string(),
            found: header.to_string(),
        });
    }
    let mut q = ProfileQuality {
        file: file.to_string(),
        ..ProfileQuality::default()
    };
    let mut v = vec![f32::NAN; MINUTES_PER_DAY];
    let mut first_line = vec![0usize; MINUTES_PER_DAY];
    let strict = policy == BadRowPolicy::Error;
    for (line, l) in lines {
        if l.trim().is_empty() {
            continue;
        }
        q.data_lines += 1;
        let found = field_count(l);
        if found != 2 {
            if strict {
                return Err(RecordError::FieldCount {
                    file: file.to_string(),
                    line,
                    expected: 2,
                    found,
                });
            }
            q.dropped_wrong_field_count += 1;
            continue;
        }
        let (t, c) = l.split_once(',').expect("two fields");
        let Some(m) = parse_time_of_day(t) else {
            if strict {
                return Err(RecordError::BadTime {
                    file: file.to_string(),
                    line,
                    column: 1,
                    value: t.to_string(),
                });
            }
            q.dropped_bad_time += 1;
            continue;
        };
        let m = usize::from(m);
        let bad_number = |column_name: &str| RecordError::BadNumber {
            file: file.to_string(),
            line,
            column: 2,
            column_name: column_name.to_string(),
            value: c.to_string(),
        };
        let val = match c.trim().parse::<f32>() {
            Ok(x) if x.is_finite() => x,
            _ => {
                if strict {
                    return Err(bad_number("occupant_num"));
                }
                q.dropped_non_numeric += 1;
                continue;
            }
        };
        if !(0.0..=50.0).contains(&val) {
            if strict {
                return Err(bad_number("occupant_num (0..50)"));
            }
            q.dropped_implausible += 1;
            continue;
        }
        if first_line[m] != 0 {
            if strict {
                return Err(RecordError::DuplicateMinute {
                    file: file.to_string(),
                    line,
                    first_line: first_line[m],
                    when: format_minute(m),
                });
            }
            q.dropped_duplicate_minute += 1;
            continue;
        }
        first_line[m] = line;
        v[m] = val;
        q.rows_used += 1;
    }
    let Some(first) = v.iter().copied().find(|x| !x.is_nan()) else {
        return Err(RecordError::NoRows {
            file: file.to_string(),
            reason: format!("{} data lines, none usable", q.data_lines),
        });
    };
    let mut last = first;
    for (m, x) in v.iter_mut().enumerate() {
        if x.is_nan() {
            *x = last;
            q.minutes_filled_from_neighbour += 1;
            if q.filled_minutes.len() < 32 {
                q.filled_minutes.push(format_minute(m));
            }
        } else {
            last = *x;
        }
    }
    Ok((v, q))
}
