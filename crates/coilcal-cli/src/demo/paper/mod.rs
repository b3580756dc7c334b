//! The paper's demo (`coilcal demo`, `--preset paper` or `paper-realistic`): the experiment of
//! Iivanainen et al. (Sensors 2022) end to end on the simulated lab, with its figures and a report,
//! one function per step: 1. the coil models, 2. the excitations, 3. the fluxgate validation, 4. the
//! OPM calibration, 5. the phantom localization, 6. the dataset, 7. the figures, 8. the summary and
//! the report. Each step is the job a user runs (`coilcal::jobs`: fit-model, currents, lock-in,
//! calibrate, compare, localize, as the commands call them), with the options spelled out
//! (`pipeline`). What no job does is done here and says so: the lab itself (`coilcal_sim`), the
//! fluxgate's last stage (started from the fine-tuned estimate), the comparison per placement, the
//! tracking (`demo::track`) and the figures.

use std::path::Path;

use anyhow::{Context, Result};
use coilcal::calibrate::{self, Channel, ChannelResult, Excitation, Nominal, Status};
use coilcal::compare::{Alignment, Comparison, Record};
use coilcal::currents::CurrentsReport;
use coilcal::dipole::SensorChannel;
use coilcal::io;
use coilcal::jobs::calibrate as job;
use coilcal::jobs::{compare as compare_job, currents, fit_model, localize, CoilModel};
use coilcal::model::refine::{self, RefineReport, SensorPrior};
use coilcal::model::{FitReport, Model};
use coilcal::types::{CalibrationRow, DipoleRow, Excitations, ModelFile, Responses};
use coilcal::Vec3;
use coilcal_sim::lab::TrueChannel;
use coilcal_sim::paper::{PaperConfig, PaperLab};
use coilcal_sim::recording::Synthesized;
use indicatif::{ProgressBar, ProgressStyle};

use super::joint::JointSeparate;
use super::{pipeline, usable, DemoArgs};
use crate::common::{check_dataset_folder, commit};
use crate::html::ReportTable;

mod report;

use report::{summary_table, Tables};

/// What every step uses: the options, the lab's configuration, the lab, and the outputs staged so
/// far (every file of the demo is staged in `tx` and committed at the end: all of them or none).
struct Demo<'a> {
    args: DemoArgs<'a>,
    config: PaperConfig,
    lab: PaperLab,
    tx: io::Outputs,
    /// The lock-in job's warnings, printed after the tables.
    warnings: Vec<String>,
}

/// Step 1: the coil models every later step uses (refined with --refine-placements) as the jobs
/// take them and as the figures draw them, their fit, and the refinement's table.
struct Models {
    coils: CoilModel,
    model: Model,
    fit: FitReport,
    refinement: Option<ReportTable>,
}

/// Step 2: the designed excitations, for the fluxgate and (scaled) for the OPMs.
struct Drives {
    design: CurrentsReport,
    exc_fg: Excitations,
    exc_opm: Excitations,
    peak_fg: f64,
}

/// Step 3: the fluxgate's recordings and its errors per stage, against the nominal geometry and
/// relative to the probe's known geometry.
struct Fluxgate {
    fluxgate_recordings: Vec<(String, Synthesized)>,
    stage_cmp: Vec<(&'static str, Comparison)>,
    fg_nominal: Comparison,
    fg_relative: Comparison,
}

/// Step 4: the OPM array's recordings and calibrations (the paper's pipeline joint and separate,
/// coilcal's default fit, the tilted fit) and their comparisons.
struct Opm {
    opm_recordings: Vec<(String, Synthesized)>,
    /// The responses locked in from them (the self-calibration's too).
    opm_resp: Responses,
    joint: job::Outcome,
    sep: job::Outcome,
    tilted_truth: Comparison,
    tilted_ok: usize,
    tilted_n: usize,
    vs_cad: Comparison,
    default_cad: Comparison,
    default_truth: Comparison,
    default_ok: usize,
    versus: JointSeparate,
    cad_truth: Comparison,
    default_fit: job::Outcome,
}

/// Step 5: the phantom's recordings, its dipoles localized with the calibrated and the CAD
/// geometry, and the errors of each geometry's dipoles.
struct Phantom {
    phantom_recordings: Vec<(String, Synthesized)>,
    dip_cal: Vec<DipoleRow>,
    dip_cad: Vec<DipoleRow>,
    ph_cal: Comparison,
    ph_cad: Comparison,
    ph_cal_raw: Comparison,
    ph_sep: Comparison,
    ph_default: Comparison,
}

/// The progress bar (hidden with `quiet`), one tick per step.
struct Progress(ProgressBar);

impl Progress {
    fn new(quiet: bool) -> Self {
        let bar = if quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(8)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        Progress(bar)
    }

