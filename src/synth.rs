//! Synthesis of intermediate frames from a viseme library (paper §4.2, equations 7-9).
//!
//! Every output frame is a weighted set of visemes: weights `w_i` (summing to 1) over the
//! library's visemes V_i = {maps_i, F_i0}. The paper blends two visemes V_j, V_k with
//! alpha = W(t), the weight of V_k (equation 6, computed by the caller); this kernel is the
//! general form, which with two weights is exactly equations 7-9:
//!
//! - the frame's field to the neutral viseme, F^t = sum_i w_i F_i (two visemes:
//!   F^t = F_j - alpha (F_j - F_k));
//! - each viseme is moved onto the frame by F_i - F^t (two visemes: V_j by
//!   alpha (F_j - F_k), equation 7 with its indices swapped to match the convention here,
//!   and V_k by (1 - alpha) (F_k - F_j), equation 8);
//! - the moved maps are blended with the weights (equation 9 with alpha the weight of V_k).
//!
//! So a frame whose only weight is V_j is V_j exactly.
//!
//! Moving uses backward warping with the field evaluated at the output pixel: the sample
//! of V_i at output pixel y is taken at y - (F_i - F^t)(y) by bilinear interpolation (the
//! NaN rule of [`crate::warp`], replicated border). This is the usual first-order inverse of
//! the paper's forward warp, exact for fields that are constant (or vary slowly) over the
//! displacement, and it is what makes well under a millisecond a frame possible; the
//! paper's forward warp (splatting with [`crate::warp::forward_warp`]) is [`Warp::Forward`].
//!
//! One pass per output row does all of equations 7-9: it reads the fields of the frame's
//! visemes, writes F^t, samples every viseme's maps at their moved positions and writes the
//! blend once; no intermediate image exists. On x86-64 with AVX2 (detected at run time) eight
//! pixels' fields, positions, weights and tap offsets are computed at once and each tap of a
//! pixel (its C <= 8 channels, interleaved) is one f32x8, so no gathers are needed; the
//! arithmetic is that of the scalar path in the same order, without fused multiply-adds, so
//! the output is bitwise the same with or without AVX2 (tested), and pixels with anything
//! unusual (NaN about, a non-finite field, edge taps holding NaN) take the scalar path.
//!
//! Maps are (N, H, W, C) float32, channel 0 the displacement D; NaN means "no data" in any
//! channel. The blend renormalises over the visemes that have data at a pixel (NaN where
//! none has).

use ndarray::{s, Array3, Array4, ArrayView2, ArrayView4, ArrayViewMut4, Axis};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::warp;

pub mod half;
pub use half::{half_library, synthesize_half_into, HalfLibrary, RestOut, Simd};

/// How visemes are moved onto the frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Warp {
    /// Backward warping with the field at the output pixel (fast; the default).
    Backward,
    /// The paper's forward warp: splatting, gaps up to `max_gap` pixels filled.
    Forward { max_gap: usize },
    /// No warping: a plain cross-dissolve of the maps (the baseline without flow).
    None,
}

/// Least bilinear weight of neighbours with data for a sample to be defined.
pub const MIN_WEIGHT: f32 = 0.5;

/// How samples are interpolated and blended at depth discontinuities (the lips' edges
/// against the mouth's inside), in mm of displacement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Blend {
    /// A bilinear sample whose four taps' displacements span more than `edge` mm takes the
    /// nearest tap instead (all channels), so no "flying" surface appears between the lips
    /// and the teeth. `f32::INFINITY`: always bilinear.
    pub edge: f32,
    /// Where the moved visemes' displacements at a pixel span more than `occlusion` mm they
    /// show different surfaces (no correspondence, e.g. the lips in one and the mouth's
    /// inside in the other), and the pixel takes one viseme's values instead of a blend, as
    /// chosen by [`occluder`] (beyond the paper). `f32::INFINITY`: equation 9's blend
    /// everywhere.
    pub occlusion: f32,
}

impl Default for Blend {
    fn default() -> Self {
        Blend { edge: f32::INFINITY, occlusion: f32::INFINITY }
    }
}

fn check(maps: &ArrayView4<f32>, flows: &ArrayView4<f32>, weights: &ArrayView2<f32>) -> Result<()> {
    let (n, h, w, c) = maps.dim();
    if n == 0 || h == 0 || w == 0 || c == 0 {
        return Err(Error::invalid("maps", format!("must not be empty, got shape {:?}", maps.dim())));
    }
    if c > MAX_CHANNELS {
        return Err(Error::invalid("maps", format!("at most {MAX_CHANNELS} channels, got {c}")));
    }
    if flows.dim() != (n, h, w, 2) {
        return Err(Error::invalid("flows", format!("expected shape {:?}, got {:?}", (n, h, w, 2), flows.dim())));
    }
    check_weights(weights, n)
}

/// Weights (T, N): finite, >= 0, each row summing to 1 with at most [`MAX_ACTIVE`] nonzero.
fn check_weights(weights: &ArrayView2<f32>, n: usize) -> Result<()> {
    if weights.dim().1 != n {
        return Err(Error::invalid("weights", format!("expected shape (T, {n}), got {:?}", weights.dim())));
    }
    for (f, row) in weights.outer_iter().enumerate() {
        let mut sum = 0f64;
        for &v in row.iter() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid("weights", format!("frame {f}: weights must be finite and >= 0, got {v}")));
            }
            sum += v as f64;
        }
        if row.iter().filter(|&&v| v > 0.0).count() > MAX_ACTIVE {
            return Err(Error::invalid("weights", format!("frame {f}: at most {MAX_ACTIVE} nonzero weights")));
        }
        if (sum - 1.0).abs() > 1e-4 {
            return Err(Error::invalid("weights", format!("frame {f}: weights must sum to 1, got {sum}")));
        }
    }
    Ok(())
}

/// The nonzero weights of one frame, in viseme order.
fn active(row: ndarray::ArrayView1<f32>) -> Vec<(usize, f32)> {
    row.iter().enumerate().filter(|(_, &w)| w > 0.0).map(|(i, &w)| (i, w)).collect()
}

