//! Non-rigid alignment by the hybrid shape + colour optical flow (paper §3.3, equations 2-5).
//!
//! `F_pq = G(λ1 F^S + λ2 F^T)` (eq. 2): sparse flows from the displacement map (S) and the grey
//! texture (T), each measured by SSD template matching at the windows of highest matching
//! quality `W` (eqs. 3-5), are merged with weights λ1 = `shape_weight`, λ2 = 1 - λ1 and made
//! dense by normalised Gaussian smoothing G. Flows are (dx, dy) in OpenCV's convention: pixel
//! x of p goes to x + F(x) in q.
//!
//! Beyond the paper: the matching runs coarse to fine on an image pyramid (the dense field of
//! a level predicts the search centre of the next, so motions of tens of pixels are found
//! with a small search range), matches are refined to sub-pixel precision by Lucas-Kanade
//! steps, a forward-backward check drops matches whose q -> p match does not return, and a
//! variational refinement ([`crate::variational`]; on by default) polishes the dense field at
//! every level from `refine_from` (by default the finest of at most 2^17 pixels), continuing on
//! levels coarser than the matching reaches: Charbonnier data terms on the grey texture, its
//! gradients and chroma and, gated by a per-pixel confidence and a redescending penalty, on the
//! displacement map's detail. With the refinement, all work starts at the finest level used
//! (the maps are reduced to it first) and the field is upsampled to full resolution at the end.

use ndarray::{Array2, Array3, ArrayView2, ArrayView3};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// A single-channel image, row-major, NaN for "no data".
#[derive(Clone, Debug)]
pub struct Plane {
    pub w: usize,
    pub h: usize,
    pub data: Vec<f32>,
}

impl Plane {
    pub fn new(w: usize, h: usize, v: f32) -> Self {
        Plane { w, h, data: vec![v; w * h] }
    }

    pub fn from_view(v: ArrayView2<f32>) -> Self {
        let (h, w) = v.dim();
        Plane { w, h, data: v.iter().copied().collect() }
    }

    pub fn to_array(&self) -> Array2<f32> {
        Array2::from_shape_vec((self.h, self.w), self.data.clone()).expect("size")
    }

    #[inline]
    fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.w + x]
    }
}

/// Luminance of a texture (H, W, C): the channel itself for C = 1, Rec. 709 weights of the
/// first three channels (linear RGB) otherwise.
pub fn grey(t: ArrayView3<f32>) -> Result<Plane> {
    let (h, w, c) = t.dim();
    if c != 1 && c < 3 {
        return Err(Error::invalid("texture", format!("expected 1 or at least 3 channels, got {c}")));
    }
    let mut out = Plane::new(w, h, 0.0);
    for ((y, x), o) in ndarray::indices((h, w)).into_iter().zip(out.data.iter_mut()) {
        *o = if c == 1 { t[[y, x, 0]] } else { 0.2126 * t[[y, x, 0]] + 0.7152 * t[[y, x, 1]] + 0.0722 * t[[y, x, 2]] };
    }
    Ok(out)
}

/// Central-difference gradients (gx, gy); NaN where a 4-neighbour is missing or outside.
fn gradients(img: &Plane) -> (Plane, Plane) {
    let (w, h) = (img.w, img.h);
    let mut gx = Plane::new(w, h, f32::NAN);
    let mut gy = Plane::new(w, h, f32::NAN);
    gx.data.par_chunks_mut(w).zip(gy.data.par_chunks_mut(w)).enumerate().for_each(|(y, (rx, ry))| {
        if y == 0 || y + 1 >= h {
            return;
        }
        for x in 1..w.saturating_sub(1) {
            let c = img.at(x, y);
            let dx = 0.5 * (img.at(x + 1, y) - img.at(x - 1, y));
            let dy = 0.5 * (img.at(x, y + 1) - img.at(x, y - 1));
            if c.is_finite() && dx.is_finite() && dy.is_finite() {
                rx[x] = dx;
                ry[x] = dy;
            }
        }
    });
    (gx, gy)
}

/// Summed-area tables of several per-pixel quantities, (h + 1) x (w + 1) cells of `nq` f64
/// each, interleaved so that a window's sums of all quantities read four contiguous runs.
struct Sat {
    w1: usize,
    nq: usize,
    data: Vec<f64>,
}

impl Sat {
    fn build(w: usize, h: usize, nq: usize, value: impl Fn(usize, usize, &mut [f64]) + Sync) -> Sat {
        let w1 = w + 1;
        let stride = w1 * nq;
        let mut data = vec![0f64; stride * (h + 1)];
        // Row prefix sums in parallel, then the running sum down the rows.
        data[stride..].par_chunks_mut(stride).enumerate().for_each(|(y, row)| {
            let mut v = vec![0f64; nq];
            for x in 0..w {
                value(x, y, &mut v);
                let (prev, cur) = row.split_at_mut((x + 1) * nq);
                let prev = &prev[x * nq..];
                for q in 0..nq {
                    cur[q] = prev[q] + v[q];
                }
            }
        });
        for y in 1..=h {
            let (prev, cur) = data.split_at_mut(y * stride);
            let prev = &prev[(y - 1) * stride..];
            for (c, p) in cur[..stride].iter_mut().zip(prev) {
                *c += p;
            }
        }
        Sat { w1, nq, data }
    }

    /// Sum of quantity `q` over columns [x0, x1) and rows [y0, y1).
    #[inline]
    fn sum(&self, q: usize, x0: usize, y0: usize, x1: usize, y1: usize) -> f64 {
        let (w1, nq, t) = (self.w1, self.nq, &self.data);
        t[(y1 * w1 + x1) * nq + q] - t[(y0 * w1 + x1) * nq + q] - t[(y1 * w1 + x0) * nq + q]
            + t[(y0 * w1 + x0) * nq + q]
    }

    /// Sums of every quantity over columns [x0, x1) and rows [y0, y1), into `out`.
    #[inline]
    fn sums(&self, x0: usize, y0: usize, x1: usize, y1: usize, out: &mut [f64]) {
        let (w1, nq, t) = (self.w1, self.nq, &self.data);
        let (a, b, c, d) = ((y1 * w1 + x1) * nq, (y0 * w1 + x1) * nq, (y1 * w1 + x0) * nq, (y0 * w1 + x0) * nq);
        for (q, o) in out.iter_mut().enumerate().take(nq) {
            *o = t[a + q] - t[b + q] - t[c + q] + t[d + q];
        }
    }
}

/// The window of pixel (x, y): columns [x - window/2, x - window/2 + window), rows likewise.
#[inline]
fn window_origin(x: usize, window: usize) -> Option<usize> {
    x.checked_sub(window / 2)
}

