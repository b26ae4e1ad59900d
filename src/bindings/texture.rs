//! Bindings for `crate::texture`.

use numpy::ndarray::{Array2, Array3, ArrayView3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use super::arrays;
use crate::texture::{self, Camera, TextureSettings, CAMERA_PACKED_LEN};

fn camera_row(values: &[f64], width: usize, height: usize, index: usize) -> PyResult<Camera> {
    Camera::from_packed(values, width, height)
        .map_err(|e| PyValueError::new_err(format!("cameras[{index}]: {e}")))
}

/// Each colour camera's texture and blending weight over a displacement map.
///
/// Parameters
/// ----------
/// ellipsoid : ndarray, float64, shape (15,)
///     Packed ellipsoid (centre 3, axes row-major 9, radii 3).
/// extent : tuple of 4 floats
///     (lon_min, lon_max, lat_min, lat_max) in radians.
/// displacement : ndarray, float32, shape (H, W)
///     Fused displacement in mm, NaN for no data.
/// images : list of ndarray, uint8, shape (h_c, w_c, 3)
///     Each camera's 8-bit sRGB image, RGB order.
/// cameras : ndarray, float64, shape (C, 29)
///     Per camera K row-major (9), distortion k1 k2 p1 p2 k3 k4 k5 k6 (8), R row-major (9),
///     t (3), in OpenCV's convention x_cam = R x + t (mm).
/// depth_tolerance : float
///     Visibility tolerance against the z-buffer, mm.
/// min_cos : float
///     Cosine of the view angle at or below which a camera contributes nothing.
/// edge_ramp : float
///     Map pixels over which the weight rises from the edge of a camera's coverage.
/// shading : float
///     View-dependent shading taken out of every sample: divided by
///     ``1 - shading * (1 - cos)``, cos that of the view angle (0: none), in [0, 1).
/// return_cosine : bool
///     Also return the cosine of each seen point's view angle per camera.
///
/// Returns
/// -------
/// textures : ndarray, float32, shape (C, H, W, 3)
///     Linear RGB, 0 where the camera sees nothing.
/// weights : ndarray, float32, shape (C, H, W)
///     In [0, 1], 0 where the camera sees nothing.
/// radius2 : ndarray, float32, shape (C, H, W)
///     Where each map pixel lands in each image: its squared distance from the principal
///     point in units of the image's half diagonal (the vignetting model's variable); 0
///     where the camera sees nothing.
/// cosine : ndarray, float32, shape (C, H, W)
///     Only with ``return_cosine``: the cosine of the view angle where the camera sees the
///     point, 0 elsewhere.
#[pyfunction]
#[pyo3(signature = (ellipsoid, extent, displacement, images, cameras, *, depth_tolerance=3.0, min_cos=0.15, edge_ramp=16.0, shading=0.0, return_cosine=false))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn texture_project<'py>(
    py: Python<'py>,
    ellipsoid: &Bound<'py, PyAny>,
    extent: (f64, f64, f64, f64),
    displacement: &Bound<'py, PyAny>,
    images: Vec<Bound<'py, PyAny>>,
    cameras: &Bound<'py, PyAny>,
    depth_tolerance: f64,
    min_cos: f64,
    edge_ramp: f64,
    shading: f64,
    return_cosine: bool,
) -> PyResult<Bound<'py, PyTuple>> {
    let e = arrays::ellipsoid(ellipsoid)?;
    let d = arrays::array::<f32, numpy::Ix2>(displacement, "displacement", "(H, W)")?;
    let g = arrays::grid(extent, (d.shape()[0], d.shape()[1]))?;
    let cams = arrays::array::<f64, numpy::Ix2>(cameras, "cameras", "(C, 29)")?;
    arrays::require_shape("cameras", cams.shape(), &[None, Some(CAMERA_PACKED_LEN)], "(C, 29)")?;
    if cams.shape()[0] != images.len() {
        return Err(PyValueError::new_err(format!(
            "images: got {} images for {} cameras",
            images.len(),
            cams.shape()[0]
        )));
    }
    if images.is_empty() {
        return Err(PyValueError::new_err("images: need at least one camera"));
    }
    let mut imgs: Vec<PyReadonlyArray3<'py, u8>> = Vec::with_capacity(images.len());
    let mut cam_list = Vec::with_capacity(images.len());
    let cam_view = cams.as_array();
    for (i, obj) in images.iter().enumerate() {
        let a = arrays::array::<u8, numpy::Ix3>(obj, &format!("images[{i}]"), "(h, w, 3)")?;
        arrays::require_shape(&format!("images[{i}]"), a.shape(), &[None, None, Some(3)], "(h, w, 3)")?;
        let (h, w) = (a.shape()[0], a.shape()[1]);
        if h < 2 || w < 2 {
            return Err(PyValueError::new_err(format!("images[{i}]: must be at least 2x2 pixels, got {h}x{w}")));
        }
        let row: Vec<f64> = cam_view.row(i).iter().copied().collect();
        cam_list.push(camera_row(&row, w, h, i)?);
        imgs.push(a);
    }
    let settings = TextureSettings { depth_tolerance, min_cos, edge_ramp, shading }.validated()?;
    let views: Vec<ArrayView3<u8>> = imgs.iter().map(|a| a.as_array()).collect();
    let dv = d.as_array();
    let (tex, wts, rad, cos) =
        super::run(py, move || texture::camera_textures_zeroed(&e, &g, dv, &views, &cam_list, &settings, return_cosine))?;
    let mut out: Vec<Bound<'py, PyAny>> =
        vec![tex.into_pyarray(py).into_any(), wts.into_pyarray(py).into_any(), rad.into_pyarray(py).into_any()];
    if let Some(c) = cos {
        out.push(c.into_pyarray(py).into_any());
    }
    PyTuple::new(py, out)
}

