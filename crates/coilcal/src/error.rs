//! The library's error type. Every variant says what went wrong and, where it can, what to do next.

use crate::io::FileError;

/// Why a coilcal operation failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be read or written, or is malformed; the inner error names file, line and column.
    #[error(transparent)]
    File(#[from] FileError),

    /// Inputs that are each well formed but do not fit together (e.g. an excitation naming an unknown coil).
    #[error("{0}")]
    Inconsistent(String),

    /// Too few data for the requested model, e.g. more VSH coefficients than mapping readings.
    #[error("not enough data: {0}")]
    NotEnoughData(String),

    /// The excitations cannot determine the wanted parameters; the message names the missing components.
    #[error("not identifiable: {0}")]
    Unidentifiable(String),

    /// A numerical step failed (singular matrix, no convergence), with what was being computed.
    #[error("numerical failure: {0}")]
    Numerical(String),

    /// An option value outside its allowed range.
    #[error("invalid option: {0}")]
    InvalidOption(String),
}

/// Shorthand for results of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
