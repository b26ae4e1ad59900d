//! Displacement maps (paper §2.2): the distance along every pixel's ray from the ellipsoid
//! centre to the outermost surface, from a triangle mesh or from an unorganised point cloud.
//!
//! Meshes are rasterised in the (longitude, latitude) domain of the map: each triangle's
//! footprint there is a spherical triangle (central projection of a plane triangle onto the
//! scaled unit sphere), whose bounding box is found exactly from its vertices and the
//! latitude extremes of its great-circle edges. Every pixel centre in that box is then tested
//! against the triangle with its exact ray, in f64. Edge tests use the same cross products
//! (negated) on both triangles of a shared edge, so a closed mesh leaves no pixel
//! unhit between its triangles.
//!
//! All geometry is done in the ellipsoid's *scaled* local frame, `s = R (p - c) / radii`,
//! where the pixel rays are the unit vectors `u = (cos(lat) sin(lon), sin(lat),
//! cos(lat) cos(lon))`. The map is linear, so a ray parameter `t` there is the same along
//! the world ray `radii * u`, and the distance is `t |radii * u|`.

use ndarray::{Array2, ArrayView1, ArrayView2, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::ellipsoid::{Ellipsoid, Grid};
use crate::error::{Error, Result};

/// Rows of the map per parallel work unit. The result does not depend on it: each pixel
/// sees the triangles in index order whatever the banding.
const BAND_ROWS: usize = 4;

/// Triangles whose plane passes this close to the centre (relative to their size) are seen
/// edge on: their footprint is degenerate and they are skipped.
const EDGE_ON: f64 = 1e-12;

/// min and max without the NaN handling of `f64::min`/`max` (inputs here are finite or
/// infinite, never NaN), which costs several instructions each in the footprint loop.
#[inline]
fn lesser(a: f64, b: f64) -> f64 {
    if b < a {
        b
    } else {
        a
    }
}

#[inline]
fn greater(a: f64, b: f64) -> f64 {
    if b > a {
        b
    } else {
        a
    }
}

#[inline]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Per-column and per-row trigonometry of a grid, so that a pixel's scaled ray is
/// `(cos_lat[y] * sin_lon[x], sin_lat[y], cos_lat[y] * cos_lon[x])`.
pub(crate) struct RayTable {
    pub sin_lon: Vec<f64>,
    pub cos_lon: Vec<f64>,
    pub sin_lat: Vec<f64>,
    pub cos_lat: Vec<f64>,
    pub radii: [f64; 3],
}

impl RayTable {
    pub fn new(e: &Ellipsoid, g: &Grid) -> Self {
        let (sin_lon, cos_lon) = (0..g.width).map(|x| g.lon(x as f64).sin_cos()).unzip();
        let (sin_lat, cos_lat) = (0..g.height).map(|y| g.lat(y as f64).sin_cos()).unzip();
        RayTable { sin_lon, cos_lon, sin_lat, cos_lat, radii: e.radii }
    }

    /// The scaled-frame ray of pixel (x, y): a unit vector.
    #[inline]
    pub fn scaled(&self, x: usize, y: usize) -> [f64; 3] {
        let cl = self.cos_lat[y];
        [cl * self.sin_lon[x], self.sin_lat[y], cl * self.cos_lon[x]]
    }

    /// The world length of a unit step of `t` along the scaled ray `u`.
    #[inline]
    pub fn stretch(&self, u: [f64; 3]) -> f64 {
        let r = self.radii;
        ((r[0] * u[0]).powi(2) + (r[1] * u[1]).powi(2) + (r[2] * u[2]).powi(2)).sqrt()
    }
}

/// A vertex in the scaled frame and its fractional map position.
#[derive(Clone, Copy, Default)]
struct Projected {
    s: [f64; 3],
    /// |s|^2.
    norm2: f64,
    col: f64,
    row: f64,
    lon: f64,
    /// On the v2 axis: no longitude of its own.
    at_pole: bool,
}

/// Bound on the error of [`atan2`] in radians; footprints are widened by it.
const ATAN_ERROR: f64 = 1e-7;

/// atan2 to within [`ATAN_ERROR`] (about 2e-8 rad): octant reduction, then the Taylor
/// series of atan on |z| <= tan(pi/8) to z^15. A third of libm's cost; footprints only
/// need to be conservative, the exact ray test decides every pixel.
#[inline]
fn atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = if ay > ax { (ax, ay) } else { (ay, ax) };
    if hi == 0.0 {
        return 0.0;
    }
    let z = lo / hi;
    let (z, base) = if z > 0.414_213_562_373_095_1 { ((z - 1.0) / (z + 1.0), FRAC_PI_4) } else { (z, 0.0) };
    let z2 = z * z;
    let mut p = -1.0 / 15.0;
    for c in [1.0 / 13.0, -1.0 / 11.0, 1.0 / 9.0, -1.0 / 7.0, 1.0 / 5.0, -1.0 / 3.0, 1.0] {
        p = p * z2 + c;
    }
    let mut a = base + z * p;
    if ay > ax {
        a = FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = PI - a;
    }
    if y < 0.0 {
        -a
    } else {
        a
    }
}