/// The `C` values of pixel `i` (its first index in `src`).
#[inline(always)]
fn tap<const C: usize>(src: &[f32], i: usize) -> &[f32; C] {
    <&[f32; C]>::try_from(&src[i..i + C]).expect("C values")
}

/// Bilinear sample of `src` (H, W, C, standard layout) at (sx, sy), replicated border, NaN
/// neighbours left out and the weights renormalised (NaN below [`MIN_WEIGHT`]). Returns
/// whether every value is a number.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn sample<const C: usize>(src: &[f32], h: usize, w: usize, sx: f32, sy: f32, edge: f32, out: &mut [f32; C]) -> bool {
    sample_taps(|i| *tap::<C>(src, i * C), h, w, sx, sy, edge, out)
}

/// [`sample`] over any storage: `tap_at(i)` gives the `C` values of pixel `i` (row-major
/// index in an (H, W) plane). The half-library kernel reads float16 through it.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn sample_taps<const C: usize, T: Fn(usize) -> [f32; C]>(tap_at: T, h: usize, w: usize, sx: f32, sy: f32, edge: f32, out: &mut [f32; C]) -> bool {
    let sx = sx.clamp(0.0, (w - 1) as f32);
    let sy = sy.clamp(0.0, (h - 1) as f32);
    let x0 = (sx as usize).min(w.saturating_sub(2));
    let y0 = (sy as usize).min(h.saturating_sub(2));
    let ax = sx - x0 as f32;
    let ay = sy - y0 as f32;
    let x1 = (x0 + 1).min(w - 1);
    let y1 = (y0 + 1).min(h - 1);
    let (t00, t01) = (tap_at(y0 * w + x0), tap_at(y0 * w + x1));
    let (t10, t11) = (tap_at(y1 * w + x0), tap_at(y1 * w + x1));
    if edge.is_finite() {
        // NaN taps are left out of the range (min/max ignore NaN); the NaN rule below holds.
        let lo = t00[0].min(t01[0]).min(t10[0]).min(t11[0]);
        let hi = t00[0].max(t01[0]).max(t10[0]).max(t11[0]);
        if hi - lo > edge {
            let near = if ay < 0.5 { if ax < 0.5 { t00 } else { t01 } } else if ax < 0.5 { t10 } else { t11 };
            *out = near;
            return !out.iter().any(|v| v.is_nan());
        }
    }
    let (w00, w01, w10, w11) = ((1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay);
    let mut clean = true;
    for k in 0..C {
        let v = w00 * t00[k] + w01 * t01[k] + w10 * t10[k] + w11 * t11[k];
        clean &= !v.is_nan();
        out[k] = v;
    }
    if clean {
        return true;
    }
    let taps = [(t00, w00), (t01, w01), (t10, w10), (t11, w11)];
    let mut all = true;
    for k in 0..C {
        let mut acc = 0f32;
        let mut wsum = 0f32;
        for &(t, wt) in &taps {
            if wt > 0.0 && !t[k].is_nan() {
                acc += wt * t[k];
                wsum += wt;
            }
        }
        out[k] = if wsum >= 1.0 - 1e-6 {
            acc
        } else if wsum >= MIN_WEIGHT {
            acc / wsum
        } else {
            all = false;
            f32::NAN
        };
    }
    all
}

/// The occlusion rule's choice where the moved visemes show different surfaces: the most
/// weighted viseme (the frame's interpolation position is nearest it, so its surface is the
/// one that shows; a region without correspondence stays as in one viseme, as the dark
/// region of the paper's Fig. 5 does), and among equally weighted ones the front surface,
/// the largest displacement (it hides the other; the first of equals in viseme order), so
/// the choice does not depend on the order of the visemes. `is_top`: the candidate has the
/// frame's largest weight; returns whether its displacement `d` replaces the choice so far
/// `best_d` (NaN: none yet).
#[inline(always)]
fn occluder(is_top: bool, d: f32, best_d: f32) -> bool {
    is_top && (best_d.is_nan() || d > best_d)
}

/// What every pixel of one output frame reads: the library and the frame's weights.
#[derive(Clone, Copy)]
struct Frame<'a> {
    /// The maps (N, H, W, C) and fields (N, H, W, 2), standard layout.
    src: &'a [f32],
    fl: &'a [f32],
    h: usize,
    w: usize,
    /// The nonzero weights (viseme, weight), at most [`MAX_ACTIVE`].
    act: &'a [(usize, f32)],
    warping: bool,
    blend: Blend,
    /// The occlusion rule applies (finite, more than one viseme).
    layered: bool,
    /// The visemes of the largest weight (bit n: `act[n]`), the candidates of [`occluder`].
    tops: u64,
}

impl<'a> Frame<'a> {
    fn new(src: &'a [f32], fl: &'a [f32], h: usize, w: usize, act: &'a [(usize, f32)], warping: bool, blend: Blend) -> Self {
        let act = &act[..act.len().min(MAX_ACTIVE)];
        let most = act.iter().fold(0f32, |m, &(_, wt)| m.max(wt));
        let tops = act.iter().enumerate().filter(|(_, &(_, wt))| wt == most).fold(0u64, |b, (n, _)| b | 1 << n);
        Frame { src, fl, h, w, act, warping, blend, layered: blend.occlusion.is_finite() && act.len() > 1, tops }
    }

    #[inline(always)]
    fn is_top(&self, n: usize) -> bool {
        self.tops >> n & 1 != 0
    }
}

