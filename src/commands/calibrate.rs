//! `hvacrl calibrate`: fit the zone parameters to the record.

use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::Args;
use hvacrl_sim::calibration::{
    calibrate, meter_evidence, CalibrationReport, EnergyReport, EnergyTrace, MeterEvidence, Phase,
    ReplayTrace, RmseReport,
};
use hvacrl_sim::episode::DayLibrary;
use hvacrl_sim::plant::Plant;
use hvacrl_sim::plot::plot_power;
use indicatif::{ProgressBar, ProgressStyle};

use crate::context::Context;

#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
    /// Where to save the fitted parameters (default: <data.output_dir>/<calibration.fitted_file>,
    /// which later commands then use by default).
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Write a PNG of the fitted plant's heat-pump power against the meter for one day.
    #[arg(long, value_name = "FILE")]
    energy_plot: Option<PathBuf>,
    /// The day of --energy-plot (default: the first held-out day).
    #[arg(long, value_name = "DATE")]
    plot_day: Option<String>,
}

fn energy_table(name: &str, r: &EnergyReport) {
    let days: Vec<String> = r
        .days
        .iter()
        .map(|d| {
            let error = d
                .error_pct
                .map_or("plant off".to_string(), |e| format!("{e:+.1} %"));
            format!(
                "{} {:.1}/{:.1} kWh ({error})",
                &d.date[5..],
                d.sim_kwh,
                d.meter_kwh
            )
        })
        .collect();
    let pct = |x: Option<f64>| x.map_or("—".to_string(), |v| format!("{v:.1} %"));
    println!(
        "  {name}  mean |daily error| {}, total {}, RMSE minute {:.2} / step {:.2} / hour {:.2} kW",
        pct(r.daily_kwh_error_pct_mean_abs),
        pct(r.total_kwh_error_pct),
        r.minute_rmse_kw,
        r.step_rmse_kw,
        r.hourly_rmse_kw
    );
    for chunk in days.chunks(4) {
        println!("      {}", chunk.join(", "));
    }
}

fn print_evidence(ev: &MeterEvidence) {
    let opt = |x: Option<f64>| x.map_or("—".to_string(), |v| format!("{v:.0}"));
    println!(
        "  evidence, 09:00-19:00 of every recorded day ({} metered minutes):",
        ev.minutes
    );
    println!(
        "    plant off {} min: meter at most {:.1} kW (pump differential pressure {} kPa)",
        ev.plant_off_minutes,
        ev.plant_off_max_kw,
        opt(ev.pump_dp_kpa_plant_off)
    );
    println!(
        "    pump on {} min; meter exactly 0.0 kW on {} of them, with {} kPa across the pump and 0-6 logged FCUs running: {:?}",
        ev.plant_on_minutes,
        ev.zero_while_pump_on_minutes,
        opt(ev.pump_dp_kpa_zero_while_on),
        ev.zero_while_pump_on_by_running_fcus
    );
    let aux = listed(&ev.auxiliary_kw_by_pump_hz, |(hz, kw, n, law)| {
        format!("{hz:.0} Hz {kw:.1} kW (n {n}, affinity law {law:.2})")
    });
    println!("    readings in (0, 3) kW by pump frequency: {aux}");
    let comp = listed(&ev.compressor_kw_by_outdoor_c, |(a, b, kw, n)| {
        format!("{a:.0}-{b:.0} °C {kw:.2} (n {n})")
    });
    println!(
        "    compressor running (> 3 kW) {} min, mean {:.2} kW; by outdoor temperature: {}",
        ev.compressor_minutes, ev.compressor_mean_kw, comp
    );
    let fcus = listed(&ev.mean_kw_by_running_fcus, |(k, kw, duty, n)| {
        format!("{k}: {kw:.2} kW ({:.0} % running, n {n})", duty * 100.0)
    });
    println!("    mean meter by logged FCUs running: {fcus}");
}

fn print_energy(report: &CalibrationReport) {
    let Some(e) = &report.energy else {
        println!("energy: not fitted (calibration.fit_energy = false)");
        return;
    };
    println!("energy: {}", e.meter);
    if let Some(ev) = &report.meter_evidence {
        print_evidence(ev);
    }
    if let Some(c) = &e.compressor {
        println!(
            "  running compressor (meter > 3 kW, {} training minutes): {:.2} kW at 32 °C, {:+.3} kW/K, scatter {:.2} kW",
            c.minutes, c.kw_at_32c, c.kw_per_k, c.rmse_kw
        );
    }
    let f = &e.fitted;
    println!(
        "  fitted ({} LM iterations, squared error {:.1} -> {:.1} kW²): Carnot fraction {:.3}, latent factor {:.3}, base load {:.2} kW, distribution {:.3} kW/K, standby {:.3} kW",
        e.iterations, e.initial_cost, e.final_cost, f.carnot_efficiency, f.latent_load_factor, f.base_load_kw, f.distribution_ua_kw_per_k, f.standby_kw
    );
    println!("  heat-pump energy, simulated/metered over 09:00-19:00 (before = the config's plant on the fitted zones):");
    energy_table("training days, before", &e.train_before);
    energy_table("training days, after ", &e.train);
    energy_table("held-out days, before", &e.heldout_before);
    energy_table("held-out days, after ", &e.heldout);
}

