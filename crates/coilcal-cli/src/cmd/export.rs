//! `coilcal export`: a calibration into the files MNE-Python reads (the job is
//! `coilcal::jobs::export`, the writers `coilcal::io::export`): FIL-OPMEG `ROOT_positions.tsv`, the
//! `status` of `ROOT_channels.tsv` and `ROOT_coordsystem.json`, and a fine-calibration `.dat`.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::ValueEnum;
use coilcal::io::{self, export};
use coilcal::jobs::export as job;

use super::options::positive;
use crate::common::{check_folder, commit, UsageError};

/// The options of `export`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The calibration (calibration.tsv).
    calibration: PathBuf,
    /// FIL recording ROOT (ROOT_meg.bin): writes ROOT_positions.tsv and rewrites the status of
    /// ROOT_channels.tsv when it exists.
    #[arg(long, value_name = "ROOT")]
    fil: Option<PathBuf>,
    /// The channels table (channels.tsv) whose nominal (CAD) position and axis --fil writes for the
    /// channels whose calibration failed (marked bad in ROOT_channels.tsv), so that MNE gives them a
    /// finite location (maxwell_filter, interpolate_bads and forward models need one).
    #[arg(long, value_name = "CHANNELS.tsv")]
    channels: Option<PathBuf>,
    /// Length unit of the FIL files (FIL's own use mm).
    #[arg(long, value_enum, default_value_t = UnitsArg::M)]
    units: UnitsArg,
    /// Localized fiducials or HPI coils (dipoles.tsv from `coilcal localize`), for --fiducials.
    #[arg(long)]
    dipoles: Option<PathBuf>,
    /// Which sources of --dipoles are the fiducials: nas=SRC,lpa=SRC,rpa=SRC; writes
    /// ROOT_coordsystem.json, from which read_raw_fil sets dev_head_t.
    #[arg(long, value_name = "nas=SRC,lpa=SRC,rpa=SRC")]
    fiducials: Option<String>,
    /// Write a fine-calibration file (mne.preprocessing.read_fine_calibration): axes and
    /// nominal / calibrated gain, never positions.
    #[arg(long, value_name = "OUT.dat")]
    fine_cal: Option<PathBuf>,
    /// The gain (V/T) with which the recording's data were scaled to tesla (for --fine-cal).
    #[arg(long, value_parser = positive)]
    nominal_gain: Option<f64>,
    /// The recording's channels, so that --fine-cal lists every MEG channel (nominal geometry,
    /// factor 1, where not calibrated): a coilcal channels.tsv or a FIL _channels.tsv (geometry
    /// from the _positions.tsv beside it). A FIF file: from Python only.
    #[arg(long, value_name = "CHANNELS.tsv")]
    info: Option<PathBuf>,
    /// Write --fine-cal factors outside 0.5 to 2 (nominal / calibrated gain), which are refused
    /// otherwise: such a factor is most often a nominal gain in the wrong unit.
    #[arg(long)]
    allow_large_factors: bool,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum UnitsArg {
    /// Metres.
    M,
    /// Millimetres.
    Mm,
}

/// `coilcal export`.
pub fn run(args: Args) -> Result<()> {
    export(ExportArgs {
        calibration: &args.calibration,
        fil: args.fil.as_deref(),
        channels: args.channels.as_deref(),
        units: match args.units {
            UnitsArg::M => export::LengthUnit::Metre,
            UnitsArg::Mm => export::LengthUnit::Millimetre,
        },
        dipoles: args.dipoles.as_deref(),
        fiducials: args.fiducials.as_deref(),
        fine_cal: args.fine_cal.as_deref(),
        nominal_gain: args.nominal_gain,
        info: args.info.as_deref(),
        allow_large_factors: args.allow_large_factors,
    })
}

pub struct ExportArgs<'a> {
    pub calibration: &'a Path,
    pub fil: Option<&'a Path>,
    pub channels: Option<&'a Path>,
    pub units: export::LengthUnit,
    pub dipoles: Option<&'a Path>,
    pub fiducials: Option<&'a str>,
    pub fine_cal: Option<&'a Path>,
    pub nominal_gain: Option<f64>,
    pub info: Option<&'a Path>,
    pub allow_large_factors: bool,
}

