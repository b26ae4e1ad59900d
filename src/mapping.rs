//! Displacement maps (paper §2.2): the distance along every pixel's ray from the ellipsoid
//! centre to the outermost surface, from a triangle mesh or from an unorganised point cloud.
//!
//! Meshes are rasterised in the (longitude, latitude) domain of the map: each triangle's
//! footprint there is a spherical triangle (central projection of a plane triangle onto the
//! scaled unit sphere), whose bounding box is found exactly from its vertices and the
//! latitude extremes of its great-circle edges. Every pixel centre in that box is then tested
//! against the triangle with its exact ray, in f64. A triangle whose vertices' box (widened by
//! a bound on how far its edges can bulge in latitude) holds no pixel centre is dropped
//! before its planes are built: a third of a face mesh's triangles at 512x512. Edge tests
//! use the same cross products (negated) on both triangles of a shared edge, so a closed
//! mesh leaves no pixel unhit between its triangles.
//!
//! Triangles are processed in parallel blocks, footprint and ray tests together, with no
//! binning pass: each worker keeps its own frame of farthest hits, and the frames are
//! merged per pixel by the largest `t`, ties to the lowest face index. That is what one
//! pass in index order gives, so any number of threads gives the same bits.
//!
//! All geometry is done in the ellipsoid's *scaled* local frame, `s = R (p - c) / radii`,
//! where the pixel rays are the unit vectors `u = (cos(lat) sin(lon), sin(lat),
//! cos(lat) cos(lon))`. The map is linear, so a ray parameter `t` there is the same along
//! the world ray `radii * u`, and the distance is `t |radii * u|`.

use std::borrow::Cow;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};

use ndarray::{Array2, ArrayView1, ArrayView2, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::ellipsoid::{Ellipsoid, Grid};
use crate::error::{Error, Result};
use crate::fusion::{self, Combine};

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
    /// (sin, cos) of each column's longitude and each row's latitude.
    lon: Vec<[f64; 2]>,
    lat: Vec<[f64; 2]>,
    /// `stretch^2 = cos2_lat[y] * across2_lon[x] + up2_lat[y]`.
    across2_lon: Vec<f64>,
    cos2_lat: Vec<f64>,
    up2_lat: Vec<f64>,
}

impl RayTable {
    pub fn new(e: &Ellipsoid, g: &Grid) -> Self {
        let (sin_lon, cos_lon): (Vec<f64>, Vec<f64>) = (0..g.width).map(|x| g.lon(x as f64).sin_cos()).unzip();
        let (sin_lat, cos_lat): (Vec<f64>, Vec<f64>) = (0..g.height).map(|y| g.lat(y as f64).sin_cos()).unzip();
        let r = e.radii;
        let across2_lon = sin_lon.iter().zip(&cos_lon).map(|(s, c)| (r[0] * s).powi(2) + (r[2] * c).powi(2)).collect();
        let cos2_lat = cos_lat.iter().map(|c| c * c).collect();
        let up2_lat = sin_lat.iter().map(|s| (r[1] * s).powi(2)).collect();
        let lon = sin_lon.iter().zip(&cos_lon).map(|(&s, &c)| [s, c]).collect();
        let lat = sin_lat.iter().zip(&cos_lat).map(|(&s, &c)| [s, c]).collect();
        RayTable { sin_lon, cos_lon, sin_lat, cos_lat, radii: r, lon, lat, across2_lon, cos2_lat, up2_lat }
    }

    /// The scaled-frame ray of pixel (x, y): a unit vector.
    #[inline]
    pub fn scaled(&self, x: usize, y: usize) -> [f64; 3] {
        let cl = self.cos_lat[y];
        [cl * self.sin_lon[x], self.sin_lat[y], cl * self.cos_lon[x]]
    }
}

/// A vertex in the scaled frame and its fractional map position. `col` is NaN on the v2
/// axis (at a pole), which has no longitude of its own.
#[derive(Clone, Copy, Default)]
struct Projected {
    s: [f64; 3],
    col: f64,
    row: f64,
}

/// Bound on the error of [`atan2`] in radians; footprints are widened by it.
const ATAN_ERROR: f64 = 1e-7;

/// atan2 to within [`ATAN_ERROR`] (about 1.4e-8 rad): octant reduction, then the
/// polynomial of Abramowitz and Stegun 4.4.49 for atan on [0, 1]. One division and no
/// unpredictable branch; footprints only need to be conservative, the exact ray test
/// decides every pixel.
#[inline]
fn atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI};
    const C: [f64; 8] = [
        0.002_866_225_7,
        -0.016_165_736_7,
        0.042_909_613_8,
        -0.075_289_640_0,
        0.106_562_639_3,
        -0.142_088_994_4,
        0.199_935_508_5,
        -0.333_331_452_8,
    ];
    let (ax, ay) = (x.abs(), y.abs());
    let steep = ay > ax;
    let (lo, hi) = if steep { (ax, ay) } else { (ay, ax) };
    if hi == 0.0 {
        return 0.0;
    }
    let z = lo / hi;
    let z2 = z * z;
    let mut p = C[0];
    for c in &C[1..] {
        p = p * z2 + c;
    }
    let mut a = z + z * (z2 * p);
    if steep {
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

/// Fractional pixel positions of (lon, lat), as [`Grid::col`] and [`Grid::row`] but with
/// the divisions done once.
#[derive(Clone, Copy)]
struct PixelScale {
    col_per_rad: f64,
    col_at_zero: f64,
    row_per_rad: f64,
    row_at_zero: f64,
}

impl PixelScale {
    fn new(g: &Grid) -> Self {
        let e = &g.extent;
        let col_per_rad = g.width as f64 / (e.lon_max - e.lon_min);
        let row_per_rad = g.height as f64 / (e.lat_max - e.lat_min);
        PixelScale {
            col_per_rad,
            col_at_zero: -e.lon_min * col_per_rad - 0.5,
            row_per_rad,
            row_at_zero: e.lat_max * row_per_rad - 0.5,
        }
    }

    #[inline]
    fn col(&self, lon: f64) -> f64 {
        lon * self.col_per_rad + self.col_at_zero
    }

    #[inline]
    fn row(&self, lat: f64) -> f64 {
        self.row_at_zero - lat * self.row_per_rad
    }
}

#[inline(always)]
fn project(e: &Ellipsoid, axes: &[[f64; 3]; 3], scale: &PixelScale, p: [f64; 3]) -> Projected {
    // The scaled frame, with the radii folded into the axes (no divisions).
    let d = [p[0] - e.centre[0], p[1] - e.centre[1], p[2] - e.centre[2]];
    let s = [dot(axes[0], d), dot(axes[1], d), dot(axes[2], d)];
    let across = s[0] * s[0] + s[2] * s[2];
    let lat = atan2(s[1], across.sqrt());
    let col = if across <= 1e-24 * s[1] * s[1] { f64::NAN } else { scale.col(atan2(s[0], s[2])) };
    Projected { s, col, row: scale.row(lat) }
}

/// Projects every point in parallel; the index of the first non-finite coordinate if any.
/// The ellipsoid's axes divided by its radii: `dot(axes[k], p - c)` is the scaled frame.
fn scaled_axes(e: &Ellipsoid) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|k| e.axes[k].map(|a| a / e.radii[k]))
}

