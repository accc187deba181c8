//! The state layout: named offsets into one step's feature vector and into the 5-step
//! observation window. No other code indexes observations by number.
//!
//! One step holds, in order: zone air temperatures (°C, 7), occupancy counts (people, 7),
//! outdoor air temperature (°C, 1), the previous fan levels (0..3, 7), time of day
//! (2: sine and cosine of the day fraction) and plant features (2: chilled-water supply
//! temperature in °C, pump frequency in Hz). The window holds the last
//! [`WINDOW`] steps, oldest first, then two blocks that are not steps, so that a learner
//! knows at decision time what a planner plans from: [`MASS_ESTIMATE`], the zones' mass
//! temperatures as the environment's state observer estimates them from what it has
//! measured so far (the air sensors, the irradiance, its own calibrated model), and
//! [`FORECAST`], the weather ahead as the forecast planner is told it. Step `k`'s features
//! are `k·STEP_DIM..(k+1)·STEP_DIM`; [`STEPS_DIM`] ends them.

use crate::action::N_ZONES;

/// A named span of a step's feature vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Field {
    /// Name, used in the schema fingerprint and in prompts/reports.
    pub name: &'static str,
    /// First index within a step.
    pub offset: usize,
    /// Number of consecutive values.
    pub len: usize,
}

impl Field {
    /// The index range within one step.
    pub const fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len
    }

    /// The index range within the window, for step `k` (0 = oldest, `WINDOW-1` = newest).
    pub const fn range_in_window(&self, k: usize) -> std::ops::Range<usize> {
        k * STEP_DIM + self.offset..k * STEP_DIM + self.offset + self.len
    }

    /// The field of `len` values named `name` that starts where this one ends.
    const fn then(&self, name: &'static str, len: usize) -> Field {
        Field {
            name,
            offset: self.offset + self.len,
            len,
        }
    }
}

/// Zone air temperatures, °C, zone 1 first.
pub const ZONE_TEMP: Field = Field {
    name: "zone_temp_c",
    offset: 0,
    len: N_ZONES,
};
/// Occupant counts, people, zone 1 first.
pub const OCCUPANCY: Field = ZONE_TEMP.then("occupancy", N_ZONES);
/// Outdoor dry-bulb temperature, °C.
pub const OUTDOOR_TEMP: Field = OCCUPANCY.then("outdoor_temp_c", 1);
/// Fan levels applied during the previous control step, 0..3, zone 1 first.
pub const PREV_LEVELS: Field = OUTDOOR_TEMP.then("prev_levels", N_ZONES);
/// Time of day: `sin(2π·t/24h)`, `cos(2π·t/24h)`.
pub const TIME: Field = PREV_LEVELS.then("time_sin_cos", 2);
/// Plant features: chilled-water supply temperature (°C), pump frequency (Hz).
pub const PLANT: Field = TIME.then("plant_supply_c_pump_hz", 2);

/// Index of the supply-water temperature inside [`PLANT`].
pub const PLANT_SUPPLY_TEMP: usize = PLANT.offset;
/// Index of the pump frequency inside [`PLANT`].
pub const PLANT_PUMP_FREQ: usize = PLANT.offset + 1;

/// Every field, in order.
pub const FIELDS: [Field; 6] = [ZONE_TEMP, OCCUPANCY, OUTDOOR_TEMP, PREV_LEVELS, TIME, PLANT];

/// Features per step.
pub const STEP_DIM: usize = PLANT.offset + PLANT.len;
/// Steps in an observation window (the paper's prompt carries the last 5 steps and the
/// Q-network sees the same 5 stacked states).
pub const WINDOW: usize = 5;
/// Features of the window's steps (the window without its state estimate).
pub const STEPS_DIM: usize = STEP_DIM * WINDOW;

/// A named span of the window after its steps: a state estimate, not a measurement.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Block {
    /// Name, used in the schema fingerprint.
    pub name: &'static str,
    /// First index within the window.
    pub offset: usize,
    /// Number of consecutive values.
    pub len: usize,
}

impl Block {
    /// The index range within the window.
    pub const fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len
    }
}

/// Zone mass-node temperatures, °C, zone 1 first, as the state observer estimates them at
/// the newest step (`hvacrl_sim::MassObserver`). The record measures no mass temperature:
/// windows built from it hold NaN here. No mask source reads it.
pub const MASS_ESTIMATE: Block = Block {
    name: "mass_estimate",
    offset: STEPS_DIM,
    len: N_ZONES,
};

/// Minutes ahead of the forecast's outdoor temperatures ([`FORECAST`]'s first values).
pub const FORECAST_OUTDOOR_LEADS_MIN: [u32; 2] = [30, 60];
/// Minutes ahead of the forecast's irradiance ([`FORECAST`]'s last values; 0 = measured
/// now).
pub const FORECAST_SUN_LEADS_MIN: [u32; 3] = [0, 30, 60];

/// The weather ahead, as `mpc-forecast` is told it (the recorded future with its error
/// model, `[mpc] outdoor_error_c` and `irradiance_error`, one draw per decision): the
/// outdoor temperature (°C) at each of [`FORECAST_OUTDOOR_LEADS_MIN`], then the mean
/// irradiance on the zones' walls (W/m²) at each of [`FORECAST_SUN_LEADS_MIN`]. Windows
/// built from the record hold NaN here. No mask source reads it.
pub const FORECAST: Block = Block {
    name: "forecast",
    offset: MASS_ESTIMATE.offset + MASS_ESTIMATE.len,
    len: FORECAST_OUTDOOR_LEADS_MIN.len() + FORECAST_SUN_LEADS_MIN.len(),
};

/// Every block after the steps, in order.
pub const BLOCKS: [Block; 2] = [MASS_ESTIMATE, FORECAST];

