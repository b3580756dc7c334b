//! `coilcal localize`: magnetic dipoles (phantom coils) localized with a calibrated or nominal array
//! geometry.

use std::path::{Path, PathBuf};

use anyhow::Result;
use coilcal::dipole::{self, DipoleParams, SensorChannel};
use coilcal::io;
use coilcal::Vec3;
use rayon::prelude::*;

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
fn parse_side(text: &str) -> Result<coilcal::dipole::Side, String> {
    use coilcal::dipole::Side;
    match text {
        "head" => return Ok(Side::Head),
        "away" => return Ok(Side::Away),
        "best-fit" => return Ok(Side::BestFit),
        _ => {}
    }
    let v: Vec<f64> = text
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("`{text}` is not head, away, best-fit or a direction X,Y,Z"))?;
    let d = match v[..] {
        [x, y, z] => coilcal::Vec3::new(x, y, z),
        _ => {
            return Err(format!(
                "a direction takes three numbers X,Y,Z, got `{text}`"
            ))
        }
    };
    if !(d.iter().all(|c| c.is_finite()) && d.norm() > 0.0) {
        return Err(format!(
            "the direction `{text}` must be finite and not zero"
        ));
    }
    Ok(Side::Toward(d))
}

/// `coilcal localize`.
pub fn run(args: Args) -> Result<()> {
    localize(LocalizeArgs {
        sensors: &args.sensors,
        phantom: &args.phantom,
        gain: args.gain,
        min_gof: args.min_gof,
        exclude: &args.exclude,
        reject_outliers: args.reject_outliers,
        region: args.region.as_deref(),
        side: args.side,
        output: &args.output,
    })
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

fn localize(args: LocalizeArgs) -> Result<()> {
    check_output(args.output, &[args.sensors, args.phantom])?;
    check_folder(args.output)?;
    let region = search_region(&args)?;
    let sensors = read_sensors(args.sensors, args.gain)?;
    if unit_check() {
        let points: Vec<Vec3> = sensors.iter().map(|(_, s)| s.position).collect();
        io::units::check_positions(args.sensors, "sensor positions", &points)?;
    }
    let phantom = io::read_responses(args.phantom)?;
    let matched = match_channels(&args, &sensors, &phantom)?;
    let fits = fit_sources(&args, region, &sensors, &phantom, &matched);
    let mut rows = Vec::new();
    let mut table_rows = Vec::new();
    let mut failed = 0;
    let mut bad_input = 0;
    for (source, result) in &fits {
        match result {
            Ok((fit, rejected)) => {
                let status = fit_status(source, fit, rejected, args.side);
                table_rows.push(table_row(source, fit, status));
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
                rows.push(not_localized(source, e));
            }
        }
    }
    crate::out!(
        "localized {} of {} sources with {} sensors:",
        fits.len() - failed,
        fits.len(),
        matched.channels.len()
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

/// The search region of `--region` (default: the sensors' bounding box grown by 5 cm), after the
/// checks of the options that clap cannot make.
fn search_region(args: &LocalizeArgs) -> Result<dipole::SearchRegion> {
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
    Ok(match args.region {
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
    })
}

/// The sensors matched to the phantom's rows, and the channels the fits use.
struct Matched {
    /// Every sensor channel, in the order of the sensor table.
    channels: Vec<SensorChannel>,
    /// The phantom row of each channel, if it has one.
    row_of: Vec<Option<usize>>,
    /// Whether each channel is used (not `--exclude`d).
    mask: Vec<bool>,
}

/// Matches the sensors to the phantom's channels (warning of the names either side lacks), and
/// refuses fewer than 6 channels in common.
fn match_channels(
    args: &LocalizeArgs,
    sensors: &[(String, SensorChannel)],
    phantom: &io::Responses,
) -> Result<Matched> {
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
    Ok(Matched {
        channels,
        row_of,
        mask,
    })
}

/// Every source of the phantom fitted, in parallel.
fn fit_sources(
    args: &LocalizeArgs,
    region: dipole::SearchRegion,
    sensors: &[(String, SensorChannel)],
    phantom: &io::Responses,
    matched: &Matched,
) -> Vec<(String, SourceFit)> {
    let Matched {
        channels,
        row_of,
        mask,
    } = matched;
    phantom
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
                None => dipole::localize(channels, &data, &params).map(|f| (f, Vec::new())),
                Some(k) => {
                    dipole::localize_rejecting(channels, &data, &params, k).map(|(f, rejected)| {
                        let names = rejected.iter().map(|&i| sensors[i].0.clone()).collect();
                        (f, names)
                    })
                }
            };
            (source.clone(), result)
        })
        .collect()
}

/// The status of a fitted source (`ok`, or why its fit is not to be trusted), said on stderr with
/// the outlier channels it rejected.
fn fit_status(
    source: &str,
    fit: &dipole::DipoleFit,
    rejected: &[String],
    side: dipole::Side,
) -> &'static str {
    let mm = |p: &Vec3| format!("({:.2}, {:.2}, {:.2}) mm", p.x * 1e3, p.y * 1e3, p.z * 1e3);
    if !rejected.is_empty() {
        eprintln!(
            "{source}: rejected outlier channels {}",
            rejected.join(", ")
        );
    }
    if fit.dof == 0 {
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
            side_text(side),
            mm(&fit.position)
        );
        "side-rule"
    } else {
        "ok"
    }
}

/// The printed table's row of a fitted source.
fn table_row(source: &str, fit: &dipole::DipoleFit, status: &str) -> Vec<String> {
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

/// The dipoles.tsv row of a source that could not be localized, said on stderr.
fn not_localized(source: &str, e: &coilcal::Error) -> io::DipoleRow {
    let hint = if matches!(e, coilcal::Error::Unidentifiable(_)) {
        " (pass --side X,Y,Z, the direction from the array toward the sources)"
    } else {
        ""
    };
    eprintln!("{source}: not localized: {e}{hint}");
    io::DipoleRow {
        source: source.to_string(),
        position: Vec3::repeat(f64::NAN),
        moment: Vec3::repeat(f64::NAN),
        gof: f64::NAN,
        sd_pos: f64::NAN,
        status: "not-localized".into(),
    }
}