    fn step(&self, msg: &str) {
        self.0.set_message(msg.to_string());
        self.0.inc(1);
    }
}

/// The paper's demo; returns its summary table ("The paper's results beside the simulation").
pub fn paper(args: DemoArgs) -> Result<ReportTable> {
    let started = std::time::Instant::now();
    let out = args.output;
    let inputs: Vec<&Path> = args.config.into_iter().collect();
    check_dataset_folder(out, &inputs)?;
    let config = coilcal_sim::simulate::paper_config(args.preset, args.config, args.seed)
        .map_err(crate::cmd::simulate::error)?;
    // Every file of the demo is staged here and committed at the end: all of them or none.
    let mut tx = io::Outputs::new();
    tx.create_folder(out)?;
    let progress = Progress::new(args.quiet);

    // 1. The lab and its mapping; the coil models (Eq. 4).
    progress.step("simulating the lab");
    let lab = PaperLab::new(&config)?;
    let mut demo = Demo {
        args,
        config,
        lab,
        tx,
        warnings: Vec::new(),
    };
    progress.step("fitting coil models");
    let models = demo.coil_models()?;

    // 2. Excitations (Eq. 7): 12.5 nT for the fluxgate, the same patterns scaled to 0.5 nT for the OPMs.
    progress.step("designing excitations");
    let drives = demo.drives(&models.model)?;

    // 3. Fluxgate validation in three stages (paper Fig. 4).
    progress.step("calibrating the fluxgate in three stages");
    let fluxgate = demo.fluxgate(&models, &drives)?;

    // 4. OPM calibration, joint and separate, against the CAD (rigid alignment, paper Sec. 3.4).
    progress.step("calibrating the OPM array");
    let opm = demo.opm(&models, &drives)?;

    // 5. Phantom localization with the CAD and the calibrated geometry (paper Fig. 6).
    progress.step("localizing the phantom dipoles");
    let phantom = demo.phantom(&opm)?;

    // 6. The dataset itself, for the individual commands.
    progress.step("writing the dataset");
    demo.stage_dataset(&drives, &fluxgate, &opm, &phantom)?;

    // 7. Figures.
    progress.step("drawing figures");
    let mut figs = demo.model_figures(&models, &drives)?;
    figs.extend(demo.calibration_figures(&fluxgate, &opm, &phantom)?);
    figs.extend(demo.tracking_figures(&models, &drives, &opm, &progress)?);

    // 8. The summary table, printed and in the report.
    progress.step("writing the report");
    let summary = summary_table(&fluxgate, &opm, &phantom);
    let tables = Tables::new(&models, &drives, &fluxgate);
    progress.0.finish_and_clear();
    let returned = summary.clone();
    if !args.quiet {
        demo.print(&models, &tables, &summary, &fluxgate, &opm, &phantom);
    }
    let report = demo.write_report(models, tables, summary, figs)?;
    commit(demo.tx, &inputs)?;
    if !args.quiet {
        crate::out!(
            "\nwrote {} with the figures (PNG and SVG) and the dataset in {} ({:.1} s)",
            report.display(),
            out.join("dataset").display(),
            started.elapsed().as_secs_f64()
        );
    }
    Ok(returned)
}

impl Demo<'_> {
    /// Step 1: the coil models fitted to the lab's mapping by the model job (lmax 5; with
    /// --refine-placements, with the placements' poses refined), and model.json.
    fn coil_models(&mut self) -> Result<Models> {
        let (args, lab) = (self.args, &self.lab);
        let out = args.output;
        let refine = args.refine_placements.then(|| fit_model::RefineOptions {
            sensor: args.refine_sensor.then(SensorPrior::default),
            ..Default::default()
        });
        let input = fit_model::Input {
            mapping: &lab.mapping,
            source: &out.join("dataset").join("mapping.tsv"),
        };
        let fitted = fit_model::run(
            &input,
            &fit_model::Options {
                refine,
                ..Default::default()
            },
        )?;
        let refinement = match &fitted.refinement {
            Some(report) => Some(self.stage_refinement(report, &fitted.file)?),
            None => None,
        };
        // model.json is the model every later step uses (the refined one, with its record).
        self.tx.stage_model(&out.join("model.json"), &fitted.file)?;
        Ok(Models {
            coils: CoilModel::from_vsh(fitted.model.clone(), fitted.file),
            model: fitted.model,
            fit: fitted.report,
            refinement,
        })
    }

