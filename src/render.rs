//! A z-buffer triangle rasteriser for a pinhole camera with OpenCV's lens distortion.
//!
//! Conventions (OpenCV): a world point `x` is at `x_cam = R x + t` in the camera; its
//! normalised image point is `(x_cam / z, y_cam / z)`, distorted by `k1 k2 p1 p2 [k3 [k4 k5
//! k6]]` and mapped by `K` to pixels `(u, v)`; pixel (row `r`, column `c`) has its centre at
//! `(u, v) = (c, r)`, so `cv2.projectPoints` gives the same coordinates.
//!
//! Distortion is exact per pixel: each output pixel looks along the ray of its *undistorted*
//! normalised point (the distortion model inverted by Newton's method, cached per camera),
//! and a triangle covers a pixel when that point lies inside the triangle's projection onto
//! the normalised plane, where a planar triangle's edges are straight. Depth and barycentrics
//! are then exact for the pixel's ray (1/z is affine on the normalised plane), so curved
//! edges, depth and attributes all agree with `cv2.projectPoints` to float precision.
//!
//! Coverage uses edge functions computed from each edge's endpoints in a canonical order, so
//! the two triangles that share an edge see exactly opposite values, and a top-left rule for
//! pixel centres exactly on an edge: a shared edge is drawn once, with no gaps and no double
//! hits. Triangles with a vertex closer than the near plane are culled. A triangle's pixel
//! box comes from its projected corners, padded by a bound on how far the distortion bends
//! its edges (from the lens's curvature, computed once per camera), so most triangles of a
//! dense mesh are rejected before any edge is set up. The image is split into bands of rows,
//! each owned by one task, and per pixel the smallest (depth as float32, triangle index) pair
//! wins: the nearest triangle, a tie in depth going to the lowest index, whatever the order of
//! visits, so the output is the same for any number of threads.

use std::sync::{Arc, Mutex};

use ndarray::{Array2, Array3, ArrayView2, ArrayView3, Axis};
use rayon::prelude::*;

use crate::error::{require_finite, Error, Result};

/// Rows per band of the parallel raster pass.
const BAND: usize = 16;
/// Triangles per set-up task.
const CHUNK: usize = 4096;

/// A calibrated pinhole camera with OpenCV's distortion model.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub skew: f64,
    /// k1 k2 p1 p2 k3 k4 k5 k6 (missing ones are zero).
    pub dist: [f64; 8],
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
    pub height: usize,
    pub width: usize,
    distorted: bool,
}

#[inline(always)]
fn min2(a: f64, b: f64) -> f64 {
    if b < a { b } else { a }
}

#[inline(always)]
fn max2(a: f64, b: f64) -> f64 {
    if b > a { b } else { a }
}

/// Floor of a finite value within i64 range (no libm call on baseline x86-64).
#[inline(always)]
pub(crate) fn floor_fast(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

#[inline(always)]
pub(crate) fn ceil_fast(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t < x { t + 1.0 } else { t }
}

/// Checks that `r` is a rotation: orthonormal rows (to 1e-6) and determinant +1. Both
/// cameras, this module's and [`crate::texture::Camera`], take their extrinsics through it.
pub(crate) fn require_rotation(name: &str, r: &[[f64; 3]; 3]) -> Result<()> {
    for i in 0..3 {
        for j in 0..3 {
            let d: f64 = (0..3).map(|m| r[i][m] * r[j][m]).sum();
            let expected = if i == j { 1.0 } else { 0.0 };
            if (d - expected).abs() > 1e-6 {
                return Err(Error::invalid(name, "must be a rotation matrix (orthonormal rows)"));
            }
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if det < 0.0 {
        return Err(Error::invalid(name, "must be a proper rotation (determinant +1), not a reflection"));
    }
    Ok(())
}

impl Camera {
    /// Builds a camera, checking every number: `k` (3, 3) upper triangular with positive
    /// focal lengths, `dist` of 0, 4, 5 or 8 coefficients, `rotation` a rotation matrix.
    pub fn new(
        k: [[f64; 3]; 3],
        dist: &[f64],
        rotation: [[f64; 3]; 3],
        translation: [f64; 3],
        size: (usize, usize),
    ) -> Result<Self> {
        require_finite("K", k.iter().flatten())?;
        require_finite("dist", dist.iter())?;
        require_finite("R", rotation.iter().flatten())?;
        require_finite("t", translation.iter())?;
        if k[1][0] != 0.0 || k[2][0] != 0.0 || k[2][1] != 0.0 || k[2][2] != 1.0 {
            return Err(Error::invalid("K", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"));
        }
        if k[0][0] <= 0.0 || k[1][1] <= 0.0 {
            return Err(Error::invalid("K", format!("focal lengths must be > 0, got fx={} fy={}", k[0][0], k[1][1])));
        }
        if !matches!(dist.len(), 0 | 4 | 5 | 8) {
            return Err(Error::invalid(
                "dist",
                format!("expected 0, 4, 5 or 8 coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]), got {}", dist.len()),
            ));
        }
        require_rotation("R", &rotation)?;
        let (height, width) = size;
        if height == 0 || width == 0 || height > 1 << 15 || width > 1 << 15 {
            return Err(Error::invalid("size", format!("(H, W) must be within 1..32768, got {size:?}")));
        }
        let mut d = [0.0; 8];
        d[..dist.len()].copy_from_slice(dist);
        Ok(Camera {
            fx: k[0][0],
            fy: k[1][1],
            cx: k[0][2],
            cy: k[1][2],
            skew: k[0][1],
            dist: d,
            rotation,
            translation,
            height,
            width,
            distorted: d.iter().any(|&v| v != 0.0),
        })
    }

    #[inline]
    pub(crate) fn has_distortion(&self) -> bool {
        self.distorted
    }

    /// A world point in camera coordinates.
    #[inline]
    pub fn to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        let t = &self.translation;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + t[2],
        ]
    }

    /// Distorts a normalised image point (OpenCV's model).
    #[inline]
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3, k4, k5, k6] = self.dist;
        let r2 = x * x + y * y;
        let radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)));
        (
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// The distortion and its Jacobian at (x, y).
    fn distort_with_jacobian(&self, x: f64, y: f64) -> ((f64, f64), [[f64; 2]; 2]) {
        let [k1, k2, p1, p2, k3, k4, k5, k6] = self.dist;
        let r2 = x * x + y * y;
        let num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6));
        let dnum = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3);
        let dden = k4 + r2 * (2.0 * k5 + 3.0 * r2 * k6);
        let radial = num / den;
        let dradial = (dnum * den - num * dden) / (den * den); // d radial / d r2
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let j = [
            [
                radial + x * dradial * 2.0 * x + 2.0 * p1 * y + p2 * 6.0 * x,
                x * dradial * 2.0 * y + 2.0 * p1 * x + p2 * 2.0 * y,
            ],
            [
                y * dradial * 2.0 * x + p1 * 2.0 * x + 2.0 * p2 * y,
                radial + y * dradial * 2.0 * y + p1 * 6.0 * y + 2.0 * p2 * x,
            ],
        ];
        ((xd, yd), j)
    }

    /// Pixel coordinates of a distorted normalised point.
    #[inline]
    fn to_pixel(&self, xd: f64, yd: f64) -> (f64, f64) {
        (self.fx * xd + self.skew * yd + self.cx, self.fy * yd + self.cy)
    }

    /// Projects a point in camera coordinates (z > 0) to pixels, with distortion.
    #[inline]
    pub fn project_camera(&self, p: [f64; 3]) -> (f64, f64) {
        let (xd, yd) = self.distort(p[0] / p[2], p[1] / p[2]);
        self.to_pixel(xd, yd)
    }

    /// The undistorted normalised point seen by pixel (u, v), by Newton's method on the
    /// distortion model; `None` where it does not converge or the model folds over.
    pub fn undistort_pixel(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let yd = (v - self.cy) / self.fy;
        let xd = (u - self.cx - self.skew * yd) / self.fx;
        if !self.has_distortion() {
            return Some((xd, yd));
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let ((fx, fy), j) = self.distort_with_jacobian(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            if det <= 1e-9 || !det.is_finite() {
                return None;
            }
            let dx = (j[1][1] * ex - j[0][1] * ey) / det;
            let dy = (-j[1][0] * ex + j[0][0] * ey) / det;
            x -= dx;
            y -= dy;
            if dx.abs() < 1e-14 && dy.abs() < 1e-14 {
                break;
            }
        }
        let ((fx, fy), j) = self.distort_with_jacobian(x, y);
        let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
        let residual = (fx - xd).abs().max((fy - yd).abs());
        if residual < 1e-10 && det > 0.0 && x.is_finite() && y.is_finite() {
            Some((x, y))
        } else {
            None
        }
    }

    /// The largest normalised radius below which the radial part of the distortion keeps
    /// increasing (beyond it the model folds back and a far point can land in the image).
    fn monotonic_radius(&self) -> f64 {
        if !self.has_distortion() {
            return f64::INFINITY;
        }
        let mut last = 0.0;
        let steps = 4000;
        let r_end = 4.0;
        for i in 1..=steps {
            let r = r_end * i as f64 / steps as f64;
            let (xd, _) = self.distort(r, 0.0);
            let (_, yd) = self.distort(0.0, r);
            let (xn, _) = self.distort(-r, 0.0);
            let (_, yn) = self.distort(0.0, -r);
            let m = xd.min(yd).min(-xn).min(-yn);
            if m <= last {
                return r_end * (i - 1) as f64 / steps as f64;
            }
            last = m;
        }
        r_end
    }

    /// Pixel position of a normalised point, with distortion.
    #[inline]
    fn pixel_of(&self, x: f64, y: f64) -> (f64, f64) {
        let (xd, yd) = self.distort(x, y);
        self.to_pixel(xd, yd)
    }

    /// A bound (pixels per squared normalised unit) on the second derivative of the pixel
    /// position along a line of the normalised plane, over `region` within `trust_radius`: the
    /// image of a straight segment of length L there leaves its chord by at most
    /// `curvature * L^2 / 8`. Sampled on a grid with a safety factor of 2.
    fn curvature_bound(&self, region: [f64; 4], trust_radius: f64) -> f64 {
        if !self.has_distortion() || !region.iter().all(|v| v.is_finite()) {
            return 0.0;
        }
        let n = 48;
        let hstep = 1e-3;
        let mut worst: f64 = 0.0;
        for i in 0..=n {
            for j in 0..=n {
                let x = region[0] + (region[1] - region[0]) * i as f64 / n as f64;
                let y = region[2] + (region[3] - region[2]) * j as f64 / n as f64;
                let r = (x * x + y * y).sqrt() + 2.0 * hstep;
                if r >= trust_radius {
                    continue;
                }
                let f = |dx: f64, dy: f64| self.pixel_of(x + dx * hstep, y + dy * hstep);
                let c = f(0.0, 0.0);
                let (xp, xm, yp, ym) = (f(1.0, 0.0), f(-1.0, 0.0), f(0.0, 1.0), f(0.0, -1.0));
                let (pp, pm, mp, mm) = (f(1.0, 1.0), f(1.0, -1.0), f(-1.0, 1.0), f(-1.0, -1.0));
                let h2 = hstep * hstep;
                let mut frob = 0.0;
                for k in 0..2 {
                    let g = |p: (f64, f64)| if k == 0 { p.0 } else { p.1 };
                    let hxx = (g(xp) - 2.0 * g(c) + g(xm)) / h2;
                    let hyy = (g(yp) - 2.0 * g(c) + g(ym)) / h2;
                    let hxy = (g(pp) - g(pm) - g(mp) + g(mm)) / (4.0 * h2);
                    frob += hxx * hxx + hyy * hyy + 2.0 * hxy * hxy;
                }
                worst = worst.max(frob.sqrt());
            }
        }
        2.0 * worst
    }
}

