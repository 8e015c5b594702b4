//! PNG plots of a [`Trajectory`] to set beside the paper's Figures 4-8: the boats' and the
//! leader's paths (x-y, equal aspect), tracking errors, control inputs with their limits,
//! velocity estimates against truth and the lumped-function estimate against truth.
//!
//! Drawn with plotters' bitmap backend and the embedded DejaVu Sans font (no system fonts).

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Once;

use nalgebra::Vector3;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::trajectory::Trajectory;
use super::ScenarioError;

type Vec3 = Vector3<f64>;
type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type PlotResult = Result<(), Box<dyn std::error::Error>>;

/// At most this many points per drawn line.
const MAX_POINTS: usize = 3000;
const FONT: &str = "sans-serif";

static FONT_ONCE: Once = Once::new();

/// plotters' ab_glyph backend has no fonts until one is registered; register DejaVu Sans.
fn register_font() {
    FONT_ONCE.call_once(|| {
        // The embedded font is a valid TTF; a failure would only mean no text.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

fn colour(i: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(228, 26, 28),
        RGBColor(55, 126, 184),
        RGBColor(77, 175, 74),
        RGBColor(152, 78, 163),
        RGBColor(255, 127, 0),
        RGBColor(166, 86, 40),
        RGBColor(247, 129, 191),
        RGBColor(0, 170, 170),
    ];
    C[i % C.len()]
}

/// A named line in a panel.
struct Line {
    label: String,
    colour: RGBColor,
    width: u32,
    dashed: bool,
    points: Vec<(f64, f64)>,
}

fn padded(lo: f64, hi: f64) -> Range<f64> {
    if !(lo.is_finite() && hi.is_finite()) {
        return -1.0..1.0;
    }
    let span = (hi - lo).abs();
    let pad = if span > 0.0 {
        0.05 * span
    } else {
        0.5 * lo.abs().max(1e-3)
    };
    (lo - pad)..(hi + pad)
}

fn y_range(lines: &[Line], x: &Range<f64>, extra: &[f64]) -> Range<f64> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for l in lines {
        for &(px, py) in &l.points {
            if px >= x.start && px <= x.end && py.is_finite() {
                lo = lo.min(py);
                hi = hi.max(py);
            }
        }
    }
    for &e in extra {
        lo = lo.min(e);
        hi = hi.max(e);
    }
    padded(lo, hi)
}

/// One time-series panel; `hlines` are dashed horizontal limits.
#[allow(clippy::too_many_arguments)]
fn panel(
    area: &Area,
    title: &str,
    y_desc: &str,
    x: Range<f64>,
    y: Option<Range<f64>>,
    lines: &[Line],
    hlines: &[f64],
    legend: bool,
) -> PlotResult {
    let y = y.unwrap_or_else(|| y_range(lines, &x, hlines));
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT, 20))
        .margin(8)
        .x_label_area_size(38)
        .y_label_area_size(70)
        .build_cartesian_2d(x.clone(), y.clone())?;
    chart
        .configure_mesh()
        .x_desc("t (s)")
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(WHITE.mix(0.0))
        .draw()?;
    for &h in hlines {
        chart.draw_series(DashedLineSeries::new(
            [(x.start, h), (x.end, h)],
            8,
            6,
            ShapeStyle::from(&BLACK).stroke_width(1),
        ))?;
    }
    for l in lines {
        let pts = l
            .points
            .iter()
            .copied()
            .filter(|p| p.0 >= x.start && p.0 <= x.end && p.1.is_finite());
        let style = ShapeStyle::from(&l.colour).stroke_width(l.width);
        let drawn = if l.dashed {
            chart.draw_series(DashedLineSeries::new(pts, 6, 4, style))?
        } else {
            chart.draw_series(LineSeries::new(pts, style))?
        };
        if legend {
            let c = l.colour;
            drawn.label(l.label.clone()).legend(move |(px, py)| {
                PathElement::new(
                    vec![(px, py), (px + 18, py)],
                    ShapeStyle::from(&c).stroke_width(2),
                )
            });
        }
    }
    if legend {
        chart
            .configure_series_labels()
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
    }
    Ok(())
}