fn project_all(e: &Ellipsoid, g: &Grid, flat: &[f64]) -> (Vec<Projected>, Option<usize>) {
    let scale = PixelScale::new(g);
    let axes = scaled_axes(e);
    let bad = AtomicUsize::new(usize::MAX);
    // A spare buffer if there is one: fresh memory costs page faults on every call.
    let mut projected = SPARE_VERTICES.lock().ok().and_then(|mut spare| spare.pop()).unwrap_or_default();
    flat.par_chunks_exact(3)
        .enumerate()
        .with_min_len(4096)
        .map(|(i, p)| {
            // NaN for an infinite or NaN coordinate (and cheaper than three is_finite).
            if (p[0] * 0.0 + p[1] * 0.0 + p[2] * 0.0).is_nan() {
                bad.fetch_min(i, Ordering::Relaxed);
            }
            project(e, &axes, &scale, [p[0], p[1], p[2]])
        })
        .collect_into_vec(&mut projected);
    let bad = bad.into_inner();
    (projected, (bad != usize::MAX).then_some(bad))
}

/// The pixel centres (integers) within [lo, hi], clipped to 0..n: (first, last), empty if
/// first > last; it may take in centres up to 1e-6 outside. Rounds by the float adder
/// (`floor` and `ceil` are library calls on baseline x86-64, and saturating casts cost).
#[inline]
fn pixel_span(lo: f64, hi: f64, n: usize) -> (i64, i64) {
    // Adding 1.5 * 2^52 rounds to an integer in the low mantissa bits (|v| < 2^51).
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    const SLACK: f64 = 1e-6;
    let round = |v: f64| (v + MAGIC).to_bits() as i64 - MAGIC.to_bits() as i64;
    let top = n as f64;
    // Clamped so that empty spans come out as first > last.
    let lo = lesser(greater(lo, 0.0), top);
    let hi = lesser(greater(hi, -1.0), top - 1.0);
    let first = round(lo + (0.5 - SLACK));
    let last = round(hi - (0.5 - SLACK));
    (first, last)
}

