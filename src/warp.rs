//! Warping maps by a flow field (paper §3.3, §4.2): backward (gather, bilinear sampling as
//! `cv2.remap` with `INTER_LINEAR`) and forward (bilinear splatting, normalised, gaps filled).
//!
//! Images are (H, W, C) float32 with NaN meaning "no data"; flows are (H, W, 2) as (dx, dy)
//! in pixels, OpenCV's convention: pixel x of the source goes to x + F(x).
//!
//! NaN rule of both warps: a sample is built from the neighbours that have data, with their
//! bilinear weights renormalised, provided those weights add up to at least `min_weight`;
//! otherwise it is NaN. With no NaN about, the result is plain bilinear interpolation.
//!
//! Speed of the backward warp: 4-channel images take an AVX2 path where available (eight
//! pixels' positions and weights at once, each tap one f32x4), 1-channel maps one with
//! gathers, both bitwise the same as the scalar path; the output is not zero-filled first; inputs under 32k values run on the
//! calling thread. `benches/bench_warp.py` times it against `cv2.remap`.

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

/// Rows of the output per parallel task of the backward warp (fixed, so the split does not
/// depend on the thread count; each value depends only on its own inputs anyway).
const WARP_ROWS: usize = 16;

/// What one backward warp reads: the source (standard layout) and the rules.
#[derive(Clone, Copy)]
struct Source<'a> {
    src: &'a [f32],
    h: usize,
    w: usize,
    c: usize,
    border: Border,
    min_weight: f32,
}

/// Bilinear weights of the four taps (00, 01, 10, 11) at fractional offsets (ax, ay). The
/// SIMD path computes the same products in the same order, so both give the same bits.
#[inline(always)]
fn bilinear_weights(ax: f32, ay: f32) -> [f32; 4] {
    let (bx, by) = (1.0 - ax, 1.0 - ay);
    [bx * by, ax * by, bx * ay, ax * ay]
}

/// One output pixel at source position (sx, sy) into `d` (`c` values; `c` a literal at the
/// call sites, so the channel loops unroll). `scratch` holds 2 c floats.
#[inline(always)]
fn backward_pixel(s: &Source, c: usize, sx: f32, sy: f32, d: &mut [f32], scratch: &mut [f32]) {
    let (h, w, src) = (s.h, s.w, s.src);
    let stride = w * c;
    // Interior (all four taps inside): floor is truncation there. NaN fails the test.
    if sx >= 0.0 && sy >= 0.0 && sx < (w - 1) as f32 && sy < (h - 1) as f32 {
        let (x0, y0) = (sx as usize, sy as usize);
        let wt = bilinear_weights(sx - x0 as f32, sy - y0 as f32);
        let i00 = y0 * stride + x0 * c;
        let (top, bottom) = (&src[i00..i00 + 2 * c], &src[i00 + stride..i00 + stride + 2 * c]);
        let mut clean = true;
        for k in 0..c {
            let v = wt[0] * top[k] + wt[1] * top[c + k] + wt[2] * bottom[k] + wt[3] * bottom[c + k];
            clean &= !v.is_nan();
            d[k] = v;
        }
        if clean {
            return;
        }
        // NaN about: the taps with data, their weights renormalised.
        for k in 0..c {
            let (mut acc, mut wsum) = (0f32, 0f32);
            for (v, wt) in [(top[k], wt[0]), (top[c + k], wt[1]), (bottom[k], wt[2]), (bottom[c + k], wt[3])] {
                if wt > 0.0 && !v.is_nan() {
                    acc += wt * v;
                    wsum += wt;
                }
            }
            d[k] = renormalised(acc, wsum, s.min_weight);
        }
        return;
    }
    if !(sx.is_finite() && sy.is_finite()) {
        d[..c].fill(f32::NAN);
        return;
    }
    // At the border: neighbour by neighbour.
    let (x0f, y0f) = (floor(sx), floor(sy));
    let wts = bilinear_weights(sx - x0f, sy - y0f);
    let (xi, yi) = (x0f as i64, y0f as i64);
    let (acc, wsum) = scratch.split_at_mut(c);
    acc.fill(0.0);
    wsum.fill(0.0);
    let (xn, yn) = (xi.saturating_add(1), yi.saturating_add(1));
    for (tx, ty, wt) in [(xi, yi, wts[0]), (xn, yi, wts[1]), (xi, yn, wts[2]), (xn, yn, wts[3])] {
        if wt <= 0.0 {
            continue;
        }
        let inside = tx >= 0 && ty >= 0 && (tx as usize) < w && (ty as usize) < h;
        let base = if inside {
            Some(ty as usize * stride + tx as usize * c)
        } else {
            match s.border {
                Border::Constant(_) => None,
                Border::Replicate => {
                    let cx = tx.clamp(0, w as i64 - 1) as usize;
                    let cy = ty.clamp(0, h as i64 - 1) as usize;
                    Some(cy * stride + cx * c)
                }
            }
        };
        for k in 0..c {
            let v = match (base, s.border) {
                (Some(b), _) => src[b + k],
                (None, Border::Constant(v)) => v,
                (None, Border::Replicate) => unreachable!("replicate always has a base"),
            };
            if !v.is_nan() {
                acc[k] += wt * v;
                wsum[k] += wt;
            }
        }
    }
    for k in 0..c {
        d[k] = renormalised(acc[k], wsum[k], s.min_weight);
    }
}

