//! The work of [`super::smooth`], one strip of output rows at a time, for every frame.
//!
//! Per strip, each source frame's rows (with the y halo) become value and weight channels,
//! are convolved down the columns and along the rows into one slot of a ring of
//! `min(2 rt + 4, T)` spatially smoothed frames; as soon as the ring holds the frames the
//! next 4 output frames need, the temporal pass sums them, divides and writes the output
//! rows. So
//! the input is read about once, the output written once, and all else stays in the core's
//! cache (the strip height is chosen for that). The weight channel is not convolved for
//! frames whose strip has no NaN and no weights (it is 1 there), and an output frame whose
//! every source frame is like that skips the division. Without weights and with rows a
//! whole number of vectors long, the channels are not written out at all: the y pass reads
//! the input rows and leaves NaN samples out with lane masks. Where the output's rows are
//! contiguous at a common alignment (a fresh output, or any C-ordered out= whose row and frame
//! strides are whole 64-byte units), the temporal pass divides and stores straight from its
//! accumulators, from each row's first vector boundary on; otherwise it goes through a row
//! buffer.

use ndarray::{ArrayViewMut3, Axis};

#[cfg(target_arch = "x86_64")]
use super::lanes::{Avx2, Avx512};
use super::lanes::{Lanes, Scalar};
use super::Border;

/// Row length of every internal buffer: a multiple of every backend's lane count.
fn stride(w: usize) -> usize {
    w.div_ceil(16) * 16
}

/// One [`super::smooth`] call: its input (standard layout), kernels and options.
pub(super) struct Job<'a> {
    pub stack: &'a [f32],
    pub weights: Option<&'a [f32]>,
    /// (T, H, W).
    pub dim: (usize, usize, usize),
    /// Full kernels (length 2 r + 1) for t, y and x.
    pub kt: Vec<f32>,
    pub ky: Vec<f32>,
    pub kx: Vec<f32>,
    pub border: Border,
    pub offset: f32,
    pub min_weight: f32,
}

/// Rows per strip: the ring of a strip fills about 1.5 MiB (of a core's 2 MiB of L2 on the
/// machines this was tuned on; for sigma_t = 1, 12 frames of 32 rows of 512, so a 512-row
/// stack makes 16 strips, an even split over 2 threads; 1.25 MiB measured the same, 1.75 MiB
/// slower), and strips are of even height. Chosen from the shape and kernel only; the results do not depend on it at all.
pub(super) fn strip_rows(dim: (usize, usize, usize), rt: usize, ry: usize) -> usize {
    let (t_len, h, w) = dim;
    let per_row = (2 * rt + T_GROUP).min(t_len) * stride(w) * 2 * std::mem::size_of::<f32>();
    let s = ((3 << 19) / per_row).max(2 * ry).clamp(4, 64).min(h);
    h.div_ceil(h.div_ceil(s))
}

/// What the strips saw in their input that makes the call fail.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Seen {
    pub inf: bool,
    pub bad_weight: bool,
}

impl std::ops::BitOr for Seen {
    type Output = Seen;
    fn bitor(self, o: Seen) -> Seen {
        Seen { inf: self.inf | o.inf, bad_weight: self.bad_weight | o.bad_weight }
    }
}

/// The buffers of one worker, reused across its strips.
#[derive(Default)]
pub(super) struct Scratch {
    /// Value and weight channels of a frame's strip rows and halo, (rows + 2 ry) x stride.
    conv_num: Vec<f32>,
    conv_den: Vec<f32>,
    /// One row after the y pass, with rx of border on either side, for the x pass.
    line_num: Vec<f32>,
    line_den: Vec<f32>,
    /// The ring: slots of rows x stride, and which frame each holds.
    slot_num: Vec<f32>,
    slot_den: Vec<f32>,
    slot_frame: Vec<Option<usize>>,
    /// The slot's strip had no NaN and no weights: its weight channel was not computed.
    slot_clean: Vec<bool>,
    /// ... and has since been filled with 1.
    slot_ones: Vec<bool>,
    offs_y: Vec<usize>,
    /// Where each row of the strip and halo starts in the input (the y pass reads it there).
    offs_raw: Vec<usize>,
    offs_x: Vec<usize>,
    /// The x pass's border samples: see [`extension_sources`].
    ext_src: Vec<usize>,
    offs_t: Vec<usize>,
    frames_t: Vec<usize>,
    /// The temporal pass of one row.
    row_num: Vec<f32>,
    row_den: Vec<f32>,
    /// An output row, when the output's rows are not contiguous.
    row_out: Vec<f32>,
}

/// Which [`Lanes`] backend this CPU runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Backend {
    Scalar,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Backend {
    pub(super) fn detect() -> Backend {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx2")
                && std::is_x86_feature_detected!("fma")
            {
                return Backend::Avx512;
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Backend::Avx2;
            }
        }
        Backend::Scalar
    }
}

