//! Bindings for `crate::synth`.

use half::f16;
use numpy::{IntoPyArray, PyArray3, PyArray4, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use super::arrays;
use crate::synth::{self, Blend, HalfLibrary, RestOut, Simd, Warp};

fn warp_mode(warp: &str, max_gap: usize) -> PyResult<Warp> {
    match warp {
        "backward" => Ok(Warp::Backward),
        "forward" => Ok(Warp::Forward { max_gap }),
        "none" => Ok(Warp::None),
        other => Err(PyValueError::new_err(format!(
            "warp: expected \"backward\", \"forward\" or \"none\", got {other:?}"
        ))),
    }
}

/// Synthesises frames from viseme weights (paper §4.2, equations 7-9).
///
/// Frame f is the blend of the visemes with nonzero ``weights[f]``, each moved onto the
/// frame by F_i - F^t, with F^t = sum_i w_i F_i; one weight of 1 gives that viseme exactly.
///
/// Parameters
/// ----------
/// maps : ndarray, float32, shape (N, H, W, C)
///     The visemes' maps (channel 0 the displacement); NaN for no data.
/// flows : ndarray, float32, shape (N, H, W, 2)
///     F_i0, each viseme's flow to the neutral one (OpenCV convention).
/// weights : ndarray, float32, shape (T, N)
///     Per frame, non-negative weights summing to 1.
/// warp : {"backward", "forward", "none"}
///     Backward warping at the output pixel, the paper's forward splatting, or none
///     (cross-dissolve).
/// max_gap : int
///     Gap filling of the forward warp.
/// edge : float or None
///     A bilinear sample whose four taps' displacements span more than ``edge`` mm takes
///     the nearest tap (no surface made up between the lips and the mouth's inside); None:
///     always bilinear. Backward warp only.
/// occlusion : float or None
///     Where the moved visemes' displacements differ by more than ``occlusion`` mm (surfaces
///     that do not correspond), the pixel takes the most weighted viseme's values instead of
///     the blend, at equal weights the one with the largest displacement (the front
///     surface), whatever the visemes' order (beyond the paper); None: equation 9's blend
///     everywhere. Any warp.
/// out, out_flow : ndarray, float32, shapes (T, H, W, C) and (T, H, W, 2), optional
///     C-contiguous buffers to write into (both or neither).
///
/// Returns
/// -------
/// tuple of ndarray
///     The frames (T, H, W, C) and their fields to the neutral viseme F^t (T, H, W, 2).
#[pyfunction]
#[pyo3(signature = (maps, flows, weights, *, warp="backward", max_gap=2, edge=None, occlusion=None, out=None, out_flow=None))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn synthesize_frames<'py>(
    py: Python<'py>,
    maps: &Bound<'py, PyAny>,
    flows: &Bound<'py, PyAny>,
    weights: &Bound<'py, PyAny>,
    warp: &str,
    max_gap: usize,
    edge: Option<f32>,
    occlusion: Option<f32>,
    out: Option<&Bound<'py, PyAny>>,
    out_flow: Option<&Bound<'py, PyAny>>,
) -> PyResult<(Bound<'py, PyArray4<f32>>, Bound<'py, PyArray4<f32>>)> {
    let mode = warp_mode(warp, max_gap)?;
    let blend = Blend { edge: edge.unwrap_or(f32::INFINITY), occlusion: occlusion.unwrap_or(f32::INFINITY) };
    let m = arrays::array::<f32, numpy::Ix4>(maps, "maps", "(N, H, W, C)")?;
    let f = arrays::array::<f32, numpy::Ix4>(flows, "flows", "(N, H, W, 2)")?;
    let w = arrays::array::<f32, numpy::Ix2>(weights, "weights", "(T, N)")?;
    let ms = m.shape().to_vec();
    arrays::require_shape("flows", f.shape(), &[Some(ms[0]), Some(ms[1]), Some(ms[2]), Some(2)], "(N, H, W, 2) like maps")?;
    arrays::require_shape("weights", w.shape(), &[None, Some(ms[0])], "(T, N) with N the number of visemes")?;
    let (mv, fv, wv) = (m.as_array(), f.as_array(), w.as_array());
    match (out, out_flow) {
        (None, None) => {
            let (frames, fields) = super::run(py, move || synth::synthesize(mv, fv, wv, mode, blend))?;
            Ok((frames.into_pyarray(py), fields.into_pyarray(py)))
        }
        (Some(o), Some(of)) => {
            let o = o
                .cast::<PyArray4<f32>>()
                .map_err(|_| PyTypeError::new_err("out: expected a float32 array of shape (T, H, W, C)"))?
                .clone();
            let of = of
                .cast::<PyArray4<f32>>()
                .map_err(|_| PyTypeError::new_err("out_flow: expected a float32 array of shape (T, H, W, 2)"))?
                .clone();
            {
                let mut ow = o.try_readwrite().map_err(|e| PyValueError::new_err(format!("out: {e}")))?;
                let mut ofw = of.try_readwrite().map_err(|e| PyValueError::new_err(format!("out_flow: {e}")))?;
                let (ov, ofv) = (ow.as_array_mut(), ofw.as_array_mut());
                super::run(py, move || synth::synthesize_into(mv, fv, wv, mode, blend, ov, ofv))?;
            }
            Ok((o, of))
        }
        _ => Err(PyValueError::new_err("out, out_flow: give both buffers or neither")),
    }
}

