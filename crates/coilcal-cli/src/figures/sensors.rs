//! Figure 5 ("fig5_opm_geometry"): the calibrated OPM geometry in three projections against the CAD.

use std::path::Path;

use anyhow::Result;
use coilcal::io::Outputs;
use plotters::prelude::*;

use super::panels::{
    diamond, draw_arrows, hist_panel, is_finite3, legend_row, mm, projection_chart, unit, Arrow2,
    HistSet, Mark,
};
use super::{
    no_data, render, titled, Area, Bins, Ctx, Drawn, Figure, BLUE_C, GREEN_C, GREY_C, H, RED_C, W,
};

/// One magnetometer channel: position (m) and sensitive axis (unit vector).
pub struct Channel3d {
    pub position: [f64; 3],
    pub axis: [f64; 3],
}

/// Data of Figure 5: the calibrated OPM geometry.
pub struct Fig5 {
    /// Channels from the joint fit (B_x and B_y channels of a sensor share the position).
    pub joint: Vec<Channel3d>,
    /// Channels fitted separately (independent positions).
    pub separate: Vec<Channel3d>,
    /// Channels of the CAD model.
    pub cad: Vec<Channel3d>,
    /// Distance per sensor between the joint fit and the CAD model after alignment (mm).
    pub cad_distance_mm: Vec<f64>,
}

/// "fig5_opm_geometry": channel positions and orientations in the x–y, x–z
/// and y–z projections (joint fit, separate fit, CAD), and the histogram of
/// the joint-fit-to-CAD distances.
pub fn fig5_sensors(tx: &mut Outputs, dir: &Path, f: &Fig5) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig5_opm_geometry", (W, H), f)
}

impl Figure for Fig5 {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, "Calibrated OPM sensor geometry", 22.0)?;
        let (legend, root) = root.split_vertically(30);
        legend_row(
            &legend,
            &[
                (Mark::Dot(BLUE_C), "joint fit"),
                (Mark::Cross(GREEN_C), "channels fitted separately"),
                (Mark::Diamond(RED_C), "CAD model"),
                (Mark::Arrow(GREY_C), "sensitive axis"),
            ],
        )?;
        let clean = |chs: &[Channel3d]| -> Vec<([f64; 3], [f64; 3])> {
            chs.iter()
                .filter(|c| is_finite3(&c.position))
                .map(|c| (mm(c.position), unit(c.axis)))
                .collect()
        };
        let joint = clean(&self.joint);
        let separate = clean(&self.separate);
        let cad = clean(&self.cad);
        let all: Vec<[f64; 3]> = joint
            .iter()
            .chain(&separate)
            .chain(&cad)
            .map(|c| c.0)
            .collect();
        let cells = root.split_evenly((2, 2));
        let projections = [(0usize, 1usize), (0, 2), (1, 2)];
        let names = ["top view (x–y)", "x–z", "y–z"];
        for (cell, (axes, name)) in cells.iter().zip(projections.iter().zip(names)) {
            let area = titled(cell, &format!("Positions and orientations, {name}"), 18.0)?;
            let mut chart = projection_chart(&area, *axes, &all)?;
            if all.is_empty() {
                no_data(&area)?;
                continue;
            }
            let p2 = |p: &[f64; 3]| (p[axes.0], p[axes.1]);
            let arrows = |set: &[([f64; 3], [f64; 3])]| -> Vec<Arrow2> {
                set.iter().map(|(p, a)| (p2(p), p2(a))).collect()
            };
            draw_arrows(
                &mut chart,
                &arrows(&cad),
                26.0,
                RED_C.mix(0.6).stroke_width(1),
            )?;
            draw_arrows(
                &mut chart,
                &arrows(&separate),
                26.0,
                GREEN_C.stroke_width(1),
            )?;
            draw_arrows(&mut chart, &arrows(&joint), 26.0, BLUE_C.stroke_width(2))?;
            chart
                .draw_series(
                    joint
                        .iter()
                        .map(|(p, _)| Circle::new(p2(p), 4, BLUE_C.filled())),
                )
                .ctx("joint positions")?;
            chart
                .draw_series(
                    separate
                        .iter()
                        .map(|(p, _)| Cross::new(p2(p), 4, GREEN_C.stroke_width(2))),
                )
                .ctx("separate positions")?;
            chart
                .draw_series(cad.iter().map(|(p, _)| {
                    EmptyElement::at(p2(p)) + PathElement::new(diamond(7), RED_C.stroke_width(2))
                }))
                .ctx("CAD positions")?;
        }
        let bins = Bins::for_values(&self.cad_distance_mm);
        hist_panel(
            &cells[3],
            Some("Joint fit vs CAD: sensor position distance"),
            "distance (mm)",
            "mm",
            bins,
            &[HistSet {
                label: "joint vs CAD",
                values: self.cad_distance_mm.clone(),
                colour: BLUE_C,
            }],
        )
    }
}