/// `nas=SRC,lpa=SRC,rpa=SRC`, each once.
fn parse_fiducials(text: &str) -> Result<[String; 3]> {
    let mut out: [Option<String>; 3] = [None, None, None];
    for part in text.split(',') {
        let (k, v) = part.split_once('=').ok_or_else(|| {
            UsageError(format!(
                "--fiducials takes nas=SOURCE,lpa=SOURCE,rpa=SOURCE (sources of --dipoles), got `{text}`"
            ))
        })?;
        let i = match k.trim().to_lowercase().as_str() {
            "nas" | "nasion" => 0,
            "lpa" => 1,
            "rpa" => 2,
            other => {
                return Err(UsageError(format!(
                    "--fiducials: `{other}` is not a fiducial; use nas, lpa and rpa (MNE's FIL reader knows no others)"
                ))
                .into())
            }
        };
        if let Some(first) = &out[i] {
            return Err(UsageError(format!(
                "--fiducials gives {} twice (`{first}` and `{}`), in `{text}`: give each of nas, lpa and rpa once",
                ["nas", "lpa", "rpa"][i],
                v.trim()
            ))
            .into());
        }
        out[i] = Some(v.trim().to_string());
    }
    match out {
        [Some(a), Some(b), Some(c)] => Ok([a, b, c]),
        _ => Err(UsageError(format!(
            "--fiducials needs all three of nas, lpa and rpa, got `{text}`"
        ))
        .into()),
    }
}

/// The recording's channels for the fine-calibration file, from `--info`: a coilcal channels.tsv
/// or a FIL `_channels.tsv` ([`export::recording_channels`]).
fn recording_channels(path: &Path) -> Result<Vec<export::RecordingChannel>> {
    let table = io::Table::read(path)?;
    if table.column("channel").is_none() {
        table.require("name").map_err(|e| {
            e.with_hint("--info takes a coilcal channels.tsv (column `channel`) or a FIL `_channels.tsv` (columns `name`, `type`); a FIF file only from Python (coilcal.write_fine_calibration(..., info=raw.info))")
        })?;
    }
    Ok(export::recording_channels(path, &table)?)
}

/// A warning of the export job, as this command says it: `warning: `, or `note: ` with the flag that
/// would change it.
fn say(w: &job::Warning) {
    use job::Warning as W;
    match w {
        W::BadWithoutPosition { .. } => eprintln!(
            "note: {w}: give --channels channels.tsv to write their nominal geometry"
        ),
        W::LargeFactorsWritten(factors) => eprintln!(
            "warning: {} factors outside {} to {} written as --allow-large-factors asks: {}",
            factors.len(),
            job::PLAUSIBLE_FACTORS.0,
            job::PLAUSIBLE_FACTORS.1,
            job::Warning::factors_text(factors)
        ),
        W::CalibratedOnly { .. } => eprintln!(
            "note: {w}: give --info (a channels table) or use coilcal.write_fine_calibration(..., info=raw.info)"
        ),
        _ => eprintln!("warning: {w}"),
    }
}

/// A refusal of the fine-calibration job, with the flag or file that would answer it.
fn fine_cal_refusal(e: job::FineCalError) -> coilcal::Error {
    let hint = match &e {
        job::FineCalError::LargeFactors { .. } => {
            "\n  hint: if these factors are right, give --allow-large-factors"
        }
        job::FineCalError::NoGeometry { .. } => ": give a channels table with their x y z nx ny nz",
        _ => "",
    };
    let mut e = coilcal::Error::from(e);
    if let coilcal::Error::Inconsistent(m) = &mut e {
        m.push_str(hint);
    }
    e
}

