//! Figure 4 ("fig4_fluxgate_stages"): error histograms per estimation stage, also drawn for any set
//! of calibrations (`error_histograms`).

use std::path::Path;

use anyhow::Result;
use coilcal::io::Outputs;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::panels::{hist_panel, HistSet};
use super::{bold, font, render, titled, Area, Bins, Ctx, Drawn, Figure, H, SET_COLOURS, W};

/// Errors of the fluxgate parameters after one estimation stage (Figure 4).
pub struct StageErrors {
    /// Name of the stage, e.g. "initial", "first iteration", "final".
    pub stage: String,
    /// Gain error per channel (%).
    pub gain_pct: Vec<f64>,
    /// Orientation error per channel (degrees).
    pub angle_deg: Vec<f64>,
    /// Position error per channel (mm).
    pub position_mm: Vec<f64>,
}

/// "fig4_fluxgate_stages": histograms of gain (%), orientation (°) and
/// position (mm) errors, one column per estimation stage, dashed line at the mean.
pub fn fig4_stages(tx: &mut Outputs, dir: &Path, stages: &[StageErrors]) -> Result<Vec<Drawn>> {
    let width = W.max(320 * stages.len() as u32 + 80);
    render(
        tx,
        dir,
        "fig4_fluxgate_stages",
        (width, H),
        &Fig4(stages, "Fluxgate calibration errors per estimation stage"),
    )
}

/// The histograms of [`fig4_stages`] for any set of calibrations (one column each), as `NAME.png` and
/// `NAME.svg` under `title`.
pub fn error_histograms(
    tx: &mut Outputs,
    dir: &Path,
    name: &str,
    title: &str,
    stages: &[StageErrors],
) -> Result<Vec<Drawn>> {
    let width = W.max(320 * stages.len() as u32 + 80);
    render(tx, dir, name, (width, H), &Fig4(stages, title))
}

struct Fig4<'a>(&'a [StageErrors], &'a str);

impl Figure for Fig4<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, self.1, 22.0)?;
        let stages = self.0;
        if stages.is_empty() {
            root.draw(&Text::new(
                "no stages",
                (
                    root.dim_in_pixel().0 as i32 / 2,
                    root.dim_in_pixel().1 as i32 / 2,
                ),
                font(20.0).pos(Pos::new(HPos::Center, VPos::Center)),
            ))
            .ctx("no-data note")?;
            return Ok(());
        }
        type Pick = fn(&StageErrors) -> &Vec<f64>;
        let rows: [(&str, &str, Pick); 3] = [
            ("gain error (%)", "%", |s| &s.gain_pct),
            ("orientation error (°)", "°", |s| &s.angle_deg),
            ("position error (mm)", "mm", |s| &s.position_mm),
        ];
        let (header, grid) = root.split_vertically(30);
        let columns = header.split_evenly((1, stages.len()));
        for (col, stage) in columns.iter().zip(stages) {
            let (w, h) = col.dim_in_pixel();
            col.draw(&Text::new(
                stage.stage.clone(),
                (w as i32 / 2, h as i32 / 2),
                bold(18.0).pos(Pos::new(HPos::Center, VPos::Center)),
            ))
            .ctx("stage title")?;
        }
        let cells = grid.split_evenly((3, stages.len()));
        for (r, (xlabel, unit, pick)) in rows.iter().enumerate() {
            let all: Vec<f64> = stages
                .iter()
                .flat_map(|s| pick(s).iter().copied())
                .collect();
            let bins = Bins::for_values(&all);
            for (c, stage) in stages.iter().enumerate() {
                hist_panel(
                    &cells[r * stages.len() + c],
                    None,
                    xlabel,
                    unit,
                    bins,
                    &[HistSet {
                        label: &stage.stage,
                        values: pick(stage).clone(),
                        colour: SET_COLOURS[r % SET_COLOURS.len()],
                    }],
                )?;
            }
        }
        Ok(())
    }
}
