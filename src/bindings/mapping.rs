//! Bindings for `crate::mapping`.

use numpy::{IntoPyArray, PyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::arrays;
use crate::mapping::{fused_mesh_displacement, mesh_displacement, points_displacement, MeshRef, SplatOptions};

type Maps<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<f32>>);

/// The displacement map of a triangle mesh: distance along each pixel's ray to the
/// outermost intersection, found by rasterising every triangle in the (lon, lat) domain.
///
/// Parameters
/// ----------
/// ellipsoid : ndarray, float64, shape (15,)
/// extent : tuple of 4 floats
///     (lon_min, lon_max, lat_min, lat_max) in radians.
/// shape : tuple of 2 ints
///     (H, W) of the map.
/// vertices : ndarray, float64, shape (N, 3)
/// faces : ndarray, int64, shape (M, 3)
/// confidence : ndarray, float32, shape (N,), optional
///     Per-vertex confidence in [0, 1], interpolated at the hit.
///
/// Returns
/// -------
/// (D, W) : two ndarrays, float32, shape (H, W)
///     D in mm (NaN where the ray misses), W the confidence (0 where it misses).
#[pyfunction]
#[pyo3(signature = (ellipsoid, extent, shape, vertices, faces, confidence=None))]
fn displacement_map_mesh<'py>(
    py: Python<'py>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    shape: (usize, usize),
    vertices: &Bound<'py, PyAny>,
    faces: &Bound<'py, PyAny>,
    confidence: Option<&Bound<'py, PyAny>>,
) -> PyResult<Maps<'py>> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let g = arrays::grid(extent, shape)?;
    let v = arrays::array::<f64, numpy::Ix2>(vertices, "vertices", "(N, 3)")?;
    arrays::require_shape("vertices", v.shape(), &[None, Some(3)], "(N, 3)")?;
    let f = arrays::array::<i64, numpy::Ix2>(faces, "faces", "(M, 3)")?;
    arrays::require_shape("faces", f.shape(), &[None, Some(3)], "(M, 3)")?;
    let c = confidence.map(|c| arrays::array::<f32, numpy::Ix1>(c, "confidence", "(N,)")).transpose()?;
    let (v, f) = (v.as_array(), f.as_array());
    let c = c.as_ref().map(|c| c.as_array());
    let (d, w) = super::run(py, move || mesh_displacement(&e, &g, v, f, c))?;
    Ok((d.into_pyarray(py), w.into_pyarray(py)))
}

