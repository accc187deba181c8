//! Recorded-day episodes: everything a day of the record drives, precomputed per minute.
//!
//! An episode replays one working day (09:00–19:00 by default): its measured outdoor
//! temperature, its per-zone occupancy (with the record's documented fills, see
//! [`crate::record`]), solar irradiance from the weather file resolved onto each zone's
//! wall orientation, the recorded supply-water temperature, and for comparison the logged
//! fan levels and zone temperatures. Built once per day; resets are then free.

use std::sync::Arc;

use hvacrl_config::{Config, MpcConfig, SupplyWaterSource};

use crate::record::{Date, Record};
use crate::thermal::Site;
use crate::{SimError, N_ZONES};

/// Recorded supply-water temperatures outside this range (°C) are sensor faults; inside
/// it they are used as they are, including the 19–29 °C of an idle heat pump (the coils
/// then do little, as they did).
const PLAUSIBLE_SUPPLY_WATER_C: std::ops::RangeInclusive<f64> = 3.0..=35.0;

/// The recorded supply-water temperature at `minute` of `day` where plausible, else
/// `fallback` (°C). The one rule for every reader of the record's supply water.
pub fn recorded_supply_water_c(record: &Record, day: usize, minute: usize, fallback: f64) -> f64 {
    record
        .supply_water_temp_c(day, minute)
        .filter(|t| PLAUSIBLE_SUPPLY_WATER_C.contains(t))
        .unwrap_or(fallback)
}

/// Zone temperatures at the episode start: the record's documented 09:00 values when the
/// episode starts at 09:00; otherwise each zone's reading at `start` (or the nearest within
/// 30 minutes), falling back to the 09:00 value.
fn initial_temps(record: &Record, day: usize, start: usize) -> [f64; N_ZONES] {
    let at_nine = record.initial_zone_temps_c(day);
    if start == crate::record::WORK_START_MINUTE {
        return at_nine;
    }
    std::array::from_fn(|z| {
        (0..=30usize)
            .flat_map(|d| [start.checked_sub(d), Some(start + d).filter(|&m| m < 1440)])
            .flatten()
            .find_map(|m| record.room_air_temp_c(day, z, m))
            .unwrap_or(at_nine[z])
    })
}

/// The error model of a weather forecast made from the recorded day (`[mpc]
/// outdoor_error_c`, `irradiance_error`): at a lead of `lead_min` minutes the outdoor
/// temperature is off by `σ_T·√(lead / 1 h)·z` and the irradiance scaled by
/// `max(0, 1 + σ_I·√(lead / 1 h)·z')`, with `z`, `z'` standard normal, drawn by the caller
/// once per forecast. `mpc-forecast` plans with it and the observation's forecast block is
/// told the weather by it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ForecastError {
    /// σ_T, °C at an hour's lead.
    pub outdoor_c: f64,
    /// σ_I, relative, at an hour's lead.
    pub irradiance: f64,
}

impl ForecastError {
    /// The error model of `[mpc]`.
    pub fn of(cfg: &MpcConfig) -> ForecastError {
        ForecastError {
            outdoor_c: cfg.outdoor_error_c,
            irradiance: cfg.irradiance_error,
        }
    }

    /// The forecast of a recorded outdoor temperature `lead_min` minutes ahead.
    pub fn outdoor_c(&self, recorded_c: f64, lead_min: f64, z: f64) -> f64 {
        recorded_c + self.outdoor_c * (lead_min / 60.0).sqrt() * z
    }

    /// The factor on the recorded irradiance `lead_min` minutes ahead.
    pub fn irradiance_gain(&self, lead_min: f64, z: f64) -> f64 {
        (1.0 + self.irradiance * (lead_min / 60.0).sqrt() * z).max(0.0)
    }
}

/// One recorded day's drivers, minute by minute from the episode start.
#[derive(Clone, Debug)]
pub struct DayDrivers {
    /// The day.
    pub date: Date,
    /// Index of the day in the record.
    pub record_day: usize,
    /// Day of year, 1-based.
    pub day_of_year: u32,
    /// Minute of the day of index 0.
    pub start_minute: u32,
    /// Outdoor temperature, °C.
    pub outdoor_c: Vec<f64>,
    /// Irradiance on each zone's outer wall, W/m².
    pub wall_irradiance_w_m2: Vec<[f64; N_ZONES]>,
    /// Occupants per zone.
    pub occupancy: Vec<[f64; N_ZONES]>,
    /// Supply water the plant delivers under the config's supply-water source, °C.
    pub supply_water_c: Vec<f64>,
    /// The recorded supply water (plausible values; else the fixed setpoint), °C.
    pub record_supply_water_c: Vec<f64>,
    /// Logged fan levels (None where the record has none).
    pub record_levels: Vec<[Option<u8>; N_ZONES]>,
    /// Recorded zone air temperatures.
    pub record_temps_c: Vec<[Option<f64>; N_ZONES]>,
    /// The recorded pump schedule (`pump_onoff_feedback`; None where missing).
    pub record_pump_on: Vec<Option<bool>>,
    /// The recorded heat-pump schedule: pump on and working mode cooling
    /// ([`Record::heat_pump_on`]; None where missing).
    pub record_heat_pump_on: Vec<Option<bool>>,
    /// The heat pump's meter (`pump_1` `Active_power`, kW; None where missing).
    pub record_meter_kw: Vec<Option<f64>>,
    /// Zone temperatures at the episode start, °C.
    pub initial_temps_c: [f64; N_ZONES],
}

