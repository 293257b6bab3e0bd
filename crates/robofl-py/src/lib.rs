//! `robofl._core`: robofl's core for Python, so another engine (Flower, see `flower/`) can
//! carry a federation without writing any of its algorithms again.
//!
//! - [`federation`]: a federation's parts opened from a run config ([`federation::Federation`]),
//!   the server strategy of every method ([`federation::Strategy`]), a client's round
//!   ([`federation::Client`]), and the whole round loop of `robofl server` over a Python
//!   exchange function ([`federation::Federation::run`]);
//! - [`artifacts`]: bases, adapters, the wire objects, PCEA conversion and the communication
//!   accounting.
//!
//! Downloads and uploads cross the boundary as the same safetensors objects as on
//! robofl's own wire (`robofl_net::wire`). Every error becomes `robofl.RoboflError` with
//! the one-line message the command line prints.

use pyo3::prelude::*;

mod artifacts;
mod federation;

pyo3::create_exception!(
    robofl,
    RoboflError,
    pyo3::exceptions::PyException,
    "An error of robofl's core: bad input, a refused upload, a failed round."
);

/// `error` as a [`RoboflError`] with its one-line message (causes joined with ': ').
pub(crate) fn robofl_error(error: impl std::fmt::Display) -> PyErr {
    RoboflError::new_err(error.to_string())
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("RoboflError", m.py().get_type::<RoboflError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<federation::Federation>()?;
    m.add_class::<federation::Strategy>()?;
    m.add_class::<federation::Client>()?;
    m.add_function(wrap_pyfunction!(federation::federated_methods, m)?)?;
    m.add_function(wrap_pyfunction!(artifacts::read_base, m)?)?;
    m.add_function(wrap_pyfunction!(artifacts::read_adapter, m)?)?;
    m.add_function(wrap_pyfunction!(artifacts::describe_download, m)?)?;
    m.add_function(wrap_pyfunction!(artifacts::describe_upload, m)?)?;
    m.add_function(wrap_pyfunction!(artifacts::convert_moe, m)?)?;
    m.add_function(wrap_pyfunction!(artifacts::resources, m)?)?;
    Ok(())
}
