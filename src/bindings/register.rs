//! Bindings for `crate::register`.

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::arrays;
use crate::register::{IcpParams, Loss, Method, ResampleParams, Transform};

fn transform(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Transform> {
    let a = arrays::array::<f64, numpy::Ix2>(obj, name, "(4, 4)")?;
    arrays::require_shape(name, a.shape(), &[Some(4), Some(4)], "(4, 4)")?;
    let v = a.as_array();
    let mut t = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            t[i][j] = v[[i, j]];
        }
    }
    Ok(t)
}

fn to_array(t: &Transform) -> Array2<f64> {
    Array2::from_shape_fn((4, 4), |(i, j)| t[i][j])
}

/// Rigid ICP of two displacement maps on one ellipsoid grid, nearest points by map lookup.
///
/// Parameters
/// ----------
/// reference, moving : ndarray, float32, shape (H, W)
///     Displacement maps in mm, NaN for no data.
/// ellipsoid : ndarray, float64, shape (15,)
/// extent : tuple of 4 floats
///     (lon_min, lon_max, lat_min, lat_max) in radians.
/// init : ndarray, float64, shape (4, 4)
///     Starting estimate of the transform taking moving's points to reference's.
/// mask : ndarray, bool, shape (H, W), optional
///     Moving pixels that take part.
/// method : {"point_to_point", "point_to_plane"}
/// max_iterations : int
/// tolerance : float
///     Stop when an update moves no point by more than this (mm).
/// trim : float
///     Fraction of pairs kept, smallest residuals first, in (0, 1].
/// loss : {"l2", "huber", "tukey"}
/// loss_scale : float
///     Huber/Tukey threshold in robust standard deviations.
/// max_distance : float
///     Pairs farther apart (mm) are ignored.
/// weights : ndarray, float32, shape (H, W), optional
///     Per-pixel weights (finite, >= 0) of moving's points; 0 leaves a pixel out.
/// normal_sigma : float
///     Gaussian (pixels) smoothing the reference before its normals are taken.
///
/// Returns
/// -------
/// dict
///     transform (4, 4) float64, rms, iterations, converged, inliers, fitness, points.
#[pyfunction]
#[pyo3(signature = (reference, moving, ellipsoid, extent, init, *, mask=None, method="point_to_plane",
    max_iterations=50, tolerance=1e-4, trim=1.0, loss="huber", loss_scale=3.0, max_distance=10.0, weights=None,
    normal_sigma=0.7))] // 0.7: crate::register::DEFAULT_NORMAL_SIGMA (a literal, for the text signature)
#[allow(clippy::too_many_arguments)]
fn icp_maps<'py>(
    py: Python<'py>,
    reference: &Bound<'py, PyAny>,
    moving: &Bound<'py, PyAny>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    init: &Bound<'py, PyAny>,
    mask: Option<&Bound<'py, PyAny>>,
    method: &str,
    max_iterations: usize,
    tolerance: f64,
    trim: f64,
    loss: &str,
    loss_scale: f64,
    max_distance: f64,
    weights: Option<&Bound<'py, PyAny>>,
    normal_sigma: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let r = arrays::array::<f32, numpy::Ix2>(reference, "reference", "(H, W)")?;
    let m = arrays::array::<f32, numpy::Ix2>(moving, "moving", "(H, W)")?;
    arrays::require_same_hw("reference", r.shape(), "moving", m.shape())?;
    let g = arrays::grid(extent, (r.shape()[0], r.shape()[1]))?;
    let mask = match mask {
        Some(obj) => {
            let a = arrays::array::<bool, numpy::Ix2>(obj, "mask", "(H, W)")?;
            arrays::require_same_hw("moving", m.shape(), "mask", a.shape())?;
            Some(a)
        }
        None => None,
    };
    let weights = match weights {
        Some(obj) => {
            let a = arrays::array::<f32, numpy::Ix2>(obj, "weights", "(H, W)")?;
            arrays::require_same_hw("moving", m.shape(), "weights", a.shape())?;
            Some(a)
        }
        None => None,
    };
    let init = transform(init, "init")?;
    let method = match method {
        "point_to_point" => Method::PointToPoint,
        "point_to_plane" => Method::PointToPlane,
        other => {
            return Err(PyValueError::new_err(format!(
                "method: expected 'point_to_point' or 'point_to_plane', got {other:?}"
            )))
        }
    };
    let loss = match loss {
        "l2" => Loss::L2,
        "huber" => Loss::Huber(loss_scale),
        "tukey" => Loss::Tukey(loss_scale),
        other => return Err(PyValueError::new_err(format!("loss: expected 'l2', 'huber' or 'tukey', got {other:?}"))),
    };
    let params = IcpParams { method, max_iterations, tolerance, trim, loss, max_distance, normal_sigma };
    let (rv, mv) = (r.as_array(), m.as_array());
    let maskv = mask.as_ref().map(|a| a.as_array());
    let weightv = weights.as_ref().map(|a| a.as_array());
    let out = super::run(py, move || crate::register::icp(rv, mv, maskv, weightv, &e, &g, &init, &params))?;
    let d = PyDict::new(py);
    d.set_item("transform", to_array(&out.transform).into_pyarray(py))?;
    d.set_item("rms", out.rms)?;
    d.set_item("iterations", out.iterations)?;
    d.set_item("converged", out.converged)?;
    d.set_item("inliers", out.inliers)?;
    d.set_item("fitness", out.fitness)?;
    d.set_item("points", out.points)?;
    Ok(d)
}

