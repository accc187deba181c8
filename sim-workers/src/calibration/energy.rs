//! Energy calibration: the heat-pump model ([`crate::plant`]) fitted to the building's
//! meter.
//!
//! The meter is `pump_1`'s `Active_power` (kW). Despite its name it reads the heat pump,
//! not the circulating pump, and not the fans (docs/RESULTS.md "Energy against the meter" gives the evidence): 0.0 kW
//! whenever the plant is off (nights, the plant-off Sundays); while the plant runs, 0.0 or
//! 0.8 kW between compressor runs — also with the pump running at 30–40 Hz and 140 kPa
//! across it, where the pump's affinity law says 0.6–1.5 kW — and 7–10 kW while the
//! compressor runs, whatever the fans do.
//!
//! Each training day is replayed through the fitted zones (the logged fan levels, the
//! recorded supply water), giving the coils' sensible load minute by minute; the plant then
//! runs on the recorded schedule. The running compressor's input is measured directly (a
//! line through the meter's minutes above [`COMPRESSOR_ON_KW`] against the outdoor
//! temperature); the latent factor, base and distribution loads and the standby draw are
//! fitted by the same Levenberg–Marquardt as the zones, on the control
//! steps' mean power (the model averages the compressor's cycling over a step, so a
//! minute-level residual would only add the cycling's noise). The Carnot fraction stays at
//! its configured value unless `calibration.fit_carnot_efficiency`: without a measured
//! cooling load, scaling the COP and every load by the same factor leaves the meter
//! unchanged, so the meter cannot tell them apart.

use hvacrl_config::{Config, PlantConfig};
use serde::Serialize;

use super::{levenberg_marquardt, ReplayTrace};
use crate::plant::Plant;
use crate::thermal::ZoneParams;
use crate::{SimError, N_ZONES};

/// Meter readings above this (kW) are minutes with the compressor running (the meter
/// reads 0 or 0.8 kW otherwise; 0.8 to 7 kW occurs on < 1 % of running minutes).
pub const COMPRESSOR_ON_KW: f64 = 3.0;

/// Days metered below this (kWh) had the plant off: left out of the percentage errors.
const MIN_METERED_KWH: f64 = 1.0;

/// One day's replay for the energy fit: per physics step, the coils' sensible load, the
/// outdoor and supply-water temperatures, the recorded plant schedule and the meter.
#[derive(Clone, Debug)]
pub struct EnergyTrace {
    pub date: String,
    /// Minute of the day of each step.
    pub minutes: Vec<u32>,
    coil_w: Vec<f64>,
    outdoor_c: Vec<f64>,
    supply_c: Vec<f64>,
    plant_on: Vec<bool>,
    meter_kw: Vec<Option<f64>>,
    dt_h: f64,
    /// Physics steps per control step.
    per_step: usize,
}

impl EnergyTrace {
    /// From a day's replay trace under `zones`; `start_minute` is the trace's first minute.
    pub fn build(
        cfg: &Config,
        trace: &ReplayTrace,
        zones: &ZoneParams,
        start_minute: u32,
    ) -> EnergyTrace {
        let phys = cfg.episodes.physics_step_min.max(1);
        let per_step = (cfg.episodes.control_step_min / phys).max(1) as usize;
        let n = trace.inputs.len();
        EnergyTrace {
            date: trace.date.clone(),
            minutes: (0..n as u32).map(|i| start_minute + i * phys).collect(),
            coil_w: trace.coil_loads_w(zones),
            outdoor_c: trace.inputs.iter().map(|i| i.outdoor_c).collect(),
            supply_c: trace.water_in_c.clone(),
            // The meter followed the real plant: the recorded schedule where known.
            plant_on: (0..n)
                .map(|m| trace.plant_on[m].unwrap_or(trace.any_fan[m]))
                .collect(),
            meter_kw: trace.meter_kw.clone(),
            dt_h: trace.dt_s / 3600.0,
            per_step,
        }
    }