/// Pixel (x, y) of a frame, `C` channels, into `d`, and its field F^t into `fd`: the
/// reference path, taken for every pixel the SIMD path does not finish.
#[inline(always)]
fn pixel_kernel<const C: usize>(fr: &Frame, x: usize, y: usize, d: &mut [f32; C], fd: &mut [f32; 2]) {
    let (h, w, src, fl, act, blend) = (fr.h, fr.w, fr.src, fr.fl, fr.act, fr.blend);
    let plane = h * w;
    let p = y * w + x;
    let field = |i: usize| <&[f32; 2]>::try_from(&fl[(i * plane + p) * 2..(i * plane + p) * 2 + 2]).expect("2 values");
    let (mut ftx, mut fty) = (0f32, 0f32);
    for &(i, wt) in act {
        let f = field(i);
        ftx += wt * f[0];
        fty += wt * f[1];
    }
    *fd = [ftx, fty];
    let mut v = [0f32; C];
    let mut best = [f32::NAN; C];
    let mut acc = [0f32; C];
    let mut wclean = 0f32;
    let mut dirty = false;
    let mut wsum = [0f32; C];
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for (n, &(i, wt)) in act.iter().enumerate() {
        let img = &src[i * plane * C..(i + 1) * plane * C];
        let f = field(i);
        let (dx, dy) = (f[0] - ftx, f[1] - fty);
        let clean = if !fr.warping || (dx == 0.0 && dy == 0.0) {
            v = *tap::<C>(img, p * C);
            !v.iter().any(|a| a.is_nan())
        } else if dx.is_finite() && dy.is_finite() {
            sample::<C>(img, h, w, x as f32 - dx, y as f32 - dy, blend.edge, &mut v)
        } else {
            v = [f32::NAN; C];
            false
        };
        if fr.layered {
            lo = lo.min(v[0]);
            hi = hi.max(v[0]);
            if occluder(fr.is_top(n), v[0], best[0]) {
                best = v;
            }
        }
        if clean && !dirty {
            for k in 0..C {
                acc[k] += wt * v[k];
            }
            wclean += wt;
        } else {
            if !dirty {
                dirty = true;
                wsum = [wclean; C];
            }
            for k in 0..C {
                if !v[k].is_nan() {
                    acc[k] += wt * v[k];
                    wsum[k] += wt;
                }
            }
        }
    }
    if fr.layered && hi - lo > blend.occlusion && !best[0].is_nan() {
        *d = best;
        return;
    }
    if !dirty {
        wsum = [wclean; C];
    }
    for k in 0..C {
        d[k] = if wsum[k] >= 1.0 - 1e-6 {
            acc[k]
        } else if wsum[k] > 0.0 {
            acc[k] / wsum[k]
        } else {
            f32::NAN
        };
    }
}

/// Output pixels `range` of row `y` through [`pixel_kernel`].
#[inline(always)]
fn pixels<const C: usize>(fr: &Frame, y: usize, range: std::ops::Range<usize>, row: &mut [f32], frow: &mut [f32]) {
    for x in range {
        let d = <&mut [f32; C]>::try_from(&mut row[x * C..(x + 1) * C]).expect("C values");
        let fd = <&mut [f32; 2]>::try_from(&mut frow[x * 2..x * 2 + 2]).expect("2 values");
        pixel_kernel::<C>(fr, x, y, d, fd);
    }
}

/// One output row of a frame (backward warp or none), `C` channels.
#[inline(always)]
fn row_kernel<const C: usize>(fr: &Frame, y: usize, row: &mut [f32], frow: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if simd::usable(fr) {
        // SAFETY: `usable` checked AVX2, H, W >= 2 and the index range; C <= 8 lanes.
        unsafe { simd::row::<C>(fr, y, row, frow) };
        return;
    }
    pixels::<C>(fr, y, 0..fr.w, row, frow);
}

#[cfg(target_arch = "x86_64")]
mod simd {
    //! The synthesis row with AVX2, for up to 8 channels: each field, F^t and the sampling
    //! positions, weights and tap offsets of eight pixels at once; then each tap of a pixel
    //! as one f32x8 (its C channels; no gathers), blended in f32x8. The same operations in
    //! the same order as [`super::pixel_kernel`] (no fused multiply-add), so the same bits.
    //! A pixel with anything unusual (NaN about, a non-finite field, the occlusion rule
    //! choosing a viseme, an edge tap holding NaN) is redone by [`super::pixel_kernel`].
    use std::arch::x86_64::*;

    use super::Frame;

    /// Eight lanes on a 32-byte boundary (stored with aligned stores).
    #[repr(C, align(32))]
    struct Lanes<T>([T; 8]);

    // `_mm256_loadu_ps` / `_mm256_storeu_ps` are copies that, with debug assertions (the dev
    // profile), carry overlap checks and a trip through the stack: `lddqu` and masked stores
    // are single instructions in every profile.
    macro_rules! load8 {
        ($p:expr) => {
            _mm256_castsi256_ps(_mm256_lddqu_si256($p as *const __m256i))
        };
    }

    pub fn usable(fr: &Frame) -> bool {
        let total = fr.src.len().max(fr.fl.len());
        fr.h >= 2 && fr.w >= 2 && total < i32::MAX as usize - 64 && std::is_x86_feature_detected!("avx2")
    }

    /// The bilinear taps of eight lanes sampling at (sx, sy) of a W x H plane, as
    /// [`super::sample_taps`] makes them: the positions clamped to the plane (f32::clamp, to
    /// the sign of zero: maxps returns its second operand on ties; a NaN position becomes the
    /// far edge, a valid index), tap 00 at (x0, y0) with x0 <= W - 2 and y0 <= H - 2, the
    /// fractions (ax, ay) and the weights of taps 00, 01, 10, 11.
    pub(crate) struct Bilinear8 {
        pub x0: __m256i,
        pub y0: __m256i,
        pub ax: __m256,
        pub ay: __m256,
        pub w: [__m256; 4],
    }

    /// [`Bilinear8`] at (sx, sy) in a `w` x `h` plane (both >= 2).
    #[inline(always)]
    pub(crate) unsafe fn bilinear8(sx: __m256, sy: __m256, w: usize, h: usize) -> Bilinear8 {
        let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
        let sx = _mm256_max_ps(zero, _mm256_min_ps(sx, _mm256_set1_ps((w - 1) as f32)));
        let sy = _mm256_max_ps(zero, _mm256_min_ps(sy, _mm256_set1_ps((h - 1) as f32)));
        let x0 = _mm256_min_epi32(_mm256_cvttps_epi32(sx), _mm256_set1_epi32(w as i32 - 2));
        let y0 = _mm256_min_epi32(_mm256_cvttps_epi32(sy), _mm256_set1_epi32(h as i32 - 2));
        let ax = _mm256_sub_ps(sx, _mm256_cvtepi32_ps(x0));
        let ay = _mm256_sub_ps(sy, _mm256_cvtepi32_ps(y0));
        let (bx, by) = (_mm256_sub_ps(one, ax), _mm256_sub_ps(one, ay));
        Bilinear8 { x0, y0, ax, ay, w: [_mm256_mul_ps(bx, by), _mm256_mul_ps(ax, by), _mm256_mul_ps(bx, ay), _mm256_mul_ps(ax, ay)] }
    }

