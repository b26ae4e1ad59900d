//! Bindings for `crate::warp`.

use numpy::{IntoPyArray, PyArray3, PyArrayMethods, PyReadonlyArray3};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use super::arrays;
use crate::warp::{self, Border};

/// `arrays::array` with the common case first: a float32 (., ., .) array is borrowed without
/// building the error message (a few microseconds of Python attribute look-ups a call).
fn array3<'py>(obj: &Bound<'py, PyAny>, name: &str, expected: &str) -> PyResult<PyReadonlyArray3<'py, f32>> {
    match obj.cast::<PyArray3<f32>>() {
        Ok(a) => a.try_readonly().map_err(|e| PyValueError::new_err(format!("{name}: {e}"))),
        Err(_) => arrays::array::<f32, numpy::Ix3>(obj, name, expected),
    }
}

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
/// out : ndarray, float32, shape (Hf, Wf, C), optional
///     A C-contiguous buffer to write into (not the image itself); returned.
///
/// Returns
/// -------
/// ndarray, float32, shape (Hf, Wf, C)
#[pyfunction]
#[pyo3(signature = (image, flow, *, border, cval, min_weight, out=None))]
fn backward_warp<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    flow: &Bound<'py, PyAny>,
    border: &str,
    cval: f32,
    min_weight: f32,
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let img = array3(image, "image", "(H, W, C)")?;
    let fl = array3(flow, "flow", "(H, W, 2)")?;
    let border = match border {
        "constant" => Border::Constant(cval),
        "replicate" => Border::Replicate,
        other => {
            return Err(PyValueError::new_err(format!("border: expected \"constant\" or \"replicate\", got {other:?}")))
        }
    };
    let (img, fl) = (img.as_array(), fl.as_array());
    let (hf, wf, two) = fl.dim();
    if two != 2 {
        return Err(PyValueError::new_err(format!("flow: expected shape (H, W, 2), got {:?}", fl.shape())));
    }
    let out = match out {
        Some(o) => o
            .cast::<PyArray3<f32>>()
            .map_err(|_| PyTypeError::new_err("out: expected a float32 array of shape (Hf, Wf, C)"))?
            .clone(),
        // Not zero-filled: the kernel writes every value.
        // SAFETY: the array is fully written by `backward_warp_into` before Python sees it;
        // on an error it is dropped unread.
        None => unsafe { PyArray3::<f32>::new(py, [hf, wf, img.dim().2], false) },
    };
    {
        // Fails (as a borrow conflict) if `out` is the image or the flow.
        let mut rw = out.try_readwrite().map_err(|e| PyValueError::new_err(format!("out: {e}")))?;
        let view = rw.as_array_mut();
        if warp::runs_sequentially(hf, wf, img.dim().2) {
            // Small: no worker wake-up; the kernel does not touch the thread pool.
            super::run_here(py, move || warp::backward_warp_into(img, fl, border, min_weight, view))?;
        } else {
            super::run(py, move || warp::backward_warp_into(img, fl, border, min_weight, view))?;
        }
    }
    Ok(out)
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
    let img = array3(image, "image", "(H, W, C)")?;
    let fl = array3(flow, "flow", "(H, W, 2)")?;
    let (img, fl) = (img.as_array(), fl.as_array());
    let out = super::run(py, move || warp::forward_warp(img, fl, min_weight, max_gap, cval))?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(backward_warp, m)?)?;
    m.add_function(wrap_pyfunction!(forward_warp, m)?)?;
    Ok(())
}
