//! Bindings for `crate::fusion`.

use numpy::{IntoPyArray, PyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::arrays;
use crate::fusion::{fuse, Combine};

type Maps<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<f32>>);

/// Confidence-weighted fusion of K displacement maps (paper equation 1).
///
/// Parameters
/// ----------
/// displacements : ndarray, float32, shape (K, H, W)
///     NaN where a map has no data.
/// confidences : ndarray, float32, shape (K, H, W)
///     In [0, 1]; 0 means no data.
/// combine : {"max", "sum"}
///     The fused confidence: the largest of the maps with data, or their sum clipped to 1.
///
/// Returns
/// -------
/// (D, W) : two ndarrays, float32, shape (H, W)
#[pyfunction]
#[pyo3(signature = (displacements, confidences, *, combine="max"))]
fn fuse_maps<'py>(
    py: Python<'py>,
    displacements: &Bound<'py, PyAny>,
    confidences: &Bound<'py, PyAny>,
    combine: &str,
) -> PyResult<Maps<'py>> {
    let combine = parse_combine(combine)?;
    let d = arrays::array::<f32, numpy::Ix3>(displacements, "displacements", "(K, H, W)")?;
    let c = arrays::array::<f32, numpy::Ix3>(confidences, "confidences", "(K, H, W)")?;
    let (d, c) = (d.as_array(), c.as_array());
    let (fd, fw) = super::run(py, move || fuse(d, c, combine))?;
    Ok((fd.into_pyarray(py), fw.into_pyarray(py)))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(fuse_maps, m)?)?;
    Ok(())
}

/// The `combine` argument of the fusing bindings.
pub(super) fn parse_combine(combine: &str) -> PyResult<Combine> {
    match combine {
        "max" => Ok(Combine::Max),
        "sum" => Ok(Combine::Sum),
        other => Err(PyValueError::new_err(format!("combine: expected 'max' or 'sum', got {other:?}"))),
    }
}
