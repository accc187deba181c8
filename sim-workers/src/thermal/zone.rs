//! The zone model: two thermal nodes per zone, the air and the structure/furnishings it
//! exchanges heat with (a 2R2C lumped model in the sense of ISO 13790's simple hourly
//! method, reduced to what the record can identify).
//!
//! For zone i, with all heat flows in W:
//!
//! ```text
//! C_a,i dT_i/dt = β_i [ f_i UA_i (T_out − T_i) + Q_occ,i ] + UA_sur,i (T_sur − T_i)
//!               + Σ_j η_ij (T_j − T_i) − k_i (T_i − T_w,in,i) + H_i (M_i − T_i)
//! C_m,i dM_i/dt = β_i f_i S_i I_i(t) + H_i (T_i − M_i)
//! Q_occ,i       = ((37 − T_i)/(37 − 24) · q_p + q_d) · n_i            (paper)
//! ```
//!
//! - `T_i` air, `M_i` mass temperature; `C_a` the air capacitance times the air-node factor
//!   (air plus light furnishings), `C_m` the mass capacitance, `H` their coupling — all
//!   calibrated;
//! - `UA_i`: conduction through the outer wall's opaque part, its window (OTTV method with
//!   the record's U values and window-to-wall ratio) and any roof;
//! - `S_i I_i`: solar gain with `I_i` the irradiance on the zone's wall orientation,
//!   absorbed on the opaque wall (sol-air: `α R_so U A_opaque`) and transmitted through the
//!   glass (`SC · SHGC_ref · A_window`); it lands on the mass (floor, furniture) and reaches
//!   the air through `H`;
//! - `f_i`: envelope factor and `β_i`: gain factor (paper: β ∈ [0.8, 1.2]), both calibrated;
//! - `UA_sur`: exchange with the unconditioned surroundings (corridors, neighbours,
//!   infiltration) at `T_sur`, calibrated;
//! - `η_ij`: exchange among the thermally coupled zones 5–7 (paper);
//! - `k_i`: the FCU coil conductance from [`crate::fcu`] (its UA scaled by the zone's
//!   calibrated coil factor).
//!
//! Every term is linear in the zone's own two temperatures, so each physics step solves
//! the zone's 2×2 system implicitly (backward Euler), neighbours taken at the start of the
//! step: unconditionally stable for any capacitance and step.

use hvacrl_config::Config;

use crate::N_ZONES;

/// Air density × specific heat, J/(m³ K).
const AIR_RHO_CP: f64 = 1.2 * 1005.0;

/// Per-zone parameters in SI units, derived from the config.
#[derive(Clone, Debug, PartialEq)]
pub struct ZoneParams {
    /// Air-node heat capacitance, J/K.
    pub capacitance_j_per_k: [f64; N_ZONES],
    /// Mass-node heat capacitance, J/K.
    pub mass_capacitance_j_per_k: [f64; N_ZONES],
    /// Air–mass coupling, W/K.
    pub mass_coupling_w_per_k: [f64; N_ZONES],
    /// Gain factor β.
    pub beta: [f64; N_ZONES],
    /// Multiplier on each zone's coil UA (calibrated; applied by [`crate::fcu::CoilInputs::law`]).
    pub coil_factor: [f64; N_ZONES],
    /// Envelope conductance (after the envelope factor), W/K.
    pub ua_envelope_w_per_k: [f64; N_ZONES],
    /// Solar aperture (after the envelope factor): W of gain per W/m² on the wall, m².
    pub solar_aperture_m2: [f64; N_ZONES],
    /// Exchange with the surroundings, W/K.
    pub ua_surroundings_w_per_k: [f64; N_ZONES],
    /// Temperature of the surroundings, °C.
    pub surroundings_c: f64,
    /// Inter-zone couplings (zone a, zone b, W/K), 0-based zones.
    pub couplings: [(usize, usize, f64); 3],
    /// Occupant heat: constant part per person, W, and slope per person, W/K.
    pub occupant_w_per_person_at_0c: f64,
    pub occupant_w_per_person_per_k: f64,
}

/// Time-varying drivers of the zones during one physics step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ZoneInputs {
    /// Outdoor air temperature, °C.
    pub outdoor_c: f64,
    /// Irradiance on each zone's outer wall, W/m².
    pub wall_irradiance_w_m2: [f64; N_ZONES],
    /// Occupants per zone.
    pub occupancy: [f64; N_ZONES],
}

