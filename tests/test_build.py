"""Reading raw captures and building 3D videos from them.

Two sources: a small synthetic capture written here (an analytic head rendered by ray
casting, see test_texture.py) for the capture reader and its errors; and the virtual rig's
own capture (``facesynth simulate``), whose truth the built video is measured against.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path

import cv2
from scipy import ndimage
import numpy as np
import pytest

import facesynth
from facesynth import FormatError
from facesynth.capture import RawCapture, read_surface, write_surface

from test_texture import Scene, truly_visible  # the synthetic scene (same folder)

# ----------------------------------------------------------------------------------------
# A small synthetic raw capture


def _unit_surface(scene: Scene, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part of the scene's surface that unit k sees, as a grid mesh, with a confidence
    that falls with the view angle."""
    pts = scene.points
    cam = scene.cameras[k]
    seen = truly_visible(scene, cam)
    to_cam = cam.centre - pts
    to_cam /= np.linalg.norm(to_cam, axis=-1, keepdims=True)
    d = np.gradient(pts, axis=0), np.gradient(pts, axis=1)
    n = np.cross(d[0], d[1])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    cos = np.abs(np.einsum("hwk,hwk->hw", n, to_cam))
    seen &= cos > 0.2
    h, w = seen.shape
    index = -np.ones((h, w), np.int64)
    index[seen] = np.arange(seen.sum())
    a, b, c, e = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    tri1 = np.stack([a, c, b], -1).reshape(-1, 3)
    tri2 = np.stack([c, e, b], -1).reshape(-1, 3)
    faces = np.concatenate([tri1[(tri1 >= 0).all(1)], tri2[(tri2 >= 0).all(1)]])
    return pts[seen], faces, np.clip(cos[seen], 0, 1).astype(np.float32)


def write_capture(root: Path, scene: Scene, frames: int) -> Path:
    root.mkdir(parents=True)
    rig = {"fps": 25.0, "units": [{"name": c.name, "colour": c.to_dict(), "ir": []} for c in scene.cameras]}
    (root / "rig.json").write_text(json.dumps(rig, indent=1))
    (root / "transcript.txt").write_text("she put the red textbook\n")
    surfaces = [_unit_surface(scene, k) for k in range(3)]
    for i in range(frames):
        folder = root / "frames" / f"{i:06d}"
        folder.mkdir(parents=True)
        for k in range(3):
            v, f, c = surfaces[k]
            write_surface(folder / f"unit{k}.ply", v, f, c)
            cv2.imwrite(str(folder / f"unit{k}.png"), scene.images[k][:, :, ::-1])
    return root


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene(shape=(96, 96))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory, scene: Scene) -> Path:
    return write_capture(tmp_path_factory.mktemp("synthetic") / "capture", scene, frames=3)


@pytest.fixture()
def capture(tmp_path: Path, pristine: Path) -> Path:
    """A fresh copy that a test may damage."""
    return Path(shutil.copytree(pristine, tmp_path / "capture"))


# ----------------------------------------------------------------------------------------
# Reading


def test_capture_reads_calibration_frames_and_files(capture: Path, scene: Scene) -> None:
    cap = RawCapture(capture)
    assert cap.frames == [0, 1, 2] and len(cap) == 3 and cap.fps == 25.0
    assert [u.name for u in cap.rig.units] == ["unit0", "unit1", "unit2"]
    for k, cam in enumerate(cap.cameras):
        np.testing.assert_allclose(cam.K, scene.cameras[k].K)
        np.testing.assert_allclose(cam.R, scene.cameras[k].R)
        assert cam.size == scene.cameras[k].size
    assert cap.transcript == "she put the red textbook"
    assert cap.audio_path is None
    img = cap.unit_image(1, 2)
    assert img.dtype == np.uint8 and img.shape == (288, 360, 3)
    assert np.array_equal(img, scene.images[2])  # RGB order, as rendered
    surf = cap.unit_surface(0, 1)
    v, f, c = _unit_surface(scene, 1)
    np.testing.assert_allclose(surf.vertices, v, atol=1e-4)  # stored as float32
    assert np.array_equal(surf.faces, f) and np.allclose(surf.confidence, c)
    mesh = surf.to_trimesh()
    assert len(mesh.faces) == len(f) and "confidence" in mesh.vertex_attributes
    frame = cap.load_frame(2, digests=True)
    assert frame.digests["unit0.png"] == "sha256:" + hashlib.sha256((capture / "frames/000002/unit0.png").read_bytes()).hexdigest()
    assert all(not p for p in cap.problems())


