//! The ellipsoid of the displacement mapping (paper §2.2) and its equi-angular ray grid.
//!
//! Conventions (DESIGN.md): local axes v1 ear to ear (+x to the face's left), v2 up, v3 out
//! of the face. A pixel's ray passes through the ellipsoid point of parametric longitude
//! `lon` and latitude `lat`,
//!
//! ```text
//! p(lon, lat) = c + R (a cos(lat) sin(lon), b sin(lat), c3 cos(lat) cos(lon))
//! ```
//!
//! with R's columns v1, v2, v3; the unit ray is `v = (p - c) / |p - c|`. Columns run left to
//! right in longitude (as seen from in front of the face: from the face's right, -x, to its
//! left, +x), rows top to bottom in latitude. Pixel centres sit at half-integer positions:
//! column `x` has `lon = lon_min + (x + 0.5) (lon_max - lon_min) / W`.

use ndarray::{Array3, Axis};
use rayon::prelude::*;

use crate::error::{require_finite, Error, Result};

/// An ellipsoid: centre, orthonormal right-handed axes (rows of `axes`: v1, v2, v3) and
/// radii along them, in millimetres. 9 degrees of freedom: 3 position, 3 orientation, 3 radii.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ellipsoid {
    pub centre: [f64; 3],
    pub axes: [[f64; 3]; 3],
    pub radii: [f64; 3],
}

/// The angular extent of a map, in radians: longitude across the columns, latitude down the
/// rows (`lat_max` is the top row).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Extent {
    pub lon_min: f64,
    pub lon_max: f64,
    pub lat_min: f64,
    pub lat_max: f64,
}

/// A map's sampling: its extent and its size in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub extent: Extent,
    pub height: usize,
    pub width: usize,
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

impl Ellipsoid {
    /// Builds an ellipsoid, checking that everything is finite, the radii positive and the
    /// axes orthonormal and right-handed (to 1e-6).
    pub fn new(centre: [f64; 3], axes: [[f64; 3]; 3], radii: [f64; 3]) -> Result<Self> {
        require_finite("centre", centre.iter())?;
        require_finite("axes", axes.iter().flatten())?;
        require_finite("radii", radii.iter())?;
        if radii.iter().any(|&r| r <= 0.0) {
            return Err(Error::invalid("radii", format!("must all be > 0, got {radii:?}")));
        }
        for i in 0..3 {
            for j in 0..3 {
                let expected = if i == j { 1.0 } else { 0.0 };
                if (dot(axes[i], axes[j]) - expected).abs() > 1e-6 {
                    return Err(Error::invalid(
                        "axes",
                        "rows must be orthonormal (v1, v2, v3 as unit vectors at right angles)",
                    ));
                }
            }
        }
        let handed = dot(cross(axes[0], axes[1]), axes[2]);
        if handed < 0.0 {
            return Err(Error::invalid("axes", "must be right-handed (v1 x v2 = v3)"));
        }
        Ok(Ellipsoid { centre, axes, radii })
    }

    /// Unpacks the 15 numbers `centre (3), axes row-major (9), radii (3)` used at the
    /// Python boundary.
    pub fn from_packed(packed: &[f64]) -> Result<Self> {
        if packed.len() != 15 {
            return Err(Error::invalid(
                "ellipsoid",
                format!("expected 15 numbers (centre 3, axes 9, radii 3), got {}", packed.len()),
            ));
        }
        let p = |i: usize| [packed[i], packed[i + 1], packed[i + 2]];
        Ellipsoid::new(p(0), [p(3), p(6), p(9)], p(12))
    }

    /// The unit direction, in world coordinates, of the ray at parametric (lon, lat).
    #[inline]
    pub fn direction(&self, lon: f64, lat: f64) -> [f64; 3] {
        let (sl, cl) = lon.sin_cos();
        let (sp, cp) = lat.sin_cos();
        let local = [self.radii[0] * cp * sl, self.radii[1] * sp, self.radii[2] * cp * cl];
        let mut w = [0.0; 3];
        for (k, wk) in w.iter_mut().enumerate() {
            *wk = local[0] * self.axes[0][k] + local[1] * self.axes[1][k] + local[2] * self.axes[2][k];
        }
        let n = dot(w, w).sqrt();
        [w[0] / n, w[1] / n, w[2] / n]
    }