/// The figure of `--energy-plot`: the fitted zones and plant replaying `day`.
fn write_energy_plot(
    cfg: &hvacrl_config::Config,
    library: &DayLibrary,
    report: &CalibrationReport,
    day: Option<&str>,
    path: &std::path::Path,
) -> Result<()> {
    let mut fitted = cfg.clone();
    report.fitted.apply(&mut fitted);
    if let Some(e) = &report.energy {
        e.fitted.apply(&mut fitted);
    }
    let idx = library.named_or_first_heldout("--plot-day", day)?;
    let drivers = library.day(idx);
    let trace = ReplayTrace::build(&fitted, drivers)?;
    let zones = hvacrl_sim::thermal::ZoneParams::new(&fitted);
    let et = EnergyTrace::build(&fitted, &trace, &zones, drivers.start_minute);
    let sim = et.simulate_kw(&Plant::new(&fitted.plant));
    let minutes: Vec<f64> = et.minutes.iter().map(|&m| m as f64).collect();
    plot_power(
        path,
        &format!(
            "{}: simulated (fitted plant, logged fan levels) vs metered heat-pump power",
            drivers.date
        ),
        &minutes,
        &sim,
        et.meter_kw(),
        // A compressor cycle takes ~14 minutes: half-hour means show the load through it.
        30,
    )?;
    Ok(())
}

fn zones_line(r: &RmseReport) -> String {
    r.zone_rmse_c
        .iter()
        .map(|x| x.map_or("   -  ".to_string(), |v| format!("{v:6.3}")))
        .collect::<Vec<_>>()
        .join(" ")
}

pub fn run(ctx: &Context, a: CalibrateArgs) -> Result<()> {
    // Start from the nameplate values, so "before" means uncalibrated.
    let cfg = ctx.nameplate_config()?;
    let record = ctx.record(&cfg)?;
    let library = DayLibrary::build(&record, &cfg)?;
    // A progress bar on a terminal; nothing when stderr is redirected or with --json.
    let bar = if a.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(cfg.calibration.max_iterations as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "calibrating {bar:30} {pos}/{len} LM iterations, {msg} [{elapsed}]",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut phase = Phase::Zones;
    let mut report = calibrate(&cfg, &library, |p, it, cost| {
        if p != phase {
            phase = p;
            bar.reset();
            bar.set_length(cfg.calibration.energy_max_iterations as u64);
        }
        bar.set_position(it as u64);
        bar.set_message(match p {
            Phase::Zones => format!("zones: squared error {cost:.1} K²"),
            Phase::Energy => format!("energy: squared error {cost:.1} kW²"),
        });
    })?;
    bar.finish_and_clear();
    if cfg.calibration.fit_energy {
        report.meter_evidence = Some(meter_evidence(&record, &cfg));
    }
    if let Some(p) = &a.energy_plot {
        write_energy_plot(&cfg, &library, &report, a.plot_day.as_deref(), p)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let default_path = ctx.fitted_path(&cfg);
    let path = a.out.unwrap_or_else(|| default_path.clone());
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&path, report.overlay_toml())
        .with_context(|| format!("writing {}", path.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "calibration: {} LM iterations, squared error {:.1} -> {:.1} K²",
        report.iterations, report.initial_cost, report.final_cost
    );
    println!("fitted zones: {:?}", report.identifiable_zones);
    for (z, why) in &report.unidentifiable_zones {
        println!("not fitted: zone {z}: {why}");
    }
    println!("zone temperature RMSE, °C        zone 1 zone 2 zone 3 zone 4 zone 5 zone 6 zone 7 | mean (fitted zones)");
    for (name, r) in [
        ("training days, before", &report.train_before),
        ("training days, after ", &report.train),
        ("held-out days, before", &report.heldout_before),
        ("held-out days, after ", &report.heldout),
    ] {
        println!("  {name}         {} | {:.3}", zones_line(r), r.mean_rmse_c);
    }
    println!("held-out days: {}", report.heldout.days.join(", "));
    print_energy(&report);
    if let Some(p) = &a.energy_plot {
        println!("energy figure written to {}", p.display());
    }
    if path == default_path {
        println!(
            "fitted parameters written to {} (used by default from now on)",
            path.display()
        );
    } else {
        println!(
            "fitted parameters written to {} (use them with --config {0}, or save to {} to make them the default)",
            path.display(),
            default_path.display()
        );
    }
    Ok(())
}

/// `items` written by `f`, joined with ", ".
fn listed<T>(items: &[T], f: impl FnMut(&T) -> String) -> String {
    items.iter().map(f).collect::<Vec<_>>().join(", ")
}
