//! Texture maps from calibrated colour cameras (paper §2.2).
//!
//! For every pixel of a map with a fused displacement `D`, the surface point is
//! `x = c + D v` (v the pixel's unit ray). Each colour camera projects `x` through its
//! calibration with OpenCV's pinhole and lens-distortion model (`x_cam = R x + t`, radial
//! k1 k2 k3 [k4 k5 k6 rational], tangential p1 p2) and samples its image bilinearly in linear
//! RGB (the images are 8-bit sRGB). A camera contributes only where it sees the point: the
//! fused surface is z-buffered into the camera at the camera's own resolution and a point is
//! visible when its depth is within a tolerance of the nearest surface there and it faces the
//! camera. Its blending weight falls off smoothly with the view angle and with the distance,
//! in map pixels, to the edge of the region the camera covers, so that the weight-normalised
//! blend of several cameras shows no seam.

use std::sync::atomic::{AtomicU32, Ordering};

use ndarray::{s, Array2, Array3, Array4, ArrayView2, ArrayView3, ArrayView4, ArrayViewMut2, ArrayViewMut3, ArrayViewMut4, Axis};
use rayon::prelude::*;

use crate::ellipsoid::{Ellipsoid, Grid};
use crate::error::{require_finite, Error, Result};

/// Numbers in a packed camera: K row-major (9), distortion k1 k2 p1 p2 k3 k4 k5 k6 (8),
/// R row-major (9), t (3).
pub const CAMERA_PACKED_LEN: usize = 29;

/// A calibrated pinhole camera in OpenCV's convention: `x_cam = R x + t` (mm), pixel
/// `(u, v) = K (distorted normalised point)`, pixel centres at integers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub k: [[f64; 3]; 3],
    /// k1, k2, p1, p2, k3, k4, k5, k6 (OpenCV's order; zeros for unused terms).
    pub dist: [f64; 8],
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
    pub width: usize,
    pub height: usize,
}

/// A projected point: pixel position and depth (z in the camera frame, mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    pub u: f64,
    pub v: f64,
    pub z: f64,
}

impl Camera {
    /// Builds a camera, checking that every number is finite, the focal lengths positive,
    /// K's last row (0, 0, 1), R a rotation and the image size non-empty.
    pub fn new(
        k: [[f64; 3]; 3],
        dist: [f64; 8],
        r: [[f64; 3]; 3],
        t: [f64; 3],
        width: usize,
        height: usize,
    ) -> Result<Self> {
        require_finite("K", k.iter().flatten())?;
        require_finite("dist", dist.iter())?;
        require_finite("R", r.iter().flatten())?;
        require_finite("t", t.iter())?;
        if k[0][0] <= 0.0 || k[1][1] <= 0.0 || k[1][0] != 0.0 || k[2] != [0.0, 0.0, 1.0] {
            return Err(Error::invalid(
                "K",
                format!("expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {k:?}"),
            ));
        }
        crate::render::require_rotation("R", &r)?;
        if width == 0 || height == 0 {
            return Err(Error::invalid("size", format!("image size must be positive, got ({width}, {height})")));
        }
        Ok(Camera { k, dist, r, t, width, height })
    }

    /// From the 29 packed numbers (see [`CAMERA_PACKED_LEN`]) and the image size.
    pub fn from_packed(packed: &[f64], width: usize, height: usize) -> Result<Self> {
        if packed.len() != CAMERA_PACKED_LEN {
            return Err(Error::invalid(
                "camera",
                format!("expected {CAMERA_PACKED_LEN} numbers (K 9, dist 8, R 9, t 3), got {}", packed.len()),
            ));
        }
        let m = |o: usize| [[packed[o], packed[o + 1], packed[o + 2]], [packed[o + 3], packed[o + 4], packed[o + 5]], [
            packed[o + 6],
            packed[o + 7],
            packed[o + 8],
        ]];
        let mut dist = [0.0; 8];
        dist.copy_from_slice(&packed[9..17]);
        Camera::new(m(0), dist, m(17), [packed[26], packed[27], packed[28]], width, height)
    }

    /// The camera centre in world (rig) coordinates, `-R^T t`.
    pub fn centre(&self) -> [f64; 3] {
        let (r, t) = (&self.r, &self.t);
        [
            -(r[0][0] * t[0] + r[1][0] * t[1] + r[2][0] * t[2]),
            -(r[0][1] * t[0] + r[1][1] * t[1] + r[2][1] * t[2]),
            -(r[0][2] * t[0] + r[1][2] * t[1] + r[2][2] * t[2]),
        ]
    }

    /// Projects a world point as `cv2.projectPoints` does; `None` behind the camera.
    #[inline]
    pub fn project(&self, p: [f64; 3]) -> Option<Projection> {
        let r = &self.r;
        let xc = r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + self.t[0];
        let yc = r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + self.t[1];
        let zc = r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + self.t[2];
        if zc <= 1e-9 {
            return None;
        }
        let (x, y) = (xc / zc, yc / zc);
        let [k1, k2, p1, p2, k3, k4, k5, k6] = self.dist;
        let r2 = x * x + y * y;
        let r4 = r2 * r2;
        let r6 = r4 * r2;
        let radial = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6);
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let k = &self.k;
        Some(Projection { u: k[0][0] * xd + k[0][1] * yd + k[0][2], v: k[1][1] * yd + k[1][2], z: zc })
    }
}

/// How visibility is decided and how weights fall off.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TextureSettings {
    /// A point is visible when its depth exceeds the z-buffer's by at most this (mm).
    pub depth_tolerance: f64,
    /// Points seen at a cosine of the view angle at or below this contribute nothing; the
    /// angular weight rises as `((cos - min_cos) / (1 - min_cos))^2` above it.
    pub min_cos: f64,
    /// The weight rises smoothly (smoothstep) from the edge of a camera's coverage over this
    /// many map pixels.
    pub edge_ramp: f64,
    /// View-dependent shading taken out of every sample: it is divided by
    /// `1 - shading (1 - cos)` (0: none; lights by the cameras make a surface seen at a
    /// grazing angle darker in that camera than in one facing it).
    pub shading: f64,
}

impl Default for TextureSettings {
    fn default() -> Self {
        TextureSettings { depth_tolerance: 3.0, min_cos: 0.15, edge_ramp: 16.0, shading: 0.0 }
    }
}

impl TextureSettings {
    /// Checks the ranges: tolerance > 0, min_cos in [0, 1), edge_ramp >= 0, shading in [0, 1).
    pub fn validated(self) -> Result<Self> {
        require_finite("settings", [self.depth_tolerance, self.min_cos, self.edge_ramp, self.shading].iter())?;
        if !(0.0..1.0).contains(&self.shading) {
            return Err(Error::invalid("shading", format!("must be in [0, 1), got {}", self.shading)));
        }
        if self.depth_tolerance <= 0.0 {
            return Err(Error::invalid("depth_tolerance", format!("must be > 0 mm, got {}", self.depth_tolerance)));
        }
        if !(0.0..1.0).contains(&self.min_cos) {
            return Err(Error::invalid("min_cos", format!("must be in [0, 1), got {}", self.min_cos)));
        }
        if self.edge_ramp < 0.0 {
            return Err(Error::invalid("edge_ramp", format!("must be >= 0 map pixels, got {}", self.edge_ramp)));
        }
        Ok(self)
    }
}

/// The surface of a displacement map, row-major over its pixels: points `c + D v` in mm
/// (NaN where there is no displacement), outward unit normals, and which pixels have both.
pub struct Surface {
    pub height: usize,
    pub width: usize,
    pub points: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub valid: Vec<bool>,
}