/// The undistorted normalised coordinates of every pixel centre, (H, W, 2) float32 (NaN where
/// the distortion model cannot be inverted).
pub fn pixel_rays(camera: &Camera) -> Array3<f32> {
    let table = ray_table(camera);
    let mut out = Array3::<f32>::zeros((camera.height, camera.width, 2));
    out.as_slice_mut()
        .expect("fresh array is contiguous")
        .par_chunks_mut(2 * camera.width)
        .zip(table.rx.par_chunks(camera.width).zip(table.ry.par_chunks(camera.width)))
        .for_each(|(row, (xs, ys))| {
            for ((o, &x), &y) in row.chunks_exact_mut(2).zip(xs).zip(ys) {
                o[0] = x;
                o[1] = y;
            }
        });
    out
}

type RayKey = [u64; 16];

/// Padding after the ray arrays of a [`RayTable`].
const RAY_PAD: usize = 8;

/// A camera's pixel rays (undistorted normalised points, row-major) with the bounding box
/// of the field of view on the normalised plane and the radius within which distortion is
/// monotonic.
struct RayTable {
    /// x and y of each pixel's ray, row-major, followed by [`RAY_PAD`] NaNs (so that a
    /// vector of lanes starting at any pixel can be loaded).
    rx: Vec<f32>,
    ry: Vec<f32>,
    fov: [f64; 4],
    trust_radius: f64,
    /// The field of view widened by a quarter on each side, where `curvature` holds.
    region: [f64; 4],
    curvature: f64,
}

/// Recently used ray tables: the inversion of the distortion model is the costliest part of
/// a small render, and a rig renders through the same few cameras again and again.
static RAY_CACHE: Mutex<Vec<(RayKey, Arc<RayTable>)>> = Mutex::new(Vec::new());
const RAY_CACHE_SIZE: usize = 12;

fn ray_key(c: &Camera) -> RayKey {
    let mut key = [0u64; 16];
    let values = [c.fx, c.fy, c.cx, c.cy, c.skew];
    for (k, v) in key.iter_mut().zip(values.iter().chain(c.dist.iter())) {
        *k = v.to_bits();
    }
    key[13] = c.height as u64;
    key[14] = c.width as u64;
    key
}

