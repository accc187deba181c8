//! The 5-minute state–action dataset mined from the record (the paper's SFT data source).
//!
//! One sample per control step of 09:00–19:00 of every recorded day: the state in the wire
//! layout ([`hvacrl_schema::layout`]) and the action the operators applied, per FCU. Each
//! column has an explicit rule for missing values:
//!
//! | column | rule |
//! | --- | --- |
//! | zone air temperature | the record's value at the step's minute (mean of the two sensors, or the one present); else the nearest recorded value within ±10 min; else missing (NaN): left out of kNN distances, shown as `?` in prompts |
//! | occupancy | the record's filled occupancy (measured, else the same minute of another day, else the zone's one-day profile; see `hvacrl data report`) |
//! | outdoor temperature | the record's filled outdoor temperature |
//! | previous levels | the action of the previous step; at 09:00 the level that ran most of 08:55–08:59; a zone whose level is unknown holds its last known level (0 if none) |
//! | time | sine and cosine of the time of day |
//! | plant | the recorded heat-pump supply temperature where plausible (the simulator's rule, [`hvacrl_sim::episode::recorded_supply_water_c`]), else the configured setpoint; the pump frequency while the pump is on (else 0) |
//! | action (per FCU) | the level (`onoff × fan` feedback) that ran most of the step's five minutes (ties to the higher level); unknown when the record has none of them |
//!
//! A step where no FCU's action is known cannot label anything and is dropped; the
//! [`DatasetReport`] counts every rule that fired.

use hvacrl_config::Config;
use hvacrl_schema::layout::{self, ObsWindow, StepFeatures, STEP_DIM, WINDOW};
use hvacrl_schema::N_ZONES;
use hvacrl_sim::episode::recorded_supply_water_c;
use hvacrl_sim::policy::majority_level;
use hvacrl_sim::record::{Date, Record};
use serde::{Deserialize, Serialize};

/// How far (minutes) a missing zone temperature may borrow a neighbouring reading.
pub const TEMP_FILL_WINDOW_MIN: usize = 10;

/// One control step of the record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// The day (YYYY-MM-DD).
    pub date: String,
    /// Index of the day in the record.
    pub record_day: usize,
    /// Control step within the day, 0..120.
    pub step: u32,
    /// Minute of the day at the step's start.
    pub minute: u32,
    /// The state at the step's start, wire layout ([`hvacrl_schema::layout`]); NaN = missing.
    pub features: Vec<f32>,
    /// The applied level per FCU (None = unknown).
    pub action: [Option<u8>; N_ZONES],
}

impl Sample {
    /// The features as a fixed array.
    pub fn step_features(&self) -> StepFeatures {
        let mut f = [f32::NAN; STEP_DIM];
        for (o, v) in f.iter_mut().zip(&self.features) {
            *o = *v;
        }
        f
    }
}

/// Counts of what the rules did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DatasetReport {
    /// Days in the record.
    pub days: usize,
    /// Control steps considered (days × steps per day).
    pub steps_considered: usize,
    /// Samples kept.
    pub samples: usize,
    /// Steps dropped because no FCU's action is known.
    pub dropped_no_action: usize,
    /// Zone temperatures taken from a reading within ±10 min, per zone.
    pub temp_filled_nearby: [usize; N_ZONES],
    /// Zone temperatures left missing, per zone.
    pub temp_missing: [usize; N_ZONES],
    /// Actions unknown, per FCU (over kept samples).
    pub action_unknown: [usize; N_ZONES],
    /// Supply-water temperatures taken from the config (record missing or implausible).
    pub supply_water_from_config: usize,
}

/// The dataset with its report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    pub samples: Vec<Sample>,
    pub report: DatasetReport,
}

/// The level that ran most of minutes `from..to` of zone `z` (ties to the higher level),
/// over the minutes with a logged level.
fn logged_majority(record: &Record, day: usize, z: usize, from: usize, to: usize) -> Option<u8> {
    majority_level((from..to.min(1440)).map(|m| record.fan_level(day, z, m)))
}

fn temp_near(record: &Record, day: usize, z: usize, m: usize) -> (Option<f64>, bool) {
    if let Some(t) = record.room_air_temp_c(day, z, m) {
        return (Some(t), false);
    }
    for d in 1..=TEMP_FILL_WINDOW_MIN {
        for mm in [m.checked_sub(d), Some(m + d).filter(|&x| x < 1440)]
            .into_iter()
            .flatten()
        {
            if let Some(t) = record.room_air_temp_c(day, z, mm) {
                return (Some(t), true);
            }
        }
    }
    (None, false)
}

