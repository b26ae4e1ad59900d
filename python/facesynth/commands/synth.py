"""``facesynth synth LIBRARY AUDIO [--text ...] OUT``: a new 3D video from speech (§4.2)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "synth",
        help="synthesise a new 3D video of the library's person saying AUDIO (eqs. 6-9)",
        description=(
            "Aligns AUDIO (with --text: forced alignment; otherwise phone recognition), maps it "
            "to visemes, samples the timeline at --fps and makes every frame by equations 6-9: "
            "W(t), the aligning fields, warps of the two visemes and their blend, except where the "
            "two show surfaces that do not correspond (--occlusion). Writes a 3D video with the audio."
        ),
    )
    p.add_argument("library", type=Path, help="library folder (or a 3D video folder with library/)")
    p.add_argument("audio", type=Path, help="WAV file")
    p.add_argument("out", type=Path, help="new 3D video folder")
    p.add_argument("--text", help="transcript of AUDIO")
    p.add_argument("--fps", type=float, default=25.0, help="output frame rate (default 25)")
    p.add_argument("--method", choices=("paper", "dominance", "nearest", "crossfade"), default="paper")
    p.add_argument("--warp", choices=("backward", "forward"), default="backward",
                   help="backward warping at the output pixel (fast) or the paper's forward splat")  # fmt: skip
    p.add_argument("--lead", choices=("hold", "neutral"), default="hold",
                   help="before/after the first/last viseme: hold it, or blend from/to neutral")  # fmt: skip
    occl = p.add_mutually_exclusive_group()
    occl.add_argument("--occlusion", type=float, metavar="MM", default=5.0,
                      help="where the moved visemes' displacements differ by more than MM they show surfaces that do "
                           "not correspond (lips against the mouth's inside): take one, not their blend (default 5)")  # fmt: skip
    occl.add_argument("--literal", dest="occlusion", action="store_const", const=None,
                      help="the literal equations 6-9: blend everywhere (no --occlusion rule)")  # fmt: skip
    p.add_argument("--float32", action="store_true",
                   help="store the confidence and texture as float32 (default float16, D is always float32)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="replace an existing 3D video at OUT")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..library import VisemeLibrary
    from ..synthesis import synthesize

    if not args.audio.is_file():
        raise FileNotFoundError(f"{args.audio}: no audio file")
    start = time.perf_counter()
    lib = VisemeLibrary.load(args.library)
    video = synthesize(lib, args.audio, transcript=args.text, fps=args.fps, method=args.method, warp=args.warp,
                       lead=args.lead, occlusion=args.occlusion, half=not args.float32, out=args.out, overwrite=args.overwrite, progress=not args.no_progress)  # fmt: skip
    seconds = time.perf_counter() - start
    duration = len(video) / video.fps
    print(f"synth: {len(video)} frames ({duration:.2f} s of speech, {args.method}) in {seconds:.1f} s -> {video.path}")
    return 0
