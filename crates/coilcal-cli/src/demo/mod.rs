//! `coilcal demo`: the paper's experiment end to end on the simulated lab, with its figures and a
//! report. Glue over the library: every number comes from `coilcal::…`, nothing is computed here
//! that the commands would not compute.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use coilcal::calibrate::{
    self, CalibrateParams, Channel, ChannelResult, Excitation, Nominal, Status,
};
use coilcal::compare::{self, Alignment, Comparison, Record};
use coilcal::currents::{self, CurrentsParams};
use coilcal::dipole::{self, DipoleParams, SensorChannel};
use coilcal::io::{self, Excitations};
use coilcal::model::{self, FitParams, Model};
use coilcal::sim::lab::TrueChannel;
use coilcal::sim::paper::{PaperLab, Preset};
use coilcal::vsh;
use indicatif::{ProgressBar, ProgressStyle};

mod halo;
mod joint;
mod pipeline;
mod presets;
mod seeds;
mod selfcal;
mod track;

use crate::cmd::options::PresetArg;
use crate::common::UsageError;
use crate::figures::{self, Channel3d, Dipole3d, StageErrors};
use crate::html::{self, ReportTable};
use crate::report::table;

/// The options of `demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder.
    #[arg(short, long, default_value = "coilcal-demo")]
    output: PathBuf,
    /// Lab configuration (TOML; see `coilcal simulate` and the dataset's config.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Random seed (overrides the configuration's).
    #[arg(long)]
    seed: Option<u64>,
    /// The lab: the paper's chain (as published, or with the error sources the paper names at
    /// realistic sizes), or the head-mounted coil array's (geometry, fit-geometry, calibrate, phantom).
    #[arg(long, value_enum, default_value_t = PresetArg::Paper)]
    preset: PresetArg,
    /// Fit the coil models with placement refinement (as `fit-model --refine-placements`).
    #[arg(long)]
    refine_placements: bool,
    /// Run the demo on the `paper` and `paper-realistic` labs, refinement off and on, into four
    /// subfolders, and print and write (compare.html) their results side by side.
    #[arg(long, conflicts_with_all = ["config", "preset", "refine_placements", "self_calibrate"])]
    compare_presets: bool,
    /// Run the demo once per seed (`A-B` or a list) into `seed-S/` subfolders, and print and
    /// write (seeds.html, seeds.tsv) the paper's rows per seed with their means.
    #[arg(long, conflicts_with_all = ["seed", "compare_presets"])]
    seeds: Option<String>,
    /// With --refine-placements, also refine the fluxgate's own elements (`--refine-sensor`).
    #[arg(long, requires = "refine_placements")]
    refine_sensor: bool,
    /// Also self-calibrate the OPM array (as `self-calibrate`) with 4, 8 and 16 reference channels and
    /// draw fig8_selfcal.
    #[arg(long)]
    self_calibrate: bool,
}

/// `coilcal demo`: the paper's demo (once, per preset with --compare-presets, or per seed with
/// --seeds), or the head-mounted array's (`--preset halo`).
pub fn run(args: Args) -> Result<()> {
    let paper_lab = args.preset.paper();
    let refit = args.refine_placements || args.self_calibrate;
    match (paper_lab, &args.config, refit) {
        _ if args.compare_presets => presets::compare_presets(&args.output, args.seed),
        (None, _, _) if args.seeds.is_some() => Err(UsageError(
            "--seeds runs the paper's demo; --preset halo takes no --seeds".into(),
        )
        .into()),
        (Some(preset), config, _) => {
            let demo = DemoArgs {
                output: &args.output,
                config: config.as_deref(),
                seed: args.seed,
                preset,
                refine_placements: args.refine_placements,
                quiet: false,
                refine_sensor: args.refine_sensor,
                self_calibrate: args.self_calibrate,
            };
            match &args.seeds {
                Some(s) => seeds::parse_seeds(s).and_then(|list| seeds::run_seeds(&demo, &list)),
                None => paper(demo).map(|_| ()),
            }
        }
        (None, None, false) => halo::demo_halo(args.seed, &args.output),
        (None, _, _) => Err(UsageError(
            "--preset halo takes no --config, --refine-placements or --self-calibrate (its coils are modelled by geometry, \
             not by a mapping's VSH fit)"
                .into(),
        )
        .into()),
    }
}