/// The colour-corrected, weight-normalised blend of per-camera textures.
///
/// Per channel ``sum_c w_c (gain_c T_c / V_c + offset_c) / sum_c w_c`` with the vignetting
/// ``V_c = 1 + a1 r2 + a2 r2^2 + ...`` at each pixel's squared image radius ``r2`` (as
/// ``texture_project`` returns it), clipped to [0, 1]; NaN where no camera has weight.
///
/// Parameters
/// ----------
/// textures : ndarray, float32, shape (C, H, W, 3)
/// weights : ndarray, float32, shape (C, H, W)
///     Non-negative.
/// radius2 : ndarray, float32, shape (C, H, W)
/// gain, offset : ndarray, float64, shape (C, 3)
/// vignetting : ndarray, float64, shape (C, P)
///     Coefficients a1..aP per camera (P may be 0).
///
/// Returns
/// -------
/// ndarray, float32, shape (H, W, 3)
#[pyfunction]
#[pyo3(signature = (textures, weights, radius2, gain, offset, vignetting))]
fn texture_blend<'py>(
    py: Python<'py>,
    textures: &Bound<'py, PyAny>,
    weights: &Bound<'py, PyAny>,
    radius2: &Bound<'py, PyAny>,
    gain: &Bound<'py, PyAny>,
    offset: &Bound<'py, PyAny>,
    vignetting: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let t = arrays::array::<f32, numpy::Ix4>(textures, "textures", "(C, H, W, 3)")?;
    arrays::require_shape("textures", t.shape(), &[None, None, None, Some(3)], "(C, H, W, 3)")?;
    let wt = arrays::array::<f32, numpy::Ix3>(weights, "weights", "(C, H, W)")?;
    let r2 = arrays::array::<f32, numpy::Ix3>(radius2, "radius2", "(C, H, W)")?;
    let g = arrays::array::<f64, numpy::Ix2>(gain, "gain", "(C, 3)")?;
    let o = arrays::array::<f64, numpy::Ix2>(offset, "offset", "(C, 3)")?;
    let v = arrays::array::<f64, numpy::Ix2>(vignetting, "vignetting", "(C, P)")?;
    let (t, wt, r2, g, o, v) = (t.as_array(), wt.as_array(), r2.as_array(), g.as_array(), o.as_array(), v.as_array());
    let (_, h, w, _) = t.dim();
    let out = super::run(py, move || {
        let mut out = Array3::<f32>::zeros((h, w, 3));
        texture::blend_corrected_into(t, wt, r2, g, o, v, out.view_mut())?;
        Ok(out)
    })?;
    Ok(out.into_pyarray(py))
}