impl DayDrivers {
    /// Precompute day `record_day` of `record` for the episode window of `cfg`.
    pub fn build(record: &Record, record_day: usize, cfg: &Config) -> DayDrivers {
        let date = record.days()[record_day];
        let doy = date.day_of_year();
        let site = Site::new(&cfg.site);
        let start = cfg.episodes.start_minute as usize;
        // Drivers cover the episode's end minute too: the last control step's comfort and
        // observation are evaluated there (19:00 by default).
        let end = (cfg.episodes.end_minute as usize + 1).min(1440);
        let azimuths: [f64; N_ZONES] =
            std::array::from_fn(|z| cfg.zones.wall_orientation[z].azimuth_deg());
        let n = end - start;
        let mut d = DayDrivers {
            date,
            record_day,
            day_of_year: doy,
            start_minute: start as u32,
            outdoor_c: Vec::with_capacity(n),
            wall_irradiance_w_m2: Vec::with_capacity(n),
            occupancy: Vec::with_capacity(n),
            supply_water_c: Vec::with_capacity(n),
            record_supply_water_c: Vec::with_capacity(n),
            record_levels: Vec::with_capacity(n),
            record_temps_c: Vec::with_capacity(n),
            record_pump_on: Vec::with_capacity(n),
            record_heat_pump_on: Vec::with_capacity(n),
            record_meter_kw: Vec::with_capacity(n),
            initial_temps_c: initial_temps(record, record_day, start),
        };
        let fixed = cfg.plant.supply_water_c;
        for m in start..end {
            d.outdoor_c.push(record.outdoor_temp_c(record_day, m));
            let w = record.weather_at(record_day, m);
            // Irradiance at the middle of the minute.
            let sun = site.sun(doy, m as f64 + 0.5);
            d.wall_irradiance_w_m2.push(std::array::from_fn(|z| {
                site.vertical_irradiance(
                    sun,
                    w.global_horizontal_w_m2,
                    w.diffuse_horizontal_w_m2,
                    azimuths[z],
                )
            }));
            d.occupancy
                .push(std::array::from_fn(|z| record.occupancy(record_day, z, m)));
            let recorded = recorded_supply_water_c(record, record_day, m, fixed);
            d.record_supply_water_c.push(recorded);
            d.supply_water_c.push(match cfg.plant.supply_water_source {
                SupplyWaterSource::Fixed => fixed,
                SupplyWaterSource::Record => recorded,
            });
            d.record_levels
                .push(std::array::from_fn(|z| record.fan_level(record_day, z, m)));
            d.record_temps_c.push(std::array::from_fn(|z| {
                record.room_air_temp_c(record_day, z, m)
            }));
            d.record_pump_on.push(record.pump_on(record_day, m));
            d.record_heat_pump_on
                .push(record.heat_pump_on(record_day, m));
            d.record_meter_kw.push(record.pump_power_kw(record_day, m));
        }
        d
    }

    /// Minutes in the episode.
    pub fn minutes(&self) -> usize {
        self.outdoor_c.len()
    }

    /// The recorded plant schedule at minute `m` of the episode.
    pub fn scheduled(&self, m: usize) -> crate::building::Scheduled {
        crate::building::Scheduled {
            pump: self.record_pump_on[m],
            heat_pump: self.record_heat_pump_on[m],
        }
    }
}

/// The days an `[episodes]` list (`key`) names, each checked against the record; errors
/// name the key.
pub fn config_days(record: &Record, key: &str, list: &[String]) -> Result<Vec<Date>, SimError> {
    list.iter()
        .map(|s| {
            let d: Date = s.parse().map_err(|e| {
                SimError::InvalidInput(format!("episodes.{key}: {s:?} is not a date: {e}"))
            })?;
            record
                .day_index(d)
                .map_err(|e| SimError::InvalidInput(format!("episodes.{key}: {e}")))?;
            Ok(d)
        })
        .collect()
}

