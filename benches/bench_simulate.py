"""How long `facesynth simulate` takes for the paper's sentence, stage by stage.

Runs the frame job of :func:`facesynth.rig.simulate` on one thread (``set_num_threads(1)``,
one frame at a time), so each stage's CPU time is its own, then extrapolates the paper's
sentence (about 200 frames, 3 units) to 2 cores: per-frame CPU x frames / 2, plus the
once-per-person costs. The target (issue 3) is <= 60 s on 2 cores at default settings.

    python benches/bench_simulate.py [--quick] [--frames N] [--end-to-end N]

``--end-to-end N`` also runs :func:`facesynth.rig.simulate` itself on the first N frames
with the default workers (processes) and reports its wall time and the CPU (user + sys)
of the process and its workers, against the same frames with ``workers=1`` when
``--serial`` is given as well.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 frames instead of 24")
    ap.add_argument("--frames", type=int, help="frames to time (from frame 40, mid-sentence)")
    ap.add_argument("--end-to-end", type=int, metavar="N", help="also time simulate() on N frames")
    ap.add_argument("--serial", action="store_true", help="with --end-to-end: also workers=1")
    args = ap.parse_args()
    n = args.frames or (6 if args.quick else 24)
    if args.end_to_end:
        end_to_end(args.end_to_end, args.serial)

    import facesynth
    from facesynth import _core
    from facesynth.rig.capture import Rig
    from facesynth.rig.motion import performance
    from facesynth.rig.person import Person
    from facesynth.rig.simulate import FrameJob, _placement, default_voice, reference_ellipsoid
    from facesynth.rig.speech import PAPER_SENTENCE, speak
    from facesynth.video import Video3D

    facesynth.set_num_threads(1)
    once: dict[str, list[float]] = {}

    def timed(name: str, f, *a, **k):  # type: ignore[no-untyped-def]
        c, w = time.process_time(), time.perf_counter()
        out = f(*a, **k)
        once[name] = [time.process_time() - c, time.perf_counter() - w]
        return out

    person = timed("person + texture", lambda: (lambda p: (p.texture, p)[1])(Person.random(0)))
    utt = timed("speech (eSpeak NG)", speak, PAPER_SENTENCE, voice=default_voice(0, person.sex))
    perf = timed("performance", performance, utt.phones, utt.duration, fps=25.0, seed=0)
    total_frames = len(perf)
    rig = Rig.random(0)
    placement = _placement(0)
    head_to_rig = np.stack([placement @ perf.head_pose[i] for i in range(total_frames)])
    ellipsoid = reference_ellipsoid(person)
    with tempfile.TemporaryDirectory() as tmp:
        frames_dir = Path(tmp) / "frames"
        frames_dir.mkdir()
        job = FrameJob(person, perf, rig, head_to_rig, ellipsoid, (512, 512), 1.0, 0, frames_dir)
        timed("first frame (caches)", job, 0)
        video = Video3D.create(Path(tmp) / "truth", ellipsoid=ellipsoid, shape=(512, 512), fps=25.0)
        stages: dict[str, list[float]] = {}
        render_time = [0.0, 0.0]
        kernel = _core.render

        def counted(*a, **k):  # type: ignore[no-untyped-def]
            c, w = time.process_time(), time.perf_counter()
            out = kernel(*a, **k)
            render_time[0] += time.process_time() - c
            render_time[1] += time.perf_counter() - w
            return out

        _core.render = counted
        start = min(40, max(total_frames - n, 0))
        with video.batch():
            for j, i in enumerate(range(start, start + n)):
                truth = job(i, stages)
                c, w = time.process_time(), time.perf_counter()
                video.write_frame(j, truth.displacement, truth.confidence, truth.texture, compression="rle")
                e = stages.setdefault("truth EXR (Video3D)", [0.0, 0.0])
                e[0] += time.process_time() - c
                e[1] += time.perf_counter() - w
        _core.render = kernel

    print(f"## simulate, paper's sentence: {total_frames} frames x 3 units, 720x576, 512x512 truth")
    print(f"timed {n} frames (from frame {start}) on one thread; wall times include other load\n")
    print("| stage, per frame | cpu ms | wall ms |")
    print("|---|---|---|")
    cpu_frame = 0.0
    for name, (c, w) in stages.items():
        cpu_frame += c / n
        print(f"| {name} | {1000 * c / n:.1f} | {1000 * w / n:.1f} |")
    print(f"| **frame total** | **{1000 * cpu_frame:.1f}** | |")
    c, w = render_time
    print(f"| of which `_core.render` (12 calls: stereo and colour) | {1000 * c / n:.1f} | {1000 * w / n:.1f} |")
    print("\n| once per capture | cpu s | wall s |")
    print("|---|---|---|")
    once_cpu = 0.0
    for name, (c, w) in once.items():
        once_cpu += c
        print(f"| {name} | {c:.2f} | {w:.2f} |")
    est = cpu_frame * total_frames / 2 + once_cpu
    print(f"\nextrapolated to {total_frames} frames on 2 cores (frame CPU / 2 + once): "
          f"**{est:.0f} s** (target 60 s, ratio {est / 60:.2f})")
    kernels_side_by_side(person, perf, ellipsoid)


def end_to_end(frames: int, serial: bool) -> None:
    """simulate() itself on ``frames`` frames, each configuration in a fresh Python (no
    cached person): wall, and the CPU of that process and its workers."""
    import os
    import resource
    import subprocess
    import sys

    rows = []
    for workers in ([None, 1] if serial else [None]):
        with tempfile.TemporaryDirectory() as tmp:
            code = (f"from facesynth.rig import simulate; simulate({str(Path(tmp) / 'cap')!r}, frames={frames}, "
                    f"workers={workers}, progress=False)")
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            wall = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], check=True, env=dict(os.environ))
            wall = time.perf_counter() - wall
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            user, sys_ = after.ru_utime - before.ru_utime, after.ru_stime - before.ru_stime
            rows.append(("default (processes)" if workers is None else "workers=1", wall, user, sys_))
    print(f"\n## simulate() end to end, paper's sentence, first {frames} frames, fresh process each")
    print("| workers | wall s | user s | sys s | CPU / wall |")
    print("|---|---|---|---|---|")
    for name, wall, user, sys_ in rows:
        print(f"| {name} | {wall:.1f} | {user:.1f} | {sys_:.1f} | {(user + sys_) / wall:.2f} |")
    print()


def kernels_side_by_side(person, perf, ellipsoid) -> None:  # type: ignore[no-untyped-def]
    """The rig's kernels against what they replaced, one thread, best of 3 (CPU ms)."""
    from facesynth import _core
    from facesynth.rig import truth as T
    from facesynth.rig.texture import sample, sample_reference

    def cpu(f) -> float:  # type: ignore[no-untyped-def]
        best = float("inf")
        for _ in range(3):
            c = time.process_time()
            f()
            best = min(best, time.process_time() - c)
        return 1000 * best

    rows = []
    rng = np.random.default_rng(0)
    rows.append(("noise: 576x720x3 normals", cpu(lambda: _core.rig_noise(1, (576, 720 * 3))),
                 "numpy default_rng().standard_normal(float32)",
                 cpu(lambda: rng.standard_normal((576, 720, 3), dtype=np.float32))))
    s = perf.state(60)
    T.truth_maps(person, s, ellipsoid, (512, 512))
    rc = T._cache(person, ellipsoid, (512, 512))
    rows.append((f"truth skin solve, {rc.active.size} rays (lattice)",
                 cpu(lambda: T._solve_skin_grid(person, s, rc.c, rc.d_act, rc.e1_act, rc.e2_act, rc.start_act[0], 0,
                                                rc.active, 512)),
                 "every ray cold from its neutral hit",
                 cpu(lambda: T._solve_skin(person, s, rc.c, rc.d_act, rc.e1_act, rc.e2_act, rc.start_act[0], 0))))
    uv = rng.random((150_000, 2))
    rows.append(("texture lookup, 150k points", cpu(lambda: sample(person.texture, uv)), "numpy bilinear",
                 cpu(lambda: sample_reference(person.texture, uv))))
    print("\n| kernel | cpu ms | reference | cpu ms | ratio |")
    print("|---|---|---|---|---|")
    for name, ours, ref_name, ref in rows:
        print(f"| {name} | {ours:.1f} | {ref_name} | {ref:.1f} | {ref / ours:.1f}x |")


if __name__ == "__main__":
    main()