fn list(pairs: &[(String, String)]) -> String {
    pairs
        .iter()
        .map(|(a, b)| format!("{a} ({b})"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn export(args: ExportArgs) -> Result<()> {
    if args.fil.is_none() && args.fine_cal.is_none() {
        return Err(UsageError(
            "nothing to export: give --fil ROOT (FIL-OPMEG files for mne.io.read_raw_fil) and/or --fine-cal OUT.dat \
             (a fine-calibration file for mne.preprocessing.maxwell_filter)"
                .into(),
        )
        .into());
    }
    if args.fiducials.is_some() != args.dipoles.is_some() {
        return Err(UsageError(
            "--fiducials nas=..,lpa=..,rpa=.. and --dipoles dipoles.tsv go together".into(),
        )
        .into());
    }
    if args.fiducials.is_some() && args.fil.is_none() {
        return Err(
            UsageError("--fiducials writes ROOT_coordsystem.json: give --fil ROOT".into()).into(),
        );
    }
    if args.fine_cal.is_some() != args.nominal_gain.is_some() {
        return Err(UsageError(
            "--fine-cal needs --nominal-gain G: the gain (V/T) with which the recording's data were scaled to tesla \
             (the file holds nominal gain / calibrated gain)"
                .into(),
        )
        .into());
    }
    if args.allow_large_factors && args.fine_cal.is_none() {
        return Err(UsageError("--allow-large-factors is for --fine-cal".into()).into());
    }
    if args.channels.is_some() && args.fil.is_none() {
        return Err(UsageError(
            "--channels gives the nominal geometry of failed channels for --fil ROOT".into(),
        )
        .into());
    }
    if args.info.is_some() && args.fine_cal.is_none() {
        return Err(UsageError("--info is the recording for --fine-cal".into()).into());
    }
    let mut inputs: Vec<&Path> = vec![args.calibration];
    inputs.extend(args.dipoles);
    inputs.extend(args.channels);
    // `--info ROOT_channels.tsv` with `--fil ROOT` is read first and rewritten on purpose.
    let fil_channels = args.fil.map(|r| export::fil_paths(r).1);
    inputs.extend(
        args.info
            .filter(|i| !fil_channels.as_deref().is_some_and(|c| io::same_file(i, c))),
    );
    if let Some(o) = args.fine_cal {
        check_folder(o)?;
    }
    let rows = io::read_calibration(args.calibration)?;
    let fiducials = match (args.dipoles, args.fiducials) {
        (Some(path), Some(text)) => {
            let [nas, lpa, rpa] = parse_fiducials(text)?;
            let dips = io::read_dipoles(path)?;
            Some(export::Fiducials::from_dipoles(
                path, &dips, &nas, &lpa, &rpa,
            )?)
        }
        _ => None,
    };
    let recording = args.info.map(recording_channels).transpose()?;
    let nominal = args.channels.map(io::read_channels).transpose()?;
    let mut tx = io::Outputs::new();
    let mut lines = Vec::new();
    if let Some(root) = args.fil {
        let (positions, _, _) = export::fil_paths(root);
        check_folder(&positions)?;
        let input = job::FilInput {
            root,
            calibration: &rows,
            fiducials: fiducials.as_ref(),
            nominal: nominal.as_deref(),
        };
        let outcome = job::fil(&mut tx, &input, &job::FilOptions { unit: args.units })?;
        let r = &outcome.report;
        let later = |w: &&job::Warning| matches!(w, job::Warning::BadWithoutPosition { .. });
        outcome.warnings.iter().filter(|w| !later(w)).for_each(say);
        if let Some(p) = &r.channels {
            eprintln!(
                "{} channels set to status good and {} to status bad in {}{}",
                r.marked_good.len(),
                r.marked_bad.len(),
                p.display(),
                if r.marked_bad.is_empty() {
                    String::new()
                } else {
                    format!(": bad {}", list(&r.marked_bad))
                }
            );
            if !r.nominal.is_empty() {
                eprintln!(
                    "{} failed channels written to {} with their nominal geometry (bad in {}): {}",
                    r.nominal.len(),
                    r.positions.display(),
                    p.display(),
                    r.nominal.join(", ")
                );
            }
            outcome.warnings.iter().filter(later).for_each(say);
            if !r.changed.is_empty() {
                eprintln!(
                    "{} statuses changed: {}",
                    r.changed.len(),
                    r.changed
                        .iter()
                        .map(|(n, a, b)| format!("{n} {a} -> {b}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            lines.push(format!("wrote {}", p.display()));
        }
        lines.push(format!(
            "wrote {} ({} channels, {})",
            r.positions.display(),
            r.written,
            args.units.symbol()
        ));
        if let Some(c) = &r.coordsystem {
            lines.push(format!("wrote {} (nas, lpa, rpa)", c.display()));
        }
    }
    if let (Some(out), Some(gain)) = (args.fine_cal, args.nominal_gain) {
        let input = job::FineCalInput {
            calibration: &rows,
            nominal_gain: gain,
            recording: recording.as_deref(),
        };
        let options = job::FineCalOptions {
            allow_large_factors: args.allow_large_factors,
        };
        let outcome = job::fine_calibration(&input, &options).map_err(fine_cal_refusal)?;
        let r = &outcome.report;
        let last = |w: &&job::Warning| matches!(w, job::Warning::CalibratedOnly { .. });
        outcome.warnings.iter().filter(|w| !last(w)).for_each(say);
        if !r.cad.is_empty() {
            eprintln!(
                "{} channels written with their nominal geometry and factor 1: {}",
                r.cad.len(),
                list(&r.cad)
            );
        }
        outcome.warnings.iter().filter(last).for_each(say);
        outcome.stage(&mut tx, out)?;
        lines.push(format!(
            "wrote {} ({} channels)",
            out.display(),
            r.entries.len()
        ));
    }
    commit(tx, &inputs)?;
    for l in lines {
        crate::out!("{l}");
    }
    Ok(())
}