impl ZoneParams {
    /// Derive from the config (zones, envelope, occupants sections).
    pub fn new(cfg: &Config) -> ZoneParams {
        let z = &cfg.zones;
        let e = &cfg.envelope;
        let volume = z.floor_area_m2 * z.height_m;
        let window_area = z.outer_wall_area_m2 * e.window_to_wall_ratio;
        let opaque_area = z.outer_wall_area_m2 - window_area;
        let ua_nameplate = e.wall_u_w_per_m2k * opaque_area
            + e.window_u_w_per_m2k * window_area
            + e.roof_u_w_per_m2k * e.roof_area_m2;
        let solar_nameplate = e.solar_absorptance
            * e.wall_outer_resistance_m2k_per_w
            * e.wall_u_w_per_m2k
            * opaque_area
            + e.shading_coefficient * e.reference_glass_shgc * window_area;
        let occ = &cfg.occupants;
        ZoneParams {
            capacitance_j_per_k: std::array::from_fn(|i| {
                volume * AIR_RHO_CP * z.thermal_mass_factor[i]
            }),
            mass_capacitance_j_per_k: std::array::from_fn(|i| {
                volume * AIR_RHO_CP * z.mass_factor[i]
            }),
            mass_coupling_w_per_k: z.mass_coupling_w_per_k,
            beta: z.beta,
            coil_factor: z.coil_factor,
            ua_envelope_w_per_k: std::array::from_fn(|i| ua_nameplate * z.envelope_factor[i]),
            solar_aperture_m2: std::array::from_fn(|i| solar_nameplate * z.envelope_factor[i]),
            ua_surroundings_w_per_k: z.surroundings_ua_w_per_k,
            surroundings_c: z.surroundings_temp_c,
            couplings: [
                (4, 5, z.eta_56_w_per_k),
                (5, 6, z.eta_67_w_per_k),
                (4, 6, z.eta_57_w_per_k),
            ],
            occupant_w_per_person_at_0c: 37.0 / 13.0 * occ.q_p_w + occ.q_d_w,
            occupant_w_per_person_per_k: occ.q_p_w / 13.0,
        }
    }

    /// Occupant sensible heat of `n` people at `t_c`, W (paper's formula).
    pub fn occupant_heat_w(&self, n: f64, t_c: f64) -> f64 {
        n * (self.occupant_w_per_person_at_0c - self.occupant_w_per_person_per_k * t_c)
    }

    /// Inter-zone exchange at the start of a step: for each zone, Σ_j η_ij T_j (W) and
    /// Σ_j η_ij (W/K). Neighbours enter explicitly.
    pub fn couplings_at(&self, temps: &[f64; N_ZONES]) -> ([f64; N_ZONES], [f64; N_ZONES]) {
        let mut flow_in = [0.0; N_ZONES];
        let mut conductance = [0.0; N_ZONES];
        for &(a, b, eta) in &self.couplings {
            flow_in[a] += eta * temps[b];
            conductance[a] += eta;
            flow_in[b] += eta * temps[a];
            conductance[b] += eta;
        }
        (flow_in, conductance)
    }

