//! Steps 7 and 8 of the paper's demo: its figures, and its tables, printed and in report.html.

use std::path::PathBuf;

use anyhow::{Context, Result};
use coilcal::calibrate::ChannelResult;
use coilcal::compare::Comparison;
use coilcal::vsh;

use super::{Demo, Drives, Fluxgate, Models, Opm, Phantom, Progress};
use crate::demo::{selfcal, track, usable};
use crate::figures::{self, Channel3d, Dipole3d, Drawn, StageErrors};
use crate::html::{self, ReportTable};
use crate::report::table;

impl Demo<'_> {
    /// Step 7, the models' figures: fig2 (the coil models) and fig3 (the excitations' currents).
    pub(super) fn model_figures(
        &mut self,
        models: &Models,
        drives: &Drives,
    ) -> Result<Vec<(Drawn, String)>> {
        let tx = &mut self.tx;
        let out = self.args.output;
        let Models { model, fit, .. } = models;
        let Drives {
            design, peak_fg, ..
        } = drives;
        let mut figs: Vec<(figures::Drawn, String)> = Vec::new();
        let radius = model.reference_radius;
        let spectra: Vec<Vec<f64>> = (0..model.coils.len())
            .map(|c| ball_spectrum(model.coefficients.column(c).as_slice(), radius))
            .collect();
        let mean: Vec<f64> = (0..spectra[0].len())
            .map(|k| {
                spectra
                    .iter()
                    .map(|s| s[k] / s.iter().sum::<f64>())
                    .sum::<f64>()
                    / spectra.len() as f64
            })
            .collect();
        let f2 = figures::fig2_models(
            tx,
            out,
            &figures::Fig2 {
                coil: model.coils[0].clone(),
                spectrum: spectra[0].clone(),
                mean_spectrum: mean,
                lmax: model.lmax(),
                nrmse: model
                    .coils
                    .iter()
                    .cloned()
                    .zip(fit.nrmse.iter().copied())
                    .collect(),
            },
        )?;
        figs.push((f2[1].clone(), format!("VSH models of the {} coils from {} fluxgate readings: field energy per component in the mapped ball for {} and averaged over the coils, and the normalized RMS error of every fit (paper Fig. 2).", model.coils.len(), fit.points, model.coils[0])));
        let pick = |name: &str| -> Result<figures::Excitation> {
            let d = design
                .designs
                .iter()
                .find(|d| d.name == name)
                .context("designed excitation")?;
            Ok(figures::Excitation {
                name: d.name.clone(),
                currents: d.currents.clone(),
                spectrum: ball_spectrum(model.coefficients_for(&d.currents).as_slice(), radius),
                wanted: vsh::index(d.l, d.m),
            })
        };
        let f3p = figures::fig3_currents(
            tx,
            out,
            &figures::Fig3 {
                coils: model.coils.clone(),
                homogeneous: pick("vsh_l1_m0")?,
                gradient: pick("vsh_l2_m2")?,
                lmax: model.lmax(),
            },
        )?;
        figs.push((f3p[1].clone(), format!("Coil currents (Eq. 7) for a homogeneous field and a transverse gradient at {:.1} nT peak, and the spectra of the fields they make (paper Fig. 3).", peak_fg * 1e9)));
        Ok(figs)
    }

    /// Step 7, the calibrations' figures: fig4 (the fluxgate's stages), fig5 (the OPM geometry) and
    /// fig6 (the phantom).
    pub(super) fn calibration_figures(
        &mut self,
        fluxgate: &Fluxgate,
        opm: &Opm,
        phantom: &Phantom,
    ) -> Result<Vec<(Drawn, String)>> {
        let (lab, tx) = (&self.lab, &mut self.tx);
        let out = self.args.output;
        let stage_cmp = &fluxgate.stage_cmp;
        let Opm {
            joint, sep, vs_cad, ..
        } = opm;
        let Phantom {
            dip_cal, dip_cad, ..
        } = phantom;
        let mut figs: Vec<(Drawn, String)> = Vec::new();
        let f4 = figures::fig4_stages(
            tx,
            out,
            &stage_cmp
                .iter()
                .map(|(n, c)| stage_errors(n, c))
                .collect::<Vec<_>>(),
        )?;
        figs.push((f4[1].clone(), format!("Fluxgate validation: gain, orientation and position errors of the {} channels against the truth after each stage of the paper's pipeline (Eqs. 5-6, fine-tuning on the designed fields, single coils last; paper Fig. 4).", lab.fluxgate.len())));
        let ch3 = |results: &[ChannelResult]| -> Vec<Channel3d> {
            results
                .iter()
                .filter(|r| usable(r))
                .map(|r| Channel3d {
                    position: to3(&vs_cad.transform.apply(&r.position)),
                    axis: to3(&vs_cad.transform.rotate(&r.axis())),
                })
                .collect()
        };
        let f5 = figures::fig5_sensors(
            tx,
            out,
            &figures::Fig5 {
                joint: ch3(&joint.results),
                separate: ch3(&sep.results),
                cad: lab
                    .opm_cad
                    .iter()
                    .filter_map(|c| {
                        Some(Channel3d {
                            position: to3(&c.nominal_position?),
                            axis: to3(&c.nominal_axis?),
                        })
                    })
                    .collect(),
                cad_distance_mm: vs_cad
                    .errors
                    .iter()
                    .step_by(2)
                    .map(|e| e.position * 1e3)
                    .collect(),
            },
        )?;
        figs.push((f5[1].clone(), "OPM geometry: calibrated by the paper's pipeline (single coils last; joint and separate fits, aligned rigidly to the CAD) against the CAD model, and the distances between the joint positions and the CAD (paper Fig. 5).".to_string()));
        let d3 = |rows: &[coilcal::types::DipoleRow]| -> Vec<Dipole3d> {
            rows.iter()
                .map(|d| Dipole3d {
                    position: to3(&d.position),
                    moment: to3(&d.moment),
                })
                .collect()
        };
        let f6 = figures::fig6_phantom(
            tx,
            out,
            &figures::Fig6 {
                truth: lab
                    .phantom
                    .iter()
                    .map(|p| Dipole3d {
                        position: to3(&p.position),
                        moment: to3(&p.moment),
                    })
                    .collect(),
                calibrated: d3(dip_cal),
                cad: d3(dip_cad),
            },
        )?;
        figs.push((f6[1].clone(), "Phantom: the nine dipoles localized with the calibrated geometry (the paper's pipeline, joint) and with the CAD geometry, against their true positions (paper Fig. 6).".to_string()));
        Ok(figs)
    }

    /// Step 7, the figures beyond the paper: fig7 (tracking the moving array through the sensors'
    /// frequency responses), with --self-calibrate fig8 (self-calibration), and fig9 (the sensors'
    /// lag against the drive frequency, with their fitted responses).
    pub(super) fn tracking_figures(
        &mut self,
        models: &Models,
        drives: &Drives,
        opm: &Opm,
        progress: &Progress,
    ) -> Result<Vec<(Drawn, String)>> {
        let (args, lab, tx) = (self.args, &self.lab, &mut self.tx);
        let out = args.output;
        let model = &models.model;
        let Opm {
            opm_resp, joint, ..
        } = opm;
        let mut figs: Vec<(Drawn, String)> = Vec::new();
        // The sensors' frequency responses, from the stationary multiplexed recording's lock-in:
        // the tracking reads its windows through them, and the lag figure draws them.
        let dynamics = track::sensor_responses(lab, self.config.recording.line_frequency)?;
        self.warnings.extend(
            dynamics
                .warnings
                .iter()
                .map(|w| format!("multiplexed: {w}")),
        );
        let sensors = dynamics.sensor_responses();
        let (f7, caption, _, _) = track::tracking(tx, out, lab, model, &joint.results, &sensors)?;
        figs.push((
            f7,
            format!(
                "{caption} The calibration is the paper's pipeline's (joint, single coils last)."
            ),
        ));
        if args.self_calibrate {
            progress.step("self-calibrating the OPM array");
            let array = selfcal::Array {
                responses: opm_resp,
                excitations: &drives.exc_opm,
                channels: &lab.opm_cad,
            };
            let (f8, caption) = selfcal::figure(tx, out, &lab.opm, model, &array, &joint.results)?;
            figs.push((
                f8,
                format!("{caption} The mapping-based calibration is the paper's pipeline's (joint, single coils last)."),
            ));
        }
        figs.push(track::lag_figure(tx, out, &dynamics)?);
        Ok(figs)
    }

    /// The tables and the notes on the excitations left out, on the terminal.
    pub(super) fn print(
        &self,
        models: &Models,
        tables: &Tables,
        summary: &ReportTable,
        fluxgate: &Fluxgate,
        opm: &Opm,
        phantom: &Phantom,
    ) {
        let (args, config) = (self.args, &self.config);
        let refinement = &models.refinement;
        let Tables {
            stage_table,
            coil_table,
            exc_table,
        } = tables;
        let fluxgate_recordings = &fluxgate.fluxgate_recordings;
        let (opm_recordings, joint) = (&opm.opm_recordings, &opm.joint);
        let phantom_recordings = &phantom.phantom_recordings;
        crate::out!(
            "coilcal demo: the paper's experiment on the simulated lab (preset {:?}, seed {}, placement refinement {})",
            args.preset,
            config.seed,
            match (args.refine_placements, args.refine_sensor) {
                (true, true) => "on, with the fluxgate's elements",
                (true, false) => "on",
                _ => "off",
            }
        );
        for t in refinement
            .iter()
            .chain([coil_table, exc_table, stage_table, summary])
        {
            crate::out!("\n{}:", t.title);
            table(&t.header, &t.rows);
        }
        crate::out!(
            "\nFluxgate, OPM and phantom responses by lock-in of {} raw recordings ({} Hz, white and 1/f noise, \
             mains, offsets, drift), written to dataset/recordings",
            fluxgate_recordings.len() + opm_recordings.len() + phantom_recordings.len(),
            config.recording.sampling_frequency
        );
        if !joint.excluded.is_empty() {
            crate::out!(
                "excitations excluded as broken: {:?}",
                joint.excluded.iter().map(|x| &x.name).collect::<Vec<_>>()
            );
        }
        if !joint.inconsistent.is_empty() {
            // As `coilcal calibrate` warns: a designed excitation whose responses are not what its
            // single coils predict (the drives' drift, or a DAC step against small OPM currents).
            crate::out!(
                "OPM designed excitations left out, not what their single coils predict (response ratio): {}",
                joint
                    .inconsistent
                    .iter()
                    .map(|x| format!("{} {:.3}", x.name, x.ratio))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        // The lock-in job's warnings, as `coilcal lockin` gives them.
        for w in &self.warnings {
            crate::out!("lock-in: {w}");
        }
    }

    /// report.html: the introduction, the tables and the figures; returns its path.
    pub(super) fn write_report(
        &mut self,
        models: Models,
        tables: Tables,
        summary: ReportTable,
        figs: Vec<(Drawn, String)>,
    ) -> Result<PathBuf> {
        let (lab, tx) = (&self.lab, &mut self.tx);
        let out = self.args.output;
        let Models {
            model,
            fit,
            refinement,
            ..
        } = models;
        let Tables {
            stage_table,
            coil_table,
            exc_table,
        } = tables;
        let intro = format!(
            "coilcal ran the experiment of Iivanainen et al. (Sensors 2022) on a simulated lab: {} working coils in a cylindrical \
             shield mapped by a triaxial fluxgate at {} readings, VSH models to lmax {}, homogeneous and gradient excitations by \
             Eq. 7, the fluxgate validated at {} channels, {} OPM channels calibrated, and {} phantom dipoles localized.\n\n\
             Everything here can be rerun command by command on the dataset written beside this page.",
            model.coils.len(),
            fit.points,
            model.lmax(),
            lab.fluxgate.len(),
            lab.opm.len(),
            lab.phantom.len()
        );
        let report = out.join("report.html");
        html::write_report(
            tx,
            &report,
            "coilcal demo",
            &intro,
            &[summary, stage_table, coil_table, exc_table]
                .into_iter()
                .chain(refinement)
                .collect::<Vec<_>>(),
            &figs,
        )?;
        Ok(report)
    }
}

/// The tables of the report besides the summary.
pub(super) struct Tables {
    stage_table: ReportTable,
    coil_table: ReportTable,
    exc_table: ReportTable,
}

impl Tables {
    pub(super) fn new(models: &Models, drives: &Drives, fluxgate: &Fluxgate) -> Self {
        Tables {
            stage_table: stage_table(fluxgate),
            coil_table: coil_table(models),
            exc_table: exc_table(drives),
        }
    }
}

/// The summary: the paper's results beside the simulation's.
pub(super) fn summary_table(fluxgate: &Fluxgate, opm: &Opm, phantom: &Phantom) -> ReportTable {
    let mut rows = fluxgate_rows(fluxgate);
    rows.extend(opm_rows(opm));
    rows.extend(phantom_rows(phantom));
    ReportTable {
        title: "The paper's results beside the simulation (rows with a paper value: the paper's pipeline, single coils last)".into(),
        header: ["quantity", "paper", "simulated"]
            .map(String::from)
            .to_vec(),
        rows,
    }
}

/// The summary's fluxgate rows: relative to the probe's geometry (the paper's), against the truth and
/// the nominal placements.
fn fluxgate_rows(fluxgate: &Fluxgate) -> Vec<Vec<String>> {
    let Fluxgate {
        stage_cmp,
        fg_nominal,
        fg_relative,
        ..
    } = fluxgate;
    let final_fg = &stage_cmp[2].1;
    vec![
        vec![
            "fluxgate RMS position error, relative: each placement's 3 channels aligned to the probe's known geometry (mm)".into(),
            "1.0".into(),
            f3(fg_relative.position().rms * 1e3),
        ],
        vec![
            "fluxgate RMS orientation error, relative, as above (deg)".into(),
            "0.2".into(),
            f3(fg_relative.angle().rms.to_degrees()),
        ],
        vec![
            "fluxgate RMS gain error against the nominal gain (%)".into(),
            "0.8".into(),
            f3(fg_relative.gain().rms * 100.0),
        ],
        vec![
            "fluxgate RMS position error (mm), against the truth".into(),
            "n/a".into(),
            f3(final_fg.position().rms * 1e3),
        ],
        vec![
            "fluxgate RMS orientation / gain error against the truth (deg / %)".into(),
            "n/a".into(),
            format!(
                "{:.3} / {:.3}",
                final_fg.angle().rms.to_degrees(),
                final_fg.gain().rms * 100.0
            ),
        ],
        vec![
            "fluxgate RMS position / orientation error against the nominal placements, all rigidly aligned as one (mm / deg)".into(),
            "n/a".into(),
            format!(
                "{:.3} / {:.3}",
                fg_nominal.position().rms * 1e3,
                fg_nominal.angle().rms.to_degrees()
            ),
        ],
    ]
}

/// The summary's OPM rows: the paper's pipeline and coilcal's fits against the CAD and the truth,
/// joint against separate.
fn opm_rows(opm: &Opm) -> Vec<Vec<String>> {
    let Opm {
        tilted_truth,
        tilted_ok,
        tilted_n,
        vs_cad,
        default_cad,
        default_truth,
        default_ok,
        versus,
        cad_truth,
        ..
    } = opm;
    vec![
        vec![
            "OPM vs CAD mean distance (mm), the paper's pipeline (joint; single coils last)".into(),
            "2.8".into(),
            f3(vs_cad.position().mean * 1e3),
        ],
        versus.row_joint(),
        vec![
            "OPM vs CAD mean distance (mm), coilcal's default fit (joint)".into(),
            "n/a".into(),
            f3(default_cad.position().mean * 1e3),
        ],
        vec![
            "OPM vs truth mean distance, coilcal's default fit (joint; mm; channels, ok)".into(),
            "n/a".into(),
            format!(
                "{:.3} ({}, {} ok)",
                default_truth.position().mean * 1e3,
                default_truth.position().count,
                default_ok
            ),
        ],
        vec![
            "OPM vs truth mean distance, joint, --final-fit all --designed-tilt auto --tilt-gain (mm; channels, tilted, ok)"
                .into(),
            "n/a".into(),
            format!(
                "{:.3} ({}, {} tilted, {} ok)",
                tilted_truth.position().mean * 1e3,
                tilted_truth.position().count,
                tilted_n,
                tilted_ok
            ),
        ],
        versus.row_separate(),
        versus.row_difference(),
        versus.row_check(),
        vec![
            "CAD vs truth mean distance (mm)".into(),
            "n/a".into(),
            f3(cad_truth.position().mean * 1e3),
        ],
    ]
}

/// The summary's phantom rows: each geometry's dipoles against the phantom's CAD.
fn phantom_rows(phantom: &Phantom) -> Vec<Vec<String>> {
    let Phantom {
        ph_cal,
        ph_cad,
        ph_cal_raw,
        ph_sep,
        ph_default,
        ..
    } = phantom;
    vec![
        vec![
            "phantom mean error, calibrated geometry (mm), the paper's pipeline (joint)".into(),
            "3.3".into(),
            f3(ph_cal.position().mean * 1e3),
        ],
        vec![
            "phantom mean error, separate fits' geometry (mm), the paper's pipeline".into(),
            "4.0".into(),
            f3(ph_sep.position().mean * 1e3),
        ],
        vec![
            "phantom mean error, coilcal's default fit's geometry (joint; mm)".into(),
            "n/a".into(),
            f3(ph_default.position().mean * 1e3),
        ],
        vec![
            "phantom mean error, CAD geometry (mm)".into(),
            "n/a".into(),
            f3(ph_cad.position().mean * 1e3),
        ],
        vec![
            "phantom mean error, calibrated, no alignment (mm)".into(),
            "n/a".into(),
            f3(ph_cal_raw.position().mean * 1e3),
        ],
    ]
}

/// The fluxgate's errors per stage.
fn stage_table(fluxgate: &Fluxgate) -> ReportTable {
    let stage_cmp = &fluxgate.stage_cmp;
    ReportTable {
        title: "Fluxgate validation per stage (RMS over channels)".into(),
        header: ["stage", "position mm", "orientation deg", "gain %"]
            .map(String::from)
            .to_vec(),
        rows: stage_cmp
            .iter()
            .map(|(n, c)| {
                vec![
                    n.to_string(),
                    f3(c.position().rms * 1e3),
                    f3(c.angle().rms.to_degrees()),
                    f3(c.gain().rms * 100.0),
                ]
            })
            .collect(),
    }
}

/// The coil models' errors.
fn coil_table(models: &Models) -> ReportTable {
    let Models { model, fit, .. } = models;
    ReportTable {
        title: format!(
            "Coil models (lmax {}, condition of S {:.2})",
            model.lmax(),
            fit.condition
        ),
        header: ["coil", "nRMSE %"].map(String::from).to_vec(),
        rows: model
            .coils
            .iter()
            .zip(&fit.nrmse)
            .map(|(c, e)| vec![c.clone(), format!("{:.3}", e * 100.0)])
            .collect(),
    }
}

/// The designed excitations.
fn exc_table(drives: &Drives) -> ReportTable {
    let design = &drives.design;
    ReportTable {
        title: format!(
            "Excitations (Eq. 7; condition of B {:.1})",
            design.condition
        ),
        header: ["excitation", "component", "purity %", "max |I| mA"]
            .map(String::from)
            .to_vec(),
        rows: design
            .designs
            .iter()
            .map(|d| {
                vec![
                    d.name.clone(),
                    vsh::component_name(d.l, d.m),
                    format!("{:.2}", d.purity * 100.0),
                    format!("{:.3}", d.max_current * 1e3),
                ]
            })
            .collect(),
    }
}

fn stage_errors(name: &str, c: &Comparison) -> StageErrors {
    StageErrors {
        stage: name.to_string(),
        gain_pct: c
            .errors
            .iter()
            .filter_map(|e| e.gain)
            .map(|g| g * 100.0)
            .collect(),
        angle_deg: c
            .errors
            .iter()
            .filter_map(|e| e.angle)
            .map(f64::to_degrees)
            .collect(),
        position_mm: c.errors.iter().map(|e| e.position * 1e3).collect(),
    }
}

fn f3(x: f64) -> String {
    format!("{x:.3}")
}

/// Spectrum of coefficients as energy in the reference ball per coefficient.
fn ball_spectrum(beta: &[f64], radius: f64) -> Vec<f64> {
    beta.iter()
        .enumerate()
        .map(|(k, b)| b * b * radius.powi(2 * vsh::degree_order(k).0 as i32 + 1))
        .collect()
}

fn to3(v: &coilcal::Vec3) -> [f64; 3] {
    [v.x, v.y, v.z]
}
