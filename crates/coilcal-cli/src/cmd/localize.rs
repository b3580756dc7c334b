//! `coilcal localize`: magnetic dipoles (phantom coils) localized with a calibrated or nominal array
//! geometry, by the library's job ([`coilcal::jobs::localize`]); this module reads the files, says
//! the job's warnings and refusals in the command line's words, prints and writes.

use std::path::PathBuf;

use anyhow::Result;
use coilcal::dipole::{DipoleFit, Side};
use coilcal::io;
use coilcal::jobs::localize::{self as job, rivals_text, Sensor, SideText, Warning};
use coilcal::{Error, Refused, Vec3};

use crate::common::{check_folder, check_output, commit, unit_check, UsageError};
use crate::report::{sci, table};

/// The options of `localize`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Sensor geometry: calibration.tsv, or channels.tsv with its nominal geometry (needs --gain).
    #[arg(long)]
    sensors: PathBuf,
    /// Phantom data: one row per channel, one column per source (V).
    #[arg(long)]
    phantom: PathBuf,
    /// Gain for every channel (V/T); required with channels.tsv, overrides calibrated gains.
    #[arg(long)]
    gain: Option<f64>,
    /// Report a source as not localized when its goodness of fit is below this (0..1).
    #[arg(long, default_value_t = 0.0)]
    min_gof: f64,
    /// Channels to leave out, comma-separated.
    #[arg(long, value_delimiter = ',')]
    exclude: Vec<String>,
    /// Search box xmin,ymin,zmin,xmax,ymax,zmax (m): it bounds the result, not only the grid (a
    /// fit on its boundary gets status region-boundary); default: the sensors' bounding box
    /// grown by 5 cm.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    region: Option<Vec<f64>>,
    /// Which of two candidates that fit equally well (a dipole and its mirror image through the
    /// array) to report: `head` (the concave side of the array, where the centre of the sphere
    /// fitted to the sensors is), `away` (the convex side), `best-fit` (the larger gof, however
    /// small the difference), or a direction X,Y,Z (the candidate farthest along it).
    #[arg(long, default_value = "head", value_parser = parse_side, allow_hyphen_values = true)]
    side: coilcal::dipole::Side,
    /// Refit without the worst channel while its residual exceeds K times the RMS residual.
    #[arg(long, value_name = "K")]
    reject_outliers: Option<f64>,
    /// Output (dipoles.tsv).
    #[arg(short, long)]
    output: PathBuf,
}

/// `--side`: head, away, best-fit, or a direction X,Y,Z.
fn parse_side(text: &str) -> Result<Side, String> {
    job::parse_side(text).map_err(|e| match e {
        SideText::NotUnderstood(_) => {
            format!("`{text}` is not head, away, best-fit or a direction X,Y,Z")
        }
        SideText::NotThree(_) => format!("a direction takes three numbers X,Y,Z, got `{text}`"),
        SideText::NoDirection(_) => format!("the direction `{text}` must be finite and not zero"),
    })
}

/// `coilcal localize`.
pub fn run(args: Args) -> Result<()> {
    let options = job::Options {
        gain: args.gain,
        min_gof: args.min_gof,
        exclude: args.exclude.clone(),
        reject_outliers: args.reject_outliers,
        region: args.region.clone(),
        side: args.side,
    };
    localize(&args, &options).map_err(|e| refusal(e, &args))
}

/// The job's steps, each said as it ends (module docs of [`coilcal::jobs::localize`]).
fn localize(args: &Args, options: &job::Options) -> Result<()> {
    check_output(&args.output, &[&args.sensors, &args.phantom])?;
    check_folder(&args.output)?;
    let region = job::check_options(options)?;
    let (sensors, warnings) = job::read_sensors(&args.sensors, args.gain)?;
    warnings.iter().for_each(say);
    if unit_check() {
        let points: Vec<Vec3> = sensors.iter().map(|s| s.channel.position).collect();
        io::units::check_positions(&args.sensors, "sensor positions", &points)?;
    }
    let phantom = io::read_responses(&args.phantom)?;
    let input = job::Input {
        sensors: &sensors,
        phantom: &phantom,
    };
    let prepared = job::prepare(&input, options, region);
    prepared.warnings.iter().for_each(say);
    prepared.check()?;
    let outcome = job::fit(&input, &prepared, options);
    report(&outcome, &sensors, options.side)?;
    let mut tx = io::Outputs::new();
    tx.stage_dipoles(&args.output, &outcome.rows())?;
    commit(tx, &[&args.sensors, &args.phantom])?;
    crate::out!("wrote {}", args.output.display());
    Ok(())
}

