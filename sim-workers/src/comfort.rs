//! Thermal comfort: Fanger's PMV and PPD (ISO 7730:2005, §4.1 and §4.2).
//!
//! [`pmv_ppd`] is the general function of the six inputs. The clothing surface
//! temperature `t_cl` of ISO 7730 eq. (2) is solved by Newton's method on the heat-balance
//! residual to 1e-9 K (the standard's Annex D program uses a damped fixed-point iteration
//! to 1.5e-4 K: same root, tighter tolerance, three or four iterations instead of dozens).
//! [`ComfortModel`] fixes the paper's five other inputs (v, RH, clo, met, tr = ta) and
//! precomputes their constants, so the simulator's per-step call costs one `exp` for the
//! vapour pressure plus the Newton steps — still exact, not a lookup table.

use serde::Serialize;

/// The six PMV inputs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ComfortInputs {
    /// Air temperature, °C.
    pub ta_c: f64,
    /// Mean radiant temperature, °C.
    pub tr_c: f64,
    /// Relative air speed, m/s.
    pub vr_m_s: f64,
    /// Relative humidity, %.
    pub rh_pct: f64,
    /// Metabolic rate, met (1 met = 58.15 W/m²).
    pub met: f64,
    /// Clothing insulation, clo (1 clo = 0.155 m²K/W).
    pub clo: f64,
    /// External work, met (usually 0).
    pub wme: f64,
}

/// PMV and PPD.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Comfort {
    /// Predicted mean vote, -3..+3 scale.
    pub pmv: f64,
    /// Predicted percentage dissatisfied, %.
    pub ppd: f64,
}

/// Why a PMV could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ComfortError {
    /// An input is outside the physical domain of the model.
    #[error("comfort input {name} = {value} is out of range: expected {allowed}")]
    OutOfRange {
        name: &'static str,
        value: f64,
        allowed: &'static str,
    },
    /// The clothing-temperature iteration did not converge.
    #[error("PMV clothing surface temperature did not converge for {inputs:?}")]
    NotConverged { inputs: ComfortInputs },
}

/// PPD from PMV, ISO 7730 eq. (5).
#[inline]
pub fn ppd_from_pmv(pmv: f64) -> f64 {
    let p2 = pmv * pmv;
    100.0 - 95.0 * (-0.03353 * p2 * p2 - 0.2179 * p2).exp()
}

/// Water vapour partial pressure, Pa, at `ta_c` and `rh_pct` (ISO 7730 Annex D formula).
#[inline]
fn vapour_pressure_pa(ta_c: f64, rh_pct: f64) -> f64 {
    rh_pct * 10.0 * (16.6536 - 4030.183 / (ta_c + 235.0)).exp()
}

/// `x^0.25` for `x >= 0` as two square roots: within an ulp of `powf(0.25)` (a test) and a
/// fraction of its cost (libm's `pow` was a fifth of a simulator step, in the Newton solve
/// below).
#[inline]
fn fourth_root(x: f64) -> f64 {
    x.sqrt().sqrt()
}

/// Constants of the PMV equations that do not depend on the temperatures.
#[derive(Clone, Copy, Debug)]
struct Fixed {
    /// Metabolic rate, W/m².
    m: f64,
    /// M - W, W/m².
    mw: f64,
    /// Clothing insulation, m²K/W.
    icl: f64,
    /// Clothing area factor.
    fcl: f64,
    /// Forced-convection heat transfer coefficient, W/m²K.
    hc_forced: f64,
    /// Thermal sensation transfer coefficient.
    ts: f64,
    /// Heat loss terms that depend on M only.
    hl2: f64,
}

impl Fixed {
    fn new(vr: f64, met: f64, clo: f64, wme: f64) -> Fixed {
        let m = met * 58.15;
        let w = wme * 58.15;
        let mw = m - w;
        let icl = 0.155 * clo;
        let fcl = if icl <= 0.078 {
            1.0 + 1.29 * icl
        } else {
            1.05 + 0.645 * icl
        };
        Fixed {
            m,
            mw,
            icl,
            fcl,
            hc_forced: 12.1 * vr.sqrt(),
            ts: 0.303 * (-0.036 * m).exp() + 0.028,
            hl2: if mw > 58.15 { 0.42 * (mw - 58.15) } else { 0.0 },
        }
    }

