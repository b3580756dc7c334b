//! `coilcal basis`: the VSH basis fields at given points.

use std::path::{Path, PathBuf};

use anyhow::Result;
use coilcal::io;
use coilcal::num::fmt_num;
use coilcal::vsh::{self, Basis};
use coilcal::Vec3;

use super::options::degree_parser;
use crate::common::{check_output, commit, UsageError};

/// The options of `basis`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Points table with columns x y z (m, relative to the expansion origin).
    #[arg(long)]
    points: PathBuf,
    /// Highest degree l (1 to 60).
    #[arg(long, value_parser = degree_parser())]
    lmax: usize,
    /// Output table (x y z l m Bx By Bz).
    #[arg(short, long)]
    output: PathBuf,
}

/// `coilcal basis`.
pub fn run(args: Args) -> Result<()> {
    basis(&args.points, args.lmax, &args.output)
}

/// The most rows `basis` writes (points × basis functions).
const MAX_BASIS_ROWS: usize = 1_000_000;

fn basis(points: &Path, lmax: usize, output: &Path) -> Result<()> {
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
    let header = coilcal::schema::header(&coilcal::schema::BASIS_COLUMNS);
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
