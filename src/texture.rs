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

use ndarray::{Array2, Array3, ArrayView2, ArrayView3, Axis, Zip};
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

/// The surface of a displacement map: points (H, W, 3) in mm, outward unit normals
/// (H, W, 3) and which pixels have both (D finite and > 0, and a normal).
pub struct Surface {
    pub points: Array3<f64>,
    pub normals: Array3<f64>,
    pub valid: Array2<bool>,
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
    let mut points = Array3::<f64>::from_elem((h, w, 3), f64::NAN);
    let c = ellipsoid.centre;
    points.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(y, mut row)| {
        let lat = grid.lat(y as f64);
        for x in 0..w {
            let d = displacement[[y, x]];
            if d.is_finite() && d > 0.0 {
                let v = ellipsoid.direction(grid.lon(x as f64), lat);
                for k in 0..3 {
                    row[[x, k]] = c[k] + d as f64 * v[k];
                }
            }
        }
    });
    let has = |y: usize, x: usize| points[[y, x, 0]].is_finite();
    let at = |y: usize, x: usize| [points[[y, x, 0]], points[[y, x, 1]], points[[y, x, 2]]];
    let mut normals = Array3::<f64>::from_elem((h, w, 3), f64::NAN);
    let mut valid = Array2::<bool>::from_elem((h, w), false);
    normals.axis_iter_mut(Axis(0)).into_par_iter().zip(valid.axis_iter_mut(Axis(0))).enumerate().for_each(
        |(y, (mut nrow, mut vrow))| {
            for x in 0..w {
                if !has(y, x) {
                    continue;
                }
                let tangent = |a: Option<(usize, usize)>, b: Option<(usize, usize)>| -> Option<[f64; 3]> {
                    let a = a.filter(|&(yy, xx)| has(yy, xx)).unwrap_or((y, x));
                    let b = b.filter(|&(yy, xx)| has(yy, xx)).unwrap_or((y, x));
                    if a == b {
                        return None;
                    }
                    let (pa, pb) = (at(a.0, a.1), at(b.0, b.1));
                    Some([pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]])
                };
                let tx = tangent(x.checked_sub(1).map(|xx| (y, xx)), (x + 1 < w).then_some((y, x + 1)));
                let ty = tangent(y.checked_sub(1).map(|yy| (yy, x)), (y + 1 < h).then_some((y + 1, x)));
                let (Some(tx), Some(ty)) = (tx, ty) else { continue };
                // Columns run towards the face's left and rows downwards, so ty x tx points out.
                let n = [ty[1] * tx[2] - ty[2] * tx[1], ty[2] * tx[0] - ty[0] * tx[2], ty[0] * tx[1] - ty[1] * tx[0]];
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if len > 0.0 && len.is_finite() {
                    for k in 0..3 {
                        nrow[[x, k]] = n[k] / len;
                    }
                    vrow[x] = true;
                }
            }
        },
    );
    Ok(Surface { points, normals, valid })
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

/// The depth of the nearest surface at each camera pixel: every triangle of the map's grid
/// (two per quad of valid pixels) rasterised at the pixel centres, depth interpolated
/// linearly in the image. Row-major (height, width); `f32::INFINITY` where nothing lands.
/// Triangles whose image bounding box exceeds `max_extent` pixels on a side are left out
/// (a sliver across the image from a point near the camera plane, never a face patch).
pub fn zbuffer(camera: &Camera, projected: &Array3<f64>, max_extent: f64) -> Array2<f32> {
    let (ch, cw) = (camera.height, camera.width);
    let depth: Vec<AtomicU32> = (0..ch * cw).map(|_| AtomicU32::new(EMPTY)).collect();
    let (h, w, _) = projected.dim();
    let vertex = |y: usize, x: usize| -> Option<[f64; 3]> {
        let z = projected[[y, x, 2]];
        z.is_finite().then(|| [projected[[y, x, 0]], projected[[y, x, 1]], z])
    };
    (0..h.saturating_sub(1)).into_par_iter().for_each(|y| {
        for x in 0..w - 1 {
            let (a, b, c, d) = (vertex(y, x), vertex(y, x + 1), vertex(y + 1, x), vertex(y + 1, x + 1));
            for tri in [[a, b, c], [c, b, d]] {
                if let [Some(p0), Some(p1), Some(p2)] = tri {
                    raster_triangle(&depth, cw, ch, p0, p1, p2, max_extent);
                }
            }
        }
    });
    Array2::from_shape_fn((ch, cw), |(v, u)| {
        let bits = depth[v * cw + u].load(Ordering::Relaxed);
        if bits == EMPTY {
            f32::INFINITY
        } else {
            f32::from_bits(bits)
        }
    })
}