fn ray_table(camera: &Camera) -> Arc<RayTable> {
    let key = ray_key(camera);
    if let Ok(cache) = RAY_CACHE.lock() {
        if let Some((_, table)) = cache.iter().find(|(k, _)| *k == key) {
            return table.clone();
        }
    }
    let (h, w) = (camera.height, camera.width);
    let mut table = vec![[f32::NAN; 2]; h * w];
    table.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
        for (c, out) in row.iter_mut().enumerate() {
            if let Some((x, y)) = camera.undistort_pixel(c as f64, r as f64) {
                *out = [x as f32, y as f32];
            }
        }
    });
    let fov = table
        .par_chunks(4096)
        .map(|chunk| {
            let mut b = [f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY];
            for r in chunk {
                if r[0].is_finite() {
                    b[0] = b[0].min(r[0] as f64);
                    b[1] = b[1].max(r[0] as f64);
                    b[2] = b[2].min(r[1] as f64);
                    b[3] = b[3].max(r[1] as f64);
                }
            }
            b
        })
        .reduce(
            || [f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY],
            |a, b| [a[0].min(b[0]), a[1].max(b[1]), a[2].min(b[2]), a[3].max(b[3])],
        );
    let trust_radius = camera.monotonic_radius();
    let (mx, my) = (0.25 * (fov[1] - fov[0]), 0.25 * (fov[3] - fov[2]));
    let region = [fov[0] - mx, fov[1] + mx, fov[2] - my, fov[3] + my];
    let curvature = camera.curvature_bound(region, trust_radius);
    let mut rx = Vec::with_capacity(h * w + RAY_PAD);
    let mut ry = Vec::with_capacity(h * w + RAY_PAD);
    rx.extend(table.iter().map(|r| r[0]));
    ry.extend(table.iter().map(|r| r[1]));
    rx.resize(h * w + RAY_PAD, f32::NAN);
    ry.resize(h * w + RAY_PAD, f32::NAN);
    let table = Arc::new(RayTable { rx, ry, fov, trust_radius, region, curvature });
    if let Ok(mut cache) = RAY_CACHE.lock() {
        if cache.len() >= RAY_CACHE_SIZE {
            cache.remove(0);
        }
        cache.push((key, table.clone()));
    }
    table
}

/// Options of [`rasterize`].
#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Triangles with a vertex at z below this (mm, camera frame) are culled.
    pub near: f64,
    /// Skip triangles whose front (counter-clockwise as seen from outside) faces away.
    pub cull_backfaces: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options { near: 1.0, cull_backfaces: false }
    }
}

/// The z-buffer: per pixel the camera depth (NaN for background) and triangle index (-1).
#[derive(Clone, Debug)]
pub struct Raster {
    pub depth: Array2<f32>,
    pub triangle: Array2<i32>,
}

/// Per-triangle set-up for the raster pass: its projection on the normalised plane as three
/// edge functions `e(x, y) = a x + b y + c` (positive inside; bit k of `owns` saying whether
/// the triangle owns pixel centres exactly on edge k), 1 / z at its vertices divided by twice
/// its area (so that `sum e_k wz_k` is 1 / z at a point), and its pixel box.
#[derive(Clone, Copy, Debug)]
struct Setup {
    edges: [[f64; 3]; 3],
    wz: [f64; 3],
    bbox: [u16; 4], // c0, c1, r0, r1 inclusive
    id: u32,
    owns: u8,
}

/// One edge from `p` to `q` as coefficients computed in a canonical order of the endpoints,
/// and the sign that turns it into "positive towards `opposite`"'s side.
#[inline]
pub(crate) fn edge(p: [f64; 2], q: [f64; 2]) -> ([f64; 3], f64, bool) {
    let swapped = q[0] < p[0] || (q[0] == p[0] && q[1] < p[1]);
    let (a, b) = if swapped { (q, p) } else { (p, q) };
    let coef = [a[1] - b[1], b[0] - a[0], a[0] * b[1] - a[1] * b[0]];
    // Top-left rule in image coordinates (y down). The canonical edge runs with dx >= 0;
    // its positive side is below a horizontal edge (a top edge of the triangle there) and
    // to the right of an edge going up (a left edge of the triangle there).
    let dy = b[1] - a[1];
    let positive_owns = if dy == 0.0 { true } else { dy < 0.0 };
    (coef, if swapped { -1.0 } else { 1.0 }, positive_owns)
}

/// A vertex seen by the camera: its normalised image point, depth and distorted pixel;
/// `trusted` within the radius where the distortion is monotonic, `regular` also within the
/// region where the table's curvature bound holds.
#[derive(Clone, Copy, Debug)]
struct Projected {
    q: [f64; 2],
    z: f64,
    pix: (f64, f64),
    trusted: bool,
    regular: bool,
}

#[inline(always)]
fn min3(a: f64, b: f64, c: f64) -> f64 {
    min2(min2(a, b), c)
}

#[inline(always)]
fn max3(a: f64, b: f64, c: f64) -> f64 {
    max2(max2(a, b), c)
}

/// What [`triangle_box`] needs of the camera and options, computed once.
struct BoxFrame {
    near: f64,
    cull_backfaces: bool,
    fov: [f64; 4],
    distorted: bool,
    margin: f64,
    curvature: f64,
    last_column: f64,
    last_row: f64,
}

impl BoxFrame {
    fn new(camera: &Camera, options: &Options, table: &RayTable) -> Self {
        BoxFrame {
            near: options.near,
            cull_backfaces: options.cull_backfaces,
            fov: table.fov,
            distorted: camera.has_distortion(),
            margin: if camera.has_distortion() { 0.02 } else { 1e-3 },
            curvature: table.curvature,
            last_column: camera.width as f64 - 1.0,
            last_row: camera.height as f64 - 1.0,
        }
    }
}