/// Checks shapes and counts of (N, 3) vertices, (M, 3) faces and an optional (N,) confidence;
/// vertex values and face indices are checked on the way through.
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
    if faces.nrows() >= u32::MAX as usize || vertices.nrows() > u32::MAX as usize {
        return Err(Error::invalid("faces", "2^32 or more faces or vertices"));
    }
    if let Some(c) = confidence {
        if c.len() != vertices.nrows() {
            return Err(Error::invalid(
                "confidence",
                format!("expected one value per vertex ({}), got {}", vertices.nrows(), c.len()),
            ));
        }
        // A branch-free pass first (it vectorises), the search only if it fails.
        let all_in = match c.to_slice() {
            Some(s) => s.iter().fold(true, |ok, &v| ok & (0.0..=1.0).contains(&v)),
            None => c.iter().all(|v| (0.0..=1.0).contains(v)),
        };
        if !all_in {
            if let Some((i, v)) = c.iter().enumerate().find(|(_, v)| !(0.0..=1.0).contains(*v)) {
                return Err(Error::invalid("confidence", format!("must lie in [0, 1], found {v} at vertex {i}")));
            }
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

/// One worker's view of the map: per pixel the largest ray parameter `t` found so far (0:
/// no hit) and the triangle it came from.
struct Frame {
    t: Vec<f64>,
    tri: Vec<u32>,
    /// The confidence interpolated at that hit.
    w: Vec<f32>,
    /// The pixels (flat indices, whole rows) that may hold hits: t is 0 outside them.
    dirty: (usize, usize),
}

impl Frame {
    /// A cleared frame of `pixels`, reusing a spare one if there is.
    fn take(pixels: usize) -> Frame {
        let spare = SPARE_FRAMES.lock().ok().and_then(|mut spares| spares.pop());
        let mut frame = spare.unwrap_or(Frame { t: Vec::new(), tri: Vec::new(), w: Vec::new(), dirty: (0, 0) });
        if frame.t.len() == pixels {
            let (start, end) = frame.dirty;
            if start < end {
                frame.t[start..end].fill(0.0);
            }
        } else {
            frame.t.clear();
            frame.t.resize(pixels, 0.0);
        }
        frame.dirty = (usize::MAX, 0);
        // Read only where t > 0.
        frame.tri.resize(pixels, 0);
        frame.w.resize(pixels, 0.0);
        frame
    }

    /// Whether any of the pixels `span` may hold a hit.
    #[inline]
    fn touches(&self, span: &std::ops::Range<usize>) -> bool {
        self.dirty.0 < span.end && span.start < self.dirty.1
    }

    /// Keeps frames for the next call, up to [`SPARE_BUDGET`] bytes.
    fn give_back(frames: Vec<Frame>) {
        let Ok(mut spares) = SPARE_FRAMES.lock() else { return };
        let size = |f: &Frame| f.t.capacity() * 8 + f.tri.capacity() * 4 + f.w.capacity() * 4;
        let mut kept: usize = spares.iter().map(size).sum();
        for frame in frames {
            if kept + size(&frame) <= SPARE_BUDGET {
                kept += size(&frame);
                spares.push(frame);
            }
        }
    }
}

/// Vertex buffers kept between calls, as the frames (one per unit of a capture).
static SPARE_VERTICES: Mutex<Vec<Vec<Projected>>> = Mutex::new(Vec::new());

/// At most this many vertex buffers are kept.
const SPARE_VERTEX_BUFFERS: usize = 4;

/// Keeps a vertex buffer for the next call if it is not too large and there is room.
fn give_back_vertices(projected: Vec<Projected>) {
    if projected.capacity() * std::mem::size_of::<Projected>() > SPARE_BUDGET / SPARE_VERTEX_BUFFERS {
        return;
    }
    if let Ok(mut spare) = SPARE_VERTICES.lock() {
        if spare.len() < SPARE_VERTEX_BUFFERS {
            spare.push(projected);
        }
    }
}

/// Frames kept between calls, so that repeated maps do not fault in fresh memory.
static SPARE_FRAMES: Mutex<Vec<Frame>> = Mutex::new(Vec::new());

/// At most this many bytes of spare frames are kept.
const SPARE_BUDGET: usize = 64 << 20;

/// Triangles per parallel work unit.
const BLOCK: usize = 1024;

/// At most this many bytes of frames per call; workers beyond it share frames.
const FRAME_BUDGET: usize = 512 << 20;

/// What rasterising a triangle needs of the map.
struct Raster<'a> {
    rays: &'a RayTable,
    width: usize,
    height: usize,
    /// Columns per full turn of longitude.
    turn: f64,
    /// Widening of every footprint, in pixels, for the approximate angles and rounding.
    margin: f64,
    scale: PixelScale,
    rad_per_row: f64,
    rad_per_col: f64,
}

impl<'a> Raster<'a> {
    fn new(g: &Grid, rays: &'a RayTable) -> Self {
        let scale = PixelScale::new(g);
        let px_per_rad = scale.col_per_rad.max(scale.row_per_rad);
        Raster {
            rays,
            width: g.width,
            height: g.height,
            turn: 2.0 * std::f64::consts::PI * scale.col_per_rad,
            margin: 1e-7 + 2.0 * ATAN_ERROR * px_per_rad,
            rad_per_row: 1.0 / scale.row_per_rad,
            rad_per_col: 1.0 / scale.col_per_rad,
            scale,
        }
    }

    /// Intersects triangle `f` with the rays of every pixel in its footprint; a pixel takes
    /// the hit if it is farther out than the frame's (ties go to the lower index).
    ///
    /// The footprint is a spherical triangle. Unless it contains a pole, its longitudes are
    /// those between its vertices' (each great-circle edge is monotonic in longitude and
    /// spans less than pi), taken the short way round: across the seam if needed, which
    /// gives a box on each side of the map. A vertex at a pole has no longitude of its own
    /// and is left out of that range. Its latitudes are those of the vertices, widened where
    /// an edge's great circle bulges past both of its ends.
    #[inline]
    fn triangle(&self, f: u32, v: [&Projected; 3], conf: [f64; 3], frame: &mut Frame) {
        // Columns of the vertices off the poles (NaN is passed over).
        let lo = lesser(lesser(lesser(f64::INFINITY, v[0].col), v[1].col), v[2].col);
        let hi = greater(greater(greater(f64::NEG_INFINITY, v[0].col), v[1].col), v[2].col);
        let mut row_lo = lesser(lesser(v[0].row, v[1].row), v[2].row);
        let mut row_hi = greater(greater(v[0].row, v[1].row), v[2].row);
        let narrow = hi - lo <= 0.5 * self.turn;
        // Most triangles are about a pixel across and a third of them hold no pixel centre:
        // those are dropped before any plane is built.
        let poles = v[0].col.is_nan() || v[1].col.is_nan() || v[2].col.is_nan();
        if narrow && self.holds_no_centre((lo, hi), (row_lo, row_hi), poles) {
            return;
        }
        let (s0, s1, s2) = (v[0].s, v[1].s, v[2].s);
        // The planes through the centre and each edge: a ray u hits the triangle where the
        // u . e_i all have the sign of the volume, at t = volume / sum(u . e_i). A shared
        // edge gives exactly negated e on the triangle across it, so no ray falls between.
        let (e0, e1, e2) = (cross(s1, s2), cross(s2, s0), cross(s0, s1));
        let volume = dot(s0, e0);
        let normal = [e0[0] + e1[0] + e2[0], e0[1] + e1[1] + e2[1], e0[2] + e1[2] + e2[2]];
        let scale2 = 3.0 * dot(normal, normal) * (dot(s0, s0) + dot(s1, s1) + dot(s2, s2));
        if volume * volume <= EDGE_ON * EDGE_ON * scale2 || volume.is_nan() {
            return;
        }

        let mut bulge = |a: [f64; 3], b: [f64; 3], n: [f64; 3]| {
            // The y component of the arc's tangent at a and at b (n = a x b): (n x a)_y and
            // (b x n)_y. Of one sign, the arc passes its great circle's top (or bottom).
            let start = n[2] * a[0] - n[0] * a[2];
            let end = b[2] * n[0] - b[0] * n[2];
            if (start > 0.0 && end > 0.0) || (start < 0.0 && end < 0.0) {
                let top = atan2((n[0] * n[0] + n[2] * n[2]).sqrt(), n[1].abs());
                let row = self.scale.row(if start > 0.0 { top } else { -top });
                row_lo = lesser(row_lo, row);
                row_hi = greater(row_hi, row);
            }
        };
        bulge(s0, s1, e2);
        bulge(s1, s2, e0);
        bulge(s2, s0, e1);
        // Only rays on the side of the volume's sign can hit at t > 0: flip to make it
        // positive (exact, so shared edges still agree).
        let sign = if volume < 0.0 { -1.0 } else { 1.0 };
        let flip = |e: [f64; 3]| [sign * e[0], sign * e[1], sign * e[2]];
        let planes = Planes { e: [flip(e0), flip(e1), flip(e2)], volume: sign * volume, f, conf };
        if narrow {
            self.scan(&planes, (lo, hi), (row_lo, row_hi), frame);
        } else {
            self.wide(&planes, v, normal[1] * volume, (row_lo, row_hi), frame);
        }
    }

    /// Whether a footprint less than half a turn wide holds no pixel centre, from its
    /// vertices' columns and rows alone (`poles`: a vertex has no column).
    ///
    /// Its columns are those of the vertices. Its rows may go past the vertices' where an
    /// edge bulges: an edge spans at most `theta` radians (a path along a meridian, then a
    /// parallel), its latitude stays within `theta / 2` of an end's, and along a great
    /// circle `|lat''| <= |tan lat|` per unit arc length, so it rises at most
    /// `tan(lat) theta^2 / 8` above the line between its ends.
    #[inline]
    fn holds_no_centre(&self, cols: (f64, f64), rows: (f64, f64), poles: bool) -> bool {
        let m = self.margin;
        let (x0, x1) = pixel_span(cols.0 - m, cols.1 + m, self.width);
        if x0 > x1 {
            return true;
        }
        let (y0, y1) = pixel_span(rows.0 - m, rows.1 + m, self.height);
        if y0 <= y1 || poles {
            return false;
        }
        let sc = &self.scale;
        let theta = (rows.1 - rows.0) * self.rad_per_row + (cols.1 - cols.0) * self.rad_per_col;
        let lat_top = (sc.row_at_zero - rows.0) * self.rad_per_row;
        let lat_bottom = (sc.row_at_zero - rows.1) * self.rad_per_row;
        let reach = greater(lat_top.abs(), lat_bottom.abs()) + 0.5 * theta;
        if reach.is_nan() || reach >= 1.5 {
            return false;
        }
        // tan x < pi^2 x / (pi^2 - 4 x^2) on (0, pi/2) (Becker and Stark).
        const PI2: f64 = std::f64::consts::PI * std::f64::consts::PI;
        let tan = PI2 * reach / (PI2 - 4.0 * reach * reach);
        // Widened further by the margin, for the approximate angles of the exact bulge.
        let widen = 2.0 * m + 1e-9 + 1.01 * 0.125 * tan * theta * theta * sc.row_per_rad;
        let (y0, y1) = pixel_span(rows.0 - widen, rows.1 + widen, self.height);
        y0 > y1
    }

    /// A footprint more than half a turn wide between its vertices: across the seam (a
    /// box on each side), or round a pole (every longitude, latitudes up to the pole).
    #[cold]
    #[inline(never)]
    fn wide(&self, planes: &Planes, v: [&Projected; 3], facing: f64, rows: (f64, f64), frame: &mut Frame) {
        // Negative longitudes moved up a turn.
        let turn = self.turn;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for p in v {
            if !p.col.is_nan() {
                let col = if p.s[0] < 0.0 { p.col + turn } else { p.col };
                (lo, hi) = (lesser(lo, col), greater(hi, col));
            }
        }
        if hi - lo <= 0.5 * turn {
            self.scan(planes, (lo, hi), rows, frame);
            self.scan(planes, (lo - turn, hi - turn), rows, frame);
            return;
        }
        let [e0, e1, e2] = planes.e;
        let inside = |u: [f64; 3]| dot(u, e0) >= 0.0 && dot(u, e1) >= 0.0 && dot(u, e2) >= 0.0;
        let (mut row_lo, mut row_hi) = rows;
        if inside([0.0, 1.0, 0.0]) && facing > 0.0 {
            row_lo = f64::NEG_INFINITY;
        }
        if inside([0.0, -1.0, 0.0]) && facing < 0.0 {
            row_hi = f64::INFINITY;
        }
        self.scan(planes, (f64::NEG_INFINITY, f64::INFINITY), (row_lo, row_hi), frame);
    }

    /// Tests the pixels of a box of fractional (columns, rows), widened by the margin.
    #[inline]
    fn scan(&self, planes: &Planes, cols: (f64, f64), rows: (f64, f64), frame: &mut Frame) {
        let margin = self.margin;
        let (y0, y1) = pixel_span(rows.0 - margin, rows.1 + margin, self.height);
        let (x0, x1) = pixel_span(cols.0 - margin, cols.1 + margin, self.width);
        if x0 > x1 || y0 > y1 {
            return;
        }
        let [e0, e1, e2] = planes.e;
        let (volume, f, conf) = (planes.volume, planes.f, planes.conf);
        let width = self.width;
        let (x0, x1, y0, y1) = (x0 as usize, x1 as usize + 1, y0 as usize, y1 as usize + 1);
        frame.dirty = (frame.dirty.0.min(y0 * width), frame.dirty.1.max(y1 * width));
        let lons = &self.rays.lon[x0..x1];
        let lats = &self.rays.lat[y0..y1];
        let n = x1 - x0;
        for (y, &[sp, cp]) in (y0..).zip(lats) {
            let start = y * width + x0;
            let (t_row, tri_row) = (&mut frame.t[start..start + n], &mut frame.tri[start..start + n]);
            let w_row = &mut frame.w[start..start + n];
            // u . e_i with u = (cp sin_lon, sp, cp cos_lon).
            let (a0, a1, a2) = (cp * e0[0], cp * e1[0], cp * e2[0]);
            let (c0, c1, c2) = (cp * e0[2], cp * e1[2], cp * e2[2]);
            let (k0, k1, k2) = (sp * e0[1], sp * e1[1], sp * e2[1]);
            for (((&[sl, cl], best), tri), w) in lons.iter().zip(t_row.iter_mut()).zip(tri_row.iter_mut()).zip(w_row.iter_mut()) {
                let b0 = a0 * sl + c0 * cl + k0;
                let b1 = a1 * sl + c1 * cl + k1;
                let b2 = a2 * sl + c2 * cl + k2;
                if b0 >= 0.0 && b1 >= 0.0 && b2 >= 0.0 {
                    let sum = b0 + b1 + b2;
                    let t = volume / sum;
                    if sum > 0.0 && (t > *best || (t == *best && f < *tri)) {
                        *best = t;
                        *tri = f;
                        // The barycentric confidence: the b_i are the hit's barycentric
                        // coordinates times `sum` (1 exactly without confidence).
                        let c = (b0 * conf[0] + b1 * conf[1] + b2 * conf[2]) / sum;
                        *w = c.clamp(0.0, 1.0) as f32;
                    }
                }
            }
        }
    }
}

/// A triangle's edge planes, oriented so that the rays that hit it at t > 0 have
/// u . e_i >= 0 for all three, its volume (> 0) and its index.
struct Planes {
    e: [[f64; 3]; 3],
    volume: f64,
    f: u32,
    /// Its vertices' confidences.
    conf: [f64; 3],
}

/// One triangle mesh to map: `vertices` (N, 3) in world mm, `faces` (M, 3) vertex indices,
/// `confidence` an optional per-vertex confidence in [0, 1] (1 otherwise).
#[derive(Clone, Copy)]
pub struct MeshRef<'a> {
    pub vertices: ArrayView2<'a, f64>,
    pub faces: ArrayView2<'a, i64>,
    pub confidence: Option<ArrayView1<'a, f32>>,
}

