//! The report's PNG figures (plotters, bitmap backend, the embedded sans-serif font).
//!
//! Each function draws one figure into the given path, or returns [`Drawn::Skipped`] with
//! the reason when its inputs are missing; only a failure to draw or encode is an error.
//! Non-finite values are left out of the axis ranges and the series.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

use super::stats::{algo_order, mean_std, seed_means, MeanCurve, KNOWN_ALGOS};
use super::ReportError;
use hvacrl_learner::results::{EvalEpisode, StepTrace};

/// Zone index of Room 6 in the seven-zone arrays.
pub const ROOM6: usize = 5;

/// Size of the single-panel figures, pixels.
const SIZE: (u32, u32) = (1200, 750);

/// Curves longer than this are averaged in consecutive chunks before drawing.
const MAX_DRAWN_POINTS: usize = 400;

/// What a figure function did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Drawn {
    /// The PNG was written.
    Written,
    /// The figure was not drawn, for the given reason (its inputs are missing).
    Skipped(String),
}

type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn perr(path: &Path, e: impl std::fmt::Display) -> ReportError {
    ReportError::Plot {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// The report's single-panel chart on `root`: caption (26 px), margins and label areas.
fn single_panel<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    path: &Path,
    caption: &str,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
) -> Result<Chart<'a, 'b>, ReportError> {
    single_panel_sized(root, path, (caption, 26), x, y)
}

/// [`single_panel`] with the caption's font size given.
fn single_panel_sized<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    path: &Path,
    (caption, px): (&str, u32),
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
) -> Result<Chart<'a, 'b>, ReportError> {
    ChartBuilder::on(root)
        .caption(caption, ("sans-serif", px))
        .margin(16)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(x, y)
        .map_err(|e| perr(path, e))
}

/// The plain mesh: the axes' descriptions, 16 px labels.
fn plain_mesh(
    chart: &mut Chart,
    path: &Path,
    x_desc: &str,
    y_desc: &str,
) -> Result<(), ReportError> {
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| perr(path, e))
}

/// Tableau-10 colours plus eight, one per known algorithm.
const PALETTE: [RGBColor; 18] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
    RGBColor(0, 0, 0),
    RGBColor(100, 100, 220),
    RGBColor(0, 128, 128),
    RGBColor(128, 128, 0),
    RGBColor(20, 20, 90),
    RGBColor(170, 60, 120),
    RGBColor(90, 170, 120),
    RGBColor(200, 160, 60),
];

/// A fixed colour per algorithm: known names by position, others by a hash of the name.
pub fn algo_color(algo: &str) -> RGBColor {
    let i = KNOWN_ALGOS
        .iter()
        .position(|a| *a == algo)
        .unwrap_or_else(|| algo.bytes().map(usize::from).sum::<usize>());
    PALETTE[i % PALETTE.len()]
}

/// Finite min and max of `vals`, padded by `frac` of the span (at least `min_pad`);
/// `default` when there is no finite value.
fn padded_range(
    vals: impl IntoIterator<Item = f64>,
    frac: f64,
    min_pad: f64,
    default: (f64, f64),
) -> (f64, f64) {
    let (lo, hi) = vals
        .into_iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        return default;
    }
    let pad = ((hi - lo) * frac).max(min_pad);
    (lo - pad, hi + pad)
}

/// "HH:MM" of a minute of the day.
fn hhmm(m: &f64) -> String {
    let m = m.round() as i64;
    format!("{:02}:{:02}", m.div_euclid(60), m.rem_euclid(60))
}

/// A mean series with its spread.
#[derive(Debug, Default)]
struct Band {
    xs: Vec<f64>,
    mean: Vec<f64>,
    std: Vec<f64>,
}

impl Band {
    /// Averages consecutive chunks so that at most [`MAX_DRAWN_POINTS`] remain.
    fn thin(xs: &[f64], mean: &[f64], std: &[f64]) -> Band {
        let chunk = xs.len().div_ceil(MAX_DRAWN_POINTS).max(1);
        let avg = |v: &[f64]| -> Vec<f64> {
            v.chunks(chunk)
                .map(|c| c.iter().sum::<f64>() / c.len() as f64)
                .collect()
        };
        Band {
            xs: avg(xs),
            mean: avg(mean),
            std: avg(std),
        }
    }

