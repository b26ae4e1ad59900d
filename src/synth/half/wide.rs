//! Eight pixels of a warped frame with AVX-512 (F, BW, VL, DQ) and no gathers.
//!
//! The fields are smooth, so the bilinear taps of eight neighbouring output pixels lie in a
//! short stretch of at most two library rows (three where the block crosses a row of the
//! fields' integer parts). Those rows are loaded whole, 16 pixels from a window start near
//! the block's first tap, and each lane's taps are picked out of them with two-source
//! permutes: `vpermt2ps` for D, and for the four float16 channels (stored per pixel, W R G B)
//! `vpermt2w`, which also transposes them into channel order, so a tap's four channels of
//! the eight pixels are two f32x16 of (channel, pixel): [W | R] and [G | B]. A block whose taps
//! do not fit (fields that change by more than a few pixels within eight pixels) or whose
//! fields are not finite is left to the AVX2 block (which hands its own unusual lanes to
//! the reference path): nothing is written then. Missing data is done here, by the
//! reference's rules for every lane: a captured library's no-data region (D and texture
//! NaN, W 0), its edges (taps with and without data: the NaN rule of `sample_taps`, each
//! channel from its taps with data, renormalised) and a surface seen in some visemes only
//! (each channel blended over the visemes whose sample has data).
//!
//! The arithmetic is [`super::pixel`]'s, operation for operation and in the same order, so a
//! block done here has the reference path's bits (tested against it).

use std::arch::x86_64::*;

use super::simd::{field_blend, load_ph8, split};
use crate::synth::simd::{bilinear8, Bilinear8};
use super::{Frame, RestElem, REST};

/// Whether the frame may take these blocks: the AVX-512 subsets used here, and rows of at
/// least one window.
pub fn usable(fr: &Frame) -> bool {
    fr.warping
        && fr.w >= WINDOW
        && std::is_x86_feature_detected!("avx512f")
        && std::is_x86_feature_detected!("avx512bw")
        && std::is_x86_feature_detected!("avx512vl")
        && std::is_x86_feature_detected!("avx512dq")
}

/// Pixels of a row loaded for one block.
const WINDOW: usize = 16;

/// The lanes whose bits are set in `m`, for the (channel, pixel) layout of 16 f32 lanes.
#[inline(always)]
fn pairs(m: __mmask8) -> __mmask16 {
    m as u16 | (m as u16) << 8
}

/// Word masks of (channel, pixel) for four channels of eight pixels.
#[inline(always)]
fn words(m: __mmask8) -> __mmask32 {
    (m as u32).wrapping_mul(0x0101_0101)
}

/// Non-finite lanes (NaN, +inf, -inf) of eight f32.
#[inline(always)]
unsafe fn bad8(v: __m256) -> __mmask8 {
    _mm256_fpclass_ps_mask::<0x99>(v)
}

/// NaN lanes of sixteen f32.
#[inline(always)]
unsafe fn nan16(v: __m512) -> __mmask16 {
    _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v)
}

/// The pixels of (channel, pixel) lanes: pixel p where lane p or 8 + p is set.
#[inline(always)]
fn pixel_lanes(m: __mmask16) -> __mmask8 {
    m as u8 | (m >> 8) as u8
}

/// Word indices that transpose eight pixels' four channels (pixel-major) into channel-major:
/// output word c * 8 + p is input word p * 4 + c.
const TO_CHANNELS: [i16; 32] = {
    let mut idx = [0i16; 32];
    let mut j = 0;
    while j < 32 {
        idx[j] = ((j % 8) * 4 + j / 8) as i16;
        j += 1;
    }
    idx
};

/// The four channels of eight pixels, channel-major float16 words, as f32 ([W | R], [G | B]).
#[inline(always)]
unsafe fn widen(v: __m512i) -> (__m512, __m512) {
    (_mm512_cvtph_ps(_mm512_castsi512_si256(v)), _mm512_cvtph_ps(_mm512_extracti64x4_epi64::<1>(v)))
}

