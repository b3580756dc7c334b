//! `coilcal design-mapping`: the mapping placements that determine the coil models best (greedy D- or
//! A-optimal; library: `coilcal::jobs::design_mapping`).

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::ValueEnum;
use coilcal::design::mapping::{self, Criterion, MappingParams, Placement};
use coilcal::io;
use coilcal::jobs::design_mapping as job;
use coilcal::num::fmt_num;
use coilcal::Vec3;

use super::design::cell;
use super::options::{library_word, parse_vec3};
use crate::common::{check_folder, check_output, unit_check, UsageError};

/// The options of `design-mapping`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Candidate placements: a points table (x y z; a triaxial reading at each) or a table of
    /// readings with nx ny nz (and placement) such as mapping.tsv.
    #[arg(long)]
    candidates: Option<PathBuf>,
    /// Instead of --candidates: triaxial placements on a cubic grid of this spacing (m).
    #[arg(long)]
    grid: Option<f64>,
    /// Radius of the grid's ball (m).
    #[arg(long)]
    radius: Option<f64>,
    /// Centre of the grid's ball x,y,z (m); default the origin.
    #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
    centre: Option<[f64; 3]>,
    /// Highest VSH degree of the models to be fitted.
    #[arg(long, default_value_t = 5)]
    lmax: usize,
    /// Number of placements to choose.
    #[arg(long)]
    count: usize,
    /// A-optimal: smallest summed coefficient variance, i.e. the model's field variance over the
    /// mapped ball; D-optimal: largest det of the information.
    #[arg(long, value_enum, default_value_t = CriterionArg::A)]
    criterion: CriterionArg,
    /// Expansion origin x,y,z (m); default the mean of the candidate readings.
    #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
    origin: Option<[f64; 3]>,
    /// Output (design_mapping.tsv).
    #[arg(short, long)]
    output: PathBuf,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum CriterionArg {
    /// Minimise tr M⁻¹ (the model's field variance over the mapped ball).
    A,
    /// Maximise det M.
    D,
}

impl From<CriterionArg> for Criterion {
    fn from(a: CriterionArg) -> Self {
        library_word(a)
    }
}

/// `coilcal design-mapping`.
pub fn run(args: Args) -> Result<()> {
    design_mapping(DesignMappingArgs {
        candidates: args.candidates.as_deref(),
        grid: args.grid,
        radius: args.radius,
        centre: args.centre,
        lmax: args.lmax,
        count: args.count,
        criterion: args.criterion.into(),
        origin: args.origin,
        output: &args.output,
    })
}

/// Options of `coilcal design-mapping`.
pub struct DesignMappingArgs<'a> {
    pub candidates: Option<&'a Path>,
    pub grid: Option<f64>,
    pub radius: Option<f64>,
    pub centre: Option<[f64; 3]>,
    pub lmax: usize,
    pub count: usize,
    pub criterion: Criterion,
    pub origin: Option<[f64; 3]>,
    pub output: &'a Path,
}

/// Candidate placements from a table: with `nx ny nz`, each row a reading (rows sharing `placement`
/// are one placement, as in mapping.tsv); without, each row `x y z` a triaxial placement.
fn read_candidates(path: &Path) -> Result<Vec<Placement>> {
    let t = io::Table::read(path)?;
    let c = t.require_all(&["x", "y", "z"])?;
    let axes = ["nx", "ny", "nz"].map(|n| t.column(n));
    let placement = t.column("placement");
    let mut points = Vec::new();
    let mut readings = Vec::new();
    for row in 0..t.rows.len() {
        let p = Vec3::new(
            t.number(row, c[0])?,
            t.number(row, c[1])?,
            t.number(row, c[2])?,
        );
        points.push(p);
        if let [Some(a), Some(b), Some(d)] = axes {
            let n = Vec3::new(t.number(row, a)?, t.number(row, b)?, t.number(row, d)?);
            if n.norm() < 1e-6 {
                return Err(t.cell_error(row, a, "the axis nx ny nz is zero").into());
            }
            let name = placement
                .map(|k| t.text(row, k).to_string())
                .unwrap_or_else(|| format!("r{:04}", row + 1));
            readings.push((name, p, n.normalize()));
        }
    }
    if unit_check() {
        io::units::check_positions(path, "candidate positions", &points)?;
    }
    if axes.iter().all(|a| a.is_none()) {
        return Ok(mapping::triaxial_placements(&points));
    }
    if axes.iter().any(|a| a.is_none()) {
        return Err(coilcal::error::FileError::new(path, "has some but not all of the columns nx ny nz")
            .at_line(t.header_line)
            .with_hint("give all three axis columns (one reading per row), or none (a triaxial reading at each point)")
            .into());
    }
    let mut out: Vec<Placement> = Vec::new();
    for (name, p, n) in readings {
        match out.iter_mut().find(|q| q.name == name) {
            Some(q) => q.readings.push((p, n)),
            None => out.push(Placement {
                name,
                readings: vec![(p, n)],
            }),
        }
    }
    Ok(out)
}