def test_surface_reader_agrees_with_trimesh(capture: Path) -> None:
    import trimesh

    path = capture / "frames/000000/unit0.ply"
    ours = read_surface(path)
    theirs = trimesh.load(path, process=False)
    np.testing.assert_allclose(ours.vertices, theirs.vertices)
    assert np.array_equal(ours.faces, theirs.faces)


def test_missing_unit_is_named(capture: Path) -> None:
    (capture / "frames/000001/unit2.ply").unlink()
    cap = RawCapture(capture)
    assert cap.problems()[1] == ("missing unit2.ply",)
    with pytest.raises(FileNotFoundError, match=r"000001/unit2\.ply.*missing"):
        cap.unit_surface(1, 2)
    with pytest.raises(FileNotFoundError, match=r"frame 1 is not usable: missing unit2\.ply"):
        facesynth.build_video(capture, capture.parent / "video")
    assert not (capture.parent / "video").exists()


def test_missing_frame_is_named(capture: Path) -> None:
    shutil.rmtree(capture / "frames/000001")
    cap = RawCapture(capture)
    assert cap.missing_frames == [1]
    with pytest.raises(FileNotFoundError, match="frame 1 is not usable"):
        facesynth.build_video(capture, capture.parent / "video")
    assert not (capture.parent / "video").exists()


def test_corrupt_ply_is_a_format_error(capture: Path) -> None:
    path = capture / "frames/000002/unit1.ply"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match=r"unit1\.ply.*truncated"):
        RawCapture(capture).unit_surface(2, 1)
    path.write_bytes(b"PLY but not really\n" + data[20:])
    with pytest.raises(FormatError, match="not a PLY"):
        read_surface(path)
    with pytest.raises(FormatError, match=r"unit1\.ply"):
        facesynth.build_video(capture, capture.parent / "video")
    assert not (capture.parent / "video").exists()


def test_corrupt_png_is_a_format_error(capture: Path) -> None:
    path = capture / "frames/000000/unit0.png"
    data = bytearray(path.read_bytes())
    path.write_bytes(bytes(data[: len(data) - 100]))
    with pytest.raises(FormatError, match="truncated"):
        RawCapture(capture).unit_image(0, 0)
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(FormatError, match="checksum"):
        RawCapture(capture).unit_image(0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    assert "IHDR" in RawCapture(capture).problems()[0][0]


def test_calibration_that_does_not_match_the_images(capture: Path) -> None:
    rig = json.loads((capture / "rig.json").read_text())
    rig["units"][1]["colour"]["size"] = [576, 720]
    (capture / "rig.json").write_text(json.dumps(rig))
    cap = RawCapture(capture)
    with pytest.raises(FormatError, match="calibration does not match"):
        cap.unit_image(0, 1)
    assert all("calibration does not match" in p[0] for p in cap.problems())
    with pytest.raises(FormatError, match="calibration does not match"):
        facesynth.build_video(capture, capture.parent / "video")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: r.pop("fps"), "fps"),
        (lambda r: r.update(units=[]), "units must be a non-empty list"),
        (lambda r: r["units"][0]["colour"].pop("K"), r"units\[0\]\.colour: missing key 'K'"),
        (lambda r: r["units"][2]["colour"].update(R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), r"units\[2\]\.colour\.R"),
        (lambda r: r["units"][1]["colour"].update(dist=[0.1] * 6), r"units\[1\]\.colour\.dist"),
        (lambda r: r["units"][1].pop("colour"), r"units\[1\]: missing key 'colour'"),
    ],
)
def test_bad_rig_json_names_the_key(capture: Path, edit: object, message: str) -> None:
    rig = json.loads((capture / "rig.json").read_text())
    edit(rig)  # type: ignore[operator]
    (capture / "rig.json").write_text(json.dumps(rig))
    with pytest.raises(FormatError, match=message):
        RawCapture(capture)


