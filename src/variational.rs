//! Variational refinement of a dense flow at one pyramid level (Brox et al. 2004; the
//! fixed-point scheme of DeepFlow and of DIS's refinement): robust (Charbonnier) data terms
//! of several channels, each linearised about the current field and re-warped at every outer
//! iteration, and a robust (total-variation-like) smoothness term whose diffusivity is lagged,
//! weakened across image edges. The increments are solved by red-black SOR, so the result does
//! not depend on the thread count.
//!
//! A channel is one image pair (p, q) with a weight: the grey texture, its x and y gradients
//! (gradient constancy), chroma, the displacement map's detail. A pixel contributes a channel's
//! term only where p and the warped q are both defined there.

use rayon::prelude::*;

/// One data channel: p, q (same size, NaN for no data) and its weight.
pub struct Channel<'a> {
    pub p: &'a [f32],
    pub q: &'a [f32],
    pub weight: f32,
    /// Per-pixel confidence in [0, 1] multiplying the weight (None: 1 everywhere).
    pub confidence: Option<&'a [f32]>,
    /// With Some(k), the Charbonnier weight is multiplied by the Lorentzian gate
    /// `s² / (s² + r²)`, s = k x the channel's median absolute residual at each outer
    /// iteration: pixels where this channel disagrees with the field are ignored rather
    /// than pulled by.
    pub redescending: Option<f32>,
}

/// Options of [`refine_level`].
#[derive(Clone, Debug)]
pub struct VarParams {
    /// Smoothness weight α.
    pub alpha: f32,
    /// Edge weakening of the smoothness: the link is `exp(-edge |∇g|)` for the guide g.
    pub edge: f32,
    /// Outer (warping) iterations.
    pub outer: usize,
    /// Inner (lagged robust weights) iterations per outer iteration.
    pub inner: usize,
    /// Red-black SOR sweeps per inner iteration.
    pub sweeps: usize,
    /// SOR relaxation factor in (0, 2).
    pub omega: f32,
    /// Charbonnier ε of the data terms (channel units).
    pub eps_data: f32,
    /// Charbonnier ε of the smoothness (pixels per pixel).
    pub eps_smooth: f32,
    /// Side of the median filter applied to the field after each outer iteration (0: none).
    pub median: usize,
}

impl Default for VarParams {
    fn default() -> Self {
        VarParams { alpha: 0.05, edge: 5.0, outer: 8, inner: 2, sweeps: 8, omega: 1.7, eps_data: 1e-3, eps_smooth: 1e-3, median: 3 }
    }
}

/// Central differences with one-sided differences at the border; 0 where a neighbour is NaN.
pub fn grad(img: &[f32], w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
    let mut gx = vec![0f32; w * h];
    let mut gy = vec![0f32; w * h];
    let finite = |d: f32| if d.is_finite() { d } else { 0.0 };
    gx.par_chunks_mut(w).zip(gy.par_chunks_mut(w)).enumerate().for_each(|(y, (rx, ry))| {
        let row = &img[y * w..(y + 1) * w];
        // Halving is exact, so 0.5 (b - a) is (b - a) / 2.
        for x in 1..w.saturating_sub(1) {
            rx[x] = finite(0.5 * (row[x + 1] - row[x - 1]));
        }
        if w >= 2 {
            rx[0] = finite(row[1] - row[0]);
            rx[w - 1] = finite(row[w - 1] - row[w - 2]);
        }
        let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let (above, below) = (&img[y0 * w..][..w], &img[y1 * w..][..w]);
        let scale = if y1 - y0 == 2 { 0.5 } else { 1.0 };
        if y1 > y0 {
            for x in 0..w {
                ry[x] = finite(scale * (below[x] - above[x]));
            }
        }
    });
    (gx, gy)
}

/// Bilinear footprint of one sample position: its four pixel indices and weights, shared by
/// every channel sampled there.
#[derive(Clone, Copy)]
struct Footprint {
    i00: usize,
    i01: usize,
    i10: usize,
    i11: usize,
    ax: f32,
    ay: f32,
}

