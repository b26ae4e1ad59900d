//! Hot loops of the virtual rig's person model (`python/facesynth/rig/person.py`).
//!
//! The rig's truth maps solve, per ray of a target ellipsoid, for the skin material point
//! that the forward warp moves onto the ray (`facesynth.rig.truth`). This module evaluates
//! the same warp as `Person.skin_points` (neutral radius table, jaw rotation about the
//! hinge, lip fields, eyelid rotation) and runs the same Newton solve per ray, in parallel
//! over rays. The Python model stays the reference: `tests/test_rig_person.py` checks the
//! two agree to 1e-9 mm.

use std::f64::consts::PI;

use ndarray::{Array1, Array2, ArrayView1, ArrayView2};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Number of packed model parameters (see [`SkinModel::from_packed`]).
pub const MODEL_LEN: usize = 37;
/// Number of packed state values: 9 mouth parameters (jaw, opening, spread, rounding,
/// protrusion, closure, press, tuck, tongue_tip) and blink.
pub const STATE_LEN: usize = 10;

/// The person's skin model: shape constants plus the neutral radius table.
#[derive(Clone, Copy)]
pub struct SkinModel<'a> {
    abc: [f64; 3],
    k_lon: f64,
    /// sinh(k_lon) / pi, hoisted out of [`SkinModel::r0`].
    sinh_k_pi: f64,
    k_lat: f64,
    lat_c: f64,
    lat_a: f64,
    s0: f64,
    s1: f64,
    mouth: [f64; 5],     // lon0, lat0, kx, ky, half width L
    eyes: [[f64; 4]; 2], // per side (0 left, 1 right): lon0, lat0, kx, ky
    eye_half: f64,
    hinge: [f64; 3],
    glide: [f64; 2],
    eye_centres: [[f64; 3]; 2],
    eye_radius: f64,
    eye_upper: f64,
    eye_lower: f64,
    table: ArrayView2<'a, f64>,
}

/// One frame's state: the mouth parameters and the blink.
#[derive(Clone, Copy, Debug, Default)]
pub struct SkinState {
    jaw: f64,
    opening: f64,
    spread: f64,
    rounding: f64,
    protrusion: f64,
    closure: f64,
    press: f64,
    tuck: f64,
    blink: f64,
    neutral_mouth: bool,
}

impl SkinState {
    /// From the packed form (see [`STATE_LEN`]).
    pub fn from_packed(s: &[f64]) -> Result<Self> {
        if s.len() != STATE_LEN || s.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                "state",
                format!("expected {STATE_LEN} finite numbers, got {}", s.len()),
            ));
        }
        Ok(Self {
            jaw: s[0],
            opening: s[1],
            spread: s[2],
            rounding: s[3],
            protrusion: s[4],
            closure: s[5],
            press: s[6],
            tuck: s[7],
            blink: s[9],
            neutral_mouth: s[..9].iter().all(|&v| v == 0.0),
        })
    }
}

fn smoothstep(x: f64) -> f64 {
    let t = x.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn bump(x: f64) -> f64 {
    let t = (1.0 - x * x).clamp(0.0, 1.0);
    t * t * t
}

fn softpos(x: f64, eps: f64) -> f64 {
    0.5 * (x + (x * x + eps * eps).sqrt())
}

/// Angle subtended by the cut segment (-L, L), on the branch of `sheet` (0 above, 1 below).
fn theta(u: f64, v: f64, l: f64, sheet: u8) -> f64 {
    let th = (2.0 * v * l).atan2(u * u + v * v - l * l);
    if sheet == 0 && th < -0.5 * PI {
        th + 2.0 * PI
    } else if sheet == 1 && th > 0.5 * PI {
        th - 2.0 * PI
    } else {
        th
    }
}

impl<'a> SkinModel<'a> {
    /// The packed parameters, in order: a b c (3), k_lon k_lat lat_c lat_a s0 s1 (6),
    /// mouth lon0 lat0 kx ky L (5), left eye lon0 lat0 kx ky (4), right eye (4), eye half
    /// width (1), hinge (3), glide (2), eye centres left and right (6), eye radius, upper and
    /// lower lid margins (3): [`MODEL_LEN`] numbers. `table` is the neutral radius at the
    /// nodes (n_lat, n_lon).
    pub fn from_packed(p: &[f64], table: ArrayView2<'a, f64>) -> Result<Self> {
        if p.len() != MODEL_LEN || p.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                "model",
                format!("expected {MODEL_LEN} finite numbers, got {}", p.len()),
            ));
        }
        if table.nrows() < 2 || table.ncols() < 2 {
            return Err(Error::invalid("table", "expected at least 2 x 2 nodes"));
        }
        if p[7] == p[8] {
            return Err(Error::invalid("model", "s0 and s1 must differ"));
        }
        Ok(Self {
            abc: [p[0], p[1], p[2]],
            k_lon: p[3],
            sinh_k_pi: p[3].sinh() / PI,
            k_lat: p[4],
            lat_c: p[5],
            lat_a: p[6],
            s0: p[7],
            s1: p[8],
            mouth: [p[9], p[10], p[11], p[12], p[13]],
            eyes: [[p[14], p[15], p[16], p[17]], [p[18], p[19], p[20], p[21]]],
            eye_half: p[22],
            hinge: [p[23], p[24], p[25]],
            glide: [p[26], p[27]],
            eye_centres: [[p[28], p[29], p[30]], [p[31], p[32], p[33]]],
            eye_radius: p[34],
            eye_upper: p[35],
            eye_lower: p[36],
            table,
        })
    }

    fn r0(&self, lon: f64, lat: f64) -> f64 {
        let (n_lat, n_lon) = self.table.dim();
        let k = self.k_lon;
        let mut fx = ((lon * self.sinh_k_pi).asinh() / k + 1.0) * (0.5 * (n_lon as f64 - 1.0));
        let s = ((lat - self.lat_c) / self.lat_a).asinh() / self.k_lat;
        let mut fy = (s - self.s0) * ((n_lat as f64 - 1.0) / (self.s1 - self.s0));
        fx = fx.clamp(0.0, n_lon as f64 - 1.000001);
        fy = fy.clamp(0.0, n_lat as f64 - 1.000001);
        let (ix, iy) = (fx as usize, fy as usize);
        let (tx, ty) = (fx - ix as f64, fy - iy as f64);
        let t = &self.table;
        let v00 = t[[iy, ix]];
        let v01 = t[[iy, ix + 1]];
        let v10 = t[[iy + 1, ix]];
        let v11 = t[[iy + 1, ix + 1]];
        (v00 * (1.0 - tx) + v01 * tx) * (1.0 - ty) + (v10 * (1.0 - tx) + v11 * tx) * ty
    }

    fn neutral(&self, lon: f64, lat: f64) -> [f64; 3] {
        let cl = lat.cos();
        let v = [
            self.abc[0] * cl * lon.sin(),
            self.abc[1] * lat.sin(),
            self.abc[2] * cl * lon.cos(),
        ];
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let r = self.r0(lon, lat) / n;
        [v[0] * r, v[1] * r, v[2] * r]
    }

    /// The posed skin position of material point (lon, lat) on `sheet`.
    pub fn skin_point(&self, lon: f64, lat: f64, sheet: u8, st: &SkinState) -> [f64; 3] {
        let p = self.neutral(lon, lat);
        let mut out = p;
        let [mlon, mlat, mkx, mky, l] = self.mouth;
        let u = (lon - mlon) * mkx;
        let v = (lat - mlat) * mky;
        if u.abs() < l + 70.0 && v < 45.0 && !st.neutral_mouth {
            out = self.mouth_warp(p, u, v, sheet, lat, st);
        }
        if st.blink > 0.0 {
            for (side, sign) in [(0usize, 1.0), (1usize, -1.0)] {
                let [lon0, lat0, kx, ky] = self.eyes[side];
                let u = (lon - lon0) * kx * sign;
                let v = (lat - lat0) * ky;
                if u.abs() < 26.0 && (v - 4.0).abs() < 22.0 {
                    out = self.blink_warp(out, u, v, sheet, side, st.blink);
                }
            }
        }
        out
    }

    fn mouth_warp(
        &self,
        p: [f64; 3],
        u: f64,
        v: f64,
        sheet: u8,
        lat: f64,
        ms: &SkinState,
    ) -> [f64; 3] {
        let l = self.mouth[4];
        let th = theta(u, v, l, sheet);
        let t = 0.5 - th / (2.0 * PI);
        let x = 1.0 - (u / l) * (u / l);
        let g = 0.5 * 0.5 * (x + (x * x + 0.05 * 0.05).sqrt());
        let rho = 4.0 * g * (t - 0.5);
        let mut sigma = smoothstep(0.5 * (1.0 - v / 16.0 + rho));
        let lam_lo = softpos(rho, 0.1);
        let lam_up = softpos(-rho, 0.1);
        sigma *= smoothstep((lat - (-74.0f64).to_radians()) / 26.0f64.to_radians());
        sigma *= smoothstep((l + 62.0 - u.abs()) / 30.0);
        let ce = smoothstep(ms.closure / 0.85);
        let w_cl = bump(v / 20.0) * smoothstep((l + 14.0 - u.abs()) / 10.0);
        let alpha = ms.jaw.to_radians() * (1.0 - ce * w_cl);
        let (sa, ca) = alpha.sin_cos();
        let h = self.hinge;
        let d = [p[0] - h[0], p[1] - h[1], p[2] - h[2]];
        let glide = alpha.to_degrees();
        let rot = [
            d[0] + h[0],
            d[1] * ca - d[2] * sa + h[1] - self.glide[0] * glide,
            d[1] * sa + d[2] * ca + h[2] + self.glide[1] * glide,
        ];
        let mut xo = [
            p[0] + sigma * (rot[0] - p[0]),
            p[1] + sigma * (rot[1] - p[1]),
            p[2] + sigma * (rot[2] - p[2]),
        ];
        let wv = bump(v / 20.0);
        let corner = 6.0 * ms.spread - 13.0 * ms.rounding;
        let beyond = (u.abs() - l).max(0.0) / 20.0;
        let phi = (u / l) * (-(beyond * beyond)).exp();
        xo[0] += corner * phi * wv;
        let w_lips = bump(u / (l + 10.0)) * bump(v / 17.0);
        let forward = 8.0 * ms.protrusion + 3.0 * ms.rounding - 1.5 * ms.spread - 1.5 * ms.press;
        xo[2] += forward * w_lips;
        let opening = ms.opening * (1.0 - ce);
        let raise_up = 0.45 * opening + 1.6 * ms.tuck;
        let drop_lo = 0.55 * opening;
        let press = 1.3 * ms.press * ce + 0.4 * ce;
        let wl = bump(v / 15.0) * bump(u / (l + 8.0));
        xo[1] += (raise_up * lam_up - drop_lo * lam_lo + press * (lam_lo - lam_up)) * wl;
        let tuck = ms.tuck * lam_lo * (-((v / 8.0) * (v / 8.0))).exp() * bump(u / (l + 6.0));
        xo[1] += 4.0 * tuck;
        xo[2] -= 7.0 * tuck;
        xo
    }

    fn blink_warp(
        &self,
        p: [f64; 3],
        u: f64,
        v: f64,
        sheet: u8,
        side: usize,
        blink: f64,
    ) -> [f64; 3] {
        let l = self.eye_half;
        let th = theta(u, v, l, sheet);
        let t = 0.5 - th / (2.0 * PI);
        let x = 1.0 - (u / l) * (u / l);
        let g = 0.25 * (x + (x * x + 0.05 * 0.05).sqrt());
        let rho = 4.0 * g * (t - 0.5);
        let lam = (1.45 * softpos(-rho, 0.05)).min(1.0);
        let xc = (u / l).clamp(-1.0, 1.0);
        let base = (1.0 - xc * xc).clamp(0.0, 1.0);
        let gap = self.eye_upper * base.powf(0.75) * (1.0 + 0.25 * xc)
            + self.eye_lower * base.powf(0.9)
            + 0.8;
        let top = self.eye_upper + 12.0;
        let wv = smoothstep((top - v) / 9.0) * bump(u / 24.0);
        let beta = blink * (lam * wv * gap / (self.eye_radius + 1.1));
        let c = self.eye_centres[side];
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        let (sb, cb) = beta.sin_cos();
        [
            d[0] + c[0],
            d[1] * cb - d[2] * sb + c[1],
            d[1] * sb + d[2] * cb + c[2],
        ]
    }
}

