//! Equations 7-9 from a library held in memory mostly as float16, moving fewer bytes.
//!
//! The f32 kernel ([`super::synthesize_into`]) reads 28 bytes a pixel of each viseme (five
//! float32 channels and a float32 field) and writes 28 (five channels and F^t); at 512x512
//! it is limited by memory traffic more than by arithmetic. Here the library is the
//! displacement D as float32 (N, H, W), the other four channels (confidence W and texture R,
//! G, B) as float16 (N, H, W, 4) and the fields F_i0 as float16 (N, H, W, 2): 16 bytes a
//! pixel of a viseme. The frame is written as D float32 (T, H, W) and the four channels as
//! float16 or float32 (T, H, W, 4), and F^t only when asked for: 12 bytes a pixel.
//!
//! Every value is converted to f32 on reading (exactly) and all arithmetic is that of the
//! f32 kernel, in the same order; float16 outputs are rounded to nearest even once, at the
//! end. So the only differences from the f32 kernel fed the same library are the library's
//! own rounding to float16 (W and texture: at most 2^-12 relative; fields: 2^-11 relative,
//! 0.002 px for fields below 8 px, finer than cv2.remap's 1/32 px) and the output rounding.
//!
//! With AVX2 and F16C (detected at run time) eight pixels' fields, positions and weights are
//! computed at once; each pixel's D taps are scalars and its four other channels one f32x4
//! per tap (two taps from one 128-bit load of eight halves). The same operations in the same
//! order as [`pixel`], so the output is bitwise the scalar path's (tested); pixels with
//! anything unusual (NaN about, non-finite fields, edge taps holding NaN) take [`pixel`].
//! NaN is looked for once a block, in the blends (a NaN sample of any viseme makes its
//! lane's blend NaN), and the row is written for the dev profile too: wrapping index
//! arithmetic, stores and float16 conversions that are single instructions (`facesynth
//! synth` and `synthesize(half=True)` run this kernel, writing the four channels as
//! float16). Frames of one and of two visemes (at a viseme, between two: nearly all) have
//! their own copies of the row with the viseme loop unrolled (fewer spills). A pixel whose D
//! has no data in every viseme (a captured library's no-data regions: D and texture NaN, W
//! 0; or texture kept) is finished by the SIMD row too, by [`pixel`]'s rules (every D tap
//! NaN sends the sample through the NaN rule of `sample_taps`: weights of taps with data,
//! renormalised; values without data are left out of the blend, with per-value weights);
//! only the regions' edges, where some taps have D, go there.
//!
//! With AVX-512 (F, BW, VL, DQ) a warped row first offers each block of eight pixels to
//! [`wide::block`], which reads the taps without gathers (each lane's taps picked out of
//! whole 16-pixel row windows by two-source permutes, the four float16 channels transposed
//! into channel order by the same permute) and takes every block whose taps fit in those
//! windows and whose fields are finite, missing data included (by the reference's rules, so
//! a captured library's no-data regions stay in SIMD); the others go on to the AVX2 block.
//! Same bits again. [`Simd`] caps the level, for the tests and the benchmark.
//!
//! With `confidence`, channel 1 (the first float16 channel) is made what a frame stores: 0
//! where it or D is NaN, else clamped to [0, 1].

use half::f16;
use ndarray::{ArrayView2, ArrayView3, ArrayView4, ArrayViewMut3, ArrayViewMut4};
use rayon::prelude::*;

use super::{active, check_weights, Blend, MAX_ACTIVE, SYNTH_ROWS};
use crate::error::{Error, Result};

/// Channels of the float16 part of a pixel (confidence and texture).
pub const REST: usize = 4;

/// A viseme library in memory: D float32 (N, H, W), W and texture float16 (N, H, W, 4),
/// the fields F_i0 float16 (N, H, W, 2, OpenCV's convention).
#[derive(Clone, Copy)]
pub struct HalfLibrary<'a> {
    pub depth: ArrayView3<'a, f32>,
    pub rest: ArrayView4<'a, f16>,
    pub flows: ArrayView4<'a, f16>,
}