/// Writable float32 or float16 (T, H, W, 4) buffer for the four channels.
enum RestBuf<'py> {
    Half(Bound<'py, PyArray4<f16>>),
    Single(Bound<'py, PyArray4<f32>>),
}

/// Synthesises frames like ``synthesize_frames`` from a library held mostly as float16.
///
/// The displacement stays float32; the confidence and texture (the four ``rest``
/// channels) and the fields are float16, so about half the bytes move. Values are read
/// exactly as float32 and the arithmetic is ``synthesize_frames``' own, in the same order:
/// given the same (float16-rounded) values, D and the float32 ``rest`` output are bitwise
/// those of ``synthesize_frames``; a float16 ``rest`` output is that rounded to nearest even.
///
/// Parameters
/// ----------
/// depth : ndarray, float32, shape (N, H, W)
///     The visemes' displacements D; NaN for no data.
/// rest : ndarray, float16, shape (N, H, W, 4)
///     Their confidence W and texture R, G, B (NaN for no data).
/// flows : ndarray, float16, shape (N, H, W, 2)
///     F_i0, each viseme's flow to the neutral one (OpenCV convention).
/// weights : ndarray, float32, shape (T, N)
///     Per frame, non-negative weights summing to 1.
/// warp : {"backward", "none"}
///     Backward warping at the output pixel, or none (cross-dissolve).
/// edge, occlusion : float or None
///     As in ``synthesize_frames``.
/// confidence : bool
///     Make channel 0 of ``rest`` (W) what a frame stores: 0 where W or D is NaN, else
///     clamped to [0, 1].
/// fields : bool
///     Also return F^t (T, H, W, 2) float32 (implied by ``out_flow``).
/// out_depth, out_rest : ndarray, optional
///     C-contiguous buffers to write into (both or neither): float32 (T, H, W) and float16
///     or float32 (T, H, W, 4).
/// out_flow : ndarray, float32, shape (T, H, W, 2), optional
///     Buffer for F^t.
/// simd : bool or {"wide", "narrow", "scalar"}, optional
///     The widest rows to use where the machine has them: True or "wide" (AVX-512 blocks,
///     else AVX2), "narrow" (AVX2 and F16C blocks only), False or "scalar" (the reference
///     path only). Default True. All give the same bits; the choice is for tests and
///     benchmarks.
///
/// Returns
/// -------
/// tuple
///     D (T, H, W) float32, the four channels (T, H, W, 4) (float16, or the dtype of
///     ``out_rest``), and F^t (T, H, W, 2) float32 or None.
#[pyfunction]
#[pyo3(signature = (depth, rest, flows, weights, *, warp="backward", edge=None, occlusion=None, confidence=false,
                    fields=false, out_depth=None, out_rest=None, out_flow=None, simd=None))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn synthesize_frames_half<'py>(
    py: Python<'py>,
    depth: &Bound<'py, PyAny>,
    rest: &Bound<'py, PyAny>,
    flows: &Bound<'py, PyAny>,
    weights: &Bound<'py, PyAny>,
    warp: &str,
    edge: Option<f32>,
    occlusion: Option<f32>,
    confidence: bool,
    fields: bool,
    out_depth: Option<&Bound<'py, PyAny>>,
    out_rest: Option<&Bound<'py, PyAny>>,
    out_flow: Option<&Bound<'py, PyAny>>,
    simd: Option<&Bound<'py, PyAny>>,
) -> PyResult<(Bound<'py, PyArray3<f32>>, Bound<'py, PyAny>, Option<Bound<'py, PyArray4<f32>>>)> {
    let simd = simd.map_or(Ok(Simd::Wide), simd_level)?;
    let warping = match warp {
        "backward" => true,
        "none" => false,
        other => return Err(PyValueError::new_err(format!("warp: expected \"backward\" or \"none\", got {other:?}"))),
    };
    let blend = Blend { edge: edge.unwrap_or(f32::INFINITY), occlusion: occlusion.unwrap_or(f32::INFINITY) };
    let d = arrays::array::<f32, numpy::Ix3>(depth, "depth", "(N, H, W)")?;
    let r = arrays::array::<f16, numpy::Ix4>(rest, "rest", "(N, H, W, 4)")?;
    let f = arrays::array::<f16, numpy::Ix4>(flows, "flows", "(N, H, W, 2)")?;
    let w = arrays::array::<f32, numpy::Ix2>(weights, "weights", "(T, N)")?;
    let ds = d.shape().to_vec();
    let (n, h, wd) = (ds[0], ds[1], ds[2]);
    arrays::require_shape("rest", r.shape(), &[Some(n), Some(h), Some(wd), Some(4)], "(N, H, W, 4) like depth")?;
    arrays::require_shape("flows", f.shape(), &[Some(n), Some(h), Some(wd), Some(2)], "(N, H, W, 2) like depth")?;
    arrays::require_shape("weights", w.shape(), &[None, Some(n)], "(T, N) with N the number of visemes")?;
    let t = w.shape()[0];
    let (od, or) = match (out_depth, out_rest) {
        (None, None) => {
            (PyArray3::<f32>::zeros(py, [t, h, wd], false), RestBuf::Half(PyArray4::<f16>::zeros(py, [t, h, wd, 4], false)))
        }
        (Some(a), Some(b)) => {
            let a = a
                .cast::<PyArray3<f32>>()
                .map_err(|_| PyTypeError::new_err("out_depth: expected a float32 array of shape (T, H, W)"))?
                .clone();
            let b = if let Ok(b16) = b.cast::<PyArray4<f16>>() {
                RestBuf::Half(b16.clone())
            } else {
                RestBuf::Single(
                    b.cast::<PyArray4<f32>>()
                        .map_err(|_| PyTypeError::new_err("out_rest: expected a float16 or float32 array of shape (T, H, W, 4)"))?
                        .clone(),
                )
            };
            (a, b)
        }
        _ => return Err(PyValueError::new_err("out_depth, out_rest: give both buffers or neither")),
    };
    let of = match out_flow {
        Some(o) => Some(
            o.cast::<PyArray4<f32>>()
                .map_err(|_| PyTypeError::new_err("out_flow: expected a float32 array of shape (T, H, W, 2)"))?
                .clone(),
        ),
        None if fields => Some(PyArray4::<f32>::zeros(py, [t, h, wd, 2], false)),
        None => None,
    };
    {
        let (dv, rv, fv, wv) = (d.as_array(), r.as_array(), f.as_array(), w.as_array());
        let mut odw = od.try_readwrite().map_err(|e| PyValueError::new_err(format!("out_depth: {e}")))?;
        let mut ofw = match &of {
            Some(a) => Some(a.try_readwrite().map_err(|e| PyValueError::new_err(format!("out_flow: {e}")))?),
            None => None,
        };
        let ofv = ofw.as_mut().map(|a| a.as_array_mut());
        let odv = odw.as_array_mut();
        let lib = move || HalfLibrary { depth: dv, rest: rv, flows: fv };
        match &or {
            RestBuf::Half(a) => {
                let mut orw = a.try_readwrite().map_err(|e| PyValueError::new_err(format!("out_rest: {e}")))?;
                let orv = RestOut::Half(orw.as_array_mut());
                super::run(py, move || synth::synthesize_half_into(&lib(), wv, warping, blend, confidence, odv, orv, ofv, simd))?;
            }
            RestBuf::Single(a) => {
                let mut orw = a.try_readwrite().map_err(|e| PyValueError::new_err(format!("out_rest: {e}")))?;
                let orv = RestOut::Single(orw.as_array_mut());
                super::run(py, move || synth::synthesize_half_into(&lib(), wv, warping, blend, confidence, odv, orv, ofv, simd))?;
            }
        }
    }
    let rest_out = match or {
        RestBuf::Half(a) => a.into_any(),
        RestBuf::Single(a) => a.into_any(),
    };
    Ok((od, rest_out, of))
}

