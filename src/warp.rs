//! Warping maps by a flow field (paper §3.3, §4.2): backward (gather, bilinear sampling as
//! `cv2.remap` with `INTER_LINEAR`) and forward (bilinear splatting, normalised, gaps filled).
//!
//! Images are (H, W, C) float32 with NaN meaning "no data"; flows are (H, W, 2) as (dx, dy)
//! in pixels, OpenCV's convention: pixel x of the source goes to x + F(x).
//!
//! NaN rule of both warps: a sample is built from the neighbours that have data, with their
//! bilinear weights renormalised, provided those weights add up to at least `min_weight`;
//! otherwise it is NaN. With no NaN about, the result is plain bilinear interpolation.

use ndarray::{Array3, ArrayView3, ArrayViewMut3};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// What a backward warp reads outside the source image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Border {
    /// A constant (`cv2.BORDER_CONSTANT`); NaN makes outside neighbours "no data".
    Constant(f32),
    /// The nearest edge pixel (`cv2.BORDER_REPLICATE`).
    Replicate,
}

fn check_flow(flow: &ArrayView3<f32>) -> Result<()> {
    if flow.shape()[2] != 2 {
        return Err(Error::invalid("flow", format!("expected shape (H, W, 2), got {:?}", flow.shape())));
    }
    Ok(())
}

fn check_min_weight(min_weight: f32) -> Result<()> {
    if !(min_weight > 0.0 && min_weight <= 1.0) {
        return Err(Error::invalid("min_weight", format!("must be in (0, 1], got {min_weight}")));
    }
    Ok(())
}

/// Bilinear blend of the 2 x 2 neighbourhood (`top`, `bottom`: two pixels of C channels
/// each) into `d`; false if the result holds NaN. Monomorphised per channel count.
#[inline(always)]
fn interior<const C: usize>(top: &[f32], bottom: &[f32], w: [f32; 4], d: &mut [f32]) -> bool {
    let (top, bottom, d) = (&top[..2 * C], &bottom[..2 * C], &mut d[..C]);
    let mut clean = true;
    for k in 0..C {
        let v = w[0] * top[k] + w[1] * top[C + k] + w[2] * bottom[k] + w[3] * bottom[C + k];
        clean &= !v.is_nan();
        d[k] = v;
    }
    clean
}

fn interior_any(top: &[f32], bottom: &[f32], w: [f32; 4], d: &mut [f32]) -> bool {
    let c = d.len();
    let mut clean = true;
    for k in 0..c {
        let v = w[0] * top[k] + w[1] * top[c + k] + w[2] * bottom[k] + w[3] * bottom[c + k];
        clean &= !v.is_nan();
        d[k] = v;
    }
    clean
}