/// The footprint of a bilinear sample with replicated borders; None outside the image by more
/// than half a pixel.
#[inline]
fn footprint(w: usize, h: usize, x: f32, y: f32) -> Option<Footprint> {
    if !(x > -0.5 && y > -0.5 && x < w as f32 - 0.5 && y < h as f32 - 0.5) {
        return None;
    }
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    // Non-negative after the clamp, so truncation is the floor.
    let (x0, y0) = (x as usize, y as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    Some(Footprint {
        i00: y0 * w + x0,
        i01: y0 * w + x1,
        i10: y1 * w + x0,
        i11: y1 * w + x1,
        ax: x - x0 as f32,
        ay: y - y0 as f32,
    })
}

/// The bilinear sample of `img` over footprint `f` (NaN if a used neighbour is).
#[inline]
fn at(img: &[f32], f: &Footprint) -> f32 {
    (1.0 - f.ay) * ((1.0 - f.ax) * img[f.i00] + f.ax * img[f.i01])
        + f.ay * ((1.0 - f.ax) * img[f.i10] + f.ax * img[f.i11])
}

/// Values per pixel and channel of the linearised data terms: Ix, Iy, Iz and the channel's
/// weight times its confidence there; all four are 0 where the channel is undefined.
const LIN: usize = 4;

/// A channel's gradients: of p (px, py) and of q (qx, qy).
struct Grads {
    px: Vec<f32>,
    py: Vec<f32>,
    qx: Vec<f32>,
    qy: Vec<f32>,
}

/// Linearises every channel about the field (u, v) into `out`, row by row: row y holds, for
/// each channel k and each of the [`LIN`] values j, a run of w values at `(k LIN + j) w`.
/// Each pixel's sample position and bilinear footprint are computed once for all channels.
#[allow(clippy::too_many_arguments)]
fn linearise(channels: &[Channel], grads: &[Grads], u: &[f32], v: &[f32], w: usize, h: usize, out: &mut [f32]) {
    let nch = channels.len();
    out.par_chunks_mut(w * nch * LIN).enumerate().for_each_init(
        || Vec::with_capacity(w),
        |feet: &mut Vec<Option<Footprint>>, (y, row)| {
            feet.clear();
            feet.extend((0..w).map(|x| footprint(w, h, x as f32 + u[y * w + x], y as f32 + v[y * w + x])));
            for (k, (c, g)) in channels.iter().zip(grads).enumerate() {
                let (rx, rest) = row[k * LIN * w..(k + 1) * LIN * w].split_at_mut(w);
                let (ry, rest) = rest.split_at_mut(w);
                let (rz, rw) = rest.split_at_mut(w);
                let p = &c.p[y * w..][..w];
                let (px, py) = (&g.px[y * w..][..w], &g.py[y * w..][..w]);
                let conf = c.confidence.map(|cf| &cf[y * w..][..w]);
                for x in 0..w {
                    let mut cell = [0f32; LIN];
                    if let (Some(f), true) = (&feet[x], p[x].is_finite()) {
                        let (q, gx, gy) = (at(c.q, f), at(&g.qx, f), at(&g.qy, f));
                        if q.is_finite() && gx.is_finite() && gy.is_finite() {
                            cell = [0.5 * (gx + px[x]), 0.5 * (gy + py[x]), q - p[x], conf.map_or(1.0, |cf| cf[x]) * c.weight];
                        }
                    }
                    (rx[x], ry[x], rz[x], rw[x]) = (cell[0], cell[1], cell[2], cell[3]);
                }
            }
        },
    );
}

/// The Lorentzian scale of channel `k` (k_s x its median absolute nonzero residual), from
/// the linearised terms.
fn redescending_scale(lin: &[f32], w: usize, nch: usize, k: usize, ks: f32) -> f32 {
    // Exact zeros (flat data, or no data) would make the scale vanish; they carry no information.
    let mut r: Vec<f32> = lin
        .chunks_exact(w * nch * LIN)
        .flat_map(|row| &row[(k * LIN + 2) * w..][..w])
        .filter(|z| **z != 0.0)
        .map(|z| z.abs())
        .collect();
    if r.is_empty() {
        return 1.0;
    }
    let mid = r.len() / 2;
    let (_, m, _) = r.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    (ks * *m).max(1e-6)
}

/// The robust data weights at the increment (du, dv): per pixel the 2 x 2 system
/// (a11, a12, a22) and right-hand side (b1, b2) of the linearised terms.
#[allow(clippy::too_many_arguments)]
fn data_weights(
    lin: &[f32],
    scales: &[Option<f32>],
    du: &[f32],
    dv: &[f32],
    w: usize,
    eps_d2: f32,
    a: &mut [Vec<f32>; 5],
) {
    let nch = scales.len();
    let [a11, a12, a22, b1, b2] = a;
    a11.par_chunks_mut(w)
        .zip(a12.par_chunks_mut(w))
        .zip(a22.par_chunks_mut(w))
        .zip(b1.par_chunks_mut(w).zip(b2.par_chunks_mut(w)))
        .zip(lin.par_chunks(w * nch * LIN))
        .enumerate()
        .for_each(|(y, ((((r11, r12), r22), (rb1, rb2)), lrow))| {
            let (du, dv) = (&du[y * w..][..w], &dv[y * w..][..w]);
            for r in [&mut *r11, &mut *r12, &mut *r22, &mut *rb1, &mut *rb2] {
                r.fill(0.0);
            }
            for (k, scale) in scales.iter().enumerate() {
                let run = |j: usize| &lrow[(k * LIN + j) * w..][..w];
                let (ix, iy, iz, wt) = (run(0), run(1), run(2), run(3));
                // The same loop twice, so that each vectorises without a branch.
                macro_rules! accumulate {
                    ($gate:expr) => {
                        for x in 0..w {
                            let (gx, gy, z) = (ix[x], iy[x], iz[x]);
                            let r = z + gx * du[x] + gy * dv[x];
                            let psi = wt[x] * $gate(r);
                            r11[x] += psi * gx * gx;
                            r12[x] += psi * gx * gy;
                            r22[x] += psi * gy * gy;
                            rb1[x] += psi * gx * z;
                            rb2[x] += psi * gy * z;
                        }
                    };
                }
                match *scale {
                    None => accumulate!(|r: f32| 0.5 / (r * r + eps_d2).sqrt()),
                    Some(s) => accumulate!(|r: f32| 0.5 / (r * r + eps_d2).sqrt() * (s * s / (s * s + r * r))),
                }
            }
        });
}

/// Refines the flow (u, v) (w x h each) in place over the channels, with the smoothness
/// weakened across the edges of `guide` (a w x h image, or None).
pub fn refine_level(channels: &[Channel], guide: Option<&[f32]>, u: &mut [f32], v: &mut [f32], w: usize, h: usize, prm: &VarParams) {
    let n = w * h;
    if n == 0 || channels.is_empty() || w < 2 || h < 2 {
        return;
    }
    let nch = channels.len();
    let grads: Vec<Grads> = channels
        .iter()
        .map(|c| {
            let (px, py) = grad(c.p, w, h);
            let (qx, qy) = grad(c.q, w, h);
            Grads { px, py, qx, qy }
        })
        .collect();
    // Per-pixel smoothness strength α exp(-edge |∇g|).
    let strength: Vec<f32> = match guide {
        Some(g) => {
            let (gx, gy) = grad(g, w, h);
            gx.iter().zip(&gy).map(|(a, b)| prm.alpha * (-prm.edge * a.hypot(*b)).exp()).collect()
        }
        None => vec![prm.alpha; n],
    };
    let eps_d2 = prm.eps_data * prm.eps_data;
    let eps_s2 = prm.eps_smooth * prm.eps_smooth;
    let checker = Checker::new(w, h);
    let mut lin = vec![0f32; n * nch * LIN];
    let mut du = vec![0f32; n];
    let mut dv = vec![0f32; n];
    // a11, a12, a22, b1, b2.
    let mut system: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0f32; n]);
    // Link weights to the right neighbour and to the one below.
    let mut wr = vec![0f32; n];
    let mut wd = vec![0f32; n];
    let mut diff = vec![0f32; n];
    let mut scratch = vec![0f32; n];
    let mut coef = [vec![0f32; checker.coef_len()], vec![0f32; checker.coef_len()]];
    // The increments split by colour, with a zero border (see `Checker`).
    let mut dus = [vec![0f32; checker.padded_len()], vec![0f32; checker.padded_len()]];
    let mut dvs = [vec![0f32; checker.padded_len()], vec![0f32; checker.padded_len()]];
    for _ in 0..prm.outer {
        linearise(channels, &grads, u, v, w, h, &mut lin);
        let scales: Vec<Option<f32>> = channels
            .iter()
            .enumerate()
            .map(|(k, c)| c.redescending.map(|ks| redescending_scale(&lin, w, nch, k, ks)))
            .collect();
        du.fill(0.0);
        dv.fill(0.0);
        for _ in 0..prm.inner {
            data_weights(&lin, &scales, &du, &dv, w, eps_d2, &mut system);
            // Lagged smoothness diffusivity of u + du, v + dv (forward differences).
            diff.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
                for (x, o) in row.iter_mut().enumerate() {
                    let i = y * w + x;
                    let (uc, vc) = (u[i] + du[i], v[i] + dv[i]);
                    let (ux, vx) = if x + 1 < w { (u[i + 1] + du[i + 1] - uc, v[i + 1] + dv[i + 1] - vc) } else { (0.0, 0.0) };
                    let (uy, vy) = if y + 1 < h { (u[i + w] + du[i + w] - uc, v[i + w] + dv[i + w] - vc) } else { (0.0, 0.0) };
                    *o = 0.5 / (ux * ux + uy * uy + vx * vx + vy * vy + eps_s2).sqrt();
                }
            });
            wr.par_chunks_mut(w).zip(wd.par_chunks_mut(w)).enumerate().for_each(|(y, (rr, rd))| {
                for x in 0..w {
                    let i = y * w + x;
                    rr[x] = if x + 1 < w { 0.25 * (strength[i] + strength[i + 1]) * (diff[i] + diff[i + 1]) } else { 0.0 };
                    rd[x] = if y + 1 < h { 0.25 * (strength[i] + strength[i + w]) * (diff[i] + diff[i + w]) } else { 0.0 };
                }
            });
            for (c, out) in coef.iter_mut().enumerate() {
                prepare(&checker, u, v, &system, &wr, &wd, c, out);
            }
            for c in 0..2 {
                checker.split_padded(&du, c, &mut dus[c]);
                checker.split_padded(&dv, c, &mut dvs[c]);
            }
            for _ in 0..prm.sweeps {
                for (c, cf) in coef.iter().enumerate() {
                    let (mine_u, other_u) = pick(&mut dus, c);
                    let (mine_v, other_v) = pick(&mut dvs, c);
                    sor_colour(&checker, mine_u, mine_v, other_u, other_v, cf, c, prm.omega);
                }
            }
            for c in 0..2 {
                checker.merge_padded(&dus[c], c, &mut du);
                checker.merge_padded(&dvs[c], c, &mut dv);
            }
        }
        u.iter_mut().zip(&du).for_each(|(a, d)| *a += d);
        v.iter_mut().zip(&dv).for_each(|(a, d)| *a += d);
        if prm.median > 1 {
            median_filter(u, w, h, prm.median / 2, &mut scratch);
            median_filter(v, w, h, prm.median / 2, &mut scratch);
        }
    }
}