    /// Mean ± std bounds, for axis ranges.
    fn bounds(&self) -> impl Iterator<Item = f64> + '_ {
        self.mean
            .iter()
            .zip(&self.std)
            .flat_map(|(m, s)| [m + s, m - s])
    }
}

/// Draws the band's mean with a ±std area (when any std is non-zero) in `color`.
fn band_line(
    chart: &mut Chart<'_, '_>,
    path: &Path,
    band: &Band,
    color: RGBColor,
    label: String,
) -> Result<(), ReportError> {
    let (xs, mean, std) = (&band.xs, &band.mean, &band.std);
    let ok = |i: &usize| xs[*i].is_finite() && mean[*i].is_finite() && std[*i].is_finite();
    let idx: Vec<usize> = (0..xs.len()).filter(ok).collect();
    if idx.iter().any(|&i| std[i] > 0.0) {
        let mut poly: Vec<(f64, f64)> = idx.iter().map(|&i| (xs[i], mean[i] + std[i])).collect();
        poly.extend(idx.iter().rev().map(|&i| (xs[i], mean[i] - std[i])));
        chart
            .draw_series(std::iter::once(Polygon::new(
                poly,
                color.mix(0.18).filled(),
            )))
            .map_err(|e| perr(path, e))?;
    }
    let line: Vec<(f64, f64)> = idx.iter().map(|&i| (xs[i], mean[i])).collect();
    let series = if line.len() == 1 {
        chart.draw_series(std::iter::once(Circle::new(line[0], 5, color.filled())))
    } else {
        chart.draw_series(std::iter::once(PathElement::new(
            line,
            color.stroke_width(2),
        )))
    };
    series
        .map_err(|e| perr(path, e))?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3)));
    Ok(())
}

/// Draws the legend of `chart` at `pos`.
fn legend<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    path: &Path,
    pos: SeriesLabelPosition,
) -> Result<(), ReportError> {
    chart
        .configure_series_labels()
        .position(pos)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()
        .map_err(|e| perr(path, e))
}

/// `training_curves.png`. Where the training episodes carry the reference's reward on
/// the same start (`relative` non-empty): every training episode's reward minus the tuned
/// rule's, smoothed, mean ± std over seeds, with the periodic greedy evaluations on the
/// held-out days (also relative) as markers and 0 (the tuned rule) as a line. Otherwise:
/// mean episode reward against environment steps, ±1 std band over seeds, AUC in the
/// legend, with any greedy evaluations as markers.
pub fn training_curves(
    path: &Path,
    raw: &[MeanCurve],
    relative: &[MeanCurve],
    evals: &[MeanCurve],
) -> Result<Drawn, ReportError> {
    let against_reference = !relative.is_empty();
    let lines = if against_reference { relative } else { raw };
    if lines.iter().all(|c| c.steps.is_empty()) {
        return Ok(Drawn::Skipped("no training curves".into()));
    }
    hvacrl_sim::plot::ensure_font();
    let (x0, x1) = padded_range(
        lines.iter().flat_map(|c| c.steps.iter().copied()),
        0.02,
        1.0,
        (0.0, 1.0),
    );
    let bands: Vec<(&MeanCurve, Band)> = lines
        .iter()
        .filter(|c| !c.steps.is_empty())
        .map(|c| (c, Band::thin(&c.steps, &c.mean, &c.std)))
        .collect();
    let zero = against_reference.then_some(0.0);
    let (y0, y1) = padded_range(
        bands
            .iter()
            .flat_map(|(_, b)| b.bounds())
            .chain(evals.iter().flat_map(|c| c.mean.iter().copied()))
            .chain(zero),
        0.05,
        0.5,
        (0.0, 1.0),
    );
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(path, e))?;
    let caption = if against_reference {
        "Training against the tuned rule on the same starts"
    } else {
        "Training curves (mean ± std over seeds)"
    };
    let mut chart = single_panel(&root, path, caption, x0.max(0.0)..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc("environment steps")
        .y_desc(if against_reference {
            "daily reward minus the tuned rule's"
        } else {
            "episode reward"
        })
        .x_label_formatter(&|v| format!("{v:.0}"))
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| perr(path, e))?;
    if against_reference {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x0.max(0.0), 0.0), (x1, 0.0)],
                BLACK.stroke_width(1),
            )))
            .map_err(|e| perr(path, e))?
            .label("tuned rule")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], BLACK.stroke_width(1)));
    }
    for (c, band) in &bands {
        let label = if against_reference {
            format!(
                "{} training episodes ({}-episode mean, {} seed{})",
                c.algo,
                super::stats::RELATIVE_SMOOTHING,
                c.seeds,
                if c.seeds == 1 { "" } else { "s" }
            )
        } else {
            format!(
                "{} (AUC {:.1} ± {:.1}, {} seeds)",
                c.algo, c.auc.mean, c.auc.std, c.seeds
            )
        };
        band_line(&mut chart, path, band, algo_color(&c.algo), label)?;
    }
    for c in evals.iter().filter(|c| !c.steps.is_empty()) {
        let color = algo_color(&c.algo);
        let pts: Vec<(f64, f64)> = c
            .steps
            .iter()
            .zip(&c.mean)
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(&x, &y)| (x, y))
            .collect();
        chart
            .draw_series(std::iter::once(PathElement::new(
                pts.clone(),
                color.mix(0.6).stroke_width(1),
            )))
            .map_err(|e| perr(path, e))?;
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled())))
            .map_err(|e| perr(path, e))?
            .label(format!("{} greedy on the held-out days", c.algo))
            .legend(move |(x, y)| Circle::new((x + 12, y), 4, color.filled()));
    }
    legend(&mut chart, path, SeriesLabelPosition::LowerRight)?;
    root.present().map_err(|e| perr(path, e))?;
    Ok(Drawn::Written)
}