    /// Simulated heat-pump power at each step, kW.
    pub fn simulate_kw(&self, plant: &Plant) -> Vec<f64> {
        (0..self.coil_w.len())
            .map(|m| {
                plant
                    .draw(
                        self.coil_w[m],
                        self.outdoor_c[m],
                        self.supply_c[m],
                        self.plant_on[m],
                    )
                    .kw
            })
            .collect()
    }

    /// The meter at each step, kW.
    pub fn meter_kw(&self) -> &[Option<f64>] {
        &self.meter_kw
    }

    /// Mean (simulated − metered) power of each control step with a reading, kW.
    fn step_residuals(&self, plant: &Plant, out: &mut Vec<f64>) {
        let sim = self.simulate_kw(plant);
        // A block without a reading keeps its slot (fixed layout for the Jacobian).
        out.extend(block_errors(&sim, &self.meter_kw, self.per_step).map(|e| e.unwrap_or(0.0)));
    }
}

/// One day's energy, simulated against metered, over the minutes with a reading.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DayEnergy {
    pub date: String,
    pub sim_kwh: f64,
    pub meter_kwh: f64,
    /// (simulated − metered) / metered, %; None on a day the plant did not run.
    pub error_pct: Option<f64>,
    /// Minutes without a meter reading (left out of both sums).
    pub meter_missing_minutes: usize,
}

/// Simulated heat-pump energy against the meter over a set of days.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EnergyReport {
    pub days: Vec<DayEnergy>,
    /// Mean of |daily error| over the days the plant ran, %.
    pub daily_kwh_error_pct_mean_abs: Option<f64>,
    /// Error of the days' summed energy, %.
    pub total_kwh_error_pct: Option<f64>,
    /// RMSE of the minute's simulated (duty-averaged) against the metered power, kW. The
    /// meter reads the compressor on or off, so this includes the cycling the model
    /// averages out.
    pub minute_rmse_kw: f64,
    /// RMSE of the control steps' mean power, kW.
    pub step_rmse_kw: f64,
    /// RMSE of the hours' mean power, kW.
    pub hourly_rmse_kw: f64,
}

/// Mean (simulated − metered) power of each block of `len` steps, over its steps with a
/// reading; `None` for a block without one.
fn block_errors<'a>(
    sim: &'a [f64],
    meter: &'a [Option<f64>],
    len: usize,
) -> impl Iterator<Item = Option<f64>> + 'a {
    sim.chunks(len).zip(meter.chunks(len)).map(|(s, r)| {
        let (mut d, mut k) = (0.0, 0usize);
        for (a, b) in s.iter().zip(r) {
            if let Some(b) = b {
                d += a - b;
                k += 1;
            }
        }
        (k > 0).then(|| d / k as f64)
    })
}

fn rmse_of_blocks(sim: &[f64], meter: &[Option<f64>], len: usize, sq: &mut f64, n: &mut usize) {
    for e in block_errors(sim, meter, len).flatten() {
        *sq += e * e;
        *n += 1;
    }
}

