"""``facesynth filter VIDEO``: spatio-temporal smoothing and hole filling (§3.2)."""

from __future__ import annotations

import argparse
from typing import Any


def _triple(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) == 1:
        parts *= 3
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected T,Y,X or one number, got {text!r}")
    return (parts[0], parts[1], parts[2])


def _window(text: str) -> tuple[int, int, int]:
    parts = [int(v) for v in text.lower().replace("x", ",").split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected T,N,M (odd sizes), got {text!r}")
    return (parts[0], parts[1], parts[2])


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "filter",
        help="smooth a registered 3D video over space and time, then fill its holes",
        description=(
            "NaN-aware spatio-temporal Gaussian smoothing of the registered shape, weighted by "
            "confidence, then moving-least-squares filling of shape and texture holes. "
            "Run after 'facesynth register'. Atomic: on error the video is left as it was."
        ),
    )
    p.add_argument("video", help="3D video folder (meta.json + frames/)")
    p.add_argument("--sigma", type=_triple, default=(1.0, 1.0, 1.0), help="T,Y,X in frames, pixels (default 1,1,1)")
    p.add_argument("--window", type=_window, help="T,N,M window (odd sizes) instead of --sigma")
    p.add_argument("--no-fill", action="store_true", help="smooth only")
    p.add_argument("--ring", type=int, default=4, help="ring of valid pixels per hole fit (default 4)")
    p.add_argument("--max-hole", type=int, help="leave holes larger than this many pixels")
    p.add_argument("--no-confidence", action="store_true", help="do not weight by the W channel")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..filter import filter_video
    from ..video import Video3D

    video = Video3D.load(args.video)
    filter_video(
        video,
        sigma=None if args.window else args.sigma,
        window=args.window,
        use_confidence=not args.no_confidence,
        fill=not args.no_fill,
        ring=args.ring,
        max_hole=args.max_hole,
        progress=not args.quiet,
    )
    entry = video.provenance[-1]
    print(f"filtered {len(video)} frames of {args.video}: {entry.get('filled_pixels', 0)} hole pixels filled")
    return 0
