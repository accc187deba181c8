//! PNG figures of simulated days (plotters, bitmap backend, with an embedded font so no
//! system font library is needed).

use std::path::Path;
use std::sync::Once;

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

use crate::{SimError, N_ZONES};

static FONT: Once = Once::new();

/// Register the embedded DejaVu Sans (Bitstream Vera licence, see assets/) once.
pub fn ensure_font() {
    FONT.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../assets/DejaVuSans.ttf");
        // A font that fails to register only loses the labels, never the plot.
        let _ = register_font("sans-serif", FontStyle::Normal, bytes);
    });
}

fn out_err(path: &Path, e: impl std::fmt::Display) -> SimError {
    SimError::Output {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// A chart of the figures here: minutes of the day against a value.
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draw `points` as a line `width` pixels wide in `color`, listed in the legend as `label`.
fn labelled_line(
    chart: &mut Chart<'_, '_>,
    path: &Path,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    width: u32,
    label: impl Into<String>,
) -> Result<(), SimError> {
    chart
        .draw_series(LineSeries::new(points, color.stroke_width(width)))
        .map_err(|e| out_err(path, e))?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
    Ok(())
}

/// Draw the legend of the labelled lines at `position`, on white of `opacity`.
fn legend<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    path: &Path,
    position: SeriesLabelPosition,
    opacity: f64,
    font_size: u32,
) -> Result<(), SimError> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(opacity))
        .border_style(BLACK)
        .label_font(("sans-serif", font_size))
        .draw()
        .map_err(|e| out_err(path, e))
}

/// One zone's series for [`plot_zone_temperatures`].
pub struct ZoneSeries<'a> {
    /// Minute of the day of each simulated point.
    pub sim_minutes: &'a [f64],
    /// Simulated temperatures per point, per zone.
    pub sim_c: &'a [[f64; N_ZONES]],
    /// Minute of the day of each recorded point.
    pub rec_minutes: &'a [f64],
    /// Recorded temperatures per point, per zone.
    pub rec_c: &'a [[Option<f64>; N_ZONES]],
}

/// Seven panels, one per zone: simulated against recorded air temperature over the day.
pub fn plot_zone_temperatures(
    path: &Path,
    title: &str,
    s: &ZoneSeries<'_>,
) -> Result<(), SimError> {
    ensure_font();
    let root = BitMapBackend::new(path, (1600, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| out_err(path, e))?;
    let root = root
        .titled(title, ("sans-serif", 26))
        .map_err(|e| out_err(path, e))?;
    let panels = root.split_evenly((2, 4));
    // The minutes both series span, an empty one counting as 09:00-19:00.
    let first = |m: &[f64]| m.first().copied().unwrap_or(540.0);
    let last = |m: &[f64]| m.last().copied().unwrap_or(1140.0);
    let x0 = first(s.sim_minutes).min(first(s.rec_minutes));
    let x1 = last(s.sim_minutes).max(last(s.rec_minutes));
    for z in 0..N_ZONES {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for row in s.sim_c {
            lo = lo.min(row[z]);
            hi = hi.max(row[z]);
        }
        for t in s.rec_c.iter().filter_map(|r| r[z]) {
            lo = lo.min(t);
            hi = hi.max(t);
        }
        if !lo.is_finite() {
            lo = 20.0;
            hi = 30.0;
        }
        let pad = ((hi - lo) * 0.1).max(0.5);
        let mut chart = ChartBuilder::on(&panels[z])
            .caption(format!("Zone {}", z + 1), ("sans-serif", 20))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(45)
            .build_cartesian_2d(x0..x1, (lo - pad)..(hi + pad))
            .map_err(|e| out_err(path, e))?;
        chart
            .configure_mesh()
            .x_labels(6)
            .x_label_formatter(&|m| format!("{:02}:{:02}", (*m as i64) / 60, (*m as i64) % 60))
            .y_desc("°C")
            .draw()
            .map_err(|e| out_err(path, e))?;
        let rec: Vec<(f64, f64)> = s
            .rec_minutes
            .iter()
            .zip(s.rec_c)
            .filter_map(|(&m, r)| r[z].map(|t| (m, t)))
            .collect();
        labelled_line(
            &mut chart,
            path,
            rec,
            RGBColor(120, 120, 120),
            2,
            "recorded",
        )?;
        let sim: Vec<(f64, f64)> = s
            .sim_minutes
            .iter()
            .zip(s.sim_c)
            .map(|(&m, r)| (m, r[z]))
            .collect();
        labelled_line(&mut chart, path, sim, BLUE, 2, "simulated")?;
        if z == 0 {
            legend(&mut chart, path, SeriesLabelPosition::MiddleRight, 0.8, 14)?;
        }
    }
    root.present().map_err(|e| out_err(path, e))?;
    Ok(())
}

/// Simulated against metered heat-pump power over one day: the meter minute by minute
/// (light), the meter's and the simulation's means over each `block` minutes (bold).
pub fn plot_power(
    path: &Path,
    title: &str,
    minutes: &[f64],
    sim_kw: &[f64],
    meter_kw: &[Option<f64>],
    block: usize,
) -> Result<(), SimError> {
    ensure_font();
    let root = BitMapBackend::new(path, (1600, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| out_err(path, e))?;
    let x0 = minutes.first().copied().unwrap_or(540.0);
    let x1 = minutes.last().copied().unwrap_or(1140.0) + 1.0;
    let hi = meter_kw
        .iter()
        .flatten()
        .chain(sim_kw)
        .fold(1.0f64, |a, &b| a.max(b))
        * 1.08;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(x0..x1, 0.0..hi)
        .map_err(|e| out_err(path, e))?;
    chart
        .configure_mesh()
        .x_labels(11)
        .light_line_style(RGBColor(245, 245, 245))
        .x_label_formatter(&|m| format!("{:02}:{:02}", (*m as i64) / 60, (*m as i64) % 60))
        .y_desc("heat pump power, kW")
        .draw()
        .map_err(|e| out_err(path, e))?;
    let light = RGBColor(190, 190, 190);
    let raw: Vec<(f64, f64)> = minutes
        .iter()
        .zip(meter_kw)
        .filter_map(|(&m, r)| r.map(|r| (m, r)))
        .collect();
    labelled_line(&mut chart, path, raw, light, 1, "metered, each minute")?;
    let block = block.max(1);
    let mean = |vals: &mut dyn Iterator<Item = Option<f64>>| {
        let (s, n) = vals.fold((0.0, 0usize), |(s, n), v| match v {
            Some(v) => (s + v, n + 1),
            None => (s, n),
        });
        (n > 0).then(|| s / n as f64)
    };
    let mut rec_mean = Vec::new();
    let mut sim_mean = Vec::new();
    for i in (0..minutes.len()).step_by(block) {
        let j = (i + block).min(minutes.len());
        let mid = (minutes[i] + minutes[j - 1]) / 2.0;
        if let Some(v) = mean(&mut meter_kw[i..j].iter().copied()) {
            rec_mean.push((mid, v));
        }
        if let Some(v) = mean(&mut sim_kw[i..j].iter().map(|&v| Some(v))) {
            sim_mean.push((mid, v));
        }
    }
    let dark = RGBColor(70, 70, 70);
    let label = |what: &str| format!("{what}, {block}-minute mean");
    labelled_line(&mut chart, path, rec_mean, dark, 2, label("metered"))?;
    labelled_line(&mut chart, path, sim_mean, BLUE, 2, label("simulated"))?;
    legend(&mut chart, path, SeriesLabelPosition::UpperRight, 0.85, 15)?;
    root.present().map_err(|e| out_err(path, e))?;
    Ok(())
}