/// The pixel box (c0, c1, r0, r1 inclusive) a triangle can cover, or `None` when it has none
/// or is culled (a vertex nearer than `near`, outside the field of view, facing away).
#[inline]
fn triangle_box(vp: &[Projected; 3], camera: &Camera, frame: &BoxFrame) -> Option<[u16; 4]> {
    if !(vp[0].z > frame.near && vp[1].z > frame.near && vp[2].z > frame.near) {
        return None;
    }
    let q: [[f64; 2]; 3] = [vp[0].q, vp[1].q, vp[2].q];
    // Outside the field of view on the normalised plane: nothing to draw.
    let fov = frame.fov;
    if max3(q[0][0], q[1][0], q[2][0]) < fov[0]
        || min3(q[0][0], q[1][0], q[2][0]) > fov[1]
        || max3(q[0][1], q[1][1], q[2][1]) < fov[2]
        || min3(q[0][1], q[1][1], q[2][1]) > fov[3]
    {
        return None;
    }
    if frame.cull_backfaces {
        let p: [[f64; 3]; 3] = vp.map(|v| [v.q[0] * v.z, v.q[1] * v.z, v.z]);
        let e1 = [p[1][0] - p[0][0], p[1][1] - p[0][1], p[1][2] - p[0][2]];
        let e2 = [p[2][0] - p[0][0], p[2][1] - p[0][1], p[2][2] - p[0][2]];
        let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
        if n[0] * p[0][0] + n[1] * p[0][1] + n[2] * p[0][2] >= 0.0 {
            return None;
        }
    }
    // The pixel box. The corners' pixels padded by the most the distortion can bend an edge
    // (curvature L^2 / 8) plus a margin for the float32 rays; where that bound does not hold
    // or is loose, the distorted boundary sampled at most 4 px apart; beyond the radius where
    // the model is monotonic, the whole image.
    let (w1, h1) = (frame.last_column, frame.last_row);
    let pv = [vp[0].pix, vp[1].pix, vp[2].pix];
    let margin = frame.margin;
    let mut pad = f64::INFINITY;
    if !frame.distorted {
        pad = margin;
    } else if vp[0].regular && vp[1].regular && vp[2].regular {
        let l2 = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]);
        let longest = max3(l2(q[0], q[1]), l2(q[1], q[2]), l2(q[2], q[0]));
        pad = margin + frame.curvature * longest / 8.0;
    }
    let (mut u0, mut u1, mut v0, mut v1);
    if pad <= 0.25 {
        u0 = min3(pv[0].0, pv[1].0, pv[2].0) - pad;
        u1 = max3(pv[0].0, pv[1].0, pv[2].0) + pad;
        v0 = min3(pv[0].1, pv[1].1, pv[2].1) - pad;
        v1 = max3(pv[0].1, pv[1].1, pv[2].1) + pad;
    } else if vp[0].trusted && vp[1].trusted && vp[2].trusted {
        u0 = min3(pv[0].0, pv[1].0, pv[2].0);
        u1 = max3(pv[0].0, pv[1].0, pv[2].0);
        v0 = min3(pv[0].1, pv[1].1, pv[2].1);
        v1 = max3(pv[0].1, pv[1].1, pv[2].1);
        for k in 0..3 {
            let (a, b) = (q[k], q[(k + 1) % 3]);
            let (pa, pb) = (pv[k], pv[(k + 1) % 3]);
            let len = ((pb.0 - pa.0).powi(2) + (pb.1 - pa.1).powi(2)).sqrt();
            let n = ((len / 4.0).ceil() as usize).clamp(1, 512);
            for i in 1..n {
                let s = i as f64 / n as f64;
                let (u, v) = camera.pixel_of(a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]));
                u0 = min2(u0, u);
                u1 = max2(u1, u);
                v0 = min2(v0, v);
                v1 = max2(v1, v);
            }
        }
        // Between boundary samples at most 4 px apart a distorted edge leaves its chord by
        // well under 0.01 px for any lens of the rig's kind; the rays are float32 (1e-4 px).
        u0 -= margin;
        v0 -= margin;
        u1 += margin;
        v1 += margin;
    } else {
        u0 = 0.0;
        v0 = 0.0;
        u1 = w1;
        v1 = h1;
    }
    if !(u0.is_finite() && u1.is_finite() && v0.is_finite() && v1.is_finite()) {
        return None;
    }
    let (u0, u1, v0, v1) = (max2(u0, 0.0), min2(u1, w1), max2(v0, 0.0), min2(v1, h1));
    if !(u0 <= u1 && v0 <= v1) {
        return None;
    }
    // The box is within the image by now, so the fast floor and ceil are safe.
    let (c0, c1, r0, r1) = (ceil_fast(u0), floor_fast(u1), ceil_fast(v0), floor_fast(v1));
    if c0 > c1 || r0 > r1 {
        return None;
    }
    Some([c0 as u16, c1 as u16, r0 as u16, r1 as u16])
}

/// The edge functions of a triangle with normalised image points `q` and depths `z`, oriented
/// positive inside (`None` for a degenerate one).
#[inline]
fn triangle_edges(q: [[f64; 2]; 3], z: [f64; 3], bbox: [u16; 4], id: u32) -> Option<Setup> {
    let mut edges = [[0.0; 3]; 3];
    let mut owns = [false; 3];
    let mut signs = [0.0; 3];
    for k in 0..3 {
        // Edge k is opposite vertex k, so its function is vertex k's barycentric numerator.
        let (coef, sign, positive_owns) = edge(q[(k + 1) % 3], q[(k + 2) % 3]);
        edges[k] = coef;
        signs[k] = sign;
        owns[k] = positive_owns;
    }
    let area = signs[0] * (edges[0][0] * q[0][0] + edges[0][1] * q[0][1] + edges[0][2]);
    if area == 0.0 || !area.is_finite() {
        return None;
    }
    // Orient every edge function positive inside.
    let orient = area.signum();
    let mut own_bits = 0u8;
    for k in 0..3 {
        let s = signs[k] * orient;
        edges[k] = [edges[k][0] * s, edges[k][1] * s, edges[k][2] * s];
        if (s > 0.0) == owns[k] {
            own_bits |= 1 << k;
        }
    }
    let inv_area = 1.0 / area.abs();
    Some(Setup { edges, wz: [inv_area / z[0], inv_area / z[1], inv_area / z[2]], bbox, id, owns: own_bits })
}

/// Checks vertices (N, 3) finite and faces (M, 3) within range.
fn check_mesh(vertices: ArrayView2<f64>, faces: ArrayView2<i32>) -> Result<()> {
    if vertices.ncols() != 3 {
        return Err(Error::invalid("vertices", format!("expected shape (N, 3), got {:?}", vertices.shape())));
    }
    if faces.ncols() != 3 {
        return Err(Error::invalid("faces", format!("expected shape (M, 3), got {:?}", faces.shape())));
    }
    let finite = match vertices.as_slice() {
        // A fold without an early exit vectorises; the error path below finds the culprit.
        Some(s) => s.par_chunks(1 << 14).all(|c| c.iter().fold(true, |ok, v| ok & v.is_finite())),
        None => false,
    };
    if !finite {
        require_finite("vertices", vertices.iter())?;
    }
    let n = vertices.nrows() as i64;
    let in_range = match faces.as_slice() {
        Some(s) => s.par_chunks(1 << 14).all(|c| {
            let (lo, hi) = c.iter().fold((i32::MAX, i32::MIN), |(lo, hi), &f| (lo.min(f), hi.max(f)));
            lo >= 0 && (hi as i64) < n
        }),
        None => false,
    };
    if !in_range {
        if let Some(bad) = faces.iter().find(|&&f| (f as i64) < 0 || (f as i64) >= n) {
            return Err(Error::invalid("faces", format!("vertex index {bad} out of range for {n} vertices")));
        }
    }
    Ok(())
}

/// A triangle that may cover pixels: its index and pixel box.
#[derive(Clone, Copy, Debug)]
struct Boxed {
    id: u32,
    bbox: [u16; 4],
}

/// One chunk of consecutive triangles binned by bands of rows: band `b` draws
/// `boxes[start[b]..start[b + 1]]`.
struct Bins {
    boxes: Vec<Boxed>,
    start: Vec<u32>,
}

/// Every vertex in the camera.
fn project_vertices(vertices: &[f64], camera: &Camera, options: &Options, table: &RayTable) -> Vec<Projected> {
    let trust2 = table.trust_radius * table.trust_radius;
    let region = table.region;
    let mut verts = vec![Projected { q: [0.0; 2], z: 0.0, pix: (0.0, 0.0), trusted: false, regular: false }; vertices.len() / 3];
    verts.par_chunks_mut(4096).zip(vertices.par_chunks(3 * 4096)).for_each(|(out, v)| {
        for (o, v) in out.iter_mut().zip(v.chunks_exact(3)) {
            let p = camera.to_camera([v[0], v[1], v[2]]);
            *o = if p[2] > options.near {
                let q = [p[0] / p[2], p[1] / p[2]];
                let trusted = q[0] * q[0] + q[1] * q[1] < trust2;
                let regular = trusted && q[0] >= region[0] && q[0] <= region[1] && q[1] >= region[2] && q[1] <= region[3];
                Projected { q, z: p[2], pix: camera.pixel_of(q[0], q[1]), trusted, regular }
            } else {
                Projected { q: [f64::NAN; 2], z: p[2], pix: (f64::NAN, f64::NAN), trusted: false, regular: false }
            };
        }
    });
    verts
}

