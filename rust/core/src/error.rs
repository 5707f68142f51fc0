//! The one error type of the core. Every message names the offending argument.

use thiserror::Error;

/// Result alias used throughout the core.
pub type Result<T> = std::result::Result<T, Error>;

/// Everything that can go wrong in the core: bad input, or a failed factorisation.
///
/// The `Display` text is the user-facing message (the Python binding forwards it unchanged, as a
/// `ValueError` for bad input and a `RuntimeError` for a numerical failure, see
/// [`Error::is_numerical`]); it always starts with the name of the argument at fault.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// A grid-shaped array has the wrong number of values.
    #[error("{name}: expected shape ({gy}, {gx}), got {got} values")]
    Shape {
        name: String,
        gy: usize,
        gx: usize,
        got: usize,
    },
    /// A non-grid array has the wrong length.
    #[error("{name}: expected {expected} values, got {got}")]
    Length {
        name: String,
        expected: usize,
        got: usize,
    },
    /// One value of an array breaks its rule (`what` says the rule).
    #[error("{name}: {what} (cell {cell} is {value})")]
    BadValue {
        name: String,
        what: String,
        cell: usize,
        value: f64,
    },
    /// A scalar parameter is out of its range (`what` says the rule).
    #[error("{name} {what} (got {value})")]
    Param {
        name: String,
        what: String,
        value: f64,
    },
    /// Any other invalid argument.
    #[error("{name}: {what}")]
    Invalid { name: String, what: String },
    /// The numerical solver failed (e.g. the sparse Cholesky factorisation).
    #[error("solver: {0}")]
    Solver(String),
    /// A computed result is not finite (NaN or infinite) although the input was valid.
    #[error("{name}: the computed result is not finite ({what})")]
    NonFinite { name: String, what: String },
}

impl Error {
    /// `true` for a numerical failure (solver breakdown, non-finite result), `false` for bad
    /// input.
    pub fn is_numerical(&self) -> bool {
        matches!(self, Error::Solver(_) | Error::NonFinite { .. })
    }

    pub(crate) fn param(name: &str, what: &str, value: f64) -> Self {
        Error::Param {
            name: name.to_owned(),
            what: what.to_owned(),
            value,
        }
    }

    pub(crate) fn invalid(name: &str, what: impl Into<String>) -> Self {
        Error::Invalid {
            name: name.to_owned(),
            what: what.into(),
        }
    }

    pub(crate) fn bad_value(name: &str, what: &str, cell: usize, value: f64) -> Self {
        Error::BadValue {
            name: name.to_owned(),
            what: what.to_owned(),
            cell,
            value,
        }
    }
}

/// `value` must be finite and `> 0`.
pub(crate) fn check_positive(name: &str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(Error::param(name, "must be finite and > 0", value))
    }
}

/// `value` must be finite and `>= 0`.
pub(crate) fn check_nonneg(name: &str, value: f64) -> Result<()> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(Error::param(name, "must be finite and >= 0", value))
    }
}

/// A grid-shaped slice must hold exactly `gy * gx` values.
pub(crate) fn check_shape(name: &str, got: usize, gy: usize, gx: usize) -> Result<()> {
    if gy.checked_mul(gx) == Some(got) {
        Ok(())
    } else {
        Err(Error::Shape {
            name: name.to_owned(),
            gy,
            gx,
            got,
        })
    }
}