/// Smooths output rows `y0 .. y0 + out.dim().1` of every frame into `out` (T, rows, W).
pub(super) fn strip(job: &Job, backend: Backend, y0: usize, out: ArrayViewMut3<f32>, sc: &mut Scratch) -> Seen {
    match backend {
        // SAFETY: the backend was detected on this CPU.
        #[cfg(target_arch = "x86_64")]
        Backend::Avx512 => unsafe { strip_avx512(job, y0, out, sc) },
        #[cfg(target_arch = "x86_64")]
        Backend::Avx2 => unsafe { strip_avx2(job, y0, out, sc) },
        Backend::Scalar => strip_with::<Scalar>(job, y0, out, sc),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn strip_avx512(job: &Job, y0: usize, out: ArrayViewMut3<f32>, sc: &mut Scratch) -> Seen {
    strip_with::<Avx512>(job, y0, out, sc)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn strip_avx2(job: &Job, y0: usize, out: ArrayViewMut3<f32>, sc: &mut Scratch) -> Seen {
    strip_with::<Avx2>(job, y0, out, sc)
}

/// For `O` consecutive outputs and `C` channels: `dst[ch][o * dst_stride + c] = sum_j
/// k[j - o] src[ch][offs[j] + c]` (`k` taken as 0 outside its length), taps in order, for
/// `c < n` (a multiple of the lane count), with `offs.len() = k.len() + O - 1`. Every pass of
/// the kernel is this, with lines at different offsets. Several outputs share each load (the
/// y pass makes 8 rows at once, the t pass 4 frames), each output gets only the taps of its
/// own kernel (see [`for_each_tap`]), and many accumulators keep both FMA units busy.
#[inline(always)]
fn weighted_sums<B: Lanes, const C: usize, const O: usize>(
    k: &[f32],
    src: [&[f32]; C],
    offs: &[usize],
    n: usize,
    dst: [&mut [f32]; C],
    dst_stride: usize,
) {
    let lanes = B::N;
    let per = (B::ACC / (C * O)).max(1);
    assert!(C * O <= 16 && offs.len() == k.len() + O - 1 && n.is_multiple_of(lanes));
    assert!(dst.iter().all(|d| (O - 1) * dst_stride + n <= d.len()));
    assert!(src.iter().all(|s| offs.iter().all(|&o| o + n <= s.len())));
    let sp = src.map(|s| s.as_ptr());
    let dp = dst.map(|d| d.as_mut_ptr());
    let mut c = 0;
    // SAFETY: every load is at src[ch][offs[j] + c + i] with c + i < n (asserted in bounds)
    // and every store at dst[ch][o * dst_stride + c + i], c + i < n (asserted); the
    // backend's features were checked by the caller.
    unsafe {
        while c + per * lanes <= n {
            match per {
                16 => sums_block::<B, C, O, 16>(k, sp, offs, c, dp, dst_stride),
                8 => sums_block::<B, C, O, 8>(k, sp, offs, c, dp, dst_stride),
                4 => sums_block::<B, C, O, 4>(k, sp, offs, c, dp, dst_stride),
                2 => sums_block::<B, C, O, 2>(k, sp, offs, c, dp, dst_stride),
                _ => sums_block::<B, C, O, 1>(k, sp, offs, c, dp, dst_stride),
            }
            c += per * lanes;
        }
        while c < n {
            sums_block::<B, C, O, 1>(k, sp, offs, c, dp, dst_stride);
            c += lanes;
        }
    }
}

/// Calls `$tap(j, lo, hi)` for every tap `j` of a block of `O` outputs, with the outputs
/// `lo .. hi` that tap `j` reaches (`0 <= j - o < k.len()`), in increasing `j`. Outputs only
/// get the taps of their own kernel (the padding zeros of a window of `k.len() + O - 1`
/// taps would add exactly nothing, at a third of the y pass's arithmetic); the first and last
/// `O - 1` taps are spelled out so that `lo` and `hi` are constants there and every
/// accumulator stays in a register.
macro_rules! for_each_tap {
    ($o:expr, $k_len:expr, ($j:ident, $lo:ident, $hi:ident, $inside:ident) => $body:block) => {{
        let o_: usize = $o;
        let k_len: usize = $k_len;
        if k_len + 1 < o_ {
            // Short kernels: every output at every tap, with weight 0 off its kernel.
            for $j in 0..k_len + o_ - 1 {
                let ($lo, $hi, $inside) = (0, o_, false);
                $body
            }
        } else {
            for_each_tap!(@ramp o_, k_len, ($j, $lo, $hi, $inside) => $body, 0 1 2 3 4 5 6 7 8 9 10 11 12 13 14);
        }
    }};
    (@ramp $o:ident, $k_len:ident, ($j:ident, $lo:ident, $hi:ident, $inside:ident) => $body:block, $($n:literal)*) => {{
        $( if $n + 1 < $o {
            let ($j, $lo, $hi, $inside) = ($n, 0, $n + 1, true);
            $body
        } )*
        for $j in $o - 1..$k_len {
            let ($lo, $hi, $inside) = (0, $o, true);
            $body
        }
        $( if $n + 1 < $o {
            let ($j, $lo, $hi, $inside) = ($k_len + $n, $n + 1, $o, true);
            $body
        } )*
    }};
}

/// The weight of tap `j` for output `o`: `k[j - o]`, 0 off the kernel; `inside`: `j - o` is
/// known to be within the kernel.
#[inline(always)]
fn tap_weight(k: &[f32], j: usize, o: usize, inside: bool) -> f32 {
    if inside {
        debug_assert!(o <= j && j - o < k.len());
        // SAFETY: `for_each_tap` gives `inside` only for outputs that tap j reaches.
        unsafe { *k.get_unchecked(j - o) }
    } else {
        j.checked_sub(o).and_then(|i| k.get(i)).copied().unwrap_or(0.0)
    }
}

/// One block of [`weighted_sums`]: `PER` vectors from column `c` on, per output and channel.
///
/// # Safety
/// As in [`weighted_sums`], which checks the bounds.
#[inline(always)]
unsafe fn sums_block<B: Lanes, const C: usize, const O: usize, const PER: usize>(
    k: &[f32],
    sp: [*const f32; C],
    offs: &[usize],
    c: usize,
    dp: [*mut f32; C],
    dst_stride: usize,
) {
    let lanes = B::N;
    let a = sums_acc::<B, C, O, PER>(k, sp, offs, c);
    for o in 0..O {
        for ch in 0..C {
            for i in 0..PER {
                B::store(dp[ch].wrapping_add(o * dst_stride + c + i * lanes), a[(o * C + ch) * PER + i]);
            }
        }
    }
}

/// The sums of one block of [`weighted_sums`], in registers: `a[(o * C + ch) * PER + i]` is
/// output `o`, channel `ch`, vector `i` from column `c` on.
///
/// # Safety
/// As in [`weighted_sums`] (loads only).
#[inline(always)]
unsafe fn sums_acc<B: Lanes, const C: usize, const O: usize, const PER: usize>(k: &[f32], sp: [*const f32; C], offs: &[usize], c: usize) -> [B::V; 16] {
    let lanes = B::N;
    let mut a = [B::splat(0.0); 16];
    for_each_tap!(O, k.len(), (j, lo, hi, inside) => {
        let off = offs[j];
        for ch in 0..C {
            let p = sp[ch].wrapping_add(off + c);
            for i in 0..PER {
                let x = B::load(p.wrapping_add(i * lanes));
                for o in lo..hi {
                    let slot = (o * C + ch) * PER + i;
                    a[slot] = B::fma(B::splat(tap_weight(k, j, o, inside)), x, a[slot]);
                }
            }
        }
    });
    a
}

/// Output `o`'s vector `i` of a [`sums_acc`] block of `per` vectors: as [`output`].
///
/// # Safety
/// The backend's features present.
#[inline(always)]
unsafe fn t_value<B: Lanes, const C: usize>(a: &[B::V; 16], o: usize, i: usize, per: usize, off: B::V, min_w: B::V) -> B::V {
    let n = a[o * C * per + i];
    if C == 1 {
        B::add(n, off)
    } else {
        let d = a[(o * C + 1) * per + i];
        B::select(B::ge(d, min_w), B::add(B::div(n, d), off), B::splat(f32::NAN))
    }
}

/// The temporal pass fused with the division and the store: the output rows `out[o]` (`w`
/// long each, all at the same offset from a vector boundary) of `O` consecutive frames from
/// the smoothed value channel `src[0]` and, with `C = 2`, weight channel `src[1]` (taps as in
/// [`weighted_sums`], then as [`output`]: bitwise what `weighted_sums` and [`finish_row`]
/// give). The sums are formed at the output's vector boundaries, so that every full vector is
/// a streaming store straight from the accumulators; the part before the first boundary and
/// after the last are masked stores. Loads may reach one vector past a row's end (into the
/// next row, or the padding after the ring): those lanes are not stored.
#[inline(always)]
fn fused_t_rows<B: Lanes, const C: usize, const O: usize>(
    k: &[f32],
    src: [&[f32]; C],
    offs: &[usize],
    w: usize,
    offset: f32,
    min_weight: f32,
    out: [*mut f32; O],
) {
    let lanes = B::N;
    let per = (B::ACC / (C * O)).max(1);
    assert!(C * O <= 16 && (1..=2).contains(&C) && offs.len() == k.len() + O - 1 && w > 0);
    assert!(src.iter().all(|s| offs.iter().all(|&o| o + w + lanes <= s.len())));
    let align = 4 * lanes;
    let head = ((align - out[0] as usize % align) % align / 4).min(w);
    assert!(out.iter().all(|&p| p as usize % align == out[0] as usize % align));
    let sp = src.map(|s| s.as_ptr());
    // SAFETY: every vector loaded starts at src[ch][offs[j] + c] with c < w, so ends below
    // offs[j] + w + N (asserted in bounds); stores within out[o][..w] (the caller's rows, `w`
    // long): streams of whole vectors at c >= head with c + N <= w (aligned), masked stores of
    // the first `head` and the last `w - c` lanes; features checked by the caller.
    unsafe {
        let (off, min_w) = (B::splat(offset), B::splat(min_weight));
        let value = |a: &[B::V; 16], o: usize, i: usize, p: usize| t_value::<B, C>(a, o, i, p, off, min_w);
        if head > 0 {
            let a = sums_acc::<B, C, O, 1>(k, sp, offs, 0);
            for o in 0..O {
                B::store_part(out[o], value(&a, o, 0, 1), head);
            }
        }
        let mut c = head;
        macro_rules! blocks {
            ($per:literal) => {
                while c + $per * lanes <= w {
                    let a = sums_acc::<B, C, O, $per>(k, sp, offs, c);
                    for o in 0..O {
                        for i in 0..$per {
                            B::stream(out[o].wrapping_add(c + i * lanes), value(&a, o, i, $per));
                        }
                    }
                    c += $per * lanes;
                }
            };
        }
        match per {
            16 => blocks!(16),
            8 => blocks!(8),
            4 => blocks!(4),
            2 => blocks!(2),
            _ => {}
        }
        blocks!(1);
        if c < w {
            let a = sums_acc::<B, C, O, 1>(k, sp, offs, c);
            for o in 0..O {
                B::store_part(out[o].wrapping_add(c), value(&a, o, 0, 1), w - c);
            }
        }
    }
}

/// The first index of `v` at a 64-byte boundary (`v` has 16 values of room for it).
fn aligned_start(v: &[f32]) -> usize {
    (64 - v.as_ptr() as usize % 64) % 64 / 4
}

/// The x pass: `dst[ch][c] = sum_j k[j] src[ch][c + j]` for `c < n`, taps in order (so
/// bitwise what [`weighted_sums`] gives). On backends with [`Lanes::WINDOW`], every tap of a
/// vector is taken from the two vectors loaded at `c` and `c + N` rather than by a load of
/// its own: unaligned loads of a whole cache line, one per tap and channel, are what limit
/// the plain form.
#[inline(always)]
fn x_pass<B: Lanes, const C: usize>(k: &[f32], src: [&[f32]; C], offs: &[usize], n: usize, dst: [&mut [f32]; C]) {
    let lanes = B::N;
    if !(B::WINDOW && k.len() <= lanes + 1) {
        return weighted_sums::<B, C, 1>(k, src, offs, n, dst, 0);
    }
    assert!(n.is_multiple_of(lanes) && C <= 2);
    assert!(src.iter().all(|s| n + lanes <= s.len()) && dst.iter().all(|d| n <= d.len()));
    let sp = src.map(|s| s.as_ptr());
    let dp = dst.map(|d| d.as_mut_ptr());
    let mut c = 0;
    // SAFETY: loads at src[ch][c + i N .. + N] with c + i N <= n (asserted in bounds), stores
    // at dst[ch][c + i N .. + N] with c + i N < n; the backend's features were checked by the
    // caller.
    unsafe {
        while c + WINDOW_PER * lanes <= n {
            window_block::<B, C, WINDOW_PER>(k, sp, c, dp);
            c += WINDOW_PER * lanes;
        }
        while c < n {
            window_block::<B, C, 1>(k, sp, c, dp);
            c += lanes;
        }
    }
}

/// Output vectors per channel that [`x_pass`] makes at once.
const WINDOW_PER: usize = 4;

/// # Safety
/// As in [`x_pass`], which checks the bounds.
#[inline(always)]
unsafe fn window_block<B: Lanes, const C: usize, const P: usize>(k: &[f32], sp: [*const f32; C], c: usize, dp: [*mut f32; C]) {
    let lanes = B::N;
    let zero = B::splat(0.0);
    let mut v = [[zero; WINDOW_PER + 1]; C];
    for ch in 0..C {
        for i in 0..=P {
            v[ch][i] = B::load(sp[ch].wrapping_add(c + i * lanes));
        }
    }
    let mut a = [[zero; WINDOW_PER]; C];
    for (j, &kj) in k.iter().enumerate() {
        let w = B::splat(kj);
        for ch in 0..C {
            for i in 0..P {
                let x = if j == 0 {
                    v[ch][i]
                } else if j == lanes {
                    v[ch][i + 1]
                } else {
                    B::window(v[ch][i], v[ch][i + 1], j)
                };
                a[ch][i] = B::fma(w, x, a[ch][i]);
            }
        }
    }
    for ch in 0..C {
        for i in 0..P {
            B::store(dp[ch].wrapping_add(c + i * lanes), a[ch][i]);
        }
    }
}

/// The y pass straight from the input (no weights, rows a whole number of vectors long):
/// as [`weighted_sums`] with one source, of `src[offs[j] + c] - offset`, into `dst[0]`;
/// with `MASKED`, NaN samples are left out of it and the sum of the weights of the others
/// goes to `dst[1]` (bitwise the sums of the converted value and weight channels).
#[inline(always)]
fn raw_sums<B: Lanes, const O: usize, const MASKED: bool>(
    k: &[f32],
    src: &[f32],
    offs: &[usize],
    n: usize,
    offset: f32,
    dst: [&mut [f32]; 2],
    dst_stride: usize,
) {
    let lanes = B::N;
    let channels = 1 + MASKED as usize;
    let per = (B::ACC / (channels * O)).max(1);
    assert!(channels * O <= 16 && offs.len() == k.len() + O - 1 && n.is_multiple_of(lanes));
    assert!(dst.iter().take(channels).all(|d| (O - 1) * dst_stride + n <= d.len()));
    assert!(offs.iter().all(|&o| o + n <= src.len()));
    let sp = src.as_ptr();
    let dp = dst.map(|d| d.as_mut_ptr());
    let mut c = 0;
    // SAFETY: loads at src[offs[j] + c + i] with c + i < n (asserted in bounds), stores at
    // dst[ch][o * dst_stride + c + i] for the channels used, c + i < n (asserted); features
    // checked by the caller.
    unsafe {
        let off = B::splat(offset);
        while c + per * lanes <= n {
            match per {
                16 => raw_block::<B, O, MASKED, 16>(k, sp, offs, c, off, dp, dst_stride),
                8 => raw_block::<B, O, MASKED, 8>(k, sp, offs, c, off, dp, dst_stride),
                4 => raw_block::<B, O, MASKED, 4>(k, sp, offs, c, off, dp, dst_stride),
                2 => raw_block::<B, O, MASKED, 2>(k, sp, offs, c, off, dp, dst_stride),
                _ => raw_block::<B, O, MASKED, 1>(k, sp, offs, c, off, dp, dst_stride),
            }
            c += per * lanes;
        }
        while c < n {
            raw_block::<B, O, MASKED, 1>(k, sp, offs, c, off, dp, dst_stride);
            c += lanes;
        }
    }
}

/// # Safety
/// As in [`raw_sums`], which checks the bounds.
#[inline(always)]
unsafe fn raw_block<B: Lanes, const O: usize, const MASKED: bool, const PER: usize>(
    k: &[f32],
    sp: *const f32,
    offs: &[usize],
    c: usize,
    off: B::V,
    dp: [*mut f32; 2],
    dst_stride: usize,
) {
    let lanes = B::N;
    let zero = B::splat(0.0);
    let mut a = [zero; 16];
    let mut d = [zero; 16];
    for_each_tap!(O, k.len(), (j, lo, hi, inside) => {
        let p = sp.wrapping_add(offs[j] + c);
        for i in 0..PER {
            let x = B::load(p.wrapping_add(i * lanes));
            let v = B::sub(x, off);
            if MASKED {
                let m = B::ordered(x);
                for o in lo..hi {
                    let w = B::splat(tap_weight(k, j, o, inside));
                    a[o * PER + i] = B::fma_where(m, w, v, a[o * PER + i]);
                    d[o * PER + i] = B::add_where(m, d[o * PER + i], w);
                }
            } else {
                for o in lo..hi {
                    a[o * PER + i] = B::fma(B::splat(tap_weight(k, j, o, inside)), v, a[o * PER + i]);
                }
            }
        }
    });
    for o in 0..O {
        for i in 0..PER {
            B::store(dp[0].wrapping_add(o * dst_stride + c + i * lanes), a[o * PER + i]);
            if MASKED {
                B::store(dp[1].wrapping_add(o * dst_stride + c + i * lanes), d[o * PER + i]);
            }
        }
    }
}

/// Notes in `seen` whether the input row `src` has NaN or inf (as [`convert_row`] does).
#[inline(always)]
fn scan_row<B: Lanes>(src: &[f32], seen: &mut RowSeen<B>) {
    let (w, lanes) = (src.len(), B::N);
    // SAFETY: full vectors while c + lanes <= w, then the first w - c lanes; features
    // checked by the caller.
    unsafe {
        let (mut ordered, mut inf) = (seen.ordered, seen.inf);
        let mut c = 0;
        while c < w {
            let part = (w - c < lanes).then_some(w - c);
            let v = load_upto::<B>(src.as_ptr().wrapping_add(c), part);
            ordered = B::and(ordered, B::ordered(v));
            inf = B::or(inf, B::infinite(v));
            c += lanes;
        }
        seen.ordered = ordered;
        seen.inf = inf;
    }
}

/// Masks of what a row conversion saw: every sample ordered (not NaN), any inf, every weight
/// >= 0, any infinite weight.
struct RowSeen<B: Lanes> {
    ordered: B::M,
    inf: B::M,
    weight_ok: B::M,
    weight_inf: B::M,
}

/// A full vector at `p`, or its first `part` lanes.
///
/// # Safety
/// `p` valid for that many values; the backend's features present.
#[inline(always)]
unsafe fn load_upto<B: Lanes>(p: *const f32, part: Option<usize>) -> B::V {
    match part {
        Some(n) => B::load_part(p, n),
        None => B::load(p),
    }
}

/// Value and weight channels of one input row (`w` samples, weights alike) into `num` and
/// `den` (`stride` long; lanes past `w` get finite filler).
#[inline(always)]
fn convert_row<B: Lanes>(src: &[f32], weights: Option<&[f32]>, offset: f32, num: &mut [f32], den: &mut [f32], seen: &mut RowSeen<B>) {
    let w = src.len();
    let lanes = B::N;
    assert!(num.len() >= w.div_ceil(lanes) * lanes && den.len() == num.len());
    assert!(weights.is_none_or(|x| x.len() == w));
    let (np, dp) = (num.as_mut_ptr(), den.as_mut_ptr());
    // SAFETY: loads within src/weights (full vectors while c + lanes <= w, then the first
    // w - c lanes), stores within num/den (asserted long enough); features checked by the caller.
    unsafe {
        let off = B::splat(offset);
        let (zero, one) = (B::splat(0.0), B::splat(1.0));
        // In registers while the row is converted.
        let (mut ordered, mut inf, mut weight_ok, mut weight_inf) = (seen.ordered, seen.inf, seen.weight_ok, seen.weight_inf);
        let mut c = 0;
        while c < w {
            let part = (w - c < lanes).then_some(w - c);
            let v = load_upto::<B>(src.as_ptr().wrapping_add(c), part);
            let ord = B::ordered(v);
            ordered = B::and(ordered, ord);
            inf = B::or(inf, B::infinite(v));
            let x = B::sub(v, off);
            let (n, d) = match weights {
                Some(wt) => {
                    let wv = load_upto::<B>(wt.as_ptr().wrapping_add(c), part);
                    weight_ok = B::and(weight_ok, B::ge(wv, zero));
                    weight_inf = B::or(weight_inf, B::infinite(wv));
                    (B::keep(ord, B::mul(x, wv)), B::keep(ord, wv))
                }
                None => (B::keep(ord, x), B::keep(ord, one)),
            };
            B::store(np.wrapping_add(c), n);
            B::store(dp.wrapping_add(c), d);
            c += lanes;
        }
        *seen = RowSeen { ordered, inf, weight_ok, weight_inf };
    }
}

/// The output row `out` (`w` long) from the temporal sums `num` and `den` (None: every
/// weight was 1) of one row (both at least `w + N` long). The output is written with
/// streaming stores from its first vector-aligned sample on: it is not read again here, and
/// this saves reading its lines into the cache first.
#[inline(always)]
fn finish_row<B: Lanes>(num: &[f32], den: Option<&[f32]>, offset: f32, min_weight: f32, out: &mut [f32]) {
    let w = out.len();
    let lanes = B::N;
    assert!(num.len() >= w + lanes && den.is_none_or(|d| d.len() == num.len()));
    let op = out.as_mut_ptr();
    let align = 4 * lanes;
    let head = ((align - op as usize % align) % align / 4).min(w);
    // SAFETY: loads within num/den at c + i < w + lanes (asserted long enough); stores within
    // out: the first `head` lanes, full vectors while c + lanes <= w (aligned: c - head is a
    // multiple of lanes), then the first w - c lanes; features checked by the caller.
    unsafe {
        let (np, dp) = (num.as_ptr(), den.map(|d| d.as_ptr()));
        let (off, min_w) = (B::splat(offset), B::splat(min_weight));
        if head > 0 {
            B::store_part(op, output::<B>(np, dp, 0, off, min_w), head);
        }
        let mut c = head;
        while c + lanes <= w {
            B::stream(op.wrapping_add(c), output::<B>(np, dp, c, off, min_w));
            c += lanes;
        }
        if c < w {
            B::store_part(op.wrapping_add(c), output::<B>(np, dp, c, off, min_w), w - c);
        }
    }
}

/// The output vector at column `c` of a row's temporal sums.
///
/// # Safety
/// `num` (and `den`) valid for a vector at `c`; the backend's features present.
#[inline(always)]
unsafe fn output<B: Lanes>(num: *const f32, den: Option<*const f32>, c: usize, off: B::V, min_w: B::V) -> B::V {
    let n = B::load(num.wrapping_add(c));
    match den {
        None => B::add(n, off),
        Some(d) => {
            let d = B::load(d.wrapping_add(c));
            B::select(B::ge(d, min_w), B::add(B::div(n, d), off), B::splat(f32::NAN))
        }
    }
}

/// Where [`extend_line`] takes each border sample of a line `w` long extended by `r` either
/// side: `r` indices for `line[..r]`, then `r` for `line[r + w ..]` (all within `r .. r + w`).
fn extension_sources(r: usize, w: usize, border: Border, out: &mut Vec<usize>) {
    out.clear();
    out.extend((0..r).map(|i| r + border.index(i as isize - r as isize, w)));
    out.extend((0..r).map(|i| r + border.index((w + i) as isize, w)));
}

/// Fills `line[..r]` and `line[r + w .. 2 r + w]` from `line[r .. r + w]` by the border rule,
/// whose source indices `src` ([`extension_sources`]) are worked out once per strip.
#[inline(always)]
fn extend_line(line: &mut [f32], r: usize, w: usize, src: &[usize]) {
    for i in 0..r {
        line[i] = line[src[i]];
        line[r + w + i] = line[src[r + i]];
    }
}

/// Output frames the temporal pass makes at once (each load of a smoothed frame serves them
/// all).
const T_GROUP: usize = 4;

/// Output rows the y pass makes at once.
const Y_BLOCK: usize = 8;

#[inline(always)]
fn strip_with<B: Lanes>(job: &Job, y0: usize, mut out: ArrayViewMut3<f32>, sc: &mut Scratch) -> Seen {
    let (t_len, h, w) = job.dim;
    let rows = out.dim().1;
    let st = stride(w);
    let (rt, ry, rx) = (job.kt.len() / 2, job.ky.len() / 2, job.kx.len() / 2);
    let halo = rows + 2 * ry;
    let slot_len = rows * st;
    // Output frames t and t + 1 are made together, from 2 rt + 2 source frames.
    let n_slots = (2 * rt + T_GROUP).min(t_len);
    // Each line: its samples at a 64-byte boundary (`pad` floats in), the border rule's rx
    // extra samples on either side, room for one vector more at the end.
    let pad = rx.div_ceil(16).max(1) * 16;
    let line_len = st + 2 * pad;
    let row_len = st + 16;
    sc.conv_num.resize(halo * st, 0.0);
    sc.conv_den.resize(halo * st, 0.0);
    sc.line_num.resize(Y_BLOCK * line_len + 16, 0.0);
    sc.line_den.resize(Y_BLOCK * line_len + 16, 0.0);
    let (base_num, base_den) = (aligned_start(&sc.line_num), aligned_start(&sc.line_den));
    // One vector of room after the ring for the fused temporal pass's loads.
    sc.slot_num.resize(n_slots * slot_len + 16, 0.0);
    sc.slot_den.resize(n_slots * slot_len + 16, 0.0);
    sc.slot_frame.clear();
    sc.slot_frame.resize(n_slots, None);
    sc.slot_clean.resize(n_slots, false);
    sc.slot_ones.resize(n_slots, false);
    sc.row_num.resize(T_GROUP * row_len, 0.0);
    sc.row_den.resize(T_GROUP * row_len, 0.0);
    let (ky, kt) = (&job.ky[..], &job.kt[..]);
    sc.offs_y.clear();
    sc.offs_y.extend((0..job.ky.len() + Y_BLOCK - 1).map(|j| j * st));
    sc.offs_x.clear();
    sc.offs_x.extend(0..job.kx.len());
    extension_sources(rx, w, job.border, &mut sc.ext_src);
    // Without weights and with rows a whole number of vectors long, the y pass reads the
    // input itself: no converted copy of the strip is written and read back.
    let direct = job.weights.is_none() && st == w;
    sc.offs_raw.resize(halo, 0);
    // SAFETY of the mask constructors: features checked by the caller.
    let mut seen = unsafe { RowSeen::<B> { ordered: B::yes(), inf: B::no(), weight_ok: B::yes(), weight_inf: B::no() } };

    // Rows contiguous, every row at the same offset from a vector boundary (strides in whole
    // 64-byte units), strides non-negative: the temporal pass writes the output itself.
    let (s0, s1) = (out.strides()[0], out.strides()[1]);
    let fused = out.strides()[2] == 1 && s0 >= 0 && s1 >= 0 && s0 % 16 == 0 && s1 % 16 == 0;
    let out_base = out.as_mut_ptr();

    let mut t = 0;
    while t < t_len {
        let group = T_GROUP.min(t_len - t);
        sc.frames_t.clear();
        sc.frames_t.extend((0..job.kt.len() + group - 1).map(|j| job.border.index(t as isize + j as isize - rt as isize, t_len)));
        // Spatial passes of the frames the ring lacks, into slots no longer needed.
        for j in 0..sc.frames_t.len() {
            let f = sc.frames_t[j];
            if sc.slot_frame.contains(&Some(f)) {
                continue;
            }
            let k = (0..n_slots)
                .find(|&k| sc.slot_frame[k].is_none_or(|g| !sc.frames_t.contains(&g)))
                .expect("the ring has a slot per distinct frame of the window");
            sc.slot_frame[k] = Some(f);
            // SAFETY: features checked by the caller.
            unsafe {
                seen.ordered = B::yes();
            }
            for i in 0..halo {
                let sy = job.border.index(y0 as isize + i as isize - ry as isize, h);
                let at = (f * h + sy) * w;
                if direct {
                    sc.offs_raw[i] = at;
                    scan_row::<B>(&job.stack[at..at + w], &mut seen);
                    continue;
                }
                convert_row::<B>(
                    &job.stack[at..at + w],
                    job.weights.map(|wt| &wt[at..at + w]),
                    job.offset,
                    &mut sc.conv_num[i * st..(i + 1) * st],
                    &mut sc.conv_den[i * st..(i + 1) * st],
                    &mut seen,
                );
            }
            // SAFETY: features checked by the caller.
            let clean = job.weights.is_none() && unsafe { B::all(seen.ordered) };
            sc.slot_clean[k] = clean;
            sc.slot_ones[k] = false;
            let mut r = 0;
            while r < rows {
                let block = if r + Y_BLOCK <= rows { Y_BLOCK } else { 1 };
                let (ln, ld) = (&mut sc.line_num[base_num + pad..], &mut sc.line_den[base_den + pad..]);
                if direct {
                    let (raw, stack, off) = (&sc.offs_raw[r..r + ky.len() + block - 1], job.stack, job.offset);
                    match (block, clean) {
                        (Y_BLOCK, true) => raw_sums::<B, Y_BLOCK, false>(ky, stack, raw, st, off, [ln, ld], line_len),
                        (Y_BLOCK, false) => raw_sums::<B, Y_BLOCK, true>(ky, stack, raw, st, off, [ln, ld], line_len),
                        (_, true) => raw_sums::<B, 1, false>(ky, stack, raw, st, off, [ln, ld], line_len),
                        (_, false) => raw_sums::<B, 1, true>(ky, stack, raw, st, off, [ln, ld], line_len),
                    }
                } else {
                    let (num, den) = (&sc.conv_num[r * st..], &sc.conv_den[r * st..]);
                    match (block, clean) {
                        (Y_BLOCK, true) => weighted_sums::<B, 1, Y_BLOCK>(ky, [num], &sc.offs_y, st, [ln], line_len),
                        (Y_BLOCK, false) => weighted_sums::<B, 2, Y_BLOCK>(ky, [num, den], &sc.offs_y, st, [ln, ld], line_len),
                        (_, true) => weighted_sums::<B, 1, 1>(ky, [num], &sc.offs_y[..ky.len()], st, [ln], line_len),
                        (_, false) => weighted_sums::<B, 2, 1>(ky, [num, den], &sc.offs_y[..ky.len()], st, [ln, ld], line_len),
                    }
                }
                for b in 0..block {
                    let at = k * slot_len + (r + b) * st;
                    // From the first border sample to the end of the line's room.
                    let (ln0, ld0) = (base_num + b * line_len + pad - rx, base_den + b * line_len + pad - rx);
                    let span = line_len - pad + rx;
                    extend_line(&mut sc.line_num[ln0..ln0 + span], rx, w, &sc.ext_src);
                    if clean {
                        x_pass::<B, 1>(&job.kx, [&sc.line_num[ln0..ln0 + span]], &sc.offs_x, st, [&mut sc.slot_num[at..at + st]]);
                    } else {
                        extend_line(&mut sc.line_den[ld0..ld0 + span], rx, w, &sc.ext_src);
                        x_pass::<B, 2>(
                            &job.kx,
                            [&sc.line_num[ln0..ln0 + span], &sc.line_den[ld0..ld0 + span]],
                            &sc.offs_x,
                            st,
                            [&mut sc.slot_num[at..at + st], &mut sc.slot_den[at..at + st]],
                        );
                    }
                }
                r += block;
            }
        }
        // Temporal pass and output of frames t (and t + 1).
        sc.offs_t.clear();
        for j in 0..sc.frames_t.len() {
            let f = sc.frames_t[j];
            let k = sc.slot_frame.iter().position(|&g| g == Some(f)).expect("frame in the ring");
            sc.offs_t.push(k * slot_len);
        }
        let all_clean = sc.offs_t.iter().all(|&o| sc.slot_clean[o / slot_len]);
        if !all_clean {
            for j in 0..sc.offs_t.len() {
                let k = sc.offs_t[j] / slot_len;
                if sc.slot_clean[k] && !sc.slot_ones[k] {
                    sc.slot_den[k * slot_len..(k + 1) * slot_len].fill(1.0);
                    sc.slot_ones[k] = true;
                }
            }
        }
        if fused {
            let (off, mw, offs) = (job.offset, job.min_weight, &sc.offs_t[..]);
            for r in 0..rows {
                let (num, den) = (&sc.slot_num[r * st..], &sc.slot_den[r * st..]);
                // SAFETY: frames t .. t + group and row r are within `out`, whose strides are
                // non-negative (checked with `fused`): in bounds of its allocation.
                let row = |p: usize| unsafe { out_base.offset((t + p) as isize * s0 + r as isize * s1) };
                match (group, all_clean) {
                    (4, true) => fused_t_rows::<B, 1, 4>(kt, [num], offs, w, off, mw, [row(0), row(1), row(2), row(3)]),
                    (4, false) => fused_t_rows::<B, 2, 4>(kt, [num, den], offs, w, off, mw, [row(0), row(1), row(2), row(3)]),
                    (3, true) => fused_t_rows::<B, 1, 3>(kt, [num], offs, w, off, mw, [row(0), row(1), row(2)]),
                    (3, false) => fused_t_rows::<B, 2, 3>(kt, [num, den], offs, w, off, mw, [row(0), row(1), row(2)]),
                    (2, true) => fused_t_rows::<B, 1, 2>(kt, [num], offs, w, off, mw, [row(0), row(1)]),
                    (2, false) => fused_t_rows::<B, 2, 2>(kt, [num, den], offs, w, off, mw, [row(0), row(1)]),
                    (_, true) => fused_t_rows::<B, 1, 1>(kt, [num], offs, w, off, mw, [row(0)]),
                    (_, false) => fused_t_rows::<B, 2, 1>(kt, [num, den], offs, w, off, mw, [row(0)]),
                }
            }
            t += group;
            continue;
        }
        for r in 0..rows {
            let (num, den) = (&sc.slot_num[r * st..], &sc.slot_den[r * st..]);
            let (rn, rd) = (&mut sc.row_num[..], &mut sc.row_den[..]);
            match (group, all_clean) {
                (4, true) => weighted_sums::<B, 1, 4>(kt, [num], &sc.offs_t, st, [rn], row_len),
                (4, false) => weighted_sums::<B, 2, 4>(kt, [num, den], &sc.offs_t, st, [rn, rd], row_len),
                (3, true) => weighted_sums::<B, 1, 3>(kt, [num], &sc.offs_t, st, [rn], row_len),
                (3, false) => weighted_sums::<B, 2, 3>(kt, [num, den], &sc.offs_t, st, [rn, rd], row_len),
                (2, true) => weighted_sums::<B, 1, 2>(kt, [num], &sc.offs_t, st, [rn], row_len),
                (2, false) => weighted_sums::<B, 2, 2>(kt, [num, den], &sc.offs_t, st, [rn, rd], row_len),
                (_, true) => weighted_sums::<B, 1, 1>(kt, [num], &sc.offs_t, st, [rn], row_len),
                (_, false) => weighted_sums::<B, 2, 1>(kt, [num, den], &sc.offs_t, st, [rn, rd], row_len),
            }
            for p in 0..group {
                let at = p * row_len..(p + 1) * row_len;
                let den = (!all_clean).then_some(&sc.row_den[at.clone()]);
                let num = &sc.row_num[at];
                let mut frame = out.index_axis_mut(Axis(0), t + p);
                let mut row = frame.row_mut(r);
                match row.as_slice_mut() {
                    Some(o) => finish_row::<B>(num, den, job.offset, job.min_weight, o),
                    None => {
                        sc.row_out.resize(w, 0.0);
                        finish_row::<B>(num, den, job.offset, job.min_weight, &mut sc.row_out);
                        row.iter_mut().zip(&sc.row_out).for_each(|(o, &v)| *o = v);
                    }
                }
            }
        }
        t += group;
    }
    // SAFETY: features checked by the caller.
    unsafe {
        B::fence();
        Seen { inf: B::any(seen.inf), bad_weight: !B::all(seen.weight_ok) || B::any(seen.weight_inf) }
    }
}
