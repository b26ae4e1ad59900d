"""``facesynth simulate-corpus OUT --people N``: a corpus of raw captures from the virtual rig.

Layout::

    OUT/corpus.json                  index: per person its seed, sex, voice and takes
    OUT/personNN/paper/              the paper's sentence (a raw capture with truth/)
    OUT/personNN/extra/              a second sentence, different for each person

People are seeds 0..N-1 (``Person.random(seed)``), each with a voice of their sex (voices and
extra sentences cycle through the rig's sets, so neighbouring people differ in both).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .simulate import add_rig_options, positive_int


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate-corpus",
        help="virtual rig -> OUT/personNN/{paper,extra}: raw captures of N people",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", metavar="OUT", help="corpus folder (created if missing)")
    p.add_argument("--people", type=positive_int, required=True, help="number of people (seeds 0..N-1)")
    add_rig_options(p)
    p.set_defaults(run=run)


def corpus_plan(people: int) -> list[dict[str, Any]]:
    """Per person: seed, sex, voice and the two sentences."""
    from ..rig.person import Person
    from ..rig.simulate import default_voice
    from ..rig.speech import PAPER_SENTENCE, SENTENCES, VOICES

    extras = [s for s in SENTENCES if s != PAPER_SENTENCE]
    plan: list[dict[str, Any]] = []
    for seed in range(people):
        sex = Person.random(seed).sex
        own = sorted(v for v in VOICES if v.endswith("-" + sex)) or sorted(VOICES)
        # Each sex's voices in turn, so that consecutive people of a sex never share one.
        index = sum(1 for p in plan if p["sex"] == sex)
        voice = own[index % len(own)] if own else default_voice(seed, sex)
        plan.append(
            {
                "seed": seed,
                "sex": sex,
                "voice": voice,
                "takes": {"paper": PAPER_SENTENCE, "extra": extras[seed % len(extras)]},
            }
        )
    return plan


def run(args: argparse.Namespace) -> int:
    import time

    from ..rig.capture import write_json_atomic
    from ..rig.simulate import simulate

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    if not out.parent.exists():
        raise FileNotFoundError(f"{out.parent}: the output's parent folder does not exist")
    out.mkdir(exist_ok=True)
    started = time.perf_counter()
    plan = corpus_plan(args.people)
    frames = 0
    for entry in plan:
        person_dir = out / f"person{entry['seed']:02d}"
        person_dir.mkdir(exist_ok=True)
        for take, text in entry["takes"].items():
            target = person_dir / take
            if target.is_dir() and (target / "truth" / "meta.json").is_file() and not args.overwrite:
                continue  # already there: a corpus run can be resumed
            summary = simulate(
                target,
                seed=entry["seed"],
                text=text,
                voice=entry["voice"],
                fps=args.fps,
                map_shape=args.map_size,
                frames=args.frames,
                size=args.size,
                workers=args.workers,
                progress=not args.quiet,
                overwrite=args.overwrite,
            )
            frames += summary.frames
        entry["path"] = person_dir.name
    write_json_atomic(out / "corpus.json", {"people": plan})
    print(
        f"simulated {out}: {len(plan)} people x {len(plan[0]['takes'])} takes, "
        f"{frames} new frames, in {time.perf_counter() - started:.1f} s"
    )
    return 0
