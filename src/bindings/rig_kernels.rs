//! Bindings for `crate::rig_kernels` (the virtual rig's person model).

use numpy::{IntoPyArray, PyArray1, PyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use super::arrays;
use crate::rig_kernels::{self, Rays, SkinModel, SkinState, MODEL_LEN, STATE_LEN};

fn model_views<'py>(
    model: &Bound<'py, PyAny>,
    table: &Bound<'py, PyAny>,
    state: &Bound<'py, PyAny>,
) -> PyResult<(
    numpy::PyReadonlyArray1<'py, f64>,
    numpy::PyReadonlyArray2<'py, f64>,
    SkinState,
)> {
    let p = arrays::array::<f64, numpy::Ix1>(model, "model", "(37,)")?;
    arrays::require_shape("model", p.shape(), &[Some(MODEL_LEN)], "(37,)")?;
    let t = arrays::array::<f64, numpy::Ix2>(table, "table", "(n_lat, n_lon)")?;
    let s = arrays::array::<f64, numpy::Ix1>(state, "state", "(10,)")?;
    arrays::require_shape("state", s.shape(), &[Some(STATE_LEN)], "(10,)")?;
    let st = SkinState::from_packed(&s.as_array().to_vec())?;
    Ok((p, t, st))
}

/// Posed skin positions of material points: the rig person's forward warp
/// (``Person.skin_points``) in Rust.
///
/// Parameters
/// ----------
/// model : ndarray, float64, shape (37,)
///     The packed person (``facesynth.rig.person.Person.packed_skin()``).
/// table : ndarray, float64, shape (n_lat, n_lon)
///     The neutral radius table.
/// state : ndarray, float64, shape (10,)
///     Mouth parameters (9) and blink.
/// material : ndarray, float64, shape (N, 2)
///     (lon, lat) in radians.
/// sheet : ndarray, uint8, shape (N,)
///     0 above the lip and lid cuts, 1 below.
///
/// Returns
/// -------
/// ndarray, float64, shape (N, 3)
///     Head-frame positions in mm.
#[pyfunction]
fn rig_skin_points<'py>(
    py: Python<'py>,
    model: &Bound<'py, PyAny>,
    table: &Bound<'py, PyAny>,
    state: &Bound<'py, PyAny>,
    material: &Bound<'py, PyAny>,
    sheet: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (p, t, st) = model_views(model, table, state)?;
    let m = arrays::array::<f64, numpy::Ix2>(material, "material", "(N, 2)")?;
    let s = arrays::array::<u8, numpy::Ix1>(sheet, "sheet", "(N,)")?;
    let (pv, tv, mv, sv) = (p.as_array(), t.as_array(), m.as_array(), s.as_array());
    let out = super::run(py, move || {
        let packed = pv.to_vec();
        let model = SkinModel::from_packed(&packed, tv)?;
        rig_kernels::skin_points(&model, &st, mv, sv)
    })?;
    Ok(out.into_pyarray(py))
}

/// Newton solve of the rig person's skin onto rays ``c + t d``
/// (``facesynth.rig.truth._solve_skin``), in parallel over rays.
///
/// Parameters
/// ----------
/// model, table, state
///     As :func:`rig_skin_points`.
/// origin : tuple of 3 floats
///     The rays' common origin (head frame, mm).
/// d, e1, e2 : ndarray, float64, shape (N, 3)
///     Unit directions and two unit vectors spanning the plane normal to each.
/// m0 : ndarray, float64, shape (N, 2)
///     Start material points.
/// sheet : int
///     0 or 1.
/// iters : int
///     Newton steps at most.
///
/// Returns
/// -------
/// (t (N,) float64, material (N, 2) float64, converged (N,) bool)
#[pyfunction]
#[pyo3(signature = (model, table, state, origin, d, e1, e2, m0, *, sheet, iters=14))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn rig_solve_skin<'py>(
    py: Python<'py>,
    model: &Bound<'py, PyAny>,
    table: &Bound<'py, PyAny>,
    state: &Bound<'py, PyAny>,
    origin: (f64, f64, f64),
    d: &Bound<'py, PyAny>,
    e1: &Bound<'py, PyAny>,
    e2: &Bound<'py, PyAny>,
    m0: &Bound<'py, PyAny>,
    sheet: u8,
    iters: usize,
) -> PyResult<(
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<bool>>,
)> {
    let (p, t, st) = model_views(model, table, state)?;
    let d = arrays::array::<f64, numpy::Ix2>(d, "d", "(N, 3)")?;
    let e1 = arrays::array::<f64, numpy::Ix2>(e1, "e1", "(N, 3)")?;
    let e2 = arrays::array::<f64, numpy::Ix2>(e2, "e2", "(N, 3)")?;
    let m0 = arrays::array::<f64, numpy::Ix2>(m0, "m0", "(N, 2)")?;
    let (pv, tv) = (p.as_array(), t.as_array());
    let (dv, e1v, e2v, m0v) = (d.as_array(), e1.as_array(), e2.as_array(), m0.as_array());
    let (tt, mm, ok) = super::run(py, move || {
        let packed = pv.to_vec();
        let model = SkinModel::from_packed(&packed, tv)?;
        let rays = Rays {
            origin: [origin.0, origin.1, origin.2],
            d: dv,
            e1: e1v,
            e2: e2v,
        };
        rig_kernels::solve_skin(&model, &st, &rays, m0v, sheet, iters)
    })?;
    Ok((
        tt.into_pyarray(py),
        mm.into_pyarray(py),
        ok.into_pyarray(py),
    ))
}