/// The pixel boxes of the triangles, in chunks of consecutive indices, binned by bands.
fn bin_triangles(faces: &[i32], verts: &[Projected], camera: &Camera, options: &Options, table: &RayTable) -> Vec<Bins> {
    let bands = camera.height.div_ceil(BAND);
    let frame = BoxFrame::new(camera, options, table);
    faces
        .par_chunks(3 * CHUNK)
        .enumerate()
        .map(|(ci, tris)| {
            let mut found = Vec::with_capacity(tris.len() / 3);
            let mut count = vec![0u32; bands + 1];
            for (k, f) in tris.chunks_exact(3).enumerate() {
                let vp = [verts[f[0] as usize], verts[f[1] as usize], verts[f[2] as usize]];
                if let Some(bbox) = triangle_box(&vp, camera, &frame) {
                    for c in &mut count[bbox[2] as usize / BAND..=bbox[3] as usize / BAND] {
                        *c += 1;
                    }
                    found.push(Boxed { id: (ci * CHUNK + k) as u32, bbox });
                }
            }
            // Counting sort by band, keeping index order within a band.
            let mut start = vec![0u32; bands + 1];
            let mut total = 0;
            for (s, c) in start.iter_mut().zip(&count) {
                *s = total;
                total += c;
            }
            let mut next = start.clone();
            let mut boxes = vec![Boxed { id: 0, bbox: [0; 4] }; total as usize];
            for b in &found {
                for n in &mut next[b.bbox[2] as usize / BAND..=b.bbox[3] as usize / BAND] {
                    boxes[*n as usize] = *b;
                    *n += 1;
                }
            }
            Bins { boxes, start }
        })
        .collect()
}

/// Draws rows `r0..=r1` of a triangle into `keys` (whose first row is image row `row0`):
/// per pixel inside it, `(depth as f32 bits) << 32 | id` if smaller than the key there.
#[inline]
fn draw_scalar(s: &Setup, table: &RayTable, keys: &mut [u64], w: usize, row0: usize, r0: usize, r1: usize) {
    let (c0, c1) = (s.bbox[0] as usize, s.bbox[1] as usize);
    let e = &s.edges;
    let id = s.id as u64;
    let owns = [s.owns & 1 != 0, s.owns & 2 != 0, s.owns & 4 != 0];
    for r in r0..=r1 {
        let (rx, ry) = (&table.rx[r * w + c0..=r * w + c1], &table.ry[r * w + c0..=r * w + c1]);
        let key_row = &mut keys[(r - row0) * w + c0..=(r - row0) * w + c1];
        for ((&x, &y), key) in rx.iter().zip(ry).zip(key_row.iter_mut()) {
            let (x, y) = (x as f64, y as f64);
            let e0 = e[0][0] * x + e[0][1] * y + e[0][2];
            let e1 = e[1][0] * x + e[1][1] * y + e[1][2];
            let e2 = e[2][0] * x + e[2][1] * y + e[2][2];
            // NaN rays (beyond the fold of the model) fail every comparison.
            let inside = (e0 > 0.0 || (e0 == 0.0 && owns[0]))
                & (e1 > 0.0 || (e1 == 0.0 && owns[1]))
                & (e2 > 0.0 || (e2 == 0.0 && owns[2]));
            if inside {
                let z = 1.0 / (e0 * s.wz[0] + e1 * s.wz[1] + e2 * s.wz[2]);
                let k = ((z as f32).to_bits() as u64) << 32 | id;
                if k < *key {
                    *key = k;
                }
            }
        }
    }
}

/// [`draw_scalar`] four pixels at a time, with the same operations in the same order (no
/// FMA), so bitwise the same keys. `O` is the triangle's `owns` bits: an owned edge takes
/// `e >= 0`, another `e > 0` (both false for NaN).
///
/// # Safety
/// AVX2 must be present, and the table's ray arrays padded by at least 3 values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn draw_avx2<const O: u8>(s: &Setup, table: &RayTable, keys: &mut [u64], w: usize, row0: usize, r0: usize, r1: usize) {
    use std::arch::x86_64::*;
    let (c0, c1) = (s.bbox[0] as usize, s.bbox[1] as usize);
    let e = &s.edges;
    let id = s.id as u64;
    let (a0, b0, k0) = (_mm256_set1_pd(e[0][0]), _mm256_set1_pd(e[0][1]), _mm256_set1_pd(e[0][2]));
    let (a1, b1, k1) = (_mm256_set1_pd(e[1][0]), _mm256_set1_pd(e[1][1]), _mm256_set1_pd(e[1][2]));
    let (a2, b2, k2) = (_mm256_set1_pd(e[2][0]), _mm256_set1_pd(e[2][1]), _mm256_set1_pd(e[2][2]));
    let (w0, w1, w2) = (_mm256_set1_pd(s.wz[0]), _mm256_set1_pd(s.wz[1]), _mm256_set1_pd(s.wz[2]));
    let zero = _mm256_setzero_pd();
    let one = _mm256_set1_pd(1.0);
    #[inline(always)]
    unsafe fn test(e: __m256d, zero: __m256d, own: bool) -> __m256d {
        if own {
            _mm256_cmp_pd::<_CMP_GE_OQ>(e, zero)
        } else {
            _mm256_cmp_pd::<_CMP_GT_OQ>(e, zero)
        }
    }
    let (rx, ry) = (table.rx.as_ptr(), table.ry.as_ptr());
    for r in r0..=r1 {
        let base = r * w;
        let krow = (r - row0) * w;
        let mut c = c0;
        while c <= c1 {
            // Lanes past c1 read the padding or the next row and are masked off below.
            let x = _mm256_cvtps_pd(_mm_loadu_ps(rx.add(base + c)));
            let y = _mm256_cvtps_pd(_mm_loadu_ps(ry.add(base + c)));
            let e0 = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(a0, x), _mm256_mul_pd(b0, y)), k0);
            let e1 = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(a1, x), _mm256_mul_pd(b1, y)), k1);
            let e2 = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(a2, x), _mm256_mul_pd(b2, y)), k2);
            let inside = _mm256_and_pd(
                _mm256_and_pd(test(e0, zero, O & 1 != 0), test(e1, zero, O & 2 != 0)),
                test(e2, zero, O & 4 != 0),
            );
            let lanes = (1u32 << (c1 + 1 - c).min(4)) - 1;
            let mut bits = _mm256_movemask_pd(inside) as u32 & lanes;
            if bits != 0 {
                let denom = _mm256_add_pd(
                    _mm256_add_pd(_mm256_mul_pd(e0, w0), _mm256_mul_pd(e1, w1)),
                    _mm256_mul_pd(e2, w2),
                );
                let z = _mm256_cvtpd_ps(_mm256_div_pd(one, denom));
                let mut zs = [0u32; 4];
                _mm_storeu_si128(zs.as_mut_ptr() as *mut __m128i, _mm_castps_si128(z));
                while bits != 0 {
                    let i = bits.trailing_zeros() as usize;
                    bits &= bits - 1;
                    let k = (zs[i] as u64) << 32 | id;
                    let key = keys.get_unchecked_mut(krow + c + i);
                    if k < *key {
                        *key = k;
                    }
                }
            }
            c += 4;
        }
    }
}

