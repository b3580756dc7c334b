//! The tracking figure of the demo: one sensor's true and tracked displacement, and the array's rigid
//! head-movement trace (translation and rotation) against the true movement.

use anyhow::Result;
use plotters::prelude::*;

use super::{chart_builder, font, render, titled, value_range, Area, Ctx, Drawn, Figure, W};
use super::{BLUE_C, GREEN_C, VERMILION_C};

/// Data of the tracking figure. Every series is three components per time.
pub struct TrackFig {
    /// The sensor shown.
    pub sensor: String,
    /// Times of the true curves (s) and the true displacement of the sensor from its start (mm).
    pub truth_time: Vec<f64>,
    /// True sensor displacement (mm).
    pub truth_sensor: Vec<[f64; 3]>,
    /// True displacement of the array's centroid (mm).
    pub truth_translation: Vec<[f64; 3]>,
    /// True rotation vector (deg).
    pub truth_rotation: Vec<[f64; 3]>,
    /// Window times (s).
    pub time: Vec<f64>,
    /// Tracked sensor displacement from its calibrated position (mm).
    pub sensor_track: Vec<[f64; 3]>,
    /// Window times of the head trace (s).
    pub head_time: Vec<f64>,
    /// Tracked centroid displacement (mm).
    pub translation: Vec<[f64; 3]>,
    /// Tracked rotation vector (deg).
    pub rotation: Vec<[f64; 3]>,
    /// Subtitle (how it was tracked).
    pub title: String,
}

/// "fig7_tracking": three panels, each with x, y, z: lines the truth, dots the tracking.
pub fn track_figure(
    tx: &mut coilcal::io::Outputs,
    dir: &std::path::Path,
    f: &TrackFig,
) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig7_tracking", (W, W * 9 / 10), f)
}

const COMPONENT: [(&str, RGBColor); 3] = [("x", BLUE_C), ("y", VERMILION_C), ("z", GREEN_C)];

#[allow(clippy::too_many_arguments)]
fn panel<DB: DrawingBackend>(
    area: &Area<DB>,
    title: &str,
    unit: &str,
    tl: &[f64],
    line: &[[f64; 3]],
    tp: &[f64],
    points: &[[f64; 3]],
    legend: bool,
) -> Result<()> {
    let area = titled(area, title, 16.0)?;
    let all: Vec<f64> = line
        .iter()
        .chain(points)
        .flat_map(|p| p.iter().copied())
        .filter(|v| v.is_finite())
        .collect();
    let (lo, hi) = value_range(&all, true, 0.08);
    let times: Vec<f64> = tl
        .iter()
        .chain(tp)
        .copied()
        .filter(|t| t.is_finite())
        .collect();
    let t0 = times.iter().copied().fold(f64::INFINITY, f64::min);
    let t1 = times.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (t0, t1) = if t1 > t0 { (t0, t1) } else { (0.0, 1.0) };
    let mut chart = chart_builder(&area)
        .build_cartesian_2d(t0..t1, lo..hi)
        .ctx("track chart")?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc(unit)
        .label_style(font(14.0))
        .axis_desc_style(font(15.0))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .ctx("track mesh")?;
    for (k, (name, colour)) in COMPONENT.iter().enumerate() {
        let s = chart
            .draw_series(LineSeries::new(
                tl.iter()
                    .zip(line)
                    .filter(|(t, p)| t.is_finite() && p[k].is_finite())
                    .map(|(t, p)| (*t, p[k])),
                colour.stroke_width(2),
            ))
            .ctx("true curve")?;
        if legend {
            s.label(format!("{name} true")).legend(move |(x, y)| {
                PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(2))
            });
        }
        let s = chart
            .draw_series(
                tp.iter()
                    .zip(points)
                    .filter(|(t, p)| t.is_finite() && p[k].is_finite())
                    .map(|(t, p)| Circle::new((*t, p[k]), 2, colour.mix(0.8).filled())),
            )
            .ctx("tracked points")?;
        if legend {
            s.label(format!("{name} tracked"))
                .legend(move |(x, y)| Circle::new((x + 9, y), 3, colour.filled()));
        }
    }
    if legend {
        chart
            .configure_series_labels()
            .label_font(font(13.0))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .ctx("legend")?;
    }
    Ok(())
}

impl Figure for TrackFig {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, &self.title, 18.0)?;
        let rows = root.split_evenly((3, 1));
        panel(
            &rows[0],
            &format!(
                "sensor {}: displacement from its calibrated position",
                self.sensor
            ),
            "mm",
            &self.truth_time,
            &self.truth_sensor,
            &self.time,
            &self.sensor_track,
            true,
        )?;
        panel(
            &rows[1],
            "rigid head movement: displacement of the array's centroid",
            "mm",
            &self.truth_time,
            &self.truth_translation,
            &self.head_time,
            &self.translation,
            false,
        )?;
        panel(
            &rows[2],
            "rigid head movement: rotation vector",
            "deg",
            &self.truth_time,
            &self.truth_rotation,
            &self.head_time,
            &self.rotation,
            false,
        )
    }
}