/// Where the four float16 channels of the frames go: (T, H, W, 4) as float16 or float32.
pub enum RestOut<'a> {
    Half(ArrayViewMut4<'a, f16>),
    Single(ArrayViewMut4<'a, f32>),
}

/// An output element of the four channels.
pub trait RestElem: Copy + Send + Sync {
    fn from_f32(v: f32) -> Self;
    /// Stores eight lanes at `p`.
    ///
    /// # Safety
    /// AVX2 and F16C available; `p` valid for eight elements.
    #[cfg(target_arch = "x86_64")]
    unsafe fn store8(p: *mut Self, v: std::arch::x86_64::__m256);
    /// Stores eight pixels' four channels at `p` (pixel-major, 32 elements) from their
    /// channel-major f32 lanes: `wr` = [W of pixels 0-7 | R of 0-7], `gb` = [G | B].
    ///
    /// # Safety
    /// AVX-512 F and BW available; `p` valid for 32 elements.
    #[cfg(target_arch = "x86_64")]
    unsafe fn store_channels(p: *mut Self, wr: std::arch::x86_64::__m512, gb: std::arch::x86_64::__m512);
}

/// Indices that interleave channel-major lanes (c * 8 + p, c < 4, p < 8) into pixel-major
/// ones (p * 4 + c), for the N / 4 pixels from `from`, channels 2 and 3 taken from index
/// `second` on (the second source of a two-source permute, or the same register's upper half).
/// (Tables made at compile time, so no block builds them.)
#[cfg(target_arch = "x86_64")]
const fn pixel_major<const N: usize>(from: usize, second: usize) -> [i32; N] {
    let mut idx = [0i32; N];
    let mut e = 0;
    while e < N {
        let (p, c) = (from + e / REST, e % REST);
        idx[e] = (if c < 2 { c * 8 + p } else { second + (c - 2) * 8 + p }) as i32;
        e += 1;
    }
    idx
}

/// [`pixel_major`] of eight pixels as 16-bit indices (for the float16 words).
#[cfg(target_arch = "x86_64")]
const PIXEL_MAJOR_WORDS: [i16; 32] = {
    let wide = pixel_major::<32>(0, 16);
    let mut idx = [0i16; 32];
    let mut e = 0;
    while e < 32 {
        idx[e] = wide[e] as i16;
        e += 1;
    }
    idx
};

impl RestElem for f32 {
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        v
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store8(p: *mut Self, v: std::arch::x86_64::__m256) {
        use std::arch::x86_64::*;
        _mm256_maskstore_ps(p, _mm256_set1_epi32(-1), v);
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store_channels(p: *mut Self, wr: std::arch::x86_64::__m512, gb: std::arch::x86_64::__m512) {
        use std::arch::x86_64::*;
        const FIRST: [i32; 16] = pixel_major::<16>(0, 16);
        const SECOND: [i32; 16] = pixel_major::<16>(4, 16);
        let (first, second) = (FIRST, SECOND);
        let (first, second) = (_mm512_loadu_si512(first.as_ptr() as *const __m512i), _mm512_loadu_si512(second.as_ptr() as *const __m512i));
        _mm512_storeu_ps(p, _mm512_permutex2var_ps(wr, first, gb));
        _mm512_storeu_ps(p.wrapping_add(16), _mm512_permutex2var_ps(wr, second, gb));
    }
}

impl RestElem for f16 {
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        f16::from_f32(v)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store8(p: *mut Self, v: std::arch::x86_64::__m256) {
        use std::arch::x86_64::*;
        // A masked store is one instruction in every profile (`_mm_storeu_si128` is a copy
        // with overlap checks in the dev profile).
        _mm_maskstore_epi32(p as *mut i32, _mm_set1_epi32(-1), _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(v));
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store_channels(p: *mut Self, wr: std::arch::x86_64::__m512, gb: std::arch::x86_64::__m512) {
        use std::arch::x86_64::*;
        // Rounded as `store8` rounds; then the words interleaved (the second source of the
        // indices is the upper half of the same register).
        let words = _mm512_inserti64x4::<1>(
            _mm512_castsi256_si512(_mm512_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(wr)),
            _mm512_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(gb),
        );
        _mm512_storeu_si512(p as *mut __m512i, _mm512_permutexvar_epi16(_mm512_loadu_si512(PIXEL_MAJOR_WORDS.as_ptr() as *const __m512i), words));
    }
}

/// What every pixel of one output frame reads.
#[derive(Clone, Copy)]
struct Frame<'a> {
    depth: &'a [f32],
    rest: &'a [f16],
    fl: &'a [f16],
    h: usize,
    w: usize,
    act: &'a [(usize, f32)],
    warping: bool,
    blend: Blend,
    layered: bool,
    /// The visemes of the largest weight (bit n: `act[n]`), as in the f32 kernel.
    tops: u64,
    confidence: bool,
}

impl<'a> Frame<'a> {
    /// This frame with the nonzero weights `act` (at most [`MAX_ACTIVE`]).
    fn with(self, act: &'a [(usize, f32)]) -> Self {
        let act = &act[..act.len().min(MAX_ACTIVE)];
        let most = act.iter().fold(0f32, |m, &(_, wt)| m.max(wt));
        let tops = act.iter().enumerate().filter(|(_, &(_, wt))| wt == most).fold(0u64, |b, (n, _)| b | 1 << n);
        Frame { act, tops, layered: self.blend.occlusion.is_finite() && act.len() > 1, ..self }
    }

    fn is_top(&self, n: usize) -> bool {
        self.tops >> n & 1 != 0
    }
}

/// The occlusion rule of the half path: whether the pixel takes the chosen viseme (its moved
/// displacement `top_d`, chosen by [`super::occluder`]) rather than the blend, given the
/// moved displacements' range [lo, hi]. The same rule as the f32 kernel's.
#[inline(always)]
fn takes_top(blend: &Blend, lo: f32, hi: f32, top_d: f32) -> bool {
    hi - lo > blend.occlusion && !top_d.is_nan()
}

/// The five values (D, then the four channels) of pixel `q` (its index in the library).
#[inline(always)]
fn taps(fr: &Frame, q: usize) -> [f32; 5] {
    let r = &fr.rest[q * REST..q * REST + REST];
    [fr.depth[q], r[0].to_f32(), r[1].to_f32(), r[2].to_f32(), r[3].to_f32()]
}

/// [`super::sample`] for the half library: bilinear at (sx, sy) in viseme plane `base`.
#[inline(always)]
fn sample(fr: &Frame, base: usize, sx: f32, sy: f32, edge: f32, out: &mut [f32; 5]) -> bool {
    super::sample_taps(|i| taps(fr, base + i), fr.h, fr.w, sx, sy, edge, out)
}

/// The field of viseme `i` at pixel `p`.
#[inline(always)]
fn field(fr: &Frame, i: usize, p: usize) -> [f32; 2] {
    let q = (i * fr.h * fr.w + p) * 2;
    [fr.fl[q].to_f32(), fr.fl[q + 1].to_f32()]
}

/// Pixel (x, y): its five values and F^t, the reference path (that of `super::pixel_kernel`).
fn pixel(fr: &Frame, x: usize, y: usize) -> ([f32; 5], [f32; 2]) {
    let plane = fr.h * fr.w;
    let p = y * fr.w + x;
    let (mut ftx, mut fty) = (0f32, 0f32);
    for &(i, wt) in fr.act {
        let f = field(fr, i, p);
        ftx += wt * f[0];
        fty += wt * f[1];
    }
    let mut v = [0f32; 5];
    let mut best = [f32::NAN; 5];
    let mut acc = [0f32; 5];
    let mut wclean = 0f32;
    let mut dirty = false;
    let mut wsum = [0f32; 5];
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for (n, &(i, wt)) in fr.act.iter().enumerate() {
        let f = field(fr, i, p);
        let (dx, dy) = (f[0] - ftx, f[1] - fty);
        let clean = if !fr.warping || (dx == 0.0 && dy == 0.0) {
            v = taps(fr, i * plane + p);
            !v.iter().any(|a| a.is_nan())
        } else if dx.is_finite() && dy.is_finite() {
            sample(fr, i * plane, x as f32 - dx, y as f32 - dy, fr.blend.edge, &mut v)
        } else {
            v = [f32::NAN; 5];
            false
        };
        if fr.layered {
            lo = lo.min(v[0]);
            hi = hi.max(v[0]);
            if super::occluder(fr.is_top(n), v[0], best[0]) {
                best = v;
            }
        }
        if clean && !dirty {
            for k in 0..5 {
                acc[k] += wt * v[k];
            }
            wclean += wt;
        } else {
            if !dirty {
                dirty = true;
                wsum = [wclean; 5];
            }
            for k in 0..5 {
                if !v[k].is_nan() {
                    acc[k] += wt * v[k];
                    wsum[k] += wt;
                }
            }
        }
    }
    let mut d = if fr.layered && takes_top(&fr.blend, lo, hi, best[0]) {
        best
    } else {
        if !dirty {
            wsum = [wclean; 5];
        }
        let mut d = [0f32; 5];
        for k in 0..5 {
            d[k] = if wsum[k] >= 1.0 - 1e-6 {
                acc[k]
            } else if wsum[k] > 0.0 {
                acc[k] / wsum[k]
            } else {
                f32::NAN
            };
        }
        d
    };
    if fr.confidence {
        d[1] = if d[1].is_nan() || d[0].is_nan() { 0.0 } else { d[1].clamp(0.0, 1.0) };
    }
    (d, [ftx, fty])
}

/// Pixels `range` of row `y` through [`pixel`].
#[inline(always)]
fn pixels<T: RestElem>(fr: &Frame, y: usize, range: std::ops::Range<usize>, drow: &mut [f32], rrow: &mut [T], mut frow: Option<&mut [f32]>) {
    for x in range {
        let (v, f) = pixel(fr, x, y);
        drow[x] = v[0];
        for k in 0..REST {
            rrow[x * REST + k] = T::from_f32(v[1 + k]);
        }
        if let Some(fo) = frow.as_deref_mut() {
            fo[2 * x] = f[0];
            fo[2 * x + 1] = f[1];
        }
    }
}

/// `$body!(n, i, wt)` for each (viseme i, weight wt) of `$act`, n its place: unrolled when
/// the count `$k` is known to be 1 or 2 (a frame at a viseme, or between two: nearly all
/// frames), a loop otherwise (`$k` 0).
#[cfg(target_arch = "x86_64")]
macro_rules! each_viseme {
    ($k:expr, $act:expr, $body:ident) => {
        if $k == 1 {
            $body!(0, $act[0].0, $act[0].1);
        } else if $k == 2 {
            $body!(0, $act[0].0, $act[0].1);
            $body!(1, $act[1].0, $act[1].1);
        } else {
            for (n, &(i, wt)) in $act.iter().enumerate() {
                $body!(n, i, wt);
            }
        }
    };
}

/// The widest instruction set the rows may use: the best available in use, the others for
/// the tests that compare the paths (all give the same bits).
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Debug)]
pub enum Simd {
    /// The reference path, pixel by pixel.
    Scalar,
    /// AVX2 and F16C blocks of eight pixels.
    Narrow,
    /// Blocks of eight pixels with AVX-512 (F, BW, VL, DQ) where the taps allow, else as
    /// `Narrow`.
    Wide,
}

/// One output row.
fn row<T: RestElem>(fr: &Frame, y: usize, drow: &mut [f32], rrow: &mut [T], frow: Option<&mut [f32]>, simd: Simd) {
    #[cfg(target_arch = "x86_64")]
    if simd >= Simd::Narrow && simd::usable(fr) {
        let wide = simd >= Simd::Wide && wide::usable(fr);
        // SAFETY: `usable` checked AVX2, F16C, H, W >= 2 and the index range; `wide::usable`
        // the AVX-512 subsets and W >= 16.
        unsafe {
            // One viseme (a frame at a viseme) and two (a frame between two) are the common
            // cases: their own copies, the viseme loop unrolled.
            match (fr.act.len(), wide) {
                (1, false) => simd::row::<T, 1>(fr, y, drow, rrow, frow),
                (2, false) => simd::row::<T, 2>(fr, y, drow, rrow, frow),
                (_, false) => simd::row::<T, 0>(fr, y, drow, rrow, frow),
                (1, true) => simd::row_wide::<T, 1>(fr, y, drow, rrow, frow),
                (2, true) => simd::row_wide::<T, 2>(fr, y, drow, rrow, frow),
                (_, true) => simd::row_wide::<T, 0>(fr, y, drow, rrow, frow),
            }
        };
        return;
    }
    let _ = simd;
    pixels(fr, y, 0..fr.w, drow, rrow, frow);
}

#[cfg(target_arch = "x86_64")]
mod wide;

#[cfg(target_arch = "x86_64")]
mod simd {
    //! Eight pixels at once. D, its taps (gathered), the edge rule, F^t and the sampling
    //! positions and weights are f32x8 across the pixels; the four float16 channels are
    //! kept per pixel pair (an f32x8 of two pixels' four channels, as stored), each pixel's
    //! bilinear taps from two 128-bit loads of eight halves.
    use std::arch::x86_64::*;

    pub(super) use super::super::simd::split;
    use super::super::simd::bilinear8;
    use super::{pixels, Frame, RestElem, REST};

    #[repr(C, align(32))]
    struct Lanes<T>([T; 8]);