/// :func:`rig_solve_skin` for rays on a pixel grid, coarse to fine: every 4th row and
/// column cold from ``m0``, then every 2nd, then the rest, each warm from its solved
/// neighbours (falling back to a cold solve); the result depends on the inputs alone.
///
/// Parameters
/// ----------
/// model, table, state, origin, d, e1, e2, m0, sheet, iters
///     As :func:`rig_solve_skin`.
/// pixels : ndarray, int64, shape (N,)
///     Each ray's flat grid index (row * width + col), strictly increasing.
/// width : int
///     The grid's width.
///
/// Returns
/// -------
/// (t (N,) float64, material (N, 2) float64, converged (N,) bool)
#[pyfunction]
#[pyo3(signature = (model, table, state, origin, d, e1, e2, m0, pixels, *, width, sheet, iters=14))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn rig_solve_skin_lattice<'py>(
    py: Python<'py>,
    model: &Bound<'py, PyAny>,
    table: &Bound<'py, PyAny>,
    state: &Bound<'py, PyAny>,
    origin: (f64, f64, f64),
    d: &Bound<'py, PyAny>,
    e1: &Bound<'py, PyAny>,
    e2: &Bound<'py, PyAny>,
    m0: &Bound<'py, PyAny>,
    pixels: &Bound<'py, PyAny>,
    width: usize,
    sheet: u8,
    iters: usize,
) -> PyResult<(
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<bool>>,
)> {
    let (p, t, st) = model_views(model, table, state)?;
    let d = arrays::array::<f64, numpy::Ix2>(d, "d", "(N, 3)")?;
    let e1 = arrays::array::<f64, numpy::Ix2>(e1, "e1", "(N, 3)")?;
    let e2 = arrays::array::<f64, numpy::Ix2>(e2, "e2", "(N, 3)")?;
    let m0 = arrays::array::<f64, numpy::Ix2>(m0, "m0", "(N, 2)")?;
    let px = arrays::array::<i64, numpy::Ix1>(pixels, "pixels", "(N,)")?;
    let (pv, tv) = (p.as_array(), t.as_array());
    let (dv, e1v, e2v, m0v, pxv) = (d.as_array(), e1.as_array(), e2.as_array(), m0.as_array(), px.as_array());
    let (tt, mm, ok) = super::run(py, move || {
        let packed = pv.to_vec();
        let model = SkinModel::from_packed(&packed, tv)?;
        let rays = Rays {
            origin: [origin.0, origin.1, origin.2],
            d: dv,
            e1: e1v,
            e2: e2v,
        };
        rig_kernels::solve_skin_lattice(&model, &st, &rays, m0v, sheet, iters, pxv, width)
    })?;
    Ok((
        tt.into_pyarray(py),
        mm.into_pyarray(py),
        ok.into_pyarray(py),
    ))
}