/// `simd=` of ``synthesize_frames_half``: a bool or one of the level names.
fn simd_level(simd: &Bound<'_, PyAny>) -> PyResult<Simd> {
    if let Ok(b) = simd.cast::<pyo3::types::PyBool>() {
        return Ok(if b.is_true() { Simd::Wide } else { Simd::Scalar });
    }
    match simd.extract::<String>().as_deref() {
        Ok("wide") => Ok(Simd::Wide),
        Ok("narrow") => Ok(Simd::Narrow),
        Ok("scalar") => Ok(Simd::Scalar),
        _ => Err(PyValueError::new_err(format!("simd: expected True, False, \"wide\", \"narrow\" or \"scalar\", got {simd}"))),
    }
}

/// The library of ``synthesize_frames_half`` from float32 maps and fields.
///
/// Parameters
/// ----------
/// maps : ndarray, float32, shape (N, H, W, 5)
///     D, W, R, G, B of each viseme (``VisemeLibrary.packed()``).
/// flows : ndarray, float32, shape (N, H, W, 2)
///     F_i0.
///
/// Returns
/// -------
/// tuple of ndarray
///     D (N, H, W) float32, W R G B (N, H, W, 4) float16 and the fields (N, H, W, 2)
///     float16, rounded to nearest even (as ``ndarray.astype(np.float16)``).
#[pyfunction]
#[allow(clippy::type_complexity)]
fn synthesis_half_library<'py>(
    py: Python<'py>,
    maps: &Bound<'py, PyAny>,
    flows: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyArray3<f32>>, Bound<'py, PyArray4<f16>>, Bound<'py, PyArray4<f16>>)> {
    let m = arrays::array::<f32, numpy::Ix4>(maps, "maps", "(N, H, W, 5)")?;
    let f = arrays::array::<f32, numpy::Ix4>(flows, "flows", "(N, H, W, 2)")?;
    let (mv, fv) = (m.as_array(), f.as_array());
    let (d, r, fl) = super::run(py, move || synth::half_library(mv, fv))?;
    Ok((d.into_pyarray(py), r.into_pyarray(py), fl.into_pyarray(py)))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(synthesis_half_library, m)?)?;
    m.add_function(wrap_pyfunction!(synthesize_frames, m)?)?;
    m.add_function(wrap_pyfunction!(synthesize_frames_half, m)?)?;
    Ok(())
}