/// Mean and std over the traces' values per minute of the day.
fn by_minute<'a>(
    traces: impl Iterator<Item = &'a StepTrace>,
    value: fn(&StepTrace) -> f64,
) -> Band {
    let mut m: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
    for t in traces {
        let v = value(t);
        if v.is_finite() {
            m.entry(t.minute).or_default().push(v);
        }
    }
    let mut out = Band::default();
    for (minute, vals) in m {
        if let Some(ms) = mean_std(&vals) {
            out.xs.push(f64::from(minute));
            out.mean.push(ms.mean);
            out.std.push(ms.std);
        }
    }
    out
}

/// Below this share (fraction) a trace counts as masked.
const UNMASKED: f64 = 1.0 - 1e-9;

/// `action_share_day.png`: remaining action share (%, log scale) against the minute of
/// the day, for every algorithm whose traces are masked, mean over seeds and days.
pub fn action_share_day(path: &Path, traces: &[StepTrace]) -> Result<Drawn, ReportError> {
    if traces.is_empty() {
        return Ok(Drawn::Skipped("no step traces".into()));
    }
    let masked = algo_order(
        traces
            .iter()
            .filter(|t| t.mask_share < UNMASKED)
            .map(|t| t.algo.as_str()),
    );
    if masked.is_empty() {
        return Ok(Drawn::Skipped(
            "no masked algorithm in the traces (every mask share is 1)".into(),
        ));
    }
    hvacrl_sim::plot::ensure_font();
    let series: Vec<(String, Vec<(f64, f64)>)> = masked
        .iter()
        .map(|a| {
            let b = by_minute(traces.iter().filter(|t| &t.algo == a), |t| {
                t.mask_share * 100.0
            });
            (a.clone(), b.xs.into_iter().zip(b.mean).collect())
        })
        .collect();
    let pts = || series.iter().flat_map(|(_, p)| p.iter().copied());
    let (x0, x1) = padded_range(pts().map(|p| p.0), 0.0, 5.0, (540.0, 1140.0));
    let positive = pts().map(|p| p.1).filter(|v| *v > 0.0 && v.is_finite());
    let (lo, hi) = positive.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let (lo, hi) = if lo.is_finite() {
        ((lo / 2.0).max(1e-4), (hi * 2.0).min(200.0))
    } else {
        (1e-2, 200.0)
    };
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Remaining action share over the day (mean over seeds and days)",
            ("sans-serif", 26),
        )
        .margin(16)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
        .map_err(|e| perr(path, e))?;
    chart
        .configure_mesh()
        .x_desc("time of day")
        .y_desc("allowed share of 16,384 actions (%)")
        .x_label_formatter(&hhmm)
        .y_label_formatter(&|v| format!("{v}"))
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| perr(path, e))?;
    for (algo, p) in series {
        let color = algo_color(&algo);
        let p: Vec<(f64, f64)> = p.into_iter().map(|(x, y)| (x, y.max(lo))).collect();
        chart
            .draw_series(LineSeries::new(p, color.stroke_width(2)))
            .map_err(|e| perr(path, e))?
            .label(algo)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()
        .map_err(|e| perr(path, e))?;
    root.present().map_err(|e| perr(path, e))?;
    Ok(Drawn::Written)
}