    /// With --refine-placements (and --refine-sensor), the refinement's files (sensor.tsv,
    /// placements.tsv, model_refined.json) and its table.
    fn stage_refinement(&mut self, report: &RefineReport, file: &ModelFile) -> Result<ReportTable> {
        let (tx, out) = (&mut self.tx, self.args.output);
        if let Some(sensor) = &report.sensor {
            let (header, rows) = refine::sensor_table(sensor);
            tx.stage_table(&out.join("sensor.tsv"), &header, &rows)?;
        }
        let pooled = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        let pct = |x: Option<f64>| x.map_or("n/a".to_string(), |v| format!("{:.3}", v * 100.0));
        let table = ReportTable {
            title: format!(
                "Placement refinement ({} placements, prior 1 mm / 1 deg; corrections RMS {:.3} mm, {:.3} deg)",
                report.corrections.len(),
                report.rms_translation * 1e3,
                report.rms_rotation.to_degrees()
            ),
            header: ["", "before", "after"].map(String::from).to_vec(),
            rows: vec![
                vec![
                    "mapping nRMSE % (RMS over coils)".into(),
                    format!("{:.3}", pooled(&report.nrmse_before) * 100.0),
                    format!("{:.3}", pooled(&report.nrmse_after) * 100.0),
                ],
                vec![
                    "CV nRMSE % (placements held out)".into(),
                    pct(report.cv_nrmse_before),
                    pct(report.cv_nrmse_after),
                ],
            ],
        };
        let (header, rows) = refine::correction_table(&report.corrections);
        tx.stage_table(&out.join("placements.tsv"), &header, &rows)?;
        tx.stage_model(&out.join("model_refined.json"), file)?;
        Ok(table)
    }

    /// Step 2: the excitations of Eq. 7 by the currents job for the fluxgate (its drive peak over
    /// the mapped points) and the same patterns scaled to the OPMs' peak (excitations_fluxgate.tsv,
    /// excitations.tsv).
    fn drives(&mut self, model: &Model) -> Result<Drives> {
        let (config, lab, tx) = (&self.config, &self.lab, &mut self.tx);
        let out = self.args.output;
        let peak_fg = config.fluxgate.drive_peak;
        let designed = currents::run(
            &currents::Input {
                model,
                points: currents::PeakPoints::Points(&lab.mapping.positions),
            },
            &currents::Options {
                components: "l1,l2".into(),
                peak: peak_fg,
                max_current: None,
                check_units: true,
            },
        )?;
        let design = designed.report;
        let exc_fg = designed.excitations;
        let exc_opm = design.excitations(&model.coils, config.opm.drive_peak / peak_fg);
        tx.stage_excitations(&out.join("excitations_fluxgate.tsv"), &exc_fg)?;
        tx.stage_excitations(&out.join("excitations.tsv"), &exc_opm)?;
        Ok(Drives {
            design,
            exc_fg,
            exc_opm,
            peak_fg,
        })
    }

