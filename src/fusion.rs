//! Confidence-weighted fusion of displacement maps (paper §2.2, equation 1):
//!
//! ```text
//! D(x, y) = sum_p w^p(x, y) D^p(x, y),   w^p = W^p / sum_q W^q over the maps with data
//! ```
//!
//! A map has data at a pixel where its D is finite and its confidence W is above 0. Where
//! no map has data, D is NaN and W is 0.

use ndarray::{Array2, ArrayView3, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// How the fused confidence is formed from the confidences of the maps with data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Combine {
    /// The largest one: fusion never claims more than its best measurement.
    Max,
    /// Their sum, clipped to 1: agreeing measurements add up.
    Sum,
}

/// A pixel's running sums over the maps with data: (sum of W, sum of W D, largest W).
pub(crate) type Sums = (f64, f64, f32);

/// Adds one map's row (`d` and its confidence `c`) to the sums of a row; rows are added
/// in map order.
#[inline]
pub(crate) fn accumulate(acc: &mut [Sums], d: &[f32], c: &[f32]) {
    for ((a, &dv), &cv) in acc.iter_mut().zip(d).zip(c) {
        if dv.is_finite() && cv > 0.0 {
            a.0 += cv as f64;
            a.1 += cv as f64 * dv as f64;
            a.2 = a.2.max(cv);
        }
    }
}

/// The fused row from its sums.
#[inline]
pub(crate) fn finish(acc: &[Sums], combine: Combine, d_row: &mut [f32], w_row: &mut [f32]) {
    for ((d, c), &(weight, sum, best)) in d_row.iter_mut().zip(w_row.iter_mut()).zip(acc) {
        if weight > 0.0 {
            *d = (sum / weight) as f32;
            *c = match combine {
                Combine::Max => best,
                Combine::Sum => weight.min(1.0) as f32,
            };
        } else {
            *d = f32::NAN;
            *c = 0.0;
        }
    }
}

/// Fuses K maps, `displacements` and `confidences` both (K, H, W), into `d_out`, `w_out`.
pub fn fuse_into(
    displacements: ArrayView3<f32>,
    confidences: ArrayView3<f32>,
    combine: Combine,
    d_out: ArrayViewMut2<f32>,
    w_out: ArrayViewMut2<f32>,
) -> Result<()> {
    let (k, h, w) = displacements.dim();
    if confidences.dim() != (k, h, w) {
        return Err(Error::invalid(
            "confidences",
            format!("expected the shape of displacements {:?}, got {:?}", (k, h, w), confidences.dim()),
        ));
    }
    if k == 0 {
        return Err(Error::invalid("displacements", "need at least one map"));
    }
    if d_out.dim() != (h, w) || w_out.dim() != (h, w) {
        return Err(Error::invalid("out", format!("outputs must be {:?}", (h, w))));
    }
    // Contiguous copies only if the caller's arrays are not (they are from Python).
    let (d_std, c_std) = (displacements.as_standard_layout(), confidences.as_standard_layout());
    let (ds, cs) = (d_std.as_slice().expect("standard layout"), c_std.as_slice().expect("standard layout"));
    let bad = |v: &f32| !(v.is_nan() || (0.0..=1.0).contains(v));
    if cs.par_chunks(1 << 16).any(|chunk| chunk.iter().any(bad)) {
        let v = cs.iter().find(|v| bad(v)).expect("found in parallel");
        return Err(Error::invalid("confidences", format!("must lie in [0, 1] (or NaN for no data), found {v}")));
    }
    let plane = h * w;
    // Row by row, the maps accumulated one after the other: each pixel's sums are formed in
    // map order whatever the threads.
    let fuse_row = |y: usize, d_row: &mut [f32], w_row: &mut [f32], acc: &mut Vec<Sums>| {
        acc.clear();
        acc.resize(w, (0.0, 0.0, 0.0));
        for map in 0..k {
            let at = map * plane + y * w;
            accumulate(acc, &ds[at..at + w], &cs[at..at + w]);
        }
        finish(acc, combine, d_row, w_row);
    };
    let (mut d_out, mut w_out) = (d_out, w_out);
    match (d_out.as_slice_mut(), w_out.as_slice_mut()) {
        (Some(d_flat), Some(w_flat)) => {
            d_flat.par_chunks_mut(w.max(1)).zip(w_flat.par_chunks_mut(w.max(1))).enumerate().for_each_init(
                Vec::new,
                |acc, (y, (d_row, w_row))| fuse_row(y, d_row, w_row, acc),
            );
        }
        _ => {
            d_out.axis_iter_mut(Axis(0)).into_par_iter().zip(w_out.axis_iter_mut(Axis(0))).enumerate().for_each_init(
                || (Vec::new(), vec![0.0f32; w], vec![0.0f32; w]),
                |(acc, dr, wr), (y, (mut d_row, mut w_row))| {
                    fuse_row(y, dr, wr, acc);
                    d_row.iter_mut().zip(dr.iter()).for_each(|(o, v)| *o = *v);
                    w_row.iter_mut().zip(wr.iter()).for_each(|(o, v)| *o = *v);
                },
            );
        }
    }
    Ok(())
}

/// [`fuse_into`] into new (H, W) arrays `(D, W)`.
pub fn fuse(displacements: ArrayView3<f32>, confidences: ArrayView3<f32>, combine: Combine) -> Result<(Array2<f32>, Array2<f32>)> {
    let (_, h, w) = displacements.dim();
    let mut d = Array2::<f32>::zeros((h, w));
    let mut c = Array2::<f32>::zeros((h, w));
    fuse_into(displacements, confidences, combine, d.view_mut(), c.view_mut())?;
    Ok((d, c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    #[test]
    fn weights_are_normalised_over_maps_with_data() {
        let mut d = Array3::<f32>::from_elem((3, 1, 3), f32::NAN);
        let mut c = Array3::<f32>::zeros((3, 1, 3));
        // Pixel 0: two maps, weights 0.25 and 0.75. Pixel 1: one map. Pixel 2: none.
        d[[0, 0, 0]] = 100.0;
        c[[0, 0, 0]] = 0.25;
        d[[2, 0, 0]] = 104.0;
        c[[2, 0, 0]] = 0.75;
        d[[1, 0, 1]] = 90.0;
        c[[1, 0, 1]] = 0.5;
        d[[1, 0, 2]] = 80.0; // zero confidence: no data
        let (fd, fw) = fuse(d.view(), c.view(), Combine::Max).unwrap();
        assert_eq!(fd[[0, 0]], 103.0);
        assert_eq!(fw[[0, 0]], 0.75);
        assert_eq!(fd[[0, 1]], 90.0);
        assert!(fd[[0, 2]].is_nan() && fw[[0, 2]] == 0.0);
        let (_, sw) = fuse(d.view(), c.view(), Combine::Sum).unwrap();
        assert_eq!(sw[[0, 0]], 1.0);
        assert_eq!(sw[[0, 1]], 0.5);
    }

    #[test]
    fn refuses_mismatched_shapes_and_bad_confidence() {
        let d = Array3::<f32>::zeros((2, 4, 4));
        assert!(fuse(d.view(), Array3::<f32>::zeros((2, 4, 5)).view(), Combine::Max).is_err());
        assert!(fuse(d.view(), Array3::<f32>::from_elem((2, 4, 4), 1.5).view(), Combine::Max).is_err());
        assert!(fuse(Array3::<f32>::zeros((0, 4, 4)).view(), Array3::<f32>::zeros((0, 4, 4)).view(), Combine::Max).is_err());
    }
}
