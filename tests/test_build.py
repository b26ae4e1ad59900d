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