fn project(e: &Ellipsoid, g: &Grid, p: [f64; 3]) -> Projected {
    let s = e.to_scaled_local(p);
    let across = s[0] * s[0] + s[2] * s[2];
    let lon = atan2(s[0], s[2]);
    let lat = atan2(s[1], across.sqrt());
    Projected {
        s,
        norm2: across + s[1] * s[1],
        col: g.col(lon),
        row: g.row(lat),
        lon,
        at_pole: across <= 1e-24 * s[1] * s[1],
    }
}

/// A triangle's footprint: at most two inclusive pixel boxes `[x0, x1, y0, y1]` (two when
/// it crosses the lon = +-pi seam, one on each side of the map).
type Footprint = [Option<[u32; 4]>; 2];

/// Where a triangle can touch the map; nothing if it is seen edge on or lies off the map.
///
/// The footprint is a spherical triangle. Unless it contains a pole, its longitudes are
/// those between its vertices' (each great-circle edge is monotonic in longitude and spans
/// less than pi), taken the short way round: across the seam if needed. A vertex at a pole
/// has no longitude of its own and is left out of that range. Its latitudes are those of
/// the vertices, widened where an edge's great circle bulges past both of its ends.
fn footprint(g: &Grid, v: [&Projected; 3]) -> Footprint {
    let (s0, s1, s2) = (v[0].s, v[1].s, v[2].s);
    let normal = cross([s1[0] - s0[0], s1[1] - s0[1], s1[2] - s0[2]], [s2[0] - s0[0], s2[1] - s0[1], s2[2] - s0[2]]);
    let volume = dot(s0, normal);
    let scale2 = 3.0 * dot(normal, normal) * (v[0].norm2 + v[1].norm2 + v[2].norm2);
    // Also refuses NaN.
    if volume * volume <= EDGE_ON * EDGE_ON * scale2 || volume.is_nan() {
        return [None, None];
    }
    let mut row_lo = lesser(lesser(v[0].row, v[1].row), v[2].row);
    let mut row_hi = greater(greater(v[0].row, v[1].row), v[2].row);
    for (pa, pb) in [(v[0], v[1]), (v[1], v[2]), (v[2], v[0])] {
        let (a, b) = (pa.s, pb.s);
        // The tangent's y component at each end, pointing along the arc from a to b.
        let ab = dot(a, b);
        let start = b[1] * pa.norm2 - ab * a[1];
        let end = ab * b[1] - pb.norm2 * a[1];
        if (start > 0.0 && end < 0.0) || (start < 0.0 && end > 0.0) {
            let n = cross(a, b);
            let top = atan2((n[0] * n[0] + n[2] * n[2]).sqrt(), n[1].abs());
            let row = g.row(if start > 0.0 { top } else { -top });
            row_lo = lesser(row_lo, row);
            row_hi = greater(row_hi, row);
        }
    }

    // Columns of the vertices off the poles, as they are and with the negative longitudes
    // moved up by 2 pi (for triangles across the seam).
    let pi = std::f64::consts::PI;
    let turn = 2.0 * pi * g.width as f64 / (g.extent.lon_max - g.extent.lon_min);
    let (mut lo, mut hi, mut lo2, mut hi2) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    let (mut lon_lo, mut lon_hi, mut lon_lo2, mut lon_hi2) = (lo, hi, lo, hi);
    for p in v {
        if !p.at_pole {
            let (lon2, col2) = if p.lon < 0.0 { (p.lon + 2.0 * pi, p.col + turn) } else { (p.lon, p.col) };
            (lon_lo, lon_hi) = (lesser(lon_lo, p.lon), greater(lon_hi, p.lon));
            (lo, hi) = (lesser(lo, p.col), greater(hi, p.col));
            (lon_lo2, lon_hi2) = (lesser(lon_lo2, lon2), greater(lon_hi2, lon2));
            (lo2, hi2) = (lesser(lo2, col2), greater(hi2, col2));
        }
    }
    let mut ranges: [Option<(f64, f64)>; 2] = [None, None];
    if lon_hi - lon_lo <= pi {
        ranges[0] = Some((lo, hi));
    } else if lon_hi2 - lon_lo2 <= pi {
        ranges[0] = Some((lo2, hi2));
        ranges[1] = Some((lo2 - turn, hi2 - turn));
    } else {
        // It contains a pole: every longitude, and latitude up to that pole.
        ranges[0] = Some((f64::NEG_INFINITY, f64::INFINITY));
        let (e0, e1, e2) = (cross(s1, s2), cross(s2, s0), cross(s0, s1));
        let inside = |u: [f64; 3]| {
            let b = [dot(u, e0), dot(u, e1), dot(u, e2)];
            b.iter().all(|&x| x >= 0.0) || b.iter().all(|&x| x <= 0.0)
        };
        if inside([0.0, 1.0, 0.0]) && volume * normal[1] > 0.0 {
            row_lo = f64::NEG_INFINITY;
        }
        if inside([0.0, -1.0, 0.0]) && volume * normal[1] < 0.0 {
            row_hi = f64::INFINITY;
        }
    }
    // Covers the approximate angles and rounding.
    let e = &g.extent;
    let px_per_rad = (g.width as f64 / (e.lon_max - e.lon_min)).max(g.height as f64 / (e.lat_max - e.lat_min));
    let margin = 1e-7 + 2.0 * ATAN_ERROR * px_per_rad;
    let (y0, y1) = pixel_span(row_lo - margin, row_hi + margin, g.height);
    ranges.map(|r| {
        let (c0, c1) = r?;
        let (x0, x1) = pixel_span(c0 - margin, c1 + margin, g.width);
        (x0 <= x1 && y0 <= y1).then_some([x0 as u32, x1 as u32, y0 as u32, y1 as u32])
    })
}

