"""facesynth batch: a 10-person corpus at low resolution, locally and on a Dask LocalCluster.

One corpus (10 people of the virtual rig saying "Hello." at 64x64 maps and 180x144 cameras,
plus one copy whose capture has a truncated PLY) is simulated once for the module. The local
batch and the Dask batch must leave bitwise-equal outputs; the corrupt person must be
reported and skipped; a batch killed half way and rerun must finish without redoing the
stages that were done.
"""

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import facesynth
from facesynth import batch
from facesynth.batch import STAGES, BatchSettings, run_batch

SETTINGS = BatchSettings(shape=(64, 64))
GOOD = [f"person{i:02d}" for i in range(10)]
CORRUPT = "person10"
FRAMES = 14  # of about 26 ("Hello." is about a second): enough for silence and a few visemes


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    from facesynth.rig.simulate import simulate

    root = tmp_path_factory.mktemp("corpus")
    for seed, name in enumerate(GOOD):
        (root / name).mkdir()
        simulate(root / name / "paper", seed=seed, text="Hello.", map_shape=(64, 64), size=(144, 180),
                 frames=FRAMES, mesh_resolution=0.3, workers=2, progress=False)  # fmt: skip
    # A corrupt capture: person00's, with one unit's PLY cut short half way.
    bad = root / CORRUPT / "paper"
    shutil.copytree(root / GOOD[0] / "paper", bad, ignore=shutil.ignore_patterns("truth"))
    ply = bad / "frames" / "000003" / "unit1.ply"
    ply.write_bytes(ply.read_bytes()[: ply.stat().st_size // 2])
    return root


@pytest.fixture(scope="module")
def local_run(corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    return run_batch(corpus, out=out, settings=SETTINGS, workers=2)


@pytest.fixture(scope="module")
def dask_run(corpus, tmp_path_factory):
    distributed = pytest.importorskip("distributed")
    out = tmp_path_factory.mktemp("dask")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=40) as cluster:  # fmt: skip
        return run_batch(corpus, out=out, settings=SETTINGS, scheduler=cluster.scheduler_address)


def outputs(video: Path) -> dict[str, str]:
    """SHA-256 of every output file, meta.json and library.json included: all must be
    bitwise reproducible except the run log (log.jsonl), which holds the run's facts."""
    found = {}
    for path in sorted(video.rglob("*")):
        rel = path.relative_to(video).as_posix()
        if path.is_file() and rel != "log.jsonl" and not path.name.startswith("."):
            found[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    assert "meta.json" in found and "library/library.json" in found
    return found


def batch_runs(video: Path) -> dict[str, dict]:
    """The run-log line of each stage's last batch run in a person's video."""
    return {line["batch_stage"]: line for line in facesynth.Video3D.load(video).run_log if line["stage"] == "batch"}


def batch_entries(video: Path) -> dict[str, dict]:
    """The batch provenance entry of each stage recorded in a person's video."""
    found = {}
    for name in ("meta.json", "library/library.json"):
        path = video / name
        if path.is_file():
            for e in json.loads(path.read_text()).get("provenance", []):
                if e.get("stage") == "batch":
                    found[e["settings"]["stage"]] = e
    return found


def test_local_batch_processes_every_good_person(local_run):
    assert [p.person for p in local_run.people] == GOOD + [CORRUPT]
    for name in GOOD:
        p = local_run[name]
        assert p.status == "ok", (name, p.error)
        assert p.ran == list(STAGES) and p.up_to_date == []
        assert p.frames == FRAMES
        assert 0 < p.registration_rms_mm < 1.5  # the rig's depth noise is 0.3-0.5 mm
        assert 0.2 < p.coverage < 1
        video = facesynth.Video3D.load(p.video)
        assert len(video) == FRAMES and video.shape == (64, 64) and video.segments is not None
        lib = facesynth.VisemeLibrary.load(video.library_path)
        assert lib.shape == (64, 64) and lib.missing == sorted(lib.missing)
        # Every stage's hash is in the provenance of what it wrote.
        digest = batch.capture_digest(Path(p.capture))
        assert batch.recorded_hashes(p.video) == batch.stage_hashes(digest, SETTINGS)


def test_corrupt_person_is_reported_and_skipped(local_run):
    p = local_run[CORRUPT]
    assert p.status == "failed" and p.failed_stage == "build"
    assert "unit1.ply" in p.error and "000003" in p.error
    assert not Path(p.video).exists()  # nothing half-built is left
    assert [q.person for q in local_run.failed] == [CORRUPT]
    text = local_run.log.read_text()
    assert f"{CORRUPT} build: failed" in text and "Traceback" in text
    assert f"{CORRUPT} library: blocked" in text


def test_summary_csv_opens_in_pandas(local_run):
    pd = pytest.importorskip("pandas")
    df = pd.read_csv(local_run.summary)
    assert list(df["person"]) == GOOD + [CORRUPT]
    assert list(df.columns) == list(batch.COLUMNS)
    assert (df.set_index("person").loc[GOOD, "status"] == "ok").all()
    row = df.set_index("person").loc[CORRUPT]
    assert row["status"] == "failed" and row["failed_stage"] == "build" and "unit1.ply" in row["error"]
    assert df.loc[df.status == "ok", [f"{s}_s" for s in STAGES]].notna().all().all()
    assert (df.loc[df.status == "ok", "frames"] == FRAMES).all()
    assert df.loc[df.status == "ok", "registration_rms_mm"].between(0, 1.5).all()


def test_dask_cluster_gives_bitwise_the_same_outputs(local_run, dask_run):
    assert [p.person for p in dask_run.failed] == [CORRUPT]
    assert dask_run[CORRUPT].failed_stage == "build"
    assert "Dask" in dask_run.executor
    for name in GOOD:
        a, b = outputs(Path(local_run[name].video)), outputs(Path(dask_run[name].video))
        assert a.keys() == b.keys() and len(a) > FRAMES + 17
        assert [k for k in a if a[k] != b[k]] == [], name
    # The two runs used different thread counts per task (1 locally with 2 workers, 2 on the
    # cluster's single-threaded workers): their run logs say so.
    for run, threads in ((local_run, 1), (dask_run, 2)):
        lines = batch_runs(Path(run[GOOD[0]].video))
        assert sorted(lines) == sorted(STAGES) and {x["threads"] for x in lines.values()} == {threads}
        assert {x["capture"] for x in lines.values()} == {run[GOOD[0]].capture}


def test_rerun_skips_every_finished_stage(corpus, local_run):
    out = local_run.summary.parent
    video = Path(local_run[GOOD[0]].video)
    stamps = {p: p.stat().st_mtime_ns for p in video.rglob("*") if p.is_file()}
    again = run_batch(corpus, out=out, settings=SETTINGS, workers=2)
    assert [p.person for p in again.failed] == [CORRUPT]
    for name in GOOD:
        assert again[name].ran == [] and again[name].up_to_date == list(STAGES)
        # The summary still shows the seconds each stage took when it ran (from the run log).
        assert again[name].seconds == {s: batch_runs(Path(again[name].video))[s]["seconds"] for s in STAGES}
        assert all(again[name].seconds[s] is not None for s in STAGES)
    assert {p: p.stat().st_mtime_ns for p in video.rglob("*") if p.is_file()} == stamps


def _finished_stages(out: Path, names):
    return {(n, s) for n in names for s in batch.recorded_hashes(out / n / "video")}


def test_killed_batch_resumes_without_redoing_finished_stages(corpus, local_run, tmp_path):
    names = GOOD[1:4]
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(Path(facesynth.__file__).resolve().parent.parent))
    command = [sys.executable, "-m", "facesynth", "batch", str(corpus), "--out", str(out), "--people", *names,
               "--map-size", "64x64", "--workers", "1", "--quiet"]  # fmt: skip
    proc = subprocess.Popen(command, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    log = out / batch.LOG_NAME
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if log.is_file() and log.read_text().count(": ran") >= 7:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode() if proc.stderr else ""
    proc.stderr.close()

    for n in names:
        batch.recover(out / n / "video")  # as the rerun does first: a stage killed midway is undone
    done = _finished_stages(out, names)
    before = {n: batch_entries(out / n / "video") for n in names}
    assert 7 <= len(done) < len(names) * len(STAGES)

    again = run_batch(corpus, out=out, settings=SETTINGS, workers=1, people=names)
    redone = {(n, s) for n in names for s in again[n].ran}
    skipped = {(n, s) for n in names for s in again[n].up_to_date}
    assert skipped == done and redone == {(n, s) for n in names for s in STAGES} - done
    for n in names:
        assert again[n].status == "ok"
        entries = batch_entries(out / n / "video")
        for s, e in before[n].items():
            assert entries[s] == e  # the same record: the stage was not run again
        # ...and the result is bitwise what an uninterrupted batch made.
        assert outputs(out / n / "video") == outputs(Path(local_run[n].video))
    assert not list(out.rglob(".video.journal*"))

    # The command line, once more: nothing left to do, exit status 0.
    from facesynth.cli import main

    assert main(["batch", str(corpus), "--out", str(out), "--people", *names, "--map-size", "64x64", "--quiet"]) == 0

    # A changed library setting redoes the library only.
    changed = dataclasses.replace(SETTINGS, library={"choice": "strongest"})
    logged = facesynth.Video3D.load(out / names[0] / "video").run_log
    third = run_batch(corpus, out=out, settings=changed, people=names[:1])
    assert third[names[0]].ran == ["library"]
    after = facesynth.Video3D.load(out / names[0] / "video").run_log
    assert after[:-1] == logged and after[-1]["batch_stage"] == "library"  # appended, the old lines kept
    lib = facesynth.VisemeLibrary.load(out / names[0] / "video")
    assert {s.get("choice") for s in lib.sources if s.get("fallback") is None} <= {"strongest", "neutral"}


def test_an_interrupted_stage_is_rolled_back(local_run, tmp_path):
    video = tmp_path / "person" / "video"
    shutil.copytree(local_run[GOOD[0]].video, video)
    before = outputs(video)
    meta = (video / "meta.json").read_bytes()
    # A stage killed half way: the snapshot is there, a frame and meta.json are already new.
    batch._link_tree(video, batch._journal(video))
    v = facesynth.Video3D.load(video)
    v.write_frame(3, np.zeros((64, 64), np.float32), np.zeros((64, 64), np.float32), np.zeros((64, 64, 3), np.float32))
    assert outputs(video) != before
    assert batch.recover(video) is True
    assert outputs(video) == before and (video / "meta.json").read_bytes() == meta
    assert not batch._journal(video).exists()
    assert batch.recover(video) is False


def test_bad_arguments(corpus, tmp_path):
    with pytest.raises(ValueError, match="unknown setting"):
        BatchSettings(filter={"sigmaa": 1.0})
    with pytest.raises(ValueError, match="shape"):
        BatchSettings(build={"shape": (8, 8)})
    with pytest.raises(ValueError, match="stages"):
        run_batch(corpus, out=tmp_path, stages=["build", "paint"])
    with pytest.raises(ValueError, match="people"):
        run_batch(corpus, out=tmp_path, people=["nobody"])
    with pytest.raises(ValueError, match="workers"):
        run_batch(corpus, out=tmp_path, workers=0)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no person"):
        run_batch(tmp_path / "empty")
    with pytest.raises(FileNotFoundError):
        run_batch(tmp_path / "missing")


def test_settings_hashes_follow_the_stage_chain():
    base = batch.stage_hashes("a" * 64, SETTINGS)
    assert len(set(base.values())) == len(STAGES)
    changed = {
        "build": BatchSettings(shape=(32, 32)),
        "register": BatchSettings(shape=(64, 64), register={"max_iterations": 10}),
        "segment": BatchSettings(shape=(64, 64), segment={"split_diphthongs": True}),
        "library": BatchSettings(shape=(64, 64), library={"flow_options": {"refine": True}}),
    }
    downstream = {"build": set(STAGES), "register": {"register", "filter", "library"},
                  "segment": {"segment", "library"}, "library": {"library"}}  # fmt: skip
    for stage, s in changed.items():
        h = batch.stage_hashes("a" * 64, s)
        assert {k for k in STAGES if h[k] != base[k]} == downstream[stage], stage
    assert batch.stage_hashes("b" * 64, SETTINGS)["build"] != base["build"]


def test_stage_seconds_come_from_the_run_log_or_an_older_videos_provenance(tmp_path):
    meta = {"provenance": [{"stage": "batch", "settings": {"stage": "build"}, "seconds": 2.5}]}
    # A video written before the run log: its batch entry still held the seconds.
    assert batch._logged_seconds(tmp_path, meta, "build") == 2.5
    assert batch._logged_seconds(tmp_path, meta, "filter") is None
    lines = [{"stage": "batch", "batch_stage": "build", "seconds": 1.0}, {"stage": "build", "seconds": 9.0},
             {"stage": "batch", "batch_stage": "build", "seconds": 1.5}]  # fmt: skip
    (tmp_path / "log.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    assert batch._logged_seconds(tmp_path, meta, "build") == 1.5  # the last batch run of the stage
