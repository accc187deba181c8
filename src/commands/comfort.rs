//! `hvacrl comfort`: PMV and PPD by ISO 7730.

use anyhow::Result;
use clap::Args;
use hvacrl_sim::comfort::{pmv_ppd, ComfortInputs};

use crate::context::Context;

#[derive(Args, Debug)]
pub struct ComfortArgs {
    /// Air temperature, °C.
    #[arg(long)]
    ta: f64,
    /// Mean radiant temperature, °C (default: = ta, the paper's assumption).
    #[arg(long)]
    tr: Option<f64>,
    /// Relative air speed, m/s (default: config, paper 0.15).
    #[arg(long)]
    vr: Option<f64>,
    /// Relative humidity, % (default: config, paper 40).
    #[arg(long)]
    rh: Option<f64>,
    /// Metabolic rate, met (default: config, paper 1.1).
    #[arg(long)]
    met: Option<f64>,
    /// Clothing, clo (default: config, paper 0.63).
    #[arg(long)]
    clo: Option<f64>,
    /// Print JSON: {"pmv": …, "ppd": …}.
    #[arg(long)]
    json: bool,
}

pub fn run(ctx: &Context, a: ComfortArgs) -> Result<()> {
    let c = ctx.config()?.comfort;
    let inputs = ComfortInputs {
        ta_c: a.ta,
        tr_c: a.tr.unwrap_or(a.ta),
        vr_m_s: a.vr.unwrap_or(c.air_speed_m_s),
        rh_pct: a.rh.unwrap_or(c.relative_humidity_pct),
        met: a.met.unwrap_or(c.metabolic_met),
        clo: a.clo.unwrap_or(c.clothing_clo),
        wme: c.external_work_met,
    };
    let out = pmv_ppd(&inputs)?;
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!(
            "ta {:.2} °C, tr {:.2} °C, vr {:.2} m/s, RH {:.0} %, {:.2} met, {:.2} clo\nPMV {:+.3}   PPD {:.2} %",
            inputs.ta_c, inputs.tr_c, inputs.vr_m_s, inputs.rh_pct, inputs.met, inputs.clo, out.pmv, out.ppd
        );
    }
    Ok(())
}