    pub fn usable(fr: &Frame) -> bool {
        let total = fr.rest.len().max(fr.fl.len());
        fr.h >= 2
            && fr.w >= 2
            && total < i32::MAX as usize - 64
            && std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("f16c")
    }

    /// Eight float16 at `p` as f32x8: `vcvtph2ps` reading memory (a load and one arithmetic
    /// micro-op; a separate load leaves the conversion a shuffle-port micro-op more, and
    /// the shuffle port is this kernel's busiest).
    #[inline]
    #[target_feature(enable = "avx,f16c")]
    pub(super) unsafe fn load_ph8(p: *const half::f16) -> __m256 {
        let v: __m256;
        std::arch::asm!("vcvtph2ps {v}, xmmword ptr [{p}]", v = out(ymm_reg) v, p = in(reg) p, options(pure, readonly, nostack, preserves_flags));
        v
    }

    /// Four float16 at `p` as f32x4.
    #[inline(always)]
    unsafe fn load_ph4(p: *const half::f16) -> __m128 {
        _mm_cvtph_ps(_mm_loadl_epi64(p as *const __m128i))
    }

    #[inline(always)]
    unsafe fn load8(p: *const f32) -> __m256 {
        _mm256_castsi256_ps(_mm256_lddqu_si256(p as *const __m256i))
    }

    /// F^t of the eight pixels from `p` on (equation 8: the weighted sum of the visemes'
    /// fields `fl`, planes of `plane` pixels), interleaved (x0 y0 x1 y1 ...) as stored.
    #[inline(always)]
    pub(super) unsafe fn field_blend(fl: *const half::f16, act: &[(usize, f32)], plane: usize, p: usize) -> (__m256, __m256) {
        let (mut fa, mut fb) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        for &(i, wt) in act {
            let f = fl.wrapping_add(i.wrapping_mul(plane).wrapping_add(p) << 1);
            let wv = _mm256_set1_ps(wt);
            fa = _mm256_add_ps(fa, _mm256_mul_ps(wv, load_ph8(f)));
            fb = _mm256_add_ps(fb, _mm256_mul_ps(wv, load_ph8(f.wrapping_add(8))));
        }
        (fa, fb)
    }

