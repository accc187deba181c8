//! Calibration: fit the zone parameters to the record by least squares.
//!
//! The simulator replays each training day with the logged fan levels (minute by minute)
//! and the recorded supply-water temperature, starting from the recorded 09:00 zone
//! temperatures; the fitted parameters minimise the squared error between simulated and
//! recorded zone air temperatures over 09:00–19:00 (output error, not one-step error: it
//! is the free-running accuracy that RL training relies on).
//!
//! Parameters (per zone: air-node factor, mass capacitance, air–mass coupling, gain
//! factor β, coil factor, envelope factor, exchange with the surroundings; shared: surroundings temperature and the three inter-zone
//! couplings of zones 5–7) are fitted jointly by projected Levenberg–Marquardt: each step
//! solves the damped Gauss–Newton system as a least-squares problem with faer's QR, on a
//! forward-difference Jacobian; bounds come from `[calibration]`.
//!
//! The air side does not depend on the fitted parameters' hydraulics: the coils' heat
//! laws under the logged levels are traced once per day through the full building model
//! (pipe network, coil ε-NTU), then only the zone equations are re-run per evaluation,
//! so a Jacobian costs one fast zone-only replay per free parameter (46 with six fitted zones).
//!
//! Zones whose fan levels the record lacks (room 3 has no fan feedback at all) cannot be
//! identified: they are left out of the fit and of the headline mean, take the fitted
//! per-zone parameters of the nearest fitted zone with the same wall orientation (room 3:
//! room 2, its south-facing neighbour) so that the control environment has plausible
//! physics there, and are reported separately. Their replay error stays large because
//! their fans are replayed as off.

/// The fitted parameters of one config section: a struct of the named fields of
/// `Config::$section` (of type `$Section`), with `from_config` to read them and `apply` to
/// write them back.
macro_rules! fitted_section {
    (
        $(#[$meta:meta])*
        pub struct $name:ident from $section:ident: $Section:ty {
            $($field:ident: $ty:ty),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Clone, Debug, Serialize, PartialEq)]
        pub struct $name {
            $(pub $field: $ty,)+
        }

        impl $name {
            fn from_config(cfg: &Config) -> $name {
                let s = &cfg.$section;
                $name {
                    $($field: s.$field,)+
                }
            }

            /// Write into a config.
            pub fn apply(&self, cfg: &mut Config) {
                self.apply_to(&mut cfg.$section);
            }

            fn apply_to(&self, s: &mut $Section) {
                $(s.$field = self.$field;)+
            }
        }
    };
}

mod energy;

pub use energy::{
    calibrate_energy, energy_report, fit_compressor, meter_evidence, CompressorFit, DayEnergy,
    EnergyCalibration, EnergyReport, EnergyTrace, FittedPlant, MeterEvidence, COMPRESSOR_ON_KW,
    METER_COVERS,
};

use faer::linalg::solvers::SolveLstsq;
use faer::Mat;
use hvacrl_config::{Config, ZonesConfig};
use serde::Serialize;

use crate::building::Building;
use crate::episode::{DayDrivers, DayLibrary};
use crate::fcu::CoilInputs;
use crate::thermal::{ZoneInputs, ZoneParams};
use crate::{SimError, N_ZONES};

/// A day's replay trace: drivers and coil-law ingredients per physics step under the
/// logged levels, and the recorded temperatures at the end of each step.
#[derive(Clone, Debug)]
pub struct ReplayTrace {
    pub date: String,
    inputs: Vec<ZoneInputs>,
    coils: Vec<[CoilInputs; N_ZONES]>,
    water_in_c: Vec<f64>,
    /// Recorded temperatures at the end of each step.
    record_temps: Vec<[Option<f64>; N_ZONES]>,
    initial: [f64; N_ZONES],
    dt_s: f64,
    /// Share of the day's minutes with a logged fan level, per zone.
    pub level_coverage: [f64; N_ZONES],
    /// Whether any logged FCU runs during each step.
    any_fan: Vec<bool>,
    /// The recorded heat-pump schedule at each step (None where missing).
    plant_on: Vec<Option<bool>>,
    /// The heat pump's meter at each step, kW (None where missing).
    meter_kw: Vec<Option<f64>>,
}