    /// A world point in the ellipsoid's frame, divided by the radii: the ray through the
    /// point has (lon, lat) = `angles_of_scaled(...)` of this.
    #[inline]
    pub fn to_scaled_local(&self, point: [f64; 3]) -> [f64; 3] {
        let d = [point[0] - self.centre[0], point[1] - self.centre[1], point[2] - self.centre[2]];
        [
            dot(self.axes[0], d) / self.radii[0],
            dot(self.axes[1], d) / self.radii[1],
            dot(self.axes[2], d) / self.radii[2],
        ]
    }

    /// The parametric (lon, lat) of the ray through a world point, and the point's distance
    /// from the centre.
    #[inline]
    pub fn angles(&self, point: [f64; 3]) -> (f64, f64, f64) {
        let u = self.to_scaled_local(point);
        let d = [point[0] - self.centre[0], point[1] - self.centre[1], point[2] - self.centre[2]];
        let lon = u[0].atan2(u[2]);
        let lat = u[1].atan2((u[0] * u[0] + u[2] * u[2]).sqrt());
        (lon, lat, dot(d, d).sqrt())
    }

    /// The ray direction of every pixel of the grid, (H, W, 3).
    pub fn rays(&self, grid: &Grid) -> Array3<f32> {
        let mut out = Array3::<f32>::zeros((grid.height, grid.width, 3));
        out.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(y, mut row)| {
            let lat = grid.lat(y as f64);
            for x in 0..grid.width {
                let v = self.direction(grid.lon(x as f64), lat);
                for k in 0..3 {
                    row[[x, k]] = v[k] as f32;
                }
            }
        });
        out
    }
}

impl Extent {
    /// Checks ordering and range: longitude within (-pi, pi], latitude within (-pi/2, pi/2).
    pub fn new(lon_min: f64, lon_max: f64, lat_min: f64, lat_max: f64) -> Result<Self> {
        require_finite("extent", [lon_min, lon_max, lat_min, lat_max].iter())?;
        let half_pi = std::f64::consts::FRAC_PI_2;
        if !(lon_min < lon_max && lon_min >= -std::f64::consts::PI && lon_max <= std::f64::consts::PI) {
            return Err(Error::invalid(
                "extent",
                format!("longitude range must satisfy -pi <= lon_min < lon_max <= pi, got ({lon_min}, {lon_max})"),
            ));
        }
        if !(lat_min < lat_max && lat_min > -half_pi && lat_max < half_pi) {
            return Err(Error::invalid(
                "extent",
                format!("latitude range must satisfy -pi/2 < lat_min < lat_max < pi/2, got ({lat_min}, {lat_max})"),
            ));
        }
        Ok(Extent { lon_min, lon_max, lat_min, lat_max })
    }

    /// From the 4 numbers `(lon_min, lon_max, lat_min, lat_max)` in radians.
    pub fn from_slice(values: &[f64]) -> Result<Self> {
        if values.len() != 4 {
            return Err(Error::invalid(
                "extent",
                format!("expected 4 numbers (lon_min, lon_max, lat_min, lat_max), got {}", values.len()),
            ));
        }
        Extent::new(values[0], values[1], values[2], values[3])
    }
}

impl Grid {
    /// A grid of `height` x `width` pixels over `extent`; both sizes must be at least 2.
    pub fn new(extent: Extent, height: usize, width: usize) -> Result<Self> {
        if height < 2 || width < 2 || height > 16384 || width > 16384 {
            return Err(Error::invalid(
                "shape",
                format!("map size must be between 2 and 16384 pixels per side, got ({height}, {width})"),
            ));
        }
        Ok(Grid { extent, height, width })
    }

    /// Longitude of a (fractional) column position; pixel centres are at integers.
    #[inline]
    pub fn lon(&self, x: f64) -> f64 {
        let e = &self.extent;
        e.lon_min + (x + 0.5) * (e.lon_max - e.lon_min) / self.width as f64
    }

