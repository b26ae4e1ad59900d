"""Synthetic visemes for the synthesis tests: known translations of one smooth image.

Viseme i is the image I translated by s_i, V_i(x) = I(x - s_i); the content at x in V_i is at
x - s_i in V_0 = I, so F_i0 = -s_i everywhere (an exact, constant field).
"""

from __future__ import annotations

import numpy as np

import facesynth

SHAPE = (64, 80)
ELLIPSOID = facesynth.Ellipsoid([0, 0, 0], np.eye(3), [75, 115, 95])
#: (sx, sy) of each viseme present (others are filled by the library's fallback).
SHIFTS = {0: (0.0, 0.0), 1: (3.0, -2.0), 10: (-2.5, 4.0), 4: (1.25, 1.5)}


def pattern(shape=SHAPE, shift=(0.0, 0.0)):
    """(D (H, W) around 100 mm, T (H, W, 3)) of the smooth image translated by ``shift``."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = x - shift[0], y - shift[1]
    D = 100.0 + 3.0 * np.sin(2 * np.pi * u / 23.0) * np.cos(2 * np.pi * v / 29.0)
    T = np.stack([0.5 + 0.2 * np.sin(2 * np.pi * (u / 19.0 + v / 31.0)),
                  0.5 + 0.2 * np.cos(2 * np.pi * (u / 27.0 - v / 17.0)),
                  0.4 + 0.1 * np.sin(2 * np.pi * v / 21.0)], axis=-1)  # fmt: skip
    return D.astype(np.float32), T.astype(np.float32)


def library(shifts=SHIFTS, shape=SHAPE):
    visemes = {}
    for i, (sx, sy) in shifts.items():
        D, T = pattern(shape, (sx, sy))
        F = np.empty(shape + (2,), np.float32)
        F[..., 0], F[..., 1] = -sx, -sy
        visemes[i] = (D, np.ones(shape, np.float32), T, F)
    return facesynth.VisemeLibrary.from_visemes(visemes, ellipsoid=ELLIPSOID)


def segments(seq):
    """Contiguous viseme segments from [(viseme, duration), ...] starting at 0."""
    out, t = [], 0.0
    for v, d in seq:
        out.append({"viseme": v, "start": t, "end": t + d})
        t += d
    return out