/// `((w00 t00 + w01 t01) + w10 t10) + w11 t11`, [`super::super::sample_taps`]'s order.
#[inline(always)]
unsafe fn bilinear16(w: &[__m512; 4], t: &[__m512; 4]) -> __m512 {
    let s = _mm512_add_ps(_mm512_mul_ps(w[0], t[0]), _mm512_mul_ps(w[1], t[1]));
    let s = _mm512_add_ps(s, _mm512_mul_ps(w[2], t[2]));
    _mm512_add_ps(s, _mm512_mul_ps(w[3], t[3]))
}

/// Blocks made here and blocks left to the AVX2 rows, counted for the tests (which check
/// that both happen).
#[cfg(test)]
pub static BLOCKS: [std::sync::atomic::AtomicUsize; 2] = [std::sync::atomic::AtomicUsize::new(0), std::sync::atomic::AtomicUsize::new(0)];

/// The NaN rule of [`super::super::sample_taps`]: the taps of weight 0 or without data
/// (NaN) left out, the weights renormalised (NaN below [`crate::synth::MIN_WEIGHT`]).
#[inline(always)]
unsafe fn renormalised(w: &[__m512; 4], t: &[__m512; 4]) -> __m512 {
    let zero = _mm512_setzero_ps();
    let (mut s, mut ws) = (zero, zero);
    for k in 0..4 {
        let m = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(w[k], zero) & _mm512_cmp_ps_mask::<_CMP_ORD_Q>(t[k], t[k]);
        s = _mm512_mask_add_ps(s, m, s, _mm512_mul_ps(w[k], t[k]));
        ws = _mm512_mask_add_ps(ws, m, ws, w[k]);
    }
    let r = _mm512_mask_div_ps(_mm512_set1_ps(f32::NAN), _mm512_cmp_ps_mask::<_CMP_GE_OQ>(ws, _mm512_set1_ps(crate::synth::MIN_WEIGHT)), s, ws);
    _mm512_mask_mov_ps(r, _mm512_cmp_ps_mask::<_CMP_GE_OQ>(ws, _mm512_set1_ps(1.0 - 1e-6)), s)
}

/// [`renormalised`] for the eight lanes of D.
#[inline(always)]
unsafe fn renormalised8(w: &[__m256; 4], t: &[__m256; 4]) -> __m256 {
    let zero = _mm256_setzero_ps();
    let (mut s, mut ws) = (zero, zero);
    for k in 0..4 {
        let m = _mm256_cmp_ps_mask::<_CMP_GT_OQ>(w[k], zero) & _mm256_cmp_ps_mask::<_CMP_ORD_Q>(t[k], t[k]);
        s = _mm256_mask_add_ps(s, m, s, _mm256_mul_ps(w[k], t[k]));
        ws = _mm256_mask_add_ps(ws, m, ws, w[k]);
    }
    let r = _mm256_mask_div_ps(_mm256_set1_ps(f32::NAN), _mm256_cmp_ps_mask::<_CMP_GE_OQ>(ws, _mm256_set1_ps(crate::synth::MIN_WEIGHT)), s, ws);
    _mm256_mask_mov_ps(r, _mm256_cmp_ps_mask::<_CMP_GE_OQ>(ws, _mm256_set1_ps(1.0 - 1e-6)), s)
}

/// [`blended`] for the eight lanes of D.
#[inline(always)]
unsafe fn blended8(acc: __m256, ws: __m256) -> __m256 {
    let r = _mm256_mask_div_ps(_mm256_set1_ps(f32::NAN), _mm256_cmp_ps_mask::<_CMP_GT_OQ>(ws, _mm256_setzero_ps()), acc, ws);
    _mm256_mask_mov_ps(r, _mm256_cmp_ps_mask::<_CMP_GE_OQ>(ws, _mm256_set1_ps(1.0 - 1e-6)), acc)
}

/// The blend's rule per channel (that of [`super::pixel`]): the weighted sum over the
/// visemes whose sample has data, renormalised by their weights `ws` unless they sum to 1;
/// NaN where none has data.
#[inline(always)]
unsafe fn blended(acc: __m512, ws: __m512) -> __m512 {
    let r = _mm512_mask_div_ps(_mm512_set1_ps(f32::NAN), _mm512_cmp_ps_mask::<_CMP_GT_OQ>(ws, _mm512_setzero_ps()), acc, ws);
    _mm512_mask_mov_ps(r, _mm512_cmp_ps_mask::<_CMP_GE_OQ>(ws, _mm512_set1_ps(1.0 - 1e-6)), acc)
}