/// Draws one triangle's rows `r0..=r1` (within the band starting at `row0`).
#[inline]
#[allow(clippy::too_many_arguments)]
fn draw(s: &Setup, table: &RayTable, keys: &mut [u64], w: usize, row0: usize, r0: usize, r1: usize, avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: AVX2 was detected; the ray arrays carry RAY_PAD values of padding; every
        // key written is at a column within the box, which lies inside the image, and a row
        // of this band.
        unsafe {
            match s.owns {
                0 => draw_avx2::<0>(s, table, keys, w, row0, r0, r1),
                1 => draw_avx2::<1>(s, table, keys, w, row0, r0, r1),
                2 => draw_avx2::<2>(s, table, keys, w, row0, r0, r1),
                3 => draw_avx2::<3>(s, table, keys, w, row0, r0, r1),
                4 => draw_avx2::<4>(s, table, keys, w, row0, r0, r1),
                5 => draw_avx2::<5>(s, table, keys, w, row0, r0, r1),
                6 => draw_avx2::<6>(s, table, keys, w, row0, r0, r1),
                _ => draw_avx2::<7>(s, table, keys, w, row0, r0, r1),
            }
        }
        return;
    }
    let _ = avx2;
    draw_scalar(s, table, keys, w, row0, r0, r1);
}

/// Draws the mesh's triangles: per pixel the nearest surface's camera depth z (NaN where
/// nothing is hit) and the index of its triangle (-1).
///
/// `vertices` (N, 3) in world coordinates (mm), `faces` (M, 3) vertex indices.
pub fn rasterize(vertices: ArrayView2<f64>, faces: ArrayView2<i32>, camera: &Camera, options: &Options) -> Result<Raster> {
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    let avx2 = false;
    rasterize_with(vertices, faces, camera, options, avx2)
}

/// [`rasterize`], drawing four pixels at a time when `avx2` (which must then be present).
fn rasterize_with(vertices: ArrayView2<f64>, faces: ArrayView2<i32>, camera: &Camera, options: &Options, avx2: bool) -> Result<Raster> {
    check_mesh(vertices, faces)?;
    if !(options.near > 0.0 && options.near.is_finite()) {
        return Err(Error::invalid("near", format!("must be > 0, got {}", options.near)));
    }
    if faces.nrows() > i32::MAX as usize {
        return Err(Error::invalid("faces", "more than 2^31 - 1 triangles"));
    }
    let table = ray_table(camera);
    let vertices = vertices.as_standard_layout();
    let faces = faces.as_standard_layout();
    let faces = faces.as_slice().expect("standard layout");
    let verts = project_vertices(vertices.as_slice().expect("standard layout"), camera, options, &table);
    let bins = bin_triangles(faces, &verts, camera, options, &table);
    let (h, w) = (camera.height, camera.width);
    let mut depth = Array2::<f32>::uninit((h, w));
    let mut triangle = Array2::<i32>::uninit((h, w));
    let depth_slice = depth.as_slice_mut().expect("fresh array is contiguous");
    let tri_slice = triangle.as_slice_mut().expect("fresh array is contiguous");
    depth_slice
        .par_chunks_mut(BAND * w)
        .zip(tri_slice.par_chunks_mut(BAND * w))
        .enumerate()
        .for_each_init(Vec::new, |keys, (band, (dbuf, tbuf))| {
            let row0 = band * BAND;
            let rows = dbuf.len() / w;
            keys.clear();
            keys.resize(rows * w, u64::MAX);
            for chunk in &bins {
                let list = &chunk.boxes[chunk.start[band] as usize..chunk.start[band + 1] as usize];
                for b in list {
                    let f = &faces[3 * b.id as usize..3 * b.id as usize + 3];
                    let vp = [verts[f[0] as usize], verts[f[1] as usize], verts[f[2] as usize]];
                    let Some(s) = triangle_edges([vp[0].q, vp[1].q, vp[2].q], [vp[0].z, vp[1].z, vp[2].z], b.bbox, b.id)
                    else {
                        continue;
                    };
                    let r0 = (b.bbox[2] as usize).max(row0);
                    let r1 = (b.bbox[3] as usize).min(row0 + rows - 1);
                    draw(&s, &table, keys, w, row0, r0, r1, avx2);
                }
            }
            for ((d, t), &k) in dbuf.iter_mut().zip(tbuf.iter_mut()).zip(keys.iter()) {
                if k != u64::MAX {
                    d.write(f32::from_bits((k >> 32) as u32));
                    t.write(k as u32 as i32);
                } else {
                    d.write(f32::NAN);
                    t.write(-1);
                }
            }
        });
    // SAFETY: the bands cover the image, and every pixel of a band was written above.
    let (depth, triangle) = unsafe { (depth.assume_init(), triangle.assume_init()) };
    Ok(Raster { depth, triangle })
}

/// Perspective-correct barycentrics of every drawn pixel, (H, W, 3) float32 (NaN for
/// background). `raster` must come from [`rasterize`] with the same mesh and camera.
pub fn barycentrics(
    vertices: ArrayView2<f64>,
    faces: ArrayView2<i32>,
    camera: &Camera,
    raster: &Raster,
) -> Result<Array3<f32>> {
    check_mesh(vertices, faces)?;
    let (h, w) = (camera.height, camera.width);
    if raster.triangle.dim() != (h, w) {
        return Err(Error::invalid("raster", "its size differs from the camera's"));
    }
    let table = ray_table(camera);
    let cam_pts: Vec<[f64; 3]> = vertices
        .axis_iter(Axis(0))
        .into_par_iter()
        .map(|v| camera.to_camera([v[0], v[1], v[2]]))
        .collect();
    let mut out = Array3::<f32>::from_elem((h, w, 3), f32::NAN);
    out.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(r, mut row)| {
        for c in 0..w {
            let id = raster.triangle[[r, c]];
            if id < 0 {
                continue;
            }
            let f = faces.row(id as usize);
            let p = [cam_pts[f[0] as usize], cam_pts[f[1] as usize], cam_pts[f[2] as usize]];
            let b = ray_barycentrics(&p, table.rx[r * w + c] as f64, table.ry[r * w + c] as f64);
            for k in 0..3 {
                row[[c, k]] = b[k] as f32;
            }
        }
    });
    Ok(out)
}

/// Barycentrics of the point where the ray through normalised (x, y) meets the plane of the
/// camera-frame triangle `p`: the 2D barycentrics on the normalised plane weighted by 1/z.
#[inline]
fn ray_barycentrics(p: &[[f64; 3]; 3], x: f64, y: f64) -> [f64; 3] {
    let q = [
        [p[0][0] / p[0][2], p[0][1] / p[0][2]],
        [p[1][0] / p[1][2], p[1][1] / p[1][2]],
        [p[2][0] / p[2][2], p[2][1] / p[2][2]],
    ];
    let area = (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[1][1] - q[0][1]) * (q[2][0] - q[0][0]);
    let b0 = ((q[1][0] - x) * (q[2][1] - y) - (q[1][1] - y) * (q[2][0] - x)) / area;
    let b1 = ((q[2][0] - x) * (q[0][1] - y) - (q[2][1] - y) * (q[0][0] - x)) / area;
    let b2 = 1.0 - b0 - b1;
    let (w0, w1, w2) = (b0 / p[0][2], b1 / p[1][2], b2 / p[2][2]);
    let s = w0 + w1 + w2;
    [w0 / s, w1 / s, w2 / s]
}