/// Matching quality W (eq. 3) of every pixel's `window` x `window` window, unnormalised.
///
/// `|∇f|` is the Euclidean norm of the central-difference gradient. The coordinates (x, y) of
/// eq. 5 are taken relative to the window's centre, so that `W` does not depend on where the
/// window sits in the image; `x̄` and `ȳ` are divided by n and m exactly as eq. 5 writes them.
/// Eq. 4's denominator, twice the smaller eigenvalue of the moment matrix, vanishes for
/// windows whose gradient mass lies on a line; η is regularised as
/// `(A + R + ε) / (A - R + ε)` with `A = μ20 + μ02`, `R` the square root of eq. 4 and
/// `ε = 1e-6 A + 1e-30`, so such windows get a large finite η (a tiny W) and flat windows
/// (all gradients zero) get W = 0. Windows that do not fit in the image or hold a pixel
/// without a gradient (NaN or next to NaN) get W = 0.
pub fn matching_quality_raw(img: &Plane, window: usize) -> Vec<f32> {
    let (w, h) = (img.w, img.h);
    let (gx, gy) = gradients(img);
    let g = |x: usize, y: usize| -> Option<f64> {
        let (a, b) = (gx.at(x, y), gy.at(x, y));
        if a.is_nan() {
            None
        } else {
            Some(((a * a + b * b) as f64).sqrt())
        }
    };
    // Quantities: g, xg, yg, g², xg², yg², x²g², y²g², xyg², missing.
    let sat = Sat::build(w, h, 10, |x, y, v| match g(x, y) {
        Some(gv) => {
            let (xf, yf) = (x as f64, y as f64);
            let g2 = gv * gv;
            v[0] = gv;
            v[1] = xf * gv;
            v[2] = yf * gv;
            v[3] = g2;
            v[4] = xf * g2;
            v[5] = yf * g2;
            v[6] = xf * xf * g2;
            v[7] = yf * yf * g2;
            v[8] = xf * yf * g2;
            v[9] = 0.0;
        }
        None => {
            v[..9].fill(0.0);
            v[9] = 1.0;
        }
    });
    let n = window as f64;
    let m = window as f64;
    let count = n * m;
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let Some(y0) = window_origin(y, window) else { return };
        let y1 = y0 + window;
        if y1 > h {
            return;
        }
        let cy = y0 as f64 + (m - 1.0) / 2.0;
        for (x, o) in row.iter_mut().enumerate() {
            let Some(x0) = window_origin(x, window) else { continue };
            let x1 = x0 + window;
            if x1 > w {
                continue;
            }
            let mut sv = [0f64; 10];
            sat.sums(x0, y0, x1, y1, &mut sv);
            if sv[9] > 0.5 {
                continue;
            }
            let cx = x0 as f64 + (n - 1.0) / 2.0;
            let [sg, sxg, syg, sg2, sxg2, syg2, sx2g2, sy2g2, sxyg2, _] = sv;
            if sg <= 0.0 {
                continue;
            }
            // Window-centred coordinates u = x - cx, v = y - cy.
            let sug = sxg - cx * sg;
            let svg = syg - cy * sg;
            let su2g2 = sx2g2 - 2.0 * cx * sxg2 + cx * cx * sg2;
            let sv2g2 = sy2g2 - 2.0 * cy * syg2 + cy * cy * sg2;
            let suvg2 = sxyg2 - cx * syg2 - cy * sxg2 + cx * cy * sg2;
            let xbar = sug / n;
            let ybar = svg / m;
            let mu20 = (su2g2 - 2.0 * xbar * sug + count * xbar * xbar).max(0.0);
            let mu02 = (sv2g2 - 2.0 * ybar * svg + count * ybar * ybar).max(0.0);
            let mu11 = suvg2 - ybar * sug - xbar * svg + count * xbar * ybar;
            let a = mu20 + mu02;
            let r = ((mu20 - mu02).powi(2) + 4.0 * mu11 * mu11).sqrt().min(a);
            let eps = 1e-6 * a + 1e-30;
            let eta = (a + r + eps) / (a - r + eps);
            *o = (sg / eta) as f32;
        }
    });
    out
}

/// Matching quality normalised to mean 1 over the windows where it is positive, so that
/// maps of different units (mm, intensity) weigh alike. Fails when no window qualifies.
pub fn matching_quality(img: ArrayView2<f32>, window: usize, name: &str) -> Result<Array2<f32>> {
    check_window(img.dim(), window)?;
    let p = Plane::from_view(img);
    let mut q = matching_quality_raw(&p, window);
    let scale = positive_mean(&q).ok_or_else(|| no_window(name, window))?;
    q.iter_mut().for_each(|v| *v /= scale);
    Ok(Array2::from_shape_vec(img.dim(), q).expect("size"))
}

fn no_window(name: &str, window: usize) -> Error {
    Error::invalid(
        name,
        format!("no {window}x{window} window holds valid, non-flat data (all NaN, constant, or too small?)"),
    )
}

fn positive_mean(v: &[f32]) -> Option<f32> {
    let (s, n) = v.iter().filter(|&&x| x > 0.0).fold((0f64, 0usize), |(s, n), &x| (s + x as f64, n + 1));
    (n > 0).then(|| (s / n as f64) as f32)
}

fn check_window(dim: (usize, usize), window: usize) -> Result<()> {
    if window < 2 {
        return Err(Error::invalid("window", format!("must be at least 2, got {window}")));
    }
    if window + 2 > dim.0 || window + 2 > dim.1 {
        return Err(Error::invalid(
            "window",
            format!("{window} does not fit in an image of shape {dim:?} (needs window + 2 <= H, W)"),
        ));
    }
    Ok(())
}

/// The refinement's coarsest level is at least this many pixels on each side.
const MIN_REFINE_SIDE: usize = 16;

/// Options of [`hybrid_flow`].
#[derive(Clone, Debug)]
pub struct FlowParams {
    /// Template side n = m (pixels, at every pyramid level).
    pub window: usize,
    /// Fraction of windows (per modality, per level) kept as features, in (0, 1].
    pub fraction: f32,
    /// λ1 of eq. 2; the colour weight is 1 - λ1.
    pub shape_weight: f32,
    /// Search radius (pixels, at every level) around the predicted position.
    pub search: usize,
    /// Pyramid levels, including full resolution.
    pub levels: usize,
    /// Standard deviation (pixels at each level) of the densifying Gaussian G.
    pub sigma: f32,
    /// Forward-backward check of every match.
    pub consistency: bool,
    /// Variational refinement of the dense field at every level.
    pub refine: bool,
    /// Smoothness weight of the refinement (in units of the normalised data term).
    pub refine_alpha: f32,
    /// Outer (warping) iterations of the refinement per level.
    pub refine_iterations: usize,
    /// Weight of the gradient-constancy terms relative to the grey texture's.
    pub refine_gradient: f32,
    /// Weight of the chroma terms relative to the grey texture's.
    pub refine_chroma: f32,
    /// Edge weakening of the refinement's smoothness (per unit of grey gradient per pixel).
    pub refine_edge: f32,
    /// Sparse matching at the pyramid levels with index >= this (0 = full resolution too);
    /// None: one level coarser than `refine_from`. Without `refine`, matching runs at every level.
    pub match_from: Option<usize>,
    /// Refinement at the levels with index >= this; finer levels take the upsampled field.
    /// None: [`auto_refine_from`].
    pub refine_from: Option<usize>,
}

impl Default for FlowParams {
    fn default() -> Self {
        FlowParams {
            window: 10,
            fraction: 0.05,
            shape_weight: 0.5,
            search: 4,
            levels: 0,
            sigma: 3.0,
            consistency: true,
            refine: true,
            refine_alpha: 0.05,
            refine_iterations: 5,
            refine_gradient: 1.0,
            refine_chroma: 1.0,
            refine_edge: 5.0,
            match_from: None,
            refine_from: None,
        }
    }
}

/// The number of levels chosen when `levels == 0`: halve while the coarse level keeps at
/// four windows across, up to 5 levels (a reach of about `search * 2^levels` pixels).
pub fn auto_levels(h: usize, w: usize, window: usize) -> usize {
    let mut levels = 1;
    let (mut hh, mut ww) = (h, w);
    while levels < 5 && hh.div_ceil(2) >= 4 * window && ww.div_ceil(2) >= 4 * window {
        hh = hh.div_ceil(2);
        ww = ww.div_ceil(2);
        levels += 1;
    }
    levels
}