    /// Advance zone `i` (air `t_old`, mass `m_old`) by `dt_s`, implicit in both of its
    /// temperatures; returns the new (air, mass). `coupling` is zone i's entry of
    /// [`ZoneParams::couplings_at`]; `coil_k` (W/K, the coil law's conductance) and
    /// `water_in_c` describe its coil. The step's
    /// coil heat, consistent with the scheme, is `coil_k · (T_new − T_w,in)`.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    pub fn step_zone(
        &self,
        i: usize,
        t_old: f64,
        m_old: f64,
        inputs: &ZoneInputs,
        coupling: (f64, f64),
        coil_k: f64,
        water_in_c: f64,
        dt_s: f64,
    ) -> (f64, f64) {
        let n = inputs.occupancy[i];
        let beta = self.beta[i];
        // Air: C_a dT/dt = a - b T + H (M - T); mass: C_m dM/dt = s + H (T - M).
        let a = beta
            * (self.ua_envelope_w_per_k[i] * inputs.outdoor_c
                + n * self.occupant_w_per_person_at_0c)
            + self.ua_surroundings_w_per_k[i] * self.surroundings_c
            + coupling.0
            + coil_k * water_in_c;
        let b = beta * (self.ua_envelope_w_per_k[i] + n * self.occupant_w_per_person_per_k)
            + self.ua_surroundings_w_per_k[i]
            + coupling.1
            + coil_k;
        let s = beta * self.solar_aperture_m2[i] * inputs.wall_irradiance_w_m2[i];
        let h = self.mass_coupling_w_per_k[i];
        let ca = self.capacitance_j_per_k[i] / dt_s;
        let cm = self.mass_capacitance_j_per_k[i] / dt_s;
        // [ca + b + h, -h; -h, cm + h] [T; M] = [ca T0 + a; cm M0 + s]
        let a11 = ca + b + h;
        let a22 = cm + h;
        let r1 = ca * t_old + a;
        let r2 = cm * m_old + s;
        let det = a11 * a22 - h * h;
        ((r1 * a22 + h * r2) / det, (a11 * r2 + h * r1) / det)
    }

    /// Zone `i`'s mass temperature after a step of `dt_s` from `m_old`, given the air
    /// temperature `t_new` the step ended at and the wall irradiance during it: the mass
    /// row of [`ZoneParams::step_zone`]'s implicit system, `−H T + (C_m/dt + H) M = C_m/dt
    /// M₀ + s`, solved for `M`. It needs no other zone, coil or occupant: what a state
    /// observer integrates from the measured air temperature.
    #[inline]
    pub fn mass_after(
        &self,
        i: usize,
        m_old: f64,
        t_new: f64,
        wall_irradiance_w_m2: f64,
        dt_s: f64,
    ) -> f64 {
        let s = self.beta[i] * self.solar_aperture_m2[i] * wall_irradiance_w_m2;
        let h = self.mass_coupling_w_per_k[i];
        let cm = self.mass_capacitance_j_per_k[i] / dt_s;
        (cm * m_old + s + h * t_new) / (cm + h)
    }

    /// Advance every zone by `dt_s` with the given coil conductances (a convenience over
    /// [`ZoneParams::step_zone`] for coils whose entering water is known up front).
    pub fn step(
        &self,
        temps: &mut [f64; N_ZONES],
        mass: &mut [f64; N_ZONES],
        inputs: &ZoneInputs,
        coil_k: &[f64; N_ZONES],
        water_in_c: &[f64; N_ZONES],
        dt_s: f64,
    ) {
        let (flow_in, conductance) = self.couplings_at(temps);
        for i in 0..N_ZONES {
            (temps[i], mass[i]) = self.step_zone(
                i,
                temps[i],
                mass[i],
                inputs,
                (flow_in[i], conductance[i]),
                coil_k[i],
                water_in_c[i],
                dt_s,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn occupant_heat_is_the_papers_formula() {
        let p = ZoneParams::new(&Config::defaults());
        // At 24 °C: q_p + q_d = 150 W per person.
        assert!((p.occupant_heat_w(1.0, 24.0) - 150.0).abs() < 1e-9);
        // At 37 °C only q_d remains.
        assert!((p.occupant_heat_w(2.0, 37.0) - 160.0).abs() < 1e-9);
    }

    #[test]
    fn a_free_zone_relaxes_to_its_balance_temperature() {
        let mut cfg = Config::nameplate();
        cfg.zones.surroundings_ua_w_per_k = [0.0; N_ZONES];
        cfg.zones.eta_56_w_per_k = 0.0;
        cfg.zones.eta_67_w_per_k = 0.0;
        let p = ZoneParams::new(&cfg);
        let mut t = [20.0; N_ZONES];
        let mut m = [20.0; N_ZONES];
        let inputs = ZoneInputs {
            outdoor_c: 32.0,
            ..Default::default()
        };
        for _ in 0..200_000 {
            p.step(
                &mut t,
                &mut m,
                &inputs,
                &[0.0; N_ZONES],
                &[7.0; N_ZONES],
                60.0,
            );
        }
        for (ti, mi) in t.iter().zip(m) {
            assert!((ti - 32.0).abs() < 1e-6, "{ti}");
            assert!((mi - 32.0).abs() < 1e-6, "{mi}");
        }
    }

    #[test]
    fn implicit_step_is_stable_for_huge_steps() {
        let p = ZoneParams::new(&Config::defaults());
        let mut t = [30.0; N_ZONES];
        let mut m = [30.0; N_ZONES];
        p.step(
            &mut t,
            &mut m,
            &ZoneInputs::default(),
            &[1e6; N_ZONES],
            &[7.0; N_ZONES],
            3600.0,
        );
        for (ti, mi) in t.iter().zip(m) {
            assert!((7.0..30.0).contains(ti), "{ti}");
            assert!((7.0..=30.0).contains(&mi), "{mi}");
        }
    }
}