/// A window of a keyed noise field: pixel (r, c) of an (H, W) image gets the first draw
/// of a counter-based generator keyed by (``key``, r * W + c), so any window of the field
/// holds the same values as the whole field there, in any thread count.
///
/// Parameters
/// ----------
/// key : int
///     0 .. 2**64 - 1.
/// shape : tuple of 2 ints
///     (H, W) of the whole field.
/// window : tuple of 4 ints, optional
///     (r0, r1, c0, c1); default the whole field.
/// uniform : bool
///     Uniform [0, 1) instead of standard normal.
///
/// Returns
/// -------
/// ndarray, float32, shape (r1 - r0, c1 - c0)
#[pyfunction]
#[pyo3(signature = (key, shape, *, window=None, uniform=false))]
fn rig_noise<'py>(
    py: Python<'py>,
    key: u64,
    shape: (usize, usize),
    window: Option<(usize, usize, usize, usize)>,
    uniform: bool,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let window = window.unwrap_or((0, shape.0, 0, shape.1));
    let out = super::run(py, move || rig_kernels::noise_field(key, shape, window, uniform))?;
    Ok(out.into_pyarray(py))
}

/// Bilinear texture lookup (``facesynth.rig.texture.sample``) in parallel.
///
/// Parameters
/// ----------
/// texture : ndarray, float32, shape (H, W, C)
/// uv : ndarray, float64, shape (N, 2)
///     ``(x / W, y / H)`` from the top-left corner.
///
/// Returns
/// -------
/// ndarray, float32, shape (N, C)
#[pyfunction]
fn rig_sample_texture<'py>(
    py: Python<'py>,
    texture: &Bound<'py, PyAny>,
    uv: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let t = arrays::array::<f32, numpy::Ix3>(texture, "texture", "(H, W, C)")?;
    let u = arrays::array::<f64, numpy::Ix2>(uv, "uv", "(N, 2)")?;
    let (tv, uvv) = (t.as_array(), u.as_array());
    let out = super::run(py, move || rig_kernels::sample_texture(tv, uvv))?;
    Ok(out.into_pyarray(py))
}

/// Whether rig points are the nearest surface a camera sees (to ``tolerance`` mm).
///
/// Parameters
/// ----------
/// camera : ndarray, float64, shape (29,)
///     K (9), dist k1 k2 p1 p2 k3 k4 k5 k6 (8), R (9), t (3), OpenCV's convention.
/// depth : ndarray, float32, shape (H, W)
///     The camera's depth image (camera z, NaN for background).
/// points : ndarray, float64, shape (N, 3)
/// tolerance : float
///
/// Returns
/// -------
/// ndarray, bool, shape (N,)
#[pyfunction]
fn rig_visible_from<'py>(
    py: Python<'py>,
    camera: &Bound<'py, PyAny>,
    depth: &Bound<'py, PyAny>,
    points: &Bound<'py, PyAny>,
    tolerance: f64,
) -> PyResult<Bound<'py, PyArray1<bool>>> {
    let c = arrays::array::<f64, numpy::Ix1>(camera, "camera", "(29,)")?;
    arrays::require_shape("camera", c.shape(), &[Some(29)], "(29,)")?;
    let d = arrays::array::<f32, numpy::Ix2>(depth, "depth", "(H, W)")?;
    let p = arrays::array::<f64, numpy::Ix2>(points, "points", "(N, 3)")?;
    arrays::require_shape("points", p.shape(), &[None, Some(3)], "(N, 3)")?;
    let (cv, dv, pv) = (c.as_array(), d.as_array(), p.as_array());
    let out = super::run(py, move || {
        rig_kernels::visible_from(&cv.to_vec(), dv, pv, tolerance)
    })?;
    Ok(out.into_pyarray(py))
}

/// Triangles between adjacent valid pixels of a range image (see
/// ``facesynth.rig.capture.grid_faces``).
///
/// Parameters
/// ----------
/// depth : ndarray, float32, shape (H, W)
///     NaN where not measured.
/// max_jump : float
///     mm.
///
/// Returns
/// -------
/// ndarray, int32, shape (M, 3)
#[pyfunction]
#[pyo3(signature = (depth, *, max_jump=4.0))]
fn rig_grid_faces<'py>(
    py: Python<'py>,
    depth: &Bound<'py, PyAny>,
    max_jump: f32,
) -> PyResult<Bound<'py, PyArray2<i32>>> {
    let d = arrays::array::<f32, numpy::Ix2>(depth, "depth", "(H, W)")?;
    let dv = d.as_array();
    let out = super::run(py, move || Ok(rig_kernels::grid_faces(dv, max_jump)))?;
    Ok(out.into_pyarray(py))
}