/// Samples `image` at `(x + flow_x, y + flow_y)` for every pixel of `flow`'s grid, writing
/// `out` (standard layout, shape (Hf, Wf, C)). Pixel centres are at integer coordinates, as
/// in `cv2.remap`. A NaN flow gives a NaN sample.
pub fn backward_warp_into(
    image: ArrayView3<f32>,
    flow: ArrayView3<f32>,
    border: Border,
    min_weight: f32,
    mut out: ArrayViewMut3<f32>,
) -> Result<()> {
    check_flow(&flow)?;
    check_min_weight(min_weight)?;
    let (h, w, c) = image.dim();
    let (hf, wf, _) = flow.dim();
    if out.dim() != (hf, wf, c) {
        return Err(Error::invalid("out", format!("expected shape {:?}, got {:?}", (hf, wf, c), out.dim())));
    }
    if h == 0 || w == 0 || c == 0 {
        return Err(Error::invalid("image", format!("must not be empty, got shape {:?}", image.dim())));
    }
    let image = image.as_standard_layout();
    let src = image.as_slice().expect("standard layout");
    let flow = flow.as_standard_layout();
    let fl = flow.as_slice().expect("standard layout");
    let dst = out.as_slice_mut().ok_or_else(|| Error::invalid("out", "must be C-contiguous"))?;
    if hf == 0 || wf == 0 {
        return Ok(());
    }
    let stride = w * c;
    dst.par_chunks_mut(wf * c).enumerate().for_each(|(y, row)| {
        let mut acc = vec![0f32; c];
        let mut wsum = vec![0f32; c];
        let frow = &fl[y * wf * 2..(y + 1) * wf * 2];
        for (x, (d, f)) in row.chunks_exact_mut(c).zip(frow.chunks_exact(2)).enumerate() {
            let sx = x as f32 + f[0];
            let sy = y as f32 + f[1];
            if !(sx.is_finite() && sy.is_finite()) {
                d.fill(f32::NAN);
                continue;
            }
            let x0f = sx.floor();
            let y0f = sy.floor();
            let ax = sx - x0f;
            let ay = sy - y0f;
            let w00 = (1.0 - ax) * (1.0 - ay);
            let w01 = ax * (1.0 - ay);
            let w10 = (1.0 - ax) * ay;
            let w11 = ax * ay;
            if x0f >= 0.0 && y0f >= 0.0 && x0f + 1.0 < w as f32 && y0f + 1.0 < h as f32 {
                let i00 = y0f as usize * stride + x0f as usize * c;
                let i10 = i00 + stride;
                let top = &src[i00..i00 + 2 * c];
                let bottom = &src[i10..i10 + 2 * c];
                let ws = [w00, w01, w10, w11];
                let clean = match c {
                    1 => interior::<1>(top, bottom, ws, d),
                    2 => interior::<2>(top, bottom, ws, d),
                    3 => interior::<3>(top, bottom, ws, d),
                    4 => interior::<4>(top, bottom, ws, d),
                    _ => interior_any(top, bottom, ws, d),
                };
                if clean {
                    continue;
                }
            }
            // At the border or with NaN about: neighbour by neighbour.
            let xi = x0f as i64;
            let yi = y0f as i64;
            acc.fill(0.0);
            wsum.fill(0.0);
            for (tx, ty, wt) in [(xi, yi, w00), (xi + 1, yi, w01), (xi, yi + 1, w10), (xi + 1, yi + 1, w11)] {
                if wt <= 0.0 {
                    continue;
                }
                let inside = tx >= 0 && ty >= 0 && (tx as usize) < w && (ty as usize) < h;
                let at = |k: usize| -> f32 {
                    if inside {
                        src[ty as usize * stride + tx as usize * c + k]
                    } else {
                        match border {
                            Border::Constant(v) => v,
                            Border::Replicate => {
                                let cx = tx.clamp(0, w as i64 - 1) as usize;
                                let cy = ty.clamp(0, h as i64 - 1) as usize;
                                src[cy * stride + cx * c + k]
                            }
                        }
                    }
                };
                for k in 0..c {
                    let v = at(k);
                    if !v.is_nan() {
                        acc[k] += wt * v;
                        wsum[k] += wt;
                    }
                }
            }
            for k in 0..c {
                d[k] = if wsum[k] >= 1.0 - 1e-6 {
                    acc[k]
                } else if wsum[k] >= min_weight {
                    acc[k] / wsum[k]
                } else {
                    f32::NAN
                };
            }
        }
    });
    Ok(())
}

/// [`backward_warp_into`] into a new array of shape (Hf, Wf, C).
pub fn backward_warp(
    image: ArrayView3<f32>,
    flow: ArrayView3<f32>,
    border: Border,
    min_weight: f32,
) -> Result<Array3<f32>> {
    check_flow(&flow)?;
    let mut out = Array3::<f32>::zeros((flow.dim().0, flow.dim().1, image.dim().2));
    backward_warp_into(image, flow, border, min_weight, out.view_mut())?;
    Ok(out)
}

/// Rows per band of the forward splat. Fixed (not derived from the thread count), though
/// the result would not depend on it either: each target pixel sums its contributions in
/// source order.
const BAND: usize = 8;