/// The pixel centres (integers) within [lo, hi], clipped to 0..n: (first, last), empty if
/// first > last. Written without `ceil`/`floor`, which are library calls on baseline x86-64.
#[inline]
fn pixel_span(lo: f64, hi: f64, n: usize) -> (i64, i64) {
    let top = n as f64;
    let lo = lesser(greater(lo, -1.0), top);
    let hi = lesser(greater(hi, -1.0), top);
    // For v in [-1, n]: floor(v) = trunc(v + 1) - 1 and ceil(v) = n - floor(n - v).
    let first = (n as i64 - ((top - lo + 1.0) as i64 - 1)).max(0);
    let last = ((hi + 1.0) as i64 - 1).min(n as i64 - 1);
    (first, last)
}

/// Checks (N, 3) vertices, (M, 3) faces and an optional (N,) confidence.
fn check_mesh(vertices: &ArrayView2<f64>, faces: &ArrayView2<i64>, confidence: Option<&ArrayView1<f32>>) -> Result<()> {
    if vertices.ncols() != 3 {
        return Err(Error::invalid("vertices", format!("expected shape (N, 3), got {:?}", vertices.shape())));
    }
    if faces.ncols() != 3 {
        return Err(Error::invalid("faces", format!("expected shape (M, 3), got {:?}", faces.shape())));
    }
    if vertices.nrows() == 0 {
        return Err(Error::invalid("vertices", "the mesh has no vertices"));
    }
    if faces.nrows() == 0 {
        return Err(Error::invalid("faces", "the mesh has no faces"));
    }
    if faces.nrows() > u32::MAX as usize || vertices.nrows() > u32::MAX as usize {
        return Err(Error::invalid("faces", "more than 2^32 faces or vertices"));
    }
    if let Some((i, v)) = vertices.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(Error::invalid(
            "vertices",
            format!("must be finite, found {v} in vertex {} (coordinate {})", i / 3, i % 3),
        ));
    }
    let n = vertices.nrows() as i64;
    if let Some((i, f)) = faces.iter().enumerate().find(|(_, &f)| f < 0 || f >= n) {
        return Err(Error::invalid(
            "faces",
            format!("face {} refers to vertex {f}, but there are only {n} vertices (valid: 0..{})", i / 3, n - 1),
        ));
    }
    if let Some(c) = confidence {
        if c.len() != vertices.nrows() {
            return Err(Error::invalid(
                "confidence",
                format!("expected one value per vertex ({}), got {}", vertices.nrows(), c.len()),
            ));
        }
        if let Some((i, v)) = c.iter().enumerate().find(|(_, v)| !(0.0..=1.0).contains(*v)) {
            return Err(Error::invalid("confidence", format!("must lie in [0, 1], found {v} at vertex {i}")));
        }
    }
    Ok(())
}

fn check_outputs(g: &Grid, d: &ArrayViewMut2<f32>, w: &ArrayViewMut2<f32>) -> Result<()> {
    for (name, shape) in [("displacement", d.shape()), ("confidence_out", w.shape())] {
        if shape != [g.height, g.width] {
            return Err(Error::invalid(
                name,
                format!("output must have the map's shape ({}, {}), got {shape:?}", g.height, g.width),
            ));
        }
    }
    Ok(())
}

