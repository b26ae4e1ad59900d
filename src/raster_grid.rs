//! Rendering a displacement map's surface straight from its grid, without building a mesh.
//!
//! The surface is exactly the mesh [`crate::mesh::map_to_mesh`] makes of the map (same
//! vertices `x = c + D v`, same cells split along the same diagonals, the same holes and
//! depth-jump cuts, the same area-weighted vertex normals, bitwise), but it is drawn from the
//! grid: each cell's corners are projected once, the cell is rejected as a whole when its
//! pixel box holds no pixel centre (most cells of a dense map), and triangles are identified
//! by `4 * cell + kind`, which orders them as `map_to_mesh` orders its faces. Shading is
//! deferred: the z-buffer keeps only (depth, triangle) per pixel, and each drawn pixel is
//! then shaded once with its perspective-correct barycentrics, the interpolated normal
//! (Lambert) and the map's own texture sampled bilinearly at the interpolated map position.
//!
//! The camera is a pinhole without distortion, so edges are straight in pixel space and are
//! tested there, at pixel centres `(c, r)` (OpenCV's convention), with the same canonical
//! edge functions and top-left rule as [`crate::render`]: shared edges are drawn once.
//! Visibility keeps per pixel the smallest `(depth as f32, triangle)` pair, which does not
//! depend on the order triangles are visited in: tasks of cell rows draw the cells whose box
//! holds a pixel centre into their thread's z-buffer of the whole view, and each band of image
//! rows is shaded from the smallest key of each pixel over the buffers, so the image is the
//! same for any number of threads. A cell whose box holds one pixel centre (most of them) is
//! tested at that centre without branches.
//! Shading gathers each row's drawn pixels in chunks of [`LANES`] and does their arithmetic
//! at once. The cell, normal, projection (done in the position pass, while the positions are
//! in cache) and shading passes are written without branches over structure-of-arrays rows
//! and also built for AVX2, chosen at run time; both builds do the same IEEE operations in
//! the same order (no fused multiply-add), so they give the same bits (tested). The large
//! buffers are kept between calls (see [`Scratch`]).

use std::mem::MaybeUninit;
use std::sync::{Mutex, OnceLock};

use ndarray::{Array3, ArrayView2, ArrayView3};
use rayon::prelude::*;

use crate::ellipsoid::{Ellipsoid, Grid};
use crate::error::{Error, Result};
use crate::render::Camera;

/// Corner offsets (dy, dx): top-left, top-right, bottom-left, bottom-right.
const CORNERS: [(usize, usize); 4] = [(0, 0), (0, 1), (1, 0), (1, 1)];
const TL: u8 = 0;
const TR: u8 = 1;
const BL: u8 = 2;
const BR: u8 = 3;
/// The four triangles a cell can hold, as `map_to_mesh` winds them (corner numbers):
/// 0 and 1 split along TL-BR, 2 and 3 along TR-BL; a cell with one corner missing keeps the
/// one of them that avoids it.
const KINDS: [[u8; 3]; 4] = [[TL, BL, BR], [TL, BR, TR], [TL, BL, TR], [TR, BL, BR]];
/// No pixel drawn.
const EMPTY: u64 = u64::MAX;

/// How a map's surface becomes triangles (as [`crate::mesh::MeshOptions`]).
#[derive(Clone, Copy, Debug)]
pub struct MapOptions {
    /// No triangle joins pixels whose displacements differ by more than this (mm).
    pub max_jump: f64,
    /// Pixels whose confidence is below this are holes.
    pub min_confidence: f32,
    /// Triangles with a vertex nearer to the camera than this (mm) are not drawn.
    pub near: f64,
}

impl Default for MapOptions {
    fn default() -> Self {
        MapOptions { max_jump: 5.0, min_confidence: 0.0, near: 1.0 }
    }
}

/// Lambert relighting: `albedo * (ambient + (1 - ambient) max(0, n . light))`.
#[derive(Clone, Copy, Debug)]
pub struct Shading {
    /// Unit direction towards the light in world coordinates; `None` shows the albedo.
    pub light: Option<[f64; 3]>,
    /// Ambient share in [0, 1].
    pub ambient: f32,
}

/// Three coordinates per vertex as three arrays.
type Soa = [Vec<f64>; 3];

/// One frame's surface, shared by all views: positions, triangles and vertex normals.
struct Surface {
    h: usize,
    w: usize,
    /// Vertex positions, structure of arrays (x, y, z).
    position: Soa,
    /// Whether each vertex exists.
    valid: Vec<bool>,
    /// Per cell (row-major over (H-1) x (W-1)): bit k set when triangle kind k exists.
    cells: Vec<u8>,
    normal: Vec<[f32; 3]>,
}

/// The buffers of one [`render_map`] call, kept between calls (every value is overwritten
/// before it is read, so nothing carries over but the memory). Fresh buffers of this size
/// cost page faults on every frame: about 3000 a frame and 4 ms of system time with 2
/// threads, as measured.
#[derive(Default)]
struct Scratch {
    position: Soa,
    valid: Vec<bool>,
    cells: Vec<u8>,
    normal: Vec<[f32; 3]>,
    /// Per view.
    proj: Vec<Vec<Projected>>,
    bounds: Vec<Vec<Bounds>>,
    /// One z-buffer per thread.
    keys: Vec<Vec<u64>>,
}

/// Buffers of finished calls; a call takes one (or makes a fresh one) and gives it back.
static SCRATCH: Mutex<Vec<Scratch>> = Mutex::new(Vec::new());

impl Scratch {
    fn take() -> Scratch {
        SCRATCH.lock().map(|mut pool| pool.pop()).ok().flatten().unwrap_or_default()
    }

    /// Gives back the buffers of `surface` and self; at most two sets are kept.
    fn give(mut self, surface: Surface) {
        self.position = surface.position;
        self.valid = surface.valid;
        self.cells = surface.cells;
        self.normal = surface.normal;
        if let Ok(mut pool) = SCRATCH.lock() {
            if pool.len() < 2 {
                pool.push(self);
            }
        }
    }
}

/// `v` resized to `n` values, its old values left (the caller overwrites every one).
fn reuse<T: Copy + Default>(mut v: Vec<T>, n: usize) -> Vec<T> {
    v.resize(n, T::default());
    v
}

#[inline]
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// The triangle kinds of a cell, exactly as `map_to_mesh`'s triangulation.
#[inline]
fn cell_mask(ok: [bool; 4], dz: [f64; 4], max_jump: f64) -> u8 {
    let (cands, n): ([u8; 2], usize) = match ok.iter().filter(|&&v| v).count() {
        4 => {
            if (dz[0] - dz[3]).abs() < (dz[1] - dz[2]).abs() {
                ([0, 1], 2)
            } else {
                ([2, 3], 2)
            }
        }
        3 => {
            let k = if !ok[0] {
                3
            } else if !ok[1] {
                0
            } else if !ok[2] {
                1
            } else {
                2
            };
            ([k, k], 1)
        }
        _ => return 0,
    };
    let mut mask = 0;
    for &k in &cands[..n] {
        let t = KINDS[k as usize];
        let (a, b, c) = (dz[t[0] as usize], dz[t[1] as usize], dz[t[2] as usize]);
        if a.max(b).max(c) - a.min(b).min(c) <= max_jump {
            mask |= 1 << k;
        }
    }
    mask
}

/// Marks a cell for [`cell_mask`] in [`cell_row`].
const NOT_FLAT: u8 = 0xff;

/// [`cell_row`], its AVX2 build when `avx2` (the same comparisons, the same cells).
#[inline(always)]
fn cell_row_dispatch(row: &mut [u8], top: &[bool], bottom: &[bool], dt: &[f32], db: &[f32], max_jump: f64, avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2 {
            // SAFETY: simd_available checked that the CPU has AVX2.
            unsafe { cell_row_avx2(row, top, bottom, dt, db, max_jump) };
            return;
        }
    }
    let _ = avx2;
    cell_row(row, top, bottom, dt, db, max_jump);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn cell_row_avx2(row: &mut [u8], top: &[bool], bottom: &[bool], dt: &[f32], db: &[f32], max_jump: f64) {
    cell_row(row, top, bottom, dt, db, max_jump);
}

/// One row of cells from the validity and displacement of its corner rows, without branches:
/// a cell with its four corners and a range of at most `max_jump` holds both triangles of the
/// diagonal `map_to_mesh` picks (the flatter one), a cell without corners none, and any other
/// is [`NOT_FLAT`], for [`cell_mask`].
#[inline(always)]
fn cell_row(row: &mut [u8], top: &[bool], bottom: &[bool], dt: &[f32], db: &[f32], max_jump: f64) {
    let n = row.len();
    let (t0, t1, b0, b1) = (&top[..n], &top[1..=n], &bottom[..n], &bottom[1..=n]);
    let (d0, d1, d2, d3) = (&dt[..n], &dt[1..=n], &db[..n], &db[1..=n]);
    for x in 0..n {
        let dz = [d0[x] as f64, d1[x] as f64, d2[x] as f64, d3[x] as f64];
        let (lo, hi) = (dz[0].min(dz[1]).min(dz[2]).min(dz[3]), dz[0].max(dz[1]).max(dz[2]).max(dz[3]));
        let all = t0[x] & t1[x] & b0[x] & b1[x];
        let none = !(t0[x] | t1[x] | b0[x] | b1[x]);
        // Both triangles span at most the cell's range: no cut (as cell_mask finds).
        let flat = if (dz[0] - dz[3]).abs() < (dz[1] - dz[2]).abs() { 0b11 } else { 0b1100 };
        row[x] = if all & (hi - lo <= max_jump) {
            flat
        } else if none {
            0
        } else {
            NOT_FLAT
        };
    }
}

/// The ellipsoid's numbers for one map row of [`position_row`]: radii, axes, centre and the
/// sine and cosine of the row's latitude.
struct Basis {
    r: [f64; 3],
    a: [[f64; 3]; 3],
    centre: [f64; 3],
    sp: f64,
    cp: f64,
}

/// [`position_row`], its AVX2 build when `avx2` (the same operations, the same bits).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn position_row_dispatch(o: [&mut [f64]; 3], ok: &mut [bool], d: &[f32], conf: Option<&[f32]>, min_conf: f32, sin_lon: &[f64], cos_lon: &[f64], b: &Basis, avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2 {
            // SAFETY: simd_available checked that the CPU has AVX2.
            unsafe { position_row_avx2(o, ok, d, conf, min_conf, sin_lon, cos_lon, b) };
            return;
        }
    }
    let _ = avx2;
    position_row(o, ok, d, conf, min_conf, sin_lon, cos_lon, b);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn position_row_avx2(o: [&mut [f64]; 3], ok: &mut [bool], d: &[f32], conf: Option<&[f32]>, min_conf: f32, sin_lon: &[f64], cos_lon: &[f64], b: &Basis) {
    position_row(o, ok, d, conf, min_conf, sin_lon, cos_lon, b);
}

/// One map row's vertices `c + D v` (0 where there is none) and whether each exists, without
/// branches (every vertex is computed, then kept or zeroed), so that it vectorises.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn position_row(o: [&mut [f64]; 3], ok: &mut [bool], d: &[f32], conf: Option<&[f32]>, min_conf: f32, sin_lon: &[f64], cos_lon: &[f64], b: &Basis) {
    match conf {
        Some(c) => position_body(o, ok, d, |x| c[x] >= min_conf, sin_lon, cos_lon, b),
        None => position_body(o, ok, d, |_| true, sin_lon, cos_lon, b),
    }
}

#[inline(always)]
fn position_body(o: [&mut [f64]; 3], ok: &mut [bool], d: &[f32], confident: impl Fn(usize) -> bool, sin_lon: &[f64], cos_lon: &[f64], b: &Basis) {
    let n = ok.len();
    let [ox, oy, oz] = o;
    let (ox, oy, oz, d, sin_lon, cos_lon) = (&mut ox[..n], &mut oy[..n], &mut oz[..n], &d[..n], &sin_lon[..n], &cos_lon[..n]);
    let (r, a, centre, sp, cp) = (b.r, b.a, b.centre, b.sp, b.cp);
    for x in 0..n {
        let dv = d[x];
        let good = dv.is_finite() & (dv > 0.0) & confident(x);
        ok[x] = good;
        // The same operations as map_to_mesh, so the vertices agree bitwise.
        let l = [r[0] * cp * sin_lon[x], r[1] * sp, r[2] * cp * cos_lon[x]];
        let v0 = l[0] * a[0][0] + l[1] * a[1][0] + l[2] * a[2][0];
        let v1 = l[0] * a[0][1] + l[1] * a[1][1] + l[2] * a[2][1];
        let v2 = l[0] * a[0][2] + l[1] * a[1][2] + l[2] * a[2][2];
        let scale = dv as f64 / (v0 * v0 + v1 * v1 + v2 * v2).sqrt();
        let p = [centre[0] + scale * v0, centre[1] + scale * v1, centre[2] + scale * v2];
        ox[x] = if good { p[0] } else { 0.0 };
        oy[x] = if good { p[1] } else { 0.0 };
        oz[x] = if good { p[2] } else { 0.0 };
    }
}