/// The two algorithms of the cold-start comparison.
const COLD_START: [&str; 2] = ["full-random", "masked-random"];

/// `cold_start.png`: per-step reward against the minute of the day for full-random and
/// masked-random, mean ± std over seeds, on one representative day (the earliest day both
/// have traces of, else the earliest day either has).
pub fn cold_start(path: &Path, traces: &[StepTrace]) -> Result<Drawn, ReportError> {
    let days = |a: &str| -> BTreeSet<&str> {
        traces
            .iter()
            .filter(|t| t.algo == a)
            .map(|t| t.day.as_str())
            .collect()
    };
    let (full, masked) = (days(COLD_START[0]), days(COLD_START[1]));
    let day = match full.intersection(&masked).next() {
        Some(d) => *d,
        None => match full.union(&masked).next() {
            Some(d) => *d,
            None => {
                return Ok(Drawn::Skipped(
                    "no full-random or masked-random traces".into(),
                ))
            }
        },
    };
    hvacrl_sim::plot::ensure_font();
    let series: Vec<(&str, Band)> = COLD_START
        .iter()
        .map(|a| {
            let sel = traces.iter().filter(|t| t.algo == *a && t.day == day);
            (*a, by_minute(sel, |t| t.reward))
        })
        .filter(|(_, b)| !b.xs.is_empty())
        .collect();
    let (x0, x1) = padded_range(
        series.iter().flat_map(|(_, b)| b.xs.iter().copied()),
        0.0,
        5.0,
        (540.0, 1140.0),
    );
    let (y0, y1) = padded_range(
        series.iter().flat_map(|(_, b)| b.bounds()),
        0.05,
        0.05,
        (-1.0, 0.0),
    );
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(path, e))?;
    let mut chart = single_panel(
        &root,
        path,
        &format!("Cold start: per-step reward on {day} (mean ± std over seeds)"),
        x0..x1,
        y0..y1,
    )?;
    chart
        .configure_mesh()
        .x_desc("time of day")
        .y_desc("step reward")
        .x_label_formatter(&hhmm)
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| perr(path, e))?;
    for (algo, band) in &series {
        band_line(&mut chart, path, band, algo_color(algo), algo.to_string())?;
    }
    legend(&mut chart, path, SeriesLabelPosition::LowerRight)?;
    root.present().map_err(|e| perr(path, e))?;
    Ok(Drawn::Written)
}