    /// Solve ISO 7730 eq. (2) for t_cl and evaluate eq. (1).
    #[inline]
    fn evaluate(&self, ta: f64, tr: f64, pa: f64, guess_tcl: f64) -> Option<(f64, f64)> {
        const SIGMA_FCL: f64 = 3.96e-8;
        let tra4 = (tr + 273.0).powi(4);
        let icl = self.icl;
        let fcl = self.fcl;
        let target = 35.7 - 0.028 * self.mw;
        let mut tcl = guess_tcl;
        let mut converged = false;
        for _ in 0..50 {
            let d = tcl - ta;
            let ad = d.abs();
            let q = fourth_root(ad);
            let hn = 2.38 * q;
            let (hc, dhc) = if hn > self.hc_forced {
                // d(2.38 |d|^0.25)/dtcl = 0.595 |d|^-0.75 sign(d), |d|^-0.75 = |d|^0.25 / |d|
                (
                    hn,
                    if ad > 1e-12 {
                        0.595 * (q / ad) * d.signum()
                    } else {
                        0.0
                    },
                )
            } else {
                (self.hc_forced, 0.0)
            };
            let tcla = tcl + 273.0;
            let rad = SIGMA_FCL * fcl * (tcla.powi(4) - tra4);
            let conv = fcl * hc * d;
            let f = tcl - target + icl * (rad + conv);
            let df = 1.0 + icl * (4.0 * SIGMA_FCL * fcl * tcla.powi(3) + fcl * (hc + dhc * d));
            let step = f / df;
            tcl -= step;
            if step.abs() < 1e-9 {
                converged = true;
                break;
            }
        }
        if !converged || !tcl.is_finite() {
            return None;
        }
        let d = tcl - ta;
        let hc = (2.38 * fourth_root(d.abs())).max(self.hc_forced);
        let m = self.m;
        let mw = self.mw;
        let hl1 = 3.05e-3 * (5733.0 - 6.99 * mw - pa);
        let hl3 = 1.7e-5 * m * (5867.0 - pa);
        let hl4 = 0.0014 * m * (34.0 - ta);
        let hl5 = 3.96 * fcl * (((tcl + 273.0) / 100.0).powi(4) - ((tr + 273.0) / 100.0).powi(4));
        let hl6 = fcl * hc * d;
        let pmv = self.ts * (mw - hl1 - self.hl2 - hl3 - hl4 - hl5 - hl6);
        Some((pmv, tcl))
    }
}

fn check(
    name: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
    allowed: &'static str,
) -> Result<(), ComfortError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(ComfortError::OutOfRange {
            name,
            value,
            allowed,
        })
    }
}

/// PMV and PPD for any inputs (ISO 7730 §4). PMV outside -3..3 is returned as computed;
/// the standard recommends using it only within -2..2.
pub fn pmv_ppd(i: &ComfortInputs) -> Result<Comfort, ComfortError> {
    check(
        "ta",
        i.ta_c,
        -20.0,
        60.0,
        "an air temperature in [-20, 60] °C",
    )?;
    check(
        "tr",
        i.tr_c,
        -20.0,
        80.0,
        "a mean radiant temperature in [-20, 80] °C",
    )?;
    check("vr", i.vr_m_s, 0.0, 5.0, "an air speed in [0, 5] m/s")?;
    check(
        "rh",
        i.rh_pct,
        0.0,
        100.0,
        "a relative humidity in [0, 100] %",
    )?;
    check("met", i.met, 0.5, 6.0, "a metabolic rate in [0.5, 6] met")?;
    check(
        "clo",
        i.clo,
        0.0,
        3.0,
        "a clothing insulation in [0, 3] clo",
    )?;
    check("wme", i.wme, 0.0, i.met, "external work in [0, met]")?;
    let fixed = Fixed::new(i.vr_m_s, i.met, i.clo, i.wme);
    let pa = vapour_pressure_pa(i.ta_c, i.rh_pct);
    // ISO's own starting point for t_cl.
    let guess = i.ta_c + (35.5 - i.ta_c) / (3.5 * fixed.icl + 0.1);
    match fixed.evaluate(i.ta_c, i.tr_c, pa, guess) {
        Some((pmv, _)) => Ok(Comfort {
            pmv,
            ppd: ppd_from_pmv(pmv),
        }),
        None => Err(ComfortError::NotConverged { inputs: *i }),
    }
}

/// PMV/PPD with the five non-temperature inputs fixed and tr = ta (the paper's setting).
#[derive(Clone, Copy, Debug)]
pub struct ComfortModel {
    fixed: Fixed,
    rh_pct: f64,
}

impl ComfortModel {
    /// From the config's comfort section.
    pub fn new(cfg: &hvacrl_config::ComfortConfig) -> ComfortModel {
        ComfortModel {
            fixed: Fixed::new(
                cfg.air_speed_m_s,
                cfg.metabolic_met,
                cfg.clothing_clo,
                cfg.external_work_met,
            ),
            rh_pct: cfg.relative_humidity_pct,
        }
    }

