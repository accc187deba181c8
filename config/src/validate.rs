//! Range checks: each names the key, the value and what is allowed.

use crate::Config;

pub(crate) struct Violation {
    pub key: String,
    pub value: String,
    pub allowed: String,
}

type Checked = Result<(), Violation>;

fn fail(key: impl Into<String>, value: impl ToString, allowed: impl Into<String>) -> Checked {
    Err(Violation {
        key: key.into(),
        value: value.to_string(),
        allowed: allowed.into(),
    })
}

/// `lo <= v <= hi` (finite).
fn within(key: &str, v: f64, lo: f64, hi: f64) -> Checked {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        fail(key, v, format!("a number in [{lo}, {hi}]"))
    }
}

/// `v > 0` (finite).
fn positive(key: &str, v: f64) -> Checked {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        fail(key, v, "a number > 0")
    }
}

fn non_negative(key: &str, v: f64) -> Checked {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        fail(key, v, "a number >= 0")
    }
}

fn each(key: &str, vs: &[f64], check: impl Fn(&str, f64) -> Checked) -> Checked {
    for (i, &v) in vs.iter().enumerate() {
        check(&format!("{key}[{i}]"), v)?;
    }
    Ok(())
}

fn int_within(key: &str, v: u64, lo: u64, hi: u64) -> Checked {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        fail(key, v, format!("an integer in [{lo}, {hi}]"))
    }
}