/// The displacement map of a triangle mesh: for every pixel the distance along its unit
/// ray to the outermost intersection with the mesh, NaN where the ray misses it.
///
/// `vertices` (N, 3) in world mm; `faces` (M, 3) vertex indices; `confidence` an optional
/// per-vertex confidence in [0, 1], interpolated barycentrically at the hit (1 otherwise).
/// Writes `d_out` (NaN where no hit) and `w_out` (0 where no hit), both (H, W).
pub fn mesh_displacement_into(
    e: &Ellipsoid,
    g: &Grid,
    vertices: ArrayView2<f64>,
    faces: ArrayView2<i64>,
    confidence: Option<ArrayView1<f32>>,
    mut d_out: ArrayViewMut2<f32>,
    mut w_out: ArrayViewMut2<f32>,
) -> Result<()> {
    check_mesh(&vertices, &faces, confidence.as_ref())?;
    check_outputs(g, &d_out, &w_out)?;

    let mut projected = vec![Projected::default(); vertices.nrows()];
    projected.par_iter_mut().zip(vertices.axis_iter(Axis(0)).into_par_iter()).for_each(|(out, p)| {
        *out = project(e, g, [p[0], p[1], p[2]]);
    });

    let tris: Vec<[u32; 3]> = faces.outer_iter().map(|f| [f[0] as u32, f[1] as u32, f[2] as u32]).collect();
    let tri = |f: usize| -> [usize; 3] { tris[f].map(|i| i as usize) };
    let mut boxes: Vec<Footprint> = vec![[None, None]; faces.nrows()];
    boxes.par_iter_mut().enumerate().for_each(|(f, out)| {
        let [a, b, c] = tri(f);
        *out = footprint(g, [&projected[a], &projected[b], &projected[c]]);
    });

    // Bin triangles into row bands (counting sort: index order within each band).
    let bands = g.height.div_ceil(BAND_ROWS);
    let mut start = vec![0usize; bands + 1];
    for b in boxes.iter().flatten().flatten() {
        for band in (b[2] as usize / BAND_ROWS)..=(b[3] as usize / BAND_ROWS) {
            start[band + 1] += 1;
        }
    }
    for i in 0..bands {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut binned = vec![0usize; start[bands]];
    for (f, pair) in boxes.iter().enumerate() {
        for (k, b) in pair.iter().enumerate() {
            if let Some(b) = b {
                for band in (b[2] as usize / BAND_ROWS)..=(b[3] as usize / BAND_ROWS) {
                    binned[fill[band]] = (f << 1) | k;
                    fill[band] += 1;
                }
            }
        }
    }

    let rays = RayTable::new(e, g);
    let width = g.width;
    d_out
        .axis_chunks_iter_mut(Axis(0), BAND_ROWS)
        .into_par_iter()
        .zip(w_out.axis_chunks_iter_mut(Axis(0), BAND_ROWS))
        .enumerate()
        .for_each_init(
            || (Vec::<f64>::new(), Vec::<f32>::new()),
            |(best, conf), (band, (mut d_band, mut w_band))| {
                let y_first = band * BAND_ROWS;
                let rows = d_band.nrows();
                best.clear();
                best.resize(rows * width, f64::NEG_INFINITY);
                conf.clear();
                conf.resize(rows * width, 0.0);
                for &entry in &binned[start[band]..start[band + 1]] {
                    let f = entry >> 1;
                    let Some([x0, x1, y0, y1]) = boxes[f][entry & 1] else { continue };
                    let idx = tri(f);
                    let (s0, s1, s2) = (projected[idx[0]].s, projected[idx[1]].s, projected[idx[2]].s);
                    let (e0, e1, e2) = (cross(s1, s2), cross(s2, s0), cross(s0, s1));
                    let volume = dot(s0, e0);
                    let ya = (y0 as usize).max(y_first);
                    let yb = (y1 as usize).min(y_first + rows - 1);
                    let (x0, x1) = (x0 as usize, x1 as usize + 1);
                    let (sin_lon, cos_lon) = (&rays.sin_lon[x0..x1], &rays.cos_lon[x0..x1]);
                    for y in ya..yb + 1 {
                        let (sp, cp) = (rays.sin_lat[y], rays.cos_lat[y]);
                        let row = (y - y_first) * width;
                        // b_i = u . e_i with u = (cp sin_lon, sp, cp cos_lon).
                        let (a0, a1, a2) = (cp * e0[0], cp * e1[0], cp * e2[0]);
                        let (c0, c1, c2) = (cp * e0[2], cp * e1[2], cp * e2[2]);
                        let (k0, k1, k2) = (sp * e0[1], sp * e1[1], sp * e2[1]);
                        let best_row = &mut best[row + x0..row + x1];
                        let conf_row = &mut conf[row + x0..row + x1];
                        for (((&sl, &cl), best), conf) in sin_lon.iter().zip(cos_lon).zip(best_row.iter_mut()).zip(conf_row.iter_mut()) {
                            let b0 = a0 * sl + c0 * cl + k0;
                            let b1 = a1 * sl + c1 * cl + k1;
                            let b2 = a2 * sl + c2 * cl + k2;
                            let inside = (b0 >= 0.0 && b1 >= 0.0 && b2 >= 0.0) || (b0 <= 0.0 && b1 <= 0.0 && b2 <= 0.0);
                            if !inside {
                                continue;
                            }
                            let sum = b0 + b1 + b2;
                            if sum == 0.0 {
                                continue;
                            }
                            let t = volume / sum;
                            if t > 0.0 && t > *best {
                                *best = t;
                                *conf = match &confidence {
                                    Some(c) => {
                                        let v = (b0 * c[idx[0]] as f64 + b1 * c[idx[1]] as f64 + b2 * c[idx[2]] as f64) / sum;
                                        v.clamp(0.0, 1.0) as f32
                                    }
                                    None => 1.0,
                                };
                            }
                        }
                    }
                }
                for (r, (mut d_row, mut w_row)) in d_band.outer_iter_mut().zip(w_band.outer_iter_mut()).enumerate() {
                    let y = y_first + r;
                    let (best_row, conf_row) = (&best[r * width..(r + 1) * width], &conf[r * width..(r + 1) * width]);
                    for (x, ((d, w), (&t, &c))) in d_row.iter_mut().zip(w_row.iter_mut()).zip(best_row.iter().zip(conf_row)).enumerate() {
                        if t > 0.0 {
                            *d = (t * rays.stretch(rays.scaled(x, y))) as f32;
                            *w = c;
                        } else {
                            *d = f32::NAN;
                            *w = 0.0;
                        }
                    }
                }
            },
        );
    Ok(())
}

/// [`mesh_displacement_into`] into new (H, W) arrays `(D, W)`.
pub fn mesh_displacement(
    e: &Ellipsoid,
    g: &Grid,
    vertices: ArrayView2<f64>,
    faces: ArrayView2<i64>,
    confidence: Option<ArrayView1<f32>>,
) -> Result<(Array2<f32>, Array2<f32>)> {
    let mut d = Array2::<f32>::zeros((g.height, g.width));
    let mut w = Array2::<f32>::zeros((g.height, g.width));
    mesh_displacement_into(e, g, vertices, faces, confidence, d.view_mut(), w.view_mut())?;
    Ok((d, w))
}

/// Options of [`points_displacement`].
#[derive(Clone, Copy, Debug)]
pub struct SplatOptions {
    /// Points within this many pixels of a pixel centre contribute to it.
    pub radius_px: f64,
    /// Gaussian kernel width in pixels.
    pub sigma_px: f64,
    /// Points more than this far (mm) behind the outermost point along the pixel's ray
    /// belong to an inner layer and are ignored.
    pub layer_mm: f64,
}

impl Default for SplatOptions {
    fn default() -> Self {
        SplatOptions { radius_px: 1.5, sigma_px: 0.75, layer_mm: 4.0 }
    }
}

/// A point near a pixel: its distance from the centre, the offset of its direction from the
/// pixel's ray (radians, in the ray's tangent plane), its kernel weight and confidence.
struct Near {
    h: f64,
    u: f64,
    v: f64,
    kernel: f64,
    confidence: f64,
}

/// An orthonormal basis (t1, t2) perpendicular to the unit vector n (Duff et al. 2017).
#[inline]
fn tangent_basis(n: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let sign = 1f64.copysign(n[2]);
    let a = -1.0 / (sign + n[2]);
    let b = n[0] * n[1] * a;
    ([1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0]], [b, sign + n[1] * n[1] * a, -n[1]])
}