/// A checked mesh ready to rasterise: flat faces, projected vertices, confidence as a slice.
struct Unit<'a> {
    faces: Cow<'a, [i64]>,
    projected: Vec<Projected>,
    confidence: Option<Cow<'a, [f32]>>,
}

impl<'a> Unit<'a> {
    fn prepare(e: &Ellipsoid, g: &Grid, mesh: &MeshRef<'a>) -> Result<Unit<'a>> {
        check_mesh(&mesh.vertices, &mesh.faces, mesh.confidence.as_ref())?;
        let vertex_flat: Cow<'a, [f64]> = match mesh.vertices.to_slice() {
            Some(v) => Cow::Borrowed(v),
            None => Cow::Owned(mesh.vertices.iter().copied().collect()),
        };
        let faces: Cow<'a, [i64]> = match mesh.faces.to_slice() {
            Some(f) => Cow::Borrowed(f),
            None => Cow::Owned(mesh.faces.iter().copied().collect()),
        };
        let (projected, bad_vertex) = project_all(e, g, &vertex_flat);
        if let Some(i) = bad_vertex {
            let (k, v) = (0..3).map(|k| (k, vertex_flat[3 * i + k])).find(|(_, v)| !v.is_finite()).unwrap_or((0, f64::NAN));
            return Err(Error::invalid("vertices", format!("must be finite, found {v} in vertex {i} (coordinate {k})")));
        }
        // As a slice: ndarray's indexing costs a few instructions a hit.
        let confidence = mesh.confidence.map(|c| match c.to_slice() {
            Some(s) => Cow::Borrowed(s),
            None => Cow::Owned(c.iter().copied().collect()),
        });
        Ok(Unit { faces, projected, confidence })
    }

    fn n_faces(&self) -> usize {
        self.faces.len() / 3
    }

    /// Keeps the vertex buffer for the next call.
    fn give_back(self) {
        give_back_vertices(self.projected);
    }
}