/// `pareto.png`: energy (kWh/day) against mean PPD (%), one small point per algorithm and
/// seed (its mean over days), a large labelled marker per algorithm (mean over seeds),
/// labelled with its normalised score where the tuned rule and the MPC oracle ran.
pub fn pareto(
    path: &Path,
    episodes: &[EvalEpisode],
    front: &[hvacrl_learner::results::FrontPoint],
) -> Result<Drawn, ReportError> {
    if episodes.is_empty() {
        return Ok(Drawn::Skipped("no evaluated episodes".into()));
    }
    hvacrl_sim::plot::ensure_font();
    let algos = algo_order(episodes.iter().map(|e| e.algo.as_str()));
    let scores = super::stats::normalised_scores(episodes);
    let seeds: Vec<(String, Vec<(f64, f64)>)> = algos
        .iter()
        .map(|a| {
            let pts = seed_means(episodes, a)
                .iter()
                .map(|s| (s.energy_kwh, s.mean_ppd))
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            (a.clone(), pts)
        })
        .collect();
    // The tuned rule's front over λ, per fold (one line each), by rising energy.
    let mut fronts: BTreeMap<u32, Vec<(f64, f64, f64)>> = BTreeMap::new();
    for f in front {
        if f.energy_kwh.is_finite() && f.mean_ppd.is_finite() {
            fronts
                .entry(f.fold)
                .or_default()
                .push((f.energy_kwh, f.mean_ppd, f.lambda_p));
        }
    }
    for pts in fronts.values_mut() {
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    let front_pts = || fronts.values().flat_map(|v| v.iter().map(|p| (p.0, p.1)));
    let all = || {
        seeds
            .iter()
            .flat_map(|(_, p)| p.iter().copied())
            .chain(front_pts())
    };
    let (x0, x1) = padded_range(all().map(|p| p.0), 0.08, 0.5, (0.0, 1.0));
    let (y0, y1) = padded_range(all().map(|p| p.1), 0.08, 0.5, (0.0, 1.0));
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(path, e))?;
    let caption = if scores.is_empty() {
        "Energy against comfort (small: seeds, large: mean; grey: tuned-rule front over λ)"
    } else {
        "Energy vs comfort (large: mean, (score) 0 = tuned rule, 1 = MPC oracle; grey: tuned-rule front)"
    };
    let mut chart = single_panel(&root, path, caption, x0..x1, y0..y1)?;
    plain_mesh(&mut chart, path, "energy (kWh/day)", "mean PPD (%)")?;
    let grey = RGBColor(110, 110, 110);
    for (k, pts) in fronts.values().enumerate() {
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.0, p.1)),
                grey.stroke_width(2),
            ))
            .map_err(|e| perr(path, e))?;
        chart
            .draw_series(pts.iter().map(|p| {
                let label = if k == 0 {
                    format!("λ {}", p.2)
                } else {
                    String::new()
                };
                EmptyElement::at((p.0, p.1))
                    + Circle::new((0, 0), 4, grey.filled())
                    + Text::new(label, (6, 6), ("sans-serif", 13).into_font())
            }))
            .map_err(|e| perr(path, e))?;
    }
    // Label boxes placed so far (pixels), so that labels of nearby markers do not overlap.
    let mut placed: Vec<LabelBox> = Vec::new();
    for (algo, pts) in &seeds {
        if pts.is_empty() {
            continue;
        }
        let color = algo_color(algo);
        chart
            .draw_series(
                pts.iter()
                    .map(|p| Circle::new(*p, 4, color.mix(0.6).filled())),
            )
            .map_err(|e| perr(path, e))?;
        let n = pts.len() as f64;
        let centre = (
            pts.iter().map(|p| p.0).sum::<f64>() / n,
            pts.iter().map(|p| p.1).sum::<f64>() / n,
        );
        let label = match scores.get(algo) {
            Some(s) => format!("{algo} ({:.2})", s.mean),
            None => algo.clone(),
        };
        let offset = label_offset(chart.backend_coord(&centre), &label, &mut placed);
        // A leader from the marker to a label moved away from its usual place.
        let leader = if offset == LABEL_OFFSETS[0] {
            vec![(0, 0), (0, 0)]
        } else {
            let w = label_width(&label);
            let x = if offset.0 > 0 { offset.0 } else { offset.0 + w };
            vec![(0, 0), (x, offset.1 + 9)]
        };
        chart
            .draw_series(std::iter::once(
                EmptyElement::at(centre)
                    + PathElement::new(leader, color.stroke_width(1))
                    + Circle::new((0, 0), 10, color.filled())
                    + Circle::new((0, 0), 10, BLACK.stroke_width(1))
                    + Text::new(label, offset, ("sans-serif", 17).into_font()),
            ))
            .map_err(|e| perr(path, e))?;
    }
    root.present().map_err(|e| perr(path, e))?;
    Ok(Drawn::Written)
}

/// A label's box in pixels: left, top, right, bottom.
type LabelBox = (i32, i32, i32, i32);

/// A marker label's positions to try, relative to the marker, in order; a negative x
/// stands for "left of the marker" (the label's width is subtracted).
const LABEL_OFFSETS: [(i32, i32); 8] = [
    (13, -18),
    (13, 4),
    (13, -38),
    (13, 24),
    (-1, -18),
    (-1, 4),
    (13, -58),
    (13, 44),
];

/// A label's width in pixels: about 9 a character at 17 px sans-serif.
fn label_width(label: &str) -> i32 {
    9 * label.chars().count() as i32
}

/// Where to put `label` beside a marker at pixel `at`: the first of a few positions
/// (right of the marker above it, below it, further up or down, then left) whose box
/// meets no box in `placed`, else the first; the chosen box joins `placed`.
fn label_offset(at: (i32, i32), label: &str, placed: &mut Vec<LabelBox>) -> (i32, i32) {
    let (w, h) = (label_width(label), 18);
    let candidates = LABEL_OFFSETS.map(|(dx, dy)| if dx < 0 { (-13 - w, dy) } else { (dx, dy) });
    let boxed = |(dx, dy): (i32, i32)| (at.0 + dx, at.1 + dy, at.0 + dx + w, at.1 + dy + h);
    let meets = |a: &LabelBox, b: &LabelBox| a.0 < b.2 && b.0 < a.2 && a.1 < b.3 && b.1 < a.3;
    let chosen = candidates
        .iter()
        .copied()
        .find(|&c| placed.iter().all(|p| !meets(&boxed(c), p)))
        .unwrap_or(candidates[0]);
    placed.push(boxed(chosen));
    chosen
}

