"""``facesynth build CAPTURE OUT``: a raw capture to a 3D video (paper §2.2)."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "build",
        help="raw capture -> 3D video (fused shape, colour-corrected texture)",
        description=(
            "Builds a 3D video from a raw capture folder: each unit's surface becomes a "
            "displacement map, the maps are fused by confidence (eq. 1), the colour cameras are "
            "projected into a texture map with a visibility test, side cameras are colour-matched "
            "to the central one (gain and offset per camera and channel) and the views blended. Writes OUT/meta.json, OUT/frames/*.exr "
            "and OUT/audio.wav."
        ),
    )
    p.add_argument("capture", metavar="CAPTURE", help="raw capture folder (rig.json, frames/, audio.wav)")
    p.add_argument("out", metavar="OUT", help="3D video folder to write")
    p.add_argument(
        "--skip-bad-frames",
        action="store_true",
        help="leave out frames with missing or corrupt files (logged) instead of stopping",
    )
    p.add_argument(
        "--resolution",
        nargs=2,
        type=int,
        metavar=("H", "W"),
        default=(512, 512),
        help="map size in pixels (default 512 512)",
    )
    p.add_argument("--workers", type=int, default=None, help="frames built at once (default: up to 4)")
    p.add_argument("--centre", default=None, help="unit (index or name) to colour-match the others to")
    p.add_argument(
        "--colour-fit",
        choices=("capture", "frame"),
        default="capture",
        help="one colour correction for the whole capture (default) or one per frame",
    )
    p.add_argument(
        "--vignetting",
        nargs="?",
        choices=("relative", "off", "joint"),
        const="joint",
        default="relative",
        help="vignetting model fitted on the overlaps: each side camera's relative to the central one's "
        "(default), none, or every camera's own ('joint', also plain --vignetting; needs overlaps seen "
        "at different image radii)",
    )
    p.add_argument(
        "--no-shading",
        action="store_true",
        help="do not fit and take out the view-dependent shading (darker at grazing view) before the gains",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing 3D video at OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import logging
    import time

    from ..build import build_video

    logging.basicConfig(level=logging.WARNING, format="facesynth build: %(levelname)s: %(message)s")
    centre: int | str | None = args.centre
    if isinstance(centre, str) and centre.isdigit():
        centre = int(centre)
    started = time.perf_counter()
    video = build_video(
        args.capture,
        args.out,
        shape=(args.resolution[0], args.resolution[1]),
        skip_bad_frames=args.skip_bad_frames,
        workers=args.workers,
        centre=centre,
        colour_fit=args.colour_fit,
        vignetting=args.vignetting,
        shading=not args.no_shading,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    seconds = time.perf_counter() - started
    skipped = len(video.provenance[-1].get("skipped", []))
    note = f", {skipped} bad frame(s) skipped" if skipped else ""
    print(
        f"built {len(video)} frames ({video.shape[0]}x{video.shape[1]} maps) into {args.out} "
        f"in {seconds:.1f} s{note}"
    )
    return 0