/// Simulated against metered energy over `traces` with `plant`.
pub fn energy_report(traces: &[EnergyTrace], plant: &Plant) -> EnergyReport {
    let mut days = Vec::with_capacity(traces.len());
    let (mut sq_min, mut n_min) = (0.0, 0usize);
    let (mut sq_step, mut n_step) = (0.0, 0usize);
    let (mut sq_hour, mut n_hour) = (0.0, 0usize);
    for t in traces {
        let sim = t.simulate_kw(plant);
        rmse_of_blocks(&sim, &t.meter_kw, 1, &mut sq_min, &mut n_min);
        rmse_of_blocks(&sim, &t.meter_kw, t.per_step, &mut sq_step, &mut n_step);
        let per_hour = ((1.0 / t.dt_h).round() as usize).max(1);
        rmse_of_blocks(&sim, &t.meter_kw, per_hour, &mut sq_hour, &mut n_hour);
        let (mut s_kwh, mut m_kwh, mut missing) = (0.0, 0.0, 0usize);
        for (s, r) in sim.iter().zip(&t.meter_kw) {
            match r {
                Some(r) => {
                    s_kwh += s * t.dt_h;
                    m_kwh += r * t.dt_h;
                }
                None => missing += 1,
            }
        }
        days.push(DayEnergy {
            date: t.date.clone(),
            sim_kwh: s_kwh,
            meter_kwh: m_kwh,
            error_pct: (m_kwh >= MIN_METERED_KWH).then(|| 100.0 * (s_kwh - m_kwh) / m_kwh),
            meter_missing_minutes: missing,
        });
    }
    let errs: Vec<f64> = days.iter().filter_map(|d| d.error_pct).collect();
    let (s_all, m_all): (f64, f64) = days
        .iter()
        .filter(|d| d.error_pct.is_some())
        .fold((0.0, 0.0), |(a, b), d| (a + d.sim_kwh, b + d.meter_kwh));
    let rms = |sq: f64, n: usize| {
        if n > 0 {
            (sq / n as f64).sqrt()
        } else {
            f64::NAN
        }
    };
    EnergyReport {
        daily_kwh_error_pct_mean_abs: (!errs.is_empty())
            .then(|| errs.iter().map(|e| e.abs()).sum::<f64>() / errs.len() as f64),
        total_kwh_error_pct: (m_all > 0.0).then(|| 100.0 * (s_all - m_all) / m_all),
        minute_rmse_kw: rms(sq_min, n_min),
        step_rmse_kw: rms(sq_step, n_step),
        hourly_rmse_kw: rms(sq_hour, n_hour),
        days,
    }
}

/// The running compressor's input against the outdoor temperature, measured on the meter.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct CompressorFit {
    /// Training minutes with the plant on and the meter above [`COMPRESSOR_ON_KW`].
    pub minutes: usize,
    pub kw_at_32c: f64,
    pub kw_per_k: f64,
    /// Scatter of those minutes about the line, kW.
    pub rmse_kw: f64,
}

/// Least-squares line `kW = a + b · (T_out − 32)` through the compressor-on minutes.
pub fn fit_compressor(traces: &[EnergyTrace]) -> Option<CompressorFit> {
    let pts: Vec<(f64, f64)> = traces
        .iter()
        .flat_map(|t| {
            (0..t.meter_kw.len()).filter_map(move |m| {
                t.meter_kw[m]
                    .filter(|&kw| t.plant_on[m] && kw > COMPRESSOR_ON_KW)
                    .map(|kw| (t.outdoor_c[m] - 32.0, kw))
            })
        })
        .collect();
    if pts.len() < 10 {
        return None;
    }
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let b = if sxx > 1e-9 { sxy / sxx } else { 0.0 };
    let a = my - b * mx;
    let rmse = (pts.iter().map(|p| (a + b * p.0 - p.1).powi(2)).sum::<f64>() / n).sqrt();
    Some(CompressorFit {
        minutes: pts.len(),
        kw_at_32c: a,
        kw_per_k: b,
        rmse_kw: rmse,
    })
}

fitted_section! {
    /// The fitted plant parameters, as they go into `[plant]`.
    pub struct FittedPlant from plant: PlantConfig {
        carnot_efficiency: f64,
        latent_load_factor: f64,
        base_load_kw: f64,
        distribution_ua_kw_per_k: f64,
        standby_kw: f64,
        compressor_kw_at_32c: f64,
        compressor_kw_per_k: f64,
    }
}

impl FittedPlant {
    fn to_vec(&self) -> Vec<f64> {
        vec![
            self.carnot_efficiency,
            self.latent_load_factor,
            self.base_load_kw,
            self.distribution_ua_kw_per_k,
            self.standby_kw,
        ]
    }

