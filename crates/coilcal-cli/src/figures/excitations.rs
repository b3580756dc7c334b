//! Figure 3 ("fig3_excitations"): the coil currents of a homogeneous field and a gradient, and
//! the spectra of the fields they make.

use std::path::Path;

use anyhow::Result;
use coilcal::io::Outputs;
use plotters::prelude::*;

use super::panels::{coil_bar_panel, spectrum_panel};
use super::{render, titled, Area, Drawn, Figure, H, W};

/// One computed excitation: coil currents meant to produce one VSH component.
pub struct Excitation {
    /// Name of the excitation, e.g. "homogeneous B_x".
    pub name: String,
    /// Current per coil (A).
    pub currents: Vec<f64>,
    /// β² per coefficient k of the produced field.
    pub spectrum: Vec<f64>,
    /// Index k of the wanted component.
    pub wanted: usize,
}

/// Data of Figure 3: currents that produce homogeneous and gradient fields.
pub struct Fig3 {
    /// Coil names, in the order of the currents.
    pub coils: Vec<String>,
    /// Excitation of a homogeneous (l = 1) component.
    pub homogeneous: Excitation,
    /// Excitation of a first-order gradient (l = 2) component.
    pub gradient: Excitation,
    /// Highest VSH degree of the spectra.
    pub lmax: usize,
}

/// "fig3_excitations": coil currents (mA) and the resulting VSH spectrum, with
/// the wanted component marked, for the homogeneous and the gradient field.
pub fn fig3_currents(tx: &mut Outputs, dir: &Path, f: &Fig3) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig3_excitations", (W, H), f)
}

impl Figure for Fig3 {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(
            root,
            "Coil currents producing selected VSH components",
            22.0,
        )?;
        let rows = root.split_evenly((2, 1));
        for (row, ex) in rows.iter().zip([&self.homogeneous, &self.gradient]) {
            let (left, right) = row.split_horizontally(row.dim_in_pixel().0 * 9 / 20);
            let bars: Vec<(String, f64)> = ex
                .currents
                .iter()
                .enumerate()
                .map(|(i, a)| {
                    let name = self
                        .coils
                        .get(i)
                        .cloned()
                        .unwrap_or_else(|| format!("{}", i + 1));
                    (name, a * 1e3)
                })
                .collect();
            coil_bar_panel(
                &left,
                &format!("{}: coil currents", ex.name),
                "current (mA)",
                "mA",
                &bars,
                None,
                false,
            )?;
            spectrum_panel(
                &right,
                &format!("{}: spectrum of the field", ex.name),
                &ex.spectrum,
                self.lmax,
                Some(ex.wanted),
            )?;
        }
        Ok(())
    }
}
