//! The chilled-water plant: the electrical power of the air-source heat pump (in cooling
//! mode) that delivers the cooling the loop draws.
//!
//! What the building's meter shows (`pump_1` `Active_power`, docs/SIMULATOR.md "Energy") and this
//! model follows, averaged over a physics step:
//!
//! * **The load**: `(1 + latent_load_factor) · Q_coils + base_load + UA_dist · (T_out − T_supply)`,
//!   W thermal. `Q_coils` is the sensible heat the seven modelled coils take from their
//!   zones; the latent factor adds the dehumidification a sensible zone model does not see;
//!   the base and distribution terms are the loop's loads outside the seven zones (the
//!   network's eighth coil, the room whose fans the record lacks, pipe and tank gains). The
//!   meter shows the heat pump cycling with every logged FCU off.
//! * **The COP**: `η · T_evap / (T_cond − T_evap)`, temperatures in kelvin, with
//!   `T_evap = T_supply − ΔT_evap` and `T_cond = T_outdoor + ΔT_cond`: a fixed fraction η of
//!   the Carnot COP (the standard first estimate of vapour-compression performance, e.g.
//!   ASHRAE Handbook—Fundamentals, ch. 2; η ≈ 0.3–0.55 for packaged air-cooled chillers).
//! * **Cycling**: the compressor is on/off. Running it draws
//!   `P_run = compressor_kw_at_32c + compressor_kw_per_k · (T_out − 32)` (the meter: 7.3 kW
//!   below 24 °C, 9.1 kW at 34–36 °C); it runs the share `duty = min(1, load / COP / P_run)`
//!   of the time and the unit draws `standby_kw` while the compressor idles, so the mean is
//!   `duty · P_run + (1 − duty) · standby`.
//! * **Schedule**: nothing at all while the plant is off (the meter reads 0.0 at night and
//!   on the plant-off Sundays).
//!
//! With the nameplate values (no latent, base or distribution load, no standby) this is the
//! simulator's plant before the energy calibration: cooling / COP, capped at the
//! compressor's input.

use hvacrl_config::PlantConfig;

/// The heat-pump model.
#[derive(Clone, Debug)]
pub struct Plant {
    cfg: PlantConfig,
}

/// The plant's draw over a step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlantDraw {
    /// Mean electrical power, kW.
    pub kw: f64,
    /// Share of the step the compressor runs, 0..1.
    pub duty: f64,
    /// Thermal load the plant meets, W (coils with latent share, base, distribution).
    pub load_w: f64,
}

impl Plant {
    /// From the config's plant section.
    pub fn new(cfg: &PlantConfig) -> Plant {
        Plant { cfg: cfg.clone() }
    }

    /// The parameters in use.
    pub fn config(&self) -> &PlantConfig {
        &self.cfg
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

    /// Electrical input of the running compressor at `t_out_c`, kW (at least 0.1 kW).
    pub fn compressor_kw(&self, t_out_c: f64) -> f64 {
        (self.cfg.compressor_kw_at_32c + self.cfg.compressor_kw_per_k * (t_out_c - 32.0)).max(0.1)
    }

    /// The thermal load, W, when the coils take `coil_w` (sensible, W) from the zones.
    pub fn load_w(&self, coil_w: f64, t_out_c: f64, t_supply_c: f64) -> f64 {
        let c = &self.cfg;
        (1.0 + c.latent_load_factor) * coil_w.max(0.0)
            + c.base_load_kw * 1000.0
            + c.distribution_ua_kw_per_k * 1000.0 * (t_out_c - t_supply_c).max(0.0)
    }

    /// The draw over a step in which the coils take `coil_w` (W, sensible) from the zones,
    /// with the plant on or off.
    pub fn draw(&self, coil_w: f64, t_out_c: f64, t_supply_c: f64, on: bool) -> PlantDraw {
        if !on {
            return PlantDraw::default();
        }
        let load_w = self.load_w(coil_w, t_out_c, t_supply_c);
        let run_kw = self.compressor_kw(t_out_c);
        let demand_kw = load_w / self.cop(t_out_c, t_supply_c) / 1000.0;
        let duty = (demand_kw / run_kw).clamp(0.0, 1.0);
        PlantDraw {
            kw: duty * run_kw + (1.0 - duty) * self.cfg.standby_kw,
            duty,
            load_w,
        }
    }

    /// Mean electrical power, kW, to meet `coil_w` (W, sensible, from the coils) with the
    /// plant running.
    pub fn power_kw(&self, coil_w: f64, t_out_c: f64, t_supply_c: f64) -> f64 {
        self.draw(coil_w, t_out_c, t_supply_c, true).kw
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cop_is_plausible_and_responds_to_conditions() {
        let plant = Plant::new(&hvacrl_config::Config::nameplate().plant);
        let cop = plant.cop(32.0, 7.0);
        assert!((2.5..4.0).contains(&cop), "COP {cop}");
        assert!(plant.cop(25.0, 7.0) > cop, "cooler outdoor air helps");
        assert!(plant.cop(32.0, 10.0) > cop, "warmer supply water helps");
        assert_eq!(plant.power_kw(0.0, 32.0, 7.0), 0.0);
        // Below the compressor's capacity the nameplate plant is cooling / COP.
        assert!((plant.power_kw(10_000.0, 32.0, 7.0) - 10.0 / cop).abs() < 1e-12);
    }

    #[test]
    fn cycling_saturates_at_the_compressor_and_idles_at_standby() {
        let mut cfg = hvacrl_config::Config::nameplate().plant;
        cfg.standby_kw = 0.4;
        cfg.base_load_kw = 2.0;
        cfg.latent_load_factor = 0.5;
        cfg.distribution_ua_kw_per_k = 0.1;
        let plant = Plant::new(&cfg);
        // Off: nothing, whatever the load.
        assert_eq!(plant.draw(50_000.0, 32.0, 7.0, false), PlantDraw::default());
        // No coil load: base + distribution still run the compressor part of the time.
        let idle = plant.draw(0.0, 32.0, 7.0, true);
        let load = 2000.0 + 100.0 * 25.0;
        assert!((idle.load_w - load).abs() < 1e-9);
        let demand = load / plant.cop(32.0, 7.0) / 1000.0;
        let duty = demand / plant.compressor_kw(32.0);
        assert!((idle.duty - duty).abs() < 1e-12);
        assert!((idle.kw - (demand + (1.0 - duty) * 0.4)).abs() < 1e-12);
        // The latent share scales the coil load.
        let d = plant.draw(4000.0, 32.0, 7.0, true);
        assert!((d.load_w - load - 6000.0).abs() < 1e-9);
        // A huge load: the compressor runs all the time at its input power.
        let full = plant.draw(1e6, 32.0, 7.0, true);
        assert_eq!(full.duty, 1.0);
        assert!((full.kw - plant.compressor_kw(32.0)).abs() < 1e-12);
        assert!(plant.compressor_kw(24.0) < plant.compressor_kw(35.0));
    }
}
