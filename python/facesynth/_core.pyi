# Hand-written stubs for the Rust extension, checked by `python -m mypy.stubtest facesynth._core`.
# Each kernel module has its own section; keep edits inside your section.
import numpy as np
from numpy.typing import NDArray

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
# --- io ---
import os as _os
from collections.abc import Mapping as _Mapping, Sequence as _Sequence
from typing import Any as _Any

def write_exr(
    path: str | _os.PathLike[str],
    channels: _Mapping[str, NDArray[np.float32]] | _Sequence[tuple[str, NDArray[np.float32]]],
    *,
    compression: str = "zip",
    half: bool = False,
) -> None: ...
def read_exr(path: str | _os.PathLike[str]) -> dict[str, NDArray[np.float32]]: ...
def exr_info(path: str | _os.PathLike[str]) -> dict[str, _Any]: ...
def write_png(path: str | _os.PathLike[str], image: NDArray[np.uint8] | NDArray[np.uint16]) -> None: ...
def read_png(path: str | _os.PathLike[str]) -> NDArray[np.uint8] | NDArray[np.uint16]: ...
# --- render ---
# --- register ---
# --- filter ---
# --- flow ---
# --- warp ---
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
) -> tuple[NDArray[np.float32], NDArray[np.float32]]: ...
def camera_project(camera: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]: ...
def distance_to_edge(mask: NDArray[np.bool_]) -> NDArray[np.float32]: ...
# --- synth ---
