//! Bindings for `crate::synth`.

use numpy::{IntoPyArray, PyArray4, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use super::arrays;
use crate::synth::{self, Blend, Warp};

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

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(synthesize_frames, m)?)?;
    Ok(())
}