/// Colour `c` of a pair mutably and the other colour shared.
fn pick(pair: &mut [Vec<f32>; 2], c: usize) -> (&mut [f32], &[f32]) {
    let (a, b) = pair.split_at_mut(1);
    if c == 0 {
        (&mut a[0], &b[0])
    } else {
        (&mut b[0], &a[0])
    }
}

/// Median of the (2r + 1)² neighbourhood (clipped at the border), in place; `scratch` is a
/// buffer of the same size.
fn median_filter(a: &mut [f32], w: usize, h: usize, r: usize, scratch: &mut [f32]) {
    scratch.copy_from_slice(a);
    let src = &*scratch;
    a.par_chunks_mut(w).enumerate().for_each_init(
        || Vec::with_capacity((2 * r + 1) * (2 * r + 1)),
        |buf, (y, row)| {
            let general = |buf: &mut Vec<f32>, x: usize| -> f32 {
                buf.clear();
                for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                    buf.extend_from_slice(&src[yy * w + x.saturating_sub(r)..yy * w + (x + r + 1).min(w)]);
                }
                let mid = buf.len() / 2;
                let (_, m, _) = buf.select_nth_unstable_by(mid, |p, q| p.total_cmp(q));
                *m
            };
            if r == 1 && y >= 1 && y + 1 < h && w >= 3 {
                let (t, m, b) = (&src[(y - 1) * w..][..w], &src[y * w..][..w], &src[(y + 1) * w..][..w]);
                for x in 1..w - 1 {
                    row[x] = median9([t[x - 1], t[x], t[x + 1], m[x - 1], m[x], m[x + 1], b[x - 1], b[x], b[x + 1]]);
                }
                row[0] = general(buf, 0);
                row[w - 1] = general(buf, w - 1);
            } else {
                for (x, o) in row.iter_mut().enumerate() {
                    *o = general(buf, x);
                }
            }
        },
    );
}

