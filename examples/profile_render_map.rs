//! Times each pass of `raster_grid::render_map` on the scene of
//! `benches/bench_render_video.py` (a 512x512 map of an 80 x 100 x 90 mm ellipsoid with a
//! bump, seen from the front at 640x480, relit, sRGB8), one thread unless told otherwise.
//!
//! `cargo run --release --example profile_render_map -- [--threads N] [--loops N] [--views N] [--float]`
//!
//! Prints the best time of each pass over the loops (see `render_map_profiled`), the mean
//! CPU time of the whole call (all threads of the process, from Linux's schedstat), its best
//! wall time, and a hash of the image, so that two builds can be compared bitwise.

use facesynth::ellipsoid::{Ellipsoid, Extent, Grid};
use facesynth::raster_grid::{render_map_profiled, MapOptions, Pass, Pixel, Shading};
use facesynth::render::Camera;
use ndarray::{Array2, Array3};

/// CPU time of every thread of the process so far, ms (schedstat counts in ns).
fn cpu_ms() -> f64 {
    let mut ns = 0u64;
    for task in std::fs::read_dir("/proc/self/task").into_iter().flatten().flatten() {
        if let Ok(s) = std::fs::read_to_string(task.path().join("schedstat")) {
            ns += s.split_whitespace().next().and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
        }
    }
    ns as f64 * 1e-6
}

/// FNV-1a over bytes.
fn fnv(bytes: impl Iterator<Item = u8>) -> u64 {
    bytes.fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

struct Scene {
    e: Ellipsoid,
    g: Grid,
    d: Array2<f32>,
    tex: Array3<f32>,
    cams: Vec<Camera>,
    shading: Shading,
}

fn scene(views: usize) -> Scene {
    let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let e = Ellipsoid::new([0.0; 3], id, [80.0, 100.0, 90.0]).unwrap();
    let (lon, lat) = (100f64.to_radians(), (-75f64.to_radians(), 70f64.to_radians()));
    let g = Grid::new(Extent::new(-lon, lon, lat.0, lat.1).unwrap(), 512, 512).unwrap();
    let d = Array2::from_shape_fn((512, 512), |(y, x)| {
        let r2 = ((x as f64 - 256.0).powi(2) + (y as f64 - 330.0).powi(2)) / 2000.0;
        (88.0 + 6.0 * (-r2).exp()) as f32
    });
    let tex = Array3::from_shape_fn((512, 512, 3), |(y, x, c)| match c {
        0 => (x % 32) as f32 / 32.0,
        1 => (y % 32) as f32 / 32.0,
        _ => 0.5,
    });
    // Looking at the centre from 600 mm along +z, then turned about the vertical axis.
    let cams = (0..views)
        .map(|v| {
            let a = [0.0f64, 40.0, -40.0][v % 3].to_radians();
            let (s, c) = a.sin_cos();
            let rot = [[c, 0.0, -s], [0.0, -1.0, 0.0], [-s, 0.0, -c]];
            let k = [[1296.0, 0.0, 319.5], [0.0, 1296.0, 239.5], [0.0, 0.0, 1.0]];
            Camera::new(k, &[], rot, [0.0, 0.0, 600.0], (480, 640)).unwrap()
        })
        .collect();
    let shading = Shading { light: Some([0.304_060_569_934_148_54, 0.390_935_018_486_762_5, 0.868_744_485_526_138_8]), ambient: 0.25 };
    Scene { e, g, d, tex, cams, shading }
}

/// The image, the best time of each pass, the mean CPU time of a call and its best wall time
/// (ms) over `loops` calls after one untimed call.
fn run<P: Pixel>(s: &Scene, loops: usize) -> (Array3<P>, [f64; 5], f64, f64) {
    let opts = MapOptions::default();
    let call = || render_map_profiled::<P>(&s.e, &s.g, s.d.view(), None, s.tex.view(), &s.cams, &s.shading, &opts).unwrap();
    let (mut img, _) = call();
    let mut best = [f64::INFINITY; 5];
    let mut wall = f64::INFINITY;
    // schedstat advances in scheduler ticks on some kernels: only the total is precise.
    let c0 = cpu_ms();
    for _ in 0..loops {
        let t0 = std::time::Instant::now();
        let (out, times) = call();
        wall = wall.min(t0.elapsed().as_secs_f64() * 1e3);
        for (b, t) in best.iter_mut().zip(times) {
            *b = b.min(t * 1e3);
        }
        img = out;
    }
    (img, best, (cpu_ms() - c0) / loops as f64, wall)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str, default: usize| -> usize {
        args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).map(|v| v.parse().expect("a number")).unwrap_or(default)
    };
    let (threads, loops, views) = (value("--threads", 1), value("--loops", 50).max(1), value("--views", 1).max(1));
    let float = args.iter().any(|a| a == "--float");
    let s = scene(views);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let (best, cpu, wall, hash) = pool.install(|| {
        if float {
            let (img, best, cpu, wall) = run::<f32>(&s, loops);
            (best, cpu, wall, fnv(img.iter().flat_map(|v| v.to_le_bytes())))
        } else {
            let (img, best, cpu, wall) = run::<u8>(&s, loops);
            (best, cpu, wall, fnv(img.iter().copied()))
        }
    });
    let kind = if float { "linear f32" } else { "sRGB8" };
    println!("{views} view(s), {kind}, {threads} thread(s), {loops} loops; best ms per pass:");
    for (pass, t) in Pass::ALL.iter().zip(best) {
        println!("  {:<12} {t:7.3}", format!("{pass:?}"));
    }
    println!("  sum          {:7.3}", best.iter().sum::<f64>());
    println!("render_map: mean CPU {cpu:.2} ms (all threads), best wall {wall:.2} ms; image hash {hash:016x}");
}
