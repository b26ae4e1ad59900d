"""``facesynth demo OUT``: the pipeline on the built-in virtual rig, measured against its truth."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="virtual rig -> 3D video -> registered, filtered, segmented -> MP4 and meshes",
        description=(
            "A person of the virtual rig says a sentence; the raw capture (three stereo units and "
            "colour cameras) is built into a 3D video, registered, filtered, segmented into visemes "
            "and rendered from three views into OUT/demo.mp4 with the audio; meshes go to "
            "OUT/meshes. Prints each stage's accuracy against the rig's truth. With --analytic, the "
            "representation alone on a built-in analytic head (fast)."
        ),
    )
    p.add_argument("out", help="output folder (created)")
    p.add_argument("--text", help="what the person says (default: a short sentence)")
    p.add_argument("--seed", type=int, default=0, help="which person of the rig (default 0)")
    p.add_argument("--size", type=int, default=512, help="map height and width in pixels (default 512)")
    p.add_argument("--analytic", action="store_true", help="only the representation, on an analytic head")
    p.add_argument("--frames", type=int, default=5, help="frames of the analytic demo (default 5)")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier demo in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.analytic:
        return _analytic(args)
    from ..demo import DEMO_TEXT, run_pipeline_demo

    r = run_pipeline_demo(
        args.out,
        text=args.text or DEMO_TEXT,
        seed=args.seed,
        shape=(args.size, args.size),
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    times = ", ".join(f"{k} {v:.1f} s" for k, v in r.seconds.items())
    print(
        f"demo: {r.frames} frames ({r.shape[0]}x{r.shape[1]} maps) -> {r.mp4}, {len(r.meshes)} meshes in "
        f"{r.meshes[0].parent}\n"
        f"  build: surface vs truth median {r.shape_median_mm:.3f} mm, p95 {r.shape_p95_mm:.3f} mm\n"
        f"  register: median error {r.rotation_error_deg:.3f} deg, {r.translation_error_mm:.3f} mm; "
        f"median RMS residual {r.registration_rms_mm:.3f} mm\n"
        f"  segment: {100 * r.boundaries_within_40ms:.0f}% of phone boundaries within 40 ms of eSpeak's\n"
        f"  time: {times}"
    )
    return 0


def _analytic(args: argparse.Namespace) -> int:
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
