//! A displacement map back to a triangle mesh (paper §2.2): one vertex per valid pixel at
//! `x = c + D v`, triangles between adjacent valid pixels, none across a hole or a depth
//! jump, area-weighted vertex normals, and UVs at the pixel centres.
//!
//! Each 2x2 cell of pixels gives two triangles (split along the diagonal with the smaller
//! depth difference) or one if a corner is missing. Triangles are wound counter-clockwise
//! as seen from outside: columns run towards the face's left and rows downwards, so
//! (top-left, bottom-left, top-right) turns counter-clockwise seen from the front and the
//! normal points away from the centre.

use ndarray::{Array1, Array2, Array3, ArrayView2, ArrayView3, Axis};
use rayon::prelude::*;

use crate::ellipsoid::{Ellipsoid, Grid};
use crate::error::{Error, Result};

/// A mesh as flat arrays, ready for `trimesh.Trimesh(vertices, faces, vertex_normals=...)`.
pub struct MapMesh {
    /// (N, 3) world positions in mm.
    pub vertices: Array2<f64>,
    /// (M, 3) vertex indices, counter-clockwise seen from outside.
    pub faces: Array2<i64>,
    /// (N, 3) unit area-weighted vertex normals, pointing away from the centre.
    pub normals: Array2<f64>,
    /// (N, 2) texture coordinates: `u = (x + 0.5) / W`, `v = 1 - (y + 0.5) / H`.
    pub uv: Array2<f64>,
    /// (N,) flat pixel index `y * W + x` of each vertex.
    pub pixels: Array1<i64>,
}

/// Options of [`map_to_mesh`].
#[derive(Clone, Copy, Debug)]
pub struct MeshOptions {
    /// No triangle joins pixels whose displacements differ by more than this (mm).
    pub max_jump: f64,
    /// Pixels whose confidence is below this are holes.
    pub min_confidence: f32,
}

impl Default for MeshOptions {
    fn default() -> Self {
        MeshOptions { max_jump: 5.0, min_confidence: 0.0 }
    }
}

/// Corner offsets (dy, dx) of a cell: top-left, top-right, bottom-left, bottom-right.
const CORNERS: [(usize, usize); 4] = [(0, 0), (0, 1), (1, 0), (1, 1)];
const TL: u8 = 0;
const TR: u8 = 1;
const BL: u8 = 2;
const BR: u8 = 3;

/// The triangles of one 2x2 cell, as corner numbers.
#[derive(Clone, Copy, Default)]
struct Cell {
    tris: [[u8; 3]; 2],
    count: u8,
}

impl Cell {
    #[inline]
    fn triangles(&self) -> &[[u8; 3]] {
        &self.tris[..self.count as usize]
    }
}

/// The triangles of the cell whose top-left pixel is (y, x).
#[inline]
fn triangulate(depth: &[f32], valid: &[bool], width: usize, y: usize, x: usize, max_jump: f64) -> Cell {
    let i = y * width + x;
    let at = [i, i + 1, i + width, i + width + 1];
    let ok = at.map(|k| valid[k]);
    let dz = at.map(|k| depth[k] as f64);
    let candidates: ([[u8; 3]; 2], usize) = match ok.iter().filter(|&&v| v).count() {
        4 => {
            if (dz[0] - dz[3]).abs() < (dz[1] - dz[2]).abs() {
                ([[TL, BL, BR], [TL, BR, TR]], 2)
            } else {
                ([[TL, BL, TR], [TR, BL, BR]], 2)
            }
        }
        3 => {
            let tri = if !ok[0] {
                [TR, BL, BR]
            } else if !ok[1] {
                [TL, BL, BR]
            } else if !ok[2] {
                [TL, BR, TR]
            } else {
                [TL, BL, TR]
            };
            ([tri, tri], 1)
        }
        _ => return Cell::default(),
    };
    let mut cell = Cell::default();
    for tri in &candidates.0[..candidates.1] {
        let (a, b, c) = (dz[tri[0] as usize], dz[tri[1] as usize], dz[tri[2] as usize]);
        if a.max(b).max(c) - a.min(b).min(c) <= max_jump {
            cell.tris[cell.count as usize] = *tri;
            cell.count += 1;
        }
    }
    cell
}

