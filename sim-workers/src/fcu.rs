//! Fan coil units: airflow and fan power per level, and the cooling coil.
//!
//! The coil is a counterflow heat exchanger solved by the effectiveness–NTU method
//! (Incropera & DeWitt, *Fundamentals of Heat and Mass Transfer*, §11.4, Table 11.3):
//! sensible heat only (the record gives no latent split). Its UA at high fan speed is sized
//! from the record's figure "supply air leaving the coil in summer: about 14 °C" at rated
//! water flow and design temperatures, and scales with airflow^0.8 (air-side forced
//! convection dominates a fan coil's UA).

use hvacrl_config::FcuConfig;

/// Air density, kg/m³, and specific heat, J/(kg K), at room conditions.
pub const AIR_RHO_CP_J_PER_M3K: f64 = 1.2 * 1005.0;
/// Water density × specific heat, J/(m³ K).
pub const WATER_RHO_CP_J_PER_M3K: f64 = 1000.0 * 4186.0;

/// Effectiveness of a counterflow exchanger.
pub fn counterflow_effectiveness(ntu: f64, cr: f64) -> f64 {
    if ntu <= 0.0 {
        return 0.0;
    }
    if (1.0 - cr).abs() < 1e-9 {
        return ntu / (1.0 + ntu);
    }
    let e = (-ntu * (1.0 - cr)).exp();
    (1.0 - e) / (1.0 - cr * e)
}

/// NTU of a counterflow exchanger for effectiveness `eps` (< 1).
pub fn counterflow_ntu(eps: f64, cr: f64) -> f64 {
    if (1.0 - cr).abs() < 1e-9 {
        return eps / (1.0 - eps);
    }
    ((1.0 - eps * cr) / (1.0 - eps)).ln() / (1.0 - cr)
}

/// One FCU type (all seven alike in this building).
#[derive(Clone, Debug)]
pub struct FcuModel {
    /// Air capacity rate per level, W/K.
    air_capacity_w_per_k: [f64; 4],
    /// Coil UA per level, W/K.
    ua_w_per_k: [f64; 4],
    /// Fan electrical power per level, W.
    fan_power_w: [f64; 4],
}

/// What one coil does with the air and water that pass it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CoilConductance {
    /// Heat removed from the air per kelvin of (entering air − entering water), W/K:
    /// `Q = k · (T_air − T_water_in)`.
    pub k_w_per_k: f64,
    /// Air capacity rate, W/K (to get the supply-air temperature).
    pub air_capacity_w_per_k: f64,
    /// Water capacity rate, W/K (to get the leaving-water temperature).
    pub water_capacity_w_per_k: f64,
}

impl CoilConductance {
    /// Supply-air temperature for entering air `t_air` and water `t_water_in`.
    pub fn supply_air_c(&self, t_air: f64, t_water_in: f64) -> f64 {
        if self.air_capacity_w_per_k > 0.0 {
            t_air - self.k_w_per_k * (t_air - t_water_in) / self.air_capacity_w_per_k
        } else {
            t_air
        }
    }
}

/// UA and capacity rates of one coil at one operating point.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CoilInputs {
    pub ua_w_per_k: f64,
    pub air_capacity_w_per_k: f64,
    pub water_capacity_w_per_k: f64,
}

impl CoilInputs {
    /// The ε-NTU law with UA scaled by `ua_factor`. Scaling UA (not the heat rate) keeps
    /// the effectiveness ≤ 1: the coil never cools the air below the entering water.
    #[inline]
    pub fn law(&self, ua_factor: f64) -> CoilConductance {
        let c_air = self.air_capacity_w_per_k;
        let c_water = self.water_capacity_w_per_k;
        let c_min = c_air.min(c_water);
        if c_min <= 0.0 {
            return CoilConductance {
                k_w_per_k: 0.0,
                air_capacity_w_per_k: c_air,
                water_capacity_w_per_k: c_water,
            };
        }
        let c_max = c_air.max(c_water);
        let ntu = self.ua_w_per_k * ua_factor.max(0.0) / c_min;
        CoilConductance {
            k_w_per_k: counterflow_effectiveness(ntu, c_min / c_max) * c_min,
            air_capacity_w_per_k: c_air,
            water_capacity_w_per_k: c_water,
        }
    }
}