/// The displacement map of an unorganised point cloud with per-point confidence.
///
/// Each pixel gathers the points whose map position lies within `radius_px` of its centre
/// and keeps those within `layer_mm` of the outermost one. Seen from the centre the surface
/// is a distance function r(direction); each pixel fits it locally by weighted least
/// squares as linear in the direction's offset from the pixel's ray (weights: Gaussian in
/// pixel distance times confidence; a slight ridge on the slopes keeps one or two points
/// well posed), and D is that fit's value on the pixel's ray itself: the distance along
/// that ray, with slopes accounted for, and exact for any surface of constant distance.
/// It is clamped to the distances of the points used. W is the kernel-weighted mean
/// confidence of those points. Pixels with no point in reach get NaN and 0.
pub fn points_displacement_into(
    e: &Ellipsoid,
    g: &Grid,
    points: ArrayView2<f64>,
    confidence: Option<ArrayView1<f32>>,
    options: SplatOptions,
    mut d_out: ArrayViewMut2<f32>,
    mut w_out: ArrayViewMut2<f32>,
) -> Result<()> {
    if points.ncols() != 3 {
        return Err(Error::invalid("points", format!("expected shape (N, 3), got {:?}", points.shape())));
    }
    if points.nrows() == 0 {
        return Err(Error::invalid("points", "the cloud has no points"));
    }
    if let Some((i, v)) = points.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(Error::invalid("points", format!("must be finite, found {v} in point {}", i / 3)));
    }
    if let Some(c) = &confidence {
        if c.len() != points.nrows() {
            return Err(Error::invalid(
                "confidence",
                format!("expected one value per point ({}), got {}", points.nrows(), c.len()),
            ));
        }
        if let Some((i, v)) = c.iter().enumerate().find(|(_, v)| !(0.0..=1.0).contains(*v)) {
            return Err(Error::invalid("confidence", format!("must lie in [0, 1], found {v} at point {i}")));
        }
    }
    for (name, v) in [("radius_px", options.radius_px), ("sigma_px", options.sigma_px), ("layer_mm", options.layer_mm)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Error::invalid(name, format!("must be a positive number, got {v}")));
        }
    }
    if options.radius_px > 16.0 {
        return Err(Error::invalid("radius_px", format!("must be at most 16 pixels, got {}", options.radius_px)));
    }
    check_outputs(g, &d_out, &w_out)?;

    // Bin the points by nearest pixel, in a grid padded by the kernel's reach.
    let reach = options.radius_px.ceil() as i64;
    let (pw, ph) = (g.width as i64 + 2 * reach, g.height as i64 + 2 * reach);
    let mut projected = vec![Projected::default(); points.nrows()];
    projected.par_iter_mut().zip(points.axis_iter(Axis(0)).into_par_iter()).for_each(|(out, p)| {
        *out = project(e, g, [p[0], p[1], p[2]]);
    });
    let cell = |p: &Projected| -> Option<usize> {
        let cx = p.col.round() as i64 + reach;
        let cy = p.row.round() as i64 + reach;
        // Points at or behind the centre's plane of the map are not on any ray of it.
        (p.col.is_finite() && p.row.is_finite() && (0..pw).contains(&cx) && (0..ph).contains(&cy))
            .then(|| (cy * pw + cx) as usize)
    };
    let cells = (pw * ph) as usize;
    let mut start = vec![0usize; cells + 1];
    for p in &projected {
        if let Some(c) = cell(p) {
            start[c + 1] += 1;
        }
    }
    for i in 0..cells {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut order = vec![0u32; start[cells]];
    for (i, p) in projected.iter().enumerate() {
        if let Some(c) = cell(p) {
            order[fill[c]] = i as u32;
            fill[c] += 1;
        }
    }

    let rays = RayTable::new(e, g);
    let axes = e.axes;
    let centre = e.centre;
    let local = |i: usize| -> [f64; 3] {
        let d = [points[[i, 0]] - centre[0], points[[i, 1]] - centre[1], points[[i, 2]] - centre[2]];
        [dot(axes[0], d), dot(axes[1], d), dot(axes[2], d)]
    };
    let r2 = options.radius_px * options.radius_px;
    let inv_two_sigma2 = 0.5 / (options.sigma_px * options.sigma_px);
    // One pixel's angular size, for the scale of the across-ray coordinates.
    let pixel_angle = ((g.extent.lon_max - g.extent.lon_min) / g.width as f64)
        .max((g.extent.lat_max - g.extent.lat_min) / g.height as f64);

    d_out.axis_iter_mut(Axis(0)).into_par_iter().zip(w_out.axis_iter_mut(Axis(0))).enumerate().for_each_init(
        Vec::<Near>::new,
        |near, (y, (mut d_row, mut w_row))| {
            for x in 0..g.width {
                let su = rays.scaled(x, y);
                let r = rays.radii;
                let dir = [r[0] * su[0], r[1] * su[1], r[2] * su[2]];
                let len = dot(dir, dir).sqrt();
                let v = [dir[0] / len, dir[1] / len, dir[2] / len];
                let (t1, t2) = tangent_basis(v);
                near.clear();
                let mut h_max = f64::NEG_INFINITY;
                for cy in (y as i64)..=(y as i64 + 2 * reach) {
                    let row_base = cy * pw;
                    let c0 = (row_base + x as i64) as usize;
                    let c1 = (row_base + x as i64 + 2 * reach) as usize;
                    for &i in &order[start[c0]..start[c1 + 1]] {
                        let p = &projected[i as usize];
                        let (dx, dy) = (p.col - x as f64, p.row - y as f64);
                        let dist2 = dx * dx + dy * dy;
                        if dist2 > r2 {
                            continue;
                        }
                        let q = local(i as usize);
                        let h = dot(q, q).sqrt();
                        if dot(q, v) <= 0.0 {
                            continue;
                        }
                        let c = confidence.as_ref().map_or(1.0, |c| c[i as usize] as f64);
                        if c > 0.0 {
                            h_max = h_max.max(h);
                            let k = (-dist2 * inv_two_sigma2).exp();
                            near.push(Near { h, u: dot(q, t1) / h, v: dot(q, t2) / h, kernel: k, confidence: c });
                        }
                    }
                }
                if !h_max.is_finite() {
                    d_row[x] = f32::NAN;
                    w_row[x] = 0.0;
                    continue;
                }
                let scale = 1.0 / pixel_angle;
                let floor = h_max - options.layer_mm;
                // Weighted normal equations of h = a + b u + c w, with (u, w) in pixels.
                let (mut s, mut su_, mut sw, mut suu, mut suw, mut sww) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
                let (mut sh, mut suh, mut swh) = (0.0, 0.0, 0.0);
                let (mut kernel, mut kernel_conf) = (0.0, 0.0);
                let (mut h_lo, mut h_hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for p in near.iter() {
                    let (h, k, c) = (p.h, p.kernel, p.confidence);
                    if h < floor {
                        continue;
                    }
                    let w = k * c;
                    let (u, wv) = (p.u * scale, p.v * scale);
                    let dh = h - h_max;
                    s += w;
                    su_ += w * u;
                    sw += w * wv;
                    suu += w * u * u;
                    suw += w * u * wv;
                    sww += w * wv * wv;
                    sh += w * dh;
                    suh += w * u * dh;
                    swh += w * wv * dh;
                    kernel += k;
                    kernel_conf += k * c;
                    h_lo = h_lo.min(h);
                    h_hi = h_hi.max(h);
                }
                let ridge = 1e-3 * s;
                let m = [[s, su_, sw], [su_, suu + ridge, suw], [sw, suw, sww + ridge]];
                let rhs = [sh, suh, swh];
                let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                    + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
                let a = if det.abs() > 0.0 {
                    // Cramer's rule for the intercept only.
                    let num = rhs[0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (rhs[1] * m[2][2] - m[1][2] * rhs[2])
                        + m[0][2] * (rhs[1] * m[2][1] - m[1][1] * rhs[2]);
                    num / det
                } else {
                    sh / s
                };
                let h = (h_max + a).clamp(h_lo, h_hi);
                d_row[x] = h as f32;
                w_row[x] = (kernel_conf / kernel).clamp(0.0, 1.0) as f32;
            }
        },
    );
    Ok(())
}

/// [`points_displacement_into`] into new (H, W) arrays `(D, W)`.
pub fn points_displacement(
    e: &Ellipsoid,
    g: &Grid,
    points: ArrayView2<f64>,
    confidence: Option<ArrayView1<f32>>,
    options: SplatOptions,
) -> Result<(Array2<f32>, Array2<f32>)> {
    let mut d = Array2::<f32>::zeros((g.height, g.width));
    let mut w = Array2::<f32>::zeros((g.height, g.width));
    points_displacement_into(e, g, points, confidence, options, d.view_mut(), w.view_mut())?;
    Ok((d, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ellipsoid::Extent;
    use ndarray::{arr2, Array1};

    const ID: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

    /// An octahedron |x| + |y| + |z| = r around `c`, split into 8 faces per octant and then
    /// each face into 4, so that shared edges and vertices are exercised.
    fn octahedron(c: [f64; 3], r: f64) -> (Array2<f64>, Array2<i64>) {
        let corners = [[r, 0.0, 0.0], [-r, 0.0, 0.0], [0.0, r, 0.0], [0.0, -r, 0.0], [0.0, 0.0, r], [0.0, 0.0, -r]];
        let mut verts: Vec<[f64; 3]> = Vec::new();
        let mut faces: Vec<[i64; 3]> = Vec::new();
        for &a in &[0usize, 1] {
            for &b in &[2usize, 3] {
                for &z in &[4usize, 5] {
                    let (p, q, s) = (corners[a], corners[b], corners[z]);
                    let mid = |u: [f64; 3], v: [f64; 3]| [(u[0] + v[0]) / 2.0, (u[1] + v[1]) / 2.0, (u[2] + v[2]) / 2.0];
                    let pts = [p, q, s, mid(p, q), mid(q, s), mid(s, p)];
                    let base = verts.len() as i64;
                    verts.extend(pts.iter().map(|v| [v[0] + c[0], v[1] + c[1], v[2] + c[2]]));
                    for t in [[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]] {
                        faces.push([base + t[0], base + t[1], base + t[2]]);
                    }
                }
            }
        }
        let v = Array2::from_shape_vec((verts.len(), 3), verts.concat()).unwrap();
        let f = Array2::from_shape_vec((faces.len(), 3), faces.concat()).unwrap();
        (v, f)
    }

    #[test]
    fn octahedron_distances_are_exact_and_watertight() {
        let c = [3.0, -2.0, 1.0];
        let e = Ellipsoid::new(c, ID, [70.0, 110.0, 90.0]).unwrap();
        let g = Grid::new(Extent::new(-3.1, 3.1, -1.45, 1.45).unwrap(), 60, 90).unwrap();
        let (v, f) = octahedron(c, 100.0);
        let (d, w) = mesh_displacement(&e, &g, v.view(), f.view(), None).unwrap();
        for y in 0..g.height {
            for x in 0..g.width {
                let u = e.direction(g.lon(x as f64), g.lat(y as f64));
                let expected = 100.0 / (u[0].abs() + u[1].abs() + u[2].abs());
                assert!((d[[y, x]] as f64 - expected).abs() < 1e-4, "pixel ({y}, {x}): {} vs {expected}", d[[y, x]]);
                assert_eq!(w[[y, x]], 1.0);
            }
        }
    }

    #[test]
    fn outermost_layer_wins_and_confidence_is_interpolated() {
        let e = Ellipsoid::new([0.0; 3], ID, [100.0; 3]).unwrap();
        let g = Grid::new(Extent::new(-0.5, 0.5, -0.5, 0.5).unwrap(), 8, 8).unwrap();
        // Two big triangles facing the front at z = 50 and z = 80, in reverse order.
        let v = arr2(&[
            [-200.0, -200.0, 80.0],
            [200.0, -200.0, 80.0],
            [0.0, 300.0, 80.0],
            [-200.0, -200.0, 50.0],
            [200.0, -200.0, 50.0],
            [0.0, 300.0, 50.0],
        ]);
        let f = arr2(&[[3i64, 4, 5], [0, 1, 2]]);
        let conf = Array1::from(vec![0.5f32, 0.5, 0.5, 1.0, 1.0, 1.0]);
        let (d, w) = mesh_displacement(&e, &g, v.view(), f.view(), Some(conf.view())).unwrap();
        let u = e.direction(g.lon(3.0), g.lat(6.0));
        assert!((d[[6, 3]] as f64 - 80.0 / u[2]).abs() < 1e-4);
        assert!((w[[6, 3]] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn fast_atan2_is_within_its_bound() {
        let mut worst: f64 = 0.0;
        for i in 0..200_001 {
            let a = -3.2 + 6.4 * i as f64 / 200_000.0;
            for r in [1e-3, 1.0, 250.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                worst = worst.max((atan2(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(atan2(0.0, 0.0) == 0.0 && atan2(0.0, -1.0) == std::f64::consts::PI);
        assert!(worst < ATAN_ERROR / 2.0, "{worst}");
    }

    #[test]
    fn pixel_span_matches_ceil_and_floor() {
        for &(lo, hi) in &[(-3.0, 2.5), (0.0, 0.0), (0.2, 0.8), (1.0, 4.0), (3.5, 20.0), (-0.5, -0.1), (f64::NEG_INFINITY, f64::INFINITY)] {
            let expected = (lo.ceil().max(0.0) as i64, hi.floor().min(9.0) as i64);
            let got = pixel_span(lo, hi, 10);
            assert!(got == expected || (got.0 > got.1 && expected.0 > expected.1), "{lo} {hi}: {got:?} vs {expected:?}");
        }
    }

    #[test]
    fn refuses_bad_meshes() {
        let e = Ellipsoid::new([0.0; 3], ID, [100.0; 3]).unwrap();
        let g = Grid::new(Extent::new(-0.5, 0.5, -0.5, 0.5).unwrap(), 8, 8).unwrap();
        let (v, f) = octahedron([0.0; 3], 100.0);
        let mut bad = v.clone();
        bad[[2, 1]] = f64::INFINITY;
        assert!(mesh_displacement(&e, &g, bad.view(), f.view(), None).is_err());
        let mut past = f.clone();
        past[[0, 0]] = v.nrows() as i64;
        let err = mesh_displacement(&e, &g, v.view(), past.view(), None).unwrap_err().to_string();
        assert!(err.starts_with("faces:"), "{err}");
        assert!(mesh_displacement(&e, &g, v.view(), f.slice(ndarray::s![..0, ..]), None).is_err());
    }

    #[test]
    fn points_on_a_sphere_give_its_radius() {
        let e = Ellipsoid::new([1.0, 2.0, 3.0], ID, [100.0, 120.0, 90.0]).unwrap();
        // 0.01 rad pixels: a plane over the kernel is then within 0.01 mm of the sphere.
        let g = Grid::new(Extent::new(-0.2, 0.2, -0.16, 0.16).unwrap(), 32, 40).unwrap();
        // A dense deterministic spiral of points on the sphere of radius 95 around the centre.
        let n = 400_000;
        let mut pts = Array2::<f64>::zeros((n, 3));
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        for i in 0..n {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).sqrt();
            let a = golden * i as f64;
            let p = [r * a.cos(), z, r * a.sin()];
            for k in 0..3 {
                pts[[i, k]] = e.centre[k] + 95.0 * p[k];
            }
        }
        let (d, w) = points_displacement(&e, &g, pts.view(), None, SplatOptions::default()).unwrap();
        let mut worst: f64 = 0.0;
        for (dv, wv) in d.iter().zip(w.iter()) {
            assert!(dv.is_finite() && *wv == 1.0);
            worst = worst.max((*dv as f64 - 95.0).abs());
        }
        assert!(worst < 0.02, "worst error {worst} mm");
    }
}

#[cfg(test)]
mod profile {
    use super::*;
    use crate::ellipsoid::Extent;

    /// A face-sized 100k-triangle grid mesh mapped once: run under a profiler with
    /// `cargo test --release profile -- --ignored`.
    #[test]
    #[ignore]
    fn face_grid_once() {
        let n = 224;
        let mut v = Array2::<f64>::zeros((n * n, 3));
        for i in 0..n {
            for j in 0..n {
                let lon = (-80.0 + 160.0 * j as f64 / (n - 1) as f64).to_radians();
                let lat = (60.0 - 120.0 * i as f64 / (n - 1) as f64).to_radians();
                let r = 95.0 + 5.0 * (3.0 * lon).sin() * (2.0 * lat).cos();
                let u = [lat.cos() * lon.sin(), lat.sin(), lat.cos() * lon.cos()];
                for k in 0..3 {
                    v[[i * n + j, k]] = r * u[k];
                }
            }
        }
        let mut f = Vec::new();
        for i in 0..n - 1 {
            for j in 0..n - 1 {
                let (a, b, c, d) = (i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1);
                f.extend([a, c, b, b, c, d].map(|x| x as i64));
            }
        }
        let f = Array2::from_shape_vec((f.len() / 3, 3), f).unwrap();
        let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let e = Ellipsoid::new([0.0; 3], id, [75.0, 100.0, 95.0]).unwrap();
        let g = Grid::new(Extent::new(-100f64.to_radians(), 100f64.to_radians(), -75f64.to_radians(), 70f64.to_radians()).unwrap(), 512, 512).unwrap();
        let t = std::time::Instant::now();
        let (d, _) = mesh_displacement(&e, &g, v.view(), f.view(), None).unwrap();
        eprintln!("{:?}, {} hits", t.elapsed(), d.iter().filter(|x| x.is_finite()).count());
    }
}
