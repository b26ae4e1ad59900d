//! Profiling harness for the mesh-to-map kernel: a face-sized grid mesh of about 100k
//! triangles mapped once to a 512x512 displacement map, for a profiler to look at.
//!
//! ```text
//! cargo run --release --example profile_mapping
//! valgrind --tool=callgrind target/release/examples/profile_mapping      # instruction counts
//! perf record -g target/release/examples/profile_mapping
//! ```
//!
//! The timing with one and two threads against Open3D is `benches/bench_mapping.py`; this
//! harness is for a profile of the Rust kernel alone. `RAYON_NUM_THREADS` sets the threads.

use facesynth::ellipsoid::{Ellipsoid, Extent, Grid};
use facesynth::mapping::mesh_displacement;
use ndarray::Array2;

/// An `n` x `n` grid of vertices over longitudes -80..80 and latitudes 60..-60 degrees at
/// `radius(lon, lat)` mm from the origin, two triangles per quad.
fn grid_patch(n: usize, radius: impl Fn(f64, f64) -> f64) -> (Array2<f64>, Array2<i64>) {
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
    let mut f = Vec::with_capacity(6 * (n - 1) * (n - 1));
    for i in 0..n - 1 {
        for j in 0..n - 1 {
            let (a, b, c, d) = (i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1);
            f.extend([a, c, b, b, c, d].map(|x| x as i64));
        }
    }
    let faces = Array2::from_shape_vec((f.len() / 3, 3), f).expect("whole triangles");
    (v, faces)
}

fn main() -> facesynth::Result<()> {
    let (v, f) = grid_patch(224, |lon, lat| 95.0 + 5.0 * (3.0 * lon).sin() * (2.0 * lat).cos());
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let e = Ellipsoid::new([0.0; 3], identity, [75.0, 100.0, 95.0])?;
    let extent = Extent::new(-100f64.to_radians(), 100f64.to_radians(), -75f64.to_radians(), 70f64.to_radians())?;
    let g = Grid::new(extent, 512, 512)?;
    let t = std::time::Instant::now();
    let (d, _) = mesh_displacement(&e, &g, v.view(), f.view(), None)?;
    let hits = d.iter().filter(|x| x.is_finite()).count();
    println!("{} triangles to {}x{}: {:?}, {hits} pixels hit", f.nrows(), g.height, g.width, t.elapsed());
    Ok(())
}
