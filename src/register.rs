//! Rigid registration of displacement maps (paper §3.1): ICP whose nearest-point search is a
//! lookup in the reference map, and resampling of a moved frame into the reference pose.
//!
//! Both maps live on the same ellipsoid grid. A moving pixel gives the point
//! `p = c + D_m(x, y) v(x, y)`; the current estimate `T` moves it to `q = T p`. The
//! correspondence of `q` is the reference surface point on the ray through `q`:
//! `q` is projected into the reference grid (its parametric lon, lat), the reference map is
//! read there bilinearly, and the match is `c + D_r v_q` with `v_q` the unit ray through `q`.
//! One lookup per point makes each iteration O(points), with no search structure.
//!
//! The update is solved in closed form: Horn's quaternion method (equivalent to Kabsch's
//! SVD, and never a reflection) for point-to-point, the linearised 6x6 normal equations for
//! point-to-plane (normals from the reference map's gradients, lightly smoothed).
//!
//! Speed: the setup is one parallel pass over bands of [`BAND`] rows that smooths the
//! reference, takes its normals and packs it into one table of (D, normal) cells, and writes
//! the moving points (structure of arrays) in place, with no full-size temporaries. Each
//! iteration is one lookup pass (which also counts the residuals' histogram per chunk, from
//! which the median and the trimming cut are selected exactly) and one accumulation pass over
//! blocks of [`LANES`] points, written as fixed-width lane loops that
//! the compiler vectorises (AVX-512 or AVX2 chosen at run time; the fused multiply-adds are
//! explicit `mul_add`s, correctly rounded on every path, so every path gives the same bits). The two angles of a point come from a polynomial
//! arctangent accurate to 3e-12 rad (1e-9 of a pixel at 512 columns). Sums are formed per
//! lane and per chunk of [`CHUNK`] points and combined in a fixed order, so results are
//! bitwise identical for any number of threads. The lookups are stored a block of [`LANES`]
//! points at a time, one array per component, so that both passes load and store whole
//! vectors; on the AVX paths the lookup reads a position's four cells with two loads (the
//! cells `i, i + 1` and `i + w, i + w + 1` are adjacent in the table) and transposes them,
//! rather than gathering every component, and on AVX-512 interpolates them in whole vectors.

// Small fixed-size matrix code reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

use ndarray::{Array3, ArrayView2, ArrayView3, ArrayViewMut2, ArrayViewMut3, Axis};
use rayon::prelude::*;

use crate::ellipsoid::{Ellipsoid, Grid};
use crate::error::{require_finite, Error, Result};


/// Points per chunk of every reduction. Fixed, so sums never depend on the thread count.
const CHUNK: usize = 4096;

/// Points per block of the lane loops (a multiple of every SIMD width used; CHUNK is a
/// multiple of it).
const LANES: usize = 8;

/// The least robust scale (mm) of the Huber and Tukey weights.
const SCALE_FLOOR_MM: f64 = 0.05;

/// A rigid transform as a 4x4 row-major matrix, x' = R x + t.
pub type Transform = [[f64; 4]; 4];

/// The error metric of an ICP update.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    PointToPoint,
    PointToPlane,
}

/// Weighting of residuals after trimming; `k` is in units of the robust scale
/// (1.4826 x the median absolute residual of the kept pairs, at least 0.05 mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Loss {
    L2,
    Huber(f64),
    Tukey(f64),
}

/// Options of [`icp`].
#[derive(Clone, Copy, Debug)]
pub struct IcpParams {
    pub method: Method,
    pub max_iterations: usize,
    /// Converged when the update moves no point of the moving set by more than this (mm).
    pub tolerance: f64,
    /// Fraction of the pairs (smallest residuals first) kept each iteration, in (0, 1].
    pub trim: f64,
    pub loss: Loss,
    /// Pairs farther apart than this (mm) are ignored.
    pub max_distance: f64,
    /// Standard deviation (pixels) of the NaN-aware Gaussian that smooths the reference
    /// before its normals are taken; 0 takes them from the map as it is.
    pub normal_sigma: f64,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            method: Method::PointToPlane,
            max_iterations: 50,
            tolerance: 1e-4,
            trim: 1.0,
            loss: Loss::Huber(3.0),
            max_distance: 10.0,
            normal_sigma: DEFAULT_NORMAL_SIGMA,
        }
    }
}

/// The default of [`IcpParams::normal_sigma`].
pub const DEFAULT_NORMAL_SIGMA: f64 = 0.7;

/// What [`icp`] found.
#[derive(Clone, Copy, Debug)]
pub struct IcpOutcome {
    /// Moves the moving map's points onto the reference surface.
    pub transform: Transform,
    /// RMS distance (mm) of the kept pairs at `transform`.
    pub rms: f64,
    pub iterations: usize,
    pub converged: bool,
    /// Pairs kept at `transform` (after trimming).
    pub inliers: usize,
    /// Fraction of the moving points that found a correspondence within `max_distance`.
    pub fitness: f64,
    /// Moving points taking part (masked and finite).
    pub points: usize,
}

fn check_transform(name: &str, t: &Transform) -> Result<()> {
    require_finite(name, t.iter().flatten())?;
    let r = [[t[0][0], t[0][1], t[0][2]], [t[1][0], t[1][1], t[1][2]], [t[2][0], t[2][1], t[2][2]]];
    for i in 0..3 {
        for j in 0..3 {
            let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
            let expected = if i == j { 1.0 } else { 0.0 };
            if (d - expected).abs() > 1e-5 {
                return Err(Error::invalid(name, "must be rigid: its 3x3 block is not a rotation"));
            }
        }
    }
    if (t[3][0], t[3][1], t[3][2], t[3][3]) != (0.0, 0.0, 0.0, 1.0) {
        return Err(Error::invalid(name, "last row must be (0, 0, 0, 1)"));
    }
    Ok(())
}

#[inline]
fn apply(t: &Transform, p: [f64; 3]) -> [f64; 3] {
    [
        t[0][0] * p[0] + t[0][1] * p[1] + t[0][2] * p[2] + t[0][3],
        t[1][0] * p[0] + t[1][1] * p[1] + t[1][2] * p[2] + t[1][3],
        t[2][0] * p[0] + t[2][1] * p[1] + t[2][2] * p[2] + t[2][3],
    ]
}

/// The product `a b` (apply `b`, then `a`).
pub fn compose(a: &Transform, b: &Transform) -> Transform {
    let mut out = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            out[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// The inverse of a rigid transform.
pub fn invert(t: &Transform) -> Transform {
    let mut out = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = t[j][i];
        }
        out[i][3] = -(0..3).map(|k| t[k][i] * t[k][3]).sum::<f64>();
    }
    out[3][3] = 1.0;
    out
}

/// The identity transform.
pub const IDENTITY: Transform = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

/// Bilinear read of a NaN-holed map at a fractional pixel position (pixel centres at
/// integers). Neighbours without data drop out and the rest are renormalised, provided they
/// carry at least `min_weight` of the weight; outside the grid, or below it, `None`.
#[inline]
fn bilinear(map: &ArrayView2<f32>, col: f64, row: f64, min_weight: f64) -> Option<f64> {
    let (h, w) = map.dim();
    if !(col >= 0.0 && row >= 0.0 && col <= (w - 1) as f64 && row <= (h - 1) as f64) {
        return None;
    }
    let x0 = (col.floor() as usize).min(w - 2);
    let y0 = (row.floor() as usize).min(h - 2);
    let fx = col - x0 as f64;
    let fy = row - y0 as f64;
    let taps = [
        (y0, x0, (1.0 - fx) * (1.0 - fy)),
        (y0, x0 + 1, fx * (1.0 - fy)),
        (y0 + 1, x0, (1.0 - fx) * fy),
        (y0 + 1, x0 + 1, fx * fy),
    ];
    let (mut sum, mut weight) = (0.0, 0.0);
    for (y, x, k) in taps {
        let v = map[[y, x]];
        if v.is_finite() && k > 0.0 {
            sum += k * v as f64;
            weight += k;
        }
    }
    if weight >= min_weight && weight > 0.0 {
        Some(sum / weight)
    } else {
        None
    }
}

/// The sine and cosine of every column's longitude and every row's latitude: a pixel's ray
/// is then a few multiplications, the same numbers as [`Ellipsoid::direction`] gives.
struct Trig {
    sin_lon: Vec<f64>,
    cos_lon: Vec<f64>,
    sin_lat: Vec<f64>,
    cos_lat: Vec<f64>,
}

impl Trig {
    fn new(grid: &Grid) -> Self {
        let (sin_lon, cos_lon) = (0..grid.width).map(|x| grid.lon(x as f64).sin_cos()).unzip();
        let (sin_lat, cos_lat) = (0..grid.height).map(|y| grid.lat(y as f64).sin_cos()).unzip();
        Trig { sin_lon, cos_lon, sin_lat, cos_lat }
    }

    /// The unit ray of pixel (x, y), as [`Ellipsoid::direction`] computes it.
    #[cfg(test)]
    fn direction(&self, e: &Ellipsoid, x: usize, y: usize) -> [f64; 3] {
        let (sl, cl, sp, cp) = (self.sin_lon[x], self.cos_lon[x], self.sin_lat[y], self.cos_lat[y]);
        let local = [e.radii[0] * cp * sl, e.radii[1] * sp, e.radii[2] * cp * cl];
        let mut w = [0.0; 3];
        for (k, wk) in w.iter_mut().enumerate() {
            *wk = local[0] * e.axes[0][k] + local[1] * e.axes[1][k] + local[2] * e.axes[2][k];
        }
        let n = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        [w[0] / n, w[1] / n, w[2] / n]
    }
}

/// Every pixel's unit ray ([`Trig::direction`]), one row-major array per coordinate (the
/// tests' unbanded reference).
#[cfg(test)]
struct Rays {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
}

#[cfg(test)]
impl Rays {
    fn new(e: &Ellipsoid, grid: &Grid) -> Self {
        let trig = Trig::new(grid);
        let (w, n) = (grid.width, grid.width * grid.height);
        let (mut x, mut y, mut z) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        x.par_chunks_mut(w).zip(y.par_chunks_mut(w)).zip(z.par_chunks_mut(w)).enumerate().for_each(|(row, ((rx, ry), rz))| {
            for col in 0..w {
                let v = trig.direction(e, col, row);
                (rx[col], ry[col], rz[col]) = (v[0], v[1], v[2]);
            }
        });
        Rays { x, y, z }
    }
}

/// Outward unit normals of the surface `c + D v` of a map, from central differences of the
/// surface points over the grid (one-sided at holes and edges), NaN where a direction has no
/// neighbour with data.
pub fn map_normals(map: &ArrayView2<f32>, e: &Ellipsoid, grid: &Grid) -> Array3<f32> {
    let (h, w) = map.dim();
    let flat: Vec<f32> = map.iter().copied().collect();
    let trig = Trig::new(grid);
    let input = BandInput { map: &flat, w, e, trig: &trig, taps: &[] };
    let mut out = Array3::<f32>::zeros((h, w, 3));
    out.axis_chunks_iter_mut(Axis(0), BAND).into_par_iter().enumerate().for_each_init(BandScratch::default, |sc, (b, mut part)| {
        let rows = b * BAND..((b + 1) * BAND).min(h);
        let y0 = rows.start;
        band_normals(&input, rows.start, rows.end, sc);
        for y in rows {
            for (x, nv) in sc.normal[(y - y0) * w..(y - y0 + 1) * w].iter().enumerate() {
                for k in 0..3 {
                    part[[y - y0, x, k]] = nv[k];
                }
            }
        }
    });
    out
}

/// The outward unit normal at surface point `p` from its right, left, down and up
/// neighbours (each with a flag: the pixel exists), NaN where it has none. Branch-free, so
/// that a row loop of it vectorises.
#[inline(always)]
fn normal_at(
    p: [f64; 3],
    c: [f64; 3],
    right: ([f64; 3], bool),
    left: ([f64; 3], bool),
    down: ([f64; 3], bool),
    up: ([f64; 3], bool),
) -> [f32; 3] {
    // A neighbour counts where it exists and has data; with one side missing the difference
    // is one-sided (against p itself).
    let ok = |n: ([f64; 3], bool)| n.1 & n.0[0].is_finite();
    let (r_ok, l_ok, d_ok, u_ok) = (ok(right), ok(left), ok(down), ok(up));
    let pick = |n: [f64; 3], ok: bool| if ok { n } else { p };
    let diff = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dx = diff(pick(right.0, r_ok), pick(left.0, l_ok));
    let dy = diff(pick(down.0, d_ok), pick(up.0, u_ok));
    // Columns run towards +x (the face's left), rows downwards: dx x dy points into the head,
    // so the outward normal is dy x dx.
    let n = [dy[1] * dx[2] - dy[2] * dx[1], dy[2] * dx[0] - dy[0] * dx[2], dy[0] * dx[1] - dy[1] * dx[0]];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    let v = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
    let s = if n[0] * v[0] + n[1] * v[1] + n[2] * v[2] < 0.0 { -1.0 } else { 1.0 };
    let valid = p[0].is_finite() & (r_ok | l_ok) & (d_ok | u_ok) & (len > 0.0) & len.is_finite();
    if valid {
        [(s * n[0] / len) as f32, (s * n[1] / len) as f32, (s * n[2] / len) as f32]
    } else {
        [f32::NAN; 3]
    }
}

