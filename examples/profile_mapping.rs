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
use facesynth::mapping::profiling::grid_patch;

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