/// The logged fan levels of a day, minute by minute: a missing minute holds the last known
/// level of that zone (0 before the first one).
pub fn logged_levels(day: &DayDrivers) -> Vec<[u8; N_ZONES]> {
    let mut last = [0u8; N_ZONES];
    day.record_levels
        .iter()
        .map(|row| {
            for z in 0..N_ZONES {
                if let Some(l) = row[z] {
                    last[z] = l;
                }
            }
            last
        })
        .collect()
}

impl ReplayTrace {
    /// Trace `day` through the full building model with its logged levels, one entry per
    /// physics step (`episodes.physics_step_min`) from the episode start to its end.
    pub fn build(cfg: &Config, day: &DayDrivers) -> Result<ReplayTrace, SimError> {
        let mut b = Building::new(cfg)?;
        let levels = logged_levels(day);
        let step = cfg.episodes.physics_step_min.max(1) as usize;
        // The drivers cover start..=end; steps start at start, start + step, … < end.
        let starts: Vec<usize> = (0..day.minutes().saturating_sub(1)).step_by(step).collect();
        let mut coils = Vec::with_capacity(starts.len());
        for &m in &starts {
            b.set_levels(levels[m])?;
            coils.push(b.coil_inputs());
        }
        let mut coverage = [0.0; N_ZONES];
        for row in &day.record_levels {
            for z in 0..N_ZONES {
                if row[z].is_some() {
                    coverage[z] += 1.0;
                }
            }
        }
        for c in &mut coverage {
            *c /= day.minutes().max(1) as f64;
        }
        let last = day.minutes().saturating_sub(1);
        Ok(ReplayTrace {
            date: day.date.to_string(),
            inputs: starts
                .iter()
                .map(|&m| ZoneInputs {
                    outdoor_c: day.outdoor_c[m],
                    wall_irradiance_w_m2: day.wall_irradiance_w_m2[m],
                    occupancy: day.occupancy[m],
                })
                .collect(),
            coils,
            // The supply side of this network carries no heat source, so every coil sees
            // the plant's supply water.
            water_in_c: starts
                .iter()
                .map(|&m| day.record_supply_water_c[m])
                .collect(),
            record_temps: starts
                .iter()
                .map(|&m| day.record_temps_c[(m + step).min(last)])
                .collect(),
            initial: day.initial_temps_c,
            dt_s: step as f64 * 60.0,
            level_coverage: coverage,
            any_fan: starts
                .iter()
                .map(|&m| levels[m].iter().any(|&l| l > 0))
                .collect(),
            plant_on: starts.iter().map(|&m| day.record_heat_pump_on[m]).collect(),
            meter_kw: starts.iter().map(|&m| day.record_meter_kw[m]).collect(),
        })
    }

    /// Replay the day under `zones`, calling `each(temps, coil_k, water_in)` after every
    /// physics step: the one loop behind [`ReplayTrace::simulate`] and
    /// [`ReplayTrace::coil_loads_w`].
    fn replay(
        &self,
        zones: &ZoneParams,
        mut each: impl FnMut(&[f64; N_ZONES], &[f64; N_ZONES], &[f64; N_ZONES]),
    ) {
        let mut t = self.initial;
        // The mass starts at the air temperature, as in `Building::set_temps`.
        let mut mass = self.initial;
        for m in 0..self.inputs.len() {
            let w = [self.water_in_c[m]; N_ZONES];
            let k: [f64; N_ZONES] =
                std::array::from_fn(|z| self.coils[m][z].law(zones.coil_factor[z]).k_w_per_k);
            zones.step(&mut t, &mut mass, &self.inputs[m], &k, &w, self.dt_s);
            each(&t, &k, &w);
        }
    }

