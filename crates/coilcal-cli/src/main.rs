//! `coilcal`: the command line of `coilcal_cli` (src/lib.rs), which the Python package's `coilcal`
//! command runs too.

use std::process::ExitCode;

fn main() -> ExitCode {
    ExitCode::from(coilcal_cli::run(std::env::args_os()))
}