    /// Deinterleaves 16 floats (x0 y0 x1 y1 ...) into (x0..x7, y0..y7).
    #[inline(always)]
    pub(crate) unsafe fn split(a: __m256, b: __m256) -> (__m256, __m256) {
        let xs = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
        let ys = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
        (
            _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(xs))),
            _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(ys))),
        )
    }

    /// # Safety
    /// AVX2 available, `1 <= C <= 8`, `fr.h, fr.w >= 2`, the maps and fields shorter than
    /// `i32::MAX - 64` values; `row` is row `y` (W C values), `frow` its field (2 W).
    #[target_feature(enable = "avx2")]
    pub unsafe fn row<const C: usize>(fr: &Frame, y: usize, row: &mut [f32], frow: &mut [f32]) {
        let (h, w) = (fr.h, fr.w);
        let plane = h * w;
        let len = fr.src.len();
        let lane_mask = (1i32 << C) - 1;
        let lanes = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
        let zero = _mm256_setzero_ps();
        let yv = _mm256_set1_ps(y as f32);
        let stride_v = _mm256_set1_epi32((w * C) as i32);
        let cv = _mm256_set1_epi32(C as i32);
        let all = _mm256_set1_epi32(-1);
        // The lanes of one pixel's C channels.
        let channels = _mm256_cmpgt_epi32(cv, _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
        let act = fr.act;
        let edge = fr.blend.edge;
        let edged = edge.is_finite();
        let wclean: f32 = act.iter().fold(0f32, |s, &(_, wt)| s + wt);
        // Weights are finite (checked), so this is the reference path's `!(wsum >= 1 - 1e-6)`.
        let (wc, normalise) = (_mm256_set1_ps(wclean), wclean < 1.0 - 1e-6);
        let src = fr.src.as_ptr();
        let fl = fr.fl.as_ptr();
        let mut x = 0usize;
        while x + 8 <= w {
            let p = y * w + x;
            // F^t of the eight pixels, interleaved as stored.
            let (mut fa, mut fb) = (zero, zero);
            for &(i, wt) in act {
                let f = fl.wrapping_add((i * plane + p) * 2);
                let wv = _mm256_set1_ps(wt);
                fa = _mm256_add_ps(fa, _mm256_mul_ps(wv, load8!(f)));
                fb = _mm256_add_ps(fb, _mm256_mul_ps(wv, load8!(f.wrapping_add(8))));
            }
            _mm256_maskstore_ps(frow.as_mut_ptr().wrapping_add(2 * x), all, fa);
            _mm256_maskstore_ps(frow.as_mut_ptr().wrapping_add(2 * x + 8), all, fb);
            let mut acc = [zero; 8];
            let mut dirty = 0u32;
            let (mut lo, mut hi) = ([f32::INFINITY; 8], [f32::NEG_INFINITY; 8]);
            let (mut best, mut best_d) = ([zero; 8], [f32::NAN; 8]);
            for (n, &(i, wt)) in act.iter().enumerate() {
                let f = fl.wrapping_add((i * plane + p) * 2);
                let (dx, dy) = split(_mm256_sub_ps(load8!(f), fa), _mm256_sub_ps(load8!(f.wrapping_add(8)), fb));
                let base = i * plane * C;
                // Lanes that take their own pixel (no shift), and lanes with a non-finite shift.
                let still = if fr.warping {
                    _mm256_movemask_ps(_mm256_and_ps(_mm256_cmp_ps::<_CMP_EQ_OQ>(dx, zero), _mm256_cmp_ps::<_CMP_EQ_OQ>(dy, zero)))
                } else {
                    0xff
                };
                let mut idx = Lanes([0i32; 8]);
                let (mut w00, mut w01, mut w10, mut w11) = (Lanes([0f32; 8]), Lanes([0f32; 8]), Lanes([0f32; 8]), Lanes([0f32; 8]));
                let (mut axs, mut ays) = (Lanes([0f32; 8]), Lanes([0f32; 8]));
                if still != 0xff {
                    let inf = _mm256_set1_ps(f32::INFINITY);
                    let finite = _mm256_and_ps(
                        _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_andnot_ps(_mm256_set1_ps(-0.0), dx), inf),
                        _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_andnot_ps(_mm256_set1_ps(-0.0), dy), inf),
                    );
                    dirty |= (!(_mm256_movemask_ps(finite) | still) & 0xff) as u32;
                    let t = bilinear8(_mm256_sub_ps(_mm256_add_ps(_mm256_set1_ps(x as f32), lanes), dx), _mm256_sub_ps(yv, dy), w, h);
                    _mm256_store_ps(w00.0.as_mut_ptr(), t.w[0]);
                    _mm256_store_ps(w01.0.as_mut_ptr(), t.w[1]);
                    _mm256_store_ps(w10.0.as_mut_ptr(), t.w[2]);
                    _mm256_store_ps(w11.0.as_mut_ptr(), t.w[3]);
                    _mm256_store_ps(axs.0.as_mut_ptr(), t.ax);
                    _mm256_store_ps(ays.0.as_mut_ptr(), t.ay);
                    let i00 = _mm256_add_epi32(_mm256_mullo_epi32(t.y0, stride_v), _mm256_mullo_epi32(t.x0, cv));
                    _mm256_store_si256(idx.0.as_mut_ptr() as *mut __m256i, i00);
                }
                let wv = _mm256_set1_ps(wt);
                for q in 0..8 {
                    if dirty & (1 << q) != 0 {
                        continue;
                    }
                    let v = if still & (1 << q) != 0 {
                        let at = base + (p + q) * C;
                        if at + 8 > len {
                            dirty |= 1 << q;
                            continue;
                        }
                        load8!(src.wrapping_add(at))
                    } else {
                        let i00 = base + idx.0[q] as usize;
                        if i00 + (w + 1) * C + 8 > len {
                            dirty |= 1 << q;
                            continue;
                        }
                        let t = src.wrapping_add(i00);
                        let (t01, t10, t11) = (t.wrapping_add(C), t.wrapping_add(w * C), t.wrapping_add(w * C + C));
                        let near = if edged {
                            let (d00, d01, d10, d11) = (*t, *t01, *t10, *t11);
                            if (d00 + d01 + d10 + d11).is_nan() {
                                // The scalar rule leaves NaN taps out of the span.
                                dirty |= 1 << q;
                                continue;
                            }
                            // No NaN here, so plain comparisons are f32::max / f32::min.
                            let (mx, mn) = (|a: f32, b: f32| if a > b { a } else { b }, |a: f32, b: f32| if a < b { a } else { b });
                            let span = mx(mx(d00, d01), mx(d10, d11)) - mn(mn(d00, d01), mn(d10, d11));
                            if span > edge {
                                let (ax, ay) = (axs.0[q], ays.0[q]);
                                Some(if ay < 0.5 { if ax < 0.5 { t } else { t01 } } else if ax < 0.5 { t10 } else { t11 })
                            } else {
                                None
                            }
                        } else {
                            None
                        };
                        match near {
                            Some(nt) => load8!(nt),
                            None => _mm256_add_ps(
                                _mm256_add_ps(
                                    _mm256_add_ps(
                                        _mm256_mul_ps(_mm256_set1_ps(w00.0[q]), load8!(t)),
                                        _mm256_mul_ps(_mm256_set1_ps(w01.0[q]), load8!(t01)),
                                    ),
                                    _mm256_mul_ps(_mm256_set1_ps(w10.0[q]), load8!(t10)),
                                ),
                                _mm256_mul_ps(_mm256_set1_ps(w11.0[q]), load8!(t11)),
                            ),
                        }
                    };
                    if _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(v, v)) & lane_mask != 0 {
                        dirty |= 1 << q;
                        continue;
                    }
                    acc[q] = _mm256_add_ps(acc[q], _mm256_mul_ps(wv, v));
                    if fr.layered {
                        let v0 = _mm256_cvtss_f32(v);
                        lo[q] = lo[q].min(v0);
                        hi[q] = hi[q].max(v0);
                        if super::occluder(fr.is_top(n), v0, best_d[q]) {
                            best[q] = v;
                            best_d[q] = v0;
                        }
                    }
                }
            }
            for q in 0..8 {
                if dirty & (1 << q) != 0 {
                    // Redone by the reference path (it writes F^t again, the same).
                    super::pixels::<C>(fr, y, x + q..x + q + 1, row, frow);
                    continue;
                }
                let d = if fr.layered && hi[q] - lo[q] > fr.blend.occlusion {
                    best[q]
                } else if normalise {
                    _mm256_div_ps(acc[q], wc)
                } else {
                    acc[q]
                };
                // Only this pixel's C lanes.
                _mm256_maskstore_ps(row.as_mut_ptr().wrapping_add((x + q) * C), channels, d);
            }
            x += 8;
        }
        super::pixels::<C>(fr, y, x..w, row, frow);
    }
}

