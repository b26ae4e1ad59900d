"""Same input, same output for any thread count: every kernel run with 1 and with 2 threads.

Each entry of ``CASES`` names a ``facesynth._core`` function and builds its arguments; the
result (arrays, dicts, tuples, or the bytes of the files it wrote) must be bitwise equal.
Kernels not built yet are skipped, so new kernels only need a line here.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import facesynth
from facesynth import _core

RNG_SEED = 1234


def _ellipsoid():
    return facesynth.Ellipsoid([1.0, -2.0, 3.0], np.eye(3), [75.0, 115.0, 95.0])


def _frame(shape=(97, 131)):
    rng = np.random.default_rng(RNG_SEED)
    planes = {n: (rng.standard_normal(shape) * 40).astype(np.float32) for n in "DWRGB"}
    planes["D"][rng.random(shape) < 0.1] = np.nan
    return planes


def _exr_bytes(tmp: Path, compression: str, half: bool) -> bytes:
    path = tmp / f"t-{compression}-{half}.exr"
    _core.write_exr(path, _frame(), compression=compression, half=half)
    return path.read_bytes()


def _exr_decode(tmp: Path) -> dict[str, np.ndarray]:
    path = tmp / "decode.exr"
    if not path.exists():
        _core.write_exr(path, _frame(), compression="piz")
    return dict(_core.read_exr(path))


def _png_bytes(tmp: Path) -> bytes:
    rng = np.random.default_rng(RNG_SEED)
    path = tmp / "t.png"
    _core.write_png(path, rng.integers(0, 65535, (61, 77, 3), dtype=np.uint16))
    return path.read_bytes()


def _sphere():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4, radius=90.0)
    rng = np.random.default_rng(RNG_SEED)
    vertices = m.vertices * (1 + 0.03 * rng.standard_normal((len(m.vertices), 1))) + [1.0, -2.0, 3.0]
    return vertices, np.asarray(m.faces, dtype=np.int64)


def _map_of_sphere(shape=(90, 120)):
    vertices, faces = _sphere()
    e = _ellipsoid()
    return _core.displacement_map_mesh(e.packed(), e.extent_radians, shape, vertices, faces)


def _points_map():
    vertices, _ = _sphere()
    e = _ellipsoid()
    conf = np.random.default_rng(RNG_SEED).random(len(vertices)).astype(np.float32)
    return _core.displacement_map_points(e.packed(), e.extent_radians, (48, 64), vertices, conf)


def _fused():
    maps = [_map_of_sphere()]
    d = np.stack([maps[0][0], maps[0][0] + 0.5, maps[0][0] - 0.25])
    rng = np.random.default_rng(RNG_SEED)
    w = np.stack([maps[0][1] * rng.random(maps[0][1].shape, dtype=np.float32) for _ in range(3)])
    return _core.fuse_maps(d, w)


def _mesh_arrays():
    d, w = _map_of_sphere()
    e = _ellipsoid()
    return _core.map_to_mesh_arrays(e.packed(), e.extent_radians, d, w)


def _smooth_maps(shape=(48, 64), seed=0):
    rng = np.random.default_rng(RNG_SEED + seed)
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]] / shape[1]
    d = (90 + 5 * np.sin(4 * xx + seed) * np.cos(3 * yy) + 0.1 * rng.standard_normal(shape)).astype(np.float32)
    d[rng.random(shape) < 0.05] = np.nan
    t = rng.random(shape, dtype=np.float32)
    return d, t


def _pose():
    T = np.eye(4)
    c, s = np.cos(0.02), np.sin(0.02)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [0.5, -0.3, 0.2]
    return T


def _flow(shape=(48, 64)):
    rng = np.random.default_rng(RNG_SEED)
    return (rng.standard_normal(shape + (2,)) * 1.5).astype(np.float32)


def _hybrid_flow():
    d_p, t_p = _smooth_maps()
    d_q, t_q = _smooth_maps(seed=1)
    return _core.hybrid_flow(
        np.nan_to_num(d_p, nan=90.0), t_p[..., None], np.nan_to_num(d_q, nan=90.0), t_q[..., None],
        window=5, fraction=0.5, shape_weight=0.5, search=3, levels=2, sigma=1.0,
        consistency=True, refine=True, refine_alpha=1.0, refine_iterations=5,
    )


CASES: dict[str, Callable[[Path], Any]] = {
    "map_normals": lambda tmp: _core.map_normals(_smooth_maps()[0], _ellipsoid().packed(), _ellipsoid().extent_radians),
    "resample_map": lambda tmp: _core.resample_map(
        _smooth_maps()[0], _ellipsoid().packed(), _ellipsoid().extent_radians, _pose(),
        channels=np.stack([_smooth_maps()[1]] * 3, axis=-1),
    ),
    "icp_maps": lambda tmp: {
        k: v for k, v in _core.icp_maps(
            _smooth_maps()[0], _smooth_maps(seed=1)[0], _ellipsoid().packed(), _ellipsoid().extent_radians, np.eye(4),
            max_iterations=10,
        ).items() if k not in ("time", "seconds", "elapsed")
    },
    "smooth_stack": lambda tmp: _core.smooth_stack(np.stack([_smooth_maps(seed=k)[0] for k in range(5)]), (1.5, 1.5, 1.0)),
    "fill_holes_mls": lambda tmp: _core.fill_holes_mls(_smooth_maps()[0][..., None]),
    "matching_quality": lambda tmp: _core.matching_quality(_smooth_maps()[1][..., None], 5),
    "hybrid_flow": lambda tmp: _hybrid_flow(),
    "backward_warp": lambda tmp: _core.backward_warp(_smooth_maps()[1][..., None], _flow(), border="replicate", cval=0.0, min_weight=0.5),
    "forward_warp": lambda tmp: _core.forward_warp(_smooth_maps()[1][..., None], _flow(), min_weight=0.5, max_gap=2, cval=0.0),
    "displacement_map_mesh": lambda tmp: _map_of_sphere(),
    "displacement_map_points": lambda tmp: _points_map(),
    "fuse_maps": lambda tmp: _fused(),
    "map_to_mesh_arrays": lambda tmp: _mesh_arrays(),
    "write_exr zip": lambda tmp: _exr_bytes(tmp, "zip", False),
    "write_exr piz": lambda tmp: _exr_bytes(tmp, "piz", False),
    "write_exr half": lambda tmp: _exr_bytes(tmp, "zip", True),
    "read_exr": _exr_decode,
    "write_png": _png_bytes,
    "ellipsoid_rays": lambda tmp: _core.ellipsoid_rays(
        _ellipsoid().packed(), _ellipsoid().extent_radians, (64, 96)
    ),
    "ellipsoid_project": lambda tmp: _core.ellipsoid_project(
        _ellipsoid().packed(),
        _ellipsoid().extent_radians,
        (64, 96),
        np.random.default_rng(RNG_SEED).standard_normal((500, 3)) * 100,
    ),
}

# The kernel function each case needs, to skip what is not built yet.
NEEDS = {
    "map_normals": "map_normals",
    "resample_map": "resample_map",
    "icp_maps": "icp_maps",
    "smooth_stack": "smooth_stack",
    "fill_holes_mls": "fill_holes_mls",
    "matching_quality": "matching_quality",
    "hybrid_flow": "hybrid_flow",
    "backward_warp": "backward_warp",
    "forward_warp": "forward_warp",
    "displacement_map_mesh": "displacement_map_mesh",
    "displacement_map_points": "displacement_map_points",
    "fuse_maps": "fuse_maps",
    "map_to_mesh_arrays": "map_to_mesh_arrays",
    "write_exr zip": "write_exr",
    "write_exr piz": "write_exr",
    "write_exr half": "write_exr",
    "read_exr": "read_exr",
    "write_png": "write_png",
    "ellipsoid_rays": "ellipsoid_rays",
    "ellipsoid_project": "ellipsoid_project",
}


def _assert_bitwise_equal(a: Any, b: Any, where: str) -> None:
    assert type(a) is type(b), where
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert a.tobytes() == b.tobytes(), f"{where}: values differ between thread counts"
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _assert_bitwise_equal(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            _assert_bitwise_equal(x, y, f"{where}[{k}]")
    else:
        assert a == b, where


@pytest.fixture
def restore_threads():
    yield
    facesynth.set_num_threads(0)


@pytest.mark.parametrize("case", sorted(CASES))
def test_one_and_two_threads_agree_bitwise(case, tmp_path, restore_threads):
    if not hasattr(_core, NEEDS[case]):
        pytest.skip(f"{NEEDS[case]} is not built yet")
    results = []
    for n in (1, 2):
        facesynth.set_num_threads(n)
        assert facesynth.get_num_threads() == n
        folder = tmp_path / f"threads{n}"
        folder.mkdir()
        results.append(CASES[case](folder))
    _assert_bitwise_equal(results[0], results[1], case)