/// Rows of the map per task of the surface pass.
const SURFACE_BAND: usize = 16;

#[cfg(test)]
fn surface(e: &Ellipsoid, g: &Grid, d: ArrayView2<f32>, confidence: Option<ArrayView2<f32>>, options: &MapOptions) -> Surface {
    surface_in(e, g, d, confidence, options, &mut Scratch::default(), &[], &mut [], &mut [], None)
}

/// The surface, in buffers taken from `scratch`; also every vertex projected into each of
/// `cams` (into `proj[v]` and `bounds[v]`, resized) as [`project_into`] does, while the
/// vertex positions are still in cache.
#[allow(clippy::too_many_arguments)]
fn surface_in(
    e: &Ellipsoid,
    g: &Grid,
    d: ArrayView2<f32>,
    confidence: Option<ArrayView2<f32>>,
    options: &MapOptions,
    scratch: &mut Scratch,
    cams: &[Camera],
    proj: &mut [Vec<Projected>],
    bounds: &mut [Vec<Bounds>],
    clock: Option<&Clock>,
) -> Surface {
    let t0 = Clock::now(clock);
    let (h, w) = d.dim();
    let (cw, ch) = (w - 1, h - 1);
    let d = d.as_standard_layout();
    let d = d.as_slice().expect("standard layout");
    let conf = confidence.as_ref().map(|c| c.as_standard_layout());
    let conf = conf.as_ref().map(|c| c.as_slice().expect("standard layout"));
    let [px, py, pz] = std::mem::take(&mut scratch.position);
    let (mut px, mut py, mut pz) = (reuse(px, h * w), reuse(py, h * w), reuse(pz, h * w));
    let mut valid = reuse(std::mem::take(&mut scratch.valid), h * w);
    let (sin_lon, cos_lon): (Vec<f64>, Vec<f64>) = (0..w).map(|x| g.lon(x as f64).sin_cos()).unzip();
    let (r, a) = (e.radii, e.axes);
    let centre = e.centre;
    let min_conf = options.min_confidence;
    let band = SURFACE_BAND * w;
    let mut views: Vec<Vec<(&mut [Projected], &mut [Bounds])>> = (0..h.div_ceil(SURFACE_BAND)).map(|_| Vec::new()).collect();
    for (p, b) in proj.iter_mut().zip(bounds.iter_mut()) {
        p.resize(h * w, [0.0; 3]);
        b.resize(h * w, [0; 4]);
        for (slot, chunks) in views.iter_mut().zip(p.chunks_mut(band).zip(b.chunks_mut(band))) {
            slot.push(chunks);
        }
    }
    let avx2 = simd_available();
    let near = options.near;
    let bands = px.par_chunks_mut(band).zip(py.par_chunks_mut(band)).zip(pz.par_chunks_mut(band));
    bands.zip(valid.par_chunks_mut(band)).zip(views.into_par_iter()).enumerate().for_each(|(bi, ((((xb, yb), zb), ok_band), mut views))| {
        for (dy, ok) in ok_band.chunks_mut(w).enumerate() {
            let row = dy * w..(dy + 1) * w;
            let (ox, oy, oz) = (&mut xb[row.clone()], &mut yb[row.clone()], &mut zb[row]);
            let y = bi * SURFACE_BAND + dy;
            let (sp, cp) = g.lat(y as f64).sin_cos();
            let drow = &d[y * w..(y + 1) * w];
            let crow = conf.map(|c| &c[y * w..(y + 1) * w]);
            let basis = Basis { r, a, centre, sp, cp };
            position_row_dispatch([ox, oy, oz], ok, drow, crow, min_conf, &sin_lon, &cos_lon, &basis, avx2);
            for ((p, b), cam) in views.iter_mut().zip(cams) {
                project_dispatch(&mut p[dy * w..(dy + 1) * w], &mut b[dy * w..(dy + 1) * w], [ox, oy, oz], cam, near, avx2);
            }
        }
    });
    let t0 = Clock::lap(clock, Pass::Positions, t0);
    let mut cells = reuse(std::mem::take(&mut scratch.cells), ch * cw);
    let avx2 = simd_available();
    cells.par_chunks_mut(cw).enumerate().for_each(|(y, row)| {
        let (top, bottom) = (&valid[y * w..(y + 1) * w], &valid[(y + 1) * w..(y + 2) * w]);
        let (dt, db) = (&d[y * w..(y + 1) * w], &d[(y + 1) * w..(y + 2) * w]);
        cell_row_dispatch(row, top, bottom, dt, db, options.max_jump, avx2);
        // The cells that are not whole and flat (few): as map_to_mesh cuts them.
        for (x, cell) in row.iter_mut().enumerate() {
            if *cell == NOT_FLAT {
                let ok = [top[x], top[x + 1], bottom[x], bottom[x + 1]];
                let dz = [dt[x] as f64, dt[x + 1] as f64, db[x] as f64, db[x + 1] as f64];
                *cell = cell_mask(ok, dz, options.max_jump);
            }
        }
    });
    // Normals: each vertex sums its triangles' cross products in map_to_mesh's order (the
    // cell it is the bottom-right corner of, then bottom-left, top-right, top-left; kinds in
    // increasing order; absent kinds add an exact zero), so the normals agree bitwise. A band
    // of rows computes each cell row's cross products once.
    let t0 = Clock::lap(clock, Pass::Cells, t0);
    let mut normal = reuse(std::mem::take(&mut scratch.normal), h * w);
    let position = [px, py, pz];
    let avx2 = simd_available();
    normal.par_chunks_mut(SURFACE_BAND * w).enumerate().for_each(|(band, nrows)| {
        let y0 = band * SURFACE_BAND;
        normal_band(&position, &cells, &valid, w, h, centre, y0, nrows, avx2);
    });
    Clock::lap(clock, Pass::Normals, t0);
    Surface { h, w, position, valid, cells, normal }
}

/// Whether the AVX2 build of the surface pass can run (bitwise the same numbers).
fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One cell row's cross products, structure of arrays: `c[t * 3 + axis][1 + cx]` for the
/// cell's first triangle (`t = 0`: kind 0 or 2) and second (`t = 1`: kind 1 or 3), `+0.0`
/// for an absent one, and `-0.0` at index 0 and `w`, the cells beyond the border; `a[1 + cx]`
/// whether the cell is split along TL-BR (kinds 0 and 1). A cell holds the kinds of one
/// diagonal only, so two cross products per cell are all `map_to_mesh` sums for it.
struct CrossRow {
    c: Vec<Vec<f64>>,
    a: Vec<bool>,
}

impl CrossRow {
    fn new(w: usize) -> Self {
        let mut c = vec![vec![0.0; w + 1]; 6];
        for k in &mut c {
            k[0] = -0.0;
            k[w] = -0.0;
        }
        CrossRow { c, a: vec![false; w + 1] }
    }

    fn clear(&mut self) {
        for k in &mut self.c {
            let n = k.len();
            k[1..n - 1].iter_mut().for_each(|v| *v = 0.0);
        }
    }
}

/// Map row `y` of `position` (of width `w`).
#[inline(always)]
fn soa_row(position: &Soa, y: usize, w: usize) -> [&[f64]; 3] {
    [&position[0][y * w..(y + 1) * w], &position[1][y * w..(y + 1) * w], &position[2][y * w..(y + 1) * w]]
}

fn left(v: &[f64], n: usize) -> &[f64] {
    &v[..n]
}

fn right(v: &[f64], n: usize) -> &[f64] {
    &v[1..=n]
}

/// [`CrossRow`] of cell row with corner rows `top` and `bottom` (structure of arrays): the
/// same operations as `map_to_mesh` for each present kind, on corners picked by the diagonal.
#[inline(always)]
fn cross_row_soa(top: [&[f64]; 3], bottom: [&[f64]; 3], cells: &[u8], out: &mut CrossRow) {
    let cw = cells.len();
    let (tlx, tly, tlz) = (left(top[0], cw), left(top[1], cw), left(top[2], cw));
    let (trx, try_, trz) = (right(top[0], cw), right(top[1], cw), right(top[2], cw));
    let (blx, bly, blz) = (left(bottom[0], cw), left(bottom[1], cw), left(bottom[2], cw));
    let (brx, bry, brz) = (right(bottom[0], cw), right(bottom[1], cw), right(bottom[2], cw));
    let [c0, c1, c2, c3, c4, c5] = &mut out.c[..] else { unreachable!() };
    let (o0, o1, o2) = (&mut c0[1..=cw], &mut c1[1..=cw], &mut c2[1..=cw]);
    let (o3, o4, o5) = (&mut c3[1..=cw], &mut c4[1..=cw], &mut c5[1..=cw]);
    let diag = &mut out.a[1..=cw];
    for x in 0..cw {
        let tl = [tlx[x], tly[x], tlz[x]];
        let tr = [trx[x], try_[x], trz[x]];
        let bl = [blx[x], bly[x], blz[x]];
        let br = [brx[x], bry[x], brz[x]];
        let m = cells[x];
        let a = m & 0b11 != 0;
        // Kind 0: (bl - tl) x (br - tl); kind 2: (bl - tl) x (tr - tl).
        let first = cross(sub(bl, tl), sub(if a { br } else { tr }, tl));
        // Kind 1: (br - tl) x (tr - tl); kind 3: (bl - tr) x (br - tr).
        let (p, q, r) = if a { (br, tl, tr) } else { (bl, tr, br) };
        let second = cross(sub(p, q), sub(r, q));
        let (has1, has2) = (m & 0b0101 != 0, m & 0b1010 != 0);
        o0[x] = if has1 { first[0] } else { 0.0 };
        o1[x] = if has1 { first[1] } else { 0.0 };
        o2[x] = if has1 { first[2] } else { 0.0 };
        o3[x] = if has2 { second[0] } else { 0.0 };
        o4[x] = if has2 { second[1] } else { 0.0 };
        o5[x] = if has2 { second[2] } else { 0.0 };
        diag[x] = a;
    }
}

/// `v` if `keep`, else `+0.0`.
#[inline(always)]
fn kept(keep: bool, v: f64) -> f64 {
    if keep {
        v
    } else {
        0.0
    }
}

/// The unit normals of one map row from the cross products of the cell rows above and
/// below it, summed in `map_to_mesh`'s order (see [`surface`]), `sum` scratch of three rows.
/// Returns whether a valid vertex summed to zero (its normal is then left for the caller).
///
/// `map_to_mesh` adds an exact `+0.0` for each absent kind, to a sum that starts at `+0.0`
/// and so is never `-0.0`: an identity, which leaves out here the kinds of the other diagonal.
#[inline(always)]
fn normal_row(above: &CrossRow, below: &CrossRow, valid: &[bool], sum: &mut [Vec<f64>; 3], out: &mut [[f32; 3]]) -> bool {
    let w = out.len();
    let (a, b) = (&above.c, &below.c);
    let (aal, aar) = (&above.a[..w], &above.a[1..=w]);
    let (bal, bar) = (&below.a[..w], &below.a[1..=w]);
    // Cell x - 1 is at index x (`l`), cell x at index x + 1 (`r`).
    let l = |v| left(v, w);
    let r = |v| right(v, w);
    for (axis, s) in sum.iter_mut().enumerate() {
        let s = &mut s[..w];
        let (a1l, a2l, a1r, a2r) = (l(&a[axis]), l(&a[3 + axis]), r(&a[axis]), r(&a[3 + axis]));
        let (b1l, b2l, b1r, b2r) = (l(&b[axis]), l(&b[3 + axis]), r(&b[axis]), r(&b[3 + axis]));
        for x in 0..w {
            // Bottom-right corner of cell x - 1: kinds 0, 1, 3; bottom-left of cell x: 0, 2,
            // 3; top-right of the cell below-left: 1, 2, 3; top-left of the cell below: 0, 1, 2.
            let t = 0.0 + kept(aal[x], a1l[x]) + a2l[x] + a1r[x] + kept(!aar[x], a2r[x]);
            s[x] = t + kept(!bal[x], b1l[x]) + b2l[x] + b1r[x] + kept(bar[x], b2r[x]);
        }
    }
    let (sx, sy, sz) = (&sum[0][..w], &sum[1][..w], &sum[2][..w]);
    let valid = &valid[..w];
    let mut degenerate = false;
    for x in 0..w {
        let n = [sx[x], sy[x], sz[x]];
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        let (ok, nonzero) = (valid[x], len > 0.0);
        degenerate |= ok & !nonzero;
        out[x] = if ok & nonzero { [(n[0] / len) as f32, (n[1] / len) as f32, (n[2] / len) as f32] } else { [0.0; 3] };
    }
    degenerate
}

