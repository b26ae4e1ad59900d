"""``facesynth simulate OUT``: the virtual rig's raw capture of one person, with its truth."""

from __future__ import annotations

import argparse
from typing import Any


def parse_size(text: str) -> tuple[int, int]:
    """``"720x576"`` (width x height, as video sizes are written) -> (H, W)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 720x576, got {text!r}") from None
    if w < 32 or h < 32 or w > 8192 or h > 8192:
        raise argparse.ArgumentTypeError(f"impossible resolution {text!r}: each side must be 32..8192 pixels")
    return h, w


def parse_map(text: str) -> tuple[int, int]:
    """``"512x512"`` (width x height) -> (H, W) of the truth maps."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 512x512, got {text!r}") from None
    if w < 8 or h < 8 or w > 8192 or h > 8192:
        raise argparse.ArgumentTypeError(f"impossible map size {text!r}: each side must be 8..8192")
    return h, w


def positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {n}")
    return n


def add_rig_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=positive_int, help="capture only the first N frames of each take")
    p.add_argument("--size", type=parse_size, default=(576, 720), metavar="WxH",
                   help="camera resolution (default PAL 720x576)")
    p.add_argument("--map-size", type=parse_map, default=(512, 512), metavar="WxH",
                   help="resolution of the truth maps (default 512x512)")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate (default 25)")
    p.add_argument("--workers", type=positive_int, help="frames rendered at once (default: CPUs)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing capture")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="virtual rig -> raw capture (rig.json, audio, per-unit PLY + PNG) with truth/",
        description=(
            "Simulates the paper's capture rig: a procedural person (Person.random(SEED)) says "
            "TEXT with an eSpeak NG voice while three units (IR stereo + colour camera each) "
            "capture it at 25 Hz. Writes OUT/rig.json, audio.wav, transcript.txt, "
            "frames/NNNNNN/unitK.{ply,png} and truth/ (a 3D video of the true registered maps, "
            "poses.npy, phones.json, person.json)."
        ),
    )
    p.add_argument("out", metavar="OUT", help="capture folder to write")
    p.add_argument("--seed", type=int, default=0, help="the person and every noise (default 0)")
    p.add_argument("--text", help="what is said (default: the paper's sentence)")
    p.add_argument("--voice", help="eSpeak NG voice of the rig (default: by the person's sex)")
    add_rig_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..rig.simulate import simulate

    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    summary = simulate(
        args.out,
        seed=args.seed,
        text=args.text,
        voice=args.voice,
        fps=args.fps,
        map_shape=args.map_size,
        frames=args.frames,
        size=args.size,
        workers=args.workers,
        progress=not args.quiet,
        overwrite=args.overwrite,
    )
    print(
        f"simulated {summary.path}: {summary.frames} frames x {summary.units} units, "
        f"{summary.duration:.2f} s of speech ({summary.voice}), in {summary.seconds:.1f} s"
    )
    return 0
