"""``facesynth segment VIDEO``: phones and visemes of a 3D video's own audio (§4.1)."""

from __future__ import annotations

import argparse
import json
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


def _video_info(folder: Path) -> dict[str, Any]:
    """Audio path, transcript, fps and frame times from a 3D video folder (see DESIGN.md)."""
    meta_path = folder / "meta.json"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such 3D video folder")
    if not meta_path.is_file():
        raise FileNotFoundError(f"{folder}: not a 3D video (no meta.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta_path}: not JSON: {err}") from None
    audio = meta.get("audio", "audio.wav")
    if isinstance(audio, dict):
        audio = audio.get("file") or audio.get("path") or "audio.wav"
    transcript = meta.get("transcript")
    if isinstance(transcript, dict):
        transcript = transcript.get("text")
    if not transcript and (folder / "transcript.txt").is_file():
        transcript = (folder / "transcript.txt").read_text().strip() or None
    frames = meta.get("frames") or []
    times = [float(f["time"]) for f in frames if isinstance(f, dict) and "time" in f]
    return {
        "audio": folder / str(audio),
        "transcript": transcript,
        "fps": float(meta.get("fps", 25.0)),
        "times": times if times and len(times) == len(frames) else None,
        "n_frames": len(frames) or None,
    }


def run(args: argparse.Namespace) -> int:
    from ..segment import align_speech

    info = _video_info(args.video)
    audio = args.audio or info["audio"]
    if not Path(audio).is_file():
        raise FileNotFoundError(f"{audio}: no audio file")
    transcript = None if args.no_transcript else (args.transcript or info["transcript"])
    seg = align_speech(
        audio, transcript, on_mismatch="warn" if args.warn else "raise", split_diphthongs=args.split_diphthongs
    )
    ranges = seg.frame_ranges(info["fps"], times=info["times"])
    if info["n_frames"]:
        for r in ranges:
            r["stop_frame"] = min(r["stop_frame"], info["n_frames"])
            r["mid_frame"] = min(r["mid_frame"], info["n_frames"] - 1)
    out = args.video / "segments.json"
    seg.to_json(out, extra={"fps": info["fps"], "frames": ranges, "audio": Path(audio).name})
    if args.rhubarb:
        seg.to_rhubarb_json(args.video / "mouth_cues.json", sound_file=Path(audio).name)
        seg.to_rhubarb_tsv(args.video / "mouth_cues.tsv")
    if args.textgrid:
        seg.to_textgrid(args.video / "segments.TextGrid")
    print(
        f"segment: {len(seg.phones)} phones, {len(seg.words)} words, {len(seg.visemes)} visemes over "
        f"{seg.duration:.2f} s ({seg.method}) -> {out}"
    )
    return 0