    /// Sensible heat the seven coils take from the zones in each physics step, W, under
    /// `zones` (the heat-pump model's coil load, as `Building::step` computes it).
    pub fn coil_loads_w(&self, zones: &ZoneParams) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.inputs.len());
        self.replay(zones, |t, k, w| {
            out.push((0..N_ZONES).map(|z| k[z] * (t[z] - w[z])).sum::<f64>())
        });
        out
    }

    /// Simulated zone temperatures at the end of each physics step.
    pub fn simulate(&self, zones: &ZoneParams) -> Vec<[f64; N_ZONES]> {
        let mut out = Vec::with_capacity(self.inputs.len());
        self.replay(zones, |t, _, _| out.push(*t));
        out
    }

    /// Recorded zone temperatures at the end of each physics step.
    pub fn recorded(&self) -> &[[Option<f64>; N_ZONES]] {
        &self.record_temps
    }
}

/// Zone temperature error of one set of days.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct RmseReport {
    /// Days evaluated.
    pub days: Vec<String>,
    /// RMSE per zone, °C (None where the zone has no recorded temperature).
    pub zone_rmse_c: [Option<f64>; N_ZONES],
    /// Mean of the per-zone RMSE over the identifiable zones, °C.
    pub mean_rmse_c: f64,
    /// Mean over every zone with data, identifiable or not, °C.
    pub mean_rmse_all_zones_c: f64,
}

fitted_section! {
    /// The fitted parameters, as they go into `[zones]`.
    pub struct FittedZones from zones: ZonesConfig {
        thermal_mass_factor: [f64; N_ZONES],
        mass_factor: [f64; N_ZONES],
        mass_coupling_w_per_k: [f64; N_ZONES],
        beta: [f64; N_ZONES],
        coil_factor: [f64; N_ZONES],
        envelope_factor: [f64; N_ZONES],
        surroundings_ua_w_per_k: [f64; N_ZONES],
        surroundings_temp_c: f64,
        eta_56_w_per_k: f64,
        eta_67_w_per_k: f64,
        eta_57_w_per_k: f64,
    }
}

impl FittedZones {
    /// As a `[zones]` TOML overlay for `hvacrl.toml`.
    pub fn to_toml(&self) -> String {
        #[derive(Serialize)]
        struct Overlay<'a> {
            zones: &'a FittedZones,
        }
        render_overlay(
            "Zone parameters fitted by `hvacrl calibrate` (least squares on the record).",
            &Overlay { zones: self },
        )
    }
}

/// The outcome of [`calibrate`].
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationReport {
    /// Zones fitted (1-based), i.e. with logged fan levels.
    pub identifiable_zones: Vec<usize>,
    /// Zones not fitted (they borrow a fitted zone's parameters), with the reason.
    pub unidentifiable_zones: Vec<(usize, String)>,
    pub train_before: RmseReport,
    pub train: RmseReport,
    pub heldout_before: RmseReport,
    pub heldout: RmseReport,
    pub iterations: u32,
    pub initial_cost: f64,
    pub final_cost: f64,
    pub fitted: FittedZones,
    /// The plant's energy fit against the meter (None with `calibration.fit_energy = false`).
    pub energy: Option<EnergyCalibration>,
    /// What the record says its meter covers (filled by callers that have the record,
    /// see [`meter_evidence`]).
    pub meter_evidence: Option<MeterEvidence>,
}

impl CalibrationReport {
    /// The fit as a config overlay: `[zones]`, and `[plant]` when the energy was fitted.
    pub fn overlay_toml(&self) -> String {
        #[derive(Serialize)]
        struct Overlay<'a> {
            zones: &'a FittedZones,
            #[serde(skip_serializing_if = "Option::is_none")]
            plant: Option<&'a FittedPlant>,
        }
        let overlay = Overlay {
            zones: &self.fitted,
            plant: self.energy.as_ref().map(|e| &e.fitted),
        };
        render_overlay(
            "Zone and plant parameters fitted by `hvacrl calibrate` (least squares on the \
             record: zone temperatures, then the heat pump's meter).",
            &overlay,
        )
    }
}