#[inline]
fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Points `c + D v` and outward normals of a displacement map. Normals come from central
/// differences along rows and columns (one-sided at holes and borders); a pixel with no
/// neighbour along either axis has none and is not valid.
pub fn surface(ellipsoid: &Ellipsoid, grid: &Grid, displacement: ArrayView2<f32>) -> Result<Surface> {
    let (h, w) = displacement.dim();
    if (h, w) != (grid.height, grid.width) {
        return Err(Error::invalid(
            "displacement",
            format!("shape ({h}, {w}) does not match the map shape ({}, {})", grid.height, grid.width),
        ));
    }
    // Each ray is the ellipsoid's direction(lon, lat); with the trigonometry of every column
    // and row computed once.
    let cols: Vec<(f64, f64)> = (0..w).map(|x| grid.lon(x as f64).sin_cos()).collect();
    let (c, ax, r) = (ellipsoid.centre, ellipsoid.axes, ellipsoid.radii);
    let mut points = vec![[f32::NAN; 3]; h * w];
    points.par_chunks_mut(w.max(1)).zip(displacement.axis_iter(Axis(0)).into_par_iter()).enumerate().for_each(
        |(y, (row, drow))| {
            let (sp, cp) = grid.lat(y as f64).sin_cos();
            // The ray of column x is a cp sin(lon) + b sp + c' cp cos(lon) over the world axes.
            let a = [r[0] * cp * ax[0][0], r[0] * cp * ax[0][1], r[0] * cp * ax[0][2]];
            let b = [r[1] * sp * ax[1][0], r[1] * sp * ax[1][1], r[1] * sp * ax[1][2]];
            let e = [r[2] * cp * ax[2][0], r[2] * cp * ax[2][1], r[2] * cp * ax[2][2]];
            for ((out, &d), &(sl, cl)) in row.iter_mut().zip(drow.iter()).zip(&cols) {
                if !(d.is_finite() && d > 0.0) {
                    continue;
                }
                let v = [a[0] * sl + b[0] + e[0] * cl, a[1] * sl + b[1] + e[1] * cl, a[2] * sl + b[2] + e[2] * cl];
                let s = d as f64 / (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                *out = [(c[0] + s * v[0]) as f32, (c[1] + s * v[1]) as f32, (c[2] + s * v[2]) as f32];
            }
        },
    );
    let mut normals = vec![[0.0f32; 3]; h * w];
    let mut valid = vec![false; h * w];
    {
        let pts = &points;
        let has = |i: usize| pts[i][0].is_finite();
        normals.par_chunks_mut(w.max(1)).zip(valid.par_chunks_mut(w.max(1))).enumerate().for_each(|(y, (nrow, vrow))| {
            for x in 0..w {
                let i = y * w + x;
                if !has(i) {
                    continue;
                }
                let l = if x > 0 && has(i - 1) { i - 1 } else { i };
                let rr = if x + 1 < w && has(i + 1) { i + 1 } else { i };
                let u = if y > 0 && has(i - w) { i - w } else { i };
                let dn = if y + 1 < h && has(i + w) { i + w } else { i };
                if l == rr || u == dn {
                    continue;
                }
                let tx = sub(pts[rr], pts[l]);
                let ty = sub(pts[dn], pts[u]);
                // Columns run towards the face's left and rows downwards: ty x tx points out.
                let n = [ty[1] * tx[2] - ty[2] * tx[1], ty[2] * tx[0] - ty[0] * tx[2], ty[0] * tx[1] - ty[1] * tx[0]];
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if len > 0.0 && len.is_finite() {
                    nrow[x] = [n[0] / len, n[1] / len, n[2] / len];
                    vrow[x] = true;
                }
            }
        });
    }
    Ok(Surface { height: h, width: w, points, normals, valid })
}

/// 8-bit sRGB to linear RGB (IEC 61966-2-1).
pub fn srgb_to_linear(value: u8) -> f32 {
    let c = value as f64 / 255.0;
    let l = if c <= 0.04045 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) };
    l as f32
}

fn srgb_table() -> [f32; 256] {
    let mut t = [0.0; 256];
    for (i, v) in t.iter_mut().enumerate() {
        *v = srgb_to_linear(i as u8);
    }
    t
}

const EMPTY: u32 = u32::MAX;

/// Every surface point projected into `camera`: (u, v, z), z NaN where there is none.
pub fn project_surface(surface: &Surface, camera: &Camera) -> Vec<[f32; 3]> {
    let mut out = vec![[f32::NAN; 3]; surface.points.len()];
    out.par_chunks_mut(surface.width.max(1)).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let p = surface.points[y * surface.width + x];
            if !p[0].is_finite() {
                continue;
            }
            if let Some(q) = camera.project([p[0] as f64, p[1] as f64, p[2] as f64]) {
                *o = [q.u as f32, q.v as f32, q.z as f32];
            }
        }
    });
    out
}

/// The map rows (or columns) that the z-buffer's mesh uses: every `stride`-th, and the last.
fn lattice(n: usize, stride: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).step_by(stride.max(1)).collect();
    if n > 0 && v.last() != Some(&(n - 1)) {
        v.push(n - 1);
    }
    v
}

/// A window of a camera's image: columns `x0..x0 + width`, rows `y0..y0 + height`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Window {
    x0: usize,
    y0: usize,
    width: usize,
    height: usize,
}

impl Window {
    /// The pixels of a `cw` x `ch` image that the projected points can touch (with their
    /// bilinear neighbours); `None` if no point lands in the image.
    fn of(projected: &[[f32; 3]], cw: usize, ch: usize) -> Option<Window> {
        let (umin, umax, vmin, vmax) = projected
            .par_chunks(4096)
            .map(|chunk| {
                let mut b = (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY);
                for p in chunk {
                    if p[2].is_finite() {
                        b = (b.0.min(p[0]), b.1.max(p[0]), b.2.min(p[1]), b.3.max(p[1]));
                    }
                }
                b
            })
            .reduce(
                || (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY),
                |a, b| (a.0.min(b.0), a.1.max(b.1), a.2.min(b.2), a.3.max(b.3)),
            );
        let (cwf, chf) = (cw as f32 - 1.0, ch as f32 - 1.0);
        if !(umin <= cwf && umax >= 0.0 && vmin <= chf && vmax >= 0.0) {
            return None;
        }
        // A sampled point's top-left neighbour is at most (cw - 2, ch - 2).
        let x0 = (umin.max(0.0).floor() as usize).min(cw - 2);
        let x1 = (umax.min(cwf).ceil() as usize + 1).min(cw - 1);
        let y0 = (vmin.max(0.0).floor() as usize).min(ch - 2);
        let y1 = (vmax.min(chf).ceil() as usize + 1).min(ch - 1);
        Some(Window { x0, y0, width: x1 - x0 + 1, height: y1 - y0 + 1 })
    }

    fn full(cw: usize, ch: usize) -> Window {
        Window { x0: 0, y0: 0, width: cw, height: ch }
    }
}

/// The depth of the nearest surface at each camera pixel, row-major (height x width),
/// `f32::INFINITY` where nothing lands. The mesh is the map's grid taken every `stride`
/// pixels (two triangles per quad of valid corners), rasterised at the pixel centres with
/// depth interpolated linearly in the image. Triangles whose image bounding box exceeds
/// `max_extent` pixels on a side are left out (a sliver from a point near the camera plane,
/// never a face patch); this bounds the work whatever the input.
pub fn zbuffer(camera: &Camera, projected: &[[f32; 3]], height: usize, width: usize, stride: usize, max_extent: f64) -> Vec<f32> {
    let window = Window::full(camera.width, camera.height);
    zbuffer_window(window, projected, None, height, width, stride, max_extent)
}