    /// The lanes whose bit is set in `m` (bit q: lane q), all ones.
    #[inline(always)]
    unsafe fn lane_mask(m: u32) -> __m256 {
        let bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
        _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_and_si256(_mm256_set1_epi32(m as i32), bits), _mm256_setzero_si256()))
    }

    /// Output row `y` in blocks of eight pixels. `K`: the number of visemes if it is known
    /// (`fr.act.len() == K`), 0 for any.
    ///
    /// # Safety
    /// AVX2 and F16C available, `fr.h, fr.w >= 2`, the library shorter than `i32::MAX - 64`
    /// values; `drow` is row `y` (W values), `rrow` its four channels (4 W), `frow` its
    /// field (2 W).
    #[target_feature(enable = "avx2,f16c")]
    pub unsafe fn row<T: RestElem, const K: usize>(fr: &Frame, y: usize, drow: &mut [f32], rrow: &mut [T], frow: Option<&mut [f32]>) {
        row_body::<T, K, false>(fr, y, drow, rrow, frow)
    }

    /// [`row`] taking [`super::wide::block`]s where they can be taken.
    ///
    /// # Safety
    /// As [`row`], and [`super::wide::usable`] holds for `fr`.
    #[target_feature(enable = "avx2,f16c,avx512f,avx512bw,avx512vl,avx512dq")]
    pub unsafe fn row_wide<T: RestElem, const K: usize>(fr: &Frame, y: usize, drow: &mut [f32], rrow: &mut [T], frow: Option<&mut [f32]>) {
        row_body::<T, K, true>(fr, y, drow, rrow, frow)
    }

    /// The rows' body, inlined into each of them (compiled for its instruction set).
    #[inline(always)]
    unsafe fn row_body<T: RestElem, const K: usize, const WIDE: bool>(fr: &Frame, y: usize, drow: &mut [f32], rrow: &mut [T], mut frow: Option<&mut [f32]>) {
        let (h, w) = (fr.h, fr.w);
        let plane = h * w;
        let lanes = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
        let (zero, one, half) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0), _mm256_set1_ps(0.5));
        let yv = _mm256_set1_ps(y as f32);
        let (wi, onei) = (_mm256_set1_epi32(w as i32), _mm256_set1_epi32(1));
        let all = _mm256_set1_epi32(-1);
        let act = if K > 0 { &fr.act[..K] } else { fr.act };
        let edge = fr.blend.edge;
        let edged = edge.is_finite();
        let edgev = _mm256_set1_ps(edge);
        let wclean: f32 = act.iter().fold(0f32, |s, &(_, wt)| s + wt);
        let normalise = wclean < 1.0 - 1e-6;
        let wc = _mm256_set1_ps(wclean);
        let occv = _mm256_set1_ps(fr.blend.occlusion);
        // Lane masks of pixel pair j (lanes 2j, 2j + 1) spread over that pair's eight values.
        let sels: [__m256i; 4] = std::array::from_fn(|j| {
            let (a, b) = (2 * j as i32, 2 * j as i32 + 1);
            _mm256_setr_epi32(a, a, a, a, b, b, b, b)
        });
        // Opaque, so that each spread is one `vpermps` with the index in a register (a
        // constant index becomes two shuffles).
        let sels = std::hint::black_box(sels);
        let nanv = _mm256_set1_ps(f32::NAN);
        let minw = _mm256_set1_ps(crate::synth::MIN_WEIGHT);
        let nearly_one = _mm256_set1_ps(1.0 - 1e-6);
        // Channel 0 (W) of each pixel of a pair.
        let first = _mm256_castsi256_ps(_mm256_setr_epi32(-1, 0, 0, 0, -1, 0, 0, 0));
        let row_step = w * REST;
        let (depth, rest, fl) = (fr.depth.as_ptr(), fr.rest.as_ptr(), fr.fl.as_ptr());
        let mut x = 0usize;
        while x + 8 <= w {
            if WIDE && super::wide::block::<T, K>(fr, y, x, drow, rrow, frow.as_deref_mut()) {
                x += 8;
                continue;
            }
            let p = y * w + x;
            let xs = _mm256_add_ps(_mm256_set1_ps(x as f32), lanes);
            let (fa, fb) = field_blend(fl, act, plane, p);
            if let Some(fo) = frow.as_deref_mut() {
                _mm256_maskstore_ps(fo.as_mut_ptr().wrapping_add(2 * x), all, fa);
                _mm256_maskstore_ps(fo.as_mut_ptr().wrapping_add(2 * x + 8), all, fb);
            }
            let mut acc_d = zero;
            let mut acc = [zero; 4];
            let mut dirty = 0u32;
            let (mut lo, mut hi) = (_mm256_set1_ps(f32::INFINITY), _mm256_set1_ps(f32::NEG_INFINITY));
            let (mut best_d, mut best) = (_mm256_set1_ps(f32::NAN), [zero; 4]);
            // Lanes where a viseme's sample has no D (every tap NaN) but the rest has data
            // (a library's no-data bands): in every viseme they are finished here, D NaN and
            // the rest blended as the reference path blends it; in some only, they go there.
            let (mut band_all, mut band_any) = (0xffu32, 0u32);
            // Once a sample of the block has channels without data (in band lanes), the
            // weights of the samples with data, per value (`pixel`'s `wsum`, started from the
            // weights of the visemes before, summed in order); the NaN values are left out of
            // the blend.
            let mut wsum: Option<[__m256; 4]> = None;
            // One viseme's samples into the blend (a macro so that two visemes are two copies).
            macro_rules! viseme {
                ($n:expr, $i:expr, $wt:expr) => {{
                    let (n, i, wt): (usize, usize, f32) = ($n, $i, $wt);
                    let base = i.wrapping_mul(plane);
                    let own = base.wrapping_add(p);
                    let mut pairs: [__m256; 4];
                    let mut band = 0u32;
                    let still = if fr.warping {
                        let f = fl.wrapping_add(own << 1);
                        let (dx, dy) = split(_mm256_sub_ps(load_ph8(f), fa), _mm256_sub_ps(load_ph8(f.wrapping_add(8)), fb));
                        let s = _mm256_movemask_ps(_mm256_and_ps(_mm256_cmp_ps::<_CMP_EQ_OQ>(dx, zero), _mm256_cmp_ps::<_CMP_EQ_OQ>(dy, zero)));
                        if s != 0xff {
                            Some((dx, dy, s))
                        } else {
                            None
                        }
                    } else {
                        None
                    };
                    let d = match still {
                        None => {
                            let own_rest = rest.wrapping_add(own.wrapping_mul(REST));
                            pairs = [
                                load_ph8(own_rest),
                                load_ph8(own_rest.wrapping_add(2 * REST)),
                                load_ph8(own_rest.wrapping_add(4 * REST)),
                                load_ph8(own_rest.wrapping_add(6 * REST)),
                            ];
                            let own_d = load8(depth.wrapping_add(own));
                            band = (_mm256_movemask_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(own_d, own_d)) & 0xff) as u32;
                            own_d
                        }
                        Some((dx, dy, still)) => {
                            let inf = _mm256_set1_ps(f32::INFINITY);
                            let finite = _mm256_and_ps(
                                _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_andnot_ps(_mm256_set1_ps(-0.0), dx), inf),
                                _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_andnot_ps(_mm256_set1_ps(-0.0), dy), inf),
                            );
                            dirty |= (!(_mm256_movemask_ps(finite) | still) & 0xff) as u32;
                            let super::super::simd::Bilinear8 { x0, y0, ax, ay, w: [w00, w01, w10, w11] } =
                                bilinear8(_mm256_sub_ps(xs, dx), _mm256_sub_ps(yv, dy), w, h);
                            // Tap 00 of each lane, in the viseme's plane (x0 <= W - 2, y0 <= H - 2).
                            let i00 = _mm256_add_epi32(_mm256_mullo_epi32(y0, wi), x0);
                            let g = depth.wrapping_add(base);
                            let d00 = _mm256_i32gather_ps::<4>(g, i00);
                            let d01 = _mm256_i32gather_ps::<4>(g, _mm256_add_epi32(i00, onei));
                            let d10 = _mm256_i32gather_ps::<4>(g, _mm256_add_epi32(i00, wi));
                            let d11 = _mm256_i32gather_ps::<4>(g, _mm256_add_epi32(_mm256_add_epi32(i00, wi), onei));
                            let bil = _mm256_add_ps(
                                _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(w00, d00), _mm256_mul_ps(w01, d01)), _mm256_mul_ps(w10, d10)),
                                _mm256_mul_ps(w11, d11),
                            );
                            let mut d = bil;
                            let mut near = 0i32;
                            let mut inear = Lanes([0i32; 8]);
                            // Lanes with NaN taps (or inf - inf) go to the reference path (the edge
                            // rule leaves NaN taps out of the span), unless every D tap is NaN.
                            let sum = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(d00, d01), d10), d11);
                            let anyn = (_mm256_movemask_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(sum, sum)) & !still & 0xff) as u32;
                            if anyn != 0 {
                                let n0 = _mm256_and_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(d00, d00), _mm256_cmp_ps::<_CMP_UNORD_Q>(d01, d01));
                                let n1 = _mm256_and_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(d10, d10), _mm256_cmp_ps::<_CMP_UNORD_Q>(d11, d11));
                                band = (_mm256_movemask_ps(_mm256_and_ps(n0, n1)) as u32) & anyn;
                                dirty |= anyn & !band;
                            }
                            let sband = band;
                            if edged {
                                let mx = _mm256_max_ps(_mm256_max_ps(d00, d01), _mm256_max_ps(d10, d11));
                                let mn = _mm256_min_ps(_mm256_min_ps(d00, d01), _mm256_min_ps(d10, d11));
                                let far = _mm256_cmp_ps::<_CMP_GT_OQ>(_mm256_sub_ps(mx, mn), edgev);
                                near = _mm256_movemask_ps(far) & !still & 0xff;
                                if near != 0 {
                                    let lx = _mm256_cmp_ps::<_CMP_LT_OQ>(ax, half);
                                    let ly = _mm256_cmp_ps::<_CMP_LT_OQ>(ay, half);
                                    let up = _mm256_blendv_ps(d01, d00, lx);
                                    let down = _mm256_blendv_ps(d11, d10, lx);
                                    d = _mm256_blendv_ps(bil, _mm256_blendv_ps(down, up, ly), far);
                                    let off = _mm256_add_epi32(
                                        _mm256_andnot_si256(_mm256_castps_si256(lx), onei),
                                        _mm256_andnot_si256(_mm256_castps_si256(ly), wi),
                                    );
                                    _mm256_store_si256(inear.0.as_mut_ptr() as *mut __m256i, _mm256_add_epi32(i00, off));
                                }
                            }
                            // Tap 00's first half, from the viseme's plane (< i32::MAX: `usable`).
                            let mut idx = Lanes([0i32; 8]);
                            _mm256_store_si256(idx.0.as_mut_ptr() as *mut __m256i, _mm256_slli_epi32::<2>(i00));
                            let rb = rest.wrapping_add(base.wrapping_mul(REST));
                            // Lanes that take their own pixel or the nearest tap: their four channels
                            // one by one, and their pairs from those.
                            let special = still | near;
                            // Pixel pair j's four taps, each as [a | b] (both pixels' four channels),
                            // with the weights permuted to match.
                            macro_rules! taps {
                                ($j:expr) => {{
                                    let j: usize = $j;
                                    let (qa, qb) = (2 * j, 2 * j + 1);
                                    // Each in the library (checked by `usable`): wrapping arithmetic has no overflow checks.
                                    let (ta, tb) = (rb.wrapping_add(idx.0[qa] as usize), rb.wrapping_add(idx.0[qb] as usize));
                                    let (a0, b0) = (load_ph8(ta), load_ph8(tb));
                                    let (a1, b1) = (load_ph8(ta.wrapping_add(row_step)), load_ph8(tb.wrapping_add(row_step)));
                                    let sel = sels[j];
                                    [
                                        (_mm256_permute2f128_ps::<0x20>(a0, b0), _mm256_permutevar8x32_ps(w00, sel)),
                                        (_mm256_permute2f128_ps::<0x31>(a0, b0), _mm256_permutevar8x32_ps(w01, sel)),
                                        (_mm256_permute2f128_ps::<0x20>(a1, b1), _mm256_permutevar8x32_ps(w10, sel)),
                                        (_mm256_permute2f128_ps::<0x31>(a1, b1), _mm256_permutevar8x32_ps(w11, sel)),
                                    ]
                                }};
                            }
                            // Pixel pair j's bilinear sample of the four channels: the per-pixel
                            // sums of `sample_taps`, in the same order.
                            macro_rules! pair {
                                ($j:expr) => {{
                                    let [(t0, w0), (t1, w1), (t2, w2), (t3, w3)] = taps!($j);
                                    let s = _mm256_add_ps(_mm256_mul_ps(t0, w0), _mm256_mul_ps(t1, w1));
                                    let s = _mm256_add_ps(s, _mm256_mul_ps(t2, w2));
                                    _mm256_add_ps(s, _mm256_mul_ps(t3, w3))
                                }};
                            }
                            // Pixel pair j's sample of the four channels with the NaN rule of
                            // `super::super::sample_taps` (which a NaN D sends every channel
                            // through): taps of weight 0 or without data left out, the weights
                            // renormalised.
                            macro_rules! renorm {
                                ($j:expr) => {{
                                    let taps = taps!($j);
                                    let (mut s, mut ws) = (zero, zero);
                                    for (t, wt) in taps {
                                        let m = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(wt, zero), _mm256_cmp_ps::<_CMP_ORD_Q>(t, t));
                                        s = _mm256_blendv_ps(s, _mm256_add_ps(s, _mm256_mul_ps(wt, t)), m);
                                        ws = _mm256_blendv_ps(ws, _mm256_add_ps(ws, wt), m);
                                    }
                                    let r = _mm256_blendv_ps(nanv, _mm256_div_ps(s, ws), _mm256_cmp_ps::<_CMP_GE_OQ>(ws, minw));
                                    _mm256_blendv_ps(r, s, _mm256_cmp_ps::<_CMP_GE_OQ>(ws, nearly_one))
                                }};
                            }
                            if special == 0 {
                                pairs = [pair!(0), pair!(1), pair!(2), pair!(3)];
                            } else {
                                let mut rq = [_mm_setzero_ps(); 8];
                                let (mut a00, mut a01, mut a10, mut a11) = (Lanes([0f32; 8]), Lanes([0f32; 8]), Lanes([0f32; 8]), Lanes([0f32; 8]));
                                _mm256_store_ps(a00.0.as_mut_ptr(), w00);
                                _mm256_store_ps(a01.0.as_mut_ptr(), w01);
                                _mm256_store_ps(a10.0.as_mut_ptr(), w10);
                                _mm256_store_ps(a11.0.as_mut_ptr(), w11);
                                for (q, r) in rq.iter_mut().enumerate() {
                                    if (special >> (q & !1)) & 3 == 0 {
                                        continue;
                                    }
                                    *r = if still & (1 << q) != 0 {
                                        load_ph4(rest.wrapping_add(own.wrapping_add(q).wrapping_mul(REST)))
                                    } else if near & (1 << q) != 0 {
                                        load_ph4(rest.wrapping_add(base.wrapping_add(inear.0[q] as usize).wrapping_mul(REST)))
                                    } else {
                                        let t = rb.wrapping_add(idx.0[q] as usize);
                                        let top = _mm256_mul_ps(load_ph8(t), _mm256_setr_m128(_mm_set1_ps(a00.0[q]), _mm_set1_ps(a01.0[q])));
                                        let bot = _mm256_mul_ps(load_ph8(t.wrapping_add(row_step)), _mm256_setr_m128(_mm_set1_ps(a10.0[q]), _mm_set1_ps(a11.0[q])));
                                        let r = _mm_add_ps(_mm256_castps256_ps128(top), _mm256_extractf128_ps::<1>(top));
                                        let r = _mm_add_ps(r, _mm256_castps256_ps128(bot));
                                        _mm_add_ps(r, _mm256_extractf128_ps::<1>(bot))
                                    };
                                }
                                pairs = [zero; 4];
                                for (j, pr) in pairs.iter_mut().enumerate() {
                                    let (qa, qb) = (2 * j, 2 * j + 1);
                                    *pr = if (special >> qa) & 3 != 0 { _mm256_setr_m128(rq[qa], rq[qb]) } else { pair!(j) };
                                }
                            }
                            if sband != 0 {
                                let bm = lane_mask(sband);
                                for (j, pr) in pairs.iter_mut().enumerate() {
                                    if (sband >> (2 * j)) & 3 != 0 {
                                        *pr = _mm256_blendv_ps(*pr, renorm!(j), _mm256_permutevar8x32_ps(bm, sels[j]));
                                    }
                                }
                            }
                            if still != 0 {
                                let sv = lane_mask(still as u32);
                                let own_d = load8(depth.wrapping_add(own));
                                band |= (_mm256_movemask_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(own_d, own_d)) & still) as u32;
                                _mm256_blendv_ps(d, own_d, sv)
                            } else {
                                d
                            }
                        }
                    };
                    band_all &= band;
                    band_any |= band;
                    let wv = _mm256_set1_ps(wt);
                    acc_d = _mm256_add_ps(acc_d, _mm256_mul_ps(wv, d));
                    let nan4 = _mm256_or_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(pairs[0], pairs[1]), _mm256_cmp_ps::<_CMP_UNORD_Q>(pairs[2], pairs[3]));
                    if _mm256_movemask_ps(nan4) != 0 || wsum.is_some() {
                        // Channels without data: in band lanes left out of the blend (`pixel`'s
                        // rule); elsewhere the sample's NaN rule, which these rows leave to it.
                        let before = act[..n].iter().fold(0f32, |s, &(_, w)| s + w);
                        let ws = wsum.get_or_insert([_mm256_set1_ps(before); 4]);
                        for j in 0..4 {
                            let m = _mm256_cmp_ps::<_CMP_UNORD_Q>(pairs[j], pairs[j]);
                            let mm = _mm256_movemask_ps(m) as u32;
                            dirty |= ((((mm & 0x0f != 0) as u32) << (2 * j)) | (((mm & 0xf0 != 0) as u32) << (2 * j + 1))) & !band;
                            acc[j] = _mm256_blendv_ps(_mm256_add_ps(acc[j], _mm256_mul_ps(wv, pairs[j])), acc[j], m);
                            ws[j] = _mm256_blendv_ps(_mm256_add_ps(ws[j], wv), ws[j], m);
                        }
                    } else {
                        for j in 0..4 {
                            acc[j] = _mm256_add_ps(acc[j], _mm256_mul_ps(wv, pairs[j]));
                        }
                    }
                    if fr.layered {
                        lo = _mm256_min_ps(lo, d);
                        hi = _mm256_max_ps(hi, d);
                        if fr.is_top(n) && fr.tops & ((1u64 << n) - 1) == 0 {
                            // The first candidate: no choice yet in any lane (the blend below takes it everywhere).
                            best_d = d;
                            best = pairs;
                        } else if fr.is_top(n) {
                            // super::occluder per lane: no choice yet, or a front surface.
                            let m = _mm256_or_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(best_d, best_d), _mm256_cmp_ps::<_CMP_GT_OQ>(d, best_d));
                            best_d = _mm256_blendv_ps(best_d, d, m);
                            for j in 0..4 {
                                best[j] = _mm256_blendv_ps(best[j], pairs[j], _mm256_permutevar8x32_ps(m, sels[j]));
                            }
                        }
                    }
                }};
            }
            each_viseme!(K, act, viseme);
            // NaN in a sample of any viseme makes its lane's blend NaN (the weights are finite
            // and > 0), and so does inf - inf: the reference path redoes those lanes, which is
            // what it would give anyway.
            let nan_d = _mm256_cmp_ps::<_CMP_UNORD_Q>(acc_d, acc_d);
            let nan_any = _mm256_or_ps(
                nan_d,
                _mm256_or_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(acc[0], acc[1]), _mm256_cmp_ps::<_CMP_UNORD_Q>(acc[2], acc[3])),
            );
            dirty |= band_any & !band_all;
            if _mm256_movemask_ps(nan_any) != 0 {
                dirty |= (_mm256_movemask_ps(nan_d) as u32) & !band_all;
                for (j, a) in acc.iter().enumerate() {
                    let m = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(*a, *a));
                    dirty |= (((m & 0x0f != 0) as u32) << (2 * j)) | (((m & 0xf0 != 0) as u32) << (2 * j + 1));
                }
            }
            if dirty == 0xff {
                pixels(fr, y, x..x + 8, drow, rrow, frow.as_deref_mut());
                x += 8;
                continue;
            }
            let (mut d, mut out) = (acc_d, acc);
            if normalise {
                d = _mm256_div_ps(d, wc);
            }
            match wsum {
                // `pixel`'s rule per value (where every sample has data, the division by
                // the frame's weights unless they sum to 1, as below).
                Some(ws) => {
                    for (o, w) in out.iter_mut().zip(ws) {
                        let r = _mm256_blendv_ps(nanv, _mm256_div_ps(*o, w), _mm256_cmp_ps::<_CMP_GT_OQ>(w, zero));
                        *o = _mm256_blendv_ps(r, *o, _mm256_cmp_ps::<_CMP_GE_OQ>(w, nearly_one));
                    }
                }
                None if normalise => {
                    for o in out.iter_mut() {
                        *o = _mm256_div_ps(*o, wc);
                    }
                }
                None => {}
            }
            if fr.layered {
                // super::takes_top per lane.
                let take = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(_mm256_sub_ps(hi, lo), occv), _mm256_cmp_ps::<_CMP_ORD_Q>(best_d, best_d));
                if _mm256_movemask_ps(take) != 0 {
                    d = _mm256_blendv_ps(d, best_d, take);
                    for j in 0..4 {
                        out[j] = _mm256_blendv_ps(out[j], best[j], _mm256_permutevar8x32_ps(take, sels[j]));
                    }
                }
            }
            // The band lanes: D the reference path's NaN (whatever NaN the library holds), and
            // with `confidence` W 0.
            let banded = band_all & !dirty & 0xff;
            let bm = lane_mask(banded);
            if banded != 0 {
                d = _mm256_blendv_ps(d, nanv, bm);
            }
            _mm256_maskstore_ps(drow.as_mut_ptr().wrapping_add(x), all, d);
            for (j, o) in out.iter().enumerate() {
                let mut o = *o;
                if fr.confidence {
                    // f32::clamp of each pixel's channel 0 (maxps returns its second operand on ties).
                    o = _mm256_blend_ps::<0x11>(o, _mm256_min_ps(one, _mm256_max_ps(zero, o)));
                    if banded != 0 {
                        o = _mm256_andnot_ps(_mm256_and_ps(_mm256_permutevar8x32_ps(bm, sels[j]), first), o);
                    }
                }
                T::store8(rrow.as_mut_ptr().wrapping_add((x + 2 * j) * REST), o);
            }
            if dirty != 0 {
                for q in 0..8 {
                    if dirty & (1 << q) != 0 {
                        pixels(fr, y, x + q..x + q + 1, drow, rrow, frow.as_deref_mut());
                    }
                }
            }
            x += 8;
        }
        pixels(fr, y, x..w, drow, rrow, frow);
    }
}