    /// Step 3: the fluxgate calibrated from its raw recordings by the paper's pipeline, stage by
    /// stage, against the truth, the nominal geometry and the probe's known geometry.
    fn fluxgate(&mut self, models: &Models, drives: &Drives) -> Result<Fluxgate> {
        let (config, lab) = (&self.config, &self.lab);
        let out = self.args.output;
        let exc_fg = &drives.exc_fg;
        let is_designed = |name: &str| name.starts_with("vsh_");
        // From the fluxgate's raw recordings (single coils, then the excitations), locked in as the
        // OPMs' below.
        let line = config.recording.line_frequency;
        let fluxgate_recordings = lab.fluxgate_recordings(Some(exc_fg))?;
        let fg_resp = lock_in(&fluxgate_recordings, line, &mut self.warnings)?;
        let fg_truth = truth_records(&lab.fluxgate);
        // The paper's pipeline stage by stage (`pipeline`), each channel on its own: the start and
        // the fine-tuning are the calibrate job on the designed excitations' responses.
        let designed = only(&fg_resp, is_designed);
        let input = job::Input {
            model: &models.coils,
            responses: &designed,
            excitations: Some(exc_fg),
            channels: None,
        };
        let first = job::run(&input, &pipeline::first_order(false))?.results;
        let tuned = job::run(&input, &pipeline::fine_tune(false))?.results;
        // The last stage has no job: the single-coil fit started from the fine-tuned estimate
        // (`pipeline::from_start`), where the job starts from Eqs. 5-6.
        let model = &models.model;
        let (e, ch) = channels_for(model, &fg_resp, exc_fg, |n| !is_designed(n), &tuned)?;
        let mut last = calibrate::calibrate(model, &e, &ch, &pipeline::from_start(false));
        let stages = [
            ("first-order (Eqs. 5-6)", &first),
            ("fine-tuned on superpositions", &tuned),
            ("final, single coils", &last),
        ];
        let mut stage_cmp = Vec::new();
        for (name, results) in stages {
            stage_cmp.push((
                name,
                compare(&records(results), &fg_truth, Alignment::None)?,
            ));
        }
        let fg_nominal = truth_records(&lab.fluxgate_nominal);
        let fg_relative = relative(&records(&last), &fg_nominal)?;
        // Against the geometry a lab knows (the holder's nominal placements, the probe's specified
        // element spacing and axes), aligned rigidly as one set.
        let fg_nominal = compare(&records(&last), &fg_nominal, Alignment::Rigid)?;
        add_frame(&mut last, &models.coils);
        let rows: Vec<CalibrationRow> = last.iter().map(CalibrationRow::from).collect();
        self.tx
            .stage_calibration(&out.join("fluxgate_calibration.tsv"), &rows)?;
        Ok(Fluxgate {
            fluxgate_recordings,
            stage_cmp,
            fg_nominal,
            fg_relative,
        })
    }

