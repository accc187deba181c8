//! A state observer for the zones' mass temperatures: the slow state of the building that
//! no sensor measures and that a planner reads from its model.
//!
//! Each zone's mass node exchanges heat with the zone's air and absorbs the sun
//! ([`super::zone`]: `C_m dM/dt = β S I(t) + H (T − M)`), so it follows from the measured
//! air temperature and the measured wall irradiance alone: integrating the model's mass
//! row with the air sensor's readings (every physics step, the building's 1-minute
//! sampling) from the state every episode starts in (each zone's mass at its air
//! temperature) gives the mass temperature a learner can know at decision time — what a
//! deployed model-predictive controller's state estimator computes from the same
//! calibrated model.
//!
//! In the simulator the model is the plant, so the estimate is the simulated mass
//! temperature up to rounding; on a real building it carries the model's error (the
//! calibration's held-out air-temperature error is in docs/RESULTS.md, "Zone temperatures"), and a correction gain
//! on the air-temperature residual (a Luenberger or Kalman observer) would be the next
//! step.

use super::zone::ZoneParams;
use crate::N_ZONES;

/// The observer's state: each zone's estimated mass temperature, °C.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MassObserver {
    mass_c: [f64; N_ZONES],
}

impl MassObserver {
    /// Start an episode from the measured air temperatures: each zone's mass at its air
    /// temperature (the convention of the record's days, which measure no mass).
    pub fn start(air_c: &[f64; N_ZONES]) -> MassObserver {
        MassObserver { mass_c: *air_c }
    }

    /// Advance by one physics step of `dt_s` that ended with the measured air temperatures
    /// `air_c` under the measured wall irradiance `wall_irradiance_w_m2`.
    pub fn update(
        &mut self,
        zones: &ZoneParams,
        air_c: &[f64; N_ZONES],
        wall_irradiance_w_m2: &[f64; N_ZONES],
        dt_s: f64,
    ) {
        for z in 0..N_ZONES {
            self.mass_c[z] =
                zones.mass_after(z, self.mass_c[z], air_c[z], wall_irradiance_w_m2[z], dt_s);
        }
    }

    /// The estimated mass temperatures, °C.
    pub fn mass_c(&self) -> &[f64; N_ZONES] {
        &self.mass_c
    }

    /// The estimate as the observation window carries it.
    pub fn features(&self) -> [f32; N_ZONES] {
        std::array::from_fn(|z| self.mass_c[z] as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::thermal::ZoneInputs;

    /// Driven by the air temperatures that the full model produced, the observer recovers
    /// the model's mass temperatures over a day of sun, people and a running coil.
    #[test]
    fn the_observer_recovers_the_models_mass_from_the_air_alone() {
        let cfg = hvacrl_config::Config::defaults();
        let zones = ZoneParams::new(&cfg);
        let mut temps = [26.0; N_ZONES];
        let mut mass = temps;
        let mut observer = MassObserver::start(&temps);
        let dt = 60.0;
        let mut worst: f64 = 0.0;
        let mut moved: f64 = 0.0;
        for minute in 0..600 {
            let sun = 400.0 * (std::f64::consts::PI * minute as f64 / 600.0).sin();
            let inputs = ZoneInputs {
                outdoor_c: 31.0 + 3.0 * (minute as f64 / 600.0),
                wall_irradiance_w_m2: std::array::from_fn(|z| sun * (0.5 + 0.1 * z as f64)),
                occupancy: std::array::from_fn(|z| (z % 3) as f64 * 2.0),
            };
            let coil_k = [if minute % 120 < 60 { 150.0 } else { 0.0 }; N_ZONES];
            zones.step(
                &mut temps,
                &mut mass,
                &inputs,
                &coil_k,
                &[12.0; N_ZONES],
                dt,
            );
            observer.update(&zones, &temps, &inputs.wall_irradiance_w_m2, dt);
            for z in 0..N_ZONES {
                worst = worst.max((observer.mass_c()[z] - mass[z]).abs());
                moved = moved.max((mass[z] - temps[z]).abs());
            }
        }
        assert!(
            moved > 0.3,
            "the day must separate mass and air (by {moved} K)"
        );
        assert!(worst < 1e-9, "estimate off by {worst} K");
    }
}
