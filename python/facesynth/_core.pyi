# Hand-written stubs for the Rust extension, checked by `python -m mypy.stubtest facesynth._core`.
# Each kernel module has its own section; keep edits inside your section.
import numpy as np
from numpy.typing import NDArray
from typing import Literal

__version__: str

class FormatError(ValueError): ...
class ConvergenceError(RuntimeError): ...

def set_num_threads(n: int) -> None: ...
def get_num_threads() -> int: ...
def _after_fork_in_child() -> None: ...

# --- ellipsoid ---
def ellipsoid_rays(
    ellipsoid: NDArray[np.float64], extent: tuple[float, float, float, float], shape: tuple[int, int]
) -> NDArray[np.float32]: ...
def ellipsoid_project(
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    shape: tuple[int, int],
    points: NDArray[np.float64],
) -> NDArray[np.float64]: ...

# --- mapping / fusion / mesh ---
def displacement_map_mesh(
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    shape: tuple[int, int],
    vertices: NDArray[np.float64],
    faces: NDArray[np.int64],
    confidence: NDArray[np.float32] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]: ...
def displacement_map_points(
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    shape: tuple[int, int],
    points: NDArray[np.float64],
    confidence: NDArray[np.float32] | None = None,
    *,
    radius_px: float = 1.5,
    sigma_px: float = 0.75,
    layer_mm: float = 4.0,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]: ...
def displacement_maps_fused(
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    shape: tuple[int, int],
    vertices: list[NDArray[np.float64]],
    faces: list[NDArray[np.int64]],
    confidences: list[NDArray[np.float32] | None] | None = None,
    *,
    combine: str = "max",
) -> tuple[NDArray[np.float32], NDArray[np.float32]]: ...
def fuse_maps(
    displacements: NDArray[np.float32], confidences: NDArray[np.float32], *, combine: str = "max"
) -> tuple[NDArray[np.float32], NDArray[np.float32]]: ...
def map_to_mesh_arrays(
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    displacement: NDArray[np.float32],
    confidence: NDArray[np.float32] | None = None,
    *,
    max_jump: float = 5.0,
    min_confidence: float = 0.0,
) -> tuple[
    NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]
]: ...
def texture_to_srgb8(texture: NDArray[np.float32]) -> NDArray[np.uint8]: ...
# --- io ---
import os as _os
from collections.abc import Mapping as _Mapping, Sequence as _Sequence
from typing import Any as _Any

def write_exr(
    path: str | _os.PathLike[str],
    channels: _Mapping[str, NDArray[np.float32] | NDArray[np.float16]] | _Sequence[tuple[str, NDArray[np.float32] | NDArray[np.float16]]],
    *,
    compression: str = "zip",
    half: bool | _Sequence[str] | None = None,
    zip_level: int = 1,
) -> None: ...
def read_exr(path: str | _os.PathLike[str]) -> dict[str, NDArray[np.float32]]: ...
def exr_info(path: str | _os.PathLike[str]) -> dict[str, _Any]: ...
def write_png(path: str | _os.PathLike[str], image: NDArray[np.uint8] | NDArray[np.uint16]) -> None: ...
def read_png(path: str | _os.PathLike[str]) -> NDArray[np.uint8] | NDArray[np.uint16]: ...
# --- render ---
def render(
    vertices: NDArray[np.float64],
    faces: NDArray[np.int32],
    *,
    K: NDArray[np.float64],
    dist: NDArray[np.float64],
    R: NDArray[np.float64],
    t: NDArray[np.float64],
    size: tuple[int, int],
    attributes: NDArray[np.float32] | None = None,
    uv: NDArray[np.float32] | None = None,
    texture: NDArray[np.float32] | None = None,
    near: float = 1.0,
    cull_backfaces: bool = False,
    barycentric: bool = True,
) -> dict[str, NDArray[np.float32] | NDArray[np.int32]]: ...
def pixel_rays(K: NDArray[np.float64], dist: NDArray[np.float64], size: tuple[int, int]) -> NDArray[np.float32]: ...
def render_map(
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    displacement: NDArray[np.float32],
    texture: NDArray[np.float32],
    confidence: NDArray[np.float32] | None = None,
    *,
    K: NDArray[np.float64],
    R: NDArray[np.float64],
    t: NDArray[np.float64],
    size: tuple[int, int],
    light: NDArray[np.float64] | None = None,
    ambient: float = 0.25,
    srgb: bool = True,
    max_jump: float = 5.0,
    min_confidence: float = 0.0,
    near: float = 1.0,
) -> NDArray[np.uint8] | NDArray[np.float32]: ...
# --- register ---
from typing import Any as _Any