/// Synthesises T frames from the half library `lib`, frame f from `weights[f]` (T, N):
/// D into `out_depth` (T, H, W), the four other channels into `out_rest` (T, H, W, 4) and,
/// if given, F^t into `out_flow` (T, H, W, 2). `warping`: backward warp (else a plain
/// cross-dissolve). `confidence`: channel 1 made 0 where it or D is NaN, else clamped to
/// [0, 1]. `simd`: the widest rows to use (where available; all give the same bits). Rows are made in parallel, each value from its inputs alone.
#[allow(clippy::too_many_arguments)]
pub fn synthesize_half_into(
    lib: &HalfLibrary,
    weights: ArrayView2<f32>,
    warping: bool,
    blend: Blend,
    confidence: bool,
    out_depth: ArrayViewMut3<f32>,
    out_rest: RestOut,
    out_flow: Option<ArrayViewMut4<f32>>,
    simd: Simd,
) -> Result<()> {
    let (n, h, w) = lib.depth.dim();
    if n == 0 || h == 0 || w == 0 {
        return Err(Error::invalid("depth", format!("must not be empty, got shape {:?}", lib.depth.dim())));
    }
    if lib.rest.dim() != (n, h, w, REST) {
        return Err(Error::invalid("rest", format!("expected shape {:?}, got {:?}", (n, h, w, REST), lib.rest.dim())));
    }
    if lib.flows.dim() != (n, h, w, 2) {
        return Err(Error::invalid("flows", format!("expected shape {:?}, got {:?}", (n, h, w, 2), lib.flows.dim())));
    }
    check_weights(&weights, n)?;
    for (name, v) in [("edge", blend.edge), ("occlusion", blend.occlusion)] {
        if v.is_nan() || v <= 0.0 {
            return Err(Error::invalid(name, format!("must be a positive number of mm (or infinite), got {v}")));
        }
    }
    let t = weights.dim().0;
    if out_depth.dim() != (t, h, w) {
        return Err(Error::invalid("out_depth", format!("expected shape {:?}, got {:?}", (t, h, w), out_depth.dim())));
    }
    let rest_dim = match &out_rest {
        RestOut::Half(a) => a.dim(),
        RestOut::Single(a) => a.dim(),
    };
    if rest_dim != (t, h, w, REST) {
        return Err(Error::invalid("out_rest", format!("expected shape {:?}, got {:?}", (t, h, w, REST), rest_dim)));
    }
    if let Some(f) = &out_flow {
        if f.dim() != (t, h, w, 2) {
            return Err(Error::invalid("out_flow", format!("expected shape {:?}, got {:?}", (t, h, w, 2), f.dim())));
        }
    }
    if t == 0 {
        return Ok(());
    }
    let (depth, rest, flows) = (lib.depth.as_standard_layout(), lib.rest.as_standard_layout(), lib.flows.as_standard_layout());
    let frames: Vec<Vec<(usize, f32)>> = weights.outer_iter().map(active).collect();
    let proto = Frame {
        depth: depth.as_slice().expect("standard layout"),
        rest: rest.as_slice().expect("standard layout"),
        fl: flows.as_slice().expect("standard layout"),
        h,
        w,
        act: &[],
        warping,
        blend,
        layered: false,
        tops: 0,
        confidence,
    };
    let mut out_depth = out_depth;
    let dst = out_depth.as_slice_mut().ok_or_else(|| Error::invalid("out_depth", "must be C-contiguous"))?;
    let mut out_flow = out_flow;
    let dflow = match out_flow.as_mut() {
        Some(f) => Some(f.as_slice_mut().ok_or_else(|| Error::invalid("out_flow", "must be C-contiguous"))?),
        None => None,
    };
    match out_rest {
        RestOut::Half(mut a) => {
            let r = a.as_slice_mut().ok_or_else(|| Error::invalid("out_rest", "must be C-contiguous"))?;
            run(&frames, proto, dst, r, dflow, simd);
        }
        RestOut::Single(mut a) => {
            let r = a.as_slice_mut().ok_or_else(|| Error::invalid("out_rest", "must be C-contiguous"))?;
            run(&frames, proto, dst, r, dflow, simd);
        }
    }
    Ok(())
}