/// One IR stereo unit's measurement of a rendered scene (``facesynth.rig.capture.measure_unit``).
///
/// Parameters
/// ----------
/// left, right, projector : ndarray, float64, shape (29,)
///     Packed cameras (K 9, dist 8, R 9, t 3).
/// depth : ndarray, float32, shape (H, W)
///     The left camera's z-buffer (NaN background).
/// triangle : ndarray, int32, shape (H, W)
///     The triangle seen per pixel (-1 none).
/// ray3 : ndarray, float32, shape (H, W, 3)
///     (x, y, 1) of each left-camera pixel.
/// right_depth, projector_depth : ndarray, float32
///     The right camera's and the projector's z-buffers.
/// normals : ndarray, float64, shape (M, 3)
///     Unit face normals of the true surface.
/// face_albedo : ndarray, float32, shape (M,)
///     IR reflectance of each face.
/// lid, local_range, blobs, correlated : ndarray, float32, shape (h, w)
///     Over the window at ``window`` (row, col), which must hold every pixel with a
///     triangle: grey opening of the depth (cavities), its 3x3 range (discontinuities),
///     mm; unit-variance correlated fields for the dropout blobs and the depth noise.
/// window : tuple of 2 ints
/// blob_threshold : float
///     A dropout where ``blobs`` is above it.
/// pixel_dropout : float
///     Rate of single-pixel dropouts.
/// key : int
///     Key of the per-pixel draws (white depth noise, dropouts, outliers).
/// depth_noise, outlier_rate : float
///
/// Returns
/// -------
/// (vertices (N, 3) float32, confidence (N,) float32, pixel (N, 2) int32, measured (H, W) float32)
#[pyfunction]
#[pyo3(signature = (left, right, projector, depth, triangle, ray3, right_depth, projector_depth, normals, face_albedo, lid, local_range, blobs, correlated, *, window, blob_threshold, pixel_dropout, key, depth_noise, outlier_rate))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn rig_stereo_measure<'py>(
    py: Python<'py>,
    left: &Bound<'py, PyAny>,
    right: &Bound<'py, PyAny>,
    projector: &Bound<'py, PyAny>,
    depth: &Bound<'py, PyAny>,
    triangle: &Bound<'py, PyAny>,
    ray3: &Bound<'py, PyAny>,
    right_depth: &Bound<'py, PyAny>,
    projector_depth: &Bound<'py, PyAny>,
    normals: &Bound<'py, PyAny>,
    face_albedo: &Bound<'py, PyAny>,
    lid: &Bound<'py, PyAny>,
    local_range: &Bound<'py, PyAny>,
    blobs: &Bound<'py, PyAny>,
    correlated: &Bound<'py, PyAny>,
    window: (usize, usize),
    blob_threshold: f64,
    pixel_dropout: f64,
    key: u64,
    depth_noise: f64,
    outlier_rate: f64,
) -> PyResult<(
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray2<i32>>,
    Bound<'py, PyArray2<f32>>,
)> {
    let cam = |o: &Bound<'py, PyAny>, name: &str| -> PyResult<numpy::PyReadonlyArray1<'py, f64>> {
        let a = arrays::array::<f64, numpy::Ix1>(o, name, "(29,)")?;
        arrays::require_shape(name, a.shape(), &[Some(29)], "(29,)")?;
        Ok(a)
    };
    let img =
        |o: &Bound<'py, PyAny>, name: &str| arrays::array::<f32, numpy::Ix2>(o, name, "(H, W)");
    let (l, r, p) = (
        cam(left, "left")?,
        cam(right, "right")?,
        cam(projector, "projector")?,
    );
    let d = img(depth, "depth")?;
    let tri = arrays::array::<i32, numpy::Ix2>(triangle, "triangle", "(H, W)")?;
    let r3 = arrays::array::<f32, numpy::Ix3>(ray3, "ray3", "(H, W, 3)")?;
    let rd = img(right_depth, "right_depth")?;
    let pd = img(projector_depth, "projector_depth")?;
    let nn = arrays::array::<f64, numpy::Ix2>(normals, "normals", "(M, 3)")?;
    let fa = arrays::array::<f32, numpy::Ix1>(face_albedo, "face_albedo", "(M,)")?;
    let li = img(lid, "lid")?;
    let lr = img(local_range, "local_range")?;
    let bl = img(blobs, "blobs")?;
    let co = img(correlated, "correlated")?;
    let (lv, rv, pv) = (
        l.as_array().to_vec(),
        r.as_array().to_vec(),
        p.as_array().to_vec(),
    );
    let inputs = rig_kernels::StereoInputs {
        left: &lv,
        right: &rv,
        projector: &pv,
        depth: d.as_array(),
        triangle: tri.as_array(),
        ray3: r3.as_array(),
        right_depth: rd.as_array(),
        projector_depth: pd.as_array(),
        normals: nn.as_array(),
        face_albedo: fa.as_array(),
        window,
        lid: li.as_array(),
        local_range: lr.as_array(),
        blobs: bl.as_array(),
        correlated: co.as_array(),
        blob_threshold,
        pixel_dropout,
        key,
        depth_noise,
        outlier_rate,
    };
    let scan = super::run(py, move || rig_kernels::stereo_measure(&inputs))?;
    Ok((
        scan.vertices.into_pyarray(py),
        scan.confidence.into_pyarray(py),
        scan.pixel.into_pyarray(py),
        scan.measured.into_pyarray(py),
    ))
}

