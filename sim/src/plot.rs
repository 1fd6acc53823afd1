//! PNG plots with plotters (pure-Rust rendering, DejaVu Sans embedded, so no system fonts or
//! libraries are needed): the trajectory (the paper's Fig. 2(b); for the arm the end-effector
//! path in two projections with the goal sphere), the distance to the goal per iteration
//! (Fig. 2(c)), the time per iteration (Fig. 2(d)) and the latency percentile curve
//! (HdrHistogram style: latency against `1/(1 − q)` on log axes, with the paper's 20 ms line).

use std::path::Path;
use std::sync::Once;

use anyhow::{anyhow, Result};
use plotters::prelude::*;

use crate::runner::RunResult;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // The embedded font is valid TTF; if registration failed, text would simply not render.
        let _ = plotters::style::register_font(
            "sans-serif",
            plotters::style::FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("plotting failed: {e}")
}

fn bounds(vals: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let lo = vals.clone().fold(f64::INFINITY, f64::min);
    let hi = vals.fold(f64::NEG_INFINITY, f64::max);
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    (lo - pad, hi + pad)
}

/// A line plot of `y` against the iteration number, with a red vertical line at iteration
/// `mark` (1-based, the plant change of a drift run) if given.
pub fn series(
    file: &Path,
    title: &str,
    ylabel: &str,
    y: &[f64],
    log: bool,
    mark: Option<usize>,
) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(file, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let n = y.len().max(2) as f64;
    let pos = y.iter().copied().filter(|v| *v > 0.0);
    if log {
        let lo = pos.clone().fold(f64::INFINITY, f64::min).max(1e-9);
        let hi = pos.fold(0.0, f64::max).max(lo * 10.0);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 24))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(0f64..n, (lo * 0.8..hi * 1.25).log_scale())
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .y_desc(ylabel)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                y.iter()
                    .enumerate()
                    .filter(|(_, v)| **v > 0.0)
                    .map(|(i, v)| (i as f64 + 1.0, *v)),
                &BLUE,
            ))
            .map_err(err)?;
        if let Some(m) = mark {
            chart
                .draw_series(LineSeries::new(
                    [(m as f64, lo * 0.8), (m as f64, hi * 1.25)],
                    RED.stroke_width(2),
                ))
                .map_err(err)?;
        }
    } else {
        let (lo, hi) = bounds(y.iter().copied());
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 24))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(0f64..n, lo.min(0.0)..hi)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .y_desc(ylabel)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                y.iter().enumerate().map(|(i, v)| (i as f64 + 1.0, *v)),
                &BLUE,
            ))
            .map_err(err)?;
        if let Some(m) = mark {
            chart
                .draw_series(LineSeries::new(
                    [(m as f64, lo.min(0.0)), (m as f64, hi)],
                    RED.stroke_width(2),
                ))
                .map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

/// A 2-D path with its start and goal (and the goal tolerance as a circle if `radius > 0`).
#[allow(clippy::too_many_arguments)]
fn path_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    xl: &str,
    yl: &str,
    pts: &[(f64, f64)],
    goal: (f64, f64),
    radius: f64,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let all = pts.iter().copied().chain(std::iter::once(goal));
    let (x0, x1) = bounds(all.clone().map(|p| p.0));
    let (y0, y1) = bounds(all.map(|p| p.1));
    // Equal scales on both axes, so circles look like circles.
    let half = ((x1 - x0).max(y1 - y0)) / 2.0;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(cx - half..cx + half, cy - half..cy + half)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(xl)
        .y_desc(yl)
        .draw()
        .map_err(err)?;
    chart
        .draw_series(LineSeries::new(pts.iter().copied(), &BLUE))
        .map_err(err)?
        .label("path")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    if let Some(&s) = pts.first() {
        chart
            .draw_series(std::iter::once(Circle::new(s, 5, GREEN.filled())))
            .map_err(err)?
            .label("start")
            .legend(|(x, y)| Circle::new((x + 10, y), 5, GREEN.filled()));
    }
    chart
        .draw_series(std::iter::once(Cross::new(goal, 7, RED.stroke_width(2))))
        .map_err(err)?
        .label("goal")
        .legend(|(x, y)| Cross::new((x + 10, y), 5, RED));
    if radius > 0.0 {
        let ring = (0..=64).map(|k| {
            let a = k as f64 / 64.0 * std::f64::consts::TAU;
            (goal.0 + radius * a.cos(), goal.1 + radius * a.sin())
        });
        chart
            .draw_series(LineSeries::new(ring, &RED))
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    Ok(())
}

/// Lines on log-log axes, one per `(label, points)`, with markers (for scaling plots).
pub fn loglog(
    file: &Path,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(file, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let all = series
        .iter()
        .flat_map(|s| s.1.iter())
        .filter(|p| p.0 > 0.0 && p.1 > 0.0);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, 0.0f64, f64::INFINITY, 0.0f64);
    for p in all {
        x0 = x0.min(p.0);
        x1 = x1.max(p.0);
        y0 = y0.min(p.1);
        y1 = y1.max(p.1);
    }
    if !(x0.is_finite() && y0.is_finite()) {
        (x0, x1, y0, y1) = (1.0, 10.0, 1.0, 10.0);
    }
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(80)
        .build_cartesian_2d(
            (x0 / 1.5..x1 * 1.5).log_scale(),
            (y0 / 2.0..y1 * 2.0).log_scale(),
        )
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(xlabel)
        .y_desc(ylabel)
        .x_label_formatter(&|v| format!("{v:.0e}"))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()
        .map_err(err)?;
    let colours = [
        BLUE,
        RED,
        GREEN,
        MAGENTA,
        CYAN,
        BLACK,
        RGBColor(255, 140, 0),
    ];
    for (i, (label, pts)) in series.iter().enumerate() {
        if pts.is_empty() {
            continue;
        }
        let c = colours[i % colours.len()];
        chart
            .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
            .map_err(err)?
            .label(label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
        chart
            .draw_series(pts.iter().map(|p| Circle::new(*p, 4, c.filled())))
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Two panels over the same time axis (seconds): `top` on a linear axis and `bottom` on a log
/// axis, each `(axis label, points)`, with a vertical line at each of `marks` (restarts).
pub fn timeline(
    file: &Path,
    title: &str,
    top: (&str, &[(f64, f64)]),
    bottom: (&str, &[(f64, f64)]),
    marks: &[f64],
) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(file, (1000, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
    let (up, down) = root.split_vertically(330);
    let t_end = top
        .1
        .iter()
        .chain(bottom.1)
        .map(|p| p.0)
        .fold(1.0, f64::max);
    let (lo, hi) = bounds(top.1.iter().map(|p| p.1));
    let mut c = ChartBuilder::on(&up)
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..t_end, lo.min(0.0)..hi)
        .map_err(err)?;
    c.configure_mesh().y_desc(top.0).draw().map_err(err)?;
    c.draw_series(LineSeries::new(top.1.iter().copied(), &BLUE))
        .map_err(err)?;
    for &m in marks {
        c.draw_series(LineSeries::new([(m, lo.min(0.0)), (m, hi)], &RED))
            .map_err(err)?;
    }
    let pos = bottom.1.iter().map(|p| p.1).filter(|v| *v > 0.0);
    let blo = pos.clone().fold(f64::INFINITY, f64::min).clamp(1e-3, 1e9);
    let bhi = pos.fold(0.0, f64::max).max(blo * 10.0);
    let mut c = ChartBuilder::on(&down)
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..t_end, (blo * 0.8..bhi * 1.25).log_scale())
        .map_err(err)?;
    c.configure_mesh()
        .x_desc("seconds since start (red: kill -9 and restart)")
        .y_desc(bottom.0)
        .draw()
        .map_err(err)?;
    c.draw_series(LineSeries::new(
        bottom.1.iter().copied().filter(|p| p.1 > 0.0),
        &BLUE,
    ))
    .map_err(err)?;
    for &m in marks {
        c.draw_series(LineSeries::new([(m, blo), (m, bhi)], &RED))
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Latency percentile curves (HdrHistogram's percentile-distribution plot): for each
/// `(label, histogram of ns)`, latency in µs against the percentile on a `1/(1 − q)` log axis
/// (ticks 0 %, 90 %, 99 %, 99.9 %, …), log latency axis; `bound_us` draws a horizontal line
/// (the paper's 20 ms per iteration).
pub fn percentile_plot(
    file: &Path,
    title: &str,
    curves: &[(&str, &hdrhistogram::Histogram<u64>)],
    bound_us: Option<f64>,
) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(file, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    // A part that never took time (waiting for the sample in process) has no curve.
    let curves: Vec<_> = curves.iter().filter(|(_, h)| h.max() > 1).collect();
    let pts: Vec<Vec<(f64, f64)>> = curves
        .iter()
        .map(|(_, h)| {
            h.iter_quantiles(5)
                .filter(|v| v.quantile_iterated_to() < 1.0)
                .map(|v| {
                    (
                        1.0 / (1.0 - v.quantile_iterated_to()),
                        (v.value_iterated_to() as f64 / 1e3).max(0.1),
                    )
                })
                .collect()
        })
        .collect();
    let xmax = pts
        .iter()
        .flatten()
        .map(|p| p.0)
        .fold(10.0f64, f64::max)
        .min(1e7);
    let ys = pts.iter().flatten().map(|p| p.1);
    let mut ylo = ys.clone().fold(f64::INFINITY, f64::min);
    let mut yhi = ys.fold(0.0f64, f64::max);
    for (_, h) in &curves {
        yhi = yhi.max(h.max() as f64 / 1e3);
    }
    if let Some(b) = bound_us {
        yhi = yhi.max(b);
    }
    if !ylo.is_finite() {
        ylo = 1.0;
    }
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(
            (1f64..xmax * 1.5).log_scale(),
            (ylo * 0.7..yhi * 1.6).log_scale(),
        )
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("percentile")
        .y_desc("latency [µs] (parts below 0.1 µs drawn at 0.1)")
        .y_label_formatter(&|v| {
            if *v >= 1.0 {
                format!("{v:.0}")
            } else {
                format!("{v}")
            }
        })
        .x_label_formatter(&|v| {
            let q = 100.0 * (1.0 - 1.0 / v);
            if q < 0.5 {
                "0%".to_string()
            } else {
                format!("{}%", (q * 1000.0).round() / 1000.0)
            }
        })
        .draw()
        .map_err(err)?;
    let colours = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    for (i, ((label, h), p)) in curves.iter().zip(&pts).enumerate() {
        let c = colours[i % colours.len()];
        let mut p = p.clone();
        // The maximum, at the right edge.
        p.push((xmax, (h.max() as f64 / 1e3).max(0.1)));
        chart
            .draw_series(LineSeries::new(p, c.stroke_width(2)))
            .map_err(err)?
            .label(*label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
    }
    if let Some(b) = bound_us {
        chart
            .draw_series(LineSeries::new(
                vec![(1.0, b), (xmax * 1.5, b)],
                BLACK.stroke_width(1),
            ))
            .map_err(err)?
            .label("paper: 20 ms per iteration")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// The plots of a run: `trajectory.png`, `distance.png`, `time.png` (latency per
/// iteration) and `percentiles.png`.
pub fn run_plots(dir: &Path, task: &str, r: &RunResult) -> Result<()> {
    register_font();
    let states: Vec<[f64; 3]> = r.iterations.iter().map(|i| i.state).collect();
    let g = r.goal.to_array();
    let file = dir.join("trajectory.png");
    if task == "mecanum" {
        let root = BitMapBackend::new(&file, (700, 700)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let pts: Vec<(f64, f64)> = states.iter().map(|s| (s[0], s[1])).collect();
        path_panel(
            &root,
            "mecanum robot: path on the plane",
            "x [m]",
            "y [m]",
            &pts,
            (g[0], g[1]),
            0.05,
        )?;
        root.present().map_err(err)?;
    } else {
        let root = BitMapBackend::new(&file, (1200, 600)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (left, right) = root.split_horizontally(600);
        let xy: Vec<(f64, f64)> = states.iter().map(|s| (s[0], s[1])).collect();
        let xz: Vec<(f64, f64)> = states.iter().map(|s| (s[0], s[2])).collect();
        path_panel(
            &left,
            "end effector, top view",
            "x [m]",
            "y [m]",
            &xy,
            (g[0], g[1]),
            0.02,
        )?;
        path_panel(
            &right,
            "end effector, side view",
            "x [m]",
            "z [m]",
            &xz,
            (g[0], g[2]),
            0.02,
        )?;
        root.present().map_err(err)?;
    }
    let dist: Vec<f64> = r.iterations.iter().map(|i| i.distance).collect();
    // The plant change, if any, is the red line (1-based like the x axis).
    let mark = r.after_change.map(|c| c.at + 1);
    series(
        &dir.join("distance.png"),
        if mark.is_some() {
            "distance to goal (red: the plant change)"
        } else {
            "distance to goal"
        },
        "distance",
        &dist,
        true,
        mark,
    )?;
    let time: Vec<f64> = r.iterations.iter().map(|i| i.total_us).collect();
    series(
        &dir.join("time.png"),
        "time per iteration (sample taken to control applied)",
        "µs",
        &time,
        false,
        mark,
    )?;
    percentile_plot(
        &dir.join("percentiles.png"),
        &format!("{task}: iteration latency percentiles"),
        &[
            ("iteration", &r.latency),
            ("learn", &r.parts.learn),
            ("wait for learned", &r.parts.wait),
            ("jacobian", &r.parts.jacobian),
            ("control", &r.parts.control),
        ],
        Some(20_000.0),
    )?;
    Ok(())
}