/// Normals of map rows `y0..` (`nrows`, whole rows of width `w`); `avx2` picks the AVX2
/// build of the same code (the same IEEE operations in the same order, so the same bits).
#[allow(clippy::too_many_arguments)]
fn normal_band(position: &Soa, cells: &[u8], valid: &[bool], w: usize, h: usize, centre: [f64; 3], y0: usize, nrows: &mut [[f32; 3]], avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2 {
            // SAFETY: the caller checked that the CPU has AVX2.
            unsafe { normal_band_avx2(position, cells, valid, w, h, centre, y0, nrows) };
            return;
        }
    }
    let _ = avx2;
    normal_band_body(position, cells, valid, w, h, centre, y0, nrows);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn normal_band_avx2(position: &Soa, cells: &[u8], valid: &[bool], w: usize, h: usize, centre: [f64; 3], y0: usize, nrows: &mut [[f32; 3]]) {
    normal_band_body(position, cells, valid, w, h, centre, y0, nrows);
}

/// The normals of a row's valid vertices whose summed cross products were zero (`out` zero
/// there): the direction from the ellipsoid's centre, as `map_to_mesh` gives them.
/// `start` is the row's first vertex index in `position`.
#[inline(always)]
fn radial_fallback(position: &Soa, valid: &[bool], start: usize, centre: [f64; 3], out: &mut [[f32; 3]]) {
    for (x, n) in out.iter_mut().enumerate() {
        if valid[x] && *n == [0.0; 3] {
            let i = start + x;
            let p = sub([position[0][i], position[1][i], position[2][i]], centre);
            let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            *n = [(p[0] / l) as f32, (p[1] / l) as f32, (p[2] / l) as f32];
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn normal_band_body(position: &Soa, cells: &[u8], valid: &[bool], w: usize, h: usize, centre: [f64; 3], y0: usize, nrows: &mut [[f32; 3]]) {
    let (cw, ch) = (w - 1, h - 1);
    let mut above = CrossRow::new(w);
    let mut below = CrossRow::new(w);
    let mut sum = [vec![0.0; w], vec![0.0; w], vec![0.0; w]];
    if y0 >= 1 {
        cross_row_soa(soa_row(position, y0 - 1, w), soa_row(position, y0, w), &cells[(y0 - 1) * cw..y0 * cw], &mut above);
    }
    for (dy, nrow) in nrows.chunks_mut(w).enumerate() {
        let y = y0 + dy;
        if y < ch {
            cross_row_soa(soa_row(position, y, w), soa_row(position, y + 1, w), &cells[y * cw..(y + 1) * cw], &mut below);
        } else {
            below.clear();
        }
        if normal_row(&above, &below, &valid[y * w..(y + 1) * w], &mut sum, nrow) {
            radial_fallback(position, &valid[y * w..(y + 1) * w], y * w, centre, nrow);
        }
        std::mem::swap(&mut above, &mut below);
    }
}

/// A vertex in a view: pixel position and 1 / z (0 when it cannot be drawn).
type Projected = [f32; 3];

/// A vertex's pixel position rounded both ways, as `[floor(u), -ceil(u), floor(v), -ceil(v)]`
/// with u and v clamped to [-1, 32768] first (which keeps every comparison with a pixel index
/// of the image), so that the pixel box of several vertices is their elementwise maximum:
/// `[last column, -first column, last row, -first row]`. A vertex that cannot be drawn is
/// all [`FAR`], so that no box made with it is ever empty.
type Bounds = [i32; 4];
const FAR: i32 = 1 << 20;

#[inline(always)]
fn floor_ceil(x: f32) -> (i32, i32) {
    let x = x.clamp(-1.0, 32768.0);
    let t = x as i32;
    let tf = t as f32;
    (t - i32::from(tf > x), t + i32::from(tf < x))
}

#[inline(always)]
fn bounds_of(p: Projected) -> Bounds {
    // Both computed and one picked, without a branch.
    let (fu, cu) = floor_ceil(p[0]);
    let (fv, cv) = floor_ceil(p[1]);
    if p[2] > 0.0 {
        [fu, -cu, fv, -cv]
    } else {
        [FAR; 4]
    }
}

#[inline(always)]
fn box_of(a: &Bounds, b: &Bounds) -> Bounds {
    [a[0].max(b[0]), a[1].max(b[1]), a[2].max(b[2]), a[3].max(b[3])]
}

#[cfg(test)]
fn project(s: &Surface, cam: &Camera, near: f64) -> (Vec<Projected>, Vec<Bounds>) {
    let (mut out, mut bounds) = (Vec::new(), Vec::new());
    project_into(s, cam, near, &mut out, &mut bounds);
    (out, bounds)
}

/// Every vertex projected into `out` (resized), its [`Bounds`] into `bounds`.
#[cfg(test)]
fn project_into(s: &Surface, cam: &Camera, near: f64, out: &mut Vec<Projected>, bounds: &mut Vec<Bounds>) {
    out.resize(s.h * s.w, [0.0; 3]);
    bounds.resize(s.h * s.w, [0; 4]);
    let avx2 = simd_available();
    let p = &s.position;
    project_dispatch(out, bounds, [&p[0], &p[1], &p[2]], cam, near, avx2);
}

/// [`project_chunk`], its AVX2 build when `avx2`.
#[inline(always)]
fn project_dispatch(o: &mut [Projected], b: &mut [Bounds], p: [&[f64]; 3], cam: &Camera, near: f64, avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2 {
            // SAFETY: simd_available checked that the CPU has AVX2.
            unsafe { project_chunk_avx2(o, b, p, cam, near) };
            return;
        }
    }
    let _ = avx2;
    project_chunk(o, b, p, cam, near);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn project_chunk_avx2(o: &mut [Projected], b: &mut [Bounds], p: [&[f64]; 3], cam: &Camera, near: f64) {
    project_chunk(o, b, p, cam, near);
}

/// Projects vertices `p` into `o` and their [`Bounds`] into `b`; without branches, so that it
/// vectorises (the values where `z <= near` are computed and dropped).
#[inline(always)]
fn project_chunk(o: &mut [Projected], b: &mut [Bounds], p: [&[f64]; 3], cam: &Camera, near: f64) {
    let (r, t) = (cam.rotation, cam.translation);
    let n = o.len();
    let (o, b, px, py, pz) = (&mut o[..n], &mut b[..n], &p[0][..n], &p[1][..n], &p[2][..n]);
    let vertex = |p: [f64; 3]| {
        let z = r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + t[2];
        let x = (r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + t[0]) / z;
        let y = (r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + t[1]) / z;
        let v = [(cam.fx * x + cam.skew * y + cam.cx) as f32, (cam.fy * y + cam.cy) as f32, (1.0 / z) as f32];
        let v = if z > near { v } else { [0.0; 3] };
        (v, bounds_of(v))
    };
    // Chunks of LANES vertices through local arrays, which vectorises (interleaved stores
    // straight into `o` and `b` do not); the rest one by one, the same arithmetic.
    let whole = n - n % LANES;
    for i in (0..whole).step_by(LANES) {
        let mut v = [[0f32; 3]; LANES];
        let mut bb = [[0i32; 4]; LANES];
        for l in 0..LANES {
            (v[l], bb[l]) = vertex([px[i + l], py[i + l], pz[i + l]]);
        }
        o[i..i + LANES].copy_from_slice(&v);
        b[i..i + LANES].copy_from_slice(&bb);
    }
    for i in whole..n {
        (o[i], b[i]) = vertex([px[i], py[i], pz[i]]);
    }
}

/// One edge for the raster test: `raw(p) = d x (p - a)` from its endpoint of lower map index
/// `a` along `d` (the same numbers for both triangles sharing it; f32 inputs make the
/// differences and products exact in f64, so only the last subtraction rounds), and `sign`
/// making it positive inside.
#[derive(Clone, Copy)]
struct GridEdge {
    ax: f64,
    ay: f64,
    dx: f64,
    dy: f64,
    sign: f64,
}

impl GridEdge {
    #[inline(always)]
    fn new(a: [f64; 2], b: [f64; 2]) -> Self {
        GridEdge { ax: a[0], ay: a[1], dx: b[0] - a[0], dy: b[1] - a[1], sign: 1.0 }
    }

    #[inline(always)]
    fn raw(&self, x: f64, y: f64) -> f64 {
        self.dx * (y - self.ay) - self.dy * (x - self.ax)
    }

    /// Top-left rule (image y down): the triangle owns a pixel centre exactly on its edge
    /// when its inward normal `sign (-dy, dx)` points down on a horizontal edge (a top edge)
    /// or right otherwise (a left edge).
    #[inline(always)]
    fn owns(&self) -> bool {
        if self.dy == 0.0 {
            self.sign * self.dx > 0.0
        } else {
            -self.sign * self.dy > 0.0
        }
    }

    #[inline(always)]
    fn inside(&self, x: f64, y: f64) -> (bool, f64) {
        let e = self.sign * self.raw(x, y);
        // Without short circuits, so that it compiles without branches.
        ((e > 0.0) | ((e == 0.0) & self.owns()), e)
    }
}

/// Draws triangle kind `K` of a cell (corners `q` in TL, TR, BL, BR order: increasing map
/// index, `b` their [`Bounds`]) into `keys` (the image rows `rows` of width `w`): the pixel
/// centres of its box within the image (columns up to `w - 1`) and within `rows`.
#[inline(always)]
fn draw_band<const K: usize>(q: &[Projected; 4], b: &[Bounds; 4], id: u64, keys: &mut [u64], w: usize, rows: (i32, i32)) {
    let [i0, i1, i2] = KINDS[K];
    let (v0, v1, v2) = (q[i0 as usize], q[i1 as usize], q[i2 as usize]);
    let (b0, b1, b2) = (&b[i0 as usize], &b[i1 as usize], &b[i2 as usize]);
    // The pixel centres in [min u, max u] x [min v, max v] clipped to the image and the rows.
    let bx = box_of(&box_of(b0, b1), b2);
    let (c0, c1) = ((-bx[1]).max(0), bx[0].min(w as i32 - 1));
    let (r0, r1) = ((-bx[3]).max(rows.0), bx[2].min(rows.1));
    if c0 > c1 || r0 > r1 {
        return;
    }
    let row0 = rows.0 as usize;
    let p = [[v0[0] as f64, v0[1] as f64], [v1[0] as f64, v1[1] as f64], [v2[0] as f64, v2[1] as f64]];
    let corner = [i0, i1, i2];
    // Edge k joins vertices k+1 and k+2 and starts at the one of lower map index (corners
    // are numbered in map order); `flip` when that is vertex k+2.
    let mut edges = [GridEdge::new(p[0], p[1]); 3];
    let mut flip = [false; 3];
    for k in 0..3 {
        let (m, n) = ((k + 1) % 3, (k + 2) % 3);
        flip[k] = corner[m] > corner[n];
        edges[k] = if flip[k] { GridEdge::new(p[n], p[m]) } else { GridEdge::new(p[m], p[n]) };
    }
    let area = if flip[0] { -edges[0].raw(p[0][0], p[0][1]) } else { edges[0].raw(p[0][0], p[0][1]) };
    if area == 0.0 || !area.is_finite() {
        return;
    }
    let orient = if area > 0.0 { 1.0 } else { -1.0 };
    for k in 0..3 {
        edges[k].sign = if flip[k] { -orient } else { orient };
    }
    let inv_area = 1.0 / area.abs();
    let wz = [v0[2] as f64 * inv_area, v1[2] as f64 * inv_area, v2[2] as f64 * inv_area];
    for r in r0 as usize..=r1 as usize {
        let y = r as f64;
        let row = &mut keys[(r - row0) * w + c0 as usize..=(r - row0) * w + c1 as usize];
        for (c, key) in (c0 as usize..).zip(row.iter_mut()) {
            let x = c as f64;
            let (in0, e0) = edges[0].inside(x, y);
            let (in1, e1) = edges[1].inside(x, y);
            let (in2, e2) = edges[2].inside(x, y);
            // Computed for every centre and dropped outside: cheaper than a branch that
            // mispredicts on about half of the centres of a small triangle.
            let z = 1.0 / (e0 * wz[0] + e1 * wz[1] + e2 * wz[2]);
            let k = ((z as f32).to_bits() as u64) << 32 | id;
            *key = (*key).min(if in0 & in1 & in2 { k } else { EMPTY });
        }
    }
}

/// What [`draw_band`] writes for triangle kind `K` at pixel centre `(c, r)` (inside the
/// image and the band), when that is the only centre in the box of the triangle's cell:
/// the same tests and the same numbers for that one pixel, without branches (most cells of
/// a dense map hold one pixel centre, and whether it is inside is a coin toss).
#[inline(always)]
fn pixel_key<const K: usize>(q: &[Projected; 4], b: &[Bounds; 4], id: u64, c: i32, r: i32) -> u64 {
    let [i0, i1, i2] = KINDS[K];
    let (v0, v1, v2) = (q[i0 as usize], q[i1 as usize], q[i2 as usize]);
    let bx = box_of(&box_of(&b[i0 as usize], &b[i1 as usize]), &b[i2 as usize]);
    let in_box = (c <= bx[0]) & (-c <= bx[1]) & (r <= bx[2]) & (-r <= bx[3]);
    let p = [[v0[0] as f64, v0[1] as f64], [v1[0] as f64, v1[1] as f64], [v2[0] as f64, v2[1] as f64]];
    let corner = [i0, i1, i2];
    let mut edges = [GridEdge::new(p[0], p[1]); 3];
    let mut flip = [false; 3];
    for k in 0..3 {
        let (m, n) = ((k + 1) % 3, (k + 2) % 3);
        flip[k] = corner[m] > corner[n];
        edges[k] = if flip[k] { GridEdge::new(p[n], p[m]) } else { GridEdge::new(p[m], p[n]) };
    }
    let area = if flip[0] { -edges[0].raw(p[0][0], p[0][1]) } else { edges[0].raw(p[0][0], p[0][1]) };
    let drawable = (area != 0.0) & area.is_finite();
    let orient = if area > 0.0 { 1.0 } else { -1.0 };
    for k in 0..3 {
        edges[k].sign = if flip[k] { -orient } else { orient };
    }
    let inv_area = 1.0 / area.abs();
    let wz = [v0[2] as f64 * inv_area, v1[2] as f64 * inv_area, v2[2] as f64 * inv_area];
    let (x, y) = (c as f64, r as f64);
    let (in0, e0) = edges[0].inside(x, y);
    let (in1, e1) = edges[1].inside(x, y);
    let (in2, e2) = edges[2].inside(x, y);
    let z = 1.0 / (e0 * wz[0] + e1 * wz[1] + e2 * wz[2]);
    let key = ((z as f32).to_bits() as u64) << 32 | id;
    if in_box & drawable & in0 & in1 & in2 {
        key
    } else {
        EMPTY
    }
}

/// [`draw_band`] over the whole image (`wf`, `hf`: its last column and row).
#[cfg(test)]
fn draw<const K: usize>(q: &[Projected; 4], id: u64, keys: &mut [u64], w: usize, wf: f32, hf: f32) {
    debug_assert_eq!(wf, (w - 1) as f32);
    let b = q.map(bounds_of);
    draw_band::<K>(q, &b, id, keys, w, (0, hf as i32));
}

/// Image rows per task of a view's shading.
const VIEW_BAND: usize = 16;
/// Cell rows per task of a view's visibility.
const CELL_CHUNK: usize = 16;

/// For [`divide`] by `n` (> 0, a map's width).
#[inline]
fn reciprocal(n: usize) -> u128 {
    (u64::MAX / n as u64) as u128 + 1
}

/// `i / n` for `i` < 2^32 and `n` < 2^16 as a multiply by `inv = reciprocal(n)`: exact over
/// that range (the error of the reciprocal, under `n / 2^64` per unit, stays below `1 / n`),
/// and several times cheaper than a division.
#[inline(always)]
fn divide(i: usize, inv: u128) -> usize {
    ((i as u128 * inv) >> 64) as usize
}

/// The most pixel centres in the box of a cell whose pixels are drawn by [`Singles`].
const SMALL_BOX: i32 = 4;

/// Cells whose box holds one pixel centre, split along one diagonal (`A`: TL-BR, kinds 0
/// and 1; else TR-BL, kinds 2 and 3), gathered in [`LANES`] lanes (structure of arrays) so
/// that their [`pixel_key`]s are computed at once.
struct Singles<const A: bool> {
    n: usize,
    /// Corner `k`'s pixel position and 1 / z at `q[3 * k + axis]`.
    q: [[f32; LANES]; 12],
    /// Corner `k`'s [`Bounds`] at `b[4 * k + i]`.
    b: [[i32; LANES]; 16],
    c: [i32; LANES],
    r: [i32; LANES],
    id: [u64; LANES],
    /// Whether each of the diagonal's two kinds is present and in front of the camera.
    draw: [[bool; LANES]; 2],
}

impl<const A: bool> Singles<A> {
    fn new() -> Self {
        Singles { n: 0, q: [[0.0; LANES]; 12], b: [[0; LANES]; 16], c: [0; LANES], r: [0; LANES], id: [0; LANES], draw: [[false; LANES]; 2] }
    }

    /// Adds a cell (corners `q`, `b`, triangle ids from `id`, pixel centre `(c, r)`); draws
    /// the lanes into `keys` (of width `w`) when they are full.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn push(&mut self, q: &[Projected; 4], b: &[Bounds; 4], id: u64, c: i32, r: i32, draw: [bool; 2], keys: &mut [u64], w: usize, avx2: bool) {
        let l = self.n;
        for (k, (q, b)) in q.iter().zip(b).enumerate() {
            for (axis, &v) in q.iter().enumerate() {
                self.q[3 * k + axis][l] = v;
            }
            for (i, &v) in b.iter().enumerate() {
                self.b[4 * k + i][l] = v;
            }
        }
        (self.c[l], self.r[l], self.id[l], self.draw[0][l], self.draw[1][l]) = (c, r, id, draw[0], draw[1]);
        self.n += 1;
        if self.n == LANES {
            self.flush(keys, w, avx2);
        }
    }

    /// Draws the gathered cells into `keys` (lanes past `n` are computed and dropped).
    fn flush(&mut self, keys: &mut [u64], w: usize, avx2: bool) {
        let mut k = [EMPTY; LANES];
        singles_keys(self, &mut k, avx2);
        for l in 0..self.n {
            let slot = &mut keys[self.r[l] as usize * w + self.c[l] as usize];
            *slot = (*slot).min(k[l]);
        }
        self.n = 0;
    }
}

/// [`singles_keys_body`], its AVX2 build when `avx2` (the same operations, the same bits).
#[inline(always)]
fn singles_keys<const A: bool>(s: &Singles<A>, out: &mut [u64; LANES], avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2 {
            // SAFETY: simd_available checked that the CPU has AVX2.
            unsafe { singles_keys_avx2(s, out) };
            return;
        }
    }
    let _ = avx2;
    singles_keys_body(s, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn singles_keys_avx2<const A: bool>(s: &Singles<A>, out: &mut [u64; LANES]) {
    singles_keys_body(s, out);
}

/// Per lane, the smallest key of the cell's drawn triangles at its pixel centre, as
/// [`visibility_cells`] finds it one cell at a time.
#[inline(always)]
fn singles_keys_body<const A: bool>(s: &Singles<A>, out: &mut [u64; LANES]) {
    for l in 0..LANES {
        let (sq, sb) = (&s.q, &s.b);
        let q: [Projected; 4] = [
            [sq[0][l], sq[1][l], sq[2][l]],
            [sq[3][l], sq[4][l], sq[5][l]],
            [sq[6][l], sq[7][l], sq[8][l]],
            [sq[9][l], sq[10][l], sq[11][l]],
        ];
        let b: [Bounds; 4] = [
            [sb[0][l], sb[1][l], sb[2][l], sb[3][l]],
            [sb[4][l], sb[5][l], sb[6][l], sb[7][l]],
            [sb[8][l], sb[9][l], sb[10][l], sb[11][l]],
            [sb[12][l], sb[13][l], sb[14][l], sb[15][l]],
        ];
        let (c, r, id) = (s.c[l], s.r[l], s.id[l]);
        let (k0, k1) = if A {
            (pixel_key::<0>(&q, &b, id, c, r), pixel_key::<1>(&q, &b, id + 1, c, r))
        } else {
            (pixel_key::<2>(&q, &b, id + 2, c, r), pixel_key::<3>(&q, &b, id + 3, c, r))
        };
        let k0 = if s.draw[0][l] { k0 } else { EMPTY };
        let k1 = if s.draw[1][l] { k1 } else { EMPTY };
        out[l] = k0.min(k1);
    }
}

/// Draws the triangles of cell rows `cy0..cy1` into `keys`, the z-buffer of the whole view
/// (`w` x `h`): per pixel the smallest `(depth bits << 32) | triangle`, [`EMPTY`] where
/// nothing. Only the cells whose box holds a pixel centre of the image are drawn (the others,
/// most cells of a dense map, hold none in their triangles either); those whose box holds one
/// (most of the rest) are gathered and tested at once when `BATCH` (else one at a time,
/// which the tests compare with).
#[allow(clippy::too_many_arguments)]
fn visibility_cells<const BATCH: bool>(s: &Surface, proj: &[Projected], bounds: &[Bounds], cy0: usize, cy1: usize, w: usize, h: usize, keys: &mut [u64]) {
    let (cw, mw) = (s.w - 1, s.w);
    let (last_c, rows) = (w as i32 - 1, (0, h as i32 - 1));
    let avx2 = simd_available();
    let (mut along, mut across) = (Singles::<true>::new(), Singles::<false>::new());
    for cy in cy0..cy1 {
        let cells = &s.cells[cy * cw..(cy + 1) * cw];
        let (top, bottom) = (&bounds[cy * mw..(cy + 1) * mw], &bounds[(cy + 1) * mw..(cy + 2) * mw]);
        for (cx, &m) in cells.iter().enumerate() {
            if m == 0 {
                continue;
            }
            let b = [top[cx], top[cx + 1], bottom[cx], bottom[cx + 1]];
            let bx = box_of(&box_of(&b[0], &b[1]), &box_of(&b[2], &b[3]));
            let (c0, c1) = ((-bx[1]).max(0), bx[0].min(last_c));
            let (r0, r1) = ((-bx[3]).max(rows.0), bx[2].min(rows.1));
            if c0 > c1 || r0 > r1 {
                continue;
            }
            let (i, j) = (cy * mw + cx, (cy + 1) * mw + cx);
            let q = [proj[i], proj[i + 1], proj[j], proj[j + 1]];
            let front = [q[0][2] > 0.0, q[1][2] > 0.0, q[2][2] > 0.0, q[3][2] > 0.0];
            let id = ((cy * cw + cx) * 4) as u64;
            let draw = [
                m & 1 != 0 && front[0] && front[2] && front[3],
                m & 2 != 0 && front[0] && front[3] && front[1],
                m & 4 != 0 && front[0] && front[2] && front[1],
                m & 8 != 0 && front[1] && front[2] && front[3],
            ];
            // A few pixel centres in the cell's box: each is a lane ([`pixel_key`] gives what
            // draw_band writes at any centre of the image). (A cell holds the kinds of one
            // diagonal only, so the second test holds for every cell.)
            if BATCH && (c1 - c0 + 1) * (r1 - r0 + 1) <= SMALL_BOX && (m & 0b11 == 0 || m & 0b1100 == 0) {
                for r in r0..=r1 {
                    for c in c0..=c1 {
                        if m & 0b11 != 0 {
                            along.push(&q, &b, id, c, r, [draw[0], draw[1]], keys, w, avx2);
                        } else {
                            across.push(&q, &b, id, c, r, [draw[2], draw[3]], keys, w, avx2);
                        }
                    }
                }
                continue;
            }
            if c0 == c1 && r0 == r1 {
                // One pixel centre in the cell's box, so in each triangle's box at most that one.
                let mut k = EMPTY;
                if draw[0] {
                    k = k.min(pixel_key::<0>(&q, &b, id, c0, r0));
                }
                if draw[1] {
                    k = k.min(pixel_key::<1>(&q, &b, id + 1, c0, r0));
                }
                if draw[2] {
                    k = k.min(pixel_key::<2>(&q, &b, id + 2, c0, r0));
                }
                if draw[3] {
                    k = k.min(pixel_key::<3>(&q, &b, id + 3, c0, r0));
                }
                let slot = &mut keys[r0 as usize * w + c0 as usize];
                *slot = (*slot).min(k);
                continue;
            }
            if draw[0] {
                draw_band::<0>(&q, &b, id, keys, w, rows);
            }
            if draw[1] {
                draw_band::<1>(&q, &b, id + 1, keys, w, rows);
            }
            if draw[2] {
                draw_band::<2>(&q, &b, id + 2, keys, w, rows);
            }
            if draw[3] {
                draw_band::<3>(&q, &b, id + 3, keys, w, rows);
            }
        }
    }
    along.flush(keys, w, avx2);
    across.flush(keys, w, avx2);
}

/// The z-buffer of one whole view.
#[cfg(test)]
fn visibility(s: &Surface, proj: &[Projected], cam: &Camera) -> Vec<u64> {
    let (h, w) = (cam.height, cam.width);
    let bounds: Vec<Bounds> = proj.iter().map(|&p| bounds_of(p)).collect();
    let mut keys = vec![EMPTY; h * w];
    visibility_cells::<true>(s, proj, &bounds, 0, s.h - 1, w, h, &mut keys);
    keys
}

/// A value of the output image: linear float (NaN background) or 8-bit sRGB (black).
pub trait Pixel: Copy + Send + Sync + 'static {
    const BACKGROUND: Self;
    /// `t` is [`srgb_table`], looked up once by the caller.
    fn from_linear(v: f32, t: &SrgbTable) -> Self;
}

impl Pixel for f32 {
    const BACKGROUND: Self = f32::NAN;
    #[inline]
    fn from_linear(v: f32, _: &SrgbTable) -> Self {
        v
    }
}

impl Pixel for u8 {
    const BACKGROUND: Self = 0;
    #[inline]
    fn from_linear(v: f32, t: &SrgbTable) -> Self {
        srgb8_in(v, t)
    }
}

/// IEC 61966-2-1 as [`crate::mesh::linear_to_srgb8`] computes it (in f64, rounded).
fn srgb8_reference(v: f32) -> u8 {
    let c = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) as f64 };
    let s = if c <= 0.003_130_8 { 12.92 * c } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0).round() as u8
}

