"""The README's demo, small: the whole pipeline on the virtual rig, measured against its truth."""

import facesynth
from facesynth.demo import run_pipeline_demo
from facesynth.render import probe


def test_pipeline_demo_on_the_rig(tmp_path):
    r = run_pipeline_demo(tmp_path / "demo", text="Hello.", shape=(128, 128), progress=False)
    video = facesynth.Video3D.load(r.video)
    assert len(video) == r.frames > 10
    info = probe(r.mp4)
    assert info["video"]["codec"] == "h264" and info["video"]["frames"] == r.frames
    assert info["audio"] is not None and abs(info["audio"]["duration"] - info["video"]["duration"]) < 0.2
    assert all(p.exists() for p in r.meshes)
    assert video.segments is not None
    # Bounds are loose (128 px maps, a 1 s capture); the stages' own tests hold the strict ones.
    assert r.shape_median_mm < 0.5
    assert r.rotation_error_deg < 0.5 and r.translation_error_mm < 0.5
    assert r.boundaries_within_40ms >= 0.5