/// Largest number of visemes blended in one frame (more weights than this are refused).
pub const MAX_ACTIVE: usize = 32;

/// Largest number of channels of the maps.
pub const MAX_CHANNELS: usize = 8;

/// Synthesises T frames into `out` (T, H, W, C) and `out_flow` (T, H, W, 2, F^t), frame f
/// from the weights `weights[f]` (T, N) over the N visemes of `maps` (N, H, W, C) and
/// `flows` (N, H, W, 2, F_i0 in OpenCV's convention). Rows of all frames are made in
/// parallel; each output value depends only on its inputs, so the result does not depend on
/// the number of threads.
pub fn synthesize_into(
    maps: ArrayView4<f32>,
    flows: ArrayView4<f32>,
    weights: ArrayView2<f32>,
    warp_mode: Warp,
    blend: Blend,
    mut out: ArrayViewMut4<f32>,
    mut out_flow: ArrayViewMut4<f32>,
) -> Result<()> {
    check(&maps, &flows, &weights)?;
    for (name, v) in [("edge", blend.edge), ("occlusion", blend.occlusion)] {
        if v.is_nan() || v <= 0.0 {
            return Err(Error::invalid(name, format!("must be a positive number of mm (or infinite), got {v}")));
        }
    }
    let (_, h, w, c) = maps.dim();
    let t = weights.dim().0;
    if out.dim() != (t, h, w, c) {
        return Err(Error::invalid("out", format!("expected shape {:?}, got {:?}", (t, h, w, c), out.dim())));
    }
    if out_flow.dim() != (t, h, w, 2) {
        return Err(Error::invalid("out_flow", format!("expected shape {:?}, got {:?}", (t, h, w, 2), out_flow.dim())));
    }
    if t == 0 {
        return Ok(());
    }
    let maps = maps.as_standard_layout();
    let flows = flows.as_standard_layout();
    let src = maps.as_slice().expect("standard layout");
    let fl = flows.as_slice().expect("standard layout");
    let frames: Vec<Vec<(usize, f32)>> = weights.outer_iter().map(active).collect();

    if let Warp::Forward { max_gap } = warp_mode {
        return forward_frames(&maps.view(), &flows.view(), &frames, max_gap, blend, out, out_flow);
    }

    let dst = out.as_slice_mut().ok_or_else(|| Error::invalid("out", "must be C-contiguous"))?;
    let dflow = out_flow.as_slice_mut().ok_or_else(|| Error::invalid("out_flow", "must be C-contiguous"))?;
    let warping = warp_mode == Warp::Backward;
    let frame_len = h * w * c;
    dst.par_chunks_mut(frame_len).zip(dflow.par_chunks_mut(h * w * 2)).zip(frames.par_iter()).for_each(
        |((frame, fframe), act)| {
            let fr = Frame::new(src, fl, h, w, act, warping, blend);
            frame.par_chunks_mut(SYNTH_ROWS * w * c).zip(fframe.par_chunks_mut(SYNTH_ROWS * w * 2)).enumerate().for_each(
                |(b, (band, fband))| {
                    for (r, (row, frow)) in band.chunks_mut(w * c).zip(fband.chunks_mut(w * 2)).enumerate() {
                        let y = b * SYNTH_ROWS + r;
                        macro_rules! go {
                            ($($n:literal),*) => {
                                match c {
                                    $($n => row_kernel::<$n>(&fr, y, row, frow),)*
                                    _ => unreachable!("channels checked"),
                                }
                            };
                        }
                        go!(1, 2, 3, 4, 5, 6, 7, 8);
                    }
                },
            );
        },
    );
    Ok(())
}

