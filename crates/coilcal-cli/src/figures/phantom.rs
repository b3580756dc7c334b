//! Figure 6 ("fig6_phantom"): the phantom dipoles localized with the calibrated and the CAD geometry.

use std::path::Path;

use anyhow::Result;
use coilcal::io::Outputs;
use plotters::prelude::*;

use super::panels::{
    diamond, draw_arrows, fmt_axis, hist_panel, is_finite3, legend_row, mm, projection_chart, unit,
    Arrow2, HistSet, Mark,
};
use super::{
    finite, font, min_max, nice_step, no_data, render, titled, Area, Bins, Ctx, Drawn, Figure,
    BLUE_C, GREY_C, H, MARGIN, RED_C, VERMILION_C, W, XLAB,
};

/// A magnetic dipole: position (m) and moment (any unit; only the direction is drawn).
pub struct Dipole3d {
    pub position: [f64; 3],
    pub moment: [f64; 3],
}

/// Data of Figure 6: dipole localization in the phantom.
pub struct Fig6 {
    /// True (phantom CAD) dipoles.
    pub truth: Vec<Dipole3d>,
    /// Dipoles localized with the calibrated sensor geometry.
    pub calibrated: Vec<Dipole3d>,
    /// Dipoles localized with the CAD sensor geometry.
    pub cad: Vec<Dipole3d>,
}

/// "fig6_phantom": top (x–y) and side (x–z) views of the true and estimated
/// dipoles (calibrated and CAD sensor geometry) coloured by position error,
/// moment directions as arrows, and the histogram of the position errors.
pub fn fig6_phantom(tx: &mut Outputs, dir: &Path, f: &Fig6) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig6_phantom", (W, H), f)
}

/// [`fig6_phantom`] as `NAME.png` and `NAME.svg`.
pub fn phantom_as(tx: &mut Outputs, dir: &Path, name: &str, f: &Fig6) -> Result<Vec<Drawn>> {
    render(tx, dir, name, (W, H), f)
}

/// Viridis colour map, `t` in [0, 1].
fn viridis(t: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * f).round().clamp(0.0, 255.0) as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