def test_not_a_capture() -> None:
    with pytest.raises(FileNotFoundError, match="no such capture folder"):
        RawCapture("/nonexistent/capture")


def test_skip_bad_frames_logs_and_keeps_timing(capture: Path, caplog: pytest.LogCaptureFixture) -> None:
    from test_texture import HEAD

    path = capture / "frames/000001/unit0.png"
    path.write_bytes(path.read_bytes()[:500])
    out = capture.parent / "video"
    with pytest.raises(FormatError, match=r"000001.*unit0\.png"):
        facesynth.build_video(capture, out, ellipsoid=HEAD, shape=(64, 64))
    assert not out.exists()
    with caplog.at_level(logging.WARNING, logger="facesynth.build"):
        video = facesynth.build_video(capture, out, ellipsoid=HEAD, shape=(64, 64), skip_bad_frames=True, workers=2)
    assert any("skipping frame 1" in r.getMessage() and "unit0.png" in r.getMessage() for r in caplog.records)
    assert len(video) == 2
    np.testing.assert_allclose(video.times, [0.0, 2 / 25])  # the capture's timing is kept
    build = video.provenance[-1]
    assert build["stage"] == "build" and [s["frame"] for s in build["skipped"]] == [1]
    assert [f["source"] for f in build["frames"]] == ["frames/000000", "frames/000002"]


