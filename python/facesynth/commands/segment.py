"""``facesynth segment VIDEO``: phones and visemes of a 3D video's own audio (§4.1)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "segment",
        help="align the video's audio to its transcript: phones, words, visemes -> segments.json",
        description=(
            "Aligns the 3D video's audio.wav to its transcript (from meta.json or transcript.txt) "
            "with PocketSphinx, maps the phones to the 17 visemes of the paper's Table 1 and writes "
            "VIDEO/segments.json with the frame range of each viseme. Without a transcript, phones "
            "are recognised instead (less accurate)."
        ),
    )
    p.add_argument("video", type=Path, help="3D video folder (meta.json, audio.wav)")
    p.add_argument("--transcript", help="what is said (overrides the video's own transcript)")
    p.add_argument("--no-transcript", action="store_true", help="recognise phones without a transcript")
    p.add_argument("--audio", type=Path, help="a WAV file to use instead of the video's audio")
    p.add_argument("--warn", action="store_true", help="warn instead of failing when the transcript does not fit")
    p.add_argument("--split-diphthongs", action="store_true", help="two visemes for ay, ey, oy, aw, ow")
    p.add_argument("--rhubarb", action="store_true", help="also write mouth_cues.json and mouth_cues.tsv (Rhubarb)")
    p.add_argument("--textgrid", action="store_true", help="also write segments.TextGrid (Praat)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..segment import align_speech
    from ..video import Video3D

    video = Video3D.load(args.video)
    if args.audio is not None:
        audio: Path = args.audio
    else:
        name = video.meta.get("audio")
        if not name:
            raise ValueError(f"{args.video}: the 3D video has no audio (meta.json lists none); pass --audio")
        audio = video.path / name
    if not audio.is_file():
        raise FileNotFoundError(f"{audio}: no audio file")
    transcript = None if args.no_transcript else (args.transcript or video.transcript)
    settings = {"transcript": transcript is not None, "split_diphthongs": args.split_diphthongs, "warn": args.warn}
    seg = align_speech(
        audio, transcript, on_mismatch="warn" if args.warn else "raise", split_diphthongs=args.split_diphthongs
    )
    times = video.times
    ranges = seg.frame_ranges(video.fps, times=times if len(times) else None)
    data = seg.to_dict()
    data.update({"fps": video.fps, "frames": ranges, "audio": audio.name})
    with video.batch():
        video.set_segments(data)
        video.add_provenance("segment", settings, inputs=[audio.name], method=seg.method, info=seg.info)
    if args.rhubarb:
        seg.to_rhubarb_json(video.path / "mouth_cues.json", sound_file=audio.name)
        seg.to_rhubarb_tsv(video.path / "mouth_cues.tsv")
    if args.textgrid:
        seg.to_textgrid(video.path / "segments.TextGrid")
    print(
        f"segment: {len(seg.phones)} phones, {len(seg.words)} words, {len(seg.visemes)} visemes over "
        f"{seg.duration:.2f} s ({seg.method}) -> {video.segments_path}"
    )
    return 0