/// A fit as a config overlay: `# header` and the TOML of `overlay`.
fn render_overlay(header: &str, overlay: &impl Serialize) -> String {
    // toml writes floats in their shortest round-trip form: the fit reloads bit for bit.
    let body =
        toml::to_string(overlay).unwrap_or_else(|e| format!("# cannot render the fit: {e}\n"));
    format!("# {header}\n{body}")
}

/// A zone needs logged fan levels on at least this share of minutes to be fitted.
const MIN_LEVEL_COVERAGE: f64 = 0.5;

/// Parameter vector layout.
const PER_ZONE: usize = 7;
const N_PARAMS: usize = PER_ZONE * N_ZONES + 4;

fn to_vec(f: &FittedZones) -> Vec<f64> {
    let mut v = Vec::with_capacity(N_PARAMS);
    v.extend_from_slice(&f.thermal_mass_factor);
    v.extend_from_slice(&f.mass_factor);
    v.extend_from_slice(&f.mass_coupling_w_per_k);
    v.extend_from_slice(&f.beta);
    v.extend_from_slice(&f.coil_factor);
    v.extend_from_slice(&f.envelope_factor);
    v.extend_from_slice(&f.surroundings_ua_w_per_k);
    v.extend_from_slice(&[
        f.surroundings_temp_c,
        f.eta_56_w_per_k,
        f.eta_67_w_per_k,
        f.eta_57_w_per_k,
    ]);
    v
}

fn from_vec(v: &[f64]) -> FittedZones {
    let arr = |k: usize| -> [f64; N_ZONES] { std::array::from_fn(|z| v[k * N_ZONES + z]) };
    let g = PER_ZONE * N_ZONES;
    FittedZones {
        thermal_mass_factor: arr(0),
        mass_factor: arr(1),
        mass_coupling_w_per_k: arr(2),
        beta: arr(3),
        coil_factor: arr(4),
        envelope_factor: arr(5),
        surroundings_ua_w_per_k: arr(6),
        surroundings_temp_c: v[g],
        eta_56_w_per_k: v[g + 1],
        eta_67_w_per_k: v[g + 2],
        eta_57_w_per_k: v[g + 3],
    }
}

/// Box bounds per parameter.
fn bounds(cfg: &Config) -> Vec<(f64, f64)> {
    let c = &cfg.calibration;
    // The per-zone parameters, in `to_vec`'s order.
    let per_zone = [
        (c.thermal_mass_factor_min, c.thermal_mass_factor_max),
        (c.mass_factor_min, c.mass_factor_max),
        (c.mass_coupling_min_w_per_k, c.mass_coupling_max_w_per_k),
        (c.beta_min, c.beta_max),
        (c.coil_factor_min, c.coil_factor_max),
        (c.envelope_factor_min, c.envelope_factor_max),
        (0.0, c.surroundings_ua_max_w_per_k),
    ];
    let mut b = Vec::with_capacity(N_PARAMS);
    for bound in per_zone {
        b.extend(std::iter::repeat_n(bound, N_ZONES));
    }
    b.push((15.0, 40.0));
    b.extend(std::iter::repeat_n((0.0, c.eta_max_w_per_k), 3));
    b
}

struct Problem<'a> {
    cfg: &'a Config,
    traces: &'a [ReplayTrace],
    /// Zones whose residuals count.
    fit_zone: [bool; N_ZONES],
}

