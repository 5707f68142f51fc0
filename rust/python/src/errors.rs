//! The one place where errors become Python exceptions.
//!
//! [`CoreErr`] is a newtype over [`hbrl_core::Error`] (the pattern of polars' `PyPolarsErr`):
//! `From<hbrl_core::Error>` lets `?` lift a core result inside the binding's functions, which
//! return [`BindResult`], and `From<CoreErr> for PyErr` turns it into the Python exception when
//! the function returns. Bad arguments become `ValueError`; numerical failures (a solver
//! breakdown, a non-finite result) become `RuntimeError`. The message is the core's, unchanged:
//! it starts with the name of the argument at fault.

use hbrl_core::Error;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::PyErr;

/// A core error on its way to Python.
#[derive(Debug)]
pub struct CoreErr(pub Error);

/// The result type of every binding function.
pub type BindResult<T> = Result<T, CoreErr>;

impl From<Error> for CoreErr {
    fn from(e: Error) -> Self {
        Self(e)
    }
}

impl From<CoreErr> for PyErr {
    fn from(e: CoreErr) -> Self {
        let msg = e.0.to_string();
        if e.0.is_numerical() {
            PyRuntimeError::new_err(msg)
        } else {
            PyValueError::new_err(msg)
        }
    }
}

/// A binding-level argument error (`"{name}: {what}"`, a `ValueError`).
pub fn arg_err(name: &str, what: impl std::fmt::Display) -> CoreErr {
    CoreErr(Error::Invalid {
        name: name.to_owned(),
        what: what.to_string(),
    })
}

/// A count argument (`>= 1`) given as a Python int.
pub fn count(name: &str, value: i64) -> BindResult<usize> {
    match usize::try_from(value) {
        Ok(v) if v >= 1 => Ok(v),
        _ => Err(CoreErr(Error::Param {
            name: name.to_owned(),
            what: "must be >= 1".to_owned(),
            value: value as f64,
        })),
    }
}