/// 2 x 2 block mean ignoring NaN (NaN where the whole block is).
fn downsample(p: &Plane) -> Plane {
    let (w2, h2) = (p.w.div_ceil(2), p.h.div_ceil(2));
    let mut out = Plane::new(w2, h2, f32::NAN);
    out.data.par_chunks_mut(w2).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut s = 0f32;
            let mut n = 0f32;
            for (xx, yy) in [(2 * x, 2 * y), (2 * x + 1, 2 * y), (2 * x, 2 * y + 1), (2 * x + 1, 2 * y + 1)] {
                if xx < p.w && yy < p.h {
                    let v = p.at(xx, yy);
                    if !v.is_nan() {
                        s += v;
                        n += 1.0;
                    }
                }
            }
            if n > 0.0 {
                *o = s / n;
            }
        }
    });
    out
}

/// A dense flow at one pyramid level: two planes.
#[derive(Clone, Debug)]
struct Field {
    u: Plane,
    v: Plane,
}

impl Field {
    fn zeros(w: usize, h: usize) -> Self {
        Field { u: Plane::new(w, h, 0.0), v: Plane::new(w, h, 0.0) }
    }

    /// The flow of the next finer level of size (w, h): coarse pixel i covers fine pixels
    /// 2i and 2i + 1, so fine x samples coarse (x - 0.5) / 2, and vectors double.
    fn upsample(&self, w: usize, h: usize) -> Field {
        let mut out = vec![0f32; 2 * w * h];
        self.upsample_into(w, 2, &mut out);
        let mut f = Field::zeros(w, h);
        f.u.data.par_iter_mut().zip(f.v.data.par_iter_mut()).zip(out.par_chunks(2)).for_each(|((u, v), o)| {
            *u = o[0];
            *v = o[1];
        });
        f
    }

    /// The flow `factor` times finer, w wide, into `out` ((dx, dy) per pixel): fine x
    /// samples coarse (x + 0.5) / factor - 0.5 (bilinear, replicated border), and vectors
    /// scale by `factor`.
    fn upsample_into(&self, w: usize, factor: usize, out: &mut [f32]) {
        let (cw, ch) = (self.u.w, self.u.h);
        let f = factor as f32;
        // Per fine column: the two coarse columns and the weight of the second.
        let cols: Vec<(usize, usize, f32)> = (0..w)
            .map(|x| {
                let c = ((x as f32 + 0.5) / f - 0.5).clamp(0.0, (cw - 1) as f32);
                let x0 = c as usize;
                (x0, (x0 + 1).min(cw - 1), c - x0 as f32)
            })
            .collect();
        out.par_chunks_mut(2 * w).enumerate().for_each(|(y, row)| {
            let c = ((y as f32 + 0.5) / f - 0.5).clamp(0.0, (ch - 1) as f32);
            let y0 = c as usize;
            let (y1, ay) = ((y0 + 1).min(ch - 1), c - y0 as f32);
            let (u0, u1) = (&self.u.data[y0 * cw..][..cw], &self.u.data[y1 * cw..][..cw]);
            let (v0, v1) = (&self.v.data[y0 * cw..][..cw], &self.v.data[y1 * cw..][..cw]);
            for (o, &(x0, x1, ax)) in row.chunks_exact_mut(2).zip(&cols) {
                let lerp = |a: &[f32], b: &[f32]| {
                    (1.0 - ay) * ((1.0 - ax) * a[x0] + ax * a[x1]) + ay * ((1.0 - ax) * b[x0] + ax * b[x1])
                };
                o[0] = f * lerp(u0, u1);
                o[1] = f * lerp(v0, v1);
            }
        });
    }
}

/// One modality at one level: p, q and q's gradients (for the Lucas-Kanade steps).
struct Modality {
    p: Plane,
    q: Plane,
    qx: Plane,
    qy: Plane,
    /// Per-pixel count of missing values in q, as a summed-area table for window checks.
    q_missing: Sat,
    p_missing: Sat,
}

impl Modality {
    fn new(p: Plane, q: Plane) -> Self {
        let (qx, qy) = gradients(&q);
        let q_missing = Sat::build(q.w, q.h, 1, |x, y, v| v[0] = if q.at(x, y).is_nan() { 1.0 } else { 0.0 });
        let p_missing = Sat::build(p.w, p.h, 1, |x, y, v| v[0] = if p.at(x, y).is_nan() { 1.0 } else { 0.0 });
        Modality { p, q, qx, qy, q_missing, p_missing }
    }
}

/// The search order: offsets in [-r, r]² by increasing distance, so that the prediction is
/// tried first and early termination of the SSD prunes most of the others.
fn spiral(r: usize) -> Vec<(i32, i32)> {
    let r = r as i32;
    let mut v: Vec<(i32, i32)> = (-r..=r).flat_map(|dy| (-r..=r).map(move |dx| (dx, dy))).collect();
    v.sort_by_key(|&(dx, dy)| (dx * dx + dy * dy, dy, dx));
    v
}

/// SSD between `t` (window² values) and the window of `img` with top-left (x0, y0), giving up
/// once it exceeds `bound`. `clean` says the window holds no NaN.
#[inline]
fn ssd(t: &[f32], img: &Plane, x0: usize, y0: usize, window: usize, bound: f32) -> f32 {
    let mut s = 0f32;
    for j in 0..window {
        let row = &img.data[(y0 + j) * img.w + x0..][..window];
        let tr = &t[j * window..(j + 1) * window];
        let mut rs = 0f32;
        for (a, b) in tr.iter().zip(row) {
            let d = a - b;
            rs += d * d;
        }
        s += rs;
        if s > bound {
            return f32::INFINITY;
        }
    }
    s
}

/// Best integer top-left position of `t` in `img` around (cx, cy) (top-left coordinates),
/// among windows free of missing data: (x, y, best SSD, runner-up SSD), the runner-up taken
/// among positions at least two pixels from the best (the uniqueness test's second minimum).
fn search_best(
    t: &[f32],
    img: &Plane,
    missing: &Sat,
    cx: i64,
    cy: i64,
    window: usize,
    order: &[(i32, i32)],
) -> Option<(usize, usize, f32, f32)> {
    let mut best: Option<(usize, usize, f32)> = None;
    let mut second = f32::INFINITY;
    let far = |a: (usize, usize), b: (usize, usize)| a.0.abs_diff(b.0) > 1 || a.1.abs_diff(b.1) > 1;
    for &(dx, dy) in order {
        let (x0, y0) = (cx + dx as i64, cy + dy as i64);
        if x0 < 0 || y0 < 0 || x0 as usize + window > img.w || y0 as usize + window > img.h {
            continue;
        }
        let (x0, y0) = (x0 as usize, y0 as usize);
        if missing.sum(0, x0, y0, x0 + window, y0 + window) > 0.5 {
            continue;
        }
        let s = ssd(t, img, x0, y0, window, second);
        if s >= second {
            continue;
        }
        match best {
            Some(b) if s >= b.2 => {
                if far((b.0, b.1), (x0, y0)) {
                    second = s;
                }
            }
            Some(b) => {
                if far((b.0, b.1), (x0, y0)) {
                    second = b.2;
                }
                best = Some((x0, y0, s));
            }
            None => best = Some((x0, y0, s)),
        }
    }
    best.map(|b| (b.0, b.1, b.2, second))
}

/// A match is kept only if its SSD is below this share of the runner-up's (Lowe's ratio
/// test on SSD): periodic or featureless templates match equally well in several places.
const UNIQUENESS: f32 = 0.8;