/// The NaN rule: `acc` is the weighted sum of the taps with data, `wsum` their weight.
#[inline(always)]
fn renormalised(acc: f32, wsum: f32, min_weight: f32) -> f32 {
    if wsum >= 1.0 - 1e-6 {
        acc
    } else if wsum >= min_weight {
        acc / wsum
    } else {
        f32::NAN
    }
}

/// `v.floor()` for finite `v`, without the library call that baseline x86-64 (no SSE4.1)
/// makes of it.
#[inline(always)]
fn floor(v: f32) -> f32 {
    if v.abs() < 1e9 {
        let t = v as i64 as f32;
        if t > v {
            t - 1.0
        } else {
            t
        }
    } else {
        v.floor()
    }
}

/// Output pixels `from..to` of row `y` one by one.
#[inline(always)]
fn backward_pixels(s: &Source, c: usize, y: usize, frow: &[f32], row: &mut [f32], range: std::ops::Range<usize>, scratch: &mut [f32]) {
    for x in range {
        let sx = x as f32 + frow[2 * x];
        let sy = y as f32 + frow[2 * x + 1];
        backward_pixel(s, c, sx, sy, &mut row[x * c..(x + 1) * c], scratch);
    }
}

/// One output row, `c` channels (a literal at the call sites).
#[inline(always)]
fn backward_row(s: &Source, c: usize, y: usize, frow: &[f32], row: &mut [f32], scratch: &mut [f32]) {
    backward_pixels(s, c, y, frow, row, 0..frow.len() / 2, scratch);
}

#[cfg(target_arch = "x86_64")]
mod simd {
    //! The 4-channel backward warp with AVX2: positions, weights and tap offsets of eight
    //! pixels at once, then each pixel's four taps as one f32x4 each (no gathers). Same
    //! operations in the same order as the scalar path (no fused multiply-add), so the same
    //! bits; pixels near the border or with NaN about go through the scalar path.
    //!
    //! Loads are `lddqu` and stores masked or aligned: `_mm_loadu_ps` and `_mm_storeu_ps`
    //! are copies that, with debug assertions (the dev profile), carry overlap checks and a
    //! trip through the stack on every call.
    use std::arch::x86_64::*;

    use super::Source;

    pub fn available() -> bool {
        std::is_x86_feature_detected!("avx2")
    }

    /// Eight lanes on a 32-byte boundary (stored with aligned stores).
    #[repr(C, align(32))]
    struct Lanes<T>([T; 8]);

    macro_rules! load4 {
        ($p:expr) => {
            _mm_castsi128_ps(_mm_lddqu_si128($p as *const __m128i))
        };
    }
    macro_rules! load8 {
        ($p:expr) => {
            _mm256_castsi256_ps(_mm256_lddqu_si256($p as *const __m256i))
        };
    }

