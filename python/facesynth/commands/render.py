"""``facesynth render VIDEO OUT.mp4``: relit views of a 3D video side by side, with its audio."""

from __future__ import annotations

import argparse
from typing import Any


def parse_views(text: str) -> list[Any]:
    """``"front,left,30:10"`` -> ["front", "left", (30.0, 10.0)] (azimuth:elevation in degrees)."""
    views: list[Any] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            raise argparse.ArgumentTypeError(f"empty view in {text!r}")
        if ":" in part:
            try:
                az, el = (float(v) for v in part.split(":"))
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected AZIMUTH:ELEVATION in degrees, got {part!r}") from None
            views.append((az, el))
        else:
            views.append(part)
    return views


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "render",
        help="render a 3D video's meshes from several views, relit, to MP4 (H.264) with its audio",
        description=(
            "Draws each frame's textured mesh with facesynth's rasteriser from cameras around the "
            "ellipsoid's centre, relit with Lambert shading, views side by side, and writes an "
            "H.264 MP4 with the video's audio muxed in. The MP4 is written atomically."
        ),
    )
    p.add_argument("video", help="3D video folder (meta.json + frames/)")
    p.add_argument("out", help="the MP4 to write")
    p.add_argument("--views", type=parse_views, default=["front", "left", "right"],
                   help="comma-separated names (front, left, right, above, below) or AZ:EL degrees "
                        "(default front,left,right)")
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"),
                   help="size of each view, even numbers (default 480 640)")
    p.add_argument("--distance", type=float, default=600.0, help="camera distance from the centre in mm")
    p.add_argument("--light", type=float, nargs=3, default=(0.35, 0.45, 1.0), metavar=("X", "Y", "Z"),
                   help="direction towards the light in the ellipsoid's frame (v1, v2, v3)")
    p.add_argument("--no-relight", action="store_true", help="show the texture as captured")
    p.add_argument("--png", metavar="DIR", help="also write each frame as DIR/NNNNNN.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..render import render_video
    from ..video import Video3D

    video = Video3D.load(args.video)
    out = render_video(
        video,
        args.out,
        views=args.views,
        size=tuple(args.size),
        distance=args.distance,
        light=tuple(args.light),
        relight=not args.no_relight,
        png_folder=args.png,
        progress=not args.quiet,
    )
    audio = "with audio" if video.audio is not None else "no audio"
    print(f"rendered {len(video)} frames x {len(args.views)} views of {args.video} to {out} ({audio})")
    return 0
