//! `hvacrl sim`: one recorded day under a fixed policy.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context as _, Result};
use clap::Args;
use hvacrl_sim::env::Env;
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::plot::{plot_zone_temperatures, ZoneSeries};
use hvacrl_sim::policy::{run_day, DayRun, FixedPolicy};
use hvacrl_sim::record::Date;
use serde::Serialize;

use crate::context::Context;

#[derive(Args, Debug)]
pub struct SimArgs {
    /// The recorded day to replay (YYYY-MM-DD).
    #[arg(long, default_value = "2021-08-10")]
    day: String,
    /// off | high | random | record (the logged fan levels).
    #[arg(long, default_value = "record")]
    policy: FixedPolicy,
    /// Seed (random policy, initial-temperature noise).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
    /// Write every control step as CSV.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Write a PNG of the zone temperatures, simulated against recorded.
    #[arg(long, value_name = "FILE")]
    plot: Option<PathBuf>,
}

#[derive(Serialize)]
struct SimJson<'a> {
    day: String,
    policy: String,
    steps: u32,
    mean_ppd: f64,
    mean_abs_pmv: f64,
    energy_kwh: Energy,
    /// The record's heat-pump meter over the same minutes (compare with `energy_kwh.plant`:
    /// the meter covers the heat pump only, docs/SIMULATOR.md "Energy").
    metered_heat_pump_kwh: f64,
    total_reward: f64,
    lambda_p: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    csv: Option<&'a str>,
}

#[derive(Serialize)]
struct Energy {
    fans: f64,
    pump: f64,
    plant: f64,
    total: f64,
}

pub fn run(ctx: &Context, a: SimArgs) -> Result<()> {
    let cfg = ctx.config()?;
    let date: Date = a
        .day
        .parse()
        .map_err(|e| anyhow::anyhow!("--day {:?}: {e}", a.day))?;
    let record = ctx.record(&cfg)?;
    let library = Arc::new(DayLibrary::build(&record, &cfg)?);
    let day = library.by_date(date)?;
    let mut env = Env::new(&cfg, library.clone())?;
    let run = run_day(&mut env, day, a.policy, a.seed)?;
    let s = &run.summary;
    let metered_kwh = {
        let d = library.day(day);
        let n = cfg
            .episodes
            .end_minute
            .saturating_sub(cfg.episodes.start_minute) as usize;
        d.record_meter_kw.iter().take(n).flatten().sum::<f64>() / 60.0
    };
    if let Some(path) = &a.out {
        write_csv(path, &run).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &a.plot {
        let drivers = library.day(day);
        let sim_minutes: Vec<f64> = std::iter::once(drivers.start_minute as f64)
            .chain(run.steps.iter().map(|o| o.info.minute as f64))
            .collect();
        let sim_c: Vec<_> = std::iter::once(drivers.initial_temps_c)
            .chain(run.steps.iter().map(|o| o.info.zone_temps_c))
            .collect();
        let rec_minutes: Vec<f64> = (0..drivers.minutes())
            .map(|m| (drivers.start_minute as usize + m) as f64)
            .collect();
        plot_zone_temperatures(
            path,
            &format!(
                "{date}: simulated ({:?} policy) vs recorded zone air temperature",
                a.policy
            ),
            &ZoneSeries {
                sim_minutes: &sim_minutes,
                sim_c: &sim_c,
                rec_minutes: &rec_minutes,
                rec_c: &drivers.record_temps_c,
            },
        )?;
    }
    let policy = format!("{:?}", a.policy).to_lowercase();
    if a.json {
        let j = SimJson {
            day: date.to_string(),
            policy,
            steps: s.steps,
            mean_ppd: s.mean_ppd,
            mean_abs_pmv: s.mean_abs_pmv,
            energy_kwh: Energy {
                fans: s.fan_kwh,
                pump: s.pump_kwh,
                plant: s.plant_kwh,
                total: s.total_kwh,
            },
            metered_heat_pump_kwh: metered_kwh,
            total_reward: s.total_reward,
            lambda_p: cfg.reward.lambda_p,
            csv: a.out.as_deref().and_then(|p| p.to_str()),
        };
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!("day {date}, policy {policy}, {} control steps", s.steps);
        println!("  mean PPD      {:8.2} %", s.mean_ppd);
        println!("  mean |PMV|    {:8.3}", s.mean_abs_pmv);
        println!(
            "  energy        {:8.2} kWh  (fans {:.2}, pump {:.2}, plant {:.2})",
            s.total_kwh, s.fan_kwh, s.pump_kwh, s.plant_kwh
        );
        println!(
            "  metered       {metered_kwh:8.2} kWh  (the record's heat-pump meter, same hours: compare with plant)"
        );
        println!(
            "  total reward  {:8.1}     (task {:?}: lambda_P = {} per kW of {} power)",
            s.total_reward,
            cfg.task.preset,
            cfg.reward.lambda_p,
            cfg.reward.energy.describe()
        );
        if let Some(p) = &a.out {
            println!("  steps written to {}", p.display());
        }
        if let Some(p) = &a.plot {
            println!("  plot written to {}", p.display());
        }
    }
    Ok(())
}

fn write_csv(path: &std::path::Path, run: &DayRun) -> Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    write!(
        f,
        "minute,reward,ppd_mean,pmv_abs_mean,fan_kw,pump_kw,plant_kw,total_kw,cooling_kw"
    )?;
    for z in 1..=7 {
        write!(f, ",level_{z}")?;
    }
    for z in 1..=7 {
        write!(f, ",temp_{z}_c")?;
    }
    for z in 1..=7 {
        write!(f, ",occupancy_{z}")?;
    }
    writeln!(f)?;
    for o in &run.steps {
        let i = &o.info;
        write!(
            f,
            "{},{:.4},{:.4},{:.4},{:.5},{:.5},{:.5},{:.5},{:.5}",
            i.minute,
            o.reward,
            i.ppd_mean,
            i.pmv_abs_mean,
            i.fan_kw,
            i.pump_kw,
            i.plant_kw,
            i.total_kw,
            i.cooling_kw
        )?;
        for l in i.levels {
            write!(f, ",{l}")?;
        }
        for t in i.zone_temps_c {
            write!(f, ",{t:.3}")?;
        }
        for n in i.occupancy {
            write!(f, ",{n:.2}")?;
        }
        writeln!(f)?;
    }
    f.flush()?;
    Ok(())
}