    /// The sample positions (x + i + dx_i, y + dy_i) of the eight pixels `x..x + 8` from
    /// their interleaved flow at `fl`, and whether all eight have their four taps inside the
    /// image (NaN and infinite positions are not).
    ///
    /// # Safety
    /// AVX2 must be available; `fl` must hold 16 floats from `2 * x`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn positions(s: &Source, y: usize, fl: *const f32, x: usize) -> (__m256, __m256, bool) {
        let f = fl.wrapping_add(2 * x);
        let (a, b) = (load8!(f), load8!(f.wrapping_add(8)));
        // (x0 x1 x4 x5 | x2 x3 x6 x7) -> x0..x7, the same for y.
        let fx = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
        let fy = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
        let fx = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(fx)));
        let fy = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(fy)));
        let lanes = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
        let sx = _mm256_add_ps(_mm256_add_ps(_mm256_set1_ps(x as f32), lanes), fx);
        let sy = _mm256_add_ps(_mm256_set1_ps(y as f32), fy);
        let zero = _mm256_setzero_ps();
        let (xmax, ymax) = (_mm256_set1_ps((s.w - 1) as f32), _mm256_set1_ps((s.h - 1) as f32));
        let inside = _mm256_and_ps(
            _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(sx, zero), _mm256_cmp_ps::<_CMP_GE_OQ>(sy, zero)),
            _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(sx, xmax), _mm256_cmp_ps::<_CMP_LT_OQ>(sy, ymax)),
        );
        (sx, sy, _mm256_movemask_ps(inside) == 0xff)
    }

    /// # Safety
    /// AVX2 must be available; `s.c == 4`; `s.h * s.w * 4 < i32::MAX`.
    #[target_feature(enable = "avx2")]
    pub unsafe fn backward_row4(s: &Source, y: usize, frow: &[f32], row: &mut [f32], scratch: &mut [f32]) {
        let wf = frow.len() / 2;
        debug_assert!(row.len() == wf * 4 && s.c == 4);
        let stride = s.w * 4;
        let one = _mm256_set1_ps(1.0);
        let all = _mm_set1_epi32(-1);
        let stride_v = _mm256_set1_epi32(stride as i32);
        let mut idx = Lanes([0i32; 8]);
        let (mut w00, mut w01, mut w10, mut w11) = (Lanes([0f32; 8]), Lanes([0f32; 8]), Lanes([0f32; 8]), Lanes([0f32; 8]));
        let src = s.src.as_ptr();
        let fl = frow.as_ptr();
        let mut x = 0usize;
        while x + 8 <= wf {
            let (sx, sy, inside) = positions(s, y, fl, x);
            if !inside {
                super::backward_pixels(s, 4, y, frow, row, x..x + 8, scratch);
                x += 8;
                continue;
            }
            let (x0, y0) = (_mm256_cvttps_epi32(sx), _mm256_cvttps_epi32(sy));
            let ax = _mm256_sub_ps(sx, _mm256_cvtepi32_ps(x0));
            let ay = _mm256_sub_ps(sy, _mm256_cvtepi32_ps(y0));
            let (bx, by) = (_mm256_sub_ps(one, ax), _mm256_sub_ps(one, ay));
            _mm256_store_ps(w00.0.as_mut_ptr(), _mm256_mul_ps(bx, by));
            _mm256_store_ps(w01.0.as_mut_ptr(), _mm256_mul_ps(ax, by));
            _mm256_store_ps(w10.0.as_mut_ptr(), _mm256_mul_ps(bx, ay));
            _mm256_store_ps(w11.0.as_mut_ptr(), _mm256_mul_ps(ax, ay));
            let i = _mm256_add_epi32(_mm256_mullo_epi32(y0, stride_v), _mm256_slli_epi32::<2>(x0));
            _mm256_store_si256(idx.0.as_mut_ptr() as *mut __m256i, i);
            let out = row.as_mut_ptr().wrapping_add(4 * x);
            let mut bad = _mm_setzero_ps();
            for p in 0..8 {
                // Inside: i00 + stride + 8 <= h * stride.
                let t = src.wrapping_add(idx.0[p] as usize);
                let v = _mm_add_ps(
                    _mm_add_ps(
                        _mm_add_ps(
                            _mm_mul_ps(_mm_set1_ps(w00.0[p]), load4!(t)),
                            _mm_mul_ps(_mm_set1_ps(w01.0[p]), load4!(t.wrapping_add(4))),
                        ),
                        _mm_mul_ps(_mm_set1_ps(w10.0[p]), load4!(t.wrapping_add(stride))),
                    ),
                    _mm_mul_ps(_mm_set1_ps(w11.0[p]), load4!(t.wrapping_add(stride + 4))),
                );
                bad = _mm_or_ps(bad, _mm_cmpunord_ps(v, v));
                _mm_maskstore_ps(out.wrapping_add(4 * p), all, v);
            }
            if _mm_movemask_ps(bad) != 0 {
                super::backward_pixels(s, 4, y, frow, row, x..x + 8, scratch);
            }
            x += 8;
        }
        super::backward_pixels(s, 4, y, frow, row, x..wf, scratch);
    }

    /// One channel (displacement maps): as [`backward_row4`], the four taps of eight pixels
    /// by gathers; a lane with NaN about is redone alone by the scalar path.
    ///
    /// # Safety
    /// AVX2 must be available; `s.c == 1`; `s.h * s.w * 4 < i32::MAX`.
    #[target_feature(enable = "avx2")]
    pub unsafe fn backward_row1(s: &Source, y: usize, frow: &[f32], row: &mut [f32], scratch: &mut [f32]) {
        let wf = frow.len() / 2;
        debug_assert!(row.len() == wf && s.c == 1);
        let one = _mm256_set1_ps(1.0);
        let all = _mm256_set1_epi32(-1);
        let stride_v = _mm256_set1_epi32(s.w as i32);
        let (right, down, diag) = (_mm256_set1_epi32(1), _mm256_set1_epi32(s.w as i32), _mm256_set1_epi32(s.w as i32 + 1));
        let src = s.src.as_ptr();
        let fl = frow.as_ptr();
        let mut x = 0usize;
        while x + 8 <= wf {
            let (sx, sy, inside) = positions(s, y, fl, x);
            if !inside {
                super::backward_pixels(s, 1, y, frow, row, x..x + 8, scratch);
                x += 8;
                continue;
            }
            let (x0, y0) = (_mm256_cvttps_epi32(sx), _mm256_cvttps_epi32(sy));
            let ax = _mm256_sub_ps(sx, _mm256_cvtepi32_ps(x0));
            let ay = _mm256_sub_ps(sy, _mm256_cvtepi32_ps(y0));
            let (bx, by) = (_mm256_sub_ps(one, ax), _mm256_sub_ps(one, ay));
            // Inside: every tap index is below h * w.
            let i = _mm256_add_epi32(_mm256_mullo_epi32(y0, stride_v), x0);
            let t00 = _mm256_i32gather_ps::<4>(src, i);
            let t01 = _mm256_i32gather_ps::<4>(src, _mm256_add_epi32(i, right));
            let t10 = _mm256_i32gather_ps::<4>(src, _mm256_add_epi32(i, down));
            let t11 = _mm256_i32gather_ps::<4>(src, _mm256_add_epi32(i, diag));
            let v = _mm256_add_ps(
                _mm256_add_ps(
                    _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(bx, by), t00), _mm256_mul_ps(_mm256_mul_ps(ax, by), t01)),
                    _mm256_mul_ps(_mm256_mul_ps(bx, ay), t10),
                ),
                _mm256_mul_ps(_mm256_mul_ps(ax, ay), t11),
            );
            _mm256_maskstore_ps(row.as_mut_ptr().wrapping_add(x), all, v);
            let bad = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(v, v));
            if bad != 0 {
                for q in 0..8 {
                    if bad & (1 << q) != 0 {
                        super::backward_pixels(s, 1, y, frow, row, x + q..x + q + 1, scratch);
                    }
                }
            }
            x += 8;
        }
        super::backward_pixels(s, 1, y, frow, row, x..wf, scratch);
    }
}