/// Gauss-Newton (Lucas-Kanade) steps for the sub-pixel offset of template `t` at integer
/// top-left (x0, y0) of q, starting from `init`. None when it leaves [-1, 1]² or meets NaN.
fn lucas_kanade(t: &[f32], m: &Modality, x0: usize, y0: usize, window: usize, init: (f32, f32)) -> Option<(f32, f32)> {
    let q = &m.q;
    let (mut dx, mut dy) = init;
    for _ in 0..4 {
        // Bilinear weights are the same for every template pixel.
        let (ix, iy) = (dx.floor(), dy.floor());
        let (ax, ay) = (dx - ix, dy - iy);
        let bx = x0 as i64 + ix as i64;
        let by = y0 as i64 + iy as i64;
        if bx < 1 || by < 1 || bx as usize + window + 1 >= q.w || by as usize + window + 1 >= q.h {
            return None;
        }
        let (bx, by) = (bx as usize, by as usize);
        let (w00, w01, w10, w11) = ((1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay);
        let (mut hxx, mut hxy, mut hyy, mut bxs, mut bys) = (0f64, 0f64, 0f64, 0f64, 0f64);
        for j in 0..window {
            let r0 = (by + j) * q.w + bx;
            let r1 = r0 + q.w;
            for i in 0..window {
                let s = |p: &Plane| {
                    w00 * p.data[r0 + i] + w01 * p.data[r0 + i + 1] + w10 * p.data[r1 + i] + w11 * p.data[r1 + i + 1]
                };
                let e = s(q) - t[j * window + i];
                let gx = s(&m.qx);
                let gy = s(&m.qy);
                hxx += (gx * gx) as f64;
                hxy += (gx * gy) as f64;
                hyy += (gy * gy) as f64;
                bxs += (gx * e) as f64;
                bys += (gy * e) as f64;
            }
        }
        let det = hxx * hyy - hxy * hxy;
        if !(det.is_finite() && det > 1e-12 * (hxx + hyy).powi(2).max(1e-30)) {
            return None;
        }
        let sx = -(hyy * bxs - hxy * bys) / det;
        let sy = -(hxx * bys - hxy * bxs) / det;
        dx += sx as f32;
        dy += sy as f32;
        if !(dx.abs() <= 1.0 && dy.abs() <= 1.0) {
            return None;
        }
        if sx.abs() < 1e-3 && sy.abs() < 1e-3 {
            break;
        }
    }
    Some((dx, dy))
}

/// One sparse match: feature pixel (x, y) of p, its flow and its weight.
#[derive(Clone, Copy, Debug)]
struct Match {
    x: u32,
    y: u32,
    u: f32,
    v: f32,
    weight: f32,
}

/// The top `fraction` of pixels by `w` (among w > 0), in index order.
fn select(w: &[f32], fraction: f32) -> Vec<u32> {
    let mut positive: Vec<f32> = w.iter().copied().filter(|&v| v > 0.0).collect();
    if positive.is_empty() {
        return Vec::new();
    }
    let k = ((fraction as f64 * positive.len() as f64).round() as usize).clamp(1, positive.len());
    let nth = positive.len() - k;
    let (_, t, _) = positive.select_nth_unstable_by(nth, |a, b| a.total_cmp(b));
    let threshold = *t;
    (0..w.len() as u32).filter(|&i| w[i as usize] >= threshold && w[i as usize] > 0.0).collect()
}

/// Matches the features of one modality from p to q, around the prediction `pred`.
fn match_modality(
    m: &Modality,
    quality: &[f32],
    pred: &Field,
    params: &FlowParams,
    search: usize,
    lambda: f32,
) -> Vec<Match> {
    let features = select(quality, params.fraction);
    if features.is_empty() || lambda <= 0.0 {
        return Vec::new();
    }
    let scale = features.iter().map(|&i| quality[i as usize] as f64).sum::<f64>() / features.len() as f64;
    let window = params.window;
    let half = window / 2;
    let order = spiral(search);
    let (w, h) = (m.p.w, m.p.h);
    let matches: Vec<Option<Match>> = features
        .par_iter()
        .map_init(
            || vec![0f32; window * window],
            |t, &i| {
                let (x, y) = (i as usize % w, i as usize / w);
                let (x0, y0) = (x - half, y - half);
                for j in 0..window {
                    t[j * window..(j + 1) * window].copy_from_slice(&m.p.data[(y0 + j) * w + x0..][..window]);
                }
                let pu = pred.u.at(x, y);
                let pv = pred.v.at(x, y);
                let cx = x0 as i64 + pu.round() as i64;
                let cy = y0 as i64 + pv.round() as i64;
                let (bx, by, best, second) = search_best(t, &m.q, &m.q_missing, cx, cy, window, &order)?;
                if best > UNIQUENESS * second {
                    return None;
                }
                // Sub-pixel: parabola through the SSD of the 4-neighbours, then Lucas-Kanade.
                let at = |xx: i64, yy: i64| -> Option<f32> {
                    if xx < 0 || yy < 0 || xx as usize + window > w || yy as usize + window > h {
                        return None;
                    }
                    let (xx, yy) = (xx as usize, yy as usize);
                    if m.q_missing.sum(0, xx, yy, xx + window, yy + window) > 0.5 {
                        return None;
                    }
                    Some(ssd(t, &m.q, xx, yy, window, f32::INFINITY))
                };
                let (bxi, byi) = (bx as i64, by as i64);
                let s0 = ssd(t, &m.q, bx, by, window, f32::INFINITY);
                let parabola = |a: Option<f32>, b: Option<f32>| -> f32 {
                    match (a, b) {
                        (Some(a), Some(b)) => {
                            let den = a - 2.0 * s0 + b;
                            if den > 0.0 {
                                (0.5 * (a - b) / den).clamp(-0.5, 0.5)
                            } else {
                                0.0
                            }
                        }
                        _ => 0.0,
                    }
                };
                let px = parabola(at(bxi - 1, byi), at(bxi + 1, byi));
                let py = parabola(at(bxi, byi - 1), at(bxi, byi + 1));
                let (sx, sy) = lucas_kanade(t, m, bx, by, window, (px, py)).unwrap_or((px, py));
                let u = (bx as f32 + sx) - x0 as f32;
                let v = (by as f32 + sy) - y0 as f32;
                if params.consistency {
                    // Back from q to p: q's window at the match must find p's feature again.
                    for j in 0..window {
                        t[j * window..(j + 1) * window].copy_from_slice(&m.q.data[(by + j) * w + bx..][..window]);
                    }
                    let back = search_best(t, &m.p, &m.p_missing, x0 as i64, y0 as i64, window, &order)?;
                    if (back.0 as i64 - x0 as i64).abs() > 1 || (back.1 as i64 - y0 as i64).abs() > 1 {
                        return None;
                    }
                }
                let weight = lambda * (quality[i as usize] as f64 / scale).min(4.0) as f32;
                Some(Match { x: x as u32, y: y as u32, u, v, weight })
            },
        )
        .collect();
    matches.into_iter().flatten().collect()
}

/// Running box sum of radius `r` along rows (`horizontal`) or columns, edges not padded:
/// the sum covers only the part of the box inside the image.
fn box_pass(src: &[f32], w: usize, h: usize, r: usize, horizontal: bool) -> Vec<f32> {
    let mut out = vec![0f32; w * h];
    if horizontal {
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let s = &src[y * w..(y + 1) * w];
            let mut acc = 0f64;
            for v in s.iter().take(r.min(w)) {
                acc += *v as f64;
            }
            for x in 0..w {
                if x + r < w {
                    acc += s[x + r] as f64;
                }
                if x > r {
                    acc -= s[x - r - 1] as f64;
                }
                row[x] = acc as f32;
            }
        });
    } else {
        const BLOCK: usize = 64;
        let cols: Vec<(usize, Vec<f32>)> = (0..w.div_ceil(BLOCK))
            .into_par_iter()
            .map(|b| {
                let xs = b * BLOCK;
                let bw = BLOCK.min(w - xs);
                let mut acc = vec![0f64; bw];
                let mut col = vec![0f32; bw * h];
                for yy in 0..r.min(h) {
                    for i in 0..bw {
                        acc[i] += src[yy * w + xs + i] as f64;
                    }
                }
                for y in 0..h {
                    if y + r < h {
                        for i in 0..bw {
                            acc[i] += src[(y + r) * w + xs + i] as f64;
                        }
                    }
                    if y > r {
                        for i in 0..bw {
                            acc[i] -= src[(y - r - 1) * w + xs + i] as f64;
                        }
                    }
                    for i in 0..bw {
                        col[y * bw + i] = acc[i] as f32;
                    }
                }
                (xs, col)
            })
            .collect();
        for (xs, col) in cols {
            let bw = col.len() / h;
            for y in 0..h {
                out[y * w + xs..y * w + xs + bw].copy_from_slice(&col[y * bw..(y + 1) * bw]);
            }
        }
    }
    out
}

