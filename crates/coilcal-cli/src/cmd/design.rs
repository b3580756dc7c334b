//! `coilcal design`: predicted accuracy of a coil set and a drive before measuring (library:
//! `coilcal::jobs::design`).

use std::path::{Path, PathBuf};

use anyhow::Result;
use coilcal::design::{self, DesignChannel, DesignStatus, Prediction};
use coilcal::field::CoilField;
use coilcal::io;
use coilcal::jobs::design as job;
use coilcal::num::fmt_num;
use coilcal::{Refused, Vec3};

use crate::common::{
    check_folder, check_output, commit, header_cell_error, load_any_model, load_model,
    peak_points_of_mapping, unit_check, UsageError,
};
use crate::figures;
use crate::report::{sci, table};

/// The options of `design`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The coil models (model.json).
    #[arg(long)]
    model: PathBuf,
    /// The geometry: channels.tsv or calibration.tsv (channel, sensor, x y z nx ny nz, gain optional).
    #[arg(long)]
    channels: Option<PathBuf>,
    /// Instead of --channels: triaxial sensors on a cubic grid of this spacing (m) over the mapped ball.
    #[arg(long)]
    grid: Option<f64>,
    /// Designed excitations, used at their currents as given (excitations.tsv).
    #[arg(long)]
    excitations: Option<PathBuf>,
    /// Evaluate the single-coil peak over this mapping's points instead of the reference sphere.
    #[arg(long)]
    mapping: Option<PathBuf>,
    /// White field noise on every response (T, one-sigma).
    #[arg(long)]
    noise: f64,
    /// Every single coil is driven so that its largest field over the mapped volume is this (T).
    #[arg(long)]
    peak: f64,
    /// Rank the pure VSH components (l, m) that would most reduce the worst predicted sd_pos.
    #[arg(long)]
    suggest: bool,
    /// Rank the coils of this model (same origin) instead of the VSH components (implies --suggest).
    #[arg(long)]
    candidates: Option<PathBuf>,
    /// Output (design.tsv); the figure NAME_sd_pos.png/.svg is written beside it.
    #[arg(short, long)]
    output: PathBuf,
}

/// `coilcal design`.
pub fn run(args: Args) -> Result<()> {
    design(DesignArgs {
        model: &args.model,
        channels: args.channels.as_deref(),
        grid: args.grid,
        excitations: args.excitations.as_deref(),
        mapping: args.mapping.as_deref(),
        noise: args.noise,
        peak: args.peak,
        suggest: args.suggest,
        candidates: args.candidates.as_deref(),
        output: &args.output,
    })
}

/// Options of `coilcal design`.
pub struct DesignArgs<'a> {
    pub model: &'a Path,
    pub channels: Option<&'a Path>,
    pub grid: Option<f64>,
    pub excitations: Option<&'a Path>,
    pub mapping: Option<&'a Path>,
    pub noise: f64,
    pub peak: f64,
    pub suggest: bool,
    pub candidates: Option<&'a Path>,
    pub output: &'a Path,
}