impl FcuModel {
    /// From the config; the design point must be feasible (validated by the config).
    pub fn new(cfg: &FcuConfig) -> FcuModel {
        let air_capacity_w_per_k: [f64; 4] =
            std::array::from_fn(|l| cfg.airflow_m3_per_h[l] / 3600.0 * AIR_RHO_CP_J_PER_M3K);
        let c_air = air_capacity_w_per_k[3];
        let c_water = cfg.rated_water_flow_l_per_h / 3.6e6 * WATER_RHO_CP_J_PER_M3K;
        let c_min = c_air.min(c_water);
        let c_max = c_air.max(c_water);
        // Q = C_air (T_ea - T_sa) = eps C_min (T_ea - T_w)
        let eps = c_air * (cfg.design_entering_air_c - cfg.design_supply_air_c)
            / (c_min * (cfg.design_entering_air_c - cfg.design_water_c));
        let eps = eps.clamp(0.0, 0.999);
        let ua_high = counterflow_ntu(eps, c_min / c_max) * c_min;
        let high = cfg.airflow_m3_per_h[3];
        let ua_w_per_k = std::array::from_fn(|l| {
            if cfg.airflow_m3_per_h[l] > 0.0 {
                ua_high * (cfg.airflow_m3_per_h[l] / high).powf(cfg.ua_airflow_exponent)
            } else {
                0.0
            }
        });
        let fan_power_w = std::array::from_fn(|l| {
            cfg.fan_power_high_w * (cfg.airflow_m3_per_h[l] / high).powf(cfg.fan_power_exponent)
        });
        FcuModel {
            air_capacity_w_per_k,
            ua_w_per_k,
            fan_power_w,
        }
    }

    /// Fan electrical power at `level`, W.
    #[inline]
    pub fn fan_power_w(&self, level: u8) -> f64 {
        self.fan_power_w[level as usize & 3]
    }

    /// Coil UA at `level`, W/K.
    pub fn ua_w_per_k(&self, level: u8) -> f64 {
        self.ua_w_per_k[level as usize & 3]
    }

    /// What the coil law at `level` with `water_flow_m3_per_s` through it is made of: UA,
    /// air and water capacity rates (W/K).
    pub fn coil_inputs(&self, level: u8, water_flow_m3_per_s: f64) -> CoilInputs {
        CoilInputs {
            ua_w_per_k: self.ua_w_per_k[level as usize & 3],
            air_capacity_w_per_k: self.air_capacity_w_per_k[level as usize & 3],
            water_capacity_w_per_k: water_flow_m3_per_s.max(0.0) * WATER_RHO_CP_J_PER_M3K,
        }
    }

    /// The coil's linear heat-transfer law at `level` with `water_flow_m3_per_s` through it,
    /// its UA scaled by `ua_factor` (the zone's calibrated coil factor).
    pub fn coil(&self, level: u8, water_flow_m3_per_s: f64, ua_factor: f64) -> CoilConductance {
        self.coil_inputs(level, water_flow_m3_per_s).law(ua_factor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> (FcuModel, FcuConfig) {
        let cfg = hvacrl_config::Config::defaults().fcu;
        (FcuModel::new(&cfg), cfg)
    }

    #[test]
    fn ntu_inverts_effectiveness() {
        for cr in [0.0, 0.3, 0.7, 1.0] {
            for ntu in [0.1, 1.0, 3.0] {
                let e = counterflow_effectiveness(ntu, cr);
                assert!((counterflow_ntu(e, cr) - ntu).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn design_point_gives_14c_supply_air() {
        let (m, cfg) = model();
        let coil = m.coil(3, cfg.rated_water_flow_l_per_h / 3.6e6, 1.0);
        let t_sa = coil.supply_air_c(27.0, 7.0);
        assert!((t_sa - 14.0).abs() < 1e-9, "supply air {t_sa}");
        // Sensible capacity at design: C_air * 13 K = 4.4 kW, below the record's total
        // (sensible + latent) rating of 5558 W at high.
        let q = coil.k_w_per_k * 20.0;
        assert!(q > 3000.0 && q < 5558.0, "q {q}");
    }

    #[test]
    fn fan_power_follows_similarity_law() {
        let (m, _) = model();
        assert_eq!(m.fan_power_w(0), 0.0);
        assert!((m.fan_power_w(3) - 96.0).abs() < 1e-12);
        assert!((m.fan_power_w(1) - 96.0 * 0.5f64.powf(1.5)).abs() < 1e-9);
    }

    #[test]
    fn less_water_or_air_means_less_cooling() {
        let (m, cfg) = model();
        let rated = cfg.rated_water_flow_l_per_h / 3.6e6;
        assert!(m.coil(3, rated, 1.0).k_w_per_k > m.coil(3, rated * 0.3, 1.0).k_w_per_k);
        assert!(m.coil(3, rated, 1.0).k_w_per_k > m.coil(1, rated, 1.0).k_w_per_k);
        assert_eq!(m.coil(0, rated, 1.0).k_w_per_k, 0.0);
        assert_eq!(m.coil(3, 0.0, 1.0).k_w_per_k, 0.0);
    }

    #[test]
    fn a_stronger_coil_never_beats_the_entering_water() {
        let (m, cfg) = model();
        let rated = cfg.rated_water_flow_l_per_h / 3.6e6;
        for factor in [0.5, 1.0, 2.0, 10.0, 1000.0] {
            for (level, flow) in [(3u8, rated), (1, rated), (3, rated * 0.1)] {
                let c = m.coil(level, flow, factor);
                let c_min = c.air_capacity_w_per_k.min(c.water_capacity_w_per_k);
                assert!(c.k_w_per_k <= c_min * (1.0 + 1e-12), "factor {factor}");
                assert!(c.supply_air_c(27.0, 7.0) >= 7.0 - 1e-9);
            }
        }
    }
}