    /// Latitude of a (fractional) row position; row 0 is the top (`lat_max`).
    #[inline]
    pub fn lat(&self, y: f64) -> f64 {
        let e = &self.extent;
        e.lat_max - (y + 0.5) * (e.lat_max - e.lat_min) / self.height as f64
    }

    /// The fractional column of a longitude (inverse of [`Grid::lon`]).
    #[inline]
    pub fn col(&self, lon: f64) -> f64 {
        let e = &self.extent;
        (lon - e.lon_min) * self.width as f64 / (e.lon_max - e.lon_min) - 0.5
    }

    /// The fractional row of a latitude (inverse of [`Grid::lat`]).
    #[inline]
    pub fn row(&self, lat: f64) -> f64 {
        let e = &self.extent;
        (e.lat_max - lat) * self.height as f64 / (e.lat_max - e.lat_min) - 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tilted() -> Ellipsoid {
        // Axes rotated 30 degrees about y, then the centre moved.
        let (s, c) = (30f64.to_radians()).sin_cos();
        Ellipsoid::new([1.0, -2.0, 3.0], [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]], [75.0, 115.0, 95.0]).unwrap()
    }

    #[test]
    fn direction_and_angles_are_inverse() {
        let e = tilted();
        for &(lon, lat) in &[(0.0, 0.0), (1.2, -0.4), (-1.5, 0.9), (2.5, 0.1)] {
            let v = e.direction(lon, lat);
            let p = [e.centre[0] + 80.0 * v[0], e.centre[1] + 80.0 * v[1], e.centre[2] + 80.0 * v[2]];
            let (lon2, lat2, r) = e.angles(p);
            assert!((lon - lon2).abs() < 1e-12 && (lat - lat2).abs() < 1e-12 && (r - 80.0).abs() < 1e-9);
        }
    }

    #[test]
    fn front_ray_points_out_of_the_face() {
        let e = Ellipsoid::new([0.0; 3], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [1.0, 2.0, 3.0]).unwrap();
        let v = e.direction(0.0, 0.0);
        assert!((v[2] - 1.0).abs() < 1e-15);
        // Positive longitude turns towards the face's left (+x), positive latitude up.
        assert!(e.direction(0.3, 0.0)[0] > 0.0);
        assert!(e.direction(0.0, 0.3)[1] > 0.0);
    }

    #[test]
    fn grid_pixel_centres_round_trip() {
        let g = Grid::new(Extent::new(-1.7, 1.7, -1.2, 1.3).unwrap(), 64, 128).unwrap();
        for x in [0.0, 10.0, 127.0] {
            assert!((g.col(g.lon(x)) - x).abs() < 1e-9);
        }
        for y in [0.0, 33.0, 63.0] {
            assert!((g.row(g.lat(y)) - y).abs() < 1e-9);
        }
        assert!(g.lat(0.0) > g.lat(1.0));
    }

    #[test]
    fn refuses_bad_ellipsoids() {
        let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(Ellipsoid::new([0.0; 3], id, [1.0, 0.0, 1.0]).is_err());
        assert!(Ellipsoid::new([f64::NAN, 0.0, 0.0], id, [1.0; 3]).is_err());
        let left = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
        assert!(Ellipsoid::new([0.0; 3], left, [1.0; 3]).is_err());
        assert!(Extent::new(1.0, -1.0, 0.0, 0.5).is_err());
        assert!(Grid::new(Extent::new(-1.0, 1.0, -0.5, 0.5).unwrap(), 1, 10).is_err());
    }

    #[test]
    fn rays_are_unit_and_match_direction() {
        let e = tilted();
        let g = Grid::new(Extent::new(-1.5, 1.5, -1.0, 1.0).unwrap(), 8, 16).unwrap();
        let rays = e.rays(&g);
        let v = e.direction(g.lon(5.0), g.lat(3.0));
        for k in 0..3 {
            assert!((rays[[3, 5, k]] as f64 - v[k]).abs() < 1e-6);
        }
    }
}