/// Reads the geometry to predict for: any table with `channel`, `x y z`, `nx ny nz`, optionally
/// `sensor` (default: the channel alone), `gain` (default 1 V/T) and `status` (rows other than `ok`,
/// `good`, empty or `n/a` are left out, as are the failed rows of a calibration.tsv).
fn read_geometry(path: &Path) -> Result<Vec<DesignChannel>> {
    let t = io::Table::read(path)?;
    let c = t.require_all(&["channel", "x", "y", "z", "nx", "ny", "nz"])?;
    let sensor = t.column("sensor");
    let gain = t.column("gain");
    let status = t.column("status");
    let mut out = Vec::new();
    let mut skipped = Vec::new();
    for row in 0..t.rows.len() {
        let name = t.text(row, c[0]).to_string();
        if let Some(s) = status {
            let s = t.text(row, s).to_ascii_lowercase();
            if !["", "ok", "good", "n/a"].contains(&s.as_str()) {
                skipped.push(name);
                continue;
            }
        }
        let v = |k: usize| -> Result<Vec3, coilcal::error::FileError> {
            Ok(Vec3::new(
                t.number(row, c[k])?,
                t.number(row, c[k + 1])?,
                t.number(row, c[k + 2])?,
            ))
        };
        let position = v(1)?;
        let axis = v(4)?;
        if axis.norm() < 1e-6 {
            return Err(t
                .cell_error(row, c[4], "the axis nx ny nz is zero")
                .with_hint("give the channel's sensitive axis as a unit vector")
                .into());
        }
        let g = match gain {
            Some(col) => match t.optional_number(row, col)? {
                Some(g) if g > 0.0 => g,
                Some(g) => {
                    return Err(t
                        .cell_error(row, col, format!("gain {g} is not positive"))
                        .with_hint("give the gain in V/T, or n/a for 1 V/T")
                        .into())
                }
                None => 1.0,
            },
            None => 1.0,
        };
        let sensor = sensor
            .map(|s| t.text(row, s).to_string())
            .filter(|s| !s.is_empty() && s != "n/a")
            .unwrap_or_else(|| name.clone());
        out.push(DesignChannel {
            name,
            sensor,
            position,
            axis: axis.normalize(),
            gain: g,
        });
    }
    if !skipped.is_empty() {
        eprintln!(
            "warning: {} channels of {} are left out by their status: {}",
            skipped.len(),
            path.display(),
            skipped.join(", ")
        );
    }
    if out.is_empty() {
        return Err(UsageError(format!(
            "{} has no channel to predict for (every row is left out by its status)",
            path.display()
        ))
        .into());
    }
    Ok(out)
}

