"""Speed of the rig's people: build, texture, mesh, truth maps, true flow.

Side by side with what a user would otherwise do for the truth: cast the map's rays at the
posed mesh with trimesh (Embree). Prints a table with ratios; run with ``nice``.

    PYTHONPATH=python python benches/bench_rig_person.py
"""

from __future__ import annotations

import time

import numpy as np

import facesynth
from facesynth.rig import VISEME_POSES, FrameState, Person, performance, truth_maps
from facesynth.rig.truth import true_flow


def timed(fn, repeat=1):
    best_wall, best_cpu = np.inf, np.inf
    out = None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        best_wall = min(best_wall, time.perf_counter() - w)
        best_cpu = min(best_cpu, time.process_time() - c)
    return out, best_wall, best_cpu


def main() -> None:
    import trimesh

    shape = (256, 320)
    rows = []
    person, w, c = timed(lambda: Person.random(5))
    rows.append(("Person.random(5)", w, c, ""))
    _, w, c = timed(lambda: person.table)
    rows.append(("skin radius table (once per person)", w, c, ""))
    _, w, c = timed(lambda: person.texture)
    rows.append(("texture 2048x2048 (once per person)", w, c, ""))
    e = facesynth.Ellipsoid([0.0, -18.0, 5.0], np.eye(3), [80.0, 112.0, 98.0])
    _, w, c = timed(lambda: truth_maps(person, FrameState(), e, shape))
    rows.append((f"truth cache {shape} (once per ellipsoid)", w, c, ""))
    tl = [
        {"phone": ph, "start": 0.12 * i, "end": 0.12 * (i + 1)}
        for i, ph in enumerate(["sil", "sh", "iy", "p", "uh", "t", "dh", "ax", "r", "eh", "d", "sil"])
    ]
    perf = performance(tl, fps=25, seed=1)
    states = [perf.state(i) for i in range(len(perf))]
    _, w, c = timed(lambda: [person.mesh(s) for s in states])
    n = len(states)
    m = person.mesh(states[10])
    rows.append((f"mesh per frame ({len(m.faces)} triangles)", w / n, c / n, ""))
    _, w_t, c_t = timed(lambda: [truth_maps(person, s, e, shape) for s in states])
    rows.append((f"truth_maps per frame {shape}", w_t / n, c_t / n, ""))
    # the alternative: ray casting at the posed mesh with trimesh/Embree
    rays = e.rays(shape).reshape(-1, 3).astype(np.float64)

    def trimesh_D():
        mm = person.mesh(states[10])
        tm = trimesh.Trimesh(mm.vertices, mm.faces, process=False)
        origins = e.centre + 400.0 * rays
        loc, idx, _ = tm.ray.intersects_location(origins, -rays, multiple_hits=False)
        D = np.full(len(rays), np.nan)
        D[idx] = 400.0 - np.linalg.norm(loc - origins[idx], axis=1)
        return D

    _, w_r, c_r = timed(trimesh_D)
    rows.append(("  vs trimesh ray cast D only (one frame)", w_r, c_r, f"truth/trimesh {w_t / n / w_r:.2f}x"))
    _, w, c = timed(lambda: true_flow(person, states[3], states[10], e, shape))
    rows.append(("true_flow (two truth maps + projection)", w, c, ""))
    print(f"{'step':48s} {'wall s':>9s} {'cpu s':>9s}  ratio")
    for name, w, c, ratio in rows:
        print(f"{name:48s} {w:9.3f} {c:9.3f}  {ratio}")


if __name__ == "__main__":
    main()