/// The length (m) at which the fluxgate validation's relative comparison weighs the channels' axes
/// against their positions (`compare::compare_per_body`): at 1 m a 0.1° axis error costs as much as
/// 1.7 mm of position, so the axes (known to ~0.1°) fix each placement's rotation and the positions
/// (known to ~1 mm on a 2-cm lever) its translation.
const RELATIVE_AXIS_LENGTH: f64 = 1.0;

/// Options of the demo.
#[derive(Clone, Copy)]
pub struct DemoArgs<'a> {
    pub output: &'a Path,
    pub config: Option<&'a Path>,
    pub seed: Option<u64>,
    /// The lab to start from.
    pub preset: Preset,
    /// Fit the coil models with placement refinement (`fit-model --refine-placements`).
    pub refine_placements: bool,
    /// Print nothing (`demo --compare-presets` prints its own table).
    pub quiet: bool,
    /// With it, refine the fluxgate's elements too (`--refine-sensor`; writes `sensor.tsv`).
    pub refine_sensor: bool,
    /// Also self-calibrate the OPM array and draw `fig8_selfcal` (`demo --self-calibrate`).
    pub self_calibrate: bool,
}

/// A channel whose estimate the demo uses: `ok`, or `poor-fit` with a finite estimate. On the
/// paper-realistic lab the OPM residuals are dominated by errors no coil model carries (the DAC's
/// coarse currents at 0.5 nT, the cross-axis projection), so a better model (a smaller model-error
/// estimate: placement and sensor refinement) turns more channels `poor-fit`; counting only `ok` ones
/// would compare the presets and the refinements over different channels.
pub(crate) fn usable(r: &ChannelResult) -> bool {
    r.status == Status::Ok
        || (r.status == Status::PoorFit
            && r.position.iter().all(|x| x.is_finite())
            && r.gain().is_finite())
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

/// Calibration inputs for `responses`, restricted to the excitations `keep` accepts.
fn channels_for(
    model: &Model,
    responses: &io::Responses,
    excitations: &Excitations,
    keep: impl Fn(&str) -> bool,
    start: Option<&[ChannelResult]>,
) -> Result<(Vec<Excitation>, Vec<Channel>)> {
    let assembled = calibrate::assemble(model, responses, Some(excitations), None)?;
    let mut channels = assembled.channels;
    for (i, c) in channels.iter_mut().enumerate() {
        c.responses
            .retain(|r| keep(&assembled.excitations[r.excitation].name));
        if let Some(s) = start {
            let s = &s[i];
            c.nominal = (s.status == Status::Ok).then(|| Nominal {
                position: s.position,
                axis: s.axis(),
            });
        }
    }
    Ok((assembled.excitations, channels))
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

/// The paper's demo; returns its summary table ("The paper's results beside the simulation").
pub fn paper(args: DemoArgs) -> Result<ReportTable> {
    let started = std::time::Instant::now();
    let out = args.output;
    let inputs: Vec<&Path> = args.config.into_iter().collect();
    crate::common::check_dataset_folder(out, &inputs)?;
    let config = crate::cmd::simulate::load_preset_config(args.preset, args.config, args.seed)?;
    // Every file of the demo is staged here and committed at the end: all of them or none.
    let mut tx = io::Outputs::new();
    tx.create_folder(out)?;
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(8)
    };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let step = |msg: &str| {
        bar.set_message(msg.to_string());
        bar.inc(1);
    };

    // 1. The lab and its mapping; the coil models (Eq. 4).
    step("simulating the lab");
    let lab = PaperLab::new(&config)?;
    step("fitting coil models");
    let (model, fit) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )?;
    // With --refine-placements every later step uses the models fitted at the refined poses.
    // The refined frame's scale (`RefineReport::scale_sd`), added to the written calibrations'
    // position sd as `coilcal calibrate` adds it.
    let (model, fit, refinement, frame, record) = if args.refine_placements {
        let params = model::refine::RefineParams {
            sensor: args.refine_sensor.then(model::refine::SensorPrior::default),
            ..Default::default()
        };
        let (refined, refined_fit, _, report) = model::refine::refine(&lab.mapping, &params)?;
        if let Some(sensor) = &report.sensor {
            let (header, rows) = model::refine::sensor_table(sensor);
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
        let (header, rows) = model::refine::correction_table(&report.corrections);
        tx.stage_table(&out.join("placements.tsv"), &header, &rows)?;
        let record = report.to_info(&params);
        let mut file = refined.to_file(&refined_fit);
        file.fit.refinement = Some(record.clone());
        tx.stage_model(&out.join("model_refined.json"), &file)?;
        let frame = (report.scale_sd, report.scale_centre);
        (refined, refined_fit, Some(table), Some(frame), Some(record))
    } else {
        (model, fit, None, None, None)
    };
    // model.json is the model every later step uses (the refined one, with its record).
    let mut file = model.to_file(&fit);
    file.fit.refinement = record;
    tx.stage_model(&out.join("model.json"), &file)?;

    // 2. Excitations (Eq. 7): 12.5 nT for the fluxgate, the same patterns scaled to 0.5 nT for the OPMs.
    step("designing excitations");
    let points = lab.mapping.positions.clone();
    let components = currents::parse_components("l1,l2", model.lmax())?;
    let peak_fg = config.fluxgate.drive_peak;
    let design = currents::design(
        &model,
        &points,
        &CurrentsParams {
            components,
            peak: peak_fg,
            max_current: None,
        },
    )?;
    let exc_fg = design.excitations(&model.coils, 1.0);
    let exc_opm = design.excitations(&model.coils, config.opm.drive_peak / peak_fg);
    tx.stage_excitations(&out.join("excitations_fluxgate.tsv"), &exc_fg)?;
    tx.stage_excitations(&out.join("excitations.tsv"), &exc_opm)?;
    let is_designed = |name: &str| name.starts_with("vsh_");

    // 3. Fluxgate validation in three stages (paper Fig. 4).
    step("calibrating the fluxgate in three stages");
    // From the fluxgate's raw recordings (single coils, then the excitations), locked in as the
    // OPMs' below.
    let line = config.recording.line_frequency;
    let fluxgate_recordings = lab.fluxgate_recordings(Some(&exc_fg))?;
    let fg_resp = lock_in(&fluxgate_recordings, line)?;
    let fg_truth = truth_records(&lab.fluxgate);
    // The paper's pipeline stage by stage (`pipeline`), each channel on its own.
    let (e, ch) = channels_for(&model, &fg_resp, &exc_fg, is_designed, None)?;
    let first = calibrate::calibrate(&model, &e, &ch, &pipeline::first_order(false));
    let tuned = calibrate::calibrate(&model, &e, &ch, &pipeline::fine_tune(false));
    let (e, ch) = channels_for(&model, &fg_resp, &exc_fg, |n| !is_designed(n), Some(&tuned))?;
    let last = calibrate::calibrate(
        &model,
        &e,
        &ch,
        &CalibrateParams {
            prefer_nominal: true,
            ..pipeline::paper(false)
        },
    );
    let stages = [
        ("first-order (Eqs. 5-6)", &first),
        ("fine-tuned on superpositions", &tuned),
        ("final, single coils", &last),
    ];
    let mut stage_cmp = Vec::new();
    for (name, results) in stages {
        stage_cmp.push((
            name,
            compare::compare(&records(results), &fg_truth, Alignment::None)?,
        ));
    }
    stage_calibration(&mut tx, &out.join("fluxgate_calibration.tsv"), &last, frame)?;
    // Against the geometry a lab knows (the holder's nominal placements, the probe's specified
    // element spacing and axes), aligned rigidly as one set.
    let fg_nominal = compare::compare(
        &records(&last),
        &truth_records(&lab.fluxgate_nominal),
        Alignment::Rigid,
    )?;
    // What the paper computed (Sec. 3.3: "the known gains and relative positions/orientations of the
    // fluxgate channels"): each placement's three channels aligned on their own to the probe's known
    // geometry (elements `spacing` apart on its axis, orthogonal axes), gains against the nominal
    // one. No truth: the placement's own pose error drops out, and what is left is the error of the
    // channels' relative geometry. The axes are weighed at RELATIVE_AXIS_LENGTH, so that the rotation
    // is the axes' (positions 2 cm apart, each ~0.5 mm off, would tilt it by ~1°).
    let placement_of = |name: &str| name.rsplit_once('-').map_or(name, |(p, _)| p).to_string();
    let (fg_relative, _) = compare::compare_per_body(
        &records(&last),
        &truth_records(&lab.fluxgate_nominal),
        placement_of,
        RELATIVE_AXIS_LENGTH,
    )?;

    // 4. OPM calibration, joint and separate, against the CAD (rigid alignment, paper Sec. 3.4).
    step("calibrating the OPM array");
    // From raw recordings, as in the lab: the B_x and B_y sessions, single coils and excitations,
    // each locked in and merged into one table.
    let opm_recordings = lab.opm_recordings(Some(&exc_opm))?;
    let opm_resp = lock_in(&opm_recordings, line)?;
    let assembled = calibrate::assemble(&model, &opm_resp, Some(&exc_opm), Some(&lab.opm_cad))?;
    let robust = calibrate::RobustParams::default();
    // The paper's pipeline (`pipeline`: single coils last, no tilt), joint and separate: the
    // rows with a paper value, the figures, the phantom and the tracking use these.
    let opm_fit = |params: &CalibrateParams| {
        calibrate::calibrate_robust(
            &model,
            &assembled.excitations,
            &assembled.channels,
            params,
            &robust,
        )
    };
    let joint = opm_fit(&pipeline::paper(true));
    let sep = opm_fit(&pipeline::paper(false));
    // coilcal's default fit (`coilcal calibrate` without options), beside them on "n/a" rows.
    let default_fit = opm_fit(&CalibrateParams::default());
    stage_calibration(&mut tx, &out.join("calibration.tsv"), &joint.results, frame)?;
    stage_calibration(
        &mut tx,
        &out.join("calibration_separate.tsv"),
        &sep.results,
        frame,
    )?;
    stage_calibration(
        &mut tx,
        &out.join("calibration_default.tsv"),
        &default_fit.results,
        frame,
    )?;
    // Beyond the paper: every response fitted, the designed excitations read along a tilt where
    // the F-test finds one (`--final-fit all --designed-tilt auto --tilt-gain`: the OPMs'
    // cross-axis error differs between the single-coil and the designed sessions); shown beside
    // the default fit, not used below. (The default `--final-fit auto` fits a sensor whose
    // sessions disagree on its single coils, which leave nothing to tilt.)
    let tilted = opm_fit(&CalibrateParams {
        final_fit: calibrate::FinalFit::AllResponses,
        designed_tilt: calibrate::DesignedTilt::Auto,
        tilt_gain: true,
        ..Default::default()
    });
    let opm_truth = truth_records(&lab.opm);
    let ok_count =
        |results: &[ChannelResult]| results.iter().filter(|r| r.status == Status::Ok).count();
    let tilted_truth = compare::compare(&records(&tilted.results), &opm_truth, Alignment::None)?;
    let tilted_ok = ok_count(&tilted.results);
    let tilted_n = tilted
        .results
        .iter()
        .filter(|r| matches!(r.tilt, calibrate::TiltOutcome::Fitted { .. }))
        .count();
    let cad: Vec<Record> = lab.opm_cad.iter().filter_map(Record::nominal).collect();
    let vs_cad = compare::compare(&records(&joint.results), &cad, Alignment::Rigid)?;
    let default_cad = compare::compare(&records(&default_fit.results), &cad, Alignment::Rigid)?;
    let default_truth =
        compare::compare(&records(&default_fit.results), &opm_truth, Alignment::None)?;
    let default_ok = ok_count(&default_fit.results);
    // Joint against separate on the channels both estimate (each fit's `ok` channels differ: the
    // separate fit flags its worst ones `poor-fit`), and the check of the shared positions.
    let versus = joint::JointSeparate::new(&joint.results, &sep.results, &lab.opm);
    let cad_truth = compare::compare(&cad, &opm_truth, Alignment::None)?;

    // 5. Phantom localization with the CAD and the calibrated geometry (paper Fig. 6).
    step("localizing the phantom dipoles");
    let phantom_recordings = lab.phantom_recordings()?;
    let ph = lock_in(&phantom_recordings, line)?;
    let (ph_channels, sources) = (ph.channels.clone(), ph.excitations.clone());
    let data: Vec<Vec<f64>> = ph
        .values
        .iter()
        .map(|row| row.iter().map(|v| v.unwrap_or(f64::NAN)).collect())
        .collect();
    let geometry_of = |results: &[ChannelResult]| -> Vec<Option<SensorChannel>> {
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
    };
    let geometry_cal = geometry_of(&joint.results);
    let geometry_default = geometry_of(&default_fit.results);
    let geometry_cad: Vec<Option<SensorChannel>> = ph_channels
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
        .collect();
    // The phantom sits under the array (−y), on its concave (head) side. A planar array of
    // tangential channels fits a mirror dipole on the other side nearly as well; when the data
    // cannot tell the two apart, the side rule (the default, `Side::Head`) picks the head side.
    // The search is over the phantom's side only, as the paper's FieldTrip fit searched a grid in the
    // phantom's volume: the CAD cells' bounding box grown by 5 cm, cut at the lowest cell. Over the
    // whole box a mirror dipole above the array can win outright (gof 0.975 against the true side's
    // ~0.97 on paper-realistic seed 2024, separate geometry), with no rival left for the side rule.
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
    let region = dipole::SearchRegion::Box {
        min: low - margin,
        max: coilcal::Vec3::new(high.x + margin.x, low.y, high.z + margin.z),
    };
    let localize = |geometry: &[Option<SensorChannel>]| -> Result<Vec<io::DipoleRow>> {
        let mask: Vec<bool> = geometry.iter().map(Option::is_some).collect();
        let channels: Vec<SensorChannel> = geometry
            .iter()
            .map(|g| {
                g.unwrap_or_else(|| {
                    SensorChannel::new(coilcal::Vec3::zeros(), coilcal::Vec3::x(), 1.0)
                })
            })
            .collect();
        let params = DipoleParams {
            mask: Some(mask),
            region,
            ..Default::default()
        };
        sources
            .iter()
            .enumerate()
            .map(|(s, name)| {
                let y: Vec<f64> = data.iter().map(|row| row[s]).collect();
                let fit = dipole::localize(&channels, &y, &params)?;
                Ok(io::DipoleRow {
                    source: name.clone(),
                    position: fit.position,
                    moment: fit.moment,
                    gof: fit.gof,
                    sd_pos: fit.sd_position.unwrap_or(f64::NAN),
                    status: if fit.rivals.is_empty() {
                        "ok"
                    } else {
                        "side-rule"
                    }
                    .into(),
                })
            })
            .collect()
    };
    // The separate fit's geometry on the same channels (paper, Discussion: 3.3 mm joint, 4.0 separate).
    let geometry_sep = versus.separate_geometry(&ph_channels, &geometry_cal, &sep.results);
    let dip_sep = localize(&geometry_sep)?;
    let dip_cal = localize(&geometry_cal)?;
    let dip_cad = localize(&geometry_cad)?;
    let dip_default = localize(&geometry_default)?;
    tx.stage_dipoles(&out.join("dipoles.tsv"), &dip_cal)?;
    tx.stage_dipoles(&out.join("dipoles_cad.tsv"), &dip_cad)?;
    tx.stage_dipoles(&out.join("dipoles_separate.tsv"), &dip_sep)?;
    let dip_records = |rows: &[io::DipoleRow]| -> Vec<Record> {
        rows.iter()
            .map(|d| Record {
                name: d.source.clone(),
                position: d.position,
                axis: Some(d.moment.normalize()),
                gain: Some(d.moment.norm()),
                status: None,
            })
            .collect()
    };
    // The paper compares the dipole fits with the phantom's CAD (equal to the truth unless the
    // preset gives the hand-wound coils their own errors).
    let ph_truth: Vec<Record> = lab
        .phantom_cad
        .iter()
        .map(|p| Record {
            name: p.name.clone(),
            position: p.position,
            axis: Some(p.moment.normalize()),
            gain: Some(p.moment.norm()),
            status: None,
        })
        .collect();
    let ph_cal = compare::compare(&dip_records(&dip_cal), &ph_truth, Alignment::Rigid)?;
    let ph_cad = compare::compare(&dip_records(&dip_cad), &ph_truth, Alignment::Rigid)?;
    let ph_cal_raw = compare::compare(&dip_records(&dip_cal), &ph_truth, Alignment::None)?;
    let ph_sep = compare::compare(&dip_records(&dip_sep), &ph_truth, Alignment::Rigid)?;
    let ph_default = compare::compare(&dip_records(&dip_default), &ph_truth, Alignment::Rigid)?;

    // 6. The dataset itself, for the individual commands.
    step("writing the dataset");
    let dataset = out.join("dataset");
    tx.create_folder(&dataset)?;
    lab.stage_dataset(&mut tx, &dataset, Some(&exc_opm))?;
    let recordings = dataset.join("recordings");
    tx.create_folder(&recordings)?;
    coilcal::sim::recording::stage_synthesized(&mut tx, &recordings, &fluxgate_recordings)?;
    coilcal::sim::recording::stage_synthesized(&mut tx, &recordings, &opm_recordings)?;
    coilcal::sim::recording::stage_synthesized(&mut tx, &recordings, &phantom_recordings)?;

    // 7. Figures.
    step("drawing figures");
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
        &mut tx,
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
        &mut tx,
        out,
        &figures::Fig3 {
            coils: model.coils.clone(),
            homogeneous: pick("vsh_l1_m0")?,
            gradient: pick("vsh_l2_m2")?,
            lmax: model.lmax(),
        },
    )?;
    figs.push((f3p[1].clone(), format!("Coil currents (Eq. 7) for a homogeneous field and a transverse gradient at {:.1} nT peak, and the spectra of the fields they make (paper Fig. 3).", peak_fg * 1e9)));
    let f4 = figures::fig4_stages(
        &mut tx,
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
        &mut tx,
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
    let d3 = |rows: &[io::DipoleRow]| -> Vec<Dipole3d> {
        rows.iter()
            .map(|d| Dipole3d {
                position: to3(&d.position),
                moment: to3(&d.moment),
            })
            .collect()
    };
    let f6 = figures::fig6_phantom(
        &mut tx,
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
            calibrated: d3(&dip_cal),
            cad: d3(&dip_cad),
        },
    )?;
    figs.push((f6[1].clone(), "Phantom: the nine dipoles localized with the calibrated geometry (the paper's pipeline, joint) and with the CAD geometry, against their true positions (paper Fig. 6).".to_string()));
    let (f7, caption, _, _) = track::tracking(&mut tx, out, &lab, &model, &joint.results)?;
    figs.push((
        f7,
        format!("{caption} The calibration is the paper's pipeline's (joint, single coils last)."),
    ));
    if args.self_calibrate {
        step("self-calibrating the OPM array");
        let (f8, caption) =
            selfcal::figure(&mut tx, out, &lab.opm, &model, &assembled, &joint.results)?;
        figs.push((
            f8,
            format!("{caption} The mapping-based calibration is the paper's pipeline's (joint, single coils last)."),
        ));
    }

    // 8. The summary table, printed and in the report.
    step("writing the report");
    let final_fg = &stage_cmp[2].1;
    let summary = ReportTable {
        title: "The paper's results beside the simulation (rows with a paper value: the paper's pipeline, single coils last)".into(),
        header: ["quantity", "paper", "simulated"]
            .map(String::from)
            .to_vec(),
        rows: vec![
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
        ],
    };
    let stage_table = ReportTable {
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
    };
    let coil_table = ReportTable {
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
    };
    let exc_table = ReportTable {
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
    };
    bar.finish_and_clear();
    let returned = summary.clone();
    if !args.quiet {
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
            .chain([&coil_table, &exc_table, &stage_table, &summary])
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
    }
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
        &mut tx,
        &report,
        "coilcal demo",
        &intro,
        &[summary, stage_table, coil_table, exc_table]
            .into_iter()
            .chain(refinement)
            .collect::<Vec<_>>(),
        &figs,
    )?;
    crate::common::commit(tx, &inputs)?;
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