/// A Gaussian blur of standard deviation about `sigma` (unit mass, zero padding) by three
/// box passes per axis (three uniform variables of radius r sum to variance r(r + 1)).
fn gaussian_sum(src: &[f32], w: usize, h: usize, sigma: f32) -> Vec<f32> {
    let r = ((((sigma * sigma) as f64 + 0.25).sqrt() - 0.5).round() as usize).max(1);
    let norm = 1.0 / ((2 * r + 1) as f32).powi(6);
    let mut a: Vec<f32> = src.iter().map(|v| v * norm).collect();
    for _ in 0..3 {
        a = box_pass(&a, w, h, r, true);
    }
    for _ in 0..3 {
        a = box_pass(&a, w, h, r, false);
    }
    a
}

/// The dense field of eq. 2 at one level: the sparse corrections to the prediction, spread by
/// normalised Gaussian smoothing (a Gaussian of `sigma` plus fainter ones of 4 and 16 sigma,
/// so that pixels far from any match follow the nearest ones), added to the prediction.
fn densify(matches: &[Match], pred: &Field, sigma: f32) -> Field {
    let (w, h) = (pred.u.w, pred.u.h);
    let mut nu = vec![0f32; w * h];
    let mut nv = vec![0f32; w * h];
    let mut den = vec![0f32; w * h];
    for m in matches {
        let i = m.y as usize * w + m.x as usize;
        nu[i] += m.weight * (m.u - pred.u.data[i]);
        nv[i] += m.weight * (m.v - pred.v.data[i]);
        den[i] += m.weight;
    }
    let blur = |a: &[f32]| -> Vec<f32> {
        let near = gaussian_sum(a, w, h, sigma);
        let far = gaussian_sum(a, w, h, 4.0 * sigma);
        let farther = gaussian_sum(a, w, h, 16.0 * sigma);
        near.iter().zip(far.iter().zip(&farther)).map(|(n, (f, g))| n + 0.02 * f + 4e-4 * g).collect()
    };
    let (bu, bv, bd) = (blur(&nu), blur(&nv), blur(&den));
    let dmax = bd.iter().copied().fold(0f32, f32::max);
    let floor = 1e-7 * dmax;
    let mut out = pred.clone();
    for i in 0..w * h {
        let d = bd[i];
        if d > 0.0 {
            let d = d.max(floor);
            out.u.data[i] += bu[i] / d;
            out.v.data[i] += bv[i] / d;
        }
    }
    out
}

/// The detail of a displacement map: D minus its NaN-aware Gaussian mean of `sigma`. The
/// head's overall curvature is a smooth slope that eqs. 3-5 score highly (its gradient mass
/// is spread evenly over a window, so η is near 1) but that SSD cannot localise along its
/// level lines; matching the detail instead cut the shape-only error by a factor 3 on a
/// synthetic deformation (see tests/test_flow.py).
fn detail(p: &Plane, sigma: f32) -> Plane {
    let valid: Vec<f32> = p.data.iter().map(|v| if v.is_nan() { 0.0 } else { 1.0 }).collect();
    let vals: Vec<f32> = p.data.iter().map(|v| if v.is_nan() { 0.0 } else { *v }).collect();
    let num = gaussian_sum(&vals, p.w, p.h, sigma);
    let den = gaussian_sum(&valid, p.w, p.h, sigma);
    // Differences below a millionth of the map's magnitude are rounding, not shape: zero them,
    // or a flat map would offer its rounding noise as features.
    let (s, n) = vals.iter().zip(&valid).fold((0f64, 0f64), |(s, n), (v, m)| (s + v.abs() as f64, n + *m as f64));
    let tiny = if n > 0.0 { (1e-6 * s / n) as f32 } else { 0.0 };
    let data = p
        .data
        .iter()
        .zip(num.iter().zip(&den))
        .map(|(&v, (&n, &d))| {
            if v.is_nan() || d <= 0.0 {
                f32::NAN
            } else {
                let r = v - n / d;
                if r.abs() <= tiny {
                    0.0
                } else {
                    r
                }
            }
        })
        .collect();
    Plane { w: p.w, h: p.h, data }
}

/// Keeps the matches within max(1 px, 3 x the median deviation) of the dense field.
fn reject_outliers(matches: Vec<Match>, dense: &Field) -> Vec<Match> {
    if matches.len() < 8 {
        return matches;
    }
    let dev = |m: &Match| {
        let i = m.y as usize * dense.u.w + m.x as usize;
        (m.u - dense.u.data[i]).hypot(m.v - dense.v.data[i])
    };
    let mut d: Vec<f32> = matches.iter().map(dev).collect();
    let mid = d.len() / 2;
    let (_, median, _) = d.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let limit = (3.0 * *median).max(1.0);
    matches.into_iter().filter(|m| dev(m) <= limit).collect()
}

/// A copy of a displacement map with its depth discontinuities (and `radius` pixels about
/// them) set to NaN. Where the surface folds away (the chin's silhouette, the nose's side)
/// D jumps by centimetres between neighbours; such contours score highest in eqs. 3-5, but
/// they slide over the surface as the face moves, so they are not material features. A
/// jump is a central-difference gradient above 10 times the map's median gradient.
fn mask_discontinuities(d: &Plane, radius: usize) -> Plane {
    let (gx, gy) = gradients(d);
    let mut mags: Vec<f32> =
        gx.data.iter().zip(&gy.data).filter(|(a, _)| !a.is_nan()).map(|(a, b)| a.hypot(*b)).collect();
    if mags.is_empty() {
        return d.clone();
    }
    let mid = mags.len() / 2;
    let (_, median, _) = mags.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let limit = 10.0 * *median;
    if limit <= 0.0 {
        return d.clone();
    }
    let jumps: Vec<f32> =
        gx.data.iter().zip(&gy.data).map(|(a, b)| if !a.is_nan() && a.hypot(*b) > limit { 1.0 } else { 0.0 }).collect();
    let spread = box_pass(&box_pass(&jumps, d.w, d.h, radius, true), d.w, d.h, radius, false);
    let data = d.data.iter().zip(&spread).map(|(&v, &j)| if j > 0.5 { f32::NAN } else { v }).collect();
    Plane { w: d.w, h: d.h, data }
}

