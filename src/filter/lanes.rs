//! The few vector operations the smoothing kernel is written in, for AVX-512, AVX2 with FMA,
//! and plain `f32`. Every operation is exactly rounded (add, sub, mul, div, fused
//! multiply-add), so the three give bitwise the same results: which one runs depends on the
//! CPU only, and a value never depends on its position within a vector.
//!
//! The kernel is generic over [`Lanes`] and `#[inline(always)]`; it is instantiated inside a
//! `#[target_feature]` function per backend, so the intrinsics inline into it.

/// A backend: `N` lanes of `f32` in a `V`, lane masks in an `M`.
///
/// # Safety
/// Every function is `unsafe`: the caller has checked that the CPU has the backend's
/// features, and pointers are valid for `N` values (`n` for the `_part` forms).
pub(super) trait Lanes {
    type V: Copy;
    type M: Copy;
    const N: usize;
    /// Accumulators a loop may keep in registers (about half the vector registers).
    const ACC: usize;
    /// Whether [`Lanes::window`] is a single cheap instruction (worth it over a load).
    const WINDOW: bool;
    unsafe fn splat(x: f32) -> Self::V;
    unsafe fn load(p: *const f32) -> Self::V;
    unsafe fn store(p: *mut f32, v: Self::V);
    /// The first `n < N` lanes; the others are 0.
    unsafe fn load_part(p: *const f32, n: usize) -> Self::V;
    unsafe fn store_part(p: *mut f32, v: Self::V, n: usize);
    /// A store that bypasses the cache, for output that is not read again soon; `p` aligned
    /// to `4 N` bytes. Needs a [`Lanes::fence`] before another thread reads the data.
    unsafe fn stream(p: *mut f32, v: Self::V);
    unsafe fn fence();
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn div(a: Self::V, b: Self::V) -> Self::V;
    /// `a * b + c` with one rounding.
    unsafe fn fma(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// Lanes that are not NaN.
    unsafe fn ordered(v: Self::V) -> Self::M;
    /// Lanes that are +-inf.
    unsafe fn infinite(v: Self::V) -> Self::M;
    /// Lanes with `a >= b` (false where either is NaN).
    unsafe fn ge(a: Self::V, b: Self::V) -> Self::M;
    unsafe fn and(a: Self::M, b: Self::M) -> Self::M;
    unsafe fn or(a: Self::M, b: Self::M) -> Self::M;
    unsafe fn all(m: Self::M) -> bool;
    unsafe fn any(m: Self::M) -> bool;
    unsafe fn yes() -> Self::M;
    unsafe fn no() -> Self::M;
    /// `v` where `m`, else 0.
    unsafe fn keep(m: Self::M, v: Self::V) -> Self::V;
    /// `a` where `m`, else `b`.
    unsafe fn select(m: Self::M, a: Self::V, b: Self::V) -> Self::V;
    /// Lanes `j .. j + N` of `a` followed by `b` (`j < N`).
    unsafe fn window(a: Self::V, b: Self::V, j: usize) -> Self::V;
    /// `a * b + c` with one rounding where `m`, else `c`.
    unsafe fn fma_where(m: Self::M, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// `a + b` where `m`, else `a`.
    unsafe fn add_where(m: Self::M, a: Self::V, b: Self::V) -> Self::V;
}

/// One lane: the fallback for CPUs without AVX2 and FMA, and other architectures.
pub(super) struct Scalar;

impl Lanes for Scalar {
    type V = f32;
    type M = bool;
    const N: usize = 1;
    const ACC: usize = 4;
    const WINDOW: bool = false;
    #[inline(always)]
    unsafe fn splat(x: f32) -> f32 {
        x
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> f32 {
        *p
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: f32) {
        *p = v
    }
    #[inline(always)]
    unsafe fn load_part(_: *const f32, _: usize) -> f32 {
        0.0
    }
    #[inline(always)]
    unsafe fn store_part(_: *mut f32, _: f32, _: usize) {}
    #[inline(always)]
    unsafe fn stream(p: *mut f32, v: f32) {
        *p = v
    }
    #[inline(always)]
    unsafe fn fence() {}
    #[inline(always)]
    unsafe fn sub(a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    unsafe fn add(a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    unsafe fn mul(a: f32, b: f32) -> f32 {
        a * b
    }
    #[inline(always)]
    unsafe fn div(a: f32, b: f32) -> f32 {
        a / b
    }
    #[inline(always)]
    unsafe fn fma(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
    #[inline(always)]
    unsafe fn ordered(v: f32) -> bool {
        !v.is_nan()
    }
    #[inline(always)]
    unsafe fn infinite(v: f32) -> bool {
        v.is_infinite()
    }
    #[inline(always)]
    unsafe fn ge(a: f32, b: f32) -> bool {
        a >= b
    }
    #[inline(always)]
    unsafe fn and(a: bool, b: bool) -> bool {
        a & b
    }
    #[inline(always)]
    unsafe fn or(a: bool, b: bool) -> bool {
        a | b
    }
    #[inline(always)]
    unsafe fn all(m: bool) -> bool {
        m
    }
    #[inline(always)]
    unsafe fn any(m: bool) -> bool {
        m
    }
    #[inline(always)]
    unsafe fn yes() -> bool {
        true
    }
    #[inline(always)]
    unsafe fn no() -> bool {
        false
    }
    #[inline(always)]
    unsafe fn keep(m: bool, v: f32) -> f32 {
        if m {
            v
        } else {
            0.0
        }
    }
    #[inline(always)]
    unsafe fn select(m: bool, a: f32, b: f32) -> f32 {
        if m {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    unsafe fn window(a: f32, b: f32, j: usize) -> f32 {
        if j == 0 {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    unsafe fn fma_where(m: bool, a: f32, b: f32, c: f32) -> f32 {
        if m {
            a.mul_add(b, c)
        } else {
            c
        }
    }
    #[inline(always)]
    unsafe fn add_where(m: bool, a: f32, b: f32) -> f32 {
        if m {
            a + b
        } else {
            a
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) use x86::{Avx2, Avx512};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Lanes;
    use std::arch::x86_64::*;

    // Unaligned loads and stores through packed wrappers rather than `_mm*_loadu_ps`, which
    // go through `ptr::read_unaligned` and, in builds with debug assertions (the dev
    // profile), a precondition check and a round trip through the stack on every load.
    #[derive(Clone, Copy)]
    #[repr(C, packed)]
    struct Packed512(__m512);
    #[derive(Clone, Copy)]
    #[repr(C, packed)]
    struct Packed256(__m256);

    /// 16 lanes in a zmm register, masks in a k register (AVX-512F).
    pub(in crate::filter) struct Avx512;

    impl Lanes for Avx512 {
        type V = __m512;
        type M = __mmask16;
        const N: usize = 16;
        const ACC: usize = 16;
        const WINDOW: bool = true;
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m512 {
            _mm512_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m512 {
            (*(p as *const Packed512)).0
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m512) {
            *(p as *mut Packed512) = Packed512(v)
        }
        #[inline(always)]
        unsafe fn load_part(p: *const f32, n: usize) -> __m512 {
            _mm512_maskz_loadu_ps(((1u32 << n) - 1) as __mmask16, p)
        }
        #[inline(always)]
        unsafe fn store_part(p: *mut f32, v: __m512, n: usize) {
            _mm512_mask_storeu_ps(p, ((1u32 << n) - 1) as __mmask16, v)
        }
        #[inline(always)]
        unsafe fn stream(p: *mut f32, v: __m512) {
            _mm512_stream_ps(p, v)
        }
        #[inline(always)]
        unsafe fn fence() {
            _mm_sfence()
        }
        #[inline(always)]
        unsafe fn sub(a: __m512, b: __m512) -> __m512 {
            _mm512_sub_ps(a, b)
        }
        #[inline(always)]
        unsafe fn add(a: __m512, b: __m512) -> __m512 {
            _mm512_add_ps(a, b)
        }
        #[inline(always)]
        unsafe fn mul(a: __m512, b: __m512) -> __m512 {
            _mm512_mul_ps(a, b)
        }
        #[inline(always)]
        unsafe fn div(a: __m512, b: __m512) -> __m512 {
            _mm512_div_ps(a, b)
        }
        #[inline(always)]
        unsafe fn fma(a: __m512, b: __m512, c: __m512) -> __m512 {
            _mm512_fmadd_ps(a, b, c)
        }
        #[inline(always)]
        unsafe fn ordered(v: __m512) -> __mmask16 {
            _mm512_cmp_ps_mask::<_CMP_ORD_Q>(v, v)
        }
        #[inline(always)]
        unsafe fn infinite(v: __m512) -> __mmask16 {
            _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(_mm512_abs_ps(v), _mm512_set1_ps(f32::INFINITY))
        }
        #[inline(always)]
        unsafe fn ge(a: __m512, b: __m512) -> __mmask16 {
            _mm512_cmp_ps_mask::<_CMP_GE_OQ>(a, b)
        }
        #[inline(always)]
        unsafe fn and(a: __mmask16, b: __mmask16) -> __mmask16 {
            a & b
        }
        #[inline(always)]
        unsafe fn or(a: __mmask16, b: __mmask16) -> __mmask16 {
            a | b
        }
        #[inline(always)]
        unsafe fn all(m: __mmask16) -> bool {
            m == 0xffff
        }
        #[inline(always)]
        unsafe fn any(m: __mmask16) -> bool {
            m != 0
        }
        #[inline(always)]
        unsafe fn yes() -> __mmask16 {
            0xffff
        }
        #[inline(always)]
        unsafe fn no() -> __mmask16 {
            0
        }
        #[inline(always)]
        unsafe fn keep(m: __mmask16, v: __m512) -> __m512 {
            _mm512_maskz_mov_ps(m, v)
        }
        #[inline(always)]
        unsafe fn select(m: __mmask16, a: __m512, b: __m512) -> __m512 {
            _mm512_mask_blend_ps(m, b, a)
        }
        #[inline(always)]
        unsafe fn window(a: __m512, b: __m512, j: usize) -> __m512 {
            let idx = _mm512_add_epi32(_mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15), _mm512_set1_epi32(j as i32));
            _mm512_permutex2var_ps(a, idx, b)
        }
        #[inline(always)]
        unsafe fn fma_where(m: __mmask16, a: __m512, b: __m512, c: __m512) -> __m512 {
            _mm512_mask3_fmadd_ps(a, b, c, m)
        }
        #[inline(always)]
        unsafe fn add_where(m: __mmask16, a: __m512, b: __m512) -> __m512 {
            _mm512_mask_add_ps(a, m, a, b)
        }
    }

    /// 8 lanes in a ymm register, masks as all-ones lanes (AVX2 and FMA).
    pub(in crate::filter) struct Avx2;

    #[inline(always)]
    unsafe fn first(n: usize) -> __m256i {
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lane)
    }

    impl Lanes for Avx2 {
        type V = __m256;
        type M = __m256;
        const N: usize = 8;
        const ACC: usize = 8;
        const WINDOW: bool = false;
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m256 {
            _mm256_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            (*(p as *const Packed256)).0
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256) {
            *(p as *mut Packed256) = Packed256(v)
        }
        #[inline(always)]
        unsafe fn load_part(p: *const f32, n: usize) -> __m256 {
            _mm256_maskload_ps(p, first(n))
        }
        #[inline(always)]
        unsafe fn store_part(p: *mut f32, v: __m256, n: usize) {
            _mm256_maskstore_ps(p, first(n), v)
        }
        #[inline(always)]
        unsafe fn stream(p: *mut f32, v: __m256) {
            _mm256_stream_ps(p, v)
        }
        #[inline(always)]
        unsafe fn fence() {
            _mm_sfence()
        }
        #[inline(always)]
        unsafe fn sub(a: __m256, b: __m256) -> __m256 {
            _mm256_sub_ps(a, b)
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            _mm256_add_ps(a, b)
        }
        #[inline(always)]
        unsafe fn mul(a: __m256, b: __m256) -> __m256 {
            _mm256_mul_ps(a, b)
        }
        #[inline(always)]
        unsafe fn div(a: __m256, b: __m256) -> __m256 {
            _mm256_div_ps(a, b)
        }
        #[inline(always)]
        unsafe fn fma(a: __m256, b: __m256, c: __m256) -> __m256 {
            _mm256_fmadd_ps(a, b, c)
        }
        #[inline(always)]
        unsafe fn ordered(v: __m256) -> __m256 {
            _mm256_cmp_ps::<_CMP_ORD_Q>(v, v)
        }
        #[inline(always)]
        unsafe fn infinite(v: __m256) -> __m256 {
            let abs = _mm256_and_ps(v, _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff)));
            _mm256_cmp_ps::<_CMP_EQ_OQ>(abs, _mm256_set1_ps(f32::INFINITY))
        }
        #[inline(always)]
        unsafe fn ge(a: __m256, b: __m256) -> __m256 {
            _mm256_cmp_ps::<_CMP_GE_OQ>(a, b)
        }
        #[inline(always)]
        unsafe fn and(a: __m256, b: __m256) -> __m256 {
            _mm256_and_ps(a, b)
        }
        #[inline(always)]
        unsafe fn or(a: __m256, b: __m256) -> __m256 {
            _mm256_or_ps(a, b)
        }
        #[inline(always)]
        unsafe fn all(m: __m256) -> bool {
            _mm256_movemask_ps(m) == 0xff
        }
        #[inline(always)]
        unsafe fn any(m: __m256) -> bool {
            _mm256_movemask_ps(m) != 0
        }
        #[inline(always)]
        unsafe fn yes() -> __m256 {
            _mm256_castsi256_ps(_mm256_set1_epi32(-1))
        }
        #[inline(always)]
        unsafe fn no() -> __m256 {
            _mm256_setzero_ps()
        }
        #[inline(always)]
        unsafe fn keep(m: __m256, v: __m256) -> __m256 {
            _mm256_and_ps(m, v)
        }
        #[inline(always)]
        unsafe fn select(m: __m256, a: __m256, b: __m256) -> __m256 {
            _mm256_blendv_ps(b, a, m)
        }
        #[inline(always)]
        unsafe fn window(a: __m256, b: __m256, j: usize) -> __m256 {
            let idx = _mm256_add_epi32(_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_epi32(j as i32));
            let low = _mm256_permutevar8x32_ps(a, idx);
            let high = _mm256_permutevar8x32_ps(b, idx);
            _mm256_blendv_ps(low, high, _mm256_castsi256_ps(_mm256_cmpgt_epi32(idx, _mm256_set1_epi32(7))))
        }
        #[inline(always)]
        unsafe fn fma_where(m: __m256, a: __m256, b: __m256, c: __m256) -> __m256 {
            _mm256_blendv_ps(c, _mm256_fmadd_ps(a, b, c), m)
        }
        #[inline(always)]
        unsafe fn add_where(m: __m256, a: __m256, b: __m256) -> __m256 {
            _mm256_blendv_ps(a, _mm256_add_ps(a, b), m)
        }
    }
}