fn distance_mm(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    1e3 * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

impl Figure for Fig6 {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, "Localization of the phantom dipoles", 22.0)?;
        let (legend, root) = root.split_vertically(30);
        legend_row(
            &legend,
            &[
                (Mark::Diamond(RED_C), "true position"),
                (Mark::Dot(GREY_C), "calibrated geometry"),
                (Mark::Square(GREY_C), "CAD geometry"),
                (Mark::Arrow(BLACK), "moment (calibrated)"),
                (Mark::Arrow(RED_C), "true moment"),
            ],
        )?;
        let errors = |est: &[Dipole3d]| -> Vec<f64> {
            est.iter()
                .zip(&self.truth)
                .map(|(e, t)| distance_mm(e.position, t.position))
                .collect()
        };
        let err_cal = errors(&self.calibrated);
        let err_cad = errors(&self.cad);
        let emax = min_max(&finite(err_cal.iter().chain(&err_cad).copied()))
            .map(|(_, hi)| hi)
            .filter(|hi| *hi > 0.0)
            .unwrap_or(1.0);
        let emax = nice_step(emax / 5.0) * (emax / nice_step(emax / 5.0)).ceil();
        let colour = |e: Option<&f64>| match e {
            Some(e) if e.is_finite() => viridis(e / emax),
            _ => GREY_C,
        };
        let all: Vec<[f64; 3]> = self
            .truth
            .iter()
            .chain(&self.calibrated)
            .chain(&self.cad)
            .map(|d| mm(d.position))
            .filter(is_finite3)
            .collect();

        let (h, _) = (root.dim_in_pixel().1, ());
        let (views, bottom) = root.split_vertically(h * 3 / 5);
        let w = views.dim_in_pixel().0;
        let (views, cbar) = views.split_horizontally(w.saturating_sub(120));
        let (top_view, side_view) = views.split_horizontally(w.saturating_sub(120) / 2);
        for (area, axes, name) in [
            (&top_view, (0usize, 1usize), "Top view (x–y)"),
            (&side_view, (0, 2), "Side view (x–z)"),
        ] {
            let area = titled(area, name, 18.0)?;
            let mut chart = projection_chart(&area, axes, &all)?;
            if all.is_empty() {
                no_data(&area)?;
                continue;
            }
            let p2 = |p: [f64; 3]| {
                let p = mm(p);
                (p[axes.0], p[axes.1])
            };
            let arrows = |set: &[Dipole3d]| -> Vec<Arrow2> {
                set.iter()
                    .filter(|d| is_finite3(&d.position))
                    .map(|d| {
                        let u = unit(d.moment);
                        (p2(d.position), (u[axes.0], u[axes.1]))
                    })
                    .collect()
            };
            draw_arrows(
                &mut chart,
                &arrows(&self.truth),
                30.0,
                RED_C.stroke_width(2),
            )?;
            draw_arrows(
                &mut chart,
                &arrows(&self.calibrated),
                30.0,
                BLACK.stroke_width(2),
            )?;
            chart
                .draw_series(
                    self.truth
                        .iter()
                        .filter(|d| is_finite3(&d.position))
                        .map(|d| {
                            EmptyElement::at(p2(d.position))
                                + PathElement::new(diamond(9), RED_C.stroke_width(2))
                        }),
                )
                .ctx("true positions")?;
            chart
                .draw_series(
                    self.cad
                        .iter()
                        .enumerate()
                        .filter(|(_, d)| is_finite3(&d.position))
                        .map(|(i, d)| {
                            let c = colour(err_cad.get(i));
                            EmptyElement::at(p2(d.position))
                                + Rectangle::new([(-5, -5), (5, 5)], c.filled())
                                + Rectangle::new([(-5, -5), (5, 5)], BLACK.stroke_width(1))
                        }),
                )
                .ctx("CAD-geometry estimates")?;
            chart
                .draw_series(
                    self.calibrated
                        .iter()
                        .enumerate()
                        .filter(|(_, d)| is_finite3(&d.position))
                        .map(|(i, d)| {
                            let c = colour(err_cal.get(i));
                            EmptyElement::at(p2(d.position))
                                + Circle::new((0, 0), 6, c.filled())
                                + Circle::new((0, 0), 6, BLACK.stroke_width(1))
                        }),
                )
                .ctx("calibrated estimates")?;
        }

        // Colour bar of the position error.
        let cbar = titled(&cbar, " ", 18.0)?;
        let mut chart = ChartBuilder::on(&cbar)
            .margin(MARGIN)
            .margin_left(14)
            .margin_right(10)
            .x_label_area_size(XLAB)
            .set_label_area_size(LabelAreaPosition::Right, 62)
            .build_cartesian_2d(0.0..1.0, 0.0..emax)
            .ctx("colour bar axes")?;
        chart
            .configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_labels(6)
            .y_label_formatter(&|v| fmt_axis(*v))
            .y_desc("position error (mm)")
            .label_style(font(15.0))
            .axis_desc_style(font(16.0))
            .draw()
            .ctx("colour bar mesh")?;
        let steps = 100;
        chart
            .draw_series((0..steps).map(|i| {
                let a = emax * i as f64 / steps as f64;
                let b = emax * (i + 1) as f64 / steps as f64;
                Rectangle::new([(0.0, a), (1.0, b)], viridis((a + b) / 2.0 / emax).filled())
            }))
            .ctx("colour bar")?;

        let bins = Bins::for_values(&finite(err_cal.iter().chain(&err_cad).copied()));
        hist_panel(
            &bottom,
            Some("Dipole position errors"),
            "position error (mm)",
            "mm",
            bins,
            &[
                HistSet {
                    label: "calibrated geometry",
                    values: err_cal,
                    colour: BLUE_C,
                },
                HistSet {
                    label: "CAD geometry",
                    values: err_cad,
                    colour: VERMILION_C,
                },
            ],
        )
    }
}