def icp_maps(
    reference: NDArray[np.float32],
    moving: NDArray[np.float32],
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    init: NDArray[np.float64],
    *,
    mask: NDArray[np.bool_] | None = None,
    method: str = "point_to_plane",
    max_iterations: int = 50,
    tolerance: float = 1e-4,
    trim: float = 1.0,
    loss: str = "huber",
    loss_scale: float = 3.0,
    max_distance: float = 10.0,
    weights: NDArray[np.float32] | None = None,
    normal_sigma: float = 0.7,
) -> dict[str, _Any]: ...
def resample_map(
    moving: NDArray[np.float32],
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    transform: NDArray[np.float64],
    *,
    channels: NDArray[np.float32] | None = None,
    tolerance: float = 1e-4,
    max_iterations: int = 30,
) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]: ...
def map_normals(
    map: NDArray[np.float32], ellipsoid: NDArray[np.float64], extent: tuple[float, float, float, float]
) -> NDArray[np.float32]: ...

# --- filter ---
def smooth_stack(
    stack: NDArray[np.float32],
    sigma: tuple[float, float, float],
    *,
    weights: NDArray[np.float32] | None = None,
    truncate: float = 4.0,
    mode: str = "reflect",
    min_weight: float = 0.5,
    out: NDArray[np.float32] | None = None,
) -> NDArray[np.float32]: ...
def fill_holes_mls(
    values: NDArray[np.float32],
    *,
    mask: NDArray[np.bool_] | None = None,
    ring: int = 4,
    degree: int = 2,
    max_hole: int = 0,
) -> tuple[NDArray[np.float32], int, int, int]: ...

# --- flow ---
def matching_quality(image: NDArray[np.float32], window: int) -> NDArray[np.float32]: ...
def hybrid_flow(
    D_p: NDArray[np.float32],
    T_p: NDArray[np.float32],
    D_q: NDArray[np.float32],
    T_q: NDArray[np.float32],
    *,
    window: int,
    fraction: float,
    shape_weight: float,
    search: int,
    levels: int,
    sigma: float,
    consistency: bool,
    refine: bool,
    refine_alpha: float,
    refine_iterations: int,
    refine_gradient: float = ...,
    refine_chroma: float = ...,
    refine_edge: float = ...,
    match_from: int | None = ...,
    refine_from: int | None = ...,
) -> NDArray[np.float32]: ...
# --- warp ---
def backward_warp(
    image: NDArray[np.float32],
    flow: NDArray[np.float32],
    *,
    border: str,
    cval: float,
    min_weight: float,
    out: NDArray[np.float32] | None = None,
) -> NDArray[np.float32]: ...
def forward_warp(
    image: NDArray[np.float32], flow: NDArray[np.float32], *, min_weight: float, max_gap: int, cval: float
) -> NDArray[np.float32]: ...
# --- texture ---
def texture_project(
    ellipsoid: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    displacement: NDArray[np.float32],
    images: list[NDArray[np.uint8]],
    cameras: NDArray[np.float64],
    *,
    depth_tolerance: float = 3.0,
    min_cos: float = 0.15,
    edge_ramp: float = 16.0,
    shading: float = 0.0,
    return_cosine: bool = False,
) -> tuple[NDArray[np.float32], ...]: ...
def texture_blend(
    textures: NDArray[np.float32],
    weights: NDArray[np.float32],
    radius2: NDArray[np.float32],
    gain: NDArray[np.float64],
    offset: NDArray[np.float64],
    vignetting: NDArray[np.float64],
) -> NDArray[np.float32]: ...
def decode_colour_image(data: bytes, path: str) -> NDArray[np.uint8]: ...
def camera_project(camera: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]: ...
def distance_to_edge(mask: NDArray[np.bool_]) -> NDArray[np.float32]: ...
# --- synth ---
def synthesize_frames(
    maps: NDArray[np.float32],
    flows: NDArray[np.float32],
    weights: NDArray[np.float32],
    *,
    warp: str = "backward",
    max_gap: int = 2,
    edge: float | None = None,
    occlusion: float | None = None,
    out: NDArray[np.float32] | None = None,
    out_flow: NDArray[np.float32] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]: ...