/// Frames in parallel, and bands of [`SYNTH_ROWS`] rows of each frame in parallel.
fn run<T: RestElem>(frames: &[Vec<(usize, f32)>], proto: Frame, dst: &mut [f32], rest: &mut [T], flow: Option<&mut [f32]>, simd: Simd) {
    let (h, w) = (proto.h, proto.w);
    let flows: Vec<Option<&mut [f32]>> = match flow {
        Some(f) => f.chunks_mut(h * w * 2).map(Some).collect(),
        None => (0..frames.len()).map(|_| None).collect(),
    };
    dst.par_chunks_mut(h * w).zip(rest.par_chunks_mut(h * w * REST)).zip(flows).zip(frames.par_iter()).for_each(
        |(((frame, rframe), fframe), act)| {
            let fr = proto.with(act);
            let bands: Vec<Option<&mut [f32]>> = match fframe {
                Some(f) => f.chunks_mut(SYNTH_ROWS * w * 2).map(Some).collect(),
                None => (0..h.div_ceil(SYNTH_ROWS)).map(|_| None).collect(),
            };
            frame.par_chunks_mut(SYNTH_ROWS * w).zip(rframe.par_chunks_mut(SYNTH_ROWS * w * REST)).zip(bands).enumerate().for_each(
                |(b, ((band, rband), fband))| {
                    let mut fband = fband;
                    for (r, (drow, rrow)) in band.chunks_mut(w).zip(rband.chunks_mut(w * REST)).enumerate() {
                        let y = b * SYNTH_ROWS + r;
                        let frow = fband.as_deref_mut().map(|f| &mut f[r * w * 2..(r + 1) * w * 2]);
                        row(&fr, y, drow, rrow, frow, simd);
                    }
                },
            );
        },
    );
}

