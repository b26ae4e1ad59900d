"""The virtual capture rig: people who speak, captured by three stereo units, with the truth.

Its speech comes from eSpeak NG (the optional ``rig`` extra), loaded only when the rig speaks.
"""

from __future__ import annotations

# --- person ---
# --- capture ---
# --- speech ---
from .speech import PAPER_SENTENCE, SENTENCES, VOICES, Utterance, speak

__all__ = [
    # --- person ---
    # --- capture ---
    # --- speech ---
    "PAPER_SENTENCE",
    "SENTENCES",
    "VOICES",
    "Utterance",
    "speak",
]