fn design_mapping(args: DesignMappingArgs) -> Result<()> {
    let inputs: Vec<&Path> = args.candidates.into_iter().collect();
    check_output(args.output, &inputs)?;
    check_folder(args.output)?;
    let candidates = match (args.candidates, args.grid) {
        (Some(p), None) => job::Candidates::Given(read_candidates(p)?),
        (None, Some(step)) => {
            let radius = args.radius.ok_or_else(|| {
                UsageError("--grid needs --radius R (m), the radius of the volume to map".into())
            })?;
            job::Candidates::Grid {
                centre: args.centre.map_or(Vec3::zeros(), Vec3::from),
                radius,
                step,
            }
        }
        _ => {
            return Err(UsageError(
                "give exactly one of --candidates (a points table or mapping.tsv) and --grid STEP (m) with --radius"
                    .into(),
            )
            .into())
        }
    };
    let params = MappingParams {
        lmax: args.lmax,
        origin: args.origin.map(Vec3::from),
        count: args.count,
        criterion: args.criterion,
    };
    let job::Outcome {
        placements,
        design: d,
    } = job::run(candidates, &params)?;
    let (dr, ar) = (
        *d.d_ratio.last().expect("count >= 1"),
        *d.a_ratio.last().expect("count >= 1"),
    );
    crate::out!(
        "chose {} of {} candidate placements ({}-optimal, lmax {}: {} coefficients per coil; origin ({:.4}, {:.4}, {:.4}) m, radius {:.4} m)",
        d.chosen.len(),
        placements.len(),
        match args.criterion {
            Criterion::A => "A",
            Criterion::D => "D",
        },
        args.lmax,
        d.coefficients,
        d.origin.x,
        d.origin.y,
        d.origin.z,
        d.radius
    );
    match d.d_ratio.iter().position(|r| *r > 0.0) {
        Some(k) => crate::out!(
            "  against all candidates: (det M / det M_all)^(1/n) = {dr:.4}, tr M^-1 / tr M_all^-1 = {ar:.4} \
             (coefficient variance {ar:.2}x that of mapping every candidate); all coefficients determined from placement {}",
            k + 1
        ),
        None => crate::out!(
            "  the {} chosen placements cannot determine all {} coefficients: choose more (--count) or lower --lmax",
            d.chosen.len(),
            d.coefficients
        ),
    }
    let header = coilcal::schema::header(&coilcal::schema::DESIGN_MAPPING_COLUMNS);
    let rows: Vec<Vec<String>> = d
        .chosen
        .iter()
        .enumerate()
        .map(|(k, &i)| {
            let p = &placements[i];
            let c = p.centre();
            vec![
                (k + 1).to_string(),
                p.name.clone(),
                fmt_num(c.x),
                fmt_num(c.y),
                fmt_num(c.z),
                p.readings.len().to_string(),
                fmt_num(d.d_ratio[k]),
                cell(d.a_ratio[k]),
            ]
        })
        .collect();
    io::write_table(args.output, &header, &rows)?;
    crate::out!("wrote {}", args.output.display());
    Ok(())
}
