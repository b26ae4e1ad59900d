//! Bindings for `crate::render`.

use numpy::{IntoPyArray, PyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::arrays;
use crate::render::{self as kernel, Camera, Options};

fn matrix3(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<[[f64; 3]; 3]> {
    let a = arrays::array::<f64, numpy::Ix2>(obj, name, "(3, 3)")?;
    arrays::require_shape(name, a.shape(), &[Some(3), Some(3)], "(3, 3)")?;
    let v = a.as_array();
    Ok([[v[[0, 0]], v[[0, 1]], v[[0, 2]]], [v[[1, 0]], v[[1, 1]], v[[1, 2]]], [v[[2, 0]], v[[2, 1]], v[[2, 2]]]])
}

fn vector(obj: &Bound<'_, PyAny>, name: &str, expected: &str) -> PyResult<Vec<f64>> {
    let a = arrays::array::<f64, numpy::Ix1>(obj, name, expected)?;
    Ok(a.as_array().iter().copied().collect())
}

fn camera(
    k: &Bound<'_, PyAny>,
    dist: &Bound<'_, PyAny>,
    r: &Bound<'_, PyAny>,
    t: &Bound<'_, PyAny>,
    size: (usize, usize),
) -> PyResult<Camera> {
    let k = matrix3(k, "K")?;
    let dist = vector(dist, "dist", "(0,), (4,), (5,) or (8,)")?;
    let r = matrix3(r, "R")?;
    let t = vector(t, "t", "(3,)")?;
    if t.len() != 3 {
        return Err(pyo3::exceptions::PyValueError::new_err(format!("t: expected shape (3,), got ({},)", t.len())));
    }
    Ok(Camera::new(k, &dist, r, [t[0], t[1], t[2]], size)?)
}

/// Renders a triangle mesh through a pinhole camera with OpenCV's lens distortion.
///
/// A z-buffer rasteriser: each pixel looks along the ray of its undistorted normalised
/// point (distortion inverted exactly, per pixel), so it agrees with ``cv2.projectPoints``;
/// pixel (row r, column c) has its centre at (u, v) = (c, r). Shared edges are drawn once
/// (top-left rule); the nearest triangle wins and equal depths go to the lowest index, so
/// the output is the same for any number of threads. Triangles with a vertex nearer than
/// ``near`` are culled.
///
/// Parameters
/// ----------
/// vertices : ndarray, float64, shape (N, 3)
///     World (rig) coordinates in mm.
/// faces : ndarray, int32, shape (M, 3)
///     Vertex indices of each triangle.
/// K : ndarray, float64, shape (3, 3)
///     Camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
/// dist : ndarray, float64, shape (0,), (4,), (5,) or (8,)
///     Distortion k1 k2 p1 p2 [k3 [k4 k5 k6]].
/// R : ndarray, float64, shape (3, 3)
///     Rotation, world to camera: x_cam = R x + t.
/// t : ndarray, float64, shape (3,)
///     Translation in mm.
/// size : tuple of 2 ints
///     (H, W) of the image.
/// attributes : ndarray, float32, shape (N, C), optional
///     Per-vertex values interpolated perspective-correctly at every pixel.
/// uv : ndarray, float32, shape (N, 2), optional
///     Per-vertex texture coordinates ``(x / Wt, y / Ht)`` from the texture's top-left
///     corner (v grows downwards: use ``1 - v`` for trimesh's); needs ``texture``.
/// texture : ndarray, float32, shape (Ht, Wt, C), optional
///     Sampled bilinearly at the interpolated ``uv``.
/// near : float
///     Near plane in mm.
/// cull_backfaces : bool
///     Skip triangles whose counter-clockwise front faces away from the camera.
/// barycentric : bool
///     Return the barycentrics (computed anyway for ``attributes`` or ``texture``); False
///     saves a pass when only depth and triangle are wanted.
///
/// Returns
/// -------
/// dict
///     ``depth`` (H, W) float32 camera z in mm (NaN for background), ``triangle`` (H, W)
///     int32 (-1 for background), ``barycentric`` (H, W, 3) float32 (unless
///     ``barycentric=False``), and ``attributes``
///     (H, W, C) and ``texture`` (H, W, C) float32 when asked for (NaN for background).
///
/// Raises
/// ------
/// ValueError
///     On a wrong shape or dtype, a non-finite vertex, an index out of range or a bad camera.
#[pyfunction]
#[pyo3(signature = (vertices, faces, *, K, dist, R, t, size, attributes=None, uv=None, texture=None, near=1.0, cull_backfaces=false, barycentric=true))]
#[allow(non_snake_case, clippy::too_many_arguments)]
fn render<'py>(
    py: Python<'py>,
    vertices: &Bound<'py, PyAny>,
    faces: &Bound<'py, PyAny>,
    K: &Bound<'py, PyAny>,
    dist: &Bound<'py, PyAny>,
    R: &Bound<'py, PyAny>,
    t: &Bound<'py, PyAny>,
    size: (usize, usize),
    attributes: Option<&Bound<'py, PyAny>>,
    uv: Option<&Bound<'py, PyAny>>,
    texture: Option<&Bound<'py, PyAny>>,
    near: f64,
    cull_backfaces: bool,
    barycentric: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let cam = camera(K, dist, R, t, size)?;
    let v = arrays::array::<f64, numpy::Ix2>(vertices, "vertices", "(N, 3)")?;
    arrays::require_shape("vertices", v.shape(), &[None, Some(3)], "(N, 3)")?;
    let f = arrays::array::<i32, numpy::Ix2>(faces, "faces", "(M, 3)")?;
    arrays::require_shape("faces", f.shape(), &[None, Some(3)], "(M, 3)")?;
    let n = v.shape()[0];
    let attr = match attributes {
        Some(a) => {
            let a = arrays::array::<f32, numpy::Ix2>(a, "attributes", "(N, C)")?;
            arrays::require_shape("attributes", a.shape(), &[Some(n), None], "(N, C) with N the number of vertices")?;
            Some(a)
        }
        None => None,
    };
    let (uv, tex) = match (uv, texture) {
        (Some(u), Some(tx)) => {
            let u = arrays::array::<f32, numpy::Ix2>(u, "uv", "(N, 2)")?;
            arrays::require_shape("uv", u.shape(), &[Some(n), Some(2)], "(N, 2) with N the number of vertices")?;
            let tx = arrays::array::<f32, numpy::Ix3>(tx, "texture", "(Ht, Wt, C)")?;
            (Some(u), Some(tx))
        }
        (None, None) => (None, None),
        _ => {
            return Err(pyo3::exceptions::PyValueError::new_err(
                "uv and texture: give both (texture sampling) or neither",
            ))
        }
    };
    let v = v.as_array();
    let f = f.as_array();
    let attr = attr.as_ref().map(|a| a.as_array());
    let uv = uv.as_ref().map(|a| a.as_array());
    let tex = tex.as_ref().map(|a| a.as_array());
    let options = Options { near, cull_backfaces };
    let (raster, bary, attr_img, tex_img) = super::run(py, move || {
        let raster = kernel::rasterize(v, f, &cam, &options)?;
        if !barycentric && attr.is_none() {
            let tex_img = match (uv, tex) {
                (Some(u), Some(tx)) => Some(kernel::texture_image(v, f, &cam, &raster, u, tx)?),
                _ => None,
            };
            return Ok((raster, None, None, tex_img));
        }
        let bary = kernel::barycentrics(v, f, &cam, &raster)?;
        let attr_img = match attr {
            Some(a) => Some(kernel::interpolate(f, raster.triangle.view(), bary.view(), a)?),
            None => None,
        };
        let tex_img = match (uv, tex) {
            (Some(u), Some(tx)) => {
                let uv_img = kernel::interpolate(f, raster.triangle.view(), bary.view(), u)?;
                Some(kernel::sample_texture(uv_img.view(), tx)?)
            }
            _ => None,
        };
        Ok((raster, Some(bary).filter(|_| barycentric), attr_img, tex_img))
    })?;
    let out = PyDict::new(py);
    out.set_item("depth", raster.depth.into_pyarray(py))?;
    out.set_item("triangle", raster.triangle.into_pyarray(py))?;
    if let Some(b) = bary {
        out.set_item("barycentric", b.into_pyarray(py))?;
    }
    if let Some(a) = attr_img {
        out.set_item("attributes", a.into_pyarray(py))?;
    }
    if let Some(tx) = tex_img {
        out.set_item("texture", tx.into_pyarray(py))?;
    }
    Ok(out)
}

/// The undistorted normalised point (x, y) seen by every pixel centre of a camera.
///
/// The inverse of OpenCV's distortion model by Newton's method to 1e-10, as
/// ``cv2.undistortPoints`` with tight criteria; the pixel's ray in the camera frame is
/// (x, y, 1).
///
/// Parameters
/// ----------
/// K : ndarray, float64, shape (3, 3)
/// dist : ndarray, float64, shape (0,), (4,), (5,) or (8,)
/// size : tuple of 2 ints
///     (H, W).
///
/// Returns
/// -------
/// ndarray, float32, shape (H, W, 2)
///     NaN where the model cannot be inverted (beyond the fold of a strong distortion).
#[pyfunction]
#[pyo3(signature = (K, dist, size))]
#[allow(non_snake_case)]
fn pixel_rays<'py>(
    py: Python<'py>,
    K: &Bound<'py, PyAny>,
    dist: &Bound<'py, PyAny>,
    size: (usize, usize),
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let k = matrix3(K, "K")?;
    let dist = vector(dist, "dist", "(0,), (4,), (5,) or (8,)")?;
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let cam = Camera::new(k, &dist, identity, [0.0; 3], size)?;
    let rays = super::run(py, move || Ok(kernel::pixel_rays(&cam)))?;
    Ok(rays.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(render, m)?)?;
    m.add_function(wrap_pyfunction!(pixel_rays, m)?)?;
    Ok(())
}