/// [`zbuffer`] into a window of the image; with `facing` (the cosine of the view angle of
/// each map pixel) only triangles with a corner facing the camera are drawn.
fn zbuffer_window(
    window: Window,
    projected: &[[f32; 3]],
    facing: Option<&[f32]>,
    height: usize,
    width: usize,
    stride: usize,
    max_extent: f64,
) -> Vec<f32> {
    let depth: Vec<AtomicU32> = (0..window.width * window.height).map(|_| AtomicU32::new(EMPTY)).collect();
    let ys = lattice(height, stride);
    let xs = lattice(width, stride);
    let (ox, oy) = (window.x0 as f64, window.y0 as f64);
    let vertex = |y: usize, x: usize| -> Option<[f64; 3]> {
        let p = projected[y * width + x];
        p[2].is_finite().then(|| [p[0] as f64 - ox, p[1] as f64 - oy, p[2] as f64])
    };
    let faces = |y: usize, x: usize| facing.is_none_or(|f| f[y * width + x] > 0.0);
    ys.par_windows(2).for_each(|yy| {
        for xx in xs.windows(2) {
            let (a, b, c, d) = (vertex(yy[0], xx[0]), vertex(yy[0], xx[1]), vertex(yy[1], xx[0]), vertex(yy[1], xx[1]));
            let (fa, fb, fc, fd) = (faces(yy[0], xx[0]), faces(yy[0], xx[1]), faces(yy[1], xx[0]), faces(yy[1], xx[1]));
            for (tri, front) in [([a, b, c], fa || fb || fc), ([c, b, d], fc || fb || fd)] {
                if let ([Some(p0), Some(p1), Some(p2)], true) = (tri, front) {
                    raster_triangle(&depth, window.width, window.height, p0, p1, p2, max_extent);
                }
            }
        }
    });
    depth
        .into_iter()
        .map(|a| {
            let bits = a.into_inner();
            if bits == EMPTY {
                f32::INFINITY
            } else {
                f32::from_bits(bits)
            }
        })
        .collect()
}

#[inline]
fn raster_triangle(depth: &[AtomicU32], cw: usize, ch: usize, p0: [f64; 3], p1: [f64; 3], p2: [f64; 3], max_extent: f64) {
    let umin = p0[0].min(p1[0]).min(p2[0]);
    let umax = p0[0].max(p1[0]).max(p2[0]);
    let vmin = p0[1].min(p1[1]).min(p2[1]);
    let vmax = p0[1].max(p1[1]).max(p2[1]);
    if umax - umin > max_extent || vmax - vmin > max_extent {
        return;
    }
    let u0 = umin.ceil().max(0.0);
    let u1 = umax.floor().min(cw as f64 - 1.0);
    let v0 = vmin.ceil().max(0.0);
    let v1 = vmax.floor().min(ch as f64 - 1.0);
    if u0 > u1 || v0 > v1 {
        return;
    }
    let area = (p1[0] - p0[0]) * (p2[1] - p0[1]) - (p1[1] - p0[1]) * (p2[0] - p0[0]);
    if area.abs() < 1e-12 {
        return;
    }
    let inv = 1.0 / area;
    // Barycentric weights are affine in (u, v): w_i = a_i u + b_i v + c_i.
    let a0 = (p1[1] - p2[1]) * inv;
    let b0 = (p2[0] - p1[0]) * inv;
    let c0 = (p1[0] * p2[1] - p1[1] * p2[0]) * inv;
    let a1 = (p2[1] - p0[1]) * inv;
    let b1 = (p0[0] - p2[0]) * inv;
    let c1 = (p2[0] * p0[1] - p2[1] * p0[0]) * inv;
    // Depth is affine too.
    let (dz1, dz2) = (p1[2] - p0[2], p2[2] - p0[2]);
    // Inclusive edges with a little slack so that no pixel centre on a shared edge is lost.
    let eps = -1e-9;
    for v in v0 as usize..=v1 as usize {
        let pv = v as f64;
        let row = v * cw;
        for u in u0 as usize..=u1 as usize {
            let pu = u as f64;
            let w0 = a0 * pu + b0 * pv + c0;
            let w1 = a1 * pu + b1 * pv + c1;
            let w2 = 1.0 - w0 - w1;
            if w0 < eps || w1 < eps || w2 < eps {
                continue;
            }
            let z = (p0[2] + w1 * dz1 + w2 * dz2) as f32;
            if z > 0.0 {
                let bits = z.to_bits();
                let cell = &depth[row + u];
                if bits < cell.load(Ordering::Relaxed) {
                    cell.fetch_min(bits, Ordering::Relaxed);
                }
            }
        }
    }
}

/// Exact Euclidean distance, in pixels, from each `true` pixel to the nearest `false` pixel
/// (0 on `false` pixels; infinity everywhere when there is none). Outside the array counts
/// as `true`. Felzenszwalb and Huttenlocher's separable lower-envelope transform, rows in
/// parallel then columns in parallel.
pub fn distance_to_false(mask: ArrayView2<bool>) -> Array2<f32> {
    let (h, w) = mask.dim();
    let flat: Vec<bool> = mask.iter().copied().collect();
    Array2::from_shape_vec((h, w), distance_transform(&flat, h, w)).expect("shape matches")
}

#[derive(Default)]
struct Envelope {
    f: Vec<f64>,
    d: Vec<f64>,
    v: Vec<usize>,
    z: Vec<f64>,
}

impl Envelope {
    /// d[p] = min over q of (p - q)^2 + f[q], for f already filled (infinities allowed).
    fn run(&mut self) {
        let n = self.f.len();
        self.d.clear();
        self.v.clear();
        self.z.clear();
        let f = &self.f;
        for q in 0..n {
            if !f[q].is_finite() {
                continue;
            }
            loop {
                match self.v.last() {
                    None => {
                        self.v.push(q);
                        break;
                    }
                    Some(&p) => {
                        let (qf, pf) = (q as f64, p as f64);
                        let s = ((f[q] + qf * qf) - (f[p] + pf * pf)) / (2.0 * (qf - pf));
                        if !self.z.is_empty() && s <= self.z[self.z.len() - 1] {
                            self.v.pop();
                            self.z.pop();
                        } else {
                            self.v.push(q);
                            self.z.push(s);
                            break;
                        }
                    }
                }
            }
        }
        if self.v.is_empty() {
            self.d.resize(n, f64::INFINITY);
            return;
        }
        // z[i] is where parabola v[i + 1] takes over from v[i].
        let mut k = 0;
        for p in 0..n {
            while k < self.z.len() && self.z[k] < p as f64 {
                k += 1;
            }
            let q = self.v[k];
            let diff = p as f64 - q as f64;
            self.d.push(diff * diff + f[q]);
        }
    }
}

fn distance_transform(mask: &[bool], h: usize, w: usize) -> Vec<f32> {
    if w == 0 || h == 0 {
        return vec![];
    }
    // Down the columns the nearest `false` pixel is found by a sweep each way, a band of
    // columns per task and row by row, so that memory is read in order.
    const NONE: u32 = u32::MAX;
    let band = 64;
    let mut g = vec![f64::INFINITY; h * w];
    let bands: Vec<Vec<f64>> = (0..w.div_ceil(band))
        .into_par_iter()
        .map(|b| {
            let (x0, x1) = (b * band, ((b + 1) * band).min(w));
            let n = x1 - x0;
            let mut last = vec![NONE; n];
            let mut col = vec![f64::INFINITY; h * n];
            for y in 0..h {
                let m = &mask[y * w + x0..y * w + x1];
                for (j, (&m, l)) in m.iter().zip(last.iter_mut()).enumerate() {
                    if !m {
                        *l = y as u32;
                    }
                    if *l != NONE {
                        let d = (y - *l as usize) as f64;
                        col[y * n + j] = d * d;
                    }
                }
            }
            last.fill(NONE);
            for y in (0..h).rev() {
                let m = &mask[y * w + x0..y * w + x1];
                for (j, (&m, l)) in m.iter().zip(last.iter_mut()).enumerate() {
                    if !m {
                        *l = y as u32;
                    }
                    if *l != NONE {
                        let d = (*l as usize - y) as f64;
                        let c = &mut col[y * n + j];
                        if d * d < *c {
                            *c = d * d;
                        }
                    }
                }
            }
            col
        })
        .collect();
    for (b, col) in bands.iter().enumerate() {
        let (x0, x1) = (b * band, ((b + 1) * band).min(w));
        let n = x1 - x0;
        for y in 0..h {
            g[y * w + x0..y * w + x1].copy_from_slice(&col[y * n..(y + 1) * n]);
        }
    }
    // Then the lower envelope along each (contiguous) row.
    let mut out = vec![0.0f32; h * w];
    out.par_chunks_mut(w).zip(g.par_chunks(w)).for_each_init(Envelope::default, |env, (row, grow)| {
        env.f.clear();
        env.f.extend_from_slice(grow);
        env.run();
        for (o, &d) in row.iter_mut().zip(&env.d) {
            *o = d.sqrt() as f32;
        }
    });
    out
}