/// Whether the AVX2 path for 1 or 4 channels may run (the scalar path gives the same bits).
fn simd_rows(s: &Source) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        (s.c == 1 || s.c == 4) && s.h.saturating_mul(s.w).saturating_mul(4) < i32::MAX as usize && simd::available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = s;
        false
    }
}

/// Samples `image` at `(x + flow_x, y + flow_y)` for every pixel of `flow`'s grid, writing
/// `out` (standard layout, shape (Hf, Wf, C)). Pixel centres are at integer coordinates, as
/// in `cv2.remap`. A NaN flow gives a NaN sample. Every value of `out` is written, so it may
/// start uninitialised.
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
    let flow = flow.as_standard_layout();
    let fl = flow.as_slice().expect("standard layout");
    let dst = out.as_slice_mut().ok_or_else(|| Error::invalid("out", "must be C-contiguous"))?;
    if hf == 0 || wf == 0 {
        return Ok(());
    }
    let s = Source { src: image.as_slice().expect("standard layout"), h, w, c, border, min_weight };
    let simd = simd_rows(&s);
    let band = |(b, (band, fband)): (usize, (&mut [f32], &[f32]))| {
        let mut scratch = vec![0f32; 2 * c];
        for (r, (row, frow)) in band.chunks_mut(wf * c).zip(fband.chunks(wf * 2)).enumerate() {
            let y = b * WARP_ROWS + r;
            match c {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `simd_rows` checked AVX2, c == 4 and the index range.
                4 if simd => unsafe { simd::backward_row4(&s, y, frow, row, &mut scratch) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `simd_rows` checked AVX2, c == 1 and the index range.
                1 if simd => unsafe { simd::backward_row1(&s, y, frow, row, &mut scratch) },
                1 => backward_row(&s, 1, y, frow, row, &mut scratch),
                2 => backward_row(&s, 2, y, frow, row, &mut scratch),
                3 => backward_row(&s, 3, y, frow, row, &mut scratch),
                4 => backward_row(&s, 4, y, frow, row, &mut scratch),
                5 => backward_row(&s, 5, y, frow, row, &mut scratch),
                _ => backward_row(&s, c, y, frow, row, &mut scratch),
            }
        }
    };
    if runs_sequentially(hf, wf, c) {
        dst.chunks_mut(WARP_ROWS * wf * c).zip(fl.chunks(WARP_ROWS * wf * 2)).enumerate().for_each(band);
    } else {
        dst.par_chunks_mut(WARP_ROWS * wf * c).zip(fl.par_chunks(WARP_ROWS * wf * 2)).enumerate().for_each(band);
    }
    Ok(())
}