    /// Step 4: the OPM array calibrated from its raw recordings by the calibrate job: the paper's
    /// pipeline joint and separate (calibration.tsv, calibration_separate.tsv), coilcal's default
    /// fit (calibration_default.tsv) and a fit with designed tilts, against the truth and the CAD.
    fn opm(&mut self, models: &Models, drives: &Drives) -> Result<Opm> {
        let lab = &self.lab;
        let out = self.args.output;
        let line = self.config.recording.line_frequency;
        let exc_opm = &drives.exc_opm;
        // From raw recordings, as in the lab: the B_x and B_y sessions, single coils and excitations,
        // each locked in and merged into one table.
        let opm_recordings = lab.opm_recordings(Some(exc_opm))?;
        let opm_resp = lock_in(&opm_recordings, line, &mut self.warnings)?;
        let input = job::Input {
            model: &models.coils,
            responses: &opm_resp,
            excitations: Some(exc_opm),
            channels: Some(&lab.opm_cad),
        };
        // The paper's pipeline (`pipeline`: single coils last, no tilt), joint and separate: the
        // rows with a paper value, the figures, the phantom and the tracking use these.
        let joint = job::run(&input, &pipeline::paper(true))?;
        let sep = job::run(&input, &pipeline::paper(false))?;
        // coilcal's default fit (`coilcal calibrate` without options), beside them on "n/a" rows.
        let default_fit = job::run(&input, &job::Options::default())?;
        let tx = &mut self.tx;
        tx.stage_calibration(&out.join("calibration.tsv"), &joint.rows())?;
        tx.stage_calibration(&out.join("calibration_separate.tsv"), &sep.rows())?;
        tx.stage_calibration(&out.join("calibration_default.tsv"), &default_fit.rows())?;
        // Beyond the paper: every response fitted, the designed excitations read along a tilt where
        // the F-test finds one (`--final-fit all --designed-tilt auto --tilt-gain`: the OPMs'
        // cross-axis error differs between the single-coil and the designed sessions); shown beside
        // the default fit, not used below. (The default `--final-fit auto` fits a sensor whose
        // sessions disagree on its single coils, which leave nothing to tilt.)
        let tilted = job::run(
            &input,
            &job::Options {
                final_fit: calibrate::FinalFit::AllResponses,
                designed_tilt: calibrate::DesignedTilt::Auto,
                tilt_gain: true,
                ..Default::default()
            },
        )?;
        let opm_truth = truth_records(&lab.opm);
        let tilted_truth = compare(&records(&tilted.results), &opm_truth, Alignment::None)?;
        let tilted_n = tilted
            .results
            .iter()
            .filter(|r| matches!(r.tilt, calibrate::TiltOutcome::Fitted { .. }))
            .count();
        let cad: Vec<Record> = lab.opm_cad.iter().filter_map(Record::nominal).collect();
        let vs_cad = compare(&records(&joint.results), &cad, Alignment::Rigid)?;
        let default_cad = compare(&records(&default_fit.results), &cad, Alignment::Rigid)?;
        let default_truth = compare(&records(&default_fit.results), &opm_truth, Alignment::None)?;
        // Joint against separate on the channels both estimate (each fit's `ok` channels differ: the
        // separate fit flags its worst ones `poor-fit`), and the check of the shared positions, with
        // the fits' own sd (the frame's error is common to every channel).
        let versus = JointSeparate::new(&joint.fitted(), &sep.fitted(), &lab.opm);
        let cad_truth = compare(&cad, &opm_truth, Alignment::None)?;
        Ok(Opm {
            opm_recordings,
            opm_resp,
            tilted_truth,
            tilted_ok: tilted.ok(),
            tilted_n,
            vs_cad,
            default_cad,
            default_truth,
            default_ok: default_fit.ok(),
            versus,
            cad_truth,
            joint,
            sep,
            default_fit,
        })
    }

    /// Step 5: the phantom's dipoles localized by the localize job with the calibrated (joint,
    /// separate, default) and the CAD geometry (dipoles.tsv, dipoles_cad.tsv,
    /// dipoles_separate.tsv), against the phantom's CAD.
    fn phantom(&mut self, opm: &Opm) -> Result<Phantom> {
        let line = self.config.recording.line_frequency;
        let Opm {
            joint,
            sep,
            default_fit,
            versus,
            ..
        } = opm;
        let phantom_recordings = self.lab.phantom_recordings()?;
        let ph = lock_in(&phantom_recordings, line, &mut self.warnings)?;
        let ph_channels = &ph.channels;
        let geometry_cal = phantom_geometry(ph_channels, &joint.results);
        let geometry_default = phantom_geometry(ph_channels, &default_fit.results);
        let geometry_cad = self.cad_geometry(ph_channels);
        // The separate fit's geometry on the same channels (paper, Discussion: 3.3 mm joint, 4.0 separate).
        let geometry_sep = versus.separate_geometry(ph_channels, &geometry_cal, &sep.results);
        let options = localize::Options {
            region: Some(self.phantom_region()),
            ..Default::default()
        };
        let localize = |geometry: &[Option<SensorChannel>]| -> Result<Vec<DipoleRow>> {
            let sensors = sensors(ph_channels, geometry);
            let input = localize::Input {
                sensors: &sensors,
                phantom: &ph,
            };
            Ok(localize::run(&input, &options)?.rows())
        };
        let dip_sep = localize(&geometry_sep)?;
        let dip_cal = localize(&geometry_cal)?;
        let dip_cad = localize(&geometry_cad)?;
        let dip_default = localize(&geometry_default)?;
        let (lab, tx) = (&self.lab, &mut self.tx);
        let out = self.args.output;
        tx.stage_dipoles(&out.join("dipoles.tsv"), &dip_cal)?;
        tx.stage_dipoles(&out.join("dipoles_cad.tsv"), &dip_cad)?;
        tx.stage_dipoles(&out.join("dipoles_separate.tsv"), &dip_sep)?;
        // The paper compares the dipole fits with the phantom's CAD (equal to the truth unless the
        // preset gives the hand-wound coils their own errors).
        let ph_truth: Vec<Record> = lab
            .phantom_cad
            .iter()
            .map(|p| dipole_record(&p.name, p.position, p.moment))
            .collect();
        let against =
            |rows: &[DipoleRow], alignment| compare(&dip_records(rows), &ph_truth, alignment);
        Ok(Phantom {
            ph_cal: against(&dip_cal, Alignment::Rigid)?,
            ph_cad: against(&dip_cad, Alignment::Rigid)?,
            ph_cal_raw: against(&dip_cal, Alignment::None)?,
            ph_sep: against(&dip_sep, Alignment::Rigid)?,
            ph_default: against(&dip_default, Alignment::Rigid)?,
            phantom_recordings,
            dip_cal,
            dip_cad,
        })
    }

