"""The interim demo end to end, small: files written, round trip within the issue's bound."""

import json

import numpy as np
import trimesh

import facesynth
from facesynth.demo import analytic_head, run_demo


def test_demo_writes_video_meshes_and_previews(tmp_path):
    result = run_demo(tmp_path / "out", frames=2, shape=(96, 128))
    video = facesynth.Video3D.load(result.video)
    assert len(video) == 2 and video.shape == (96, 128)
    meta = json.loads((result.video / "meta.json").read_text())
    assert "demo" in json.dumps(meta["provenance"])
    assert all(p.exists() for p in result.meshes + result.previews)
    assert result.max_error_mm < 0.05
    # The stored map is the analytic head along each ray, to the mesh's discretisation.
    D = video.displacement(0)
    truth = analytic_head(video.ellipsoid.rays((96, 128)).reshape(-1, 3).astype(np.float64)).reshape(96, 128)
    assert np.nanmax(np.abs(D - truth)) < 0.5
    mesh = trimesh.load(result.meshes[0], process=False)
    assert len(mesh.faces) > 0
