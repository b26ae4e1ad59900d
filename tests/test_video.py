"""Video3D: the on-disk 3D video folder (DESIGN.md "On-disk formats")."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import OpenEXR
import pytest

import facesynth
from facesynth import Ellipsoid, FormatError, Video3D

SHAPE = (12, 16)


@pytest.fixture
def ellipsoid():
    return Ellipsoid([1.0, 2.0, 3.0], np.eye(3), [75.0, 115.0, 95.0], extent=(-90, 90, -60, 60))


def _maps(seed, shape=SHAPE):
    rng = np.random.default_rng(seed)
    d = (90 + rng.standard_normal(shape)).astype(np.float32)
    w = rng.random(shape, dtype=np.float32)
    d[0, :3] = np.nan
    w[0, :3] = 0
    t = rng.random(shape + (3,), dtype=np.float32)
    return d, w, t


def _rigid(seed):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3] = q
    T[:3, 3] = rng.standard_normal(3) * 10
    return T


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _video(tmp_path, ellipsoid, frames=3):
    v = Video3D.create(tmp_path / "v", ellipsoid=ellipsoid, shape=SHAPE, fps=25.0, transcript="hello")
    for i in range(frames):
        v.write_frame(i, *_maps(i))
    return v


# --------------------------------------------------------------------------------------
# Layout and meta.json


def test_create_writes_the_documented_layout(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=2)
    assert _files(v.path) == ["frames", "frames/000000.exr", "frames/000001.exr", "meta.json"]
    meta = json.loads((v.path / "meta.json").read_text())
    assert meta["schema"] == "facesynth.video3d" and meta["version"] == 1
    assert meta["resolution"] == list(SHAPE) and meta["fps"] == 25.0 and meta["units"] == "mm"
    assert meta["ellipsoid"] == ellipsoid.to_dict()
    assert meta["audio"] is None and meta["transcript"] == "hello" and meta["provenance"] == []
    assert meta["frames"][1] == {"index": 1, "file": "frames/000001.exr", "time": 0.04, "pose": np.eye(4).tolist()}
    # each frame is one float32 EXR with D, W, R, G, B
    info = facesynth.exr_info(v.path / "frames/000001.exr")
    assert info["channels"] == {"B": "float", "D": "float", "G": "float", "R": "float", "W": "float"}


def test_frames_round_trip_bitwise_and_opencv_sees_the_texture(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid)
    v = Video3D.load(v.path)
    assert len(v) == 3 and v.shape == SHAPE and v.fps == 25.0 and v.ellipsoid == ellipsoid
    assert v.transcript == "hello"
    for i in range(3):
        d, w, t = _maps(i)
        frame = v.frame(i)
        np.testing.assert_array_equal(frame.displacement, d)
        np.testing.assert_array_equal(v.displacement(i), d)
        np.testing.assert_array_equal(v.confidence(i), w)
        np.testing.assert_array_equal(v.texture(i), t)
        assert v.texture(i).shape == SHAPE + (3,) and v.texture(i).dtype == np.float32
    if cv2.haveImageReader(str(v.frame_path(2))):  # OpenCV built with OpenEXR (4.x wheels)
        bgr = cv2.imread(str(v.frame_path(2)), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(bgr[..., ::-1], _maps(2)[2])
    ref = OpenEXR.File(str(v.frame_path(2)), separate_channels=True).channels()
    np.testing.assert_array_equal(ref["D"].pixels, _maps(2)[0])
    np.testing.assert_array_equal(np.dstack([ref[c].pixels for c in "RGB"]), _maps(2)[2])
    frames = list(v)
    assert len(frames) == 3
    np.testing.assert_array_equal(frames[-1].confidence, _maps(2)[1])
    np.testing.assert_array_equal(v.displacement(-1), _maps(2)[0])
    np.testing.assert_array_equal(v.times, [0.0, 0.04, 0.08])
    assert v.poses.shape == (3, 4, 4) and np.array_equal(v.poses[1], np.eye(4))
    assert "3 frames" in repr(v) and "12x16" in repr(v)


def test_returned_arrays_are_the_callers_own(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=1)
    d = v.displacement(0)
    d[:] = 0
    assert not np.array_equal(v.displacement(0), d)


def test_float64_is_converted_and_defaults_kept_on_replace(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=2)
    T = _rigid(1)
    v.write_frame(1, *_maps(5), time=7.5, pose=T)
    d, w, t = (a.astype(np.float64) for a in _maps(6))
    v.write_frame(1, d, w, t)  # replace: time and pose are kept
    v = Video3D.load(v.path)
    assert v.time(1) == 7.5
    np.testing.assert_array_equal(v.pose(1), T)
    np.testing.assert_array_equal(v.displacement(1), d.astype(np.float32))


def test_poses_times_transcript_provenance(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid)
    T = _rigid(2)
    v.set_pose(2, T)
    np.testing.assert_array_equal(Video3D.load(v.path).pose(2), T)
    poses = np.stack([_rigid(k) for k in range(3)])
    v.set_poses(poses)
    v.set_times([0.0, 0.5, 1.0])
    v.set_transcript("a new line")
    v.add_provenance("register", {"iterations": 30, "trim": 0.1}, inputs=["capture"], rms_mm=0.48)
    loaded = Video3D.load(v.path)
    np.testing.assert_array_equal(loaded.poses, poses)
    np.testing.assert_array_equal(loaded.times, [0.0, 0.5, 1.0])
    assert loaded.transcript == "a new line"
    entry = loaded.provenance[-1]
    assert entry["stage"] == "register" and entry["settings"] == {"iterations": 30, "trim": 0.1}
    assert entry["inputs"] == ["capture"] and entry["rms_mm"] == 0.48
    assert entry["facesynth_version"] == facesynth.__version__ and "time" not in entry


def test_run_facts_go_to_the_run_log_not_meta(tmp_path, ellipsoid):
    import datetime as dt
    import socket

    v = _video(tmp_path, ellipsoid, frames=1)
    assert v.run_log == [] and not (v.path / "log.jsonl").exists()
    before = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    with v.batch():
        v.add_provenance("build", {"shape": [12, 16]}, {"rig.json": "sha256:00"}, run={"seconds": 2.5, "workers": 3})
        v.add_provenance("register", {"trim": 1.0}, ["."], run={"video": str(v.path.resolve())}, rms_mm=0.4)
        assert not (v.path / "log.jsonl").exists()  # held back with meta.json
    v.log_run("batch", {"batch_stage": "library", "seconds": 0.5})
    after = dt.datetime.now(dt.timezone.utc)
    text = (v.path / "log.jsonl").read_text(encoding="utf-8")
    lines = [json.loads(line) for line in text.splitlines()]
    assert text.endswith("\n") and lines == Video3D.load(v.path).run_log
    assert [(x["stage"], x["provenance"]) for x in lines] == [("build", 0), ("register", 1), ("batch", None)]
    assert lines[0]["seconds"] == 2.5 and lines[0]["workers"] == 3 and lines[1]["video"] == str(v.path.resolve())
    for x in lines:
        assert before <= dt.datetime.fromisoformat(x["time"]) <= after
        assert x["host"] == socket.gethostname() and x["threads"] == facesynth.get_num_threads()
        assert x["facesynth_version"] == facesynth.__version__
    # meta.json holds no run fact.
    meta = (v.path / "meta.json").read_text(encoding="utf-8")
    for fact in ('"time": "', "seconds", "workers", "host", str(v.path.resolve())):
        assert fact not in meta
    # Appending keeps the old lines (a torn last line stays on its own line, and is skipped).
    with open(v.path / "log.jsonl", "a", encoding="utf-8") as f:
        f.write('{"stage": "to')
    v.add_provenance("filter", {})
    again = Video3D.load(v.path).run_log
    assert again[:3] == lines and again[3]["stage"] == "filter" and again[3]["provenance"] == 2
    # A failed batch leaves the log as it was.
    with pytest.raises(RuntimeError), v.batch():
        v.add_provenance("segment", {}, run={"seconds": 1.0})
        raise RuntimeError("stop")
    assert Video3D.load(v.path).run_log == again
    with pytest.raises(ValueError, match="run"):
        v.add_provenance("x", {}, run={"f": object()})
    with pytest.raises(ValueError, match="host"):
        v.add_provenance("x", {}, run={"host": "elsewhere"})
    with pytest.raises(ValueError, match="stage"):
        v.log_run("", {})
    assert Video3D.load(v.path).run_log == again and len(Video3D.load(v.path).provenance) == 3


def test_segments(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=1)
    assert v.segments is None
    v.set_segments({"phones": [{"phone": "sil", "start": 0.0, "end": 0.1}]})
    assert Video3D.load(v.path).segments["phones"][0]["phone"] == "sil"
    with pytest.raises(ValueError, match="segments"):
        v.set_segments({"bad": float("nan")})


# --------------------------------------------------------------------------------------
# Meshes


def test_mesh_posed_applies_the_inverse_pose(tmp_path, ellipsoid):
    pytest.importorskip("facesynth.mesh", reason="map_to_mesh lands with the representation work")
    v = _video(tmp_path, ellipsoid, frames=1)
    d, w, t = _maps(0)
    T = _rigid(3)
    v.set_pose(0, T)
    stored = v.mesh(0)
    posed = v.mesh(0, posed=True)
    np.testing.assert_allclose(posed.vertices, (np.linalg.inv(T) @ np.c_[stored.vertices, np.ones(len(stored.vertices))].T).T[:, :3], atol=1e-9)
    # the stored mesh's vertices lie on the map's rays: x = c + D v
    rays = ellipsoid.rays(SHAPE).reshape(-1, 3).astype(np.float64)
    pts = ellipsoid.centre + d.reshape(-1, 1) * rays
    valid = np.isfinite(pts).all(axis=1)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(pts[valid]).query(stored.vertices)
    assert dist.max() < 1e-3


# --------------------------------------------------------------------------------------
# Audio


def test_audio(tmp_path, ellipsoid):
    audio = pytest.importorskip("facesynth.audio", reason="the speech helper's WAV module")
    v = _video(tmp_path, ellipsoid, frames=1)
    assert v.audio is None
    t = np.arange(4800) / 48000
    samples = (0.5 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)[:, None]
    v.set_audio(samples, 48000)
    got, rate = Video3D.load(v.path).audio
    assert rate == 48000 and got.shape == (4800, 1)
    np.testing.assert_allclose(got, samples, atol=1 / 32767)
    wav = tmp_path / "x.wav"
    audio.write_wav(wav, np.zeros((100, 2), np.float32), 16000)
    v.set_audio_file(wav)
    got, rate = Video3D.load(v.path).audio
    assert rate == 16000 and got.shape == (100, 2)


def test_set_audio_file_refuses_non_wav(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=1)
    (tmp_path / "x.wav").write_bytes(b"not a wav file at all")
    with pytest.raises(ValueError, match="not a WAV"):
        v.set_audio_file(tmp_path / "x.wav")
    assert not (v.path / "audio.wav").exists() and Video3D.load(v.path).meta["audio"] is None


# --------------------------------------------------------------------------------------
# Previews


def test_previews(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=2)
    written = v.write_previews(tmp_path / "prev")
    assert [p.name for p in written] == ["000000_depth.png", "000000_texture.png", "000001_depth.png", "000001_texture.png"]
    d, _, t = _maps(0)
    grey = cv2.imread(str(written[0]), cv2.IMREAD_UNCHANGED)
    assert grey.dtype == np.uint8 and grey.shape == SHAPE
    assert (grey[np.isnan(d)] == 0).all() and (grey[np.isfinite(d)] >= 1).all()
    assert grey[np.unravel_index(np.nanargmax(d), d.shape)] == 255
    # sRGB encoding against OpenCV-independent skimage? use the IEC formula on a few values
    rgb = cv2.imread(str(written[1]), cv2.IMREAD_UNCHANGED)[..., ::-1]
    expected = np.where(t <= 0.0031308, 12.92 * t, 1.055 * t.astype(np.float64) ** (1 / 2.4) - 0.055) * 255
    assert np.abs(rgb.astype(float) - expected).max() <= 0.5 + 1e-6
    g, c = v.preview(1, depth_range=(0.0, 200.0))
    assert g.dtype == np.uint8 and c.shape == SHAPE + (3,)


# --------------------------------------------------------------------------------------
# Validation


def test_bad_arrays_name_the_argument(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=1)
    d, w, t = _maps(0)
    cases = [
        ((0, np.nan_to_num(d).astype(np.int32), w, t), {}, "displacement.*float"),
        ((0, d[:, :5], w, t), {}, r"displacement.*\(H, W\)"),
        ((0, d, w.astype(bool), t), {}, "confidence.*float"),
        ((0, d, w * 2, t), {}, r"confidence.*\[0, 1\]"),
        ((0, d, np.full_like(w, np.nan), t), {}, "confidence.*finite"),
        ((0, d, w, t[..., :2]), {}, r"texture.*\(H, W, 3\)"),
        ((0, d, w, t.tolist()), {}, "texture.*numpy array"),
        ((0, np.full_like(d, np.inf), w, t), {}, "displacement.*inf"),
        ((0, d, w, np.full_like(t, np.inf)), {}, "texture.*inf"),
        ((5, d, w, t), {}, "i: expected a frame index in 0..1"),
        ((0, d, w, t), {"pose": np.ones((4, 4))}, "pose.*rigid"),
        ((0, d, w, t), {"pose": np.eye(3)}, "pose.*4x4"),
        ((0, d, w, t), {"time": float("nan")}, "time"),
    ]
    before = (v.path / "meta.json").read_bytes()
    frame_before = v.frame_path(0).read_bytes()
    for args, kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            v.write_frame(*args, **kwargs)
    assert (v.path / "meta.json").read_bytes() == before
    assert v.frame_path(0).read_bytes() == frame_before
    assert _files(v.path) == ["frames", "frames/000000.exr", "meta.json"]
    with pytest.raises(IndexError):
        v.displacement(3)
    with pytest.raises(ValueError, match="poses"):
        v.set_poses(np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="settings"):
        v.add_provenance("x", {"f": object()})


def test_create_arguments_and_overwrite(tmp_path, ellipsoid):
    with pytest.raises(ValueError, match="ellipsoid"):
        Video3D.create(tmp_path / "a", ellipsoid=None, shape=SHAPE)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fps"):
        Video3D.create(tmp_path / "a", ellipsoid=ellipsoid, shape=SHAPE, fps=0)
    with pytest.raises(ValueError, match="shape"):
        Video3D.create(tmp_path / "a", ellipsoid=ellipsoid, shape=(1, 5))
    assert not (tmp_path / "a").exists()
    v = _video(tmp_path, ellipsoid, frames=2)
    with pytest.raises(FileExistsError):
        Video3D.create(v.path, ellipsoid=ellipsoid, shape=SHAPE)
    v2 = Video3D.create(v.path, ellipsoid=ellipsoid, shape=(4, 4), overwrite=True)
    assert len(Video3D.load(v2.path)) == 0 and _files(v2.path) == ["frames", "meta.json"]
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("...")
    with pytest.raises(ValueError, match="not a 3D video"):
        Video3D.create(tmp_path / "precious", ellipsoid=ellipsoid, shape=SHAPE, overwrite=True)
    assert (tmp_path / "precious" / "thesis.tex").exists()
    (tmp_path / "empty").mkdir()
    Video3D.create(tmp_path / "empty", ellipsoid=ellipsoid, shape=SHAPE)
    assert sorted(os.listdir(tmp_path)) == ["empty", "precious", "v"]  # no staging leftovers


# --------------------------------------------------------------------------------------
# Loading damaged folders


def _edit_meta(path, change):
    meta = json.loads((path / "meta.json").read_text())
    change(meta)
    (path / "meta.json").write_text(json.dumps(meta))


def test_newer_schema_version_is_a_format_error(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=1)
    _edit_meta(v.path, lambda m: m.update(version=2))
    with pytest.raises(FormatError, match=r"meta.json: schema version 2 is newer than this facesynth reads \(version 1\)"):
        Video3D.load(v.path)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda m: m.update(schema="other"), "schema"),
        (lambda m: m.update(version="1"), "version"),
        (lambda m: m.pop("ellipsoid"), "ellipsoid"),
        (lambda m: m["ellipsoid"].update(radii=[0, 1, 1]), "ellipsoid is invalid"),
        (lambda m: m.update(resolution=[12]), "resolution"),
        (lambda m: m.update(fps=-1), "fps"),
        (lambda m: m["frames"][0].update(index=4), r"frames\[0\] has index 4"),
        (lambda m: m["frames"][0].update(pose=[[1, 0], [0, 1]]), r"frames\[0\].pose"),
        (lambda m: m["frames"][0].update(file="../../etc/passwd"), r"frames\[0\].file"),
        (lambda m: m["frames"][0].update(time=None), r"frames\[0\].time"),
    ],
)
def test_inconsistent_meta_is_a_format_error(tmp_path, ellipsoid, change, match):
    v = _video(tmp_path, ellipsoid, frames=1)
    _edit_meta(v.path, change)
    with pytest.raises(FormatError, match=match):
        Video3D.load(v.path)


def test_missing_or_corrupt_meta(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid, frames=1)
    (v.path / "meta.json").write_text('{"schema": "facesynth.video3d", ')
    with pytest.raises(FormatError, match="meta.json: not valid JSON"):
        Video3D.load(v.path)
    (v.path / "meta.json").unlink()
    with pytest.raises(FormatError, match="meta.json: missing"):
        Video3D.load(v.path)
    with pytest.raises(FileNotFoundError):
        Video3D.load(tmp_path / "nowhere")


def test_missing_or_damaged_frames(tmp_path, ellipsoid):
    v = _video(tmp_path, ellipsoid)
    v.verify()
    (v.path / "frames/000001.exr").unlink()
    data = (v.path / "frames/000002.exr").read_bytes()
    (v.path / "frames/000002.exr").write_bytes(data[: len(data) // 3])
    v = Video3D.load(v.path)  # loading reads meta.json only
    np.testing.assert_array_equal(v.displacement(0), _maps(0)[0])
    with pytest.raises(FormatError, match="000001.exr: frame 1 is listed in meta.json but its file is missing"):
        v.displacement(1)
    with pytest.raises(FormatError, match="000002.exr"):
        v.texture(2)
    with pytest.raises(FormatError, match=r"2 bad frame file\(s\).*000001.exr: missing.*000002.exr"):
        v.verify()
    with pytest.raises(FormatError, match=r"1 bad frame file\(s\).*000001.exr: missing"):
        v.verify(pixels=False)  # headers only: the truncated file's header is intact
    facesynth.write_exr(v.path / "frames/000001.exr", {"D": np.zeros(SHAPE, np.float32)})
    with pytest.raises(FormatError, match="lacks channel"):
        v.frame(1)
    with pytest.raises(FormatError, match="lacks channel"):
        v.verify()


# --------------------------------------------------------------------------------------
# Atomicity


def test_a_failure_mid_way_leaves_the_previous_state(tmp_path, ellipsoid):
    v = Video3D.create(tmp_path / "v", ellipsoid=ellipsoid, shape=SHAPE)
    frames = [_maps(0), _maps(1), (_maps(2)[0], _maps(2)[1], np.zeros((3, 3, 3), np.float32))]
    with pytest.raises(ValueError, match="texture"):
        for i, maps in enumerate(frames):
            v.write_frame(i, *maps)
    # frames 0 and 1 were each committed; the bad third left nothing behind
    assert _files(v.path) == ["frames", "frames/000000.exr", "frames/000001.exr", "meta.json"]
    assert len(v) == 2 and len(Video3D.load(v.path)) == 2

    before_meta = (v.path / "meta.json").read_bytes()
    before_frame = (v.path / "frames/000001.exr").read_bytes()
    with pytest.raises(ValueError, match="texture"):
        with v.batch():
            v.write_frame(1, *_maps(7))  # a replacement...
            v.write_frame(2, *_maps(8))  # ...and a new frame, readable within the batch
            np.testing.assert_array_equal(v.displacement(2), _maps(8)[0])
            assert len(v) == 3
            v.write_frame(3, *frames[2])
    assert (v.path / "meta.json").read_bytes() == before_meta
    assert (v.path / "frames/000001.exr").read_bytes() == before_frame
    assert _files(v.path) == ["frames", "frames/000000.exr", "frames/000001.exr", "meta.json"]
    assert len(v) == 2
    np.testing.assert_array_equal(v.displacement(1), _maps(1)[0])

    with v.batch():
        v.write_frame(2, *_maps(8))
        v.set_pose(2, _rigid(4))
        v.add_provenance("build", {})
        assert (v.path / "meta.json").read_bytes() == before_meta  # nothing committed yet
    loaded = Video3D.load(v.path)
    assert len(loaded) == 3 and loaded.provenance[-1]["stage"] == "build"
    np.testing.assert_array_equal(loaded.pose(2), _rigid(4))
    assert not [p for p in _files(v.path) if ".tmp-" in p]


def test_a_failing_exr_write_leaves_no_partial_file(tmp_path, ellipsoid, monkeypatch):
    v = _video(tmp_path, ellipsoid, frames=1)
    before = (v.path / "meta.json").read_bytes()

    def broken(path, channels, **kwargs):
        with open(path, "wb") as f:
            f.write(b"\x76\x2f\x31\x01 half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(facesynth.video._core, "write_exr", broken)
    with pytest.raises(OSError, match="No space"):
        v.write_frame(1, *_maps(1))
    assert (v.path / "meta.json").read_bytes() == before
    assert _files(v.path) == ["frames", "frames/000000.exr", "meta.json"]
    assert len(v) == 1


# --------------------------------------------------------------------------------------
# Parallel writes


@pytest.mark.parametrize("half, compression", [(False, "zip"), (True, "zip"), (True, "rle")])
def test_frame_writer_writes_what_write_frame_writes(tmp_path, ellipsoid, half, compression):
    serial = Video3D.create(tmp_path / "s", ellipsoid=ellipsoid, shape=SHAPE)
    for i in range(6):
        serial.write_frame(i, *_maps(i), time=0.1 * i, half=half, compression=compression)
    par = Video3D.create(tmp_path / "p", ellipsoid=ellipsoid, shape=SHAPE)
    with par.frame_writer(workers=3, half=half, compression=compression) as out:
        futures = [out.write(i, *_maps(i), time=0.1 * i) for i in range(6)]
        assert len(par) == 6  # listed at once, committed at the end
    assert all(f.done() for f in futures)
    par = Video3D.load(par.path)
    assert len(par) == 6 and np.allclose(par.times, 0.1 * np.arange(6))
    for i in range(6):
        assert (par.frame_path(i).read_bytes() == serial.frame_path(i).read_bytes()), i
        d, w, t = _maps(i)
        np.testing.assert_array_equal(par.displacement(i), d)  # D is always float32
        if half:
            np.testing.assert_array_equal(par.texture(i), t.astype(np.float16).astype(np.float32))
            np.testing.assert_array_equal(par.confidence(i), w.astype(np.float16).astype(np.float32))
            assert exr_types(par.frame_path(i)) == {"B": "half", "D": "float", "G": "half", "R": "half", "W": "half"}
        else:
            np.testing.assert_array_equal(par.texture(i), t)
        assert facesynth.exr_info(par.frame_path(i))["compression"] == compression
    if half and cv2.haveImageReader(str(par.frame_path(0))):
        bgr = cv2.imread(str(par.frame_path(0)), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(bgr[..., ::-1], _maps(0)[2].astype(np.float16).astype(np.float32))
    assert not [p for p in _files(par.path) if ".tmp-" in p]


def exr_types(path):
    return facesynth.exr_info(path)["channels"]


def test_frame_writer_commits_nothing_when_a_write_fails(tmp_path, ellipsoid, monkeypatch):
    v = _video(tmp_path, ellipsoid, frames=2)
    before = (v.path / "meta.json").read_bytes()
    real = facesynth.video._core.write_exr
    calls = []

    def flaky(path, channels, **kwargs):
        calls.append(path)
        if len(calls) == 3:
            with open(path, "wb") as f:
                f.write(b"\x76\x2f\x31\x01 half")
            raise OSError(28, "No space left on device")
        real(path, channels, **kwargs)

    monkeypatch.setattr(facesynth.video._core, "write_exr", flaky)
    with pytest.raises(OSError, match="No space"):
        with v.frame_writer(workers=2) as out:
            for i in range(2, 7):
                out.write(i, *_maps(i))
    assert (v.path / "meta.json").read_bytes() == before
    assert len(v) == 2 and len(Video3D.load(v.path)) == 2
    assert _files(v.path) == ["frames", "frames/000000.exr", "frames/000001.exr", "meta.json"]


def test_frame_writer_checks_frames_at_once(tmp_path, ellipsoid):
    v = Video3D.create(tmp_path / "v", ellipsoid=ellipsoid, shape=SHAPE)
    with pytest.raises(ValueError, match="confidence"):
        with v.frame_writer() as out:
            out.write(0, *_maps(0))
            d, w, t = _maps(1)
            out.write(1, d, w + 2, t)
    assert len(v) == 0 and len(Video3D.load(v.path)) == 0
    assert not [p for p in _files(v.path) if ".tmp-" in p]
    with pytest.raises(ValueError, match="workers"):
        with v.frame_writer(workers=0):
            pass
