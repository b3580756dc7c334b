//! The sensors' lag figure of the demo: each OPM channel's measured phase lag against the drive
//! frequency, with its standard error, and the first-order response the lock-in job fitted to it.

use anyhow::Result;
use plotters::prelude::*;

use super::{chart_builder, font, render, titled, value_range, Area, Ctx, Drawn, Figure, W};
use super::{BLUE_C, GREEN_C, GREY_C, ORANGE_C, VERMILION_C};

/// One channel of the lag figure.
pub struct LagChannel {
    /// The channel's name.
    pub name: String,
    /// Per drive frequency (Hz): the measured lag −ψ and its sd (deg).
    pub phases: Vec<(f64, f64, f64)>,
    /// The fitted response (its cut-off infinite for an instant sensor: no curve drawn) with the
    /// latency the phases were read with.
    pub response: coilcal::types::FirstOrderResponse,
}

/// Data of the lag figure: every channel faint, `highlighted` of them in colour.
pub struct LagFig {
    /// The channels.
    pub channels: Vec<LagChannel>,
    /// Indices into `channels` drawn in colour, with a legend.
    pub highlighted: Vec<usize>,
    /// Subtitle.
    pub title: String,
}

/// "fig9_sensor_lag": one panel, the phase lag (deg) against the drive frequency (Hz).
pub fn lag_figure(
    tx: &mut coilcal::io::Outputs,
    dir: &std::path::Path,
    f: &LagFig,
) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig9_sensor_lag", (W, W * 6 / 10), f)
}

const COLOURS: [RGBColor; 4] = [BLUE_C, VERMILION_C, GREEN_C, ORANGE_C];

/// The fitted lag −arg H(f) = atan(f/f_c) + 2πfL (deg).
fn fitted(c: &LagChannel, f: f64) -> f64 {
    (-c.response.at(f).1).to_degrees()
}

impl Figure for LagFig {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let area = titled(root, &self.title, 17.0)?;
        let fmax = self
            .channels
            .iter()
            .flat_map(|c| c.phases.iter().map(|p| p.0))
            .filter(|f| f.is_finite())
            .fold(0.0, f64::max);
        let fmax = if fmax > 0.0 { fmax * 1.05 } else { 100.0 };
        let ys: Vec<f64> = self
            .channels
            .iter()
            .flat_map(|c| c.phases.iter().flat_map(|p| [p.1 - p.2, p.1 + p.2]))
            .filter(|v| v.is_finite())
            .collect();
        let (lo, hi) = value_range(&ys, true, 0.08);
        let mut chart = chart_builder(&area)
            .build_cartesian_2d(0.0..fmax, lo..hi)
            .ctx("lag chart")?;
        chart
            .configure_mesh()
            .x_desc("drive frequency (Hz)")
            .y_desc("phase lag −ψ (deg)")
            .label_style(font(14.0))
            .axis_desc_style(font(15.0))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .ctx("lag mesh")?;
        let curve = |c: &LagChannel| -> Vec<(f64, f64)> {
            if !c.response.lags() {
                return Vec::new();
            }
            (0..=100)
                .map(|i| {
                    let f = fmax * i as f64 / 100.0;
                    (f, fitted(c, f))
                })
                .collect()
        };
        // Every channel faint, grey.
        for (i, c) in self.channels.iter().enumerate() {
            if self.highlighted.contains(&i) {
                continue;
            }
            chart
                .draw_series(LineSeries::new(curve(c), GREY_C.mix(0.25).stroke_width(1)))
                .ctx("faint curve")?;
            chart
                .draw_series(
                    c.phases
                        .iter()
                        .filter(|p| p.1.is_finite())
                        .map(|p| Circle::new((p.0, p.1), 2, GREY_C.mix(0.35).filled())),
                )
                .ctx("faint phases")?;
        }
        for (k, &i) in self.highlighted.iter().enumerate() {
            let Some(c) = self.channels.get(i) else {
                continue;
            };
            let colour = COLOURS[k % COLOURS.len()];
            let finite: Vec<&(f64, f64, f64)> = c
                .phases
                .iter()
                .filter(|p| p.1.is_finite() && p.2.is_finite())
                .collect();
            chart
                .draw_series(finite.iter().map(|p| {
                    ErrorBar::new_vertical(p.0, p.1 - p.2, p.1, p.1 + p.2, colour.filled(), 6)
                }))
                .ctx("error bars")?;
            let label = if c.response.cutoff.is_finite() {
                format!("{}: f_c {:.0} Hz", c.name, c.response.cutoff)
            } else {
                format!("{}: instant", c.name)
            };
            chart
                .draw_series(
                    finite
                        .iter()
                        .map(|p| Circle::new((p.0, p.1), 3, colour.filled())),
                )
                .ctx("phases")?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(2))
                });
            chart
                .draw_series(LineSeries::new(curve(c), colour.stroke_width(2)))
                .ctx("fitted curve")?;
        }
        chart
            .configure_series_labels()
            .label_font(font(13.0))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .ctx("legend")?;
        Ok(())
    }
}
