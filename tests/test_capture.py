"""The virtual rig's capture: calibration, measured surfaces, colour images and truth,
checked against OpenCV, trimesh and the person model itself."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

import facesynth
from facesynth.cli import main as cli_main
from facesynth.rig import CaptureTruth, Rig, load_rig, read_ply, true_flow, write_ply
from facesynth.rig.capture import srgb_to_linear

pytest.importorskip("espeakng_loader")

FRAMES = 6


@pytest.fixture(scope="session")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from facesynth.rig import simulate

    out = tmp_path_factory.mktemp("rig") / "capture"
    simulate(out, seed=4, frames=FRAMES, map_shape=(96, 128), mesh_resolution=0.5, progress=False)
    return out


@pytest.fixture(scope="session")
def truth(capture: Path) -> CaptureTruth:
    return CaptureTruth(capture)


def test_layout_and_rig_json(capture: Path) -> None:
    names = sorted(p.name for p in capture.iterdir())
    assert names == ["audio.wav", "frames", "rig.json", "transcript.txt", "truth"]
    assert len(list((capture / "frames").iterdir())) == FRAMES
    assert sorted(p.name for p in (capture / "frames" / "000003").iterdir()) == [
        f"unit{k}.{e}" for k in range(3) for e in ("ply", "png")
    ]
    data = json.loads((capture / "rig.json").read_text())
    assert set(data) == {"fps", "units"} and data["fps"] == 25.0
    for u in data["units"]:
        assert set(u) == {"name", "colour", "ir"} and len(u["ir"]) == 2
        for cam in [u["colour"], *u["ir"]]:
            assert set(cam) == {"K", "dist", "R", "t", "size"}
            assert cam["size"] == [576, 720]
            R = np.array(cam["R"])
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    cal = load_rig(capture)
    # Ear to ear: the units' colour cameras at about -45, 0, +45 degrees, 600-800 mm away,
    # with IR baselines of 60-100 mm.
    angles = []
    for k in range(3):
        c = cal.colour(k).centre
        angles.append(np.degrees(np.arctan2(c[0], c[2])))
        assert 600 < np.linalg.norm(c - [0, -25, 60]) < 800
        left, right = cal.ir(k)
        assert 60 < np.linalg.norm(left.centre - right.centre) < 100
    np.testing.assert_allclose(sorted(angles), [-45, 0, 45], atol=6)


def test_ply_vertices_project_onto_the_left_ir_pixel_grid(capture: Path) -> None:
    # The range image is the left IR camera's: cv2.projectPoints with rig.json puts every
    # measured point (noise is along the viewing ray) on a pixel centre.
    cal = load_rig(capture)
    for k in range(3):
        v, f, c = read_ply(capture / "frames" / "000002" / f"unit{k}.ply")
        left = cal.ir(k)[0]
        rvec, _ = cv2.Rodrigues(left.R)
        uv, _ = cv2.projectPoints(v.astype(np.float64).reshape(-1, 1, 3), rvec, left.t, left.K, left.dist)
        uv = uv.reshape(-1, 2)
        assert np.abs(uv - np.rint(uv)).max() < 0.05
        assert len(np.unique(np.rint(uv).astype(int), axis=0)) == len(v)


def test_measured_points_lie_within_the_noise_of_the_true_surface(capture: Path, truth: CaptureTruth) -> None:
    faults = json.loads((capture / "truth" / "rig_faults.json").read_text())
    rng = np.random.default_rng(0)
    for i in (0, FRAMES - 1):
        true = truth.mesh(i)
        surface = trimesh.Trimesh(true.vertices, true.faces, process=False)
        for k in range(3):
            v, f, c = read_ply(capture / "frames" / f"{i:06d}" / f"unit{k}.ply")
            sample = rng.choice(len(v), 2500, replace=False)
            _, dist, _ = trimesh.proximity.closest_point(surface, v[sample].astype(np.float64))
            sigma = faults["units"][k]["stereo"]["depth_noise"]
            assert 0.3 <= sigma <= 0.5
            # Most points within a few sigma; the distance to the surface is the noise along
            # the ray times the cosine, so its median is below sigma.
            assert np.median(dist) < sigma
            assert np.quantile(dist, 0.95) < 4 * sigma
            assert np.mean(dist > 3.0) < 0.01  # the few outliers


def _left_view(capture: Path, truth: CaptureTruth, i: int, k: int):  # type: ignore[no-untyped-def]
    cal = load_rig(capture)
    left = cal.ir(k)[0]
    true = truth.mesh(i)
    out = left.render(true.vertices, true.faces)
    v, f, c = read_ply(capture / "frames" / f"{i:06d}" / f"unit{k}.ply")
    uv = np.rint(left.project(v.astype(np.float64))).astype(int)
    measured = np.zeros(left.size, bool)
    measured[uv[:, 1], uv[:, 0]] = True
    conf = np.full(left.size, np.nan, np.float32)
    conf[uv[:, 1], uv[:, 0]] = c
    return left, true, out, measured, conf


def test_expected_holes_cavity_chin_grazing(capture: Path, truth: CaptureTruth) -> None:
    from facesynth.rig.person import CAVITY, EYEBALL, SKIN

    i, k = 3, 1
    left, true, out, measured, conf = _left_view(capture, truth, i, k)
    tri = out["triangle"]
    seen = tri >= 0
    layer = np.full(left.size, 255, np.uint8)
    layer[seen] = true.layer[true.faces[tri[seen], 0]]
    # Normals and view angle of the true surface.
    fn = trimesh.Trimesh(true.vertices, true.faces, process=False).face_normals
    n = np.zeros(left.size + (3,))
    n[seen] = fn[tri[seen]]
    rays = left.rays()
    d = np.concatenate([rays, np.ones(left.size + (1,), np.float32)], -1) @ left.R
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    cos = np.abs((n * d).sum(-1))

    skin_front = seen & (layer == SKIN) & (cos > 0.7)
    assert measured[skin_front].mean() > 0.85
    assert measured[seen & (cos < 0.15)].mean() < 0.1  # grazing
    if (layer == CAVITY).sum() > 20:
        assert measured[layer == CAVITY].mean() < 0.2
    if (layer == EYEBALL).sum() > 20:
        assert measured[layer == EYEBALL].mean() < 0.5
    # Confidence in [0, 1], higher where the surface faces the camera.
    c = conf[measured]
    assert c.min() >= 0 and c.max() <= 1
    grazing = measured & (cos < 0.45)
    assert np.nanmean(conf[skin_front & measured]) > np.nanmean(conf[grazing]) + 0.1


def test_hole_under_the_chin(capture: Path, truth: CaptureTruth) -> None:
    # The units stand at eye level: the underside of the chin is hidden from the IR cameras or
    # seen at grazing angles, so the capture has few points there, unlike on the front.
    from scipy.spatial import cKDTree

    i = 2
    true = truth.mesh(i)
    mesh = trimesh.Trimesh(true.vertices, true.faces, process=False)
    to_head = truth.poses[i]
    up = to_head[:3, :3].T @ [0.0, 1.0, 0.0]
    forward = to_head[:3, :3].T @ [0.0, 0.0, 1.0]
    normals = mesh.vertex_normals
    ref = true.vertices @ to_head[:3, :3].T + to_head[:3, 3]
    skin = true.layer == 0
    under = skin & (normals @ up < -0.95) & (ref[:, 1] < -75) & (ref[:, 2] > 20)
    front = skin & (normals @ forward > 0.85) & (np.abs(ref[:, 0]) > 25) & (np.abs(ref[:, 0]) < 45)
    assert under.sum() > 30 and front.sum() > 30
    points = np.concatenate([read_ply(capture / "frames" / f"{i:06d}" / f"unit{k}.ply")[0] for k in range(3)])
    tree = cKDTree(points)
    near_under = np.isfinite(tree.query(true.vertices[under], distance_upper_bound=1.0)[0]).mean()
    near_front = np.isfinite(tree.query(true.vertices[front], distance_upper_bound=1.0)[0]).mean()
    assert near_front > 0.6
    assert near_under < 0.5 * near_front


def test_colour_cameras_differ_by_their_gains(capture: Path, truth: CaptureTruth) -> None:
    # Each camera's pixels against the person's true albedo at the same surface points: the
    # per-channel ratio, less the offset, is the camera's gain x white balance (x vignetting
    # and the mild shading, near 1 in the middle of the frame).
    faults = json.loads((capture / "truth" / "rig_faults.json").read_text())
    cal = load_rig(capture)
    true = truth.mesh(0)
    tex = truth.person.texture
    Ht, Wt = tex.shape[:2]
    slopes = []
    for k in range(3):
        img = cv2.imread(str(capture / "frames" / "000000" / f"unit{k}.png"))[..., ::-1]
        assert img.shape == (576, 720, 3) and img.dtype == np.uint8
        cam = cal.colour(k)
        seen = cam.render(true.vertices, true.faces)["triangle"]
        visible = np.unique(true.faces[seen[seen >= 0]].ravel())
        uv = cam.project(true.vertices[visible])
        centre = np.hypot(uv[:, 0] - 360, uv[:, 1] - 288) < 120
        skin = true.layer[visible] == 0
        pick = visible[centre & skin]
        px = np.rint(uv[centre & skin]).astype(int)
        observed = srgb_to_linear(img[px[:, 1], px[:, 0]].astype(np.float32) / 255.0)
        albedo = tex[(true.uv[pick, 1] * Ht).astype(int).clip(0, Ht - 1), (true.uv[pick, 0] * Wt).astype(int).clip(0, Wt - 1)]
        f = faults["units"][k]["colour"]
        slope = (observed.mean(0) - np.array(f["offset"])) / albedo.mean(0)
        slopes.append(slope)
        expected = f["gain"] * np.array(f["white_balance"])
        np.testing.assert_allclose(slope, expected, rtol=0.08)
    slopes = np.array(slopes)
    assert np.ptp(slopes[:, 0] / slopes[:, 1]) > 0.03  # the cameras do differ


def test_phone_timeline_matches_the_audio(capture: Path) -> None:
    from scipy.io import wavfile

    rate, audio = wavfile.read(capture / "audio.wav")
    assert rate == 48000 and audio.dtype == np.int16 and audio.ndim == 1
    phones = json.loads((capture / "truth" / "phones.json").read_text())["phones"]
    x = audio.astype(np.float64) / 32768
    rms = {"sil": [], "speech": []}
    for p in phones:
        a, b = int(p["start"] * rate), int(p["end"] * rate)
        if b - a < rate // 50:
            continue
        seg = x[a + (b - a) // 4 : b - (b - a) // 4]
        rms["sil" if p["phone"] == "sil" else "speech"].append(np.sqrt(np.mean(seg**2)))
        assert p["viseme"] in range(17)
    assert max(rms["sil"]) < 0.1 * np.median(rms["speech"])
    assert abs(phones[-1]["end"] - len(x) / rate) < 0.05


def test_truth_folder(capture: Path, truth: CaptureTruth) -> None:
    video = facesynth.Video3D.load(capture / "truth")
    assert len(video) == FRAMES and video.shape == (96, 128) and video.fps == 25.0
    poses = np.load(capture / "truth" / "poses.npy")
    assert poses.shape == (FRAMES, 4, 4)
    for i in range(FRAMES):
        np.testing.assert_allclose(video.pose(i), poses[i], atol=1e-9)
        R = poses[i, :3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    D = video.displacement(0)
    assert np.isfinite(D).mean() > 0.5 and 60 < np.nanmedian(D) < 140
    info = json.loads((capture / "truth" / "person.json").read_text())
    assert info["seed"] == 4 and info["voice"] in facesynth.rig.VOICES
    # Blinks happen: the performance has blinks at natural intervals, and the captured eyelid
    # state follows the blink list.
    blinks = info["performance"]["blinks"]
    assert len(blinks) >= 1
    states = np.load(capture / "truth" / "states.npy")
    t = np.arange(FRAMES) / 25.0
    inside = np.zeros(FRAMES, bool)
    for start, length in blinks:
        inside |= (t > start) & (t < start + length)
    assert states.shape == (FRAMES, 12)
    assert np.all(states[~inside, 9] < 0.05)


def test_true_flow_of_the_capture(capture: Path, truth: CaptureTruth) -> None:
    flow = true_flow(capture, 0, FRAMES - 1)
    assert flow.shape == (96, 128, 2) and flow.dtype == np.float32
    ok = np.isfinite(flow[..., 0])
    assert ok.mean() > 0.4
    # A fifth of a second of speech moves the face by a few pixels at most on this grid.
    assert np.quantile(np.abs(flow[ok]), 0.99) < 8
    with pytest.raises(IndexError):
        true_flow(truth, 0, FRAMES)


def test_ply_round_trip_and_corruption(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3)).astype(np.float32)
    f = rng.integers(0, 50, (80, 3)).astype(np.int32)
    c = rng.random(50).astype(np.float32)
    p = tmp_path / "m.ply"
    write_ply(p, v, f, c)
    v2, f2, c2 = read_ply(p)
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(f, f2)
    np.testing.assert_array_equal(c, c2)
    loaded = trimesh.load(p, process=False)
    np.testing.assert_allclose(loaded.vertices, v, atol=1e-6)
    data = p.read_bytes()
    (tmp_path / "short.ply").write_bytes(data[:-7])
    with pytest.raises(facesynth.FormatError, match="truncated"):
        read_ply(tmp_path / "short.ply")
    (tmp_path / "foreign.ply").write_bytes(b"solid x\n")
    with pytest.raises(facesynth.FormatError):
        read_ply(tmp_path / "foreign.ply")
    bad = bytearray(data)
    bad[data.index(b"end_header\n") + 11 + 50 * 16 + 1 : data.index(b"end_header\n") + 11 + 50 * 16 + 5] = (
        np.int32(999).tobytes()
    )
    (tmp_path / "index.ply").write_bytes(bytes(bad))
    with pytest.raises(facesynth.FormatError, match="out of range"):
        read_ply(tmp_path / "index.ply")
    with pytest.raises(ValueError, match="faces"):
        write_ply(tmp_path / "x.ply", v, f + 50)


def test_rig_is_seeded_and_varied() -> None:
    a, b, c = Rig.random(1), Rig.random(1), Rig.random(2)
    assert json.dumps(a.to_json()) == json.dumps(b.to_json())
    assert json.dumps(a.to_json()) != json.dumps(c.to_json())
    ks = [np.array(u.colour.K) for u in a.units]
    assert not np.allclose(ks[0], ks[1])
    with pytest.raises(ValueError, match="size"):
        Rig.random(0, size=(10, 10))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--voice", "klingon"], "voice"),
        (["--text", "  ...  "], "text"),
        (["--size", "0x576"], "impossible resolution"),
        (["--size", "seven"], "WIDTHxHEIGHT"),
    ],
)
def test_cli_refuses_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str) -> None:
    try:
        status = cli_main(["simulate", str(tmp_path / "out"), *argv])
    except SystemExit as stop:  # argparse's own errors
        status = int(stop.code or 0)
    assert status == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_units_are_deterministic_for_any_thread_count() -> None:
    from facesynth.rig.capture import FACE_TARGET, SceneMesh, colour_image, measure_unit

    rig = Rig.random(5, size=(144, 180))
    ball = trimesh.creation.icosphere(subdivisions=4, radius=90.0)
    tex = np.random.default_rng(2).random((64, 64, 3)).astype(np.float32)
    uv = (np.asarray(ball.vertices)[:, :2] / 180.0 + 0.5).astype(np.float32)
    scene = SceneMesh(np.asarray(ball.vertices) + FACE_TARGET, np.asarray(ball.faces, np.int32), uv, tex, None)
    results = []
    try:
        for n in (1, 2):
            facesynth.set_num_threads(n)
            rng = np.random.default_rng(11)
            scans = [measure_unit(u, scene, rng) for u in rig.units]
            images = [colour_image(u, scene, rng) for u in rig.units]
            results.append((scans, images))
    finally:
        facesynth.set_num_threads(0)
    for a, b in zip(results[0][0], results[1][0]):
        assert a.vertices.tobytes() == b.vertices.tobytes() and a.faces.tobytes() == b.faces.tobytes()
        assert len(a.vertices) > 1000
    for a, b in zip(results[0][1], results[1][1]):
        assert a.tobytes() == b.tobytes()


def test_gaze_is_recorded_and_in_the_truth(capture: Path, truth: CaptureTruth) -> None:
    from facesynth.rig import truth_maps
    from facesynth.rig.person import EYEBALL, FrameState

    info = json.loads((capture / "truth" / "person.json").read_text())
    gaze = np.asarray(info["performance"]["gaze"])[:FRAMES]
    states = np.load(capture / "truth" / "states.npy")
    np.testing.assert_array_equal(states[:, 10:], gaze)
    assert np.abs(gaze[1:]).max() > np.radians(0.5)  # the eyes move: on by default
    i = int(np.argmax(np.abs(gaze).sum(1)))
    assert truth.states[i].gaze == tuple(gaze[i])
    video = truth.video
    moved = truth_maps(truth.person, truth.states[i], video.ellipsoid, video.shape)
    np.testing.assert_allclose(video.texture(i), moved.texture, atol=1e-6)
    ahead = truth_maps(truth.person, FrameState(truth.states[i].mouth, truth.states[i].blink), video.ellipsoid, video.shape)
    eye = moved.layer == EYEBALL
    assert eye.sum() > 10 and np.abs(ahead.texture[eye] - moved.texture[eye]).max() > 0.02


def test_simulate_is_the_same_for_any_worker_count(tmp_path: Path) -> None:
    from facesynth.rig import simulate

    kwargs = dict(seed=2, text="Hi.", frames=3, size=(120, 150), map_shape=(24, 32), mesh_resolution=0.25, progress=False)
    simulate(tmp_path / "one", workers=1, **kwargs)  # type: ignore[arg-type]
    simulate(tmp_path / "two", workers=2, **kwargs)  # type: ignore[arg-type]
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert len(files) > 20
    assert files == sorted(p.relative_to(tmp_path / "two") for p in (tmp_path / "two").rglob("*") if p.is_file())
    for f in files:
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f


def test_each_colour_camera_vignettes(capture: Path, truth: CaptureTruth) -> None:
    # The uniform backdrop behind the head darkens towards the corners as each camera's
    # hidden vignetting says: linear value = gain x wb x (1 - s r^2) x backdrop + offset,
    # r = 1 at the corners, about the principal point.
    from facesynth.rig.capture import BACKDROP

    faults = json.loads((capture / "truth" / "rig_faults.json").read_text())
    cal = load_rig(capture)
    true = truth.mesh(0)
    strengths = []
    for k in range(3):
        cam = cal.colour(k)
        img = cv2.imread(str(capture / "frames" / "000000" / f"unit{k}.png"))[..., ::-1]
        back = cam.render(true.vertices, true.faces)["triangle"] < 0
        back = cv2.erode(back.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)  # off the silhouette
        H, W = cam.size
        yy, xx = np.mgrid[0:H, 0:W]
        r2 = ((xx - cam.K[0, 2]) ** 2 + (yy - cam.K[1, 2]) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
        f = faults["units"][k]["colour"]
        level = (srgb_to_linear(img[back].astype(np.float32) / 255.0) - np.array(f["offset"])) / (
            f["gain"] * np.array(f["white_balance"]) * BACKDROP
        )
        slope, intercept = np.polyfit(r2[back], level.mean(1), 1)
        assert abs(intercept - 1.0) < 0.05
        strengths.append(-slope / intercept)
        assert abs(strengths[-1] - f["vignetting"]) < 0.04, (strengths[-1], f["vignetting"])
    assert min(strengths) > 0.1


def test_counter_based_noise_is_normal_uniform_and_windowed() -> None:
    # The rig's noise (a counter-based generator per pixel) against scipy's distributions;
    # a window of a field is the field there; keys give independent fields.
    from scipy import stats

    from facesynth import _core
    from facesynth.rig.capture import _smooth_noise, noise_keys

    normal = _core.rig_noise(5, (300, 400)).ravel().astype(np.float64)
    assert stats.kstest(normal, "norm").pvalue > 1e-3
    assert abs(stats.kurtosis(normal)) < 0.05
    uniform = _core.rig_noise(5, (300, 400), uniform=True).ravel().astype(np.float64)
    assert stats.kstest(uniform, "uniform").pvalue > 1e-3 and 0 <= uniform.min() and uniform.max() < 1
    assert abs(np.corrcoef(normal[:-1], normal[1:])[0, 1]) < 0.01
    assert abs(np.corrcoef(normal, _core.rig_noise(6, (300, 400)).ravel())[0, 1]) < 0.01
    window = _core.rig_noise(5, (300, 400), window=(10, 50, 100, 180))
    assert np.array_equal(window, normal.reshape(300, 400)[10:50, 100:180].astype(np.float32))
    with pytest.raises(ValueError, match="window"):
        _core.rig_noise(5, (300, 400), window=(10, 500, 0, 1))
    # the smoothed fields have unit variance, and a window away from its border is exact
    keys = noise_keys((1, 2, 3), 1, 2)
    assert keys == noise_keys([1, 2, 3], 1, 2) and keys != noise_keys((1, 2, 4), 1, 2)
    full = _smooth_noise(keys[0], (400, 500), (0, 400, 0, 500), 1.6)
    assert abs(full.std() - 1.0) < 0.03
    part = _smooth_noise(keys[0], (400, 500), (100, 300, 50, 400), 1.6)
    np.testing.assert_array_equal(part[10:-10, 10:-10], full[110:290, 60:390])