/// Features in one observation window: the steps, then the state estimate and the
/// forecast.
pub const OBS_DIM: usize = FORECAST.offset + FORECAST.len;

/// One step's features.
pub type StepFeatures = [f32; STEP_DIM];
/// A whole observation window, oldest step first.
pub type ObsWindow = [f32; OBS_DIM];

/// The quantities of one step, in their units, before encoding.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepValues {
    /// Zone air temperatures, °C (NaN where unknown).
    pub zone_temp_c: [f32; N_ZONES],
    /// Occupants per zone.
    pub occupancy: [f32; N_ZONES],
    /// Outdoor temperature, °C.
    pub outdoor_temp_c: f32,
    /// Fan levels applied during the previous step.
    pub prev_levels: [u8; N_ZONES],
    /// Minute of the day (0..1440).
    pub minute_of_day: f64,
    /// Chilled-water supply temperature, °C.
    pub supply_water_c: f32,
    /// Pump frequency, Hz (0 when stopped).
    pub pump_freq_hz: f32,
}

/// Encode one step in the layout: the one encoder for the simulator's observations and
/// the record's dataset, so a state means the same thing to every consumer.
pub fn encode_step(v: &StepValues) -> StepFeatures {
    let mut f = [0f32; STEP_DIM];
    f[ZONE_TEMP.range()].copy_from_slice(&v.zone_temp_c);
    f[OCCUPANCY.range()].copy_from_slice(&v.occupancy);
    f[OUTDOOR_TEMP.offset] = v.outdoor_temp_c;
    for (o, &l) in f[PREV_LEVELS.range()].iter_mut().zip(&v.prev_levels) {
        *o = l as f32;
    }
    let phase = v.minute_of_day / 1440.0 * std::f64::consts::TAU;
    f[TIME.offset] = phase.sin() as f32;
    f[TIME.offset + 1] = phase.cos() as f32;
    f[PLANT_SUPPLY_TEMP] = v.supply_water_c;
    f[PLANT_PUMP_FREQ] = v.pump_freq_hz;
    f
}

/// The newest step of a window.
pub fn newest(obs: &ObsWindow) -> &[f32] {
    &obs[(WINDOW - 1) * STEP_DIM..STEPS_DIM]
}

/// Shift the window by one step and append `step` as the newest (the state estimate is
/// left as it is: [`set_mass_estimate`] writes the newest one).
pub fn push_step(obs: &mut ObsWindow, step: &StepFeatures) {
    obs.copy_within(STEP_DIM..STEPS_DIM, 0);
    obs[(WINDOW - 1) * STEP_DIM..STEPS_DIM].copy_from_slice(step);
}

/// Write the zones' estimated mass temperatures, °C, into the window.
pub fn set_mass_estimate(obs: &mut ObsWindow, mass_c: &[f32; N_ZONES]) {
    obs[MASS_ESTIMATE.range()].copy_from_slice(mass_c);
}

/// Write the weather forecast into the window ([`FORECAST`]'s order).
pub fn set_forecast(obs: &mut ObsWindow, forecast: &[f32; FORECAST.len]) {
    obs[FORECAST.range()].copy_from_slice(forecast);
}

/// The zones' estimated mass temperatures of a window, °C.
pub fn mass_estimate(obs: &ObsWindow) -> &[f32] {
    &obs[MASS_ESTIMATE.range()]
}

/// A window filled with `step` repeated and each zone's mass at the step's air
/// temperature (the state at the start of an episode); the forecast is zero until
/// [`set_forecast`] writes one.
pub fn window_of(step: &StepFeatures) -> ObsWindow {
    let mut obs = [0f32; OBS_DIM];
    for k in 0..WINDOW {
        obs[k * STEP_DIM..(k + 1) * STEP_DIM].copy_from_slice(step);
    }
    obs[MASS_ESTIMATE.range()].copy_from_slice(&step[ZONE_TEMP.range()]);
    obs
}

// The fields tile the step exactly, in order, with no gaps.
const _: () = {
    let mut expected = 0;
    let mut i = 0;
    while i < FIELDS.len() {
        assert!(FIELDS[i].offset == expected);
        expected += FIELDS[i].len;
        i += 1;
    }
    assert!(expected == STEP_DIM);
    assert!(STEP_DIM == 26);
    // The blocks follow the steps, in order, with no gaps, and end the window.
    let mut expected = STEPS_DIM;
    let mut i = 0;
    while i < BLOCKS.len() {
        assert!(BLOCKS[i].offset == expected);
        expected += BLOCKS[i].len;
        i += 1;
    }
    assert!(expected == OBS_DIM);
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_shifts_oldest_out() {
        let mut a = [0f32; STEP_DIM];
        a[ZONE_TEMP.offset] = 1.0;
        let mut obs = window_of(&a);
        let mut b = a;
        b[ZONE_TEMP.offset] = 2.0;
        push_step(&mut obs, &b);
        assert_eq!(obs[ZONE_TEMP.range_in_window(0).start], 1.0);
        assert_eq!(obs[ZONE_TEMP.range_in_window(WINDOW - 1).start], 2.0);
        assert_eq!(newest(&obs)[ZONE_TEMP.offset], 2.0);
        assert_eq!(newest(&obs).len(), STEP_DIM);
        // The state estimate starts at the air temperatures and is not a step.
        assert_eq!(mass_estimate(&obs)[0], 1.0);
        set_mass_estimate(&mut obs, &[3.0; N_ZONES]);
        push_step(&mut obs, &a);
        assert_eq!(mass_estimate(&obs), &[3.0; N_ZONES]);
        assert_eq!(newest(&obs)[ZONE_TEMP.offset], 1.0);
    }
}