def test_cli_builds_and_reports_errors(capture: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from facesynth.cli import main

    out = capture.parent / "cli-video"
    (capture / "frames/000002/unit1.ply").unlink()
    assert main(["build", str(capture), str(out), "--resolution", "48", "64"]) == 2
    err = capsys.readouterr().err
    assert "facesynth build: error:" in err and "unit1.ply" in err
    assert not out.exists()


# ----------------------------------------------------------------------------------------
# Against the virtual rig's truth

FRAMES = 5


@pytest.fixture(scope="session")
def rig_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # The rig's capture half (issue 3) lands on main separately from this one.
    pytest.importorskip("facesynth.rig.simulate", reason="the virtual rig's capture (facesynth.rig.simulate) is not merged yet")
    from facesynth.rig import simulate

    out = tmp_path_factory.mktemp("rig") / "capture"
    simulate(out, seed=3, frames=FRAMES, text="she put the red book", map_shape=(256, 256), progress=False)
    return out


@pytest.fixture(scope="session")
def built(rig_capture: Path, tmp_path_factory: pytest.TempPathFactory) -> facesynth.Video3D:
    return facesynth.build_video(rig_capture, tmp_path_factory.mktemp("built") / "video", workers=2)


@pytest.fixture(scope="session")
def truth(rig_capture: Path):  # type: ignore[no-untyped-def]
    from facesynth.rig import CaptureTruth

    return CaptureTruth(rig_capture)


def _built_mesh(video: facesynth.Video3D, i: int):  # type: ignore[no-untyped-def]
    import trimesh

    e = video.ellipsoid
    v, f, *_ = facesynth._core.map_to_mesh_arrays(e.packed(), e.extent_radians, video.displacement(i), video.confidence(i))
    return trimesh.Trimesh(v, f, process=False)


def _face(tm) -> np.ndarray:  # type: ignore[no-untyped-def]
    """True-mesh vertices of the face: skin within the frontal box of the person's neutral
    (lon, lat) material coordinates (ear to ear is wider than any unit sees well), right up
    to the eyes and the mouth (no rim left out)."""
    lon, lat = np.degrees(tm.material[:, 0]), np.degrees(tm.material[:, 1])
    return np.asarray((tm.layer == 0) & (np.abs(lon) < 55) & (lat > -45) & (lat < 35))


def test_built_shape_matches_the_true_surface(built: facesynth.Video3D, truth) -> None:  # type: ignore[no-untyped-def]
    import trimesh

    rng = np.random.default_rng(0)
    for i in (0, FRAMES - 1):
        tm = truth.mesh(i)  # the true surface of frame i, in the rig frame
        true = trimesh.Trimesh(tm.vertices, tm.faces, process=False)
        face_tri = _face(tm)[tm.faces].all(1)
        mesh = _built_mesh(built, i)
        sample = rng.choice(len(mesh.vertices), size=min(25000, len(mesh.vertices)), replace=False)
        _, dist, tri = trimesh.proximity.closest_point(true, mesh.vertices[sample])
        d = dist[face_tri[tri]]
        assert len(d) > 5000
        assert np.median(d) <= 0.2, (i, np.median(d))
        assert np.percentile(d, 95) <= 0.6, (i, np.percentile(d, 95))
        # Coverage: the share of the true face's area that the built surface reaches.
        faces = np.nonzero(face_tri)[0]
        pick = rng.choice(faces, size=min(20000, len(faces)), replace=False)
        _, gap, _ = trimesh.proximity.closest_point(mesh, true.triangles_center[pick])
        area = true.area_faces[pick]
        assert area[gap < 1.0].sum() / area.sum() >= 0.97


def _truth_texture_at(built: facesynth.Video3D, truth, i: int) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """The true texture and face mask at every built pixel: its point moved by the true pose
    into the reference frame, looked up in the truth maps (bilinear)."""
    from facesynth.rig import truth_maps
    from scipy import ndimage

    e = built.ellipsoid
    D = built.displacement(i)
    pts = e.centre + D[..., None].astype(np.float64) * e.rays(built.shape)
    P = truth.poses[i]
    ref = pts.reshape(-1, 3) @ P[:3, :3].T + P[:3, 3]
    tv = truth.video
    ok = np.isfinite(ref[:, 0])
    col_row = np.full((len(ref), 3), np.nan)
    col_row[ok] = tv.ellipsoid.project(ref[ok], tv.shape)
    coords = [col_row[:, 1].reshape(D.shape), col_row[:, 0].reshape(D.shape)]
    true_tex = tv.texture(i)
    sampled = np.stack([ndimage.map_coordinates(true_tex[..., k], np.nan_to_num(coords, nan=-1), order=1, cval=np.nan) for k in range(3)], -1)
    layers = truth_maps(truth.person, truth.states[i], tv.ellipsoid, tv.shape).layer
    layer = ndimage.map_coordinates(layers, np.nan_to_num(coords, nan=-1), order=0, cval=255)
    h, w = tv.shape
    lon0, lon1, lat0, lat1 = tv.ellipsoid.extent
    lon = lon0 + (coords[1] + 0.5) * (lon1 - lon0) / w
    lat = lat1 - (coords[0] + 0.5) * (lat1 - lat0) / h
    face = (layer == 0) & (np.abs(lon) < 55) & (lat > -45) & (lat < 35) & np.isfinite(sampled[..., 0])
    # Stay off the edges of the skin (lip and lid cuts, where one pixel may see two layers).
    face = ndimage.binary_erosion(face, iterations=2)
    return sampled, face


def _centre_response(rig_capture: Path, built: facesynth.Video3D) -> tuple[np.ndarray, np.ndarray, float]:
    """The centre camera's true gain and offset per channel, and its vignetting strength,
    from the rig's secret faults (never read by the build)."""
    centre = built.provenance[-1]["settings"]["centre"]
    faults = json.loads((rig_capture / "truth" / "rig_faults.json").read_text())["units"][centre]["colour"]
    return faults["gain"] * np.asarray(faults["white_balance"]), np.asarray(faults["offset"]), faults["vignetting"]


def test_built_texture_matches_the_true_texture(built: facesynth.Video3D, truth, rig_capture: Path) -> None:  # type: ignore[no-untyped-def]
    # The build matches every camera to the centre camera, vignetting removed; the centre
    # camera's own gain and offset are not observable from a capture (no colour chart), so
    # the truth is taken through the rig's true centre response, and nothing is fitted.
    gain, offset, _ = _centre_response(rig_capture, built)
    for i in (0, FRAMES - 1):
        true_tex, face = _truth_texture_at(built, truth, i)
        tex = built.texture(i)
        face &= np.isfinite(tex[..., 0])
        assert face.sum() > 20000
        a, t = tex[face].astype(np.float64), true_tex[face].astype(np.float64) * gain + offset
        psnr = 10 * np.log10(1 / np.mean((a - t) ** 2))
        assert psnr >= 32, (i, psnr)


def _local_mean(t: np.ndarray, m: np.ndarray, sigma: float = 4.0) -> np.ndarray:
    num = cv2.GaussianBlur(t * m[..., None], (0, 0), sigma)
    den = cv2.GaussianBlur(m, (0, 0), sigma)
    return num / np.maximum(den, 1e-6)[..., None]


def test_colour_correction_brings_cameras_together(rig_capture: Path, built: facesynth.Video3D) -> None:
    from facesynth.build import BuildSettings, build_frame, central_camera, project_texture
    from facesynth.colour import apply_colour_response, overlap_mask

    from facesynth.colour import ColourResponse

    cap = RawCapture(rig_capture)
    centre = central_camera(cap.cameras)
    # The correction the build fitted once for the capture (on frames pooled over it) and
    # wrote into meta.json, applied to frame 0's per-camera textures.
    fit = built.provenance[-1]["colour"]
    assert fit["fit"] == "capture" and len(fit["frames"]) >= 2
    response = ColourResponse(
        np.asarray(fit["gain"]), np.asarray(fit["offset"]), np.asarray(fit["samples"]), np.asarray(fit["vignetting"]), fit["shading"]
    )
    # The default model: each side camera's fall-off relative to the centre camera's, and
    # the view shading; the rig's lights give 1 - 0.1 (1 - cos) (rig_kernels::colour_image).
    assert fit["vignetting"][centre] == [0.0] and any(abs(a[0]) > 0.02 for a in fit["vignetting"])
    assert 0.06 <= fit["shading"] <= 0.14, fit["shading"]
    raw_frame = cap.load_frame(0)
    frame = build_frame(raw_frame, cap.cameras, ellipsoid=built.ellipsoid, settings=BuildSettings(centre=centre), response=response)
    # Before: the cameras as they sampled the surface, no shading taken out.
    raw, _ = project_texture(frame.displacement, raw_frame.images, cap.cameras, ellipsoid=built.ellipsoid)
    corrected = apply_colour_response(frame.textures, response, frame.radius2)
    for side in range(3):
        if side == centre:
            continue
        both = overlap_mask(frame.weights[side], frame.weights[centre])
        inner = cv2.erode(both.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        m = both.astype(np.float32)
        # The colour response is compared on local means (sigma 4 px): per-pixel sensor noise
        # is not a difference of response and no correction can remove it.
        before = np.abs(_local_mean(raw[side], m) - _local_mean(raw[centre], m))[inner].mean()
        after = np.abs(_local_mean(corrected[side], m) - _local_mean(corrected[centre], m))[inner].mean()
        assert after * 5 <= before, (side, before, after)
    # Every frame's record names the correction it got.
    for record in built.provenance[-1]["frames"]:
        np.testing.assert_allclose(record["colour_gain"], response.gain, atol=1e-6)
        np.testing.assert_allclose(record["colour_offset"], response.offset, atol=1e-6)
    # Fitted on frame 0 alone, the correction is nearly the same.
    single = build_frame(cap.load_frame(0), cap.cameras, ellipsoid=built.ellipsoid, settings=BuildSettings(centre=centre))
    np.testing.assert_allclose(single.response.gain, response.gain, atol=0.02)


def test_no_seams_between_cameras(rig_capture: Path, built: facesynth.Video3D) -> None:
    from facesynth.build import BuildSettings, build_frame, central_camera

    cap = RawCapture(rig_capture)
    centre = central_camera(cap.cameras)
    frame = build_frame(cap.load_frame(0), cap.cameras, ellipsoid=built.ellipsoid, settings=BuildSettings(centre=centre))
    tex = cv2.GaussianBlur(np.nan_to_num(frame.texture), (0, 0), 1.0)  # below the sensor noise
    grad = np.linalg.norm(np.diff(tex, axis=1), axis=-1)
    for side in range(3):
        if side == centre:
            continue
        cover = frame.weights[side] > 0
        # Where the side camera's coverage starts or ends inside what the centre camera sees.
        edge = (cover[:, 1:] != cover[:, :-1]) & (frame.weights[centre][:, 1:] > 0.2) & (frame.weights[centre][:, :-1] > 0.2)
        assert edge.sum() > 50
        ring = (ndimage.binary_dilation(edge, iterations=8) & ~ndimage.binary_dilation(edge, iterations=3))
        assert grad[edge].mean() <= 1.1 * grad[ring].mean(), (side, grad[edge].mean(), grad[ring].mean())


def test_built_video_opens_in_opencv_and_trimesh(built: facesynth.Video3D, rig_capture: Path, tmp_path: Path) -> None:
    import trimesh

    assert len(built) == FRAMES and built.shape == (512, 512)
    path = built.frame_path(2)
    if cv2.haveImageReader(str(path)):  # OpenCV built with OpenEXR
        bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(bgr[..., ::-1], built.texture(2))
    mesh = _built_mesh(built, 2)
    mesh.export(tmp_path / "frame2.ply")
    loaded = trimesh.load(tmp_path / "frame2.ply", process=False)
    assert len(loaded.faces) == len(mesh.faces) > 100000
    assert 100 < mesh.extents.min() and mesh.extents.max() < 400  # a head, in mm
    # audio and transcript came along
    assert built.audio is not None and built.transcript == "she put the red book"


def test_provenance_records_inputs_settings_and_version(built: facesynth.Video3D, rig_capture: Path) -> None:
    entry = built.provenance[-1]
    assert entry["stage"] == "build" and entry["facesynth_version"] == facesynth.__version__
    assert "capture" not in entry["inputs"] and "workers" not in entry["settings"] and "seconds" not in entry
    run = built.run_log[-1]  # the run's facts are in the run log instead
    assert run["stage"] == "build" and run["provenance"] == len(built.provenance) - 1
    assert run["capture"] == str(rig_capture.resolve()) and run["workers"] == 2 and run["seconds"] > 0
    assert entry["settings"]["shape"] == [512, 512] and entry["settings"]["centre_unit"] == "unit1"
    assert entry["ellipsoid_source"].startswith("fitted")
    for record in entry["frames"]:
        folder = rig_capture / record["source"]
        for name, digest in record["files"].items():
            assert digest == "sha256:" + hashlib.sha256((folder / name).read_bytes()).hexdigest()
        assert 0.3 < record["coverage"] < 1 and record["coloured"] > 0.95
    meta = json.loads((built.path / "meta.json").read_text())
    assert meta["frames"][1]["time"] == pytest.approx(1 / 25)