/// A box of a map: first row, first column, rows, columns.
type Crop = (usize, usize, usize, usize);

/// The bounding box of the `true` pixels of an (h, w) mask grown by one pixel (within the
/// map), or `None` if nothing is `true`. Pixels outside it are `false`, so no nearest
/// `false` pixel of a pixel inside lies further out than its border.
fn true_box(mask: &[bool], h: usize, w: usize) -> Option<Crop> {
    let rows: Vec<Option<(usize, usize)>> = mask
        .par_chunks(w.max(1))
        .map(|row| {
            let first = row.iter().position(|&m| m)?;
            let last = row.iter().rposition(|&m| m)?;
            Some((first, last))
        })
        .collect();
    let y0 = rows.iter().position(|r| r.is_some())?;
    let y1 = rows.iter().rposition(|r| r.is_some())?;
    let x0 = rows.iter().flatten().map(|r| r.0).min()?;
    let x1 = rows.iter().flatten().map(|r| r.1).max()?;
    let (y0, x0) = (y0.saturating_sub(1), x0.saturating_sub(1));
    let (y1, x1) = ((y1 + 1).min(h - 1), (x1 + 1).min(w - 1));
    Some((y0, x0, y1 - y0 + 1, x1 - x0 + 1))
}

/// Rows per parallel task of [`capped_distance2`].
const CAPPED_ROWS: usize = 32;

/// The squared Euclidean distance from each pixel of the box `crop` of an (h, w) mask to
/// the nearest `false` pixel, exact where it is below `cap^2` and `cap^2` otherwise
/// (outside the map counts as `true`). Row-major over the box.
///
/// Truncated, the exact transform needs only the pixels within `cap` of each: a column's
/// distance to its nearest `false` pixel is counted down each way and capped at `cap`;
/// then each pixel takes the least of `dx^2 + g(x + dx)^2` over `|dx| <= cap`. Where the
/// true distance d is below `cap` both steps find it (its nearest `false` pixel lies within
/// `cap` along each axis); elsewhere every term is at least `cap^2`. In f32, exact: the
/// values are integers far below 2^24. All of it runs along rows, which vectorises.
fn capped_distance2(mask: &[bool], w: usize, crop: Crop, cap: usize) -> Vec<f32> {
    let (y0, x0, bh, bw) = crop;
    let capf = cap as f32;
    let cap2 = capf * capf;
    let at = |y: usize| &mask[(y0 + y) * w + x0..(y0 + y) * w + x0 + bw];
    // Vertical distances (capped), then squared, padded by `cap` columns of `cap^2` on
    // each side for the horizontal step.
    let stride = bw + 2 * cap;
    let mut g2 = vec![cap2; bh * stride];
    g2.par_chunks_mut(CAPPED_ROWS * stride).enumerate().for_each(|(block, out)| {
        let first = block * CAPPED_ROWS;
        let rows = out.len() / stride;
        let mut count = vec![capf; bw];
        let step = |count: &mut [f32], m: &[bool]| {
            for (c, &m) in count.iter_mut().zip(m) {
                let next = *c + 1.0;
                // Branch-free, so that it vectorises: 0 on a `false` pixel.
                *c = if next < capf { next } else { capf } * (m as u8 as f32);
            }
        };
        // Downwards: started `cap` rows above the block, where the count is exact (to the cap).
        for y in first.saturating_sub(cap)..first + rows {
            step(&mut count, at(y));
            if y >= first {
                out[(y - first) * stride + cap..(y - first) * stride + cap + bw].copy_from_slice(&count);
            }
        }
        count.fill(capf);
        for y in (first..(first + rows + cap).min(bh)).rev() {
            step(&mut count, at(y));
            if y < first + rows {
                let o = &mut out[(y - first) * stride + cap..(y - first) * stride + cap + bw];
                for (o, &c) in o.iter_mut().zip(&count) {
                    let c2 = c * c;
                    let d2 = *o * *o;
                    *o = if c2 < d2 { c2 } else { d2 };
                }
            }
        }
    });
    let mut out = vec![0.0f32; bh * bw];
    out.par_chunks_mut(bw).zip(g2.par_chunks(stride)).with_min_len(8).for_each(|(row, g)| {
        row.copy_from_slice(&g[cap..cap + bw]);
        for dx in 1..=cap {
            let dx2 = (dx * dx) as f32;
            let (left, right) = (&g[cap - dx..cap - dx + bw], &g[cap + dx..cap + dx + bw]);
            for ((o, &l), &r) in row.iter_mut().zip(left).zip(right) {
                let (l, r) = (l + dx2, r + dx2);
                let m = if l < r { l } else { r };
                *o = if m < *o { m } else { *o };
            }
        }
    });
    out
}

fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// One camera's contribution to a map: its texture (H, W, 3) in linear RGB (0 where it
/// sees nothing), its blending weight (H, W) in [0, 1], and where each map pixel lands in
/// its image as the squared radius of [`Camera::radius2`] (0 where it sees nothing).
pub struct CameraTexture {
    pub texture: Array3<f32>,
    pub weight: Array2<f32>,
    pub radius2: Array2<f32>,
}

