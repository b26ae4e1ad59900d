//! Bindings for `crate::filter`.

use numpy::ndarray::Array3;
use numpy::{IntoPyArray, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use super::arrays;
use crate::filter::{Border, FillParams, SmoothParams};

fn border(mode: &str) -> PyResult<Border> {
    Ok(match mode {
        "reflect" => Border::Reflect,
        "mirror" => Border::Mirror,
        "nearest" => Border::Nearest,
        "wrap" => Border::Wrap,
        other => {
            return Err(PyValueError::new_err(format!(
                "mode: expected 'reflect', 'mirror', 'nearest' or 'wrap', got {other:?}"
            )))
        }
    })
}

/// NaN-aware separable Gaussian smoothing of a (T, H, W) stack.
///
/// Parameters
/// ----------
/// stack : ndarray, float32, shape (T, H, W)
/// sigma : tuple of 3 floats
///     (t, y, x) standard deviations in frames and pixels; 0 leaves an axis alone.
/// weights : ndarray, float32, shape (T, H, W), optional
///     Per-sample confidences >= 0.
/// truncate : float
///     Kernel radius in sigmas, as scipy.ndimage.
/// mode : {"reflect", "mirror", "nearest", "wrap"}
/// min_weight : float
///     NaN where the smoothed weight falls below it.
/// out : ndarray, float32, shape (T, H, W), optional
///     A buffer to write into (not the stack or the weights); returned.
///
/// Returns
/// -------
/// ndarray, float32, shape (T, H, W)
#[pyfunction]
#[pyo3(signature = (stack, sigma, *, weights=None, truncate=4.0, mode="reflect", min_weight=0.5, out=None))]
#[allow(clippy::too_many_arguments)]
fn smooth_stack<'py>(
    py: Python<'py>,
    stack: &Bound<'py, PyAny>,
    sigma: (f64, f64, f64),
    weights: Option<&Bound<'py, PyAny>>,
    truncate: f64,
    mode: &str,
    min_weight: f64,
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let s = arrays::array::<f32, numpy::Ix3>(stack, "stack", "(T, H, W)")?;
    let w = match weights {
        Some(obj) => {
            let a = arrays::array::<f32, numpy::Ix3>(obj, "weights", "(T, H, W)")?;
            if a.shape() != s.shape() {
                return Err(PyValueError::new_err(format!(
                    "weights: expected the shape of stack {:?}, got {:?}",
                    s.shape(),
                    a.shape()
                )));
            }
            Some(a)
        }
        None => None,
    };
    let params = SmoothParams { sigma: [sigma.0, sigma.1, sigma.2], truncate, border: border(mode)?, min_weight };
    let sv = s.as_array();
    let wv = w.as_ref().map(|a| a.as_array());
    let fresh = out.is_none();
    let out = match out {
        Some(o) => {
            let o = o
                .cast::<PyArray3<f32>>()
                .map_err(|_| PyTypeError::new_err("out: expected a float32 array of shape (T, H, W)"))?
                .clone();
            if o.shape() != s.shape() {
                return Err(PyValueError::new_err(format!(
                    "out: expected the shape of stack {:?}, got {:?}",
                    s.shape(),
                    o.shape()
                )));
            }
            o
        }
        // numpy's own allocation: it asks the kernel for huge pages on large arrays, which
        // makes the first writes into a (50, 512, 512) output several milliseconds cheaper.
        // SAFETY: every element is written by the kernel before the array is returned; on an
        // error the array is dropped unread.
        None => unsafe { PyArray3::<f32>::new(py, sv.dim(), false) },
    };
    {
        // Fails (as a borrow conflict) if `out` shares memory with the stack or the weights.
        let mut guard = out.try_readwrite().map_err(|e| PyValueError::new_err(format!("out: {e}")))?;
        let mut ov = guard.as_array_mut();
        super::run(py, move || {
            if fresh {
                crate::filter::first_touch(ov.as_slice_mut().expect("a new array is contiguous"));
            }
            crate::filter::smooth(sv, wv, &params, ov)
        })?;
    }
    Ok(out)
}

/// Moving-least-squares hole filling of an (H, W, C) image (missing: any channel non-finite).
///
/// Parameters
/// ----------
/// values : ndarray, float32, shape (H, W, C)
/// mask : ndarray, bool, shape (H, W), optional
///     Missing pixels to fill; by default every hole not touching the map border.
/// ring : int
///     Width in pixels of the ring of valid pixels each fit uses.
/// degree : int
///     1 (planes) or 2 (quadrics).
/// max_hole : int
///     Holes with more pixels are left (0: no limit).
///
/// Returns
/// -------
/// tuple
///     (filled (H, W, C) float32, holes filled, pixels filled, holes left).
#[pyfunction]
#[pyo3(signature = (values, *, mask=None, ring=4, degree=2, max_hole=0))]
#[allow(clippy::type_complexity)]
fn fill_holes_mls<'py>(
    py: Python<'py>,
    values: &Bound<'py, PyAny>,
    mask: Option<&Bound<'py, PyAny>>,
    ring: usize,
    degree: usize,
    max_hole: usize,
) -> PyResult<(Bound<'py, PyArray3<f32>>, usize, usize, usize)> {
    let v = arrays::array::<f32, numpy::Ix3>(values, "values", "(H, W, C)")?;
    let m = match mask {
        Some(obj) => {
            let a = arrays::array::<bool, numpy::Ix2>(obj, "mask", "(H, W)")?;
            arrays::require_same_hw("values", v.shape(), "mask", a.shape())?;
            Some(a)
        }
        None => None,
    };
    let params = FillParams { ring, degree, max_hole };
    let vv = v.as_array();
    let mv = m.as_ref().map(|a| a.as_array());
    let (out, rep) = super::run(py, move || {
        let mut out = Array3::<f32>::zeros(vv.dim());
        let rep = crate::filter::fill_holes(vv, mv, &params, out.view_mut())?;
        Ok((out, rep))
    })?;
    Ok((out.into_pyarray(py), rep.holes, rep.filled_pixels, rep.skipped_holes))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(smooth_stack, m)?)?;
    m.add_function(wrap_pyfunction!(fill_holes_mls, m)?)?;
    Ok(())
}
