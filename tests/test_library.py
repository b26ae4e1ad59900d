"""The viseme library: frame choice, neutral, flows, fallbacks, save/load, errors, CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from synth_cases import ELLIPSOID, SHAPE, library, pattern

import facesynth
from facesynth import FormatError, VisemeLibrary
from facesynth.cli import main
from facesynth.segment import Segments

S1 = np.array([2.0, -1.5])  # shift of viseme 1 (p, b, m) at full articulation
S10 = np.array([-1.5, 2.5])  # shift of viseme 10 (A)
PHONES = [("sil", 0.0, 0.24), ("m", 0.24, 0.40), ("aa", 0.40, 0.64), ("b", 0.64, 0.72), ("sil", 0.72, 0.88)]
# Articulation over each segment's frames (frames 6-9 are "m", 10-15 "aa", 16-17 "b").
RAMP = {6: 0.5, 7: 0.8, 8: 0.9, 9: 0.6, 10: 0.5, 11: 1.0, 12: 0.9, 13: 0.8, 14: 0.7, 15: 0.6, 16: 0.4, 17: 0.3}


def _shift(frame):
    if 6 <= frame <= 9 or 16 <= frame <= 17:
        return RAMP[frame] * S1
    if 10 <= frame <= 15:
        return RAMP[frame] * S10
    return np.zeros(2)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    v = facesynth.Video3D.create(tmp_path_factory.mktemp("lib") / "v", ellipsoid=ELLIPSOID, shape=SHAPE)
    seg = Segments(phones=[{"phone": p, "start": s, "end": e} for p, s, e in PHONES])
    with v.batch():
        for f in range(22):
            D, T = pattern(SHAPE, tuple(_shift(f)))
            v.write_frame(f, D, np.ones(SHAPE), T)
        v.set_segments(seg.to_dict())
    return v


def test_middle_frames_longest_occurrence_and_neutral(video):
    lib = VisemeLibrary.from_video(video)
    src = lib.sources
    assert src[0]["frame"] == 3 and src[0]["choice"] == "neutral"  # middle of the longest silence
    assert src[1]["frame"] == 8 and src[1]["occurrences"] == 2  # "m" (4 frames) beats "b" (2)
    assert src[1]["segment"] == [0.24, 0.40]
    assert src[10]["frame"] == 13
    assert np.array_equal(lib.displacement[10], video.displacement(13))
    assert np.array_equal(lib.texture[1], video.texture(8))
    assert np.all(lib.flow[0] == 0)
    # F_i0 by the hybrid flow: the content at x in V_i is at x - s_i in V_0.
    for v, frame in ((1, 8), (10, 13)):
        err = np.linalg.norm(lib.flow[v][10:-10, 10:-10] + _shift(frame), axis=-1)
        assert np.median(err) < 0.25, (v, np.median(err))
    # Fallbacks: 2 (f, v) -> 1 by mouth shape; 11 (e) -> 10; 4 (t, d) -> neutral.
    assert lib.sources[2]["fallback"] == {"from": 1, "rule": "similar mouth shape"}
    assert lib.sources[11]["fallback"]["from"] == 10
    assert lib.sources[4]["fallback"] == {"from": 0, "rule": "neutral"}
    assert np.array_equal(lib.displacement[4], lib.displacement[0])
    assert set(lib.missing) == set(range(17)) - {0, 1, 10}


def test_strongest_articulation_choice(video):
    lib = VisemeLibrary.from_video(video, choice="strongest", flow_options={"levels": 2})
    assert lib.sources[10]["frame"] == 11  # the ramp's peak, not the middle (13)
    assert lib.sources[1]["frame"] == 8
    assert lib.sources[10]["articulation_mm"] > 0
    assert lib.provenance[0]["settings"]["choice"] == "strongest"


def test_save_load_round_trip_standalone(video, tmp_path):
    lib = VisemeLibrary.from_video(video)
    lib.displacement[5, 3, 4] = np.nan  # NaN survives
    folder = lib.save(tmp_path / "library")
    meta = json.loads((folder / "library.json").read_text())
    assert meta["schema"] == "facesynth.library" and meta["shape"] == list(SHAPE)
    assert meta["visemes"][1]["frame"] == 8 and meta["missing"] == lib.missing
    moved = shutil.copytree(folder, tmp_path / "elsewhere" / "lib")
    shutil.rmtree(folder)
    back = VisemeLibrary.load(moved)
    for name in ("displacement", "confidence", "texture", "flow"):
        assert np.array_equal(getattr(back, name), getattr(lib, name), equal_nan=True), name
    assert back.sources == lib.sources and back.missing == lib.missing
    assert np.allclose(back.ellipsoid.packed(), lib.ellipsoid.packed())
    lib.save(moved)  # overwrite an existing library
    with pytest.raises(FileExistsError):
        lib.save(moved, overwrite=False)


def test_load_errors(tmp_path):
    lib = library()
    folder = lib.save(tmp_path / "lib")
    (folder / "visemes" / "00.exr").unlink()
    with pytest.raises(FormatError, match="neutral viseme 0 is missing"):
        VisemeLibrary.load(folder)
    with pytest.raises(FileNotFoundError, match="library.json"):
        VisemeLibrary.load(tmp_path)
    small = {i: (np.zeros((32, 40)), np.ones((32, 40)), np.zeros((32, 40, 3)), np.zeros((32, 40, 2))) for i in (0,)}
    other = VisemeLibrary.from_visemes(small, ellipsoid=ELLIPSOID).save(tmp_path / "small")
    lib.save(tmp_path / "lib2")
    shutil.copy(other / "visemes" / "03.exr", tmp_path / "lib2" / "visemes" / "03.exr")
    with pytest.raises(FormatError, match="shape"):
        VisemeLibrary.load(tmp_path / "lib2")


def test_from_video_errors(video, tmp_path):
    with pytest.raises(ValueError, match="silence"):
        VisemeLibrary.from_video(video, segments=Segments(phones=[{"phone": "m", "start": 0.0, "end": 0.88}]))
    bare = facesynth.Video3D.create(tmp_path / "bare", ellipsoid=ELLIPSOID, shape=SHAPE)
    D, T = pattern()
    bare.write_frame(0, D, np.ones(SHAPE), T)
    with pytest.raises(ValueError, match="segments.json"):
        VisemeLibrary.from_video(bare)
    with pytest.raises(ValueError, match="choice"):
        VisemeLibrary.from_video(video, choice="loudest")
    lib = VisemeLibrary.from_video(video, neutral_frame=20)
    assert lib.sources[0]["frame"] == 20


def test_cli_library(video, tmp_path, capsys):
    out = tmp_path / "cli-lib"
    assert main(["library", str(video.path), "--out", str(out), "--no-progress"]) == 0
    assert "missing (fallback)" in capsys.readouterr().out
    assert VisemeLibrary.load(out).sources[10]["frame"] == 13
    assert main(["library", str(tmp_path / "nothing")]) == 2