/// The median of nine finite values by a 19-exchange network (Paeth; Devillard's opt_med9).
#[inline]
fn median9(mut p: [f32; 9]) -> f32 {
    let mut s = |a: usize, b: usize| {
        let (x, y) = (p[a], p[b]);
        let lt = x < y;
        p[a] = if lt { x } else { y };
        p[b] = if lt { y } else { x };
    };
    s(1, 2);
    s(4, 5);
    s(7, 8);
    s(0, 1);
    s(3, 4);
    s(6, 7);
    s(1, 2);
    s(4, 5);
    s(7, 8);
    s(0, 3);
    s(5, 8);
    s(4, 7);
    s(3, 6);
    s(1, 4);
    s(2, 5);
    s(4, 7);
    s(4, 2);
    s(6, 4);
    s(4, 2);
    p[4]
}

/// The red-black (checkerboard) split of a w x h grid for SOR. Colour c holds the pixels with
/// (x + y) % 2 == c; in row y they sit at x = 2k + s, s = (y + c) % 2, k = 0, 1, ... Then a
/// pixel's neighbours, all of the other colour, are in that colour's row y at k + s - 1 (left)
/// and k + s (right), and in its rows y - 1 and y + 1 at k: contiguous runs, so a half sweep
/// reads and writes whole rows. The increments are stored with a one-cell zero border
/// (`padded`, row y at (y + 1) * stride + 1), the coefficients without (row y at y * half).
struct Checker {
    w: usize,
    h: usize,
    /// Cells per row and colour (without the border): ceil(w / 2).
    half: usize,
    /// Row stride of the padded layout: half + 2.
    stride: usize,
}

