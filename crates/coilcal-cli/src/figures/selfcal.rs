//! The self-calibration figure of the demo (`demo --self-calibrate`): RMS position, axis and gain
//! errors of the non-reference channels against the truth, versus the number of reference channels,
//! for the array self-calibration and for the mapping-based calibration of the same channels.

use anyhow::Result;
use plotters::prelude::*;

use super::{chart_builder, font, render, titled, value_range, Area, Ctx, Drawn, Figure, W};
use super::{BLUE_C, VERMILION_C};

/// Data of the self-calibration figure: per number of references, [position mm, angle deg, gain %].
pub struct SelfCalFig {
    /// Numbers of reference channels.
    pub references: Vec<f64>,
    /// Errors of the mapping-based calibration over the same channels.
    pub mapping: Vec<[f64; 3]>,
    /// Errors of the self-calibration (NaN where it was refused).
    pub selfcal: Vec<[f64; 3]>,
    /// Subtitle.
    pub title: String,
}

/// "fig8_selfcal": three panels side by side.
pub fn selfcal_figure(
    tx: &mut coilcal::io::Outputs,
    dir: &std::path::Path,
    f: &SelfCalFig,
) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig8_selfcal", (W, W * 4 / 10), f)
}

impl Figure for SelfCalFig {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, &self.title, 18.0)?;
        let cols = root.split_evenly((1, 3));
        let names = [
            "RMS position error (mm)",
            "RMS axis error (deg)",
            "RMS gain error (%)",
        ];
        for (k, area) in cols.iter().enumerate() {
            let area = titled(area, names[k], 15.0)?;
            let ys: Vec<f64> = self
                .mapping
                .iter()
                .chain(&self.selfcal)
                .map(|v| v[k])
                .filter(|v| v.is_finite())
                .collect();
            let (_, hi) = value_range(&ys, true, 0.1);
            let x0 = self
                .references
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min);
            let x1 = self.references.iter().copied().fold(0.0, f64::max);
            let (x0, x1) = if x1 > x0 {
                (x0 - 1.0, x1 + 1.0)
            } else {
                (0.0, x1 + 1.0)
            };
            let mut chart = chart_builder(&area)
                .build_cartesian_2d(x0..x1, 0.0..hi.max(1e-9))
                .ctx("selfcal chart")?;
            chart
                .configure_mesh()
                .x_desc("reference channels")
                .x_label_formatter(&|x| format!("{x:.0}"))
                .label_style(font(13.0))
                .axis_desc_style(font(14.0))
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .ctx("selfcal mesh")?;
            for (series, colour, label) in [
                (&self.mapping, BLUE_C, "mapping-based"),
                (&self.selfcal, VERMILION_C, "self-calibration"),
            ] {
                let pts: Vec<(f64, f64)> = self
                    .references
                    .iter()
                    .zip(series.iter())
                    .filter(|(_, v)| v[k].is_finite())
                    .map(|(x, v)| (*x, v[k]))
                    .collect();
                chart
                    .draw_series(pts.iter().map(|p| Circle::new(*p, 4, colour.filled())))
                    .ctx("selfcal points")?;
                let s = chart
                    .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
                    .ctx("selfcal line")?;
                if k == 0 {
                    s.label(label).legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(2))
                    });
                }
            }
            if k == 0 {
                chart
                    .configure_series_labels()
                    .label_font(font(13.0))
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK.mix(0.3))
                    .position(SeriesLabelPosition::UpperRight)
                    .draw()
                    .ctx("legend")?;
            }
        }
        Ok(())
    }
}