const SRGB_BINS: usize = 4096;

pub struct SrgbTable {
    /// `first[k]`: the smallest value in [0, 1] whose code is at least k (k = 1..=255).
    first: [f32; 257],
    /// The code at the start of each of `SRGB_BINS` equal bins of [0, 1].
    start: Vec<u8>,
}

pub fn srgb_table() -> &'static SrgbTable {
    static TABLE: OnceLock<SrgbTable> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut first = [f32::INFINITY; 257];
        first[0] = 0.0;
        for (k, slot) in first.iter_mut().enumerate().take(256).skip(1) {
            // Bisection over the bits of non-negative floats, which are ordered like them.
            let (mut lo, mut hi) = (0u32, 1.0f32.to_bits());
            if srgb8_reference(1.0) < k as u8 {
                continue;
            }
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if srgb8_reference(f32::from_bits(mid)) >= k as u8 {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            *slot = f32::from_bits(lo);
        }
        let start = (0..SRGB_BINS).map(|i| srgb8_reference(i as f32 / SRGB_BINS as f32)).collect();
        SrgbTable { first, start }
    })
}

/// Linear [0, 1] to 8-bit sRGB, the same codes as [`srgb8_reference`] without a `powf`.
#[inline]
pub fn srgb8(v: f32) -> u8 {
    srgb8_in(v, srgb_table())
}