/// Posed skin positions (N, 3) of material points (N, 2) (lon, lat) on their sheets (N,).
pub fn skin_points(
    model: &SkinModel<'_>,
    state: &SkinState,
    material: ArrayView2<'_, f64>,
    sheet: ArrayView1<'_, u8>,
) -> Result<Array2<f64>> {
    if material.ncols() != 2 {
        return Err(Error::invalid(
            "material",
            format!("expected shape (N, 2), got {:?}", material.shape()),
        ));
    }
    if sheet.len() != material.nrows() {
        return Err(Error::invalid(
            "sheet",
            format!("expected {} values, got {}", material.nrows(), sheet.len()),
        ));
    }
    let pts: Vec<[f64; 3]> = (0..material.nrows())
        .into_par_iter()
        .map(|i| model.skin_point(material[[i, 0]], material[[i, 1]], sheet[i], state))
        .collect();
    let out = Array2::from_shape_fn((pts.len(), 3), |(i, k)| pts[i][k]);
    Ok(out)
}

/// Rays of the solve: a common origin and per ray the direction and two unit vectors
/// spanning the plane normal to it.
pub struct Rays<'a> {
    pub origin: [f64; 3],
    pub d: ArrayView2<'a, f64>,
    pub e1: ArrayView2<'a, f64>,
    pub e2: ArrayView2<'a, f64>,
}

/// A ray's solve: t along the ray, the material point, whether it converged onto the
/// ray, the last Jacobian of the residual and whether the residual fell below tolerance.
#[derive(Clone, Copy, Debug)]
struct Solved {
    t: f64,
    m: [f64; 2],
    ok: bool,
    jac: [f64; 4],
    converged: bool,
}

/// One ray's Newton solve of `X(m)` onto the ray, as `facesynth.rig.truth._solve_skin`.
///
/// Cold (`warm` None): the Jacobian (finite differences) is refreshed on the first two
/// steps and every third one after. Warm (`warm` the Jacobian predicted from solved
/// neighbours): chord steps with it for four steps (its error shrinks the residual by a
/// few hundredths a step), refreshed on every step after.
#[allow(clippy::too_many_arguments)]
fn solve_one(
    model: &SkinModel<'_>,
    st: &SkinState,
    c: [f64; 3],
    dir: [f64; 3],
    e1: [f64; 3],
    e2: [f64; 3],
    m0: [f64; 2],
    sheet: u8,
    iters: usize,
    warm: Option<[f64; 4]>,
) -> Solved {
    let h = 1e-6;
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let residual = |m: [f64; 2]| {
        let x = model.skin_point(m[0], m[1], sheet, st);
        let rel = [x[0] - c[0], x[1] - c[1], x[2] - c[2]];
        (dot(rel, e1), dot(rel, e2), rel)
    };
    let mut m = m0;
    let mut jac = warm.unwrap_or([0.0f64; 4]);
    let mut prev = f64::INFINITY;
    let mut rel_last = [0.0f64; 3];
    let mut stopped = false;
    let mut converged = false;
    for it in 0..iters {
        let (r1, r2, rel) = residual(m);
        rel_last = rel;
        let res = (r1 * r1 + r2 * r2).sqrt();
        let conv = res < 1e-4;
        let mut hopeless = it >= 5 && res > 2.0;
        if it >= 4 {
            hopeless |= res > 0.9 * prev;
        }
        prev = res;
        if conv || hopeless {
            stopped = true;
            converged = conv;
            break;
        }
        let refresh = match warm {
            None => it < 2 || it % 3 == 0,
            Some(_) => it >= 4,
        };
        if refresh {
            let (a1, a2, _) = residual([m[0] + h, m[1]]);
            let (b1, b2, _) = residual([m[0], m[1] + h]);
            jac = [(a1 - r1) / h, (b1 - r1) / h, (a2 - r2) / h, (b2 - r2) / h];
        }
        let [j11, j12, j21, j22] = jac;
        let mut det = j11 * j22 - j12 * j21;
        if det.abs() < 1e-9 {
            det = 1e-9;
        }
        let dl = -(j22 * r1 - j12 * r2) / det;
        let db = -(-j21 * r1 + j11 * r2) / det;
        let scale = (0.08 / (dl * dl + db * db).sqrt().max(1e-15)).min(1.0);
        m[0] += dl * scale;
        m[1] += db * scale;
    }
    if !stopped {
        rel_last = residual(m).2;
    }
    let t = dot(rel_last, dir);
    let miss = dot(rel_last, e1).hypot(dot(rel_last, e2));
    Solved {
        t,
        m,
        ok: miss < 1e-3 && t > 0.0,
        jac,
        converged,
    }
}

