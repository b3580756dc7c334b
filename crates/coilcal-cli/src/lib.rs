//! `coilcal`: calibrate and localize magnetometers with electromagnetic coils.
//!
//! The command line as a library, so that the binary (`src/main.rs`) and the Python package's
//! `coilcal` command run the same code. Glue only: [`run`] parses the arguments, hands each
//! subcommand to its module and maps errors to exit codes (0 success, 1 a computation that failed,
//! 2 bad input or options; 130 and 143 after SIGINT and SIGTERM). The modules, bottom to top: the
//! shared helpers (`common`, `report`, `figures`, `html`), the subcommands (`cmd`), the demo
//! (`demo`, which runs the subcommands' pieces); none imports a module above it (tests/layers.rs).

mod cmd;
mod common;
mod demo;
mod figures;
mod html;
mod report;

use std::ffi::OsString;

use clap::{Parser, Subcommand};

/// Calibrate and localize magnetic-field sensors with electromagnetic coils (Iivanainen et al., Sensors 2022).
#[derive(Parser, Debug)]
#[command(name = "coilcal", version, long_about = None)]
struct Cli {
    /// Skip the checks that positions are in metres and coil fields in T/A.
    #[arg(long, global = true)]
    no_unit_check: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write the VSH basis fields at given points (bfieldtools "energy" convention, R = 1 m).
    Basis(cmd::basis::Args),
    /// Fit VSH models of every coil to a reference-magnetometer mapping (Eq. 4).
    FitModel(cmd::fit_model::Args),
    /// Design coil currents for homogeneous and gradient fields (Eq. 7).
    Currents(cmd::currents::Args),
    /// Estimate gain, position and orientation of every channel (Eqs. 5-6, then Eq. 2).
    Calibrate(cmd::calibrate::Args),
    /// Estimate the coils' fields and every channel's gain, position and orientation together from the
    /// responses of all channels to all coils, with a few reference channels of known geometry.
    SelfCalibrate(cmd::self_calibrate::Args),
    /// Predicted accuracy (Cramér–Rao) of every channel before measuring, for a coil model, a drive
    /// and a noise level; identifiability; `--suggest` ranks components or coils to add.
    Design(cmd::design::Args),
    /// Choose N mapping placements that determine the coil models best (greedy D- or A-optimal).
    DesignMapping(cmd::design_mapping::Args),
    /// Localize magnetic dipoles (phantom coils) with a calibrated or nominal array geometry.
    Localize(cmd::localize::Args),
    /// Position, orientation and gain errors of an estimate against a reference (calibration,
    /// channels or dipole tables), optionally after Umeyama alignment.
    Compare(cmd::compare::Args),
    /// Response amplitudes from a raw recording (NAME.npy + NAME.json) by lock-in detection.
    Lockin(cmd::lockin::Args),
    /// Track a moving array from a multiplexed recording (every coil driven at once at its own
    /// frequency): sliding-window lock-in, then an update of every sensor's position and gains per
    /// window from the previous estimate; optionally a rigid head-movement trace.
    Track(cmd::track::Args),
    /// Run the paper's whole experiment on the simulated lab: models, excitations, fluxgate validation,
    /// OPM calibration, phantom localization; figures and report.html.
    Demo(demo::Args),
    /// Refine a geometric coil model (geometry.json) from a mapping: each coil's centre, normal and
    /// turns x area; reports the corrections and the residual before and after.
    FitGeometry(cmd::fit_geometry::Args),
    /// Simulate the paper's lab and write a dataset folder in the FORMATS.md layout.
    Simulate(cmd::simulate::Args),
    /// Export a calibration for MNE-Python: the FIL-OPMEG files mne.io.read_raw_fil reads
    /// (ROOT_positions.tsv, bad channels in ROOT_channels.tsv, ROOT_coordsystem.json) and/or a
    /// fine-calibration file for mne.preprocessing.maxwell_filter.
    Export(cmd::export::Args),
}

/// Exit code 2 for bad input or options, 1 for a computation that failed.
pub fn exit_code(err: &anyhow::Error) -> u8 {
    use coilcal::Error as E;
    for cause in err.chain() {
        if let Some(e) = cause.downcast_ref::<E>() {
            return match e {
                E::File(_) | E::Inconsistent(_) | E::InvalidOption(_) | E::NotEnoughData(_) => 2,
                _ => 1,
            };
        }
        if cause.downcast_ref::<coilcal::error::FileError>().is_some()
            || cause.downcast_ref::<common::UsageError>().is_some()
        {
            return 2;
        }
    }
    1
}