impl Problem<'_> {
    fn zone_params(&self, theta: &[f64]) -> ZoneParams {
        let mut cfg = self.cfg.clone();
        from_vec(theta).apply(&mut cfg);
        ZoneParams::new(&cfg)
    }

    fn residuals(&self, theta: &[f64], out: &mut Vec<f64>) {
        out.clear();
        let zones = self.zone_params(theta);
        for tr in self.traces {
            let sim = tr.simulate(&zones);
            for (s, r) in sim.iter().zip(tr.recorded()) {
                for z in 0..N_ZONES {
                    if self.fit_zone[z] {
                        // Missing records contribute a zero residual, keeping the layout fixed.
                        out.push(r[z].map_or(0.0, |rec| s[z] - rec));
                    }
                }
            }
        }
    }
}

fn cost(r: &[f64]) -> f64 {
    r.iter().map(|x| x * x).sum()
}

/// The outcome of [`levenberg_marquardt`].
struct LmOutcome {
    theta: Vec<f64>,
    iterations: u32,
    initial_cost: f64,
    final_cost: f64,
}

/// Box-bounded (projected) Levenberg–Marquardt on `residuals(theta, out)`, over the
/// parameters `free`: each step solves the damped Gauss–Newton system as a least-squares
/// problem with faer's QR, on a forward-difference Jacobian, with Marquardt's column
/// scaling; a step is taken only when it lowers the cost. The one fitting machinery of
/// the zone and the energy calibration.
fn levenberg_marquardt(
    residuals: impl Fn(&[f64], &mut Vec<f64>),
    mut theta: Vec<f64>,
    bounds: &[(f64, f64)],
    free: &[usize],
    max_iterations: u32,
    progress: &mut impl FnMut(u32, f64),
) -> LmOutcome {
    let mut r = Vec::new();
    residuals(&theta, &mut r);
    let initial_cost = cost(&r);
    let mut current = initial_cost;
    let mut lambda: f64 = 1e-2;
    let mut iterations = 0;
    let mut r_try = Vec::new();
    for it in 0..max_iterations {
        iterations = it + 1;
        let m = r.len();
        let nf = free.len();
        let mut jac = Mat::<f64>::zeros(m, nf);
        for (c, &p) in free.iter().enumerate() {
            let (_, hi) = bounds[p];
            let mut h = 1e-4 * theta[p].abs().max(1.0);
            if theta[p] + h > hi {
                h = -h;
            }
            let mut t2 = theta.clone();
            t2[p] += h;
            residuals(&t2, &mut r_try);
            for i in 0..m {
                jac[(i, c)] = (r_try[i] - r[i]) / h;
            }
        }
        // Column scaling (Marquardt): damping proportional to diag(J^T J).
        let col_norm: Vec<f64> = (0..nf)
            .map(|c| {
                (0..m)
                    .map(|i| jac[(i, c)].powi(2))
                    .sum::<f64>()
                    .sqrt()
                    .max(1e-12)
            })
            .collect();
        let mut improved = false;
        for _ in 0..12 {
            // Solve min || [J; sqrt(lambda) D] delta + [r; 0] ||.
            let mut a = Mat::<f64>::zeros(m + nf, nf);
            let mut rhs = Mat::<f64>::zeros(m + nf, 1);
            for i in 0..m {
                for c in 0..nf {
                    a[(i, c)] = jac[(i, c)];
                }
                rhs[(i, 0)] = -r[i];
            }
            for c in 0..nf {
                a[(m + c, c)] = lambda.sqrt() * col_norm[c];
            }
            a.qr().solve_lstsq_in_place(rhs.as_mut());
            let mut t_new = theta.clone();
            for (c, &p) in free.iter().enumerate() {
                let (lo, hi) = bounds[p];
                t_new[p] = (theta[p] + rhs[(c, 0)]).clamp(lo, hi);
            }
            residuals(&t_new, &mut r_try);
            let c_new = cost(&r_try);
            if c_new.is_finite() && c_new < current {
                let rel = (current - c_new) / current.max(1e-300);
                theta = t_new;
                std::mem::swap(&mut r, &mut r_try);
                current = c_new;
                lambda = (lambda / 3.0).max(1e-9);
                improved = rel > 1e-7;
                break;
            }
            lambda *= 4.0;
        }
        progress(iterations, current);
        if !improved {
            break;
        }
    }
    LmOutcome {
        theta,
        iterations,
        initial_cost,
        final_cost: current,
    }
}