impl Dataset {
    /// Mine every working-hours control step of the record.
    pub fn build(record: &Record, cfg: &Config) -> Dataset {
        let ep = &cfg.episodes;
        let step_min = ep.control_step_min as usize;
        let steps = ep.steps_per_episode() as usize;
        let mut report = DatasetReport {
            days: record.days().len(),
            ..Default::default()
        };
        let mut samples = Vec::new();
        for (day, date) in record.days().iter().enumerate() {
            let start = ep.start_minute as usize;
            // Previous levels at 09:00: what ran most of the preceding step.
            let mut prev = [0u8; N_ZONES];
            for z in 0..N_ZONES {
                if let Some(l) =
                    logged_majority(record, day, z, start.saturating_sub(step_min), start)
                {
                    prev[z] = l;
                }
            }
            for k in 0..steps {
                report.steps_considered += 1;
                let m = start + k * step_min;
                let action: [Option<u8>; N_ZONES] =
                    std::array::from_fn(|z| logged_majority(record, day, z, m, m + step_min));
                let mut temp_fill = [(false, false); N_ZONES];
                let zone_temp_c: [f32; N_ZONES] = std::array::from_fn(|z| {
                    let (t, filled) = temp_near(record, day, z, m);
                    temp_fill[z] = (filled, t.is_none());
                    t.map_or(f32::NAN, |t| t as f32)
                });
                let fallback = cfg.plant.supply_water_c;
                let supply = recorded_supply_water_c(record, day, m, f64::NAN);
                if supply.is_nan() {
                    report.supply_water_from_config += 1;
                }
                let pump_hz = if record.pump_on(day, m) == Some(true) {
                    record.pump_freq_hz(day, m).unwrap_or(0.0)
                } else {
                    0.0
                };
                let f = layout::encode_step(&layout::StepValues {
                    zone_temp_c,
                    occupancy: std::array::from_fn(|z| record.occupancy(day, z, m) as f32),
                    outdoor_temp_c: record.outdoor_temp_c(day, m) as f32,
                    prev_levels: prev,
                    minute_of_day: m as f64,
                    supply_water_c: if supply.is_nan() { fallback } else { supply } as f32,
                    pump_freq_hz: pump_hz as f32,
                });
                // The next step's previous levels: this action, unknown zones holding.
                for z in 0..N_ZONES {
                    if let Some(l) = action[z] {
                        prev[z] = l;
                    }
                }
                if action.iter().all(Option::is_none) {
                    report.dropped_no_action += 1;
                    continue;
                }
                for z in 0..N_ZONES {
                    report.temp_filled_nearby[z] += temp_fill[z].0 as usize;
                    report.temp_missing[z] += temp_fill[z].1 as usize;
                    report.action_unknown[z] += action[z].is_none() as usize;
                }
                samples.push(Sample {
                    date: date.to_string(),
                    record_day: day,
                    step: k as u32,
                    minute: m as u32,
                    features: f.to_vec(),
                    action,
                });
            }
        }
        report.samples = samples.len();
        Dataset { samples, report }
    }

    /// Split into (the samples outside `days`, the samples of `days`), keeping the report.
    pub fn split_off_days(&self, days: &[String]) -> (Dataset, Dataset) {
        let (rest, picked): (Vec<_>, Vec<_>) = self
            .samples
            .iter()
            .cloned()
            .partition(|s| !days.contains(&s.date));
        (
            Dataset {
                samples: rest,
                report: self.report.clone(),
            },
            Dataset {
                samples: picked,
                report: self.report.clone(),
            },
        )
    }

    /// The 5-step window ending at sample `i` (oldest first), repeating the day's first
    /// sample before 09:00 and skipping nothing: samples of one day are consecutive steps
    /// unless a step was dropped, in which case the window holds the nearest earlier ones.
    /// The blocks after the steps (mass estimate, forecast) are NaN: the record has neither.
    pub fn window(&self, i: usize) -> ObsWindow {
        let mut w = [0f32; layout::OBS_DIM];
        let day = self.samples[i].record_day;
        for k in 0..WINDOW {
            let back = WINDOW - 1 - k;
            let mut j = i;
            for _ in 0..back {
                if j > 0 && self.samples[j - 1].record_day == day {
                    j -= 1;
                }
            }
            let f = self.samples[j].step_features();
            w[k * STEP_DIM..(k + 1) * STEP_DIM].copy_from_slice(&f);
        }
        // The record has neither a mass temperature nor a forecast: unknown (see
        // `layout::BLOCKS`).
        w[layout::STEPS_DIM..].fill(f32::NAN);
        w
    }

    /// Samples of the given days (dates).
    pub fn indices_of_days(&self, days: &[Date]) -> Vec<usize> {
        let names: Vec<String> = days.iter().map(|d| d.to_string()).collect();
        (0..self.samples.len())
            .filter(|&i| names.contains(&self.samples[i].date))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_sim::record::DataSource;

    #[test]
    fn one_sample_per_control_step_with_the_rules_counted() {
        let cfg = Config::defaults();
        let record = Record::load(&DataSource::Embedded).unwrap();
        let d = Dataset::build(&record, &cfg);
        assert_eq!(d.report.steps_considered, 15 * 120);
        assert_eq!(
            d.report.samples + d.report.dropped_no_action,
            d.report.steps_considered
        );
        assert_eq!(
            d.report.action_unknown[2], d.report.samples,
            "room 3 has no fan record"
        );
        // Room 7's two sensors are both missing on 2021-08-07..15 (53 % of minutes).
        assert!(d.report.temp_missing[6] > 0);
        let s = &d.samples[0];
        assert_eq!(s.minute, 540);
        assert_eq!(s.features.len(), STEP_DIM);
        // A window ends at its own sample and repeats the day's first before 09:00.
        let w = d.window(0);
        let f0 = s.step_features();
        for k in 0..WINDOW {
            for j in 0..STEP_DIM {
                let (a, b) = (w[k * STEP_DIM + j], f0[j]);
                assert!(a == b || (a.is_nan() && b.is_nan()));
            }
        }
        let w5 = d.window(5);
        assert_eq!(
            w5[layout::OCCUPANCY.offset],
            d.samples[1].features[layout::OCCUPANCY.offset]
        );
        // Previous levels of a step are the previous step's action where known.
        for i in 1..120 {
            for z in [0usize, 1, 3, 5] {
                if let Some(l) = d.samples[i - 1].action[z] {
                    assert_eq!(
                        d.samples[i].features[layout::PREV_LEVELS.offset + z],
                        l as f32
                    );
                }
            }
        }
    }
}