/// [`map_normals`] of a row-major map `w` pixels wide, unbanded: the tests' reference for
/// [`band_normals`]'s bands, halo rows and SIMD builds (both use [`normal_row`]; the
/// arithmetic itself is checked against numpy's differences in tests/test_icp_kernel.py).
#[cfg(test)]
fn normals_of(map: &[f32], w: usize, e: &Ellipsoid, rays: &Rays) -> Vec<[f32; 3]> {
    let h = map.len() / w;
    // Surface points once per pixel, one array per coordinate (NaN where there is no data).
    let mut pts = [vec![f64::NAN; h * w], vec![f64::NAN; h * w], vec![f64::NAN; h * w]];
    let [px, py, pz] = &mut pts;
    px.par_chunks_mut(w).zip(py.par_chunks_mut(w)).zip(pz.par_chunks_mut(w)).enumerate().for_each(|(y, ((rx, ry), rz))| {
        let src = &map[y * w..(y + 1) * w];
        let (vx, vy, vz) = (&rays.x[y * w..(y + 1) * w], &rays.y[y * w..(y + 1) * w], &rays.z[y * w..(y + 1) * w]);
        for x in 0..w {
            let d = src[x];
            let v = [vx[x], vy[x], vz[x]];
            let ok = d.is_finite();
            let d = d as f64;
            rx[x] = if ok { e.centre[0] + d * v[0] } else { f64::NAN };
            ry[x] = if ok { e.centre[1] + d * v[1] } else { f64::NAN };
            rz[x] = if ok { e.centre[2] + d * v[2] } else { f64::NAN };
        }
    });
    let [px, py, pz] = &pts;
    let mut out = vec![[f32::NAN; 3]; h * w];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let span = |r: usize| r * w..(r + 1) * w;
        let rows = |r: usize| [&px[span(r)], &py[span(r)], &pz[span(r)]];
        normal_row(row, e.centre, rows(y), (rows(y.saturating_sub(1)), y > 0), (rows((y + 1).min(h - 1)), y + 1 < h));
    });
    out
}

/// The normals of one row of surface points `cur` (one slice per coordinate), from it and
/// the rows above and below, each flagged whether it exists (a missing row is given as any
/// row of the map, e.g. `cur`, and not read as a neighbour).
#[inline(always)]
fn normal_row(row: &mut [[f32; 3]], c: [f64; 3], cur: [&[f64]; 3], up: ([&[f64]; 3], bool), down: ([&[f64]; 3], bool)) {
    let w = row.len();
    let ([cx, cy, cz], [ux, uy, uz], [dx, dy, dz]) = (cur, up.0, down.0);
    let (has_up, has_down) = (up.1, down.1);
    let edge = |x: usize, left: usize, has_left: bool, right: usize, has_right: bool| {
        let p = [cx[x], cy[x], cz[x]];
        let (r, l) = ([cx[right], cy[right], cz[right]], [cx[left], cy[left], cz[left]]);
        let (d, u) = ([dx[x], dy[x], dz[x]], [ux[x], uy[x], uz[x]]);
        normal_at(p, c, (r, has_right), (l, has_left), (d, has_down), (u, has_up))
    };
    if w == 1 {
        row[0] = edge(0, 0, false, 0, false);
        return;
    }
    row[0] = edge(0, 0, false, 1, true);
    // The interior, written out so that it inlines and vectorises.
    for x in 1..w - 1 {
        let p = [cx[x], cy[x], cz[x]];
        let (r, l) = ([cx[x + 1], cy[x + 1], cz[x + 1]], [cx[x - 1], cy[x - 1], cz[x - 1]]);
        let (d, u) = ([dx[x], dy[x], dz[x]], [ux[x], uy[x], uz[x]]);
        row[x] = normal_at(p, c, (r, true), (l, true), (d, has_down), (u, has_up));
    }
    row[w - 1] = edge(w - 1, w - 2, true, w - 1, false);
}

/// A NaN-aware separable Gaussian of standard deviation `sigma` pixels over a row-major map
/// `w` pixels wide (normalised convolution over the neighbours with data, truncated at
/// 3 sigma); NaN stays NaN. Unbanded: the tests' reference for [`band_normals`].
#[cfg(test)]
fn smooth_nan(map: &[f32], w: usize, sigma: f64) -> Vec<f32> {
    let h = map.len() / w;
    if sigma <= 0.0 {
        return map.to_vec();
    }
    let r = (3.0 * sigma).ceil() as usize;
    let k: Vec<f64> = (0..=2 * r).map(|i| (-0.5 * ((i as f64 - r as f64) / sigma).powi(2)).exp()).collect();
    // Horizontal pass: weighted sums and weights of the values with data, over each row padded
    // with r zeros either side (a missing value or weight adds an exact +0).
    let mut num = vec![0.0f64; h * w];
    let mut den = vec![0.0f64; h * w];
    num.par_chunks_mut(w).zip(den.par_chunks_mut(w)).enumerate().for_each(|(y, (nr, dr))| {
        let src = &map[y * w..(y + 1) * w];
        let mut vals = vec![0.0f64; w + 2 * r];
        let mut ones = vec![0.0f64; w + 2 * r];
        for (x, &v) in src.iter().enumerate() {
            let ok = v.is_finite();
            vals[x + r] = if ok { v as f64 } else { 0.0 };
            ones[x + r] = if ok { 1.0 } else { 0.0 };
        }
        for (j, &kj) in k.iter().enumerate() {
            let (vs, os) = (&vals[j..j + w], &ones[j..j + w]);
            for x in 0..w {
                nr[x] += kj * vs[x];
                dr[x] += kj * os[x];
            }
        }
    });
    let mut out = vec![f32::NAN; h * w];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let lo = y.saturating_sub(r);
        let hi = (y + r).min(h - 1);
        let mut s = vec![0.0f64; w];
        let mut sw = vec![0.0f64; w];
        for yy in lo..=hi {
            let kj = k[yy + r - y];
            let (nr, dr) = (&num[yy * w..(yy + 1) * w], &den[yy * w..(yy + 1) * w]);
            for x in 0..w {
                s[x] += kj * nr[x];
                sw[x] += kj * dr[x];
            }
        }
        for x in 0..w {
            if map[y * w + x].is_finite() {
                row[x] = (s[x] / sw[x]) as f32;
            }
        }
    });
    out
}

/// Rows per band of the setup pass: each band smooths, differences and packs its rows of the
/// reference (and converts its rows of the moving map) with scratch rows that stay in cache,
/// recomputing the few rows around it that its smoothing and differences read. The band size
/// only decides how the work is cut: every pixel's arithmetic is the same for any value.
const BAND: usize = 16;

/// Scratch rows of one band (reused across the bands a thread takes).
#[derive(Default)]
struct BandScratch {
    /// One row padded by the kernel's radius: values and has-data flags.
    vals: Vec<f64>,
    ones: Vec<f64>,
    /// Horizontal-pass sums and weights of the rows the band's smoothing reads.
    num: Vec<f64>,
    den: Vec<f64>,
    /// Vertical-pass sums and weights of one row.
    s: Vec<f64>,
    sw: Vec<f64>,
    /// Smoothed values of one row.
    smooth: Vec<f32>,
    /// Unit rays and smoothed surface points of the rows the band's differences read.
    ray: [Vec<f64>; 3],
    pts: [Vec<f64>; 3],
    /// Normals of one row.
    normal: Vec<[f32; 3]>,
}

/// The Gaussian taps of [`smooth_nan`]'s kernel (radius 3 sigma), none for `sigma <= 0`.
fn gaussian_taps(sigma: f64) -> Vec<f64> {
    if sigma <= 0.0 {
        return Vec::new();
    }
    let r = (3.0 * sigma).ceil() as usize;
    (0..=2 * r).map(|i| (-0.5 * ((i as f64 - r as f64) / sigma).powi(2)).exp()).collect()
}

/// What [`band_body`] reads: a row-major map `w` pixels wide on the grid of `trig`, and the
/// smoothing's taps.
struct BandInput<'a> {
    map: &'a [f32],
    w: usize,
    e: &'a Ellipsoid,
    trig: &'a Trig,
    taps: &'a [f64],
}

/// The reference rows `y0..y1` of a row-major map `w` pixels wide: the normals of its surface
/// smoothed by `taps` (see [`smooth_nan`] and [`normals_of`], bitwise the same numbers), into
/// `sc.normal` (row-major from row `y0`). Leaves the rays of rows `y0..y1` in `sc.ray`, from
/// row `y0 - first` on, `first` returned. Row loops over slices of the row's length, plain
/// IEEE arithmetic (no fused operations), so that they vectorise and every instruction set
/// gives the same bits.
#[inline(always)]
fn band_body(input: &BandInput, y0: usize, y1: usize, sc: &mut BandScratch) -> usize {
    let &BandInput { map, w, e, trig, taps } = input;
    let h = map.len() / w;
    // Rows whose smoothed surface points the differences read, and the rows their vertical
    // pass reads.
    let (p0, p1) = (y0.saturating_sub(1), (y1 + 1).min(h));
    let r = taps.len() / 2;
    let (h0, h1) = (p0.saturating_sub(r), (p1 + r).min(h));
    if !taps.is_empty() {
        let m = (h1 - h0) * w;
        sc.num.clear();
        sc.num.resize(m, 0.0);
        sc.den.clear();
        sc.den.resize(m, 0.0);
        sc.vals.resize(w + 2 * r, 0.0);
        sc.ones.resize(w + 2 * r, 0.0);
        for y in h0..h1 {
            let src = &map[y * w..(y + 1) * w];
            let (vals, ones) = (&mut sc.vals[r..r + w], &mut sc.ones[r..r + w]);
            for x in 0..w {
                let ok = src[x].is_finite();
                vals[x] = if ok { src[x] as f64 } else { 0.0 };
                ones[x] = if ok { 1.0 } else { 0.0 };
            }
            let (nr, dr) = (&mut sc.num[(y - h0) * w..(y - h0 + 1) * w], &mut sc.den[(y - h0) * w..(y - h0 + 1) * w]);
            for (j, &kj) in taps.iter().enumerate() {
                let (vs, os) = (&sc.vals[j..j + w], &sc.ones[j..j + w]);
                for x in 0..w {
                    nr[x] += kj * vs[x];
                    dr[x] += kj * os[x];
                }
            }
        }
    }
    let m = (p1 - p0) * w;
    for k in 0..3 {
        sc.ray[k].resize(m, 0.0);
        sc.pts[k].resize(m, 0.0);
    }
    sc.s.resize(w, 0.0);
    sc.sw.resize(w, 0.0);
    sc.smooth.resize(w, 0.0);
    let c = e.centre;
    let (sin_lon, cos_lon) = (&trig.sin_lon[..w], &trig.cos_lon[..w]);
    for y in p0..p1 {
        let src = &map[y * w..(y + 1) * w];
        let smooth = &mut sc.smooth[..w];
        if taps.is_empty() {
            smooth.copy_from_slice(src);
        } else {
            let (lo, hi) = (y.saturating_sub(r), (y + r).min(h - 1));
            let (s, sw) = (&mut sc.s[..w], &mut sc.sw[..w]);
            s.fill(0.0);
            sw.fill(0.0);
            for yy in lo..=hi {
                let kj = taps[yy + r - y];
                let (nr, dr) = (&sc.num[(yy - h0) * w..(yy - h0 + 1) * w], &sc.den[(yy - h0) * w..(yy - h0 + 1) * w]);
                for x in 0..w {
                    s[x] += kj * nr[x];
                    sw[x] += kj * dr[x];
                }
            }
            for x in 0..w {
                smooth[x] = if src[x].is_finite() { (s[x] / sw[x]) as f32 } else { f32::NAN };
            }
        }
        let span = (y - p0) * w..(y - p0 + 1) * w;
        let [rx, ry, rz] = &mut sc.ray;
        let (rx, ry, rz) = (&mut rx[span.clone()], &mut ry[span.clone()], &mut rz[span.clone()]);
        // Trig::direction of every pixel of the row, written out.
        let (sp, cp) = (trig.sin_lat[y], trig.cos_lat[y]);
        let (ax, rd) = (&e.axes, &e.radii);
        for x in 0..w {
            let local = [rd[0] * cp * sin_lon[x], rd[1] * sp, rd[2] * cp * cos_lon[x]];
            let v0 = local[0] * ax[0][0] + local[1] * ax[1][0] + local[2] * ax[2][0];
            let v1 = local[0] * ax[0][1] + local[1] * ax[1][1] + local[2] * ax[2][1];
            let v2 = local[0] * ax[0][2] + local[1] * ax[1][2] + local[2] * ax[2][2];
            let n = (v0 * v0 + v1 * v1 + v2 * v2).sqrt();
            (rx[x], ry[x], rz[x]) = (v0 / n, v1 / n, v2 / n);
        }
        let [px, py, pz] = &mut sc.pts;
        let (px, py, pz) = (&mut px[span.clone()], &mut py[span.clone()], &mut pz[span]);
        for x in 0..w {
            let d = smooth[x];
            let ok = d.is_finite();
            let d = d as f64;
            px[x] = if ok { c[0] + d * rx[x] } else { f64::NAN };
            py[x] = if ok { c[1] + d * ry[x] } else { f64::NAN };
            pz[x] = if ok { c[2] + d * rz[x] } else { f64::NAN };
        }
    }
    let [px, py, pz] = &sc.pts;
    sc.normal.resize((y1 - y0) * w, [0.0; 3]);
    for y in y0..y1 {
        let row = &mut sc.normal[(y - y0) * w..(y - y0 + 1) * w];
        let span = |r: usize| (r - p0) * w..(r - p0 + 1) * w;
        let rows = |r: usize| [&px[span(r)], &py[span(r)], &pz[span(r)]];
        normal_row(row, c, rows(y), (rows(if y > 0 { y - 1 } else { y }), y > 0), (rows(if y + 1 < h { y + 1 } else { y }), y + 1 < h));
    }
    y0 - p0
}