    /// The CAD geometry of the phantom's channels, at the OPMs' nominal gain.
    fn cad_geometry(&self, ph_channels: &[String]) -> Vec<Option<SensorChannel>> {
        let (config, lab) = (&self.config, &self.lab);
        ph_channels
            .iter()
            .map(|n| {
                lab.opm_cad.iter().find(|c| &c.channel == n).and_then(|c| {
                    Some(SensorChannel::new(
                        c.nominal_position?,
                        c.nominal_axis?,
                        config.opm.gain,
                    ))
                })
            })
            .collect()
    }

    /// The region searched for the phantom's dipoles. The phantom sits under the array (−y), on its
    /// concave (head) side. A planar array of tangential channels fits a mirror dipole on the other
    /// side nearly as well; when the data cannot tell the two apart, the side rule (the default,
    /// `Side::Head`) picks the head side. The search is over the phantom's side only, as the paper's
    /// FieldTrip fit searched a grid in the phantom's volume: the CAD cells' bounding box grown by
    /// 5 cm, cut at the lowest cell. Over the whole box a mirror dipole above the array can win
    /// outright (gof 0.975 against the true side's ~0.97 on paper-realistic seed 2024, separate
    /// geometry), with no rival left for the side rule.
    fn phantom_region(&self) -> Vec<f64> {
        let lab = &self.lab;
        let cells: Vec<coilcal::Vec3> = lab
            .opm_cad
            .iter()
            .filter_map(|c| c.nominal_position)
            .collect();
        let corner = |pick: fn(f64, f64) -> f64, start: f64| {
            cells.iter().fold(coilcal::Vec3::repeat(start), |a, p| {
                coilcal::Vec3::new(pick(a.x, p.x), pick(a.y, p.y), pick(a.z, p.z))
            })
        };
        let (low, high) = (
            corner(f64::min, f64::INFINITY),
            corner(f64::max, f64::NEG_INFINITY),
        );
        let margin = coilcal::Vec3::repeat(0.05);
        let (min, max) = (
            low - margin,
            coilcal::Vec3::new(high.x + margin.x, low.y, high.z + margin.z),
        );
        vec![min.x, min.y, min.z, max.x, max.y, max.z]
    }

