//! Profiling harness for the texture kernel: where one camera's time goes when a frame's
//! map is textured (surface, projection, z-buffer, sampling with and without the edge ramp,
//! allocation, the distance transform), on one thread, best of 15 calls, on a frame dumped
//! from Python.
//!
//! ```text
//! cargo run --release --example profile_texture -- DIR
//! valgrind --tool=callgrind target/release/examples/profile_texture DIR   # instruction counts
//! ```
//!
//! `DIR` holds, little-endian: `td_D.bin` (the fused 512x512 displacement map, f32),
//! `td_E.bin` (the ellipsoid's 15 packed numbers and its extent in radians, 4, f64),
//! `td_C.bin` (the three colour cameras' 29 packed numbers each, f64) and `td_I{k}.bin`
//! (camera k's 576x720x3 image, u8). From a built video and its capture, in Python:
//!
//! ```text
//! v = facesynth.Video3D.load("video"); cap = facesynth.capture.RawCapture("capture")
//! v.displacement(0).astype("<f4").tofile("DIR/td_D.bin")
//! np.r_[v.ellipsoid.packed(), v.ellipsoid.extent_radians].astype("<f8").tofile("DIR/td_E.bin")
//! np.concatenate([c.packed() for c in cap.cameras]).astype("<f8").tofile("DIR/td_C.bin")
//! for k, image in enumerate(cap.load_frame(0).images): image.tofile(f"DIR/td_I{k}.bin")
//! ```
//!
//! The build's time per frame against numpy and OpenCV is `benches/bench_build.py`.

use std::process::ExitCode;
use std::time::{Duration, Instant};

use facesynth::ellipsoid::{Ellipsoid, Extent, Grid};
use facesynth::texture::profiling::zbuffer;
use facesynth::texture::{camera_texture, distance_to_false, project_surface, surface, Camera, TextureSettings};
use ndarray::{Array2, Array3};

const MAP: usize = 512;
const IMAGE: (usize, usize) = (576, 720);

fn best<T>(mut f: impl FnMut() -> T) -> (Duration, T) {
    let mut out = f();
    let mut best = Duration::MAX;
    for _ in 0..15 {
        let t = Instant::now();
        out = f();
        best = best.min(t.elapsed());
    }
    (best, out)
}

fn read(dir: &str, name: &str) -> Result<Vec<u8>, String> {
    std::fs::read(format!("{dir}/{name}")).map_err(|e| format!("{dir}/{name}: {e}"))
}

fn f64s(bytes: Vec<u8>) -> Vec<f64> {
    bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
}

fn run(dir: &str) -> Result<(), String> {
    let bad = |what: &'static str| move |e: facesynth::Error| format!("{dir}/{what}: {e}");
    let d: Vec<f32> = read(dir, "td_D.bin")?.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect();
    let d = Array2::from_shape_vec((MAP, MAP), d).map_err(|e| format!("{dir}/td_D.bin: expected {MAP}x{MAP} f32 ({e})"))?;
    let ev = f64s(read(dir, "td_E.bin")?);
    if ev.len() != 19 {
        return Err(format!("{dir}/td_E.bin: expected 19 numbers (ellipsoid 15, extent 4), got {}", ev.len()));
    }
    let e = Ellipsoid::from_packed(&ev[..15]).map_err(bad("td_E.bin"))?;
    let g = Grid::new(Extent::new(ev[15], ev[16], ev[17], ev[18]).map_err(bad("td_E.bin"))?, MAP, MAP).map_err(bad("td_E.bin"))?;
    let cv = f64s(read(dir, "td_C.bin")?);
    if cv.len() != 3 * 29 {
        return Err(format!("{dir}/td_C.bin: expected 3 cameras of 29 numbers, got {} numbers", cv.len()));
    }
    let mut images = Vec::new();
    for k in 0..3 {
        let bytes = read(dir, &format!("td_I{k}.bin"))?;
        images.push(Array3::from_shape_vec((IMAGE.0, IMAGE.1, 3), bytes).map_err(|e| format!("{dir}/td_I{k}.bin: expected 576x720x3 u8 ({e})"))?);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("a thread pool");
    pool.install(|| {
        let (ts, surf) = best(|| surface(&e, &g, d.view()));
        let surf = surf.map_err(bad("td_D.bin"))?;
        println!("surface {ts:?}");
        let mask = Array2::from_shape_vec((MAP, MAP), surf.valid.clone()).expect("one flag a pixel");
        for (k, img) in images.iter().enumerate() {
            let cam = Camera::from_packed(&cv[k * 29..(k + 1) * 29], IMAGE.1, IMAGE.0).map_err(bad("td_C.bin"))?;
            let (tp, proj) = best(|| project_surface(&surf, &cam));
            let (tz, found) = best(|| zbuffer(&surf, &proj, &cam, 256.0));
            let stride = found.map_or_else(|| "none: the map misses the image".to_string(), |(s, _)| s.to_string());
            let plain = TextureSettings { edge_ramp: 0.0, ..TextureSettings::default() };
            let (t0, _) = best(|| camera_texture(&surf, img.view(), &cam, &plain));
            let (t1, _) = best(|| camera_texture(&surf, img.view(), &cam, &TextureSettings::default()));
            let (ta, _) = best(|| (Array3::<f32>::zeros((MAP, MAP, 3)), Array2::<f32>::zeros((MAP, MAP)), Array2::<f32>::zeros((MAP, MAP))));
            let (te, _) = best(|| distance_to_false(mask.view()));
            println!(
                "camera {k}: project {tp:?} zbuffer with its window {tz:?} (stride {stride}) camera without ramp {t0:?} with {t1:?} alloc {ta:?} edt(full map) {te:?}"
            );
        }
        Ok(())
    })
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [dir] = args.as_slice() else {
        eprintln!("usage: profile_texture DIR (a frame dumped from Python; see the doc comment)");
        return ExitCode::from(2);
    };
    match run(dir) {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("profile_texture: {message}");
            ExitCode::from(2)
        }
    }
}