/// Rounds `src` to float16 into `dst` (nearest even, as [`f16::from_f32`]); with F16C eight
/// at a time.
pub fn round_to_half(src: &[f32], dst: &mut [f16]) {
    assert_eq!(src.len(), dst.len(), "round_to_half: lengths");
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("f16c") {
        // SAFETY: F16C detected; the lengths are equal.
        unsafe { round_to_half_f16c(src, dst) };
        return;
    }
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = f16::from_f32(s);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,f16c")]
unsafe fn round_to_half_f16c(src: &[f32], dst: &mut [f16]) {
    use std::arch::x86_64::*;
    let n = src.len() / 8 * 8;
    for i in (0..n).step_by(8) {
        let v = _mm256_castsi256_ps(_mm256_lddqu_si256(src.as_ptr().add(i) as *const __m256i));
        let h = _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(v);
        _mm_storel_epi64(dst.as_mut_ptr().add(i) as *mut __m128i, h);
        _mm_storel_epi64(dst.as_mut_ptr().add(i + 4) as *mut __m128i, _mm_unpackhi_epi64(h, h));
    }
    for i in n..src.len() {
        dst[i] = f16::from_f32(src[i]);
    }
}

/// The half library of float32 maps (N, H, W, 1 + 4: D then W, R, G, B) and fields (N, H,
/// W, 2): (D float32 (N, H, W), the four channels float16 (N, H, W, 4), fields float16).
/// In parallel over visemes.
pub fn half_library(maps: ArrayView4<f32>, flows: ArrayView4<f32>) -> Result<(ndarray::Array3<f32>, ndarray::Array4<f16>, ndarray::Array4<f16>)> {
    let (n, h, w, c) = maps.dim();
    if c != 1 + REST {
        return Err(Error::invalid("maps", format!("expected {} channels (D, W, R, G, B), got shape {:?}", 1 + REST, maps.dim())));
    }
    if flows.dim() != (n, h, w, 2) {
        return Err(Error::invalid("flows", format!("expected shape {:?}, got {:?}", (n, h, w, 2), flows.dim())));
    }
    let maps = maps.as_standard_layout();
    let flows = flows.as_standard_layout();
    let (src, fl) = (maps.as_slice().expect("standard layout"), flows.as_slice().expect("standard layout"));
    let plane = h * w;
    let mut depth = ndarray::Array3::<f32>::zeros((n, h, w));
    let mut rest = ndarray::Array4::<f16>::from_elem((n, h, w, REST), f16::ZERO);
    let mut fl16 = ndarray::Array4::<f16>::from_elem((n, h, w, 2), f16::ZERO);
    let rows = 64usize;
    let d = depth.as_slice_mut().expect("new");
    let r = rest.as_slice_mut().expect("new");
    let f = fl16.as_slice_mut().expect("new");
    let step = rows * w.max(1);
    let total = n * plane;
    d.par_chunks_mut(step).zip(r.par_chunks_mut(step * REST)).zip(f.par_chunks_mut(step * 2)).enumerate().for_each(
        |(b, ((d, r), f))| {
            let p0 = b * step;
            let len = d.len().min(total - p0);
            let mut tmp = vec![0f32; len * REST];
            for q in 0..len {
                let at = (p0 + q) * (1 + REST);
                d[q] = src[at];
                tmp[q * REST..(q + 1) * REST].copy_from_slice(&src[at + 1..at + 1 + REST]);
            }
            round_to_half(&tmp, r);
            round_to_half(&fl[p0 * 2..(p0 + len) * 2], f);
        },
    );
    Ok((depth, rest, fl16))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{synthesize, Warp};
    use ndarray::{s, Array2, Array3, Array4, Axis};

    /// A library with per-pixel fields, depth steps, NaN holes and a NaN field; its f32
    /// form (maps with the float16 channels rounded, so both kernels see the same values).
    type Library = (Array3<f32>, Array4<f16>, Array4<f16>, Array4<f32>, Array4<f32>);

    fn library(n: usize, h: usize, w: usize) -> Library {
        let mut depth = Array3::from_shape_fn((n, h, w), |(i, y, x)| {
            (if (x + 2 * i) % 9 < 3 { 130.0 } else { 100.0 }) + ((x * 7 + y * 3 + i) % 17) as f32 * 0.13
        });
        depth[[1, 4, 6]] = f32::NAN;
        let mut rest = Array4::from_shape_fn((n, h, w, REST), |(i, y, x, k)| {
            f16::from_f32(((x * 7 + y * 3 + k * 5 + i) % 17) as f32 / 16.0 * 1.1 - 0.05)
        });
        rest[[2, 7, 20, 3]] = f16::NAN;
        let mut flows = Array4::from_shape_fn((n, h, w, 2), |(i, y, x, k)| {
            f16::from_f32(if i == 0 { 0.0 } else { ((x * (3 + k) + y * 5 + i * 11) % 13) as f32 * 0.37 - 2.2 })
        });
        flows[[3, 5, 9, 0]] = f16::NAN;
        let mut maps = Array4::<f32>::zeros((n, h, w, 5));
        maps.slice_mut(s![.., .., .., 0]).assign(&depth);
        maps.slice_mut(s![.., .., .., 1..]).assign(&rest.mapv(|v| v.to_f32()));
        (depth, rest, flows.clone(), maps, flows.mapv(|v| v.to_f32()))
    }

    fn same(a: f32, b: f32) -> bool {
        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
    }

    #[test]
    fn half_path_is_the_f32_kernel_on_the_same_values() {
        let (n, h, w) = (5, 13, 37);
        let (depth, rest, flows, maps, flows32) = library(n, h, w);
        let wts = Array2::from_shape_vec(
            (4, n),
            vec![0.0, 1.0, 0.0, 0.0, 0.0, 0.3, 0.0, 0.7, 0.0, 0.0, 0.1, 0.2, 0.3, 0.25, 0.15, 0.0, 0.0, 0.0, 0.6, 0.4],
        )
        .unwrap();
        let lib = HalfLibrary { depth: depth.view(), rest: rest.view(), flows: flows.view() };
        for mode in [Warp::Backward, Warp::None] {
            for blend in [Blend::default(), Blend { edge: 5.0, occlusion: f32::INFINITY }, Blend { edge: 5.0, occlusion: 8.0 }] {
                let (want, want_f) = synthesize(maps.view(), flows32.view(), wts.view(), mode, blend).unwrap();
                for simd in [Simd::Wide, Simd::Narrow, Simd::Scalar] {
                    let mut d = Array3::<f32>::zeros((4, h, w));
                    let mut r = Array4::<f32>::zeros((4, h, w, REST));
                    let mut f = Array4::<f32>::zeros((4, h, w, 2));
                    let mut r16 = Array4::<f16>::from_elem((4, h, w, REST), f16::ZERO);
                    let mut d2 = Array3::<f32>::zeros((4, h, w));
                    let warping = mode == Warp::Backward;
                    synthesize_half_into(&lib, wts.view(), warping, blend, false, d.view_mut(), RestOut::Single(r.view_mut()), Some(f.view_mut()), simd).unwrap();
                    synthesize_half_into(&lib, wts.view(), warping, blend, false, d2.view_mut(), RestOut::Half(r16.view_mut()), None, simd).unwrap();
                    let tag = format!("{mode:?} {blend:?} {simd:?}");
                    assert!(d.iter().zip(want.slice(s![.., .., .., 0]).iter()).all(|(&a, &b)| same(a, b)), "D {tag}");
                    assert!(r.iter().zip(want.slice(s![.., .., .., 1..]).iter()).all(|(&a, &b)| same(a, b)), "rest {tag}");
                    assert!(f.iter().zip(want_f.iter()).all(|(&a, &b)| same(a, b)), "F^t {tag}");
                    assert!(d2.iter().zip(d.iter()).all(|(&a, &b)| same(a, b)), "D (half out) {tag}");
                    let rounded = r.mapv(f16::from_f32);
                    assert!(r16.iter().zip(rounded.iter()).all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())), "f16 out {tag}");
                }
            }
        }
    }

    /// Fields that change slowly (the wide blocks' case), zero in the left quarter (lanes
    /// whose field is F^t's) and changing too fast for a window in a band of rows; depth
    /// steps (edge and occlusion rules), confidences outside [0, 1], -0.0 texture, no-data
    /// bands (in every viseme, texture kept or NaN as in a capture, and in one viseme only),
    /// a NaN depth, infinite depths and texture, and a NaN field (blocks left to the other
    /// paths).
    fn smooth_library(n: usize, h: usize, w: usize) -> (Array3<f32>, Array4<f16>, Array4<f16>) {
        let mut depth = Array3::from_shape_fn((n, h, w), |(i, y, x)| {
            let step = if (x + 3 * i) % 23 < 7 && y % 13 < 9 { 12.0 } else { 0.0 };
            100.0 + step + (0.07 * x as f32 + 0.05 * y as f32 + i as f32).sin()
        });
        depth[[1, h / 2, w / 2]] = f32::NAN;
        // A no-data band (D NaN, texture finite) in every viseme, and one in a viseme only;
        // a NaN other than f32::NAN, which the reference path writes there.
        depth.slice_mut(s![.., h * 3 / 4 - 2..h * 3 / 4 + 2, ..]).fill(-f32::NAN);
        depth.slice_mut(s![1, 1..3, w / 3..]).fill(-f32::NAN);
        let mut rest = Array4::from_shape_fn((n, h, w, REST), |(i, y, x, k)| {
            let v = if (k == 0 || k == 3) && x % 20 < 6 && y % 3 != 0 { -0.0 } else { 0.5 + 0.56 * (0.09 * x as f32 - 0.13 * y as f32 + (i + k) as f32).sin() };
            f16::from_f32(v)
        });
        rest[[2, h / 3, w / 3, 2]] = f16::INFINITY;
        depth[[2, h / 4, w / 2]] = f32::INFINITY;
        depth[[1, h / 4, w / 2 + 1]] = f32::NEG_INFINITY;
        // Half of the band as a capture has it: W 0, texture NaN.
        rest.slice_mut(s![.., h * 3 / 4 - 2..h * 3 / 4 + 2, ..w / 2, 0]).fill(f16::ZERO);
        rest.slice_mut(s![.., h * 3 / 4 - 2..h * 3 / 4 + 2, ..w / 2, 1..]).fill(f16::NAN);
        let mut flows = Array4::from_shape_fn((n, h, w, 2), |(i, y, x, k)| {
            let (xf, yf, i) = (x as f32, y as f32, i as f32);
            let v = if i == 0.0 || x < w / 4 {
                0.0
            } else if k == 0 {
                2.7 * (0.05 * yf + 0.04 * xf + i).sin()
            } else {
                1.9 * (0.06 * xf - 0.03 * yf + 2.0 * i).cos()
            };
            // A band of rows where the field swings by pixels from one pixel to the next.
            let fast = if y % 17 == 5 { 6.0 * ((x * 7 + k * 3) % 5) as f32 } else { 0.0 };
            f16::from_f32(v + fast)
        });
        flows[[n - 1, h - 3, w - 5, 1]] = f16::NAN;
        (depth, rest, flows)
    }

    #[test]
    fn wide_blocks_are_the_reference_path() {
        #[cfg(target_arch = "x86_64")]
        let before = wide::BLOCKS.each_ref().map(|c| c.load(std::sync::atomic::Ordering::Relaxed));
        for (n, h, w) in [(5, 40, 77), (3, 9, 16)] {
            let (depth, rest, flows) = smooth_library(n, h, w);
            let lib = HalfLibrary { depth: depth.view(), rest: rest.view(), flows: flows.view() };
            let rows: Vec<Vec<f32>> = vec![
                vec![0.0, 1.0, 0.0],
                vec![0.3, 0.0, 0.7],
                vec![0.0, 0.5, 0.5],
                vec![0.2, 0.35, 0.45],
                vec![0.0, 0.6, 0.4],
            ];
            let mut wts = Array2::<f32>::zeros((rows.len() + (n > 3) as usize, n));
            for (f, r) in rows.iter().enumerate() {
                wts.row_mut(f).slice_mut(s![..3]).assign(&ndarray::arr1(r));
            }
            if n > 3 {
                wts.row_mut(rows.len()).assign(&ndarray::Array1::from_elem(n, 1.0 / n as f32));
            }
            let t = wts.dim().0;
            for blend in [Blend::default(), Blend { edge: 5.0, occlusion: f32::INFINITY }, Blend { edge: 5.0, occlusion: 8.0 }] {
                for confidence in [false, true] {
                    let run = |simd: Simd| {
                        let mut d = Array3::<f32>::zeros((t, h, w));
                        let mut r = Array4::<f32>::zeros((t, h, w, REST));
                        let mut f = Array4::<f32>::zeros((t, h, w, 2));
                        let mut d16 = Array3::<f32>::zeros((t, h, w));
                        let mut r16 = Array4::<f16>::from_elem((t, h, w, REST), f16::ZERO);
                        synthesize_half_into(&lib, wts.view(), true, blend, confidence, d.view_mut(), RestOut::Single(r.view_mut()), Some(f.view_mut()), simd).unwrap();
                        synthesize_half_into(&lib, wts.view(), true, blend, confidence, d16.view_mut(), RestOut::Half(r16.view_mut()), None, simd).unwrap();
                        (d, r, f, d16, r16)
                    };
                    let want = run(Simd::Scalar);
                    for simd in [Simd::Wide, Simd::Narrow] {
                        let got = run(simd);
                        let tag = format!("{n}x{h}x{w} {blend:?} confidence {confidence} {simd:?}");
                        // D bit for bit, NaN too.
                        assert!(got.0.iter().zip(want.0.iter()).all(|(&a, &b)| a.to_bits() == b.to_bits()), "D {tag}");
                        assert!(got.1.iter().zip(want.1.iter()).all(|(&a, &b)| same(a, b)), "rest {tag}");
                        assert!(got.2.iter().zip(want.2.iter()).all(|(&a, &b)| same(a, b)), "F^t {tag}");
                        assert!(got.3.iter().zip(want.3.iter()).all(|(&a, &b)| a.to_bits() == b.to_bits()), "D (f16 out) {tag}");
                        assert!(got.4.iter().zip(want.4.iter()).all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())), "f16 out {tag}");
                    }
                    // What the library is for: every rule is met somewhere.
                    assert!(want.0.iter().any(|v| v.is_nan()), "a NaN D reaches the output");
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512bw") && std::is_x86_feature_detected!("avx512vl") && std::is_x86_feature_detected!("avx512dq") {
            let after = wide::BLOCKS.each_ref().map(|c| c.load(std::sync::atomic::Ordering::Relaxed));
            let (made, left) = (after[0] - before[0], after[1] - before[1]);
            assert!(made > 2 * left && left > 0, "wide blocks made {made}, left {left}: both paths must be exercised");
        }
    }

    #[test]
    fn confidence_is_made_storable() {
        let (n, h, w) = (5, 13, 37);
        let (depth, rest, flows, _, _) = library(n, h, w);
        let wts = Array2::from_shape_vec((2, n), vec![0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.6, 0.4]).unwrap();
        let lib = HalfLibrary { depth: depth.view(), rest: rest.view(), flows: flows.view() };
        let blend = Blend { edge: 5.0, occlusion: f32::INFINITY };
        let run = |confidence: bool, simd: Simd| {
            let mut d = Array3::<f32>::zeros((2, h, w));
            let mut r = Array4::<f32>::zeros((2, h, w, REST));
            synthesize_half_into(&lib, wts.view(), true, blend, confidence, d.view_mut(), RestOut::Single(r.view_mut()), None, simd).unwrap();
            (d, r)
        };
        let (d, raw) = run(false, Simd::Wide);
        let (d2, conf) = run(true, Simd::Wide);
        let (_, slow) = run(true, Simd::Scalar);
        assert!(d.iter().zip(d2.iter()).all(|(&a, &b)| same(a, b)));
        assert!(conf.iter().zip(slow.iter()).all(|(&a, &b)| same(a, b)));
        let mut clipped = 0;
        for ((f, y, x), &dv) in d.indexed_iter() {
            let (c, rv) = (conf[[f, y, x, 0]], raw[[f, y, x, 0]]);
            let want = if rv.is_nan() || dv.is_nan() { 0.0 } else { rv.clamp(0.0, 1.0) };
            assert_eq!(c.to_bits(), want.to_bits());
            clipped += !(0.0..=1.0).contains(&rv) as usize;
            for k in 1..REST {
                assert!(same(conf[[f, y, x, k]], raw[[f, y, x, k]]));
            }
        }
        assert!(clipped > 0, "the library has confidences outside [0, 1] to clamp");
        assert!(conf.index_axis(Axis(3), 0).iter().all(|v| v.is_finite()));
    }

    #[test]
    fn f16_rounding_matches_f16c() {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("f16c") && std::is_x86_feature_detected!("avx2") {
            use std::arch::x86_64::*;
            let mut vals: Vec<f32> = (0..200_000u32).map(|i| f32::from_bits(i.wrapping_mul(2_654_435_761))).filter(|v| !v.is_nan()).collect();
            vals.extend([0.0, -0.0, 65504.0, 65520.0, 1e-8, 5.96e-8, 2.98e-8, 1.0 + 1.0 / 2048.0, 1.0 + 3.0 / 2048.0]);
            for chunk in vals.chunks(8) {
                let mut a = [0f32; 8];
                a[..chunk.len()].copy_from_slice(chunk);
                let mut hw = [f16::ZERO; 8];
                // SAFETY: AVX2 and F16C detected; eight values.
                unsafe {
                    <f16 as RestElem>::store8(hw.as_mut_ptr(), _mm256_loadu_ps(a.as_ptr()));
                }
                for k in 0..8 {
                    assert_eq!(hw[k].to_bits(), f16::from_f32(a[k]).to_bits(), "{}", a[k]);
                }
            }
            let mut h = vec![f16::ZERO; vals.len()];
            round_to_half(&vals, &mut h);
            assert!(h.iter().zip(&vals).all(|(a, &b)| a.to_bits() == f16::from_f32(b).to_bits()));
        }
    }

    #[test]
    fn half_library_rounds_like_from_f32() {
        let (n, h, w) = (3, 70, 29);
        let maps = Array4::from_shape_fn((n, h, w, 5), |(i, y, x, k)| ((i * 31 + y * 17 + x * 7 + k) as f32 * 0.0137).sin() * 3.0);
        let flows = Array4::from_shape_fn((n, h, w, 2), |(i, y, x, k)| ((i + y * 3 + x * 5 + k) as f32 * 0.011).cos() * 7.3);
        let (d, r, f) = half_library(maps.view(), flows.view()).unwrap();
        assert_eq!(d, maps.slice(s![.., .., .., 0]));
        for ((i, y, x, k), v) in r.indexed_iter() {
            assert_eq!(v.to_bits(), f16::from_f32(maps[[i, y, x, k + 1]]).to_bits());
        }
        for ((i, y, x, k), v) in f.indexed_iter() {
            assert_eq!(v.to_bits(), f16::from_f32(flows[[i, y, x, k]]).to_bits());
        }
        assert!(half_library(maps.slice(s![.., .., .., ..4]), flows.view()).is_err());
    }

    #[test]
    fn bad_input_is_refused() {
        let (depth, rest, flows, _, _) = library(5, 13, 37);
        let lib = HalfLibrary { depth: depth.view(), rest: rest.view(), flows: flows.view() };
        let ok = Array2::from_shape_vec((1, 5), vec![1.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
        let mut d = Array3::<f32>::zeros((1, 13, 37));
        let mut r = Array4::<f32>::zeros((1, 13, 37, REST));
        let bad = Array2::from_shape_vec((1, 5), vec![0.5, 0.6, 0.0, 0.0, 0.0]).unwrap();
        assert!(synthesize_half_into(&lib, bad.view(), true, Blend::default(), true, d.view_mut(), RestOut::Single(r.view_mut()), None, Simd::Wide).is_err());
        let mut wrong = Array4::<f32>::zeros((1, 13, 36, REST));
        assert!(synthesize_half_into(&lib, ok.view(), true, Blend::default(), true, d.view_mut(), RestOut::Single(wrong.view_mut()), None, Simd::Wide).is_err());
        let short = rest.slice(s![.., .., .., ..3]);
        let lib2 = HalfLibrary { rest: short, ..lib };
        assert!(synthesize_half_into(&lib2, ok.view(), true, Blend::default(), true, d.view_mut(), RestOut::Single(r.view_mut()), None, Simd::Wide).is_err());
        assert!(synthesize_half_into(&lib, ok.view(), true, Blend::default(), true, d.view_mut(), RestOut::Single(r.view_mut()), None, Simd::Wide).is_ok());
    }
}