/// [`srgb8`] with the table at hand: the code at the start of the value's bin, plus one if
/// the value is past the next code's first value (no bin holds two code boundaries: tested).
#[inline(always)]
fn srgb8_in(v: f32, t: &SrgbTable) -> u8 {
    if v.is_nan() {
        return 0;
    }
    let c = v.clamp(0.0, 1.0);
    // c * SRGB_BINS is exact (a power of two) and in [0, SRGB_BINS].
    let bin = ((c * SRGB_BINS as f32) as u32).min(SRGB_BINS as u32 - 1) as usize;
    let k = t.start[bin] as usize;
    (k + usize::from(c >= t.first[k + 1])) as u8
}

/// Pixels per chunk of [`ShadeRow`].
const LANES: usize = 8;
/// Per drawn pixel, gathered: its column, the pixel positions and 1 / z of the triangle's
/// three vertices (`P + 3 * vertex + [x, y, 1/z]`), the cell's map column and row, the
/// (dx, dy) of the triangle's corners in the cell (`OFFSET + 2 * vertex`), and the vertex
/// normals (`NORMAL + 3 * vertex + axis`).
const COL: usize = 0;
const P: usize = 1;
const CELL: usize = 10;
const OFFSET: usize = 12;
const NORMAL: usize = 18;
const INPUTS: usize = 27;
/// Per drawn pixel, computed: the texel to the top left of the map position (as floats),
/// its bilinear weights and the Lambert factor.
const OUTPUTS: usize = 5;

/// One image row's drawn pixels in chunks of [`LANES`], each chunk structure of arrays
/// (local to the chunk, so that the arithmetic over its lanes vectorises).
struct ShadeRow {
    n: usize,
    input: Vec<[[f32; LANES]; INPUTS]>,
    output: Vec<[[f32; LANES]; OUTPUTS]>,
}

impl ShadeRow {
    /// Room for `w` pixels.
    fn new(w: usize) -> Self {
        let chunks = w.div_ceil(LANES);
        ShadeRow { n: 0, input: vec![[[0.0; LANES]; INPUTS]; chunks], output: vec![[[0.0; LANES]; OUTPUTS]; chunks] }
    }

    #[inline(always)]
    fn set(&mut self, i: usize, field: usize, v: f32) {
        self.input[i / LANES][field][i % LANES] = v;
    }

    #[inline(always)]
    fn get(&self, i: usize, field: usize) -> f32 {
        self.output[i / LANES][field][i % LANES]
    }
}

/// The per-pixel arithmetic of shading for every pixel of `r` (row `y`): perspective-correct
/// barycentrics, the map position (clamped to the map of `tw` x `th`), and the Lambert
/// factor (1 without a light). No branches, over chunks of lanes, so that it vectorises;
/// `avx2` picks the AVX2 build of the same IEEE operations (the same bits).
fn shade_math(r: &mut ShadeRow, y: f64, tw: usize, th: usize, light: Option<[f32; 3]>, ambient: f32, avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2 {
            // SAFETY: the caller checked that the CPU has AVX2.
            unsafe { shade_math_avx2(r, y, tw, th, light, ambient) };
            return;
        }
    }
    let _ = avx2;
    shade_math_body(r, y, tw, th, light, ambient);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn shade_math_avx2(r: &mut ShadeRow, y: f64, tw: usize, th: usize, light: Option<[f32; 3]>, ambient: f32) {
    shade_math_body(r, y, tw, th, light, ambient);
}

/// `v.clamp(0.0, hi)` (NaN stays NaN) without its assertion, which keeps loops from
/// vectorising.
#[inline(always)]
fn clamp(v: f32, hi: f32) -> f32 {
    let v = if v < 0.0 { 0.0 } else { v };
    if v > hi {
        hi
    } else {
        v
    }
}

#[inline(always)]
fn shade_math_body(r: &mut ShadeRow, y: f64, tw: usize, th: usize, light: Option<[f32; 3]>, ambient: f32) {
    let (twf, thf) = ((tw - 1) as f32, (th - 1) as f32);
    let (l, lit) = match light {
        Some(l) => (l, true),
        None => ([0.0; 3], false),
    };
    let chunks = r.n.div_ceil(LANES);
    for (a, out) in r.input[..chunks].iter().zip(&mut r.output[..chunks]) {
        let mut o = [[0f32; LANES]; OUTPUTS];
        for i in 0..LANES {
            // 2D barycentrics at the pixel centre, then weighted by 1/z (perspective-correct).
            let x = a[COL][i] as f64;
            let v = |k: usize| a[P + k][i] as f64;
            let (p0x, p0y, p1x, p1y, p2x, p2y) = (v(0), v(1), v(3), v(4), v(6), v(7));
            let area = (p1x - p0x) * (p2y - p0y) - (p1y - p0y) * (p2x - p0x);
            let b0 = ((p1x - x) * (p2y - y) - (p1y - y) * (p2x - x)) / area;
            let b1 = ((p2x - x) * (p0y - y) - (p2y - y) * (p0x - x)) / area;
            let b2 = 1.0 - b0 - b1;
            let (w0, w1, w2) = (b0 * v(2), b1 * v(5), b2 * v(8));
            let sum = w0 + w1 + w2;
            let (b0, b1, b2) = ((w0 / sum) as f32, (w1 / sum) as f32, (w2 / sum) as f32);
            // Map position for the bilinear texture, clamped at the border.
            let off = |k: usize| a[OFFSET + k][i];
            let mx = clamp(a[CELL][i] + b0 * off(0) + b1 * off(2) + b2 * off(4), twf);
            let my = clamp(a[CELL + 1][i] + b0 * off(1) + b1 * off(3) + b2 * off(5), thf);
            // In [0, twf] or NaN, so the floor is the truncation `as usize` makes of it (which
            // makes NaN 0, as the caller's cast does).
            let (x0, y0) = (mx.floor(), my.floor());
            o[0][i] = x0;
            o[1][i] = y0;
            o[2][i] = mx - x0;
            o[3][i] = my - y0;
            let nv = |k: usize| a[NORMAL + k][i];
            let nx = b0 * nv(0) + b1 * nv(3) + b2 * nv(6);
            let ny = b0 * nv(1) + b1 * nv(4) + b2 * nv(7);
            let nz = b0 * nv(2) + b1 * nv(5) + b2 * nv(8);
            let len = (nx * nx + ny * ny + nz * nz).sqrt().max(1e-12);
            let cosine = (nx * l[0] + ny * l[1] + nz * l[2]) / len;
            // Without a light the factor is 1, and `albedo * 1` is the albedo, bit for bit.
            o[4][i] = if lit { ambient + (1.0 - ambient) * cosine.max(0.0) } else { 1.0 };
        }
        *out = o;
    }
}

