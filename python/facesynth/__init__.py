"""facesynth: speech-driven 3D face synthesis from 3D video.

Implements Ypsilos, Hilton, Turkmani and Jackson, "Speech-driven Face Synthesis from 3D
Video": the ellipsoidal displacement-map representation, rigid registration, filtering,
hybrid shape + colour optical flow, viseme segmentation and concatenative synthesis, with a
virtual capture rig that provides inputs and their ground truth.

Kernels run in Rust without the GIL; input arrays must not be changed by another thread
while a call is running.
"""

from __future__ import annotations

import os as _os

from . import _core
from ._core import ConvergenceError, FormatError, get_num_threads, set_num_threads
from .ellipsoid import Ellipsoid

# The kernels' worker pool does not survive fork(); a forked child builds a fresh one.
_os.register_at_fork(after_in_child=_core._after_fork_in_child)

__version__: str = _core.__version__

__all__ = [
    "ConvergenceError",
    "Ellipsoid",
    "FormatError",
    "__version__",
    "get_num_threads",
    "set_num_threads",
]

# Each section imports its stage's public names and adds them to __all__ beside the import.
# --- representation (issue 2) ---
from .mapping import displacement_map, displacement_map_from_points, fuse_maps  # noqa: E402
from .mesh import map_to_mesh, texture_image  # noqa: E402

__all__ += ["displacement_map", "displacement_map_from_points", "fuse_maps", "map_to_mesh", "texture_image"]
# --- io / Video3D (issue 2) ---
from ._core import exr_info, read_exr, read_png, write_exr, write_png  # noqa: E402
from .video import Frame, Video3D  # noqa: E402

__all__ += ["Frame", "Video3D", "exr_info", "read_exr", "read_png", "write_exr", "write_png"]
# --- flow and warping (issue 6) ---
from .flow import hybrid_flow, matching_quality  # noqa: E402
from .warp import backward_warp, forward_warp  # noqa: E402

__all__ += ["backward_warp", "forward_warp", "hybrid_flow", "matching_quality"]
# --- speech (issue 7) ---
from .audio import load_audio, read_wav, write_wav  # noqa: E402
from .segment import AlignmentError, AlignmentWarning, Segments, align_speech, segment_video  # noqa: E402

__all__ += [
    "AlignmentError",
    "AlignmentWarning",
    "Segments",
    "align_speech",
    "load_audio",
    "read_wav",
    "segment_video",
    "write_wav",
]
# --- temporal processing (issue 5) ---
from .filter import fill_holes, filter_video, smooth  # noqa: E402
from .register import (  # noqa: E402
    IcpResult,
    PoseErrors,
    icp,
    nose_tip,
    pose_errors,
    register_sequence,
    register_video,
    resample_map,
    smooth_trajectory,
    stability_weights,
    upper_face_mask,
)

__all__ += [
    "IcpResult",
    "PoseErrors",
    "fill_holes",
    "filter_video",
    "icp",
    "nose_tip",
    "pose_errors",
    "register_sequence",
    "register_video",
    "resample_map",
    "smooth",
    "smooth_trajectory",
    "stability_weights",
    "upper_face_mask",
]
# --- build (issue 4) ---
from .build import build_video, project_texture  # noqa: E402
from .capture import Camera, RawCapture  # noqa: E402

__all__ += ["Camera", "RawCapture", "build_video", "project_texture"]
# --- synthesis (issue 8) ---
from .library import VisemeLibrary  # noqa: E402
from .synthesis import blend_weight, frame_weights, synthesize, synthesize_maps, viseme_timeline  # noqa: E402

from .evaluate import evaluate_heldout  # noqa: E402

__all__ += ["VisemeLibrary", "blend_weight", "evaluate_heldout", "frame_weights", "synthesize", "synthesize_maps",
            "viseme_timeline"]  # fmt: skip
# --- rendering and export (issue 8) ---
from .export import animate_mesh, export_meshes, export_vertices_npy  # noqa: E402
from .render import render_frame, render_video  # noqa: E402

__all__ += ["animate_mesh", "export_meshes", "export_vertices_npy", "render_frame", "render_video"]
# --- batch (issue 9) ---
from .batch import BatchSettings, run_batch  # noqa: E402

__all__ += ["BatchSettings", "run_batch"]