/// atan(a) = a P(a^2) on [0, 1] to within 3e-12 rad: a least-squares (Lawson) near-minimax fit.
const ATAN_POLY: [f64; 15] = [
    0.9999999999162759,
    -0.33333332147395356,
    0.19999950054472598,
    -0.14284730660148914,
    0.11100120072363105,
    -0.09013510388497932,
    0.07326285829536046,
    -0.054562964463769396,
    0.030086940275926413,
    -0.0027325372666825486,
    -0.01689505603073,
    0.020623740647930464,
    -0.01272860353158949,
    0.004281983369202987,
    -0.0006231671253037354,
];

/// `y.atan2(x)` to within 3e-12 rad, branch-free (selects), so that a lane loop of it
/// vectorises. `atan2(0, 0)` is 0. (The lookup computes its two angles with one shared
/// division; this is the plain form, for the tests.)
#[cfg(test)]
fn atan2_poly(y: f64, x: f64) -> f64 {
    let (ax, ay) = (x.abs(), y.abs());
    let swap = ay > ax;
    let (num, den) = if swap { (ax, ay) } else { (ay, ax) };
    let a = if den > 0.0 { num / den } else { 0.0 };
    atan2_finish(a, swap, x < 0.0, y < 0.0)
}

/// The angle `atan2(y, x)` from `a = min(|x|, |y|) / max(|x|, |y|)` (0 where both are 0),
/// `swap` (|y| > |x|) and the signs of `x` and `y`.
#[inline(always)]
fn atan2_finish(a: f64, swap: bool, x_negative: bool, y_negative: bool) -> f64 {
    let z = a * a;
    let mut p = ATAN_POLY[14];
    for &c in ATAN_POLY[..14].iter().rev() {
        p = p.mul_add(z, c);
    }
    let mut r = a * p;
    r = if swap { std::f64::consts::FRAC_PI_2 - r } else { r };
    r = if x_negative { std::f64::consts::PI - r } else { r };
    if y_negative {
        -r
    } else {
        r
    }
}

/// `m . (x, y, z) + o` in fused multiply-adds.
#[inline(always)]
fn dot3(m: &[f64; 3], x: f64, y: f64, z: f64, o: f64) -> f64 {
    m[2].mul_add(z, m[1].mul_add(y, m[0].mul_add(x, o)))
}

/// What the lookups found for a block of [`LANES`] moving points, one array per component
/// (so that the lane loops load and store whole vectors): for each point the reference's unit
/// normal and the signed distance `along` of the moved point from the reference surface along
/// it (the residual), `[nx, ny, nz, along][lane]`; `(0, 0, 0, NaN)` where the point found no
/// correspondence.
type Found = [[f32; LANES]; 4];
/// One point's entries of a [`Found`] where it found no correspondence.
const NOT_FOUND: [f32; 4] = [0.0, 0.0, 0.0, f32::NAN];
/// A block of points none of which found a correspondence.
const NONE_FOUND: Found = [[NOT_FOUND[0]; LANES], [NOT_FOUND[1]; LANES], [NOT_FOUND[2]; LANES], [NOT_FOUND[3]; LANES]];

/// The residual of point `i` of the blocks `found`.
#[inline(always)]
fn along_of(found: &[Found], i: usize) -> f32 {
    found[i / LANES][3][i % LANES]
}

/// Blocks per chunk of [`CHUNK`] points.
const CHUNK_BLOCKS: usize = CHUNK / LANES;

/// The four cells around each position of a block: `[tap][component][lane]`, the taps being
/// cells `i`, `i + 1`, `i + w` and `i + w + 1` for `idx[lane] = i`, read as they are (no
/// arithmetic: every path gives the same values).
///
/// # Safety
/// `i + w + 1 < cells.len()` for every `i` of `idx`.
#[inline(always)]
unsafe fn cells_around<const LEVEL: u8>(cells: &[[f32; 4]], idx: &[i32; LANES], w: usize) -> [[[f32; LANES]; 4]; 4] {
    #[cfg(target_arch = "x86_64")]
    if LEVEL >= 1 {
        // SAFETY: the callers with LEVEL >= 1 run on CPUs with AVX2 (see `dispatch!`); bounds as
        // required of the caller.
        return unsafe { cells_around_avx(cells.as_ptr(), idx, w) };
    }
    let mut out = [[[0.0f32; LANES]; 4]; 4];
    for l in 0..LANES {
        let i = idx[l] as usize;
        // SAFETY: i + w + 1 < cells.len() (required of the caller).
        let taps = unsafe { [*cells.get_unchecked(i), *cells.get_unchecked(i + 1), *cells.get_unchecked(i + w), *cells.get_unchecked(i + w + 1)] };
        for (t, tap) in taps.iter().enumerate() {
            for c in 0..4 {
                out[t][c][l] = tap[c];
            }
        }
    }
    out
}

/// The bilinear reads of a block at `idx` with tap weights `k` (see [`lookup_body`]).
///
/// # Safety
/// As [`cells_around`]; `LEVEL` 2 only where AVX-512F is present.
#[inline(always)]
unsafe fn interpolated<const LEVEL: u8>(cells: &[[f32; 4]], idx: &[i32; LANES], w: usize, k: &[[f64; LANES]; 4]) -> [[f64; LANES]; 4] {
    #[cfg(target_arch = "x86_64")]
    if LEVEL >= 2 {
        // SAFETY: LEVEL 2 runs on CPUs with AVX-512F (see `dispatch!`); bounds as required.
        return unsafe { interpolated_avx512(cells.as_ptr(), idx, w, k) };
    }
    // SAFETY: as required of the caller.
    let t = unsafe { cells_around::<LEVEL>(cells, idx, w) };
    let mut vc = [[0.0f64; LANES]; 4];
    for c in 0..4 {
        for l in 0..LANES {
            let (a, b) = (t[0][c][l] as f64, t[1][c][l] as f64);
            vc[c][l] = k[3][l].mul_add(t[3][c][l] as f64, k[2][l].mul_add(t[2][c][l] as f64, k[1][l].mul_add(b, k[0][l] * a)));
        }
    }
    vc
}

/// [`cells_around`] with two 8-float loads per position (cells `i, i + 1` and `i + w,
/// i + w + 1` are adjacent in the table) and two 8 x 8 transposes, instead of a gather per
/// tap and component.
///
/// # Safety
/// AVX present; `cells` valid for `i + w + 2` cells for every `i` of `idx`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn cells_around_avx(cells: *const [f32; 4], idx: &[i32; LANES], w: usize) -> [[[f32; LANES]; 4]; 4] {
    use std::arch::x86_64::*;
    let (top, bottom) = transposed_cells(cells, idx, w);
    let mut out = [[[0.0f32; LANES]; 4]; 4];
    for c in 0..4 {
        _mm256_storeu_ps(out[0][c].as_mut_ptr(), top[c]);
        _mm256_storeu_ps(out[1][c].as_mut_ptr(), top[4 + c]);
        _mm256_storeu_ps(out[2][c].as_mut_ptr(), bottom[c]);
        _mm256_storeu_ps(out[3][c].as_mut_ptr(), bottom[4 + c]);
    }
    out
}

/// The bilinear reads of a block (see [`lookup_body`]): `v[c][lane] = k3 t3 + (k2 t2 +
/// (k1 t1 + k0 t0))` per component `c` of the four cells `t` around each position, in fused
/// multiply-adds, as whole 8-lane vectors (the compiler otherwise forms them per lane and
/// reshuffles).
///
/// # Safety
/// AVX-512F present; bounds as in [`cells_around`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx512f")]
#[inline]
unsafe fn interpolated_avx512(cells: *const [f32; 4], idx: &[i32; LANES], w: usize, k: &[[f64; LANES]; 4]) -> [[f64; LANES]; 4] {
    use std::arch::x86_64::*;
    let (top, bottom) = transposed_cells(cells, idx, w);
    let kv = k.map(|kk| _mm512_loadu_pd(kk.as_ptr()));
    let mut out = [[0.0f64; LANES]; 4];
    for c in 0..4 {
        let v = _mm512_mul_pd(kv[0], _mm512_cvtps_pd(top[c]));
        let v = _mm512_fmadd_pd(kv[1], _mm512_cvtps_pd(top[4 + c]), v);
        let v = _mm512_fmadd_pd(kv[2], _mm512_cvtps_pd(bottom[c]), v);
        let v = _mm512_fmadd_pd(kv[3], _mm512_cvtps_pd(bottom[4 + c]), v);
        _mm512_storeu_pd(out[c].as_mut_ptr(), v);
    }
    out
}

/// Cells `i, i + 1` (`top`) and `i + w, i + w + 1` (`bottom`) of every `i` of `idx`: two
/// 8-float loads per position and two 8 x 8 transposes; vector `q` of either holds component
/// `q` (`q < 4`: of the first cell, else of the second, component `q - 4`) of every lane.
///
/// # Safety
/// AVX present (inlined into functions that enable it); bounds as in [`cells_around`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn transposed_cells(
    cells: *const [f32; 4],
    idx: &[i32; LANES],
    w: usize,
) -> ([std::arch::x86_64::__m256; 8], [std::arch::x86_64::__m256; 8]) {
    use std::arch::x86_64::*;
    const _: () = assert!(LANES == 8);
    #[inline(always)]
    unsafe fn transpose(r: [__m256; 8]) -> [__m256; 8] {
        let t: [__m256; 8] = [
            _mm256_unpacklo_ps(r[0], r[1]),
            _mm256_unpackhi_ps(r[0], r[1]),
            _mm256_unpacklo_ps(r[2], r[3]),
            _mm256_unpackhi_ps(r[2], r[3]),
            _mm256_unpacklo_ps(r[4], r[5]),
            _mm256_unpackhi_ps(r[4], r[5]),
            _mm256_unpacklo_ps(r[6], r[7]),
            _mm256_unpackhi_ps(r[6], r[7]),
        ];
        // s[q]: component q (low half) and q + 4 (high half) of rows 0-3, then of rows 4-7.
        let s: [__m256; 8] = [
            _mm256_shuffle_ps::<0x44>(t[0], t[2]),
            _mm256_shuffle_ps::<0xEE>(t[0], t[2]),
            _mm256_shuffle_ps::<0x44>(t[1], t[3]),
            _mm256_shuffle_ps::<0xEE>(t[1], t[3]),
            _mm256_shuffle_ps::<0x44>(t[4], t[6]),
            _mm256_shuffle_ps::<0xEE>(t[4], t[6]),
            _mm256_shuffle_ps::<0x44>(t[5], t[7]),
            _mm256_shuffle_ps::<0xEE>(t[5], t[7]),
        ];
        [
            _mm256_permute2f128_ps::<0x20>(s[0], s[4]),
            _mm256_permute2f128_ps::<0x20>(s[1], s[5]),
            _mm256_permute2f128_ps::<0x20>(s[2], s[6]),
            _mm256_permute2f128_ps::<0x20>(s[3], s[7]),
            _mm256_permute2f128_ps::<0x31>(s[0], s[4]),
            _mm256_permute2f128_ps::<0x31>(s[1], s[5]),
            _mm256_permute2f128_ps::<0x31>(s[2], s[6]),
            _mm256_permute2f128_ps::<0x31>(s[3], s[7]),
        ]
    }
    let mut top = [_mm256_setzero_ps(); 8];
    let mut bottom = [_mm256_setzero_ps(); 8];
    for l in 0..LANES {
        let p = cells.add(idx[l] as usize) as *const f32;
        top[l] = _mm256_loadu_ps(p);
        bottom[l] = _mm256_loadu_ps(p.add(4 * w));
    }
    (transpose(top), transpose(bottom))
}