/// Projects world points into a camera as ``cv2.projectPoints`` does.
///
/// Parameters
/// ----------
/// camera : ndarray, float64, shape (29,)
///     K (9), distortion (8), R (9), t (3), as in ``texture_project``.
/// points : ndarray, float64, shape (N, 3)
///
/// Returns
/// -------
/// ndarray, float64, shape (N, 3)
///     (u, v, z): pixel position (centres at integers) and camera depth in mm; NaN for
///     points at or behind the camera plane.
#[pyfunction]
#[pyo3(signature = (camera, points))]
fn camera_project<'py>(
    py: Python<'py>,
    camera: &Bound<'py, PyAny>,
    points: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let c = arrays::array::<f64, numpy::Ix1>(camera, "camera", "(29,)")?;
    let row: Vec<f64> = c.as_array().iter().copied().collect();
    let cam = Camera::from_packed(&row, 1, 1)?;
    let pts = arrays::array::<f64, numpy::Ix2>(points, "points", "(N, 3)")?;
    arrays::require_shape("points", pts.shape(), &[None, Some(3)], "(N, 3)")?;
    let view = pts.as_array();
    let out = super::run(py, move || {
        let mut out = Array2::<f64>::from_elem((view.nrows(), 3), f64::NAN);
        for (i, p) in view.outer_iter().enumerate() {
            if let Some(q) = cam.project([p[0], p[1], p[2]]) {
                out[[i, 0]] = q.u;
                out[[i, 1]] = q.v;
                out[[i, 2]] = q.z;
            }
        }
        Ok(out)
    })?;
    Ok(out.into_pyarray(py))
}

/// Exact Euclidean distance from each ``True`` pixel to the nearest ``False`` one.
///
/// Parameters
/// ----------
/// mask : ndarray, bool, shape (H, W)
///
/// Returns
/// -------
/// ndarray, float32, shape (H, W)
///     0 on ``False`` pixels; ``inf`` everywhere if there is no ``False`` pixel. Outside the
///     array counts as ``True`` (the border is not an edge).
#[pyfunction]
#[pyo3(signature = (mask,))]
fn distance_to_edge<'py>(py: Python<'py>, mask: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let m = arrays::array::<bool, numpy::Ix2>(mask, "mask", "(H, W)")?;
    let view = m.as_array();
    let out = super::run(py, move || Ok(texture::distance_to_false(view)))?;
    Ok(out.into_pyarray(py))
}

/// Decodes a colour camera's 8-bit RGB or RGBA PNG from its bytes, as (h, w, 3) RGB (alpha
/// dropped).
///
/// Parameters
/// ----------
/// data : bytes
///     The PNG file's contents.
/// path : str
///     Only for messages.
///
/// Returns
/// -------
/// ndarray, uint8, shape (h, w, 3)
///
/// Raises
/// ------
/// FormatError
///     If the data is not a complete, uncorrupted 8-bit RGB(A) PNG.
#[pyfunction]
#[pyo3(signature = (data, path))]
fn decode_colour_image<'py>(py: Python<'py>, data: &[u8], path: std::path::PathBuf) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let bytes = data.to_vec();
    let out = super::run(py, move || {
        let where_ = path.clone();
        match crate::io::decode_png(&path, &bytes)? {
            crate::io::PngPixels::U8(a) if a.dim().2 == 3 => Ok(a),
            crate::io::PngPixels::U8(a) if a.dim().2 == 4 => Ok(a.slice(numpy::ndarray::s![.., .., ..3]).to_owned()),
            _ => Err(crate::Error::format(&where_, "expected an 8-bit RGB or RGBA PNG")),
        }
    })?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(decode_colour_image, m)?)?;
    m.add_function(wrap_pyfunction!(texture_project, m)?)?;
    m.add_function(wrap_pyfunction!(texture_blend, m)?)?;
    m.add_function(wrap_pyfunction!(camera_project, m)?)?;
    m.add_function(wrap_pyfunction!(distance_to_edge, m)?)?;
    Ok(())
}
