//! Python bindings of the robouniview runtime: `robouniview.Policy`, `Action`, `Camera` and the
//! device-fault exceptions. The pure-Python part of the package (`python/robouniview/`) adds the
//! CALVIN evaluation model (`robouniview.calvin`) and the type stubs.

mod camera;
mod convert;
mod errors;
mod policy;

use pyo3::prelude::*;

/// The native module, re-exported by `robouniview/__init__.py`.
#[pymodule]
fn _robouniview(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<policy::PyPolicy>()?;
    m.add_class::<policy::PyAction>()?;
    m.add_class::<camera::PyCamera>()?;
    m.add("DeviceError", py.get_type::<errors::DeviceError>())?;
    m.add("DeviceLost", py.get_type::<errors::DeviceLost>())?;
    m.add("OutOfMemory", py.get_type::<errors::OutOfMemory>())?;
    m.add_function(wrap_pyfunction!(errors::_raise_error_for_tests, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("ROBOT_OBS_LEN", robouniview::policy::ROBOT_OBS_LEN)?;
    Ok(())
}