fn check_rays(rays: &Rays<'_>, m0: &ArrayView2<'_, f64>, sheet: u8) -> Result<usize> {
    let n = rays.d.nrows();
    for (name, a, cols) in [
        ("d", &rays.d, 3),
        ("e1", &rays.e1, 3),
        ("e2", &rays.e2, 3),
        ("m0", m0, 2),
    ] {
        if a.nrows() != n || a.ncols() != cols {
            return Err(Error::invalid(
                name,
                format!("expected shape ({n}, {cols}), got {:?}", a.shape()),
            ));
        }
    }
    if sheet > 1 {
        return Err(Error::invalid(
            "sheet",
            format!("expected 0 or 1, got {sheet}"),
        ));
    }
    Ok(n)
}

fn row3(a: &ArrayView2<'_, f64>, i: usize) -> [f64; 3] {
    [a[[i, 0]], a[[i, 1]], a[[i, 2]]]
}

fn unpack(solved: &[Solved]) -> (Array1<f64>, Array2<f64>, Array1<bool>) {
    let t = Array1::from_iter(solved.iter().map(|s| s.t));
    let m = Array2::from_shape_fn((solved.len(), 2), |(i, k)| solved[i].m[k]);
    let ok = Array1::from_iter(solved.iter().map(|s| s.ok));
    (t, m, ok)
}

/// Newton solves of the skin onto many rays (see [`solve_one`]), in parallel over rays.
/// Returns t (N,), material (N, 2) and converged (N,).
pub fn solve_skin(
    model: &SkinModel<'_>,
    state: &SkinState,
    rays: &Rays<'_>,
    m0: ArrayView2<'_, f64>,
    sheet: u8,
    iters: usize,
) -> Result<(Array1<f64>, Array2<f64>, Array1<bool>)> {
    let n = check_rays(rays, &m0, sheet)?;
    let solved: Vec<Solved> = (0..n)
        .into_par_iter()
        .map(|i| {
            solve_one(
                model,
                state,
                rays.origin,
                row3(&rays.d, i),
                row3(&rays.e1, i),
                row3(&rays.e2, i),
                [m0[[i, 0]], m0[[i, 1]]],
                sheet,
                iters,
                None,
            )
        })
        .collect();
    Ok(unpack(&solved))
}

/// Steps a warm start may take before the ray is solved cold instead.
const WARM_ITERS: usize = 8;
/// Neighbours whose t differ by more than this (mm) straddle an edge: no warm start.
const WARM_T_SPREAD: f64 = 3.0;

/// [`solve_skin`] for rays on a pixel grid, coarse to fine: the rays on every 4th row and
/// column are solved cold from `m0`; then those on every 2nd, then the rest, each warm
/// from its solved neighbours on the coarser lattice (start: its own `m0` moved by their
/// mean correction, Jacobian: their mean). A warm start that does not converge, or whose
/// neighbours failed or straddle an edge, is solved cold. Every ray reads only coarser
/// lattices, so the result is a function of the inputs alone, for any thread count.
///
/// `pixels` (N,) are the rays' flat grid indices (row * `width` + col), strictly
/// increasing.
#[allow(clippy::too_many_arguments)]
pub fn solve_skin_lattice(
    model: &SkinModel<'_>,
    state: &SkinState,
    rays: &Rays<'_>,
    m0: ArrayView2<'_, f64>,
    sheet: u8,
    iters: usize,
    pixels: ArrayView1<'_, i64>,
    width: usize,
) -> Result<(Array1<f64>, Array2<f64>, Array1<bool>)> {
    let n = check_rays(rays, &m0, sheet)?;
    if pixels.len() != n {
        return Err(Error::invalid(
            "pixels",
            format!("expected {n} values, got {}", pixels.len()),
        ));
    }
    if width == 0 {
        return Err(Error::invalid("width", "must be positive"));
    }
    let px: Vec<i64> = pixels.iter().copied().collect();
    if px.first().is_some_and(|&p| p < 0) || px.windows(2).any(|w| w[0] >= w[1]) {
        return Err(Error::invalid(
            "pixels",
            "expected non-negative, strictly increasing grid indices",
        ));
    }
    if n == 0 {
        return Ok((Array1::zeros(0), Array2::zeros((0, 2)), Array1::from_elem(0, false)));
    }
    let wi = width as i64;
    let rows = (px[n - 1] / wi + 1) as usize;
    // ray indices of grid row r: row_start[r]..row_start[r + 1]
    let mut row_start = vec![0usize; rows + 1];
    for &p in &px {
        row_start[(p / wi) as usize + 1] += 1;
    }
    for r in 0..rows {
        row_start[r + 1] += row_start[r];
    }
    let find = |r: i64, c: i64| -> Option<usize> {
        if r < 0 || c < 0 || c >= wi || r >= rows as i64 {
            return None;
        }
        let (a, b) = (row_start[r as usize], row_start[r as usize + 1]);
        px[a..b].binary_search(&(r * wi + c)).ok().map(|k| a + k)
    };
    let stride = |p: i64| {
        let (r, c) = (p / wi, p % wi);
        if r % 4 == 0 && c % 4 == 0 {
            4
        } else if r % 2 == 0 && c % 2 == 0 {
            2
        } else {
            1
        }
    };
    let mm0 = |i: usize| [m0[[i, 0]], m0[[i, 1]]];
    let cold = |i: usize| {
        solve_one(
            model,
            state,
            rays.origin,
            row3(&rays.d, i),
            row3(&rays.e1, i),
            row3(&rays.e2, i),
            mm0(i),
            sheet,
            iters,
            None,
        )
    };
    let mut solved: Vec<Option<Solved>> = vec![None; n];
    for s in [4i64, 2, 1] {
        let members: Vec<usize> = (0..n).filter(|&i| stride(px[i]) == s).collect();
        let done = &solved;
        let level: Vec<Solved> = members
            .par_iter()
            .map(|&i| {
                if s == 4 {
                    return cold(i);
                }
                let (r, c) = (px[i] / wi, px[i] % wi);
                let (mut count, mut with_jac) = (0.0, 0.0);
                let (mut dm, mut jac) = ([0.0f64; 2], [0.0f64; 4]);
                let (mut t_lo, mut t_hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for dr in [-s, 0, s] {
                    for dc in [-s, 0, s] {
                        let (rr, cc) = (r + dr, c + dc);
                        if (dr, dc) == (0, 0) || rr % (2 * s) != 0 || cc % (2 * s) != 0 {
                            continue;
                        }
                        let Some(j) = find(rr, cc) else { continue };
                        let Some(nb) = done[j] else { continue };
                        if !nb.ok || !nb.converged {
                            return cold(i);
                        }
                        let start = mm0(j);
                        dm[0] += nb.m[0] - start[0];
                        dm[1] += nb.m[1] - start[1];
                        // a ray that started on the ray never computed its Jacobian
                        if nb.jac != [0.0; 4] {
                            for (a, b) in jac.iter_mut().zip(nb.jac) {
                                *a += b;
                            }
                            with_jac += 1.0;
                        }
                        t_lo = t_lo.min(nb.t);
                        t_hi = t_hi.max(nb.t);
                        count += 1.0;
                    }
                }
                if count == 0.0 || t_hi - t_lo > WARM_T_SPREAD {
                    return cold(i);
                }
                let own = mm0(i);
                let start = [own[0] + dm[0] / count, own[1] + dm[1] / count];
                let warm = solve_one(
                    model,
                    state,
                    rays.origin,
                    row3(&rays.d, i),
                    row3(&rays.e1, i),
                    row3(&rays.e2, i),
                    start,
                    sheet,
                    WARM_ITERS.min(iters),
                    (with_jac > 0.0).then(|| jac.map(|v| v / with_jac)),
                );
                if warm.converged && warm.ok {
                    warm
                } else {
                    cold(i)
                }
            })
            .collect();
        for (&i, v) in members.iter().zip(level) {
            solved[i] = Some(v);
        }
    }
    let solved: Vec<Solved> = solved.into_iter().map(|s| s.expect("every ray is on a lattice")).collect();
    Ok(unpack(&solved))
}

/// Whether points (N, 3) are the nearest surface a camera sees: projected with OpenCV's
/// model through `camera` (K 9, dist 8, R 9, t 3, `x_cam = R x + t`), the depth image's
/// value at the nearest pixel (ties to even, as numpy's `rint`) is finite and at most
/// `tolerance` nearer than the point.
pub fn visible_from(
    camera: &[f64],
    depth: ArrayView2<'_, f32>,
    points: ArrayView2<'_, f64>,
    tolerance: f64,
) -> Result<Array1<bool>> {
    let cam = PackedCamera::new(camera, "camera")?;
    if points.ncols() != 3 {
        return Err(Error::invalid(
            "points",
            format!("expected shape (N, 3), got {:?}", points.shape()),
        ));
    }
    let out: Vec<bool> = (0..points.nrows())
        .into_par_iter()
        .map(|i| {
            cam.sees(
                &depth,
                [points[[i, 0]], points[[i, 1]], points[[i, 2]]],
                tolerance,
            )
        })
        .collect();
    Ok(Array1::from(out))
}

/// Triangles between adjacent valid (finite) pixels of a range image, numbered as the
/// valid pixels in row-major order: per 2x2 block (a b / c d) the triangles (a, c, b) and
/// (b, c, d), each kept if its depths span at most `max_jump`; all first triangles in
/// row-major block order, then all second ones (as `facesynth.rig.capture.grid_faces`).
pub fn grid_faces(depth: ArrayView2<'_, f32>, max_jump: f32) -> Array2<i32> {
    let (h, w) = depth.dim();
    if h < 2 || w < 2 {
        return Array2::zeros((0, 3));
    }
    let depth = depth.as_standard_layout();
    let z = depth.as_slice().expect("standard layout");
    // vertex numbers: the valid pixels in row-major order
    let counts: Vec<i64> = z
        .par_chunks(w)
        .map(|row| row.iter().filter(|v| v.is_finite()).count() as i64)
        .collect();
    let mut starts = vec![0i64; h];
    for r in 1..h {
        starts[r] = starts[r - 1] + counts[r - 1];
    }
    let mut index = vec![-1i64; h * w];
    index.par_chunks_mut(w).enumerate().for_each(|(r, out)| {
        let mut next = starts[r];
        for (o, v) in out.iter_mut().zip(&z[r * w..(r + 1) * w]) {
            if v.is_finite() {
                *o = next;
                next += 1;
            }
        }
    });
    let span_ok = |zs: [f32; 3]| {
        let hi = zs[0].max(zs[1]).max(zs[2]);
        let lo = zs[0].min(zs[1]).min(zs[2]);
        hi - lo <= max_jump
    };
    type Tris = Vec<[i32; 3]>;
    let rows: Vec<(Tris, Tris)> = (0..h - 1)
        .into_par_iter()
        .map(|y| {
            let (mut first, mut second) = (Vec::new(), Vec::new());
            for x in 0..w - 1 {
                let (ia, ib, ic, id) = (y * w + x, y * w + x + 1, (y + 1) * w + x, (y + 1) * w + x + 1);
                let (a, b, c, d) = (index[ia], index[ib], index[ic], index[id]);
                if a >= 0 && b >= 0 && c >= 0 && span_ok([z[ia], z[ic], z[ib]]) {
                    first.push([a as i32, c as i32, b as i32]);
                }
                if b >= 0 && c >= 0 && d >= 0 && span_ok([z[ib], z[ic], z[id]]) {
                    second.push([b as i32, c as i32, d as i32]);
                }
            }
            (first, second)
        })
        .collect();
    // every row's first triangles, then every row's second ones
    let flat: Vec<i32> = rows
        .iter()
        .flat_map(|r| r.0.iter())
        .chain(rows.iter().flat_map(|r| r.1.iter()))
        .flatten()
        .copied()
        .collect();
    let n = flat.len() / 3;
    Array2::from_shape_vec((n, 3), flat).expect("three indices per triangle")
}

/// A camera for the per-pixel kernels: K (9), dist (8), R (9), t (3), OpenCV's convention.
#[derive(Clone, Copy)]
struct PackedCamera<'a>(&'a [f64]);