fn stride(n: usize) -> usize {
    n.div_ceil(MAX_POINTS).max(1)
}

/// Points `(t, value)` of one boat's series, thinned to [`MAX_POINTS`].
fn series(traj: &Trajectory, f: impl Fn(usize) -> Option<f64>) -> Vec<(f64, f64)> {
    let s = stride(traj.samples());
    (0..traj.samples())
        .step_by(s)
        .filter_map(|k| f(k).map(|v| (traj.time_s[k], v)))
        .collect()
}

/// One thin solid line per boat, in the boat's colour, of `value(boat, sample)`.
fn boat_lines(traj: &Trajectory, value: impl Fn(usize, usize) -> Option<f64>) -> Vec<Line> {
    (0..traj.len())
        .map(|i| Line {
            label: traj.names[i].clone(),
            colour: colour(i),
            width: 1,
            dashed: false,
            points: series(traj, |k| value(i, k)),
        })
        .collect()
}

fn end_time(traj: &Trajectory) -> f64 {
    traj.time_s.last().copied().unwrap_or(1.0).max(1e-3)
}

fn draw(
    path: &Path,
    size: (u32, u32),
    body: impl FnOnce(&Area) -> PlotResult,
) -> Result<PathBuf, ScenarioError> {
    register_font();
    let result = (|| -> PlotResult {
        let root = BitMapBackend::new(path, size).into_drawing_area();
        root.fill(&WHITE)?;
        body(&root)?;
        root.present()?;
        Ok(())
    })();
    result.map_err(|e| ScenarioError::Plot {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(path.to_path_buf())
}

const AXES: [&str; 3] = ["x", "y", "psi"];

/// Draw every plot into `dir`; returns the files written.
///
/// # Errors
/// A plot cannot be drawn or written.
pub fn write_plots(traj: &Trajectory, dir: &Path) -> Result<Vec<PathBuf>, ScenarioError> {
    Ok(vec![
        draw(&dir.join("trajectories.png"), (1100, 1000), |a| {
            trajectories(traj, a)
        })?,
        draw(&dir.join("tracking_errors.png"), (1600, 1200), |a| {
            tracking_errors(traj, a)
        })?,
        draw(&dir.join("control_inputs.png"), (1600, 1200), |a| {
            control_inputs(traj, a)
        })?,
        draw(&dir.join("velocity_estimates.png"), (1600, 1200), |a| {
            estimates(
                traj,
                a,
                "velocity",
                ["u (m/s)", "v (m/s)", "r (rad/s)"],
                |s| (s.nu_hat, s.nu),
            )
        })?,
        draw(&dir.join("lumped_estimates.png"), (1600, 1200), |a| {
            estimates(
                traj,
                a,
                "lumped function f",
                ["f_u (N)", "f_v (N)", "f_r (N m)"],
                |s| (s.f_hat, s.f),
            )
        })?,
    ])
}

fn title(traj: &Trajectory) -> String {
    format!(
        "{} law, {}, network {}",
        traj.law,
        if traj.saturated {
            "saturated"
        } else {
            "unsaturated"
        },
        if traj.network { "on" } else { "off" }
    )
}

/// Figure 4: paths in the x-y plane with equal scales; formation snapshots every 50 s.
fn trajectories(traj: &Trajectory, root: &Area) -> PlotResult {
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    let mut grow = |p: &Vec3| {
        x_lo = x_lo.min(p.x);
        x_hi = x_hi.max(p.x);
        y_lo = y_lo.min(p.y);
        y_hi = y_hi.max(p.y);
    };
    traj.reference.iter().for_each(&mut grow);
    traj.boats.iter().flatten().for_each(|s| grow(&s.eta));
    // Equal aspect: measure the plotting area first, then give both axes one scale (m/pixel).
    let root = root.titled(
        &format!(
            "Trajectories ({}); dots and crosses: every 50 s",
            title(traj)
        ),
        (FONT, 22),
    )?;
    let builder = |x: Range<f64>, y: Range<f64>| {
        ChartBuilder::on(&root)
            .margin(15)
            .x_label_area_size(50)
            .y_label_area_size(70)
            .build_cartesian_2d(x, y)
    };
    let (pw, ph) = builder(0.0..1.0, 0.0..1.0)?.plotting_area().dim_in_pixel();
    let (pw, ph) = (f64::from(pw.max(1)), f64::from(ph.max(1)));
    let scale = ((x_hi - x_lo) / pw).max((y_hi - y_lo) / ph).max(1e-3) * 1.08;
    let (cx, cy) = ((x_lo + x_hi) / 2.0, (y_lo + y_hi) / 2.0);
    let x = (cx - scale * pw / 2.0)..(cx + scale * pw / 2.0);
    let y = (cy - scale * ph / 2.0)..(cy + scale * ph / 2.0);
    let mut chart = builder(x, y)?;
    chart
        .configure_mesh()
        .x_desc("x north (m)")
        .y_desc("y east (m)")
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 17))
        .draw()?;
    let s = stride(traj.samples());
    for (i, boat) in traj.boats.iter().enumerate() {
        let c = colour(i);
        chart
            .draw_series(LineSeries::new(
                boat.iter().step_by(s).map(|b| (b.eta.x, b.eta.y)),
                ShapeStyle::from(&c).stroke_width(1),
            ))?
            .label(traj.names[i].clone())
            .legend(move |(px, py)| {
                PathElement::new(
                    vec![(px, py), (px + 18, py)],
                    ShapeStyle::from(&c).stroke_width(2),
                )
            });
    }
    chart
        .draw_series(DashedLineSeries::new(
            traj.reference.iter().step_by(s).map(|r| (r.x, r.y)),
            8,
            5,
            ShapeStyle::from(&BLACK).stroke_width(2),
        ))?
        .label("leader")
        .legend(|(px, py)| {
            PathElement::new(
                vec![(px, py), (px + 18, py)],
                ShapeStyle::from(&BLACK).stroke_width(2),
            )
        });
    // Formation snapshots: boats as dots, leader as a cross, at t = 0, 50, 100, ...
    let mut next_t = 0.0;
    for (k, &t) in traj.time_s.iter().enumerate() {
        if t + 1e-9 < next_t {
            continue;
        }
        next_t += 50.0;
        for (i, boat) in traj.boats.iter().enumerate() {
            let e = boat[k].eta;
            chart.draw_series(std::iter::once(Circle::new(
                (e.x, e.y),
                4,
                colour(i).filled(),
            )))?;
        }
        let r = traj.reference[k];
        chart.draw_series(std::iter::once(Cross::new(
            (r.x, r.y),
            5,
            BLACK.stroke_width(2),
        )))?;
    }
    chart
        .configure_series_labels()
        .label_font((FONT, 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()?;
    Ok(())
}

/// Figure 5: `eta - eta_d - mu` per boat and axis; left the whole run, right from 50 s on.
fn tracking_errors(traj: &Trajectory, root: &Area) -> PlotResult {
    let root = root.titled(
        &format!("Tracking errors eta - eta_d - mu ({})", title(traj)),
        (FONT, 24),
    )?;
    let cells = root.split_evenly((3, 2));
    let end = end_time(traj);
    let units = ["e_x (m)", "e_y (m)", "e_psi (rad)"];
    for axis in 0..3 {
        let lines = boat_lines(traj, |i, k| Some(traj.tracking_error(i, k)[axis]));
        panel(
            &cells[2 * axis],
            &format!("{} error, whole run", AXES[axis]),
            units[axis],
            0.0..end,
            None,
            &lines,
            &[],
            axis == 0,
        )?;
        let from = 50.0_f64.min(end * 0.5);
        panel(
            &cells[2 * axis + 1],
            &format!("{} error, t >= {from:.0} s", AXES[axis]),
            units[axis],
            from..end,
            None,
            &lines,
            &[],
            false,
        )?;
    }
    Ok(())
}

/// Figure 6: applied forces with their limits; left the first 20 s, right the whole run.
fn control_inputs(traj: &Trajectory, root: &Area) -> PlotResult {
    let root = root.titled(
        &format!("Applied control inputs, dashed: limits ({})", title(traj)),
        (FONT, 24),
    )?;
    let cells = root.split_evenly((3, 2));
    let end = end_time(traj);
    let units = ["tau_u (N)", "tau_v (N)", "tau_r (N m)"];
    for axis in 0..3 {
        let lines = boat_lines(traj, |i, k| Some(traj.boats[i][k].tau[axis]));
        let lim = traj.tau_limit[axis];
        let hl: Vec<f64> = if traj.saturated && lim.is_finite() {
            vec![-lim, lim]
        } else {
            vec![]
        };
        let first = 20.0_f64.min(end);
        panel(
            &cells[2 * axis],
            &format!("{}, first {first:.0} s", units[axis]),
            units[axis],
            0.0..first,
            None,
            &lines,
            &hl,
            axis == 0,
        )?;
        panel(
            &cells[2 * axis + 1],
            &format!("{}, whole run", units[axis]),
            units[axis],
            0.0..end,
            None,
            &lines,
            &hl,
            false,
        )?;
    }
    Ok(())
}

/// Figures 7 and 8: left, boat 1's estimate (dashed) against truth (solid) over the run;
/// right, every boat's estimation error from 20 s on (the RMS window).
fn estimates(
    traj: &Trajectory,
    root: &Area,
    what: &str,
    units: [&str; 3],
    get: impl Fn(&super::BoatSample) -> (Vec3, Option<Vec3>),
) -> PlotResult {
    let root = root.titled(
        &format!("Estimates of the {what} ({})", title(traj)),
        (FONT, 24),
    )?;
    let cells = root.split_evenly((3, 2));
    let end = end_time(traj);
    if traj.is_empty() {
        return Ok(());
    }
    for axis in 0..3 {
        let truth = series(traj, |k| get(&traj.boats[0][k]).1.map(|v| v[axis]));
        let est = series(traj, |k| Some(get(&traj.boats[0][k]).0[axis]));
        let lines = vec![
            Line {
                label: format!("{} truth", traj.names[0]),
                colour: RGBColor(0, 0, 0),
                width: 2,
                dashed: false,
                points: truth,
            },
            Line {
                label: format!("{} estimate", traj.names[0]),
                colour: colour(0),
                width: 2,
                dashed: true,
                points: est,
            },
        ];
        // The first second holds the observer's start-up transient; scale to what follows.
        let from = 1.0_f64.min(end * 0.5);
        let y = y_range(&lines, &(from..end), &[]);
        panel(
            &cells[2 * axis],
            &format!("{}: estimate vs truth", units[axis]),
            units[axis],
            0.0..end,
            Some(y),
            &lines,
            &[],
            axis == 0,
        )?;
        let errs = boat_lines(traj, |i, k| {
            let (e, t) = get(&traj.boats[i][k]);
            t.map(|t| e[axis] - t[axis])
        });
        let from = 20.0_f64.min(end * 0.5);
        panel(
            &cells[2 * axis + 1],
            &format!("{} estimate error, t >= {from:.0} s", units[axis]),
            units[axis],
            from..end,
            None,
            &errs,
            &[],
            axis == 0,
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_padded_and_never_empty() {
        let r = padded(1.0, 1.0);
        assert!(r.start < 1.0 && r.end > 1.0);
        let r = padded(f64::INFINITY, f64::NEG_INFINITY);
        assert_eq!(r, -1.0..1.0);
        let r = padded(0.0, 10.0);
        assert!((r.start + 0.5).abs() < 1e-12 && (r.end - 10.5).abs() < 1e-12);
    }

    #[test]
    fn long_series_are_thinned_to_the_point_budget() {
        assert_eq!(stride(10), 1);
        assert_eq!(stride(MAX_POINTS), 1);
        assert_eq!(stride(40_001), 14);
        assert!(40_001_usize.div_ceil(stride(40_001)) <= MAX_POINTS);
    }
}
