"""``facesynth demo OUT``: the pipeline on the built-in virtual rig, measured against its truth."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="virtual rig -> 3D video -> viseme library -> new speech synthesised, rendered, scored",
        description=(
            "A person of the virtual rig says the paper's sentence; the raw capture (three stereo "
            "units and colour cameras) is built into a 3D video, registered, filtered, segmented "
            "into visemes and made into a viseme library. The person then says 'Hello.' and a "
            "longer sentence in the rig's voice: both are synthesised (equations 6-9), rendered "
            "from three views into OUT/hello.mp4 and OUT/sentence.mp4 with the audio, and the "
            "sentence's meshes go to OUT/meshes. Prints each stage's accuracy against the rig's "
            "truth and the held-out scores of the sentence (the rig captures it too) against the "
            "cross-dissolve and nearest-viseme baselines. With --analytic, the representation "
            "alone on a built-in analytic head (fast)."
        ),
    )
    p.add_argument("out", help="output folder (created)")
    p.add_argument("--text", help="what the person says for the library (default: the paper's sentence)")
    p.add_argument("--new-text", help="the held-out sentence to synthesise (default: a Harvard sentence)")
    p.add_argument("--seed", type=int, default=0, help="which person of the rig (default 0)")
    p.add_argument("--size", type=int, default=256, help="map height and width in pixels (default 256)")
    p.add_argument("--analytic", action="store_true", help="only the representation, on an analytic head")
    p.add_argument("--frames", type=int, default=5, help="frames of the analytic demo (default 5)")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier demo in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.analytic:
        return _analytic(args)
    from ..demo import DEMO_TEXT, SENTENCE_TEXT, run_pipeline_demo

    r = run_pipeline_demo(
        args.out,
        text=args.text or DEMO_TEXT,
        new_text=args.new_text or SENTENCE_TEXT,
        seed=args.seed,
        shape=(args.size, args.size),
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    times = ", ".join(f"{k} {v:.1f} s" for k, v in r.seconds.items())
    mp4s = ", ".join(str(p) for p in r.mp4s.values())
    missing = f" ({len(r.missing_visemes)} visemes by fallback: {r.missing_visemes})" if r.missing_visemes else ""
    print(
        f"demo: {r.frames} captured frames ({r.shape[0]}x{r.shape[1]} maps) -> library {r.library}{missing}\n"
        f"  synthesised: {mp4s}; {len(r.meshes)} meshes in {r.meshes[0].parent if r.meshes else '-'}\n"
        f"  build: surface vs truth median {r.shape_median_mm:.3f} mm, p95 {r.shape_p95_mm:.3f} mm\n"
        f"  register: median error (ATE, best gauge) {r.rotation_ate_deg:.3f} deg, {r.translation_ate_mm:.3f} mm "
        f"(bounds 0.05 deg, 0.1 mm); in frame 0's gauge {r.rotation_error_deg:.3f} deg, "
        f"{r.translation_error_mm:.3f} mm; median RMS residual {r.registration_rms_mm:.3f} mm\n"
        f"  segment: {100 * r.boundaries_within_40ms:.0f}% of phone boundaries within 40 ms of eSpeak's\n"
        f"  held-out sentence against the rig's truth (lip errors in mm, sharpness 1 = as sharp as the truth):\n"
        f"{r.heldout_table}\n"
        f"  time: {times}; total {sum(r.seconds.values()):.1f} s ({sum(r.cpu_seconds.values()):.1f} CPU s)"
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