impl PackedCamera<'_> {
    fn new<'c>(c: &'c [f64], name: &str) -> Result<PackedCamera<'c>> {
        if c.len() != 29 || c.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                name,
                format!("expected 29 finite numbers, got {}", c.len()),
            ));
        }
        Ok(PackedCamera(c))
    }

    fn r(&self) -> &[f64] {
        &self.0[17..26]
    }

    fn t(&self) -> &[f64] {
        &self.0[26..29]
    }

    /// The optical centre in the rig frame, -R^T t.
    fn centre(&self) -> [f64; 3] {
        let (r, t) = (self.r(), self.t());
        [
            -(r[0] * t[0] + r[3] * t[1] + r[6] * t[2]),
            -(r[1] * t[0] + r[4] * t[1] + r[7] * t[2]),
            -(r[2] * t[0] + r[5] * t[1] + r[8] * t[2]),
        ]
    }

    /// Camera-frame point -> rig frame: R^T (p - t).
    fn to_rig(self, p: [f64; 3]) -> [f64; 3] {
        let (r, t) = (self.r(), self.t());
        let q = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
        [
            r[0] * q[0] + r[3] * q[1] + r[6] * q[2],
            r[1] * q[0] + r[4] * q[1] + r[7] * q[2],
            r[2] * q[0] + r[5] * q[1] + r[8] * q[2],
        ]
    }

    /// Camera-frame direction -> rig frame: R^T v.
    fn dir_to_rig(&self, v: [f64; 3]) -> [f64; 3] {
        let r = self.r();
        [
            r[0] * v[0] + r[3] * v[1] + r[6] * v[2],
            r[1] * v[0] + r[4] * v[1] + r[7] * v[2],
            r[2] * v[0] + r[5] * v[1] + r[8] * v[2],
        ]
    }

    /// Whether rig point `p` is the nearest surface in `depth` (see [`visible_from`]).
    fn sees(&self, depth: &ArrayView2<'_, f32>, p: [f64; 3], tolerance: f64) -> bool {
        let (k, d, r, t) = (&self.0[..9], &self.0[9..17], self.r(), self.t());
        let xc = r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + t[0];
        let yc = r[3] * p[0] + r[4] * p[1] + r[5] * p[2] + t[1];
        let z = r[6] * p[0] + r[7] * p[1] + r[8] * p[2] + t[2];
        if z.is_nan() || z <= 1.0 {
            return false;
        }
        let (x, y) = (xc / z, yc / z);
        let r2 = x * x + y * y;
        let radial = (1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4])))
            / (1.0 + r2 * (d[5] + r2 * (d[6] + r2 * d[7])));
        let xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x);
        let yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y;
        let u = (k[0] * xd + k[1] * yd + k[2]).round_ties_even();
        let v = (k[4] * yd + k[5]).round_ties_even();
        let (h, w) = depth.dim();
        if !(u >= 0.0 && u < w as f64 && v >= 0.0 && v < h as f64) {
            return false;
        }
        let seen = depth[[v as usize, u as usize]] as f64;
        seen.is_finite() && z <= seen + tolerance
    }
}

/// Bilinear lookup of `texture` (H, W, C) at `uv` (N, 2) (`x / W`, `y / H` from the
/// top-left corner, texel centres at half-integers, clamped to the edge texels), as
/// `facesynth.rig.texture.sample` computes it in numpy, to the bit. Parallel over points.
pub fn sample_texture(
    texture: ndarray::ArrayView3<'_, f32>,
    uv: ArrayView2<'_, f64>,
) -> Result<Array2<f32>> {
    let (h, w, ch) = texture.dim();
    if h < 2 || w < 2 || ch == 0 {
        return Err(Error::invalid(
            "texture",
            format!("expected (H, W, C) with H, W >= 2, got {:?}", texture.dim()),
        ));
    }
    if uv.ncols() != 2 {
        return Err(Error::invalid(
            "uv",
            format!("expected shape (N, 2), got {:?}", uv.shape()),
        ));
    }
    let tex = standard(&texture);
    let t = tex.as_slice().expect("standard layout");
    let n = uv.nrows();
    let mut out = vec![0.0f32; n * ch];
    out.par_chunks_mut(ch).enumerate().for_each(|(i, o)| {
        let x = (uv[[i, 0]] * w as f64 - 0.5).clamp(0.0, w as f64 - 1.000001);
        let y = (uv[[i, 1]] * h as f64 - 0.5).clamp(0.0, h as f64 - 1.000001);
        // a NaN coordinate reads texel 0 with a NaN weight: NaN out
        let (ix, iy) = (x as usize, y as usize);
        let (tx, ty) = ((x - ix as f64) as f32, (y - iy as f64) as f32);
        let at = |r: usize, c: usize, k: usize| t[(r * w + c) * ch + k];
        for (k, v) in o.iter_mut().enumerate() {
            *v = (at(iy, ix, k) * (1.0 - tx) + at(iy, ix + 1, k) * tx) * (1.0 - ty)
                + (at(iy + 1, ix, k) * (1.0 - tx) + at(iy + 1, ix + 1, k) * tx) * ty;
        }
    });
    Array2::from_shape_vec((n, ch), out).map_err(|e| Error::invalid("uv", e.to_string()))
}

// ---------------------------------------------------------------------------- noise

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Counter-based random numbers: a pixel's draws are a function of (key, pixel index)
/// alone, so a frame's noise does not depend on the order or the threads pixels run in.
/// Seeded by SplitMix64 of the pair, stepped by wyrand.
#[derive(Clone, Copy, Debug)]
pub struct PixelRng(u64);