impl Checker {
    fn new(w: usize, h: usize) -> Self {
        let half = w.div_ceil(2);
        Checker { w, h, half, stride: half + 2 }
    }

    fn padded_len(&self) -> usize {
        (self.h + 2) * self.stride
    }

    /// (s, cells) of colour c in row y.
    #[inline]
    fn row(&self, y: usize, c: usize) -> (usize, usize) {
        let s = (y + c) % 2;
        (s, (self.w + 1 - s) / 2)
    }

    /// Length of one colour's coefficients: per row, [`COEFS`] runs of `half` values.
    fn coef_len(&self) -> usize {
        self.h * COEFS * self.half
    }

    fn split_padded(&self, a: &[f32], c: usize, out: &mut [f32]) {
        out[self.stride..(self.h + 1) * self.stride].par_chunks_mut(self.stride).enumerate().for_each(|(y, row)| {
            let (s, n) = self.row(y, c);
            let src = &a[y * self.w..(y + 1) * self.w];
            for (k, o) in row[1..=n].iter_mut().enumerate() {
                *o = src[2 * k + s];
            }
        });
    }

    fn merge_padded(&self, src: &[f32], c: usize, a: &mut [f32]) {
        a.par_chunks_mut(self.w).enumerate().for_each(|(y, row)| {
            let (s, n) = self.row(y, c);
            let cells = &src[(y + 1) * self.stride + 1..][..n];
            for (k, v) in cells.iter().enumerate() {
                row[2 * k + s] = *v;
            }
        });
    }
}

