//! Bindings for `crate::mesh`.

use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3};
use pyo3::prelude::*;

use super::arrays;
use crate::mesh::{linear_to_srgb8, map_to_mesh, MeshOptions};

type MeshArrays<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<i64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<i64>>,
);

/// Triangulates a displacement map: one vertex per valid pixel at x = c + D v, triangles
/// between adjacent valid pixels, none across holes or depth jumps above `max_jump`.
///
/// Parameters
/// ----------
/// ellipsoid : ndarray, float64, shape (15,)
/// extent : tuple of 4 floats
/// displacement : ndarray, float32, shape (H, W)
/// confidence : ndarray, float32, shape (H, W), optional
/// max_jump : float
///     mm.
/// min_confidence : float
///     Pixels below it are holes.
///
/// Returns
/// -------
/// (vertices (N, 3) float64, faces (M, 3) int64, normals (N, 3) float64, uv (N, 2) float64,
/// pixels (N,) int64 flat pixel index of each vertex)
#[pyfunction]
#[pyo3(signature = (ellipsoid, extent, displacement, confidence=None, *, max_jump=5.0, min_confidence=0.0))]
fn map_to_mesh_arrays<'py>(
    py: Python<'py>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    displacement: &Bound<'py, PyAny>,
    confidence: Option<&Bound<'py, PyAny>>,
    max_jump: f64,
    min_confidence: f32,
) -> PyResult<MeshArrays<'py>> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let d = arrays::array::<f32, numpy::Ix2>(displacement, "displacement", "(H, W)")?;
    let d = d.as_array();
    let g = arrays::grid(extent, d.dim())?;
    let c = confidence.map(|c| arrays::array::<f32, numpy::Ix2>(c, "confidence", "(H, W)")).transpose()?;
    let c = c.as_ref().map(|c| c.as_array());
    let options = MeshOptions { max_jump, min_confidence };
    let m = super::run(py, move || map_to_mesh(&e, &g, d, c, options))?;
    Ok((
        m.vertices.into_pyarray(py),
        m.faces.into_pyarray(py),
        m.normals.into_pyarray(py),
        m.uv.into_pyarray(py),
        m.pixels.into_pyarray(py),
    ))
}

/// Linear RGB in [0, 1] to 8-bit sRGB, for texture images (NaN becomes 0).
///
/// Parameters
/// ----------
/// texture : ndarray, float32, shape (H, W, 3)
///
/// Returns
/// -------
/// ndarray, uint8, shape (H, W, 3)
#[pyfunction]
fn texture_to_srgb8<'py>(py: Python<'py>, texture: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let t = arrays::array::<f32, numpy::Ix3>(texture, "texture", "(H, W, 3)")?;
    let t = t.as_array();
    let out = super::run(py, move || linear_to_srgb8(t))?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(texture_to_srgb8, m)?)?;
    m.add_function(wrap_pyfunction!(map_to_mesh_arrays, m)?)?;
    Ok(())
}