/// The mesh stride for the z-buffer: map quads are merged until they span about two camera
/// pixels, which keeps the rasteriser's per-triangle cost low without coarsening the depth
/// test noticeably (depth varies smoothly over a few map pixels of a face). Four pixels
/// halve the cost again but hide about 0.5% more of a built face in concave places.
fn zbuffer_stride(surface: &Surface, projected: &[[f32; 3]]) -> usize {
    let (h, w) = (surface.height, surface.width);
    let mut steps = Vec::new();
    for y in (0..h).step_by((h / 16).max(1)) {
        for x in (0..w.saturating_sub(1)).step_by((w / 16).max(1)) {
            let (a, b) = (projected[y * w + x], projected[y * w + x + 1]);
            if a[2].is_finite() && b[2].is_finite() {
                steps.push(((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt());
            }
        }
    }
    if steps.is_empty() {
        return 1;
    }
    steps.sort_by(|a, b| a.total_cmp(b));
    let median = steps[steps.len() / 2] as f64;
    ((2.0 / median.max(1e-3)).floor() as usize).clamp(1, 4)
}

impl Camera {
    /// The squared distance of pixel (u, v) from the principal point, in units of the
    /// image's half diagonal (1 at the corners of an image centred on it): the variable of
    /// the radial vignetting model `1 + a1 r^2 + a2 r^4 + ...`.
    #[inline]
    pub fn radius2(&self, u: f64, v: f64) -> f64 {
        let (du, dv) = (u - self.k[0][2], v - self.k[1][2]);
        let (hw, hh) = (self.width as f64 / 2.0, self.height as f64 / 2.0);
        (du * du + dv * dv) / (hw * hw + hh * hh)
    }
}

/// Samples one camera into the map of `surface` (see the module documentation), writing
/// its texture (H, W, 3), weight (H, W) and image radius (H, W, see [`CameraTexture`]).
///
/// Only triangles with a corner that faces the camera are z-buffered (the first surface a
/// ray from outside meets faces it), into the window of the image that the map reaches.
#[allow(clippy::too_many_arguments)]
pub fn camera_texture_into(
    surface: &Surface,
    image: ArrayView3<u8>,
    camera: &Camera,
    settings: &TextureSettings,
    texture: ArrayViewMut3<f32>,
    weight: ArrayViewMut2<f32>,
    radius2: ArrayViewMut2<f32>,
) -> Result<()> {
    camera_texture_impl(surface, image, camera, settings, (texture, weight, radius2), None, false)
}

/// [`camera_texture_into`]; with `zeroed` the outputs are known to hold zeros already
/// (fresh arrays), which saves touching the pages the camera does not see.
#[allow(clippy::too_many_arguments)]
fn camera_texture_impl(
    surface: &Surface,
    image: ArrayView3<u8>,
    camera: &Camera,
    settings: &TextureSettings,
    (mut texture, mut weight, mut radius2): (ArrayViewMut3<f32>, ArrayViewMut2<f32>, ArrayViewMut2<f32>),
    cosine: Option<ArrayViewMut2<f32>>,
    zeroed: bool,
) -> Result<()> {
    let settings = settings.validated()?;
    let (ih, iw, ic) = image.dim();
    if ic != 3 {
        return Err(Error::invalid("image", format!("expected 3 colour channels, got {ic}")));
    }
    if (iw, ih) != (camera.width, camera.height) || iw < 2 || ih < 2 {
        return Err(Error::invalid(
            "image",
            format!("is {iw}x{ih} pixels but the camera is calibrated for {}x{}", camera.width, camera.height),
        ));
    }
    let (h, w) = (surface.height, surface.width);
    if texture.dim() != (h, w, 3) || weight.dim() != (h, w) || radius2.dim() != (h, w) {
        return Err(Error::invalid("out", format!("expected texture ({h}, {w}, 3), weight and radius2 ({h}, {w})")));
    }
    let owned;
    let pixels: &[u8] = match image.as_slice() {
        Some(s) => s,
        None => {
            owned = image.to_owned();
            owned.as_slice().expect("an owned array is contiguous")
        }
    };
    // The work is done on contiguous buffers: the outputs themselves when they are (as
    // every caller here makes them), else scratch copied in at the end.
    match (texture.as_slice_mut(), weight.as_slice_mut(), radius2.as_slice_mut()) {
        (Some(t), Some(wt), Some(r)) => {
            if !zeroed {
                t.fill(0.0);
                wt.fill(0.0);
                r.fill(0.0);
            }
            sample_camera(surface, pixels, camera, &settings, t, wt, r, cosine)
        }
        _ => {
            let (mut t, mut wt, mut r) = (vec![0.0; h * w * 3], vec![0.0; h * w], vec![0.0; h * w]);
            sample_camera(surface, pixels, camera, &settings, &mut t, &mut wt, &mut r, cosine);
            texture.assign(&ArrayView3::from_shape((h, w, 3), &t).expect("sized"));
            weight.assign(&ArrayView2::from_shape((h, w), &wt).expect("sized"));
            radius2.assign(&ArrayView2::from_shape((h, w), &r).expect("sized"));
        }
    }
    Ok(())
}

/// [`camera_texture_into`] on row-major buffers (texture `h * w * 3`, the others `h * w`),
/// which must hold zeros: only what the camera sees is written. With `cosine_out` (H, W),
/// the cosine of the view angle where the camera sees the point, 0 elsewhere.
#[allow(clippy::too_many_arguments)]
fn sample_camera(
    surface: &Surface,
    pixels: &[u8],
    camera: &Camera,
    settings: &TextureSettings,
    texture: &mut [f32],
    weight: &mut [f32],
    radius2: &mut [f32],
    cosine_out: Option<ArrayViewMut2<f32>>,
) {
    let (h, w) = (surface.height, surface.width);
    if h == 0 || w == 0 {
        return;
    }
    let eye = camera.centre();
    let eye = [eye[0] as f32, eye[1] as f32, eye[2] as f32];
    // The cosine of the view angle of every point, and the projection of those facing the
    // camera.
    let mut projected = vec![[f32::NAN; 3]; h * w];
    let mut cosine = vec![0.0f32; h * w];
    projected
        .par_chunks_mut(w)
        .zip(cosine.par_chunks_mut(w))
        .zip(surface.points.par_chunks(w).zip(surface.normals.par_chunks(w)).zip(surface.valid.par_chunks(w)))
        .for_each(|((prow, crow), ((pts, nrm), ok))| {
            for ((((out, c), p), n), &ok) in prow.iter_mut().zip(crow.iter_mut()).zip(pts).zip(nrm).zip(ok) {
                if !ok {
                    continue;
                }
                let view = sub(eye, *p);
                let dist = (view[0] * view[0] + view[1] * view[1] + view[2] * view[2]).sqrt();
                let cos = (n[0] * view[0] + n[1] * view[1] + n[2] * view[2]) / dist;
                *c = cos;
                // Points facing away a little are projected too: the z-buffer draws every
                // triangle with a corner facing the camera, silhouettes included.
                if cos > -0.5 {
                    if let Some(q) = camera.project([p[0] as f64, p[1] as f64, p[2] as f64]) {
                        *out = [q.u as f32, q.v as f32, q.z as f32];
                    }
                }
            }
        });
    let Some(window) = Window::of(&projected, camera.width, camera.height) else {
        return;
    };
    let stride = zbuffer_stride(surface, &projected);
    let zbuf = zbuffer_window(window, &projected, Some(&cosine), h, w, stride, 256.0);
    let lut = srgb_table();
    let (cw, ch) = (camera.width, camera.height);
    let (umax, vmax) = ((cw - 1) as f32, (ch - 1) as f32);
    let min_cos = settings.min_cos as f32;
    let shading = settings.shading as f32;
    let tol = settings.depth_tolerance as f32;
    let (kx, ky) = (camera.k[0][2] as f32, camera.k[1][2] as f32);
    let inv_diag2 = 1.0 / ((cw as f32 / 2.0).powi(2) + (ch as f32 / 2.0).powi(2));
    // The window holds every projected point with its bilinear neighbours (see
    // `Window::of`), so a sampled point's four depths are inside it.
    let ww = window.width;
    let depth_at = |u: usize, v: usize| -> f32 { zbuf[(v - window.y0) * ww + (u - window.x0)] };
    texture
        .par_chunks_mut(w * 3)
        .zip(weight.par_chunks_mut(w))
        .zip(radius2.par_chunks_mut(w))
        .zip(projected.par_chunks(w).zip(cosine.par_chunks(w)))
        .for_each(|(((trow, wrow), rrow), (prow, crow))| {
            for ((((t, wt), r), &[u, v, z]), &cos) in trow.chunks_exact_mut(3).zip(wrow.iter_mut()).zip(rrow.iter_mut()).zip(prow).zip(crow) {
                if cos <= min_cos || !(z.is_finite() && u >= 0.0 && v >= 0.0 && u <= umax && v <= vmax) {
                    continue;
                }
                let u0 = (u as usize).min(cw - 2);
                let v0 = (v as usize).min(ch - 2);
                let (top_left, bottom_left) = (depth_at(u0, v0), depth_at(u0, v0 + 1));
                let (top_right, bottom_right) = (zbuf[(v0 - window.y0) * ww + u0 + 1 - window.x0], zbuf[(v0 + 1 - window.y0) * ww + u0 + 1 - window.x0]);
                let nearest = top_left.min(top_right).min(bottom_left).min(bottom_right);
                if !(nearest.is_finite() && z <= nearest + tol) {
                    continue;
                }
                let (fu, fv) = (u - u0 as f32, v - v0 as f32);
                let top = (v0 * cw + u0) * 3;
                let (a, b) = (&pixels[top..top + 6], &pixels[top + cw * 3..top + cw * 3 + 6]);
                // 1 exactly without shading; cos > min_cos >= 0 keeps the divisor above 1 - shading.
                let unshade = 1.0 / (1.0 - shading * (1.0 - cos));
                for k in 0..3 {
                    let upper = lut[a[k] as usize] + (lut[a[k + 3] as usize] - lut[a[k] as usize]) * fu;
                    let lower = lut[b[k] as usize] + (lut[b[k + 3] as usize] - lut[b[k] as usize]) * fu;
                    t[k] = (upper + (lower - upper) * fv) * unshade;
                }
                let s = (cos - min_cos) / (1.0 - min_cos);
                *wt = s * s;
                *r = ((u - kx) * (u - kx) + (v - ky) * (v - ky)) * inv_diag2;
            }
        });
    if let Some(mut out) = cosine_out {
        out.axis_iter_mut(Axis(0)).into_par_iter().zip(weight.par_chunks(w).zip(cosine.par_chunks(w))).for_each(
            |(mut orow, (wrow, crow))| {
                for ((o, &wt), &c) in orow.iter_mut().zip(wrow).zip(crow) {
                    *o = if wt > 0.0 { c } else { 0.0 };
                }
            },
        );
    }
    if settings.edge_ramp > 0.0 {
        let covered: Vec<bool> = weight.par_iter().map(|&a| a > 0.0).collect();
        if let Some(crop) = true_box(&covered, h, w) {
            let (y0, x0, bh, bw) = crop;
            let ramp = settings.edge_ramp;
            // The smoothstep reaches 1 at a distance of ramp + 0.5: beyond it (the cap and
            // more) the weight is left as it is.
            // No distance within the box reaches bh + bw.
            let cap = ((ramp + 0.5).ceil() as usize).min(bh + bw);
            let edge2 = capped_distance2(&covered, w, crop, cap);
            let full = (cap * cap) as f32;
            weight[y0 * w..(y0 + bh) * w].par_chunks_mut(w).zip(edge2.par_chunks(bw)).for_each(|(row, erow)| {
                for (wt, &e2) in row[x0..x0 + bw].iter_mut().zip(erow) {
                    if *wt > 0.0 && e2 < full {
                        // A covered pixel is at least 1 from the edge; the ramp starts at 0.5.
                        *wt *= smoothstep((e2.sqrt() as f64 - 0.5) / ramp) as f32;
                    }
                }
            });
        }
    }
}

/// [`camera_texture_into`] into new arrays.
pub fn camera_texture(surface: &Surface, image: ArrayView3<u8>, camera: &Camera, settings: &TextureSettings) -> Result<CameraTexture> {
    let mut texture = Array3::<f32>::zeros((surface.height, surface.width, 3));
    let mut weight = Array2::<f32>::zeros((surface.height, surface.width));
    let mut radius2 = Array2::<f32>::zeros((surface.height, surface.width));
    camera_texture_into(surface, image, camera, settings, texture.view_mut(), weight.view_mut(), radius2.view_mut())?;
    Ok(CameraTexture { texture, weight, radius2 })
}

/// Every camera's contribution to the map of displacement `D`, written into `textures`
/// (C, H, W, 3), `weights` (C, H, W) and `radius2` (C, H, W), cameras in parallel.
#[allow(clippy::too_many_arguments)]
pub fn camera_textures_into(
    ellipsoid: &Ellipsoid,
    grid: &Grid,
    displacement: ArrayView2<f32>,
    images: &[ArrayView3<u8>],
    cameras: &[Camera],
    settings: &TextureSettings,
    textures: ArrayViewMut4<f32>,
    weights: ArrayViewMut3<f32>,
    radius2: ArrayViewMut3<f32>,
) -> Result<()> {
    camera_textures_impl(ellipsoid, grid, displacement, images, cameras, settings, (textures, weights, radius2), None, false)
}

/// Per-camera textures (C, H, W, 3), weights and image radii (C, H, W), as
/// [`camera_textures_into`] writes them, and with `with_cosine` the cosine of each seen
/// point's view angle (C, H, W; 0 where a camera sees nothing).
pub type CameraMaps = (Array4<f32>, Array3<f32>, Array3<f32>, Option<Array3<f32>>);

/// [`camera_textures_into`] into fresh arrays of zeros (as [`camera_textures`] and the
/// bindings make), skipping the clearing of the outputs; see [`CameraMaps`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn camera_textures_zeroed(
    ellipsoid: &Ellipsoid,
    grid: &Grid,
    displacement: ArrayView2<f32>,
    images: &[ArrayView3<u8>],
    cameras: &[Camera],
    settings: &TextureSettings,
    with_cosine: bool,
) -> Result<CameraMaps> {
    let (h, w) = displacement.dim();
    let n = cameras.len();
    let mut textures = Array4::<f32>::zeros((n, h, w, 3));
    let mut weights = Array3::<f32>::zeros((n, h, w));
    let mut radius2 = Array3::<f32>::zeros((n, h, w));
    let mut cosine = with_cosine.then(|| Array3::<f32>::zeros((n, h, w)));
    let outs = (textures.view_mut(), weights.view_mut(), radius2.view_mut());
    camera_textures_impl(ellipsoid, grid, displacement, images, cameras, settings, outs, cosine.as_mut().map(|c| c.view_mut()), true)?;
    Ok((textures, weights, radius2, cosine))
}

#[allow(clippy::too_many_arguments)]
fn camera_textures_impl(
    ellipsoid: &Ellipsoid,
    grid: &Grid,
    displacement: ArrayView2<f32>,
    images: &[ArrayView3<u8>],
    cameras: &[Camera],
    settings: &TextureSettings,
    (mut textures, mut weights, mut radius2): (ArrayViewMut4<f32>, ArrayViewMut3<f32>, ArrayViewMut3<f32>),
    cosine: Option<ArrayViewMut3<f32>>,
    zeroed: bool,
) -> Result<()> {
    if images.len() != cameras.len() {
        return Err(Error::invalid("images", format!("got {} images for {} cameras", images.len(), cameras.len())));
    }
    let (h, w) = displacement.dim();
    let n = cameras.len();
    if textures.dim() != (n, h, w, 3) || weights.dim() != (n, h, w) || radius2.dim() != (n, h, w) {
        return Err(Error::invalid("out", format!("expected textures ({n}, {h}, {w}, 3), weights and radius2 ({n}, {h}, {w})")));
    }
    if cosine.as_ref().is_some_and(|c| c.dim() != (n, h, w)) {
        return Err(Error::invalid("cosine", format!("expected shape ({n}, {h}, {w})")));
    }
    let surf = surface(ellipsoid, grid, displacement)?;
    let mut cosine = cosine;
    let cosines: Vec<Option<ArrayViewMut2<f32>>> = match cosine.as_mut() {
        Some(c) => c.axis_iter_mut(Axis(0)).map(Some).collect(),
        None => (0..n).map(|_| None).collect(),
    };
    let results: Vec<Result<()>> = textures
        .axis_iter_mut(Axis(0))
        .into_par_iter()
        .zip(weights.axis_iter_mut(Axis(0)))
        .zip(radius2.axis_iter_mut(Axis(0)))
        .zip(cosines.into_par_iter())
        .zip(images.par_iter().zip(cameras.par_iter()))
        .map(|((((t, wt), r), c), (img, cam))| camera_texture_impl(&surf, *img, cam, settings, (t, wt, r), c, zeroed))
        .collect();
    results.into_iter().collect()
}

/// Every camera's contribution to the map of displacement `D` (cameras in parallel).
pub fn camera_textures(
    ellipsoid: &Ellipsoid,
    grid: &Grid,
    displacement: ArrayView2<f32>,
    images: &[ArrayView3<u8>],
    cameras: &[Camera],
    settings: &TextureSettings,
) -> Result<Vec<CameraTexture>> {
    let (textures, weights, radius2, _) = camera_textures_zeroed(ellipsoid, grid, displacement, images, cameras, settings, false)?;
    Ok((0..cameras.len())
        .map(|i| CameraTexture {
            texture: textures.index_axis(Axis(0), i).to_owned(),
            weight: weights.index_axis(Axis(0), i).to_owned(),
            radius2: radius2.index_axis(Axis(0), i).to_owned(),
        })
        .collect())
}

/// The colour-corrected blend of per-camera textures, written into `out` (H, W, 3):
///
/// ```text
/// out = sum_c w_c (gain_c T_c / V_c(r2_c) + offset_c) / sum_c w_c,   V(r2) = 1 + a1 r2 + a2 r2^2 + ...
/// ```
///
/// per channel, clipped to [0, 1], NaN where no camera has weight. `textures` (C, H, W, 3),
/// `weights` and `radius2` (C, H, W), `gain` and `offset` (C, 3), `vignetting` (C, P) the
/// coefficients a1..aP of each camera (P may be 0). Cameras are summed in order.
#[allow(clippy::too_many_arguments)]
pub fn blend_corrected_into(
    textures: ArrayView4<f32>,
    weights: ArrayView3<f32>,
    radius2: ArrayView3<f32>,
    gain: ArrayView2<f64>,
    offset: ArrayView2<f64>,
    vignetting: ArrayView2<f64>,
    mut out: ArrayViewMut3<f32>,
) -> Result<()> {
    let (n, h, w, c) = textures.dim();
    if c != 3 {
        return Err(Error::invalid("textures", format!("expected shape (C, H, W, 3), got {:?}", textures.dim())));
    }
    if weights.dim() != (n, h, w) {
        return Err(Error::invalid("weights", format!("expected shape ({n}, {h}, {w}), got {:?}", weights.dim())));
    }
    if radius2.dim() != (n, h, w) {
        return Err(Error::invalid("radius2", format!("expected shape ({n}, {h}, {w}), got {:?}", radius2.dim())));
    }
    for (name, a) in [("gain", &gain), ("offset", &offset)] {
        if a.dim() != (n, 3) {
            return Err(Error::invalid(name, format!("expected shape ({n}, 3), got {:?}", a.dim())));
        }
        require_finite(name, a.iter())?;
    }
    if vignetting.nrows() != n {
        return Err(Error::invalid("vignetting", format!("expected shape ({n}, P), got {:?}", vignetting.dim())));
    }
    require_finite("vignetting", vignetting.iter())?;
    if out.dim() != (h, w, 3) {
        return Err(Error::invalid("out", format!("expected shape ({h}, {w}, 3), got {:?}", out.dim())));
    }
    if let Some(v) = weights.iter().find(|v| !(**v >= 0.0 && v.is_finite())) {
        return Err(Error::invalid("weights", format!("must be finite and non-negative, found {v}")));
    }
    let g: Vec<[f32; 3]> = gain.outer_iter().map(|r| [r[0] as f32, r[1] as f32, r[2] as f32]).collect();
    let o: Vec<[f32; 3]> = offset.outer_iter().map(|r| [r[0] as f32, r[1] as f32, r[2] as f32]).collect();
    let vig: Vec<Vec<f64>> = vignetting.outer_iter().map(|r| r.to_vec()).collect();
    out.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(y, mut row)| {
        let mut num = vec![[0.0f32; 3]; w];
        let mut total = vec![0.0f32; w];
        for cam in 0..n {
            let (t, wt, r2) = (textures.slice(s![cam, y, .., ..]), weights.slice(s![cam, y, ..]), radius2.slice(s![cam, y, ..]));
            for x in 0..w {
                let a = wt[x];
                if a <= 0.0 {
                    continue;
                }
                let r = r2[x] as f64;
                let (mut v, mut power) = (1.0f64, 1.0f64);
                for &coef in &vig[cam] {
                    power *= r;
                    v += coef * power;
                }
                let scale = if v > 1e-3 { (1.0 / v) as f32 } else { 1.0 };
                for k in 0..3 {
                    num[x][k] += a * (g[cam][k] * t[[x, k]] * scale + o[cam][k]);
                }
                total[x] += a;
            }
        }
        for x in 0..w {
            for k in 0..3 {
                row[[x, k]] = if total[x] > 0.0 { (num[x][k] / total[x]).clamp(0.0, 1.0) } else { f32::NAN };
            }
        }
    });
    Ok(())
}

