"""``facesynth register VIDEO``: rigid registration of every frame to the first (§3.1)."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "register",
        help="register every frame of a 3D video to its first (upper-face ICP)",
        description=(
            "Registers each frame's upper face to the previous frame, chains the motions, "
            "refines each against frame 0 (no drift), writes the poses to meta.json and "
            "resamples every map and texture into the reference pose. Atomic: on error the "
            "video is left as it was."
        ),
    )
    p.add_argument("video", help="3D video folder (meta.json + frames/)")
    p.add_argument("--method", choices=["point_to_plane", "point_to_point"], default="point_to_plane")
    p.add_argument("--max-iterations", type=int, default=50)
    p.add_argument("--tolerance", type=float, default=1e-4, help="convergence, mm (default 1e-4)")
    p.add_argument("--trim", type=float, default=1.0, help="fraction of pairs kept (default 1)")
    p.add_argument("--loss", choices=["huber", "l2", "tukey"], default="huber")
    p.add_argument("--max-distance", type=float, default=10.0, help="pair gate, mm (default 10)")
    p.add_argument("--mask", help="a .npy boolean (H, W) mask of the pixels to register "
                   "(default: the upper face and the nose down to its tip)")
    p.add_argument("--weighting", choices=["confidence", "stability", "none"], default="confidence",
                   help="weight each frame's points by its confidence W (default), by each pixel's steadiness "
                   "over the video (a second pass, twice the time), or not at all")
    p.add_argument("--gate", type=float, default=8.0,
                   help="register a frame again without any region whose residual exceeds this many robust "
                   "standard deviations (a blink; default 8)")
    p.add_argument("--no-gate", action="store_true", help="no second registration of non-rigid regions")
    p.add_argument("--smooth-window", type=int, metavar="FRAMES",
                   help="smooth the poses over time by a local quadratic fit over this many frames (odd; "
                   "assumes smooth head motion; default off)")
    p.add_argument("--no-resample", action="store_true", help="only write the poses")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..register import register_video
    from ..video import Video3D

    video = Video3D.load(args.video)
    mask = None
    if args.mask:
        mask = np.load(args.mask)
    results = register_video(
        video,
        mask=mask,
        weighting=None if args.weighting == "none" else args.weighting,
        resample=not args.no_resample,
        gate=None if args.no_gate else args.gate,
        smooth_window=args.smooth_window,
        progress=not args.quiet,
        method=args.method,
        max_iterations=args.max_iterations,
        tolerance=args.tolerance,
        trim=args.trim,
        loss=args.loss,
        max_distance=args.max_distance,
    )
    rms = [r.rms for r in results[1:]] or [0.0]
    unconverged = sum(not r.converged for r in results)
    print(
        f"registered {len(results)} frames of {args.video}: RMS median {np.median(rms):.3f} mm, "
        f"max {np.max(rms):.3f} mm; {unconverged} not converged"
    )
    return 0
