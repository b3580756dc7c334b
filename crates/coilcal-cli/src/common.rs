//! What the commands share: the usage error (exit code 2), the `--no-unit-check` switch, the checks
//! of output paths before any work and the all-or-nothing commit of the outputs, reading a coil
//! model of either kind, and a few small summaries of results.

use std::path::Path;

use anyhow::{Context, Result};
use coilcal::calibrate;
use coilcal::field::ModelKind;
use coilcal::io;
use coilcal::jobs::currents;
use coilcal::jobs::CoilModel;
use coilcal::model::Model;
use coilcal::types::CalibrationRow;
use coilcal::Vec3;

/// Whether to check that positions are metres and fields T/A (`--no-unit-check` turns it off).
pub static UNIT_CHECK: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

pub(crate) fn unit_check() -> bool {
    UNIT_CHECK.load(std::sync::atomic::Ordering::Relaxed)
}

/// A misuse of the command line that clap cannot see (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// Refuses an output whose folder does not exist, before any work is done, so that no output of a
/// command is written when another of its outputs cannot be.
pub(crate) fn check_folder(output: &Path) -> Result<()> {
    let folder = match output.parent() {
        Some(f) if !f.as_os_str().is_empty() => f,
        _ => return Ok(()),
    };
    if !folder.is_dir() {
        return Err(UsageError(format!(
            "cannot write {}: the folder {} does not exist; create it first or choose another output path",
            output.display(),
            folder.display()
        ))
        .into());
    }
    Ok(())
}

/// Refuses an output path that is one of the inputs.
pub(crate) fn check_output(output: &Path, inputs: &[&Path]) -> Result<()> {
    check_outputs(&[output], inputs)
}

/// Refuses outputs that are inputs, and two outputs that are one file. Files are compared by identity
/// (device and inode), so a symbolic or hard link, `./x` and `x` are all seen to be the same file.
pub(crate) fn check_outputs(outputs: &[&Path], inputs: &[&Path]) -> Result<()> {
    for (k, output) in outputs.iter().enumerate() {
        if let Some(input) = inputs.iter().find(|i| io::same_file(output, i)) {
            let also = if output == input {
                String::new()
            } else {
                format!(" (the same file as {})", input.display())
            };
            return Err(UsageError(format!(
                "the output {} is also an input{also}; coilcal never overwrites its inputs: choose another output path",
                output.display()
            ))
            .into());
        }
        if let Some(other) = outputs[..k].iter().find(|o| io::same_file(output, o)) {
            return Err(UsageError(format!(
                "the outputs {} and {} are the same file: give them different names",
                other.display(),
                output.display()
            ))
            .into());
        }
    }
    Ok(())
}

/// Refuses, before any work, an output folder that is an input or a file (the simulator's check,
/// [`coilcal_sim::simulate::check_folder`], as a usage error). That no file of the dataset is an
/// input (e.g. a `--config` inside the folder it would overwrite) is checked on every staged file at
/// commit.
pub fn check_dataset_folder(folder: &Path, inputs: &[&Path]) -> Result<()> {
    coilcal_sim::simulate::check_folder(folder, inputs).map_err(|r| UsageError(r.to_string()))?;
    Ok(())
}

/// Commits the outputs staged in `tx`, after checking that none of the files it writes or removes
/// (sidecars included) is one of the `inputs`; otherwise nothing is written.
pub(crate) fn commit(tx: io::Outputs, inputs: &[&Path]) -> Result<()> {
    let staged: Vec<&Path> = tx.paths().collect();
    check_outputs(&staged, inputs)?;
    tx.commit()?;
    Ok(())
}

/// An error at the header cell of column `name` of the table `path` (without a position if the table
/// cannot be read again).
pub(crate) fn header_cell_error(
    path: &Path,
    name: &str,
    message: String,
    hint: String,
) -> coilcal::error::FileError {
    let err = coilcal::error::FileError::new(path, message).with_hint(hint);
    match io::Table::read_maybe_empty(path) {
        Ok(t) => match t.column(name) {
            Some(col) => err.at_cell(t.header_line, col + 1, Some(name)),
            None => err,
        },
        Err(_) => err,
    }
}

pub(crate) fn load_model(path: &Path) -> Result<Model> {
    require_vsh(path)?;
    let file = io::read_model(path)?;
    Model::from_file(&file).with_context(|| format!("in {}", path.display()))
}

/// Reads `path` as model.json or geometry.json by its `format` string, and says which it read.
pub fn load_any_model(path: &Path) -> Result<CoilModel> {
    let loaded = CoilModel::read(path).map_err(|e| match e {
        coilcal::Error::File(f) => anyhow::Error::from(f),
        other => anyhow::Error::from(other).context(format!("in {}", path.display())),
    })?;
    crate::out!("read {} from {}", loaded.field().describe(), path.display());
    Ok(loaded)
}

/// Refuses a geometric model for a command that needs VSH coefficients, naming what to do instead.
pub fn require_vsh(path: &Path) -> Result<()> {
    if io::sniff_model_kind(path)? == ModelKind::Geometry {
        return Err(UsageError(format!(
            "{} is a geometric model (geometry.json); `coilcal currents` (Eq. 7) and `design --candidates` work on VSH coefficients (model.json): \
             fit one with `coilcal fit-model` from a mapping of the coils, or use `calibrate` or `design --channels`, which take either kind",
            path.display()
        ))
        .into());
    }
    Ok(())
}

/// The reading positions of the mapping `p` (unit-checked), for the single-coil peak.
pub(crate) fn peak_points_of_mapping(p: &Path) -> Result<(Vec<Vec3>, &'static str)> {
    let positions = currents::mapping_points(p, unit_check())?;
    Ok((positions, "the mapped points"))
}

/// Where a drive's peak field is taken: the reading positions of `mapping` when given, else 2000
/// points on the sphere bounding the mapped points ([`currents::PeakPoints`]); and how to say so.
pub(crate) fn peak_points_of(mapping: Option<&Path>) -> (currents::PeakPoints<'_>, &'static str) {
    match mapping {
        Some(p) => (currents::PeakPoints::Mapping(p), "the mapped points"),
        None => (
            currents::PeakPoints::Sphere,
            "the sphere bounding the mapped points",
        ),
    }
}

/// The calibration.tsv row of a channel's result.
pub fn calibration_row(r: &calibrate::ChannelResult) -> CalibrationRow {
    CalibrationRow::from(r)
}

/// The median of `f` over `results`, leaving out non-finite values (NaN when none is left).
pub fn median_of(
    results: &[&calibrate::ChannelResult],
    f: &dyn Fn(&calibrate::ChannelResult) -> f64,
) -> f64 {
    let mut v: Vec<f64> = results
        .iter()
        .map(|r| f(r))
        .filter(|x| x.is_finite())
        .collect();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}
