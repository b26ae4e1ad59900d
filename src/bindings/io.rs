//! Bindings for `crate::io`: EXR and PNG files.

use std::path::PathBuf;

use numpy::ndarray::{Array3, Axis, Ix3};
use numpy::{IntoPyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArray2, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyMapping, PyString};

use super::arrays;
use crate::io::{self as kernel, ExrCompression, ExrOptions, PngPixels};

/// Writes named (H, W) float32 channels to one multi-channel scan-line OpenEXR file.
///
/// The write is atomic: the file is written to a temporary name in the same folder, synced
/// and renamed, so a reader never sees a partial file and an error leaves any previous
/// file in place. Channels are stored in alphabetical order, as OpenEXR requires.
///
/// Parameters
/// ----------
/// path : str or os.PathLike
///     Target file.
/// channels : dict or sequence of (str, ndarray)
///     Channel name -> float32 (or float16) array of shape (H, W); every channel the same
///     shape. Names are non-empty Latin-1 text, unique. NaN and inf are stored as they
///     are. A float16 channel stored as half is its values as they are (no rounding),
///     stored as float32 it is widened exactly.
/// compression : {'zip', 'piz', 'zips', 'rle', 'none'}, optional
///     Lossless block compression (default 'zip', 16-line deflate as OpenCV writes).
/// half : bool or sequence of str, optional
///     Store float16 samples (rounded to nearest; beyond +-65504 become inf): True for
///     every channel, or the names of the channels to store so (the others stay float32;
///     one file may mix the two, as OpenEXR allows).
/// zip_level : int, optional
///     Deflate level of 'zip' and 'zips', 1 (fastest, the default) to 9 (smallest).
///     Every level reads back the same. OpenEXR's own default is 4, which on noisy
///     float data is about 3 times slower for files about 2% smaller.
///
/// Raises
/// ------
/// TypeError
///     If a channel is not a float32 or float16 numpy array.
/// ValueError
///     If channels are missing, misnamed, duplicated or of different shapes.
/// OSError
///     If the file cannot be written.
#[pyfunction]
#[pyo3(signature = (path, channels, *, compression="zip", half=None, zip_level=1))]
fn write_exr(
    py: Python<'_>,
    path: PathBuf,
    channels: &Bound<'_, PyAny>,
    compression: &str,
    half: Option<&Bound<'_, PyAny>>,
    zip_level: u8,
) -> PyResult<()> {
    let options = ExrOptions { compression: ExrCompression::parse(compression)?, half: false, zip_level };
    let pairs: Vec<Bound<'_, PyAny>> = if let Ok(mapping) = channels.cast::<PyMapping>() {
        mapping.items()?.iter().collect()
    } else if channels.is_instance_of::<PyString>() {
        return Err(PyTypeError::new_err("channels: expected a dict or a sequence of (name, array) pairs, got str"));
    } else {
        channels
            .try_iter()
            .map_err(|_| PyTypeError::new_err("channels: expected a dict or a sequence of (name, array) pairs"))?
            .collect::<PyResult<_>>()?
    };
    let mut owned: Vec<(String, Channel<'_>)> = Vec::with_capacity(pairs.len());
    for (i, pair) in pairs.iter().enumerate() {
        let (name, array): (String, Bound<'_, PyAny>) = pair.extract().map_err(|_| {
            PyTypeError::new_err(format!("channels[{i}]: expected a (name, array) pair, got {}", pair.get_type().name().map(|n| n.to_string()).unwrap_or_default()))
        })?;
        let label = format!("channels['{name}']");
        // float16 as it is (a synthesised frame's W and texture); anything else as float32.
        let channel = match array.cast::<numpy::PyArray2<half::f16>>() {
            Ok(a) => Channel::Half(a.try_readonly().map_err(|e| PyValueError::new_err(format!("{label}: {e}")))?),
            Err(_) => Channel::Single(arrays::array::<f32, numpy::Ix2>(&array, &label, "(H, W)")?),
        };
        owned.push((name, channel));
    }
    let flags = half_flags(half, &owned.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>())?;
    let views: Vec<(&str, kernel::Plane<'_>)> = owned
        .iter()
        .map(|(n, a)| {
            (n.as_str(), match a {
                Channel::Single(a) => kernel::Plane::Single(a.as_array()),
                Channel::Half(a) => kernel::Plane::Half(a.as_array()),
            })
        })
        .collect();
    // Encoding runs in the pool; the file is written and synced outside it (still without
    // the GIL), so a worker never waits on the disk while other kernels could use it.
    let bytes = super::run(py, move || kernel::encode_exr_planes(&views, &flags, options))?;
    py.detach(move || kernel::write_atomic(&path, &bytes)).map_err(PyErr::from)
}