/// Rows per parallel task of a frame (fixed; every value depends only on its inputs).
const SYNTH_ROWS: usize = 8;

/// The paper's forward warp: each viseme is splatted by F_i - F^t (at its own pixels). The
/// occlusion rule of `blend` applies as in the backward warp (the edge rule does not: the
/// splat has no bilinear taps).
fn forward_frames(
    maps: &ArrayView4<f32>,
    flows: &ArrayView4<f32>,
    frames: &[Vec<(usize, f32)>],
    max_gap: usize,
    blend: Blend,
    mut out: ArrayViewMut4<f32>,
    mut out_flow: ArrayViewMut4<f32>,
) -> Result<()> {
    let (_, h, w, c) = maps.dim();
    let results: Vec<Result<(Array3<f32>, Array3<f32>)>> = frames
        .par_iter()
        .map(|act| {
            let mut ft = Array3::<f32>::zeros((h, w, 2));
            for &(i, wt) in act {
                ft.scaled_add(wt, &flows.index_axis(Axis(0), i));
            }
            let mut acc = Array3::<f32>::zeros((h, w, c));
            let mut wsum = Array3::<f32>::zeros((h, w, c));
            let mut all_moved = Vec::with_capacity(act.len());
            for &(i, wt) in act {
                let shift = &flows.index_axis(Axis(0), i) - &ft;
                let moved = if shift.iter().all(|&v| v == 0.0) {
                    maps.index_axis(Axis(0), i).to_owned()
                } else {
                    warp::forward_warp(maps.index_axis(Axis(0), i), shift.view(), MIN_WEIGHT, max_gap, f32::NAN)?
                };
                ndarray::Zip::from(&mut acc).and(&mut wsum).and(&moved).for_each(|a, s, &v| {
                    if !v.is_nan() {
                        *a += wt * v;
                        *s += wt;
                    }
                });
                all_moved.push(moved);
            }
            let fr = Frame::new(&[], &[], h, w, act, true, blend);
            let mut chosen = vec![None; h * w];
            if fr.layered {
                for (p, choice) in chosen.iter_mut().enumerate() {
                    let (y, x) = (p / w, p % w);
                    let (mut lo, mut hi, mut best, mut best_d) = (f32::INFINITY, f32::NEG_INFINITY, 0usize, f32::NAN);
                    for (n, m) in all_moved.iter().enumerate() {
                        let d = m[[y, x, 0]];
                        lo = lo.min(d);
                        hi = hi.max(d);
                        if occluder(fr.is_top(n), d, best_d) {
                            (best, best_d) = (n, d);
                        }
                    }
                    if hi - lo > blend.occlusion && !best_d.is_nan() {
                        *choice = Some(best);
                    }
                }
            }
            ndarray::Zip::indexed(&mut acc).and(&wsum).for_each(|(y, x, k), a, &s| {
                *a = if let Some(n) = chosen[y * w + x] {
                    all_moved[n][[y, x, k]]
                } else if s >= 1.0 - 1e-6 {
                    *a
                } else if s > 0.0 {
                    *a / s
                } else {
                    f32::NAN
                };
            });
            Ok((acc, ft))
        })
        .collect();
    for (f, r) in results.into_iter().enumerate() {
        let (m, ft) = r?;
        out.slice_mut(s![f, .., .., ..]).assign(&m);
        out_flow.slice_mut(s![f, .., .., ..]).assign(&ft);
    }
    Ok(())
}