    /// Step 6: the dataset (`dataset/`, with its recordings), for the individual commands.
    fn stage_dataset(
        &mut self,
        drives: &Drives,
        fluxgate: &Fluxgate,
        opm: &Opm,
        phantom: &Phantom,
    ) -> Result<()> {
        let (lab, tx) = (&self.lab, &mut self.tx);
        let out = self.args.output;
        let exc_opm = &drives.exc_opm;
        let fluxgate_recordings = &fluxgate.fluxgate_recordings;
        let opm_recordings = &opm.opm_recordings;
        let phantom_recordings = &phantom.phantom_recordings;
        let dataset = out.join("dataset");
        tx.create_folder(&dataset)?;
        lab.stage_dataset(tx, &dataset, Some(exc_opm))?;
        let recordings = dataset.join("recordings");
        tx.create_folder(&recordings)?;
        coilcal_sim::recording::stage_synthesized(tx, &recordings, fluxgate_recordings)?;
        coilcal_sim::recording::stage_synthesized(tx, &recordings, opm_recordings)?;
        coilcal_sim::recording::stage_synthesized(tx, &recordings, phantom_recordings)?;
        Ok(())
    }
}

/// The calibrated geometry of the phantom's channels: every channel of `results` with an estimate.
fn phantom_geometry(
    ph_channels: &[String],
    results: &[ChannelResult],
) -> Vec<Option<SensorChannel>> {
    ph_channels
        .iter()
        .map(|n| {
            results
                .iter()
                // Every channel with an estimate, `poor-fit` too (`usable`): the paper localized
                // with all its calibrated channels, and on paper-realistic the DAC and
                // cross-axis errors, which the misfit test does not budget for, flag many
                // channels `poor-fit` in the default fit.
                .find(|r| &r.channel == n && usable(r))
                .map(|r| SensorChannel::new(r.position, r.axis(), r.gain()))
        })
        .collect()
}

/// The localize job's sensors: the phantom's channels with a geometry (`None`: left out).
fn sensors(ph_channels: &[String], geometry: &[Option<SensorChannel>]) -> Vec<localize::Sensor> {
    ph_channels
        .iter()
        .zip(geometry)
        .filter_map(|(name, g)| {
            g.map(|channel| localize::Sensor {
                name: name.clone(),
                channel,
            })
        })
        .collect()
}

/// A dipole as a record: its position, and its moment's direction and size.
fn dipole_record(name: &str, position: Vec3, moment: Vec3) -> Record {
    Record {
        name: name.to_string(),
        position,
        axis: Some(moment.normalize()),
        gain: Some(moment.norm()),
        status: None,
    }
}

fn dip_records(rows: &[DipoleRow]) -> Vec<Record> {
    rows.iter()
        .map(|d| dipole_record(&d.source, d.position, d.moment))
        .collect()
}

/// The compare job of `estimated` against `reference`.
fn compare(estimated: &[Record], reference: &[Record], alignment: Alignment) -> Result<Comparison> {
    let input = compare_job::Input {
        estimated,
        reference,
    };
    Ok(compare_job::run(&input, &compare_job::Options { alignment })?.comparison)
}

/// The length (m) at which the fluxgate validation's relative comparison weighs the channels' axes
/// against their positions (`compare::compare_per_body`): at 1 m a 0.1° axis error costs as much as
/// 1.7 mm of position, so the axes (known to ~0.1°) fix each placement's rotation and the positions
/// (known to ~1 mm on a 2-cm lever) its translation.
const RELATIVE_AXIS_LENGTH: f64 = 1.0;

/// What the paper computed (Sec. 3.3: "the known gains and relative positions/orientations of the
/// fluxgate channels"): each placement's three channels aligned on their own to the probe's known
/// geometry (elements `spacing` apart on its axis, orthogonal axes), gains against the nominal
/// one. No truth: the placement's own pose error drops out, and what is left is the error of the
/// channels' relative geometry. The axes are weighed at RELATIVE_AXIS_LENGTH, so that the rotation
/// is the axes' (positions 2 cm apart, each ~0.5 mm off, would tilt it by ~1°). No job compares
/// per body: this is the library's comparison itself.
fn relative(estimated: &[Record], nominal: &[Record]) -> Result<Comparison> {
    let placement_of = |name: &str| name.rsplit_once('-').map_or(name, |(p, _)| p).to_string();
    let (relative, _) =
        coilcal::compare::compare_per_body(estimated, nominal, placement_of, RELATIVE_AXIS_LENGTH)?;
    Ok(relative)
}