/// Shades the drawn pixels of image rows `row0..` of one view (`keys` holds those rows) into
/// `out` (the same rows, of `stride` values; this view's columns start at `col0`): per row,
/// the drawn pixels' triangles are gathered, their arithmetic done at once by
/// [`shade_math`], then the texture sampled bilinearly (non-finite texels count as 0).
#[allow(clippy::too_many_arguments)]
fn shade<P: Pixel>(
    s: &Surface,
    proj: &[Projected],
    keys: &[u64],
    cam: &Camera,
    texture: &[f32],
    shading: &Shading,
    out: &mut [MaybeUninit<P>],
    stride: usize,
    col0: usize,
    row0: usize,
    r: &mut ShadeRow,
) {
    let w = cam.width;
    let cw = s.w - 1;
    let inv_cw = reciprocal(cw);
    let (tw, th) = (s.w, s.h);
    let light = shading.light.map(|l| [l[0] as f32, l[1] as f32, l[2] as f32]);
    let avx2 = simd_available();
    let table = srgb_table();
    // Per kind: the (dy, dx) of its three corners.
    let offsets: [[(usize, usize); 3]; 4] = [0, 1, 2, 3].map(|k| KINDS[k].map(|c| CORNERS[c as usize]));
    debug_assert!(r.input.len() * LANES >= w);
    for (i, (row, keys)) in out.chunks_mut(stride).zip(keys.chunks(w)).enumerate() {
        let row = &mut row[col0 * 3..(col0 + w) * 3];
        let mut n = 0;
        for (c, (&key, px)) in keys.iter().zip(row.chunks_exact_mut(3)).enumerate() {
            if key == EMPTY {
                px[0].write(P::BACKGROUND);
                px[1].write(P::BACKGROUND);
                px[2].write(P::BACKGROUND);
                continue;
            }
            let id = key as u32 as usize;
            let (cell, kind) = (id / 4, id % 4);
            let cy = divide(cell, inv_cw);
            let cx = cell - cy * cw;
            let o = &offsets[kind];
            let i0 = (cy + o[0].0) * s.w + cx + o[0].1;
            let i1 = (cy + o[1].0) * s.w + cx + o[1].1;
            let i2 = (cy + o[2].0) * s.w + cx + o[2].1;
            r.set(n, COL, c as f32);
            for (k, v) in [i0, i1, i2].into_iter().enumerate() {
                let (q, nv) = (proj[v], s.normal[v]);
                for a in 0..3 {
                    r.set(n, P + 3 * k + a, q[a]);
                    r.set(n, NORMAL + 3 * k + a, nv[a]);
                }
                r.set(n, OFFSET + 2 * k, o[k].1 as f32);
                r.set(n, OFFSET + 2 * k + 1, o[k].0 as f32);
            }
            r.set(n, CELL, cx as f32);
            r.set(n, CELL + 1, cy as f32);
            n += 1;
        }
        r.n = n;
        shade_math(r, (row0 + i) as f64, tw, th, light, shading.ambient, avx2);
        for j in 0..n {
            let (x0, y0) = (r.get(j, 0) as usize, r.get(j, 1) as usize);
            let (x1, y1) = ((x0 + 1).min(tw - 1), (y0 + 1).min(th - 1));
            let (fx, fy, lambert) = (r.get(j, 2), r.get(j, 3), r.get(j, 4));
            let (t00, t01, t10, t11) = ((y0 * tw + x0) * 3, (y0 * tw + x1) * 3, (y1 * tw + x0) * 3, (y1 * tw + x1) * 3);
            let c = r.input[j / LANES][COL][j % LANES] as usize;
            for (k, o) in row[c * 3..c * 3 + 3].iter_mut().enumerate() {
                let texel = |i: usize| {
                    let v = texture[i + k];
                    if v.is_finite() {
                        v
                    } else {
                        0.0
                    }
                };
                let top = texel(t00) * (1.0 - fx) + texel(t01) * fx;
                let bottom = texel(t10) * (1.0 - fx) + texel(t11) * fx;
                let albedo = top * (1.0 - fy) + bottom * fy;
                o.write(P::from_linear(albedo * lambert, table));
            }
        }
    }
}

/// Renders a map's textured surface from each camera, the views side by side:
/// (H, W * views, 3) for cameras of size (H, W).
///
/// `d` (Hm, Wm) is the displacement over ellipsoid `e` and grid `g`, `confidence` (Hm, Wm)
/// optional (below `options.min_confidence` is a hole), `texture` (Hm, Wm, 3) linear RGB.
/// The cameras must share one size and have no lens distortion.
#[allow(clippy::too_many_arguments)]
pub fn render_map<P: Pixel>(
    e: &Ellipsoid,
    g: &Grid,
    d: ArrayView2<f32>,
    confidence: Option<ArrayView2<f32>>,
    texture: ArrayView3<f32>,
    cameras: &[Camera],
    shading: &Shading,
    options: &MapOptions,
) -> Result<Array3<P>> {
    render_map_in(e, g, d, confidence, texture, cameras, shading, options, None)
}

/// The passes of [`render_map`], for [`render_map_profiled`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pass {
    /// Vertex positions, with their projection into each view.
    Positions,
    /// The triangles of each cell.
    Cells,
    /// Vertex normals.
    Normals,
    /// Drawing the cells into the z-buffers.
    Visibility,
    /// Shading the drawn pixels.
    Shading,
}

impl Pass {
    /// Every pass, in the order they run.
    pub const ALL: [Pass; 5] = [Pass::Positions, Pass::Cells, Pass::Normals, Pass::Visibility, Pass::Shading];
}

/// Time spent in each [`Pass`] (summed over the tasks for visibility and shading).
#[derive(Default)]
struct Clock {
    ns: [std::sync::atomic::AtomicU64; 5],
}

impl Clock {
    #[inline]
    fn now(clock: Option<&Clock>) -> Option<std::time::Instant> {
        clock.map(|_| std::time::Instant::now())
    }

    /// Adds the time since `t0` to `pass`; returns now.
    #[inline]
    fn lap(clock: Option<&Clock>, pass: Pass, t0: Option<std::time::Instant>) -> Option<std::time::Instant> {
        let (Some(c), Some(t0)) = (clock, t0) else { return None };
        let t = std::time::Instant::now();
        c.ns[pass as usize].fetch_add((t - t0).as_nanos() as u64, std::sync::atomic::Ordering::Relaxed);
        Some(t)
    }
}

/// [`render_map`], also returning the seconds spent in each of [`Pass::ALL`] (wall time of
/// the whole-map passes; thread time summed over the tasks for visibility and shading).
/// With one thread (a rayon pool of one) the figures nearly add up to the call's CPU
/// time; for `examples/profile_render_map.rs`.
#[allow(clippy::too_many_arguments)]
pub fn render_map_profiled<P: Pixel>(
    e: &Ellipsoid,
    g: &Grid,
    d: ArrayView2<f32>,
    confidence: Option<ArrayView2<f32>>,
    texture: ArrayView3<f32>,
    cameras: &[Camera],
    shading: &Shading,
    options: &MapOptions,
) -> Result<(Array3<P>, [f64; 5])> {
    let clock = Clock::default();
    let img = render_map_in(e, g, d, confidence, texture, cameras, shading, options, Some(&clock))?;
    Ok((img, clock.ns.each_ref().map(|n| n.load(std::sync::atomic::Ordering::Relaxed) as f64 * 1e-9)))
}

