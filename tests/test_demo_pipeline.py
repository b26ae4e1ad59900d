"""The README's demo, small: the whole system on the virtual rig, measured against its truth."""

import numpy as np
import trimesh

import facesynth
from facesynth.demo import run_pipeline_demo
from facesynth.render import probe


def test_pipeline_demo_on_the_rig(tmp_path):
    r = run_pipeline_demo(tmp_path / "demo", text="Hello, this is a face.", new_text="Hello, bob.", shape=(96, 96),
                          camera_size=(144, 180), view_size=(96, 128), progress=False)  # fmt: skip
    video = facesynth.Video3D.load(r.video)
    assert len(video) == r.frames > 10 and video.segments is not None
    lib = facesynth.VisemeLibrary.load(r.library)
    assert lib.shape == (96, 96) and lib.missing == r.missing_visemes
    for name in ("hello", "sentence"):
        synth = facesynth.Video3D.load(r.synthesised[name])
        info = probe(r.mp4s[name])
        assert info["video"]["codec"] == "h264" and info["video"]["frames"] == len(synth)
        assert info["video"]["width"] == 3 * 128  # three views side by side
        assert info["audio"] is not None and abs(info["audio"]["duration"] - info["video"]["duration"]) < 0.2
    assert len(r.meshes) == len(facesynth.Video3D.load(r.synthesised["sentence"]))
    assert len(trimesh.load(r.meshes[0], process=False).faces) > 0
    # Bounds are loose (96 px maps, a 1.5 s capture); the stages' own tests hold the strict ones.
    assert r.shape_median_mm < 0.5
    assert r.rotation_error_deg < 0.5 and r.translation_error_mm < 0.5
    assert r.boundaries_within_40ms >= 0.5
    scores = r.heldout
    assert set(scores) == {"paper", "paper, literal eqs. 6-9", "crossfade", "nearest"}
    assert all(np.isfinite(s["lve"]) and 0 < s["lve"] < 40 for s in scores.values())
    assert "| paper |" in r.heldout_table
