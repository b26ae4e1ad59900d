"""``facesynth library VIDEO``: the viseme library of a segmented 3D video (§4.2)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "library",
        help="pick a frame per viseme and its flow to neutral -> VIDEO/library/",
        description=(
            "Builds the viseme library V_i = {D_i, T_i, F_i0} of a registered, filtered, segmented "
            "3D video: one frame per viseme (the middle of its longest segment, or the frame of "
            "strongest articulation), the neutral viseme from silence, and the hybrid flow of each "
            "viseme to the neutral one. Missing visemes are filled from similar mouth shapes."
        ),
    )
    p.add_argument("video", type=Path, help="3D video folder with segments.json")
    p.add_argument("--out", type=Path, help="library folder (default VIDEO/library)")
    p.add_argument("--choice", choices=("middle", "strongest"), default="middle",
                   help="frame standing for a viseme (default: the middle of its segment, as the paper)")  # fmt: skip
    p.add_argument("--neutral-frame", type=int, help="frame of the neutral viseme (default: middle of the longest silence)")
    p.add_argument("--flow-options", default="{}", help='JSON of hybrid_flow keyword arguments, e.g. \'{"refine": true}\'')
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..library import VisemeLibrary
    from ..video import Video3D

    try:
        options = json.loads(args.flow_options)
    except json.JSONDecodeError as err:
        raise ValueError(f"--flow-options: not JSON: {err}") from None
    if not isinstance(options, dict):
        raise ValueError("--flow-options: expected a JSON object")
    video = Video3D.load(args.video)
    lib = VisemeLibrary.from_video(video, choice=args.choice, neutral_frame=args.neutral_frame,
                                   flow_options=options, progress=not args.no_progress)  # fmt: skip
    out = lib.save(args.out or video.library_path)
    missing = ", ".join(str(i) for i in lib.missing) or "none"
    print(f"library: 17 visemes {lib.shape[0]}x{lib.shape[1]} ({args.choice}), missing (fallback): {missing} -> {out}")
    return 0