/// Everything an iteration reads: the reference table, its grid and the moving points.
struct Problem<'a> {
    /// Per reference pixel (D, nx, ny, nz); D is NaN where the pixel has no data or no normal.
    cells: Vec<[f32; 4]>,
    width: usize,
    height: usize,
    e: &'a Ellipsoid,
    lon_min: f64,
    lat_max: f64,
    /// Columns and rows per radian.
    per_lon: f64,
    per_lat: f64,
    /// Moving points, structure of arrays, padded to a multiple of LANES; `weight` is 0 in
    /// the padding.
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    weight: Vec<f64>,
    /// Real points (before padding).
    n: usize,
    method: Method,
}

/// A transform as the lane loops use it: `d = R p + o` is the moved point relative to the
/// ellipsoid's centre, `u = M p + mo` the same point in the ellipsoid's scaled frame.
struct Pose {
    r: [[f64; 3]; 3],
    o: [f64; 3],
    m: [[f64; 3]; 3],
    mo: [f64; 3],
}

impl Pose {
    fn new(t: &Transform, e: &Ellipsoid) -> Self {
        let mut r = [[0.0; 3]; 3];
        let mut o = [0.0; 3];
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] = t[i][j];
            }
            o[i] = t[i][3] - e.centre[i];
        }
        let mut m = [[0.0; 3]; 3];
        let mut mo = [0.0; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| e.axes[i][k] * r[k][j]).sum::<f64>() / e.radii[i];
            }
            mo[i] = (0..3).map(|k| e.axes[i][k] * o[k]).sum::<f64>() / e.radii[i];
        }
        Pose { r, o, m, mo }
    }
}

/// Robust weighting of one iteration: pairs with residual above `cut` get 0, the rest the
/// loss's weight at `residual / scale` (Huber: `k` finite, `tukey` false; L2: `k` infinite).
#[derive(Clone, Copy)]
struct Weigher {
    cut: f64,
    scale: f64,
    k: f64,
    tukey: bool,
}

impl Weigher {
    fn new(loss: Loss, cut: f64, scale: f64) -> Self {
        let (k, tukey) = match loss {
            Loss::L2 => (f64::INFINITY, false),
            Loss::Huber(k) => (k, false),
            Loss::Tukey(k) => (k, true),
        };
        Weigher { cut, scale, k, tukey }
    }

    #[inline(always)]
    fn weight(&self, r: f64) -> f64 {
        let u = r / self.scale;
        let huber = if u <= self.k { 1.0 } else { self.k / u };
        let s = 1.0 - (u / self.k) * (u / self.k);
        let tukey = if u < self.k { s * s } else { 0.0 };
        let w = if self.tukey { tukey } else { huber };
        // NaN residuals (no correspondence) fail the comparison.
        if r <= self.cut {
            w
        } else {
            0.0
        }
    }
}

/// Sums of the point-to-plane normal equations: 21 upper-triangle entries of A^T W A, 6 of
/// A^T W b, the weight sum and the kept count.
const PLANE_SUMS: usize = 29;
/// Sums of Horn's method: weight, 3 of w q, 3 of w y, 9 of w q y^T, and the kept count.
const HORN_SUMS: usize = 17;

/// The lookups of the points `start..start + LANES out.len()` under `pose`, a block of
/// [`LANES`] points per element of `out`. Padding points get a lookup too:
/// [`Problem::lookups`] clears them. With `LEVEL` 1 (AVX2 present) the cells are read with
/// vector loads, with 2 (AVX-512 too) also interpolated in whole vectors (the same values).
#[inline(always)]
fn lookup_body<const LEVEL: u8>(p: &Problem, pose: &Pose, start: usize, out: &mut [Found]) {
    let (w, h) = (p.width, p.height);
    let (wmax, hmax) = ((w - 1) as f64, (h - 1) as f64);
    let (xlast, ylast) = ((w - 2) as f64, (h - 2) as f64);
    let (r, o, m, mo) = (&pose.r, &pose.o, &pose.m, &pose.mo);
    let cells = &p.cells[..w * h];
    let last = w * h - w - 2;
    let n_all = out.len() * LANES;
    let (px, py, pz) = (&p.x[start..start + n_all], &p.y[start..start + n_all], &p.z[start..start + n_all]);
    for (b, block) in out.iter_mut().enumerate() {
        let px: &[f64; LANES] = px[b * LANES..(b + 1) * LANES].try_into().expect("LANES");
        let py: &[f64; LANES] = py[b * LANES..(b + 1) * LANES].try_into().expect("LANES");
        let pz: &[f64; LANES] = pz[b * LANES..(b + 1) * LANES].try_into().expect("LANES");
        let mut d = [[0.0f64; LANES]; 3];
        let mut dist = [0.0f64; LANES];
        let mut k = [[0.0f64; LANES]; 4];
        let mut inside = [0.0f64; LANES];
        let mut idx = [0i32; LANES];
        for l in 0..LANES {
            let (x, y, z) = (px[l], py[l], pz[l]);
            let d0 = dot3(&r[0], x, y, z, o[0]);
            let d1 = dot3(&r[1], x, y, z, o[1]);
            let d2 = dot3(&r[2], x, y, z, o[2]);
            let u0 = dot3(&m[0], x, y, z, mo[0]);
            let u1 = dot3(&m[1], x, y, z, mo[1]);
            let u2 = dot3(&m[2], x, y, z, mo[2]);
            // lon = atan2(u0, u2), lat = atan2(u1, rho): both ratios from one division.
            let rho = u0.mul_add(u0, u2 * u2).sqrt();
            let (a0, a1, a2) = (u0.abs(), u1.abs(), u2.abs());
            let (swap_lon, swap_lat) = (a0 > a2, a1 > rho);
            let (n_lon, d_lon) = if swap_lon { (a2, a0) } else { (a0, a2) };
            let (n_lat, d_lat) = if swap_lat { (rho, a1) } else { (a1, rho) };
            let inv = 1.0 / (d_lon * d_lat);
            // d_lon > 0 implies rho > 0, so d_lat > 0; where d_lon = 0, rho = 0 too and both
            // ratios are 0.
            let some = d_lon > 0.0;
            let t_lon = if some { n_lon * d_lat * inv } else { 0.0 };
            let t_lat = if some { n_lat * d_lon * inv } else { 0.0 };
            let lon = atan2_finish(t_lon, swap_lon, u2 < 0.0, u0 < 0.0);
            let lat = atan2_finish(t_lat, swap_lat, false, u1 < 0.0);
            let c = (lon - p.lon_min) * p.per_lon - 0.5;
            let rw = (p.lat_max - lat) * p.per_lat - 0.5;
            let ok = c >= 0.0 && rw >= 0.0 && c <= wmax && rw <= hmax;
            let c = if ok { c } else { 0.0 };
            let rw = if ok { rw } else { 0.0 };
            inside[l] = if ok { 1.0 } else { 0.0 };
            // trunc of a non-negative number is its floor; the last column and row use the
            // cell before them.
            let x0 = c.trunc().min(xlast);
            let y0 = rw.trunc().min(ylast);
            let (fx, fy) = (c - x0, rw - y0);
            let (gx, gy) = (1.0 - fx, 1.0 - fy);
            k[0][l] = gx * gy;
            k[1][l] = fx * gy;
            k[2][l] = gx * fy;
            k[3][l] = fx * fy;
            // SAFETY: clamped to [0, last], and last < 2^31 (icp refuses larger maps).
            idx[l] = unsafe { y0.mul_add(w as f64, x0).clamp(0.0, last as f64).to_int_unchecked::<i32>() };
            d[0][l] = d0;
            d[1][l] = d1;
            d[2][l] = d2;
            dist[l] = d0.mul_add(d0, d1.mul_add(d1, d2 * d2)).sqrt();
        }
        // The four cells around each position (positions outside read cell 0).
        // SAFETY: i <= last = w h - w - 2 (clamped above), so i + w + 1 < w h = cells.len().
        let vc = unsafe { interpolated::<LEVEL>(cells, &idx, w, &k) };
        let mut res = [[0.0f32; LANES]; 4];
        for l in 0..LANES {
            let v = [vc[0][l], vc[1][l], vc[2][l], vc[3][l]];
            let len = v[1].mul_add(v[1], v[2].mul_add(v[2], v[3] * v[3])).sqrt();
            let dn = d[0][l].mul_add(v[1], d[1][l].mul_add(v[2], d[2][l] * v[3]));
            // The ray through the point meets the reference at distance D: the point's
            // distance from that hit along the normal.
            // One division for both 1 / (dist len) and 1 / len.
            let b = 1.0 / (dist[l] * len);
            let along = (dist[l] - v[0]) * dn * b;
            let inv = dist[l] * b;
            // Selects, not branches, so that the loop stays vectorised.
            let valid = (inside[l] > 0.0) & along.is_finite() & (len > 1e-9);
            for c in 0..3 {
                res[c][l] = if valid { (v[c + 1] * inv) as f32 } else { NOT_FOUND[c] };
            }
            res[3][l] = if valid { along as f32 } else { NOT_FOUND[3] };
        }
        *block = res;
    }
}
/// Point-to-plane sums (see [`PLANE_SUMS`]) over the points `start..start + LANES found.len()`,
/// linearised about `mc` (relative to the ellipsoid's centre).
#[inline(always)]
fn plane_body(p: &Problem, pose: &Pose, mc: [f64; 3], wt: Weigher, start: usize, found: &[Found]) -> [f64; PLANE_SUMS] {
    let mut acc = [[0.0f64; LANES]; PLANE_SUMS];
    let r = &pose.r;
    let oc = [pose.o[0] - mc[0], pose.o[1] - mc[1], pose.o[2] - mc[2]];
    let n_all = found.len() * LANES;
    let (px, py, pz, pw) = (&p.x[start..start + n_all], &p.y[start..start + n_all], &p.z[start..start + n_all], &p.weight[start..start + n_all]);
    for (b, block) in found.iter().enumerate() {
        let px: &[f64; LANES] = px[b * LANES..(b + 1) * LANES].try_into().expect("LANES");
        let py: &[f64; LANES] = py[b * LANES..(b + 1) * LANES].try_into().expect("LANES");
        let pz: &[f64; LANES] = pz[b * LANES..(b + 1) * LANES].try_into().expect("LANES");
        let pw: &[f64; LANES] = pw[b * LANES..(b + 1) * LANES].try_into().expect("LANES");
        let mut a = [[0.0f64; LANES]; 6];
        let mut wa = [[0.0f64; LANES]; 6];
        let mut rhs = [0.0f64; LANES];
        let mut wl = [0.0f64; LANES];
        let mut kept = [0.0f64; LANES];
        for l in 0..LANES {
            let (x, y, z) = (px[l], py[l], pz[l]);
            let f = [block[0][l], block[1][l], block[2][l], block[3][l]];
            let along = f[3] as f64;
            let res = along.abs();
            let w = wt.weight(res) * pw[l];
            let n = [f[0] as f64, f[1] as f64, f[2] as f64];
            let q = [dot3(&r[0], x, y, z, oc[0]), dot3(&r[1], x, y, z, oc[1]), dot3(&r[2], x, y, z, oc[2])];
            let row = [
                q[1].mul_add(n[2], -(q[2] * n[1])),
                q[2].mul_add(n[0], -(q[0] * n[2])),
                q[0].mul_add(n[1], -(q[1] * n[0])),
                n[0],
                n[1],
                n[2],
            ];
            for i in 0..6 {
                a[i][l] = row[i];
                wa[i][l] = w * row[i];
            }
            rhs[l] = if w > 0.0 { -along } else { 0.0 };
            wl[l] = w;
            kept[l] = if res <= wt.cut { 1.0 } else { 0.0 };
        }
        let mut k = 0;
        for i in 0..6 {
            for j in i..6 {
                for l in 0..LANES {
                    acc[k][l] = wa[i][l].mul_add(a[j][l], acc[k][l]);
                }
                k += 1;
            }
            for l in 0..LANES {
                acc[21 + i][l] = wa[i][l].mul_add(rhs[l], acc[21 + i][l]);
            }
        }
        for l in 0..LANES {
            acc[27][l] += wl[l];
            acc[28][l] += kept[l];
        }
    }
    lanes_summed(&acc)
}
/// Horn sums (see [`HORN_SUMS`]) of the pairs (q, its foot on the reference's tangent plane),
/// both relative to `mc` (relative to the ellipsoid's centre).
#[inline(always)]
fn horn_body(p: &Problem, pose: &Pose, mc: [f64; 3], wt: Weigher, start: usize, found: &[Found]) -> [f64; HORN_SUMS] {
    let mut acc = [[0.0f64; LANES]; HORN_SUMS];
    let (r, o) = (&pose.r, &pose.o);
    for (b, block) in found.iter().enumerate() {
        let base = start + b * LANES;
        let px: &[f64; LANES] = p.x[base..base + LANES].try_into().expect("LANES");
        let py: &[f64; LANES] = p.y[base..base + LANES].try_into().expect("LANES");
        let pz: &[f64; LANES] = p.z[base..base + LANES].try_into().expect("LANES");
        let pw: &[f64; LANES] = p.weight[base..base + LANES].try_into().expect("LANES");
        let mut q = [[0.0f64; LANES]; 3];
        let mut y = [[0.0f64; LANES]; 3];
        let mut wl = [0.0f64; LANES];
        let mut kept = [0.0f64; LANES];
        for l in 0..LANES {
            let (qx, qy, qz) = (px[l], py[l], pz[l]);
            let f = [block[0][l], block[1][l], block[2][l], block[3][l]];
            let along = f[3] as f64;
            let res = along.abs();
            let w = wt.weight(res) * pw[l];
            let al = if w > 0.0 { along } else { 0.0 };
            let qq = [
                r[0][0] * qx + r[0][1] * qy + r[0][2] * qz + o[0] - mc[0],
                r[1][0] * qx + r[1][1] * qy + r[1][2] * qz + o[1] - mc[1],
                r[2][0] * qx + r[2][1] * qy + r[2][2] * qz + o[2] - mc[2],
            ];
            for c in 0..3 {
                q[c][l] = qq[c];
                // The foot of q on the reference's tangent plane: the lookup's estimate of
                // q's closest surface point.
                y[c][l] = qq[c] - al * f[c] as f64;
            }
            wl[l] = w;
            kept[l] = if res <= wt.cut { 1.0 } else { 0.0 };
        }
        for l in 0..LANES {
            acc[0][l] += wl[l];
        }
        for i in 0..3 {
            for l in 0..LANES {
                acc[1 + i][l] += wl[l] * q[i][l];
                acc[4 + i][l] += wl[l] * y[i][l];
            }
            for j in 0..3 {
                for l in 0..LANES {
                    acc[7 + 3 * i + j][l] += wl[l] * q[i][l] * y[j][l];
                }
            }
        }
        for l in 0..LANES {
            acc[16][l] += kept[l];
        }
    }
    lanes_summed(&acc)
}