def synthesis_half_library(
    maps: NDArray[np.float32], flows: NDArray[np.float32]
) -> tuple[NDArray[np.float32], NDArray[np.float16], NDArray[np.float16]]: ...
def synthesize_frames_half(
    depth: NDArray[np.float32],
    rest: NDArray[np.float16],
    flows: NDArray[np.float16],
    weights: NDArray[np.float32],
    *,
    warp: str = "backward",
    edge: float | None = None,
    occlusion: float | None = None,
    confidence: bool = False,
    fields: bool = False,
    out_depth: NDArray[np.float32] | None = None,
    out_rest: NDArray[np.float16] | NDArray[np.float32] | None = None,
    out_flow: NDArray[np.float32] | None = None,
    simd: bool | Literal["wide", "narrow", "scalar"] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float16] | NDArray[np.float32], NDArray[np.float32] | None]: ...

# --- rig kernels ---
def rig_skin_points(
    model: NDArray[np.float64],
    table: NDArray[np.float64],
    state: NDArray[np.float64],
    material: NDArray[np.float64],
    sheet: NDArray[np.uint8],
) -> NDArray[np.float64]: ...
def rig_solve_skin(
    model: NDArray[np.float64],
    table: NDArray[np.float64],
    state: NDArray[np.float64],
    origin: tuple[float, float, float],
    d: NDArray[np.float64],
    e1: NDArray[np.float64],
    e2: NDArray[np.float64],
    m0: NDArray[np.float64],
    *,
    sheet: int,
    iters: int = 14,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]: ...
def rig_solve_skin_lattice(
    model: NDArray[np.float64],
    table: NDArray[np.float64],
    state: NDArray[np.float64],
    origin: tuple[float, float, float],
    d: NDArray[np.float64],
    e1: NDArray[np.float64],
    e2: NDArray[np.float64],
    m0: NDArray[np.float64],
    pixels: NDArray[np.int64],
    *,
    width: int,
    sheet: int,
    iters: int = 14,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]: ...
def rig_noise(
    key: int, shape: tuple[int, int], *, window: tuple[int, int, int, int] | None = None, uniform: bool = False
) -> NDArray[np.float32]: ...
def rig_sample_texture(texture: NDArray[np.float32], uv: NDArray[np.float64]) -> NDArray[np.float32]: ...
def rig_visible_from(
    camera: NDArray[np.float64], depth: NDArray[np.float32], points: NDArray[np.float64], tolerance: float
) -> NDArray[np.bool_]: ...
def rig_grid_faces(depth: NDArray[np.float32], *, max_jump: float = 4.0) -> NDArray[np.int32]: ...
def rig_stereo_measure(
    left: NDArray[np.float64],
    right: NDArray[np.float64],
    projector: NDArray[np.float64],
    depth: NDArray[np.float32],
    triangle: NDArray[np.int32],
    ray3: NDArray[np.float32],
    right_depth: NDArray[np.float32],
    projector_depth: NDArray[np.float32],
    normals: NDArray[np.float64],
    face_albedo: NDArray[np.float32],
    lid: NDArray[np.float32],
    local_range: NDArray[np.float32],
    blobs: NDArray[np.float32],
    correlated: NDArray[np.float32],
    *,
    window: tuple[int, int],
    blob_threshold: float,
    pixel_dropout: float,
    key: int,
    depth_noise: float,
    outlier_rate: float,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int32], NDArray[np.float32]]: ...
def rig_colour_image(
    albedo: NDArray[np.float32],
    triangle: NDArray[np.int32],
    rays: NDArray[np.float32],
    normals: NDArray[np.float64],
    response: NDArray[np.float32],
    lut: NDArray[np.uint8],
    *,
    offset: tuple[float, float, float],
    backdrop: tuple[float, float, float],
    shot_noise: float,
    read_noise: float,
    key: int,
) -> NDArray[np.uint8]: ...
