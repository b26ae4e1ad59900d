//! A displacement map back to a triangle mesh (paper §2.2): one vertex per valid pixel at
//! `x = c + D v`, triangles between adjacent valid pixels, none across a hole or a depth
//! jump, area-weighted vertex normals, and UVs at the pixel centres.
//!
//! Each 2x2 cell of pixels gives two triangles (split along the diagonal with the smaller
//! depth difference) or one if a corner is missing. Triangles are wound counter-clockwise
//! as seen from outside: columns run towards the face's left and rows downwards, so
//! (top-left, bottom-left, top-right) turns counter-clockwise seen from the front and the
//! normal points away from the centre.

use ndarray::{Array1, Array2, Array3, ArrayView2, Axis};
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

/// The triangles (as corner numbers) of the cell whose top-left pixel is (y, x).
#[inline]
fn cell_triangles(d: &ArrayView2<f32>, valid: &[bool], width: usize, y: usize, x: usize, max_jump: f64) -> ([[u8; 3]; 2], usize) {
    let at = |c: u8| {
        let (dy, dx) = CORNERS[c as usize];
        (y + dy) * width + x + dx
    };
    let ok = [valid[at(TL)], valid[at(TR)], valid[at(BL)], valid[at(BR)]];
    let depth = |c: u8| {
        let (dy, dx) = CORNERS[c as usize];
        d[[y + dy, x + dx]] as f64
    };
    let candidates: ([[u8; 3]; 2], usize) = match ok.iter().filter(|&&v| v).count() {
        4 => {
            if (depth(TL) - depth(BR)).abs() < (depth(TR) - depth(BL)).abs() {
                ([[TL, BL, BR], [TL, BR, TR]], 2)
            } else {
                ([[TL, BL, TR], [TR, BL, BR]], 2)
            }
        }
        3 => {
            let tri = if !ok[TL as usize] {
                [TR, BL, BR]
            } else if !ok[TR as usize] {
                [TL, BL, BR]
            } else if !ok[BL as usize] {
                [TL, BR, TR]
            } else {
                [TL, BL, TR]
            };
            ([tri, tri], 1)
        }
        _ => ([[0; 3]; 2], 0),
    };
    let (tris, n) = candidates;
    let mut out = ([[0u8; 3]; 2], 0usize);
    for tri in &tris[..n] {
        let (a, b, c) = (depth(tri[0]), depth(tri[1]), depth(tri[2]));
        let spread = a.max(b).max(c) - a.min(b).min(c);
        if spread <= max_jump {
            out.0[out.1] = *tri;
            out.1 += 1;
        }
    }
    out
}