#[inline(always)]
fn lanes_summed<const N: usize>(acc: &[[f64; LANES]; N]) -> [f64; N] {
    let mut out = [0.0; N];
    for (o, lanes) in out.iter_mut().zip(acc) {
        for &v in lanes {
            *o += v;
        }
    }
    out
}

/// The widest instruction set a lane loop may use; [`Simd::Wide`] in use, lower levels for
/// the tests that compare the paths.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Debug)]
enum Simd {
    #[cfg_attr(not(test), allow(dead_code))]
    Scalar,
    /// AVX2 and FMA.
    Narrow,
    /// AVX-512 (F, DQ, VL), AVX2 and FMA.
    Wide,
}

/// Wraps a lane-loop body in copies compiled for AVX-512 and AVX2 (both with FMA), chosen at
/// run time up to a given [`Simd`] level. The arithmetic is the same IEEE operations in the
/// same order on every path: the only fused multiply-adds are explicit `mul_add`s, which are
/// correctly rounded everywhere (in software on a scalar path without FMA), so all paths give
/// the same bits.
macro_rules! dispatch {
    ($name:ident, $at:ident => $body:ident ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        dispatch!($name, $at => $body, $body ($($arg: $ty),*) -> $ret);
    };
    // `$simd` on the AVX paths, `$body` on the scalar one (the same arithmetic).
    ($name:ident, $at:ident => $simd:ident, $body:ident ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        dispatch!($name, $at => $simd, $simd, $body ($($arg: $ty),*) -> $ret);
    };
    // `$wide` on the AVX-512 path, `$narrow` on the AVX2 one.
    ($name:ident, $at:ident => $wide:ident, $narrow:ident, $body:ident ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        #[inline]
        fn $name($($arg: $ty),*) -> $ret {
            $at(Simd::Wide, $($arg),*)
        }

        fn $at(max: Simd, $($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2,fma")]
                unsafe fn wide($($arg: $ty),*) -> $ret {
                    $wide($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn narrow($($arg: $ty),*) -> $ret {
                    $narrow($($arg),*)
                }
                let narrow_ok = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
                if max >= Simd::Wide
                    && narrow_ok
                    && std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512dq")
                    && std::is_x86_feature_detected!("avx512vl")
                {
                    // SAFETY: the features `wide` is compiled for are present.
                    return unsafe { wide($($arg),*) };
                }
                if max >= Simd::Narrow && narrow_ok {
                    // SAFETY: AVX2 and FMA are present.
                    return unsafe { narrow($($arg),*) };
                }
            }
            let _ = max;
            $body($($arg),*)
        }
    };
}

#[inline(always)]
fn lookup_wide(p: &Problem, pose: &Pose, start: usize, out: &mut [Found]) {
    lookup_body::<2>(p, pose, start, out)
}
#[inline(always)]
fn lookup_narrow(p: &Problem, pose: &Pose, start: usize, out: &mut [Found]) {
    lookup_body::<1>(p, pose, start, out)
}
#[inline(always)]
fn lookup_scalar(p: &Problem, pose: &Pose, start: usize, out: &mut [Found]) {
    lookup_body::<0>(p, pose, start, out)
}
dispatch!(lookup_chunk, lookup_at => lookup_wide, lookup_narrow, lookup_scalar(p: &Problem, pose: &Pose, start: usize, out: &mut [Found]) -> ());
dispatch!(plane_chunk, plane_at => plane_body(p: &Problem, pose: &Pose, mc: [f64; 3], wt: Weigher, start: usize, found: &[Found]) -> [f64; PLANE_SUMS]);
dispatch!(band_normals, band_at => band_body(input: &BandInput, y0: usize, y1: usize, sc: &mut BandScratch) -> usize);
dispatch!(horn_chunk, horn_at => horn_body(p: &Problem, pose: &Pose, mc: [f64; 3], wt: Weigher, start: usize, found: &[Found]) -> [f64; HORN_SUMS]);

/// Per-chunk sums combined in chunk order.
fn chunked_sum<const N: usize>(len: usize, f: impl Fn(usize, usize) -> [f64; N] + Sync) -> [f64; N] {
    let chunks = len.div_ceil(CHUNK);
    let partial: Vec<[f64; N]> = (0..chunks).into_par_iter().map(|c| f(c * CHUNK, ((c + 1) * CHUNK).min(len))).collect();
    let mut total = [0.0; N];
    for acc in partial {
        for (t, a) in total.iter_mut().zip(acc) {
            *t += a;
        }
    }
    total
}

impl Problem<'_> {
    /// Every point's lookup under `t`, into `out`, and per chunk of [`CHUNK`] points the
    /// histogram of the residuals' keys and the count within `max_distance`, into `ranks`
    /// (both reused across iterations).
    fn lookups(&self, t: &Transform, max_distance: f64, out: &mut Vec<Found>, ranks: &mut Ranks) {
        let pose = Pose::new(t, self.e);
        let chunks = self.x.len().div_ceil(CHUNK);
        let blocks = self.x.len() / LANES;
        if out.len() != blocks {
            // First touch of the pages in parallel (a serial fill would fault them all in on
            // one thread); every element is overwritten below.
            out.clear();
            out.par_extend((0..blocks).into_par_iter().map(|_| NONE_FOUND));
        }
        ranks.hist.resize(chunks * KEYS, 0);
        ranks.within.resize(chunks, 0);
        let parts = out.par_chunks_mut(CHUNK_BLOCKS).zip(ranks.hist.par_chunks_mut(KEYS)).zip(ranks.within.par_iter_mut());
        parts.enumerate().for_each(|(c, ((o, hist), within))| {
            lookup_chunk(self, &pose, c * CHUNK, o);
            let real = self.n.saturating_sub(c * CHUNK).min(o.len() * LANES);
            for i in real..o.len() * LANES {
                for (k, &v) in NOT_FOUND.iter().enumerate() {
                    o[i / LANES][k][i % LANES] = v;
                }
            }
            hist.fill(0);
            let mut count = 0;
            for f in o.iter() {
                for &a in &f[3] {
                    let r = a.abs();
                    hist[key(r)] += 1;
                    count += usize::from(r as f64 <= max_distance);
                }
            }
            *within = count;
        });
    }

    /// The update that minimises the weighted metric over the found pairs under `t`,
    /// linearised about `m` (world), and the number of kept pairs.
    fn update(&self, t: &Transform, found: &[Found], wt: Weigher, m: [f64; 3]) -> Result<Transform> {
        let pose = Pose::new(t, self.e);
        let c = self.e.centre;
        let mc = [m[0] - c[0], m[1] - c[1], m[2] - c[2]];
        match self.method {
            Method::PointToPlane => {
                let s = chunked_sum(found.len() * LANES, |a, b| plane_chunk(self, &pose, mc, wt, a, &found[a / LANES..b / LANES]));
                solve_point_to_plane(&s, m)
            }
            Method::PointToPoint => {
                let s = chunked_sum(found.len() * LANES, |a, b| horn_chunk(self, &pose, mc, wt, a, &found[a / LANES..b / LANES]));
                solve_point_to_point(&s, m)
            }
        }
    }
}

/// The moving pixels that take part in row `y`: masked, with data and weight > 0; or the
/// first weight of the row that is negative or not finite.
fn selected_in_row(
    moving: &ArrayView2<f32>,
    mask: Option<&ArrayView2<bool>>,
    weights: Option<&ArrayView2<f32>>,
    y: usize,
) -> std::result::Result<usize, f32> {
    let mov = moving.row(y);
    if let Some(w) = weights {
        if let Some(&bad) = w.row(y).iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
            return Err(bad);
        }
    }
    let mut count = 0;
    for x in 0..mov.len() {
        let selected = mask.is_none_or(|m| m[[y, x]]);
        let wt = weights.map_or(1.0, |m| m[[y, x]]);
        count += usize::from(selected && mov[x].is_finite() && wt > 0.0);
    }
    Ok(count)
}

/// Splits the first `lens.iter().sum()` elements of `v` into consecutive pieces of `lens`.
fn split_lens<T>(mut v: &mut [T], lens: impl Iterator<Item = usize>) -> Vec<&mut [T]> {
    let mut out = Vec::new();
    for len in lens {
        let (a, b) = std::mem::take(&mut v).split_at_mut(len);
        out.push(a);
        v = b;
    }
    out
}