struct Ziggurat {
    k: [u32; 128],
    w: [f64; 128],
    f: [f64; 128],
}

/// Right edge of the base layer of the 128-layer ziggurat.
const ZIG_R: f64 = 3.442619855899;

fn ziggurat() -> &'static Ziggurat {
    static TABLES: std::sync::OnceLock<Ziggurat> = std::sync::OnceLock::new();
    TABLES.get_or_init(|| {
        // Marsaglia and Tsang (2000), "The ziggurat method for generating random variables".
        let m1 = 2147483648.0f64;
        let vn = 9.91256303526217e-3f64;
        let mut dn = ZIG_R;
        let mut tn = dn;
        let q = vn / (-0.5 * dn * dn).exp();
        let mut z = Ziggurat {
            k: [0; 128],
            w: [0.0; 128],
            f: [0.0; 128],
        };
        z.k[0] = ((dn / q) * m1) as u32;
        z.k[1] = 0;
        z.w[0] = q / m1;
        z.w[127] = dn / m1;
        z.f[0] = 1.0;
        z.f[127] = (-0.5 * dn * dn).exp();
        for i in (1..=126).rev() {
            dn = (-2.0 * (vn / dn + (-0.5 * dn * dn).exp()).ln()).sqrt();
            z.k[i + 1] = ((dn / tn) * m1) as u32;
            tn = dn;
            z.f[i] = (-0.5 * dn * dn).exp();
            z.w[i] = dn / m1;
        }
        z
    })
}

impl PixelRng {
    pub fn new(key: u64, index: u64) -> Self {
        Self(splitmix(key ^ splitmix(index)))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0xA076_1D64_78BD_642F);
        let t = u128::from(self.0).wrapping_mul(u128::from(self.0 ^ 0xE703_7ED1_A0B4_28DB));
        ((t >> 64) as u64) ^ (t as u64)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9007199254740992.0)
    }

    /// Standard normal, by the ziggurat (layer and value from independent bits).
    pub fn normal(&mut self) -> f64 {
        let z = ziggurat();
        loop {
            let u = self.next_u64();
            let i = (u & 127) as usize;
            let hz = (u >> 32) as u32 as i32;
            let x = f64::from(hz) * z.w[i];
            if hz.unsigned_abs() < z.k[i] {
                return x;
            }
            if i == 0 {
                // the tail beyond ZIG_R
                loop {
                    let a = -(1.0 - self.uniform()).ln() / ZIG_R;
                    let b = -(1.0 - self.uniform()).ln();
                    if b + b >= a * a {
                        return if hz > 0 { ZIG_R + a } else { -(ZIG_R + a) };
                    }
                }
            }
            if z.f[i] + self.uniform() * (z.f[i - 1] - z.f[i]) < (-0.5 * x * x).exp() {
                return x;
            }
        }
    }
}

/// A window of a keyed noise field over an (H, W) image: pixel (r, c) of the image gets
/// the first draw of `PixelRng::new(key, r * W + c)`, standard normal or uniform [0, 1);
/// the window is rows `r0..r1`, columns `c0..c1`. Parallel over rows.
pub fn noise_field(
    key: u64,
    shape: (usize, usize),
    window: (usize, usize, usize, usize),
    uniform: bool,
) -> Result<Array2<f32>> {
    let (h, w) = shape;
    let (r0, r1, c0, c1) = window;
    if r0 > r1 || c0 > c1 || r1 > h || c1 > w {
        return Err(Error::invalid(
            "window",
            format!("expected 0 <= r0 <= r1 <= {h} and 0 <= c0 <= c1 <= {w}, got {window:?}"),
        ));
    }
    let (wh, ww) = (r1 - r0, c1 - c0);
    let mut out = vec![0.0f32; wh * ww];
    if ww > 0 {
        out.par_chunks_mut(ww).enumerate().for_each(|(i, row)| {
            let base = ((r0 + i) * w + c0) as u64;
            for (j, v) in row.iter_mut().enumerate() {
                let mut rng = PixelRng::new(key, base + j as u64);
                *v = if uniform { rng.uniform() } else { rng.normal() } as f32;
            }
        });
    }
    Array2::from_shape_vec((wh, ww), out).map_err(|e| Error::invalid("window", e.to_string()))
}

fn standard<'a, T: Clone, D: ndarray::Dimension>(
    a: &'a ndarray::ArrayView<'a, T, D>,
) -> ndarray::CowArray<'a, T, D> {
    a.as_standard_layout()
}

// ---------------------------------------------------------------------------- stereo

/// Everything [`stereo_measure`] reads: the left IR camera's render and rays, the right
/// camera's and projector's z-buffers, the true surface's faces, the fields over a window
/// of the image holding every rendered pixel, the noise key and the unit's faults.
pub struct StereoInputs<'a> {
    pub left: &'a [f64],
    pub right: &'a [f64],
    pub projector: &'a [f64],
    pub depth: ArrayView2<'a, f32>,
    pub triangle: ArrayView2<'a, i32>,
    pub ray3: ndarray::ArrayView3<'a, f32>,
    pub right_depth: ArrayView2<'a, f32>,
    pub projector_depth: ArrayView2<'a, f32>,
    pub normals: ArrayView2<'a, f64>,
    pub face_albedo: ArrayView1<'a, f32>,
    /// Top-left (row, col) of the window the four fields below cover; every pixel with a
    /// triangle must lie inside it.
    pub window: (usize, usize),
    /// Depth of the surface closing over cavities (a grey opening of the depth), mm.
    pub lid: ArrayView2<'a, f32>,
    /// Depth range over each 3x3 neighbourhood, mm.
    pub local_range: ArrayView2<'a, f32>,
    /// Unit-variance correlated Gaussian fields: speckle dropout blobs (a dropout where
    /// above `blob_threshold`) and the block matcher's correlated depth noise.
    pub blobs: ArrayView2<'a, f32>,
    pub correlated: ArrayView2<'a, f32>,
    pub blob_threshold: f64,
    /// Rate of single-pixel speckle dropouts.
    pub pixel_dropout: f64,
    /// Key of the per-pixel draws (white depth noise, dropouts, outliers): see [`PixelRng`].
    pub key: u64,
    pub depth_noise: f64,
    pub outlier_rate: f64,
}

/// A unit's measured range image: per measured pixel (row-major) its rig-frame point,
/// confidence and (row, col); and the measured depth image (NaN where not measured).
pub struct StereoScan {
    pub vertices: Array2<f32>,
    pub confidence: Array1<f32>,
    pub pixel: Array2<i32>,
    pub measured: Array2<f32>,
}