/// Lock-in of every recording (mains at `line` Hz), merged into one responses table.
fn lock_in(
    recordings: &[(String, coilcal::sim::recording::Synthesized)],
    line: f64,
) -> Result<io::Responses> {
    let opts = coilcal::lockin::LockinOptions {
        line_frequency: Some(line),
        ..Default::default()
    };
    let parts = recordings
        .iter()
        .map(|(name, s)| {
            Ok(coilcal::lockin::lockin(&s.recording, &opts)
                .with_context(|| format!("lock-in of the recording {name}"))?
                .responses)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(coilcal::lockin::merge(&parts)?)
}

/// Stages `results` as calibration.tsv at `path`, with the refined frame's scale (sd, centre) in
/// their position sd where given (`calibrate::add_frame_scale`).
fn stage_calibration(
    tx: &mut io::Outputs,
    path: &Path,
    results: &[ChannelResult],
    frame: Option<(f64, coilcal::Vec3)>,
) -> Result<()> {
    let mut results = results.to_vec();
    if let Some((sd, centre)) = frame {
        calibrate::add_frame_scale(&mut results, sd, &centre);
    }
    let rows: Vec<io::CalibrationRow> =
        results.iter().map(crate::common::calibration_row).collect();
    tx.stage_calibration(path, &rows)?;
    Ok(())
}