    /// PMV and PPD at air temperature `ta_c` (tr = ta). Temperatures outside -20..60 °C
    /// are clamped to that range (the simulator never leaves it in practice).
    #[inline]
    pub fn at(&self, ta_c: f64) -> Comfort {
        let ta = if ta_c.is_finite() {
            ta_c.clamp(-20.0, 60.0)
        } else {
            25.0
        };
        let pa = vapour_pressure_pa(ta, self.rh_pct);
        let guess = ta + (35.5 - ta) / (3.5 * self.fixed.icl + 0.1);
        let pmv = match self.fixed.evaluate(ta, ta, pa, guess) {
            Some((pmv, _)) => pmv,
            // Newton on this smooth, monotone residual converges for every ta in range;
            // fall back to the worst vote rather than a NaN reaching the reward.
            None => 3.0_f64.copysign(ta - 25.0),
        };
        Comfort {
            pmv,
            ppd: ppd_from_pmv(pmv),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ISO 7730:2005 Annex D, Table D.1, as printed (data/iso7730_annex_d.csv).
    const ANNEX_D: &str = include_str!("../../data/iso7730_annex_d.csv");

    fn annex_d_rows() -> Vec<(ComfortInputs, f64, f64)> {
        ANNEX_D
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|line| {
                let v: Vec<f64> = line.split(',').map(|x| x.trim().parse().unwrap()).collect();
                let inputs = ComfortInputs {
                    ta_c: v[0],
                    tr_c: v[1],
                    vr_m_s: v[2],
                    rh_pct: v[3],
                    met: v[4],
                    clo: v[5],
                    wme: 0.0,
                };
                (inputs, v[6], v[7])
            })
            .collect()
    }

    /// Transcription of the computer program in ISO 7730:2005 Annex D (damped fixed-point
    /// iteration for t_cl, tolerance 0.00015 on t_cl/100), as an independent reference.
    fn iso_annex_d_program(i: &ComfortInputs) -> f64 {
        let (ta, tr, vel, rh, met, clo, wme) =
            (i.ta_c, i.tr_c, i.vr_m_s, i.rh_pct, i.met, i.clo, i.wme);
        let pa = rh * 10.0 * (16.6536 - 4030.183 / (ta + 235.0)).exp();
        let icl = 0.155 * clo;
        let m = met * 58.15;
        let mw = m - wme * 58.15;
        let fcl = if icl <= 0.078 {
            1.0 + 1.29 * icl
        } else {
            1.05 + 0.645 * icl
        };
        let hcf = 12.1 * vel.sqrt();
        let taa = ta + 273.0;
        let tra = tr + 273.0;
        let tcla = taa + (35.5 - ta) / (3.5 * icl + 0.1);
        let p1 = icl * fcl;
        let p2 = p1 * 3.96;
        let p3 = p1 * 100.0;
        let p4 = p1 * taa;
        let p5 = 308.7 - 0.028 * mw + p2 * (tra / 100.0).powi(4);
        let mut xn = tcla / 100.0;
        let mut xf = tcla / 50.0;
        let mut hc = hcf;
        while (xn - xf).abs() > 0.00015 {
            xf = (xf + xn) / 2.0;
            let hcn = 2.38 * (100.0 * xf - taa).abs().powf(0.25);
            hc = hcf.max(hcn);
            xn = (p5 + p4 * hc - p2 * xf.powi(4)) / (100.0 + p3 * hc);
        }
        let tcl = 100.0 * xn - 273.0;
        let hl1 = 3.05e-3 * (5733.0 - 6.99 * mw - pa);
        let hl2 = if mw > 58.15 { 0.42 * (mw - 58.15) } else { 0.0 };
        let hl3 = 1.7e-5 * m * (5867.0 - pa);
        let hl4 = 0.0014 * m * (34.0 - ta);
        let hl5 = 3.96 * fcl * (xn.powi(4) - (tra / 100.0).powi(4));
        let hl6 = fcl * hc * (tcl - ta);
        let ts = 0.303 * (-0.036 * m).exp() + 0.028;
        ts * (mw - hl1 - hl2 - hl3 - hl4 - hl5 - hl6)
    }

    #[test]
    fn fourth_root_is_powf_quarter_to_an_ulp() {
        let ulps = |a: f64, b: f64| (a.to_bits() as i64 - b.to_bits() as i64).abs();
        let mut x = 1e-12;
        let mut worst = 0;
        while x < 1e4 {
            worst = worst.max(ulps(fourth_root(x), x.powf(0.25)));
            x *= 1.0007;
        }
        assert!(worst <= 1, "{worst} ulps");
        assert_eq!(fourth_root(0.0), 0.0);
        assert_eq!(fourth_root(16.0), 2.0);
    }

    #[test]
    fn agrees_with_iso7730_annex_d_table() {
        let rows = annex_d_rows();
        assert_eq!(rows.len(), 12);
        for (inputs, pmv, ppd) in &rows {
            let c = pmv_ppd(inputs).unwrap();
            assert!(
                (c.ppd - ppd).abs() <= 0.15,
                "PPD {:.3} vs printed {ppd} for {inputs:?}",
                c.ppd
            );
            // Printed to 0.1: a correct value rounds to the printed one (|error| <= 0.05).
            // Two rows are printed off their own PPD column and off the standard's own
            // Annex D program: (22 °C, 1.6 met, v 0.1) printed 0.1 where the program gives
            // 0.048 (printed PPD 5.0 fits 0.048), and (27 °C, 1.6 met, v 0.3) printed 0.9
            // where it gives 0.951 (printed PPD 24.1 fits 0.951). Those two are held to
            // 0.06, and every row to the program itself in the next test.
            let misprinted = inputs.met == 1.6 && (inputs.ta_c == 22.0 || inputs.vr_m_s == 0.3);
            let tol = if misprinted { 0.06 } else { 0.05 };
            assert!(
                (c.pmv - pmv).abs() <= tol,
                "PMV {:.3} vs printed {pmv} for {inputs:?}",
                c.pmv
            );
        }
    }

    #[test]
    fn agrees_with_the_iso7730_annex_d_program() {
        let mut cases: Vec<ComfortInputs> = annex_d_rows().into_iter().map(|r| r.0).collect();
        for ta in [16.0, 20.0, 24.0, 28.0, 32.0] {
            for (vr, rh, met, clo) in [
                (0.05, 30.0, 1.0, 0.4),
                (0.15, 40.0, 1.1, 0.63),
                (0.5, 70.0, 2.0, 1.2),
            ] {
                cases.push(ComfortInputs {
                    ta_c: ta,
                    tr_c: ta + 1.0,
                    vr_m_s: vr,
                    rh_pct: rh,
                    met,
                    clo,
                    wme: 0.0,
                });
            }
        }
        for i in &cases {
            let ours = pmv_ppd(i).unwrap().pmv;
            let iso = iso_annex_d_program(i);
            // The program stops when t_cl/100 moves < 0.00015, i.e. up to ~0.015 K off the
            // root, worth up to ~0.005 PMV; our Newton solve converges to 1e-9 K.
            assert!(
                (ours - iso).abs() < 5e-3,
                "{ours} vs ISO program {iso} for {i:?}"
            );
        }
    }

    #[test]
    fn fixed_model_equals_general_function() {
        let cfg = hvacrl_config::Config::defaults().comfort;
        let model = ComfortModel::new(&cfg);
        let mut ta = 15.0;
        while ta <= 35.0 {
            let general = pmv_ppd(&ComfortInputs {
                ta_c: ta,
                tr_c: ta,
                vr_m_s: cfg.air_speed_m_s,
                rh_pct: cfg.relative_humidity_pct,
                met: cfg.metabolic_met,
                clo: cfg.clothing_clo,
                wme: 0.0,
            })
            .unwrap();
            let fast = model.at(ta);
            assert_eq!(general, fast, "at {ta} °C");
            ta += 0.37;
        }
    }

    #[test]
    fn ppd_is_five_percent_at_neutral_and_symmetric() {
        assert!((ppd_from_pmv(0.0) - 5.0).abs() < 1e-12);
        assert!((ppd_from_pmv(1.0) - ppd_from_pmv(-1.0)).abs() < 1e-12);
        assert!((ppd_from_pmv(0.5) - 10.2).abs() < 0.1);
    }

    #[test]
    fn warmer_is_warmer() {
        let model = ComfortModel::new(&hvacrl_config::Config::defaults().comfort);
        let mut last = f64::NEG_INFINITY;
        for t in 18..34 {
            let c = model.at(t as f64);
            assert!(c.pmv > last);
            last = c.pmv;
        }
        // The paper's summer setting is neutral around 25-26 °C.
        let neutral = model.at(25.5).pmv;
        assert!(neutral.abs() < 0.5, "PMV at 25.5 °C = {neutral}");
    }

    #[test]
    fn bad_inputs_are_named() {
        let mut i = ComfortInputs {
            ta_c: 25.0,
            tr_c: 25.0,
            vr_m_s: 0.1,
            rh_pct: 140.0,
            met: 1.2,
            clo: 0.5,
            wme: 0.0,
        };
        let err = pmv_ppd(&i).unwrap_err();
        assert!(err.to_string().contains("rh = 140"), "{err}");
        i.rh_pct = 50.0;
        i.ta_c = f64::NAN;
        assert!(pmv_ppd(&i).is_err());
    }
}
