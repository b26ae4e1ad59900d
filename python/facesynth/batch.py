"""The corpus at scale: every stage for every person, resumable, locally or on Dask.

:func:`run_batch` takes a corpus folder (one raw capture per person, as
``facesynth simulate-corpus`` writes it: ``CORPUS/personNN/paper/``) and runs, for each
person, build -> register -> filter -> segment -> library, leaving::

    OUT/personNN/video/            the 3D video (built, registered, filtered) with
                                   segments.json and library/
    OUT/batch-summary.csv          per person (one row each, as the table COLUMNS lists):
                                   status (ok / failed / incomplete), frames, registration
                                   RMS (median over frames, mm), coverage (mean fraction of
                                   map pixels with data), visemes filled by fallback, seconds
                                   of each stage when it ran (also for stages up to date),
                                   CPU seconds spent now, stages run / up to date, the failed
                                   stage and its error, warnings
    OUT/batch.log                  what ran, what was up to date, and every error in full

``OUT`` is the corpus folder itself unless given.

**Resumable and idempotent.** Every stage leaves a ``"batch"`` entry in the provenance of
what it wrote (meta.json of the video, library.json of the library) with a hash of its
inputs and settings: the build hash covers the capture's files (rig.json, audio,
transcript, every frame file; not ``truth/``), the build settings and the facesynth
version; each later stage's hash covers its upstream stage's hash and its own settings,
defaults of the stage function included (so changing a default changes the hash). A stage
whose hash is already recorded is skipped. Register and filter change the video's frames in
place, so redoing them with other settings (or after a newer build) rebuilds the video
first. The facts of each run (seconds, threads, the capture's absolute path, the time) go to
the video's run log, ``log.jsonl`` (see :mod:`facesynth.video`), library runs included, and
the summary's seconds of a stage that is up to date are read from there.

**Atomic.** Build writes a new video beside the old one and swaps the folders. Register,
filter and segment first take a hard-linked snapshot of the video (cheap: every facesynth
write replaces a file by renaming, so the snapshot keeps the old files) and work in place;
the stage and its hash are committed together in one meta.json write, and the snapshot is
then removed. A batch killed in a stage leaves the snapshot, which the next run puts back
before it resumes. The library folder is swapped in whole by
:meth:`facesynth.VisemeLibrary.save`.

**Failures stay local.** A person whose capture is corrupt (or whose stage raises for any
other reason) is reported with the stage and the error in the CSV and the log; its later
stages are marked ``blocked``, and every other person goes on.

**Executors.** Locally, a process pool (``workers``, started by ``forkserver`` or
``spawn``, never ``fork``); each person-stage is one task, submitted when the person's
previous stage is done, deeper stages first. With ``scheduler`` (an address such as
``tcp://10.0.0.5:8786``), an existing Dask distributed cluster gets the whole graph, one
task per person and stage depending on the person's previous stage; the corpus and ``OUT``
must then be on a file system every worker sees at the same path. Outputs are bitwise the
same whatever the executor, worker count or working directory, meta.json and library.json
included (only the run logs, ``batch.log`` and the summary's times and paths differ): each
stage is deterministic and every kernel gives the same result for any thread count; the
number of facesynth threads per task only changes speed (default: the cores divided by the
tasks run at once).

Examples
--------
>>> from facesynth.batch import run_batch, BatchSettings      # doctest: +SKIP
>>> result = run_batch("corpus", workers=2)                   # doctest: +SKIP
>>> [p.person for p in result.failed]                         # doctest: +SKIP
[]
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import inspect
import io
import json
import logging
import multiprocessing
import os
import shutil
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import _atomic

__all__ = [
    "STAGES",
    "BatchResult",
    "BatchSettings",
    "PersonSummary",
    "capture_digest",
    "find_people",
    "run_batch",
    "stage_hashes",
]

log = logging.getLogger("facesynth.batch")

#: The stages in the order each person goes through them.
STAGES = ("build", "register", "filter", "segment", "library")
#: Stages that rewrite the video's frames in place.
_FRAME_STAGES = ("build", "register", "filter")
#: The map size of :meth:`BatchSettings.low_res`.
LOW_RES_SHAPE = (128, 128)
SUMMARY_NAME = "batch-summary.csv"
LOG_NAME = "batch.log"
VIDEO_NAME = "video"
#: Summary columns, in order.
COLUMNS = (
    "person",
    "status",
    "frames",
    "registration_rms_mm",
    "coverage",
    "missing_visemes",
    *(f"{s}_s" for s in STAGES),
    "total_s",
    "cpu_s",
    "ran",
    "up_to_date",
    "failed_stage",
    "error",
    "warnings",
    "capture",
    "video",
)

# The batch's own defaults: a transcript that fits the audio poorly is a warning in the log
# and the summary rather than a failed person (short takes often fit poorly).
_BATCH_DEFAULTS: dict[str, dict[str, Any]] = {"segment": {"on_mismatch": "warn"}}
# Parameters of each stage function that are not settings (paths, the video, progress, threads),
_NOT_SETTINGS = {"capture", "out", "video", "progress", "workers", "overwrite", "self", "cls", "ellipsoid"}
# ...nor settings of a whole corpus (an initial pose, another audio file, given segments).
_SKIP: dict[str, set[str]] = {"build": set(), "register": {"init"}, "filter": set(), "segment": {"audio"},
                              "library": {"segments"}}  # fmt: skip


# ----------------------------------------------------------------------------------------
# Settings and hashes


def _stage_function(stage: str) -> Callable[..., Any]:
    if stage == "build":
        from .build import build_video

        return build_video
    if stage == "register":
        from .register import icp

        return icp
    if stage == "filter":
        from .filter import filter_video

        return filter_video
    if stage == "segment":
        from .segment import segment_video

        return segment_video
    from .library import VisemeLibrary

    return VisemeLibrary.from_video


def _defaults(fn: Callable[..., Any], skip: set[str]) -> dict[str, Any]:
    out = {}
    for name, p in inspect.signature(fn).parameters.items():
        if p.kind is not inspect.Parameter.KEYWORD_ONLY or name in skip or name in _NOT_SETTINGS:
            continue
        out[name] = p.default
    return out


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if hasattr(value, "tolist"):
        return value.tolist()
    raise ValueError(f"cannot record {type(value).__name__} {value!r} as a batch setting (JSON values only)")


@dataclass(frozen=True)
class BatchSettings:
    """What every stage of a batch is run with (each part goes into that stage's hash).

    Parameters
    ----------
    shape : tuple of 2 ints
        (H, W) of the maps (build).
    skip_bad_frames : bool
        Build leaves out unreadable frames (logged) instead of failing the person.
    build, register, filter, segment, library : mapping
        Keyword arguments of :func:`facesynth.build_video`, :func:`facesynth.icp` (through
        :func:`facesynth.register_video`), :func:`facesynth.filter_video`,
        :func:`facesynth.segment_video` and :meth:`facesynth.VisemeLibrary.from_video`
        (e.g. ``library={"choice": "strongest", "flow_options": {"refine": True}}``).
    take : str
        The capture inside each person folder (``simulate-corpus`` writes ``paper`` and
        ``extra``); a person folder that is itself a capture is used as it is.

    Examples
    --------
    >>> s = BatchSettings(shape=(64, 64), library={"choice": "strongest"})
    >>> s.stage("library")["choice"], s.stage("build")["shape"]
    ('strongest', [64, 64])
    >>> BatchSettings(filter={"sigmaa": 1.0})
    Traceback (most recent call last):
    ...
    ValueError: filter: unknown setting(s) ['sigmaa'] for filter_video
    """

    shape: tuple[int, int] = (512, 512)
    skip_bad_frames: bool = False
    build: Mapping[str, Any] = field(default_factory=dict)
    register: Mapping[str, Any] = field(default_factory=dict)
    filter: Mapping[str, Any] = field(default_factory=dict)
    segment: Mapping[str, Any] = field(default_factory=dict)
    library: Mapping[str, Any] = field(default_factory=dict)
    take: str = "paper"

    def __post_init__(self) -> None:
        from .ellipsoid import _shape

        object.__setattr__(self, "shape", _shape(self.shape))
        if not isinstance(self.take, str) or not self.take or "/" in self.take:
            raise ValueError(f"take: expected a folder name such as 'paper', got {self.take!r}")
        for stage in STAGES:
            options = getattr(self, stage)
            if not isinstance(options, Mapping):
                raise ValueError(f"{stage}: expected a mapping of keyword arguments, got {type(options).__name__}")
            reserved = {"shape", "skip_bad_frames"} if stage == "build" else set()
            allowed = set(_defaults(_stage_function(stage), _SKIP[stage]))
            if stage == "register":
                allowed |= {"mask", "refine", "resample"}
            unknown = sorted(k for k in options if k not in allowed or k in reserved)
            if unknown:
                name = _stage_function(stage).__qualname__
                hint = " (use shape= / skip_bad_frames= of BatchSettings)" if set(unknown) & reserved else ""
                raise ValueError(f"{stage}: unknown setting(s) {unknown} for {name}{hint}")
            object.__setattr__(self, stage, dict(options))
            self.stage(stage)  # refuses anything that is not JSON-ready

    @classmethod
    def low_res(cls, **changes: Any) -> BatchSettings:
        """Small maps (:data:`LOW_RES_SHAPE`) for a quick look at a whole corpus."""
        return cls(**{"shape": LOW_RES_SHAPE, **changes})

    def stage(self, stage: str) -> dict[str, Any]:
        """The effective settings of ``stage``: its function's defaults updated by ours."""
        if stage not in STAGES:
            raise ValueError(f"stage: expected one of {STAGES}, got {stage!r}")
        options = dict(getattr(self, stage))
        if stage == "build":
            effective = _defaults(_stage_function("build"), set())
            effective.update(options, shape=list(self.shape), skip_bad_frames=self.skip_bad_frames)
        elif stage == "register":
            effective = {"mask": None, "refine": True, "resample": True}
            effective.update(_defaults(_stage_function("register"), _SKIP["register"]))
            effective.update(options)
        elif stage == "library":
            from .flow import hybrid_flow
            from .library import LIBRARY_FLOW

            effective = _defaults(_stage_function("library"), _SKIP["library"])
            effective.update(options)
            # What the library passes to hybrid_flow: its defaults, under LIBRARY_FLOW, under
            # the user's flow_options.
            flow = _defaults(hybrid_flow, set())
            flow.update(LIBRARY_FLOW)
            flow.update(effective.get("flow_options") or {})
            effective["flow_options"] = flow
        else:
            effective = _defaults(_stage_function(stage), _SKIP[stage])
            effective.update(_BATCH_DEFAULTS.get(stage, {}))
            effective.update(options)
        return dict(_jsonable(effective))

    def to_dict(self) -> dict[str, Any]:
        """The settings as given (JSON-ready)."""
        return dict(_jsonable(dataclasses.asdict(self)))


def _hash(payload: Any) -> str:
    text = json.dumps(_jsonable(payload), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def capture_digest(capture: str | os.PathLike[str], *, cache: str | os.PathLike[str] | None = None) -> str:
    """SHA-256 over the files a build reads: rig.json, audio.wav, transcript.txt, frames/.

    Names (relative, sorted) and contents go in; ``truth/`` and hidden files do not.

    Parameters
    ----------
    capture : path
        The raw capture folder.
    cache : path, optional
        A JSON file of each file's size, modification time and hash, so that a rerun reads
        again only the files that changed (as git's index does); rewritten atomically.

    Raises
    ------
    FileNotFoundError
        If ``capture`` is not a folder with a rig.json.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (folder / "rig.json").write_text("{}")
    >>> a = capture_digest(folder)
    >>> _ = (folder / "transcript.txt").write_text("Hello.")
    >>> a != capture_digest(folder), len(a)
    (True, 64)
    """
    root = Path(capture)
    if not (root / "rig.json").is_file():
        raise FileNotFoundError(f"{root}: not a raw capture (no rig.json)")
    files = [root / n for n in ("rig.json", "audio.wav", "transcript.txt") if (root / n).is_file()]
    frames = root / "frames"
    if frames.is_dir():
        files += sorted(p for p in frames.rglob("*")
                        if p.is_file() and not any(s.startswith(".") for s in p.relative_to(root).parts))  # fmt: skip
    known: dict[str, Any] = {}
    if cache is not None:
        try:
            known = json.loads(Path(cache).read_text(encoding="utf-8"))
            known = known if isinstance(known, dict) else {}
        except (OSError, ValueError):
            known = {}
    seen: dict[str, list[Any]] = {}
    total = hashlib.sha256()
    for path in files:
        name = path.relative_to(root).as_posix()
        st = path.stat()
        old = known.get(name)
        if isinstance(old, list) and len(old) == 3 and old[:2] == [st.st_size, st.st_mtime_ns]:
            digest = str(old[2])
        else:
            digest = _file_sha256(path)
        seen[name] = [st.st_size, st.st_mtime_ns, digest]
        total.update(f"{name}\0{digest}\n".encode())
    if cache is not None and seen != known:
        _atomic.write_json(cache, seen, indent=None)
    return total.hexdigest()


def stage_hashes(digest: str, settings: BatchSettings) -> dict[str, str]:
    """The hash each stage records, from the capture's :func:`capture_digest` and the settings.

    Examples
    --------
    >>> a = stage_hashes("0" * 64, BatchSettings(shape=(64, 64)))
    >>> b = stage_hashes("0" * 64, BatchSettings(shape=(64, 64), filter={"sigma": 2.0}))
    >>> [s for s in STAGES if a[s] != b[s]]
    ['filter', 'library']
    """
    from . import _core

    out: dict[str, str] = {}
    out["build"] = _hash({"stage": "build", "capture": digest, "settings": settings.stage("build"), "version": _core.__version__})
    for stage, upstream in (("register", ("build",)), ("filter", ("register",)), ("segment", ("build",)),
                            ("library", ("filter", "segment"))):  # fmt: skip
        out[stage] = _hash({"stage": stage, "upstream": [out[u] for u in upstream], "settings": settings.stage(stage),
                            "version": _core.__version__})  # fmt: skip
    return out


# ----------------------------------------------------------------------------------------
# People


@dataclass(frozen=True)
class Person:
    """One person of a corpus: a name, the capture to process and where its video goes."""

    name: str
    capture: Path
    video: Path


def find_people(
    corpus: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    take: str = "paper",
    people: Sequence[str] | None = None,
) -> list[Person]:
    """The people of a corpus folder, in order.

    People are the entries of ``corpus.json`` (as ``simulate-corpus`` writes it) when there
    is one, otherwise every sub-folder holding a capture: ``NAME/<take>/rig.json`` or
    ``NAME/rig.json``. A person listed in corpus.json whose capture is missing is still
    returned (the batch reports it).

    Raises
    ------
    FileNotFoundError
        If ``corpus`` is not a folder.
    ValueError
        If no person is found, or ``people`` names one that is not in the corpus.
    """
    root = Path(corpus)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such corpus folder")
    out_root = Path(out) if out is not None else root
    names: list[str] = []
    index = root / "corpus.json"
    if index.is_file():
        try:
            entries = json.loads(index.read_text(encoding="utf-8"))["people"]
            names = [str(e.get("path") or f"person{int(e['seed']):02d}") for e in entries]
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{index}: not a corpus index ({err})") from None
    else:
        for d in sorted(root.iterdir()):
            if d.is_dir() and not d.name.startswith(".") and ((d / take / "rig.json").is_file() or (d / "rig.json").is_file()):
                names.append(d.name)
    if people is not None:
        unknown = [p for p in people if p not in names]
        if unknown:
            raise ValueError(f"people: not in {root}: {unknown} (it has {names[:5]}{'...' if len(names) > 5 else ''})")
        names = [n for n in names if n in set(people)]
    if not names:
        raise ValueError(f"{root}: no person found (expected NAME/{take}/rig.json folders or a corpus.json)")
    found = []
    for name in names:
        folder = root / name
        capture = folder if (folder / "rig.json").is_file() and not (folder / take).is_dir() else folder / take
        found.append(Person(name, capture.resolve(), (out_root / name / VIDEO_NAME).resolve()))
    return found


# ----------------------------------------------------------------------------------------
# On-disk state of one person


def _journal(video: Path) -> Path:
    return video.with_name(f".{video.name}.journal")


def recover(video: Path) -> bool:
    """Puts back the snapshot of a stage that was interrupted, and removes leftovers.

    Returns True if a snapshot was restored.
    """
    journal = _journal(video)
    restored = False
    if journal.is_dir():
        if video.exists():
            shutil.rmtree(video)
        os.rename(journal, video)
        restored = True
    parent = video.parent
    if parent.is_dir():
        prefix = f".{video.name}."
        for entry in parent.iterdir():
            # Half-made snapshots, build staging folders, folders swapped out by a swap.
            if entry.name.startswith(prefix) and entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
    if video.is_dir():
        for entry in video.iterdir():
            if entry.name.startswith(".library.tmp-") and entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
    return restored


def _link_tree(source: Path, target: Path) -> None:
    """A copy of ``source`` whose files are hard links (copies where links are refused)."""
    target.mkdir()
    for entry in source.iterdir():
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            _link_tree(entry, target / entry.name)
        else:
            try:
                os.link(entry, target / entry.name)
            except OSError:
                shutil.copy2(entry, target / entry.name)


@contextlib.contextmanager
def _snapshot(video: Path) -> Iterator[None]:
    """Keeps the video's current state aside while a stage changes it in place."""
    journal = _journal(video)
    partial = journal.with_name(journal.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    _link_tree(video, partial)
    _atomic._fsync_folder(partial)
    os.rename(partial, journal)  # only a complete snapshot is ever called a journal
    try:
        yield
    except BaseException:
        shutil.rmtree(video, ignore_errors=True)
        os.rename(journal, video)
        raise
    shutil.rmtree(journal, ignore_errors=True)


def recorded_hashes(video: str | os.PathLike[str]) -> dict[str, str]:
    """The batch hash of each stage recorded in a person's video (and its library)."""
    folder = Path(video)
    out: dict[str, str] = {}
    for meta_file in (folder / "meta.json", folder / "library" / "library.json"):
        try:
            meta = json.loads(meta_file.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        for entry in meta.get("provenance") or []:
            if isinstance(entry, dict) and entry.get("stage") == "batch":
                settings = entry.get("settings") or {}
                if settings.get("stage") in STAGES and (meta_file.name == "meta.json") != (settings["stage"] == "library"):
                    out[settings["stage"]] = str(settings.get("hash"))
    return out


def _logged_seconds(video: Path, meta: Mapping[str, Any], stage: str) -> float | None:
    """The seconds of the last batch run of ``stage``, from the video's run log (or, for a
    video written before there was one, from its batch provenance entry)."""
    from .video import LOG_NAME, _read_log

    seconds: Any = None
    for line in reversed(_read_log(video / LOG_NAME)):
        if line.get("stage") == "batch" and line.get("batch_stage") == stage:
            seconds = line.get("seconds")
            break
    else:
        for entry in reversed(meta.get("provenance") or []):
            if isinstance(entry, dict) and entry.get("stage") == "batch" and (entry.get("settings") or {}).get("stage") == stage:
                seconds = entry.get("seconds")
                break
    return float(seconds) if isinstance(seconds, (int, float)) and not isinstance(seconds, bool) else None


def _latest(meta: Mapping[str, Any], stage: str) -> dict[str, Any]:
    for entry in reversed(meta.get("provenance") or []):
        if isinstance(entry, dict) and entry.get("stage") == stage:
            return entry
    return {}


def _stage_metrics(stage: str, video: Path) -> dict[str, Any]:
    """What the summary shows of a stage, read back from the provenance it wrote."""
    try:
        name = "library/library.json" if stage == "library" else "meta.json"
        meta = json.loads((video / name).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    metrics: dict[str, Any] = {"seconds": _logged_seconds(video, meta, stage)}
    if stage == "build":
        records = _latest(meta, "build").get("frames") or []
        metrics["frames"] = len(meta.get("frames") or [])
        cover = [r["coverage"] for r in records if isinstance(r, dict) and "coverage" in r]
        metrics["coverage"] = round(sum(cover) / len(cover), 6) if cover else None
    elif stage == "register":
        metrics["registration_rms_mm"] = _latest(meta, "register").get("rms_mm_median")
    elif stage == "library":
        metrics["missing_visemes"] = len(meta.get("missing") or [])
    return metrics


# ----------------------------------------------------------------------------------------
# One stage of one person (runs in a worker)


@dataclass(frozen=True)
class StageJob:
    """One person-stage task (picklable)."""

    person: Person
    stage: str
    settings: BatchSettings
    selected: bool = True
    force: bool = False
    threads: int | None = None


def _threads_for_task() -> int:
    cpus = os.cpu_count() or 1
    try:
        from distributed import get_worker

        return max(1, cpus // max(1, get_worker().state.nthreads))
    except (ImportError, ValueError, AttributeError):
        return cpus


@contextlib.contextmanager
def _person_lock(video: Path) -> Iterator[None]:
    """One batch at a time on a person (an advisory lock beside its video)."""
    video.parent.mkdir(parents=True, exist_ok=True)
    lock = video.parent / f".{video.name}-batch.lock"
    with open(lock, "a+") as f:
        try:
            import fcntl

            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"{video}: another batch is working on this person") from None
        except (ImportError, OSError):
            pass  # no advisory locks on this file system: carry on
        yield


def run_stage(job: StageJob, upstream: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Runs (or skips) one stage of one person; never raises for the person's own failure.

    Parameters
    ----------
    job : StageJob
    upstream : dict, optional
        The record of the person's previous stage (None for build).

    Returns
    -------
    dict
        ``person``, ``stage``, ``status`` (``ran``, ``up to date``, ``failed``, ``blocked``),
        ``seconds`` (wall) and ``cpu_seconds`` (the worker process's CPU, all threads) of
        this call, ``digest``, ``hash``, ``metrics``, ``warnings``, ``error``, ``traceback``.
    """
    person, stage = job.person, job.stage
    record: dict[str, Any] = {"person": person.name, "stage": stage, "status": "failed", "seconds": 0.0,
                              "digest": None, "hash": None, "metrics": {}, "error": None, "traceback": None,
                              "warnings": []}  # fmt: skip
    if upstream is not None:
        record["digest"] = upstream.get("digest")
        if upstream.get("status") not in ("ran", "up to date"):
            record["status"] = "blocked"
            record["error"] = f"{upstream['stage']} is {upstream.get('status')}"
            return record
    started, cpu = time.perf_counter(), time.process_time()
    try:
        from . import get_num_threads, set_num_threads

        threads = job.threads or _threads_for_task()
        if get_num_threads() != threads:
            set_num_threads(threads)
        with _person_lock(person.video), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            status = _run_stage(job, record, threads)
        record["warnings"] = [f"{w.category.__name__}: {w.message}" for w in caught]
        record["status"] = status
        record["metrics"] = _stage_metrics(stage, person.video)
    except Exception as err:  # the person's failure, reported; others go on
        record["status"] = "failed"
        record["error"] = f"{type(err).__name__}: {err}"
        record["traceback"] = traceback.format_exc()
    record["seconds"] = round(time.perf_counter() - started, 3)
    record["cpu_seconds"] = round(time.process_time() - cpu, 3)  # the worker's, all its threads
    return record


def _run_stage(job: StageJob, record: dict[str, Any], threads: int) -> str:
    from .video import Video3D

    person, stage, settings = job.person, job.stage, job.settings
    recover(person.video)
    if record["digest"] is None:
        cache = person.video.with_name(f".{person.video.name}-capture-digest.json")
        record["digest"] = capture_digest(person.capture, cache=cache)
    hashes = stage_hashes(record["digest"], settings)
    record["hash"] = hashes[stage]
    have = recorded_hashes(person.video)
    options = {**_BATCH_DEFAULTS.get(stage, {}), **getattr(settings, stage)}

    def run_facts(seconds: float) -> dict[str, Any]:
        # The run log adds the thread count (set above for this task) itself.
        return {"batch_stage": stage, "capture": str(person.capture), "seconds": round(seconds, 3)}

    def entry(video: Any, seconds: float) -> None:
        video.add_provenance(
            "batch",
            {"stage": stage, "hash": hashes[stage], "settings": settings.stage(stage)},
            {"capture_digest": record["digest"]},
            run=run_facts(seconds),
        )

    if stage == "build":
        frames_fresh = all(have.get(s) in (None, hashes[s]) for s in _FRAME_STAGES[1:]) and have.get("build") == hashes["build"]
        force = job.force and job.selected
        if frames_fresh and not force:
            return "up to date"
        if not job.selected:
            raise RuntimeError("the video is not up to date and build is not among the selected stages")
        from .build import build_video

        staging = person.video.with_name(f".{person.video.name}.build-{os.getpid()}")
        shutil.rmtree(staging, ignore_errors=True)
        t0 = time.perf_counter()
        try:
            build_video(person.capture, staging, shape=settings.shape, skip_bad_frames=settings.skip_bad_frames,
                        workers=threads, **options)  # fmt: skip
            entry(Video3D.load(staging), time.perf_counter() - t0)
            _atomic.replace_folder(staging, person.video, replace=person.video.exists())
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        return "ran"

    upstream_of = {"register": "build", "filter": "register", "segment": "build", "library": "filter"}[stage]
    if have.get(upstream_of) != hashes[upstream_of] or (stage == "library" and have.get("segment") != hashes["segment"]):
        raise RuntimeError(f"{stage}: its input is not up to date (run the earlier stages)")
    if stage in ("register", "filter"):
        if have.get(stage) == hashes[stage]:
            return "up to date"
        if have.get(stage) is not None:
            raise RuntimeError(f"{stage}: the video holds another {stage} run; rebuild it (build with force)")
    elif have.get(stage) == hashes[stage] and not (job.force and job.selected):
        return "up to date"
    if not job.selected:
        raise RuntimeError(f"{stage}: not up to date and not among the selected stages")

    video = Video3D.load(person.video)
    t0 = time.perf_counter()
    if stage == "library":
        from .library import VisemeLibrary

        lib = VisemeLibrary.from_video(video, **options)
        lib.provenance.append({
            "stage": "batch",
            "settings": {"stage": stage, "hash": hashes[stage], "settings": settings.stage(stage)},
            "inputs": {"capture_digest": record["digest"]},
        })  # fmt: skip
        lib.save(video.library_path, overwrite=True)
        # The library's run facts go to the video's run log (library/ is replaced whole).
        video.log_run("batch", run_facts(time.perf_counter() - t0))
        return "ran"

    with _snapshot(person.video), video.batch():
        if stage == "register":
            from .register import register_video

            register_video(video, **options)
        elif stage == "filter":
            from .filter import filter_video

            filter_video(video, **options)
        else:
            from .segment import segment_video

            segment_video(video, **options)
        entry(video, time.perf_counter() - t0)
    return "ran"


# ----------------------------------------------------------------------------------------
# The whole batch


@dataclass
class PersonSummary:
    """One person's row of the summary."""

    person: str
    status: str
    capture: str
    video: str
    frames: int | None = None
    registration_rms_mm: float | None = None
    coverage: float | None = None
    missing_visemes: int | None = None
    seconds: dict[str, float | None] = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)
    up_to_date: list[str] = field(default_factory=list)
    failed_stage: str | None = None
    error: str | None = None
    warnings: list[str] = field(default_factory=list)
    records: list[dict[str, Any]] = field(default_factory=list)

    def row(self) -> dict[str, Any]:
        """The CSV row."""
        times = [v for v in self.seconds.values() if isinstance(v, (int, float))]
        row: dict[str, Any] = {
            "person": self.person,
            "status": self.status,
            "frames": self.frames,
            "registration_rms_mm": self.registration_rms_mm,
            "coverage": self.coverage,
            "missing_visemes": self.missing_visemes,
            "total_s": round(sum(times), 3) if times else None,
            "cpu_s": round(sum(r.get("cpu_seconds") or 0.0 for r in self.records), 3),
            "ran": ";".join(self.ran),
            "up_to_date": ";".join(self.up_to_date),
            "failed_stage": self.failed_stage,
            "error": self.error,
            "warnings": " | ".join(self.warnings),
            "capture": self.capture,
            "video": self.video,
        }
        for s in STAGES:
            row[f"{s}_s"] = self.seconds.get(s)
        return row


@dataclass
class BatchResult:
    """What :func:`run_batch` did."""

    people: list[PersonSummary]
    summary: Path
    log: Path
    seconds: float
    executor: str

    @property
    def failed(self) -> list[PersonSummary]:
        """People whose batch did not complete."""
        return [p for p in self.people if p.status != "ok"]

    def __getitem__(self, name: str) -> PersonSummary:
        for p in self.people:
            if p.person == name:
                return p
        raise KeyError(name)


def _summarise(person: Person, records: Mapping[str, dict[str, Any]]) -> PersonSummary:
    s = PersonSummary(person=person.name, status="ok", capture=str(person.capture), video=str(person.video))
    for stage in STAGES:
        r = records.get(stage)
        if r is None:
            s.status = "incomplete"
            continue
        s.records.append(r)
        m = r.get("metrics") or {}
        s.warnings += [f"{stage}: {w}" for w in r.get("warnings") or []]
        if r["status"] == "ran":
            s.ran.append(stage)
            s.seconds[stage] = r.get("seconds")
        elif r["status"] == "up to date":
            s.up_to_date.append(stage)
            s.seconds[stage] = m.get("seconds")
        elif r["status"] == "failed" and s.failed_stage is None:
            s.status, s.failed_stage, s.error = "failed", stage, r.get("error")
        for key in ("frames", "coverage", "registration_rms_mm", "missing_visemes"):
            if m.get(key) is not None:
                setattr(s, key, m[key])
    return s


def _write_summary(path: Path, summaries: Sequence[PersonSummary]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(COLUMNS), lineterminator="\n")
    writer.writeheader()
    for s in summaries:
        writer.writerow({k: ("" if v is None else v) for k, v in s.row().items()})
    _atomic.write_text(path, buffer.getvalue())


class _Log:
    """The batch log: one line per stage event, tracebacks in full (parent process only)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.file = open(path, "a", encoding="utf-8")  # noqa: SIM115

    def write(self, text: str) -> None:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        for line in text.rstrip("\n").split("\n"):
            self.file.write(f"{stamp} {line}\n")
        self.file.flush()

    def record(self, r: Mapping[str, Any]) -> None:
        line = f"{r['person']} {r['stage']}: {r['status']}"
        if r["status"] == "ran":
            line += f" in {r['seconds']:.2f} s"
        if r.get("error"):
            line += f" ({r['error']})"
        for w in r.get("warnings") or []:
            line += f"\n{r['person']} {r['stage']}: warning: {w}"
        self.write(line)
        if r.get("traceback"):
            self.write(r["traceback"])
        if r["status"] == "failed":
            log.error("%s %s failed: %s", r["person"], r["stage"], r.get("error"))

    def close(self) -> None:
        self.file.close()


def _mp_context() -> Any:
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


def run_batch(
    corpus: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    settings: BatchSettings | None = None,
    workers: int | None = None,
    scheduler: str | Any | None = None,
    stages: Sequence[str] | None = None,
    people: Sequence[str] | None = None,
    force: bool = False,
    threads: int | None = None,
    progress: bool = False,
) -> BatchResult:
    """Runs every stage for every person of a corpus (see the module notes).

    Parameters
    ----------
    corpus : path
        The corpus folder (``personNN/paper/`` captures, as ``simulate-corpus`` writes).
    out : path, optional
        Where ``personNN/video/``, the summary CSV and the log go; default ``corpus``.
    settings : BatchSettings, optional
        Default :class:`BatchSettings` () (512x512 maps, every stage's defaults).
    workers : int, optional
        Processes of the local pool (default 1: one process besides this one). Ignored
        with ``scheduler``.
    scheduler : str or distributed.Client, optional
        The address of an existing Dask distributed scheduler (or a Client): the graph of
        person-stage tasks goes there.
    stages : sequence of str, optional
        Only these stages (default all); a stage left out must already be up to date for
        the stages after it to run.
    people : sequence of str, optional
        Only these person folders.
    force : bool, optional
        Redo the selected stages even where their hashes match (redoing register or filter
        means rebuilding).
    threads : int, optional
        facesynth threads per task (default: cores divided by the tasks run at once).
    progress : bool, optional
        A tqdm bar over person-stages (and the Dask dashboard address on a cluster).

    Returns
    -------
    BatchResult

    Raises
    ------
    FileNotFoundError, ValueError
        If the corpus has no person, or an option is invalid. A person's own failure is not
        raised: it is in the result, the CSV and the log.
    """
    started = time.perf_counter()
    settings = settings if settings is not None else BatchSettings()
    if not isinstance(settings, BatchSettings):
        raise ValueError(f"settings: expected a BatchSettings, got {type(settings).__name__}")
    selected = tuple(STAGES) if stages is None else tuple(stages)
    bad = [s for s in selected if s not in STAGES]
    if bad or not selected:
        raise ValueError(f"stages: expected some of {list(STAGES)}, got {list(selected)}")
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise ValueError(f"workers: must be >= 1, got {workers}")
    if threads is not None and int(threads) < 1:
        raise ValueError(f"threads: must be >= 1, got {threads}")
    found = find_people(corpus, out=out, take=settings.take, people=people)
    out_root = Path(out) if out is not None else Path(corpus)
    out_root.mkdir(parents=True, exist_ok=True)
    summary_path, log_path = out_root / SUMMARY_NAME, out_root / LOG_NAME
    jobs = {
        (p.name, s): StageJob(p, s, settings, selected=s in selected, force=force, threads=threads)
        for p in found
        for s in STAGES
    }
    batch_log = _Log(log_path)
    mode = f"Dask scheduler {scheduler}" if scheduler is not None else f"{workers or 1} local worker(s)"
    batch_log.write(f"batch of {len(found)} people on {mode}: stages {','.join(selected)}"
                    f"{' (forced)' if force else ''}, settings {json.dumps(settings.to_dict(), sort_keys=True)}")  # fmt: skip
    results: dict[str, dict[str, dict[str, Any]]] = {p.name: {} for p in found}
    summaries: dict[str, PersonSummary] = {}
    bar = None
    if progress:
        from tqdm.auto import tqdm  # type: ignore[import-untyped]

        bar = tqdm(total=len(jobs), desc="batch", unit="stage")

    def done(record: dict[str, Any]) -> None:
        results[record["person"]][record["stage"]] = record
        batch_log.record(record)
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{record['person']} {record['stage']} {record['status']}", refresh=False)
        if len(results[record["person"]]) == len(STAGES):
            person = next(p for p in found if p.name == record["person"])
            summaries[person.name] = _summarise(person, results[person.name])
            _write_summary(summary_path, [summaries[p.name] for p in found if p.name in summaries])

    try:
        if scheduler is not None:
            executor = _run_dask(scheduler, found, jobs, done, progress)
        else:
            executor = _run_local(int(workers or 1), found, jobs, done)
    finally:
        if bar is not None:
            bar.close()
        final = [summaries.get(p.name) or _summarise(p, results[p.name]) for p in found]
        _write_summary(summary_path, final)
        failed = [s.person for s in final if s.status != "ok"]
        batch_log.write(f"batch done in {time.perf_counter() - started:.1f} s: {len(final) - len(failed)} ok, "
                        f"{len(failed)} not ({', '.join(failed) or 'none'})")  # fmt: skip
        batch_log.close()
    return BatchResult(final, summary_path, log_path, time.perf_counter() - started, executor)


def _run_local(
    workers: int,
    people: Sequence[Person],
    jobs: Mapping[tuple[str, str], StageJob],
    done: Callable[[dict[str, Any]], None],
) -> str:
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait

    cpus = os.cpu_count() or 1
    per_task = max(1, cpus // workers)
    jobs = {k: (j if j.threads else dataclasses.replace(j, threads=per_task)) for k, j in jobs.items()}
    per_task = next(iter(jobs.values())).threads or per_task if jobs else per_task
    ready: list[tuple[int, int, str, dict[str, Any] | None]] = [(0, i, p.name, None) for i, p in enumerate(people)]
    order = {p.name: i for i, p in enumerate(people)}
    running: dict[Future[dict[str, Any]], tuple[str, int]] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context()) as pool:
        while ready or running:
            # Deeper stages first, so that people finish (and their rows appear) early.
            ready.sort(key=lambda t: (-t[0], t[1]))
            while ready and len(running) < workers:
                depth, _, name, upstream = ready.pop(0)
                future = pool.submit(run_stage, jobs[(name, STAGES[depth])], upstream)
                running[future] = (name, depth)
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for future in finished:
                name, depth = running.pop(future)
                try:
                    record = future.result()
                except Exception as err:  # the worker process itself died
                    record = {"person": name, "stage": STAGES[depth], "status": "failed", "seconds": 0.0,
                              "digest": None, "hash": None, "metrics": {}, "error": f"worker died: {err!r}",
                              "traceback": None}  # fmt: skip
                done(record)
                if depth + 1 < len(STAGES):
                    ready.append((depth + 1, order[name], name, record))
    return f"local pool of {workers} ({per_task} thread(s) each)"


def _run_dask(
    scheduler: str | Any,
    people: Sequence[Person],
    jobs: Mapping[tuple[str, str], StageJob],
    done: Callable[[dict[str, Any]], None],
    progress: bool,
) -> str:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - the dask extra
        raise ValueError("scheduler: needs dask.distributed (pip install 'facesynth[dask]')") from None

    own = not isinstance(scheduler, Client)
    client: Any = Client(scheduler, set_as_default=False) if own else scheduler
    try:
        link = client.dashboard_link if _has_dashboard(client) else None
        where = f"Dask cluster at {client.scheduler.address}"
        if progress:
            print(f"facesynth batch: {where}; dashboard: {link or 'not available (needs bokeh)'}", file=sys.stderr)
        futures: dict[Any, tuple[str, str]] = {}
        token = _hash([str(p.video) for p in people] + [time.time_ns()])[:8]
        for person in people:
            previous = None
            for stage in STAGES:
                key = f"facesynth-{stage}-{person.name}-{token}"
                previous = client.submit(run_stage, jobs[(person.name, stage)], previous, key=key, pure=False, retries=0)
                futures[previous] = (person.name, stage)
        for future in as_completed(list(futures), loop=client.loop):
            try:
                record = future.result()
            except Exception as err:  # a worker died or the task could not run at all
                name, stage = futures[future]
                record = {"person": name, "stage": stage, "status": "failed", "seconds": 0.0, "digest": None,
                          "hash": None, "metrics": {}, "error": f"task lost: {err!r}", "traceback": None}  # fmt: skip
            done(record)
        return where
    finally:
        if own:
            client.close()


def _has_dashboard(client: Any) -> bool:
    try:
        return "dashboard" in (client.scheduler_info().get("services") or {})
    except Exception:  # an old or unusual scheduler: just do not print it
        return False