    fn with_vec(&self, v: &[f64]) -> FittedPlant {
        FittedPlant {
            carnot_efficiency: v[0],
            latent_load_factor: v[1],
            base_load_kw: v[2],
            distribution_ua_kw_per_k: v[3],
            standby_kw: v[4],
            ..self.clone()
        }
    }

    /// The plant of `cfg` with these parameters (only the plant section is copied: this
    /// runs once per residual evaluation of the fit).
    fn plant(&self, cfg: &Config) -> Plant {
        let mut p = cfg.plant.clone();
        self.apply_to(&mut p);
        Plant::new(&p)
    }
}

/// The outcome of [`calibrate_energy`].
#[derive(Clone, Debug, Serialize)]
pub struct EnergyCalibration {
    /// What the meter covers (docs/SIMULATOR.md "Energy").
    pub meter: String,
    /// The running compressor's input, measured (None: too few compressor-on minutes; the
    /// config's values are kept).
    pub compressor: Option<CompressorFit>,
    /// The plant before the fit (the config's values), on the fitted zones.
    pub train_before: EnergyReport,
    pub train: EnergyReport,
    pub heldout_before: EnergyReport,
    pub heldout: EnergyReport,
    pub iterations: u32,
    /// Sum of squared control-step residuals, kW².
    pub initial_cost: f64,
    pub final_cost: f64,
    pub fitted: FittedPlant,
}

/// What the meter covers, as established from the record (docs/SIMULATOR.md "Energy").
pub const METER_COVERS: &str = "pump_1 Active_power meters the heat pump (compressor and its \
    auxiliaries) only: 0.0 kW whenever the plant is off; 0.0 or 0.8 kW between compressor runs \
    also while the circulating pump runs at 30-40 Hz (affinity law: 0.6-1.5 kW) and with up \
    to six FCU fans on; 7-10 kW while the compressor runs";

