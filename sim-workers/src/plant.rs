//! The chilled-water plant: the electrical power of the air-source chiller (heat pump in
//! cooling mode) that delivers the cooling the coils draw.
//!
//! COP = η · T_evap / (T_cond − T_evap), temperatures in kelvin, with
//! T_evap = T_supply − ΔT_evap and T_cond = T_outdoor + ΔT_cond: a fixed fraction η of the
//! Carnot COP between evaporating and condensing temperatures (the standard first estimate
//! of vapour-compression performance, e.g. ASHRAE Handbook—Fundamentals, ch. 2; η ≈ 0.4–0.5
//! for packaged air-cooled chillers). It falls as the outdoor air warms and as the supply
//! water is made colder, so the energy figure answers both the weather and the plant
//! setpoint. The record has no chiller power to calibrate against; the parameters are in
//! the config.

use hvacrl_config::PlantConfig;

/// The chiller model.
#[derive(Clone, Debug)]
pub struct Plant {
    cfg: PlantConfig,
}

impl Plant {
    /// From the config's plant section.
    pub fn new(cfg: &PlantConfig) -> Plant {
        Plant { cfg: cfg.clone() }
    }

    /// Default supply-water temperature, °C.
    pub fn supply_water_c(&self) -> f64 {
        self.cfg.supply_water_c
    }

    /// Coefficient of performance at outdoor `t_out_c` and supply water `t_supply_c`.
    pub fn cop(&self, t_out_c: f64, t_supply_c: f64) -> f64 {
        let t_evap = t_supply_c - self.cfg.evaporator_approach_k + 273.15;
        let t_cond = t_out_c + self.cfg.condenser_approach_k + 273.15;
        let lift = t_cond - t_evap;
        let cop = if lift > 1.0 {
            self.cfg.carnot_efficiency * t_evap / lift
        } else {
            self.cfg.cop_max
        };
        cop.clamp(self.cfg.cop_min, self.cfg.cop_max)
    }

    /// Electrical power, kW, to deliver `cooling_w` (W, heat taken from the water).
    pub fn power_kw(&self, cooling_w: f64, t_out_c: f64, t_supply_c: f64) -> f64 {
        if cooling_w <= 0.0 {
            return 0.0;
        }
        cooling_w / self.cop(t_out_c, t_supply_c) / 1000.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cop_is_plausible_and_responds_to_conditions() {
        let plant = Plant::new(&hvacrl_config::Config::defaults().plant);
        let cop = plant.cop(32.0, 7.0);
        assert!((2.5..4.0).contains(&cop), "COP {cop}");
        assert!(plant.cop(25.0, 7.0) > cop, "cooler outdoor air helps");
        assert!(plant.cop(32.0, 10.0) > cop, "warmer supply water helps");
        assert_eq!(plant.power_kw(0.0, 32.0, 7.0), 0.0);
        assert!((plant.power_kw(10_000.0, 32.0, 7.0) - 10.0 / cop).abs() < 1e-12);
    }
}