/// Interpolates per-vertex values (N, C) at every drawn pixel with the barycentrics
/// (H, W, 3) of [`barycentrics`]: (H, W, C) float32, NaN for background.
pub fn interpolate(
    faces: ArrayView2<i32>,
    triangle: ArrayView2<i32>,
    bary: ArrayView3<f32>,
    values: ArrayView2<f32>,
) -> Result<Array3<f32>> {
    let (h, w) = triangle.dim();
    let ch = values.ncols();
    if bary.dim() != (h, w, 3) {
        return Err(Error::invalid("barycentric", "expected (H, W, 3) matching the triangle image"));
    }
    let n = values.nrows() as i64;
    if let Some(bad) = faces.iter().find(|&&f| (f as i64) < 0 || (f as i64) >= n) {
        return Err(Error::invalid("attributes", format!("has {n} rows but faces index vertex {bad}")));
    }
    let mut out = Array3::<f32>::from_elem((h, w, ch), f32::NAN);
    out.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(r, mut row)| {
        for c in 0..w {
            let id = triangle[[r, c]];
            if id < 0 {
                continue;
            }
            let f = faces.row(id as usize);
            let b = [bary[[r, c, 0]], bary[[r, c, 1]], bary[[r, c, 2]]];
            for k in 0..ch {
                row[[c, k]] = b[0] * values[[f[0] as usize, k]]
                    + b[1] * values[[f[1] as usize, k]]
                    + b[2] * values[[f[2] as usize, k]];
            }
        }
    });
    Ok(out)
}

/// The texture seen at every drawn pixel, (H, W, C) float32 (NaN for background): the same
/// numbers as [`barycentrics`], then [`interpolate`] of `uv` (N, 2), then [`sample_texture`],
/// in one pass without the intermediate images.
pub fn texture_image(
    vertices: ArrayView2<f64>,
    faces: ArrayView2<i32>,
    camera: &Camera,
    raster: &Raster,
    uv: ArrayView2<f32>,
    texture: ArrayView3<f32>,
) -> Result<Array3<f32>> {
    check_mesh(vertices, faces)?;
    let (h, w) = (camera.height, camera.width);
    if raster.triangle.dim() != (h, w) {
        return Err(Error::invalid("raster", "its size differs from the camera's"));
    }
    if uv.ncols() != 2 {
        return Err(Error::invalid("uv", "expected (N, 2)"));
    }
    let n = uv.nrows() as i64;
    if let Some(bad) = faces.iter().find(|&&f| (f as i64) >= n) {
        return Err(Error::invalid("uv", format!("has {n} rows but faces index vertex {bad}")));
    }
    let (th, tw, ch) = texture.dim();
    if th == 0 || tw == 0 || ch == 0 {
        return Err(Error::invalid("texture", "must not be empty"));
    }
    let tex = texture.as_standard_layout();
    let tex = tex.as_slice().expect("standard layout");
    let table = ray_table(camera);
    let cam_pts: Vec<[f64; 3]> = vertices
        .axis_iter(Axis(0))
        .into_par_iter()
        .map(|v| camera.to_camera([v[0], v[1], v[2]]))
        .collect();
    let uvs: Vec<[f32; 2]> = uv.outer_iter().map(|r| [r[0], r[1]]).collect();
    let mut out = Array3::<f32>::from_elem((h, w, ch), f32::NAN);
    let out_slice = out.as_slice_mut().expect("fresh array is contiguous");
    out_slice.par_chunks_mut(w * ch).enumerate().for_each(|(r, row)| {
        for (c, px) in row.chunks_exact_mut(ch).enumerate() {
            let id = raster.triangle[[r, c]];
            if id < 0 {
                continue;
            }
            let f = faces.row(id as usize);
            let (f0, f1, f2) = (f[0] as usize, f[1] as usize, f[2] as usize);
            let p = [cam_pts[f0], cam_pts[f1], cam_pts[f2]];
            let b = ray_barycentrics(&p, table.rx[r * w + c] as f64, table.ry[r * w + c] as f64);
            let b = [b[0] as f32, b[1] as f32, b[2] as f32];
            let u = b[0] * uvs[f0][0] + b[1] * uvs[f1][0] + b[2] * uvs[f2][0];
            let v = b[0] * uvs[f0][1] + b[1] * uvs[f1][1] + b[2] * uvs[f2][1];
            if !(u.is_finite() && v.is_finite()) {
                continue;
            }
            let x = (u * tw as f32 - 0.5).clamp(0.0, (tw - 1) as f32);
            let y = (v * th as f32 - 0.5).clamp(0.0, (th - 1) as f32);
            let (x0, y0) = (x.floor() as usize, y.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(tw - 1), (y0 + 1).min(th - 1));
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            let (t00, t01) = ((y0 * tw + x0) * ch, (y0 * tw + x1) * ch);
            let (t10, t11) = ((y1 * tw + x0) * ch, (y1 * tw + x1) * ch);
            for (k, o) in px.iter_mut().enumerate() {
                let top = tex[t00 + k] * (1.0 - fx) + tex[t01 + k] * fx;
                let bottom = tex[t10 + k] * (1.0 - fx) + tex[t11 + k] * fx;
                *o = top * (1.0 - fy) + bottom * fy;
            }
        }
    });
    Ok(out)
}

/// Samples `texture` (Ht, Wt, C) bilinearly (clamped at the border) at texture coordinates
/// `uv` (H, W, 2): `(x / Wt, y / Ht)` with `(x, y)` continuous image coordinates from the
/// texture's top-left corner (texel centres at half-integers; v grows downwards, so use
/// `1 - v` for OpenGL/trimesh coordinates). NaN uv gives NaN.
pub fn sample_texture(uv: ArrayView3<f32>, texture: ArrayView3<f32>) -> Result<Array3<f32>> {
    let (h, w, two) = uv.dim();
    if two != 2 {
        return Err(Error::invalid("uv", "expected (H, W, 2)"));
    }
    let (th, tw, ch) = texture.dim();
    if th == 0 || tw == 0 || ch == 0 {
        return Err(Error::invalid("texture", "must not be empty"));
    }
    let mut out = Array3::<f32>::from_elem((h, w, ch), f32::NAN);
    out.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(r, mut row)| {
        for c in 0..w {
            let (u, v) = (uv[[r, c, 0]], uv[[r, c, 1]]);
            if !(u.is_finite() && v.is_finite()) {
                continue;
            }
            let x = (u * tw as f32 - 0.5).clamp(0.0, (tw - 1) as f32);
            let y = (v * th as f32 - 0.5).clamp(0.0, (th - 1) as f32);
            let (x0, y0) = (x.floor() as usize, y.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(tw - 1), (y0 + 1).min(th - 1));
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            for k in 0..ch {
                let top = texture[[y0, x0, k]] * (1.0 - fx) + texture[[y0, x1, k]] * fx;
                let bottom = texture[[y1, x0, k]] * (1.0 - fx) + texture[[y1, x1, k]] * fx;
                row[[c, k]] = top * (1.0 - fy) + bottom * fy;
            }
        }
    });
    Ok(out)
}

/// Internals of [`rasterize`] for the profiling harness `examples/profile_render.rs`; not
/// part of the supported API (hidden from the docs, may change with any release).
#[doc(hidden)]
pub mod profiling {
    use ndarray::ArrayView2;

    use super::{bin_triangles, check_mesh, project_vertices, ray_table, Camera, Options, BAND};
    use crate::error::Result;

    /// What the binning pass of [`super::rasterize`] leaves for the raster pass.
    #[derive(Clone, Copy, Debug, PartialEq)]
    pub struct BinStats {
        /// Triangle boxes kept (counted once, in the band of their first row).
        pub boxes: u64,
        /// Box entries over all bands (a box spanning two bands counts twice).
        pub entries: usize,
        /// Rows of boxes the raster pass visits, and pixels it tests.
        pub rows: u64,
        pub tests: u64,
        /// The lens's curvature bound that pads each box (pixels).
        pub curvature: f64,
    }