/// `room6_day.png`: three stacked panels against the minute of the day for Room 6 (zone
/// index 5): occupancy, FCU fan level 0–3 and air temperature, for "masked-dqn" if it has
/// traces, else the first algorithm in the traces; its smallest seed, its earliest day.
///
/// Occupancy and fan level hold during a step (drawn as steps ending at the step's
/// minute); the temperature is the value at the step's end.
pub fn room6_day(path: &Path, traces: &[StepTrace]) -> Result<Drawn, ReportError> {
    let algo = match traces.iter().find(|t| t.algo == "masked-dqn") {
        Some(t) => t.algo.as_str(),
        None => match traces.first() {
            Some(t) => t.algo.as_str(),
            None => return Ok(Drawn::Skipped("no step traces".into())),
        },
    };
    let of_algo = || traces.iter().filter(move |t| t.algo == algo);
    let Some(seed) = of_algo().map(|t| t.seed).min() else {
        return Ok(Drawn::Skipped("no step traces".into()));
    };
    let Some(day) = of_algo()
        .filter(|t| t.seed == seed)
        .map(|t| t.day.as_str())
        .min()
    else {
        return Ok(Drawn::Skipped("no step traces".into()));
    };
    let mut day_traces: Vec<&StepTrace> = of_algo()
        .filter(|t| t.seed == seed && t.day == day)
        .collect();
    day_traces.sort_by_key(|t| t.step);
    hvacrl_sim::plot::ensure_font();

    let ends: Vec<f64> = day_traces.iter().map(|t| f64::from(t.minute)).collect();
    let dt = match ends.as_slice() {
        [a, b, ..] if b > a => b - a,
        _ => 5.0,
    };
    let starts: Vec<f64> = (0..ends.len())
        .map(|i| if i == 0 { ends[0] - dt } else { ends[i - 1] })
        .collect();
    let steps = |v: &dyn Fn(&StepTrace) -> f64| -> Vec<(f64, f64)> {
        day_traces
            .iter()
            .enumerate()
            .flat_map(|(i, t)| [(starts[i], v(t)), (ends[i], v(t))])
            .filter(|p| p.1.is_finite())
            .collect()
    };
    let occupancy = steps(&|t| t.occupancy[ROOM6]);
    let levels = steps(&|t| f64::from(t.levels[ROOM6]));
    let temps: Vec<(f64, f64)> = day_traces
        .iter()
        .map(|t| (f64::from(t.minute), t.zone_temps_c[ROOM6]))
        .filter(|p| p.1.is_finite())
        .collect();
    let x0 = starts.first().copied().unwrap_or(540.0);
    let x1 = ends.last().copied().unwrap_or(1140.0).max(x0 + 1.0);

    let root = BitMapBackend::new(path, (1200, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(path, e))?;
    let root = root
        .titled(
            &format!("Room 6 on {day}: {algo}, seed {seed}"),
            ("sans-serif", 26),
        )
        .map_err(|e| perr(path, e))?;
    let panels = root.split_evenly((3, 1));
    let (o0, o1) = padded_range(occupancy.iter().map(|p| p.1), 0.1, 0.5, (0.0, 1.0));
    let (t0, t1) = padded_range(temps.iter().map(|p| p.1), 0.1, 0.5, (20.0, 30.0));
    /// One stacked panel: y label, y range, points, colour.
    struct Panel(&'static str, (f64, f64), Vec<(f64, f64)>, RGBColor);
    let specs = [
        Panel(
            "occupancy",
            (o0.min(0.0), o1),
            occupancy,
            RGBColor(44, 160, 44),
        ),
        Panel("fan level", (-0.2, 3.2), levels, RGBColor(31, 119, 180)),
        Panel(
            "air temperature (°C)",
            (t0, t1),
            temps,
            RGBColor(214, 39, 40),
        ),
    ];
    for (panel, Panel(name, (lo, hi), pts, color)) in panels.iter().zip(specs) {
        let mut chart = ChartBuilder::on(panel)
            .margin(10)
            .margin_right(30)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, lo..hi)
            .map_err(|e| perr(path, e))?;
        let mut mesh = chart.configure_mesh();
        mesh.x_label_formatter(&hhmm)
            .y_desc(name)
            .label_style(("sans-serif", 16));
        if name == "fan level" {
            mesh.y_labels(4).y_label_formatter(&|v| format!("{v:.0}"));
        }
        mesh.draw().map_err(|e| perr(path, e))?;
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(|e| perr(path, e))?;
    }
    root.present().map_err(|e| perr(path, e))?;
    Ok(Drawn::Written)
}

/// `loss.png` of a language-model training run: training loss per step (thin) and
/// validation loss per epoch end (dots and line), against the optimiser step.
pub fn loss_curves(
    path: &Path,
    title: &str,
    train: &[(f64, f64)],
    val: &[(f64, f64)],
) -> Result<Drawn, ReportError> {
    if train.is_empty() {
        return Ok(Drawn::Skipped("no training steps".into()));
    }
    hvacrl_sim::plot::ensure_font();
    let (x0, x1) = padded_range(train.iter().map(|p| p.0), 0.02, 1.0, (0.0, 1.0));
    let (y0, y1) = padded_range(train.iter().chain(val).map(|p| p.1), 0.05, 0.1, (0.0, 1.0));
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(path, e))?;
    let mut chart = single_panel(&root, path, title, x0.max(0.0)..x1, y0.max(0.0)..y1)?;
    chart
        .configure_mesh()
        .x_desc("optimiser step")
        .y_desc("cross-entropy (nats per token)")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| perr(path, e))?;
    let blue = PALETTE[0];
    let orange = PALETTE[1];
    chart
        .draw_series(LineSeries::new(
            train.iter().copied().filter(|p| p.1.is_finite()),
            blue.stroke_width(1),
        ))
        .map_err(|e| perr(path, e))?
        .label("training loss (per step)")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], blue.stroke_width(2)));
    if !val.is_empty() {
        chart
            .draw_series(LineSeries::new(val.iter().copied(), orange.stroke_width(3)))
            .map_err(|e| perr(path, e))?
            .label("validation loss (per epoch)")
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], orange.stroke_width(3))
            });
        chart
            .draw_series(
                val.iter()
                    .map(|&(x, y)| Circle::new((x, y), 5, orange.filled())),
            )
            .map_err(|e| perr(path, e))?;
    }
    legend(&mut chart, path, SeriesLabelPosition::UpperRight)?;
    root.present().map_err(|e| perr(path, e))?;
    Ok(Drawn::Written)
}