/// Per-zone RMSE of `zones` over `traces`.
pub fn rmse(
    traces: &[ReplayTrace],
    zones: &ZoneParams,
    identifiable: &[bool; N_ZONES],
) -> RmseReport {
    let mut sq = [0.0; N_ZONES];
    let mut n = [0usize; N_ZONES];
    for tr in traces {
        let sim = tr.simulate(zones);
        for (s, r) in sim.iter().zip(tr.recorded()) {
            for z in 0..N_ZONES {
                if let Some(rec) = r[z] {
                    sq[z] += (s[z] - rec).powi(2);
                    n[z] += 1;
                }
            }
        }
    }
    let zone_rmse_c: [Option<f64>; N_ZONES] =
        std::array::from_fn(|z| (n[z] > 0).then(|| (sq[z] / n[z] as f64).sqrt()));
    let mean = |pred: &dyn Fn(usize) -> bool| {
        let v: Vec<f64> = (0..N_ZONES)
            .filter(|&z| pred(z))
            .filter_map(|z| zone_rmse_c[z])
            .collect();
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    RmseReport {
        days: traces.iter().map(|t| t.date.clone()).collect(),
        zone_rmse_c,
        mean_rmse_c: mean(&|z| identifiable[z]),
        mean_rmse_all_zones_c: mean(&|_| true),
    }
}

/// What a calibration is fitting (for progress displays).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// The zone parameters, on the zone temperatures.
    Zones,
    /// The plant's energy parameters, on the heat pump's meter.
    Energy,
}