/// Each source's rejected channels, warning or reason on stderr, then the table; refuses (nothing
/// written) when no source could be localized: bad input (exit 2) when every reason is one.
fn report(outcome: &job::Outcome, sensors: &[Sensor], side: Side) -> Result<()> {
    let mut table_rows = Vec::new();
    let mut bad_input = 0;
    for source in &outcome.sources {
        match &source.result {
            Ok(l) => {
                if !l.rejected.is_empty() {
                    eprintln!(
                        "{}: rejected outlier channels {}",
                        source.name,
                        l.rejected.join(", ")
                    );
                }
                if let Some(w) = source.warning(side) {
                    say(&w);
                }
                table_rows.push(table_row(&source.name, &l.fit, l.status.word()));
            }
            Err(e) => {
                if matches!(
                    e,
                    Error::NotEnoughData(_) | Error::InvalidOption(_) | Error::Inconsistent(_)
                ) {
                    bad_input += 1;
                }
                not_localized(&source.name, e);
            }
        }
    }
    let (localized, all) = (outcome.localized(), outcome.sources.len());
    crate::out!(
        "localized {localized} of {all} sources with {} sensors:",
        sensors.len()
    );
    table(
        &[
            "source", "x mm", "y mm", "z mm", "|m| A m2", "gof", "sd mm", "channels", "status",
        ]
        .map(String::from),
        &table_rows,
    );
    if localized == 0 {
        let msg = "no source could be localized (see the reasons above); nothing was written";
        if bad_input == all {
            return Err(UsageError(msg.into()).into());
        }
        return Err(anyhow::anyhow!(msg));
    }
    Ok(())
}

/// A warning of the job on stderr: in the command line's words where it names an option, else as
/// the library says it.
fn say(w: &Warning) {
    let mm = |p: &Vec3| format!("({:.2}, {:.2}, {:.2}) mm", p.x * 1e3, p.y * 1e3, p.z * 1e3);
    match w {
        Warning::ExcludedUnknown(name) => {
            eprintln!("warning: --exclude names {name}, which is not among the sensors")
        }
        Warning::RegionBoundary { source, position } => eprintln!(
            "warning: {source}: the fit at {} is on the boundary of the search \
             region; it would fit better outside (status region-boundary): widen \
             --region if the source can be there",
            mm(position)
        ),
        Warning::SideRule {
            source,
            position,
            gof,
            rivals,
            side,
        } => eprintln!(
            "warning: {source}: the data fit equally well at {} (gof {gof:.4}) and at {} \
             — mirror images through the array; --side {side} chose {} (status \
             side-rule)",
            mm(position),
            rivals_text(rivals),
            mm(position)
        ),
        // The channels left out (not ok, no nominal geometry, no sensor) and a fit with no
        // degree of freedom name no option.
        other => eprintln!("warning: {other}"),
    }
}

/// The job's refusals in the command line's words (exit code 2); other errors as they are.
fn refusal(e: anyhow::Error, args: &Args) -> anyhow::Error {
    let r = match e.downcast_ref::<Error>() {
        Some(Error::Refused(r)) => r,
        _ => return e,
    };
    let text = match r {
        Refused::MinGofRange { given } => {
            format!("--min-gof must be between 0 and 1, got {given}")
        }
        Refused::GainNotPositive { given } => {
            format!("--gain must be a positive gain in V/T, got {given}")
        }
        Refused::RejectionFactor { given } => match coilcal::dipole::check_rejection_factor(*given) {
            Err(why) => format!("--reject-outliers: {why}"),
            Ok(()) => return e,
        },
        Refused::SideDirection { direction } => format!(
            "--side {}: a direction must be finite and not zero",
            Side::Toward(*direction)
        ),
        Refused::RegionBounds { count } => format!(
            "--region takes six numbers xmin,ymin,zmin,xmax,ymax,zmax (m), got {count}"
        ),
        Refused::RegionNotFinite { bounds } => format!(
            "--region {}: every bound must be a finite number (m)",
            bounds
                .iter()
                .map(|v| v.to_string())
                .collect::<Vec<_>>()
                .join(",")
        ),
        Refused::RegionOrder { axis, min, max } => format!(
            "--region: the {} minimum {min} m is not below its maximum {max} m (the order is \
             xmin,ymin,zmin,xmax,ymax,zmax)",
            ["x", "y", "z"][*axis]
        ),
        Refused::NominalWithoutGain { table } => format!(
            "{table} has no gain column (a channels.tsv with the nominal geometry): pass --gain V/T, the nominal gain"
        ),
        Refused::TooFewChannels { usable } => format!(
            "{} and {} share {usable} channels (after --exclude); a dipole has 6 parameters, so at \
             least 6 channels are needed, and more than 6 for the goodness of fit to mean anything",
            args.phantom.display(),
            args.sensors.display()
        ),
        _ => return e,
    };
    UsageError(text).into()
}

/// The printed table's row of a fitted source.
fn table_row(source: &str, fit: &DipoleFit, status: &str) -> Vec<String> {
    vec![
        source.to_string(),
        format!("{:.2}", fit.position.x * 1e3),
        format!("{:.2}", fit.position.y * 1e3),
        format!("{:.2}", fit.position.z * 1e3),
        sci(fit.moment.norm()),
        format!("{:.4}", fit.gof),
        fit.sd_position
            .map_or("n/a".into(), |s| format!("{:.3}", s * 1e3)),
        fit.used.iter().filter(|u| **u).count().to_string(),
        status.to_string(),
    ]
}

/// Why a source could not be localized, on stderr.
fn not_localized(source: &str, e: &Error) {
    let hint = if matches!(e, Error::Unidentifiable(_)) {
        " (pass --side X,Y,Z, the direction from the array toward the sources)"
    } else {
        ""
    };
    eprintln!("{source}: not localized: {e}{hint}");
}