/// A channel of `write_exr` as given.
enum Channel<'py> {
    Single(PyReadonlyArray2<'py, f32>),
    Half(PyReadonlyArray2<'py, half::f16>),
}

/// `half` of `write_exr` as one flag per channel: None/False none, True all, or names.
fn half_flags(half: Option<&Bound<'_, PyAny>>, names: &[&str]) -> PyResult<Vec<bool>> {
    let Some(half) = half else { return Ok(vec![false; names.len()]) };
    if let Ok(all) = half.extract::<bool>() {
        return Ok(vec![all; names.len()]);
    }
    let bad = || PyTypeError::new_err("half: expected a bool or a sequence of channel names");
    if half.is_instance_of::<PyString>() {
        return Err(bad());
    }
    let mut wanted: Vec<String> = Vec::new();
    for item in half.try_iter().map_err(|_| bad())? {
        wanted.push(item?.extract::<String>().map_err(|_| bad())?);
    }
    if let Some(unknown) = wanted.iter().find(|w| !names.contains(&w.as_str())) {
        return Err(PyValueError::new_err(format!("half: no channel named {unknown:?} (channels: {names:?})")));
    }
    Ok(names.iter().map(|n| wanted.iter().any(|w| w == n)).collect())
}

/// Reads every channel of an OpenEXR file as float32.
///
/// Half, float and uint channels, scan-line or tiled, any lossless compression and any
/// channel order are read; of a multi-part file the first part, of a mip-mapped file the
/// full resolution. NaN samples stay NaN.
///
/// Parameters
/// ----------
/// path : str or os.PathLike
///
/// Returns
/// -------
/// dict of str to ndarray, float32, shape (H, W)
///     In the file's (alphabetical) channel order.
///
/// Raises
/// ------
/// FormatError
///     If the file is not an EXR (e.g. a PNG renamed), is truncated or corrupt.
/// OSError
///     If the file cannot be read (e.g. does not exist).
#[pyfunction]
fn read_exr<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let planes = super::run(py, move || kernel::read_exr(&path))?;
    let out = PyDict::new(py);
    for (name, plane) in planes {
        out.set_item(name, plane.into_pyarray(py))?;
    }
    Ok(out)
}

/// Describes an OpenEXR file from its header, without decoding pixels.
///
/// Parameters
/// ----------
/// path : str or os.PathLike
///
/// Returns
/// -------
/// dict
///     ``shape`` (H, W), ``channels`` (name -> 'half' | 'float' | 'uint', file order),
///     ``compression`` (e.g. 'zip'), ``tiled`` (bool), ``parts`` (int).
///
/// Raises
/// ------
/// FormatError
///     If the file is not a readable EXR.
/// OSError
///     If the file cannot be read.
#[pyfunction]
fn exr_info<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let info = super::run(py, move || kernel::read_exr_info(&path))?;
    let out = PyDict::new(py);
    out.set_item("shape", info.shape)?;
    let channels = PyDict::new(py);
    for (name, kind) in info.channels {
        channels.set_item(name, kind)?;
    }
    out.set_item("channels", channels)?;
    out.set_item("compression", info.compression)?;
    out.set_item("tiled", info.tiled)?;
    out.set_item("parts", info.parts)?;
    Ok(out)
}