/// Checks of [`hybrid_flow`]'s arguments.
fn check(
    dp: &ArrayView2<f32>,
    tp: &ArrayView3<f32>,
    dq: &ArrayView2<f32>,
    tq: &ArrayView3<f32>,
    params: &FlowParams,
) -> Result<()> {
    let hw = dp.dim();
    if hw.0 == 0 || hw.1 == 0 {
        return Err(Error::invalid("D_p", "must not be empty"));
    }
    if dq.dim() != hw {
        return Err(Error::invalid("D_q", format!("expected the shape of D_p {hw:?}, got {:?}", dq.dim())));
    }
    for (name, t) in [("T_p", tp), ("T_q", tq)] {
        if (t.dim().0, t.dim().1) != hw {
            return Err(Error::invalid(name, format!("expected (H, W) = {hw:?} like D_p, got {:?}", t.dim())));
        }
    }
    if tp.dim().2 != tq.dim().2 {
        return Err(Error::invalid("T_q", format!("expected {} channels like T_p, got {}", tp.dim().2, tq.dim().2)));
    }
    check_window(hw, params.window)?;
    if !(params.fraction > 0.0 && params.fraction <= 1.0) {
        return Err(Error::invalid("fraction", format!("must be in (0, 1], got {}", params.fraction)));
    }
    if !(0.0..=1.0).contains(&params.shape_weight) {
        return Err(Error::invalid("shape_weight", format!("must be in [0, 1], got {}", params.shape_weight)));
    }
    if params.search == 0 || params.search > 64 {
        return Err(Error::invalid("search", format!("must be in [1, 64], got {}", params.search)));
    }
    if params.levels > 12 {
        return Err(Error::invalid("levels", format!("must be at most 12 (0 chooses), got {}", params.levels)));
    }
    if !(params.sigma > 0.0 && params.sigma.is_finite()) {
        return Err(Error::invalid("sigma", format!("must be > 0, got {}", params.sigma)));
    }
    if !(params.refine_alpha > 0.0 && params.refine_alpha.is_finite()) {
        return Err(Error::invalid("refine_alpha", format!("must be > 0, got {}", params.refine_alpha)));
    }
    for (name, v) in [
        ("refine_gradient", params.refine_gradient),
        ("refine_chroma", params.refine_chroma),
        ("refine_edge", params.refine_edge),
    ] {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(Error::invalid(name, format!("must be finite and >= 0, got {v}")));
        }
    }
    Ok(())
}

/// The refinement's finest level by default: the finest with at most this many pixels
/// (256 x 256 maps are refined at full resolution, 512 x 512 maps at 256 x 256).
pub const REFINE_MAX_PIXELS: usize = 1 << 17;

/// The default `refine_from` for an h x w map: the finest level of at most
/// [`REFINE_MAX_PIXELS`] pixels.
pub fn auto_refine_from(h: usize, w: usize) -> usize {
    let (mut hh, mut ww, mut level) = (h, w, 0);
    while hh * ww > REFINE_MAX_PIXELS {
        hh = hh.div_ceil(2);
        ww = ww.div_ceil(2);
        level += 1;
    }
    level
}

/// A texture (H, W, C) as planes: its one channel, or its first three (linear R, G, B).
fn texture_planes(t: &ArrayView3<f32>) -> Vec<Plane> {
    let (h, w, c) = t.dim();
    let k = if c == 1 { 1 } else { 3 };
    let contiguous = t.as_slice();
    (0..k)
        .map(|ch| {
            let mut p = Plane::new(w, h, 0.0);
            p.data.par_chunks_mut(w).enumerate().for_each(|(y, row)| match contiguous {
                Some(s) => {
                    for (o, px) in row.iter_mut().zip(s[y * w * c..(y + 1) * w * c].chunks_exact(c)) {
                        *o = px[ch];
                    }
                }
                None => {
                    for (x, o) in row.iter_mut().enumerate() {
                        *o = t[[y, x, ch]];
                    }
                }
            });
            p
        })
        .collect()
}

/// Luminance of [`texture_planes`]: the one plane, or Rec. 709 weights of R, G, B.
fn luminance(planes: &[Plane]) -> Plane {
    if planes.len() == 1 {
        return planes[0].clone();
    }
    let (r, g, b) = (&planes[0], &planes[1], &planes[2]);
    let mut out = Plane::new(r.w, r.h, 0.0);
    out.data.par_chunks_mut(r.w).enumerate().for_each(|(y, row)| {
        let i = y * r.w;
        for (x, o) in row.iter_mut().enumerate() {
            *o = 0.2126 * r.data[i + x] + 0.7152 * g.data[i + x] + 0.0722 * b.data[i + x];
        }
    });
    out
}

/// Gamma encoding `max(x, 0)^(1/2.2)`, by a table over sqrt(x) (interpolation error below 4e-5
/// on [0, 1]; `powf` above 1).
fn gamma(x: f32) -> f32 {
    const N: usize = 1024;
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| (0..N + 2).map(|i| (i as f64 / N as f64).powf(2.0 / 2.2) as f32).collect());
    let x = x.max(0.0);
    if x > 1.0 {
        return x.powf(1.0 / 2.2);
    }
    if x.is_nan() {
        return x;
    }
    let s = x.sqrt() * N as f32;
    let i = (s as usize).min(N - 1);
    let a = s - i as f32;
    table[i] * (1.0 - a) + table[i + 1] * a
}

fn encode(p: &Plane) -> Plane {
    let mut out = Plane::new(p.w, p.h, 0.0);
    out.data.par_chunks_mut(p.w).zip(p.data.par_chunks(p.w)).for_each(|(o, s)| {
        for (o, s) in o.iter_mut().zip(s) {
            *o = gamma(*s);
        }
    });
    out
}

/// Chroma R' - G' and B' - G' (gamma-encoded) of RGB planes; none for a grey texture.
fn chroma(planes: &[Plane]) -> Vec<Plane> {
    if planes.len() < 3 {
        return Vec::new();
    }
    let (r, g, b) = (encode(&planes[0]), encode(&planes[1]), encode(&planes[2]));
    let minus = |a: &Plane| Plane { w: a.w, h: a.h, data: a.data.par_iter().zip(&g.data).map(|(a, g)| a - g).collect() };
    vec![minus(&r), minus(&b)]
}

