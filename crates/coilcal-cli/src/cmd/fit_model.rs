//! `coilcal fit-model`: VSH models of every coil fitted to a reference-magnetometer mapping (Eq. 4),
//! optionally with placement refinement (`refine`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use coilcal::io;
use coilcal::jobs::fit_model::{self as job, Lmax};
use coilcal::vsh;
use coilcal::{Refused, Vec3};

use super::options::{degree_parser, non_negative, parse_vec3};
use super::refine;
use crate::common::{check_outputs, commit, unit_check, UsageError};
use crate::report::{percent, table};

/// The options of `fit-model`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The mapping (mapping.tsv).
    mapping: PathBuf,
    /// Highest degree, or `auto` to choose it by cross-validation over placements.
    #[arg(long, default_value = "5")]
    lmax: String,
    /// Largest degree tried by `--lmax auto` (1 to 60).
    #[arg(long, default_value_t = 10, value_parser = degree_parser())]
    max_lmax: usize,
    /// Number of cross-validation folds for `--lmax auto` (at least 2; at most one per placement).
    #[arg(long, default_value_t = 10, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(2..))]
    folds: usize,
    /// Expansion origin x,y,z (m); default: the mean of the reading positions.
    #[arg(long, value_parser = parse_vec3)]
    origin: Option<[f64; 3]>,
    /// Refuse a model whose cross-validated nRMSE (readings held out by placement) exceeds this
    /// fraction for any coil: the error to expect away from the mapped points.
    #[arg(long, default_value_t = 0.05, value_parser = non_negative)]
    max_model_nrmse: f64,
    /// Estimate each placement's pose error (3 translations, 3 rotations) jointly with the
    /// coefficients; needs the mapping's `placement` column.
    #[arg(long)]
    refine_placements: bool,
    /// Prior sd of a placement's correction, per axis: `POSITION,ANGLE` with units, e.g. `1mm,1deg`.
    #[arg(long, default_value = "1mm,1deg", value_parser = refine::parse_pose_prior, requires = "refine_placements")]
    pose_prior: (f64, f64),
    /// Hold this placement at its nominal pose (the gauge); default: mean correction zero.
    #[arg(long, requires = "refine_placements")]
    reference_placement: Option<String>,
    /// Write the pose corrections, one row per placement (placements.tsv, FORMATS.md).
    #[arg(long, requires = "refine_placements")]
    placements_output: Option<PathBuf>,
    /// Also estimate the reference magnetometer's own element offsets, axis tilts and relative
    /// gains (the same probe, readings in the same order, in every placement).
    #[arg(long, requires = "refine_placements")]
    refine_sensor: bool,
    /// Prior sd of an element's correction: `POSITION,ANGLE,GAIN`, e.g. `1mm,1deg,1%`.
    #[arg(long, default_value = "1mm,1deg,1%", value_parser = refine::parse_sensor_prior, requires = "refine_sensor")]
    sensor_prior: coilcal::model::refine::SensorPrior,
    /// Write the element corrections, one row per element (sensor.tsv, FORMATS.md).
    #[arg(long, requires = "refine_sensor")]
    sensor_output: Option<PathBuf>,
    /// Output model (model.json).
    #[arg(short, long)]
    output: PathBuf,
}

/// `coilcal fit-model`.
pub fn run(args: Args) -> Result<()> {
    let refine = args.refine_placements.then_some(refine::RefineArgs {
        prior_position: args.pose_prior.0,
        prior_angle: args.pose_prior.1,
        reference: args.reference_placement,
        table: args.placements_output,
        sensor: args.refine_sensor.then_some(args.sensor_prior),
        sensor_table: args.sensor_output,
    });
    fit_model(
        &args.mapping,
        &args.lmax,
        args.max_lmax,
        args.folds,
        args.origin,
        args.max_model_nrmse,
        &args.output,
        refine.as_ref(),
    )
}

#[allow(clippy::too_many_arguments)]
fn fit_model(
    mapping_path: &Path,
    lmax: &str,
    max_lmax: usize,
    folds: usize,
    origin: Option<[f64; 3]>,
    max_model_nrmse: f64,
    output: &Path,
    refine: Option<&refine::RefineArgs>,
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
    let input = job::Input {
        mapping: &mapping,
        source: mapping_path,
    };
    let options = job::Options {
        lmax: match fixed {
            Some(l) => Lmax::Fixed(l),
            None => Lmax::Auto(max_lmax),
        },
        folds,
        origin: origin.map(|o| Vec3::new(o[0], o[1], o[2])),
        max_model_nrmse,
        refine: refine.map(refine::options),
        check_units: unit_check(),
    };
    let (lmax, cv) = job::choose_lmax(&input, &options)?;
    if let Some(cv) = &cv {
        cross_validation_table(cv);
    }
    let fitted = job::fit_at(&input, &options, lmax, cv);
    let outcome = match refine {
        None => fitted?,
        Some(_) => fitted
            .with_context(|| format!("{}: refining the placements", mapping_path.display()))?,
    };
    if let (Some(refined), Some(args)) = (&outcome.refinement, refine) {
        refine::report(refined, args);
    }
    let (model, report) = (&outcome.model, &outcome.report);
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
    job::judge(&outcome, max_model_nrmse).map_err(|e| refusal(e, mapping_path, max_model_nrmse))?;
    let mut tx = io::Outputs::new();
    if let (Some(args), Some(refined)) = (refine, &outcome.refinement) {
        if let Some(table_path) = &args.table {
            let (header, rows) = coilcal::model::refine::correction_table(&refined.corrections);
            tx.stage_table(table_path, &header, &rows)?;
        }
        if let (Some(path), Some(sensor)) = (&args.sensor_table, &refined.sensor) {
            let (header, rows) = coilcal::model::refine::sensor_table(sensor);
            tx.stage_table(path, &header, &rows)?;
        }
    }
    let file = &outcome.file;
    tx.stage_model(output, file)?;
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

/// The cross-validation's table: per degree the fit and held-out errors, the chosen one marked.
fn cross_validation_table(cv: &coilcal::model::CvReport) {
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
}

/// The job's judgement in the words of this command's flags.
fn refusal(e: coilcal::Error, mapping_path: &Path, max_model_nrmse: f64) -> anyhow::Error {
    match e {
        coilcal::Error::Refused(Refused::CannotHoldOut { lmax, coefficients }) => UsageError(format!(
            "{}: the mapping cannot support lmax {lmax}: with a tenth of its placements held out, the \
             rest cannot determine the {coefficients} coefficients per coil, so the model's error away from the mapped \
             points is unknown (its in-sample nRMSE says nothing); map more placements or lower --lmax \
             (--lmax auto chooses by cross-validation)",
            mapping_path.display(),
        ))
        .into(),
        coilcal::Error::Refused(Refused::PoorHeldOut {
            coils, of, lmax, ..
        }) => UsageError(format!(
            "{}: the models of {} of {of} coils predict held-out placements worse than --max-model-nrmse \
             {} %: {}; the mapping cannot support lmax {lmax} (too few placements, or placements that \
             miss part of the volume). Map more placements, lower --lmax (--lmax auto chooses by \
             cross-validation), or raise --max-model-nrmse if you accept it; nothing was written",
            mapping_path.display(),
            coils.len(),
            max_model_nrmse * 100.0,
            coils.join(", ")
        ))
        .into(),
        other => other.into(),
    }
}