#[allow(clippy::too_many_arguments)]
fn render_map_in<P: Pixel>(
    e: &Ellipsoid,
    g: &Grid,
    d: ArrayView2<f32>,
    confidence: Option<ArrayView2<f32>>,
    texture: ArrayView3<f32>,
    cameras: &[Camera],
    shading: &Shading,
    options: &MapOptions,
    clock: Option<&Clock>,
) -> Result<Array3<P>> {
    let (hm, wm) = d.dim();
    if (hm, wm) != (g.height, g.width) {
        return Err(Error::invalid("displacement", format!("expected the grid's shape {:?}, got {:?}", (g.height, g.width), (hm, wm))));
    }
    if let Some(c) = &confidence {
        if c.dim() != (hm, wm) {
            return Err(Error::invalid("confidence", format!("expected the shape of displacement {:?}, got {:?}", (hm, wm), c.dim())));
        }
    }
    if texture.dim() != (hm, wm, 3) {
        return Err(Error::invalid("texture", format!("expected shape {:?}, got {:?}", (hm, wm, 3), texture.dim())));
    }
    let Some(first) = cameras.first() else {
        return Err(Error::invalid("cameras", "expected at least one camera"));
    };
    let (h, w) = (first.height, first.width);
    if cameras.iter().any(|c| (c.height, c.width) != (h, w)) {
        return Err(Error::invalid("size", "every view must have the same size"));
    }
    if cameras.iter().any(|c| c.has_distortion()) {
        return Err(Error::invalid("dist", "map rendering takes pinhole cameras without distortion"));
    }
    if options.max_jump.is_nan() || options.max_jump <= 0.0 {
        return Err(Error::invalid("max_jump", format!("must be a positive number of mm, got {}", options.max_jump)));
    }
    if !options.min_confidence.is_finite() {
        return Err(Error::invalid("min_confidence", "must be finite"));
    }
    if !(options.near > 0.0 && options.near.is_finite()) {
        return Err(Error::invalid("near", format!("must be > 0, got {}", options.near)));
    }
    if !(0.0..=1.0).contains(&shading.ambient) {
        return Err(Error::invalid("ambient", format!("must be in [0, 1], got {}", shading.ambient)));
    }
    if let Some(l) = shading.light {
        if !l.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid("light", "must be finite"));
        }
    }
    let tex = texture.as_standard_layout();
    let tex = tex.as_slice().expect("standard layout");
    let mut scratch = Scratch::take();
    let views = cameras.len();
    let (mut proj, mut bounds) = (std::mem::take(&mut scratch.proj), std::mem::take(&mut scratch.bounds));
    proj.resize_with(views, Vec::new);
    bounds.resize_with(views, Vec::new);
    let s = surface_in(e, g, d, confidence, options, &mut scratch, cameras, &mut proj, &mut bounds, clock);
    // Every value is written by the shading of its view's band (the background too).
    let mut out = Array3::<P>::uninit((h, w * views, 3));
    let stride = w * views * 3;
    let out_slice = out.as_slice_mut().expect("fresh array is contiguous");
    // One z-buffer of the whole view per thread: each task of cell rows draws into its
    // thread's, and each pixel's key is the smallest of the buffers', which does not depend
    // on which cells went to which buffer (so neither on the number of threads).
    let mut zbuffers = std::mem::take(&mut scratch.keys);
    zbuffers.resize_with(rayon::current_num_threads().max(1), Vec::new);
    let zbuffers: Vec<Mutex<(bool, Vec<u64>)>> = zbuffers.into_iter().map(|k| Mutex::new((false, reuse(k, h * w)))).collect();
    let cell_rows = s.h - 1;
    for (v, cam) in cameras.iter().enumerate() {
        let (proj, bounds) = (&proj[v], &bounds[v]);
        (0..cell_rows.div_ceil(CELL_CHUNK)).into_par_iter().for_each(|chunk| {
            let t0 = Clock::now(clock);
            let slot = rayon::current_thread_index().unwrap_or(0) % zbuffers.len();
            let mut z = zbuffers[slot].lock().unwrap_or_else(|e| e.into_inner());
            let (used, keys) = &mut *z;
            if !*used {
                keys.fill(EMPTY);
                *used = true;
            }
            let cy0 = chunk * CELL_CHUNK;
            visibility_cells::<true>(&s, proj, bounds, cy0, (cy0 + CELL_CHUNK).min(cell_rows), w, h, keys);
            Clock::lap(clock, Pass::Visibility, t0);
        });
        let guards: Vec<_> = zbuffers.iter().map(|z| z.lock().unwrap_or_else(|e| e.into_inner())).collect();
        let used: Vec<&[u64]> = guards.iter().filter(|g| g.0).map(|g| &g.1[..]).collect();
        // Each band of rows is shaded from the smallest key of each pixel; the bands are
        // disjoint.
        out_slice.par_chunks_mut(VIEW_BAND * stride).enumerate().for_each_init(|| ShadeRow::new(w), |r, (band, out)| {
            let t0 = Clock::now(clock);
            let row0 = band * VIEW_BAND;
            let span = row0 * w..(row0 + out.len() / stride) * w;
            let merged: Vec<u64>;
            let keys = match &used[..] {
                [] => {
                    merged = vec![EMPTY; span.len()];
                    &merged[..]
                }
                [one] => &one[span],
                [first, rest @ ..] => {
                    let mut m = first[span.clone()].to_vec();
                    for other in rest {
                        m.iter_mut().zip(&other[span.clone()]).for_each(|(a, &b)| *a = (*a).min(b));
                    }
                    merged = m;
                    &merged[..]
                }
            };
            shade(&s, proj, keys, cam, tex, shading, out, stride, v * w, row0, r);
            Clock::lap(clock, Pass::Shading, t0);
        });
        drop(used);
        for mut g in guards {
            g.0 = false;
        }
    }
    (scratch.proj, scratch.bounds) = (proj, bounds);
    scratch.keys = zbuffers.into_iter().map(|z| z.into_inner().unwrap_or_else(|e| e.into_inner()).1).collect();
    scratch.give(s);
    // SAFETY: the bands of rows cover the image and each band's shading writes all three
    // values of every pixel of its rows in each view, and the views cover the columns.
    Ok(unsafe { out.assume_init() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ellipsoid::Extent;
    use crate::mesh::{linear_to_srgb8, map_to_mesh, MeshOptions};
    use crate::render::{rasterize, Options};
    use ndarray::{Array2, Array3};

    /// The normal pass as it was before it left out the absent kinds' zeros (four cross
    /// products per cell), kept as the reference of the present one's bits.
    mod four_kinds {
        use super::super::{cross, left, radial_fallback, right, soa_row, sub, Soa};

        /// One cell row's cross products, structure of arrays: `c[kind * 3 + axis][1 + cx]`, with
        /// `+0.0` for absent kinds (as `map_to_mesh` adds them) and `-0.0` (the identity of
        /// addition, so a vertex on the border sums nothing for it) at index 0 and `w`, the cells
        /// beyond the border.
        struct CrossRow {
            c: Vec<Vec<f64>>,
        }

        impl CrossRow {
            fn new(w: usize) -> Self {
                let mut c = vec![vec![0.0; w + 1]; 12];
                for k in &mut c {
                    k[0] = -0.0;
                    k[w] = -0.0;
                }
                CrossRow { c }
            }

            fn clear(&mut self) {
                for k in &mut self.c {
                    let n = k.len();
                    k[1..n - 1].iter_mut().for_each(|v| *v = 0.0);
                }
            }
        }

        /// [`CrossRow`] of cell row with corner rows `top` and `bottom` (structure of arrays).
        #[inline(always)]
        fn cross_row_soa(top: [&[f64]; 3], bottom: [&[f64]; 3], cells: &[u8], out: &mut CrossRow) {
            let cw = cells.len();
            let (tlx, tly, tlz) = (left(top[0], cw), left(top[1], cw), left(top[2], cw));
            let (trx, try_, trz) = (right(top[0], cw), right(top[1], cw), right(top[2], cw));
            let (blx, bly, blz) = (left(bottom[0], cw), left(bottom[1], cw), left(bottom[2], cw));
            let (brx, bry, brz) = (right(bottom[0], cw), right(bottom[1], cw), right(bottom[2], cw));
            for (kind, rows) in out.c.chunks_mut(3).enumerate() {
                let [ox, oy, oz] = rows else { unreachable!() };
                let (ox, oy, oz) = (&mut ox[1..=cw], &mut oy[1..=cw], &mut oz[1..=cw]);
                for x in 0..cw {
                    let tl = [tlx[x], tly[x], tlz[x]];
                    let tr = [trx[x], try_[x], trz[x]];
                    let bl = [blx[x], bly[x], blz[x]];
                    let br = [brx[x], bry[x], brz[x]];
                    let k = match kind {
                        0 => cross(sub(bl, tl), sub(br, tl)),
                        1 => cross(sub(br, tl), sub(tr, tl)),
                        2 => cross(sub(bl, tl), sub(tr, tl)),
                        _ => cross(sub(bl, tr), sub(br, tr)),
                    };
                    let present = cells[x] & (1 << kind) != 0;
                    ox[x] = if present { k[0] } else { 0.0 };
                    oy[x] = if present { k[1] } else { 0.0 };
                    oz[x] = if present { k[2] } else { 0.0 };
                }
            }
        }

        /// The unit normals of one map row from the cross products of the cell rows above and
        /// below it, summed in `map_to_mesh`'s order (see [`surface`]), `sum` scratch of three rows.
        /// Returns whether a valid vertex summed to zero (its normal is then left for the caller).
        #[inline(always)]
        fn normal_row(above: &CrossRow, below: &CrossRow, valid: &[bool], sum: &mut [Vec<f64>; 3], out: &mut [[f32; 3]]) -> bool {
            let w = out.len();
            let (a, b) = (&above.c, &below.c);
            // Cell x - 1 is at index x (`l`), cell x at index x + 1 (`r`).
            let l = |v| left(v, w);
            let r = |v| right(v, w);
            for (axis, s) in sum.iter_mut().enumerate() {
                let s = &mut s[..w];
                let (a0l, a1l, a3l) = (l(&a[axis]), l(&a[3 + axis]), l(&a[9 + axis]));
                let (a0r, a2r, a3r) = (r(&a[axis]), r(&a[6 + axis]), r(&a[9 + axis]));
                let (b1l, b2l, b3l) = (l(&b[3 + axis]), l(&b[6 + axis]), l(&b[9 + axis]));
                let (b0r, b1r, b2r) = (r(&b[axis]), r(&b[3 + axis]), r(&b[6 + axis]));
                for x in 0..w {
                    // bottom-right corner of cell x - 1: kinds 0, 1, 3; bottom-left of cell x: 0, 2, 3;
                    // top-right of the cell below-left: 1, 2, 3; top-left of the cell below: 0, 1, 2.
                    let t = 0.0 + a0l[x] + a1l[x] + a3l[x] + a0r[x] + a2r[x] + a3r[x];
                    s[x] = t + b1l[x] + b2l[x] + b3l[x] + b0r[x] + b1r[x] + b2r[x];
                }
            }
            let (sx, sy, sz) = (&sum[0][..w], &sum[1][..w], &sum[2][..w]);
            let valid = &valid[..w];
            let mut degenerate = false;
            for x in 0..w {
                let n = [sx[x], sy[x], sz[x]];
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                let (ok, nonzero) = (valid[x], len > 0.0);
                degenerate |= ok & !nonzero;
                out[x] = if ok & nonzero { [(n[0] / len) as f32, (n[1] / len) as f32, (n[2] / len) as f32] } else { [0.0; 3] };
            }
            degenerate
        }

        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        pub fn normal_band_body(position: &Soa, cells: &[u8], valid: &[bool], w: usize, h: usize, centre: [f64; 3], y0: usize, nrows: &mut [[f32; 3]]) {
            let (cw, ch) = (w - 1, h - 1);
            let mut above = CrossRow::new(w);
            let mut below = CrossRow::new(w);
            let mut sum = [vec![0.0; w], vec![0.0; w], vec![0.0; w]];
            if y0 >= 1 {
                cross_row_soa(soa_row(position, y0 - 1, w), soa_row(position, y0, w), &cells[(y0 - 1) * cw..y0 * cw], &mut above);
            }
            for (dy, nrow) in nrows.chunks_mut(w).enumerate() {
                let y = y0 + dy;
                if y < ch {
                    cross_row_soa(soa_row(position, y, w), soa_row(position, y + 1, w), &cells[y * cw..(y + 1) * cw], &mut below);
                } else {
                    below.clear();
                }
                if normal_row(&above, &below, &valid[y * w..(y + 1) * w], &mut sum, nrow) {
                    radial_fallback(position, &valid[y * w..(y + 1) * w], y * w, centre, nrow);
                }
                std::mem::swap(&mut above, &mut below);
            }
        }


    }

    fn setup(n: usize) -> (Ellipsoid, Grid, Array2<f32>, Array3<f32>) {
        let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let e = Ellipsoid::new([1.0, 2.0, 3.0], id, [80.0, 100.0, 90.0]).unwrap();
        let g = Grid::new(Extent::new(-1.4, 1.4, -1.0, 1.0).unwrap(), n, n).unwrap();
        let d = Array2::from_shape_fn((n, n), |(y, x)| {
            let (fx, fy) = (x as f32 / n as f32 - 0.5, y as f32 / n as f32 - 0.6);
            if fx.abs() < 0.05 && fy.abs() < 0.05 {
                f32::NAN
            } else {
                88.0 + 6.0 * (-(fx * fx + fy * fy) * 40.0).exp() + if fx > 0.3 { 8.0 } else { 0.0 }
            }
        });
        let t = Array3::from_shape_fn((n, n, 3), |(y, x, c)| ((x * 7 + y * 3 + c * 5) % 11) as f32 / 10.0);
        (e, g, d, t)
    }

    fn camera() -> Camera {
        // From 600 mm in front of the centre (+z) looking back at it, image y down.
        let position = [1.0, 2.0, 603.0];
        let rot = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
        let t = [0, 1, 2].map(|i| -(rot[i][0] * position[0] + rot[i][1] * position[1] + rot[i][2] * position[2]));
        Camera::new([[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]], &[], rot, t, (120, 160)).unwrap()
    }

    #[test]
    fn srgb_table_matches_the_formula() {
        let mut x = 0x2545_f491_u32;
        for i in 0..200_000u32 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let v = if i % 2 == 0 { (x as f32) / u32::MAX as f32 } else { f32::from_bits(x % 0x3f80_0001) };
            assert_eq!(srgb8(v), srgb8_reference(v), "{v}");
        }
        let t = srgb_table();
        for k in 1..256 {
            let f = t.first[k];
            if f.is_finite() {
                for v in [f, f32::from_bits(f.to_bits() - 1), f32::from_bits(f.to_bits() + 1)] {
                    assert_eq!(srgb8(v), srgb8_reference(v), "{v}");
                }
            }
        }
        for v in [f32::NAN, -1.0, 0.0, 1.0, 2.0, f32::INFINITY, f32::NEG_INFINITY] {
            assert_eq!(srgb8(v), srgb8_reference(v));
        }
        // Each bin [i, i + 1) / SRGB_BINS holds at most one code boundary, so one step from
        // the bin's first code is enough: its largest value is at most one code above.
        for i in 0..SRGB_BINS {
            let last = if i + 1 == SRGB_BINS { 1.0 } else { f32::from_bits(((i + 1) as f32 / SRGB_BINS as f32).to_bits() - 1) };
            assert!(srgb8_reference(last) as usize <= t.start[i] as usize + 1, "bin {i}");
            assert_eq!(srgb8(last), srgb8_reference(last));
        }
        let img = Array3::from_shape_fn((7, 9, 3), |(y, x, c)| (y * 27 + x * 3 + c) as f32 / 190.0);
        let reference = linear_to_srgb8(img.view()).unwrap();
        assert!(img.iter().zip(reference.iter()).all(|(&v, &r)| srgb8(v) == r));
    }

    #[test]
    fn triangles_and_depth_agree_with_the_mesh_rasteriser() {
        let (e, g, d, _) = setup(48);
        let cam = camera();
        let mesh = map_to_mesh(&e, &g, d.view(), None, MeshOptions::default()).unwrap();
        let faces = mesh.faces.mapv(|v| v as i32);
        let reference = rasterize(mesh.vertices.view(), faces.view(), &cam, &Options::default()).unwrap();
        let opts = MapOptions::default();
        let s = surface(&e, &g, d.view(), None, &opts);
        // Same vertices and normals as map_to_mesh, bitwise.
        for (k, &p) in mesh.pixels.iter().enumerate() {
            let p = p as usize;
            assert_eq!([s.position[0][p], s.position[1][p], s.position[2][p]], [mesh.vertices[[k, 0]], mesh.vertices[[k, 1]], mesh.vertices[[k, 2]]]);
            let n = [0, 1, 2].map(|c| mesh.normals[[k, c]] as f32);
            assert_eq!(s.normal[p], n);
        }
        // The grid's triangle ids in face order are map_to_mesh's faces.
        let mut ids = Vec::new();
        for (cell, &m) in s.cells.iter().enumerate() {
            for k in 0..4 {
                if m & (1 << k) != 0 {
                    ids.push(cell * 4 + k);
                }
            }
        }
        assert_eq!(ids.len(), faces.nrows());
        let (proj, _) = project(&s, &cam, 1.0);
        let keys = visibility(&s, &proj, &cam);
        let mut drawn = 0;
        let mut same = 0;
        let mut coverage_differs = 0;
        for (i, &key) in keys.iter().enumerate() {
            let r = reference.triangle.as_slice().unwrap()[i];
            coverage_differs += usize::from((key == EMPTY) != (r < 0));
            if key != EMPTY && r >= 0 {
                drawn += 1;
                let face = ids.binary_search(&(key as u32 as usize)).unwrap();
                same += usize::from(face as i32 == r);
                let z = f32::from_bits((key >> 32) as u32);
                let zr = reference.depth.as_slice().unwrap()[i];
                assert!((z - zr).abs() < 1e-3 * zr, "{z} {zr}");
            }
        }
        assert!(drawn > 3000);
        assert!(coverage_differs <= drawn / 1000, "{coverage_differs}");
        // Only the f32 vertex positions of the grid path can move a pixel across an edge.
        assert!(same as f64 > 0.995 * drawn as f64, "{same} of {drawn}");
    }

    #[test]
    fn normals_are_those_of_the_four_kind_sums_bitwise() {
        // Holes (vertices with one, two or no valid neighbours), depth steps and noise that
        // cut cells to one triangle or none, both diagonals, and whole maps of each kind.
        let (e, g, mut d, _) = setup(67);
        let mut x = 0x1234_5678_u32;
        for v in d.iter_mut() {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            match x % 23 {
                0 => *v = f32::NAN,
                1 => *v += 7.0,
                2 => *v -= 0.1 * (x % 97) as f32,
                _ => {}
            }
        }
        for (y, x) in [(10, 9), (10, 11), (9, 10), (11, 10), (9, 9), (11, 11), (9, 11), (11, 9)] {
            d[[y, x]] = f32::NAN;
        }
        let flat = Array2::from_elem((40, 50), 90.0f32);
        let (e2, g2) = (e, Grid::new(Extent::new(-0.5, 0.5, -0.4, 0.4).unwrap(), 40, 50).unwrap());
        for (e, g, d) in [(&e, &g, d.view()), (&e2, &g2, flat.view())] {
            let s = surface(e, g, d, None, &MapOptions::default());
            let (w, h) = (s.w, s.h);
            let kinds: Vec<u32> = s.cells.iter().map(|m| m.count_ones()).collect();
            if d.len() > 2000 {
                assert!(kinds.contains(&0) && kinds.contains(&1) && kinds.contains(&2));
                assert!(s.cells.contains(&0b11) && s.cells.contains(&0b1100));
            }
            for band in 0..h.div_ceil(SURFACE_BAND) {
                let y0 = band * SURFACE_BAND;
                let rows = (h - y0).min(SURFACE_BAND);
                let mut reference = vec![[0f32; 3]; rows * w];
                four_kinds::normal_band_body(&s.position, &s.cells, &s.valid, w, h, e.centre, y0, &mut reference);
                for avx2 in [false, simd_available()] {
                    let mut a = vec![[0f32; 3]; rows * w];
                    normal_band(&s.position, &s.cells, &s.valid, w, h, e.centre, y0, &mut a, avx2);
                    assert!(a.iter().flatten().zip(reference.iter().flatten()).all(|(x, y)| x.to_bits() == y.to_bits()));
                }
            }
        }
    }

    #[test]
    fn gathered_single_pixel_cells_give_the_keys_of_one_at_a_time() {
        // Maps from a few cells a pixel to a few pixels a cell, with holes and cuts, from the
        // front and from the side (where most cells are under a pixel and back-facing).
        for n in [40, 150, 333] {
            let (e, g, d, _) = setup(n);
            let s = surface(&e, &g, d.view(), None, &MapOptions::default());
            let (sa, ca) = 1.2f64.sin_cos();
            let rot = [[ca, 0.0, -sa], [0.0, -1.0, 0.0], [-sa, 0.0, -ca]];
            let position = [1.0 + 600.0 * sa, 2.0, 3.0 + 600.0 * ca];
            let t = [0, 1, 2].map(|i| -(rot[i][0] * position[0] + rot[i][1] * position[1] + rot[i][2] * position[2]));
            let side = Camera::new([[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]], &[], rot, t, (120, 160)).unwrap();
            for cam in [camera(), side] {
                let (proj, bounds) = project(&s, &cam, 1.0);
                let (w, h) = (cam.width, cam.height);
                let (mut a, mut b) = (vec![EMPTY; w * h], vec![EMPTY; w * h]);
                visibility_cells::<true>(&s, &proj, &bounds, 0, s.h - 1, w, h, &mut a);
                visibility_cells::<false>(&s, &proj, &bounds, 0, s.h - 1, w, h, &mut b);
                assert_eq!(a, b);
                assert!(a.iter().filter(|&&k| k != EMPTY).count() > 2000);
            }
        }
    }

    #[test]
    fn same_image_for_any_thread_count() {
        let (e, g, d, t) = setup(64);
        let cams = [camera(), camera()];
        let shading = Shading { light: Some([0.3, 0.4, (1.0f64 - 0.25).sqrt()]), ambient: 0.2 };
        let run = |n: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
            pool.install(|| render_map::<f32>(&e, &g, d.view(), None, t.view(), &cams, &shading, &MapOptions::default()).unwrap())
        };
        let a = run(1);
        for n in [2, 3] {
            let b = run(n);
            assert!(a.iter().zip(b.iter()).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
        assert_eq!(a.dim(), (120, 320, 3));
        assert!(a.iter().filter(|v| v.is_finite()).count() > 3 * 5000);
    }
    #[test]
    fn simd_and_scalar_paths_agree_bitwise() {
        if !simd_available() {
            return;
        }
        let (e, g, mut d, _) = setup(61);
        // A vertex with no valid neighbour (its normal falls back to the radial direction).
        for (y, x) in [(10, 9), (10, 11), (9, 10), (11, 10), (9, 9), (11, 11), (9, 11), (11, 9)] {
            d[[y, x]] = f32::NAN;
        }
        let s = surface(&e, &g, d.view(), None, &MapOptions::default());
        let (w, h) = (s.w, s.h);
        let valid: Vec<bool> = s.normal.iter().map(|n| *n != [0.0; 3]).collect();
        for band in 0..h.div_ceil(SURFACE_BAND) {
            let y0 = band * SURFACE_BAND;
            let rows = (h - y0).min(SURFACE_BAND);
            let mut a = vec![[0f32; 3]; rows * w];
            let mut b = vec![[0f32; 3]; rows * w];
            normal_band(&s.position, &s.cells, &valid, w, h, e.centre, y0, &mut a, true);
            normal_band(&s.position, &s.cells, &valid, w, h, e.centre, y0, &mut b, false);
            assert!(a.iter().flatten().zip(b.iter().flatten()).all(|(x, y)| x.to_bits() == y.to_bits()));
            assert!(a.iter().zip(&s.normal[y0 * w..]).all(|(x, y)| x == y));
        }
        // Vertices, with holes, non-positive and infinite displacements and low confidence.
        let r0: Vec<f32> = d.row(10).iter().enumerate().map(|(x, &v)| [v, -1.0, 0.0, f32::INFINITY, v][x % 5]).collect();
        let conf: Vec<f32> = (0..r0.len()).map(|x| (x % 7) as f32 / 6.0).collect();
        let (sin_lon, cos_lon): (Vec<f64>, Vec<f64>) = (0..r0.len()).map(|x| g.lon(x as f64).sin_cos()).unzip();
        let (sp, cp) = g.lat(10.0).sin_cos();
        let basis = Basis { r: e.radii, a: e.axes, centre: e.centre, sp, cp };
        for c in [None, Some(&conf[..])] {
            let n = r0.len();
            let (mut p1, mut p2) = ([vec![0.0; n], vec![0.0; n], vec![0.0; n]], [vec![0.0; n], vec![0.0; n], vec![0.0; n]]);
            let (mut k1, mut k2) = (vec![false; n], vec![false; n]);
            let [a0, a1, a2] = &mut p1;
            position_row_dispatch([a0, a1, a2], &mut k1, &r0, c, 0.5, &sin_lon, &cos_lon, &basis, false);
            let [b0, b1, b2] = &mut p2;
            position_row_dispatch([b0, b1, b2], &mut k2, &r0, c, 0.5, &sin_lon, &cos_lon, &basis, true);
            assert_eq!(k1, k2);
            assert!(p1.iter().flatten().zip(p2.iter().flatten()).all(|(x, y)| x.to_bits() == y.to_bits()));
            assert!(k1.contains(&true) && k1.contains(&false));
            assert!(k1.iter().zip(&p1[2]).all(|(&k, &z)| k || z == 0.0));
        }
        // Cells, with the hole's and the depth step's cuts.
        let dv = d.as_slice().unwrap();
        for y in 0..h - 1 {
            let (top, bottom) = (&s.valid[y * w..(y + 1) * w], &s.valid[(y + 1) * w..(y + 2) * w]);
            let (dt, db) = (&dv[y * w..(y + 1) * w], &dv[(y + 1) * w..(y + 2) * w]);
            let (mut a, mut b) = (vec![0u8; w - 1], vec![0u8; w - 1]);
            cell_row_dispatch(&mut a, top, bottom, dt, db, 5.0, true);
            cell_row_dispatch(&mut b, top, bottom, dt, db, 5.0, false);
            assert_eq!(a, b);
        }
        assert!(s.cells.contains(&0) && s.cells.iter().any(|&m| m.count_ones() == 1));
        // Some vertices behind the near plane.
        let mut cam = camera();
        cam.translation[2] -= 560.0;
        for near in [1.0, 30.0] {
            let n = s.position[0].len();
            let p = [&s.position[0][..], &s.position[1][..], &s.position[2][..]];
            let (mut o1, mut b1) = (vec![[0f32; 3]; n], vec![[0i32; 4]; n]);
            let (mut o2, mut b2) = (vec![[0f32; 3]; n], vec![[0i32; 4]; n]);
            project_chunk(&mut o1, &mut b1, p, &cam, near);
            // SAFETY: simd_available() is true.
            unsafe { project_chunk_avx2(&mut o2, &mut b2, p, &cam, near) };
            assert!(o1.iter().flatten().zip(o2.iter().flatten()).all(|(x, y)| x.to_bits() == y.to_bits()));
            assert_eq!(b1, b2);
            assert!(o1.iter().any(|p| p[2] == 0.0) && o1.iter().any(|p| p[2] > 0.0));
        }
    }

    #[test]
    fn shading_arithmetic_is_the_same_with_and_without_simd() {
        if !simd_available() {
            return;
        }
        let mut x = 0x9e37_79b9_u32;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x as f32 / u32::MAX as f32
        };
        let n = 83;
        let mut r = ShadeRow::new(n);
        r.n = n;
        for i in 0..n {
            r.set(i, COL, (i % 40) as f32);
            for k in 0..3 {
                r.set(i, P + 3 * k, 40.0 * next() - 5.0);
                r.set(i, P + 3 * k + 1, 3.0 + 2.0 * next());
                r.set(i, P + 3 * k + 2, 1.0 / (500.0 + 100.0 * next()));
                r.set(i, OFFSET + 2 * k, (next() > 0.5) as u8 as f32);
                r.set(i, OFFSET + 2 * k + 1, (next() > 0.5) as u8 as f32);
                for a in 0..3 {
                    r.set(i, NORMAL + 3 * k + a, 2.0 * next() - 1.0);
                }
            }
            r.set(i, CELL, (30.0 * next()).floor());
            r.set(i, CELL + 1, (30.0 * next()).floor());
        }
        // A degenerate triangle (NaN barycentrics) and one whose normals cancel.
        for k in 0..3 {
            r.set(5, P + 3 * k, 1.0);
            r.set(6, NORMAL + 3 * k, if k == 0 { 1.0 } else { -0.5 });
        }
        for light in [Some([0.3, -0.4, 0.866]), None] {
            let mut a = ShadeRow { n, input: r.input.clone(), output: r.output.clone() };
            let mut b = ShadeRow { n, input: r.input.clone(), output: r.output.clone() };
            shade_math(&mut a, 4.0, 31, 31, light, 0.2, true);
            shade_math(&mut b, 4.0, 31, 31, light, 0.2, false);
            let bits = |r: &ShadeRow| r.output.iter().flatten().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&b));
            assert!(a.get(5, 0).is_nan() && (0..n).filter(|&i| i != 5).all(|i| (0.0..=30.0).contains(&a.get(i, 0))));
        }
    }

    type DrawFn = fn(&[Projected; 4], u64, &mut [u64], usize, f32, f32);

    #[test]
    fn every_pixel_of_a_grid_is_drawn_once() {
        // Corners exactly on pixel centres and edges through many more: the top-left rule
        // must give every pixel inside exactly one triangle, for both diagonal directions.
        let (n, w, h) = (7usize, 40usize, 40usize);
        let at = |x: usize, y: usize| -> Projected { [(3 * x + 2) as f32 + if y % 2 == 1 { 1.0 } else { 0.0 }, (4 * y + 2) as f32 + (x % 3) as f32, 1.0] };
        let mut counts = vec![0u32; w * h];
        for cy in 0..n - 1 {
            for cx in 0..n - 1 {
                let q = [at(cx, cy), at(cx + 1, cy), at(cx, cy + 1), at(cx + 1, cy + 1)];
                let kinds: [DrawFn; 2] =
                    if (cx + cy) % 2 == 0 { [draw::<0>, draw::<1>] } else { [draw::<2>, draw::<3>] };
                for f in kinds {
                    let mut keys = vec![EMPTY; w * h];
                    f(&q, 0, &mut keys, w, (w - 1) as f32, (h - 1) as f32);
                    for (c, k) in counts.iter_mut().zip(&keys) {
                        *c += u32::from(*k != EMPTY);
                    }
                }
            }
        }
        assert!(counts.iter().all(|&c| c <= 1));
        // Inside the hull (rows 6..=24 between the columns of the left and right borders).
        for r in 7..24 {
            for c in 6..19 {
                assert_eq!(counts[r * w + c], 1, "pixel ({r}, {c})");
            }
        }
    }
}