/// The hybrid shape + colour flow F_pq (H, W, 2) of eq. 2, dense and finite everywhere.
///
/// All work happens from the finest pyramid level any stage uses (with the refinement, the
/// finer of `match_from` and `refine_from`): the maps are reduced to it first, and its field
/// is upsampled to full resolution at the end.
pub fn hybrid_flow(
    dp: ArrayView2<f32>,
    tp: ArrayView3<f32>,
    dq: ArrayView2<f32>,
    tq: ArrayView3<f32>,
    params: &FlowParams,
) -> Result<Array3<f32>> {
    check(&dp, &tp, &dq, &tq, params)?;
    let (h, w) = dp.dim();
    let use_shape = params.shape_weight > 0.0;
    let use_colour = params.shape_weight < 1.0;
    let (mut raw_p, mut raw_q) = (Plane::from_view(dp), Plane::from_view(dq));
    let (mut tex_p, mut tex_q) = (texture_planes(&tp), texture_planes(&tq));
    let all_nan = |p: &[Plane]| (0..w * h).all(|i| p.iter().any(|c| c.data[i].is_nan()));
    for (name, nan) in [
        ("D_p", all_nan(std::slice::from_ref(&raw_p))),
        ("D_q", all_nan(std::slice::from_ref(&raw_q))),
        ("T_p", all_nan(&tex_p)),
        ("T_q", all_nan(&tex_q)),
    ] {
        if nan {
            return Err(Error::invalid(name, "is all NaN: nothing to align"));
        }
    }
    let levels = if params.levels == 0 { auto_levels(h, w, params.window) } else { params.levels };
    // The refinement continues coarser than the matching can (no window to fit).
    let mut all_levels = levels;
    if params.refine {
        let (mut hh, mut ww) = (h, w);
        for _ in 1..all_levels {
            hh = hh.div_ceil(2);
            ww = ww.div_ceil(2);
        }
        while all_levels < 12 && hh.div_ceil(2) >= MIN_REFINE_SIDE && ww.div_ceil(2) >= MIN_REFINE_SIDE {
            hh = hh.div_ceil(2);
            ww = ww.div_ceil(2);
            all_levels += 1;
        }
    }
    // Without the refinement nothing else works at the finer levels: match at every one.
    let refine_from = params.refine_from.unwrap_or_else(|| auto_refine_from(h, w));
    let match_from = if params.refine { params.match_from.unwrap_or(refine_from + 1) } else { 0 };
    let first = if params.refine { match_from.min(refine_from).min(all_levels - 1) } else { 0 };
    let radius = params.window / 2;
    for _ in 0..first {
        (raw_p, raw_q) = (downsample(&raw_p), downsample(&raw_q));
        tex_p = tex_p.iter().map(downsample).collect();
        tex_q = tex_q.iter().map(downsample).collect();
    }
    // Pyramids, index 0 = level `first`.
    let mut shape = vec![(mask_discontinuities(&raw_p, radius), mask_discontinuities(&raw_q, radius))];
    let mut colour = vec![(luminance(&tex_p), luminance(&tex_q))];
    let n_levels = all_levels - first;
    let mut var: Vec<VarLevel> = Vec::new();
    if params.refine {
        let mut level = VarLevel {
            grey: (encode(&colour[0].0), encode(&colour[0].1)),
            chroma: chroma(&tex_p).into_iter().zip(chroma(&tex_q)).collect(),
        };
        loop {
            let next = (var.len() + 1 < n_levels).then(|| VarLevel {
                grey: (downsample(&level.grey.0), downsample(&level.grey.1)),
                chroma: level.chroma.iter().map(|(a, b)| (downsample(a), downsample(b))).collect(),
            });
            var.push(level);
            match next {
                Some(next) => level = next,
                None => break,
            }
        }
    }
    for _ in 1..n_levels {
        let (a, b) = shape.last().expect("level");
        let next = (downsample(a), downsample(b));
        shape.push(next);
        let (a, b) = colour.last().expect("level");
        let next = (downsample(a), downsample(b));
        colour.push(next);
    }
    let detail_sigma = params.window as f32 / 2.0;
    for pair in shape.iter_mut() {
        *pair = (detail(&pair.0, detail_sigma), detail(&pair.1, detail_sigma));
    }
    let mut field: Option<Field> = None;
    for level in (first..all_levels).rev() {
        let li = level - first;
        let (lw, lh) = (shape[li].0.w, shape[li].0.h);
        let pred = match &field {
            None => Field::zeros(lw, lh),
            Some(f) => f.upsample(lw, lh),
        };
        let mut matches = Vec::new();
        let fits = params.window + 2 <= lw && params.window + 2 <= lh;
        if fits && level < levels && level >= match_from {
            for (on, lambda, (p, q)) in [
                (use_shape, params.shape_weight, &shape[li]),
                (use_colour, 1.0 - params.shape_weight, &colour[li]),
            ] {
                if !on {
                    continue;
                }
                let quality = matching_quality_raw(p, params.window);
                let m = Modality::new(p.clone(), q.clone());
                // The coarsest level searches twice as far: there is no prediction yet.
                let search = if level + 1 == levels { 2 * params.search } else { params.search };
                let found = match_modality(&m, &quality, &pred, params, search, lambda);
                matches.extend(found);
            }
        }
        let mut dense = if matches.is_empty() {
            pred
        } else {
            let mut dense = densify(&matches, &pred, params.sigma);
            // Drop the matches that disagree with the field of all the others, then again.
            for _ in 0..2 {
                let before = matches.len();
                matches = reject_outliers(matches, &dense);
                if matches.is_empty() || matches.len() == before {
                    break;
                }
                dense = densify(&matches, &pred, params.sigma);
            }
            dense
        };
        if params.refine && level >= refine_from {
            refine(&shape[li], &var[li], &mut dense, params);
        }
        field = Some(dense);
    }
    let f = field.expect("at least one level");
    let mut out = Array3::<f32>::zeros((h, w, 2));
    let slice = out.as_slice_mut().expect("standard layout");
    if first == 0 {
        slice.par_chunks_mut(2 * w).enumerate().for_each(|(y, row)| {
            for (x, o) in row.chunks_exact_mut(2).enumerate() {
                o[0] = f.u.at(x, y);
                o[1] = f.v.at(x, y);
            }
        });
    } else {
        f.upsample_into(w, 1 << first, slice);
    }
    Ok(out)
}

/// RMS of the central-difference gradient over the pixels where it is defined.
fn rms_gradient(p: &Plane) -> f32 {
    let (gx, gy) = gradients(p);
    let (s, n) = gx
        .data
        .iter()
        .zip(&gy.data)
        .filter(|(a, _)| !a.is_nan())
        .fold((0f64, 0usize), |(s, n), (a, b)| (s + (a * a + b * b) as f64, n + 1));
    if n > 0 && s > 0.0 {
        (s / n as f64).sqrt() as f32
    } else {
        0.0
    }
}

/// Where the shape is the more informative modality: `Ss / (Ss + Sc)`, with S the smaller
/// eigenvalue of each modality's structure tensor (gradients of `shape` and `grey`, both at
/// the grey's scale) summed over a Gaussian of `radius` pixels.
fn shape_confidence(shape: &[f32], grey: &[f32], w: usize, h: usize, radius: f32) -> Vec<f32> {
    let lmin = |img: &[f32]| -> Vec<f32> {
        let (gx, gy) = crate::variational::grad(img, w, h);
        let xx: Vec<f32> = gx.iter().map(|a| a * a).collect();
        let xy: Vec<f32> = gx.iter().zip(&gy).map(|(a, b)| a * b).collect();
        let yy: Vec<f32> = gy.iter().map(|b| b * b).collect();
        let (xx, xy, yy) = (gaussian_sum(&xx, w, h, radius), gaussian_sum(&xy, w, h, radius), gaussian_sum(&yy, w, h, radius));
        (0..w * h)
            .map(|i| {
                let (a, b, c) = (xx[i], xy[i], yy[i]);
                (0.5 * (a + c - ((a - c) * (a - c) + 4.0 * b * b).sqrt())).max(0.0)
            })
            .collect()
    };
    let (s, c) = (lmin(shape), lmin(grey));
    s.iter().zip(&c).map(|(s, c)| if s + c > 0.0 { s / (s + c) } else { 0.5 }).collect()
}

/// The RMS gradient (per pixel) other channels are scaled to when the grey texture is flat:
/// a strongly textured image's (the rig's grey has about 0.03, tests/test_flow.py's 0.06).
const FLAT_TEXTURE_REFERENCE: f32 = 0.1;

/// Whether the shape term of the refinement is weighted by [`shape_confidence`].
const SHAPE_CONFIDENCE: bool = true;
/// Scale (in median absolute residuals) of the shape term's redescending penalty.
const SHAPE_REDESCENDING: f32 = 2.0;

/// (colour, shape) weights of the refinement's data terms for λ1 = `shape_weight`: λ2 and λ1
/// divided by the larger, so that λ1 = 0.5 adds shape at full weight without halving colour.
fn modality_weights(shape_weight: f32) -> (f32, f32) {
    let m = shape_weight.max(1.0 - shape_weight);
    ((1.0 - shape_weight) / m, shape_weight / m)
}

