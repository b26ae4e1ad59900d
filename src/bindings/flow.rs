//! Bindings for `crate::flow`.

use numpy::{IntoPyArray, PyArray2, PyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;

use super::arrays;
use crate::flow::{self, FlowParams};

/// Matching quality W of equations 3-5, normalised to mean 1 over the qualifying windows.
///
/// Parameters
/// ----------
/// image : ndarray, float32, shape (H, W, C)
///     C = 1: the map itself (e.g. a displacement map, NaN for no data); C >= 3: linear RGB,
///     reduced to Rec. 709 luminance.
/// window : int
///     Window side n = m in pixels.
///
/// Returns
/// -------
/// ndarray, float32, shape (H, W)
#[pyfunction]
#[pyo3(signature = (image, window))]
fn matching_quality<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    window: usize,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let img = arrays::array::<f32, numpy::Ix3>(image, "image", "(H, W, C)")?;
    let view = img.as_array();
    let out = super::run(py, move || {
        let g = flow::grey(view)?;
        flow::matching_quality(g.to_array().view(), window, "image")
    })?;
    Ok(out.into_pyarray(py))
}

/// The hybrid shape + colour flow F_pq of equation 2 (see `facesynth.hybrid_flow`).
///
/// Parameters
/// ----------
/// D_p, D_q : ndarray, float32, shape (H, W)
/// T_p, T_q : ndarray, float32, shape (H, W, C)
/// window, fraction, shape_weight, search, levels, sigma, consistency, refine,
/// refine_alpha, refine_iterations, refine_gradient, refine_chroma, refine_edge, match_from, refine_from
///     As `facesynth.hybrid_flow`; `levels=0` chooses, and so do `match_from=None`, `refine_from=None`.
///
/// Returns
/// -------
/// ndarray, float32, shape (H, W, 2)
#[pyfunction]
#[allow(non_snake_case, clippy::too_many_arguments)]
#[pyo3(signature = (D_p, T_p, D_q, T_q, *, window, fraction, shape_weight, search, levels, sigma,
                    consistency, refine, refine_alpha, refine_iterations, refine_gradient=1.0,
                    refine_chroma=1.0, refine_edge=5.0, match_from=None, refine_from=None))]
fn hybrid_flow<'py>(
    py: Python<'py>,
    D_p: &Bound<'py, PyAny>,
    T_p: &Bound<'py, PyAny>,
    D_q: &Bound<'py, PyAny>,
    T_q: &Bound<'py, PyAny>,
    window: usize,
    fraction: f32,
    shape_weight: f32,
    search: usize,
    levels: usize,
    sigma: f32,
    consistency: bool,
    refine: bool,
    refine_alpha: f32,
    refine_iterations: usize,
    refine_gradient: f32,
    refine_chroma: f32,
    refine_edge: f32,
    match_from: Option<usize>,
    refine_from: Option<usize>,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let dp = arrays::array::<f32, numpy::Ix2>(D_p, "D_p", "(H, W)")?;
    let tp = arrays::array::<f32, numpy::Ix3>(T_p, "T_p", "(H, W, C)")?;
    let dq = arrays::array::<f32, numpy::Ix2>(D_q, "D_q", "(H, W)")?;
    let tq = arrays::array::<f32, numpy::Ix3>(T_q, "T_q", "(H, W, C)")?;
    arrays::require_same_hw("D_p", dp.shape(), "T_p", tp.shape())?;
    arrays::require_same_hw("D_p", dp.shape(), "D_q", dq.shape())?;
    arrays::require_same_hw("D_p", dp.shape(), "T_q", tq.shape())?;
    let params = FlowParams {
        window,
        fraction,
        shape_weight,
        search,
        levels,
        sigma,
        consistency,
        refine,
        refine_alpha,
        refine_iterations,
        refine_gradient,
        refine_chroma,
        refine_edge,
        match_from,
        refine_from,
    };
    let (dp, tp, dq, tq) = (dp.as_array(), tp.as_array(), dq.as_array(), tq.as_array());
    let out = super::run(py, move || flow::hybrid_flow(dp, tp, dq, tq, &params))?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(matching_quality, m)?)?;
    m.add_function(wrap_pyfunction!(hybrid_flow, m)?)?;
    Ok(())
}
