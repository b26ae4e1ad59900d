//! Temporal filtering of registered maps (paper §3.2): NaN-aware spatio-temporal Gaussian
//! smoothing and moving-least-squares hole filling.
//!
//! Smoothing is a separable normalised convolution: values times weights and the weights are
//! convolved alike (columns, then rows, then time) and divided, so missing pixels neither
//! pull the result towards zero nor spread NaN. The kernel is `scipy.ndimage`'s (radius
//! `int(truncate sigma + 0.5)`, normalised to sum 1) with its border modes, so on input
//! without NaN the result equals `scipy.ndimage.gaussian_filter`'s.
//!
//! Hole filling follows Wang & Oliveira (SIBGRAPI 2003): each hole's surrounding ring of
//! valid pixels is the data of a moving-least-squares fit; every hole pixel gets the value at
//! its own position of a polynomial in pixel coordinates, fitted with weights that fall off
//! with the distance to it, so the patch follows the nearby surface at its edge and the whole
//! ring in its middle.

// Small fixed-size matrix code reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

use ndarray::{Array2, ArrayView2, ArrayView3, ArrayViewMut3, Axis};
use rayon::prelude::*;

use crate::error::{Error, Result};

mod lanes;
mod strips;

/// How a 1-D pass extends its line past the ends (the names and meaning of scipy.ndimage).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Border {
    /// d c b a | a b c d | d c b a
    Reflect,
    /// c b | a b c d | c b
    Mirror,
    /// a a | a b c d | d d
    Nearest,
    /// c d | a b c d | a b
    Wrap,
}

impl Border {
    #[inline(always)]
    fn index(self, i: isize, n: usize) -> usize {
        let n_i = n as isize;
        match self {
            Border::Reflect => {
                let m = i.rem_euclid(2 * n_i);
                (if m < n_i { m } else { 2 * n_i - 1 - m }) as usize
            }
            Border::Mirror => {
                if n == 1 {
                    return 0;
                }
                let m = i.rem_euclid(2 * n_i - 2);
                (if m < n_i { m } else { 2 * n_i - 2 - m }) as usize
            }
            Border::Nearest => i.clamp(0, n_i - 1) as usize,
            Border::Wrap => i.rem_euclid(n_i) as usize,
        }
    }
}

/// Options of [`smooth`]. `sigma` is (t, y, x) in frames and pixels; 0 skips an axis.
#[derive(Clone, Copy, Debug)]
pub struct SmoothParams {
    pub sigma: [f64; 3],
    pub truncate: f64,
    pub border: Border,
    /// Output is NaN where the smoothed weight (the kernel mass on valid data, times the
    /// weights) falls below this.
    pub min_weight: f64,
}

/// scipy.ndimage's Gaussian: `exp(-x^2 / (2 sigma^2))` over `|x| <= int(truncate sigma + 0.5)`,
/// normalised, computed in f64.
pub fn gaussian_kernel(sigma: f64, truncate: f64) -> Vec<f32> {
    if sigma <= 0.0 {
        return vec![1.0];
    }
    let radius = (truncate * sigma + 0.5) as i64;
    let raw: Vec<f64> = (-radius..=radius).map(|x| (-0.5 * (x * x) as f64 / (sigma * sigma)).exp()).collect();
    let sum: f64 = raw.iter().sum();
    raw.iter().map(|v| (v / sum) as f32).collect()
}


/// A value near the data, taken out before the passes and put back after, so that the f32
/// arithmetic works on the variation rather than on the ~100 mm of the distances: the median
/// of up to 4096 evenly spaced samples with data (all of them if none of those has any).
fn data_offset(stack: &ArrayView3<f32>, weights: &Option<ArrayView3<f32>>) -> Option<f32> {
    let (t_len, h, w) = stack.dim();
    let total = t_len * h * w;
    let usable = |i: usize| -> Option<f32> {
        let (t, rest) = (i / (h * w), i % (h * w));
        let (y, x) = (rest / w, rest % w);
        let v = stack[[t, y, x]];
        let c = weights.as_ref().map_or(1.0, |wt| wt[[t, y, x]]);
        (v.is_finite() && c > 0.0).then_some(v)
    };
    let step = total.div_ceil(4096).max(1);
    let mut sample: Vec<f32> = (0..total).step_by(step).filter_map(usable).collect();
    if sample.is_empty() {
        sample = (0..total).filter_map(usable).take(4096).collect();
    }
    if sample.is_empty() {
        return None;
    }
    let mid = sample.len() / 2;
    let (_, m, _) = sample.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Some(*m)
}