/// One pyramid level's images for the variational refinement.
struct VarLevel {
    /// Gamma-encoded grey of p and q.
    grey: (Plane, Plane),
    /// Chroma (R' - G', B' - G') of p and q, gamma-encoded; empty for grey textures.
    chroma: Vec<(Plane, Plane)>,
}


/// Variational refinement of a dense field at one level ([`crate::variational`]): Charbonnier
/// data terms on the grey texture (brightness and gradient constancy), its chroma and the
/// displacement map's detail, weighted by 1 - λ1 (colour) and λ1 (shape); each non-grey
/// channel is scaled to the grey's RMS gradient, so the weights compare like with like.
fn refine(shape: &(Plane, Plane), var: &VarLevel, f: &mut Field, params: &FlowParams) {
    let (w, h) = (f.u.w, f.u.h);
    let (colour_w, shape_w) = modality_weights(params.shape_weight);
    let (gp, gq) = &var.grey;
    let grey_rms = rms_gradient(gp);
    // Shape is gated against colour only where there is colour to compare with.
    let gate = colour_w > 0.0 && grey_rms > 0.0;
    let reference = if grey_rms > 0.0 { grey_rms } else { FLAT_TEXTURE_REFERENCE };
    let scaled = |p: &Plane, q: &Plane| -> (Vec<f32>, Vec<f32>) {
        let s = rms_gradient(p);
        let s = if s > 0.0 { reference / s } else { 0.0 };
        (p.data.iter().map(|v| v * s).collect(), q.data.iter().map(|v| v * s).collect())
    };
    let mut owned: Vec<(Vec<f32>, Vec<f32>, f32)> = Vec::new();
    if colour_w > 0.0 {
        owned.push((gp.data.clone(), gq.data.clone(), colour_w));
        let (px, py) = crate::variational::grad(&gp.data, w, h);
        let (qx, qy) = crate::variational::grad(&gq.data, w, h);
        owned.push((px, qx, colour_w * params.refine_gradient));
        owned.push((py, qy, colour_w * params.refine_gradient));
        for (p, q) in &var.chroma {
            let (p, q) = scaled(p, q);
            owned.push((p, q, colour_w * params.refine_chroma));
        }
    }
    let n_colour = owned.len();
    let mut shape_conf: Option<Vec<f32>> = None;
    if shape_w > 0.0 {
        let (p, q) = scaled(&shape.0, &shape.1);
        if SHAPE_CONFIDENCE && gate {
            shape_conf = Some(shape_confidence(&p, &gp.data, w, h, 3.0));
        }
        owned.push((p, q, shape_w));
    }
    let channels: Vec<crate::variational::Channel> = owned
        .iter()
        .enumerate()
        .map(|(k, (p, q, wt))| crate::variational::Channel {
            p,
            q,
            weight: *wt,
            confidence: if k >= n_colour { shape_conf.as_deref() } else { None },
            redescending: (gate && k >= n_colour).then_some(SHAPE_REDESCENDING),
        })
        .collect();
    let prm = crate::variational::VarParams {
        alpha: params.refine_alpha,
        edge: params.refine_edge,
        outer: params.refine_iterations,
        ..Default::default()
    };
    crate::variational::refine_level(&channels, Some(&gp.data), &mut f.u.data, &mut f.v.data, w, h, &prm);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texture(w: usize, h: usize, shift: (f32, f32)) -> Plane {
        let mut p = Plane::new(w, h, 0.0);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f32 - shift.0, y as f32 - shift.1);
                p.data[y * w + x] = (0.31 * xf).sin() * (0.23 * yf).cos()
                    + 0.5 * (0.11 * xf + 0.17 * yf).sin()
                    + 0.3 * (0.53 * xf - 0.41 * yf).cos();
            }
        }
        p
    }

    #[test]
    fn quality_zero_on_flat_and_positive_on_texture() {
        let flat = Plane::new(30, 30, 1.0);
        assert!(matching_quality_raw(&flat, 10).iter().all(|&v| v == 0.0));
        let t = texture(30, 30, (0.0, 0.0));
        let q = matching_quality_raw(&t, 10);
        assert!(q[15 * 30 + 15] > 0.0);
        // The window must fit: border pixels get 0.
        assert_eq!(q[0], 0.0);
    }

    #[test]
    fn quality_matches_direct_evaluation_of_eq5() {
        let t = texture(24, 24, (0.0, 0.0));
        let q = matching_quality_raw(&t, 6);
        let (gx, gy) = gradients(&t);
        let (x, y) = (12usize, 11usize);
        let (x0, y0) = (x - 3, y - 3);
        let c = 2.5f64;
        let (mut sg, mut sxg, mut syg) = (0f64, 0f64, 0f64);
        for j in 0..6 {
            for i in 0..6 {
                let g = ((gx.at(x0 + i, y0 + j).powi(2) + gy.at(x0 + i, y0 + j).powi(2)) as f64).sqrt();
                sg += g;
                sxg += (i as f64 - c) * g;
                syg += (j as f64 - c) * g;
            }
        }
        let (xb, yb) = (sxg / 6.0, syg / 6.0);
        let (mut m20, mut m02, mut m11) = (0f64, 0f64, 0f64);
        for j in 0..6 {
            for i in 0..6 {
                let g = ((gx.at(x0 + i, y0 + j).powi(2) + gy.at(x0 + i, y0 + j).powi(2)) as f64).sqrt();
                let a = (i as f64 - c) * g - xb;
                let b = (j as f64 - c) * g - yb;
                m20 += a * a;
                m02 += b * b;
                m11 += a * b;
            }
        }
        let r = ((m20 - m02).powi(2) + 4.0 * m11 * m11).sqrt();
        let eta = (m20 + m02 + r) / (m20 + m02 - r);
        let want = sg / eta;
        let got = q[y * 24 + x] as f64;
        assert!((got - want).abs() < 1e-4 * want, "{got} vs {want}");
    }

    #[test]
    fn translation_is_recovered() {
        let (w, h) = (96, 80);
        let p = texture(w, h, (0.0, 0.0));
        let q = texture(w, h, (3.4, -2.3));
        let tp = Array3::from_shape_vec((h, w, 1), p.data.clone()).unwrap();
        let tq = Array3::from_shape_vec((h, w, 1), q.data.clone()).unwrap();
        let dp = p.to_array();
        let dq = q.to_array();
        let f = hybrid_flow(dp.view(), tp.view(), dq.view(), tq.view(), &FlowParams::default()).unwrap();
        let mean_u = f.slice(ndarray::s![20..60, 20..76, 0]).mean().unwrap();
        let mean_v = f.slice(ndarray::s![20..60, 20..76, 1]).mean().unwrap();
        assert!((mean_u - 3.4).abs() < 0.05 && (mean_v + 2.3).abs() < 0.05, "{mean_u} {mean_v}");
    }

    #[test]
    fn bad_arguments_are_refused() {
        let d = Array2::<f32>::zeros((20, 20));
        let t = Array3::<f32>::zeros((20, 20, 3));
        let mut p = FlowParams { window: 30, ..FlowParams::default() };
        assert!(hybrid_flow(d.view(), t.view(), d.view(), t.view(), &p).unwrap_err().to_string().starts_with("window"));
        p.window = 4;
        p.fraction = 0.0;
        assert!(hybrid_flow(d.view(), t.view(), d.view(), t.view(), &p)
            .unwrap_err()
            .to_string()
            .starts_with("fraction"));
        p.fraction = 0.05;
        let nan = Array2::<f32>::from_elem((20, 20), f32::NAN);
        assert!(hybrid_flow(nan.view(), t.view(), d.view(), t.view(), &p).unwrap_err().to_string().starts_with("D_p"));
    }
}