/// `tune_rule.png`: every thermostat of the tuned-rule grid (grey) as mean PPD against
/// kWh/day on the tuning days, the front of the best thermostat at each swept λ (joined,
/// labelled with λ), and the fixed policies.
pub fn rule_sweep(
    path: &Path,
    search: &hvacrl_learner::baselines::RuleSearch,
    rows: &[hvacrl_learner::baselines::SweepRow],
    title: &str,
) -> Result<Drawn, ReportError> {
    if search.candidates.is_empty() {
        return Ok(Drawn::Skipped("no candidates".into()));
    }
    hvacrl_sim::plot::ensure_font();
    let pt = |t: &hvacrl_learner::baselines::Totals| (t.energy_kwh, t.mean_ppd);
    let refs = [
        ("off", pt(&search.off)),
        ("high", pt(&search.high)),
        ("record", pt(&search.record)),
        ("rule", pt(&search.rule)),
    ];
    let all: Vec<(f64, f64)> = search
        .candidates
        .iter()
        .map(|c| pt(&c.totals))
        .chain(refs.iter().map(|r| r.1))
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    let (x0, x1) = padded_range(all.iter().map(|p| p.0), 0.06, 0.5, (0.0, 1.0));
    let (y0, y1) = padded_range(all.iter().map(|p| p.1), 0.06, 0.5, (0.0, 1.0));
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(path, e))?;
    let mut chart = single_panel_sized(&root, path, (title, 24), x0..x1, y0..y1)?;
    plain_mesh(
        &mut chart,
        path,
        "HVAC energy (kWh/day, fans + pump + heat pump)",
        "mean PPD (%)",
    )?;
    chart
        .draw_series(
            search
                .candidates
                .iter()
                .map(|c| Circle::new(pt(&c.totals), 3, RGBColor(150, 150, 150).mix(0.5).filled())),
        )
        .map_err(|e| perr(path, e))?;
    let front: Vec<(f64, f64)> = rows.iter().map(|r| pt(&r.tuned.totals)).collect();
    let blue = RGBColor(31, 119, 180);
    chart
        .draw_series(LineSeries::new(front.iter().copied(), blue.stroke_width(2)))
        .map_err(|e| perr(path, e))?;
    let mut labelled: Vec<(f64, f64)> = Vec::new();
    for r in rows {
        let p = pt(&r.tuned.totals);
        let fresh = !labelled.contains(&p);
        labelled.push(p);
        let color = if r.admissible {
            blue
        } else {
            RGBColor(214, 39, 40)
        };
        let label = if fresh {
            format!("λ {}", r.lambda_p)
        } else {
            String::new()
        };
        chart
            .draw_series(std::iter::once(
                EmptyElement::at(p)
                    + Circle::new((0, 0), 6, color.filled())
                    + Text::new(label, (8, 4), ("sans-serif", 14).into_font()),
            ))
            .map_err(|e| perr(path, e))?;
    }
    for (name, p) in refs {
        chart
            .draw_series(std::iter::once(
                EmptyElement::at(p)
                    + Rectangle::new([(-6, -6), (6, 6)], BLACK.filled())
                    + Text::new(name.to_string(), (10, -16), ("sans-serif", 17).into_font()),
            ))
            .map_err(|e| perr(path, e))?;
    }
    root.present().map_err(|e| perr(path, e))?;
    Ok(Drawn::Written)
}