/// Median of the finite values.
fn median(v: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// A number for design.tsv: `n/a` for an infinite bound.
pub(super) fn cell(x: f64) -> String {
    if x.is_finite() {
        fmt_num(x)
    } else {
        "n/a".into()
    }
}

fn design(args: DesignArgs) -> Result<()> {
    let mut inputs = vec![args.model];
    inputs.extend(args.channels);
    inputs.extend(args.excitations);
    inputs.extend(args.mapping);
    inputs.extend(args.candidates);
    check_output(args.output, &inputs)?;
    check_folder(args.output)?;
    if args.channels.is_some() == args.grid.is_some() {
        return Err(UsageError(
            "give exactly one of --channels (a channels.tsv or calibration.tsv) and --grid STEP (m)".into(),
        )
        .into());
    }
    let loaded = load_any_model(args.model)?;
    let model = loaded.field();
    let ranked = args.suggest || args.candidates.is_some();
    job::check(model, args.grid.is_some(), ranked).map_err(|e| refusal(e, &args))?;
    let channels = match (args.channels, args.grid) {
        (Some(p), _) => job::Channels::Given(read_channels(p)?),
        (None, Some(step)) => job::Channels::Grid(step),
        (None, None) => unreachable!("checked above"),
    };
    // Where each single coil's peak field is taken: the mapped points, else (the job's choice) for a
    // VSH model the sphere bounding its mapping, for a geometric model the channels' positions (near
    // small coils the field varies too fast for any other choice to mean much).
    let mapped = args.mapping.map(peak_points_of_mapping).transpose()?;
    let excitations = args.excitations.map(io::read_excitations).transpose()?;
    let candidate_model = args.candidates.map(load_model).transpose()?;
    let input = job::Input {
        model,
        channels,
        excitations: excitations.as_ref(),
        peak_points: mapped.as_ref().map(|(p, _)| p.as_slice()),
        candidates: match (&candidate_model, args.suggest) {
            (Some(m), _) => job::Candidates::Coils(m),
            (None, true) => job::Candidates::Components,
            (None, false) => job::Candidates::None,
        },
    };
    let options = job::Options {
        peak: args.peak,
        noise: args.noise,
    };
    let outcome = job::run(&input, &options).map_err(|e| refusal(e, &args))?;
    let where_ = match (&mapped, outcome.peak_points) {
        (Some((_, w)), _) => *w,
        (None, job::PeakPoints::Channels) => "the channels' positions",
        (None, _) => "the sphere bounding the mapped points",
    };
    let currents = &outcome.currents;
    crate::out!(
        "{} single coils at {}..{} A (each peaking at {} T over {where_}) and {} excitations as given; \
         white noise {} T on every response",
        currents.len(),
        sci(currents.iter().copied().fold(f64::INFINITY, f64::min)),
        sci(currents.iter().copied().fold(0.0, f64::max)),
        sci(args.peak),
        outcome.designed,
        sci(args.noise)
    );
    let (channels, pred) = (&outcome.channels, &outcome.predictions);
    summarize(pred);
    let (header, rows) = design_table(channels, pred);
    if let Some(s) = &outcome.suggestions {
        report_suggestions(&args, s, pred);
    }
    write_outputs(&args, model, channels, pred, &header, &rows, &inputs)
}

/// The job's refusals in the words of this command: its flags and its files.
fn refusal(e: coilcal::Error, args: &DesignArgs) -> anyhow::Error {
    use coilcal::Error as E;
    match e {
        E::Refused(Refused::NeedsVsh) => UsageError(format!(
            "{} is a geometric model: --grid, --suggest and --candidates work on VSH models (model.json); give \
             --channels (the sensors' geometry) and, optionally, --mapping (where the single-coil peak is taken)",
            args.model.display()
        ))
        .into(),
        E::Refused(Refused::UnknownCoil { coil, coils }) => header_cell_error(
            args.excitations.expect("only designed excitations name coils"),
            &coil,
            format!("`{coil}` names a coil that the model does not have"),
            format!(
                "the model's coils are {}; rename the column, or fit a model whose mapping has this coil",
                coils.join(", ")
            ),
        )
        .into(),
        E::Refused(Refused::PeakNotPositive { given: peak }) => {
            E::InvalidOption(format!("--peak must be a positive field in T, got {peak}")).into()
        }
        E::Refused(Refused::NoiseNotPositive { given: noise }) => E::InvalidOption(format!(
            "--noise must be a positive field noise in T, got {noise}"
        ))
        .into(),
        E::Refused(Refused::CandidateFrame {
            origin: o,
            lmax,
            candidate_origin: c,
            candidate_lmax,
        }) => anyhow::Error::from(E::Inconsistent(format!(
            "the candidate coil models must be expanded about the model's origin ({:.4}, {:.4}, {:.4}) m with lmax at most {lmax}; \
             they have origin ({:.4}, {:.4}, {:.4}) m and lmax {candidate_lmax}: refit them with --origin and --lmax",
            o[0], o[1], o[2], c[0], c[1], c[2]
        )))
        .context(format!(
            "candidate coils of {}",
            args.candidates.expect("only candidate coils have a frame").display()
        )),
        other => other.into(),
    }
}

/// `--channels`, unit-checked.
fn read_channels(p: &Path) -> Result<Vec<DesignChannel>> {
    let c = read_geometry(p)?;
    if unit_check() {
        let pos: Vec<Vec3> = c.iter().map(|c| c.position).collect();
        io::units::check_positions(p, "channel positions", &pos)?;
    }
    Ok(c)
}

/// design.tsv: its header and one row per channel.
fn design_table(
    channels: &[DesignChannel],
    pred: &[Prediction],
) -> (Vec<String>, Vec<Vec<String>>) {
    let rows: Vec<Vec<String>> = channels
        .iter()
        .zip(pred)
        .map(|(c, p)| {
            let mut row = vec![c.name.clone(), c.sensor.clone()];
            row.extend(c.position.iter().chain(c.axis.iter()).map(|v| fmt_num(*v)));
            row.extend([
                fmt_num(c.gain),
                cell(p.sd_pos),
                cell(p.sd_angle),
                cell(p.sd_gain),
                p.rank.to_string(),
                p.params.to_string(),
                cell(p.condition),
                p.status.as_str().to_string(),
                p.message.clone().unwrap_or_else(|| "n/a".into()),
            ]);
            row
        })
        .collect();
    let header = coilcal::schema::header(&coilcal::schema::DESIGN_COLUMNS);
    (header, rows)
}

/// The `--suggest` ranking: the ten candidates that most reduce the worst predicted sd, each
/// added alone.
fn report_suggestions(args: &DesignArgs, s: &[design::Suggestion], pred: &[Prediction]) {
    let base = design::worst(pred);
    crate::out!(
        "adding one candidate ({}) at {} T: best first; now worst sd_pos {:.4} mm, sd_angle {:.4} deg, sd_gain {:.4} %",
        if args.candidates.is_some() { "coils of the candidate set" } else { "pure VSH components" },
        sci(args.peak),
        base.0 * 1e3,
        base.1.to_degrees(),
        base.2 * 100.0
    );
    let lines: Vec<Vec<String>> = s
        .iter()
        .take(10)
        .map(|x| {
            vec![
                x.name.clone(),
                format!("{:.4}", x.worst.0 * 1e3),
                format!("{:.4}", x.worst.1.to_degrees()),
                format!("{:.4}", x.worst.2 * 100.0),
                x.unidentifiable.to_string(),
            ]
        })
        .collect();
    table(
        &[
            "candidate".into(),
            "worst sd_pos mm".into(),
            "worst sd_angle deg".into(),
            "worst sd_gain %".into(),
            "unidentifiable".into(),
        ],
        &lines,
    );
}

/// Draws the figure NAME_sd_pos beside design.tsv and writes both, together or not at all.
fn write_outputs(
    args: &DesignArgs,
    model: &dyn CoilField,
    channels: &[DesignChannel],
    pred: &[Prediction],
    header: &[String],
    rows: &[Vec<String>],
    inputs: &[&Path],
) -> Result<()> {
    // The figure first, so that a figure that cannot be drawn leaves no design.tsv behind.
    let stem = args
        .output
        .file_stem()
        .map_or("design".into(), |s| s.to_string_lossy().to_string());
    let dir = match args.output.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let mut sensors: Vec<([f64; 3], f64)> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (c, p) in channels.iter().zip(pred) {
        if seen.insert(c.sensor.as_str()) {
            sensors.push(([c.position.x, c.position.y, c.position.z], p.sd_pos));
        }
    }
    let map = figures::DesignMap {
        points: sensors,
        slice: args.grid.map(|g| {
            (
                [model.centre().x, model.centre().y, model.centre().z],
                g / 2.0,
            )
        }),
        title: format!(
            "Predicted position sd: noise {} T, peak {} T",
            sci(args.noise),
            sci(args.peak)
        ),
    };
    // The table and its figure are written together or not at all.
    let mut tx = io::Outputs::new();
    tx.stage_table(args.output, header, rows)?;
    let files = figures::design_map(&mut tx, &dir, &format!("{stem}_sd_pos"), &map)?;
    commit(tx, inputs)?;
    crate::out!("wrote {}", args.output.display());
    for f in files {
        crate::out!("wrote {}", f.display());
    }
    Ok(())
}

/// Prints the medians and the worst predictions, and the unidentifiable channels by reason.
fn summarize(pred: &[Prediction]) {
    let ok: Vec<&Prediction> = pred
        .iter()
        .filter(|p| p.status == DesignStatus::Ok)
        .collect();
    crate::out!("{} of {} channels identifiable", ok.len(), pred.len());
    if !ok.is_empty() {
        let w = ok.iter().fold((0.0f64, 0.0f64, 0.0f64), |a, p| {
            (a.0.max(p.sd_pos), a.1.max(p.sd_angle), a.2.max(p.sd_gain))
        });
        crate::out!(
            "  predicted one-sigma (Cramér–Rao): position median {:.4} mm, worst {:.4} mm; axis median {:.4} deg, \
             worst {:.4} deg; gain median {:.4} %, worst {:.4} %",
            median(ok.iter().map(|p| p.sd_pos)) * 1e3,
            w.0 * 1e3,
            median(ok.iter().map(|p| p.sd_angle)).to_degrees(),
            w.1.to_degrees(),
            median(ok.iter().map(|p| p.sd_gain)) * 100.0,
            w.2 * 100.0
        );
        crate::out!(
            "  condition of the linearised system: median {:.3e}, worst {:.3e}",
            median(ok.iter().map(|p| p.condition)),
            ok.iter().map(|p| p.condition).fold(0.0, f64::max)
        );
    }
    let mut reasons: Vec<(String, Vec<&str>)> = Vec::new();
    for p in pred.iter().filter(|p| p.status != DesignStatus::Ok) {
        let msg = p.message.clone().unwrap_or_default();
        match reasons.iter_mut().find(|(m, _)| *m == msg) {
            Some(e) => e.1.push(&p.channel),
            None => reasons.push((msg, vec![&p.channel])),
        }
    }
    for (msg, chans) in &reasons {
        let list = if chans.len() > 6 {
            format!("{} and {} more", chans[..6].join(", "), chans.len() - 6)
        } else {
            chans.join(", ")
        };
        eprintln!("unidentifiable: {list}: {msg}");
    }
}
