//! One function per subcommand: read the inputs, call the library, print the report, write the output.

use std::path::Path;

use anyhow::{Context, Result};
use coilcal::calibrate::{self, CalibrateParams, Stage, Start, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::io::{self, fmt_num, CalibrationRow};
use coilcal::model::{self, FitParams, Model};
use coilcal::vsh::{self, Basis};
use coilcal::Vec3;

use crate::report::{percent, sci, table};

/// A misuse of the command line that clap cannot see (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// The absolute form of `p` with its folder resolved, whether or not the file itself exists yet.
fn normalized(p: &Path) -> Option<std::path::PathBuf> {
    let abs = std::path::absolute(p).ok()?;
    let folder = abs.parent()?.canonicalize().ok()?;
    Some(folder.join(abs.file_name()?))
}

/// Whether two paths name the same file.
fn same_file(a: &Path, b: &Path) -> bool {
    a == b || (normalized(a).is_some() && normalized(a) == normalized(b))
}

/// Refuses an output path that is one of the inputs.
fn check_output(output: &Path, inputs: &[&Path]) -> Result<()> {
    for input in inputs {
        if same_file(output, input) {
            return Err(UsageError(format!(
                "the output {} is also an input; coilcal never overwrites its inputs: choose another -o",
                output.display()
            ))
            .into());
        }
    }
    Ok(())
}

fn load_model(path: &Path) -> Result<Model> {
    let file = io::read_model(path)?;
    Model::from_file(&file).with_context(|| format!("in {}", path.display()))
}

pub fn basis(points: &Path, lmax: usize, output: &Path) -> Result<()> {
    check_output(output, &[points])?;
    let basis = Basis::new(lmax)?;
    let pts = io::read_points(points)?;
    let header: Vec<String> = ["x", "y", "z", "l", "m", "Bx", "By", "Bz"]
        .iter()
        .map(|s| s.to_string())
        .collect();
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
    io::write_table(output, &header, &rows)?;
    println!(
        "wrote {} basis functions at {} points to {}",
        basis.len(),
        pts.len(),
        output.display()
    );
    Ok(())
}

pub fn fit_model(
    mapping_path: &Path,
    lmax: &str,
    max_lmax: usize,
    folds: usize,
    origin: Option<[f64; 3]>,
    output: &Path,
) -> Result<()> {
    check_output(output, &[mapping_path])?;
    let fixed = match lmax {
        "auto" => None,
        text => Some(text.parse::<usize>().map_err(|_| {
            UsageError(format!(
                "--lmax must be a degree (e.g. 5) or `auto`, got `{text}`"
            ))
        })?),
    };
    let mapping = io::read_mapping(mapping_path)?;
    let origin = origin.map(|o| Vec3::new(o[0], o[1], o[2]));
    let lmax = if let Some(l) = fixed {
        l
    } else {
        let cv = model::cross_validate(&mapping, max_lmax, folds, origin)?;
        println!(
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
        cv.best
    };
    let (model, report) = model::fit(&mapping, &FitParams { lmax, origin })?;
    println!(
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
    println!(
        "condition number of the (scaled) mapping matrix S: {:.3e}",
        report.condition
    );
    let mut header = vec!["coil".to_string(), "nRMSE %".to_string()];
    header.extend((1..=lmax).map(|l| format!("E(l={l}) %")));
    let rows: Vec<Vec<String>> = model
        .coils
        .iter()
        .enumerate()
        .map(|(c, name)| {
            let mut row = vec![name.clone(), percent(report.nrmse[c])];
            row.extend(report.energy_share[c].iter().map(|e| percent(*e)));
            row
        })
        .collect();
    println!("per coil: fit error, and share of field energy per degree in the mapped ball:");
    table(&header, &rows);
    io::write_model(output, &model.to_file(&report))?;
    println!("wrote {}", output.display());
    Ok(())
}

pub fn currents(
    model_path: &Path,
    peak: f64,
    components: &str,
    max_current: Option<f64>,
    mapping: Option<&Path>,
    output: &Path,
) -> Result<()> {
    let mut inputs = vec![model_path];
    inputs.extend(mapping);
    check_output(output, &inputs)?;
    let model = load_model(model_path)?;
    let components = currents::parse_components(components, model.lmax())?;
    let (points, where_) = match mapping {
        Some(p) => (io::read_mapping(p)?.positions, "the mapped points"),
        None => (
            currents::sphere_points(&model.origin, model.reference_radius, 2000),
            "the sphere bounding the mapped points",
        ),
    };
    let report = currents::design(
        &model,
        &points,
        &CurrentsParams {
            components,
            peak,
            max_current,
        },
    )?;
    println!(
        "condition number of the (energy-scaled) coil coefficient matrix B: {:.3e}",
        report.condition
    );
    println!(
        "each excitation scaled to a peak of {} T over {where_}:",
        sci(peak)
    );
    let rows: Vec<Vec<String>> = report
        .designs
        .iter()
        .map(|d| {
            vec![
                d.name.clone(),
                vsh::component_name(d.l, d.m),
                percent(d.purity),
                sci(d.max_current),
            ]
        })
        .collect();
    table(
        &[
            "excitation".into(),
            "component".into(),
            "purity %".into(),
            "max |I| A".into(),
        ],
        &rows,
    );
    let exc = io::Excitations {
        names: report.designs.iter().map(|d| d.name.clone()).collect(),
        coils: model.coils.clone(),
        currents: report.designs.iter().map(|d| d.currents.clone()).collect(),
    };
    io::write_excitations(output, &exc)?;
    println!("wrote {}", output.display());
    Ok(())
}

pub struct CalibrateArgs<'a> {
    pub model: &'a Path,
    pub responses: &'a Path,
    pub excitations: Option<&'a Path>,
    pub channels: Option<&'a Path>,
    pub joint: bool,
    pub first_order_only: bool,
    pub positions: Option<&'a Path>,
    pub output: &'a Path,
}

pub fn calibrate(args: CalibrateArgs) -> Result<()> {
    let mut inputs = vec![args.model, args.responses];
    inputs.extend(args.excitations);
    inputs.extend(args.channels);
    let sd_path = io::sidecar_path(args.responses, "sd");
    inputs.push(&sd_path);
    check_output(args.output, &inputs)?;
    if let Some(p) = args.positions {
        check_output(p, &inputs)?;
        if same_file(p, args.output) {
            return Err(UsageError("--positions and -o name the same file".into()).into());
        }
    }
    let model = load_model(args.model)?;
    let responses = io::read_responses(args.responses)?;
    let excitations = args.excitations.map(io::read_excitations).transpose()?;
    let channels = args.channels.map(io::read_channels).transpose()?;
    let assembled = calibrate::assemble(
        &model,
        &responses,
        excitations.as_ref(),
        channels.as_deref(),
    )
    .with_context(|| {
        format!(
            "{} (with {})",
            args.responses.display(),
            args.excitations
                .map_or("no --excitations".to_string(), |e| e.display().to_string())
        )
    })?;
    for w in &assembled.warnings {
        eprintln!("warning: {w}");
    }
    let params = CalibrateParams {
        stage: if args.first_order_only {
            Stage::FirstOrder
        } else {
            Stage::Full
        },
        joint: args.joint,
        ..Default::default()
    };
    let started = std::time::Instant::now();
    let results =
        calibrate::calibrate(&model, &assembled.excitations, &assembled.channels, &params);
    let elapsed = started.elapsed();
    let rows: Vec<CalibrationRow> = results
        .iter()
        .map(|r| CalibrationRow {
            channel: r.channel.clone(),
            sensor: r.sensor.clone(),
            position: r.position,
            axis: r.axis(),
            gain: r.gain(),
            sd_pos: r.sd_pos,
            sd_angle: r.sd_angle,
            sd_gain: r.sd_gain,
            rel_residual: r.rel_residual,
            status: r.status.as_str().to_string(),
        })
        .collect();
    let ok = results.iter().filter(|r| r.status == Status::Ok).count();
    println!(
        "calibrated {ok} of {} channels ({}, {}) in {:.1} ms",
        results.len(),
        if args.first_order_only {
            "first-order estimate only"
        } else {
            "first-order start, then full fit"
        },
        if args.joint {
            "channels of a sensor share a position"
        } else {
            "channels fitted separately"
        },
        elapsed.as_secs_f64() * 1e3
    );
    let starts = [
        (
            Start::FirstOrder,
            "first-order estimate from the recorded excitations",
        ),
        (
            Start::VirtualFirstOrder,
            "first-order estimate from virtual excitations (combinations of the recorded ones)",
        ),
        (Start::Nominal, "nominal geometry of channels.tsv"),
    ];
    for (kind, what) in starts {
        let n = results.iter().filter(|r| r.start == kind).count();
        if n > 0 {
            println!("  {n} started from the {what}");
        }
    }
    let good: Vec<&calibrate::ChannelResult> =
        results.iter().filter(|r| r.status == Status::Ok).collect();
    if !good.is_empty() && !args.first_order_only {
        let med = |f: &dyn Fn(&calibrate::ChannelResult) -> f64| {
            let mut v: Vec<f64> = good
                .iter()
                .map(|r| f(r))
                .filter(|x| x.is_finite())
                .collect();
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        println!(
            "  median one-sigma uncertainty: position {:.3} mm, axis {:.4} deg, gain {:.4} %; median relative residual {:.2e}",
            med(&|r| r.sd_pos) * 1e3,
            med(&|r| r.sd_angle).to_degrees(),
            med(&|r| r.sd_gain) * 100.0,
            med(&|r| r.rel_residual)
        );
    }
    // Failures, one line per distinct reason.
    let mut reasons: Vec<(Status, String, Vec<&str>)> = Vec::new();
    for r in results.iter().filter(|r| r.status != Status::Ok) {
        let msg = r.message.clone().unwrap_or_default();
        match reasons
            .iter_mut()
            .find(|(s, m, _)| *s == r.status && *m == msg)
        {
            Some(entry) => entry.2.push(&r.channel),
            None => reasons.push((r.status, msg, vec![&r.channel])),
        }
    }
    for (status, msg, chans) in &reasons {
        let list = if chans.len() > 6 {
            format!("{} and {} more", chans[..6].join(", "), chans.len() - 6)
        } else {
            chans.join(", ")
        };
        eprintln!("{}: {list}: {msg}", status.as_str());
    }
    io::write_calibration(args.output, &rows)?;
    println!("wrote {}", args.output.display());
    if let Some(p) = args.positions {
        let header: Vec<String> = ["name", "Px", "Py", "Pz", "Ox", "Oy", "Oz"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let lines: Vec<Vec<String>> = rows
            .iter()
            .filter(|r| r.status == "ok")
            .map(|r| {
                let mut line = vec![r.channel.clone()];
                line.extend(r.position.iter().chain(r.axis.iter()).map(|v| fmt_num(*v)));
                line
            })
            .collect();
        io::write_table(p, &header, &lines)?;
        println!("wrote {}", p.display());
    }
    if ok == 0 && !results.is_empty() {
        return Err(anyhow::anyhow!(
            "no channel could be calibrated (see the reasons above)"
        ));
    }
    Ok(())
}