#[inline]
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Splits `buf` into consecutive pieces of `counts[i] * per` elements.
fn split_rows<'a, T>(mut buf: &'a mut [T], counts: &[usize], per: usize) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(counts.len());
    for &c in counts {
        let (head, tail) = buf.split_at_mut(c * per);
        out.push(head);
        buf = tail;
    }
    out
}

/// Triangulates a displacement map `d` (H, W) over ellipsoid `e` and grid `g`.
/// `confidence` (H, W), if given, marks pixels below `options.min_confidence` as holes.
pub fn map_to_mesh(
    e: &Ellipsoid,
    g: &Grid,
    d: ArrayView2<f32>,
    confidence: Option<ArrayView2<f32>>,
    options: MeshOptions,
) -> Result<MapMesh> {
    let (h, w) = d.dim();
    if (h, w) != (g.height, g.width) {
        return Err(Error::invalid("displacement", format!("expected the grid's shape {:?}, got {:?}", (g.height, g.width), (h, w))));
    }
    if let Some(c) = &confidence {
        if c.dim() != (h, w) {
            return Err(Error::invalid("confidence", format!("expected the shape of displacement {:?}, got {:?}", (h, w), c.dim())));
        }
    }
    if options.max_jump.is_nan() || options.max_jump <= 0.0 {
        return Err(Error::invalid("max_jump", format!("must be a positive number of mm, got {}", options.max_jump)));
    }
    if !options.min_confidence.is_finite() {
        return Err(Error::invalid("min_confidence", "must be finite"));
    }
    let max_jump = options.max_jump;

    // Valid pixels and their positions, in flat row-major buffers.
    let mut depth = vec![0f32; h * w];
    let mut valid = vec![false; h * w];
    let mut position = vec![[0f64; 3]; h * w];
    let (sin_lon, cos_lon): (Vec<f64>, Vec<f64>) = (0..w).map(|x| g.lon(x as f64).sin_cos()).unzip();
    let r = e.radii;
    let axes = e.axes;
    depth
        .par_chunks_mut(w)
        .zip(valid.par_chunks_mut(w))
        .zip(position.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((dz, ok), pos))| {
            let (sp, cp) = g.lat(y as f64).sin_cos();
            for x in 0..w {
                let dv = d[[y, x]];
                let confident = confidence.as_ref().is_none_or(|c| c[[y, x]] >= options.min_confidence);
                dz[x] = dv;
                ok[x] = dv.is_finite() && dv > 0.0 && confident;
                if ok[x] {
                    let l = [r[0] * cp * sin_lon[x], r[1] * sp, r[2] * cp * cos_lon[x]];
                    let v = [0, 1, 2].map(|k| l[0] * axes[0][k] + l[1] * axes[1][k] + l[2] * axes[2][k]);
                    let scale = dv as f64 / (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    pos[x] = [0, 1, 2].map(|k| e.centre[k] + scale * v[k]);
                }
            }
        });

    // Every cell's triangles.
    let cw = w - 1;
    let mut cells = vec![Cell::default(); (h - 1) * cw];
    cells.par_chunks_mut(cw).enumerate().for_each(|(y, row)| {
        for (x, cell) in row.iter_mut().enumerate() {
            *cell = triangulate(&depth, &valid, w, y, x, max_jump);
        }
    });

    // Per pixel: the sum of the (area-weighted) normals of its triangles, in the fixed
    // order of the four cells around it. A pixel in no triangle is no vertex.
    let mut normal = vec![[0f64; 3]; h * w];
    let mut used = vec![false; h * w];
    normal.par_chunks_mut(w).zip(used.par_chunks_mut(w)).enumerate().for_each(|(y, (nrow, urow))| {
        for x in 0..w {
            if !valid[y * w + x] {
                continue;
            }
            let mut n = [0.0; 3];
            let mut touched = false;
            for (dy, dx, me) in [(1, 1, BR), (1, 0, BL), (0, 1, TR), (0, 0, TL)] {
                if y < dy || x < dx || y - dy + 1 >= h || x - dx + 1 >= w {
                    continue;
                }
                let (cy, cx) = (y - dy, x - dx);
                for tri in cells[cy * cw + cx].triangles() {
                    if !tri.contains(&me) {
                        continue;
                    }
                    let p = tri.map(|c| {
                        let (oy, ox) = CORNERS[c as usize];
                        position[(cy + oy) * w + cx + ox]
                    });
                    let f = cross(sub(p[1], p[0]), sub(p[2], p[0]));
                    n = [n[0] + f[0], n[1] + f[1], n[2] + f[2]];
                    touched = true;
                }
            }
            urow[x] = touched;
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            nrow[x] = if len > 0.0 {
                [n[0] / len, n[1] / len, n[2] / len]
            } else {
                // Only degenerate triangles: the ray direction.
                let p = sub(position[y * w + x], e.centre);
                let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                [p[0] / l, p[1] / l, p[2] / l]
            };
        }
    });

    // Number the vertices row by row and gather them.
    let row_vertices: Vec<usize> = used.par_chunks(w).map(|r| r.iter().filter(|&&u| u).count()).collect();
    let mut vertex_start = vec![0usize; h + 1];
    for y in 0..h {
        vertex_start[y + 1] = vertex_start[y] + row_vertices[y];
    }
    let n_vertices = vertex_start[h];
    let mut index = vec![0i64; h * w];
    let mut vertices = vec![0f64; n_vertices * 3];
    let mut normals = vec![0f64; n_vertices * 3];
    let mut uv = vec![0f64; n_vertices * 2];
    let mut pixels = vec![0i64; n_vertices];
    split_rows(&mut vertices, &row_vertices, 3)
        .into_par_iter()
        .zip(split_rows(&mut normals, &row_vertices, 3))
        .zip(split_rows(&mut uv, &row_vertices, 2))
        .zip(split_rows(&mut pixels, &row_vertices, 1))
        .zip(index.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((((vs, ns), uvs), ps), irow))| {
            let mut i = 0;
            for (x, slot) in irow.iter_mut().enumerate() {
                let k = y * w + x;
                if !used[k] {
                    *slot = -1;
                    continue;
                }
                *slot = (vertex_start[y] + i) as i64;
                vs[3 * i..3 * i + 3].copy_from_slice(&position[k]);
                ns[3 * i..3 * i + 3].copy_from_slice(&normal[k]);
                uvs[2 * i] = (x as f64 + 0.5) / w as f64;
                uvs[2 * i + 1] = 1.0 - (y as f64 + 0.5) / h as f64;
                ps[i] = k as i64;
                i += 1;
            }
        });

    // Faces, cell row by cell row.
    let row_faces: Vec<usize> = cells.par_chunks(cw).map(|r| r.iter().map(|c| c.count as usize).sum()).collect();
    let n_faces: usize = row_faces.iter().sum();
    let mut faces = vec![0i64; n_faces * 3];
    split_rows(&mut faces, &row_faces, 3).into_par_iter().enumerate().for_each(|(y, out)| {
        let mut f = 0;
        for x in 0..cw {
            for tri in cells[y * cw + x].triangles() {
                for (k, &c) in tri.iter().enumerate() {
                    let (oy, ox) = CORNERS[c as usize];
                    out[3 * f + k] = index[(y + oy) * w + x + ox];
                }
                f += 1;
            }
        }
    });

    let shaped = |v: Vec<f64>, cols: usize| Array2::from_shape_vec((v.len() / cols, cols), v).expect("sizes match");
    Ok(MapMesh {
        vertices: shaped(vertices, 3),
        faces: Array2::from_shape_vec((n_faces, 3), faces).expect("sizes match"),
        normals: shaped(normals, 3),
        uv: shaped(uv, 2),
        pixels: Array1::from(pixels),
    })
}