/// Every recorded day, precomputed, with the training / held-out split of the config.
#[derive(Clone, Debug)]
pub struct DayLibrary {
    days: Vec<Arc<DayDrivers>>,
    train: Vec<usize>,
    heldout: Vec<usize>,
}

impl DayLibrary {
    /// Build every day of `record` and split by `cfg.episodes`.
    pub fn build(record: &Record, cfg: &Config) -> Result<DayLibrary, SimError> {
        let heldout = config_days(record, "heldout_days", &cfg.episodes.heldout_days)?;
        let excluded = config_days(record, "excluded_days", &cfg.episodes.excluded_days)?;
        let days: Vec<Arc<DayDrivers>> = (0..record.days().len())
            .map(|i| Arc::new(DayDrivers::build(record, i, cfg)))
            .collect();
        let mut train = Vec::new();
        let mut held = Vec::new();
        for (i, d) in days.iter().enumerate() {
            if excluded.contains(&d.date) {
                continue;
            }
            if heldout.contains(&d.date) {
                held.push(i);
            } else {
                train.push(i);
            }
        }
        if train.is_empty() {
            return Err(SimError::InvalidInput(
                "episodes: no training days left after holding out and excluding days".into(),
            ));
        }
        Ok(DayLibrary {
            days,
            train,
            heldout: held,
        })
    }

    /// All days.
    pub fn days(&self) -> &[Arc<DayDrivers>] {
        &self.days
    }

    /// Indices of the training days.
    pub fn train(&self) -> &[usize] {
        &self.train
    }

    /// Indices of the held-out days.
    pub fn heldout(&self) -> &[usize] {
        &self.heldout
    }

    /// The day with this date.
    pub fn by_date(&self, date: Date) -> Result<usize, SimError> {
        self.days
            .iter()
            .position(|d| d.date == date)
            .ok_or_else(|| {
                let available: Vec<String> = self.days.iter().map(|d| d.date.to_string()).collect();
                SimError::InvalidInput(format!(
                    "day {date} is not in the record; available days: {}",
                    available.join(", ")
                ))
            })
    }

    /// The day `date` names (a command line's `flag`, for the messages), else the first
    /// held-out day.
    pub fn named_or_first_heldout(
        &self,
        flag: &str,
        date: Option<&str>,
    ) -> Result<usize, SimError> {
        match date {
            Some(d) => {
                let date: Date = d
                    .parse()
                    .map_err(|e| SimError::InvalidInput(format!("{flag} {d:?}: {e}")))?;
                self.by_date(date)
            }
            None => self.heldout.first().copied().ok_or_else(|| {
                SimError::InvalidInput(format!(
                    "no held-out day in [episodes] heldout_days; name one with {flag}"
                ))
            }),
        }
    }

    /// Day `i`.
    pub fn day(&self, i: usize) -> &Arc<DayDrivers> {
        &self.days[i]
    }
}

#[cfg(test)]
impl DayLibrary {
    /// The embedded record's library under `cfg` (tests).
    pub(crate) fn embedded(cfg: &Config) -> DayLibrary {
        let record = Record::load(&crate::record::DataSource::Embedded).unwrap();
        DayLibrary::build(&record, cfg).unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::DataSource;

    #[test]
    fn library_splits_days_by_config() {
        let cfg = Config::defaults();
        let record = Record::load(&DataSource::Embedded).unwrap();
        let lib = DayLibrary::build(&record, &cfg).unwrap();
        assert_eq!(lib.days().len(), 15);
        assert_eq!(lib.heldout().len(), 3);
        assert_eq!(lib.train().len(), 12);
        let d = lib.day(lib.heldout()[0]);
        assert_eq!(d.date.to_string(), "2021-08-12");
        // 09:00 through 19:00 inclusive: the last step is evaluated at 19:00.
        assert_eq!(d.minutes(), 601);
        assert!(d.outdoor_c.iter().all(|t| (15.0..45.0).contains(t)));
        // South walls (zones 1-3) get more sun than north walls (4-7) at noon.
        let noon = 12 * 60 - 540;
        assert!(d.wall_irradiance_w_m2[noon][0] > d.wall_irradiance_w_m2[noon][4]);

        let mut bad = cfg.clone();
        bad.episodes.heldout_days = vec!["2021-08-08".into()];
        let err = DayLibrary::build(&record, &bad).unwrap_err().to_string();
        assert!(err.contains("2021-08-08"), "{err}");
        assert!(lib.by_date("2021-09-01".parse().unwrap()).is_err());
    }
}