/// A colour camera's 8-bit sRGB image from its render (``facesynth.rig.capture.colour_image``).
///
/// Parameters
/// ----------
/// albedo : ndarray, float32, shape (H, W, 3)
/// triangle : ndarray, int32, shape (H, W)
/// rays : ndarray, float32, shape (H, W, 3)
///     Unit viewing rays in the rig frame.
/// normals : ndarray, float64, shape (M, 3)
/// response : ndarray, float32, shape (H, W, 3)
/// offset, backdrop : tuple of 3 floats
/// shot_noise, read_noise : float
/// key : int
///     Key of the sensor noise (three standard normal draws per pixel).
/// lut : ndarray, uint8, shape (65536,)
///
/// Returns
/// -------
/// ndarray, uint8, shape (H, W, 3)
#[pyfunction]
#[pyo3(signature = (albedo, triangle, rays, normals, response, lut, *, offset, backdrop, shot_noise, read_noise, key))]
#[allow(clippy::too_many_arguments)]
fn rig_colour_image<'py>(
    py: Python<'py>,
    albedo: &Bound<'py, PyAny>,
    triangle: &Bound<'py, PyAny>,
    rays: &Bound<'py, PyAny>,
    normals: &Bound<'py, PyAny>,
    response: &Bound<'py, PyAny>,
    lut: &Bound<'py, PyAny>,
    offset: (f32, f32, f32),
    backdrop: (f32, f32, f32),
    shot_noise: f32,
    read_noise: f32,
    key: u64,
) -> PyResult<Bound<'py, numpy::PyArray3<u8>>> {
    let al = arrays::array::<f32, numpy::Ix3>(albedo, "albedo", "(H, W, 3)")?;
    let tri = arrays::array::<i32, numpy::Ix2>(triangle, "triangle", "(H, W)")?;
    let ry = arrays::array::<f32, numpy::Ix3>(rays, "rays", "(H, W, 3)")?;
    let nn = arrays::array::<f64, numpy::Ix2>(normals, "normals", "(M, 3)")?;
    let re = arrays::array::<f32, numpy::Ix3>(response, "response", "(H, W, 3)")?;
    let lu = arrays::array::<u8, numpy::Ix1>(lut, "lut", "(65536,)")?;
    let inputs = rig_kernels::ColourInputs {
        albedo: al.as_array(),
        triangle: tri.as_array(),
        rays: ry.as_array(),
        normals: nn.as_array(),
        response: re.as_array(),
        offset: [offset.0, offset.1, offset.2],
        backdrop: [backdrop.0, backdrop.1, backdrop.2],
        shot_noise,
        read_noise,
        key,
        lut: lu.as_array(),
    };
    let image = super::run(py, move || rig_kernels::colour_image(&inputs))?;
    Ok(image.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(rig_skin_points, m)?)?;
    m.add_function(wrap_pyfunction!(rig_solve_skin, m)?)?;
    m.add_function(wrap_pyfunction!(rig_solve_skin_lattice, m)?)?;
    m.add_function(wrap_pyfunction!(rig_noise, m)?)?;
    m.add_function(wrap_pyfunction!(rig_sample_texture, m)?)?;
    m.add_function(wrap_pyfunction!(rig_visible_from, m)?)?;
    m.add_function(wrap_pyfunction!(rig_grid_faces, m)?)?;
    m.add_function(wrap_pyfunction!(rig_stereo_measure, m)?)?;
    m.add_function(wrap_pyfunction!(rig_colour_image, m)?)?;
    Ok(())
}