/// Linear RGB in [0, 1] to 8-bit sRGB (IEC 61966-2-1), for texture images. NaN becomes 0.
pub fn linear_to_srgb8(texture: ArrayView3<f32>) -> Result<Array3<u8>> {
    if texture.dim().2 != 3 {
        return Err(Error::invalid("texture", format!("expected shape (H, W, 3), got {:?}", texture.shape())));
    }
    let mut out = Array3::<u8>::zeros(texture.dim());
    out.axis_iter_mut(Axis(0)).into_par_iter().zip(texture.axis_iter(Axis(0))).for_each(|(mut o, t)| {
        o.iter_mut().zip(t.iter()).for_each(|(o, &v)| {
            let c = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) as f64 };
            let s = if c <= 0.003_130_8 { 12.92 * c } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
            *o = (s * 255.0).round() as u8;
        });
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ellipsoid::Extent;

    fn sphere() -> (Ellipsoid, Grid) {
        let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let e = Ellipsoid::new([1.0, 2.0, 3.0], id, [80.0, 100.0, 90.0]).unwrap();
        let g = Grid::new(Extent::new(-1.5, 1.5, -1.0, 1.0).unwrap(), 16, 24).unwrap();
        (e, g)
    }

    #[test]
    fn full_map_gives_a_grid_mesh_facing_out() {
        let (e, g) = sphere();
        let d = Array2::<f32>::from_elem((16, 24), 100.0);
        let m = map_to_mesh(&e, &g, d.view(), None, MeshOptions::default()).unwrap();
        assert_eq!(m.vertices.nrows(), 16 * 24);
        assert_eq!(m.faces.nrows(), 2 * 15 * 23);
        for f in m.faces.outer_iter() {
            let p: Vec<[f64; 3]> = (0..3).map(|k| {
                let i = f[k] as usize;
                [m.vertices[[i, 0]], m.vertices[[i, 1]], m.vertices[[i, 2]]]
            }).collect();
            let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
            let out = sub(p[0], e.centre);
            assert!(n[0] * out[0] + n[1] * out[1] + n[2] * out[2] > 0.0);
        }
        // On a sphere of radius 100 the normal is the radial direction (to the mesh's
        // discretisation).
        for i in 0..m.vertices.nrows() {
            let r = sub([m.vertices[[i, 0]], m.vertices[[i, 1]], m.vertices[[i, 2]]], e.centre);
            let c = (r[0] * m.normals[[i, 0]] + r[1] * m.normals[[i, 1]] + r[2] * m.normals[[i, 2]]) / 100.0;
            assert!(c > 0.99, "normal {i} off by acos({c})");
        }
    }

    #[test]
    fn holes_and_jumps_cut_triangles() {
        let (e, g) = sphere();
        let mut d = Array2::<f32>::from_elem((16, 24), 100.0);
        d[[5, 5]] = f32::NAN;
        for y in 0..16 {
            for x in 12..24 {
                d[[y, x]] = 120.0; // a 20 mm step between columns 11 and 12
            }
        }
        let m = map_to_mesh(&e, &g, d.view(), None, MeshOptions::default()).unwrap();
        // Each of the NaN's 4 cells keeps the one triangle of its other 3 corners; the step
        // loses both triangles of its 15 cells.
        assert_eq!(m.faces.nrows(), 2 * 15 * 23 - 4 - 2 * 15);
        assert!(!m.pixels.iter().any(|&p| p == 5 * 24 + 5));
    }
}