/// Moves every pixel of `image` to `x + flow(x)`, spreading it over the four nearest target
/// pixels with bilinear weights; each target is the weighted mean of what landed on it
/// (pixels given a total weight below `min_weight` count as empty). With `max_gap > 0`,
/// empty pixels enclosed within `max_gap` pixels on both sides along a row, a column or a
/// diagonal are filled by linear interpolation between the two nearest filled pixels on each
/// such line (weighted by the inverse of the line's span); the rest become `cval`.
/// NaN values and NaN flows are not splatted.
pub fn forward_warp(
    image: ArrayView3<f32>,
    flow: ArrayView3<f32>,
    min_weight: f32,
    max_gap: usize,
    cval: f32,
) -> Result<Array3<f32>> {
    check_flow(&flow)?;
    check_min_weight(min_weight)?;
    let (h, w, c) = image.dim();
    if flow.dim().0 != h || flow.dim().1 != w {
        return Err(Error::invalid("flow", format!("expected shape ({h}, {w}, 2) like image, got {:?}", flow.dim())));
    }
    if h == 0 || w == 0 || c == 0 {
        return Err(Error::invalid("image", format!("must not be empty, got shape {:?}", image.dim())));
    }
    let image = image.as_standard_layout();
    let src = image.as_slice().expect("standard layout");
    let flow = flow.as_standard_layout();
    let fl = flow.as_slice().expect("standard layout");

    // Bucket the source pixels by the target bands they touch, in source order.
    let bands = h.div_ceil(BAND);
    let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); bands];
    for i in 0..h * w {
        let ty = (i / w) as f32 + fl[2 * i + 1];
        let tx = (i % w) as f32 + fl[2 * i];
        if !(tx.is_finite() && ty.is_finite()) || tx <= -1.0 || ty <= -1.0 || tx >= w as f32 || ty >= h as f32 {
            continue;
        }
        let y0 = ty.floor() as i64;
        for yy in [y0, y0 + 1] {
            if yy < 0 || yy >= h as i64 {
                continue;
            }
            let b = yy as usize / BAND;
            if buckets[b].last() != Some(&(i as u32)) {
                buckets[b].push(i as u32);
            }
        }
    }

    let mut splat = Array3::<f32>::from_elem((h, w, c), f32::NAN);
    let mut filled = vec![false; h * w];
    {
        let out = splat.as_slice_mut().expect("standard layout");
        out.par_chunks_mut(BAND * w * c).zip(filled.par_chunks_mut(BAND * w)).enumerate().for_each(
            |(b, (band, band_filled))| {
                let rows = band_filled.len() / w;
                let y_start = b * BAND;
                let mut acc = vec![0f32; rows * w * c];
                let mut wsum = vec![0f32; rows * w * c];
                for &i in &buckets[b] {
                    let i = i as usize;
                    let tx = (i % w) as f32 + fl[2 * i];
                    let ty = (i / w) as f32 + fl[2 * i + 1];
                    let x0f = tx.floor();
                    let y0f = ty.floor();
                    let ax = tx - x0f;
                    let ay = ty - y0f;
                    let (x0, y0) = (x0f as i64, y0f as i64);
                    for (xx, yy, wt) in [
                        (x0, y0, (1.0 - ax) * (1.0 - ay)),
                        (x0 + 1, y0, ax * (1.0 - ay)),
                        (x0, y0 + 1, (1.0 - ax) * ay),
                        (x0 + 1, y0 + 1, ax * ay),
                    ] {
                        if wt <= 0.0 || xx < 0 || xx >= w as i64 || yy < y_start as i64 || yy >= (y_start + rows) as i64
                        {
                            continue;
                        }
                        let o = ((yy as usize - y_start) * w + xx as usize) * c;
                        for k in 0..c {
                            let v = src[i * c + k];
                            if !v.is_nan() {
                                acc[o + k] += wt * v;
                                wsum[o + k] += wt;
                            }
                        }
                    }
                }
                for p in 0..rows * w {
                    let mut any = false;
                    for k in 0..c {
                        let ws = wsum[p * c + k];
                        if ws >= min_weight {
                            band[p * c + k] = acc[p * c + k] / ws;
                            any = true;
                        }
                    }
                    band_filled[p] = any;
                }
            },
        );
    }
    if max_gap == 0 {
        if !cval.is_nan() {
            splat.mapv_inplace(|v| if v.is_nan() { cval } else { v });
        }
        return Ok(splat);
    }
    Ok(fill_gaps(&splat, &filled, max_gap, cval))
}