/// Fit the zone parameters of `cfg` on the library's training days, then (with
/// `calibration.fit_energy`) the plant's energy parameters on the meter; report the errors
/// before and after on training and held-out days. `progress(phase, iteration, cost)` is
/// called after each LM iteration.
pub fn calibrate(
    cfg: &Config,
    library: &DayLibrary,
    mut progress: impl FnMut(Phase, u32, f64),
) -> Result<CalibrationReport, SimError> {
    let trace = |idx: &[usize]| -> Result<Vec<ReplayTrace>, SimError> {
        idx.iter()
            .map(|&i| ReplayTrace::build(cfg, library.day(i)))
            .collect()
    };
    let train = trace(library.train())?;
    let heldout = trace(library.heldout())?;

    // Identifiable zones: logged levels on most minutes of the training days.
    let mut identifiable = [false; N_ZONES];
    let mut unidentifiable = Vec::new();
    for z in 0..N_ZONES {
        let cov =
            train.iter().map(|t| t.level_coverage[z]).sum::<f64>() / train.len().max(1) as f64;
        identifiable[z] = cov >= MIN_LEVEL_COVERAGE;
        if !identifiable[z] {
            unidentifiable.push((
                z + 1,
                format!(
                    "fan levels logged on {:.0} % of training minutes (< {:.0} %): not fitted",
                    cov * 100.0,
                    MIN_LEVEL_COVERAGE * 100.0
                ),
            ));
        }
    }
    let problem = Problem {
        cfg,
        traces: &train,
        fit_zone: identifiable,
    };
    let bounds = bounds(cfg);
    let theta: Vec<f64> = to_vec(&FittedZones::from_config(cfg))
        .iter()
        .zip(&bounds)
        .map(|(&x, &(lo, hi))| x.clamp(lo, hi))
        .collect();
    // Parameters that no fitted residual depends on stay fixed.
    let free: Vec<usize> = (0..N_PARAMS)
        .filter(|&p| {
            if p < PER_ZONE * N_ZONES {
                identifiable[p % N_ZONES]
            } else {
                match p - PER_ZONE * N_ZONES {
                    0 => true,
                    1 => identifiable[4] || identifiable[5],
                    2 => identifiable[5] || identifiable[6],
                    _ => identifiable[4] || identifiable[6],
                }
            }
        })
        .collect();

    let before = problem.zone_params(&theta);
    let train_before = rmse(&train, &before, &identifiable);
    let heldout_before = rmse(&heldout, &before, &identifiable);

    let lm = levenberg_marquardt(
        |t, out| problem.residuals(t, out),
        theta,
        &bounds,
        &free,
        cfg.calibration.max_iterations,
        &mut |it, c| progress(Phase::Zones, it, c),
    );
    let mut theta = lm.theta;
    let (iterations, initial_cost, current) = (lm.iterations, lm.initial_cost, lm.final_cost);

    // Unidentifiable zones borrow the per-zone parameters of a fitted proxy.
    let mut proxies = Vec::new();
    for z in (0..N_ZONES).filter(|&z| !identifiable[z]) {
        let orientation = cfg.zones.wall_orientation[z];
        let proxy = (0..N_ZONES)
            .filter(|&o| identifiable[o] && cfg.zones.wall_orientation[o] == orientation)
            .min_by_key(|&o| o.abs_diff(z));
        if let Some(o) = proxy {
            for k in 0..PER_ZONE {
                theta[k * N_ZONES + z] = theta[k * N_ZONES + o];
            }
            proxies.push((z + 1, o + 1));
        }
    }
    for (z, why) in &mut unidentifiable {
        if let Some((_, o)) = proxies.iter().find(|(p, _)| p == z) {
            why.push_str(&format!(
                "; takes zone {o}'s fitted parameters (same orientation)"
            ));
        }
    }
    let fitted = from_vec(&theta);
    let after = problem.zone_params(&theta);
    let energy = if cfg.calibration.fit_energy {
        let start = cfg.episodes.start_minute;
        let etrace = |traces: &[ReplayTrace]| -> Vec<EnergyTrace> {
            traces
                .iter()
                .map(|t| EnergyTrace::build(cfg, t, &after, start))
                .collect()
        };
        Some(calibrate_energy(
            cfg,
            &etrace(&train),
            &etrace(&heldout),
            |it, c| progress(Phase::Energy, it, c),
        )?)
    } else {
        None
    };
    Ok(CalibrationReport {
        identifiable_zones: (0..N_ZONES)
            .filter(|&z| identifiable[z])
            .map(|z| z + 1)
            .collect(),
        unidentifiable_zones: unidentifiable,
        train: rmse(&train, &after, &identifiable),
        heldout: rmse(&heldout, &after, &identifiable),
        train_before,
        heldout_before,
        iterations,
        initial_cost,
        final_cost: current,
        fitted,
        energy,
        meter_evidence: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`DayLibrary::embedded`] with `excluded` days (`YYYY-MM-DD`) left out of `cfg`'s
    /// episodes.
    pub(super) fn library_without(cfg: &mut Config, excluded: &[&str]) -> DayLibrary {
        cfg.episodes.excluded_days = excluded.iter().map(|s| s.to_string()).collect();
        DayLibrary::embedded(cfg)
    }

    #[test]
    fn a_few_iterations_lower_the_training_error() {
        let mut cfg = Config::nameplate();
        cfg.calibration.max_iterations = 3;
        // Three training days keep the test quick.
        let lib = library_without(
            &mut cfg,
            &[
                "2021-08-07",
                "2021-08-09",
                "2021-08-10",
                "2021-08-11",
                "2021-08-13",
                "2021-08-14",
                "2021-08-15",
                "2021-08-16",
                "2021-08-22",
            ],
        );
        assert_eq!(lib.train().len(), 3);
        let mut costs = Vec::new();
        let r = calibrate(&cfg, &lib, |phase, _, c| {
            if phase == Phase::Zones {
                costs.push(c)
            }
        })
        .unwrap();
        assert!(r.final_cost < r.initial_cost);
        assert!(
            costs.windows(2).all(|w| w[1] <= w[0]),
            "LM never accepts a worse step"
        );
        assert!(r.train.mean_rmse_c < r.train_before.mean_rmse_c);
        assert!(
            !r.identifiable_zones.contains(&3),
            "room 3 has no fan record"
        );
        // Fitted values respect the bounds.
        let c = &cfg.calibration;
        assert!(r
            .fitted
            .beta
            .iter()
            .all(|b| (c.beta_min..=c.beta_max).contains(b)));
        // The energy was fitted after the zones, within its bounds.
        let e = r.energy.as_ref().expect("fit_energy is on by default");
        assert!(e.final_cost < e.initial_cost);
        assert!(e.train.step_rmse_kw < e.train_before.step_rmse_kw);
        assert!((0.0..=cfg.calibration.base_load_max_kw).contains(&e.fitted.base_load_kw));
        // Both overlays are valid config layers; the full one carries the plant.
        let full = Config::from_toml_str(&r.overlay_toml()).unwrap();
        assert_eq!(full.plant.base_load_kw, e.fitted.base_load_kw);
        assert_eq!(full.plant.latent_load_factor, e.fitted.latent_load_factor);
        assert_eq!(full.zones.beta, r.fitted.beta);
        let layered = Config::from_toml_str(&r.fitted.to_toml()).unwrap();
        assert_eq!(layered.zones.beta, r.fitted.beta);
        assert_eq!(
            layered.zones.thermal_mass_factor,
            r.fitted.thermal_mass_factor
        );
    }

    #[test]
    fn the_shipped_plant_follows_the_meter_far_better_than_the_nameplate() {
        // Re-measure the shipped energy fit (docs/SIMULATOR.md "Energy"); a regression guard, not the
        // issue's target (which the held-out 2021-08-20 misses, see the README).
        let cfg = Config::defaults();
        let lib = DayLibrary::embedded(&cfg);
        let zones = ZoneParams::new(&cfg);
        let traces = |idx: &[usize]| -> Vec<EnergyTrace> {
            idx.iter()
                .map(|&i| {
                    let rt = ReplayTrace::build(&cfg, lib.day(i)).unwrap();
                    EnergyTrace::build(&cfg, &rt, &zones, cfg.episodes.start_minute)
                })
                .collect()
        };
        let (train, heldout) = (traces(lib.train()), traces(lib.heldout()));
        let shipped = crate::plant::Plant::new(&cfg.plant);
        let nameplate = crate::plant::Plant::new(&Config::nameplate().plant);
        let (t, t0) = (
            energy_report(&train, &shipped),
            energy_report(&train, &nameplate),
        );
        let h = energy_report(&heldout, &shipped);
        let mean = |r: &EnergyReport| r.daily_kwh_error_pct_mean_abs.unwrap();
        assert!(mean(&t) < mean(&t0) / 3.0, "{} vs {}", mean(&t), mean(&t0));
        assert!(h.total_kwh_error_pct.unwrap().abs() < 15.0, "{h:?}");
        assert!(h.hourly_rmse_kw < 2.0, "{h:?}");
    }

    #[test]
    fn shipped_calibration_meets_the_heldout_target() {
        // The default config carries the shipped fit; re-measure its held-out error.
        let cfg = Config::defaults();
        let lib = DayLibrary::embedded(&cfg);
        let traces: Vec<_> = lib
            .heldout()
            .iter()
            .map(|&i| ReplayTrace::build(&cfg, lib.day(i)).unwrap())
            .collect();
        let mut ident = [true; N_ZONES];
        ident[2] = false;
        let r = rmse(&traces, &ZoneParams::new(&cfg), &ident);
        assert!(
            r.mean_rmse_c <= 1.0,
            "held-out mean RMSE {:.3} °C",
            r.mean_rmse_c
        );
    }
}