const INF_MESSAGE: &str = "must not contain inf (NaN marks no data)";
const WEIGHTS_MESSAGE: &str = "must be finite and >= 0";

/// NaN-aware separable Gaussian smoothing of a (T, H, W) stack into `out`.
///
/// `weights` (T, H, W), if given, are per-sample confidences >= 0; NaN samples always have
/// weight 0; an infinite sample is an error (NaN marks no data). Works strip by strip of
/// output rows over all frames, keeping each strip's spatially smoothed frames in a ring in
/// cache until the temporal pass has used them (see `strips`), so the input is read about
/// once and the output written once. Results are the same for any thread count.
pub fn smooth(
    stack: ArrayView3<f32>,
    weights: Option<ArrayView3<f32>>,
    params: &SmoothParams,
    out: ArrayViewMut3<f32>,
) -> Result<()> {
    smooth_on(strips::Backend::detect(), stack, weights, params, out)
}

fn smooth_on(
    backend: strips::Backend,
    stack: ArrayView3<f32>,
    weights: Option<ArrayView3<f32>>,
    params: &SmoothParams,
    mut out: ArrayViewMut3<f32>,
) -> Result<()> {
    for (i, s) in params.sigma.iter().enumerate() {
        if !(s.is_finite() && *s >= 0.0) {
            return Err(Error::invalid("sigma", format!("each sigma must be finite and >= 0, got {s} for axis {i}")));
        }
    }
    if !(params.truncate.is_finite() && params.truncate > 0.0) {
        return Err(Error::invalid("truncate", format!("must be > 0, got {}", params.truncate)));
    }
    if !(params.min_weight.is_finite() && params.min_weight > 0.0) {
        return Err(Error::invalid("min_weight", format!("must be > 0, got {}", params.min_weight)));
    }
    let dim = stack.dim();
    let (t_len, h, w) = dim;
    if t_len == 0 || h == 0 || w == 0 {
        return Err(Error::invalid("stack", format!("must not be empty, got shape {dim:?}")));
    }
    if out.dim() != dim {
        return Err(Error::invalid("out", format!("expected shape {dim:?}, got {:?}", out.dim())));
    }
    if let Some(wt) = &weights {
        if wt.dim() != dim {
            return Err(Error::invalid("weights", format!("expected the shape of stack {dim:?}, got {:?}", wt.dim())));
        }
    }
    let Some(offset) = data_offset(&stack, &weights) else {
        if weights.as_ref().is_some_and(|wt| wt.iter().any(|v| !(v.is_finite() && *v >= 0.0))) {
            return Err(Error::invalid("weights", WEIGHTS_MESSAGE));
        }
        if stack.iter().any(|v| v.is_infinite()) {
            return Err(Error::invalid("stack", INF_MESSAGE));
        }
        return Err(Error::invalid("stack", "has no finite value with weight > 0 (all NaN)"));
    };
    let stack = stack.as_standard_layout();
    let weights = weights.as_ref().map(|wt| wt.as_standard_layout());
    let (kt, ky) = (gaussian_kernel(params.sigma[0], params.truncate), gaussian_kernel(params.sigma[1], params.truncate));
    let rows = strips::strip_rows(dim, kt.len() / 2, ky.len() / 2);
    let job = strips::Job {
        stack: stack.as_slice().expect("standard layout"),
        weights: weights.as_ref().map(|wt| wt.as_slice().expect("standard layout")),
        dim,
        kt,
        ky,
        kx: gaussian_kernel(params.sigma[2], params.truncate),
        border: params.border,
        offset,
        min_weight: params.min_weight as f32,
    };
    let seen = out
        .axis_chunks_iter_mut(Axis(1), rows)
        .into_par_iter()
        .enumerate()
        .map_init(strips::Scratch::default, |sc, (i, chunk)| strips::strip(&job, backend, i * rows, chunk, sc))
        .reduce(strips::Seen::default, |a, b| a | b);
    if seen.inf {
        return Err(Error::invalid("stack", INF_MESSAGE));
    }
    if seen.bad_weight {
        return Err(Error::invalid("weights", WEIGHTS_MESSAGE));
    }
    Ok(())
}

