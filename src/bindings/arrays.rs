//! Argument checks shared by every binding: dtype, ndim and shape, with messages that name
//! the argument and say what was expected. Strided (non-contiguous) input is accepted.

use numpy::ndarray::Dimension;
use numpy::{Element, PyArray, PyArrayMethods, PyReadonlyArray, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

fn describe(obj: &Bound<'_, PyAny>) -> String {
    match obj.cast::<PyUntypedArray>() {
        Ok(a) => format!(
            "{} array of shape {:?}",
            a.dtype().str().map(|s| s.to_string()).unwrap_or_else(|_| "?".into()),
            a.shape()
        ),
        Err(_) => obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into()),
    }
}

/// Borrows `obj` as a read-only numpy array of element `T` and dimension `D`.
/// `expected` describes the wanted shape for the message, e.g. `"(N, 3)"`.
pub fn array<'py, T: Element, D: Dimension>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    expected: &str,
) -> PyResult<PyReadonlyArray<'py, T, D>> {
    // The message is built only on failure: this check runs on every binding call.
    let wanted = || {
        format!(
            "{name}: expected a {} numpy array of shape {expected}, got {}",
            numpy::dtype::<T>(obj.py()).str().map(|s| s.to_string()).unwrap_or_default(),
            describe(obj)
        )
    };
    let untyped = obj.cast::<PyUntypedArray>().map_err(|_| PyTypeError::new_err(wanted()))?;
    if let Some(ndim) = D::NDIM {
        if untyped.ndim() != ndim {
            return Err(PyValueError::new_err(wanted()));
        }
    }
    let typed = obj.cast::<PyArray<T, D>>().map_err(|_| PyTypeError::new_err(wanted()))?;
    typed.try_readonly().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))
}

/// Checks each fixed dimension of `shape` (`None` means any size).
pub fn require_shape(name: &str, shape: &[usize], expected: &[Option<usize>], text: &str) -> PyResult<()> {
    let ok = shape.len() == expected.len()
        && shape.iter().zip(expected).all(|(&s, e)| e.is_none_or(|v| v == s));
    if ok {
        Ok(())
    } else {
        Err(PyValueError::new_err(format!("{name}: expected shape {text}, got {shape:?}")))
    }
}

/// Checks that two arrays have the same leading (H, W) shape.
#[allow(dead_code)]
pub fn require_same_hw(a_name: &str, a: &[usize], b_name: &str, b: &[usize]) -> PyResult<()> {
    if a.len() < 2 || b.len() < 2 || a[..2] != b[..2] {
        return Err(PyValueError::new_err(format!(
            "{b_name}: expected the same (H, W) as {a_name} {:?}, got {:?}",
            &a[..a.len().min(2)],
            &b[..b.len().min(2)]
        )));
    }
    Ok(())
}

/// Reads an ellipsoid packed as 15 float64 (centre 3, axes row-major 9, radii 3).
pub fn ellipsoid(obj: &Bound<'_, PyAny>) -> PyResult<crate::ellipsoid::Ellipsoid> {
    let a = array::<f64, numpy::Ix1>(obj, "ellipsoid", "(15,)")?;
    let v: Vec<f64> = a.as_array().iter().copied().collect();
    Ok(crate::ellipsoid::Ellipsoid::from_packed(&v)?)
}

/// Reads a map grid: the extent (lon_min, lon_max, lat_min, lat_max) in radians and (H, W).
pub fn grid(extent: (f64, f64, f64, f64), shape: (usize, usize)) -> PyResult<crate::ellipsoid::Grid> {
    let e = crate::ellipsoid::Extent::new(extent.0, extent.1, extent.2, extent.3)?;
    Ok(crate::ellipsoid::Grid::new(e, shape.0, shape.1)?)
}