/// The parts of one colour's SOR update that stay fixed during the sweeps of one inner
/// iteration, per row of the [`Checker`] layout, in runs of `half` values: the link weights
/// to the left, right, upper and lower neighbours (0 past the border), the inverse diagonals
/// of u and v, the right-hand sides without the increments' links, and the coupling a12.
const COEFS: usize = 9;

#[allow(clippy::too_many_arguments)]
fn prepare(ck: &Checker, u: &[f32], v: &[f32], system: &[Vec<f32>; 5], wr: &[f32], wd: &[f32], c: usize, out: &mut [f32]) {
    let (w, h, half) = (ck.w, ck.h, ck.half);
    let [a11, a12, a22, b1, b2] = system;
    out.par_chunks_mut(COEFS * half).enumerate().for_each(|(y, row)| {
        let (s, n) = ck.row(y, c);
        for k in 0..n {
            let x = 2 * k + s;
            let i = y * w + x;
            let (mut sw, mut su, mut sv) = (0f32, 0f32, 0f32);
            let mut link = |j: usize, wt: f32| {
                sw += wt;
                su += wt * (u[j] - u[i]);
                sv += wt * (v[j] - v[i]);
            };
            if x > 0 {
                link(i - 1, wr[i - 1]);
            }
            if x + 1 < w {
                link(i + 1, wr[i]);
            }
            if y > 0 {
                link(i - w, wd[i - w]);
            }
            if y + 1 < h {
                link(i + w, wd[i]);
            }
            let (d1, d2) = (a11[i] + sw, a22[i] + sw);
            let values = [
                if x > 0 { wr[i - 1] } else { 0.0 },
                if x + 1 < w { wr[i] } else { 0.0 },
                if y > 0 { wd[i - w] } else { 0.0 },
                if y + 1 < h { wd[i] } else { 0.0 },
                if d1 > 0.0 { 1.0 / d1 } else { 0.0 },
                if d2 > 0.0 { 1.0 / d2 } else { 0.0 },
                su - b1[i],
                sv - b2[i],
                a12[i],
            ];
            for (f, value) in values.into_iter().enumerate() {
                row[f * half + k] = value;
            }
        }
    });
}