    /// Bins `faces` as [`super::rasterize`] does and counts the work left to draw them.
    pub fn bin_stats(vertices: ArrayView2<f64>, faces: ArrayView2<i32>, camera: &Camera, options: &Options) -> Result<BinStats> {
        check_mesh(vertices, faces)?;
        let table = ray_table(camera);
        let verts = project_vertices(vertices.as_standard_layout().as_slice().expect("standard layout"), camera, options, &table);
        let bins = bin_triangles(faces.as_standard_layout().as_slice().expect("standard layout"), &verts, camera, options, &table);
        let (mut boxes, mut rows, mut tests) = (0u64, 0u64, 0u64);
        for chunk in &bins {
            for (band, pair) in chunk.start.windows(2).enumerate() {
                for b in &chunk.boxes[pair[0] as usize..pair[1] as usize] {
                    let (r0, r1) = ((b.bbox[2] as usize).max(band * BAND), (b.bbox[3] as usize).min(band * BAND + BAND - 1));
                    boxes += u64::from(b.bbox[2] as usize >= band * BAND);
                    rows += (r1 + 1 - r0) as u64;
                    tests += (r1 + 1 - r0) as u64 * (b.bbox[1] - b.bbox[0] + 1) as u64;
                }
            }
        }
        let entries = bins.iter().map(|c| c.boxes.len()).sum();
        Ok(BinStats { boxes, entries, rows, tests, curvature: table.curvature })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    fn camera(dist: &[f64]) -> Camera {
        Camera::new(
            [[500.0, 0.0, 80.0], [0.0, 510.0, 60.0], [0.0, 0.0, 1.0]],
            dist,
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            [0.0, 0.0, 0.0],
            (120, 160),
        )
        .unwrap()
    }

    #[test]
    fn undistort_inverts_distort() {
        let cam = camera(&[-0.2, 0.05, 0.001, -0.002, 0.01]);
        for &(x, y) in &[(0.0, 0.0), (0.1, -0.05), (-0.15, 0.12)] {
            let (xd, yd) = cam.distort(x, y);
            let (u, v) = cam.to_pixel(xd, yd);
            let (xu, yu) = cam.undistort_pixel(u, v).unwrap();
            assert!((xu - x).abs() < 1e-12 && (yu - y).abs() < 1e-12);
        }
    }

    #[test]
    fn plane_depth_is_exact() {
        // A fronto-parallel square at z = 400 covering the whole view.
        let v = array![[-500.0, -500.0, 400.0], [500.0, -500.0, 400.0], [500.0, 500.0, 400.0], [-500.0, 500.0, 400.0]];
        let f = array![[0, 1, 2], [0, 2, 3]];
        let r = rasterize(v.view(), f.view(), &camera(&[-0.1, 0.01, 0.0, 0.0]), &Options::default()).unwrap();
        assert!(r.depth.iter().all(|&d| (d - 400.0).abs() < 1e-3));
        assert!(r.triangle.iter().all(|&t| t == 0 || t == 1));
    }

    #[test]
    fn shared_edges_are_drawn_once() {
        // A fan of triangles around a centre in one plane: every pixel inside is drawn by
        // exactly one triangle, so rendering each alone and counting gives no overlaps.
        let cam = camera(&[]);
        let n = 7;
        let mut v = vec![[0.0, 0.0, 300.0]];
        for i in 0..n {
            let a = i as f64 * std::f64::consts::TAU / n as f64;
            v.push([60.0 * a.cos(), 60.0 * a.sin(), 300.0]);
        }
        let verts = Array2::from_shape_vec((n + 1, 3), v.concat()).unwrap();
        let mut counts = Array2::<i32>::zeros((120, 160));
        let mut all = Vec::new();
        for i in 0..n {
            let tri = [0, (i + 1) as i32, ((i + 1) % n + 1) as i32];
            all.extend_from_slice(&tri);
            let f = Array2::from_shape_vec((1, 3), tri.to_vec()).unwrap();
            let r = rasterize(verts.view(), f.view(), &cam, &Options::default()).unwrap();
            counts += &r.triangle.mapv(|t| i32::from(t >= 0));
        }
        assert!(counts.iter().all(|&c| c <= 1));
        let f = Array2::from_shape_vec((n, 3), all).unwrap();
        let r = rasterize(verts.view(), f.view(), &cam, &Options::default()).unwrap();
        let drawn = r.triangle.iter().filter(|&&t| t >= 0).count() as i32;
        assert_eq!(drawn, counts.sum());
    }

    #[test]
    fn nearer_triangle_wins_and_ties_go_to_lower_index() {
        let cam = camera(&[]);
        let v = array![
            [-100.0, -100.0, 500.0], [100.0, -100.0, 500.0], [0.0, 100.0, 500.0],
            [-100.0, -100.0, 400.0], [100.0, -100.0, 400.0], [0.0, 100.0, 400.0]
        ];
        let f = array![[0, 1, 2], [3, 4, 5], [0, 1, 2]];
        let r = rasterize(v.view(), f.view(), &cam, &Options::default()).unwrap();
        assert_eq!(r.triangle[[60, 80]], 1);
        let f = array![[2, 1, 0], [0, 1, 2]];
        let r = rasterize(v.view(), f.view(), &cam, &Options::default()).unwrap();
        assert_eq!(r.triangle[[60, 80]], 0);
    }

    #[test]
    fn vector_and_scalar_drawing_agree_bitwise() {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // A curved, folded grid seen through a strong lens, with ties and shared edges.
            let n = 40;
            let mut v = Vec::new();
            for i in 0..n {
                for j in 0..n {
                    let (x, y) = (-90.0 + 180.0 * j as f64 / (n - 1) as f64, -70.0 + 140.0 * i as f64 / (n - 1) as f64);
                    v.extend_from_slice(&[x, y, 300.0 + 30.0 * (x / 40.0).sin() * (y / 30.0).cos()]);
                }
            }
            let mut f = Vec::new();
            for i in 0..n - 1 {
                for j in 0..n - 1 {
                    let a = (i * n + j) as i32;
                    let n = n as i32;
                    f.extend_from_slice(&[a, a + n, a + 1, a + 1, a + n, a + n + 1, a + n + 1, a, a + 1]);
                }
            }
            let verts = Array2::from_shape_vec((n * n, 3), v).unwrap();
            let faces = Array2::from_shape_vec((f.len() / 3, 3), f).unwrap();
            for dist in [&[][..], &[-0.2, 0.05, 0.001, -0.002, 0.01][..]] {
                let cam = camera(dist);
                let a = rasterize_with(verts.view(), faces.view(), &cam, &Options::default(), true).unwrap();
                let b = rasterize_with(verts.view(), faces.view(), &cam, &Options::default(), false).unwrap();
                assert!(a.triangle.iter().filter(|&&t| t >= 0).count() > 5000);
                assert_eq!(a.triangle, b.triangle);
                assert!(a.depth.iter().zip(b.depth.iter()).all(|(x, y)| x.to_bits() == y.to_bits()));
            }
        }
    }

    #[test]
    fn bad_input_is_refused() {
        let cam = camera(&[]);
        let v = array![[0.0, 0.0, 1.0]];
        let f = array![[0, 0, 1]];
        assert!(rasterize(v.view(), f.view(), &cam, &Options::default()).is_err());
        assert!(Camera::new([[0.0; 3]; 3], &[], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [0.0; 3], (4, 4)).is_err());
    }
}