/// Writes 0 into every 4 KiB page of a freshly allocated output, in parallel chunks of 2 MiB,
/// before [`smooth`] fills it. The first write to a page is a page fault in which the OS
/// zeroes (and may first have to back) the page, a transparent huge page of 2 MiB at a time
/// for large arrays; done by the strips, nearly every fault falls in the first strip of each
/// thread, where both threads wait on the same pages. Done here, the threads share the
/// faults evenly and at once. Pointless for a buffer that has been written before.
pub fn first_touch(out: &mut [f32]) {
    const PAGE: usize = 4096 / std::mem::size_of::<f32>();
    out.par_chunks_mut(512 * PAGE).for_each(|chunk| chunk.iter_mut().step_by(PAGE).for_each(|v| *v = 0.0));
}

/// Options of [`fill_holes`].
#[derive(Clone, Copy, Debug)]
pub struct FillParams {
    /// Width in pixels of the ring of valid pixels around a hole that the fit uses.
    pub ring: usize,
    /// Polynomial degree of the local surfaces: 1 (plane) or 2 (quadric).
    pub degree: usize,
    /// Holes larger than this many pixels are left as they are (0: no limit).
    pub max_hole: usize,
}

impl Default for FillParams {
    fn default() -> Self {
        FillParams { ring: 4, degree: 2, max_hole: 0 }
    }
}

/// What [`fill_holes`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FillReport {
    pub holes: usize,
    pub filled_pixels: usize,
    pub skipped_holes: usize,
}

/// A hole's ring: pixel positions (x, y) and their values, channel-interleaved.
type Ring = (Vec<(f64, f64)>, Vec<f32>);

