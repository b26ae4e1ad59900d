"""``facesynth demo OUT``: the representation of §2.2 run on a built-in analytic head."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="map a built-in analytic head to a short 3D video, meshes and previews",
        description=(
            "Builds an analytic head (ellipsoid with nose, brows, cheeks, lips and chin, a "
            "procedural skin texture, an opening jaw), maps it to 512x512 displacement maps, "
            "writes OUT/video (a 3D video), OUT/previews (PNG) and OUT/meshes (PLY, OBJ), and "
            "prints the mesh -> map -> mesh round-trip error against trimesh's closest point."
        ),
    )
    p.add_argument("out", help="output folder (created)")
    p.add_argument("--frames", type=int, default=5, help="number of frames (default 5)")
    p.add_argument("--size", type=int, default=512, help="map height and width in pixels (default 512)")
    p.add_argument("--overwrite", action="store_true", help="replace the 3D video of an earlier demo in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..demo import run_demo

    result = run_demo(
        args.out,
        frames=args.frames,
        shape=(args.size, args.size),
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(
        f"demo: {result.frames} frames of {result.shape[0]}x{result.shape[1]} in {result.video}, "
        f"{len(result.meshes)} mesh files, {len(result.previews)} previews; round trip "
        f"max {result.max_error_mm:.2g} mm, rms {result.rms_error_mm:.2g} mm over "
        f"{result.checked_vertices} vertices (trimesh closest point); {result.seconds:.1f} s"
    )
    return 0