/// What the record says about what its meter covers: the figures behind [`METER_COVERS`],
/// over 09:00–19:00 of every recorded day (docs/SIMULATOR.md "Energy").
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct MeterEvidence {
    /// Working minutes with a meter reading and a known pump state.
    pub minutes: usize,
    /// Minutes with the pump (plant) off, and the largest reading among them, kW.
    pub plant_off_minutes: usize,
    pub plant_off_max_kw: f64,
    /// Minutes with the pump on.
    pub plant_on_minutes: usize,
    /// Minutes with the pump on and the meter at exactly 0.0 kW.
    pub zero_while_pump_on_minutes: usize,
    /// Median supply − return pressure at the pump over those minutes, kPa (pump off: the
    /// median over the plant-off minutes beside it).
    pub pump_dp_kpa_zero_while_on: Option<f64>,
    pub pump_dp_kpa_plant_off: Option<f64>,
    /// Those minutes by the number of logged FCUs running (0..=6; room 3 has no log).
    pub zero_while_pump_on_by_running_fcus: Vec<usize>,
    /// Readings between 0 and [`COMPRESSOR_ON_KW`] with the pump on, by pump frequency:
    /// (Hz, median kW, minutes, the pump's affinity-law power at that frequency, kW).
    pub auxiliary_kw_by_pump_hz: Vec<(f64, f64, usize, f64)>,
    /// Minutes above [`COMPRESSOR_ON_KW`] and their mean, kW.
    pub compressor_minutes: usize,
    pub compressor_mean_kw: f64,
    /// The compressor's input by outdoor temperature band: (from °C, to °C, mean kW, minutes).
    pub compressor_kw_by_outdoor_c: Vec<(f64, f64, f64, usize)>,
    /// Mean reading with the pump on by the number of logged FCUs running (0..=6), kW,
    /// and the share of those minutes with the compressor running.
    pub mean_kw_by_running_fcus: Vec<(usize, f64, f64, usize)>,
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// The meter's evidence from `record`, with the pump's nameplate from `cfg`.
pub fn meter_evidence(record: &crate::record::Record, cfg: &Config) -> MeterEvidence {
    use crate::record::{WORK_END_MINUTE, WORK_START_MINUTE};
    let pump = crate::building::pump_curve(cfg);
    let table = record.pump_table();
    let (sup, ret) = (
        table.column_index("supply_pressure"),
        table.column_index("return_pressure"),
    );
    let dp = |d: usize, m: usize| -> Option<f64> {
        let td = table.day_index(record.days()[d])?;
        let s = table.value(sup?, td, m)?;
        let r = table.value(ret?, td, m)?;
        Some((s - r) / 1000.0)
    };
    let mut ev = MeterEvidence {
        minutes: 0,
        plant_off_minutes: 0,
        plant_off_max_kw: 0.0,
        plant_on_minutes: 0,
        zero_while_pump_on_minutes: 0,
        pump_dp_kpa_zero_while_on: None,
        pump_dp_kpa_plant_off: None,
        zero_while_pump_on_by_running_fcus: vec![0; 7],
        auxiliary_kw_by_pump_hz: Vec::new(),
        compressor_minutes: 0,
        compressor_mean_kw: 0.0,
        compressor_kw_by_outdoor_c: Vec::new(),
        mean_kw_by_running_fcus: Vec::new(),
    };
    let (mut dp_zero, mut dp_off) = (Vec::new(), Vec::new());
    let mut aux: std::collections::BTreeMap<i64, Vec<f64>> = Default::default();
    let bands = [20.0, 24.0, 28.0, 30.0, 32.0, 34.0, 36.0, 40.0];
    let mut band_sum = vec![(0.0, 0usize); bands.len() - 1];
    let mut by_fcus = [(0.0, 0usize, 0usize); 7];
    for d in 0..record.days().len() {
        for m in WORK_START_MINUTE..WORK_END_MINUTE {
            let (Some(kw), Some(on)) = (record.pump_power_kw(d, m), record.pump_on(d, m)) else {
                continue;
            };
            ev.minutes += 1;
            if !on {
                ev.plant_off_minutes += 1;
                ev.plant_off_max_kw = ev.plant_off_max_kw.max(kw);
                dp_off.extend(dp(d, m));
                continue;
            }
            ev.plant_on_minutes += 1;
            let levels: Vec<Option<u8>> = (0..N_ZONES).map(|z| record.fan_level(d, z, m)).collect();
            let logged = levels.iter().filter(|l| l.is_some()).count();
            let running = levels.iter().filter(|l| l.is_some_and(|l| l > 0)).count();
            // Only minutes where every FCU with a log (all but room 3) has a level.
            let complete = logged + 1 >= N_ZONES;
            if kw == 0.0 {
                ev.zero_while_pump_on_minutes += 1;
                dp_zero.extend(dp(d, m));
                if complete {
                    ev.zero_while_pump_on_by_running_fcus[running.min(6)] += 1;
                }
            } else if kw < COMPRESSOR_ON_KW {
                if let Some(f) = record.pump_freq_hz(d, m) {
                    aux.entry(f.round() as i64).or_default().push(kw);
                }
            } else {
                ev.compressor_minutes += 1;
                ev.compressor_mean_kw += kw;
                let t = record.outdoor_temp_c(d, m);
                if let Some(b) = bands.windows(2).position(|w| t > w[0] && t <= w[1]) {
                    band_sum[b].0 += kw;
                    band_sum[b].1 += 1;
                }
            }
            if complete {
                let e = &mut by_fcus[running.min(6)];
                e.0 += kw;
                e.1 += 1;
                e.2 += usize::from(kw > COMPRESSOR_ON_KW);
            }
        }
    }
    if ev.compressor_minutes > 0 {
        ev.compressor_mean_kw /= ev.compressor_minutes as f64;
    }
    ev.pump_dp_kpa_zero_while_on = median(dp_zero);
    ev.pump_dp_kpa_plant_off = median(dp_off);
    ev.auxiliary_kw_by_pump_hz = aux
        .into_iter()
        .filter(|(_, v)| v.len() >= 5)
        .map(|(f, v)| {
            let n = v.len();
            let hz = f as f64;
            (hz, median(v).unwrap_or(f64::NAN), n, pump.power_kw(hz))
        })
        .collect();
    ev.compressor_kw_by_outdoor_c = bands
        .windows(2)
        .zip(&band_sum)
        .filter(|(_, s)| s.1 > 0)
        .map(|(w, s)| (w[0], w[1], s.0 / s.1 as f64, s.1))
        .collect();
    ev.mean_kw_by_running_fcus = by_fcus
        .iter()
        .enumerate()
        .filter(|(_, e)| e.1 > 0)
        .map(|(k, e)| (k, e.0 / e.1 as f64, e.2 as f64 / e.1 as f64, e.1))
        .collect();
    ev
}

/// Fit the plant's energy parameters of `cfg` to the meter on `train`; report before and
/// after on `train` and `heldout`. `progress(iteration, cost)` after each LM iteration.
pub fn calibrate_energy(
    cfg: &Config,
    train: &[EnergyTrace],
    heldout: &[EnergyTrace],
    mut progress: impl FnMut(u32, f64),
) -> Result<EnergyCalibration, SimError> {
    let readings = train
        .iter()
        .map(|t| t.meter_kw.iter().filter(|r| r.is_some()).count())
        .sum::<usize>();
    if readings == 0 {
        return Err(SimError::InvalidInput(
            "energy calibration: the training days have no heat-pump meter reading \
             (pump_1 Active_power); set calibration.fit_energy = false to fit the zones only"
                .into(),
        ));
    }
    let start = FittedPlant::from_config(cfg);
    let before = start.plant(cfg);
    let train_before = energy_report(train, &before);
    let heldout_before = energy_report(heldout, &before);

    let compressor = fit_compressor(train);
    let mut base = start.clone();
    if let Some(c) = &compressor {
        base.compressor_kw_at_32c = c.kw_at_32c;
        base.compressor_kw_per_k = c.kw_per_k;
    }
    let c = &cfg.calibration;
    let bounds = [
        (c.carnot_efficiency_min, c.carnot_efficiency_max),
        (0.0, c.latent_load_factor_max),
        (0.0, c.base_load_max_kw),
        (0.0, c.distribution_ua_max_kw_per_k),
        (0.0, c.standby_max_kw),
    ];
    let theta: Vec<f64> = base
        .to_vec()
        .iter()
        .zip(&bounds)
        .map(|(&x, &(lo, hi))| x.clamp(lo, hi))
        .collect();
    let residuals = |t: &[f64], out: &mut Vec<f64>| {
        out.clear();
        let plant = base.with_vec(t).plant(cfg);
        for tr in train {
            tr.step_residuals(&plant, out);
        }
    };
    // The meter measures electrical input only: the COP's level and the load's scale are
    // one degree of freedom, so the Carnot fraction is fitted only when asked.
    let free: Vec<usize> = (0..bounds.len())
        .filter(|&p| p > 0 || cfg.calibration.fit_carnot_efficiency)
        .collect();
    let lm = levenberg_marquardt(
        residuals,
        theta,
        &bounds,
        &free,
        cfg.calibration.energy_max_iterations,
        &mut progress,
    );
    let fitted = base.with_vec(&lm.theta);
    let after = fitted.plant(cfg);
    Ok(EnergyCalibration {
        meter: METER_COVERS.to_string(),
        compressor,
        train: energy_report(train, &after),
        heldout: energy_report(heldout, &after),
        train_before,
        heldout_before,
        iterations: lm.iterations,
        initial_cost: lm.initial_cost,
        final_cost: lm.final_cost,
        fitted,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::tests::library_without;
    use crate::record::{DataSource, Record};

    fn synthetic(meter: Vec<Option<f64>>, outdoor: Vec<f64>) -> EnergyTrace {
        let n = meter.len();
        EnergyTrace {
            date: "2021-08-10".into(),
            minutes: (0..n as u32).map(|i| 540 + i).collect(),
            coil_w: vec![0.0; n],
            outdoor_c: outdoor,
            supply_c: vec![9.0; n],
            plant_on: vec![true; n],
            meter_kw: meter,
            dt_h: 1.0 / 60.0,
            per_step: 5,
        }
    }

    #[test]
    fn the_record_shows_a_meter_on_the_heat_pump_alone() {
        let record = Record::load(&DataSource::Embedded).unwrap();
        let ev = meter_evidence(&record, &Config::defaults());
        // Plant off: the meter reads nothing.
        assert!(ev.plant_off_minutes > 1000);
        assert_eq!(ev.plant_off_max_kw, 0.0);
        // Pump on and pushing water, meter at zero: the pump is not on it.
        assert!(ev.zero_while_pump_on_minutes > 1000, "{ev:?}");
        assert!(ev.pump_dp_kpa_zero_while_on.unwrap() > 100.0);
        assert!(ev.pump_dp_kpa_plant_off.unwrap() < 5.0);
        // ... nor are the fans: zero with five or six of them running.
        assert!(
            ev.zero_while_pump_on_by_running_fcus[5] + ev.zero_while_pump_on_by_running_fcus[6]
                > 50
        );
        // The auxiliary step does not follow the pump's affinity law.
        let lo = ev
            .auxiliary_kw_by_pump_hz
            .iter()
            .find(|a| a.0 == 30.0)
            .unwrap();
        let hi = ev
            .auxiliary_kw_by_pump_hz
            .iter()
            .find(|a| a.0 == 38.0)
            .unwrap();
        assert!((lo.1 - hi.1).abs() < 0.05, "{lo:?} {hi:?}");
        assert!(hi.3 > 1.5 * lo.3);
        // The compressor draws more in hotter air.
        let b = &ev.compressor_kw_by_outdoor_c;
        assert!(b.first().unwrap().2 < b.last().unwrap().2 - 1.0, "{b:?}");
    }

    #[test]
    fn the_compressor_line_is_measured_on_running_minutes_only() {
        // Running minutes on 8.8 + 0.15 (T - 32); idle minutes at 0 and 0.8 kW are ignored.
        let outdoor: Vec<f64> = (0..200).map(|i| 24.0 + (i % 13) as f64).collect();
        let meter = outdoor
            .iter()
            .enumerate()
            .map(|(i, t)| {
                Some(match i % 3 {
                    0 => 0.0,
                    1 => 0.8,
                    _ => 8.8 + 0.15 * (t - 32.0),
                })
            })
            .collect();
        let fit = fit_compressor(&[synthetic(meter, outdoor)]).unwrap();
        assert!((fit.kw_at_32c - 8.8).abs() < 1e-9, "{fit:?}");
        assert!((fit.kw_per_k - 0.15).abs() < 1e-9);
        assert!(fit.rmse_kw < 1e-9);
        assert!(fit.minutes < 200);
    }

    #[test]
    fn daily_errors_skip_missing_minutes_and_plant_off_days() {
        let cfg = Config::defaults();
        let mut plant_cfg = cfg.plant.clone();
        plant_cfg.base_load_kw = 6.0;
        plant_cfg.distribution_ua_kw_per_k = 0.0;
        plant_cfg.standby_kw = 0.0;
        let plant = Plant::new(&plant_cfg);
        let n = 600;
        let expect = plant.draw(0.0, 30.0, 9.0, true).kw;
        let mut meter = vec![Some(expect * 1.25); n];
        meter[7] = None;
        let on = synthetic(meter, vec![30.0; n]);
        let mut off = synthetic(vec![Some(0.0); n], vec![30.0; n]);
        off.plant_on = vec![false; n];
        off.date = "2021-08-15".into();
        let r = energy_report(&[on, off], &plant);
        let d = &r.days[0];
        assert_eq!(d.meter_missing_minutes, 1);
        assert!((d.sim_kwh - expect * 599.0 / 60.0).abs() < 1e-9);
        assert!((d.error_pct.unwrap() - 100.0 * (1.0 / 1.25 - 1.0)).abs() < 1e-9);
        assert_eq!(
            r.days[1].error_pct, None,
            "a plant-off day has no percentage"
        );
        assert!((r.daily_kwh_error_pct_mean_abs.unwrap() - 20.0).abs() < 1e-9);
        assert!((r.step_rmse_kw - expect * 0.25 / 2f64.sqrt()).abs() < 1e-9);
    }

    #[test]
    fn the_fit_recovers_known_parameters_from_a_synthetic_meter() {
        // Real days' coil loads and weather, and a meter made by the model with known
        // parameters, switched on and off minute by minute like the real compressor (each
        // minute is either a full run at the compressor's input or standby, with the runs
        // spread so that every stretch carries the model's duty): the fit from the
        // nameplate plant must find the compressor's line exactly and the loads closely.
        let mut cfg = Config::defaults();
        let lib = library_without(
            &mut cfg,
            &[
                "2021-08-07",
                "2021-08-13",
                "2021-08-14",
                "2021-08-15",
                "2021-08-16",
                "2021-08-18",
                "2021-08-19",
                "2021-08-21",
                "2021-08-22",
            ],
        );
        let zones = ZoneParams::new(&cfg);
        let truth = FittedPlant {
            carnot_efficiency: Config::nameplate().plant.carnot_efficiency,
            latent_load_factor: 0.4,
            base_load_kw: 3.0,
            distribution_ua_kw_per_k: 0.15,
            standby_kw: 0.3,
            compressor_kw_at_32c: 8.8,
            compressor_kw_per_k: 0.15,
        };
        let true_plant = truth.plant(&cfg);
        let traces: Vec<EnergyTrace> = lib
            .train()
            .iter()
            .map(|&i| {
                let rt = ReplayTrace::build(&cfg, lib.day(i)).unwrap();
                let mut t = EnergyTrace::build(&cfg, &rt, &zones, cfg.episodes.start_minute);
                let mut acc = 0.0;
                t.meter_kw = (0..t.coil_w.len())
                    .map(|m| {
                        let d = true_plant.draw(
                            t.coil_w[m],
                            t.outdoor_c[m],
                            t.supply_c[m],
                            t.plant_on[m],
                        );
                        if !t.plant_on[m] {
                            return Some(0.0);
                        }
                        acc += d.duty;
                        Some(if acc >= 1.0 {
                            acc -= 1.0;
                            true_plant.compressor_kw(t.outdoor_c[m])
                        } else {
                            truth.standby_kw
                        })
                    })
                    .collect();
                t
            })
            .collect();
        assert_eq!(traces.len(), 3);
        let mut start = Config::nameplate();
        start.zones = cfg.zones.clone();
        let fit = calibrate_energy(&start, &traces, &traces, |_, _| {}).unwrap();
        let c = fit.compressor.as_ref().unwrap();
        assert!(
            (c.kw_at_32c - 8.8).abs() < 1e-6 && (c.kw_per_k - 0.15).abs() < 1e-6,
            "{c:?}"
        );
        let f = &fit.fitted;
        assert!((f.base_load_kw - 3.0).abs() < 1.0, "{f:?}");
        assert!((f.latent_load_factor - 0.4).abs() < 0.2, "{f:?}");
        // The standby draw and the distribution term trade off against each other on a
        // cycling meter (more standby, less load): only their sum over a day is pinned, so
        // they are not checked one by one (on the real record standby lands on its bound).
        assert!(fit.train.step_rmse_kw < 0.5 * fit.train_before.step_rmse_kw);
        let after = fit.train.daily_kwh_error_pct_mean_abs.unwrap();
        assert!(after < 2.0, "{after}");
        assert!(
            fit.train_before.daily_kwh_error_pct_mean_abs.unwrap() > 10.0,
            "the nameplate plant is far from this meter"
        );
    }
}