/// Solves the n x n (n <= 6) symmetric positive definite system in place; `None` if it is not.
fn cholesky_solve(a: &[[f64; 6]; 6], b: &mut [[f64; 6]], n: usize) -> bool {
    let mut l = [[0.0; 6]; 6];
    for i in 0..n {
        for j in 0..=i {
            let s = a[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return false;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    for rhs in b.iter_mut() {
        for i in 0..n {
            rhs[i] = (rhs[i] - (0..i).map(|k| l[i][k] * rhs[k]).sum::<f64>()) / l[i][i];
        }
        for i in (0..n).rev() {
            rhs[i] = (rhs[i] - (i + 1..n).map(|k| l[k][i] * rhs[k]).sum::<f64>()) / l[i][i];
        }
    }
    true
}

/// The moving-least-squares value at (px, py) of the ring `(x, y, values)`.
fn mls_at(px: f64, py: f64, ring: &[(f64, f64)], values: &[f32], channels: usize, degree: usize, out: &mut [f32]) {
    let n = if degree >= 2 { 6 } else { 3 };
    // Local coordinates scaled by the distance to the nearest ring pixel, for conditioning.
    let nearest = ring.iter().map(|&(x, y)| (x - px).powi(2) + (y - py).powi(2)).fold(f64::INFINITY, f64::min);
    let scale = nearest.sqrt().max(1.0);
    let mut a = [[0.0; 6]; 6];
    let mut b = vec![[0.0; 6]; channels];
    let mut wsum = 0.0;
    let mut mean = vec![0.0; channels];
    for (i, &(x, y)) in ring.iter().enumerate() {
        let (u, v) = ((x - px) / scale, (y - py) / scale);
        let d2 = u * u + v * v;
        // Inverse-distance weight (distance in units of the nearest): smooth everywhere off
        // the data, near-interpolating at the hole's edge, even over the ring in its middle.
        let w = 1.0 / (d2 * d2);
        let basis = [1.0, u, v, u * u, u * v, v * v];
        for r in 0..n {
            for c in 0..=r {
                a[r][c] += w * basis[r] * basis[c];
            }
        }
        for ch in 0..channels {
            let f = values[i * channels + ch] as f64;
            for r in 0..n {
                b[ch][r] += w * basis[r] * f;
            }
            mean[ch] += w * f;
        }
        wsum += w;
    }
    for r in 0..n {
        for c in 0..r {
            a[c][r] = a[r][c];
        }
    }
    let trace: f64 = (0..n).map(|i| a[i][i]).sum();
    for (i, row) in a.iter_mut().enumerate().take(n) {
        row[i] += 1e-10 * trace;
    }
    if cholesky_solve(&a, &mut b, n) {
        for ch in 0..channels {
            out[ch] = b[ch][0] as f32;
        }
    } else {
        for ch in 0..channels {
            out[ch] = (mean[ch] / wsum) as f32;
        }
    }
}

/// Fills the holes of `values` (H, W, C; a pixel is missing when any channel is not finite)
/// into `out` (a copy of `values` with holes filled).
///
/// A hole is a 4-connected component of missing pixels that does not touch the map border;
/// with `region` (H, W) given, the missing pixels inside `region` form the holes instead,
/// whether or not they touch the border (so a hole open to the map's edge can be filled).
pub fn fill_holes(
    values: ArrayView3<f32>,
    region: Option<ArrayView2<bool>>,
    params: &FillParams,
    mut out: ArrayViewMut3<f32>,
) -> Result<FillReport> {
    let (h, w, channels) = values.dim();
    if h == 0 || w == 0 || channels == 0 {
        return Err(Error::invalid("values", format!("must not be empty, got shape {:?}", values.dim())));
    }
    if out.dim() != values.dim() {
        return Err(Error::invalid("out", format!("expected shape {:?}, got {:?}", values.dim(), out.dim())));
    }
    if let Some(r) = &region {
        if r.dim() != (h, w) {
            return Err(Error::invalid("mask", format!("expected shape ({h}, {w}), got {:?}", r.dim())));
        }
    }
    if !(1..=2).contains(&params.degree) {
        return Err(Error::invalid("degree", format!("must be 1 or 2, got {}", params.degree)));
    }
    if params.ring == 0 {
        return Err(Error::invalid("ring", "must be at least 1 pixel"));
    }
    out.assign(&values);
    let valid = Array2::from_shape_fn((h, w), |(y, x)| (0..channels).all(|c| values[[y, x, c]].is_finite()));
    if !valid.iter().any(|&v| v) {
        return Err(Error::invalid("values", "has no finite value (all NaN): nothing to fill from"));
    }
    let candidate = |y: usize, x: usize| !valid[[y, x]] && region.as_ref().is_none_or(|r| r[[y, x]]);

    // Components by flood fill, in raster order.
    let mut label = Array2::<u32>::zeros((h, w));
    let mut holes: Vec<Vec<(usize, usize)>> = Vec::new();
    let mut report = FillReport::default();
    let mut stack = Vec::new();
    for y0 in 0..h {
        for x0 in 0..w {
            if !candidate(y0, x0) || label[[y0, x0]] != 0 {
                continue;
            }
            let id = holes.len() as u32 + 1;
            let mut pixels = Vec::new();
            let mut touches_border = false;
            label[[y0, x0]] = id;
            stack.push((y0, x0));
            while let Some((y, x)) = stack.pop() {
                pixels.push((y, x));
                touches_border |= y == 0 || x == 0 || y == h - 1 || x == w - 1;
                let mut visit = |yy: usize, xx: usize| {
                    if candidate(yy, xx) && label[[yy, xx]] == 0 {
                        label[[yy, xx]] = id;
                        stack.push((yy, xx));
                    }
                };
                if y > 0 {
                    visit(y - 1, x);
                }
                if y + 1 < h {
                    visit(y + 1, x);
                }
                if x > 0 {
                    visit(y, x - 1);
                }
                if x + 1 < w {
                    visit(y, x + 1);
                }
            }
            pixels.sort_unstable();
            let wanted = (region.is_some() || !touches_border) && (params.max_hole == 0 || pixels.len() <= params.max_hole);
            if wanted {
                report.holes += 1;
            } else {
                report.skipped_holes += 1;
                pixels.clear();
            }
            holes.push(pixels);
        }
    }

    // Each hole's ring: valid pixels within `ring` (Chebyshev) of it, in raster order.
    let r = params.ring as isize;
    let mut seen = Array2::<u32>::zeros((h, w));
    let mut jobs: Vec<(usize, usize, usize)> = Vec::new(); // (hole, y, x)
    let mut rings: Vec<Ring> = Vec::with_capacity(holes.len());
    for (i, pixels) in holes.iter().enumerate() {
        let id = i as u32 + 1;
        let mut ring = Vec::new();
        for &(y, x) in pixels {
            for dy in -r..=r {
                for dx in -r..=r {
                    let (yy, xx) = (y as isize + dy, x as isize + dx);
                    if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                        continue;
                    }
                    let (yy, xx) = (yy as usize, xx as usize);
                    if valid[[yy, xx]] && seen[[yy, xx]] != id {
                        seen[[yy, xx]] = id;
                        ring.push((yy, xx));
                    }
                }
            }
        }
        ring.sort_unstable();
        if ring.is_empty() {
            // Unreachable for a hole next to data; kept so a lone region without data stays NaN.
            rings.push((Vec::new(), Vec::new()));
            continue;
        }
        let coords = ring.iter().map(|&(y, x)| (x as f64, y as f64)).collect();
        let vals = ring.iter().flat_map(|&(y, x)| (0..channels).map(move |c| values[[y, x, c]])).collect();
        rings.push((coords, vals));
        jobs.extend(pixels.iter().map(|&(y, x)| (i, y, x)));
    }
    let results: Vec<f32> = jobs
        .par_iter()
        .flat_map_iter(|&(i, y, x)| {
            let (coords, vals) = &rings[i];
            let mut v = vec![0.0f32; channels];
            mls_at(x as f64, y as f64, coords, vals, channels, params.degree, &mut v);
            v.into_iter()
        })
        .collect();
    for (j, &(_, y, x)) in jobs.iter().enumerate() {
        for c in 0..channels {
            out[[y, x, c]] = results[j * channels + c];
        }
    }
    report.filled_pixels = jobs.len();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    #[test]
    fn kernel_matches_scipy_radius_and_sum() {
        let k = gaussian_kernel(1.5, 4.0);
        assert_eq!(k.len(), 2 * 6 + 1);
        assert!((k.iter().map(|&v| v as f64).sum::<f64>() - 1.0).abs() < 1e-6);
        assert_eq!(gaussian_kernel(0.0, 4.0), vec![1.0]);
    }

    #[test]
    fn every_backend_gives_bitwise_the_same() {
        // Odd widths (vector tails), NaN, weights, every border mode, clean and holed strips;
        // and a width of whole vectors, where the y pass reads the input directly; the last
        // group of output frames of the temporal pass 1, 2 or 3 frames short of the others.
        for (w, t) in [(45, 6), (48, 7), (48, 9)] {
            backends_agree(w, t);
        }
    }

    fn backends_agree(w: usize, t: usize) {
        let h = 37;
        let stack = Array3::<f32>::from_shape_fn((t, h, w), |(k, y, x)| {
            let i = (k * h + y) * w + x;
            if x > 20 && i.is_multiple_of(13) {
                f32::NAN
            } else {
                100.0 + ((i * 7919) % 1000) as f32 * 1e-3
            }
        });
        let weights = Array3::<f32>::from_shape_fn((t, h, w), |(k, y, x)| ((k + 2 * y + 3 * x) % 5) as f32 * 0.25);
        let mut backends = vec![strips::Backend::Scalar];
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                backends.push(strips::Backend::Avx2);
            }
            if std::is_x86_feature_detected!("avx512f") {
                backends.push(strips::Backend::Avx512);
            }
        }
        for border in [Border::Reflect, Border::Mirror, Border::Nearest, Border::Wrap] {
            let p = SmoothParams { sigma: [1.0, 1.5, 2.0], truncate: 4.0, border, min_weight: 0.3 };
            for wt in [None, Some(weights.view())] {
                let mut outs = Vec::new();
                for &b in &backends {
                    let mut out = Array3::<f32>::zeros((t, h, w));
                    smooth_on(b, stack.view(), wt, &p, out.view_mut()).unwrap();
                    outs.push(out);
                }
                for (b, o) in backends.iter().zip(&outs) {
                    let same = o.iter().zip(&outs[0]).all(|(a, c)| a.to_bits() == c.to_bits());
                    assert!(same, "{b:?} differs from the scalar loop ({border:?}, weights {})", wt.is_some());
                }
                assert!(outs[0].iter().any(|v| v.is_finite()));
            }
            // Weights of 1 go through the converted channels: bitwise the same as none.
            let (mut plain, mut ones) = (Array3::<f32>::zeros((t, h, w)), Array3::<f32>::zeros((t, h, w)));
            smooth(stack.view(), None, &p, plain.view_mut()).unwrap();
            let unit = Array3::<f32>::ones((t, h, w));
            smooth(stack.view(), Some(unit.view()), &p, ones.view_mut()).unwrap();
            assert!(plain.iter().zip(&ones).all(|(a, c)| a.to_bits() == c.to_bits()), "weights of 1 differ ({border:?})");
        }
    }

    #[test]
    fn border_indices() {
        let n = 4;
        let r: Vec<usize> = (-3..7).map(|i| Border::Reflect.index(i, n)).collect();
        assert_eq!(r, vec![2, 1, 0, 0, 1, 2, 3, 3, 2, 1]);
        let m: Vec<usize> = (-3..7).map(|i| Border::Mirror.index(i, n)).collect();
        assert_eq!(m, vec![3, 2, 1, 0, 1, 2, 3, 2, 1, 0]);
        assert_eq!(Border::Wrap.index(-1, n), 3);
        assert_eq!(Border::Nearest.index(9, n), 3);
    }

    #[test]
    fn smoothing_a_constant_with_holes_keeps_it() {
        let mut s = Array3::<f32>::from_elem((3, 10, 12), 5.0);
        s[[1, 4, 4]] = f32::NAN;
        s[[0, 0, 0]] = f32::NAN;
        let mut out = Array3::<f32>::zeros(s.dim());
        let p = SmoothParams { sigma: [1.0, 1.5, 2.0], truncate: 4.0, border: Border::Reflect, min_weight: 0.1 };
        smooth(s.view(), None, &p, out.view_mut()).unwrap();
        assert!(out.iter().all(|v| (v - 5.0).abs() < 1e-5));
    }

    #[test]
    fn fill_reproduces_a_quadric() {
        let (h, w) = (30, 40);
        let f = |y: f64, x: f64| 100.0 + 0.3 * x - 0.2 * y + 0.01 * x * x - 0.02 * x * y + 0.015 * y * y;
        let mut v = Array3::<f32>::from_shape_fn((h, w, 1), |(y, x, _)| f(y as f64, x as f64) as f32);
        for y in 10..18 {
            for x in 12..25 {
                v[[y, x, 0]] = f32::NAN;
            }
        }
        let mut out = Array3::<f32>::zeros(v.dim());
        let rep = fill_holes(v.view(), None, &FillParams::default(), out.view_mut()).unwrap();
        assert_eq!(rep.holes, 1);
        assert_eq!(rep.filled_pixels, 8 * 13);
        for y in 10..18 {
            for x in 12..25 {
                assert!((out[[y, x, 0]] as f64 - f(y as f64, x as f64)).abs() < 1e-3);
            }
        }
    }

    #[test]
    fn border_holes_are_left_unless_in_the_region() {
        let mut v = Array3::<f32>::from_elem((10, 10, 1), 1.0);
        v[[0, 3, 0]] = f32::NAN;
        let mut out = Array3::<f32>::zeros(v.dim());
        let rep = fill_holes(v.view(), None, &FillParams::default(), out.view_mut()).unwrap();
        assert_eq!((rep.holes, rep.skipped_holes), (0, 1));
        assert!(out[[0, 3, 0]].is_nan());
        let region = Array2::from_elem((10, 10), true);
        fill_holes(v.view(), Some(region.view()), &FillParams::default(), out.view_mut()).unwrap();
        assert!((out[[0, 3, 0]] - 1.0).abs() < 1e-5);
    }
}