/// The fused displacement map of several meshes (the units of a capture): each mesh mapped
/// as by `displacement_map_mesh` and the maps fused by equation 1 as by `fuse_maps`, bit
/// for bit, in one pass over all the meshes' triangles.
///
/// Parameters
/// ----------
/// ellipsoid : ndarray, float64, shape (15,)
/// extent : tuple of 4 floats
///     (lon_min, lon_max, lat_min, lat_max) in radians.
/// shape : tuple of 2 ints
///     (H, W) of the map.
/// vertices : sequence of ndarray, float64, shape (N_k, 3)
/// faces : sequence of ndarray, int64, shape (M_k, 3)
///     One per mesh; a mesh with no faces contributes nothing.
/// confidences : sequence of (ndarray, float32, shape (N_k,), or None), optional
///     Per-vertex confidence of each mesh in [0, 1] (None: 1).
/// combine : {"max", "sum"}
///     The fused confidence, as in `fuse_maps`.
///
/// Returns
/// -------
/// (D, W) : two ndarrays, float32, shape (H, W)
///     The fused D in mm (NaN where no mesh is hit) and confidence (0 there).
#[pyfunction]
#[pyo3(signature = (ellipsoid, extent, shape, vertices, faces, confidences=None, *, combine="max"))]
#[allow(clippy::too_many_arguments)]
fn displacement_maps_fused<'py>(
    py: Python<'py>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    shape: (usize, usize),
    vertices: Vec<Bound<'py, PyAny>>,
    faces: Vec<Bound<'py, PyAny>>,
    confidences: Option<Vec<Option<Bound<'py, PyAny>>>>,
    combine: &str,
) -> PyResult<Maps<'py>> {
    let combine = super::fusion::parse_combine(combine)?;
    let e = arrays::ellipsoid(ellipsoid)?;
    let g = arrays::grid(extent, shape)?;
    if faces.len() != vertices.len() {
        return Err(PyValueError::new_err(format!("faces: got {} arrays for {} vertex arrays", faces.len(), vertices.len())));
    }
    let confidences = confidences.unwrap_or_else(|| vertices.iter().map(|_| None).collect());
    if confidences.len() != vertices.len() {
        return Err(PyValueError::new_err(format!(
            "confidences: got {} entries for {} vertex arrays",
            confidences.len(),
            vertices.len()
        )));
    }
    let mut vs = Vec::with_capacity(vertices.len());
    let mut fs = Vec::with_capacity(vertices.len());
    let mut cs = Vec::with_capacity(vertices.len());
    for (k, ((v, f), c)) in vertices.iter().zip(&faces).zip(&confidences).enumerate() {
        let v = arrays::array::<f64, numpy::Ix2>(v, &format!("vertices[{k}]"), "(N, 3)")?;
        arrays::require_shape(&format!("vertices[{k}]"), v.shape(), &[None, Some(3)], "(N, 3)")?;
        let f = arrays::array::<i64, numpy::Ix2>(f, &format!("faces[{k}]"), "(M, 3)")?;
        arrays::require_shape(&format!("faces[{k}]"), f.shape(), &[None, Some(3)], "(M, 3)")?;
        let c = c.as_ref().map(|c| arrays::array::<f32, numpy::Ix1>(c, &format!("confidences[{k}]"), "(N,)")).transpose()?;
        vs.push(v);
        fs.push(f);
        cs.push(c);
    }
    let meshes: Vec<MeshRef> = vs
        .iter()
        .zip(&fs)
        .zip(&cs)
        .map(|((v, f), c)| MeshRef { vertices: v.as_array(), faces: f.as_array(), confidence: c.as_ref().map(|c| c.as_array()) })
        .collect();
    let (d, w) = super::run(py, move || fused_mesh_displacement(&e, &g, &meshes, combine))?;
    Ok((d.into_pyarray(py), w.into_pyarray(py)))
}

/// The displacement map of an unorganised point cloud by local plane fits along each
/// pixel's ray.
///
/// Parameters
/// ----------
/// ellipsoid : ndarray, float64, shape (15,)
/// extent : tuple of 4 floats
/// shape : tuple of 2 ints
/// points : ndarray, float64, shape (N, 3)
/// confidence : ndarray, float32, shape (N,), optional
/// radius_px : float
///     Points within this many pixels of a pixel centre contribute to it.
/// sigma_px : float
///     Width of the Gaussian kernel in pixels.
/// layer_mm : float
///     Points further than this behind the outermost point on the ray are ignored.
///
/// Returns
/// -------
/// (D, W) : two ndarrays, float32, shape (H, W)
#[pyfunction]
#[pyo3(signature = (ellipsoid, extent, shape, points, confidence=None, *, radius_px=1.5, sigma_px=0.75, layer_mm=4.0))]
#[allow(clippy::too_many_arguments)]
fn displacement_map_points<'py>(
    py: Python<'py>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    shape: (usize, usize),
    points: &Bound<'py, PyAny>,
    confidence: Option<&Bound<'py, PyAny>>,
    radius_px: f64,
    sigma_px: f64,
    layer_mm: f64,
) -> PyResult<Maps<'py>> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let g = arrays::grid(extent, shape)?;
    let p = arrays::array::<f64, numpy::Ix2>(points, "points", "(N, 3)")?;
    arrays::require_shape("points", p.shape(), &[None, Some(3)], "(N, 3)")?;
    let c = confidence.map(|c| arrays::array::<f32, numpy::Ix1>(c, "confidence", "(N,)")).transpose()?;
    let p = p.as_array();
    let c = c.as_ref().map(|c| c.as_array());
    let options = SplatOptions { radius_px, sigma_px, layer_mm };
    let (d, w) = super::run(py, move || points_displacement(&e, &g, p, c, options))?;
    Ok((d.into_pyarray(py), w.into_pyarray(py)))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(displacement_map_mesh, m)?)?;
    m.add_function(wrap_pyfunction!(displacement_map_points, m)?)?;
    m.add_function(wrap_pyfunction!(displacement_maps_fused, m)?)?;
    Ok(())
}