/// The unit's active-stereo measurement (`facesynth.rig.capture.measure_unit`): visibility
/// from the right camera and the projector, speckle contrast from the projector's
/// irradiance, the IR albedo and cavities, the view angle, dropouts, depth noise along the
/// viewing ray growing at grazing angles, outliers 3-25 mm off either way and a confidence.
/// Parallel over rows; the same for any thread count.
pub fn stereo_measure(inp: &StereoInputs<'_>) -> Result<StereoScan> {
    let left = PackedCamera::new(inp.left, "left")?;
    let right = PackedCamera::new(inp.right, "right")?;
    let projector = PackedCamera::new(inp.projector, "projector")?;
    let (h, w) = inp.depth.dim();
    if inp.triangle.dim() != (h, w) {
        return Err(Error::invalid(
            "triangle",
            format!("expected shape ({h}, {w}) as depth, got {:?}", inp.triangle.dim()),
        ));
    }
    let (wr, wc) = inp.window;
    let (fh, fw) = inp.lid.dim();
    for (name, shape) in [
        ("local_range", inp.local_range.dim()),
        ("blobs", inp.blobs.dim()),
        ("correlated", inp.correlated.dim()),
    ] {
        if shape != (fh, fw) {
            return Err(Error::invalid(
                name,
                format!("expected shape ({fh}, {fw}) as lid, got {shape:?}"),
            ));
        }
    }
    if wr + fh > h || wc + fw > w {
        return Err(Error::invalid(
            "window",
            format!("a ({fh}, {fw}) window at {:?} leaves the ({h}, {w}) image", inp.window),
        ));
    }
    if inp.ray3.dim() != (h, w, 3) {
        return Err(Error::invalid(
            "ray3",
            format!("expected shape ({h}, {w}, 3), got {:?}", inp.ray3.dim()),
        ));
    }
    let faces = inp.normals.nrows();
    if inp.normals.ncols() != 3 || inp.face_albedo.len() != faces {
        return Err(Error::invalid(
            "normals",
            "expected (M, 3) normals and (M,) albedo",
        ));
    }
    let triangle = standard(&inp.triangle);
    let tri_s = triangle.as_slice().expect("standard layout");
    let bad = tri_s.par_chunks(w.max(1)).enumerate().any(|(r, row)| {
        row.iter().enumerate().any(|(c, &t)| {
            t >= faces as i32
                || (t >= 0 && (r < wr || r >= wr + fh || c < wc || c >= wc + fw))
        })
    });
    if bad {
        return Err(Error::invalid(
            "triangle",
            format!(
                "index out of range for {faces} faces, or a rendered pixel outside the ({fh}, {fw}) window at {:?}",
                inp.window
            ),
        ));
    }
    let depth = standard(&inp.depth);
    let depth_s = depth.as_slice().expect("standard layout");
    let ray3 = standard(&inp.ray3);
    let ray_s = ray3.as_slice().expect("standard layout");
    let fields = [&inp.lid, &inp.local_range, &inp.blobs, &inp.correlated].map(standard);
    let [lid, local_range, blobs, correlated] = [0, 1, 2, 3].map(|k| fields[k].as_slice().expect("standard layout"));
    let proj_centre = projector.centre();
    let sqrt_c = 0.75f64.sqrt();
    let sqrt_w = 0.25f64.sqrt();
    type Point = (usize, [f32; 3], f32, f32);
    let rows: Vec<Vec<Point>> = (0..h)
        .into_par_iter()
        .map(|r| {
            let mut out = Vec::new();
            if r < wr || r >= wr + fh {
                return out;
            }
            for c in wc..wc + fw {
                let tri = tri_s[r * w + c];
                if tri < 0 {
                    continue;
                }
                let fi = (r - wr) * fw + (c - wc);
                let z = depth_s[r * w + c] as f64;
                let ray = [
                    ray_s[3 * (r * w + c)] as f64,
                    ray_s[3 * (r * w + c) + 1] as f64,
                    ray_s[3 * (r * w + c) + 2] as f64,
                ];
                let p_cam = [ray[0] * z, ray[1] * z, ray[2] * z];
                let p = left.to_rig(p_cam);
                if !right.sees(&inp.right_depth, p, 2.5)
                    || !projector.sees(&inp.projector_depth, p, 4.0)
                {
                    continue;
                }
                let f = tri as usize;
                let n = [
                    inp.normals[[f, 0]],
                    inp.normals[[f, 1]],
                    inp.normals[[f, 2]],
                ];
                let ray_len = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
                let view = left.dir_to_rig([ray[0] / ray_len, ray[1] / ray_len, ray[2] / ray_len]);
                let cos_view = (n[0] * view[0] + n[1] * view[1] + n[2] * view[2]).abs();
                let to_proj = [
                    proj_centre[0] - p[0],
                    proj_centre[1] - p[1],
                    proj_centre[2] - p[2],
                ];
                let dist_proj =
                    (to_proj[0] * to_proj[0] + to_proj[1] * to_proj[1] + to_proj[2] * to_proj[2])
                        .sqrt();
                let cos_proj = ((n[0] * to_proj[0] + n[1] * to_proj[1] + n[2] * to_proj[2]).abs()
                    / dist_proj)
                    .clamp(0.0, 1.0);
                let cavity = (z - lid[fi] as f64).max(0.0);
                let irradiance = cos_proj * (700.0f64 / dist_proj).powi(2);
                let contrast = inp.face_albedo[f] as f64 * irradiance * (-cavity / 6.0).exp();
                let grazing = ((cos_view - 0.26) / 0.45).clamp(0.0, 1.0);
                let speckle = (contrast / 0.55).clamp(0.0, 1.0);
                let mut confidence = (grazing.powf(0.8) * speckle).clamp(0.0, 1.0);
                if !(confidence > 0.12
                    && cos_view > 0.34
                    && (blobs[fi] as f64) <= inp.blob_threshold
                    && local_range[fi] < 6.0)
                {
                    continue;
                }
                let mut rng = PixelRng::new(inp.key, (r * w + c) as u64);
                if rng.uniform() < inp.pixel_dropout {
                    continue;
                }
                let outlier = rng.uniform() < inp.outlier_rate;
                let offset = rng.uniform();
                let white = rng.normal();
                let sigma = inp.depth_noise
                    * (1.0 / cos_view.max(0.2).powf(0.75)).min(3.5)
                    * (1.0 + 0.5 * (1.0 - speckle));
                let mut noise = sigma * (sqrt_c * correlated[fi] as f64 + sqrt_w * white);
                if outlier {
                    noise += if offset < 0.5 {
                        -(3.0 + 44.0 * offset)
                    } else {
                        3.0 + 44.0 * (offset - 0.5)
                    };
                    confidence *= 0.6;
                }
                // along the viewing ray by `noise` mm: camera coordinates scale by 1 + noise / (z |ray|)
                let s = 1.0 + noise / (z * ray_len);
                let q = [p_cam[0] * s, p_cam[1] * s, p_cam[2] * s];
                let x = left.to_rig(q);
                out.push((
                    c,
                    [x[0] as f32, x[1] as f32, x[2] as f32],
                    q[2] as f32,
                    confidence as f32,
                ));
            }
            out
        })
        .collect();
    let total: usize = rows.iter().map(Vec::len).sum();
    let mut vertices = Vec::with_capacity(total * 3);
    let mut confidence = Vec::with_capacity(total);
    let mut pixel = Vec::with_capacity(total * 2);
    let mut measured = vec![f32::NAN; h * w];
    for (r, row) in rows.iter().enumerate() {
        for &(c, x, depth, conf) in row {
            vertices.extend_from_slice(&x);
            confidence.push(conf);
            pixel.extend_from_slice(&[r as i32, c as i32]);
            measured[r * w + c] = depth;
        }
    }
    let shape_err = |e: ndarray::ShapeError| Error::invalid("scan", e.to_string());
    let vertices = Array2::from_shape_vec((total, 3), vertices).map_err(shape_err)?;
    let confidence = Array1::from_vec(confidence);
    let pixel = Array2::from_shape_vec((total, 2), pixel).map_err(shape_err)?;
    let measured = Array2::from_shape_vec((h, w), measured).map_err(shape_err)?;
    Ok(StereoScan {
        vertices,
        confidence,
        pixel,
        measured,
    })
}

// ---------------------------------------------------------------------------- colour

/// What [`colour_image`] reads: a colour camera's render, its per-pixel response, offset,
/// noise levels and key, and the 16-bit-to-sRGB8 table.
pub struct ColourInputs<'a> {
    /// The albedo the renderer sampled, (H, W, 3), and the triangle seen, (H, W) (-1 none).
    pub albedo: ndarray::ArrayView3<'a, f32>,
    pub triangle: ArrayView2<'a, i32>,
    /// Unit viewing ray of every pixel in the rig frame, (H, W, 3).
    pub rays: ndarray::ArrayView3<'a, f32>,
    pub normals: ArrayView2<'a, f64>,
    /// gain x white balance x vignetting, (H, W, 3).
    pub response: ndarray::ArrayView3<'a, f32>,
    pub offset: [f32; 3],
    pub backdrop: [f32; 3],
    pub shot_noise: f32,
    pub read_noise: f32,
    /// Key of the sensor noise (three normal draws per pixel): see [`PixelRng`].
    pub key: u64,
    /// sRGB code of each linear value k / 65535, (65536,).
    pub lut: ArrayView1<'a, u8>,
}

