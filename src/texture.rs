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

use ndarray::{Array2, Array3, Array4, ArrayView2, ArrayView3, ArrayViewMut2, ArrayViewMut3, ArrayViewMut4, Axis};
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
        for i in 0..3 {
            for j in 0..3 {
                let d: f64 = (0..3).map(|m| r[i][m] * r[j][m]).sum();
                let expected = if i == j { 1.0 } else { 0.0 };
                if (d - expected).abs() > 1e-6 {
                    return Err(Error::invalid("R", "must be a rotation matrix (orthonormal rows)"));
                }
            }
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if det < 0.0 {
            return Err(Error::invalid("R", "must be a rotation (determinant +1), not a reflection"));
        }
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
}

impl Default for TextureSettings {
    fn default() -> Self {
        TextureSettings { depth_tolerance: 3.0, min_cos: 0.15, edge_ramp: 16.0 }
    }
}

impl TextureSettings {
    /// Checks the ranges: tolerance > 0, min_cos in [0, 1), edge_ramp >= 0.
    pub fn validated(self) -> Result<Self> {
        require_finite("settings", [self.depth_tolerance, self.min_cos, self.edge_ramp].iter())?;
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
    points.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let (sp, cp) = grid.lat(y as f64).sin_cos();
        for (x, out) in row.iter_mut().enumerate() {
            let d = displacement[[y, x]];
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let (sl, cl) = cols[x];
            let local = [r[0] * cp * sl, r[1] * sp, r[2] * cp * cl];
            let mut v = [0.0f64; 3];
            for (k, vk) in v.iter_mut().enumerate() {
                *vk = local[0] * ax[0][k] + local[1] * ax[1][k] + local[2] * ax[2][k];
            }
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let s = d as f64 / n;
            *out = [(c[0] + s * v[0]) as f32, (c[1] + s * v[1]) as f32, (c[2] + s * v[2]) as f32];
        }
    });
    let mut normals = vec![[0.0f32; 3]; h * w];
    let mut valid = vec![false; h * w];
    {
        let pts = &points;
        let has = |i: usize| pts[i][0].is_finite();
        normals.par_chunks_mut(w).zip(valid.par_chunks_mut(w)).enumerate().for_each(|(y, (nrow, vrow))| {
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

/// The depth of the nearest surface at each camera pixel, row-major (height x width),
/// `f32::INFINITY` where nothing lands. The mesh is the map's grid taken every `stride`
/// pixels (two triangles per quad of valid corners), rasterised at the pixel centres with
/// depth interpolated linearly in the image. Triangles whose image bounding box exceeds
/// `max_extent` pixels on a side are left out (a sliver from a point near the camera plane,
/// never a face patch); this bounds the work whatever the input.
pub fn zbuffer(camera: &Camera, projected: &[[f32; 3]], height: usize, width: usize, stride: usize, max_extent: f64) -> Vec<f32> {
    let (ch, cw) = (camera.height, camera.width);
    let depth: Vec<AtomicU32> = (0..ch * cw).map(|_| AtomicU32::new(EMPTY)).collect();
    let ys = lattice(height, stride);
    let xs = lattice(width, stride);
    let vertex = |y: usize, x: usize| -> Option<[f64; 3]> {
        let p = projected[y * width + x];
        p[2].is_finite().then(|| [p[0] as f64, p[1] as f64, p[2] as f64])
    };
    ys.par_windows(2).for_each(|yy| {
        for xx in xs.windows(2) {
            let (a, b, c, d) = (vertex(yy[0], xx[0]), vertex(yy[0], xx[1]), vertex(yy[1], xx[0]), vertex(yy[1], xx[1]));
            for tri in [[a, b, c], [c, b, d]] {
                if let [Some(p0), Some(p1), Some(p2)] = tri {
                    raster_triangle(&depth, cw, ch, p0, p1, p2, max_extent);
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
    // Inclusive edges with a little slack so that no pixel centre on a shared edge is lost.
    let eps = -1e-9;
    for v in v0 as usize..=v1 as usize {
        let pv = v as f64;
        for u in u0 as usize..=u1 as usize {
            let pu = u as f64;
            let w0 = ((p1[0] - pu) * (p2[1] - pv) - (p1[1] - pv) * (p2[0] - pu)) * inv;
            let w1 = ((p2[0] - pu) * (p0[1] - pv) - (p2[1] - pv) * (p0[0] - pu)) * inv;
            let w2 = 1.0 - w0 - w1;
            if w0 < eps || w1 < eps || w2 < eps {
                continue;
            }
            let z = (w0 * p0[2] + w1 * p1[2] + w2 * p2[2]) as f32;
            if z > 0.0 {
                depth[v * cw + u].fetch_min(z.to_bits(), Ordering::Relaxed);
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
    let inf = f64::INFINITY;
    let mut g = vec![inf; h * w];
    if w == 0 || h == 0 {
        return vec![];
    }
    g.par_chunks_mut(w).enumerate().for_each_init(Envelope::default, |env, (y, row)| {
        env.f.clear();
        env.f.extend(mask[y * w..(y + 1) * w].iter().map(|&m| if m { inf } else { 0.0 }));
        env.run();
        row.copy_from_slice(&env.d);
    });
    // Columns, a block of them at a time so that the gathers stay in cache.
    let mut out = vec![0.0f32; h * w];
    let block = 16;
    let columns: Vec<Vec<f32>> = (0..w.div_ceil(block))
        .into_par_iter()
        .map_init(Envelope::default, |env, b| {
            let x0 = b * block;
            let x1 = (x0 + block).min(w);
            let mut col = vec![0.0f32; (x1 - x0) * h];
            for x in x0..x1 {
                env.f.clear();
                env.f.extend((0..h).map(|y| g[y * w + x]));
                env.run();
                for (y, &d) in env.d.iter().enumerate() {
                    col[(x - x0) * h + y] = d.sqrt() as f32;
                }
            }
            col
        })
        .collect();
    for (b, col) in columns.iter().enumerate() {
        let x0 = b * block;
        let n = col.len() / h;
        for j in 0..n {
            for y in 0..h {
                out[y * w + x0 + j] = col[j * h + y];
            }
        }
    }
    out
}

fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// One camera's contribution to a map: its texture (H, W, 3) in linear RGB (0 where it
/// sees nothing) and its blending weight (H, W) in [0, 1].
pub struct CameraTexture {
    pub texture: Array3<f32>,
    pub weight: Array2<f32>,
}

/// The mesh stride for the z-buffer: map quads are merged until they span about two camera
/// pixels, which keeps the rasteriser's per-triangle cost low without coarsening the depth
/// test noticeably (depth varies smoothly over a few map pixels of a face).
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

/// Samples one camera into the map of `surface` (see the module documentation), writing
/// its texture (H, W, 3) and weight (H, W).
pub fn camera_texture_into(
    surface: &Surface,
    image: ArrayView3<u8>,
    camera: &Camera,
    settings: &TextureSettings,
    mut texture: ArrayViewMut3<f32>,
    mut weight: ArrayViewMut2<f32>,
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
    if texture.dim() != (h, w, 3) || weight.dim() != (h, w) {
        return Err(Error::invalid("out", format!("expected texture ({h}, {w}, 3) and weight ({h}, {w})")));
    }
    let owned;
    let pixels: &[u8] = match image.as_slice() {
        Some(s) => s,
        None => {
            owned = image.to_owned();
            owned.as_slice().expect("an owned array is contiguous")
        }
    };
    let projected = project_surface(surface, camera);
    let stride = zbuffer_stride(surface, &projected);
    let zbuf = zbuffer(camera, &projected, h, w, stride, 256.0);
    let lut = srgb_table();
    let eye = camera.centre();
    let eye = [eye[0] as f32, eye[1] as f32, eye[2] as f32];
    let (cw, ch) = (camera.width, camera.height);
    let (umax, vmax) = ((cw - 1) as f32, (ch - 1) as f32);
    let min_cos = settings.min_cos as f32;
    let tol = settings.depth_tolerance as f32;
    texture.fill(0.0);
    weight.fill(0.0);
    texture.axis_iter_mut(Axis(0)).into_par_iter().zip(weight.axis_iter_mut(Axis(0))).enumerate().for_each(
        |(y, (mut trow, mut wrow))| {
            for x in 0..w {
                let i = y * w + x;
                if !surface.valid[i] {
                    continue;
                }
                let [u, v, z] = projected[i];
                if !(z.is_finite() && u >= 0.0 && v >= 0.0 && u <= umax && v <= vmax) {
                    continue;
                }
                let p = surface.points[i];
                let n = surface.normals[i];
                let view = sub(eye, p);
                let dist = (view[0] * view[0] + view[1] * view[1] + view[2] * view[2]).sqrt();
                let cos = (n[0] * view[0] + n[1] * view[1] + n[2] * view[2]) / dist;
                if cos <= min_cos {
                    continue;
                }
                let u0 = (u as usize).min(cw - 2);
                let v0 = (v as usize).min(ch - 2);
                let nearest = zbuf[v0 * cw + u0]
                    .min(zbuf[v0 * cw + u0 + 1])
                    .min(zbuf[(v0 + 1) * cw + u0])
                    .min(zbuf[(v0 + 1) * cw + u0 + 1]);
                if !(nearest.is_finite() && z <= nearest + tol) {
                    continue;
                }
                let (fu, fv) = (u - u0 as f32, v - v0 as f32);
                let top = (v0 * cw + u0) * 3;
                let bottom = top + cw * 3;
                for k in 0..3 {
                    let s = |o: usize| lut[pixels[o + k] as usize];
                    let upper = s(top) + (s(top + 3) - s(top)) * fu;
                    let lower = s(bottom) + (s(bottom + 3) - s(bottom)) * fu;
                    trow[[x, k]] = upper + (lower - upper) * fv;
                }
                let a = (cos - min_cos) / (1.0 - min_cos);
                wrow[x] = a * a;
            }
        },
    );
    if settings.edge_ramp > 0.0 {
        let covered: Vec<bool> = weight.iter().map(|&a| a > 0.0).collect();
        let edge = distance_transform(&covered, h, w);
        let ramp = settings.edge_ramp;
        weight.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(y, mut row)| {
            for x in 0..w {
                let wt = &mut row[x];
                if *wt > 0.0 {
                    // A covered pixel is at least 1 from the edge; the ramp starts at 0.5.
                    *wt *= smoothstep((edge[y * w + x] as f64 - 0.5) / ramp) as f32;
                }
            }
        });
    }
    Ok(())
}

/// [`camera_texture_into`] into new arrays.
pub fn camera_texture(surface: &Surface, image: ArrayView3<u8>, camera: &Camera, settings: &TextureSettings) -> Result<CameraTexture> {
    let mut texture = Array3::<f32>::zeros((surface.height, surface.width, 3));
    let mut weight = Array2::<f32>::zeros((surface.height, surface.width));
    camera_texture_into(surface, image, camera, settings, texture.view_mut(), weight.view_mut())?;
    Ok(CameraTexture { texture, weight })
}

/// Every camera's contribution to the map of displacement `D`, written into `textures`
/// (C, H, W, 3) and `weights` (C, H, W), cameras in parallel.
#[allow(clippy::too_many_arguments)]
pub fn camera_textures_into(
    ellipsoid: &Ellipsoid,
    grid: &Grid,
    displacement: ArrayView2<f32>,
    images: &[ArrayView3<u8>],
    cameras: &[Camera],
    settings: &TextureSettings,
    mut textures: ArrayViewMut4<f32>,
    mut weights: ArrayViewMut3<f32>,
) -> Result<()> {
    if images.len() != cameras.len() {
        return Err(Error::invalid("images", format!("got {} images for {} cameras", images.len(), cameras.len())));
    }
    let (h, w) = displacement.dim();
    if textures.dim() != (cameras.len(), h, w, 3) || weights.dim() != (cameras.len(), h, w) {
        return Err(Error::invalid("out", format!("expected textures ({}, {h}, {w}, 3) and weights ({}, {h}, {w})", cameras.len(), cameras.len())));
    }
    let surf = surface(ellipsoid, grid, displacement)?;
    let results: Vec<Result<()>> = textures
        .axis_iter_mut(Axis(0))
        .into_par_iter()
        .zip(weights.axis_iter_mut(Axis(0)))
        .zip(images.par_iter().zip(cameras.par_iter()))
        .map(|((t, wt), (img, cam))| camera_texture_into(&surf, *img, cam, settings, t, wt))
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
    let (h, w) = displacement.dim();
    let mut textures = Array4::<f32>::zeros((cameras.len(), h, w, 3));
    let mut weights = Array3::<f32>::zeros((cameras.len(), h, w));
    camera_textures_into(ellipsoid, grid, displacement, images, cameras, settings, textures.view_mut(), weights.view_mut())?;
    Ok(textures
        .outer_iter()
        .zip(weights.outer_iter())
        .map(|(t, w)| CameraTexture { texture: t.to_owned(), weight: w.to_owned() })
        .collect())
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
        assert!(Camera::new(k, [0.0; 8], reflect, [0.0; 3], 10, 10).is_err());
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


#[cfg(test)]
mod timing {
    use super::*;
    use crate::ellipsoid::Extent;
    use std::time::Instant;

    /// `cargo test --release timing -- --ignored --nocapture`: where a camera's time goes.
    #[test]
    #[ignore]
    fn stage_timings() {
        let e = Ellipsoid::new([0.0, 10.0, 0.0], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [78.0, 105.0, 95.0]).unwrap();
        let g = Grid::new(Extent::new(-1.65, 1.65, -1.1, 1.0).unwrap(), 512, 512).unwrap();
        let d = Array2::from_elem((512, 512), 95.0f32);
        let r = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
        let cam = Camera::new([[1300.0, 0.0, 360.0], [0.0, 1300.0, 288.0], [0.0, 0.0, 1.0]], [-0.1, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], r, [0.0, 0.0, 560.0], 720, 576).unwrap();
        let image = Array3::<u8>::from_elem((576, 720, 3), 120);
        for _ in 0..3 {
            let t = Instant::now();
            let s = surface(&e, &g, d.view()).unwrap();
            let t0 = t.elapsed();
            let p = project_surface(&s, &cam);
            let t1 = t.elapsed();
            let stride = zbuffer_stride(&s, &p);
            let _z = zbuffer(&cam, &p, 512, 512, stride, 256.0);
            let t2 = t.elapsed();
            let _ = camera_texture(&s, image.view(), &cam, &TextureSettings::default()).unwrap();
            let t3 = t.elapsed();
            let _ = distance_transform(&s.valid, 512, 512);
            let t4 = t.elapsed();
            eprintln!("surface {t0:?} project {:?} zbuffer(stride {stride}) {:?} camera {:?} edt {:?}", t1 - t0, t2 - t1, t3 - t2, t4 - t3);
        }
    }
}
