//! PyO3 bindings: argument checks, GIL release, errors to exceptions. One file per kernel
//! module; each exposes `register(m)` adding its functions to `facesynth._core`.

use std::sync::{Arc, RwLock};

use pyo3::create_exception;
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::error::Error;

pub(crate) mod arrays;
mod ellipsoid;
mod filter;
mod flow;
mod fusion;
mod io;
mod mapping;
mod mesh;
mod register;
mod render;
mod rig_kernels;
mod synth;
mod texture;
mod warp;

create_exception!(
    _core,
    FormatError,
    PyValueError,
    "A file is truncated, corrupt, of a foreign format or of a newer schema."
);
create_exception!(
    _core,
    ConvergenceError,
    PyRuntimeError,
    "An iterative method could not reach a meaningful answer."
);

impl From<Error> for PyErr {
    fn from(err: Error) -> PyErr {
        let message = err.to_string();
        match err {
            Error::InvalidArgument { .. } => PyValueError::new_err(message),
            Error::Format { .. } => FormatError::new_err(message),
            Error::Io { source, .. } => match source.raw_os_error() {
                Some(code) => PyOSError::new_err((code, message)),
                None => PyOSError::new_err(message),
            },
            Error::Numerical(_) => ConvergenceError::new_err(message),
        }
    }
}

/// The rayon pool every kernel runs in. It is ours rather than rayon's global pool so that
/// its size can be set at run time and so that a forked child (multiprocessing's default on
/// Linux) can drop the parent's pool, whose threads do not exist in the child, and make a
/// new one instead of deadlocking.
static POOL: RwLock<Option<Arc<rayon::ThreadPool>>> = RwLock::new(None);
static THREADS: RwLock<usize> = RwLock::new(0);

fn pool() -> PyResult<Arc<rayon::ThreadPool>> {
    if let Some(p) = POOL.read().map_err(|_| PyRuntimeError::new_err("thread pool lock poisoned"))?.as_ref() {
        return Ok(p.clone());
    }
    let mut slot = POOL.write().map_err(|_| PyRuntimeError::new_err("thread pool lock poisoned"))?;
    if let Some(p) = slot.as_ref() {
        return Ok(p.clone());
    }
    let wanted = *THREADS.read().map_err(|_| PyRuntimeError::new_err("thread pool lock poisoned"))?;
    let p = Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(wanted)
            .thread_name(|i| format!("facesynth-{i}"))
            .build()
            .map_err(|e| PyRuntimeError::new_err(format!("cannot start worker threads: {e}")))?,
    );
    *slot = Some(p.clone());
    Ok(p)
}

/// Runs a kernel without the GIL, inside the facesynth pool, turning its errors into
/// exceptions and a panic into a `RuntimeError` rather than a crash.
pub(crate) fn run<T, F>(py: Python<'_>, kernel: F) -> PyResult<T>
where
    T: Send,
    F: FnOnce() -> crate::Result<T> + Send,
{
    let pool = pool()?;
    let outcome = py.detach(move || {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| pool.install(kernel)))
    });
    to_py_result(outcome)
}

/// [`run`] on the calling thread, for kernels too small to be worth waking the pool; a panic
/// is still a `RuntimeError`.
pub(crate) fn run_here<T, F>(py: Python<'_>, kernel: F) -> PyResult<T>
where
    T: Send,
    F: FnOnce() -> crate::Result<T> + Send,
{
    let outcome = py.detach(move || std::panic::catch_unwind(std::panic::AssertUnwindSafe(kernel)));
    to_py_result(outcome)
}

fn to_py_result<T>(outcome: std::thread::Result<crate::Result<T>>) -> PyResult<T> {
    match outcome {
        Ok(result) => result.map_err(PyErr::from),
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(PyRuntimeError::new_err(format!(
                "internal error in facesynth (please report it): {what}"
            )))
        }
    }
}

/// Sets the number of worker threads used by every kernel (0: one per core).
///
/// Results do not depend on it: every kernel gives bitwise-identical output for any count.
#[pyfunction]
fn set_num_threads(n: usize) -> PyResult<()> {
    *THREADS.write().map_err(|_| PyRuntimeError::new_err("thread pool lock poisoned"))? = n;
    *POOL.write().map_err(|_| PyRuntimeError::new_err("thread pool lock poisoned"))? = None;
    Ok(())
}

/// The number of worker threads the kernels use.
#[pyfunction]
fn get_num_threads() -> PyResult<usize> {
    Ok(pool()?.current_num_threads())
}

/// Called in a forked child: forget the parent's pool (its threads are gone) without
/// joining it, so the next kernel call builds a fresh one.
#[pyfunction]
fn _after_fork_in_child() {
    if let Ok(mut slot) = POOL.write() {
        if let Some(old) = slot.take() {
            std::mem::forget(old);
        }
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", crate::VERSION)?;
    m.add("FormatError", m.py().get_type::<FormatError>())?;
    m.add("ConvergenceError", m.py().get_type::<ConvergenceError>())?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(_after_fork_in_child, m)?)?;
    ellipsoid::register(m)?;
    filter::register(m)?;
    flow::register(m)?;
    fusion::register(m)?;
    io::register(m)?;
    mapping::register(m)?;
    mesh::register(m)?;
    register::register(m)?;
    render::register(m)?;
    rig_kernels::register(m)?;
    synth::register(m)?;
    texture::register(m)?;
    warp::register(m)?;
    Ok(())
}
