//! One function per subcommand: read the inputs, call the library, print the report, write the output.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use std::f64::consts::PI;

use coilcal::calibrate::{self, CalibrateParams, Stage, Start, Status};
use coilcal::compare::{Alignment, Record};
use coilcal::currents::{self, CurrentsParams};
use coilcal::dipole::{self, DipoleParams, SensorChannel};
use coilcal::io::{self, fmt_num, CalibrationRow};
use coilcal::model::{self, poor_models, FitParams};
use coilcal::vsh::{self, Basis};
use coilcal::Vec3;
use rayon::prelude::*;

use crate::common::{
    calibration_row, check_dataset_folder, check_folder, check_output, check_outputs, commit,
    header_cell_error, load_model, median_of, peak_points, unit_check, UsageError,
};
use crate::report::{percent, sci, table};

/// The most rows `basis` writes (points × basis functions).
const MAX_BASIS_ROWS: usize = 1_000_000;

pub fn basis(points: &Path, lmax: usize, output: &Path) -> Result<()> {
    check_output(output, &[points])?;
    let basis = Basis::new(lmax)?;
    let pts = io::read_points(points)?;
    // Each row is held as text until the table is written (about 500 bytes).
    let count = pts.len() * basis.len();
    if count > MAX_BASIS_ROWS {
        let fits = (1..=lmax)
            .take_while(|&l| vsh::n_coeffs(l) * pts.len() <= MAX_BASIS_ROWS)
            .last();
        return Err(UsageError(format!(
            "--lmax {lmax} at the {} points of {} makes {count} rows (about {:.1} GB while they are written), more \
             than {MAX_BASIS_ROWS}: {}",
            pts.len(),
            points.display(),
            count as f64 * 500.0 / 1e9,
            match fits {
                Some(l) => format!("give --lmax {l} or less, or fewer points"),
                None => "give fewer points".to_string(),
            }
        ))
        .into());
    }
    let header: Vec<String> = ["x", "y", "z", "l", "m", "Bx", "By", "Bz"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut rows = Vec::with_capacity(pts.len() * basis.len());
    let mut w = vec![Vec3::zeros(); basis.len()];
    for p in &pts {
        basis.fields(p, &mut w);
        for (k, b) in w.iter().enumerate() {
            let (l, m) = vsh::degree_order(k);
            rows.push(vec![
                fmt_num(p.x),
                fmt_num(p.y),
                fmt_num(p.z),
                l.to_string(),
                m.to_string(),
                fmt_num(b.x),
                fmt_num(b.y),
                fmt_num(b.z),
            ]);
        }
    }
    let mut tx = io::Outputs::new();
    tx.stage_table(output, &header, &rows)?;
    commit(tx, &[points])?;
    crate::out!(
        "wrote {} basis functions at {} points to {}",
        basis.len(),
        pts.len(),
        output.display()
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
pub fn fit_model(
    mapping_path: &Path,
    lmax: &str,
    max_lmax: usize,
    folds: usize,
    origin: Option<[f64; 3]>,
    max_model_nrmse: f64,
    output: &Path,
    refine: Option<&crate::cmd::refine::RefineArgs>,
) -> Result<()> {
    let mut outputs = vec![output];
    outputs.extend(refine.and_then(|r| r.table.as_deref()));
    outputs.extend(refine.and_then(|r| r.sensor_table.as_deref()));
    check_outputs(&outputs, &[mapping_path])?;
    let fixed = match lmax {
        "auto" => None,
        text => Some(
            text.parse::<usize>()
                .ok()
                .filter(|l| (1..=vsh::MAX_LMAX).contains(l))
                .ok_or_else(|| {
                    UsageError(format!(
                        "--lmax must be a degree from 1 to {} (e.g. 5) or `auto`, got `{text}`",
                        vsh::MAX_LMAX
                    ))
                })?,
        ),
    };
    let mapping = io::read_mapping(mapping_path)?;
    if unit_check() {
        io::units::check_mapping(mapping_path, &mapping)?;
    }
    let origin = origin.map(|o| Vec3::new(o[0], o[1], o[2]));
    let lmax = if let Some(l) = fixed {
        l
    } else {
        let cv = model::cross_validate(&mapping, max_lmax, folds, origin)?;
        crate::out!(
            "cross-validation: {} folds over {}",
            cv.folds,
            if cv.by_placement {
                "placements"
            } else {
                "readings (no placement column)"
            }
        );
        let rows: Vec<Vec<String>> = cv
            .points
            .iter()
            .map(|p| {
                vec![
                    p.lmax.to_string(),
                    percent(p.fit_nrmse),
                    percent(p.cv_nrmse),
                    if p.lmax == cv.best {
                        "<- chosen".into()
                    } else {
                        String::new()
                    },
                ]
            })
            .collect();
        table(
            &[
                "lmax".into(),
                "fit nRMSE %".into(),
                "CV nRMSE %".into(),
                String::new(),
            ],
            &rows,
        );
        cv.best
    };
    let (model, report, refined) = match refine {
        None => {
            let (model, report) = model::fit(&mapping, &FitParams { lmax, origin })?;
            (model, report, None)
        }
        Some(args) => {
            let (model, report, refined) =
                crate::cmd::refine::run(mapping_path, &mapping, lmax, origin, folds, args)?;
            (model, report, Some(refined))
        }
    };
    crate::out!(
        "fitted {} coils with lmax {} ({} coefficients each) to {} readings; origin ({:.4}, {:.4}, {:.4}) m, reference radius {:.4} m",
        model.coils.len(),
        lmax,
        vsh::n_coeffs(lmax),
        report.points,
        model.origin.x,
        model.origin.y,
        model.origin.z,
        model.reference_radius
    );
    crate::out!(
        "condition number of the (scaled) mapping matrix S: {:.3e}",
        report.condition
    );
    let mut header = vec![
        "coil".to_string(),
        "nRMSE %".to_string(),
        "CV nRMSE %".to_string(),
    ];
    header.extend((1..=lmax).map(|l| format!("E(l={l}) %")));
    let cv = report.cv_nrmse.clone();
    let rows: Vec<Vec<String>> = model
        .coils
        .iter()
        .enumerate()
        .map(|(c, name)| {
            let mut row = vec![
                name.clone(),
                percent(report.nrmse[c]),
                cv.as_ref().map_or("n/a".into(), |v| percent(v[c])),
            ];
            row.extend(report.energy_share[c].iter().map(|e| percent(*e)));
            row
        })
        .collect();
    crate::out!(
        "per coil: fit error, cross-validated error (placements held out), and share of field energy per degree in the mapped ball:"
    );
    table(&header, &rows);
    // A model is only as good as its error away from the mapped points: judge it by the
    // cross-validated error, which an over-fitted model (too few placements for lmax) cannot hide.
    match &cv {
        None => {
            return Err(UsageError(format!(
                "{}: the mapping cannot support lmax {lmax}: with a tenth of its placements held out, the \
                 rest cannot determine the {} coefficients per coil, so the model's error away from the mapped \
                 points is unknown (its in-sample nRMSE says nothing); map more placements or lower --lmax \
                 (--lmax auto chooses by cross-validation)",
                mapping_path.display(),
                vsh::n_coeffs(lmax)
            ))
            .into())
        }
        Some(cv) => {
            let poor = poor_models(&model.coils, cv, max_model_nrmse);
            if !poor.is_empty() {
                return Err(UsageError(format!(
                    "{}: the models of {} of {} coils predict held-out placements worse than --max-model-nrmse \
                     {} %: {}; the mapping cannot support lmax {lmax} (too few placements, or placements that \
                     miss part of the volume). Map more placements, lower --lmax (--lmax auto chooses by \
                     cross-validation), or raise --max-model-nrmse if you accept it; nothing was written",
                    mapping_path.display(),
                    poor.len(),
                    model.coils.len(),
                    max_model_nrmse * 100.0,
                    poor.join(", ")
                ))
                .into());
            }
        }
    }
    let mut tx = io::Outputs::new();
    let mut file = model.to_file(&report);
    if let (Some(args), Some(refined)) = (refine, &refined) {
        file.fit.refinement = Some(refined.info.clone());
        if let Some(table_path) = &args.table {
            tx.stage_table(table_path, &refined.header, &refined.rows)?;
        }
        if let (Some(path), Some((header, rows))) = (&args.sensor_table, &refined.sensor) {
            tx.stage_table(path, header, rows)?;
        }
    }
    tx.stage_model(output, &file)?;
    commit(tx, &[mapping_path])?;
    crate::out!("wrote {}", output.display());
    if let Some(path) = refine.and_then(|r| r.table.as_deref()) {
        crate::out!("wrote {}", path.display());
    }
    if let Some(path) = refine.and_then(|r| r.sensor_table.as_deref()) {
        crate::out!("wrote {}", path.display());
    }
    Ok(())
}

pub fn currents(
    model_path: &Path,
    peak: f64,
    components: &str,
    max_current: Option<f64>,
    mapping: Option<&Path>,
    output: &Path,
) -> Result<()> {
    let mut inputs = vec![model_path];
    inputs.extend(mapping);
    check_output(output, &inputs)?;
    let model = load_model(model_path)?;
    let components = currents::parse_components(components, model.lmax())?;
    let (points, where_) = peak_points(&model, mapping)?;
    let report = currents::design(
        &model,
        &points,
        &CurrentsParams {
            components,
            peak,
            max_current,
        },
    )?;
    crate::out!(
        "condition number of the (energy-scaled) coil coefficient matrix B: {:.3e}",
        report.condition
    );
    crate::out!(
        "each excitation scaled to a peak of {} T over {where_}:",
        sci(peak)
    );
    let rows: Vec<Vec<String>> = report
        .designs
        .iter()
        .map(|d| {
            vec![
                d.name.clone(),
                vsh::component_name(d.l, d.m),
                percent(d.purity),
                sci(d.max_current),
            ]
        })
        .collect();
    table(
        &[
            "excitation".into(),
            "component".into(),
            "purity %".into(),
            "max |I| A".into(),
        ],
        &rows,
    );
    let exc = report.excitations(&model.coils, 1.0);
    let mut tx = io::Outputs::new();
    tx.stage_excitations(output, &exc)?;
    commit(tx, &inputs)?;
    crate::out!("wrote {}", output.display());
    Ok(())
}

pub struct CalibrateArgs<'a> {
    pub model: &'a Path,
    pub responses: &'a Path,
    pub excitations: Option<&'a Path>,
    pub channels: Option<&'a Path>,
    pub joint: bool,
    pub first_order_only: bool,
    pub final_fit: calibrate::FinalFit,
    pub designed_tilt: calibrate::DesignedTilt,
    pub tilt_gain: bool,
    pub keep_all_excitations: bool,
    pub max_excluded: usize,
    pub max_model_nrmse: f64,
    pub positions: Option<&'a Path>,
    /// `--fit-output`: fit.tsv, how each channel's final fit was made.
    pub fit_output: Option<&'a Path>,
    /// `--coil-scales` and its options.
    pub coil_scales: Option<crate::cmd::scales::ScaleOptions<'a>>,
    pub output: &'a Path,
}

/// The checks of a VSH model before calibrating: a warning without an error estimate, a refusal of
/// coils whose models fit worse than `max_model_nrmse`.
fn check_vsh_model(model_file: &io::ModelFile, path: &Path, max_model_nrmse: f64) -> Result<()> {
    if model_file.fit.error.is_none() {
        eprintln!(
            "warning: {} has no error estimate (fit.error; it was written by an older coilcal or by hand): \
             the uncertainties count the noise alone and the coil models' errors not at all, and the model is \
             judged by its in-sample fit; refit it with `coilcal fit-model` for honest uncertainties",
            path.display()
        );
    }
    // The frame's scale, which the mapping cannot tell: the positions share its dilation (their sd
    // include it, `calibrate::add_frame_scale`).
    if let Some((sd, _)) = coilcal::model::frame_scale(model_file) {
        crate::out!(
            "the model's frame has the mapping jig's scale, uncertain by {:.3} % (fit.refinement.scale_sd): \
             every position below shares one dilation of that size about the mapped placements' centre \
             ({:.3} mm at 10 cm from it), which the position sd include",
            sd * 100.0,
            sd * 0.1 * 1e3
        );
    }
    // The cross-validated error where the model has one (the in-sample nRMSE of an over-fitted model
    // is small), else the in-sample one.
    let errors = model::judged_errors(model_file);
    let poor = poor_models(&model_file.coils, &errors, max_model_nrmse);
    if !poor.is_empty() {
        return Err(UsageError(format!(
            "{}: the models of {} fit their mapping (cross-validated where the model says) worse than --max-model-nrmse {} %: {}; a poor model gives a \
             wrong calibration that looks right. Refit with another --lmax (try --lmax auto), check the mapping \
             of those coils, or raise --max-model-nrmse if you accept it",
            path.display(),
            poor.len(),
            fmt_num(max_model_nrmse * 100.0),
            poor.join(", ")
        ))
        .into());
    }
    Ok(())
}

/// The log lines of `--designed-tilt`: how many channels read their designed responses along a
/// fitted tilt, its median size, and why the others did not (one line per distinct reason; the
/// F-test's p-value left out of the reason so that `auto`'s rejections share one line).
fn tilt_summary(results: &[calibrate::ChannelResult]) {
    use calibrate::TiltOutcome;
    let mut angles: Vec<f64> = Vec::new();
    let mut reasons: Vec<(String, usize)> = Vec::new();
    for r in results {
        match &r.tilt {
            TiltOutcome::NotAsked => {}
            // The angle between g and g + t (t's part along g, with --tilt-gain, is a gain change).
            TiltOutcome::Fitted { tilt, .. } => {
                let n = r.gain_vector.normalize();
                let along = n.dot(tilt);
                angles.push((tilt - n * along).norm().atan2(r.gain() + along));
            }
            TiltOutcome::NotFitted { reason, .. } => {
                let key = reason
                    .split(" (F-test")
                    .next()
                    .unwrap_or(reason)
                    .to_string();
                match reasons.iter_mut().find(|(k, _)| *k == key) {
                    Some((_, n)) => *n += 1,
                    None => reasons.push((key, 1)),
                }
            }
        }
    }
    if angles.is_empty() && reasons.is_empty() {
        return;
    }
    angles.sort_by(f64::total_cmp);
    if !angles.is_empty() {
        crate::out!(
            "  {} channels read their designed excitations along a fitted tilt (median {:.2} deg from the single-coil axis)",
            angles.len(),
            angles[angles.len() / 2].to_degrees()
        );
    }
    for (why, n) in reasons {
        crate::out!("  {n} channels without a tilt: {why}");
    }
}

/// The log lines of `--final-fit auto`: how many channels were fitted on their single coils alone
/// and on every response, one line per distinct reason (its numbers left out, so that the groups
/// of one kind share a line).
fn final_fit_summary(results: &[calibrate::ChannelResult]) {
    use calibrate::FinalFitChoice;
    let mut reasons: Vec<(&str, String, usize)> = Vec::new();
    for r in results {
        let (kind, reason) = match &r.final_fit {
            FinalFitChoice::NotAsked => continue,
            FinalFitChoice::AllResponses { reason, .. } => ("every response", reason),
            FinalFitChoice::SingleCoils { reason, .. } => ("the single coils alone", reason),
        };
        if reason == "asked for" {
            continue;
        }
        let key = reason.split(" (").next().unwrap_or(reason).to_string();
        match reasons.iter_mut().find(|(k, w, _)| *k == kind && *w == key) {
            Some((_, _, n)) => *n += 1,
            None => reasons.push((kind, key, 1)),
        }
    }
    for (kind, why, n) in reasons {
        crate::out!("  {n} channels fitted on {kind}: {why}");
    }
}

pub fn calibrate(args: CalibrateArgs) -> Result<()> {
    if args.tilt_gain && args.designed_tilt == calibrate::DesignedTilt::Off {
        return Err(UsageError(
            "--tilt-gain is the gain part of the designed excitations' tilt and does nothing without it: give \
             --designed-tilt on or --designed-tilt auto with it, or leave --tilt-gain out"
                .into(),
        )
        .into());
    }
    let mut inputs = vec![args.model, args.responses];
    inputs.extend(args.excitations);
    inputs.extend(args.channels);
    let sd_path = io::sidecar_path(args.responses, "sd");
    inputs.push(&sd_path);
    // The --drives recordings: what is given and the sidecar read.
    let drives = args.coil_scales.as_ref().map_or(&[][..], |s| s.drives);
    let sidecars: Vec<PathBuf> = drives.iter().map(|p| io::raw::sidecar_json(p)).collect();
    inputs.extend(drives.iter().map(PathBuf::as_path));
    inputs.extend(sidecars.iter().map(PathBuf::as_path));
    let mut outputs = vec![args.output];
    outputs.extend(args.positions);
    outputs.extend(args.fit_output);
    outputs.extend(args.coil_scales.as_ref().and_then(|s| s.output));
    check_outputs(&outputs, &inputs)?;
    for o in &outputs {
        check_folder(o)?;
    }
    let loaded = crate::common::load_any_model(args.model)?;
    if let crate::common::LoadedModel::Vsh(b) = &loaded {
        check_vsh_model(&b.1, args.model, args.max_model_nrmse)?;
    } else {
        crate::out!(
            "  a geometric model has no first-order closed form (Eqs. 5-6): each sensor starts from its nominal \
             geometry in channels.tsv, or from a coarse search over the model's region (also where the fit from the \
             nominal geometry fails its residual test); with responses_sd.tsv each sensor's residual is tested \
             against the noise and the coils' stated model errors (geometry.json model_error, 0 if not stated), \
             which its uncertainty carries"
        );
    }
    let model = loaded.field();
    let responses = io::read_responses(args.responses)?;
    let excitations = args.excitations.map(io::read_excitations).transpose()?;
    // Names that must match across files, reported at their header cell.
    if let (Some(path), Some(exc)) = (args.excitations, &excitations) {
        if let Some(bad) = exc.coils.iter().find(|c| !model.coils().contains(c)) {
            return Err(header_cell_error(
                path,
                bad,
                format!("`{bad}` names a coil that the model {} does not have", args.model.display()),
                format!("the model's coils are {}; rename the column, or fit a model whose mapping has this coil", model.coils().join(", ")),
            )
            .into());
        }
    }
    let known = |name: &String| {
        model.coils().contains(name) || excitations.as_ref().is_some_and(|e| e.names.contains(name))
    };
    if let Some(bad) = responses.excitations.iter().find(|n| !known(n)) {
        return Err(header_cell_error(
            args.responses,
            bad,
            format!("`{bad}` is neither a coil of the model nor an excitation{}", match args.excitations {
                Some(p) => format!(" of {}", p.display()),
                None => String::new(),
            }),
            if args.excitations.is_some() {
                "rename the column to a coil or excitation name, or add the excitation to the excitations file".to_string()
            } else {
                "designed excitations (vsh_l1_m0, ...) need --excitations excitations.tsv, the file `coilcal currents` wrote".to_string()
            },
        )
        .into());
    }
    let channels = args.channels.map(io::read_channels).transpose()?;
    if let (Some(path), Some(chs), true) = (args.channels, &channels, unit_check()) {
        let nominal: Vec<Vec3> = chs.iter().filter_map(|c| c.nominal_position).collect();
        io::units::check_positions(path, "nominal channel positions", &nominal)?;
    }
    let assembled =
        calibrate::assemble(model, &responses, excitations.as_ref(), channels.as_deref())
            .with_context(|| {
                format!(
                    "{} (with {})",
                    args.responses.display(),
                    args.excitations
                        .map_or("no --excitations".to_string(), |e| e.display().to_string())
                )
            })?;
    for w in &assembled.warnings {
        eprintln!("warning: {w}");
    }
    let sessions = args
        .coil_scales
        .as_ref()
        .map(|_| crate::cmd::scales::sessions(&assembled, channels.as_deref()));
    // The tables are no longer needed: free them before the calibration's own allocations.
    drop((responses, channels, excitations));
    let params = CalibrateParams {
        stage: if args.first_order_only {
            Stage::FirstOrder
        } else {
            Stage::Full
        },
        joint: args.joint,
        final_fit: args.final_fit,
        designed_tilt: args.designed_tilt,
        tilt_gain: args.tilt_gain,
        ..Default::default()
    };
    let started = std::time::Instant::now();
    let robust = calibrate::RobustParams {
        max_excluded: if args.keep_all_excitations {
            0
        } else {
            args.max_excluded
        },
        check_consistency: !args.keep_all_excitations,
        ..Default::default()
    };
    let mut coil_scales = None;
    let mut calibration = match (&args.coil_scales, &sessions) {
        (Some(options), Some(sessions)) => {
            // The joint estimate calibrates with every excitation as given (no search for broken ones).
            let (results, scales) =
                crate::cmd::scales::run(model, &assembled, sessions, params.clone(), options)?;
            coil_scales = Some(scales);
            calibrate::Calibration {
                results,
                excluded: Vec::new(),
                inconsistent: Vec::new(),
                limit_reached: None,
            }
        }
        _ => calibrate::calibrate_robust(
            model,
            &assembled.excitations,
            &assembled.channels,
            &params,
            &robust,
        ),
    };
    if let Some((sd, centre)) = match &loaded {
        crate::common::LoadedModel::Vsh(b) => coilcal::model::frame_scale(&b.1),
        _ => None,
    } {
        calibrate::add_frame_scale(&mut calibration.results, sd, &centre);
    }
    let elapsed = started.elapsed();
    let through = args
        .excitations
        .map_or("the excitations".to_string(), |p| p.display().to_string());
    for x in &calibration.inconsistent {
        eprintln!(
            "warning: excitation {} reads {:.3} x what the single-coil responses predict through {through} \
             (median over {} channels; within {:.1} % expected from noise and drift): a wrong drive amplitude or \
             wrong currents in {through}; left out (--keep-all-excitations keeps it)",
            x.name,
            x.ratio,
            x.channels,
            100.0 * x.tolerance
        );
    }
    for x in &calibration.excluded {
        // The score is the relative prediction error R_e (robust.rs): shown in %, with a precision
        // that suits its size, never rounded to "0 times".
        let pct = 100.0 * x.score;
        let shown = if pct >= 10.0 {
            format!("{pct:.0} %")
        } else if pct >= 0.1 {
            format!("{pct:.2} %")
        } else {
            format!("{pct:.1e} %")
        };
        eprintln!(
            "warning: excitation {} looks broken and was left out: the other excitations predict its responses \
             with a median error of {shown} of their size (a healthy one: a few %); check that coil's connector and \
             drive (--keep-all-excitations keeps it)",
            x.name
        );
    }
    if let Some(x) = &calibration.limit_reached {
        let spoiled = calibration
            .results
            .iter()
            .filter(|r| {
                r.message
                    .as_deref()
                    .is_some_and(|m| m.contains("was kept: the limit"))
            })
            .count();
        eprintln!(
            "warning: excitation {} also looks broken (the others predict its responses with a median error of {:.0} %) \
             but was kept: the limit of --max-excluded {} excitations was reached; {spoiled} channels that depend on it \
             are poor-fit. Check the coils' connectors and drives, or raise --max-excluded",
            x.name,
            100.0 * x.score,
            robust.max_excluded
        );
    }
    let results = calibration.results;
    let rows: Vec<CalibrationRow> = results.iter().map(calibration_row).collect();
    let ok = results.iter().filter(|r| r.status == Status::Ok).count();
    crate::out!(
        "calibrated {ok} of {} channels ({}, {}) in {:.1} ms",
        results.len(),
        match (args.first_order_only, model.vsh().is_some()) {
            (true, true) => "first-order estimate only",
            (false, true) => "first-order start, then full fit",
            (true, false) => "the start only",
            (false, false) => "full fit from the start below",
        },
        if args.joint {
            "channels of a sensor share a position"
        } else {
            "channels fitted separately"
        },
        elapsed.as_secs_f64() * 1e3
    );
    let starts = [
        (
            Start::FirstOrder,
            "first-order estimate from the recorded excitations",
        ),
        (
            Start::VirtualFirstOrder,
            "first-order estimate from virtual excitations (combinations of the recorded ones)",
        ),
        (Start::Nominal, "nominal geometry of channels.tsv"),
        (
            Start::Search,
            "best points of a coarse search over the model's region",
        ),
    ];
    for (kind, what) in starts {
        let n = results.iter().filter(|r| r.start == kind).count();
        if n > 0 {
            crate::out!("  {n} started from the {what}");
        }
    }
    tilt_summary(&results);
    final_fit_summary(&results);
    let good: Vec<&calibrate::ChannelResult> =
        results.iter().filter(|r| r.status == Status::Ok).collect();
    if !good.is_empty() && !args.first_order_only {
        let med = |f: &dyn Fn(&calibrate::ChannelResult) -> f64| median_of(&good, f);
        crate::out!(
            "  median one-sigma uncertainty: position {:.3} mm, axis {:.4} deg, gain {:.4} %; median relative residual {:.2e}",
            med(&|r| r.sd_pos) * 1e3,
            med(&|r| r.sd_angle).to_degrees(),
            med(&|r| r.sd_gain) * 100.0,
            med(&|r| r.rel_residual)
        );
    }
    // Failures, one line per distinct reason.
    // Indexed by (status, message), not searched: 10^5 failures with distinct messages stay linear.
    let mut reasons: Vec<(Status, &str, Vec<&str>)> = Vec::new();
    let mut reason_index = std::collections::HashMap::new();
    for r in results.iter().filter(|r| r.status != Status::Ok) {
        let msg = r.message.as_deref().unwrap_or_default();
        let i = *reason_index
            .entry((r.status.as_str(), msg))
            .or_insert_with(|| {
                reasons.push((r.status, msg, Vec::new()));
                reasons.len() - 1
            });
        reasons[i].2.push(&r.channel);
    }
    for (status, msg, chans) in &reasons {
        let list = if chans.len() > 6 {
            format!("{} and {} more", chans[..6].join(", "), chans.len() - 6)
        } else {
            chans.join(", ")
        };
        eprintln!("{}: {list}: {msg}", status.as_str());
    }
    if ok == 0 && !results.is_empty() {
        return Err(anyhow::anyhow!(
            "no channel could be calibrated (see the reasons above); nothing was written"
        ));
    }
    // calibration.tsv and positions.tsv together or neither.
    let mut tx = io::Outputs::new();
    tx.stage_calibration(args.output, &rows)?;
    if let Some(p) = args.positions {
        tx.stage_positions(p, &rows, None, io::export::LengthUnit::Metre)?;
    }
    if let Some(p) = args.fit_output {
        let header: Vec<String> = calibrate::ChannelResult::FIT_HEADER
            .iter()
            .map(|h| h.to_string())
            .collect();
        let rows: Vec<Vec<String>> = results.iter().map(|r| r.fit_row()).collect();
        tx.stage_table(p, &header, &rows)?;
    }
    if let (Some(p), Some(scales)) = (
        args.coil_scales.as_ref().and_then(|s| s.output),
        &coil_scales,
    ) {
        let header: Vec<String> = calibrate::scales::CoilScale::HEADER
            .iter()
            .map(|h| h.to_string())
            .collect();
        let rows: Vec<Vec<String>> = scales.iter().map(|s| s.row()).collect();
        tx.stage_table(p, &header, &rows)?;
    }
    commit(tx, &inputs)?;
    for o in &outputs {
        crate::out!("wrote {}", o.display());
    }
    Ok(())
}

/// Sensor geometry for the dipole fit, from calibration.tsv (status ok rows) or channels.tsv (the
/// nominal geometry, with one gain for all).
fn read_sensors(path: &Path, gain: Option<f64>) -> Result<Vec<(String, SensorChannel)>> {
    let table = io::Table::read(path)?;
    if table.column("gain").is_some() {
        let rows = io::read_calibration(path)?;
        let skipped: Vec<&str> = rows
            .iter()
            .filter(|r| r.status != "ok")
            .map(|r| r.channel.as_str())
            .collect();
        if !skipped.is_empty() {
            eprintln!(
                "warning: {} channels without status ok are left out: {}",
                skipped.len(),
                skipped.join(", ")
            );
        }
        Ok(rows
            .iter()
            .filter(|r| r.status == "ok")
            .map(|r| {
                (
                    r.channel.clone(),
                    SensorChannel::new(r.position, r.axis, gain.unwrap_or(r.gain)),
                )
            })
            .collect())
    } else {
        let gain = gain.ok_or_else(|| {
            UsageError(format!(
                "{} has no gain column (a channels.tsv with the nominal geometry): pass --gain V/T, the nominal gain",
                path.display()
            ))
        })?;
        let rows = io::read_channels(path)?;
        let mut out = Vec::new();
        for r in rows.iter().filter(|r| !r.bad) {
            match (r.nominal_position, r.nominal_axis) {
                (Some(p), Some(n)) => out.push((r.channel.clone(), SensorChannel::new(p, n, gain))),
                _ => eprintln!(
                    "warning: channel {} has no nominal geometry in {}; left out",
                    r.channel,
                    path.display()
                ),
            }
        }
        Ok(out)
    }
}

/// A source's fit and the channels rejected as outliers on the way, or why it failed.
type SourceFit = Result<(dipole::DipoleFit, Vec<String>), coilcal::Error>;

pub struct LocalizeArgs<'a> {
    pub sensors: &'a Path,
    pub phantom: &'a Path,
    pub gain: Option<f64>,
    pub min_gof: f64,
    pub exclude: &'a [String],
    pub reject_outliers: Option<f64>,
    pub region: Option<&'a [f64]>,
    pub side: dipole::Side,
    pub output: &'a Path,
}

/// The side rule as the user wrote it.
fn side_text(side: dipole::Side) -> String {
    match side {
        dipole::Side::Head => "head".into(),
        dipole::Side::Away => "away".into(),
        dipole::Side::BestFit => "best-fit".into(),
        dipole::Side::Toward(d) => format!("{},{},{}", d.x, d.y, d.z),
    }
}

pub fn localize(args: LocalizeArgs) -> Result<()> {
    check_output(args.output, &[args.sensors, args.phantom])?;
    check_folder(args.output)?;
    if !(0.0..=1.0).contains(&args.min_gof) {
        return Err(UsageError(format!(
            "--min-gof must be between 0 and 1, got {}",
            args.min_gof
        ))
        .into());
    }
    if let Some(g) = args.gain {
        if !(g.is_finite() && g > 0.0) {
            return Err(
                UsageError(format!("--gain must be a positive gain in V/T, got {g}")).into(),
            );
        }
    }
    if let Some(k) = args.reject_outliers {
        dipole::check_rejection_factor(k)
            .map_err(|e| UsageError(format!("--reject-outliers: {e}")))?;
    }
    if let dipole::Side::Toward(d) = args.side {
        if !(d.iter().all(|v| v.is_finite()) && d.norm() > 0.0) {
            return Err(UsageError(format!(
                "--side {}: a direction must be finite and not zero",
                side_text(args.side)
            ))
            .into());
        }
    }
    let region = match args.region {
        None => dipole::SearchRegion::SensorBox { margin: 0.05 },
        Some(b) if b.len() != 6 => {
            return Err(UsageError(format!(
                "--region takes six numbers xmin,ymin,zmin,xmax,ymax,zmax (m), got {}",
                b.len()
            ))
            .into());
        }
        Some(b) => {
            let (min, max) = (Vec3::new(b[0], b[1], b[2]), Vec3::new(b[3], b[4], b[5]));
            if b.iter().any(|v| !v.is_finite()) {
                return Err(UsageError(format!(
                    "--region {}: every bound must be a finite number (m)",
                    b.iter()
                        .map(|v| v.to_string())
                        .collect::<Vec<_>>()
                        .join(",")
                ))
                .into());
            }
            if let Some(k) = (0..3).find(|&k| min[k] >= max[k]) {
                return Err(UsageError(format!(
                    "--region: the {} minimum {} m is not below its maximum {} m (the order is \
                     xmin,ymin,zmin,xmax,ymax,zmax)",
                    ["x", "y", "z"][k],
                    min[k],
                    max[k]
                ))
                .into());
            }
            dipole::SearchRegion::Box { min, max }
        }
    };
    let sensors = read_sensors(args.sensors, args.gain)?;
    if unit_check() {
        let points: Vec<Vec3> = sensors.iter().map(|(_, s)| s.position).collect();
        io::units::check_positions(args.sensors, "sensor positions", &points)?;
    }
    let phantom = io::read_responses(args.phantom)?;
    let names: Vec<&str> = sensors.iter().map(|(n, _)| n.as_str()).collect();
    for (name, found) in args
        .exclude
        .iter()
        .zip(dipole::match_names(args.exclude, &names))
    {
        if found.is_none() {
            eprintln!("warning: --exclude names {name}, which is not among the sensors");
        }
    }
    let unknown: Vec<&str> = phantom
        .channels
        .iter()
        .zip(dipole::match_names(&phantom.channels, &names))
        .filter(|(_, f)| f.is_none())
        .map(|(c, _)| c.as_str())
        .collect();
    if !unknown.is_empty() {
        eprintln!(
            "warning: phantom channels without sensor geometry are left out: {}",
            unknown.join(", ")
        );
    }
    let channels: Vec<SensorChannel> = sensors.iter().map(|(_, s)| *s).collect();
    let row_of: Vec<Option<usize>> = dipole::match_names(&names, &phantom.channels);
    let excluded = dipole::match_names(&names, args.exclude);
    let mask: Vec<bool> = excluded.iter().map(Option::is_none).collect();
    // Fewer channels than parameters is bad input whatever the data; as many leaves no check.
    let usable = (0..channels.len())
        .filter(|&i| mask[i] && row_of[i].is_some())
        .count();
    if usable < 6 {
        return Err(UsageError(format!(
            "{} and {} share {usable} channels (after --exclude); a dipole has 6 parameters, so at \
             least 6 channels are needed, and more than 6 for the goodness of fit to mean anything",
            args.phantom.display(),
            args.sensors.display()
        ))
        .into());
    }
    let fits: Vec<(String, SourceFit)> = phantom
        .excitations
        .par_iter()
        .enumerate()
        .map(|(s, source)| {
            let data: Vec<f64> = row_of
                .iter()
                .map(|r| r.and_then(|i| phantom.values[i][s]).unwrap_or(f64::NAN))
                .collect();
            let params = DipoleParams {
                mask: Some(mask.clone()),
                min_gof: args.min_gof,
                region,
                side: args.side,
                ..Default::default()
            };
            let result = match args.reject_outliers {
                None => dipole::localize(&channels, &data, &params).map(|f| (f, Vec::new())),
                Some(k) => {
                    dipole::localize_rejecting(&channels, &data, &params, k).map(|(f, rejected)| {
                        let names = rejected.iter().map(|&i| sensors[i].0.clone()).collect();
                        (f, names)
                    })
                }
            };
            (source.clone(), result)
        })
        .collect();
    let mut rows = Vec::new();
    let mut table_rows = Vec::new();
    let mut failed = 0;
    let mut bad_input = 0;
    let mm = |p: &Vec3| format!("({:.2}, {:.2}, {:.2}) mm", p.x * 1e3, p.y * 1e3, p.z * 1e3);
    for (source, result) in &fits {
        match result {
            Ok((fit, rejected)) => {
                if !rejected.is_empty() {
                    eprintln!(
                        "{source}: rejected outlier channels {}",
                        rejected.join(", ")
                    );
                }
                let status = if fit.dof == 0 {
                    eprintln!(
                        "warning: {source}: fitted with 6 channels for 6 parameters; any data fit \
                         exactly, so its gof {:.4} means nothing (status no-dof)",
                        fit.gof
                    );
                    "no-dof"
                } else if fit.at_region_boundary {
                    eprintln!(
                        "warning: {source}: the fit at {} is on the boundary of the search \
                         region; it would fit better outside (status region-boundary): widen \
                         --region if the source can be there",
                        mm(&fit.position)
                    );
                    "region-boundary"
                } else if !fit.rivals.is_empty() {
                    let others: Vec<String> = fit
                        .rivals
                        .iter()
                        .map(|r| format!("{} (gof {:.4})", mm(&r.position), r.gof))
                        .collect();
                    eprintln!(
                        "warning: {source}: the data fit equally well at {} (gof {:.4}) and at {} \
                         — mirror images through the array; --side {} chose {} (status \
                         side-rule)",
                        mm(&fit.position),
                        fit.gof,
                        others.join(" and "),
                        side_text(args.side),
                        mm(&fit.position)
                    );
                    "side-rule"
                } else {
                    "ok"
                };
                table_rows.push(vec![
                    source.clone(),
                    format!("{:.2}", fit.position.x * 1e3),
                    format!("{:.2}", fit.position.y * 1e3),
                    format!("{:.2}", fit.position.z * 1e3),
                    sci(fit.moment.norm()),
                    format!("{:.4}", fit.gof),
                    fit.sd_position
                        .map_or("n/a".into(), |s| format!("{:.3}", s * 1e3)),
                    fit.used.iter().filter(|u| **u).count().to_string(),
                    status.to_string(),
                ]);
                rows.push(io::DipoleRow {
                    source: source.clone(),
                    position: fit.position,
                    moment: fit.moment,
                    gof: fit.gof,
                    sd_pos: fit.sd_position.unwrap_or(f64::NAN),
                    status: status.into(),
                });
            }
            Err(e) => {
                failed += 1;
                if matches!(
                    e,
                    coilcal::Error::NotEnoughData(_)
                        | coilcal::Error::InvalidOption(_)
                        | coilcal::Error::Inconsistent(_)
                ) {
                    bad_input += 1;
                }
                let hint = if matches!(e, coilcal::Error::Unidentifiable(_)) {
                    " (pass --side X,Y,Z, the direction from the array toward the sources)"
                } else {
                    ""
                };
                eprintln!("{source}: not localized: {e}{hint}");
                rows.push(io::DipoleRow {
                    source: source.clone(),
                    position: Vec3::repeat(f64::NAN),
                    moment: Vec3::repeat(f64::NAN),
                    gof: f64::NAN,
                    sd_pos: f64::NAN,
                    status: "not-localized".into(),
                });
            }
        }
    }
    crate::out!(
        "localized {} of {} sources with {} sensors:",
        fits.len() - failed,
        fits.len(),
        channels.len()
    );
    table(
        &[
            "source", "x mm", "y mm", "z mm", "|m| A m2", "gof", "sd mm", "channels", "status",
        ]
        .map(String::from),
        &table_rows,
    );
    if failed == fits.len() {
        let msg = "no source could be localized (see the reasons above); nothing was written";
        if bad_input == failed {
            return Err(UsageError(msg.into()).into());
        }
        return Err(anyhow::anyhow!(msg));
    }
    let mut tx = io::Outputs::new();
    tx.stage_dipoles(args.output, &rows)?;
    commit(tx, &[args.sensors, args.phantom])?;
    crate::out!("wrote {}", args.output.display());
    Ok(())
}

/// Records of a calibration or dipole table, recognised by its `channel` or `source` column.
fn read_records(path: &Path) -> Result<Vec<Record>> {
    let table = io::Table::read(path)?;
    if table.column("source").is_some() {
        Ok(io::read_dipoles(path)?
            .into_iter()
            .map(|d| Record {
                name: d.source,
                position: d.position,
                axis: (d.moment.norm() > 0.0).then(|| d.moment.normalize()),
                gain: Some(d.moment.norm()),
                status: Some(d.status),
            })
            .collect())
    } else if table.column("gain").is_some() {
        Ok(io::read_calibration(path)?
            .into_iter()
            .map(|r| Record {
                name: r.channel,
                position: r.position,
                axis: Some(r.axis),
                gain: Some(r.gain),
                status: Some(r.status),
            })
            .collect())
    } else {
        Ok(io::read_channels(path)?
            .iter()
            .filter_map(Record::nominal)
            .collect())
    }
}

pub fn compare(
    estimated: &Path,
    reference: &Path,
    alignment: Alignment,
    output: Option<&Path>,
) -> Result<()> {
    if let Some(o) = output {
        check_output(o, &[estimated, reference])?;
    }
    let est = read_records(estimated)?;
    let reference_records = read_records(reference)?;
    let c = coilcal::compare::compare(&est, &reference_records, alignment)?;
    if !c.unmatched.0.is_empty() {
        eprintln!(
            "warning: not in {}: {}",
            reference.display(),
            c.unmatched.0.join(", ")
        );
    }
    if !c.unmatched.1.is_empty() {
        eprintln!(
            "warning: not in {}: {}",
            estimated.display(),
            c.unmatched.1.join(", ")
        );
    }
    let (no_est, no_ref) = &c.no_position;
    for (list, file) in [(no_est, estimated), (no_ref, reference)] {
        if !list.is_empty() {
            eprintln!(
                "warning: {} rows without a position (n/a) in {} are not compared: {}",
                list.len(),
                file.display(),
                list.join(", ")
            );
        }
    }
    if !c.excluded.is_empty() {
        let named: Vec<String> = c
            .excluded
            .iter()
            .map(|(n, s)| format!("{n} ({s})"))
            .collect();
        eprintln!(
            "warning: {} rows of {} whose status is not ok are left out of the alignment and the \
             summary: {}",
            c.excluded.len(),
            estimated.display(),
            named.join(", ")
        );
    }
    if alignment != Alignment::None {
        crate::out!(
            "aligned {} to {} ({}): rotation {:.3} deg, translation {:.2} mm, scale {:.5}, residual RMS {:.3} mm",
            estimated.display(),
            reference.display(),
            if alignment == Alignment::Rigid { "rigid" } else { "similarity" },
            c.transform.angle().to_degrees(),
            c.transform.translation.norm() * 1e3,
            c.transform.scale,
            c.transform.rms * 1e3
        );
    }
    let opt = |v: Option<f64>, f: f64, d: usize| {
        v.map_or("n/a".to_string(), |x| format!("{:.*}", d, x * f))
    };
    let rows: Vec<Vec<String>> = c
        .errors
        .iter()
        .map(|e| {
            vec![
                e.name.clone(),
                format!("{:.3}", e.position * 1e3),
                opt(e.angle, 180.0 / PI, 3),
                opt(e.gain, 100.0, 3),
                e.status.clone(),
            ]
        })
        .collect();
    let header = ["name", "position mm", "angle deg", "gain %", "status"].map(String::from);
    table(&header, &rows);
    let stats = [
        ("position mm", c.position(), 1e3),
        ("angle deg", c.angle(), 180.0 / PI),
        ("gain %", c.gain(), 100.0),
    ];
    let summary: Vec<Vec<String>> = stats
        .iter()
        .filter(|(_, s, _)| s.count > 0)
        .map(|(n, s, f)| {
            vec![
                n.to_string(),
                format!("{:.3}", s.mean * f),
                format!("{:.3}", s.rms * f),
                format!("{:.3}", s.max * f),
                s.count.to_string(),
            ]
        })
        .collect();
    crate::out!(
        "summary over the {} rows with status ok{}:",
        c.errors.len() - c.excluded.len(),
        if c.excluded.is_empty() && no_est.is_empty() && no_ref.is_empty() {
            String::new()
        } else {
            format!(
                " ({} not ok and {} without a position left out)",
                c.excluded.len(),
                no_est.len() + no_ref.len()
            )
        }
    );
    table(
        &["error", "mean", "RMS", "max", "n"].map(String::from),
        &summary,
    );
    if let Some(o) = output {
        let header: Vec<String> = ["name", "position", "angle", "gain"]
            .map(String::from)
            .to_vec();
        let lines: Vec<Vec<String>> = c
            .errors
            .iter()
            .map(|e| {
                vec![
                    e.name.clone(),
                    fmt_num(e.position),
                    fmt_num(e.angle.unwrap_or(f64::NAN)),
                    fmt_num(e.gain.unwrap_or(f64::NAN)),
                ]
            })
            .collect();
        let mut tx = io::Outputs::new();
        tx.stage_table(o, &header, &lines)?;
        commit(tx, &[estimated, reference])?;
        crate::out!("wrote {} (SI: m, rad, relative)", o.display());
    }
    Ok(())
}

pub fn simulate(
    preset: coilcal::sim::paper::Preset,
    config: Option<&Path>,
    seed: Option<u64>,
    excitations: Option<&Path>,
    motion: bool,
    output: &Path,
) -> Result<()> {
    let inputs: Vec<&Path> = config.into_iter().chain(excitations).collect();
    check_dataset_folder(output, &inputs)?;
    let config = crate::demo::load_preset_config(preset, config, seed)?;
    let exc = excitations.map(io::read_excitations).transpose()?;
    let lab = coilcal::sim::paper::PaperLab::new(&config)?;
    // The whole dataset or nothing: a failure part-way leaves an old dataset as it was.
    let mut tx = io::Outputs::new();
    tx.create_folder(output)?;
    lab.stage_dataset(&mut tx, output, exc.as_ref())?;
    let recordings = output.join("recordings");
    tx.create_folder(&recordings)?;
    let written = coilcal::sim::recording::stage_recordings(
        &mut tx,
        &recordings,
        &lab,
        exc.as_ref(),
        motion,
    )?;
    commit(tx, &inputs)?;
    crate::out!(
        "simulated the paper's lab (seed {}): {} coils, {} mapping readings, {} OPM and {} fluxgate channels, {} phantom dipoles",
        config.seed,
        lab.coils.names.len(),
        lab.mapping.positions.len(),
        lab.opm.len(),
        lab.fluxgate.len(),
        lab.phantom.len()
    );
    crate::out!(
        "raw recordings (NAME.npy + NAME.json, {} Hz) in {}: {}{}",
        config.recording.sampling_frequency,
        recordings.display(),
        written.join(", "),
        if motion { " (+ trajectory.tsv)" } else { "" }
    );
    crate::out!("wrote the dataset to {}", output.display());
    Ok(())
}

pub struct LockinArgs<'a> {
    pub recording: &'a Path,
    pub line_frequency: &'a str,
    pub harmonics: usize,
    pub no_slope: bool,
    pub amplitude_slope: coilcal::lockin::AmplitudeSlope,
    pub min_correlation: Option<f64>,
    pub allow_line_collision: bool,
    pub output: &'a Path,
}