#[inline]
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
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
    if !(options.max_jump > 0.0) {
        return Err(Error::invalid("max_jump", format!("must be a positive number of mm, got {}", options.max_jump)));
    }
    if !options.min_confidence.is_finite() {
        return Err(Error::invalid("min_confidence", "must be finite"));
    }

    // Valid pixels and their positions.
    let mut valid = vec![false; h * w];
    let mut position = Array3::<f64>::zeros((h, w, 3));
    valid.par_chunks_mut(w).zip(position.axis_iter_mut(Axis(0))).enumerate().for_each(|(y, (ok, mut pos))| {
        let lat = g.lat(y as f64);
        for x in 0..w {
            let dv = d[[y, x]];
            let confident = confidence.as_ref().is_none_or(|c| c[[y, x]] >= options.min_confidence);
            ok[x] = dv.is_finite() && dv > 0.0 && confident;
            if ok[x] {
                let v = e.direction(g.lon(x as f64), lat);
                for k in 0..3 {
                    pos[[x, k]] = e.centre[k] + dv as f64 * v[k];
                }
            }
        }
    });
    let point = |y: usize, x: usize| [position[[y, x, 0]], position[[y, x, 1]], position[[y, x, 2]]];
    let max_jump = options.max_jump;

    // Per pixel: the summed (area-weighted) normals of the triangles it is a corner of, in
    // the fixed order of the four cells around it. A pixel in no triangle is no vertex.
    let mut normal_sum = Array3::<f64>::zeros((h, w, 3));
    let mut used = vec![false; h * w];
    normal_sum.axis_iter_mut(Axis(0)).into_par_iter().zip(used.par_chunks_mut(w)).enumerate().for_each(
        |(y, (mut nrow, urow))| {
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
                    let (tris, count) = cell_triangles(&d, &valid, w, cy, cx, max_jump);
                    for tri in &tris[..count] {
                        if !tri.contains(&me) {
                            continue;
                        }
                        let p = tri.map(|c| point(cy + CORNERS[c as usize].0, cx + CORNERS[c as usize].1));
                        let f = cross(sub(p[1], p[0]), sub(p[2], p[0]));
                        n = [n[0] + f[0], n[1] + f[1], n[2] + f[2]];
                        touched = true;
                    }
                }
                urow[x] = touched;
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if touched && len > 0.0 {
                    for k in 0..3 {
                        nrow[[x, k]] = n[k] / len;
                    }
                } else if touched {
                    // Only degenerate triangles: fall back to the ray direction.
                    let v = e.direction(g.lon(x as f64), g.lat(y as f64));
                    for k in 0..3 {
                        nrow[[x, k]] = v[k];
                    }
                }
            }
        },
    );

    // Number the vertices row by row.
    let row_vertices: Vec<usize> = used.par_chunks(w).map(|r| r.iter().filter(|&&u| u).count()).collect();
    let mut vertex_start = vec![0usize; h + 1];
    for y in 0..h {
        vertex_start[y + 1] = vertex_start[y] + row_vertices[y];
    }
    let n_vertices = vertex_start[h];
    let mut index = vec![-1i64; h * w];
    index.par_chunks_mut(w).enumerate().for_each(|(y, irow)| {
        let mut next = vertex_start[y] as i64;
        for x in 0..w {
            if used[y * w + x] {
                irow[x] = next;
                next += 1;
            }
        }
    });

    let mut vertices = Array2::<f64>::zeros((n_vertices, 3));
    let mut normals = Array2::<f64>::zeros((n_vertices, 3));
    let mut uv = Array2::<f64>::zeros((n_vertices, 2));
    let mut pixels = Array1::<i64>::zeros(n_vertices);
    for y in 0..h {
        // Rows are cheap; keep this serial and simple.
        let mut i = vertex_start[y];
        for x in 0..w {
            if used[y * w + x] {
                for k in 0..3 {
                    vertices[[i, k]] = position[[y, x, k]];
                    normals[[i, k]] = normal_sum[[y, x, k]];
                }
                uv[[i, 0]] = (x as f64 + 0.5) / w as f64;
                uv[[i, 1]] = 1.0 - (y as f64 + 0.5) / h as f64;
                pixels[i] = (y * w + x) as i64;
                i += 1;
            }
        }
    }

    // Faces, cell row by cell row.
    let cell_rows = h - 1;
    let row_faces: Vec<Vec<[i64; 3]>> = (0..cell_rows)
        .into_par_iter()
        .map(|y| {
            let mut out = Vec::new();
            for x in 0..w - 1 {
                let (tris, count) = cell_triangles(&d, &valid, w, y, x, max_jump);
                for tri in &tris[..count] {
                    out.push(tri.map(|c| index[(y + CORNERS[c as usize].0) * w + x + CORNERS[c as usize].1]));
                }
            }
            out
        })
        .collect();
    let n_faces: usize = row_faces.iter().map(Vec::len).sum();
    let mut faces = Array2::<i64>::zeros((n_faces, 3));
    let mut f = 0;
    for row in &row_faces {
        for tri in row {
            for k in 0..3 {
                faces[[f, k]] = tri[k];
            }
            f += 1;
        }
    }
    Ok(MapMesh { vertices, faces, normals, uv, pixels })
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