/// A map (and optional per-pixel channels) re-expressed in the reference pose.
///
/// Parameters
/// ----------
/// moving : ndarray, float32, shape (H, W)
/// ellipsoid : ndarray, float64, shape (15,)
/// extent : tuple of 4 floats
/// transform : ndarray, float64, shape (4, 4)
///     Takes moving's points to the reference (as `icp_maps` returns it).
/// channels : ndarray, float32, shape (H, W, C), optional
///     Sampled where each reference ray meets the moving surface.
/// tolerance : float
/// max_iterations : int
///
/// Returns
/// -------
/// tuple
///     (D (H, W) float32, channels (H, W, C) float32 or None).
#[pyfunction]
#[pyo3(signature = (moving, ellipsoid, extent, transform, *, channels=None, tolerance=1e-4, max_iterations=30))]
#[allow(clippy::type_complexity, clippy::too_many_arguments)]
fn resample_map<'py>(
    py: Python<'py>,
    moving: &Bound<'py, PyAny>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    transform: &Bound<'py, PyAny>,
    channels: Option<&Bound<'py, PyAny>>,
    tolerance: f64,
    max_iterations: usize,
) -> PyResult<(Bound<'py, PyArray2<f32>>, Option<Bound<'py, PyArray3<f32>>>)> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let m = arrays::array::<f32, numpy::Ix2>(moving, "moving", "(H, W)")?;
    let g = arrays::grid(extent, (m.shape()[0], m.shape()[1]))?;
    let t = self::transform(transform, "transform")?;
    let ch = match channels {
        Some(obj) => {
            let a = arrays::array::<f32, numpy::Ix3>(obj, "channels", "(H, W, C)")?;
            arrays::require_same_hw("moving", m.shape(), "channels", a.shape())?;
            Some(a)
        }
        None => None,
    };
    if !(tolerance.is_finite() && tolerance > 0.0) {
        return Err(PyValueError::new_err(format!("tolerance: must be > 0, got {tolerance}")));
    }
    let params = ResampleParams { tolerance, max_iterations };
    let mv = m.as_array();
    let chv = ch.as_ref().map(|a| a.as_array());
    let (d, c) = super::run(py, move || {
        let mut d = Array2::<f32>::zeros(mv.dim());
        let mut c = chv.as_ref().map(|c| Array3::<f32>::zeros(c.dim()));
        crate::register::resample_map(mv, chv, &e, &g, &t, &params, d.view_mut(), c.as_mut().map(|c| c.view_mut()))?;
        Ok((d, c))
    })?;
    Ok((d.into_pyarray(py), c.map(|c| c.into_pyarray(py))))
}

/// Outward unit normals (H, W, 3) of a map's surface, NaN where undefined.
///
/// Parameters
/// ----------
/// map : ndarray, float32, shape (H, W)
/// ellipsoid : ndarray, float64, shape (15,)
/// extent : tuple of 4 floats
///
/// Returns
/// -------
/// ndarray, float32, shape (H, W, 3)
#[pyfunction]
#[pyo3(signature = (map, ellipsoid, extent))]
fn map_normals<'py>(
    py: Python<'py>,
    map: &Bound<'py, PyAny>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let m = arrays::array::<f32, numpy::Ix2>(map, "map", "(H, W)")?;
    let g = arrays::grid(extent, (m.shape()[0], m.shape()[1]))?;
    let mv = m.as_array();
    let n = super::run(py, move || Ok(crate::register::map_normals(&mv, &e, &g)))?;
    Ok(n.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(icp_maps, m)?)?;
    m.add_function(wrap_pyfunction!(resample_map, m)?)?;
    m.add_function(wrap_pyfunction!(map_normals, m)?)?;
    Ok(())
}