/// An error as the command line says it: a check the user may turn off is named by its flag.
fn said(cause: &(dyn std::error::Error + 'static)) -> String {
    let file = cause
        .downcast_ref::<coilcal::error::FileError>()
        .or_else(|| match cause.downcast_ref() {
            Some(coilcal::Error::File(e)) => Some(e),
            _ => None,
        });
    match file {
        Some(e) => e.render(|check| match check {
            coilcal::error::Check::Units => "pass --no-unit-check".to_string(),
            _ => format!("turn {check} off"),
        }),
        None => cause.to_string(),
    }
}

/// On SIGINT or SIGTERM: remove the temporaries of the outputs being written (nothing is left half
/// written, no `.NAME.tmp-PID-N` file stays behind), then exit with 128 + the signal (130, 143).
/// Once per process, however often [`run`] is called.
fn handle_signals() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(install_signal_handlers);
}

fn install_signal_handlers() {
    use signal_hook::consts::{SIGINT, SIGTERM};
    match signal_hook::iterator::Signals::new([SIGINT, SIGTERM]) {
        Ok(mut signals) => {
            std::thread::spawn(move || {
                if let Some(signal) = signals.forever().next() {
                    coilcal::io::remove_temporaries();
                    std::process::exit(128 + signal);
                }
            });
        }
        Err(e) => eprintln!(
            "warning: cannot handle SIGINT/SIGTERM ({e}); an interrupted run may leave temporary files"
        ),
    }
}

/// The demo's exit code: its inputs are the configuration and the output folder (exit 2 when they are
/// bad); everything else it computes from its own simulated data, so any other failure is a failed
/// computation (exit 1), whatever the library calls it.
fn demo_exit_code(err: &anyhow::Error) -> u8 {
    let bad_input = err.chain().any(|cause| {
        matches!(
            cause.downcast_ref::<coilcal::Error>(),
            Some(coilcal::Error::File(_))
        ) || cause.downcast_ref::<coilcal::error::FileError>().is_some()
            || cause.downcast_ref::<common::UsageError>().is_some()
    });
    if bad_input {
        2
    } else {
        1
    }
}

/// Runs the command line on `args` (the program name first, as `std::env::args_os` gives them) and
/// returns the exit code. `--help`, `--version` and a usage error print what clap prints and return
/// its exit code (0, or 2) instead of exiting; the first call installs the SIGINT/SIGTERM handler,
/// which exits the process.
pub fn run<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let code = run_parsed(args);
    // A caller other than `main` (the Python package) exits without Rust's flush of stdout.
    let _ = std::io::Write::flush(&mut std::io::stdout());
    code
}

fn run_parsed<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            // What `Cli::parse` does, without leaving the process.
            let _ = e.print();
            return u8::try_from(e.exit_code()).unwrap_or(2);
        }
    };
    handle_signals();
    let is_demo = matches!(cli.command, Command::Demo(_));
    common::UNIT_CHECK.store(!cli.no_unit_check, std::sync::atomic::Ordering::Relaxed);
    let result = match cli.command {
        Command::Basis(a) => cmd::basis::run(a),
        Command::FitModel(a) => cmd::fit_model::run(a),
        Command::Currents(a) => cmd::currents::run(a),
        Command::Calibrate(a) => cmd::calibrate::run(a),
        Command::SelfCalibrate(a) => cmd::self_calibrate::run(a),
        Command::Design(a) => cmd::design::run(a),
        Command::DesignMapping(a) => cmd::design_mapping::run(a),
        Command::Localize(a) => cmd::localize::run(a),
        Command::Compare(a) => cmd::compare::run(a),
        Command::Lockin(a) => cmd::lockin::run(a),
        Command::Track(a) => cmd::track::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Simulate(a) => cmd::simulate::run(a),
        Command::FitGeometry(a) => cmd::fit_geometry::run(a),
        Command::Export(a) => cmd::export::run(a),
    };
    match result {
        Ok(()) => 0,
        Err(err) => {
            eprintln!("error: {}", said(err.as_ref()));
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {}", said(cause));
            }
            if is_demo {
                demo_exit_code(&err)
            } else {
                exit_code(&err)
            }
        }
    }
}
