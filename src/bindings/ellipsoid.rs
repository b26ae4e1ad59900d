//! Bindings for `crate::ellipsoid`.

use numpy::{IntoPyArray, PyArray2, PyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;

use super::arrays;

/// The unit ray direction of every pixel of an (H, W) equi-angular map.
///
/// Parameters
/// ----------
/// ellipsoid : ndarray, float64, shape (15,)
///     Centre (3), axes v1, v2, v3 as rows (9), radii (3), in mm.
/// extent : tuple of 4 floats
///     (lon_min, lon_max, lat_min, lat_max) in radians.
/// shape : tuple of 2 ints
///     (H, W) of the map.
///
/// Returns
/// -------
/// ndarray, float32, shape (H, W, 3)
#[pyfunction]
#[pyo3(signature = (ellipsoid, extent, shape))]
fn ellipsoid_rays<'py>(
    py: Python<'py>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    shape: (usize, usize),
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let g = arrays::grid(extent, shape)?;
    let rays = super::run(py, move || Ok(e.rays(&g)))?;
    Ok(rays.into_pyarray(py))
}

/// The fractional map position and distance of world points: columns (col, row, distance).
///
/// Parameters
/// ----------
/// ellipsoid : ndarray, float64, shape (15,)
/// extent : tuple of 4 floats
/// shape : tuple of 2 ints
/// points : ndarray, float64, shape (N, 3)
///
/// Returns
/// -------
/// ndarray, float64, shape (N, 3)
#[pyfunction]
#[pyo3(signature = (ellipsoid, extent, shape, points))]
fn ellipsoid_project<'py>(
    py: Python<'py>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    shape: (usize, usize),
    points: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let g = arrays::grid(extent, shape)?;
    let pts = arrays::array::<f64, numpy::Ix2>(points, "points", "(N, 3)")?;
    arrays::require_shape("points", pts.shape(), &[None, Some(3)], "(N, 3)")?;
    let view = pts.as_array();
    let out = super::run(py, move || {
        let mut out = numpy::ndarray::Array2::<f64>::zeros((view.nrows(), 3));
        for (i, p) in view.outer_iter().enumerate() {
            let (lon, lat, r) = e.angles([p[0], p[1], p[2]]);
            out[[i, 0]] = g.col(lon);
            out[[i, 1]] = g.row(lat);
            out[[i, 2]] = r;
        }
        Ok(out)
    })?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(ellipsoid_rays, m)?)?;
    m.add_function(wrap_pyfunction!(ellipsoid_project, m)?)?;
    Ok(())
}