/// Rasterises every unit's triangles in one parallel pass over blocks of triangles of all
/// units, so that the work of several meshes is shared out as one. Returns each unit's
/// frames of farthest hits (at least one per unit with faces).
fn rasterise(g: &Grid, raster: &Raster, units: &[Unit]) -> Result<Vec<Vec<Frame>>> {
    let pixels = g.width * g.height;
    let k = units.len();
    let slots_wanted = rayon::current_num_threads().max(1);
    let slots_n = slots_wanted.min((FRAME_BUDGET / (16 * pixels * k.max(1))).max(1));
    let slots: Vec<Mutex<Vec<Option<Frame>>>> = (0..slots_n).map(|_| Mutex::new((0..k).map(|_| None).collect())).collect();
    let blocks: Vec<(usize, usize)> =
        units.iter().enumerate().flat_map(|(u, unit)| (0..unit.n_faces().div_ceil(BLOCK)).map(move |b| (u, b))).collect();
    let bad_face: Vec<AtomicUsize> = (0..k).map(|_| AtomicUsize::new(usize::MAX)).collect();
    blocks.par_iter().for_each(|&(u, block)| {
        let unit = &units[u];
        let slot = &slots[rayon::current_thread_index().unwrap_or(0) % slots_n];
        let mut guard = slot.lock().unwrap_or_else(PoisonError::into_inner);
        let frame = guard[u].get_or_insert_with(|| Frame::take(pixels));
        let first = block * BLOCK;
        let chunk = &unit.faces[3 * first..(3 * (first + BLOCK)).min(unit.faces.len())];
        let projected = &unit.projected;
        for (f, idx) in (first..).zip(chunk.chunks_exact(3)) {
            // Negative indices wrap to past the end.
            let vertex = |k: usize| projected.get(idx[k] as usize);
            match (vertex(0), vertex(1), vertex(2)) {
                (Some(a), Some(b), Some(c)) => {
                    let conf = unit.confidence.as_ref().map_or([1.0; 3], |w| [0, 1, 2].map(|k| w[idx[k] as usize] as f64));
                    raster.triangle(f as u32, [a, b, c], conf, frame)
                }
                _ => {
                    bad_face[u].fetch_min(f, Ordering::Relaxed);
                }
            }
        }
    });
    let mut per_unit: Vec<Vec<Frame>> = (0..k).map(|_| Vec::new()).collect();
    for slot in slots {
        for (u, frame) in slot.into_inner().unwrap_or_else(PoisonError::into_inner).into_iter().enumerate() {
            if let Some(frame) = frame {
                per_unit[u].push(frame);
            }
        }
    }
    for (u, bad) in bad_face.iter().enumerate() {
        let bad = bad.load(Ordering::Relaxed);
        if bad != usize::MAX {
            Frame::give_back(per_unit.into_iter().flatten().collect());
            let n = units[u].projected.len() as i64;
            let faces = &units[u].faces;
            let i = (0..3).map(|k| faces[3 * bad + k]).find(|&i| i < 0 || i >= n).unwrap_or(-1);
            return Err(Error::invalid(
                "faces",
                format!("face {bad} refers to vertex {i}, but there are only {n} vertices (valid: 0..{})", n - 1),
            ));
        }
    }
    if units.iter().zip(&per_unit).any(|(unit, frames)| unit.n_faces() > 0 && frames.is_empty()) {
        return Err(Error::Numerical("no triangle block ran".into()));
    }
    Ok(per_unit)
}