fn records(results: &[ChannelResult]) -> Vec<Record> {
    results
        .iter()
        .filter(|r| usable(r))
        .map(|r| Record {
            name: r.channel.clone(),
            position: r.position,
            axis: Some(r.axis()),
            gain: Some(r.gain()),
            status: None,
        })
        .collect()
}

fn truth_records(truth: &[TrueChannel]) -> Vec<Record> {
    truth.iter().map(Record::from).collect()
}

/// `responses` with only the columns `keep` accepts (the others `n/a`).
fn only(responses: &Responses, keep: impl Fn(&str) -> bool) -> Responses {
    let kept: Vec<bool> = responses.excitations.iter().map(|n| keep(n)).collect();
    let mask = |rows: &[Vec<Option<f64>>]| -> Vec<Vec<Option<f64>>> {
        rows.iter()
            .map(|row| {
                row.iter()
                    .zip(&kept)
                    .map(|(v, &k)| v.filter(|_| k))
                    .collect()
            })
            .collect()
    };
    Responses {
        channels: responses.channels.clone(),
        excitations: responses.excitations.clone(),
        values: mask(&responses.values),
        sd: responses.sd.as_deref().map(mask),
    }
}

/// Calibration inputs for `responses`, restricted to the excitations `keep` accepts, each channel
/// starting from its `start` where that is `ok`.
fn channels_for(
    model: &Model,
    responses: &Responses,
    excitations: &Excitations,
    keep: impl Fn(&str) -> bool,
    start: &[ChannelResult],
) -> Result<(Vec<Excitation>, Vec<Channel>)> {
    let assembled = calibrate::assemble(model, responses, Some(excitations), None)?;
    let mut channels = assembled.channels;
    for (c, s) in channels.iter_mut().zip(start) {
        c.responses
            .retain(|r| keep(&assembled.excitations[r.excitation].name));
        c.nominal = (s.status == Status::Ok).then(|| Nominal {
            position: s.position,
            axis: s.axis(),
        });
    }
    Ok((assembled.excitations, channels))
}

/// The lock-in job (`coilcal::jobs::lockin::run`, mains at `line` Hz, the other options its
/// defaults: each channel's first-order response fitted to its phases and divided out) of every
/// recording, merged into one responses table; the job's warnings go to `warnings`, each after the
/// recording's name.
fn lock_in(
    recordings: &[(String, coilcal_sim::recording::Synthesized)],
    line: f64,
    warnings: &mut Vec<String>,
) -> Result<coilcal::types::Responses> {
    let parts = recordings
        .iter()
        .map(|(name, s)| {
            let outcome = lock_in_job(name, s, line)?;
            warnings.extend(outcome.warnings.iter().map(|w| format!("{name}: {w}")));
            Ok(outcome.result.responses)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(coilcal::lockin::merge(&parts)?)
}

/// The lock-in job of the recording `name` (as [`lock_in`]).
fn lock_in_job(
    name: &str,
    s: &coilcal_sim::recording::Synthesized,
    line: f64,
) -> Result<coilcal::jobs::lockin::Outcome> {
    let options = coilcal::jobs::lockin::Options {
        line_frequency: Some(line),
        ..Default::default()
    };
    coilcal::jobs::lockin::run(
        &coilcal::jobs::lockin::Input {
            recording: &s.recording,
        },
        &options,
    )
    .with_context(|| format!("lock-in of the recording {name}"))
}

/// The frame's scale and pose a placement-refined model records, added to the sd of `results` as
/// the calibrate job's step 4 adds them (for the fluxgate's last stage, which has no job).
fn add_frame(results: &mut [ChannelResult], coils: &CoilModel) {
    let file = coils.vsh_file();
    if let Some((sd, centre)) = file.and_then(coilcal::model::frame_scale) {
        calibrate::add_frame_scale(results, sd, &centre);
    }
    if let Some((sd, centre)) = file.and_then(coilcal::model::frame_pose) {
        calibrate::add_frame_pose(results, sd, &centre);
    }
}