/// Internals of [`camera_texture`] for the profiling harness `examples/profile_texture.rs`;
/// not part of the supported API (hidden from the docs, may change with any release).
#[doc(hidden)]
pub mod profiling {
    use super::{zbuffer_stride, zbuffer_window, Camera, Surface, Window};

    /// The z-buffer that [`super::camera_texture`] draws for `surface` (every triangle,
    /// facing or not) into the window of `camera`'s image that the projected map reaches,
    /// with the mesh stride it chooses: `(stride, depth)`, `None` if the map misses the image.
    pub fn zbuffer(surface: &Surface, projected: &[[f32; 3]], camera: &Camera, max_extent: f64) -> Option<(usize, Vec<f32>)> {
        let stride = zbuffer_stride(surface, projected);
        let window = Window::of(projected, camera.width, camera.height)?;
        Some((stride, zbuffer_window(window, projected, None, surface.height, surface.width, stride, max_extent)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ellipsoid::Extent;

    fn identity() -> [[f64; 3]; 3] {
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    }

    fn front_camera(w: usize, h: usize) -> Camera {
        // Looks down -z at the origin from z = 500 (camera z axis = -world z, y down).
        let r = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
        let k = [[800.0, 0.0, w as f64 / 2.0], [0.0, 800.0, h as f64 / 2.0], [0.0, 0.0, 1.0]];
        Camera::new(k, [0.0; 8], r, [0.0, 0.0, 500.0], w, h).unwrap()
    }

    #[test]
    fn projection_follows_the_pinhole_model() {
        let cam = front_camera(640, 480);
        let q = cam.project([10.0, 20.0, 0.0]).unwrap();
        assert!((q.u - (320.0 + 800.0 * 10.0 / 500.0)).abs() < 1e-9);
        assert!((q.v - (240.0 - 800.0 * 20.0 / 500.0)).abs() < 1e-9);
        assert!((q.z - 500.0).abs() < 1e-12);
        assert!(cam.project([0.0, 0.0, 600.0]).is_none());
        let c = cam.centre();
        assert!((c[0]).abs() < 1e-12 && (c[2] - 500.0).abs() < 1e-12);
    }

    #[test]
    fn distortion_moves_points_radially_and_tangentially() {
        let mut cam = front_camera(640, 480);
        cam.dist = [-0.2, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let q = cam.project([100.0, 0.0, 0.0]).unwrap();
        let x: f64 = 0.2;
        let expect = 320.0 + 800.0 * x * (1.0 - 0.2 * x * x + 0.05 * x.powi(4));
        assert!((q.u - expect).abs() < 1e-9);
        cam.dist = [0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0];
        let q = cam.project([100.0, 0.0, 0.0]).unwrap();
        // p1 shifts y by p1 (r^2 + 2 y^2) = 0.01 * 0.04 in normalised units (y flips sign).
        assert!((q.v - (240.0 + 800.0 * 0.01 * 0.04)).abs() < 1e-9);
    }

    #[test]
    fn refuses_bad_cameras() {
        let k = [[800.0, 0.0, 1.0], [0.0, 800.0, 1.0], [0.0, 0.0, 1.0]];
        assert!(Camera::new(k, [0.0; 8], identity(), [0.0; 3], 0, 10).is_err());
        let bad_k = [[-1.0, 0.0, 1.0], [0.0, 800.0, 1.0], [0.0, 0.0, 1.0]];
        assert!(Camera::new(bad_k, [0.0; 8], identity(), [0.0; 3], 10, 10).is_err());
        let reflect = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
        let err = Camera::new(k, [0.0; 8], reflect, [0.0; 3], 10, 10).unwrap_err().to_string();
        assert!(err.contains('R') && err.contains("determinant"), "{err}");
        let scaled = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let err = Camera::new(k, [0.0; 8], scaled, [0.0; 3], 10, 10).unwrap_err().to_string();
        assert!(err.contains('R') && err.contains("orthonormal"), "{err}");
        assert!(Camera::from_packed(&[0.0; 10], 10, 10).is_err());
    }

    fn brute_distance(mask: &Array2<bool>) -> Array2<f32> {
        let (h, w) = mask.dim();
        Array2::from_shape_fn((h, w), |(y, x)| {
            let mut best = f64::INFINITY;
            for yy in 0..h {
                for xx in 0..w {
                    if !mask[[yy, xx]] {
                        let d = ((y as f64 - yy as f64).powi(2) + (x as f64 - xx as f64).powi(2)).sqrt();
                        best = best.min(d);
                    }
                }
            }
            best as f32
        })
    }

    #[test]
    fn distance_transform_is_exact() {
        let mut seed = 12345u64;
        for &(h, w) in &[(1, 1), (7, 13), (20, 9), (32, 32)] {
            let mask = Array2::from_shape_fn((h, w), |_| {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                !(seed >> 33).is_multiple_of(7)
            });
            let fast = distance_to_false(mask.view());
            let slow = brute_distance(&mask);
            for (a, b) in fast.iter().zip(slow.iter()) {
                assert!((a == b) || (a - b).abs() < 1e-4, "{a} vs {b}");
            }
        }
        let all = Array2::from_elem((4, 5), true);
        assert!(distance_to_false(all.view()).iter().all(|v| v.is_infinite()));
    }

    #[test]
    fn capped_distance_is_exact_below_the_cap() {
        let mut seed = 987u64;
        for &(h, w, cap) in &[(1, 1, 3), (40, 70, 5), (70, 40, 17), (33, 65, 1)] {
            let mask = Array2::from_shape_fn((h, w), |(y, x)| {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                // Sparse holes, and a solid block far from any.
                ((y > 20 && x > 20) || !(seed >> 33).is_multiple_of(37)) && !(y == 0 && x == 0)
            });
            let flat: Vec<bool> = mask.iter().copied().collect();
            let exact = brute_distance(&mask);
            for crop in [(0, 0, h, w), (h / 3, w / 4, h - h / 3, w - w / 4)] {
                let (y0, x0, bh, bw) = crop;
                let got = capped_distance2(&flat, w, crop, cap);
                // Within a box the nearest false pixel may lie outside it: compare against the
                // transform of the box alone.
                let sub = mask.slice(ndarray::s![y0..y0 + bh, x0..x0 + bw]).to_owned();
                let inside = brute_distance(&sub);
                for ((&g, &e), _) in got.iter().zip(inside.iter()).zip(exact.iter()) {
                    let e2 = e * e;
                    let c2 = (cap * cap) as f32;
                    if e2 < c2 {
                        assert!((g - e2).abs() < 1e-3, "{g} vs {e2} (cap {cap})");
                    } else {
                        assert_eq!(g, c2);
                    }
                }
            }
        }
    }

    #[test]
    fn srgb_conversion_endpoints() {
        assert_eq!(srgb_to_linear(0), 0.0);
        assert!((srgb_to_linear(255) - 1.0).abs() < 1e-7);
        assert!((srgb_to_linear(188) - 0.5029).abs() < 1e-3);
    }

    /// A hemisphere of radius 90 about the origin, seen from the front: every point is
    /// visible, the texture is the image's colour, the weight peaks in the middle.
    fn sphere_map() -> (Ellipsoid, Grid, Array2<f32>) {
        let e = Ellipsoid::new([0.0; 3], identity(), [90.0; 3]).unwrap();
        let g = Grid::new(Extent::new(-1.2, 1.2, -1.0, 1.0).unwrap(), 48, 64).unwrap();
        (e, g, Array2::from_elem((48, 64), 90.0))
    }

    #[test]
    fn a_uniform_image_gives_its_colour_where_seen() {
        let (e, g, d) = sphere_map();
        let cam = front_camera(320, 240);
        let mut image = Array3::<u8>::zeros((240, 320, 3));
        image.slice_mut(ndarray::s![.., .., 0]).fill(188);
        image.slice_mut(ndarray::s![.., .., 1]).fill(255);
        let out = camera_textures(&e, &g, d.view(), &[image.view()], &[cam], &TextureSettings::default()).unwrap();
        let t = &out[0];
        let centre = t.weight[[24, 32]];
        assert!(centre > 0.9, "{centre}");
        assert!((t.texture[[24, 32, 0]] - srgb_to_linear(188)).abs() < 1e-6);
        assert!((t.texture[[24, 32, 1]] - 1.0).abs() < 1e-6);
        // Longitude 1.2 rad faces away from the front by ~69 degrees: low weight.
        assert!(t.weight[[24, 0]] < 0.3 * centre);
        assert!(t.weight.iter().all(|&w| (0.0..=1.0).contains(&w)));
    }

    #[test]
    fn an_occluder_hides_what_is_behind_it() {
        let (e, g, mut d) = sphere_map();
        // A tall bump (a "nose") in the middle; a camera far to the side sees it hide the
        // sphere beyond it.
        for y in 20..28 {
            for x in 30..34 {
                d[[y, x]] = 140.0;
            }
        }
        let (s, c) = (60f64.to_radians()).sin_cos();
        // Camera on the +x side, looking towards the origin: its z axis is -(s, 0, c).
        let r = [[c, 0.0, -s], [0.0, -1.0, 0.0], [-s, 0.0, -c]];
        let centre = [500.0 * s, 0.0, 500.0 * c];
        let t = [
            -(r[0][0] * centre[0] + r[0][2] * centre[2]),
            0.0,
            -(r[2][0] * centre[0] + r[2][2] * centre[2]),
        ];
        let cam = Camera::new([[800.0, 0.0, 160.0], [0.0, 800.0, 120.0], [0.0, 0.0, 1.0]], [0.0; 8], r, t, 320, 240)
            .unwrap();
        let cc = cam.centre();
        assert!((cc[0] - centre[0]).abs() < 1e-9 && (cc[2] - centre[2]).abs() < 1e-9);
        let image = Array3::<u8>::from_elem((240, 320, 3), 128);
        let settings = TextureSettings { edge_ramp: 0.0, ..TextureSettings::default() };
        let out = camera_textures(&e, &g, d.view(), &[image.view()], &[cam], &settings).unwrap();
        let w = &out[0].weight;
        // Just beyond the bump on the side away from the camera (smaller x, so smaller
        // longitude, so smaller column) is in its shadow; the mirror side is seen.
        assert_eq!(w[[24, 27]], 0.0);
        assert!(w[[24, 37]] > 0.0);
        // The same map without the bump: both are seen.
        let (_, _, flat) = sphere_map();
        let out = camera_textures(&e, &g, flat.view(), &[image.view()], &[cam], &settings).unwrap();
        assert!(out[0].weight[[24, 27]] > 0.0);
    }

    #[test]
    fn weights_ramp_up_from_the_edge_of_coverage() {
        let (e, g, d) = sphere_map();
        // A narrow view: its coverage ends inside the map.
        let cam = front_camera(160, 120);
        let image = Array3::<u8>::from_elem((120, 160, 3), 100);
        let plain = TextureSettings { edge_ramp: 0.0, ..TextureSettings::default() };
        let ramped = TextureSettings { edge_ramp: 4.0, ..TextureSettings::default() };
        let a = camera_textures(&e, &g, d.view(), &[image.view()], &[cam], &plain).unwrap();
        let b = camera_textures(&e, &g, d.view(), &[image.view()], &[cam], &ramped).unwrap();
        let covered: Vec<usize> = (0..64).filter(|&x| a[0].weight[[24, x]] > 0.0).collect();
        let first = covered[0];
        assert!(b[0].weight[[24, first]] < 0.05 * a[0].weight[[24, first]].max(1e-6) + 1e-6);
        assert_eq!(b[0].weight[[24, 32]], a[0].weight[[24, 32]]);
    }
}

