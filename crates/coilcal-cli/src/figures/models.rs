//! Figure 2 ("fig2_vsh_models"): the VSH models of the coil fields.

use std::path::Path;

use anyhow::Result;
use coilcal::io::Outputs;
use plotters::prelude::*;

use super::panels::{coil_bar_panel, spectrum_panel};
use super::{render, titled, Area, Drawn, Figure, H, W};

/// Data of Figure 2: the VSH models of the coil fields.
pub struct Fig2 {
    /// Name of the coil whose spectrum is shown.
    pub coil: String,
    /// β² per coefficient k = l²−1+(m+l), l = 1..lmax, of that coil.
    pub spectrum: Vec<f64>,
    /// β² per coefficient, averaged over the coils.
    pub mean_spectrum: Vec<f64>,
    /// Highest VSH degree of the models.
    pub lmax: usize,
    /// Normalized RMS error of the VSH fit per coil, as a fraction.
    pub nrmse: Vec<(String, f64)>,
}

/// "fig2_vsh_models": VSH spectrum of one coil, the mean spectrum over the
/// coils, and the normalized RMS error of the fit per coil.
pub fn fig2_models(tx: &mut Outputs, dir: &Path, f: &Fig2) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig2_vsh_models", (W, H), f)
}

impl Figure for Fig2 {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(
            root,
            "Vector-spherical-harmonic models of the coil fields",
            22.0,
        )?;
        let (top, bottom) = root.split_vertically(root.dim_in_pixel().1 / 2);
        let (left, right) = bottom.split_horizontally(bottom.dim_in_pixel().0 * 11 / 20);
        spectrum_panel(
            &top,
            &format!("VSH spectrum of coil {}", self.coil),
            &self.spectrum,
            self.lmax,
            None,
        )?;
        let ncoils = self.nrmse.len();
        let mean_title = if ncoils == 1 {
            "Mean VSH spectrum (1 coil)".to_string()
        } else if ncoils > 0 {
            format!("Mean VSH spectrum over {ncoils} coils")
        } else {
            "Mean VSH spectrum over the coils".to_string()
        };
        spectrum_panel(&left, &mean_title, &self.mean_spectrum, self.lmax, None)?;
        let bars: Vec<(String, f64)> = self
            .nrmse
            .iter()
            .map(|(n, v)| (n.clone(), 100.0 * v))
            .collect();
        coil_bar_panel(
            &right,
            "Normalized RMS error of the fits",
            "nRMSE (%)",
            "%",
            &bars,
            Some(&self.coil),
            true,
        )
    }
}