/// A colour camera's 8-bit sRGB image (`facesynth.rig.capture.colour_image`): albedo under
/// uniform light with a mild fall-off at grazing view, the backdrop elsewhere; then
/// response, offset, shot and read noise and quantisation. Parallel over rows.
pub fn colour_image(inp: &ColourInputs<'_>) -> Result<ndarray::Array3<u8>> {
    let (h, w) = inp.triangle.dim();
    for (name, dim) in [
        ("albedo", inp.albedo.dim()),
        ("rays", inp.rays.dim()),
        ("response", inp.response.dim()),
    ] {
        if dim != (h, w, 3) {
            return Err(Error::invalid(
                name,
                format!("expected shape ({h}, {w}, 3), got {dim:?}"),
            ));
        }
    }
    if inp.lut.len() != 65536 {
        return Err(Error::invalid(
            "lut",
            format!("expected 65536 entries, got {}", inp.lut.len()),
        ));
    }
    let faces = inp.normals.nrows() as i32;
    let triangle = standard(&inp.triangle);
    let tri_s = triangle.as_slice().expect("standard layout");
    if inp.normals.ncols() != 3 || tri_s.par_iter().any(|&t| t >= faces) {
        return Err(Error::invalid(
            "triangle",
            format!("index out of range for {faces} faces"),
        ));
    }
    let views = [&inp.albedo, &inp.rays, &inp.response].map(standard);
    let [albedo, rays, response] = [0, 1, 2].map(|k| views[k].as_slice().expect("standard layout"));
    let lut = standard(&inp.lut);
    let lut = lut.as_slice().expect("standard layout");
    let read2 = inp.read_noise * inp.read_noise;
    let mut image = vec![0u8; h * w * 3];
    if w > 0 {
        image.par_chunks_mut(w * 3).enumerate().for_each(|(r, out)| {
            for c in 0..w {
                let p = r * w + c;
                let tri = tri_s[p];
                let radiance = if tri >= 0 {
                    let f = tri as usize;
                    let cos = (inp.normals[[f, 0]] * rays[3 * p] as f64
                        + inp.normals[[f, 1]] * rays[3 * p + 1] as f64
                        + inp.normals[[f, 2]] * rays[3 * p + 2] as f64)
                        .abs() as f32;
                    let shade = 0.9 + 0.1 * cos;
                    [albedo[3 * p] * shade, albedo[3 * p + 1] * shade, albedo[3 * p + 2] * shade]
                } else {
                    inp.backdrop
                };
                let mut rng = PixelRng::new(inp.key, p as u64);
                for k in 0..3 {
                    let signal = (radiance[k] * response[3 * p + k] + inp.offset[k]).max(0.0);
                    let sd = (inp.shot_noise * signal + read2).sqrt();
                    let noisy = signal + sd * rng.normal() as f32;
                    let index = (noisy * 65535.0 + 0.5).clamp(0.0, 65535.0) as usize;
                    out[3 * c + k] = lut[index];
                }
            }
        });
    }
    ndarray::Array3::from_shape_vec((h, w, 3), image)
        .map_err(|e| Error::invalid("image", e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    fn sphere_table() -> Array2<f64> {
        Array2::from_elem((8, 8), 100.0)
    }

    fn model(table: &Array2<f64>) -> SkinModel<'_> {
        let mut p = vec![0.0; MODEL_LEN];
        p[..3].copy_from_slice(&[1.0, 1.0, 1.0]);
        p[3..9].copy_from_slice(&[2.0, 1.5, -0.2, 0.6, -1.0, 1.0]);
        p[9..14].copy_from_slice(&[0.0, -0.3, 95.0, 100.0, 25.0]);
        p[14..18].copy_from_slice(&[0.3, 0.2, 95.0, 100.0]);
        p[18..22].copy_from_slice(&[-0.3, 0.2, 95.0, 100.0]);
        p[22] = 14.5;
        p[23..26].copy_from_slice(&[0.0, -10.0, -8.0]);
        p[26..28].copy_from_slice(&[0.15, 0.4]);
        p[28..34].copy_from_slice(&[31.0, 20.0, 70.0, -31.0, 20.0, 70.0]);
        p[34] = 12.0;
        p[35] = 5.5;
        p[36] = 3.6;
        SkinModel::from_packed(&p, table.view()).unwrap()
    }

    #[test]
    fn stereo_measure_of_a_flat_wall_without_noise_is_exact() {
        let (h, w) = (6usize, 8usize);
        let mut cam = vec![0.0; 29];
        cam[..9].copy_from_slice(&[100.0, 0.0, 3.5, 0.0, 100.0, 2.5, 0.0, 0.0, 1.0]);
        cam[17..26].copy_from_slice(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let depth = Array2::from_elem((h, w), 500.0f32);
        let triangle = Array2::from_elem((h, w), 0i32);
        let ray3 = ndarray::Array3::from_shape_fn((h, w, 3), |(r, c, k)| match k {
            0 => (c as f32 - 3.5) / 100.0,
            1 => (r as f32 - 2.5) / 100.0,
            _ => 1.0,
        });
        let normals = array![[0.0, 0.0, -1.0]];
        let albedo = array![0.85f32];
        let zeros = Array2::<f32>::zeros((h, w));
        let mut blobs = Array2::<f32>::zeros((h, w));
        blobs[[0, 0]] = 5.0;
        let inp = StereoInputs {
            left: &cam,
            right: &cam,
            projector: &cam,
            depth: depth.view(),
            triangle: triangle.view(),
            ray3: ray3.view(),
            right_depth: depth.view(),
            projector_depth: depth.view(),
            normals: normals.view(),
            face_albedo: albedo.view(),
            window: (0, 0),
            lid: depth.view(),
            local_range: zeros.view(),
            blobs: blobs.view(),
            correlated: zeros.view(),
            blob_threshold: 2.0,
            pixel_dropout: 0.0,
            key: 1,
            depth_noise: 0.0,
            outlier_rate: 0.0,
        };
        let scan = stereo_measure(&inp).unwrap();
        assert_eq!(scan.vertices.nrows(), h * w - 1);
        assert!(scan.measured[[0, 0]].is_nan());
        assert_eq!(scan.measured[[3, 4]], 500.0);
        assert_eq!(scan.pixel.row(0).to_vec(), vec![0, 1]);
        let v = scan.vertices.row(0);
        assert!(
            (v[0] - (1.0 - 3.5) * 5.0).abs() < 1e-4 && (v[2] - 500.0).abs() < 1e-4,
            "{v:?}"
        );
        assert!(scan.confidence.iter().all(|&c| c > 0.5 && c <= 1.0));
    }

    #[test]
    fn colour_image_without_noise_is_response_times_albedo() {
        let (h, w) = (2usize, 3usize);
        let albedo = ndarray::Array3::from_elem((h, w, 3), 0.5f32);
        let mut triangle = Array2::from_elem((h, w), 0i32);
        triangle[[1, 2]] = -1;
        let rays = ndarray::Array3::from_shape_fn(
            (h, w, 3),
            |(_, _, k)| if k == 2 { 1.0f32 } else { 0.0 },
        );
        let normals = array![[0.0, 0.0, -1.0]];
        let response = ndarray::Array3::from_elem((h, w, 3), 0.8f32);
        let lut = Array1::from_iter((0..65536u32).map(|k| (k >> 8) as u8));
        let inp = ColourInputs {
            albedo: albedo.view(),
            triangle: triangle.view(),
            rays: rays.view(),
            normals: normals.view(),
            response: response.view(),
            offset: [0.0; 3],
            backdrop: [0.1; 3],
            shot_noise: 0.0,
            read_noise: 0.0,
            key: 3,
            lut: lut.view(),
        };
        let img = colour_image(&inp).unwrap();
        assert_eq!(img[[0, 0, 1]], ((0.4f32 * 65535.0 + 0.5) as u32 >> 8) as u8);
        assert_eq!(
            img[[1, 2, 0]],
            ((0.08f32 * 65535.0 + 0.5) as u32 >> 8) as u8
        );
    }

    #[test]
    fn grid_faces_skip_holes_and_jumps() {
        let nan = f32::NAN;
        let d = array![[1.0f32, 1.0, 1.0], [1.0, nan, 1.0], [1.0, 1.0, 9.0]];
        let f = grid_faces(d.view(), 4.0);
        // valid pixels 0 1 2 / 3 _ 4 / 5 6 7: only (0, 3, 1) has all three corners valid
        // and within the jump; (4, 6, 7) spans 8.
        assert_eq!(
            f.outer_iter().map(|r| r.to_vec()).collect::<Vec<_>>(),
            vec![vec![0, 3, 1]]
        );
    }

    #[test]
    fn visible_from_compares_with_the_depth_image() {
        let mut cam = vec![0.0; 29];
        cam[..9].copy_from_slice(&[100.0, 0.0, 2.0, 0.0, 100.0, 2.0, 0.0, 0.0, 1.0]);
        cam[17..26].copy_from_slice(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let depth = Array2::from_elem((5, 5), 500.0f32);
        let pts = array![
            [0.0, 0.0, 500.0],
            [0.0, 0.0, 510.0],
            [0.0, 0.0, -5.0],
            [100.0, 0.0, 500.0]
        ];
        let v = visible_from(&cam, depth.view(), pts.view(), 2.5).unwrap();
        assert_eq!(v.to_vec(), vec![true, false, false, false]);
    }

    #[test]
    fn neutral_state_gives_the_table_radius() {
        let table = sphere_table();
        let m = model(&table);
        let st = SkinState::from_packed(&[0.0; STATE_LEN]).unwrap();
        let x = m.skin_point(0.4, 0.1, 0, &st);
        let r = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
        assert!((r - 100.0).abs() < 1e-9, "{r}");
    }

    #[test]
    fn jaw_moves_the_chin_not_the_forehead() {
        let table = sphere_table();
        let m = model(&table);
        let mut s = [0.0; STATE_LEN];
        s[0] = 10.0;
        let st = SkinState::from_packed(&s).unwrap();
        let rest = SkinState::from_packed(&[0.0; STATE_LEN]).unwrap();
        let chin = (
            m.skin_point(0.0, -0.6, 1, &st),
            m.skin_point(0.0, -0.6, 1, &rest),
        );
        assert!((chin.0[1] - chin.1[1]).abs() > 1.0);
        let brow = (
            m.skin_point(0.0, 0.6, 0, &st),
            m.skin_point(0.0, 0.6, 0, &rest),
        );
        assert_eq!(brow.0, brow.1);
    }

    #[test]
    fn solve_finds_the_material_on_the_ray() {
        let table = sphere_table();
        let m = model(&table);
        let mut s = [0.0; STATE_LEN];
        s[0] = 6.0;
        s[1] = 3.0;
        let st = SkinState::from_packed(&s).unwrap();
        // a ray through where the warp put the material point (0.05, -0.5)
        let x = m.skin_point(0.05, -0.5, 1, &st);
        let n = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
        let d = [x[0] / n, x[1] / n, x[2] / n];
        let up = [0.0, 1.0, 0.0];
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let e1 = cross(up, d);
        let k = (e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]).sqrt();
        let e1 = [e1[0] / k, e1[1] / k, e1[2] / k];
        let e2 = cross(d, e1);
        let (da, e1a, e2a) = (
            array![[d[0], d[1], d[2]]],
            array![[e1[0], e1[1], e1[2]]],
            array![[e2[0], e2[1], e2[2]]],
        );
        let rays = Rays {
            origin: [0.0; 3],
            d: da.view(),
            e1: e1a.view(),
            e2: e2a.view(),
        };
        let m0 = array![[0.05, -0.48]];
        let (t, mat, ok) = solve_skin(&m, &st, &rays, m0.view(), 1, 14).unwrap();
        assert!(ok[0]);
        assert!((t[0] - n).abs() < 1e-3, "{} vs {n}", t[0]);
        assert!(
            (mat[[0, 0]] - 0.05).abs() < 1e-6 && (mat[[0, 1]] + 0.5).abs() < 1e-6,
            "{mat:?}"
        );
    }

    #[test]
    fn stereo_measure_refuses_a_window_that_misses_rendered_pixels() {
        let (h, w) = (6usize, 8usize);
        let mut cam = vec![0.0; 29];
        cam[..9].copy_from_slice(&[100.0, 0.0, 3.5, 0.0, 100.0, 2.5, 0.0, 0.0, 1.0]);
        cam[17..26].copy_from_slice(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let depth = Array2::from_elem((h, w), 500.0f32);
        let triangle = Array2::from_elem((h, w), 0i32);
        let ray3 = ndarray::Array3::from_elem((h, w, 3), 1.0f32);
        let normals = array![[0.0, 0.0, -1.0]];
        let albedo = array![0.85f32];
        let small = Array2::<f32>::zeros((h - 1, w));
        let inp = StereoInputs {
            left: &cam,
            right: &cam,
            projector: &cam,
            depth: depth.view(),
            triangle: triangle.view(),
            ray3: ray3.view(),
            right_depth: depth.view(),
            projector_depth: depth.view(),
            normals: normals.view(),
            face_albedo: albedo.view(),
            window: (1, 0),
            lid: small.view(),
            local_range: small.view(),
            blobs: small.view(),
            correlated: small.view(),
            blob_threshold: 2.0,
            pixel_dropout: 0.0,
            key: 1,
            depth_noise: 0.4,
            outlier_rate: 0.0,
        };
        assert!(stereo_measure(&inp).is_err());
    }

    #[test]
    fn pixel_rng_normals_have_the_normal_moments_and_tails() {
        let n = 2_000_000usize;
        let (mut s1, mut s2, mut s4, mut beyond3, mut beyond4) = (0.0, 0.0, 0.0, 0usize, 0usize);
        for i in 0..n {
            let x = PixelRng::new(42, i as u64).normal();
            s1 += x;
            s2 += x * x;
            s4 += x * x * x * x;
            beyond3 += usize::from(x.abs() > 3.0);
            beyond4 += usize::from(x.abs() > ZIG_R + 0.5);
        }
        let nf = n as f64;
        assert!((s1 / nf).abs() < 0.003, "mean {}", s1 / nf);
        assert!((s2 / nf - 1.0).abs() < 0.004, "variance {}", s2 / nf);
        assert!((s4 / nf - 3.0).abs() < 0.03, "fourth moment {}", s4 / nf);
        // P(|x| > 3) = 0.0026998; P(|x| > 3.94) = 8.1e-5 (drawn by the tail branch)
        let p3 = beyond3 as f64 / nf;
        assert!((p3 - 0.0026998).abs() < 0.0002, "{p3}");
        let p4 = beyond4 as f64 / nf;
        assert!(p4 > 4e-5 && p4 < 1.3e-4, "{p4}");
    }

    #[test]
    fn pixel_rng_uniforms_are_uniform_and_keyed() {
        let n = 1_000_000usize;
        let mut bins = [0usize; 10];
        for i in 0..n {
            let u = PixelRng::new(7, i as u64).uniform();
            assert!((0.0..1.0).contains(&u));
            bins[(u * 10.0) as usize] += 1;
        }
        assert!(bins.iter().all(|&b| (b as f64 - 1e5).abs() < 1500.0), "{bins:?}");
        assert_ne!(PixelRng::new(7, 0).next_u64(), PixelRng::new(8, 0).next_u64());
        assert_eq!(PixelRng::new(7, 5).next_u64(), PixelRng::new(7, 5).next_u64());
        let field = noise_field(9, (4, 5), (1, 3, 2, 5), false).unwrap();
        assert_eq!(field[[1, 2]], PixelRng::new(9, 2 * 5 + 4).normal() as f32);
        assert!(noise_field(9, (4, 5), (1, 5, 0, 1), false).is_err());
    }

    #[test]
    fn lattice_solve_matches_the_cold_solve() {
        let table = sphere_table();
        let m = model(&table);
        let mut s = [0.0; STATE_LEN];
        s[0] = 8.0;
        s[1] = 4.0;
        s[4] = 0.5;
        let st = SkinState::from_packed(&s).unwrap();
        // rays from the centre over a 24 x 20 patch of the chin, their neutral hits as starts
        let (gh, gw) = (18usize, 20usize);
        let mut d = Vec::new();
        let mut m0 = Vec::new();
        let mut pixels = Vec::new();
        for r in 0..gh {
            for c in 0..gw {
                let (lon, lat) = (-0.2 + 0.02 * c as f64, -0.7 + 0.02 * r as f64);
                let x = m.skin_point(lon, lat, 1, &SkinState::from_packed(&[0.0; STATE_LEN]).unwrap());
                let k = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
                d.push([x[0] / k, x[1] / k, x[2] / k]);
                m0.push([lon, lat]);
                pixels.push((r * gw + c) as i64);
            }
        }
        let n = d.len();
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
        };
        let da = Array2::from_shape_fn((n, 3), |(i, k)| d[i][k]);
        let e1a = Array2::from_shape_fn((n, 3), |(i, k)| {
            let e = cross([0.0, 1.0, 0.0], d[i]);
            let l = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
            e[k] / l
        });
        let e2a = Array2::from_shape_fn((n, 3), |(i, k)| {
            cross(d[i], [e1a[[i, 0]], e1a[[i, 1]], e1a[[i, 2]]])[k]
        });
        let m0a = Array2::from_shape_fn((n, 2), |(i, k)| m0[i][k]);
        let rays = Rays {
            origin: [0.0; 3],
            d: da.view(),
            e1: e1a.view(),
            e2: e2a.view(),
        };
        let px = Array1::from(pixels);
        let (t0, mat0, ok0) = solve_skin(&m, &st, &rays, m0a.view(), 1, 14).unwrap();
        let (t1, mat1, ok1) =
            solve_skin_lattice(&m, &st, &rays, m0a.view(), 1, 14, px.view(), gw).unwrap();
        assert!(ok0.iter().filter(|&&o| o).count() > n * 9 / 10);
        assert_eq!(ok0, ok1);
        for i in 0..n {
            if ok0[i] {
                assert!((t0[i] - t1[i]).abs() < 1e-3, "{i}: {} vs {}", t0[i], t1[i]);
                assert!((mat0[[i, 0]] - mat1[[i, 0]]).abs() < 1e-5);
                assert!((mat0[[i, 1]] - mat1[[i, 1]]).abs() < 1e-5);
            }
        }
        let unsorted = Array1::from_iter((0..n as i64).rev());
        assert!(solve_skin_lattice(&m, &st, &rays, m0a.view(), 1, 14, unsorted.view(), gw).is_err());
    }
}