impl<'a> Problem<'a> {
    /// Packs the reference (values and normals of its smoothed surface) and the moving points
    /// in one parallel pass over bands of rows; `counts` are the selected pixels per row.
    #[allow(clippy::too_many_arguments)]
    fn build(
        reference: &ArrayView2<f32>,
        moving: &ArrayView2<f32>,
        mask: Option<&ArrayView2<bool>>,
        weights: Option<&ArrayView2<f32>>,
        counts: &[usize],
        e: &'a Ellipsoid,
        grid: &Grid,
        params: &IcpParams,
    ) -> Problem<'a> {
        let (h, w) = reference.dim();
        let n: usize = counts.iter().sum();
        let padded = n.div_ceil(LANES) * LANES;
        let flat: std::borrow::Cow<[f32]> = match reference.as_slice() {
            Some(s) => s.into(),
            None => reference.iter().copied().collect::<Vec<_>>().into(),
        };
        let trig = Trig::new(grid);
        let taps = gaussian_taps(params.normal_sigma);
        let input = BandInput { map: &flat, w, e, trig: &trig, taps: &taps };
        let mut cells: Vec<[f32; 4]> = Vec::with_capacity(h * w);
        let mut coords: [Vec<f64>; 4] = std::array::from_fn(|_| Vec::with_capacity(padded));
        let bands = h.div_ceil(BAND);
        let band_rows = |b: usize| b * BAND..((b + 1) * BAND).min(h);
        let band_points = |b: usize| counts[band_rows(b)].iter().sum::<usize>();
        let cell_parts = split_lens(&mut cells.spare_capacity_mut()[..h * w], (0..bands).map(|b| band_rows(b).len() * w));
        let [cx, cy, cz, cw] = &mut coords;
        let parts = [cx, cy, cz, cw].map(|c| split_lens(&mut c.spare_capacity_mut()[..n], (0..bands).map(band_points)));
        let [px, py, pz, pw] = parts;
        let jobs: Vec<_> = cell_parts.into_iter().zip(px).zip(py).zip(pz).zip(pw).enumerate().collect();
        jobs.into_par_iter().for_each_init(BandScratch::default, |sc, (b, ((((cells, px), py), pz), pw))| {
            let rows = band_rows(b);
            let y0 = rows.start;
            let first = band_normals(&input, rows.start, rows.end, sc);
            let src = &flat[rows.start * w..rows.end * w];
            for ((out, &d), nv) in cells.iter_mut().zip(src).zip(&sc.normal) {
                let cell = if d.is_finite() && nv[0].is_finite() { [d, nv[0], nv[1], nv[2]] } else { [f32::NAN; 4] };
                out.write(cell);
            }
            let mut k = 0;
            for y in rows {
                let (mov, off) = (moving.row(y), (y - y0 + first) * w);
                for x in 0..w {
                    let d = mov[x];
                    let selected = mask.is_none_or(|m| m[[y, x]]);
                    let wt = weights.map_or(1.0, |m| m[[y, x]] as f64);
                    if selected && d.is_finite() && wt > 0.0 {
                        let d = d as f64;
                        px[k].write(e.centre[0] + d * sc.ray[0][off + x]);
                        py[k].write(e.centre[1] + d * sc.ray[1][off + x]);
                        pz[k].write(e.centre[2] + d * sc.ray[2][off + x]);
                        pw[k].write(wt);
                        k += 1;
                    }
                }
            }
            debug_assert_eq!(k, px.len());
        });
        // SAFETY: the bands wrote every cell and the first n elements of every coordinate
        // (each band its rows' cells and its `counts` points, split above).
        unsafe {
            cells.set_len(h * w);
            for c in &mut coords {
                c.set_len(n);
            }
        }
        for c in &mut coords {
            c.resize(padded, 0.0);
        }
        let [x, y, z, weight] = coords;
        let ext = grid.extent;
        Problem {
            cells,
            width: w,
            height: h,
            e,
            lon_min: ext.lon_min,
            lat_max: ext.lat_max,
            per_lon: w as f64 / (ext.lon_max - ext.lon_min),
            per_lat: h as f64 / (ext.lat_max - ext.lat_min),
            x,
            y,
            z,
            weight,
            n,
            method: params.method,
        }
    }
}

/// Bits of a residual's key: the top bits of a non-negative f32 (exponent and 3 mantissa
/// bits), which order as the residuals do.
const KEY_SHIFT: u32 = 20;
const KEYS: usize = 1 << (31 - KEY_SHIFT);

#[inline(always)]
fn key(r: f32) -> usize {
    (r.to_bits() >> KEY_SHIFT) as usize
}

/// The rank statistics of one iteration's residuals, buffers reused across iterations.
#[derive(Default)]
struct Ranks {
    /// Per chunk of the lookups, the count of each key ([`KEYS`] a chunk).
    hist: Vec<u32>,
    /// Per chunk, the residuals within `max_distance`.
    within: Vec<usize>,
    /// The counts of each key over all chunks.
    total: Vec<u32>,
}

impl Ranks {
    /// The `k`-th smallest (from 0) of the residuals `|along|` of `found` (their bit patterns,
    /// which order as they do), `k` below their number: the histogram gives the key, a
    /// selection among the residuals of that key the value (exact, as a sort would).
    fn nth(&self, found: &[Found], k: usize) -> u32 {
        let mut below = 0usize;
        let mut top = 0usize;
        for (b, &c) in self.total.iter().enumerate() {
            if below + c as usize > k {
                top = b;
                break;
            }
            below += c as usize;
        }
        // The residuals of that key, chunk by chunk (skipping the chunks whose histogram has
        // none).
        let mut bin: Vec<u32> = found
            .par_chunks(CHUNK_BLOCKS)
            .zip(self.hist.par_chunks(KEYS))
            .filter(|(_, hist)| hist[top] > 0)
            .flat_map_iter(|(part, _)| part.iter().flat_map(|f| f[3]).map(f32::abs).filter(|&r| key(r) == top).map(f32::to_bits))
            .collect();
        let (_, v, _) = bin.select_nth_unstable(k - below);
        *v
    }
}

/// The cut (residuals above it rejected) and robust scale of an iteration, and the number of
/// points found within `max_distance`, from the lookups' `found` and `ranks`.
fn cut_and_scale(found: &[Found], params: &IcpParams, ranks: &mut Ranks) -> (f64, f64, usize) {
    let count: usize = ranks.within.iter().sum();
    if count == 0 {
        return (params.max_distance, SCALE_FLOOR_MM, 0);
    }
    ranks.total.clear();
    ranks.total.resize(KEYS, 0);
    for hist in ranks.hist.chunks_exact(KEYS) {
        for (t, &c) in ranks.total.iter_mut().zip(hist) {
            *t += c;
        }
    }
    // The residuals within max_distance are the `count` smallest (the others, and the NaN of
    // points without a match, order above them), so ranks below `count` are theirs.
    let keep = ((params.trim * count as f64).ceil() as usize).clamp(1, count);
    let cut = if keep == count {
        params.max_distance
    } else {
        (f32::from_bits(ranks.nth(found, keep - 1)) as f64).min(params.max_distance)
    };
    // The median of the kept residuals, the `keep` smallest.
    let med = ranks.nth(found, keep / 2);
    // Floored so that on near-perfect data the loss stays quadratic (and fast).
    let scale = (1.4826 * f32::from_bits(med) as f64).max(SCALE_FLOOR_MM);
    (cut, scale, count)
}

fn largest_eigenvector4(mut a: [[f64; 4]; 4]) -> [f64; 4] {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..64 {
        let off: f64 = (0..4).flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j))).map(|(i, j)| a[i][j] * a[i][j]).sum();
        let scale: f64 = (0..4).map(|i| a[i][i] * a[i][i]).sum::<f64>() + off;
        if off <= 1e-30 * scale.max(1e-300) {
            break;
        }
        for p in 0..3 {
            for q in p + 1..4 {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..4 {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..4 {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let (vp, vq) = (row[p], row[q]);
                    row[p] = c * vp - s * vq;
                    row[q] = s * vp + c * vq;
                }
            }
        }
    }
    let best = (0..4).fold(0, |b, i| if a[i][i] > a[b][b] { i } else { b });
    [v[0][best], v[1][best], v[2][best], v[3][best]]
}

