//! Profiling harness for the rasteriser: a curved grid of about 100k triangles at PAL
//! (720x576) through a camera with lens distortion, and optionally a dumped mesh; prints
//! the best time of a number of calls and the binning pass's work (boxes, rows, pixel
//! tests), so that a change to the binning can be judged by more than the clock.
//!
//! ```text
//! cargo run --release --example profile_render                     # the grid
//! cargo run --release --example profile_render -- DIR              # the grid and DIR's mesh
//! cargo run --release --example profile_render -- --mesh-only DIR  # DIR's mesh only
//! valgrind --tool=callgrind target/release/examples/profile_render # instruction counts
//! ```
//!
//! `DIR` holds `verts.bin` (f64, N x 3), `faces.bin` (i32, M x 3) and `cam.bin` (f64: K 9,
//! distortion 8, R 9, t 3, height, width), all little-endian, e.g. from Python:
//! `np.asarray(mesh.vertices, "<f8").tofile("DIR/verts.bin")`,
//! `np.asarray(mesh.faces, "<i4").tofile("DIR/faces.bin")` and
//! `np.r_[camera.packed(), camera.size].astype("<f8").tofile("DIR/cam.bin")` (a
//! `facesynth.capture.Camera`).
//! `FS_THREADS` sets the threads (default 1) and `FS_LOOPS` the calls timed (default 20).
//! The wall and CPU times against Embree and Open3D are `benches/bench_render.py`.

use std::process::ExitCode;

use facesynth::render::profiling::bin_stats;
use facesynth::render::{rasterize, Camera, Options};
use ndarray::{Array2, ArrayView2};

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn report(name: &str, verts: ArrayView2<f64>, faces: ArrayView2<i32>, cam: &Camera) -> facesynth::Result<()> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(env("FS_THREADS", 1)).build().expect("a thread pool");
    pool.install(|| {
        let opts = Options::default();
        let mut r = rasterize(verts, faces, cam, &opts)?;
        let mut best = f64::INFINITY;
        for _ in 0..env("FS_LOOPS", 20) {
            let t = std::time::Instant::now();
            r = rasterize(verts, faces, cam, &opts)?;
            best = best.min(t.elapsed().as_secs_f64());
        }
        let s = bin_stats(verts, faces, cam, &opts)?;
        let drawn = r.triangle.iter().filter(|&&t| t >= 0).count();
        println!(
            "{name}: {} faces, rasterize {:.2} ms; boxes {} (band entries {}) rows {} tests {} drawn {drawn} curvature {:.1}",
            faces.nrows(),
            best * 1e3,
            s.boxes,
            s.entries,
            s.rows,
            s.tests,
            s.curvature
        );
        Ok(())
    })
}

/// A 225 x 225 grid 700 mm in front of the camera, curved away from it.
fn grid() -> (Array2<f64>, Array2<i32>) {
    let n = 225;
    let mut v = Vec::with_capacity(3 * n * n);
    for i in 0..n {
        for j in 0..n {
            let x = -130.0 + 260.0 * j as f64 / (n - 1) as f64;
            let y = -130.0 + 260.0 * i as f64 / (n - 1) as f64;
            v.extend_from_slice(&[x, y, 700.0 + 0.001 * (x * x + y * y)]);
        }
    }
    let mut f = Vec::with_capacity(6 * (n - 1) * (n - 1));
    for i in 0..n - 1 {
        for j in 0..n - 1 {
            let a = (i * n + j) as i32;
            f.extend_from_slice(&[a, a + n as i32, a + 1, a + 1, a + n as i32, a + n as i32 + 1]);
        }
    }
    (Array2::from_shape_vec((n * n, 3), v).expect("whole vertices"), Array2::from_shape_vec((f.len() / 3, 3), f).expect("whole triangles"))
}

fn read(dir: &str, name: &str) -> Result<Vec<u8>, String> {
    std::fs::read(format!("{dir}/{name}")).map_err(|e| format!("{dir}/{name}: {e}"))
}

fn dumped(dir: &str) -> Result<(Array2<f64>, Array2<i32>, Camera), String> {
    let f64s = |b: Vec<u8>| b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect::<Vec<_>>();
    let v = f64s(read(dir, "verts.bin")?);
    let f: Vec<i32> = read(dir, "faces.bin")?.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes"))).collect();
    let c = f64s(read(dir, "cam.bin")?);
    if c.len() != 31 {
        return Err(format!("{dir}/cam.bin: expected 31 numbers (K 9, dist 8, R 9, t 3, H, W), got {}", c.len()));
    }
    let k = [[c[0], c[1], c[2]], [c[3], c[4], c[5]], [c[6], c[7], c[8]]];
    let r = [[c[17], c[18], c[19]], [c[20], c[21], c[22]], [c[23], c[24], c[25]]];
    let cam = Camera::new(k, &c[9..17], r, [c[26], c[27], c[28]], (c[29] as usize, c[30] as usize)).map_err(|e| format!("{dir}/cam.bin: {e}"))?;
    let verts = Array2::from_shape_vec((v.len() / 3, 3), v).map_err(|e| format!("{dir}/verts.bin: {e}"))?;
    let faces = Array2::from_shape_vec((f.len() / 3, 3), f).map_err(|e| format!("{dir}/faces.bin: {e}"))?;
    Ok((verts, faces, cam))
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mesh_only = args.iter().any(|a| a == "--mesh-only");
    let dirs: Vec<&String> = args.iter().filter(|a| *a != "--mesh-only").collect();
    if dirs.len() > 1 || (mesh_only && dirs.is_empty()) || dirs.iter().any(|d| d.starts_with('-')) {
        return Err("usage: profile_render [[--mesh-only] DIR]".into());
    }
    if !mesh_only {
        let cam = Camera::new(
            [[1343.0, 0.0, 360.0], [0.0, 1343.0, 288.0], [0.0, 0.0, 1.0]],
            &[-0.1, 0.05, 0.0, 0.0, 0.0],
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            [0.0, 0.0, 0.0],
            (576, 720),
        )
        .map_err(|e| e.to_string())?;
        let (verts, faces) = grid();
        report("grid", verts.view(), faces.view(), &cam).map_err(|e| e.to_string())?;
    }
    if let Some(dir) = dirs.first() {
        let (verts, faces, cam) = dumped(dir)?;
        report(dir, verts.view(), faces.view(), &cam).map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("profile_render: {message}");
            ExitCode::from(2)
        }
    }
}