/// Fills the empty pixels of `splat` enclosed along a line within `max_gap` pixels.
fn fill_gaps(splat: &Array3<f32>, filled: &[bool], max_gap: usize, cval: f32) -> Array3<f32> {
    let (h, w, c) = splat.dim();
    let src = splat.as_slice().expect("standard layout");
    let mut out = splat.clone();
    let dst = out.as_slice_mut().expect("standard layout");
    const DIRS: [(i64, i64); 4] = [(1, 0), (0, 1), (1, 1), (1, -1)];
    dst.par_chunks_mut(w * c).enumerate().for_each(|(y, row)| {
        let mut acc = vec![0f32; c];
        let mut wsum = vec![0f32; c];
        for x in 0..w {
            if filled[y * w + x] {
                for k in 0..c {
                    if row[x * c + k].is_nan() {
                        row[x * c + k] = cval;
                    }
                }
                continue;
            }
            acc.fill(0.0);
            wsum.fill(0.0);
            for (dx, dy) in DIRS {
                let find = |sign: i64| -> Option<(usize, usize)> {
                    for s in 1..=max_gap as i64 {
                        let xx = x as i64 + sign * s * dx;
                        let yy = y as i64 + sign * s * dy;
                        if xx < 0 || yy < 0 || xx >= w as i64 || yy >= h as i64 {
                            return None;
                        }
                        let j = yy as usize * w + xx as usize;
                        if filled[j] {
                            return Some((j, s as usize));
                        }
                    }
                    None
                };
                if let (Some((ja, da)), Some((jb, db))) = (find(1), find(-1)) {
                    let span = (da + db) as f32;
                    let (wa, wb) = (db as f32 / span, da as f32 / span);
                    for k in 0..c {
                        let (va, vb) = (src[ja * c + k], src[jb * c + k]);
                        if !va.is_nan() && !vb.is_nan() {
                            acc[k] += (wa * va + wb * vb) / span;
                            wsum[k] += 1.0 / span;
                        }
                    }
                }
            }
            for k in 0..c {
                row[x * c + k] = if wsum[k] > 0.0 { acc[k] / wsum[k] } else { cval };
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    fn ramp(h: usize, w: usize) -> Array3<f32> {
        Array3::from_shape_fn(
            (h, w, 2),
            |(y, x, k)| if k == 0 { x as f32 * 0.5 + y as f32 } else { (x * y) as f32 * 0.01 },
        )
    }

    #[test]
    fn backward_zero_flow_is_identity() {
        let img = ramp(7, 9);
        let flow = Array3::<f32>::zeros((7, 9, 2));
        let out = backward_warp(img.view(), flow.view(), Border::Constant(0.0), 0.5).unwrap();
        assert_eq!(out, img);
    }

    #[test]
    fn backward_samples_bilinearly() {
        let img = ramp(8, 8);
        let flow = Array3::from_shape_fn((8, 8, 2), |(_, _, k)| if k == 0 { 0.25 } else { 0.5 });
        let out = backward_warp(img.view(), flow.view(), Border::Replicate, 0.5).unwrap();
        // Channel 0 is linear in x and y, so bilinear sampling is exact inside.
        let v = out[[3, 2, 0]];
        assert!((v - ((2.25) * 0.5 + 3.5)).abs() < 1e-5, "{v}");
    }

    #[test]
    fn backward_nan_neighbour_is_skipped_when_weight_permits() {
        let mut img = Array3::<f32>::from_elem((4, 4, 1), 2.0);
        img[[1, 2, 0]] = f32::NAN;
        let mut flow = Array3::<f32>::zeros((4, 4, 2));
        flow[[1, 1, 0]] = 0.25; // 0.75 of the weight on a valid pixel
        flow[[2, 1, 0]] = 0.75; // row 2: all valid
        let out = backward_warp(img.view(), flow.view(), Border::Constant(f32::NAN), 0.5).unwrap();
        assert_eq!(out[[1, 1, 0]], 2.0);
        assert!(out[[1, 2, 0]].is_nan());
        flow[[1, 1, 0]] = 0.75;
        let out = backward_warp(img.view(), flow.view(), Border::Constant(f32::NAN), 0.5).unwrap();
        assert!(out[[1, 1, 0]].is_nan());
    }

    #[test]
    fn forward_integer_shift_moves_pixels() {
        let img = ramp(10, 12);
        let flow = Array3::from_shape_fn((10, 12, 2), |(_, _, k)| if k == 0 { 2.0 } else { -1.0 });
        let out = forward_warp(img.view(), flow.view(), 0.1, 0, f32::NAN).unwrap();
        for y in 0..9 {
            for x in 0..10 {
                assert_eq!(out[[y, x + 2, 0]], img[[y + 1, x, 0]]);
            }
        }
        assert!(out[[9, 5, 0]].is_nan() && out[[4, 0, 0]].is_nan());
    }

    #[test]
    fn forward_fills_enclosed_gaps_only() {
        // Stretch by 3 in x: columns 0..6 go to 0, 3, ..., 15; the others have no flow.
        let img = Array3::from_shape_fn((6, 20, 1), |(_, x, _)| x as f32);
        let flow = Array3::from_shape_fn((6, 20, 2), |(_, x, k)| match (x < 6, k) {
            (true, 0) => 2.0 * x as f32,
            (true, _) => 0.0,
            _ => f32::NAN,
        });
        let out = forward_warp(img.view(), flow.view(), 0.1, 4, f32::NAN).unwrap();
        for x in 0..=15 {
            assert!((out[[2, x, 0]] - x as f32 / 3.0).abs() < 1e-5, "{x}: {}", out[[2, x, 0]]);
        }
        for x in 16..20 {
            assert!(out[[2, x, 0]].is_nan());
        }
    }

    #[test]
    fn errors_name_the_argument() {
        let img = ramp(4, 4);
        let bad = Array3::<f32>::zeros((4, 4, 3));
        let e = backward_warp(img.view(), bad.view(), Border::Replicate, 0.5).unwrap_err();
        assert!(e.to_string().starts_with("flow"));
        let small = Array3::<f32>::zeros((3, 4, 2));
        let e = forward_warp(img.view(), small.view(), 0.1, 2, 0.0).unwrap_err();
        assert!(e.to_string().starts_with("flow"));
    }
}