/// Reusable row buffers of the final pass.
#[derive(Default)]
struct RowBuffers {
    t: Vec<f64>,
    tri: Vec<u32>,
    hit_w: Vec<f32>,
    /// One unit's row and the fusion sums, for [`fused_mesh_displacement_into`].
    d: Vec<f32>,
    w: Vec<f32>,
    fused: Vec<fusion::Sums>,
}

/// Row `y` of one unit's map from its frames: the farthest hit over all frames (ties to the
/// lowest face index), as distance (NaN: no hit) and interpolated confidence (0: no hit).
/// Frames hold hits in any order; the pick is the same whatever frame found what.
#[allow(clippy::too_many_arguments)]
fn unit_row(
    rays: &RayTable,
    frames: &[Frame],
    y: usize,
    width: usize,
    buffers: &mut RowBuffers,
    d_row: &mut [f32],
    w_row: &mut [f32],
) {
    let span = y * width..(y + 1) * width;
    let mut touching = frames.iter().filter(|f| f.touches(&span));
    let Some(first) = touching.next() else {
        d_row.fill(f32::NAN);
        w_row.fill(0.0);
        return;
    };
    let Some(second) = touching.next() else {
        finish_row(rays, y, &first.t[span.clone()], &first.w[span], d_row, w_row);
        return;
    };
    buffers.t.clear();
    buffers.t.extend_from_slice(&first.t[span.clone()]);
    buffers.tri.clear();
    buffers.tri.extend_from_slice(&first.tri[span.clone()]);
    buffers.hit_w.clear();
    buffers.hit_w.extend_from_slice(&first.w[span.clone()]);
    for other in std::iter::once(second).chain(touching) {
        let theirs = other.t[span.clone()].iter().zip(&other.tri[span.clone()]).zip(&other.w[span.clone()]);
        for (((t, f), w), ((&t2, &f2), &w2)) in buffers.t.iter_mut().zip(buffers.tri.iter_mut()).zip(buffers.hit_w.iter_mut()).zip(theirs) {
            if t2 > *t || (t2 == *t && t2 > 0.0 && f2 < *f) {
                (*t, *f, *w) = (t2, f2, w2);
            }
        }
    }
    finish_row(rays, y, &buffers.t, &buffers.hit_w, d_row, w_row);
}

/// Distances and confidences of row `y` from its farthest hits.
fn finish_row(rays: &RayTable, y: usize, t_row: &[f64], hit_w: &[f32], d_row: &mut [f32], w_row: &mut [f32]) {
    let (cos2, up2) = (rays.cos2_lat[y], rays.up2_lat[y]);
    for ((d, &t), &across2) in d_row.iter_mut().zip(t_row).zip(&rays.across2_lon) {
        let distance = (t * (cos2 * across2 + up2).sqrt()) as f32;
        *d = if t > 0.0 { distance } else { f32::NAN };
    }
    for ((w, &t), &c) in w_row.iter_mut().zip(t_row).zip(hit_w) {
        *w = if t > 0.0 { c } else { 0.0 };
    }
}

/// Runs `row(y, d_row, w_row, buffers)` over the rows of two (H, W) outputs in parallel,
/// through a temporary row where an output is not contiguous.
fn for_each_row<F>(width: usize, d_out: &mut ArrayViewMut2<f32>, w_out: &mut ArrayViewMut2<f32>, row: F)
where
    F: Fn(usize, &mut [f32], &mut [f32], &mut RowBuffers) + Sync,
{
    d_out.axis_iter_mut(Axis(0)).into_par_iter().zip(w_out.axis_iter_mut(Axis(0))).enumerate().for_each_init(
        RowBuffers::default,
        |buffers, (y, (mut d_row, mut w_row))| match (d_row.as_slice_mut(), w_row.as_slice_mut()) {
            (Some(d), Some(w)) => row(y, d, w, buffers),
            _ => {
                let (mut d, mut w) = (vec![0.0; width], vec![0.0; width]);
                row(y, &mut d, &mut w, buffers);
                d_row.iter_mut().zip(d).for_each(|(o, v)| *o = v);
                w_row.iter_mut().zip(w).for_each(|(o, v)| *o = v);
            }
        },
    );
}

/// Prepares the meshes (checked and projected, in parallel) and the ray table.
fn prepare_units<'a>(e: &Ellipsoid, g: &Grid, meshes: &[MeshRef<'a>]) -> Result<(Vec<Unit<'a>>, RayTable)> {
    let (units, rays) =
        rayon::join(|| meshes.par_iter().map(|m| Unit::prepare(e, g, m)).collect::<Vec<_>>(), || RayTable::new(e, g));
    let mut ok = Vec::with_capacity(units.len());
    let mut error = None;
    for unit in units {
        match unit {
            Ok(u) => ok.push(u),
            Err(err) => {
                error.get_or_insert(err);
            }
        }
    }
    match error {
        Some(err) => {
            ok.into_iter().for_each(Unit::give_back);
            Err(err)
        }
        None => Ok((ok, rays)),
    }
}

/// The displacement map of a triangle mesh: for every pixel the distance along its unit
/// ray to the outermost intersection with the mesh, NaN where the ray misses it.
///
/// `vertices` (N, 3) in world mm; `faces` (M, 3) vertex indices; `confidence` an optional
/// per-vertex confidence in [0, 1], interpolated barycentrically at the hit (1 otherwise).
/// Writes `d_out` (NaN where no hit) and `w_out` (0 where no hit), both (H, W).
///
/// Work is split over blocks of triangles; each worker keeps its own (H, W) frame of
/// farthest hits (12 bytes a pixel), and the frames are merged per pixel by the largest
/// `t`, ties to the lowest triangle index: the same as one pass in index order, whatever
/// the number of threads. Frames and the vertex buffer are kept for the next call (up to
/// 64 MB of them), as fresh memory would cost page faults on every call.
pub fn mesh_displacement_into(
    e: &Ellipsoid,
    g: &Grid,
    vertices: ArrayView2<f64>,
    faces: ArrayView2<i64>,
    confidence: Option<ArrayView1<f32>>,
    mut d_out: ArrayViewMut2<f32>,
    mut w_out: ArrayViewMut2<f32>,
) -> Result<()> {
    check_outputs(g, &d_out, &w_out)?;
    let (units, rays) = prepare_units(e, g, &[MeshRef { vertices, faces, confidence }])?;
    let raster = Raster::new(g, &rays);
    // On an error the units are dropped: their buffers are freed, not kept for the next call.
    let frames = rasterise(g, &raster, &units)?;
    let unit_frames = &frames[0];
    for_each_row(g.width, &mut d_out, &mut w_out, |y, d, w, buffers| {
        unit_row(&rays, unit_frames, y, g.width, buffers, d, w);
    });
    Frame::give_back(frames.into_iter().flatten().collect());
    units.into_iter().for_each(Unit::give_back);
    Ok(())
}