/// Output pixels x..x + 8 of row `y`, if this block can make them (else nothing is written
/// and false is returned).
///
/// # Safety
/// AVX-512 F, BW, VL, DQ, AVX2 and F16C available; [`usable`] and the AVX2 rows' `usable`
/// hold for `fr`; x + 8 <= W; `drow`, `rrow`, `frow` are row `y` as in `super::simd::row`.
#[inline(always)]
pub unsafe fn block<T: RestElem, const K: usize>(fr: &Frame, y: usize, x: usize, drow: &mut [f32], rrow: &mut [T], frow: Option<&mut [f32]>) -> bool {
    let made = make::<T, K>(fr, y, x, drow, rrow, frow);
    #[cfg(test)]
    BLOCKS[!made as usize].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    made
}

#[inline(always)]
unsafe fn make<T: RestElem, const K: usize>(
    fr: &Frame,
    y: usize,
    x: usize,
    drow: &mut [f32],
    rrow: &mut [T],
    frow: Option<&mut [f32]>,
) -> bool {
    let (h, w) = (fr.h, fr.w);
    let plane = h * w;
    let p = y * w + x;
    let act = if K > 0 { &fr.act[..K] } else { fr.act };
    let (depth, rest, fl) = (fr.depth.as_ptr(), fr.rest.as_ptr(), fr.fl.as_ptr());
    let (zero, half) = (_mm256_setzero_ps(), _mm256_set1_ps(0.5));
    let xs = _mm256_add_ps(_mm256_set1_ps(x as f32), _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0));
    let yv = _mm256_set1_ps(y as f32);
    let onei = _mm256_set1_epi32(1);
    let edge = fr.blend.edge;
    let edgev = _mm256_set1_ps(edge);
    let chan = _mm512_set_epi64(
        0x0003_0003_0003_0003,
        0x0003_0003_0003_0003,
        0x0002_0002_0002_0002,
        0x0002_0002_0002_0002,
        0x0001_0001_0001_0001,
        0x0001_0001_0001_0001,
        0,
        0,
    );
    let soa = _mm512_loadu_si512(TO_CHANNELS.as_ptr() as *const __m512i);
    let (fa, fb) = field_blend(fl, act, plane, p);
    let mut acc_d = zero;
    let (mut acc_a, mut acc_b) = (_mm512_setzero_ps(), _mm512_setzero_ps());
    // The weights of the samples with data, per channel.
    let mut ws_d = zero;
    let (mut ws_a, mut ws_b) = (_mm512_setzero_ps(), _mm512_setzero_ps());
    let (mut lo, mut hi) = (_mm256_set1_ps(f32::INFINITY), _mm256_set1_ps(f32::NEG_INFINITY));
    let mut best = (_mm256_set1_ps(f32::NAN), _mm512_setzero_ps(), _mm512_setzero_ps());
    macro_rules! viseme {
        ($n:expr, $i:expr, $wt:expr) => {{
            let (n, i, wt): (usize, usize, f32) = ($n, $i, $wt);
            let base = i.wrapping_mul(plane);
            let own = base.wrapping_add(p);
            let f = fl.wrapping_add(own << 1);
            let (dx, dy) = split(_mm256_sub_ps(load_ph8(f), fa), _mm256_sub_ps(load_ph8(f.wrapping_add(8)), fb));
            if bad8(dx) | bad8(dy) != 0 {
                return false;
            }
            let still = _mm256_cmp_ps_mask::<_CMP_EQ_OQ>(dx, zero) & _mm256_cmp_ps_mask::<_CMP_EQ_OQ>(dy, zero);
            // The pixels' own values (the path of a lane whose field is F^t's). Macros rather
            // than closures here and below: a closure is a function of its own, without the
            // caller's target features, and might not be inlined.
            macro_rules! own_values {
                () => {{
                    let d = _mm256_loadu_ps(depth.wrapping_add(own));
                    let (a, b) = widen(_mm512_permutexvar_epi16(soa, _mm512_loadu_si512(rest.wrapping_add(own * REST) as *const __m512i)));
                    (d, a, b)
                }};
            }
            let (d, sa, sb) = if still == 0xff {
                own_values!()
            } else {
                let Bilinear8 { x0, y0, ax, ay, w: wts } = bilinear8(_mm256_sub_ps(xs, dx), _mm256_sub_ps(yv, dy), w, h);
                // The window: 16 pixels from 3 before lane 0's tap, inside the row; every lane's
                // two columns in it.
                let start = (_mm256_cvtsi256_si32(x0) - 3).clamp(0, (w - WINDOW) as i32);
                let col = _mm256_sub_epi32(x0, _mm256_set1_epi32(start));
                if _mm256_cmp_epu32_mask::<_MM_CMPINT_LE>(col, _mm256_set1_epi32(WINDOW as i32 - 2)) != 0xff {
                    return false;
                }
                // The rows: r and r + 1, and r + 2 for the lanes of `down` (whose y0 is r + 1).
                let first = _mm256_cvtsi256_si32(y0);
                let r = first - (_mm256_cmp_epi32_mask::<_MM_CMPINT_LT>(y0, _mm256_set1_epi32(first)) != 0) as i32;
                let dr = _mm256_sub_epi32(y0, _mm256_set1_epi32(r));
                if _mm256_cmp_epu32_mask::<_MM_CMPINT_LE>(dr, onei) != 0xff {
                    return false;
                }
                let down = _mm256_cmp_epi32_mask::<_MM_CMPINT_EQ>(dr, onei);
                let col1 = _mm256_add_epi32(col, onei);
                // Where the window of a row starts in the library.
                macro_rules! at {
                    ($row:expr) => {
                        base.wrapping_add(($row) as usize * w).wrapping_add(start as usize)
                    };
                }
                // D: the taps of one row, (x0, x0 + 1).
                macro_rules! d_row {
                    ($row:expr) => {{
                        let q = depth.wrapping_add(at!($row));
                        let (a, b) = (_mm256_loadu_ps(q), _mm256_loadu_ps(q.wrapping_add(8)));
                        (_mm256_permutex2var_ps(a, col, b), _mm256_permutex2var_ps(a, col1, b))
                    }};
                }
                let (mut d00, mut d01) = d_row!(r);
                let (mut d10, mut d11) = d_row!(r + 1);
                // The float16 channels: word indices of each lane's columns, channel-major.
                let c16 = _mm512_broadcast_i32x4(_mm256_cvtepi32_epi16(col));
                let idx0 = _mm512_add_epi16(_mm512_slli_epi16::<2>(c16), chan);
                let idx1 = _mm512_add_epi16(idx0, _mm512_set1_epi16(REST as i16));
                macro_rules! rest_row {
                    ($row:expr) => {{
                        let q = rest.wrapping_add(at!($row) * REST) as *const __m512i;
                        let (a, b) = (_mm512_loadu_si512(q), _mm512_loadu_si512(q.wrapping_add(1)));
                        (_mm512_permutex2var_epi16(a, idx0, b), _mm512_permutex2var_epi16(a, idx1, b))
                    }};
                }
                let (mut r00, mut r01) = rest_row!(r);
                let (mut r10, mut r11) = rest_row!(r + 1);
                if down != 0 {
                    let (e0, e1) = d_row!(r + 2);
                    d00 = _mm256_mask_blend_ps(down, d00, d10);
                    d01 = _mm256_mask_blend_ps(down, d01, d11);
                    d10 = _mm256_mask_blend_ps(down, d10, e0);
                    d11 = _mm256_mask_blend_ps(down, d11, e1);
                    let (g0, g1) = rest_row!(r + 2);
                    let k = words(down);
                    r00 = _mm512_mask_blend_epi16(k, r00, r10);
                    r01 = _mm512_mask_blend_epi16(k, r01, r11);
                    r10 = _mm512_mask_blend_epi16(k, r10, g0);
                    r11 = _mm512_mask_blend_epi16(k, r11, g1);
                }
                let bil = _mm256_add_ps(
                    _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(wts[0], d00), _mm256_mul_ps(wts[1], d01)), _mm256_mul_ps(wts[2], d10)),
                    _mm256_mul_ps(wts[3], d11),
                );
                let taps = [widen(r00), widen(r01), widen(r10), widen(r11)];
                let ta = [taps[0].0, taps[1].0, taps[2].0, taps[3].0];
                let tb = [taps[0].1, taps[1].1, taps[2].1, taps[3].1];
                let w16 = [_mm512_broadcast_f32x8(wts[0]), _mm512_broadcast_f32x8(wts[1]), _mm512_broadcast_f32x8(wts[2]), _mm512_broadcast_f32x8(wts[3])];
                let (mut sa, mut sb) = (bilinear16(&w16, &ta), bilinear16(&w16, &tb));
                // The NaN rule of `sample_taps`: where any channel's bilinear sample is NaN
                // (a tap without data, or 0 times an infinite one), every channel from its
                // taps with data, renormalised. Infinities need no care anywhere: the same
                // IEEE operations as `pixel`'s, on the same values.
                let nan = (_mm256_cmp_ps_mask::<_CMP_UNORD_Q>(bil, bil) | pixel_lanes(nan16(sa) | nan16(sb))) & !still;
                let dt = [d00, d01, d10, d11];
                let mut d = bil;
                // Lanes with some D taps without data and some with.
                let mut partial = 0;
                if nan != 0 {
                    // Where no D tap has data, D stays NaN (whichever NaN: a sample's NaN D is
                    // left out of the blend and never chosen by the occlusion rule).
                    let no_d = dt.iter().fold(0xff, |m, t| m & _mm256_cmp_ps_mask::<_CMP_UNORD_Q>(*t, *t));
                    let some_d = nan & !no_d;
                    if some_d != 0 {
                        d = _mm256_mask_mov_ps(d, some_d, renormalised8(&wts, &dt));
                        partial = some_d & _mm256_cmp_ps_mask::<_CMP_UNORD_Q>(bil, bil);
                    }
                    sa = _mm512_mask_mov_ps(sa, pairs(nan), renormalised(&w16, &ta));
                    sb = _mm512_mask_mov_ps(sb, pairs(nan), renormalised(&w16, &tb));
                }
                if edge.is_finite() {
                    // The span of the D taps with data (none: -inf, or NaN: not an edge).
                    let (mx, mn) = if partial == 0 {
                        (_mm256_max_ps(_mm256_max_ps(d00, d01), _mm256_max_ps(d10, d11)), _mm256_min_ps(_mm256_min_ps(d00, d01), _mm256_min_ps(d10, d11)))
                    } else {
                        let (ninf, pinf) = (_mm256_set1_ps(f32::NEG_INFINITY), _mm256_set1_ps(f32::INFINITY));
                        let lo = dt.map(|t| _mm256_mask_mov_ps(t, _mm256_cmp_ps_mask::<_CMP_UNORD_Q>(t, t), pinf));
                        let hi = dt.map(|t| _mm256_mask_mov_ps(t, _mm256_cmp_ps_mask::<_CMP_UNORD_Q>(t, t), ninf));
                        (_mm256_max_ps(_mm256_max_ps(hi[0], hi[1]), _mm256_max_ps(hi[2], hi[3])), _mm256_min_ps(_mm256_min_ps(lo[0], lo[1]), _mm256_min_ps(lo[2], lo[3])))
                    };
                    let far = _mm256_cmp_ps_mask::<_CMP_GT_OQ>(_mm256_sub_ps(mx, mn), edgev);
                    if far != 0 {
                        // The nearest tap, every channel (with or without data).
                        let lx = _mm256_cmp_ps_mask::<_CMP_LT_OQ>(ax, half);
                        let ly = _mm256_cmp_ps_mask::<_CMP_LT_OQ>(ay, half);
                        let up = _mm256_mask_blend_ps(lx, d01, d00);
                        let dn = _mm256_mask_blend_ps(lx, d11, d10);
                        d = _mm256_mask_blend_ps(far, d, _mm256_mask_blend_ps(ly, dn, up));
                        let (lx, ly, far) = (pairs(lx), pairs(ly), pairs(far));
                        macro_rules! near {
                            ($t:expr) => {{
                                let t: &[__m512; 4] = $t;
                                let up = _mm512_mask_blend_ps(lx, t[1], t[0]);
                                let dn = _mm512_mask_blend_ps(lx, t[3], t[2]);
                                _mm512_mask_blend_ps(ly, dn, up)
                            }};
                        }
                        sa = _mm512_mask_blend_ps(far, sa, near!(&ta));
                        sb = _mm512_mask_blend_ps(far, sb, near!(&tb));
                    }
                }
                if still != 0 {
                    let (od, oa, ob) = own_values!();
                    d = _mm256_mask_blend_ps(still, d, od);
                    sa = _mm512_mask_blend_ps(pairs(still), sa, oa);
                    sb = _mm512_mask_blend_ps(pairs(still), sb, ob);
                }
                (d, sa, sb)
            };
            // Channels without data (NaN) are left out of the blend, as in `pixel`.
            let wv = _mm256_set1_ps(wt);
            let wz = _mm512_set1_ps(wt);
            let md = _mm256_cmp_ps_mask::<_CMP_ORD_Q>(d, d);
            acc_d = _mm256_mask_add_ps(acc_d, md, acc_d, _mm256_mul_ps(wv, d));
            ws_d = _mm256_mask_add_ps(ws_d, md, ws_d, wv);
            let (ma, mb) = (_mm512_cmp_ps_mask::<_CMP_ORD_Q>(sa, sa), _mm512_cmp_ps_mask::<_CMP_ORD_Q>(sb, sb));
            acc_a = _mm512_mask_add_ps(acc_a, ma, acc_a, _mm512_mul_ps(wz, sa));
            acc_b = _mm512_mask_add_ps(acc_b, mb, acc_b, _mm512_mul_ps(wz, sb));
            ws_a = _mm512_mask_add_ps(ws_a, ma, ws_a, wz);
            ws_b = _mm512_mask_add_ps(ws_b, mb, ws_b, wz);
            if fr.layered {
                // f32::min and max: a NaN D leaves them (minps returns its second operand
                // where either is NaN).
                lo = _mm256_min_ps(d, lo);
                hi = _mm256_max_ps(d, hi);
                if fr.is_top(n) && fr.tops & ((1u64 << n) - 1) == 0 {
                    best = (d, sa, sb);
                } else if fr.is_top(n) {
                    // super::super::occluder per lane.
                    let m = _mm256_cmp_ps_mask::<_CMP_UNORD_Q>(best.0, best.0) | _mm256_cmp_ps_mask::<_CMP_GT_OQ>(d, best.0);
                    best = (
                        _mm256_mask_blend_ps(m, best.0, d),
                        _mm512_mask_blend_ps(pairs(m), best.1, sa),
                        _mm512_mask_blend_ps(pairs(m), best.2, sb),
                    );
                }
            }
        }};
    }
    each_viseme!(K, act, viseme);
    // Where every sample has data, the weights are the frame's (summed in the same order as
    // `pixel` sums them), and this is the division by them unless they sum to 1.
    let mut d = blended8(acc_d, ws_d);
    let (mut sa, mut sb) = (blended(acc_a, ws_a), blended(acc_b, ws_b));
    if fr.layered {
        // super::takes_top per lane.
        let take = _mm256_cmp_ps_mask::<_CMP_GT_OQ>(_mm256_sub_ps(hi, lo), _mm256_set1_ps(fr.blend.occlusion))
            & _mm256_cmp_ps_mask::<_CMP_ORD_Q>(best.0, best.0);
        d = _mm256_mask_blend_ps(take, d, best.0);
        sa = _mm512_mask_blend_ps(pairs(take), sa, best.1);
        sb = _mm512_mask_blend_ps(pairs(take), sb, best.2);
    }
    if fr.confidence {
        // f32::clamp of W (the first eight lanes; maxps returns its second operand on ties
        // and NaN), and 0 where W or D is NaN.
        sa = _mm512_mask_min_ps(sa, 0x00ff, _mm512_set1_ps(1.0), _mm512_max_ps(_mm512_setzero_ps(), sa));
        let none = (nan16(sa) as u8) | _mm256_cmp_ps_mask::<_CMP_UNORD_Q>(d, d);
        sa = _mm512_mask_mov_ps(sa, none as __mmask16, _mm512_setzero_ps());
    }
    _mm256_storeu_ps(drow.as_mut_ptr().wrapping_add(x), d);
    T::store_channels(rrow.as_mut_ptr().wrapping_add(x * REST), sa, sb);
    if let Some(fo) = frow {
        _mm256_storeu_ps(fo.as_mut_ptr().wrapping_add(2 * x), fa);
        _mm256_storeu_ps(fo.as_mut_ptr().wrapping_add(2 * x + 8), fb);
    }
    true
}