pub fn lockin(args: LockinArgs) -> Result<()> {
    let sidecar = io::raw::sidecar_json(args.recording);
    let inputs = [args.recording, sidecar.as_path()];
    // Every file lockin writes: NAME, NAME_sd, NAME_quadrature (and the NAME_quadrature_sd it removes).
    let sd = io::sidecar_path(args.output, "sd");
    let quadrature = io::sidecar_path(args.output, "quadrature");
    let quadrature_sd = io::sidecar_path(&quadrature, "sd");
    check_outputs(&[args.output, &sd, &quadrature, &quadrature_sd], &inputs)?;
    check_folder(args.output)?;
    let line_frequency = match args.line_frequency {
        "none" => None,
        text => Some(text.parse::<f64>().ok().filter(|f| f.is_finite() && *f > 0.0).ok_or_else(|| {
            UsageError(format!("--line-frequency must be a frequency in Hz (50, 60) or `none`, got `{text}`"))
        })?),
    };
    if let Some(c) = args.min_correlation {
        if !(-1.0..=1.0).contains(&c) {
            return Err(UsageError(format!(
                "--min-correlation must be between -1 and 1, got {}",
                fmt_num(c)
            ))
            .into());
        }
    }
    let rec = io::read_recording(args.recording)?;
    let options = coilcal::lockin::LockinOptions {
        line_frequency,
        harmonics: args.harmonics,
        slope: !args.no_slope,
        allow_line_collision: args.allow_line_collision,
        amplitude_slope: args.amplitude_slope,
    };
    let mut result = coilcal::lockin::lockin(&rec, &options)
        .with_context(|| format!("lock-in detection of {}", args.recording.display()))?;
    for w in result
        .windows
        .iter()
        .filter(|w| !w.line_collisions.is_empty())
    {
        let at: Vec<String> = w.line_collisions.iter().map(|f| fmt_num(*f)).collect();
        eprintln!(
            "warning: excitation {} is driven at the mains frequency {} Hz (accepted with --allow-line-collision): \
             its responses include the mains pickup there",
            w.excitation,
            at.join(", ")
        );
    }
    crate::out!(
        "{} channels, {} excitations, {:.1} s at {} Hz:",
        rec.channels.len(),
        rec.excitations.len(),
        rec.duration(),
        rec.sampling_frequency
    );
    let rows: Vec<Vec<String>> = result
        .windows
        .iter()
        .map(|w| {
            vec![
                w.excitation.clone(),
                format!("{}", w.samples.len()),
                w.terms.to_string(),
                if w.concurrent.is_empty() {
                    "-".into()
                } else {
                    w.concurrent.join(",")
                },
                sci(w.condition),
                format!("{:.2}", w.phase_lag.to_degrees()),
            ]
        })
        .collect();
    table(
        &[
            "excitation",
            "samples",
            "terms",
            "concurrent drives",
            "condition",
            "phase lag (deg)",
        ]
        .map(String::from),
        &rows,
    );
    if let Some(min) = args.min_correlation {
        let low = result.low_correlation(min);
        for &(c, e) in &low {
            eprintln!(
                "warning: {} / {}: correlation {:.3} with the drive reference is below --min-correlation {min}; response set to n/a",
                rec.channels[c],
                rec.excitations[e].name,
                result.diagnostics[c][e].reference_correlation
            );
            result.responses.values[c][e] = None;
            if let Some(sd) = result.responses.sd.as_mut() {
                sd[c][e] = None;
            }
            result.quadrature.values[c][e] = None;
        }
    }
    let mut tx = io::Outputs::new();
    tx.stage_responses(args.output, &result.responses)?;
    tx.stage_responses(&quadrature, &result.quadrature)?;
    commit(tx, &inputs)?;
    crate::out!(
        "wrote {} (+ _sd and _quadrature: one-sigma errors and out-of-phase amplitudes)",
        args.output.display()
    );
    Ok(())
}