/// Maps several meshes (the units of one capture) and fuses them by equation 1, as
/// [`mesh_displacement_into`] for each followed by [`crate::fusion::fuse_into`], bit for
/// bit, but in one parallel pass over all the meshes' triangles and one over the rows,
/// without the per-unit maps. A mesh with no faces contributes nothing.
pub fn fused_mesh_displacement_into(
    e: &Ellipsoid,
    g: &Grid,
    meshes: &[MeshRef],
    combine: Combine,
    mut d_out: ArrayViewMut2<f32>,
    mut w_out: ArrayViewMut2<f32>,
) -> Result<()> {
    check_outputs(g, &d_out, &w_out)?;
    for m in meshes {
        if m.faces.ncols() != 3 {
            return Err(Error::invalid("faces", format!("expected shape (M, 3), got {:?}", m.faces.shape())));
        }
    }
    let used: Vec<MeshRef> = meshes.iter().filter(|m| m.faces.nrows() > 0).copied().collect();
    let (units, rays) = prepare_units(e, g, &used)?;
    let raster = Raster::new(g, &rays);
    // On an error the units are dropped: their buffers are freed, not kept for the next call.
    let frames = rasterise(g, &raster, &units)?;
    let width = g.width;
    for_each_row(width, &mut d_out, &mut w_out, |y, d, w, buffers| {
        let mut acc = std::mem::take(&mut buffers.fused);
        acc.clear();
        acc.resize(width, (0.0, 0.0, 0.0));
        let (mut ud, mut uw) = (std::mem::take(&mut buffers.d), std::mem::take(&mut buffers.w));
        ud.resize(width, 0.0);
        uw.resize(width, 0.0);
        for unit_frames in &frames {
            unit_row(&rays, unit_frames, y, width, buffers, &mut ud, &mut uw);
            fusion::accumulate(&mut acc, &ud, &uw);
        }
        fusion::finish(&acc, combine, d, w);
        (buffers.fused, buffers.d, buffers.w) = (acc, ud, uw);
    });
    Frame::give_back(frames.into_iter().flatten().collect());
    units.into_iter().for_each(Unit::give_back);
    Ok(())
}

