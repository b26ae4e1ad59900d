"""The virtual capture rig: people who speak, captured by three stereo units, with the truth.

Sections belong to their authors: people and articulation, capture, speech. Its speech comes
from eSpeak NG (the optional ``rig`` extra), loaded only when the rig speaks.
"""

from __future__ import annotations

# --- person ---
from .articulation import VISEME_POSES, MouthState, coarticulate
from .motion import Performance, performance
from .person import LAYER_NAMES, FrameState, Person, RigMesh
from .truth import TruthMaps, truth_maps

_PERSON_ALL = [
    "FrameState",
    "LAYER_NAMES",
    "MouthState",
    "Performance",
    "Person",
    "RigMesh",
    "TruthMaps",
    "VISEME_POSES",
    "coarticulate",
    "performance",
    "truth_maps",
]
# --- capture ---
_CAPTURE_ALL: list[str] = []
# --- speech ---
from .speech import PAPER_SENTENCE, SENTENCES, VOICES, Utterance, speak  # noqa: E402

_SPEECH_ALL = ["PAPER_SENTENCE", "SENTENCES", "VOICES", "Utterance", "speak"]

__all__ = _PERSON_ALL + _CAPTURE_ALL + _SPEECH_ALL