/// A line figure of several named series over one x axis (time, steps), with optional
/// vertical markers (an event at x, labelled): `soak.png` of `hvacrl bench soak`.
pub fn time_series(
    path: &Path,
    title: &str,
    axes: (&str, &str),
    series: &[(&str, Vec<(f64, f64)>)],
    marks: &[(f64, &str)],
) -> Result<Drawn, ReportError> {
    if series.iter().all(|(_, pts)| pts.is_empty()) {
        return Ok(Drawn::Skipped("no samples".into()));
    }
    hvacrl_sim::plot::ensure_font();
    let all = || series.iter().flat_map(|(_, p)| p.iter());
    let (x0, x1) = padded_range(all().map(|p| p.0), 0.02, 1.0, (0.0, 1.0));
    let (_, y1) = padded_range(all().map(|p| p.1), 0.08, 1.0, (0.0, 1.0));
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(path, e))?;
    let mut chart = single_panel(&root, path, title, x0.max(0.0)..x1, 0.0..y1)?;
    plain_mesh(&mut chart, path, axes.0, axes.1)?;
    for (i, (name, pts)) in series.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        chart
            .draw_series(LineSeries::new(
                pts.iter().copied().filter(|p| p.1.is_finite()),
                c.stroke_width(2),
            ))
            .map_err(|e| perr(path, e))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    for &(x, label) in marks {
        let grey = RGBColor(120, 120, 120);
        chart
            .draw_series(LineSeries::new(
                vec![(x, 0.0), (x, y1)],
                grey.stroke_width(1),
            ))
            .map_err(|e| perr(path, e))?;
        chart
            .draw_series(std::iter::once(Text::new(
                label.to_string(),
                (x, y1 * 0.97),
                ("sans-serif", 14).into_font().color(&grey),
            )))
            .map_err(|e| perr(path, e))?;
    }
    legend(&mut chart, path, SeriesLabelPosition::LowerRight)?;
    root.present().map_err(|e| perr(path, e))?;
    Ok(Drawn::Written)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Labels of markers at the same spot and of nearby markers get boxes that do not
    /// overlap; a lone label takes the first position.
    #[test]
    fn labels_of_nearby_markers_do_not_overlap() {
        let mut placed = Vec::new();
        assert_eq!(
            label_offset((500, 300), "dqn (-0.31)", &mut placed),
            (13, -18)
        );
        let spots = [(500, 300), (502, 305), (498, 296), (510, 300), (500, 310)];
        for (i, at) in spots.iter().enumerate() {
            label_offset(*at, &format!("controller-{i} (0.00)"), &mut placed);
        }
        for (i, a) in placed.iter().enumerate() {
            for b in &placed[i + 1..] {
                let meets = a.0 < b.2 && b.0 < a.2 && a.1 < b.3 && b.1 < a.3;
                assert!(!meets, "{a:?} and {b:?} overlap");
            }
        }
    }
}
