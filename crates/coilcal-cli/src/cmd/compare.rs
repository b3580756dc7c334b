//! `coilcal compare`: position, orientation and gain errors of an estimate against a reference.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::ValueEnum;
use coilcal::compare::Alignment;
use coilcal::io;
use coilcal::jobs::compare::{self as job, Warning};
use coilcal::num::fmt_num;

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

fn compare(
    estimated: &Path,
    reference: &Path,
    alignment: Alignment,
    output: Option<&Path>,
) -> Result<()> {
    if let Some(o) = output {
        check_output(o, &[estimated, reference])?;
    }
    let est = job::read_records(estimated)?;
    let reference_records = job::read_records(reference)?;
    let input = job::Input {
        estimated: &est,
        reference: &reference_records,
    };
    let outcome = job::run(&input, &job::Options { alignment })?;
    let file = |side: &job::Side| match side {
        job::Side::Estimate => estimated.display(),
        job::Side::Reference => reference.display(),
    };
    for w in &outcome.warnings {
        match w {
            Warning::Unmatched {
                missing_from,
                names,
            } => eprintln!(
                "warning: not in {}: {}",
                file(missing_from),
                names.join(", ")
            ),
            Warning::NoPosition { side, names } => eprintln!(
                "warning: {} rows without a position (n/a) in {} are not compared: {}",
                names.len(),
                file(side),
                names.join(", ")
            ),
            Warning::NotOk(rows) => {
                let named: Vec<String> = rows.iter().map(|(n, s)| format!("{n} ({s})")).collect();
                eprintln!(
                    "warning: {} rows of {} whose status is not ok are left out of the alignment and the \
                     summary: {}",
                    rows.len(),
                    estimated.display(),
                    named.join(", ")
                );
            }
            _ => eprintln!("warning: {w}"),
        }
    }
    let c = &outcome.comparison;
    if alignment != Alignment::None {
        crate::out!(
            "aligned {} to {} ({}): rotation {:.3} deg, translation {:.2} mm, scale {:.5}, residual RMS {:.3} mm",
            estimated.display(),
            reference.display(),
            alignment,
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
    let summary = outcome.summary();
    let stats = [
        ("position mm", summary.position, 1e3),
        ("angle deg", summary.angle, 180.0 / PI),
        ("gain %", summary.gain, 100.0),
    ];
    let summary_rows: Vec<Vec<String>> = stats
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
        outcome.ok(),
        if c.excluded.is_empty() && outcome.without_position() == 0 {
            String::new()
        } else {
            format!(
                " ({} not ok and {} without a position left out)",
                c.excluded.len(),
                outcome.without_position()
            )
        }
    );
    table(
        &["error", "mean", "RMS", "max", "n"].map(String::from),
        &summary_rows,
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