/// [`fused_mesh_displacement_into`] into new (H, W) arrays `(D, W)`.
pub fn fused_mesh_displacement(e: &Ellipsoid, g: &Grid, meshes: &[MeshRef], combine: Combine) -> Result<(Array2<f32>, Array2<f32>)> {
    let mut d = Array2::<f32>::zeros((g.height, g.width));
    let mut w = Array2::<f32>::zeros((g.height, g.width));
    fused_mesh_displacement_into(e, g, meshes, combine, d.view_mut(), w.view_mut())?;
    Ok((d, w))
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
    let scale = PixelScale::new(g);
    let axes = scaled_axes(e);
    let mut projected = vec![Projected::default(); points.nrows()];
    projected.par_iter_mut().zip(points.axis_iter(Axis(0)).into_par_iter()).for_each(|(out, p)| {
        *out = project(e, &axes, &scale, [p[0], p[1], p[2]]);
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

/// Test meshes shared by this module's tests and the profiling harness
/// `examples/profile_mapping.rs`; not part of the supported API (hidden from the docs).
#[doc(hidden)]
pub mod profiling {
    use ndarray::Array2;

    /// An n x n grid mesh over lon +-80, lat +-60 degrees at `radius(lon, lat)` (radians) round
    /// the origin: 2 (n - 1)^2 faces.
    pub fn grid_patch(n: usize, radius: impl Fn(f64, f64) -> f64) -> (Array2<f64>, Array2<i64>) {
        let mut v = Array2::<f64>::zeros((n * n, 3));
        for i in 0..n {
            for j in 0..n {
                let lon = (-80.0 + 160.0 * j as f64 / (n - 1) as f64).to_radians();
                let lat = (60.0 - 120.0 * i as f64 / (n - 1) as f64).to_radians();
                let r = radius(lon, lat);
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
        (v, Array2::from_shape_vec((f.len() / 3, 3), f).expect("whole triangles"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ellipsoid::Extent;
    use super::profiling::grid_patch;
    use ndarray::{arr2, Array1, ShapeBuilder};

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

    /// A grid mesh over part of a sphere of radius `r` round the origin: 2 (n - 1)^2 faces.
    fn sphere_patch(n: usize, r: f64) -> (Array2<f64>, Array2<i64>) {
        grid_patch(n, |_, _| r)
    }

    /// The confidence taken at the hit (from the scan's edge-plane values) against the
    /// barycentric interpolation recomputed afterwards from the winning triangle (the way
    /// it was done before): within 1e-6, and for most pixels bit for bit.
    #[test]
    fn confidence_at_the_hit_is_the_barycentric_interpolation() {
        let (v, f) = grid_patch(90, |lon, lat| 90.0 + 6.0 * (3.0 * lon).sin() * (2.0 * lat).cos());
        let c = Array1::from_iter((0..v.nrows()).map(|i| (0.5 + 0.45 * (0.37 * i as f64).sin()) as f32));
        let e = Ellipsoid::new([0.0; 3], ID, [90.0, 95.0, 85.0]).unwrap();
        let g = Grid::new(Extent::new(-1.2, 1.2, -0.9, 0.9).unwrap(), 200, 160).unwrap();
        let mesh = MeshRef { vertices: v.view(), faces: f.view(), confidence: Some(c.view()) };
        let (units, rays) = prepare_units(&e, &g, &[mesh]).unwrap();
        let frames = rasterise(&g, &Raster::new(&g, &rays), &units).unwrap();
        let unit = &units[0];
        let (mut hits, mut same) = (0, 0);
        // Every worker's frame (a pixel two of them hit is counted twice).
        let pixels = frames[0].iter().flat_map(|frame| (0..g.height * g.width).map(move |i| (frame, i)));
        for (frame, i) in pixels {
            let (x, y) = (i % g.width, i / g.width);
            {
                if frame.t[i] <= 0.0 {
                    continue;
                }
                let face = frame.tri[i] as usize;
                let idx = [0, 1, 2].map(|k| unit.faces[3 * face + k] as usize);
                let [s0, s1, s2] = idx.map(|k| unit.projected[k].s);
                let u = rays.scaled(x, y);
                let b = [dot(u, cross(s1, s2)), dot(u, cross(s2, s0)), dot(u, cross(s0, s1))];
                let old = ((b[0] * c[idx[0]] as f64 + b[1] * c[idx[1]] as f64 + b[2] * c[idx[2]] as f64) / (b[0] + b[1] + b[2]))
                    .clamp(0.0, 1.0) as f32;
                assert!((old - frame.w[i]).abs() <= 1e-6, "pixel ({x}, {y}): {} against {old}", frame.w[i]);
                hits += 1;
                same += usize::from(old == frame.w[i]);
            }
        }
        assert!(hits > 20_000 && same * 100 >= hits * 95, "{same} of {hits} bitwise");
    }

    #[test]
    fn any_thread_count_gives_the_same_bits_and_ties_go_to_the_lower_index() {
        let e = Ellipsoid::new([0.0; 3], ID, [75.0, 100.0, 95.0]).unwrap();
        let g = Grid::new(Extent::new(-1.6, 1.6, -1.2, 1.1).unwrap(), 96, 128).unwrap();
        // Several blocks of triangles, then the same mesh again with another confidence:
        // every hit is an exact tie, which the first copy must win.
        let (v, f) = sphere_patch(48, 95.0);
        let n = v.nrows();
        let first: Array1<f32> = v.outer_iter().map(|p| (0.5 + p[0] / 200.0) as f32).collect();
        let twice_v = ndarray::concatenate(Axis(0), &[v.view(), v.view()]).unwrap();
        let twice_f = ndarray::concatenate(Axis(0), &[f.view(), (&f + n as i64).view()]).unwrap();
        let both: Array1<f32> = first.iter().copied().chain(first.iter().map(|c| 1.0 - c)).collect();
        let (once_d, once_w) = mesh_displacement(&e, &g, v.view(), f.view(), Some(first.view())).unwrap();
        assert!(once_d.iter().filter(|d| d.is_finite()).count() > 1000);
        // Column-major inputs take the copying path, to the same result.
        let mut v_f = Array2::<f64>::zeros(v.raw_dim().f());
        v_f.assign(&v);
        let mut f_f = Array2::<i64>::zeros(f.raw_dim().f());
        f_f.assign(&f);
        let (d_f, w_f) = mesh_displacement(&e, &g, v_f.view(), f_f.view(), Some(first.view())).unwrap();
        assert!(d_f.iter().zip(&once_d).all(|(a, b)| a.to_bits() == b.to_bits()) && w_f == once_w);
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let (d, w) =
                pool.install(|| mesh_displacement(&e, &g, twice_v.view(), twice_f.view(), Some(both.view()))).unwrap();
            let bits = |a: &Array2<f32>| a.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&d), bits(&once_d), "{threads} threads");
            assert_eq!(bits(&w), bits(&once_w), "{threads} threads");
        }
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

    /// Small triangles and long slivers everywhere up to 80 degrees of latitude, whose
    /// edges bulge past their vertices' rows: every pixel whose ray is well inside one is
    /// hit, so the early rejection of empty footprints drops nothing it should keep.
    #[test]
    fn every_pixel_inside_a_small_or_sliver_triangle_is_hit() {
        let e = Ellipsoid::new([0.0; 3], ID, [100.0; 3]).unwrap();
        let g = Grid::new(Extent::new(-3.1, 3.1, -1.45, 1.45).unwrap(), 90, 64).unwrap();
        let px = 2.9 / 64.0;
        let mut seed = 12345u64;
        let mut uniform = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let at = |lon: f64, lat: f64, r: f64| [r * lat.cos() * lon.sin(), r * lat.sin(), r * lat.cos() * lon.cos()];
        let (mut inside_total, mut kept) = (0, 0);
        for i in 0..3000 {
            let lon = -3.0 + 6.0 * uniform();
            let lat = (-80.0 + 160.0 * uniform()).to_radians();
            // A third are slivers along a parallel: the widest bulge for their length.
            let size = px * if i % 3 == 0 { 2.0 + 8.0 * uniform() } else { 0.3 + 1.5 * uniform() };
            let wide = size / lat.cos().max(0.2);
            let corners = if i % 3 == 0 {
                [at(lon - wide, lat, 100.0), at(lon + wide, lat, 100.0), at(lon, lat - 0.05 * size * uniform(), 100.0)]
            } else {
                [0, 1, 2].map(|_| at(lon + wide * (uniform() - 0.5), lat + size * (uniform() - 0.5), 90.0 + 20.0 * uniform()))
            };
            let v = Array2::from_shape_vec((3, 3), corners.concat()).unwrap();
            let f = arr2(&[[0i64, 1, 2]]);
            let (d, _) = mesh_displacement(&e, &g, v.view(), f.view(), None).unwrap();
            let [a, b, c] = corners;
            let planes = [cross(b, c), cross(c, a), cross(a, b)];
            let volume = dot(a, planes[0]);
            let rays = RayTable::new(&e, &g);
            for y in 0..g.height {
                for x in 0..g.width {
                    let u = rays.scaled(x, y);
                    let well_inside = planes.iter().all(|p| volume.signum() * dot(u, *p) > 1e-9 * dot(*p, *p).sqrt());
                    if well_inside {
                        inside_total += 1;
                        assert!(d[[y, x]].is_finite(), "triangle {i}: pixel ({y}, {x}) inside but not hit");
                    }
                }
            }
            kept += d.iter().any(|d| d.is_finite()) as usize;
        }
        // Enough of both kinds to mean something.
        assert!(inside_total > 2000 && kept < 2900, "{inside_total} pixels inside, {kept} triangles hit");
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