/// [`synthesize_into`] into new arrays: (frames (T, H, W, C), fields F^t (T, H, W, 2)).
pub fn synthesize(
    maps: ArrayView4<f32>,
    flows: ArrayView4<f32>,
    weights: ArrayView2<f32>,
    warp_mode: Warp,
    blend: Blend,
) -> Result<(Array4<f32>, Array4<f32>)> {
    check(&maps, &flows, &weights)?;
    let (_, h, w, c) = maps.dim();
    let t = weights.dim().0;
    let mut out = Array4::<f32>::zeros((t, h, w, c));
    let mut out_flow = Array4::<f32>::zeros((t, h, w, 2));
    synthesize_into(maps, flows, weights, warp_mode, blend, out.view_mut(), out_flow.view_mut())?;
    Ok((out, out_flow))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    /// A smooth textured image translated by (sx, sy): I(x - s).
    fn image(h: usize, w: usize, sx: f32, sy: f32) -> Array3<f32> {
        Array3::from_shape_fn((h, w, 2), |(y, x, k)| {
            let (u, v) = (x as f32 - sx, y as f32 - sy);
            if k == 0 {
                (0.31 * u).sin() + (0.23 * v).cos()
            } else {
                0.5 + 0.4 * (0.17 * u + 0.11 * v).sin()
            }
        })
    }

    fn library(shifts: &[(f32, f32)], h: usize, w: usize) -> (Array4<f32>, Array4<f32>) {
        let n = shifts.len();
        let mut maps = Array4::<f32>::zeros((n, h, w, 2));
        let mut flows = Array4::<f32>::zeros((n, h, w, 2));
        for (i, &(sx, sy)) in shifts.iter().enumerate() {
            maps.index_axis_mut(Axis(0), i).assign(&image(h, w, sx, sy));
            flows.slice_mut(s![i, .., .., 0]).fill(-sx);
            flows.slice_mut(s![i, .., .., 1]).fill(-sy);
        }
        (maps, flows)
    }

    #[test]
    fn one_hot_weight_gives_the_viseme_exactly() {
        let (maps, flows) = library(&[(0.0, 0.0), (2.5, -1.0), (-3.0, 2.0)], 20, 24);
        let mut wts = Array2::<f32>::zeros((2, 3));
        wts[[0, 1]] = 1.0;
        wts[[1, 2]] = 1.0;
        for mode in [Warp::Backward, Warp::Forward { max_gap: 2 }, Warp::None] {
            let (out, ft) = synthesize(maps.view(), flows.view(), wts.view(), mode, Blend::default()).unwrap();
            assert_eq!(out.index_axis(Axis(0), 0), maps.index_axis(Axis(0), 1));
            assert_eq!(out.index_axis(Axis(0), 1), maps.index_axis(Axis(0), 2));
            assert_eq!(ft.index_axis(Axis(0), 0), flows.index_axis(Axis(0), 1));
        }
    }

    #[test]
    fn blend_of_translations_is_the_interpolated_translation() {
        let (h, w) = (40, 48);
        let (maps, flows) = library(&[(0.0, 0.0), (3.0, -2.0), (-1.0, 4.0)], h, w);
        let a = 0.3f32;
        let wts = Array2::from_shape_vec((1, 3), vec![0.0, 1.0 - a, a]).unwrap();
        let (out, _) = synthesize(maps.view(), flows.view(), wts.view(), Warp::Backward, Blend::default()).unwrap();
        let expect = image(h, w, (1.0 - a) * 3.0 - a, (1.0 - a) * -2.0 + a * 4.0);
        let mut worst = 0f32;
        for y in 6..h - 6 {
            for x in 6..w - 6 {
                for k in 0..2 {
                    worst = worst.max((out[[0, y, x, k]] - expect[[y, x, k]]).abs());
                }
            }
        }
        // Bilinear interpolation of a smooth image at sub-pixel offsets.
        assert!(worst < 0.02, "worst {worst}");
    }

    #[test]
    fn nan_is_left_out_of_the_blend() {
        let (mut maps, flows) = library(&[(0.0, 0.0), (0.0, 0.0)], 8, 8);
        maps[[0, 3, 3, 0]] = f32::NAN;
        let wts = Array2::from_shape_vec((1, 2), vec![0.5, 0.5]).unwrap();
        let (out, _) = synthesize(maps.view(), flows.view(), wts.view(), Warp::None, Blend::default()).unwrap();
        assert_eq!(out[[0, 3, 3, 0]], maps[[1, 3, 3, 0]]);
        assert!(out[[0, 3, 3, 1]].is_finite());
    }

    #[test]
    fn edge_rule_leaves_no_surface_between_depths() {
        // A depth step (lips at 100 mm, the mouth's inside at 70 mm) moved by half a pixel.
        let (h, w) = (6, 10);
        let mut maps = Array4::<f32>::zeros((2, h, w, 2));
        for y in 0..h {
            for x in 0..w {
                let d = if x < 5 { 100.0 } else { 70.0 };
                maps[[0, y, x, 0]] = d;
                maps[[1, y, x, 0]] = d;
                maps[[0, y, x, 1]] = x as f32;
                maps[[1, y, x, 1]] = x as f32;
            }
        }
        let mut flows = Array4::<f32>::zeros((2, h, w, 2));
        flows.slice_mut(s![1, .., .., 0]).fill(1.0);
        let wts = Array2::from_shape_vec((1, 2), vec![0.5, 0.5]).unwrap();
        let plain = synthesize(maps.view(), flows.view(), wts.view(), Warp::Backward, Blend::default()).unwrap().0;
        let edged = Blend { edge: 5.0, ..Blend::default() };
        let sharp = synthesize(maps.view(), flows.view(), wts.view(), Warp::Backward, edged).unwrap().0;
        // Plain bilinear makes 85 mm at the step: a surface that is not there.
        assert!(plain.iter().step_by(2).any(|&d| (d - 85.0).abs() < 8.0));
        for y in 0..h {
            for x in 0..w {
                let d = sharp[[0, y, x, 0]];
                // Each viseme contributes 100 or 70; their blend is 100, 85 or 70 only where
                // the two visemes (moved by -/+ half a pixel) disagree, never a fraction between.
                assert!([100.0, 85.0, 70.0].iter().any(|&e| (d - e).abs() < 1e-4), "({y}, {x}): {d}");
            }
        }
        let both = Blend { edge: 5.0, occlusion: 10.0 };
        let layered = synthesize(maps.view(), flows.view(), wts.view(), Warp::Backward, both).unwrap().0;
        for &d in layered.iter().step_by(2) {
            assert!((d - 100.0).abs() < 1e-4 || (d - 70.0).abs() < 1e-4, "{d}");
        }
    }

    #[test]
    fn occlusion_rule_takes_the_most_weighted_viseme() {
        let (h, w) = (4, 4);
        let mut maps = Array4::<f32>::zeros((2, h, w, 2));
        maps.slice_mut(s![0, .., .., 0]).fill(100.0);
        maps.slice_mut(s![1, .., .., 0]).fill(100.0);
        maps[[1, 1, 1, 0]] = 70.0;
        maps.slice_mut(s![0, .., .., 1]).fill(0.2);
        maps.slice_mut(s![1, .., .., 1]).fill(0.8);
        let flows = Array4::<f32>::zeros((2, h, w, 2));
        let wts = Array2::from_shape_vec((1, 2), vec![0.4, 0.6]).unwrap();
        let blend = Blend { occlusion: 10.0, ..Blend::default() };
        let out = synthesize(maps.view(), flows.view(), wts.view(), Warp::None, blend).unwrap().0;
        assert_eq!(out[[0, 1, 1, 0]], 70.0);
        assert_eq!(out[[0, 1, 1, 1]], 0.8);
        // Elsewhere the surfaces agree: equation 9's blend.
        assert!((out[[0, 0, 0, 1]] - (0.4 * 0.2 + 0.6 * 0.8)).abs() < 1e-6);
        let fwd = synthesize(maps.view(), flows.view(), wts.view(), Warp::Forward { max_gap: 2 }, blend).unwrap().0;
        assert_eq!(fwd, out);
        let bad = Blend { edge: 0.0, ..Blend::default() };
        assert!(synthesize(maps.view(), flows.view(), wts.view(), Warp::None, bad).is_err());
    }

    #[test]
    fn occlusion_rule_at_equal_weights_takes_the_front_surface_whatever_the_order() {
        // Lips (100 mm) in one viseme, the mouth's inside (70 mm) in the other, at one pixel;
        // weighed alike, the front surface shows, whichever viseme comes first.
        let (h, w) = (4, 4);
        let blend = Blend { occlusion: 10.0, ..Blend::default() };
        let wts = Array2::from_shape_vec((1, 2), vec![0.5, 0.5]).unwrap();
        let flows = Array4::<f32>::zeros((2, h, w, 2));
        for (inside, lips) in [(0usize, 1usize), (1, 0)] {
            let mut maps = Array4::<f32>::zeros((2, h, w, 2));
            maps.slice_mut(s![.., .., .., 0]).fill(100.0);
            maps[[inside, 2, 1, 0]] = 70.0;
            maps.slice_mut(s![inside, .., .., 1]).fill(0.1);
            maps.slice_mut(s![lips, .., .., 1]).fill(0.9);
            for mode in [Warp::None, Warp::Backward, Warp::Forward { max_gap: 2 }] {
                let out = synthesize(maps.view(), flows.view(), wts.view(), mode, blend).unwrap().0;
                assert_eq!((out[[0, 2, 1, 0]], out[[0, 2, 1, 1]]), (100.0, 0.9), "{mode:?} inside {inside}");
                assert!((out[[0, 0, 0, 1]] - 0.5).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn simd_rows_are_bitwise_the_reference_path() {
        // Fields that vary per pixel, a hole of no data, NaN fields, depth steps for the edge
        // rule, frames of one, two and four visemes (some weighed alike), for 1 to 8 channels.
        let (h, w) = (13, 37);
        for c in 1..=MAX_CHANNELS {
            let n = 5;
            let mut maps = Array4::from_shape_fn((n, h, w, c), |(i, y, x, k)| {
                let base = if k == 0 { if (x + 2 * i) % 9 < 3 { 130.0 } else { 100.0 } } else { 0.0 };
                base + ((x * 7 + y * 3 + k * 5 + i) % 17) as f32 * 0.13
            });
            maps[[1, 4, 6, 0]] = f32::NAN;
            maps[[2, 7, 20, c - 1]] = f32::NAN;
            let mut flows = Array4::from_shape_fn((n, h, w, 2), |(i, y, x, k)| {
                if i == 0 { 0.0 } else { ((x * (3 + k) + y * 5 + i * 11) % 13) as f32 * 0.37 - 2.2 }
            });
            flows[[3, 5, 9, 0]] = f32::NAN;
            let wts = Array2::from_shape_vec(
                (6, n),
                vec![
                    0.0, 1.0, 0.0, 0.0, 0.0, 0.3, 0.0, 0.7, 0.0, 0.0, 0.1, 0.2, 0.3, 0.25, 0.15, 0.0, 0.0, 0.0, 0.6, 0.4,
                    0.0, 0.5, 0.0, 0.0, 0.5, 0.25, 0.25, 0.0, 0.25, 0.25, // equal weights: the occlusion rule's ties
                ],
            )
            .unwrap();
            for mode in [Warp::Backward, Warp::None] {
                for blend in [Blend::default(), Blend { edge: 5.0, occlusion: f32::INFINITY }, Blend { edge: 5.0, occlusion: 8.0 }] {
                    let (out, ft) = synthesize(maps.view(), flows.view(), wts.view(), mode, blend).unwrap();
                    let (src, fl) = (maps.as_slice().unwrap(), flows.as_slice().unwrap());
                    for (f, wrow) in wts.outer_iter().enumerate() {
                        let act = active(wrow);
                        let fr = Frame::new(src, fl, h, w, &act, mode == Warp::Backward, blend);
                        for y in 0..h {
                            let mut row = vec![0f32; w * c];
                            let mut frow = vec![0f32; w * 2];
                            macro_rules! go {
                                ($($k:literal),*) => { match c { $($k => pixels::<$k>(&fr, y, 0..w, &mut row, &mut frow),)* _ => unreachable!() } };
                            }
                            go!(1, 2, 3, 4, 5, 6, 7, 8);
                            let got = out.slice(s![f, y, .., ..]);
                            let same = got.iter().zip(&row).all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
                            assert!(same, "c {c} {mode:?} {blend:?} frame {f} row {y}");
                            assert!(ft.slice(s![f, y, .., ..]).iter().zip(&frow).all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())));
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn bad_input_is_refused() {
        let (maps, flows) = library(&[(0.0, 0.0), (1.0, 0.0)], 8, 8);
        let bad = Array2::from_shape_vec((1, 2), vec![0.5, 0.6]).unwrap();
        assert!(synthesize(maps.view(), flows.view(), bad.view(), Warp::Backward, Blend::default()).is_err());
        let neg = Array2::from_shape_vec((1, 2), vec![1.5, -0.5]).unwrap();
        assert!(synthesize(maps.view(), flows.view(), neg.view(), Warp::Backward, Blend::default()).is_err());
        let wrong = Array2::from_shape_vec((1, 3), vec![1.0, 0.0, 0.0]).unwrap();
        assert!(synthesize(maps.view(), flows.view(), wrong.view(), Warp::Backward, Blend::default()).is_err());
        let f3 = Array4::<f32>::zeros((2, 8, 7, 2));
        let ok = Array2::from_shape_vec((1, 2), vec![1.0, 0.0]).unwrap();
        assert!(synthesize(maps.view(), f3.view(), ok.view(), Warp::Backward, Blend::default()).is_err());
    }
}
