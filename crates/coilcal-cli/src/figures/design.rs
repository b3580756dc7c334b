//! The figure of `coilcal design`: the predicted position sd over the volume, in three orthogonal
//! views (slices through the model origin for a grid, projections for a channel table).

use std::path::{Path, PathBuf};

use anyhow::Result;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::panels::{mm, projection_chart};
use super::{font, render, titled, Area, Ctx, Figure, GREY_C, W};

/// Data of the design figure.
pub struct DesignMap {
    /// Sensor positions (m) and their predicted sd_pos (m; infinite when unidentifiable).
    pub points: Vec<([f64; 3], f64)>,
    /// For a grid: the centre (m) and half the spacing (m); each view then shows the slice through
    /// the centre. `None`: each view projects every point.
    pub slice: Option<([f64; 3], f64)>,
    /// Title line (what was predicted).
    pub title: String,
}

/// "NAME": predicted sd_pos (colour, log scale) in the x–y, x–z and y–z views, unidentifiable points as
/// grey crosses, and the colour scale.
pub fn design_map(
    tx: &mut coilcal::io::Outputs,
    dir: &Path,
    name: &str,
    f: &DesignMap,
) -> Result<Vec<PathBuf>> {
    Ok(render(tx, dir, name, (W, W * 7 / 10), f)?
        .into_iter()
        .map(|d| d.path)
        .collect())
}

impl DesignMap {
    /// The points shown in the view that drops axis `drop`, with their values.
    fn view(&self, drop: usize) -> Vec<([f64; 3], f64)> {
        self.points
            .iter()
            .filter(|(p, _)| p.iter().all(|v| v.is_finite()))
            .filter(|(p, _)| match self.slice {
                Some((c, half)) => (p[drop] - c[drop]).abs() <= half * 1.0001,
                None => true,
            })
            .map(|(p, v)| (mm(*p), *v))
            .collect()
    }
}

impl Figure for DesignMap {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, &self.title, 20.0)?;
        let finite: Vec<f64> = self
            .points
            .iter()
            .map(|p| p.1)
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = finite.iter().copied().fold(0.0, f64::max);
        let (lo, hi) = if finite.is_empty() {
            (1e-6, 1e-5)
        } else if hi <= lo * 1.0001 {
            (lo / 1.5, hi * 1.5)
        } else {
            (lo, hi)
        };
        let colour = |v: f64| -> RGBColor {
            let t = ((v.ln() - lo.ln()) / (hi.ln() - lo.ln())).clamp(0.0, 1.0);
            viridis(t)
        };
        let cells = root.split_evenly((2, 2));
        let views = [((0usize, 1usize), 2usize), ((0, 2), 1), ((1, 2), 0)];
        let axis = ["x", "y", "z"];
        for (cell, &((a, b), drop)) in cells.iter().zip(&views) {
            let what = match self.slice {
                Some((c, _)) => format!(
                    "{}–{} slice at {} = {:.1} mm",
                    axis[a],
                    axis[b],
                    axis[drop],
                    c[drop] * 1e3
                ),
                None => format!("{}–{} projection", axis[a], axis[b]),
            };
            let area = titled(cell, &what, 16.0)?;
            let pts = self.view(drop);
            let all: Vec<[f64; 3]> = pts.iter().map(|p| p.0).collect();
            let mut chart = projection_chart(&area, (a, b), &all)?;
            let size = if pts.len() > 300 { 3 } else { 5 };
            // Largest values last, so that the worst points stay visible in a projection.
            let mut order: Vec<usize> = (0..pts.len()).collect();
            order.sort_by(|&i, &j| pts[i].1.total_cmp(&pts[j].1));
            chart
                .draw_series(order.iter().filter(|&&i| pts[i].1.is_finite()).map(|&i| {
                    let (p, v) = pts[i];
                    Circle::new((p[a], p[b]), size, colour(v).filled())
                }))
                .ctx("sd points")?;
            chart
                .draw_series(
                    pts.iter()
                        .filter(|p| !p.1.is_finite())
                        .map(|(p, _)| Cross::new((p[a], p[b]), 4, GREY_C.stroke_width(2))),
                )
                .ctx("unidentifiable points")?;
        }
        // The colour scale in the fourth cell.
        let bar = &cells[3];
        let (w, h) = bar.dim_in_pixel();
        let (x0, x1) = (w as i32 / 6, w as i32 * 5 / 6);
        let (y0, y1) = (h as i32 / 2 - 14, h as i32 / 2 + 14);
        let steps = 100;
        for s in 0..steps {
            let t = s as f64 / (steps - 1) as f64;
            let v = (lo.ln() + t * (hi.ln() - lo.ln())).exp();
            let xa = x0 + (x1 - x0) * s / steps;
            let xb = x0 + (x1 - x0) * (s + 1) / steps;
            bar.draw(&Rectangle::new([(xa, y0), (xb, y1)], colour(v).filled()))
                .ctx("colour bar")?;
        }
        let label = |text: String, x: i32, anchor: HPos| {
            bar.draw(&Text::new(
                text,
                (x, y1 + 8),
                font(15.0).pos(Pos::new(anchor, VPos::Top)),
            ))
            .ctx("colour bar label")
        };
        label(length(lo), x0, HPos::Left)?;
        label(length(hi), x1, HPos::Right)?;
        bar.draw(&Text::new(
            "predicted sd_pos (RMS per axis, log scale); × unidentifiable",
            ((x0 + x1) / 2, y0 - 10),
            font(16.0).pos(Pos::new(HPos::Center, VPos::Bottom)),
        ))
        .ctx("colour bar title")?;
        Ok(())
    }
}

/// The viridis colour map at t in 0..1, interpolated between five of its anchor colours.
fn viridis(t: f64) -> RGBColor {
    const ANCHORS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let x = t.clamp(0.0, 1.0) * 4.0;
    let i = (x.floor() as usize).min(3);
    let f = x - i as f64;
    let (a, b) = (ANCHORS[i], ANCHORS[i + 1]);
    let mix = |u: f64, v: f64| (u + (v - u) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// A length (m) for the colour scale, in µm below 0.1 mm, with three significant digits.
fn length(x: f64) -> String {
    let (v, unit) = if x < 1e-4 {
        (x * 1e6, "µm")
    } else {
        (x * 1e3, "mm")
    };
    let digits = (2 - v.abs().log10().floor() as i32).clamp(0, 6) as usize;
    format!("{v:.digits$} {unit}")
}