#[allow(clippy::too_many_arguments)]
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
    // Inclusive edges with a little slack so that no pixel centre on a shared edge is lost.
    let eps = -1e-9 * area.abs();
    for v in v0 as usize..=v1 as usize {
        let pv = v as f64;
        for u in u0 as usize..=u1 as usize {
            let pu = u as f64;
            let w0 = ((p1[0] - pu) * (p2[1] - pv) - (p1[1] - pv) * (p2[0] - pu)) / area;
            let w1 = ((p2[0] - pu) * (p0[1] - pv) - (p2[1] - pv) * (p0[0] - pu)) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 * area.abs() < eps || w1 * area.abs() < eps || w2 * area.abs() < eps {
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
    let inf = f64::INFINITY;
    // Squared distance along each row to the nearest false pixel of that row.
    let mut g = Array2::<f64>::from_elem((h, w), inf);
    g.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(y, mut row)| {
        let f: Vec<f64> = (0..w).map(|x| if mask[[y, x]] { inf } else { 0.0 }).collect();
        let d = lower_envelope(&f);
        for x in 0..w {
            row[x] = d[x];
        }
    });
    let mut out = Array2::<f32>::zeros((h, w));
    out.axis_iter_mut(Axis(1)).into_par_iter().enumerate().for_each(|(x, mut col)| {
        let f: Vec<f64> = (0..h).map(|y| g[[y, x]]).collect();
        let d = lower_envelope(&f);
        for y in 0..h {
            col[y] = d[y].sqrt() as f32;
        }
    });
    out
}

/// min over q of (p - q)^2 + f(q), for every p (f may hold infinities).
fn lower_envelope(f: &[f64]) -> Vec<f64> {
    let n = f.len();
    let sources: Vec<usize> = (0..n).filter(|&q| f[q].is_finite()).collect();
    if sources.is_empty() {
        return vec![f64::INFINITY; n];
    }
    let mut v: Vec<usize> = Vec::with_capacity(sources.len());
    let mut z: Vec<f64> = Vec::with_capacity(sources.len() + 1);
    let intersect = |q: usize, p: usize| -> f64 {
        let (qf, pf) = (q as f64, p as f64);
        ((f[q] + qf * qf) - (f[p] + pf * pf)) / (2.0 * (qf - pf))
    };
    for &q in &sources {
        while let Some(&p) = v.last() {
            let s = intersect(q, p);
            if v.len() > 1 && s <= z[z.len() - 1] {
                v.pop();
                z.pop();
            } else {
                v.push(q);
                z.push(s);
                break;
            }
        }
        if v.is_empty() {
            v.push(q);
        }
    }
    // z[i] is where parabola v[i + 1] takes over from v[i].
    let mut d = vec![0.0; n];
    let mut k = 0;
    for (p, dp) in d.iter_mut().enumerate() {
        while k < z.len() && z[k] < p as f64 {
            k += 1;
        }
        let q = v[k];
        let diff = p as f64 - q as f64;
        *dp = diff * diff + f[q];
    }
    d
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

/// Samples one camera into the map of `surface` (see the module documentation).
pub fn camera_texture(
    surface: &Surface,
    image: ArrayView3<u8>,
    camera: &Camera,
    settings: &TextureSettings,
) -> Result<CameraTexture> {
    let settings = settings.validated()?;
    let (ih, iw, ic) = image.dim();
    if ic != 3 {
        return Err(Error::invalid("image", format!("expected 3 colour channels, got {ic}")));
    }
    if (iw, ih) != (camera.width, camera.height) {
        return Err(Error::invalid(
            "image",
            format!("is {iw}x{ih} pixels but the camera is calibrated for {}x{}", camera.width, camera.height),
        ));
    }
    let (h, w) = surface.valid.dim();
    // (u, v, z) of every surface point in this camera, NaN where it has none.
    let mut projected = Array3::<f64>::from_elem((h, w, 3), f64::NAN);
    projected.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(y, mut row)| {
        for x in 0..w {
            let p = [surface.points[[y, x, 0]], surface.points[[y, x, 1]], surface.points[[y, x, 2]]];
            if !p[0].is_finite() {
                continue;
            }
            if let Some(q) = camera.project(p) {
                row[[x, 0]] = q.u;
                row[[x, 1]] = q.v;
                row[[x, 2]] = q.z;
            }
        }
    });
    let zbuf = zbuffer(camera, &projected, 256.0);
    let lut = srgb_table();
    let eye = camera.centre();
    let mut texture = Array3::<f32>::zeros((h, w, 3));
    let mut angular = Array2::<f32>::zeros((h, w));
    let (cw, ch) = (camera.width, camera.height);
    texture.axis_iter_mut(Axis(0)).into_par_iter().zip(angular.axis_iter_mut(Axis(0))).enumerate().for_each(
        |(y, (mut trow, mut arow))| {
            for x in 0..w {
                if !surface.valid[[y, x]] {
                    continue;
                }
                let (u, v, z) = (projected[[y, x, 0]], projected[[y, x, 1]], projected[[y, x, 2]]);
                if !(z.is_finite() && u >= 0.0 && v >= 0.0 && u <= (cw - 1) as f64 && v <= (ch - 1) as f64) {
                    continue;
                }
                let p = [surface.points[[y, x, 0]], surface.points[[y, x, 1]], surface.points[[y, x, 2]]];
                let view = [eye[0] - p[0], eye[1] - p[1], eye[2] - p[2]];
                let dist = (view[0] * view[0] + view[1] * view[1] + view[2] * view[2]).sqrt();
                let cos = (0..3).map(|k| surface.normals[[y, x, k]] * view[k]).sum::<f64>() / dist;
                if cos <= settings.min_cos {
                    continue;
                }
                let u0 = (u.floor() as usize).min(cw.saturating_sub(2));
                let v0 = (v.floor() as usize).min(ch.saturating_sub(2));
                let u1 = (u0 + 1).min(cw - 1);
                let v1 = (v0 + 1).min(ch - 1);
                let nearest = [zbuf[[v0, u0]], zbuf[[v0, u1]], zbuf[[v1, u0]], zbuf[[v1, u1]]]
                    .into_iter()
                    .fold(f32::INFINITY, f32::min);
                if !(nearest.is_finite() && z <= nearest as f64 + settings.depth_tolerance) {
                    continue;
                }
                let (fu, fv) = ((u - u0 as f64) as f32, (v - v0 as f64) as f32);
                for k in 0..3 {
                    let s = |vv: usize, uu: usize| lut[image[[vv, uu, k]] as usize];
                    let top = s(v0, u0) * (1.0 - fu) + s(v0, u1) * fu;
                    let bottom = s(v1, u0) * (1.0 - fu) + s(v1, u1) * fu;
                    trow[[x, k]] = top * (1.0 - fv) + bottom * fv;
                }
                let a = (cos - settings.min_cos) / (1.0 - settings.min_cos);
                arow[x] = (a * a) as f32;
            }
        },
    );
    let covered = angular.mapv(|a| a > 0.0);
    let mut weight = angular;
    if settings.edge_ramp > 0.0 {
        let edge = distance_to_false(covered.view());
        Zip::from(&mut weight).and(&edge).par_for_each(|wt, &d| {
            if *wt > 0.0 {
                // A covered pixel is at least 1 from the edge; the ramp starts at 0 there.
                *wt *= smoothstep((d as f64 - 0.5) / settings.edge_ramp) as f32;
            }
        });
    }
    Ok(CameraTexture { texture, weight })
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
    if images.len() != cameras.len() {
        return Err(Error::invalid(
            "images",
            format!("got {} images for {} cameras", images.len(), cameras.len()),
        ));
    }
    let surf = surface(ellipsoid, grid, displacement)?;
    images.par_iter().zip(cameras.par_iter()).map(|(img, cam)| camera_texture(&surf, *img, cam, settings)).collect()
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
                (seed >> 33) % 7 != 0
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