fn as_hwc<T: numpy::Element + Copy>(a: &Bound<'_, PyArrayDyn<T>>) -> PyResult<Array3<T>> {
    let ro = a.try_readonly().map_err(|e| PyValueError::new_err(format!("image: {e}")))?;
    let view = ro.as_array();
    match view.ndim() {
        2 => Ok(view.insert_axis(Axis(2)).into_dimensionality::<Ix3>().expect("ndim 3").to_owned()),
        3 => Ok(view.into_dimensionality::<Ix3>().expect("ndim 3").to_owned()),
        _ => Err(PyValueError::new_err(format!(
            "image: expected shape (H, W), (H, W, 3) or (H, W, 4), got {:?}",
            view.shape()
        ))),
    }
}

/// Writes an 8- or 16-bit image to a PNG file, atomically.
///
/// Parameters
/// ----------
/// path : str or os.PathLike
/// image : ndarray, uint8 or uint16, shape (H, W), (H, W, 2), (H, W, 3) or (H, W, 4)
///     Grey, grey + alpha, RGB or RGBA (in that channel order, not OpenCV's BGR).
///
/// Raises
/// ------
/// TypeError
///     If ``image`` is not a uint8 or uint16 numpy array.
/// ValueError
///     If its shape is not one of the above or it is empty.
/// OSError
///     If the file cannot be written.
#[pyfunction]
fn write_png(py: Python<'_>, path: PathBuf, image: &Bound<'_, PyAny>) -> PyResult<()> {
    let pixels = if let Ok(a) = image.cast::<PyArrayDyn<u8>>() {
        PngPixels::U8(as_hwc(a)?)
    } else if let Ok(a) = image.cast::<PyArrayDyn<u16>>() {
        PngPixels::U16(as_hwc(a)?)
    } else {
        let got = match image.cast::<PyUntypedArray>() {
            Ok(a) => format!("{} array", a.dtype()),
            Err(_) => image.get_type().name().map(|n| n.to_string()).unwrap_or_default(),
        };
        return Err(PyTypeError::new_err(format!("image: expected a uint8 or uint16 numpy array, got {got}")));
    };
    super::run(py, move || kernel::write_png(&path, &pixels))
}

/// Reads a PNG file.
///
/// Palette and 1-, 2- or 4-bit images are expanded to 8 bits; 16-bit ones stay 16-bit.
///
/// Parameters
/// ----------
/// path : str or os.PathLike
///
/// Returns
/// -------
/// ndarray, uint8 or uint16, shape (H, W) for grey, else (H, W, C) with C = 2, 3 or 4
///     Channels in the file's order (grey+alpha, RGB, RGBA), not OpenCV's BGR.
///
/// Raises
/// ------
/// FormatError
///     If the file is not a PNG, or is truncated or corrupt.
/// OSError
///     If the file cannot be read.
#[pyfunction]
fn read_png<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
    let pixels = super::run(py, move || kernel::read_png(&path))?;
    Ok(match pixels {
        PngPixels::U8(a) if a.dim().2 == 1 => a.index_axis_move(Axis(2), 0).into_pyarray(py).into_any(),
        PngPixels::U8(a) => a.into_pyarray(py).into_any(),
        PngPixels::U16(a) if a.dim().2 == 1 => a.index_axis_move(Axis(2), 0).into_pyarray(py).into_any(),
        PngPixels::U16(a) => a.into_pyarray(py).into_any(),
    })
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(write_exr, m)?)?;
    m.add_function(wrap_pyfunction!(read_exr, m)?)?;
    m.add_function(wrap_pyfunction!(exr_info, m)?)?;
    m.add_function(wrap_pyfunction!(write_png, m)?)?;
    m.add_function(wrap_pyfunction!(read_png, m)?)?;
    Ok(())
}
