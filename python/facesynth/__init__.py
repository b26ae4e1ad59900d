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

# --- representation (issue 2) ---
# --- io / Video3D (issue 2) ---
from ._core import exr_info, read_exr, read_png, write_exr, write_png
from .video import Frame, Video3D
# --- flow and warping (issue 6) ---
# --- speech (issue 7) ---
from .audio import load_audio, read_wav, write_wav
from .segment import AlignmentError, AlignmentWarning, Segments, align_speech
# --- temporal processing (issue 5) ---
# --- build (issue 4) ---
from .build import build_video, project_texture
from .capture import Camera, RawCapture
# --- synthesis (issue 8) ---

__all__ = [
    # --- speech (issue 7) ---
    "AlignmentError",
    "AlignmentWarning",
    "Segments",
    "align_speech",
    "load_audio",
    "read_wav",
    "write_wav",
    # --- build (issue 4) ---
    "Camera",
    "RawCapture",
    "build_video",
    "project_texture",
    # ---
    "ConvergenceError",
    "Ellipsoid",
    "FormatError",
    "Frame",
    "Video3D",
    "__version__",
    "exr_info",
    "get_num_threads",
    "read_exr",
    "read_png",
    "set_num_threads",
    "write_exr",
    "write_png",
]
