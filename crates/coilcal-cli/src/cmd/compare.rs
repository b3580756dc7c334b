//! `coilcal compare`: position, orientation and gain errors of an estimate against a reference.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::ValueEnum;
use coilcal::compare::{Alignment, Record};
use coilcal::io::{self, fmt_num};

use crate::common::{check_output, commit};
use crate::report::table;

/// The options of `compare`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The estimate.
    estimated: PathBuf,
    /// The reference.
    reference: PathBuf,
    /// Align the estimate to the reference first.
    #[arg(long, value_enum, default_value_t = AlignArg::None)]
    align: AlignArg,
    /// Also write the per-record errors (SI units).
    #[arg(short, long)]
    output: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum AlignArg {
    /// Compare as given.
    None,
    /// Rotation and translation (Umeyama).
    Rigid,
    /// Rotation, translation and scale.
    Similarity,
}

/// `coilcal compare`.
pub fn run(args: Args) -> Result<()> {
    let alignment = match args.align {
        AlignArg::None => Alignment::None,
        AlignArg::Rigid => Alignment::Rigid,
        AlignArg::Similarity => Alignment::Similarity,
    };
    compare(
        &args.estimated,
        &args.reference,
        alignment,
        args.output.as_deref(),
    )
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

fn compare(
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
