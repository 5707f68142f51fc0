//! The one place where errors become Python exceptions: every core error and every argument
//! error of the binding is a `ValueError` whose message names the argument.

use hbrl_core::Error;
use pyo3::exceptions::PyValueError;
use pyo3::PyErr;

/// A core error as a Python `ValueError` (the core's message, unchanged).
pub fn core_err(e: Error) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A binding-level argument error (`"{name}: {what}"`) as a Python `ValueError`.
pub fn arg_err(name: &str, what: impl std::fmt::Display) -> PyErr {
    core_err(Error::Invalid {
        name: name.to_owned(),
        what: what.to_string(),
    })
}

/// A count argument (`>= 1`) given as a Python int.
pub fn count(name: &str, value: i64) -> Result<usize, PyErr> {
    match usize::try_from(value) {
        Ok(v) if v >= 1 => Ok(v),
        _ => Err(core_err(Error::Param {
            name: name.to_owned(),
            what: "must be >= 1".to_owned(),
            value: value as f64,
        })),
    }
}