/// One half sweep of red-black SOR: updates colour c's increments (`du`, `dv`, padded
/// [`Checker`] layout) from the other colour's, which it does not change, so rows update in
/// parallel and the result does not depend on the thread count.
#[allow(clippy::too_many_arguments)]
fn sor_colour(ck: &Checker, du: &mut [f32], dv: &mut [f32], ou: &[f32], ov: &[f32], coef: &[f32], c: usize, omega: f32) {
    let (st, half, h) = (ck.stride, ck.half, ck.h);
    let (du, dv) = (&mut du[st..(h + 1) * st], &mut dv[st..(h + 1) * st]);
    du.par_chunks_mut(st).zip(dv.par_chunks_mut(st)).zip(coef.par_chunks(COEFS * half)).enumerate().for_each(
        |(y, ((ru, rv), cf))| {
            let (s, n) = ck.row(y, c);
            let mid = (y + 1) * st;
            let (ul, ur, uu, ud) = (&ou[mid + s..][..n], &ou[mid + s + 1..][..n], &ou[y * st + 1..][..n], &ou[(y + 2) * st + 1..][..n]);
            let (vl, vr, vu, vd) = (&ov[mid + s..][..n], &ov[mid + s + 1..][..n], &ov[y * st + 1..][..n], &ov[(y + 2) * st + 1..][..n]);
            let run = |f: usize| &cf[f * half..][..n];
            let (l, r, t, b) = (run(0), run(1), run(2), run(3));
            let (inv1, inv2, c1, c2, a12) = (run(4), run(5), run(6), run(7), run(8));
            let (ru, rv) = (&mut ru[1..=n], &mut rv[1..=n]);
            for k in 0..n {
                let su = l[k] * ul[k] + r[k] * ur[k] + t[k] * uu[k] + b[k] * ud[k];
                let sv = l[k] * vl[k] + r[k] * vr[k] + t[k] * vu[k] + b[k] * vd[k];
                let (cu, cv) = (ru[k], rv[k]);
                let nu = cu + omega * ((c1[k] + su - a12[k] * cv) * inv1[k] - cu);
                let nv = cv + omega * ((c2[k] + sv - a12[k] * nu) * inv2[k] - cv);
                ru[k] = nu;
                rv[k] = nv;
            }
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(w: usize, h: usize, sx: f32, sy: f32) -> Vec<f32> {
        let mut out = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f32 - sx, y as f32 - sy);
                out[y * w + x] = 0.5 + 0.2 * (0.3 * xf).sin() * (0.25 * yf).cos() + 0.1 * (0.13 * xf + 0.21 * yf).sin();
            }
        }
        out
    }

    #[test]
    fn small_translation_is_recovered() {
        let (w, h) = (64, 48);
        let p = pattern(w, h, 0.0, 0.0);
        let q = pattern(w, h, 0.7, -0.4);
        let ch = [Channel { p: &p, q: &q, weight: 1.0, confidence: None, redescending: None }];
        let mut u = vec![0f32; w * h];
        let mut v = vec![0f32; w * h];
        let prm = VarParams { alpha: 0.05, outer: 6, sweeps: 20, ..VarParams::default() };
        refine_level(&ch, None, &mut u, &mut v, w, h, &prm);
        let i = 24 * w + 32;
        assert!((u[i] - 0.7).abs() < 0.02 && (v[i] + 0.4).abs() < 0.02, "{} {}", u[i], v[i]);
    }

    #[test]
    fn median9_is_the_fifth_smallest() {
        let mut state = 12345u32;
        for _ in 0..2000 {
            let mut p = [0f32; 9];
            for v in p.iter_mut() {
                state = state.wrapping_mul(1664525).wrapping_add(1013904223);
                // Few distinct values, so ties are common.
                *v = (state >> 28) as f32 - 7.0;
            }
            let mut sorted = p;
            sorted.sort_by(f32::total_cmp);
            assert_eq!(median9(p), sorted[4], "{p:?}");
        }
    }

    #[test]
    fn checker_split_and_merge_round_trip() {
        for (w, h) in [(5, 4), (6, 3), (1, 3), (7, 7)] {
            let a: Vec<f32> = (0..w * h).map(|i| i as f32 + 1.0).collect();
            let ck = Checker::new(w, h);
            let mut back = vec![0f32; w * h];
            for c in 0..2 {
                let mut padded = vec![0f32; ck.padded_len()];
                ck.split_padded(&a, c, &mut padded);
                ck.merge_padded(&padded, c, &mut back);
                for y in 0..h {
                    let (s, n) = ck.row(y, c);
                    for k in 0..n {
                        assert_eq!((2 * k + s + y) % 2, c);
                        assert_eq!(padded[(y + 1) * ck.stride + k + 1], a[y * w + 2 * k + s]);
                    }
                }
            }
            assert_eq!(back, a);
        }
    }
}