/// Output values below which [`backward_warp_into`] runs on the calling thread alone (waking
/// workers would cost more than the work) and never touches a thread pool.
const SEQUENTIAL_BELOW: usize = 1 << 15;

/// Whether [`backward_warp_into`] with output (hf, wf, c) runs sequentially.
pub fn runs_sequentially(hf: usize, wf: usize, c: usize) -> bool {
    hf.saturating_mul(wf).saturating_mul(c) < SEQUENTIAL_BELOW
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
    fn backward_huge_finite_flow_reads_the_border() {
        // 1e19 saturates the float-to-int cast at i64::MAX: the next tap must not overflow.
        let img = ramp(3, 17);
        for v in [1e19_f32, -1e19, f32::MAX, f32::MIN] {
            let flow = Array3::from_elem((3, 17, 2), v);
            let out = backward_warp(img.view(), flow.view(), Border::Constant(-1.0), 0.5).unwrap();
            assert!(out.iter().all(|&x| x == -1.0), "flow {v}");
        }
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

    /// A small deterministic generator (no dependency for the tests).
    fn noise(seed: &mut u64) -> f32 {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 7;
        *seed ^= *seed << 17;
        (*seed >> 40) as f32 / (1u64 << 24) as f32
    }

    #[test]
    fn fast_paths_are_bitwise_the_scalar_path() {
        for c in [1, 4] {
            fast_path_is_bitwise_the_scalar_path(c);
        }
    }

    fn fast_path_is_bitwise_the_scalar_path(c: usize) {
        let mut seed = 7u64;
        let (h, w) = (29, 45);
        let mut img = Array3::from_shape_fn((h, w, c), |_| noise(&mut seed));
        img[[4, 5, c - 1]] = f32::NAN;
        img[[20, 30, 0]] = f32::NAN;
        let mut flow = Array3::from_shape_fn((31, 50, 2), |_| (noise(&mut seed) - 0.5) * 14.0);
        flow[[3, 17, 0]] = f32::NAN;
        flow[[8, 2, 1]] = f32::INFINITY;
        for border in [Border::Constant(0.0), Border::Constant(f32::NAN), Border::Replicate] {
            let fast = backward_warp(img.view(), flow.view(), border, 0.5).unwrap();
            let s = Source { src: img.as_slice().unwrap(), h, w, c, border, min_weight: 0.5 };
            let mut slow = Array3::<f32>::zeros(fast.dim());
            let fl = flow.as_slice().unwrap();
            let mut scratch = vec![0f32; 2 * c];
            for (y, row) in slow.as_slice_mut().unwrap().chunks_mut(50 * c).enumerate() {
                backward_row(&s, c, y, &fl[y * 100..(y + 1) * 100], row, &mut scratch);
            }
            let same = fast.iter().zip(slow.iter()).all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
            assert!(same, "{c} channels, {border:?}");
            assert!(fast.iter().any(|v| v.is_nan()) && fast.iter().filter(|v| v.is_finite()).count() > 1000 * c);
        }
    }

    #[test]
    fn floor_without_the_library_call() {
        for v in [-2.5f32, -2.0, -0.25, -0.0, 0.0, 0.75, 3.0, 1e8, -1e8, 2e9, -3e9, 1.5e30] {
            assert_eq!(floor(v), v.floor(), "{v}");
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
