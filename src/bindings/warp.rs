//! Bindings for `crate::warp`.

use numpy::{IntoPyArray, PyArray3};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::arrays;
use crate::warp::{self, Border};

/// Backward warp: samples `image` at grid + `flow` bilinearly (as `cv2.remap`, INTER_LINEAR).
///
/// Parameters
/// ----------
/// image : ndarray, float32, shape (H, W, C)
/// flow : ndarray, float32, shape (Hf, Wf, 2)
/// border : {"constant", "replicate"}
/// cval : float
///     The value outside for "constant"; NaN makes outside neighbours "no data".
/// min_weight : float
///     Least bilinear weight of valid neighbours for a sample to be defined.
///
/// Returns
/// -------
/// ndarray, float32, shape (Hf, Wf, C)
#[pyfunction]
#[pyo3(signature = (image, flow, *, border, cval, min_weight))]
fn backward_warp<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    flow: &Bound<'py, PyAny>,
    border: &str,
    cval: f32,
    min_weight: f32,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let img = arrays::array::<f32, numpy::Ix3>(image, "image", "(H, W, C)")?;
    let fl = arrays::array::<f32, numpy::Ix3>(flow, "flow", "(H, W, 2)")?;
    let border = match border {
        "constant" => Border::Constant(cval),
        "replicate" => Border::Replicate,
        other => {
            return Err(PyValueError::new_err(format!("border: expected \"constant\" or \"replicate\", got {other:?}")))
        }
    };
    let (img, fl) = (img.as_array(), fl.as_array());
    let out = super::run(py, move || warp::backward_warp(img, fl, border, min_weight))?;
    Ok(out.into_pyarray(py))
}

/// Forward warp: splats every pixel of `image` to grid + `flow` with bilinear weights.
///
/// Parameters
/// ----------
/// image : ndarray, float32, shape (H, W, C)
/// flow : ndarray, float32, shape (H, W, 2)
/// min_weight : float
///     Least splatted weight for a target pixel to count as filled.
/// max_gap : int
///     Longest enclosed gap filled by interpolation (0: no filling).
/// cval : float
///     The value of pixels left empty.
///
/// Returns
/// -------
/// ndarray, float32, shape (H, W, C)
#[pyfunction]
#[pyo3(signature = (image, flow, *, min_weight, max_gap, cval))]
fn forward_warp<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    flow: &Bound<'py, PyAny>,
    min_weight: f32,
    max_gap: usize,
    cval: f32,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let img = arrays::array::<f32, numpy::Ix3>(image, "image", "(H, W, C)")?;
    let fl = arrays::array::<f32, numpy::Ix3>(flow, "flow", "(H, W, 2)")?;
    let (img, fl) = (img.as_array(), fl.as_array());
    let out = super::run(py, move || warp::forward_warp(img, fl, min_weight, max_gap, cval))?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(backward_warp, m)?)?;
    m.add_function(wrap_pyfunction!(forward_warp, m)?)?;
    Ok(())
}
