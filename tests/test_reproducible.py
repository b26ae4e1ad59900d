"""Same input, same output: every CLI stage, run twice, leaves byte-identical files.

Two runs of the whole command line (simulate, build, register, filter, segment, library,
synth, render, batch) on the same small rig capture differ in everything that must not
matter: the facesynth thread count (1 against 3), the workers of the stages that have them
(simulate, build, batch: 1 against 2), the working directory and the paths given (relative
to one working directory, absolute from another) and the time. Every file of the two
folders must be byte-identical except the run logs, which hold exactly those facts:

- ``log.jsonl`` of each 3D video (see :mod:`facesynth.video`) and ``batch.log``, compared
  only for what they must say;
- ``batch-summary.csv``: a per-run report (seconds, CPU seconds and the absolute paths of
  the capture and the video are columns of it), compared by content without those columns;
- hidden files beside a batch's video: the capture-digest cache (file sizes, mtimes and
  hashes, so that a rerun hashes again only what changed) and the empty lock file, which
  are not outputs.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import os
import shutil
from pathlib import Path

import pytest

import facesynth
from facesynth.cli import main

pytest.importorskip("facesynth.rig.simulate")

FRAMES = 14  # "Hello." is about a second: silence and a few visemes
RUN_LOGS = {"log.jsonl", "batch.log"}
RUN_COLUMNS = {"build_s", "register_s", "filter_s", "segment_s", "library_s", "total_s", "cpu_s", "capture", "video"}
HIDDEN = {".video-capture-digest.json", ".video-batch.lock"}


def _run_everything(root: Path, cwd: Path, *, threads: int, workers: int, relative: bool) -> None:
    """Every stage of the command line into ``root``, from ``cwd``."""
    root.mkdir()
    os.chdir(cwd)
    facesynth.set_num_threads(threads)
    assert facesynth.get_num_threads() == threads

    def at(name: str) -> str:
        return os.path.relpath(root / name, cwd) if relative else str(root / name)

    w = str(workers)
    commands = [
        ["simulate", at("capture"), "--seed", "1", "--text", "Hello.", "--frames", str(FRAMES), "--size", "180x144",
         "--map-size", "64x64", "--workers", w, "--quiet"],
        ["build", at("capture"), at("video"), "--resolution", "64", "64", "--workers", w, "--quiet"],
        ["register", at("video"), "--quiet"],
        ["filter", at("video"), "--quiet"],
        ["segment", at("video"), "--warn", "--rhubarb", "--textgrid"],
        ["library", at("video"), "--no-progress"],
        ["synth", at("video"), at("capture/audio.wav"), at("synth"), "--text", "Hello.", "--no-progress"],
        ["render", at("synth"), at("synth.mp4"), "--size", "64", "96", "--views", "front,left", "--quiet"],
    ]  # fmt: skip
    for command in commands:
        assert main(command) == 0, command
    person = root / "corpus" / "person00"
    person.mkdir(parents=True)
    shutil.copytree(root / "capture", person / "paper")
    assert main(["batch", at("corpus"), "--out", at("batch"), "--map-size", "64x64", "--workers", w,
                 "--threads", str(threads), "--quiet"]) == 0  # fmt: skip


def _files(root: Path) -> dict[str, Path]:
    return {p.relative_to(root).as_posix(): p for p in sorted(root.rglob("*")) if p.is_file()}


def _summary(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return [{k: v for k, v in row.items() if k not in RUN_COLUMNS} for row in csv.DictReader(f)]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory):
    a, b, elsewhere = (tmp_path_factory.mktemp(n) for n in ("run_a", "run_b", "elsewhere"))
    start = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    old_cwd = Path.cwd()
    try:
        _run_everything(a / "out", a, threads=1, workers=1, relative=True)
        _run_everything(b / "out", elsewhere, threads=3, workers=2, relative=False)
    finally:
        os.chdir(old_cwd)
        facesynth.set_num_threads(0)
    return a / "out", b / "out", start


def test_every_output_is_byte_identical_but_the_run_logs(two_runs):
    a, b, _ = two_runs
    fa, fb = _files(a), _files(b)
    assert fa.keys() == fb.keys()
    by_content = {n for n in fa if Path(n).name in RUN_LOGS | HIDDEN or Path(n).name == "batch-summary.csv"}
    # What is left out is exactly the run logs, the summary and the batch's cache and lock.
    assert {Path(n).name for n in by_content} == RUN_LOGS | HIDDEN | {"batch-summary.csv"}
    assert sorted(n for n in by_content if Path(n).name == "log.jsonl") == [
        "batch/person00/video/log.jsonl", "synth/log.jsonl", "video/log.jsonl"]  # fmt: skip
    compared = [n for n in fa if n not in by_content]
    for must in ("capture/rig.json", "capture/truth/meta.json", "video/meta.json", "video/segments.json",
                 "video/library/library.json", "video/mouth_cues.json", "synth/meta.json", "synth.mp4",
                 "batch/person00/video/meta.json", "batch/person00/video/library/library.json",
                 "corpus/person00/paper/frames/000000/unit0.ply", "video/frames/000013.exr"):  # fmt: skip
        assert must in compared, must
    different = [n for n in compared if fa[n].read_bytes() != fb[n].read_bytes()]
    assert different == []
    assert _summary(a / "batch" / "batch-summary.csv") == _summary(b / "batch" / "batch-summary.csv")
    assert _summary(a / "batch" / "batch-summary.csv")[0]["status"] == "ok"


def test_the_run_logs_hold_the_run_facts(two_runs):
    a, b, start = two_runs
    for root, threads, workers in ((a, 1, 1), (b, 3, 2)):
        video = facesynth.Video3D.load(root / "video")
        log = video.run_log
        assert [x["stage"] for x in log] == ["build", "register", "filter", "segment"]
        assert [x["provenance"] for x in log] == list(range(4))
        assert [e["stage"] for e in video.provenance] == ["build", "register", "filter", "segment"]
        for x in log:
            assert start <= dt.datetime.fromisoformat(x["time"]) <= dt.datetime.now(dt.timezone.utc)
            assert x["threads"] == threads and x["host"] and x["facesynth_version"] == facesynth.__version__
        build = log[0]
        assert build["capture"] == str((root / "capture").resolve()) and build["workers"] == workers
        assert build["seconds"] > 0
        assert log[1]["video"] == log[2]["video"] == str((root / "video").resolve())
        assert log[3]["audio"] == str((root / "video" / "audio.wav").resolve())
        synth = facesynth.Video3D.load(root / "synth").run_log
        assert [x["stage"] for x in synth] == ["synth"] and synth[0]["audio"] == str((root / "capture" / "audio.wav").resolve())
        # The batch: one line per stage, with its seconds (the summary's, which also count
        # the stage's bookkeeping, are at least as long).
        person = root / "batch" / "person00" / "video"
        lines = [x for x in facesynth.Video3D.load(person).run_log if x["stage"] == "batch"]
        assert [x["batch_stage"] for x in lines] == ["build", "register", "filter", "segment", "library"]
        assert {x["threads"] for x in lines} == {threads}
        assert {x["capture"] for x in lines} == {str((root / "corpus" / "person00" / "paper").resolve())}
        with open(root / "batch" / "batch-summary.csv", newline="", encoding="utf-8") as f:
            row = next(csv.DictReader(f))
        assert all(float(row[f"{x['batch_stage']}_s"]) >= x["seconds"] > 0 for x in lines)
        assert row["video"] == str(person.resolve())
        text = (root / "batch" / "batch.log").read_text(encoding="utf-8")
        assert "person00 library: ran" in text and ("1 local worker(s)" if workers == 1 else "2 local worker(s)") in text
    # ...and so they differ between the two runs, where the outputs do not.
    assert (a / "video" / "log.jsonl").read_bytes() != (b / "video" / "log.jsonl").read_bytes()


def test_meta_json_names_inputs_by_content_or_relative_path(two_runs):
    a, _, _ = two_runs
    for name in ("video/meta.json", "synth/meta.json", "batch/person00/video/meta.json", "video/library/library.json"):
        text = (a / name).read_text(encoding="utf-8")
        assert str(a) not in text and str(a.resolve()) not in text, name
        for key in ('"time": "', '"seconds"', '"workers"', '"threads"', '"host"'):
            assert key not in text, (name, key)
    meta = json.loads((a / "video" / "meta.json").read_text(encoding="utf-8"))
    build, register, _, segment = meta["provenance"]
    assert set(build["inputs"]) == {"rig.json", "audio.wav", "transcript.txt"}
    assert all(v.startswith("sha256:") for v in build["inputs"].values())
    assert register["inputs"] == ["."] and list(segment["inputs"]) == ["audio.wav"]
    lib = json.loads((a / "video" / "library" / "library.json").read_text(encoding="utf-8"))
    assert set(lib["provenance"][0]["inputs"]) == {"meta.json", "segments"}