/// A calendar date written `YYYY-MM-DD`.
pub(crate) fn is_iso_date(s: &str) -> bool {
    let parts: Vec<&str> = s.split('-').collect();
    if parts.len() != 3 || parts[0].len() != 4 || parts[1].len() != 2 || parts[2].len() != 2 {
        return false;
    }
    let (Ok(y), Ok(m), Ok(d)) = (
        parts[0].parse::<u32>(),
        parts[1].parse::<u32>(),
        parts[2].parse::<u32>(),
    ) else {
        return false;
    };
    let leap = (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
    let days = match m {
        1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
        4 | 6 | 9 | 11 => 30,
        2 if leap => 29,
        2 => 28,
        _ => return false,
    };
    (1..=days).contains(&d)
}

fn dates(key: &str, days: &[String]) -> Checked {
    for (i, d) in days.iter().enumerate() {
        if !is_iso_date(d) {
            return fail(
                format!("{key}[{i}]"),
                format!("{d:?}"),
                "a date written YYYY-MM-DD",
            );
        }
    }
    Ok(())
}

impl Config {
    pub(crate) fn validate(&self) -> Result<(), Violation> {
        let s = &self.site;
        within("site.latitude_deg", s.latitude_deg, -90.0, 90.0)?;
        within("site.longitude_deg", s.longitude_deg, -180.0, 180.0)?;
        within(
            "site.timezone_meridian_deg",
            s.timezone_meridian_deg,
            -180.0,
            180.0,
        )?;
        within("site.ground_reflectance", s.ground_reflectance, 0.0, 1.0)?;

        let z = &self.zones;
        positive("zones.floor_area_m2", z.floor_area_m2)?;
        positive("zones.height_m", z.height_m)?;
        non_negative("zones.outer_wall_area_m2", z.outer_wall_area_m2)?;
        each(
            "zones.thermal_mass_factor",
            &z.thermal_mass_factor,
            |k, v| within(k, v, 1.0, 1000.0),
        )?;
        each("zones.mass_factor", &z.mass_factor, |k, v| {
            within(k, v, 0.1, 10_000.0)
        })?;
        each(
            "zones.mass_coupling_w_per_k",
            &z.mass_coupling_w_per_k,
            positive,
        )?;
        let c = &self.calibration;
        each("zones.beta", &z.beta, |k, v| {
            within(k, v, c.beta_min, c.beta_max)
        })?;
        each("zones.coil_factor", &z.coil_factor, |k, v| {
            within(k, v, 0.0, 10.0)
        })?;
        each("zones.envelope_factor", &z.envelope_factor, |k, v| {
            within(k, v, 0.0, 100.0)
        })?;
        each(
            "zones.surroundings_ua_w_per_k",
            &z.surroundings_ua_w_per_k,
            non_negative,
        )?;
        within(
            "zones.surroundings_temp_c",
            z.surroundings_temp_c,
            -30.0,
            60.0,
        )?;
        non_negative("zones.eta_56_w_per_k", z.eta_56_w_per_k)?;
        non_negative("zones.eta_67_w_per_k", z.eta_67_w_per_k)?;
        non_negative("zones.eta_57_w_per_k", z.eta_57_w_per_k)?;

        let e = &self.envelope;
        within(
            "envelope.window_to_wall_ratio",
            e.window_to_wall_ratio,
            0.0,
            1.0,
        )?;
        non_negative("envelope.wall_u_w_per_m2k", e.wall_u_w_per_m2k)?;
        non_negative("envelope.window_u_w_per_m2k", e.window_u_w_per_m2k)?;
        non_negative("envelope.roof_u_w_per_m2k", e.roof_u_w_per_m2k)?;
        non_negative("envelope.roof_area_m2", e.roof_area_m2)?;
        within(
            "envelope.shading_coefficient",
            e.shading_coefficient,
            0.0,
            1.2,
        )?;
        within("envelope.solar_absorptance", e.solar_absorptance, 0.0, 1.0)?;
        non_negative(
            "envelope.wall_outer_resistance_m2k_per_w",
            e.wall_outer_resistance_m2k_per_w,
        )?;
        non_negative(
            "envelope.roof_outer_resistance_m2k_per_w",
            e.roof_outer_resistance_m2k_per_w,
        )?;
        within(
            "envelope.reference_glass_shgc",
            e.reference_glass_shgc,
            0.0,
            1.0,
        )?;

        non_negative("occupants.q_p_w", self.occupants.q_p_w)?;
        non_negative("occupants.q_d_w", self.occupants.q_d_w)?;

        let f = &self.fcu;
        if f.airflow_m3_per_h[0] != 0.0 {
            return fail(
                "fcu.airflow_m3_per_h[0]",
                f.airflow_m3_per_h[0],
                "0 (level 0 is off)",
            );
        }
        for l in 1..4 {
            let key = format!("fcu.airflow_m3_per_h[{l}]");
            positive(&key, f.airflow_m3_per_h[l])?;
            if f.airflow_m3_per_h[l] <= f.airflow_m3_per_h[l - 1] {
                return fail(
                    key,
                    f.airflow_m3_per_h[l],
                    "airflow increasing with the level",
                );
            }
        }
        positive("fcu.fan_power_high_w", f.fan_power_high_w)?;
        within("fcu.fan_power_exponent", f.fan_power_exponent, 0.5, 4.0)?;
        positive("fcu.rated_water_flow_l_per_h", f.rated_water_flow_l_per_h)?;
        within("fcu.design_water_c", f.design_water_c, 0.0, 30.0)?;
        within(
            "fcu.design_entering_air_c",
            f.design_entering_air_c,
            10.0,
            45.0,
        )?;
        if !(f.design_supply_air_c > f.design_water_c
            && f.design_supply_air_c < f.design_entering_air_c)
        {
            return fail(
                "fcu.design_supply_air_c",
                f.design_supply_air_c,
                "strictly between fcu.design_water_c and fcu.design_entering_air_c",
            );
        }
        within("fcu.ua_airflow_exponent", f.ua_airflow_exponent, 0.0, 2.0)?;
        each("fcu.valve_opening", &f.valve_opening, |k, v| {
            within(k, v, 0.0, 1.0)
        })?;

        let p = &self.pump;
        if p.curve_a0 <= 0.0 {
            return fail("pump.curve_a0", p.curve_a0, "a shut-off head > 0");
        }
        positive("pump.rated_freq_hz", p.rated_freq_hz)?;
        positive("pump.rated_power_kw", p.rated_power_kw)?;
        within("pump.freq_hz", p.freq_hz, 1.0, 2.0 * p.rated_freq_hz)?;

        let h = &self.hydraulics;
        positive("hydraulics.pump_residual_tol_kpa", h.pump_residual_tol_kpa)?;
        positive("hydraulics.rel_flow_tol", h.rel_flow_tol)?;
        int_within(
            "hydraulics.max_iterations",
            h.max_iterations as u64,
            1,
            10_000,
        )?;
        within(
            "hydraulics.extra_coil_opening",
            h.extra_coil_opening,
            0.0,
            1.0,
        )?;

        let pl = &self.plant;
        within("plant.supply_water_c", pl.supply_water_c, 0.0, 30.0)?;
        within("plant.carnot_efficiency", pl.carnot_efficiency, 0.01, 1.0)?;
        non_negative("plant.evaporator_approach_k", pl.evaporator_approach_k)?;
        non_negative("plant.condenser_approach_k", pl.condenser_approach_k)?;
        positive("plant.cop_min", pl.cop_min)?;
        if pl.cop_max < pl.cop_min {
            return fail("plant.cop_max", pl.cop_max, "a COP >= plant.cop_min");
        }
        within("plant.latent_load_factor", pl.latent_load_factor, 0.0, 5.0)?;
        within("plant.base_load_kw", pl.base_load_kw, 0.0, 1000.0)?;
        within(
            "plant.distribution_ua_kw_per_k",
            pl.distribution_ua_kw_per_k,
            0.0,
            100.0,
        )?;
        within("plant.standby_kw", pl.standby_kw, 0.0, 100.0)?;
        within(
            "plant.compressor_kw_at_32c",
            pl.compressor_kw_at_32c,
            0.1,
            1000.0,
        )?;
        within(
            "plant.compressor_kw_per_k",
            pl.compressor_kw_per_k,
            -10.0,
            10.0,
        )?;

        let cf = &self.comfort;
        within("comfort.air_speed_m_s", cf.air_speed_m_s, 0.0, 1.0)?;
        within(
            "comfort.relative_humidity_pct",
            cf.relative_humidity_pct,
            0.0,
            100.0,
        )?;
        within("comfort.clothing_clo", cf.clothing_clo, 0.0, 2.0)?;
        within("comfort.metabolic_met", cf.metabolic_met, 0.8, 4.0)?;
        within("comfort.external_work_met", cf.external_work_met, 0.0, 2.0)?;

        non_negative("reward.lambda_p", self.reward.lambda_p)?;
        if crate::task_preset(&self.task.preset).is_none() {
            return fail(
                "task.preset",
                format!("{:?}", self.task.preset),
                "\"hvac\", \"paper\" or \"none\"",
            );
        }

        let ep = &self.episodes;
        int_within("episodes.start_minute", ep.start_minute as u64, 0, 1439)?;
        int_within(
            "episodes.end_minute",
            ep.end_minute as u64,
            ep.start_minute as u64 + 1,
            1440,
        )?;
        int_within(
            "episodes.physics_step_min",
            ep.physics_step_min as u64,
            1,
            60,
        )?;
        int_within(
            "episodes.control_step_min",
            ep.control_step_min as u64,
            ep.physics_step_min as u64,
            60,
        )?;
        if !ep.control_step_min.is_multiple_of(ep.physics_step_min) {
            return fail(
                "episodes.control_step_min",
                ep.control_step_min,
                "a multiple of episodes.physics_step_min",
            );
        }
        if !(ep.end_minute - ep.start_minute).is_multiple_of(ep.control_step_min) {
            return fail(
                "episodes.end_minute",
                ep.end_minute,
                "start_minute plus a whole number of control steps",
            );
        }
        within(
            "episodes.initial_temp_noise_c",
            ep.initial_temp_noise_c,
            0.0,
            10.0,
        )?;
        dates("episodes.heldout_days", &ep.heldout_days)?;
        dates("episodes.excluded_days", &ep.excluded_days)?;

        int_within(
            "calibration.max_iterations",
            c.max_iterations as u64,
            0,
            10_000,
        )?;
        within("calibration.beta_min", c.beta_min, 0.0, 1.0)?;
        within("calibration.beta_max", c.beta_max, c.beta_min, 10.0)?;
        within(
            "calibration.thermal_mass_factor_min",
            c.thermal_mass_factor_min,
            1.0,
            1000.0,
        )?;
        within(
            "calibration.thermal_mass_factor_max",
            c.thermal_mass_factor_max,
            c.thermal_mass_factor_min,
            1000.0,
        )?;
        within("calibration.coil_factor_min", c.coil_factor_min, 0.0, 10.0)?;
        within(
            "calibration.coil_factor_max",
            c.coil_factor_max,
            c.coil_factor_min,
            10.0,
        )?;
        within(
            "calibration.mass_factor_min",
            c.mass_factor_min,
            0.1,
            10_000.0,
        )?;
        within(
            "calibration.mass_factor_max",
            c.mass_factor_max,
            c.mass_factor_min,
            10_000.0,
        )?;
        positive(
            "calibration.mass_coupling_min_w_per_k",
            c.mass_coupling_min_w_per_k,
        )?;
        within(
            "calibration.mass_coupling_max_w_per_k",
            c.mass_coupling_max_w_per_k,
            c.mass_coupling_min_w_per_k,
            1e6,
        )?;
        within(
            "calibration.envelope_factor_min",
            c.envelope_factor_min,
            0.0,
            100.0,
        )?;
        within(
            "calibration.envelope_factor_max",
            c.envelope_factor_max,
            c.envelope_factor_min,
            100.0,
        )?;
        non_negative(
            "calibration.surroundings_ua_max_w_per_k",
            c.surroundings_ua_max_w_per_k,
        )?;
        non_negative("calibration.eta_max_w_per_k", c.eta_max_w_per_k)?;
        int_within(
            "calibration.energy_max_iterations",
            c.energy_max_iterations as u64,
            0,
            10_000,
        )?;
        within(
            "calibration.carnot_efficiency_min",
            c.carnot_efficiency_min,
            0.01,
            1.0,
        )?;
        within(
            "calibration.carnot_efficiency_max",
            c.carnot_efficiency_max,
            c.carnot_efficiency_min,
            1.0,
        )?;
        within(
            "calibration.latent_load_factor_max",
            c.latent_load_factor_max,
            0.0,
            5.0,
        )?;
        within(
            "calibration.base_load_max_kw",
            c.base_load_max_kw,
            0.0,
            1000.0,
        )?;
        within(
            "calibration.distribution_ua_max_kw_per_k",
            c.distribution_ua_max_kw_per_k,
            0.0,
            100.0,
        )?;
        within("calibration.standby_max_kw", c.standby_max_kw, 0.0, 100.0)?;
        if c.fitted_file.is_empty() {
            return fail("calibration.fitted_file", "\"\"", "a file name");
        }

        let p = &self.planner_labels;
        if p.planner.masked() {
            return fail(
                "planner_labels.planner",
                p.planner.name(),
                "an unmasked planner (mpc-oracle, mpc-forecast, ...): its labels make the masks",
            );
        }
        non_negative("planner_labels.margin", p.margin)?;
        int_within("planner_labels.starts", p.starts as u64, 1, 1000)?;
        within("planner_labels.explore", p.explore, 0.0, 1.0)?;
        int_within("planner_labels.k", p.k as u64, 1, 100_000)?;
        within("planner_labels.tau", p.tau, 0.0, 1.0)?;
        for (k, v) in [
            ("planner_labels.weight_zone_temp", p.weight_zone_temp),
            ("planner_labels.weight_occupancy", p.weight_occupancy),
            ("planner_labels.weight_outdoor_temp", p.weight_outdoor_temp),
            ("planner_labels.weight_prev_level", p.weight_prev_level),
            ("planner_labels.weight_time", p.weight_time),
        ] {
            non_negative(k, v)?;
        }
        if p.weight_zone_temp
            + p.weight_occupancy
            + p.weight_outdoor_temp
            + p.weight_prev_level
            + p.weight_time
            == 0.0
        {
            return fail(
                "planner_labels.weight_zone_temp",
                0.0,
                "at least one planner_labels.weight_* above 0 (the distance needs a feature)",
            );
        }

        let l = &self.labels;
        int_within("labels.k", l.k as u64, 1, 100_000)?;
        int_within("labels.dilate_up", l.dilate_up as u64, 0, 3)?;
        int_within("labels.dilate_down", l.dilate_down as u64, 0, 3)?;
        within("labels.tau", l.tau, 0.0, 1.0)?;
        for (k, v) in [
            ("labels.weight_zone_temp", l.weight_zone_temp),
            ("labels.weight_occupancy", l.weight_occupancy),
            ("labels.weight_outdoor_temp", l.weight_outdoor_temp),
            ("labels.weight_prev_levels", l.weight_prev_levels),
            ("labels.weight_time", l.weight_time),
        ] {
            non_negative(k, v)?;
        }
        if l.weight_zone_temp + l.weight_occupancy + l.weight_outdoor_temp == 0.0
            && l.weight_prev_levels + l.weight_time == 0.0
        {
            return fail(
                "labels.weight_zone_temp",
                0.0,
                "at least one labels.weight_* above 0 (the distance needs a feature)",
            );
        }

        let r = &self.tuned_rule;
        for (k, v) in [
            ("tuned_rule.setpoints_c", &r.setpoints_c),
            ("tuned_rule.dead_bands_k", &r.dead_bands_k),
            ("tuned_rule.level_steps_k", &r.level_steps_k),
        ] {
            if v.is_empty() {
                return fail(k, "[]", "at least one value");
            }
        }
        for &v in &r.setpoints_c {
            within("tuned_rule.setpoints_c", v, 10.0, 40.0)?;
        }
        for &v in &r.dead_bands_k {
            within("tuned_rule.dead_bands_k", v, 0.0, 10.0)?;
        }
        for &v in &r.level_steps_k {
            within("tuned_rule.level_steps_k", v, 0.01, 10.0)?;
        }
        if r.off_when_empty.is_empty() {
            return fail("tuned_rule.off_when_empty", "[]", "true, false or both");
        }
        int_within("tuned_rule.seeds", r.seeds as u64, 1, 1000)?;

        let m = &self.llm;
        int_within("llm.lora_rank", m.lora_rank as u64, 1, 4096)?;
        positive("llm.lora_alpha", m.lora_alpha)?;
        within("llm.lora_dropout", m.lora_dropout, 0.0, 0.99)?;
        int_within("llm.epochs", m.epochs as u64, 1, 10_000)?;
        int_within("llm.effective_batch", m.effective_batch as u64, 1, 65_536)?;
        within("llm.validation_share", m.validation_share, 0.0, 0.9)?;
        within("llm.learning_rate", m.learning_rate, 1e-9, 1.0)?;
        int_within(
            "llm.max_analysis_bytes",
            m.max_analysis_bytes as u64,
            1,
            4096,
        )?;
        int_within("llm.prompt_steps", m.prompt_steps as u64, 1, 5)?;
        within("llm.analysis_share", m.analysis_share, 0.0, 1.0)?;
        int_within("llm.hidden_size", m.hidden_size as u64, 8, 8192)?;
        int_within("llm.num_layers", m.num_layers as u64, 1, 128)?;
        int_within("llm.num_heads", m.num_heads as u64, 1, 128)?;
        int_within("llm.num_kv_heads", m.num_kv_heads as u64, 1, 128)?;
        if !m.hidden_size.is_multiple_of(m.num_heads)
            || !(m.hidden_size / m.num_heads).is_multiple_of(2)
        {
            return fail(
                "llm.hidden_size",
                m.hidden_size,
                format!(
                    "a multiple of 2 x llm.num_heads = {} (heads of even width)",
                    m.num_heads
                ),
            );
        }
        if !m.num_heads.is_multiple_of(m.num_kv_heads) {
            return fail(
                "llm.num_kv_heads",
                m.num_kv_heads,
                format!("a divisor of llm.num_heads = {}", m.num_heads),
            );
        }
        int_within(
            "llm.intermediate_size",
            m.intermediate_size as u64,
            1,
            1 << 20,
        )?;
        int_within("llm.max_positions", m.max_positions as u64, 64, 1 << 20)?;
        int_within("llm.pretrain_epochs", m.pretrain_epochs as u64, 1, 10_000)?;
        within(
            "llm.pretrain_learning_rate",
            m.pretrain_learning_rate,
            1e-9,
            1.0,
        )?;
        int_within(
            "llm.pretrain_sim_days",
            m.pretrain_sim_days as u64,
            0,
            100_000,
        )?;
        within("llm.sim_explore", m.sim_explore, 0.0, 1.0)?;

        let ms = &self.mask_service;
        if ms.placement == crate::MaskPlacement::Worker && !ms.source.computable_in_worker() {
            return fail(
                "mask_service.placement",
                "\"worker\"",
                format!(
                    "\"auto\" or \"service\" with source = \"{}\": workers compute only the knn, full and fixed masks themselves",
                    ms.source
                ),
            );
        }
        int_within("mask_service.max_batch", ms.max_batch as u64, 1, 4096)?;
        int_within("mask_service.max_clients", ms.max_clients as u64, 1, 65_536)?;
        int_within(
            "mask_service.request_timeout_ms",
            ms.request_timeout_ms,
            1,
            3_600_000,
        )?;
        positive("mask_service.cache_temp_step_c", ms.cache_temp_step_c)?;
        positive("mask_service.cache_occupancy_step", ms.cache_occupancy_step)?;
        positive("mask_service.cache_outdoor_step_c", ms.cache_outdoor_step_c)?;
        within(
            "mask_service.cache_time_step_min",
            ms.cache_time_step_min,
            1.0,
            1440.0,
        )?;
        int_within(
            "mask_service.cache_max_entries",
            ms.cache_max_entries,
            1,
            1 << 32,
        )?;
        int_within(
            "mask_service.max_requests_per_client",
            ms.max_requests_per_client as u64,
            1,
            4096,
        )?;
        if ms.fixed_zone_sets.len() != 7 || ms.fixed_zone_sets.iter().any(|&s| s == 0 || s > 0b1111)
        {
            return fail(
                "mask_service.fixed_zone_sets",
                format!("{:?}", ms.fixed_zone_sets),
                "7 level sets, one per FCU, each a bit set of levels 0..3 in 1..=15 (15 = all levels)",
            );
        }

        let d = &self.dqn;
        if !(d.gamma > 0.0 && d.gamma <= 1.0) {
            return fail("dqn.gamma", d.gamma, "a discount in (0, 1]");
        }
        int_within("dqn.batch_size", d.batch_size as u64, 1, 1 << 20)?;
        int_within(
            "dqn.buffer_size",
            d.buffer_size,
            d.batch_size as u64,
            1 << 32,
        )?;
        if d.hidden.is_empty() || d.hidden.contains(&0) {
            return fail(
                "dqn.hidden",
                format!("{:?}", d.hidden),
                "one or more layer widths > 0",
            );
        }
        within("dqn.learning_rate", d.learning_rate, 1e-9, 1.0)?;
        within(
            "dqn.exploration_final_eps",
            d.exploration_final_eps,
            0.0,
            1.0,
        )?;
        within("dqn.exploration_fraction", d.exploration_fraction, 0.0, 1.0)?;
        int_within(
            "dqn.target_update_interval",
            d.target_update_interval as u64,
            1,
            u32::MAX as u64,
        )?;
        int_within("dqn.train_freq", d.train_freq as u64, 1, u32::MAX as u64)?;
        positive("dqn.mask_penalty", d.mask_penalty)?;
        within("dqn.reward_scale", d.reward_scale, 1e-9, 1e9)?;
        within("dqn.max_grad_norm", d.max_grad_norm, 0.0, 1e12)?;
        int_within("dqn.n_step", d.n_step as u64, 1, 120)?;
        within("dqn.lr_final_fraction", d.lr_final_fraction, 0.0, 1.0)?;
        within("dqn.policy_average", d.policy_average, 0.0, 1.0)?;
        if d.decomposed && d.head != crate::QHead::Factored {
            return fail(
                "dqn.decomposed",
                true,
                "false unless dqn.head = \"factored\" (the zones' parts need a branch each)",
            );
        }
        within("dqn.teacher_weight", d.teacher_weight, 0.0, 1e6)?;
        within("dqn.teacher_margin", d.teacher_margin, 0.0, 1e6)?;
        within("dqn.teacher_rl_weight", d.teacher_rl_weight, 0.0, 1e6)?;
        int_within("dqn.teacher_buffer", d.teacher_buffer, 1, 100_000_000)?;
        int_within("dqn.teacher_threads", d.teacher_threads as u64, 1, 1024)?;
        if !(0.0..1.0).contains(&d.teacher_share) {
            return fail(
                "dqn.teacher_share",
                d.teacher_share,
                "a share in [0, 1): the demonstrations' part of each batch, the rest from the replay (0: a separate batch of them)",
            );
        }

        let mp = &self.mpc;
        for (i, name) in mp.controllers.iter().enumerate() {
            let key = format!("mpc.controllers[{i}]");
            if mp.controllers[..i].contains(name) {
                return fail(key, name, "each controller once");
            }
        }
        int_within("mpc.horizon_steps", mp.horizon_steps as u64, 1, 120)?;
        int_within(
            "mpc.block_steps",
            mp.block_steps as u64,
            1,
            mp.horizon_steps as u64,
        )?;
        int_within("mpc.sweeps", mp.sweeps as u64, 1, 50)?;
        within("mpc.outdoor_error_c", mp.outdoor_error_c, 0.0, 20.0)?;
        within("mpc.irradiance_error", mp.irradiance_error, 0.0, 5.0)?;

        let pp = &self.pipeline;
        int_within("pipeline.workers", pp.workers as u64, 1, 1024)?;
        int_within(
            "pipeline.envs_per_worker",
            pp.envs_per_worker as u64,
            1,
            65_536,
        )?;
        positive("pipeline.replay_ratio", pp.replay_ratio)?;
        int_within("pipeline.batch_steps", pp.batch_steps as u64, 1, 4096)?;
        int_within("pipeline.queue_batches", pp.queue_batches as u64, 1, 4096)?;
        int_within(
            "pipeline.snapshot_interval_ms",
            pp.snapshot_interval_ms,
            1,
            3_600_000,
        )?;
        positive("pipeline.stall_timeout_s", pp.stall_timeout_s)?;
        int_within(
            "tunnel.window_batches",
            self.tunnel.window_batches as u64,
            1,
            4096,
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::is_iso_date;

    #[test]
    fn iso_dates() {
        assert!(is_iso_date("2021-08-10"));
        assert!(is_iso_date("2020-02-29"));
        assert!(!is_iso_date("2021-02-29"));
        assert!(!is_iso_date("2021/08/10"));
        assert!(!is_iso_date("2021-8-10"));
    }
}
