"""The virtual capture rig: people who speak, captured by three stereo units, with the truth.

Its speech comes from eSpeak NG (the optional ``rig`` extra), loaded only when the rig speaks.
"""

from __future__ import annotations

# --- person ---
# --- capture ---
from .capture import Calibration, Camera, Rig, Unit, load_rig, render
from .ply import read_ply, write_ply
from .simulate import CaptureSummary, CaptureTruth, simulate, true_flow

# --- speech ---

__all__ = [
    # --- person ---
    # --- capture ---
    "Calibration",
    "Camera",
    "CaptureSummary",
    "CaptureTruth",
    "Rig",
    "Unit",
    "load_rig",
    "read_ply",
    "render",
    "simulate",
    "true_flow",
    "write_ply",
    # --- speech ---
]