fn rotation_from_quaternion(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

fn rotation_from_vector(w: [f64; 3]) -> [[f64; 3]; 3] {
    let angle = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    if angle < 1e-300 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let half = 0.5 * angle;
    let s = half.sin() / angle;
    rotation_from_quaternion([half.cos(), w[0] * s, w[1] * s, w[2] * s])
}

fn rigid(r: [[f64; 3]; 3], t: [f64; 3]) -> Transform {
    [
        [r[0][0], r[0][1], r[0][2], t[0]],
        [r[1][0], r[1][1], r[1][2], t[1]],
        [r[2][0], r[2][1], r[2][2], t[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}


/// Weighted least-squares rigid motion taking each `q` to its `y` (Horn 1987), from the
/// sums of [`horn_body`] (relative to the centre `m`, world).
fn solve_point_to_point(s: &[f64; HORN_SUMS], m: [f64; 3]) -> Result<Transform> {
    let sw = s[0];
    if sw <= 0.0 {
        return Err(Error::Numerical("ICP: no correspondences with positive weight".into()));
    }
    let mq = [s[1] / sw, s[2] / sw, s[3] / sw];
    let my = [s[4] / sw, s[5] / sw, s[6] / sw];
    let c = |i: usize, j: usize| s[7 + 3 * i + j] / sw - mq[i] * my[j];
    let (sxx, sxy, sxz) = (c(0, 0), c(0, 1), c(0, 2));
    let (syx, syy, syz) = (c(1, 0), c(1, 1), c(1, 2));
    let (szx, szy, szz) = (c(2, 0), c(2, 1), c(2, 2));
    let n = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let r = rotation_from_quaternion(largest_eigenvector4(n));
    // In coordinates about m: y = R q + t'; in the world: R (x - m) + t' + m.
    let mut t = [0.0; 3];
    for i in 0..3 {
        let rq: f64 = (0..3).map(|k| r[i][k] * mq[k]).sum();
        let rm: f64 = (0..3).map(|k| r[i][k] * m[k]).sum();
        t[i] = my[i] - rq + m[i] - rm;
    }
    Ok(rigid(r, t))
}

fn cholesky6(a: [[f64; 6]; 6], b: [f64; 6]) -> Option<[f64; 6]> {
    let mut l = [[0.0; 6]; 6];
    for i in 0..6 {
        for j in 0..=i {
            let s: f64 = a[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if s <= 0.0 || !s.is_finite() {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut z = [0.0; 6];
    for i in 0..6 {
        z[i] = (b[i] - (0..i).map(|k| l[i][k] * z[k]).sum::<f64>()) / l[i][i];
    }
    let mut x = [0.0; 6];
    for i in (0..6).rev() {
        x[i] = (z[i] - (i + 1..6).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
    }
    Some(x)
}


/// Linearised point-to-plane update from the sums of [`plane_body`]: minimises
/// sum w (n . (q + w x (q - m) + t - y))^2 about the centre `m` (world), then applies the
/// exact rotation.
fn solve_point_to_plane(s: &[f64; PLANE_SUMS], m: [f64; 3]) -> Result<Transform> {
    if s[27] <= 0.0 {
        return Err(Error::Numerical("ICP: no correspondences with positive weight".into()));
    }
    let mut a = [[0.0; 6]; 6];
    let mut k = 0;
    for i in 0..6 {
        for j in i..6 {
            a[i][j] = s[k];
            a[j][i] = s[k];
            k += 1;
        }
    }
    let trace: f64 = (0..6).map(|i| a[i][i]).sum();
    for (i, row) in a.iter_mut().enumerate() {
        row[i] += 1e-12 * trace;
    }
    let b = [s[21], s[22], s[23], s[24], s[25], s[26]];
    let x = cholesky6(a, b).ok_or_else(|| {
        Error::Numerical("ICP: point-to-plane system is degenerate (the surface does not constrain all six motions)".into())
    })?;
    let r = rotation_from_vector([x[0], x[1], x[2]]);
    // q -> R (q - m) + m + t
    let rm = [
        r[0][0] * m[0] + r[0][1] * m[1] + r[0][2] * m[2],
        r[1][0] * m[0] + r[1][1] * m[1] + r[1][2] * m[2],
        r[2][0] * m[0] + r[2][1] * m[1] + r[2][2] * m[2],
    ];
    Ok(rigid(r, [m[0] - rm[0] + x[3], m[1] - rm[1] + x[4], m[2] - rm[2] + x[5]]))
}

/// The largest distance the update `u` moves a point within `radius` of `centre`.
fn motion_bound(u: &Transform, centre: [f64; 3], radius: f64) -> f64 {
    let moved = apply(u, centre);
    let shift = ((moved[0] - centre[0]).powi(2) + (moved[1] - centre[1]).powi(2) + (moved[2] - centre[2]).powi(2)).sqrt();
    let cos = ((u[0][0] + u[1][1] + u[2][2] - 1.0) * 0.5).clamp(-1.0, 1.0);
    // 2 sin(angle / 2): the chord a unit lever sweeps; robust for tiny angles.
    let chord = (2.0 * (1.0 - cos)).max(0.0).sqrt();
    shift + chord * radius
}

fn check_maps(reference: &ArrayView2<f32>, moving: &ArrayView2<f32>, grid: &Grid) -> Result<()> {
    let want = (grid.height, grid.width);
    if reference.dim() != want {
        return Err(Error::invalid("reference", format!("expected shape {want:?} (the grid), got {:?}", reference.dim())));
    }
    if moving.dim() != reference.dim() {
        return Err(Error::invalid(
            "moving",
            format!("expected the shape of reference {:?}, got {:?}", reference.dim(), moving.dim()),
        ));
    }
    Ok(())
}

/// Registers `moving` to `reference` (both (H, W) on `grid` of ellipsoid `e`), starting
/// from `init`. `mask` (H, W) selects the moving pixels that take part; `weights` (H, W),
/// finite and >= 0, scales each moving pixel's pull (0 leaves it out).
#[allow(clippy::too_many_arguments)]
pub fn icp(
    reference: ArrayView2<f32>,
    moving: ArrayView2<f32>,
    mask: Option<ArrayView2<bool>>,
    weights: Option<ArrayView2<f32>>,
    e: &Ellipsoid,
    grid: &Grid,
    init: &Transform,
    params: &IcpParams,
) -> Result<IcpOutcome> {
    check_maps(&reference, &moving, grid)?;
    if reference.nrows() < 2 || reference.ncols() < 2 {
        return Err(Error::invalid("reference", format!("must be at least 2 x 2 pixels, got {:?}", reference.dim())));
    }
    if reference.len() > i32::MAX as usize {
        return Err(Error::invalid("reference", format!("must have fewer than 2^31 pixels, got {:?}", reference.dim())));
    }
    check_transform("init", init)?;
    if let Some(m) = &mask {
        if m.dim() != moving.dim() {
            return Err(Error::invalid("mask", format!("expected shape {:?}, got {:?}", moving.dim(), m.dim())));
        }
    }
    if let Some(w) = &weights {
        if w.dim() != moving.dim() {
            return Err(Error::invalid("weights", format!("expected shape {:?}, got {:?}", moving.dim(), w.dim())));
        }
    }
    if !(params.trim > 0.0 && params.trim <= 1.0) {
        return Err(Error::invalid("trim", format!("must be in (0, 1], got {}", params.trim)));
    }
    if params.tolerance.is_nan() || params.tolerance < 0.0 {
        return Err(Error::invalid("tolerance", format!("must be >= 0, got {}", params.tolerance)));
    }
    if params.max_distance.is_nan() || params.max_distance <= 0.0 {
        return Err(Error::invalid("max_distance", format!("must be > 0, got {}", params.max_distance)));
    }
    if !(params.normal_sigma >= 0.0 && params.normal_sigma <= 50.0) {
        return Err(Error::invalid("normal_sigma", format!("must be in [0, 50] pixels, got {}", params.normal_sigma)));
    }
    match params.loss {
        Loss::Huber(k) | Loss::Tukey(k) if !(k > 0.0 && k.is_finite()) => {
            return Err(Error::invalid("loss", format!("scale must be a finite number > 0, got {k}")));
        }
        _ => {}
    }
    if !reference.iter().any(|v| v.is_finite()) {
        return Err(Error::invalid("reference", "has no finite value (all NaN)"));
    }
    if !moving.iter().any(|v| v.is_finite()) {
        return Err(Error::invalid("moving", "has no finite value (all NaN)"));
    }
    let h = moving.nrows();
    // The selected pixels per row (and the weights' check), so that the bands below can
    // write their points in place.
    let counts = (0..h)
        .into_par_iter()
        .map(|y| selected_in_row(&moving, mask.as_ref(), weights.as_ref(), y))
        .collect::<std::result::Result<Vec<usize>, f32>>()
        .map_err(|bad| Error::invalid("weights", format!("must be finite and >= 0, found {bad}")))?;
    let n: usize = counts.iter().sum();
    if n < 6 {
        let msg = match (&mask, &weights) {
            (Some(m), _) if !m.iter().any(|&b| b) => "selects no pixels".to_string(),
            (Some(_), _) => format!("selects only {n} pixel(s) with data (and weight > 0) in moving; need at least 6"),
            (None, Some(_)) => format!("leaves only {n} pixel(s) of moving with data and weight > 0; need at least 6"),
            (None, None) => format!("moving has only {n} pixel(s) with data; need at least 6"),
        };
        let name = if mask.is_some() {
            "mask"
        } else if weights.is_some() {
            "weights"
        } else {
            "moving"
        };
        return Err(Error::invalid(name, msg));
    }
    // Normals from the lightly smoothed reference: differences of single pixels would carry
    // the map's noise, doubled, into every plane.
    let problem = Problem::build(&reference, &moving, mask.as_ref(), weights.as_ref(), &counts, e, grid, params);

    // Centroid and extent of the moving points, for the convergence test and as the centre
    // the updates are linearised about (sums per chunk, in chunk order).
    let coords = [&problem.x[..n], &problem.y[..n], &problem.z[..n]];
    let sums = chunked_sum(n, |a, b| coords.map(|c| c[a..b].iter().sum::<f64>()));
    let centroid = sums.map(|s| s / n as f64);
    let radius = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| {
            (c * CHUNK..((c + 1) * CHUNK).min(n))
                .map(|i| {
                    ((coords[0][i] - centroid[0]).powi(2) + (coords[1][i] - centroid[1]).powi(2) + (coords[2][i] - centroid[2]).powi(2))
                        .sqrt()
                })
                .fold(0.0, f64::max)
        })
        .reduce(|| 0.0, f64::max);
    let mut t = *init;
    let mut iterations = 0;
    let mut converged = false;
    let (mut found, mut ranks) = (Vec::new(), Ranks::default());
    while iterations < params.max_iterations {
        problem.lookups(&t, params.max_distance, &mut found, &mut ranks);
        let (cut, scale, count) = cut_and_scale(&found, params, &mut ranks);
        if count < 6 {
            return Err(Error::Numerical(format!(
                "ICP: only {count} correspondence(s) left at iteration {iterations} (max_distance {} mm); \
                 the maps may not overlap or init may be too far off",
                params.max_distance
            )));
        }
        let moved_centroid = apply(&t, centroid);
        let update = problem.update(&t, &found, Weigher::new(params.loss, cut, scale), moved_centroid)?;
        t = compose(&update, &t);
        iterations += 1;
        if motion_bound(&update, moved_centroid, radius) <= params.tolerance {
            converged = true;
            break;
        }
    }
    // Final evaluation at the estimate: distances of the kept pairs (to the tangent plane).
    problem.lookups(&t, params.max_distance, &mut found, &mut ranks);
    let (cut, _, count) = cut_and_scale(&found, params, &mut ranks);
    let [sum, kept] = chunked_sum(n, |a, b| {
        let (mut sum, mut kept) = (0.0, 0.0);
        for i in a..b {
            let r = along_of(&found, i).abs() as f64;
            if r <= cut {
                sum += r * r;
                kept += 1.0;
            }
        }
        [sum, kept]
    });
    let kept = kept as usize;
    let rms = if kept > 0 { (sum / kept as f64).sqrt() } else { f64::NAN };
    Ok(IcpOutcome {
        transform: t,
        rms,
        iterations,
        converged,
        inliers: kept,
        fitness: count as f64 / n as f64,
        points: n,
    })
}

/// Options of [`resample_map`].
#[derive(Clone, Copy, Debug)]
pub struct ResampleParams {
    /// Stop when the ray meets the surface to within this (mm).
    pub tolerance: f64,
    pub max_iterations: usize,
}

impl Default for ResampleParams {
    fn default() -> Self {
        ResampleParams { tolerance: 1e-4, max_iterations: 30 }
    }
}

/// Re-expresses a frame in the reference pose: `transform` takes the frame's points to the
/// reference (as [`icp`] returns it). For each reference pixel, its ray (centre c, direction
/// v) is carried into the frame's coordinates by the inverse transform, and marched to where
/// it meets the frame's surface `c + D v`: with `s` the distance along the ray, the point
/// `p(s)` is projected into the frame's grid and `g(s) = |p(s) - c| - D(p(s))` is driven to
/// zero by secant steps. The hit's distance is the new D; `channels` (H, W, C) are read
/// bilinearly at the hit's position. Where the ray misses (hole, edge) the output is NaN.
#[allow(clippy::too_many_arguments)]
pub fn resample_map(
    moving: ArrayView2<f32>,
    channels: Option<ArrayView3<f32>>,
    e: &Ellipsoid,
    grid: &Grid,
    transform: &Transform,
    params: &ResampleParams,
    mut out: ArrayViewMut2<f32>,
    mut out_channels: Option<ArrayViewMut3<f32>>,
) -> Result<()> {
    let want = (grid.height, grid.width);
    if moving.dim() != want {
        return Err(Error::invalid("moving", format!("expected shape {want:?} (the grid), got {:?}", moving.dim())));
    }
    if out.dim() != want {
        return Err(Error::invalid("out", format!("expected shape {want:?}, got {:?}", out.dim())));
    }
    check_transform("transform", transform)?;
    let nc = match (&channels, &out_channels) {
        (Some(c), Some(o)) => {
            if (c.dim().0, c.dim().1) != want {
                return Err(Error::invalid("channels", format!("expected shape ({}, {}, C), got {:?}", want.0, want.1, c.dim())));
            }
            if o.dim() != c.dim() {
                return Err(Error::invalid("out_channels", format!("expected shape {:?}, got {:?}", c.dim(), o.dim())));
            }
            c.dim().2
        }
        (None, None) => 0,
        _ => return Err(Error::invalid("channels", "channels and out_channels go together")),
    };
    let inv = invert(transform);
    // The reference ellipsoid's centre in the frame's coordinates; rays rotate with R^T.
    let c_ref = e.centre;
    let origin = apply(&inv, c_ref);
    let c = e.centre;
    let (h, w) = want;
    let rows: Vec<(Vec<f32>, Vec<f32>)> = (0..h)
        .into_par_iter()
        .map(|y| {
            let lat = grid.lat(y as f64);
            let mut d_row = vec![f32::NAN; w];
            let mut c_row = vec![f32::NAN; w * nc];
            for x in 0..w {
                let v0 = e.direction(grid.lon(x as f64), lat);
                let v = [
                    inv[0][0] * v0[0] + inv[0][1] * v0[1] + inv[0][2] * v0[2],
                    inv[1][0] * v0[0] + inv[1][1] * v0[1] + inv[1][2] * v0[2],
                    inv[2][0] * v0[0] + inv[2][1] * v0[1] + inv[2][2] * v0[2],
                ];
                let at = |s: f64| -> Option<(f64, f64, f64)> {
                    let p = [origin[0] + s * v[0], origin[1] + s * v[1], origin[2] + s * v[2]];
                    let (lon, lat, r) = e.angles(p);
                    let (col, row) = (grid.col(lon), grid.row(lat));
                    let d = bilinear(&moving, col, row, 0.5)?;
                    Some((r - d, col, row))
                };
                let start = moving[[y, x]];
                let mut s = if start.is_finite() {
                    start as f64
                } else {
                    let u = e.to_scaled_local([c[0] + v0[0], c[1] + v0[1], c[2] + v0[2]]);
                    1.0 / (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt()
                };
                let Some(mut g) = at(s) else { continue };
                let mut slope = 1.0;
                let mut hit = None;
                for _ in 0..params.max_iterations {
                    if g.0.abs() <= params.tolerance {
                        hit = Some((s, g.1, g.2));
                        break;
                    }
                    let step = -g.0 / slope;
                    let s_new = s + step;
                    let Some(g_new) = at(s_new) else { break };
                    let ds = s_new - s;
                    if ds.abs() > 1e-12 {
                        slope = ((g_new.0 - g.0) / ds).clamp(0.2, 5.0);
                    }
                    s = s_new;
                    g = g_new;
                }
                if let Some((s, col, row)) = hit {
                    if let Some(ch) = &channels {
                        for k in 0..nc {
                            let plane = ch.index_axis(Axis(2), k);
                            if let Some(val) = bilinear(&plane, col, row, 0.5) {
                                c_row[x * nc + k] = val as f32;
                            }
                        }
                    }
                    d_row[x] = s as f32;
                }
            }
            (d_row, c_row)
        })
        .collect();
    for (y, (d_row, c_row)) in rows.into_iter().enumerate() {
        for x in 0..w {
            out[[y, x]] = d_row[x];
            if let Some(oc) = out_channels.as_mut() {
                for k in 0..nc {
                    oc[[y, x, k]] = c_row[x * nc + k];
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ellipsoid::Extent;
    use ndarray::Array2;

    fn setup() -> (Ellipsoid, Grid) {
        let e = Ellipsoid::new([0.0; 3], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [75.0, 110.0, 95.0]).unwrap();
        let g = Grid::new(Extent::new(-1.4, 1.4, -1.0, 1.0).unwrap(), 64, 96).unwrap();
        (e, g)
    }

    /// The map, seen from the grid ellipsoid's centre (origin), of a triaxial ellipsoid with
    /// radii (80, 100, 90) moved by `pose`: exact, by intersecting each ray in its frame.
    fn surface_map(e: &Ellipsoid, g: &Grid, pose: &Transform) -> Array2<f32> {
        let inv = invert(pose);
        let radii = [80.0, 100.0, 90.0];
        let o = apply(&inv, [0.0; 3]);
        let mut out = Array2::<f32>::from_elem((g.height, g.width), f32::NAN);
        for y in 0..g.height {
            for x in 0..g.width {
                let v0 = e.direction(g.lon(x as f64), g.lat(y as f64));
                let v: Vec<f64> = (0..3).map(|i| (0..3).map(|k| inv[i][k] * v0[k]).sum()).collect();
                let (mut a, mut b, mut c) = (0.0, 0.0, -1.0);
                for k in 0..3 {
                    a += v[k] * v[k] / (radii[k] * radii[k]);
                    b += 2.0 * o[k] * v[k] / (radii[k] * radii[k]);
                    c += o[k] * o[k] / (radii[k] * radii[k]);
                }
                let disc = b * b - 4.0 * a * c;
                if disc >= 0.0 {
                    out[[y, x]] = ((-b + disc.sqrt()) / (2.0 * a)) as f32;
                }
            }
        }
        out
    }

    fn pose(w: [f64; 3], t: [f64; 3]) -> Transform {
        rigid(rotation_from_vector(w), t)
    }

    #[test]
    fn horn_recovers_a_known_rotation() {
        let r = rotation_from_vector([0.1, -0.2, 0.05]);
        let t = [1.0, 2.0, -3.0];
        let truth = rigid(r, t);
        let m = [0.5, -0.5, 1.0];
        let pts = [[1.0, 0.0, 0.0], [0.0, 2.0, 0.5], [0.3, -1.0, 2.0], [5.0, 1.0, -1.0], [-2.0, 3.0, 1.0]];
        // The sums horn_body forms, about m.
        let mut s = [0.0; HORN_SUMS];
        for &p in &pts {
            let y = apply(&truth, p);
            let (q, y) = ([p[0] - m[0], p[1] - m[1], p[2] - m[2]], [y[0] - m[0], y[1] - m[1], y[2] - m[2]]);
            s[0] += 1.0;
            for i in 0..3 {
                s[1 + i] += q[i];
                s[4 + i] += y[i];
                for j in 0..3 {
                    s[7 + 3 * i + j] += q[i] * y[j];
                }
            }
        }
        let est = solve_point_to_point(&s, m).unwrap();
        for i in 0..3 {
            for j in 0..4 {
                assert!((est[i][j] - truth[i][j]).abs() < 1e-10, "{est:?}");
            }
        }
    }

    #[test]
    fn polynomial_atan2_matches_the_library() {
        let mut worst: f64 = 0.0;
        for i in 0..20_001 {
            let a = -std::f64::consts::PI + i as f64 * (2.0 * std::f64::consts::PI / 20_000.0);
            for r in [1e-3, 1.0, 250.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                worst = worst.max((atan2_poly(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 5e-12, "worst {worst}");
        assert_eq!(atan2_poly(0.0, 0.0), 0.0);
        assert_eq!(atan2_poly(0.0, 1.0), 0.0);
        assert!((atan2_poly(1.0, 0.0) - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        assert!((atan2_poly(0.0, -1.0) - std::f64::consts::PI).abs() < 1e-15);
    }

    #[test]
    fn smoothing_keeps_a_plane_and_its_holes() {
        let mut map = Array2::<f32>::from_shape_fn((20, 30), |(y, x)| 50.0 + 0.5 * x as f32 - 0.25 * y as f32);
        map[[7, 9]] = f32::NAN;
        let flat: Vec<f32> = map.iter().copied().collect();
        let out = Array2::from_shape_vec((20, 30), smooth_nan(&flat, 30, 1.5)).unwrap();
        assert!(out[[7, 9]].is_nan());
        // A plane is kept away from the edges (and around the hole: the weights renormalise).
        for y in 5..15 {
            for x in 5..25 {
                if (y, x) != (7, 9) {
                    assert!((out[[y, x]] - map[[y, x]]).abs() < 0.05, "{y} {x}: {} vs {}", out[[y, x]], map[[y, x]]);
                }
            }
        }
    }

    #[test]
    fn icp_recovers_a_rigid_motion() {
        let (e, g) = setup();
        let reference = surface_map(&e, &g, &IDENTITY);
        let motion = pose([0.02, -0.03, 0.01], [1.5, -1.0, 2.0]);
        let moving = surface_map(&e, &g, &motion);
        let truth = invert(&motion);
        // Point-to-point slides slowly over this near-sphere; it is tested on a head in Python.
        for method in [Method::PointToPlane] {
            let params = IcpParams { method, max_iterations: 50, tolerance: 1e-7, ..Default::default() };
            let out = icp(reference.view(), moving.view(), None, None, &e, &g, &IDENTITY, &params).unwrap();
            let t = out.transform;
            for i in 0..3 {
                for j in 0..4 {
                    // Bilinear reads of a curved surface bias the fit by ~0.01 deg here.
                    let tol = if j == 3 { 0.02 } else { 3e-4 };
                    assert!((t[i][j] - truth[i][j]).abs() < tol, "{method:?} {t:?}");
                }
            }
            assert!(out.rms < 0.02, "{method:?} rms {}", out.rms);
        }
    }

    #[test]
    fn resample_undoes_a_translation() {
        let (e, g) = setup();
        let reference = surface_map(&e, &g, &IDENTITY);
        let motion = pose([0.03, 0.02, -0.02], [1.0, 0.5, -0.5]);
        let moving = surface_map(&e, &g, &motion);
        let t = invert(&motion);
        let mut out = Array2::<f32>::zeros(reference.dim());
        resample_map(moving.view(), None, &e, &g, &t, &ResampleParams::default(), out.view_mut(), None).unwrap();
        let mut worst: f64 = 0.0;
        for y in 4..g.height - 4 {
            for x in 4..g.width - 4 {
                worst = worst.max((out[[y, x]] - reference[[y, x]]).abs() as f64);
            }
        }
        assert!(worst < 0.01, "worst {worst}");
    }

    #[test]
    fn every_simd_path_gives_the_same_bits() {
        let (e, g) = setup();
        let reference = surface_map(&e, &g, &IDENTITY);
        let moving = surface_map(&e, &g, &pose([0.02, -0.03, 0.01], [1.5, -1.0, 2.0]));
        let params = IcpParams::default();
        // The problem as icp builds it, through icp's own setup (one iteration).
        let out = icp(reference.view(), moving.view(), None, None, &e, &g, &IDENTITY, &params).unwrap();
        let trig = Trig::new(&g);
        let w = g.width;
        let flat: Vec<f32> = reference.iter().copied().collect();
        let normals = normals_of(&smooth_nan(&flat, w, params.normal_sigma), w, &e, &Rays::new(&e, &g));
        let cells = flat.iter().zip(&normals).map(|(&d, n)| [d, n[0], n[1], n[2]]).collect();
        let (mut x, mut y, mut z) = (Vec::new(), Vec::new(), Vec::new());
        for yy in 0..g.height {
            for xx in 0..w {
                if moving[[yy, xx]].is_finite() {
                    let v = trig.direction(&e, xx, yy);
                    let d = moving[[yy, xx]] as f64;
                    x.push(d * v[0]);
                    y.push(d * v[1]);
                    z.push(d * v[2]);
                }
            }
        }
        let n = x.len() / LANES * LANES;
        let ext = g.extent;
        let p = Problem {
            cells,
            width: w,
            height: g.height,
            e: &e,
            lon_min: ext.lon_min,
            lat_max: ext.lat_max,
            per_lon: w as f64 / (ext.lon_max - ext.lon_min),
            per_lat: g.height as f64 / (ext.lat_max - ext.lat_min),
            weight: vec![1.0; n],
            x: x[..n].to_vec(),
            y: y[..n].to_vec(),
            z: z[..n].to_vec(),
            n,
            method: Method::PointToPlane,
        };
        let pz = Pose::new(&out.transform, &e);
        let bits = |v: &[Found]| v.iter().flat_map(|f| f.iter().flatten().map(|x| x.to_bits())).collect::<Vec<_>>();
        let mut a = vec![NONE_FOUND; n / LANES];
        lookup_body::<0>(&p, &pz, 0, &mut a);
        assert!((0..n).filter(|&i| along_of(&a, i).is_finite()).count() > n / 2);
        let wt = Weigher::new(Loss::Huber(3.0), 10.0, 0.1);
        let mc = [1.0, 2.0, 80.0];
        for level in [Simd::Scalar, Simd::Narrow, Simd::Wide] {
            let mut b = vec![NONE_FOUND; n / LANES];
            lookup_at(level, &p, &pz, 0, &mut b);
            assert_eq!(bits(&a), bits(&b), "lookups, {level:?}");
            let (plane, horn) = (plane_at(level, &p, &pz, mc, wt, 0, &a), horn_at(level, &p, &pz, mc, wt, 0, &a));
            assert_eq!(plane.map(f64::to_bits), plane_body(&p, &pz, mc, wt, 0, &a).map(f64::to_bits), "plane, {level:?}");
            assert_eq!(horn.map(f64::to_bits), horn_body(&p, &pz, mc, wt, 0, &a).map(f64::to_bits), "horn, {level:?}");
        }
    }

    #[test]
    fn banded_setup_is_the_unbanded_smoothing_and_normals() {
        let (e, g) = setup();
        let mut map = surface_map(&e, &g, &IDENTITY);
        let (h, w) = map.dim();
        for (i, v) in map.iter_mut().enumerate() {
            // Holes, and a little deterministic roughness.
            if i % 37 == 5 || (i / w) % 23 == 4 && (i % w) % 5 == 0 {
                *v = f32::NAN;
            } else {
                *v += 0.01 * ((i * 7919) % 101) as f32;
            }
        }
        let flat: Vec<f32> = map.iter().copied().collect();
        let trig = Trig::new(&g);
        let rays = Rays::new(&e, &g);
        let bits = |v: &[[f32; 3]]| v.iter().flat_map(|n| n.map(f32::to_bits)).collect::<Vec<_>>();
        for sigma in [0.0, 0.7, 1.6] {
            let want = normals_of(&smooth_nan(&flat, w, sigma), w, &e, &rays);
            let taps = gaussian_taps(sigma);
            for level in [Simd::Scalar, Simd::Narrow, Simd::Wide] {
                let mut got = Vec::new();
                let mut sc = BandScratch::default();
                for y0 in (0..h).step_by(BAND) {
                    let y1 = (y0 + BAND).min(h);
                    let first = band_at(level, &BandInput { map: &flat, w, e: &e, trig: &trig, taps: &taps }, y0, y1, &mut sc);
                    got.extend_from_slice(&sc.normal);
                    for y in y0..y1 {
                        let at = (y - y0 + first) * w;
                        assert_eq!(sc.ray[0][at..at + w], rays.x[y * w..(y + 1) * w]);
                        assert_eq!(sc.ray[2][at..at + w], rays.z[y * w..(y + 1) * w]);
                    }
                }
                assert_eq!(bits(&got), bits(&want), "sigma {sigma}, {level:?}");
            }
        }
    }

    #[test]
    fn refuses_bad_input() {
        let (e, g) = setup();
        let m = surface_map(&e, &g, &IDENTITY);
        let small = Array2::<f32>::zeros((10, 10));
        let p = IcpParams::default();
        assert!(icp(m.view(), small.view(), None, None, &e, &g, &IDENTITY, &p).is_err());
        let nan = Array2::<f32>::from_elem(m.dim(), f32::NAN);
        assert!(icp(m.view(), nan.view(), None, None, &e, &g, &IDENTITY, &p).is_err());
        let none = Array2::<bool>::from_elem(m.dim(), false);
        assert!(icp(m.view(), m.view(), Some(none.view()), None, &e, &g, &IDENTITY, &p).is_err());
        let mut bad = IDENTITY;
        bad[0][3] = f64::INFINITY;
        assert!(icp(m.view(), m.view(), None, None, &e, &g, &bad, &p).is_err());
        let mut w = Array2::<f32>::ones(m.dim());
        w[[3, 3]] = -1.0;
        assert!(icp(m.view(), m.view(), None, Some(w.view()), &e, &g, &IDENTITY, &p).is_err());
        let zero = Array2::<f32>::zeros(m.dim());
        assert!(icp(m.view(), m.view(), None, Some(zero.view()), &e, &g, &IDENTITY, &p).is_err());
        let p2 = IcpParams { normal_sigma: f64::NAN, ..p };
        assert!(icp(m.view(), m.view(), None, None, &e, &g, &IDENTITY, &p2).is_err());
    }
}
